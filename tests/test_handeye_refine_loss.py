"""The refinement's L1 rotation loss and decoupled option (:mod:`jaxcal.handeye.refine`).

Checked against the truth of synthetic scenes, against independent minimisers (scipy
Nelder–Mead of the mean angle, numpy least squares of the translations, central differences of
the L1 cost) and, when ../shared/data/handeye_kuka_1 is present, against OpenCV's reference
spreads of the KUKA data.
"""

import json

import numpy as np
import pytest
from conftest import shared_set
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

import jaxcal
from jaxcal import handeye
from jaxcal.handeye import diagnostics, poses, refine

N_POSES = 20
EXACT_TOL = 1e-9  # rad and metres, noise-free data
VARIANTS = (("l1", False), ("l1", True), ("l2", True))


def _sides(Tb, Tc):
    return tuple(np.asarray(a) for a in poses.robot_world_sides(Tb, Tc))


def _errors(T, T_true):
    """Rotation (rad) and translation (m) error of T."""
    rot = (Rotation.from_matrix(T[:3, :3]).inv() * Rotation.from_matrix(T_true[:3, :3])).magnitude()
    return float(rot), float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))


def _perturb(T, rotvec, dt):
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(rotvec).as_matrix()
    out[:3, 3] += dt
    return out


def _angles(A_p, B_p, RX, RZ):
    """Per-pose angles (rad) of ``R_Zᵀ R_A' R_X R_B'ᵀ``."""
    R = RZ.T[None] @ A_p[:, :3, :3] @ RX[None] @ np.swapaxes(B_p[:, :3, :3], 1, 2)
    return Rotation.from_matrix(R).magnitude()


@pytest.mark.parametrize(("loss", "decoupled"), VARIANTS)
def test_exact_data_recovered(loss, decoupled):
    sc = handeye.make_scene(3, N_POSES, 0.0, 0.0)
    A_p, B_p = _sides(sc.T_base_gripper, sc.T_cam_target)
    X0 = _perturb(sc.X_true, np.radians([1.5, -1.0, 2.0]), [0.02, -0.01, 0.015])
    Z0 = _perturb(sc.Z_true, np.radians([-1.0, 2.0, 0.5]), [-0.03, 0.02, 0.01])
    r = refine.refine_geometric(X0, Z0, A_p, B_p, rotation_loss=loss, decoupled=decoupled)
    assert r.converged
    for T, T_true in ((r.X, sc.X_true), (r.Z, sc.Z_true)):
        e_rot, e_t = _errors(T, T_true)
        assert e_rot < EXACT_TOL and e_t < EXACT_TOL


OUTLIER_DEG = 3.0  # one robot pose's rotation off by this much (about 50 mm at the target)
OUTLIER_GAIN = 0.5  # L1 rotation error below this fraction of least squares' (measured 0.2-0.35)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gross_outlier_pose_l1_closer_to_truth(seed):
    sc = handeye.make_scene(seed, N_POSES, 0.1, 1.0)
    Tb = np.array(sc.T_base_gripper)
    Tb[3, :3, :3] = (
        Tb[3, :3, :3]
        @ Rotation.from_rotvec(np.radians(OUTLIER_DEG) * np.array([0.6, 0.8, 0.0])).as_matrix()
    )
    A_p, B_p = _sides(Tb, sc.T_cam_target)
    e_l2 = _errors(refine.refine_geometric(sc.X_true, sc.Z_true, A_p, B_p).X, sc.X_true)[0]
    for decoupled in (False, True):
        r = refine.refine_geometric(
            sc.X_true, sc.Z_true, A_p, B_p, rotation_loss="l1", decoupled=decoupled
        )
        assert _errors(r.X, sc.X_true)[0] < OUTLIER_GAIN * e_l2


def test_decoupled_l1_is_least_absolute_deviation_then_least_squares():
    sc = handeye.make_scene(1, N_POSES, 0.1, 1.0)
    A_p, B_p = _sides(sc.T_base_gripper, sc.T_cam_target)
    r = refine.refine_geometric(sc.X_true, sc.Z_true, A_p, B_p, rotation_loss="l1", decoupled=True)
    RX, RZ = r.X[:3, :3], r.Z[:3, :3]
    ours = _angles(A_p, B_p, RX, RZ).sum()

    def total_angle(p):
        return _angles(
            A_p,
            B_p,
            RX @ Rotation.from_rotvec(p[:3]).as_matrix(),
            RZ @ Rotation.from_rotvec(p[3:]).as_matrix(),
        ).sum()

    nm = minimize(
        total_angle,
        np.full(6, 1e-3),
        method="Nelder-Mead",
        options={"xatol": 1e-12, "fatol": 1e-15, "maxiter": 20000, "maxfev": 20000},
    )
    assert ours <= nm.fun * (1 + 1e-9)
    # translations: linear least squares of t_Zi − t_Z = R_A'(R_X t_B'⁻¹ + t_X) + t_A' − t_Z
    RA, tA = A_p[:, :3, :3], A_p[:, :3, 3]
    Binv = diagnostics._inv(B_p)
    M = np.concatenate([RA, -np.broadcast_to(np.eye(3), RA.shape)], axis=2).reshape(-1, 6)
    rhs = -(np.einsum("nij,jk,nk->ni", RA, RX, Binv[:, :3, 3]) + tA).reshape(-1)
    t = np.linalg.lstsq(M, rhs, rcond=None)[0]
    np.testing.assert_allclose(r.X[:3, 3], t[:3], atol=EXACT_TOL)
    np.testing.assert_allclose(r.Z[:3, 3], t[3:], atol=EXACT_TOL)


def test_joint_l1_is_stationary_point_of_its_cost():
    sc = handeye.make_scene(2, N_POSES, 0.1, 1.0)
    A_p, B_p = _sides(sc.T_base_gripper, sc.T_cam_target)
    s_rot, s_t = np.radians(0.1), 1e-3
    r = refine.refine_geometric(
        sc.X_true, sc.Z_true, A_p, B_p, (s_rot, s_t), rotation_loss="l1", decoupled=False
    )
    b = s_rot / 2  # the documented scale of the L1 loss

    def cost(p):
        X = _perturb(r.X, p[0:3], p[3:6])
        Z = _perturb(r.Z, p[6:9], p[9:12])
        th = _angles(A_p, B_p, X[:3, :3], Z[:3, :3])
        d = np.linalg.norm(
            diagnostics.predicted_constants(A_p, B_p, X)[:, :3, 3] - Z[:3, 3], axis=1
        )
        return th.sum() / b + (d**2).sum() / (2 * s_t**2)

    def grad(p, h):
        return np.array([(cost(p + h * e) - cost(p - h * e)) / (2 * h) for e in np.eye(12)])

    g0 = grad(np.zeros(12), 1e-7)
    # against the gradient 1e-4 rad / 0.1 mm away from the solution (below the noise)
    g1 = grad(np.full(12, 1e-4), 1e-7)
    assert np.linalg.norm(g0) < 1e-3 * np.linalg.norm(g1)


def test_unknown_rotation_loss_rejected():
    sc = handeye.make_scene(0, N_POSES, 0.1, 1.0)
    A_p, B_p = _sides(sc.T_base_gripper, sc.T_cam_target)
    with pytest.raises(jaxcal.InputError, match="rotation_loss"):
        refine.refine_geometric(sc.X_true, sc.Z_true, A_p, B_p, rotation_loss="huber")
    with pytest.raises(jaxcal.InputError, match="rotation_loss"):
        handeye.calibrate(
            sc.T_base_gripper,
            sc.T_cam_target,
            method="tsai",
            refine_result=True,
            rotation_loss="L1",
        )


KUKA_ROT_MAX_SLACK = 1.02  # rot max within 2 % of the best OpenCV method's (measured 1.0097)


def test_kuka_l1_decoupled_spread_no_worse_than_opencv():
    d = shared_set("handeye_kuka_1")
    Tb, Tc, _ = handeye.read_robot_camera(
        d / "robot_poses_T_base_gripper.csv", d / "camera_poses_T_cam_target_opencv.csv"
    )
    ref = json.loads((d / "opencv_handeye_reference.json").read_text())
    spreads = [
        v["target_in_base_spread"]
        for group in ("calibrateHandEye", "calibrateRobotWorldHandEye")
        for v in ref[group].values()
    ]
    tsai = ref["calibrateHandEye"]["TSAI"]["target_in_base_spread"]
    assert tsai["rot_deg_mean"] == min(s["rot_deg_mean"] for s in spreads)
    r = handeye.calibrate(
        Tb, Tc, method="global", refine_result=True, rotation_loss="l1", decoupled=True
    )
    c = r.consistency
    assert r.certified and r.status != "refine_not_converged"
    assert c.rotation_deg <= tsai["rot_deg_mean"]
    assert c.translation_mm <= 1e3 * min(s["trans_m_rms"] for s in spreads)
    assert c.translation_mm_max <= 1e3 * min(s["trans_m_max"] for s in spreads)
    assert c.rotation_deg_max <= KUKA_ROT_MAX_SLACK * min(s["rot_deg_max"] for s in spreads)
