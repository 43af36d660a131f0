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
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from jaxcal.geometry import se3, so3

__all__ = ["RefineResult", "geometric_residuals", "refine_geometric", "covariance"]


def geometric_residuals(xi: jax.Array, args) -> jax.Array:
    """Weighted residuals ``(6n,)`` at perturbation ``xi = (ξ_X, ξ_Z)`` (12,)."""
    X0, Z0, A, B, sigma = args
    X = X0 @ se3.exp(xi[:6])
    Z = Z0 @ se3.exp(xi[6:])
    D = se3.inverse(Z)[None] @ A @ X[None] @ se3.inverse(B)
    r_rot = so3.log(se3.rotation(D)) / sigma[0]
    r_t = se3.translation(D) / sigma[1]
    return jnp.concatenate([r_t, r_rot], axis=1).reshape(-1)


@dataclass(frozen=True)
class RefineResult:
    """Refined ``X``, ``Z`` (4×4), final cost ``Σ r²``, success flag, covariance of the twists.

    Attributes:
      X, Z: refined transforms.
      cost: sum of squared weighted residuals.
      converged: the solver reported success.
      covariance: ``(12, 12)`` of ``(ξ_X, ξ_Z)`` (``rho`` in length units, ``omega`` in radians)
        at the solution, scaled by the residual variance.
      sigma: ``(σ_rot [rad], σ_trans)`` weights used.
    """

    X: np.ndarray
    Z: np.ndarray
    cost: float
    converged: bool
    covariance: np.ndarray
    sigma: tuple[float, float]


_SOLVER = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12)


@partial(jax.jit, static_argnames=("max_steps",))
def _refine(X0, Z0, A, B, sigma, max_steps=200):
    args = (X0, Z0, A, B, sigma)
    sol = optx.least_squares(
        geometric_residuals, _SOLVER, jnp.zeros(12), args=args, max_steps=max_steps, throw=False
    )
    X = X0 @ se3.exp(sol.value[:6])
    Z = Z0 @ se3.exp(sol.value[6:])
    return X, Z, sol.result == optx.RESULTS.successful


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
    C, cost = _cov(
        jnp.asarray(X), jnp.asarray(Z), jnp.asarray(A_prime), jnp.asarray(B_prime), sigma
    )
    return np.asarray(C), float(cost)


AUTO_SIGMA_ROUNDS = 3


@jax.jit
def _residual_sigmas(X, Z, A, B):
    r = geometric_residuals(jnp.zeros(12), (X, Z, A, B, jnp.ones(2))).reshape(-1, 6)
    floor = 1e-12
    return jnp.array(
        [
            jnp.maximum(jnp.sqrt(jnp.mean(r[:, 3:] ** 2)), floor),
            jnp.maximum(jnp.sqrt(jnp.mean(r[:, :3] ** 2)), floor),
        ]
    )


def refine_geometric(
    X0, Z0, A_prime, B_prime, sigma: tuple[float, float] | None = None
) -> RefineResult:
    """Refine ``(X, Z)`` from ``(X0, Z0)`` by LM on the weighted SE(3) residuals.

    Args:
      X0, Z0: ``(4, 4)`` initial transforms.
      A_prime, B_prime: ``(n, 4, 4)`` poses of ``A'_i X = Z B'_i``.
      sigma: ``(σ_rot [rad], σ_trans [length unit])`` per-axis standard deviations weighting
        the residuals, or None to estimate them from the residuals (see the module docstring).

    Returns:
      :class:`RefineResult` (its ``sigma`` field holds the weights used).
    """
    A, B = jnp.asarray(A_prime), jnp.asarray(B_prime)
    X, Z = jnp.asarray(X0), jnp.asarray(Z0)
    if sigma is None:
        s = jnp.array([np.radians(0.1), 1e-3])
        for _ in range(AUTO_SIGMA_ROUNDS):
            X, Z, ok = _refine(X, Z, A, B, s)
            s = _residual_sigmas(X, Z, A, B)
    else:
        s = jnp.array([float(sigma[0]), float(sigma[1])])
        X, Z, ok = _refine(X, Z, A, B, s)
    C, cost = covariance(X, Z, A, B, float(s[0]), float(s[1]))
    return RefineResult(np.asarray(X), np.asarray(Z), cost, bool(ok), C, (float(s[0]), float(s[1])))
