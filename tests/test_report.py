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


# ---- residuals over the image and by region, stability panel, self-contained page ----------


def test_residual_cells_against_a_loop(bundled):
    from jaxcal.report.residual_maps import residual_cells

    cal, cs = bundled
    data = make_report_data(cal, cs)
    cells = residual_cells(data, cols=8, rows=6)
    q = np.concatenate(data.image_points)
    e = np.concatenate(data.residuals)  # all points are used in the reference fit
    W, H = cal.image_size
    assert cells.count.sum() == q.shape[0]
    for i in range(6):
        for j in range(8):
            lo_u, hi_u = -0.5 + j * W / 8, -0.5 + (j + 1) * W / 8
            lo_v, hi_v = -0.5 + i * H / 6, -0.5 + (i + 1) * H / 6
            inside = (q[:, 0] >= lo_u) & (q[:, 0] < hi_u) & (q[:, 1] >= lo_v) & (q[:, 1] < hi_v)
            assert cells.count[i, j] == inside.sum()
            if inside.any():
                np.testing.assert_allclose(cells.mean[i, j], e[inside].mean(axis=0), rtol=1e-12,
                                           atol=1e-15)
                rms = np.sqrt(np.mean(np.sum(e[inside] ** 2, axis=1)))
                assert cells.rms[i, j] == pytest.approx(rms, rel=1e-12)
            else:
                assert np.all(np.isnan(cells.mean[i, j])) and np.isnan(cells.rms[i, j])


def test_a_constant_misfit_shows_in_every_cell(bundled):
    """A residual field that is one vector everywhere (a shifted principal point, say) gives
    that mean in every cell with points, RMS = its length, mean/RMS = 1."""
    from jaxcal.report.residual_maps import residual_cells, residual_cells_panel

    cal, cs = bundled
    d = make_report_data(cal, cs)
    shift = np.array([0.3, -0.4])
    data = dataclasses.replace(d, residuals=tuple(np.tile(shift, (r.shape[0], 1))
                                                  for r in d.residuals))
    cells = residual_cells(data)
    full = cells.count > 0
    np.testing.assert_allclose(cells.mean[full], np.tile(shift, (full.sum(), 1)), rtol=1e-12)
    np.testing.assert_allclose(cells.rms[full], 0.5, rtol=1e-12)
    n = residual_cells_panel(data).numbers
    assert n["largest_mean_over_rms_cells_with_5_points"] == pytest.approx(1.0, rel=1e-12)
    assert n["largest_mean_residual_px"] == pytest.approx(0.5, rel=1e-12)


def test_residual_field_numbers(bundled):
    from jaxcal.report.residual_maps import FIELD_ARROW_FRACTION, residual_field_panel

    cal, cs = bundled
    data = make_report_data(cal, cs)
    n = residual_field_panel(data).numbers
    err = np.linalg.norm(np.concatenate(data.residuals), axis=1)
    assert n["arrows"] == err.size and n["residual_length_max_px"] == pytest.approx(err.max())
    # the key is a 1-2-5 number at most the 95th percentile, above half of it
    p95 = np.percentile(err, 95)
    assert p95 / 2.5 <= n["arrow_key_px"] <= p95
    assert n["arrow_magnification"] == pytest.approx(
        FIELD_ARROW_FRACTION * cal.image_size[0] / n["arrow_key_px"], rel=1e-12)


def test_stability_panel_diagnoses_the_fitted_model(bundled):
    """Without extras["stability"]: the fit is diagnosed up to its corners' radius; the data's
    radius is the largest radius of cv2.undistortPoints of the corners."""
    from jaxcal.report.stability import stability_panel
    from jaxcal.stability import radius_from_image

    cal, cs = bundled
    n = stability_panel(make_report_data(cal, cs)).numbers
    rad = radius_from_image(cal.model.name, cal.dist_coeffs, cal.K, cal.image_size)
    assert n["source"] == "diagnose" and n["certified"] is True
    assert n["r_max"] == rad.r_max and n["image_corner_radius"] == rad.r_max
    assert n["poles"] == n["roots_of_f"] == n["fold_overs"] == []
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    q = np.concatenate(cs.image_points).reshape(-1, 1, 2)
    u = cv2.undistortPoints(q, cal.K, cal.dist_coeffs, criteria=crit).reshape(-1, 2)
    assert n["data_radius"] == pytest.approx(np.linalg.norm(u, axis=1).max(), abs=RADIUS_TOL)
    # from the reference fit's poses: the same radius up to the residuals (< 0.1 %)
    assert n["data_radius_from_poses"] == pytest.approx(n["data_radius"], rel=1e-3)


def test_stability_panel_finds_the_fisheye_fold(tmp_path):
    """OpenCV's 5-coefficient fit of the fisheye set: the fold-over at r = 2.046 (the
    reference's distortion checks), inside the data, and corners the model cannot reach."""
    from jaxcal.report.stability import stability_panel

    fisheye_set = shared_set("fisheye_gmsl_mono")
    cal, cs = reference_calibration(fisheye_set)
    checks = json.loads((fisheye_set / "opencv_reference.json").read_text())
    ref = checks["calibrations"]["pinhole_default"]["distortion_checks"]
    n = stability_panel(make_report_data(cal, cs)).numbers
    assert n["certified"] is False and n["model_reaches_image_corners"] is False
    assert n["image_corner_radius"] is None
    assert n["fold_over"] == pytest.approx(ref["first_radius_where_d(r_d)/dr<=0 (fold-over)"],
                                           abs=FOLD_TOL)
    assert n["data_points_not_undistorted"] > 0  # past the fold there is no inverse
    assert n["data_radius_from_poses"] > n["fold_over"]  # the data reach past it


def test_stability_panel_shows_the_certificate_roots_and_poles(bundled):
    """A calibration carrying extras["stability"]: the panel shows its verdict and r̄; the
    rational model L_l of Heller et al. 2014 has a zero at 1.6772 and a pole at 1.6805
    (checked against numpy's polynomial roots)."""
    from jaxcal.models import make_camera, model_from_name
    from jaxcal.report.stability import stability_panel

    cal, cs = bundled
    coeffs = np.array([-0.218, -0.145, -0.048, -0.227, 0.191, -0.244])
    model = model_from_name("rational-r")
    heller = dataclasses.replace(
        cal, model=model, camera=make_camera(model, cal.K, coeffs),
        extras={"stability": {"certified": False, "r_max": 3.0, "corner_radius": 0.8,
                              "constraints": ["no_pole", "positive", "injective"],
                              "method": "warm start only", "covers_image": True}})
    n = stability_panel(make_report_data(heller, cs)).numbers
    assert n["source"] == "extras.stability" and n["certified"] is False
    assert n["r_max"] == 3.0 and n["recomputed_verdict_agrees"] is True
    for key, poly in (("roots_of_f", [1, *coeffs[:3]]), ("poles", [1, *coeffs[3:]])):
        r = np.polynomial.polynomial.polyroots(poly)
        r = np.sort(r[(abs(r.imag) < 1e-12) & (r.real >= 0) & (r.real <= 3.0)].real)
        np.testing.assert_allclose(n[key], r, rtol=1e-9)
    assert n["first_zero"] == pytest.approx(1.6772, abs=1e-4)
    assert n["first_pole"] == pytest.approx(1.6805, abs=1e-4)


def test_embedded_page_holds_the_pngs(bundled, tmp_path):
    import base64
    import re

    from jaxcal.report.residual_maps import residual_cells_panel, residual_field_panel

    cal, cs = bundled
    panels = (residual_field_panel, residual_cells_panel)
    result = write_report(tmp_path, cal, cs, panels=panels, embed=True)
    html = result.index.read_text()
    srcs = re.findall(r"<img src='([^']*)'", html)
    assert len(srcs) == 2 and ".png'" not in html
    for src, png in zip(srcs, result.figures, strict=True):
        prefix = "data:image/png;base64,"
        assert src.startswith(prefix)
        assert base64.b64decode(src[len(prefix):]) == png.read_bytes()


# ---- hand-eye report -------------------------------------------------------------------------


def test_hemisphere_map_is_equal_area():
    from jaxcal.report.handeye import hemisphere_map

    rng = np.random.default_rng(0)
    a = rng.normal(size=(40000, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    xy = hemisphere_map(a)
    rho = np.linalg.norm(xy, axis=1)
    assert rho.max() <= 1 + 1e-12
    for r in (0.3, 0.5, 0.8):  # uniform axes → uniform in the unit disc: P(ρ < r) = r²
        assert np.mean(rho < r) == pytest.approx(r**2, abs=0.01)
    np.testing.assert_allclose(hemisphere_map(np.array([[0, 0, -1.0], [1.0, 0, 0]])),
                               [[0, 0], [1, 0]], atol=1e-15)


def test_handeye_report_numbers(tmp_path):
    import argparse

    from jaxcal import handeye
    from jaxcal.cli.handeye import REPORT_DIR, add_handeye_arguments, main_handeye
    from jaxcal.report.handeye import make_handeye_data, pair_motions

    d = shared_set("handeye_kuka_1")
    robot, camera = d / "robot_poses_T_base_gripper.csv", d / "camera_poses_T_cam_target_opencv.csv"
    argv = ["--robot", str(robot), "--camera", str(camera), "--method", "park"]
    parser = add_handeye_arguments(argparse.ArgumentParser())
    assert main_handeye(parser.parse_args([*argv, "--out", str(tmp_path / "plain")])) == 0
    assert not (tmp_path / "plain" / REPORT_DIR).exists()  # only with --report
    assert main_handeye(parser.parse_args([*argv, "--out", str(tmp_path), "--report"])) == 0
    folder = tmp_path / REPORT_DIR
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["failed_panels"] == []
    for name in ("handeye_residuals", "handeye_consistency", "handeye_motion"):
        assert (folder / f"{name}.png").stat().st_size > 10_000

    Tb, Tc, keys = handeye.read_robot_camera(robot, camera)
    res = handeye.calibrate(Tb, Tc, method="park")
    out = json.loads((tmp_path / "handeye.json").read_text())
    p = summary["panels"]
    rot = [r["rotation_deg"] for r in out["residuals"]]
    assert p["handeye_residuals"]["rotation_deg_median_max"] == pytest.approx(
        [np.median(rot), np.max(rot)], rel=1e-12)
    assert p["handeye_consistency"]["rotation_deg"] == pytest.approx(
        out["consistency"]["rotation_deg"], rel=1e-9)
    assert p["handeye_motion"]["axis_singular_values"] == pytest.approx(
        res.motion.axis_singular_values.tolist(), rel=1e-9)
    # pair angles by numpy logs equal the motion report's (JAX) and, for exact pairing, the
    # camera side's to the noise of the data (fraction of a degree)
    pm = pair_motions(make_handeye_data(res, Tb, Tc, keys))
    np.testing.assert_allclose(pm["robot_deg"], res.motion.pair_angles_deg, atol=1e-9)
    assert np.max(np.abs(pm["robot_deg"] - pm["camera_deg"])) < 0.5
    assert "data:image/png;base64," in (folder / "index.html").read_text()


def test_undistorted_image_panel_against_opencv(bundled, tmp_path):
    """With the images known: the view with the most corners undistorted at alpha = 1; the new
    camera matrix is cv2.getOptimalNewCameraMatrix's and, for this certified model, the pixels
    with a preimage are those whose cv2.initUndistortRectifyMap sample is inside the image."""
    from jaxcal.report.undistorted import undistorted_image_panel

    cal, cs = bundled
    images = SET / "images"
    paths = {n: images / n for n in cs.names if (images / n).is_file()}
    if not paths:
        pytest.skip(f"no images in {images}")
    data = make_report_data(cal, cs)
    data.extra["image_paths"] = paths
    n = undistorted_image_panel(data).numbers
    counts = {v: int(u.sum()) for v, u in zip(data.names, data.used, strict=True) if v in paths}
    assert n["image"] == max(counts, key=counts.get)
    W, H = cal.image_size
    K_cv, _ = cv2.getOptimalNewCameraMatrix(cal.K, cal.dist_coeffs, (W, H), 1.0)
    np.testing.assert_allclose(n["new_camera_matrix"], K_cv, rtol=1e-7, atol=1e-7)
    mx, my = cv2.initUndistortRectifyMap(cal.K, cal.dist_coeffs, None, K_cv, (W, H),
                                         cv2.CV_32FC1)
    inside = (mx >= 0) & (mx <= W - 1) & (my >= 0) & (my <= H - 1)
    assert n["valid_fraction"] == pytest.approx(inside.mean(), abs=1e-4)
    assert 0.9 < n["valid_fraction"] < 1.0
    result = write_report(tmp_path, cal, cs, panels=[undistorted_image_panel])
    assert result.numbers == {}  # without image paths the panel is left out
