"""Hand-eye problems modelled once (parametric relaxation) and the World-Base formulation.

One scene size (N_VIEWS views of an N_POINTS board) so every jitted kernel compiles once.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import jaxcal
from jaxcal import handeye, polyopt
from jaxcal.handeye import globalopt, poses, synthetic, worldbase
from jaxcal.handeye import polynomial as hp

N_VIEWS = 10
N_POINTS = 20  # a 5 × 4 board, 4 cm squares
TRUTH_TOL = 1e-9  # noise-free: max |difference| of 4×4 entries from the truth (metres for t)
RAY_NOISE = 1e-4  # radians per axis, ~0.1 px at a 1000 px focal length
N_STARTS = 16  # brute-force reference: local minimisations (LM) from random rotations


def _board():
    g = np.stack(np.meshgrid(np.arange(5), np.arange(4), indexing="ij"), -1).reshape(-1, 2)
    g = (g - g.mean(0)) * 0.04
    return np.concatenate([g, np.zeros((N_POINTS, 1))], axis=1)


def _rays(scene, P, noise, rng):
    """Lines of sight of the board points through the scene's camera poses, perturbed."""
    pc = np.einsum("vij,nj->vni", scene.T_cam_target[:, :3, :3], P)
    pc = pc + scene.T_cam_target[:, None, :3, 3]
    r = pc / np.linalg.norm(pc, axis=-1, keepdims=True)
    return r + noise * rng.normal(size=r.shape)


def _scene(seed, setup, noise):
    sc = synthetic.make_scene(seed, N_VIEWS, rot_noise_deg=0.0, trans_noise_mm=0.0, setup=setup)
    P = _board()
    return sc, P, _rays(sc, P, noise, np.random.default_rng(seed + 100))


def _handeye_Q(kind):
    sc = synthetic.make_scene(0, N_VIEWS)
    A_p, B_p = poses.robot_world_sides(sc.T_base_gripper, sc.T_cam_target, "eye-in-hand")
    if kind == "axzb":
        Q, _ = hp.axzb_reduced(A_p, B_p, 1.3)
    else:
        Q, _ = hp.axxb_reduced(*poses.motion_pairs(A_p, B_p, "X"), 1.3)
    Q = np.asarray(Q)
    return Q / np.abs(Q).max()


def _fresh(Qs, nq):
    """The relaxation built from scratch, as jaxcal.polyopt.solve builds it."""
    prob = polyopt.make_problem(hp.quadratic_form_to_polynomial(Qs, nq),
                                equalities=hp.unit_norm_equalities(nq)).normalised()
    relax = polyopt.MomentRelaxation(prob, 2, sign_symmetry="auto")
    return prob, relax, relax.assemble(np.asarray(prob.coefficient_vector()))


@pytest.mark.parametrize("kind", ["axxb", "axzb"])
def test_parametric_conic_bitwise_equals_fresh_build(kind):
    nq = globalopt.KINDS[kind]
    Qs = _handeye_Q(kind)
    pp = globalopt.parametric_problem(kind)
    assert globalopt.parametric_problem(kind) is pp  # built once per process
    prob, relax, ref = _fresh(Qs, nq)
    got = pp.conic(Qs)
    assert pp.size == relax.size
    assert np.array_equal(pp.coefficients(Qs)[0], prob.coefficient_vector())
    for a, b in ((got.A.data, ref.A.data), (got.A.indices, ref.A.indices),
                 (got.A.indptr, ref.A.indptr), (got.b, ref.b), (got.q, ref.q)):
        assert a.shape == b.shape and np.array_equal(a, b)
    assert got.offset == ref.offset
    assert [str(c) for c in got.cones] == [str(c) for c in ref.cones]
    # the host-side fill is the traced build's, bit for bit (not only on the example data)
    assert np.array_equal(np.asarray(pp._fill(Qs)[0]), pp.coefficients(Qs)[0])


def test_host_fill_checked_against_build():
    def build(d):
        x, y = polyopt.variables(2)
        return dict(objective=x**2 + d[0] * y**2, equalities=[x + y - 1])

    def host(d):  # slots: objective (y², x²), equality (1, y, x), each sorted by exponent
        return np.array([d[0], 1.0, -1.0, 1.0, 1.0])

    d = np.array([3.0])
    pp = polyopt.ParametricProblem(build, d, host_fill=host)
    res = pp.solve(np.array([0.5]))  # min x² + y²/2 on x + y = 1: 1/3 at (1/3, 2/3)
    assert abs(res.bound - 1.0 / 3.0) <= 1e-7
    with pytest.raises(jaxcal.InputError, match="host_fill"):
        polyopt.ParametricProblem(build, d, host_fill=lambda d: host(d) * 2.0)


def test_parametric_solve_equals_fresh_solve_and_cache_keys():
    Qs = _handeye_Q("axzb")
    res = globalopt.parametric_problem("axzb").solve(Qs)
    ref = polyopt.solve(hp.quadratic_form_to_polynomial(Qs, 2),
                        equalities=hp.unit_norm_equalities(2), order=2)
    # the same conic program and Clarabel settings: the same answer, bit for bit
    assert res.bound == ref.bound and res.status == ref.status
    assert np.array_equal(res.moments, ref.moments)
    assert res.bound_attained == ref.bound_attained
    # AX = XB and World-Base share the one-quaternion shape; options are part of the key
    assert globalopt.parametric_problem("worldbase") is globalopt.parametric_problem("axxb")
    opts = polyopt.SolveOptions(solver_options={"max_iter": 150})
    p1 = globalopt.parametric_problem("axxb", opts)
    assert p1 is globalopt.parametric_problem("axxb", polyopt.SolveOptions(
        solver_options={"max_iter": 150}))
    assert p1 is not globalopt.parametric_problem("axxb")
    with pytest.raises(jaxcal.InputError, match="kind"):
        globalopt.parametric_problem("axyb")


@pytest.mark.parametrize("setup", ["eye-in-hand", "eye-to-hand"])
def test_worldbase_noise_free_recovers_truth(setup):
    sc, P, rays = _scene(3, setup, 0.0)
    s = handeye.worldbase.solve_worldbase(sc.T_base_gripper, sc.X_true, P, rays, setup=setup)
    assert s.certified and s.status == "certified"
    assert np.abs(s.Z - sc.Z_true).max() <= TRUTH_TOL
    q_true = Rotation.from_matrix(sc.Z_true[:3, :3]).as_quat(scalar_first=True)
    assert np.abs(s.q - q_true * np.sign(q_true[0])).max() <= TRUTH_TOL
    assert s.cost <= 1e-18


def _lstsq_t(A_views, X, R, P, rays, setup):
    """Direct object-space residuals at rotation R with the translation fitted by lstsq
    (numpy, independent of jaxcal's reduction). Returns (residuals, t)."""
    v = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    Pm = np.eye(3)[None, None] - v[..., :, None] * v[..., None, :]  # (V, N, 3, 3)
    AX = A_views @ X
    if setup == "eye-in-hand":  # (I − V)(R_C (R p + t) + t_C), (R_C, t_C) = (A X)⁻¹
        C = np.linalg.inv(AX)
        F = Pm @ C[:, None, :3, :3]
        g = F @ (P @ R.T)[None, :, :, None] + Pm @ C[:, None, :3, 3:]
    else:  # (I − V)(R y + t), y = A X p
        y = np.einsum("vij,nj->vni", AX[:, :3, :3], P) + AX[:, None, :3, 3]
        F = Pm
        g = Pm @ (y @ R.T)[..., None]
    F, g = F.reshape(-1, 3), g.reshape(-1)
    t = np.linalg.lstsq(F, -g, rcond=None)[0]
    return F @ t + g, t


@pytest.mark.parametrize("setup", ["eye-in-hand", "eye-to-hand"])
def test_worldbase_noisy_certified_is_the_brute_force_minimum(setup):
    sc, P, rays = _scene(5, setup, RAY_NOISE)
    Tb = sc.T_base_gripper
    s = worldbase.solve_worldbase(Tb, sc.X_true, P, rays, setup=setup)
    assert s.certified
    # the reduced quartic is the direct cost minimised over t, at any rotation
    w = np.ones((N_VIEWS, N_POINTS))
    Pv = np.broadcast_to(P, rays.shape)
    Q, T = map(np.asarray, worldbase.reduced(Tb, sc.X_true, Pv, rays, w, setup))
    rng = np.random.default_rng(7)
    for q in Rotation.random(3, random_state=rng).as_quat(scalar_first=True):
        R = Rotation.from_quat(q, scalar_first=True).as_matrix()
        r, t = _lstsq_t(Tb, sc.X_true, R, P, rays, setup)
        m = np.asarray(hp.quadratic_monomials(q))
        np.testing.assert_allclose(m @ Q @ m, r @ r, rtol=1e-10)
        np.testing.assert_allclose(T @ m, t, rtol=1e-8, atol=1e-12)
    # brute force: local minima from random rotations; none below the certified minimum
    def resid(rv):  # the rotation of Z (eye-in-hand) or of Z⁻¹ = T_cam_base (eye-to-hand)
        return _lstsq_t(Tb, sc.X_true, Rotation.from_rotvec(rv).as_matrix(), P, rays, setup)[0]

    vals = []
    for rv0 in Rotation.random(N_STARTS, random_state=rng).as_rotvec():
        sol = least_squares(resid, rv0, xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=40)
        vals.append(2 * sol.cost)
    tol = 1e-9 * max(1.0, s.cost) + 1e-6 * s.cost
    assert min(vals) >= s.cost - tol
    assert min(vals) <= s.cost + tol  # and the brute force finds it
    assert s.bound <= s.cost + tol
    # the direct cost at the solution and at the truth
    assert abs(worldbase.object_space_cost(Tb, sc.X_true, s.Z, P, rays, setup=setup)
               - s.cost) <= 1e-12
    assert s.cost <= worldbase.object_space_cost(Tb, sc.X_true, sc.Z_true, P, rays, setup=setup)
    # near the truth for ~0.1 px noise (seeds 5–7 measured: ≤ 0.026°, ≤ 0.051 mm)
    dR = Rotation.from_matrix(s.Z[:3, :3].T @ sc.Z_true[:3, :3]).magnitude()
    assert np.degrees(dR) < 0.1
    assert np.linalg.norm(s.Z[:3, 3] - sc.Z_true[:3, 3]) < 2e-4


def test_worldbase_weights_pixels_and_bad_input():
    sc, P, rays = _scene(3, "eye-in-hand", RAY_NOISE)
    Tb, X = sc.T_base_gripper, sc.X_true
    # zero weight: the point is ignored whatever its ray (a NaN filler here)
    w = np.ones((N_VIEWS, N_POINTS))
    w[2, :7] = 0.0
    bad = rays.copy()
    bad[2, :7] = np.nan
    s1 = worldbase.solve_worldbase(Tb, X, P, bad, weights=w)
    moved = rays.copy()
    moved[2, :7] = [0.3, -0.2, 1.0]
    s2 = worldbase.solve_worldbase(Tb, X, P, moved, weights=w)
    assert s1.certified and np.array_equal(s1.Z, s2.Z)
    # pixels through a calibrated pinhole camera: the rays, hence the truth
    cam = jaxcal.models.make_camera(jaxcal.models.Pinhole(), K=[[800, 0, 320], [0, 820, 240],
                                                                [0, 0, 1]])
    pc = np.einsum("vij,nj->vni", sc.T_cam_target[:, :3, :3], P) + sc.T_cam_target[:, None, :3, 3]
    px = np.asarray(jaxcal.models.project(cam, pc))
    s3 = worldbase.solve_worldbase(Tb, X, P, worldbase.rays_from_pixels(cam, px))
    assert np.abs(s3.Z - sc.Z_true).max() <= 1e-8
    with pytest.raises(jaxcal.InputError, match="rays"):
        worldbase.solve_worldbase(Tb, X, P, rays[:, :, :2])
    with pytest.raises(jaxcal.InputError, match="object_points"):
        worldbase.solve_worldbase(Tb, X, P[:5], rays)
    with pytest.raises(jaxcal.InputError, match="X"):
        worldbase.solve_worldbase(Tb, X[:3], P, rays)
    with pytest.raises(jaxcal.InputError, match="weights"):
        worldbase.solve_worldbase(Tb, X, P, rays, weights=-w)
    with pytest.raises(jaxcal.InputError, match="setup"):
        worldbase.solve_worldbase(Tb, X, P, rays, setup="eye-on-hand")
