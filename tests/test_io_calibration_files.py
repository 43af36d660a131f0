"""calibration.json and OpenCV YAML: round trips, cv2.FileStorage reads our YAML, bad files."""

import dataclasses
import json
import sys

import numpy as np
import pytest
from _io_helpers import opencv_calibration
from conftest import BUNDLED_DATA

from jaxcal import InputError
from jaxcal.io import (
    read_calibration_json,
    read_corners,
    read_opencv_yaml,
    staged_output,
    write_calibration_json,
    write_opencv_yaml,
)
from jaxcal.io.calibration_files import parse_opencv_yaml
from jaxcal.models import make_camera, model_from_name

cv2 = pytest.importorskip("cv2")

SET = BUNDLED_DATA / "opencv_left_chessboard"
UPSTREAM_YAML = SET / "upstream_left_intrinsics.yml"  # written by OpenCV's own sample


@pytest.fixture(scope="module")
def cal():
    return opencv_calibration(read_corners(SET / "corners.json"))


def _with_model(cal, name, coeffs, **degrees):
    model = model_from_name(name, **degrees)
    n = model.n_coeffs
    names = ("fx", "fy", "cx", "cy", "skew") + model.coeff_names
    return dataclasses.replace(
        cal,
        model=model,
        camera=make_camera(model, cal.K, coeffs),
        param_names=names,
        std_dev=np.linspace(0.1, 1.0, 5 + n),
        covariance=np.eye(5 + n),
    )


def test_json_round_trip(cal, tmp_path):
    path = tmp_path / "calibration.json"
    write_calibration_json(path, cal)
    data, camera = read_calibration_json(path)
    assert data == json.loads(json.dumps(cal.to_dict()))
    np.testing.assert_array_equal(np.asarray(camera.K), cal.K)
    np.testing.assert_array_equal(np.asarray(camera.coeffs), cal.dist_coeffs)
    assert camera.model == cal.model
    assert data["rms_px"] == cal.rms_px
    assert list(data["per_view_rms_px"]) == list(cal.view_names)
    assert data["dist_names"] == ["k1", "k2", "p1", "p2", "k3"]
    assert data["std_dev"]["fx"] == cal.std_dev[0]


def test_json_non_finite_becomes_null(cal, tmp_path):
    bad = dataclasses.replace(cal, std_dev=np.full_like(cal.std_dev, np.nan))
    path = tmp_path / "c.json"
    write_calibration_json(path, bad)
    assert "NaN" not in path.read_text()
    data, _ = read_calibration_json(path)
    assert all(v is None for v in data["std_dev"].values())


@pytest.mark.parametrize(
    "name,coeffs,degrees",
    [
        ("rational-r", [0.1, -0.02, 0.003, 0.05, 0.0, 0.001], {}),
        ("polynomial-r2", [-0.2, 0.05], {"num_degree": 2}),
        ("fisheye", [-0.03, -0.02, 0.005, 1e-5], {}),
        ("division", [-0.3], {}),
        ("opencv14", np.linspace(-0.1, 0.1, 14), {}),
        ("pinhole", [], {}),
    ],
)
def test_other_models_round_trip(cal, tmp_path, name, coeffs, degrees):
    c = _with_model(cal, name, coeffs, **degrees)
    write_calibration_json(tmp_path / "c.json", c)
    _, camera = read_calibration_json(tmp_path / "c.json")
    assert camera.model == c.model
    np.testing.assert_array_equal(np.asarray(camera.coeffs), c.dist_coeffs)
    write_opencv_yaml(tmp_path / "c.yaml", c)
    for use_cv2 in (True, False):
        _, camera = read_opencv_yaml(tmp_path / "c.yaml", use_cv2=use_cv2)
        assert camera.model == c.model
        np.testing.assert_array_equal(np.asarray(camera.coeffs), c.dist_coeffs)
        np.testing.assert_array_equal(np.asarray(camera.K), c.K)


def test_yaml_is_read_by_cv2_filestorage(cal, tmp_path):
    path = tmp_path / "calibration.yaml"
    write_opencv_yaml(path, cal)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.isOpened()
    K = fs.getNode("camera_matrix").mat()
    d = fs.getNode("distortion_coefficients").mat()
    assert fs.getNode("image_width").isInt() and int(fs.getNode("image_width").real()) == 640
    assert int(fs.getNode("image_height").real()) == 480
    assert fs.getNode("distortion_model").string() == "opencv5"
    rms = fs.getNode("avg_reprojection_error").real()
    fs.release()
    np.testing.assert_array_equal(K, cal.K)  # repr floats: exact
    np.testing.assert_array_equal(d.ravel(), cal.dist_coeffs)
    assert d.shape == (1, 5) and rms == cal.rms_px
    # OpenCV can use the values as they are: its projection of the board equals the fit's
    cs = read_corners(SET / "corners.json")
    proj, _ = cv2.projectPoints(cs.object_points[0], cal.rvecs[0], cal.tvecs[0], K, d)
    resid = cs.image_points[0] - proj.reshape(-1, 2)
    np.testing.assert_allclose(resid, cal.residuals_px[0, :54], atol=1e-9)


def test_yaml_parsers_agree_on_opencv_written_file():
    """OpenCV's own file (multi-line data, `0.`/`1.` numbers, dt f): both readers agree."""
    a, cam_a = read_opencv_yaml(UPSTREAM_YAML, use_cv2=True)
    b, cam_b = read_opencv_yaml(UPSTREAM_YAML, use_cv2=False)
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], np.ndarray):
            assert a[k].shape == b[k].shape
            np.testing.assert_array_equal(a[k], b[k])
        else:
            assert type(a[k]) is type(b[k]) and a[k] == b[k]
    assert a["extrinsic_parameters"].shape == (13, 6)
    assert cam_a.model.name == "opencv5"  # five coefficients, no distortion_model field
    np.testing.assert_array_equal(np.asarray(cam_a.K), np.asarray(cam_b.K))
    assert float(cam_a.K[0, 0]) == pytest.approx(535.91573396163199, rel=1e-15)


def test_yaml_parsers_agree_on_our_file(cal, tmp_path):
    path = tmp_path / "c.yaml"
    write_opencv_yaml(path, cal)
    a, _ = read_opencv_yaml(path, use_cv2=True)
    b, _ = read_opencv_yaml(path, use_cv2=False)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))


BAD_YAML = {
    "no header": "camera_matrix: 1\n",
    "short matrix": "%YAML:1.0\n---\nK: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
    "   data: [ 1., 2. ]\n",
    "unterminated": "%YAML:1.0\n---\nK: !!opencv-matrix\n   rows: 1\n   cols: 2\n   dt: d\n"
    "   data: [ 1., 2.\n",
    "nested": "%YAML:1.0\n---\nouter:\n   inner: 1\n",
}


@pytest.mark.parametrize("case", sorted(BAD_YAML))
def test_bad_yaml_is_a_clear_error(case):
    with pytest.raises(InputError):
        parse_opencv_yaml(BAD_YAML[case], "f.yaml")


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_opencv_yaml(tmp_path / "none.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("%YAML:1.0\n---\ncamera_matrix: [ 1, 2\n")
    for use_cv2 in (True, False):
        with pytest.raises(InputError, match="bad.yaml"):
            read_opencv_yaml(p, use_cv2=use_cv2)
    j = tmp_path / "c.json"
    j.write_text('{"model": "opencv5", "image_size": [1, 1]}')
    with pytest.raises(InputError, match="'camera_matrix'"):
        read_calibration_json(j)
    j.write_text(
        '{"model": "opencv9", "image_size": [1, 1], "camera_matrix": [], "dist_coeffs": []}'
    )
    with pytest.raises(InputError, match="model"):
        read_calibration_json(j)
    j.write_text(
        '{"model": "opencv5", "image_size": [1, 1], "camera_matrix": '
        '[[1,0,0],[0,1,0],[0,0,1]], "dist_coeffs": [0, 0]}'
    )
    with pytest.raises(InputError, match="5 coefficients"):
        read_calibration_json(j)


def test_yaml_without_opencv(cal, tmp_path, monkeypatch):
    path = tmp_path / "c.yaml"
    write_opencv_yaml(path, cal)
    monkeypatch.setitem(sys.modules, "cv2", None)
    fields, camera = read_opencv_yaml(path)  # falls back to the built-in parser
    np.testing.assert_array_equal(fields["camera_matrix"], cal.K)
    with pytest.raises(InputError, match=r"jaxcal\[io\]"):
        read_opencv_yaml(path, use_cv2=True)


def test_staged_output_all_or_nothing(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError), staged_output(out) as tmp:
        (tmp / "calibration.json").write_text("{}")
        raise RuntimeError("boom")
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # the staging folder is gone too
    with staged_output(out) as tmp:
        (tmp / "a.txt").write_text("1")
        (tmp / "report").mkdir()
        (tmp / "report" / "x.png").write_text("x")
    assert (out / "a.txt").read_text() == "1" and (out / "report" / "x.png").exists()
    (out / "keep.txt").write_text("k")
    with pytest.raises(RuntimeError), staged_output(out) as tmp:
        (tmp / "a.txt").write_text("2")
        raise RuntimeError("boom")
    assert (out / "a.txt").read_text() == "1"  # untouched by the failed run
    with staged_output(out) as tmp:
        (tmp / "a.txt").write_text("3")
        (tmp / "report").mkdir()
    assert (out / "a.txt").read_text() == "3" and (out / "keep.txt").exists()
    assert not (out / "report" / "x.png").exists()  # folders are replaced as a whole
