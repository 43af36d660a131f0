"""Which format a calibration file is in, and reading or writing the cameras of one.

Format names (``docs/file_formats.md``): ``jaxcal`` (``calibration.json``, ``rig.json``),
``opencv`` (OpenCV ``FileStorage`` YAML/XML: :mod:`jaxcal.io.calibration_files`), ``ros``
(``camera_info`` YAML), ``mrcal`` (``.cameramodel``), ``kalibr`` (``camchain.yaml``),
``colmap`` (``cameras.txt``). :func:`detect_format` tells them apart by the file name and, for a
YAML file being read, by its content. This module reads and writes every format but
``opencv``, which :func:`jaxcal.io.read_calibration` handles itself.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal._errors import InputError
from jaxcal.calib.result import Calibration
from jaxcal.io._json import dumps, read_json_file, to_json_value
from jaxcal.io.formats import colmap, kalibr, mrcal, ros
from jaxcal.io.formats._common import (
    CameraSet,
    extrinsics_extra,
    load_yaml,
    pose_from_rt,
    read_text,
    rigid,
)

FORMATS = ("jaxcal", "opencv", "ros", "mrcal", "kalibr", "colmap")
_ALIASES = {"json": "jaxcal", "rig": "jaxcal", "yaml": "opencv", "xml": "opencv",
            "camera_info": "ros", "cameramodel": "mrcal", "camchain": "kalibr",
            "cameras.txt": "colmap"}
#: formats that hold several cameras in one file (the others: one file per camera)
MULTI_CAMERA = ("kalibr", "colmap")


def format_name(name: str) -> str:
    """The canonical format name of ``name`` (a name of :data:`FORMATS` or an alias)."""
    key = str(name).strip().lower()
    key = _ALIASES.get(key, key)
    if key not in FORMATS:
        raise InputError(f"format {name!r}: expected one of {', '.join(FORMATS)}")
    return key


def _sniff_yaml(p: Path) -> str:
    text = read_text(p, "YAML file")
    first = next((s.strip() for s in text.splitlines()
                  if s.strip() and not s.lstrip().startswith("#")), "")
    if first.startswith("%YAML"):
        return "opencv"
    if p.stem.lower().startswith("camchain"):
        return "kalibr"
    data = load_yaml(text, f"YAML file {p}")
    if isinstance(data, dict) and "cam0" in data:
        return "kalibr"
    if ros.is_camera_info(data):
        return "ros"
    raise InputError(
        f"YAML file {p}: not a calibration file jaxcal knows: expected OpenCV FileStorage "
        "(first line %YAML:1.0), a Kalibr camchain (cam0: ...) or a ROS camera_info "
        "(camera_matrix: {rows, cols, data})"
    )


def detect_format(path: str | os.PathLike, format: str | None = None, writing: bool = False) -> str:
    """The format of a calibration file.

    ``format`` given: that one (canonical name). Otherwise by the name: ``.cameramodel`` mrcal,
    ``.txt`` COLMAP, ``.json`` jaxcal, ``.xml`` OpenCV; ``.yaml``/``.yml`` read: OpenCV when
    the first line is ``%YAML``, Kalibr for a ``camchain*`` name or a ``cam0`` key, ROS for a
    ``camera_matrix`` mapping; written: Kalibr for a ``camchain*`` name, ROS for a name
    containing ``camera_info``, else OpenCV. Any other name: jaxcal's JSON.

    Raises:
      InputError: an unknown ``format``, or a YAML file of none of those kinds.
    """
    if format is not None:
        return format_name(format)
    p = Path(path)
    suffix, stem = p.suffix.lower(), p.stem.lower()
    if suffix == ".cameramodel":
        return "mrcal"
    if suffix == ".txt":
        return "colmap"
    if suffix == ".xml":
        return "opencv"
    if suffix in (".yaml", ".yml"):
        if writing:
            if stem.startswith("camchain"):
                return "kalibr"
            return "ros" if "camera_info" in stem else "opencv"
        return _sniff_yaml(p)
    return "jaxcal"


# ----------------------------------------------------------------------------- reading


def _read_json(p: Path) -> CameraSet:
    where = f"calibration file {p}"
    data = read_json_file(p, where)
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected a JSON object at the top level")
    if data.get("kind") != "rig":
        return CameraSet((p.stem,), (Calibration.from_dict(data, where),), None, None, "jaxcal")
    where = f"rig file {p}"
    cams = data.get("cameras")
    if not isinstance(cams, list) or not cams:
        raise InputError(f"{where}: expected a non-empty list 'cameras'")
    names, cals, T = [], [], []
    for k, c in enumerate(cams):
        if not isinstance(c, dict) or "calibration" not in c:
            raise InputError(f"{where}: cameras[{k}]: expected an object with 'calibration'")
        name = str(c.get("name", k))
        names.append(name)
        cals.append(Calibration.from_dict(c["calibration"], f"{where}: camera {name!r}"))
        if "T_cam_ref" in c:
            T.append(rigid(c["T_cam_ref"], f"{where}: camera {name!r}: T_cam_ref"))
        else:
            rt = [*c.get("rvec_cam_ref", []), *c.get("tvec_cam_ref", [])]
            T.append(pose_from_rt(rt, f"{where}: camera {name!r}: rvec/tvec_cam_ref"))
    return CameraSet(tuple(names), tuple(cals), np.stack(T), None, "jaxcal")


def read_cameras(path: str | os.PathLike, format: str | None = None) -> CameraSet:
    """Every camera of a calibration file (any format but ``opencv``).

    A single-camera file gives one camera named by the file's stem (mrcal: with its
    ``rt_cam_ref`` as ``T_cam_ref``).

    Raises:
      InputError: unreadable or malformed file (named: which format was expected and where
        it broke), or an ``opencv`` file (read it with :func:`jaxcal.io.read_calibration`).
    """
    p = Path(path)
    fmt = detect_format(p, format)
    if fmt == "jaxcal":
        return _read_json(p)
    if fmt == "mrcal":
        cal, T = mrcal.read_mrcal(p)
        return CameraSet((p.stem,), (cal,), T[None], None, "mrcal")
    if fmt == "kalibr":
        return kalibr.read_kalibr(p)
    if fmt == "colmap":
        return colmap.read_colmap(p)
    if fmt == "ros":
        cal = ros.read_ros(p)
        return CameraSet((str(cal.extras["ros"].get("camera_name", p.stem)),), (cal,), None,
                         None, "ros")
    raise InputError(f"{p}: OpenCV files are read by jaxcal.io.read_calibration")


def read_calibration(
    path: str | os.PathLike, format: str | None = None, camera: int | str | None = None
) -> Calibration:
    """One camera of a calibration file (any format but ``opencv``): the only one, or the one
    named (or numbered) ``camera``; from a file with extrinsics, ``extras["T_cam_ref"]`` holds
    its pose when not the identity."""
    cams = read_cameras(path, format)
    k, cal = cams.select(camera, f"{cams.format} file {Path(path)}")
    if cams.T_cam_ref is not None and "T_cam_ref" not in cal.extras:
        cal = dataclasses.replace(cal, extras={**cal.extras,
                                               **extrinsics_extra(cams.T_cam_ref[k])})
    return cal


# ----------------------------------------------------------------------------- writing


def _per_camera(p: Path, names: tuple[str, ...]) -> list[Path]:
    if len(names) == 1:
        return [p]
    return [p.with_name(f"{p.stem}_{n}{p.suffix}") for n in names]


def camera_texts(
    path: str | os.PathLike,
    cameras: CameraSet,
    format: str | None = None,
    rectification: dict[str, tuple[Any, Any]] | None = None,
) -> list[tuple[Path, str]]:
    """The files (path, text) that :func:`write_cameras` writes, built without writing any."""
    p = Path(path)
    fmt = detect_format(p, format, writing=True)
    if fmt == "kalibr":
        return [(p, kalibr.camchain_text(cameras, f"Kalibr camchain {p}"))]
    if fmt == "colmap":
        return [(p, colmap.cameras_text(cameras, f"COLMAP cameras.txt {p}"))]
    paths = _per_camera(p, cameras.names)
    out = []
    for k, (q, name, cal) in enumerate(zip(paths, cameras.names, cameras.calibrations,
                                           strict=True)):
        if fmt == "mrcal":
            T = None if cameras.T_cam_ref is None else cameras.T_cam_ref[k]
            out.append((q, mrcal.cameramodel_text(cal, T, f"mrcal .cameramodel {q}")))
        elif fmt == "ros":
            R, P = (rectification or {}).get(name, (None, None))
            out.append((q, ros.camera_info_text(cal, name if len(paths) > 1 else q.stem, R, P,
                                                f"ROS camera_info {q}")))
        elif fmt == "jaxcal" and len(paths) == 1:
            out.append((q, dumps(to_json_value(cal.to_dict())) + "\n"))
        else:
            raise InputError(f"{p}: {fmt} files of several cameras are written by the rig and "
                             "OpenCV writers (jaxcal.rig.write_rig_json, jaxcal.io)")
    return out


def write_cameras(
    path: str | os.PathLike,
    cameras: CameraSet,
    format: str | None = None,
    rectification: dict[str, tuple[Any, Any]] | None = None,
) -> list[Path]:
    """Write a set of cameras: one file for Kalibr and COLMAP, else one file per camera
    (``<stem>_<camera><suffix>`` when there are several). Every text is built before any file
    is written, so an error writes nothing.

    Args:
      path: the file (its name picks the format when ``format`` is None: :func:`detect_format`).
      cameras: the cameras.
      format: a name of :data:`FORMATS` (not ``opencv``).
      rectification: ROS only: ``{camera name: (R, P)}`` for the cameras of a stereo pair.

    Returns:
      The paths written.
    """
    files = camera_texts(path, cameras, format, rectification)
    for q, text in files:
        q.write_text(text, encoding="utf-8")
    return [q for q, _ in files]


def write_calibration(path: str | os.PathLike, cal: Calibration, format: str | None = None) -> None:
    """Write one calibration in a format of :data:`FORMATS` but ``opencv``."""
    name = Path(path).stem
    T = cal.extras.get("T_cam_ref")
    T = None if T is None else rigid(T, f"{path}: T_cam_ref")[None]
    write_cameras(path, CameraSet((name,), (cal,), T, None, ""), format)
