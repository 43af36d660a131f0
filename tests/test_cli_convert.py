"""``jaxcal convert`` (in process, ``jaxcal.cli.main``): mono calibrations and rigs between the
formats, ``diagnose`` on converted files, exit status 2 and nothing written on bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from jaxcal.cli import main
from jaxcal.io import read_calibration, read_corners, write_calibration_json
from jaxcal.io.formats import read_kalibr, read_mrcal, read_ros
from jaxcal.rig.result import read_rig_json

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "interchange"
EUROC = DATA / "kalibr_euroc_camchain.yaml"


def same(a, b, tol=1e-12):
    assert tuple(a.image_size) == tuple(b.image_size)
    ca, cb = np.asarray(a.dist_coeffs), np.asarray(b.dist_coeffs)
    n = max(ca.size, cb.size)
    np.testing.assert_allclose(np.asarray(b.camera.intrinsics), np.asarray(a.camera.intrinsics),
                               rtol=tol, atol=tol)
    np.testing.assert_allclose(np.pad(cb, (0, n - cb.size)), np.pad(ca, (0, n - ca.size)),
                               rtol=tol, atol=1e-15)


@pytest.fixture(scope="module")
def opencv_json(tmp_path_factory):
    """OpenCV's calibration of the bundled left camera as a jaxcal calibration.json."""
    pytest.importorskip("cv2")
    from _io_helpers import opencv_calibration

    cs = read_corners(ROOT / "data" / "opencv_left_chessboard" / "corners.json")
    path = tmp_path_factory.mktemp("cal") / "calibration.json"
    write_calibration_json(path, opencv_calibration(cs))
    return path


def test_mono_through_every_format_and_diagnose(tmp_path, opencv_json, capsys):
    cal = read_calibration(opencv_json)
    chain = ["c.cameramodel", "cameras.txt", "c_camera_info.yaml", "c.yaml", "back.json"]
    src = opencv_json
    for name in chain:
        assert main(["convert", str(src), str(tmp_path / name)]) == 0
        src = tmp_path / name
        same(cal, read_calibration(src))
    back = read_calibration(tmp_path / "back.json")
    assert back.model.name == "opencv5"
    assert "wrote" in capsys.readouterr().out
    # diagnose certifies the converted mrcal model as it does the original
    assert main(["diagnose", str(tmp_path / "c.cameramodel")]) == 0
    assert "certified stable" in capsys.readouterr().out


def test_kalibr_rig_to_rig_json_mrcal_folder_and_back(tmp_path, capsys):
    assert main(["convert", str(EUROC), str(tmp_path / "rig.json")]) == 0
    rig = read_rig_json(tmp_path / "rig.json")
    src = read_kalibr(EUROC)
    assert rig.camera_names == ("cam0", "cam1")
    np.testing.assert_array_equal(rig.T_cam_ref, src.T_cam_ref)
    # rig.json → camchain: the same chain
    assert main(["convert", str(tmp_path / "rig.json"), str(tmp_path / "camchain.yaml")]) == 0
    again = read_kalibr(tmp_path / "camchain.yaml")
    np.testing.assert_allclose(again.T_cam_ref, src.T_cam_ref, rtol=0, atol=1e-15)
    for a, b in zip(src.calibrations, again.calibrations, strict=True):
        same(a, b, 0)
    # diagnose a camera of the converted camchain
    assert main(["diagnose", str(tmp_path / "camchain.yaml"), "--camera", "cam1"]) == 0
    # a folder of mrcal files is a rig, each file's rt_cam_ref its camera's pose
    mrcal_dir = tmp_path / "mrcal"
    mrcal_dir.mkdir()
    for name, model in (("a", "opencv5"), ("b", "opencv8")):
        assert main(["convert", str(DATA / f"jaxcal_written_{model}.cameramodel"),
                     str(mrcal_dir / f"{name}.cameramodel")]) == 0
    assert main(["convert", str(mrcal_dir), str(tmp_path / "rig2.json")]) == 0
    rig2 = read_rig_json(tmp_path / "rig2.json")
    assert rig2.camera_names == ("a", "b")
    _, T_b = read_mrcal(DATA / "jaxcal_written_opencv8.cameramodel")
    np.testing.assert_allclose(rig2.T_cam_ref[1], T_b, rtol=0, atol=1e-15)
    assert main(["convert", str(tmp_path / "rig2.json"), str(tmp_path / "m.cameramodel")]) == 0
    np.testing.assert_allclose(read_mrcal(tmp_path / "m_b.cameramodel")[1], T_b, atol=1e-15)
    capsys.readouterr()


def test_rig_to_ros_pair_writes_the_rectification(tmp_path):
    from jaxcal.rig.stereo import rectify_pair

    assert main(["convert", str(EUROC), str(tmp_path / "stereo.yaml"), "--to", "ros"]) == 0
    left, right = read_ros(tmp_path / "stereo_cam0.yaml"), read_ros(tmp_path / "stereo_cam1.yaml")
    cams = read_kalibr(EUROC)
    T = cams.T_cam_ref[1]
    rect = rectify_pair(cams.calibrations[0], cams.calibrations[1], T[:3, :3], T[:3, 3])
    np.testing.assert_allclose(left.extras["ros"]["rectification_matrix"], rect.R1, atol=1e-15)
    np.testing.assert_allclose(right.extras["ros"]["projection_matrix"], rect.P2, atol=1e-12)
    P2 = np.asarray(right.extras["ros"]["projection_matrix"])
    # ROS's Tx = −fx'·baseline: camera 1 is 11 cm to the right of camera 0
    assert abs(-P2[0, 3] / P2[0, 0] - 0.1101) < 1e-3
    same(cams.calibrations[1], right, 0)


def test_rig_to_colmap_notes_the_lost_poses_and_camera_picks_one(tmp_path, capsys):
    assert main(["convert", str(EUROC), str(tmp_path / "cameras.txt")]) == 0
    assert "holds no extrinsics" in capsys.readouterr().err
    assert main(["convert", str(tmp_path / "cameras.txt"), str(tmp_path / "one.json"),
                 "--camera", "2"]) == 0
    same(read_kalibr(EUROC).calibrations[1], read_calibration(tmp_path / "one.json"))
    # several cameras without poses make no rig
    assert main(["convert", str(tmp_path / "cameras.txt"), str(tmp_path / "rig.json")]) == 2
    assert "no extrinsics" in capsys.readouterr().err
    assert not (tmp_path / "rig.json").exists()


def test_opencv_stereo_round_trip(tmp_path):
    assert main(["convert", str(EUROC), str(tmp_path / "stereo.yaml")]) == 0
    assert main(["convert", str(tmp_path / "stereo.yaml"), str(tmp_path / "camchain.yaml")]) == 0
    a, b = read_kalibr(EUROC), read_kalibr(tmp_path / "camchain.yaml")
    np.testing.assert_allclose(b.T_cam_ref, a.T_cam_ref, rtol=0, atol=1e-15)
    assert [c.model.name for c in b.calibrations] == ["fisheye", "fisheye"]


def test_bad_input_writes_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    # a fisheye rig has no mrcal equivalent: status 2, no file
    assert main(["convert", str(EUROC), str(out / "rig.cameramodel")]) == 2
    err = capsys.readouterr().err
    assert "has no mrcal equivalent" in err and ".tmp-" not in err
    assert main(["convert", str(DATA / "mrcal_cam0.splined.cameramodel"), str(out / "x.json")]) == 2
    assert "LENSMODEL_SPLINED" in capsys.readouterr().err
    cut = tmp_path / "camchain-cut.yaml"
    cut.write_text(EUROC.read_text()[:700])
    assert main(["convert", str(cut), str(out / "rig.json")]) == 2
    assert "Kalibr camchain" in capsys.readouterr().err
    assert main(["convert", str(EUROC), str(out / "x.json"), "--to", "nonsense"]) == 2
    assert main(["convert", str(EUROC), str(out / "x.xml")]) == 2
    assert "YAML, not XML" in capsys.readouterr().err
    assert main(["convert", str(tmp_path / "missing.json"), str(out / "x.json")]) == 2
    assert main(["convert", str(EUROC), str(out)]) == 2  # a folder needs --to
    assert list(out.iterdir()) == []
    assert main(["convert", str(EUROC), str(out), "--to", "kalibr"]) == 0
    assert [p.name for p in out.iterdir()] == ["camchain.yaml"]
    assert read_mrcal(DATA / "jaxcal_written_opencv8.cameramodel")[0].model.name == "opencv8"


def test_a_rig_calibration_writes_to_kalibr_with_its_overlaps(tmp_path):
    import dataclasses

    from jaxcal.cli.convert import rig_of
    from jaxcal.io.formats import CameraSet, write_kalibr

    cams = read_kalibr(EUROC)
    three = CameraSet(("a", "b", "c"), cams.calibrations + cams.calibrations[:1],
                      np.stack([*cams.T_cam_ref, cams.T_cam_ref[1] @ cams.T_cam_ref[1]]))
    seen = np.array([[1, 1, 0], [1, 0, 1], [0, 0, 1]], bool)  # c shares a frame with b only
    rig = dataclasses.replace(rig_of(three), seen=seen, frame_names=("f1", "f2", "f3"),
                              T_ref_board=np.stack([np.eye(4)] * 3))
    write_kalibr(tmp_path / "camchain.yaml", CameraSet.from_rig(rig))
    back = read_kalibr(tmp_path / "camchain.yaml")
    assert back.overlaps == ((1,), (0, 2), (1,))
    np.testing.assert_allclose(back.T_cam_ref, rig.T_cam_ref, rtol=0, atol=1e-12)
