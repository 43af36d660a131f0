"""``jaxcal undistort`` on two bundled images of data/opencv_left_chessboard, with OpenCV 5.1's
calibration of them (opencv_reference.json): outputs, OpenCV's equivalent, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from jaxcal.calib.result import Calibration
from jaxcal.cli import main
from jaxcal.io import read_calibration, write_calibration_json

cv2 = pytest.importorskip("cv2")

DATA = Path(__file__).resolve().parents[1] / "data" / "opencv_left_chessboard"
IMAGES = [DATA / "images" / "left01.jpg", DATA / "images" / "left12.jpg"]


@pytest.fixture(scope="module")
def calibration(tmp_path_factory) -> tuple[Path, np.ndarray, np.ndarray]:
    ref = json.loads((DATA / "opencv_reference.json").read_text())["calibrations"]
    K, D = np.array(ref["pinhole_default"]["K"]), np.array(ref["pinhole_default"]["dist"])
    cal = Calibration.from_dict(
        {"model": "opencv5", "model_config": {"n": 5}, "image_size": [640, 480],
         "camera_matrix": K.tolist(), "dist_coeffs": D.tolist(), "status": "unknown"},
        "test")  # fmt: skip
    path = tmp_path_factory.mktemp("cal") / "calibration.json"
    write_calibration_json(path, cal)
    return path, K, D


def test_undistort_two_images_as_opencv(calibration, tmp_path, capsys):
    path, K, D = calibration
    out = tmp_path / "out"
    argv = ["undistort", *map(str, IMAGES), "--calibration", str(path), "--alpha", "0.5"]
    assert main([*argv, "--out", str(out)]) == 0
    assert "valid" in capsys.readouterr().out
    names = sorted(p.name for p in out.iterdir())
    assert names == ["left01.png", "left12.png", "new_camera.json", "new_camera.yaml",
                     "valid_mask.png"]  # fmt: skip
    newK, roi = cv2.getOptimalNewCameraMatrix(K, D, (640, 480), 0.5)
    for new_cam in (read_calibration(out / "new_camera.json"),
                    read_calibration(out / "new_camera.yaml")):  # fmt: skip
        assert new_cam.model.name == "pinhole" and tuple(new_cam.image_size) == (640, 480)
        np.testing.assert_allclose(np.asarray(new_cam.K), newK, rtol=1e-6)
    info = json.loads((out / "new_camera.json").read_text())["undistortion"]
    assert info["roi"] == list(roi) and info["alpha"] == 0.5 and 0.9 < info["valid_fraction"] < 1
    mx, my = cv2.initUndistortRectifyMap(K, D, None, newK, (640, 480), cv2.CV_32FC1)
    mask = cv2.imread(str(out / "valid_mask.png"), cv2.IMREAD_UNCHANGED)
    assert mask.shape == (480, 640) and set(np.unique(mask)) == {0, 255}
    inside = (mx >= 0) & (mx <= 639) & (my >= 0) & (my <= 479)
    assert np.array_equal(mask == 255, inside)  # no fold-over in this lens: inside = valid
    for src in IMAGES:
        ours = cv2.imread(str(out / f"{src.stem}.png"), cv2.IMREAD_UNCHANGED)
        ref = cv2.remap(cv2.imread(str(src), cv2.IMREAD_UNCHANGED), mx, my, cv2.INTER_LINEAR)
        assert ours.shape == ref.shape and np.abs(ours.astype(int) - ref).max() <= 1

    # the JAX gather: the same images to OpenCV's 1/32-pixel weights; a rerun replaces the
    # products as a set and keeps the user's files
    (out / "notes.txt").write_text("mine")
    assert main(["undistort", str(IMAGES[0]), "--calibration", str(path), "--alpha", "0.5",
                 "--remap", "jax", "--out", str(out)]) == 0  # fmt: skip
    assert sorted(p.name for p in out.iterdir()) == [
        "left01.png", "new_camera.json", "new_camera.yaml", "notes.txt", "valid_mask.png"]
    ours = cv2.imread(str(out / "left01.png"), cv2.IMREAD_UNCHANGED)
    ref = cv2.remap(cv2.imread(str(IMAGES[0]), cv2.IMREAD_UNCHANGED), mx, my, cv2.INTER_LINEAR)
    diff = np.abs(ours.astype(int) - ref)
    assert diff[mask == 255].max() <= 2 and diff[mask == 255].mean() < 0.3


def test_undistort_bad_input_writes_nothing(calibration, tmp_path, capsys):
    path, _, _ = calibration
    out = tmp_path / "out"
    bad = tmp_path / "bad.json"
    bad.write_text('{"model": "opencv5"')
    assert main(["undistort", str(IMAGES[0]), "--calibration", str(bad), "--out", str(out)]) == 2
    assert "jaxcal: error:" in capsys.readouterr().err and not out.exists()
    # an image of another size than the calibration's, after a good one
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((240, 320), np.uint8))
    argv = ["undistort", str(IMAGES[0]), str(small), "--calibration", str(path)]
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "320x240" in err and "640x480" in err and not out.exists()
    assert main(["undistort", str(IMAGES[0]), "--calibration", str(path), "--alpha", "2",
                 "--out", str(out)]) == 2  # fmt: skip
    assert main(["undistort", str(IMAGES[0]), "--calibration", str(path), "--new-size", "10",
                 "--out", str(out)]) == 2  # fmt: skip
    assert main(["undistort", str(tmp_path / "none.png"), "--calibration", str(path),
                 "--out", str(out)]) == 2  # fmt: skip
    assert not out.exists()


BUMBLEBEE = DATA.parent / "stereo_bumblebee2_chess"


def test_undistort_rig_pair_rectified_as_opencv(tmp_path, capsys):
    ref = json.loads((BUMBLEBEE / "opencv_reference.json").read_text())
    st = ref["stereo"]["pinhole_default_joint"]
    size = tuple(ref["mono"]["left"]["image_size_wh"])
    K1, D1, K2, D2 = (np.array(st[k]) for k in ("K_left", "dist_left", "K_right", "dist_right"))
    R, T = np.array(st["R_right_left"]), np.array(st["T_right_left"]).ravel()

    def camera(name, K, D, pose):
        cal = {"model": "opencv5", "model_config": {"n": 5}, "image_size": list(size),
               "camera_matrix": K.tolist(), "dist_coeffs": D.ravel().tolist(),
               "status": "unknown"}  # fmt: skip
        return {"name": name, "T_cam_ref": pose.tolist(), "calibration": cal}

    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R, T
    rig = {"kind": "rig", "cameras": [camera("left", K1, D1, np.eye(4)),
                                      camera("right", K2, D2, pose)]}  # fmt: skip
    (tmp_path / "rig.json").write_text(json.dumps(rig))
    out = tmp_path / "out"
    left = BUMBLEBEE / "images" / "left01.jpg"
    right = BUMBLEBEE / "images" / "right01.jpg"
    argv = ["undistort", f"left={left}", f"right={right}", "--rig", str(tmp_path / "rig.json"),
            "--pair", "left,right", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "left01.png", "rectification.json", "right01.png", "stereo_left_right.yaml",
        "valid_mask_left.png", "valid_mask_right.png"]
    R1, R2, P1, P2, *_ = cv2.stereoRectify(K1, D1, K2, D2, size, R, T.reshape(3, 1),
                                           flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
    fs = cv2.FileStorage(str(out / "stereo_left_right.yaml"), cv2.FILE_STORAGE_READ)
    for name, want in (("R1", R1), ("R2", R2), ("P1", P1), ("P2", P2)):
        np.testing.assert_allclose(fs.getNode(name).mat(), want, rtol=1e-6, atol=1e-8)
    views = ((left, K1, D1, R1, P1, "left"), (right, K2, D2, R2, P2, "right"))
    for src, K, D, Ri, Pi, cam in views:
        mx, my = cv2.initUndistortRectifyMap(K, D, Ri, Pi, size, cv2.CV_32FC1)
        ref_img = cv2.remap(cv2.imread(str(src), cv2.IMREAD_UNCHANGED), mx, my, cv2.INTER_LINEAR)
        ours = cv2.imread(str(out / f"{src.stem}.png"), cv2.IMREAD_UNCHANGED)
        mask = cv2.imread(str(out / f"valid_mask_{cam}.png"), cv2.IMREAD_UNCHANGED) == 255
        assert 0.9 < mask.mean() <= 1.0
        assert np.abs(ours.astype(int) - ref_img)[mask].max() <= 1
    # errors: --pair without --rig, an unknown camera, a plain IMAGE in rig mode
    assert main(["undistort", str(left), "--pair", "left,right", "--out", str(out)]) == 2
    assert main(["undistort", f"middle={left}", "--rig", str(tmp_path / "rig.json"),
                 "--pair", "left,right", "--out", str(tmp_path / "o2")]) == 2  # fmt: skip
    assert main(["undistort", str(left), "--rig", str(tmp_path / "rig.json"),
                 "--pair", "left,right", "--out", str(tmp_path / "o2")]) == 2  # fmt: skip
    assert not (tmp_path / "o2").exists()


def test_undistort_without_opencv_uses_pillow_and_jax(calibration, tmp_path, monkeypatch):
    import jaxcal.io.detect

    pil = pytest.importorskip("PIL.Image")
    path, K, D = calibration
    monkeypatch.setattr(jaxcal.io.detect, "import_cv2", lambda required=True: None)
    out = tmp_path / "out"
    assert main(["undistort", str(IMAGES[0]), "--calibration", str(path), "--out", str(out)]) == 0
    info = json.loads((out / "new_camera.json").read_text())["undistortion"]
    assert info["remap"] == "jaxcal's JAX bilinear gather"
    ours = np.asarray(pil.open(out / "left01.png"))
    mask = np.asarray(pil.open(out / "valid_mask.png")) == 255
    newK, _ = cv2.getOptimalNewCameraMatrix(K, D, (640, 480), 0.0)
    mx, my = cv2.initUndistortRectifyMap(K, D, None, newK, (640, 480), cv2.CV_32FC1)
    ref = cv2.remap(cv2.imread(str(IMAGES[0]), cv2.IMREAD_UNCHANGED), mx, my, cv2.INTER_LINEAR)
    assert ours.shape == ref.shape and np.abs(ours.astype(int) - ref)[mask].max() <= 2
