"""Traced programs kept across processes: ``jax.export``-serialised, for fast command starts.

A command-line run calls each of its programs once. With JAX's persistent compilation cache
warm, what is left of its start-up is tracing and lowering the Python functions — for the
calibration's Levenberg–Marquardt loop most of a second of CPU. :func:`call` keeps the lowered
program instead (``jax.export``: StableHLO, serialised with flatbuffers) in the cache folder,
keyed by a name, the arguments' tree structure, shapes and dtypes, the source of jaxcal, the
versions of JAX and jaxlib and the backend; a later process deserialises it in milliseconds
and runs it, its compiled form coming from the persistent cache.

Off until :func:`enable` (``jaxcal.enable_compilation_cache(..., exported_programs=True)``,
which the ``jaxcal`` command uses): a library caller that calibrates many times in one process
is better served by the jitted functions themselves, traced once and kept in memory. Any
failure to read or write a stored program (a missing ``flatbuffers``, a read-only or corrupt
cache) falls back to the jitted function: the result is the same, only slower to start.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import shutil
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import jax
import numpy as np

_state: dict[str, Any] = {"dir": None}
_loaded: dict[Path, Any] = {}
_registered: set[type] = set()


STALE_S = 86400.0  # folders of other source versions unused for a day are removed


def enable(folder: str | os.PathLike) -> Path:
    """Store and reuse exported programs in ``folder``: one sub-folder per source version
    (:func:`_fingerprint`), created on first use; returns ``folder``."""
    path = Path(folder)
    _state["dir"] = path
    return path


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


def disable() -> None:
    _state["dir"] = None


def enabled() -> bool:
    return _state["dir"] is not None


@functools.cache
def _fingerprint() -> str:
    """Hash of jaxcal's source, JAX's and jaxlib's versions and the backend: a stored program
    is used only by the code that wrote it."""
    import jaxlib

    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(p.read_bytes())
    h.update(f"{jax.__version__} {jaxlib.__version__} {jax.default_backend()}".encode())
    h.update(str(jax.config.jax_enable_x64).encode())
    return h.hexdigest()


def _signature(args: tuple) -> str:
    leaves, tree = jax.tree_util.tree_flatten(args)
    parts = [str(tree)]
    for x in leaves:
        a = np.asarray(x) if not hasattr(x, "dtype") else x
        weak = isinstance(x, int | float | bool)
        parts.append(f"{tuple(np.shape(a))}:{a.dtype}{'w' if weak else ''}")
    return ";".join(parts)


def _register(namedtuples: Iterable[type]) -> None:
    from jax import export

    for nt in namedtuples:
        if nt in _registered:
            continue
        try:
            export.register_namedtuple_serialization(
                nt, serialized_name=f"{nt.__module__}.{nt.__qualname__}")
        except ValueError:  # registered already (e.g. by an earlier import of this module)
            pass
        _registered.add(nt)


def call(name: str, fn: Callable, *args: Any, namedtuples: Iterable[type] = ()) -> Any:
    """``fn(*args)`` through a stored exported program when enabled (see the module docstring).

    Args:
      name: what the program is (with its static configuration, e.g. the lens model's repr).
      fn: the jitted function.
      args: its arguments (arrays, Python scalars, and pytrees of them).
      namedtuples: the NamedTuple types in the arguments and results (registered for
        serialisation).
    """
    folder = _state["dir"]
    if folder is None:
        return fn(*args)
    try:
        from jax import export

        _register(namedtuples)
        key = hashlib.sha256(f"{name}|{_signature(args)}".encode()).hexdigest()
        stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", name)[:60]
        path = _version_folder(folder) / f"{stem}-{key[:24]}.jaxexport"
        exp = _loaded.get(path)
        if exp is None and path.exists():
            try:
                exp = export.deserialize(bytearray(path.read_bytes()))
            except Exception:  # noqa: BLE001 - a corrupt or foreign file: written again below
                path.unlink(missing_ok=True)
        if exp is None:
            exp = export.export(fn)(*args)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            tmp.write_bytes(exp.serialize())
            os.replace(tmp, path)
        _loaded[path] = exp
    except Exception:  # noqa: BLE001 - any storage problem: the plain jitted call
        return fn(*args)
    return exp.call(*args)
