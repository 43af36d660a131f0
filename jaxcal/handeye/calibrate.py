"""``calibrate``: hand-eye calibration from robot and camera poses, any method, with diagnostics.

Build, then solve: Python validates the poses and the motion (raising
:class:`jaxcal.InputError` or warning with :class:`jaxcal.JaxcalWarning`), then jitted kernels
solve; the global method calls the moment relaxation (host-side Clarabel) in between.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal._errors import InputError, JaxcalWarning
from jaxcal.geometry import so3
from jaxcal.handeye import classical, diagnostics, globalopt, poses, refine

__all__ = ["METHODS", "HandEyeResult", "calibrate", "transform_names"]

METHODS = ("global", "global-axxb", "tsai", "park", "horaud", "andreff", "daniilidis", "shah", "li")

_AXXB = {name: jax.jit(f) for name, f in classical.AXXB_METHODS.items()}
_AXZB = {name: jax.jit(f) for name, f in classical.AXZB_METHODS.items()}


def transform_names(setup: str) -> tuple[str, str]:
    """Names of ``(X, Z)`` for the set-up: ``("T_gripper_cam", "T_base_target")`` or
    ``("T_gripper_target", "T_base_cam")``."""
    if setup == "eye-in-hand":
        return "T_gripper_cam", "T_base_target"
    return "T_gripper_target", "T_base_cam"


@dataclass(frozen=True)
class HandEyeResult:
    """A hand-eye solution and its diagnostics (host-side, numpy; metres, degrees in names).

    Attributes:
      setup: "eye-in-hand" or "eye-to-hand".
      method: one of :data:`METHODS`.
      X: ``(4, 4)`` ``T_gripper_cam`` (eye-in-hand) or ``T_gripper_target`` (eye-to-hand).
      Z: ``(4, 4)`` ``T_base_target`` (eye-in-hand) or ``T_base_cam`` (eye-to-hand).
      certified: global optimality of the polynomial cost certified (global methods; None for
        the classical ones). Refinement changes the cost, so this refers to the global step.
      refined: whether LM refinement ran.
      status: "ok", "certified", "not_certified", or "refine_not_converged".
      residuals: per-pose residuals (:class:`~jaxcal.handeye.diagnostics.PoseResiduals`).
      consistency: spread of the predicted constant transform across poses.
      covariance: ``(12, 12)`` covariance of the twists ``(ξ_X, ξ_Z)`` (right perturbations,
        ``(rho, omega)`` each) under the geometric cost's weights.
      std_rotation_deg, std_translation_mm: per-axis standard deviations of ``X`` (3,) each.
      outliers: indices of outlier poses.
      motion: the motion report (:class:`~jaxcal.handeye.poses.MotionReport`).
      global_solution: the :class:`~jaxcal.handeye.globalopt.GlobalSolution` for global methods.
    """

    setup: str
    method: str
    X: np.ndarray
    Z: np.ndarray
    certified: bool | None
    refined: bool
    status: str
    residuals: diagnostics.PoseResiduals
    consistency: diagnostics.Consistency
    covariance: np.ndarray
    std_rotation_deg: np.ndarray
    std_translation_mm: np.ndarray
    outliers: np.ndarray
    motion: poses.MotionReport = field(repr=False)
    global_solution: globalopt.GlobalSolution | None = field(default=None, repr=False)

    @property
    def transforms(self) -> dict[str, np.ndarray]:
        """``{"T_gripper_cam": X, "T_base_target": Z}`` (or the eye-to-hand names)."""
        nx, nz = transform_names(self.setup)
        return {nx: self.X, nz: self.Z}

    def __getattr__(self, name: str):
        if name.startswith("T_"):
            t = self.transforms
            if name in t:
                return t[name]
            raise AttributeError(
                f"{name}: not a transform of the {self.setup} set-up (it has {sorted(t)})"
            )
        raise AttributeError(name)

    def to_json(self) -> dict:
        """JSON-ready dictionary (4×4 lists in metres)."""
        out = {"setup": self.setup, "method": self.method}
        out.update({k: v.tolist() for k, v in self.transforms.items()})
        g = self.global_solution
        out.update(
            {
                "certified": self.certified,
                "refined": self.refined,
                "status": self.status,
                "residuals": self.residuals.to_json(),
                "consistency": self.consistency.to_json(),
                "std_rotation_deg": self.std_rotation_deg.tolist(),
                "std_translation_mm": self.std_translation_mm.tolist(),
                "outliers": self.outliers.tolist(),
                "global": None
                if g is None
                else {
                    "bound": g.bound,
                    "cost": g.cost,
                    "certificate": g.certificate,
                    "status": g.status,
                    "message": g.message,
                },
            }
        )
        return out


_inv = diagnostics._inv
_to_quaternion = jax.jit(so3.to_quaternion)


def _shah_li(name: str, setup: str, T_base_gripper, T_cam_target):
    """Shah/Li through OpenCV's form ``A X_cv = Z_cv B`` (see classical.shah)."""
    B_cv = _inv(T_base_gripper) if setup == "eye-in-hand" else np.asarray(T_base_gripper)
    Xc, Zc = _AXZB[name](jnp.asarray(T_cam_target), jnp.asarray(B_cv))
    # eye-in-hand: X_cv = T_target_base, Z_cv = T_cam_gripper
    # eye-to-hand: X_cv = T_target_gripper, Z_cv = T_cam_base
    Xc, Zc = np.asarray(Xc), np.asarray(Zc)
    return _inv(Zc) if setup == "eye-in-hand" else _inv(Xc), (
        _inv(Xc) if setup == "eye-in-hand" else _inv(Zc)
    )


def calibrate(
    T_base_gripper,
    T_cam_target,
    setup: str = "eye-in-hand",
    method: str = "global",
    refine_result: bool = False,
    *,
    translation_weight: float = 1.0,
    rotation_sigma_deg: float | None = None,
    translation_sigma_mm: float | None = None,
    polyopt_options=None,
) -> HandEyeResult:
    """Hand-eye (eye-in-hand) or robot-world (eye-to-hand) calibration.

    Eye-in-hand solves ``T_gripper_cam`` and the fixed ``T_base_target``; eye-to-hand solves
    ``T_base_cam`` and ``T_gripper_target``. The classical AX = XB methods solve the transform
    attached to the camera (``T_gripper_cam``, or ``T_base_cam`` with OpenCV's eye-to-hand
    convention of passing ``T_gripper_base`` as the robot poses) from all pose pairs, and the
    other transform is the chordal mean of its per-pose predictions. Shah and Li solve both.
    ``"global"`` is the certified global minimum of ``Σ_i ‖A'_i X − Z B'_i‖²_F`` (translations
    eliminated, 8 quaternion unknowns), ``"global-axxb"`` that of ``Σ_k ‖A_k X − X B_k‖²_F`` over
    all pairs (4 unknowns). See ``docs/handeye.md``.

    Args:
      T_base_gripper: ``(n, 4, 4)`` robot poses (gripper → base), metres.
      T_cam_target: ``(n, 4, 4)`` target poses in the camera (target → camera), metres.
      setup: "eye-in-hand" or "eye-to-hand".
      method: one of :data:`METHODS`.
      refine_result: run LM on the weighted SE(3) residuals afterwards (:mod:`.refine`).
      translation_weight: ``w`` (1/metre) of the translation part of the global costs.
      rotation_sigma_deg, translation_sigma_mm: per-axis standard deviations weighting the
        refinement's residuals and the covariance; None (both) estimates them from the
        residuals.
      polyopt_options: :class:`jaxcal.polyopt.SolveOptions` for the global methods.

    Returns:
      :class:`HandEyeResult`.

    Raises:
      jaxcal.InputError: bad shapes, mismatched pose counts, fewer than 3 poses,
        non-orthonormal rotations, an unknown set-up or method, or rotations all about one axis.

    Warns:
      jaxcal.JaxcalWarning: fewer than three independent rotation axes, few informative motion
      pairs, outlier poses, a global solve that was not certified.
    """
    if method not in METHODS:
        raise InputError(f"method: expected one of {METHODS}, received {method!r}")
    Tb, Tc = poses.validate_poses(T_base_gripper, T_cam_target, setup)
    A_p, B_p = poses.robot_world_sides(Tb, Tc, setup)
    # The camera-side unknown: X (T_gripper_cam) eye-in-hand, Z (T_base_cam) eye-to-hand.
    unknown = "X" if setup == "eye-in-hand" else "Z"
    A, B = poses.motion_pairs(A_p, B_p, unknown)
    motion = poses.check_motion(np.asarray(A))
    A_p, B_p = np.asarray(A_p), np.asarray(B_p)

    def complete(Y):
        """(X, Z) from the camera-side transform Y."""
        if unknown == "X":
            return Y, diagnostics.mean_transform(diagnostics.predicted_constants(A_p, B_p, Y))
        Xi = _inv(A_p) @ Y[None] @ B_p
        return diagnostics.mean_transform(Xi), Y

    g, certified, status = None, None, "ok"
    if method in _AXXB:
        if method == "tsai" and float(np.sum(classical.tsai_pair_mask(A, B))) < 2:
            raise InputError(
                "T_base_gripper: Tsai needs at least 2 motion pairs rotating by 17°–116°; "
                "received fewer (use another method or add rotated poses)"
            )
        X, Z = complete(np.asarray(_AXXB[method](A, B)))
    elif method in _AXZB:
        X, Z = _shah_li(method, setup, Tb, Tc)
    elif method == "global":
        X0, Z0 = _shah_li("shah", setup, Tb, Tc)
        guess = np.concatenate(
            [np.asarray(_to_quaternion(X0[:3, :3])), np.asarray(_to_quaternion(Z0[:3, :3]))]
        )
        g = globalopt.solve_axzb(A_p, B_p, translation_weight, [guess], polyopt_options)
        X, Z = g.X, g.Z
    else:  # global-axxb
        Y0 = np.asarray(_AXXB["park"](A, B))
        guess = np.asarray(_to_quaternion(Y0[:3, :3]))
        g = globalopt.solve_axxb(A, B, translation_weight, [guess], polyopt_options)
        X, Z = complete(g.X)
    if g is not None:
        certified = g.certified
        status = g.status
        if not certified:
            warnings.warn(
                f"method {method!r}: global optimality not certified ({g.message}); the result "
                f"is the best local solution found",
                JaxcalWarning,
                stacklevel=2,
            )

    if (rotation_sigma_deg is None) != (translation_sigma_mm is None):
        raise InputError(
            "rotation_sigma_deg, translation_sigma_mm: expected both or neither, received "
            f"{rotation_sigma_deg!r} and {translation_sigma_mm!r}"
        )
    sigma = (
        None
        if rotation_sigma_deg is None
        else (np.radians(rotation_sigma_deg), 1e-3 * translation_sigma_mm)
    )
    if refine_result:
        r = refine.refine_geometric(X, Z, A_p, B_p, sigma)
        X, Z, cov = r.X, r.Z, r.covariance
        if not r.converged:
            status = "refine_not_converged"
    else:
        if sigma is None:
            sigma = tuple(float(v) for v in refine._residual_sigmas(X, Z, A_p, B_p))
        cov, _ = refine.covariance(X, Z, A_p, B_p, *sigma)
    res = diagnostics.pose_residuals(A_p, B_p, X, Z)
    outliers = diagnostics.warn_outliers(res)
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return HandEyeResult(
        setup=setup,
        method=method,
        X=np.asarray(X),
        Z=np.asarray(Z),
        certified=certified,
        refined=bool(refine_result),
        status=status,
        residuals=res,
        consistency=diagnostics.consistency(A_p, B_p, X),
        covariance=cov,
        std_rotation_deg=np.degrees(sd[3:6]),
        std_translation_mm=1e3 * sd[0:3],
        outliers=outliers,
        motion=motion,
        global_solution=g,
    )
