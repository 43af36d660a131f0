"""Synthetic hand-eye data with known truth (host-side, numpy).

A target is fixed in front of the robot (eye-in-hand) or carried by the gripper (eye-to-hand);
the camera looks at the target from ``n`` viewpoints on a cap of a sphere around it, each with
a random roll. Robot poses follow from the chain
``T_base_gripper_i = T_base_target T_target_cam_i T_gripper_cam⁻¹`` (eye-in-hand) or
``T_base_gripper_i = T_base_cam T_cam_target_i T_gripper_target⁻¹`` (eye-to-hand).
Noise: a right perturbation ``T ← T exp(ξ)`` of both pose sets, with isotropic Gaussian rotation
and translation parts whose RMS magnitudes are ``rot_noise_deg`` and ``trans_noise_mm``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from jaxcal.handeye.diagnostics import _inv

__all__ = ["HandEyeScene", "make_scene"]


@dataclass(frozen=True)
class HandEyeScene:
    """Synthetic data and its truth (metres).

    Attributes:
      setup: "eye-in-hand" or "eye-to-hand".
      T_base_gripper: ``(n, 4, 4)`` robot poses (noisy).
      T_cam_target: ``(n, 4, 4)`` target poses in the camera (noisy).
      X_true: ``T_gripper_cam`` (eye-in-hand) or ``T_gripper_target`` (eye-to-hand).
      Z_true: ``T_base_target`` (eye-in-hand) or ``T_base_cam`` (eye-to-hand).
    """

    setup: str
    T_base_gripper: np.ndarray
    T_cam_target: np.ndarray
    X_true: np.ndarray
    Z_true: np.ndarray


def _transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def _perturb(rng: np.random.Generator, T: np.ndarray, rot_deg: float, trans_m: float) -> np.ndarray:
    n = T.shape[0]
    rv = rng.normal(size=(n, 3)) * np.radians(rot_deg) / np.sqrt(3.0)
    dt = rng.normal(size=(n, 3)) * trans_m / np.sqrt(3.0)
    return T @ _transform(Rotation.from_rotvec(rv).as_matrix(), dt)


def make_scene(
    seed: int | np.random.Generator = 0,
    n_poses: int = 15,
    rot_noise_deg: float = 0.1,
    trans_noise_mm: float = 1.0,
    setup: str = "eye-in-hand",
    cone_deg: float = 30.0,
    roll_deg: float = 25.0,
    distance_m: tuple[float, float] = (0.5, 1.0),
) -> HandEyeScene:
    """Random hand-eye scene with known ``X``, ``Z``.

    Args:
      seed: integer seed or a numpy ``Generator``.
      n_poses: number of robot poses.
      rot_noise_deg, trans_noise_mm: RMS noise added to both pose sets.
      setup: "eye-in-hand" or "eye-to-hand".
      cone_deg: half-angle of the cap of viewing directions around the target normal.
      roll_deg: largest roll of the camera about its optical axis.
      distance_m: range of camera–target distances.

    Relative rotations between poses stay below ``2·(cone_deg + roll_deg)``, below 120° with the
    defaults, the range where every classical method's quaternion sign convention agrees.
    """
    if setup not in ("eye-in-hand", "eye-to-hand"):
        raise ValueError(f"setup: expected 'eye-in-hand' or 'eye-to-hand', received {setup!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    # Camera poses about the target: optical axis (+z) towards the target centre.
    dirs = []
    while len(dirs) < n_poses:
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        if v[2] < 0:
            v = -v
        if np.degrees(np.arccos(v[2])) <= cone_deg:
            dirs.append(v)
    dirs = np.array(dirs)
    dist = rng.uniform(*distance_m, size=n_poses)
    centres = dirs * dist[:, None]  # camera centres in the target frame (target normal +z)
    T_target_cam = np.zeros((n_poses, 4, 4))
    for k in range(n_poses):
        z = -dirs[k]
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R_look = np.stack([x, y, z], axis=1)
        roll = Rotation.from_rotvec([0.0, 0.0, np.radians(rng.uniform(-roll_deg, roll_deg))])
        T_target_cam[k] = _transform(R_look @ roll.as_matrix(), centres[k])
    # The transform between the gripper and what it carries: any rotation, ~10 cm offset.
    X = _transform(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-0.15, 0.15, 3))
    Z = _transform(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-1.0, 1.0, 3))
    T_cam_target = _inv(T_target_cam)
    T_carried = T_target_cam if setup == "eye-in-hand" else T_cam_target
    T_base_gripper = Z @ T_carried @ _inv(X)
    T_base_gripper = _perturb(rng, T_base_gripper, rot_noise_deg, trans_noise_mm * 1e-3)
    T_cam_target = _perturb(rng, T_cam_target, rot_noise_deg, trans_noise_mm * 1e-3)
    return HandEyeScene(setup, T_base_gripper, T_cam_target, X, Z)
