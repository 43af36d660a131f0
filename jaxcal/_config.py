"""Process-wide numerical set-up: float64 in JAX and single-threaded BLAS.

Imported first by ``jaxcal/__init__.py``. Calibration needs float64 throughout, so jaxcal
turns on ``jax_enable_x64`` when it is imported (before any array is created). Small LAPACK
calls (the QR, Cholesky and eigen-decompositions that the solvers make many of) are up to
three orders of magnitude slower with multi-threaded OpenBLAS on small machines, so unless the
user has chosen a thread count (``OPENBLAS_NUM_THREADS`` or ``JAXCAL_BLAS_THREADS``) jaxcal
limits BLAS to one thread with threadpoolctl.

One process defers both (:func:`setup`) until it needs JAX: a ``jaxcal calibrate`` or
``jaxcal demo`` command while a ``jaxcal worker`` serves the cache folder
(:func:`worker_client`), which sends its command line to the worker and imports neither JAX
nor NumPy unless it runs the command itself (:func:`jaxcal.cli.main` calls :func:`setup` then,
before anything else).
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", os.environ.get("JAXCAL_BLAS_THREADS", "1"))
START_ENV = dict(os.environ)
"""The environment as jaxcal found it (importing JAX sets some variables, e.g.
``TF_CPP_MIN_LOG_LEVEL``): what :mod:`jaxcal.cli.worker` compares and passes on."""

_done: list[bool] = []


def setup() -> None:
    """Import JAX with float64 on and limit BLAS's threads (once; at import of jaxcal, except
    in a :func:`worker_client` process)."""
    if _done:
        return
    import jax

    jax.config.update("jax_enable_x64", True)
    _limit_blas_threads()
    _done.append(True)


def _limit_blas_threads() -> None:
    n = os.environ.get("JAXCAL_BLAS_THREADS", os.environ.get("OPENBLAS_NUM_THREADS", "1"))
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl is a core dependency
        return
    threadpool_limits(limits=int(n), user_api="blas")


WORKER_COMMANDS = ("calibrate", "demo")
"""The commands a ``jaxcal worker`` runs (:mod:`jaxcal.cli.worker`)."""


def command_words() -> list[str] | None:
    """The words of this process's ``jaxcal`` command line (``jaxcal WORDS`` as the installed
    script, ``python [options] -m jaxcal WORDS``), ``None`` in any other process."""
    argv = list(getattr(sys, "orig_argv", ()) or ())  # as launched (not a spawned child's)
    i = 1
    while i < len(argv) and argv[i].startswith("-") and argv[i] not in ("-", "-c"):
        if argv[i] == "-m":
            return argv[i + 2:] if argv[i + 1:i + 2] == ["jaxcal"] else None
        i += 2 if argv[i] in ("-X", "-W") else 1
    if i < len(argv) and os.path.basename(argv[i]) == "jaxcal":
        return argv[i + 1:]
    return None


def worker_client() -> bool:
    """Whether this process is a ``jaxcal calibrate|demo`` command that a ``jaxcal worker``
    may serve: the command is one of :data:`WORKER_COMMANDS`, the socket
    ``<cache folder>/worker.sock`` exists, and ``JAXCAL_WORKER`` is not ``0``."""
    words = command_words()
    if not words or os.environ.get("JAXCAL_WORKER", "") == "0":
        return False
    words = [w for w in words if not w.startswith("-")]
    return bool(words) and words[0] in WORKER_COMMANDS and \
        os.path.exists(os.path.join(cache_folder(), "worker.sock"))


CACHE_MAX_BYTES = 4 * 2**30  # JAX persistent cache limit; a finite value also turns its lock on


def cache_folder(path: str | None = None) -> str:
    """The cache folder: ``path``, else ``$JAXCAL_CACHE_DIR``, else ``~/.cache/jaxcal/jax``
    (not created here)."""
    return path or os.environ.get(
        "JAXCAL_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "jaxcal", "jax")
    )


def _mend_access_times(path: str) -> int:
    """Give every entry of JAX's cache folder ``path`` that lacks one an access-time file
    (time 0: evicted first); how many were mended.

    With a size limit, JAX's cache reads the ``<key>-atime`` file of every ``<key>-cache``
    entry before each write and gives up the write, with a warning, when one is missing: a
    single entry left by a process killed between its two files, or written by a process
    without the limit (which keeps no access times), would stop the folder from ever storing
    a program again, and every command would start cold. One directory listing per start
    (about a millisecond for a thousand entries)."""
    try:
        names = {e.name for e in os.scandir(path)}
    except OSError:
        return 0
    mended = 0
    for name in names:
        if name.endswith("-cache") and name[:-6] + "-atime" not in names:
            try:
                with open(os.path.join(path, name[:-6] + "-atime"), "xb") as f:
                    f.write(bytes(8))
                mended += 1
            except OSError:
                pass  # written meanwhile by the process that made the entry, or read-only
    return mended


def enable_compilation_cache(path: str | None = None, exported_programs: bool = False) -> str:
    """Turn on JAX's persistent compilation cache so a second process does not recompile.

    Args:
      path: cache folder; default ``$JAXCAL_CACHE_DIR`` or ``~/.cache/jaxcal/jax``.
      exported_programs: also keep the compiled programs themselves (``jaxcal._programs``,
        in ``<path>/exported``), so a second process neither traces, lowers nor compiles them
        (the command line's fast start; a long-lived process gains nothing from it).

    Returns:
      The folder used.

    Several processes may share the folder (two commands at once, ``jaxcal batch``'s worker
    processes, a test run). JAX writes an entry in place and reads it without a lock unless
    the cache has a size limit, so a process could load another's half-written executable and
    crash; with :data:`CACHE_MAX_BYTES` set, JAX takes a file lock (``filelock``) around every
    read and write and evicts least-recently-used entries beyond the limit.

    A process whose id is in ``$JAXCAL_NO_CACHE_PID`` keeps both caches off (the variable is
    inherited, the id is not, so the processes it starts still use them).
    """
    import jax

    setup()
    path = cache_folder(path)
    if os.environ.get("JAXCAL_NO_CACHE_PID") == str(os.getpid()):
        return path  # this process opted out (the test processes; their subprocesses do not)
    os.makedirs(path, exist_ok=True)
    _mend_access_times(path)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if exported_programs:
        from jaxcal import _programs

        _programs.enable(os.path.join(path, "exported"))
    return path


if not worker_client():
    setup()
