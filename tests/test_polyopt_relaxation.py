"""The moment relaxation: independent cvxpy model, svec layout, symmetry, sizes, bad input."""

from __future__ import annotations

import itertools
from math import comb

import numpy as np
import pytest

import jaxcal
from jaxcal import polyopt as po
from jaxcal._status import CLARABEL

BOUND_RTOL = 1e-6  # ours vs cvxpy's model of the same relaxation
SVEC_ATOL = 1e-12

cp = pytest.importorskip("cvxpy")


# --------------------------------------------------------------- independent cvxpy modelling
def _monos(n, d):
    return [a for k in range(d + 1) for a in itertools.product(range(k + 1), repeat=n)
            if sum(a) == k]


def _cvxpy_bound(n, order, f, ineqs=(), eqs=(), mats=()):
    """The order-`order` moment relaxation written directly in cvxpy from dict polynomials."""
    moms = sorted(set(_monos(n, 2 * order)))
    y = cp.Variable(len(moms))
    idx = {a: i for i, a in enumerate(moms)}

    def L(poly, shift=(0,) * 0):
        return sum(c * (1.0 if sum(e) == 0 and not shift else 1.0) *
                   y[idx[tuple(int(a + b) for a, b in zip(e, shift or (0,) * n, strict=False))]]
                   for e, c in poly.items())

    def mul(p, q):
        out = {}
        for (e1, c1), (e2, c2) in itertools.product(p.items(), q.items()):
            e = tuple(a + b for a, b in zip(e1, e2, strict=False))
            out[e] = out.get(e, 0.0) + c1 * c2
        return out

    def deg(p):
        return max(sum(e) for e in p)

    cons = [y[idx[(0,) * n]] == 1]

    def loc(poly_entries, m, t):
        basis = _monos(n, t)
        rows = []
        for bi in basis:
            for a in range(m):
                row = []
                for bj in basis:
                    for b in range(m):
                        mono = {tuple(p + q for p, q in zip(bi, bj, strict=False)): 1.0}
                        row.append(L(mul(mono, poly_entries[a][b])))
                rows.append(row)
        M = cp.bmat([[cp.reshape(e, (1, 1), order="F") if not isinstance(e, (int, float))
                      else np.array([[e]]) for e in r] for r in rows])
        return M

    one = {(0,) * n: 1.0}
    M = loc([[one]], 1, order)
    cons.append(0.5 * (M + M.T) >> 0)
    for g in ineqs:
        Mg = loc([[g]], 1, order - (deg(g) + 1) // 2)
        cons.append(0.5 * (Mg + Mg.T) >> 0)
    for h in eqs:
        for gam in _monos(n, 2 * order - deg(h)):
            cons.append(L(mul({gam: 1.0}, h)) == 0)
    for G in mats:
        dG = max(deg(p) for r in G for p in r)
        MG = loc(G, len(G), order - (dG + 1) // 2)
        cons.append(0.5 * (MG + MG.T) >> 0)
    prob = cp.Problem(cp.Minimize(L(f)), cons)
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == "optimal", prob.status
    return prob.value


def _random_poly(rng, n, d, scale=1.0):
    return {e: float(rng.normal()) * scale for e in _monos(n, d)}


def _instances():
    rng = np.random.default_rng(7)
    out = []
    for n, order, fdeg in [(2, 2, 4), (3, 2, 4), (2, 3, 6)]:
        f = _random_poly(rng, n, fdeg)
        ball = {(0,) * n: 1.0, **{tuple(2 * int(i == j) for j in range(n)): -1.0
                                  for i in range(n)}}
        out.append((f"ball-n{n}-o{order}", n, order, f, [ball], [], []))
    # an inequality, an equality through a point of the ball, and a 2×2 PMI
    n = 2
    f = _random_poly(rng, n, 4)
    ball = {(0, 0): 1.0, (2, 0): -1.0, (0, 2): -1.0}
    h = _random_poly(rng, n, 2)
    x0 = np.array([0.3, -0.2])
    h[(0, 0)] -= sum(c * np.prod(x0 ** np.array(e)) for e, c in h.items())
    g = {(0, 0): 0.5, (1, 0): 1.0, (1, 1): -1.0}
    out.append(("ineq-eq", n, 2, f, [ball, g], [h], []))
    G = [[{(0, 0): 1.0, (2, 0): -1.0}, {(1, 0): 0.5, (0, 1): 0.3}],
         [{(1, 0): 0.5, (0, 1): 0.3}, {(0, 0): 1.0, (0, 2): -1.0}]]
    out.append(("pmi", n, 2, f, [ball], [], [G]))
    return out


@pytest.mark.parametrize("case", _instances(), ids=lambda c: c[0])
def test_bound_matches_independent_cvxpy_model(case):
    _, n, order, f, ineqs, eqs, mats = case
    ref = _cvxpy_bound(n, order, f, ineqs, eqs, mats)
    for sym, scaling in [(None, None), ("auto", "auto")]:
        res = po.solve(f, ineqs, eqs, mats, order=order, sign_symmetry=sym, scaling=scaling)
        assert res.status in ("optimal", "optimal_inaccurate")
        assert abs(res.bound - ref) <= BOUND_RTOL * max(1.0, abs(ref)), (sym, res.bound, ref)


# --------------------------------------------------------------- structure
def _svec(M):
    """Clarabel's svec written from its definition: upper triangle by columns, √2 off-diagonal."""
    out = []
    for j in range(M.shape[0]):
        for i in range(j + 1):
            out.append(M[i, j] * (1.0 if i == j else np.sqrt(2.0)))
    return np.array(out)


def test_rows_are_svec_of_moment_and_localising_matrices():
    x, y = po.variables(2)
    g = 1 - x**2 - 2 * y**2 + x * y
    prob = po.make_problem(x**4 + y, [g])
    relax = po.MomentRelaxation(prob, order=2)
    conic = relax.assemble(prob.coefficient_vector())
    rng = np.random.default_rng(3)
    mom = relax.moment_vector(rng.normal(size=relax.free.size))
    s = conic.b - conic.A @ mom[relax.free]
    M = relax.moment_matrix(mom)
    # localising matrix of g at order 1, from its definition L(g v vᵀ)
    v = relax.moments[:3]
    Lg = np.zeros((3, 3))
    for (e, c) in g.to_dict().items():
        Lg += c * mom[relax.index(v[:, None, :] + v[None, :, :] + np.array(e))]
    expected = np.concatenate([_svec(M), _svec(Lg)])
    assert relax.cone_layout == [("psd", 6), ("psd", 3)]
    np.testing.assert_allclose(s, expected, atol=SVEC_ATOL)
    # objective row: q·x + offset = L(x⁴ + y)
    val = conic.q @ mom[relax.free] + conic.offset
    np.testing.assert_allclose(val, mom[relax.index(np.array([4, 0]))] +
                               mom[relax.index(np.array([0, 1]))], atol=SVEC_ATOL)


def test_size_is_reported_before_solving_robot_world_scale():
    x = po.variables(14)
    f = sum((x[i] * x[(i + 1) % 14]) ** 2 for i in range(14))
    prob = po.make_problem(f, [4 - sum(v * v for v in x)])
    relax = po.MomentRelaxation(prob, 2, sign_symmetry=None)
    assert relax.size.n_moments == comb(14 + 4, 14) == 3060
    assert relax.size.moment_matrix_side == comb(16, 14) == 120
    assert relax.size.psd_blocks == (120, 15)
    assert "3060 moments" in str(relax.size)


def test_sign_symmetry_splits_blocks_and_keeps_the_bound():
    # quaternion-like: quartic even in q, on the unit sphere (the hand-eye AX = XB shape)
    rng = np.random.default_rng(5)
    q = po.variables(4)
    quads = [q[i] * q[j] for i in range(4) for j in range(i, 4)]
    f = sum(sum(float(c) * m for c, m in zip(rng.normal(size=10), quads, strict=False)) ** 2
            for _ in range(5))
    sphere = sum(v * v for v in q) - 1
    full = po.solve(f, equalities=[sphere], order=2, sign_symmetry=None)
    red = po.solve(f, equalities=[sphere], order=2, sign_symmetry="auto")
    grp = po.solve(f, equalities=[sphere], order=2, sign_symmetry=[[0, 1, 2, 3]])
    assert red.size.n_unknowns < full.size.n_unknowns
    assert max(red.size.psd_blocks) < max(full.size.psd_blocks)
    for r in (red, grp):
        assert abs(r.bound - full.bound) <= BOUND_RTOL * max(1.0, abs(full.bound))
    # the minimiser of a quartic in q is ±q*: the bound is attained by best_point
    assert red.bound_attained
    np.testing.assert_allclose(np.linalg.norm(red.best_point), 1.0, atol=1e-7)


def test_user_scaling_is_an_exact_change_of_variables():
    x, y = po.variables(2)
    f = (x - 1) ** 2 * (y + 2) ** 2 + x * y
    K = [9 - x**2 - y**2]
    ref = po.solve(f, K, order=3, scaling=None)
    for box in [([-3.0, -3.0], [3.0, 3.0]), ([-3.5, -3.0], [3.0, 3.5])]:
        other = po.solve(f, K, order=3, scaling=box)
        assert abs(ref.bound - other.bound) <= BOUND_RTOL * max(1.0, abs(ref.bound))
        np.testing.assert_allclose(other.minimizers, ref.minimizers, atol=1e-6)


def test_infeasible_problem_reports_infeasible():
    x, y = po.variables(2)
    res = po.solve(x + y, inequalities=[-1 - x**2 - y**2])
    assert res.status == "infeasible" and res.bound == np.inf and not res.certified
    assert res.next_order is None


def test_every_clarabel_status_has_an_outcome():
    import clarabel

    names = [a for a in dir(clarabel.SolverStatus) if not a.startswith("_")]
    assert set(names) <= set(CLARABEL)
    assert {s.name for s in CLARABEL.values()} == {"optimal", "optimal_inaccurate", "infeasible",
                                                   "unbounded", "numerical_trouble"}


# --------------------------------------------------------------- bad input
def test_bad_input_errors():
    x, y = po.variables(2)
    with pytest.raises(jaxcal.InputError, match=r"inequalities\[0\]"):
        po.solve({(2, 0): 1.0, (0, 2): 1.0}, inequalities=[{(0, 0, 1): 1.0}])
    with pytest.raises(jaxcal.InputError, match="same length"):
        po.solve({(2, 0): 1.0, (0, 0, 2): 1.0})
    with pytest.raises(jaxcal.InputError, match="symmetric"):
        po.solve(x**2 + y**2, matrix_inequalities=[[[1 - x**2, x], [y, 1 - y**2]]])
    with pytest.raises(jaxcal.InputError, match="square"):
        po.solve(x**2 + y**2, matrix_inequalities=[[[1 - x**2, x]]])
    with pytest.raises(jaxcal.InputError, match=r"at least 2.*inequalities\[0\] half-degree 2"):
        po.solve(x**2 + y**2, inequalities=[1 - x**4 - y**4], order=1)
    with pytest.raises(jaxcal.InputError, match="at least 3"):
        po.solve(x**6 + y**2, order=2)
    with pytest.raises(jaxcal.InputError, match="positive integer"):
        po.solve(x**2 + y**2, order=2.5)
    with pytest.raises(jaxcal.InputError, match="not even"):
        po.solve(x**2 + y, sign_symmetry=[[1]])
    with pytest.raises(jaxcal.InputError, match="objective"):
        po.solve([1.0, 2.0])
    with pytest.raises(jaxcal.InputError, match="wrap it"):
        po.solve(x**2, matrix_inequalities=[[1 - x**2, x], [x, 1 - y**2]])
