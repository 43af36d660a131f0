"""Local polishing of candidate minimisers by SLSQP (host-side SciPy)."""

from __future__ import annotations

import warnings

import numpy as np
import scipy.optimize

from jaxcal.polyopt.problem import Problem


def _scalar(kind, g):
    """SLSQP's ``{type, fun, jac}`` of the polynomial ``g`` (``kind`` "ineq", "eq" or, for the
    objective, any)."""
    dg = [g.derivative(i) for i in range(g.nvars)]
    return {"type": kind, "fun": lambda x: float(g.evaluate(x)),
            "jac": lambda x: np.array([float(p.evaluate(x)) for p in dg])}


def _eig_constraint(G):
    def fun(x):
        return np.linalg.eigvalsh(G.evaluate(x))

    derivs = [[[G.entries[a][b].derivative(i) for b in range(G.size)] for a in range(G.size)]
              for i in range(G.nvars)]

    def jac(x):
        # dλ_k/dx_i = u_kᵀ (∂G/∂x_i) u_k for simple eigenvalues
        _, U = np.linalg.eigh(G.evaluate(x))
        cols = []
        for d in derivs:
            dG = np.array([[float(p.evaluate(x)) for p in row] for row in d])
            cols.append(np.einsum("ak,ab,bk->k", U, dG, U))
        return np.stack(cols, axis=1)

    return {"type": "ineq", "fun": fun, "jac": jac}


def polish(problem: Problem, x0: np.ndarray, feas_tol: float = 1e-7,
           max_iter: int = 100) -> np.ndarray:
    """A few SLSQP steps from x0 on the original problem; returns x0 unless it improves.

    The result is accepted when it is feasible to ``feas_tol`` (or less infeasible than x0)
    and, if x0 was feasible, not worse on the objective.
    """
    f = problem.objective
    obj = _scalar("objective", f)
    cons = ([_scalar("ineq", g) for g in problem.inequalities]
            + [_scalar("eq", h) for h in problem.equalities]
            + [_eig_constraint(G) for G in problem.matrix_inequalities])
    x0 = np.asarray(x0, np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            res = scipy.optimize.minimize(obj["fun"], x0, jac=obj["jac"], constraints=cons,
                                          method="SLSQP",
                                          options={"ftol": 1e-15, "maxiter": max_iter})
        except (ValueError, np.linalg.LinAlgError):
            return x0
    x1 = np.asarray(res.x, np.float64)
    if not np.all(np.isfinite(x1)):
        return x0
    v0, v1 = problem.violation(x0), problem.violation(x1)
    f0, f1 = float(f.evaluate(x0)), float(f.evaluate(x1))
    if v1 <= max(feas_tol, v0) and (v0 > feas_tol or f1 <= f0 + 1e-12 * max(1.0, abs(f0))):
        return x1
    return x0
