"""Certified-stable calibration of many cameras: :func:`calibrate_stable` per item, the
unconstrained fits batched, the items over the cores.

:func:`calibrate_stable_batch` runs the pipeline of ``docs/stability.md`` ("Pipeline") on every
item exactly as :func:`jaxcal.stability.pipeline.calibrate_stable` does (unconstrained fit,
diagnosis, warm start, enlargement rounds, ``warm start only``, image certificate, 2-D map
certificate, fall-back order), with two differences in *where* things run
(``docs/stability.md``, "Batched"):

- step 1, the unconstrained fit, given by the caller (``jaxcal batch --stable`` passes its
  plain batch's) or, with ``"vmap"``, of all items at once by the plain batch
  (:func:`jaxcal.batch.calibrate_batch`), handed to each item's :func:`calibrate_stable`
  (``unconstrained=``);
- ``execution="threads"`` (default on CPU): a few threads (one per core) each take the next
  item; its refinements run through the unbatched program of :func:`refine_stable` (a
  :class:`_Direct` runner in :data:`jaxcal.stability.refine.REFINE_RUNNER`), overlapping other
  items' host steps. ``execution="processes"`` (``jaxcal batch --stable`` with worker processes,
  ``docs/stability.md``, "Batched"): this process and the worker processes of
  :mod:`jaxcal.batch.workers` (a live pool, e.g. the plain batch's) each take the next item
  and run its whole pipeline, one item after the other (:func:`_run_processes`): the host
  steps, which hold the GIL, can then run on every core, not only the refinements.
  ``execution="vmap"`` (default on an accelerator): every item in its own
  host thread, and every call of :func:`jaxcal.stability.refine.refine_stable` in an item's
  thread hands its arguments to a scheduler (:data:`jaxcal.stability.refine.REFINE_RUNNER`)
  and waits. When every item's thread is either waiting there or finished, the scheduler
  groups the waiting refinements by static structure (model, Gram sides, corner count,
  padded shapes, tie and options) and runs each group as vmapped batches of
  :func:`al_refine_arrays` (:func:`jaxcal.stability.refine.jitted_refine_batch`), then hands
  every item its own row back. So the host steps (Clarabel warm starts, exact root
  isolation, 2-D map checks) stay per item, and an item needing two refinements (an
  enlargement round, ``warm start only``, a fall-back model) simply joins a later batch.

**Compaction** (``"vmap"``). An item takes a row only while its pipeline asks for a refinement: the
pipeline's rounds (enlargement, ``warm start only``, fall-back) become rounds over the items,
and an item that is done takes no further row. Inside one vmapped batch the ``while_loop``
runs until its slowest row stops: the augmented-Lagrangian loop takes 10–14 outer iterations
on the wide-angle suite whatever the item (the barrier weight decays from ``mu0`` to
``mu_min`` by ``mu_decay`` per iteration), so what a batch pays over its rows' own work is
the per-outer-iteration maximum of the inner steps (``stats``: ``paid_item_steps`` vs
``useful_item_steps``, the measure of :mod:`jaxcal.batch`). Batches are full ones of
``chunk_size`` rows and one of the smallest power of 4 holding the rest (at most three program
shapes per structure, so few compilations), a lone row through the unbatched program.

**Same results.** ``"threads"`` and ``"processes"``: the single call's program itself, bitwise
given the same unconstrained fit, as by default; a plain batch's fit agrees with
:func:`jaxcal.calib.calibrate` to ~1e-10 relative (``"processes"``: the program compiled in
each process, where XLA may order a reduction differently on one pinned core; 1e-12 relative in
RMS measured on 30 suite cameras). ``"vmap"``: each item's refinement is the same traced
program as the single call's, vmapped; XLA orders a batched reduction differently, so a row
agrees with the single call to rounding at its first step. On well-conditioned refinements the
loops stop at the same iterations and the RMS agrees to ~1e-9 relative; on ill-conditioned ones
(the rational model's valley) rounding-level differences can grow to a different certified
optimum, as they do for the single call under 1e-10 px perturbations of the data
(``docs/stability.md``, "Batched"). Certificates are the exact host-side ones, per item.

**Isolation.** An item's error (an :class:`InputError` such as
:class:`jaxcal.stability.pipeline.ConstraintsNotMet`, a numerical failure, anything else) is
that item's status and message; a batch's non-finite row is that item's ``non_finite``
refinement, which its own pipeline handles (``warm start only``, fall-back). No item's data
enters another's computation (vmap rows are independent; filler rows repeat a real item and
are discarded).

Host-side orchestration (threads, numpy); the traced part is the refinement program.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal import _programs
from jaxcal._errors import InputError
from jaxcal.batch.workers import available_cores
from jaxcal.calib import Calibration
from jaxcal.calib import lm as calib_lm
from jaxcal.models import LensModel, as_model
from jaxcal.stability import refine as _refine
from jaxcal.stability.refine import INNER_OPTIONS, ALOptions, ALResult, ConstraintArrays

CPU_CHUNK = 16  # items per vmapped refinement batch on CPU (as jaxcal.batch's engine)
ACCELERATOR_CHUNK = 256
HOST_THREADS = 1  # item threads running host work at once (see calibrate_stable_batch)
ITEM_STATUSES = ("certified", "not certified", "failed")
EXECUTIONS = ("threads", "vmap", "processes")  # how the items run (see calibrate_stable_batch)
IN_FLIGHT = 2  # "processes": items sent ahead to each worker process


@dataclasses.dataclass(frozen=True)
class StableItem:
    """The certified-stable outcome of one item.

    Attributes:
      name: the item's name.
      status: ``"certified"`` (``extras["stability"]["certified"]`` true), ``"not
        certified"`` (a result that is not certified, or the constraints cannot be met:
        :class:`InputError`, including :class:`ConstraintsNotMet`), or ``"failed"`` (a
        numerical failure or any other error of this item's fit).
      message: why, when not certified ('' otherwise).
      calibration: the :class:`Calibration` of :func:`calibrate_stable` (None when it raised).
      certified: ``status == "certified"``.
      time_s: the item's wall time from its start to its end (waits for batches included).
    """

    name: str
    status: str
    message: str
    calibration: Calibration | None
    certified: bool
    time_s: float


@dataclasses.dataclass(frozen=True)
class StableBatchResult:
    """Per-item results in input order, and the run's statistics.

    ``stats``: ``n_items``, ``n_certified``, ``time_s``, ``certified_per_s``, ``execution``,
    ``workers`` (threads, or ``host_threads`` for ``"vmap"``), ``chunk_size``, ``batches``
    (``"vmap"``: per vmapped batch ``round``, ``items``, ``batch_size``, ``outer_max``,
    ``steps_max``, ``time_s``; empty for ``"threads"``), ``refinements`` (refinement calls),
    ``paid_item_steps`` (Σ batch size × its longest item's inner steps) and
    ``useful_item_steps`` (Σ inner steps of the real rows; equal for ``"threads"``),
    ``refine_s`` (``"vmap"``: wall time in the batched programs; ``"threads"``: seconds in
    the refinement programs summed over the threads; compilation included), ``plain_s`` (the
    plain batch of step 1), ``host_s`` (``"vmap"``: the rest of the wall time;
    ``"threads"``: the items' own seconds outside the refinement programs, summed),
    ``n_as_is`` / ``n_repaired`` / ``n_fallback`` / ``n_failed`` and ``warm_start_s`` /
    ``refinement_s`` (:func:`_phases`).
    """

    model: LensModel
    items: tuple[StableItem, ...]
    stats: dict[str, Any]

    def __len__(self) -> int:
        return len(self.items)

    def __iter__(self):
        return iter(self.items)


def _unpack(problem) -> tuple[list, list, tuple[int, int], Sequence[str] | None]:
    """``(object_points, image_points, image_size, view_names)`` of an item: a tuple as
    :func:`jaxcal.batch.calibrate_batch` takes, or a :class:`jaxcal.io.CornerSet`."""
    if hasattr(problem, "object_points") and hasattr(problem, "image_points"):
        return (list(problem.object_points), list(problem.image_points),
                tuple(problem.image_size), getattr(problem, "names", None))
    if not isinstance(problem, (tuple, list)) or len(problem) not in (3, 4):
        raise InputError("expected (object_points, image_points, image_size[, view_names]) or "
                         f"a CornerSet, got {type(problem).__name__}")
    names = problem[3] if len(problem) == 4 else None
    return list(problem[0]), list(problem[1]), tuple(problem[2]), names


PLAIN_BATCH_KWARGS = ("max_iter", "prior")  # calibrate's options calibrate_batch also has


def _plain_fits(problems: list, model: LensModel, fix, calibrate_kwargs: dict) -> list:
    """Step 1 of every item at once: :func:`jaxcal.batch.calibrate_batch` (vmapped,
    compacted), one :class:`Calibration` or None (screened out, not finite: the item refits
    alone and meets its own error) per item. All None when ``calibrate_kwargs`` asks for
    what the plain batch lacks, or when the batch refuses an item (malformed input: each
    item's own fit names its error)."""
    if not problems or set(calibrate_kwargs) - set(PLAIN_BATCH_KWARGS):
        return [None] * len(problems)
    from jaxcal.batch import calibrate_batch

    try:
        res = calibrate_batch(problems, model, fix=fix, **calibrate_kwargs)
    except InputError:
        return [None] * len(problems)
    return [it.calibration for it in res.items]


# ----------------------------------------------------------------------------- scheduler


@dataclasses.dataclass
class _Request:
    st: Any
    args: tuple
    item: int
    result: Any = None
    error: BaseException | None = None
    done: bool = False


def _key(st, args) -> tuple:
    """What must be equal for two refinements to share one vmapped program: the structure,
    every array's shape, the shared arrays' values (tie, Markov–Lukács matrix) and the
    options."""
    th, R0, t0, data, tie, ca, rho, lm_options, al_options = args
    shapes = tuple(np.shape(x) for x in (th, R0, data.object_points, data.image_points,
                                         ca.e, ca.E, ca.H, ca.corners))
    return (st, shapes, np.asarray(tie).tobytes(), np.asarray(ca.ML).tobytes(),
            tuple(lm_options), tuple(al_options))


class _Scheduler:
    """Item threads submit refinements; the caller's thread runs them in vmapped batches once
    every live item thread waits or has finished."""

    def __init__(self, n_items: int, chunk: int, host_threads: int):
        self.cv = threading.Condition()
        self.running = n_items  # threads neither waiting for a refinement nor finished
        self.pending: list[_Request] = []
        self.chunk = chunk
        self.host = threading.Semaphore(host_threads)
        self.batches: list[dict[str, Any]] = []
        self.refine_s = 0.0
        self.round = 0
        self.useful = 0
        self.paid = 0

    # -- item side
    def submit(self, st, args) -> ALResult:
        req = _Request(st, args, -1)
        self.host.release()
        with self.cv:
            self.pending.append(req)
            self.running -= 1
            self.cv.notify_all()
            self.cv.wait_for(lambda: req.done)
        self.host.acquire()
        if req.error is not None:
            raise req.error
        return req.result

    def finished(self) -> None:
        with self.cv:
            self.running -= 1
            self.cv.notify_all()

    # -- scheduler side
    def serve(self) -> None:
        while True:
            with self.cv:
                self.cv.wait_for(lambda: self.running == 0)
                if not self.pending:
                    return
                todo, self.pending = self.pending, []
            t0 = time.perf_counter()
            groups: dict[tuple, list[_Request]] = {}
            for r in todo:
                groups.setdefault(_key(r.st, r.args), []).append(r)
            for reqs in groups.values():
                self._run_group(reqs)
            self.refine_s += time.perf_counter() - t0
            self.round += 1
            with self.cv:
                for r in todo:
                    r.done = True
                self.running += len(todo)
                self.cv.notify_all()

    def _run_group(self, reqs: list[_Request]) -> None:
        for part, B in _cut(reqs, self.chunk):
            t0 = time.perf_counter()
            try:
                outs = _run_batch(part[0].st, [r.args for r in part], B)
            except Exception as exc:  # noqa: BLE001 - each item gets the batch's error
                for r in part:
                    r.error = exc
                continue
            for r, o in zip(part, outs, strict=True):
                r.result = o
            inner = [int(o.lm_iterations) for o in outs]
            self.useful += sum(inner)
            self.paid += B * max(inner)
            self.batches.append({"round": self.round, "items": len(part), "batch_size": B,
                                 "outer_max": max(int(o.outer_iterations) for o in outs),
                                 "steps_max": max(inner),
                                 "time_s": time.perf_counter() - t0})


def _cut(reqs: list, chunk: int) -> list[tuple[list, int]]:
    """``reqs`` in batches: full ones of ``chunk`` rows, the rest in one batch of the smallest
    power of 4 that holds it (at most three program shapes per structure: 1, 4 … chunk)."""
    full = len(reqs) - len(reqs) % chunk
    out = [(reqs[i : i + chunk], chunk) for i in range(0, full, chunk)]
    if full < len(reqs):
        B = 1
        while B < len(reqs) - full:
            B *= 4
        out.append((reqs[full:], min(B, chunk)))
    return out


def _stack(rows: list, B: int):
    """Stack the per-item pytrees (filler rows repeat the first) along a new leading axis."""
    rows = rows + [rows[0]] * (B - len(rows))
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *rows)


def _run_batch(st, args_list: list[tuple], B: int) -> list[ALResult]:
    """One vmapped :func:`al_refine_arrays` call over the refinements ``args_list`` (≤ B, all
    of one :func:`_key`), padded to ``B`` rows; returns one host-side :class:`ALResult` each.
    A single row runs the unbatched program of :func:`refine_stable` itself."""
    if B == 1:
        out = _programs.call(f"stable refine {st!r}", _refine.jitted_refine(st), *args_list[0])
        return [jax.tree_util.tree_map(np.asarray, out)]
    th = _stack([a[0] for a in args_list], B)
    R0 = _stack([a[1] for a in args_list], B)
    t0 = _stack([a[2] for a in args_list], B)
    data = _stack([a[3] for a in args_list], B)
    first = args_list[0]
    tie, ca0, lm_options, al_options = first[4], first[5], first[7], first[8]
    ca_rows = [a[5] for a in args_list]
    ca = ConstraintArrays(jnp.asarray(ca0.ML), *(_stack([getattr(c, f) for c in ca_rows], B)
                                                 for f in ConstraintArrays._fields[1:]))
    rho = _stack([a[6] for a in args_list], B)
    out = _refine.jitted_refine_batch(st)(th, R0, t0, data, tie, ca, rho, lm_options,
                                          al_options)
    host = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(out))
    return [ALResult(*(leaf[k] for leaf in host)) for k in range(len(args_list))]


def _phases(items) -> dict[str, Any]:
    """How the items went: ``n_as_is`` (the unconstrained fit certified as it is),
    ``n_repaired`` (warm start and refinement of the requested model), ``n_fallback``
    (another model fitted), ``n_failed`` (no calibration), and the items' own ``time_s``
    phases summed (``warm_start_s``: Clarabel on the host; ``refinement_s``: the item's
    wall time inside its refinements, waits for the batch included)."""
    from jaxcal.stability.pipeline import METHOD_UNCONSTRAINED

    out = {"n_as_is": 0, "n_repaired": 0, "n_fallback": 0, "n_failed": 0,
           "warm_start_s": 0.0, "refinement_s": 0.0}
    for it in items:
        if it.calibration is None:
            out["n_failed"] += 1
            continue
        s = it.calibration.extras.get("stability", {})
        if (s.get("fallback") or {}).get("taken"):
            out["n_fallback"] += 1
        elif s.get("method") == METHOD_UNCONSTRAINED:
            out["n_as_is"] += 1
        else:
            out["n_repaired"] += 1
        t = s.get("time_s") or {}
        out["warm_start_s"] += float(t.get("warm_start", 0.0))
        out["refinement_s"] += float(t.get("refinement", 0.0))
    return out


class _Direct:
    """The refinement runner of ``execution="threads"``: each call runs the unbatched program
    exactly as :func:`refine_stable` itself does (through :mod:`jaxcal._programs`), from the
    item's own thread, so an item's result is bitwise the one of :func:`calibrate_stable`
    alone. Only the refinement programs of different items run at once: every other step
    (host work, the unconstrained fit and any other JAX call) runs while holding ``host``,
    which a thread gives up only inside a refinement (two threads calling other JAX programs
    at once stalled XLA:CPU, not diagnosed further). The first call of each :func:`_key` runs
    alone (one compilation; the other threads with that key wait for it); the calls' work is
    recorded for the statistics."""

    def __init__(self):
        self.host = threading.Lock()
        self.lock = threading.Lock()
        self.ready: dict[tuple, threading.Event] = {}
        self.calls: list[tuple[int, int, float]] = []  # (outer iterations, inner steps, s)

    def __call__(self, st, args) -> ALResult:
        key = _key(st, args)
        self.host.release()
        try:
            return self._run(st, args, key)
        finally:
            self.host.acquire()

    def _run(self, st, args, key) -> ALResult:
        with self.lock:
            ready = self.ready.get(key)
            first = ready is None
            if first:
                ready = self.ready[key] = threading.Event()
        if not first:
            ready.wait()
        t0 = time.perf_counter()
        try:
            out = _programs.call(f"stable refine {st!r}", _refine.jitted_refine(st), *args)
            out = jax.tree_util.tree_map(np.asarray, out)
        finally:
            if first:
                ready.set()
        with self.lock:
            self.calls.append((int(out.outer_iterations), int(out.lm_iterations),
                               time.perf_counter() - t0))
        return out


def _run_threaded(n: int, fit_item: Callable[[int], None], workers: int) -> _Direct:
    """``fit_item(i)`` for ``i < n`` in ``workers`` threads (each takes the next item), their
    refinements through one :class:`_Direct` runner."""
    runner = _Direct()
    nxt = iter(range(n))
    lock = threading.Lock()

    def loop() -> None:
        _refine.REFINE_RUNNER.set(runner)
        while True:
            with lock:
                i = next(nxt, None)
            if i is None:
                return
            with runner.host:
                fit_item(i)

    threads = [threading.Thread(target=contextvars.Context().run, args=(loop,), daemon=True,
                                name=f"jaxcal-stable-{k}") for k in range(min(workers, n))]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    return runner


def _run_vmapped(n: int, fit_item: Callable[[int], None], chunk: int,
                 host_threads: int) -> _Scheduler:
    """``fit_item(i)`` for ``i < n``, each in its own thread (``host_threads`` of them on the
    host at once), their refinements gathered by a :class:`_Scheduler` into vmapped batches
    run from this thread."""
    sched = _Scheduler(n, chunk, host_threads)

    def work(i: int) -> None:
        sched.host.acquire()
        try:
            _refine.REFINE_RUNNER.set(sched.submit)
            fit_item(i)
        finally:
            sched.host.release()
            sched.finished()

    threads = [threading.Thread(target=contextvars.Context().run, args=(work, i), daemon=True,
                                name=f"jaxcal-stable-{i}") for i in range(n)]
    for th in threads:
        th.start()
    sched.serve()
    for th in threads:
        th.join()
    return sched


class _Recorder(_Direct):
    """The refinement runner of one thread alone (``"processes"``: each share's items run one
    after the other): the unbatched program, as :func:`refine_stable` itself runs it, each
    call's work recorded.

    With a persistent compilation cache, a process's first call of each :func:`_key` holds
    an exclusive lock on a file of the cache folder named for that key (:func:`_compile_lock`):
    one process compiles a program while the others wait for it and then load it from the
    cache, instead of every process compiling it at once (on a cold start under load, the
    duplicated compilations made ``"processes"`` slower than one thread)."""

    def __init__(self):
        super().__init__()
        self.seen: set[tuple] = set()

    def __call__(self, st, args) -> ALResult:
        key = _key(st, args)
        if key in self.seen:
            return self._run(st, args, key)
        self.seen.add(key)
        with _compile_lock(st, key):
            return self._run(st, args, key)


@contextlib.contextmanager
def _compile_lock(st, key: tuple):
    """An exclusive ``fcntl.flock`` on ``<cache>/stable-refine-<sha1 of st and key>.lock``
    while the block runs (nothing without a persistent cache folder or ``fcntl``)."""
    folder = jax.config.jax_compilation_cache_dir
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        fcntl = None
    if not folder or fcntl is None:
        yield
        return
    import hashlib
    import os

    name = hashlib.sha1(repr((repr(st), key)).encode()).hexdigest()[:20]
    try:
        fd = os.open(os.path.join(folder, f"stable-refine-{name}.lock"),
                     os.O_CREAT | os.O_RDWR, 0o644)
    except OSError:
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def fit_remote(problem, model: LensModel, name: str, unconstrained,
               options: dict) -> tuple[StableItem, list[tuple[int, int, float]]]:
    """``"processes"``: one item's pipeline in a worker process (``("call", ...)`` of
    :class:`jaxcal.batch._worker.Server`): its :class:`StableItem` and its refinements'
    ``(outer iterations, inner steps, seconds)``."""
    runner = _Recorder()
    token = _refine.REFINE_RUNNER.set(runner)
    try:
        item = _fit_one(problem, model, name, unconstrained, options)
    finally:
        _refine.REFINE_RUNNER.reset(token)
    return item, runner.calls


def _worker_pool(shares: int):
    """The ``shares - 1`` worker processes of :mod:`jaxcal.batch.workers` on the cores after
    this process's (those of ``jaxcal batch``'s plain batch with ``host_share``, still alive:
    no start-up), or None."""
    from jaxcal.batch import workers as _workers

    if shares < 2:
        return None
    return _workers._pool(shares - 1, 1)


def _run_processes(n: int, fit_item: Callable[[int], None], remote: Callable[[int], tuple],
                   done: Callable[[int, Any], None], shares: int) -> list:
    """``"processes"``: items ``0 … n-1`` shared out dynamically between this process (its
    own share, one item after the other: ``fit_item(i)``) and the worker processes of
    :func:`_worker_pool` (``remote(i)``: the arguments of :func:`fit_remote`; each worker
    has up to :data:`IN_FLIGHT` items sent ahead, ``done(i, answer)`` on its answer), each
    taking the next item when it has finished one, so slow (repaired) and fast (as fitted)
    items spread by themselves. A worker that fails or dies hands its items back to this
    process. Returns the refinement calls of this process's share."""
    import collections
    from multiprocessing.connection import wait

    queue = collections.deque(range(n))
    lock = threading.Lock()

    def take() -> int | None:
        with lock:
            return queue.popleft() if queue else None

    pool = _worker_pool(shares) if n > 1 else None

    def give_back(items) -> None:
        with lock:
            queue.extendleft(reversed(list(items)))

    def feed(conn) -> None:
        flight: collections.deque = collections.deque()
        failed = False  # an answer that is not an item's (whose own errors are its status)
        try:
            while True:
                while not failed and len(flight) < IN_FLIGHT and (i := take()) is not None:
                    flight.append(i)
                    conn.send(("call", f"{__name__}:fit_remote", remote(i)))
                if not flight:
                    return
                wait([conn])
                msg, i = conn.recv(), flight.popleft()
                if msg[0] == "called":
                    done(i, msg[1])
                else:  # this worker takes no further item; this process fits this one
                    failed = True
                    give_back([i])
        except Exception:  # noqa: BLE001 - the worker died (or an item could not be sent): its
            give_back(flight)  # items go back to this process, the pool is out of step
            from jaxcal.batch import workers as _workers

            _workers._discard(pool)

    feeders = [threading.Thread(target=feed, args=(c,), daemon=True,
                                name=f"jaxcal-stable-feed-{k}")
               for k, c in enumerate(pool.conns if pool is not None else [])]
    for th in feeders:
        th.start()
    runner = _Recorder()
    token = _refine.REFINE_RUNNER.set(runner)
    try:
        while True:
            i = take()
            if i is None:
                for th in feeders:  # a worker's last items, or items handed back
                    th.join()
                i = take()
                if i is None:
                    break
            fit_item(i)
    finally:
        _refine.REFINE_RUNNER.reset(token)
    return runner.calls


def _fit_one(problem, model: LensModel, name: str, unconstrained, options: dict) -> StableItem:
    """:func:`calibrate_stable` on one item, its outcome as a :class:`StableItem` (an error
    is the item's status)."""
    from jaxcal.stability.pipeline import calibrate_stable

    t0 = time.perf_counter()
    try:
        O, Q, size, view_names = _unpack(problem)
        cal = calibrate_stable(O, Q, size, model, view_names=view_names,
                               unconstrained=unconstrained, **options)
        ok = bool(cal.extras.get("stability", {}).get("certified", False))
        why = "" if ok else (cal.extras["stability"].get("fallback_reason")
                             or "not certified on the whole image")
        return StableItem(name, "certified" if ok else "not certified", why, cal, ok,
                          time.perf_counter() - t0)
    except InputError as exc:
        return StableItem(name, "not certified", str(exc), None, False, time.perf_counter() - t0)
    except Exception as exc:  # noqa: BLE001 - one item's failure is that item's status
        return StableItem(name, "failed", f"{type(exc).__name__}: {exc}", None, False,
                          time.perf_counter() - t0)


# ----------------------------------------------------------------------------- entry point


def _check_options(n, execution, chunk_size, host_threads, workers, unconstrained,
                   calibrate_kwargs) -> tuple[str, int, int]:
    """``(execution, chunk_size, workers)`` with their defaults, or an :class:`InputError`
    before anything runs."""
    cpu = jax.default_backend() == "cpu"
    if execution is None:
        execution = "threads" if cpu else "vmap"
    if execution not in EXECUTIONS:
        raise InputError(f"execution: expected one of {EXECUTIONS}, got {execution!r}")
    for label, v in (("chunk_size", chunk_size), ("host_threads", host_threads),
                     ("workers", workers)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer))
                              or v < 1):
            raise InputError(f"{label}: expected a positive integer, got {v!r}")
    if "r_max" in calibrate_kwargs or "fov_deg" in calibrate_kwargs:
        raise InputError("calibrate_stable_batch certifies the whole image: no r_max / fov_deg")
    if unconstrained is not None and len(unconstrained) != n:
        raise InputError(f"unconstrained: expected {n} fits (or None), got "
                         f"{len(unconstrained)}")
    chunk = int(chunk_size) if chunk_size is not None else (CPU_CHUNK if cpu
                                                            else ACCELERATOR_CHUNK)
    return execution, chunk, int(workers) if workers is not None else len(available_cores())


def calibrate_stable_batch(
    problems: Sequence[Any],
    model: str | LensModel = "rational-r",
    *,
    names: Sequence[str] | None = None,
    constraints: str | Sequence[str] | None = None,
    fix: Sequence[str] = ("skew",),
    al_options: ALOptions = ALOptions(),
    lm_options: calib_lm.LMOptions = INNER_OPTIONS,
    fallback: bool = True,
    global_warm_start: bool = False,
    chunk_size: int | None = None,
    host_threads: int = HOST_THREADS,
    execution: str | None = None,
    workers: int | None = None,
    on_done: Callable[[int, StableItem], None] | None = None,
    unconstrained: Sequence[Calibration | None] | None = None,
    **calibrate_kwargs,
) -> StableBatchResult:
    """:func:`jaxcal.stability.pipeline.calibrate_stable` on every item, refinements batched.

    Args:
      problems: items, each ``(object_points, image_points, image_size[, view_names])`` (V_i
        arrays (N_ij, 3) board points, (N_ij, 2) pixels) or a :class:`jaxcal.io.CornerSet`.
      model: shared lens model (a name or :class:`LensModel`; default ``rational-r``).
      names: item names (default ``item 0``, ``item 1``, …).
      constraints, fix, al_options, lm_options, fallback, global_warm_start,
        calibrate_kwargs: as :func:`calibrate_stable`, the same for every item (whole image:
        no ``r_max`` / ``fov_deg``).
      execution: how the items' pipelines and refinements run. ``"threads"`` (default on
        CPU): ``workers`` threads each take the next item and run its pipeline, refinements
        included, through the unbatched program of :func:`refine_stable` (an item's result
        is bitwise that of :func:`calibrate_stable` alone; XLA runs with the GIL released,
        so one thread's refinement overlaps another's host steps). ``"processes"``: the
        items shared out dynamically between this process and ``workers - 1`` worker
        processes (:mod:`jaxcal.batch.workers`, on the cores after this process's: the pool
        ``jaxcal batch`` starts for its plain batch, or a new one), each item's whole
        pipeline in one of them, one item after the other in each (the host steps hold the
        GIL: threads overlap only the refinements, processes everything). ``"vmap"`` (default on
        an accelerator): the refinements of all items gathered into vmapped batches (the
        module docstring). On CPU a vmapped row-step costs more than an unbatched step
        (``docs/stability.md``, "Batched"), and a batch runs as long as its slowest row.
      workers: threads of ``"threads"``, or shares of ``"processes"`` (this process and
        ``workers - 1`` worker processes); default: the cores this process may use.
      chunk_size: ``"vmap"``: most items per vmapped refinement batch (default 16 on CPU,
        256 on an accelerator).
      host_threads: ``"vmap"``: item threads running their host steps at once (≥ 1).
        Default 1: the host steps hold the GIL, and a run with 4 threads (each also calling
        JAX programs: the unconstrained fit) stalled on XLA:CPU (not diagnosed further).
      on_done: called as ``on_done(index, item)`` when an item finishes (from its thread).
      unconstrained: the items' unconstrained fits (step 1 of the pipeline), already computed
        with this ``model``, ``fix`` and ``calibrate_kwargs`` (``jaxcal batch`` passes its
        plain batch's); None entries are refitted by their item. Default: with ``"vmap"``
        all items fitted at once by :func:`jaxcal.batch.calibrate_batch` (the vmapped plain
        fit, equal to :func:`jaxcal.calib.calibrate` per item to the solver's precision)
        when ``calibrate_kwargs`` holds nothing it lacks (robust losses, outlier rejection,
        ``on_bad_view``: each item fits its own); with ``"threads"`` each item fits its own
        in its thread (on CPU the in-process vmapped plain fit of 20 suite cameras took
        longer than their 20 single fits), so each result is bitwise
        :func:`calibrate_stable`'s.

    Returns:
      :class:`StableBatchResult`: items in input order, each with the :class:`Calibration`
      that :func:`calibrate_stable` returns for it (``extras["stability"]`` the same record),
      and the run's statistics.

    Raises:
      InputError: an unknown model, names or ``unconstrained`` of the wrong length, a bad
        ``execution`` / ``workers`` / ``chunk_size`` / ``host_threads`` (before anything
        runs). An item's own errors are its status.
    """
    t_start = time.perf_counter()
    model = as_model(model)
    problems = list(problems)
    names = [f"item {i}" for i in range(len(problems))] if names is None else [str(n)
                                                                              for n in names]
    if len(names) != len(problems):
        raise InputError(f"names: expected {len(problems)} names, got {len(names)}")
    execution, chunk_size, workers = _check_options(
        len(problems), execution, chunk_size, host_threads, workers, unconstrained,
        calibrate_kwargs)
    t_plain = time.perf_counter()
    if unconstrained is None:
        unconstrained = (_plain_fits(problems, model, fix, calibrate_kwargs)
                         if execution == "vmap" else [None] * len(problems))
    unconstrained = list(unconstrained)
    plain_s = time.perf_counter() - t_plain
    results: list[StableItem | None] = [None] * len(problems)

    options = dict(constraints=constraints, fix=fix, al_options=al_options,
                   lm_options=lm_options, fallback=fallback,
                   global_warm_start=global_warm_start, **calibrate_kwargs)

    def fit_item(i: int) -> None:
        """Item ``i``'s pipeline (its refinements through this thread's REFINE_RUNNER)."""
        results[i] = _fit_one(problems[i], model, names[i], unconstrained[i], options)
        if on_done is not None:
            on_done(i, results[i])

    if execution in ("threads", "processes"):
        if execution == "threads":
            calls = _run_threaded(len(problems), fit_item, int(workers)).calls
        else:
            calls = []

            def done(i: int, answer) -> None:
                results[i], remote_calls = answer
                calls.extend(remote_calls)
                if on_done is not None:
                    on_done(i, results[i])

            calls += _run_processes(
                len(problems), fit_item,
                lambda i: (problems[i], model, names[i], unconstrained[i], options), done,
                int(workers))
        steps = [c[1] for c in calls]
        run_stats = {"batches": [], "refinements": len(calls),
                     "paid_item_steps": int(sum(steps)), "useful_item_steps": int(sum(steps)),
                     "refine_s": float(sum(c[2] for c in calls))}
    else:
        sched = _run_vmapped(len(problems), fit_item, int(chunk_size), int(host_threads))
        run_stats = {"batches": sched.batches,
                     "refinements": int(sum(b["items"] for b in sched.batches)),
                     "paid_item_steps": int(sched.paid), "useful_item_steps": int(sched.useful),
                     "refine_s": sched.refine_s}
    elapsed = time.perf_counter() - t_start
    items = tuple(r for r in results if r is not None)
    n_cert = sum(it.certified for it in items)
    stats = {
        "n_items": len(problems),
        "n_certified": int(n_cert),
        "time_s": elapsed,
        "certified_per_s": n_cert / elapsed if elapsed > 0 else float("inf"),
        "execution": execution,
        "workers": int(host_threads) if execution == "vmap" else int(workers),
        "chunk_size": int(chunk_size),
        **run_stats,
        "plain_s": plain_s,
        "host_s": (elapsed - plain_s - run_stats["refine_s"] if execution == "vmap"
                   else sum(it.time_s for it in items) - run_stats["refine_s"]),
        **_phases(items),
    }
    return StableBatchResult(model, items, stats)
