"""A worker of :mod:`jaxcal.batch.workers`: ``python -m jaxcal.batch._worker FD CORE CACHE
EXPORTED``.

``FD``: the file descriptor of its end of the socket pair; ``CORE``: the CPU core to pin to
(``-``: none); ``CACHE``: the persistent compilation cache folder ('': none); ``EXPORTED``: the
folder of stored exported programs (:mod:`jaxcal._programs`; '': none).
"""

from __future__ import annotations

import os
import signal
import sys
from multiprocessing.connection import Connection
from typing import Any


def _worker_main(conn: Connection, core: int | None, cache_dir: str | None,
                 exported: str | None = None) -> None:
    """A worker's loop: pin, start JAX, then answer ``screen`` / ``fit`` requests until ``stop``."""
    # Ctrl-C in a terminal reaches the whole process group: the parent handles it (and replaces
    # the pool), a worker finishes its request or is stopped by the parent
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})
    import time

    import jaxcal  # noqa: F401  (float64, BLAS threads)
    from jaxcal.batch import _engine, _profile
    from jaxcal.batch.fit import add_uncertainty, fit_prepared, padded_size, warm_programs
    from jaxcal.calib.problem import screen_many

    if cache_dir:
        jaxcal.enable_compilation_cache(cache_dir)
    if exported:
        from jaxcal import _programs

        _programs.enable(exported)
    _profile.listen()
    import gc

    gc.freeze()  # the imported modules stay: later collections need not walk them
    ready_s = _profile.process_age_s()
    prepared: list[Any] = []
    warm: dict[str, Any] = {}
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        kind = msg[0]
        if kind == "stop":
            return
        try:
            if kind == "screen":
                _, problems, names, padding, chunk_size = msg
                prepared = screen_many(problems, names)
                ok = [p for p in prepared if p.status is None]
                B = _engine.local_batch(len(ok), chunk_size or _engine.default_chunk_size(None))
                sizes = sorted({tuple(float(x) for x in p.image_size) for p in ok})
                conn.send(("screened", padded_size(prepared, padding), len(ok), B, sizes))
            elif kind == "warm":
                _, model, tie, V, N, B, config, jobs = msg
                t0 = time.perf_counter()
                warm_programs(model, jobs, tie, V, N, B, config)
                warm = {"warm_s": round(time.perf_counter() - t0, 4),
                        "warm_jobs": [k for k, _ in jobs]}
                conn.send(("warmed",))
            elif kind == "fit":
                _, model, tie, V, N, kw = msg
                kw = dict(kw)
                uncertainty = kw.pop("uncertainty", False)

                def tick(n: int) -> None:
                    conn.send(("progress", int(n)))

                t0, c0 = time.perf_counter(), time.process_time()
                result = fit_prepared(model, prepared, tie, V, N, mesh=None, tick=tick, **kw)
                if uncertainty:
                    add_uncertainty(result)
                result.stats["profile"] = {
                    "ready_s": ready_s, **warm, **_profile.jax_times(),
                    "fit_s": round(time.perf_counter() - t0, 4),
                    "fit_cpu_s": round(time.process_time() - c0, 4),
                    "process_cpu_s": round(time.process_time(), 4)}
                prepared, warm = [], {}
                conn.send(("result", result))
            else:
                conn.send(("error", RuntimeError(f"unknown request {kind!r}")))
        except Exception as exc:  # sent to the parent, which raises it
            prepared = []
            try:
                conn.send(("error", exc))
            except Exception:
                conn.send(("error", RuntimeError(f"{type(exc).__name__}: {exc}")))


if __name__ == "__main__":
    _fd, _core, _cache, _exported = (sys.argv[1:5] + [""])[:4]
    _worker_main(Connection(int(_fd)), None if _core == "-" else int(_core), _cache or None,
                 _exported or None)
