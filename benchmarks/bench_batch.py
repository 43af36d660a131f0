"""Benchmark of batched calibration: ``jaxcal.batch.calibrate_batch`` vs ``cv2.calibrateCamera``.

Data: a fleet of B synthetic cameras (640×480; every camera its own intrinsics and distortion,
drawn around a realistic lens), each seeing a 10×7 board in 20 random poses with 0.2 px noise;
models ``opencv5`` (OpenCV ``flags=0``) and ``opencv8`` (``CALIB_RATIONAL_MODEL``), each fitted
to data made with the same model. Both libraries get the same points.

Rows per (model, B):
- ``jaxcal compaction`` (unless ``--no-inprocess``): rounds of ``--round-steps`` LM steps,
  only unconverged items continue;
- ``jaxcal plain`` (unless ``--no-plain``): one vmapped round of ``--max-iter`` steps (each
  batch waits for its slowest);
- ``jaxcal workers N`` (with ``--workers N``): compaction in N worker processes, one CPU core and
  one device each (``calibrate_batch(workers=N)``);
- ``opencv seq``: ``cv2.calibrateCamera`` one camera after the other (default criteria), and
  ``opencv pool``: the same in a ``--pool``-process pool. OpenCV runs on the first
  ``--cv-items`` cameras only (its rate per camera does not depend on B).

Timing: ours' first call (compilation included) is reported apart from a second, steady call.
Calibrations/s are items / wall seconds of the call (host preparation and results included).
Steps: LM iterations per item (median, max); ``paid/useful``: the vmapped item-steps run
(batch × its longest item, per round) over the steps the items needed. Accuracy: the median
RMS of ours over OpenCV's on the same cameras, and the median |fx − true fx|. Peak memory: the
process's maximum resident set (cumulative, so read it per row in order) plus, for the worker
rows, the workers' peak resident sets; and the OpenCV pool's.

Mode ``--prior`` (the rational valley, ``docs/batch.md``): on the rational fleet (``opencv8``)
only, compaction without the coefficient prior (``--prior-ref-iter`` steps allowed: the
unregularised optimum) and with it at each strength of ``--prior-strengths`` (default
:data:`jaxcal.calib.prior.DEFAULT_STRENGTH`): calibrations/s (one process, one device),
LM steps median/max, and the RMS of each item over its unregularised RMS (median, max, count
above 1.001); no OpenCV rows.

Usage: ``python benchmarks/bench_batch.py [--sizes 256 1024] [--models opencv5 opencv8]
[--views 20] [--round-steps 20] [--max-iter 100] [--chunk-size N] [--cv-items 64] [--pool 2]
[--devices one|all] [--cpu-devices N] [--workers N ...] [--quick] [--json PATH]``. On a CPU,
``--devices all --cpu-devices 2`` runs the batch on two cores (one fake device each,
concurrently, in one process); ``--workers 2`` adds rows with two worker processes.
"""

import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
if "--cpu-devices" in sys.argv:  # before JAX starts: split the CPU into that many devices
    _n = sys.argv[sys.argv.index("--cpu-devices") + 1]
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={_n}"
    )

import argparse  # noqa: E402
import json  # noqa: E402
import multiprocessing as mp  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal.batch import calibrate_batch, device_mesh  # noqa: E402

IMAGE_SIZE = (640, 480)
BOARD = (10, 7)
SQUARE = 0.03
NOISE_PX = 0.2
BASE_K = (533.64, 533.76, 342.52, 234.44)
BASE_COEFFS = {
    "opencv5": np.array([-0.277, 0.0067, 0.00117, -1.0e-5, 0.188]),
    "opencv8": np.array([-0.05, -0.10, 0.00117, -1.0e-5, 0.01, 0.23, -0.05, 0.02]),
}
FIX = ("skew",)


def _cv2():
    import cv2

    return cv2


def header() -> dict:
    cv2 = _cv2()
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {
        "platform": platform.platform(),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "load_avg": os.getloadavg(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "jaxcal": jaxcal.__version__,
        "opencv": cv2.__version__,
        "dtype": str(jnp.zeros(()).dtype),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
    }


def _board() -> np.ndarray:
    ii, jj = np.meshgrid(np.arange(BOARD[0]), np.arange(BOARD[1]))
    return np.stack([ii.ravel() * SQUARE, jj.ravel() * SQUARE, np.zeros(ii.size)], 1)


def make_fleet(model: str, n: int, views: int, seed: int = 0):
    """``n`` cameras ``(K, coeffs)`` and their views: lists of (N, 3) board and (N, 2) pixels."""
    cv2 = _cv2()
    rng = np.random.default_rng(seed)
    obj = _board()
    w, h = IMAGE_SIZE
    cams, problems = [], []
    for _ in range(n):
        fx = BASE_K[0] * rng.uniform(0.95, 1.05)
        K = np.array(
            [
                [fx, 0, BASE_K[2] + rng.uniform(-10, 10)],
                [0, fx * rng.uniform(0.998, 1.002), BASE_K[3] + rng.uniform(-10, 10)],
                [0, 0, 1.0],
            ]
        )
        dist = BASE_COEFFS[model] * rng.uniform(0.9, 1.1, size=BASE_COEFFS[model].size)
        imgs = []
        while len(imgs) < views:
            rv = rng.normal(size=3)
            rv *= np.radians(rng.uniform(5, 45)) / np.linalg.norm(rv)
            R = cv2.Rodrigues(rv)[0]
            t = np.array(
                [rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 0.9)]
            ) - R @ obj.mean(0)
            if np.any((obj @ R.T + t)[:, 2] < 0.1):
                continue
            q = cv2.projectPoints(obj, rv, t, K, dist)[0].reshape(-1, 2)
            if np.all((q > 2) & (q < np.array([w - 3, h - 3]))):
                imgs.append(q + rng.normal(scale=NOISE_PX, size=q.shape))
        cams.append((K, dist))
        problems.append(([obj.copy() for _ in imgs], imgs, IMAGE_SIZE))
    return cams, problems


def _maxrss_mb(who=resource.RUSAGE_SELF) -> float:
    return resource.getrusage(who).ru_maxrss / 1024.0


# ---------------------------------------------------------------------------------------- ours
def _workers_hwm_mb() -> float:
    """Sum over the live batch workers of their peak resident set (VmHWM)."""
    from jaxcal.batch import workers

    total = 0.0
    for pid in workers.worker_pids():
        try:
            with open(f"/proc/{pid}/status") as f:
                kb = next(int(x.split()[1]) for x in f if x.startswith("VmHWM"))
            total += kb / 1024.0
        except (OSError, StopIteration):
            pass
    return total


def run_ours(model, problems, cams, round_steps, max_iter, chunk_size, mesh, repeat, workers=None,
             prior=None):
    kw = dict(fix=FIX, max_iter=max_iter, round_steps=round_steps, chunk_size=chunk_size, mesh=mesh,
              workers=workers, prior=prior)
    t0 = time.perf_counter()
    res = calibrate_batch(problems, model, **kw)
    first = time.perf_counter() - t0
    steady = None
    if repeat > 1:
        t0 = time.perf_counter()
        res = calibrate_batch(problems, model, **kw)
        steady = time.perf_counter() - t0
    st = res.stats
    fx_err = [
        abs(it.calibration.K[0, 0] - K[0, 0])
        for it, (K, _) in zip(res, cams, strict=True)
        if it.calibration is not None
    ]
    t = steady if steady is not None else first
    return {
        "first_call_s": first,
        "steady_s": steady,
        "compile_s_approx": None if steady is None else max(first - steady, 0.0),
        "cal_per_s": len(problems) / t,
        "counts": res.counts(),
        "steps_median": st["steps_median"],
        "steps_max": st["steps_max"],
        "paid_item_steps": st["paid_item_steps"],
        "useful_item_steps": st["useful_item_steps"],
        "rounds": [
            {k: r[k] for k in ("round", "step_cap", "items", "batch_size", "max_steps", "time_s")}
            for r in st["rounds"]
        ],
        "rms_px": res.rms_px.tolist(),
        "coeff_abs_max": [
            float(np.max(np.abs(it.calibration.camera.coeffs))) if it.calibration else np.nan
            for it in res
        ],
        "fx_err_median": float(np.median(fx_err)),
        "maxrss_mb": _maxrss_mb(),
        "workers_maxrss_mb": _workers_hwm_mb() if workers else 0.0,
    }


# -------------------------------------------------------------------------------------- OpenCV
def _cv_one(args):
    model, (objs, imgs, size) = args
    cv2 = _cv2()
    cv2.setNumThreads(1)
    flags = {"opencv5": 0, "opencv8": cv2.CALIB_RATIONAL_MODEL}[model]
    o = [np.asarray(x, np.float32) for x in objs]
    q = [np.asarray(x, np.float32) for x in imgs]
    rms, K, dist, _, _ = cv2.calibrateCamera(o, q, tuple(size), None, None, flags=flags)
    return float(rms), float(K[0, 0])


def run_cv(model, problems, cams, pool_size):
    items = [(model, p) for p in problems]
    t0 = time.perf_counter()
    seq = [_cv_one(a) for a in items]
    t_seq = time.perf_counter() - t0
    out = {
        "items": len(items),
        "seq_cal_per_s": len(items) / t_seq,
        "rms_px": [r for r, _ in seq],
        "fx_err_median": float(
            np.median([abs(f - K[0, 0]) for (_, f), (K, _) in zip(seq, cams, strict=False)])
        ),
    }
    if pool_size > 1:
        ctx = mp.get_context("spawn")
        with ctx.Pool(pool_size) as pool:
            pool.map(_cv_one, items[:pool_size])  # start-up apart
            t0 = time.perf_counter()
            pool.map(_cv_one, items, chunksize=max(1, len(items) // (4 * pool_size)))
            t_pool = time.perf_counter() - t0
        out["pool_cal_per_s"] = len(items) / t_pool
        out["pool_size"] = pool_size
        out["pool_maxrss_mb"] = _maxrss_mb(resource.RUSAGE_CHILDREN)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--models", nargs="+", default=["opencv5", "opencv8"])
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--round-steps", type=int, default=20)
    ap.add_argument("--max-iter", type=int, default=100)
    ap.add_argument("--chunk-size", type=int, default=None)
    ap.add_argument("--cv-items", type=int, default=64)
    ap.add_argument("--pool", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=2, help="2: a steady call after the first")
    ap.add_argument("--devices", choices=("one", "all"), default="one")
    ap.add_argument(
        "--cpu-devices",
        type=int,
        default=None,
        help="split the CPU into N devices (XLA_FLAGS); with --devices all, one per core",
    )
    ap.add_argument("--no-plain", action="store_true", help="skip the no-compaction rows")
    ap.add_argument("--no-inprocess", action="store_true", help="only the --workers rows")
    ap.add_argument(
        "--workers", type=int, nargs="*", default=[],
        help="also rows with that many worker processes (one CPU core each)",
    )
    ap.add_argument("--prior", action="store_true",
                    help="the rational-valley mode: opencv8 with/without the coefficient prior")
    ap.add_argument("--prior-strengths", type=float, nargs="+", default=None)
    ap.add_argument("--prior-ref-iter", type=int, default=2000,
                    help="LM step cap of the unregularised reference fits")
    ap.add_argument("--seed", type=int, default=1, help="the fleet's seed")
    ap.add_argument("--quick", action="store_true", help="sizes 32, 8 OpenCV items")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.quick:
        args.sizes, args.cv_items = [32], 8
    mesh = device_mesh() if args.devices == "all" else None
    if args.prior:
        return prior_mode(args)
    report = {"header": header(), "args": vars(args), "rows": []}
    print(json.dumps(report["header"]))
    print(
        f"{'model':8} {'B':>5} {'mode':12} {'cal/s':>8} {'first s':>8} {'compile s':>9} "
        f"{'steps med/max':>13} {'paid/useful':>11} {'rounds':>6} {'vs cv seq':>9} "
        f"{'vs cv pool':>10} {'rms/cv':>7} {'RSS MB':>7}"
    )
    for model in args.models:
        n_max = max(args.sizes)
        t0 = time.perf_counter()
        cams, problems = make_fleet(model, n_max, args.views, seed=args.seed)
        gen_s = time.perf_counter() - t0
        n_cv = min(args.cv_items, n_max)
        cv = run_cv(model, problems[:n_cv], cams[:n_cv], args.pool)
        report["rows"].append({"model": model, "mode": "opencv", "data_s": gen_s, **cv})
        print(f"{model:8} {n_cv:5d} {'opencv seq':12} {cv['seq_cal_per_s']:8.1f}")
        if "pool_cal_per_s" in cv:
            print(f"{model:8} {n_cv:5d} {'opencv pool':12} {cv['pool_cal_per_s']:8.1f}")
        modes = [] if args.no_inprocess else [("compaction", args.round_steps, None)]
        modes += [] if args.no_plain else [("plain", None, None)]
        modes += [(f"workers {w}", args.round_steps, w) for w in args.workers]
        for n in args.sizes:
            for mode, rs, nw in modes:
                r = run_ours(
                    model,
                    problems[:n],
                    cams[:n],
                    rs,
                    args.max_iter,
                    args.chunk_size,
                    None if nw else mesh,
                    args.repeat,
                    nw,
                )
                ratio = np.array(r["rms_px"][:n_cv]) / np.array(cv["rms_px"][: min(n, n_cv)])
                row = {
                    "model": model,
                    "B": n,
                    "mode": mode,
                    **r,
                    "speedup_vs_cv_seq": r["cal_per_s"] / cv["seq_cal_per_s"],
                    "speedup_vs_cv_pool": r["cal_per_s"] / cv.get("pool_cal_per_s", np.nan),
                    "rms_ratio_median": float(np.median(ratio)),
                    "rms_ratio_max": float(np.max(ratio)),
                }
                report["rows"].append(row)
                comp = "-" if r["compile_s_approx"] is None else f"{r['compile_s_approx']:.1f}"
                print(
                    f"{model:8} {n:5d} {mode:12} {r['cal_per_s']:8.1f} "
                    f"{r['first_call_s']:8.1f} {comp:>9} "
                    f"{r['steps_median']:6.0f}/{r['steps_max']:<6d} "
                    f"{r['paid_item_steps'] / max(r['useful_item_steps'], 1):11.2f} "
                    f"{len(r['rounds']):6d} {row['speedup_vs_cv_seq']:9.2f} "
                    f"{row['speedup_vs_cv_pool']:10.2f} {row['rms_ratio_median']:7.4f} "
                    f"{r['maxrss_mb'] + r['workers_maxrss_mb']:7.0f}",
                    flush=True,
                )
                print(f"{'':14} statuses {r['counts']}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
        print(f"wrote {args.json}")


def prior_mode(args) -> None:
    """The rational fleet with and without the coefficient prior (module docstring)."""
    from jaxcal.calib.prior import DEFAULT_STRENGTH

    strengths = args.prior_strengths or [DEFAULT_STRENGTH]
    report = {"header": header(), "args": vars(args), "rows": []}
    print(json.dumps(report["header"]))
    print(f"{'B':>5} {'prior':>8} {'cal/s':>8} {'first s':>8} {'steps med/max':>13} "
          f"{'|k| med':>8} {'rms/ref med':>11} {'max':>8} {'n>1.001':>7}")
    for n in args.sizes:
        cams, problems = make_fleet("opencv8", n, args.views, seed=args.seed)
        ref = None
        for lam in [0.0, *strengths]:
            r = run_ours("opencv8", problems, cams, args.round_steps,
                         args.prior_ref_iter if lam == 0 else args.max_iter, args.chunk_size,
                         None, args.repeat, prior=lam if lam > 0 else None)
            rms = np.array(r["rms_px"])
            ref = rms if ref is None else ref
            ratio = rms / ref
            row = {"model": "opencv8", "B": n, "prior": lam, **r,
                   "rms_ratio_median": float(np.median(ratio)),
                   "rms_ratio_max": float(np.max(ratio)),
                   "n_ratio_over_1.001": int(np.sum(ratio > 1.001))}
            report["rows"].append(row)
            print(f"{n:5d} {lam:8.0e} {r['cal_per_s']:8.1f} {r['first_call_s']:8.1f} "
                  f"{r['steps_median']:6.0f}/{r['steps_max']:<6d} "
                  f"{np.median(r['coeff_abs_max']):8.3g} {row['rms_ratio_median']:11.6f} "
                  f"{row['rms_ratio_max']:8.5f} {row['n_ratio_over_1.001']:7d}", flush=True)
            print(f"{'':14} statuses {r['counts']}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
