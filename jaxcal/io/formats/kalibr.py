"""Kalibr's camera-chain files ``camchain.yaml`` (read and write).

The format of Kalibr's ``kalibr_calibrate_cameras`` results (Furgale, Rehder & Siegwart (2013)
"Unified temporal and spatial calibration for multi-sensor systems"; Kalibr's wiki, "Yaml
formats"): one mapping ``camN`` per camera, ``N = 0, 1, ...``, with

- ``camera_model: pinhole`` and ``intrinsics: [fu, fv, pu, pv]`` (pixels);
- ``distortion_model``: ``radtan`` (``k1 k2 p1 p2``, OpenCV's radial-tangential model with
  four coefficients: jaxcal's ``opencv4``), ``equidistant`` (``k1..k4``, the model of
  ``cv2.fisheye``: jaxcal's ``fisheye``) or ``none`` (``pinhole``); ``distortion_coeffs``;
- ``resolution: [width, height]``;
- ``T_cn_cnm1`` (cameras 1 …): the 4×4 transform from camera N−1 to camera N,
  ``p_cN = T_cn_cnm1 @ p_cN−1``, chained here into ``T_cam_ref`` with the reference frame camera
  0's: ``T_c0_ref = I``, ``T_cN_ref = T_cn_cnm1 @ T_cN−1_ref``;
- ``cam_overlaps`` (the cameras that share views), ``rostopic``; IMU fields (``T_cam_imu``,
  ``timeshift_cam_imu``) are kept in the calibration's extras on read and not written.

Kalibr uses OpenCV's pixel-centre convention, so no shift is applied. Lengths are in the unit
of the calibration target (metres for Kalibr's targets). Other camera models (``omni``,
``ds``, ``eucm``) and distortion models (``fov``) are refused by name. The file is parsed with
PyYAML's ``safe_load`` and written by this module (PyYAML reads it back bit-exact).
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
    CameraSet,
    calibration,
    extrinsics_extra,
    floats,
    image_size,
    intrinsics,
    invert,
    load_yaml,
    numbers,
    read_text,
    rigid,
    size_of,
    zero_beyond,
)
from jaxcal.models import model_from_name

_WHAT = "Kalibr camchain"
_CAM = re.compile(r"^cam(\d+)$")
_DISTORTIONS = {"radtan": "opencv4", "radial-tangential": "opencv4", "equidistant": "fisheye",
                "equi": "fisheye", "none": "pinhole"}
_KEPT = ("rostopic", "cam_overlaps", "T_cam_imu", "timeshift_cam_imu")


def _camera(where: str, d: Any) -> Calibration:
    if not isinstance(d, dict):
        raise InputError(f"{where}: expected a mapping of camera fields")
    for key in ("camera_model", "intrinsics", "distortion_model", "resolution"):
        if key not in d:
            raise InputError(f"{where}: missing the field {key!r}")
    if d["camera_model"] != "pinhole":
        raise InputError(
            f"{where}: camera_model {d['camera_model']!r} has no jaxcal equivalent (jaxcal "
            "reads the pinhole camera model)"
        )
    dist = d["distortion_model"]
    if dist not in _DISTORTIONS:
        raise InputError(
            f"{where}: distortion_model {dist!r} has no jaxcal equivalent (jaxcal reads "
            "radtan, equidistant and none)"
        )
    model = model_from_name(_DISTORTIONS[dist])
    coeffs = d.get("distortion_coeffs") or []
    coeffs = floats(coeffs, f"{where}: distortion_coeffs", model.n_coeffs)
    v = floats(d["intrinsics"], f"{where}: intrinsics", 4)
    size = image_size(d["resolution"], f"{where}: resolution")
    kept = {k: d[k] for k in _KEPT if k in d}
    return calibration(where, model, v, coeffs, size,
                       {"source_format": "kalibr", **({"kalibr": kept} if kept else {})})


def read_kalibr(path: str | os.PathLike) -> CameraSet:
    """Read a Kalibr ``camchain.yaml``: every camera, and ``T_cam_ref`` chained from
    ``T_cn_cnm1`` (camera 0's frame the reference; None when a camera lacks ``T_cn_cnm1``).

    Raises:
      InputError: not YAML, no ``cam0``, a gap in the numbering, a missing field or a model
        jaxcal does not have, named with the file and camera.
    """
    base = f"{_WHAT} {Path(path)}"
    data = load_yaml(read_text(path, _WHAT), base)
    if not isinstance(data, dict) or "cam0" not in data:
        raise InputError(f"{base}: not a Kalibr camchain (expected cam0:, cam1:, ... at the top)")
    idx = sorted(int(m.group(1)) for k in data if (m := _CAM.match(str(k))))
    if idx != list(range(len(idx))):
        raise InputError(f"{base}: cameras {[f'cam{i}' for i in idx]}: expected cam0 … camN "
                         "without gaps")
    names = tuple(f"cam{i}" for i in idx)
    cals, T, chain = [], [np.eye(4)], True
    for i, name in enumerate(names):
        where = f"{base}, {name}"
        cals.append(_camera(where, data[name]))
        if i == 0:
            continue
        if "T_cn_cnm1" not in data[name]:
            chain = False
            continue
        step = rigid(data[name]["T_cn_cnm1"], f"{where}: T_cn_cnm1")
        T.append(step @ T[-1])
    T_cam_ref = np.stack(T) if chain else None
    if T_cam_ref is not None:
        cals = [c if i == 0 else _with_pose(c, T_cam_ref[i]) for i, c in enumerate(cals)]
    overlaps = tuple(tuple(int(j) for j in (data[n].get("cam_overlaps") or [])) for n in names)
    return CameraSet(names, tuple(cals), T_cam_ref, overlaps, "kalibr")


def _with_pose(cal: Calibration, T: np.ndarray) -> Calibration:
    import dataclasses

    return dataclasses.replace(cal, extras={**cal.extras, **extrinsics_extra(T)})


def _distortion(cal: Calibration, where: str) -> tuple[str, np.ndarray]:
    name, c = cal.model.name, np.asarray(cal.dist_coeffs, np.float64)
    if name == "pinhole":
        return "none", np.zeros(0)
    if name == "fisheye":
        return "equidistant", c
    if name.startswith("opencv"):
        return "radtan", zero_beyond(c, 4, cal.model.coeff_names, where)
    raise InputError(
        f"{where}: model {name!r} has no Kalibr equivalent (Kalibr's pinhole camera has the "
        "radtan = opencv4, equidistant = fisheye and none = pinhole distortion models)"
    )


def camchain_text(cameras: CameraSet, where: str = _WHAT) -> str:
    """The ``camchain.yaml`` text of a set of cameras (:func:`write_kalibr`)."""
    lines = []
    T = cameras.T_cam_ref
    C = len(cameras.names)
    for i, cal in enumerate(cameras.calibrations):
        w_i = f"{where}, camera {cameras.names[i]!r}"
        fx, fy, cx, cy = intrinsics(cal, w_i)
        dist, coeffs = _distortion(cal, w_i)
        w, h = size_of(cal, w_i)
        overlaps = (cameras.overlaps[i] if cameras.overlaps is not None
                    else tuple(j for j in range(C) if j != i))
        topic = (cal.extras.get("kalibr") or {}).get("rostopic", f"/{cameras.names[i]}/image_raw")
        lines.append(f"cam{i}:")
        if i > 0 and T is not None:
            step = T[i] @ invert(T[i - 1])
            lines.append("  T_cn_cnm1:")
            lines += [f"  - {numbers(row, w_i)}" for row in step]
        lines += [
            f"  cam_overlaps: [{', '.join(str(int(j)) for j in overlaps)}]",
            "  camera_model: pinhole",
            f"  distortion_coeffs: {numbers(coeffs, w_i)}",
            f"  distortion_model: {dist}",
            f"  intrinsics: {numbers([fx, fy, cx, cy], w_i)}",
            f"  resolution: [{w}, {h}]",
            f"  rostopic: {_topic(topic)}",
        ]
    return "\n".join(lines) + "\n"


def _topic(topic: Any) -> str:
    t = str(topic)
    if not re.fullmatch(r"[A-Za-z0-9_/~.-]+", t):
        raise InputError(f"Kalibr camchain: rostopic {t!r}: not a ROS topic name")
    return t


def write_kalibr(path: str | os.PathLike, cameras: CameraSet) -> None:
    """Write a Kalibr ``camchain.yaml`` of ``cameras`` (camera ``i`` as ``cam{i}``).

    ``T_cn_cnm1 = T_cam_ref[n] @ inv(T_cam_ref[n-1])`` for n ≥ 1 (none when
    ``cameras.T_cam_ref`` is None); ``cam_overlaps`` from ``cameras.overlaps`` (every other
    camera when unknown); ``rostopic`` as read, else ``/<name>/image_raw``.

    Raises:
      InputError: a model other than ``pinhole``, ``opencv4`` (``opencv5/8/...`` only with
        zero coefficients past ``p2``) or ``fisheye``, a skew, no image size.
    """
    text = camchain_text(cameras, f"{_WHAT} {Path(path)}")
    Path(path).write_text(text, encoding="utf-8")
