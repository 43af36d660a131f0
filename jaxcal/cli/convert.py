"""``jaxcal convert IN OUT``: a calibration (one camera or a rig) from one tool's file format to
another's.

Formats (``docs/file_formats.md``): ``jaxcal`` (``calibration.json``, ``rig.json``), ``opencv``
(FileStorage YAML, mono or stereo), ``ros`` (``camera_info``), ``mrcal`` (``.cameramodel``),
``kalibr`` (``camchain.yaml``), ``colmap`` (``cameras.txt``); from the names, or ``--from`` /
``--to``. A folder IN of ``.cameramodel`` files is a rig (mrcal keeps one file per camera).
``--camera`` picks one camera of a file that holds several. Extrinsics are carried over in each
format's direction convention (the table in ``docs/file_formats.md``); a format that cannot
hold them (COLMAP, ROS for more than a pair) says so on stderr. A rig written to a
single-camera format gives one file per camera, ``<stem>_<camera><suffix>``. Every file is
made in a temporary folder beside OUT and moved into place at the end: on an error (exit
status 2) nothing is written.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal.cli._common import EXIT_OK, InputError, say

_SUFFIX = {"jaxcal": ".json", "opencv": ".yaml", "ros": ".yaml", "mrcal": ".cameramodel"}
_FOLDER_FILE = {"kalibr": "camchain.yaml", "colmap": "cameras.txt", "jaxcal": "rig.json"}


def add_convert_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``jaxcal convert``."""
    parser.description = (
        "Convert a calibration between jaxcal's, OpenCV's, ROS's, mrcal's, Kalibr's and "
        "COLMAP's file formats (one camera or a rig, extrinsics included where the format "
        "has them). Exit status 0, or 2 for bad input (nothing written)."
    )
    parser.add_argument("input", metavar="IN",
                        help="calibration file (format from the name or --from), or a folder "
                             "of mrcal .cameramodel files (a rig)")
    parser.add_argument("output", metavar="OUT",
                        help="file to write (format from the name or --to), or an existing "
                             "folder (with --to)")
    formats = "jaxcal, opencv, ros, mrcal, kalibr, colmap"
    parser.add_argument("--from", dest="from_format", default=None, metavar="FMT",
                        help=f"format of IN: {formats}")
    parser.add_argument("--to", dest="to_format", default=None, metavar="FMT",
                        help=f"format of OUT: {formats}")
    parser.add_argument("--camera", default=None, metavar="NAME|ID",
                        help="convert only this camera of a file holding several (name, "
                             "COLMAP CAMERA_ID, or index)")


# ----------------------------------------------------------------------------- reading


def _opencv_cameras(path: Path):
    """An OpenCV YAML file as a camera set: a mono calibration, or a stereo file (``M1 D1 M2
    D2 R T``, :func:`jaxcal.rig.stereo.read_stereo_yaml`) as two cameras ``left`` and
    ``right`` with ``T_right_left = [R | T]``; the model from the number of coefficients, or
    from ``model_1``/``model_2`` (jaxcal model names, which ``convert`` writes)."""
    from jaxcal.io import read_calibration, read_opencv_yaml
    from jaxcal.io.formats import CameraSet
    from jaxcal.io.formats._common import calibration
    from jaxcal.models import model_from_name

    fields, camera = read_opencv_yaml(path)
    if camera is not None:
        return CameraSet((path.stem,), (read_calibration(path, "opencv"),), None, None, "opencv")
    from jaxcal.rig.stereo import read_stereo_yaml

    d = read_stereo_yaml(path)
    missing = [k for k in ("M1", "D1", "M2", "D2", "R", "T", "image_size") if k not in d]
    if missing:
        raise InputError(f"OpenCV YAML {path}: neither camera_matrix nor a stereo pair "
                         f"(missing {' '.join(missing)})")
    counts = {0: "pinhole", 4: "opencv4", 5: "opencv5", 8: "opencv8", 12: "opencv12",
              14: "opencv14"}
    cals = []
    for k in ("1", "2"):
        M, D = d["M" + k], d["D" + k]
        if D.size not in counts:
            raise InputError(f"OpenCV YAML {path}: D{k}: {D.size} coefficients")
        name = "pinhole" if not np.any(D) else counts[D.size]
        if d.get("model_" + k) in ("pinhole", "fisheye", *counts.values()):
            name = d["model_" + k]  # written by jaxcal convert
        D = np.zeros(0) if name == "pinhole" else D
        cals.append(calibration(f"OpenCV YAML {path}: M{k}", model_from_name(name),
                                [M[0, 0], M[1, 1], M[0, 2], M[1, 2], M[0, 1]], D,
                                d["image_size"], {"source_format": "opencv"}))
    T = np.stack([np.eye(4), np.eye(4)])
    T[1, :3, :3], T[1, :3, 3] = d["R"], d["T"]
    return CameraSet(("left", "right"), tuple(cals), T, None, "opencv")


def _folder_cameras(path: Path):
    from jaxcal.io.formats import CameraSet, read_mrcal

    files = sorted(path.glob("*.cameramodel"))
    if not files:
        raise InputError(f"{path}: a folder IN must hold mrcal .cameramodel files; it has none")
    read = [read_mrcal(f) for f in files]
    return CameraSet(tuple(f.stem for f in files), tuple(c for c, _ in read),
                     np.stack([T for _, T in read]), None, "mrcal")


def read_input(path: Path, fmt: str | None):
    """``(camera set, RigCalibration or None)`` of IN (the rig when IN is a ``rig.json``)."""
    from jaxcal.io.formats import detect_format, read_cameras

    if path.is_dir():
        return _folder_cameras(path), None
    if not path.exists():
        raise InputError(f"{path}: no such file")
    fmt = detect_format(path, fmt)
    if fmt == "opencv":
        return _opencv_cameras(path), None
    cams = read_cameras(path, fmt)
    rig = None
    if fmt == "jaxcal" and _is_rig(path):
        from jaxcal.rig.result import read_rig_json

        rig = read_rig_json(path)
    return cams, rig


def _is_rig(path: Path) -> bool:
    import json

    try:
        return json.loads(path.read_text(encoding="utf-8")).get("kind") == "rig"
    except (OSError, ValueError, AttributeError):
        return False


def _select(cams, rig, camera: str | None, where: str):
    if camera is None:
        return cams, rig
    import dataclasses

    from jaxcal.io.formats import CameraSet
    from jaxcal.io.formats._common import extrinsics_extra

    k, cal = cams.select(camera, where)
    if cams.T_cam_ref is not None:
        cal = dataclasses.replace(cal, extras={**cal.extras, **extrinsics_extra(cams.T_cam_ref[k])})
    T = None if cams.T_cam_ref is None else cams.T_cam_ref[k][None]
    return CameraSet((cams.names[k],), (cal,), T, None, cams.format), None


# ----------------------------------------------------------------------------- writing


def rig_of(cams, rig=None):
    """The :class:`jaxcal.rig.RigCalibration` of a camera set (``rig`` itself when given):
    poses re-expressed with camera 0's frame as the reference (``docs/conventions.md``), no
    frames, NaN statistics.

    Raises:
      InputError: the set has no extrinsics.
    """
    if rig is not None:
        return rig
    if cams.T_cam_ref is None:
        raise InputError(
            f"the {cams.format} file holds no extrinsics, so its {len(cams.names)} cameras make "
            "no rig: choose one with --camera, or write a format without extrinsics "
            "(colmap, ros)"
        )
    from jaxcal.io.formats._common import invert
    from jaxcal.rig.result import RigCalibration

    C = len(cams.names)
    T = np.asarray(cams.T_cam_ref) @ invert(np.asarray(cams.T_cam_ref[0]))
    return RigCalibration(
        camera_names=tuple(cams.names), cameras=tuple(cams.calibrations), T_cam_ref=T,
        extrinsics_std=np.full((C, 6), np.nan), frame_names=(), T_ref_board=np.zeros((0, 4, 4)),
        seen=np.zeros((C, 0), bool), rms_px=float("nan"), per_camera_rms_px=np.full(C, np.nan),
        per_frame_rms_px=np.zeros(0), param_names=(), covariance=np.zeros((0, 0)),
        status="unknown", iterations=0, n_points=0, extras={"source_format": cams.format},
    )


def _stereo_opencv(path: Path, cams) -> None:
    from jaxcal.rig.stereo import essential_fundamental, rectify_pair, write_stereo_yaml

    rig = rig_of(cams)
    (c1, c2), (R, T) = rig.cameras, rig.stereo(0, 1)
    rect = rectify_pair(c1, c2, R, T)
    E, F = essential_fundamental(c1.K, c2.K, R, T)
    write_stereo_yaml(path, c1.K, c1.dist_coeffs, c2.K, c2.dist_coeffs, R, T, E, F, rect.R1,
                      rect.R2, rect.P1, rect.P2, rect.Q, c1.image_size)
    # the jaxcal model of each camera (OpenCV's file does not tell opencv4 from fisheye)
    with path.open("a", encoding="utf-8") as f:
        f.write(f'model_1: "{c1.model.name}"\nmodel_2: "{c2.model.name}"\n')


def _ros_rectification(cams) -> dict[str, tuple[Any, Any]] | None:
    if len(cams.names) != 2:
        if len(cams.names) > 2:
            say("jaxcal: note: ROS rectification and projection matrices are written for a "
                "stereo pair only: these cameras get R = I, P = [K | 0]", file=sys.stderr)
        return None
    from jaxcal.rig.stereo import rectify_pair

    rig = rig_of(cams)
    R, T = rig.stereo(0, 1)
    rect = rectify_pair(rig.cameras[0], rig.cameras[1], R, T)
    return {cams.names[0]: (rect.R1, rect.P1), cams.names[1]: (rect.R2, rect.P2)}


def _write_all(tmp: Path, out: Path, fmt: str, cams, rig) -> list[Path]:
    """Write ``cams`` as ``out`` (its name) into the folder ``tmp``; returns the files."""
    from jaxcal.io import write_calibration_json, write_opencv_yaml
    from jaxcal.io.formats import write_cameras

    target = tmp / out.name
    C = len(cams.names)
    if fmt == "jaxcal":
        if C == 1 and rig is None:
            write_calibration_json(target, cams.calibrations[0])
        else:
            from jaxcal.rig.result import write_rig_json

            write_rig_json(target, rig_of(cams, rig))
        return [target]
    if fmt == "opencv":
        if out.suffix.lower() == ".xml":
            raise InputError(f"{out}: jaxcal writes OpenCV FileStorage as YAML, not XML")
        if C == 2 and cams.T_cam_ref is not None:
            _stereo_opencv(target, cams)
            return [target]
        paths = [target] if C == 1 else [tmp / f"{out.stem}_{n}{out.suffix}" for n in cams.names]
        for p, cal in zip(paths, cams.calibrations, strict=True):
            write_opencv_yaml(p, cal)
        return paths
    if cams.T_cam_ref is None and fmt == "kalibr" and C > 1:
        say("jaxcal: note: no extrinsics to write (the input has none): the Kalibr file has "
            "no T_cn_cnm1", file=sys.stderr)
    if cams.T_cam_ref is not None and fmt == "colmap":
        say("jaxcal: note: COLMAP's cameras.txt holds no extrinsics: the cameras' poses are "
            "not written", file=sys.stderr)
    rect = _ros_rectification(cams) if fmt == "ros" and cams.T_cam_ref is not None else None
    if fmt == "kalibr" and rig is not None:
        from jaxcal.io.formats import CameraSet

        cams = CameraSet.from_rig(rig)
    return write_cameras(target, cams, fmt, rect)


def _output_path(out: Path, fmt_arg: str | None, cams) -> Path:
    if not out.is_dir():
        return out
    if fmt_arg is None:
        raise InputError(f"{out}: OUT is a folder: give --to FMT")
    from jaxcal.io.formats import format_name

    fmt = format_name(fmt_arg)
    if fmt in _FOLDER_FILE and (fmt != "jaxcal" or len(cams.names) > 1):
        return out / _FOLDER_FILE[fmt]
    if fmt == "opencv" and len(cams.names) == 2 and cams.T_cam_ref is not None:
        return out / "stereo.yaml"
    if len(cams.names) == 1:
        return out / f"{cams.names[0]}{_SUFFIX[fmt]}"
    return out / f"camera{_SUFFIX[fmt]}"


def main_convert(args: argparse.Namespace) -> int:
    """Run ``jaxcal convert``; 0 when converted.

    Raises:
      InputError: unreadable IN, a camera or model OUT's format cannot hold (exit status 2;
        nothing written).
    """
    from jaxcal.io.formats import detect_format

    src = Path(args.input)
    cams, rig = read_input(src, args.from_format)
    cams, rig = _select(cams, rig, args.camera, f"{cams.format} file {src}")
    out = _output_path(Path(args.output), args.to_format, cams)
    fmt = detect_format(out, args.to_format, writing=True)
    if not out.parent.is_dir():
        raise InputError(f"{out}: the folder {out.parent} does not exist")
    if out.parent.is_dir() and out.resolve() == src.resolve():
        raise InputError(f"{out}: OUT is IN")
    say(f"read {src} ({cams.format}: {len(cams.names)} camera(s): {', '.join(cams.names)})")
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        files = _write_all(tmp, out, fmt, cams, rig)
        placed = [out.parent / f.name for f in files]
        for f, p in zip(files, placed, strict=True):
            os.replace(f, p)
    except InputError as exc:  # name OUT's folder, not the temporary one
        raise InputError(str(exc).replace(str(tmp), str(out.parent))) from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for p in placed:
        say(f"wrote {p} ({fmt})")
    return EXIT_OK
