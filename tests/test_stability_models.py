"""The whole-image certificate for every model, and the fall-back order (docs/stability.md).

References, independent of the pipeline: the fold radius of ``r_d = r(1 + k1 r²)`` in closed
form (``r_f = 1/√(−3 k1)``, ``r_d(r_f) = 2 r_f / 3``), numpy's roots of ``r(1 + k1 r²) = ρ``, the
image corners' normalised radius ``|K⁻¹ q|`` computed here, a dense grid of the fitted
``θ_d′(θ)`` (fisheye) and of the division model's ``g`` and ``q = 1 − λ r_d²``.
"""

import json
import math

import numpy as np
import pytest
from numpy.polynomial import polynomial as npoly

from jaxcal.calib.synthetic import synthetic_problem
from jaxcal.models import (
    Division,
    Fisheye,
    OpenCV,
    Pinhole,
    RationalRadial,
    make_camera,
    model_from_name,
)
from jaxcal.stability import pipeline
from jaxcal.stability.constraints import expand
from jaxcal.stability.pipeline import (
    ConstraintsNotMet,
    calibrate_stable,
    fallback_chain,
    image_certificate,
    model_label,
)

SIZE = (640, 480)
F_PX = 300.0
DENSE = 20001
RHO = math.hypot(320.0, 240.0) / F_PX  # the outer corners' |K⁻¹q| for K centred at (319.5, 239.5)


def _corner_rho(K) -> float:
    """Largest normalised radius of the 640×480 outer corners under K (independent of jaxcal)."""
    q = np.array([[-0.5, -0.5], [639.5, -0.5], [-0.5, 479.5], [639.5, 479.5]])
    K = np.asarray(K, float)
    y = (q[:, 1] - K[1, 2]) / K[1, 1]
    x = (q[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return float(np.max(np.hypot(x, y)))


def _opencv5_theta(k1: float) -> np.ndarray:
    return np.array([F_PX, F_PX, 319.5, 239.5, 0.0, k1, 0.0, 0.0, 0.0, 0.0])


# ----------------------------------------------------------------------------- the certificate


@pytest.mark.parametrize("delta", [1e-4, 1e-7])
def test_roots_just_inside_the_image_are_not_certified(delta):
    """``r_d = r(1 + k1 r²)`` folds at ``r_f`` with ``r_d(r_f) = ρ(1 − δ)``, just below the
    corners: the corners have no undistorted radius, so not certified, even on an interval the
    diagnosis passes ([0, 0.999 r_f]) and whatever the optimiser's interval."""
    model = OpenCV(n=5)
    r_f = 1.5 * RHO * (1 - delta)
    k1 = -1.0 / (3.0 * r_f**2)
    theta = _opencv5_theta(k1)
    names = expand(None)
    for r_bar in (0.999 * r_f, 1.001 * r_f, 2.0 * r_f):
        d, r_cert, covers, corner_r = image_certificate(model, theta, SIZE, names, r_bar)
        assert not covers and corner_r is None and r_cert == r_bar
        fam = pipeline.radial_family("opencv5")
        verdict = pipeline._verdict(d, fam, r_cert, covers, corner_r, "m", None)
        assert verdict["certified"] is False
        assert d.stable == (r_bar < r_f)  # the exact fold at r_f = 1/√(−3 k1)
    assert d.fold_over == pytest.approx(r_f, rel=1e-9)


def test_roots_just_outside_the_image_are_certified_on_the_image():
    """The fold just beyond the corners (``r_d(r_f) = ρ(1 + 1e-4)``): the corners' radius lies
    just before ``r_f``, and the image is certified there even when the optimiser's interval
    runs past the fold (its own diagnosis fails)."""
    model = OpenCV(n=5)
    r_f = 1.5 * RHO * (1 + 1e-4)
    k1 = -1.0 / (3.0 * r_f**2)
    theta = _opencv5_theta(k1)
    names = expand(None)
    d, r_cert, covers, corner_r = image_certificate(model, theta, SIZE, names, 1.2 * r_f)
    roots = npoly.polyroots([-RHO, 1.0, 0.0, k1])  # r + k1 r³ = ρ
    r_c = min(v.real for v in roots if abs(v.imag) < 1e-12 and v.real > 0)
    assert corner_r == pytest.approx(r_c, rel=1e-9) and r_c < r_f
    assert covers and d.stable and corner_r <= r_cert < r_f
    x = np.linspace(0.0, r_cert, DENSE)
    assert np.min(1 + 3 * k1 * x**2) > 0  # d r_d / dr > 0 up to the corners
    fam = pipeline.radial_family("opencv5")
    assert pipeline._verdict(d, fam, r_cert, covers, corner_r, "m", None)["certified"] is True
    # the optimiser's interval past the fold is not certified by itself
    assert not pipeline.diagnose("opencv5", theta[5:], 1.2 * r_f, names).stable


@pytest.mark.parametrize("lam, reached", [(0.62, False), (-0.3, True), (-0.6, False)])
def test_division_corner_radius_on_the_increasing_branch(lam, reached):
    """``r = r_d/(1 + λ r_d²)`` folds at ``r_d = 1/√λ`` (λ > 0) and has its pole there too
    (λ < 0): the corners (``r_d = ρ = 4/3``) are reached only before it."""
    K = np.array([[F_PX, 0.0, 319.5], [0.0, F_PX, 239.5], [0.0, 0.0, 1.0]])
    rad = pipeline.radius_from_image("division", [lam], K, SIZE)
    assert rad.reached is reached and rad.target == pytest.approx(RHO, rel=1e-12)
    assert rad.branch_end == pytest.approx(1 / math.sqrt(abs(lam)), rel=1e-9)
    assert (rad.r_max is None) is (not reached)


def test_fisheye_corner_past_pi_is_not_reached():
    """θ_d = θ (equidistant) with the corners at θ_d = 4 rad: no ray has that angle."""
    K = np.array([[100.0, 0.0, 319.5], [0.0, 100.0, 239.5], [0.0, 0.0, 1.0]])
    rad = pipeline.radius_from_image("fisheye", np.zeros(4), K, SIZE)
    assert rad.target == pytest.approx(4.0, rel=1e-12)
    assert not rad.reached and rad.r_max is None and "past π" in rad.message
    K[0, 0] = K[1, 1] = 150.0
    ok = pipeline.radius_from_image("fisheye", np.zeros(4), K, SIZE)
    assert ok.reached and ok.r_max == pytest.approx(4.0 / 1.5, rel=1e-9)


# ----------------------------------------------------------------------------- fall-back order


def test_fallback_chain_order():
    def labels(model):
        return [(step, model_label(m)) for step, m in fallback_chain(model)]

    assert labels(OpenCV(n=4)) == [
        ("larger degree", "opencv5"), ("other radial variable", "rational-r 3/3"),
        ("fisheye family", "fisheye"), ("division family", "division")]
    assert labels(OpenCV(n=8))[0] == ("other radial variable", "rational-r 3/3")
    assert labels(RationalRadial(3, 3, "r"))[:2] == [
        ("larger degree", "rational-r 4/4"), ("other radial variable", "rational-r2 3/3")]
    assert labels(RationalRadial(3, 0, "r2"))[:2] == [
        ("larger degree", "polynomial-r2 4"), ("other radial variable", "polynomial-r 3")]
    assert labels(Fisheye()) == [("division family", "division")]
    assert labels(Division()) == [("fisheye family", "fisheye")]
    assert labels(Pinhole()) == [("fisheye family", "fisheye"), ("division family", "division")]


def _fisheye_case(seed=0):
    """Suite case ``seed`` of tests/test_stability_suite.py: an equidistant lens, 120–145°."""
    rng = np.random.default_rng(seed)
    fov = math.radians(rng.uniform(120.0, 145.0))
    f = math.hypot(*SIZE) / 2 / (fov / 2)
    K = np.array([[f, 0.0, (SIZE[0] - 1) / 2], [0.0, f, (SIZE[1] - 1) / 2], [0.0, 0.0, 1.0]])
    cam = make_camera(model_from_name("fisheye"), K, np.zeros(4))
    return synthetic_problem(cam, SIZE, n_views=13, region=0.5, noise_px=0.3, seed=seed,
                             board=(9, 6)), fov


@pytest.fixture(scope="module")
def fell_back():
    """opencv8 on a wide-angle case with the pinhole limit lowered to 50° (the corners sit at
    60–72° off axis): opencv8 cannot be met, the fall-back fits the fisheye family."""
    prob, fov = _fisheye_case(0)
    mp = pytest.MonkeyPatch()
    mp.setattr(pipeline, "MAX_PINHOLE_ANGLE_DEG", 50.0)
    try:
        cal = calibrate_stable(prob.object_points, prob.image_points, SIZE, "opencv8")
    finally:
        mp.undo()
    return cal, fov


def test_fallback_taken_and_reported(fell_back, tmp_path):
    cal, _ = fell_back
    s = cal.extras["stability"]
    fb = s["fallback"]
    assert cal.model.name == "fisheye" and s["certified"] and s["covers_image"]
    assert fb["taken"] and fb["requested_model"] == "opencv8" and fb["model"] == "fisheye"
    outcomes = [(r["step"], r["model"], r["outcome"]) for r in fb["steps"]]
    assert outcomes == [("requested", "opencv8", "not met"),
                        ("other radial variable", "rational-r 3/3", "skipped"),
                        ("fisheye family", "fisheye", "certified")]
    assert "past 50°" in fb["steps"][0]["reason"] and "past 50°" in fb["steps"][1]["reason"]
    assert "fisheye family" in fb["note"]
    from jaxcal.io import write_calibration_json

    path = tmp_path / "calibration.json"
    write_calibration_json(path, cal)
    stored = json.loads(path.read_text())
    assert stored["model"] == "fisheye" and stored["stability"]["fallback"]["taken"] is True


def test_fallback_printed_by_the_command_line(fell_back, capsys):
    from jaxcal.cli.calibrate import _say_stability

    _say_stability(fell_back[0].extras["stability"])
    out = capsys.readouterr().out
    assert "stability: certified" in out
    assert "stability fall-back: opencv8 could not be certified on the whole image" in out
    # a stability section with missing figures prints n/a, not a TypeError
    _say_stability({"certified": False, "r_max": None, "unconstrained_rms_px": None,
                    "constraints": ["no_pole"], "method": "m"})
    assert "NOT certified on [0, n/a]" in capsys.readouterr().out


def test_uncertainty_panel_with_none_figures(fell_back, monkeypatch):
    """A summary whose centre, worst value and two corners are None (pixels the fitted model
    cannot unproject) draws its panel with n/a, not a TypeError."""
    from jaxcal.report import uncertainty as panel_mod
    from jaxcal.report.data import ReportData

    cal = fell_back[0]
    summary = {"centre": None, "corners": [1.0, None, 2.0, None], "worst_on_grid": None}
    grid = (np.linspace(0, 639, 4), np.linspace(0, 479, 3), np.full((3, 4), np.nan))
    monkeypatch.setattr(panel_mod, "calibration_uncertainty", lambda c: summary)
    monkeypatch.setattr(panel_mod, "uncertainty_map", lambda *a, **k: grid)
    panel = panel_mod.uncertainty_panel(ReportData(cal, (), (), ()))
    assert "centre n/a, worst n/a" in panel.figure.axes[0].get_title()


def test_warm_start_failure_falls_back_with_a_note(fell_back):
    """The refusal "the warm start found no opencv8 distortion ..." becomes a fall-back: the
    next steps are tried in order and the note names the reason (a stub stands for the fits
    that fail; the fisheye fit is the real one of the fixture)."""
    fisheye_cal = fell_back[0]
    why = ("the warm start found no opencv8 distortion satisfying ['no_pole', 'positive', "
           "'injective'] on [0, 6.43] (Clarabel status Solved); try fewer constraints")

    def fit(model):
        if model.name == "fisheye":
            return fisheye_cal
        raise ConstraintsNotMet(why if model.name == "opencv8" else f"{model.name}: not met")

    cal = pipeline._with_fallback(OpenCV(n=8), fit)
    fb = cal.extras["stability"]["fallback"]
    assert [(r["model"], r["outcome"]) for r in fb["steps"]] == [
        ("opencv8", "not met"), ("rational-r 3/3", "not met"), ("fisheye", "certified")]
    assert fb["taken"] and why in fb["note"] and fb["steps"][0]["reason"] == why


def test_fallback_off_or_nothing_certified_raises():
    def fail(model):
        raise ConstraintsNotMet(f"{model.name}: constructed failure")

    with pytest.raises(ConstraintsNotMet, match="opencv8: constructed.*fall-backs tried"):
        pipeline._with_fallback(OpenCV(n=8), fail)


def test_fisheye_certified_up_to_the_corner_angle(fell_back):
    """θ_d(θ) increasing on [0, θ at the image corner], checked on a dense grid; the corner θ
    found here by inverting the fitted polynomial on that grid."""
    cal, fov = fell_back
    s = cal.extras["stability"]
    k = np.asarray(cal.dist_coeffs)
    rho = _corner_rho(cal.K)  # θ_d of the farthest corner
    th = np.linspace(0.0, math.pi, DENSE)
    t2 = th**2
    theta_d = th * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
    dth = 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
    reach = np.nonzero(theta_d >= rho)[0]
    assert reach.size, "the fitted θ_d never reaches the corners"
    th_c = th[reach[0]]
    assert np.all(dth[: reach[0] + 1] > 0)
    assert s["argument"] == "theta" and s["r_max"] >= th_c - math.pi / (DENSE - 1)
    assert s["corner_radius"] == pytest.approx(th_c, abs=2 * math.pi / (DENSE - 1))
    assert abs(th_c - fov / 2) < math.radians(1.0)  # the true lens: the corner at fov/2


@pytest.fixture(scope="module")
def division_fold():
    """A true division lens (λ = 0.62, f = 300 px) whose map folds just inside the image
    (λ ρ² = 1.10 at the corners): the unconstrained division fit is not certified."""
    K = np.array([[F_PX, 0.0, 319.5], [0.0, F_PX, 239.5], [0.0, 0.0, 1.0]])
    cam = make_camera(Division(), K, np.array([0.62]))
    prob = synthetic_problem(cam, SIZE, n_views=8, region=0.5, noise_px=0.3, seed=1, board=(9, 6))
    return calibrate_stable(prob.object_points, prob.image_points, SIZE, "division")


def test_division_certified_on_the_image(division_fold):
    cal = division_fold
    s = cal.extras["stability"]
    lam = float(cal.dist_coeffs[0])
    rho = _corner_rho(cal.K)
    assert s["certified"] and s["covers_image"] and s["argument"] == "r_d"
    assert not s["unconstrained_certified"] and s["method"] != pipeline.METHOD_UNCONSTRAINED
    assert s["r_max"] >= rho
    # fold radius 1/√λ (q = 1 − λ r_d²) beyond the corners; no pole; dense grid on [0, ρ]
    assert lam <= 0 or 1 / math.sqrt(lam) > rho
    x = np.linspace(0.0, rho, DENSE)
    assert np.min(1 + lam * x**2) > 0 and np.min(1 - lam * x**2) > 0
    # the true λ = 0.62 folds inside: the fit keeps as much of it as the image allows (the
    # injectivity constraint active at the corners, λ ρ² → 1), at an RMS the data then cost
    assert lam * rho**2 > 0.9
    assert s["unconstrained_rms_px"] < cal.rms_px < 4 * s["unconstrained_rms_px"]
