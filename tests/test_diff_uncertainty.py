"""Projection uncertainty against a Monte-Carlo study: refits on noise resamples, vmapped.

The same synthetic views (8 views of a 7×5 board, opencv4) are refitted on independent noise
resamples by the vmapped calibration (:func:`jaxcal.calib.core.jitted_fit_batch`). The spread
of where each refit reprojects a fixed point is the reference; the prediction is the linear
propagation ``J Σ Jᵀ`` computed from *one* noisy calibration (its own θ̂ and σ̂), as a user has it.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.calib import core, lm, synthetic
from jaxcal.calib.observations import pad_observations
from jaxcal.diff import default_tie, uncertainty
from jaxcal.diff.implicit import make_data
from jaxcal.geometry import so3
from jaxcal.models import make_camera, model_from_name, project, unproject

MC_TOL = 0.10  # 10 %: predicted vs Monte-Carlo 1σ spread
N_MC = 200  # Monte-Carlo refits (sampling error of a std ≈ 1/√(2·200) = 5 %)
N_MC_CHUNKS = 5  # the board-frame check uses 5 × 200 refits (sampling error ≈ 2 %)
NOISE_PX = 0.1
MODEL = model_from_name("opencv4")
SIZE = (640, 480)
CAMERA = make_camera(MODEL, intrinsics=[800.0, 790.0, 322.0, 236.0, 0.0],
                     coeffs=[-0.2, 0.08, 0.001, -0.0005])
TIE = jnp.asarray(default_tie(MODEL))
# reprojections (K, B, 2) of points p (K, B, 3) by each refit θ (K, P): one compiled program
# for the camera-frame and the board-frame checks
_project_refits = jax.jit(jax.vmap(lambda th, p: project(core.camera_from_theta(MODEL, th), p)))


@pytest.fixture(scope="module")
def study():
    prob = synthetic.synthetic_problem(CAMERA, SIZE, n_views=8, board=(7, 5), square=0.03,
                                       noise_px=0.0, seed=3)
    obs = pad_observations(prob.object_points, prob.image_points)
    q0 = np.asarray(obs.image_points)
    o, w = np.asarray(obs.object_points), np.asarray(obs.mask, np.float64)
    rng = np.random.default_rng(0)
    fit = core.jitted_fit_batch(MODEL)
    bo = jnp.broadcast_to(o, (N_MC,) + o.shape)
    bw = jnp.broadcast_to(w, (N_MC,) + w.shape)
    bs = jnp.broadcast_to(jnp.asarray(SIZE, jnp.float64), (N_MC, 2))
    chunks = []
    for _ in range(N_MC_CHUNKS):
        Q = q0[None] + NOISE_PX * rng.normal(size=(N_MC,) + q0.shape)
        r = fit(bo, jnp.asarray(Q), bw, bs, TIE, jnp.asarray(1.0), lm.LMOptions())
        chunks.append((Q, jax.tree_util.tree_map(np.asarray, r)))
    return prob, o, w, chunks


def _calibration(study):
    """The user's calibration: the first resample's fit, its σ̂² and covariance."""
    prob, o, w, chunks = study
    Q, r = chunks[0]
    S, res = r.reduced[0], r.residuals[0]
    free = np.any(np.asarray(TIE) != 0, axis=0)
    dof = 2 * w.sum() - free.sum() - 6 * w.shape[0]
    sigma2 = float((res**2).sum() / dof)
    cov = sigma2 * np.asarray(TIE) @ np.linalg.inv(S) @ np.asarray(TIE).T
    cov[~free], cov[:, ~free] = 0.0, 0.0
    return r.theta[0], r.R[0], r.t[0], Q[0], sigma2, cov


def _points():
    return np.vstack([uncertainty.image_centre(SIZE)[None], uncertainty.image_corners(SIZE)])


def _mc_spread(q):
    """(K, B, 2) reprojections → per-point 1σ spreads along the worst direction and RMS."""
    C = np.einsum("kbi,kbj->kij", q - q.mean(1, keepdims=True), q - q.mean(1, keepdims=True))
    C /= q.shape[1] - 1
    ev = np.linalg.eigvalsh(C)
    return np.sqrt(ev[:, -1]), np.sqrt(0.5 * ev.sum(-1))


def test_camera_frame_matches_monte_carlo(study):
    prob, o, w, chunks = study
    theta, _, _, _, _, cov = _calibration(study)
    cam_hat = core.camera_from_theta(MODEL, jnp.asarray(theta))
    pts = _points()
    pred_worst = np.asarray(uncertainty.projection_uncertainty(cam_hat, cov, pts, "worst"))
    pred_rms = np.asarray(uncertainty.projection_uncertainty(cam_hat, cov, pts, "rms"))
    ray, ok = unproject(CAMERA, jnp.asarray(pts))  # the point: fixed in the camera frame
    assert bool(jnp.all(ok))
    thetas = chunks[0][1].theta
    q = np.asarray(_project_refits(jnp.asarray(thetas),
                                   jnp.broadcast_to(ray, (thetas.shape[0],) + ray.shape)))
    mc_worst, mc_rms = _mc_spread(np.swapaxes(q, 0, 1))
    print("camera frame, worst: pred", pred_worst, "MC", mc_worst)
    print("camera frame, rms:   pred", pred_rms, "MC", mc_rms)
    np.testing.assert_allclose(pred_worst, mc_worst, rtol=MC_TOL)
    np.testing.assert_allclose(pred_rms, mc_rms, rtol=MC_TOL)
    # the summary for calibration.json reports the same numbers
    summary = uncertainty.uncertainty_summary(cam_hat, cov, SIZE)
    np.testing.assert_allclose(summary["centre"], pred_worst[0], rtol=1e-12)
    np.testing.assert_allclose(summary["corners"], pred_worst[1:], rtol=1e-12)
    assert summary["worst_on_grid"] >= max(summary["corners"]) * (1 - 1e-12)


@pytest.mark.parametrize("distance", ["typical", "infinity"])
def test_board_frame_matches_monte_carlo(study, distance):
    """mrcal's definition (point fixed relative to the boards), near and at infinity."""
    prob, o, w, chunks = study
    theta, R, t, Q0, sigma2, _ = _calibration(study)
    data = make_data(o, Q0, w, n_params=theta.shape[0])
    info = uncertainty.information(MODEL, jnp.asarray(theta), jnp.asarray(R), jnp.asarray(t),
                                   data, TIE, sigma2)
    cam_hat = core.camera_from_theta(MODEL, jnp.asarray(theta))
    pts = _points()
    d = uncertainty.typical_distance(t) if distance == "typical" else np.inf
    ray_hat, _ = unproject(cam_hat, jnp.asarray(pts))
    pred = np.asarray(uncertainty.spread(
        uncertainty.projection_covariance_boards(MODEL, info, ray_hat, d)))
    # MC: the point fixed relative to the true boards, seen by each refit through the mean of
    # the board-implied transforms
    ray, _ = unproject(CAMERA, jnp.asarray(pts))
    R_true = np.asarray(so3.exp(jnp.asarray(prob.rvecs)))
    t_true = prob.tvecs
    far = np.isinf(d)
    p = np.asarray(ray) * (1.0 if far else d)
    ts = 0.0 if far else 1.0
    back = np.einsum("vji,kvj->kvi", R_true, p[:, None, :] - ts * t_true[None])
    qs = []
    for _, r in chunks:
        moved = np.einsum("bvij,kvj->bkvi", r.R, back) + ts * r.t[:, None]
        pm = moved.mean(axis=2)
        qs.append(np.asarray(_project_refits(jnp.asarray(r.theta), jnp.asarray(pm))))
    mc_worst, _ = _mc_spread(np.swapaxes(np.concatenate(qs), 0, 1))
    print(f"board frame at {d}: pred", pred, "MC", mc_worst)
    np.testing.assert_allclose(pred, mc_worst, rtol=MC_TOL)


def test_uncertainty_map_shape_and_symmetry():
    """The map's values at its corner cells are the corner values; centre not above corners."""
    cov = np.diag([4.0, 4.0, 9.0, 9.0, 0.0, 1e-4, 1e-5, 1e-8, 1e-8])
    u, v, m = uncertainty.uncertainty_map(CAMERA, cov, SIZE, n_cols=16)
    assert m.shape == (v.size, u.size)
    # centre and corners in one call (_points(): the shape the Monte-Carlo tests compiled)
    centre_and_corners = np.asarray(uncertainty.projection_uncertainty(CAMERA, cov, _points()))
    centre, corners = float(centre_and_corners[0]), centre_and_corners[1:]
    np.testing.assert_allclose([m[0, 0], m[0, -1], m[-1, -1], m[-1, 0]], corners, rtol=1e-12)
    # isotropic, centred parameters: the principal point's 3 px dominates at the centre
    assert 3.0 <= centre <= corners.min()


def test_report_panel(study, tmp_path):
    """The heat-map panel draws through the report writer and shows the summary's numbers."""
    pytest.importorskip("matplotlib")
    from jaxcal.calib import calibrate
    from jaxcal.report import write_report
    from jaxcal.report.uncertainty import uncertainty_panel

    prob = study[0]
    noisy = [q + NOISE_PX * np.random.default_rng(1).normal(size=q.shape)
             for q in prob.image_points]
    cal = calibrate(prob.object_points, noisy, SIZE, MODEL)
    obs = pad_observations(prob.object_points, noisy)
    rep = write_report(tmp_path / "report", cal, obs, panels=[uncertainty_panel])
    assert not rep.failed_panels, rep.failed_panels
    assert (tmp_path / "report" / "uncertainty.png").is_file()
    expected = uncertainty.calibration_uncertainty(cal)
    shown = rep.numbers["uncertainty"]["projection_uncertainty_px"]
    np.testing.assert_allclose(shown["centre"], expected["centre"], rtol=1e-12)
    np.testing.assert_allclose(shown["corners"], expected["corners"], rtol=1e-12)
