"""What the interchange formats share: the set of cameras a file holds, numbers written so that
they read back bit-exact, poses as rotation vectors, and the checks a writer makes.

Conventions (``docs/conventions.md``, ``docs/file_formats.md``): pixels in OpenCV's
pixel-centre convention (the centre of the top-left pixel is ``(0, 0)``), ``T_a_b`` maps points
in frame b to frame a, ``T_cam_ref`` is a camera's pose in the reference frame of its rig.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal._errors import InputError
from jaxcal.calib.result import Calibration
from jaxcal.geometry import so3
from jaxcal.models import LensModel


@dataclasses.dataclass(frozen=True)
class CameraSet:
    """The cameras of one interchange file (or of the files of one rig).

    Attributes:
      names: C camera names (``cam0`` … for Kalibr, the ``CAMERA_ID`` for COLMAP, the file
        stem for a single-camera file).
      calibrations: C :class:`jaxcal.calib.Calibration` (camera and image size; no views).
      T_cam_ref: (C, 4, 4) ``p_cam = T_cam_ref @ p_ref`` (the file's length unit), or None when
        the format holds no extrinsics (COLMAP ``cameras.txt``, a ROS or OpenCV file).
      overlaps: C tuples of the indices of the cameras each one shares views with (Kalibr's
        ``cam_overlaps``), or None when unknown.
      format: the format it was read from (``docs/file_formats.md`` names).
    """

    names: tuple[str, ...]
    calibrations: tuple[Calibration, ...]
    T_cam_ref: np.ndarray | None = None
    overlaps: tuple[tuple[int, ...], ...] | None = None
    format: str = ""

    def __post_init__(self) -> None:
        if len(self.names) != len(self.calibrations) or not self.names:
            raise InputError(
                f"camera set: {len(self.names)} names for {len(self.calibrations)} cameras"
            )
        if self.T_cam_ref is not None and np.shape(self.T_cam_ref) != (len(self.names), 4, 4):
            raise InputError(
                f"camera set: T_cam_ref of shape {np.shape(self.T_cam_ref)} for "
                f"{len(self.names)} cameras (expected ({len(self.names)}, 4, 4))"
            )

    @classmethod
    def from_rig(cls, rig: Any) -> CameraSet:
        """The cameras of a :class:`jaxcal.rig.RigCalibration` (its names, calibrations and
        ``T_cam_ref``; ``overlaps``: the cameras that saw a frame in common)."""
        seen = np.asarray(rig.seen, bool)
        overlaps = None
        if seen.ndim == 2 and seen.shape[1] > 0:
            shared = (seen.astype(int) @ seen.T.astype(int)) > 0
            overlaps = tuple(tuple(j for j in range(len(shared)) if j != i and shared[i, j])
                             for i in range(len(shared)))
        return cls(tuple(rig.camera_names), tuple(rig.cameras),
                   np.asarray(rig.T_cam_ref, np.float64), overlaps, "jaxcal")

    def select(self, camera: int | str | None, where: str) -> tuple[int, Calibration]:
        """``(index, calibration)`` of the camera given by name or index, or of the only one.

        Raises:
          InputError: several cameras and none chosen, or no such camera (listing them).
        """
        listed = ", ".join(self.names)
        if camera is None:
            if len(self.names) > 1:
                raise InputError(
                    f"{where}: holds {len(self.names)} cameras ({listed}); choose one by name "
                    "or index (jaxcal convert and diagnose: --camera)"
                )
            return 0, self.calibrations[0]
        key = str(camera)
        if key in self.names:
            k = self.names.index(key)
        elif key.lstrip("-").isdigit() and 0 <= int(key) < len(self.names):
            k = int(key)
        else:
            raise InputError(f"{where}: no camera {camera!r} (it holds {listed})")
        return k, self.calibrations[k]


# ----------------------------------------------------------------------------- numbers


def number(x: Any, where: str) -> str:
    """``x`` as text that reads back bit-exact in Python, JSON and YAML 1.1 (PyYAML).

    Python's ``repr`` (the shortest round-trip form), with ``.0`` put into an exponent form
    without a point (``1e-05`` → ``1.0e-05``): YAML 1.1 reads ``1e-05`` as a string.

    Raises:
      InputError: a non-finite value (``where`` names the field).
    """
    v = float(x)
    if not math.isfinite(v):
        raise InputError(f"{where}: cannot write the non-finite value {v}")
    text = repr(v)
    mantissa, e, exponent = text.partition("e")
    if e and "." not in mantissa:
        text = f"{mantissa}.0e{exponent}"
    return text


def numbers(values: Any, where: str) -> str:
    """``[a, b, ...]`` with :func:`number` (a flow list in YAML, a list in Python)."""
    return "[" + ", ".join(number(v, where) for v in np.asarray(values, np.float64).ravel()) + "]"


def floats(value: Any, where: str, n: int | None = None) -> np.ndarray:
    """A list of numbers as float64 (numbers written as strings such as ``"1e-05"`` included).

    Raises:
      InputError: not a list of numbers, or not ``n`` of them.
    """
    if isinstance(value, (str, bytes, dict)) or value is None:
        raise InputError(f"{where}: expected a list of numbers, got {value!r:.60}")
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected a list of numbers, got {value!r:.60}") from None
    if n is not None and a.size != n:
        raise InputError(f"{where}: expected {n} numbers, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}: expected finite numbers, got {a.ravel().tolist()}")
    return a


def image_size(value: Any, where: str) -> tuple[int, int]:
    """``(width, height)`` of a two-element list of positive integers."""
    a = floats(value, where, 2)
    if not np.all(a == np.round(a)) or np.any(a <= 0):
        raise InputError(f"{where}: expected [width, height], positive integers, got {value!r}")
    return int(a[0]), int(a[1])


def read_text(path: str | os.PathLike, what: str) -> str:
    """The text of a file, or an InputError naming it and ``what`` it should be."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} {p}: no such file")
    try:
        return p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{what} {p}: cannot be read ({exc})") from None


def load_yaml(text: str, where: str) -> Any:
    """``yaml.safe_load`` of a text, its errors as an InputError naming the line."""
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f"line {mark.line + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise InputError(f"{where}: not valid YAML ({line}{problem})") from None


# ----------------------------------------------------------------------------- calibrations


def calibration(
    where: str,
    model: LensModel,
    intrinsics: Any,
    coeffs: Any,
    size: tuple[int, int],
    extras: dict[str, Any] | None = None,
) -> Calibration:
    """A :class:`Calibration` of a camera read from a file: ``intrinsics`` ``fx fy cx cy
    [skew]`` (pixels, OpenCV's pixel-centre convention), the model's coefficients and the image
    size; no views, NaN statistics, status ``"unknown"`` (:meth:`Calibration.from_dict`)."""
    v = floats(intrinsics, f"{where}: intrinsics")
    if v.size not in (4, 5):
        raise InputError(f"{where}: intrinsics: expected fx fy cx cy [skew], got {v.size} values")
    fx, fy, cx, cy = v[:4]
    s = v[4] if v.size == 5 else 0.0
    d = {
        "model": model.name,
        "model_config": dataclasses.asdict(model),
        "image_size": [int(size[0]), int(size[1])],
        "camera_matrix": [[fx, s, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]],
        "dist_coeffs": floats(coeffs, f"{where}: distortion").tolist(),
        "status": "unknown",
        **(extras or {}),
    }
    return Calibration.from_dict(d, where)


def intrinsics(cal: Calibration, where: str) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` of a calibration, refusing a skew the format cannot hold."""
    fx, fy, cx, cy, s = (float(v) for v in np.asarray(cal.camera.intrinsics))
    if s != 0.0:
        raise InputError(f"{where}: skew {s} px: the format has no skew parameter")
    return fx, fy, cx, cy


def size_of(cal: Calibration, where: str) -> tuple[int, int]:
    """The image size, refusing an unknown (0, 0) one the format must state."""
    w, h = (int(v) for v in cal.image_size)
    if w <= 0 or h <= 0:
        raise InputError(f"{where}: the image size is unknown ({w}x{h}); the format needs it")
    return w, h


def zero_beyond(coeffs: np.ndarray, n: int, names: tuple[str, ...], where: str) -> np.ndarray:
    """The first ``n`` coefficients, refusing non-zero ones past them (a format that has
    fewer coefficients than the model writes the model only when they are zero)."""
    extra = {names[i]: float(coeffs[i]) for i in range(n, coeffs.size) if coeffs[i] != 0.0}
    if extra:
        raise InputError(
            f"{where}: the format holds {n} coefficients ({' '.join(names[:n])}); "
            f"the non-zero {extra} cannot be written"
        )
    return coeffs[:n]


# ----------------------------------------------------------------------------- poses


def pose_from_rt(rt: Any, where: str) -> np.ndarray:
    """(4, 4) ``T`` of an ``rt`` 6-vector: rotation vector (radians, Rodrigues) then
    translation, ``p' = R(r) p + t`` (mrcal's and OpenCV's rvec/tvec)."""
    v = floats(rt, where, 6)
    T = np.eye(4)
    T[:3, :3] = np.asarray(so3.exp(v[:3]))
    T[:3, 3] = v[3:]
    return T


def rt_from_pose(T: Any, where: str) -> np.ndarray:
    """The ``rt`` 6-vector of a (4, 4) rigid transform (inverse of :func:`pose_from_rt`)."""
    T = rigid(T, where)
    return np.concatenate([np.asarray(so3.log(T[:3, :3])), T[:3, 3]])


def rigid(T: Any, where: str, tol: float = 1e-6) -> np.ndarray:
    """A (4, 4) rigid transform (rotation orthonormal to ``tol``, last row ``0 0 0 1``)."""
    a = floats(T, where)
    if a.size != 16:
        raise InputError(f"{where}: expected a 4x4 matrix, got {a.size} numbers")
    a = a.reshape(4, 4)
    R = a[:3, :3]
    if (
        np.max(np.abs(R @ R.T - np.eye(3))) > tol
        or abs(np.linalg.det(R) - 1.0) > tol
        or not np.array_equal(a[3], [0.0, 0.0, 0.0, 1.0])
    ):
        raise InputError(f"{where}: not a rigid transform (rotation and last row 0 0 0 1)")
    return a


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def extrinsics_extra(T: np.ndarray | None) -> dict[str, Any]:
    """``{"T_cam_ref": T}`` for a camera read alone from a file with extrinsics (kept in the
    calibration's extras, so that writing it to such a format again keeps its pose)."""
    if T is None or np.array_equal(T, np.eye(4)):
        return {}
    return {"T_cam_ref": np.asarray(T, np.float64).tolist()}


def extrinsics_of(cal: Calibration, where: str) -> np.ndarray:
    """The ``T_cam_ref`` kept in a calibration's extras (:func:`extrinsics_extra`), else I."""
    T = cal.extras.get("T_cam_ref")
    return np.eye(4) if T is None else rigid(T, f"{where}: T_cam_ref")
