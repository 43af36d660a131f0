"""Hand-eye data that do not make sense are named before anything is certified: robot and camera
rows in different orders, translations in different units, duplicate pose keys. Correct data
(synthetic and the KUKA set) give no warning: jaxcal warnings are errors in the test suite."""

import numpy as np
import pytest
from conftest import shared_set

from jaxcal import InputError, JaxcalWarning, handeye
from jaxcal.handeye import poses
from jaxcal.handeye.synthetic import make_scene

SCENE = make_scene(seed=4, n_poses=12)


def _pairs(Tb, Tc, setup="eye-in-hand"):
    A_p, B_p = poses.robot_world_sides(*poses.validate_poses(Tb, Tc, setup), setup)
    return poses.motion_pairs(A_p, B_p, "X")


def test_correct_pairs_satisfy_the_screw_invariants():
    rep = poses.PairingReport(*map(np.asarray, _pairs(SCENE.T_base_gripper, SCENE.T_cam_target)))
    assert rep.median_angle_diff_deg < 0.3  # the scene's 0.1° pose noise
    assert 0.5 < rep.translation_factor < 2.0
    assert not rep.mispaired and not rep.unit_mismatch


def test_shuffled_rows_are_named():
    Tc = SCENE.T_cam_target[np.random.default_rng(0).permutation(12)]
    with pytest.warns(JaxcalWarning, match="not paired correctly"):
        poses.check_pairing(*_pairs(SCENE.T_base_gripper, Tc))


def test_millimetres_against_metres_are_named():
    Tb = SCENE.T_base_gripper.copy()
    Tb[:, :3, 3] *= 1000.0
    with pytest.warns(JaxcalWarning, match=r"different length units \(mm and m\?\)"):
        poses.check_pairing(*_pairs(Tb, SCENE.T_cam_target))


def test_duplicate_pose_keys_are_an_error(tmp_path):
    from jaxcal.handeye.io import unique_index

    assert unique_index(["1", "2", None, None], "x") == {"1": 0, "2": 1}
    with pytest.raises(InputError, match=r"robot.csv: pose_row: duplicate keys \['2'\]"):
        unique_index(["1", "2", "2"], "robot.csv: pose_row")


def test_kuka_pairs_are_consistent():
    d = shared_set("handeye_kuka_1")
    Tb, Tc, _ = handeye.read_robot_camera(
        d / "robot_poses_T_base_gripper.csv", d / "camera_poses_T_cam_target_opencv.csv"
    )
    rep = poses.check_pairing(*_pairs(Tb, Tc))
    assert rep.median_angle_diff_deg < 0.5 and 0.5 < rep.translation_factor < 2.0
