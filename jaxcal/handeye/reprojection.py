"""Refinement of ``(X, Z)`` by the reprojection error of the board corners through the chain.

The chain predicts each camera pose from the robot: eye-in-hand
``T_cam_target_i = X⁻¹ T_base_gripper_i⁻¹ Z`` (``X = T_gripper_cam``, ``Z = T_base_target``),
eye-to-hand ``T_cam_target_i = Z⁻¹ T_base_gripper_i X`` (``X = T_gripper_target``,
``Z = T_base_cam``). The board corners are projected with :func:`jaxcal.models.project`, and
Levenberg–Marquardt (``optimistix.LevenbergMarquardt``, as in :mod:`.refine`) minimises the
pixel residuals over right perturbations of ``X`` and ``Z`` (12 unknowns; the intrinsics stay
fixed). The camera's own pose estimates are not used: this is the "chain reprojection error".
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from jaxcal._errors import InputError
from jaxcal._status import Status, from_optimistix, status_name
from jaxcal.geometry import se3
from jaxcal.models import project

__all__ = [
    "ReprojectionResult",
    "chain_camera_poses",
    "chain_reprojection_rms",
    "chain_residuals",
    "refine_reprojection",
]


def chain_camera_poses(X, Z, T_base_gripper, setup="eye-in-hand"):
    """Predicted ``T_cam_target_i`` ``(n, 4, 4)`` from the robot poses and ``(X, Z)``.

    ``setup``: "eye-in-hand" or "eye-to-hand", or a boolean array, True for eye-to-hand (so
    one compiled program serves both).
    """
    Tb = jnp.asarray(T_base_gripper)
    if isinstance(setup, str):
        setup = setup == "eye-to-hand"
    eye_in_hand = se3.inverse(X)[None] @ se3.inverse(Tb) @ Z[None]
    eye_to_hand = se3.inverse(Z)[None] @ Tb @ X[None]
    return jnp.where(setup, eye_to_hand, eye_in_hand)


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
    """Refined ``X``, ``Z`` (4×4); RMS pixel error before and after; per-view RMS ``(n,)``;
    ``converged`` (``status == "converged"``) and ``status``, how the solve stopped (a
    :class:`jaxcal._status.Status` name, optimistix's result mapped by
    :func:`jaxcal._status.from_optimistix`)."""

    X: np.ndarray
    Z: np.ndarray
    rms_px_initial: float
    rms_px: float
    per_view_rms_px: np.ndarray
    converged: bool
    status: str


# Levenberg–Marquardt from ξ = 0, at most MAX_STEPS steps; converged when a step changes
# every component of ξ by less than TOL·(1 + |ξ_k|) and every residual by less than
# TOL·(1 + |r_j|) (optimistix's Cauchy criterion).
MAX_STEPS = 100
TOL = 1e-10
_SOLVER = optx.LevenbergMarquardt(rtol=TOL, atol=TOL)


@jax.jit
def _run(*args):
    sol = optx.least_squares(
        chain_residuals, _SOLVER, jnp.zeros(12), args=args, max_steps=MAX_STEPS, throw=False
    )
    r0 = chain_residuals(jnp.zeros(12), args)
    r = chain_residuals(sol.value, args)
    return sol.value, r0, r, from_optimistix(sol.result)


def _flag(setup: str) -> jax.Array:
    if setup not in ("eye-in-hand", "eye-to-hand"):
        raise InputError(f"setup: expected 'eye-in-hand' or 'eye-to-hand', received {setup!r}")
    return jnp.asarray(setup == "eye-to-hand")


def _prepare(X, Z, T_base_gripper, camera, object_points, image_points, mask, setup):
    """The checked arguments of :func:`chain_residuals` (device arrays), the mask and the
    image points' shape (host-side)."""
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
    X, Z, Tb, obj, img_d, m_d = (jnp.asarray(a) for a in (X, Z, Tb, obj, img, m))
    return (X, Z, Tb, camera, obj, img_d, m_d, _flag(setup)), m, img.shape


def _rms(r, m, shape):
    rr = np.asarray(r).reshape(shape)
    per_view = np.sqrt((rr**2).sum(axis=(1, 2)) / np.maximum(m.sum(axis=1), 1))
    return float(np.sqrt(np.sum(rr**2) / max(m.sum(), 1))), per_view


@jax.jit
def _residuals_at(*args):
    return chain_residuals(jnp.zeros(12), args)


def chain_reprojection_rms(
    X,
    Z,
    T_base_gripper,
    camera,
    object_points,
    image_points,
    mask=None,
    setup: str = "eye-in-hand",
) -> tuple[float, np.ndarray]:
    """RMS pixel error of the corners predicted through the chain at ``(X, Z)``, and per view.

    Arguments as :func:`refine_reprojection`. Returns ``(rms_px, per_view_rms_px (n,))``.
    """
    args, m, shape = _prepare(
        X, Z, T_base_gripper, camera, object_points, image_points, mask, setup
    )
    return _rms(_residuals_at(*args), m, shape)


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
    args, m, shape = _prepare(
        X0, Z0, T_base_gripper, camera, object_points, image_points, mask, setup
    )
    xi, r0, r, status = _run(*args)
    X = np.asarray(args[0] @ se3.exp(xi[:6]))
    Z = np.asarray(args[1] @ se3.exp(xi[6:]))
    rms0, _ = _rms(r0, m, shape)
    rms, per_view = _rms(r, m, shape)
    converged = int(status) == Status.converged
    return ReprojectionResult(X, Z, rms0, rms, per_view, converged, status_name(status))
