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
result (residual ``≤ tol·max(1, |p_d|)``, ``det D′ > 0`` — taken at the last Newton iterate
with a relative margin ``DET_MARGIN`` —, finite) and, in addition, its start was inside the
tabulated branch and its solution within the radius of the sampled fold, so that it is the
branch's preimage (the one ``solve_inverse`` returns), and its residual is below ``1e-3·tol``,
where ``solve_inverse`` itself stops, so that it is as accurate. Every other point is solved
again by ``solve_inverse``, in compacted chunks of ``fallback_capacity(n)`` points, so results
and flags are those of the safeguarded solver wherever the fast path does not settle a point,
and the fallback costs one reduction when every point is accepted.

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

from jaxcal.models.lens import LensModel, OpenCV
from jaxcal.models.undistort import solve_inverse

GRID_SIZE = 2048  # samples of r_d(r), uniform in atan r
TABLE_SIZE = 2048  # nodes of the start table, uniform in r_d
NEWTON_STEPS = 3  # after the tabulated start when the lens has terms that are not radial
# (tangential: start error ~1e-3 → 1e-6 → 1e-12 → rounding)
RADIAL_NEWTON_STEPS = 2  # purely radial lenses: start error = table error ~1e-7 → 1e-14 → rounding
ACCEPT_TOL = 1e-3  # accepted where the residual is below 1e-3·tol (where solve_inverse stops)
DET_MARGIN = 1e-4  # det D' ≥ DET_MARGIN·|D'|_F² at the last Newton iterate to accept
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


def _with_fallback(state, ok, target, solve_one, capacity):
    """Replace the entries ``~ok`` of ``state`` (a tuple of per-point arrays, leading axis N)
    by ``solve_one``'s (vmapped over ``target``), ``capacity`` points at a time (compacted);
    nothing is solved when no point fails."""
    n = target.shape[0]

    def cond(carry):
        return jnp.any(carry[1])

    def body(carry):
        st, todo = carry
        (idx,) = jnp.nonzero(todo, size=capacity, fill_value=n)
        new = jax.vmap(solve_one)(target.at[idx].get(mode="fill", fill_value=0.0))
        st = jax.tree.map(lambda a, b: a.at[idx].set(b.astype(a.dtype), mode="drop"), st, new)
        return st, todo.at[idx].set(False, mode="drop")

    return jax.lax.while_loop(cond, body, (state, ~ok))[0]


def _value_and_jac(model, coeffs: Array, x: Array, y: Array):
    """``model.distort`` at the points ``(x, y)`` (N,) each, as ``(xd, yd)``, and the entries
    ``∂xd/∂x, ∂xd/∂y, ∂yd/∂x, ∂yd/∂y`` (N,) of its per-point Jacobian, by forward mode with
    one tangent per coordinate (a point's output depends on that point only). Coordinates are
    kept as separate arrays so that the compiled loop reads and writes contiguous memory."""

    def fun(x, y):
        pd = model.distort(coeffs, jnp.stack([x, y], axis=-1))
        return pd[..., 0], pd[..., 1]

    one = jnp.ones_like(x)
    (xd, yd), (a, c) = jax.jvp(lambda u: fun(u, y), (x,), (one,))
    _, (b, d) = jax.jvp(lambda v: fun(x, v), (y,), (one,))
    return xd, yd, a, b, c, d


def _aux(it, conv, res):
    """Per-point diagnostics as floats (``custom_root``'s auxiliary output carries no integer
    or boolean tangents)."""
    return jnp.stack([it.astype(res.dtype), conv.astype(res.dtype), res], axis=-1)


def _unaux(aux):
    aux = jax.lax.stop_gradient(aux)
    return aux[:, 1] > 0.5, aux[:, 2], aux[:, 0].astype(jnp.int32)


def solve_distortion_batch(
    model: LensModel,
    coeffs: Array,
    target: Array,
    max_iter,
    tol,
    steps: int | None = None,
):
    """Solve ``model.distort(coeffs, p) = target`` for ``p`` (N, 2); returns ``(p, converged,
    residual, iterations)``, each (N,) but ``p``, as :func:`solve_inverse` defines them.

    Args:
      model: the lens model (its ``distort``; its radial part ``radial_factor`` for the start).
      coeffs: the coefficients (traced; differentiable).
      target: (N, 2) normalised distorted points.
      max_iter, tol: those of ``solve_inverse`` (``tol`` also decides acceptance).
      steps: fixed Newton steps after the start (static); default ``NEWTON_STEPS`` for the
        OpenCV models, ``RADIAL_NEWTON_STEPS`` for the purely radial ones.
    """
    if steps is None:
        steps = NEWTON_STEPS if isinstance(model, OpenCV) else RADIAL_NEWTON_STEPS
    n = target.shape[0]
    c_ng = jax.lax.stop_gradient(coeffs)
    t_ng = jax.lax.stop_gradient(target)
    tx, ty = t_ng[:, 0], t_ng[:, 1]
    rdt = jnp.sqrt(tx * tx + ty * ty)

    def samples(r):
        L = model.radial_factor(c_ng, r)
        rd = r * L
        return rd, jnp.isfinite(rd) & (L > 0)

    r = jnp.tan(jnp.linspace(0.0, _T_MAX, GRID_SIZE, dtype=target.dtype))
    r_hi, r_fold = _table_range(r, *samples(r), jnp.max(rdt, initial=0.0))
    r = jnp.linspace(0.0, 1.0, GRID_SIZE, dtype=target.dtype) * r_hi
    table, rd_fold, _ = _ratio_table(r, *samples(r))

    def solve(_g, _x0):
        s = _lookup(table, rd_fold, rdt)
        x, y = tx * s, ty * s
        for _ in range(steps):  # Newton steps
            xd, yd, a, b, c, d = _value_and_jac(model, c_ng, x, y)
            ex, ey, det = xd - tx, yd - ty, a * d - b * c
            x, y = x - (d * ex - b * ey) / det, y - (a * ey - c * ex) / det
        # the residual at the result
        pd = model.distort(c_ng, jnp.stack([x, y], axis=-1))
        ex, ey = pd[:, 0] - tx, pd[:, 1] - ty
        res = jnp.sqrt(ex * ex + ey * ey)
        finite = jnp.isfinite(x) & jnp.isfinite(y)
        # det D' at the result is that at the last Newton iterate up to a relative change of
        # its distance (~1e-6 or less when accepted): a margin keeps the sign certain
        det_ok = det > DET_MARGIN * (a * a + b * b + c * c + d * d)
        conv = (res <= tol * jnp.maximum(1.0, rdt)) & det_ok & finite
        settled = res <= ACCEPT_TOL * tol * jnp.maximum(1.0, rdt)
        ok = conv & settled & (rdt < rd_fold) & (x * x + y * y < r_fold * r_fold)
        p = jnp.where(ok[:, None], jnp.stack([x, y], axis=-1), t_ng)
        it = jnp.full((n,), steps, jnp.int32)

        def one(tg):
            sol = solve_inverse(lambda z: model.distort(c_ng, z), tg, None, max_iter, tol)
            return sol.p, sol.iterations, sol.converged, sol.residual

        p, it, conv, res = _with_fallback((p, it, conv, res), ok, t_ng, one, fallback_capacity(n))
        return p, _aux(it, conv, res)

    def f_root(x):
        return model.distort(coeffs, x) - target

    def tangent_solve(g, y):
        ex = jnp.zeros_like(y).at[:, 0].set(1.0)
        ey = jnp.zeros_like(y).at[:, 1].set(1.0)
        jx, jy = g(ex), g(ey)
        a, b, c, d = jx[:, 0], jy[:, 0], jx[:, 1], jy[:, 1]
        det = a * d - b * c
        return jnp.stack([d * y[:, 0] - b * y[:, 1], a * y[:, 1] - c * y[:, 0]], -1) / det[:, None]

    p, aux = jax.lax.custom_root(f_root, t_ng, solve, tangent_solve, has_aux=True)
    return (p, *_unaux(aux))


def solve_theta_batch(
    theta_d: Callable[[Array, Array], Array],
    coeffs: Array,
    target: Array,
    max_iter,
    tol,
    steps: int = RADIAL_NEWTON_STEPS,
):
    """Solve the fisheye equation ``theta_d(coeffs, θ) = target`` (N,) for ``θ`` on its
    increasing branch; returns ``(θ, converged, residual, iterations)`` (N,) as the 2-D
    solver of ``(θ_d(θ), 0)`` defines them (``det = θ_d′(θ)``)."""
    n = target.shape[0]
    c_ng = jax.lax.stop_gradient(coeffs)
    t_ng = jax.lax.stop_gradient(target)
    th = jnp.linspace(0.0, jnp.pi, GRID_SIZE, dtype=target.dtype)
    td = theta_d(c_ng, th)
    th_hi, th_fold = _table_range(th, td, jnp.isfinite(td), jnp.max(t_ng, initial=0.0))
    th = jnp.linspace(0.0, 1.0, GRID_SIZE, dtype=target.dtype) * th_hi
    td = theta_d(c_ng, th)
    table, td_fold, _ = _ratio_table(th, td, jnp.isfinite(td))

    def solve(_g, _x0):
        t = t_ng * _lookup(table, td_fold, t_ng)
        one_t = jnp.ones_like(t)
        for _ in range(steps):
            f, der = jax.jvp(lambda s: theta_d(c_ng, s), (t,), (one_t,))
            t = t - (f - t_ng) / der
        res = jnp.abs(theta_d(c_ng, t) - t_ng)
        conv = (res <= tol * jnp.maximum(1.0, jnp.abs(t_ng))) & (der > DET_MARGIN) & jnp.isfinite(t)
        settled = res <= ACCEPT_TOL * tol * jnp.maximum(1.0, jnp.abs(t_ng))
        ok = conv & settled & (t_ng < td_fold) & (t < th_fold)
        t = jnp.where(ok, t, t_ng)
        it = jnp.full((n,), steps, jnp.int32)

        def fun2(x):
            return jnp.stack([theta_d(c_ng, x[0]), x[1]])

        def one(tg):
            sol = solve_inverse(fun2, jnp.stack([tg, jnp.zeros_like(tg)]), None, max_iter, tol)
            return sol.p[0], sol.iterations, sol.converged, sol.residual

        t, it, conv, res = _with_fallback((t, it, conv, res), ok, t_ng, one, fallback_capacity(n))
        return t, _aux(it, conv, res)

    def f_root(t):
        return theta_d(coeffs, t) - target

    def tangent_solve(g, y):
        return y / g(jnp.ones_like(y))

    t, aux = jax.lax.custom_root(f_root, t_ng, solve, tangent_solve, has_aux=True)
    return (t, *_unaux(aux))
