"""Generalised robot-world/hand-eye calibration: jaxcal's joint certified solve against
solving each (camera, target) pair on its own, on seeded synthetic scenes.

Each trial draws a scene of :func:`jaxcal.handeye.make_generalised_scene` (cameras on the
gripper, targets in the world, a view pattern saying how many measurements each pair has,
isotropic noise on both pose sets) and solves it with

- ``joint``: :func:`jaxcal.handeye.calibrate_generalised` with its defaults (the certified
  global minimum of Wise et al.'s cost, weights estimated, no refinement), ``joint+refine``
  (``refine_result=True``: isotropic discrepancy residuals with the two variances estimated),
  and ``joint+cov`` (given the generator's noise as pose covariances, its default: the
  per-measurement weights in the global step, then the covariance-weighted
  maximum-likelihood refinement);
- ``pairs-global``: every pair with at least 3 measurements solved alone by the library's
  certified AX = ZB solver (:func:`jaxcal.handeye.globalopt.solve_auto_weight`, the default
  ``method="global"``), each camera's (target's) estimates fused over its pairs (chordal mean
  of the rotations and mean of the translations, weighted by the pairs' measurement counts);
- ``pairs-SHAH``, ``pairs-LI``: the same with OpenCV's ``calibrateRobotWorldHandEye``.

With an unknown scale (``--scale 0.5``: the camera translations are in units of half a metre)
the joint solve estimates it; the pairwise baselines cannot and are given the true scale (an
oracle advantage). ``--relaxation`` picks the joint solve's global step (``auto``: the SDP up
to 5 rotations, the dual certificate beyond). Reported per method: medians over the trials of
the largest rotation (deg) and translation (mm) error over the cameras and over the targets,
the scale error, the median time per calibration (the first trial, which builds the
relaxation, timed apart; ``joint`` is the global step of the ``joint+refine`` call), and the
ratio of each median to the best pairwise method's (below 1: the joint solve is better).

Set-ups (``--setup``): ``small`` (2 cameras, 3 targets, 6 measurements per pair, 0.1° and
1 mm RMS), ``sparse`` (3 cameras, 4 targets, a sparse view pattern in which some pairs have
only 2 measurements, so pairwise solves leave cameras or targets out), ``replica`` (the view
pattern of the real multi-camera multi-target data set of Wise et al. 2025,
utiasSTARS/certifiable-rwhe-calibration: 8 cameras, 16 AprilTags, the 73 observed pairs with
their measurement counts (3230 measurements), restricted by ``--replica-cameras`` and
``--replica-targets`` to the first cameras and targets; noise from ``--rot-noise-deg`` and
``--trans-noise-mm``). Their data carry no licence, so they are neither copied nor read: only
the pattern (which pair has how many rows) is reproduced.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_handeye_generalised.py [--setup small]
        [--trials 20] [--scale 1.0] [--json out.json]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from jaxcal.handeye import generalised as gen  # noqa: E402
from jaxcal.handeye import globalopt  # noqa: E402
from jaxcal.handeye.diagnostics import _inv  # noqa: E402

try:
    import cv2
except ImportError:  # pragma: no cover
    cv2 = None

# (camera, tag, rows) of the real data set's files tag_<tag>_cam_<camera>_{A,B}.csv
WISE_PATTERN = [
    (0, 0, 208), (1, 0, 186), (2, 0, 11), (3, 0, 3), (5, 0, 32), (7, 0, 7), (0, 11, 45),
    (1, 11, 35), (3, 11, 164), (4, 11, 8), (5, 11, 30), (6, 11, 9), (7, 11, 19), (0, 12, 24),
    (1, 12, 37), (2, 12, 52), (4, 12, 15), (5, 12, 88), (2, 13, 146), (7, 13, 15), (0, 14, 6),
    (1, 14, 6), (2, 14, 30), (4, 14, 18), (5, 14, 46), (7, 14, 156), (0, 15, 129),
    (1, 15, 142), (3, 15, 17), (4, 15, 19), (5, 15, 23), (6, 15, 16), (0, 16, 40),
    (1, 16, 107), (2, 16, 28), (3, 16, 8), (4, 16, 8), (5, 16, 38), (7, 16, 19), (0, 18, 14),
    (1, 18, 19), (6, 18, 7), (7, 18, 78), (0, 19, 15), (1, 19, 16), (2, 19, 28), (5, 19, 60),
    (6, 19, 45), (7, 19, 18), (0, 1, 50), (1, 1, 14), (3, 1, 5), (5, 1, 27), (6, 1, 16),
    (0, 20, 12), (1, 20, 11), (5, 20, 9), (6, 20, 251), (0, 22, 33), (1, 22, 38),
    (2, 22, 228), (5, 22, 30), (6, 22, 10), (7, 22, 10), (0, 23, 40), (1, 23, 50), (6, 23, 4),
    (0, 2, 3), (1, 2, 3), (2, 2, 3), (1, 6, 67), (6, 6, 16), (6, 8, 10),
]


def replica_counts(n_cameras: int, n_targets: int) -> np.ndarray:
    tags = sorted({t for _, t, _ in WISE_PATTERN})
    counts = np.zeros((8, len(tags)), np.int64)
    for c, t, k in WISE_PATTERN:
        counts[c, tags.index(t)] = k
    sub = counts[:n_cameras, :n_targets]
    if np.any(sub.sum(axis=0) == 0) or np.any(sub.sum(axis=1) == 0):
        raise SystemExit("replica: every camera and target of the subset needs measurements")
    return sub


SPARSE = np.array([[6, 6, 0, 2], [0, 5, 6, 0], [2, 0, 6, 6]])


def scene_for(args, seed):
    counts = {"small": 6, "sparse": SPARSE}.get(args.setup)
    if args.setup == "small":
        C, T = 2, 3
    elif args.setup == "sparse":
        C, T = SPARSE.shape
    else:
        counts = replica_counts(args.replica_cameras, args.replica_targets)
        C, T = counts.shape
    return gen.make_generalised_scene(seed, C, T, counts, rot_noise_deg=args.rot_noise_deg,
                                      trans_noise_mm=args.trans_noise_mm, scale=args.scale)


def errors(T, T_true):
    """Largest rotation (deg) and translation (mm) error over the transforms (NaN: missing)."""
    ok = np.all(np.isfinite(T), axis=(1, 2))
    if not ok.all():
        return np.nan, np.nan
    dR = np.einsum("nji,njk->nik", T[:, :3, :3], T_true[:, :3, :3])
    rot = np.degrees(np.linalg.norm(Rotation.from_matrix(dR).as_rotvec(), axis=1))
    return float(rot.max()), float(1e3 * np.linalg.norm(T[:, :3, 3] - T_true[:, :3, 3],
                                                        axis=1).max())


def fuse(estimates, count):
    """Chordal mean of rotations and mean of translations, weighted; NaN when none."""
    if not estimates:
        return np.full((4, 4), np.nan)
    w = np.array([k for _, k in estimates], float)
    M = sum(wi * T[:3, :3] for (T, _), wi in zip(estimates, w, strict=True))
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = sum(wi * T[:3, 3] for (T, _), wi in zip(estimates, w, strict=True)) / w.sum()
    return out


def pairwise(scene, solver, C, T):
    Xs = {c: [] for c in range(C)}
    Zs = {t: [] for t in range(T)}
    Tc = scene.T_cam_target.copy()
    Tc[:, :3, 3] *= scene.scale  # the oracle scale
    for c in range(C):
        for t in range(T):
            m = (scene.camera_index == c) & (scene.target_index == t)
            if m.sum() < 3:
                continue
            X, Z = solver(scene.T_base_gripper[m], Tc[m])
            Xs[c].append((X, int(m.sum())))
            Zs[t].append((Z, int(m.sum())))
    return (np.stack([fuse(Xs[c], None) for c in range(C)]),
            np.stack([fuse(Zs[t], None) for t in range(T)]))


def solve_global(Tb, Tc):
    g = globalopt.solve_auto_weight("axzb", Tb, _inv(Tc))
    return g.X, g.Z


def opencv(method):
    def solve(Tb, Tc):
        Tgb = [_inv(T) for T in Tb]
        Rbw, tbw, Rgc, tgc = cv2.calibrateRobotWorldHandEye(
            [T[:3, :3] for T in Tc], [T[:3, 3:4] for T in Tc],
            [T[:3, :3] for T in Tgb], [T[:3, 3:4] for T in Tgb], method=method)
        T_target_base, T_cam_gripper = np.eye(4), np.eye(4)
        T_target_base[:3, :3], T_target_base[:3, 3] = Rbw, tbw[:, 0]
        T_cam_gripper[:3, :3], T_cam_gripper[:3, 3] = Rgc, tgc[:, 0]
        return _inv(T_cam_gripper), _inv(T_target_base)

    return solve


def noise_covariances(args, scene):
    """The generator's noise as covariances: per-axis σ = RMS/√3 on both poses (the camera's
    translation in target units)."""
    s_r = np.radians(args.rot_noise_deg) / np.sqrt(3)
    s_t = 1e-3 * args.trans_noise_mm / np.sqrt(3)
    Sr = np.diag(np.r_[np.full(3, s_t**2), np.full(3, s_r**2)])
    Sc = np.diag(np.r_[np.full(3, (s_t / scene.scale) ** 2), np.full(3, s_r**2)])
    return Sc, Sr


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--setup", choices=("small", "sparse", "replica"), default="small")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scale", type=float, default=1.0,
                    help="metres per camera unit; other than 1: the joint solve estimates it")
    ap.add_argument("--rot-noise-deg", type=float, default=0.1)
    ap.add_argument("--trans-noise-mm", type=float, default=1.0)
    ap.add_argument("--replica-cameras", type=int, default=8)
    ap.add_argument("--replica-targets", type=int, default=16)
    ap.add_argument("--relaxation", choices=("auto", "sdp", "dual"), default="auto")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    est = args.scale != 1.0
    methods = ["joint", "joint+refine", "joint+cov", "pairs-global"]
    if cv2 is not None:
        methods += ["pairs-SHAH", "pairs-LI"]
    rows = {m: [] for m in methods}
    times = {m: [] for m in methods}
    certified = []
    first = None
    for k in range(args.trials):
        scene = scene_for(args, args.seed + k)
        C, T = scene.X_true.shape[0], scene.Z_true.shape[0]
        for m in methods:
            if m == "joint+refine":
                continue  # from the same call as "joint"
            if m == "joint+cov":
                Sc, Sr = noise_covariances(args, scene)
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if m == "joint":
                    r = gen.calibrate_generalised(
                        scene.T_base_gripper, scene.T_cam_target, scene.camera_index,
                        scene.target_index, n_cameras=C, n_targets=T, estimate_scale=est,
                        relaxation=args.relaxation, refine_result=True)
                    certified.append(bool(r.certified))
                    results = {
                        "joint": (r.global_T_gripper_cam, r.global_T_base_target,
                                  r.global_scale, r.timings["global"]),
                        "joint+refine": (r.T_gripper_cam, r.T_base_target, r.scale,
                                         r.timings["global"] + r.timings["refine"])}
                elif m == "joint+cov":
                    r = gen.calibrate_generalised(
                        scene.T_base_gripper, scene.T_cam_target, scene.camera_index,
                        scene.target_index, n_cameras=C, n_targets=T, estimate_scale=est,
                        relaxation=args.relaxation, camera_covariance=Sc, robot_covariance=Sr,
                        refine_result=True)
                    results = {m: (r.T_gripper_cam, r.T_base_target, r.scale,
                                   r.timings["global"] + r.timings["refine"])}
                else:
                    solver = {"pairs-global": solve_global}.get(m) or opencv(
                        {"pairs-SHAH": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
                         "pairs-LI": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}[m])
                    X, Z = pairwise(scene, solver, C, T)
                    results = {m: (X, Z, scene.scale, time.perf_counter() - t0)}
            for key, (X, Z, a, dt) in results.items():
                if k == 0 and key == "joint":
                    first = dt
                if k > 0 or args.trials == 1:
                    times[key].append(dt)
                rows[key].append((*errors(X, scene.X_true), *errors(Z, scene.Z_true),
                                  abs(a - scene.scale)))
    out = {"setup": args.setup, "trials": args.trials, "scale": args.scale,
           "relaxation": args.relaxation,
           "rot_noise_deg": args.rot_noise_deg, "trans_noise_mm": args.trans_noise_mm,
           "n_measurements": int(scene.camera_index.size), "n_cameras": C, "n_targets": T,
           "certified_rate": float(np.mean(certified)), "first_joint_s": first,
           "machine": platform.platform(), "methods": {}}
    keys = ("X_rot_deg", "X_trans_mm", "Z_rot_deg", "Z_trans_mm", "scale_err")
    for m in methods:
        a = np.array(rows[m], float)
        med = {kk: float(np.median(a[:, j])) if np.all(np.isfinite(a[:, j])) else np.nan
               for j, kk in enumerate(keys)}
        med["missing_rate"] = float(np.mean(~np.isfinite(a[:, 0]) | ~np.isfinite(a[:, 2])))
        med["time_ms"] = 1e3 * float(np.median(times[m])) if times[m] else np.nan
        out["methods"][m] = med
    pair_methods = [m for m in methods if m.startswith("pairs")]
    best = {kk: np.nanmin([out["methods"][m][kk] for m in pair_methods])
            for kk in keys[:4]}
    print(f"setup {args.setup}: {C} cameras, {T} targets, {out['n_measurements']} "
          f"measurements, {args.trials} trials, noise {args.rot_noise_deg}° / "
          f"{args.trans_noise_mm} mm, scale {args.scale}; joint certified "
          f"{100 * out['certified_rate']:.0f} %, first joint solve {first:.2f} s")
    print(f"{'method':14s} {'X rot°':>8s} {'X mm':>8s} {'Z rot°':>8s} {'Z mm':>8s} "
          f"{'scale err':>10s} {'missing':>8s} {'ms':>8s}   ratios to the best pairwise "
          "(X rot, X mm, Z rot, Z mm)")
    for m in methods:
        d = out["methods"][m]
        ratios = [d[kk] / best[kk] if best[kk] > 0 else np.nan for kk in keys[:4]]
        d["ratio_to_best_pairwise"] = dict(zip(keys[:4], ratios, strict=True))
        print(f"{m:14s} {d['X_rot_deg']:8.4f} {d['X_trans_mm']:8.3f} {d['Z_rot_deg']:8.4f} "
              f"{d['Z_trans_mm']:8.3f} {d['scale_err']:10.2e} {d['missing_rate']:8.2f} "
              f"{d['time_ms']:8.1f}   " + " ".join(f"{x:.3f}" for x in ratios))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2, default=float)


if __name__ == "__main__":
    main()
