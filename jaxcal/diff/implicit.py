"""Implicit gradients of planar calibration, by the implicit function theorem.

The calibration ``(θ*, R*, t*) = argmin C`` with

    C(θ, R, t; data) = ½ Σ_v |r_v(θ, R_v, t_v; o_v, q_v, w_v)|² + ½ |π(θ; μ, π_w)|²

(``r_v`` the weighted reprojection residuals of view v, pixels; ``π = π_w ⊙ (θ − μ)`` an optional
Gaussian prior on the shared parameters) is found by the block-structured LM of
:mod:`jaxcal.calib.lm`; it is not differentiated through its iterations. Around the solution the
variables are written in local coordinates ``x = (z, ξ_1..ξ_V)``:

    θ = θ* + tie·z,    R_v = exp(ω_v)·R*_v,    t_v = t*_v + δt_v,    ξ_v = (ω_v, δt_v),

and the optimality conditions are ``F(x; data) = ∇ₓ C = 0`` at ``x = 0`` (fixed directions of the
tie matrix and empty views get the condition ``z_j = 0``, ``ξ_v = 0``). By the implicit function
theorem ``dx/d(data) = −(∂F/∂x)⁻¹ ∂F/∂(data)``. ``∂F/∂x`` is the *exact* Hessian of C in these
coordinates (residual curvature included, not the Gauss–Newton matrix): block-arrow, like the
normal matrix of the solver, so the linear system is solved by the same Schur complement
(eliminate the 6×6 pose blocks, solve the P×P reduced system, back-substitute) in O(V).

The rule is a ``jax.custom_jvp``, so ``jax.jvp``/``jacfwd`` and, by transposition,
``jax.grad``/``jacrev`` work, and everything ``vmap``s over a batch of problems. Reference: the
implicit function theorem as used for differentiable optimisation (Blondel et al., "Efficient and
Modular Implicit Differentiation", 2022); the local parameterisation of rotations is that of
the solver (``R ← exp(ω)R``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcal._errors import InputError
from jaxcal.calib import core, lm
from jaxcal.calib.result import residual_dof
from jaxcal.geometry import so3
from jaxcal.models import LensModel


class CalibData(NamedTuple):
    """The differentiable inputs of a calibration.

    Attributes:
      object_points: (V, N, 3) board points, board frame, board units.
      image_points: (V, N, 2) observed corners, pixels.
      weights: (V, N) per-point weights (0 = unused; derivatives at 0 are one-sided: a weight
        that is 0 stays out of the fit).
      prior_mean: (P,) mean of a Gaussian prior on ``θ = (fx fy cx cy skew, coeffs…)``.
      prior_weight: (P,) its square-root weights (pixels per unit of θ; 0 = no prior).
    """

    object_points: Array
    image_points: Array
    weights: Array
    prior_mean: Array
    prior_weight: Array


class DiffCalibration(NamedTuple):
    """Outputs of :func:`differentiable_calibrate` (every field differentiable).

    Attributes:
      theta: (P,) ``fx fy cx cy skew`` (pixels) then the model's coefficients.
      rvecs: (V, 3) ``T_cam_board`` rotation vectors (radians).
      tvecs: (V, 3) ``T_cam_board`` translations (board units).
      rms: () weighted RMS reprojection error ``sqrt(Σ w|e|² / Σ w)``, pixels (for 0/1 weights
        ``cv2.calibrateCamera``'s return value).
      covariance: (P, P) ``σ²·tie·S⁻¹·tieᵀ`` (S the Gauss–Newton Schur complement, σ² = Σw|e|² /
        (2·n_points − P_free − 6·n_views)), as :func:`jaxcal.calib.calibrate`; zero rows/columns
        for fixed parameters; NaN-free only for an observable problem. Empty (0, 0) when not
        asked for.
      status: () LM status (a :class:`jaxcal._status.Status` code); gradients are meaningful only
        for ``converged``.
      sigma2: () the noise variance estimate ``σ̂² = Σ w|e|² / (2·n_points − P_free − 6·n_views)``,
        px² (``sigma_px²`` of :func:`jaxcal.calib.calibrate`).
    """

    theta: Array
    rvecs: Array
    tvecs: Array
    rms: Array
    covariance: Array
    status: Array
    sigma2: Array


class _Base(NamedTuple):
    theta: Array
    R: Array
    t: Array
    tie: Array
    view_mask: Array


# ----------------------------------------------------------------------------- the cost


def view_residual(model: LensModel):
    """``res(θ, R, t, o (N,3), q (N,2), w (N,)) -> (2N,)``: ``√w·(projected − observed)``,
    :func:`jaxcal.calib.core.make_residual` with the view's arrays as arguments."""
    res = core.make_residual(model)
    return lambda theta, R, t, o, q, w: res(theta, R, t, core.ViewData(o, q, w))


def _prior_residual(theta, data: CalibData):
    return data.prior_weight * (theta - data.prior_mean)


def _local_pose(R, t, xi):
    return so3.exp(xi[:3]) @ R, t + xi[3:]


def _view_cost(model, base: _Base, z, xi, Rv, tv, o, q, w):
    theta = base.theta + base.tie @ z
    R, t = _local_pose(Rv, tv, xi)
    r = view_residual(model)(theta, R, t, o, q, w)
    return 0.5 * jnp.sum(r * r)


def _conditions(model, base: _Base, z, xi, data: CalibData):
    """``F = ∇ₓ C`` in local coordinates, masked: (P,), (V, 6)."""
    free = jnp.any(base.tie != 0, axis=0)

    def total(z, xi):
        per_view = jax.vmap(
            lambda x, Rv, tv, o, q, w: _view_cost(model, base, z, x, Rv, tv, o, q, w)
        )(xi, base.R, base.t, data.object_points, data.image_points, data.weights)
        rp = _prior_residual(base.theta + base.tie @ z, data)
        return jnp.sum(per_view) + 0.5 * jnp.sum(rp * rp)

    gz, gxi = jax.grad(total, argnums=(0, 1))(z, xi)
    gz = jnp.where(free, gz, z)
    gxi = jnp.where(base.view_mask[:, None], gxi, xi)
    return gz, gxi


def _hessian_blocks(model, base: _Base, data: CalibData):
    """Exact Hessian of C at x = 0 in block-arrow form: U (P,P), W (V,P,6), Vb (V,6,6)."""
    P = base.theta.shape[0]
    free = jnp.any(base.tie != 0, axis=0)
    z0 = jnp.zeros((P,), base.theta.dtype)

    def per_view(Rv, tv, o, q, w):
        def f(x):
            return _view_cost(model, base, x[:P], x[P:], Rv, tv, o, q, w)

        H = jax.hessian(f)(jnp.zeros((P + 6,), base.theta.dtype))
        return H[:P, :P], H[:P, P:], H[P:, P:]

    Uv, W, Vb = jax.vmap(per_view)(base.R, base.t, data.object_points, data.image_points,
                                   data.weights)
    def prior_cost(z):
        return 0.5 * jnp.sum(_prior_residual(base.theta + base.tie @ z, data) ** 2)

    Up = jax.hessian(prior_cost)(z0)
    U = jnp.sum(Uv, axis=0) + Up
    ff = free[:, None] & free[None, :]
    U = jnp.where(ff, U, jnp.diag(jnp.where(free, 0.0, 1.0)))
    vm = base.view_mask
    W = jnp.where(free[None, :, None] & vm[:, None, None], W, 0.0)
    Vb = jnp.where(vm[:, None, None], Vb, jnp.eye(6, dtype=Vb.dtype))
    return U, W, Vb


def schur_solve(U: Array, W: Array, Vb: Array, bz: Array, bxi: Array) -> tuple[Array, Array]:
    """Solve ``[[U, W], [Wᵀ, blockdiag(Vb)]] (xz, xξ) = (bz, bξ)`` by the Schur complement.

    Args:
      U: (P, P); W: (V, P, 6); Vb: (V, 6, 6); bz: (P,); bxi: (V, 6).

    Returns:
      xz (P,), xξ (V, 6).
    """
    Vinv_Wt = jnp.linalg.solve(Vb, jnp.swapaxes(W, -1, -2))  # (V, 6, P)
    Vinv_b = jnp.linalg.solve(Vb, bxi[..., None])[..., 0]  # (V, 6)
    S = U - jnp.einsum("vpk,vkq->pq", W, Vinv_Wt)
    xz = jnp.linalg.solve(S, bz - jnp.einsum("vpk,vk->p", W, Vinv_b))
    xxi = Vinv_b - jnp.einsum("vkp,p->vk", Vinv_Wt, xz)
    return xz, xxi


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _local_solution(model, base: _Base, data: CalibData):
    """The minimiser in local coordinates around ``base``: zero, with the implicit tangent."""
    P = base.theta.shape[0]
    V = base.R.shape[0]
    return jnp.zeros((P,), base.theta.dtype), jnp.zeros((V, 6), base.theta.dtype)


@_local_solution.defjvp
def _local_solution_jvp(model, primals, tangents):
    base, data = primals
    _, ddata = tangents
    out = _local_solution(model, base, data)
    z0, xi0 = out
    _, (dgz, dgxi) = jax.jvp(lambda d: _conditions(model, base, z0, xi0, d), (data,), (ddata,))
    U, W, Vb = _hessian_blocks(model, base, data)
    dz, dxi = schur_solve(U, W, Vb, dgz, dgxi)
    return out, (-dz, -dxi)


# ----------------------------------------------------------------------------- the solve


def _forward_solve(model, data: CalibData, image_size, tie, aspect, options, theta0):
    """The structured fit (:func:`jaxcal.calib.core.fit_arrays`) with the data's prior."""
    fit = core.fit_arrays(model, data.object_points, data.image_points, data.weights, image_size,
                          tie, aspect, options, theta0, prior=(data.prior_mean, data.prior_weight))
    return fit.theta, fit.R, fit.t, fit.status, jnp.any(data.weights > 0, axis=-1)


def reduced_information(
    model: LensModel, theta, R, t, data: CalibData, tie
) -> tuple[Array, Array, Array, Array]:
    """Gauss–Newton blocks at a solution: U (P,P), W (V,P,6), V (V,6,6) and the Schur complement S.

    In the tie coordinates ``z`` (``δθ = tie·δz``), fixed directions set to the identity in S;
    the prior's ``JᵀJ`` is included in U. Differentiable in every argument.
    """
    free = jnp.any(tie != 0, axis=0)
    res = view_residual(model)
    P = theta.shape[0]

    def per_view(Rv, tv, o, q, w):
        def f(x):
            Rn, tn = _local_pose(Rv, tv, x[P:])
            return res(theta + tie @ x[:P], Rn, tn, o, q, w)

        J = jax.jacfwd(f)(jnp.zeros((P + 6,), theta.dtype))
        return J[:, :P], J[:, P:]

    Jz, Jx = jax.vmap(per_view)(R, t, data.object_points, data.image_points, data.weights)
    Jp = data.prior_weight[:, None] * tie
    U = jnp.einsum("vmp,vmq->pq", Jz, Jz) + Jp.T @ Jp
    W = jnp.einsum("vmp,vmk->vpk", Jz, Jx)
    view_mask = jnp.any(data.weights > 0, axis=-1)
    Vb = jnp.einsum("vmk,vml->vkl", Jx, Jx)
    Vb = jnp.where(view_mask[:, None, None], Vb, jnp.eye(6, dtype=Vb.dtype))
    S = lm.reduced_matrix(U, W, Vb, free)
    return U, W, Vb, S


def _sigma2(data: CalibData, tie, ssr):
    free = jnp.any(tie != 0, axis=0)
    n_pts = jnp.sum(data.weights > 0)
    n_views = jnp.sum(jnp.any(data.weights > 0, axis=-1))
    return ssr / jnp.maximum(residual_dof(n_pts, jnp.sum(free), n_views), 1)


def _covariance(model, theta, R, t, data: CalibData, tie, sigma2):
    _, _, _, S = reduced_information(model, theta, R, t, data, tie)
    cov = sigma2 * tie @ jnp.linalg.inv(S) @ tie.T
    moves = jnp.any(tie != 0, axis=1)
    return jnp.where(moves[:, None] & moves[None, :], cov, 0.0)


def calibrate_from_data(
    model: LensModel,
    data: CalibData,
    image_size: Array,
    tie: Array,
    aspect: Array,
    options: lm.LMOptions = lm.LMOptions(),
    theta0: Array | None = None,
    with_covariance: bool = False,
) -> DiffCalibration:
    """:func:`differentiable_calibrate` on a :class:`CalibData` (pure, jittable, vmappable)."""
    sg = jax.lax.stop_gradient
    th, R, t, status, view_mask = _forward_solve(
        model, jax.tree_util.tree_map(sg, data), sg(image_size), sg(tie), sg(aspect), options,
        None if theta0 is None else sg(theta0))
    base = _Base(sg(th), sg(R), sg(t), sg(tie), sg(view_mask))
    z, xi = _local_solution(model, base, data)
    theta = base.theta + base.tie @ z
    Rn, tn = jax.vmap(_local_pose)(base.R, base.t, xi)
    rvecs = so3.log(Rn)
    r = jax.vmap(lambda Rv, tv, o, q, w: view_residual(model)(theta, Rv, tv, o, q, w))(
        Rn, tn, data.object_points, data.image_points, data.weights)
    ssr = jnp.sum(r * r)
    rms = jnp.sqrt(ssr / jnp.sum(data.weights))
    sigma2 = _sigma2(data, tie, ssr)
    if with_covariance:
        cov = _covariance(model, theta, Rn, tn, data, tie, sigma2)
    else:
        cov = jnp.zeros((0, 0), theta.dtype)
    return DiffCalibration(theta, rvecs, tn, rms, cov, status, sigma2)


def make_data(
    obs_o, obs_q, weights, prior_mean=None, prior_weight=None, n_params=None
) -> CalibData:
    """Assemble a :class:`CalibData` (priors default to "none")."""
    obs_o = jnp.asarray(obs_o, jnp.float64)
    obs_q = jnp.asarray(obs_q, jnp.float64)
    weights = jnp.asarray(weights, jnp.float64)
    if prior_mean is None:
        prior_mean = jnp.zeros((n_params,), jnp.float64)
    if prior_weight is None:
        prior_weight = jnp.zeros_like(jnp.asarray(prior_mean, jnp.float64))
    return CalibData(obs_o, obs_q, weights, jnp.asarray(prior_mean, jnp.float64),
                     jnp.asarray(prior_weight, jnp.float64))


def _validate(model, obs_o, obs_q, weights, tie, prior_mean, prior_weight) -> int:
    if not isinstance(model, LensModel):
        raise TypeError(f"model: expected a jaxcal LensModel, got {type(model).__name__}")
    P = 5 + model.n_coeffs
    so, sq, sw = (tuple(np.shape(a)) for a in (obs_o, obs_q, weights))
    if len(so) < 3 or so[-1] != 3:
        raise InputError(f"obs_o: expected shape (..., V, N, 3), got {so}")
    if sq[:-1] != so[:-1] or sq[-1] != 2:
        raise InputError(f"obs_q: expected shape {so[:-1] + (2,)} to match obs_o, got {sq}")
    if sw != so[:-1]:
        raise InputError(f"weights: expected shape {so[:-1]} to match obs_o, got {sw}")
    if tie is not None and tuple(np.shape(tie))[-2:] != (P, P):
        raise InputError(f"tie: expected shape ({P}, {P}) for model {model.name!r}, "
                         f"got {tuple(np.shape(tie))}")
    for name, a in (("prior_mean", prior_mean), ("prior_weight", prior_weight)):
        if a is not None and tuple(np.shape(a))[-1:] != (P,):
            raise InputError(f"{name}: expected shape ({P},) for model {model.name!r}, "
                             f"got {tuple(np.shape(a))}")
    return P


def differentiable_calibrate(
    model: LensModel,
    obs_o: Array,
    obs_q: Array,
    weights: Array,
    image_size: Array,
    tie: Array | None = None,
    aspect: Array | float = 1.0,
    *,
    prior_mean: Array | None = None,
    prior_weight: Array | None = None,
    options: lm.LMOptions = lm.LMOptions(),
    with_covariance: bool = False,
) -> DiffCalibration:
    """Calibrate from a planar target, differentiably (implicit gradients, module docstring).

    Initialises (Zhang) and refines by the structured LM exactly as
    :func:`jaxcal.calib.core.fit_arrays`; the outputs carry derivatives with respect to
    ``obs_o`` (board geometry), ``obs_q`` (corners), ``weights``, ``prior_mean`` and
    ``prior_weight`` through the optimality conditions, never through the iterations. Works
    under ``jax.grad``/``jacrev``/``jacfwd``/``jvp``, ``jax.jit`` and ``jax.vmap`` (batch over a
    leading axis of every array).

    Args:
      model: lens model (static).
      obs_o: (V, N, 3) board points (z = 0 for the initialisation), board units.
      obs_q: (V, N, 2) corners, pixels (OpenCV's pixel centres).
      weights: (V, N) point weights, 0 = unused (padding).
      image_size: (2,) width, height in pixels.
      tie: (P, P) tie matrix (:func:`jaxcal.calib.tie_matrix`; default: everything free but the
        skew, as :func:`jaxcal.calib.calibrate`'s default).
      aspect: fx/fy imposed when ``tie`` ties fx to fy.
      prior_mean, prior_weight: (P,) optional prior residuals ``prior_weight·(θ − prior_mean)``
        added to the cost (pixels), e.g. a soft focal-length guess.
      options: LM options.
      with_covariance: also return the parameter covariance (costs one more linearisation).

    Returns:
      :class:`DiffCalibration` (theta, rvecs, tvecs, rms, covariance, status).
    """
    P = _validate(model, obs_o, obs_q, weights, tie, prior_mean, prior_weight)
    if tie is None:
        tie = default_tie(model)
    data = make_data(obs_o, obs_q, weights, prior_mean, prior_weight, P)
    return calibrate_from_data(model, data, jnp.asarray(image_size, jnp.float64),
                               jnp.asarray(tie, jnp.float64), jnp.asarray(aspect, jnp.float64),
                               options, None, with_covariance)


def default_tie(model: LensModel) -> np.ndarray:
    """Everything free except the skew (:func:`jaxcal.calib.calibrate`'s default)."""
    from jaxcal.calib import tie_matrix

    return tie_matrix(model, ("skew",))[0]
