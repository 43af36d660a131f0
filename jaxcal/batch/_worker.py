"""A worker of :mod:`jaxcal.batch.workers`: ``python -m jaxcal.batch._worker FD CORE CACHE
EXPORTED``.

``FD``: the file descriptor of its end of the socket pair; ``CORE``: the CPU core to pin to
(``-``: none); ``CACHE``: the persistent compilation cache folder ('': none); ``EXPORTED``: the
folder of stored exported programs (:mod:`jaxcal._programs`; '': none).

Its requests are answered by a :class:`Server`, which ``jaxcal batch`` also runs in its own
process for the share of the items it fits itself (:func:`jaxcal.batch.workers.calibrate_in_workers`
with ``host_share``): the same code, the same programs, for every share.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any


class Server:
    """The requests of one share of a batch, answered through ``send`` (a worker's socket, or
    a list in the parent for its own share):

    - ``("screen", problems, names, padding, chunk_size)``: screen the items
      (:func:`jaxcal.calib.problem.screen_many`), keep them, answer ``("screened", (V, N),
      fitted items, items per batch, image sizes)``;
    - ``("load", prepared)``: keep items screened by the parent (no answer);
    - ``("warm", model, tie, V, N, B, config, jobs)``: compile or load the programs ``jobs``
      (:func:`jaxcal.batch.fit.warm_programs`), answer ``("warmed",)``;
    - ``("fit", model, tie, V, N, options)``: fit the kept items at (V, N), answer
      ``("progress", n)`` as items finish and ``("result", BatchResult)`` at the end;
    - ``("call", "jaxcal.module:function", args)``: answer ``("called", function(*args))``
      (other work for the same processes: :mod:`jaxcal.stability.batch`).

    An exception is answered ``("error", exc)``."""

    def __init__(self, send: Callable[[tuple], None], ready_s: float | None = None):
        self.send = send
        self.ready_s = ready_s
        self.prepared: list[Any] = []
        self.warm: dict[str, Any] = {}

    def handle(self, msg: tuple) -> None:
        from jaxcal.batch import _engine, _profile
        from jaxcal.batch.fit import add_uncertainty, fit_prepared, padded_size, warm_programs
        from jaxcal.calib.problem import screen_many

        kind = msg[0]
        try:
            if kind == "screen":
                _, problems, names, padding, chunk_size = msg
                self.prepared = screen_many(problems, names)
                ok = [p for p in self.prepared if p.status is None]
                B = _engine.local_batch(len(ok), chunk_size or _engine.default_chunk_size(None))
                sizes = sorted({tuple(float(x) for x in p.image_size) for p in ok})
                self.send(("screened", padded_size(self.prepared, padding), len(ok), B, sizes))
            elif kind == "load":
                self.prepared = list(msg[1])
            elif kind == "warm":
                _, model, tie, V, N, B, config, jobs = msg
                t0 = time.perf_counter()
                warm_programs(model, jobs, tie, V, N, B, config)
                self.warm = {"warm_s": round(time.perf_counter() - t0, 4),
                             "warm_jobs": [k for k, _ in jobs]}
                self.send(("warmed",))
            elif kind == "fit":
                _, model, tie, V, N, kw = msg
                kw = dict(kw)
                uncertainty = kw.pop("uncertainty", False)

                def tick(n: int) -> None:
                    self.send(("progress", int(n)))

                t0, c0 = time.perf_counter(), time.process_time()
                result = fit_prepared(model, self.prepared, tie, V, N, mesh=None, tick=tick,
                                      **kw)
                if uncertainty:
                    add_uncertainty(result)
                result.stats["profile"] = {
                    "ready_s": self.ready_s, **self.warm, **_profile.jax_times(),
                    "fit_s": round(time.perf_counter() - t0, 4),
                    "fit_cpu_s": round(time.process_time() - c0, 4),
                    "process_cpu_s": round(time.process_time(), 4)}
                self.prepared, self.warm = [], {}
                self.send(("result", result))
            elif kind == "call" and str(msg[1]).startswith("jaxcal."):
                # ("call", "jaxcal.module:function", args): answer ("called", function(*args))
                # (jaxcal.stability.batch runs its items' pipelines in the workers this way)
                import importlib

                module, _, name = msg[1].partition(":")
                self.send(("called", getattr(importlib.import_module(module), name)(*msg[2])))
            elif kind == "call":
                _, target, args = msg
                module, _, attr = target.partition(":")
                if not module.startswith("jaxcal."):
                    raise RuntimeError(f"call: not a jaxcal function: {target!r}")
                import importlib

                self.send(("called", getattr(importlib.import_module(module), attr)(*args)))
            else:
                self.send(("error", RuntimeError(f"unknown request {kind!r}")))
        except Exception as exc:  # sent to the parent, which raises it
            self.prepared = []
            try:
                self.send(("error", exc))
            except Exception:
                self.send(("error", RuntimeError(f"{type(exc).__name__}: {exc}")))


def _worker_main(conn: Connection, core: int | None, cache_dir: str | None,
                 exported: str | None = None) -> None:
    """A worker's loop: pin, start JAX, then answer requests (:class:`Server`) until ``stop``."""
    # Ctrl-C in a terminal reaches the whole process group: the parent handles it (and replaces
    # the pool), a worker finishes its request or is stopped by the parent
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})

    import jaxcal  # noqa: F401  (float64, BLAS threads)
    from jaxcal.batch import _profile, fit  # noqa: F401  (the fit's modules, before gc.freeze)
    from jaxcal.calib import problem  # noqa: F401

    if cache_dir:
        jaxcal.enable_compilation_cache(cache_dir)
    if exported:
        from jaxcal import _programs

        _programs.enable(exported)
    _profile.listen()
    import gc

    gc.freeze()  # the imported modules stay: later collections need not walk them
    server = Server(conn.send, _profile.process_age_s())
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg[0] == "stop":
            return
        server.handle(msg)


if __name__ == "__main__":
    _fd, _core, _cache, _exported = (sys.argv[1:5] + [""])[:4]
    _worker_main(Connection(int(_fd)), None if _core == "-" else int(_core), _cache or None,
                 _exported or None)
