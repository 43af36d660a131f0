"""Generalised robot-world/hand-eye calibration (jaxcal.handeye.generalised).

References: ground truth of synthetic scenes; the one-camera-one-target AX = ZB global solver
(jaxcal.handeye.globalopt); least squares over the translations at random rotations (the
Schur complement); local minimisations from random rotations (the certificate); finite
differences (the analytic Jacobians, which give the residual covariances as
jaxcal.handeye.weights.residual_covariances does).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxcal import InputError, polyopt
from jaxcal.handeye import generalised as gen
from jaxcal.handeye import globalopt, synthetic
from jaxcal.handeye.diagnostics import _inv


def _rot_err(T, T_true):
    dR = np.einsum("nji,njk->nik", T[:, :3, :3], T_true[:, :3, :3])
    return float(np.linalg.norm(Rotation.from_matrix(dR).as_rotvec(), axis=1).max())


def _trans_err(T, T_true):
    return float(np.linalg.norm(T[:, :3, 3] - T_true[:, :3, 3], axis=1).max())


def _solve(scene, **kw):
    return gen.calibrate_generalised(scene.T_base_gripper, scene.T_cam_target,
                                     scene.camera_index, scene.target_index, **kw)


@pytest.fixture(scope="module")
def exact():
    scene = gen.make_generalised_scene(0, 2, 2, 4, rot_noise_deg=0.0, trans_noise_mm=0.0,
                                       scale=0.6)
    return scene, _solve(scene, estimate_scale=True, refine_result=True)


@pytest.fixture(scope="module")
def noisy():
    scene = gen.make_generalised_scene(1, 2, 2, 5, rot_noise_deg=0.3, trans_noise_mm=3.0,
                                       scale=0.6)
    return scene, _solve(scene, estimate_scale=True, refine_result=True)


def test_noise_free_recovers_the_truth_and_the_scale(exact):
    scene, r = exact
    assert r.certified and r.certificate == "rank_one"
    for X, Z, a in ((r.global_T_gripper_cam, r.global_T_base_target, r.global_scale),
                    (r.T_gripper_cam, r.T_base_target, r.scale)):
        assert _rot_err(X, scene.X_true) < 1e-8 and _trans_err(X, scene.X_true) < 1e-8
        assert _rot_err(Z, scene.Z_true) < 1e-8 and _trans_err(Z, scene.Z_true) < 1e-8
        assert abs(a - scene.scale) < 1e-8
    assert r.cost < 1e-12 and r.bound <= r.cost + 1e-10


def test_noisy_is_certified_and_no_local_minimum_is_lower(noisy):
    scene, r = noisy
    assert r.certified and r.status == "certified"
    assert r.bound <= r.cost * (1 + 1e-6) + 1e-12
    # independent check: polish from random rotations; none goes below the certified cost
    A, B = scene.T_base_gripper, _inv(scene.T_cam_target)
    Q, _, _ = gen.cost_matrices(A, B, scene.camera_index, scene.target_index, 2, 2,
                                r.rotation_precision, r.translation_precision, True)
    rng = np.random.default_rng(7)
    for _ in range(6):
        R0 = Rotation.random(4, random_state=rng).as_matrix()
        _, val = gen._polish_rotations(Q, R0)
        assert val >= r.cost * (1 - 1e-6)
    # the estimates are close to the truth at this noise level
    assert _rot_err(r.T_gripper_cam, scene.X_true) < np.radians(0.5)
    assert _trans_err(r.T_gripper_cam, scene.X_true) < 0.01
    assert abs(r.scale - scene.scale) < 0.01
    assert r.refined and r.refine_status == "converged"
    assert r.covariance.shape == (6 * 4 + 1, 6 * 4 + 1)


def test_schur_complement_equals_least_squares_over_the_translations(noisy):
    scene, r = noisy
    A, B = scene.T_base_gripper, _inv(scene.T_cam_target)
    ci, ti = scene.camera_index, scene.target_index
    n = A.shape[0]
    kappa = np.linspace(0.5, 2.0, n)
    W = np.einsum("n,ij->nij", np.linspace(3.0, 1.0, n), np.eye(3))
    Q, T, _ = gen.cost_matrices(A, B, ci, ti, 2, 2, kappa, W, True)
    rng = np.random.default_rng(3)
    for _ in range(3):
        R = Rotation.random(4, random_state=rng).as_matrix()
        # direct: the residuals are linear in u = (t̃_X, t̃_Z, s): solve by lstsq
        rows, rhs = [], []
        for i in range(n):
            RX, RZ = R[ci[i]], R[2 + ti[i]]
            Hi = np.zeros((3, 13))
            Hi[:, 3 * ci[i] : 3 * ci[i] + 3] = A[i, :3, :3]
            Hi[:, 6 + 3 * ti[i] : 9 + 3 * ti[i]] = -np.eye(3)
            Hi[:, 12] = A[i, :3, 3]
            rows.append(np.sqrt(W[i, 0, 0]) * Hi)
            rhs.append(np.sqrt(W[i, 0, 0]) * (RZ @ B[i, :3, 3]))
        u, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
        direct = 0.0
        for i in range(n):
            RX, RZ = R[ci[i]], R[2 + ti[i]]
            direct += kappa[i] * np.sum((A[i, :3, :3] @ RX - RZ @ B[i, :3, :3]) ** 2)
            direct += W[i, 0, 0] * np.sum((rows[i] @ u / np.sqrt(W[i, 0, 0])
                                           - RZ @ B[i, :3, 3]) ** 2)
        assert gen.reduced_cost(Q, R) == pytest.approx(direct, rel=1e-9)
        rho = np.append(gen._vec(R).reshape(-1), 1.0)
        np.testing.assert_allclose(T @ rho, u, rtol=1e-8, atol=1e-10)


def test_one_camera_one_target_agrees_with_the_axzb_global_solver():
    scene = synthetic.make_scene(3, 8)
    A, B = scene.T_base_gripper, _inv(scene.T_cam_target)
    zeros = np.zeros(8, dtype=np.int64)
    for w, ref, how in ((1.0, globalopt.solve_axzb(A, B, 1.0), "sdp"),
                        (None, globalopt.solve_auto_weight("axzb", A, B), "dual")):
        r = gen.calibrate_generalised(A, scene.T_cam_target, zeros, zeros,
                                      translation_weight=w, refine_result=False,
                                      relaxation=how)
        assert r.certified and ref.certified
        np.testing.assert_allclose(r.T_gripper_cam[0], ref.X, atol=1e-8)
        np.testing.assert_allclose(r.T_base_target[0], ref.Z, atol=1e-8)
        assert r.cost == pytest.approx(ref.cost, rel=1e-6)
        assert np.sqrt(r.translation_precision[0, 0, 0]) == pytest.approx(
            ref.translation_weight, rel=1e-6)


def test_covariance_weighting_is_certified(noisy):
    scene, _ = noisy
    n = scene.T_base_gripper.shape[0]
    # the scene's noise: per-axis σ = RMS/√3 on both poses, the camera's in target units
    s_r, s_t = np.radians(0.3) / np.sqrt(3), 3e-3 / np.sqrt(3)
    Sr = np.diag(np.r_[np.full(3, s_t**2), np.full(3, s_r**2)])
    Sc = np.diag(np.r_[np.full(3, (s_t / scene.scale) ** 2), np.full(3, s_r**2)])
    Sc = np.broadcast_to(Sc, (n, 6, 6))
    r = _solve(scene, estimate_scale=True, camera_covariance=Sc, robot_covariance=Sr,
               relaxation="dual")
    assert r.certified and r.weight_rounds == 1
    assert _rot_err(r.T_gripper_cam, scene.X_true) < np.radians(0.5)
    assert abs(r.scale - scene.scale) < 0.01
    assert 0.3 < r.chi2_per_dof < 3.0  # the covariances describe the noise


def test_analytic_jacobians_match_finite_differences():
    scene = gen.make_generalised_scene(2, 1, 2, 3, rot_noise_deg=3.0, trans_noise_mm=30.0,
                                       scale=0.7)
    A, B = scene.T_base_gripper, _inv(scene.T_cam_target)
    X, Z = scene.X_true[scene.camera_index], scene.Z_true[scene.target_index]
    r, Jx, Jz, Ja, Je, Jn = gen._residual_jacobians(X, Z, A, B, 0.7)
    h = 1e-6

    def fd(f):
        cols = []
        for k in range(6):
            e = np.zeros((A.shape[0], 6))
            e[:, k] = h
            cols.append((f(e) - f(-e)) / (2 * h))
        return np.stack(cols, axis=-1)

    def res(X=X, Z=Z, A=A, B=B, a=0.7):
        return gen._discrepancy(X, Z, A, B, a)[2]

    np.testing.assert_allclose(fd(lambda e: res(X=gen._retract(X, e))), Jx, atol=1e-8)
    np.testing.assert_allclose(fd(lambda e: res(Z=gen._retract(Z, e))), Jz, atol=1e-8)
    np.testing.assert_allclose(fd(lambda e: res(A=gen._retract(A, e))), Jn, atol=1e-8)
    da = (res(a=0.7 * np.exp(h)) - res(a=0.7 * np.exp(-h))) / (2 * h)
    np.testing.assert_allclose(da, Ja, atol=1e-8)
    Bm = B.copy()
    Bm[:, :3, 3] *= 0.7

    def cam(e):  # T_cam_target = T̂ exp(ε), metric, then back to target units
        Bp = _inv(gen._retract(_inv(Bm), e))
        Bp[:, :3, 3] /= 0.7
        return res(B=Bp)

    np.testing.assert_allclose(fd(cam), Je, atol=1e-8)


def test_parametric_conic_program_equals_a_fresh_build():
    prob = gen.parametric_problem(2, gen.DEFAULT_OPTIONS)
    rng = np.random.default_rng(0)
    M = rng.normal(size=(19, 19))
    Q = M @ M.T
    build, host_fill = gen._build(2)
    fresh = polyopt.MomentRelaxation(polyopt.make_problem(**{
        "objective": polyopt.Polynomial.from_dict(
            {tuple(e): c for e, c in zip(gen._quadratic_support(2)[0],
                                          host_fill(Q)[: len(gen._quadratic_support(2)[0])],
                                          strict=True)}, 18),
        "equalities": [polyopt.Polynomial.from_dict(h, 18)
                       for h in gen.constraint_equalities(2)]}), 1)
    c = host_fill(Q)
    a, b = prob.conic(Q), fresh.assemble(c)
    assert np.array_equal(a.A.toarray(), b.A.toarray())
    assert np.array_equal(a.b, b.b) and np.array_equal(a.q, b.q)
    # the objective is ρᵀQρ
    R = Rotation.random(2, random_state=rng).as_matrix()
    x = gen._vec(R).reshape(-1)
    p = polyopt.Polynomial(gen._quadratic_support(2)[0], c[: len(gen._quadratic_support(2)[0])],
                           18)
    assert float(p.evaluate(x)) == pytest.approx(gen.reduced_cost(Q, R), rel=1e-12)
    # the equalities hold on rotations
    for h in gen.constraint_equalities(2):
        assert abs(float(polyopt.Polynomial.from_dict(h, 18).evaluate(x))) < 1e-12


def test_bad_input_is_a_clear_input_error(exact):
    scene, _ = exact
    A, Tc, ci, ti = (scene.T_base_gripper, scene.T_cam_target, scene.camera_index,
                     scene.target_index)
    with pytest.raises(InputError, match="at least 3"):
        gen.calibrate_generalised(A[:2], Tc[:2], ci[:2], ti[:2])
    with pytest.raises(InputError, match="no measurement for index"):
        gen.calibrate_generalised(A, Tc, ci, ti, n_cameras=3)
    with pytest.raises(InputError, match="integers"):
        gen.calibrate_generalised(A, Tc, ci.astype(float), ti)
    with pytest.raises(InputError, match="positive"):
        gen.calibrate_generalised(A, Tc, ci, ti, rotation_precision=-1.0,
                                  translation_precision=1.0)
    with pytest.raises(InputError, match="at most one weighting"):
        gen.calibrate_generalised(A, Tc, ci, ti, translation_weight=1.0,
                                  rotation_precision=1.0, translation_precision=1.0)
    # too few distinct poses: one camera, one target, two poses (one given twice)
    m = np.flatnonzero((ci == 0) & (ti == 0))[[0, 1, 1]]
    with pytest.raises(InputError, match="not determined"):
        gen.calibrate_generalised(A[m], Tc[m], ci[m], ti[m])
    # degenerate rotations: every camera pose rotated about one axis (z of the target)
    rng = np.random.default_rng(5)
    n = 8
    Rz = Rotation.from_rotvec(np.outer(rng.uniform(-1, 1, n), [0, 0, 1.0])).as_matrix()
    T_target_cam = np.tile(np.eye(4), (n, 1, 1))
    T_target_cam[:, :3, :3] = Rz
    T_target_cam[:, :3, 3] = rng.normal(size=(n, 3))
    X, Z = scene.X_true[0], scene.Z_true[0]
    A_deg = Z @ T_target_cam @ _inv(X)
    with pytest.raises(InputError, match="rotations are not determined"):
        gen.calibrate_generalised(A_deg, _inv(T_target_cam), np.zeros(n, np.int64),
                                  np.zeros(n, np.int64))


def test_dual_certificate_agrees_with_the_sdp_and_is_a_bound(noisy):
    scene, r = noisy
    d = _solve(scene, estimate_scale=True, relaxation="dual")
    assert d.certified and d.certificate == "dual_psd" and d.relaxation is None
    np.testing.assert_allclose(d.global_T_gripper_cam, r.global_T_gripper_cam, atol=1e-7)
    np.testing.assert_allclose(d.global_T_base_target, r.global_T_base_target, atol=1e-7)
    assert d.global_scale == pytest.approx(r.global_scale, rel=1e-7)
    assert d.bound <= d.cost and d.cost == pytest.approx(r.cost, rel=1e-7)
    # weak duality: the bound from the multipliers at any rotations is below the minimum
    A, B = scene.T_base_gripper, _inv(scene.T_cam_target)
    Q, _, _ = gen.cost_matrices(A, B, scene.camera_index, scene.target_index, 2, 2,
                                d.rotation_precision, d.translation_precision, True)
    rng = np.random.default_rng(11)
    for _ in range(5):
        R = Rotation.random(4, random_state=rng).as_matrix()
        bound, lam_min = gen.dual_certificate(Q, R)
        assert bound <= d.cost and lam_min < 0
