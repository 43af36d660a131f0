"""Seeded synthetic calibration data: a board seen from random poses that fill the image."""

from __future__ import annotations

import dataclasses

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
    tries = 0
    while len(rvecs) < n_views:
        tries += 1
        if tries > 200 * n_views:
            raise RuntimeError("synthetic_problem: could not place the board; loosen the settings")
        u = (w - 1) / 2 + (rng.uniform(-0.5, 0.5)) * region * w
        v = (h - 1) / 2 + (rng.uniform(-0.5, 0.5)) * region * h
        ray, ok = unproject(camera, jnp.array([u, v]))
        if not bool(ok):
            continue
        ray = np.asarray(ray)
        frac = rng.uniform(*board_fraction)
        dist = fx * width / (frac * w)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        tilt = np.radians(rng.uniform(0, max_tilt_deg))
        spin = rng.uniform(-np.pi, np.pi)
        # board z axis points away from the camera, then tilted
        R = np.asarray(so3.exp(axis * tilt)) @ np.asarray(so3.exp(np.array([0.0, 0.0, spin])))
        t = ray * dist - R @ centre
        p_cam = obj @ R.T + t
        if np.any(p_cam[:, 2] <= 0.05 * dist):
            continue
        q = np.asarray(project(camera, jnp.asarray(p_cam)))
        margin = 2.0
        if not (np.all(np.isfinite(q)) and np.all(q[:, 0] > margin) and np.all(q[:, 0] < w - 1 - margin)
                and np.all(q[:, 1] > margin) and np.all(q[:, 1] < h - 1 - margin)):
            continue
        rvecs.append(np.asarray(so3.log(jnp.asarray(R))))
        tvecs.append(t)
        imgs.append(q + rng.normal(scale=noise_px, size=q.shape) if noise_px > 0 else q)
    return SyntheticProblem(camera, (int(w), int(h)), [obj.copy() for _ in imgs], imgs,
                            np.array(rvecs), np.array(tvecs), float(noise_px))
