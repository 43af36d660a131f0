"""Calibration files: ``calibration.json`` (jaxcal's own) and OpenCV ``FileStorage`` YAML.

``calibration.json`` is :meth:`jaxcal.calib.result.Calibration.to_dict` written as strict JSON
(non-finite numbers become ``null``). The YAML file is what ``cv2.FileStorage`` reads, with
``camera_matrix`` and ``distortion_coefficients`` as ``!!opencv-matrix`` nodes and
``image_width``, ``image_height`` (the layout of OpenCV's ``calibration.cpp`` sample). The YAML
text is written here, so writing needs no OpenCV; reading uses ``cv2.FileStorage`` when OpenCV
is installed and a small parser of that layout otherwise. Nothing is ever unpickled or
evaluated. See ``docs/file_formats.md``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal._errors import InputError
from jaxcal.calib.result import Calibration, camera_from_fields
from jaxcal.io._json import dumps, read_json_file, to_json_value
from jaxcal.io.detect import import_cv2
from jaxcal.models import MODEL_NAMES, Camera, LensModel, OpenCV, model_from_config, model_from_name

_ROS_MODEL_NAMES = {"plumb_bob": None, "rational_polynomial": "opencv8", "equidistant": "fisheye"}
_OPENCV_BY_COUNT = {0: "pinhole"} | {n: f"opencv{n}" for n in OpenCV.SIZES}


# ----------------------------------------------------------------------------- JSON


def write_calibration_json(path: str | os.PathLike, calibration: Calibration) -> None:
    """Write ``calibration.to_dict()`` to ``path`` as strict JSON (``docs/file_formats.md``)."""
    text = dumps(to_json_value(calibration.to_dict())) + "\n"
    Path(path).write_text(text, encoding="utf-8")


def _load_json(p: Path) -> dict[str, Any]:
    data = read_json_file(p, f"calibration file {p}")
    if not isinstance(data, dict):
        raise InputError(f"calibration file {p}: expected a JSON object at the top level")
    return data


def read_calibration_json(path: str | os.PathLike) -> tuple[dict[str, Any], Camera]:
    """Read a ``calibration.json`` as written: the parsed dict and its camera.

    Raises:
      InputError: unreadable file, not JSON, or missing/invalid fields (named).
    """
    p = Path(path)
    data = _load_json(p)
    return data, Calibration.from_dict(data, f"calibration file {p}").camera


def read_calibration(
    path: str | os.PathLike, format: str | None = None, camera: int | str | None = None
) -> Calibration:
    """Read a calibration file into a :class:`jaxcal.calib.Calibration`.

    The format is ``format`` (``jaxcal``, ``opencv``, ``ros``, ``mrcal``, ``kalibr``,
    ``colmap``) or follows from the file (:func:`jaxcal.io.formats.detect_format`):
    ``.yaml``/``.yml`` starting with ``%YAML`` and ``.xml``: OpenCV ``FileStorage``
    (:func:`read_opencv_yaml`): camera and image size only (``image_size`` is (0, 0) when the
    file has no ``image_width`` / ``image_height``; no views, NaN statistics); other YAML:
    a Kalibr ``camchain`` (``cam0:``) or a ROS ``camera_info``; ``.cameramodel``: mrcal;
    ``.txt``: COLMAP ``cameras.txt``; anything else: jaxcal's ``calibration.json``
    (:meth:`Calibration.from_dict`: parameters, covariance, poses, fit configuration) or one
    camera of a ``rig.json``. ``camera`` (name or index) picks one camera of a file that holds
    several (:mod:`jaxcal.io.formats`, ``docs/file_formats.md``).

    Raises:
      InputError: unreadable or malformed file, named with the format expected and where it
        broke; several cameras and no ``camera``.
    """
    from jaxcal.io.formats import dispatch

    p = Path(path)
    if dispatch.detect_format(p, format) != "opencv":
        return dispatch.read_calibration(p, format, camera)
    fields, camera = read_opencv_yaml(p)
    if camera is None:
        raise InputError(f"OpenCV YAML {p}: no camera_matrix")
    try:
        size = (int(fields["image_width"]), int(fields["image_height"]))
    except (KeyError, TypeError, ValueError):
        size = (0, 0)
    data = {
        "model": camera.model.name,
        "model_config": dataclasses.asdict(camera.model),
        "image_size": list(size),
        "camera_matrix": np.asarray(camera.K).tolist(),
        "dist_coeffs": np.asarray(camera.coeffs).tolist(),
        "status": str(fields.get("status", "unknown")),
    }
    if "avg_reprojection_error" in fields:
        data["rms_px"] = float(fields["avg_reprojection_error"])
    return Calibration.from_dict(data, f"OpenCV YAML {p}")


def write_calibration(
    path: str | os.PathLike, calibration: Calibration, format: str | None = None
) -> None:
    """Write ``calibration`` in ``format`` or the format of the name
    (:func:`jaxcal.io.formats.detect_format`): ``.yaml``/``.yml`` OpenCV ``FileStorage``
    (:func:`write_opencv_yaml`; Kalibr for a ``camchain*`` name, ROS for a ``*camera_info*``
    name), ``.cameramodel`` mrcal, ``.txt`` COLMAP, anything else ``calibration.json``.

    Raises:
      InputError: a model, skew or missing image size the format cannot hold (nothing
        written), or ``.xml`` (jaxcal writes OpenCV's YAML form only).
    """
    from jaxcal.io.formats import dispatch

    fmt = dispatch.detect_format(path, format, writing=True)
    if fmt == "opencv":
        if Path(path).suffix.lower() == ".xml":
            raise InputError(f"{path}: jaxcal writes OpenCV FileStorage as YAML, not XML")
        write_opencv_yaml(path, calibration)
    elif fmt == "jaxcal":
        write_calibration_json(path, calibration)
    else:
        dispatch.write_calibration(path, calibration, fmt)


# ----------------------------------------------------------------------------- YAML writing


def _num(x: float) -> str:
    x = float(x)
    if not math.isfinite(x):
        raise InputError(f"OpenCV YAML: cannot write the non-finite value {x}")
    return repr(x)


def _matrix(name: str, a: np.ndarray) -> str:
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    rows, cols = a.shape
    values = [_num(v) for v in a.ravel()]
    lines = [", ".join(values[i : i + 4]) for i in range(0, len(values), 4)]
    data = ",\n       ".join(lines)
    header = f"{name}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d"
    return f"{header}\n   data: [ {data} ]"


def _string(s: str) -> str:
    if '"' in s or "\n" in s:
        raise InputError(f"OpenCV YAML: cannot write the string {s!r}")
    return f'"{s}"'


def write_opencv_yaml(path: str | os.PathLike, calibration: Calibration) -> None:
    """Write ``calibration`` as an OpenCV ``FileStorage`` YAML file (no OpenCV needed).

    Fields: ``image_width``, ``image_height`` (ints), ``camera_matrix`` (3×3) and
    ``distortion_coefficients`` (1×n, the model's order: OpenCV's for OpenCV models,
    ``cv2.fisheye``'s k1..k4 for ``fisheye``; five zeros for ``pinhole``) as ``!!opencv-matrix``
    with ``dt: d``; ``distortion_model`` (jaxcal model name), ``distortion_names``,
    ``avg_reprojection_error`` (RMS, px), ``nframes``, ``n_points``, ``status``; and
    ``num_degree``/``den_degree`` for the rational and polynomial families.
    """
    cal, model = calibration, calibration.model
    coeffs = np.asarray(cal.dist_coeffs, dtype=np.float64)
    if model.n_coeffs == 0:  # pinhole: OpenCV's zero 5-vector means "no distortion"
        coeffs = np.zeros(5)
    W, H = (int(v) for v in cal.image_size)
    out = ["%YAML:1.0", "---"]
    if not model.name.startswith(("opencv", "pinhole", "fisheye")):
        out.append(
            f"# distortion_coefficients are jaxcal's {model.name} coefficients "
            f"({' '.join(model.coeff_names)}); OpenCV's functions do not implement this model."
        )
    elif model.name == "fisheye":
        out.append("# fisheye model: use distortion_coefficients with cv2.fisheye functions.")
    out += [
        f"image_width: {W}",
        f"image_height: {H}",
        f"distortion_model: {_string(model.name)}",
        f"distortion_names: {_string(' '.join(model.coeff_names))}",
    ]
    if getattr(model, "num_degree", None) is not None:
        out += [f"num_degree: {int(model.num_degree)}", f"den_degree: {int(model.den_degree)}"]
    out += [
        _matrix("camera_matrix", np.asarray(cal.K)),
        _matrix("distortion_coefficients", coeffs[None, :]),
        # a calibration read from another tool's file has no RMS: the field is left out
        *([f"avg_reprojection_error: {_num(cal.rms_px)}"] if math.isfinite(cal.rms_px) else []),
        f"nframes: {len(cal.view_names)}",
        f"n_points: {int(cal.n_points)}",
        f"status: {_string(str(cal.status))}",
    ]
    Path(path).write_text("\n".join(out) + "\n", encoding="utf-8")


# ----------------------------------------------------------------------------- YAML reading

# the ``dt`` codes of cv::FileStorage (u8, s8, u16, s16, s32, f32, f64)
_DT = dict(u=np.uint8, c=np.int8, w=np.uint16, s=np.int16, i=np.int32, f=np.float32, d=np.float64)
_INT_RE = re.compile(r"^[+-]?\d+$")
_FLOAT_RE = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")
_SPECIAL = {".nan": math.nan, ".inf": math.inf, "-.inf": -math.inf, "+.inf": math.inf}


def _scalar(token: str) -> Any:
    t = token.strip()
    if len(t) >= 2 and t[0] == t[-1] and t[0] in "\"'":
        return t[1:-1]
    if _INT_RE.match(t):
        return int(t)
    if _FLOAT_RE.match(t):
        return float(t)
    if t.lower() in _SPECIAL:
        return _SPECIAL[t.lower()]
    return t


def _value(where: str, text: str, lines: list[str], i: int) -> tuple[Any, int]:
    """The scalar or ``[ ... ]`` list ``text`` (a list may continue over ``lines[i:]``), and the
    index of the line after it."""
    if not text.startswith("["):
        return _scalar(text), i
    while "]" not in text:
        if i >= len(lines):
            raise InputError(f"{where}: unterminated [ ... ] list")
        text += " " + lines[i].strip()
        i += 1
    if not text.endswith("]"):
        raise InputError(f"{where}: expected a [ ... ] list, got {text[:60]!r}")
    inner = text[1:-1].strip()
    return ([_scalar(t) for t in inner.split(",")] if inner else []), i


def _parse_matrix(where: str, fields: dict[str, Any]) -> np.ndarray:
    for key in ("rows", "cols", "dt", "data"):
        if key not in fields:
            raise InputError(f"{where}: !!opencv-matrix without {key!r}")
    rows, cols, dt, data = fields["rows"], fields["cols"], str(fields["dt"]), fields["data"]
    if not (isinstance(rows, int) and isinstance(cols, int)) or dt not in _DT:
        raise InputError(
            f"{where}: bad !!opencv-matrix header rows={rows!r} cols={cols!r} dt={dt!r}"
        )
    if not isinstance(data, list) or not all(isinstance(v, (int, float)) for v in data):
        raise InputError(f"{where}: !!opencv-matrix data must be a list of numbers")
    if len(data) != rows * cols:
        raise InputError(f"{where}: !!opencv-matrix has {len(data)} values, expected {rows}x{cols}")
    a = np.asarray(data, dtype=np.float64).astype(_DT[dt])
    return a.reshape(rows, cols).astype(np.float64)


def parse_opencv_yaml(text: str, where: str = "<text>") -> dict[str, Any]:
    """Parse the top level of an OpenCV ``FileStorage`` YAML text (without OpenCV).

    Supports what calibration files hold: scalars (int, float, strings), ``[ ... ]`` lists of
    scalars and ``!!opencv-matrix`` nodes (returned as float64 arrays of shape (rows, cols)).

    Raises:
      InputError: anything else (nested mappings, malformed lines), naming the line.
    """
    lines = text.splitlines()
    if not lines or not lines[0].startswith("%YAML"):
        raise InputError(f"{where}: not an OpenCV YAML file (the first line must be %YAML:1.0)")
    out: dict[str, Any] = {}
    i = 1
    while i < len(lines):
        line = lines[i].rstrip()
        i += 1
        if not line.strip() or line.strip() == "---" or line.lstrip().startswith("#"):
            continue
        loc = f"{where}, line {i}"
        if line[0].isspace() or ":" not in line:
            raise InputError(f"{loc}: unexpected line {line.strip()[:60]!r}")
        key, _, value = line.partition(":")
        key, value = key.strip(), value.strip()
        if value == "!!opencv-matrix":
            fields: dict[str, Any] = {}
            while i < len(lines) and lines[i][:1].isspace() and lines[i].strip():
                sub = lines[i].strip()
                i += 1
                k, _, v = sub.partition(":")
                fields[k.strip()], i = _value(loc, v.strip(), lines, i)
            out[key] = _parse_matrix(f"{loc} ({key})", fields)
        elif value == "" or value.startswith(("{", "!!")):
            raise InputError(f"{loc}: {key!r}: nested or tagged values are not supported")
        else:
            out[key], i = _value(loc, value, lines, i)
    return out


def _read_with_cv2(cv2, p: Path) -> dict[str, Any]:
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # cv2 5 wraps its parse error in SystemError
        detail = " ".join(str(exc.__cause__ or exc).split())[:200]
        raise InputError(f"OpenCV YAML {p}: OpenCV cannot parse it ({detail})") from None
    if not fs.isOpened():
        raise InputError(f"OpenCV YAML {p}: OpenCV cannot open it")
    try:
        out: dict[str, Any] = {}
        for key in fs.root().keys():
            node = fs.getNode(key)
            if node.isMap():
                m = node.mat()
                if m is None:
                    raise InputError(f"OpenCV YAML {p}: {key!r}: nested mappings are not supported")
                out[key] = np.asarray(m, dtype=np.float64).reshape(m.shape[0], -1)
            elif node.isSeq():
                out[key] = [_node_scalar(node.at(j)) for j in range(node.size())]
            else:
                out[key] = _node_scalar(node)
        return out
    finally:
        fs.release()


def _node_scalar(node) -> Any:
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return float(node.real())
    if node.isString():
        return node.string()
    return None


def read_opencv_yaml(
    path: str | os.PathLike, *, use_cv2: bool | None = None
) -> tuple[dict[str, Any], Camera | None]:
    """Read an OpenCV ``FileStorage`` YAML calibration file.

    Args:
      path: the file.
      use_cv2: parse with ``cv2.FileStorage`` (True), with jaxcal's parser (False), or with
        OpenCV when it is installed (None).

    Returns:
      The top-level fields (matrices as float64 arrays (rows, cols), scalars, strings) and the
      :class:`Camera` of ``camera_matrix`` and ``distortion_coefficients`` (None when the file
      has no ``camera_matrix``). The model comes from ``distortion_model`` when it is a jaxcal
      name (or a ROS one: ``plumb_bob``, ``rational_polynomial``, ``equidistant``), otherwise
      from the number of coefficients (0 pinhole, 4/5/8/12/14 ``opencvN``).

    Raises:
      InputError: unreadable or malformed file, or fields that make no camera.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"OpenCV YAML {p}: no such file")
    cv2 = None if use_cv2 is False else import_cv2(required=bool(use_cv2))
    if cv2 is not None:
        fields = _read_with_cv2(cv2, p)
    else:
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"OpenCV YAML {p}: cannot be read ({exc})") from None
        fields = parse_opencv_yaml(text, f"OpenCV YAML {p}")
    if "camera_matrix" not in fields:
        return fields, None
    where = f"OpenCV YAML {p}"
    d = fields.get("distortion_coefficients")
    d = np.zeros(0) if d is None else np.asarray(d, dtype=np.float64).ravel()
    model = _yaml_model(where, fields, d.size)
    return fields, camera_from_fields(where, model, fields["camera_matrix"], d)


def _yaml_model(where: str, fields: dict[str, Any], n: int) -> LensModel:
    name = fields.get("distortion_model")
    if isinstance(name, str) and name in _ROS_MODEL_NAMES:
        name = _ROS_MODEL_NAMES[name]
    if isinstance(name, str) and name.strip().lower() in MODEL_NAMES:
        try:
            return model_from_config(name, fields)
        except InputError as exc:
            raise InputError(f"{where}: distortion_model: {exc}") from None
    if n not in _OPENCV_BY_COUNT:
        raise InputError(
            f"{where}: cannot tell the model of {n} distortion coefficients "
            "(expected 0, 4, 5, 8, 12 or 14, or a distortion_model field)"
        )
    return model_from_name(_OPENCV_BY_COUNT[n])
