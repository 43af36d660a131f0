"""Verified bounds (``PolyoptResult.bound``) against known optima; ``safe_bound`` pieces.

The 1000-instance sweep is ``benchmarks/bench_polyopt_bounds.py``; here a sample of its
seeded instances, the concave QP of Floudas & Pardalos with optimum −17, and the rigorous
eigenvalue bound against an exact reference.
"""

from __future__ import annotations

import importlib.util
import itertools
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from jaxcal import polyopt as po
from jaxcal.polyopt.safe_bound import eig_lower_bound, variable_box, verified_bound

_spec = importlib.util.spec_from_file_location(
    "bench_polyopt_bounds", Path(__file__).parents[1] / "benchmarks" / "bench_polyopt_bounds.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def floudas_pardalos_21():
    # Floudas & Pardalos, "A collection of test problems for constrained global optimization
    # algorithms" (1990), problem 2.1 (concave QP): min Σ c_i x_i − 50 Σ x_i² s.t.
    # 20x1 + 12x2 + 11x3 + 7x4 + 4x5 ≤ 40, 0 ≤ x ≤ 1; f* = −17 at (1, 1, 0, 1, 0).
    x = po.variables(5)
    c, a = [42, 44, 45, 47, 47.5], [20, 12, 11, 7, 4]
    f = sum(ci * xi for ci, xi in zip(c, x, strict=True)) - 50 * sum(xi * xi for xi in x)
    K = [40 - sum(ai * xi for ai, xi in zip(a, x, strict=True))] + list(x) + [1 - xi for xi in x]
    return f, K, np.array(c, float), np.array(a, float)


def _vertex_minimum(c, a):
    """A concave function attains its minimum over a polytope at a vertex: enumerate the
    vertices of {0 ≤ x ≤ 1, aᵀx ≤ 40} (box vertices inside, and the hyperplane's points on the
    box's edges)."""
    f = lambda x: float(c @ x - 50 * x @ x)  # noqa: E731
    best = np.inf
    n = len(c)
    for v in itertools.product((0.0, 1.0), repeat=n):
        if a @ np.array(v) <= 40:
            best = min(best, f(np.array(v)))
    for i in range(n):
        for v in itertools.product((0.0, 1.0), repeat=n - 1):
            x = np.insert(np.array(v), i, 0.0)
            t = (40 - a @ x) / a[i]
            if 0 <= t <= 1:
                x[i] = t
                best = min(best, f(x))
    return best


def test_concave_qp_verified_bound_below_minus_17():
    f, K, c, a = floudas_pardalos_21()
    fstar = _vertex_minimum(c, a)
    assert fstar == -17.0
    res = po.solve(f, K, order=2)
    assert res.status == "optimal"
    assert np.isfinite(res.bound) and res.bound <= fstar
    assert res.bound <= res.bound_solver + 1e-12
    assert res.verification is not None and "verified" in res.verification.message


@pytest.mark.parametrize("kind,count", [("box_qp", 12), ("binary_qp", 12),
                                        ("sphere_quartic", 6)])
def test_random_instances_bound_below_optimum(kind, count):
    """30 seeded instances (the benchmark's first ones): verified bound ≤ the enumerated (or
    sampled and polished) optimum, finite, certified, and close to the solver's."""
    for name, kw, fstar in bench.instances(kind, count, seed=0):
        res = po.solve(**kw)
        assert np.isfinite(res.bound), (name, res.message)
        assert res.bound <= fstar + bench.REF_RTOL * max(1.0, abs(fstar)), (name, res.bound,
                                                                             fstar)
        assert 0 <= res.bound_solver - res.bound <= 1e-6 * max(1.0, abs(fstar)), name
        assert res.certified, (name, res.message)


def test_eig_lower_bound_is_below_the_exact_minimum():
    rng = np.random.default_rng(1)
    for n in (1, 3, 8, 20):
        B = rng.normal(size=(n, n))
        Z = B @ B.T
        Z -= np.linalg.eigvalsh(Z)[0] * np.eye(n)  # singular: λ_min 0 up to rounding
        lam = eig_lower_bound(Z)
        assert lam <= 0.0 or n == 1
        assert lam >= -1e-12 * np.abs(Z).max()
    # exact reference: λ_min of [[a, c], [c, d]] in rational arithmetic, (a + d)/2 − √(...)
    Z = np.array([[1.25, 0.5], [0.5, 2.75]])  # eigenvalues 2 ± √(0.5625 + 0.25) = 2 ± 0.9014
    lam = eig_lower_bound(Z)
    exact_sq = Fraction(13, 16)  # ((a − d)/2)² + c²
    assert Fraction(2) - Fraction(lam) >= 0 and (Fraction(2) - Fraction(lam)) ** 2 >= exact_sq
    assert lam >= 2 - np.sqrt(0.8125) - 1e-14


def test_unbounded_column_with_residual_gives_no_bound():
    # min x s.t. [[1, x], [x, t]] ⪰ 0 with t a free moment: a residual on t's column cannot be
    # paid for without a bound on t, and an inexact dual is refused, not trusted
    import scipy.sparse as sp

    r2 = np.sqrt(2.0)
    A = sp.csc_matrix(np.array([[0.0, 0.0], [-r2, 0.0], [0.0, -1.0]]))  # svec: (0,0),(0,1),(1,1)
    b = np.array([1.0, 0.0, 0.0])
    q = np.array([1.0, 0.0])
    z = np.array([0.5, r2 * 0.5, 0.5 + 1e-9])  # Z = [[.5, .5], [.5, .5+1e-9]]: −bᵀz = −0.5
    layout = [("psd", 2)]
    vb = verified_bound(q, A, b, 0.0, layout, z, np.array([np.inf, np.inf]))
    assert vb.bound == -np.inf and "unbounded" in vb.message
    # with bounds |x| ≤ 1, |t| ≤ 1 the bound is finite and at most the true minimum −1
    # (x = −1, t = 1; x² ≤ t ≤ 1), though −bᵀz = −0.5 claims more
    vb = verified_bound(q, A, b, 0.0, layout, z, np.array([1.0, 1.0]))
    assert np.isfinite(vb.bound) and vb.bound <= -1.0


def test_variable_box_propagates_linear_constraints():
    x1, x2, x3 = po.variables(3)
    prob = po.make_problem(x1, [x1, 2 - x1, x2, x3, 3 - x3, 4 - x1 - x2 - x3,
                                1 - (x3 - 2) ** 2])
    lo, hi = variable_box(prob)
    assert (lo[0], hi[0]) == (0, 2)
    # (x3 − 2)² ≤ 1 (√ rounded up) and x3 ≤ 3; then x2 ≤ 4 − x1 − x3 ≤ 3 (and x2 ≥ 0)
    assert 1 - 1e-15 <= lo[2] < 1 and hi[2] == 3
    assert lo[1] == 0 and 3 < hi[1] <= 3 + 1e-15
    assert all(isinstance(v, Fraction) for v in lo[1:] + hi[1:])


def _bareiss_minors_positive(Q):
    """All leading principal minors of the rational matrix Q are > 0 (Sylvester's criterion),
    by fraction-free Bareiss elimination: an exact reference independent of the LDLᵀ."""
    M = [row[:] for row in Q]
    prev = Fraction(1)
    for k in range(len(M)):
        if M[k][k] <= 0:  # M[k][k] is the (k+1)-th leading minor
            return False
        for i in range(k + 1, len(M)):
            for j in range(k + 1, len(M)):
                M[i][j] = (M[i][j] * M[k][k] - M[i][k] * M[k][j]) / prev
        prev = M[k][k]
    return True


def test_exact_sos_certificate_of_chained_rosenbrock_expands_exactly():
    # f − γ = pᵀ G' p with p = Wᵀ m: expanded in rational arithmetic it must equal f − γ
    # coefficient by coefficient; G' ≻ 0 by Sylvester's criterion; γ ≤ f* = 0 (at x = 1)
    from jaxcal.polyopt.exact_sos import exact_sos_bound

    x = po.variables(4)
    f = sum(100 * (x[i + 1] - x[i] ** 2) ** 2 + (1 - x[i]) ** 2 for i in range(3))
    E, c = np.asarray(f.exponents), np.asarray(f.coefficients, np.float64)
    es = exact_sos_bound(E, c, [1e-12, -1e-9, -1e-8, -1e-7])
    assert np.isfinite(es.bound) and -1e-7 <= es.bound <= 0.0, es.message
    W, G = es.W, es.gram
    poly: dict = {}
    N = es.basis.shape[0]
    for a in range(N):  # Σ_ab (W G Wᵀ)_ab m_a m_b
        for b in range(N):
            v = sum((int(W[a, i]) * G[i][j] * int(W[b, j]) for i in range(W.shape[1])
                     for j in range(W.shape[1])), Fraction(0))
            key = tuple(es.basis[a] + es.basis[b])
            poly[key] = poly.get(key, Fraction(0)) + v
    target = {tuple(e): Fraction(float(v)) for e, v in zip(E, c, strict=True)}
    zero = (0, 0, 0, 0)
    target[zero] = target.get(zero, Fraction(0)) - Fraction(es.bound)
    keys = set(poly) | set(target)
    assert all(poly.get(k, 0) == target.get(k, 0) for k in keys)
    assert _bareiss_minors_positive(G)
    # the monomials outside half the Newton polytope (x4², x1x4, ...) are not in the basis
    assert not any(b[3] == 2 or (b[3] == 1 and b[:3].sum()) for b in es.basis)


def test_exact_sos_refuses_motzkin():
    # the Motzkin polynomial x⁴y² + x²y⁴ − 3x²y² + 1 ≥ 0 is not a sum of squares, nor is it
    # plus any constant (Motzkin 1967): no certificate may be found for any γ
    from jaxcal.polyopt.exact_sos import exact_sos_bound

    E = np.array([[4, 2], [2, 4], [2, 2], [0, 0]])
    c = np.array([1.0, 1.0, -3.0, 1.0])
    es = exact_sos_bound(E, c, [-1e-3, -1.0, -100.0])
    assert es.bound == -np.inf, es.message
