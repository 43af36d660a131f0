"""Extrapolation to the image corners: the automatic shape choice of the stable pipeline
(``shape="auto"``, ``jaxcal.stability.shape_choice``; ``docs/stability.md``, "Extrapolation to
the image corners").

References: radial functions of known shape written here (the decision); on the synthetic
wide-angle cases of tests/test_stability_suite.py (equidistant lens, 120–145°, board in the
central half of the image: a barrel lens) the unconstrained fit's RMS (the 1.02 bound), the
plain ``stable`` fit (the fall-back) and the true camera (the corner error, printed: on the
20-case sweep, ``benchmarks/bench_stable_extrapolation.py`` (``--rules``: the other selection
rules tried), neither it nor any rule lowered the median on both models robustly from run to
run, so it is not asserted here and the choice is not the default).
"""

import argparse

import numpy as np
import pytest
from numpy.polynomial import polynomial as npoly
from test_stability_suite import SIZE, corner_error_px, wide_angle_case

from jaxcal import InputError
from jaxcal.calib import calibrate
from jaxcal.cli._options import add_stable_arguments, stable_kwargs
from jaxcal.stability import radial_polynomials, shape_choice
from jaxcal.stability.pipeline import calibrate_stable
from jaxcal.stability.shape_choice import choose_shape, pixel_coverage

RMS_RATIO = 1.02  # the auto-constrained fit is kept at RMS ≤ this × the unconstrained fit's
SEEDS = (0,)  # suite case (rational-r: the model and padded size of the suite tests)
MODEL = "rational-r"


# ---- the decision, on radial functions of known shape (rational-r 3/3: f = 1 + a r + …)


def test_barrel_and_pincushion_recognised():
    # L = 1/(1 + 0.2 r²): barrel and decreasing on any [0, r]
    c = choose_shape("rational-r", [0, 0, 0, 0, 0.2, 0], 1.0, 0.5)
    assert c.shape == "barrel" and c.extra == ("barrel", "decreasing")
    assert c.l_edge == pytest.approx(1 / 1.2)
    # L = 1 + 0.1 r²: pincushion, increasing
    c = choose_shape("rational-r", [0, 0.1, 0, 0, 0, 0], 1.0, 0.5)
    assert c.shape == "pincushion" and c.extra == ("pincushion", "increasing")
    # opencv8 (argument r, variable r²): k1 = −0.1 → barrel
    c = choose_shape("opencv8", [-0.1, 0, 0, 0, 0, 0, 0, 0], 1.0, 0.5)
    assert c.shape == "barrel"


def test_no_choice_when_the_range_disagrees_or_little_to_extrapolate():
    # L = 1 + 0.3 r − 0.5 r²: above 1 up to r = 0.6, below after (L(1) = 0.8): the observed
    # range does not agree
    c = choose_shape("rational-r", [0.3, -0.5, 0, 0, 0, 0], 1.0, 0.5)
    assert c.shape is None and c.extra == () and "does not agree" in c.reason
    # a clear barrel, but the points reach the corners
    c = choose_shape("rational-r", [0, 0, 0, 0, 0.2, 0], 1.0, shape_choice.COVERAGE_RATIO)
    assert c.extra == () and "reach" in c.reason
    # too little distortion at the data's edge: L(1) = 1 − 0.005
    c = choose_shape("rational-r", [0, -0.005, 0, 0, 0, 0], 1.0, 0.5)
    assert c.extra == () and "no clear" in c.reason
    # a pole inside the data: g = 1 − 2 r (on the grid: L not finite; a pole between grid
    # points: L swings through it, and its rise disagrees with the barrel edge)
    c = choose_shape("rational-r", [0, 0, 0, -2.0, 0, 0], 1.0, 0.5)
    assert c.extra == () and "not finite" in c.reason
    c = choose_shape("rational-r", [0, 0, 0, -1.0 / 0.50049, 0, 0], 1.0, 0.5)
    assert c.extra == ()
    # the fisheye (θ) and division (r_d) families are left as they are
    assert choose_shape("fisheye", [-0.1, 0, 0, 0], 1.0, 0.5).extra == ()
    assert choose_shape("division", [0.3], 1.0, 0.5).extra == ()


def test_pixel_coverage_about_the_principal_point():
    K = np.array([[300.0, 0, 319.5], [0, 300.0, 239.5], [0, 0, 1]])
    q = np.array([[319.5 + 30.0, 239.5 + 40.0], [np.nan, 0.0], [319.5, 239.5]])
    data, corner = pixel_coverage(q, K, (640, 480))
    assert data == pytest.approx(50.0) and corner == pytest.approx(np.hypot(320.0, 240.0))


def test_options_and_summary_line(capsys):
    from jaxcal.cli.calibrate import _say_stability

    p = argparse.ArgumentParser()
    add_stable_arguments(p)
    assert "shape" not in stable_kwargs(p.parse_args(["--stable"]))  # the library's default
    assert stable_kwargs(p.parse_args(["--stable", "--shape", "auto"]))["shape"] == "auto"
    with pytest.raises(SystemExit):
        p.parse_args(["--shape", "sometimes"])
    with pytest.raises(InputError, match="shape"):
        calibrate_stable([np.zeros((4, 3))] * 3, [np.zeros((4, 2))] * 3, SIZE, shape="yes")
    _say_stability({"certified": True, "r_max": 2.0, "constraints": ["no_pole"], "method": "m",
                    "unconstrained_rms_px": 0.3,
                    "shape": {"chosen": ["barrel", "decreasing"], "rms_ratio": 1.0031,
                              "reason": "barrel on the whole observed range"}})
    out = capsys.readouterr().out
    assert "shape: barrel+decreasing (RMS x1.0031 of the unconstrained fit): barrel" in out


# ---- the synthetic wide-angle cases: corner error with and without the automatic choice


@pytest.fixture(scope="module")
def fits():
    """Per case: (seed, true camera, unconstrained fit, plain ``stable`` fit, auto fit)."""
    rows = []
    for seed in SEEDS:
        true_cam, prob, _fov = wide_angle_case(seed)
        unc = calibrate(prob.object_points, prob.image_points, SIZE, MODEL)
        plain = calibrate_stable(prob.object_points, prob.image_points, SIZE, MODEL,
                                 unconstrained=unc)
        auto = calibrate_stable(prob.object_points, prob.image_points, SIZE, MODEL,
                                unconstrained=unc, shape="auto")
        rows.append((seed, true_cam, unc, plain, auto))
    return rows


def test_auto_choice_certified_within_the_rms_bound_or_plain(fits):
    plain_err, auto_err = [], []
    for seed, true_cam, unc, plain, auto in fits:
        s = auto.extras["stability"]
        assert s["certified"] and s["covers_image"], (seed, s["method"])
        assert auto.rms_px <= RMS_RATIO * unc.rms_px, (seed, auto.rms_px / unc.rms_px)
        plain_err.append(corner_error_px(true_cam, plain.camera))
        auto_err.append(corner_error_px(true_cam, auto.camera))
        # the default is the plain set; the auto choice records its decision
        assert plain.extras["stability"]["shape"] is None
        assert plain.extras["stability"]["constraints"] == ["no_pole", "positive", "injective"]
        rec = s["shape"]
        assert rec["mode"] == "auto" and rec["coverage_px_ratio"] < shape_choice.COVERAGE_RATIO
        assert rec["data_radius_px"] < rec["corner_radius_px"]
        assert rec["suggested"] == ["barrel", "decreasing"]  # the true lens is barrel
        if rec["kept"]:
            assert s["constraints"] == ["no_pole", "positive", "injective", *rec["chosen"]]
            assert rec["rms_ratio"] == pytest.approx(auto.rms_px / unc.rms_px, rel=1e-12)
            # the added shape holds on the whole certified interval (dense grid, L ≤ 1 and
            # non-increasing), which the plain fit need not satisfy
            f, g = radial_polynomials(MODEL, auto.dist_coeffs)
            x = np.linspace(0.0, s["r_max"], 20001)
            L = npoly.polyval(x, f) / npoly.polyval(x, g)
            assert np.max(L) <= 1 + 1e-12 and np.max(np.diff(L)) <= 1e-12
        else:  # fell back to the plain set: the same fit as the plain call
            assert auto.rms_px == pytest.approx(plain.rms_px, rel=1e-9)
    assert np.all(np.isfinite(auto_err))
    print(f"\ncorner error px, stable {np.round(plain_err, 1)} median {np.median(plain_err):.1f}"
          f"; auto {np.round(auto_err, 1)} median {np.median(auto_err):.1f}")
