"""Implicit gradients of hand-eye refinement against central finite differences of the whole solve.

Each finite difference re-runs the library's own refinement (:func:`jaxcal.handeye.refine.
refine_geometric`, :func:`jaxcal.handeye.refine_reprojection`) on perturbed inputs; the implicit
gradients never unroll its iterations. Input poses are perturbed along their tangent space,
``T ← T exp(δ)``.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal import InputError, handeye
from jaxcal.diff import differentiable_handeye, differentiable_reprojection
from jaxcal.geometry import se3
from jaxcal.handeye import poses, refine
from jaxcal.models import make_camera, model_from_name, project

RTOL = 1e-4  # tolerance: gradient vs central differences
# entries below this fraction of the largest entry of their column are compared absolutely
# (the solve's precision, ~1e-11 in the transforms, divided by the step)
COL_FLOOR = 1e-3
# twist steps on an input pose (radians / metres). Geometric: the solve's termination noise
# (~3e-11 in X, Z) needs a large step, where the 2-point central difference's truncation reaches
# 1e-4 (σ_rot = 0.1° makes the cost curved on that scale), so the fourth-order central stencil is
# used: agreement 1e-6–4e-6 at 3e-3
H_POSE = 3e-3
H_POSE_CHAIN = 1e-4  # through the camera the chain is more curved: truncation ~5e-5 at 1e-3
H_CORNER = 1e-1  # step on one image corner (px; the problem is near-linear at this scale)
H_DIRECTION = 1e-2  # step along a random direction of all corners (px)
MATCH_TOL = 1e-9  # forward transforms vs the library's refinement (absolute)

N_POSES = 8
SIGMA = np.array([np.radians(0.1), 1e-3])  # σ_rot [rad], σ_trans [m]
ROBOT_POSE, CAMERA_POSE = 2, 5  # which input poses are perturbed
START_TWIST = np.array([0.01, 0.0, 0.005, 0.01, 0.0, -0.01])


def _start(sc):
    return sc.X_true @ np.asarray(se3.exp(jnp.asarray(START_TWIST))), sc.Z_true


def _exp(d):
    return np.asarray(se3.exp(jnp.asarray(d)))


def _flat(X, Z):
    return jnp.concatenate([X[:3].ravel(), Z[:3].ravel()])


def _assert_close(grad, fd, what):
    grad, fd = np.asarray(grad), np.asarray(fd)
    floor = COL_FLOOR * np.max(np.abs(fd), axis=0, keepdims=True)
    bad = np.abs(grad - fd) > RTOL * np.maximum(np.abs(fd), floor)
    assert not bad.any(), f"{what}: implicit vs FD differ at {np.argwhere(bad)[:5].tolist()}"


# ----------------------------------------------------------------------------- geometric


@pytest.fixture(scope="module")
def scenes():
    return [handeye.make_scene(s, N_POSES, 0.1, 1.0) for s in (3, 11)]


def _geometric_outputs(d_robot, d_cam, Tb, Tc, X0, Z0):
    Tb = Tb.at[ROBOT_POSE].set(Tb[ROBOT_POSE] @ se3.exp(d_robot))
    Tc = Tc.at[CAMERA_POSE].set(Tc[CAMERA_POSE] @ se3.exp(d_cam))
    r = differentiable_handeye(Tb, Tc, X0, Z0, SIGMA)
    return _flat(r.X, r.Z), r


# jacrev w.r.t. both twists, vmapped over a batch of scenes, one compiled program
_geo_jac = jax.jit(jax.vmap(jax.jacrev(_geometric_outputs, argnums=(0, 1), has_aux=True)))


@pytest.fixture(scope="module")
def geometric(scenes):
    stack = lambda f: jnp.asarray(np.stack([f(sc) for sc in scenes]))  # noqa: E731
    z = jnp.zeros((len(scenes), 6))
    (J_robot, J_cam), out = _geo_jac(z, z, stack(lambda s: s.T_base_gripper),
                                     stack(lambda s: s.T_cam_target),
                                     stack(lambda s: _start(s)[0]), stack(lambda s: _start(s)[1]))
    return np.asarray(J_robot), np.asarray(J_cam), out


def _geometric_reference(sc, d_robot=np.zeros(6), d_cam=np.zeros(6)):
    Tb, Tc = sc.T_base_gripper.copy(), sc.T_cam_target.copy()
    Tb[ROBOT_POSE] = Tb[ROBOT_POSE] @ _exp(d_robot)
    Tc[CAMERA_POSE] = Tc[CAMERA_POSE] @ _exp(d_cam)
    A, B = poses.robot_world_sides(Tb, Tc)
    return refine.refine_geometric(*_start(sc), np.asarray(A), np.asarray(B), tuple(SIGMA))


def test_geometric_forward_matches_refine_geometric(scenes, geometric):
    out = geometric[2]
    for k, sc in enumerate(scenes):
        ref = _geometric_reference(sc)
        assert ref.converged and bool(out.converged[k])
        np.testing.assert_allclose(np.asarray(out.X[k]), ref.X, atol=MATCH_TOL)
        np.testing.assert_allclose(np.asarray(out.Z[k]), ref.Z, atol=MATCH_TOL)
        np.testing.assert_allclose(float(out.cost[k]), ref.cost, rtol=1e-10)
        np.testing.assert_allclose(np.asarray(out.covariance[k]), ref.covariance, rtol=1e-8,
                                   atol=1e-8 * np.abs(ref.covariance).max())


@pytest.mark.parametrize("which", ["robot", "camera"])
def test_geometric_gradient_wrt_input_poses(scenes, geometric, which):
    """Both scenes of the vmapped batch, all 24 outputs (X, Z top rows) × 6 twist directions."""
    J = geometric[0] if which == "robot" else geometric[1]
    for k, sc in enumerate(scenes):
        def out(d, sc=sc):
            r = _geometric_reference(sc, **({"d_robot": d} if which == "robot" else {"d_cam": d}))
            return np.asarray(_flat(r.X, r.Z))

        h = H_POSE
        fd = np.stack([(8 * (out(h * e) - out(-h * e)) - (out(2 * h * e) - out(-2 * h * e)))
                       / (12 * h) for e in np.eye(6)], axis=1)
        assert np.abs(fd).max() > 1e-2  # the pose does move the solution
        _assert_close(J[k], fd, f"scene {k}: d(X, Z)/d {which} pose twist")


# ----------------------------------------------------------------------------- chain reprojection

SETUP_CHAIN = "eye-to-hand"  # the geometric tests are eye-in-hand
CORNERS = [(0, 0, 0), (4, 7, 1), (7, 19, 0)]


@pytest.fixture(scope="module")
def chain():
    sc = handeye.make_scene(5, N_POSES, 0.1, 1.0, setup=SETUP_CHAIN)
    cam = make_camera(model_from_name("opencv5"), intrinsics=[600.0, 610.0, 320.0, 240.0, 0.0],
                      coeffs=[-0.1, 0.02, 0.001, -0.001, 0.0])
    gx, gy = np.meshgrid(np.arange(5) - 2.0, np.arange(4) - 1.5)
    obj = np.stack([0.05 * gx.ravel(), 0.05 * gy.ravel(), np.zeros(gx.size)], axis=-1)
    p_cam = (np.einsum("nij,pj->npi", sc.T_cam_target[:, :3, :3], obj)
             + sc.T_cam_target[:, None, :3, 3])
    rng = np.random.default_rng(0)
    img = np.asarray(project(cam, jnp.asarray(p_cam))) + 0.2 * rng.normal(size=p_cam.shape[:2]
                                                                          + (2,))
    return sc, cam, obj, img


def _chain_scalar(img, d_robot, Tb, cam, obj, X0, Z0):
    """x translation of ``T_gripper_target``, and the whole result."""
    Tb = Tb.at[ROBOT_POSE].set(Tb[ROBOT_POSE] @ se3.exp(d_robot))
    r = differentiable_reprojection(X0, Z0, Tb, cam, obj, img, setup=SETUP_CHAIN)
    return r.X[0, 3], r


_chain_grad = jax.jit(jax.grad(_chain_scalar, argnums=(0, 1), has_aux=True))


@pytest.fixture(scope="module")
def chain_grads(chain):
    sc, cam, obj, img = chain
    (g_img, g_robot), out = _chain_grad(jnp.asarray(img), jnp.zeros(6),
                                        jnp.asarray(sc.T_base_gripper), cam, jnp.asarray(obj),
                                        *_start(sc))
    return np.asarray(g_img), np.asarray(g_robot), out


def _chain_reference(chain, img=None, d_robot=np.zeros(6)):
    sc, cam, obj, img0 = chain
    Tb = sc.T_base_gripper.copy()
    Tb[ROBOT_POSE] = Tb[ROBOT_POSE] @ _exp(d_robot)
    return handeye.refine_reprojection(*_start(sc), Tb, cam, obj, img0 if img is None else img,
                                       setup=SETUP_CHAIN)


def test_chain_forward_matches_refine_reprojection(chain, chain_grads):
    out = chain_grads[2]
    ref = _chain_reference(chain)
    assert ref.converged and bool(out.converged)
    assert ref.rms_px < 0.5 * ref.rms_px_initial  # the refinement did move from the start
    np.testing.assert_allclose(np.asarray(out.X), ref.X, atol=MATCH_TOL)
    np.testing.assert_allclose(np.asarray(out.Z), ref.Z, atol=MATCH_TOL)
    np.testing.assert_allclose(float(out.rms_px), ref.rms_px, rtol=1e-10)


def test_chain_gradient_wrt_robot_pose(chain, chain_grads):
    h = H_POSE_CHAIN
    fd = np.array([(_chain_reference(chain, d_robot=h * e).X[0, 3]
                    - _chain_reference(chain, d_robot=-h * e).X[0, 3]) / (2 * h)
                   for e in np.eye(6)])
    _assert_close(chain_grads[1][None, :], fd[None, :], "d X[0,3] / d robot pose twist")


def test_chain_gradient_wrt_image_corners(chain, chain_grads):
    g = chain_grads[0]
    img = chain[3]

    def fd(direction, h):
        return (_chain_reference(chain, img + h * direction).X[0, 3]
                - _chain_reference(chain, img - h * direction).X[0, 3]) / (2 * h)

    for idx in CORNERS:
        e = np.zeros_like(img)
        e[idx] = 1.0
        ref = fd(e, H_CORNER)
        assert abs(g[idx] - ref) <= RTOL * abs(ref), (idx, g[idx], ref)
    d = np.random.default_rng(1).normal(size=img.shape)
    ref = fd(d, H_DIRECTION)
    assert abs(np.sum(g * d) - ref) <= RTOL * abs(ref), (np.sum(g * d), ref)


def test_bad_input_rejected(scenes, chain):
    sc = scenes[0]
    X0, Z0 = _start(sc)
    with pytest.raises(InputError, match="T_cam_target"):
        differentiable_handeye(sc.T_base_gripper, sc.T_cam_target[:-1], X0, Z0, SIGMA)
    with pytest.raises(InputError, match="sigma"):
        differentiable_handeye(sc.T_base_gripper, sc.T_cam_target, X0, Z0, [0.1, -1.0])
    with pytest.raises(InputError, match="setup"):
        differentiable_handeye(sc.T_base_gripper, sc.T_cam_target, X0, Z0, SIGMA, "hand")
    csc, cam, obj, img = chain
    with pytest.raises(InputError, match="image_points"):
        differentiable_reprojection(X0, Z0, csc.T_base_gripper, cam, obj, img[:-1])
