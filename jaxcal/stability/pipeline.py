"""Certified-stable calibration: unconstrained fit, diagnosis, warm start, refinement, certificate.

:func:`calibrate_stable` runs the pipeline of ``docs/stability.md`` ("Pipeline"), after the
calibration procedure of Heller, Henrion & Pajdla, ACCV 2014:

1. :func:`jaxcal.calib.calibrate` without constraints;
2. :func:`jaxcal.stability.diagnose` on ``[0, r̄]``: ``r̄`` is the undistorted radius of the image
   corners under that fit (or the user's ``r_max`` / ``fov_deg``). If it is certified (and
   covers the image) it is returned as it is: the constraints cost nothing;
3. otherwise the warm start (:func:`jaxcal.stability.warm_start_covering_image`, Clarabel) with K
   and the poses of step 1 fixed: ``p_i`` the undistorted points from the poses, ``û_i = K⁻¹q_i``;
   OpenCV's tangential terms held fixed through the offset. The interval is enlarged (fit →
   undistort corners → enlarge) until it covers the image corners. Bilinear constraints get a
   small budget of sequential convex steps (``WARM_BILINEAR_STEPS``): the refinement keeps
   them exactly, so a feasible start suffices;
4. the constrained refinement of everything on the reprojection error
   (:func:`jaxcal.stability.refine.refine_stable`), keeping the Gram constraints and the image
   corners inside the certified interval; while the corners press against the interval's
   end it is enlarged and the warm start and refinement redone, unless
   the RMS is already within ``ENLARGE_RMS_RATIO`` of the unconstrained fit's;
5. the certificate: :func:`diagnose` on the final coefficients, independently of the Gram
   matrices. If the refinement does not pass it, the warm start's certified coefficients are kept
   and only K and the poses are refined (``method = "warm start only"``). On the whole image
   the corners' radius is found under the final model (:func:`image_certificate`);
6. when the constraints cannot be met on the image (:class:`ConstraintsNotMet`) or the result is
   not certified, the fall-back order of :func:`fallback_chain` (larger degree, other radial
   variable, fisheye, division), recorded in ``extras["stability"]["fallback"]``.

Host-side orchestration; the traced parts are the calibration's and the refinement's jitted
solvers.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from typing import Any

import jax.numpy as jnp
import numpy as np

from jaxcal._errors import InputError
from jaxcal.calib import Calibration, calibrate, tie_matrix
from jaxcal.calib import lm as calib_lm
from jaxcal.calib.problem import build_views, coarse_size, pad_views
from jaxcal.calib.result import build_calibration
from jaxcal.geometry import so3
from jaxcal.models import (
    Division,
    Fisheye,
    LensModel,
    OpenCV,
    RationalRadial,
    model_from_name,
)
from jaxcal.stability.constraints import expand
from jaxcal.stability.diagnose import Diagnosis, diagnose
from jaxcal.stability.families import _FREE_DEGREES, radial_family, radial_indices
from jaxcal.stability.map2d import MapCertificate, certify_calibration
from jaxcal.stability.radius import (
    PINHOLE_WARN_ANGLE_DEG,
    image_corners,
    radius_from_fov,
    radius_from_image,
)
from jaxcal.stability.refine import (
    INNER_OPTIONS,
    ALOptions,
    StableRefinement,
    model_degrees,
    refine_stable,
)
from jaxcal.stability.shape_choice import (
    check_mode,
    choose_shape,
    cover_px,
    fit_with_shape,
    pixel_coverage,
    shape_record,
)
from jaxcal.stability.warm_start import data_radius, warm_start, warm_start_covering_image

SUPPORTED_MODELS = ("pinhole", *_FREE_DEGREES, "opencv4", "opencv5", "opencv8", "opencv12",
                    "opencv14", "division", "fisheye")
MAX_PINHOLE_ANGLE_DEG = 85.0  # a pinhole model's certified interval may reach atan(r̄) ≤ this
CORNER_SLACK = 1e-6  # r̄ = (1 + slack) × the corners' radius when the fit is checked as it is
COVER_GROW = 1.15  # r̄ ← grow × r_corners in the covering warm start
COVER_ROUNDS = 12
WARM_MARGIN = 1e-6  # margin of the warm start (relative, system.py normalisation)
REFINE_MARGIN = 1e-7  # margin of the refinement (relative, refine.py normalisation)
ENLARGE_ROUNDS = 4  # refinements with r̄ enlarged while the corners press against its end
PRESSING_RATIO = 1.02  # the corners press when their radius × this exceeds r̄
# no enlargement round once a certified round's RMS is within this factor of the unconstrained
# fit's (the interval's end then costs the fit too little for another warm start + refinement)
ENLARGE_RMS_RATIO = 1.003
FALLBACK_OUTER = 3  # outer iterations of the K/pose refinement at fixed distortion
# the warm start's budget for bilinear constraints: a feasible, roughly fitted start is all the
# refinement needs (it keeps the bilinear constraints exactly); the warm start's own default
# (20 sequential convex steps to a relative decrease of 1e-6) took most of a repaired fit's
# time and gave no better refinement (docs/stability.md, "Where the time goes")
WARM_BILINEAR_STEPS = 3
WARM_REL_TOL = 1e-3

REFINEMENT_KEYS = ("status", "violation", "outer_iterations", "lm_iterations", "certified",
                   "min_gram_eigenvalue")  # of StableRefinement, in extras["stability"]
METHOD_UNCONSTRAINED = "unconstrained already stable"
METHOD_REFINED = "warm start + AL refinement"
METHOD_WARM = "warm start only"


class ConstraintsNotMet(InputError):
    """The constraints cannot be met on the interval the image needs, for this model (the warm
    start found no certified distortion, no interval covers the image corners, or the corners
    lie past what a pinhole-based model can represent: ``past_pinhole_limit``). What
    :func:`calibrate_stable` falls back from (``docs/stability.md``, "Fall-back order")."""

    def __init__(self, message: str, past_pinhole_limit: bool = False):
        super().__init__(message)
        self.past_pinhole_limit = past_pinhole_limit


def _offset(model: LensModel, coeffs: np.ndarray, p_cam: np.ndarray) -> np.ndarray | None:
    """OpenCV's non-radial part of the distortion at the points (held fixed in the warm start)."""
    if not isinstance(model, OpenCV):
        return None
    fam = radial_family(model.name)
    c = np.asarray(coeffs, float).copy()
    c[radial_indices(model.name, fam)] = 0.0
    p = p_cam[:, :2] / p_cam[:, 2:3]
    return np.asarray(model.distort(jnp.asarray(c), jnp.asarray(p))) - p


def _roots_by_constraint(d: Diagnosis) -> dict[str, list[float]]:
    return {c.name: [float(v) for v in c.roots] for c in d.checks}


def _verdict(d: Diagnosis, family, r_bar, covers, corner_r, method, reason,
             whole_image: bool = True, map2d: MapCertificate | None = None) -> dict[str, Any]:
    """The certificate's entries of ``extras["stability"]`` (see :func:`calibrate_stable`).

    ``certified`` needs the exact diagnosis on ``[0, r̄]`` *and*, unless the user chose the
    interval (``whole_image`` False), that interval reaching the undistorted radius of every
    image corner under the fitted model itself (``covers``): a model whose map folds back
    before the corners, so that they have no undistorted radius at all, is not certified,
    whatever the Gram matrices of the optimiser said. With non-radial terms (OpenCV's
    tangential, prism, tilt) it also needs the 2-D map's certificate (``map2d``,
    :mod:`jaxcal.stability.map2d`): no fold, injective, the image covered."""
    certified = (bool(d.stable) and (bool(covers) or not whole_image)
                 and (map2d is None or map2d.certified is not False))
    return {"certified": certified, "r_max": float(r_bar), "roots": _roots_by_constraint(d),
            "map2d": None if map2d is None else map2d.to_dict(),
            "min_margin": d.min_margin, "covers_image": bool(covers), "corner_radius": corner_r,
            "method": method, "fallback_reason": reason,
            "warning": _angle_warning(family, r_bar, d.g)}


def _request(model, constraints, r_max, fov_deg):
    """``(model, constraint names, family, the user's interval or None)``, checked before
    anything is fitted."""
    if isinstance(model, str):
        model = model_from_name(model)
    if model.name not in SUPPORTED_MODELS:
        raise InputError(
            f"model: calibrate_stable supports {', '.join(SUPPORTED_MODELS)}; got {model.name!r}"
        )
    names = expand(constraints)
    if r_max is not None and fov_deg is not None:
        raise InputError("give r_max or fov_deg, not both")
    n, m = model_degrees(model)
    family = radial_family(model.name, n, m)
    user_r = None
    if r_max is not None:
        user_r = float(r_max)
        if not (math.isfinite(user_r) and user_r > 0):
            raise InputError(f"r_max: expected a positive finite radius, got {r_max!r}")
    elif fov_deg is not None:
        if family.argument == "r_d":
            raise InputError(
                "fov_deg: the division model is certified in the distorted radius r_d, which a "
                "field of view does not fix before λ is known; give r_max (r_d) or neither"
            )
        user_r = radius_from_fov(model.name, math.radians(float(fov_deg)), n=n, m=m)
    return model, names, family, user_r


def _unconstrained_interval(model, cal, user_r, size, data_r):
    """(r̄ to diagnose the unconstrained fit on, whether it covers the image, corner radius)."""
    n, m = model_degrees(model)
    rad = radius_from_image(model.name, np.asarray(cal.dist_coeffs), cal.K, size, n=n, m=m)
    if user_r is not None:
        covers = rad.reached and rad.r_max is not None and rad.r_max <= user_r
        return user_r, covers, rad.r_max
    if rad.reached:
        return rad.r_max * (1 + CORNER_SLACK), True, rad.r_max
    # the fit cannot reach the corners: diagnose where it fails, beyond the data
    end = rad.branch_end if rad.branch_end is not None else data_r
    return 1.05 * max(end, data_r), False, None


def calibrate_stable(
    object_points: Sequence,
    image_points: Sequence,
    image_size: tuple[int, int],
    model: str | LensModel = "rational-r",
    *,
    constraints: str | Sequence[str] | None = None,
    r_max: float | None = None,
    fov_deg: float | None = None,
    view_names: Sequence[str] | None = None,
    fix: Sequence[str] = ("skew",),
    al_options: ALOptions = ALOptions(),
    lm_options: calib_lm.LMOptions = INNER_OPTIONS,
    fallback: bool = True,
    global_warm_start: bool = False,
    unconstrained: Calibration | None = None,
    shape: str = "none",
    **calibrate_kwargs,
) -> Calibration:
    """Calibrate with a radial distortion certified stable on the whole image (or ``[0, r_max]``).

    Args:
      object_points, image_points, image_size, view_names, fix: as :func:`jaxcal.calib.calibrate`.
      model: one of :data:`SUPPORTED_MODELS` (default ``rational-r``, the 3/3 form of Heller
        et al. 2014).
        OpenCV models: the radial part ``k1 k2 k3 (k4 k5 k6)`` is constrained; the tangential
        ``p1 p2`` (and ``opencv12/14``'s prism ``s1…s4`` and tilt ``τx τy``) are free in the
        refinement and held fixed (as an offset) in the warm start; the 2-D certificate
        (:mod:`jaxcal.stability.map2d`) covers them in ``certified``.
        ``fisheye``: ``θ_d(θ)`` positive and increasing up to the corners' θ. ``division``
        (Fitzgibbon 2001, ``r = r_d / (1 + λ r_d²)``): certified in the distorted radius on
        ``[0, r̄_d]``, the corners' ``|K⁻¹q|`` inside it.
      constraints: catalogue names or aliases (:mod:`jaxcal.stability.constraints`). Default
        ``stable`` = no pole, ``L > 0``, injective radial map: what "the undistortion is
        well-defined on the whole image" means, for any lens (barrel or pincushion). Add
        ``barrel`` / ``decreasing`` (or ``pincushion`` / ``increasing``) when the lens type
        is known; the ``f ≥ 1, g ≥ 1`` of Heller et al. 2014 is the alias ``seed``. With None
        and ``shape="auto"`` (on the whole image) those shape constraints may be added
        automatically (``shape`` below); given names are never changed.
      shape: ``"none"`` (default): the constraints as given. ``"auto"``: with ``constraints``
        None, on the whole image, and the observed points short of the image corners, add
        ``barrel,decreasing`` (or ``pincushion,increasing``) when the unconstrained fit's
        ``L`` has that shape on the whole observed range, keeping that fit only if certified
        at RMS ≤ 1.02× the unconstrained fit's (:mod:`jaxcal.stability.shape_choice`);
        ``extras["stability"]["shape"]`` records the decision. Not the default: on the
        synthetic wide-angle suite it did not lower the corner error (``docs/stability.md``,
        "Extrapolation to the image corners").
      r_max: certify on ``[0, r_max]`` (radial argument: r, or θ for fisheye) instead of the
        image corners' radius; the result says whether it covers the image.
      fov_deg: certify up to this diagonal field of view instead (``r = tan(fov/2)``; θ for
        fisheye). Pinhole-based models refuse ``fov ≥ 180°``.
      al_options, lm_options: knobs of the constrained refinement (outer / inner loops).
      fallback: on the whole image (no ``r_max`` / ``fov_deg``), when the constraints cannot
        be met for ``model`` or its result is not certified, try the models of
        :func:`fallback_chain` in order and return the first certified one (``cal.model``
        then differs from ``model``; ``extras["stability"]["fallback"]`` says what was done).
      global_warm_start: also solve the warm start's bilinear constraints globally by the
        moment relaxation (:mod:`jaxcal.stability.global_warm`; ``docs/stability.md``, "Global
        warm start"), with a certificate of global optimality where it is tight. Off by
        default: it costs 0.5–10 s per repaired fit, as much as the refinement; the local
        sequential-convex warm start runs either way.
      unconstrained: the unconstrained fit of step 1, already computed for these views with
        this ``model``, ``fix`` and ``calibrate_kwargs`` (e.g. by
        :func:`jaxcal.batch.calibrate_batch`, equal to :func:`jaxcal.calib.calibrate` to the
        solver's precision); step 1 is then skipped (the fall-back models fit their own).
      calibrate_kwargs: passed to :func:`jaxcal.calib.calibrate` (``loss``,
        ``reject_outliers``, ``max_iter``, ...). Robust losses and outlier rejection act on the
        unconstrained fit; its inlier mask is kept and the constrained refinement is least
        squares on those points.

    Returns:
      A :class:`Calibration` (RMS, per-view RMS, residuals, std_dev and status at the final
      parameters) with ``extras["stability"]``: ``certified`` (the exact diagnosis on
      ``[0, r_max]`` and, without ``r_max``/``fov_deg``, the image corners inside that interval
      under the fitted model; with non-radial terms also the 2-D map's certificate),
      ``map2d`` (:meth:`jaxcal.stability.map2d.MapCertificate.to_dict`, None for radial
      models), ``r_max``, ``argument``,
      ``constraints``, ``roots`` (per constraint, in ``[0, r_max]``; empty when certified),
      ``min_margin``, ``covers_image``, ``corner_radius``, ``unconstrained_rms_px``,
      ``unconstrained_certified``, ``unconstrained_roots``, ``method``
      (``"unconstrained already stable"``, ``"warm start + AL refinement"`` or
      ``"warm start only"``), ``fallback_reason``, ``warning`` (a pinhole interval past 80°
      off axis), ``refinement`` (rounds, violation, iterations), ``warm_start``, ``time_s`` and,
      with ``fallback``, ``fallback`` (``taken``, ``requested_model``, ``model``, ``steps``,
      ``note``).
      ``std_dev``/``covariance``: Gauss–Newton at the final parameters, the shape constraints
      ignored (exact where none is active; an overstatement of the coefficients' uncertainty
      where one is); in ``warm start only`` the coefficients are fixed (0).

    Raises:
      InputError: unsupported model, both ``r_max`` and ``fov_deg``, a field of view a pinhole
        model cannot represent, ``fov_deg`` with the division model.
      ConstraintsNotMet: (an InputError) the constraints cannot be met on the interval: with
        ``fallback``, only when every model of the fall-back order raised it.
    """
    t_start = time.perf_counter()
    model, names, family, user_r = _request(model, constraints, r_max, fov_deg)
    auto_shape = check_mode(shape) == "auto" and constraints is None and user_r is None
    n, m = model_degrees(model)
    size = (int(image_size[0]), int(image_size[1]))
    if fallback and user_r is None:
        def fit(candidate: LensModel) -> Calibration:
            return calibrate_stable(
                object_points, image_points, size, candidate,
                constraints=None if auto_shape else names, shape=shape,
                view_names=view_names, fix=fix, al_options=al_options, lm_options=lm_options,
                fallback=False, global_warm_start=global_warm_start,
                unconstrained=unconstrained if candidate is model else None, **calibrate_kwargs)

        return _with_fallback(model, fit)

    if unconstrained is not None and (model_label(unconstrained.model) != model_label(model)
                                      or tuple(unconstrained.image_size) != size):
        raise InputError(f"unconstrained: a {model_label(unconstrained.model)} fit of a "
                         f"{tuple(unconstrained.image_size)} image, expected "
                         f"{model_label(model)} {size}")
    cal = unconstrained if unconstrained is not None else calibrate(
        object_points, image_points, size, model, view_names=view_names, fix=fix,
        **calibrate_kwargs)
    t_unc = time.perf_counter() - t_start
    config = dataclasses.replace(cal.config, stable=True, constraints=names, r_max=r_max,
                                 fov_deg=fov_deg)
    # the views calibrate() kept, padded once to the bucket size the refinement compiles for
    views = build_views(object_points, image_points, size, view_names,
                        on_bad_view=calibrate_kwargs.get("on_bad_view", "raise"))
    use = np.asarray(cal.mask)
    V, N = use.shape
    padded = pad_views([views], *coarse_size(V, N))
    o, q = padded.o[0, :V, :N], padded.q[0, :V, :N]
    R0 = so3.exp_host(cal.rvecs)  # NumPy: no eager JAX dispatch on the as-is path
    t0 = np.asarray(cal.tvecs)
    p_cam = np.einsum("vij,vnj->vni", R0, o) + t0[:, None, :]
    data_r = float(np.max(data_radius(family, p_cam[use])))

    r_unc, covers_unc, corner_unc = _unconstrained_interval(model, cal, user_r, size, data_r)
    if user_r is None and covers_unc:
        _check_reach(model, family, True, r_unc)
    coeffs_unc = np.asarray(cal.dist_coeffs)
    d_unc = diagnose(model.name, coeffs_unc, r_unc, names, n=n, m=m)
    if user_r is None and covers_unc and d_unc.stable and family.argument == "r_d":
        _check_reach(model, family, True, r_unc, _undistorted_end(family, d_unc.g, r_unc))
    radial_ok = bool(d_unc.stable and (covers_unc or user_r is not None))
    # the 2-D certificate decides only when the radial one passes (it is not recorded otherwise)
    m2_unc = certify_calibration(model.name, np.asarray(cal.camera.intrinsics), coeffs_unc, size,
                                 r_unc, whole_image=user_r is None, n=n,
                                 m=m) if radial_ok or model.name == "pinhole" else None
    unc_ok = radial_ok and m2_unc.certified is not False
    base_info: dict[str, Any] = {
        "constraints": list(names),
        "argument": family.argument,
        "unconstrained_rms_px": float(cal.rms_px),
        "unconstrained_certified": unc_ok,
        "unconstrained_r_max": float(r_unc),
        "unconstrained_roots": _roots_by_constraint(d_unc),
        "data_radius": data_r,  # the observed points reach this radius (vs corner_radius)
    }
    # the shape constraints that bound the extrapolation (shape_choice.py): the record, and
    # the pipeline's result with them (or without, if they cost the fit) when it adds any
    base_info["shape"], out = _auto_shape(
        auto_shape, model, cal, q[use], size, data_r, names, t_start, t_unc, base_info,
        lambda cons: calibrate_stable(
            object_points, image_points, size, model, constraints=cons, shape="none",
            view_names=view_names, fix=fix, al_options=al_options, lm_options=lm_options,
            fallback=False, global_warm_start=global_warm_start, unconstrained=cal,
            **calibrate_kwargs))
    if out is not None:
        return out
    if unc_ok or model.name == "pinhole":
        info = {
            **base_info,
            **_verdict(d_unc, family, r_unc, covers_unc, corner_unc, METHOD_UNCONSTRAINED, None,
                       user_r is None, m2_unc),
            "refinement": None,
            "time_s": {"unconstrained": t_unc, "warm_start": 0.0, "refinement": 0.0},
        }
        return dataclasses.replace(cal, extras={**cal.extras, "stability": info}, config=config)

    # ---- warm start (K and poses of the unconstrained fit fixed) → refinement of everything;
    # while the image corners press against the end of the interval, enlarge it and start
    # again from the unconstrained fit. The certified round with the lowest RMS is kept.
    tie, _ = tie_matrix(model, fix)
    Op, Qp = padded.o[0], padded.q[0]
    Wp = np.zeros(Op.shape[:2])
    Wp[:V, :N] = use
    Rp = np.tile(np.eye(3), (Op.shape[0], 1, 1))
    tp = np.tile(np.array([0.0, 0.0, 1.0]), (Op.shape[0], 1))
    Rp[:V], tp[:V] = R0, t0
    theta_unc = np.concatenate([np.asarray(cal.camera.intrinsics), coeffs_unc])
    corners = image_corners(size) if user_r is None else None
    r_start = user_r
    t_ws = t_ref = 0.0
    rounds: list[dict[str, Any]] = []
    candidates = []
    first_ws = None
    for _round in range(ENLARGE_ROUNDS):
        t_ws0 = time.perf_counter()
        try:
            ws, r_bar = _warm(model, family, names, theta_unc, R0, t0, o, q, use, size, r_start,
                              user_r is None, global_warm_start)
        except InputError:
            if first_ws is None:
                raise
            break
        t_ws += time.perf_counter() - t_ws0
        first_ws = first_ws or (ws, r_bar)
        theta_ws = np.concatenate([theta_unc[:5], ws.model_coefficients])
        t_ref0 = time.perf_counter()
        ref = refine_stable(model, theta_ws, Rp, tp, Op, Qp, Wp, tie, r_bar, names,
                            margin=REFINE_MARGIN, lm_options=lm_options, al_options=al_options,
                            corners=corners)
        covers, corner_r = _coverage(model, ref.theta, size, r_bar)
        good = _refined_ok(ref, covers, user_r)
        t_ref += time.perf_counter() - t_ref0
        rms = _rms(ref, use)
        rounds.append({"r_max": float(r_bar), "rms_px": rms, "certified": bool(good),
                       "corner_radius": corner_r, "status": ref.status})
        if good:
            candidates.append((rms, ws, r_bar, ref, (covers, corner_r)))
        pressing = user_r is None and corner_r is not None and (
            corner_r * PRESSING_RATIO > r_bar) and not (
            good and rms <= ENLARGE_RMS_RATIO * float(cal.rms_px))
        if not pressing:
            break
        r_start = COVER_GROW * r_bar
    method, reason, known = METHOD_REFINED, None, {}
    if candidates:
        _, ws, r_bar, final, coverage = min(candidates, key=lambda c: c[0])
        # the refinement's own diagnosis (exact, on [0, r̄]) and coverage, not recomputed
        known = dict(diagnosis=final.diagnosis, coverage=coverage)
    else:
        ws, r_bar = first_ws
        reason = (
            f"no refinement passed the certificate with the image covered ({rounds}): kept "
            "the warm start's certified coefficients, refined K and poses only"
        )
        theta_ws = np.concatenate([theta_unc[:5], ws.model_coefficients])
        t_ref0 = time.perf_counter()
        final = refine_stable(model, theta_ws, Rp, tp, Op, Qp, Wp, _fixed_coeff_tie(tie),
                              r_bar, names, margin=REFINE_MARGIN, lm_options=lm_options,
                              al_options=al_options._replace(max_outer=FALLBACK_OUTER),
                              corners=corners)
        final = dataclasses.replace(final, theta=np.concatenate([final.theta[:5],
                                                                 ws.model_coefficients]))
        t_ref += time.perf_counter() - t_ref0
        method = METHOD_WARM

    d_fin, r_cert, covers, corner_r = image_certificate(model, final.theta, size, names, r_bar,
                                                        whole_image=user_r is None, **known)
    info = {
        **base_info,
        **_verdict(d_fin, family, r_cert, covers, corner_r, method, reason, user_r is None,
                   certify_calibration(model.name, final.theta[:5], final.theta[5:], size, r_cert,
                                       whole_image=user_r is None, n=n, m=m)),
        "refinement": {**{k: getattr(final, k) for k in REFINEMENT_KEYS}, "rounds": rounds},
        "warm_start": ws.summary(),  # + method, certified_global, objectives of both fits
        "time_s": {"unconstrained": t_unc, "warm_start": t_ws, "refinement": t_ref},
    }
    status = "converged" if final.status == "converged" else f"constrained: {final.status}"
    # views, mask and outliers of the unconstrained fit; std_dev/covariance: Gauss–Newton of the
    # free parameters of the tie at the final parameters, the shape constraints ignored
    return build_calibration(
        model, cal.image_size, cal.view_names, final.theta,
        np.asarray(so3.log(jnp.asarray(final.R[:V]))), final.t, final.residuals[:V, :N], use,
        tie if method == METHOD_REFINED else _fixed_coeff_tie(tie), final.reduced, status,
        cal.iterations + final.lm_iterations, rejected=cal.rejected, config=config,
        extras={**cal.extras, "stability": info, "time_s": time.perf_counter() - t_start})


def _auto_shape(active: bool, model, cal, q_obs, size, data_r, names, t_start, t_unc,
                base_info, fit):
    """``(record, calibration or None)``: :func:`choose_shape` on the unconstrained fit
    ``cal``; when it adds constraints, :func:`fit_with_shape` with ``fit`` (names → the
    pipeline, ``shape="none"``) and its result, else None (the caller goes on with
    ``names``). ``q_obs`` (M, 2): the observed pixels. Not ``active``: ``(None, None)``.
    The result's ``unconstrained_certified`` / ``unconstrained_roots`` stay those of the
    plain ``names`` (``base_info``); with the shape's names added they are kept as
    ``unconstrained_certified_with_shape`` / ``unconstrained_roots_with_shape``."""
    if not active:
        return None, None
    n, m = model_degrees(model)
    cover = pixel_coverage(q_obs, cal.K, size)
    choice = choose_shape(model.name, np.asarray(cal.dist_coeffs), data_r, cover[0] / cover[1],
                          n=n, m=m)
    rec = {**shape_record(choice, [], None, False, choice.reason), **cover_px(cover)}
    if not choice.extra:
        return rec, None
    out = fit_with_shape(choice, fit, names, float(cal.rms_px))
    stab = out.extras["stability"]
    stab = {**stab, "shape": {**stab["shape"], **cover_px(cover)},
            "time_s": {**stab["time_s"], "unconstrained": t_unc},
            "unconstrained_certified_with_shape": stab["unconstrained_certified"],
            "unconstrained_roots_with_shape": stab["unconstrained_roots"],
            "unconstrained_certified": base_info["unconstrained_certified"],
            "unconstrained_roots": base_info["unconstrained_roots"]}
    return rec, dataclasses.replace(out, extras={**out.extras, "stability": stab,
                                                 "time_s": time.perf_counter() - t_start})


def _refined_ok(ref: StableRefinement, covers: bool, user_r) -> bool:
    """A refinement is kept when certified, finite, covering the image (unless the user chose
    the interval) and not above its start: one that ends above its start has failed, whatever
    its certificate."""
    return bool(ref.certified and ref.status != "non_finite" and (user_r is not None or covers)
                and ref.reprojection_cost <= ref.start_cost)


def _rms(ref: StableRefinement, use: np.ndarray) -> float:
    V, N = use.shape
    r = ref.residuals[:V, :N]
    return float(np.sqrt(np.sum(np.sum(r**2, axis=-1) * use) / use.sum()))


def _warm(model, family, names, theta, R, t, o, q, use, size, r_start, cover: bool,
          global_step: bool):
    """Warm start with K (from ``theta``) and the poses fixed; with ``cover`` the interval is
    enlarged from ``r_start`` (default: the data) until it covers the image corners; with
    ``global_step`` the bilinear constraints are also solved by the moment relaxation."""
    n, m = model_degrees(model)
    coeffs = np.asarray(theta[5:], float)
    K = np.array([[theta[0], theta[4], theta[2]], [0.0, theta[1], theta[3]], [0.0, 0.0, 1.0]])
    p_cam = np.einsum("vij,vnj->vni", R, o) + t[:, None, :]
    qh = np.concatenate([q, np.ones(q.shape[:-1] + (1,))], axis=-1)
    u_hat = (qh @ np.linalg.inv(K).T)[..., :2]
    pts, uh = p_cam[use], u_hat[use]
    kw = dict(n=n, m=m, coeffs0=coeffs, offset=_offset(model, coeffs, pts), margin=WARM_MARGIN,
              global_step=global_step, max_bilinear_steps=WARM_BILINEAR_STEPS,
              rel_tol=WARM_REL_TOL)
    if cover:
        res = warm_start_covering_image(model.name, pts, uh, K, size, names, r_max0=r_start,
                                        grow=COVER_GROW, max_rounds=COVER_ROUNDS, **kw)
        _check_reach(model, family, res.covered, res.r_max,
                     _undistorted_end(family, res.warm_start.diagnosis.g, res.r_max))
        ws, r_bar = res.warm_start, res.r_max
    else:
        ws, r_bar = warm_start(model.name, pts, uh, r_start, names, **kw), r_start
    if not ws.certified:
        raise ConstraintsNotMet(
            f"the warm start found no {model.name} distortion satisfying {list(names)} on "
            f"[0, {r_bar:.6g}] (Clarabel status {ws.status}); try fewer constraints"
        )
    return ws, float(r_bar)


def _fixed_coeff_tie(tie: np.ndarray) -> np.ndarray:
    out = tie.copy()
    out[:, 5:] = 0.0
    return out


def image_certificate(model: LensModel, theta, image_size, constraints, r_bar: float, *,
                      whole_image: bool = True, diagnosis: Diagnosis | None = None,
                      coverage: tuple[bool, float | None] | None = None,
                      ) -> tuple[Diagnosis, float, bool, float | None]:
    """The certificate of a fitted model, checked after the fit and independently of it.

    The image corners' radius is found under the model itself (:func:`radius_from_image`:
    the end of the increasing branch of the radial map by exact root isolation of ``q`` and
    ``g``, then bisection on the branch); the exact :func:`diagnose` runs on ``[0, r̄]`` (the
    optimiser's interval) and, when that fails or misses a corner, on ``[0, r_corner]``
    (times ``1 + CORNER_SLACK``), so the verdict never rests on the optimiser's interval.

    Args:
      model: the lens model; theta: (5 + n_coeffs,) intrinsics ``fx fy cx cy s`` and
        coefficients; image_size: (W, H); constraints: catalogue names; r_bar: the interval
        the fit was made on (radial argument); whole_image: False when the user chose
        ``r̄`` (only ``[0, r̄]`` is diagnosed). diagnosis, coverage: the exact
      :func:`diagnose` of ``theta``'s coefficients on ``[0, r̄]`` with ``constraints`` and
      :func:`_coverage`'s ``(covers, corner radius)``, when the caller has them already (the
      refinement's, :attr:`StableRefinement.diagnosis`); computed here otherwise.

    Returns:
      ``(diagnosis, interval end, covers, corner radius or None)``: ``covers`` is whether the
      corners have a radius on the increasing branch inside the diagnosed interval; a map
      that folds before the corners gives ``(diagnosis on [0, r̄], r̄, False, None)``.
    """
    n, m = model_degrees(model)
    theta = np.asarray(theta, float)
    d = diagnosis if diagnosis is not None else diagnose(model.name, theta[5:], r_bar,
                                                         constraints, n=n, m=m)
    covers, corner_r = coverage if coverage is not None else _coverage(model, theta,
                                                                       image_size, r_bar)
    if whole_image and corner_r is not None and not (d.stable and covers):
        r_img = corner_r * (1 + CORNER_SLACK)
        return diagnose(model.name, theta[5:], r_img, constraints, n=n, m=m), r_img, True, corner_r
    return d, float(r_bar), covers, corner_r


def _coverage(model: LensModel, theta: np.ndarray, size, r_bar: float):
    """(whether the image corners undistort inside [0, r̄], their radius or None)."""
    n, m = model_degrees(model)
    rad = radius_from_image(model.name, theta[5:], theta[:5], size, n=n, m=m)
    ok = rad.reached and rad.r_max is not None and rad.r_max <= r_bar
    return bool(ok), (float(rad.r_max) if rad.r_max is not None else None)


def _undistorted_end(family, g, x: float) -> float | None:
    """The undistorted normalised radius at the end ``x`` of the certified interval: ``x`` for
    pinhole models, ``x / g(x)`` for the division model (whose argument is ``r_d``; ``inf``
    at or past its pole), None for fisheye (not a pinhole-plane model)."""
    if family.argument == "r":
        return float(x)
    if family.argument == "r_d":
        den = float(np.polynomial.polynomial.polyval(x, np.asarray(g, float)))
        return float(x) / den if den > 0 else math.inf
    return None


def _angle_warning(family, r_bar: float, g=None) -> str | None:
    """A plain warning when a pinhole-based model's certified interval reaches far off axis
    (for the division model, the undistorted radius ``r̄_d / g(r̄_d)``; ``g`` its
    denominator in ``r_d``, ascending)."""
    r_u = _undistorted_end(family, g, r_bar) if family.argument != "r_d" or g is not None else None
    if r_u is None:
        return None
    angle = math.degrees(math.atan(r_u))
    if angle <= PINHOLE_WARN_ANGLE_DEG:
        return None
    return (
        f"the certified interval reaches {angle:.3g}° off axis: a pinhole-based model cannot "
        "represent 90°, so the outer field is squeezed into the last pixels; if the lens is "
        "wider, use the fisheye model"
    )


def _check_reach(model: LensModel, family, covered: bool, r_bar: float,
                 r_undistorted: float | None = None) -> None:
    """Raise :class:`ConstraintsNotMet` when the interval does not cover the image corners, or
    when a pinhole-based model's interval ends past ``MAX_PINHOLE_ANGLE_DEG`` off axis
    (``r_undistorted``: the undistorted radius at its end, default ``r_bar`` for pinhole
    models; the division model passes ``r̄_d / g``)."""
    r_u = r_bar if r_undistorted is None and family.pinhole else r_undistorted
    angle = math.degrees(math.atan(r_u)) if r_u is not None else None
    past = angle is not None and angle > MAX_PINHOLE_ANGLE_DEG
    if angle is not None and (past or (family.pinhole and not covered)):
        raise ConstraintsNotMet(
            f"{model.name}: no certified interval covers the image corners (tried up to "
            f"r = {r_u:.4g}, {angle:.3g}° off axis): a pinhole-based "
            f"model cannot represent rays at 90° or more off axis, and past "
            f"{MAX_PINHOLE_ANGLE_DEG:g}° it squeezes the field into the last pixels. Use "
            "model='fisheye', or pass r_max (or fov_deg) to certify a stated radius only",
            past_pinhole_limit=past,
        )
    if not covered:
        raise ConstraintsNotMet(
            f"{model.name}: no certified interval covers the image corners (tried up to "
            f"{family.argument} = {r_bar:.4g}); pass r_max to certify a stated radius only"
        )


# ----------------------------------------------------------------------------- fall-back order

FALLBACK_STEPS = ("larger degree", "other radial variable", "fisheye family", "division family")


def fallback_chain(model: LensModel) -> list[tuple[str, LensModel]]:
    """The models tried after ``model`` when its constraints cannot be met on the image, in
    order, each with its step name (``docs/stability.md``, "Fall-back order"):

    1. ``"larger degree"``, same family and radial variable: ``opencv4 → opencv5 → opencv8``
       (one step), ``rational-*`` ``(n, m) → (n+1, m+1)``, ``polynomial-*`` ``n → n+1``;
    2. ``"other radial variable"``: ``rational-r ↔ rational-r2`` (same degrees),
       ``polynomial-r ↔ polynomial-r2``, and for OpenCV's models (variable r²) the 3/3
       ``rational-r`` of Heller et al. 2014;
    3. ``"fisheye family"``: Kannala–Brandt ``θ_d(θ)`` (reaches past 90° off axis);
    4. ``"division family"``: Fitzgibbon's one-parameter division model.

    ``pinhole``, ``fisheye`` and ``division`` have no steps 1–2; a family is not repeated
    (``pinhole`` → fisheye, division).
    """
    steps: list[tuple[str, LensModel]] = []
    if isinstance(model, OpenCV):
        bigger = {4: 5, 5: 8}.get(model.n)
        if bigger is not None:
            steps.append(("larger degree", OpenCV(n=bigger)))
        steps.append(("other radial variable", RationalRadial(3, 3, "r")))
    elif isinstance(model, RationalRadial):
        n, m = model.num_degree, model.den_degree
        steps.append(("larger degree", RationalRadial(n + 1, m + 1 if m else 0, model.variable)))
        other = "r2" if model.variable == "r" else "r"
        steps.append(("other radial variable", RationalRadial(n, m, other)))
    if model.name != "fisheye":
        steps.append(("fisheye family", Fisheye()))
    if model.name != "division":
        steps.append(("division family", Division()))
    return steps


def model_label(model: LensModel) -> str:
    """``opencv8``, ``rational-r 4/4``, ``polynomial-r2 4``: the name with its degrees."""
    if isinstance(model, RationalRadial):
        deg = f"{model.num_degree}" + (f"/{model.den_degree}" if model.den_degree else "")
        return f"{model.name} {deg}"
    return model.name


def _with_fallback(model: LensModel, fit) -> Calibration:
    """``fit(model)``, then the :func:`fallback_chain` until one is certified on the image.

    A step whose constraints cannot be met (:class:`ConstraintsNotMet`) or whose result is not
    certified is recorded and the next one tried. When a step finds the image corners past
    what a pinhole-based model can represent (``past_pinhole_limit``), the remaining
    pinhole-based steps (argument r or r_d) are skipped: only the fisheye family can reach
    there. Nothing certified: the first uncertified result is returned, or, if every step
    raised, the requested model's error with the steps tried."""
    record: list[dict[str, Any]] = []
    first_error: ConstraintsNotMet | None = None
    uncertified = None
    skip = None
    for step, cand in (("requested", model), *fallback_chain(model)):
        row = {"step": step, "model": model_label(cand)}
        if skip is not None and radial_family(cand.name, *model_degrees(cand)).argument != "theta":
            record.append({**row, "outcome": "skipped", "reason": skip})
            continue
        try:
            cal = fit(cand)
        except ConstraintsNotMet as exc:
            record.append({**row, "outcome": "not met", "reason": str(exc)})
            first_error = first_error or exc
            if exc.past_pinhole_limit:
                skip = (f"{model_label(cand)} found the image corners past "
                        f"{MAX_PINHOLE_ANGLE_DEG:g}° off axis: no pinhole-based model reaches them")
            continue
        except InputError as exc:
            if cand is model:
                raise
            record.append({**row, "outcome": "not applicable", "reason": str(exc)})
            continue
        stab = cal.extras["stability"]
        if stab["certified"]:
            record.append({**row, "outcome": "certified"})
            return _note_fallback(cal, model, record)
        record.append({**row, "outcome": "not certified", "reason": stab.get("fallback_reason")
                       or f"not certified on the image (covers_image {stab['covers_image']})"})
        if uncertified is None:
            uncertified = cal
    if uncertified is not None:
        return _note_fallback(uncertified, model, record)
    tried = "; ".join(f"{r['model']}: {r['outcome']}" for r in record)
    raise ConstraintsNotMet(f"{first_error} [fall-backs tried: {tried}]")


def _note_fallback(cal: Calibration, requested: LensModel, record) -> Calibration:
    """``extras["stability"]["fallback"]``: what was requested, what was fitted, the steps."""
    taken = model_label(cal.model) != model_label(requested)
    note = None
    if taken:
        why = next(r for r in record if r["step"] == "requested")
        step = next(r["step"] for r in record if r["model"] == model_label(cal.model))
        note = (f"{model_label(requested)} could not be certified on the whole image "
                f"({why['outcome']}: {why.get('reason')}); fitted {model_label(cal.model)} "
                f"instead ({step})")
    entry = {"taken": taken, "requested_model": model_label(requested),
             "model": model_label(cal.model), "steps": record, "note": note}
    return dataclasses.replace(
        cal, extras={**cal.extras, "stability": {**cal.extras["stability"], "fallback": entry}})
