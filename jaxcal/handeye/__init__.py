"""Hand-eye (AX = XB) and robot-world (AX = ZB) calibration.

``calibrate(T_base_gripper, T_cam_target, setup, method, refine_result)`` returns a
:class:`HandEyeResult` (``T_gripper_cam`` and ``T_base_target`` eye-in-hand, ``T_base_cam`` and
``T_gripper_target`` eye-to-hand) with per-pose residuals, consistency, covariance and, for the
global methods, the certificate of global optimality. The classical closed forms (Tsai–Lenz,
Park–Martin, Horaud–Dornaika, Andreff, Daniilidis; Shah, Li) are in :mod:`.classical`, the
polynomial formulation in :mod:`.polynomial`, the certified global solve in :mod:`.globalopt`,
LM refinement in :mod:`.refine` (SE(3) residuals) and :mod:`.reprojection` (board corners
through the chain), each pose weighted by its covariance (PnP, robot) in :mod:`.weights`.
``calibrate_corners(T_base_gripper, camera, observations, ...)`` starts from board corners
and a calibrated camera: PnP per view (:mod:`.corners`), then as ``calibrate``, then the
reprojection refinement. :func:`solve_worldbase` (:mod:`.worldbase`) finds ``Z`` with
``X`` known from the object-space error of board corners, certified (World-Base calibration).
:func:`calibrate_generalised` (:mod:`.generalised`) calibrates several cameras on the hand and
several targets in the world jointly, optionally with an unknown scale, certified (Wise et al.
2025). See ``docs/handeye.md``.
"""

from jaxcal.handeye import (
    classical,
    corners,
    diagnostics,
    generalised,
    globalopt,
    io,
    polynomial,
    poses,
    refine,
    reprojection,
    synthetic,
    weights,
    worldbase,
)
from jaxcal.handeye.calibrate import (
    METHODS,
    CornerFit,
    HandEyeResult,
    calibrate,
    calibrate_corners,
    transform_names,
)
from jaxcal.handeye.corners import CameraPoses, estimate_camera_poses, match_robot_corners
from jaxcal.handeye.generalised import (
    GeneralisedResult,
    GeneralisedScene,
    calibrate_generalised,
    make_generalised_scene,
)
from jaxcal.handeye.globalopt import GlobalSolution, solve_axxb, solve_axzb
from jaxcal.handeye.io import read_pose_csv, read_robot_camera
from jaxcal.handeye.poses import validate_poses
from jaxcal.handeye.reprojection import refine_reprojection
from jaxcal.handeye.synthetic import HandEyeScene, make_scene
from jaxcal.handeye.worldbase import WorldBaseSolution, solve_worldbase

__all__ = [
    "METHODS",
    "CameraPoses",
    "CornerFit",
    "GeneralisedResult",
    "GeneralisedScene",
    "GlobalSolution",
    "HandEyeResult",
    "HandEyeScene",
    "WorldBaseSolution",
    "calibrate",
    "calibrate_corners",
    "calibrate_generalised",
    "classical",
    "corners",
    "diagnostics",
    "estimate_camera_poses",
    "generalised",
    "globalopt",
    "io",
    "make_generalised_scene",
    "make_scene",
    "match_robot_corners",
    "polynomial",
    "poses",
    "read_pose_csv",
    "read_robot_camera",
    "refine",
    "refine_reprojection",
    "reprojection",
    "solve_axxb",
    "solve_axzb",
    "solve_worldbase",
    "synthetic",
    "transform_names",
    "validate_poses",
    "weights",
    "worldbase",
]
