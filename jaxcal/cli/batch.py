"""The ``jaxcal batch`` subcommand: calibrate many corners files in one batched call.

``jaxcal batch (DIR | CORNERS.json)... [--model NAME] [--fix a,b] [--out DIR] ...`` reads every
corners file (a folder stands for its ``*.json`` files and its ``*/corners.json``), calibrates
them together with :func:`jaxcal.batch.calibrate_batch`, and writes ``OUT/<name>/calibration.json``
(the schema of ``jaxcal calibrate``) for every item with a result, and ``OUT/summary.jsonl`` with
one line per input: ``file``, ``name``, ``status``, ``rms_px``, ``iterations``, ``message``,
``calibration`` (the written file, relative to OUT, or null) and, with ``--stable``,
``certified``. ``--stable`` runs :func:`jaxcal.stability.pipeline.calibrate_stable` on every
fitted item after the batch, one item after the other (it is not batched). The command prints
the status counts and the throughput. Exit status: 0 when every item converged, 1 when some did
not (their lines say why), 2 for a usage error (no inputs).

``--workers N`` (or ``auto``: one per core) runs the batch in N local worker processes, one CPU
core each (:mod:`jaxcal.batch.workers`): on a multi-core CPU the fastest way.

Under ``jax.distributed`` (``--coordinator HOST:PORT --num-processes N --process-id I``, the same
command on every host) the batch is sharded over every device of every process and process 0
writes the files.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal.cli._common import EXIT_FAILED, EXIT_OK, InputError, say
from jaxcal.cli._options import add_max_iter, add_model_fix, add_out, comma_list, parse_fix

DEFAULT_OUT = "jaxcal_batch_out"
SUMMARY = "summary.jsonl"


def add_batch_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``jaxcal batch``."""
    from jaxcal.batch.calibrate import ROUND_STEPS

    p.add_argument(
        "inputs",
        nargs="+",
        metavar="DIR | CORNERS.json",
        help="corners files, or folders of them (*.json and */corners.json)",
    )
    add_model_fix(
        p,
        model_help="lens model for every item",
        fix_help="parameters to hold fixed (as jaxcal calibrate --fix)",
        skew_help="fit the skew too (fixed by default)",
    )
    add_max_iter(p)
    p.add_argument(
        "--round-steps",
        type=int,
        default=ROUND_STEPS,
        metavar="K",
        help=f"LM steps per compaction round (default {ROUND_STEPS})",
    )
    p.add_argument(
        "--no-compaction",
        action="store_true",
        help="one round of --max-iter steps (every batch waits for its slowest item)",
    )
    p.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        metavar="N",
        help="items per device per vmapped batch (default 16 on CPU, 1024 on a GPU)",
    )
    p.add_argument(
        "--devices",
        choices=("one", "all"),
        default="one",
        help="shard the batch over all devices (default: the default device only)",
    )
    p.add_argument(
        "--workers",
        default=None,
        metavar="N|auto",
        help="run in N local worker processes, one CPU core each (auto: one per core); "
        "the fastest way on a multi-core CPU",
    )
    p.add_argument(
        "--coordinator",
        default=None,
        metavar="HOST:PORT",
        help="jax.distributed coordinator (multi-host; implies --devices all)",
    )
    p.add_argument("--num-processes", type=int, default=None, metavar="N")
    p.add_argument("--process-id", type=int, default=None, metavar="I")
    p.add_argument(
        "--stable",
        action="store_true",
        help="then certify each fitted item's radial distortion "
        "(jaxcal.stability.pipeline.calibrate_stable, one item after the other)",
    )
    p.add_argument(
        "--constraints",
        default=None,
        metavar="a,b,...",
        help="stability constraints for --stable (default: stable)",
    )
    add_out(p, help=f"output folder ({DEFAULT_OUT})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def expand_inputs(inputs: list[str]) -> list[Path]:
    """Files named, and for a folder its ``*.json`` and ``*/corners.json`` (sorted, no repeats)."""
    files: list[Path] = []
    for text in inputs:
        p = Path(text)
        if p.is_dir():
            found = sorted(p.glob("*.json")) + sorted(p.glob("*/corners.json"))
            if not found:
                raise InputError(f"{p}: no *.json or */corners.json files in this folder")
            files.extend(found)
        elif p.is_file():
            files.append(p)
        else:
            raise InputError(f"{p}: no such file or folder")
    seen: set[Path] = set()
    out = []
    for f in files:
        key = f.resolve()
        if key not in seen:
            seen.add(key)
            out.append(f)
    return out


def output_names(files: list[Path]) -> list[str]:
    """A unique folder name per input: ``X`` for ``X/corners.json``, else the file's stem."""
    names: list[str] = []
    used: dict[str, int] = {}
    for f in files:
        base = f.parent.name if f.name == "corners.json" and f.parent.name else f.stem
        base = base or "item"
        n = used.get(base, 0) + 1
        used[base] = n
        names.append(base if n == 1 else f"{base}_{n}")
    return names


def _distributed(args: argparse.Namespace) -> bool:
    if args.coordinator is None:
        if args.num_processes is not None or args.process_id is not None:
            raise InputError("--num-processes/--process-id need --coordinator HOST:PORT")
        return False
    if args.num_processes is None or args.process_id is None:
        raise InputError("--coordinator needs --num-processes N and --process-id I")
    import jax

    jax.distributed.initialize(
        args.coordinator, num_processes=args.num_processes, process_id=args.process_id
    )
    return True


def _stabilise(by_file, problems, kept, model, fix, args):
    """``--stable``: :func:`calibrate_stable` on every fitted item, one after the other."""
    import dataclasses

    try:
        from jaxcal.stability.pipeline import calibrate_stable
    except ImportError as exc:
        raise InputError(f"--stable: jaxcal.stability.pipeline is not available ({exc})") from None
    constraints = None if args.constraints is None else comma_list(args.constraints)
    out, certified = dict(by_file), {}
    for k, i in enumerate(kept):
        item = by_file[i]
        if item.calibration is None:
            continue
        cs = problems[k]
        try:
            cal = calibrate_stable(
                list(cs.object_points),
                list(cs.image_points),
                cs.image_size,
                model,
                constraints=constraints,
                view_names=cs.names,
                fix=fix,
                max_iter=args.max_iter,
            )
        except InputError as exc:
            out[i] = dataclasses.replace(item, message=f"not certified: {exc}")
            certified[i] = False
            continue
        certified[i] = bool(cal.extras.get("stability", {}).get("certified", False))
        status = cal.status if cal.status in ("converged", "max_steps") else "non_finite"
        out[i] = dataclasses.replace(item, calibration=cal, status=status)
    return out, certified


def _suggest_workers(workers: int | None, mesh: Any, n_items: int) -> bool:
    """Whether to point at ``--workers``: a CPU run in one process, several cores, many items."""
    import jax

    from jaxcal.batch.workers import available_cores

    return (
        (workers is None or workers == 1)
        and mesh is None
        and n_items >= 64
        and len(available_cores()) > 1
        and jax.default_backend() == "cpu"
    )


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _summary_lines(files, names, unreadable, by_file, certified) -> list[dict[str, Any]]:
    """One ``summary.jsonl`` line per input (``certified`` only with ``--stable``)."""
    lines = []
    for i, (f, name) in enumerate(zip(files, names, strict=True)):
        line: dict[str, Any] = {"file": str(f), "name": name}
        if i in unreadable:
            line.update(status="unreadable", rms_px=None, iterations=0, message=unreadable[i],
                        calibration=None)
        else:
            item = by_file[i]
            if certified is not None:
                line["certified"] = certified.get(i, False)
            line.update(
                status=item.status,
                rms_px=_finite_or_none(item.rms_px),
                iterations=item.iterations,
                message=item.message,
                calibration=None if item.calibration is None else f"{name}/calibration.json",
            )
        lines.append(line)
    return lines


def _print_summary(model, lines, st, elapsed, out, hint_workers: bool) -> None:
    counts: dict[str, int] = {}
    for ln in lines:
        counts[ln["status"]] = counts.get(ln["status"], 0) + 1
    n = len(lines)
    say(f"model: {model.name}; {n} inputs: "
        + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    say(
        f"throughput: {n} calibrations in {elapsed:.2f} s = "
        f"{n / elapsed:.1f}/s (compilation included); LM steps median "
        f"{st['steps_median']:.0f}, max {st['steps_max']}; {len(st['rounds'])} round(s) on "
        f"{st['devices']} device(s), {st['processes']} process(es)"
        + (f", {st['workers']} worker processes" if st.get("workers", 1) > 1 else "")
    )
    say(f"files: {out / SUMMARY} and {out}/<name>/calibration.json")
    if hint_workers:
        say(
            "hint: --workers auto runs one worker process per CPU core (faster on a "
            "multi-core CPU; see docs/batch.md)"
        )
    bad = [ln for ln in lines if ln["status"] != "converged"]
    for ln in bad[:10]:
        say(f"  {ln['name']}: {ln['status']} {ln['message']}", file=sys.stderr)
    if len(bad) > 10:
        say(f"  ... and {len(bad) - 10} more (see {SUMMARY})", file=sys.stderr)


def main_batch(args: argparse.Namespace) -> int:
    """Run ``jaxcal batch``; returns the exit status (see the module docstring)."""
    from jaxcal._config import enable_compilation_cache
    from jaxcal.batch import calibrate_batch, device_mesh
    from jaxcal.batch.workers import worker_count
    from jaxcal.io import read_corners, staged_output, write_calibration_json
    from jaxcal.models import model_from_name

    workers = worker_count(args.workers)
    if workers is not None and workers > 1 and (args.devices == "all" or args.coordinator):
        raise InputError("--workers: not with --devices all or --coordinator (choose one)")
    multi = _distributed(args)
    import jax

    model = model_from_name(args.model)
    names_fix = parse_fix(args.fix, args.fit_skew)
    files = expand_inputs(list(args.inputs))
    names = output_names(files)
    enable_compilation_cache()
    t0 = time.perf_counter()
    problems, kept, unreadable = [], [], {}
    for i, f in enumerate(files):
        try:
            problems.append(read_corners(f))
            kept.append(i)
        except InputError as exc:
            unreadable[i] = str(exc)
    mesh = device_mesh() if (multi or args.devices == "all") else None
    res = calibrate_batch(
        problems,
        model,
        names=[names[i] for i in kept],
        fix=names_fix,
        max_iter=args.max_iter,
        round_steps=None if args.no_compaction else args.round_steps,
        chunk_size=args.chunk_size,
        progress=not args.no_progress,
        mesh=mesh,
        workers=workers,
    )
    by_file = dict(zip(kept, res.items, strict=True))
    certified: dict[int, bool] = {}
    if args.stable:
        by_file, certified = _stabilise(by_file, problems, kept, model, names_fix, args)
    elapsed = time.perf_counter() - t0
    out = Path(args.out or DEFAULT_OUT)
    writer = jax.process_index() == 0
    lines = _summary_lines(files, names, unreadable, by_file, certified if args.stable else None)
    if writer:
        with staged_output(out) as tmp:
            for line, item in zip(lines, (by_file.get(i) for i in range(len(files))),
                                  strict=True):
                if line["calibration"] is not None:
                    (tmp / line["name"]).mkdir()
                    write_calibration_json(tmp / line["calibration"], item.calibration)
            with open(tmp / SUMMARY, "w", encoding="utf-8") as fh:
                for line in lines:
                    fh.write(json.dumps(line) + "\n")
        _print_summary(model, lines, res.stats, elapsed, out, _suggest_workers(workers, mesh,
                                                                             len(files)))
    if multi:
        jax.distributed.shutdown()
    return EXIT_OK if all(ln["status"] == "converged" for ln in lines) else EXIT_FAILED
