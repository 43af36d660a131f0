"""Planar-target calibration: observations, Zhang initialisation, structured LM, results."""

from jaxcal.calib.calibrate import calibrate, parameter_names, tie_matrix
from jaxcal.calib.observations import Observations, make_observations, pad_observations
from jaxcal.calib.result import Calibration

__all__ = [
    "Calibration",
    "Observations",
    "calibrate",
    "make_observations",
    "pad_observations",
    "parameter_names",
    "tie_matrix",
]
