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
from jaxcal.calib import core, lm, tie_matrix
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
      covariance: (P, P) ``σ²·tie·S⁻¹·tieᵀ`` (S the Gauss–Newton Schur complement, σ² below),
        as :func:`jaxcal.calib.calibrate`; zero rows/columns for fixed parameters; NaN-free only
        for an observable problem. Empty (0, 0) when not asked for.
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


def local_pose(R, t, xi):
    """``(exp(ξ[:3])·R, t + ξ[3:])``: the pose at local coordinates ξ (6,) around (R, t)."""
    return so3.exp(xi[:3]) @ R, t + xi[3:]


def residual_ssr(model: LensModel, theta, R, t, data) -> Array:
    """``Σ_v |r_v|²`` (px²) of all views, poses R (V, 3, 3), t (V, 3); ``data`` any tuple with
    ``object_points``, ``image_points`` and ``weights`` (:class:`CalibData`, ``KKTData``)."""
    res = view_residual(model)
    r = jax.vmap(lambda Rv, tv, o, q, w: res(theta, Rv, tv, o, q, w))(
        R, t, data.object_points, data.image_points, data.weights)
    return jnp.sum(r * r)


def _local_residual(model, theta, tie, x, Rv, tv, o, q, w):
    """``r_v`` of one view at local coordinates ``x = (z (P,), ξ_v (6,))``, θ = theta + tie·z."""
    R, t = local_pose(Rv, tv, x[theta.shape[0]:])
    return view_residual(model)(theta + tie @ x[: theta.shape[0]], R, t, o, q, w)


def _view_cost(model, base: _Base, x, Rv, tv, o, q, w):
    r = _local_residual(model, base.theta, base.tie, x, Rv, tv, o, q, w)
    return 0.5 * jnp.sum(r * r)


def _conditions(model, x, base: _Base, data: CalibData):
    """``F = ∇ₓ C`` at ``x = (z (P,), ξ (V, 6))`` in local coordinates, masked."""
    free = jnp.any(base.tie != 0, axis=0)

    def total(z, xi):
        per_view = jax.vmap(
            lambda x, Rv, tv, o, q, w: _view_cost(model, base, jnp.concatenate([z, x]), Rv, tv,
                                                  o, q, w)
        )(xi, base.R, base.t, data.object_points, data.image_points, data.weights)
        rp = data.prior_weight * (base.theta + base.tie @ z - data.prior_mean)
        return jnp.sum(per_view) + 0.5 * jnp.sum(rp * rp)

    gz, gxi = jax.grad(total, argnums=(0, 1))(*x)
    return jnp.where(free, gz, x[0]), jnp.where(base.view_mask[:, None], gxi, x[1])


def _hessian_blocks(model, base: _Base, data: CalibData):
    """Exact Hessian of C at x = 0 in block-arrow form: U (P,P), W (V,P,6), Vb (V,6,6)."""
    P = base.theta.shape[0]
    free = jnp.any(base.tie != 0, axis=0)

    def per_view(Rv, tv, o, q, w):
        H = jax.hessian(lambda x: _view_cost(model, base, x, Rv, tv, o, q, w))(
            jnp.zeros((P + 6,), base.theta.dtype))
        return H[:P, :P], H[:P, P:], H[P:, P:]

    Uv, W, Vb = jax.vmap(per_view)(base.R, base.t, data.object_points, data.image_points,
                                   data.weights)
    Jp = data.prior_weight[:, None] * base.tie  # the prior's residual is linear: JᵀJ exactly
    U = jnp.sum(Uv, axis=0) + Jp.T @ Jp
    U = jnp.where(free[:, None] & free[None, :], U, jnp.diag(jnp.where(free, 0.0, 1.0)))
    vm = base.view_mask
    W = jnp.where(free[None, :, None] & vm[:, None, None], W, 0.0)
    Vb = jnp.where(vm[:, None, None], Vb, jnp.eye(6, dtype=Vb.dtype))
    return U, W, Vb


def _newton_solve(model, x, base: _Base, data: CalibData, dF):
    """``(∂F/∂x)⁻¹ dF`` at the solution, by :func:`schur_solve` on the exact Hessian."""
    return schur_solve(*_hessian_blocks(model, base, data), *dF)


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


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def implicit_root(conditions, solve, y, aux, data):
    """``y``, a root of ``F = conditions(y, aux, data)`` found outside (on stop-gradient data),
    with the implicit tangent ``dy = −(∂F/∂y)⁻¹ (∂F/∂data)·d(data)``, the inverse applied by
    ``solve(y, aux, data, dF)`` (implicit function theorem; Blondel et al. 2022). ``y`` and
    ``aux`` (the expansion point, a Jacobian) carry no derivative. The rule of every implicit
    gradient of this package: calibration, stable KKT point (:mod:`jaxcal.diff.stable`),
    hand-eye (:mod:`jaxcal.diff.handeye`)."""
    return y


@implicit_root.defjvp
def _implicit_root_jvp(conditions, solve, primals, tangents):
    y, aux, data = primals
    _, dF = jax.jvp(lambda d: conditions(y, aux, d), (data,), (tangents[2],))
    return y, jax.tree_util.tree_map(jnp.negative, solve(y, aux, data, dF))


# ----------------------------------------------------------------------------- the solve


def reduced_information(
    model: LensModel, theta, R, t, data: CalibData, tie
) -> tuple[Array, Array, Array, Array]:
    """Gauss–Newton blocks at a solution: U (P,P), W (V,P,6), V (V,6,6) and the Schur complement S.

    In the tie coordinates ``z`` (``δθ = tie·δz``), fixed directions set to the identity in S;
    the prior's ``JᵀJ`` is included in U. Differentiable in every argument.
    """
    free = jnp.any(tie != 0, axis=0)
    P = theta.shape[0]

    def per_view(Rv, tv, o, q, w):
        J = jax.jacfwd(lambda x: _local_residual(model, theta, tie, x, Rv, tv, o, q, w))(
            jnp.zeros((P + 6,), theta.dtype))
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
    d0 = jax.tree_util.tree_map(sg, data)
    view_mask = jnp.any(d0.weights > 0, axis=-1)
    # the forward solve: the structured fit with the data's prior, not differentiated
    fit = core.fit_arrays(model, d0.object_points, d0.image_points, d0.weights, sg(image_size),
                          sg(tie), sg(aspect), options, None if theta0 is None else sg(theta0),
                          prior=(d0.prior_mean, d0.prior_weight))
    base = _Base(sg(fit.theta), sg(fit.R), sg(fit.t), sg(tie), view_mask)
    x0 = (jnp.zeros_like(base.theta), jnp.zeros((base.t.shape[0], 6), base.t.dtype))
    z, xi = implicit_root(functools.partial(_conditions, model),
                          functools.partial(_newton_solve, model), x0, base, data)
    theta = base.theta + base.tie @ z
    Rn, tn = jax.vmap(local_pose)(base.R, base.t, xi)
    rvecs = so3.log(Rn)
    ssr = residual_ssr(model, theta, Rn, tn, data)
    rms = jnp.sqrt(ssr / jnp.sum(data.weights))
    dof = residual_dof(jnp.sum(d0.weights > 0), jnp.sum(jnp.any(tie != 0, axis=0)),
                       jnp.sum(view_mask))
    sigma2 = ssr / jnp.maximum(dof, 1)
    cov = jnp.zeros((0, 0), theta.dtype)
    if with_covariance:
        S = reduced_information(model, theta, Rn, tn, data, tie)[3]
        moves = jnp.any(tie != 0, axis=1)
        cov = jnp.where(moves[:, None] & moves[None, :],
                        sigma2 * tie @ jnp.linalg.inv(S) @ tie.T, 0.0)
    return DiffCalibration(theta, rvecs, tn, rms, cov, fit.status, sigma2)


def make_data(
    obs_o, obs_q, weights, prior_mean=None, prior_weight=None, n_params=None
) -> CalibData:
    """Assemble a :class:`CalibData` (priors default to "none")."""
    if prior_mean is None:
        prior_mean = np.zeros((n_params,))
    if prior_weight is None:
        prior_weight = np.zeros(np.shape(prior_mean))
    return CalibData(*(jnp.asarray(a, jnp.float64)
                       for a in (obs_o, obs_q, weights, prior_mean, prior_weight)))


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
    return tie_matrix(model, ("skew",))[0]
