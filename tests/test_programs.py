"""Stored programs (jaxcal._programs): the command line's stored executables give the results of
the jitted functions bit for bit, survive a new process (loaded, LAPACK kernels made callable
first), and a corrupt store falls back to compiling again."""

import subprocess
import sys

import numpy as np
import pytest
from conftest import BUNDLED_DATA

from jaxcal import _programs
from jaxcal.calib import calibrate
from jaxcal.diff.uncertainty import calibration_uncertainty
from jaxcal.io import read_corners


@pytest.fixture
def exported(tmp_path):
    _programs.enable(tmp_path / "exported")
    _programs._loaded.clear()
    yield tmp_path / "exported"
    _programs.disable()
    _programs._loaded.clear()


def _fit(loss="linear"):
    cs = read_corners(BUNDLED_DATA / "opencv_left_chessboard" / "corners.json")
    cal = calibrate(cs.object_points, cs.image_points, cs.image_size, "opencv5",
                    view_names=cs.names, loss=loss)
    return cal, calibration_uncertainty(cal)


def test_exported_equals_jitted_and_reloads(exported):
    _programs.disable()
    ref, ref_u = _fit("huber")
    _programs.enable(exported)
    first, first_u = _fit("huber")  # exports and stores
    stored = sorted(exported.rglob("*.jaxexe"))
    assert {p.name.split("-")[0] for p in stored} >= {"fit_OpenCV_n_5_", "refine_OpenCV_n_5_"}
    _programs._loaded.clear()  # as a new process: read back from the files
    again, again_u = _fit("huber")
    for cal, u in ((first, first_u), (again, again_u)):
        np.testing.assert_array_equal(cal.theta, ref.theta)
        np.testing.assert_array_equal(cal.rvecs, ref.rvecs)
        assert cal.iterations == ref.iterations and cal.status == ref.status
        assert u == ref_u


def test_corrupt_store_falls_back(exported):
    ref, _ = _fit()
    for p in exported.rglob("*.jaxexe"):
        p.write_bytes(b"not a program")
    _programs._loaded.clear()
    cal, _ = _fit()
    np.testing.assert_array_equal(cal.theta, ref.theta)
    stored = list(exported.rglob("*.jaxexe"))
    assert stored and all(p.read_bytes() != b"not a program" for p in stored)  # written again




NEW_PROCESS = """
import json, sys, numpy as np, jax, jax.numpy as jnp
import jaxcal
from jaxcal import _programs
jaxcal.enable_compilation_cache(sys.argv[1], exported_programs=sys.argv[2] == "stored")
f = jax.jit(lambda a, b: (jnp.linalg.solve(a, b) * 2.0 + jnp.sin(b),
                          jnp.linalg.svd(a)[1] * jnp.sum(jnp.exp(a), 0)))
a = np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 2.0]])
run = f if sys.argv[2] == "plain" else lambda *z: _programs.call("solve svd", f, *z)
x, s = run(a, np.arange(3.0))
loaded = "scipy.linalg" in sys.modules
import scipy.linalg
print(json.dumps({"x": np.asarray(x).tolist(), "s": np.asarray(s).tolist(),
                  "scipy_linalg": loaded, "scipy": scipy.linalg.solve(a, np.arange(3.0)).tolist()}))
"""


def test_new_process_loads_lapack_program(tmp_path):
    """A process stores the program it compiled, and a second runs it (LAPACK custom calls:
    solve, SVD) with the same results, without compiling it, after jaxlib's LAPACK
    initialisation (which imports scipy.linalg through the import system). A program that
    JAX's persistent cache already held (a plain first run) is not stored (an executable
    loaded from that cache, serialised again, lacks kernels: the next load would fail with
    ``Function ... not found``) and runs with the same results."""
    import json

    def run(folder, mode):
        p = subprocess.run([sys.executable, "-c", NEW_PROCESS, str(folder), mode],
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-2000:]
        return json.loads(p.stdout.strip().splitlines()[-1])

    out = [run(tmp_path / "a", "stored"), run(tmp_path / "a", "stored")]
    assert len(list((tmp_path / "a" / "exported").rglob("*.jaxexe"))) == 1
    a, b = np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 2.0]]), np.arange(3.0)
    np.testing.assert_allclose(out[1]["x"], 2 * np.linalg.solve(a, b) + np.sin(b), atol=1e-12)
    np.testing.assert_allclose(out[1]["s"], np.linalg.svd(a)[1] * np.exp(a).sum(0), rtol=1e-12)
    np.testing.assert_allclose(out[1]["scipy"], np.linalg.solve(a, b), atol=1e-12)
    assert out[1]["x"] == out[0]["x"] and out[1]["s"] == out[0]["s"]
    assert out[1]["scipy_linalg"]  # _programs._init_lapack ran jaxlib's own initialisation
    out += [run(tmp_path / "b", "plain"), run(tmp_path / "b", "stored")]
    assert not list((tmp_path / "b" / "exported").rglob("*.jaxexe"))
    assert out[3]["x"] == out[2]["x"] == out[0]["x"] and out[3]["s"] == out[2]["s"] == out[0]["s"]


def test_cache_entries_without_access_time_are_mended(tmp_path):
    """An entry left without its ``-atime`` file (a process killed between the two writes)
    makes JAX's size-limited cache refuse every later write; enabling the cache mends it, and
    JAX's own cache then stores new entries and evicts the mended one first."""
    import warnings

    from jax._src.lru_cache import LRUCache

    from jaxcal._config import _mend_access_times

    (tmp_path / "old-cache").write_bytes(b"x" * 10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(FileNotFoundError):  # what JAX meets without the mending
            LRUCache(str(tmp_path), max_size=100).put("new", b"y" * 10)
    assert _mend_access_times(str(tmp_path)) == 1
    assert _mend_access_times(str(tmp_path)) == 0
    cache = LRUCache(str(tmp_path), max_size=25)
    cache.put("new", b"y" * 10)
    assert cache.get("new") == b"y" * 10
    cache.put("newer", b"z" * 10)  # 30 bytes > 25: the mended entry (time 0) goes first
    assert cache.get("old") is None and cache.get("new") == b"y" * 10
