"""Next best view: the board pose whose addition most lowers the worst projection uncertainty.

Given a calibration so far — the camera, the Schur complement ``S`` of its normal matrix (tie
coordinates, :func:`jaxcal.diff.reduced_information`) and the noise variance ``σ²`` — a candidate
view of the board at pose ``T_cam_board`` adds the information of its own residuals, with its
own pose eliminated: ``S' = S + (U_n − W_n V_n⁻¹ W_nᵀ)`` (the blocks of the candidate's Jacobian
at the current parameters). The new intrinsics covariance is ``σ² tie S'⁻¹ tieᵀ`` and the
uncertainty map follows as in :mod:`jaxcal.diff.uncertainty` (``frame="camera"``). The planner
minimises a smooth maximum (log-sum-exp of the log-uncertainty, temperature ``beta``) of that
map over a grid of image points, by gradient descent (Adam) on the pose parameters, from
several random starts (vmapped), and returns the start whose *hard* worst case is lowest among
the poses that keep every corner in the image.

The reachable set (:class:`Reachable`): the board centre's pixel in a box of image fractions,
its distance along that pixel's ray in ``[d_min, d_max]``, the board tilted by at most
``tilt_max_deg`` from facing the camera, any spin about its normal, and every corner at least
``margin_px`` inside the image (a quadratic penalty during the descent, a hard check at the end).
Pose parameters are mapped from unconstrained variables (sigmoids for the boxes, angles free),
so the descent never leaves the box.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcal._errors import InputError
from jaxcal.calib import core
from jaxcal.diff.implicit import reduced_information
from jaxcal.diff.uncertainty import pixel_grid, projection_jacobians, spread
from jaxcal.geometry import se3, so3
from jaxcal.models import Camera, project, unproject

PENALTY = 0.05  # weight of the visibility penalty per px of violation (objective: log px)
PLAN_MARGIN_PX = 3.0  # extra margin during the descent, so the end point is strictly inside


class Reachable(NamedTuple):
    """Where a new board pose may be.

    Attributes:
      distance: (d_min, d_max) distance of the board centre from the camera, board units.
      tilt_max_deg: largest rotation of the board away from facing the camera (its normal
        along the optical axis), about an axis in the image plane, degrees.
      region: (u0, u1, v0, v1) the board centre's pixel as fractions of the image width and
        height (0..1).
      margin_px: every corner at least this far inside the image.
    """

    distance: tuple[float, float]
    tilt_max_deg: float = 45.0
    region: tuple[float, float, float, float] = (0.0, 1.0, 0.0, 1.0)
    margin_px: float = 2.0


class PlanState(NamedTuple):
    """A calibration so far, as the planner needs it.

    Attributes:
      camera: the calibrated camera.
      S: (P, P) Schur complement of the Gauss–Newton matrix, tie coordinates (fixed directions
        identity), without σ².
      sigma2: noise variance, px².
      tie: (P, P) tie matrix.
    """

    camera: Camera
    S: Array
    sigma2: Array
    tie: Array


class ViewPlan(NamedTuple):
    """The planned view.

    Attributes:
      rvec, tvec: (3,) ``T_cam_board`` of the new view (rotation vector, board units).
      centre_px: (2,) pixel of the board centre; distance: its distance; tilt_deg: its tilt.
      worst_before, worst_after: worst uncertainty on the grid (px, 1σ) without / with it.
      visible: every corner inside the image with the margin.
      corners_px: (N, 2) where the board corners would be seen.
    """

    rvec: np.ndarray
    tvec: np.ndarray
    centre_px: np.ndarray
    distance: float
    tilt_deg: float
    worst_before: float
    worst_after: float
    visible: bool
    corners_px: np.ndarray

    def to_dict(self) -> dict:
        return {
            "rvec": self.rvec.tolist(), "tvec": self.tvec.tolist(),
            "T_cam_board": np.asarray(se3.from_rvec_tvec(self.rvec, self.tvec)).tolist(),
            "centre_px": self.centre_px.tolist(), "distance": self.distance,
            "tilt_deg": self.tilt_deg, "worst_uncertainty_before_px": self.worst_before,
            "worst_uncertainty_after_px": self.worst_after, "visible": self.visible,
        }


def plan_state(model, theta, R, t, data, tie, sigma2) -> PlanState:
    """:class:`PlanState` from a solution and its data (:class:`jaxcal.diff.CalibData`)."""
    S = _reduced_schur(model, jnp.asarray(theta), jnp.asarray(R), jnp.asarray(t), data,
                       jnp.asarray(tie))
    return PlanState(core.camera_from_theta(model, jnp.asarray(theta)), S,
                     jnp.asarray(sigma2, jnp.float64), jnp.asarray(tie, jnp.float64))


@functools.partial(jax.jit, static_argnums=0)
def _reduced_schur(model, theta, R, t, data, tie):
    """The Schur complement of :func:`reduced_information`, as one compiled program (run
    eagerly, each of its operations is compiled on its own)."""
    return reduced_information(model, theta, R, t, data, tie)[3]


def grid_points(image_size, grid: tuple[int, int] = (9, 7)) -> np.ndarray:
    """(G, 2) pixels of a ``grid`` (cols, rows) spanning the image corner to corner."""
    return pixel_grid(image_size, *grid)[2].reshape(-1, 2)


# ----------------------------------------------------------------------------- traced pieces


def _view_information(camera: Camera, tie, board, R, t):
    """Schur complement (P, P) of one noise-free view of ``board`` at pose (R, t)."""
    model = camera.model
    theta = jnp.concatenate([camera.intrinsics, camera.coeffs])
    P = theta.shape[0]

    def q_of(x):
        Rn = so3.exp(x[P : P + 3]) @ R
        p = board @ Rn.T + (t + x[P + 3 :])[None, :]
        return project(core.camera_from_theta(model, theta + tie @ x[:P]), p).reshape(-1)

    J = jax.jacfwd(q_of)(jnp.zeros((P + 6,), theta.dtype))
    Jz, Jx = J[:, :P], J[:, P:]
    return Jz.T @ Jz - Jz.T @ Jx @ jnp.linalg.solve(Jx.T @ Jx, Jx.T @ Jz)


def _uncertainties(state: PlanState, Jg, statistic, S_view=0.0):
    """Uncertainties (G,) px at the grid points (Jacobians Jg (G, 2, P)), with the information
    ``S_view`` of a new view added."""
    cov = state.sigma2 * state.tie @ jnp.linalg.inv(state.S + S_view) @ state.tie.T
    cq = jnp.einsum("gai,ij,gbj->gab", Jg, cov, Jg)
    return spread(cq, statistic)


def _pose(camera: Camera, image_size, reach: Array, centre, u):
    """Pose (R, t), centre pixel, distance and tilt from unconstrained ``u`` (6,).

    ``reach`` = (u0, u1, v0, v1, d_min, d_max, tilt_max_rad).
    """
    sig = jax.nn.sigmoid
    w, h = image_size[0], image_size[1]
    fu = reach[0] + (reach[1] - reach[0]) * sig(u[0])
    fv = reach[2] + (reach[3] - reach[2]) * sig(u[1])
    d = reach[4] + (reach[5] - reach[4]) * sig(u[2])
    tilt = reach[6] * sig(u[3])
    phi, spin = u[4], u[5]
    qc = jnp.stack([fu * w - 0.5, fv * h - 0.5])
    ray, _ = unproject(camera, qc)
    R = so3.exp(tilt * jnp.stack([jnp.cos(phi), jnp.sin(phi), 0.0])) @ so3.exp(
        jnp.stack([0.0, 0.0, spin]))
    t = d * ray - R @ centre
    return R, t, qc, d, tilt


def _visibility_violation(camera, image_size, margin, board, R, t):
    """Sum over corners of how far (px) each lies outside the image shrunk by ``margin``
    (and a large term for corners behind the camera), and the corners' pixels (N, 2)."""
    p = board @ R.T + t[None, :]
    q = project(camera, p)
    w, h = image_size[0], image_size[1]
    lo = -0.5 + margin
    v = (jax.nn.relu(lo - q[:, 0]) + jax.nn.relu(q[:, 0] - (w - 0.5 - margin))
         + jax.nn.relu(lo - q[:, 1]) + jax.nn.relu(q[:, 1] - (h - 0.5 - margin)))
    zmin = 0.05 * jnp.max(p[:, 2])
    v = jnp.where(p[:, 2] > zmin, v, v + 1e3 * (1.0 + zmin - p[:, 2]))
    return jnp.sum(v), q


@functools.cache
def _planner(statistic: str, n_steps: int):
    def objective(state, Jg, board, centre, image_size, reach, margin, beta, u):
        R, t, _, _, _ = _pose(state.camera, image_size, reach, centre, u)
        unc = _uncertainties(state, Jg, statistic,
                             _view_information(state.camera, state.tie, board, R, t))
        smooth = jax.nn.logsumexp(beta * jnp.log(unc)) / beta
        viol, _ = _visibility_violation(state.camera, image_size, margin + PLAN_MARGIN_PX,
                                        board, R, t)
        return smooth + PENALTY * viol, (jnp.max(unc), viol)

    def descend(state, Jg, board, centre, image_size, reach, margin, beta, lr, u0):
        grad = jax.grad(lambda u: objective(state, Jg, board, centre, image_size, reach, margin,
                                            beta, u)[0])
        b1, b2, eps = 0.9, 0.99, 1e-8

        def step(carry, k):
            u, m, v = carry
            g = grad(u)
            g = jnp.where(jnp.isfinite(g), g, 0.0)
            m = b1 * m + (1 - b1) * g
            v = b2 * v + (1 - b2) * g * g
            kk = k + 1.0
            mh = m / (1 - b1**kk)
            vh = v / (1 - b2**kk)
            # cosine decay to a tenth of the rate, so each start settles in its basin
            rate = lr * (0.1 + 0.45 * (1.0 + jnp.cos(jnp.pi * k / n_steps)))
            return (u - rate * mh / (jnp.sqrt(vh) + eps), m, v), None

        z = jnp.zeros_like(u0)
        (u, _, _), _ = jax.lax.scan(step, (u0, z, z), jnp.arange(n_steps, dtype=u0.dtype))
        _, (worst, viol) = objective(state, Jg, board, centre, image_size, reach, margin, beta, u)
        return u, worst, viol

    batched = jax.vmap(descend, in_axes=(None,) * 9 + (0,))
    return jax.jit(batched)


@functools.cache
def _evaluator(statistic: str):
    def worst_after(state, Jg, board, image_size, margin, R, t):
        unc = _uncertainties(state, Jg, statistic,
                             _view_information(state.camera, state.tie, board, R, t))
        viol, q = _visibility_violation(state.camera, image_size, margin, board, R, t)
        return jnp.max(unc), viol, q

    def worst_now(state, Jg):
        return jnp.max(_uncertainties(state, Jg, statistic))

    return (jax.jit(jax.vmap(worst_after, in_axes=(None,) * 5 + (0, 0))), jax.jit(worst_now))


def _grid_jacobians(camera: Camera, pts: np.ndarray) -> Array:
    ray, ok = unproject(camera, jnp.asarray(pts))
    if not bool(jnp.all(ok)):
        raise InputError("grid: some image points cannot be unprojected with this camera "
                         f"({int(np.sum(~np.asarray(ok)))} of {pts.shape[0]})")
    return _grid_jac_jit(camera, ray)


_grid_jac_jit = jax.jit(projection_jacobians)


@jax.jit
def _poses_jit(camera, size, reach, centre, board, margin, u):
    """Poses, centre pixels, distances, tilts and visibility violations of starts u (K, 6)."""

    def one(x):
        R, t, qc, d, tilt = _pose(camera, size, reach, centre, x)
        viol, _ = _visibility_violation(camera, size, margin, board, R, t)
        return R, t, qc, d, tilt, viol

    return jax.vmap(one)(u)


def _reach_vector(reachable: Reachable) -> Array:
    d0, d1 = (float(x) for x in reachable.distance)
    u0, u1, v0, v1 = (float(x) for x in reachable.region)
    if not (0 < d0 <= d1 and math.isfinite(d1)):
        raise InputError(f"distance: expected 0 < d_min <= d_max < inf, got {reachable.distance}")
    if not (0 <= u0 <= u1 <= 1 and 0 <= v0 <= v1 <= 1):
        raise InputError(f"region: expected 0 <= u0 <= u1 <= 1 and 0 <= v0 <= v1 <= 1 (image "
                         f"fractions), got {reachable.region}")
    if not 0 <= reachable.tilt_max_deg < 90:
        raise InputError(f"tilt_max_deg: expected [0, 90), got {reachable.tilt_max_deg}")
    if not reachable.margin_px >= 0:
        raise InputError(f"margin_px: expected >= 0, got {reachable.margin_px}")
    return jnp.array([u0, u1, v0, v1, d0, d1, math.radians(reachable.tilt_max_deg)])


def _inputs(board_points, image_size, margin_px):
    """Checked board (N, 3), image size (2,), board centre (3,) and margin, JAX arrays."""
    b = np.asarray(board_points, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 3 or b.shape[0] < 4:
        raise InputError(f"board_points: expected (N >= 4, 3) board points, got {b.shape}")
    return (jnp.asarray(b), jnp.asarray(image_size, jnp.float64), jnp.asarray(b.mean(axis=0)),
            jnp.asarray(float(margin_px)))


def evaluate_views(state: PlanState, board_points, image_size, rvecs, tvecs,
                   reachable: Reachable | None = None, grid: tuple[int, int] = (9, 7),
                   statistic: str = "worst") -> tuple[np.ndarray, np.ndarray]:
    """Worst uncertainty on the grid after adding each candidate view (K,), and visibility (K,).

    Args:
      rvecs, tvecs: (K, 3) candidate ``T_cam_board``.
    """
    board, size, _, margin = _inputs(board_points, image_size,
                                     0.0 if reachable is None else reachable.margin_px)
    Jg = _grid_jacobians(state.camera, grid_points(image_size, grid))
    after, _ = _evaluator(statistic)
    R = so3.exp(jnp.asarray(rvecs, jnp.float64))
    worst, viol, _ = after(state, Jg, board, size, margin, R, jnp.asarray(tvecs, jnp.float64))
    return np.asarray(worst), np.asarray(viol) <= 0


def worst_uncertainty(state: PlanState, image_size, grid: tuple[int, int] = (9, 7),
                      statistic: str = "worst") -> float:
    """Worst uncertainty (px, 1σ) on the grid of the calibration so far."""
    Jg = _grid_jacobians(state.camera, grid_points(image_size, grid))
    return float(_evaluator(statistic)[1](state, Jg))


def random_reachable_poses(camera: Camera, board_points, image_size, reachable: Reachable,
                           n: int, seed: int = 0,
                           max_tries: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """``n`` poses drawn uniformly from the reachable set (rejecting those not fully visible).

    Returns:
      rvecs (n, 3), tvecs (n, 3) ``T_cam_board``.
    """
    board, size, centre, margin = _inputs(board_points, image_size, reachable.margin_px)
    reach = _reach_vector(reachable)
    rng = np.random.default_rng(seed)
    out_r, out_t = [], []
    batch = max(4 * n, 16)
    for _ in range(max_tries):
        # uniform in the box and in tilt magnitude (logits: _pose's sigmoids); angles uniform
        x = rng.uniform(1e-6, 1 - 1e-6, size=(batch, 4))
        u = np.concatenate([np.log(x) - np.log1p(-x), rng.uniform(-np.pi, np.pi, size=(batch, 2))],
                           axis=1)
        R, t, _, _, _, viol = _poses_jit(camera, size, reach, centre, board, margin,
                                         jnp.asarray(u))
        for k in np.nonzero(np.asarray(viol) <= 0)[0]:
            out_r.append(np.asarray(so3.log(R[k])))
            out_t.append(np.asarray(t[k]))
            if len(out_r) == n:
                return np.array(out_r), np.array(out_t)
    raise InputError(f"random_reachable_poses: fewer than {n} fully visible poses in "
                     f"{batch * max_tries} draws; widen the reachable set")


def plan_next_view(
    state: PlanState,
    board_points,
    image_size,
    reachable: Reachable,
    *,
    n_starts: int = 16,
    n_steps: int = 300,
    learning_rate: float = 0.1,
    beta: float = 30.0,
    grid: tuple[int, int] = (9, 7),
    statistic: str = "worst",
    seed: int = 0,
) -> ViewPlan:
    """The reachable board pose that most lowers the worst uncertainty (module docstring).

    Args:
      state: the calibration so far (:func:`plan_state`).
      board_points: (N, 3) board corners (board frame, z = 0), board units.
      image_size: (width, height).
      reachable: the reachable set.
      n_starts, n_steps, learning_rate: multi-start Adam on the pose parameters.
      beta: temperature of the smooth maximum of the log-uncertainty over the grid.
      grid: (cols, rows) image points where the worst case is taken (corners included).
      statistic: ``"worst"`` or ``"rms"`` (:func:`jaxcal.diff.uncertainty.spread`).
      seed: seed of the random starts.

    Raises:
      InputError: invalid reachable set or board; no start ended fully visible.
    """
    board, size, centre, margin = _inputs(board_points, image_size, reachable.margin_px)
    reach = _reach_vector(reachable)
    Jg = _grid_jacobians(state.camera, grid_points(image_size, grid))
    rng = np.random.default_rng(seed)
    u0 = np.concatenate([rng.normal(scale=1.0, size=(n_starts, 4)),
                         rng.uniform(-np.pi, np.pi, size=(n_starts, 2))], axis=1)
    run = _planner(statistic, int(n_steps))
    u, _, _ = run(state, Jg, board, centre, size, reach, margin, jnp.asarray(float(beta)),
                  jnp.asarray(float(learning_rate)), jnp.asarray(u0))

    R, t, qc, d, tilt, _ = _poses_jit(state.camera, size, reach, centre, board, margin, u)
    after, now = _evaluator(statistic)
    worst, viol, q = after(state, Jg, board, size, margin, R, t)
    worst, viol = np.asarray(worst), np.asarray(viol)
    ok = viol <= 0
    if not ok.any():
        raise InputError("plan_next_view: no start ended with the whole board in the image; "
                         "widen the reachable set (distance, region) or lower margin_px")
    k = int(np.argmin(np.where(ok, worst, np.inf)))
    return ViewPlan(
        rvec=np.asarray(so3.log(R[k])), tvec=np.asarray(t[k]), centre_px=np.asarray(qc[k]),
        distance=float(d[k]), tilt_deg=float(np.degrees(tilt[k])),
        worst_before=float(now(state, Jg)), worst_after=float(worst[k]), visible=True,
        corners_px=np.asarray(q[k]),
    )
