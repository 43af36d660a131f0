"""The fit configuration and calibration.json: what a fit records is what is read back."""

import dataclasses
import json

import numpy as np
import pytest
from conftest import BUNDLED_DATA

from jaxcal import InputError
from jaxcal.calib import Calibration, FitConfig, calibrate
from jaxcal.io import (
    read_calibration,
    read_corners,
    write_calibration,
    write_calibration_json,
    write_opencv_yaml,
)

SET = BUNDLED_DATA / "opencv_left_chessboard"
FIX = ("skew", "aspect_ratio", "k3")


@pytest.fixture(scope="module")
def cal() -> Calibration:
    cs = read_corners(SET / "corners.json")
    return calibrate(
        cs.object_points,
        cs.image_points,
        cs.image_size,
        "opencv5",
        view_names=cs.names,
        fix=FIX,
        reject_outliers=3.0,
    )


def test_fit_records_its_configuration(cal):
    assert cal.config == FitConfig(fix=FIX, reject_outliers=3.0)
    assert cal.config.aspect_ratio_fixed
    # the fixes took effect: fx/fy held at 1, k3 and skew at 0 with zero standard deviation
    assert cal.camera.intrinsics[0] == pytest.approx(cal.camera.intrinsics[1], rel=1e-12)
    names = list(cal.param_names)
    assert cal.std_dev[names.index("k3")] == 0.0 and cal.dist_coeffs[4] == 0.0
    assert cal.std_dev[names.index("skew")] == 0.0


def test_calibration_json_round_trips(cal, tmp_path):
    path = tmp_path / "calibration.json"
    write_calibration_json(path, cal)
    back = read_calibration(path)
    assert back.config == cal.config
    assert back.model == cal.model and back.image_size == cal.image_size
    assert back.view_names == cal.view_names and back.param_names == cal.param_names
    for field in ("theta", "covariance", "std_dev", "rvecs", "tvecs", "per_view_rms_px"):
        np.testing.assert_array_equal(getattr(back, field), getattr(cal, field), err_msg=field)
    assert (back.rms_px, back.status, back.iterations, back.n_points, back.rejected) == (
        cal.rms_px, cal.status, cal.iterations, cal.n_points, cal.rejected)
    assert back.extras == json.loads(json.dumps(cal.extras))
    # nothing is lost a second time round
    write_calibration(tmp_path / "again.json", back)
    assert json.loads((tmp_path / "again.json").read_text()) == json.loads(path.read_text())


def test_opencv_yaml_reads_as_a_calibration(cal, tmp_path):
    write_opencv_yaml(tmp_path / "c.yaml", cal)
    back = read_calibration(tmp_path / "c.yaml")
    assert back.model == cal.model and back.image_size == cal.image_size
    np.testing.assert_allclose(back.theta, cal.theta, rtol=1e-15)
    assert back.view_names == () and np.isnan(back.std_dev).all()


def test_fit_config_checks_its_fields():
    with pytest.raises(InputError, match="loss"):
        FitConfig(loss="l2")
    with pytest.raises(InputError, match="reject_outliers"):
        FitConfig(reject_outliers=-1.0)
    with pytest.raises(InputError, match="unknown fields"):
        FitConfig.from_dict({"fix": ["skew"], "bogus": 1})
    assert FitConfig(fix="k3, tangential").fix == ("k3", "tangential")
    c = FitConfig(fix=("k3",), loss="huber", loss_scale_px=2.0, stable=True,
                  constraints=("no_pole",), r_max=1.5)
    assert FitConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c


def test_file_without_fit_config_reads_with_the_default(cal, tmp_path):
    d = json.loads(json.dumps(cal.to_dict()))
    del d["fit_config"], d["covariance"]
    back = Calibration.from_dict(d)
    assert back.config == FitConfig()
    assert np.isnan(back.covariance).all()
    bad = dict(d, fit_config={"fix": ["skew"], "loss": "l7"})
    with pytest.raises(InputError, match="fit_config"):
        Calibration.from_dict(bad)
    assert dataclasses.replace(back, config=cal.config).config == cal.config


def test_plan_view_uses_the_fits_fixes(tmp_path):
    """`jaxcal calibrate --fix aspect_ratio,k3` then plan-view's loader: the tie matrix is the
    fit's (fx tied to fy, k3 and skew fixed), not one guessed from zero standard deviations."""
    from jaxcal.calib import tie_matrix
    from jaxcal.cli import main
    from jaxcal.cli.plan_view import load_plan_inputs

    out = tmp_path / "out"
    corners = SET / "corners.json"
    assert main(["calibrate", str(corners), "--model", "opencv5", "--fix", "aspect_ratio,k3",
                 "--no-report", "--out", str(out)]) == 0
    cal = read_calibration(out / "calibration.json")
    assert cal.config.fix == FIX
    inputs = load_plan_inputs(str(out / "calibration.json"), str(corners))
    expected, aspect = tie_matrix(cal.model, FIX)
    assert aspect
    np.testing.assert_array_equal(np.asarray(inputs["tie"]), expected)
    # the guess from std_dev == 0 would have left fx free of fy
    guessed = [n for n, s in zip(cal.param_names, cal.std_dev, strict=True) if s == 0.0]
    assert not np.array_equal(tie_matrix(cal.model, guessed)[0], expected)
