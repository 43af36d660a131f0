"""Numerical inversion of a distortion map: safeguarded Newton with a per-point verdict.

``undistort`` solves ``D(p) = p_d`` for ``p`` by Levenberg-damped Newton steps (a step is taken only
when it lowers ``|D(p) − p_d|``; otherwise the damping grows), with a fixed iteration budget.
Gradients with respect to ``p_d`` and the coefficients come from the implicit function theorem
(``jax.lax.custom_root``), not from unrolling the iterations.

The iteration starts and stays on the lens's orientation-preserving branch (``det D′ > 0``, the
region around the optical axis where ``D′(0) = I``): it starts from the largest fraction of ``p_d``
(of 1/4, 1/2, 3/4, 1) reached from the axis without crossing ``det D′ ≤ 0``, and a step that
would cross a fold-over is refused like one that raises the residual. Without this, Newton from
``p_d`` near a fold converges to the preimage beyond the fold (flagged, but the valid preimage
on this side existed).

A point is ``converged`` when the residual is below ``tol·max(1, |p_d|)`` *and* the Jacobian of
``D`` at the solution has a positive determinant, i.e. the solution is on the
orientation-preserving branch of the lens and not beyond a fold-over. OpenCV's
``undistortPoints`` reports nothing of the kind.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

DEFAULT_MAX_ITER = 60
DEFAULT_TOL = 1e-12


class UndistortResult(NamedTuple):
    """Result of :func:`solve_inverse` (and :func:`jaxcal.models.undistort`).

    Attributes:
      p: (..., 2) the solution (normalised undistorted coordinates for the camera models).
      converged: (...,) bool, residual below tolerance and positive Jacobian determinant.
      residual: (...,) ``|D(p) − p_d|`` at the returned point (normalised units).
      iterations: (...,) int, Newton iterations used.
    """

    p: Array
    converged: Array
    residual: Array
    iterations: Array


def _det2(a: Array) -> Array:
    return a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]


def _solve2(a: Array, b: Array) -> Array:
    """``a⁻¹ b`` for a 2×2 ``a`` by Cramer's rule (LAPACK calls cost far more at this size)."""
    det = _det2(a)
    return jnp.stack([a[1, 1] * b[0] - a[0, 1] * b[1], a[0, 0] * b[1] - a[1, 0] * b[0]]) / det


def _value_and_jac(fun: Callable[[Array], Array], x: Array) -> tuple[Array, Array]:
    return fun(x), jax.jacfwd(fun)(x)


_START_FRACTIONS = (0.25, 0.5, 0.75, 1.0)


def _start_on_branch(fun: Callable[[Array], Array], target: Array) -> Array:
    """``s·target`` for the largest ``s`` in ``_START_FRACTIONS`` such that ``det D'(t·target) > 0``
    at every sampled ``t ≤ s`` (0 if none): a start on the lens's orientation-preserving branch,
    the component of ``det D' > 0`` around the optical axis, where ``D'(0) = I``."""
    fr = jnp.asarray(_START_FRACTIONS, target.dtype)
    dets = jax.vmap(lambda s: _det2(jax.jacfwd(fun)(s * target)))(fr)
    prefix_ok = jnp.cumprod((dets > 0).astype(target.dtype))
    return jnp.max(fr * prefix_ok) * target


def _newton(fun: Callable[[Array], Array], target: Array, x0: Array, max_iter: int, tol: float):
    scale = jnp.maximum(1.0, jnp.linalg.norm(target))
    stop_tol = 1e-3 * tol * scale

    def resid(x):
        return fun(x) - target

    def cond(state):
        x, fx, jac, mu, it = state
        err = jnp.linalg.norm(fx)
        return (it < max_iter) & (err > stop_tol) & (mu < 1e12) & jnp.all(jnp.isfinite(x))

    def body(state):
        x, fx, jac, mu, it = state
        jtj = jac.T @ jac
        damp = mu * (jnp.trace(jtj) + 1e-30)
        dx = -_solve2(jtj + damp * jnp.eye(2), jac.T @ fx)
        # keep each step inside a trust region of the current radius
        max_step = 0.5 * jnp.maximum(1.0, jnp.linalg.norm(x))
        n_dx = jnp.linalg.norm(dx)
        dx = jnp.where(n_dx > max_step, dx * (max_step / jnp.maximum(n_dx, 1e-300)), dx)
        x_new = x + dx
        f_new, jac_new = _value_and_jac(resid, x_new)
        # A step is taken only if it lowers the residual and, when the current point is on the
        # orientation-preserving branch (det > 0), does not cross a fold-over (det ≤ 0).
        keeps_branch = (_det2(jac_new) > 0) | (_det2(jac) <= 0)
        ok = (
            jnp.all(jnp.isfinite(f_new))
            & jnp.all(jnp.isfinite(jac_new))
            & (jnp.linalg.norm(f_new) < jnp.linalg.norm(fx))
            & keeps_branch
        )
        x = jnp.where(ok, x_new, x)
        fx = jnp.where(ok, f_new, fx)
        jac = jnp.where(ok, jac_new, jac)
        mu = jnp.where(ok, mu * 0.1, jnp.maximum(mu * 10.0, 1e-10))
        return x, fx, jac, mu, it + 1

    f0, j0 = _value_and_jac(resid, x0)
    init = (x0, f0, j0, jnp.asarray(0.0, x0.dtype), jnp.asarray(0, jnp.int32))
    x, fx, _, _, it = jax.lax.while_loop(cond, body, init)
    return x, it


def solve_inverse(
    fun: Callable[[Array], Array],
    target: Array,
    x0: Array | None = None,
    max_iter: int = DEFAULT_MAX_ITER,
    tol: float = DEFAULT_TOL,
) -> UndistortResult:
    """Solve ``fun(x) = target`` for one 2-vector ``x`` (``fun: (2,) -> (2,)``).

    ``fun`` may close over traced values (coefficients); the solution is differentiable with
    respect to them and to ``target`` by implicit differentiation.
    """
    x0 = _start_on_branch(fun, target) if x0 is None else x0

    def f(x):
        return fun(x) - target

    def solve(g, _):
        x, it = _newton(lambda z: g(z) + target, target, x0, max_iter, tol)
        return x, it.astype(x.dtype)  # a float aux: custom_root cannot carry integer tangents

    def tangent_solve(g, y):
        return _solve2(jax.jacfwd(g)(y), y)

    x, it = jax.lax.custom_root(f, x0, solve, tangent_solve, has_aux=True)
    x_ng = jax.lax.stop_gradient(x)
    res = jnp.linalg.norm(fun(x_ng) - jax.lax.stop_gradient(target))
    det = _det2(jax.jacfwd(fun)(x_ng))
    scale = jnp.maximum(1.0, jnp.linalg.norm(jax.lax.stop_gradient(target)))
    converged = (res <= tol * scale) & (det > 0) & jnp.all(jnp.isfinite(x_ng))
    return UndistortResult(
        x, converged, jax.lax.stop_gradient(res), jax.lax.stop_gradient(it).astype(jnp.int32)
    )
