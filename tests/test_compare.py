"""``jaxcal.diff.compare.projection_difference`` and ``jaxcal compare``.

Independent references: a calibration against itself (0, R = I); one camera in two models or
two file formats that represent it exactly (0); a pinhole whose principal point is shifted by
``f·tan δ`` (the shift without a fit, a rotation of about δ with one); rays rotated by a known
rotation (recovered exactly by the Wahba fit); jaxcal's fit of the bundled chessboard against
OpenCV's reference fit of the same corners (far below the projection uncertainty).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from jaxcal import InputError
from jaxcal.calib.result import Calibration
from jaxcal.cli import main
from jaxcal.diff.compare import (
    fit_rigid,
    fit_rotation,
    projection_difference,
    rotation_angle,
    wahba_rotation,
)
from jaxcal.geometry import so3
from jaxcal.io import read_calibration, write_calibration

DATA = Path(__file__).resolve().parents[1] / "data" / "opencv_left_chessboard"
SIZE = (640, 480)


def _cal(model: str, K, dist, size=SIZE) -> Calibration:
    return Calibration.from_dict(
        {"model": model, "model_config": {}, "image_size": list(size),
         "camera_matrix": np.asarray(K, float).tolist(), "dist_coeffs": list(dist),
         "status": "unknown"}, "test")  # fmt: skip


def _K(f=500.0, cx=319.5, cy=239.5, fy=None):
    return [[f, 0.0, cx], [0.0, f if fy is None else fy, cy], [0.0, 0.0, 1.0]]


@pytest.fixture(scope="module")
def jaxcal_fit() -> Calibration:
    from jaxcal.calib import calibrate
    from jaxcal.io import read_corners

    cs = read_corners(DATA / "corners.json")
    return calibrate(cs.object_points, cs.image_points, cs.image_size, "opencv5")


@pytest.fixture(scope="module")
def opencv_fit() -> Calibration:
    ref = json.loads((DATA / "opencv_reference.json").read_text())["calibrations"]
    return _cal("opencv5", ref["pinhole_default"]["K"], ref["pinhole_default"]["dist"])


def test_self_difference_is_zero(jaxcal_fit):
    r = projection_difference(jaxcal_fit, jaxcal_fit)
    assert r.diff_px.shape == (40, 60) and r.u.shape == (60,) and r.v.shape == (40,)
    assert np.all(np.isfinite(r.diff_px)) and np.nanmax(r.diff_px) < 1e-9
    np.testing.assert_allclose(r.R_b_a, np.eye(3), atol=1e-12)
    assert r.stats["uncertainty"] == "both" and r.stats["frac_over_1sigma"] == 0.0
    np.testing.assert_allclose(r.sigma_a, r.sigma_b, rtol=1e-9)
    assert r.stats["n_undefined"] == 0 and r.stats["n_fit"] == 2400


def test_same_camera_in_another_model_or_format(tmp_path):
    d4 = [-0.28, 0.07, 1e-3, -5e-4]
    a = _cal("opencv4", _K(530.0, 330.0, 240.0, 531.0), d4)
    b = _cal("opencv5", _K(530.0, 330.0, 240.0, 531.0), [*d4, 0.0])
    for fit in ("rotation", "none"):
        r = projection_difference(a, b, fit=fit)
        assert np.nanmax(r.diff_px) < 1e-9 and r.stats["rotation_deg"] < 1e-9
        assert r.stats["models"] == ["opencv4", "opencv5"] and r.stats["uncertainty"] == "none"
        assert r.sigma_a is None and r.sigma_b is None and r.stats["frac_over_1sigma"] is None
    pin = _cal("pinhole", _K(), [])
    zero = _cal("opencv5", _K(), [0.0] * 5)
    assert np.nanmax(projection_difference(pin, zero).diff_px) < 1e-9
    # through the mrcal and OpenCV file formats and back
    for name in ("cam.cameramodel", "cam.yaml"):
        write_calibration(tmp_path / name, b)
        back = read_calibration(tmp_path / name)
        assert np.nanmax(projection_difference(b, back).diff_px) < 1e-9


def test_shifted_principal_point_is_a_rotation():
    f, delta = 500.0, math.radians(0.2)
    shift = f * math.tan(delta)
    a = _cal("pinhole", _K(f), [])
    b = _cal("pinhole", _K(f, 319.5 + shift), [])
    r = projection_difference(a, b, fit="none")
    np.testing.assert_allclose(r.diff_xy[..., 0], shift, atol=1e-9)
    np.testing.assert_allclose(r.diff_xy[..., 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(r.R_b_a, np.eye(3), atol=0)
    # a shift of the principal point is the rotation δ on the axis only: off axis a rotation
    # moves a pixel at angle α by about f·δ/cos²α, a shift by f·δ, so the fitted rotation
    # leaves a part of order f·δ·tan²α (up to 0.64 f·δ at this lens's corners) ...
    r = projection_difference(a, b)
    assert r.stats["max"] < 0.4 * shift and r.stats["median"] < 0.15 * shift
    assert abs(math.radians(r.stats["rotation_deg"]) - delta) < 0.15 * delta
    np.testing.assert_allclose(r.stats["rotation_axis"], [0.0, -1.0, 0.0], atol=1e-9)
    # ... fitted only near the centre, the rotation is δ
    r = projection_difference(a, b, fit_radius=0.02)
    assert abs(math.radians(r.stats["rotation_deg"]) - delta) < 1e-3 * delta
    # ... and for a narrow lens (tan²α ≤ 0.0064) the rotation explains the shift everywhere
    a, b = _cal("pinhole", _K(10 * f), []), _cal("pinhole", _K(10 * f, 319.5 + 10 * shift), [])
    r = projection_difference(a, b)
    assert r.stats["max"] < 0.01 * 10 * shift
    assert abs(math.radians(r.stats["rotation_deg"]) - delta) < 5e-3 * delta


def test_wahba_recovers_a_known_rotation():
    rng = np.random.default_rng(3)
    v_a = rng.normal(size=(500, 3))
    v_a[:, 2] = np.abs(v_a[:, 2]) + 1.0
    v_a /= np.linalg.norm(v_a, axis=1, keepdims=True)
    R = so3.exp_host(np.array([0.01, -0.02, 0.005]))
    v_b = v_a @ R.T
    np.testing.assert_allclose(wahba_rotation(v_a, v_b, np.ones(500)), R, atol=1e-14)
    got, _, _ = fit_rotation(v_a, v_b)
    np.testing.assert_allclose(got, R, atol=1e-14)
    # 10 % of the rays far off (a region where the models disagree): the robust fit stays
    # closer to R than the plain least-squares one
    v_bad = v_b.copy()
    v_bad[:50] = v_a[:50] @ so3.exp_host(np.array([0.0, 0.1, 0.0])).T
    plain = wahba_rotation(v_a, v_bad, np.ones(500))
    robust, w, rounds = fit_rotation(v_a, v_bad)
    assert rotation_angle(robust @ R.T) < 0.2 * rotation_angle(plain @ R.T)
    assert w[:50].max() < w[50:].min() and rounds > 1


def test_rigid_fit_recovers_a_known_transform():
    rng = np.random.default_rng(5)
    v = rng.normal(size=(800, 3))
    v[:, 2] = np.abs(v[:, 2]) + 0.8
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    d = 2.0
    R, t = so3.exp_host(np.array([0.01, -0.02, 0.003])), np.array([0.01, -0.005, 0.02])
    u = d * v @ R.T + t
    R_fit, t_fit, _, _ = fit_rigid(d * v, u / np.linalg.norm(u, axis=1, keepdims=True), None, d)
    assert rotation_angle(R_fit @ R.T) < 1e-12
    np.testing.assert_allclose(t_fit, t, atol=1e-12)


def test_rigid_comparison(jaxcal_fit):
    r = projection_difference(jaxcal_fit, jaxcal_fit, fit="rigid", distance=0.35)
    assert np.nanmax(r.diff_px) < 1e-9 and np.abs(r.t_b_a).max() < 1e-12
    mrcal = read_calibration(DATA.parent / "interchange"
                             / "mrcal_calibrate_cameras_left.cameramodel")
    rot = projection_difference(jaxcal_fit, mrcal)
    near, far = (projection_difference(jaxcal_fit, mrcal, fit="rigid", distance=d)
                 for d in (0.35, 3.5))
    # the translation absorbs part of the difference; points at one distance: t ∝ distance
    assert near.stats["median"] < rot.stats["median"]
    np.testing.assert_allclose(far.t_b_a, 10 * near.t_b_a, rtol=1e-4, atol=1e-9)
    np.testing.assert_allclose(far.diff_px, near.diff_px, atol=1e-6)
    with pytest.raises(InputError, match="distance"):
        projection_difference(jaxcal_fit, mrcal, fit="rigid")


def test_undefined_pixels_are_nan_and_counted():
    # strong barrel distortion: beyond r = sqrt(1/(3·0.5)) the lens folds over, so the image
    # corners (r_d > 0.544) have no preimage
    a = _cal("opencv5", _K(300.0), [-0.5, 0.0, 0.0, 0.0, 0.0])
    r = projection_difference(a, a)
    bad = ~np.isfinite(r.diff_px)
    assert r.stats["n_not_unprojected_a"] == bad.sum() > 0 and r.stats["n_undefined"] == bad.sum()
    assert bad[0, 0] and bad[-1, -1] and not bad[20, 30]
    assert np.nanmax(r.diff_px) < 1e-9


def test_jaxcal_against_opencv_on_the_bundled_chessboard(jaxcal_fit, opencv_fit):
    r = projection_difference(jaxcal_fit, opencv_fit)
    s = r.stats
    # two fits of the same corners by the same least-squares criterion: they agree far below
    # their noise (measured: median 6e-6 px, max 4e-4 px, median 1σ 0.57 px)
    assert s["uncertainty"] == "a" and r.sigma_b is None
    assert s["median"] < 1e-4 and s["max"] < 1e-2 and s["median_sigma"] > 0.3
    assert s["median"] < 1e-3 * s["median_sigma"] and s["frac_over_1sigma"] == 0.0
    assert s["fit_weighted_by_uncertainty"] and s["rotation_deg"] < 1e-3


def test_jaxcal_against_mrcal_calibrate_cameras(jaxcal_fit):
    # mrcal-calibrate-cameras' OPENCV8 fit of the same corners (board warp, outlier rejection:
    # another solver and another model): it agrees with jaxcal's opencv5 fit within the
    # uncertainty everywhere (measured: median 0.11 px, max 0.65 px, rotation 0.068°)
    mrcal = read_calibration(DATA.parent / "interchange"
                             / "mrcal_calibrate_cameras_left.cameramodel")
    r = projection_difference(jaxcal_fit, mrcal)
    s = r.stats
    assert s["models"] == ["opencv5", "opencv8"] and s["n_undefined"] == 0
    assert 0.02 < s["median"] < 0.3 and s["max"] < 1.5 and s["frac_over_1sigma"] < 0.01
    assert 0.01 < s["rotation_deg"] < 0.2
    # the rotation is part of the difference: without it the median grows
    assert projection_difference(jaxcal_fit, mrcal, fit="none").stats["median"] > s["median"]


def test_bad_input():
    a = _cal("pinhole", _K(), [])
    with pytest.raises(InputError, match="different image sizes"):
        projection_difference(a, _cal("pinhole", _K(), [], size=(1280, 960)))
    with pytest.raises(InputError, match="no image size"):
        projection_difference(a, _cal("pinhole", _K(), [], size=(0, 0)))
    with pytest.raises(InputError, match="fit"):
        projection_difference(a, a, fit="affine")
    with pytest.raises(InputError, match="grid"):
        projection_difference(a, a, grid=(1, 5))


@pytest.fixture(scope="module")
def files(tmp_path_factory, jaxcal_fit, opencv_fit) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("cals")
    paths = {"jaxcal": folder / "calibration.json", "opencv": folder / "opencv.yaml",
             "big": folder / "big.yaml"}  # fmt: skip
    write_calibration(paths["jaxcal"], jaxcal_fit)
    write_calibration(paths["opencv"], opencv_fit)
    write_calibration(paths["big"], _cal("pinhole", _K(), [], size=(1280, 960)))
    return paths


def test_cli_compare_writes_figure_and_numbers(files, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    out, js = tmp_path / "out", tmp_path / "c.json"
    argv = ["compare", str(files["jaxcal"]), str(files["opencv"]), "--grid", "30x20"]
    assert main([*argv, "--out", str(out), "--json", str(js)]) == 0
    text = capsys.readouterr().out
    assert "median" in text and "exceeds 1σ on 0.0 %" in text and "B has no covariance" in text
    assert sorted(p.name for p in out.iterdir()) == ["compare.json", "compare.png"]
    data = json.loads((out / "compare.json").read_text())
    assert data == json.loads(js.read_text())
    assert data["grid"] == [30, 20] and data["frac_over_1sigma"] == 0.0 and data["max"] < 1e-2
    assert data["a"]["has_covariance"] and not data["b"]["has_covariance"]
    assert len(data["diff_px"]) == 20 and len(data["diff_px"][0]) == 30
    assert (out / "compare.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["compare", str(files["opencv"]), str(files["opencv"]), "--no-fit"]) == 0
    assert "neither calibration has a covariance" in capsys.readouterr().out
    assert main([*argv, "--distance", "0.35"]) == 0
    assert "translation B<-A" in capsys.readouterr().out
    kalibr = str(DATA.parent / "interchange" / "kalibr_euroc_camchain.yaml")
    assert main(["compare", kalibr, kalibr, "--camera-a", "cam1", "--camera-b", "cam1",
                 "--out", str(tmp_path / "k")]) == 0  # fmt: skip
    assert json.loads((tmp_path / "k" / "compare.json").read_text())["max"] < 1e-9
    assert main(["compare", kalibr, kalibr, "--out", str(tmp_path / "k2")]) == 2
    assert "--camera-a" in capsys.readouterr().err and not (tmp_path / "k2").exists()


@pytest.mark.parametrize("case", ["sizes", "missing", "garbage", "grid", "radius", "distance"])
def test_cli_compare_bad_input_writes_nothing(case, files, tmp_path, capsys):
    garbage = tmp_path / "garbage.json"
    garbage.write_text("{not json")
    a, b, extra = str(files["jaxcal"]), str(files["opencv"]), []
    if case == "sizes":
        b = str(files["big"])
    elif case == "missing":
        b = str(tmp_path / "nope.json")
    elif case == "garbage":
        b = str(garbage)
    elif case == "grid":
        extra = ["--grid", "60by40"]
    elif case == "radius":
        extra = ["--no-fit", "--fit-radius", "0.2"]
    else:
        extra = ["--distance", "-1"]
    out, js = tmp_path / "out", tmp_path / "c.json"
    assert main(["compare", a, b, *extra, "--out", str(out), "--json", str(js)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxcal: error:") and len(err.strip().splitlines()) == 1
    assert not out.exists() and not js.exists()
    if case == "sizes":
        assert "different image sizes" in err
