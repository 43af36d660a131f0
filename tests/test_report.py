"""The report: PNGs and index.html are written and non-trivial; the key numbers are checked
against OpenCV (cv2.undistortPoints), the reference files' distortion checks, and geometry."""

import dataclasses
import json
import sys

import numpy as np
import pytest
from _io_helpers import reference_calibration
from conftest import BUNDLED_DATA, shared_set

from jaxcal.calib import make_observations
from jaxcal.report import Panel, ReportData, make_report_data, write_report
from jaxcal.report.data import coverage_fraction, first_fold, radius_summary

cv2 = pytest.importorskip("cv2")
mpl_image = pytest.importorskip("matplotlib.image")

SET = BUNDLED_DATA / "opencv_left_chessboard"
RADIUS_TOL = 1e-8  # our Newton undistortion vs cv2.undistortPoints run to 1e-14
COVERAGE_TOL = 0.02  # grid sampling of the union of hulls (100 cells on the long side)
FOLD_TOL = 1e-3  # the reference scans r on a 1e-5 grid; ours on a 1e-4 grid here
PLOT_GRID_TOL = 0.01  # the figure's r grid: 600 samples over [0, 3.3]
PANELS = ("residuals", "coverage", "distortion")


@pytest.fixture(scope="module")
def bundled():
    return reference_calibration(SET)


@pytest.fixture(scope="module")
def report(bundled, tmp_path_factory):
    cal, cs = bundled
    return write_report(tmp_path_factory.mktemp("report"), cal, cs)


def test_files_exist_and_are_real_images(report):
    assert report.skipped is None and report.failed_panels == ()
    assert [f.stem for f in report.figures] == list(PANELS)
    for f in report.figures:
        img = mpl_image.imread(f)
        assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 500
        rgb = img[..., :3].reshape(-1, 3)
        assert rgb.std() > 0.05  # not a blank canvas
        assert np.unique((rgb * 255).astype(np.uint8), axis=0).shape[0] > 100  # drawn content
    html = report.index.read_text()
    for name in PANELS:
        assert f"src='{name}.png'" in html
    summary = json.loads((report.out_dir / "summary.json").read_text())
    assert summary["panels"] == report.numbers
    assert f"{0.21050564508944347:.6f}" in html  # the RMS of the reference fit


def test_residual_numbers(bundled, report):
    cal, cs = bundled
    n = report.numbers["residuals"]
    err = np.linalg.norm(cal.residuals_px[cal.mask], axis=1)
    # residuals recomputed by cv2.projectPoints give the reference fit's RMS
    assert np.sqrt(np.mean(err**2)) == pytest.approx(cal.rms_px, rel=1e-6)
    assert n["max_residual_px"] == pytest.approx(err.max(), rel=1e-12)
    assert n["worst_view"] == cal.view_names[int(np.argmax(cal.per_view_rms_px))]


def test_radii_match_opencv_undistort_points(bundled, report):
    cal, cs = bundled
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    q = np.concatenate(cs.image_points).reshape(-1, 1, 2)
    u = cv2.undistortPoints(q, cal.K, cal.dist_coeffs, criteria=crit).reshape(-1, 2)
    n = report.numbers["distortion"]
    r = np.linalg.norm(u, axis=1)
    assert n["data_radius_max"] == pytest.approx(r.max(), abs=RADIUS_TOL)
    assert n["data_radius_min"] == pytest.approx(r.min(), abs=RADIUS_TOL)
    W, H = cal.image_size
    corners = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]])
    uc = cv2.undistortPoints(corners.reshape(-1, 1, 2), cal.K, cal.dist_coeffs, criteria=crit)
    rc = np.linalg.norm(uc.reshape(-1, 2), axis=1)
    np.testing.assert_allclose(list(n["image_corner_radius"].values()), rc, atol=RADIUS_TOL)
    assert n["image_corners_not_undistorted"] == [] and n["fold_over_radius_in_plot"] is None
    assert n["data_points_not_undistorted"] == 0


def test_observations_and_corner_set_give_the_same_data(bundled):
    cal, cs = bundled
    obs = make_observations(list(cs.object_points), list(cs.image_points), cs.names)
    a, b = make_report_data(cal, cs), make_report_data(cal, obs)
    for x, y in zip(a.image_points, b.image_points, strict=True):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(a.residuals, b.residuals, strict=True):
        np.testing.assert_array_equal(x, y)
    ra, rb = radius_summary(a), radius_summary(b)
    np.testing.assert_array_equal(ra.data_r, rb.data_r)


def test_coverage_fraction_against_geometry(bundled):
    cal, _ = bundled
    W, H = cal.image_size
    left = np.array([[-0.5, -0.5], [W / 2 - 0.5, -0.5], [W / 2 - 0.5, H - 0.5], [-0.5, H - 0.5]])
    tri = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5]])  # half of the image
    quarter = left * np.array([1.0, 0.5]) + np.array([W / 4, 0.0])  # overlaps `left` by half
    # left ∪ tri: the left half plus the triangle's part right of the middle, 3/8 of the image
    cases = [((left,), 0.5), ((tri,), 0.5), ((left, quarter), 0.625), ((left, tri), 0.875)]
    for boards, expected in cases:
        data = ReportData(cal, tuple(boards), tuple(np.ones(len(b), bool) for b in boards), ())
        assert coverage_fraction(data) == pytest.approx(expected, abs=COVERAGE_TOL)


def test_fold_over_and_failed_corners_on_the_fisheye_set(tmp_path):
    """OpenCV's 5-coefficient fit of the fisheye set folds over at r = 2.046 inside the data,
    and the image corners have no undistortion (the reference's distortion checks)."""
    fisheye_set = shared_set("fisheye_gmsl_mono")
    cal, cs = reference_calibration(fisheye_set)
    checks = json.loads((fisheye_set / "opencv_reference.json").read_text())
    ref = checks["calibrations"]["pinhole_default"]["distortion_checks"]
    r = np.linspace(0, 3, 30001)
    fold = first_fold(r, r * np.asarray(cal.model.radial_factor(cal.camera.coeffs, r)))
    assert fold == pytest.approx(ref["first_radius_where_d(r_d)/dr<=0 (fold-over)"], abs=FOLD_TOL)
    assert ref["image_corners_reachable_by_monotonic_branch"] is False
    result = write_report(tmp_path, cal, cs)
    n = result.numbers["distortion"]
    assert len(n["image_corners_not_undistorted"]) == 4
    assert n["fold_over_radius_in_plot"] == pytest.approx(fold, abs=PLOT_GRID_TOL)
    # the data reach past the fold; those points have no inverse on the monotonic branch
    assert ref["fold_over_inside_observed_data"] is True
    assert n["data_points_not_undistorted"] > 0
    assert n["data_radius_max"] <= fold + PLOT_GRID_TOL
    assert result.failed_panels == ()


def test_custom_and_failing_panels(bundled, tmp_path):
    cal, cs = bundled

    def views_panel(data: ReportData) -> Panel:
        from matplotlib.figure import Figure

        fig = Figure(figsize=(3, 2))
        fig.subplots().plot(np.arange(len(data.names)), "o-")
        return Panel("views", "Views", fig, {"n_views": len(data.names)})

    def broken_panel(data: ReportData) -> Panel:
        raise RuntimeError("kaput")

    result = write_report(tmp_path, cal, cs, panels=[broken_panel, views_panel])
    assert [f.name for f in result.figures] == ["views.png"]
    assert result.numbers == {"views": {"n_views": 13}}
    assert result.failed_panels == (("broken_panel", "RuntimeError: kaput"),)
    assert "kaput" in result.index.read_text()


def test_missing_matplotlib_skips_the_report(bundled, tmp_path, monkeypatch):
    cal, cs = bundled
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    result = write_report(tmp_path / "r", cal, cs)
    assert result.skipped is not None and "pip install jaxcal[plot]" in result.skipped
    assert not (tmp_path / "r").exists()


def test_mismatched_data_is_an_error(bundled):
    cal, cs = bundled
    fewer = dataclasses.replace(cal, view_names=cal.view_names[:-1] + ("other.jpg",))
    with pytest.raises(ValueError, match="other.jpg"):
        make_report_data(fewer, cs)
