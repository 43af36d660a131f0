"""The stable pipeline's pieces: constraint forms, interior Gram matrices, the command line, the
real image sets and input errors.

References: the constraint polynomials of the catalogue evaluated directly (numpy), the
Markov–Lukács map rebuilt by polynomial products (``gram_polynomial``), numpy's roots of the
numerator and denominator of Heller, Henrion & Pajdla (2014), dense evaluation of f, g and the
injectivity polynomial.
"""

import argparse
import json

import numpy as np
import pytest
from conftest import BUNDLED_DATA, shared_set
from numpy.polynomial import polynomial as npoly

import jaxcal.models
from jaxcal import InputError
from jaxcal.cli._options import add_stable_arguments, stable_kwargs, stable_requested
from jaxcal.cli.diagnose import add_diagnose_arguments, main_diagnose
from jaxcal.stability import constraint_polynomial, radial_family, radial_polynomials
from jaxcal.stability.families import variable_polynomials
from jaxcal.stability.gram import gram_polynomial, smat, svec_size
from jaxcal.stability.pipeline import calibrate_stable
from jaxcal.stability.refine import constraint_forms, interior_gram

HHP2014_L_L = [-0.218, -0.145, -0.048, -0.227, 0.191, -0.244]
FORM_TOL = 1e-12  # quadratic forms vs direct evaluation (relative)
GRAM_TOL = 1e-7  # Clarabel's equality tolerance on normalised coefficients
ROOT_TOL = 1e-9  # exact roots vs numpy's
REAL_RMS_RATIO = 1.01  # constrained RMS ≤ 1.01 × unconstrained on real data (issue)
DENSE_POINTS = 20001


def _dense_positive(model, coeffs, r_max, n=None, m=None):
    """Minimum over a dense grid of [0, r̄] of g, f and q = (xf)′g − xfg′ (independent check)."""
    f, g = radial_polynomials(model, coeffs, n, m)
    x = np.linspace(0.0, r_max, DENSE_POINTS)
    xf = npoly.polymul([0.0, 1.0], f)
    q = npoly.polysub(npoly.polymul(npoly.polyder(xf), g), npoly.polymul(xf, npoly.polyder(g)))
    return (float(npoly.polyval(x, g).min()), float(npoly.polyval(x, f).min()),
            float(npoly.polyval(x, q).min()))


# ----------------------------------------------------------------------------- forms


@pytest.mark.parametrize(
    "model, names",
    [("rational-r", "stable"), ("rational-r2", ("seed", "barrel")), ("opencv8", "stable"),
     ("polynomial-r", ("polynomial_barrel", "injective")), ("fisheye", "stable")],
)
def test_constraint_forms_equal_the_catalogue_polynomials(model, names):
    fam = radial_family(model)
    x_max = 1.7
    forms = constraint_forms(fam, names, x_max, margin=0.0)
    rng = np.random.default_rng(3)
    k = rng.normal(size=fam.n_radial) * 0.2
    vals = forms.values(k)
    F, G = variable_polynomials(fam, k)
    t = rng.uniform(0, x_max**fam.power, 7)
    row = 0
    for name, nr, mu, s in zip(forms.blocks, forms.rows, forms.mu, forms.scale, strict=True):
        h = vals[row : row + nr]
        row += nr
        direct = npoly.polyval(t, constraint_polynomial(name, F, G, fam.power))
        rebuilt = s * t**mu * npoly.polyval(t / forms.t_max, h)
        np.testing.assert_allclose(rebuilt, direct, rtol=FORM_TOL,
                                   atol=FORM_TOL * np.abs(direct).max())


def test_interior_gram_reproduces_the_polynomials_and_is_positive_definite():
    fam = radial_family("rational-r")
    k = np.array([-0.3, 0.05, -0.002, -0.1, 0.02, 0.004])  # a stable barrel lens on [0, 1.4]
    forms = constraint_forms(fam, "stable", 1.4, margin=1e-7, k_ref=k)
    gram, tau = interior_gram(forms, k)
    assert tau > 0
    vals = forms.values(k)
    row = col = 0
    for (side_s, side_t), nr in zip(forms.sides, forms.rows, strict=True):
        S = smat(gram[col : col + svec_size(side_s)])
        col += svec_size(side_s)
        T = smat(gram[col : col + svec_size(side_t)]) if side_t else np.zeros((0, 0))
        col += svec_size(side_t)
        p = gram_polynomial(S, T, 0.0, 1.0)
        target = vals[row : row + nr]
        row += nr
        np.testing.assert_allclose(np.pad(p, (0, nr - p.size)), target, atol=GRAM_TOL)
        assert np.linalg.eigvalsh(S)[0] > 0
        if T.size:
            assert np.linalg.eigvalsh(T)[0] > 0


# ----------------------------------------------------------------------------- command line


def _diagnose_parser():
    p = argparse.ArgumentParser()
    add_diagnose_arguments(p)
    return p


def test_diagnose_finds_the_hhp2014_root_and_pole(capsys):
    args = _diagnose_parser().parse_args(
        ["--model", "rational-r", "--coeffs", *map(str, HHP2014_L_L), "--r-max", "3", "--json"]
    )
    assert main_diagnose(args) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["certified"] is False
    num = [1.0, *HHP2014_L_L[:3]]
    den = [1.0, *HHP2014_L_L[3:]]

    def real_in(p):
        r = npoly.polyroots(p)
        return sorted(float(v.real) for v in r if abs(v.imag) < 1e-12 and 0 <= v.real <= 3)

    np.testing.assert_allclose(out["roots"]["f"], real_in(num), atol=ROOT_TOL)
    np.testing.assert_allclose(out["roots"]["g"], real_in(den), atol=ROOT_TOL)
    assert abs(out["roots"]["f"][0] - 1.677) < 1e-3 and abs(out["roots"]["g"][0] - 1.680) < 1e-3


def test_diagnose_text_output_and_restricted_interval(capsys):
    p = _diagnose_parser()
    args = p.parse_args(["--model", "rational-r", "--coeffs", *map(str, HHP2014_L_L),
                         "--r-max", "1.5"])
    assert main_diagnose(args) == 0  # stable before the cancelling pair
    text = capsys.readouterr().out
    assert "certified stable" in text
    gmin, fmin, qmin = _dense_positive("rational-r", HHP2014_L_L, 1.5)
    assert min(gmin, fmin, qmin) > 0


def test_diagnose_reads_opencv_yaml_and_calibration_json(tmp_path, capsys):
    p = _diagnose_parser()
    yml = BUNDLED_DATA / "opencv_left_chessboard" / "upstream_left_intrinsics.yml"
    assert main_diagnose(p.parse_args([str(yml), "--json"])) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["certified"] and out["interval"]["source"] == "image corners"
    # the corners' radius covers the image: |K⁻¹ q| of the corners is below the map at r̄
    assert 0 < out["r_max"] < 1.5
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    cal = {"model": "rational-r", "model_config": {"num_degree": 3, "den_degree": 3},
           "image_size": [640, 480], "camera_matrix": K.tolist(), "dist_coeffs": HHP2014_L_L}
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(cal))
    # corners at |K⁻¹q| = 0.8: reached below the fold-over, so certified on the image
    assert main_diagnose(p.parse_args([str(path)])) == 0
    capsys.readouterr()
    cal["camera_matrix"] = [[150.0, 0, 320], [0, 150, 240], [0, 0, 1]]  # corners at 2.67
    path.write_text(json.dumps(cal))
    assert main_diagnose(p.parse_args([str(path)])) == 1
    assert "cannot undistort the whole image" in capsys.readouterr().out


def test_diagnose_input_errors():
    p = _diagnose_parser()
    with pytest.raises(InputError, match="--model"):
        main_diagnose(p.parse_args([]))
    with pytest.raises(InputError, match="interval must be known"):
        main_diagnose(p.parse_args(["--model", "rational-r", "--coeffs", *map(str, HHP2014_L_L)]))
    with pytest.raises(InputError, match="coeffs"):
        main_diagnose(p.parse_args(["--model", "rational-r", "--coeffs", "0.1", "--r-max", "1"]))
    with pytest.raises(InputError, match="constraints"):
        main_diagnose(p.parse_args(["--model", "opencv5", "--coeffs", "0", "0", "0", "0", "0",
                                    "--r-max", "1", "--constraints", "nonsense"]))


def test_stable_arguments():
    p = argparse.ArgumentParser()
    add_stable_arguments(p)
    a = p.parse_args([])
    assert not stable_requested(a)
    a = p.parse_args(["--constraints", "stable,barrel", "--fov", "130"])
    assert stable_requested(a)
    assert stable_kwargs(a) == {"constraints": ["stable", "barrel"], "r_max": None,
                                "fov_deg": 130.0, "global_warm_start": False}
    a = p.parse_args(["--global-warm-start"])
    assert stable_requested(a) and stable_kwargs(a)["global_warm_start"] is True
    with pytest.raises(InputError, match="not both"):
        stable_kwargs(p.parse_args(["--r-max", "1", "--fov", "100"]))
    with pytest.raises(InputError, match="--constraints"):
        stable_kwargs(p.parse_args(["--stable", "--constraints", "convex"]))
    with pytest.raises(InputError, match="--r-max"):
        stable_kwargs(p.parse_args(["--r-max", "-1"]))


class _UnknownLens(jaxcal.models.Pinhole):
    """A lens model outside the pipeline's table (its name is not a radial family)."""

    name = "unknown-lens"


def test_pipeline_input_errors_before_calibrating():
    o = [np.zeros((4, 3))] * 3
    q = [np.zeros((4, 2))] * 3
    with pytest.raises(InputError, match="90°|fisheye"):
        calibrate_stable(o, q, (640, 480), "rational-r", fov_deg=190.0)
    with pytest.raises(InputError, match="supports"):  # a lens model the pipeline does not know
        calibrate_stable(o, q, (640, 480), _UnknownLens())
    with pytest.raises(InputError, match="division.*r_max"):
        calibrate_stable(o, q, (640, 480), "division", fov_deg=100.0)
    with pytest.raises(InputError, match="not both"):
        calibrate_stable(o, q, (640, 480), "rational-r", r_max=1.0, fov_deg=100.0)


# ----------------------------------------------------------------------------- real data


def _load(path):
    d = json.loads((path / "corners.json").read_text())
    O = [np.array(v["object_points"], float) for v in d["images"]]
    Q = [np.array(v["image_points"], float) for v in d["images"]]
    return O, Q, tuple(d["image_size"]), [v["file"] for v in d["images"]]


def _check_real(path, model="rational-r"):
    O, Q, size, names = _load(path)
    cal = calibrate_stable(O, Q, size, model, view_names=names)
    s = cal.extras["stability"]
    assert s["certified"] and s["covers_image"]
    assert s["roots"] == {c: [] for c in s["constraints"]}
    assert cal.rms_px <= REAL_RMS_RATIO * s["unconstrained_rms_px"]
    assert min(_dense_positive(model, cal.dist_coeffs, s["r_max"])) > 0
    json.dumps(s)  # JSON-serialisable
    return cal


# the bundled chessboard (13 views of 9×6, rational-r) is checked in test_stability_suite.py,
# whose synthetic cases have the same model and padded size: it runs on their compiled programs


@pytest.mark.slow
def test_shared_kuka_set_certified():
    _check_real(shared_set("handeye_kuka_1"))


def test_certificate_needs_the_image_corners():
    """A model certified on [0, r̄] whose map folds back before the image corners (so that
    they have no undistorted radius) is not certified on the image: r_d = r − 0.3 r³ peaks at
    r = 1.054, r_d = 0.703, while the 640×480 image's corners sit at r_d = 1.33 (f = 300 px)."""
    import jaxcal.models
    from jaxcal.stability import pipeline

    model = jaxcal.models.model_from_name("opencv5")
    theta = np.array([300.0, 300.0, 319.5, 239.5, 0.0, -0.3, 0.0, 0.0, 0.0, 0.0])
    r_bar = 0.9  # before the fold: no pole, L > 0, increasing
    covers, corner_r = pipeline._coverage(model, theta, (640, 480), r_bar)
    assert not covers and corner_r is None
    n, m = pipeline.model_degrees(model)
    d = pipeline.diagnose(model.name, theta[5:], r_bar, pipeline.expand(None), n=n, m=m)
    assert d.stable  # the interval itself is clean …
    family = pipeline.radial_family(model.name, n, m)
    whole = pipeline._verdict(d, family, r_bar, covers, corner_r, "m", None, whole_image=True)
    chosen = pipeline._verdict(d, family, r_bar, covers, corner_r, "m", None, whole_image=False)
    assert whole["certified"] is False and whole["covers_image"] is False  # … the image is not
    assert chosen["certified"] is True  # a user-chosen interval: certified there, as asked
