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
``OMP*``, ``MKL*``, ``PYTHON*``, ``MPL*``, ...: :data:`ENV_PREFIXES`); and when jaxcal's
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
import json
import os
import socket
import struct
import sys
import time
import traceback
import warnings
from pathlib import Path

from jaxcal.cli._common import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, say

PROTOCOL = 1
SERVED = ("calibrate", "demo")
"""The commands a worker runs (those whose programs :mod:`jaxcal._programs` stores)."""
ENV_PREFIXES = ("JAX", "XLA", "TF_", "OPENBLAS", "GOTO", "BLIS", "OMP", "MKL", "NPY", "NUMPY",
                "SCIPY", "PYTHON", "MPL", "CUDA", "LD_", "OPENCV", "CV_")
"""Environment variables (by prefix) that must be equal in the client and the worker."""
ENV_IGNORED = ("JAXCAL_WORKER", "JAXCAL_NO_CACHE_PID")
CONNECT_TIMEOUT_S = 2.0  # a live worker accepts at once (the listen backlog queues a request)
READ_TIMEOUT_S = 30.0  # the worker's limit for reading one request
MAX_MESSAGE = 64 * 2**20
DEFAULT_IDLE_MINUTES = 60.0


def socket_path() -> Path:
    """``<cache folder>/worker.sock`` (:func:`jaxcal._config.cache_folder`)."""
    from jaxcal import _config

    return Path(_config.cache_folder()) / "worker.sock"


def identity() -> dict:
    """What the client's and the worker's processes must share to give the same results."""
    import jax
    import numpy as np

    import jaxcal

    env = {k: v for k, v in os.environ.items()
           if k.startswith(ENV_PREFIXES) and k not in ENV_IGNORED}
    return {"python": sys.executable, "version": sys.version,
            "jaxcal": str(Path(jaxcal.__file__).resolve().parent),
            "jax": jax.__version__, "numpy": np.__version__, "env": env}


def _mismatch(theirs: object, mine: dict) -> str | None:
    """Why a request's :func:`identity` differs from the worker's (``None`` when equal)."""
    if not isinstance(theirs, dict):
        return "no identity"
    for key in ("python", "version", "jaxcal", "jax", "numpy"):
        if theirs.get(key) != mine[key]:
            return f"{key} differs ({theirs.get(key)!r} here, {mine[key]!r} in the worker)"
    env = theirs.get("env")
    if not isinstance(env, dict):
        return "no environment"
    names = sorted(k for k in set(env) | set(mine["env"]) if env.get(k) != mine["env"].get(k))
    if names:
        return f"environment differs: {', '.join(names)}"
    return None


def _send(conn: socket.socket, message: dict) -> None:
    data = json.dumps(message).encode()
    conn.sendall(struct.pack("!Q", len(data)) + data)


def _recv_exact(conn: socket.socket, n: int) -> bytes:
    parts, got = [], 0
    while got < n:
        chunk = conn.recv(min(n - got, 2**20))
        if not chunk:
            raise ConnectionError("connection closed mid-message")
        parts.append(chunk)
        got += len(chunk)
    return b"".join(parts)


def _recv(conn: socket.socket) -> dict:
    """One length-prefixed JSON object; :class:`ValueError` for anything else."""
    (n,) = struct.unpack("!Q", _recv_exact(conn, 8))
    if n > MAX_MESSAGE:
        raise ValueError(f"message of {n} bytes (limit {MAX_MESSAGE})")
    message = json.loads(_recv_exact(conn, n).decode())
    if not isinstance(message, dict):
        raise ValueError("a message is a JSON object")
    return message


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


def _connect(path: Path) -> socket.socket:
    conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        conn.settimeout(CONNECT_TIMEOUT_S)
        conn.connect(str(path))
    except BaseException:
        conn.close()
        raise
    return conn


def _ask(message: dict, path: Path | None = None) -> dict | None:
    """The worker's answer to ``message`` (``None`` when no worker answers at ``path``)."""
    path = path or socket_path()
    try:
        conn = _connect(path)
    except OSError:
        return None
    with conn:
        conn.settimeout(None)
        _send(conn, message)
        return _recv(conn)


def request(argv: list[str]) -> int | None:
    """Run the command line ``argv`` in the worker: its exit status, after printing its stdout
    and stderr here; ``None`` when it must run in this process (no worker, a stale socket, a
    worker that died or refused: a line on stderr says which, except when there is none)."""
    path = socket_path()
    if not path.exists():
        return None
    message = {"protocol": PROTOCOL, "op": "run", "argv": list(argv), "cwd": os.getcwd(),
               "identity": identity()}
    try:
        conn = _connect(path)
    except OSError as exc:
        say(f"jaxcal: worker socket {path} does not answer ({exc.strerror or exc}); running "
            "in this process", file=sys.stderr)
        return None
    try:
        with conn:
            conn.settimeout(None)
            _send(conn, message)
            reply = _recv(conn)
    except KeyboardInterrupt:
        say("jaxcal: interrupted (the worker finishes the run it was given)", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (OSError, ValueError) as exc:
        say(f"jaxcal: the worker ended without an answer ({exc}); running in this process",
            file=sys.stderr)
        return None
    if reply.get("protocol") != PROTOCOL or reply.get("status") != "done" or \
            not isinstance(reply.get("rc"), int):
        say(f"jaxcal: worker not used ({reply.get('reason', 'unexpected answer')}); running in "
            "this process", file=sys.stderr)
        return None
    sys.stdout.write(str(reply.get("stdout", "")))
    sys.stdout.flush()
    sys.stderr.write(str(reply.get("stderr", "")))
    sys.stderr.flush()
    return reply["rc"]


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


def run_here(argv: list[str], cwd: str) -> tuple[int, str, str]:
    """``jaxcal ARGV`` run in this process in ``cwd``, as :func:`jaxcal.cli.main` runs it (its
    parser, :func:`jaxcal.cli._common.run`): exit status, stdout, stderr. Warnings are shown
    as in a fresh process (``catch_warnings`` forgets the ones already shown)."""
    from jaxcal.cli import _common, build_parser

    out, err = io.StringIO(), io.StringIO()
    here = os.getcwd()
    try:
        os.chdir(cwd)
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
            _send(conn, {"protocol": PROTOCOL, "status": "refused", "reason": reason})

    try:
        conn.settimeout(READ_TIMEOUT_S)
        uid = _peer_uid(conn)
        if uid is not None and uid != os.getuid():
            refuse("another user's request")
            return None
        message = _recv(conn)
        conn.settimeout(None)
    except (OSError, ValueError, struct.error) as exc:
        print(f"broken request: {exc}", flush=True)
        return None
    op = message.get("op")
    if op == "ping":
        _send(conn, {"protocol": PROTOCOL, "status": "ok", "pid": os.getpid(),
                     "since": started, "served": served, "identity": mine})
        return None
    if op == "stop":
        _send(conn, {"protocol": PROTOCOL, "status": "stopping", "pid": os.getpid()})
        return True
    if op != "run":
        refuse(f"unknown request {op!r}")
        return None
    why = validate_run(message) or _mismatch(message.get("identity"), mine)
    if why:
        refuse(why)
        return None
    if source.changed():
        refuse("jaxcal's source changed since the worker started (the worker ends; "
               "`jaxcal worker start` starts a current one)")
        return True
    rc, out, err = run_here(message["argv"], message["cwd"])
    with contextlib.suppress(OSError):
        _send(conn, {"protocol": PROTOCOL, "status": "done", "rc": rc, "stdout": out,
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
        reply = _ask({"protocol": PROTOCOL, "op": "ping"}, path)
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
        _ask({"protocol": PROTOCOL, "op": "stop"}, path)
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
                                stdout=log, stderr=log, start_new_session=True)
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
