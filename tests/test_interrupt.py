"""Interrupted runs lose nothing: ``jaxcal calibrate`` and ``jaxcal batch`` as subprocesses, sent
SIGINT or SIGTERM at seeded random moments, in the swap window (the test hook
``JAXCAL_TEST_PAUSE_IN_SWAP`` holds it open) and SIGKILL there; then ``--out`` is either the
old folder or the complete new one, with no staging or temporary entry left; and
``jaxcal batch --resume`` finishes an interrupted batch with the results of an uninterrupted run.

Inputs are small (the bundled OpenCV sample for ``calibrate``, six synthetic cameras with
colliding output names for ``batch``) and the subprocesses share the test session's persistent
compilation cache (``tests/conftest.py``).
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import BUNDLED_DATA, REPO
from test_batch import SIZE, make_item

from jaxcal.io import CornerSet, read_calibration_json, write_corners
from jaxcal.io.batch_folder import SUMMARY
from jaxcal.io.staging import PAUSE_IN_SWAP_ENV, is_staging_name

CORNERS = BUNDLED_DATA / "opencv_left_chessboard" / "corners.json"
EQ_REL = 1e-9
SEED = 15
RUN_TIMEOUT_S = 300
OLD = {"calibration.json": '{"old": true}', "notes.txt": "the user's own file"}


def _env(**extra):
    cache = os.environ.get("JAXCAL_CACHE_DIR", str(REPO / ".jax_cache"))
    return dict(os.environ, JAXCAL_CACHE_DIR=cache, OPENBLAS_NUM_THREADS="1", **extra)


def _default_signals():
    """In the child: SIGINT and SIGTERM at their defaults, as in a user's shell. A pytest-xdist
    worker ignores SIGINT, a child inherits that, and Python then installs no KeyboardInterrupt
    handler (a command started with SIGINT ignored, e.g. by nohup, rightly keeps ignoring it)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _start(args, cwd, **env):
    return subprocess.Popen(
        [sys.executable, "-m", "jaxcal", *args], cwd=cwd, env=_env(**env),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_default_signals,
    )


def _finish(proc):
    out, err = proc.communicate(timeout=RUN_TIMEOUT_S)
    return proc.returncode, out, err


def _staging_of(out):
    return [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.new-")]


def _wait_for(proc, ready):
    """Seconds until ``ready()`` (polled), or None if ``proc`` ended first."""
    t0 = time.perf_counter()
    while proc.poll() is None and time.perf_counter() - t0 < RUN_TIMEOUT_S:
        if ready():
            return time.perf_counter() - t0
        time.sleep(0.01)
    return None


def _timed(args, cwd, out=None):
    """Run to the end: (status, stderr, seconds, seconds from the staging folder's appearance
    to the end, when ``out`` is given)."""
    t = time.perf_counter()
    proc = _start(args, cwd)
    staged = None if out is None else _wait_for(proc, lambda: _staging_of(out))
    rc, _, err = _finish(proc)
    took = time.perf_counter() - t
    return rc, err, took, None if staged is None else took - staged


def _interrupt_at(args, cwd, delay, sig, out=None):
    """Start ``jaxcal args``, send ``sig`` ``delay`` seconds after the start (after the staging
    folder of ``out`` appears, when ``out`` is given), if it still runs."""
    proc = _start(args, cwd)
    if out is not None:
        _wait_for(proc, lambda: _staging_of(out))
    try:
        proc.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        proc.send_signal(sig)
    return _finish(proc)


def _moments(seed, took, tail, n_start, n_staged):
    """Seeded moments: (delay, from the staging folder's appearance?) — ``n_start`` over the
    whole run (start-up included), ``n_staged`` while the output is being staged and swapped."""
    rng = np.random.default_rng(seed)
    return [(d, False) for d in rng.uniform(0.2, 1.05, n_start) * took] + [
        (d, True) for d in rng.uniform(0.0, 0.8, n_staged) * tail]


def _interrupt_in_swap(args, cwd, out, sig):
    """Start ``jaxcal args`` with the swap held open; send ``sig`` once ``out`` is renamed away
    (its ``.old`` folder exists), i.e. between the two renames."""
    proc = _start(args, cwd, **{PAUSE_IN_SWAP_ENV: "3"})
    t_end = time.monotonic() + RUN_TIMEOUT_S
    while proc.poll() is None and time.monotonic() < t_end:
        if any(p.name.startswith(f".{out.name}.old-") for p in out.parent.iterdir()):
            proc.send_signal(sig)
            break
        time.sleep(0.02)
    else:
        pytest.fail(f"the swap window of {args[0]} was never seen")
    return _finish(proc)


def _files(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def _strays(parent):
    return sorted(str(p.relative_to(parent)) for p in parent.rglob("*")
                  if is_staging_name(p.name))


OLD_BATCH = {
    SUMMARY: json.dumps({"file": "old.json", "name": "old_cam",
                         "calibration": "old_cam/calibration.json"}) + "\n",
    "old_cam/calibration.json": '{"old": true}',
    "notes.txt": OLD["notes.txt"],
}


def _plant_old(out, old=OLD):
    if out.exists():
        shutil.rmtree(out)
    for name, text in old.items():
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_text(text)


def _is_old(out, old=OLD):
    return out.is_dir() and _files(out) == sorted(old) and all(
        (out / k).read_text() == v for k, v in old.items())


def _same_calibration(a, b):
    da, ca = read_calibration_json(a)
    db, cb = read_calibration_json(b)
    np.testing.assert_allclose(np.asarray(ca.K), np.asarray(cb.K), rtol=EQ_REL)
    np.testing.assert_allclose(np.asarray(ca.coeffs), np.asarray(cb.coeffs), rtol=0, atol=EQ_REL)
    assert abs(da["rms_px"] - db["rms_px"]) <= EQ_REL * db["rms_px"]


def _check_calibrate_out(out, ref, rc):
    """``out`` is the old folder, or the complete new one (``ref``'s files plus notes.txt)."""
    assert not _strays(out.parent), (rc, _strays(out.parent))
    if _is_old(out):
        assert rc != 0
        return "old"
    assert _files(out) == sorted({*_files(ref), "notes.txt"}), (rc, _files(out))
    _same_calibration(out / "calibration.json", ref / "calibration.json")
    assert (out / "notes.txt").read_text() == OLD["notes.txt"]
    return "new"


@pytest.mark.slow
def test_calibrate_interrupted_anywhere(tmp_path):
    args = ["calibrate", str(CORNERS), "--no-report", "--out", "out"]
    ref, out = tmp_path / "ref", tmp_path / "out"
    rc, err, took, tail = _timed([*args[:-1], "ref"], tmp_path, ref)
    assert rc == 0 and tail is not None, err
    seen = []
    # two seeded moments over the whole run (start-up included) and two once the output is
    # being staged: SIGINT at one of each pair, SIGTERM at the other
    for k, (delay, staged) in enumerate(_moments(SEED, took, tail, 2, 2)):
        _plant_old(out)
        sig = (signal.SIGINT, signal.SIGTERM)[k % 2]
        rc, _, err = _interrupt_at(args, tmp_path, delay, sig, out if staged else None)
        seen.append(_check_calibrate_out(out, ref, rc))
    for sig in (signal.SIGINT, signal.SIGTERM):  # in the swap: held back until it is done
        _plant_old(out)
        rc, _, err = _interrupt_in_swap(args, tmp_path, out, sig)
        assert _check_calibrate_out(out, ref, rc) == "new"
        assert rc == (130 if sig == signal.SIGINT else 143), err
    _plant_old(out)  # killed outright in the swap: out is gone, the next run restores it
    rc, _, _ = _interrupt_in_swap(args, tmp_path, out, signal.SIGKILL)
    assert rc == -signal.SIGKILL and not out.exists() and _strays(tmp_path)
    rc, err, *_ = _timed(args, tmp_path)
    assert rc == 0, err
    assert _check_calibrate_out(out, ref, rc) == "new"
    print("calibrate interrupted:", seen)


def _batch_inputs(root):
    """Six cameras whose output names collide: A/cam, A/cam_2, B/cam, C/corners, C, D."""
    paths = ["A/cam.json", "A/cam_2.json", "B/cam.json", "C/corners.json", "C.json", "D.json"]
    for k, rel in enumerate(paths):
        objs, imgs = make_item(700 + k, 8)
        names = tuple(f"img{i:02d}.png" for i in range(len(objs)))
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        write_corners(root / rel, CornerSet(SIZE, names, tuple(objs), tuple(imgs)))
    return [str(root / p) for p in paths]


def _summary(out):
    return [json.loads(s) for s in (out / SUMMARY).read_text().splitlines()]


def _check_batch_consistent(out):
    """Every summary line names a complete file; no temporary file; returns name → line."""
    assert not _strays(out.parent)
    last = {}
    for line in _summary(out):
        if line["calibration"] is not None:
            read_calibration_json(out / line["calibration"])  # complete and readable
        last[line["name"]] = line
    return last


def _check_same_results(out, ref):
    got, want = _check_batch_consistent(out), _check_batch_consistent(ref)
    assert got.keys() == want.keys()
    for name, line in want.items():
        assert got[name]["status"] == line["status"] and got[name]["file"] == line["file"]
        _same_calibration(out / got[name]["calibration"], ref / line["calibration"])


def _check_batch_out(out, ref, rc):
    """``out`` is the old batch folder, or the new one: ``ref``'s results, the user's notes
    carried over, the old run's item dropped."""
    if _is_old(out, OLD_BATCH):
        assert rc != 0 and not _strays(out.parent)
        return "old"
    _check_same_results(out, ref)
    assert _files(out) == sorted({*_files(ref), "notes.txt"})
    return "new"


@pytest.fixture(scope="module")
def batch_ref(tmp_path_factory):
    work = tmp_path_factory.mktemp("batch")
    inputs = _batch_inputs(work / "in")
    ref = work / "ref"
    rc, err, took, tail = _timed(["batch", *inputs, "--out", "ref", "--no-progress",
                                  "--save-every", "2"], work, ref)
    assert rc == 0 and tail is not None, err
    names = sorted(ln["name"] for ln in _summary(ref))
    assert names == sorted(["cam", "cam_2", "cam_3", "C", "C_2", "D"])  # unique, before compute
    return work, inputs, ref, took, tail


@pytest.mark.slow
def test_batch_interrupted_anywhere(batch_ref):
    work, inputs, ref, took, tail = batch_ref
    out = work / "out"
    args = ["batch", *inputs, "--out", "out", "--no-progress", "--save-every", "2"]
    seen = []
    for k, (delay, staged) in enumerate(_moments(SEED + 1, took, tail, 2, 2)):  # as above
        _plant_old(out, OLD_BATCH)
        sig = (signal.SIGTERM, signal.SIGINT)[k % 2]
        rc, _, _ = _interrupt_at(args, work, delay, sig, out if staged else None)
        seen.append(_check_batch_out(out, ref, rc))
    for sig, status in ((signal.SIGINT, 130), (signal.SIGTERM, 143), (signal.SIGKILL, None)):
        _plant_old(out, OLD_BATCH)
        rc, _, err = _interrupt_in_swap(args, work, out, sig)
        if status is None:
            assert not out.exists() and _strays(work)
            rc, err, *_ = _timed(args, work)  # the next run restores out, then replaces it
            assert rc == 0, err
        else:
            assert rc == status, err
        assert _check_batch_out(out, ref, rc) == "new"
    print("batch interrupted:", seen)


def test_batch_resume_finishes_an_interrupted_run(batch_ref):
    work, inputs, ref, took, tail = batch_ref
    out = work / "resumed"
    args = ["batch", *inputs, "--out", "resumed", "--no-progress", "--save-every", "2",
            "--resume"]
    # first, right after the first chunk is written: a partial folder for certain
    proc = _start(args, work)
    t_end = time.monotonic() + RUN_TIMEOUT_S
    while proc.poll() is None and time.monotonic() < t_end:
        if (out / SUMMARY).is_file() and len(_summary(out)) >= 2:
            proc.send_signal(signal.SIGTERM)
            break
        time.sleep(0.02)
    assert _finish(proc)[0] == 143
    partial = [len(_check_batch_consistent(out))]
    assert 2 <= partial[0] < 6
    rng = np.random.default_rng(SEED + 2)
    for k, delay in enumerate(rng.uniform(0.3, 1.0, size=2) * took):
        _interrupt_at(args, work, delay, (signal.SIGINT, signal.SIGTERM)[k % 2])
        partial.append(len(_check_batch_consistent(out)))
    rc, err, *_ = _timed(args, work)
    assert rc == 0, err
    _check_same_results(out, ref)
    lines = _summary(out)
    assert len(lines) == len({ln["name"] for ln in lines}) == 6  # each item written once
    print("items done after each interruption:", partial)
