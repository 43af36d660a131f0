"""``jaxcal worker start|stop|status``: an optional long-lived local process that runs
``jaxcal calibrate`` and ``jaxcal demo`` for the command line (off by default).

A ``jaxcal calibrate`` process spends most of its time importing JAX and loading its compiled
programs, not calibrating (docs/startup.md). A worker started once by the user keeps both in
memory: while one runs, ``jaxcal calibrate`` and ``jaxcal demo`` send their command line to it
over a Unix socket (``<cache folder>/worker.sock``, :func:`jaxcal._config.cache_folder`) and
print what it answers; the worker runs exactly the in-process code
(:func:`jaxcal.cli._common.run` on the same parser) with the same stored executables
(:mod:`jaxcal._programs`), so the files it writes are the same bit for bit. Nothing changes
for a user who never starts one; ``JAXCAL_WORKER=0`` ignores a running one.

The command runs in this process instead (the same results, only slower to start) whenever
the worker is absent, its socket is stale (no process answers), it dies during the run, or it
refuses the request. It refuses — and says why on stderr — a request from another user, of
another protocol version, from another Python interpreter, jaxcal folder, JAX or NumPy
version, or with other numerical environment variables (``JAX*``, ``XLA*``, ``OPENBLAS*``,
``OMP*``, ``MKL*``, ``PYTHON*``, ``MPL*``, ...: :data:`ENV_PREFIXES`, as each process found
them: :data:`jaxcal._config.START_ENV`); and when jaxcal's
source files have changed since it started, it refuses and ends (it would run the old code).
Requests are served one at a time, each in the client's working directory.

The socket is created with mode 0600 in the user's cache folder and the peer's user id is
checked (``SO_PEERCRED``, Linux); as for the stored programs, the cache folder must be the
user's own. The worker ends after ``--idle-minutes`` without a request, on
``jaxcal worker stop``, or when its source is stale; its log is ``<cache folder>/worker.log``.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import os
import socket
import struct
import sys
import time
import traceback
import warnings
from pathlib import Path

from jaxcal._config import START_ENV, WORKER_COMMANDS
from jaxcal.cli._common import EXIT_FAILED, EXIT_OK, EXIT_USAGE, say
from jaxcal.cli._worker_client import PROTOCOL, ask, identity, mismatch, recv, send, socket_path

SERVED = WORKER_COMMANDS
"""The commands a worker runs (those whose programs :mod:`jaxcal._programs` stores)."""
READ_TIMEOUT_S = 30.0  # the worker's limit for reading one request
DEFAULT_IDLE_MINUTES = 60.0


def validate_run(message: dict) -> str | None:
    """Why ``message`` is not a well-formed ``run`` request (``None`` when it is)."""
    if message.get("protocol") != PROTOCOL:
        return f"protocol {message.get('protocol')!r} (the worker speaks {PROTOCOL})"
    argv, cwd = message.get("argv"), message.get("cwd")
    if not isinstance(argv, list) or not all(isinstance(a, str) for a in argv):
        return "argv is not a list of strings"
    words = [a for a in argv if not a.startswith("-")]
    if not words or words[0] not in SERVED:
        return f"the worker runs only {', '.join(SERVED)}"
    if not isinstance(cwd, str) or not os.path.isabs(cwd) or not os.path.isdir(cwd):
        return "cwd is not an existing absolute folder"
    return None


# ---------------------------------------------------------------------------- the worker side


def _source_files() -> list[Path]:
    root = Path(__file__).resolve().parents[1]
    return sorted(root.rglob("*.py"))


def _source_stat() -> tuple:
    out = []
    for p in _source_files():
        try:
            st = p.stat()
        except OSError:
            continue
        out.append((str(p), st.st_size, st.st_mtime_ns))
    return tuple(out)


def _source_hash() -> str:
    h = hashlib.sha256()
    for p in _source_files():
        h.update(str(p).encode())
        with contextlib.suppress(OSError):
            h.update(p.read_bytes())
    return h.hexdigest()


class _Source:
    """jaxcal's source files as the worker loaded them: :meth:`changed` is a ``stat`` of each
    file, and a hash of their contents only when a ``stat`` differs (a file rewritten with the
    same text is no change)."""

    def __init__(self) -> None:
        self.stat, self.hash = _source_stat(), _source_hash()

    def changed(self) -> bool:
        now = _source_stat()
        if now == self.stat:
            return False
        if _source_hash() != self.hash:
            return True
        self.stat = now
        return False


def _peer_uid(conn: socket.socket) -> int | None:
    """The connecting process's user id (``SO_PEERCRED``; ``None`` where unavailable)."""
    opt = getattr(socket, "SO_PEERCRED", None)
    if opt is None:
        return None
    _, uid, _ = struct.unpack("3i", conn.getsockopt(socket.SOL_SOCKET, opt, struct.calcsize("3i")))
    return uid


def run_here(argv: list[str], cwd: str, columns: int | None = None) -> tuple[int, str, str]:
    """``jaxcal ARGV`` run in this process in ``cwd``, as :func:`jaxcal.cli.main` runs it (its
    parser, :func:`jaxcal.cli._common.run`): exit status, stdout, stderr. Warnings are shown
    as in a fresh process (``catch_warnings`` forgets the ones already shown); ``columns``,
    the client's terminal width, is what ``--help`` is formatted for (``COLUMNS``)."""
    from jaxcal.cli import _common, build_parser

    out, err = io.StringIO(), io.StringIO()
    here, width = os.getcwd(), os.environ.get("COLUMNS")
    try:
        os.chdir(cwd)
        if columns is not None:
            os.environ["COLUMNS"] = str(columns)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
                warnings.catch_warnings():
            try:
                args = build_parser().parse_args(argv)
                rc = _common.run(args.func, args)
            except SystemExit as exc:  # argparse: --help, a usage error
                rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
                if exc.code is not None and not isinstance(exc.code, int):
                    print(exc.code, file=sys.stderr)
            except BaseException:  # noqa: BLE001 - --debug: the traceback, status 1, as Python
                traceback.print_exc()
                rc = EXIT_FAILED
    finally:
        os.chdir(here)
        if width is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = width
    return rc, out.getvalue(), err.getvalue()


def _warm_up() -> None:
    """Import and load what a plain ``calibrate`` uses (the bundled corners, opencv5)."""
    import tempfile

    from jaxcal.cli.calibrate import DEMO_SET, bundled_data_dir

    corners = bundled_data_dir() / DEMO_SET / "corners.json"
    if not corners.is_file():
        return
    with tempfile.TemporaryDirectory(prefix="jaxcal_worker_") as tmp:
        rc, _, err = run_here(["calibrate", str(corners), "--model", "opencv5", "--no-report",
                               "--out", str(Path(tmp) / "out")], tmp)
    print(f"warm-up: status {rc}{(' ' + err.strip()) if rc else ''}", flush=True)


def serve(idle_minutes: float = DEFAULT_IDLE_MINUTES, warm_up: bool = True) -> int:
    """Answer requests on :func:`socket_path` until ``stop``, ``idle_minutes`` without one
    (0: no limit), or a change of jaxcal's source; one worker per cache folder (a lock)."""
    import fcntl

    path = socket_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = open(path.with_name("worker.lock"), "w")  # noqa: SIM115 - held while serving
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        print(f"another worker serves {path}", file=sys.stderr, flush=True)
        return EXIT_USAGE
    mine, source = identity(), _Source()
    if warm_up:
        _warm_up()
    path.unlink(missing_ok=True)  # a stale socket of a worker that died (the lock is ours)
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    mask = os.umask(0o177)
    try:
        srv.bind(str(path))
    finally:
        os.umask(mask)
    node = path.stat().st_ino
    srv.listen(16)
    srv.settimeout(idle_minutes * 60 if idle_minutes > 0 else None)
    started, served = time.time(), 0
    print(f"worker {os.getpid()} serving {path}", flush=True)
    try:
        while True:
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                print("idle: ending", flush=True)
                break
            with conn:
                stop = _answer(conn, mine, source, started, served)
                served += stop is False
                if stop:
                    break
    finally:
        with contextlib.suppress(OSError):
            if path.stat().st_ino == node:
                path.unlink()
        srv.close()
        lock.close()
    return EXIT_OK


def _answer(conn: socket.socket, mine: dict, source: _Source, started: float,
            served: int) -> bool | None:
    """Read one request and answer it: ``True`` to stop serving, ``False`` for a command run,
    ``None`` otherwise (a refusal, a ping, a broken request)."""
    def refuse(reason: str) -> None:
        print(f"refused: {reason}", flush=True)
        with contextlib.suppress(OSError):
            send(conn, {"protocol": PROTOCOL, "status": "refused", "reason": reason})

    try:
        conn.settimeout(READ_TIMEOUT_S)
        uid = _peer_uid(conn)
        if uid is not None and uid != os.getuid():
            refuse("another user's request")
            return None
        message = recv(conn)
        conn.settimeout(None)
    except (OSError, ValueError, struct.error) as exc:
        print(f"broken request: {exc}", flush=True)
        return None
    op = message.get("op")
    if op == "ping":
        send(conn, {"protocol": PROTOCOL, "status": "ok", "pid": os.getpid(),
                     "since": started, "served": served, "identity": mine})
        return None
    if op == "stop":
        send(conn, {"protocol": PROTOCOL, "status": "stopping", "pid": os.getpid()})
        return True
    if op != "run":
        refuse(f"unknown request {op!r}")
        return None
    why = validate_run(message) or mismatch(message.get("identity"), mine)
    if why:
        refuse(why)
        return None
    if source.changed():
        refuse("jaxcal's source changed since the worker started (the worker ends; "
               "`jaxcal worker start` starts a current one)")
        return True
    columns = message.get("columns")
    rc, out, err = run_here(message["argv"], message["cwd"],
                            columns if isinstance(columns, int) and 0 < columns < 10**4 else None)
    with contextlib.suppress(OSError):
        send(conn, {"protocol": PROTOCOL, "status": "done", "rc": rc, "stdout": out,
                     "stderr": err})
    return False


# ------------------------------------------------------------------------------ the command


def add_worker_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("start", "stop", "status"))
    p.add_argument("--idle-minutes", type=float, default=DEFAULT_IDLE_MINUTES, metavar="MIN",
                   help=f"end the worker after MIN minutes without a request (0: never; "
                   f"default {DEFAULT_IDLE_MINUTES:g})")


def _ping(path: Path) -> dict | None:
    try:
        reply = ask({"protocol": PROTOCOL, "op": "ping"}, path)
    except (OSError, ValueError):
        return None
    return reply if reply and reply.get("status") == "ok" else None


def main_worker(args: argparse.Namespace) -> int:
    import subprocess

    path = socket_path()
    live = _ping(path)
    if args.action == "status":
        if live is None:
            say(f"no worker at {path}")
            return EXIT_FAILED
        say(f"worker {live['pid']} at {path}: up {time.time() - live['since']:.0f} s, "
            f"{live['served']} commands served")
        return EXIT_OK
    if args.action == "stop":
        if live is None:
            say(f"no worker at {path}")
            return EXIT_OK
        ask({"protocol": PROTOCOL, "op": "stop"}, path)
        for _ in range(100):
            if not path.exists():
                break
            time.sleep(0.1)
        say(f"worker {live['pid']} stopped")
        return EXIT_OK
    if live is not None:
        say(f"a worker is already running (pid {live['pid']}, {path})")
        return EXIT_OK
    if len(str(path).encode()) > 100:
        say(f"jaxcal: error: the socket path {path} is too long for a Unix socket (set "
            "JAXCAL_CACHE_DIR to a shorter folder)", file=sys.stderr)
        return EXIT_USAGE
    path.parent.mkdir(parents=True, exist_ok=True)
    code = ("import sys; from jaxcal.cli.worker import serve; "
            f"sys.exit(serve({float(args.idle_minutes)!r}))")
    with open(path.with_name("worker.log"), "ab") as log:
        proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                                stdout=log, stderr=log, start_new_session=True, env=START_ENV)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            say(f"jaxcal: error: the worker ended (status {proc.returncode}); see "
                f"{path.with_name('worker.log')}", file=sys.stderr)
            return EXIT_FAILED
        live = _ping(path)
        if live is not None and live["pid"] == proc.pid:
            say(f"worker {proc.pid} started at {path} (`jaxcal worker stop` ends it)")
            return EXIT_OK
        time.sleep(0.2)
    say("jaxcal: error: the worker did not answer within 600 s", file=sys.stderr)
    return EXIT_FAILED
