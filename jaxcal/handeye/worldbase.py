"""World-base calibration with the hand-eye transform known: the object-space error, globally.

Heller & Pajdla, "World-Base calibration by global polynomial optimization", 3DV 2014: once the
hand-eye transform ``X`` is known (e.g. from :func:`jaxcal.handeye.globalopt.solve_axxb`), the
remaining transform ``Z`` of the robot-world chain is a camera resectioning problem. Its cost is
the *object-space* error of Lu, Hager & Mjolsness ("Fast and globally convergent pose
estimation from video images", IEEE PAMI 22 (2000)): the distance of each predicted board point
from the line of sight of its image point,

    e_ij = (I − V_ij) p^c_ij,   V_ij = v_ij v_ijᵀ / (v_ijᵀ v_ij),

with ``v_ij`` the ray (camera frame) of corner ``j`` in view ``i`` and ``p^c_ij`` the board
point predicted in the camera frame through the chain. Frames as ``docs/handeye.md``
(``A_i = T_base_gripper_i``):

- eye-in-hand: ``X = T_gripper_cam`` known, ``Z = T_base_target`` unknown,
  ``p^c_ij = (A_i X)⁻¹ (R_Z p_j + t_Z)``: the residual is ``F_ij (R_Z p_j + t_Z) + g_ij`` with
  ``F_ij = (I − V_ij) R_Ci``, ``g_ij = (I − V_ij) t_Ci`` and ``(R_Ci, t_Ci) = (A_i X)⁻¹``;
- eye-to-hand: ``X = T_gripper_target`` known, ``Z = T_base_cam`` unknown, the board point in
  the base frame ``y_ij = A_i X p_j`` is known and ``p^c_ij = R y_ij + t`` with
  ``(R, t) = Z⁻¹ = T_cam_base``: ``F_ij = I − V_ij``, ``g_ij = 0``.

Either way every residual is linear in the unknown translation and in ``vec R = M m(q)``
(:mod:`jaxcal.handeye.polynomial`; the constant ``g_ij`` times ``|q|² = 1``), the translation
enters with a coefficient matrix ``F_ij`` that depends on the data only, so it is eliminated in
closed form, ``t* = T m(q)``, and the reduced cost is a quartic form ``m(q)ᵀ Q m(q)`` in the 4
unknowns of one unit quaternion: the 7-unknown resectioning reduced to 4, solved by one order-2
moment relaxation (the same 15×15 shape as AX = XB, hence the same parametric problem,
:func:`jaxcal.handeye.globalopt.parametric_problem`), certified like the other global methods
(:mod:`jaxcal.handeye.globalopt`). The cost is in squared length units (metres² for board
points in metres); ``weights`` weight each correspondence.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcal import polyopt
from jaxcal._errors import InputError
from jaxcal.geometry import se3, so3
from jaxcal.handeye import globalopt
from jaxcal.handeye import polynomial as hp
from jaxcal.handeye.poses import SETUPS, _as_transforms

__all__ = [
    "WorldBaseSolution",
    "object_space_cost",
    "reduced",
    "rays_from_pixels",
    "solve_worldbase",
]


@dataclass(frozen=True)
class WorldBaseSolution:
    """Outcome of :func:`solve_worldbase` (host-side, numpy).

    Attributes:
      Z: ``(4, 4)`` ``T_base_target`` (eye-in-hand) or ``T_base_cam`` (eye-to-hand).
      q: ``(4,)`` unit quaternion (wxyz, ``w ≥ 0``) of ``Z``'s rotation.
      cost: the object-space error ``Σ w_ij |e_ij|²`` at ``Z`` (length unit²).
      bound: the relaxation's lower bound on it.
      rms: ``sqrt(cost / Σ w_ij)`` (length unit).
      certified: global optimality certified (:mod:`jaxcal.handeye.globalopt`).
      certificate: "flat_extension", "bound_attained" or None.
      status: "certified", "not_certified" or the relaxation's failure status.
      message: the relaxation's explanation.
      relaxation: the :class:`jaxcal.polyopt.PolyoptResult`.
      setup: "eye-in-hand" or "eye-to-hand".
    """

    Z: np.ndarray
    q: np.ndarray
    cost: float
    bound: float
    rms: float
    certified: bool
    certificate: str | None
    status: str
    message: str
    relaxation: polyopt.PolyoptResult
    setup: str


def _projector_complement(rays: Array) -> Array:
    """``I − v vᵀ/(vᵀv)`` for ``(..., 3)`` rays (not necessarily unit)."""
    v = rays / jnp.linalg.norm(rays, axis=-1, keepdims=True)
    vv = v[..., :, None] * v[..., None, :]
    return jnp.broadcast_to(jnp.eye(3), vv.shape) - vv


def _residual_blocks(T_base_gripper, X, object_points, rays, weights, setup):
    """``(F, g, u)`` of the residuals ``F (R u + t) + g`` (module docstring), ``(K, …)``."""
    A = jnp.asarray(T_base_gripper)
    P = _projector_complement(rays) * jnp.sqrt(weights)[..., None, None]  # (V, N, 3, 3)
    pts = jnp.broadcast_to(object_points, rays.shape)
    if setup == "eye-in-hand":
        C = se3.inverse(A @ X)  # T_cam_base per view
        F = P @ se3.rotation(C)[:, None]
        g = jnp.einsum("vnij,vj->vni", P, se3.translation(C))
        u = pts
    else:
        Y = A @ X  # T_base_target per view
        F = P
        g = jnp.zeros(rays.shape)
        u = jnp.einsum("vij,vnj->vni", se3.rotation(Y), pts) + se3.translation(Y)[:, None]
    return F.reshape(-1, 3, 3), g.reshape(-1, 3), u.reshape(-1, 3)


@partial(jax.jit, static_argnames=("setup",))
def reduced(
    T_base_gripper: Array,
    X: Array,
    object_points: Array,
    rays: Array,
    weights: Array,
    setup: str = "eye-in-hand",
) -> tuple[Array, Array]:
    """Reduced object-space cost ``f(q) = m(q)ᵀ Q m(q)`` and the translation ``t*(q) = T m(q)``.

    Args:
      T_base_gripper: ``(V, 4, 4)`` robot poses.
      X: ``(4, 4)`` the known hand-eye transform (module docstring).
      object_points: ``(V, N, 3)`` board points (board frame).
      rays: ``(V, N, 3)`` lines of sight of their image points (camera frame, length > 0).
      weights: ``(V, N)`` non-negative weights (0 for missing points, whose rays and points
        must still be finite fillers: :func:`solve_worldbase` puts them in).
      setup: "eye-in-hand" (``q``, ``t`` of ``Z = T_base_target``) or "eye-to-hand" (of
        ``Z⁻¹ = T_cam_base``).

    Returns:
      ``Q`` (10×10, PSD, length unit²) and ``T`` (3×10). Pure ``jnp``, jitted per ``setup``.
    """
    F, g, u = _residual_blocks(T_base_gripper, X, object_points, rays, weights, setup)
    M = jnp.asarray(hp._M)
    E = jnp.asarray(hp._E)
    # F R u = F (I ⊗ uᵀ) vec R = F (I ⊗ uᵀ) M m;  g = g |q|² = g Eᵀ m
    Iu = jnp.einsum("ij,kb->kijb", jnp.eye(3), u).reshape(-1, 3, 9)  # (I ⊗ uᵀ)
    G = F @ (Iu @ M) + g[:, :, None] * E[None, None, :]
    CtC = jnp.einsum("kai,kaj->ij", F, F)
    CtG = jnp.einsum("kai,kaj->ij", F, G)
    T = -jnp.linalg.solve(CtC, CtG)
    Q = jnp.einsum("kai,kaj->ij", G, G) + CtG.T @ T
    return 0.5 * (Q + Q.T), T


def _predicted_camera_points(T_base_gripper, X, Z, object_points, setup):
    A = jnp.asarray(T_base_gripper)
    C = se3.inverse(A @ X) @ Z if setup == "eye-in-hand" else se3.inverse(Z) @ A @ X
    return jnp.einsum("vij,vnj->vni", se3.rotation(C), object_points) + se3.translation(C)[:, None]


@partial(jax.jit, static_argnames=("setup",))
def _direct_cost(T_base_gripper, X, Z, object_points, rays, weights, setup):
    pc = _predicted_camera_points(T_base_gripper, X, Z, object_points, setup)
    e = jnp.einsum("vnij,vnj->vni", _projector_complement(rays), pc)
    return jnp.sum(weights * jnp.sum(e**2, axis=-1))


def object_space_cost(
    T_base_gripper, X, Z, object_points, rays, weights=None, setup: str = "eye-in-hand"
) -> float:
    """``Σ w_ij |(I − V_ij) p^c_ij|²`` at a given ``Z`` (module docstring), directly.

    Args: as :func:`solve_worldbase`, with ``Z`` ``(4, 4)``.
    """
    Tb, Xa, pts, r, w = _validate(T_base_gripper, X, object_points, rays, weights, setup)
    Za = _as_transforms("Z", np.asarray(Z, dtype=np.float64)[None])[0]
    return float(_direct_cost(Tb, Xa, Za, pts, r, w, setup))


def rays_from_pixels(camera, image_points) -> np.ndarray:
    """Lines of sight ``(..., 3)`` (unit, camera frame) of pixels ``(..., 2)`` through a
    calibrated :class:`jaxcal.models.Camera` (:func:`jaxcal.models.unproject`)."""
    from jaxcal.models import unproject

    rays, _ = unproject(camera, jnp.asarray(image_points, dtype=jnp.float64))
    return np.asarray(rays)


def _validate(T_base_gripper, X, object_points, rays, weights, setup):
    if setup not in SETUPS:
        raise InputError(f"setup: expected one of {SETUPS}, received {setup!r}")
    Tb = _as_transforms("T_base_gripper", T_base_gripper)
    X = np.asarray(X, dtype=np.float64)
    if X.shape != (4, 4):
        raise InputError(f"X: expected a (4, 4) transform, received shape {X.shape}")
    X = _as_transforms("X", X[None])[0]
    r = np.asarray(rays, dtype=np.float64)
    V = Tb.shape[0]
    if r.ndim != 3 or r.shape[0] != V or r.shape[2] != 3:
        raise InputError(f"rays: expected ({V}, N, 3) (one row of rays per robot pose), "
                         f"received shape {r.shape}")
    pts = np.asarray(object_points, dtype=np.float64)
    if pts.shape not in (r.shape, r.shape[1:]):
        raise InputError(f"object_points: expected {r.shape} or {r.shape[1:]} (as rays), "
                         f"received shape {pts.shape}")
    pts = np.broadcast_to(pts, r.shape)
    w = np.ones(r.shape[:2]) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != r.shape[:2]:
        raise InputError(f"weights: expected shape {r.shape[:2]}, received {w.shape}")
    if not (np.all(np.isfinite(w)) and np.all(w >= 0)):
        raise InputError("weights: expected finite non-negative numbers")
    used = w > 0
    if not (np.all(np.isfinite(r[used])) and np.all(np.isfinite(pts[used]))):
        raise InputError("rays, object_points: expected finite numbers where weights > 0")
    if np.any(np.linalg.norm(r[used], axis=-1) <= 1e-12):
        raise InputError("rays: a ray of zero length where weights > 0")
    if int(used.sum()) < 3:
        raise InputError(f"weights: expected at least 3 points with positive weight, received "
                         f"{int(used.sum())}")
    # masked entries: finite fillers that carry no weight
    r = np.where(used[..., None], r, np.array([0.0, 0.0, 1.0]))
    pts = np.where(used[..., None], pts, 0.0)
    return Tb, X, pts, r, np.where(used, w, 0.0)


@jax.jit
def _assemble(q, t, eye_in_hand):
    T = se3.from_rotation_translation(so3.from_quaternion(q), t)
    return jnp.where(eye_in_hand, T, se3.inverse(T))


def solve_worldbase(
    T_base_gripper,
    X,
    object_points,
    rays,
    *,
    weights=None,
    setup: str = "eye-in-hand",
    initial_guesses=(),
    options=None,
) -> WorldBaseSolution:
    """Certified global minimiser ``Z`` of the object-space error with ``X`` known.

    Args:
      T_base_gripper: ``(V, 4, 4)`` robot poses.
      X: ``(4, 4)`` ``T_gripper_cam`` (eye-in-hand) or ``T_gripper_target`` (eye-to-hand),
        e.g. from :func:`jaxcal.handeye.globalopt.solve_axxb` or :func:`jaxcal.handeye.calibrate`.
      object_points: ``(V, N, 3)`` or ``(N, 3)`` board points in the board frame (metres).
      rays: ``(V, N, 3)`` lines of sight in the camera frame of the same points (e.g.
        :func:`rays_from_pixels` of the detected corners).
      weights: ``(V, N)`` non-negative weights, 0 for missing points (e.g. the mask of
        :class:`jaxcal.calib.observations.Observations`); None: all 1.
      setup: "eye-in-hand" or "eye-to-hand".
      initial_guesses: extra ``(4,)`` quaternions (wxyz) of ``Z``'s rotation to polish from.
      options: :class:`jaxcal.polyopt.SolveOptions`.

    Returns:
      :class:`WorldBaseSolution`.

    Raises:
      jaxcal.InputError: malformed poses, shapes, weights, zero rays, fewer than 3 points.
    """
    Tb, Xa, pts, r, w = _validate(T_base_gripper, X, object_points, rays, weights, setup)
    eih = setup == "eye-in-hand"
    Q, T = reduced(Tb, Xa, pts, r, w, setup)
    Q, T = np.asarray(Q), np.asarray(T)
    # the polynomial's unknown is Z eye-in-hand, Z⁻¹ eye-to-hand (conjugate quaternion)
    conj = np.array([1.0, -1.0, -1.0, -1.0])
    guesses = [np.asarray(g, dtype=np.float64) * (1.0 if eih else conj) for g in initial_guesses]
    q, val, res, ok, certificate, status, scale = globalopt.global_minimum(
        Q, 1, guesses, options, kind="worldbase"
    )
    m = np.asarray(hp.quadratic_monomials(jnp.asarray(q)))
    Z = np.asarray(_assemble(jnp.asarray(q), jnp.asarray(T @ m), eih))
    q_Z = q if eih else q * conj
    cost = float(_direct_cost(Tb, Xa, Z, pts, r, w, setup))
    return WorldBaseSolution(
        Z, q_Z, cost, res.bound * scale, float(np.sqrt(cost / w.sum())), ok, certificate,
        status, res.message, res, setup,
    )
