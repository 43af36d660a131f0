"""The seeded synthetic wide-angle suite (issue 4, "must show"), a few cases.

True camera: equidistant fisheye (coefficients 0) with a 120–145° diagonal field of view, 640×480,
the board seen only in the central half of the image (``region=0.5``), 0.3 px noise. Fitted with
``rational-r`` (3/3). References: the true camera (corner rays), a dense evaluation of f, g and
the injectivity polynomial, and the undistortion of a pixel grid over the whole image. The full
sweep (20 cases, opencv8, OpenCV's own rational fit) is ``benchmarks/bench_stable.py``. Also the
bundled chessboard (13 views of 9×6 like these cases, rational-r: the same compiled programs).
"""

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import BUNDLED_DATA
from numpy.polynomial import polynomial as npoly
from test_stability_pipeline import _check_real, _diagnose_parser

from jaxcal.calib.synthetic import synthetic_problem
from jaxcal.cli.diagnose import main_diagnose
from jaxcal.models import Camera, make_camera, model_from_name, project, undistort_pixels, unproject
from jaxcal.stability import diagnose, image_corners, radial_polynomials, radius_from_image
from jaxcal.stability.pipeline import calibrate_stable

SIZE = (640, 480)
SEEDS = (0, 1, 2, 3)
RMS_RATIO = 1.02  # stable RMS ≤ 1.02 × unconstrained (issue)
UNSTABLE_FRACTION = 1 / 3  # the unconstrained fit fails in at least a third of the cases
DENSE_POINTS = 20001
GRID_STEP_PX = 16
ROUNDTRIP_PX = 1e-6  # undistort → distort on the certified model, pixels


def wide_angle_case(seed: int):
    rng = np.random.default_rng(seed)
    fov = math.radians(rng.uniform(120.0, 145.0))
    w, h = SIZE
    f = math.hypot(w, h) / 2 / (fov / 2)  # equidistant: the image corner is at θ = fov/2
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    cam = make_camera(model_from_name("fisheye"), K, np.zeros(4))
    prob = synthetic_problem(cam, SIZE, n_views=13, region=0.5, noise_px=0.3, seed=seed,
                             board=(9, 6))
    return cam, prob, fov


def corner_error_px(true_cam: Camera, fit_cam: Camera) -> float:
    """Largest pixel distance, over the 4 image corners, between a corner and the projection of
    its true ray through the fitted camera."""
    q = jnp.asarray(image_corners(SIZE))
    rays, ok = unproject(true_cam, q)
    assert bool(jnp.all(ok))
    q_fit = np.asarray(project(fit_cam, rays))
    e = np.linalg.norm(q_fit - np.asarray(q), axis=-1)
    return float(np.max(np.where(np.isfinite(e), e, np.inf)))


def pixel_grid():
    w, h = SIZE
    u, v = np.meshgrid(np.arange(-0.5, w, GRID_STEP_PX), np.arange(-0.5, h, GRID_STEP_PX))
    return np.stack([u.ravel(), v.ravel()], axis=-1)


def dense_minima(model, coeffs, r_max):
    f, g = radial_polynomials(model, coeffs)
    x = np.linspace(0.0, r_max, DENSE_POINTS)
    xf = npoly.polymul([0.0, 1.0], f)
    q = npoly.polysub(npoly.polymul(npoly.polyder(xf), g), npoly.polymul(xf, npoly.polyder(g)))
    phi = x * npoly.polyval(x, f) / npoly.polyval(x, g)
    return (npoly.polyval(x, g).min(), npoly.polyval(x, f).min(), npoly.polyval(x, q).min(),
            phi)


@pytest.fixture(scope="module")
def fits():
    """Per case: seed, true camera, problem, fov, the plain (unconstrained) rational-r fit and
    the stable one; the stable pipeline is handed that fit as its step 1 (``unconstrained``)
    instead of computing the same calibration again."""
    from jaxcal.calib import calibrate

    rows = []
    for seed in SEEDS:
        true_cam, prob, fov = wide_angle_case(seed)
        unc = calibrate(prob.object_points, prob.image_points, SIZE, "rational-r")
        cal = calibrate_stable(prob.object_points, prob.image_points, SIZE, "rational-r",
                               unconstrained=unc)
        rows.append((seed, true_cam, prob, fov, unc, cal))
    return rows


@pytest.fixture(scope="module")
def suite(fits):
    return [(seed, true_cam, prob, fov, cal) for seed, true_cam, prob, fov, _unc, cal in fits]


@pytest.fixture(scope="module")
def unconstrained(fits):
    """The plain (unconstrained) rational-r fit of every case, by seed."""
    return {seed: unc for seed, *_, unc, _cal in fits}


def test_unconstrained_rational_fit_fails_often(suite, unconstrained):
    unstable = [s for s, *_, cal in suite if not cal.extras["stability"]["unconstrained_certified"]]
    print(f"\nunconstrained rational-r not certified on the image: {len(unstable)}/{len(suite)}")
    assert len(unstable) >= math.ceil(UNSTABLE_FRACTION * len(suite))
    # and the tear is real: pixels of the image without a valid inverse under that fit
    seed, true_cam, prob, fov, cal = next(r for r in suite if r[0] == unstable[0])
    unc = unconstrained[seed]
    res = undistort_pixels(unc.camera, jnp.asarray(pixel_grid()))
    print(f"seed {seed}: {int(np.sum(~np.asarray(res.converged)))} grid pixels without inverse")
    d = diagnose("rational-r", unc.dist_coeffs, cal.extras["stability"]["unconstrained_r_max"])
    assert not d.stable and (d.first_pole or d.first_zero or d.fold_over) is not None


def test_stable_fit_certified_on_the_whole_image(suite):
    for seed, _true_cam, _prob, _fov, cal in suite:
        s = cal.extras["stability"]
        assert s["certified"] and s["covers_image"], (seed, s["method"], s["fallback_reason"])
        assert all(v == [] for v in s["roots"].values())
        assert cal.rms_px <= RMS_RATIO * s["unconstrained_rms_px"], (seed, cal.rms_px)
        # independent re-check: the exact certificate and the corners' radius recomputed ...
        d = diagnose("rational-r", cal.dist_coeffs, s["r_max"])
        assert d.stable
        rad = radius_from_image("rational-r", cal.dist_coeffs, cal.K, SIZE)
        assert rad.reached and rad.r_max <= s["r_max"]
        # ... a dense evaluation that never crosses the bound, the map reaching the corners ...
        gmin, fmin, qmin, phi = dense_minima("rational-r", cal.dist_coeffs, s["r_max"])
        assert gmin > 0 and fmin > 0 and qmin > 0
        assert np.all(np.diff(phi) > 0) and phi[-1] >= rad.target
        # ... and every pixel of the image undistorts and round-trips
        q = pixel_grid()
        res = undistort_pixels(cal.camera, jnp.asarray(q))
        assert bool(jnp.all(res.converged)), seed
        back = np.asarray(project(cal.camera, jnp.concatenate(
            [res.p, jnp.ones(res.p.shape[:-1] + (1,))], axis=-1)))
        assert np.max(np.abs(back - q)) < ROUNDTRIP_PX


def test_report_corner_errors(suite, unconstrained):
    """Error against the true distortion at the image corners, both fits (reported)."""
    unc_err, st_err = [], []
    for seed, true_cam, _prob, _fov, cal in suite:
        unc = unconstrained[seed]
        unc_err.append(corner_error_px(true_cam, unc.camera))
        st_err.append(corner_error_px(true_cam, cal.camera))
        assert np.isfinite(st_err[-1])
    for name, e in (("unconstrained", unc_err), ("stable", st_err)):
        print(f"\ncorner error px, {name:14s} {np.round(e, 1)} median {np.median(e):.1f}")


def test_bundled_chessboard_certified(tmp_path, capsys):
    """The bundled chessboard (tests/test_stability_pipeline.py's real-data check): 13 views of
    9×6 fitted with rational-r, the model and padded size of the cases above."""
    cal = _check_real(BUNDLED_DATA / "opencv_left_chessboard")
    from jaxcal.io import write_calibration_json

    path = tmp_path / "calibration.json"
    write_calibration_json(path, cal)
    stored = json.loads(path.read_text())
    assert stored["stability"]["certified"] is True
    # the written file passes `jaxcal diagnose` on the image, with the same constraints
    args = _diagnose_parser().parse_args(
        [str(path), "--constraints", ",".join(stored["stability"]["constraints"])])
    assert main_diagnose(args) == 0
    assert "certified stable" in capsys.readouterr().out
