"""``jaxcal compare A B``: how far two calibrations of one camera disagree in projection.

    jaxcal compare A B [--camera-a NAME] [--camera-b NAME] [--no-fit] [--fit-radius F]
                   [--distance D] [--grid COLSxROWS] [--out DIR] [--json FILE]

``A`` and ``B`` are any calibration files :func:`jaxcal.io.read_calibration` reads (jaxcal's
JSON, ``rig.json`` with ``--camera-a``/``--camera-b``, OpenCV YAML, mrcal, Kalibr, COLMAP, ROS).
The difference is :func:`jaxcal.diff.compare.projection_difference`: A's grid of pixels
unprojected to rays, the best rotation of A's rays onto B's (mrcal's ``projection_diff``;
``--no-fit``: none; ``--distance D``: a rotation and a translation for points at ``D`` along
A's rays), projected by B; it is printed (median, p95, max px, the rotation) with the
fraction of the image where it exceeds the combined 1σ projection uncertainty, when either file
has a covariance (jaxcal's ``calibration.json`` has one; the other formats do not, and the
command says so).

``--out DIR`` receives, all at once (:func:`jaxcal.io.staged_output`): ``compare.png`` (the heat
map with contours, side panels of the uncertainties; skipped with a note when matplotlib is
missing) and ``compare.json`` (the numbers, ``R_b_a`` and the maps). ``--json FILE`` writes the
same JSON to one file (atomically). Exit status 0; 2 for bad input (an unreadable file, no or
different image sizes, a bad option), with nothing written.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Any

from jaxcal.cli._common import EXIT_OK, InputError, say
from jaxcal.cli._options import add_out

__all__ = ["add_compare_arguments", "main_compare", "parse_grid"]

PNG, JSON = "compare.png", "compare.json"


def add_compare_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``compare`` options to ``parser`` (a sub-command parser)."""
    parser.description = (
        "The projection difference between two calibrations of the same camera (any formats "
        "jaxcal reads) over the image, after the best-fitting rotation between them (as "
        "mrcal-show-projection-diff), against each one's projection uncertainty. Exit status "
        "0, or 2 for bad input (nothing written)."
    )
    parser.add_argument("a", metavar="A", help="first calibration file")
    parser.add_argument("b", metavar="B", help="second calibration file")
    parser.add_argument("--camera-a", default=None, metavar="NAME",
                        help="the camera of A when its file holds several")
    parser.add_argument("--camera-b", default=None, metavar="NAME",
                        help="the camera of B when its file holds several")
    parser.add_argument("--no-fit", action="store_true",
                        help="no rotation between the two: compare the models in their own "
                             "frames")
    parser.add_argument("--fit-radius", type=float, default=None, metavar="F",
                        help="fit the rotation on the pixels within F x the image diagonal of "
                             "the centre (0.5 reaches the corners; default: every pixel "
                             "defined in both)")
    parser.add_argument("--distance", type=float, default=None, metavar="D",
                        help="compare points at this distance (the calibration's length "
                             "unit) and fit a rotation and a translation (default: at "
                             "infinity, a rotation)")
    parser.add_argument("--grid", default="60x40", metavar="COLSxROWS",
                        help="pixel grid over the image (default 60x40)")
    add_out(parser, help=f"output folder for {PNG} and {JSON}")
    parser.add_argument("--json", default=None, metavar="FILE",
                        help="write the numbers and maps to this JSON file")


def parse_grid(text: str) -> tuple[int, int]:
    """``"60x40"`` → ``(60, 40)`` (columns, rows)."""
    parts = text.lower().replace("×", "x").split("x")
    try:
        cols, rows = (int(p) for p in parts)
    except ValueError:
        raise InputError(f"--grid: expected COLUMNSxROWS (e.g. 60x40), got {text!r}") from None
    if cols < 2 or rows < 2:
        raise InputError(f"--grid: expected at least 2x2, got {text!r}")
    return cols, rows


def _read(path: str, camera: str | None, which: str):
    from jaxcal.io import read_calibration

    if not Path(path).is_file():
        raise InputError(f"{which} {path}: no such file")
    try:
        return read_calibration(path, camera=camera)
    except InputError as exc:
        # a file of several cameras: name this command's option, not convert's and diagnose's
        text = re.sub(r"\(jaxcal convert and diagnose: --camera\)",
                      f"with --camera-{which.lower()}", str(exc))
        raise InputError(f"{which}: {text}") from None


def _fmt(x: float | None, unit: str = " px") -> str:
    return "n/a" if x is None else f"{x:.4g}{unit}"


def report_json(result, args: argparse.Namespace, cal_a, cal_b) -> dict[str, Any]:
    """What ``compare.json`` holds: the inputs, the numbers, ``R_b_a`` and the maps."""
    return {
        "a": {"file": str(args.a), "camera": args.camera_a, "model": cal_a.model.name,
              "has_covariance": result.sigma_a is not None},
        "b": {"file": str(args.b), "camera": args.camera_b, "model": cal_b.model.name,
              "has_covariance": result.sigma_b is not None},
        "method": "jaxcal.diff.compare.projection_difference (docs/compare.md)",
        **result.to_dict(),
    }


def main_compare(args: argparse.Namespace) -> int:
    """Run ``compare`` for parsed ``args``; returns the exit status.

    Raises:
      InputError: bad files or options (the ``jaxcal`` command prints them, exits with 2).
    """
    from jaxcal.diff.compare import projection_difference
    from jaxcal.io._json import dumps, to_json_value

    grid = parse_grid(args.grid)
    if args.fit_radius is not None and args.no_fit:
        raise InputError("--fit-radius: no rotation is fitted with --no-fit")
    if args.distance is not None and args.no_fit:
        raise InputError("--distance: with --no-fit the difference is the same at every "
                         "distance (every jaxcal model is central)")
    if args.json is not None and Path(args.json).is_dir():
        raise InputError(f"--json {args.json}: is a folder; give a file name")
    cal_a = _read(args.a, args.camera_a, "A")
    cal_b = _read(args.b, args.camera_b, "B")
    fit = "none" if args.no_fit else ("rotation" if args.distance is None else "rigid")
    result = projection_difference(cal_a, cal_b, grid=grid, fit=fit,
                                   fit_radius=args.fit_radius, distance=args.distance)
    s = result.stats
    text = dumps(to_json_value(report_json(result, args, cal_a, cal_b))) + "\n"
    draw = args.out is not None
    if draw:
        from jaxcal.report.compare import matplotlib_available

        draw = matplotlib_available()
        if not draw:
            say(f"jaxcal: note: matplotlib is not installed: {PNG} not drawn (pip install "
                "jaxcal[plot])", file=sys.stderr)
    if args.out is not None:
        from jaxcal.io import staged_output

        with staged_output(args.out, drop=(PNG, JSON)) as tmp:
            (tmp / JSON).write_text(text, encoding="utf-8")
            if draw:
                from jaxcal.report.compare import write_compare_png

                write_compare_png(tmp / PNG, result, Path(args.a).name, Path(args.b).name)
    if args.json is not None:
        from jaxcal.io.staging import replace_file

        replace_file(args.json, lambda p: p.write_text(text, encoding="utf-8"))

    w, h = s["image_size"]
    say(f"A: {args.a} ({cal_a.model.name}, {w}x{h}, "
        f"{'covariance' if result.sigma_a is not None else 'no covariance'})")
    say(f"B: {args.b} ({cal_b.model.name}, {w}x{h}, "
        f"{'covariance' if result.sigma_b is not None else 'no covariance'})")
    if s["fit"] == "none":
        say("rotation: none fitted (--no-fit)")
    else:
        weights = "weighted by 1/σ²" if s["fit_weighted_by_uncertainty"] else "equal weights"
        say(f"rotation B<-A: {s['rotation_deg']:.4g} deg (fitted on {s['n_fit']} of "
            f"{s['n_pixels']} grid pixels, {weights}, Huber)")
        if s["fit"] == "rigid":
            t = ", ".join(f"{x:.4g}" for x in s["translation"])
            say(f"translation B<-A: [{t}] for points at distance {s['distance']:g}")
    say(f"projection difference over a {grid[0]}x{grid[1]} grid: median {_fmt(s['median'])}, "
        f"p95 {_fmt(s['p95'])}, max {_fmt(s['max'])}")
    if s["n_undefined"]:
        say(f"undefined: {s['n_undefined']} of {s['n_pixels']} grid pixels "
            f"({s['n_not_unprojected_a']} not unprojected by A, {s['n_outside_b']} outside "
            "B's valid projection)")
    if s["frac_over_1sigma"] is None:
        say("uncertainty: neither calibration has a covariance (only jaxcal's "
            "calibration.json stores one), so the difference is not compared with it")
    else:
        who = {"both": "A and B", "a": "A only (B has no covariance)",
               "b": "B only (A has no covariance)"}[s["uncertainty"]]
        say(f"uncertainty (1σ, {who}): median {_fmt(s['median_sigma'])}; the difference "
            f"exceeds 1σ on {100 * s['frac_over_1sigma']:.1f} % of the defined pixels")
    if args.out is not None:
        say(f"wrote {', '.join(([PNG] if draw else []) + [JSON])} to {args.out}")
    if args.json is not None:
        say(f"wrote {args.json}")
    return EXIT_OK
