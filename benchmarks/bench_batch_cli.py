"""``jaxcal batch`` end to end, as a user types it, against OpenCV calibrating the same files.

Data: ``--cameras`` synthetic cameras per model (the fleets of ``bench_batch.py``: every camera
its own K and distortion, ``--views`` views of a 10×7 board, 0.2 px noise), written as corners
files in the batch folder layout (``DIR/cam_XXXX/corners.json``, the schema of
``docs/file_formats.md``); ``opencv8`` fleets are fitted with ``--model opencv8``, ``opencv5``
fleets with ``--model opencv5``.

Rows per model, every one a whole child process (wall seconds; CPU seconds and peak resident
set from ``os.wait4``, which include the worker processes the command waited for):

- ``jaxcal cold``: ``jaxcal batch DIR --model M --out OUT --no-progress`` with an empty cache
  folder (``JAXCAL_CACHE_DIR``: first run after install: start-up, tracing, compilation);
- ``jaxcal warm``: the same command again, the cache now filled (``--repeat`` runs, median);
  every run writes a new ``OUT`` (the previous run's is removed before it starts);
- ``opencv seq``: a Python script that reads the same corners files (``json``), calls
  ``cv2.calibrateCamera`` on each camera one after the other (``flags=0`` for opencv5,
  ``CALIB_RATIONAL_MODEL`` for opencv8, its default termination) and writes one JSON result
  per camera: the sequential baseline, in the same run.

``ratio`` is OpenCV's wall time over ours (≥ 1: ours faster). With ``--profile``, each jaxcal
run also sets ``JAXCAL_BATCH_PROFILE=1`` and the command's phase times (start-up, reading,
compute with compilation, writing; ``jaxcal.cli.batch``) are printed and kept in the JSON.
Extra arguments for the jaxcal command (e.g. ``--workers 1``) go after ``--jaxcal-args``.

``--source DIR`` runs jaxcal from the copy of the repository in ``DIR`` (its ``jaxcal`` package
first on the import path; a frozen copy: the stored programs are keyed by a hash of jaxcal's
source, so a tree edited during the run would start cold every time), and ``--baseline DIR``
adds the same rows for another copy (``git worktree add DIR <commit>``), run in turn with ours
(cold, cold, warm, warm), with its ratio to ours in the ``vs base`` column.

Usage: ``python benchmarks/bench_batch_cli.py [--cameras 400] [--views 20] [--models opencv8
opencv5] [--repeat 1] [--profile] [--keep DIR] [--json PATH] [--source DIR] [--baseline DIR]
[--jaxcal-args ...]``.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

CV2_SCRIPT = r"""
import json, sys, time
from pathlib import Path
import numpy as np, cv2
cv2.setNumThreads(1)
folder, model, out = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3])
flags = {"opencv5": 0, "opencv8": cv2.CALIB_RATIONAL_MODEL}[model]
out.mkdir(parents=True, exist_ok=True)
for f in sorted(folder.glob("*/corners.json")):
    d = json.loads(f.read_text())
    obj = [np.asarray(v["object_points"], np.float32) for v in d["images"]]
    img = [np.asarray(v["image_points"], np.float32) for v in d["images"]]
    rms, K, D, r, t = cv2.calibrateCamera(obj, img, tuple(d["image_size"]), None, None,
                                          flags=flags)
    (out / (f.parent.name + ".json")).write_text(json.dumps(
        {"rms_px": rms, "K": K.tolist(), "dist": D.ravel().tolist()}))
"""


def write_fleet(folder: Path, model: str, n: int, views: int, seed: int) -> float:
    """``n`` cameras of ``bench_batch.make_fleet`` as ``folder/cam_XXXX/corners.json``;
    returns the seconds it took."""
    from bench_batch import make_fleet

    from jaxcal.io import CornerSet, write_corners

    t0 = time.perf_counter()
    _, problems = make_fleet(model, n, views, seed=seed)
    for k, (objs, imgs, size) in enumerate(problems):
        d = folder / f"cam_{k:04d}"
        d.mkdir(parents=True, exist_ok=True)
        cs = CornerSet(image_size=size, names=tuple(f"img{i:02d}.png" for i in range(len(objs))),
                       object_points=tuple(objs), image_points=tuple(imgs))
        write_corners(d / "corners.json", cs)
    return time.perf_counter() - t0


def timed(argv: list[str], env: dict, cwd: str | None = None) -> dict:
    """One child process to its end: wall s, and from ``os.wait4`` its CPU s (user + system)
    and peak resident set MB, each including the children it waited for (the workers)."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t = time.perf_counter()
        p = subprocess.Popen(argv, env=env, stdout=out, stderr=err, text=True, cwd=cwd)
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t
        p.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        return {"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime, "peak_mb": ru.ru_maxrss / 1024,
                "rc": p.returncode, "stdout": out.read()[-3000:], "stderr": err.read()[-3000:]}


def profile_of(stderr: str) -> dict | None:
    for line in stderr.splitlines()[::-1]:
        if line.startswith("jaxcal batch profile: "):
            return json.loads(line.split(": ", 1)[1])
    return None


def summary_counts(out: Path) -> dict:
    counts: dict[str, int] = {}
    rms = []
    path = out / "summary.jsonl"
    if not path.is_file():
        return {"counts": counts, "rms": rms}
    for text in path.read_text().splitlines():
        ln = json.loads(text)
        counts[ln["status"]] = counts.get(ln["status"], 0) + 1
        if ln["rms_px"] is not None:
            rms.append(ln["rms_px"])
    return {"counts": counts, "rms": rms}


def cv_rms(out: Path) -> list[float]:
    return [json.loads(p.read_text())["rms_px"] for p in sorted(out.glob("*.json"))]


def parse_args():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cameras", type=int, default=400)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--models", nargs="+", default=["opencv8", "opencv5"])
    ap.add_argument("--repeat", type=int, default=1, help="warm runs (median)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--no-cold", action="store_true", help="skip the empty-cache run")
    ap.add_argument("--no-opencv", action="store_true")
    ap.add_argument("--keep", default=None, help="keep the data and outputs in this folder")
    ap.add_argument("--json", default=None)
    ap.add_argument("--source", default=None, help="run jaxcal from this copy of the repository")
    ap.add_argument("--baseline", default=None, help="also run this copy (same rows, in turn)")
    ap.add_argument("--jaxcal-args", nargs=argparse.REMAINDER, default=[])
    return ap.parse_args()


def _env_for(env: dict, source: str | None) -> tuple[dict, str | None]:
    """The environment and working directory that run jaxcal from ``source`` (None: as
    installed)."""
    if source is None:
        return env, None
    src = str(Path(source).resolve())
    path = os.pathsep.join([src, *filter(None, [env.get("PYTHONPATH")])])
    return dict(env, PYTHONPATH=path), src


def jaxcal_runs(args, model: str, data: Path, root: Path, env: dict) -> dict:
    """The cold run (empty cache folder) and ``--repeat`` warm runs (median kept), for ours
    and, with ``--baseline``, the baseline in turn (keys ``cold``, ``warm``, ``base cold``,
    ``base warm``)."""
    sides = [("", args.source)] + ([("base ", args.baseline)] if args.baseline else [])
    for tag, _ in sides:
        cache = root / f"cache_{tag.strip() or 'ours'}_{model}"
        if not args.no_cold:
            shutil.rmtree(cache, ignore_errors=True)
    runs = ([] if args.no_cold else ["cold"]) + ["warm"] * args.repeat
    n = len(list(data.glob("*/corners.json")))
    rows: dict = {}
    warm: dict = {tag: [] for tag, _ in sides}
    for label in runs:
        for tag, source in sides:
            cache = root / f"cache_{tag.strip() or 'ours'}_{model}"
            run_env, cwd = _env_for(env, source)
            run_env = dict(run_env, JAXCAL_CACHE_DIR=str(cache))
            out = root / f"out_{model}"
            argv = [sys.executable, "-m", "jaxcal", "batch", str(data), "--model", model,
                    "--no-progress", *args.jaxcal_args]
            if label == "warm" and args.no_cold and not cache.is_dir():
                shutil.rmtree(out, ignore_errors=True)  # fill the cache first (not reported)
                timed([*argv, "--out", str(out)], run_env, cwd)
            # every run writes a new folder, as OpenCV's script does (replacing an existing OUT
            # also removes the old one: a cost of its own, not of the calibration)
            shutil.rmtree(out, ignore_errors=True)
            r = timed([*argv, "--out", str(out)], run_env, cwd)
            r.update(model=model, run=f"{tag or 'jaxcal '}{label}", cameras=n,
                     profile=profile_of(r["stderr"]), **summary_counts(out))
            if tag and out.is_dir():  # the baseline's results, to compare with ours
                shutil.rmtree(root / f"out_base_{model}", ignore_errors=True)
                out.rename(root / f"out_base_{model}")
            elif out.is_dir():
                shutil.rmtree(root / f"out_ours_{model}", ignore_errors=True)
                out.rename(root / f"out_ours_{model}")
            if label == "cold":
                rows[f"{tag}cold"] = r
            else:
                warm[tag].append(r)
    for tag, rs in warm.items():
        if rs:
            mid = sorted(rs, key=lambda r: r["wall_s"])[len(rs) // 2]
            mid["warm_walls_s"] = [r["wall_s"] for r in rs]
            rows[f"{tag}warm"] = mid
    return rows


def same_results(root: Path, model: str) -> str | None:
    """How ours and the baseline's last outputs compare (statuses, iterations, RMS)."""
    a = root / f"out_ours_{model}" / "summary.jsonl"
    b = root / f"out_base_{model}" / "summary.jsonl"
    if not (a.is_file() and b.is_file()):
        return None
    la = {json.loads(t)["name"]: json.loads(t) for t in a.read_text().splitlines()}
    lb = {json.loads(t)["name"]: json.loads(t) for t in b.read_text().splitlines()}
    if la.keys() != lb.keys():
        return "different items"
    status = sum(la[k]["status"] != lb[k]["status"] for k in la)
    iters = sum(la[k]["iterations"] != lb[k]["iterations"] for k in la)
    rel = [abs(la[k]["rms_px"] - lb[k]["rms_px"]) / abs(lb[k]["rms_px"]) for k in la
           if la[k]["rms_px"] is not None and lb[k]["rms_px"] is not None]
    bitwise = sum(la[k]["rms_px"] == lb[k]["rms_px"] for k in la)
    return (f"ours vs baseline: {status} status and {iters} iteration differences, RMS bitwise "
            f"equal {bitwise}/{len(la)}, max relative difference {max(rel, default=0.0):.2g}")


def print_row(r: dict, cv: dict | None) -> None:
    n = r["cameras"]
    r["cal_per_s"] = n / r["wall_s"]
    r["ratio_vs_cv"] = cv["wall_s"] / r["wall_s"] if cv is not None and r is not cv else None
    ratio = "" if r["ratio_vs_cv"] is None else f"{r['ratio_vs_cv']:7.2f}"
    vs = "" if r.get("ratio_vs_base") is None else f"{r['ratio_vs_base']:7.2f}"
    print(f"{r['model']:8} {r['run']:12} {r['wall_s']:8.2f} {r['cpu_s']:8.2f} "
          f"{r['peak_mb']:8.0f} {r['cal_per_s']:8.1f} {ratio:>7} {vs:>7}  {r.get('counts', '')}",
          flush=True)
    if r.get("profile"):
        print(f"{'':22}profile {json.dumps(r['profile'])}", flush=True)
    if r["rc"] not in (0, 1):
        print(r["stderr"][-2000:], file=sys.stderr)


def main() -> None:
    args = parse_args()
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_batch_cli_"))
    root.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    if args.profile:
        env["JAXCAL_BATCH_PROFILE"] = "1"
    report = {"args": vars(args), "cpu_count": os.cpu_count(), "load_avg_start": os.getloadavg(),
              "rows": []}
    print(f"{'model':8} {'run':12} {'wall s':>8} {'CPU s':>8} {'peak MB':>8} {'cal/s':>8} "
          f"{'ratio':>7} {'vs base':>7}  statuses")
    try:
        for model in args.models:
            data = root / f"fleet_{model}"
            gen_s = 0.0
            if not data.is_dir():
                gen_s = write_fleet(data, model, args.cameras, args.views, args.seed)
            n = len(list(data.glob("*/corners.json")))
            cv = None
            if not args.no_opencv:
                cv_out = root / f"cv_{model}"
                cv = timed([sys.executable, "-c", CV2_SCRIPT, str(data), model, str(cv_out)], env)
                cv.update(model=model, run="opencv seq", cameras=n, data_s=gen_s,
                          rms=cv_rms(cv_out))
            rows = jaxcal_runs(args, model, data, root, env)
            for label in ("cold", "warm"):
                if rows.get(label) and rows.get(f"base {label}"):
                    # the baseline's wall time over ours (> 1: ours faster)
                    rows[label]["ratio_vs_base"] = (rows[f"base {label}"]["wall_s"]
                                                    / rows[label]["wall_s"])
            for r in (rows.get("cold"), rows.get("warm"), rows.get("base cold"),
                      rows.get("base warm"), cv):
                if r is not None:
                    print_row(r, cv)
                    report["rows"].append(r)
            if cv and rows.get("warm") and rows["warm"].get("rms"):
                ratios = [x / y for x, y in zip(rows["warm"]["rms"], cv["rms"], strict=False)]
                med = statistics.median(ratios)
                print(f"{'':22}RMS ours/OpenCV: median {med:.5f}, max {max(ratios):.5f}")
                rows["warm"]["rms_ratio_median"] = med
                rows["warm"]["rms_ratio_max"] = max(ratios)
            same = same_results(root, model)
            if same:
                print(f"{'':22}{same}", flush=True)
                report.setdefault("same_results", {})[model] = same
        report["load_avg_end"] = os.getloadavg()
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    for r in report["rows"]:
        r.pop("rms", None)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
