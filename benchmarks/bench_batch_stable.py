"""``jaxcal batch --stable`` throughput: certified calibrations per second, batched vs sequential.

The cameras are the synthetic wide-angle suite of ``benchmarks/bench_stable.py`` (seeds
``0 … n−1``: equidistant lens, 120–145° diagonal, 640×480, 13 views of a 9×6 board in the
central half of the image, 0.3 px noise), written as corners files. Rows:

- ``batch --stable``: the command itself, ``jaxcal batch DIR --stable --model M`` in a fresh
  process, end to end (start, reading, the plain batch, the stable pipeline per item from the
  batch's fits — :func:`jaxcal.stability.batch.calibrate_stable_batch` — writing);
  ``cold``: an empty compilation cache, ``warm``: the same command again (cache filled);
  with ``--before TREE`` (a checkout of an earlier commit, e.g. ``git worktree add
  /tmp/before <commit>``) the same command of that tree too (``PYTHONPATH=TREE``, its own
  cache), cold and warm runs alternating between the two trees, so that both see the same
  load;
- ``sequential``: :func:`jaxcal.stability.pipeline.calibrate_stable` item after item in this
  process (what ``--stable`` did before), on the first ``--baseline`` cameras (the rate is
  per camera, so a subset of the same seeds compares; compilation excluded: the cases up to
  the first repaired one are run first);
- ``in-process batch``: :func:`calibrate_stable_batch` on the same subset in this process,
  after one warm-up call, once per ``--executions`` entry (``threads:W``: W threads running
  the unbatched refinement program; ``processes:W``: this process and W − 1 worker
  processes of :mod:`jaxcal.batch.workers`, started by the warm-up call; ``vmap``: the
  vmapped scheduler); its phases (plain batch,
  warm starts, refinements, host steps), how many items needed repair, and its agreement
  with the sequential rows (certified flags, largest relative RMS gap).

``ratio``: certified calibrations per second over the sequential path's.

Usage: ``python benchmarks/bench_batch_stable.py [--n 200] [--baseline 20] [--model M]
[--skip-cli] [--before TREE] [--executions threads:1,threads:2,processes:2,vmap]
[--json PATH]``.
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


def run_cli(folder: pathlib.Path, out: pathlib.Path, model: str, cache: pathlib.Path,
            tree: str | None = None) -> dict:
    """The command of source tree ``tree`` (default: this script's), run from ``folder``'s
    parent (``python -m`` would import the current directory's ``jaxcal`` first)."""
    tree = tree or str(pathlib.Path(__file__).resolve().parents[1])
    env = dict(os.environ, JAXCAL_CACHE_DIR=str(cache), OPENBLAS_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([tree] + [p for p in env.get("PYTHONPATH", "")
                                                  .split(os.pathsep) if p])
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "jaxcal", "batch", str(folder), "--stable",
                           "--model", model, "--out", str(out), "--no-progress"],
                          env=env, capture_output=True, text=True, cwd=folder.parent)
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

    for c in cases:  # compilation: up to the first case that needs the refinement
        try:
            cal = calibrate_stable(*c, model)
        except Exception:  # noqa: BLE001 - a refusal: try the next case
            continue
        if cal.extras["stability"]["method"] != "unconstrained already stable":
            break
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


PHASE_KEYS = ("n_as_is", "n_repaired", "n_fallback", "n_failed", "refinements", "plain_s",
              "warm_start_s", "refinement_s", "refine_s", "host_s", "paid_item_steps",
              "useful_item_steps")


def run_inprocess(cases, model: str, execution: str, workers: int | None) -> dict:
    from jaxcal.stability.batch import calibrate_stable_batch

    kw = {"execution": execution, "workers": workers}
    calibrate_stable_batch(cases, model, **kw)  # compilation (the same program shapes)
    t = time.perf_counter()
    res = calibrate_stable_batch(cases, model, **kw)
    wall = time.perf_counter() - t
    s = res.stats
    return {"wall_s": wall, "items": len(cases), "certified": s["n_certified"],
            "certified_per_s": s["n_certified"] / wall, "execution": s["execution"],
            "workers": s["workers"], **{k: s[k] for k in PHASE_KEYS}, "batches": s["batches"],
            "rows": [(it.certified, None if it.calibration is None
                      else float(it.calibration.rms_px)) for it in res.items]}


def agreement(rows, ref) -> dict:
    """Certified flags equal to the sequential path's, and the largest relative RMS gap."""
    pairs = list(zip(rows, ref, strict=False))
    gaps = [abs(a[1] - b[1]) / b[1] for a, b in pairs if a[1] is not None and b[1] == b[1]]
    return {"certified_equal": all(a[0] == b[0] for a, b in pairs),
            "max_rms_rel_gap": max(gaps, default=0.0)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200, help="cameras for the command (default 200)")
    ap.add_argument("--baseline", type=int, default=20,
                    help="cameras for the sequential and in-process rows (default 20)")
    ap.add_argument("--model", default="rational-r")
    ap.add_argument("--skip-cli", action="store_true", help="only the in-process rows")
    ap.add_argument("--skip-sequential", action="store_true")
    ap.add_argument("--skip-inprocess", action="store_true")
    ap.add_argument("--executions", default="threads:1,threads:2,vmap",
                    help="in-process rows, comma-separated execution[:workers] (default "
                         "threads:1,threads:2,vmap)")
    ap.add_argument("--cli-runs", type=int, default=2, choices=(1, 2),
                    help="1: the cold command only; 2: cold, then warm (default)")
    ap.add_argument("--before", metavar="TREE", action="append", default=[],
                    help="also run the command of this source tree (an earlier commit's "
                         "checkout), alternating with this one's (repeatable)")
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
            trees = [(f"before{k if k else ''}_", t) for k, t in enumerate(args.before)]
            trees.append(("", None))
            for label in ("cold", "warm")[: args.cli_runs]:
                for pre, tree in trees:
                    key = f"{pre}cli_{label}"
                    out[key] = run_cli(tmp / "suite", tmp / f"out_{pre}{label}", args.model,
                                       tmp / f"cache_{pre}", tree)
                    print(f"{key}: {out[key]}", file=sys.stderr, flush=True)
        cases = [suite_case(s) for s in range(args.baseline)]
        if not args.skip_sequential:
            out["sequential"] = run_sequential(cases, args.model)
            print(f"sequential: {out['sequential']}", file=sys.stderr, flush=True)
        if not args.skip_inprocess:
            for spec in args.executions.split(","):
                ex, _, w = spec.partition(":")
                r = run_inprocess(cases, args.model, ex, int(w) if w else None)
                if "sequential" in out:
                    r.update(agreement(r["rows"], out["sequential"]["rows"]))
                out[f"inprocess {spec}"] = r
                print(f"in-process {spec}: {r}", file=sys.stderr, flush=True)
    base = out.get("sequential", {}).get("certified_per_s")
    print(f"# certified calibrations per second, {args.model}, synthetic wide-angle suite, "
          f"{out['cores']} cores")
    print("| run | cameras | certified | wall s | certified/s | ratio vs sequential |")
    print("|---|---|---|---|---|---|")
    pres = [(f"before{k if k else ''}_", f", {t}") for k, t in enumerate(args.before)]
    rows = [(f"{pre}cli_{label}", f"batch --stable{tree} ({label} cache)")
            for label in ("cold", "warm") for pre, tree in pres + [("", "")]]
    rows += [
            ("sequential", "sequential calibrate_stable")]
    rows += [(k, f"in-process calibrate_stable_batch, {k.split()[1]}") for k in out
             if k.startswith("inprocess ")]
    for key, label in rows:
        r = out.get(key)
        if r is None:
            continue
        ratio = f"{r['certified_per_s'] / base:.2f}" if base else ""
        print(f"| {label} | {r['items']} | {r['certified']} | {r['wall_s']:.1f} | "
              f"{r['certified_per_s']:.2f} | {ratio} |")
    for (pre, tree), label in ((p, lb) for p in pres for lb in ("cold", "warm")):
        r, r0 = out.get(f"cli_{label}"), out.get(f"{pre}cli_{label}")
        if r and r0 and r0["certified_per_s"]:
            gain = r["certified_per_s"] / r0["certified_per_s"]
            print(f"\n{label} cache: {r['certified_per_s']:.2f} certified/s vs "
                  f"{r0['certified_per_s']:.2f} ({tree[2:]}), x{gain:.2f}"
                  f"\n  now:    {r['stable_line']}\n  before: {r0['stable_line']}")
    for key, _ in rows:
        r = out.get(key)
        if r is None or not key.startswith("inprocess "):
            continue
        print(f"\n{key}: {r['n_as_is']} certified as fitted, {r['n_repaired']} repaired, "
              f"{r['n_fallback']} other model, {r['n_failed']} no fit; {r['refinements']} "
              f"refinements; plain batch {r['plain_s']:.1f} s, warm starts "
              f"{r['warm_start_s']:.1f} s, refinements {r['refinement_s']:.1f} s (item "
              f"seconds), in the refinement programs {r['refine_s']:.1f} s, host steps "
              f"{r['host_s']:.1f} s; vmapped work paid/useful "
              f"{r['paid_item_steps'] / max(r['useful_item_steps'], 1):.2f}"
              + (f"; certified flags equal to sequential: {r['certified_equal']}, largest "
                 f"RMS gap {r['max_rms_rel_gap']:.1e}" if "certified_equal" in r else ""))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
