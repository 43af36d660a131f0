"""The ``jaxcal handeye`` command (host-side).

    jaxcal handeye --robot ROBOT.csv (--camera CAMERA.csv | --corners CORNERS.json
                   --intrinsics CALIBRATION.json) [--setup eye-in-hand|eye-to-hand]
                   [--method global|global-axxb|tsai|park|horaud|andreff|daniilidis|shah|li]
                   [--refine [--rotation-loss l2|l1] [--decoupled]] [--out DIR] [--report]

Reads the pose CSVs (:mod:`jaxcal.handeye.io`), or the robot CSV, a corners file and a
calibration file (``calibration.json`` of ``jaxcal calibrate``, or an OpenCV ``FileStorage``
YAML), calibrates (:func:`jaxcal.handeye.calibrate`, :func:`jaxcal.handeye.calibrate_corners`)
and writes ``DIR/handeye.json``: ``setup``, ``method``, the two transforms as 4×4 lists in metres
(``T_gripper_cam`` and ``T_base_target``, or ``T_gripper_target`` and ``T_base_cam``),
``certified``, ``residuals`` (per pose), ``consistency`` (``rotation_deg``, ``translation_mm``
spread), ``status``, standard deviations, outliers, warnings and the inputs; from corners also
``chain_reprojection_rms_px`` (per view too) and the PnP RMS per view. With ``--report`` also
``DIR/handeye_report/`` (:func:`jaxcal.report.handeye.write_handeye_report`).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import warnings

from jaxcal.cli._common import EXIT_OK, InputError, say

__all__ = ["add_handeye_arguments", "main_handeye", "read_intrinsics"]

REPORT_DIR = "handeye_report"  # with --report: DIR/handeye_report/index.html


def add_handeye_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``handeye`` options to ``parser`` (a sub-command parser)."""
    from jaxcal.handeye.calibrate import METHODS
    from jaxcal.handeye.poses import SETUPS
    from jaxcal.handeye.refine import ROTATION_LOSSES

    parser.add_argument(
        "--robot",
        required=True,
        metavar="ROBOT.csv",
        help="robot poses T_base_gripper: x_m,y_m,z_m,qx,qy,qz,qw per row",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--camera",
        metavar="CAMERA.csv",
        help="camera poses T_cam_target, same columns, matched by pose_row",
    )
    source.add_argument(
        "--corners",
        metavar="CORNERS.json",
        help="board corners per view (board unit: metres); poses by PnP with --intrinsics; "
        "views matched to robot rows by image name, pose_row or the number in the file name",
    )
    parser.add_argument(
        "--intrinsics",
        metavar="CALIBRATION.json",
        help="with --corners: the camera (jaxcal calibration.json or OpenCV YAML)",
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
        "--refine",
        action="store_true",
        help="refine by Levenberg-Marquardt on the SE(3) residuals, and with --corners then on "
        "the corners' reprojection error through the chain",
    )
    parser.add_argument(
        "--rotation-loss",
        choices=ROTATION_LOSSES,
        default="l2",
        help="with --refine: loss on each pose's rotation residual, l2 (squared angle) or l1 "
        "(the angle: least absolute deviations, minimises the mean angle)",
    )
    parser.add_argument(
        "--decoupled",
        action="store_true",
        help="with --refine: fit the rotations from the rotation residuals alone, then the "
        "translations by least squares with the rotations fixed",
    )
    parser.add_argument("--out", default=".", metavar="DIR", help="output folder")
    parser.add_argument(
        "--report",
        action="store_true",
        help="also write DIR/handeye_report/index.html: per-pose residuals, consistency "
        "spread, motion diversity (needs matplotlib)",
    )
    return parser


def read_intrinsics(path):
    """The :class:`jaxcal.models.Camera` of a ``calibration.json`` or an OpenCV YAML file."""
    from jaxcal.io import read_calibration

    return read_calibration(path).camera


def main_handeye(args: argparse.Namespace) -> int:
    """Run the command for parsed ``args``; returns the exit status (0 on success).

    Raises:
      jaxcal.InputError: unreadable or inconsistent input files, degenerate motion.
    """
    from jaxcal.handeye.calibrate import calibrate, calibrate_corners
    from jaxcal.handeye.corners import match_robot_corners
    from jaxcal.handeye.io import read_pose_csv, read_robot_camera
    from jaxcal.io import read_corners

    if args.corners is not None and args.intrinsics is None:
        raise InputError("--corners: expected --intrinsics CALIBRATION.json too")
    if args.corners is None and args.intrinsics is not None:
        raise InputError("--intrinsics: used only with --corners (not with --camera)")
    loss = getattr(args, "rotation_loss", "l2")
    decoupled = getattr(args, "decoupled", False)
    if not args.refine and (loss != "l2" or decoupled):
        raise InputError("--rotation-loss, --decoupled: used only with --refine")
    options = {"rotation_loss": loss, "decoupled": decoupled}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if args.corners is None:
            Tb, Tc, keys = read_robot_camera(args.robot, args.camera)
            result = calibrate(
                Tb, Tc, setup=args.setup, method=args.method, refine_result=args.refine, **options
            )
            inputs = {"robot": str(args.robot), "camera": str(args.camera), "n_poses": len(keys)}
        else:
            camera = read_intrinsics(args.intrinsics)
            Tb, robot_columns = read_pose_csv(args.robot)
            rc = match_robot_corners(Tb, robot_columns, read_corners(args.corners))
            keys = list(rc.names)
            result = calibrate_corners(
                rc.T_base_gripper,
                camera,
                rc.observations,
                setup=args.setup,
                method=args.method,
                refine_result=args.refine,
                **options,
            )
            inputs = {
                "robot": str(args.robot),
                "corners": str(args.corners),
                "intrinsics": str(args.intrinsics),
                "n_poses": len(keys),
                "n_robot_rows": rc.n_robot,
                "robot_pose_of_view": dict(zip(keys, rc.robot_keys, strict=True)),
            }
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    out = result.to_json()
    for r, k in zip(out["residuals"], keys, strict=True):
        r["key"] = k
    if args.refine:
        out.update(options)
    out["warnings"] = [str(w.message) for w in caught]
    out["inputs"] = inputs
    from jaxcal.io.staging import replace_file

    folder = pathlib.Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "handeye.json"
    text = json.dumps(out, indent=2)
    replace_file(path, lambda p: p.write_text(text))  # the old file or the whole new one
    report = None
    if getattr(args, "report", False):
        from jaxcal.report.handeye import write_handeye_report

        if args.corners is None:  # the camera poses of the CSV
            report = write_handeye_report(folder / REPORT_DIR, result, Tb, Tc, keys)
        else:  # the matched robot rows, the PnP poses held by the result
            report = write_handeye_report(folder / REPORT_DIR, result, rc.T_base_gripper,
                                          None, keys)
    c = result.consistency
    names = list(result.transforms)
    chain = (
        ""
        if result.corners is None
        else f"; chain reprojection RMS {result.corners.chain_rms_px:.3f} px"
    )
    say(
        f"{args.method} ({args.setup}{', refined' if args.refine else ''}): status "
        f"{result.status}, certified {result.certified}; consistency {c.rotation_deg:.4f} deg, "
        f"{c.translation_mm:.3f} mm{chain}; wrote {path} ({names[0]}, {names[1]})"
    )
    if report is not None:
        if report.skipped:
            say(f"report skipped: {report.skipped}")
        else:
            say(f"report: {report.index}")
            for name, err in report.failed_panels:
                say(f"warning: report panel {name} failed: {err}")
    return EXIT_OK
