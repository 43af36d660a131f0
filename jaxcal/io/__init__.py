"""Files in and out: corners files, corner detection, calibration files (JSON, OpenCV YAML;
mrcal, Kalibr, COLMAP and ROS files through :mod:`jaxcal.io.formats`).

OpenCV is optional (``pip install jaxcal[io]``): it is imported only by corner detection and,
when present, by :func:`read_opencv_yaml`.
"""

from jaxcal.io.calibration_files import (
    read_calibration,
    read_calibration_json,
    read_opencv_yaml,
    write_calibration,
    write_calibration_json,
    write_opencv_yaml,
)
from jaxcal.io.corners import CornerSet, board_points, read_corners, write_corners
from jaxcal.io.detect import detect_corners, expand_image_paths
from jaxcal.io.staging import staged_output

__all__ = [
    "CornerSet",
    "board_points",
    "detect_corners",
    "expand_image_paths",
    "read_calibration",
    "read_calibration_json",
    "read_corners",
    "read_opencv_yaml",
    "staged_output",
    "write_calibration",
    "write_calibration_json",
    "write_corners",
    "write_opencv_yaml",
]
