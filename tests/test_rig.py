"""Joint rig calibration against OpenCV's stereoCalibrate on real data and against synthetic
ground truth (known camera poses, 0.3 px noise)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from conftest import BUNDLED_DATA

from jaxcal import InputError
from jaxcal.calib import calibrate
from jaxcal.io.corners import read_corners
from jaxcal.models import Camera, model_from_name
from jaxcal.rig import RigCalibration, calibrate_rig, read_rig_json, write_rig_json
from jaxcal.rig.init import matrix_to_rotvec, rotation_median, rotvec_to_matrix
from jaxcal.rig.synthetic import line_rig, synthetic_rig

BB = BUNDLED_DATA / "stereo_bumblebee2_chess"


def _bumblebee():
    cams = []
    for side in ("left", "right"):
        cs = read_corners(BB / f"corners_{side}.json")
        keys = [re.findall(r"\d+", n)[-1] for n in cs.names]
        cams.append((list(cs.object_points), list(cs.image_points), cs.image_size, keys))
    return cams


@pytest.fixture(scope="module")
def bumblebee():
    ref = json.loads((BB / "opencv_reference.json").read_text())["stereo"]
    return _bumblebee(), ref


@pytest.fixture(scope="module")
def joint(bumblebee):
    """The joint opencv5 fit of the Bumblebee2 pair (three tests check it)."""
    cams, _ = bumblebee
    return calibrate_rig(cams, "opencv5", names=["left", "right"])


def _angle_deg(R1, R2):
    return float(np.degrees(np.linalg.norm(matrix_to_rotvec(R1 @ np.asarray(R2).T))))


def test_bumblebee_joint_matches_stereo_calibrate(bumblebee, joint):
    _, ref = bumblebee
    s = ref["pinhole_default_joint"]
    rig = joint
    assert rig.status == "converged"
    assert rig.rms_px <= s["rms_px"] * 1.001
    R, T = rig.stereo("left", "right")
    assert np.linalg.norm(T - np.ravel(s["T_right_left"])) < 5e-5  # 0.05 mm
    assert _angle_deg(R, s["R_right_left"]) < 0.005
    for c, side in enumerate(("left", "right")):
        np.testing.assert_allclose(rig.cameras[c].K, s[f"K_{side}"], rtol=1e-5)
    # per-camera statistics are those of the joint residuals
    sq = sum(float(np.sum(c.residuals_px**2)) for c in rig.cameras)
    assert rig.rms_px == pytest.approx(np.sqrt(sq / rig.n_points), rel=1e-12)
    assert np.all(rig.extrinsics_std[1] > 0) and np.all(rig.extrinsics_std[0] == 0)


def test_bumblebee_fixed_intrinsics_match_opencv(bumblebee):
    cams, ref = bumblebee
    s = ref["pinhole_default_fix_intrinsic"]
    rig = calibrate_rig(cams, "opencv5", fix=("skew", "intrinsics"))
    assert rig.rms_px <= s["rms_px"] * 1.001
    R, T = rig.stereo(0, 1)
    assert np.linalg.norm(T - np.ravel(s["T_right_left"])) < 5e-5
    assert _angle_deg(R, s["R_right_left"]) < 0.005
    mono = calibrate(*cams[0][:3], "opencv5")
    np.testing.assert_allclose(rig.cameras[0].theta, mono.theta, rtol=1e-12)
    assert np.all(rig.cameras[0].std_dev == 0)


def test_one_camera_rig_is_calibrate(bumblebee):
    """The joint fit restarts the LM at the single-camera solution, so the two differ by the
    single-camera solve's stopping tolerance (measured: 2.4e-9 relative on p1, the smallest
    coefficient; 1e-12 on the focal lengths)."""
    cams, _ = bumblebee
    rig = calibrate_rig(cams[:1], "opencv5")
    mono = calibrate(*cams[0][:3], "opencv5", view_names=cams[0][3])
    cal = rig.cameras[0]
    np.testing.assert_allclose(cal.theta, mono.theta, rtol=1e-8)
    np.testing.assert_allclose(cal.theta[:4], mono.theta[:4], rtol=1e-10)
    np.testing.assert_allclose(cal.rvecs, mono.rvecs, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(cal.tvecs, mono.tvecs, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(cal.std_dev, mono.std_dev, rtol=1e-6)
    assert cal.rms_px == pytest.approx(mono.rms_px, rel=1e-9)


def test_rig_json_round_trip(joint, tmp_path):
    rig = joint
    write_rig_json(tmp_path / "rig.json", rig)
    back = read_rig_json(tmp_path / "rig.json")
    assert isinstance(back, RigCalibration) and back.camera_names == ("left", "right")
    np.testing.assert_allclose(back.T_cam_ref, rig.T_cam_ref, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(back.cameras[1].theta, rig.cameras[1].theta, rtol=1e-15)
    np.testing.assert_array_equal(back.seen, rig.seen)
    np.testing.assert_allclose(back.covariance, rig.covariance, rtol=1e-15)


def _camera(model, coeffs, f=500.0):
    return Camera(np.array([f, 1.01 * f, 317.0, 242.0, 0.0]), np.array(coeffs, float),
                  model_from_name(model))


def test_rotation_median_ignores_an_outlier():
    rng = np.random.default_rng(3)
    R0 = rotvec_to_matrix(np.array([0.3, -0.2, 1.0]))
    Rs = np.stack([rotvec_to_matrix(rng.normal(scale=1e-3, size=3)) @ R0 for _ in range(9)])
    Rs = np.concatenate([Rs, rotvec_to_matrix(np.array([[0.0, 0.5, 0.0]])) @ R0[None]])
    assert _angle_deg(rotation_median(Rs), R0) < 0.1  # the mean would be ~2.9° off


def test_chain_connected_mixed_rig():
    """Cameras 0 and 3 never see the board together; three lens models in one rig. The 6×4
    board of the Bumblebee2 set and 9–16 views for the opencv5 cameras (seed 1: 11 and 12): their
    single-camera fits run on the program of the Bumblebee2 cameras' fits."""
    models = ["opencv5", "pinhole", "fisheye", "opencv5"]
    cams = [_camera("opencv5", [-0.2, 0.05, 1e-3, -1e-3, 0.0]), _camera("pinhole", []),
            _camera("fisheye", [0.05, -0.01, 2e-3, 0.0], f=300.0),
            _camera("opencv5", [-0.1, 0.02, 0.0, 0.0, 0.0])]
    T = line_rig(4, spacing=0.2, yaw_step_deg=30.0)
    syn = synthetic_rig(cams, [(640, 480)] * 4, T, 24, board=(6, 4), seed=1)
    assert not np.any(syn.seen[0] & syn.seen[3])
    rig = calibrate_rig(list(syn.views), models)
    assert rig.status == "converged"
    for c in range(4):
        w = matrix_to_rotvec(rig.T_cam_ref[c][:3, :3] @ T[c][:3, :3].T)
        e = np.concatenate([w, rig.T_cam_ref[c][:3, 3] - T[c][:3, 3]])
        assert np.all(np.abs(e) <= 4 * rig.extrinsics_std[c] + 1e-12), (c, e, rig.extrinsics_std)
        cal = rig.cameras[c]
        err = np.abs(cal.theta - np.concatenate([cams[c].intrinsics, cams[c].coeffs]))
        assert np.all(err[:4] <= 4 * cal.std_dev[:4]), (c, err[:4], cal.std_dev[:4])


def test_camera_poses_within_three_sigma():
    """100 seeded trials: each camera pose within 3σ (every component, by its own standard
    deviation) in at least 95 % of the (trial, camera) cases."""
    cams = [_camera("opencv5", [-0.15, 0.03, 5e-4, -5e-4, 0.0])] * 3
    T = line_rig(3, spacing=0.15, yaw_step_deg=15.0)
    inside, total = 0, 0
    for seed in range(100):
        syn = synthetic_rig(cams, [(640, 480)] * 3, T, 12, board=(6, 4), seed=seed)
        rig = calibrate_rig(list(syn.views), "opencv5")
        for c in (1, 2):
            w = matrix_to_rotvec(rig.T_cam_ref[c][:3, :3] @ T[c][:3, :3].T)
            e = np.concatenate([w, rig.T_cam_ref[c][:3, 3] - T[c][:3, 3]])
            inside += bool(np.all(np.abs(e) <= 3 * rig.extrinsics_std[c]))
            total += 1
    assert inside / total >= 0.95, (inside, total)


def test_disconnected_rig_is_a_named_error():
    cams = [_camera("opencv5", [-0.1, 0.0, 0.0, 0.0, 0.0])] * 2
    syn = synthetic_rig(cams, [(640, 480)] * 2, line_rig(2), 10, board=(6, 4), seed=0)
    a, b = syn.views
    b = (b[0], b[1], b[2], [f"other{k}" for k in b[3]])
    with pytest.raises(InputError, match=r"\['right'\] share no frame with 'left'"):
        calibrate_rig([a, b], "opencv5", names=["left", "right"])


def test_outlier_is_named_by_camera_and_frame():
    cams = [_camera("opencv5", [-0.1, 0.0, 0.0, 0.0, 0.0])] * 2
    syn = synthetic_rig(cams, [(640, 480)] * 2, line_rig(2), 10, board=(6, 4), seed=4)
    views = [list(v) for v in syn.views]
    imgs = [q.copy() for q in views[1][1]]
    imgs[2][5] += 8.0  # an 8 px error in camera 1, its third view, point 5
    views[1][1] = imgs
    rig = calibrate_rig([tuple(v) for v in views], "opencv5", names=["a", "b"],
                        reject_outliers=5.0)
    assert ("b", views[1][3][2], 5) in rig.rejected
    assert rig.cameras[1].rejected == ((views[1][3][2], 5),)
    assert rig.rms_px < 0.5


def test_bad_arguments_are_named(bumblebee):
    cams, _ = bumblebee
    with pytest.raises(InputError, match="model: 3 entries for 2 cameras"):
        calibrate_rig(cams, ["opencv5"] * 3)
    with pytest.raises(InputError, match="unknown cameras"):
        calibrate_rig(cams, {"middle": "opencv5"}, names=["left", "right"])
    with pytest.raises(InputError, match="unique"):
        calibrate_rig(cams, names=["a", "a"])
    with pytest.raises(InputError, match="unknown parameter"):
        calibrate_rig(cams, fix=[("skew",), ("k9",)])


def test_stable_rig_certifies_each_camera(bumblebee):
    """``stable=True``: each camera's certified-stable fit, held fixed in the joint fit, so its
    certificate is the one in the output; the poses are those of OpenCV's fixed-intrinsics
    stereo calibration to within its own spread (a few tenths of a millimetre)."""
    cams, ref = bumblebee
    rig = calibrate_rig(cams, "opencv5", stable=True)
    assert rig.status == "converged"
    for cal in rig.cameras:
        assert cal.extras["stability"]["certified"] is True
        assert np.all(cal.std_dev == 0)  # held fixed
    _, T = rig.stereo(0, 1)
    T_ref = np.ravel(ref["pinhole_default_fix_intrinsic"]["T_right_left"])
    assert np.linalg.norm(T - T_ref) < 1e-3
    assert rig.rms_px < 0.1


def test_rectified_vertical_disparity_no_worse_than_opencv(bumblebee, joint):
    """The joint fit's rectification aligns the corner pairs at least as well as OpenCV's
    calibration of the same pairs (both rectified by ``stereo_rectify``, corners by exact
    undistortion)."""
    from jaxcal.models import Camera as Cam
    from jaxcal.rig.stereo import rectify_pair, rectify_points, stereo_rectify, vertical_disparity

    cams, ref = bumblebee
    q1, q2 = (np.stack(c[1]) for c in cams)
    rig = joint
    R, T = rig.stereo(0, 1)
    ours = rectify_pair(rig.cameras[0], rig.cameras[1], R, T)
    dy = vertical_disparity(rectify_points(rig.cameras[0].camera, q1, ours.R1, ours.P1)[0],
                            rectify_points(rig.cameras[1].camera, q2, ours.R2, ours.P2)[0])
    s = ref["pinhole_default_joint"]
    m5 = model_from_name("opencv5")
    cv = [Cam(np.array([K[0][0], K[1][1], K[0][2], K[1][2], 0.0]), np.ravel(D), m5)
          for K, D in ((s["K_left"], s["dist_left"]), (s["K_right"], s["dist_right"]))]
    theirs = stereo_rectify(s["K_left"], s["dist_left"], s["K_right"], s["dist_right"],
                            (640, 480), s["R_right_left"], s["T_right_left"])
    dy_cv = vertical_disparity(rectify_points(cv[0], q1, theirs.R1, theirs.P1)[0],
                               rectify_points(cv[1], q2, theirs.R2, theirs.P2)[0])
    assert np.median(np.abs(dy)) <= np.median(np.abs(dy_cv)) * 1.01
    assert np.max(np.abs(dy)) <= np.max(np.abs(dy_cv)) * 1.01


def test_given_intrinsics_held_fixed(bumblebee):
    """OpenCV's own mono intrinsics given and held (CALIB_FIX_INTRINSIC on its values): the
    same stereo extrinsics as its stereoCalibrate."""
    cams, ref = bumblebee
    s = ref["pinhole_default_fix_intrinsic"]
    m5 = model_from_name("opencv5")
    given = [Camera(np.array([K[0][0], K[1][1], K[0][2], K[1][2], 0.0]), np.ravel(D), m5)
             for K, D in ((s["K_left"], s["dist_left"]), (s["K_right"], s["dist_right"]))]
    rig = calibrate_rig(cams, "opencv5", intrinsics=given, fix=("skew", "intrinsics"))
    np.testing.assert_allclose(rig.cameras[1].theta[:4], given[1].intrinsics[:4], rtol=1e-15)
    # OpenCV stops 1e-5 (relative) above this minimum
    assert s["rms_px"] * (1 - 1e-4) <= rig.rms_px <= s["rms_px"]
    R, T = rig.stereo(0, 1)
    assert np.linalg.norm(T - np.ravel(s["T_right_left"])) < 5e-5
    assert _angle_deg(R, s["R_right_left"]) < 0.005
    with pytest.raises(InputError, match="model 'opencv5', but the rig fits 'opencv8'"):
        calibrate_rig(cams, "opencv8", intrinsics=given)
