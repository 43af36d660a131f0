"""Benchmark of multi-camera rig calibration: ``jaxcal.rig.calibrate_rig`` vs OpenCV.

Rows (issue 18):
- Bumblebee2 (the bundled real stereo set, 11 pairs, ``opencv5``): ``calibrate_rig`` end to end
  (its single-camera starts included) vs OpenCV's pipeline on the same corners: two
  ``cv2.calibrateCamera`` (flags 0) then ``cv2.stereoCalibrate`` with
  ``CALIB_USE_INTRINSIC_GUESS`` (joint) or ``CALIB_FIX_INTRINSIC`` (poses only; jaxcal's
  ``fix=("skew", "intrinsics")``), criteria COUNT+EPS, 100, DBL_EPSILON (those of
  ``data/stereo_bumblebee2_chess/opencv_reference.json``). RMS of both (ours must not exceed
  OpenCV's by more than 0.1 %), |ΔT| (mm) and ΔR (degrees) between the two answers;
- synthetic rigs (:func:`jaxcal.rig.synthetic.synthetic_rig` on
  :func:`~jaxcal.rig.synthetic.line_rig` poses, 0.3 px noise, seeded, ``opencv5``), frames
  seen by a single camera dropped so that both tools get the same frames, each seen by at
  least two cameras: 2 cameras vs
  ``cv2.stereoCalibrate`` (after the two mono fits, as above), 4 cameras vs
  ``cv2.calibrateMultiview`` (OpenCV >= 5; its own intrinsic start, flags 0, default criteria:
  COUNT+EPS 100 1e-10 or 1000 DBL_EPSILON give the same answer here). RMS, and the
  error of every camera pose against the truth (largest rotation error, degrees; largest
  translation error, mm);
- the 3σ coverage: over seeded 3-camera rigs (100 trials; 20 with ``--quick``), the fraction of
  (trial, camera) poses whose six components ``(ω, t)`` all lie within 3 ``extrinsics_std`` of
  the truth (as ``tests/test_rig.py::test_camera_poses_within_three_sigma``).

Timing: ours' first call (compilation included) is reported apart; steady state is the median
of repeated end-to-end calls (``--repeat``, stopped once a time budget is spent). The OpenCV
time is its whole pipeline (mono fits included). The ratio is ours / OpenCV (below 1: we are
faster). RMS is ``sqrt(Σ|e|² / N)`` over all cameras' N points (OpenCV's ``stereoCalibrate``
return value is the same quantity; ``calibrateMultiview``'s is its own return value).

Usage: ``python benchmarks/bench_rig.py [--quick] [--json PATH] [--repeat N]``.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from bench_calibrate import _steady, header  # noqa: E402  (same folder: run as a script)

REPO = Path(__file__).resolve().parents[1]
BUMBLEBEE = REPO / "data" / "stereo_bumblebee2_chess"
MODEL = "opencv5"
NOISE_PX = 0.3
IMAGE_SIZE = (640, 480)
# synthetic rigs: (cameras, spacing m, yaw step deg, frames, seed)
SYNTHETIC = ((2, 0.12, 10.0, 20, 0), (4, 0.15, 15.0, 40, 0))
TRUE_INTRINSICS = np.array([500.0, 505.0, 317.0, 242.0, 0.0])  # fx fy cx cy skew, px
TRUE_COEFFS = np.array([-0.15, 0.03, 5e-4, -5e-4, 0.0])
COVERAGE_TRIALS = 100
MAX_ITER = 100
BUDGET_S = 3.0  # steady-state repeats stop once this much time is spent (at least one run)


def _cv2():
    import cv2

    return cv2


def _stereo_criteria():
    cv2 = _cv2()
    return (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, MAX_ITER,
            float(np.finfo(np.float64).eps))


def _angle_deg(R1, R2) -> float:
    from jaxcal.rig.init import matrix_to_rotvec

    return float(np.degrees(np.linalg.norm(matrix_to_rotvec(np.asarray(R1) @ np.asarray(R2).T))))


def _pose_errors(Rs, ts, T_true) -> dict:
    """Largest rotation (deg) and translation (mm) error of cameras 1… against the truth."""
    rot = [_angle_deg(Rs[c], T_true[c][:3, :3]) for c in range(1, len(T_true))]
    tra = [1e3 * float(np.linalg.norm(np.ravel(ts[c]) - T_true[c][:3, 3]))
           for c in range(1, len(T_true))]
    return {"rot_err_deg": max(rot), "t_err_mm": max(tra), "rot_err_deg_per_camera": rot,
            "t_err_mm_per_camera": tra}


# ----------------------------------------------------------------------------------------- ours
def run_ours(views, repeat, **kw) -> tuple[dict, object]:
    from jaxcal.rig import calibrate_rig

    def call():
        return calibrate_rig(list(views), MODEL, max_iter=MAX_ITER, **kw)

    t0 = time.perf_counter()
    call()
    first = time.perf_counter() - t0
    rig, med, _, n = _steady(call, repeat, BUDGET_S)
    return {"first_call_s": first, "ms": 1e3 * med, "n_timed": n, "rms_px": float(rig.rms_px),
            "status": rig.status, "iterations": int(rig.iterations),
            "T_cam_ref": rig.T_cam_ref.tolist()}, rig


# --------------------------------------------------------------------------------------- OpenCV
def _as32(views):
    o = [np.asarray(x, np.float32) for x in views[0]]
    q = [np.asarray(x, np.float32) for x in views[1]]
    return o, q


def run_cv_stereo(left, right, size, repeat, fix_intrinsic: bool) -> dict:
    """Two ``cv2.calibrateCamera`` then ``cv2.stereoCalibrate`` on the same frames (timed
    together); ``left``/``right`` are (object_points, image_points) of the shared frames."""
    cv2 = _cv2()
    o, ql = _as32(left)
    _, qr = _as32(right)
    flags = cv2.CALIB_FIX_INTRINSIC if fix_intrinsic else cv2.CALIB_USE_INTRINSIC_GUESS

    def call():
        _, K1, D1, _, _ = cv2.calibrateCamera(o, ql, tuple(size), None, None, flags=0)
        _, K2, D2, _, _ = cv2.calibrateCamera(o, qr, tuple(size), None, None, flags=0)
        return cv2.stereoCalibrate(o, ql, qr, K1, D1, K2, D2, tuple(size), flags=flags,
                                   criteria=_stereo_criteria())

    out, med, _, n = _steady(call, repeat, BUDGET_S)
    rms, R, T = out[0], np.asarray(out[5]), np.ravel(out[6])
    return {"ms": 1e3 * med, "n_timed": n, "rms_px": float(rms), "R": R.tolist(),
            "T": T.tolist()}


def run_cv_multiview(syn, frames, repeat) -> dict:
    """``cv2.calibrateMultiview`` (OpenCV 5: ``objPoints, imagePoints, imageSize,
    detectionMask, models, Ks, distortions, Rs, Ts[, flagsForIntrinsics[, flags[, criteria]]]
    -> retval, Ks, distortions, Rs, Ts``; image points (C, F, N, 2), zeros where the mask is 0;
    ``x_c = Rs[c] x_0 + Ts[c]``)."""
    cv2 = _cv2()
    if not hasattr(cv2, "calibrateMultiview"):
        return {"error": f"cv2 {cv2.__version__} has no calibrateMultiview"}
    C = len(syn.views)
    obj = np.asarray(syn.views[0][0][0], np.float32)
    q = np.zeros((C, len(frames), len(obj), 2), np.float32)
    mask = np.zeros((C, len(frames)), np.uint8)
    pos = {f: j for j, f in enumerate(frames)}
    for c, (_, imgs, _, names) in enumerate(syn.views):
        for img, name in zip(imgs, names, strict=True):
            if name in pos:
                q[c, pos[name]] = img
                mask[c, pos[name]] = 1
    models = np.full(C, cv2.CALIB_MODEL_PINHOLE, np.uint8)
    sizes = [tuple(s) for s in syn.image_sizes]

    def call():
        return cv2.calibrateMultiview([obj] * len(frames), q, sizes, mask, models, None, None,
                                      None, None, flagsForIntrinsics=np.zeros(C, np.int32))

    try:
        out, med, _, n = _steady(call, repeat, BUDGET_S)
    except cv2.error as e:
        return {"error": str(e).strip().splitlines()[-1]}
    rms, _, _, Rs, Ts = out
    Rs = [np.asarray(R) if np.asarray(R).shape == (3, 3) else cv2.Rodrigues(np.asarray(R))[0]
          for R in Rs]
    return {"ms": 1e3 * med, "n_timed": n, "rms_px": float(rms),
            "R": [R.tolist() for R in Rs], "T": [np.ravel(t).tolist() for t in Ts]}


# ------------------------------------------------------------------------------------ Bumblebee2
def bumblebee_views():
    """Per camera ``(object_points, image_points, image_size, frame keys)``; a pair is the
    left and right view with the same digits in the file name."""
    from jaxcal.io.corners import read_corners

    cams = []
    for side in ("left", "right"):
        cs = read_corners(BUMBLEBEE / f"corners_{side}.json")
        keys = [re.findall(r"\d+", n)[-1] for n in cs.names]
        cams.append((list(cs.object_points), list(cs.image_points), cs.image_size, keys))
    return cams


def _shared(cams, a, b):
    """(object, image) points of cameras a and b on the frames both saw, in one order."""
    ka, kb = cams[a][3], cams[b][3]
    common = [k for k in ka if k in kb]
    ia = [ka.index(k) for k in common]
    ib = [kb.index(k) for k in common]
    return ([cams[a][0][i] for i in ia], [cams[a][1][i] for i in ia]), \
           ([cams[b][0][i] for i in ib], [cams[b][1][i] for i in ib])


def bumblebee_rows(repeat) -> list[dict]:
    cams = bumblebee_views()
    size = cams[0][2]
    left, right = _shared(cams, 0, 1)
    rows = []
    for label, kw, fixed in (("joint", {}, False),
                             ("fixed intrinsics", {"fix": ("skew", "intrinsics")}, True)):
        ours, rig = run_ours(cams, repeat, **kw)
        cv = run_cv_stereo(left, right, size, repeat, fixed)
        R, T = rig.stereo(0, 1)
        row = {"case": f"Bumblebee2 {label}", "n_cameras": 2, "n_frames": len(left[0]),
               "ours": ours, "opencv": cv,
               "dT_mm": 1e3 * float(np.linalg.norm(T - np.asarray(cv["T"]))),
               "dR_deg": _angle_deg(R, cv["R"]),
               "baseline_mm_ours": 1e3 * float(np.linalg.norm(T)),
               "baseline_mm_opencv": 1e3 * float(np.linalg.norm(cv["T"]))}
        row["rms_ok"] = ours["rms_px"] <= cv["rms_px"] * 1.001
        rows.append(row)
        print(f"  done: {row['case']}", flush=True)
    return rows


# ------------------------------------------------------------------------------------ synthetic
def _camera():
    from jaxcal.models import Camera, model_from_name

    return Camera(TRUE_INTRINSICS.copy(), TRUE_COEFFS.copy(), model_from_name(MODEL))


def _restrict(syn, frames):
    """``syn.views`` restricted to ``frames`` (a set of frame names)."""
    out = []
    for o, q, size, names in syn.views:
        keep = [i for i, n in enumerate(names) if n in frames]
        out.append(([o[i] for i in keep], [q[i] for i in keep], size, [names[i] for i in keep]))
    return out


def synthetic_rows(repeat) -> list[dict]:
    from jaxcal.rig.synthetic import line_rig, synthetic_rig

    rows = []
    for C, spacing, yaw, n_frames, seed in SYNTHETIC:
        T_true = line_rig(C, spacing=spacing, yaw_step_deg=yaw)
        t0 = time.perf_counter()
        syn = synthetic_rig([_camera()] * C, [IMAGE_SIZE] * C, T_true, n_frames,
                            noise_px=NOISE_PX, seed=seed)
        t_gen = time.perf_counter() - t0
        multi = syn.seen.sum(axis=0) >= 2
        frames = [f for f, m in zip(syn.frame_names, multi, strict=True) if m]
        views = _restrict(syn, set(frames))
        ours, rig = run_ours(views, repeat)
        ours.update(_pose_errors(rig.T_cam_ref[:, :3, :3], rig.T_cam_ref[:, :3, 3], T_true))
        if C == 2:
            left, right = _shared(views, 0, 1)
            cv = run_cv_stereo(left, right, IMAGE_SIZE, repeat, False)
            peer = "stereoCalibrate"
            cv.update(_pose_errors([np.eye(3), np.asarray(cv["R"])], [np.zeros(3), cv["T"]],
                                   T_true))
        else:
            cv = run_cv_multiview(syn, frames, repeat)
            peer = "calibrateMultiview"
            if "error" not in cv:
                cv.update(_pose_errors(cv["R"], cv["T"], T_true))
        row = {"case": f"synthetic {C} cams", "peer": peer, "n_cameras": C,
               "n_frames": len(frames), "n_frames_generated": len(syn.frame_names),
               "views_per_camera": [len(v[3]) for v in views], "noise_px": NOISE_PX,
               "seed": seed, "spacing_m": spacing, "yaw_step_deg": yaw,
               "synthetic_generation_s": t_gen, "ours": ours, "opencv": cv}
        rows.append(row)
        print(f"  done: {row['case']} ({len(frames)} frames, views per camera "
              f"{row['views_per_camera']})", flush=True)
    return rows


def coverage(trials: int) -> dict:
    """Fraction of (trial, camera) poses with all six components within 3σ of the truth."""
    from jaxcal.rig import calibrate_rig
    from jaxcal.rig.init import matrix_to_rotvec
    from jaxcal.rig.synthetic import line_rig, synthetic_rig

    cam = _camera()
    T = line_rig(3, spacing=0.15, yaw_step_deg=15.0)
    inside, total, per_component = 0, 0, np.zeros(6)
    t0 = time.perf_counter()
    for seed in range(trials):
        syn = synthetic_rig([cam] * 3, [IMAGE_SIZE] * 3, T, 12, board=(6, 4),
                            noise_px=NOISE_PX, seed=seed)
        rig = calibrate_rig(list(syn.views), MODEL)
        for c in (1, 2):
            w = matrix_to_rotvec(rig.T_cam_ref[c][:3, :3] @ T[c][:3, :3].T)
            e = np.concatenate([w, rig.T_cam_ref[c][:3, 3] - T[c][:3, 3]])
            ok = np.abs(e) <= 3 * rig.extrinsics_std[c]
            per_component += ok
            inside += bool(np.all(ok))
            total += 1
    return {"trials": trials, "poses": total, "inside": inside, "fraction": inside / total,
            "per_component_fraction": (per_component / total).tolist(),
            "time_s": time.perf_counter() - t0}


# ---------------------------------------------------------------------------------------- print
def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def _table(headers, rows) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    line = lambda cells: "  ".join(c.rjust(w) if i else c.ljust(w)  # noqa: E731
                                   for i, (c, w) in enumerate(zip(cells, widths, strict=True)))
    return "\n".join([line(headers), line(["-" * w for w in widths])] + [line(r) for r in rows])


def timing_table(rows) -> str:
    headers = ["case", "peer", "1st call s", "ours ms", "cv ms", "ours/cv"]
    body = []
    for r in rows:
        o, c = r["ours"], r["opencv"]
        ok = "error" not in c
        body.append([r["case"], r.get("peer", "stereoCalibrate"), _fmt(o["first_call_s"], ".2f"),
                     _fmt(o["ms"], ".1f"), _fmt(c.get("ms"), ".1f") if ok else "not run",
                     _fmt(o["ms"] / c["ms"], ".2f") if ok else "-"])
    return _table(headers, body)


def bumblebee_table(rows) -> str:
    headers = ["case", "RMS ours", "RMS cv", "ours<=cv*1.001", "|dT| mm", "dR deg",
               "baseline ours mm", "baseline cv mm", "iters", "status"]
    body = [[r["case"], _fmt(r["ours"]["rms_px"], ".7f"), _fmt(r["opencv"]["rms_px"], ".7f"),
             "yes" if r["rms_ok"] else "NO", _fmt(r["dT_mm"], ".2e"), _fmt(r["dR_deg"], ".2e"),
             _fmt(r["baseline_mm_ours"], ".3f"), _fmt(r["baseline_mm_opencv"], ".3f"),
             str(r["ours"]["iterations"]), r["ours"]["status"]] for r in rows]
    return _table(headers, body)


def synthetic_table(rows) -> str:
    headers = ["case", "frames", "RMS ours", "RMS cv", "rot err ours deg", "rot err cv deg",
               "t err ours mm", "t err cv mm", "status"]
    body = []
    for r in rows:
        o, c = r["ours"], r["opencv"]
        if "error" in c:
            cv_cells = ["not run"] * 3
        else:
            cv_cells = [_fmt(c["rms_px"], ".4f"), _fmt(c["rot_err_deg"], ".4f"),
                        _fmt(c["t_err_mm"], ".3f")]
        body.append([r["case"], str(r["n_frames"]), _fmt(o["rms_px"], ".4f"), cv_cells[0],
                     _fmt(o["rot_err_deg"], ".4f"), cv_cells[1], _fmt(o["t_err_mm"], ".3f"),
                     cv_cells[2], o["status"]])
    return _table(headers, body)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help=f"20 coverage trials instead of {COVERAGE_TRIALS}")
    ap.add_argument("--json", type=Path, help="write all rows to this JSON file")
    ap.add_argument("--repeat", type=int, default=5, help="steady-state calls per timing (median)")
    args = ap.parse_args()

    t_all = time.perf_counter()
    head = header()
    print("bench_rig: jaxcal.rig.calibrate_rig vs OpenCV")
    for k, v in head.items():
        print(f"  {k}: {v}")
    print("\nBumblebee2 (real, 2 cameras, opencv5):", flush=True)
    bb = bumblebee_rows(args.repeat)
    print(f"\nsynthetic rigs ({MODEL}, {NOISE_PX} px noise, line_rig):", flush=True)
    syn = synthetic_rows(args.repeat)
    trials = 20 if args.quick else COVERAGE_TRIALS
    print(f"\n3-sigma coverage ({trials} seeded 3-camera rigs):", flush=True)
    cov = coverage(trials)

    print("\n== timing (ms = median steady state, end to end with the single-camera fits; 1st "
          "call includes compilation; cv = OpenCV's whole pipeline: calibrateCamera per camera "
          "+ stereoCalibrate, or calibrateMultiview) ==")
    print(timing_table(bb + syn))
    print("\n== Bumblebee2 accuracy (|dT|, dR: ours vs OpenCV; cv criteria COUNT+EPS 100 "
          "DBL_EPSILON) ==")
    print(bumblebee_table(bb))
    print("\n== synthetic accuracy (camera poses vs truth: largest over cameras 1..C-1; RMS at "
          f"the truth would be about {NOISE_PX * np.sqrt(2):.3f} px) ==")
    print(synthetic_table(syn))
    print(f"\n== 3-sigma coverage: {cov['inside']}/{cov['poses']} camera poses "
          f"({100 * cov['fraction']:.1f} %) have all 6 components within 3 sigma of the truth; "
          "per component (wx wy wz tx ty tz): "
          + " ".join(f"{100 * f:.1f}%" for f in cov["per_component_fraction"])
          + f"; {cov['time_s']:.0f} s ==")
    total = time.perf_counter() - t_all
    print(f"\ntotal benchmark time {total:.0f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({"header": head, "settings": {
                "model": MODEL, "noise_px": NOISE_PX, "image_size": IMAGE_SIZE,
                "synthetic": [dict(zip(("cameras", "spacing_m", "yaw_step_deg", "frames",
                                        "seed"), s, strict=True)) for s in SYNTHETIC],
                "true_intrinsics": TRUE_INTRINSICS.tolist(), "true_coeffs": TRUE_COEFFS.tolist(),
                "max_iter": MAX_ITER, "repeat": args.repeat, "budget_s": BUDGET_S},
                "bumblebee": bb, "synthetic": syn, "coverage": cov, "total_s": total}, f,
                indent=1)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
