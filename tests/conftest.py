"""Test set-up: float64, strict rank promotion, single-threaded BLAS, jaxcal warnings as errors."""

import os
import pathlib

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import pytest  # noqa: E402

import jaxcal  # noqa: E402,F401

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
# the CLI subprocesses keep their compiled programs in this folder (JAXCAL_CACHE_DIR, inherited);
# the test processes themselves do not write JAX's persistent cache: late in a full run a worker
# that had written many programs crashed (SIGSEGV) inside the cache write
# (compilation_cache.put_executable_and_time), and within one process the in-memory cache serves
os.environ.setdefault("JAXCAL_CACHE_DIR", str(REPO_ROOT / ".jax_cache"))
# ... nor the stored programs of commands run in process (main_batch, undistort): a long-lived
# worker that had enabled them crashed again (SIGSEGV in an XLA compile) in a full run
os.environ["JAXCAL_NO_CACHE_PID"] = str(os.getpid())

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
BUNDLED_DATA = REPO / "data"


def shared_set(name: str) -> pathlib.Path:
    """Path of a data set in ../shared/data, skipping the test when it is absent."""
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(
            f"data set {name!r} not found at {path} (it lives in ../shared/data, not in the repo)"
        )
    return path
