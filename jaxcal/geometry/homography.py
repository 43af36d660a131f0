"""Planar homographies: normalised DLT (Hartley), application, input validation.

``dst ~ H @ [src, 1]``: ``H`` maps homogeneous source points to homogeneous destination points
(the convention of OpenCV's ``cv2.findHomography(src, dst)``).

Reference: R. Hartley, "In defense of the eight-point algorithm", PAMI 1997 (normalisation);
Hartley & Zisserman, *Multiple View Geometry*, 2nd ed., algorithm 4.2 (normalised DLT).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from jaxcal._errors import InputError
from jaxcal._small_linalg import null_vector, solve3

__all__ = [
    "find_homography",
    "find_homographies_host",
    "apply_homography",
    "validate_homography_input",
]

# Ratio of the smallest to the largest singular value of the centred points below which a point
# set is treated as collinear.
COLLINEAR_RTOL = 1e-9


def _normalisation(p: Array, w: Array) -> Array:
    """Hartley similarity ``T`` taking the weighted points to centroid 0, mean distance √2."""
    wsum = jnp.sum(w)
    c = jnp.sum(w[:, None] * p, axis=0) / wsum
    d = p - c[None, :]
    dist2 = jnp.sum(d * d, axis=-1)
    dist = jnp.sqrt(jnp.where(dist2 > 0.0, dist2, 1.0))
    dist = jnp.where(dist2 > 0.0, dist, 0.0)
    mean_dist = jnp.sum(w * dist) / wsum
    s = jnp.sqrt(2.0) / jnp.where(mean_dist > 0.0, mean_dist, 1.0)
    return jnp.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def _dlt_rows(xp, x, y, u, v):
    """The two DLT rows (..., 9) of each correspondence ``(x, y) -> (u, v)``, ``xp`` = jnp or np
    (Hartley & Zisserman, eq. 4.3, third row dropped)."""
    z, o = xp.zeros_like(x), xp.ones_like(x)
    r1 = xp.stack([z, z, z, -x, -y, -o, v * x, v * y, v], axis=-1)
    return r1, xp.stack([x, y, o, z, z, z, -u * x, -u * y, -u], axis=-1)


def find_homography(src: ArrayLike, dst: ArrayLike, mask: ArrayLike | None = None) -> Array:
    """Homography ``H`` with ``dst ~ H @ [src, 1]`` by the normalised DLT.

    Both point sets are normalised (Hartley: centroid at 0, mean distance √2, using only the
    masked-in points), the 2N×9 DLT system ``A h = 0`` is built with masked-out rows zeroed, ``h``
    is its smallest right singular vector (:func:`jaxcal._small_linalg.null_vector`), ``H`` is
    denormalised and scaled so ``H[2, 2] = 1``.
    This is the algebraic least-squares solution: OpenCV's ``findHomography(src, dst, 0)`` starts
    from the same DLT and then refines the reprojection error, so the two agree exactly on
    noise-free data and closely on noisy data.

    Pure ``jnp``: jits and vmaps. Validate host-side with :func:`validate_homography_input`;
    with fewer than 4 masked-in points the result is meaningless.

    Args:
      src: ``(N, 2)`` source points (e.g. board coordinates).
      dst: ``(N, 2)`` destination points (e.g. pixels).
      mask: ``(N,)`` bool, ``True`` for points to use; default all.

    Returns:
      ``H``: ``(3, 3)``, ``H[2, 2] = 1``.
    """
    src = jnp.asarray(src, dtype=jnp.float64)
    dst = jnp.asarray(dst, dtype=jnp.float64)
    n = src.shape[0]
    w = jnp.ones((n,)) if mask is None else jnp.asarray(mask).astype(jnp.float64)
    Ts = _normalisation(src, w)
    Td = _normalisation(dst, w)
    ones = jnp.ones((n, 1))
    xs = jnp.concatenate([src, ones], axis=1) @ Ts.T
    xd = jnp.concatenate([dst, ones], axis=1) @ Td.T
    r1, r2 = _dlt_rows(jnp, xs[:, 0], xs[:, 1], xd[:, 0], xd[:, 1])
    A = jnp.concatenate([r1 * w[:, None], r2 * w[:, None], jnp.zeros((1, 9))], axis=0)
    Hn = null_vector(A).reshape(3, 3)
    H = solve3(Td, Hn @ Ts)
    return H / H[2, 2]


def apply_homography(H: ArrayLike, p: ArrayLike) -> Array:
    """``H @ [p, 1]`` dehomogenised.

    ``H (..., 3, 3)``, ``p (..., 2)`` (broadcast) ``-> (..., 2)``.
    """
    H = jnp.asarray(H, dtype=jnp.float64)
    p = jnp.asarray(p, dtype=jnp.float64)
    ph = jnp.concatenate([p, jnp.ones(p.shape[:-1] + (1,))], axis=-1)
    q = jnp.einsum("...ij,...j->...i", H, ph)
    return q[..., :2] / q[..., 2:]


def validate_homography_input(
    src: ArrayLike, dst: ArrayLike, mask: ArrayLike | None = None
) -> None:
    """Host-side checks before :func:`find_homography`; raises :class:`jaxcal.InputError`.

    Checks: both ``(N, 2)`` with the same ``N``; at least 4 (masked-in) points; all finite;
    neither point set collinear (smallest/largest singular value of the centred points
    ``< COLLINEAR_RTOL``).
    """
    src_np = np.asarray(src, dtype=np.float64)
    dst_np = np.asarray(dst, dtype=np.float64)
    for name, arr in (("src", src_np), ("dst", dst_np)):
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise InputError(f"{name}: expected shape (N, 2), received {arr.shape}")
    if src_np.shape[0] != dst_np.shape[0]:
        raise InputError(
            f"src, dst: expected the same number of points, received {src_np.shape[0]} and "
            f"{dst_np.shape[0]}"
        )
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != (src_np.shape[0],):
            raise InputError(f"mask: expected shape ({src_np.shape[0]},), received {m.shape}")
        src_np, dst_np = src_np[m], dst_np[m]
    if src_np.shape[0] < 4:
        raise InputError(f"src, dst: expected at least 4 points, received {src_np.shape[0]}")
    for name, arr in (("src", src_np), ("dst", dst_np)):
        bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
        if bad.size:
            raise InputError(f"{name}: expected finite values, point(s) {bad.tolist()} are not")
        c = arr - arr.mean(axis=0)
        sv = np.linalg.svd(c, compute_uv=False)
        if sv[0] == 0.0 or sv[-1] < COLLINEAR_RTOL * sv[0]:
            raise InputError(
                f"{name}: expected points in general position, received collinear points"
            )


def _hartley_host(p: np.ndarray) -> np.ndarray:
    """Hartley similarities (V, 3, 3) taking each of the (V, N, 2) point sets to centroid 0 and
    mean distance √2."""
    c = p.mean(axis=1)
    d = np.linalg.norm(p - c[:, None], axis=2).mean(axis=1)
    s = np.where(d > 0, math.sqrt(2.0) / np.where(d > 0, d, 1.0), 1.0)
    T = np.zeros((p.shape[0], 3, 3))
    T[:, 0, 0] = T[:, 1, 1] = s
    T[:, 0, 2], T[:, 1, 2] = -s * c[:, 0], -s * c[:, 1]
    T[:, 2, 2] = 1.0
    return T


def find_homographies_host(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """:func:`find_homography` of a stack of point sets, in NumPy on the host (never traced):
    ``src``, ``dst`` (V, N, 2) → ``H`` (V, 3, 3), ``H[2, 2] = 1``, every point used.

    The same normalised DLT, for screening the data before anything is compiled (the parallel
    board planes test of :mod:`jaxcal.calib.problem`).
    """
    Ts, Td = _hartley_host(src), _hartley_host(dst)
    x = src[..., 0] * Ts[:, 0, 0, None] + Ts[:, 0, 2, None]
    y = src[..., 1] * Ts[:, 1, 1, None] + Ts[:, 1, 2, None]
    u = dst[..., 0] * Td[:, 0, 0, None] + Td[:, 0, 2, None]
    v = dst[..., 1] * Td[:, 1, 1, None] + Td[:, 1, 2, None]
    A = np.concatenate(_dlt_rows(np, x, y, u, v), axis=1)
    _, _, vt = np.linalg.svd(A, full_matrices=False)
    H = np.linalg.solve(Td, vt[:, -1].reshape(-1, 3, 3) @ Ts)
    return H / H[:, 2:, 2:]
