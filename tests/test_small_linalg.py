"""The LAPACK-free small linear algebra against numpy / LAPACK, and the calibration programs'
freedom from LAPACK calls (what lets several CPU devices run them at once)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxcal import _small_linalg as sl
from jaxcal.batch import _engine
from jaxcal.models import model_from_name

RNG = np.random.default_rng(0)


def _spd(batch, n):
    X = RNG.normal(size=(batch, n, 2 * n))
    return X @ np.swapaxes(X, -1, -2)


@pytest.mark.parametrize("n", [3, 6, 10, 19, 30])  # unrolled, loop, LAPACK fallback
def test_spd_solve_matches_lapack(n):
    A = _spd(4, n)
    b = RNG.normal(size=(4, n))
    B = RNG.normal(size=(4, n, 3))
    x = np.asarray(jax.jit(sl.spd_solve)(jnp.asarray(A), jnp.asarray(b)))
    X = np.asarray(jax.jit(sl.spd_solve)(jnp.asarray(A), jnp.asarray(B)))
    scale = np.linalg.cond(A).max()
    assert np.max(np.abs(x - np.linalg.solve(A, b[..., None])[..., 0])) < 1e-14 * scale
    assert np.max(np.abs(X - np.linalg.solve(A, B))) < 1e-14 * scale
    L = np.asarray(sl.cholesky(jnp.asarray(A)))
    np.testing.assert_allclose(L, np.linalg.cholesky(A), rtol=1e-10, atol=1e-12)


def test_not_positive_definite_gives_nan():
    A = np.diag([1.0, -1.0, 2.0, 3.0, 1.0, 1.0])
    assert np.isnan(np.asarray(sl.spd_solve(jnp.asarray(A), jnp.ones(6)))).any()


def test_three_by_three_helpers():
    A = RNG.normal(size=(6, 3, 3))
    np.testing.assert_allclose(sl.inv3(jnp.asarray(A)), np.linalg.inv(A), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(sl.det3(jnp.asarray(A)), np.linalg.det(A), rtol=1e-12)
    R = Rotation.random(6, random_state=2).as_matrix()
    M = R + 0.1 * RNG.normal(size=(6, 3, 3))
    u, _, vt = np.linalg.svd(M)
    np.testing.assert_allclose(sl.nearest_rotation(jnp.asarray(M)), u @ vt, atol=1e-13)


def test_smallest_eigenvector():
    # a null vector (the noise-free DLT) and a separated smallest eigenvalue (noisy DLT)
    A = RNG.normal(size=(5, 40, 9))
    h = RNG.normal(size=(5, 9))
    A0 = A - (A @ h[..., None]) * h[:, None, :] / np.sum(h * h, -1)[:, None, None]
    for M in (np.swapaxes(A0, -1, -2) @ A0, np.swapaxes(A0, -1, -2) @ A0 + 1e-4 * np.eye(9)):
        w, v = np.linalg.eigh(M)
        assert np.all(w[:, 0] < 1e-2 * w[:, 1])
        e = np.asarray(sl.smallest_eigvec_psd(jnp.asarray(M)))
        err = np.minimum(np.abs(e - v[:, :, 0]).max(-1), np.abs(e + v[:, :, 0]).max(-1))
        assert err.max() < 1e-10


@pytest.mark.parametrize("name", ["opencv5", "fisheye"])
def test_calibration_program_has_no_lapack_call(name):
    model = model_from_name(name)
    assert _engine.lapack_free(model, 4, 16, 5 + model.n_coeffs)
    # and the check can fail: a LAPACK solve shows up in a lowered program
    text = jax.jit(jnp.linalg.solve).lower(jnp.eye(3), jnp.ones(3)).as_text()
    assert sl.has_lapack_calls(text)
