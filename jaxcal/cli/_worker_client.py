"""The ``jaxcal`` command's side of a ``jaxcal worker`` (:mod:`jaxcal.cli.worker`): the socket,
the messages, the identity both processes must share, and :func:`request`, which runs a
command line in the worker or says why it must run in this process.

A message is a JSON object preceded by its length (8 bytes, big-endian). Imports neither JAX
nor NumPy: a command that a worker serves starts in a few hundredths of a second.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import sys
from pathlib import Path

from jaxcal._config import START_ENV
from jaxcal.cli._common import EXIT_INTERRUPTED, say

PROTOCOL = 1
ENV_PREFIXES = ("JAX", "XLA", "TF_", "OPENBLAS", "GOTO", "BLIS", "OMP", "MKL", "NPY", "NUMPY",
                "SCIPY", "PYTHON", "MPL", "CUDA", "LD_", "OPENCV", "CV_", "LANG", "LC_", "TZ")
"""Environment variables (by prefix) that must be equal in the client and the worker."""
ENV_IGNORED = ("JAXCAL_WORKER", "JAXCAL_NO_CACHE_PID")
CONNECT_TIMEOUT_S = 2.0  # a live worker accepts at once (the listen backlog queues a request)
MAX_MESSAGE = 64 * 2**20


def socket_path() -> Path:
    """``<cache folder>/worker.sock`` (:func:`jaxcal._config.cache_folder`)."""
    from jaxcal import _config

    return Path(_config.cache_folder()) / "worker.sock"


def identity() -> dict:
    """What the client's and the worker's processes must share to give the same results (the
    installed versions as their metadata say: the client imports neither JAX nor NumPy)."""
    from importlib import metadata

    import jaxcal

    def version(name: str) -> str | None:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    env = {k: v for k, v in START_ENV.items()
           if k.startswith(ENV_PREFIXES) and k not in ENV_IGNORED}
    mask = os.umask(0o022)  # read (and put back): the written files' permissions
    os.umask(mask)
    return {"python": sys.executable, "version": sys.version,
            "jaxcal": str(Path(jaxcal.__file__).resolve().parent),
            "jax": version("jax"), "jaxlib": version("jaxlib"), "numpy": version("numpy"),
            "scipy": version("scipy"), "env": env,
            "flags": [repr(sys.flags), list(sys.warnoptions), repr(sorted(sys._xoptions.items())),
                      sys.getfilesystemencoding(), mask]}


def mismatch(theirs: object, mine: dict) -> str | None:
    """Why a request's :func:`identity` differs from the worker's (``None`` when equal)."""
    if not isinstance(theirs, dict):
        return "no identity"
    for key in ("python", "version", "jaxcal", "jax", "jaxlib", "numpy", "scipy", "flags"):
        if theirs.get(key) != mine[key]:
            return f"{key} differs ({theirs.get(key)!r} here, {mine[key]!r} in the worker)"
    env = theirs.get("env")
    if not isinstance(env, dict):
        return "no environment"
    names = sorted(k for k in set(env) | set(mine["env"]) if env.get(k) != mine["env"].get(k))
    if names:
        return f"environment differs: {', '.join(names)}"
    return None


def send(conn: socket.socket, message: dict) -> None:
    """``message`` as JSON after its length."""
    data = json.dumps(message).encode()
    conn.sendall(struct.pack("!Q", len(data)) + data)


def recv_exact(conn: socket.socket, n: int) -> bytes:
    """``n`` bytes (:class:`ConnectionError` when the peer closes first)."""
    parts, got = [], 0
    while got < n:
        chunk = conn.recv(min(n - got, 2**20))
        if not chunk:
            raise ConnectionError("connection closed mid-message")
        parts.append(chunk)
        got += len(chunk)
    return b"".join(parts)


def recv(conn: socket.socket) -> dict:
    """One length-prefixed JSON object; :class:`ValueError` for anything else."""
    (n,) = struct.unpack("!Q", recv_exact(conn, 8))
    if n > MAX_MESSAGE:
        raise ValueError(f"message of {n} bytes (limit {MAX_MESSAGE})")
    message = json.loads(recv_exact(conn, n).decode())
    if not isinstance(message, dict):
        raise ValueError("a message is a JSON object")
    return message


def connect(path: Path) -> socket.socket:
    """A connection to the worker's socket (:data:`CONNECT_TIMEOUT_S`; :class:`OSError` when
    no process listens there)."""
    conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        conn.settimeout(CONNECT_TIMEOUT_S)
        conn.connect(str(path))
    except BaseException:
        conn.close()
        raise
    return conn


def ask(message: dict, path: Path | None = None) -> dict | None:
    """The worker's answer to ``message`` (``None`` when no worker answers at ``path``)."""
    path = path or socket_path()
    try:
        conn = connect(path)
    except OSError:
        return None
    with conn:
        conn.settimeout(None)
        send(conn, message)
        return recv(conn)


def request(argv: list[str]) -> int | None:
    """Run the command line ``argv`` in the worker: its exit status, after printing its stdout
    and stderr here; ``None`` when it must run in this process (no worker, a stale socket, a
    worker that died or refused: a line on stderr says which, except when there is none)."""
    path = socket_path()
    if not path.exists():
        return None
    import shutil

    message = {"protocol": PROTOCOL, "op": "run", "argv": list(argv), "cwd": os.getcwd(),
               "columns": shutil.get_terminal_size().columns, "identity": identity()}
    try:
        conn = connect(path)
    except OSError as exc:
        say(f"jaxcal: worker socket {path} does not answer ({exc.strerror or exc}); running "
            "in this process", file=sys.stderr)
        return None
    try:
        with conn:
            conn.settimeout(None)
            send(conn, message)
            reply = recv(conn)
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
