"""``calibrate``: hand-eye calibration from robot and camera poses, any method, with diagnostics.

Build, then solve: Python validates the poses and the motion (raising
:class:`jaxcal.InputError` or warning with :class:`jaxcal.JaxcalWarning`), then jitted kernels
solve; the global method calls the moment relaxation (host-side Clarabel) in between.
:func:`calibrate_corners` starts from board corners and a calibrated camera instead of camera
poses: it estimates the poses (:mod:`.corners`), calibrates, and refines on the corners'
reprojection error through the chain (:mod:`.reprojection`).

Weighting (``docs/handeye.md``, "Weighting each pose by its uncertainty"): given the
covariance of each camera pose (``camera_covariance``; :func:`calibrate_corners` computes it
from the PnP) and/or of the robot poses (``robot_covariance``, e.g. the repeatability), the
refinement minimises ``Σ_i r_iᵀ Σ_r,i⁻¹ r_i`` with the residual covariances propagated to
first order (:mod:`.weights`), and the result's covariance is that problem's.
"""

from __future__ import annotations

import dataclasses
import inspect
import warnings
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal._errors import InputError, JaxcalWarning
from jaxcal.geometry import so3
from jaxcal.handeye import (
    classical,
    corners,
    diagnostics,
    globalopt,
    poses,
    refine,
    reprojection,
    weights,
)

__all__ = [
    "METHODS",
    "CornerFit",
    "HandEyeResult",
    "calibrate",
    "calibrate_corners",
    "transform_names",
]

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
class CornerFit:
    """What a calibration from board corners adds (:func:`calibrate_corners`).

    Attributes:
      camera_poses: the per-view PnP poses used as ``T_cam_target``
        (:class:`~jaxcal.handeye.corners.CameraPoses`).
      chain_rms_px: RMS pixel error of the corners predicted through the chain at the result.
      chain_per_view_rms_px: ``(n,)`` the same per view.
      chain_rms_px_before: the chain RMS before the reprojection refinement (equal to
        ``chain_rms_px`` when it did not run).
      reprojection_refined: whether the reprojection refinement ran.
      reprojection_converged: its LM reported success (None when it did not run).
      camera_covariance: the PnP poses' covariances and the pixel noise
        (:class:`~jaxcal.handeye.weights.CameraPoseCovariance`) when the poses were weighted
        by them, else None.
    """

    camera_poses: corners.CameraPoses
    chain_rms_px: float
    chain_per_view_rms_px: np.ndarray
    chain_rms_px_before: float
    reprojection_refined: bool
    reprojection_converged: bool | None
    camera_covariance: weights.CameraPoseCovariance | None = None

    def to_json(self) -> dict:
        return {
            "chain_reprojection_rms_px": self.chain_rms_px,
            "chain_reprojection_per_view_rms_px": self.chain_per_view_rms_px.tolist(),
            "chain_reprojection_rms_px_before_refinement": self.chain_rms_px_before,
            "reprojection_refined": self.reprojection_refined,
            "reprojection_converged": self.reprojection_converged,
            "pnp_rms_px": self.camera_poses.rms_px.tolist(),
            "pnp_status": self.camera_poses.status,
            "pnp_sigma_px": (None if self.camera_covariance is None
                             else self.camera_covariance.sigma_px),
        }


# The fields of a GlobalSolution in HandEyeResult.to_json's "global" entry.
_GLOBAL_JSON = (
    "bound", "cost", "certificate", "status", "message", "translation_weight", "weight_rounds"
)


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
      corners: the :class:`CornerFit` of a calibration from corners, else None.
      weighting: "isotropic" (one ``(σ_rot, σ_trans)`` for every pose, estimated or given) or
        "pose_covariance" (each pose by its propagated covariance, :mod:`.weights`).
      chi2_per_dof: with "pose_covariance", ``Σ r_iᵀ Σ_r,i⁻¹ r_i / (6n − 12)`` at the result
        (about 1 when the given covariances describe the noise), else None.
      robot_covariance: with "pose_covariance", the robot poses' ``(6, 6)`` covariance used
        (given, or estimated with ``robot_covariance="estimate"``; an ``(n, 6, 6)`` given
        stays so), None when only the camera's was weighted.

    The covariance's tangent convention: ``X_true = X exp(ξ_X)``, ``Z_true = Z exp(ξ_Z)``
    (right perturbations, :mod:`jaxcal.geometry.se3`), ``ξ = (rho, omega)``, metres and radians;
    :attr:`covariance_X` and :attr:`covariance_Z` are its two diagonal ``(6, 6)`` blocks.
    With "isotropic" it is ``s²(JᵀJ)⁻¹`` (scaled by the residuals, :mod:`.refine`); with
    "pose_covariance" ``(J̃ᵀJ̃)⁻¹`` of the whitened residuals (:mod:`.weights`) times
    ``max(1, chi2_per_dof)``: the pose covariances are taken as absolute unless the residuals
    show more noise than they explain.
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
    corners: CornerFit | None = field(default=None, repr=False)
    weighting: str = "isotropic"
    chi2_per_dof: float | None = None
    robot_covariance: np.ndarray | None = None

    @property
    def covariance_X(self) -> np.ndarray:
        """``(6, 6)`` covariance of ``ξ_X`` (``(rho, omega)``, metres and radians)."""
        return self.covariance[:6, :6]

    @property
    def covariance_Z(self) -> np.ndarray:
        """``(6, 6)`` covariance of ``ξ_Z`` (``(rho, omega)``, metres and radians)."""
        return self.covariance[6:, 6:]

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
        g = self.global_solution
        out = {
            "setup": self.setup,
            "method": self.method,
            **{k: v.tolist() for k, v in self.transforms.items()},
            "certified": self.certified,
            "refined": self.refined,
            "status": self.status,
            "residuals": self.residuals.to_json(),
            "consistency": self.consistency.to_json(),
            "std_rotation_deg": self.std_rotation_deg.tolist(),
            "std_translation_mm": self.std_translation_mm.tolist(),
            "outliers": self.outliers.tolist(),
            "weighting": self.weighting,
            "chi2_per_dof": self.chi2_per_dof,
            "covariance_X": self.covariance_X.tolist(),
            "covariance_Z": self.covariance_Z.tolist(),
            "robot_covariance": (None if self.robot_covariance is None
                                 else self.robot_covariance.tolist()),
            "global": None if g is None else {k: getattr(g, k) for k in _GLOBAL_JSON},
        }
        if self.corners is not None:
            out.update(self.corners.to_json())
        return out


_inv = diagnostics._inv
_to_quaternion = jax.jit(so3.to_quaternion)


def _shah_li(name: str, setup: str, T_base_gripper, T_cam_target):
    """Shah/Li through OpenCV's form ``A X_cv = Z_cv B`` (see classical.shah)."""
    B_cv = _inv(T_base_gripper) if setup == "eye-in-hand" else np.asarray(T_base_gripper)
    Xc, Zc = (_inv(np.asarray(T)) for T in _AXZB[name](jnp.asarray(T_cam_target), B_cv))
    # eye-in-hand: X_cv = T_target_base, Z_cv = T_cam_gripper
    # eye-to-hand: X_cv = T_target_gripper, Z_cv = T_cam_base
    return (Zc, Xc) if setup == "eye-in-hand" else (Xc, Zc)


def _sigma(rotation_sigma_deg, translation_sigma_mm):
    if (rotation_sigma_deg is None) != (translation_sigma_mm is None):
        raise InputError(
            "rotation_sigma_deg, translation_sigma_mm: expected both or neither, received "
            f"{rotation_sigma_deg!r} and {translation_sigma_mm!r}"
        )
    if rotation_sigma_deg is None:
        return None
    return np.radians(rotation_sigma_deg), 1e-3 * translation_sigma_mm


@dataclass(frozen=True)
class _Solved:
    """The state between solving and assembling the result."""

    X: np.ndarray
    Z: np.ndarray
    A_p: np.ndarray
    B_p: np.ndarray
    motion: poses.MotionReport
    g: globalopt.GlobalSolution | None
    certified: bool | None
    status: str
    covariance: np.ndarray
    sigma: tuple[float, float] | None  # the given (σ_rot rad, σ_trans m), None: estimated
    pose_covariances: tuple | None = None  # (camera, robot) covariances when weighting by them
    chi2_per_dof: float | None = None
    robot_covariance: np.ndarray | None = None  # given or estimated, of the weighting


def _solve(
    T_base_gripper,
    T_cam_target,
    setup,
    method,
    refine_result,
    *,
    translation_weight: float | None = None,
    rotation_sigma_deg: float | None = None,
    translation_sigma_mm: float | None = None,
    rotation_loss: str = "l2",
    decoupled: bool = False,
    camera_covariance=None,
    robot_covariance=None,
    polyopt_options=None,
) -> _Solved:
    """Solve from robot and camera poses; its keyword-only arguments are the options of both
    :func:`calibrate` and :func:`calibrate_corners` (the one place they are listed)."""
    sigma = _sigma(rotation_sigma_deg, translation_sigma_mm)
    if method not in METHODS:
        raise InputError(f"method: expected one of {METHODS}, received {method!r}")
    refine.check_rotation_loss(rotation_loss)  # before the global solve
    Tb, Tc = poses.validate_poses(T_base_gripper, T_cam_target, setup)
    pose_cov = _pose_covariances(
        camera_covariance, robot_covariance, Tb.shape[0], sigma, rotation_loss, decoupled
    )
    A_p, B_p = poses.robot_world_sides(Tb, Tc, setup)
    # The camera-side unknown: X (T_gripper_cam) eye-in-hand, Z (T_base_cam) eye-to-hand.
    unknown = "X" if setup == "eye-in-hand" else "Z"
    A, B = poses.motion_pairs(A_p, B_p, unknown)
    motion = poses.check_motion(np.asarray(A))
    poses.check_pairing(np.asarray(A), np.asarray(B))
    A_p, B_p = np.asarray(A_p), np.asarray(B_p)

    def complete(Y):
        """(X, Z) from the camera-side transform Y."""
        if unknown == "X":
            return Y, diagnostics.mean_transform(diagnostics.predicted_constants(A_p, B_p, Y))
        Xi = _inv(A_p) @ Y[None] @ B_p
        return diagnostics.mean_transform(Xi), Y

    def global_solve(kind, A_, B_, guess):
        if translation_weight is None:
            return globalopt.solve_auto_weight(kind, A_, B_, 1.0, [guess], polyopt_options)
        solve = globalopt.solve_axzb if kind == "axzb" else globalopt.solve_axxb
        return solve(A_, B_, translation_weight, [guess], polyopt_options)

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
        guess = np.asarray(_to_quaternion(np.stack([X0[:3, :3], Z0[:3, :3]]))).reshape(8)
        g = global_solve("axzb", A_p, B_p, guess)
        X, Z = g.X, g.Z
    else:  # global-axxb
        Y0 = np.asarray(_AXXB["park"](A, B))
        guess = np.asarray(_to_quaternion(Y0[:3, :3]))
        g = global_solve("axxb", A, B, guess)
        X, Z = complete(g.X)
    if g is not None:
        certified, status = g.certified, g.status
        if not certified:
            warnings.warn(
                f"method {method!r}: global optimality not certified ({g.message}); the result "
                f"is the best local solution found",
                JaxcalWarning,
                stacklevel=3,
            )
    X, Z, cov, chi2, robot_cov, converged = _refine_and_covariance(
        X, Z, A_p, B_p, setup, refine_result, sigma, pose_cov, rotation_loss, decoupled
    )
    if not converged:
        status = "refine_not_converged"
    return _Solved(
        np.asarray(X), np.asarray(Z), A_p, B_p, motion, g, certified, status, cov, sigma,
        pose_cov, chi2, robot_cov,
    )


def _refine_and_covariance(
    X, Z, A_p, B_p, setup, refine_result, sigma, pose_cov, rotation_loss, decoupled
):
    """``(X, Z, covariance, chi2_per_dof, robot covariance, converged)``: the refinement if
    asked (covariance-weighted with ``pose_cov``, else isotropic) and the covariance at the
    result (χ²/dof and the robot covariance None without ``pose_cov``)."""
    if pose_cov is not None and refine_result:
        w = weights.refine_weighted(X, Z, A_p, B_p, setup, *pose_cov)
        cov = _inflated(w.covariance, w.chi2_per_dof)
        return w.X, w.Z, cov, w.chi2_per_dof, w.robot_covariance, w.converged
    if pose_cov is not None:
        return (X, Z, *_weighted_covariance(X, Z, A_p, B_p, setup, pose_cov), True)
    if refine_result:
        r = refine.refine_geometric(
            X, Z, A_p, B_p, sigma, rotation_loss=rotation_loss, decoupled=decoupled
        )
        return r.X, r.Z, r.covariance, None, None, r.converged
    return X, Z, _covariance(X, Z, A_p, B_p, sigma), None, None, True


def _pose_covariances(camera_covariance, robot_covariance, n, sigma, rotation_loss, decoupled):
    """The checked ``(camera, robot)`` covariances ``(n, 6, 6)`` each (None for one not given),
    or None when neither is given."""
    if camera_covariance is None and robot_covariance is None:
        return None
    if sigma is not None or rotation_loss != "l2" or decoupled:
        raise InputError(
            "camera_covariance, robot_covariance: the covariance weighting replaces "
            "rotation_sigma_deg, translation_sigma_mm, rotation_loss='l1' and decoupled; "
            "give one or the other"
        )
    cam = (None if camera_covariance is None
           else weights._as_covariances("camera_covariance", camera_covariance, n))
    if isinstance(robot_covariance, str):
        if robot_covariance != "estimate":
            raise InputError(
                f"robot_covariance: expected a (6, 6) or ({n}, 6, 6) covariance or 'estimate', "
                f"received {robot_covariance!r}"
            )
        rob = robot_covariance
    else:
        rob = (None if robot_covariance is None
               else weights._as_covariances("robot_covariance", robot_covariance, n))
    return cam, rob


def _weighted_covariance(X, Z, A_p, B_p, setup, pose_cov):
    """Covariance of the covariance-weighted problem at ``(X, Z)``, its χ²/dof and the robot
    covariance used (estimated at ``(X, Z)`` for "estimate")."""
    cam, rob = pose_cov
    if isinstance(rob, str):
        rob = weights.estimate_robot_covariance(X, Z, A_p, B_p, setup, cam)
    S = weights.residual_covariances(X, Z, A_p, B_p, setup, cam, rob)
    cov, cost = refine.weighted_covariance(X, Z, A_p, B_p, weights.whitening(S))
    chi2 = cost / max(6 * A_p.shape[0] - 12, 1)
    return _inflated(cov, chi2), chi2, rob


def _inflated(cov, chi2_per_dof):
    """The weighted problem's covariance scaled by ``max(1, χ²/dof)``: a noise model that
    explains only part of the residuals does not claim the precision it would imply."""
    return cov * max(1.0, float(chi2_per_dof))


def _with_solve_options(fn):
    """Give ``fn`` (whose ``**options`` go to :func:`_solve`) the signature with those options
    spelled out, for ``help`` and ``inspect.signature``."""
    sig = inspect.signature(fn)
    own = [p for p in sig.parameters.values() if p.kind is not p.VAR_KEYWORD]
    opts = inspect.signature(_solve).parameters.values()
    fn.__signature__ = sig.replace(parameters=own + [p for p in opts if p.kind is p.KEYWORD_ONLY])
    return fn


def _covariance(X, Z, A_p, B_p, sigma):
    if sigma is None:
        sigma = tuple(float(v) for v in refine._residual_scales(X, Z, A_p, B_p)[0])
    cov, _ = refine.covariance(X, Z, A_p, B_p, *sigma)
    return cov


def _assemble(setup, method, refined, s: _Solved, corner_fit=None) -> HandEyeResult:
    res = diagnostics.pose_residuals(s.A_p, s.B_p, s.X, s.Z)
    outliers = diagnostics.warn_outliers(res)
    sd = np.sqrt(np.clip(np.diag(s.covariance), 0.0, None))
    return HandEyeResult(
        setup=setup,
        method=method,
        X=s.X,
        Z=s.Z,
        certified=s.certified,
        refined=bool(refined),
        status=s.status,
        residuals=res,
        consistency=diagnostics.consistency(s.A_p, s.B_p, s.X),
        covariance=s.covariance,
        std_rotation_deg=np.degrees(sd[3:6]),
        std_translation_mm=1e3 * sd[0:3],
        outliers=outliers,
        motion=s.motion,
        global_solution=s.g,
        corners=corner_fit,
        weighting="isotropic" if s.pose_covariances is None else "pose_covariance",
        chi2_per_dof=s.chi2_per_dof,
        robot_covariance=None if s.robot_covariance is None else np.asarray(s.robot_covariance),
    )


@_with_solve_options
def calibrate(
    T_base_gripper,
    T_cam_target,
    setup: str = "eye-in-hand",
    method: str = "global",
    refine_result: bool = False,
    **options,
) -> HandEyeResult:
    """Hand-eye (eye-in-hand) or robot-world (eye-to-hand) calibration.

    Eye-in-hand solves ``T_gripper_cam`` and the fixed ``T_base_target``; eye-to-hand solves
    ``T_base_cam`` and ``T_gripper_target``. The classical AX = XB methods solve the transform
    attached to the camera (``T_gripper_cam``, or ``T_base_cam`` with OpenCV's eye-to-hand
    convention of passing ``T_gripper_base`` as the robot poses) from all pose pairs, and the
    other transform is the chordal mean of its per-pose predictions. Shah and Li solve both.
    ``"global"`` is the certified global minimum of ``Σ_i ‖R_A'X − R_Z R_B'‖²_F +
    w²|t-part|²`` (the residuals of ``A'_i X = Z B'_i``; translations eliminated, 8 quaternion
    unknowns), ``"global-axxb"`` that of the same cost of ``A_k X = X B_k`` over all pairs (4
    unknowns). By default ``w`` is estimated from the residuals, the maximum-likelihood weight
    (:func:`jaxcal.handeye.globalopt.solve_auto_weight`). See ``docs/handeye.md``.

    Args:
      T_base_gripper: ``(n, 4, 4)`` robot poses (gripper → base), metres.
      T_cam_target: ``(n, 4, 4)`` target poses in the camera (target → camera), metres.
      setup: "eye-in-hand" or "eye-to-hand".
      method: one of :data:`METHODS`.
      refine_result: run LM on the weighted SE(3) residuals afterwards (:mod:`.refine`).
      translation_weight: ``w`` (1/metre) of the translation part of the global costs; None
        estimates it (``w = 1`` is the plain 4×4 Frobenius cost).
      rotation_sigma_deg, translation_sigma_mm: per-axis standard deviations weighting the
        refinement's residuals and the covariance; None (both) estimates them from the
        residuals.
      rotation_loss: the refinement's loss on each pose's rotation residual: "l2" (squared
        angle, Gaussian) or "l1" (the angle: least absolute deviations, see :mod:`.refine`).
      decoupled: refine the rotations from the rotation residuals alone, then the
        translations by least squares with the rotations fixed (:mod:`.refine`).
      camera_covariance: ``(n, 6, 6)`` (or one ``(6, 6)``) covariance of each camera pose's
        right perturbation ``T_cam_target exp(ε)`` (target frame, ``(rho, omega)``, metres
        and radians), e.g. :func:`jaxcal.handeye.weights.camera_pose_covariance`.
      robot_covariance: ``(6, 6)`` or ``(n, 6, 6)`` covariance of each robot pose's right
        perturbation ``T_base_gripper exp(η)`` (gripper frame), e.g.
        :func:`jaxcal.handeye.weights.robot_covariance` from the repeatability, or
        ``"estimate"``: an isotropic one estimated from the residuals by maximum likelihood
        (:func:`jaxcal.handeye.weights.estimate_robot_covariance`). With either
        covariance the refinement (``refine_result``) minimises ``Σ r_iᵀ Σ_r,i⁻¹ r_i`` with
        the propagated residual covariances (:func:`jaxcal.handeye.weights.refine_weighted`)
        and the result's covariance is that problem's (``weighting="pose_covariance"``); they
        exclude ``rotation_sigma_deg``/``translation_sigma_mm``, ``rotation_loss="l1"`` and
        ``decoupled``.
      polyopt_options: :class:`jaxcal.polyopt.SolveOptions` for the global methods.

    Returns:
      :class:`HandEyeResult`.

    Raises:
      jaxcal.InputError: bad shapes, mismatched pose counts, fewer than 3 poses,
        non-orthonormal rotations, an unknown set-up, method or rotation loss, or rotations
        all about one axis.

    Warns:
      jaxcal.JaxcalWarning: fewer than three independent rotation axes, few informative motion
      pairs, outlier poses, a global solve that was not certified.
    """
    s = _solve(T_base_gripper, T_cam_target, setup, method, refine_result, **options)
    return _assemble(setup, method, refine_result, s)


@_with_solve_options
def calibrate_corners(
    T_base_gripper,
    camera,
    observations,
    setup: str = "eye-in-hand",
    method: str = "global",
    refine_result: bool = False,
    weighted: bool = True,
    sigma_px: float | None = None,
    **options,
) -> HandEyeResult:
    """Hand-eye calibration from board corners seen by a calibrated camera.

    1. ``T_cam_target`` of each view by PnP with the camera fixed
       (:func:`jaxcal.handeye.corners.estimate_camera_poses`) and, with ``weighted``, its
       covariance from the corners (:func:`jaxcal.handeye.weights.camera_pose_covariance`:
       Gauss–Newton, pixel noise pooled over the views unless ``sigma_px`` is given);
    2. :func:`calibrate` on the robot and camera poses, with ``weighted`` given those
       covariances (``camera_covariance``) and ``robot_covariance`` if any: with
       ``refine_result`` the covariance-weighted SE(3) refinement
       (:func:`jaxcal.handeye.weights.refine_weighted`), without ``weighted`` the isotropic one;
    3. with ``refine_result``, unless a ``robot_covariance`` was given: LM on the reprojection
       error of all corners through the chain base → gripper → camera → pixels
       (:func:`jaxcal.handeye.refine_reprojection`), from the result of step 2. This uses the
       corners themselves, not the camera poses: with exact robot poses it is the maximum
       likelihood, which step 2 approximates to first order. With a ``robot_covariance`` the
       chain (which takes the robot poses as exact) is not: the result is that of step 2,
       which weighs both pose sets (``docs/handeye.md``).

    The result's residuals, consistency and covariance are evaluated at the final ``(X, Z)``
    (the covariance of the weighted problem with ``weighted``, else of the isotropic SE(3)
    cost, weights estimated from the residuals unless given); its ``corners`` field
    (:class:`CornerFit`) holds the camera poses, their covariances and the chain reprojection
    RMS.

    Args:
      T_base_gripper: ``(n, 4, 4)`` robot pose of each view, metres.
      camera: :class:`jaxcal.models.Camera` (e.g. from
        :func:`jaxcal.io.read_calibration_json`).
      observations: :class:`jaxcal.calib.Observations` of the n views; board points in metres.
      setup, method, refine_result, translation_weight, rotation_sigma_deg,
        translation_sigma_mm, rotation_loss, decoupled, robot_covariance, polyopt_options: as
        :func:`calibrate` (with ``weighted``, the isotropic options ``rotation_sigma_deg``,
        ``translation_sigma_mm``, ``rotation_loss="l1"`` and ``decoupled`` are refused).
      weighted: weight each pose by its covariance (False: the isotropic weighting of
        :func:`calibrate`, which ignores the PnP's uncertainty).
      sigma_px: pixel standard deviation per coordinate of the corners; None estimates it.
        A ``camera_covariance`` given in the options replaces the PnP's.

    Returns:
      :class:`HandEyeResult` with ``corners`` set.

    Raises:
      jaxcal.InputError: as :func:`calibrate`; a view count different from the robot poses'.
    """
    Tb = np.asarray(T_base_gripper, dtype=np.float64)
    if Tb.ndim != 3 or Tb.shape[0] != observations.n_views:
        raise InputError(
            f"T_base_gripper, observations: expected one robot pose per view, received "
            f"{Tb.shape[0] if Tb.ndim == 3 else Tb.shape} poses and {observations.n_views} views"
        )
    cp = corners.estimate_camera_poses(camera, observations)
    pc = None
    if weighted and options.get("camera_covariance") is None:
        pc = weights.camera_pose_covariance(camera, observations, cp.T_cam_target, sigma_px)
        options = {**options, "camera_covariance": pc.covariance}
    elif not weighted and (
        options.get("camera_covariance") is not None
        or options.get("robot_covariance") is not None
    ):
        raise InputError(
            "weighted=False: camera_covariance and robot_covariance weight the poses; "
            "leave weighted=True to use them"
        )
    s = _solve(Tb, cp.T_cam_target, setup, method, refine_result, **options)
    o = observations
    chain = (Tb, camera, o.object_points, o.image_points, np.asarray(o.mask), setup)
    chain_step = refine_result and options.get("robot_covariance") is None
    if chain_step:
        rr = reprojection.refine_reprojection(s.X, s.Z, *chain)
        converged = rr.converged
        status = s.status if rr.converged else "refine_not_converged"
        if s.pose_covariances is None:
            cov, chi2 = _covariance(rr.X, rr.Z, s.A_p, s.B_p, s.sigma), None
        else:
            cov, chi2, _ = _weighted_covariance(
                rr.X, rr.Z, s.A_p, s.B_p, setup, s.pose_covariances
            )
        s = dataclasses.replace(
            s, X=rr.X, Z=rr.Z, status=status, covariance=cov, chi2_per_dof=chi2
        )
        rms0, rms, per_view = rr.rms_px_initial, rr.rms_px, rr.per_view_rms_px
    else:
        rms0, per_view = reprojection.chain_reprojection_rms(s.X, s.Z, *chain)
        rms, converged = rms0, None
    fit = CornerFit(cp, rms, per_view, rms0, bool(chain_step), converged, pc)
    return _assemble(setup, method, refine_result, s, fit)
