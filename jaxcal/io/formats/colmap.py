"""COLMAP's camera list ``cameras.txt`` (read and write).

One camera per line, ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]``, ``#`` comment lines (COLMAP's
documentation, "Output format"; Schönberger & Frahm (2016) "Structure-from-motion revisited").
The models jaxcal reads, their parameters in COLMAP's order, and the jaxcal model they become:

| COLMAP | parameters | jaxcal |
|---|---|---|
| ``SIMPLE_PINHOLE`` | f cx cy | ``pinhole`` (fx = fy = f) |
| ``PINHOLE`` | fx fy cx cy | ``pinhole`` |
| ``SIMPLE_RADIAL`` | f cx cy k | ``opencv4`` (k1 = k) |
| ``RADIAL`` | f cx cy k1 k2 | ``opencv4`` |
| ``OPENCV`` | fx fy cx cy k1 k2 p1 p2 | ``opencv4`` |
| ``FULL_OPENCV`` | fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6 | ``opencv8`` (``opencv5`` if k4..k6 = 0) |
| ``SIMPLE_RADIAL_FISHEYE`` | f cx cy k | ``fisheye`` (k1 = k) |
| ``RADIAL_FISHEYE`` | f cx cy k1 k2 | ``fisheye`` |
| ``OPENCV_FISHEYE`` | fx fy cx cy k1 k2 k3 k4 | ``fisheye`` |

Other models (``FOV``, ``THIN_PRISM_FISHEYE``, ``RAD_TAN_THIN_PRISM_FISHEYE``, ...) are refused
by name. COLMAP puts the image origin at the top-left corner of the top-left pixel, whose centre
is ``(0.5, 0.5)``; jaxcal (as OpenCV) puts it at that centre. So ``cx_colmap = cx + 0.5`` and
``cy_colmap = cy + 0.5``; focal lengths and distortion are unchanged. Writing picks the
smallest COLMAP model that holds the camera exactly: ``PINHOLE``, ``OPENCV`` (``opencv4``),
``FULL_OPENCV`` (``opencv5/8``, and ``opencv12/14`` with zero thin-prism and tilt terms),
``OPENCV_FISHEYE``; so ``opencv5`` comes back as ``opencv5`` (k4 = k5 = k6 = 0).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from jaxcal._errors import InputError
from jaxcal.calib.result import Calibration
from jaxcal.io.formats._common import (
    CameraSet,
    calibration,
    intrinsics,
    number,
    read_text,
    size_of,
    zero_beyond,
)
from jaxcal.models import model_from_name

#: COLMAP's pixel-centre offset: ``c_colmap = c_jaxcal + PIXEL_CENTRE``.
PIXEL_CENTRE = 0.5

_WHAT = "COLMAP cameras.txt"
# name: (number of parameters, jaxcal model, one focal length)
_MODELS = {
    "SIMPLE_PINHOLE": (3, "pinhole", True), "PINHOLE": (4, "pinhole", False),
    "SIMPLE_RADIAL": (4, "opencv4", True), "RADIAL": (5, "opencv4", True),
    "OPENCV": (8, "opencv4", False), "FULL_OPENCV": (12, "opencv8", False),
    "SIMPLE_RADIAL_FISHEYE": (4, "fisheye", True), "RADIAL_FISHEYE": (5, "fisheye", True),
    "OPENCV_FISHEYE": (8, "fisheye", False),
}  # fmt: skip


def _camera(where: str, name: str, w: int, h: int, p: np.ndarray) -> Calibration:
    n, jaxcal_name, single = _MODELS[name]
    if single:
        f, cx, cy, dist = p[0], p[1], p[2], p[3:]
        fx = fy = f
    else:
        fx, fy, cx, cy, dist = p[0], p[1], p[2], p[3], p[4:]
    model = model_from_name(jaxcal_name)
    coeffs = np.zeros(model.n_coeffs)
    coeffs[: dist.size] = dist
    if jaxcal_name == "opencv8" and not np.any(coeffs[5:]):
        model, coeffs = model_from_name("opencv5"), coeffs[:5]
    intr = [fx, fy, cx - PIXEL_CENTRE, cy - PIXEL_CENTRE]
    return calibration(where, model, intr, coeffs, (w, h),
                       {"source_format": "colmap", "colmap_model": name})


def read_colmap(path: str | os.PathLike) -> CameraSet:
    """Read a COLMAP ``cameras.txt``: every camera, named by its ``CAMERA_ID``, with the
    principal point moved to jaxcal's pixel-centre convention (no extrinsics: COLMAP keeps the
    poses of images, not of cameras, in ``images.txt``).

    Raises:
      InputError: a malformed line (named by number), a model jaxcal does not have, a
        repeated id, or no camera.
    """
    base = f"{_WHAT} {Path(path)}"
    names, cals = [], []
    for k, line in enumerate(read_text(path, _WHAT).splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        where = f"{base}, line {k}"
        t = s.split()
        if len(t) < 4:
            raise InputError(
                f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got {s!r:.80}"
            )
        cam_id, name = t[0], t[1]
        if name not in _MODELS:
            raise InputError(
                f"{where}: camera model {name!r} has no jaxcal equivalent (jaxcal reads "
                f"{', '.join(_MODELS)})"
            )
        try:
            i, w, h = int(cam_id), int(t[2]), int(t[3])
            p = np.array([float(v) for v in t[4:]], np.float64)
        except ValueError:
            raise InputError(f"{where}: expected integer CAMERA_ID WIDTH HEIGHT and numeric "
                             f"parameters, got {s!r:.80}") from None
        if p.size != _MODELS[name][0] or not np.all(np.isfinite(p)):
            raise InputError(f"{where}: {name} takes {_MODELS[name][0]} finite parameters, got "
                             f"{p.tolist()}")
        if w <= 0 or h <= 0:
            raise InputError(f"{where}: WIDTH and HEIGHT must be positive, got {w} {h}")
        if str(i) in names:
            raise InputError(f"{where}: CAMERA_ID {i} is given twice")
        names.append(str(i))
        cals.append(_camera(f"{base}, camera {i}", name, w, h, p))
    if not names:
        raise InputError(f"{base}: no camera line (CAMERA_ID MODEL WIDTH HEIGHT PARAMS[])")
    return CameraSet(tuple(names), tuple(cals), None, None, "colmap")


def _model_line(cal: Calibration, where: str) -> tuple[str, list[float]]:
    fx, fy, cx, cy = intrinsics(cal, where)
    cx, cy = cx + PIXEL_CENTRE, cy + PIXEL_CENTRE
    name, c = cal.model.name, np.asarray(cal.dist_coeffs, np.float64)
    names = cal.model.coeff_names
    if name == "pinhole":
        return "PINHOLE", [fx, fy, cx, cy]
    if name == "fisheye":
        return "OPENCV_FISHEYE", [fx, fy, cx, cy, *c]
    if name.startswith("opencv"):
        if c.size == 4:
            return "OPENCV", [fx, fy, cx, cy, *c]
        full = np.zeros(8)
        kept = zero_beyond(c, 8, names, where)
        full[: kept.size] = kept
        return "FULL_OPENCV", [fx, fy, cx, cy, *full]
    raise InputError(
        f"{where}: model {name!r} has no COLMAP equivalent (jaxcal writes pinhole, opencvN and "
        "fisheye as PINHOLE, OPENCV/FULL_OPENCV and OPENCV_FISHEYE)"
    )


def cameras_text(cameras: CameraSet, where: str = _WHAT) -> str:
    """The ``cameras.txt`` text of a set of cameras (:func:`write_colmap`)."""
    ids = [int(n) if n.isdigit() and int(n) > 0 else None for n in cameras.names]
    if None in ids or len(set(ids)) != len(ids):
        ids = list(range(1, len(cameras.names) + 1))
    lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(ids)}",
        "# written by jaxcal: principal points in COLMAP's convention (jaxcal's + 0.5 px)",
    ]
    for i, name, cal in zip(ids, cameras.names, cameras.calibrations, strict=True):
        w_i = f"{where}, camera {name!r}"
        model, params = _model_line(cal, w_i)
        w, h = size_of(cal, w_i)
        lines.append(" ".join([str(i), model, str(w), str(h), *(number(v, w_i) for v in params)]))
    return "\n".join(lines) + "\n"


def write_colmap(path: str | os.PathLike, cameras: CameraSet) -> None:
    """Write a COLMAP ``cameras.txt`` of ``cameras`` (ids: the names when they are distinct
    positive integers, else 1, 2, ...; principal points shifted by +0.5 px).

    Raises:
      InputError: a model COLMAP does not have (thin-prism or tilt terms, the rational
        families, ``division``), a skew, no image size.
    """
    text = cameras_text(cameras, f"{_WHAT} {Path(path)}")
    Path(path).write_text(text, encoding="utf-8")
