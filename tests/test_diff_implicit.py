"""Implicit gradients of the LM calibration against central finite differences of the whole solve.

Each finite difference re-runs the whole calibration (Zhang initialisation and LM) on perturbed
inputs; the implicit gradients never unroll the iterations.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.calib import calibrate, synthetic
from jaxcal.calib.observations import pad_observations
from jaxcal.diff import default_tie, differentiable_calibrate
from jaxcal.models import make_camera, model_from_name

RTOL = 1e-4  # tolerance: gradient vs central differences
# Central differences carry the solve's own precision (~1e-10 in θ) divided by the step:
# entries below this fraction of the largest entry of their row are compared absolutely.
ROW_FLOOR = 1e-3
H_PX = 1e-2  # step on image points (px)
H_BOARD = 1e-5  # step on board coordinates (board units, squares of 0.03)
H_PRIOR = 1e-1  # step on a prior mean (px)
H_SCALE = 1e-3  # relative step on the square size (tvec is linear in it)
SCALE_INVARIANT_TOL = 1e-8  # derivatives that are exactly 0, relative to the value
MATCH_TOL = 1e-9  # forward values vs jaxcal.calib.calibrate (relative)

MODEL = model_from_name("opencv4")
SIZE = (640, 480)
CAMERA = make_camera(MODEL, intrinsics=[800.0, 790.0, 322.0, 236.0, 0.0],
                     coeffs=[-0.2, 0.08, 0.001, -0.0005])
TIE = jnp.asarray(default_tie(MODEL))
PRIOR_W = np.zeros(9)
PRIOR_W[0] = 0.05  # a soft prior on fx, so its mean is an input with a non-zero derivative


def _problem(seed):
    prob = synthetic.synthetic_problem(CAMERA, SIZE, n_views=6, board=(7, 5), square=0.03,
                                       noise_px=0.3, seed=seed)
    obs = pad_observations(prob.object_points, prob.image_points)
    return prob, obs.object_points, obs.image_points, jnp.asarray(obs.mask, jnp.float64)


@pytest.fixture(scope="module")
def problem():
    return _problem(4)


def _calib(o, q, w, pm, pw=jnp.asarray(PRIOR_W)):
    return differentiable_calibrate(MODEL, o, q, w, jnp.asarray(SIZE, jnp.float64), TIE,
                                    prior_mean=pm, prior_weight=pw, with_covariance=True)


def _select(r):
    """:func:`_outputs` of a result of :func:`_calib`."""
    return jnp.concatenate([
        r.theta[jnp.array([0, 2, 5])], r.rvecs[1], r.tvecs[3, 2:3], r.rms[None],
        jnp.sqrt(r.covariance[0, 0])[None],
    ])


def _outputs(o, q, w, pm):
    """A few outputs of every kind: fx, cx, k1, an rvec, a tvec entry, RMS, std(fx)."""
    return _select(_calib(o, q, w, pm))


OUT_NAMES = ("fx", "cx", "k1", "rvec1_x", "rvec1_y", "rvec1_z", "tvec3_z", "rms", "std_fx")
_jac = jax.jit(jax.jacrev(_outputs, argnums=(0, 1, 3)))
_full = jax.jit(_calib)


def _forward(o, q, w, pm):
    """:func:`_outputs` by the jitted whole calibration (one compiled program for the forward
    test and every finite difference; the selection is outside it)."""
    return _select(_full(o, q, w, pm, jnp.asarray(PRIOR_W)))


def _prior_mean(prob):
    pm = np.zeros(9)
    pm[0] = 805.0
    return jnp.asarray(pm)


def _fd(fun, x, idx, h):
    xp = x.at[idx].add(h)
    xm = x.at[idx].add(-h)
    return (np.asarray(fun(xp)) - np.asarray(fun(xm))) / (2 * h)


def _assert_close(grad, fd, what):
    floor = ROW_FLOOR * np.max(np.abs(fd))
    err = np.abs(grad - fd)
    bad = err > RTOL * np.maximum(np.abs(fd), floor)
    assert not bad.any(), (
        f"{what}: implicit vs FD differ for {[OUT_NAMES[i] for i in np.nonzero(bad)[0]]}: "
        f"grad={grad[bad]}, fd={fd[bad]}"
    )


@pytest.fixture(scope="module")
def jacobians(problem):
    _, o, q, w = problem
    pm = _prior_mean(problem)
    Jo, Jq, Jp = _jac(o, q, w, pm)
    return np.asarray(Jo), np.asarray(Jq), np.asarray(Jp)


def test_forward_matches_calibrate(problem):
    prob, o, q, w = problem
    r = _full(o, q, w, jnp.zeros(9), jnp.zeros(9))
    cal = calibrate(prob.object_points, prob.image_points, SIZE, MODEL)
    theta = np.concatenate([cal.camera.intrinsics, cal.camera.coeffs])
    np.testing.assert_allclose(np.asarray(r.theta), theta, rtol=MATCH_TOL, atol=1e-9)
    np.testing.assert_allclose(float(r.rms), cal.rms_px, rtol=MATCH_TOL)
    np.testing.assert_allclose(np.asarray(r.covariance), cal.covariance, rtol=1e-6,
                               atol=1e-6 * np.abs(cal.covariance).max())
    np.testing.assert_allclose(np.asarray(r.rvecs), cal.rvecs, atol=1e-9)
    assert int(r.status) == 0


@pytest.mark.parametrize("idx", [(0, 0, 0), (2, 17, 1), (5, 34, 0)])
def test_gradient_wrt_image_points(problem, jacobians, idx):
    _, o, q, w = problem
    pm = _prior_mean(problem)
    fd = _fd(lambda x: _forward(o, x, w, pm), q, idx, H_PX)
    _assert_close(jacobians[1][(slice(None),) + idx], fd, f"d/d image_points{idx}")


@pytest.mark.parametrize("idx", [(1, 6, 0), (4, 30, 1)])
def test_gradient_wrt_board_points(problem, jacobians, idx):
    _, o, q, w = problem
    pm = _prior_mean(problem)
    fd = _fd(lambda x: _forward(x, q, w, pm), o, idx, H_BOARD)
    _assert_close(jacobians[0][(slice(None),) + idx], fd, f"d/d object_points{idx}")


def test_gradient_wrt_square_size(problem, jacobians):
    """Board geometry as one number: all board points scaled by s (chain rule through d/do).

    Reference: the scale ambiguity of a planar calibration. Scaling the board by s scales every
    translation by s and leaves intrinsics, rotations, RMS and covariance unchanged, so at s = 1
    d tvec/ds = tvec and every other derivative is 0; central differences agree on tvec.
    """
    _, o, q, w = problem
    pm = _prior_mean(problem)
    grad = np.einsum("kvnc,vnc->k", jacobians[0], np.asarray(o))
    value = np.asarray(_forward(o, q, w, pm))
    k_t = OUT_NAMES.index("tvec3_z")
    np.testing.assert_allclose(grad[k_t], value[k_t], rtol=RTOL)
    fd_t = (_forward(o * (1 + H_SCALE), q, w, pm)[k_t]
            - _forward(o * (1 - H_SCALE), q, w, pm)[k_t]) / (2 * H_SCALE)
    np.testing.assert_allclose(grad[k_t], float(fd_t), rtol=RTOL)
    others = np.delete(grad, k_t)
    scale = np.abs(np.delete(value, k_t)) + 1e-3
    assert np.all(np.abs(others) <= SCALE_INVARIANT_TOL * scale), others


def test_gradient_wrt_prior_mean(problem, jacobians):
    _, o, q, w = problem
    pm = _prior_mean(problem)
    fd = _fd(lambda x: _forward(o, q, w, x), pm, (0,), H_PRIOR)
    assert abs(fd[0]) > 1e-4  # the prior does pull fx
    _assert_close(jacobians[2][:, 0], fd, "d/d prior_mean[fx]")


def test_vmap_of_grad_matches_single_problems(problem, jacobians):
    """jax.vmap(jax.grad(fx)) over two problems equals each problem's own jacrev row."""
    _, o, q, w = problem
    _, o2, q2, w2 = _problem(9)
    pm = _prior_mean(problem)

    def fx(o, q, w):
        return _calib(o, q, w, pm).theta[0]

    g = jax.jit(jax.vmap(jax.grad(fx, argnums=1)))(jnp.stack([o, o2]), jnp.stack([q, q2]),
                                                   jnp.stack([w, w2]))
    np.testing.assert_allclose(np.asarray(g[0]), jacobians[1][0], rtol=1e-8, atol=1e-12)
    # the second problem against central differences on two of its corners
    for idx in [(0, 3, 0), (3, 20, 1)]:
        fd = _fd(lambda x: _forward(o2, x, w2, pm), q2, idx, H_PX)[0]
        assert abs(float(g[1][idx]) - fd) <= RTOL * abs(fd), (idx, float(g[1][idx]), fd)
