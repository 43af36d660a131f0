"""Projection uncertainty: the parameter covariance propagated through ``project`` (mrcal's idea).

A pixel ``q`` is unprojected with the calibrated camera to a unit ray ``v`` and a point
``p = d·v`` is placed at distance ``d``. With the calibration's parameters perturbed by their
estimation noise, the point reprojects to ``q' ≈ q + J δ``; its covariance is ``Σ_q = J Σ Jᵀ``
(2×2, pixels²), ``J`` by autodiff. Two ways to hold the point fixed:

- ``frame="camera"`` (:func:`projection_covariance`): ``p`` is fixed in the camera frame and only
  the intrinsics and distortion move, with their marginal covariance ``Σ_θ = σ² S⁻¹`` (``S`` the
  Schur complement of the normal matrix, so the poses' uncertainty enters as in the reduced
  matrix). Every model here is central (the projection depends on the ray direction only), so
  this result **does not depend on the distance**. It needs nothing but ``Σ_θ``, which
  ``calibration.json`` stores; the report panel and the next-best-view planner use it.
- ``frame="boards"`` (:func:`projection_covariance_boards`): mrcal's definition. ``p`` is fixed
  relative to the boards: a perturbed solution ``(θ', R'_v, t'_v)`` places it at
  ``p' = mean_v(R'_v R_vᵀ (p − t_v) + t'_v)`` in its own camera frame (the mean over the views of
  where each board says the point is), so the uncertainty of the camera's pose relative to the
  boards adds to that of the intrinsics, through the full covariance ``σ² H⁻¹`` of
  (intrinsics, poses) — applied with the same block structure:
  ``Σ_q = σ² [A S⁻¹ Aᵀ + Σ_v b_v V_v⁻¹ b_vᵀ]``, ``A = J_θ − Σ_v b_v V_v⁻¹ W_vᵀ``,
  ``b_v = ∂q'/∂ξ_v``. It depends on distance (translations matter near, rotations only at
  infinity) and needs the observations.

The scalar reported (``statistic``): ``"worst"`` = ``sqrt(λ_max(Σ_q))``, the 1σ standard
deviation along the worst direction (mrcal's ``worstdirection-stdev``, the default); ``"rms"`` =
``sqrt(trace(Σ_q)/2)``, the RMS of the two axes' standard deviations. Both in pixels.
Reference: mrcal, "Projection uncertainty" (https://mrcal.secretsauce.net/uncertainty.html).
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcal import _programs
from jaxcal._errors import InputError
from jaxcal.calib import core
from jaxcal.diff.implicit import local_pose, reduced_information
from jaxcal.models import Camera, project, unproject

STATISTICS = ("worst", "rms")
CORNER_LABELS = ("top-left", "top-right", "bottom-right", "bottom-left")


def spread(cov2: Array, statistic: str = "worst") -> Array:
    """Scalar 1σ spread (pixels) of 2×2 covariances (..., 2, 2), see the module docstring."""
    a, b, c = cov2[..., 0, 0], cov2[..., 0, 1], cov2[..., 1, 1]
    if statistic == "rms":
        return jnp.sqrt(jnp.maximum(0.5 * (a + c), 0.0))
    if statistic != "worst":
        raise InputError(f"statistic: expected one of {STATISTICS}, got {statistic!r}")
    half_diff2 = (0.5 * (a - c)) ** 2 + b * b
    # sqrt with a safe branch at isotropy (zero gradient there instead of NaN)
    root = jnp.sqrt(jnp.where(half_diff2 > 0, half_diff2, 1.0))
    lam = 0.5 * (a + c) + jnp.where(half_diff2 > 0, root, 0.0)
    return jnp.sqrt(jnp.maximum(lam, 0.0))


def image_corners(image_size) -> np.ndarray:
    """The 4 outer image corners (top-left, top-right, bottom-right, bottom-left), (4, 2) px."""
    w, h = float(image_size[0]), float(image_size[1])
    return np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])


def image_centre(image_size) -> np.ndarray:
    return np.array([(float(image_size[0]) - 1) / 2, (float(image_size[1]) - 1) / 2])


def _project_theta(model, theta, p):
    return project(core.camera_from_theta(model, theta), p)


def projection_jacobians(camera: Camera, rays: Array) -> Array:
    """``∂q/∂θ`` (N, 2, P) of the projections of points on ``rays`` (N, 3) (camera frame fixed)."""
    theta = jnp.concatenate([camera.intrinsics, camera.coeffs])
    return jax.vmap(lambda v: jax.jacfwd(lambda th: _project_theta(camera.model, th, v))(theta))(
        rays)


def covariance_from_rays(camera: Camera, cov_theta: Array, ray: Array) -> Array:
    """``J Σ_θ Jᵀ`` (..., 2, 2) for rays (..., 3) (``frame="camera"``, pure and jittable)."""
    J = projection_jacobians(camera, ray.reshape(-1, 3))
    cov = jnp.einsum("npi,ij,nqj->npq", J, cov_theta, J)
    return cov.reshape(ray.shape[:-1] + (2, 2))


def _check_cov(camera: Camera, cov_theta) -> Array:
    P = 5 + camera.model.n_coeffs
    cov = jnp.asarray(cov_theta, jnp.float64)
    if cov.shape != (P, P):
        names = " ".join(("fx fy cx cy skew",) + camera.model.coeff_names)
        raise InputError(f"cov_theta: expected ({P}, {P}) for model {camera.model.name!r} "
                         f"({names}), got {cov.shape}")
    return cov


def projection_covariance(camera: Camera, cov_theta: Array, q: Array) -> tuple[Array, Array]:
    """Covariance (..., 2, 2) px² of the reprojection of pixels ``q`` (..., 2), camera frame fixed.

    Args:
      camera: the calibrated camera.
      cov_theta: (P, P) covariance of ``θ = (fx fy cx cy skew, coeffs…)``
        (``Calibration.covariance``).
      q: (..., 2) pixels.

    Returns:
      The covariances and a ``converged`` flag per pixel (false where the pixel could not be
      unprojected: its covariance is then meaningless).
    """
    cov = _check_cov(camera, cov_theta)
    ray, ok = unproject(camera, jnp.asarray(q, jnp.float64))
    return _cov_rays_jit(camera, cov, ray), ok


_cov_rays_jit = jax.jit(covariance_from_rays)


def projection_uncertainty(camera: Camera, cov_theta: Array, q: Array, statistic: str = "worst"):
    """1σ reprojection uncertainty (..., ) px of pixels ``q`` (..., 2), ``frame="camera"``."""
    cov, ok = projection_covariance(camera, cov_theta, q)
    return jnp.where(ok, spread(cov, statistic), jnp.nan)


# one compiled program per model and number of pixels (unprojection, Jacobians and spread
# fused), instead of one small program per operation: a command computes its summary with a
# single trace and a single compilation-cache look-up
_projection_uncertainty_jit = jax.jit(projection_uncertainty, static_argnames=("statistic",))


SUMMARY_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False,
                            "xla_backend_optimization_level": 0}
"""XLA:CPU options of :func:`uncertainty_summary`'s program: its loop emitters instead of
the MLIR fusion emitters, and no LLVM optimisation. The program runs once per calibration
(about a millisecond either way) but its compilation is a good part of a command's first
start; with these it takes about a third of the CPU time. Its result differs from the default
options' by rounding (~1e-15 relative: a closed-form Jacobian and the unprojection's Newton
iterations, not an iterative fit; ``docs/startup.md``, "Cold cache")."""


@functools.cache
def _summary_jit(model, statistic: str):
    """:func:`projection_uncertainty` of arrays only (the exported program's arguments)."""
    return jax.jit(lambda intr, coeffs, cov, q: projection_uncertainty(
        Camera(intr, coeffs, model), cov, q, statistic),
        compiler_options=SUMMARY_COMPILER_OPTIONS)


def uncertainty_map(camera: Camera, cov_theta: Array, image_size, n_cols: int = 64,
                    statistic: str = "worst") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heat map of :func:`projection_uncertainty` over the image.

    Returns:
      ``u`` (n_cols,), ``v`` (n_rows,) pixel coordinates of the grid (corner to corner,
      ``n_rows`` keeping the aspect ratio) and the map (n_rows, n_cols), pixels, NaN where
      the pixel could not be unprojected.
    """
    u, v, grid = pixel_grid(image_size, n_cols, _n_rows(image_size, n_cols))
    return u, v, np.asarray(_projection_uncertainty_jit(camera, cov_theta, grid,
                                                        statistic=statistic))


def _n_rows(image_size, n_cols: int) -> int:
    return max(2, int(round(n_cols * float(image_size[1]) / float(image_size[0]))))


def pixel_grid(image_size, n_cols: int, n_rows: int) -> tuple[np.ndarray, ...]:
    """``u`` (n_cols,), ``v`` (n_rows,) and the pixels (n_rows, n_cols, 2) of a grid spanning
    the image corner to corner (outer pixel edges, ``-0.5 … size − 0.5``)."""
    w, h = float(image_size[0]), float(image_size[1])
    u, v = np.linspace(-0.5, w - 0.5, n_cols), np.linspace(-0.5, h - 0.5, n_rows)
    return u, v, np.stack(np.meshgrid(u, v), axis=-1)


def uncertainty_summary(camera: Camera, cov_theta: Array, image_size,
                        statistic: str = "worst") -> dict[str, Any]:
    """The numbers for ``calibration.json``: ``projection_uncertainty_px``.

    Returns:
      ``{"centre": px, "corners": [tl, tr, br, bl] px (None where not unprojectable),
      "corner_labels": [...], "worst_on_grid": px, "statistic": ..., "frame": "camera",
      "distance": None}`` (``distance`` None: with the camera frame fixed the result is the
      same at every distance).
    """
    pts = np.vstack([image_centre(image_size)[None, :], image_corners(image_size)])
    _, _, grid_px = pixel_grid(image_size, 32, _n_rows(image_size, 32))
    both = np.vstack([pts, grid_px.reshape(-1, 2)])  # one program for every pixel
    cov = _check_cov(camera, cov_theta)
    fn = _summary_jit(camera.model, statistic)
    out = np.asarray(_programs.call(_summary_name(camera.model, statistic), fn,
                                    camera.intrinsics, camera.coeffs, cov, both))
    vals, grid = out[: len(pts)], out[len(pts) :]

    def num(x):
        return None if not np.isfinite(x) else float(x)

    return {
        "centre": num(vals[0]),
        "corners": [num(x) for x in vals[1:]],
        "corner_labels": list(CORNER_LABELS),
        "worst_on_grid": num(np.nanmax(grid)) if np.any(np.isfinite(grid)) else None,
        "statistic": statistic,
        "frame": "camera",
        "distance": None,
    }


def _summary_name(model, statistic: str) -> str:
    return f"projection uncertainty {model!r} {statistic}"


def calibration_uncertainty(calibration, statistic: str = "worst") -> dict[str, Any] | None:
    """:func:`uncertainty_summary` of a :class:`jaxcal.calib.Calibration` (None: no covariance)."""
    cov = np.asarray(calibration.covariance)
    if not np.all(np.isfinite(cov)):
        return None
    return uncertainty_summary(calibration.camera, cov, calibration.image_size, statistic)


# ----------------------------------------------------------------------------- board frame


class Information(NamedTuple):
    """What ``frame="boards"`` needs: the blocks of the Gauss–Newton matrix at a solution.

    Attributes:
      theta: (P,) parameters; R (V, 3, 3), t (V, 3): ``T_cam_board`` of the views.
      tie: (P, P); W: (V, P, 6); Vb: (V, 6, 6); S: (P, P) Schur complement (tie coordinates,
        see :func:`jaxcal.diff.reduced_information`); sigma2: noise variance (px²);
      view_mask: (V,) views with points.
    """

    theta: Array
    R: Array
    t: Array
    tie: Array
    W: Array
    Vb: Array
    S: Array
    sigma2: Array
    view_mask: Array


def information(model, theta, R, t, data, tie, sigma2) -> Information:
    """:class:`Information` at a solution (``data`` a :class:`jaxcal.diff.CalibData`)."""
    _, W, Vb, S = reduced_information(model, theta, R, t, data, tie)
    return Information(theta, R, t, tie, W, Vb, S, jnp.asarray(sigma2),
                       jnp.any(data.weights > 0, axis=-1))


def covariance_boards(model, info: Information, ray: Array, distance: Array) -> Array:
    """Σ_q (2, 2) of one ray (3,) at ``distance`` (``inf`` allowed), ``frame="boards"``."""
    n_used = jnp.maximum(jnp.sum(info.view_mask), 1)
    wv = info.view_mask / n_used
    far = jnp.isinf(distance)
    d = jnp.where(far, 1.0, distance)
    p = d * ray
    # at infinity the point is a direction: translations drop out (p' / d as d → ∞)
    t_scale = jnp.where(far, 0.0, 1.0)

    def q_of(z, xi):
        theta = info.theta + info.tie @ z
        Rn, tn = jax.vmap(local_pose)(info.R, info.t, xi)
        back = jnp.einsum("vji,vj->vi", info.R, p[None, :] - t_scale * info.t)  # R_vᵀ(p − t_v)
        moved = jnp.einsum("vij,vj->vi", Rn, back) + t_scale * tn
        return _project_theta(model, theta, jnp.sum(wv[:, None] * moved, axis=0))

    xi0 = jnp.zeros((info.R.shape[0], 6), info.theta.dtype)
    Jz, Jxi = jax.jacfwd(q_of, argnums=(0, 1))(jnp.zeros_like(info.theta), xi0)  # (2,P), (2,V,6)
    Vinv_Wt = jnp.linalg.solve(info.Vb, jnp.swapaxes(info.W, -1, -2))  # (V, 6, P)
    A = Jz - jnp.einsum("avk,vkp->ap", Jxi, Vinv_Wt)
    free = jnp.any(info.tie != 0, axis=0)
    A = jnp.where(free[None, :], A, 0.0)
    Vinv_bt = jnp.linalg.solve(info.Vb, jnp.swapaxes(Jxi, 0, 1).transpose(0, 2, 1))  # (V, 6, 2)
    pose_part = jnp.einsum("avk,vkb->ab", Jxi, Vinv_bt)
    return info.sigma2 * (A @ jnp.linalg.solve(info.S, A.T) + pose_part)


def projection_covariance_boards(model, info: Information, rays_: Array, distance: float) -> Array:
    """:func:`covariance_boards` over rays (..., 3) (jitted per model)."""
    flat = jnp.asarray(rays_, jnp.float64).reshape(-1, 3)
    out = _boards_batch(model, info, flat, jnp.asarray(distance, jnp.float64))
    return out.reshape(rays_.shape[:-1] + (2, 2))


@functools.partial(jax.jit, static_argnums=0)
def _boards_batch(model, info, flat, distance):
    return jax.vmap(lambda v: covariance_boards(model, info, v, distance))(flat)


def typical_distance(tvecs: Array) -> float:
    """Median distance of the board origins from the camera (board units)."""
    d = np.linalg.norm(np.asarray(tvecs), axis=-1)
    return float(np.median(d)) if d.size else math.inf
