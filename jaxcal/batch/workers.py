"""Local worker processes for batches on a multi-core CPU: one process per core, one device each.

XLA:CPU runs these programs of many small ops best on one core: one device spread over every
core, or several (fake) devices in one process, share an intra-op thread pool and lose much of
the extra cores: two processes pinned to a core each keep their one-process speed, and
worker processes beat several devices in one process (measured in ``docs/batch.md``, "Worker
processes on a multi-core CPU", with ``benchmarks/bench_batch.py``).

:func:`calibrate_in_workers` splits the items over ``n`` worker processes (item ``i`` to worker
``i mod n``, which spreads slow and fast items evenly), in two exchanges:

1. every worker screens its items and returns the largest view and point counts, so that the
   parent can fix one padded size (V, N) for all (the size the single-process call would use);
2. every worker fits its items at that size with the in-process engine and returns its
   :class:`BatchResult`; the parent merges them in input order.

With ``host_share`` (``jaxcal batch``), the caller is one of the ``n`` shares and starts
``n - 1`` workers (:func:`_host_share`: one interpreter and JAX start-up fewer).

Each item is computed by the same traced program as in one process, so the results equal
``workers=1`` to rounding (XLA compiles it for one core in a worker and may order reductions
differently; measured 9e-13 px on fx). Workers are fresh interpreters (``python -m
jaxcal.batch._worker``: JAX does not survive ``fork``, and unlike ``multiprocessing``'s spawn this
does not re-import the caller's ``__main__``), connected by a socket pair. Each pins itself to
one core (``os.sched_setaffinity``, where the platform has it) before JAX starts its CPU client,
uses the parent's persistent compilation cache folder when the parent has one, and stays alive
for later calls with the same count (a pool per count; :func:`shutdown` or the end of the
program stops them). The first call pays each worker's start (an interpreter and JAX) and
compilation (in parallel, one core each, or loaded from the cache; times in ``docs/batch.md``).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from multiprocessing.connection import Connection, wait
from typing import Any

import numpy as np

from jaxcal._errors import InputError

_POOLS: dict[tuple[int, int], _Pool] = {}
_LOCK = threading.Lock()
_FORCED_DEVICES = "--xla_force_host_platform_device_count"


_PINNED: dict[str, Any] = {}  # pin_process: the core, and the cores the process had before


def available_cores() -> list[int]:
    """The CPU cores this process may run on (all of ``os.cpu_count()`` where the platform
    cannot say); while :func:`pin_process` holds it on one core, the cores it had before, so
    that the workers it starts then are pinned to theirs and do not inherit its one core."""
    if _PINNED:
        return sorted(_PINNED["wide"])
    try:
        return sorted(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return list(range(os.cpu_count() or 1))


def _set_threads(cores: set[int]) -> None:
    """Every thread of this process onto ``cores``."""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            os.sched_setaffinity(tid, cores)
        except OSError:  # a thread that ended meanwhile
            pass


@contextlib.contextmanager
def _unpinned() -> Iterator[None]:
    """This process's threads on all the cores it had before :func:`pin_process` while
    compiling: XLA:CPU's code-generation threads then also run on the cores of workers that
    wait (their own compilation done). The executable does not depend on where its kernels
    were compiled, and the threads are pinned again before anything runs."""
    if not _PINNED:
        yield
        return
    _set_threads(_PINNED["wide"])
    try:
        yield
    finally:
        _set_threads({_PINNED["core"]})


def pin_process(core: int) -> Any:
    """Pin every thread of this process (and the threads it starts later) to ``core``; returns
    a function that gives each its former cores back (``None`` where the platform cannot pin).

    ``jaxcal batch`` fits a share of its items itself (:func:`calibrate_in_workers`'s
    ``host_share``) on one core, as a worker does, pinned before JAX starts its CPU client."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    before = {}
    for tid in tids:
        try:
            before[tid] = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, {core})
        except OSError:  # a thread that ended meanwhile
            pass

    _PINNED.update(core=core, wide=set(before.get(os.getpid(), available_cores())))

    def restore() -> None:
        _PINNED.clear()
        try:
            now = [int(t) for t in os.listdir("/proc/self/task")]
        except OSError:
            now = list(before)
        wide = before.get(os.getpid(), set(available_cores()) | {core})
        for tid in now:
            try:
                os.sched_setaffinity(tid, before.get(tid, wide))
            except OSError:
                pass

    return restore


class _Pool:
    """``n`` live worker processes and their pipes; worker ``k`` is pinned to the
    ``first + k``-th available core (modulo their number)."""

    def __init__(self, n: int, first: int = 0):
        import jax

        if os.name != "posix":
            raise InputError("workers > 1: worker processes need a POSIX system (Linux, macOS)")
        cores = available_cores()
        pin = len(cores) > 1
        from jaxcal import _programs

        cache_dir = jax.config.jax_compilation_cache_dir or ""
        exported = str(_programs._state["dir"] or "")
        self.shared_cache = bool(cache_dir or exported)  # one compiles, the others load
        env = dict(os.environ)
        # one device per worker, and the caller's import path (jaxcal may come from it)
        flags = env.get("XLA_FLAGS", "").split()
        env["XLA_FLAGS"] = " ".join(f for f in flags if not f.startswith(_FORCED_DEVICES))
        env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
        self.procs: list[subprocess.Popen] = []
        self.conns: list[Connection] = []
        for k in range(n):
            mine, theirs = socket.socketpair()
            core = str(cores[(first + k) % len(cores)]) if pin else "-"
            # a fresh interpreter running jaxcal.batch._worker, not multiprocessing's spawn: the
            # caller's __main__ is not re-imported (no `if __name__ == "__main__"` needed)
            p = subprocess.Popen(
                [sys.executable, "-m", "jaxcal.batch._worker", str(theirs.fileno()), core,
                 cache_dir, exported],
                pass_fds=(theirs.fileno(),),
                stdin=subprocess.DEVNULL,
                env=env,
            )
            theirs.close()
            self.procs.append(p)
            self.conns.append(Connection(mine.detach()))

    def alive(self) -> bool:
        return all(p.poll() is None for p in self.procs)

    def close(self) -> None:
        for c in self.conns:
            try:
                c.send(("stop",))
            except (OSError, ValueError):
                pass
        for p in self.procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for c in self.conns:
            c.close()


def _pool(n: int, first: int = 0) -> _Pool:
    with _LOCK:
        pool = _POOLS.get((n, first))
        if pool is not None and not pool.alive():
            pool.close()
            pool = None
        if pool is None:
            pool = _POOLS[(n, first)] = _Pool(n, first)
        return pool


def start(n: int, host_share: bool = False) -> None:
    """Start the pool of ``n`` workers now (it is otherwise started by the first call that
    needs it): their interpreters and JAX start while the caller does other work. With
    ``host_share``, the pool of a :func:`calibrate_in_workers` call with ``host_share``:
    ``n - 1`` workers, on the cores after the caller's."""
    if host_share and n > 1:
        _pool(n - 1, 1)
    elif n > 1:
        _pool(n)


def worker_pids() -> list[int]:
    """Process ids of the live worker processes (for monitoring)."""
    with _LOCK:
        return [p.pid for pool in _POOLS.values() for p in pool.procs if p.poll() is None]


def shutdown() -> None:
    """Stop every worker process started by :func:`calibrate_in_workers`."""
    with _LOCK:
        for pool in _POOLS.values():
            pool.close()
        _POOLS.clear()


atexit.register(shutdown)


class _RemoteError(Exception):
    """An exception raised in a worker, sent back once every worker has answered."""

    def __init__(self, error: BaseException):
        super().__init__(str(error))
        self.error = error


def _discard(pool: _Pool) -> None:
    with _LOCK:
        for n, p in list(_POOLS.items()):
            if p is pool:
                del _POOLS[n]
        pool.close()


def share_compilation(screened: Sequence[tuple], uncertainty: bool) -> dict[int, list]:
    """Which worker compiles which program of a cold start: ``{worker: [(kind, arg), ...]}``.

    ``screened``: every worker's screening answer (padded size, fitted items, items per
    batch, image sizes). Each worker needs the same programs (Zhang's start, the LM refine and,
    with ``uncertainty``, the projection uncertainty summary of each image size) when their
    batches have the same shape; compiled once each, by the least loaded worker (costs
    :data:`jaxcal.batch.fit.WARM_COST`), they are loaded by the others from the shared cache,
    so the workers compile in parallel instead of each compiling all of them. Empty (each
    worker compiles what it needs) with fewer than two workers with items or batches of
    different sizes."""
    from jaxcal.batch.fit import WARM_COST

    busy = [k for k, a in enumerate(screened) if a[1]]
    if len(busy) < 2 or len({screened[k][2] for k in busy}) != 1:
        return {}
    jobs: list[tuple[str, Any]] = [("refine", None), ("init", None)]
    if uncertainty:
        common = set.intersection(*(set(screened[k][3]) for k in busy))
        jobs += [("uncertainty", size) for size in sorted(common)]
    load = dict.fromkeys(busy, 0.0)
    out: dict[int, list] = {}
    for job in sorted(jobs, key=lambda j: -WARM_COST[j[0]]):
        k = min(busy, key=lambda k: (load[k], k))
        load[k] += WARM_COST[job[0]]
        out.setdefault(k, []).append(job)
    return out


def _gather(pool: _Pool, expect: str, tick: Any = None,
            only: Sequence[int] | None = None) -> list[Any]:
    """One answer of kind ``expect`` from every worker (``only``: from these), forwarding
    progress to ``tick``.

    An error raised in a worker (bad input, say) comes back as :class:`_RemoteError` once every
    worker has answered (the pool is then in step and stays usable); a worker that died takes
    its pool with it."""
    answers: dict[int, Any] = {}
    asked = range(len(pool.conns)) if only is None else list(only)
    index = {id(c): k for k, c in enumerate(pool.conns)}
    errors: list[BaseException] = []
    died = False
    while len(answers) < len(asked):
        pending = [pool.conns[k] for k in asked if k not in answers]
        for c in wait(pending):
            k = index[id(c)]
            try:
                msg = c.recv()
            except (EOFError, OSError):
                errors.append(RuntimeError(f"jaxcal batch worker {k} exited unexpectedly"))
                answers[k], died = None, True
                continue
            if msg[0] == "progress":
                if tick is not None:
                    tick(msg[1])
            elif msg[0] == "error":
                errors.append(msg[1])
                answers[k] = None
            else:
                answers[k] = msg[1:]
    if died:
        _discard(pool)
        raise errors[0]
    if errors:
        raise _RemoteError(errors[0])
    return [answers[k] for k in asked]


class _Sender:
    """Messages to the workers sent in order by a thread of their own: a worker still starting
    (an interpreter and JAX) reads nothing, and a large message would hold the caller in
    ``send`` meanwhile, instead of fitting its own share."""

    def __init__(self, pool: _Pool):
        import queue

        self.pool = pool
        self.queue: queue.Queue = queue.Queue()
        self.thread = threading.Thread(target=self._run, name="jaxcal-batch-send", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while True:
            item = self.queue.get()
            if item is None:
                return
            k, msg = item
            try:
                self.pool.conns[k].send(msg)
            except (OSError, ValueError):
                pass  # the worker died: its receive fails in _gather, which says so

    def put(self, k: int, msg: tuple) -> None:
        self.queue.put((k, msg))

    def close(self, wait: bool = True) -> None:
        self.queue.put(None)
        if wait:
            self.thread.join()


def _ask_here(server: Any, replies: list, msg: tuple, tick: Any = None) -> tuple:
    """``msg`` answered by ``server`` in this process (:class:`jaxcal.batch._worker.Server`):
    its answer, progress forwarded to ``tick``, an error raised."""
    replies.clear()
    server.handle(msg)
    answer: tuple = ()
    for r in replies:
        if r[0] == "progress":
            if tick is not None:
                tick(r[1])
        elif r[0] == "error":
            raise r[1]
        else:
            answer = r[1:]
    replies.clear()
    return answer


def calibrate_in_workers(
    n: int,
    problems: Sequence[Any],
    model: Any,
    names: Sequence[str],
    tie: np.ndarray,
    options: dict[str, Any],
    progress: bool,
    t_start: float,
    host_share: bool = False,
) -> Any:
    """:func:`jaxcal.batch.calibrate_batch` on ``n`` worker processes (module docstring);
    ``tie``: the parameter tie matrix; ``options``: ``max_iter, round_steps, chunk_size,
    padding, config`` and optionally ``pad_to``, ``uncertainty``.

    ``host_share``: ``n`` shares, of which this process fits the first itself and ``n - 1``
    worker processes the others (one interpreter and JAX start-up fewer; :func:`_host_share`)."""
    n = min(n, max(len(problems), 1))
    parts = [list(range(k, len(problems), n)) for k in range(n)]
    if host_share and n > 1:
        return _host_share(n, parts, problems, model, names, tie, options, progress, t_start)
    pool = _pool(n)
    try:
        for c, idx in zip(pool.conns, parts, strict=True):
            c.send(("screen", [problems[i] for i in idx], [names[i] for i in idx],
                    options["padding"], options["chunk_size"]))
        screened = _gather(pool, "screened")
        fitted = [a[1] for a in screened]
        V = max((a[0][0] for a in screened if a[1]), default=1)
        N = max((a[0][1] for a in screened if a[1]), default=1)
        pad_to = options.get("pad_to")
        if pad_to is not None:
            V, N = max(V, pad_to[0]), max(N, pad_to[1])
        kw = _fit_options(options)
        shares = share_compilation(screened, kw["uncertainty"]) if pool.shared_cache else {}
        if shares:
            B = next(a[2] for a in screened if a[1])
            for k, jobs in shares.items():
                pool.conns[k].send(("warm", model, np.asarray(tie), V, N, B, options["config"],
                                    jobs))
            _gather(pool, "warmed", only=sorted(shares))
        from jaxcal.batch.fit import progress_bar

        with progress_bar(len(problems), progress) as tick:
            for c in pool.conns:
                c.send(("fit", model, np.asarray(tie), V, N, kw))
            results = [a[0] for a in _gather(pool, "result", tick)]
    except _RemoteError as exc:
        raise exc.error from None
    except BaseException:
        # interrupted (or a pipe broke) mid-exchange: answers may still be on their way, so
        # this pool is out of step; the next call starts a fresh one
        _discard(pool)
        raise
    return _merge(problems, parts, results, sum(fitted), V, N, n, t_start)


def _fit_options(options: dict[str, Any]) -> dict[str, Any]:
    kw = {k: options[k] for k in ("max_iter", "round_steps", "chunk_size", "config")}
    kw["uncertainty"] = bool(options.get("uncertainty", False))
    return kw


def _raw_size(problem: Any) -> tuple[int, int] | None:
    """Views and most points per view of an unscreened item (a :class:`jaxcal.io.CornerSet`
    or a tuple whose first element holds the views' board points), None where it cannot say:
    bounds of its screened size (screening only drops views and points)."""
    try:
        views = getattr(problem, "object_points", None)
        if views is None:
            views = problem[0]
        return len(views), max(int(np.shape(o)[0]) for o in views)
    except Exception:  # noqa: BLE001 - a malformed item: its worker's screening says so
        return None


def _padded_bound(problems: Sequence[Any], padding: str) -> tuple[int, int] | None:
    """An upper bound of :func:`jaxcal.batch.fit.padded_size` of ``problems`` once screened
    (None: unknown)."""
    from jaxcal.calib.problem import bucket

    sizes = [_raw_size(p) for p in problems]
    if not sizes or any(s is None for s in sizes):
        return None
    V, N = max(s[0] for s in sizes), max(s[1] for s in sizes)
    return (bucket(V), bucket(N)) if padding == "bucket" else (V, N)


def _padded_of(screened: Sequence[tuple], pad_to: tuple[int, int] | None) -> tuple[int, int]:
    """The padded (V, N) of the shares' screening answers (at least ``pad_to``)."""
    V = max((a[0][0] for a in screened if a[1]), default=1)
    N = max((a[0][1] for a in screened if a[1]), default=1)
    if pad_to is not None:
        V, N = max(V, pad_to[0]), max(N, pad_to[1])
    return V, N


def _cold_shares(pool, model, tie, V, N, B, options, screened) -> dict[int, list]:
    """:func:`share_compilation` of a cold start: empty where the workers share no cache, or
    where the stored programs already hold the fit's
    (:func:`jaxcal.batch._engine.programs_stored`)."""
    from jaxcal.batch import _engine
    from jaxcal.batch.fit import _prior_scale

    if not pool.shared_cache or _engine.programs_stored(
            model, ("init", "refine"), tie, V, N, B, _prior_scale(model, options["config"])):
        return {}
    return share_compilation(screened, bool(options.get("uncertainty", False)))


def _host_share(n, parts, problems, model, names, tie, options, progress, t_start):
    """:func:`calibrate_in_workers` with this process fitting share 0 (``host_share``).

    Each worker is sent its items at once, from a thread (:class:`_Sender`: a worker still
    starting reads nothing), screens them and fits them as soon as its JAX is up, while this
    process screens and fits its own share. The padded size (V, N) is that of every share's
    screened items; when the unscreened items of the workers are no larger than this
    process's screened ones (:func:`_padded_bound`) it is known without the workers' answer,
    and when the stored programs hold the fit's programs at that size
    (:func:`jaxcal.batch._engine.programs_stored`) no share waits for another. Otherwise (a
    cold start, or larger items elsewhere) the workers' screening is awaited and a cold
    start's compilation shared out (:func:`share_compilation`), as without ``host_share``.

    Each share runs the same requests (:class:`jaxcal.batch._worker.Server`) on the same
    programs as a worker would, so an item's result is that of :func:`calibrate_in_workers`
    without ``host_share`` when this process runs on one core as the workers do (the caller's
    business: ``jaxcal batch`` pins itself before JAX starts its CPU client)."""
    from jaxcal.batch._worker import Server
    from jaxcal.batch.fit import progress_bar

    padding, chunk, pad_to = options["padding"], options["chunk_size"], options.get("pad_to")
    kw = _fit_options(options)
    tie = np.asarray(tie)
    pool = _pool(n - 1, 1)
    replies: list = []
    here = Server(replies.append)
    sender = _Sender(pool)
    remote = list(range(n - 1))
    early = False
    try:
        for k in remote:
            idx = parts[k + 1]
            sender.put(k, ("screen", [problems[i] for i in idx], [names[i] for i in idx],
                           padding, chunk))
        mine = _ask_here(here, replies, ("screen", [problems[i] for i in parts[0]],
                                         [names[i] for i in parts[0]], padding, chunk))
        V, N = _padded_of([mine], pad_to)
        bounds = [_padded_bound([problems[i] for i in parts[k + 1]], padding) for k in remote]
        # early: (V, N) known from this share alone (the workers' items are no larger), so the
        # workers' screening is not awaited before the programs are compiled or loaded
        early = mine[1] > 0 and all(b is not None and b[0] <= V and b[1] <= N for b in bounds)
        screened: list[Any] = [mine]
        if not early:  # wait for the workers' screening (as calibrate_in_workers does)
            screened += _gather(pool, "screened")
            V, N = _padded_of(screened, pad_to)
        B = next(a[2] for a in screened if a[1]) if any(a[1] for a in screened) else 1
        # early, the workers' batches are taken to be of this share's size (a worker whose
        # batches differ compiles what it lacks)
        shares = _cold_shares(pool, model, tie, V, N, B, options,
                              screened if not early else [mine] * n)
        for k in remote:
            if k + 1 in shares:
                sender.put(k, ("warm", model, tie, V, N, B, options["config"], shares[k + 1]))
        if 0 in shares:
            with _unpinned():
                _ask_here(here, replies, ("warm", model, tie, V, N, B, options["config"],
                                          shares[0]))
        for k in remote:
            sender.put(k, ("fit", model, tie, V, N, kw))
        waits = sorted(k - 1 for k in shares if k > 0)
        if early and waits:  # the programs of the others are needed before this share's fit
            screened += _gather(pool, "screened")
        if waits:
            _gather(pool, "warmed", only=waits)
        with progress_bar(len(problems), progress) as tick:
            result = _ask_here(here, replies, ("fit", model, tie, V, N, kw), tick)[0]
            t_mine = time.perf_counter()
            if early and not waits:
                screened += _gather(pool, "screened")
            results = [result] + [a[0] for a in _gather(pool, "result", tick)]
        if isinstance(result.stats.get("profile"), dict):
            # how long this share waited for the workers' after its own (0: this share
            # finished last)
            result.stats["profile"]["waited_s"] = round(time.perf_counter() - t_mine, 4)
    except _RemoteError as exc:
        sender.close()
        if early:  # the fit requests went out before the screening's answers came back
            _discard(pool)
        raise exc.error from None
    except BaseException:
        sender.close(wait=False)  # the pool is out of step (see calibrate_in_workers)
        _discard(pool)
        raise
    sender.close()
    fitted = sum(a[1] for a in screened)
    return _merge(problems, parts, results, fitted, V, N, n, t_start)


def _merge(problems, parts, results, fitted, V, N, n, t_start):
    """The shares' results merged in input order, with the run's statistics."""
    from jaxcal.batch.fit import finish
    from jaxcal.batch.result import BatchResult

    items: list[Any] = [None] * len(problems)
    for idx, res in zip(parts, results, strict=True):
        for i, it in zip(idx, res.items, strict=True):
            items[i] = it
    steps = np.array([it.iterations for it in items if it.rounds > 0], dtype=np.int64)
    rounds = []
    for k, r in enumerate(results):
        rounds.extend(dict(rd, worker=k) for rd in r.stats["rounds"])
    first = results[0].stats
    stats = {
        "n_items": len(problems),
        "n_fitted": int(fitted),
        "padded": [int(V), int(N)],
        "chunk_size": first["chunk_size"],
        "devices": 1,
        "processes": first["processes"],
        "workers": n,
        "round_steps": first["round_steps"],
        "max_iter": first["max_iter"],
        "rounds": rounds,
        "steps_median": float(np.median(steps)) if steps.size else 0.0,
        "steps_max": int(np.max(steps)) if steps.size else 0,
        "paid_item_steps": int(sum(r.stats["paid_item_steps"] for r in results)),
        "useful_item_steps": int(sum(r.stats["useful_item_steps"] for r in results)),
        "worker_profiles": [r.stats.get("profile") for r in results],
    }
    return finish(BatchResult(results[0].model, tuple(items), stats), t_start)


def worker_count(text: str | int | None) -> int | None:
    """``--workers`` as given: a count, or ``auto`` (one per available core)."""
    if text is None:
        return None
    if isinstance(text, str) and text.strip().lower() == "auto":
        return len(available_cores())
    why = f"--workers: expected a positive integer or 'auto', got {text!r}"
    try:
        n = int(text)
    except (TypeError, ValueError):
        raise InputError(why) from None
    if n < 1:
        raise InputError(why)
    return n

