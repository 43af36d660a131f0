"""The ``jaxcal batch`` subcommand: calibrate many corners files in one batched call.

``jaxcal batch (DIR | CORNERS.json)... [--model NAME] [--fix a,b] [--out DIR] ...`` reads every
corners file (a folder stands for its ``*.json`` files and its ``*/corners.json``), calibrates
them together with :func:`jaxcal.batch.calibrate_batch`, and writes ``OUT/<name>/calibration.json``
(the schema of ``jaxcal calibrate``) for every item with a result, and ``OUT/summary.jsonl`` with
one line per input: ``file``, ``name``, ``status``, ``rms_px``, ``iterations``, ``message``,
``calibration`` (the written file, relative to OUT, or null) and, with ``--stable``,
``certified``. ``--stable`` runs :func:`jaxcal.stability.pipeline.calibrate_stable` on every
fitted item after the batch, reusing the batch's fits
(:func:`jaxcal.stability.batch.calibrate_stable_batch`: one thread per core on CPU, the
refinements vmapped on an accelerator). The command prints
the status counts and the throughput. Exit status: 0 when every item converged, 1 when some did
not (their lines say why), 2 for a usage error (no inputs).

The inputs are calibrated in chunks (``--save-every``) and each chunk's items are written as
soon as it is done (:class:`jaxcal.io.batch_folder.ResultsFolder`: the file, then its summary
line). Without ``--resume`` they go into a staging folder that replaces ``OUT`` at the end
(:func:`jaxcal.io.staged_output`); with ``--resume`` into ``OUT`` itself, skipping the inputs
it already holds (:func:`jaxcal.io.batch_folder.finished`). Output names are unique by
construction (:func:`jaxcal.io.batch_folder.output_names`). ``docs/cli.md``, "Writing
``--out``".

Without ``--workers``/``--devices`` the command chooses how to run (:func:`choose_execution`;
``docs/batch.md``, "Execution"): one share of the items per core on a multi-core CPU, the
first fitted by this process itself (pinned to a core) and the others by worker processes
(:mod:`jaxcal.batch.workers`, ``host_share``), every device on an accelerator, this process
for a few items.
``--workers N`` (``auto``: one per core; 1: this process) and ``--devices one|all`` override it.
Its programs are compiled once per model and padded size in a run (the chunks are padded to
the largest size so far) and kept across runs (persistent compilation cache and stored
exported programs, ``jaxcal._programs``). ``JAXCAL_BATCH_PROFILE=1``: the phase times on
stderr (:mod:`jaxcal.batch._profile`).

Under ``jax.distributed`` (``--coordinator HOST:PORT --num-processes N --process-id I``, the same
command on every host) the batch is sharded over every device of every process and process 0
writes the files.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal.cli._common import EXIT_FAILED, EXIT_OK, InputError, say
from jaxcal.cli._options import (
    add_max_iter,
    add_model_fix,
    add_out,
    comma_list,
    parse_fix,
    strict_check,
)
from jaxcal.io.batch_folder import SUMMARY, output_names

DEFAULT_OUT = "jaxcal_batch_out"
SAVE_EVERY_MIN = 64  # items per written chunk at least (fewer, larger calls: throughput)
SAVE_EVERY_BATCHES = 16  # engine batches per written chunk by default (CPU: 16 x 16 = 256 items)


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
        default=None,
        help="in this process: the default device only (one) or the batch sharded over all "
        "devices (all); default: chosen by the command (docs/batch.md, 'Execution')",
    )
    p.add_argument(
        "--workers",
        default=None,
        metavar="N|auto",
        help="run in N local worker processes, one CPU core each (auto: one per core; 1: in "
        "this process); default: chosen by the command (workers on a multi-core CPU)",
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
        help="then certify each fitted item's distortion on the whole image "
        "(jaxcal.stability.pipeline.calibrate_stable per item from the batch's fits: "
        "jaxcal.stability.batch)",
    )
    p.add_argument(
        "--constraints",
        default=None,
        metavar="a,b,...",
        help="stability constraints for --stable (default: stable)",
    )
    add_out(p, help=f"output folder ({DEFAULT_OUT})")
    p.add_argument(
        "--resume",
        action="store_true",
        help="write into OUT in place and skip the inputs it already holds (summary line and "
        "file present): continues an interrupted --resume run (without it, OUT is replaced "
        "as a whole at the end)",
    )
    p.add_argument(
        "--save-every",
        type=int,
        default=None,
        metavar="N",
        help=f"calibrate and write the items N at a time (default: {SAVE_EVERY_BATCHES} engine "
        f"batches per device and worker, at least {SAVE_EVERY_MIN}; 256 per CPU process)",
    )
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


def _stabilise(by_file, problems, kept, model, fix, args, workers=None):
    """``--stable``: :func:`calibrate_stable` on every fitted item from its batch fit
    (:func:`jaxcal.stability.batch.calibrate_stable_batch`: the same per-item results and
    ``stability`` records); with ``workers`` > 1 (the plain batch's shares) the items are
    shared out between this process and the plain batch's worker processes
    (``execution="processes"``)."""
    import dataclasses

    try:
        from jaxcal.stability.batch import calibrate_stable_batch
    except ImportError as exc:
        raise InputError(f"--stable: jaxcal.stability.batch is not available ({exc})") from None
    constraints = None if args.constraints is None else comma_list(args.constraints)
    out, certified = dict(by_file), {}
    todo = [(k, i) for k, i in enumerate(kept) if by_file[i].calibration is not None]
    res = calibrate_stable_batch(
        [problems[k] for k, _ in todo], model, names=[by_file[i].name for _, i in todo],
        constraints=constraints, fix=fix, max_iter=args.max_iter,
        unconstrained=[by_file[i].calibration for _, i in todo],  # the plain batch's fits
        **({"execution": "processes", "workers": workers} if workers and workers > 1 else {}),
    )
    s = res.stats
    how = (f"{s['workers']} {s['execution']}" if s["execution"] != "vmap" else
           f"{len(s['batches'])} vmapped batches, steps paid/useful "
           f"{s['paid_item_steps'] / max(s['useful_item_steps'], 1):.2f}")
    say(f"stable: {s['n_certified']}/{s['n_items']} certified in {s['time_s']:.2f} s "
        f"({s['n_as_is']} certified as fitted, {s['n_repaired']} repaired, "
        f"{s['n_fallback']} other model, {s['n_failed']} without a fit); "
        f"{s['refinements']} refinements ({how}), {s['refine_s']:.2f} s in their programs "
        f"(compilation included), warm starts {s['warm_start_s']:.2f} s, host steps "
        f"{s['host_s']:.2f} s")
    for (_, i), st in zip(todo, res.items, strict=True):
        item = by_file[i]
        certified[i] = bool(st.certified)
        if st.calibration is None:
            # the constraints cannot be met (InputError), or a numerical failure of this
            # item's stable fit: that item's status, not the run's
            why = st.message if st.status == "not certified" else (
                f"stable fit failed ({st.message})")
            out[i] = dataclasses.replace(item, message=f"not certified: {why}")
            continue
        cal = st.calibration
        # the refinement's iteration cap (constrained: max_outer) is the batch's max_steps
        status = cal.status if cal.status in ("converged", "max_steps") else (
            "max_steps" if cal.status == "constrained: max_outer" else "non_finite")
        out[i] = dataclasses.replace(item, calibration=cal, status=status)
    return out, certified


AUTO_WORKERS_MIN_ITEMS = 32  # fewer items: one process (the workers' start costs more)
AUTO_WORKER_MEMORY_B = 1.0e9  # available memory asked per worker (a JAX runtime each)


def _available_memory_b() -> float | None:
    """Memory available to new processes (Linux ``MemAvailable``; None where unknown)."""
    try:
        with open("/proc/meminfo") as f:
            kb = next(int(x.split()[1]) for x in f if x.startswith("MemAvailable:"))
        return kb * 1024.0
    except (OSError, ValueError, IndexError, StopIteration):
        return None


def choose_execution(args: argparse.Namespace, n_items: int,
                     before_backend: Any = None) -> tuple[str, int | None]:
    """How to run ``n_items`` items: ``("mesh", None)`` (sharded over every device of this and,
    under ``jax.distributed``, every process), ``("one", None)`` (the default device of this
    process) or ``("workers", n)`` (``n`` local worker processes, one CPU core each).

    ``--coordinator``, ``--workers`` and ``--devices`` decide when given. Otherwise
    (``docs/batch.md``, "Execution"): on an accelerator, every local device (a mesh when there
    are several); on a CPU with several usable cores and at least
    :data:`AUTO_WORKERS_MIN_ITEMS` items, one worker process per core (at most one per
    :data:`AUTO_WORKER_MEMORY_B` of free memory and per 16 items); else this process.
    ``before_backend()``: called just before JAX's backends start when the answer on a CPU
    would be workers (``jaxcal batch`` pins itself to a core then: :func:`main_batch`).
    """
    from jaxcal.batch.workers import available_cores, worker_count

    workers = worker_count(args.workers)
    if workers is not None and workers > 1 and (args.devices == "all" or args.coordinator):
        raise InputError("--workers: not with --devices all or --coordinator (choose one)")
    if args.coordinator or args.devices == "all":
        return "mesh", None
    if workers is not None:
        return ("workers", workers) if workers > 1 else ("one", None)
    if args.devices == "one":
        return "one", None
    import jax

    cores = len(available_cores())
    memory = _available_memory_b()
    by_memory = cores if memory is None else max(int(memory // AUTO_WORKER_MEMORY_B), 1)
    n = min(cores, by_memory, n_items // 16)
    on_cpu = n_items >= AUTO_WORKERS_MIN_ITEMS and n >= 2 and os.name == "posix"
    if on_cpu and before_backend is not None:
        before_backend()
    if jax.default_backend() != "cpu":
        return ("mesh" if jax.local_device_count() > 1 else "one"), None
    return ("workers", n) if on_cpu else ("one", None)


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


def _summary_line(f: Path, name: str, unreadable: str | None, item, certified) -> dict[str, Any]:
    """The ``summary.jsonl`` line of one input (``certified`` only with ``--stable``)."""
    line: dict[str, Any] = {"file": str(f), "name": name}
    if unreadable is not None:
        line.update(status="unreadable", rms_px=None, iterations=0, message=unreadable,
                    calibration=None)
        return line
    if certified is not None:
        line["certified"] = certified
    line.update(
        status=item.status,
        rms_px=_finite_or_none(item.rms_px),
        iterations=item.iterations,
        message=item.message,
        calibration=None if item.calibration is None else f"{name}/calibration.json",
    )
    return line


def _print_summary(model, lines, st, elapsed, out, hint_workers: bool, resumed: int) -> None:
    counts: dict[str, int] = {}
    for ln in lines:
        counts[ln["status"]] = counts.get(ln["status"], 0) + 1
    n = len(lines) - resumed
    say(f"model: {model.name}; {len(lines)} inputs: "
        + ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
        + (f" ({resumed} done before, resumed)" if resumed else ""))
    say(
        f"throughput: {n} calibrations in {elapsed:.2f} s = "
        f"{n / max(elapsed, 1e-9):.1f}/s (compilation included); LM steps median "
        f"{st['steps_median']:.0f}, max {st['steps_max']}; {st['rounds']} round(s) on "
        f"{st['devices']} device(s), {st['processes']} process(es)"
        + (f", {st['workers']} shares (this process and {st['workers'] - 1} worker "
           "processes)" if st.get("workers", 1) > 1 else "")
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


def _run_options(args: argparse.Namespace, model, fix) -> dict[str, Any]:
    """The options that change results (``OUT/batch_options.json``, checked by ``--resume``)."""
    return {
        "model": model.name,
        "fix": sorted(fix),
        "max_iter": args.max_iter,
        "round_steps": None if args.no_compaction else args.round_steps,
        "stable": bool(args.stable),
        "constraints": args.constraints if args.stable else None,
    }


@contextlib.contextmanager
def _results_folder(out: Path, options: dict, resume: bool, writer: bool):
    """Where the items go as they finish: nowhere off process 0; ``out`` itself with
    ``--resume``; else a staging folder swapped in at the end (old batch products dropped)."""
    from jaxcal.io import staged_output
    from jaxcal.io.batch_folder import ResultsFolder, products
    from jaxcal.io.staging import sigterm_exits

    if not writer:
        yield None
        return
    if resume:
        with sigterm_exits():
            folder = ResultsFolder(out, options)
            try:
                yield folder
            finally:
                folder.close()
        return
    with staged_output(out, drop=products) as tmp:
        folder = ResultsFolder(tmp, options, durable=False)
        try:
            yield folder
        finally:
            folder.close()


def save_every(args: argparse.Namespace, mesh: Any, workers: int | None) -> int:
    """Items per written chunk: ``--save-every``, else :data:`SAVE_EVERY_BATCHES` engine batches
    of every device and worker (at least :data:`SAVE_EVERY_MIN`): each call keeps the engine's
    batches full, and its last, partly filled compaction rounds are a small part of it."""
    from jaxcal.batch import _engine

    if args.save_every is not None:
        if args.save_every < 1:
            raise InputError(f"--save-every: expected a positive integer, got {args.save_every}")
        return int(args.save_every)
    per_device = args.chunk_size or _engine.default_chunk_size(mesh)
    parallel = (1 if mesh is None else int(mesh.size)) * max(workers or 1, 1)
    return max(SAVE_EVERY_MIN, SAVE_EVERY_BATCHES * per_device * parallel)


def _chunks(todo: list[int], step: int) -> list[list[int]]:
    """``todo`` in ceil(len / step) chunks of nearly equal sizes (no small last chunk)."""
    n = -(-len(todo) // step) if todo else 0
    return [list(c) for c in np.array_split(np.asarray(todo, dtype=int), n)] if n else []


def _check_and_annotate(args: argparse.Namespace, items: list[tuple[str, Any]]) -> None:
    """Before a chunk is written: ``--strict`` fails on a dropped view
    (:func:`jaxcal.cli._options.strict_check`), and every calibration gets the
    ``projection_uncertainty_px`` that ``jaxcal calibrate`` writes (the same function)."""
    from jaxcal.diff.uncertainty import calibration_uncertainty

    cals = [(name, item.calibration) for name, item in items
            if item is not None and item.calibration is not None]
    strict_check(args, [f"{name}: view {d['view']} dropped: {d['reason']}" for name, cal in cals
                        for d in cal.extras.get("dropped_views", ())])
    for _, cal in cals:
        if "projection_uncertainty_px" not in cal.extras:  # computed with the fit already
            cal.extras["projection_uncertainty_px"] = calibration_uncertainty(cal)


@contextlib.contextmanager
def _no_gc():
    """The cyclic garbage collector paused: parsing corners files makes millions of small
    lists, freed by reference counting (no cycles), whose allocations would otherwise run
    collections over the whole heap of imported modules again and again."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _compute(files, names, todo, model, fix, args, mesh, workers, folder, phases):
    """Calibrate the inputs ``todo`` chunk after chunk, each chunk's items written (``folder``)
    before the next starts; returns their summary lines and the merged run statistics."""
    from jaxcal.batch import calibrate_batch
    from jaxcal.batch.fit import progress_bar
    from jaxcal.io import read_corners

    lines: dict[int, dict[str, Any]] = {}
    stats: dict[str, Any] = {"rounds": 0, "devices": 1, "processes": 1, "workers": 1,
                             "worker_profiles": []}
    steps: list[int] = []
    pad_to = None  # the largest padded size so far: later chunks reuse its compiled programs
    with progress_bar(len(todo), not args.no_progress) as tick:
        for chunk in _chunks(todo, save_every(args, mesh, workers)):
            problems, kept, unreadable = [], [], {}
            with phases("read"), _no_gc():
                for i in chunk:
                    try:
                        problems.append(read_corners(files[i]))
                        kept.append(i)
                    except InputError as exc:
                        unreadable[i] = str(exc)
            with phases("calibrate"):
                res = calibrate_batch(
                    problems, model, names=[names[i] for i in kept], fix=fix,
                    max_iter=args.max_iter,
                    round_steps=None if args.no_compaction else args.round_steps,
                    chunk_size=args.chunk_size, progress=False, mesh=mesh, workers=workers,
                    pad_to=pad_to, uncertainty=not args.stable,
                    host_share=workers is not None and workers > 1,
                )
            if res.stats["n_fitted"]:
                pad_to = tuple(res.stats["padded"])
            by_file = dict(zip(kept, res.items, strict=True))
            certified = None
            if args.stable:
                with phases("stable"):
                    by_file, certified = _stabilise(by_file, problems, kept, model, fix, args,
                                                     workers)
            with phases("annotate"):
                _check_and_annotate(args, [(names[i], by_file.get(i)) for i in chunk])
            with phases("write"):
                for i in chunk:
                    item = by_file.get(i)
                    cert = None if certified is None else certified.get(i, False)
                    lines[i] = _summary_line(files[i], names[i], unreadable.get(i), item, cert)
                    if folder is not None:
                        folder.add(lines[i], None if item is None else item.calibration)
            stats["worker_profiles"].append(res.stats.get("worker_profiles"))
            steps += [it.iterations for it in res.items if it.rounds > 0]
            stats["rounds"] += len(res.stats["rounds"])
            stats.update({k: res.stats.get(k, 1) for k in ("devices", "processes", "workers")})
            if tick is not None:
                tick(len(chunk))
    stats["steps_median"] = float(np.median(steps)) if steps else 0.0
    stats["steps_max"] = int(max(steps, default=0))
    return lines, stats


def main_batch(args: argparse.Namespace) -> int:
    """Run ``jaxcal batch``; returns the exit status (see the module docstring)."""
    from jaxcal.batch import _profile

    startup_s = _profile.process_age_s()
    profiling = _profile.enabled()
    if profiling:
        _profile.listen()
    phases = _profile.Phases()
    from jaxcal._config import enable_compilation_cache
    from jaxcal.batch import workers as worker_pool
    from jaxcal.batch.workers import worker_count
    from jaxcal.io.batch_folder import check_options, finished
    from jaxcal.io.staging import recover
    from jaxcal.models import model_from_name

    # the modules imported so far stay: later collections need not walk them (gc.freeze)
    gc.freeze()
    workers = worker_count(args.workers)
    if workers is not None and workers > 1 and (args.devices == "all" or args.coordinator):
        raise InputError("--workers: not with --devices all or --coordinator (choose one)")
    if args.resume and args.coordinator:
        raise InputError("--resume: not with --coordinator (each process would have to see "
                         "the same output folder)")
    multi = _distributed(args)
    model = model_from_name(args.model)
    names_fix = parse_fix(args.fix, args.fit_skew)
    files = expand_inputs(list(args.inputs))
    out = Path(args.out or DEFAULT_OUT)
    options = _run_options(args, model, names_fix)
    done: dict[int, dict[str, Any]] = {}
    if args.resume:
        recover(out)
        check_options(out, options)
        done = finished(out, files)
    names = output_names(files, {i: str(ln["name"]) for i, ln in done.items()})
    enable_compilation_cache(exported_programs=True)
    todo = [i for i in range(len(files)) if i not in done]
    restore: list[Any] = []  # this process fits a share on one core, as a worker does

    def pin() -> None:
        if not restore:
            restore.append(worker_pool.pin_process(worker_pool.available_cores()[0]))

    how, workers = choose_execution(args, len(todo), before_backend=pin)
    if how == "workers":
        pin()  # before JAX's CPU client starts (--workers N)
    elif restore:
        _unpin(restore)  # an accelerator
    forced = args.workers is not None or args.devices is not None  # the hint: only then
    try:
        return _run_batch(args, how, workers, forced, model, names_fix, files, out, options,
                          done, names, todo, multi, startup_s, profiling, phases)
    finally:
        _unpin(restore)


def _unpin(restore: list[Any]) -> None:
    while restore:
        undo = restore.pop()
        if undo is not None:
            undo()


def _run_batch(args, how, workers, forced, model, names_fix, files, out, options, done, names,
               todo, multi, startup_s, profiling, phases) -> int:
    """:func:`main_batch` once the execution is chosen."""
    import jax

    from jaxcal.batch import _profile, device_mesh
    from jaxcal.batch import workers as worker_pool

    if how == "workers":
        # this process and workers - 1 worker processes, whose start overlaps the reading of
        # the first chunk
        worker_pool.start(workers, host_share=True)
    mesh = device_mesh() if how == "mesh" else None
    writer = jax.process_index() == 0
    t0 = time.perf_counter()
    try:
        with _results_folder(out, options, args.resume, writer) as folder:
            lines, stats = _compute(files, names, todo, model, names_fix, args, mesh, workers,
                                    folder, phases)
    except (KeyboardInterrupt, SystemExit):
        if writer:
            say(f"jaxcal batch: interrupted; {out} is " + (
                "kept with the chunks finished so far (the same command continues)"
                if args.resume else "as it was (--resume writes each chunk into it as it is "
                "done, and continues an interrupted run)"), file=sys.stderr)
        raise
    elapsed = time.perf_counter() - t0
    lines.update(done)
    ordered = [lines[i] for i in range(len(files))]
    if writer:
        _print_summary(model, ordered, stats, elapsed, out,
                       forced and _suggest_workers(workers, mesh, len(files)), len(done))
    if profiling and writer:
        import json

        report = {"startup_s": startup_s, "total_s": _profile.process_age_s(),
                  "run_s": round(elapsed, 4), **phases.report(), **_profile.jax_times(),
                  "workers": [w for w in stats["worker_profiles"] if w],
                  "programs": _profile.top_programs()}
        say("jaxcal batch profile: " + json.dumps(report), file=sys.stderr)
    if multi:
        jax.distributed.shutdown()
    return EXIT_OK if all(ln["status"] == "converged" for ln in ordered) else EXIT_FAILED
