"""The one solver status enum (jaxcal._status): names, and what every solver reports."""

import clarabel
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from jaxcal import _conic
from jaxcal import polyopt as po
from jaxcal._status import (
    CLARABEL,
    OPTIMISTIX,
    Status,
    from_clarabel,
    from_optimistix,
    status_name,
)
from jaxcal.calib import lm
from jaxcal.geometry import so3
from jaxcal.handeye import refine as he_refine
from jaxcal.stability import svec

# names written into results and JSON files before the enum existed (must not change)
LEGACY = {"converged": 0, "max_steps": 1, "non_finite": 2, "stalled": 3, "degenerate": 4}
CONIC = {"optimal", "optimal_inaccurate", "infeasible", "unbounded", "numerical_trouble"}


def test_names_and_codes():
    for name, code in LEGACY.items():
        assert Status[name] == code and status_name(code) == name
    assert {"max_outer"} | CONIC <= {s.name for s in Status}
    assert status_name(np.int64(2)) == "non_finite"
    assert status_name(jnp.asarray(Status.max_outer, jnp.int32)) == "max_outer"
    with pytest.raises(ValueError):
        status_name(len(Status))


def _rigid_problem(n_views=2, nan=False):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(n_views, 6, 3))
    R = jax.vmap(so3.exp)(jnp.asarray(rng.normal(size=(n_views, 3)) * 0.3))
    t = rng.normal(size=(n_views, 3))
    y = np.einsum("vij,vnj->vni", R, x) + t[:, None, :]
    if nan:
        y[0, 0, 0] = np.nan

    def res(theta, Ri, ti, d):
        return ((d[0] @ Ri.T + ti[None, :]) * theta[0] - d[1]).ravel()

    data = (jnp.asarray(x), jnp.asarray(y))
    R0 = jnp.broadcast_to(jnp.eye(3), (n_views, 3, 3))
    return res, jnp.ones(1), R0, jnp.zeros((n_views, 3)), data


@pytest.mark.parametrize("max_iter,nan,expected", [(100, False, "converged"),
                                                   (1, False, "max_steps"),
                                                   (100, True, "non_finite")])
def test_lm_reports_an_enum_member(max_iter, nan, expected):
    res, th, R0, t0, data = _rigid_problem(nan=nan)
    out = lm.solve(res, th, R0, t0, data, jnp.zeros((1, 1)), jnp.ones(2, bool),
                   lm.LMOptions(max_iter=max_iter))
    assert int(out.status) in set(Status)
    assert status_name(out.status) == expected


def test_every_clarabel_status_maps():
    names = [a for a in dir(clarabel.SolverStatus) if not a.startswith("_")]
    assert set(names) <= set(CLARABEL)
    assert {s.name for s in CLARABEL.values()} == CONIC
    assert from_clarabel(clarabel.SolverStatus.Solved) is Status.optimal
    assert from_clarabel("SolverStatus.PrimalInfeasible") is Status.infeasible


def test_conic_solver_reports_an_enum_member():
    # max t s.t. X − tI ⪰ 0: λ_min(X)
    X = np.array([[2.0, 1.0], [1.0, 3.0]])
    A = np.zeros((3, 4))
    A[:, 0] = svec(np.eye(2))
    A[:, 1:] = np.eye(3)
    q = np.array([-1.0, 0.0, 0.0, 0.0])
    sol = _conic.solve_qp(None, q, A, svec(X), [(1, 2)])
    assert sol.status is Status.optimal and sol.solved and sol.clarabel_status == "Solved"
    assert sol.x[0] == pytest.approx(np.linalg.eigvalsh(X)[0], abs=1e-7)
    # svec(Y) = svec(diag(−1, 1)) with Y ⪰ 0: no such Y
    bad = _conic.solve_qp(None, np.zeros(3), np.eye(3), svec(np.diag([-1.0, 1.0])), [(0, 2)])
    assert bad.status is Status.infeasible and not bad.solved


def test_polyopt_status_is_an_enum_name():
    (x,) = po.variables(1)
    res = po.solve(x**2 - 2 * x, order=1)
    assert res.status == "optimal" and Status[res.status] is Status.optimal


def test_every_optimistix_result_maps():
    members = optx.RESULTS._name_to_item  # every member optimistix defines
    assert set(members) == set(OPTIMISTIX)
    for name, status in OPTIMISTIX.items():
        item = getattr(optx.RESULTS, name)
        assert int(from_optimistix(item)) == status
        assert int(jax.jit(from_optimistix)(item)) == status


def test_handeye_lm_reports_an_enum_member():
    def fn(y, args):
        return jnp.concatenate([y - args, 0.1 * y**2])

    _, code = he_refine._lm(fn, jnp.zeros(3), jnp.arange(3.0), 100)
    assert status_name(code) == "converged"
    _, code = he_refine._lm(fn, jnp.zeros(3), jnp.arange(3.0), 1)
    assert status_name(code) == "max_steps"
