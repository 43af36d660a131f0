"""Camera poses from board corners with known intrinsics, and matching views to robot poses.

``estimate_camera_poses`` is a planar PnP built from jaxcal's calibration pieces, no OpenCV:

1. the detected corners are unprojected with the fixed camera (:func:`jaxcal.models.unproject`)
   to normalised undistorted coordinates;
2. a homography board → normalised plane per view (:func:`jaxcal.geometry.find_homography`)
   gives the starting pose (:func:`jaxcal.calib.zhang.pose_from_homography` with ``K = I``);
3. the block Levenberg–Marquardt of the calibration (:func:`jaxcal.calib.core.refine`,
   :mod:`jaxcal.calib.lm`), with every intrinsic parameter fixed (a zero tie matrix), minimises
   each view's reprojection error over its pose.

At a converged ``jaxcal calibrate`` (or ``cv2.calibrateCamera``) solution the gradient with
respect to each pose vanishes, so with the same intrinsics step 3 returns that calibration's
per-view poses.

``match_views`` pairs the views of a corners file with the rows of a robot CSV (see its
docstring); ``match_robot_corners`` applies it to the read files (a robot CSV from
:func:`jaxcal.handeye.io.read_pose_csv`, a :class:`jaxcal.io.CornerSet`; the reading is the
caller's, so this module stays below :mod:`jaxcal.io`).
"""

from __future__ import annotations

import functools
import pathlib
import re
from collections.abc import Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal._errors import InputError
from jaxcal._status import Status, status_name
from jaxcal.calib import core, lm, zhang
from jaxcal.calib.observations import Observations, make_observations
from jaxcal.geometry import find_homography, se3
from jaxcal.handeye.io import unique_index
from jaxcal.models import Camera, unproject

__all__ = [
    "CameraPoses",
    "estimate_camera_poses",
    "match_robot_corners",
    "match_views",
    "RobotCorners",
]


EXACT_RMS_PX = 1e-9  # a stall with every view's RMS below this is convergence (exact data)


@dataclass(frozen=True)
class CameraPoses:
    """Per-view board poses from corners (host-side, numpy).

    Attributes:
      T_cam_target: ``(V, 4, 4)`` board → camera, in the board unit (metres for hand-eye).
      rms_px: ``(V,)`` reprojection RMS of each view at its pose, pixels.
      status: the LM status, a :class:`jaxcal._status.Status` name (``"converged"``,
        ``"max_steps"``, ...).
    """

    T_cam_target: np.ndarray
    rms_px: np.ndarray
    status: str


@functools.cache
def _pose_kernel(model):
    """The jitted PnP of all views for a camera model (one compilation per model)."""

    @jax.jit
    def run(theta, obj, img, mask, options):
        w = mask.astype(jnp.float64)
        rays, _ = unproject(Camera(theta[:5], theta[5:], model), img)
        z = jnp.where(rays[..., 2:3] > 1e-12, rays[..., 2:3], 1.0)
        p = rays[..., :2] / z
        ok = mask & (rays[..., 2] > 1e-12)
        Hs = jax.vmap(find_homography)(obj[..., :2], p, ok)
        R0, t0 = jax.vmap(lambda H: zhang.pose_from_homography(jnp.eye(3), H))(Hs)
        good = jnp.all(jnp.isfinite(R0), axis=(1, 2)) & jnp.all(jnp.isfinite(t0), axis=1)
        R0 = jnp.where(good[:, None, None], R0, jnp.broadcast_to(jnp.eye(3), R0.shape))
        t0 = jnp.where(good[:, None], t0, jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), t0.shape))
        P = theta.shape[0]
        out = core.refine(model, theta, R0, t0, obj, img, w, jnp.zeros((P, P)), options)
        T = se3.from_rotation_translation(out.R, out.t)
        n = jnp.maximum(jnp.sum(mask, axis=-1), 1)
        rms = jnp.sqrt(jnp.sum(out.residuals**2, axis=-1) / n)
        return T, rms, out.status

    return run


def estimate_camera_poses(
    camera: Camera,
    observations: Observations,
    options: lm.LMOptions = lm.LMOptions(),
) -> CameraPoses:
    """``T_cam_target`` of every view by PnP with fixed intrinsics (see the module docstring).

    Args:
      camera: the calibrated camera (intrinsics and distortion stay fixed).
      observations: :class:`jaxcal.calib.Observations` (``(V, N, 3)`` board points in the
        board unit, ``(V, N, 2)`` pixels, ``(V, N)`` mask), e.g. from
        :func:`jaxcal.calib.observations.make_observations`.
      options: LM options.

    Returns:
      :class:`CameraPoses`.

    Raises:
      jaxcal.InputError: a view with fewer than 4 corners.
    """
    counts = np.asarray(jnp.sum(observations.mask, axis=-1))
    if np.any(counts < 4):
        raise InputError(
            f"corners: each view needs at least 4 corners for its pose, view(s) "
            f"{np.flatnonzero(counts < 4).tolist()} have fewer"
        )
    theta = jnp.concatenate([jnp.asarray(camera.intrinsics), jnp.asarray(camera.coeffs)])
    o = observations
    data = (jnp.asarray(a) for a in (o.object_points, o.image_points, o.mask))
    T, rms, status = _pose_kernel(camera.model)(theta, *data, options)
    rms = np.asarray(rms)
    status = Status(int(status))
    if status is Status.stalled and rms.max() < EXACT_RMS_PX:  # no step lowers a zero residual
        status = Status.converged
    return CameraPoses(np.asarray(T), rms, status_name(status))


def _integer_key(text: str) -> int | None:
    """The integer of a key like ``"07"``, ``"07.png"`` or ``"img_07.png"`` (last digit run)."""
    stem = pathlib.PurePath(str(text).strip()).stem
    runs = re.findall(r"\d+", stem)
    return int(runs[-1]) if runs else None


def match_views(
    view_names: Sequence[str],
    robot_columns: dict[str, list[str]],
    n_robot: int,
    view_pose_rows: Sequence[str | None] | None = None,
) -> list[int]:
    """Index of the robot row of each view.

    Rules, first that applies:

    1. the robot CSV has an ``image`` column: a view matches the row with its file name;
    2. each view carries a ``pose_row`` field (corners file): it matches the robot row with that
       ``pose_row`` (or the row of that 1-based number when the CSV has no ``pose_row`` column);
    3. the robot CSV has a ``pose_row`` column and every view name has a number (``07.png``):
       the view matches the row whose ``pose_row`` is that number (``handeye_kuka_1``: image
       ``NN.png`` belongs to pose ``NN``);
    4. otherwise by order, and the counts must agree.

    Robot rows without a view are left out. Raises :class:`jaxcal.InputError` when a view has no
    robot row, two views claim the same row, or (rule 4) the counts differ.
    """
    names = [str(v) for v in view_names]

    def by_key(keys, lookup, what):
        out, missing = [], []
        for name, k in zip(names, keys, strict=True):
            if k not in lookup:
                missing.append(name)
            else:
                out.append(lookup[k])
        if missing:
            raise InputError(f"corners: view(s) {missing} have no robot pose ({what})")
        if len(set(out)) != len(out):
            dup = sorted({names[i] for i, r in enumerate(out) if out.count(r) > 1})
            raise InputError(f"corners: views {dup} match the same robot pose ({what})")
        return out

    if "image" in robot_columns:
        lookup = unique_index([pathlib.PurePath(v.strip()).name for v in robot_columns["image"]],
                              "robot poses: image")
        return by_key([pathlib.PurePath(n).name for n in names], lookup, "by image name")
    rows = robot_columns.get("pose_row")
    row_lookup = (
        unique_index([_integer_key(v) for v in rows], "robot poses: pose_row")
        if rows is not None
        else {i + 1: i for i in range(n_robot)}
    )
    if view_pose_rows is not None and all(v is not None for v in view_pose_rows):
        return by_key([_integer_key(str(v)) for v in view_pose_rows], row_lookup, "by pose_row")
    keys = [_integer_key(n) for n in names]
    if rows is not None and all(k is not None for k in keys):
        return by_key(keys, row_lookup, "pose_row from the number in the view name")
    if len(names) != n_robot:
        raise InputError(
            f"corners: {len(names)} views and {n_robot} robot poses, matched by order: expected "
            f"the same number (or give the robot CSV a pose_row or image column)"
        )
    return list(range(n_robot))


@dataclass(frozen=True)
class RobotCorners:
    """Robot poses matched to the views of a corners file.

    Attributes:
      T_base_gripper: ``(V, 4, 4)`` the robot pose of each view, metres.
      observations: the corners, padded (:class:`jaxcal.calib.Observations`).
      names: the V view names.
      robot_rows: the V indices of the matched robot rows (0-based) in the CSV.
      robot_keys: the V ``pose_row`` values of those rows (their 1-based numbers without one).
      n_robot: rows in the robot CSV.
    """

    T_base_gripper: np.ndarray
    observations: Observations
    names: tuple[str, ...]
    robot_rows: tuple[int, ...]
    robot_keys: tuple[str, ...]
    n_robot: int


def match_robot_corners(T_base_gripper, robot_columns, corner_set) -> RobotCorners:
    """Match the views of a corners file to the rows of a robot pose CSV (:func:`match_views`).

    Board points are taken in the corners file's unit (``square_size``), which must be the
    robot's (metres).

    Args:
      T_base_gripper, robot_columns: the robot CSV's ``(n_robot, 4, 4)`` poses and its other
        columns (``{name: n_robot strings}``), as :func:`jaxcal.handeye.io.read_pose_csv`
        returns them.
      corner_set: the corners (:class:`jaxcal.io.CornerSet`, e.g. from
        :func:`jaxcal.io.read_corners`).

    Raises:
      jaxcal.InputError: unmatched views (see :func:`match_views`).
    """
    Tb, extra, cs = np.asarray(T_base_gripper, dtype=np.float64), robot_columns, corner_set
    extras = cs.view_extras or [{} for _ in cs.names]
    pose_rows = [e.get("pose_row") for e in extras]
    idx = match_views(cs.names, extra, Tb.shape[0], pose_rows)
    obs = make_observations(cs.object_points, cs.image_points, cs.names)
    keys = [extra["pose_row"][i].strip() if "pose_row" in extra else str(i + 1) for i in idx]
    return RobotCorners(Tb[idx], obs, tuple(cs.names), tuple(idx), tuple(keys), Tb.shape[0])
