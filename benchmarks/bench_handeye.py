"""Hand-eye accuracy and time per method, jaxcal against OpenCV, on a seeded synthetic sweep.

Each trial draws an eye-in-hand scene (:func:`jaxcal.handeye.make_scene`: 10–30 poses, noise
0.1° and 1 mm RMS on both pose sets) and solves it with every jaxcal method (the classical
closed forms, the certified global methods with the estimated translation weight (the
default), ``global`` with the fixed weight ``w = 1``, and global + LM refinement, also with the
L1 rotation loss and/or the decoupled rotation-then-translation refinement) and with OpenCV's
``calibrateHandEye`` (TSAI, PARK, HORAUD, ANDREFF, DANIILIDIS) and
``calibrateRobotWorldHandEye`` (SHAH, LI). Reported per method: median and 90th percentile of
the rotation (deg) and translation (mm) errors of ``T_gripper_cam`` against the truth, the same
for ``T_base_target``, the largest difference from OpenCV's answer for the same algorithm, the
certification rate of the global methods, and the median steady-state time per calibration
(first calls, which compile, are timed apart).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_handeye.py [--trials 100] [--json out.json]

``--mode parametric``: modelling once against rebuilding, per problem kind (AX = XB, reduced
AX = ZB, World-Base), on ``--trials`` synthetic data sets (15 poses; World-Base: a 5×4 board,
ray noise 1e-4). *rebuild*: what a solve did before Clarabel when the relaxation was built for
each data set (the polynomial from ``Q``, then :func:`jaxcal.polyopt.solve`'s build:
problem, relaxation pattern, assembly; its ``build_time``); *per-solve*: the same stage of the
cached :func:`jaxcal.handeye.globalopt.parametric_problem` (the coefficient fill into the fixed
pattern; the result's ``build_time``). Neither includes creating the Clarabel solver, done per
data set on both paths (``setup ms``). Each data set is solved ``--repeats`` times both ways,
interleaved, and its fastest time kept (the machine is shared); the table gives medians over the
data sets, their ratio, the Clarabel and certificate times (the same work on both paths), and
whether every conic program and bound was bitwise equal to the fresh build's.

``--mode worldbase``: accuracy of ``Z = T_base_target`` (eye-in-hand) from board corners. Each
trial: a noise-free scene (10–30 poses), robot poses perturbed (0.1°, 1 mm RMS), an 8×6 board
(3 cm squares) projected through a 1000 px pinhole camera with 0.5 px Gaussian pixel noise; the
camera poses by PnP (:func:`jaxcal.handeye.estimate_camera_poses`). Compared: ``global``
(AX = ZB on the PnP poses), ``global-axxb`` (its ``Z`` the chordal mean of the per-pose
predictions), World-Base (:func:`jaxcal.handeye.solve_worldbase` on the corners' rays) with
``X`` from ``global-axxb`` and with the true ``X`` (an oracle bound on what a better ``X``
gives). Medians of the rotation (deg) and translation (mm) errors, certification rates.

``--mode axzb14``: the 14-variable robot-world program with the hemisphere constraints
(:func:`jaxcal.handeye.formulations.solve_axzb_full`, ``hemisphere=True``, correlative
sparsity) on ``--scenes`` seeded scenes (10 poses, 0.1°, 1 mm), solved both ways in the same
run: "direct" (the relaxation with ``q_w ≥ 0``: before) and "symmetric" (the sign-symmetric
relaxation, point moved to the hemisphere: after). Per scene: wall and process CPU time,
verified and Clarabel bounds, their differences (relative to the cost's scale and to the
bound), costs and certificates; the median time ratio.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import cv2  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal import handeye  # noqa: E402

CV_HE = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
CV_RW = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}
SIZES = (10, 15, 20, 30)


def _inv(T):
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def opencv_solve(name, Tb, Tc):
    """OpenCV's (T_gripper_cam, T_base_target or None) for one method."""
    Rc = [T[:3, :3] for T in Tc]
    tc = [T[:3, 3:4] for T in Tc]
    if name in CV_HE:
        R, t = cv2.calibrateHandEye(
            [T[:3, :3] for T in Tb], [T[:3, 3:4] for T in Tb], Rc, tc, method=CV_HE[name]
        )
        X = np.eye(4)
        X[:3, :3], X[:3, 3] = R, t[:, 0]
        return X, None
    Tgb = [_inv(T) for T in Tb]
    Rbw, tbw, Rgc, tgc = cv2.calibrateRobotWorldHandEye(
        Rc, tc, [T[:3, :3] for T in Tgb], [T[:3, 3:4] for T in Tgb], method=CV_RW[name]
    )
    T_target_base, T_cam_gripper = np.eye(4), np.eye(4)
    T_target_base[:3, :3], T_target_base[:3, 3] = Rbw, tbw[:, 0]
    T_cam_gripper[:3, :3], T_cam_gripper[:3, 3] = Rgc, tgc[:, 0]
    return _inv(T_cam_gripper), _inv(T_target_base)


def errors(T, T_true):
    rot = np.degrees(
        (Rotation.from_matrix(T[:3, :3]).inv() * Rotation.from_matrix(T_true[:3, :3])).magnitude()
    )
    return float(rot), float(1e3 * np.linalg.norm(T[:3, 3] - T_true[:3, 3]))


def _kind_data(kind, seed):
    """The scaled quartic form ``Q`` of one synthetic data set for a problem kind."""
    from jaxcal.handeye import polynomial as hp
    from jaxcal.handeye import poses, worldbase

    if kind == "worldbase":
        sc = handeye.make_scene(seed, 15, rot_noise_deg=0.0, trans_noise_mm=0.0)
        g = np.stack(np.meshgrid(np.arange(5), np.arange(4), indexing="ij"), -1).reshape(-1, 2)
        P = np.concatenate([(g - g.mean(0)) * 0.04, np.zeros((20, 1))], axis=1)
        pc = np.einsum("vij,nj->vni", sc.T_cam_target[:, :3, :3], P)
        pc = pc + sc.T_cam_target[:, None, :3, 3]
        rays = pc + 1e-4 * np.linalg.norm(pc, axis=-1, keepdims=True) * np.random.default_rng(
            seed).normal(size=pc.shape)
        Q, _ = worldbase.reduced(sc.T_base_gripper, sc.X_true, np.broadcast_to(P, pc.shape),
                                 rays, np.ones(pc.shape[:2]))
    else:
        sc = handeye.make_scene(seed, 15)
        A_p, B_p = poses.robot_world_sides(sc.T_base_gripper, sc.T_cam_target, "eye-in-hand")
        if kind == "axzb":
            Q, _ = hp.axzb_reduced(A_p, B_p, 1.0)
        else:
            Q, _ = hp.axxb_reduced(*poses.motion_pairs(A_p, B_p, "X"), 1.0)
    Q = np.asarray(Q)
    return Q / np.abs(Q).max()


def parametric_mode(args):
    """Rebuild vs parametric per-solve time per kind (module docstring, ``--mode parametric``)."""
    from jaxcal import _conic, polyopt
    from jaxcal.handeye import globalopt
    from jaxcal.handeye import polynomial as hp

    header = (f"jaxcal {jaxcal.__version__}, jax {jax.__version__}, float64, "
              f"{platform.machine()} {os.cpu_count()} CPUs; {args.trials} data sets per kind")
    header += f", fastest of {args.repeats} runs each"
    print(header)
    print(f"{'kind':10s} {'vars':>4s} {'analyse s':>9s} {'rebuild ms':>10s} {'per-solve ms':>12s} "
          f"{'ratio':>7s} {'setup ms':>8s} {'clarabel ms':>11s} {'certify ms':>10s} "
          f"{'bitwise':>7s}")
    rows = {}
    for kind in ("axxb", "axzb", "worldbase"):
        nq = globalopt.KINDS[kind]
        globalopt._cached_parametric.cache_clear()
        data = [_kind_data(kind, seed) for seed in range(args.trials)]
        t0 = time.perf_counter()
        pp = globalopt.parametric_problem(kind)
        pp.solve(data[0])  # compiles the fill
        analyse = time.perf_counter() - t0
        eqs = hp.unit_norm_equalities(nq)
        polyopt.solve(hp.quadratic_form_to_polynomial(data[0], nq), equalities=eqs, order=2)
        rebuild, per_solve, setup, clarabel, certify, same = [], [], [], [], [], True
        for Qs in data:
            best = np.full(3, np.inf)
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                obj = hp.quadratic_form_to_polynomial(Qs, nq)
                t_poly = time.perf_counter() - t0
                ref = polyopt.solve(obj, equalities=eqs, order=2)
                res = pp.solve(Qs)
                c = pp.conic(Qs)
                t0 = time.perf_counter()
                _conic.make_solver(c.q, c.A, c.b, c.cones, pp._settings)
                t_setup = time.perf_counter() - t0
                best = np.minimum(best, [t_poly + ref.build_time, res.build_time, t_setup])
            rebuild.append(best[0])
            per_solve.append(best[1])
            setup.append(best[2])
            clarabel.append(res.solve_time)
            certify.append(res.certify_time)
            prob = polyopt.make_problem(obj, equalities=eqs).normalised()
            fresh = polyopt.MomentRelaxation(prob, 2, sign_symmetry="auto").assemble(
                np.asarray(prob.coefficient_vector()))
            got = pp.conic(Qs)
            same &= bool(np.array_equal(got.A.data, fresh.A.data)
                         and np.array_equal(got.A.indices, fresh.A.indices)
                         and np.array_equal(got.A.indptr, fresh.A.indptr)
                         and np.array_equal(got.b, fresh.b) and np.array_equal(got.q, fresh.q)
                         and got.offset == fresh.offset and res.bound == ref.bound)
        row = dict(nvars=4 * nq, analyse_s=analyse, rebuild_ms=1e3 * float(np.median(rebuild)),
                   per_solve_ms=1e3 * float(np.median(per_solve)),
                   setup_ms=1e3 * float(np.median(setup)),
                   clarabel_ms=1e3 * float(np.median(clarabel)),
                   certify_ms=1e3 * float(np.median(certify)), bitwise_equal=same)
        row["ratio"] = row["rebuild_ms"] / row["per_solve_ms"]
        rows[kind] = row
        print(f"{kind:10s} {4 * nq:4d} {analyse:9.3f} {row['rebuild_ms']:10.3f} "
              f"{row['per_solve_ms']:12.3f} {row['ratio']:6.1f}x {row['setup_ms']:8.3f} "
              f"{row['clarabel_ms']:11.2f} "
              f"{row['certify_ms']:10.2f} {str(same):>7s}", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"header": header, "mode": "parametric", "trials": args.trials,
                       "kinds": rows}, fh, indent=2)


def worldbase_mode(args):
    """World-Base against the pose-based global methods for ``Z`` (``--mode worldbase``)."""
    from jaxcal.calib.observations import make_observations
    from jaxcal.handeye import synthetic, worldbase
    from jaxcal.models import Pinhole, make_camera, project

    cam = make_camera(Pinhole(), K=[[1000.0, 0, 640], [0, 1000.0, 480], [0, 0, 1]])
    g = np.stack(np.meshgrid(np.arange(8), np.arange(6), indexing="ij"), -1).reshape(-1, 2)
    P = np.concatenate([(g - g.mean(0)) * 0.03, np.zeros((48, 1))], axis=1)
    names = ("global", "global-axxb", "worldbase (X: global-axxb)", "worldbase (X true)")
    rec = {m: {"r": [], "t": [], "cert": []} for m in names}
    for trial in range(args.trials):
        n = SIZES[trial % len(SIZES)]
        sc = handeye.make_scene(trial, n, rot_noise_deg=0.0, trans_noise_mm=0.0)
        rng = np.random.default_rng(10_000 + trial)
        Tb = synthetic._perturb(rng, sc.T_base_gripper, 0.1, 1e-3)
        pc = np.einsum("vij,nj->vni", sc.T_cam_target[:, :3, :3], P)
        pc = pc + sc.T_cam_target[:, None, :3, 3]
        px = np.asarray(project(cam, pc)) + 0.5 * rng.normal(size=pc.shape[:2] + (2,))
        T_pnp = handeye.estimate_camera_poses(cam, make_observations([P] * n, list(px)))
        rays = worldbase.rays_from_pixels(cam, px)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", jaxcal.JaxcalWarning)
            r_zb = handeye.calibrate(Tb, T_pnp.T_cam_target, method="global")
            r_xb = handeye.calibrate(Tb, T_pnp.T_cam_target, method="global-axxb")
        w_x = worldbase.solve_worldbase(Tb, r_xb.X, P, rays)
        w_t = worldbase.solve_worldbase(Tb, sc.X_true, P, rays)
        for m, Z, cert in ((names[0], r_zb.Z, r_zb.certified), (names[1], r_xb.Z, r_xb.certified),
                           (names[2], w_x.Z, w_x.certified), (names[3], w_t.Z, w_t.certified)):
            e_r, e_t = errors(Z, sc.Z_true)
            rec[m]["r"].append(e_r)
            rec[m]["t"].append(e_t)
            rec[m]["cert"].append(bool(cert))
    header = (f"jaxcal {jaxcal.__version__}, float64; {args.trials} trials, n in {SIZES}, "
              "robot noise 0.1 deg / 1 mm RMS, 0.5 px pixel noise, 8x6 board, PnP poses")
    print(header)
    print(f"{'Z = T_base_target from':28s} {'rot med':>8s} {'rot p90':>8s} {'tr med':>8s} "
          f"{'tr p90':>8s} {'cert':>5s}")
    table = {}
    for m, d in rec.items():
        row = dict(rot_deg_median=float(np.median(d["r"])),
                   rot_deg_p90=float(np.percentile(d["r"], 90)),
                   trans_mm_median=float(np.median(d["t"])),
                   trans_mm_p90=float(np.percentile(d["t"], 90)),
                   certified_rate=float(np.mean(d["cert"])))
        table[m] = row
        print(f"{m:28s} {row['rot_deg_median']:8.4f} {row['rot_deg_p90']:8.4f} "
              f"{row['trans_mm_median']:8.3f} {row['trans_mm_p90']:8.3f} "
              f"{row['certified_rate']:5.2f}", flush=True)
    base = table["global"]
    for m in names[1:]:
        print(f"{m}: rotation median x{table[m]['rot_deg_median'] / base['rot_deg_median']:.2f}, "
              f"translation median x{table[m]['trans_mm_median'] / base['trans_mm_median']:.2f}"
              " of global's")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"header": header, "mode": "worldbase", "trials": args.trials,
                       "Z": table}, fh, indent=2)


def axzb14_mode(args):
    """Hemisphere AX = ZB program: direct relaxation against the sign-symmetric one."""
    from jaxcal.handeye import formulations as fm
    from jaxcal.handeye import poses, synthetic

    rows = []
    print(f"load average {os.getloadavg()[0]:.1f}; 14-variable A'X = ZB' with q_w ≥ 0, order 2, "
          "correlative sparsity")
    print(f"{'scene':>5} {'relaxation':<10} {'wall s':>7} {'CPU s':>6} {'status':<19} "
          f"{'verified bound':>15} {'Clarabel bound':>15} {'cost':>15} cert")
    for seed in range(args.scenes):
        sc = synthetic.make_scene(seed, n_poses=10)
        A, B = (np.asarray(a) for a in poses.robot_world_sides(sc.T_base_gripper,
                                                                 sc.T_cam_target))
        got = {}
        for route in ("direct", "symmetric"):
            c0, t0 = time.process_time(), time.perf_counter()
            s = fm.solve_axzb_full(A, B, hemisphere=True, hemisphere_relaxation=route)
            got[route] = dict(wall=time.perf_counter() - t0, cpu=time.process_time() - c0,
                              status=s.result.status, bound=s.bound, bound_solver=s.bound_solver,
                              cost=s.cost, certified=s.certified, scale=s.problem.scale)
            g = got[route]
            print(f"{seed:5d} {route:<10} {g['wall']:7.2f} {g['cpu']:6.2f} {g['status']:<19} "
                  f"{g['bound']:15.9e} {g['bound_solver']:15.9e} {g['cost']:15.9e} "
                  f"{g['certified']}", flush=True)
        d, y = got["direct"], got["symmetric"]
        rows.append(dict(scene=seed, direct=d, symmetric=y,
                         bound_diff_rel_scale=abs(d["bound"] - y["bound"]) / d["scale"],
                         bound_diff_rel_bound=abs(d["bound"] - y["bound"]) / abs(d["bound"]),
                         solver_diff_rel_scale=abs(d["bound_solver"] - y["bound_solver"])
                         / d["scale"]))
    med = float(np.median([r["direct"]["wall"] / r["symmetric"]["wall"] for r in rows]))
    medc = float(np.median([r["direct"]["cpu"] / r["symmetric"]["cpu"] for r in rows]))
    print(f"median time ratio direct / symmetric: wall {med:.1f}×, CPU {medc:.1f}×; largest "
          f"symmetric wall {max(r['symmetric']['wall'] for r in rows):.2f} s; verified bounds "
          f"differ by at most {max(r['bound_diff_rel_scale'] for r in rows):.1e} of the scale "
          f"({max(r['bound_diff_rel_bound'] for r in rows):.1e} of the bound), Clarabel's by "
          f"{max(r['solver_diff_rel_scale'] for r in rows):.1e} of the scale; certified: "
          f"direct {sum(r['direct']['certified'] for r in rows)}/{len(rows)}, symmetric "
          f"{sum(r['symmetric']['certified'] for r in rows)}/{len(rows)}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"mode": "axzb14", "rows": rows, "median_wall_ratio": med,
                       "median_cpu_ratio": medc}, fh, indent=2, default=str)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--json", default=None)
    ap.add_argument("--repeats", type=int, default=3, help="parametric mode: runs per data set")
    ap.add_argument("--mode", choices=("sweep", "parametric", "worldbase", "axzb14"),
                    default="sweep",
                    help="sweep: accuracy and time per method (default); parametric: rebuild "
                         "vs parametric per-solve time per problem kind; worldbase: Z from "
                         "board corners (World-Base) against the pose-based global methods; "
                         "axzb14: the 14-variable hemisphere program, direct vs symmetric")
    ap.add_argument("--scenes", type=int, default=5, help="axzb14 mode: seeded scenes")
    args = ap.parse_args()
    if args.mode == "axzb14":
        return axzb14_mode(args)
    if args.mode == "parametric":
        return parametric_mode(args)
    if args.mode == "worldbase":
        return worldbase_mode(args)

    ours = list(handeye.METHODS) + [
        "global w=1",
        "global+refine",
        "g+refine l1",
        "g+refine dec",
        "g+refine l1 dec",
    ]
    variants = {  # name: (method, refine, extra keyword arguments)
        "global w=1": ("global", False, {"translation_weight": 1.0}),
        "global+refine": ("global", True, {}),
        "g+refine l1": ("global", True, {"rotation_loss": "l1"}),
        "g+refine dec": ("global", True, {"decoupled": True}),
        "g+refine l1 dec": ("global", True, {"rotation_loss": "l1", "decoupled": True}),
    }
    rec = {
        m: {
            "rx": [],
            "tx": [],
            "rz": [],
            "tz": [],
            "time": [],
            "cert": [],
            "vs_cv": [],
            "weight": [],
        }
        for m in ours
    }
    cvrec = {m: {"rx": [], "tx": [], "time": []} for m in list(CV_HE) + list(CV_RW)}
    compile_time = {}
    seen_sizes = set()
    for trial in range(args.trials):
        n = SIZES[trial % len(SIZES)]
        sc = handeye.make_scene(trial, n, 0.1, 1.0)
        first = n not in seen_sizes
        seen_sizes.add(n)
        cv_X = {}
        for m in cvrec:
            t0 = time.perf_counter()
            X, _ = opencv_solve(m, sc.T_base_gripper, sc.T_cam_target)
            cvrec[m]["time"].append(time.perf_counter() - t0)
            cv_X[m] = X
            rx, tx = errors(X, sc.X_true)
            cvrec[m]["rx"].append(rx)
            cvrec[m]["tx"].append(tx)
        for m in ours:
            method, refine, kw = variants.get(m, (m, False, {}))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", jaxcal.JaxcalWarning)
                if first:  # compile for this size, timed apart
                    t0 = time.perf_counter()
                    handeye.calibrate(
                        sc.T_base_gripper,
                        sc.T_cam_target,
                        method=method,
                        refine_result=refine,
                        **kw,
                    )
                    compile_time.setdefault(m, []).append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                r = handeye.calibrate(
                    sc.T_base_gripper, sc.T_cam_target, method=method, refine_result=refine, **kw
                )
                rec[m]["time"].append(time.perf_counter() - t0)
            for key, T, Tt in (("x", r.X, sc.X_true), ("z", r.Z, sc.Z_true)):
                e_r, e_t = errors(T, Tt)
                rec[m]["r" + key].append(e_r)
                rec[m]["t" + key].append(e_t)
            rec[m]["cert"].append(r.certified)
            if r.global_solution is not None:
                rec[m]["weight"].append(r.global_solution.translation_weight)
            if m in cv_X:
                rec[m]["vs_cv"].append(float(np.abs(r.X - cv_X[m]).max()))

    def q(v, p):
        return float(np.percentile(v, p))

    header = (
        f"jaxcal {jaxcal.__version__}, jax {jax.__version__}, OpenCV {cv2.__version__}, "
        f"float64, {platform.machine()} {os.cpu_count()} CPUs; {args.trials} trials, "
        f"n in {SIZES}, noise 0.1 deg / 1 mm RMS on both pose sets"
    )
    print(header)
    print(
        f"{'method':15s} {'rot med':>8s} {'rot p90':>8s} {'tr med':>8s} {'tr p90':>8s} "
        f"{'Z rot':>7s} {'Z tr':>7s} {'vs cv':>9s} {'cert':>5s} {'ms':>8s} {'cv ms':>7s} "
        f"{'ratio':>6s}"
    )
    table = {}
    for m in ours:
        d = rec[m]
        cert = [c for c in d["cert"] if c is not None]
        t_ms = 1e3 * np.median(d["time"])
        row = {
            "rot_deg_median": q(d["rx"], 50),
            "rot_deg_p90": q(d["rx"], 90),
            "trans_mm_median": q(d["tx"], 50),
            "trans_mm_p90": q(d["tx"], 90),
            "Z_rot_deg_median": q(d["rz"], 50),
            "Z_trans_mm_median": q(d["tz"], 50),
            "max_abs_diff_vs_opencv": max(d["vs_cv"]) if d["vs_cv"] else None,
            "certified_rate": float(np.mean(cert)) if cert else None,
            "translation_weight_median": float(np.median(d["weight"])) if d["weight"] else None,
            "time_ms_median": float(t_ms),
            "compile_s_mean": float(np.mean(compile_time.get(m, [np.nan]))),
        }
        cv_ms = 1e3 * np.median(cvrec[m]["time"]) if m in cvrec else None
        row["opencv_time_ms_median"] = cv_ms
        table[m] = row
        nan = float("nan")
        vs_cv = row["max_abs_diff_vs_opencv"]
        cert_rate = row["certified_rate"]
        print(
            f"{m:15s} {row['rot_deg_median']:8.4f} {row['rot_deg_p90']:8.4f} "
            f"{row['trans_mm_median']:8.3f} {row['trans_mm_p90']:8.3f} "
            f"{row['Z_rot_deg_median']:7.4f} {row['Z_trans_mm_median']:7.3f} "
            f"{vs_cv if vs_cv is not None else nan:9.1e} "
            f"{cert_rate if cert_rate is not None else nan:5.2f} "
            f"{t_ms:8.2f} {cv_ms if cv_ms is not None else nan:7.3f} "
            f"{t_ms / cv_ms if cv_ms else nan:6.1f}"
        )
    print("OpenCV:")
    cvtable = {}
    for m, d in cvrec.items():
        cvtable[m] = {
            "rot_deg_median": q(d["rx"], 50),
            "rot_deg_p90": q(d["rx"], 90),
            "trans_mm_median": q(d["tx"], 50),
            "trans_mm_p90": q(d["tx"], 90),
            "time_ms_median": float(1e3 * np.median(d["time"])),
        }
        print(
            f"{m.upper():15s} {cvtable[m]['rot_deg_median']:8.4f} {cvtable[m]['rot_deg_p90']:8.4f} "
            f"{cvtable[m]['trans_mm_median']:8.3f} {cvtable[m]['trans_mm_p90']:8.3f} "
            f"{'':7s} {'':7s} {'':9s} {'':5s} {cvtable[m]['time_ms_median']:8.3f}"
        )
    best_r = min(v["rot_deg_median"] for v in cvtable.values())
    best_t = min(v["trans_mm_median"] for v in cvtable.values())
    print(
        f"best OpenCV median: {best_r:.4f} deg, {best_t:.3f} mm; global: "
        f"{table['global']['rot_deg_median']:.4f} deg, "
        f"{table['global']['trans_mm_median']:.3f} mm (weight: median "
        f"{table['global']['translation_weight_median']:.2f}/m); global w=1: "
        f"{table['global w=1']['rot_deg_median']:.4f} deg, "
        f"{table['global w=1']['trans_mm_median']:.3f} mm; "
        f"global+refine: {table['global+refine']['rot_deg_median']:.4f} deg, "
        f"{table['global+refine']['trans_mm_median']:.3f} mm"
    )
    print(
        "compile (first call per size) s:",
        {m: round(v["compile_s_mean"], 2) for m, v in table.items()},
    )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(
                {
                    "header": header,
                    "jaxcal": table,
                    "opencv": cvtable,
                    "trials": args.trials,
                    "sizes": SIZES,
                },
                fh,
                indent=2,
            )


if __name__ == "__main__":
    main()
