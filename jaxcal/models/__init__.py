"""Camera models: projection, distortion and a reliable, differentiable undistortion.

See ``docs/conventions.md`` for the formulas and coefficient orders.
"""

from jaxcal.models.camera import (
    Camera,
    distort,
    intrinsics_to_matrix,
    make_camera,
    normalized_to_pixels,
    pixels_to_normalized,
    project,
    undistort,
    undistort_pixels,
    unproject,
)
from jaxcal.models.lens import Division, Fisheye, LensModel, OpenCV, Pinhole, RationalRadial
from jaxcal.models.registry import MODEL_NAMES, as_model, model_from_config, model_from_name
from jaxcal.models.undistort import UndistortResult, solve_inverse

__all__ = [
    "Camera",
    "Division",
    "Fisheye",
    "LensModel",
    "MODEL_NAMES",
    "OpenCV",
    "Pinhole",
    "RationalRadial",
    "UndistortResult",
    "distort",
    "intrinsics_to_matrix",
    "make_camera",
    "model_from_config",
    "model_from_name",
    "as_model",
    "normalized_to_pixels",
    "pixels_to_normalized",
    "project",
    "solve_inverse",
    "undistort",
    "undistort_pixels",
    "unproject",
]
