"""Batched undistortion: a tabulated radial inverse as the start, a fixed number of Newton steps,
the per-point verdict of :func:`jaxcal.models.undistort.solve_inverse`, and that safeguarded
solver as the fallback for the points the fast path does not settle.

The distortion ``D`` of every radial-tangential model is dominated by its radial part
``r ↦ r_d = r·L(r)``. Once per call (per camera, not per point) ``r_d`` is sampled on a grid
uniform in ``atan r`` up to its first fold (the first sample where ``r_d`` stops increasing,
``L ≤ 0`` or a value is not finite: the end of the orientation-preserving branch,
``docs/undistortion.md``), and resampled as the ratio ``r/r_d`` on a grid uniform in ``r_d``. A
point's start is ``p_d·(r/r_d)(|p_d|)``, linearly interpolated: exact up to the tangential, prism
and tilt terms and to the interpolation error, so that a few Newton steps (quadratic
convergence) reach the tolerance. The steps are unguarded and fixed in number (one fused
program, no loop); a point is *accepted* when the verdict of ``solve_inverse`` holds at the
result (residual ``≤ tol·max(1, |p_d|)``, ``det D′ > 0``, finite) and, in addition, its start
was inside the tabulated branch and its solution lies within the radius of the sampled fold, so
that it is the branch's preimage (the one ``solve_inverse`` returns). Every other point is
solved again by ``solve_inverse`` — compacted to at most ``fallback_capacity(n)`` points, or all
of them when more fail — so results and flags are those of the safeguarded solver wherever the
fast path does not reach the tolerance, and the fallback costs nothing when every point is
accepted.

The fisheye model's θ equation ``θ_d(θ) = |p_d|`` is one-dimensional and is tabulated and solved
the same way (:func:`solve_theta_batch`).

Gradients with respect to the targets and the coefficients come from the implicit function
theorem (``jax.lax.custom_root``) with the per-point 2×2 (or 1×1) Jacobian, as in
``solve_inverse``.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import Array

from jaxcal.models.undistort import solve_inverse

GRID_SIZE = 2048  # samples of r_d(r), uniform in atan r
TABLE_SIZE = 2048  # nodes of the start table, uniform in r_d
NEWTON_STEPS = 3  # after the tabulated start (start error ~1e-3 with tangential terms → 1e-12)
_T_MAX = 1.55  # atan r of the last sample (r ≈ 48)


def fallback_capacity(n: int) -> int:
    """Points re-solved by the safeguarded solver without solving all ``n`` (static)."""
    return min(n, max(64, n // 32))


def _ratio_table(r: Array, rd: Array, ok: Array) -> tuple[Array, Array, Array]:
    """From samples ``rd = r_d(r)`` (increasing ``r``, ``ok`` where valid): the table of
    ``r/r_d`` at ``TABLE_SIZE`` nodes uniform in ``[0, rd_fold]``, ``rd_fold`` and ``r_fold``
    (the last sample before the first invalid or non-increasing one)."""
    inc = jnp.concatenate([jnp.ones((1,), bool), rd[1:] > rd[:-1]])
    good = jnp.cumprod((ok & inc).astype(jnp.int32)).astype(bool)
    last = jnp.maximum(jnp.sum(good) - 1, 1)
    r_fold, rd_fold = r[last], rd[last]
    j = jnp.arange(r.shape[0], dtype=r.dtype)
    xp = jnp.where(good, rd, rd_fold + j + 1.0)  # increasing; the tail is never interpolated
    u = jnp.linspace(0.0, 1.0, TABLE_SIZE, dtype=r.dtype) * rd_fold
    r_u = jnp.interp(u, xp, jnp.where(good, r, r_fold))
    ratio = jnp.where(u > 0, r_u / jnp.where(u > 0, u, 1.0), 1.0)
    # the ratio at r_d = 0 is 1 / L(0) = 1 for every model here; extrapolate the first node
    ratio = ratio.at[0].set(2 * ratio[1] - ratio[2])
    return ratio, rd_fold, r_fold


def _table_range(r: Array, rd: Array, ok: Array, rd_need: Array) -> tuple[Array, Array]:
    """On coarse samples: the radius where the table ends (the first sample whose ``r_d``
    reaches ``rd_need``, the points' largest, or the fold's sample) and the fold's radius (the
    last valid sample before the first invalid or non-increasing one: on the branch)."""
    _, _, r_fold = _ratio_table(r, rd, ok)
    reach = jnp.argmax((rd >= rd_need) | (r >= r_fold))
    return jnp.where(r[reach] > 0, r[reach], r_fold), r_fold


def _lookup(table: Array, rd_max: Array, rd: Array) -> Array:
    """Linear interpolation of ``table`` (nodes uniform on ``[0, rd_max]``) at ``rd``, clamped."""
    u = rd * ((TABLE_SIZE - 1) / rd_max)
    k = jnp.clip(jnp.floor(u), 0, TABLE_SIZE - 2)
    w = jnp.clip(u - k, 0.0, 1.0)
    ki = k.astype(jnp.int32)
    return table[ki] * (1.0 - w) + table[ki + 1] * w


def _with_fallback(x, ok, target, it, solve_one, capacity):
    """Replace ``x[~ok]`` (and their iteration counts) by ``solve_one``'s (vmapped) solutions:
    on a compacted subset when at most ``capacity`` fail, on all points otherwise."""
    n = target.shape[0]
    n_bad = jnp.sum(~ok)

    def none(_):
        return x, it

    def some(_):
        (idx,) = jnp.nonzero(~ok, size=capacity, fill_value=n)
        sub = target.at[idx].get(mode="fill", fill_value=0.0)
        xs, its = jax.vmap(solve_one)(sub)
        return (
            x.at[idx].set(xs.astype(x.dtype), mode="drop"),
            it.at[idx].set(its.astype(it.dtype), mode="drop"),
        )

    def every(_):
        xs, its = jax.vmap(solve_one)(target)
        okx = ok.reshape(ok.shape + (1,) * (x.ndim - 1))
        return jnp.where(okx, x, xs.astype(x.dtype)), jnp.where(ok, it, its.astype(it.dtype))

    if capacity >= n:
        return jax.lax.cond(n_bad == 0, none, every, None)
    branch = jnp.where(n_bad == 0, 0, jnp.where(n_bad <= capacity, 1, 2))
    return jax.lax.switch(branch, (none, some, every), None)


def _jac2(fun: Callable[[Array], Array], x: Array) -> tuple[Array, Array, Array, Array, Array]:
    """``fun(x)`` (N, 2) and the four entries (N,) of its per-point Jacobian (a point's output
    depends on that point only), by two forward-mode directions."""
    ex = jnp.zeros_like(x).at[:, 0].set(1.0)
    ey = jnp.zeros_like(x).at[:, 1].set(1.0)
    f, jx = jax.jvp(fun, (x,), (ex,))
    _, jy = jax.jvp(fun, (x,), (ey,))
    return f, jx[:, 0], jy[:, 0], jx[:, 1], jy[:, 1]


def solve_distortion_batch(
    distort: Callable[[Array, Array], Array],
    radial_factor: Callable[[Array, Array], Array],
    coeffs: Array,
    target: Array,
    max_iter,
    tol,
    steps: int = NEWTON_STEPS,
):
    """Solve ``distort(coeffs, p) = target`` for ``p`` (N, 2), with ``converged`` (N,),
    ``residual`` (N,) and ``iterations`` (N,) as :func:`solve_inverse` defines them.

    Args:
      distort: ``(coeffs, p (N, 2)) -> (N, 2)``, the lens's distortion.
      radial_factor: ``(coeffs, r (M,)) -> L(r) (M,)``, its radial part.
      coeffs: the coefficients (traced; differentiable).
      target: (N, 2) normalised distorted points.
      max_iter, tol: those of ``solve_inverse`` (``tol`` also decides acceptance).
      steps: fixed Newton steps after the start (static).
    """
    n = target.shape[0]
    c_ng = jax.lax.stop_gradient(coeffs)
    t_ng = jax.lax.stop_gradient(target)

    def samples(r):
        L = radial_factor(c_ng, r)
        rd = r * L
        return rd, jnp.isfinite(rd) & (L > 0)

    r = jnp.tan(jnp.linspace(0.0, _T_MAX, GRID_SIZE, dtype=target.dtype))
    r_hi, r_fold = _table_range(r, *samples(r), jnp.max(jnp.linalg.norm(t_ng, axis=-1)))
    r = jnp.linspace(0.0, 1.0, GRID_SIZE, dtype=target.dtype) * r_hi
    table, rd_fold, _ = _ratio_table(r, *samples(r))

    def fun_ng(p):
        return distort(c_ng, p)

    def verdict(x):
        f, a, b, c, d = _jac2(fun_ng, x)
        res = jnp.linalg.norm(f - t_ng, axis=-1)
        det = a * d - b * c
        scale = jnp.maximum(1.0, jnp.linalg.norm(t_ng, axis=-1))
        return (res <= tol * scale) & (det > 0) & jnp.all(jnp.isfinite(x), axis=-1), res

    def solve(_g, _x0):
        rdt = jnp.linalg.norm(t_ng, axis=-1)
        inside = rdt < rd_fold
        x = t_ng * _lookup(table, rd_fold, rdt)[:, None]
        for _ in range(steps):
            f, a, b, c, d = _jac2(fun_ng, x)
            e = f - t_ng
            det = a * d - b * c
            x = x - jnp.stack([d * e[:, 0] - b * e[:, 1], a * e[:, 1] - c * e[:, 0]], -1) / det[
                :, None
            ]
        conv, _ = verdict(x)
        ok = conv & inside & (jnp.sum(x * x, axis=-1) < r_fold * r_fold)
        x = jnp.where(ok[:, None], x, t_ng)
        it = jnp.full((n,), float(steps), x.dtype)

        def one(tg):
            sol = solve_inverse(lambda z: distort(c_ng, z), tg, None, max_iter, tol)
            return sol.p, sol.iterations

        return _with_fallback(x, ok, t_ng, it, one, fallback_capacity(n))

    def f_root(x):
        return distort(coeffs, x) - target

    def tangent_solve(g, y):
        ex = jnp.zeros_like(y).at[:, 0].set(1.0)
        ey = jnp.zeros_like(y).at[:, 1].set(1.0)
        jx, jy = g(ex), g(ey)
        a, b, c, d = jx[:, 0], jy[:, 0], jx[:, 1], jy[:, 1]
        det = a * d - b * c
        return jnp.stack([d * y[:, 0] - b * y[:, 1], a * y[:, 1] - c * y[:, 0]], -1) / det[:, None]

    x, it = jax.lax.custom_root(f_root, t_ng, solve, tangent_solve, has_aux=True)
    conv, res = verdict(jax.lax.stop_gradient(x))
    return x, conv, jax.lax.stop_gradient(res), jax.lax.stop_gradient(it).astype(jnp.int32)


def solve_theta_batch(
    theta_d: Callable[[Array, Array], Array],
    coeffs: Array,
    target: Array,
    max_iter,
    tol,
    steps: int = NEWTON_STEPS,
):
    """Solve the fisheye equation ``theta_d(coeffs, θ) = target`` (N,) for ``θ`` on its
    increasing branch, with ``converged``, ``residual``, ``iterations`` (N,) as the 2-D solver
    of ``jaxcal.models.camera`` defines them for this equation (``det = θ_d′(θ)``)."""
    n = target.shape[0]
    c_ng = jax.lax.stop_gradient(coeffs)
    t_ng = jax.lax.stop_gradient(target)
    th = jnp.linspace(0.0, jnp.pi, GRID_SIZE, dtype=target.dtype)
    td = theta_d(c_ng, th)
    th_hi, th_fold = _table_range(th, td, jnp.isfinite(td), jnp.max(t_ng))
    th = jnp.linspace(0.0, 1.0, GRID_SIZE, dtype=target.dtype) * th_hi
    td = theta_d(c_ng, th)
    table, td_fold, _ = _ratio_table(th, td, jnp.isfinite(td))

    def val_der(t):
        return jax.jvp(lambda s: theta_d(c_ng, s), (t,), (jnp.ones_like(t),))

    def verdict(t):
        f, der = val_der(t)
        res = jnp.abs(f - t_ng)
        scale = jnp.maximum(1.0, jnp.abs(t_ng))
        return (res <= tol * scale) & (der > 0) & jnp.isfinite(t), res

    def solve(_g, _x0):
        inside = t_ng < td_fold
        t = t_ng * _lookup(table, td_fold, t_ng)
        for _ in range(steps):
            f, der = val_der(t)
            t = t - (f - t_ng) / der
        conv, _ = verdict(t)
        ok = conv & inside & (t < th_fold)
        t = jnp.where(ok, t, t_ng)
        it = jnp.full((n,), float(steps), t.dtype)

        def fun2(x):
            return jnp.stack([theta_d(c_ng, x[0]), x[1]])

        def one(tg):
            sol = solve_inverse(fun2, jnp.stack([tg, jnp.zeros_like(tg)]), None, max_iter, tol)
            return sol.p[0], sol.iterations

        return _with_fallback(t, ok, t_ng, it, one, fallback_capacity(n))

    def f_root(t):
        return theta_d(coeffs, t) - target

    def tangent_solve(g, y):
        return y / g(jnp.ones_like(y))

    t, it = jax.lax.custom_root(f_root, t_ng, solve, tangent_solve, has_aux=True)
    conv, res = verdict(jax.lax.stop_gradient(t))
    return t, conv, jax.lax.stop_gradient(res), jax.lax.stop_gradient(it).astype(jnp.int32)
