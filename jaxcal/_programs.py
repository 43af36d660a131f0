"""Compiled programs kept across processes, for fast command starts.

A command-line run calls each of its programs once. With JAX's persistent compilation cache
warm, what is left of its start-up is tracing the Python function, lowering it to StableHLO
and looking the result up in the cache — for the calibration's Levenberg–Marquardt loop most
of a second of CPU, every process. :func:`call` keeps the compiled executable itself instead
(``jax.experimental.serialize_executable``: XLA's serialised executable with its argument and
result tree structures) in the cache folder, keyed by a name, the arguments' tree structure,
shapes, dtypes and weak types, and a fingerprint of the code and the machine
(:func:`_fingerprint`). A later process loads it in milliseconds and runs it: no tracing, no
lowering, no compilation, and the same machine code, so the same results bit for bit as the
jitted function.

Off until :func:`enable` (``jaxcal.enable_compilation_cache(..., exported_programs=True)``,
which the ``jaxcal`` command uses): a library caller that calibrates many times in one process
is better served by the jitted functions themselves, traced once and kept in memory. Any
failure to read or write a stored program (a read-only or corrupt cache, a program that cannot
be serialised: host callbacks, effects, hoisted constants) falls back to compiling it in this
process (or to the jitted function): the result is the same, only slower to start. Only a
fresh compilation is stored (:func:`_compile`): a program that JAX's persistent compilation
cache already holds (from an earlier source version) is taken from that cache each time.

A stored executable is machine code: it is used only by the same jaxcal source, JAX and jaxlib
versions, backend and device kind, XLA flags and CPU features that wrote it, and it is loaded
with :mod:`pickle`, so the cache folder must be the user's own (as JAX's persistent
compilation cache must).
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import re
import shutil
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

_state: dict[str, Any] = {"dir": None}
_loaded: dict[Path, Any] = {}

STALE_S = 86400.0  # folders of other source versions unused for a day are removed
SUFFIX = ".jaxexe"
FORMAT = 1  # layout of a stored file: {"format", "in_tree", "out_tree", "payload", "lapack"}


def enable(folder: str | os.PathLike) -> Path:
    """Store and reuse compiled programs in ``folder``: one sub-folder per code and machine
    version (:func:`_fingerprint`), created on first use; returns ``folder``."""
    path = Path(folder)
    _state["dir"] = path
    return path


def disable() -> None:
    _state["dir"] = None


def enabled() -> bool:
    return _state["dir"] is not None


def _version_folder(root: Path) -> Path:
    """``root/<fingerprint>``, created; sibling folders of other versions that have not been
    used for :data:`STALE_S` are removed (an upgrade leaves no dead programs behind)."""
    here = root / _fingerprint()[:20]
    if not here.is_dir():
        here.mkdir(parents=True, exist_ok=True)
        now = time.time()
        for other in root.iterdir():
            if other != here and other.is_dir() and now - other.stat().st_mtime > STALE_S:
                shutil.rmtree(other, ignore_errors=True)
    return here


def _cpu_flags() -> str:
    """The CPU's feature flags (``/proc/cpuinfo``; the machine name elsewhere): XLA:CPU
    compiles for the host's instruction set."""
    import platform

    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine() + platform.processor()


@functools.cache
def _fingerprint() -> str:
    """Hash of jaxcal's source, JAX's and jaxlib's versions, the backend and its devices, the
    XLA flags, float64 and the CPU's features: a stored program is used only by the code and
    the machine that wrote it."""
    import jaxlib

    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(p.read_bytes())
    dev = jax.devices()[0]
    h.update(f"{jax.__version__} {jaxlib.__version__} {jax.default_backend()} "
             f"{dev.device_kind} {dev.client.platform_version} {len(jax.devices())} "
             f"{os.environ.get('XLA_FLAGS', '')} {jax.config.jax_enable_x64} "
             f"{sys.version_info[:2]} {FORMAT}".encode())
    h.update(_cpu_flags().encode())
    return h.hexdigest()


def _signature(args: tuple) -> str:
    leaves, tree = jax.tree_util.tree_flatten(args)
    parts = [str(tree)]
    for x in leaves:
        a = np.asarray(x) if not hasattr(x, "dtype") else x
        weak = isinstance(x, int | float | bool)
        parts.append(f"{tuple(np.shape(a))}:{a.dtype}{'w' if weak else ''}")
    return ";".join(parts)


_lapack_lock = threading.Lock()


def _init_lapack() -> None:
    """:func:`_init_lapack_once` (the prefetching thread and the main thread may both come)."""
    with _lapack_lock:
        _init_lapack_once()


@functools.cache
def _init_lapack_once() -> None:
    """Make jaxlib's LAPACK kernels callable before a loaded executable calls them.

    jaxlib takes LAPACK's function pointers from SciPy's Cython modules
    ``scipy.linalg.cython_blas`` and ``cython_lapack`` when it first lowers a linear-algebra
    operation; a loaded executable is not lowered, so this does it, through jaxlib's own
    initialisation and the ordinary import system (which imports ``scipy.linalg``, with its
    module locks: another thread importing SciPy meanwhile waits for a complete module).
    docs/startup.md says why the cheaper loading of the two modules by file name is not used.
    """
    from jax._src.lib import lapack

    lapack._lapack.initialize()


def _load(path: Path) -> Any:
    """The :class:`jax.stages.Compiled` stored in ``path`` (its ``in_tree`` checked against the
    arguments by :func:`call`), or ``None`` when the file is of another layout."""
    from jax.experimental import serialize_executable

    stored = pickle.loads(path.read_bytes())
    if not isinstance(stored, dict) or stored.get("format") != FORMAT:
        return None
    if stored["lapack"]:
        _init_lapack()
    return serialize_executable.deserialize_and_load(stored["payload"], stored["in_tree"],
                                                     stored["out_tree"])


def _index_path(folder: Path, tag: str) -> Path:
    return folder / (re.sub(r"[^A-Za-z0-9_.-]+", "_", tag)[:80] + ".uses")


def prefetch(folder: str | os.PathLike, tag: str) -> None:
    """Start loading, in a background thread, the programs that the last process with this
    ``tag`` (e.g. ``"calibrate opencv5"``) called through :func:`call` with ``folder``
    enabled; :func:`call` then waits for a program still loading instead of loading it again.

    XLA loads a stored executable (rebuilding its HLO module, linking its kernels) with the
    GIL released, so on a machine with two cores or more the loading overlaps the command's
    Python imports and host work. Only reads: nothing is created, and a wrong guess costs
    CPU, never a result (:func:`call` checks each program's key and arguments). The list is a
    file ``<tag>.uses`` beside the programs, written by :func:`call` when a process calls a
    program that the list lacks. The thread is not a daemon: a process ending early (a user
    error) waits for it rather than stopping XLA mid-load.
    """
    if _state.get("prefetch") is not None:  # a second command in this process: its own list
        _state.update(tag=tag, listed=None, used=[])
        return
    ready = threading.Event()
    _state.update(tag=tag, ready=ready, events={}, listed=None)
    thread = threading.Thread(target=_prefetch_run, args=(Path(folder), tag, ready),
                              name="jaxcal-prefetch")
    _state["prefetch"] = thread
    thread.start()


def _prefetch_run(root: Path, tag: str, ready: threading.Event) -> None:
    try:
        here = root / _fingerprint()[:20]
        try:
            names = _index_path(here, tag).read_text(encoding="utf-8").split()
        except OSError:
            names = []
        _state["listed"] = names
        events = {here / n: threading.Event() for n in names}
        _state["events"] = events
    except Exception:  # noqa: BLE001 - no prefetch: call() loads what it needs itself
        return
    finally:
        ready.set()
    for path, done in events.items():
        try:
            compiled = _load(path)
            if compiled is not None:
                _loaded.setdefault(path, compiled)
        except Exception:  # noqa: BLE001 - call() loads (or writes again) this one itself
            pass
        finally:
            done.set()


def _wait_prefetched(path: Path) -> None:
    """Wait until the prefetching thread (if any) is done with ``path``."""
    ready = _state.get("ready")
    if ready is None:
        return
    ready.wait()
    done = _state["events"].get(path)
    if done is not None:
        done.wait()


def _note_use(path: Path) -> None:
    """Add ``path`` to this process's programs; rewrite the tag's list when it lacked it."""
    used = _state.setdefault("used", [])
    if path.name not in used:
        used.append(path.name)
    tag, listed = _state.get("tag"), _state.get("listed")
    if tag is None or (listed is not None and path.name in listed):
        return
    index = _index_path(path.parent, tag)
    tmp = index.with_name(f".{index.name}.{os.getpid()}.tmp")
    tmp.write_text("\n".join(used) + "\n", encoding="utf-8")
    os.replace(tmp, index)
    _state["listed"] = list(used)


_listener_lock = threading.Lock()
_hits = threading.local()  # per thread: a program may compile in a thread of its own


def _count_hits(event: str, **_: Any) -> None:
    if event == "/jax/compilation_cache/cache_hits":  # recorded by the compiling thread
        _hits.n = getattr(_hits, "n", 0) + 1


def _emitter_nice() -> int:
    try:
        return max(0, min(19, int(os.environ.get("JAXCAL_COMPILE_NICE", "10"))))
    except ValueError:
        return 10


EMITTER_NICE = _emitter_nice()
"""How much lower the scheduling priority of XLA:CPU's compiling thread is made than that of
its code-generation threads (:func:`_yield_to_codegen`; ``$JAXCAL_COMPILE_NICE``, default
10: a tenth of the CPU share against a thread of normal priority, which kept as few MLIR
contexts as 19 did; 0: unchanged)."""

_yielded: list[bool] = []


def _thread_ids() -> set[int]:
    """Ids of this process's threads (``/proc/self/task``; empty where there is none)."""
    try:
        return {int(tid) for tid in os.listdir("/proc/self/task")}
    except (OSError, ValueError):
        return set()


def _cpu_group(pid: str) -> tuple[str, ...]:
    """What the kernel shares CPU time by for process ``pid``: its ``cpu`` control group and,
    when the kernel groups a session's processes (``sched_autogroup_enabled``), its
    autogroup."""
    with open(f"/proc/{pid}/cgroup", encoding="ascii", errors="replace") as f:
        lines = f.read().splitlines()
    cpu = [ln.split(":", 2)[2] for ln in lines
           if "cpu" in ln.split(":", 2)[1].split(",") or ln.startswith("0::")]
    group = tuple(cpu[:1])
    try:
        with open("/proc/sys/kernel/sched_autogroup_enabled", encoding="ascii") as f:
            autogroup = f.read().strip() == "1"
    except OSError:
        autogroup = False
    if autogroup:
        with open(f"/proc/{pid}/autogroup", encoding="ascii", errors="replace") as f:
            group += (f.read().split()[0],)
    return group


def _others_running() -> bool:
    """Whether another process of this one's CPU group (:func:`_cpu_group`) is running or
    runnable now (its main thread's state in ``/proc/<pid>/stat``; a few milliseconds).
    True when it cannot be told."""
    try:
        mine = _cpu_group("self")
        me = os.getpid()
        for name in os.listdir("/proc"):
            if not name.isdigit() or int(name) == me:
                continue
            try:
                with open(f"/proc/{name}/stat", encoding="ascii", errors="replace") as f:
                    state = f.read().rsplit(")", 1)[1].split()[0]
                if state == "R" and _cpu_group(name) == mine:
                    return True
            except (OSError, IndexError):
                continue  # ended meanwhile, or not readable
    except (OSError, IndexError):
        return True
    return False


def _yield_to_codegen() -> None:
    """Lower the scheduling priority (``nice``) of XLA's own threads, once per process,
    before its first compilation of a program, leaving XLA:CPU's code-generation threads as
    they are, so that those run first: the compile's peak memory drops by about 200 MB, its
    code and so the results are the same.

    XLA:CPU's compiling thread emits each fusion of the program as an MLIR module and hands
    it to a pool of code-generation threads (as many as cores), each fusion with an MLIR
    context of its own (all dialects loaded, rewrite patterns frozen: ~2.5 MB) that is kept
    until the whole program is compiled. Emitting is several times cheaper than compiling
    a fusion, so at equal priority the compiling thread runs far ahead: on two cores about
    half of the fit's ~200 fusions were waiting at once, with as many contexts (~240 MB).
    With the emitting thread at a lower priority it runs only when a code-generation thread
    is idle, and few contexts exist at a time. The kernels are still compiled one by one and
    sorted by name before linking, so the executable does not depend on the order.

    The code-generation pool is made by the first compilation of the process, and its
    threads take the priority of the thread that makes them, so a tiny probe program is
    compiled first (not written to the persistent cache): the threads it creates are that
    pool, and every thread that existed before it, other than Python's own, is XLA's
    client's (the compiling threads among them) and gets the lower priority. When the probe
    creates no thread (the pool existed: something compiled earlier in the process),
    nothing is changed.

    A lowered priority cannot be raised again (without privileges), and against *other*
    busy processes of the same CPU group (:func:`_cpu_group`: another test worker, a build)
    the compiling thread would then get a tenth of their share: with one busy process
    beside it the empty-cache command took 80 s instead of 46 s. So nothing is changed
    either when another process of the group is running (:func:`_others_running`): only
    the memory is then higher. Linux only (``/proc``); anything that fails leaves the
    priorities as they are."""
    if _yielded or not EMITTER_NICE or not hasattr(os, "setpriority"):
        return
    _yielded.append(True)
    try:
        if _others_running():
            return
        import jax.numpy as jnp

        python_threads = {t.native_id for t in threading.enumerate()}
        before = _thread_ids()
        if not before:
            return
        min_time = jax.config.jax_persistent_cache_min_compile_time_secs
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1e9)
        try:
            jax.jit(lambda x: jnp.sin(x) * x + 1.0).lower(np.zeros(3)).compile()
        finally:
            jax.config.update("jax_persistent_cache_min_compile_time_secs", min_time)
        if not _thread_ids() - before:
            return
        for tid in before - python_threads:
            nice = min(19, os.getpriority(os.PRIO_PROCESS, tid) + EMITTER_NICE)
            os.setpriority(os.PRIO_PROCESS, tid, nice)
    except Exception:  # noqa: BLE001 - priorities unchanged: only the peak memory is higher
        pass


@functools.cache
def _malloc_trim() -> Callable[[int], int] | None:
    """glibc's ``malloc_trim`` (None with another C library)."""
    import ctypes

    try:
        return ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):
        return None


def _release_freed() -> None:
    """Give the memory that a compilation freed back to the system (``malloc_trim``).

    XLA's compiler frees most of its working memory when a program is compiled, but
    ``malloc`` keeps the freed pages (spread through its heaps, so few can be returned at
    their tops) for later allocations: the next program's tracing and compilation would
    then start from the first one's high-water mark. About a millisecond."""
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


def _compile(fn: Callable, args: tuple) -> tuple[Any, bool]:
    """``fn.lower(*args).compile()`` and whether it was compiled here (no hit of JAX's
    persistent compilation cache seen, ``jax.monitoring``): an executable that the persistent
    cache loaded runs, but serialised again it lacks some of its kernels (a later load fails
    with ``Function ... not found``), so only a fresh compilation is stored. A hit (the same
    program compiled by an earlier source version) keeps the lowering path, as fast as the
    cache allows, for that program."""
    import jax.monitoring

    lowered = fn.lower(*args)
    _yield_to_codegen()
    before = getattr(_hits, "n", 0)
    with _listener_lock:
        jax.monitoring.register_event_listener(_count_hits)
    try:
        compiled = lowered.compile()
    finally:
        with _listener_lock:
            jax.monitoring.unregister_event_listener(_count_hits)
    return compiled, getattr(_hits, "n", 0) == before


def _store(path: Path, compiled: Any) -> None:
    """Write ``compiled`` to ``path`` (through a temporary file: a reader never sees half of
    it), unless it cannot be reloaded faithfully (host callbacks or effects)."""
    from jax.experimental import serialize_executable

    unloaded = getattr(compiled._executable, "_unloaded_executable", None)
    if unloaded is None or unloaded.host_callbacks or unloaded.keepalive or \
            unloaded.ordered_effects or unloaded.unordered_effects:
        return
    payload, in_tree, out_tree = serialize_executable.serialize(compiled)
    text = compiled.as_text() or ""
    data = pickle.dumps({"format": FORMAT, "in_tree": in_tree, "out_tree": out_tree,
                         "payload": payload, "lapack": "lapack_" in text},
                        protocol=pickle.HIGHEST_PROTOCOL)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _program_path(folder: Path, name: str, args: tuple) -> Path:
    """The stored program's file: ``name`` and the arguments' :func:`_signature`, in the
    folder of this code and machine version."""
    key = hashlib.sha256(f"{name}|{_signature(args)}".encode()).hexdigest()
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", name)[:60]
    return _version_folder(folder) / f"{stem}-{key[:24]}{SUFFIX}"


def call(name: str, fn: Callable, *args: Any) -> Any:
    """``fn(*args)`` through a stored compiled program when enabled (see the module docstring).

    Args:
      name: what the program is (with its static configuration, e.g. the lens model's repr).
      fn: the jitted function (``jax.jit``; its ``lower`` is used).
      args: its arguments (arrays, Python scalars, and pytrees of them), positional (the
        result's tree structure is stored with the program).
    """
    folder = _state["dir"]
    if folder is None:
        return fn(*args)
    try:
        path = _program_path(folder, name, args)
        _wait_prefetched(path)
        compiled = _loaded.get(path)
        in_tree = jax.tree_util.tree_structure((args, {}))
        if compiled is not None and compiled.in_tree != in_tree:
            compiled = None  # the same key for other arguments' structure: not this program
        if compiled is None and path.exists():
            try:
                compiled = _load(path)
            except Exception:  # noqa: BLE001 - a corrupt or foreign file: written again below
                compiled = None
            if compiled is None or compiled.in_tree != in_tree:
                compiled = None
                path.unlink(missing_ok=True)
        if compiled is None:
            compiled, fresh = _compile(fn, args)
            try:
                if fresh:
                    _store(path, compiled)
            except Exception:  # noqa: BLE001 - not storable (or a read-only cache): run it
                pass
            _release_freed()
        _loaded[path] = compiled
        try:
            _note_use(path)
        except OSError:  # a read-only cache: no list, no prefetch next time
            pass
    except Exception:  # noqa: BLE001 - any storage problem: the plain jitted call
        return fn(*args)
    return compiled(*args)
