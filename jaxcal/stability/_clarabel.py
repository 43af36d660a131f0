"""Thin host-side wrapper of Clarabel for QPs with equality constraints and PSD cones.

Clarabel solves ``min ½ xᵀPx + qᵀx  s.t.  A x + s = b, s ∈ K``. Here ``K`` is a zero cone for
the equalities ``A_eq x = b_eq``, then one PSD cone per Gram block ``svec(X) = x[i:i+len]``
(written as ``−x[block] + s = 0, s ∈ PSDTriangleConeT(side)``; Clarabel's svec is the upper
triangle by columns with off-diagonal entries scaled by √2, as :func:`gram.svec`). Blocks of
side 1 use the non-negative cone. Never traced.
"""

from __future__ import annotations

import dataclasses
import time

import clarabel
import numpy as np
import scipy.sparse as sp

from jaxcal.stability.gram import svec_size


@dataclasses.dataclass(frozen=True)
class ConicSolution:
    """Clarabel's answer: ``x``, status name, whether it counts as solved, objective, time."""

    x: np.ndarray
    status: str
    solved: bool
    objective: float
    iterations: int
    solve_time_s: float
    wall_time_s: float


SOLVED = ("Solved",)
ALMOST = ("AlmostSolved",)
INFEASIBLE = ("PrimalInfeasible", "AlmostPrimalInfeasible")


def settings(**overrides) -> clarabel.DefaultSettings:
    """Clarabel settings, quiet, with ``overrides`` applied (attribute names of
    ``clarabel.DefaultSettings``)."""
    s = clarabel.DefaultSettings()
    s.verbose = False
    for k, v in overrides.items():
        if not hasattr(s, k):
            raise AttributeError(f"clarabel.DefaultSettings has no setting {k!r}")
        setattr(s, k, v)
    return s


def solve(
    P: np.ndarray | None,
    q: np.ndarray,
    A_eq: np.ndarray,
    b_eq: np.ndarray,
    psd_blocks: list[tuple[int, int]],
    opts: clarabel.DefaultSettings | None = None,
) -> ConicSolution:
    """Solve the conic QP.

    Args:
      P: (nx, nx) symmetric PSD objective matrix, or None for a feasibility problem.
      q: (nx,) linear objective.
      A_eq, b_eq: (neq, nx), (neq,) equalities.
      psd_blocks: ``(start, side)``: ``x[start : start + side(side+1)/2]`` is the svec of a
        PSD matrix.
      opts: Clarabel settings (default :func:`settings`).
    """
    t0 = time.perf_counter()
    nx = q.shape[0]
    n_psd = sum(svec_size(side) for _, side in psd_blocks)
    n_eq = A_eq.shape[0]
    A = np.zeros((n_eq + n_psd, nx))
    A[:n_eq] = A_eq
    b = np.zeros(n_eq + n_psd)
    b[:n_eq] = b_eq
    cones = [clarabel.ZeroConeT(n_eq)] if n_eq else []
    row = n_eq
    for start, side in psd_blocks:
        ln = svec_size(side)
        A[row + np.arange(ln), start + np.arange(ln)] = -1.0
        row += ln
        cones.append(clarabel.NonnegativeConeT(1) if side == 1 else clarabel.PSDTriangleConeT(side))
    A = sp.csc_matrix(A)
    Pm = sp.csc_matrix((nx, nx)) if P is None else sp.csc_matrix(np.triu(P))
    solver = clarabel.DefaultSolver(Pm, np.asarray(q, float), A, b, cones, opts or settings())
    sol = solver.solve()
    status = str(sol.status).split(".")[-1]
    return ConicSolution(
        x=np.asarray(sol.x, float),
        status=status,
        solved=status in SOLVED + ALMOST,
        objective=float(sol.obj_val),
        iterations=int(sol.iterations),
        solve_time_s=float(sol.solve_time),
        wall_time_s=time.perf_counter() - t0,
    )
