"""Geometry: SO(3), SE(3) and planar homographies (float64, leading batch axes ``...``).

Modules ``so3`` (rotation vectors, matrices, wxyz quaternions), ``se3`` (4×4 transforms,
``T_a_b`` maps frame b to frame a; twists ``(rho, omega)``), ``homography`` (normalised DLT).
"""

from jaxcal.geometry import homography, se3, so3
from jaxcal.geometry.homography import apply_homography, find_homography, validate_homography_input

__all__ = [
    "so3",
    "se3",
    "homography",
    "find_homography",
    "apply_homography",
    "validate_homography_input",
]
