"""Output folders that are never half-written: staged, then swapped in by renaming folders.

:func:`staged_output` is the one way a command writes its ``--out`` folder ``OUT``:

1. the command writes everything into a fresh staging folder ``.OUT.new-<pid>-<token>`` next to
   ``OUT`` (same file system);
2. the entries of an existing ``OUT`` that the staging folder does not hold are carried over
   (hard links where the file system allows, else copies), except the names in ``drop``: the
   products of an earlier run of the command that this run replaces as a set;
3. the swap: ``OUT`` → ``.OUT.old-<pid>-<token>``, staging → ``OUT`` (two renames), then the old
   folder is removed. SIGINT and SIGTERM are held back during the two renames and delivered
   right after, so an interruption leaves ``OUT`` either as it was or as the complete new
   folder.

Only a process killed outright (SIGKILL, a crash, power loss) between the two renames can leave
``OUT`` missing; the next :func:`staged_output` or :func:`recover` of that folder (every
command that writes it starts with one) puts the old folder back, and removes the staging and
old folders of dead processes (the ``<pid>`` in their names tells whose they are: a folder of a
live process is left alone). While the block runs, SIGTERM raises ``SystemExit(143)`` (where it
had its default action) so that, as on Ctrl-C (``KeyboardInterrupt``), the staging folder is
removed on the way out; an ``atexit`` hook removes any that is still there at exit.

:func:`replace_file` and :func:`append_line` are the per-file counterparts for a folder written
in place (``jaxcal batch --resume``): a file is written under a temporary name
``.NAME.tmp-<pid>-<token>`` and renamed over ``NAME``; a line is appended, flushed and
``fsync``-ed. :func:`remove_stray_files` removes the temporary files of dead processes.

Concurrent runs into one ``OUT`` are not supported: each swap is whole, the last one wins.
The layout is described in ``docs/cli.md`` ("Writing `--out`").
"""

from __future__ import annotations

import atexit
import contextlib
import os
import re
import secrets
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from jaxcal._errors import InputError

PAUSE_IN_SWAP_ENV = "JAXCAL_TEST_PAUSE_IN_SWAP"
"""Test hook: seconds to sleep between the two renames of the swap (the window an interruption
must not break); unset in normal use."""

_KINDS = ("new", "old")
_LIVE: set[Path] = set()  # this process's staging folders and temporary files, removed at exit


def _token() -> str:
    return f"{os.getpid()}-{secrets.token_hex(4)}"


def _pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (this process counts as dead for entries it does not own:
    its pid was reused)."""
    if pid == os.getpid():
        return False
    if os.name != "posix":  # os.kill would end the process there: assume it lives
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM recorded instead of handled inside the block, re-raised after it.

    Python runs signal handlers in the main thread between bytecodes, so replacing the handlers
    for the block is enough (blocking the signal mask would not be: JAX's threads would still
    take them). Off the main thread, a no-op.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    saved = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(sig)
        if handler in (signal.SIG_IGN, None):
            continue
        saved[sig] = signal.signal(sig, lambda s, _frame: pending.append(s))
    try:
        yield
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
        for sig in dict.fromkeys(pending):
            signal.raise_signal(sig)


def _exit_on_sigterm(sig: int, _frame) -> None:
    raise SystemExit(128 + sig)


@contextlib.contextmanager
def sigterm_exits() -> Iterator[None]:
    """SIGTERM raises ``SystemExit(143)`` in the block (when it had its default action: killed
    at once), so that ``finally`` clauses run as on Ctrl-C; the previous handler is restored
    after. Off the main thread, a no-op."""
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    ):
        yield
        return
    previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _rmtree(path: Path) -> None:
    if path.is_symlink() or path.is_file():
        path.unlink(missing_ok=True)
    elif path.exists():
        shutil.rmtree(path, ignore_errors=True)
    _LIVE.discard(path)


@atexit.register
def _remove_live() -> None:
    for path in list(_LIVE):
        _rmtree(path)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - a platform without directory descriptors
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


def _syncfs(root: Path, dev: int) -> bool:
    """Linux ``syncfs(2)`` of the file system holding ``root`` (device ``dev``): every file on
    it on disk, in one call (the guarantee of an ``fsync`` of each file and folder, which costs
    a disk flush each: hundreds of them for a batch's output). False where it is not
    available."""
    import ctypes
    import sys

    if not sys.platform.startswith("linux"):
        return False
    try:
        fn = ctypes.CDLL(None, use_errno=True).syncfs
        fd = os.open(root, os.O_RDONLY)
    except (OSError, AttributeError):
        return False
    try:
        return os.fstat(fd).st_dev == dev and fn(fd) == 0
    finally:
        os.close(fd)


def _fsync_tree(root: Path) -> None:
    """Every file under ``root`` on disk before the folder is renamed into place: one
    ``syncfs`` when the whole tree is on one file system (Linux), else each file and folder."""
    dev = os.stat(root).st_dev
    if all(os.stat(folder).st_dev == dev for folder, _d, _f in os.walk(root)) and \
            _syncfs(root, dev):
        return
    for folder, _dirs, files in os.walk(root):
        for f in files:
            p = Path(folder, f)
            if not p.is_symlink():
                _fsync_file(p)
        _fsync_dir(Path(folder))


def _out_path(out_dir: str | os.PathLike) -> Path:
    """``out_dir`` as an absolute path with its symbolic links resolved (a link to a folder
    gets the folder swapped, the link kept); refused when it is a file or holds the current
    folder (renaming that would pull the folder out from under the shell)."""
    out = Path(os.path.realpath(os.fspath(out_dir)))
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(20, "exists and is not a folder", str(out_dir))
    cwd = Path.cwd().resolve()
    if out == cwd or out in cwd.parents:
        raise InputError(
            f"--out {os.fspath(out_dir)}: the output folder is replaced as a whole, so it cannot "
            "be the current folder or one that holds it; name a sub-folder"
        )
    return out


def _leftovers(out: Path) -> list[tuple[str, Path]]:
    """(kind, path) of the staging (``new``) and ``old`` folders of dead processes for ``out``."""
    parent = out.parent
    if not parent.is_dir():
        return []
    pattern = re.compile(rf"^\.{re.escape(out.name)}\.({'|'.join(_KINDS)})-(\d+)-[0-9a-f]+$")
    found = []
    for entry in sorted(parent.iterdir()):
        m = pattern.match(entry.name)
        if m and entry not in _LIVE and not _pid_alive(int(m.group(2))):
            found.append((m.group(1), entry))
    return found


def recover(out_dir: str | os.PathLike) -> list[str]:
    """Undo what an interrupted run left next to ``out_dir``; returns what it did, in words.

    If ``out_dir`` is missing and an ``old`` folder of a dead process exists (killed between the
    two renames of the swap), the old folder is renamed back to ``out_dir`` (the most recent
    one, if several). Every other ``new``/``old`` folder of a dead process is removed. Folders
    of live processes are left alone.
    """
    out = Path(os.path.realpath(os.fspath(out_dir)))
    done = []
    with _signals_held():
        found = _leftovers(out)
        olds = sorted((p for kind, p in found if kind == "old"), key=lambda p: p.stat().st_mtime)
        if olds and not (out.exists() or out.is_symlink()):
            os.rename(olds[-1], out)
            _fsync_dir(out.parent)
            done.append(f"restored {out} from an interrupted swap ({olds[-1].name})")
            found = [(k, p) for k, p in found if p != olds[-1]]
        for _kind, path in found:
            _rmtree(path)
            done.append(f"removed {path.name} (left by an interrupted run)")
    return done


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _carry_over(out: Path, new: Path, drop: set[str]) -> None:
    """The entries of ``out`` that ``new`` lacks and ``drop`` does not name, into ``new``."""
    if not out.is_dir():
        return
    for entry in sorted(out.iterdir()):
        target = new / entry.name
        if entry.name in drop or target.exists() or target.is_symlink():
            continue
        if entry.is_symlink():
            os.symlink(os.readlink(entry), target)
        elif entry.is_dir():
            shutil.copytree(entry, target, symlinks=True, copy_function=_link_or_copy)
        else:
            _link_or_copy(str(entry), str(target))


def _swap(out: Path, new: Path) -> None:
    """``new`` becomes ``out``: two renames with SIGINT/SIGTERM held, then the old one removed."""
    with _signals_held():
        if not out.exists():
            os.rename(new, out)
            _LIVE.discard(new)
            _fsync_dir(out.parent)
            return
        old = out.with_name(f".{out.name}.old-{_token()}")
        os.rename(out, old)
        try:
            pause = os.environ.get(PAUSE_IN_SWAP_ENV)
            if pause:
                time.sleep(float(pause))
            os.rename(new, out)
        except BaseException:
            os.rename(old, out)
            raise
        _LIVE.discard(new)
        _fsync_dir(out.parent)
        shutil.rmtree(old, ignore_errors=True)


def _staging_folder(out: Path) -> Path:
    new = out.with_name(f".{out.name}.new-{_token()}")
    new.mkdir()
    _LIVE.add(new)
    if out.is_dir():
        shutil.copymode(out, new)
    else:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(new, 0o777 & ~umask)
    return new


def _name_the_output(exc: OSError, new: Path, out: Path) -> None:
    """An error on a staged file names the file's place in ``out``, not the staging folder."""
    for attr in ("filename", "filename2"):
        name = getattr(exc, attr, None)
        if isinstance(name, str) and name.startswith(str(new)):
            setattr(exc, attr, str(out) + name[len(str(new)):])


@contextlib.contextmanager
def staged_output(
    out_dir: str | os.PathLike,
    *,
    drop: Iterable[str] | Callable[[Path], Iterable[str]] = (),
) -> Iterator[Path]:
    """Yield an empty staging folder; when the block succeeds it becomes ``out_dir`` at once.

    If the block raises (or is interrupted: Ctrl-C, SIGTERM), the staging folder is removed and
    ``out_dir`` is left exactly as it was (not even created). On success the entries of an
    existing ``out_dir`` that the staging folder does not hold, and that ``drop`` does not
    name, are carried over; then the folders are swapped (module docstring). Leftovers of
    interrupted runs are recovered first (:func:`recover`).

    Args:
      out_dir: the output folder (created with its parents; a symbolic link to a folder has
        its target replaced).
      drop: names of entries of an existing ``out_dir`` not to carry over: the command's own
        products, which this run replaces as a whole (e.g. ``report`` when it writes none); or
        a function of the folder (recovered first) that returns them, called before the swap.

    Raises:
      NotADirectoryError: ``out_dir`` is a file.
      InputError: ``out_dir`` is the current folder or holds it.
    """
    out = _out_path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    with sigterm_exits():
        recover(out)
        with _signals_held():
            new = _staging_folder(out)
        try:
            try:
                yield new
            except OSError as exc:
                _name_the_output(exc, new, out)
                raise
            _carry_over(out, new, set(drop(out) if callable(drop) else drop))
            _fsync_tree(new)
            _swap(out, new)
        finally:
            with _signals_held():
                _rmtree(new)


def replace_file(
    path: str | os.PathLike, write: Callable[[Path], object], durable: bool = True
) -> None:
    """``write(tmp)`` to a temporary file next to ``path``, ``fsync`` it (when ``durable``),
    rename it to ``path``.

    A reader sees the old file or the whole new one; an interruption removes the temporary
    file (or leaves it to :func:`remove_stray_files` if the process is killed outright).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{_token()}")
    with sigterm_exits():
        _LIVE.add(tmp)
        try:
            write(tmp)
            if durable:
                _fsync_file(tmp)
            os.replace(tmp, path)
            _LIVE.discard(tmp)
        except OSError as exc:
            _name_the_output(exc, tmp, path)
            raise
        finally:
            with _signals_held():
                _rmtree(tmp)


def append_line(fh, text: str, durable: bool = True) -> None:
    """Append ``text`` and a newline to the open text file ``fh``, flushed (and on disk, when
    ``durable``)."""
    fh.write(text + "\n")
    fh.flush()
    if durable:
        os.fsync(fh.fileno())


_TMP_FILE = re.compile(r"^\..+\.tmp-(\d+)-[0-9a-f]+$")


def remove_stray_files(folder: str | os.PathLike) -> int:
    """Remove the temporary files (:func:`replace_file`) of dead processes in ``folder``;
    returns how many."""
    n = 0
    with os.scandir(folder) as it:
        for entry in it:
            m = _TMP_FILE.match(entry.name)
            if m and entry.is_file(follow_symlinks=False) and not _pid_alive(int(m.group(1))):
                Path(entry.path).unlink(missing_ok=True)
                n += 1
    return n


def is_staging_name(name: str) -> bool:
    """Whether ``name`` is a staging, old or temporary entry of this module (for tests and
    tools that list a folder)."""
    return bool(re.match(r"^\..+\.(new|old|tmp)-\d+-[0-9a-f]+$", name))


__all__ = [
    "PAUSE_IN_SWAP_ENV",
    "append_line",
    "is_staging_name",
    "recover",
    "remove_stray_files",
    "replace_file",
    "sigterm_exits",
    "staged_output",
]
