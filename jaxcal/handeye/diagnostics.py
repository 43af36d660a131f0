"""Diagnostics of a hand-eye solution: per-pose residuals, consistency, outliers (host-side).

For a solution ``(X, Z)`` of ``A'_i X = Z B'_i`` (see :mod:`jaxcal.handeye.poses`), pose ``i``
predicts the constant transform ``Z_i = A'_i X B'_i⁻¹`` (``T_base_target`` seen through pose i
in eye-in-hand, ``T_base_cam`` in eye-to-hand). Its residual is the rotation angle (degrees) and
translation (mm) of ``Z⁻¹ Z_i``; the *consistency* is the spread of the ``Z_i`` about their
mean (independent of the estimate ``Z``), the quantity of ``opencv_handeye_reference.json``:
mean and largest angle to the chordal mean rotation, RMS and largest distance to the mean
translation.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass

import jax
import numpy as np

from jaxcal._errors import JaxcalWarning
from jaxcal.geometry import so3

__all__ = [
    "PoseResiduals",
    "Consistency",
    "mean_transform",
    "predicted_constants",
    "pose_residuals",
    "consistency",
    "find_outliers",
    "warn_outliers",
]

_angle_between = jax.jit(so3.angle_between)

# A pose is an outlier when its residual exceeds the median by OUTLIER_MADS robust standard
# deviations (1.4826·MAD) and is at least OUTLIER_MIN_RATIO times the median.
OUTLIER_MADS = 5.0
OUTLIER_MIN_RATIO = 3.0
# ... and above these floors (residuals of exact data are never outliers).
OUTLIER_FLOOR_DEG = 1e-3
OUTLIER_FLOOR_MM = 1e-3


def _inv(T: np.ndarray) -> np.ndarray:
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros(T.shape)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def mean_transform(T: np.ndarray) -> np.ndarray:
    """Chordal mean: rotation nearest to ``Σ R_i`` (SVD, det +1), mean translation.

    ``(n, 4, 4) -> (4, 4)``.
    """
    T = np.asarray(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:, :3, :3].sum(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    out = np.eye(4)
    out[:3, :3] = U @ D @ Vt
    out[:3, 3] = T[:, :3, 3].mean(axis=0)
    return out


def predicted_constants(A_prime: np.ndarray, B_prime: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``Z_i = A'_i X B'_i⁻¹`` for every pose, ``(n, 4, 4)``."""
    return np.asarray(A_prime) @ np.asarray(X) @ _inv(np.asarray(B_prime))


@dataclass(frozen=True)
class PoseResiduals:
    """Per-pose residuals of ``Z⁻¹ Z_i``: ``rotation_deg (n,)`` and ``translation_mm (n,)``."""

    rotation_deg: np.ndarray
    translation_mm: np.ndarray

    def to_json(self) -> list[dict]:
        return [
            {"pose": i, "rotation_deg": float(r), "translation_mm": float(t)}
            for i, (r, t) in enumerate(zip(self.rotation_deg, self.translation_mm, strict=True))
        ]


@dataclass(frozen=True)
class Consistency:
    """Spread of the predicted constants ``Z_i`` about their mean.

    Attributes:
      rotation_deg: mean angle to the chordal mean rotation.
      rotation_deg_max: largest angle.
      translation_mm: RMS distance to the mean translation.
      translation_mm_max: largest distance.
    """

    rotation_deg: float
    rotation_deg_max: float
    translation_mm: float
    translation_mm_max: float

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def pose_residuals(A_prime, B_prime, X, Z) -> PoseResiduals:
    """Residual of each pose: ``Z⁻¹ A'_i X B'_i⁻¹`` as an angle (deg) and a distance (mm)."""
    Zi = predicted_constants(A_prime, B_prime, X)
    E = _inv(np.asarray(Z))[None] @ Zi
    rot = np.degrees(np.asarray(_angle_between(np.eye(3)[None], E[:, :3, :3])))
    return PoseResiduals(rot, 1e3 * np.linalg.norm(E[:, :3, 3], axis=1))


def consistency(A_prime, B_prime, X) -> Consistency:
    """Spread of ``Z_i = A'_i X B'_i⁻¹`` about their chordal mean (see the module docstring)."""
    Zi = predicted_constants(A_prime, B_prime, X)
    Zm = mean_transform(Zi)
    ang = np.degrees(np.asarray(_angle_between(Zm[None, :3, :3], Zi[:, :3, :3])))
    d = np.linalg.norm(Zi[:, :3, 3] - Zm[None, :3, 3], axis=1)
    return Consistency(
        float(ang.mean()),
        float(ang.max()),
        float(1e3 * np.sqrt(np.mean(d**2))),
        float(1e3 * d.max()),
    )


def find_outliers(res: PoseResiduals) -> np.ndarray:
    """Indices of poses whose rotation or translation residual is far above the others."""
    bad = np.zeros(res.rotation_deg.shape, dtype=bool)
    for r, floor in ((res.rotation_deg, OUTLIER_FLOOR_DEG), (res.translation_mm, OUTLIER_FLOOR_MM)):
        med = np.median(r)
        mad = 1.4826 * np.median(np.abs(r - med))
        bad |= (r > med + OUTLIER_MADS * mad) & (r > OUTLIER_MIN_RATIO * med) & (r > floor)
    return np.flatnonzero(bad)


def warn_outliers(res: PoseResiduals) -> np.ndarray:
    """:func:`find_outliers`, with a :class:`jaxcal.JaxcalWarning` naming the poses."""
    idx = find_outliers(res)
    if idx.size:
        details = ", ".join(
            f"{i} ({res.rotation_deg[i]:.3g}°, {res.translation_mm[i]:.3g} mm)" for i in idx
        )
        warnings.warn(
            f"outlier pose(s) {idx.tolist()}: residuals {details} against median "
            f"{np.median(res.rotation_deg):.3g}°, {np.median(res.translation_mm):.3g} mm; check "
            f"these robot/camera pose pairs (wrong pairing, bad detection) or drop them",
            JaxcalWarning,
            stacklevel=3,
        )
    return idx
