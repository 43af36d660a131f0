"""The ``jaxcal handeye`` command (host-side).

    jaxcal handeye --robot ROBOT.csv --camera CAMERA.csv [--setup eye-in-hand|eye-to-hand]
                   [--method global|global-axxb|tsai|park|horaud|andreff|daniilidis|shah|li]
                   [--refine] [--out DIR]

Reads the pose CSVs (:mod:`jaxcal.handeye.io`), calibrates (:func:`jaxcal.handeye.calibrate`)
and writes ``DIR/handeye.json``: ``setup``, ``method``, the two transforms as 4×4 lists in metres
(``T_gripper_cam`` and ``T_base_target``, or ``T_gripper_target`` and ``T_base_cam``),
``certified``, ``residuals`` (per pose), ``consistency`` (``rotation_deg``, ``translation_mm``
spread), ``status``, standard deviations, outliers, warnings and the inputs.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import warnings

from jaxcal.handeye.calibrate import METHODS, calibrate
from jaxcal.handeye.io import read_robot_camera
from jaxcal.handeye.poses import SETUPS

__all__ = ["add_handeye_arguments", "main_handeye"]


def add_handeye_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``handeye`` options to ``parser`` (a sub-command parser)."""
    parser.add_argument(
        "--robot",
        required=True,
        metavar="ROBOT.csv",
        help="robot poses T_base_gripper: x_m,y_m,z_m,qx,qy,qz,qw per row",
    )
    parser.add_argument(
        "--camera",
        required=True,
        metavar="CAMERA.csv",
        help="camera poses T_cam_target, same columns, matched by pose_row",
    )
    parser.add_argument(
        "--setup",
        choices=SETUPS,
        default="eye-in-hand",
        help="camera on the gripper (eye-in-hand) or fixed (eye-to-hand)",
    )
    parser.add_argument(
        "--method",
        choices=METHODS,
        default="global",
        help="solver; 'global' is the certified global AX=ZB minimum",
    )
    parser.add_argument(
        "--refine", action="store_true", help="refine by Levenberg-Marquardt on the SE(3) residuals"
    )
    parser.add_argument("--out", default=".", metavar="DIR", help="output folder")
    return parser


def main_handeye(args: argparse.Namespace) -> int:
    """Run the command for parsed ``args``; returns the exit status (0 on success).

    Raises:
      jaxcal.InputError: unreadable or inconsistent input files, degenerate motion.
    """
    Tb, Tc, keys = read_robot_camera(args.robot, args.camera)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = calibrate(Tb, Tc, setup=args.setup, method=args.method, refine_result=args.refine)
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    out = result.to_json()
    for r, k in zip(out["residuals"], keys, strict=True):
        r["key"] = k
    out["warnings"] = [str(w.message) for w in caught]
    out["inputs"] = {"robot": str(args.robot), "camera": str(args.camera), "n_poses": len(keys)}
    folder = pathlib.Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "handeye.json"
    path.write_text(json.dumps(out, indent=2))
    c = result.consistency
    names = list(result.transforms)
    print(
        f"{args.method} ({args.setup}{', refined' if args.refine else ''}): status "
        f"{result.status}, certified {result.certified}; consistency {c.rotation_deg:.4f} deg, "
        f"{c.translation_mm:.3f} mm; wrote {path} ({names[0]}, {names[1]})"
    )
    return 0
