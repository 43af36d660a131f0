"""Refinement of ``(X, Z)`` by the reprojection error of the board corners through the chain.

The chain predicts each camera pose from the robot: eye-in-hand
``T_cam_target_i = X⁻¹ T_base_gripper_i⁻¹ Z`` (``X = T_gripper_cam``, ``Z = T_base_target``),
eye-to-hand ``T_cam_target_i = Z⁻¹ T_base_gripper_i X`` (``X = T_gripper_target``,
``Z = T_base_cam``). The board corners are projected with :func:`jaxcal.models.project`, and
Levenberg–Marquardt minimises the pixel residuals over right perturbations of ``X`` and ``Z``
(12 unknowns; the intrinsics stay fixed). The camera's own pose estimates are not used: this is
the "chain reprojection error" of ``opencv_handeye_reference.json``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from jaxcal._errors import InputError
from jaxcal.geometry import se3
from jaxcal.models import project

__all__ = ["ReprojectionResult", "chain_camera_poses", "chain_residuals", "refine_reprojection"]


def chain_camera_poses(X, Z, T_base_gripper, setup: str = "eye-in-hand"):
    """Predicted ``T_cam_target_i`` ``(n, 4, 4)`` from the robot poses and ``(X, Z)``."""
    Tb = jnp.asarray(T_base_gripper)
    if setup == "eye-in-hand":
        return se3.inverse(X)[None] @ se3.inverse(Tb) @ Z[None]
    return se3.inverse(Z)[None] @ Tb @ X[None]


def chain_residuals(xi, args):
    """Pixel residuals ``(n·P·2,)`` (zero where ``mask`` is False) at perturbation ``xi``."""
    X0, Z0, Tb, camera, obj, img, mask, setup = args
    X = X0 @ se3.exp(xi[:6])
    Z = Z0 @ se3.exp(xi[6:])
    T = chain_camera_poses(X, Z, Tb, setup)
    p_cam = se3.act(T[:, None], obj)
    r = (project(camera, p_cam) - img) * mask[..., None]
    return r.reshape(-1)


@dataclass(frozen=True)
class ReprojectionResult:
    """Refined ``X``, ``Z``; RMS pixel error before and after; per-view RMS; success flag."""

    X: np.ndarray
    Z: np.ndarray
    rms_px_initial: float
    rms_px: float
    per_view_rms_px: np.ndarray
    converged: bool


_SOLVER = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10)


@partial(jax.jit, static_argnames=("setup",))
def _run(X0, Z0, Tb, camera, obj, img, mask, setup):
    args = (X0, Z0, Tb, camera, obj, img, mask, setup)
    sol = optx.least_squares(
        chain_residuals, _SOLVER, jnp.zeros(12), args=args, max_steps=100, throw=False
    )
    r0 = chain_residuals(jnp.zeros(12), args)
    r = chain_residuals(sol.value, args)
    return sol.value, r0, r, sol.result == optx.RESULTS.successful


def refine_reprojection(
    X0,
    Z0,
    T_base_gripper,
    camera,
    object_points,
    image_points,
    mask=None,
    setup: str = "eye-in-hand",
) -> ReprojectionResult:
    """LM on the chain reprojection error of all board corners.

    Args:
      X0, Z0: ``(4, 4)`` initial transforms (e.g. a :class:`~jaxcal.handeye.HandEyeResult`'s).
      T_base_gripper: ``(n, 4, 4)`` robot poses.
      camera: a :class:`jaxcal.models.Camera` (fixed intrinsics and distortion).
      object_points: ``(n, P, 3)`` or ``(P, 3)`` board corners in the target frame (metres).
      image_points: ``(n, P, 2)`` detected corners, pixels.
      mask: ``(n, P)`` bool, True for detected corners; default all.
      setup: "eye-in-hand" or "eye-to-hand".

    Returns:
      :class:`ReprojectionResult`.
    """
    Tb = np.asarray(T_base_gripper, dtype=np.float64)
    img = np.asarray(image_points, dtype=np.float64)
    obj = np.asarray(object_points, dtype=np.float64)
    if obj.ndim == 2:
        obj = np.broadcast_to(obj, img.shape[:2] + (3,))
    if img.ndim != 3 or img.shape[0] != Tb.shape[0] or obj.shape[:2] != img.shape[:2]:
        raise InputError(
            f"object_points, image_points: expected (n, P, 3) and (n, P, 2) with n = "
            f"{Tb.shape[0]} robot poses, received {obj.shape} and {img.shape}"
        )
    m = np.ones(img.shape[:2]) if mask is None else np.asarray(mask, dtype=np.float64)
    xi, r0, r, ok = _run(
        jnp.asarray(X0),
        jnp.asarray(Z0),
        jnp.asarray(Tb),
        camera,
        jnp.asarray(obj),
        jnp.asarray(img),
        jnp.asarray(m),
        setup,
    )
    X = np.asarray(jnp.asarray(X0) @ se3.exp(xi[:6]))
    Z = np.asarray(jnp.asarray(Z0) @ se3.exp(xi[6:]))
    cnt = m.sum()
    rr = np.asarray(r).reshape(img.shape)
    per_view = np.sqrt((rr**2).sum(axis=(1, 2)) / np.maximum(m.sum(axis=1), 1))
    return ReprojectionResult(
        X,
        Z,
        float(np.sqrt(np.sum(np.asarray(r0) ** 2) / cnt)),
        float(np.sqrt(np.sum(rr**2) / cnt)),
        per_view,
        bool(ok),
    )
