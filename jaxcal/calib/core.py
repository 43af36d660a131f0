"""The traced core of planar calibration: residuals, initialisation and the structured LM.

``fit_arrays`` is a pure function of padded arrays and a static lens model: it initialises
(homographies, Zhang or the fisheye start, poses) and refines everything by the block-structured
LM of :mod:`jaxcal.calib.lm`. It jits and vmaps over a batch of problems of the same padded size.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxcal._small_linalg import solve_spd_cholesky
from jaxcal._status import Status
from jaxcal.calib import lm, zhang
from jaxcal.geometry import apply_homography, find_homography
from jaxcal.models import Camera, Fisheye, LensModel


class ViewData(NamedTuple):
    """Per-view data of the residual: board points (N, 3), pixels (N, 2), weights (N,)."""

    object_points: Array
    image_points: Array
    weights: Array


class FitResult(NamedTuple):
    theta: Array  # (5 + n_coeffs,) intrinsics then coefficients
    R: Array  # (V, 3, 3) R_cam_board
    t: Array  # (V, 3) t_cam_board
    cost: Array
    iterations: Array
    status: Array
    theta_init: Array
    reduced: Array  # (P, P) undamped reduced normal matrix at the solution
    residuals: Array  # (V, N, 2) weighted residuals √w·(projected − observed), pixels
    resume: lm.LMResume  # damping state to continue the solve from (theta, R, t)


def camera_from_theta(model: LensModel, theta: Array) -> Camera:
    return Camera(theta[:5], theta[5:], model)


def _pixels(theta: Array, p_d: Array) -> Array:
    """``K·[p_d, 1]`` for distorted normalised points (N, 2): fx fy cx cy skew = theta[:5]."""
    fx, fy, cx, cy, s = (theta[i] for i in range(5))
    return jnp.stack([fx * p_d[:, 0] + s * p_d[:, 1] + cx, fy * p_d[:, 1] + cy], axis=-1)


def _sqrt_weights(w: Array) -> Array:
    """``√w`` where ``w > 0``, else 0, with finite derivatives at ``w = 0`` (no ``0·∞``)."""
    used = w > 0
    return jnp.where(used, jnp.sqrt(jnp.where(used, w, 1.0)), 0.0)


def make_residual(model: LensModel):
    """Residual of one view in pixels, ``√w·(projected − observed)``, (2N,), zero where w = 0
    (derivatives with respect to a weight of 0 are finite: 0)."""

    def res(theta, R, t, d: ViewData):
        p_cam = d.object_points @ R.T + t[None, :]
        p_d = model.distort_ray(theta[5:], p_cam)
        e = (_pixels(theta, p_d) - d.image_points) * _sqrt_weights(d.weights)[:, None]
        return jnp.where(d.weights[:, None] > 0, e, 0.0).reshape(-1)

    return res


def make_view_jacobian(model: LensModel):
    """Residuals of one view (as :func:`make_residual`) and their Jacobians by the chain rule.

    Only the lens map has a Jacobian of its own, with respect to the point in the camera frame
    and the coefficients (:meth:`jaxcal.models.LensModel.ray_jacobian`: closed form for the
    OpenCV models, forward-mode autodiff otherwise); the intrinsics enter linearly and the pose
    through ``∂p_cam/∂ω = −[R X]×``, ``∂p_cam/∂δt = I`` (left perturbation,
    :mod:`jaxcal.calib.lm`). Returns ``r (2N,)``, ``Jθ (2N, 5 + n_coeffs)`` and ``Jξ (2N, 6)``,
    rows interleaved ``(u_0, v_0, u_1, …)``.
    """

    def jac(theta, R, t, d: ViewData):
        rx = d.object_points @ R.T
        p_cam = rx + t[None, :]
        p_d, J_p, J_c = model.ray_jacobian(theta[5:], p_cam)
        Jl = jnp.concatenate([J_p, J_c], axis=-1)  # (N, 2, 3 + nc)
        fx, fy, s = theta[0], theta[1], theta[4]
        sw = _sqrt_weights(d.weights)
        e = (_pixels(theta, p_d) - d.image_points) * sw[:, None]
        # ∂q/∂p_d = [[fx, s], [0, fy]]
        Jq = jnp.stack([fx * Jl[:, 0] + s * Jl[:, 1], fy * Jl[:, 1]], axis=1)  # (N, 2, 3 + nc)
        zero, one = jnp.zeros_like(p_d[:, 0]), jnp.ones_like(p_d[:, 0])
        J_int = jnp.stack(
            [
                jnp.stack([p_d[:, 0], zero, one, zero, p_d[:, 1]], axis=-1),
                jnp.stack([zero, p_d[:, 1], zero, one, zero], axis=-1),
            ],
            axis=1,
        )  # (N, 2, 5)
        Jp = Jq[:, :, :3]
        # ∂p_cam/∂ω · v = ω × (R X) = −[R X]× ω, so Jp · (−[RX]×) = rows (RX × Jp_row)
        J_rot = jnp.cross(rx[:, None, :], Jp)
        Jt = jnp.concatenate([J_int, Jq[:, :, 3:]], axis=-1) * sw[:, None, None]
        Jx = jnp.concatenate([J_rot, Jp], axis=-1) * sw[:, None, None]
        n = p_cam.shape[0]
        return e.reshape(-1), Jt.reshape(2 * n, -1), Jx.reshape(2 * n, 6)

    return jac


def _poses(K: Array, Hs: Array) -> tuple[Array, Array]:
    R, t = jax.vmap(lambda H: zhang.pose_from_homography(K, H))(Hs)
    ok = jnp.all(jnp.isfinite(R), axis=(1, 2)) & jnp.all(jnp.isfinite(t), axis=1)
    # views without points (padding) get a harmless pose
    R = jnp.where(ok[:, None, None], R, jnp.eye(3))
    t = jnp.where(ok[:, None], t, jnp.array([0.0, 0.0, 1.0]))
    return R, t


def init_pinhole(model: LensModel, obs_o, obs_q, mask, image_size):
    view_mask = jnp.any(mask, axis=-1)
    Hs = zhang.homographies(obs_o, obs_q, mask)
    intr = zhang.initial_intrinsics(Hs, view_mask, image_size)
    K = jnp.array([[intr[0], 0.0, intr[2]], [0.0, intr[1], intr[3]], [0.0, 0.0, 1.0]])
    R, t = _poses(K, Hs)
    theta = jnp.concatenate([intr, model.zero_coeffs()])
    return theta, R, t


FISHEYE_THETA_MAX = 1.3  # rad: points further off axis are left out of the start


def _equidistant_normalise(q, mask, f, cx, cy):
    d = q - jnp.array([cx, cy])[None, :]
    r = jnp.linalg.norm(d, axis=-1)
    th = r / f
    ok = mask & (th < FISHEYE_THETA_MAX)
    scale = jnp.where(
        r > 0, jnp.tan(jnp.minimum(th, FISHEYE_THETA_MAX)) / jnp.where(r > 0, r, 1.0), 1.0 / f
    )
    return d * scale[:, None], ok


def init_fisheye(model: LensModel, obs_o, obs_q, mask, image_size):
    """Equidistant start: pick f on a grid by the homography fit of the rectified points."""
    w, h = image_size[0], image_size[1]
    cx, cy = (w - 1) / 2, (h - 1) / 2
    f_grid = jnp.maximum(w, h) * jnp.geomspace(0.1, 2.0, 24)

    def score(f):
        def view(o, q, m):
            p, ok = _equidistant_normalise(q, m, f, cx, cy)
            H = find_homography(o[:, :2], p, ok)
            pr = apply_homography(H, o[:, :2])
            # compare in pixels through the equidistant map
            rr = jnp.linalg.norm(pr, axis=-1)
            qr = pr * (f * jnp.arctan(rr) / jnp.where(rr > 0, rr, 1.0))[:, None]
            e = jnp.sum((qr + jnp.array([cx, cy])[None, :] - q) ** 2, axis=-1)
            return jnp.sum(jnp.where(ok, e, 0.0)), jnp.sum(ok), H

        e, n, Hs = jax.vmap(view)(obs_o, obs_q, mask)
        s = jnp.sum(e) / jnp.maximum(jnp.sum(n), 1)
        return jnp.where(jnp.isfinite(s), s, jnp.inf), Hs

    scores, Hs_all = jax.vmap(score)(f_grid)
    k = jnp.argmin(scores)
    f = f_grid[k]
    Hs = Hs_all[k]
    R, t = _poses(jnp.eye(3), Hs)
    theta = jnp.concatenate([jnp.array([f, f, cx, cy, 0.0]), model.zero_coeffs()])
    return theta, R, t


def initialise(model: LensModel, obs_o, obs_q, mask, image_size):
    if isinstance(model, Fisheye):
        return init_fisheye(model, obs_o, obs_q, mask, image_size)
    return init_pinhole(model, obs_o, obs_q, mask, image_size)


def refine(
    model, theta0, R0, t0, obs_o, obs_q, weights, tie, options: lm.LMOptions, resume=None,
    prior=None,
):
    """The structured LM from (theta0, R0, t0); ``prior``: optional ``(mean, weight)`` (P,)
    adding the residuals ``weight·(θ − mean)`` (pixels) to the cost. Its positive definite
    systems are solved by Cholesky (:func:`jaxcal._small_linalg.solve_spd_cholesky`)."""
    view_mask = jnp.any(weights > 0, axis=-1)
    data = ViewData(obs_o, obs_q, weights)
    theta0 = theta0 @ jnp.eye(theta0.shape[0])  # copy
    return lm.solve(
        make_residual(model),
        theta0,
        R0,
        t0,
        data,
        tie,
        view_mask,
        options,
        global_res_fn=None if prior is None else (lambda th: prior[1] * (th - prior[0])),
        view_jacobian=make_view_jacobian(model),
        resume=resume,
        spd_solver=solve_spd_cholesky,
    )


def tie_initial(theta0: Array, tie: Array, aspect: Array) -> Array:
    """Make the start consistent with the ties: fixed aspect ratio ⇒ fx = aspect·fy."""
    tied = tie[0, 1] != 0
    return theta0.at[0].set(jnp.where(tied, aspect * theta0[1], theta0[0]))


def fit_arrays(
    model: LensModel,
    obs_o: Array,
    obs_q: Array,
    weights: Array,
    image_size: Array,
    tie: Array,
    aspect: Array,
    options: lm.LMOptions = lm.LMOptions(),
    theta0: Array | None = None,
    prior: tuple[Array, Array] | None = None,
) -> FitResult:
    """Initialise and refine one calibration (pure, jittable, vmappable).

    Args:
      model: lens model (static).
      obs_o: (V, N, 3) board points; obs_q: (V, N, 2) pixels; weights: (V, N) (0 = unused).
      image_size: (2,) width, height.
      tie: (P, P) tie matrix of the shared parameters (see :mod:`jaxcal.calib.lm`).
      aspect: fx/fy imposed when the tie matrix ties fx to fy.
      theta0: optional start for the intrinsics and coefficients (poses are re-initialised).
      prior: optional ``(mean, weight)`` (P,): prior residuals ``weight·(θ − mean)``, pixels.
    """
    mask = weights > 0
    th_init, R0, t0 = initialise(model, obs_o, obs_q, mask, image_size)
    if theta0 is not None:
        th_init = theta0
    th_init = tie_initial(th_init, tie, aspect)
    res = refine(model, th_init, R0, t0, obs_o, obs_q, weights, tie, options, prior=prior)
    n_views = jnp.sum(jnp.sum(weights > 0, axis=-1) >= 4)
    finite_in = jnp.all(jnp.isfinite(obs_q)) & jnp.all(jnp.isfinite(obs_o))
    status = jnp.where(
        ~finite_in, Status.non_finite, jnp.where(n_views < 3, Status.degenerate, res.status)
    ).astype(res.status.dtype)
    return FitResult(
        res.theta,
        res.R,
        res.t,
        res.cost,
        res.iterations,
        status,
        th_init,
        res.reduced,
        res.residuals.reshape(obs_q.shape),
        res.resume,
    )


def jitted_fit(model: LensModel, with_theta0: bool = False):
    """A jitted :func:`fit_arrays` for ``model``, cached: each model compiles once per process
    (one cache entry whether ``with_theta0`` is given or defaulted)."""
    return _jitted_fit(model, bool(with_theta0))


@functools.cache
def _jitted_fit(model: LensModel, with_theta0: bool):
    if with_theta0:
        return jax.jit(
            lambda o, q, w, s, tie, a, opt, th0: fit_arrays(model, o, q, w, s, tie, a, opt, th0)
        )
    return jax.jit(lambda o, q, w, s, tie, a, opt: fit_arrays(model, o, q, w, s, tie, a, opt))


@functools.cache
def jitted_fit_batch(model: LensModel):
    """Jitted, vmapped :func:`fit_arrays` over a leading batch axis of (o, q, w, image_size)."""

    def one(o, q, w, s, tie, a, opt):
        return fit_arrays(model, o, q, w, s, tie, a, opt)

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, None, None, None)))


@functools.cache
def jitted_refine(model: LensModel):
    return jax.jit(
        lambda th, R, t, o, q, w, tie, opt, resume=None: refine(
            model, th, R, t, o, q, w, tie, opt, resume
        )
    )
