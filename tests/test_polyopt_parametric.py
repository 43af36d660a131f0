"""Parametric problems: the jitted coefficient fill equals a rebuild, and so do the results."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

import jaxcal
from jaxcal import polyopt as po
from jaxcal.polyopt.sparsity import build_relaxation

# Clarabel answers AlmostSolved on these (minimum on a variety, low-rank optimum); its accuracy
# is relative to the size of the data, so bounds from two code paths agree to this fraction of
# the objective's largest coefficient.
DATA_RTOL = 1e-6
FILL_ATOL = 1e-12
POINT_TOL = 1e-5


_EYE = np.eye(8, dtype=np.int64)
_PROD = np.array([_EYE[i] + _EYE[4 + j] for i in range(4) for j in range(4)])  # q_i p_j
_QUARTIC = (_PROD[:, None, :] + _PROD[None, :, :]).reshape(-1, 8)


def build(A):
    """Σ_k (a_k · (q ⊗ p))² on two unit spheres: the reduced AX = ZB shape (8 variables).

    The coefficients are computed as arrays (Gram matrix AᵀA) and the polynomial built from
    (exponents, coefficients) in one step: that keeps the traced program small.
    """
    gram = A.T @ A  # works for NumPy and JAX arrays alike
    f = po.Polynomial(_QUARTIC, gram.reshape(-1), 8)
    x = po.variables(8)
    return dict(objective=f, equalities=[sum(v * v for v in x[:4]) - 1,
                                         sum(v * v for v in x[4:]) - 1])


def _instance(rng, noise=0.0):
    q = rng.normal(size=4)
    p = rng.normal(size=4)
    q, p = q / np.linalg.norm(q), p / np.linalg.norm(p)
    k = np.kron(q, p)
    A = rng.normal(size=(12, 16))
    A -= np.outer(A @ k, k)  # residuals vanish at (q, p)
    return A + noise * rng.normal(size=A.shape), q, p


@pytest.fixture(scope="module")
def parametric():
    rng = np.random.default_rng(11)
    return po.ParametricProblem(build, _instance(rng)[0], order=2)


def test_fill_equals_rebuilt_relaxation(parametric):
    A, _, _ = _instance(np.random.default_rng(12), noise=0.1)
    c, a, b, q, off = parametric.coefficients(A)
    prob = po.make_problem(**build(A))
    relax = po.MomentRelaxation(prob, 2, sign_symmetry="auto")
    ref = relax.assemble(prob.coefficient_vector())
    assert relax.size == parametric.size
    np.testing.assert_allclose(a, ref.A.data, atol=FILL_ATOL)
    np.testing.assert_array_equal(relax.a_indices, ref.A.indices)
    np.testing.assert_allclose(b, ref.b, atol=FILL_ATOL)
    np.testing.assert_allclose(q, ref.q, atol=FILL_ATOL)
    assert abs(off - ref.offset) <= FILL_ATOL


def test_parametric_results_equal_fresh_solves(parametric):
    rng = np.random.default_rng(13)
    for noise in (0.0, 0.05, 0.2):
        A, qs, ps = _instance(rng, noise)
        got = parametric.solve(A)
        ref = po.solve(**build(A), order=2)
        assert got.status in ("optimal", "optimal_inaccurate")
        scale = max(1.0, np.abs(A.T @ A).max())
        assert abs(got.bound - ref.bound) <= DATA_RTOL * scale
        if noise == 0.0:
            # noise-free: the minimum 0 is attained at (±q, ±p)
            assert got.bound_attained
            x = got.best_point
            assert min(np.linalg.norm(x[:4] - s * qs) for s in (1, -1)) <= POINT_TOL
            assert min(np.linalg.norm(x[4:] - s * ps) for s in (1, -1)) <= POINT_TOL


def test_reuse_and_fresh_solver_agree():
    rng = np.random.default_rng(14)
    A0 = _instance(rng)[0]
    fresh = po.ParametricProblem(build, A0, order=2, reuse_solver=False)
    reuse = po.ParametricProblem(build, A0, order=2, reuse_solver=True)
    for _ in range(2):
        A = _instance(rng, 0.1)[0]
        r1, r2 = fresh.solve(A), reuse.solve(A)
        assert abs(r1.bound - r2.bound) <= DATA_RTOL * max(1.0, np.abs(A.T @ A).max())


def test_changing_supports_is_an_error():
    def bad_build(d):
        x, y = po.variables(2)
        eqs = [x - d[0]] if d.shape[0] == 1 else [x - d[0], y - d[1]]
        return dict(objective=x**2 + y**2, equalities=eqs)

    pp = po.ParametricProblem(bad_build, np.array([0.5]))
    assert pp.solve(np.array([0.3])).certified
    with pytest.raises(jaxcal.InputError, match="supports"):
        pp.solve(np.array([0.3, 0.2]))


_N = 6  # a chain x_0 — x_1 — … — x_5: correlative cliques {x_i, x_i+1}
_E = np.eye(_N, dtype=np.int64)
_CHAIN = np.concatenate([np.stack([4 * _E[i], 2 * (_E[i] + _E[i + 1]), _E[i] + _E[i + 1], _E[i],
                                   2 * _E[i + 1]]) for i in range(_N - 1)])


def chain_build(d):
    """Σ_i d_i0 x_i⁴ + d_i1 x_i² x_i+1² + d_i2 x_i x_i+1 + d_i3 x_i + d_i4 x_i+1² on the box."""
    x = po.variables(_N)
    return dict(objective=po.Polynomial(_CHAIN, d.reshape(-1), _N),
                inequalities=[1 - v * v for v in x])


def _chain_data(rng):
    d = rng.normal(size=(_N - 1, 5))
    d[:, 0] = 1 + rng.uniform(size=_N - 1)
    d[:, 1] = rng.uniform(size=_N - 1)
    return d


def test_parametric_sparse_equals_a_fresh_sparse_build():
    rng = np.random.default_rng(3)
    pp = po.ParametricProblem(chain_build, _chain_data(rng), order=2, sparsity="correlative")
    assert pp.size.sparsity == "correlative" and pp.size.cliques == (2,) * (_N - 1)
    d = _chain_data(rng)
    prob = po.make_problem(**chain_build(d))
    fresh_relax = build_relaxation(prob, 2, "auto", "correlative")
    fresh = fresh_relax.assemble(prob.coefficient_vector())
    got = pp.conic(d)
    assert np.array_equal(pp.coefficients(d)[0], np.asarray(prob.coefficient_vector()))
    for a, b in ((got.A.data, fresh.A.data), (got.A.indices, fresh.A.indices),
                 (got.A.indptr, fresh.A.indptr), (got.b, fresh.b), (got.q, fresh.q)):
        assert np.array_equal(a, b)
    assert got.offset == fresh.offset and pp.relaxation.cone_layout == fresh_relax.cone_layout
    res = pp.solve(d)
    ref = po.solve(**chain_build(d), order=2, sparsity="correlative")
    assert res.status == "optimal" and res.certified
    assert abs(res.bound - ref.bound) <= 1e-9 * max(1.0, abs(ref.bound))
    # independent reference: the best bounded local minimisation from random starts
    f = prob.objective
    local = min(minimize(lambda z: float(f.evaluate(z)), rng.uniform(-1, 1, _N),
                         bounds=[(-1, 1)] * _N).fun for _ in range(20))
    assert res.bound <= local + 1e-9 and res.values[0] == pytest.approx(local, abs=1e-6)
    with pytest.raises(jaxcal.InputError, match="sparsity"):
        po.ParametricProblem(chain_build, d, order=2, sparsity="chordal")
