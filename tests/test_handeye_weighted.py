"""Hand-eye weighted by each pose's uncertainty (jaxcal.handeye.weights).

The PnP covariance against finite differences, the propagation against the SE(3) adjoint, the
weighted estimate against the unweighted one and OpenCV on seeded scenes with corner noise,
and the predicted covariance of X against a Monte Carlo over noise draws of one scene. Every
scene has N_VIEWS views of one board (one compilation per kernel for the file).
"""

import json
import warnings

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxcal
from jaxcal import handeye, models
from jaxcal.calib.observations import make_observations
from jaxcal.geometry import se3
from jaxcal.handeye import corners, poses, weights
from jaxcal.handeye.synthetic import _perturb

N_VIEWS = 15
PIXEL_NOISE = 0.5  # px per coordinate
K = np.array([[820.0, 0.0, 330.0], [0.0, 815.0, 245.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.12, 0.05, 1e-3, -5e-4, 0.0])
N_TRIALS = 10  # scenes for the median comparison
N_DRAWS = 24  # noise draws of one scene for the Monte Carlo


def _camera():
    return models.make_camera(models.OpenCV(5), K, DIST)


def _board(cols=8, rows=6, sq=0.04):
    i = np.arange(cols * rows)
    pts = np.stack([(i % cols) * sq, (i // cols) * sq, np.zeros(i.size)], 1)
    return pts - np.array([(cols - 1) * sq / 2, (rows - 1) * sq / 2, 0.0])


def _pixels(T_cam_target, obj):
    p = np.einsum("vij,nj->vni", T_cam_target[:, :3, :3], obj) + T_cam_target[:, None, :3, 3]
    return np.asarray(models.project(_camera(), p))


def _noisy(sc, rng):
    """PnP poses, their covariances and the observations of ``sc`` with pixel noise."""
    obj = _board()
    img = _pixels(sc.T_cam_target, obj) + PIXEL_NOISE * rng.normal(size=(N_VIEWS, len(obj), 2))
    obs = make_observations([obj] * N_VIEWS, list(img))
    cp = corners.estimate_camera_poses(_camera(), obs)
    return obs, cp.T_cam_target, weights.camera_pose_covariance(_camera(), obs, cp.T_cam_target)


def _errors(T, T_true):
    rot = Rotation.from_matrix(T[:3, :3].T @ T_true[:3, :3]).magnitude()
    return np.degrees(rot), 1e3 * np.linalg.norm(T[:3, 3] - T_true[:3, 3])


def _opencv_X(Tb, Tc):
    out = []
    for m in (cv2.CALIB_HAND_EYE_TSAI, cv2.CALIB_HAND_EYE_PARK, cv2.CALIB_HAND_EYE_HORAUD,
              cv2.CALIB_HAND_EYE_ANDREFF, cv2.CALIB_HAND_EYE_DANIILIDIS):
        R, t = cv2.calibrateHandEye(Tb[:, :3, :3], Tb[:, :3, 3:], Tc[:, :3, :3], Tc[:, :3, 3:],
                                    method=m)
        X = np.eye(4)
        X[:3, :3], X[:3, 3] = R, t[:, 0]
        out.append(X)
    return out


def _adjoint(T):
    """SE(3) adjoint in the (rho, omega) order: ``T exp(ξ) T⁻¹ = exp(Ad_T ξ)``."""
    R, t = T[:3, :3], T[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    A = np.zeros((6, 6))
    A[:3, :3], A[:3, 3:], A[3:, 3:] = R, tx @ R, R
    return A


@pytest.fixture(scope="module")
def trials():
    """N_TRIALS seeded eye-in-hand scenes, exact robot poses, noisy corners."""
    out = []
    for seed in range(N_TRIALS):
        sc = handeye.make_scene(seed, N_VIEWS, 0.0, 0.0)
        out.append((sc, *_noisy(sc, np.random.default_rng(100 + seed))))
    return out


def test_pnp_covariance_is_gauss_newton_with_finite_differences(trials):
    sc, obs, Tc, pc = trials[0]
    obj, img = np.asarray(obs.object_points[0]), np.asarray(obs.image_points[0])
    cam = _camera()

    def res(T):
        p = obj @ T[:3, :3].T + T[:3, 3]
        return (np.asarray(models.project(cam, p)) - img).ravel()

    h = 1e-7
    def at(e):
        return res(Tc[0] @ np.asarray(se3.exp(e)))

    J = np.stack([(at(h * e) - at(-h * e)) / (2 * h) for e in np.eye(6)], axis=1)
    r_all = (_pixels(Tc, obj) - np.asarray(obs.image_points)).ravel()
    s2 = r_all @ r_all / (r_all.size - 6 * N_VIEWS)
    assert pc.sigma_px == pytest.approx(np.sqrt(s2), rel=1e-10)
    assert 0.9 * PIXEL_NOISE < pc.sigma_px < 1.1 * PIXEL_NOISE  # the noise drawn
    np.testing.assert_allclose(pc.covariance[0], s2 * np.linalg.inv(J.T @ J), rtol=1e-5)
    # anisotropic and correlated: the reason for weighting
    ev = np.linalg.eigvalsh(pc.covariance[0][:3, :3])
    assert ev[-1] > 10 * ev[0]


def test_residual_covariance_is_the_adjoint_propagation(trials):
    sc = trials[1][0]
    A_p, B_p = (np.asarray(a) for a in poses.robot_world_sides(sc.T_base_gripper, sc.T_cam_target))
    rng = np.random.default_rng(0)
    M = rng.normal(size=(N_VIEWS, 6, 6))
    Sc = np.einsum("nij,nkj->nik", M, M) * 1e-6
    Sr = weights.robot_covariance(0.02, 0.1)
    S = weights.residual_covariances(sc.X_true, sc.Z_true, A_p, B_p, "eye-in-hand", Sc, Sr)
    # exact data: D_i = I, so r = ε (camera, eye-in-hand) + Ad_{(X B'_i⁻¹)⁻¹} η (robot)
    for i in range(N_VIEWS):
        Ad = _adjoint(np.linalg.inv(sc.X_true @ np.linalg.inv(B_p[i])))
        np.testing.assert_allclose(S[i], Sc[i] + Ad @ Sr @ Ad.T, rtol=1e-9, atol=1e-18)
    # eye-to-hand: B'_i = T_cam_target_i, r = −Ad_{B'_i} ε + Ad_{(X B'_i⁻¹)⁻¹} η
    sc = handeye.make_scene(1, N_VIEWS, 0.0, 0.0, setup="eye-to-hand")
    A_p, B_p = (np.asarray(a) for a in poses.robot_world_sides(
        sc.T_base_gripper, sc.T_cam_target, "eye-to-hand"))
    S = weights.residual_covariances(sc.X_true, sc.Z_true, A_p, B_p, "eye-to-hand", Sc, Sr)
    for i in range(N_VIEWS):
        Ac = _adjoint(B_p[i])
        Ad = _adjoint(np.linalg.inv(sc.X_true @ np.linalg.inv(B_p[i])))
        np.testing.assert_allclose(S[i], Ac @ Sc[i] @ Ac.T + Ad @ Sr @ Ad.T, rtol=1e-9,
                                   atol=1e-18)


def _solve_all(sc, obs, Tc, pc):
    """(weighted, isotropic, best OpenCV) errors of X, each from the same poses."""
    Tb = sc.T_base_gripper
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", jaxcal.JaxcalWarning)
        w = handeye.calibrate(Tb, Tc, method="shah", refine_result=True,
                              camera_covariance=pc.covariance)
        u = handeye.calibrate(Tb, Tc, method="shah", refine_result=True)
    return w, u, [_errors(X, sc.X_true) for X in _opencv_X(Tb, Tc)]


def test_weighted_beats_unweighted_and_opencv_in_median(trials):
    ew, eu, ecv = [], [], []
    for sc, obs, Tc, pc in trials:
        w, u, cv = _solve_all(sc, obs, Tc, pc)
        assert w.weighting == "pose_covariance" and u.weighting == "isotropic"
        assert w.refined and w.status == "ok"
        ew.append(_errors(w.X, sc.X_true))
        eu.append(_errors(u.X, sc.X_true))
        ecv.append(cv)
    mw, mu = np.median(ew, axis=0), np.median(eu, axis=0)
    best_cv = np.median(ecv, axis=0).min(axis=0)  # per statistic, the best OpenCV method
    assert np.all(mw <= mu), (mw, mu)
    assert np.all(mw <= 0.95 * best_cv), (mw, best_cv)


def test_covariance_of_X_consistent_with_monte_carlo():
    """One scene, N_DRAWS pixel-noise draws: the errors' Mahalanobis distances under the
    predicted covariance average 6 (χ² with 6 degrees of freedom) and the empirical covariance
    has the predicted size."""
    sc = handeye.make_scene(7, N_VIEWS, 0.0, 0.0)
    rng = np.random.default_rng(7)
    d2, errs, covs, chi2 = [], [], [], []
    for _ in range(N_DRAWS):
        obs, Tc, pc = _noisy(sc, rng)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", jaxcal.JaxcalWarning)
            r = handeye.calibrate(sc.T_base_gripper, Tc, method="shah", refine_result=True,
                                  camera_covariance=pc.covariance)
        xi = np.asarray(se3.log(np.linalg.inv(r.X) @ sc.X_true))  # X_true = X exp(ξ)
        d2.append(xi @ np.linalg.solve(r.covariance_X, xi))
        errs.append(xi)
        covs.append(r.covariance_X)
        chi2.append(r.chi2_per_dof)
    assert 6 / 1.6 < np.mean(d2) < 6 * 1.6, np.mean(d2)  # mean of 24 χ²₆: 6 ± 0.7
    assert 0.6 < np.median(chi2) < 1.5
    E, C = np.cov(np.array(errs).T, bias=True), np.mean(covs, axis=0)
    for block in (slice(0, 3), slice(3, 6)):  # translation, rotation
        ratio = np.trace(E[block, block]) / np.trace(C[block, block])
        assert 0.4 < ratio < 2.5, ratio


def test_calibrate_corners_weighted_default_and_robot_covariance():
    sc = handeye.make_scene(3, N_VIEWS, 0.0, 0.0, setup="eye-to-hand")
    rng = np.random.default_rng(3)
    Tb = _perturb(rng, sc.T_base_gripper, 0.02, 0.1e-3)
    obs, Tc, pc = _noisy(sc, rng)
    cam = _camera()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", jaxcal.JaxcalWarning)
        r = handeye.calibrate_corners(Tb, cam, obs, setup="eye-to-hand", refine_result=True)
        Sr = weights.robot_covariance(0.02 / np.sqrt(3), 0.1 / np.sqrt(3))
        rr = handeye.calibrate_corners(Tb, cam, obs, setup="eye-to-hand", refine_result=True,
                                       robot_covariance=Sr)
    # without a robot covariance: the chain reprojection minimum, weighted covariance
    assert r.weighting == "pose_covariance" and r.corners.reprojection_refined
    ref = handeye.refine_reprojection(r.X, r.Z, Tb, cam, obs.object_points, obs.image_points,
                                      setup="eye-to-hand")
    assert abs(ref.rms_px - r.corners.chain_rms_px) < 1e-9
    np.testing.assert_allclose(r.corners.camera_covariance.covariance, pc.covariance, rtol=1e-9)
    # with one: the generalised least squares of both pose sets, the same as from the poses
    assert not rr.corners.reprojection_refined and rr.weighting == "pose_covariance"
    A_p, B_p = poses.robot_world_sides(Tb, Tc, "eye-to-hand")
    w = weights.refine_weighted(rr.X, rr.Z, A_p, B_p, "eye-to-hand", pc.covariance, Sr)
    np.testing.assert_allclose(w.X, rr.X, atol=1e-6)  # one more round moves it by ~1e-7
    C = w.covariance * max(1.0, w.chi2_per_dof)  # inflated when χ²/dof > 1
    np.testing.assert_allclose(rr.covariance, C, rtol=1e-3, atol=1e-4 * np.abs(C).max())
    assert 0.3 < rr.chi2_per_dof < 3.0
    d = json.loads(json.dumps(rr.to_json()))
    assert d["weighting"] == "pose_covariance" and np.shape(d["covariance_X"]) == (6, 6)
    assert d["pnp_sigma_px"] == pytest.approx(pc.sigma_px)
    # the old pipeline stays available
    u = handeye.calibrate_corners(Tb, cam, obs, setup="eye-to-hand", weighted=False)
    assert u.weighting == "isotropic" and u.chi2_per_dof is None


def test_bad_covariances_rejected(trials):
    sc, obs, Tc, pc = trials[0]
    Tb = sc.T_base_gripper
    with pytest.raises(jaxcal.InputError, match="camera_covariance"):
        handeye.calibrate(Tb, Tc, refine_result=True, camera_covariance=pc.covariance[:-1])
    with pytest.raises(jaxcal.InputError, match="replaces"):
        handeye.calibrate(Tb, Tc, refine_result=True, camera_covariance=pc.covariance,
                          rotation_loss="l1")
    with pytest.raises(jaxcal.InputError, match="semi-definite"):
        handeye.calibrate(Tb, Tc, camera_covariance=-pc.covariance)
    with pytest.raises(jaxcal.InputError, match="singular"):
        weights.whitening(np.zeros((2, 6, 6)))
    with pytest.raises(jaxcal.InputError, match="at least one"):
        weights.refine_weighted(sc.X_true, sc.Z_true, Tb, Tc)


def test_estimated_robot_noise_recovers_the_drawn_level(trials):
    """Robot noise 0.1°, 1 mm RMS (per axis /√3) on top of the corner noise: the estimated
    isotropic robot covariance is near the drawn level — the rotation well, the translation
    loosely (15 poses, where the camera's depth noise and the lever arm of the robot's rotation
    noise dominate the translation residuals: over 8 robot-noise draws of this scene its RMS
    estimate ranged 0.33–1.05 mm for 1 mm drawn) — and it maximises the likelihood it is
    defined by."""
    sc, obs, Tc, pc = trials[2]
    rng = np.random.default_rng(5)
    Tb = _perturb(rng, sc.T_base_gripper, 0.1, 1e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", jaxcal.JaxcalWarning)
        r = handeye.calibrate(Tb, Tc, method="shah", refine_result=True,
                              camera_covariance=pc.covariance, robot_covariance="estimate")
    s_t = 1e3 * np.sqrt(r.robot_covariance[0, 0])
    s_r = np.degrees(np.sqrt(r.robot_covariance[3, 3]))
    assert 0.25 < s_t / (1.0 / np.sqrt(3)) < 2.0, s_t
    assert 0.6 < s_r / (0.1 / np.sqrt(3)) < 1.6, s_r
    A_p, B_p = (np.asarray(a) for a in poses.robot_world_sides(Tb, Tc))
    est = weights.estimate_robot_covariance(r.X, r.Z, A_p, B_p, "eye-in-hand", pc.covariance)
    np.testing.assert_allclose(est, r.robot_covariance, rtol=0.05, atol=1e-18)

    def nll(Sr):
        S = weights.residual_covariances(r.X, r.Z, A_p, B_p, "eye-in-hand", pc.covariance, Sr)
        D = np.linalg.inv(r.Z)[None] @ A_p @ r.X[None] @ np.linalg.inv(B_p)
        res = np.concatenate([D[:, :3, 3], Rotation.from_matrix(D[:, :3, :3]).as_rotvec()], 1)
        return sum(x @ np.linalg.solve(c, x) + np.linalg.slogdet(c)[1]
                   for x, c in zip(res, S, strict=True))

    for f in (np.diag([1.2] * 3 + [1.0] * 3), np.diag([1.0] * 3 + [1.2] * 3),
              np.diag([0.8] * 3 + [1.0] * 3), np.diag([1.0] * 3 + [0.8] * 3)):
        assert nll(est) <= nll(est @ f)
