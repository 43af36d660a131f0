"""Hand-eye with noise in the image corners: jaxcal's default weighted estimator against OpenCV.

Each trial draws an eye-in-hand scene (:func:`jaxcal.handeye.make_scene`, exact poses, 10–30
views, seeds 0..trials−1), projects an 8×6 board of 40 mm squares through a calibrated camera
(OpenCV 5-coefficient model, f ≈ 820 px), adds Gaussian noise to the corners (``--pixel-noise``
px per coordinate) and optionally to the robot poses (``--robot-noise-deg``, ``--robot-noise-mm``:
RMS magnitudes of a right perturbation), and estimates every camera pose by PnP
(:func:`jaxcal.handeye.estimate_camera_poses`). Every method gets the same robot and PnP poses:
OpenCV's ``calibrateHandEye`` (TSAI, PARK, HORAUD, ANDREFF, DANIILIDIS) and
``calibrateRobotWorldHandEye`` (SHAH, LI), jaxcal's ``global`` (no refinement) and
``global`` + the isotropic refinement, the covariance-weighted refinement from the poses and
their PnP covariances (``calibrate(..., camera_covariance=)``), and the default from corners,
``calibrate_corners(..., refine_result=True)`` (its PnP gives the same poses; it weights them by
their covariances and ends at the chain reprojection minimum, or, with robot noise given as
``robot_covariance``, at the weighted minimum; ``--with-estimate`` adds it with
``robot_covariance="estimate"``). Reported: median and 90th percentile of the
rotation (deg) and translation (mm) errors of ``T_gripper_cam``, their ratio to the best OpenCV
method's median (per statistic), and the median time.

Covariance check: the mean Mahalanobis distance of the errors of ``X`` (6 degrees of freedom)
and of ``(X, Z)`` (12) under the default's predicted covariance, over the trials (χ² means 6 and
12), and a Monte Carlo on one scene (``--mc-draws`` noise draws of seed 0 with 15 views): the
empirical covariance of ``ξ_X`` (``X_true = X exp(ξ_X)``) against the mean predicted one
(ratio of traces of the translation and rotation blocks).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_handeye_noise.py [--trials 100]
        [--pixel-noise 0.5] [--robot-noise-deg 0 --robot-noise-mm 0] [--mc-draws 100]
        [--json out.json]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import cv2  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_handeye import CV_HE, CV_RW, errors, opencv_solve  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal import handeye, models  # noqa: E402
from jaxcal.calib.observations import make_observations  # noqa: E402
from jaxcal.geometry import se3  # noqa: E402
from jaxcal.handeye import weights  # noqa: E402
from jaxcal.handeye.synthetic import _perturb  # noqa: E402

SIZES = (10, 15, 20, 30)
K = np.array([[820.0, 0.0, 330.0], [0.0, 815.0, 245.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.12, 0.05, 1e-3, -5e-4, 0.0])
CAMERA = models.make_camera(models.OpenCV(5), K, DIST)
DEFAULT = "default (corners)"
ESTIMATE = "corners, robot est."


def board(cols=8, rows=6, square=0.04):
    i = np.arange(cols * rows)
    pts = np.stack([(i % cols) * square, (i // cols) * square, np.zeros(i.size)], 1)
    return pts - np.array([(cols - 1) * square / 2, (rows - 1) * square / 2, 0.0])


OBJ = board()


def draw(sc, rng, pixel_noise, robot_deg, robot_mm):
    """Noisy robot poses and corners of scene ``sc``, and the PnP poses."""
    n = sc.T_cam_target.shape[0]
    T = sc.T_cam_target
    p = np.einsum("vij,nj->vni", T[:, :3, :3], OBJ) + T[:, None, :3, 3]
    img = np.asarray(models.project(CAMERA, p)) + pixel_noise * rng.normal(size=(n, len(OBJ), 2))
    Tb = sc.T_base_gripper
    if robot_deg > 0 or robot_mm > 0:
        Tb = _perturb(rng, Tb, robot_deg, 1e-3 * robot_mm)
    obs = make_observations([OBJ] * n, list(img))
    return Tb, obs, handeye.estimate_camera_poses(CAMERA, obs).T_cam_target


def xi_error(T, T_true):
    """``ξ`` with ``T_true = T exp(ξ)`` (the covariance's convention)."""
    return np.asarray(se3.log(np.linalg.inv(T) @ T_true))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--pixel-noise", type=float, default=0.5, help="px per coordinate")
    ap.add_argument("--robot-noise-deg", type=float, default=0.0, help="RMS rotation")
    ap.add_argument("--robot-noise-mm", type=float, default=0.0, help="RMS translation")
    ap.add_argument("--mc-draws", type=int, default=100)
    ap.add_argument("--with-estimate", action="store_true",
                    help="also the default with robot_covariance='estimate'")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    robot = args.robot_noise_deg > 0 or args.robot_noise_mm > 0
    # the default is told the robot noise (per-axis σ = RMS / √3) when there is some
    per_axis = np.array([args.robot_noise_deg, args.robot_noise_mm]) / np.sqrt(3)
    robot_cov = weights.robot_covariance(*per_axis) if robot else None
    extra = {} if robot_cov is None else {"robot_covariance": robot_cov}

    def ours(Tb, obs, Tc):
        pc = weights.camera_pose_covariance(CAMERA, obs, Tc)
        return {
            "global": lambda: handeye.calibrate(Tb, Tc),
            "global+refine": lambda: handeye.calibrate(Tb, Tc, refine_result=True),
            "weighted (poses)": lambda: handeye.calibrate(
                Tb, Tc, refine_result=True, camera_covariance=pc.covariance, **extra
            ),
            **({ESTIMATE: lambda: handeye.calibrate_corners(
                Tb, CAMERA, obs, refine_result=True, robot_covariance="estimate")}
               if args.with_estimate else {}),
            DEFAULT: lambda: handeye.calibrate_corners(Tb, CAMERA, obs, refine_result=True,
                                                       **extra),
        }

    names = ["global", "global+refine", "weighted (poses)"]
    names += [ESTIMATE, DEFAULT] if args.with_estimate else [DEFAULT]
    rec = {m: {"rx": [], "tx": [], "time": []} for m in names + list(CV_HE) + list(CV_RW)}
    d2x, d2, chi2, sigma_px = [], [], [], []
    seen = set()
    for trial in range(args.trials):
        n = SIZES[trial % len(SIZES)]
        sc = handeye.make_scene(trial, n, 0.0, 0.0)
        rng = np.random.default_rng(10_000 + trial)
        Tb, obs, Tc = draw(sc, rng, args.pixel_noise, args.robot_noise_deg, args.robot_noise_mm)
        for m in list(CV_HE) + list(CV_RW):
            t0 = time.perf_counter()
            X, _ = opencv_solve(m, Tb, Tc)
            rec[m]["time"].append(time.perf_counter() - t0)
            rx, tx = errors(X, sc.X_true)
            rec[m]["rx"].append(rx)
            rec[m]["tx"].append(tx)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", jaxcal.JaxcalWarning)
            for m, fn in ours(Tb, obs, Tc).items():
                if n not in seen:
                    fn()  # compile for this size
                t0 = time.perf_counter()
                r = fn()
                rec[m]["time"].append(time.perf_counter() - t0)
                rx, tx = errors(r.X, sc.X_true)
                rec[m]["rx"].append(rx)
                rec[m]["tx"].append(tx)
        seen.add(n)
        if (trial + 1) % 10 == 0:
            print(f"{trial + 1} trials", file=sys.stderr, flush=True)
        if r.corners is not None:  # the default: its PnP poses are the ones everyone got
            assert np.abs(r.corners.camera_poses.T_cam_target - Tc).max() < 1e-12
        e = np.concatenate([xi_error(r.X, sc.X_true), xi_error(r.Z, sc.Z_true)])
        d2x.append(float(e[:6] @ np.linalg.solve(r.covariance_X, e[:6])))
        d2.append(float(e @ np.linalg.solve(r.covariance, e)))
        chi2.append(r.chi2_per_dof)
        sigma_px.append(r.corners.camera_covariance.sigma_px)

    # Monte Carlo on one scene
    sc = handeye.make_scene(0, 15, 0.0, 0.0)
    rng = np.random.default_rng(123)
    mc_err, mc_cov = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", jaxcal.JaxcalWarning)
        for _ in range(args.mc_draws):
            Tb, obs, _ = draw(sc, rng, args.pixel_noise, args.robot_noise_deg, args.robot_noise_mm)
            r = handeye.calibrate_corners(Tb, CAMERA, obs, refine_result=True, **extra)
            mc_err.append(xi_error(r.X, sc.X_true))
            mc_cov.append(r.covariance_X)
    mc = {}
    if args.mc_draws > 1:
        E = np.cov(np.array(mc_err).T, bias=True)
        C = np.mean(mc_cov, axis=0)
        mc = {
            "draws": args.mc_draws,
            "trace_ratio_translation": float(np.trace(E[:3, :3]) / np.trace(C[:3, :3])),
            "trace_ratio_rotation": float(np.trace(E[3:, 3:]) / np.trace(C[3:, 3:])),
            "empirical_std_mm": (1e3 * np.sqrt(np.diag(E[:3, :3]))).tolist(),
            "predicted_std_mm": (1e3 * np.sqrt(np.diag(C[:3, :3]))).tolist(),
            "empirical_std_deg": np.degrees(np.sqrt(np.diag(E[3:, 3:]))).tolist(),
            "predicted_std_deg": np.degrees(np.sqrt(np.diag(C[3:, 3:]))).tolist(),
            "mean_mahalanobis_X": float(np.mean(
                [e @ np.linalg.solve(c, e) for e, c in zip(mc_err, mc_cov, strict=True)]
            )),
        }

    def q(v, p):
        return float(np.percentile(v, p))

    cv_names = list(CV_HE) + list(CV_RW)
    best_r = min(q(rec[m]["rx"], 50) for m in cv_names)
    best_t = min(q(rec[m]["tx"], 50) for m in cv_names)
    header = (
        f"jaxcal {jaxcal.__version__}, jax {jax.__version__}, OpenCV {cv2.__version__}, float64, "
        f"{platform.machine()} {os.cpu_count()} CPUs; {args.trials} trials, n in {SIZES}, "
        f"corner noise {args.pixel_noise} px, robot noise {args.robot_noise_deg} deg / "
        f"{args.robot_noise_mm} mm RMS"
    )
    print(header)
    print(f"{'method':18s} {'rot med':>8s} {'rot p90':>8s} {'tr med':>8s} {'tr p90':>8s} "
          f"{'rot/cv':>7s} {'tr/cv':>7s} {'ms':>8s}")
    table = {}
    for m in names + cv_names:
        d = rec[m]
        row = {
            "rot_deg_median": q(d["rx"], 50),
            "rot_deg_p90": q(d["rx"], 90),
            "trans_mm_median": q(d["tx"], 50),
            "trans_mm_p90": q(d["tx"], 90),
            "time_ms_median": float(1e3 * np.median(d["time"])),
        }
        row["rot_ratio_to_best_opencv"] = row["rot_deg_median"] / best_r
        row["trans_ratio_to_best_opencv"] = row["trans_mm_median"] / best_t
        table[m] = row
        label = m.upper() if m in cv_names else m
        print(f"{label:18s} {row['rot_deg_median']:8.4f} {row['rot_deg_p90']:8.4f} "
              f"{row['trans_mm_median']:8.3f} {row['trans_mm_p90']:8.3f} "
              f"{row['rot_ratio_to_best_opencv']:7.3f} {row['trans_ratio_to_best_opencv']:7.3f} "
              f"{row['time_ms_median']:8.2f}")
    best_r_name = min(cv_names, key=lambda m: table[m]["rot_deg_median"]).upper()
    best_t_name = min(cv_names, key=lambda m: table[m]["trans_mm_median"]).upper()
    dflt = table[DEFAULT]
    print(f"best OpenCV median: {best_r:.4f} deg ({best_r_name}), {best_t:.3f} mm "
          f"({best_t_name}); default/best: rotation {dflt['rot_ratio_to_best_opencv']:.3f}, "
          f"translation {dflt['trans_ratio_to_best_opencv']:.3f}")
    cov_check = {
        "mean_mahalanobis_X_6dof": float(np.mean(d2x)),
        "mean_mahalanobis_XZ_12dof": float(np.mean(d2)),
        "chi2_per_dof_median": float(np.median(chi2)),
        "sigma_px_median": float(np.median(sigma_px)),
        "monte_carlo": mc,
    }
    print(f"covariance: mean Mahalanobis² of X errors {cov_check['mean_mahalanobis_X_6dof']:.2f} "
          f"(χ²₆ mean 6), of (X, Z) {cov_check['mean_mahalanobis_XZ_12dof']:.2f} (12); "
          f"χ²/dof median {cov_check['chi2_per_dof_median']:.3f}; estimated σ_px median "
          f"{cov_check['sigma_px_median']:.3f}")
    if mc:
        print(f"Monte Carlo ({mc['draws']} draws, seed 0, 15 views): empirical/predicted trace "
              f"translation {mc['trace_ratio_translation']:.3f}, rotation "
              f"{mc['trace_ratio_rotation']:.3f}; mean Mahalanobis² "
              f"{mc['mean_mahalanobis_X']:.2f}; "
              f"std mm empirical {np.round(mc['empirical_std_mm'], 3).tolist()} predicted "
              f"{np.round(mc['predicted_std_mm'], 3).tolist()}; std deg empirical "
              f"{np.round(mc['empirical_std_deg'], 4).tolist()} predicted "
              f"{np.round(mc['predicted_std_deg'], 4).tolist()}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"header": header, "methods": table, "best_opencv": {
                "rot_deg_median": best_r, "rot_method": best_r_name,
                "trans_mm_median": best_t, "trans_method": best_t_name},
                "covariance_check": cov_check, "args": vars(args)}, fh, indent=2)


if __name__ == "__main__":
    main()
