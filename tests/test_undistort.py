"""Undistortion that says when it fails: a lens that folds over inside the image, the
orientation-preserving branch, and undistort∘distort = id as a property (hypothesis).

All calls undistort 825 points (a 33×25 image grid) so that the compiled Newton loop of each
model is shared with the other test files.
"""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxcal.models import (
    Fisheye,
    OpenCV,
    RationalRadial,
    make_camera,
    normalized_to_pixels,
    pixels_to_normalized,
    solve_inverse,
    undistort,
    undistort_pixels,
)
from jaxcal.models.undistort_batch import NEWTON_STEPS

ROUNDTRIP_TOL_PX = 1e-9  # issue 2
INVERSE_TOL = 1e-12  # normalised units, undistort∘distort on a mild lens
FOLD_MARGIN = 1e-3  # pixels this close (relatively) to the fold's image circle may go either way
W, H = 640, 480
NX, NY = 33, 25
N = NX * NY
K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])


def image_grid():
    u, v = np.meshgrid(np.linspace(-0.5, W - 0.5, NX), np.linspace(-0.5, H - 0.5, NY))
    return np.stack([u, v], -1).reshape(-1, 2)


def miss_px(cam, p, q):
    back = normalized_to_pixels(cam.intrinsics, cam.model.distort(cam.coeffs, jnp.asarray(p)))
    return np.linalg.norm(np.asarray(back) - q, axis=-1)


def test_fold_over_inside_the_image_is_flagged():
    """opencv5 with k1 = -0.5 only: r_d = r(1 + k1 r²) rises to r_d* = (2/3)/√(-3k1) at
    r* = 1/√(-3k1) and falls after. Pixels with r_d > r_d* (inside this 640×480 image, whose
    corners are at r_d = 0.8) have no preimage and must be flagged; every other pixel converges,
    on the branch r < r*, and every converged pixel round-trips."""
    k1 = -0.5
    cam = make_camera(OpenCV(5), K, [k1, 0, 0, 0, 0])
    r_star = 1 / np.sqrt(-3 * k1)
    rd_star = r_star * (1 + k1 * r_star**2)
    q = image_grid()
    rd = np.linalg.norm(np.asarray(pixels_to_normalized(cam.intrinsics, q)), axis=-1)
    assert np.any(rd > rd_star) and np.any(rd < rd_star)
    res = undistort_pixels(cam, q)
    conv = np.asarray(res.converged)
    assert not np.any(conv[rd > rd_star])
    assert np.all(conv[rd < (1 - FOLD_MARGIN) * rd_star])
    assert miss_px(cam, res.p, q)[conv].max() < ROUNDTRIP_TOL_PX
    assert np.linalg.norm(np.asarray(res.p)[conv], axis=-1).max() < r_star
    # the flagged pixels carry a residual that says so
    assert np.all(np.asarray(res.residual)[rd > rd_star] > 1e-6)


def test_newton_stays_on_the_orientation_preserving_branch():
    """A rational lens (k1 = -0.3, k2 = 0.05, k4 = -0.5, k6 = 0.2) folds at r* ≈ 1.02. Just
    inside the fold's image circle each p_d has two preimages, one each side of r*; started from
    p_d, an unguarded Newton iteration lands on the far one (det D' < 0). undistort must return
    the near one, converged."""
    c = np.array([-0.3, 0.05, 0.0, 0.0, 0.0, -0.5, 0.0, 0.2])
    cam = make_camera(OpenCV(8), K, c)
    model = RationalRadial(3, 3, "r2")
    radial = jnp.asarray([-0.3, 0.05, 0.0, -0.5, 0.0, 0.2])
    r = np.linspace(0.0, 3.0, 300001)
    rd = r * np.asarray(model.radial_factor(radial, jnp.asarray(r)))
    i_star = np.argmax(np.diff(rd) <= 0)
    r_star = r[i_star]
    assert 0.9 < r_star < 1.1
    # points on the near branch, r ∈ [0.8 r*, 0.999 r*], in all directions
    rr = np.linspace(0.8, 0.999, NY) * r_star
    ang = np.linspace(-np.pi, np.pi, NX, endpoint=False)
    p_true = np.stack(np.meshgrid(ang, rr), -1).reshape(-1, 2)
    p_true = np.column_stack(
        [p_true[:, 1] * np.cos(p_true[:, 0]), p_true[:, 1] * np.sin(p_true[:, 0])]
    )
    p_d = np.asarray(cam.model.distort(cam.coeffs, jnp.asarray(p_true)))
    res = undistort(cam, p_d)
    assert bool(np.all(res.converged))
    np.testing.assert_allclose(np.asarray(res.p), p_true, rtol=0, atol=1e-9)


def _mild_opencv5(k1, k2, p1, p2):
    return make_camera(OpenCV(5), K, [k1, k2, p1, p2, 0.0])


# d r_d / d r = 1 + 3 k1 r² + 5 k2 r⁴ > 0.3 for r ≤ 0.8 on these ranges: injective on the disc
@settings(max_examples=25, deadline=None)
@given(
    k1=st.floats(-0.3, 0.1),
    k2=st.floats(-0.05, 0.05),
    p1=st.floats(-0.005, 0.005),
    p2=st.floats(-0.005, 0.005),
    seed=st.integers(0, 2**31 - 1),
)
def test_property_undistort_inverts_distort_in_the_field_of_view(k1, k2, p1, p2, seed):
    cam = _mild_opencv5(k1, k2, p1, p2)
    rng = np.random.default_rng(seed)
    r = 0.8 * np.sqrt(rng.uniform(0.0, 1.0, N))
    a = rng.uniform(-np.pi, np.pi, N)
    p = np.column_stack([r * np.cos(a), r * np.sin(a)])
    res = undistort(cam, cam.model.distort(cam.coeffs, jnp.asarray(p)))
    assert bool(np.all(res.converged))
    assert np.abs(np.asarray(res.p) - p).max() < INVERSE_TOL


@settings(max_examples=15, deadline=None)
@given(
    coeffs=st.lists(st.floats(-0.05, 0.05), min_size=6, max_size=6),
    seed=st.integers(0, 2**31 - 1),
)
def test_property_rational_r_undistort_inverts_distort(coeffs, seed):
    """The rational model in r of Heller, Henrion & Pajdla (2014) with small coefficients:
    |L − 1| ≤ 0.2 and monotone r_d on r ≤ 0.8."""
    cam = make_camera(RationalRadial(3, 3, "r"), K, coeffs)
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.55, 0.55, (N, 2))
    res = undistort(cam, cam.model.distort(cam.coeffs, jnp.asarray(p)))
    assert bool(np.all(res.converged))
    assert np.abs(np.asarray(res.p) - p).max() < INVERSE_TOL


def _reference(fun, targets):
    """The safeguarded solver alone (``solve_inverse``, vmapped): the previous exact path."""
    sol = jax.jit(jax.vmap(lambda t: solve_inverse(fun, t)))(jnp.asarray(targets))
    return np.asarray(sol.p), np.asarray(sol.converged)


def _random_pixels_with_border(seed):
    """N pixels: half uniform over the image, half within 2 px of its border."""
    rng = np.random.default_rng(seed)
    q = np.column_stack([rng.uniform(-0.5, W - 0.5, N), rng.uniform(-0.5, H - 0.5, N)])
    edge = rng.integers(0, 4, N // 2)
    t = rng.uniform(0.0, 2.0, N // 2)
    q[: N // 2, 0] = np.where(edge == 0, -0.5 + t, np.where(edge == 1, W - 0.5 - t, q[: N // 2, 0]))
    q[: N // 2, 1] = np.where(edge == 2, -0.5 + t, np.where(edge == 3, H - 0.5 - t, q[: N // 2, 1]))
    return q


def test_batched_path_equals_the_safeguarded_solver():
    """The batched solver (tabulated start, fixed Newton steps, jaxcal.models.undistort_batch)
    against solve_inverse on random pixels, border included, of a rational lens with tangential
    terms that folds inside the image (r* ≈ 1.02, the image corners at r_d ≈ 0.8 of a 500 px
    focal length seen with f = 300 px): the same flags, the same points to 1e-9 px, every
    converged point re-projecting to 1e-9 px, the flagged ones without a preimage on the
    branch, and the fast path (no fallback iterations) taken by the points far from the fold."""
    c = np.array([-0.3, 0.05, 0.0008, -0.0005, 0.0, -0.5, 0.0, 0.2])
    cam = make_camera(OpenCV(8), [[300.0, 0, 319.5], [0, 300.0, 239.5], [0, 0, 1]], c)
    q = _random_pixels_with_border(7)
    res = undistort_pixels(cam, q)
    conv = np.asarray(res.converged)
    pd = np.asarray(pixels_to_normalized(cam.intrinsics, jnp.asarray(q)))
    p_ref, conv_ref = _reference(lambda x: cam.model.distort(cam.coeffs, x), pd)
    assert 0 < conv.sum() < N  # some pixels lie beyond the fold's image
    np.testing.assert_array_equal(conv, conv_ref)
    assert np.abs(np.asarray(res.p) - p_ref)[conv].max() * 300.0 < ROUNDTRIP_TOL_PX
    assert miss_px(cam, res.p, q)[conv].max() < ROUNDTRIP_TOL_PX
    assert np.all(np.asarray(res.residual)[~conv] > 1e-6)
    fast = np.asarray(res.iterations) == NEWTON_STEPS
    assert fast[conv].mean() > 0.9


def test_batched_fisheye_equals_the_safeguarded_solver():
    """The fisheye θ equation, batched, against solve_inverse on (θ_d(θ), 0): k1 = −0.3 folds at
    θ* = 60.4°, inside this image with f = 250 px; pixels beyond θ_d(θ*) are flagged."""
    k = np.array([-0.3, 0.0, 0.0, 0.0])
    cam = make_camera(Fisheye(), [[250.0, 0, 319.5], [0, 250.0, 239.5], [0, 0, 1]], k)
    q = _random_pixels_with_border(8)
    res = undistort_pixels(cam, q)
    conv = np.asarray(res.converged)
    rd = np.linalg.norm(np.asarray(pixels_to_normalized(cam.intrinsics, jnp.asarray(q))), axis=-1)
    theta_ref, conv_ref = _reference(
        lambda x: jnp.stack([Fisheye.theta_d(cam.coeffs, x[0]), x[1]]),
        np.column_stack([rd, np.zeros_like(rd)]),
    )
    conv_ref = conv_ref & (theta_ref[:, 0] < 0.5 * np.pi)
    assert 0 < conv.sum() < N
    np.testing.assert_array_equal(conv, conv_ref)
    p_ref = np.asarray(pixels_to_normalized(cam.intrinsics, jnp.asarray(q)))
    p_ref = p_ref * (np.tan(theta_ref[:, 0]) / np.where(rd > 0, rd, 1.0))[:, None]
    assert np.abs(np.asarray(res.p) - p_ref)[conv].max() * 250.0 < ROUNDTRIP_TOL_PX
    assert miss_px(cam, res.p, q)[conv].max() < ROUNDTRIP_TOL_PX


def test_radial_lens_with_an_accurate_start_takes_one_newton_step():
    """A mild fisheye lens (the one of benchmarks/bench_models.py): the fitted start is within
    1e-10 of the inverse, so one Newton step settles every point (iterations = 1) and the
    result is the known undistorted point to 1e-9 px (rays drawn up to 55° off axis)."""
    k = np.array([-0.02, 0.003, -0.001, 0.0002])
    cam = make_camera(Fisheye(), K, k)
    rng = np.random.default_rng(9)
    theta = np.radians(55.0) * np.sqrt(rng.uniform(0.0, 1.0, N))
    a = rng.uniform(-np.pi, np.pi, N)
    p = np.tan(theta)[:, None] * np.column_stack([np.cos(a), np.sin(a)])
    q = np.asarray(normalized_to_pixels(cam.intrinsics, cam.model.distort(cam.coeffs, p)))
    res = undistort_pixels(cam, q)
    assert bool(np.all(res.converged))
    np.testing.assert_array_equal(np.asarray(res.iterations), 1)
    assert np.abs(np.asarray(res.p) - p).max() * K[0, 0] < ROUNDTRIP_TOL_PX
