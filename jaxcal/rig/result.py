"""The result of a rig calibration, its ``rig.json`` form, and the poses between its cameras."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal._errors import InputError
from jaxcal.calib.config import FitConfig
from jaxcal.calib.result import Calibration
from jaxcal.io._json import dumps, read_json_file, to_json_value
from jaxcal.rig.init import matrix_to_rotvec, rotvec_to_matrix

EXTRINSIC_NAMES = ("wx", "wy", "wz", "tx", "ty", "tz")


def transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(…, 4, 4) homogeneous transforms from rotations (…, 3, 3) and translations (…, 3)."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, t, 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (…, 4, 4)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return transform(Rt, -np.einsum("...ij,...j->...i", Rt, t))


@dataclasses.dataclass(frozen=True)
class RigCalibration:
    """N cameras calibrated jointly (:func:`jaxcal.rig.calibrate_rig`).

    Transforms follow ``docs/conventions.md``: ``T_a_b`` maps points in frame b to frame a.
    The reference frame ``ref`` is camera 0's.

    Attributes:
      camera_names: C names.
      cameras: C :class:`jaxcal.calib.Calibration`, one per camera, from the joint solution:
        its intrinsics, its views' ``T_cam_board`` (``rvecs``, ``tvecs``; view names are frame
        names), residuals, RMS, and the block of the joint covariance of its intrinsics.
      T_cam_ref: (C, 4, 4) each camera's pose: ``p_cam = T_cam_ref @ p_ref``, board units.
      extrinsics_std: (C, 6) standard deviations of ``(ω, t)`` of each camera pose, radians
        and board units, ω the left rotation perturbation ``R_cam_ref ← exp(ω)·R_cam_ref``
        (zero for camera 0 and for fixed poses).
      frame_names: F frame names (keys matching the views of one board placement).
      T_ref_board: (F, 4, 4) the board of each frame in the reference frame.
      seen: (C, F) bool, camera c saw frame f.
      rms_px: RMS reprojection error over every camera's points, pixels.
      per_camera_rms_px: (C,); per_frame_rms_px: (F,) over the cameras that saw the frame.
      param_names: names of the joint parameters (``<camera>.<name>``: every camera's
        intrinsics, then cameras 1 … C−1's ``wx wy wz tx ty tz``), the order of ``covariance``.
      covariance: the joint covariance (σ² = Σ|e|² / (2N − P_free − 6F)).
      status: the solver's status name.
      iterations: LM iterations of the joint fit (robust rounds included).
      n_points: points used.
      rejected: (camera, frame, point index) rejected as outliers.
      config: the fit configuration common to the cameras (each camera's own ``fix`` is in
        ``cameras[c].config``).
      extras: timings and the like, JSON-serialisable.
    """

    camera_names: tuple[str, ...]
    cameras: tuple[Calibration, ...]
    T_cam_ref: np.ndarray
    extrinsics_std: np.ndarray
    frame_names: tuple[str, ...]
    T_ref_board: np.ndarray
    seen: np.ndarray
    rms_px: float
    per_camera_rms_px: np.ndarray
    per_frame_rms_px: np.ndarray
    param_names: tuple[str, ...]
    covariance: np.ndarray
    status: str
    iterations: int
    n_points: int
    rejected: tuple[tuple[str, str, int], ...] = ()
    config: FitConfig = dataclasses.field(default_factory=FitConfig)
    extras: dict[str, Any] = dataclasses.field(default_factory=dict)

    def index(self, camera: int | str) -> int:
        """The index of a camera given by index or name."""
        if isinstance(camera, str):
            if camera not in self.camera_names:
                raise InputError(f"camera {camera!r}: not in the rig {list(self.camera_names)}")
            return self.camera_names.index(camera)
        if not 0 <= int(camera) < len(self.cameras):
            raise InputError(f"camera {camera}: the rig has {len(self.cameras)} cameras")
        return int(camera)

    def T_b_a(self, a: int | str, b: int | str) -> np.ndarray:
        """(4, 4) the transform from camera a's frame to camera b's: ``p_b = T_b_a @ p_a``."""
        return self.T_cam_ref[self.index(b)] @ invert(self.T_cam_ref[self.index(a)])

    def stereo(self, a: int | str = 0, b: int | str = 1) -> tuple[np.ndarray, np.ndarray]:
        """``(R, T)`` with ``x_b = R x_a + T``: ``cv2.stereoCalibrate``'s R, T when a is the
        first (left) camera and b the second (right)."""
        T = self.T_b_a(a, b)
        return T[:3, :3].copy(), T[:3, 3].copy()

    @property
    def converged(self) -> bool:
        return self.status == "converged"

    def to_dict(self) -> dict[str, Any]:
        """The ``rig.json`` schema (``docs/file_formats.md``)."""
        rv = matrix_to_rotvec(self.T_cam_ref[:, :3, :3])
        return {
            "kind": "rig",
            "cameras": [
                {
                    "name": n,
                    "T_cam_ref": T.tolist(),
                    "rvec_cam_ref": r.tolist(),
                    "tvec_cam_ref": T[:3, 3].tolist(),
                    "extrinsics_std": dict(zip(EXTRINSIC_NAMES, map(float, s), strict=True)),
                    "calibration": cal.to_dict(),
                }
                for n, T, r, s, cal in zip(self.camera_names, self.T_cam_ref, rv,
                                           self.extrinsics_std, self.cameras, strict=True)
            ],
            "frames": [
                {"name": f, "T_ref_board": T.tolist(),
                 "seen_by": [n for n, s in zip(self.camera_names, self.seen[:, k], strict=True)
                             if s],
                 "rms_px": float(e)}
                for k, (f, T, e) in enumerate(zip(self.frame_names, self.T_ref_board,
                                                  self.per_frame_rms_px, strict=True))
            ],
            "rms_px": float(self.rms_px),
            "per_camera_rms_px": dict(zip(self.camera_names,
                                          map(float, self.per_camera_rms_px), strict=True)),
            "param_names": list(self.param_names),
            "covariance": np.asarray(self.covariance, np.float64).tolist(),
            "status": self.status,
            "iterations": int(self.iterations),
            "n_points": int(self.n_points),
            "rejected": [{"camera": c, "frame": f, "point": int(i)} for c, f, i in self.rejected],
            "fit_config": self.config.to_dict(),
            **self.extras,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "rig") -> RigCalibration:
        """The inverse of :meth:`to_dict`."""
        if not isinstance(d, dict) or d.get("kind") != "rig":
            raise InputError(f"{where}: not a rig file (expected the field \"kind\": \"rig\")")
        try:
            cams = d["cameras"]
            frames = d.get("frames", [])
            names = tuple(str(c["name"]) for c in cams)
            cals = tuple(Calibration.from_dict(c["calibration"], f"{where}: camera {n!r}")
                         for c, n in zip(cams, names, strict=True))
            T = np.array([_pose(c) for c in cams], np.float64).reshape(len(cams), 4, 4)
            std = np.array([[_f(c.get("extrinsics_std", {}).get(k)) for k in EXTRINSIC_NAMES]
                            for c in cams]).reshape(len(cams), 6)
            fnames = tuple(str(f["name"]) for f in frames)
            Tf = np.array([f["T_ref_board"] for f in frames], np.float64).reshape(-1, 4, 4)
            seen = np.array([[n in f.get("seen_by", []) for f in frames] for n in names],
                            bool).reshape(len(names), len(frames))
            per_cam = d.get("per_camera_rms_px", {})
            known = {k for k in d if k not in _RIG_FIELDS}
            return cls(
                camera_names=names, cameras=cals, T_cam_ref=T, extrinsics_std=std,
                frame_names=fnames, T_ref_board=Tf, seen=seen, rms_px=_f(d.get("rms_px")),
                per_camera_rms_px=np.array([_f(per_cam.get(n)) for n in names]),
                per_frame_rms_px=np.array([_f(f.get("rms_px")) for f in frames]),
                param_names=tuple(d.get("param_names", ())),
                covariance=np.array(d.get("covariance", []), np.float64),
                status=str(d.get("status", "unknown")), iterations=int(d.get("iterations", 0)),
                n_points=int(d.get("n_points", 0)),
                rejected=tuple((str(r["camera"]), str(r["frame"]), int(r["point"]))
                               for r in d.get("rejected", [])),
                config=FitConfig.from_dict(d.get("fit_config", {})),
                extras={k: d[k] for k in sorted(known)},
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{where}: malformed rig file ({type(exc).__name__}: {exc})") \
                from None


_RIG_FIELDS = {"kind", "cameras", "frames", "rms_px", "per_camera_rms_px", "param_names",
               "covariance", "status", "iterations", "n_points", "rejected", "fit_config"}


def _f(x: Any) -> float:
    return float("nan") if x is None else float(x)


def _pose(c: dict[str, Any]) -> np.ndarray:
    if "T_cam_ref" in c:
        return np.asarray(c["T_cam_ref"], np.float64)
    return transform(rotvec_to_matrix(np.asarray(c["rvec_cam_ref"], np.float64)),
                     np.asarray(c["tvec_cam_ref"], np.float64))


def write_rig_json(path: str | os.PathLike, rig: RigCalibration) -> None:
    """Write ``rig.json`` (non-finite numbers as ``null``)."""
    Path(path).write_text(dumps(to_json_value(rig.to_dict())) + "\n")


def read_rig_json(path: str | os.PathLike) -> RigCalibration:
    """Read a ``rig.json`` written by :func:`write_rig_json`."""
    p = Path(path)
    return RigCalibration.from_dict(read_json_file(p, f"rig file {p}"), f"rig file {p}")
