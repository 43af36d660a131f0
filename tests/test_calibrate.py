"""Planar calibration against OpenCV's results on real data and against synthetic ground truth."""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import BUNDLED_DATA, shared_set

from jaxcal import InputError
from jaxcal._status import Status
from jaxcal.calib import calibrate, core, lm, tie_matrix
from jaxcal.calib.observations import pad_observations
from jaxcal.calib.synthetic import synthetic_problem
from jaxcal.geometry import so3
from jaxcal.models import make_camera, model_from_name

RMS_RATIO = 1.001  # ours ≤ OpenCV's RMS × this
FOCAL_REL = 0.002  # fx, fy within 0.2 %
PP_PX = 0.5  # cx, cy within 0.5 px
STD_REL = 0.10  # standard deviations within 10 %
ASPECT = np.asarray(1.0)  # the fx/fy argument of the fit, as calibrate() passes it
OPENCV_KEYS = {"opencv5": "pinhole_default", "opencv8": "pinhole_rational", "fisheye": "fisheye"}


def load_corners(path):
    d = json.loads((path / "corners.json").read_text())
    O = [np.array(v["object_points"], float) for v in d["images"]]
    Q = [np.array(v["image_points"], float) for v in d["images"]]
    names = [v["file"] for v in d["images"]]
    return O, Q, tuple(d["image_size"]), names


def check_against_reference(path, model):
    O, Q, size, names = load_corners(path)
    ref = json.loads((path / "opencv_reference.json").read_text())["calibrations"][
        OPENCV_KEYS[model]
    ]
    if "K" not in ref:  # OpenCV failed on this set; fall back to its guided fit
        pytest.skip(f"no OpenCV reference for {model}")
    cal = calibrate(O, Q, size, model, view_names=names)
    assert cal.status == "converged"
    assert cal.rms_px <= ref["rms_px"] * RMS_RATIO, (cal.rms_px, ref["rms_px"])
    K, Kr = cal.K, np.array(ref["K"])
    assert abs(K[0, 0] / Kr[0, 0] - 1) < FOCAL_REL and abs(K[1, 1] / Kr[1, 1] - 1) < FOCAL_REL
    assert abs(K[0, 2] - Kr[0, 2]) < PP_PX and abs(K[1, 2] - Kr[1, 2]) < PP_PX
    per_view_ref = np.array(ref["per_view_rms_px"])
    np.testing.assert_allclose(cal.per_view_rms_px, per_view_ref, rtol=0.02, atol=0.01)
    return cal, O, Q, size


def opencv_std(O, Q, size, model):
    cv2 = pytest.importorskip("cv2")
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, np.finfo(float).eps)
    flags = {"opencv5": 0, "opencv8": cv2.CALIB_RATIONAL_MODEL}[model]
    out = cv2.calibrateCameraExtended(
        [o.astype(np.float32) for o in O],
        [q.astype(np.float32) for q in Q],
        size,
        None,
        None,
        flags=flags,
        criteria=crit,
    )
    return out[5].ravel()


@pytest.mark.parametrize("model", ["opencv5", "opencv8"])
def test_bundled_chessboard_matches_opencv(model):
    cal, O, Q, size = check_against_reference(BUNDLED_DATA / "opencv_left_chessboard", model)
    std_cv = opencv_std(O, Q, size, model)
    n = cal.model.n_coeffs
    ours = np.concatenate([cal.std_dev[:4], cal.std_dev[5:]])
    theirs = np.concatenate([std_cv[:4], std_cv[4 : 4 + n]])
    np.testing.assert_allclose(ours, theirs, rtol=STD_REL)


@pytest.mark.parametrize(
    "dataset,model",
    [
        ("fisheye_gmsl_mono", "fisheye"),
        ("fisheye_gmsl_mono", "opencv8"),
        ("fisheye_gmsl_mono", "opencv5"),
        ("handeye_kuka_1", "opencv5"),
        ("handeye_kuka_1", "opencv8"),
    ],
)
def test_shared_sets_match_opencv(dataset, model):
    check_against_reference(shared_set(dataset), model)


TRUE_K = [[600.0, 0.0, 330.0], [0.0, 605.0, 245.0], [0.0, 0.0, 1.0]]
TRUE_COEFFS = {
    "opencv5": [-0.3, 0.1, 0.001, -0.002, -0.02],
    "fisheye": [-0.03, -0.01, 0.004, -0.001],
    "rational-r": [-0.1, -0.1, 0.02, 0.1, 0.05, 0.01],
    "division": [-0.3],
}
SIZE = (640, 480)
N_VIEWS = 12
BOARD = (9, 6)  # with 12 views: the same padded size (16 × 64) as the bundled set


def truth(name):
    return make_camera(model_from_name(name), TRUE_K, TRUE_COEFFS[name])


@pytest.mark.parametrize("name", list(TRUE_COEFFS))
def test_noise_free_recovers_truth(name):
    cam = truth(name)
    sp = synthetic_problem(cam, SIZE, board=BOARD, n_views=N_VIEWS, seed=1)
    cal = calibrate(sp.object_points, sp.image_points, SIZE, name)
    assert cal.rms_px < 1e-6
    est = np.concatenate([cal.camera.intrinsics[:4], cal.camera.coeffs])
    tru = np.concatenate([cam.intrinsics[:4], cam.coeffs])
    scale = np.maximum(np.abs(tru), 1.0)  # relative for focal lengths, absolute for small coeffs
    assert np.max(np.abs(est - tru) / scale) < 1e-8
    np.testing.assert_allclose(cal.rvecs, sp.rvecs, atol=1e-8)
    np.testing.assert_allclose(cal.tvecs, sp.tvecs, atol=1e-8)


def test_noisy_rms_and_uncertainty():
    sigma = 0.3  # pixel noise per coordinate
    cam = truth("opencv5")
    inside = []
    for seed in (2, 3):
        sp = synthetic_problem(cam, SIZE, board=BOARD, n_views=N_VIEWS, seed=seed, noise_px=sigma)
        cal = calibrate(sp.object_points, sp.image_points, SIZE, "opencv5")
        N = cal.n_points
        P = 4 + 5 + 6 * N_VIEWS
        # the RMS is per point (2 coordinates): E[RMS²] = 2σ²(2N − P)/(2N)
        expected = sigma * np.sqrt(2) * np.sqrt((2 * N - P) / (2 * N))
        assert abs(cal.rms_px / expected - 1) < 0.10
        est = np.concatenate([cal.camera.intrinsics[:4], cal.camera.coeffs])
        tru = np.concatenate([cam.intrinsics[:4], cam.coeffs])
        std = np.concatenate([cal.std_dev[:4], cal.std_dev[5:]])
        inside.append(np.abs(est - tru) < 3 * std)
    assert np.all(inside)


def test_batch_equals_separate_and_isolates_bad_items():
    model = model_from_name("opencv5")
    cam = truth("opencv5")
    items = []
    for k in range(8):
        sp = synthetic_problem(cam, SIZE, board=BOARD, n_views=5 + k, seed=10 + k, noise_px=0.1)
        n_pts = 54 - 9 * (k % 3)  # drop rows of the board in some items
        items.append(([o[:n_pts] for o in sp.object_points], [q[:n_pts] for q in sp.image_points]))
    V, N = 16, 64  # the padded size calibrate() uses for these, so its program is shared
    O = np.zeros((8, V, N, 3))
    Q = np.zeros((8, V, N, 2))
    W = np.zeros((8, V, N))
    for k, (objs, imgs) in enumerate(items):
        obs = pad_observations(objs, imgs, n_max=N)
        v = len(objs)
        O[k, :v], Q[k, :v], W[k, :v] = obs.object_points, obs.image_points, obs.mask
    Q_bad = Q.copy()
    Q_bad[3, 0, 0, 0] = np.nan
    tie, _ = tie_matrix(model, ("skew",))
    opts = lm.LMOptions()
    size = jnp.broadcast_to(jnp.array(SIZE, float), (8, 2))
    batch = core.jitted_fit_batch(model)(
        jnp.asarray(O), jnp.asarray(Q_bad), jnp.asarray(W), size, jnp.asarray(tie), 1.0, opts
    )
    single = core.jitted_fit(model, False)  # the cache key calibrate() uses
    for k in range(8):
        if k == 3:
            assert int(batch.status[k]) == Status.non_finite
            continue
        # aspect as calibrate() passes it (a float64 array, not a weakly typed Python float):
        # the same compiled program as the 12-view calibrations of this file
        one = single(
            jnp.asarray(O[k]),
            jnp.asarray(Q[k]),
            jnp.asarray(W[k]),
            size[k],
            jnp.asarray(tie),
            ASPECT,
            opts,
        )
        assert int(batch.status[k]) == Status.converged
        np.testing.assert_allclose(batch.theta[k], one.theta, rtol=1e-9, atol=1e-9)
    # padding does not change the answer: item 4 (9 views of 45 points) unpadded through the
    # public API, which pads it itself (copies of real points, weight 0) where the batch has
    # zeros; 9 views pad to the 16 views of the 12-view calibrations, whose program it reuses
    cal = calibrate(*items[4], SIZE, "opencv5")
    assert len(items[4][0]) == 9 and len(items[4][0][0]) == 45
    np.testing.assert_allclose(cal.camera.intrinsics, batch.theta[4][:5], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(cal.camera.coeffs, batch.theta[4][5:], rtol=1e-9, atol=1e-9)


def test_robust_loss_and_outlier_rejection():
    cam = truth("opencv5")
    sp = synthetic_problem(cam, SIZE, board=BOARD, n_views=N_VIEWS, seed=4, noise_px=0.2)
    imgs = [q.copy() for q in sp.image_points]
    corrupted = [(1, 5), (4, 33), (7, 50)]
    for v, i in corrupted:
        imgs[v][i] += np.array([15.0, -12.0])
    names = [f"img{v:02d}.png" for v in range(N_VIEWS)]
    plain = calibrate(sp.object_points, imgs, SIZE, "opencv5", view_names=names)
    robust = calibrate(
        sp.object_points,
        imgs,
        SIZE,
        "opencv5",
        view_names=names,
        loss="cauchy",
        loss_scale_px=1.0,
        reject_outliers=5.0,
    )
    assert sorted(robust.rejected) == sorted((names[v], i) for v, i in corrupted)
    err_plain = abs(plain.K[0, 0] - TRUE_K[0][0])
    err_robust = abs(robust.K[0, 0] - TRUE_K[0][0])
    assert err_robust < err_plain
    assert robust.rms_px < 0.2 * np.sqrt(2) * 1.1


def test_fixed_parameters_stay_fixed():
    cam = truth("opencv5")
    sp = synthetic_problem(cam, SIZE, board=BOARD, n_views=N_VIEWS, seed=5, noise_px=0.2)
    cal = calibrate(
        sp.object_points,
        sp.image_points,
        SIZE,
        "opencv5",
        fix=("skew", "tangential", "k3", "aspect_ratio"),
    )
    c = np.asarray(cal.camera.coeffs)
    assert c[2] == 0 and c[3] == 0 and c[4] == 0
    assert cal.K[0, 0] == pytest.approx(cal.K[1, 1], rel=1e-15)
    assert cal.std_dev[cal.param_names.index("k3")] == 0


def _views(n=4, seed=6):
    sp = synthetic_problem(truth("opencv5"), SIZE, board=BOARD, n_views=n, seed=seed)
    return [o.copy() for o in sp.object_points], [q.copy() for q in sp.image_points]


@pytest.mark.parametrize(
    "mutate,message",
    [
        (lambda O, Q: (O[:2], Q[:2]), "at least 3"),
        (lambda O, Q: (O, Q[:-1]), "views"),
        (lambda O, Q: ([O[0][:3]] + O[1:], [Q[0][:3]] + Q[1:]), "view 0: needs at least 4"),
        (lambda O, Q: (O, [Q[0]] + [Q[1][:-1]] + Q[2:]), "view 1"),
        (
            lambda O, Q: (O, Q[:2] + [np.where(np.arange(54)[:, None] == 7, np.nan, Q[2])] + Q[3:]),
            "view 2: NaN",
        ),
        (
            lambda O, Q: (
                [O[0][::10][:, :] * np.array([1.0, 0.0, 0.0])] + O[1:],
                [Q[0][::10]] + Q[1:],
            ),
            "collinear",
        ),
    ],
)
def test_bad_input_names_the_view(mutate, message):
    O, Q = _views()
    O, Q = mutate(O, Q)
    with pytest.raises(InputError, match=message):
        calibrate(O, Q, SIZE, "opencv5")


def test_parallel_planes_rejected():
    cam = make_camera(model_from_name("opencv5"), TRUE_K, [-0.02, 0.0, 0.0, 0.0, 0.0])
    sp = synthetic_problem(cam, SIZE, board=BOARD, n_views=1, seed=7)
    R = np.asarray(so3.exp(jnp.asarray(sp.rvecs[0])))
    imgs = []
    from jaxcal.models import project

    for shift in ([0, 0, 0], [0.05, 0.02, 0.1], [-0.04, 0.03, 0.2]):
        p = sp.object_points[0] @ R.T + sp.tvecs[0] + np.array(shift)
        imgs.append(np.asarray(project(cam, jnp.asarray(p))))
    with pytest.raises(InputError, match="parallel"):
        calibrate([sp.object_points[0]] * 3, imgs, SIZE, "opencv5")


def test_unknown_names():
    O, Q = _views()
    with pytest.raises(InputError, match="model name"):
        calibrate(O, Q, SIZE, "opencv7")
    with pytest.raises(InputError, match="unknown parameter"):
        calibrate(O, Q, SIZE, "opencv5", fix=("k9",))


def _padded(name="rational-r", noise_px=0.2, seed=4):
    sp = synthetic_problem(truth(name), SIZE, board=BOARD, n_views=N_VIEWS, seed=seed,
                           noise_px=noise_px)
    obs = pad_observations(sp.object_points, sp.image_points, n_max=64)
    V = 16
    O, Q, W = np.zeros((V, 64, 3)), np.zeros((V, 64, 2)), np.zeros((V, 64))
    O[:N_VIEWS], Q[:N_VIEWS], W[:N_VIEWS] = obs.object_points, obs.image_points, obs.mask
    model = model_from_name(name)
    tie, _ = tie_matrix(model, ("skew",))
    return model, tuple(map(jnp.asarray, (O, Q, W))), jnp.asarray(tie)


def test_resumed_solve_repeats_the_uninterrupted_one():
    model, (O, Q, W), tie = _padded("opencv5")
    size = jnp.asarray(SIZE, float)
    fit = core.jitted_fit(model, False)
    full = fit(O, Q, W, size, tie, ASPECT, lm.LMOptions())
    assert int(full.status) == Status.converged and int(full.iterations) >= 4
    k = int(full.iterations) // 2
    part = fit(O, Q, W, size, tie, ASPECT, lm.LMOptions(max_iter=k))
    assert int(part.status) == Status.max_steps and int(part.iterations) == k
    rest = core.jitted_refine(model)(part.theta, part.R, part.t, O, Q, W, tie, lm.LMOptions(),
                                     part.resume)
    assert int(rest.status) == Status.converged
    assert k + int(rest.iterations) == int(full.iterations)
    np.testing.assert_allclose(rest.theta, full.theta, rtol=1e-10, atol=1e-12)
    # restarting without the damping state takes a different path (and more steps)
    cold = core.jitted_refine(model)(part.theta, part.R, part.t, O, Q, W, tie,
                                     lm.LMOptions(lambda0=1e-3))
    assert int(cold.iterations) != int(rest.iterations)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _plain_solve(model, geodesic, th0, R0, t0, O, Q, W, tie, options):
    """lm.solve on the autodiff residuals alone (no closed-form view Jacobian), compiled."""
    data = core.ViewData(O, Q, W)
    return lm.solve(core.make_residual(model), th0, R0, t0, data, tie, jnp.any(W > 0, axis=-1),
                    options, geodesic=geodesic)


def test_geodesic_acceleration_reaches_the_same_minimum():
    model, (O, Q, W), tie = _padded("rational-r")
    # the calibration's own start (core.initialise), from its compiled fit stopped before the
    # first step: the program of the 12-view rational-r calibration above
    start = core.jitted_fit(model, False)(O, Q, W, jnp.asarray(SIZE, float), tie, ASPECT,
                                   lm.LMOptions(max_iter=0))
    assert int(start.iterations) == 0
    np.testing.assert_array_equal(start.theta, start.theta_init)
    th0, R0, t0 = start.theta_init, start.R, start.t
    out = {}
    for geo in (False, True):
        out[geo] = _plain_solve(model, geo, th0, R0, t0, O, Q, W, tie,
                                lm.LMOptions(max_iter=300, dtol=0.0))
        assert int(out[geo].status) == Status.converged
    np.testing.assert_allclose(out[True].cost, out[False].cost, rtol=1e-9)
    # the coefficients lie in a flat valley (numerator and denominator nearly cancel): only
    # the cost and the intrinsics are determined to this precision, and only when both solves
    # run to rounding (dtol=0: the decrement test would stop each at its own point of the valley)
    np.testing.assert_allclose(out[True].theta[:4], out[False].theta[:4], rtol=1e-6)
    assert int(out[True].iterations) < int(out[False].iterations)
