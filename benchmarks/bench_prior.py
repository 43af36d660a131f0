"""Benchmark of the rational valley: the coefficient prior (``jaxcal.calib.prior``) against the
unregularised fit and OpenCV, per fleet, on one core.

Data: the rational fleets of ``bench_batch.py`` (``make_fleet("opencv8", B, views, seed)``:
640×480 cameras, each its own intrinsics and distortion drawn around one rational lens, a 10×7
board in 20 random poses, 0.2 px noise), one per ``--seeds``.

Rows per fleet:

- ``none (ref)``: ``calibrate_batch(prior=None, max_iter=--ref-iter)`` (default 1000 LM steps):
  the unregularised optimum every RMS is compared with (its untimed single call);
- ``none``: the same at the library's default cap of 100 steps (what a user gets today);
- ``prior λ``: ``calibrate_batch(prior=λ)`` for each ``--strengths`` (default
  :data:`jaxcal.calib.prior.DEFAULT_STRENGTH`), default cap;
- ``continuation`` (with ``--continuation``): a prototype run here with the batch engine's own
  programs: the prior fit at ``--strengths[0]`` to convergence, then unregularised LM from its
  end point with fresh damping, capped at ``--cont-steps`` steps (rounds of 10, only
  unfinished items continue);
- ``opencv``: ``cv2.calibrateCamera(flags=CALIB_RATIONAL_MODEL)``, default criteria, one camera
  after the other.

Columns: LM steps median / max; calibrations per second of the steady call (a second call,
compiled programs reused) as items over the process's CPU seconds (``cal/CPU-s``) and over wall
seconds; the RMS of each camera over its reference RMS: max, median and the fraction above
1.001; and, at the reference fit of the cameras above 1.001×, the median of the rational
denominator's minimum ``min 1 + k4 r² + k5 r⁴ + k6 r⁶`` over the normalised radii the camera's
points cover (``den min``: near 0 or below, a pole of the lens map inside the field, cancelled by
a near-root of the numerator; ``docs/batch.md``, "The rational valley").

One core: the script pins itself to one CPU (``os.sched_setaffinity``, unless ``--no-pin``) and
runs XLA:CPU single-threaded (``--xla_cpu_multi_thread_eigen=false
intra_op_parallelism_threads=1``) with ``OPENBLAS_NUM_THREADS=1``; CPU seconds are less
sensitive than wall seconds to other jobs on a shared machine.

Usage: ``python benchmarks/bench_prior.py [--seeds 1 2 3] [--size 64] [--views 20]
[--strengths 1e-6] [--ref-iter 1000] [--continuation] [--cont-steps 100] [--quick]
[--json PATH]``.
"""

import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "")
    + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)
if "--no-pin" not in sys.argv and hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from bench_batch import _cv2, header, make_fleet  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal.batch import calibrate_batch  # noqa: E402
from jaxcal.calib.prior import DEFAULT_STRENGTH  # noqa: E402
from jaxcal.geometry import so3  # noqa: E402

MODEL = "opencv8"
FIX = ("skew",)


def _timed(fn):
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - w0


def den_min(coeffs: np.ndarray, r2_max: float, n: int = 512) -> float:
    """Minimum of the opencv8 denominator ``1 + k4 x + k5 x² + k6 x³`` on ``x = r² ∈ [0,
    r2_max]`` (coefficients in the order k1 k2 p1 p2 k3 k4 k5 k6)."""
    x = np.linspace(0.0, r2_max, n)
    k4, k5, k6 = coeffs[5], coeffs[6], coeffs[7]
    return float(np.min(1 + k4 * x + k5 * x**2 + k6 * x**3))


def r2_max(rvecs, tvecs, problem) -> float:
    """Largest squared normalised radius ``(x² + y²)/z²`` of the board points at a fit's poses
    (rvecs, tvecs (V, 3))."""
    objs = problem[0]
    R = np.asarray(so3.exp_host(np.asarray(rvecs, np.float64).reshape(-1, 3)))
    tvecs = np.asarray(tvecs, np.float64).reshape(-1, 3)
    best = 0.0
    for v, o in enumerate(objs):
        p = np.asarray(o) @ R[v].T + tvecs[v]
        best = max(best, float(np.max((p[:, 0] ** 2 + p[:, 1] ** 2) / p[:, 2] ** 2)))
    return best


def run_ours(problems, repeat, **kw):
    """``calibrate_batch`` on the fleet: the last of ``repeat`` calls is timed."""
    first = None
    for _ in range(repeat):
        res, cpu, wall = _timed(lambda: calibrate_batch(problems, MODEL, fix=FIX, **kw))
        first = wall if first is None else first
    return {
        "res": res,
        "rms": np.asarray(res.rms_px),
        "steps": np.asarray(res.iterations),
        "cpu_s": cpu,
        "wall_s": wall,
        "first_wall_s": first,
        "counts": res.counts(),
        "den_min": np.array([
            den_min(np.asarray(it.calibration.camera.coeffs),
                    r2_max(it.calibration.rvecs, it.calibration.tvecs, p))
            if it.calibration is not None else np.nan
            for it, p in zip(res, problems, strict=True)
        ]),
    }


def run_continuation(problems, lam, cont_steps, repeat):
    """The prototype continuation (module docstring) on the batch engine's programs."""
    import jax.numpy as jnp

    from jaxcal.batch import _engine
    from jaxcal.calib import prior as cp
    from jaxcal.calib.calibrate import tie_matrix
    from jaxcal.calib.problem import bucket, pad_views, screen_many
    from jaxcal.models import model_from_name

    model = model_from_name(MODEL)
    prep = screen_many(problems, [str(i) for i in range(len(problems))])
    V = bucket(max(p.n_views for p in prep))
    N = bucket(max(p.n_points_max for p in prep))
    d = pad_views(prep, V, N)
    tie, _ = tie_matrix(model, FIX)
    fit = _engine.jitted_batch(model, "fit", None, True)
    ref = _engine.jitted_batch(model, "refine", None, True)
    scales = [jnp.asarray(cp.prior_scale(model, lam)), jnp.zeros(tie.shape[0])]
    chunk = _engine.CPU_CHUNK_PER_DEVICE

    def one_chunk(sl):
        o, q, w, s = d.o[sl], d.q[sl], d.w[sl], d.size[sl]
        out = [np.array(x) for x in fit(o, q, w, s, tie, np.asarray(1.0),
                                          _engine._options(100), scales[0])]
        its = out[4].copy()
        # stage 2: unregularised, fresh damping (λ0, no running maxima)
        out[8][:], out[9][:], out[10][:], out[11][:] = 1e-5, 2.0, 0.0, 0.0
        live = np.ones(len(its), bool)
        done2 = np.zeros(len(its), np.int64)
        while live.any():
            o2 = [np.asarray(x) for x in ref(out[0], out[1], out[2], o, q, w, out[8], out[9],
                                             out[10], out[11], tie, _engine._options(10),
                                             scales[1])]
            for k in range(len(out)):
                out[k] = np.where(live.reshape((-1,) + (1,) * (out[k].ndim - 1)), o2[k], out[k])
            its += np.where(live, o2[4], 0)
            done2 += np.where(live, o2[4], 0)
            live &= (o2[5] == 1) & (done2 < cont_steps)
        n_pts = np.sum(w, axis=(1, 2))
        pc = np.einsum("bvij,bvnj->bvni", out[1], o) + out[2][:, :, None, :]
        r2 = np.max(np.where(w > 0, (pc[..., 0] ** 2 + pc[..., 1] ** 2) / pc[..., 2] ** 2, 0),
                    axis=(1, 2))
        dm = [den_min(out[0][b, 5:], r2[b]) for b in range(len(r2))]
        return np.sqrt(np.sum(out[7] ** 2, axis=(1, 2, 3)) / n_pts), its, np.array(dm)

    def all_chunks():
        with _engine.lapack_free_tracing():
            parts = [one_chunk(slice(i, i + chunk)) for i in range(0, len(prep), chunk)]
        return tuple(np.concatenate([p[k] for p in parts]) for k in range(3))

    first = None
    for _ in range(repeat):
        (rms, steps, dm), cpu, wall = _timed(all_chunks)
        first = wall if first is None else first
    return {"res": None, "rms": rms, "steps": steps, "cpu_s": cpu, "wall_s": wall,
            "first_wall_s": first, "counts": {}, "den_min": dm}


def run_cv(problems):
    cv2 = _cv2()
    cv2.setNumThreads(1)

    def all_cams():
        out = []
        for objs, imgs, size in problems:
            o = [np.asarray(x, np.float32) for x in objs]
            q = [np.asarray(x, np.float32) for x in imgs]
            out.append(cv2.calibrateCamera(o, q, tuple(size), None, None,
                                           flags=cv2.CALIB_RATIONAL_MODEL))
        return out

    fits, cpu, wall = _timed(all_cams)
    dm = [den_min(np.ravel(f[2]), r2_max(np.array(f[3]), np.array(f[4]), p))
          for f, p in zip(fits, problems, strict=True)]
    return {"res": None, "rms": np.array([f[0] for f in fits]),
            "steps": np.full(len(problems), np.nan), "cpu_s": cpu, "wall_s": wall,
            "first_wall_s": wall, "counts": {}, "den_min": np.array(dm)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--strengths", type=float, nargs="+", default=[DEFAULT_STRENGTH])
    ap.add_argument("--ref-iter", type=int, default=1000)
    ap.add_argument("--continuation", action="store_true")
    ap.add_argument("--cont-steps", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=2, help="calls per row; the last is timed")
    ap.add_argument("--no-pin", action="store_true", help="do not pin to one CPU")
    ap.add_argument("--no-cache", action="store_true",
                    help="no persistent compilation cache (default: jaxcal's, reused by runs)")
    ap.add_argument("--quick", action="store_true", help="one fleet of 16, reference cap 300")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.size, args.ref_iter = [1], 16, 300
    if not args.no_cache:
        jaxcal.enable_compilation_cache()
    report = {"header": header(), "args": vars(args), "rows": []}
    report["header"]["affinity"] = sorted(os.sched_getaffinity(0))
    print(json.dumps(report["header"]))
    print(f"{'seed':>4} {'row':14} {'steps med/max':>13} {'cal/CPU-s':>9} {'cal/s':>7} "
          f"{'first s':>7} {'rms/ref max':>11} {'median':>9} {'>1.001':>7} {'den min':>9} "
          f"{'own den min med/min':>19}",
          flush=True)
    for seed in args.seeds:
        cams, problems = make_fleet(MODEL, args.size, args.views, seed=seed)
        rows = [("none", run_ours(problems, args.repeat, prior=None))]
        ref = run_ours(problems, 1, prior=None, max_iter=args.ref_iter)
        rows.insert(0, ("none (ref)", ref))
        for lam in args.strengths:
            rows.append((f"prior {lam:g}", run_ours(problems, args.repeat, prior=lam)))
        if args.continuation:
            rows.append(("continuation",
                         run_continuation(problems, args.strengths[0], args.cont_steps,
                                          args.repeat)))
        rows.append(("opencv", run_cv(problems)))
        dmins = ref["den_min"]
        for name, r in rows:
            ratio = r["rms"] / ref["rms"]
            over = ratio > 1.001
            row = {
                "seed": seed, "row": name, "n": len(problems),
                "steps_median": float(np.median(r["steps"])),
                "steps_max": float(np.max(r["steps"])),
                "cal_per_cpu_s": len(problems) / r["cpu_s"],
                "cal_per_s": len(problems) / r["wall_s"],
                "first_wall_s": r["first_wall_s"],
                "ratio_max": float(np.max(ratio)), "ratio_median": float(np.median(ratio)),
                "frac_over_1.001": float(np.mean(over)),
                "den_min_over_median": float(np.median(dmins[over])) if over.any() else None,
                "den_min_median": float(np.nanmedian(r["den_min"])),
                "den_min_min": float(np.nanmin(r["den_min"])),
                "counts": r["counts"], "rms": r["rms"].tolist(), "steps": r["steps"].tolist(),
            }
            report["rows"].append(row)
            dm = "-" if row["den_min_over_median"] is None else f"{row['den_min_over_median']:.2g}"
            steps = ("-" if name == "opencv"
                     else f"{row['steps_median']:.0f}/{row['steps_max']:.0f}")
            print(f"{seed:4d} {name:14} {steps:>13} {row['cal_per_cpu_s']:9.1f} "
                  f"{row['cal_per_s']:7.1f} {row['first_wall_s']:7.1f} {row['ratio_max']:11.5f} "
                  f"{row['ratio_median']:9.6f} {row['frac_over_1.001']:7.3f} {dm:>9} "
                  f"{row['den_min_median']:9.2g}/{row['den_min_min']:<9.2g}",
                  flush=True)
        report["rows"].append({"seed": seed, "row": "den_min_ref", "den_min": dmins.tolist()})
        for row in report["rows"]:
            row.pop("res", None)
        print(f"{'':4} reference den min over the field: median {np.median(dmins):.2g}, "
              f"fraction < 0.05: {np.mean(dmins < 0.05):.2f}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
