"""``jaxcal worker`` (jaxcal.cli.worker): a command run by the worker writes the same files as the
same command run in its own process (bit for bit but the run time), and a refused request, a
stale socket or an absent worker runs the command in process with the same files."""

import json
import os
import re
import socket
import subprocess
import sys

import numpy as np
import pytest
from conftest import BUNDLED_DATA

from jaxcal.cli import _worker_client, worker

CORNERS = BUNDLED_DATA / "opencv_left_chessboard" / "corners.json"
ENV = dict(os.environ)  # before anything (cv2's import sets LD_LIBRARY_PATH) changes it


SOURCE: list = []  # the frozen copy of jaxcal the subprocesses import (module fixture cache)


def _env(cache, **more):
    env = {k: v for k, v in ENV.items() if k != "JAXCAL_WORKER"}
    path = os.pathsep.join([*map(str, SOURCE), *filter(None, [env.get("PYTHONPATH")])])
    return {**env, "JAXCAL_CACHE_DIR": str(cache), "OPENBLAS_NUM_THREADS": "1",
            "PYTHONPATH": path, **more}


def _jaxcal(env, *argv):
    # run in the copy's folder: a command line's first import path is its working directory
    p = subprocess.run([sys.executable, "-m", "jaxcal", *argv], env=env, cwd=SOURCE[0],
                       capture_output=True, text=True, timeout=600)
    return p


def _calibrate(env, out):
    p = _jaxcal(env, "calibrate", str(CORNERS), "--model", "opencv5", "--no-report",
                "--out", str(out))
    assert p.returncode == 0, p.stderr[-2000:]
    return p


def _files(out):
    """calibration.json with its run time (the one field two runs never share) blanked, and
    calibration.yaml, as text."""
    text = (out / "calibration.json").read_text()
    return re.sub(r'"time_s": [0-9.e+-]+', '"time_s": 0', text), \
        (out / "calibration.yaml").read_text()


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A cache folder with a worker serving it (stopped at the end). The processes import a
    copy of jaxcal (with the bundled corners of the worker's warm-up): a worker ends when its
    source changes, and the tree may be edited during the run."""
    import shutil

    src = tmp_path_factory.mktemp("src")
    shutil.copytree(CORNERS.parents[2] / "jaxcal", src / "jaxcal",
                    ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(CORNERS.parent, src / "data" / CORNERS.parent.name)
    SOURCE[:] = [src]
    folder = tmp_path_factory.mktemp("wcache")
    env = _env(folder)
    where = subprocess.run([sys.executable, "-c", "import jaxcal; print(jaxcal.__file__)"],
                           env=env, cwd=src, capture_output=True, text=True, timeout=300).stdout
    assert where.startswith(str(src)), where
    p = _jaxcal(env, "worker", "start")
    assert p.returncode == 0, p.stdout + p.stderr + (folder / "worker.log").read_text()
    yield folder
    _jaxcal(env, "worker", "stop")
    SOURCE.clear()
    assert not (folder / "worker.sock").exists()


def _served(env):
    p = _jaxcal(env, "worker", "status")
    assert p.returncode == 0, p.stdout + p.stderr
    return int(re.search(r"(\d+) commands served", p.stdout).group(1))


@pytest.fixture(scope="module")
def in_process(cache, tmp_path_factory):
    """The command's files and stdout run in its own process (``JAXCAL_WORKER=0``)."""
    out = tmp_path_factory.mktemp("inproc") / "out"
    p = _calibrate(_env(cache, JAXCAL_WORKER="0"), out)
    return _files(out), p.stdout.replace(str(out), "OUT")


def test_worker_writes_the_in_process_files(cache, in_process, tmp_path):
    env = _env(cache)
    before = _served(env)
    out = tmp_path / "out"
    p = _calibrate(env, out)
    assert _served(env) == before + 1  # the worker ran it (not a fall-back)
    assert "running in this process" not in p.stderr
    assert _files(out) == in_process[0]
    assert p.stdout.replace(str(out), "OUT") == in_process[1]
    # and it is a calibration: OpenCV's RMS on the same corners and model (4 decimals)
    import cv2

    d = json.loads(CORNERS.read_text())
    rms = cv2.calibrateCamera([np.asarray(v["object_points"], np.float32) for v in d["images"]],
                              [np.asarray(v["image_points"], np.float32) for v in d["images"]],
                              tuple(d["image_size"]), None, None)[0]
    assert json.loads((out / "calibration.json").read_text())["rms_px"] == pytest.approx(
        rms, abs=1e-4)


def test_usage_and_help_as_in_process(cache):
    """A usage error and ``--help`` (formatted for the client's terminal width) as in process."""
    for argv in (["calibrate", "--help"], ["calibrate", str(CORNERS), "--model", "nope"]):
        served = _jaxcal(_env(cache, COLUMNS="133"), *argv)
        alone = _jaxcal(_env(cache, COLUMNS="133", JAXCAL_WORKER="0"), *argv)
        assert (served.returncode, served.stdout, served.stderr) == \
            (alone.returncode, alone.stdout, alone.stderr)
    assert served.returncode == 2 and "nope" in served.stderr


def test_refused_request_runs_in_process(cache, in_process, tmp_path):
    """A client whose numerical environment differs is refused, says so, runs in process."""
    env = _env(cache, JAXCAL_TEST_WORKER_ENV="1")
    out = tmp_path / "out"
    p = _calibrate(env, out)
    assert "worker not used (environment differs: JAXCAL_TEST_WORKER_ENV)" in p.stderr
    assert _files(out) == in_process[0]


def test_stale_socket_runs_in_process(cache, in_process, tmp_path):
    """A socket file that no process listens on (a worker killed) is not waited for."""
    import shutil

    folder = tmp_path / "c"
    shutil.copytree(cache / "exported", folder / "exported")
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(folder / "worker.sock"))
    dead.close()  # the file stays, nobody accepts
    out = tmp_path / "out"
    p = _calibrate(_env(folder), out)
    assert "does not answer" in p.stderr
    assert _files(out) == in_process[0]


def test_requests_are_validated(tmp_path):
    ok = {"protocol": worker.PROTOCOL, "op": "run", "argv": ["calibrate", "c.json"],
          "cwd": str(tmp_path)}
    assert worker.validate_run(ok) is None
    assert "protocol" in worker.validate_run({**ok, "protocol": 99})
    assert "runs only" in worker.validate_run({**ok, "argv": ["batch", "d"]})
    assert "runs only" in worker.validate_run({**ok, "argv": ["--debug"]})
    assert "list of strings" in worker.validate_run({**ok, "argv": "calibrate c.json"})
    assert "cwd" in worker.validate_run({**ok, "cwd": "relative"})
    assert "cwd" in worker.validate_run({**ok, "cwd": str(tmp_path / "absent")})
    mine = _worker_client.identity()
    assert _worker_client.mismatch(mine, mine) is None
    assert "jax differs" in _worker_client.mismatch({**mine, "jax": "0.0"}, mine)
    other = {**mine, "env": {**mine["env"], "XLA_FLAGS": "-x"}}
    assert "XLA_FLAGS" in _worker_client.mismatch(other, mine)
    assert _worker_client.mismatch("me", mine) == "no identity"
