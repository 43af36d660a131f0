"""Batched calibration: equal to one-at-a-time, bad items isolated, identical when sharded.

Every batch here has the same padded shape (8 fitted items, V = 12, N ≤ 70 → 72), so the
process compiles the batched fit and refine once; the sharded runs happen in subprocesses (the
fake-device flag must be set before jax is imported). The two worker processes of
``workers=2`` share a persistent compilation cache (``subprocess_cache``): the second loads
what the first compiled.
"""

import json
import os
import socket
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal import InputError
from jaxcal.batch import STATUSES, calibrate_batch
from jaxcal.calib import calibrate
from jaxcal.calib.problem import bucket, next_pow2, screen_many, screen_views
from jaxcal.calib.synthetic import board_points
from jaxcal.models import make_camera, model_from_name, project

MODEL = "opencv5"
TRUE_K = np.array([[600.0, 0.0, 330.0], [0.0, 605.0, 245.0], [0.0, 0.0, 1.0]])
TRUE_COEFFS = np.array([-0.3, 0.1, 0.001, -0.002, -0.02])
SIZE = (640, 480)
NOISE_PX = 0.1
EQ_REL = 1e-9  # batch vs one-at-a-time: relative to max(|value|, 1)
ROUND_STEPS = 2  # small, so that most items go through several compaction rounds
SUBPROCESS_TIMEOUT_S = 300


def _rotation(rvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, (3,) → (3, 3)."""
    th = np.linalg.norm(rvec)
    K = np.array([[0, -rvec[2], rvec[1]], [rvec[2], 0, -rvec[0]], [-rvec[1], rvec[0], 0]]) / th
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def make_item(
    seed: int, n_views: int, n_rows: int = 7, noise: float = NOISE_PX, n_points: int | None = None
):
    """A board of 10 × n_rows corners (its first ``n_points`` when given) seen in n_views
    random poses, all inside the image."""
    rng = np.random.default_rng(seed)
    cam = make_camera(model_from_name(MODEL), TRUE_K, TRUE_COEFFS)
    obj = board_points(10, 7, 0.03)[: 10 * n_rows if n_points is None else n_points]
    n_try = 4 * n_views
    p = np.zeros((n_try, obj.shape[0], 3))
    for i in range(n_try):
        axis = rng.normal(size=3)
        R = _rotation(axis / np.linalg.norm(axis) * np.radians(rng.uniform(10, 45)))
        t = np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.08, 0.08), rng.uniform(0.45, 0.8)])
        p[i] = obj @ R.T + (t - R @ obj.mean(0))
    q = np.asarray(project(cam, jnp.asarray(p)))
    inside = np.all(np.isfinite(q) & (q > 2) & (q < np.array(SIZE) - 3), axis=(1, 2))
    keep = np.flatnonzero(inside)[:n_views]
    assert keep.size == n_views
    imgs = [q[i] + rng.normal(scale=noise, size=q[i].shape) for i in keep]
    return [obj.copy() for _ in keep], imgs


def good_items():
    """8 items of two shapes: 12 views of 70 points, 10 views of 65 points (one program of
    :func:`jaxcal.calib.calibrate` serves both: their coarse padded size is the same)."""
    return [make_item(100 + k, n_views=12 - 2 * (k % 2), n_points=70 - 5 * (k % 2))
            for k in range(8)]


def bad_items(objs, imgs):
    nan = ([o.copy() for o in objs], [q.copy() for q in imgs], SIZE)
    nan[1][2][7, 1] = np.nan
    few = (objs[:2], imgs[:2], SIZE)  # 2 views
    parallel = ([objs[0]] * 4, [imgs[0] + 0.01 * i for i in range(4)], SIZE)  # one pose 4 times
    empty = ([], [], SIZE)
    return {
        "non_finite": nan,
        "degenerate_few": few,
        "degenerate_parallel": parallel,
        "empty": empty,
    }


@pytest.fixture(scope="module")
def goods():
    return good_items()


@pytest.fixture(scope="module")
def mixed(goods):
    """Good items interleaved with a NaN, two degenerate and an empty item."""
    bads = bad_items(*goods[0])
    problems, names = [], []
    for k, (o, q) in enumerate(goods):
        problems.append((o, q, SIZE))
        names.append(f"good {k}")
        if k % 2 == 1:
            key = list(bads)[k // 2]
            problems.append(bads[key])
            names.append(key)
    return problems, names, calibrate_batch(problems, MODEL, names=names, round_steps=ROUND_STEPS)


@pytest.fixture(scope="module")
def separate(goods):
    return [calibrate(o, q, SIZE, MODEL) for o, q in goods]


def assert_same_calibration(a, b, rel=EQ_REL):
    for name in ("intrinsics", "coeffs"):
        x, y = np.asarray(getattr(a.camera, name)), np.asarray(getattr(b.camera, name))
        np.testing.assert_array_less(np.abs(x - y), rel * np.maximum(np.abs(y), 1.0))
    assert abs(a.rms_px - b.rms_px) <= rel * b.rms_px
    np.testing.assert_allclose(a.per_view_rms_px, b.per_view_rms_px, rtol=rel, atol=rel)
    np.testing.assert_allclose(a.rvecs, b.rvecs, rtol=0, atol=rel)
    np.testing.assert_allclose(a.tvecs, b.tvecs, rtol=0, atol=rel)
    # standard deviations: from the normal matrix at the solution, so slightly looser
    np.testing.assert_allclose(a.std_dev, b.std_dev, rtol=1e3 * rel, atol=rel)
    assert a.residuals_px.shape == b.residuals_px.shape
    np.testing.assert_array_equal(a.mask, b.mask)


def test_mixed_batch_statuses_and_equality_with_one_at_a_time(mixed, separate):
    problems, names, res = mixed
    assert len(res) == len(problems)
    expected = {
        "non_finite": "non_finite",
        "degenerate_few": "degenerate",
        "degenerate_parallel": "degenerate",
        "empty": "empty",
    }
    k = 0
    for name, item in zip(names, res, strict=True):
        assert item.name == name and item.status in STATUSES
        if name in expected:
            assert item.status == expected[name], (name, item.status, item.message)
            assert item.calibration is None and item.message
            continue
        assert item.status == "converged", (name, item.message)
        assert_same_calibration(item.calibration, separate[k])
        assert item.calibration.to_dict().keys() >= separate[k].to_dict().keys() - {"time_s"}
        k += 1
    assert k == 8
    # compaction really happened: several rounds, later rounds with fewer items
    rounds = res.stats["rounds"]
    assert len(rounds) >= 2 and rounds[-1]["items"] < rounds[0]["items"]
    np.testing.assert_array_equal(res.iterations[[n in expected for n in names]], 0)


def test_noise_free_items_recover_the_truth():
    # 8 items of at most 12 views and 70 points: the batch shape of `mixed` (no new compile)
    problems = [(*make_item(7 + k, 8 + 2 * (k % 3), noise=0.0), SIZE) for k in range(8)]
    res = calibrate_batch(problems, MODEL, round_steps=ROUND_STEPS)
    truth = np.concatenate([[600.0, 605.0, 330.0, 245.0, 0.0], TRUE_COEFFS])
    for item in res:
        assert item.status == "converged"
        assert item.calibration.rms_px < 1e-6
    np.testing.assert_allclose(
        res.theta, np.broadcast_to(truth, res.theta.shape), rtol=1e-6, atol=1e-7
    )


def test_without_compaction_same_results(mixed):
    problems, names, res = mixed
    plain = calibrate_batch(problems, MODEL, names=names, round_steps=None)
    assert plain.statuses == res.statuses
    assert len(plain.stats["rounds"]) == 1
    for a, b in zip(plain, res, strict=True):
        if a.calibration is not None:
            assert_same_calibration(a.calibration, b.calibration)


def test_step_cap_reports_max_steps():
    o, q = make_item(11, 12)
    # 8 copies: the batch shape of `mixed` (no new compile)
    res = calibrate_batch([(o, q, SIZE)] * 8, MODEL, max_iter=3, round_steps=2)
    for item in res:
        assert item.status == "max_steps" and item.iterations == 3
        assert item.calibration is not None  # the current (unconverged) estimate is kept


def test_screening_and_buckets():
    objs, imgs = make_item(3, 4)
    short = screen_views(([objs[0][:3]] + objs, [imgs[0][:3]] + imgs, SIZE), "x")
    assert short.status is None and short.dropped_views[0][0] == "view 0"
    collinear = screen_views((objs[:2] + [objs[2][:10]], imgs[:2] + [imgs[2][:10]], SIZE), "y")
    assert collinear.status == "degenerate"
    lifted = [o + np.array([0.0, 0.0, 0.01]) for o in objs]
    assert screen_views((lifted, imgs, SIZE), "z").status == "degenerate"
    with pytest.raises(InputError, match="item 1"):
        calibrate_batch([(objs, imgs, SIZE), (objs, imgs[:2], SIZE)], MODEL)
    with pytest.raises(InputError, match="round_steps"):
        calibrate_batch([(objs, imgs, SIZE)], MODEL, round_steps=0)
    for n in range(1, 600):
        b = bucket(n)
        assert n <= b <= max(n, 16) * 1.125 + 1e-9 and bucket(b) == b
        m = next_pow2(n)
        assert n <= m < 2 * n and m & (m - 1) == 0


def test_batched_screening_equals_item_by_item(goods):
    """screen_many (parallel-planes test batched over items) = screen_views one by one."""
    objs, imgs = goods[0]
    bads = bad_items(objs, imgs)
    third_parallel = ([objs[0], objs[0], objs[1]], [imgs[0], imgs[0] + 0.01, imgs[1]], SIZE)
    uneven = ([objs[0][:40]] + objs[1:], [imgs[0][:40]] + imgs[1:], SIZE)
    uneven_parallel = ([objs[0][:40], objs[0]] * 2, [imgs[0][:40], imgs[0] + 0.01] * 2, SIZE)
    problems = [(o, q, SIZE) for o, q in goods] + list(bads.values())
    problems += [third_parallel, uneven, uneven_parallel]
    names = [f"p{k}" for k in range(len(problems))]
    batched = screen_many(problems, names)
    single = [screen_views(p, n) for p, n in zip(problems, names, strict=True)]
    assert [(b.status, b.message) for b in batched] == [(s.status, s.message) for s in single]
    assert [b.status for b in batched[-3:]] == [None, None, "degenerate"]
    parallel = batched[len(goods) + list(bads).index("degenerate_parallel")]
    assert parallel.status == "degenerate" and "parallel" in parallel.message


# ------------------------------------------------------------------------------ sharding

WORKER = textwrap.dedent(
    """
    import sys
    import numpy as np
    import jax
    mode, data, out = sys.argv[1], sys.argv[2], sys.argv[3]
    if mode == "process":
        pid, port = int(sys.argv[4]), int(sys.argv[5])
        jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=pid,
                                   initialization_timeout=120)
    from jaxcal.batch import calibrate_batch, device_mesh
    d = np.load(data)
    problems = [([o[: d["npts"][k]] for o in d["O"][k, : d["nv"][k]]],
                 [q[: d["npts"][k]] for q in d["Q"][k, : d["nv"][k]]], (640, 480))
                for k in range(d["O"].shape[0])]
    mesh = device_mesh()
    assert mesh.size == (2 if mode == "devices" else 4), mesh
    res = calibrate_batch(problems, "opencv5", round_steps=int(d["round_steps"]), mesh=mesh,
                          chunk_size=int(d["chunk"]))
    cals = [it.calibration for it in res]
    np.savez(out, theta=res.theta, rms=res.rms_px, iterations=res.iterations,
             rvecs=np.concatenate([c.rvecs for c in cals]),
             tvecs=np.concatenate([c.tvecs for c in cals]),
             std=np.stack([c.std_dev for c in cals]), devices=res.stats["devices"],
             processes=res.stats["processes"])
    if mode == "process":
        jax.distributed.shutdown()
    """
)


SHARD_CHUNK = 8  # items per device: the reference's batches (1 device) have the same shape


@pytest.fixture(scope="module")
def shard_data(tmp_path_factory, goods):
    """32 items (16 distinct, twice) and the single-device reference, 4 batches of 8."""
    tmp = tmp_path_factory.mktemp("batch_shard")
    items = [make_item(300 + k, n_views=8 + k % 5) for k in range(8)] + list(goods)
    items = items + items
    O = np.zeros((len(items), 12, 70, 3))
    Q = np.zeros((len(items), 12, 70, 2))
    nv = np.array([len(o) for o, _ in items])
    npts = np.array([o[0].shape[0] for o, _ in items])
    for k, (o, q) in enumerate(items):
        O[k, : nv[k], : npts[k]], Q[k, : nv[k], : npts[k]] = o, q
    np.savez(
        tmp / "data.npz", O=O, Q=Q, nv=nv, npts=npts, round_steps=ROUND_STEPS, chunk=SHARD_CHUNK
    )
    (tmp / "worker.py").write_text(WORKER)
    ref = calibrate_batch(
        [(o, q, SIZE) for o, q in items], MODEL, round_steps=ROUND_STEPS, chunk_size=SHARD_CHUNK
    )
    assert ref.stats["rounds"][0]["batches"] == 4
    return tmp, ref


@pytest.fixture(scope="module")
def subprocess_cache(tmp_path_factory):
    """A persistent compilation cache folder shared by the worker processes of ``workers=2``,
    not by the test process itself (``tests/conftest.py``)."""
    return tmp_path_factory.mktemp("batch_jax_cache")


def _env(n_devices: int) -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={n_devices}"
    env["JAX_PLATFORMS"] = "cpu"
    env["OPENBLAS_NUM_THREADS"] = "1"
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _assert_identical(path, ref, devices):
    got = np.load(path)
    cals = [it.calibration for it in ref]
    np.testing.assert_array_equal(got["theta"], ref.theta)
    np.testing.assert_array_equal(got["rms"], ref.rms_px)
    np.testing.assert_array_equal(got["iterations"], ref.iterations)
    np.testing.assert_array_equal(got["rvecs"], np.concatenate([c.rvecs for c in cals]))
    np.testing.assert_array_equal(got["tvecs"], np.concatenate([c.tvecs for c in cals]))
    np.testing.assert_array_equal(got["std"], np.stack([c.std_dev for c in cals]))
    assert int(got["devices"]) == devices
    return got


def _fail(proc_or_text) -> str:
    return f"worker failed:\n{proc_or_text}"


def test_sharded_over_two_devices_is_identical(shard_data):
    """Two fake CPU devices in one process, each running its shard: bitwise the single-device
    batches (the same 8 items per device and batch). Two devices, not four: each device
    compiles its own copy of the programs (a CPU executable is bound to its device)."""
    tmp, ref = shard_data
    assert all(it.status == "converged" for it in ref)
    out = tmp / "devices.npz"
    proc = subprocess.run(
        [sys.executable, str(tmp / "worker.py"), "devices", str(tmp / "data.npz"), str(out)],
        env=_env(2),
        capture_output=True,
        text=True,
        timeout=SUBPROCESS_TIMEOUT_S,
    )
    assert proc.returncode == 0, _fail(proc.stderr[-3000:])
    got = _assert_identical(out, ref, 2)
    assert int(got["processes"]) == 1


def test_two_processes_with_jax_distributed_are_identical(shard_data):
    """2 processes × 2 fake devices (4 in the mesh), ``jax.distributed`` over loopback. No
    shared compilation cache: a process that loaded its programs would reach the first
    collective while the other still compiles, and gloo gives up after 30 s."""
    tmp, ref = shard_data
    port = _free_port()
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                str(tmp / "worker.py"),
                "process",
                str(tmp / "data.npz"),
                str(tmp / f"process{i}.npz"),
                str(i),
                str(port),
            ],
            env=_env(2),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    logs = []
    try:
        for p in procs:
            logs.append(p.communicate(timeout=SUBPROCESS_TIMEOUT_S)[0])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, _fail(log[-3000:])
    for i in range(2):
        got = _assert_identical(tmp / f"process{i}.npz", ref, 4)
        assert int(got["processes"]) == 2


def test_batch_result_is_json_ready(mixed):
    _, _, res = mixed
    json.dumps(res.stats)
    d = next(it for it in res if it.calibration is not None).calibration.to_dict()
    assert d["status"] == "converged" and d["rounds"] >= 1


def _start_workers_with_cache(workers, folder) -> None:
    """A fresh pool of two workers that share the persistent compilation cache ``folder`` (a
    pool takes the folder of its parent's JAX option when it starts). The option is set only
    while the pool starts: this test process decided at its first compilation not to use the
    persistent cache (``tests/conftest.py``) and does not look at the option again."""
    import jax

    workers.shutdown()
    saved = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(folder))
    try:
        workers.start(2)
    finally:
        jax.config.update("jax_compilation_cache_dir", saved)


def test_worker_processes_equal_the_in_process_batch(goods, mixed, separate, subprocess_cache):
    """workers=2: items split over two worker processes (one core each), results merged in
    input order; a bad item's error comes back from its worker and the pool stays usable."""
    from jaxcal.batch import workers

    problems, names, ref = mixed
    malformed = list(problems)
    malformed[3] = ([np.zeros((70, 4))] * 3, [np.zeros((70, 2))] * 3, SIZE)
    # item i goes to worker i mod 2: four good items for worker 0, four empty ones for worker 1,
    # at the padded size of the full batch below, so that worker 0 compiles its programs first
    # and worker 1 loads them from the shared cache there
    first = [(o, q, SIZE) for o, q in goods[:4]]
    warm = [p for g in first for p in (g, ([], [], SIZE))]
    try:
        _start_workers_with_cache(workers, subprocess_cache)
        pids = workers.worker_pids()
        with pytest.raises(InputError, match="bad item"):
            calibrate_batch(
                malformed, MODEL, names=names[:3] + ["bad item"] + names[4:], workers=2
            )
        pre = calibrate_batch(warm, MODEL, round_steps=ROUND_STEPS, workers=2,
                              pad_to=ref.stats["padded"], uncertainty=True)
        # pad_to below the natural size: the natural size; uncertainty: computed in the workers
        res = calibrate_batch(problems, MODEL, names=names, round_steps=ROUND_STEPS, workers=2,
                              pad_to=(1, 1), uncertainty=True)
        assert len(pids) == 2 and workers.worker_pids() == pids  # the same two processes
    finally:
        workers.shutdown()
    assert list(pre.statuses) == ["converged", "empty"] * 4
    for item, want in zip(list(pre)[::2], separate[:4], strict=True):
        assert_same_calibration(item.calibration, want)
    assert workers.worker_pids() == []
    assert res.stats["workers"] == 2 and res.stats["n_fitted"] == ref.stats["n_fitted"]
    assert res.stats["padded"] == ref.stats["padded"]
    assert [it.name for it in res] == names
    assert res.statuses == ref.statuses
    for a, b in zip(res, ref, strict=True):
        assert a.iterations == b.iterations
        if b.calibration is not None:
            assert_same_calibration(a.calibration, b.calibration)
        else:
            assert a.calibration is None and a.message == b.message
    from jaxcal.diff.uncertainty import calibration_uncertainty

    a, b = next((a, b) for a, b in zip(res, ref, strict=True) if b.calibration is not None)
    got, want = a.calibration.extras["projection_uncertainty_px"], calibration_uncertainty(
        b.calibration)
    np.testing.assert_allclose(got["corners"], want["corners"], rtol=1e-6)
    assert abs(got["centre"] - want["centre"]) <= 1e-6 * want["centre"]


def test_host_share_fits_its_share_here(mixed):
    """host_share (what ``jaxcal batch`` runs): this process fits share 0 itself, here every item
    of ``mixed`` (interleaved with empty items, which go to the one worker process), by the
    same program at the same batch size as the in-process batch: bit for bit its results; the
    worker's items keep their status, in input order. pin_process gives the cores back."""
    from jaxcal.batch import workers

    problems, names, ref = mixed
    both = [p for item in problems for p in (item, ([], [], SIZE))]
    both_names = [x for name in names for x in (name, f"{name} (empty)")]
    assert workers._padded_bound(both[1::2], "bucket") is None  # no views: ask the worker
    assert workers._padded_bound(problems[:1], "max") == (len(problems[0][0]), 70)
    try:
        res = calibrate_batch(both, MODEL, names=both_names, round_steps=ROUND_STEPS, workers=2,
                              host_share=True)
        assert len(workers.worker_pids()) == 1
    finally:
        workers.shutdown()
    assert [it.name for it in res] == both_names
    assert res.statuses == tuple(s for st in ref.statuses for s in (st, "empty"))
    assert res.stats["workers"] == 2 and res.stats["padded"] == ref.stats["padded"]
    for a, b in zip(list(res)[::2], ref, strict=True):
        assert a.iterations == b.iterations and a.message == b.message
        if b.calibration is not None:
            assert a.rms_px == b.rms_px
            np.testing.assert_array_equal(a.calibration.camera.intrinsics,
                                          b.calibration.camera.intrinsics)
    if hasattr(os, "sched_setaffinity"):
        before = os.sched_getaffinity(0)
        restore = workers.pin_process(min(before))
        assert os.sched_getaffinity(0) == {min(before)}
        # the workers started while pinned are pinned to the cores it had before
        assert workers.available_cores() == sorted(before)
        restore()
        assert os.sched_getaffinity(0) == before


def test_worker_options_are_checked(mixed):
    from jaxcal.batch import device_mesh
    from jaxcal.batch.workers import worker_count

    problems, names, _ = mixed
    for bad in (0, -1, 1.5, True):
        with pytest.raises(InputError, match="workers"):
            calibrate_batch(problems, MODEL, workers=bad)
    with pytest.raises(InputError, match="workers and mesh"):
        calibrate_batch(problems, MODEL, workers=2, mesh=device_mesh())
    for bad in ((0, 5), (3,), "ab", None.__class__):
        with pytest.raises(InputError, match="pad_to"):
            calibrate_batch(problems, MODEL, pad_to=bad)
    assert worker_count("auto") >= 1 and worker_count("3") == 3 and worker_count(None) is None
    for bad in ("0", "two"):
        with pytest.raises(InputError, match="--workers"):
            worker_count(bad)
