"""Closed-form initialisation from a planar target (Zhang 2000), written in jnp so it vmaps.

1. A homography per view, board (x, y) → pixels, by normalised DLT (masked points ignored).
2. Intrinsics from the homographies: Zhang's linear system ``v₁₂ᵀb = 0``, ``(v₁₁ − v₂₂)ᵀb = 0``
   on the image of the absolute conic ``B = K⁻ᵀK⁻¹``, with zero skew imposed. It is solved in
   pixel coordinates centred and scaled by the image size, for conditioning. When it does not
   give a valid camera (``B`` not definite, or a principal point outside the image), the fallback
   is OpenCV's choice: principal point at the image centre, focal lengths by least squares.
3. Poses ``T_cam_board`` from ``K⁻¹H`` (columns r₁, r₂, t up to scale), made orthonormal by SVD.

Reference: Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22(11), 2000.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from jaxcal._small_linalg import lstsq, null_vector, rotation_from, solve3
from jaxcal.geometry import find_homography


def homographies(object_points: Array, image_points: Array, mask: Array) -> Array:
    """(V, 3, 3) homographies mapping board (x, y, 1) to pixels, one per view."""
    return jax.vmap(find_homography)(object_points[..., :2], image_points, mask)


def _v(H: Array, i: int, j: int) -> Array:
    hi, hj = H[:, i], H[:, j]
    return jnp.stack(
        [
            hi[0] * hj[0],
            hi[0] * hj[1] + hi[1] * hj[0],
            hi[1] * hj[1],
            hi[2] * hj[0] + hi[0] * hj[2],
            hi[2] * hj[1] + hi[1] * hj[2],
            hi[2] * hj[2],
        ]
    )


def _conditioner(image_size: Array) -> Array:
    w, h = image_size[0], image_size[1]
    s = jnp.maximum(w, h)
    return jnp.array(
        [[1.0 / s, 0.0, -(w - 1) / (2 * s)], [0.0, 1.0 / s, -(h - 1) / (2 * s)], [0.0, 0.0, 1.0]]
    )


def intrinsics_zhang(Hs: Array, view_mask: Array, image_size: Array) -> tuple[Array, Array]:
    """Zhang's closed form with zero skew. Returns ``(fx, fy, cx, cy, 0)`` and a validity flag."""
    A = _conditioner(image_size)
    Hn = jnp.einsum("ij,vjk->vik", A, Hs)
    Hn = Hn / jnp.linalg.norm(Hn.reshape(Hn.shape[0], -1), axis=-1)[:, None, None]
    rows = jax.vmap(lambda H: jnp.stack([_v(H, 0, 1), _v(H, 0, 0) - _v(H, 1, 1)]))(Hn)
    rows = jnp.where(view_mask[:, None, None], rows, 0.0)
    M = jnp.concatenate([rows.reshape(-1, 6), jnp.array([[0.0, 1.0, 0, 0, 0, 0]])], axis=0)
    b = null_vector(M)
    b = jnp.where(b[0] < 0, -b, b)
    B11, B12, B22, B13, B23, B33 = b
    den = B11 * B22 - B12 * B12
    v0 = (B12 * B13 - B11 * B23) / den
    lam = B33 - (B13 * B13 + v0 * (B12 * B13 - B11 * B23)) / B11
    alpha = jnp.sqrt(lam / B11)
    beta = jnp.sqrt(lam * B11 / den)
    u0 = -B13 * alpha * alpha / lam
    Kn = jnp.array([[alpha, 0.0, u0], [0.0, beta, v0], [0.0, 0.0, 1.0]])
    K = solve3(A, Kn)
    intr = jnp.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], 0.0])
    w, h = image_size[0], image_size[1]
    valid = (
        (den > 0)
        & (lam / B11 > 0)
        & jnp.all(jnp.isfinite(intr))
        & (intr[2] > 0.1 * w)
        & (intr[2] < 0.9 * w)
        & (intr[3] > 0.1 * h)
        & (intr[3] < 0.9 * h)
        & (intr[0] > 0)
        & (intr[1] > 0)
    )
    return intr, valid


def intrinsics_centred(Hs: Array, view_mask: Array, image_size: Array) -> Array:
    """Principal point at the image centre, zero skew, ``fx, fy`` by least squares (OpenCV-like)."""
    w, h = image_size[0], image_size[1]
    cx, cy = (w - 1) / 2, (h - 1) / 2
    T = jnp.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [0.0, 0.0, 1.0]])
    Hc = jnp.einsum("ij,vjk->vik", T, Hs)

    # with K = diag(fx, fy, 1): h_iᵀ diag(a, b, 1) h_j, a = 1/fx², b = 1/fy²
    def rows(H):
        h1, h2 = H[:, 0], H[:, 1]
        r1 = jnp.array([h1[0] * h2[0], h1[1] * h2[1]]), -h1[2] * h2[2]
        r2 = (
            jnp.array([h1[0] ** 2 - h2[0] ** 2, h1[1] ** 2 - h2[1] ** 2]),
            -(h1[2] ** 2 - h2[2] ** 2),
        )
        return jnp.stack([r1[0], r2[0]]), jnp.stack([r1[1], r2[1]])

    Ar, br = jax.vmap(rows)(
        Hc / jnp.linalg.norm(Hc[:, :, :2].reshape(Hc.shape[0], -1), axis=-1)[:, None, None]
    )
    Ar = jnp.where(view_mask[:, None, None], Ar, 0.0).reshape(-1, 2)
    br = jnp.where(view_mask[:, None], br, 0.0).reshape(-1)
    ab = lstsq(Ar, br)
    f = 1.0 / jnp.sqrt(jnp.abs(ab))
    f_default = jnp.maximum(w, h)
    f = jnp.where(jnp.isfinite(f) & (ab > 0), f, f_default)
    return jnp.array([f[0], f[1], cx, cy, 0.0])


def initial_intrinsics(Hs: Array, view_mask: Array, image_size: Array) -> Array:
    """Zhang's closed form where valid, otherwise the centred fallback."""
    intr_z, ok = intrinsics_zhang(Hs, view_mask, image_size)
    intr_c = intrinsics_centred(Hs, view_mask, image_size)
    return jnp.where(ok, intr_z, intr_c)


def pose_from_homography(K: Array, H: Array) -> tuple[Array, Array]:
    """``(R, t)`` of ``T_cam_board`` from a board→pixel homography and K (board in front)."""
    M = solve3(K, H)
    scale = 2.0 / (jnp.linalg.norm(M[:, 0]) + jnp.linalg.norm(M[:, 1]))
    scale = jnp.where(M[2, 2] * scale < 0, -scale, scale)
    r1, r2, t = scale * M[:, 0], scale * M[:, 1], scale * M[:, 2]
    Rr = jnp.stack([r1, r2, jnp.cross(r1, r2)], axis=1)  # det = |r1 × r2|² > 0
    return rotation_from(Rr), t
