"""SO(3): rotation vectors (Rodrigues), rotation matrices and unit quaternions.

Every function takes arrays with any leading batch axes ``...`` and works in float64.

Conventions (``docs/conventions.md``):

- a rotation vector ``rvec = θ·axis`` with ``θ ∈ [0, π]`` (as OpenCV's ``cv2.Rodrigues``);
- a quaternion is ``(w, x, y, z)``, scalar first, Hamilton product; ``to_quaternion`` returns
  ``w ≥ 0``;
- ``R`` acts on column vectors: ``p_a = R_a_b @ p_b``.

Small-angle branches use the double-``where`` trick: the unused branch of a ``jnp.where`` is
evaluated at a safe argument so its (discarded) gradient is finite, which keeps gradients finite at
zero angle.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

__all__ = [
    "hat",
    "vee",
    "exp",
    "log",
    "from_quaternion",
    "to_quaternion",
    "quaternion_multiply",
    "quaternion_conjugate",
    "rotate",
    "angle_between",
    "exp_host",
    "log_host",
]

# θ² below which exp uses its Taylor series (θ < 1e-4: the dropped θ⁶ term is below 1e-27).
_EXP_TAYLOR_THETA2 = 1e-8
# sin²θ below which log uses its Taylor series in sin θ (when cos θ > 0).
_LOG_TAYLOR_SIN2 = 1e-8
# cos θ below which log reads the axis from the symmetric part of R (θ > ~154°).
_LOG_SYMMETRIC_COS = -0.9


def _f64(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=jnp.float64)


def hat(w: ArrayLike) -> Array:
    """Skew-symmetric matrix of a 3-vector: ``hat(w) @ p = w × p``.

    Args:
      w: ``(..., 3)``.

    Returns:
      ``(..., 3, 3)``.
    """
    w = _f64(w)
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def vee(K: ArrayLike) -> Array:
    """Inverse of :func:`hat` on the skew part: ``((K − Kᵀ)/2)ˇ``, ``(..., 3, 3) -> (..., 3)``."""
    K = _f64(K)
    return 0.5 * jnp.stack(
        [K[..., 2, 1] - K[..., 1, 2], K[..., 0, 2] - K[..., 2, 0], K[..., 1, 0] - K[..., 0, 1]], -1
    )


def _eye_like(x: Array) -> Array:
    return jnp.broadcast_to(jnp.eye(3, dtype=x.dtype), x.shape[:-1] + (3, 3))


def exp(rvec: ArrayLike) -> Array:
    """Rotation matrix of a rotation vector (Rodrigues' formula).

    ``R = I + (sin θ/θ) K + ((1 − cos θ)/θ²) K²`` with ``K = hat(rvec)``, ``θ = |rvec|``; a Taylor
    series below θ = 1e-4 keeps values and gradients exact and finite at θ = 0.
    Same as ``cv2.Rodrigues(rvec)`` and scipy's ``Rotation.from_rotvec(rvec).as_matrix()``.

    Args:
      rvec: ``(..., 3)`` radians.

    Returns:
      ``R``: ``(..., 3, 3)``.
    """
    rvec = _f64(rvec)
    theta2 = jnp.sum(rvec * rvec, axis=-1)
    small = theta2 < _EXP_TAYLOR_THETA2
    t2 = jnp.where(small, 1.0, theta2)
    t = jnp.sqrt(t2)
    half_sin = jnp.sin(0.5 * t)
    a = jnp.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - theta2 / 24.0 + theta2**2 / 720.0, 2.0 * half_sin**2 / t2)
    K = hat(rvec)
    return _eye_like(rvec) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def log(R: ArrayLike) -> Array:
    """Rotation vector of a rotation matrix, ``θ ∈ [0, π]`` (inverse of :func:`exp`).

    ``θ = atan2(|v|, (tr R − 1)/2)`` with ``v = vee(R)`` (``= sin θ · axis``). Three branches:
    a Taylor series in ``sin θ`` near identity (finite gradients at θ = 0), ``θ/sin θ · v`` in
    between, and for ``cos θ < −0.9`` the axis from the symmetric part
    ``(R + Rᵀ)/2 − cos θ I = (1 − cos θ) a aᵀ`` (its largest column), signed by ``v``, so that
    angles near π keep full precision. At θ = π exactly, either of ``±π·axis`` may be returned.
    Same as ``cv2.Rodrigues(R)`` and scipy's ``Rotation.from_matrix(R).as_rotvec()``.

    Args:
      R: ``(..., 3, 3)`` rotation matrices.

    Returns:
      ``rvec``: ``(..., 3)`` radians.
    """
    R = _f64(R)
    v = vee(R)
    c = jnp.clip(0.5 * (jnp.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    s2 = jnp.sum(v * v, axis=-1)

    use_sym = c < _LOG_SYMMETRIC_COS
    use_taylor = (s2 < _LOG_TAYLOR_SIN2) & ~use_sym
    s = jnp.sqrt(jnp.where(use_taylor | use_sym, 1.0, s2))
    # asin(s)/s = 1 + s²/6 + 3s⁴/40 + ...   (θ = asin(s) when cos θ > 0)
    factor = jnp.where(use_taylor, 1.0 + s2 / 6.0 + 3.0 * s2**2 / 40.0, jnp.arctan2(s, c) / s)
    r_general = factor[..., None] * v

    # Symmetric branch: only evaluated with a safe input when not used.
    eye = _eye_like(v)
    B = 0.5 * (R + jnp.swapaxes(R, -1, -2)) - c[..., None, None] * eye
    B = jnp.where(use_sym[..., None, None], B, eye)
    diag = jnp.diagonal(B, axis1=-2, axis2=-1)
    k = jnp.argmax(diag, axis=-1)
    col = jnp.take_along_axis(B, k[..., None, None], axis=-1)[..., 0]
    axis = col / jnp.sqrt(jnp.sum(col * col, axis=-1))[..., None]
    sign = jnp.where(jnp.sum(axis * v, axis=-1) < 0.0, -1.0, 1.0)
    theta_sym = jnp.arctan2(jnp.sqrt(jnp.where(use_sym, s2, 1.0)), jnp.where(use_sym, c, 0.0))
    r_sym = (sign * theta_sym)[..., None] * axis

    return jnp.where(use_sym[..., None], r_sym, r_general)


def from_quaternion(q: ArrayLike) -> Array:
    """Rotation matrix of a quaternion ``(w, x, y, z)``; ``q`` is normalised first.

    Args:
      q: ``(..., 4)`` wxyz, nonzero.

    Returns:
      ``R``: ``(..., 3, 3)``; ``R(q) = R(−q)``.
    """
    q = _f64(q)
    q = q / jnp.sqrt(jnp.sum(q * q, axis=-1))[..., None]
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def to_quaternion(R: ArrayLike) -> Array:
    """Unit quaternion ``(w, x, y, z)`` with ``w ≥ 0`` of a rotation matrix.

    Shepperd's method: of ``1 + tr R``, ``1 + 2R₀₀ − tr R``, ``1 + 2R₁₁ − tr R``,
    ``1 + 2R₂₂ − tr R`` (= 4w², 4x², 4y², 4z²) the largest (≥ 1) gives one component by a square
    root and the others by division, which is accurate for every rotation.

    Args:
      R: ``(..., 3, 3)``.

    Returns:
      ``q``: ``(..., 4)`` wxyz, unit norm, ``w ≥ 0``.
    """
    R = _f64(R)
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    d = jnp.stack([1 + tr, 1 + 2 * r00 - tr, 1 + 2 * r11 - tr, 1 + 2 * r22 - tr], -1)
    k = jnp.argmax(d, axis=-1)
    # The chosen entry is ≥ 1; clamping keeps the unused candidates finite.
    h = 0.5 * jnp.sqrt(jnp.maximum(d, 1e-3))  # |w|, |x|, |y|, |z| candidates
    f = 0.25 / h
    sw, sx, sy = r21 - r12, r02 - r20, r10 - r01
    pxy, pxz, pyz = r01 + r10, r02 + r20, r12 + r21
    cand = jnp.stack(
        [
            jnp.stack([h[..., 0], sw * f[..., 0], sx * f[..., 0], sy * f[..., 0]], -1),
            jnp.stack([sw * f[..., 1], h[..., 1], pxy * f[..., 1], pxz * f[..., 1]], -1),
            jnp.stack([sx * f[..., 2], pxy * f[..., 2], h[..., 2], pyz * f[..., 2]], -1),
            jnp.stack([sy * f[..., 3], pxz * f[..., 3], pyz * f[..., 3], h[..., 3]], -1),
        ],
        -2,
    )
    q = jnp.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
    q = jnp.where(q[..., :1] < 0.0, -q, q)
    return q / jnp.sqrt(jnp.sum(q * q, axis=-1))[..., None]


def quaternion_multiply(q1: ArrayLike, q2: ArrayLike) -> Array:
    """Hamilton product ``q1 ⊗ q2`` of wxyz quaternions: ``R(q1 ⊗ q2) = R(q1) R(q2)``.

    Args:
      q1, q2: ``(..., 4)`` wxyz (broadcast against each other).

    Returns:
      ``(..., 4)`` wxyz (sign not normalised).
    """
    q1, q2 = _f64(q1), _f64(q2)
    w1, x1, y1, z1 = (q1[..., i] for i in range(4))
    w2, x2, y2, z2 = (q2[..., i] for i in range(4))
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def quaternion_conjugate(q: ArrayLike) -> Array:
    """Conjugate ``(w, −x, −y, −z)``: the inverse rotation of a unit quaternion. ``(..., 4)``."""
    q = _f64(q)
    return jnp.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def rotate(R: ArrayLike, p: ArrayLike) -> Array:
    """``R @ p`` for points: ``R (..., 3, 3)``, ``p (..., 3)`` (broadcast) ``-> (..., 3)``."""
    R, p = _f64(R), _f64(p)
    return jnp.einsum("...ij,...j->...i", R, p)


def angle_between(R1: ArrayLike, R2: ArrayLike) -> Array:
    """Angle (radians, ``[0, π]``) of the relative rotation ``R1ᵀ R2``.

    Computed as ``atan2(|vee(R1ᵀR2)|, (tr(R1ᵀR2) − 1)/2)``, accurate for small and large angles.

    Args:
      R1, R2: ``(..., 3, 3)`` (broadcast).

    Returns:
      ``(...)`` radians.
    """
    R1, R2 = _f64(R1), _f64(R2)
    D = jnp.swapaxes(R1, -1, -2) @ R2
    v = vee(D)
    c = 0.5 * (jnp.trace(D, axis1=-2, axis2=-1) - 1.0)
    s2 = jnp.sum(v * v, axis=-1)
    s = jnp.sqrt(jnp.where(s2 > 0.0, s2, 1.0))
    s = jnp.where(s2 > 0.0, s, 0.0)
    return jnp.arctan2(s, c)


# ----------------------------------------------------------------------------- host (NumPy)


def exp_host(r: np.ndarray) -> np.ndarray:
    """NumPy :func:`exp` for host-side code (no JAX dispatch): rotation vectors (…, 3),
    radians → (…, 3, 3)."""
    r = np.asarray(r, np.float64)
    th = np.linalg.norm(r, axis=-1)[..., None, None]
    K = np.zeros(r.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -r[..., 2], r[..., 1], -r[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    small = th < 1e-8
    a = np.where(small, 1.0, np.sin(th) / np.where(small, 1.0, th))
    b = np.where(small, 0.5, (1 - np.cos(th)) / np.where(small, 1.0, th) ** 2)
    return np.eye(3) + a * K + b * (K @ K)


def log_host(R: np.ndarray) -> np.ndarray:
    """NumPy :func:`log` for host-side code: (…, 3, 3) → rotation vectors, angles in [0, π].

    ``θ = atan2(|w|/2, (tr R − 1)/2)`` with ``w`` the vector of ``R − Rᵀ`` (accurate at small
    angles, unlike ``arccos``); near π the axis comes from the symmetric part of R, its sign
    from ``w``."""
    R = np.asarray(R, np.float64)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    s = np.linalg.norm(w, axis=-1) / 2
    th = np.arctan2(s, c)
    small = s < 1e-8
    scale = np.where(small, 0.5 * (1 + s * s / 6), th / np.where(small, 1.0, 2 * s))
    out = w * scale[..., None]
    flat, Rf, wf, thf = out.reshape(-1, 3), R.reshape(-1, 3, 3), w.reshape(-1, 3), th.ravel()
    for i in np.flatnonzero(np.ravel(c) < -0.9):  # θ > ~154°: w is small and inaccurate
        S = (Rf[i] + Rf[i].T) / 2 - np.ravel(c)[i] * np.eye(3)  # ∝ a·aᵀ
        a = S[:, np.argmax(np.diag(S))]
        a = a / np.linalg.norm(a)
        flat[i] = thf[i] * (a if a @ wf[i] >= 0 else -a)
    return out
