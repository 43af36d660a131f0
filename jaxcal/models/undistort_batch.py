"""Batched undistortion: a fitted polynomial inverse of the radial part as the start, a fixed
number of Newton steps, the per-point verdict of :func:`jaxcal.models.undistort.solve_inverse`,
and that safeguarded solver as the fallback for the points the fast path does not settle.

The distortion ``D`` of every radial-tangential model is dominated by its radial part
``r ↦ r_d = r·L(r)``. Once per call (per camera, not per point) ``r_d`` is sampled on a grid
uniform in ``atan r`` up to its first fold (the first sample where ``r_d`` stops increasing,
``L ≤ 0`` or a value is not finite: the end of the orientation-preserving branch,
``docs/undistortion.md``), resampled up to the largest ``|p_d|`` of the call, and the ratio
``s = r/r_d`` is interpolated at ``START_DEGREE + 1`` Chebyshev points of the variable
``v = r_d²`` (``v = r_d`` for radial factors with odd powers of ``r``, where ``s`` is not smooth
in ``r_d²``), the radii of the nodes refined by Newton's method on ``r_d(r)``. A point's start
is ``p_d·s(v)``, a polynomial in ``v`` (Horner; no table look-up, so no gather: the whole fast
path is element-wise and vectorises). Chebyshev interpolation of a function analytic around the
interval converges geometrically in the degree (Trefethen 2013, *Approximation Theory and
Approximation Practice*, ch. 8): the start is exact up to the tangential, prism and tilt terms
and to ~1e-8 or better of the radial inverse for a lens whose fold is outside the points' range.

A few unguarded Newton steps (quadratic convergence) follow, fixed in number: ``NEWTON_STEPS``
for the OpenCV models with tangential, prism or tilt terms, and for the purely radial lenses
``RADIAL_NEWTON_STEPS`` or a single one where the start's relative error, measured on the fit's
own samples, is below ``ONE_STEP_START_ERR``. For the OpenCV models without tilt the distortion
and its 2×2 Jacobian are written out in closed form (``_opencv_value_and_jac``), for the others
they come from forward-mode autodiff. The steps run in a ``lax.fori_loop`` whose carry is the
point as one complex array ``x + iy``: the loop body is one element-wise loop evaluating the
distortion and its Jacobian once per point (two real arrays make XLA emit one loop per
coordinate, each evaluating them; outside a loop it splits the complex array back into them).
A point is *accepted* when the verdict of ``solve_inverse`` holds at the result (residual
``≤ tol·max(1, |p_d|)``, ``det D′ > 0`` — taken at the last Newton iterate with a relative
margin ``DET_MARGIN`` —, finite) and, in addition, its ``|p_d|`` is inside the fitted range
below the sampled fold and its solution within the radius of the sampled fold, so that it is
the branch's preimage (the one ``solve_inverse`` returns), and its residual is below
``ACCEPT_TOL·tol``, where ``solve_inverse`` itself stops, so that it is as accurate. Every other
point is solved again by ``solve_inverse``, in compacted chunks of ``fallback_capacity(n)``
points, inside a ``lax.cond`` taken only when such a point exists, so results and flags are
those of the safeguarded solver wherever the fast path does not settle a point
(``docs/undistortion.md``).

The fisheye model's θ equation ``θ_d(θ) = |p_d|`` is one-dimensional and is fitted (``θ/θ_d``
in ``θ_d²``) and solved the same way (:func:`solve_theta_batch`).

Gradients with respect to the targets and the coefficients come from the implicit function
theorem (``jax.lax.custom_root``) with the per-point 2×2 (or 1×1) Jacobian, as in
``solve_inverse``.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcal.models.lens import Division, LensModel, OpenCV, Pinhole, RationalRadial
from jaxcal.models.undistort import solve_inverse

GRID_SIZE = 2048  # samples of r_d(r): uniform in atan r to find the fold, then uniform in r
START_DEGREE = 16  # degree of the Chebyshev interpolant of r/r_d (the start)
NEWTON_STEPS = 3  # after the start when the lens has terms that are not radial
# (tangential: start error ~1e-3 → 1e-6 → 1e-12 → rounding)
RADIAL_NEWTON_STEPS = 2  # purely radial lenses and the fisheye θ: start error ≤ ~1e-6 → rounding
ONE_STEP_START_ERR = 1e-10  # ... one step where the start's measured relative error is below it
ACCEPT_TOL = 1e-3  # accepted where the residual is below 1e-3·tol (where solve_inverse stops)
DET_MARGIN = 1e-4  # det D' ≥ DET_MARGIN·|D'|_F² at the last Newton iterate to accept
_T_MAX = 1.55  # atan r of the last coarse sample (r ≈ 48)
_NODE_NEWTON = 3  # Newton steps refining the radius of each interpolation node


def _chebyshev_fit_matrix(degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Chebyshev points of the first kind ``t_k = cos(π(k + ½)/(d + 1))`` on ``[−1, 1]`` and the
    ``(d + 1, d + 1)`` matrix taking values at them to the monomial coefficients (ascending
    powers of ``t``) of the interpolating polynomial (Trefethen 2013, ch. 3-4)."""
    d = degree
    k = np.arange(d + 1)
    t = np.cos(np.pi * (k + 0.5) / (d + 1))
    j = np.arange(d + 1)[:, None]
    to_cheb = 2.0 / (d + 1) * np.cos(np.pi * j * (k[None, :] + 0.5) / (d + 1))
    to_cheb[0] *= 0.5
    cheb_to_mono = np.zeros((d + 1, d + 1))
    for i in range(d + 1):
        mono = np.polynomial.chebyshev.cheb2poly(np.eye(d + 1)[i])
        cheb_to_mono[: mono.size, i] = mono
    return t, cheb_to_mono @ to_cheb


_NODES, _VALUES_TO_MONOMIALS = _chebyshev_fit_matrix(START_DEGREE)


def fallback_capacity(n: int) -> int:
    """Points re-solved by the safeguarded solver without solving all ``n`` (static)."""
    return min(n, max(64, n // 32))


def _branch(r: Array, rd: Array, ok: Array) -> tuple[Array, Array]:
    """On samples ``rd = r_d(r)`` (increasing ``r``, ``ok`` where valid): the mask of the
    samples before the first invalid or non-increasing one (the branch) and the index of the
    last of them (at least 1)."""
    inc = jnp.concatenate([jnp.ones((1,), bool), rd[1:] > rd[:-1]])
    good = jnp.cumprod((ok & inc).astype(jnp.int32)).astype(bool)
    return good, jnp.maximum(jnp.sum(good) - 1, 1)


class _Start:
    """The start polynomial ``s(v)`` (monomial coefficients in ``t = 2v/v_hi − 1``), the upper
    end ``v_hi`` of its range, the largest sampled ``r_d`` on the branch (the fold's, when the
    samples reach it), a radius below which the branch extends and ``err``, the largest
    relative error ``|r_d·s(v) − r|/r`` of the start over the samples in its range."""

    def __init__(self, mono, v_hi, rd_fold, r_fold):
        self.mono, self.v_hi, self.rd_fold, self.r_fold = mono, v_hi, rd_fold, r_fold
        self.err = jnp.inf

    def newton_steps(self, steps: int | None) -> int | Array:
        """``steps`` if given, else ``RADIAL_NEWTON_STEPS`` or one step where the measured
        error ``err`` is below ``ONE_STEP_START_ERR`` (Newton's error after one step is
        ``~κ·err²``, ``κ = |r r_d″/(2 r_d′)|`` of order one away from the fold: far below the
        acceptance threshold; a point it does not settle goes to the fallback)."""
        if steps is not None:
            return steps
        return jnp.where(self.err <= ONE_STEP_START_ERR, 1, RADIAL_NEWTON_STEPS)

    def __call__(self, v: Array) -> Array:
        t = jnp.minimum(v * (2.0 / self.v_hi) - 1.0, 1.0)
        acc = self.mono[-1]
        for k in range(START_DEGREE - 1, -1, -1):
            acc = acc * t + self.mono[k]
        return acc


def _fit_start(
    fwd: Callable[[Array], Array],
    valid: Callable[[Array, Array], Array],
    coarse: Array,
    v_need: Array,
    even: bool,
) -> _Start:
    """Fit ``s = r/fwd(r)`` on the branch of ``fwd`` (``r ↦ r_d``, increasing from 0) as a
    polynomial in ``v = r_d²`` (``even``) or ``v = r_d``, over ``[0, min(v_need, v_fold)]``.

    ``coarse``: increasing radii where the fold is looked for (the range ends at the first
    coarse sample reaching ``v_need`` or at the fold); ``valid(r, r_d)``: where a sample is on
    the lens's domain (finite, positive radial factor)."""
    rd = fwd(coarse)
    good, last = _branch(coarse, rd, valid(coarse, rd))
    r_fold_c = coarse[last]
    rd_need = jnp.sqrt(v_need) if even else v_need
    reach = jnp.argmax((rd >= rd_need) | (coarse >= r_fold_c))
    r_hi = jnp.where(coarse[reach] > 0, coarse[reach], r_fold_c)
    r = jnp.linspace(0.0, 1.0, GRID_SIZE, dtype=coarse.dtype) * r_hi
    rd = fwd(r)
    good, last = _branch(r, rd, valid(r, rd))
    r_fold, rd_fold = r[last], rd[last]
    # solutions may lie beyond r_hi (tangential terms): the branch ends at the coarse fold
    # unless the fine samples reach the fold
    r_branch = jnp.where(last < GRID_SIZE - 1, r_fold, r_fold_c)
    v_fold = rd_fold * rd_fold if even else rd_fold
    # fmin: a NaN v_need (a NaN target) gives the branch's whole range
    v_hi = jnp.maximum(jnp.fmin(v_need, v_fold), 1e-12 * jnp.maximum(v_fold, 1e-300))
    v_nodes = v_hi * (0.5 * (jnp.asarray(_NODES, coarse.dtype) + 1.0))
    rd_nodes = jnp.sqrt(v_nodes) if even else v_nodes
    j = jnp.arange(r.shape[0], dtype=r.dtype)
    xp = jnp.where(good, rd, rd_fold + j + 1.0)  # increasing; the tail is never interpolated
    # linear interpolation of r at the nodes; the interval by comparison with every sample
    # (a (nodes × samples) compare: cheaper on the CPU than jnp.interp's sequential search)
    k = jnp.clip(jnp.sum(xp[None, :] <= rd_nodes[:, None], axis=1) - 1, 0, r.shape[0] - 2)
    w = jnp.clip((rd_nodes - xp[k]) / (xp[k + 1] - xp[k]), 0.0, 1.0)
    r_good = jnp.where(good, r, r_fold)
    rn = r_good[k] + w * (r_good[k + 1] - r_good[k])
    for _ in range(_NODE_NEWTON):
        val, der = jax.jvp(fwd, (rn,), (jnp.ones_like(rn),))
        rn = jnp.clip(rn - (val - rd_nodes) / der, 0.0, r_fold)
    s = rn / fwd(rn)
    mono = jnp.asarray(_VALUES_TO_MONOMIALS, coarse.dtype) @ s
    start = _Start(mono, v_hi, rd_fold, r_branch)
    # the start's error on the fine samples inside its range (exact pairs r, r_d)
    v = rd * rd if even else rd
    inside = good & (r > 0) & (v <= v_hi)
    rel = jnp.abs(rd * start(jnp.where(inside, v, 0.0)) - r) / jnp.where(inside, r, 1.0)
    start.err = jnp.max(jnp.where(inside, rel, 0.0))  # NaN (a NaN sample) counts as large
    return start


def _with_fallback(state, ok, solve_one, capacity):
    """Replace the entries ``~ok`` of ``state`` (a tuple of per-point arrays, leading axis N,
    whose first, ``p``, holds each such point's target) by ``solve_one``'s (vmapped over those
    targets), ``capacity`` points at a time (compacted); nothing is solved (one reduction, a
    ``lax.cond``) when no point fails."""
    n = ok.shape[0]

    def cond(carry):
        return jnp.any(carry[1])

    def body(carry):
        st, todo = carry
        (idx,) = jnp.nonzero(todo, size=capacity, fill_value=n)
        new = jax.vmap(solve_one)(st[0].at[idx].get(mode="fill", fill_value=0.0))
        st = jax.tree.map(lambda a, b: a.at[idx].set(b.astype(a.dtype), mode="drop"), st, new)
        return st, todo.at[idx].set(False, mode="drop")

    def loop(st):
        return jax.lax.while_loop(cond, body, (st, ~ok))[0]

    return jax.lax.cond(jnp.any(~ok), loop, lambda st: st, state)


def _settle(p, res2, ok, target, steps, solve_one):
    """The per-point outputs ``(p, aux)`` of the fast path (``p`` (N, ...) at the last Newton
    iterate, ``res2`` the squared residual there, ``ok`` where it is accepted), the points
    ``~ok`` solved again by ``solve_one`` (:func:`_with_fallback`).

    The accepted points are converged, so the fast path's state is two arrays, ``p`` where
    accepted and the target elsewhere (what the fallback starts from), and the residual where
    accepted and NaN elsewhere; ``ok`` is read back from the latter. XLA fuses cheap
    producers into each consumer, so the fewer arrays the verdict leaves, the fewer times it is
    evaluated per point; and no other copy of the targets is made for the fallback."""
    n = ok.shape[0]
    mask = ok.reshape(ok.shape + (1,) * (p.ndim - 1))
    # the square root last (an expensive operation with several users, which XLA evaluates
    # once into an array), then the rest read from it
    res = jnp.sqrt(jnp.where(ok, res2, jnp.nan))
    ok = ~jnp.isnan(res)
    p = jnp.where(ok.reshape(mask.shape), p, target)
    it = jnp.full((n,), steps, jnp.int32)
    p, it, conv, res = _with_fallback((p, it, ok, res), ok, solve_one, fallback_capacity(n))
    return p, _aux(it, conv, res)


def _autodiff_value_and_jac(model, coeffs: Array):
    """``(x, y) ↦ (xd, yd, ∂xd/∂x, ∂xd/∂y, ∂yd/∂x, ∂yd/∂y)`` (each (N,)) of ``model.distort``
    by forward mode with one tangent per coordinate (a point's output depends on that point
    only). Coordinates are separate arrays so that the compiled loops read contiguous memory."""

    def fun(x, y):
        pd = model.distort(coeffs, jnp.stack([x, y], axis=-1))
        return pd[..., 0], pd[..., 1]

    def value_and_jac(x, y):
        one = jnp.ones_like(x)
        (xd, yd), (a, c) = jax.jvp(lambda u: fun(u, y), (x,), (one,))
        _, (b, d) = jax.jvp(lambda v: fun(x, v), (y,), (one,))
        return xd, yd, a, b, c, d

    return fun, value_and_jac


def _opencv_value_and_jac(n: int, c: Array):
    """Closed-form ``OpenCV(n).distort`` (``n ≤ 12``, no tilt) and its Jacobian on separate
    coordinate arrays, the formula of ``docs/conventions.md`` (``cv2.projectPoints``): with
    ``ρ = x² + y²``, ``L = (1 + k1ρ + k2ρ² + k3ρ³)/(1 + k4ρ + k5ρ² + k6ρ³)``,
    ``xd = xL + 2p1xy + p2(ρ + 2x²) + s1ρ + s2ρ²`` and the like, ``∂xd/∂x = L + 2x²L′ + 2p1y +
    6p2x + 2x(s1 + 2s2ρ)``, ``L′ = dL/dρ``. The same values as ``OpenCV.distort`` to rounding."""
    k1, k2, p1, p2 = c[0], c[1], c[2], c[3]
    k3 = c[4] if n >= 5 else 0.0

    def radial(rho):
        num = 1 + rho * (k1 + rho * (k2 + rho * k3))
        dnum = k1 + rho * (2 * k2 + 3 * k3 * rho)
        if n < 8:
            return num, dnum
        inv_den = 1 / (1 + rho * (c[5] + rho * (c[6] + rho * c[7])))
        L = num * inv_den
        return L, (dnum - L * (c[5] + rho * (2 * c[6] + 3 * c[7] * rho))) * inv_den

    def extra(x, y, rho):
        xy2 = 2 * x * y
        dx = p1 * xy2 + p2 * (rho + 2 * x * x)
        dy = p1 * (rho + 2 * y * y) + p2 * xy2
        if n >= 12:
            dx = dx + rho * (c[8] + c[9] * rho)
            dy = dy + rho * (c[10] + c[11] * rho)
        return dx, dy

    def fun(x, y):
        rho = x * x + y * y
        L, _ = radial(rho)
        dx, dy = extra(x, y, rho)
        return x * L + dx, y * L + dy

    def value_and_jac(x, y):
        rho = x * x + y * y
        L, dL = radial(rho)
        dx, dy = extra(x, y, rho)
        g = 2 * dL
        a = L + x * x * g + 2 * p1 * y + 6 * p2 * x
        b = x * y * g + 2 * p1 * x + 2 * p2 * y
        cc, d = b, L + y * y * g + 6 * p1 * y + 2 * p2 * x
        if n >= 12:
            gx = 2 * (c[8] + 2 * c[9] * rho)
            gy = 2 * (c[10] + 2 * c[11] * rho)
            a, b, cc, d = a + gx * x, b + gx * y, cc + gy * x, d + gy * y
        return x * L + dx, y * L + dy, a, b, cc, d

    return fun, value_and_jac


def _even_radial(model: LensModel) -> bool:
    """Whether the model's radial factor is a function of ``r²`` (then ``r/r_d`` is smooth in
    ``r_d²``)."""
    if isinstance(model, RationalRadial):
        return model.variable == "r2"
    return isinstance(model, (OpenCV, Division, Pinhole))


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
        OpenCV models with tangential, prism or tilt terms, and for the purely radial lenses
        ``RADIAL_NEWTON_STEPS`` or one where the start is measured accurate enough
        (:meth:`_Start.newton_steps`).
    """
    even = _even_radial(model)
    c_ng = jax.lax.stop_gradient(coeffs)
    t_ng = jax.lax.stop_gradient(target)
    tx, ty = t_ng[:, 0], t_ng[:, 1]
    u = tx * tx + ty * ty
    closed_form = isinstance(model, OpenCV) and model.n <= 12
    if closed_form:
        fun, value_and_jac = _opencv_value_and_jac(model.n, c_ng)
    else:
        fun, value_and_jac = _autodiff_value_and_jac(model, c_ng)
    u_max = jnp.max(u, initial=0.0)  # NaN if a target is: _fit_start then fits to the fold

    def fwd(r):
        return r * model.radial_factor(c_ng, r)

    def valid(r, rd):
        return jnp.isfinite(rd) & (rd > 0) | (r == 0)

    coarse = jnp.tan(jnp.linspace(0.0, _T_MAX, GRID_SIZE, dtype=target.dtype))
    start = _fit_start(fwd, valid, coarse, u_max if even else jnp.sqrt(u_max), even)
    if steps is None and isinstance(model, OpenCV):
        # radial only when the tangential, prism and tilt coefficients are zero
        nonradial = [i for i in range(model.n) if i in (2, 3) or i >= 8]
        steps = jnp.where(
            jnp.all(c_ng[jnp.asarray(nonradial)] == 0), start.newton_steps(None), NEWTON_STEPS
        )
    else:
        steps = start.newton_steps(steps)

    def newton(i, z):
        # (x, y) as one complex array, the loop's carry: one loop per step evaluates the
        # distortion and its Jacobian once per point (two real arrays would make XLA emit a
        # loop per coordinate, each evaluating them)
        x, y = jnp.real(z), jnp.imag(z)
        xd, yd, a, b, c, d = value_and_jac(x, y)
        ex, ey = xd - tx, yd - ty
        det = a * d - b * c
        if closed_form:  # divisions or the reciprocal: the same speed here, within noise
            x, y = x - (d * ex - b * ey) / det, y - (a * ey - c * ex) / det
        else:
            inv_det = 1 / det
            x, y = x - (d * ex - b * ey) * inv_det, y - (a * ey - c * ex) * inv_det
        # det D' at the result is that at the last Newton iterate up to a relative change of
        # its distance (~1e-6 or less when accepted): a margin keeps the sign certain; a
        # point failing it leaves the last step as NaN (not finite: not accepted)
        det_ok = (det > DET_MARGIN * (a * a + b * b + c * c + d * d)) | (i < steps - 1)
        return jax.lax.complex(jnp.where(det_ok, x, jnp.nan), y)

    def solve(_g, _x0):
        v = u if even else jnp.sqrt(u)
        s = start(v)
        z = jax.lax.fori_loop(0, steps, newton, jax.lax.complex(tx * s, ty * s))
        x, y = jnp.real(z), jnp.imag(z)
        xd, yd = fun(x, y)
        ex, ey = xd - tx, yd - ty
        res2 = ex * ex + ey * ey
        scale2 = jnp.maximum(1.0, u)
        finite = jnp.isfinite(x) & jnp.isfinite(y)
        conv = (res2 <= tol * tol * scale2) & finite
        settled = res2 <= (ACCEPT_TOL * tol) ** 2 * scale2
        rd_f = start.rd_fold
        ok = conv & settled & (v < (rd_f * rd_f if even else rd_f))
        ok = ok & (x * x + y * y < start.r_fold * start.r_fold)
        return _settle(jnp.stack([x, y], axis=-1), res2, ok, t_ng, steps, one)

    def one(tg):
        sol = solve_inverse(lambda z: model.distort(c_ng, z), tg, None, max_iter, tol)
        return sol.p, sol.iterations, sol.converged, sol.residual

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
    steps: int | None = None,
):
    """Solve the fisheye equation ``theta_d(coeffs, θ) = target`` (N,) for ``θ`` on its
    increasing branch; returns ``(θ, converged, residual, iterations)`` (N,) as the 2-D
    solver of ``(θ_d(θ), 0)`` defines them (``det = θ_d′(θ)``). ``θ_d`` is odd in ``θ``, so
    ``θ/θ_d`` is fitted in ``θ_d²``. ``steps``: fixed Newton steps (static); by default
    ``RADIAL_NEWTON_STEPS`` or one (:meth:`_Start.newton_steps`)."""
    c_ng = jax.lax.stop_gradient(coeffs)
    t_ng = jax.lax.stop_gradient(target)
    u = t_ng * t_ng
    u_max = jnp.max(u, initial=0.0)

    def fwd(th):
        return theta_d(c_ng, th)

    def valid(th, td):
        return jnp.isfinite(td) & (td > 0) | (th == 0)

    coarse = jnp.linspace(0.0, jnp.pi, GRID_SIZE, dtype=target.dtype)
    start = _fit_start(fwd, valid, coarse, u_max, True)
    steps = start.newton_steps(steps)

    def newton(i, t):
        f, der = jax.jvp(fwd, (t,), (jnp.ones_like(t),))
        t = t - (f - t_ng) / der
        # the last step's derivative decides acceptance (a failure leaves NaN: not finite)
        return jnp.where((der > DET_MARGIN) | (i < steps - 1), t, jnp.nan)

    def solve(_g, _x0):
        t = jax.lax.fori_loop(0, steps, newton, t_ng * start(u))
        e = fwd(t) - t_ng
        res2 = e * e
        scale2 = jnp.maximum(1.0, u)
        conv = (res2 <= tol * tol * scale2) & jnp.isfinite(t)
        settled = res2 <= (ACCEPT_TOL * tol) ** 2 * scale2
        ok = conv & settled & (t_ng < start.rd_fold) & (t < start.r_fold)
        return _settle(t, res2, ok, t_ng, steps, one)

    def fun2(x):
        return jnp.stack([theta_d(c_ng, x[0]), x[1]])

    def one(tg):
        sol = solve_inverse(fun2, jnp.stack([tg, jnp.zeros_like(tg)]), None, max_iter, tol)
        return sol.p[0], sol.iterations, sol.converged, sol.residual

    def f_root(t):
        return theta_d(coeffs, t) - target

    def tangent_solve(g, y):
        return y / g(jnp.ones_like(y))

    t, aux = jax.lax.custom_root(f_root, t_ng, solve, tangent_solve, has_aux=True)
    return (t, *_unaux(aux))
