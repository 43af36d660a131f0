"""Camera models against OpenCV: ``cv2.projectPoints``, ``cv2.fisheye.projectPoints``,
``cv2.undistortPoints`` and ``cv2.fisheye.undistortPoints`` on random parameters and points,
and a lens where OpenCV's ``undistortPoints`` silently returns wrong points while jaxcal does not.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.models import (
    Fisheye,
    OpenCV,
    RationalRadial,
    make_camera,
    model_from_name,
    normalized_to_pixels,
    project,
    undistort_pixels,
)

cv2 = pytest.importorskip("cv2")

PROJECT_TOL_PX = 1e-9  # issue 2: project equals OpenCV to 1e-9 px
ROUNDTRIP_TOL_PX = 1e-9
# cv2.undistortPoints iterates a fixed point to its own tolerance; with EPS = 1e-15 px it
# reaches ~1e-12 px on mild lenses, so 1e-8 px is a comparison, not a tight bound.
UNDISTORT_VS_CV_TOL_PX = 1e-8
OPENCV_WRONG_PX = 1.0  # an OpenCV answer is called wrong when it misses q by more than this
N_TRIALS = 3
N_POINTS = 200
W, H = 640, 480
TIGHT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-15)

project_jit = jax.jit(project)


def random_K(rng):
    fx = rng.uniform(400.0, 900.0)
    return np.array(
        [
            [fx, 0.0, rng.uniform(300.0, 340.0)],
            [0.0, fx * rng.uniform(0.95, 1.05), rng.uniform(220.0, 260.0)],
            [0.0, 0.0, 1.0],
        ]
    )


def random_opencv_coeffs(rng, n):
    """Moderate random coefficients in OpenCV's order k1 k2 p1 p2 k3 k4 k5 k6 s1..s4 τx τy."""
    c = np.array(
        [
            rng.uniform(-0.4, 0.2),
            rng.uniform(-0.1, 0.1),
            rng.uniform(-0.01, 0.01),
            rng.uniform(-0.01, 0.01),
            rng.uniform(-0.05, 0.05),
            rng.uniform(-0.2, 0.2),
            rng.uniform(-0.05, 0.05),
            rng.uniform(-0.02, 0.02),
            *rng.uniform(-0.01, 0.01, 4),
            *rng.uniform(-0.05, 0.05, 2),
        ]
    )
    return c[:n]


def random_points(rng, n, half_angle_deg=40.0):
    z = rng.uniform(0.5, 5.0, n)
    t = np.tan(np.radians(half_angle_deg))
    return np.column_stack([rng.uniform(-t, t, n) * z, rng.uniform(-t, t, n) * z, z])


def image_grid(nx=33, ny=25):
    u, v = np.meshgrid(np.linspace(-0.5, W - 0.5, nx), np.linspace(-0.5, H - 0.5, ny))
    return np.stack([u, v], -1).reshape(-1, 2)


@pytest.mark.parametrize("n", [4, 5, 8, 12, 14])
def test_project_equals_cv2_projectPoints(n):
    rng = np.random.default_rng(100 + n)
    worst = 0.0
    for _ in range(N_TRIALS):
        K, c = random_K(rng), random_opencv_coeffs(rng, n)
        pts = random_points(rng, N_POINTS)
        cam = make_camera(OpenCV(n), K, c)
        ours = np.asarray(project_jit(cam, pts))
        ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, c)
        worst = max(worst, np.abs(ours - ref[:, 0]).max())
    assert worst < PROJECT_TOL_PX, worst


def test_project_equals_cv2_fisheye_projectPoints():
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(N_TRIALS):
        K = random_K(rng)
        alpha = rng.uniform(-0.01, 0.01)
        K[0, 1] = alpha * K[0, 0]  # ours: s = α·fx (docs/conventions.md)
        c = rng.uniform(-0.05, 0.05, 4)
        # cv2.fisheye works from X/Z, so it is defined for Z > 0 only: up to 80° off axis here
        pts = random_points(rng, N_POINTS, half_angle_deg=80.0)
        cam = make_camera(Fisheye(), K, c)
        ours = np.asarray(project_jit(cam, pts))
        K_cv = K.copy()
        K_cv[0, 1] = 0.0
        ref, _ = cv2.fisheye.projectPoints(
            pts[:, None], np.zeros(3), np.zeros(3), K_cv, c, alpha=alpha
        )
        worst = max(worst, np.abs(ours - ref[:, 0]).max())
    assert worst < PROJECT_TOL_PX, worst


@pytest.mark.parametrize(
    "name,degrees,embed",
    [
        # polynomial-r2 of degree ≤ 3 is OpenCV's k1 k2 k3 with p1 = p2 = 0
        ("polynomial-r2", (3, 0), lambda c: [c[0], c[1], 0, 0, c[2]]),
        # rational-r2 3/3 is OpenCV's rational model with p1 = p2 = 0
        ("rational-r2", (3, 3), lambda c: [c[0], c[1], 0, 0, c[2], c[3], c[4], c[5]]),
    ],
)
def test_radial_r2_families_equal_cv2(name, degrees, embed):
    rng = np.random.default_rng(11)
    model = model_from_name(name, *degrees) if degrees[1] else model_from_name(name, degrees[0])
    worst = 0.0
    for _ in range(N_TRIALS):
        K = random_K(rng)
        c = rng.uniform(-0.1, 0.1, model.n_coeffs)
        pts = random_points(rng, N_POINTS)
        ours = np.asarray(project_jit(make_camera(model, K, c), pts))
        ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, np.array(embed(c), float))
        worst = max(worst, np.abs(ours - ref[:, 0]).max())
    assert worst < PROJECT_TOL_PX, worst


@pytest.mark.parametrize("n", [5, 8])
def test_undistort_equals_cv2_undistortPoints_tight(n):
    rng = np.random.default_rng(200 + n)
    K = random_K(rng)
    c = random_opencv_coeffs(rng, n) * 0.5  # mild: OpenCV's fixed point converges everywhere
    cam = make_camera(OpenCV(n), K, c)
    q = image_grid()
    res = undistort_pixels(cam, q)
    assert bool(np.all(res.converged))
    ref = cv2.undistortPoints(q[:, None], K, c, None, None, None, TIGHT)[:, 0]
    err_px = np.abs(np.asarray(res.p) - ref).max() * K[0, 0]
    assert err_px < UNDISTORT_VS_CV_TOL_PX, err_px


def test_fisheye_undistort_equals_cv2_fisheye_undistortPoints():
    rng = np.random.default_rng(5)
    K = random_K(rng)
    c = rng.uniform(-0.02, 0.02, 4)
    cam = make_camera(Fisheye(), K, c)
    q = image_grid()
    res = undistort_pixels(cam, q)
    assert bool(np.all(res.converged))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
    ref = cv2.fisheye.undistortPoints(q[:, None], K, c, criteria=crit)[:, 0]
    err_px = np.abs(np.asarray(res.p) - ref).max() * K[0, 0]
    assert err_px < UNDISTORT_VS_CV_TOL_PX, err_px


def _miss_px(cam, p, q):
    """|K D(p) − q| in pixels (NaN, e.g. a NaN answer, counts as a miss of inf)."""
    back = np.asarray(
        normalized_to_pixels(cam.intrinsics, cam.model.distort(cam.coeffs, jnp.asarray(p)))
    )
    return np.nan_to_num(np.linalg.norm(back - q, axis=-1), nan=np.inf)


def test_cv2_default_undistortPoints_is_silently_wrong_jaxcal_is_right():
    """A strong barrel lens (k1 = -0.4, k2 = 0.1), injective on the whole image: every pixel
    has a preimage. OpenCV's default criteria (5 fixed-point iterations, no check) return points
    several pixels off in the corners, without a word; jaxcal hits every pixel."""
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    c = np.array([-0.4, 0.1, 0.0, 0.0, 0.0])
    cam = make_camera(OpenCV(5), K, c)
    q = image_grid()
    ref = cv2.undistortPoints(q[:, None], K, c)[:, 0]
    assert np.all(np.isfinite(ref))  # nothing in OpenCV's answer tells the bad points apart
    assert _miss_px(cam, ref, q).max() > OPENCV_WRONG_PX
    res = undistort_pixels(cam, q)
    assert bool(np.all(res.converged))
    assert _miss_px(cam, res.p, q).max() < ROUNDTRIP_TOL_PX


def _good_branch_image_radius(model, coeffs, r_max=3.0, n=200001):
    """Largest distorted radius reached on the orientation-preserving branch of a radial model:
    max of r·L(r) over [0, r*], r* the first zero of d(rL)/dr (dense 1-D scan)."""
    r = np.linspace(0.0, r_max, n)
    rd = r * np.asarray(model.radial_factor(jnp.asarray(coeffs), jnp.asarray(r)))
    drd = np.diff(rd)
    stop = np.argmax(drd <= 0) if np.any(drd <= 0) else len(drd)
    return rd[: stop + 1].max()


def test_cv2_tight_undistortPoints_is_silently_wrong_on_a_rational_lens():
    """A strong rational lens (k1 = -0.3, k2 = 0.05, k4 = -0.5, k6 = 0.2, f = 300 px) folds over
    inside the image. Even with tight criteria (1000 iterations, EPS 1e-15) OpenCV returns
    finite, wrong points near the fold where a preimage exists, and finite points where none
    exists. jaxcal finds the preimage on the orientation-preserving branch or flags the pixel."""
    K = np.array([[300.0, 0, 319.5], [0, 300.0, 239.5], [0, 0, 1]])
    c = np.array([-0.3, 0.05, 0.0, 0.0, 0.0, -0.5, 0.0, 0.2])
    cam = make_camera(OpenCV(8), K, c)
    q = image_grid()
    rd = np.linalg.norm((q - K[:2, 2]) / 300.0, axis=-1)
    rd_max = _good_branch_image_radius(
        RationalRadial(3, 3, "r2"), [-0.3, 0.05, 0.0, -0.5, 0.0, 0.2]
    )
    has_preimage = rd < rd_max
    assert 0 < has_preimage.sum() < len(q)  # the fold lies inside the image

    ref = cv2.undistortPoints(q[:, None], K, c, None, None, None, TIGHT)[:, 0]
    cv_miss = _miss_px(cam, ref, q)
    assert np.any(has_preimage & (cv_miss > OPENCV_WRONG_PX))  # wrong though a preimage exists

    res = undistort_pixels(cam, q)
    conv = np.asarray(res.converged)
    ours_miss = _miss_px(cam, res.p, q)
    assert ours_miss[conv].max() < ROUNDTRIP_TOL_PX
    assert not np.any(conv & ~has_preimage)
    # every pixel with a preimage (away from the fold's image circle itself) converges
    assert np.all(conv[rd < (1 - 1e-3) * rd_max])
