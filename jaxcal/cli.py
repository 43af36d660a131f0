"""The ``jaxcal`` command (``python -m jaxcal`` too).

Subcommands:

- ``jaxcal calibrate (CORNERS.json | IMAGES...) [--board COLSxROWS --square SIZE] [--model NAME]
  [--fix a,b,...] [--loss linear|huber|cauchy] [--reject-outliers K] [--out DIR] [--no-report]``
  writes ``DIR/calibration.json``, ``DIR/calibration.yaml`` (OpenCV ``FileStorage``),
  ``DIR/corners.json`` (when corners were detected from images) and ``DIR/report/``, and prints
  the RMS, K, distortion, per-view RMS and where the files are.
- ``jaxcal demo [--out DIR]`` does the same on the bundled OpenCV sample
  ``data/opencv_left_chessboard/corners.json``.
- ``jaxcal diagnose`` (``jaxcal.stability.cli``) certifies a fitted radial distortion (exit
  status 0 certified, 1 not).
- ``jaxcal handeye`` appears when ``jaxcal.handeye.cli`` provides ``add_handeye_arguments`` and
  ``main_handeye``.

A user error (bad input, unreadable file) prints one line ``jaxcal: error: ...`` and exits with
status 2; a calibration that fails to converge to a finite result exits with status 1. In both
cases nothing is written to ``--out``.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

import jaxcal
from jaxcal._config import enable_compilation_cache
from jaxcal._errors import InputError

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
DEFAULT_OUT = "jaxcal_out"
DEMO_OUT = "demo_out"
DEMO_SET = "opencv_left_chessboard"
LOSSES = ("linear", "huber", "cauchy")

# (subcommand, module, add-arguments function, run function, help): wired when importable.
OPTIONAL_SUBCOMMANDS = (
    (
        "handeye",
        "jaxcal.handeye.cli",
        "add_handeye_arguments",
        "main_handeye",
        "hand-eye calibration (robot poses + camera)",
    ),
    (
        "diagnose",
        "jaxcal.stability.cli",
        "add_diagnose_arguments",
        "main_diagnose",
        "stability diagnosis of a fitted distortion model",
    ),
    (
        "batch",
        "jaxcal.batch.cli",
        "add_batch_arguments",
        "main_batch",
        "calibrate many cameras in one call (one calibration.json each, summary.jsonl)",
    ),
    (
        "plan-view",
        "jaxcal.diff.cli",
        "add_plan_view_arguments",
        "main_plan_view",
        "the next board pose that most reduces the projection uncertainty",
    ),
)


class RunFailed(Exception):
    """The computation ran but did not give a usable result (exit status 1)."""


def _print(*parts: Any, file=None) -> None:
    print(*parts, file=file or sys.stdout, flush=True)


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


def parse_fix(text: str | None, fit_skew: bool) -> tuple[str, ...]:
    """``"k3,tangential"`` → the names for ``calibrate(fix=...)`` (skew added unless fitted)."""
    names = [t.strip() for t in (text or "").split(",") if t.strip()]
    if not fit_skew and "skew" not in names:
        names.insert(0, "skew")
    return tuple(names)


# ----------------------------------------------------------------------------- calibrate


def add_calibrate_arguments(p: argparse.ArgumentParser, with_inputs: bool = True) -> None:
    from jaxcal.models import MODEL_NAMES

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
            default=1.0,
            metavar="SIZE",
            help="square size in your unit (default 1: lengths in squares)",
        )
    p.add_argument(
        "--model",
        default="opencv5",
        metavar="NAME",
        help=f"lens model: {', '.join(MODEL_NAMES)} (default opencv5)",
    )
    p.add_argument(
        "--fix",
        metavar="a,b,...",
        help="parameters to hold fixed: fx fy cx cy skew, coefficient names, or groups "
        "principal_point, focal_length, aspect_ratio, tangential, prism, tilt",
    )
    p.add_argument(
        "--fit-skew", action="store_true", help="fit the skew too (fixed at 0 by default)"
    )
    p.add_argument("--loss", choices=LOSSES, default="linear", help="robust loss (default linear)")
    p.add_argument(
        "--loss-scale",
        type=float,
        default=1.0,
        metavar="PX",
        help="scale of the robust loss in pixels (default 1)",
    )
    p.add_argument(
        "--reject-outliers",
        type=float,
        default=None,
        metavar="K",
        help="reject points beyond K robust standard deviations, and refit",
    )
    p.add_argument("--max-iter", type=int, default=100, help="LM iteration cap (default 100)")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder")
    p.add_argument("--no-report", action="store_true", help="do not draw the report")
    from jaxcal.stability.cli import add_stable_arguments

    add_stable_arguments(p)


def load_corner_set(inputs: Sequence[str], board: str | None, square: float):
    """The corner set of the command line: a corners JSON file, or detection in images."""
    from jaxcal.io import detect_corners, read_corners

    if len(inputs) == 1 and inputs[0].lower().endswith(".json"):
        if board is not None:
            _print(f"note: --board is ignored with a corners file ({inputs[0]})")
        return read_corners(inputs[0])
    if board is None:
        raise InputError(
            "--board COLSxROWS is needed to detect corners in images (or give a corners .json file)"
        )
    return detect_corners(list(inputs), parse_board(board), square)


def run_calibration(corner_set, args: argparse.Namespace, out: Path, detected: bool) -> dict:
    """Calibrate, then write every output into a staging folder moved to ``out`` at the end."""
    from jaxcal.calib import calibrate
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
    enable_compilation_cache()
    from jaxcal.stability.cli import stable_kwargs, stable_requested

    fit_fn, extra = calibrate, {}
    if stable_requested(args):
        from jaxcal.stability.pipeline import calibrate_stable

        fit_fn, extra = calibrate_stable, stable_kwargs(args)
    with staged_output(out) as tmp:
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
        from jaxcal.diff import calibration_uncertainty

        cal.extras["projection_uncertainty_px"] = calibration_uncertainty(cal)
        write_calibration_json(tmp / "calibration.json", cal)
        write_opencv_yaml(tmp / "calibration.yaml", cal)
        if detected:
            write_corners(tmp / "corners.json", corner_set)
        report = None
        if not args.no_report:
            from jaxcal.report import write_report

            report = write_report(tmp / "report", cal, corner_set)
    return {"calibration": cal, "report": report}


def _fmt_matrix(K: np.ndarray) -> list[str]:
    return ["  [" + ", ".join(f"{v:12.6f}" for v in row) + "]" for row in np.asarray(K)]


def print_summary(cal, corner_set, out: Path, report, detected: bool) -> None:
    std = dict(zip(cal.param_names, np.asarray(cal.std_dev, dtype=float), strict=True))
    model = cal.model
    _print(f"model: {model.name} ({' '.join(model.coeff_names) or 'no distortion'})")
    _print(
        f"views: {len(cal.view_names)}, points: {cal.n_points}, "
        f"image: {cal.image_size[0]}x{cal.image_size[1]} px"
    )
    _print(f"status: {cal.status} ({cal.iterations} iterations)")
    _print(f"RMS: {cal.rms_px:.10f} px")
    _print("K:")
    for line in _fmt_matrix(cal.K):
        _print(line)
    K = cal.K
    for n, v in zip(("fx", "fy", "cx", "cy"), (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), strict=True):
        _print(f"  {n:>6} = {v:14.6f} ± {std.get(n, float('nan')):.3g}")
    _print("distortion:" + ("" if model.n_coeffs else " none"))
    for n, v in zip(model.coeff_names, np.asarray(cal.dist_coeffs), strict=True):
        _print(f"  {n:>6} = {v: .8g} ± {std.get(n, float('nan')):.3g}")
    stab = cal.extras.get("stability")
    if stab:
        _print(
            f"stability: {'certified' if stab.get('certified') else 'NOT certified'} on "
            f"[0, {stab.get('r_max', float('nan')):.4g}] ({', '.join(stab.get('constraints', []))}); "
            f"{stab.get('method')}; unconstrained RMS {stab.get('unconstrained_rms_px', float('nan')):.6f} px"
        )
    unc = cal.extras.get("projection_uncertainty_px")
    if unc:
        _print(
            f"projection uncertainty (1σ, px): centre {unc['centre']:.3g}, "
            f"corners {', '.join(f'{c:.3g}' for c in unc['corners'])}"
        )
    _print("per-view RMS (px):")
    width = max(len(n) for n in cal.view_names)
    for n, v in zip(cal.view_names, cal.per_view_rms_px, strict=True):
        _print(f"  {n:<{width}}  {v:.4f}")
    if cal.rejected:
        _print(f"rejected outliers: {len(cal.rejected)} points")
        for v, i in cal.rejected[:20]:
            _print(f"  {v} point {i}")
        if len(cal.rejected) > 20:
            _print(f"  ... and {len(cal.rejected) - 20} more (see calibration.json)")
    _print("files:")
    _print(f"  {out / 'calibration.json'}")
    _print(f"  {out / 'calibration.yaml'}  (cv2.FileStorage)")
    if detected:
        _print(f"  {out / 'corners.json'}  (detected corners)")
    if report is not None:
        if report.skipped:
            _print(f"report skipped: {report.skipped}")
        else:
            _print(f"  {out / 'report' / 'index.html'}  (report)")
            for f in report.figures:
                _print(f"  {out / 'report' / f.name}")
            for name, err in report.failed_panels:
                _print(f"warning: report panel {name} failed: {err}", file=sys.stderr)


def cmd_calibrate(args: argparse.Namespace) -> int:
    corner_set = load_corner_set(args.inputs, args.board, args.square)
    detected = not (len(args.inputs) == 1 and args.inputs[0].lower().endswith(".json"))
    return _calibrate_and_report(corner_set, args, Path(args.out or DEFAULT_OUT), detected)


def _calibrate_and_report(corner_set, args, out: Path, detected: bool) -> int:
    for name, reason in corner_set.skipped:
        _print(f"skipped {name}: {reason}", file=sys.stderr)
    if corner_set.skipped:
        _print(
            f"{len(corner_set.skipped)} image(s) skipped; {corner_set.n_views} used",
            file=sys.stderr,
        )
    result = run_calibration(corner_set, args, out, detected)
    print_summary(result["calibration"], corner_set, out, result["report"], detected)
    return EXIT_OK


def cmd_demo(args: argparse.Namespace) -> int:
    from jaxcal.io import read_corners

    path = bundled_data_dir() / DEMO_SET / "corners.json"
    if not path.is_file():
        raise InputError(
            f"demo: the bundled sample is missing ({path}); it ships with the "
            "jaxcal repository's data/ folder"
        )
    _print(f"demo: calibrating the bundled OpenCV sample {path}")
    corner_set = read_corners(path)
    return _calibrate_and_report(corner_set, args, Path(args.out or DEMO_OUT), False)


# ----------------------------------------------------------------------------- parser


def _optional_subcommands() -> list[tuple[str, str, Callable | None, Callable, str | None]]:
    """(name, help, add_args, run, unavailable reason) of the optional subcommands found."""
    found = []
    for name, module, add_fn, run_fn, help_text in OPTIONAL_SUBCOMMANDS:
        try:
            spec = importlib.util.find_spec(module)
        except (ImportError, ValueError):
            spec = None
        if spec is None:
            continue
        try:
            mod = importlib.import_module(module)
            add, run = getattr(mod, add_fn), getattr(mod, run_fn)
        except (ImportError, AttributeError) as exc:
            found.append((name, help_text + " (unavailable)", None, None, f"{module}: {exc}"))
            continue
        found.append((name, help_text, add, run, None))
    return found


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxcal", description="Camera calibration in JAX (float64)."
    )
    parser.add_argument("--version", action="version", version=f"jaxcal {jaxcal.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    p = sub.add_parser(
        "calibrate",
        help="calibrate a camera from a corners file or images",
        description="Calibrate a camera from views of a chessboard.",
    )
    add_calibrate_arguments(p)
    p.set_defaults(func=cmd_calibrate)
    p = sub.add_parser(
        "demo",
        help="calibrate the bundled OpenCV sample",
        description=f"Calibrate the bundled sample data/{DEMO_SET}/corners.json.",
    )
    add_calibrate_arguments(p, with_inputs=False)
    p.set_defaults(func=cmd_demo)
    optional = _optional_subcommands()
    for name, help_text, add, run, reason in optional:
        p = sub.add_parser(name, help=help_text)
        if add is not None:
            add(p)
            p.set_defaults(func=run)
        else:
            p.set_defaults(func=_unavailable(name, reason))
    return parser


def _unavailable(name: str, reason: str | None) -> Callable[[argparse.Namespace], int]:
    def run(_args: argparse.Namespace) -> int:
        raise InputError(f"{name}: not available ({reason})")

    return run


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 failed run, 2 user error)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
    except InputError as exc:
        _print(f"jaxcal: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        where = f" {exc.filename}" if getattr(exc, "filename", None) else ""
        _print(f"jaxcal: error:{where} {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    except RunFailed as exc:
        _print(f"jaxcal: error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK if status is None else int(status)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
