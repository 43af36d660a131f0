"""``jaxcal batch --stable`` throughput: certified calibrations per second, batched vs sequential.

The cameras are the synthetic wide-angle suite of ``benchmarks/bench_stable.py`` (seeds
``0 … n−1``: equidistant lens, 120–145° diagonal, 640×480, 13 views of a 9×6 board in the
central half of the image, 0.3 px noise), written as corners files. Rows:

- ``batch --stable``: the command itself, ``jaxcal batch DIR --stable --model M`` in a fresh
  process, end to end (start, reading, the plain batch, the stable pipeline per item with the
  refinements vmapped — :func:`jaxcal.stability.batch.calibrate_stable_batch` — writing);
  ``cold``: an empty compilation cache, ``warm``: the same command again (cache filled);
- ``sequential``: :func:`jaxcal.stability.pipeline.calibrate_stable` item after item in this
  process (what ``--stable`` did before), on the first ``--baseline`` cameras (the rate is
  per camera, so a subset of the same seeds compares; compilation excluded: one call first);
- ``in-process batch``: :func:`calibrate_stable_batch` on the same subset in this process,
  after one warm-up call (its phases: refinement programs vs host steps).

``ratio``: certified calibrations per second over the sequential path's.

Usage: ``python benchmarks/bench_batch_stable.py [--n 200] [--baseline 20] [--model M]
[--skip-cli] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from bench_stable_models import suite_case  # noqa: E402


def write_suite(folder: pathlib.Path, n: int) -> None:
    from jaxcal.io import CornerSet, write_corners

    folder.mkdir(parents=True, exist_ok=True)
    for s in range(n):
        O, Q, size = suite_case(s)
        names = tuple(f"img{i:02d}.png" for i in range(len(O)))
        write_corners(folder / f"cam{s:04d}.json",
                      CornerSet(image_size=size, names=names, object_points=tuple(O),
                                image_points=tuple(Q)))


def run_cli(folder: pathlib.Path, out: pathlib.Path, model: str, cache: pathlib.Path) -> dict:
    env = dict(os.environ, JAXCAL_CACHE_DIR=str(cache), OPENBLAS_NUM_THREADS="1")
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "jaxcal", "batch", str(folder), "--stable",
                           "--model", model, "--out", str(out), "--no-progress"],
                          env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    lines = [json.loads(s) for s in (out / "summary.jsonl").read_text().splitlines()]
    cert = sum(bool(ln.get("certified")) for ln in lines)
    return {"rc": proc.returncode, "wall_s": wall, "items": len(lines), "certified": cert,
            "certified_per_s": cert / wall,
            "stable_line": next((ln for ln in proc.stdout.splitlines()
                                 if ln.startswith("stable:")), None),
            "stdout_tail": proc.stdout[-600:],
            "stderr_tail": proc.stderr[-400:] if proc.returncode not in (0, 1) else ""}


def run_sequential(cases, model: str) -> dict:
    from jaxcal.stability.pipeline import calibrate_stable

    calibrate_stable(*cases[0], model)  # compilation
    t = time.perf_counter()
    rows = []
    for c in cases:
        try:
            cal = calibrate_stable(*c, model)
            rows.append((bool(cal.extras["stability"]["certified"]), float(cal.rms_px)))
        except Exception:  # noqa: BLE001 - a refusal counts as not certified
            rows.append((False, float("nan")))
    wall = time.perf_counter() - t
    cert = sum(r[0] for r in rows)
    return {"wall_s": wall, "items": len(cases), "certified": cert,
            "certified_per_s": cert / wall, "rows": rows}


def run_inprocess(cases, model: str) -> dict:
    from jaxcal.stability.batch import calibrate_stable_batch

    calibrate_stable_batch(cases, model)  # compilation (the same batch shapes)
    t = time.perf_counter()
    res = calibrate_stable_batch(cases, model)
    wall = time.perf_counter() - t
    s = res.stats
    return {"wall_s": wall, "items": len(cases), "certified": s["n_certified"],
            "certified_per_s": s["n_certified"] / wall, "refine_s": s["refine_s"],
            "host_s": s["host_s"], "batches": s["batches"],
            "paid_item_steps": s["paid_item_steps"],
            "useful_item_steps": s["useful_item_steps"],
            "rows": [(it.certified, None if it.calibration is None
                      else float(it.calibration.rms_px)) for it in res.items]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200, help="cameras for the command (default 200)")
    ap.add_argument("--baseline", type=int, default=20,
                    help="cameras for the sequential and in-process rows (default 20)")
    ap.add_argument("--model", default="rational-r")
    ap.add_argument("--skip-cli", action="store_true", help="only the in-process rows")
    ap.add_argument("--skip-sequential", action="store_true")
    ap.add_argument("--skip-inprocess", action="store_true")
    ap.add_argument("--cli-runs", type=int, default=2, choices=(1, 2),
                    help="1: the cold command only; 2: cold, then warm (default)")
    ap.add_argument("--json", help="write the results to this file")
    args = ap.parse_args(argv)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    out: dict = {"model": args.model, "n": args.n, "baseline": args.baseline,
                 "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                 else os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        if not args.skip_cli:
            write_suite(tmp / "suite", args.n)
            cache = tmp / "cache"
            for label in ("cold", "warm")[: args.cli_runs]:
                out[f"cli_{label}"] = run_cli(tmp / "suite", tmp / f"out_{label}", args.model,
                                              cache)
                print(f"cli {label}: {out[f'cli_{label}']}", file=sys.stderr, flush=True)
        cases = [suite_case(s) for s in range(args.baseline)]
        if not args.skip_sequential:
            out["sequential"] = run_sequential(cases, args.model)
            print(f"sequential: {out['sequential']}", file=sys.stderr, flush=True)
        if not args.skip_inprocess:
            out["inprocess"] = run_inprocess(cases, args.model)
            print(f"in-process: {out['inprocess']}", file=sys.stderr, flush=True)
    base = out.get("sequential", {}).get("certified_per_s")
    print(f"# certified calibrations per second, {args.model}, synthetic wide-angle suite, "
          f"{out['cores']} cores")
    print("| run | cameras | certified | wall s | certified/s | ratio vs sequential |")
    print("|---|---|---|---|---|---|")
    for key, label in (("cli_cold", "batch --stable (cold cache)"),
                       ("cli_warm", "batch --stable (warm cache)"),
                       ("sequential", "sequential calibrate_stable"),
                       ("inprocess", "in-process calibrate_stable_batch")):
        r = out.get(key)
        if r is None:
            continue
        ratio = f"{r['certified_per_s'] / base:.2f}" if base else ""
        print(f"| {label} | {r['items']} | {r['certified']} | {r['wall_s']:.1f} | "
              f"{r['certified_per_s']:.2f} | {ratio} |")
    if "inprocess" in out:
        r = out["inprocess"]
        print(f"\nin-process phases: refinement programs {r['refine_s']:.1f} s, host "
              f"{r['wall_s'] - r['refine_s']:.1f} s; vmapped work paid/useful "
              f"{r['paid_item_steps'] / max(r['useful_item_steps'], 1):.2f}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
