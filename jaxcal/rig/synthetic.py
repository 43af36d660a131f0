"""Seeded synthetic rigs: N cameras with known poses and lenses seeing a board in shared frames.

Each frame places the board in front of one camera picked at random (its centre at a random
pixel, at a random distance and tilt); every camera that sees the whole board in front of it,
inside its image and facing it, observes that frame. The result feeds
:func:`jaxcal.rig.calibrate_rig` directly and carries the truth to test against.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal.calib.synthetic import board_points
from jaxcal.models import Camera, project, unproject
from jaxcal.rig.init import rotvec_to_matrix
from jaxcal.rig.result import invert, transform

MAX_VIEW_ANGLE_DEG = 70.0  # a camera sees the board only when it faces it closer than this


@dataclasses.dataclass(frozen=True)
class SyntheticRig:
    """Truth and observations of a synthetic rig.

    Attributes:
      cameras: C true :class:`jaxcal.models.Camera`; image_sizes: C (width, height).
      T_cam_ref: (C, 4, 4) true camera poses (camera 0 the identity).
      T_ref_board: (F, 4, 4) true board poses; frame_names: F names ``"0"``, ``"1"``, ….
      views: per camera ``(object_points, image_points, image_size, frame_names)``, the
        argument of :func:`jaxcal.rig.calibrate_rig`; noise of ``noise_px`` per coordinate.
      seen: (C, F) bool.
    """

    cameras: tuple[Camera, ...]
    image_sizes: tuple[tuple[int, int], ...]
    T_cam_ref: np.ndarray
    T_ref_board: np.ndarray
    frame_names: tuple[str, ...]
    views: tuple[tuple[list, list, tuple[int, int], list], ...]
    seen: np.ndarray
    noise_px: float


def line_rig(n_cameras: int, spacing: float = 0.2, yaw_step_deg: float = 20.0) -> np.ndarray:
    """(C, 4, 4) ``T_cam_ref`` of cameras on a line along x, ``spacing`` apart, each turned by
    ``yaw_step_deg`` more than the previous about the y axis (diverging views: far cameras
    share no frame, the graph is a chain)."""
    T = []
    for c in range(n_cameras):
        R = rotvec_to_matrix(np.array([0.0, np.radians(yaw_step_deg * c), 0.0]))
        centre = np.array([spacing * c, 0.0, 0.0])  # camera centre in the reference frame
        T.append(transform(R, -R @ centre))
    T0 = T[0]
    return np.stack([Ti @ invert(T0) for Ti in T])


_project = jax.jit(project)
_unproject = jax.jit(unproject)


def _visible(camera: Camera, size, p_cam: np.ndarray, normal: np.ndarray) -> np.ndarray:
    z_ok = p_cam[..., 2].min(axis=-1) > 0.05
    centre = p_cam.mean(axis=-2)
    cos = -np.sum(normal * centre, axis=-1) / np.linalg.norm(centre, axis=-1)
    q = np.asarray(_project(camera, jnp.asarray(np.where(p_cam[..., 2:3] > 0.05, p_cam, 1.0))))
    w, h = size
    inside = np.all((q[..., 0] > 2) & (q[..., 0] < w - 3) & (q[..., 1] > 2) & (q[..., 1] < h - 3),
                    axis=-1)
    ok = z_ok & inside & np.all(np.isfinite(q), axis=(-1, -2))
    return ok & (np.abs(cos) > np.cos(np.radians(MAX_VIEW_ANGLE_DEG))), q


def _candidates(rng, cameras, image_sizes, T_cam_ref, obj, distance, max_tilt_deg, batch=256):
    """``batch`` board poses ``T_ref_board``, each in front of a random camera ``k``."""
    C = len(cameras)
    k = rng.integers(C, size=batch)
    centre = obj.mean(axis=0)
    T = np.zeros((batch, 4, 4))
    uv01 = rng.uniform(0.3, 0.7, (batch, 2))
    axis = rng.normal(size=(batch, 3))
    tilt = np.radians(rng.uniform(0, max_tilt_deg, batch))
    axis *= (tilt / np.linalg.norm(axis, axis=1))[:, None]
    spin = np.zeros((batch, 3))
    spin[:, 2] = rng.uniform(-0.3, 0.3, batch)
    R = rotvec_to_matrix(axis) @ rotvec_to_matrix(spin)
    d = rng.uniform(*distance, batch)
    for c in range(C):  # every camera unprojects the whole batch: one compiled shape
        idx = np.flatnonzero(k == c)
        ray = np.asarray(_unproject(cameras[c], jnp.asarray(uv01 * np.asarray(image_sizes[c])))[0])
        ray = ray[idx] / np.linalg.norm(ray[idx], axis=1, keepdims=True)
        t = ray * d[idx, None] - R[idx] @ centre
        T[idx] = invert(T_cam_ref[c]) @ transform(R[idx], t)
    return T, k


def synthetic_rig(
    cameras: Sequence[Camera],
    image_sizes: Sequence[tuple[int, int]],
    T_cam_ref: np.ndarray,
    n_frames: int = 24,
    *,
    board: tuple[int, int] = (8, 6),
    square: float = 0.04,
    distance: tuple[float, float] = (0.5, 1.2),
    max_tilt_deg: float = 40.0,
    noise_px: float = 0.3,
    min_views: int = 4,
    seed: int = 0,
) -> SyntheticRig:
    """A seeded rig data set (see the module docstring).

    Args:
      cameras, image_sizes, T_cam_ref: the true rig (C cameras, ``T_cam_ref`` (C, 4, 4)).
      n_frames: frames generated (more are added until every camera has ``min_views``).
      board: inner corners (cols, rows); square: square side (board units, metres here).
      distance: range of the board's distance from the camera it is placed for.
      max_tilt_deg: largest tilt of the board away from facing that camera.
      noise_px: Gaussian noise per pixel coordinate.
    """
    rng = np.random.default_rng(seed)
    C = len(cameras)
    obj = board_points(board[0], board[1], square)
    frames, seen, pixels = [], [], []
    for _round in range(50):
        T_rb, k = _candidates(rng, cameras, image_sizes, T_cam_ref, obj, distance, max_tilt_deg)
        vis, q = [], []
        for c in range(C):
            Tc = T_cam_ref[c] @ T_rb  # (B, 4, 4)
            p = np.einsum("bij,nj->bni", Tc[:, :3, :3], obj) + Tc[:, None, :3, 3]
            v, qc = _visible(cameras[c], image_sizes[c], p, Tc[:, :3, 2])
            vis.append(v)
            q.append(qc)
        vis = np.stack(vis, axis=1)  # (B, C)
        for b in np.flatnonzero(vis[np.arange(len(k)), k]):
            counts = np.sum(seen, axis=0) if seen else np.zeros(C)
            if len(frames) >= n_frames and (np.all(counts >= min_views)
                                            or not np.any(vis[b] & (counts < min_views))):
                continue
            frames.append(T_rb[b])
            seen.append(vis[b])
            pixels.append([q[c][b] for c in range(C)])
        counts = np.sum(seen, axis=0) if seen else np.zeros(C)
        if len(frames) >= n_frames and np.all(counts >= min_views):
            break
    seen_arr = np.array(seen).T
    if np.any(seen_arr.sum(axis=1) < min_views):
        raise RuntimeError("synthetic_rig: a camera could not see the board often enough")
    names = tuple(str(f) for f in range(len(frames)))
    views = []
    for c in range(C):
        idx = np.flatnonzero(seen_arr[c])
        imgs = [pixels[f][c] + rng.normal(scale=noise_px, size=pixels[f][c].shape)
                if noise_px > 0 else pixels[f][c] for f in idx]
        views.append(([obj.copy() for _ in idx], imgs, tuple(image_sizes[c]),
                      [names[f] for f in idx]))
    return SyntheticRig(tuple(cameras), tuple(map(tuple, image_sizes)), np.asarray(T_cam_ref),
                        np.stack(frames), names, tuple(views), seen_arr, float(noise_px))
