"""Transformations of the camera models: jacfwd = jacrev = central finite differences for
``project`` (points, intrinsics, coefficients) and ``undistort`` (implicit gradient, p_d and
coefficients); finite, exact derivatives on the optical axis; jit = eager; vmap = loop; leading
batch axes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.models import Camera, make_camera, model_from_name, project, undistort

FD_RTOL = 1e-6  # issue 2: central differences agree to rtol 1e-6
FD_STEP = 1e-5  # relative step: truncation ~1e-10, round-off ~1e-8 on the smallest columns
AD_RTOL = 1e-10  # forward against reverse mode: same derivative, other rounding
AXIS_TOL = 1e-12
JIT_TOL = 1e-12  # jit may fuse and reorder floating-point operations

K = np.array([[500.0, 1.5, 320.0], [0.0, 510.0, 241.0], [0.0, 0.0, 1.0]])  # with skew

# (name, num_degree, den_degree, coefficients): every family, moderate coefficients
LENSES = {
    "pinhole": ("pinhole", None, None, []),
    "opencv4": ("opencv4", None, None, [-0.2, 0.05, 0.002, -0.001]),
    "opencv5": ("opencv5", None, None, [-0.25, 0.07, 0.001, -0.002, -0.02]),
    "opencv8": ("opencv8", None, None, [-0.3, 0.1, 0.001, 0.002, 0.01, -0.1, 0.05, 0.01]),
    "opencv12": (
        "opencv12", None, None,
        [-0.3, 0.1, 0.001, 0.002, 0.01, -0.1, 0.05, 0.01, 0.002, -0.001, 0.001, 0.0005],
    ),
    "opencv14": (
        "opencv14", None, None,
        [-0.3, 0.1, 0.001, 0.002, 0.01, -0.1, 0.05, 0.01, 0.002, -0.001, 0.001, 0.0005,
         0.02, -0.03],
    ),
    "rational-r": ("rational-r", None, None, [-0.1, -0.05, 0.02, -0.08, 0.03, -0.01]),
    "rational-r2-2-2": ("rational-r2", 2, 2, [-0.2, 0.03, 0.05, -0.01]),
    "polynomial-r": ("polynomial-r", None, None, [0.05, -0.2, 0.04]),
    "polynomial-r2-4": ("polynomial-r2", 4, None, [-0.2, 0.05, -0.01, 0.002]),
    "division": ("division", None, None, [-0.2]),
    "fisheye": ("fisheye", None, None, [-0.02, 0.003, -0.001, 0.0002]),
}  # fmt: skip
# D'(0) = I for every model but the tilted sensor
IDENTITY_AT_AXIS = [k for k in LENSES if k != "opencv14"]
# undistort's implicit derivatives: the 2-D Newton with tangential terms, the |p|-based rational
# model and the fisheye's 1-D θ solve (each a separate compile of the Newton loop, ~3 s)
UNDISTORT_AD = ["opencv8", "rational-r", "fisheye"]

# the first point of each set lies on the optical axis (r = 0)
P_CAM = np.array([[0.0, 0.0, 2.0], [0.3, -0.2, 1.5], [-0.5, 0.4, 2.0], [-0.7, -0.5, 3.0]])
P_D = np.array([[0.0, 0.0], [0.3, -0.2], [-0.45, 0.35], [0.05, 0.6]])


project_jit = jax.jit(project)


def camera(key):
    name, n, m, c = LENSES[key]
    return make_camera(model_from_name(name, n, m), K, c)


def project_flat(model):
    """θ = (p_cam (4·3), intrinsics (5), coeffs) → pixels (4·2)."""

    def f(theta):
        pts = theta[:12].reshape(4, 3)
        return project(Camera(theta[12:17], theta[17:], model), pts).ravel()

    return f


def undistort_flat(model, intrinsics):
    """θ = (p_d (4·2), coeffs) → undistorted normalised points (4·2)."""

    def f(theta):
        pts = theta[:8].reshape(4, 2)
        return undistort(Camera(intrinsics, theta[8:], model), pts).p.ravel()

    return f


def central_differences(f, theta, batched=False):
    """Central differences of f at θ, column i with step FD_STEP·max(1, |θ_i|). ``batched``:
    evaluate all 2·dim perturbed points in one ``jit(vmap(f))`` call (one small compile)."""
    theta = np.asarray(theta, float)
    h = FD_STEP * np.maximum(1.0, np.abs(theta))
    steps = np.diag(h)
    points = np.concatenate([theta + steps, theta - steps])
    if batched:
        values = np.asarray(jax.jit(jax.vmap(f))(jnp.asarray(points)))
    else:
        values = np.stack([np.asarray(f(jnp.asarray(x))) for x in points])
    n = theta.size
    return ((values[:n] - values[n:]) / (2 * h[:, None])).T


def assert_jac_close(J, J_ref, rtol):
    """Entry-wise, relative to the largest entry of the column (derivative entries that are
    exactly zero, e.g. ∂v/∂fx, are compared on the column's scale)."""
    J, J_ref = np.asarray(J), np.asarray(J_ref)
    assert np.all(np.isfinite(J))
    scale = np.maximum(np.abs(J_ref).max(axis=0, keepdims=True), 1e-300)
    err = np.abs(J - J_ref) / scale
    assert err.max() <= rtol, (err.max(), np.unravel_index(err.argmax(), err.shape))


@pytest.mark.parametrize("key", list(LENSES))
def test_project_jacobians(key):
    """jacfwd = jacrev = central differences wrt points, intrinsics and coefficients; on the axis
    (p_cam = (0, 0, Z)) finite, and for D'(0) = I exactly ∂q/∂p_cam = [[fx, s, 0], [0, fy, 0]]/Z,
    ∂q/∂(fx, fy, cx, cy, s) = [[0, 0, 1, 0, 0], [0, 0, 0, 1, 0]], ∂q/∂coeffs = 0."""
    cam = camera(key)
    f = project_flat(cam.model)
    theta = jnp.concatenate([jnp.asarray(P_CAM).ravel(), cam.intrinsics, cam.coeffs])
    J_fwd = jax.jit(jax.jacfwd(f))(theta)
    J_rev = jax.jit(jax.jacrev(f))(theta)
    assert_jac_close(J_rev, J_fwd, AD_RTOL)
    assert_jac_close(J_fwd, central_differences(f, theta, batched=True), FD_RTOL)
    if key in IDENTITY_AT_AXIS:
        z = P_CAM[0, 2]
        fx, fy, s = K[0, 0], K[1, 1], K[0, 1]
        axis = np.asarray(J_fwd)[:2]  # rows of the on-axis point
        np.testing.assert_allclose(axis[:, :3], [[fx / z, s / z, 0], [0, fy / z, 0]], atol=AXIS_TOL)
        np.testing.assert_allclose(axis[:, 3:12], 0.0, atol=AXIS_TOL)
        np.testing.assert_allclose(
            axis[:, 12:17], [[0, 0, 1, 0, 0], [0, 0, 0, 1, 0]], atol=AXIS_TOL
        )
        np.testing.assert_allclose(axis[:, 17:], 0.0, atol=AXIS_TOL)


@pytest.mark.parametrize("key", UNDISTORT_AD)
def test_undistort_implicit_jacobians(key):
    """jacfwd = jacrev = central differences wrt p_d and coefficients; at p_d = 0 (the axis)
    ∂p/∂p_d = D'(0)⁻¹ = I and ∂p/∂coeffs = 0."""
    cam = camera(key)
    f = undistort_flat(cam.model, cam.intrinsics)
    theta = jnp.concatenate([jnp.asarray(P_D).ravel(), cam.coeffs])
    assert bool(np.all(undistort(cam, P_D).converged))
    J_fwd = jax.jacfwd(f)(theta)
    J_rev = jax.jacrev(f)(theta)
    assert_jac_close(J_rev, J_fwd, AD_RTOL)
    assert_jac_close(J_fwd, central_differences(f, theta), FD_RTOL)
    axis = np.asarray(J_fwd)[:2]
    np.testing.assert_allclose(axis[:, :2], np.eye(2), atol=AXIS_TOL)
    np.testing.assert_allclose(axis[:, 2:8], 0.0, atol=AXIS_TOL)
    np.testing.assert_allclose(axis[:, 8:], 0.0, atol=AXIS_TOL)


def test_rational_r_gradient_at_zero_radius_is_finite():
    """rational-r uses |p| (odd powers): its gradient through the norm must stay finite at p = 0."""
    cam = camera("rational-r")

    def loss(p):
        p_d = cam.model.distort(cam.coeffs, p)
        return jnp.sum(p_d**2) + jnp.sum(p_d)

    # ∂/∂p [|D(p)|² + Σ D(p)] at 0 = D'(0)ᵀ (0 + 1) = (1, 1)
    np.testing.assert_allclose(jax.grad(loss)(jnp.zeros(2)), [1.0, 1.0], atol=AXIS_TOL)


def _stacked_cameras(key, n=3):
    rng = np.random.default_rng(9)
    base = camera(key)
    cams = [
        Camera(
            base.intrinsics * jnp.asarray(rng.uniform(0.9, 1.1, 5)),
            base.coeffs * jnp.asarray(rng.uniform(0.5, 1.5, base.model.n_coeffs)),
            base.model,
        )
        for _ in range(n)
    ]
    return cams, jax.tree.map(lambda *xs: jnp.stack(xs), *cams)


@pytest.mark.parametrize("key", ["opencv8", "fisheye"])
def test_project_jit_equals_eager_and_vmap_equals_loop(key):
    cams, stacked = _stacked_cameras(key)
    q_jit = jax.jit(project)(cams[0], P_CAM)
    np.testing.assert_allclose(q_jit, project(cams[0], P_CAM), rtol=0, atol=JIT_TOL * 1000)  # px
    q = jax.vmap(project, in_axes=(0, None))(stacked, P_CAM)
    for i, cam in enumerate(cams):
        np.testing.assert_allclose(q[i], project_jit(cam, P_CAM), rtol=0, atol=JIT_TOL * 1000)


def test_undistort_jit_vmap_equals_eager_loop():
    """jit(vmap(undistort)) over a stack of cameras against eager calls, one camera at a time."""
    cams, stacked = _stacked_cameras("opencv8")
    u = jax.jit(jax.vmap(undistort, in_axes=(0, None)))(stacked, P_D)
    for i, cam in enumerate(cams):
        one = undistort(cam, P_D)
        np.testing.assert_allclose(u.p[i], one.p, rtol=0, atol=JIT_TOL)
        np.testing.assert_array_equal(u.converged[i], one.converged)
        np.testing.assert_allclose(u.residual[i], one.residual, rtol=0, atol=JIT_TOL)


@pytest.mark.parametrize("key", ["opencv8", "fisheye"])
def test_leading_batch_axes(key):
    cam = camera(key)
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-0.5, 0.5, (6, 2)), rng.uniform(1, 2, 6)])
    np.testing.assert_array_equal(
        project_jit(cam, pts.reshape(2, 3, 3)), project_jit(cam, pts).reshape(2, 3, 2)
    )
    batched = undistort(cam, P_D.reshape(2, 2, 2))  # 4 points, as P_D: reuses the compiled loop
    flat = undistort(cam, P_D)
    assert batched.p.shape == (2, 2, 2) and batched.converged.shape == (2, 2)
    np.testing.assert_allclose(batched.p, flat.p.reshape(2, 2, 2), rtol=0, atol=JIT_TOL)
