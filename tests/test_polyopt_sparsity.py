"""Correlative and term sparsity (polyopt.sparsity) and the 14-variable AX = ZB program."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares, minimize
from scipy.spatial.transform import Rotation

import jaxcal
from jaxcal import polyopt as po
from jaxcal.handeye import formulations as fm
from jaxcal.handeye import poses, synthetic
from jaxcal.polyopt import sparsity as sp

ROSENBROCK_N = 10


def _rosenbrock(n):
    """Generalised Rosenbrock (Waki, Kim, Kojima & Muramatsu 2006) on the box |x_i| ≤ 2:
    minimum 0 at (±1, 1, …, 1) (x_0 enters squared only). Divided by 1600 = 100·2⁴, its
    largest coefficient in the box-scaled variables (docs/polyopt.md, numerical advice)."""
    x = po.variables(n)
    f = sum(100 * (x[i] - x[i - 1] ** 2) ** 2 + (1 - x[i]) ** 2 for i in range(1, n)) / 1600
    return f, [4 - v * v for v in x]


# ------------------------------------------------------------------------ graphs
def _is_chordal(adj, order):
    """Perfect elimination ordering check: later neighbours of each vertex are a clique."""
    pos = {v: k for k, v in enumerate(order)}
    for v in order:
        later = [u for u in np.nonzero(adj[v])[0] if pos[u] > pos[v]]
        if not all(adj[a, b] for a in later for b in later if a != b):
            return False
    return True


def test_chordal_extension_and_cliques_of_a_cycle_and_a_chain():
    n = 6  # a 6-cycle needs 3 chords; its maximal cliques are then 4 triangles
    adj = np.zeros((n, n), bool)
    for i in range(n):
        adj[i, (i + 1) % n] = adj[(i + 1) % n, i] = True
    filled, order = sp.chordal_extension(adj)
    assert np.all(filled[adj]) and _is_chordal(filled, order)
    assert (filled.sum() - adj.sum()) // 2 == n - 3
    cliques = sp.maximal_cliques(filled, order)
    assert sorted(len(c) for c in cliques) == [3] * (n - 2)
    # running intersection: each clique meets the union of the previous ones inside one of them
    seen = set()
    for k, c in enumerate(cliques):
        inter = set(c) & seen
        assert k == 0 or any(inter <= set(p) for p in cliques[:k])
        seen |= set(c)
    f, box = _rosenbrock(5)
    got = sorted(tuple(c) for c in sp.correlative_cliques(po.make_problem(f, box)))
    assert got == [(i, i + 1) for i in range(4)]


def test_axzb_program_has_two_cliques_and_its_cost_is_the_frobenius_cost():
    sc = synthetic.make_scene(1, n_poses=6)
    A, B = (np.asarray(a) for a in poses.robot_world_sides(sc.T_base_gripper, sc.T_cam_target))
    prob = fm.axzb_problem(A, B)
    cl = sorted(tuple(c) for c in sp.correlative_cliques(po.make_problem(**prob.kwargs())))
    assert cl == [(0, 1, 2, 3, 7, 8, 9, 10), (4, 5, 6, 7, 8, 9, 10, 11, 12, 13)]
    rng = np.random.default_rng(0)
    for _ in range(3):  # any point (quaternions normalised): f = Σ‖A X − Z B‖²_F
        x = rng.normal(size=14)
        x[0:4] /= np.linalg.norm(x[0:4])
        x[7:11] /= np.linalg.norm(x[7:11])
        X, Z = fm.axzb_transforms(x)
        direct = sum(np.sum((a @ X - Z @ b) ** 2) for a, b in zip(A, B, strict=True))
        assert float(prob.objective.evaluate(x)) * prob.scale == pytest.approx(direct, rel=1e-12)


# ------------------------------------------------------------------------ relaxations
def test_one_clique_is_exactly_the_dense_relaxation():
    x1, x2, x3 = po.variables(3)
    f = x1**4 + x2**4 - x1 * x2 * x3 + x3**2 - x1
    prob = po.make_problem(f, [1 - x1**2 - x2**2 - x3**2], [x1**2 + x2**2 - 0.5])
    for sym in (None, "auto"):
        dense = po.MomentRelaxation(prob, 2, sym)
        one = sp.SparseMomentRelaxation(prob, 2, sym, cliques=[[0, 1, 2]])
        assert np.array_equal(dense.moments, one.moments)
        a, b = (r.assemble(prob.coefficient_vector()) for r in (dense, one))
        assert abs(a.A - b.A).max() == 0 and np.array_equal(a.b, b.b)
        assert np.array_equal(a.q, b.q) and dense.cone_layout == one.cone_layout


@pytest.fixture(scope="module")
def rosenbrock():
    f, box = _rosenbrock(ROSENBROCK_N)
    return f, box, po.solve(f, box, order=2, sparsity="correlative")


def test_rosenbrock_certified_per_clique_with_both_minimisers(rosenbrock):
    f, box, res = rosenbrock
    assert res.size.sparsity == "correlative"
    assert res.size.cliques == (2,) * (ROSENBROCK_N - 1)
    assert max(res.size.psd_blocks) == 6  # C(2 + 2, 2), not C(12, 2) = 66
    assert res.certified and abs(res.bound) < 1e-6
    truth = np.ones((2, ROSENBROCK_N))
    truth[0, 0] = -1
    got = res.minimizers[np.argsort(res.minimizers[:, 0])]
    np.testing.assert_allclose(got, truth, atol=1e-5)


def test_term_sparsity_is_a_smaller_valid_relaxation(rosenbrock):
    f, box, res = rosenbrock
    term = po.solve(f, box, order=2, sparsity="term")
    assert term.size.sparsity == "term"
    assert sum(s * s for s in term.size.psd_blocks) < sum(s * s for s in res.size.psd_blocks)
    assert term.bound <= 1e-6  # a lower bound on the minimum 0
    # certified by the polished first moments attaining the verified bound; the rank-one test
    # does not apply (x_0 is odd under a sign symmetry, so its moment is in no block with 1)
    assert term.bound_attained and term.certified and term.certificate == "bound_attained"
    assert not term.rank_test.passed and not term.rank_test.covered
    np.testing.assert_allclose(np.abs(term.best_point), 1.0, atol=1e-5)
    assert term.minimizers.shape == (1, ROSENBROCK_N)
    np.testing.assert_allclose(np.abs(term.minimizers[0]), 1.0, atol=1e-5)  # (±1, 1, …, 1)
    assert res.certificate == "flat_extension"


def _broyden(n):
    """Broyden tridiagonal function (Waki, Kim, Kojima & Muramatsu 2006, Section 6)
    Σ ((3 − 2x_i) x_i − x_{i−1} − 2x_{i+1} + 1)², x_0 = x_{n+1} = 0, on the box |x_i| ≤ 1
    (ours, for compactness): global minimum 0, where every residual vanishes."""
    x = po.variables(n)
    X = [0.0, *x, 0.0]
    res = [(3 - 2 * X[i]) * X[i] - X[i - 1] - 2 * X[i + 1] + 1 for i in range(1, n + 1)]
    f = sum(r**2 for r in res)
    return f / float(np.max(np.abs(f.coefficients))), [1 - v * v for v in x], res


def test_term_sparse_broyden_certified_by_the_rank_one_test_as_the_dense_route():
    """Term sparsity: the blocks holding 1 are rank one and determine every moment of the
    problem, the polished first moments attain the verified bound (the known minimum 0), and
    the minimiser is the dense relaxation's flat-extension minimiser."""
    f, box, residuals = _broyden(6)
    term = po.solve(f, box, order=2, sparsity="term")
    dense = po.solve(f, box, order=2, sparsity="none")
    assert term.size.sparsity == "term" and max(term.size.psd_blocks) < 28
    assert term.certified and term.certificate == "term_rank_one"
    rt = term.rank_test
    assert rt.passed and rt.covered and rt.determined and set(rt.ranks) == {1}
    assert -1e-6 <= term.bound <= 1e-12 and abs(term.values[0]) < 1e-9
    assert dense.certified and dense.certificate == "flat_extension"
    assert len(dense.minimizers) == 1
    np.testing.assert_allclose(term.minimizers, dense.minimizers, atol=1e-6)
    x = term.minimizers[0]
    assert np.abs([float(r.evaluate(x)) for r in residuals]).max() < 1e-4
    assert np.all(np.abs(x) <= 1)


def test_term_sparse_relaxation_that_is_not_tight_does_not_certify():
    """Henrion & Lasserre (2005): minimum −2 at (1, 2), (2, 2), (2, 3), certified by the dense
    relaxation at order 2; its one-step term relaxation at order 2 has a bound below −2.5, so
    no point attains it and nothing is certified."""
    x1, x2 = po.variables(2)
    f = -(x1 - 1) ** 2 - (x1 - x2) ** 2 - (x2 - 3) ** 2
    K = [1 - (x1 - 1) ** 2, 1 - (x1 - x2) ** 2, 1 - (x2 - 3) ** 2]
    term = po.solve(f, K, order=2, sparsity="term")
    assert term.bound < -2.5 and term.best_value >= -2 - 1e-7
    assert not term.certified and not term.bound_attained and term.certificate == "none"
    assert term.minimizers.shape == (0, 2) and "not certified" in term.message
    assert not term.rank_test.passed  # several minimisers: rank 2 on a block holding 1


def test_term_rank_one_test_uses_the_equalities_rows():
    """On the unit sphere the basis drops x² (the equality's leading monomial), so the rank-one
    products alone do not reach x⁴; the rows L_y(h x^γ) = 0 do (once h(x*) = 0 is known), and
    the term route is certified "term_rank_one" at the dense route's minimiser."""
    x, y, z = po.variables(3)
    f = 0.05 * x**4 - 0.78 * x * y - 0.46 * x * y**2 - 2.71 * x * y * z + 0.04 * x - 1.62 * y \
        + 1.11 * z
    sphere = [x * x + y * y + z * z - 1]
    dense = po.solve(f, equalities=sphere, order=2, sparsity="none")
    term = po.solve(f, equalities=sphere, order=2, sparsity="term")
    assert dense.certified and len(dense.minimizers) == 1
    assert term.certified and term.certificate == "term_rank_one"
    np.testing.assert_allclose(term.minimizers, dense.minimizers, atol=1e-6)
    assert abs(term.minimizers[0] @ term.minimizers[0] - 1) < 1e-9
    relax = sp.build_relaxation(po.make_problem(f, equalities=sphere).normalised(), 2, "auto",
                                "term")
    without = relax.rank_test(term.moments, 1, 1, po.SolveOptions().rank_tol,
                              po.SolveOptions().min_gap)  # no coefficients: no equality rows
    assert set(without.ranks) == {1} and without.covered and not without.determined
    assert not without.passed and "determine" in without.reason


def test_term_sparse_steps_on_a_ball_quartic_against_the_dense_route():
    """A sparse quartic on the unit ball: the one-step term relaxation lies 0.04 below the
    minimum (not certified), two support steps close the gap (certified by the rank-one test)
    and extract the dense route's minimiser; reference: multi-start local minimisation."""
    x, y, z = po.variables(3)
    f = -0.76 * y + 0.87 * y * z + 0.11 * y**3 * z + 0.84 * x**2 * z**2 + 0.84 * x
    ball = [1 - x * x - y * y - z * z]
    rng = np.random.default_rng(2)
    runs = [minimize(lambda p: float(f.evaluate(p)), rng.uniform(-0.6, 0.6, 3),
                     constraints=[{"type": "ineq", "fun": lambda p: 1 - p @ p}],
                     method="SLSQP", options={"ftol": 1e-15}) for _ in range(20)]
    ref = min(r.fun for r in runs if 1 - r.x @ r.x >= -1e-12)
    dense = po.solve(f, ball, order=2, sparsity="none")
    one = po.solve(f, ball, order=2, sparsity="term")
    two = po.solve(f, ball, order=2, sparsity={"kind": "term", "term_steps": 2})
    assert dense.certified and dense.values[0] == pytest.approx(ref, abs=1e-7)
    assert one.bound < ref - 0.01 and not one.certified and one.certificate == "none"
    assert two.bound <= ref + 1e-9 and two.certified and two.certificate == "term_rank_one"
    assert two.values[0] == pytest.approx(ref, abs=1e-7)
    np.testing.assert_allclose(two.minimizers, dense.minimizers, atol=1e-6)


def test_chain_problem_sparse_bound_equals_dense_and_the_minimum():
    n = 6
    x = po.variables(n)
    f = sum((x[i] + x[i + 1] - 1) ** 2 * (1 + x[i] ** 2) + 0.5 * (x[i] * x[i + 1]) ** 2
            - 0.3 * x[i] for i in range(n - 1))
    box = [1 - v * v for v in x]
    dense = po.solve(f, box, order=2, sparsity="none")
    auto = po.solve(f, box, order=2)  # "auto" takes the cliques here
    assert auto.size.sparsity == "correlative" and dense.size.sparsity == "none"
    # independent reference: the best of bounded local minimisations from random starts
    rng = np.random.default_rng(0)
    ref = min(minimize(lambda z: float(f.evaluate(z)), rng.uniform(-1, 1, n),
                       bounds=[(-1, 1)] * n).fun for _ in range(30))
    assert auto.certified and dense.certified
    assert auto.bound == pytest.approx(dense.bound, abs=1e-6)
    assert auto.values[0] == pytest.approx(ref, abs=1e-7)
    np.testing.assert_allclose(auto.minimizers, dense.minimizers, atol=1e-5)


# ------------------------------------------------------------------------ 14-variable AX = ZB
def _local_axzb(A, B, X0, Z0):
    """Independent reference: least squares on Σ‖A X − Z B‖²_F from the truth."""
    def unpack(p):
        X, Z = np.eye(4), np.eye(4)
        X[:3, :3], X[:3, 3] = Rotation.from_rotvec(p[:3]).as_matrix(), p[3:6]
        Z[:3, :3], Z[:3, 3] = Rotation.from_rotvec(p[6:9]).as_matrix(), p[9:12]
        return X, Z

    def res(p):
        X, Z = unpack(p)
        return np.concatenate([(a @ X - Z @ b)[:3].ravel() for a, b in zip(A, B, strict=True)])

    p0 = np.concatenate([Rotation.from_matrix(X0[:3, :3]).as_rotvec(), X0[:3, 3],
                         Rotation.from_matrix(Z0[:3, :3]).as_rotvec(), Z0[:3, 3]])
    sol = least_squares(res, p0, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return (*unpack(sol.x), 2 * sol.cost)


@pytest.fixture(scope="module")
def axzb_scene():
    sc = synthetic.make_scene(0, n_poses=10)
    A, B = (np.asarray(a) for a in poses.robot_world_sides(sc.T_base_gripper, sc.T_cam_target))
    return sc, A, B, _local_axzb(A, B, sc.X_true, sc.Z_true)


@pytest.mark.parametrize("sparsity", ["auto", {"kind": "term", "term_steps": 2}])
def test_axzb_14_variables_sparse_bound_attains_the_minimum(axzb_scene, sparsity):
    sc, A, B, (X_ref, Z_ref, f_ref) = axzb_scene
    sol = fm.solve_axzb_full(A, B, sparsity=sparsity)  # "auto": the two correlative cliques
    res = sol.result
    assert res.size.sparsity == ("correlative" if sparsity == "auto" else "term")
    assert res.size.cliques == (10, 8)
    # the solver's bound matches the minimum to 1e-6 of the (unit) objective scale and the
    # point read from the moments attains it: the global minimum, a global minimiser
    assert abs(sol.bound_solver - f_ref) / sol.problem.scale < 1e-6
    assert sol.bound <= f_ref * (1 + 1e-9) and sol.bound_attained
    assert sol.cost == pytest.approx(f_ref, rel=1e-7)
    np.testing.assert_allclose(sol.X, X_ref, atol=1e-6)
    np.testing.assert_allclose(sol.Z, Z_ref, atol=1e-6)
    if sparsity != "auto":  # term sparsity: the attained verified bound certifies
        assert sol.certified and res.certificate == "bound_attained"
    # and the truth within the noise (0.1° and 1 mm per pose)
    assert np.abs(sol.X[:3, 3] - sc.X_true[:3, 3]).max() < 5e-3
    assert np.abs(sol.Z[:3, :3] - sc.Z_true[:3, :3]).max() < 5e-3


def test_auto_keeps_dense_problems_dense_and_bad_input():
    x1, x2 = po.variables(2)
    f = -(x1 - 1) ** 2 - (x1 - x2) ** 2 - (x2 - 3) ** 2
    K = [1 - (x1 - 1) ** 2, 1 - (x1 - x2) ** 2, 1 - (x2 - 3) ** 2]
    rel = sp.build_relaxation(po.make_problem(f, K), 2, "auto", "auto")
    assert type(rel) is po.MomentRelaxation and rel.size.sparsity == "none"
    with pytest.raises(jaxcal.InputError, match="sparsity"):
        po.solve(f, K, order=2, sparsity="chordal")
    prob = po.make_problem(f, K)
    with pytest.raises(jaxcal.InputError, match="no clique"):
        sp.SparseMomentRelaxation(prob, 2, cliques=[[0]])
    with pytest.raises(jaxcal.InputError, match="single clique"):
        sp.SparseMomentRelaxation(prob, 2, cliques=[[0], [1]])
    coupled = po.make_problem(x1 * x2 + x1**2, [1 - x1**2, 1 - x2**2])
    with pytest.raises(jaxcal.InputError, match="share no clique"):
        sp.SparseMomentRelaxation(coupled, 2, cliques=[[0], [1]])
    with pytest.raises(jaxcal.InputError, match="kind 'term'"):
        po.solve(f, K, order=2, sparsity={"kind": "term", "steps": 2})
    with pytest.raises(jaxcal.InputError, match="term_extension"):
        sp.SparseMomentRelaxation(prob, 2, term=True, term_extension="full")


def test_axzb_hemisphere_program_through_the_sign_symmetries(axzb_scene):
    """The hemisphere program (q_w ≥ 0) solved by the sign-symmetric relaxation: the same
    minimum and minimiser as the least-squares reference, moved to the hemisphere, the bound
    below the minimum, orbit certified (formulations docstring: a fundamental domain)."""
    sc, A, B, (X_ref, Z_ref, f_ref) = axzb_scene
    sol = fm.solve_axzb_full(A, B, hemisphere=True)
    assert sol.relaxation == "symmetric" and len(sol.problem.inequalities) == 4
    assert sol.result.size.n_symmetries == 2  # the relaxation without q_w ≥ 0
    assert sol.x[0] >= 0 and sol.x[7] >= 0
    prob = po.make_problem(**sol.problem.kwargs())
    assert prob.violation(sol.x) <= 1e-7  # feasible for the hemisphere program
    assert sol.bound <= f_ref * (1 + 1e-9) and sol.bound_attained and sol.certified
    assert sol.result.orbit_certified and not sol.result.certified  # not flat at order 2
    assert abs(sol.bound_solver - f_ref) / sol.problem.scale < 1e-6
    assert sol.cost == pytest.approx(f_ref, rel=1e-7)
    np.testing.assert_allclose(sol.X, X_ref, atol=1e-6)
    np.testing.assert_allclose(sol.Z, Z_ref, atol=1e-6)
    with pytest.raises(jaxcal.InputError, match="hemisphere_relaxation"):
        fm.solve_axzb_full(A, B, hemisphere=True, hemisphere_relaxation="both")


def test_orbit_rank_test_tells_one_orbit_from_two():
    x1, x2 = po.variables(2)
    ball = [1 - x1**2 - x2**2]
    # one orbit (±a, ±b) of four minimisers: M_1 has rank 3, so not flat at order 2
    f = (x1**2 - 0.25) ** 2 + (x2**2 - 0.5) ** 2 + 0.1 * x1**2 * x2**2
    one = po.solve(f, ball, order=2)
    rng = np.random.default_rng(1)
    ref = min(minimize(lambda z: float(f.evaluate(z)), rng.uniform(-0.7, 0.7, 2),
                       constraints=[{"type": "ineq", "fun": lambda z: 1 - z @ z}]).fun
              for _ in range(20))
    assert not one.certified and one.orbit_certified and one.orbit_test.passed
    assert one.bound <= ref + 1e-9 and one.best_value == pytest.approx(ref, abs=1e-7)
    # two orbits, (±1, 0) and (0, ±1): the invariant block has rank 2
    two = po.solve(-(x1**2 - x2**2) ** 2, ball, order=2)
    assert two.bound_attained and not two.orbit_certified
    assert max(two.orbit_test.ranks[0]) == 2
