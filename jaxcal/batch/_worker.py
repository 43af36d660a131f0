"""A worker of :mod:`jaxcal.batch.workers`: ``python -m jaxcal.batch._worker FD CORE CACHE``.

``FD``: the file descriptor of its end of the socket pair; ``CORE``: the CPU core to pin to
(``-``: none); ``CACHE``: the persistent compilation cache folder ('': none).
"""

from __future__ import annotations

import os
import signal
import sys
from multiprocessing.connection import Connection
from typing import Any


def _worker_main(conn: Connection, core: int | None, cache_dir: str | None) -> None:
    """A worker's loop: pin, start JAX, then answer ``screen`` / ``fit`` requests until ``stop``."""
    # Ctrl-C in a terminal reaches the whole process group: the parent handles it (and replaces
    # the pool), a worker finishes its request or is stopped by the parent
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if core is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})
    import jaxcal  # noqa: F401  (float64, BLAS threads)
    from jaxcal.batch.fit import fit_prepared, padded_size
    from jaxcal.calib.problem import screen_many

    if cache_dir:
        jaxcal.enable_compilation_cache(cache_dir)
    prepared: list[Any] = []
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
                _, problems, names, padding = msg
                prepared = screen_many(problems, names)
                ok = [p for p in prepared if p.status is None]
                conn.send(("screened", padded_size(prepared, padding), len(ok)))
            elif kind == "fit":
                _, model, tie, V, N, kw = msg

                def tick(n: int) -> None:
                    conn.send(("progress", int(n)))

                result = fit_prepared(model, prepared, tie, V, N, mesh=None, tick=tick, **kw)
                prepared = []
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
    _fd, _core, _cache = sys.argv[1:4]
    _worker_main(Connection(int(_fd)), None if _core == "-" else int(_core), _cache or None)
