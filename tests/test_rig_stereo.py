"""Stereo products (jaxcal.rig.stereo) against OpenCV: the stored Bumblebee2 references,
cv2.stereoRectify on random rigs, cv2.initUndistortRectifyMap, rectified corner pairs, YAML."""

import json
import types

import numpy as np
import pytest
from conftest import BUNDLED_DATA

from jaxcal import InputError
from jaxcal.geometry import so3
from jaxcal.models import Fisheye, OpenCV, make_camera, model_from_name
from jaxcal.rig.stereo import (
    ZERO_DISPARITY,
    essential_fundamental,
    fisheye_stereo_rectify,
    read_stereo_yaml,
    rectification_maps,
    rectify_pair,
    rectify_points,
    stereo_rectify,
    undistort_points_fixed_point,
    vertical_disparity,
    write_stereo_yaml,
)

SET = BUNDLED_DATA / "stereo_bumblebee2_chess"
FITS = ("pinhole_default_fix_intrinsic", "pinhole_default_joint")
SIZE = (640, 480)
TOL = 1e-6  # relative, norm-wise per matrix


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _fit(key: str) -> dict:
    d = json.loads((SET / "opencv_reference.json").read_text())["stereo"][key]
    names = ("K_left", "dist_left", "K_right", "dist_right", "R_right_left", "T_right_left")
    out = {k: np.asarray(d[k], np.float64) for k in names + ("E", "F")}
    out["rectify"] = {k: np.asarray(v, np.float64) for k, v in d["rectify"].items()}
    return out


def _pair(fit: dict):
    return (fit["K_left"], fit["dist_left"], fit["K_right"], fit["dist_right"])


@pytest.mark.parametrize("key", FITS)
def test_bumblebee_products_equal_the_opencv_reference(key):
    fit = _fit(key)
    K1, D1, K2, D2 = _pair(fit)
    R, T = fit["R_right_left"], fit["T_right_left"]
    E, F = essential_fundamental(K1, K2, R, T)
    assert _rel(E, fit["E"]) < TOL
    assert _rel(F, fit["F"]) < TOL
    assert F[2, 2] == 1.0
    rect = stereo_rectify(K1, D1, K2, D2, SIZE, R, T)  # OpenCV's defaults: alpha -1, zero disp.
    for name in ("R1", "R2", "P1", "P2", "Q"):
        assert _rel(getattr(rect, name), fit["rectify"][name]) < TOL, name
    # the products are what they claim: rotations, a baseline along x, Q inverts P2
    for Ri in (rect.R1, rect.R2):
        np.testing.assert_allclose(Ri @ Ri.T, np.eye(3), atol=1e-12)
    t_rect = rect.R2 @ T
    np.testing.assert_allclose(t_rect[1:], 0.0, atol=1e-12)
    X = np.array([0.1, -0.05, 2.0])  # a point in rectified frame 1
    q1, q2 = rect.P1 @ np.append(X, 1), rect.P2 @ np.append(X, 1)
    u1, u2 = q1[:2] / q1[2], q2[:2] / q2[2]
    h = rect.Q @ np.array([u1[0], u1[1], u1[0] - u2[0], 1.0])
    np.testing.assert_allclose(h[:3] / h[3], X, rtol=1e-10)


def _random_rig(seed: int):
    """A plausible random stereo rig and stereoRectify options (seeded)."""
    rng = np.random.default_rng(seed)
    size = [(640, 480), (800, 600), (1280, 720)][seed % 3]
    Ks, Ds = [], []
    n = (5, 8)[seed % 2]
    for _ in range(2):
        f = rng.uniform(450, 1100)
        K = np.array(
            [
                [f, 0, size[0] / 2 + rng.uniform(-20, 20)],
                [0, f * rng.uniform(0.98, 1.02), size[1] / 2 + rng.uniform(-20, 20)],
                [0, 0, 1],
            ]
        )
        D = np.zeros(n)
        D[:5] = [rng.uniform(-0.35, 0.1), rng.uniform(-0.05, 0.15), *rng.normal(0, 1e-3, 2), 0.0]
        D[4] = rng.uniform(-0.05, 0.05)
        if n == 8:
            D[5:] = [rng.uniform(0.0, 0.3), rng.uniform(-0.02, 0.05), rng.uniform(-0.01, 0.01)]
        Ks.append(K)
        Ds.append(D)
    R = np.asarray(so3.exp(rng.normal(0, 0.03, 3)))
    vertical = seed % 4 == 3
    b = rng.uniform(0.05, 0.5) * rng.choice([-1.0, 1.0])
    small = rng.normal(0, 0.01 * abs(b), 2)
    T = np.array([small[0], b, small[1]]) if vertical else np.array([b, small[0], small[1]])
    alpha = (-1.0, 0.0, 0.5, 1.0)[seed % 4]
    flags = (0, ZERO_DISPARITY)[(seed // 2) % 2]
    new_size = ((0, 0), (size[0] + 160, size[1] + 120))[(seed // 3) % 2]
    return Ks[0], Ds[0], Ks[1], Ds[1], size, R, T, alpha, flags, new_size


@pytest.mark.parametrize("seed", range(12))
def test_stereo_rectify_equals_cv2_on_random_rigs(seed):
    cv2 = pytest.importorskip("cv2")
    K1, D1, K2, D2, size, R, T, alpha, flags, new_size = _random_rig(seed)
    want = cv2.stereoRectify(
        K1, D1, K2, D2, size, R, T.reshape(3, 1), flags=flags, alpha=alpha, newImageSize=new_size
    )
    got = stereo_rectify(K1, D1, K2, D2, size, R, T, alpha, flags, new_size)
    for name, a, b in zip(("R1", "R2", "P1", "P2", "Q"), got[:5], want[:5], strict=True):
        assert _rel(a, b) < TOL, (name, _rel(a, b))
    for roi, ref in ((got.roi1, want[5]), (got.roi2, want[6])):
        # a rectangle edge at an exact integer may round either way (ties at 1e-15 relative)
        assert np.abs(np.subtract(roi, ref)).max() <= 1, (roi, ref)
    axis = 1 if seed % 4 == 3 else 0
    assert got.P2[axis, 3] != 0 and got.P2[1 - axis, 3] == 0


def test_stereo_rectify_other_coefficient_counts_and_rvec_input():
    cv2 = pytest.importorskip("cv2")
    K1, D1, K2, D2, size, R, T, *_ = _random_rig(4)
    rng = np.random.default_rng(7)
    D12 = np.concatenate([D1[:5], [0.05, 0.0, 0.01], rng.normal(0, 1e-3, 4)])
    for d1, d2 in ((D1[:4], np.zeros(0)), (D12, D2[:5]), (np.append(D12, [0.0, 0.0]), None)):
        want = cv2.stereoRectify(K1, d1, K2, d2, size, R, T.reshape(3, 1), alpha=0.3)
        got = stereo_rectify(K1, d1, K2, d2, size, np.asarray(so3.log(R)), T, alpha=0.3)
        for a, b in zip(got[:5], want[:5], strict=True):
            assert _rel(a, b) < TOL


def _random_fisheye_rig(seed: int):
    rng = np.random.default_rng(100 + seed)
    size = [(640, 480), (1280, 800), (753, 481)][seed % 3]
    Ks, Ds = [], []
    for _ in range(2):
        f = rng.uniform(250, 450)
        c = np.array(size) / 2 + rng.uniform(-10, 10, 2)
        Ks.append(np.array([[f, 0, c[0]], [0, f * rng.uniform(0.99, 1.01), c[1]], [0, 0, 1]]))
        Ds.append(
            [rng.uniform(-0.05, 0.1), rng.uniform(-0.02, 0.02), *rng.uniform(-1, 1, 2) * 1e-3]
        )
    R = np.asarray(so3.exp(rng.normal(0, 0.03, 3)))
    T = np.array([rng.choice([-1.0, 1.0]) * rng.uniform(0.05, 0.3), *rng.normal(0, 0.003, 2)])
    flags = (0, ZERO_DISPARITY)[seed % 2]
    balance, fov_scale = (0.0, 0.5, 1.0, 0.3)[seed % 4], (1.0, 1.3, 0.8)[seed % 3]
    new_size = ((0, 0), (800, 600))[(seed // 2) % 2]
    D1, D2 = np.array(Ds[0]), np.array(Ds[1])
    return Ks[0], D1, Ks[1], D2, size, R, T, flags, new_size, balance, fov_scale


@pytest.mark.parametrize("seed", range(6))
def test_fisheye_stereo_rectify_equals_cv2_fisheye(seed):
    cv2 = pytest.importorskip("cv2")
    K1, D1, K2, D2, size, R, T, flags, new_size, balance, fov_scale = _random_fisheye_rig(seed)
    want = cv2.fisheye.stereoRectify(
        K1, D1, K2, D2, size, R, T.reshape(3, 1), flags, newImageSize=new_size,
        balance=balance, fov_scale=fov_scale,
    )  # fmt: skip
    got = fisheye_stereo_rectify(K1, D1, K2, D2, size, R, T, flags, new_size, balance, fov_scale)
    for name, a, b in zip(("R1", "R2", "P1", "P2", "Q"), got[:5], want[:5], strict=True):
        assert _rel(a, b) < TOL, (name, _rel(a, b))


def test_fixed_point_undistortion_is_opencvs():
    cv2 = pytest.importorskip("cv2")
    K1, D1, *_ = _random_rig(1)
    q = np.random.default_rng(3).uniform([0, 0], [640, 480], (50, 2))
    R = np.asarray(so3.exp([0.01, -0.02, 0.005]))
    P = np.array([[500.0, 0, 300, 0], [0, 500, 250, 0], [0, 0, 1, 0]])
    want = cv2.undistortPoints(q[:, None, :], K1, D1, R=R, P=P)[:, 0]
    got = undistort_points_fixed_point(q, K1, D1, R, P)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)


def test_bad_input_is_refused():
    K1, D1, K2, D2, size, R, T, *_ = _random_rig(0)
    with pytest.raises(InputError, match="tilted"):
        stereo_rectify(K1, np.r_[D1, np.zeros(7), 0.01, 0.0], K2, D2, size, R, T)
    with pytest.raises(InputError, match="D2: expected 0, 4, 5, 8, 12 or 14"):
        stereo_rectify(K1, D1, K2, np.zeros(6), size, R, T)
    with pytest.raises(InputError, match="baseline is zero"):
        stereo_rectify(K1, D1, K2, D2, size, R, np.zeros(3))
    with pytest.raises(InputError, match="T: expected shape"):
        essential_fundamental(K1, K2, R, np.zeros(4))


def _cameras(key: str = "pinhole_default_joint"):
    fit = _fit(key)
    K1, D1, K2, D2 = _pair(fit)
    return make_camera(OpenCV(5), K1, D1), make_camera(OpenCV(5), K2, D2), fit


def test_rectify_pair_of_cameras_and_calibrations():
    cam1, cam2, fit = _cameras()
    R, T = fit["R_right_left"], fit["T_right_left"]
    want = stereo_rectify(*_pair(fit), SIZE, R, T, alpha=0.0, flags=0)
    got = rectify_pair(cam1, cam2, R, T, image_size=SIZE, alpha=0.0, zero_disparity=False)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
    cal1 = types.SimpleNamespace(camera=cam1, image_size=SIZE)  # duck-typed Calibration
    cal2 = types.SimpleNamespace(camera=cam2, image_size=SIZE)
    np.testing.assert_array_equal(rectify_pair(cal1, cal2, R, T).P2, stereo_rectify(
        *_pair(fit), SIZE, R, T).P2)  # fmt: skip
    with pytest.raises(InputError, match="image_size"):
        rectify_pair(cam1, cam2, R, T)
    with pytest.raises(InputError, match="image_size"):
        rectify_pair(cal1, cal2, R, T, image_size=(800, 600))
    fish = make_camera(Fisheye(), fit["K_left"], [0.01, 0.0, 0.0, 0.0])
    with pytest.raises(InputError, match="not one of each"):
        rectify_pair(fish, cam2, R, T, image_size=SIZE)
    fish2 = make_camera(Fisheye(), fit["K_right"], [0.02, 0.0, 0.0, 0.0])
    got = rectify_pair(fish, fish2, R, T, image_size=SIZE, balance=0.5, zero_disparity=False)
    want = fisheye_stereo_rectify(
        fit["K_left"], [0.01, 0, 0, 0], fit["K_right"], [0.02, 0, 0, 0], SIZE, R, T, 0,
        balance=0.5,
    )  # fmt: skip
    for a, b in zip(got[:5], want[:5], strict=True):
        np.testing.assert_array_equal(a, b)
    assert got.roi1 is None and got.roi2 is None
    rational = make_camera(model_from_name("rational-r2"), fit["K_left"])
    with pytest.raises(InputError, match="rational-r2"):
        rectify_pair(cam1, rational, R, T, image_size=SIZE)
    K_skew = fit["K_left"].copy()
    K_skew[0, 1] = 0.5
    skewed = make_camera(OpenCV(5), K_skew, fit["dist_left"])
    with pytest.raises(InputError, match="skew"):
        rectify_pair(skewed, cam2, R, T, image_size=SIZE)


def test_rectification_maps_equal_cv2_initUndistortRectifyMap():
    cv2 = pytest.importorskip("cv2")
    cam1, cam2, fit = _cameras()
    R, T = fit["R_right_left"], fit["T_right_left"]
    rect = stereo_rectify(*_pair(fit), SIZE, R, T, alpha=0.0)
    for cam, K, D, Ri, Pi in (
        (cam1, fit["K_left"], fit["dist_left"], rect.R1, rect.P1),
        (cam2, fit["K_right"], fit["dist_right"], rect.R2, rect.P2),
    ):
        mx, my = rectification_maps(cam, Ri, Pi, SIZE)
        wx, wy = cv2.initUndistortRectifyMap(K, D, Ri, Pi, SIZE, cv2.CV_32FC1)
        assert mx.dtype == np.float32 and mx.shape == (SIZE[1], SIZE[0])
        assert max(np.abs(mx - wx).max(), np.abs(my - wy).max()) < 1e-3


def test_rectification_maps_fisheye_equal_cv2_fisheye():
    cv2 = pytest.importorskip("cv2")
    K = np.array([[300.0, 0, 320], [0, 301, 240], [0, 0, 1]])
    D = np.array([0.05, -0.01, 0.003, -0.0005])
    cam = make_camera(Fisheye(), K, D)
    R = np.asarray(so3.exp([0.02, -0.03, 0.01]))
    P = np.array([[200.0, 0, 320], [0, 200, 240], [0, 0, 1]])
    mx, my = rectification_maps(cam, R, P, SIZE)
    wx, wy = cv2.fisheye.initUndistortRectifyMap(K, D, R, P, SIZE, cv2.CV_32FC1)
    assert max(np.abs(mx - wx).max(), np.abs(my - wy).max()) < 1e-3


def _corner_pairs():
    left = json.loads((SET / "corners_left.json").read_text())["images"]
    right = {v["file"].replace("right", ""): v for v in json.loads(
        (SET / "corners_right.json").read_text())["images"]}  # fmt: skip
    q1, q2 = [], []
    for view in left:
        other = right.get(view["file"].replace("left", ""))
        if other is not None:
            q1.append(view["image_points"])
            q2.append(other["image_points"])
    return np.asarray(q1, np.float64), np.asarray(q2, np.float64)


def test_rectified_bumblebee_corners_have_no_vertical_disparity():
    cam1, cam2, fit = _cameras()
    rect = stereo_rectify(*_pair(fit), SIZE, fit["R_right_left"], fit["T_right_left"])
    q1, q2 = _corner_pairs()
    assert q1.shape == q2.shape == (11, 24, 2)
    r1, ok1 = rectify_points(cam1, q1, rect.R1, rect.P1)
    r2, ok2 = rectify_points(cam2, q2, rect.R2, rect.P2)
    assert ok1.all() and ok2.all()
    dy = vertical_disparity(r1, r2)
    assert dy.shape == (11, 24)
    assert np.median(np.abs(dy)) < 0.1
    assert np.all(r1[..., 0] - r2[..., 0] > 0)  # positive disparity: the left view sees it right


def test_stereo_yaml_round_trip_and_cv2_reads_it(tmp_path):
    cv2 = pytest.importorskip("cv2")
    fit = _fit("pinhole_default_joint")
    K1, D1, K2, D2 = _pair(fit)
    R, T = fit["R_right_left"], fit["T_right_left"]
    E, F = essential_fundamental(K1, K2, R, T)
    rect = stereo_rectify(K1, D1, K2, D2, SIZE, R, T)
    path = tmp_path / "stereo.yml"
    write_stereo_yaml(path, K1, D1, K2, D2, R, T, E, F, *rect[:5], SIZE)
    want = dict(M1=K1, D1=D1, M2=K2, D2=D2, R=R, T=T, E=E, F=F, R1=rect.R1, R2=rect.R2,
                P1=rect.P1, P2=rect.P2, Q=rect.Q)  # fmt: skip
    for use_cv2 in (False, True):
        got = read_stereo_yaml(path, use_cv2=use_cv2)
        assert got["image_size"] == SIZE
        for name, value in want.items():
            np.testing.assert_array_equal(got[name], value, err_msg=name)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        assert fs.getNode("M1").mat().shape == (3, 3)
        assert fs.getNode("D1").mat().shape == (1, 5)
        assert fs.getNode("T").mat().shape == (3, 1)
        np.testing.assert_array_equal(fs.getNode("Q").mat(), rect.Q)
        assert int(fs.getNode("image_width").real()) == SIZE[0]
    finally:
        fs.release()
    with pytest.raises(InputError):
        write_stereo_yaml(path, K1, D1, K2, D2, R, T, E, F, rect.R1, rect.R2, rect.P1,
                          rect.P2[:, :3], rect.Q, SIZE)  # fmt: skip
