"""The calibration's view Jacobian (closed-form chain rule, closed-form OpenCV lens derivatives)
against forward-mode autodiff of the plain residual, for every model family."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.calib import core, lm
from jaxcal.geometry import so3
from jaxcal.models import OpenCV
from jaxcal.models.registry import model_from_name

MODELS = (
    "pinhole", "opencv4", "opencv5", "opencv8", "opencv12", "opencv14",
    "fisheye", "division", "rational-r", "rational-r2", "polynomial-r",
)
N_POINTS = 24
REL = 1e-12


def _coeffs(model, rng):
    n = model.n_coeffs
    c = 0.05 * rng.normal(size=n)
    if isinstance(model, OpenCV):
        c[:2] = (-0.3, 0.1)
        if n >= 8:
            c[5:8] = (0.2, -0.05, 0.01)
    return c


def _view(rng):
    obj = np.concatenate([rng.uniform(-0.15, 0.15, (N_POINTS, 2)), np.zeros((N_POINTS, 1))], 1)
    R = np.asarray(so3.exp(jnp.asarray(rng.normal(scale=0.4, size=3))))
    t = np.array([0.03, -0.02, 0.5])
    q = rng.uniform(100, 500, (N_POINTS, 2))
    w = rng.uniform(0.5, 2.0, N_POINTS)
    w[3] = 0.0  # a masked-out point
    return R, t, core.ViewData(jnp.asarray(obj), jnp.asarray(q), jnp.asarray(w))


@pytest.mark.parametrize("name", MODELS)
def test_view_jacobian_equals_autodiff(name):
    rng = np.random.default_rng(7)
    model = model_from_name(name)
    theta = jnp.asarray(np.concatenate([[600.0, 610.0, 320.0, 240.0, 0.3], _coeffs(model, rng)]))
    R, t, data = _view(rng)
    data = jax.tree.map(lambda a: a[None], data)
    args = (theta, jnp.asarray(R)[None], jnp.asarray(t)[None], data)
    res = core.make_residual(model)
    closed = jax.jit(lambda *a: lm.linearize(res, *a, view_jacobian=core.make_view_jacobian(model)))
    auto = jax.jit(lambda *a: lm.linearize(res, *a))
    for x, y in zip(closed(*args), auto(*args), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape
        np.testing.assert_allclose(x, y, rtol=0, atol=REL * np.max(np.abs(y)))


@pytest.mark.parametrize("n", (4, 5, 8, 12))
def test_opencv_closed_form_lens_jacobian(n):
    """OpenCV's closed-form ``ray_jacobian`` equals the generic autodiff one, and its values
    equal ``distort_ray``, including points far off axis."""
    rng = np.random.default_rng(n)
    model = OpenCV(n)
    c = jnp.asarray(_coeffs(model, rng))
    p = np.concatenate([rng.uniform(-0.8, 0.8, (40, 2)), rng.uniform(0.5, 2, (40, 1))], 1)
    p = jnp.asarray(p)
    pd, Jp, Jc = jax.jit(model.ray_jacobian)(c, p)
    generic = jax.jit(lambda c, p: super(OpenCV, model).ray_jacobian(c, p))
    pd0, Jp0, Jc0 = generic(c, p)
    np.testing.assert_allclose(np.asarray(pd), np.asarray(model.distort_ray(c, p)), rtol=1e-14)
    for x, y in ((pd, pd0), (Jp, Jp0), (Jc, Jc0)):
        atol = REL * np.max(np.abs(y))
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=atol)
