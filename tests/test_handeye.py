"""Hand-eye calibration: OpenCV agreement, truth recovery, certificate, refinement, bad input.

Synthetic scenes all have N_POSES poses so the jitted kernels compile once for the file.
"""

import json
import warnings

import numpy as np
import pytest
from conftest import shared_set
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

import jaxcal
from jaxcal import handeye
from jaxcal.handeye import diagnostics, globalopt, poses, refine
from jaxcal.handeye import polynomial as hp

cv2 = pytest.importorskip("cv2")

N_POSES = 15
N_TRIALS = 5  # the 100-trial sweep is benchmarks/bench_handeye.py
# same algorithm, same data: max |difference| of 4×4 entries (metres for t). Measured ≤ 4e-14,
# except PARK on KUKA (2e-10): OpenCV takes (MᵀM)^(-1/2) by an eigen-decomposition of MᵀM.
OPENCV_TOL = 1e-8
TRUTH_TOL = 1e-9  # noise-free data: max |difference| from the truth
CV_HE = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
CV_RW = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.ravel(t)
    return T


def _inv(T):
    return _T(T[:3, :3].T, -T[:3, :3].T @ T[:3, 3])


def cv_hand_eye(name, T_robot, T_cam):
    R, t = cv2.calibrateHandEye(
        [T[:3, :3] for T in T_robot],
        [T[:3, 3:4] for T in T_robot],
        [T[:3, :3] for T in T_cam],
        [T[:3, 3:4] for T in T_cam],
        method=CV_HE[name],
    )
    return _T(R, t)


def cv_robot_world(name, T_world2cam, T_base2gripper):
    """OpenCV's (T_base2world, T_gripper2cam) as 4×4."""
    Rbw, tbw, Rgc, tgc = cv2.calibrateRobotWorldHandEye(
        [T[:3, :3] for T in T_world2cam],
        [T[:3, 3:4] for T in T_world2cam],
        [T[:3, :3] for T in T_base2gripper],
        [T[:3, 3:4] for T in T_base2gripper],
        method=CV_RW[name],
    )
    return _T(Rbw, tbw), _T(Rgc, tgc)


def rot_err_deg(T, T_ref):
    return float(
        np.degrees(
            (
                Rotation.from_matrix(T[:3, :3]).inv() * Rotation.from_matrix(T_ref[:3, :3])
            ).magnitude()
        )
    )


@pytest.fixture(scope="module")
def noisy_scenes():
    return [handeye.make_scene(100 + k, N_POSES, 0.1, 1.0) for k in range(N_TRIALS)]


@pytest.fixture(scope="module")
def solved(noisy_scenes):
    """``solved(k, method, refine)``: handeye.calibrate of noisy scene k with default options,
    computed once for the file (the median test and the single-scene tests share the solves)."""
    cache = {}

    def get(k, method="global", refine_result=False):
        if (k, method, refine_result) not in cache:
            sc = noisy_scenes[k]
            cache[k, method, refine_result] = handeye.calibrate(
                sc.T_base_gripper, sc.T_cam_target, method=method, refine_result=refine_result
            )
        return cache[k, method, refine_result]

    return get


@pytest.fixture(scope="module")
def exact_scenes():
    return {s: handeye.make_scene(7, N_POSES, 0.0, 0.0, setup=s) for s in poses.SETUPS}


# ------------------------------------------------------------------ agreement with OpenCV


def test_classical_methods_match_opencv_eye_in_hand(noisy_scenes):
    for sc in noisy_scenes[:2]:
        Tb, Tc = sc.T_base_gripper, sc.T_cam_target
        for m in CV_HE:
            r = handeye.calibrate(Tb, Tc, method=m)
            np.testing.assert_allclose(r.T_gripper_cam, cv_hand_eye(m, Tb, Tc), atol=OPENCV_TOL)
        for m in CV_RW:
            T_base_target_inv, T_cam_gripper = cv_robot_world(m, Tc, [_inv(T) for T in Tb])
            r = handeye.calibrate(Tb, Tc, method=m)
            np.testing.assert_allclose(r.T_gripper_cam, _inv(T_cam_gripper), atol=OPENCV_TOL)
            np.testing.assert_allclose(r.T_base_target, _inv(T_base_target_inv), atol=OPENCV_TOL)


def test_classical_methods_match_opencv_eye_to_hand():
    sc = handeye.make_scene(3, N_POSES, 0.1, 1.0, setup="eye-to-hand")
    Tb, Tc = sc.T_base_gripper, sc.T_cam_target
    for m in CV_HE:  # OpenCV's eye-to-hand recipe: pass T_gripper_base, get T_base_cam
        r = handeye.calibrate(Tb, Tc, setup="eye-to-hand", method=m)
        ref = cv_hand_eye(m, [_inv(T) for T in Tb], Tc)
        np.testing.assert_allclose(r.T_base_cam, ref, atol=OPENCV_TOL)
    for m in CV_RW:  # world = target: T_cam_target X = Z T_base_gripper
        T_target_gripper, T_cam_base = cv_robot_world(m, Tc, Tb)
        r = handeye.calibrate(Tb, Tc, setup="eye-to-hand", method=m)
        np.testing.assert_allclose(r.T_gripper_target, _inv(T_target_gripper), atol=OPENCV_TOL)
        np.testing.assert_allclose(r.T_base_cam, _inv(T_cam_base), atol=OPENCV_TOL)


# ------------------------------------------------------------------ truth


@pytest.mark.parametrize("setup", poses.SETUPS)
def test_noise_free_every_method_recovers_truth(exact_scenes, setup):
    sc = exact_scenes[setup]
    for m in handeye.METHODS:
        r = handeye.calibrate(sc.T_base_gripper, sc.T_cam_target, setup=setup, method=m)
        np.testing.assert_allclose(r.X, sc.X_true, atol=TRUTH_TOL, err_msg=m)
        np.testing.assert_allclose(r.Z, sc.Z_true, atol=TRUTH_TOL, err_msg=m)
        if m.startswith("global"):
            assert r.certified, m
    r = handeye.calibrate(sc.T_base_gripper, sc.T_cam_target, setup=setup, refine_result=True)
    np.testing.assert_allclose(r.X, sc.X_true, atol=TRUTH_TOL)
    np.testing.assert_allclose(r.Z, sc.Z_true, atol=TRUTH_TOL)


def test_global_certified_and_no_worse_than_best_opencv_median(noisy_scenes, solved):
    errs = {m: ([], []) for m in ["global", "global-axxb", "global+refine", *CV_HE, *CV_RW]}
    scenes = noisy_scenes + [
        handeye.make_scene(200 + k, N_POSES, 0.1, 1.0) for k in range(N_MEDIAN_TRIALS - N_TRIALS)
    ]
    for i, sc in enumerate(scenes):
        Tb, Tc = sc.T_base_gripper, sc.T_cam_target
        for m in ("global", "global-axxb"):
            r = solved(i, m) if i < N_TRIALS else handeye.calibrate(Tb, Tc, method=m)
            assert r.certified and r.status == "certified"
            g = r.global_solution
            # the gap in the units certification is defined in (the cost scaled to unit
            # largest coefficient: globalopt.global_minimum) within the certificate's tolerance:
            # the verified bound lies within 1e-6 of the polished minimum relative to the
            # cost's largest coefficient (the verified bound is rigorous, hence below the
            # solver's value; on these scenes the scaled gap reaches 1.1e-7; in Q's own units
            # the AlmostSolved AX = ZB scene of seed 203 has 1.5e-5, docs/polyopt.md)
            scale = g.bound / g.relaxation.bound  # globalopt scales Q by its largest entry
            assert g.relaxation.bound > 0 and scale > 0
            gap_scaled = (g.cost - g.bound) / scale
            tol = globalopt.OPTIMALITY_TOL * max(1.0, abs(g.relaxation.bound))
            assert gap_scaled <= tol, (gap_scaled, tol)
            errs[m][0].append(rot_err_deg(r.X, sc.X_true))
            errs[m][1].append(np.linalg.norm(r.X[:3, 3] - sc.X_true[:3, 3]))
        r = handeye.calibrate(Tb, Tc, method="global", refine_result=True)
        errs["global+refine"][0].append(rot_err_deg(r.X, sc.X_true))
        errs["global+refine"][1].append(np.linalg.norm(r.X[:3, 3] - sc.X_true[:3, 3]))
        for m in CV_HE:
            X = cv_hand_eye(m, Tb, Tc)
            errs[m][0].append(rot_err_deg(X, sc.X_true))
            errs[m][1].append(np.linalg.norm(X[:3, 3] - sc.X_true[:3, 3]))
        for m in CV_RW:
            _, T_cam_gripper = cv_robot_world(m, Tc, [_inv(T) for T in Tb])
            X = _inv(T_cam_gripper)
            errs[m][0].append(rot_err_deg(X, sc.X_true))
            errs[m][1].append(np.linalg.norm(X[:3, 3] - sc.X_true[:3, 3]))
    med = {m: (np.median(r), np.median(t)) for m, (r, t) in errs.items()}
    best_r = min(v[0] for m, v in med.items() if not m.startswith("global"))
    best_t = min(v[1] for m, v in med.items() if not m.startswith("global"))
    # global + refinement: no worse than the best OpenCV median, in rotation and translation
    assert med["global+refine"][0] <= best_r, med
    assert med["global+refine"][1] <= best_t, med
    # the global minimum of the Frobenius cost alone: within the sampling error of the medians
    assert med["global"][0] <= best_r * GLOBAL_MEDIAN_SLACK, med
    assert med["global"][1] <= best_t * GLOBAL_MEDIAN_SLACK, med


# Medians over N_MEDIAN_TRIALS seeded trials (n = 15). Methods that are all near-optimal differ
# by less than the sampling error of such a median (~10 % for 20 trials): measured here, the
# global minimum with the estimated translation weight is 12 % below (rotation) and 0.3 % above
# (translation) the best OpenCV median (with w = 1: 6 % and 4 % above); on the 100-trial sweep
# (benchmarks/bench_handeye.py) 6 % below and 1.5 % above. Global + refinement is below the best
# in both, here and there.
N_MEDIAN_TRIALS = 20
GLOBAL_MEDIAN_SLACK = 1.10


# ------------------------------------------------------------------ the polynomial


def test_estimated_translation_weight_is_the_residual_ratio(noisy_scenes, solved):
    """Default global solve: w² = Σ‖rotation part‖²_F / Σ|translation part|² at the w = 1
    solution (computed here with numpy), then a certified re-solve at that w."""
    sc = noisy_scenes[2]
    A_p, B_p = (np.asarray(a) for a in poses.robot_world_sides(sc.T_base_gripper, sc.T_cam_target))

    def parts(X, Z):
        rot = A_p[:, :3, :3] @ X[:3, :3] - Z[:3, :3] @ B_p[:, :3, :3]
        tr = (A_p[:, :3, :3] @ X[:3, 3:4])[..., 0] + A_p[:, :3, 3]
        tr = tr - (Z[:3, :3] @ B_p[:, :3, 3].T).T - Z[:3, 3]
        return np.sum(rot**2), np.sum(tr**2)

    g1 = globalopt.solve_axzb(A_p, B_p, 1.0)
    s_rot, s_tr = parts(g1.X, g1.Z)
    assert g1.cost == pytest.approx(s_rot + s_tr, rel=1e-8)  # the reduced cost is this sum
    r = solved(2)
    g = r.global_solution
    assert g.weight_rounds == 1 and g.translation_weight == pytest.approx(np.sqrt(s_rot / s_tr))
    assert 1.2 < g.translation_weight < 3.0  # ~√(2 s_r²/s_t²) of the noise (0.1°, 1 mm + lever)
    assert r.certified
    s_rot2, s_tr2 = parts(g.X, g.Z)
    assert g.cost == pytest.approx(s_rot2 + g.translation_weight**2 * s_tr2, rel=1e-8)
    # the re-solve is the minimum of its own weighted cost: no lower than at the w = 1 point
    assert g.cost <= s_rot + g.translation_weight**2 * s_tr + 1e-12
    # a fixed weight is honoured and makes no re-solve
    r1 = handeye.calibrate(sc.T_base_gripper, sc.T_cam_target, translation_weight=1.0)
    assert r1.global_solution.weight_rounds == 0
    np.testing.assert_allclose(r1.X, g1.X, atol=1e-9)


def test_reduced_cost_equals_direct_cost_minimised_over_translations(noisy_scenes):
    sc = noisy_scenes[0]
    A_p, B_p = (np.asarray(a) for a in poses.robot_world_sides(sc.T_base_gripper, sc.T_cam_target))
    A, B = (np.asarray(a) for a in poses.motion_pairs(A_p, B_p, "X"))
    rng = np.random.default_rng(0)
    Q, T = hp.axxb_reduced(A, B, 2.0)
    Q2, T2 = hp.axzb_reduced(A_p, B_p, 2.0)
    for _ in range(3):
        R = Rotation.random(random_state=rng)
        qx = np.roll(R.as_quat(), 1)
        # direct: Σ‖R_A R − R R_B‖² + 4‖(R_A − I) t + t_A − R t_B‖², t by least squares
        Rm = R.as_matrix()
        rot = np.sum((A[:, :3, :3] @ Rm - Rm @ B[:, :3, :3]) ** 2)
        M = (A[:, :3, :3] - np.eye(3)).reshape(-1, 3)
        d = (A[:, :3, 3] - B[:, :3, 3] @ Rm.T).reshape(-1)
        t, *_ = np.linalg.lstsq(M, -d, rcond=None)
        direct = rot + 4.0 * np.sum((M @ t + d) ** 2)
        np.testing.assert_allclose(globalopt.reduced_cost(np.asarray(Q), qx), direct, rtol=1e-10)
        np.testing.assert_allclose(
            np.asarray(T) @ np.asarray(hp.quadratic_monomials(qx)), t, atol=1e-10
        )
        Rz = Rotation.random(random_state=rng)
        qz = np.roll(Rz.as_quat(), 1)
        Rzm = Rz.as_matrix()
        rot = np.sum((A_p[:, :3, :3] @ Rm - Rzm @ B_p[:, :3, :3]) ** 2)
        n = A_p.shape[0]
        C = np.concatenate([A_p[:, :3, :3], -np.broadcast_to(np.eye(3), (n, 3, 3))], 2)
        C = C.reshape(-1, 6)
        d = (A_p[:, :3, 3] - B_p[:, :3, 3] @ Rzm.T).reshape(-1)
        t, *_ = np.linalg.lstsq(C, -d, rcond=None)
        direct = rot + 4.0 * np.sum((C @ t + d) ** 2)
        q8 = np.concatenate([qx, qz])
        np.testing.assert_allclose(globalopt.reduced_cost(np.asarray(Q2), q8), direct, rtol=1e-10)


def test_certified_minimum_below_every_local_minimum(noisy_scenes):
    """The certified AX=XB minimum is no higher than local minima from 20 random starts."""
    sc = noisy_scenes[1]
    A_p, B_p = poses.robot_world_sides(sc.T_base_gripper, sc.T_cam_target)
    A, B = poses.motion_pairs(A_p, B_p, "X")
    Q = np.asarray(hp.axxb_reduced(A, B)[0])
    g = globalopt.solve_axxb(A, B)
    assert g.certified
    rng = np.random.default_rng(1)

    def f(q):
        q = q / np.linalg.norm(q)
        m = np.array([q[a] * q[b] for a, b in hp.MONOMIALS])
        return m @ Q @ m

    local = [minimize(f, rng.normal(size=4), method="BFGS").fun for _ in range(20)]
    assert g.cost <= min(local) + 1e-9 * max(1.0, abs(g.cost))
    assert g.bound <= g.cost + 1e-6 * np.abs(Q).max()


# ------------------------------------------------------------------ refinement, diagnostics


def test_refinement_and_covariance(noisy_scenes):
    sc = noisy_scenes[2]
    r0 = handeye.calibrate(sc.T_base_gripper, sc.T_cam_target, method="park")
    r = handeye.calibrate(
        sc.T_base_gripper,
        sc.T_cam_target,
        method="park",
        refine_result=True,
        rotation_sigma_deg=0.1,
        translation_sigma_mm=1.0,
    )
    assert r.refined and r.status == "ok"
    A_p, B_p = (np.asarray(a) for a in poses.robot_world_sides(sc.T_base_gripper, sc.T_cam_target))
    sigma = (np.radians(0.1), 1e-3)
    c_ref, cost_ref = refine.covariance(r.X, r.Z, A_p, B_p, *sigma)
    c0, cost0 = refine.covariance(r0.X, r0.Z, A_p, B_p, *sigma)
    assert cost_ref <= cost0  # LM lowers its own cost
    # stationarity: the gradient of the cost at the refined point vanishes (central FD)
    args = (r.X, r.Z, A_p, B_p, np.array(sigma))
    h = 1e-6
    cols = []
    for i in range(12):
        e = np.zeros(12)
        e[i] = h
        cols.append(
            (
                np.asarray(refine.geometric_residuals(e, args))
                - np.asarray(refine.geometric_residuals(-e, args))
            )
            / (2 * h)
        )
    J = np.stack(cols, axis=1)
    rvec = np.asarray(refine.geometric_residuals(np.zeros(12), args))
    assert np.abs(J.T @ rvec).max() < 1e-6 * np.abs(J.T @ J).max()
    # covariance = s² (JᵀJ)⁻¹ with the finite-difference Jacobian
    s2 = rvec @ rvec / (rvec.size - 12)
    np.testing.assert_allclose(c_ref, s2 * np.linalg.inv(J.T @ J), rtol=1e-5, atol=1e-16)
    np.testing.assert_allclose(r.covariance, c_ref, rtol=1e-9, atol=1e-18)
    # per-pose residuals: independent recomputation with numpy
    Zi = A_p @ r.X @ np.linalg.inv(B_p)
    E = np.linalg.inv(r.Z) @ Zi
    np.testing.assert_allclose(
        r.residuals.translation_mm, 1e3 * np.linalg.norm(E[:, :3, 3], axis=1), rtol=1e-9
    )
    np.testing.assert_allclose(
        r.residuals.rotation_deg,
        np.degrees(Rotation.from_matrix(E[:, :3, :3]).magnitude()),
        atol=1e-9,
    )


def test_change_of_base_invariance(noisy_scenes, solved):
    """A common change of robot base leaves T_gripper_cam unchanged and moves T_base_target."""
    sc = noisy_scenes[3]
    W = _T(Rotation.from_rotvec([0.3, -1.1, 0.4]).as_matrix(), [0.5, -2.0, 1.0])
    Tb2 = W[None] @ sc.T_base_gripper
    # (Shah's and Li's translation least squares are not invariant: they weigh the rotation
    # residuals by the base-frame lever arms.)
    for m in ("global", "global-axxb", "park", "daniilidis"):
        r1 = solved(3, m)
        r2 = handeye.calibrate(Tb2, sc.T_cam_target, method=m)
        np.testing.assert_allclose(r2.T_gripper_cam, r1.T_gripper_cam, atol=1e-8, err_msg=m)
        np.testing.assert_allclose(r2.T_base_target, W @ r1.T_base_target, atol=1e-8, err_msg=m)


def test_result_json_and_names(solved):
    r = solved(4)
    d = json.loads(json.dumps(r.to_json()))
    assert d["setup"] == "eye-in-hand" and d["method"] == "global" and d["certified"] is True
    np.testing.assert_allclose(np.array(d["T_gripper_cam"]), r.X, atol=0)
    assert len(d["residuals"]) == N_POSES and set(d["consistency"]) >= {
        "rotation_deg",
        "translation_mm",
    }
    with pytest.raises(AttributeError, match="T_base_cam"):
        r.T_base_cam  # noqa: B018


# ------------------------------------------------------------------ bad input


def _one_axis_scene():
    rng = np.random.default_rng(5)
    X = _T(Rotation.random(random_state=rng).as_matrix(), [0.1, 0.0, 0.05])
    Z = _T(np.eye(3), [1.0, 0.0, 0.0])
    Tb = np.stack(
        [
            _T(Rotation.from_rotvec([0, 0, a]).as_matrix(), rng.normal(size=3))
            for a in np.linspace(0, 1.5, 8)
        ]
    )
    Tc = np.linalg.inv(Z)[None] @ Tb @ X[None]  # T_target_cam; invert for T_cam_target
    return Tb, np.linalg.inv(Tc)


def test_bad_input_rejected_by_name(noisy_scenes):
    sc = noisy_scenes[0]
    Tb, Tc = sc.T_base_gripper, sc.T_cam_target
    with pytest.raises(jaxcal.InputError, match="same number of poses"):
        handeye.calibrate(Tb, Tc[:-1])
    with pytest.raises(jaxcal.InputError, match="at least 3 poses"):
        handeye.calibrate(Tb[:2], Tc[:2])
    bad = Tb.copy()
    bad[4, :3, :3] *= 1.01
    with pytest.raises(jaxcal.InputError, match=r"T_base_gripper.*orthonormal.*pose\(s\) \[4\]"):
        handeye.calibrate(bad, Tc)
    bad = Tc.copy()
    bad[2, 0, 3] = np.nan
    with pytest.raises(jaxcal.InputError, match=r"T_cam_target.*finite.*\[2\]"):
        handeye.calibrate(Tb, bad)
    with pytest.raises(jaxcal.InputError, match="method"):
        handeye.calibrate(Tb, Tc, method="magic")
    with pytest.raises(jaxcal.InputError, match="setup"):
        handeye.calibrate(Tb, Tc, setup="eye-on-hand")
    with pytest.raises(jaxcal.InputError, match=r"shape \(n, 4, 4\)"):
        handeye.calibrate(Tb[:, :3], Tc)
    Tb1, Tc1 = _one_axis_scene()
    with pytest.raises(jaxcal.InputError, match="parallel"):
        handeye.calibrate(Tb1, Tc1, method="park")


def test_uninformative_motion_and_outliers_warned(noisy_scenes):
    sc = noisy_scenes[0]
    # small rotations about axes in the xy plane: their relative rotations have axes within a
    # few degrees of that plane (axis singular values about 1, 0.9, 0.02)
    rng = np.random.default_rng(9)
    X = sc.X_true
    Z = sc.Z_true
    rv = np.concatenate([rng.uniform(-0.08, 0.08, size=(N_POSES, 2)), np.zeros((N_POSES, 1))], 1)
    Tb = np.stack([_T(Rotation.from_rotvec(v).as_matrix(), rng.normal(size=3)) for v in rv])
    Tc = np.linalg.inv(np.linalg.inv(Z)[None] @ Tb @ X[None])
    with pytest.warns(jaxcal.JaxcalWarning, match="fewer than three independent"):
        handeye.calibrate(Tb, Tc, method="park")
    # one corrupted camera pose
    Tc_bad = sc.T_cam_target.copy()
    Tc_bad[6] = Tc_bad[6] @ _T(Rotation.from_rotvec([0.0, 0.05, 0.0]).as_matrix(), [0.02, 0, 0])
    with pytest.warns(jaxcal.JaxcalWarning, match=r"outlier pose\(s\) \[6\]"):
        r = handeye.calibrate(sc.T_base_gripper, Tc_bad, method="park")
    assert r.outliers.tolist() == [6]
    # a clean scene raises no warning at all (conftest turns them into errors)
    with warnings.catch_warnings():
        warnings.simplefilter("error", jaxcal.JaxcalWarning)
        handeye.calibrate(sc.T_base_gripper, sc.T_cam_target, method="park")


# ------------------------------------------------------------------ files and the KUKA set


def test_read_pose_csv_and_errors(tmp_path):
    q = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_quat()  # xyzw
    p = tmp_path / "robot.csv"
    p.write_text(
        "# comment\npose_row,x_m,y_m,z_m,qx,qy,qz,qw\n"
        f"1,0.1,0.2,0.3,{q[0]},{q[1]},{q[2]},{q[3]}\n"
        "2,1,2,3,0,0,0,1\n"
    )
    T, extra = handeye.read_pose_csv(p)
    np.testing.assert_allclose(T[0, :3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-15)
    np.testing.assert_allclose(T[0, :3, 3], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(T[1], _T(np.eye(3), [1, 2, 3]))
    assert extra["pose_row"] == ["1", "2"]
    bad = tmp_path / "bad.csv"
    bad.write_text("x_m,y_m,z_m,qx,qy,qz,qw\n0,0,0,0,0,0,2\n")
    with pytest.raises(jaxcal.InputError, match="unit quaternions"):
        handeye.read_pose_csv(bad)
    bad.write_text("x_m,y_m,z_m,qx,qy\n0,0,0,0,0\n")
    with pytest.raises(jaxcal.InputError, match="missing"):
        handeye.read_pose_csv(bad)
    bad.write_text("x_m,y_m,z_m,qx,qy,qz,qw\n0,zero,0,0,0,0,1\n")
    with pytest.raises(jaxcal.InputError, match="row 1"):
        handeye.read_pose_csv(bad)
    with pytest.raises(jaxcal.InputError, match="no such file"):
        handeye.read_pose_csv(tmp_path / "none.csv")


@pytest.fixture(scope="module")
def kuka():
    d = shared_set("handeye_kuka_1")
    Tb, Tc, keys = handeye.read_robot_camera(
        d / "robot_poses_T_base_gripper.csv", d / "camera_poses_T_cam_target_opencv.csv"
    )
    ref = json.loads((d / "opencv_handeye_reference.json").read_text())
    return d, Tb, Tc, keys, ref


@pytest.fixture(scope="module")
def kuka_global_refined(kuka):
    """The default global + refinement on the KUKA poses (two tests check it)."""
    _, Tb, Tc, _, _ = kuka
    return handeye.calibrate(Tb, Tc, method="global", refine_result=True)


def test_kuka_classical_match_opencv_and_reference_spread(kuka):
    _, Tb, Tc, keys, ref = kuka
    assert len(keys) == 30
    A_p, B_p = (np.asarray(a) for a in poses.robot_world_sides(Tb, Tc))
    for m in CV_HE:
        r = handeye.calibrate(Tb, Tc, method=m)
        np.testing.assert_allclose(r.T_gripper_cam, cv_hand_eye(m, Tb, Tc), atol=OPENCV_TOL)
        # our spread of OpenCV's published X reproduces the reference file (CSV: 9 decimals)
        X_ref = np.array(ref["calibrateHandEye"][m.upper()]["T_gripper_cam"])
        s_ref = ref["calibrateHandEye"][m.upper()]["target_in_base_spread"]
        c = diagnostics.consistency(A_p, B_p, X_ref)
        assert abs(c.rotation_deg - s_ref["rot_deg_mean"]) < 1e-6
        assert abs(c.translation_mm - 1e3 * s_ref["trans_m_rms"]) < 1e-5
    for m in CV_RW:
        _, T_cam_gripper = cv_robot_world(m, Tc, [_inv(T) for T in Tb])
        r = handeye.calibrate(Tb, Tc, method=m)
        np.testing.assert_allclose(r.T_gripper_cam, _inv(T_cam_gripper), atol=OPENCV_TOL)


def test_kuka_global_refined_consistency_no_worse_than_opencv(kuka, kuka_global_refined):
    _, Tb, Tc, _, ref = kuka
    A_p, B_p = (np.asarray(a) for a in poses.robot_world_sides(Tb, Tc))
    spreads = [
        diagnostics.consistency(A_p, B_p, np.array(d["T_gripper_cam"]))
        for d in ref["calibrateHandEye"].values()
    ]
    best_rot = min(s.rotation_deg for s in spreads)
    best_rms_rot = min(
        _rms_angle(A_p, B_p, np.array(d["T_gripper_cam"])) for d in ref["calibrateHandEye"].values()
    )
    best_tr = min(s.translation_mm for s in spreads)
    g = handeye.calibrate(Tb, Tc, method="global")
    assert g.certified
    # default refinement: weights estimated from the residuals (maximum likelihood)
    r = kuka_global_refined
    assert r.certified and r.consistency.translation_mm <= best_tr
    # it trades a little rotation spread for translation: within KUKA_ROT_TRADE of the best
    assert r.consistency.rotation_deg <= best_rot * KUKA_ROT_TRADE
    # weighting rotation first: the RMS rotation spread no worse than any OpenCV method's, and
    # the translation spread still better
    r2 = handeye.calibrate(
        Tb,
        Tc,
        method="global",
        refine_result=True,
        rotation_sigma_deg=0.01,
        translation_sigma_mm=10.0,
    )
    # (Horaud's rotation, like Shah's, already minimises it: equal to 1e-9)
    assert _rms_angle(A_p, B_p, r2.X) <= best_rms_rot * (1 + 1e-6)
    assert r2.consistency.translation_mm <= best_tr


KUKA_ROT_TRADE = 1.05  # measured 1.024 (0.0479° against Tsai's 0.0468°)


def _rms_angle(A_p, B_p, X):
    Zi = diagnostics.predicted_constants(A_p, B_p, X)
    Zm = diagnostics.mean_transform(Zi)
    ang = (Rotation.from_matrix(Zm[:3, :3]).inv() * Rotation.from_matrix(Zi[:, :3, :3])).magnitude()
    return float(np.degrees(np.sqrt(np.mean(ang**2))))


CHAIN_RMS_TOL_PX = 1e-4  # our chain reprojection against the reference file's (CSV precision)


def test_kuka_chain_reprojection_refinement(kuka, kuka_global_refined):
    from jaxcal import models

    d, Tb, _, _, ref = kuka
    cal = json.loads((d / "opencv_reference.json").read_text())["calibrations"]["pinhole_default"]
    cam = models.make_camera(models.OpenCV(5), np.array(cal["K"]), np.array(cal["dist"]))
    c = np.load(d / "corners.npz")
    obj, img = c["object_points"], c["image_points"]
    park = ref["calibrateHandEye"]["PARK"]
    rr0 = handeye.refine_reprojection(
        np.array(park["T_gripper_cam"]), np.array(park["T_base_target_mean"]), Tb, cam, obj, img
    )
    # the chain through OpenCV's PARK solution reproduces the reference's 2.443 px
    assert abs(rr0.rms_px_initial - park["chain_reprojection_rms_px"]) < CHAIN_RMS_TOL_PX
    best = min(v["chain_reprojection_rms_px"] for v in ref["calibrateHandEye"].values())
    g = kuka_global_refined
    rr = handeye.refine_reprojection(g.X, g.Z, Tb, cam, obj, img)
    assert rr.converged and rr.rms_px < best
    # the same minimum from both starts
    assert abs(rr.rms_px - rr0.rms_px) < 1e-6


def test_cli_writes_handeye_json(kuka, tmp_path):
    import argparse

    from jaxcal.cli.handeye import add_handeye_arguments, main_handeye

    d = kuka[0]
    parser = add_handeye_arguments(argparse.ArgumentParser())
    args = parser.parse_args(
        [
            "--robot",
            str(d / "robot_poses_T_base_gripper.csv"),
            "--camera",
            str(d / "camera_poses_T_cam_target_opencv.csv"),
            "--method",
            "park",
            "--out",
            str(tmp_path),
        ]
    )
    assert main_handeye(args) == 0
    out = json.loads((tmp_path / "handeye.json").read_text())
    for key in (
        "setup",
        "method",
        "T_gripper_cam",
        "T_base_target",
        "certified",
        "residuals",
        "consistency",
        "status",
    ):
        assert key in out
    X = np.array(out["T_gripper_cam"])
    np.testing.assert_allclose(X, cv_hand_eye("park", kuka[1], kuka[2]), atol=OPENCV_TOL)
    assert len(out["residuals"]) == 30 and out["residuals"][0]["key"] == "1"
