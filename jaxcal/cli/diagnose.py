"""``jaxcal diagnose``: certify a distortion model read from a ``calibration.json``, an OpenCV
YAML file, a file of mrcal, Kalibr, COLMAP or ROS (:mod:`jaxcal.io.formats`), or the command
line (``--model NAME --coeffs ... [--camera-matrix ... --image-size W H | --r-max R | --fov
DEG]``) with :func:`jaxcal.stability.diagnose`, the radial certificate and the 2-D map's
(:mod:`jaxcal.stability.map2d`: no fold, injective, the image covered, with the tangential,
thin-prism and tilt terms). Exit status 0 when certified stable, 1 when not, so it can guard
a pipeline.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal.cli._common import EXIT_FAILED, EXIT_OK, InputError, say
from jaxcal.cli._options import check_r_max, parse_constraints, positive


def add_diagnose_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``jaxcal diagnose``."""
    parser.description = (
        "Certify a radial distortion model: isolate every real root of the numerator f, the "
        "denominator g and the injectivity polynomial on [0, r̄] (exact Sturm sequences), "
        "and certify the 2-D map with its tangential, prism and tilt terms (det J > 0, "
        "injective, covering the image; Bernstein subdivision). "
        "Exit status 0 when certified stable, 1 when not."
    )
    parser.add_argument(
        "calibration",
        nargs="?",
        metavar="CALIBRATION",
        help="calibration.json (jaxcal), an OpenCV YAML file (camera_matrix, "
        "distortion_coefficients, image_width, image_height), or a file of another tool "
        "(mrcal .cameramodel, Kalibr camchain.yaml, COLMAP cameras.txt, ROS camera_info, "
        "rig.json: docs/file_formats.md); or give --model and --coeffs",
    )
    parser.add_argument("--camera", default=None, metavar="NAME|ID",
                        help="the camera to diagnose in a file that holds several")
    parser.add_argument("--model", default=None, metavar="NAME", help="model name (without a file)")
    parser.add_argument(
        "--coeffs",
        type=float,
        nargs="+",
        default=None,
        metavar="K",
        help="coefficients in the model's order (docs/conventions.md); rational-r: the "
        "numerator's then the denominator's, ascending, constant terms 1 implied "
        "(k1 k2 k3 k4 k5 k6 for the 3/3 form)",
    )
    parser.add_argument("--num-degree", type=int, default=None, metavar="N",
                        help="numerator degree of rational-*/polynomial-* (default 3)")
    parser.add_argument("--den-degree", type=int, default=None, metavar="M",
                        help="denominator degree of rational-* (default 3)")
    parser.add_argument(
        "--camera-matrix",
        type=float,
        nargs="+",
        default=None,
        metavar="V",
        help="9 entries of K row by row, or fx fy cx cy [skew] (with --image-size: r̄ from "
        "the image corners)",
    )
    parser.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("W", "H"))
    parser.add_argument(
        "--r-max",
        type=float,
        default=None,
        metavar="R",
        help="end of the interval in the model's radial argument (default: the undistorted "
        "radius of the image corners)",
    )
    parser.add_argument("--fov", type=float, default=None, metavar="DEG",
                        help="end of the interval as a diagonal field of view in degrees")
    parser.add_argument(
        "--constraints",
        default=None,
        metavar="a,b,...",
        help="constraints or aliases (default stable = no_pole,positive,injective)",
    )
    parser.add_argument("--margin", type=float, default=0.0,
                        help="required margin of each reduced polynomial (default 0)")
    parser.add_argument(
        "--json",
        nargs="?",
        const="-",
        default=None,
        metavar="PATH",
        help="print the diagnosis as JSON (or write it to PATH and print the text)",
    )


def _camera_matrix(values) -> np.ndarray:
    v = np.asarray(values, float)
    if v.size == 9:
        return v.reshape(3, 3)
    if v.size in (4, 5):
        fx, fy, cx, cy = v[:4]
        s = v[4] if v.size == 5 else 0.0
        return np.array([[fx, s, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    raise InputError(
        f"--camera-matrix: expected 9 entries or fx fy cx cy [skew], got {v.size} values"
    )


def read_distortion_file(path: str, camera: str | None = None):
    """(model name, n, m, coefficients, K, image size) of a calibration file of any format
    :func:`jaxcal.io.read_calibration` reads (``camera``: one of a file that holds several)."""
    from jaxcal.io import read_calibration

    cal = read_calibration(path, camera=camera)
    camera, size = cal.camera, (cal.image_size if min(cal.image_size) > 0 else None)
    model = camera.model
    return (model.name, getattr(model, "num_degree", None), getattr(model, "den_degree", None),
            np.asarray(camera.coeffs), np.asarray(camera.K), size)


def _from_arguments(args):
    if args.model is None or args.coeffs is None:
        raise InputError("diagnose: give a calibration file, or --model NAME and --coeffs ...")
    from jaxcal.stability.families import radial_family

    name = args.model.strip().lower()
    n, m = args.num_degree, args.den_degree
    if name.startswith("polynomial") and m is None:
        m = 0
    radial_family(name, n, m)  # validates the name and degrees
    K = _camera_matrix(args.camera_matrix) if args.camera_matrix is not None else None
    size = tuple(args.image_size) if args.image_size is not None else None
    return name, n, m, np.asarray(args.coeffs, float), K, size


def _fmt(v: float | None) -> str:
    return "none" if v is None else f"{v:.6g}"


def main_diagnose(args: argparse.Namespace) -> int:
    """Run ``jaxcal diagnose``; returns 0 when the model is certified stable, 1 when not.

    Raises:
      InputError: unreadable input, inconsistent options (exit status 2 in ``jaxcal``).
    """
    from jaxcal.stability import diagnose, radius_from_fov, radius_from_image
    from jaxcal.stability.families import radial_coefficients

    if args.calibration is not None:
        if args.model is not None or args.coeffs is not None:
            raise InputError("diagnose: give a calibration file or --model/--coeffs, not both")
        name, n, m, coeffs, K, size = read_distortion_file(args.calibration, args.camera)
        if args.camera_matrix is not None:
            K = _camera_matrix(args.camera_matrix)
        if args.image_size is not None:
            size = tuple(args.image_size)
    else:
        name, n, m, coeffs, K, size = _from_arguments(args)
    if name.startswith("polynomial"):
        m = None
    radial_coefficients(name, coeffs, n, m)  # validates the coefficient count
    names = parse_constraints(args.constraints)
    if args.json not in (None, "-") and not Path(args.json).parent.is_dir():
        raise InputError(f"--json {args.json}: the folder {Path(args.json).parent} does not exist")
    r_max = check_r_max(args.r_max, name, n, m, K, size)
    fov = positive("--fov", args.fov)
    if r_max is not None and fov is not None:
        raise InputError("--r-max and --fov: give one of them, not both")
    margin = float(args.margin)
    if not (math.isfinite(margin) and margin >= 0):
        raise InputError(f"--margin: expected a non-negative number, got {args.margin}")

    interval: dict[str, Any] = {}
    if r_max is None and fov is not None:
        r_max = radius_from_fov(name, math.radians(fov), coeffs, n=n, m=m)
        interval = {"source": "fov", "fov_deg": fov}
    elif r_max is not None:
        interval = {"source": "r_max"}
    if r_max is None:
        if K is None or size is None:
            raise InputError(
                "diagnose: give --r-max R, --fov DEG, or --camera-matrix and --image-size W H "
                "(the interval must be known)"
            )
        rad = radius_from_image(name, coeffs, K, size, n=n, m=m)
        interval = {"source": "image corners", "message": rad.message,
                    "reached": rad.reached, "branch_end": rad.branch_end}
        if not rad.reached:
            return _report_unreachable(args, name, rad, interval)
        r_max = rad.r_max
    whole = interval.get("source") == "image corners"
    mode = "image" if whole else ("within" if K is not None and size is not None else "disk")
    d = diagnose(name, coeffs, r_max, names, n=n, m=m, margin=margin, map2d=mode,
                 camera_matrix=K, image_size=size)
    out = {**d.to_dict(), "interval": interval}
    text = _text(d, interval)
    _emit(args, text, out)
    return EXIT_OK if d.certified else EXIT_FAILED


def _text(d, interval: dict[str, Any]) -> list[str]:
    lines = [f"model: {d.model} ({d.argument} in [0, {d.r_max:.6g}])"]
    if interval.get("message"):
        lines.append(f"interval: {interval['message']}")
    lines.append("constraints:")
    for c in d.checks:
        roots = ", ".join(f"{v:.6g}" for v in c.roots) or "none"
        lines.append(
            f"  {c.name:<12} {'ok  ' if c.satisfied else 'FAIL'} min margin {c.min_reduced:.4g} "
            f"at {c.argmin_reduced:.4g}; roots in range: {roots}"
        )
    lines.append("roots in range:")
    labels = {"f": "numerator f", "g": "denominator g (poles)",
              "injectivity": "injectivity q (fold-over)"}
    for key, label in labels.items():
        vals = ", ".join(f"{v:.6g}" for v in d.roots.get(key, ())) or "none"
        lines.append(f"  {label:<26} {vals}")
    if d.map2d is not None:
        lines.append(d.map2d.message if d.map2d.status != "radial"
                     else "2-D map: radial, decided by the radial certificate above")
    lines.append(
        f"verdict: {'certified stable' if d.certified else 'NOT certified'} on "
        f"[0, {d.r_max:.6g}]"
        + ("" if d.stable else f" (first pole {_fmt(d.first_pole)}, first zero "
           f"{_fmt(d.first_zero)}, fold-over {_fmt(d.fold_over)})")
        + ("" if d.certified or not d.stable else f" (2-D map: {d.map2d.status})")
    )
    return lines


def _report_unreachable(args, name, rad, interval) -> int:
    text = [
        f"model: {name}",
        f"interval: {rad.message}",
        "verdict: NOT certified: the model cannot undistort the whole image",
    ]
    out = {"model": name, "certified": False, "r_max": None, "roots": {}, "min_margin": {},
           "interval": interval, "reason": rad.message}
    _emit(args, text, out)
    return EXIT_FAILED


def _emit(args, text: list[str], out: dict[str, Any]) -> None:
    from jaxcal.io._json import dumps, to_json_value

    if args.json == "-":
        say(dumps(to_json_value(out)))
        return
    for line in text:
        say(line)
    if args.json:
        Path(args.json).write_text(dumps(to_json_value(out)) + "\n", encoding="utf-8")
        say(f"wrote {args.json}", file=sys.stderr)

