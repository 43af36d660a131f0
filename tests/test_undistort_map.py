"""Undistortion maps (jaxcal.models.undistort_map) against OpenCV and against the exact inverse.

The bundled calibration is OpenCV 5.1's own fit of data/opencv_left_chessboard
(opencv_reference.json); the fold-over camera is an opencv5 polynomial fitted to an equidistant
152° lens over its central 45° (a wide-angle fit like those of docs/stability.md), whose radial
map r·L(r) peaks at r = 1.2983 inside the image.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from jaxcal import InputError
from jaxcal.models import Fisheye, OpenCV, make_camera
from jaxcal.models import undistort_map as um

cv2 = pytest.importorskip("cv2")

DATA = Path(__file__).resolve().parents[1] / "data" / "opencv_left_chessboard"
SIZE = (640, 480)
# every 4th pixel of the grid, plus the last row and column (the image border)
_U = np.unique(np.r_[np.arange(0, SIZE[0], 4), SIZE[0] - 1])
_V = np.unique(np.r_[np.arange(0, SIZE[1], 4), SIZE[1] - 1])

# the fold-over camera (see the module docstring)
FOLD_K = np.array([[300.0, 0, 319.5], [0, 300.0, 239.5], [0, 0, 1]])
FOLD_D = np.array([-0.328, 0.162, 0.0, 0.0, -0.049])


def _reference(key: str):
    cal = json.loads((DATA / "opencv_reference.json").read_text())["calibrations"][key]
    K, D = np.array(cal["K"]), np.array(cal["dist"])
    D = D[:8] if D.size == 14 else D  # the rational fit's s1..τy are zero
    return K, D, make_camera(OpenCV(D.size), K, D)


def _subsampled_error(camera, mx, my, new_K, R=None):
    """``map_inverse_error`` on the sub-grid ``_V × _U`` (the full grid takes seconds)."""
    uv = np.stack(np.meshgrid(_U.astype(float), _V.astype(float)), axis=-1)
    sel = np.ix_(_V, _U)
    return um.map_inverse_error(camera, mx[sel], my[sel], new_K, R, pixels=uv)


@pytest.mark.parametrize("key", ["pinhole_default", "pinhole_rational"])
def test_optimal_new_camera_matrix_equals_cv2(key):
    K, D, cam = _reference(key)
    for alpha in (0.0, 0.35, 1.0):
        for centre in (False, True):
            for new_size in (None, (800, 600)):
                M, roi = um.optimal_new_camera_matrix(cam, SIZE, alpha, new_size, centre)
                Mc, roic = cv2.getOptimalNewCameraMatrix(
                    K, D, SIZE, alpha, new_size or (0, 0), centerPrincipalPoint=centre
                )
                np.testing.assert_allclose(M, Mc, rtol=1e-6, atol=1e-9)
                assert roi == tuple(roic), (alpha, centre, new_size)


@pytest.mark.parametrize("key", ["pinhole_default", "pinhole_rational"])
def test_map_equals_cv2_initUndistortRectifyMap_and_inverts_exactly(key):
    K, D, cam = _reference(key)
    R = cv2.Rodrigues(np.array([0.02, -0.015, 0.01]))[0]
    for alpha, rot in ((0.0, None), (1.0, R)):
        M, _ = um.optimal_new_camera_matrix(cam, SIZE, alpha)
        mx, my, valid = um.undistortion_map(cam, SIZE, alpha=alpha, R=rot, dtype=np.float64)
        assert mx.dtype == np.float64 and valid.dtype == bool and valid.shape == (480, 640)
        cx, cy = cv2.initUndistortRectifyMap(K, D, rot, M, SIZE, cv2.CV_32FC1)
        # the same samples (OpenCV computes the forward map in double too)
        assert np.abs(mx - cx)[valid].max() < 1e-3 and np.abs(my - cy)[valid].max() < 1e-3
        # the float32 maps as returned by default
        fx, fy, fvalid = um.undistortion_map(cam, SIZE, alpha=alpha, R=rot)
        assert fx.dtype == np.float32 and np.array_equal(fvalid, valid)
        assert np.abs(fx - cx)[valid].max() < 1e-3
        # where valid, the sample is the preimage of its pixel: float64 map ≤ 1e-6 px
        err, ok = _subsampled_error(cam, mx, my, M, rot)
        v = valid[np.ix_(_V, _U)]
        assert v.mean() > 0.8 and ok[v].all()
        assert err[v].max() <= 1e-6
        # the float32 cast alone costs ~4e-5 px (OpenCV's map has the same)
        err32, _ = _subsampled_error(cam, fx, fy, M, rot)
        assert err32[v].max() < 1e-3
    # alpha = 0: the inscribed rectangle, (nearly) every pixel valid
    _, _, valid = um.undistortion_map(cam, SIZE, alpha=0.0)
    assert valid.mean() > 0.999


def test_fold_over_camera_opencv_map_samples_other_rays_jaxcal_masks_them():
    cam = make_camera(OpenCV(5), FOLD_K, FOLD_D)
    phi, r_fold = um.injective_radius(cam, 10.0)
    assert phi.shape == (1,) and r_fold[0] == pytest.approx(1.298333, abs=1e-5)
    # d(r L)/dr = 0 there: 1 + 3 k1 r² + 5 k2 r⁴ + 7 k3 r⁶
    r2 = r_fold[0] ** 2
    assert abs(1 + 3 * FOLD_D[0] * r2 + 5 * FOLD_D[1] * r2**2 + 7 * FOLD_D[4] * r2**3) < 1e-9
    new_K = FOLD_K.copy()
    new_K[0, 0] = new_K[1, 1] = 200.0  # a wider view: the fold ring lies inside it
    mx, my, valid = um.undistortion_map(cam, SIZE, new_K=new_K, dtype=np.float64)
    cx, cy = cv2.initUndistortRectifyMap(FOLD_K, FOLD_D, None, new_K, SIZE, cv2.CV_32FC1)
    sel = np.ix_(_V, _U)
    err_cv, ok_cv = _subsampled_error(cam, cx, cy, new_K)
    err, ok = _subsampled_error(cam, mx, my, new_K)
    v = valid[sel]
    inside_cv = ((cx >= 0) & (cx <= SIZE[0] - 1) & (cy >= 0) & (cy <= SIZE[1] - 1))[sel]
    # jaxcal: exact wherever valid
    assert 0.5 < v.mean() < 0.8 and ok[v].all() and err[v].max() <= 1e-6
    # OpenCV: the same samples, but beyond the fold they lie inside the image and show other
    # rays, hundreds of pixels away from the pixel they are put at
    wrong = inside_cv & ~v
    assert wrong.sum() > 0.2 * v.size
    assert np.median(err_cv[wrong]) > 50 and err_cv[wrong].max() > 500
    # and where jaxcal's mask is valid, OpenCV's float32 map is as good as jaxcal's float32 map
    assert np.array_equal(mx.astype(np.float32)[valid], cx[valid])
    # OpenCV's new camera matrix is reproduced here too (its fixed point freezes beyond the
    # fold); the exact rule refuses: the left and right sides of the image have no preimage
    for alpha in (0.0, 1.0):
        M, roi = um.optimal_new_camera_matrix(cam, SIZE, alpha)
        Mc, roic = cv2.getOptimalNewCameraMatrix(FOLD_K, FOLD_D, SIZE, alpha)
        np.testing.assert_allclose(M, Mc, rtol=1e-6)
        assert roi == tuple(roic)
    with pytest.raises(InputError, match="no point with a preimage"):
        um.optimal_new_camera_matrix(cam, SIZE, 0.0, undistortion="exact")


def test_fisheye_fold_angle_and_cv2_fisheye_map():
    K = np.array([[250.0, 0, 319.5], [0, 250.0, 239.5], [0, 0, 1]])
    k = np.array([-0.3, 0.0, 0.0, 0.0])
    cam = make_camera(Fisheye(), K, k)
    assert um.injective_angle(cam) == pytest.approx(1 / np.sqrt(0.9), rel=1e-12)
    assert um.injective_angle(make_camera(Fisheye(), K, np.zeros(4))) == pytest.approx(np.pi)
    new_K = K.copy()
    new_K[0, 0] = new_K[1, 1] = 120.0
    mx, my, valid = um.undistortion_map(cam, SIZE, new_K=new_K, dtype=np.float64)
    cx, cy = cv2.fisheye.initUndistortRectifyMap(K, k, np.eye(3), new_K, SIZE, cv2.CV_32FC1)
    assert np.abs(mx.astype(np.float32) - cx)[valid].max() < 1e-3
    err, ok = _subsampled_error(cam, mx, my, new_K)
    v = valid[np.ix_(_V, _U)]
    assert 0.3 < v.mean() < 0.7 and ok[v].all() and err[v].max() <= 1e-6
    sel = np.ix_(_V, _U)
    inside = ((mx >= 0) & (mx <= 639) & (my >= 0) & (my <= 479))[sel]
    beyond = inside & ~v  # beyond the fold: samples of other rays (close ones next to the fold)
    assert beyond.any() and np.median(err[beyond]) > 50


def test_non_radial_fold_boundary_interpolated_in_angle():
    # tangential terms make the fold boundary depend on the direction
    K = FOLD_K
    D = np.array([-0.328, 0.162, 0.004, -0.003, -0.049])
    cam = make_camera(OpenCV(5), K, D)
    assert not um.is_radial(cam) and um.is_radial(make_camera(OpenCV(5), K, FOLD_D))
    phi, r_fold = um.injective_radius(cam, 10.0)
    assert phi.shape == (256,) and np.ptp(r_fold) > 1e-3
    new_K = K.copy()
    new_K[0, 0] = new_K[1, 1] = 200.0
    mx, my, valid = um.undistortion_map(cam, SIZE, new_K=new_K, dtype=np.float64)
    err, ok = _subsampled_error(cam, mx, my, new_K)
    v = valid[np.ix_(_V, _U)]
    assert ok[v].all() and err[v].max() <= 1e-6


def test_remap_bilinear_against_cv2_remap():
    K, D, cam = _reference("pinhole_default")
    image = cv2.imread(str(DATA / "images" / "left01.jpg"), cv2.IMREAD_GRAYSCALE)
    mx, my, valid = um.undistortion_map(cam, SIZE, alpha=1.0)
    ours = um.remap_bilinear(image, mx, my)
    ref = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    assert ours.dtype == np.uint8 and ours.shape == ref.shape
    diff = np.abs(ours.astype(int) - ref.astype(int))
    assert diff[valid].max() <= 2 and diff[valid].mean() < 0.3  # OpenCV's 1/32 px weights
    assert np.all(ours[~valid & ((mx < -1) | (my < -1))] == 0)  # the border value outside
    colour = np.dstack([image, image // 2, 255 - image])
    out = um.remap_bilinear(colour.astype(np.float32), mx, my, border_value=7.0)
    assert out.shape == (480, 640, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out[..., 0][valid], ours[valid], atol=0.5 + 1e-6, rtol=0)
    assert np.all(out[(mx < -1) | (my < -1)] == 7.0)


def test_errors():
    _, _, cam = _reference("pinhole_default")
    with pytest.raises(InputError, match="size"):
        um.undistortion_map(cam, (0, 480))
    with pytest.raises(InputError, match="new_K"):
        um.undistortion_map(cam, SIZE, new_K=np.zeros((3, 3)))
    with pytest.raises(InputError, match="undistortion"):
        um.optimal_new_camera_matrix(cam, SIZE, undistortion="fast")
    fish = make_camera(Fisheye(), FOLD_K, np.zeros(4))
    with pytest.raises(InputError, match="opencv"):
        um.optimal_new_camera_matrix(fish, SIZE, undistortion="opencv")
    M, roi = um.optimal_new_camera_matrix(fish, SIZE, 0.0)  # exact by default
    assert np.isfinite(M).all() and roi[2] > 0
