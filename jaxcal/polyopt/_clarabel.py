"""Host-side Clarabel backend: settings, solve, status mapping. Never traced."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from jaxcal._errors import InputError

# Clarabel status name → our outcome.
OUTCOMES = {
    "Solved": "optimal",
    "AlmostSolved": "optimal_inaccurate",
    "PrimalInfeasible": "infeasible",
    "AlmostPrimalInfeasible": "infeasible",
    "DualInfeasible": "unbounded",
    "AlmostDualInfeasible": "unbounded",
    "MaxIterations": "numerical_trouble",
    "MaxTime": "numerical_trouble",
    "NumericalError": "numerical_trouble",
    "InsufficientProgress": "numerical_trouble",
    "Unsolved": "numerical_trouble",
    "CallbackTerminated": "numerical_trouble",
}

# Clarabel's KKT matrix holds a dense block per PSD cone (side = svec length), so its cost
# grows with the total svec length; from about this many rows the supernodal, multithreaded
# faer factorisation beats qdldl (DESIGN.md §7: 43 s against 68 s for the 120×120 robot-world
# relaxation; 2.3 s against 20 s on a 3-variable order-4 problem measured here).
FAER_MIN_NUMEL = 400


@dataclass
class ConicSolution:
    x: np.ndarray
    primal_objective: float
    dual_objective: float
    raw_status: str
    outcome: str
    iterations: int
    solve_time: float


def settings(options: dict | None, size: Any, reusable: bool = False) -> Any:
    """Clarabel settings: quiet, faer for large PSD blocks, then the user's ``options``."""
    import clarabel

    s = clarabel.DefaultSettings()
    s.verbose = False
    numel = sum(k * (k + 1) // 2 for k in size.psd_blocks)
    if numel >= FAER_MIN_NUMEL:
        s.direct_solve_method = "faer"
    else:
        s.direct_solve_method = "qdldl"
    if reusable:  # data updates need these off
        s.presolve_enable = False
        s.chordal_decomposition_enable = False
        s.input_sparse_dropzeros = False
    for k, v in (options or {}).items():
        if not hasattr(s, k):
            raise InputError(f"solver_options: Clarabel has no setting {k!r}")
        setattr(s, k, v)
    return s


def make_solver(q: np.ndarray, A: sp.csc_matrix, b: np.ndarray, cones: list, s: Any) -> Any:
    import clarabel

    nx = A.shape[1]
    P = sp.csc_matrix((nx, nx))
    return clarabel.DefaultSolver(P, q, A, b, cones, s)


def run(solver: Any) -> ConicSolution:
    t0 = time.perf_counter()
    sol = solver.solve()
    elapsed = time.perf_counter() - t0
    raw = str(sol.status).split(".")[-1]
    return ConicSolution(
        x=np.asarray(sol.x, np.float64),
        primal_objective=float(sol.obj_val),
        dual_objective=float(sol.obj_val_dual),
        raw_status=raw,
        outcome=OUTCOMES.get(raw, "numerical_trouble"),
        iterations=int(sol.iterations),
        solve_time=elapsed,
    )
