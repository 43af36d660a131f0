"""Hand-eye from board corners: PnP with fixed intrinsics, view matching, the reprojection
refinement, and ``jaxcal handeye --corners ... --intrinsics ...``.

Synthetic scenes (ground truth) run everywhere; the KUKA checks skip without
../shared/data/handeye_kuka_1. Every synthetic scene has N_VIEWS views of the same board so the
jitted kernels compile once for the file: the KUKA set's 30 views of a 28×17 board, so that its
checks run on the same programs.
"""

import argparse
import json

import numpy as np
import pytest
from conftest import shared_set
from scipy.spatial.transform import Rotation

import jaxcal
from jaxcal import handeye, models
from jaxcal.calib.observations import make_observations
from jaxcal.cli.handeye import add_handeye_arguments, main_handeye, read_intrinsics
from jaxcal.handeye import corners, diagnostics, poses
from jaxcal.handeye.synthetic import _perturb
from jaxcal.io import CornerSet, read_corners, write_corners

N_VIEWS = 30  # as the KUKA set (handeye_kuka_1): PnP, chain and SE(3) kernels are shared
BOARD = (28, 17)  # the KUKA board's inner corners (476 points per view)
SQUARE_M = 0.01
PIXEL_NOISE = 0.2  # px, standard deviation per coordinate
K = np.array([[820.0, 0.0, 330.0], [0.0, 815.0, 245.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.12, 0.05, 1e-3, -5e-4, 0.0])
TRUTH_TOL = 1e-8  # noise-free: max |difference| of 4×4 entries from the truth (metres for t)
# KUKA: our PnP poses against OpenCV's calibrateCamera poses in the CSV (9 decimals): measured 8e-9
KUKA_POSE_TOL = 1e-7
# KUKA: X of the same classical method from our poses and from OpenCV's (measured 1.2e-9)
KUKA_X_TOL = 1e-6
KUKA_CHAIN_RMS_TOL = 1e-3  # px, against the reference file's 2.443 for PARK


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.ravel(t)
    return T


def _board():
    cols, rows = BOARD
    i = np.arange(cols * rows)
    pts = np.stack([(i % cols) * SQUARE_M, (i // cols) * SQUARE_M, np.zeros(i.size)], 1)
    return pts - np.array([(cols - 1) * SQUARE_M / 2, (rows - 1) * SQUARE_M / 2, 0.0])


def _camera():
    return models.make_camera(models.OpenCV(5), K, DIST)


def _project(T_cam_target, obj):
    p = np.einsum("vij,nj->vni", T_cam_target[:, :3, :3], obj) + T_cam_target[:, None, :3, 3]
    return np.asarray(models.project(_camera(), p))


def _scene(seed, robot_noise=(0.0, 0.0), pixel_noise=0.0, setup="eye-in-hand"):
    """Exact camera poses; the robot poses and the pixels get the noise."""
    sc = handeye.make_scene(seed, N_VIEWS, 0.0, 0.0, setup=setup)
    rng = np.random.default_rng(seed + 1000)
    Tb = sc.T_base_gripper
    if robot_noise[0] > 0:
        Tb = _perturb(rng, Tb, robot_noise[0], 1e-3 * robot_noise[1])
    obj = _board()
    img = _project(sc.T_cam_target, obj) + pixel_noise * rng.normal(size=(N_VIEWS, obj.shape[0], 2))
    return sc, Tb, obj, img


@pytest.fixture(scope="module")
def exact():
    return _scene(11)


@pytest.fixture(scope="module")
def noisy():
    return _scene(12, robot_noise=(0.05, 0.5), pixel_noise=PIXEL_NOISE)


def _obs(obj, img):
    return make_observations([obj] * img.shape[0], list(img))


# ------------------------------------------------------------------ PnP


def test_pnp_recovers_the_truth_and_the_noise_level(exact, noisy):
    sc, _, obj, img = exact
    cp = corners.estimate_camera_poses(_camera(), _obs(obj, img))
    assert cp.status == "converged"
    np.testing.assert_allclose(cp.T_cam_target, sc.T_cam_target, atol=TRUTH_TOL)
    assert cp.rms_px.max() < 1e-8
    sc, _, obj, img = noisy
    cp = corners.estimate_camera_poses(_camera(), _obs(obj, img))
    # at the least-squares pose the RMS is at most the RMS at the true pose, which is the noise
    rms_truth = np.sqrt(np.mean((_project(sc.T_cam_target, obj) - img) ** 2, axis=(1, 2)) * 2)
    assert np.all(cp.rms_px <= rms_truth + 1e-12)
    assert np.all(cp.rms_px > 0.7 * PIXEL_NOISE * np.sqrt(2))
    # local optimality: no small pose perturbation lowers any view's cost
    rng = np.random.default_rng(3)
    for v in range(3):
        for _ in range(5):
            dT = _T(
                Rotation.from_rotvec(1e-5 * rng.normal(size=3)).as_matrix(),
                1e-6 * rng.normal(size=3),
            )
            e = _project((cp.T_cam_target[v] @ dT)[None], obj)[0] - img[v]
            assert np.sqrt(np.mean(e**2) * 2) >= cp.rms_px[v] - 1e-12


# ------------------------------------------------------------------ calibrate_corners


@pytest.mark.parametrize("setup", poses.SETUPS)
def test_calibrate_corners_noise_free_recovers_truth(setup):
    sc, Tb, obj, img = _scene(13, setup=setup)
    r = handeye.calibrate_corners(Tb, _camera(), _obs(obj, img), setup=setup, refine_result=True)
    np.testing.assert_allclose(r.X, sc.X_true, atol=TRUTH_TOL)
    np.testing.assert_allclose(r.Z, sc.Z_true, atol=TRUTH_TOL)
    assert r.certified and r.corners.reprojection_refined and r.corners.reprojection_converged
    assert r.corners.chain_rms_px < 1e-6


def test_reprojection_refinement_reaches_the_chain_minimum(noisy):
    sc, Tb, obj, img = noisy
    cam = _camera()
    g = handeye.calibrate_corners(Tb, cam, _obs(obj, img))
    r = handeye.calibrate_corners(Tb, cam, _obs(obj, img), refine_result=True)
    fit = r.corners
    assert not g.corners.reprojection_refined and g.corners.reprojection_converged is None
    # the chain RMS at the refined point is no higher than at the global result or at the truth
    rms_truth, _ = handeye.reprojection.chain_reprojection_rms(
        sc.X_true, sc.Z_true, Tb, cam, obj, img
    )
    assert fit.chain_rms_px <= g.corners.chain_rms_px + 1e-12
    assert fit.chain_rms_px <= rms_truth + 1e-12
    assert fit.chain_rms_px < fit.chain_rms_px_before
    # and it is close to the truth: robot noise 0.05°, 0.5 mm over N_VIEWS views
    rot = np.degrees(Rotation.from_matrix(r.X[:3, :3] @ sc.X_true[:3, :3].T).magnitude())
    assert rot < 0.1 and np.linalg.norm(r.X[:3, 3] - sc.X_true[:3, 3]) < 2e-3
    # the per-pose diagnostics refer to the refined transforms
    d = json.loads(json.dumps(r.to_json()))
    assert d["chain_reprojection_rms_px"] == pytest.approx(fit.chain_rms_px)
    np.testing.assert_allclose(np.array(d["T_gripper_cam"]), r.X, atol=0)
    A_p, B_p = poses.robot_world_sides(Tb, fit.camera_poses.T_cam_target)
    c = diagnostics.consistency(np.asarray(A_p), np.asarray(B_p), r.X)
    assert d["consistency"]["rotation_deg"] == pytest.approx(c.rotation_deg, rel=1e-12)


def test_calibrate_corners_rejects_mismatched_counts(exact):
    _, Tb, obj, img = exact
    with pytest.raises(jaxcal.InputError, match="one robot pose per view"):
        handeye.calibrate_corners(Tb[:-1], _camera(), _obs(obj, img))


# ------------------------------------------------------------------ matching views to rows


def test_match_views_rules():
    names = ["img_03.png", "img_01.png"]
    # 1. by the robot CSV's image column
    assert corners.match_views(names, {"image": ["img_01.png", "x", "img_03.png"]}, 3) == [2, 0]
    # 2. by a pose_row field per view
    assert corners.match_views(names, {"pose_row": ["7", "9"]}, 2, ["9", "7"]) == [1, 0]
    # 3. by the number in the view name against pose_row ("NN.png" belongs to pose NN)
    assert corners.match_views(names, {"pose_row": ["1", "2", "3"]}, 3) == [2, 0]
    # 4. by order
    assert corners.match_views(["a", "b"], {}, 2) == [0, 1]
    with pytest.raises(jaxcal.InputError, match=r"\['img_03.png'\] have no robot pose"):
        corners.match_views(names, {"pose_row": ["1", "2"]}, 2)
    with pytest.raises(jaxcal.InputError, match="match the same robot pose"):
        corners.match_views(["01.png", "1.png"], {"pose_row": ["1", "2"]}, 2)
    with pytest.raises(jaxcal.InputError, match="3 views and 2 robot poses"):
        corners.match_views(["a", "b", "c"], {}, 2)


# ------------------------------------------------------------------ the command


def _write_inputs(folder, Tb, obj, img, names, robot_rows):
    q = Rotation.from_matrix(Tb[:, :3, :3]).as_quat()  # xyzw
    lines = ["pose_row,x_m,y_m,z_m,qx,qy,qz,qw"]
    for k, T, qq in zip(robot_rows, Tb, q, strict=True):
        lines.append(",".join([str(k)] + [repr(float(v)) for v in (*T[:3, 3], *qq)]))
    (folder / "robot.csv").write_text("\n".join(lines) + "\n")
    cs = CornerSet((640, 480), tuple(names), tuple([obj] * len(names)), tuple(img))
    write_corners(folder / "corners.json", cs)
    cal = {
        "model": "opencv5",
        "image_size": [640, 480],
        "camera_matrix": K.tolist(),
        "dist_coeffs": DIST.tolist(),
    }
    (folder / "calibration.json").write_text(json.dumps(cal))


def _run_cli(argv):
    args = add_handeye_arguments(argparse.ArgumentParser()).parse_args(argv)
    return main_handeye(args)


def test_cli_corners_synthetic(exact, tmp_path):
    sc, Tb, obj, img = exact
    # robot rows numbered 1..N in reverse file order, an extra robot row without an image,
    # views named by pose number: the matching must pair them by number
    order = np.arange(N_VIEWS)[::-1]
    rows = [int(k) + 1 for k in order] + [N_VIEWS + 1]
    Tb_file = np.concatenate([Tb[order], Tb[:1]])
    names = [f"{k + 1:02d}.png" for k in range(N_VIEWS)]
    _write_inputs(tmp_path, Tb_file, obj, img, names, rows)
    out = tmp_path / "out"
    argv = ["--robot", str(tmp_path / "robot.csv"), "--corners", str(tmp_path / "corners.json")]
    argv += ["--intrinsics", str(tmp_path / "calibration.json"), "--refine", "--out", str(out)]
    assert _run_cli(argv) == 0
    d = json.loads((out / "handeye.json").read_text())
    np.testing.assert_allclose(np.array(d["T_gripper_cam"]), sc.X_true, atol=TRUTH_TOL)
    np.testing.assert_allclose(np.array(d["T_base_target"]), sc.Z_true, atol=TRUTH_TOL)
    assert d["certified"] and d["reprojection_refined"] and d["chain_reprojection_rms_px"] < 1e-6
    assert (
        d["inputs"]["robot_pose_of_view"]["01.png"] == "1"
        and d["inputs"]["n_robot_rows"] == N_VIEWS + 1
    )
    assert [r["key"] for r in d["residuals"]] == names
    # the intrinsics from an OpenCV FileStorage YAML instead
    yaml = tmp_path / "calibration.yaml"
    mat = "!!opencv-matrix\n   rows: {r}\n   cols: {c}\n   dt: d\n   data: [{d}]\n"
    yaml.write_text(
        "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: "
        + mat.format(r=3, c=3, d=", ".join(repr(float(v)) for v in K.ravel()))
        + "distortion_coefficients: "
        + mat.format(r=1, c=5, d=", ".join(repr(float(v)) for v in DIST))
    )
    cam = read_intrinsics(yaml)
    np.testing.assert_array_equal(np.asarray(cam.K), K)
    np.testing.assert_array_equal(np.asarray(cam.coeffs), DIST)
    assert _run_cli(argv[:5] + [str(yaml), "--method", "park", "--out", str(out)]) == 0
    d = json.loads((out / "handeye.json").read_text())
    np.testing.assert_allclose(np.array(d["T_gripper_cam"]), sc.X_true, atol=TRUTH_TOL)
    assert d["method"] == "park" and not d["reprojection_refined"] and "inputs" in d
    # --corners needs --intrinsics; --intrinsics goes only with --corners; one source only
    with pytest.raises(jaxcal.InputError, match="--intrinsics"):
        _run_cli(argv[:4] + ["--out", str(out)])
    with pytest.raises(jaxcal.InputError, match="only with --corners"):
        _run_cli(["--robot", argv[1], "--camera", argv[1], "--intrinsics", argv[5]])
    with pytest.raises(SystemExit):
        _run_cli(argv + ["--camera", argv[1]])


# ------------------------------------------------------------------ KUKA


@pytest.fixture(scope="module")
def kuka_cli(tmp_path_factory):
    d = shared_set("handeye_kuka_1")
    tmp = tmp_path_factory.mktemp("kuka_corners")
    ref_cal = json.loads((d / "opencv_reference.json").read_text())["calibrations"]
    cal = ref_cal["pinhole_default"]
    (tmp / "calibration.json").write_text(
        json.dumps(
            {
                "model": "opencv5",
                "image_size": [1928, 1208],
                "camera_matrix": cal["K"],
                "dist_coeffs": cal["dist"],
            }
        )
    )
    argv = ["--robot", str(d / "robot_poses_T_base_gripper.csv"), "--corners"]
    argv += [str(d / "corners.json"), "--intrinsics", str(tmp / "calibration.json")]
    argv += ["--refine", "--out", str(tmp)]
    with pytest.warns(jaxcal.JaxcalWarning, match="outlier"):  # pose 24 after the pixel refine
        assert _run_cli(argv) == 0
    out = json.loads((tmp / "handeye.json").read_text())
    ref = json.loads((d / "opencv_handeye_reference.json").read_text())
    Tb, Tc, _ = handeye.read_robot_camera(
        d / "robot_poses_T_base_gripper.csv", d / "camera_poses_T_cam_target_opencv.csv"
    )
    return d, tmp, out, ref, Tb, Tc


def test_kuka_corners_poses_and_chain_rms_match_reference(kuka_cli):
    d, tmp, out, ref, Tb, Tc = kuka_cli
    Tb_all, robot_columns = handeye.read_pose_csv(d / "robot_poses_T_base_gripper.csv")
    rc = corners.match_robot_corners(Tb_all, robot_columns, read_corners(d / "corners.json"))
    assert rc.robot_rows == tuple(range(30)) and rc.robot_keys[:2] == ("1", "2")
    cam = read_intrinsics(tmp / "calibration.json")
    cp = corners.estimate_camera_poses(cam, rc.observations)
    # PnP with the calibration's intrinsics returns calibrateCamera's own poses
    np.testing.assert_allclose(cp.T_cam_target, Tc, atol=KUKA_POSE_TOL)
    cal = json.loads((d / "opencv_reference.json").read_text())["calibrations"]["pinhole_default"]
    np.testing.assert_allclose(cp.rms_px, cal["per_view_rms_px"], atol=1e-6)
    np.testing.assert_allclose(out["pnp_rms_px"], cal["per_view_rms_px"], atol=1e-6)
    park = ref["calibrateHandEye"]["PARK"]
    r = handeye.calibrate_corners(rc.T_base_gripper, cam, rc.observations, method="park")
    np.testing.assert_allclose(r.X, np.array(park["T_gripper_cam"]), atol=KUKA_X_TOL)
    assert abs(r.corners.chain_rms_px - park["chain_reprojection_rms_px"]) < KUKA_CHAIN_RMS_TOL
    # the command's refined result: below every OpenCV method's chain reprojection RMS
    best = min(v["chain_reprojection_rms_px"] for v in ref["calibrateHandEye"].values())
    best_rw = min(
        v["chain_reprojection_rms_px"] for v in ref["calibrateRobotWorldHandEye"].values()
    )
    assert out["reprojection_refined"] and out["reprojection_converged"]
    assert out["chain_reprojection_rms_px"] < min(best, best_rw)
    assert out["chain_reprojection_rms_px"] < out["chain_reprojection_rms_px_before_refinement"]
    assert out["certified"] and len(out["residuals"]) == 30
    # the same minimum as refine_reprojection from OpenCV's PARK solution and poses
    obj = np.asarray(rc.observations.object_points)
    img = np.asarray(rc.observations.image_points)
    rr = handeye.refine_reprojection(
        np.array(park["T_gripper_cam"]), np.array(park["T_base_target_mean"]), Tb, cam, obj, img
    )
    assert abs(rr.rms_px - out["chain_reprojection_rms_px"]) < 1e-6
