"""Benchmark of planar calibration: ``jaxcal.calib.calibrate`` vs ``cv2.calibrateCamera``.

Rows (issue 3):
- synthetic: a 640×480 camera with realistic distortion, a 10×7 board, 0.2 px noise, 10/20/40
  views; models ``opencv5`` (OpenCV ``flags=0``) and ``opencv8`` (``CALIB_RATIONAL_MODEL``), each
  fitted to data made with the same model. Time, RMS, and the error against the truth: |Δfx|,
  the largest coefficient error, and the largest pixel difference between the fitted and the
  true projection of the true camera-frame points (the map error, independent of the gauge of
  the coefficients);
- real sets (the bundled OpenCV chessboard, and when present the shared fisheye and KUKA sets):
  ``opencv5``, ``opencv8`` and, on the fisheye set, ``fisheye`` vs ``cv2.fisheye.calibrate``.

Timing: ours' first call (compilation included) is reported apart; steady state is the median of
repeated calls of ``calibrate()`` (end to end) and, separately, of the jitted core
(``core.jitted_fit``) alone, so Python overhead outside the core is visible. OpenCV runs with the
shared data's criteria (COUNT+EPS, 1000, DBL_EPSILON; fisheye COUNT+EPS, 100, 1e-10) and also
with its default criteria ("cv def"). The ratio is ours / OpenCV (below 1: we are faster).

``--cache-check`` runs a child process twice with JAX's persistent compilation cache in a fresh
folder and reports each process's first-call time (the second should not recompile).

Usage: ``python benchmarks/bench_calibrate.py [--quick] [--json PATH] [--repeat N]
[--cache-check] [--profile] [--data-dir DIR]``.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import pstats  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcal  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "data" / "opencv_left_chessboard" / "corners.json"
# The real sets live beside the repository (<repo>/../shared/data, docs/file_formats.md);
# the environment variable JAXCAL_SHARED_DATA overrides.
SHARED_DATA = Path(os.environ.get("JAXCAL_SHARED_DATA", REPO.parent / "shared" / "data"))
SHARED_SETS = ("fisheye_gmsl_mono", "handeye_kuka_1")
FISHEYE_SETS = ("fisheye_gmsl_mono",)

IMAGE_SIZE = (640, 480)
BOARD = (10, 7)
SQUARE = 0.03
NOISE_PX = 0.2
VIEWS = (10, 20, 40)
SEED = 0
# The bundled set's OpenCV default fit (opencv_reference.json) as the 5-coefficient truth.
TRUE_K = np.array([[533.64, 0.0, 342.52], [0.0, 533.76, 234.44], [0.0, 0.0, 1.0]])
TRUE_COEFFS = {
    "opencv5": np.array([-0.277, 0.0067, 0.00117, -1.0e-5, 0.188]),
    # k1 k2 p1 p2 k3 k4 k5 k6: moderate barrel, r_d(r) monotonic beyond the image corners
    "opencv8": np.array([-0.05, -0.10, 0.00117, -1.0e-5, 0.01, 0.23, -0.05, 0.02]),
}
FIX = ("skew",)  # OpenCV's pinhole and (with CALIB_FIX_SKEW) fisheye fits have no skew
MAX_ITER = 100
BUDGET_S = 2.0  # steady-state repeats stop once this much time is spent (at least one run)


def _cv2():
    import cv2

    return cv2


def _cv_flags(model_name: str) -> int:
    cv2 = _cv2()
    return {"opencv5": 0, "opencv8": cv2.CALIB_RATIONAL_MODEL}[model_name]


def _cv_criteria(kind: str):
    cv2 = _cv2()
    if kind == "fisheye":
        return (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    return (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, float(np.finfo(np.float64).eps))


def header() -> dict:
    cv2 = _cv2()
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {
        "platform": platform.platform(),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "cpus_usable": usable,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "jaxcal": jaxcal.__version__,
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "opencv_threads": cv2.getNumThreads(),
        "dtype": str(jnp.zeros(()).dtype),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
    }


def _steady(fn, repeat: int, budget_s: float = BUDGET_S):
    """Median wall time of up to ``repeat`` calls (fewer once ``budget_s`` is spent)."""
    times = []
    out = None
    stop = time.perf_counter() + budget_s
    while len(times) < repeat:
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
        if time.perf_counter() > stop:
            break
    return out, statistics.median(times), min(times), len(times)


# ---------------------------------------------------------------------------------------- ours
def _core_call(obj, img, size, model_name):
    """The jitted core exactly as ``calibrate()`` calls it (the same screening, the same padded
    size, ``problem.fit_size``, NumPy arguments), with its inputs prepared once."""
    from jaxcal.calib import core, lm
    from jaxcal.calib.calibrate import tie_matrix
    from jaxcal.calib.problem import build_problem, fit_size, pad_views
    from jaxcal.models import model_from_name

    model = model_from_name(model_name)
    views = build_problem([(obj, img, size, None)]).cameras[0]
    padded = pad_views([views], *fit_size(views.n_views, views.n_points_max))
    tie, _ = tie_matrix(model, FIX)
    fit = core.jitted_fit(model)
    args = (padded.o[0], padded.q[0], padded.w[0], np.array([float(size[0]), float(size[1])]),
            tie, np.asarray(1.0), lm.LMOptions(max_iter=MAX_ITER))
    return lambda: jax.block_until_ready(fit(*args))


def run_ours(obj, img, size, model_name, repeat):
    from jaxcal.calib import calibrate

    def call():
        return calibrate(obj, img, size, model_name, fix=FIX, max_iter=MAX_ITER)

    t0 = time.perf_counter()
    cal = call()
    first = time.perf_counter() - t0
    cal, med, best, n = _steady(call, repeat)
    core_fn = _core_call(obj, img, size, model_name)
    core_fn()  # calibrate()'s program, already compiled: a warm-up call
    _, core_med, core_best, _ = _steady(core_fn, repeat)
    return {
        "first_call_s": first, "ms": 1e3 * med, "core_ms": 1e3 * core_med, "n_timed": n,
        "min_ms": 1e3 * best, "core_min_ms": 1e3 * core_best,
        "rms_px": float(cal.rms_px), "K": cal.K.tolist(), "coeffs": cal.dist_coeffs.tolist(),
        "status": cal.status, "iterations": int(cal.iterations),
    }


# -------------------------------------------------------------------------------------- OpenCV
def run_cv(obj, img, size, model_name, repeat, criteria):
    """``cv2.calibrateCamera`` or ``cv2.fisheye.calibrate`` (``criteria=None``: its default)."""
    cv2 = _cv2()
    if model_name == "fisheye":
        o = [np.asarray(x, np.float64).reshape(-1, 1, 3) for x in obj]
        q = [np.asarray(x, np.float64).reshape(-1, 1, 2) for x in img]
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        kw = {} if criteria is None else {"criteria": criteria}

        def call():
            return cv2.fisheye.calibrate(o, q, tuple(size), np.eye(3), np.zeros(4), flags=flags,
                                         **kw)
    else:
        o = [np.asarray(x, np.float32) for x in obj]
        q = [np.asarray(x, np.float32) for x in img]
        flags = _cv_flags(model_name)
        kw = {} if criteria is None else {"criteria": criteria}

        def call():
            return cv2.calibrateCamera(o, q, tuple(size), None, None, flags=flags, **kw)

    try:
        out, med, best, n = _steady(call, repeat)
    except cv2.error as e:  # cv2.fisheye.calibrate throws on ill-conditioned views
        return {"error": str(e).strip().splitlines()[-1]}
    rms, K, dist = out[0], out[1], np.asarray(out[2]).ravel()
    n_coeffs = {"opencv5": 5, "opencv8": 8, "fisheye": 4}[model_name]
    return {"ms": 1e3 * med, "min_ms": 1e3 * best, "n_timed": n, "rms_px": float(rms),
            "K": np.asarray(K).tolist(),
            "coeffs": dist[:n_coeffs].tolist()}


# ----------------------------------------------------------------------------------- synthetic
def _map_error_px(K, coeffs, p_cam, K_true, coeffs_true) -> float:
    """Largest |projection by the fit − by the truth| of the true camera-frame points, px."""
    cv2 = _cv2()
    z = np.zeros(3)
    q_fit, _ = cv2.projectPoints(p_cam, z, z, np.asarray(K), np.asarray(coeffs, np.float64))
    q_true, _ = cv2.projectPoints(p_cam, z, z, K_true, coeffs_true)
    return float(np.max(np.linalg.norm(q_fit - q_true, axis=-1)))


def _truth_errors(fit, K_true, coeffs_true, p_cam) -> dict:
    if "error" in fit:
        return {}
    K = np.asarray(fit["K"])
    c = np.asarray(fit["coeffs"])
    return {"fx_err": float(abs(K[0, 0] - K_true[0, 0])),
            "coeff_err": float(np.max(np.abs(c - coeffs_true))),
            "map_err_px": _map_error_px(K, c, p_cam, K_true, coeffs_true)}


def synthetic_rows(views, repeat) -> list[dict]:
    from jaxcal.calib.synthetic import synthetic_problem
    from jaxcal.geometry import so3
    from jaxcal.models import make_camera, model_from_name

    rows = []
    for model_name, coeffs_true in TRUE_COEFFS.items():
        cam = make_camera(model_from_name(model_name), TRUE_K, coeffs_true)
        # one draw of the largest count; the first n views of it are the n-view problem
        t0 = time.perf_counter()
        prob = synthetic_problem(cam, IMAGE_SIZE, max(views), board=BOARD, square=SQUARE,
                                 noise_px=NOISE_PX, seed=SEED)
        t_gen = time.perf_counter() - t0
        print(f"  synthetic_problem({max(views)} views, {model_name}): {t_gen:.1f} s", flush=True)
        R = np.asarray(so3.exp(jnp.asarray(prob.rvecs)))
        obj0 = prob.object_points[0]
        for n in views:
            obj, img = prob.object_points[:n], prob.image_points[:n]
            p_cam = np.concatenate([obj0 @ R[i].T + prob.tvecs[i] for i in range(n)])
            ours = run_ours(obj, img, IMAGE_SIZE, model_name, repeat)
            cv = run_cv(obj, img, IMAGE_SIZE, model_name, repeat, _cv_criteria("pinhole"))
            cvd = run_cv(obj, img, IMAGE_SIZE, model_name, repeat, None)
            row = {"case": f"{model_name} {n} views", "model": model_name, "n_views": n,
                   "n_points": n * BOARD[0] * BOARD[1], "noise_px": NOISE_PX,
                   "synthetic_generation_s": t_gen, "ours": ours, "opencv": cv,
                   "opencv_default": cvd}
            for key in ("ours", "opencv", "opencv_default"):
                row[key].update(_truth_errors(row[key], TRUE_K, coeffs_true, p_cam))
            rows.append(row)
            print(f"  done: {row['case']}", flush=True)
    return rows


# ------------------------------------------------------------------------------------ real sets
def load_corners(path: Path):
    with open(path) as f:
        d = json.load(f)
    obj = [np.asarray(im["object_points"], np.float64) for im in d["images"]]
    img = [np.asarray(im["image_points"], np.float64) for im in d["images"]]
    return obj, img, tuple(int(v) for v in d["image_size"])


def real_sets(quick: bool, data_dir: Path):
    sets = [("opencv_left_chessboard", BUNDLED)]
    notes = []
    if not quick:
        for name in SHARED_SETS:
            p = data_dir / name / "corners.json"
            if p.exists():
                sets.append((name, p))
            else:
                notes.append(f"skipped {name}: {p} not found")
    return sets, notes


def real_rows(quick, repeat, data_dir) -> tuple[list[dict], list[str]]:
    sets, notes = real_sets(quick, data_dir)
    rows = []
    for name, path in sets:
        obj, img, size = load_corners(path)
        models = ("opencv5", "opencv8") + (("fisheye",) if name in FISHEYE_SETS else ())
        for model_name in models:
            kind = "fisheye" if model_name == "fisheye" else "pinhole"
            ours = run_ours(obj, img, size, model_name, repeat)
            cv = run_cv(obj, img, size, model_name, repeat, _cv_criteria(kind))
            cvd = run_cv(obj, img, size, model_name, repeat, None)
            row = {"case": f"{name} {model_name}", "set": name, "model": model_name,
                   "n_views": len(obj), "n_points": int(sum(len(o) for o in obj)),
                   "image_size": list(size), "ours": ours, "opencv": cv, "opencv_default": cvd}
            if "error" not in cv:
                row["fx_diff_ours_vs_cv"] = abs(ours["K"][0][0] - cv["K"][0][0])
            rows.append(row)
            print(f"  done: {row['case']}", flush=True)
    return rows, notes


# ---------------------------------------------------------------------------------- cache check
COMPILE_EVENTS = {  # jax.monitoring event names (jax._src.dispatch / compiler)
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "xla_compile_or_cache_load_s",
    "/jax/compilation_cache/cache_retrieval_time_sec": "cache_retrieval_s",
}
CACHE_EVENTS = {"/jax/compilation_cache/cache_hits": "cache_hits",
                "/jax/compilation_cache/cache_misses": "cache_misses"}


def _cache_child(cache_dir: str) -> None:
    """Child process: enable the persistent cache, time the first (and a second) calibrate().

    Prints one JSON line with the times and JAX's own compile-time breakdown (tracing, lowering
    to MLIR, XLA compile or cache load) and the persistent-cache hit and miss counts.
    """
    import jax.monitoring as mon

    stats = dict.fromkeys([*COMPILE_EVENTS.values(), *CACHE_EVENTS.values()], 0.0)

    def on_duration(event, duration_secs, **_):
        if event in COMPILE_EVENTS:
            stats[COMPILE_EVENTS[event]] += duration_secs

    def on_event(event, **_):
        if event in CACHE_EVENTS:
            stats[CACHE_EVENTS[event]] += 1

    mon.register_event_duration_secs_listener(on_duration)
    mon.register_event_listener(on_event)
    t0 = time.perf_counter()
    jaxcal.enable_compilation_cache(cache_dir)
    from jaxcal.calib import calibrate

    obj, img, size = load_corners(BUNDLED)
    t_import = time.perf_counter() - t0
    t0 = time.perf_counter()
    cal = calibrate(obj, img, size, "opencv5", fix=FIX)
    first = time.perf_counter() - t0
    first_stats = dict(stats)
    t0 = time.perf_counter()
    calibrate(obj, img, size, "opencv5", fix=FIX)
    second = time.perf_counter() - t0
    print(json.dumps({"first_call_s": first, "second_call_s": second, "setup_s": t_import,
                      "rms_px": cal.rms_px, "first_call_breakdown": first_stats}))


def cache_check() -> dict:
    out = {}
    with tempfile.TemporaryDirectory(prefix="jaxcal_cache_") as d:
        for label in CACHE_LABELS:
            t0 = time.perf_counter()
            p = subprocess.run([sys.executable, __file__, "--_cache-child", d], capture_output=True,
                               text=True, check=True)
            res = json.loads(p.stdout.strip().splitlines()[-1])
            res["process_wall_s"] = time.perf_counter() - t0
            out[label] = res
        out["cache_files"] = sum(len(f) for _, _, f in os.walk(d))
    return out


def print_cache_check(cache: dict) -> None:
    print("\n== persistent compilation cache (bundled set, opencv5, two fresh processes; "
          "trace/lower/xla = JAX's compile-time events during the first call) ==")
    for label in CACHE_LABELS:
        c = cache[label]
        b = c["first_call_breakdown"]
        print(f"  {label}: first call {c['first_call_s']:.2f} s (trace {b['trace_s']:.2f}, "
              f"lower {b['lower_s']:.2f}, xla compile/load {b['xla_compile_or_cache_load_s']:.2f};"
              f" cache hits {b['cache_hits']:.0f}, misses {b['cache_misses']:.0f}), second call "
              f"{1e3 * c['second_call_s']:.1f} ms, process wall {c['process_wall_s']:.1f} s")
    print(f"  cache entries written: {cache['cache_files']}")


CACHE_LABELS = ("process 1 (empty cache)", "process 2 (warm cache)")


def profile_calibrate(n_calls: int = 5) -> str:
    """cProfile of steady-state ``calibrate()`` on the bundled set (after a warm-up call)."""
    import io

    from jaxcal.calib import calibrate

    obj, img, size = load_corners(BUNDLED)
    calibrate(obj, img, size, "opencv5", fix=FIX)
    pr = cProfile.Profile()
    pr.enable()
    for _ in range(n_calls):
        calibrate(obj, img, size, "opencv5", fix=FIX)
    pr.disable()
    s = io.StringIO()
    pstats.Stats(pr, stream=s).sort_stats("cumulative").print_stats(r"jaxcal", 15)
    return s.getvalue()


# ---------------------------------------------------------------------------------------- print
def _fmt(v, spec):
    if v is None:
        return "-"
    return format(v, spec)


def _table(headers, rows) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    line = lambda cells: "  ".join(c.rjust(w) if i else c.ljust(w)  # noqa: E731
                                   for i, (c, w) in enumerate(zip(cells, widths, strict=True)))
    return "\n".join([line(headers), line(["-" * w for w in widths])] + [line(r) for r in rows])


def _g(d, key, spec):
    return _fmt(d.get(key), spec) if "error" not in d else "err"


def timing_table(rows) -> str:
    headers = ["case", "1st call s", "ours ms", "core ms", "cv ms", "ours/cv", "core/cv",
               "cv def ms", "ours/cv def"]
    body = []
    for r in rows:
        o, c, cd = r["ours"], r["opencv"], r["opencv_default"]
        ratio = o["ms"] / c["ms"] if "error" not in c else None
        ratio_core = o["core_ms"] / c["ms"] if "error" not in c else None
        ratio_d = o["ms"] / cd["ms"] if "error" not in cd else None
        body.append([r["case"], _fmt(o["first_call_s"], ".1f"), _fmt(o["ms"], ".1f"),
                     _fmt(o["core_ms"], ".1f"), _g(c, "ms", ".1f"), _fmt(ratio, ".2f"),
                     _fmt(ratio_core, ".2f"),
                     _g(cd, "ms", ".1f"), _fmt(ratio_d, ".2f")])
    return _table(headers, body)


def accuracy_table(rows, synthetic: bool) -> str:
    headers = ["case", "RMS ours", "RMS cv", "RMS cv def", "iters", "status"]
    if synthetic:
        headers += ["|dfx| ours", "|dfx| cv", "max|dk| ours", "max|dk| cv", "map px ours",
                    "map px cv", "map px cv def"]
    else:
        headers += ["|fx ours-cv|"]
    body = []
    for r in rows:
        o, c, cd = r["ours"], r["opencv"], r["opencv_default"]
        cells = [r["case"], _fmt(o["rms_px"], ".4f"), _g(c, "rms_px", ".4f"),
                 _g(cd, "rms_px", ".4f"), str(o["iterations"]), o["status"]]
        if synthetic:
            cells += [_fmt(o.get("fx_err"), ".3f"), _g(c, "fx_err", ".3f"),
                      _fmt(o.get("coeff_err"), ".2e"), _g(c, "coeff_err", ".2e"),
                      _fmt(o.get("map_err_px"), ".3f"), _g(c, "map_err_px", ".3f"),
                      _g(cd, "map_err_px", ".3f")]
        else:
            cells += [_fmt(r.get("fx_diff_ours_vs_cv"), ".3f")]
        body.append(cells)
    return _table(headers, body)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 views only, bundled set only")
    ap.add_argument("--json", type=Path, help="write all rows to this JSON file")
    ap.add_argument("--repeat", type=int, default=3, help="steady-state calls per timing (median)")
    ap.add_argument("--cache-check", action="store_true",
                    help="time a second process's first call with the persistent compile cache")
    ap.add_argument("--only-cache-check", action="store_true",
                    help="run the cache check alone (no benchmark rows)")
    ap.add_argument("--profile", action="store_true",
                    help="cProfile steady-state calibrate() on the bundled set")
    ap.add_argument("--data-dir", type=Path, default=SHARED_DATA,
                    help="folder holding the shared real sets (default $JAXCAL_SHARED_DATA or "
                         "../shared/data beside the repository)")
    ap.add_argument("--_cache-child", dest="cache_child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.cache_child:
        _cache_child(args.cache_child)
        return
    if args.only_cache_check:
        print_cache_check(cache_check())
        return

    t_all = time.perf_counter()
    head = header()
    print("bench_calibrate: jaxcal.calib.calibrate vs OpenCV")
    for k, v in head.items():
        print(f"  {k}: {v}")
    views = (10,) if args.quick else VIEWS
    print(f"\nsynthetic: {IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}, board {BOARD[0]}x{BOARD[1]}, noise "
          f"{NOISE_PX} px, views {views}, seed {SEED}", flush=True)
    syn = synthetic_rows(views, args.repeat)
    print("\nreal sets:", flush=True)
    real, notes = real_rows(args.quick, args.repeat, args.data_dir)

    print("\n== timing (ms = median steady state; 1st call includes compilation; core = jitted "
          "fit alone; cv = COUNT+EPS 1000 DBL_EPSILON, fisheye 100 1e-10; cv def = OpenCV "
          "default criteria) ==")
    print(timing_table(syn + real))
    print("\n== synthetic accuracy (truth known; RMS at the truth would be about "
          f"{NOISE_PX * np.sqrt(2):.3f} px; map px = max |fitted - true projection| over the "
          "data rays) ==")
    print(accuracy_table(syn, synthetic=True))
    print("\n== real sets accuracy ==")
    print(accuracy_table(real, synthetic=False))
    for n in notes:
        print(f"note: {n}")

    cache = None
    if args.cache_check:
        cache = cache_check()
        print_cache_check(cache)
    prof = None
    if args.profile:
        prof = profile_calibrate()
        print("\n== cProfile: 5 steady-state calibrate() calls, bundled set, opencv5 ==")
        print(prof)
    total = time.perf_counter() - t_all
    print(f"\ntotal benchmark time {total:.0f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({"header": head, "settings": {
                "image_size": IMAGE_SIZE, "board": BOARD, "square": SQUARE, "noise_px": NOISE_PX,
                "views": views, "seed": SEED, "true_K": TRUE_K.tolist(),
                "true_coeffs": {k: v.tolist() for k, v in TRUE_COEFFS.items()}, "fix": FIX,
                "max_iter": MAX_ITER, "repeat": args.repeat, "budget_s": BUDGET_S},
                "synthetic": syn, "real": real, "notes": notes, "cache_check": cache,
                "profile": prof, "total_s": total}, f, indent=1)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
