"""Per-pose uncertainty of hand-eye data, and the residual covariances it implies.

The hand-eye residual of pose ``i`` (:mod:`.refine`) is ``r_i = (t_D, log R_D)`` of the
discrepancy ``D_i = Z⁻¹ A'_i X B'_i⁻¹``. Its covariance follows to first order from the
uncertainty of the two measured poses (Hartley, Zisserman, "Multiple View Geometry", 2nd ed.
2004, §5.2, forward propagation ``Σ_r = J Σ Jᵀ``):

- the **camera pose** ``T_cam_target_i = T̂ exp(ε_i)`` (right perturbation, twist
  ``ε = (rho, omega)`` in the target frame, metres and radians, :mod:`jaxcal.geometry.se3`),
  with ``Σ_cam,i`` from the PnP on the board corners: ``σ_px² (J_iᵀ J_i)⁻¹``, ``J_i`` the
  Jacobian of view i's pixel residuals with respect to ``ε_i`` and ``σ_px²`` the pixel variance
  pooled over all views (``Σ|residual|² / (Σ 2N_v − 6V)``), the Gauss–Newton covariance of a
  least-squares fit (Hartley and Zisserman 2004, §5.2.3). It is anisotropic — depth and
  the tilts about the image axes are worse determined than the lateral position and the roll —
  and strongly correlated between rotation and translation (a tilt of the board moves its
  corners like a sideways shift);
- optionally the **robot pose** ``T_base_gripper_i = T̂ exp(η_i)`` (right perturbation in the
  gripper frame) with ``Σ_robot``, e.g. the robot's repeatability
  (:func:`robot_covariance`).

``Σ_r,i = J_ε Σ_cam,i J_εᵀ + J_η Σ_robot J_ηᵀ`` with ``J_ε = ∂r_i/∂ε_i``, ``J_η = ∂r_i/∂η_i``
evaluated by automatic differentiation at the current ``(X, Z)`` (eye-in-hand, at the exact
solution ``J_ε = I`` and ``J_η`` is the adjoint of ``(X B'_i⁻¹)⁻¹``). Minimising
``Σ_i r_iᵀ Σ_r,i⁻¹ r_i`` (:func:`refine_weighted`) is then the maximum-likelihood estimate
of ``(X, Z)`` to first order in the noise for Gaussian pose errors (the "effective variance"
generalised least squares: the covariances are evaluated at the previous iterate and held
fixed during each solve, their log-determinant is not differentiated). With camera noise
only (exact robot poses) it agrees to first order with the minimum of the chain reprojection
error of the corners (:mod:`.reprojection`), which is the exact maximum likelihood there.

The robot's noise can also be estimated from the data (``robot_covariance="estimate"``,
:func:`estimate_robot_covariance`): with the camera covariances known (their scale comes from
the PnP's pixel residuals), an isotropic ``Σ_robot = diag(s_t² I, s_r² I)`` is the maximum of
the Gaussian likelihood ``−½ Σ_i (r_iᵀ Σ_r,i⁻¹ r_i + log det Σ_r,i)`` over ``(s_t, s_r)`` at the
current ``(X, Z)`` (a variance-components estimate, as in Koch, "Parameter Estimation and
Hypothesis Testing in Linear Models", 2nd ed. 1999, §3.6), alternated with the weighted
refinement (``ESTIMATE_ROUNDS`` rounds). It is 0 when the camera's noise explains the
residuals.

The covariance of ``(ξ_X, ξ_Z)`` (right perturbations ``X exp(ξ_X)``, ``Z exp(ξ_Z)``, each
``(rho, omega)``, metres and radians) is the inverse Gauss–Newton Hessian ``(J̃ᵀJ̃)⁻¹`` of the
whitened residuals ``r̃_i = L_i⁻¹ r_i`` (``Σ_r,i = L_i L_iᵀ``), not rescaled by the residuals:
the input covariances are taken as absolute. ``chi2_per_dof`` (``Σ|r̃_i|² / (6n − 12)``, near
1 when the noise model fits) says whether they are.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal._errors import InputError
from jaxcal._status import Status, status_name
from jaxcal.calib.observations import Observations
from jaxcal.geometry import se3
from jaxcal.handeye import refine
from jaxcal.handeye.poses import SETUPS
from jaxcal.models import Camera, project

__all__ = [
    "CameraPoseCovariance",
    "WeightedResult",
    "camera_pose_covariance",
    "estimate_robot_covariance",
    "refine_weighted",
    "residual_covariances",
    "robot_covariance",
    "whitening",
]


@dataclass(frozen=True)
class CameraPoseCovariance:
    """Covariance of PnP board poses (host-side, numpy).

    Attributes:
      covariance: ``(V, 6, 6)`` of the right perturbation ``ε = (rho, omega)`` of each
        ``T_cam_target`` (target frame; metres, radians).
      sigma_px: the pixel standard deviation per coordinate used (estimated or given).
      dof: the degrees of freedom of the pooled estimate ``Σ 2N_v − 6V``.
    """

    covariance: np.ndarray
    sigma_px: float
    dof: int


SIGMA_PX_FLOOR = 1e-12  # px: the estimated pixel noise of exact corners


@functools.cache
def _pnp_jacobian_kernel(model):
    """The jitted per-view residuals and Jacobians ``(V, 2N)``, ``(V, 2N, 6)`` for a model."""

    @jax.jit
    def run(intrinsics, coeffs, T, obj, img, mask):
        camera = Camera(intrinsics, coeffs, model)

        def residuals(eps, T_v, obj_v, img_v, m_v):
            p = se3.act((T_v @ se3.exp(eps))[None], obj_v)
            return ((project(camera, p) - img_v) * m_v[:, None]).reshape(-1)

        def one(T_v, obj_v, img_v, m_v):
            z = jnp.zeros(6)
            return residuals(z, T_v, obj_v, img_v, m_v), jax.jacfwd(residuals)(
                z, T_v, obj_v, img_v, m_v
            )

        return jax.vmap(one)(T, obj, img, mask.astype(jnp.float64))

    return run


def camera_pose_covariance(
    camera: Camera,
    observations: Observations,
    T_cam_target,
    sigma_px: float | None = None,
) -> CameraPoseCovariance:
    """Gauss–Newton covariance of each view's board pose from its corners.

    ``Σ_v = σ_px² (J_vᵀ J_v)⁻¹``, ``J_v`` the ``(2N_v, 6)`` Jacobian of view v's pixel residuals
    with respect to the right perturbation of ``T_cam_target_v`` (intrinsics fixed). At the PnP
    minimum (:func:`jaxcal.handeye.corners.estimate_camera_poses`) this is the first-order
    covariance of the pose for independent Gaussian pixel errors of standard deviation
    ``σ_px`` per coordinate.

    Args:
      camera: the calibrated camera (:class:`jaxcal.models.Camera`).
      observations: the corners (:class:`jaxcal.calib.Observations`), board points in metres.
      T_cam_target: ``(V, 4, 4)`` the PnP poses.
      sigma_px: pixel standard deviation per coordinate; None estimates it from the residuals
        at the poses, pooled over all views.

    Returns:
      :class:`CameraPoseCovariance`.

    Raises:
      jaxcal.InputError: a pose count different from the views', a non-positive ``sigma_px``,
        a view whose pose is not determined by its corners (singular ``JᵀJ``).
    """
    T = np.asarray(T_cam_target, dtype=np.float64)
    o = observations
    if T.shape != (o.n_views, 4, 4):
        raise InputError(
            f"T_cam_target: expected shape ({o.n_views}, 4, 4) (one pose per view), received "
            f"{T.shape}"
        )
    if sigma_px is not None and not (np.isfinite(sigma_px) and sigma_px > 0):
        raise InputError(f"sigma_px: expected a positive number, received {sigma_px!r}")
    r, J = _pnp_jacobian_kernel(camera.model)(
        jnp.asarray(camera.intrinsics),
        jnp.asarray(camera.coeffs),
        jnp.asarray(T),
        *(jnp.asarray(a) for a in (o.object_points, o.image_points, o.mask)),
    )
    r, J = np.asarray(r), np.asarray(J)
    n_obs = 2 * int(np.asarray(o.mask).sum())
    dof = n_obs - 6 * o.n_views
    if sigma_px is None:
        if dof <= 0:
            raise InputError(
                f"observations: {n_obs} coordinates for {o.n_views} poses leave no degrees of "
                "freedom to estimate the pixel noise; give sigma_px"
            )
        # exact corners (synthetic data) give 0: a floor keeps the weights defined
        sigma_px = max(float(np.sqrt(np.sum(r * r) / dof)), SIGMA_PX_FLOOR)
    H = np.einsum("vki,vkj->vij", J, J)
    cond = np.linalg.cond(H)
    bad = np.flatnonzero(~np.isfinite(cond) | (cond > 1e14))
    if bad.size:
        raise InputError(
            f"observations: the pose of view(s) {bad.tolist()} is not determined by its corners "
            "(singular Jacobian)"
        )
    cov = sigma_px**2 * np.linalg.inv(H)
    return CameraPoseCovariance(0.5 * (cov + np.swapaxes(cov, 1, 2)), float(sigma_px), int(dof))


def robot_covariance(rotation_sigma_deg: float, translation_sigma_mm: float) -> np.ndarray:
    """``(6, 6)`` isotropic covariance of a robot pose's right perturbation ``(rho, omega)``
    (gripper frame; metres, radians) from per-axis standard deviations, e.g. the robot's
    repeatability (a robot whose position scatters by 0.05 mm RMS in 3-D has a per-axis
    ``translation_sigma_mm = 0.05/√3``)."""
    for name, v in (("rotation_sigma_deg", rotation_sigma_deg),
                    ("translation_sigma_mm", translation_sigma_mm)):
        if not (np.isfinite(v) and v >= 0):
            raise InputError(f"{name}: expected a non-negative number, received {v!r}")
    d = np.r_[np.full(3, 1e-3 * translation_sigma_mm), np.full(3, np.radians(rotation_sigma_deg))]
    return np.diag(d**2)


def _pose_residual(eps, eta, X, Z, A, B, eye_to_hand):
    """Unweighted residual ``(6,)`` of one pose with its camera pose perturbed by ``eps`` and its
    robot pose by ``eta`` (right perturbations)."""
    A = A @ se3.exp(eta)
    # B' = T_target_cam = (T̂ exp(ε))⁻¹ eye-in-hand, B' = T_cam_target = T̂ exp(ε) eye-to-hand
    B = jnp.where(eye_to_hand, B @ se3.exp(eps), se3.exp(-eps) @ B)
    D = se3.inverse(Z) @ A @ X @ se3.inverse(B)
    return refine.discrepancy_residual(D)


@jax.jit
def _residual_covariances(X, Z, A, B, eye_to_hand, cov_cam, cov_rob):
    z = jnp.zeros(6)

    def one(A_i, B_i, Sc, Sr):
        Je = jax.jacfwd(_pose_residual, 0)(z, z, X, Z, A_i, B_i, eye_to_hand)
        Jn = jax.jacfwd(_pose_residual, 1)(z, z, X, Z, A_i, B_i, eye_to_hand)
        S = Je @ Sc @ Je.T + Jn @ Sr @ Jn.T
        return 0.5 * (S + S.T)

    return jax.vmap(one)(A, B, cov_cam, cov_rob)


def _as_covariances(name: str, cov, n: int) -> np.ndarray:
    """``(n, 6, 6)`` from None (zeros), one ``(6, 6)`` or ``(n, 6, 6)``; symmetric, finite."""
    if cov is None:
        return np.zeros((n, 6, 6))
    c = np.asarray(cov, dtype=np.float64)
    if c.shape == (6, 6):
        c = np.broadcast_to(c, (n, 6, 6))
    if c.shape != (n, 6, 6) or not np.all(np.isfinite(c)):
        raise InputError(
            f"{name}: expected a finite (6, 6) or ({n}, 6, 6) covariance, received shape "
            f"{np.shape(cov)}"
        )
    if np.abs(c - np.swapaxes(c, 1, 2)).max() > 1e-9 * max(np.abs(c).max(), 1e-300):
        raise InputError(f"{name}: expected symmetric covariances")
    eig = np.linalg.eigvalsh(c)
    if np.any(eig < -1e-12 * np.maximum(eig.max(axis=1, keepdims=True), 1e-300)):
        raise InputError(f"{name}: expected positive semi-definite covariances")
    return np.array(c)


def _check_sides(X, Z, A_prime, B_prime, setup) -> tuple[np.ndarray, np.ndarray]:
    """``(A', B')`` as float arrays after checking the set-up and the shapes (a Python error
    before tracing: any other ``setup`` string would silently be taken as eye-in-hand)."""
    if setup not in SETUPS:
        raise InputError(f"setup: expected one of {SETUPS}, received {setup!r}")
    A, B = np.asarray(A_prime, np.float64), np.asarray(B_prime, np.float64)
    if A.ndim != 3 or A.shape[1:] != (4, 4) or B.shape != A.shape or A.shape[0] == 0:
        raise InputError(
            f"A_prime, B_prime: expected two (n, 4, 4) arrays of the same n >= 1, received "
            f"{A.shape} and {B.shape}"
        )
    for name, T in (("X", X), ("Z", Z)):
        if np.shape(T) != (4, 4):
            raise InputError(f"{name}: expected a (4, 4) transform, received {np.shape(T)}")
    return A, B


def residual_covariances(
    X, Z, A_prime, B_prime, setup="eye-in-hand", camera_covariance=None, robot_covariance=None
) -> np.ndarray:
    """``(n, 6, 6)`` covariance of each pose's residual ``(t_D, log R_D)`` at ``(X, Z)``.

    Args:
      X, Z: ``(4, 4)`` the current transforms.
      A_prime, B_prime: ``(n, 4, 4)`` the sides of ``A'_i X = Z B'_i``
        (:func:`jaxcal.handeye.poses.robot_world_sides`).
      setup: "eye-in-hand" or "eye-to-hand" (how ``B'`` holds ``T_cam_target``).
      camera_covariance: ``(n, 6, 6)`` (or one ``(6, 6)``) of the right perturbation of each
        ``T_cam_target`` (target frame), e.g. :func:`camera_pose_covariance`; None: exact.
      robot_covariance: ``(6, 6)`` or ``(n, 6, 6)`` of the right perturbation of each
        ``T_base_gripper`` (gripper frame), e.g. :func:`robot_covariance`; None: exact.
    """
    A, B = _check_sides(X, Z, A_prime, B_prime, setup)
    n = A.shape[0]
    Sc = _as_covariances("camera_covariance", camera_covariance, n)
    Sr = _as_covariances("robot_covariance", robot_covariance, n)
    out = _residual_covariances(
        *(jnp.asarray(a) for a in (X, Z, A, B)), jnp.asarray(setup == "eye-to-hand"),
        jnp.asarray(Sc), jnp.asarray(Sr),
    )
    return np.asarray(out)


_TRANSLATION_BLOCK = np.diag([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
_ROTATION_BLOCK = np.diag([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])


def _neg_log_likelihood(u, r, S0, Gt, Gr):
    """``Σ_i r_iᵀ Σ_i⁻¹ r_i + log det Σ_i`` with ``Σ_i = S0_i + e^{u0} Gt_i + e^{u1} Gr_i``."""
    S = S0 + np.exp(u[0]) * Gt + np.exp(u[1]) * Gr
    _, logdet = np.linalg.slogdet(S)
    return float(np.sum(np.einsum("ni,ni->n", r, np.linalg.solve(S, r[..., None])[..., 0])
                        + logdet))


def estimate_robot_covariance(
    X, Z, A_prime, B_prime, setup="eye-in-hand", camera_covariance=None
) -> np.ndarray:
    """``(6, 6)`` isotropic robot covariance ``diag(s_t² I, s_r² I)`` (gripper frame; metres,
    radians) maximising the Gaussian likelihood of the residuals at ``(X, Z)`` with the camera
    covariances fixed (module docstring). Arguments as :func:`residual_covariances`."""
    import scipy.optimize

    A, B = np.asarray(A_prime, np.float64), np.asarray(B_prime, np.float64)
    X, Z = np.asarray(X, np.float64), np.asarray(Z, np.float64)
    r = np.asarray(_residuals_at(*(jnp.asarray(a) for a in (X, Z, A, B))))
    S0 = residual_covariances(X, Z, A, B, setup, camera_covariance, None)
    Gt = residual_covariances(X, Z, A, B, setup, None, _TRANSLATION_BLOCK)
    Gr = residual_covariances(X, Z, A, B, setup, None, _ROTATION_BLOCK)
    # moment starts: the residual's mean square per axis, translation and rotation
    st2 = max(float(np.mean(r[:, :3] ** 2)), 1e-30)
    sr2 = max(float(np.mean(r[:, 3:] ** 2)), 1e-30)
    u0 = np.log([st2, sr2])
    if camera_covariance is None:
        S0 = S0 + 1e-12 * np.diag(np.r_[np.full(3, st2), np.full(3, sr2)])  # keep Σ regular
    lo = u0 - np.log(1e12)  # down to 1e-6 of the residuals' RMS: zero for the weights
    res = scipy.optimize.minimize(
        _neg_log_likelihood, u0, args=(r, S0, Gt, Gr), method="L-BFGS-B",
        bounds=list(zip(lo, u0 + np.log(10.0), strict=True)),
    )
    u = np.where(res.x <= lo + 1e-6, -np.inf, res.x)  # at the lower bound: no robot noise
    return np.exp(u[0]) * _TRANSLATION_BLOCK + np.exp(u[1]) * _ROTATION_BLOCK


@jax.jit
def _residuals_at(X, Z, A, B):
    D = se3.inverse(Z)[None] @ A @ X[None] @ se3.inverse(B)
    return refine.discrepancy_residual(D)


def whitening(cov) -> np.ndarray:
    """``(n, 6, 6)`` matrices ``W_i = L_i⁻¹`` (``Σ_i = L_i L_iᵀ``, Cholesky), so that
    ``|W_i r|² = rᵀ Σ_i⁻¹ r``. Raises :class:`jaxcal.InputError` for a singular ``Σ_i`` (a pose
    whose residual has no uncertainty in some direction: give the other pose set's covariance
    too)."""
    c = np.asarray(cov, np.float64)
    scale = np.sqrt(np.abs(np.einsum("nii->ni", c))).max(axis=1)
    scale = np.where(np.isfinite(scale) & (scale > 0), scale, 1.0)
    c_unit = c / scale[:, None, None] ** 2
    ok = np.all(np.isfinite(c_unit), axis=(1, 2))
    eig = np.linalg.eigvalsh(np.where(ok[:, None, None], c_unit, 0.0))
    bad = np.flatnonzero(~ok | (eig.min(axis=1) <= 1e-14))
    if bad.size:
        raise InputError(
            f"covariance: the residual covariance of pose(s) {bad.tolist()} is singular (a "
            "direction without uncertainty); give camera_covariance and/or robot_covariance "
            "that cover all six directions"
        )
    L = np.linalg.cholesky(c)
    return np.linalg.inv(L)


@dataclass(frozen=True)
class WeightedResult:
    """The covariance-weighted refinement (:func:`refine_weighted`).

    Attributes:
      X, Z: ``(4, 4)`` refined transforms.
      cost: ``Σ_i r_iᵀ Σ_r,i⁻¹ r_i`` at the solution (the last round's weights).
      chi2_per_dof: ``cost / (6n − 12)``; about 1 when the given covariances describe the noise.
      converged: the last LM solve reported success; ``status`` its
        :class:`jaxcal._status.Status` name.
      covariance: ``(12, 12)`` of ``(ξ_X, ξ_Z)``, ``(J̃ᵀJ̃)⁻¹`` (right perturbations,
        ``(rho, omega)`` each; metres, radians), not rescaled by ``chi2_per_dof``.
      residual_covariance: ``(n, 6, 6)`` the ``Σ_r,i`` of the last round.
      rounds: the number of refine-and-re-evaluate rounds run.
      robot_covariance: ``(6, 6)`` the robot covariance of the last round (given or
        estimated; None when only the camera's was given).
    """

    X: np.ndarray
    Z: np.ndarray
    cost: float
    chi2_per_dof: float
    converged: bool
    status: str
    covariance: np.ndarray
    residual_covariance: np.ndarray
    rounds: int
    robot_covariance: np.ndarray | None = None


WEIGHT_ROUNDS = 2  # evaluate Σ_r at the start, refine, re-evaluate at the solution, refine
ESTIMATE_ROUNDS = 3  # rounds with the robot covariance estimated (estimate, refine)


def refine_weighted(
    X0,
    Z0,
    A_prime,
    B_prime,
    setup: str = "eye-in-hand",
    camera_covariance=None,
    robot_covariance=None,
    rounds: int = WEIGHT_ROUNDS,
) -> WeightedResult:
    """Minimise ``Σ_i r_iᵀ Σ_r,i⁻¹ r_i`` over ``(X, Z)`` by LM from ``(X0, Z0)``.

    ``Σ_r,i`` (:func:`residual_covariances`) depends on ``(X, Z)`` through the lever arms, so it
    is evaluated at the current estimate and held fixed during each LM solve, ``rounds`` times
    (see the module docstring).

    Args:
      X0, Z0: ``(4, 4)`` the start (e.g. the global solution).
      A_prime, B_prime, setup, camera_covariance, robot_covariance: as
        :func:`residual_covariances` (at least one covariance); ``robot_covariance="estimate"``
        estimates an isotropic one from the residuals in each round
        (:func:`estimate_robot_covariance`).
      rounds: refine-and-re-evaluate rounds (≥ 1; at least ``ESTIMATE_ROUNDS`` when
        estimating).

    Returns:
      :class:`WeightedResult`.

    Raises:
      jaxcal.InputError: no covariance given, a singular residual covariance, ``rounds < 1``.
    """
    if camera_covariance is None and robot_covariance is None:
        raise InputError(
            "camera_covariance, robot_covariance: the weighted refinement needs at least one"
        )
    if int(rounds) < 1:
        raise InputError(f"rounds: expected at least 1, received {rounds!r}")
    X, Z = np.asarray(X0, np.float64), np.asarray(Z0, np.float64)
    A, B = np.asarray(A_prime, np.float64), np.asarray(B_prime, np.float64)
    estimate = isinstance(robot_covariance, str)
    if estimate and robot_covariance != "estimate":
        raise InputError(
            f"robot_covariance: expected a (6, 6) covariance or 'estimate', received "
            f"{robot_covariance!r}"
        )
    rounds = max(int(rounds), ESTIMATE_ROUNDS) if estimate else int(rounds)
    Sr = robot_covariance
    for _ in range(rounds):
        if estimate:
            Sr = estimate_robot_covariance(X, Z, A, B, setup, camera_covariance)
        S = residual_covariances(X, Z, A, B, setup, camera_covariance, Sr)
        W = jnp.asarray(whitening(S))
        Xj, Zj, status = refine._refine(
            refine.weighted_residuals, jnp.asarray(X), jnp.asarray(Z),
            (jnp.asarray(A), jnp.asarray(B), W), refine.MAX_STEPS,
        )
        X, Z = np.asarray(Xj), np.asarray(Zj)
    C, cost = refine.weighted_covariance(X, Z, A, B, W)
    dof = max(6 * A.shape[0] - 12, 1)
    return WeightedResult(
        X, Z, cost, cost / dof, int(status) == Status.converged, status_name(status), C,
        S, rounds, None if Sr is None else np.asarray(Sr),
    )
