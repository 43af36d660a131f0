"""Levenberg–Marquardt refinement of ``A'_i X = Z B'_i`` on SE(3) × SE(3), and its covariance.

Parameters: right perturbations ``X = X₀ exp(ξ_X)``, ``Z = Z₀ exp(ξ_Z)`` (twists
``(rho, omega)``, :mod:`jaxcal.geometry.se3`). Residual of pose ``i``: the discrepancy
``D_i = Z⁻¹ A'_i X B'_i⁻¹`` between the constant transform and its prediction through pose i
(eye-in-hand: ``T_base_target`` through robot, hand-eye and camera), as
``(t_D/σ_trans, log_SO3(R_D)/σ_rot)``: translation in metres (``|t_D|`` is the distance between
the predicted and the estimated target positions), rotation in radians, each divided by its
standard deviation. These are the quantities of :func:`jaxcal.handeye.diagnostics.consistency`.
With ``sigma=None`` the two standard deviations are estimated from the residuals (three rounds
of refine, re-estimate), the maximum-likelihood weighting for isotropic Gaussian errors.
The covariance of ``(ξ_X, ξ_Z)`` is ``s² (JᵀJ)⁻¹`` with the Jacobian of the weighted residuals
and ``s²`` the residual variance per degree of freedom.

Two options change the estimator (``docs/handeye.md``, "Refinement"):

- ``rotation_loss="l1"``: the rotation part of each pose costs its angle ``θ_i = |log R_D|``
  instead of ``θ_i²/2``, the negative log-likelihood of the 3-D density ``∝ exp(−|ω|/b)``
  (a least-absolute-deviation fit: on the rotations alone it is the geometric median on SO(3),
  the minimiser of the mean angle). The scale is ``b = σ_rot/2`` (that density's per-axis
  standard deviation is ``2b``); estimated, ``b = mean θ_i / 3`` (its maximum likelihood).
  Minimised by the same LM on the residual ``ω_i (θ_i² + ε²)^(−1/4) √(2/b)`` (Charbonnier
  smoothing of ``|ω|``; ``ε`` is ``L1_SMOOTHING`` times the RMS angle at the start, which
  changes the cost by ``O(ε²/θ)``, and keeps the residual smooth at ``θ = 0``).
- ``decoupled=True``: the rotations ``R_X, R_Z`` from the rotation residuals alone, then the
  translations by least squares with the rotations fixed (the structure of Tsai, Park,
  Horaud and Shah); the weights then do not matter. Without it both are fitted jointly.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from jaxcal._errors import InputError
from jaxcal._status import Status, from_optimistix, status_name
from jaxcal.geometry import se3, so3

__all__ = [
    "ROTATION_LOSSES",
    "RefineResult",
    "geometric_residuals",
    "refine_geometric",
    "covariance",
    "discrepancy_residual",
    "weighted_residuals",
    "weighted_covariance",
]

ROTATION_LOSSES = ("l2", "l1")
# Charbonnier smoothing of the L1 rotation loss, relative to the RMS angle at the start.
L1_SMOOTHING = 1e-4
_ANGLE_FLOOR = 1e-15  # rad: the smoothing of exact data


def geometric_residuals(xi: jax.Array, args) -> jax.Array:
    """Weighted residuals ``(6n,)`` at perturbation ``xi = (ξ_X, ξ_Z)`` (12,)."""
    X0, Z0, A, B, sigma = args
    X = X0 @ se3.exp(xi[:6])
    Z = Z0 @ se3.exp(xi[6:])
    D = se3.inverse(Z)[None] @ A @ X[None] @ se3.inverse(B)
    r_rot = so3.log(se3.rotation(D)) / sigma[0]
    r_t = se3.translation(D) / sigma[1]
    return jnp.concatenate([r_t, r_rot], axis=1).reshape(-1)


def discrepancy_residual(D: jax.Array) -> jax.Array:
    """Unweighted residual ``(..., 6)`` ``(t_D, log R_D)`` of discrepancies ``D (..., 4, 4)``
    (metres, radians; the ``(rho, omega)`` order of the twists)."""
    return jnp.concatenate([se3.translation(D), so3.log(se3.rotation(D))], axis=-1)


def weighted_residuals(xi: jax.Array, args) -> jax.Array:
    """Whitened residuals ``(6n,)`` ``W_i r_i`` at ``xi = (ξ_X, ξ_Z)``; ``args = (X0, Z0, A, B,
    W)`` with ``W (n, 6, 6)`` (``W_iᵀW_i = Σ_r,i⁻¹``, :func:`jaxcal.handeye.weights.whitening`):
    the generalised least squares of :mod:`jaxcal.handeye.weights`."""
    X0, Z0, A, B, W = args
    X = X0 @ se3.exp(xi[:6])
    Z = Z0 @ se3.exp(xi[6:])
    D = se3.inverse(Z)[None] @ A @ X[None] @ se3.inverse(B)
    return jnp.einsum("nij,nj->ni", W, discrepancy_residual(D)).reshape(-1)


@jax.jit
def _weighted_cov(X, Z, A, B, W):
    args = (X, Z, A, B, W)
    r = weighted_residuals(jnp.zeros(12), args)
    J = jax.jacfwd(weighted_residuals)(jnp.zeros(12), args)
    return jnp.linalg.pinv(J.T @ J), jnp.sum(r * r)


def weighted_covariance(X, Z, A_prime, B_prime, W):
    """``(12, 12)`` covariance ``(J̃ᵀJ̃)⁻¹`` of ``(ξ_X, ξ_Z)`` of the whitened residuals
    (:func:`weighted_residuals`) at ``(X, Z)``, not rescaled, and the cost ``Σ|W_i r_i|²``."""
    C, cost = _weighted_cov(*(jnp.asarray(a) for a in (X, Z, A_prime, B_prime, W)))
    return np.asarray(C), float(cost)


def _l1_rotation(omega: jax.Array, b: jax.Array, eps: jax.Array) -> jax.Array:
    """``(n, 3)`` residuals with ``|r|²/2 ≈ |ω|/b`` (Charbonnier-smoothed by ``eps``)."""
    theta2 = jnp.sum(omega * omega, axis=1, keepdims=True)
    return omega * (theta2 + eps * eps) ** -0.25 * jnp.sqrt(2.0 / b)


def _l1_residuals(xi: jax.Array, args) -> jax.Array:
    """Joint residuals ``(6n,)``: translation over ``σ_trans``, rotation with the L1 loss."""
    X0, Z0, A, B, scale, eps = args
    r = geometric_residuals(xi, (X0, Z0, A, B, jnp.array([1.0, scale[1]]))).reshape(-1, 6)
    return jnp.concatenate([r[:, :3], _l1_rotation(r[:, 3:], scale[0], eps)], axis=1).reshape(-1)


def _rotation_residuals(p: jax.Array, args) -> jax.Array:
    """Rotation residuals ``(3n,)`` of ``R_X exp(p[:3])``, ``R_Z exp(p[3:])`` alone."""
    RX0, RZ0, RA, RB, l1, eps = args
    RX = RX0 @ so3.exp(p[:3])
    RZ = RZ0 @ so3.exp(p[3:])
    omega = so3.log(RZ.T[None] @ RA @ RX[None] @ jnp.swapaxes(RB, -1, -2))
    return jnp.where(l1, _l1_rotation(omega, jnp.ones(()), eps), omega).reshape(-1)


def _translation_residuals(t: jax.Array, args) -> jax.Array:
    """Translation residuals ``(3n,)`` of ``t_X + t[:3]``, ``t_Z + t[3:]`` (rotations fixed)."""
    X0, Z0, A, B = args
    X = X0.at[:3, 3].add(t[:3])
    Z = Z0.at[:3, 3].add(t[3:])
    D = se3.inverse(Z)[None] @ A @ X[None] @ se3.inverse(B)
    return se3.translation(D).reshape(-1)


@dataclass(frozen=True)
class RefineResult:
    """Refined ``X``, ``Z`` (4×4), final cost ``Σ r²``, solver status, covariance of the twists.

    Attributes:
      X, Z: refined transforms.
      cost: sum of squared weighted residuals of the Gaussian model at ``sigma`` (the
        covariance's; for the L1 loss not the cost that was minimised).
      converged: the solver reported success (``status == "converged"``).
      status: how the (last) least-squares solve stopped, a :class:`jaxcal._status.Status`
        name (optimistix's result mapped by :func:`jaxcal._status.from_optimistix`; decoupled:
        the rotation solve's unless it converged, then the translation solve's).
      covariance: ``(12, 12)`` of ``(ξ_X, ξ_Z)`` (``rho`` in length units, ``omega`` in radians)
        at the solution, scaled by the residual variance.
      sigma: ``(σ_rot [rad], σ_trans)`` weights used (decoupled: the RMS residuals per axis,
        used only for the covariance; L1: ``σ_rot = 2b``).
      rotation_loss: "l2" or "l1".
      decoupled: rotations fitted before translations.
    """

    X: np.ndarray
    Z: np.ndarray
    cost: float
    converged: bool
    status: str
    covariance: np.ndarray
    sigma: tuple[float, float]
    rotation_loss: str = "l2"
    decoupled: bool = False


TOL = 1e-12  # relative and absolute tolerance of the LM
MAX_STEPS = 200
_SOLVER = optx.LevenbergMarquardt(rtol=TOL, atol=TOL)


def _lm(fn, y0, args, max_steps):
    sol = optx.least_squares(fn, _SOLVER, y0, args=args, max_steps=max_steps, throw=False)
    return sol.value, from_optimistix(sol.result)


@partial(jax.jit, static_argnames=("fn", "max_steps"))
def _refine(fn, X0, Z0, args, max_steps):
    """LM on ``fn`` (residuals at ``(ξ_X, ξ_Z)``, arguments ``(X0, Z0, *args)``) from ξ = 0."""
    xi, status = _lm(fn, jnp.zeros(12), (X0, Z0, *args), max_steps)
    return X0 @ se3.exp(xi[:6]), Z0 @ se3.exp(xi[6:]), status


@partial(jax.jit, static_argnames=("max_steps",))
def _refine_decoupled(X0, Z0, A, B, eps, l1, max_steps=500):
    args = (X0[:3, :3], Z0[:3, :3], A[:, :3, :3], B[:, :3, :3], l1, eps)
    p, st_r = _lm(_rotation_residuals, jnp.zeros(6), args, max_steps)
    X = X0.at[:3, :3].set(X0[:3, :3] @ so3.exp(p[:3]))
    Z = Z0.at[:3, :3].set(Z0[:3, :3] @ so3.exp(p[3:]))
    t, st_t = _lm(_translation_residuals, jnp.zeros(6), (X, Z, A, B), max_steps)
    status = jnp.where(st_r == Status.converged, st_t, st_r)
    return X.at[:3, 3].add(t[:3]), Z.at[:3, 3].add(t[3:]), status


@jax.jit
def _cov(X, Z, A, B, sigma):
    args = (X, Z, A, B, sigma)
    r = geometric_residuals(jnp.zeros(12), args)
    J = jax.jacfwd(geometric_residuals)(jnp.zeros(12), args)
    dof = jnp.maximum(r.size - 12, 1)
    s2 = jnp.sum(r * r) / dof
    return s2 * jnp.linalg.pinv(J.T @ J), jnp.sum(r * r)


def covariance(X, Z, A_prime, B_prime, sigma_rot_rad: float, sigma_trans: float):
    """``(12, 12)`` covariance of ``(ξ_X, ξ_Z)`` at ``(X, Z)`` and the cost ``Σ r²``."""
    sigma = jnp.array([sigma_rot_rad, sigma_trans])
    C, cost = _cov(*(jnp.asarray(a) for a in (X, Z, A_prime, B_prime)), sigma)
    return np.asarray(C), float(cost)


AUTO_SIGMA_ROUNDS = 3
_SIGMA_FLOOR = 1e-12


@jax.jit
def _residual_scales(X, Z, A, B):
    """Scales of the unweighted residuals at ``(X, Z)``: the Gaussian ``(σ_rot, σ_trans)`` (RMS
    per axis), the ML ``(b, σ_trans)`` of the L1-rotation / Gaussian-translation model, and
    ``ε`` of the Charbonnier-smoothed L1 loss (``L1_SMOOTHING`` × the RMS angle)."""
    r = geometric_residuals(jnp.zeros(12), (X, Z, A, B, jnp.ones(2))).reshape(-1, 6)
    s_t = jnp.maximum(jnp.sqrt(jnp.mean(r[:, :3] ** 2)), _SIGMA_FLOOR)
    s_rot = jnp.maximum(jnp.sqrt(jnp.mean(r[:, 3:] ** 2)), _SIGMA_FLOOR)
    b = jnp.maximum(jnp.mean(jnp.linalg.norm(r[:, 3:], axis=1)) / 3.0, _SIGMA_FLOOR)
    rms_angle = jnp.sqrt(jnp.mean(jnp.sum(r[:, 3:] ** 2, axis=1)))
    eps = jnp.maximum(L1_SMOOTHING * rms_angle, _ANGLE_FLOOR)
    return jnp.array([s_rot, s_t]), jnp.array([b, s_t]), eps


def check_rotation_loss(rotation_loss: str) -> None:
    """Raises :class:`jaxcal.InputError` unless ``rotation_loss`` is one of ``ROTATION_LOSSES``."""
    if rotation_loss not in ROTATION_LOSSES:
        raise InputError(
            f"rotation_loss: expected one of {ROTATION_LOSSES}, received {rotation_loss!r}"
        )


def refine_geometric(
    X0,
    Z0,
    A_prime,
    B_prime,
    sigma: tuple[float, float] | None = None,
    *,
    rotation_loss: str = "l2",
    decoupled: bool = False,
) -> RefineResult:
    """Refine ``(X, Z)`` from ``(X0, Z0)`` by LM on the weighted SE(3) residuals.

    Args:
      X0, Z0: ``(4, 4)`` initial transforms.
      A_prime, B_prime: ``(n, 4, 4)`` poses of ``A'_i X = Z B'_i``.
      sigma: ``(σ_rot [rad], σ_trans [length unit])`` per-axis standard deviations weighting
        the residuals, or None to estimate them from the residuals (see the module docstring).
      rotation_loss: "l2" (squared angle, Gaussian) or "l1" (the angle itself: a
        least-absolute-deviation fit of the rotations, see the module docstring).
      decoupled: fit the rotations from the rotation residuals alone, then the translations by
        least squares with the rotations fixed (``sigma`` then only scales the covariance).

    Returns:
      :class:`RefineResult` (its ``sigma`` field holds the weights used).

    Raises:
      jaxcal.InputError: an unknown ``rotation_loss``.
    """
    check_rotation_loss(rotation_loss)
    X, Z, A, B = (jnp.asarray(a) for a in (X0, Z0, A_prime, B_prime))
    l1 = rotation_loss == "l1"
    eps = _residual_scales(X, Z, A, B)[2]
    if decoupled:
        X, Z, status = _refine_decoupled(X, Z, A, B, eps, jnp.asarray(l1))
        s = _residual_scales(X, Z, A, B)[0] if sigma is None else jnp.asarray(sigma, float)
    elif l1:
        fixed = sigma is not None
        scale = jnp.array([0.5 * float(sigma[0]), float(sigma[1])]) if fixed else None
        for _ in range(1 if fixed else AUTO_SIGMA_ROUNDS):
            if not fixed:
                scale = _residual_scales(X, Z, A, B)[1]
            X, Z, status = _refine(_l1_residuals, X, Z, (A, B, scale, eps), 500)
        s = jnp.array([2.0 * scale[0], scale[1]])
    elif sigma is None:
        s = jnp.array([np.radians(0.1), 1e-3])
        for _ in range(AUTO_SIGMA_ROUNDS):
            X, Z, status = _refine(geometric_residuals, X, Z, (A, B, s), MAX_STEPS)
            s = _residual_scales(X, Z, A, B)[0]
    else:
        s = jnp.array([float(sigma[0]), float(sigma[1])])
        X, Z, status = _refine(geometric_residuals, X, Z, (A, B, s), MAX_STEPS)
    C, cost = covariance(X, Z, A, B, float(s[0]), float(s[1]))
    return RefineResult(
        np.asarray(X),
        np.asarray(Z),
        cost,
        int(status) == Status.converged,
        status_name(status),
        C,
        (float(s[0]), float(s[1])),
        rotation_loss,
        bool(decoupled),
    )
