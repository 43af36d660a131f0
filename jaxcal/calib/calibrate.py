"""Planar-target calibration, the user-facing entry point (validation → traced fit → result)."""

from __future__ import annotations

import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal._errors import InputError
from jaxcal.calib import core, lm, zhang
from jaxcal.calib.config import FitConfig
from jaxcal.calib.observations import Observations, make_observations
from jaxcal.calib.result import Calibration, build_calibration, parameter_names
from jaxcal.geometry import so3
from jaxcal.models import LensModel, model_from_name

GROUPS = {
    "principal_point": ("cx", "cy"),
    "focal_length": ("fx", "fy"),
    "tangential": ("p1", "p2"),
    "prism": ("s1", "s2", "s3", "s4"),
    "tilt": ("tx", "ty"),
}
PARALLEL_PLANES_DEG = 3.0  # plane orientations (in conditioned pixels) all within this angle


def tie_matrix(model: LensModel, fix: Sequence[str]) -> tuple[np.ndarray, bool]:
    """The (P, P) tie matrix for a list of fixed names/groups, and whether fx/fy is tied.

    Raises:
      InputError: an unknown name (the message lists the valid ones).
    """
    names = parameter_names(model)
    tie = np.eye(len(names))
    aspect = False
    for item in fix:
        key = item.strip()
        if not key:
            continue
        if key == "aspect_ratio":
            aspect = True
            continue
        targets = GROUPS.get(key, (key,))
        for name in targets:
            if name not in names:
                if key in GROUPS and model.family != "opencv":
                    continue  # e.g. "tangential" on a model without tangential terms
                valid = ", ".join(names + tuple(GROUPS) + ("aspect_ratio",))
                raise InputError(
                    f"fix: unknown parameter {key!r} for model {model.name!r}; valid: {valid}"
                )
            j = names.index(name)
            tie[j, j] = 0.0
    if aspect:
        if tie[0, 0] == 0 or tie[1, 1] == 0:
            raise InputError("fix: aspect_ratio cannot be combined with fixing fx or fy")
        tie[:, 0] = 0.0
        tie[0, 1] = 1.0  # fx moves with fy (scaled by the aspect ratio below)
    return tie, aspect


_homographies = jax.jit(zhang.homographies)


def _check_views(obs: Observations, names: Sequence[str], image_size) -> None:
    n_views = obs.n_views
    if n_views < 3:
        raise InputError(f"calibration needs at least 3 usable views, got {n_views}")
    w, h = image_size
    if not (w > 0 and h > 0):
        raise InputError(f"image_size: expected positive (width, height), got {image_size}")
    # For views of parallel planes the first two homography columns span the same plane
    # (K·span(r1, r2)), whatever K is: compare the normals of those spans.
    A = np.asarray(zhang._conditioner(jnp.array([float(w), float(h)])))
    Hs = np.asarray(_homographies(obs.object_points, obs.image_points, obs.mask))
    normals = []
    for i in range(n_views):
        H = A @ Hs[i]
        if not np.all(np.isfinite(H)):
            raise InputError(f"{names[i]}: no homography from board to image (degenerate points)")
        n = np.cross(H[:, 0], H[:, 1])
        normals.append(n / np.linalg.norm(n))
    normals = np.array(normals)
    cosines = np.abs(normals @ normals[0])
    if np.all(cosines > np.cos(np.radians(PARALLEL_PLANES_DEG))):
        raise InputError(
            f"all {n_views} board planes are parallel (normals within {PARALLEL_PLANES_DEG}°): "
            "Zhang's method needs views of the board at different orientations"
        )


def _robust_weights(res_px: np.ndarray, mask: np.ndarray, loss: str, scale: float) -> np.ndarray:
    e = np.linalg.norm(res_px, axis=-1)
    if loss == "huber":
        w = np.where(e <= scale, 1.0, scale / np.maximum(e, 1e-300))
    elif loss == "cauchy":
        w = 1.0 / (1.0 + (e / scale) ** 2)
    else:
        w = np.ones_like(e)
    return np.where(mask, w, 0.0)


def calibrate(
    object_points: Sequence | Observations,
    image_points: Sequence | None = None,
    image_size: tuple[int, int] = (0, 0),
    model: str | LensModel = "opencv5",
    *,
    view_names: Sequence[str] | None = None,
    fix: Sequence[str] = ("skew",),
    loss: str = "linear",
    loss_scale_px: float = 1.0,
    reject_outliers: float | None = None,
    max_iter: int = 100,
    irls_rounds: int = 5,
) -> Calibration:
    """Calibrate a camera from views of a planar target.

    Args:
      object_points: V arrays (N_i, 3) of board points (z = 0), or an :class:`Observations`.
      image_points: V arrays (N_i, 2) of detected corners, pixels (OpenCV's pixel centres).
      image_size: (width, height) in pixels.
      model: a model name (:data:`jaxcal.models.MODEL_NAMES`) or a :class:`LensModel`.
      view_names: names for the views (file names), used in messages and results.
      fix: parameters kept at their start value: names (``fx fy cx cy skew`` and the model's
        coefficients) or groups ``principal_point``, ``focal_length``, ``tangential``,
        ``prism``, ``tilt``, and ``aspect_ratio`` (fx/fy = 1, as OpenCV's
        ``CALIB_FIX_ASPECT_RATIO`` without a guess). Coefficients start at 0, so fixing one is
        OpenCV's ``CALIB_FIX_K1``…, ``CALIB_ZERO_TANGENT_DIST``. Skew is fixed by default.
      loss: ``linear`` (least squares), ``huber`` or ``cauchy`` on the per-point reprojection
        error (by iteratively reweighted least squares), scale ``loss_scale_px``.
      reject_outliers: if given, points whose error exceeds this many robust standard
        deviations are removed and the fit repeated until none is; they are reported.
      max_iter: LM iteration cap per solve.

    Returns:
      A :class:`Calibration`.

    Raises:
      InputError: naming the view or argument: fewer than 3 views, fewer than 4 points in a
        view, collinear board points, NaN/inf, mismatched counts, all board planes parallel,
        unknown model or parameter names.
    """
    t_start = time.perf_counter()
    if isinstance(model, str):
        model = model_from_name(model)
    elif not isinstance(model, LensModel):
        raise TypeError(f"model: expected a model name or LensModel, got {type(model).__name__}")
    config = FitConfig(
        fix=fix,
        loss=loss,
        loss_scale_px=loss_scale_px,
        reject_outliers=reject_outliers,
        max_iter=max_iter,
        irls_rounds=irls_rounds,
    )
    if isinstance(object_points, Observations):
        obs = object_points
        names = tuple(view_names or [f"view {i}" for i in range(obs.n_views)])
    else:
        if image_points is None:
            raise InputError("image_points: required with per-view object_points")
        names = tuple(view_names or [f"view {i}" for i in range(len(object_points))])
        obs = make_observations(object_points, image_points, names)
    try:
        w_img, h_img = (int(image_size[0]), int(image_size[1]))
    except (TypeError, ValueError, IndexError):
        raise InputError(f"image_size: expected (width, height), got {image_size!r}") from None
    _check_views(obs, names, (w_img, h_img))

    tie, aspect = tie_matrix(model, config.fix)
    options = lm.LMOptions(max_iter=max_iter)
    size = jnp.array([float(w_img), float(h_img)])
    n_views, n_max = obs.mask.shape
    obs = _pad_to_bucket(obs)
    mask = np.asarray(obs.mask)
    base_w = mask.astype(np.float64)

    fit = core.jitted_fit(model)
    res = fit(
        obs.object_points,
        obs.image_points,
        jnp.asarray(base_w),
        size,
        jnp.asarray(tie),
        jnp.asarray(1.0),
        options,
    )
    refine = core.jitted_refine(model)
    total_iters = int(res.iterations)
    weights = base_w

    def residuals(r, w):
        # unweighted residuals of the points in use (every weight in use is > 0)
        rr = np.asarray(r.residuals).reshape(w.shape + (2,))
        return np.where(w[..., None] > 0, rr / np.sqrt(np.where(w > 0, w, 1.0))[..., None], 0.0)

    def resume(r, w):
        return refine(
            r.theta,
            r.R,
            r.t,
            obs.object_points,
            obs.image_points,
            jnp.asarray(w),
            jnp.asarray(tie),
            options,
        )

    rejected: list[tuple[str, int]] = []
    use = mask.copy()
    for _round in range(10):
        weights = use.astype(np.float64)
        if loss != "linear":
            for _ in range(irls_rounds):
                weights = _robust_weights(residuals(res, weights), use, loss, loss_scale_px)
                res = resume(res, weights)
                total_iters += int(res.iterations)
        if reject_outliers is None:
            break
        e = np.linalg.norm(residuals(res, weights), axis=-1)
        sigma = np.median(e[use]) / np.sqrt(2 * np.log(2))  # Rayleigh median → σ
        bad = use & (e > reject_outliers * sigma)
        if not bad.any():
            break
        for v, i in zip(*np.nonzero(bad), strict=True):
            rejected.append((names[v], int(i)))
        use = use & ~bad
        if np.any(use[:n_views].sum(axis=1) < 4):
            v = int(np.argmin(use[:n_views].sum(axis=1)))
            raise InputError(f"{names[v]}: fewer than 4 points left after outlier rejection")
        weights = use.astype(np.float64)
        res = resume(res, weights)
        total_iters += int(res.iterations)

    r = residuals(res, weights)[:n_views, :n_max]
    return _result(
        model,
        (w_img, h_img),
        names,
        res,
        r,
        tie,
        use[:n_views, :n_max],
        rejected,
        total_iters,
        time.perf_counter() - t_start,
        config,
    )


VIEW_BUCKET = 8
POINT_BUCKET = 32


def _pad_to_bucket(obs: Observations) -> Observations:
    """Pad views and points up to multiples of the buckets (masked), so that calibrations of
    similar sizes share one compiled program."""
    V, N = obs.mask.shape
    Vb = -(-V // VIEW_BUCKET) * VIEW_BUCKET
    Nb = -(-N // POINT_BUCKET) * POINT_BUCKET
    if (Vb, Nb) == (V, N):
        return obs
    O = np.zeros((Vb, Nb, 3))
    Q = np.zeros((Vb, Nb, 2))
    M = np.zeros((Vb, Nb), bool)
    O[:V, :N], Q[:V, :N], M[:V, :N] = obs.object_points, obs.image_points, obs.mask
    # finite filler: copies of each view's first point, and of view 0 for the padded views
    O[:V, N:], Q[:V, N:] = O[:V, :1], Q[:V, :1]
    O[V:], Q[V:] = O[0, 0], Q[0, 0]
    return Observations(jnp.asarray(O), jnp.asarray(Q), jnp.asarray(M))


_log_jit = jax.jit(so3.log)


def _result(model, image_size, names, res, r, tie, use, rejected, iters, elapsed, config):
    # covariance from the (weighted) normal matrix of the last solve: for a robust loss this is
    # the usual IRLS approximation
    n_views = len(names)
    return build_calibration(
        model,
        image_size,
        names,
        np.asarray(res.theta),
        np.asarray(_log_jit(res.R))[:n_views],
        np.asarray(res.t),
        r,
        use,
        np.asarray(tie),
        np.asarray(res.reduced),
        lm.STATUS_NAMES.get(int(res.status), "failed"),
        iters,
        rejected=rejected,
        config=config,
        extras={"time_s": elapsed},
        warn_singular=True,
    )
