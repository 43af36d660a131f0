"""Diagnosis / certificate and the choice of r̄, against the example of Heller, Henrion & Pajdla
(2014) and OpenCV's reference checks of the shared real data sets."""

import json
import math

import numpy as np
import pytest
from conftest import shared_set
from numpy.polynomial import polynomial as npoly

from jaxcal import InputError
from jaxcal.stability import (
    _roots,
    constraint_polynomial,
    diagnose,
    radial_polynomials,
    radius_from_fov,
    radius_from_image,
)

# OpenCV's reference scanned r on a 1e-5 grid (distortion_checks["radius_grid"])
REF_GRID_TOL = 2e-5
ROOT_TOL = 1e-9  # exact isolation vs companion eigenvalues on well-conditioned roots
HHP2014_L_L = [-0.218, -0.145, -0.048, -0.227, 0.191, -0.244]


def _reference(name):
    return json.loads((shared_set(name) / "opencv_reference.json").read_text())


def _model(dist):
    return {4: "fisheye", 5: "opencv5"}.get(len(dist), "opencv8")


def test_hhp2014_example_is_unstable():
    d = diagnose("rational-r", HHP2014_L_L, 3.0)
    assert not d.stable
    assert d.roots["f"] == pytest.approx([1.677], abs=1e-3)
    assert d.roots["g"] == pytest.approx([1.680], abs=1e-3)
    assert d.first_pole == pytest.approx(1.680, abs=1e-3)
    # independent: companion eigenvalues of the cubic numerator and denominator
    np.testing.assert_allclose(
        d.roots["f"], _roots.companion_roots_in([1, *HHP2014_L_L[:3]], 0, 3), atol=ROOT_TOL
    )
    np.testing.assert_allclose(
        d.roots["g"], _roots.companion_roots_in([1, *HHP2014_L_L[3:]], 0, 3), atol=ROOT_TOL
    )
    assert not d.check("no_pole").satisfied and not d.check("positive").satisfied
    assert d.check("no_pole").min_value < 0
    out = json.loads(json.dumps(d.to_dict()))
    assert out["certified"] is False and out["roots"]["g"] == list(d.roots["g"])
    # on [0, 1.5], before both roots, the same model is certified
    assert diagnose("rational-r", HHP2014_L_L, 1.5).stable


def test_opencv_left_rational_agrees_with_reference():
    ref = _reference("opencv_left_chessboard")
    for key in ("pinhole_default", "pinhole_rational"):
        cal = ref["calibrations"][key]
        chk = cal["distortion_checks"]
        model = _model(cal["dist"])
        rad = radius_from_image(
            model, cal["dist"], cal["K"], ref["image_size_wh"], corners="pixel_centres"
        )
        assert rad.reached
        assert rad.target == pytest.approx(
            chk["max_normalized_distorted_radius_at_image_corners"], rel=1e-12
        )
        assert rad.r_max == pytest.approx(
            chk["undistorted_radius_needed_for_image_corners"], abs=REF_GRID_TOL
        )
        d = diagnose(model, cal["dist"], rad.r_max)
        assert d.stable == chk["undistortion_monotonic_over_whole_image"] is True
        assert d.roots["f"] == () and d.roots["g"] == () and d.fold_over is None
        # the reference's positive roots are over all r > 0: compare on a huge interval
        far = diagnose(model, cal["dist"], 1e4)
        assert list(far.roots["f"]) == chk["numerator_positive_roots_r"]
        assert list(far.roots["g"]) == chk["denominator_positive_roots_r"]
        assert all(c.crosscheck_ok for c in d.checks)


def test_fisheye_set_default_fit_folds_over():
    ref = _reference("fisheye_gmsl_mono")
    cal = ref["calibrations"]["pinhole_default"]
    chk = cal["distortion_checks"]
    rad = radius_from_image(
        "opencv5", cal["dist"], cal["K"], ref["image_size_wh"], corners="pixel_centres"
    )
    assert not rad.reached and chk["undistorted_radius_needed_for_image_corners"] is None
    assert rad.branch_end == pytest.approx(
        chk["first_radius_where_d(r_d)/dr<=0 (fold-over)"], abs=REF_GRID_TOL
    )
    assert rad.branch_sup == pytest.approx(chk["max_r_d_reached_on_monotonic_branch"], rel=1e-6)
    with pytest.raises(InputError, match="cannot undistort the whole image"):
        rad.require()
    d = diagnose("opencv5", cal["dist"], 3.0)
    assert not d.stable
    assert d.fold_over == pytest.approx(2.04609, abs=REF_GRID_TOL)
    assert list(d.roots["f"]) == pytest.approx(chk["numerator_positive_roots_r"], rel=1e-12)
    # the fold-over lies inside the observed data, as the reference says
    assert chk["fold_over_inside_observed_data"]
    assert d.fold_over < chk["max_undistorted_radius_of_observed_corners"]


def test_fisheye_set_rational_and_fisheye_fits():
    ref = _reference("fisheye_gmsl_mono")
    cal = ref["calibrations"]["pinhole_rational"]
    rad = radius_from_image(
        "opencv8", cal["dist"], cal["K"], ref["image_size_wh"], corners="pixel_centres"
    )
    want = cal["distortion_checks"]["undistorted_radius_needed_for_image_corners"]
    assert rad.r_max == pytest.approx(want, rel=2e-5)  # reference grid is geometric past r = 5
    assert "fisheye" in rad.message  # 86° off axis: flagged
    assert diagnose("opencv8", cal["dist"], rad.r_max).stable
    fe = ref["calibrations"]["fisheye"]
    rad = radius_from_image(
        "fisheye", fe["dist"], fe["K"], ref["image_size_wh"], corners="pixel_centres"
    )
    assert rad.r_max == pytest.approx(
        fe["distortion_checks"]["theta_needed_for_image_corners_rad"], abs=REF_GRID_TOL
    )
    assert rad.angle_deg > 90  # past what a pinhole model can represent
    d = diagnose("fisheye", fe["dist"], rad.r_max)
    assert d.stable and fe["distortion_checks"]["first_theta_where_dtheta_d/dtheta<=0_deg"] is None


def test_isolation_matches_known_roots():
    rng = np.random.default_rng(0)
    for d in range(1, 13):
        real = np.sort(rng.uniform(-2, 3, size=rng.integers(1, d + 1)))
        real = real[np.concatenate([[True], np.diff(real) > 0.05])]
        rest = d - real.size
        cplx = [complex(rng.uniform(-2, 3), rng.uniform(0.2, 1)) for _ in range(rest // 2)]
        roots = list(real) + cplx + [z.conjugate() for z in cplx] + [5.0] * (rest % 2)
        p = np.real(npoly.polyfromroots(roots)) * rng.uniform(0.5, 2)
        got = _roots.isolate_roots(p, 0.0, 2.5)
        want = [x for x in real if 0.0 <= x <= 2.5]
        np.testing.assert_allclose(got, want, atol=1e-7)
        np.testing.assert_allclose(got, _roots.companion_roots_in(p, 0.0, 2.5), atol=1e-7)


def test_double_root_and_forced_roots():
    # exact double root at 0.5: counted once, not missed
    p = npoly.polyfromroots([0.5, 0.5, 2.0])
    assert _roots.isolate_roots(p, 0, 1) == [0.5]
    # f ≥ 1: f − 1 = r(a1 + …) has a forced root at 0, divided out
    ok = diagnose("rational-r", [0.1, 0.02, 0.0, 0.05, 0.0, 0.01], 2.0, ["f_ge_1", "g_ge_1"])
    assert ok.stable and ok.check("f_ge_1").forced_root_order == 1
    assert ok.check("f_ge_1").min_value == 0.0 and ok.check("f_ge_1").min_reduced > 0
    bad = diagnose("rational-r", [0.1, -0.2, 0.0, 0.05, 0.0, 0.01], 2.0, ["f_ge_1"])
    assert not bad.stable and bad.check("f_ge_1").roots == pytest.approx([0.5], rel=1e-12)
    # r² models: f − 1 = r²(…) → order 2
    d = diagnose("opencv5", [-0.2, 0.01, 0, 0, 0.0], 1.0, ["f_le_1", "barrel"])
    assert d.check("f_le_1").forced_root_order == 2 and d.stable


def test_division_and_polynomial_models():
    lam = -0.25  # barrel: r = r_d / (1 − 0.25 r_d²) → ∞ at r_d = 2 (a pole of g)
    assert diagnose("division", [lam], 1.9).stable
    d = diagnose("division", [lam], 3.0)
    assert not d.stable and d.first_pole == pytest.approx(2.0, rel=1e-14) and d.fold_over is None
    lam = 0.25  # pincushion: dr/dr_d ∝ 1 − λ r_d², the undistortion folds at r_d = 2
    d = diagnose("division", [lam], 3.0)
    assert not d.stable and d.first_pole is None and d.fold_over == pytest.approx(2.0, rel=1e-14)
    # polynomial-r with a fold-over: r(1 − 0.3 r) turns at r = 1/0.6
    d = diagnose("polynomial-r", [-0.3, 0.0, 0.0], 2.0)
    assert d.fold_over == pytest.approx(1 / 0.6, rel=1e-14) and d.first_zero is None
    assert not d.stable


def test_certified_survives_dense_evaluation():
    ref = _reference("opencv_left_chessboard")
    cal = ref["calibrations"]["pinhole_rational"]
    r_max = 0.99383
    d = diagnose("opencv8", cal["dist"], r_max)
    f, g = radial_polynomials("opencv8", cal["dist"])
    r = np.linspace(0, r_max, 200001)
    assert npoly.polyval(r, g).min() > 0 and npoly.polyval(r, f).min() > 0
    q = constraint_polynomial("injective", f, g)
    assert npoly.polyval(r, q).min() > 0
    assert d.check("injective").min_value == pytest.approx(npoly.polyval(r, q).min(), abs=1e-9)


def test_radius_from_fov_and_bad_input():
    assert radius_from_fov("rational-r", math.radians(90)) == pytest.approx(1.0)
    assert radius_from_fov("fisheye", math.radians(220)) == pytest.approx(math.radians(110))
    with pytest.raises(InputError, match="pinhole-based"):
        radius_from_fov("opencv8", math.radians(190))
    with pytest.raises(InputError, match="r_max"):
        diagnose("opencv8", np.zeros(8), -1.0)
    with pytest.raises(InputError, match="model must be one of"):
        diagnose("nope", [0.0], 1.0)
    with pytest.raises(InputError, match="must have 6 entries"):
        diagnose("rational-r", [0.0] * 5, 1.0)
    with pytest.raises(InputError, match="constraint must be one of"):
        diagnose("rational-r", [0.0] * 6, 1.0, ["convex"])
    with pytest.raises(InputError, match="finite"):
        diagnose("rational-r", [np.nan] + [0.0] * 5, 1.0)
