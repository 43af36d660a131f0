"""SE(3): rigid transforms as 4×4 homogeneous matrices.

``T_a_b`` maps a point in frame ``b`` to frame ``a``: ``p_a = R_a_b p_b + t_a_b``
(``docs/conventions.md``); ``compose(T_a_b, T_b_c) = T_a_c``. Every function takes leading batch
axes ``...`` and works in float64.

Tangent vectors ``xi`` are ordered **translation part first**: ``xi = (rho, omega)``, ``rho`` (3,
length units) and ``omega`` (3, radians), with ``exp(xi) = [[exp_so3(omega), V(omega) rho],
[0, 1]]`` and ``V = I + ((1 − cos θ)/θ²) K + ((θ − sin θ)/θ³) K²`` (the left Jacobian of SO(3)).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from jaxcal.geometry import so3

__all__ = [
    "from_rotation_translation",
    "rotation",
    "translation",
    "from_rvec_tvec",
    "to_rvec_tvec",
    "compose",
    "inverse",
    "act",
    "exp",
    "log",
]

_TAYLOR_THETA2 = 1e-8  # θ² below which the V coefficients use their Taylor series


def _f64(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=jnp.float64)


def from_rotation_translation(R: ArrayLike, t: ArrayLike) -> Array:
    """``T = [[R, t], [0, 1]]``.

    ``R (..., 3, 3)``, ``t (..., 3)`` (broadcast) ``-> (..., 4, 4)``.
    """
    R, t = _f64(R), _f64(t)
    batch = jnp.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    R = jnp.broadcast_to(R, batch + (3, 3))
    t = jnp.broadcast_to(t, batch + (3,))
    top = jnp.concatenate([R, t[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0]), batch + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def rotation(T: ArrayLike) -> Array:
    """Rotation block ``R`` of ``T``: ``(..., 4, 4) -> (..., 3, 3)``."""
    return _f64(T)[..., :3, :3]


def translation(T: ArrayLike) -> Array:
    """Translation ``t`` of ``T``: ``(..., 4, 4) -> (..., 3)``."""
    return _f64(T)[..., :3, 3]


def from_rvec_tvec(rvec: ArrayLike, tvec: ArrayLike) -> Array:
    """``T = [[Rodrigues(rvec), tvec], [0, 1]]`` from OpenCV's ``rvec, tvec``, ``(..., 3)`` each."""
    return from_rotation_translation(so3.exp(rvec), tvec)


def to_rvec_tvec(T: ArrayLike) -> tuple[Array, Array]:
    """OpenCV's ``(rvec, tvec)`` of ``T``, each ``(..., 3)``; ``|rvec| ∈ [0, π]``."""
    return so3.log(rotation(T)), translation(T)


def compose(T_a_b: ArrayLike, T_b_c: ArrayLike) -> Array:
    """``T_a_c = T_a_b @ T_b_c`` (broadcast over leading axes)."""
    return _f64(T_a_b) @ _f64(T_b_c)


def inverse(T: ArrayLike) -> Array:
    """Closed-form inverse ``[[Rᵀ, −Rᵀ t], [0, 1]]`` (``T_b_a`` from ``T_a_b``). ``(..., 4, 4)``."""
    R, t = rotation(T), translation(T)
    Rt = jnp.swapaxes(R, -1, -2)
    return from_rotation_translation(Rt, -so3.rotate(Rt, t))


def act(T: ArrayLike, p: ArrayLike) -> Array:
    """``p_a = R p_b + t``: ``T (..., 4, 4)``, ``p (..., 3)`` (broadcast) ``-> (..., 3)``."""
    return so3.rotate(rotation(T), p) + translation(T)


def _v_coefficients(theta2: Array) -> tuple[Array, Array, Array]:
    """``(1−cos θ)/θ², (θ−sin θ)/θ³`` and ``(1 − (θ/2)cot(θ/2))/θ²`` with safe small-θ series."""
    small = theta2 < _TAYLOR_THETA2
    t2 = jnp.where(small, 1.0, theta2)
    t = jnp.sqrt(t2)
    b = jnp.where(small, 0.5 - theta2 / 24.0 + theta2**2 / 720.0, 2.0 * jnp.sin(0.5 * t) ** 2 / t2)
    c = jnp.where(
        small, 1.0 / 6.0 - theta2 / 120.0 + theta2**2 / 5040.0, (t - jnp.sin(t)) / (t2 * t)
    )
    half = 0.5 * t
    d = jnp.where(
        small,
        1.0 / 12.0 + theta2 / 720.0 + theta2**2 / 30240.0,
        (1.0 - half * jnp.cos(half) / jnp.sin(half)) / t2,
    )
    return b, c, d


def exp(xi: ArrayLike) -> Array:
    """Exponential map of a twist ``xi = (rho, omega)`` (translation part first).

    Args:
      xi: ``(..., 6)``: ``rho`` (length) then ``omega`` (radians).

    Returns:
      ``T``: ``(..., 4, 4)``.
    """
    xi = _f64(xi)
    rho, omega = xi[..., :3], xi[..., 3:]
    b, c, _ = _v_coefficients(jnp.sum(omega * omega, axis=-1))
    K = so3.hat(omega)
    eye = jnp.broadcast_to(jnp.eye(3), K.shape)
    V = eye + b[..., None, None] * K + c[..., None, None] * (K @ K)
    return from_rotation_translation(so3.exp(omega), so3.rotate(V, rho))


def log(T: ArrayLike) -> Array:
    """Logarithm of ``T``: ``xi = (rho, omega)``, ``|omega| ∈ [0, π]``, inverse of :func:`exp`.

    ``omega = so3.log(R)``, ``rho = V⁻¹ t`` with ``V⁻¹ = I − K/2 + ((1 − (θ/2)cot(θ/2))/θ²) K²``.

    Args:
      T: ``(..., 4, 4)``.

    Returns:
      ``xi``: ``(..., 6)``.
    """
    omega = so3.log(rotation(T))
    _, _, d = _v_coefficients(jnp.sum(omega * omega, axis=-1))
    K = so3.hat(omega)
    eye = jnp.broadcast_to(jnp.eye(3), K.shape)
    V_inv = eye - 0.5 * K + d[..., None, None] * (K @ K)
    return jnp.concatenate([so3.rotate(V_inv, translation(T)), omega], axis=-1)
