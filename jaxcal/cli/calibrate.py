"""``jaxcal calibrate`` and ``jaxcal demo``.

- ``jaxcal calibrate (CORNERS.json | IMAGES...) [--board COLSxROWS --square SIZE] [--model NAME]
  [--fix a,b,...] [--loss linear|huber|cauchy] [--reject-outliers K] [--out DIR] [--no-report]``
  writes ``DIR/calibration.json``, ``DIR/calibration.yaml`` (OpenCV ``FileStorage``),
  ``DIR/corners.json`` (when corners were detected from images) and ``DIR/report/``, and prints
  the RMS, K, distortion, per-view RMS and where the files are.
- ``jaxcal demo [--out DIR]`` does the same on the bundled OpenCV sample
  ``data/opencv_left_chessboard/corners.json``.

Exit status: 0 for a converged calibration (certified, with ``--stable``); 1 when it ran but
the result is not trustworthy — no finite result (nothing is written to ``--out``), or a
solver that stopped without converging, or ``--stable`` not certified (the files are written
and a warning says why); 2 for a user error (nothing written).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

import jaxcal
from jaxcal._config import enable_compilation_cache
from jaxcal._errors import JaxcalWarning
from jaxcal.cli import DEMO_SET
from jaxcal.cli._common import EXIT_FAILED, EXIT_OK, InputError, RunFailed, say
from jaxcal.cli._options import (
    add_loss,
    add_max_iter,
    add_model_fix,
    add_out,
    add_stable_arguments,
    parse_fix,
    stable_kwargs,
    stable_requested,
    strict_check,
)

DEFAULT_OUT = "jaxcal_out"
DEMO_OUT = "demo_out"
PRODUCTS = ("calibration.json", "calibration.yaml", "corners.json", "report")
"""What ``calibrate`` writes in ``--out``: replaced as a set (one left from an earlier run that
this run does not write, e.g. ``report`` with ``--no-report``, is removed; other files stay)."""


def bundled_data_dir() -> Path:
    """The repository's ``data/`` folder (``Path(jaxcal.__file__).parents[1] / "data"``)."""
    return Path(jaxcal.__file__).resolve().parents[1] / "data"


def parse_board(text: str) -> tuple[int, int]:
    """``"9x6"`` → ``(9, 6)`` (inner corners, cols × rows)."""
    parts = text.lower().replace("×", "x").split("x")
    try:
        cols, rows = (int(p) for p in parts)
    except ValueError:
        raise InputError(
            f"--board: expected COLSxROWS of inner corners (e.g. 9x6), got {text!r}"
        ) from None
    if cols < 2 or rows < 2:
        raise InputError(f"--board: expected at least 2x2 inner corners, got {text!r}")
    return cols, rows


def add_calibrate_arguments(p: argparse.ArgumentParser, with_inputs: bool = True) -> None:
    """Arguments of ``jaxcal calibrate`` (of ``jaxcal demo`` without the inputs)."""
    if with_inputs:
        p.add_argument(
            "inputs",
            nargs="+",
            metavar="CORNERS.json | IMAGES",
            help="a corners JSON file, or images / folders / glob patterns",
        )
        p.add_argument(
            "--board",
            metavar="COLSxROWS",
            help="inner corners of the chessboard, e.g. 9x6 (needed with images)",
        )
        p.add_argument(
            "--square",
            type=float,
            default=None,
            metavar="SIZE",
            help="square size in your unit (default 1: lengths in squares); with images only "
            "(a corners file defines its board)",
        )
    add_model_fix(p)
    add_loss(p)
    add_max_iter(p)
    add_out(p, report=True)
    add_stable_arguments(p)


def load_corner_set(inputs: Sequence[str], board: str | None, square: float | None):
    """The corner set of the command line: a corners JSON file, or detection in images.

    ``--board``/``--square`` with a corners file are ignored with a
    :class:`jaxcal.JaxcalWarning` (the file defines the board; a failure with ``--strict``);
    ``--square`` must be a positive number either way.
    """
    from jaxcal.io import detect_corners, read_corners

    if square is not None and not (math.isfinite(square) and square > 0):
        raise InputError(f"--square: expected a positive length, got {square}")
    if len(inputs) == 1 and inputs[0].lower().endswith(".json"):
        given = [o for o, v in (("--board", board), ("--square", square)) if v is not None]
        if given:
            warnings.warn(f"{', '.join(given)}: ignored with a corners file ({inputs[0]} defines "
                          "the board and its square size)", JaxcalWarning, stacklevel=2)
        return read_corners(inputs[0])
    if board is None:
        raise InputError(
            "--board COLSxROWS is needed to detect corners in images (or give a corners .json file)"
        )
    return detect_corners(list(inputs), parse_board(board), 1.0 if square is None else square)


def run_calibration(corner_set, args: argparse.Namespace, out: Path, detected: bool,
                    source: str = "") -> dict:
    """Calibrate, then write every output into a staging folder moved to ``out`` at the end.

    The views are screened first (:func:`jaxcal.calib.problem.screen_views`), so that a bad
    view is named with its file (``source``) before anything is compiled."""
    from jaxcal.calib import calibrate
    from jaxcal.calib.problem import screen_views
    from jaxcal.io import staged_output, write_calibration_json, write_corners, write_opencv_yaml
    from jaxcal.models import model_from_name

    model = model_from_name(args.model)
    fix = parse_fix(args.fix, args.fit_skew)
    if args.max_iter < 1:
        raise InputError(f"--max-iter: expected a positive integer, got {args.max_iter}")
    if args.reject_outliers is not None and not args.reject_outliers > 0:
        raise InputError(
            f"--reject-outliers: expected a positive number, got {args.reject_outliers}"
        )
    if not args.loss_scale > 0:
        raise InputError(f"--loss-scale: expected a positive number, got {args.loss_scale}")
    enable_compilation_cache(exported_programs=True)
    fit_fn, extra = calibrate, {}
    if stable_requested(args):
        from jaxcal.stability.pipeline import calibrate_stable

        fit_fn, extra = calibrate_stable, stable_kwargs(args)
    with staged_output(out, drop=PRODUCTS) as tmp:
        screen_views(corner_set, source).raise_if_bad("raise")
        cal = fit_fn(
            list(corner_set.object_points),
            list(corner_set.image_points),
            corner_set.image_size,
            model,
            view_names=corner_set.names,
            fix=fix,
            loss=args.loss,
            loss_scale_px=args.loss_scale,
            reject_outliers=args.reject_outliers,
            max_iter=args.max_iter,
            **extra,
        )
        if str(cal.status).startswith("failed") or not np.isfinite(cal.rms_px):
            raise RunFailed(f"calibration failed ({cal.status}); nothing written to {out}")
        from jaxcal.diff.uncertainty import calibration_uncertainty

        cal.extras["projection_uncertainty_px"] = calibration_uncertainty(cal)
        write_calibration_json(tmp / "calibration.json", cal)
        write_opencv_yaml(tmp / "calibration.yaml", cal)
        if detected:
            write_corners(tmp / "corners.json", corner_set)
        report = None
        if not args.no_report:
            from jaxcal.report import write_report
            from jaxcal.report.catalogue import calibration_panels

            report = write_report(tmp / "report", cal, corner_set, panels=calibration_panels(),
                                  embed=True, extra=_image_paths(args, corner_set, detected))
            # a panel's error names the file where it will be, not the staging folder
            report = dataclasses.replace(report, failed_panels=tuple(
                (n, e.replace(str(tmp), str(out))) for n, e in report.failed_panels))
    return {"calibration": cal, "report": report}


def _image_paths(args, corner_set, detected: bool) -> dict:
    """``{"image_paths": {view name: file}}`` of the detected views, for the report."""
    if not detected:
        return {}
    from jaxcal.io.detect import expand_image_paths

    files = expand_image_paths(list(args.inputs))
    by_name = {**{f.name: f for f in files}, **{str(f): f for f in files}}
    return {"image_paths": {n: by_name[n] for n in corner_set.names if n in by_name}}


def _fmt_matrix(K: np.ndarray) -> list[str]:
    return ["  [" + ", ".join(f"{v:12.6f}" for v in row) + "]" for row in np.asarray(K)]


def _fmt_px(v: float | None) -> str:
    """A pixel figure, or why there is none (a corner the model cannot unproject)."""
    return "n/a (not invertible)" if v is None else f"{v:.3g}"


def _say_stability(stab: dict | None) -> None:
    """The ``--stable`` lines of the summary (the fall-back taken, if any)."""
    if not stab:
        return
    def num(key: str, spec: str) -> str:  # None (or absent) printed as n/a, not a TypeError
        v = stab.get(key)
        return "n/a" if v is None else format(v, spec)

    say(
        f"stability: {'certified' if stab.get('certified') else 'NOT certified'} on "
        f"[0, {num('r_max', '.4g')}] ({', '.join(stab.get('constraints', []))}); "
        f"{stab.get('method')}; unconstrained RMS {num('unconstrained_rms_px', '.6f')} px"
    )
    ws = stab.get("warm_start") or {}
    if ws.get("method"):
        say(f"  warm start: {ws['method']}"
            f"{', certified globally optimal' if ws.get('certified_global') else ''}")
    dr, cr = stab.get("data_radius"), stab.get("corner_radius")
    if dr is not None and cr:  # the observed points vs the image corners (undistorted radius)
        say(f"  coverage: the observed points reach {stab.get('argument', 'r')} = {dr:.4g}, the "
            f"image corners {cr:.4g} ({100 * dr / cr:.0f} %)"
            + ("" if dr >= cr else "; beyond, the distortion is extrapolated (see the "
               "projection uncertainty at the corners)"))
    shape = stab.get("shape")
    if shape:  # the automatic shape choice (jaxcal.stability.shape_choice)
        ratio = shape.get("rms_ratio")
        say(f"  shape: {'+'.join(shape.get('chosen') or []) or 'none added'}"
            + ("" if ratio is None else f" (RMS x{ratio:.4f} of the unconstrained fit)")
            + f": {shape.get('reason')}")
    if (stab.get("fallback") or {}).get("taken"):
        say(f"stability fall-back: {stab['fallback']['note']}")


def print_summary(cal, corner_set, out: Path, report, detected: bool) -> None:
    std = dict(zip(cal.param_names, np.asarray(cal.std_dev, dtype=float), strict=True))
    model = cal.model
    say(f"model: {model.name} ({' '.join(model.coeff_names) or 'no distortion'})")
    say(
        f"views: {len(cal.view_names)}, points: {cal.n_points}, "
        f"image: {cal.image_size[0]}x{cal.image_size[1]} px"
    )
    say(f"status: {cal.status} ({cal.iterations} iterations)")
    say(f"RMS: {cal.rms_px:.10f} px")
    say("K:")
    for line in _fmt_matrix(cal.K):
        say(line)
    K = cal.K
    for n, v in zip(("fx", "fy", "cx", "cy"), (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), strict=True):
        say(f"  {n:>6} = {v:14.6f} ± {std.get(n, float('nan')):.3g}")
    say("distortion:" + ("" if model.n_coeffs else " none"))
    for n, v in zip(model.coeff_names, np.asarray(cal.dist_coeffs), strict=True):
        say(f"  {n:>6} = {v: .8g} ± {std.get(n, float('nan')):.3g}")
    _say_stability(cal.extras.get("stability"))
    unc = cal.extras.get("projection_uncertainty_px")
    if unc:
        say(
            f"projection uncertainty (1σ, px): centre {_fmt_px(unc['centre'])}, "
            f"corners {', '.join(_fmt_px(c) for c in unc['corners'])}"
        )
    say("per-view RMS (px):")
    width = max(len(n) for n in cal.view_names)
    for n, v in zip(cal.view_names, cal.per_view_rms_px, strict=True):
        say(f"  {n:<{width}}  {v:.4f}")
    if cal.rejected:
        say(f"rejected outliers: {len(cal.rejected)} points")
        for v, i in cal.rejected[:20]:
            say(f"  {v} point {i}")
        if len(cal.rejected) > 20:
            say(f"  ... and {len(cal.rejected) - 20} more (see calibration.json)")
    say("files:")
    say(f"  {out / 'calibration.json'}")
    say(f"  {out / 'calibration.yaml'}  (cv2.FileStorage)")
    if detected:
        say(f"  {out / 'corners.json'}  (detected corners)")
    if report is not None:
        if report.skipped:
            say(f"report skipped: {report.skipped}")
        else:
            say(f"  {out / 'report' / 'index.html'}  (report)")
            for f in report.figures:
                say(f"  {out / 'report' / f.name}")
            for name, err in report.failed_panels:
                say(f"warning: report panel {name} failed: {err}", file=sys.stderr)


def cmd_calibrate(args: argparse.Namespace) -> int:
    corner_set = load_corner_set(args.inputs, args.board, args.square)
    detected = not (len(args.inputs) == 1 and args.inputs[0].lower().endswith(".json"))
    source = "the detected corners" if detected else args.inputs[0]
    return _calibrate_and_report(corner_set, args, Path(args.out or DEFAULT_OUT), detected,
                                 source)


def _calibrate_and_report(corner_set, args, out: Path, detected: bool, source: str) -> int:
    for name, reason in corner_set.skipped:
        say(f"skipped {name}: {reason}", file=sys.stderr)
    if corner_set.skipped:
        say(
            f"{len(corner_set.skipped)} image(s) skipped; {corner_set.n_views} used",
            file=sys.stderr,
        )
    strict_check(args, [f"image {n} skipped: {why}" for n, why in corner_set.skipped])
    result = run_calibration(corner_set, args, out, detected, source=source)
    cal = result["calibration"]
    print_summary(cal, corner_set, out, result["report"], detected)
    stab = cal.extras.get("stability")
    doubt = (f"the solver stopped with status {cal.status!r}" if cal.status != "converged"
             else "the distortion is not certified stable" if stab and not stab.get("certified")
             else None)
    if doubt:
        say(f"warning: {doubt}; the files are written but the result is not trustworthy "
            "(exit status 1)", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def cmd_demo(args: argparse.Namespace) -> int:
    from jaxcal.io import read_corners

    path = bundled_data_dir() / DEMO_SET / "corners.json"
    if not path.is_file():
        raise InputError(
            f"demo: the bundled sample is missing ({path}); it ships with the "
            "jaxcal repository's data/ folder"
        )
    say(f"demo: calibrating the bundled OpenCV sample {path}")
    corner_set = read_corners(path)
    return _calibrate_and_report(corner_set, args, Path(args.out or DEMO_OUT), False, str(path))
