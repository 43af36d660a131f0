"""Host-side Clarabel backend shared by the stability warm start and the moment relaxations.

Clarabel (Goulart & Chen, "Clarabel: an interior-point solver for conic programs with quadratic
objectives", 2024) solves ``min ½ xᵀPx + qᵀx  s.t.  A x + s = b, s ∈ K`` with ``K`` a product of
cones. This module holds the one settings builder, the cone list, the solve and the one
:class:`ConicSolution` whose ``status`` is a :class:`jaxcal._status.Status`
(:func:`jaxcal._status.from_clarabel`). Never traced.

PSD cones use Clarabel's svec convention: the upper triangle of the symmetric matrix by
columns, off-diagonal entries scaled by √2 (so ``⟨svec X, svec Y⟩ = tr XY``; the convention of
:func:`jaxcal.stability.gram.svec`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from jaxcal._errors import InputError
from jaxcal._status import Status, from_clarabel

__all__ = ["FAER_MIN_NUMEL", "ConicSolution", "cones", "make_solver", "run", "settings",
           "solve_qp", "svec_size"]

# Clarabel's KKT matrix holds a dense block per PSD cone (its side the svec length), so the
# factorisation's cost grows with the total svec length; from about this many rows the
# supernodal, multithreaded faer factorisation beats qdldl (docs/polyopt.md, "Numerical advice").
FAER_MIN_NUMEL = 400


def svec_size(side: int) -> int:
    """Length ``side(side+1)/2`` of the svec of a ``side × side`` symmetric matrix."""
    return side * (side + 1) // 2


@dataclass(frozen=True)
class ConicSolution:
    """Clarabel's answer.

    Attributes:
      x: (nx,) primal solution.
      status: how it stopped (:class:`jaxcal._status.Status`: ``optimal``,
        ``optimal_inaccurate``, ``infeasible``, ``unbounded`` or ``numerical_trouble``).
      clarabel_status: Clarabel's own status name (``"Solved"``, ``"AlmostSolved"``, ...).
      objective: primal objective ``½ xᵀPx + qᵀx``.
      dual_objective: dual objective.
      iterations: interior-point iterations.
      solve_time_s: Clarabel's own solve time, seconds.
      wall_time_s: host time around ``solver.solve()``, seconds.
      z: (m,) dual solution (same cones as the rows of A; svec convention), or None.
    """

    x: np.ndarray
    status: Status
    clarabel_status: str
    objective: float
    dual_objective: float
    iterations: int
    solve_time_s: float
    wall_time_s: float
    z: np.ndarray | None = None

    @property
    def solved(self) -> bool:
        """Solved to full or reduced accuracy (``optimal`` or ``optimal_inaccurate``)."""
        return self.status in (Status.optimal, Status.optimal_inaccurate)


def settings(
    options: Mapping[str, Any] | None = None,
    *,
    psd_sides: Sequence[int] | None = None,
    reusable: bool = False,
    argument: str = "solver_options",
) -> Any:
    """Clarabel settings: quiet, then the factorisation, then the caller's ``options``.

    Args:
      options: ``clarabel.DefaultSettings`` attribute names → values, applied last.
      psd_sides: the sides of the problem's PSD cones. Given, the KKT factorisation is chosen
        by their total svec length: faer from ``FAER_MIN_NUMEL`` on, else qdldl. None keeps
        Clarabel's default method.
      reusable: the solver's data will be updated in place (``DefaultSolver.update``), which
        needs presolve, chordal decomposition and the dropping of explicit zeros off.
      argument: the user-facing name of ``options``, for the error message.

    Raises:
      jaxcal.InputError: an option that ``clarabel.DefaultSettings`` does not have.
    """
    import clarabel

    s = clarabel.DefaultSettings()
    s.verbose = False
    if psd_sides is not None:
        numel = sum(svec_size(k) for k in psd_sides)
        s.direct_solve_method = "faer" if numel >= FAER_MIN_NUMEL else "qdldl"
    if reusable:
        s.presolve_enable = False
        s.chordal_decomposition_enable = False
        s.input_sparse_dropzeros = False
    for k, v in (options or {}).items():
        if not hasattr(s, k):
            raise InputError(f"{argument}: Clarabel has no setting {k!r}")
        setattr(s, k, v)
    return s


def cones(layout: Sequence[tuple[str, int]]) -> list:
    """Clarabel cones from ``(kind, dim)`` pairs: ``"zero"`` (equalities), ``"nonneg"`` and
    ``"psd"`` (``dim`` the matrix side; the svec convention of the module docstring)."""
    import clarabel

    make = {"zero": clarabel.ZeroConeT, "nonneg": clarabel.NonnegativeConeT,
            "psd": clarabel.PSDTriangleConeT}
    return [make[k](d) for k, d in layout]


def make_solver(q: np.ndarray, A: sp.csc_matrix, b: np.ndarray, cone_list: list, s: Any,
                P: sp.csc_matrix | None = None) -> Any:
    """A ``clarabel.DefaultSolver`` for ``min ½ xᵀPx + qᵀx, A x + s = b, s ∈ cones``; ``P``
    (upper triangle, CSC) defaults to zero (a conic LP)."""
    import clarabel

    nx = A.shape[1]
    P = sp.csc_matrix((nx, nx)) if P is None else P
    return clarabel.DefaultSolver(P, q, A, b, cone_list, s)


def run(solver: Any) -> ConicSolution:
    """Solve with a built ``clarabel.DefaultSolver`` and read its answer."""
    t0 = time.perf_counter()
    sol = solver.solve()
    elapsed = time.perf_counter() - t0
    raw = str(sol.status).split(".")[-1]
    return ConicSolution(
        x=np.asarray(sol.x, np.float64),
        status=from_clarabel(raw),
        clarabel_status=raw,
        objective=float(sol.obj_val),
        dual_objective=float(sol.obj_val_dual),
        iterations=int(sol.iterations),
        solve_time_s=float(sol.solve_time),
        wall_time_s=elapsed,
        z=np.asarray(sol.z, np.float64),
    )


def solve_qp(
    P: np.ndarray | None,
    q: np.ndarray,
    A_eq: np.ndarray,
    b_eq: np.ndarray,
    psd_blocks: Sequence[tuple[int, int]],
    opts: Any = None,
) -> ConicSolution:
    """Solve ``min ½ xᵀPx + qᵀx  s.t.  A_eq x = b_eq, svec⁻¹(x[block]) ⪰ 0`` for each block.

    Each block ``x[start : start + side(side+1)/2]`` is written as ``−x[block] + s = 0`` with
    ``s`` in a PSD cone (a non-negative cone for side 1).

    Args:
      P: (nx, nx) symmetric PSD objective matrix (its upper triangle is used), or None for a
        linear objective.
      q: (nx,) linear objective.
      A_eq, b_eq: (neq, nx), (neq,) equalities.
      psd_blocks: ``(start, side)`` pairs.
      opts: Clarabel settings (default :func:`settings` with no options).
    """
    nx = q.shape[0]
    n_psd = sum(svec_size(side) for _, side in psd_blocks)
    n_eq = A_eq.shape[0]
    A = np.zeros((n_eq + n_psd, nx))
    A[:n_eq] = A_eq
    b = np.zeros(n_eq + n_psd)
    b[:n_eq] = b_eq
    layout = [("zero", n_eq)] if n_eq else []
    row = n_eq
    for start, side in psd_blocks:
        ln = svec_size(side)
        A[row + np.arange(ln), start + np.arange(ln)] = -1.0
        row += ln
        layout.append(("nonneg", 1) if side == 1 else ("psd", side))
    Pm = None if P is None else dense_to_csc(np.triu(P))
    solver = make_solver(np.asarray(q, float), dense_to_csc(A), b, cones(layout),
                         opts if opts is not None else settings(), Pm)
    return run(solver)


def dense_to_csc(M: np.ndarray) -> sp.csc_matrix:
    """``scipy.sparse.csc_matrix(M)`` of a dense 2-D float array (its non-zeros, rows sorted in
    each column, int32 indices: the same arrays) built directly, without the COO round trip
    (most of the host time of a small solve's set-up)."""
    M = np.asarray(M, float)
    cols, rows = np.nonzero(M.T)
    indptr = np.zeros(M.shape[1] + 1, np.int32)
    np.cumsum(np.bincount(cols, minlength=M.shape[1]), out=indptr[1:])
    return sp.csc_matrix((M.T[cols, rows], rows.astype(np.int32), indptr), shape=M.shape)
