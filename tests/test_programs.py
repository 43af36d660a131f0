"""Exported programs (jaxcal._programs): the command line's stored programs give the results of
the jitted functions bit for bit, survive a new process (deserialised), and a corrupt store
falls back to the jitted call."""

import numpy as np
import pytest
from conftest import BUNDLED_DATA

from jaxcal import _programs
from jaxcal.calib import calibrate
from jaxcal.diff.uncertainty import calibration_uncertainty
from jaxcal.io import read_corners


@pytest.fixture
def exported(tmp_path):
    _programs.enable(tmp_path / "exported")
    _programs._loaded.clear()
    yield tmp_path / "exported"
    _programs.disable()
    _programs._loaded.clear()


def _fit(loss="linear"):
    cs = read_corners(BUNDLED_DATA / "opencv_left_chessboard" / "corners.json")
    cal = calibrate(cs.object_points, cs.image_points, cs.image_size, "opencv5",
                    view_names=cs.names, loss=loss)
    return cal, calibration_uncertainty(cal)


def test_exported_equals_jitted_and_reloads(exported):
    _programs.disable()
    ref, ref_u = _fit("huber")
    _programs.enable(exported)
    first, first_u = _fit("huber")  # exports and stores
    stored = sorted(exported.rglob("*.jaxexport"))
    assert {p.name.split("-")[0] for p in stored} >= {"fit_OpenCV_n_5_", "refine_OpenCV_n_5_"}
    _programs._loaded.clear()  # as a new process: read back from the files
    again, again_u = _fit("huber")
    for cal, u in ((first, first_u), (again, again_u)):
        np.testing.assert_array_equal(cal.theta, ref.theta)
        np.testing.assert_array_equal(cal.rvecs, ref.rvecs)
        assert cal.iterations == ref.iterations and cal.status == ref.status
        assert u == ref_u


def test_corrupt_store_falls_back(exported):
    ref, _ = _fit()
    for p in exported.rglob("*.jaxexport"):
        p.write_bytes(b"not a program")
    _programs._loaded.clear()
    cal, _ = _fit()
    np.testing.assert_array_equal(cal.theta, ref.theta)
    stored = list(exported.rglob("*.jaxexport"))
    assert stored and all(p.read_bytes() != b"not a program" for p in stored)  # written again
