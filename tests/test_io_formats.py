"""Interchange formats (:mod:`jaxcal.io.formats`): round trips jaxcal → format → jaxcal, real
files of each tool read with the numbers in them, mrcal's own projections, bad files named.

Round trips must give the parameters back to 1e-12 (relative, coefficients padded where a
format widens the model) and the same projection to 1e-9 px over a grid spanning the whole
image. ``data/interchange/README.md`` says where each real file comes from.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from jaxcal import InputError
from jaxcal.io import read_calibration, write_calibration
from jaxcal.io.formats import (
    CameraSet,
    detect_format,
    read_cameras,
    read_colmap,
    read_kalibr,
    read_mrcal,
    read_ros,
    write_cameras,
    write_colmap,
    write_kalibr,
    write_mrcal,
    write_ros,
)
from jaxcal.io.formats._common import calibration, pose_from_rt
from jaxcal.models import model_from_name, project

DATA = Path(__file__).resolve().parents[1] / "data" / "interchange"
SIZE = (640, 480)
K4 = [533.6430217256003, 533.7567325396851, 342.5161021926286, 234.44129996429567]
OPENCV = [-0.2770766973820742, 0.006686557931213998, 0.0011739820611557012,
          -1.0422719753399502e-05, 0.18808193700112588, 0.0123, -0.0045, 0.0211,
          0.0013, -0.0007, 0.0009, 0.0004, 0.0021, -0.0013]  # fmt: skip
FISHEYE = [-0.011602611404146694, 0.05399058892805103, -0.07542693754837938, 0.03666365316319072]


def make(name: str):
    model = model_from_name(name)
    coeffs = FISHEYE if name == "fisheye" else OPENCV[: model.n_coeffs]
    return calibration("test", model, K4, coeffs, SIZE)


def grid_rays(cal, n=(33, 25)):
    """Rays through a pixel grid spanning the whole image (corners included) of the pinhole
    camera with ``cal``'s matrix: directions over the whole field of view, without solving for
    an undistortion (which the strongly distorted test models do not have at the corners)."""
    w, h = cal.image_size
    u, v = np.meshgrid(np.linspace(0, w - 1, n[0]), np.linspace(0, h - 1, n[1]))
    q = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], -1)
    return q @ np.linalg.inv(np.asarray(cal.K)).T


def assert_same_camera(a, b):
    """Parameters equal to 1e-12 (relative; the shorter coefficient vector padded with zeros)
    and projections equal to 1e-9 px over the whole image."""
    assert tuple(a.image_size) == tuple(b.image_size)
    ia, ib = np.asarray(a.camera.intrinsics), np.asarray(b.camera.intrinsics)
    np.testing.assert_allclose(ib, ia, rtol=1e-12, atol=1e-12)
    ca, cb = np.asarray(a.dist_coeffs), np.asarray(b.dist_coeffs)
    n = max(ca.size, cb.size)
    np.testing.assert_allclose(np.pad(cb, (0, n - cb.size)), np.pad(ca, (0, n - ca.size)),
                               rtol=1e-12, atol=1e-15)
    rays = grid_rays(a)
    qa, qb = np.asarray(project(a.camera, rays)), np.asarray(project(b.camera, rays))
    assert np.max(np.abs(qa - qb)) < 1e-9


# ----------------------------------------------------------------------------- round trips

ROUND_TRIPS = [
    ("mrcal", "c.cameramodel", ["pinhole", "opencv4", "opencv5", "opencv8", "opencv12"]),
    ("kalibr", "camchain.yaml", ["pinhole", "opencv4", "fisheye"]),
    ("colmap", "cameras.txt", ["pinhole", "opencv4", "opencv5", "opencv8", "fisheye"]),
    ("ros", "c_camera_info.yaml", ["pinhole", "opencv5", "opencv8", "opencv12", "opencv14",
                                   "fisheye"]),
    ("jaxcal", "c.json", ["opencv5", "rational-r", "division"]),
]


@pytest.mark.parametrize(
    "fmt,name,model", [(f, n, m) for f, n, models in ROUND_TRIPS for m in models]
)
def test_round_trip_keeps_parameters_and_projection(tmp_path, fmt, name, model):
    cal = make(model)
    path = tmp_path / name
    assert detect_format(path, writing=True) == fmt
    write_calibration(path, cal)
    assert detect_format(path) == fmt
    back = read_calibration(path)
    assert back.model.name == model
    assert_same_camera(cal, back)
    again = tmp_path / "again" / name  # and once more: the file itself is stable
    again.parent.mkdir()
    write_calibration(again, back)
    assert again.read_text() == path.read_text()


def test_ros_writes_opencv4_as_plumb_bob_of_five(tmp_path):
    cal = make("opencv4")
    write_ros(tmp_path / "c.yaml", cal)
    back = read_ros(tmp_path / "c.yaml")
    assert back.model.name == "opencv5" and float(back.dist_coeffs[4]) == 0.0
    assert_same_camera(cal, back)


def test_rig_round_trips_through_kalibr_and_mrcal(tmp_path):
    T = np.stack([np.eye(4), pose_from_rt([0.01, -0.02, 0.03, -0.11, 0.001, 0.0005], "t"),
                  pose_from_rt([-0.02, 0.3, 0.01, -0.25, 0.02, 0.01], "t")])
    names = ("left", "mid", "right")
    cams = CameraSet(names, (make("opencv4"), make("fisheye"), make("pinhole")), T)
    write_kalibr(tmp_path / "camchain.yaml", cams)
    back = read_kalibr(tmp_path / "camchain.yaml")
    assert back.names == ("cam0", "cam1", "cam2")
    np.testing.assert_allclose(back.T_cam_ref, T, rtol=0, atol=1e-12)
    for a, b in zip(cams.calibrations, back.calibrations, strict=True):
        assert_same_camera(a, b)
    # mrcal: one file per camera, each with its rt_cam_ref
    cams = CameraSet(names, (make("opencv4"), make("opencv8"), make("pinhole")), T)
    written = write_cameras(tmp_path / "rig.cameramodel", cams)
    assert [p.name for p in written] == [f"rig_{n}.cameramodel" for n in names]
    for k, p in enumerate(written):
        cal, Tk = read_mrcal(p)
        np.testing.assert_allclose(Tk, T[k], rtol=0, atol=1e-12)
        assert_same_camera(cams.calibrations[k], cal)
    # a camera of a rig read alone keeps its pose, and writes it again
    one = read_calibration(tmp_path / "camchain.yaml", camera="cam2")
    np.testing.assert_allclose(one.extras["T_cam_ref"], T[2], atol=1e-12)
    write_mrcal(tmp_path / "one.cameramodel", one)
    np.testing.assert_allclose(read_mrcal(tmp_path / "one.cameramodel")[1], T[2], atol=1e-12)


def test_several_cameras_need_a_choice(tmp_path):
    cams = CameraSet(("1", "2"), (make("pinhole"), make("opencv4")))
    write_colmap(tmp_path / "cameras.txt", cams)
    with pytest.raises(InputError, match=r"holds 2 cameras \(1, 2\)"):
        read_calibration(tmp_path / "cameras.txt")
    assert read_calibration(tmp_path / "cameras.txt", camera=2).model.name == "opencv4"
    assert read_calibration(tmp_path / "cameras.txt", camera="1").model.name == "pinhole"
    with pytest.raises(InputError, match="no camera 7"):
        read_calibration(tmp_path / "cameras.txt", camera=7)


# ----------------------------------------------------------------------------- COLMAP


def test_colmap_principal_point_is_half_a_pixel_off(tmp_path):
    cal = calibration("t", model_from_name("pinhole"), [500.0, 501.0, 319.5, 239.5], [], SIZE)
    write_colmap(tmp_path / "cameras.txt", CameraSet(("1",), (cal,)))
    line = [s for s in (tmp_path / "cameras.txt").read_text().splitlines() if s[0] != "#"][0]
    assert line == "1 PINHOLE 640 480 500.0 501.0 320.0 240.0"
    (tmp_path / "other.txt").write_text("7 OPENCV 640 480 500 500 320 240 0.1 0 0 0\n")
    back = read_calibration(tmp_path / "other.txt")
    np.testing.assert_array_equal(np.asarray(back.camera.intrinsics), [500, 500, 319.5, 239.5, 0])
    # the principal point of COLMAP's centre (w/2, h/2) is the image centre of jaxcal's
    # convention: ((w − 1)/2, (h − 1)/2)
    q = np.asarray(project(back.camera, np.array([0.0, 0.0, 1.0])))
    np.testing.assert_array_equal(q, [(640 - 1) / 2, (480 - 1) / 2])


def test_real_colmap_cameras_txt():
    cams = read_colmap(DATA / "colmap_doc_cameras.txt")
    assert cams.names == ("1", "2", "3")
    models = [c.model.name for c in cams.calibrations]
    assert models == ["pinhole", "pinhole", "opencv4"]
    intr = [np.asarray(c.camera.intrinsics).tolist() for c in cams.calibrations]
    assert intr == [[2559.81, 2559.81, 1535.5, 1151.5, 0.0],
                    [2560.56, 2560.56, 1535.5, 1151.5, 0.0],
                    [2559.69, 2559.69, 1535.5, 1151.5, 0.0]]
    np.testing.assert_array_equal(np.asarray(cams.calibrations[2].dist_coeffs),
                                  [-0.0218531, 0, 0, 0])
    assert all(c.image_size == (3072, 2304) for c in cams.calibrations)
    assert cams.calibrations[2].extras["colmap_model"] == "SIMPLE_RADIAL"


def test_colmap_one_focal_and_fisheye_models(tmp_path):
    (tmp_path / "cameras.txt").write_text(
        "# c\n1 RADIAL 100 80 90 50 40 0.1 -0.01\n2 RADIAL_FISHEYE 100 80 90 50 40 0.2 0.03\n"
        "3 FULL_OPENCV 100 80 90 91 50 40 0.1 0.2 0.01 0.02 0.3 0 0 0\n"
        "4 OPENCV_FISHEYE 100 80 90 91 50 40 0.1 0.2 0.3 0.4\n")
    cams = read_colmap(tmp_path / "cameras.txt")
    assert [c.model.name for c in cams.calibrations] == ["opencv4", "fisheye", "opencv5",
                                                         "fisheye"]
    np.testing.assert_array_equal(np.asarray(cams.calibrations[0].dist_coeffs), [0.1, -0.01, 0, 0])
    np.testing.assert_array_equal(np.asarray(cams.calibrations[1].dist_coeffs), [0.2, 0.03, 0, 0])
    np.testing.assert_array_equal(np.asarray(cams.calibrations[2].dist_coeffs),
                                  [0.1, 0.2, 0.01, 0.02, 0.3])


# ----------------------------------------------------------------------------- Kalibr


def test_real_kalibr_camchain():
    cams = read_kalibr(DATA / "kalibr_euroc_camchain.yaml")
    assert cams.names == ("cam0", "cam1") and cams.overlaps == ((1,), (0,))
    c0, c1 = cams.calibrations
    assert c0.model.name == c1.model.name == "fisheye"
    assert c0.image_size == c1.image_size == (752, 480)
    np.testing.assert_array_equal(
        np.asarray(c1.camera.intrinsics),
        [459.6820431465863, 458.37659300282706, 380.01198798196646, 255.55347731935623, 0])
    np.testing.assert_array_equal(
        np.asarray(c0.dist_coeffs),
        [-0.011602611404146694, 0.05399058892805103, -0.07542693754837938, 0.03666365316319072])
    T_c1_c0 = np.array([
        [0.9999964092230391, 0.0022551294207702314, -0.0014477335121195142, -0.11006339056724425],
        [-0.002234380261272062, 0.9998970009983116, 0.014177268405057909, 0.000510253673254922],
        [0.0014795559720994585, -0.014173982710466103, 0.9998984494078623, -0.0006164896618526655],
        [0.0, 0.0, 0.0, 1.0]])  # fmt: skip
    np.testing.assert_array_equal(cams.T_cam_ref[0], np.eye(4))
    np.testing.assert_array_equal(cams.T_cam_ref[1], T_c1_c0)
    assert c1.extras["kalibr"]["rostopic"] == "/cam1/image_raw"
    assert len(c1.extras["kalibr"]["T_cam_imu"]) == 4
    # the baseline is 11 cm, camera 1 to the right of camera 0 (x of camera 0 in camera 1 < 0)
    assert abs(np.linalg.norm(T_c1_c0[:3, 3]) - 0.1101) < 1e-4


def test_kalibr_refuses_what_it_cannot_hold(tmp_path):
    bad = calibration("t", model_from_name("opencv5"), K4, OPENCV[:5], SIZE)
    with pytest.raises(InputError, match=r"holds 4 coefficients .*'k3'"):
        write_kalibr(tmp_path / "camchain.yaml", CameraSet(("a",), (bad,)))
    zero_k3 = calibration("t", model_from_name("opencv5"), K4, [*OPENCV[:4], 0.0], SIZE)
    write_kalibr(tmp_path / "camchain.yaml", CameraSet(("a",), (zero_k3,)))
    assert read_calibration(tmp_path / "camchain.yaml").model.name == "opencv4"
    skewed = calibration("t", model_from_name("pinhole"), [*K4, 0.5], [], SIZE)
    with pytest.raises(InputError, match="skew 0.5"):
        write_kalibr(tmp_path / "camchain2.yaml", CameraSet(("a",), (skewed,)))
    assert not (tmp_path / "camchain2.yaml").exists()
    (tmp_path / "omni.yaml").write_text(
        "cam0:\n  camera_model: omni\n  intrinsics: [0.8, 833, 830, 373, 253]\n"
        "  distortion_model: radtan\n  distortion_coeffs: [0, 0, 0, 0]\n  resolution: [752, 480]\n")
    with pytest.raises(InputError, match=r"cam0: camera_model 'omni' has no jaxcal equivalent"):
        read_calibration(tmp_path / "omni.yaml")


# ----------------------------------------------------------------------------- ROS


def test_ros_camera_info_reads_a_camera_calibration_parsers_file(tmp_path):
    text = """image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [415.12614, 0., 665.52373, 0., 410.49986, 460.14929, 0., 0., 1.]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.017697, -0.007270, 0.005751, -0.000139, 0.]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1., 0., 0., 0., 1., 0., 0., 0., 1.]
projection_matrix:
  rows: 3
  cols: 4
  data: [415.12614, 0., 665.52373, 0., 0., 410.27547, 459.89776, 0., 0., 0., 1., 0.]
"""
    (tmp_path / "left.yaml").write_text(text)
    assert detect_format(tmp_path / "left.yaml") == "ros"
    cal = read_calibration(tmp_path / "left.yaml")
    assert cal.model.name == "opencv5" and cal.image_size == (640, 480)
    np.testing.assert_array_equal(np.asarray(cal.camera.intrinsics),
                                  [415.12614, 410.49986, 665.52373, 460.14929, 0])
    np.testing.assert_array_equal(np.asarray(cal.dist_coeffs),
                                  [-0.017697, -0.007270, 0.005751, -0.000139, 0.0])
    assert cal.extras["ros"]["camera_name"] == "narrow_stereo"
    assert cal.extras["ros"]["projection_matrix"][1][1] == 410.27547


def test_ros_stereo_matrices_are_written(tmp_path):
    R = pose_from_rt([0.01, 0.02, -0.01, 0, 0, 0], "t")[:3, :3]
    P = np.array([[500.0, 0, 320, -55.0], [0, 500.0, 240, 0], [0, 0, 1, 0]])
    write_ros(tmp_path / "right.yaml", make("opencv8"), "right", R, P)
    back = read_ros(tmp_path / "right.yaml")
    np.testing.assert_array_equal(back.extras["ros"]["rectification_matrix"], R)
    np.testing.assert_array_equal(back.extras["ros"]["projection_matrix"], P)
    assert "distortion_model: rational_polynomial" in (tmp_path / "right.yaml").read_text()


# ----------------------------------------------------------------------------- mrcal


def test_real_mrcal_models_project_as_mrcal_projects_them():
    """``data/interchange/mrcal_reference_projections.json``: ``mrcal.project`` (mrcal 2.5.2)
    of rays over each model's whole image; jaxcal's projection of the same rays through the
    model as it reads it agrees to 1e-9 px, and the poses agree with mrcal's ``Rt_cam_ref``."""
    ref = json.loads((DATA / "mrcal_reference_projections.json").read_text())
    assert len(ref) == 8
    for name, r in ref.items():
        cal, T = read_mrcal(DATA / name)
        assert r["lensmodel"] == "LENSMODEL_" + cal.model.name.upper()
        q = np.asarray(project(cal.camera, np.asarray(r["v"])))
        err = np.max(np.abs(q - np.asarray(r["q"])))
        assert err < 1e-9, (name, err)
        Rt = np.asarray(r["Rt_cam_ref"])
        np.testing.assert_allclose(T[:3, :3], Rt[:3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], Rt[3], rtol=0, atol=1e-12)


def test_mrcal_old_layout_and_calibrate_cameras_output():
    cal, T = read_mrcal(DATA / "mrcal_cam0.opencv8.cameramodel")  # 'extrinsics', no rt_cam_ref
    np.testing.assert_array_equal(
        np.asarray(cal.camera.intrinsics), [1761.181055, 1761.250444, 1965.706996, 1087.518797, 0])
    assert cal.image_size == (4000, 2200) and cal.dist_coeffs.size == 8
    np.testing.assert_array_equal(T[:3, 3], [1.0, 2.0, -3.0])
    # written by mrcal-calibrate-cameras: optimization_inputs and the valid region are skipped
    cal, T = read_mrcal(DATA / "mrcal_calibrate_cameras_left.cameramodel")
    assert cal.model.name == "opencv8" and cal.image_size == (640, 480)
    np.testing.assert_array_equal(T, np.eye(4))
    assert float(cal.camera.intrinsics[0]) == 533.3665146


def test_mrcal_refuses_other_models_by_name(tmp_path):
    with pytest.raises(InputError, match="LENSMODEL_SPLINED_STEREOGRAPHIC_order=3.*no jaxcal"):
        read_mrcal(DATA / "mrcal_cam0.splined.cameramodel")
    for model in ("fisheye", "opencv14", "rational-r"):
        with pytest.raises(InputError, match=f"model '{model}' has no mrcal equivalent"):
            write_mrcal(tmp_path / "x.cameramodel", make(model))
    assert not (tmp_path / "x.cameramodel").exists()


def test_mrcal_is_parsed_as_literals_only(tmp_path):
    p = tmp_path / "evil.cameramodel"
    p.write_text("{'lensmodel': __import__('os').system('echo hi')}")
    with pytest.raises(InputError, match="only literals"):
        read_mrcal(p)


MRCAL_PYTHON = os.environ.get("JAXCAL_MRCAL_PYTHON")


@pytest.mark.skipif(
    not MRCAL_PYTHON,
    reason="mrcal is not importable here (mrcal 2.5 wheels are for Python 3.12; this venv is "
    "older): set JAXCAL_MRCAL_PYTHON to a Python with mrcal to compare with it live",
)
def test_mrcal_projects_jaxcal_written_models_live(tmp_path):
    T = pose_from_rt([0.02, -0.1, 0.05, 0.3, -0.2, 0.1], "t")
    names = []
    for model in ("pinhole", "opencv4", "opencv5", "opencv8", "opencv12"):
        p = tmp_path / f"{model}.cameramodel"
        write_mrcal(p, make(model), T)
        names.append(str(p))
    out = tmp_path / "ref.json"
    subprocess.run([MRCAL_PYTHON, str(DATA / "mrcal_project.py"), str(out), *names], check=True,
                   timeout=300)
    ref = json.loads(out.read_text())
    for name, r in ref.items():
        cal, Tk = read_mrcal(tmp_path / name)
        q = np.asarray(project(cal.camera, np.asarray(r["v"])))
        assert np.max(np.abs(q - np.asarray(r["q"]))) < 1e-9
        np.testing.assert_allclose(Tk[:3, :3], np.asarray(r["Rt_cam_ref"])[:3], atol=1e-12)


# ----------------------------------------------------------------------------- bad files


def test_truncated_and_foreign_files_are_named(tmp_path):
    text = (DATA / "mrcal_cam0.opencv8.cameramodel").read_text()
    (tmp_path / "cut.cameramodel").write_text(text[: len(text) // 2])
    with pytest.raises(InputError, match=r"cut.cameramodel: not a mrcal .cameramodel .*line \d+"):
        read_calibration(tmp_path / "cut.cameramodel")
    (tmp_path / "json.cameramodel").write_text('["a", "list"]')
    with pytest.raises(InputError, match="not a mrcal .cameramodel: expected a dict"):
        read_calibration(tmp_path / "json.cameramodel")
    chain = (DATA / "kalibr_euroc_camchain.yaml").read_text()
    (tmp_path / "camchain-cut.yaml").write_text(chain[:700])
    with pytest.raises(InputError, match=r"Kalibr camchain .*camchain-cut.yaml"):
        read_calibration(tmp_path / "camchain-cut.yaml", camera=0)
    head, _, tail = chain.rpartition("  resolution: [752, 480]\n")
    (tmp_path / "camchain-cut2.yaml").write_text(head + tail)
    with pytest.raises(InputError, match=r"Kalibr camchain .*, cam1: missing the field 'resol"):
        read_calibration(tmp_path / "camchain-cut2.yaml", camera=1)
    (tmp_path / "other.yaml").write_text("a: 1\nb: [1, 2]\n")
    with pytest.raises(InputError, match="not a calibration file jaxcal knows"):
        read_calibration(tmp_path / "other.yaml")
    (tmp_path / "cameras.txt").write_text("1 FOV 640 480 500 500 320 240 0.9\n")
    with pytest.raises(InputError, match=r"cameras.txt, line 1: camera model 'FOV' has no"):
        read_calibration(tmp_path / "cameras.txt")
    (tmp_path / "cameras.txt").write_text("# x\n1 PINHOLE 640 480 500 500 320\n")
    with pytest.raises(InputError, match=r"line 2: PINHOLE takes 4 finite parameters"):
        read_calibration(tmp_path / "cameras.txt")
    (tmp_path / "ros.yaml").write_text(
        "image_width: 640\nimage_height: 480\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
        "  data: [1, 0, 1, 0, 1, 1, 0, 0, 1]\ndistortion_model: fov\n")
    with pytest.raises(InputError, match=r"ROS camera_info .*distortion_model 'fov'"):
        read_calibration(tmp_path / "ros.yaml")


def test_nothing_is_written_when_one_camera_cannot_be(tmp_path):
    cams = CameraSet(("a", "b"), (make("opencv5"), make("fisheye")))
    with pytest.raises(InputError, match="camera 'b'|b.cameramodel"):
        write_cameras(tmp_path / "rig.cameramodel", cams)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="has no COLMAP equivalent"):
        write_cameras(tmp_path / "cameras.txt", CameraSet(("1",), (make("division"),)))
    assert list(tmp_path.iterdir()) == []
    assert read_cameras(DATA / "kalibr_euroc_camchain.yaml").format == "kalibr"
