"""Implicit gradients of hand-eye refinement, by the implicit function theorem.

Both hand-eye refinements of :mod:`jaxcal.handeye` minimise a cost over right perturbations
``X = X* exp(ξ_X)``, ``Z = Z* exp(ξ_Z)`` (twists ``(rho, omega)``, :mod:`jaxcal.geometry.se3`)
of 12 unknowns ``ξ = (ξ_X, ξ_Z)``:

- **geometric** (:func:`jaxcal.handeye.refine.refine_geometric`):
  ``C = ½ Σ_i |r_i|²`` with ``r_i = (t_D/σ_trans, log R_D/σ_rot)``, ``D_i = Z⁻¹ A'_i X B'_i⁻¹``
  (:func:`~jaxcal.handeye.refine.geometric_residuals`);
- **chain reprojection** (:func:`jaxcal.handeye.refine_reprojection`): ``C = ½ Σ |e|²`` of the
  board corners projected through the chain base → gripper → camera
  (:func:`~jaxcal.handeye.reprojection.chain_residuals`, pixels).

The forward pass is the same Levenberg–Marquardt solve (optimistix) on ``stop_gradient`` inputs.
At its solution the optimality conditions are ``F(ξ; data) = ∇_ξ C(ξ; data) = 0`` at ``ξ = 0``,
so by the implicit function theorem ``dξ = −H⁻¹ (∂F/∂data)·d(data)`` with ``H = ∂F/∂ξ`` the
*exact* 12×12 Hessian of the cost (``jax.hessian``: residual curvature and the second-order
terms of ``exp``/``log`` included, not the Gauss–Newton ``JᵀJ``). A ``jax.custom_jvp`` carries
this rule; reverse mode transposes it, so ``jax.grad``/``jax.jacrev``/``jax.jacfwd``/``jax.jvp``,
``jax.jit`` and ``jax.vmap`` all work and nothing is unrolled. The outputs
``X = X* exp(ξ_X)``, ``Z = Z* exp(ξ_Z)``, cost, RMS and covariance are ordinary functions of
``ξ`` and the data, so their derivatives follow by the chain rule.

Derivatives are those of the local minimum the solver reached (``converged``); they do not
depend on the start ``(X0, Z0)`` (zero gradient with respect to it).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax import Array

from jaxcal._errors import InputError
from jaxcal._status import Status, from_optimistix
from jaxcal.diff.implicit import implicit_root
from jaxcal.geometry import se3
from jaxcal.handeye import poses, refine, reprojection
from jaxcal.handeye.poses import SETUPS
from jaxcal.handeye.refine import geometric_residuals
from jaxcal.handeye.reprojection import chain_residuals
from jaxcal.models import Camera

__all__ = [
    "ChainData",
    "DiffHandEye",
    "DiffReprojection",
    "GeometricData",
    "differentiable_handeye",
    "differentiable_refine_geometric",
    "differentiable_reprojection",
    "robot_world_sides",
]



class GeometricData(NamedTuple):
    """Differentiable inputs of the geometric refinement.

    Attributes:
      A: (n, 4, 4) ``A'_i`` (``T_base_gripper_i``).
      B: (n, 4, 4) ``B'_i`` (``T_target_cam_i`` eye-in-hand, ``T_cam_target_i`` eye-to-hand).
      sigma: (2,) ``(σ_rot [rad], σ_trans [m])`` weights of the residuals.
    """

    A: Array
    B: Array
    sigma: Array


class ChainData(NamedTuple):
    """Differentiable inputs of the chain reprojection refinement.

    Attributes:
      T_base_gripper: (n, 4, 4) robot poses.
      camera: :class:`jaxcal.models.Camera` (intrinsics and coefficients differentiable).
      object_points: (n, P, 3) board corners, target frame (metres).
      image_points: (n, P, 2) detected corners, pixels.
      mask: (n, P) 1.0 for a used corner, 0.0 otherwise.
    """

    T_base_gripper: Array
    camera: Camera
    object_points: Array
    image_points: Array
    mask: Array


class DiffHandEye(NamedTuple):
    """Output of :func:`differentiable_handeye` (every float field differentiable).

    Attributes:
      X: (4, 4) ``T_gripper_cam`` (eye-in-hand) or ``T_gripper_target`` (eye-to-hand).
      Z: (4, 4) ``T_base_target`` (eye-in-hand) or ``T_base_cam`` (eye-to-hand).
      cost: () ``Σ r²`` of the weighted residuals (as ``RefineResult.cost``).
      covariance: (12, 12) ``s² (JᵀJ)⁻¹`` of ``(ξ_X, ξ_Z)``, ``s² = Σr²/(6n − 12)``.
      converged: () bool, the LM reported success; gradients are meaningful only then.
      status: () int32 :class:`jaxcal._status.Status` code of the LM (optimistix's result
        mapped by :func:`jaxcal._status.from_optimistix`); ``converged`` is
        ``status == Status.converged``.
    """

    X: Array
    Z: Array
    cost: Array
    covariance: Array
    converged: Array
    status: Array


class DiffReprojection(NamedTuple):
    """Output of :func:`differentiable_reprojection` (every float field differentiable).

    Attributes:
      X, Z: (4, 4) refined transforms (names as :class:`DiffHandEye`).
      rms_px: () RMS chain reprojection error over the used corners, pixels.
      converged: () bool, the LM reported success.
      status: () int32 :class:`jaxcal._status.Status` code of the LM (as
        :class:`DiffHandEye`).
    """

    X: Array
    Z: Array
    rms_px: Array
    converged: Array
    status: Array


# ----------------------------------------------------------------------------- implicit rule


def _geometric_args(base, data: GeometricData):
    return (*base, data.A, data.B, data.sigma)


def _chain_args(base, data: ChainData, setup: str):
    return (*base, data.T_base_gripper, data.camera, data.object_points, data.image_points,
            data.mask, setup)


def _perturbed(base, xi):
    X, Z = base
    return X @ se3.exp(xi[:6]), Z @ se3.exp(xi[6:])


def _refine(residuals, args_of, X0, Z0, data, tol, max_steps):
    """LM (optimistix) on ``residuals(ξ, args_of((X, Z), data))`` from ``(X0, Z0)`` on
    stop-gradient inputs, then the implicit stationary point ``ξ`` of ``C = ½|r|²`` (exact
    12×12 Hessian, module docstring): ``(X, Z, status)``."""
    sg = jax.lax.stop_gradient
    X0, Z0 = sg(jnp.asarray(X0, jnp.float64)), sg(jnp.asarray(Z0, jnp.float64))
    args0 = args_of((X0, Z0), jax.tree_util.tree_map(sg, data))
    sol = optx.least_squares(residuals, optx.LevenbergMarquardt(rtol=tol, atol=tol),
                             jnp.zeros(12), args=args0, max_steps=max_steps, throw=False)
    base = tuple(sg(T) for T in _perturbed((X0, Z0), sol.value))

    def cost(xi, base, data):
        r = residuals(xi, args_of(base, data))
        return 0.5 * jnp.sum(r * r)

    def newton(xi, base, data, dg):
        return jnp.linalg.solve(jax.hessian(cost)(xi, base, data), dg)

    xi = implicit_root(jax.grad(cost), newton, jnp.zeros((12,), jnp.float64), base, data)
    return (*_perturbed(base, xi), from_optimistix(sol.result))


# ----------------------------------------------------------------------------- geometric


def refine_geometric_arrays(X0: Array, Z0: Array, data: GeometricData,
                            max_steps: int = refine.MAX_STEPS) -> DiffHandEye:
    """:func:`differentiable_refine_geometric` on a :class:`GeometricData` (pure, jittable,
    vmappable; no input checks)."""
    X, Z, status = _refine(geometric_residuals, _geometric_args, X0, Z0, data, refine.TOL,
                           max_steps)
    args = _geometric_args((X, Z), data)
    z12 = jnp.zeros((12,), jnp.float64)
    r = geometric_residuals(z12, args)
    J = jax.jacfwd(geometric_residuals)(z12, args)
    cost = jnp.sum(r * r)
    s2 = cost / jnp.maximum(r.shape[0] - 12, 1)
    return DiffHandEye(X, Z, cost, s2 * jnp.linalg.inv(J.T @ J), status == Status.converged,
                       status)


def _check_transforms(name: str, T, n: int | None = None) -> tuple[int, ...]:
    shape = tuple(np.shape(T))
    if len(shape) != 3 or shape[1:] != (4, 4) or (n is not None and shape[0] != n):
        want = "(n, 4, 4)" if n is None else f"({n}, 4, 4)"
        raise InputError(f"{name}: expected shape {want}, received {shape}")
    return shape


def _check_start(X0, Z0) -> None:
    for name, T in (("X0", X0), ("Z0", Z0)):
        if tuple(np.shape(T)) != (4, 4):
            raise InputError(f"{name}: expected shape (4, 4), received {tuple(np.shape(T))}")


def _check_sigma(sigma) -> Array:
    if np.shape(sigma) != (2,):
        raise InputError(f"sigma: expected (σ_rot [rad], σ_trans), shape (2,), received "
                         f"{np.shape(sigma)}")
    if not isinstance(sigma, jax.core.Tracer) and not np.all(np.asarray(sigma) > 0):
        raise InputError(f"sigma: expected positive standard deviations, received "
                         f"{np.asarray(sigma).tolist()}")
    return jnp.asarray(sigma, jnp.float64)


def _check_setup(setup: str) -> None:
    if setup not in SETUPS:
        raise InputError(f"setup: expected one of {SETUPS}, received {setup!r}")


def robot_world_sides(T_base_gripper: Array, T_cam_target: Array, setup: str = "eye-in-hand"
                      ) -> tuple[Array, Array]:
    """``(A', B')`` of ``A'_i X = Z B'_i``: :func:`jaxcal.handeye.poses.robot_world_sides`
    (differentiable, unjitted) with the set-up checked."""
    _check_setup(setup)
    return poses.robot_world_sides(T_base_gripper, T_cam_target, setup)


def differentiable_refine_geometric(
    X0: Array, Z0: Array, A_prime: Array, B_prime: Array, sigma: Array,
    *, max_steps: int = refine.MAX_STEPS,
) -> DiffHandEye:
    """:func:`jaxcal.handeye.refine.refine_geometric` with fixed ``sigma``, differentiably.

    Args:
      X0, Z0: (4, 4) start (no derivative flows to them).
      A_prime, B_prime: (n, 4, 4) sides of ``A'_i X = Z B'_i`` (differentiable).
      sigma: (2,) ``(σ_rot [rad], σ_trans [m])`` (differentiable).
      max_steps: LM step limit.

    Returns:
      :class:`DiffHandEye`.
    """
    _check_start(X0, Z0)
    n = _check_transforms("A_prime", A_prime)[0]
    _check_transforms("B_prime", B_prime, n)
    data = GeometricData(jnp.asarray(A_prime, jnp.float64), jnp.asarray(B_prime, jnp.float64),
                         _check_sigma(sigma))
    return refine_geometric_arrays(X0, Z0, data, max_steps)


def differentiable_handeye(
    T_base_gripper: Array, T_cam_target: Array, X0: Array, Z0: Array, sigma: Array,
    setup: str = "eye-in-hand", *, max_steps: int = refine.MAX_STEPS,
) -> DiffHandEye:
    """Geometric hand-eye refinement from robot and camera poses, with implicit gradients.

    The refinement of :func:`jaxcal.handeye.calibrate` (``refine_result=True`` with given
    ``rotation_sigma_deg``/``translation_sigma_mm``), started at ``(X0, Z0)`` (e.g. a
    :class:`~jaxcal.handeye.HandEyeResult`'s ``X``, ``Z``). Derivatives flow to the robot poses,
    the camera poses and ``sigma``; perturb an input pose ``T`` along its tangent space
    (``T exp(δ)``) for a meaningful derivative.

    Args:
      T_base_gripper: (n, 4, 4) robot poses (gripper → base), metres.
      T_cam_target: (n, 4, 4) target poses in the camera (target → camera), metres.
      X0, Z0: (4, 4) start (``T_gripper_cam``, ``T_base_target`` eye-in-hand).
      sigma: (2,) ``(σ_rot [rad], σ_trans [m])``.
      setup: "eye-in-hand" or "eye-to-hand".
      max_steps: LM step limit.

    Returns:
      :class:`DiffHandEye`.
    """
    _check_start(X0, Z0)
    n = _check_transforms("T_base_gripper", T_base_gripper)[0]
    _check_transforms("T_cam_target", T_cam_target, n)
    A, B = robot_world_sides(T_base_gripper, T_cam_target, setup)
    return refine_geometric_arrays(X0, Z0, GeometricData(A, B, _check_sigma(sigma)), max_steps)


# ----------------------------------------------------------------------------- reprojection


def refine_reprojection_arrays(X0: Array, Z0: Array, data: ChainData, setup: str,
                               max_steps: int = reprojection.MAX_STEPS) -> DiffReprojection:
    """:func:`differentiable_reprojection` on a :class:`ChainData` (pure, jittable, vmappable;
    no input checks; ``setup`` static)."""
    X, Z, status = _refine(chain_residuals, functools.partial(_chain_args, setup=setup), X0, Z0,
                           data, reprojection.TOL, max_steps)
    r = chain_residuals(jnp.zeros((12,), jnp.float64), _chain_args((X, Z), data, setup))
    rms = jnp.sqrt(jnp.sum(r * r) / jnp.sum(data.mask))
    return DiffReprojection(X, Z, rms, status == Status.converged, status)


def differentiable_reprojection(
    X0: Array, Z0: Array, T_base_gripper: Array, camera: Camera, object_points: Array,
    image_points: Array, mask: Array | None = None, setup: str = "eye-in-hand",
    *, max_steps: int = reprojection.MAX_STEPS,
) -> DiffReprojection:
    """:func:`jaxcal.handeye.refine_reprojection`, differentiably (implicit gradients).

    Derivatives flow to the robot poses, the camera's intrinsics and coefficients, the board
    corners (target frame) and the image corners; not to ``(X0, Z0)`` nor ``mask``.

    Args:
      X0, Z0: (4, 4) start.
      T_base_gripper: (n, 4, 4) robot poses.
      camera: :class:`jaxcal.models.Camera` (fixed in the solve).
      object_points: (n, P, 3) or (P, 3) board corners in the target frame (metres).
      image_points: (n, P, 2) detected corners, pixels.
      mask: (n, P) True/1 for a detected corner; default all.
      setup: "eye-in-hand" or "eye-to-hand".
      max_steps: LM step limit.

    Returns:
      :class:`DiffReprojection`.
    """
    _check_start(X0, Z0)
    _check_setup(setup)
    if not isinstance(camera, Camera):
        raise InputError(f"camera: expected a jaxcal Camera, received {type(camera).__name__}")
    n = _check_transforms("T_base_gripper", T_base_gripper)[0]
    img = jnp.asarray(image_points, jnp.float64)
    obj = jnp.asarray(object_points, jnp.float64)
    if obj.ndim == 2:
        obj = jnp.broadcast_to(obj, img.shape[:2] + (3,))
    if img.ndim != 3 or img.shape[0] != n or img.shape[2] != 2 or obj.shape != img.shape[:2] + (3,):
        raise InputError(
            f"object_points, image_points: expected (n, P, 3) and (n, P, 2) with n = {n} robot "
            f"poses, received {tuple(np.shape(object_points))} and {tuple(np.shape(image_points))}"
        )
    m = jnp.ones(img.shape[:2]) if mask is None else jnp.asarray(mask, jnp.float64)
    if m.shape != img.shape[:2]:
        raise InputError(f"mask: expected shape {img.shape[:2]}, received {m.shape}")
    data = ChainData(jnp.asarray(T_base_gripper, jnp.float64), camera, obj, img, m)
    return refine_reprojection_arrays(X0, Z0, data, setup, max_steps)
