"""The result of a calibration, host-side (numpy), and its ``calibration.json`` form."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from jaxcal.models import Camera, LensModel

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "skew")


@dataclasses.dataclass(frozen=True)
class Calibration:
    """A calibrated camera and everything measured on the way.

    Attributes:
      model: the lens model.
      image_size: (width, height) in pixels.
      camera: the calibrated :class:`jaxcal.models.Camera`.
      rms_px: root mean square reprojection error over all used points, pixels
        (``sqrt(Σ|e|² / N)``, as ``cv2.calibrateCamera``'s return value).
      per_view_rms_px: (V,) the same per view.
      view_names: V names (file names when read from a corners file).
      rvecs, tvecs: (V, 3) ``T_cam_board`` per view (OpenCV's rvec/tvec), board units.
      param_names: names of the intrinsic parameters (``fx fy cx cy skew`` then the model's
        coefficients), the order of ``std_dev`` and ``covariance``.
      std_dev: (P,) standard deviations of those parameters (0 for fixed ones), as OpenCV's
        ``stdDeviationsIntrinsics`` (σ² = Σ|e|² / (2N − P_free)).
      covariance: (P, P) their covariance.
      residuals_px: (V, N, 2) reprojection residuals (projected − observed), 0 where masked.
      mask: (V, N) bool, points used in the final fit.
      rejected: list of (view name, point index) rejected as outliers.
      status: ``"converged"``, ``"max_steps"`` or ``"failed: ..."``.
      iterations: LM iterations of the final solve.
      n_points: number of points used.
      extras: anything else (timings, stability, ...), JSON-serialisable.
    """

    model: LensModel
    image_size: tuple[int, int]
    camera: Camera
    rms_px: float
    per_view_rms_px: np.ndarray
    view_names: tuple[str, ...]
    rvecs: np.ndarray
    tvecs: np.ndarray
    param_names: tuple[str, ...]
    std_dev: np.ndarray
    covariance: np.ndarray
    residuals_px: np.ndarray
    mask: np.ndarray
    rejected: tuple[tuple[str, int], ...]
    status: str
    iterations: int
    n_points: int
    extras: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def K(self) -> np.ndarray:
        return np.asarray(self.camera.K)

    @property
    def dist_coeffs(self) -> np.ndarray:
        """Distortion coefficients in the model's documented order (OpenCV's for OpenCV models)."""
        return np.asarray(self.camera.coeffs)

    def to_dict(self) -> dict[str, Any]:
        """The ``calibration.json`` schema (see ``docs/file_formats.md``)."""
        return {
            "model": self.model.name,
            "model_config": dataclasses.asdict(self.model),
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "rms_px": float(self.rms_px),
            "per_view_rms_px": {
                n: float(v) for n, v in zip(self.view_names, self.per_view_rms_px, strict=True)
            },
            "camera_matrix": self.K.tolist(),
            "dist_coeffs": self.dist_coeffs.tolist(),
            "dist_names": list(self.model.coeff_names),
            "std_dev": {n: float(s) for n, s in zip(self.param_names, self.std_dev, strict=True)},
            "rvecs": {n: r.tolist() for n, r in zip(self.view_names, self.rvecs, strict=True)},
            "tvecs": {n: t.tolist() for n, t in zip(self.view_names, self.tvecs, strict=True)},
            "rejected": [{"view": v, "point": int(i)} for v, i in self.rejected],
            "n_points": int(self.n_points),
            "status": self.status,
            "iterations": int(self.iterations),
            **self.extras,
        }
