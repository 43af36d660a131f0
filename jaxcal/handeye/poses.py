"""Hand-eye set-ups, input validation and motion pairs.

Both set-ups are written as one robot-world equation ``A'_i X = Z B'_i`` (``docs/handeye.md``):

=================  =========================  ==================  ==================
set-up             ``A'_i``                   ``X``               ``Z``
=================  =========================  ==================  ==================
``eye-in-hand``    ``T_base_gripper_i``       ``T_gripper_cam``   ``T_base_target``
                   ``B'_i = T_target_cam_i``
``eye-to-hand``    ``T_base_gripper_i``       ``T_gripper_target`` ``T_base_cam``
                   ``B'_i = T_cam_target_i``
=================  =========================  ==================  ==================

Both sides equal ``T_base_cam`` (eye-in-hand) or ``T_base_target`` (eye-to-hand) at pose i.
Eliminating ``Z`` between poses i, j gives ``A_ij X = X B_ij`` with ``A_ij = A'_j⁻¹ A'_i``,
``B_ij = B'_j⁻¹ B'_i``; eliminating ``X`` gives ``A_ij Z = Z B_ij`` with ``A_ij = A'_j A'_i⁻¹``,
``B_ij = B'_j B'_i⁻¹``. Pairs are all ``i < j`` (as OpenCV's ``calibrateHandEye``).
"""

from __future__ import annotations

import warnings
from functools import partial
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcal._errors import InputError, JaxcalWarning
from jaxcal.geometry import se3, so3

__all__ = [
    "SETUPS",
    "Setup",
    "validate_poses",
    "robot_world_sides",
    "all_pairs",
    "motion_pairs",
    "check_motion",
    "check_pairing",
    "MotionReport",
    "PairingReport",
]

Setup = Literal["eye-in-hand", "eye-to-hand"]
SETUPS = ("eye-in-hand", "eye-to-hand")

ORTHONORMAL_TOL = 1e-6  # max |RᵀR − I| and |det R − 1| accepted for an input rotation
MIN_POSES = 3
# Motion pairs whose rotation is below this angle carry almost no information on the rotation.
MIN_PAIR_ANGLE_DEG = 2.0
# Singular values (relative to the largest) of the angle-weighted rotation axes of the pairs:
# below AXIS_DEGENERATE_RTOL the rotations are about one axis (X is not determined: InputError);
# below AXIS_WEAK_RTOL fewer than 3 independent axes (warning).
AXIS_DEGENERATE_RTOL = 1e-3
AXIS_WEAK_RTOL = 0.05
# Screw invariants of paired motions: the median rotation-angle disagreement above which the
# robot and camera poses do not pair up (measurement noise gives a fraction of a degree) ...
MISPAIRED_DEG = 2.0
# ... and the factor between the translations along the screw axes above which their units
# differ (mm against m gives 1000).
UNIT_FACTOR = 30.0


def _as_transforms(name: str, T) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"{name}: expected shape (n, 4, 4), received {T.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(T), axis=(1, 2)))
    if bad.size:
        raise InputError(f"{name}: expected finite values, pose(s) {bad.tolist()} are not")
    R = T[:, :3, :3]
    orth = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((orth > ORTHONORMAL_TOL) | (np.abs(det - 1.0) > ORTHONORMAL_TOL))
    if bad.size:
        i = int(bad[0])
        raise InputError(
            f"{name}: expected orthonormal rotations with det +1 (tolerance {ORTHONORMAL_TOL}), "
            f"pose(s) {bad.tolist()} are not (pose {i}: max |RᵀR − I| = {orth[i]:.3g}, "
            f"det = {det[i]:.6g})"
        )
    last = np.abs(T[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    bad = np.flatnonzero(last > 1e-12)
    if bad.size:
        raise InputError(f"{name}: expected last row (0, 0, 0, 1), pose(s) {bad.tolist()} differ")
    return T


def validate_poses(
    T_base_gripper, T_cam_target, setup: str = "eye-in-hand"
) -> tuple[np.ndarray, np.ndarray]:
    """Host-side checks of the two pose sets; raises :class:`jaxcal.InputError`.

    Checks: shapes ``(n, 4, 4)``, the same ``n``, ``n ≥ 3``, finite values, orthonormal
    rotations (det +1), homogeneous last row, a known ``setup``.

    Returns:
      The two arrays as float64 numpy arrays.
    """
    if setup not in SETUPS:
        raise InputError(f"setup: expected one of {SETUPS}, received {setup!r}")
    Tb = _as_transforms("T_base_gripper", T_base_gripper)
    Tc = _as_transforms("T_cam_target", T_cam_target)
    if Tb.shape[0] != Tc.shape[0]:
        raise InputError(
            f"T_base_gripper, T_cam_target: expected the same number of poses, received "
            f"{Tb.shape[0]} and {Tc.shape[0]}"
        )
    if Tb.shape[0] < MIN_POSES:
        raise InputError(
            f"T_base_gripper, T_cam_target: expected at least {MIN_POSES} poses, received "
            f"{Tb.shape[0]}"
        )
    return Tb, Tc


@partial(jax.jit, static_argnames=("setup",))
def robot_world_sides(T_base_gripper, T_cam_target, setup: str = "eye-in-hand"):
    """``(A', B')`` of ``A'_i X = Z B'_i`` for the set-up (table in the module docstring)."""
    A = jnp.asarray(T_base_gripper, dtype=jnp.float64)
    Tc = jnp.asarray(T_cam_target, dtype=jnp.float64)
    B = se3.inverse(Tc) if setup == "eye-in-hand" else Tc
    return A, B


def all_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(i, j)`` of all pairs ``i < j`` in OpenCV's order (i outer, j inner)."""
    return np.triu_indices(n, k=1)


@partial(jax.jit, static_argnames=("unknown",))
def motion_pairs(A_prime: Array, B_prime: Array, unknown: str = "X") -> tuple[Array, Array]:
    """Relative motions ``(A_ij, B_ij)`` of all pairs ``i < j`` for ``A X = X B``.

    Args:
      A_prime, B_prime: ``(n, 4, 4)`` sides of ``A'_i X = Z B'_i``.
      unknown: ``"X"`` (eliminate Z: ``A_ij = A'_j⁻¹A'_i``, ``B_ij = B'_j⁻¹B'_i``) or ``"Z"``
        (eliminate X: ``A_ij = A'_j A'_i⁻¹``, ``B_ij = B'_j B'_i⁻¹``).

    Returns:
      ``(A, B)``, each ``(n(n−1)/2, 4, 4)``.
    """
    i, j = all_pairs(A_prime.shape[0])
    if unknown == "X":
        return se3.inverse(A_prime[j]) @ A_prime[i], se3.inverse(B_prime[j]) @ B_prime[i]
    if unknown == "Z":
        return A_prime[j] @ se3.inverse(A_prime[i]), B_prime[j] @ se3.inverse(B_prime[i])
    raise InputError(f"unknown: expected 'X' or 'Z', received {unknown!r}")


_log = jax.jit(so3.log)


class MotionReport:
    """How informative the rotations of the motion pairs are (host-side, numpy).

    Attributes:
      pair_angles_deg: ``(K,)`` rotation angle of each pair motion (robot side).
      n_informative: pairs with angle ≥ ``MIN_PAIR_ANGLE_DEG``.
      axis_singular_values: singular values (descending, relative to the largest) of the
        stacked ``angle · axis`` vectors of the informative pairs.
      degenerate: all rotations about one axis (or no informative pair).
      weak: fewer than three independent rotation axes.
    """

    def __init__(self, A_pairs: np.ndarray):
        R = np.asarray(A_pairs)[:, :3, :3]
        rv = np.asarray(_log(R))
        ang = np.linalg.norm(rv, axis=1)
        self.pair_angles_deg = np.degrees(ang)
        informative = self.pair_angles_deg >= MIN_PAIR_ANGLE_DEG
        self.n_informative = int(informative.sum())
        if self.n_informative == 0:
            self.axis_singular_values = np.zeros(3)
        else:
            ax = rv[informative] / ang[informative, None]
            s = np.linalg.svd(ax * np.sin(ang[informative, None] / 2), compute_uv=False)
            s = np.pad(s, (0, 3 - s.size))
            self.axis_singular_values = s / s[0]
        self.degenerate = (
            self.n_informative == 0 or self.axis_singular_values[1] < AXIS_DEGENERATE_RTOL
        )
        self.weak = self.axis_singular_values[2] < AXIS_WEAK_RTOL


def check_motion(A_pairs, *, name: str = "T_base_gripper") -> MotionReport:
    """Reject or warn about uninformative robot motion (host-side).

    Raises :class:`jaxcal.InputError` when every informative pair rotates about (nearly) the
    same axis or none rotates by ``MIN_PAIR_ANGLE_DEG``: the hand-eye rotation is then not
    determined, nor the translation along the axis. Warns (:class:`jaxcal.JaxcalWarning`) when
    the axes span fewer than three independent directions, or when fewer than half of the
    pairs rotate by ``MIN_PAIR_ANGLE_DEG``.
    """
    rep = MotionReport(np.asarray(A_pairs))
    if rep.degenerate:
        raise InputError(
            f"{name}: expected rotations about at least two different axes, received motions "
            f"whose rotation axes are (nearly) parallel (axis singular values "
            f"{np.round(rep.axis_singular_values, 6).tolist()}, {rep.n_informative} of "
            f"{rep.pair_angles_deg.size} pairs rotate by ≥ {MIN_PAIR_ANGLE_DEG}°): the hand-eye "
            f"rotation is not determined"
        )
    if rep.weak:
        warnings.warn(
            f"{name}: the rotation axes of the motions span fewer than three independent "
            f"directions (relative singular values {np.round(rep.axis_singular_values, 4).tolist()}"
            f"): the result is poorly conditioned; rotate about more axes",
            JaxcalWarning,
            stacklevel=3,
        )
    if rep.n_informative < 0.5 * rep.pair_angles_deg.size and rep.n_informative < 3:
        warnings.warn(
            f"{name}: only {rep.n_informative} of {rep.pair_angles_deg.size} motion pairs rotate "
            f"by ≥ {MIN_PAIR_ANGLE_DEG}°: the rotation is poorly determined",
            JaxcalWarning,
            stacklevel=3,
        )
    return rep


class PairingReport:
    """Screw invariants of the motion pairs ``A_k X = X B_k`` (host-side, numpy).

    ``A_k`` and ``B_k = X⁻¹ A_k X`` are conjugate, so their rotation angles θ and their
    translations along the screw axis ``d = t·a`` are equal whatever X is (Chen 1991, "A screw
    motion approach to uniqueness analysis of head-eye geometry", CVPR): poses paired wrongly
    break the angles, translations in other units scale ``d``.

    Attributes:
      angle_diff_deg: ``(K,)`` ``|θ_A − θ_B|`` per pair, degrees.
      median_angle_diff_deg: their median.
      translation_factor: median ``|d_A| / |d_B|`` over the pairs that rotate by at least
        ``MIN_PAIR_ANGLE_DEG`` and translate along their axis (NaN when none does).
      mispaired: ``median_angle_diff_deg > MISPAIRED_DEG``.
      unit_mismatch: the factor is beyond ``UNIT_FACTOR`` either way.
    """

    def __init__(self, A_pairs: np.ndarray, B_pairs: np.ndarray):
        rv = [np.asarray(_log(np.asarray(P)[:, :3, :3])) for P in (A_pairs, B_pairs)]
        ang = [np.linalg.norm(r, axis=1) for r in rv]
        self.angle_diff_deg = np.degrees(np.abs(ang[0] - ang[1]))
        self.median_angle_diff_deg = float(np.median(self.angle_diff_deg))
        d = [np.abs(np.einsum("ki,ki->k", r, np.asarray(P)[:, :3, 3])) / np.maximum(a, 1e-300)
             for r, P, a in zip(rv, (A_pairs, B_pairs), ang, strict=True)]
        use = (np.degrees(np.minimum(*ang)) >= MIN_PAIR_ANGLE_DEG) & (d[0] > 0) & (d[1] > 0)
        self.translation_factor = (float(np.median(d[0][use] / d[1][use])) if use.any()
                                   else float("nan"))
        self.mispaired = self.median_angle_diff_deg > MISPAIRED_DEG
        f = self.translation_factor
        self.unit_mismatch = bool(np.isfinite(f) and not 1 / UNIT_FACTOR <= f <= UNIT_FACTOR)


def check_pairing(A_pairs, B_pairs, names=("T_base_gripper", "T_cam_target")) -> PairingReport:
    """Warn (:class:`jaxcal.JaxcalWarning`) when the robot and camera motions cannot be the same
    motions seen from two frames (:class:`PairingReport`): poses paired in the wrong order, or
    translations in different units. A certificate of global optimality of the fit says nothing
    about this."""
    rep = PairingReport(np.asarray(A_pairs), np.asarray(B_pairs))
    if rep.mispaired:
        warnings.warn(
            f"{names[0]}, {names[1]}: the motions' rotation angles disagree by a median of "
            f"{rep.median_angle_diff_deg:.3g}° (paired poses agree to the noise): the poses are "
            "probably not paired correctly (rows in a different order?)",
            JaxcalWarning,
            stacklevel=3,
        )
    if rep.unit_mismatch:
        warnings.warn(
            f"{names[0]}, {names[1]}: the translations along the motions' screw axes differ by a "
            f"factor of {rep.translation_factor:.4g}: the two files use different length units "
            "(mm and m?)",
            JaxcalWarning,
            stacklevel=3,
        )
    return rep
