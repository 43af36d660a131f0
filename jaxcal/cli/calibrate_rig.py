"""``jaxcal calibrate-rig``: the cameras of a rig calibrated jointly (``jaxcal.rig``).

``jaxcal calibrate-rig --camera NAME=SOURCE [--camera NAME=SOURCE ...] [--model [CAMERA=]MODEL]
[--fix [CAMERA=]a,b,...] [--board COLSxROWS --square SIZE] [--loss ...] [--stable] --out DIR``

Each camera's ``SOURCE`` is a corners JSON file, a folder of images or a glob pattern (quote
it). Views are matched into frames by their frame key (:mod:`jaxcal.rig.frames`: a ``frame``
field of the view, else the last digits of the file name), and the corners of a board that looks
the same turned by 180° are put in one canonical order in every camera (``--keep-order`` leaves
them as given). The command writes into ``DIR``, all at once (:func:`jaxcal.io.staged_output`):
``rig.json``, ``<camera>.yaml`` per camera (OpenCV ``FileStorage``), ``stereo_<a>_<b>.yaml`` per
pair of cameras that share frames (``R T E F R1 R2 P1 P2 Q``, :mod:`jaxcal.rig.stereo`; pinhole
and opencvN models of one image size only), ``corners_<camera>.json`` for cameras whose corners
were detected here, and ``report.html`` with ``report/``
(:func:`jaxcal.report.rig.write_rig_report`).

Exit status (``docs/cli.md``): 0 for a converged fit (every camera certified, with ``--stable``);
1 when the fit did not converge or a camera is not certified (the files are written, a warning
says why) or no finite result came out (nothing written); 2 for bad input (nothing written).
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxcal._config import enable_compilation_cache
from jaxcal._errors import InputError, JaxcalWarning
from jaxcal.cli._common import EXIT_FAILED, EXIT_OK, RunFailed, say
from jaxcal.cli._options import (
    add_loss,
    add_max_iter,
    add_model_fix,
    add_out,
    add_stable_arguments,
    parse_fix,
    positive,
    stable_kwargs,
    stable_requested,
    strict_check,
)

DEFAULT_OUT = "jaxcal_rig_out"
CAMERA_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
UNITS_MM = {"m": 1000.0, "cm": 10.0, "mm": 1.0, "in": 25.4}
DISAGREE_FACTOR = 3.0  # a camera's joint RMS above this many times its RMS alone, and
DISAGREE_PX = 0.25  # by more than this, means the cameras do not agree on one rig
PRODUCTS = ("rig.json", "report.html", "report")
"""What ``calibrate-rig`` always writes in ``--out`` (with ``<camera>.yaml``, ``stereo_*.yaml``
and ``corners_*.json``): replaced as a set by each run (:func:`products`)."""


def add_calibrate_rig_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``jaxcal calibrate-rig``."""
    p.add_argument(
        "--camera",
        action="append",
        required=True,
        metavar="NAME=SOURCE",
        help="a camera and its data: a corners JSON file, a folder of images or a quoted glob "
        "pattern (repeat for every camera; the first is the reference)",
    )
    p.add_argument("--board", metavar="COLSxROWS",
                   help="inner corners of the chessboard, e.g. 6x4 (needed with images)")
    p.add_argument("--square", type=float, default=None, metavar="SIZE",
                   help="square size in your unit, with images (default 1: lengths in squares)")
    p.add_argument("--unit", choices=(*UNITS_MM, "other"), default="m",
                   help="the unit of the square size, for the printed baselines in mm "
                   "(default m)")
    p.add_argument("--keep-order", action="store_true",
                   help="keep the corner order as given (do not put the corners of a board that "
                   "looks the same turned by 180° in the canonical order)")
    add_model_fix(
        p,
        model_help="lens model, for every camera or CAMERA=NAME for one (repeatable)",
        fix_help="parameters to hold fixed, for every camera or CAMERA=a,b for one (repeatable): "
        "fx fy cx cy skew, coefficient names, groups principal_point, focal_length, "
        "aspect_ratio, tangential, prism, tilt, or intrinsics (all of them, at the camera's own "
        "fit: OpenCV's CALIB_FIX_INTRINSIC)",
        per_camera=True,
    )
    p.add_argument("--intrinsics", action="append", metavar="CAMERA=FILE",
                   help="a camera's intrinsics from a calibration file (calibration.json or "
                   "OpenCV YAML) instead of its own fit: the start of the joint fit, held with "
                   "--fix CAMERA=intrinsics (repeatable)")
    add_loss(p)
    add_max_iter(p)
    add_out(p, help=f"output folder (default {DEFAULT_OUT})", report=True)
    add_stable_arguments(p)


def parse_cameras(items: Sequence[str]) -> list[tuple[str, str]]:
    """``["left=a.json", "right=imgs/*.png"]`` → ``[("left", "a.json"), ("right", "imgs/*.png")]``.

    Raises:
      InputError: an item without ``=``, a name that is not a plain file name
        (letters, digits, ``_ . -``), a name given twice.
    """
    out: list[tuple[str, str]] = []
    for item in items:
        name, sep, source = item.partition("=")
        name, source = name.strip(), source.strip()
        if not sep or not source:
            raise InputError(f"--camera: expected NAME=SOURCE (e.g. left=corners_left.json), "
                             f"got {item!r}")
        if not CAMERA_NAME.fullmatch(name):
            raise InputError(f"--camera {item!r}: the name must be letters, digits, '_', '.' "
                             "or '-' (it names the output files)")
        if name in (n for n, _ in out):
            raise InputError(f"--camera: the camera {name!r} is given twice")
        out.append((name, source))
    return out


def per_camera(option: str, items: Sequence[str] | None, names: Sequence[str]) -> dict:
    """``--model``/``--fix`` values: ``{"*": value for all, camera: value}``.

    Raises:
      InputError: an unknown camera, a camera or the all-cameras value given twice.
    """
    out: dict[str, str] = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        key, value = (name.strip(), value.strip()) if sep else ("*", item.strip())
        if sep and key not in names:
            raise InputError(f"{option} {item!r}: no camera {key!r} (cameras: {', '.join(names)})")
        if key in out:
            what = "every camera" if key == "*" else f"camera {key!r}"
            raise InputError(f"{option}: two values for {what} ({out[key]!r}, {value!r})")
        out[key] = value
    return out


def load_camera(name: str, source: str, board: str | None, square: float | None):
    """The corner set of one camera and whether its corners were detected here.

    Raises:
      InputError: ``camera NAME: ...``: the source's error, or no board detected anywhere.
    """
    from jaxcal.cli.calibrate import load_corner_set
    from jaxcal.io._json import read_json_file
    from jaxcal.io.corners import corner_set_from_dict

    try:
        if source.lower().endswith(".json"):
            data = read_json_file(Path(source), f"corners file {source}")
            if isinstance(data, dict) and data.get("images") == []:
                n = len(data.get("not_detected") or [])
                raise InputError(f"no board detected in any image (corners file {source}: no "
                                 f"images{f', {n} not detected' if n else ''})")
            return corner_set_from_dict(data, source), False
        return load_corner_set([source], board, 1.0 if square is None else square), True
    except InputError as exc:
        text = str(exc)
        if "found in none of" in text:  # jaxcal.io.detect_corners: no image with the board
            text = f"no board detected in any image ({text.removeprefix('images: ')})"
        raise InputError(f"camera {name}: {text}") from None


def _check_options(args: argparse.Namespace) -> None:
    if args.max_iter < 1:
        raise InputError(f"--max-iter: expected a positive integer, got {args.max_iter}")
    positive("--reject-outliers", args.reject_outliers)
    positive("--loss-scale", args.loss_scale)
    positive("--square", args.square)


def prepare(args: argparse.Namespace):
    """Parse and load: ``(names, keyed corner sets, loaded corner sets, detected flags,
    models, fixes)``. Every input error is raised here, before anything is fitted."""
    from jaxcal.models import model_from_name
    from jaxcal.rig.frames import canonical, check_cameras, check_shared_frames, keyed

    _check_options(args)
    cameras = parse_cameras(args.camera)
    names = [n for n, _ in cameras]
    models = per_camera("--model", args.model, names)
    fixes = per_camera("--fix", args.fix, names)
    model_of = [models.get(n, models.get("*", "opencv5")) for n in names]
    for n, m in zip(names, model_of, strict=True):
        try:
            model_from_name(m)
        except InputError as exc:
            raise InputError(f"--model (camera {n}): {exc}") from None
    fix_of = [parse_fix(fixes.get(n, fixes.get("*")), args.fit_skew) for n in names]
    loaded = [load_camera(n, s, args.board, args.square) for n, s in cameras]
    sets = [cs for cs, _ in loaded]
    given = [o for o, v in (("--board", args.board), ("--square", args.square)) if v is not None]
    if given and not any(d for _, d in loaded):
        warnings.warn(f"{', '.join(given)}: ignored, every camera is a corners file (the files "
                      "define the board and its square size)", JaxcalWarning, stacklevel=2)
    check_cameras(sets, names)
    strict_check(args, [f"camera {n}: image {f} skipped: {why}"
                        for n, cs in zip(names, sets, strict=True) for f, why in cs.skipped])
    if not args.keep_order:
        sets = [canonical(cs) for cs in sets]
    keyed_sets = [keyed(cs, n) for cs, n in zip(sets, names, strict=True)]
    check_shared_frames(keyed_sets, names)
    return names, keyed_sets, sets, [d for _, d in loaded], model_of, fix_of


def stereo_pairs(rig) -> list[tuple[int, int]]:
    """Camera index pairs ``(a, b)``, ``a < b``, that saw at least one frame together."""
    seen = np.asarray(rig.seen, dtype=bool)
    C = seen.shape[0]
    return [(a, b) for a in range(C) for b in range(a + 1, C) if (seen[a] & seen[b]).any()]


def write_stereo(path: Path, rig, a: int, b: int) -> str | None:
    """Write ``path`` (``stereo_<a>_<b>.yaml``) for cameras a (left) and b (right), or return
    why it cannot be written (a model outside the OpenCV family, different image sizes)."""
    from jaxcal.rig.stereo import essential_fundamental, rectify_pair, write_stereo_yaml

    ca, cb = rig.cameras[a], rig.cameras[b]
    R, T = rig.stereo(a, b)
    try:
        rect = rectify_pair(ca, cb, R, T)
    except InputError as exc:
        return f"{path.name} not written: {exc}"
    E, F = essential_fundamental(ca.K, cb.K, R, T)
    write_stereo_yaml(path, ca.K, ca.dist_coeffs, cb.K, cb.dist_coeffs, R, T, E, F, rect.R1,
                      rect.R2, rect.P1, rect.P2, rect.Q, ca.image_size)
    return None


def products(out: Path) -> list[str]:
    """The entries of an earlier run in ``out`` that a new run replaces as a set: ``rig.json``,
    ``report.html``, ``report``, ``stereo_*.yaml``, ``corners_*.json`` and the ``<camera>.yaml``
    of the cameras of the earlier ``rig.json`` (when it can be read)."""
    import json

    names = list(PRODUCTS)
    if out.is_dir():
        names += [p.name for pattern in ("stereo_*.yaml", "corners_*.json")
                  for p in out.glob(pattern)]
        try:
            old = json.loads((out / "rig.json").read_text(encoding="utf-8"))
            names += [f"{c['name']}.yaml" for c in old["cameras"]
                      if CAMERA_NAME.fullmatch(str(c["name"]))]
        except (OSError, ValueError, KeyError, TypeError):
            pass
    return names


def disagreement(rig, keep_order: bool = False) -> str | None:
    """A warning when some camera fits far worse jointly than alone (its RMS above
    :data:`DISAGREE_FACTOR` times its single-camera RMS and by :data:`DISAGREE_PX`), naming the
    worst frames: the mark of frame keys that pair different board placements, or of corners
    listed from opposite ends of a symmetric board in different cameras."""
    bad = []
    for name, cal, joint in zip(rig.camera_names, rig.cameras, rig.per_camera_rms_px,
                                strict=True):
        alone = cal.extras.get("single_camera_rms_px")
        if alone is not None and joint > max(DISAGREE_FACTOR * alone, alone + DISAGREE_PX):
            bad.append(f"{name} {joint:.3g} px (alone {alone:.3g} px)")
    if not bad:
        return None
    rms = np.asarray(rig.per_frame_rms_px, dtype=np.float64)
    worst = ", ".join(f"{rig.frame_names[f]} ({rms[f]:.3g} px)" for f in np.argsort(-rms)[:3])
    order = ("--keep-order kept them as given" if keep_order else
             "the canonical order cannot settle it for cameras rolled far apart, docs/rig.md")
    return (f"the cameras do not agree on one rig: joint RMS of {'; '.join(bad)}; worst frames "
            f"{worst}: their views may not be of one board placement (frame keys), or list the "
            f"corners from opposite ends of a symmetric board in different cameras ({order})")


def inputs_record(args: argparse.Namespace, names: Sequence[str], keyed_sets) -> dict:
    """What ``rig.json`` records of the command's inputs (its ``inputs`` field): per camera the
    ``--camera`` source and the image file of each frame key; whether the canonical order was
    applied."""
    from jaxcal.rig.frames import SOURCE_FIELD

    sources = dict(parse_cameras(args.camera))
    return {
        "canonical_order": not args.keep_order,
        "cameras": {n: {"source": sources[n],
                        "frames": {k: e.get(SOURCE_FIELD, k)
                                   for k, e in zip(cs.names, cs.view_extras, strict=True)}}
                    for n, cs in zip(names, keyed_sets, strict=True)},
    }


def given_intrinsics(args: argparse.Namespace, names: Sequence[str]) -> dict:
    """``--intrinsics CAMERA=FILE`` → ``{camera: Calibration}`` (read before any fit)."""
    from jaxcal.io import read_calibration

    given = {}
    for key, path in per_camera("--intrinsics", args.intrinsics, names).items():
        if key == "*":
            raise InputError(f"--intrinsics {path!r}: name the camera (CAMERA=FILE)")
        given[key] = read_calibration(path)
    if given and stable_requested(args):
        raise InputError("--intrinsics cannot be combined with --stable")
    return given


def run_rig(args: argparse.Namespace, out: Path) -> dict:
    """Load, calibrate, and write every output into a staging folder moved to ``out``."""
    from jaxcal.io import staged_output, write_calibration, write_corners
    from jaxcal.rig import calibrate_rig, write_rig_json

    stable = stable_requested(args)
    extra = {"stable": True, "stable_options": stable_kwargs(args)} if stable else {}
    names, keyed_sets, sets, detected, models, fixes = prepare(args)
    for name, cs in zip(names, sets, strict=True):
        for file, reason in cs.skipped:
            say(f"camera {name}: skipped {file}: {reason}", file=sys.stderr)
    given = given_intrinsics(args, names)
    if given:
        extra["intrinsics"] = given
        explicit = per_camera("--model", args.model, names)
        models = [given[n].model if n in given and n not in explicit and "*" not in explicit
                  else m for n, m in zip(names, models, strict=True)]  # the file's model
    enable_compilation_cache(exported_programs=True)
    rig = calibrate_rig(keyed_sets, models, names=names, fix=fixes, loss=args.loss,
                        loss_scale_px=args.loss_scale, reject_outliers=args.reject_outliers,
                        max_iter=args.max_iter, **extra)
    if str(rig.status).startswith("failed") or not np.isfinite(rig.rms_px):
        raise RunFailed(f"rig calibration failed ({rig.status}); nothing written to {out}")
    rig = dataclasses.replace(rig, extras={**rig.extras, "inputs": inputs_record(
        args, names, keyed_sets)})
    doubt = disagreement(rig, args.keep_order)
    if doubt:
        warnings.warn(doubt, JaxcalWarning, stacklevel=2)
    pairs = stereo_pairs(rig)
    notes: list[str] = []
    with staged_output(out, drop=products) as tmp:
        write_rig_json(tmp / "rig.json", rig)
        for name, cal in zip(names, rig.cameras, strict=True):
            write_calibration(tmp / f"{name}.yaml", cal)
        for name, cs, det in zip(names, sets, detected, strict=True):
            if det:
                write_corners(tmp / f"corners_{name}.json", cs)
        for a, b in pairs:
            note = write_stereo(tmp / f"stereo_{names[a]}_{names[b]}.yaml", rig, a, b)
            if note:
                notes.append(note)
        report = None
        if not args.no_report:
            from jaxcal.report.catalogue import calibration_panels
            from jaxcal.report.rig import write_rig_report

            report = write_rig_report(tmp, rig, keyed_sets, pairs=pairs,
                                      panels=calibration_panels(),
                                      unit="" if args.unit == "other" else args.unit,
                                      notes=notes)
    return {"rig": rig, "pairs": pairs, "notes": notes, "report": report, "names": names,
            "detected": detected}


def print_summary(result: dict, out: Path, unit: str) -> None:
    rig, names, pairs = result["rig"], result["names"], result["pairs"]
    seen = np.asarray(rig.seen, dtype=bool)
    say(f"rig: {len(names)} cameras, {len(rig.frame_names)} frames, {rig.n_points} points")
    say(f"status: {rig.status} ({rig.iterations} iterations)")
    say(f"RMS: {rig.rms_px:.10f} px")
    for c, (name, cal) in enumerate(zip(names, rig.cameras, strict=True)):
        K = np.asarray(cal.K)
        say(f"camera {name} ({cal.model.name}, {cal.image_size[0]}x{cal.image_size[1]} px, "
            f"{int(seen[c].sum())} frames): RMS {float(rig.per_camera_rms_px[c]):.6f} px")
        say(f"  fx {K[0, 0]:.4f}  fy {K[1, 1]:.4f}  cx {K[0, 2]:.4f}  cy {K[1, 2]:.4f}")
        coeffs = "  ".join(f"{n} {v:.6g}" for n, v in
                           zip(cal.model.coeff_names, np.asarray(cal.dist_coeffs), strict=True))
        if coeffs:
            say(f"  {coeffs}")
        stab = cal.extras.get("stability")
        if stab:
            say(f"  stability: {'certified' if stab.get('certified') else 'NOT certified'}")
    from jaxcal.report.rig import relative_pose

    for a, b in pairs:
        base, rot = relative_pose(rig.T_cam_ref, a, b)
        shown = (f"{base * UNITS_MM[unit]:.3f} mm" if unit in UNITS_MM
                 else f"{base:.6g} (board units)")
        say(f"pair {names[a]}-{names[b]}: baseline {shown}, rotation {rot:.4f} deg, "
            f"{int((seen[a] & seen[b]).sum())} shared frames")
    for note in result["notes"]:
        say(f"note: {note}")
    say("files:")
    say(f"  {out / 'rig.json'}")
    for name in names:
        say(f"  {out / (name + '.yaml')}  (cv2.FileStorage)")
    for a, b in pairs:
        path = out / f"stereo_{names[a]}_{names[b]}.yaml"
        if not any(n.startswith(path.name) for n in result["notes"]):
            say(f"  {path}  (stereo, cv2.FileStorage)")
    for name, det in zip(names, result["detected"], strict=True):
        if det:
            say(f"  {out / f'corners_{name}.json'}  (detected corners)")
    report = result["report"]
    if report is not None:
        if report.skipped:
            say(f"report skipped: {report.skipped}")
        else:
            say(f"  {out / 'report.html'}  (report)")
            for name, err in report.failed_panels:
                say(f"warning: report panel {name} failed: {err}", file=sys.stderr)


def cmd_calibrate_rig(args: argparse.Namespace) -> int:
    out = Path(args.out or DEFAULT_OUT)
    result = run_rig(args, out)
    print_summary(result, out, args.unit)
    rig = result["rig"]
    uncertified = [n for n, cal in zip(result["names"], rig.cameras, strict=True)
                   if (cal.extras.get("stability") or {}).get("certified") is False]
    doubt = (f"the solver stopped with status {rig.status!r}" if rig.status != "converged"
             else f"the distortion of camera(s) {', '.join(uncertified)} is not certified stable"
             if uncertified else None)
    if doubt:
        say(f"warning: {doubt}; the files are written but the result is not trustworthy "
            "(exit status 1)", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK
