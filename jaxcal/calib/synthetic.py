"""Seeded synthetic calibration data: a board seen from random poses that fill the image."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal.geometry import so3
from jaxcal.models import Camera, project, unproject


@dataclasses.dataclass(frozen=True)
class SyntheticProblem:
    """Ground truth and observations.

    Attributes:
      camera: the true camera.
      image_size: (width, height).
      object_points, image_points: per-view lists, (N, 3) board points and (N, 2) pixels
        (with noise of ``noise_px`` standard deviation per coordinate).
      rvecs, tvecs: (V, 3) true ``T_cam_board``.
      noise_px: the noise level used.
    """

    camera: Camera
    image_size: tuple[int, int]
    object_points: list
    image_points: list
    rvecs: np.ndarray
    tvecs: np.ndarray
    noise_px: float


def board_points(cols: int, rows: int, square: float) -> np.ndarray:
    """(cols·rows, 3) inner-corner grid in the board frame, row-major with x fastest (OpenCV)."""
    ii, jj = np.meshgrid(np.arange(cols), np.arange(rows))
    return np.stack([ii.ravel() * square, jj.ravel() * square, np.zeros(ii.size)], axis=1)


@jax.jit
def _candidates(camera, uv, tilt_vec, spin, dist, obj, centre):
    """Rays through the pixels ``uv``, board rotations, projected corners and validity."""
    rays, ok = unproject(camera, uv)
    spin_vec = jnp.stack([jnp.zeros_like(spin), jnp.zeros_like(spin), spin], axis=-1)
    R = so3.exp(tilt_vec) @ so3.exp(spin_vec)
    t = rays * dist[:, None] - jnp.einsum("bij,j->bi", R, centre)
    p_cam = jnp.einsum("bij,nj->bni", R, obj) + t[:, None, :]
    front = jnp.all(p_cam[..., 2] > 0.05 * dist[:, None], axis=1)
    q = project(camera, p_cam)
    return rays, R, q, ok & front


def synthetic_problem(
    camera: Camera,
    image_size: tuple[int, int],
    n_views: int = 20,
    board: tuple[int, int] = (10, 7),
    square: float = 0.03,
    noise_px: float = 0.0,
    seed: int = 0,
    max_tilt_deg: float = 45.0,
    region: float = 1.0,
    board_fraction: tuple[float, float] = (0.25, 0.6),
) -> SyntheticProblem:
    """Views of a ``board`` (inner corners cols × rows) at random poses, every corner in the image.

    Args:
      camera: true camera (any model).
      image_size: (width, height).
      n_views: number of views.
      board: inner corners (cols, rows); square: square size (board units).
      noise_px: Gaussian noise per pixel coordinate.
      seed: random seed.
      max_tilt_deg: largest tilt of the board away from facing the camera.
      region: board centres are drawn in the central ``region`` fraction of the image (1 = the
        whole image; 0.5 = the board is only seen in the central half).
      board_fraction: the board's apparent width as a fraction of the image width (range).
    """
    rng = np.random.default_rng(seed)
    w, h = image_size
    obj = board_points(board[0], board[1], square)
    centre = obj.mean(axis=0)
    width = obj[:, 0].max() - obj[:, 0].min()
    fx = float(camera.intrinsics[0])
    rvecs, tvecs, imgs = [], [], []
    batch = 64
    for _attempt in range(max(50, 10 * n_views)):
        if len(rvecs) >= n_views:
            break
        uv = np.stack(
            [
                (w - 1) / 2 + rng.uniform(-0.5, 0.5, batch) * region * w,
                (h - 1) / 2 + rng.uniform(-0.5, 0.5, batch) * region * h,
            ],
            axis=1,
        )
        frac = rng.uniform(*board_fraction, batch)
        axis = rng.normal(size=(batch, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        tilt = np.radians(rng.uniform(0, max_tilt_deg, batch))
        spin = rng.uniform(-np.pi, np.pi, batch)
        rays, R, q, ok = _candidates(
            camera,
            jnp.asarray(uv),
            jnp.asarray(axis * tilt[:, None]),
            jnp.asarray(spin),
            jnp.asarray(fx * width / (frac * w)),
            jnp.asarray(obj),
            jnp.asarray(centre),
        )
        q, ok, R = np.asarray(q), np.asarray(ok), np.asarray(R)
        margin = 2.0
        inside = (
            ok
            & np.all(np.isfinite(q), axis=(1, 2))
            & np.all((q[..., 0] > margin) & (q[..., 0] < w - 1 - margin), axis=1)
            & np.all((q[..., 1] > margin) & (q[..., 1] < h - 1 - margin), axis=1)
        )
        for k in np.nonzero(inside)[0]:
            if len(rvecs) >= n_views:
                break
            dist = fx * width / (frac[k] * w)
            t = np.asarray(rays[k]) * dist - R[k] @ centre
            rvecs.append(np.asarray(so3.log(jnp.asarray(R[k]))))
            tvecs.append(t)
            qk = q[k]
            imgs.append(qk + rng.normal(scale=noise_px, size=qk.shape) if noise_px > 0 else qk)
    if len(rvecs) < n_views:
        raise RuntimeError("synthetic_problem: could not place the board; loosen the settings")
    return SyntheticProblem(
        camera,
        (int(w), int(h)),
        [obj.copy() for _ in imgs],
        imgs,
        np.array(rvecs),
        np.array(tvecs),
        float(noise_px),
    )
