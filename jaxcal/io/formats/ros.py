"""ROS ``camera_info`` YAML files (read and write).

The file ``camera_calibration_parsers`` reads and writes for a ``sensor_msgs/CameraInfo``
(ROS's ``camera_info_manager``; the message's documentation for the meaning of the fields):

- ``image_width``, ``image_height``, ``camera_name``;
- ``camera_matrix`` (``K``), ``rectification_matrix`` (``R``), ``projection_matrix`` (``P``)
  and ``distortion_coefficients`` (``D``), each a mapping ``{rows, cols, data}``;
- ``distortion_model``: ``plumb_bob`` (5 coefficients, ``k1 k2 p1 p2 k3``: jaxcal's
  ``opencv5``; all zero: ``pinhole``), ``rational_polynomial`` (8: ``opencv8``; 12 or 14 read as
  ``opencv12/14``) or ``equidistant`` (4, ``k1..k4`` of ``cv2.fisheye``: ``fisheye``).

ROS uses OpenCV's pixel-centre convention. ``R`` is the rotation from the camera's frame to
the rectified frame of a stereo pair (identity for a single camera) and ``P`` the 3×4
projection matrix of the rectified view (``[K' | 0]`` for the left camera, ``[K' | K'·b]`` with
``P[0, 3] = −f'·baseline`` for the right camera of a horizontal pair), as
``cv2.stereoRectify`` gives them; a single camera's file gets ``R = I``, ``P = [K | 0]``. On
read, ``R`` and ``P`` are kept in the calibration's extras (``ros``). Parsed with PyYAML's
``safe_load``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal._errors import InputError
from jaxcal.calib.result import Calibration
from jaxcal.io.formats._common import (
    calibration,
    floats,
    intrinsics,
    load_yaml,
    numbers,
    read_text,
    size_of,
)
from jaxcal.models import model_from_name

_WHAT = "ROS camera_info"
_MODELS = {"plumb_bob": {5: "opencv5", 4: "opencv4"},
           "rational_polynomial": {8: "opencv8", 12: "opencv12", 14: "opencv14"},
           "equidistant": {4: "fisheye"}}


def _matrix(d: dict[str, Any], key: str, where: str, shape: tuple[int, int] | None) -> np.ndarray:
    m = d.get(key)
    if not isinstance(m, dict) or "data" not in m:
        raise InputError(f"{where}: {key}: expected a mapping with rows, cols and data")
    a = floats(m["data"], f"{where}: {key}.data")
    rows, cols = m.get("rows"), m.get("cols")
    if not (isinstance(rows, int) and isinstance(cols, int)) or a.size != rows * cols:
        raise InputError(f"{where}: {key}: {a.size} values for rows={rows!r} cols={cols!r}")
    if shape is not None and (rows, cols) != shape:
        raise InputError(f"{where}: {key}: expected {shape[0]}x{shape[1]}, got {rows}x{cols}")
    return a.reshape(rows, cols)


def is_camera_info(data: Any) -> bool:
    """Whether a parsed YAML document is a ROS ``camera_info`` (``camera_matrix`` a mapping)."""
    return isinstance(data, dict) and isinstance(data.get("camera_matrix"), dict)


def read_ros(path: str | os.PathLike) -> Calibration:
    """Read a ROS ``camera_info`` YAML file.

    Returns:
      The :class:`Calibration` (``extras["ros"]``: ``camera_name``, ``rectification_matrix``,
      ``projection_matrix`` when present).

    Raises:
      InputError: not YAML, not a camera_info (no ``camera_matrix`` mapping), malformed
        matrices, an unknown distortion model or a coefficient count it does not have.
    """
    where = f"{_WHAT} {Path(path)}"
    data = load_yaml(read_text(path, _WHAT), where)
    if not is_camera_info(data):
        raise InputError(f"{where}: not a ROS camera_info (expected camera_matrix: with rows, "
                         "cols, data)")
    K = _matrix(data, "camera_matrix", where, (3, 3))
    D = (_matrix(data, "distortion_coefficients", where, None).ravel()
         if "distortion_coefficients" in data else np.zeros(0))
    dist = data.get("distortion_model", "plumb_bob")
    counts = _MODELS.get(dist)
    if counts is None:
        raise InputError(f"{where}: distortion_model {dist!r} has no jaxcal equivalent (jaxcal "
                         f"reads {', '.join(_MODELS)})")
    if dist == "plumb_bob" and not np.any(D):
        name, D = "pinhole", np.zeros(0)
    elif D.size in counts:
        name = counts[D.size]
    else:
        raise InputError(f"{where}: {dist} takes {' or '.join(map(str, counts))} coefficients, "
                         f"got {D.size}")
    try:
        size = (int(data["image_width"]), int(data["image_height"]))
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{where}: expected integer image_width and image_height") from None
    ros: dict[str, Any] = {}
    if "camera_name" in data:
        ros["camera_name"] = str(data["camera_name"])
    for key, shape in (("rectification_matrix", (3, 3)), ("projection_matrix", (3, 4))):
        if key in data:
            ros[key] = _matrix(data, key, where, shape).tolist()
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise InputError(f"{where}: camera_matrix: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    intr = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]]
    return calibration(where, model_from_name(name), intr, D, size,
                       {"source_format": "ros", "ros": ros})


def _block(key: str, a: np.ndarray, where: str) -> list[str]:
    rows, cols = a.shape
    return [f"{key}:", f"  rows: {rows}", f"  cols: {cols}", f"  data: {numbers(a, where)}"]


def camera_info_text(
    cal: Calibration, camera_name: str, R: Any = None, P: Any = None, where: str = _WHAT
) -> str:
    """The ``camera_info`` YAML text of a calibration (:func:`write_ros`)."""
    name, c = cal.model.name, np.asarray(cal.dist_coeffs, np.float64)
    if name == "pinhole":
        dist, c = "plumb_bob", np.zeros(5)
    elif name in ("opencv4", "opencv5"):
        dist, c = "plumb_bob", np.concatenate([c, np.zeros(5 - c.size)])
    elif name in ("opencv8", "opencv12", "opencv14"):
        dist = "rational_polynomial"
    elif name == "fisheye":
        dist = "equidistant"
    else:
        raise InputError(f"{where}: model {name!r} has no ROS equivalent (ROS has plumb_bob, "
                         "rational_polynomial and equidistant)")
    intrinsics(cal, where)  # ROS's image_geometry assumes no skew
    w, h = size_of(cal, where)
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", camera_name):
        raise InputError(f"{where}: camera_name {camera_name!r}: letters, digits, _ . - only")
    K = np.asarray(cal.K, np.float64)
    R = np.eye(3) if R is None else np.asarray(R, np.float64).reshape(3, 3)
    P = np.hstack([K, np.zeros((3, 1))]) if P is None else np.asarray(P, np.float64).reshape(3, 4)
    out = [f"image_width: {w}", f"image_height: {h}", f"camera_name: {camera_name}"]
    out += _block("camera_matrix", K, where)
    out.append(f"distortion_model: {dist}")
    out += _block("distortion_coefficients", c[None, :], where)
    out += _block("rectification_matrix", R, where)
    out += _block("projection_matrix", P, where)
    return "\n".join(out) + "\n"


def write_ros(
    path: str | os.PathLike,
    cal: Calibration,
    camera_name: str | None = None,
    R: Any = None,
    P: Any = None,
) -> None:
    """Write a ROS ``camera_info`` YAML file.

    Args:
      path: the file.
      cal: a ``pinhole`` (written as ``plumb_bob`` with zeros), ``opencv4/5`` (``plumb_bob``,
        five coefficients), ``opencv8/12/14`` (``rational_polynomial``) or ``fisheye``
        (``equidistant``) calibration without skew, with its image size.
      camera_name: default the file's stem.
      R, P: the rectification (3, 3) and projection (3, 4) matrices of a stereo pair
        (:func:`jaxcal.rig.stereo.rectify_pair`); default ``I`` and ``[K | 0]``.

    Raises:
      InputError: another model, a skew, no image size.
    """
    where = f"{_WHAT} {Path(path)}"
    text = camera_info_text(cal, camera_name or Path(path).stem, R, P, where)
    Path(path).write_text(text, encoding="utf-8")
