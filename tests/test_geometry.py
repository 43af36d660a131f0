"""jaxcal.geometry against scipy Rotation, OpenCV (Rodrigues, findHomography), expm and FD."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import jaxcal
from jaxcal.geometry import find_homography, homography, se3, so3

cv2 = pytest.importorskip("cv2")

EXACT_TOL = 1e-12  # closed forms against references, per entry
NEAR_PI_TOL = 1e-12  # rotation vector error (radians) at θ = π − 1e-7
GRAD_RTOL = 1e-6  # jacfwd / jacrev against central finite differences
FD_STEP = 1e-6
H_NOISEFREE_RTOL = 1e-9  # homography against the true H on exact data
# OpenCV's method 0 refines the DLT with LM and stops at its own tolerance: on exact data its H is
# off the truth by ~1e-6 relative (~1e-5 px), so that is as close as it can agree with ours.
H_OPENCV_RTOL = 1e-5
H_OPENCV_PX = 1e-4
H_NOISY_PX = 0.05  # reprojection difference (px) between our DLT and OpenCV's refined H, σ = 0.3 px

exp_j = jax.jit(so3.exp)
log_j = jax.jit(so3.log)
to_q_j = jax.jit(so3.to_quaternion)
find_h_j = jax.jit(find_homography)


def random_rvecs(rng, n, theta_max=np.pi):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0.0, theta_max, size=(n, 1))


def special_rvecs():
    ax = np.array([0.48, -0.6, 0.64])
    thetas = [0.0, 1e-12, 1e-8, 1e-5, 1e-3, 0.5, 2.0, np.pi - 0.3, np.pi - 1e-4, np.pi - 1e-7]
    return np.stack([ax * t for t in thetas] + [np.array([np.pi - 1e-7, 0, 0])])


def _log_exp(x):
    return so3.log(so3.exp(x))


def _quat_exp(x):
    return so3.to_quaternion(so3.exp(x))


# Module-level jitted functions and Jacobians: compiled once for the whole file.
GRAD_FUNS = {
    name: jax.jit(f)
    for name, f in (
        ("exp", so3.exp),
        ("log_exp", _log_exp),
        ("quat_exp", _quat_exp),
        ("log", so3.log),
    )
}
JACFWD = {name: jax.jit(jax.jacfwd(f)) for name, f in GRAD_FUNS.items()}
JACREV = {name: jax.jit(jax.jacrev(f)) for name, f in GRAD_FUNS.items()}


def central_fd(f, x, h=FD_STEP):
    x = np.asarray(x, dtype=np.float64)
    cols = []
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        e = e.reshape(x.shape)
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, axis=-1).reshape(np.shape(f(x)) + x.shape)


# ---------------------------------------------------------------- SO(3) against references


def test_exp_matches_scipy_and_opencv():
    rng = np.random.default_rng(0)
    r = np.concatenate([random_rvecs(rng, 50), special_rvecs()])
    R = np.asarray(exp_j(r))
    np.testing.assert_allclose(R, Rotation.from_rotvec(r).as_matrix(), atol=EXACT_TOL)
    for ri, Ri in zip(r[:10], R[:10], strict=True):
        np.testing.assert_allclose(Ri, cv2.Rodrigues(ri)[0], atol=EXACT_TOL)


def test_log_matches_scipy_and_opencv_including_near_pi():
    rng = np.random.default_rng(1)
    r = np.concatenate([random_rvecs(rng, 50, np.pi - 1e-3), special_rvecs()])
    R = Rotation.from_rotvec(r).as_matrix()
    out = np.asarray(log_j(R))
    np.testing.assert_allclose(out, Rotation.from_matrix(R).as_rotvec(), atol=1e-11)
    # Our own exact input: log(exp(r)) = r, also at θ = π − 1e-7 and θ = 0.
    np.testing.assert_allclose(np.asarray(log_j(exp_j(r))), r, atol=NEAR_PI_TOL)
    for Ri in R[:10]:
        np.testing.assert_allclose(np.asarray(so3.log(Ri)), cv2.Rodrigues(Ri)[0][:, 0], atol=1e-11)


def test_exp_log_identity_at_pi_exactly():
    r = np.array([[np.pi, 0, 0], [0, 0, np.pi], np.pi * np.array([0.6, 0.0, -0.8])])
    R = np.asarray(exp_j(r))
    out = np.asarray(log_j(R))
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), np.pi, atol=EXACT_TOL)
    np.testing.assert_allclose(np.asarray(exp_j(out)), R, atol=EXACT_TOL)


def test_quaternions_match_scipy():
    rng = np.random.default_rng(2)
    r = np.concatenate([random_rvecs(rng, 50), special_rvecs()])
    R = Rotation.from_rotvec(r).as_matrix()
    q_ref = Rotation.from_rotvec(r).as_quat()[:, [3, 0, 1, 2]]  # scipy: xyzw
    q_ref *= np.where(q_ref[:, :1] < 0, -1.0, 1.0)
    q = np.asarray(to_q_j(R))
    assert np.all(q[:, 0] >= 0.0)
    # At w ≈ 0 the sign is ambiguous: compare up to sign.
    dist = np.minimum(np.abs(q - q_ref).max(1), np.abs(q + q_ref).max(1))
    assert dist.max() < 1e-12
    np.testing.assert_allclose(np.asarray(so3.from_quaternion(q)), R, atol=EXACT_TOL)
    np.testing.assert_allclose(np.asarray(so3.from_quaternion(-q)), R, atol=EXACT_TOL)


def test_quaternion_product_and_conjugate():
    rng = np.random.default_rng(3)
    q1 = Rotation.random(20, random_state=4).as_quat()[:, [3, 0, 1, 2]]
    q2 = Rotation.random(20, random_state=5).as_quat()[:, [3, 0, 1, 2]]
    R1, R2 = so3.from_quaternion(q1), so3.from_quaternion(q2)
    np.testing.assert_allclose(
        so3.from_quaternion(so3.quaternion_multiply(q1, q2)), R1 @ R2, atol=EXACT_TOL
    )
    np.testing.assert_allclose(
        so3.from_quaternion(so3.quaternion_conjugate(q1)), np.swapaxes(R1, -1, -2), atol=EXACT_TOL
    )
    p = rng.normal(size=(20, 3))
    np.testing.assert_allclose(so3.rotate(R1, p), Rotation.from_matrix(R1).apply(p), atol=1e-12)
    del rng


def test_angle_between_matches_scipy():
    a = Rotation.random(30, random_state=6)
    b = Rotation.random(30, random_state=7)
    ref = (a.inv() * b).magnitude()
    out = so3.angle_between(a.as_matrix(), b.as_matrix())
    np.testing.assert_allclose(out, ref, atol=1e-12)
    np.testing.assert_allclose(so3.angle_between(a.as_matrix(), a.as_matrix()), 0.0, atol=1e-14)


def test_hat_vee():
    w = np.array([0.3, -1.2, 2.0])
    p = np.array([1.0, 2.0, -0.5])
    np.testing.assert_allclose(so3.hat(w) @ p, np.cross(w, p), atol=1e-15)
    np.testing.assert_allclose(so3.vee(so3.hat(w)), w, atol=1e-15)


# ---------------------------------------------------------------- gradients


@pytest.mark.parametrize("theta", [1e-3, 0.7, 2.5, np.pi - 1e-2])
def test_exp_log_gradients_match_finite_differences(theta):
    r = theta * np.array([0.48, -0.6, 0.64])
    for name in ("exp", "log_exp", "quat_exp"):
        jf = np.asarray(JACFWD[name](r))
        jr = np.asarray(JACREV[name](r))
        fd = central_fd(GRAD_FUNS[name], r)
        np.testing.assert_allclose(jf, jr, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(jf, fd, rtol=GRAD_RTOL, atol=GRAD_RTOL)


def test_log_gradient_in_matrix_entries_matches_finite_differences():
    for theta in (0.9, 3.0):  # general branch, symmetric (near-π) branch
        R = np.asarray(so3.exp(theta * np.array([0.0, 0.6, 0.8])))
        jf = np.asarray(JACFWD["log"](R))
        np.testing.assert_allclose(jf, np.asarray(JACREV["log"](R)), atol=1e-12)
        np.testing.assert_allclose(
            jf, central_fd(GRAD_FUNS["log"], R), rtol=GRAD_RTOL, atol=GRAD_RTOL
        )


def test_gradients_finite_at_zero_angle():
    """Regression test for NaN gradients at the identity (double-where trick)."""
    z = np.zeros(3)
    J = np.asarray(JACFWD["exp"](z))
    np.testing.assert_allclose(J, np.asarray(JACREV["exp"](z)), atol=1e-15)
    # d exp / d r at 0 is hat(e_i)
    for i in range(3):
        np.testing.assert_allclose(J[..., i], so3.hat(np.eye(3)[i]), atol=1e-15)
    np.testing.assert_allclose(JACREV["log_exp"](z), np.eye(3), atol=1e-15)
    np.testing.assert_allclose(JACFWD["log_exp"](z), np.eye(3), atol=1e-15)
    for J in (JACFWD["log"](np.eye(3)), JACREV["log"](np.eye(3)), JACREV["quat_exp"](z)):
        assert np.all(np.isfinite(np.asarray(J)))
    for f, x in (
        (se3.exp, np.zeros(6)),
        (se3.log, np.eye(4)),
        (lambda x: so3.angle_between(so3.exp(x), np.eye(3)), np.full(3, 0.3)),
    ):
        assert np.all(np.isfinite(np.asarray(jax.jit(jax.jacrev(f))(x))))
        assert np.all(np.isfinite(np.asarray(jax.jit(jax.jacfwd(f))(x))))
    g = jax.jit(jax.grad(lambda x: jnp.sum(se3.log(se3.exp(x)) ** 2)))(np.zeros(6))
    assert np.all(np.isfinite(np.asarray(g)))


# ---------------------------------------------------------------- transformations


def test_jit_equals_eager_and_vmap_equals_loop():
    rng = np.random.default_rng(8)
    r = random_rvecs(rng, 6)
    R = np.asarray(so3.exp(r))
    # eager on the batch against jit on the batch; jit(vmap) against a loop of jitted single calls
    for f, x in (
        (so3.exp, r),
        (so3.log, R),
        (so3.to_quaternion, R),
        (se3.exp, rng.normal(size=(6, 6))),
    ):
        fj = jax.jit(f)
        np.testing.assert_allclose(fj(x), f(x), atol=1e-15)
        np.testing.assert_allclose(
            jax.jit(jax.vmap(f))(x), np.stack([fj(xi) for xi in x]), atol=1e-15
        )
    # batch axes: (2, 3, 3) input gives (2, 3, 3, 3)
    assert so3.exp(r.reshape(2, 3, 3)).shape == (2, 3, 3, 3)


# ---------------------------------------------------------------- SE(3)


def test_se3_against_numpy_and_expm():
    rng = np.random.default_rng(9)
    rv, tv = random_rvecs(rng, 10), rng.normal(size=(10, 3))
    T = np.asarray(se3.from_rvec_tvec(rv, tv))
    Tn = np.tile(np.eye(4), (10, 1, 1))
    Tn[:, :3, :3] = Rotation.from_rotvec(rv).as_matrix()
    Tn[:, :3, 3] = tv
    np.testing.assert_allclose(T, Tn, atol=EXACT_TOL)
    np.testing.assert_allclose(se3.inverse(T), np.linalg.inv(Tn), atol=1e-12)
    np.testing.assert_allclose(se3.compose(T[:5], T[5:]), Tn[:5] @ Tn[5:], atol=1e-12)
    p = rng.normal(size=(10, 3))
    np.testing.assert_allclose(
        se3.act(T, p), np.einsum("nij,nj->ni", Tn[:, :3, :3], p) + tv, atol=1e-12
    )
    r2, t2 = se3.to_rvec_tvec(T)
    np.testing.assert_allclose(r2, Rotation.from_rotvec(rv).as_rotvec(), atol=1e-11)
    np.testing.assert_allclose(t2, tv, atol=0)
    # exp against the matrix exponential of the twist [[hat(omega), rho], [0, 0]]
    xi = np.concatenate([rng.normal(size=(10, 3)), random_rvecs(rng, 10, np.pi - 1e-3)], axis=1)
    xi = np.concatenate([xi, [[0.1, 0.2, 0.3, 0, 0, 0], [0.1, 0.2, 0.3, 1e-9, 0, 0]]])
    T_xi = np.asarray(se3.exp(xi))
    K = np.asarray(so3.hat(xi[:, 3:]))
    for x, Tx, Kx in zip(xi, T_xi, K, strict=True):
        M = np.zeros((4, 4))
        M[:3, :3] = Kx
        M[:3, 3] = x[:3]
        np.testing.assert_allclose(Tx, scipy.linalg.expm(M), atol=1e-12)
    np.testing.assert_allclose(se3.log(se3.exp(xi)), xi, atol=1e-10)


def test_se3_log_near_pi():
    xi = np.array([0.3, -0.2, 1.0, 0.0, 0.0, np.pi - 1e-7])
    np.testing.assert_allclose(se3.log(se3.exp(xi)), xi, atol=1e-8)
    np.testing.assert_allclose(se3.exp(se3.log(se3.exp(xi))), se3.exp(xi), atol=1e-12)


unit_interval = st.floats(-1.0, 1.0, allow_nan=False)
vec6 = st.lists(st.floats(-3.0, 3.0, allow_nan=False), min_size=6, max_size=6)


@settings(max_examples=25, deadline=None)
@given(a=vec6, b=vec6, batch=st.sampled_from([(), (2,), (2, 3)]))
def test_property_compose_inverse(a, b, batch):
    Ta = se3.exp(np.broadcast_to(np.asarray(a), batch + (6,)))
    Tb = se3.exp(np.broadcast_to(np.asarray(b), batch + (6,)))
    Tab = se3.compose(Ta, Tb)
    eye = np.broadcast_to(np.eye(4), batch + (4, 4))
    np.testing.assert_allclose(se3.compose(Tab, se3.inverse(Tab)), eye, atol=1e-11)
    np.testing.assert_allclose(
        se3.inverse(Tab), se3.compose(se3.inverse(Tb), se3.inverse(Ta)), atol=1e-11
    )
    assert Tab.shape == batch + (4, 4)


@settings(max_examples=25, deadline=None)
@given(w=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3), scale=st.floats(0.0, np.pi))
def test_property_exp_log(w, scale):
    w = np.asarray(w)
    n = np.linalg.norm(w)
    r = w / n * scale if n > 1e-6 else np.zeros(3)
    R = exp_j(r)
    np.testing.assert_allclose(exp_j(log_j(R)), R, atol=1e-12)
    q = to_q_j(R)
    np.testing.assert_allclose(so3.from_quaternion(q), R, atol=1e-12)


# ---------------------------------------------------------------- homography


def _homography_data(rng, n=30, noise=0.0):
    H = np.array([[800.0, 20.0, 320.0], [-15.0, 780.0, 240.0], [0.05, 0.08, 1.0]])
    src = rng.uniform(-0.5, 0.5, size=(n, 2))
    dst = np.asarray(homography.apply_homography(H, src))
    return H, src, dst + noise * rng.normal(size=dst.shape)


def test_find_homography_matches_opencv_noise_free():
    rng = np.random.default_rng(10)
    H, src, dst = _homography_data(rng)
    ours = np.asarray(find_h_j(src, dst))
    ref, _ = cv2.findHomography(src, dst, 0)
    np.testing.assert_allclose(
        ours, H, rtol=H_NOISEFREE_RTOL, atol=H_NOISEFREE_RTOL * np.abs(H).max()
    )
    assert np.abs(np.asarray(homography.apply_homography(ours, src)) - dst).max() < 1e-9
    np.testing.assert_allclose(
        ours, ref, rtol=H_OPENCV_RTOL, atol=H_OPENCV_RTOL * np.abs(ref).max()
    )
    d = np.asarray(homography.apply_homography(ours, src)) - np.asarray(
        homography.apply_homography(ref, src)
    )
    assert np.abs(d).max() < H_OPENCV_PX


def test_find_homography_close_to_opencv_noisy_and_masked():
    rng = np.random.default_rng(11)
    H, src, dst = _homography_data(rng, n=60, noise=0.3)
    ours = np.asarray(find_h_j(src, dst))
    ref, _ = cv2.findHomography(src, dst, 0)
    d = np.asarray(homography.apply_homography(ours, src)) - np.asarray(
        homography.apply_homography(ref, src)
    )
    assert np.abs(d).max() < H_NOISY_PX
    # masked: same as the subset; masked-out points (even garbage) contribute nothing
    mask = np.arange(60) % 3 != 0
    dst_bad = dst.copy()
    dst_bad[~mask] = 1e6
    m = np.asarray(find_h_j(src, dst_bad, mask))
    sub = np.asarray(find_h_j(src[mask], dst[mask]))
    np.testing.assert_allclose(m, sub, rtol=1e-10, atol=1e-10 * np.abs(sub).max())


def test_find_homography_vmap_equals_loop():
    rng = np.random.default_rng(12)
    data = [_homography_data(rng, n=12, noise=0.1) for _ in range(3)]
    src = np.stack([d[1] for d in data])
    dst = np.stack([d[2] for d in data])
    batched = np.asarray(jax.jit(jax.vmap(find_homography))(src, dst))
    for b, (_, s, d) in zip(batched, data, strict=True):
        np.testing.assert_allclose(b, find_h_j(s, d), rtol=1e-10, atol=1e-10 * np.abs(b).max())
    np.testing.assert_allclose(
        find_h_j(src[0], dst[0]), find_homography(src[0], dst[0]), rtol=1e-12
    )


def test_validate_homography_input():
    rng = np.random.default_rng(13)
    _, src, dst = _homography_data(rng, n=8)
    homography.validate_homography_input(src, dst)
    with pytest.raises(jaxcal.InputError, match="same number"):
        homography.validate_homography_input(src, dst[:7])
    with pytest.raises(jaxcal.InputError, match="at least 4"):
        homography.validate_homography_input(src[:3], dst[:3])
    with pytest.raises(jaxcal.InputError, match=r"shape \(N, 2\)"):
        homography.validate_homography_input(src[:, :1], dst)
    bad = dst.copy()
    bad[2, 0] = np.nan
    with pytest.raises(jaxcal.InputError, match=r"point\(s\) \[2\]"):
        homography.validate_homography_input(src, bad)
    line = np.stack([np.linspace(0, 1, 8), 2 * np.linspace(0, 1, 8) + 1], axis=1)
    with pytest.raises(jaxcal.InputError, match="collinear"):
        homography.validate_homography_input(line, dst)
    with pytest.raises(jaxcal.InputError, match="at least 4"):
        homography.validate_homography_input(src, dst, mask=np.arange(8) < 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        homography.validate_homography_input(src, dst, mask=np.ones(8, bool))
