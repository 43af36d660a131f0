"""Interchange formats of other calibration tools: mrcal ``.cameramodel``, Kalibr
``camchain.yaml``, COLMAP ``cameras.txt`` and ROS ``camera_info`` YAML (read and write).

One module per format (:mod:`~jaxcal.io.formats.mrcal`, :mod:`~jaxcal.io.formats.kalibr`,
:mod:`~jaxcal.io.formats.colmap`, :mod:`~jaxcal.io.formats.ros`), the shared pieces in
:mod:`~jaxcal.io.formats._common` (:class:`CameraSet`: the cameras of a file and their poses),
and :mod:`~jaxcal.io.formats.dispatch` (which format a file is in; reading and writing any of
them). :func:`jaxcal.io.read_calibration` / :func:`jaxcal.io.write_calibration` dispatch to
these; ``jaxcal convert`` converts between them. Conventions and the direction of each
format's extrinsics: ``docs/file_formats.md``.
"""

from jaxcal.io.formats._common import CameraSet
from jaxcal.io.formats.colmap import read_colmap, write_colmap
from jaxcal.io.formats.dispatch import (
    FORMATS,
    MULTI_CAMERA,
    detect_format,
    format_name,
    read_cameras,
    write_cameras,
)
from jaxcal.io.formats.kalibr import read_kalibr, write_kalibr
from jaxcal.io.formats.mrcal import read_mrcal, write_mrcal
from jaxcal.io.formats.ros import read_ros, write_ros

__all__ = [
    "FORMATS",
    "MULTI_CAMERA",
    "CameraSet",
    "detect_format",
    "format_name",
    "read_cameras",
    "read_colmap",
    "read_kalibr",
    "read_mrcal",
    "read_ros",
    "write_cameras",
    "write_colmap",
    "write_kalibr",
    "write_mrcal",
    "write_ros",
]
