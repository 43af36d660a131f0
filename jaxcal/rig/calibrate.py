"""Joint calibration of N cameras that see a planar target in shared frames (user entry).

The pipeline is the single-camera one, widened: :func:`jaxcal.calib.problem.build_problem`
screens every camera's views and matches them into frames by name; every camera is calibrated
alone (:func:`jaxcal.calib.calibrate.fit_views`, or its certified-stable fit); the camera poses
start from robust averages chained along the camera graph (:mod:`jaxcal.rig.init`); the joint
block LM (:mod:`jaxcal.rig.core`) refines every intrinsic, camera pose and frame pose at once,
with the robust loss and outlier rejection of one camera (:mod:`jaxcal.calib.robust`); each
camera's result is built by :func:`jaxcal.calib.result.build_calibration` from the joint
solution and covariance.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

import jax.numpy as jnp
import numpy as np

from jaxcal import _programs
from jaxcal._errors import InputError
from jaxcal._status import status_name
from jaxcal.calib import lm
from jaxcal.calib.calibrate import fit_views, tie_matrix
from jaxcal.calib.config import FitConfig
from jaxcal.calib.problem import POINT_BUCKET, VIEW_BUCKET, Problem, build_problem
from jaxcal.calib.result import (
    Calibration,
    build_calibration,
    covariance_from_reduced,
    parameter_names,
    residual_dof,
)
from jaxcal.calib.robust import robust_refit, unweighted
from jaxcal.models import Camera, LensModel, model_from_name
from jaxcal.rig import core, init
from jaxcal.rig.result import EXTRINSIC_NAMES, RigCalibration, transform

FIX_INTRINSICS = "intrinsics"  # a ``fix`` entry: all of a camera's intrinsics (CALIB_FIX_INTRINSIC)


def _per_camera(what: str, value: Any, names: Sequence[str], is_one, default: Any) -> list:
    """``value`` for every camera: one value for all, a sequence (one per camera) or a mapping
    camera name → value (cameras left out get ``default``)."""
    C = len(names)
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - set(names))
        if unknown:
            raise InputError(f"{what}: unknown cameras {unknown}; the rig has {list(names)}")
        return [value.get(n, default) for n in names]
    if is_one(value):
        return [value] * C
    value = list(value)
    if len(value) != C:
        raise InputError(f"{what}: {len(value)} entries for {C} cameras")
    return value


def _is_model(v: Any) -> bool:
    return isinstance(v, str | LensModel)


def _is_fix(v: Any) -> bool:
    return isinstance(v, str) or (isinstance(v, Sequence) and all(isinstance(x, str) for x in v))


def _model(v: str | LensModel) -> LensModel:
    return model_from_name(v) if isinstance(v, str) else v


def _fix_list(v: str | Sequence[str]) -> tuple[str, ...]:
    return tuple(x.strip() for x in v.split(",")) if isinstance(v, str) else tuple(v)


def _given_theta(name: str, given: Any, model: LensModel) -> np.ndarray:
    """θ (P,) of given intrinsics: a :class:`Calibration` or a :class:`Camera` of ``model``."""
    camera = given.camera if isinstance(given, Calibration) else given
    if not isinstance(camera, Camera):
        raise InputError(f"intrinsics of camera {name!r}: expected a Calibration or a Camera, "
                         f"got {type(given).__name__}")
    if camera.model != model:
        raise InputError(f"intrinsics of camera {name!r}: model {camera.model.name!r}, but the "
                         f"rig fits {model.name!r} for it")
    theta = np.concatenate([np.asarray(camera.intrinsics), np.asarray(camera.coeffs)])
    if not np.all(np.isfinite(theta)):
        raise InputError(f"intrinsics of camera {name!r}: not finite")
    return theta


def _mono(problem: Problem, c: int, model: LensModel, config: FitConfig, stable: bool,
          stable_options: dict, given: Any = None) -> Calibration:
    """Camera c calibrated alone (its start, and its intrinsics when they are fixed); with
    ``given`` intrinsics only its board poses are fitted, from them."""
    views = problem.cameras[c]
    if given is not None:
        theta = _given_theta(problem.cameras[c].name, given, model)
        every = FitConfig(fix=parameter_names(model), max_iter=config.max_iter)
        return fit_views(views, model, every, theta0=theta)
    if not stable:
        return fit_views(views, model, config)
    from jaxcal.stability import calibrate_stable  # lazy: a plain rig fit does not load it

    return calibrate_stable(
        list(views.object_points), list(views.image_points), views.image_size, model,
        view_names=list(views.view_names), fix=config.fix, loss=config.loss,
        loss_scale_px=config.loss_scale_px, reject_outliers=config.reject_outliers,
        max_iter=config.max_iter, irls_rounds=config.irls_rounds, on_bad_view="raise",
        **stable_options,
    )


def _joint_tie(models, fixes, fix_intr, lay) -> np.ndarray:
    tie = np.eye(lay.n)
    for c, (m, fx) in enumerate(zip(models, fixes, strict=True)):
        i = lay.intr[c]
        block = np.zeros((lay.size[c],) * 2) if fix_intr[c] else tie_matrix(m, fx)[0]
        tie[i : i + lay.size[c], i : i + lay.size[c]] = block
    return tie


def calibrate_rig(
    cameras: Sequence[Any],
    model: str | LensModel | Sequence | Mapping = "opencv5",
    *,
    names: Sequence[str] | None = None,
    fix: Sequence | Mapping = ("skew",),
    loss: str = "linear",
    loss_scale_px: float = 1.0,
    reject_outliers: float | None = None,
    max_iter: int = 100,
    irls_rounds: int = 5,
    on_bad_view: str = "raise",
    stable: bool = False,
    stable_options: dict | None = None,
    intrinsics: Sequence | Mapping | None = None,
) -> RigCalibration:
    """Calibrate N cameras jointly from views of a planar target.

    Args:
      cameras: per camera a ``CornerSet`` (:mod:`jaxcal.io.corners`) or a tuple
        ``(object_points, image_points, image_size, frame_names)``: its views, each named by
        its frame — views of the same board placement have the same name in every camera that
        saw it (:mod:`jaxcal.rig.frames` derives such keys from file names). Any camera may
        miss any frame; every camera must be linked to camera 0 through shared frames.
      model: one lens model (name or :class:`LensModel`) for all, one per camera, or a mapping
        camera name → model (others ``opencv5``).
      names: camera names (default ``cam0``, ``cam1``, …).
      fix: as :func:`jaxcal.calib.calibrate`'s, for all cameras, per camera (a sequence of
        lists) or by name; the entry ``"intrinsics"`` fixes all of that camera's intrinsics at
        its own single-camera fit (OpenCV's ``CALIB_FIX_INTRINSIC``), leaving only the poses.
      loss, loss_scale_px, reject_outliers, max_iter, irls_rounds, on_bad_view: as
        :func:`jaxcal.calib.calibrate`, over all cameras' points (a rejected point is named by
        camera, frame and index).
      stable: each camera's distortion from its certified-stable fit
        (:func:`jaxcal.stability.calibrate_stable`, ``stable_options`` passed on); its
        intrinsics are then held fixed in the joint fit so that the certificate stays valid
        (``cameras[c].extras["stability"]``).

    Returns:
      A :class:`RigCalibration`; camera 0 is the reference frame.

    Raises:
      InputError: named: a camera's bad views (as for one camera), cameras that cannot be
        linked to camera 0, unknown models or parameter names, inconsistent arguments.
    """
    t_start = time.perf_counter()
    C = len(cameras)
    if C == 0:
        raise InputError("cameras: expected at least one camera, got none")
    names = tuple(f"cam{c}" for c in range(C)) if names is None else tuple(map(str, names))
    if len(set(names)) != len(names):
        raise InputError(f"names: camera names must be unique, got {list(names)}")
    models = tuple(_model(m) for m in _per_camera("model", model, names, _is_model, "opencv5"))
    fixes = [_fix_list(f) for f in _per_camera("fix", fix, names, _is_fix, ("skew",))]
    fix_intr = [FIX_INTRINSICS in f for f in fixes]
    fixes = [tuple(x for x in f if x != FIX_INTRINSICS) for f in fixes]
    configs = [FitConfig(fix=f, loss=loss, loss_scale_px=loss_scale_px,
                         reject_outliers=reject_outliers, max_iter=max_iter,
                         irls_rounds=irls_rounds) for f in fixes]
    for m, f in zip(models, fixes, strict=True):
        tie_matrix(m, f)  # unknown names fail before any work
    problem = build_problem(list(cameras), list(names), on_bad_view=on_bad_view)
    given = [None] * C if intrinsics is None else _per_camera(
        "intrinsics", intrinsics, names, lambda v: v is None or isinstance(v, Calibration | Camera),
        None)
    if stable and any(g is not None for g in given):
        raise InputError("intrinsics: given intrinsics cannot be combined with stable=True")
    mono = [_mono(problem, c, models[c], configs[c], stable, dict(stable_options or {}), given[c])
            for c in range(C)]
    if stable:
        fix_intr = [True] * C
        # a certified fit may come back in another model (calibrate_stable's fall-back order)
        models = tuple(m.model for m in mono)
    return _joint(problem, names, models, configs, fixes, fix_intr, mono, t_start)


def _joint(problem, names, models, configs, fixes, fix_intr, mono, t_start) -> RigCalibration:
    C, F = len(names), len(problem.frame_names)
    lay = core.layout(models)
    Rs = [init.rotvec_to_matrix(m.rvecs) for m in mono]
    n_pts = [np.array([len(o) for o in cam.object_points]) for cam in problem.cameras]
    R_cr, t_cr, R_rb, t_rb = init.start_poses(Rs, [m.tvecs for m in mono], problem.frame_index,
                                              n_pts, F)
    theta0 = np.zeros(lay.n)
    for c, m in enumerate(mono):
        theta0[lay.intr[c] : lay.intr[c] + lay.size[c]] = m.theta
        if c:
            theta0[lay.ext[c] + 3 : lay.ext[c] + 6] = t_cr[c]
    n_max = max(cam.n_points_max for cam in problem.cameras)
    F_pad = -(-F // VIEW_BUCKET) * VIEW_BUCKET
    N_pad = -(-n_max // POINT_BUCKET) * POINT_BUCKET
    P = problem.padded(F_pad, N_pad)  # (C, F, N, …) → frames first
    O, Q = jnp.asarray(P.o.swapaxes(0, 1)), jnp.asarray(P.q.swapaxes(0, 1))
    mask = P.w.swapaxes(0, 1) > 0
    Rf = np.tile(np.eye(3), (F_pad, 1, 1))
    tf = np.tile(np.array([0.0, 0.0, 1.0]), (F_pad, 1))
    Rf[:F], tf[:F] = R_rb, t_rb
    tie = _joint_tie(models, fixes, fix_intr, lay)
    options = lm.LMOptions(max_iter=configs[0].max_iter)
    refine = core.jitted_refine_rig(models)
    R_base, tie_j = jnp.asarray(R_cr), jnp.asarray(tie)

    def solve(th, R, t, w):
        data = core.FrameData(O, Q, jnp.asarray(w))
        return _programs.call(f"rig {models!r}", refine, th, R_base, R, t, data, tie_j, options)

    res = solve(jnp.asarray(theta0), jnp.asarray(Rf), jnp.asarray(tf), mask.astype(np.float64))
    first = int(res.iterations)
    frames = problem.frame_names
    cfg = configs[0]
    res, weights, use, rejected, iters = robust_refit(
        res, mask, lambda r, w: solve(r.theta, r.R, r.t, w),
        lambda i: (names[i[1]], frames[i[0]], i[2]),
        lambda i: f"camera {names[i[1]]!r}, frame {frames[i[0]]!r}",
        loss=cfg.loss, loss_scale_px=cfg.loss_scale_px, reject_outliers=cfg.reject_outliers,
        irls_rounds=cfg.irls_rounds,
    )
    r = unweighted(res.residuals, weights.reshape(F_pad, -1)).reshape(F_pad, C, N_pad, 2)
    return _result(problem, names, models, configs, lay, tie, res, R_base, r, use, mono,
                   first + iters, rejected, t_start)


def _result(problem, names, models, configs, lay, tie, res, R_base, r, use, mono, iterations,
            rejected, t_start) -> RigCalibration:
    C, F = len(names), len(problem.frame_names)
    theta = np.asarray(res.theta)
    R_cam, t_cam = init.camera_poses(theta, np.asarray(R_base), lay)
    T_cr = transform(R_cam, t_cam)
    T_rb = transform(np.asarray(res.R)[:F], np.asarray(res.t)[:F])
    used = use[:F]
    sq = np.sum(r[:F] ** 2, axis=-1) * used  # (F, C, N)
    n_used = int(used.sum())
    free = np.any(tie != 0, axis=0)
    dof = residual_dof(n_used, int(free.sum()), int(np.sum(used.any(axis=(1, 2)))))
    sigma2 = float(sq.sum()) / max(dof, 1)
    cov = covariance_from_reduced(np.asarray(res.reduced), tie, sigma2)
    status = status_name(res.status)
    rvecs = init.matrix_to_rotvec(np.einsum("cij,fjk->cfik", R_cam, T_rb[:, :3, :3]))
    cals = []
    for c in range(C):
        idx = problem.frame_index[c]
        i, n = lay.intr[c], lay.size[c]
        n_max = problem.cameras[c].n_points_max
        tv = np.einsum("ij,fj->fi", R_cam[c], T_rb[:, :3, 3]) + t_cam[c]
        extras = {k: v for k, v in mono[c].extras.items() if k in ("stability", "dropped_views")}
        extras["single_camera_rms_px"] = float(mono[c].rms_px)
        cals.append(build_calibration(
            models[c], problem.cameras[c].image_size, problem.cameras[c].view_names,
            theta[i : i + n], rvecs[c][idx], tv[idx], r[idx, c, :n_max], used[idx, c, :n_max],
            tie[i : i + n, i : i + n], np.eye(n), status, iterations, config=configs[c],
            extras=extras, covariance=cov[i : i + n, i : i + n], sigma2=sigma2,
            rejected=[(f, k) for cam, f, k in rejected if cam == names[c]],
        ))
    ext_std = np.zeros((C, 6))
    for c in range(1, C):
        e = lay.ext[c]
        ext_std[c] = np.sqrt(np.maximum(np.diag(cov)[e : e + 6], 0.0))
    per_cam = np.sqrt(sq.sum(axis=(0, 2)) / np.maximum(used.sum(axis=(0, 2)), 1))
    per_frame = np.sqrt(sq.sum(axis=(1, 2)) / np.maximum(used.sum(axis=(1, 2)), 1))
    pnames = tuple(f"{names[c]}.{p}" for c in range(C) for p in parameter_names(models[c]))
    pnames += tuple(f"{names[c]}.{p}" for c in range(1, C) for p in EXTRINSIC_NAMES)
    return RigCalibration(
        camera_names=names, cameras=tuple(cals), T_cam_ref=T_cr, extrinsics_std=ext_std,
        frame_names=problem.frame_names, T_ref_board=T_rb, seen=problem.seen,
        rms_px=float(np.sqrt(sq.sum() / max(n_used, 1))), per_camera_rms_px=per_cam,
        per_frame_rms_px=per_frame, param_names=pnames, covariance=cov, status=status,
        iterations=int(iterations), n_points=n_used, rejected=tuple(rejected),
        config=configs[0], extras={"time_s": time.perf_counter() - t_start},
    )
