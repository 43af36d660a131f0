"""Planar-target calibration: observations, Zhang initialisation, structured LM, results."""

from jaxcal.calib.calibrate import calibrate, tie_matrix
from jaxcal.calib.config import FitConfig
from jaxcal.calib.observations import Observations, make_observations, pad_observations
from jaxcal.calib.result import Calibration, build_calibration, parameter_names

__all__ = [
    "Calibration",
    "FitConfig",
    "Observations",
    "build_calibration",
    "calibrate",
    "make_observations",
    "pad_observations",
    "parameter_names",
    "tie_matrix",
]
