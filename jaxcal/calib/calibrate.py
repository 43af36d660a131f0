"""Planar-target calibration, the user-facing entry point (validation → traced fit → result)."""

from __future__ import annotations

import time
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from jaxcal import _programs
from jaxcal._errors import InputError
from jaxcal._status import status_name
from jaxcal.calib import core, lm
from jaxcal.calib import prior as coeff_prior
from jaxcal.calib.config import FitConfig
from jaxcal.calib.observations import Observations
from jaxcal.calib.problem import (
    ScreenedViews,
    build_problem,
    fit_size,
    pad_views,
)
from jaxcal.calib.result import Calibration, build_calibration, parameter_names
from jaxcal.calib.robust import robust_refit, unweighted
from jaxcal.geometry import so3
from jaxcal.models import LensModel, as_model

GROUPS = {
    "principal_point": ("cx", "cy"),
    "focal_length": ("fx", "fy"),
    "tangential": ("p1", "p2"),
    "prism": ("s1", "s2", "s3", "s4"),
    "tilt": ("tx", "ty"),
}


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
    on_bad_view: str = "raise",
    prior: bool | float | None = None,
) -> Calibration:
    """Calibrate a camera from views of a planar target.

    Args:
      object_points: V arrays (N_i, 3) of board points (z = 0), or an :class:`Observations`
        (its masked-out points are left out).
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
      irls_rounds: reweighting rounds of a robust loss.
      on_bad_view: ``"raise"`` (default): a view with fewer than 4 points or with collinear
        board or image points is an :class:`InputError` naming it; ``"drop"``: such views are
        left out and listed in ``extras["dropped_views"]`` (:mod:`jaxcal.calib.problem`).
      prior: the light prior on the rational coefficients of :mod:`jaxcal.calib.prior`
        (well-posing the numerator/denominator valley of ``opencv8``…, ``rational-*``):
        ``True`` at its default strength, a number λ ≥ 0 for that strength, ``None``/``False``
        (default): none. Ignored for models without a rational term.

    Returns:
      A :class:`Calibration` (its ``config`` records the fit configuration).

    Raises:
      InputError: naming the view or argument: fewer than 3 views, fewer than 4 points in a
        view, collinear board or image points, NaN/inf, mismatched counts, all board planes
        parallel, unknown model or parameter names.
    """
    t_start = time.perf_counter()
    model = as_model(model)
    config = FitConfig(
        fix=fix,
        loss=loss,
        loss_scale_px=loss_scale_px,
        reject_outliers=reject_outliers,
        max_iter=max_iter,
        irls_rounds=irls_rounds,
        prior=coeff_prior.resolve_strength(model, prior),
    )
    if isinstance(object_points, Observations):
        m = np.asarray(object_points.mask)
        image_points = [np.asarray(object_points.image_points)[v][m[v]] for v in range(len(m))]
        object_points = [np.asarray(object_points.object_points)[v][m[v]] for v in range(len(m))]
    elif image_points is None:
        raise InputError("image_points: required with per-view object_points")
    problem = build_problem([(object_points, image_points, image_size, view_names)],
                            on_bad_view=on_bad_view)
    return fit_views(problem.cameras[0], model, config, t_start=t_start)


def _fit_args(views: ScreenedViews, model: LensModel, config: FitConfig) -> tuple:
    """The fit program's arguments for ``views`` (padded to :func:`fit_size`) and ``tie``."""
    w_img, h_img = views.image_size
    tie, _ = tie_matrix(model, config.fix)
    size = np.array([float(w_img), float(h_img)])
    padded = pad_views([views], *fit_size(views.n_views, views.n_points_max))
    # NumPy arguments: the program takes them as they are (jnp.asarray would compile and run
    # a copy program per shape, a lowering and a cache look-up each in a fresh process)
    O, Q = np.asarray(padded.o[0]), np.asarray(padded.q[0])
    options = lm.LMOptions(max_iter=config.max_iter)
    return (O, Q, np.asarray(padded.w[0]), size, np.asarray(tie), np.asarray(1.0), options), tie


def fit_views(
    views: ScreenedViews,
    model: LensModel,
    config: FitConfig,
    *,
    t_start: float | None = None,
    theta0: np.ndarray | None = None,
) -> Calibration:
    """Calibrate one camera from screened views (:func:`jaxcal.calib.problem.build_problem`).

    The traced fit (:func:`jaxcal.calib.core.fit_arrays`) on the padded size of
    :func:`jaxcal.calib.problem.fit_size`, then the
    robust loss and outlier rejection of ``config`` (:mod:`jaxcal.calib.robust`), then the
    result (:func:`jaxcal.calib.result.build_calibration`). :func:`calibrate` is this after
    validation; a rig (:mod:`jaxcal.rig`) starts from it per camera. ``theta0`` (P,) replaces
    the Zhang start of the intrinsics and coefficients (the poses still start from Zhang's).
    """
    t_start = time.perf_counter() if t_start is None else t_start
    names = views.view_names
    w_img, h_img = views.image_size
    n_views, n_max = views.n_views, views.n_points_max
    args, tie = _fit_args(views, model, config)
    O, Q, options = args[0], args[1], args[6]
    mask = args[2] > 0
    if config.prior > 0:  # the coefficient prior (jaxcal.calib.prior)
        scale = (jnp.asarray(coeff_prior.prior_scale(model, config.prior)),)
        fit, refine = coeff_prior.jitted_fit(model, theta0 is not None), coeff_prior.jitted_refine(
            model
        )
    else:
        scale, fit, refine = (), core.jitted_fit(model, theta0 is not None), core.jitted_refine(
            model
        )
    if theta0 is None and not scale:
        res = _programs.call(f"fit {model!r}", fit, *args)
    elif theta0 is None:
        res = fit(*args, *scale)
    else:
        res = fit(*args, jnp.asarray(theta0, jnp.float64), *scale)

    def resume(r, w):
        if scale:
            return refine(r.theta, r.R, r.t, O, Q, jnp.asarray(w), jnp.asarray(tie), options,
                          *scale)
        return _programs.call(f"refine {model!r}", refine, r.theta, r.R, r.t, O, Q,
                              np.asarray(w), np.asarray(tie), options)

    first_iters = int(res.iterations)
    if config.loss == "linear" and config.reject_outliers is None:
        # the plain fit: weights 1 on the points, 0 elsewhere, so the solver's √w·e already is
        # the residual and is 0 off the points (core.make_residual); build_calibration masks it
        use, rejected, iters = mask, [], 0
        r = np.asarray(res.residuals)[:n_views, :n_max]
    else:
        res, weights, use, rejected, iters = robust_refit(
            res, np.asarray(mask), resume, lambda idx: (names[idx[0]], idx[1]),
            lambda idx: names[idx[0]], loss=config.loss, loss_scale_px=config.loss_scale_px,
            reject_outliers=config.reject_outliers, irls_rounds=config.irls_rounds,
        )
        r = unweighted(res.residuals, weights)[:n_views, :n_max]
    extras: dict = {"time_s": time.perf_counter() - t_start}
    if views.dropped_views:
        extras["dropped_views"] = [{"view": v, "reason": why} for v, why in views.dropped_views]
    # covariance from the (weighted) normal matrix of the last solve: for a robust loss this is
    # the usual IRLS approximation
    return build_calibration(
        model,
        (w_img, h_img),
        names,
        np.asarray(res.theta),
        so3.log_host(np.asarray(res.R)[:n_views]),
        np.asarray(res.t),
        r,
        use[:n_views, :n_max],
        tie,
        np.asarray(res.reduced),
        status_name(res.status),
        first_iters + iters,
        rejected=rejected,
        config=config,
        extras=extras,
        warn_singular=True,
    )

