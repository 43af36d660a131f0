"""mrcal's ``.cameramodel`` files (read and write).

A ``.cameramodel`` file is one Python dictionary literal (with ``#`` comments), as mrcal's
``mrcal.cameramodel`` writes and reads it (mrcal's documentation, ``mrcal.cameramodel``; Kogan,
"mrcal: calibrations and differentiable geometry", mrcal.secretsauce.net). It is parsed with
:func:`ast.literal_eval`, which accepts literals only: nothing is evaluated.

Fields read: ``lensmodel`` (older files: ``distortion_model`` or ``lens_model``, and
``DISTORTION_`` for ``LENSMODEL_``), ``intrinsics`` ``[fx, fy, cx, cy, distortion...]`` with the
distortion in OpenCV's order, ``imagersize`` ``[width, height]``, and ``rt_cam_ref`` (older
files: ``extrinsics``; both given must agree), the rotation vector and translation of
``p_cam = R p_ref + t``. ``valid_intrinsics_region``, ``optimization_inputs`` and
``icam_intrinsics`` are not read (jaxcal keeps no mrcal solve state). mrcal and jaxcal share
OpenCV's pixel-centre convention (mrcal's ``doc/conventions.org``), so no shift is applied.

Lens models: ``LENSMODEL_PINHOLE`` ↔ ``pinhole``, ``LENSMODEL_OPENCV4/5/8/12`` ↔
``opencv4/5/8/12``. Every other mrcal model (``LENSMODEL_SPLINED_STEREOGRAPHIC_...``,
``LENSMODEL_CAHVOR``, ``LENSMODEL_CAHVORE_...``, ``LENSMODEL_STEREOGRAPHIC``,
``LENSMODEL_LONLAT``, ``LENSMODEL_LATLON``) is refused by name, and so are jaxcal models mrcal
does not have (``opencv14``, ``fisheye``, the rational families) and a skew.
"""

from __future__ import annotations

import ast
import os
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal._errors import InputError
from jaxcal.calib.result import Calibration
from jaxcal.io.formats._common import (
    calibration,
    extrinsics_extra,
    extrinsics_of,
    floats,
    image_size,
    intrinsics,
    number,
    numbers,
    pose_from_rt,
    read_text,
    rt_from_pose,
    size_of,
)
from jaxcal.models import OpenCV, model_from_name

#: mrcal lens models jaxcal reads and writes, by jaxcal model name.
MRCAL_MODELS = {"pinhole": "LENSMODEL_PINHOLE"} | {
    f"opencv{n}": f"LENSMODEL_OPENCV{n}" for n in OpenCV.SIZES if n != 14
}
_JAXCAL_MODELS = {v: k for k, v in MRCAL_MODELS.items()}
_WHAT = "mrcal .cameramodel"


def parse_cameramodel(text: str, where: str) -> dict[str, Any]:
    """The dictionary of a ``.cameramodel`` text (:func:`ast.literal_eval`: literals only).

    Raises:
      InputError: not a Python dictionary literal, naming the line where parsing broke.
    """
    try:
        d = ast.literal_eval(text)
    except SyntaxError as exc:
        raise InputError(
            f"{where}: not a mrcal .cameramodel (a Python dict literal): line {exc.lineno}: "
            f"{exc.msg}"
        ) from None
    except (ValueError, TypeError, MemoryError, RecursionError) as exc:
        raise InputError(
            f"{where}: not a mrcal .cameramodel: only literals may appear ({exc})"
        ) from None
    if not isinstance(d, dict):
        raise InputError(f"{where}: not a mrcal .cameramodel: expected a dict, got "
                         f"{type(d).__name__}")
    return d


def _lensmodel(d: dict[str, Any], where: str) -> str:
    name = next((d[k] for k in ("lensmodel", "distortion_model", "lens_model") if k in d), None)
    if name is None:
        raise InputError(f"{where}: no 'lensmodel' field")
    if not isinstance(name, str):
        raise InputError(f"{where}: lensmodel: expected a string, got {name!r:.60}")
    name = name.replace("DISTORTION", "LENSMODEL")
    if name not in _JAXCAL_MODELS:
        raise InputError(
            f"{where}: lensmodel {name!r} has no jaxcal equivalent (jaxcal reads "
            f"{', '.join(_JAXCAL_MODELS)})"
        )
    return _JAXCAL_MODELS[name]


def _rt(d: dict[str, Any], where: str) -> np.ndarray:
    given = {k: floats(d[k], f"{where}: {k}", 6) for k in ("rt_cam_ref", "extrinsics") if k in d}
    if not given:
        return np.zeros(6)
    if len(given) == 2 and np.max(np.abs(given["rt_cam_ref"] - given["extrinsics"])) > 1e-9:
        raise InputError(f"{where}: 'rt_cam_ref' and 'extrinsics' are both given and differ")
    return given.get("rt_cam_ref", given.get("extrinsics"))


def read_mrcal(path: str | os.PathLike) -> tuple[Calibration, np.ndarray]:
    """Read a ``.cameramodel`` file.

    Returns:
      The :class:`Calibration` (camera and image size; ``extras["T_cam_ref"]`` holds the pose
      when it is not the identity) and ``T_cam_ref`` (4, 4) from ``rt_cam_ref``.

    Raises:
      InputError: unreadable file, not a dict literal, a missing field or a lens model jaxcal
        does not have, named with the file.
    """
    where = f"{_WHAT} {Path(path)}"
    d = parse_cameramodel(read_text(path, _WHAT), where)
    name = _lensmodel(d, where)
    if "intrinsics" not in d or "imagersize" not in d:
        missing = [k for k in ("intrinsics", "imagersize") if k not in d]
        raise InputError(f"{where}: missing the field(s) {', '.join(map(repr, missing))}")
    model = model_from_name(name)
    v = floats(d["intrinsics"], f"{where}: intrinsics", 4 + model.n_coeffs)
    size = image_size(d["imagersize"], f"{where}: imagersize")
    T = pose_from_rt(_rt(d, where), f"{where}: rt_cam_ref")
    cal = calibration(where, model, v[:4], v[4:], size,
                      {"source_format": "mrcal", **extrinsics_extra(T)})
    return cal, T


def cameramodel_text(cal: Calibration, T_cam_ref: Any = None, where: str = _WHAT) -> str:
    """The ``.cameramodel`` text of a calibration (:func:`write_mrcal`)."""
    model = cal.model
    if model.name not in MRCAL_MODELS:
        raise InputError(
            f"{where}: model {model.name!r} has no mrcal equivalent (mrcal has "
            f"{', '.join(MRCAL_MODELS)} of jaxcal's models)"
        )
    fx, fy, cx, cy = intrinsics(cal, where)
    w, h = size_of(cal, where)
    T = extrinsics_of(cal, where) if T_cam_ref is None else np.asarray(T_cam_ref, np.float64)
    rt = numbers(rt_from_pose(T, f"{where}: T_cam_ref"), where)
    values = numbers([fx, fy, cx, cy, *np.asarray(cal.dist_coeffs)], where)
    rms = "" if not np.isfinite(cal.rms_px) else f", RMS {number(cal.rms_px, where)} px"
    return "\n".join([
        f"# written by jaxcal from a jaxcal {model.name} calibration ({cal.status}{rms})",
        "{",
        f"    'lensmodel': '{MRCAL_MODELS[model.name]}',",
        "    # intrinsics are fx,fy,cx,cy,distortion0,distortion1,.... (OpenCV's order)",
        f"    'intrinsics': {values},",
        "    # rt_cam_ref: rotation vector and translation of p_cam = R p_ref + t",
        f"    'rt_cam_ref': {rt},",
        f"    'extrinsics': {rt},  # the same, for mrcal < 2.5",
        f"    'imagersize': [{w}, {h}],",
        "}",
        "",
    ])


def write_mrcal(path: str | os.PathLike, cal: Calibration, T_cam_ref: Any = None) -> None:
    """Write a ``.cameramodel`` file (values with Python's ``repr``: they read back exactly).

    Args:
      path: the file.
      cal: a ``pinhole`` or ``opencv4/5/8/12`` calibration without skew, with its image size.
      T_cam_ref: (4, 4) the camera's pose (``rt_cam_ref``); default the one kept in
        ``cal.extras["T_cam_ref"]``, else the identity.

    Raises:
      InputError: a model mrcal does not have, a skew, no image size.
    """
    text = cameramodel_text(cal, T_cam_ref, f"{_WHAT} {Path(path)}")
    Path(path).write_text(text, encoding="utf-8")
