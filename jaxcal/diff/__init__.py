"""Differentiable calibration: implicit gradients, projection uncertainty, next best view."""

from jaxcal.diff.implicit import (
    CalibData,
    DiffCalibration,
    calibrate_from_data,
    default_tie,
    differentiable_calibrate,
    reduced_information,
)

__all__ = [
    "CalibData",
    "DiffCalibration",
    "calibrate_from_data",
    "default_tie",
    "differentiable_calibrate",
    "reduced_information",
]
