"""The result of a calibration, host-side (numpy): one builder, one ``calibration.json`` form.

:func:`build_calibration` is the only place a :class:`Calibration` is assembled from a solver's
output (plain, batched, certified-stable fits alike): residual statistics, the residual degrees
of freedom (:func:`residual_dof`, the one formula), the covariance from the reduced normal
matrix, standard deviations and poses. :meth:`Calibration.to_dict` / :meth:`Calibration.from_dict`
are the ``calibration.json`` schema (``docs/file_formats.md``) and its inverse.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from jaxcal._errors import InputError, JaxcalWarning
from jaxcal.calib.config import FitConfig
from jaxcal.models import Camera, LensModel, make_camera, model_from_config

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "skew")
FAILED_NON_FINITE = "failed: non-finite result"

# top-level keys of calibration.json that are fields of Calibration (the rest are its extras)
_FIELD_KEYS = frozenset(
    {
        "model", "model_config", "image_size", "rms_px", "per_view_rms_px", "camera_matrix",
        "dist_coeffs", "dist_names", "std_dev", "covariance", "rvecs", "tvecs", "rejected",
        "n_points", "status", "iterations", "fit_config",
    }
)


def parameter_names(model: LensModel) -> tuple[str, ...]:
    """Names of the shared parameters: ``fx fy cx cy skew`` then the model's coefficients."""
    return INTRINSIC_NAMES + model.coeff_names


@dataclasses.dataclass(frozen=True)
class Calibration:
    """A calibrated camera and everything measured on the way.

    Attributes:
      model: the lens model.
      image_size: (width, height) in pixels.
      camera: the calibrated :class:`jaxcal.models.Camera`.
      rms_px: root mean square reprojection error over all used points, pixels
        (``sqrt(Σ|e|² / N)``, as ``cv2.calibrateCamera``'s return value).
      per_view_rms_px: (V,) the same per view.
      view_names: V names (file names when read from a corners file).
      rvecs, tvecs: (V, 3) ``T_cam_board`` per view (OpenCV's rvec/tvec), board units.
      param_names: names of the intrinsic parameters (``fx fy cx cy skew`` then the model's
        coefficients), the order of ``std_dev`` and ``covariance``.
      std_dev: (P,) standard deviations of those parameters (0 for fixed ones), as OpenCV's
        ``stdDeviationsIntrinsics`` (σ² = Σ|e|² / (2N − P_free − 6V)).
      covariance: (P, P) their covariance.
      residuals_px: (V, N, 2) reprojection residuals (projected − observed), 0 where masked;
        (V, 0, 2) for a calibration read from a file (files do not store them).
      mask: (V, N) bool, points used in the final fit ((V, 0) when read from a file).
      rejected: (view name, point index) pairs rejected as outliers.
      status: ``"converged"``, ``"max_steps"``, ``"stalled"``, ... or ``"failed: ..."``.
      iterations: LM iterations of the final solve.
      n_points: number of points used.
      config: the :class:`jaxcal.calib.FitConfig` the fit was made with.
      extras: anything else (timings, stability, ...), JSON-serialisable.
    """

    model: LensModel
    image_size: tuple[int, int]
    camera: Camera
    rms_px: float
    per_view_rms_px: np.ndarray
    view_names: tuple[str, ...]
    rvecs: np.ndarray
    tvecs: np.ndarray
    param_names: tuple[str, ...]
    std_dev: np.ndarray
    covariance: np.ndarray
    residuals_px: np.ndarray
    mask: np.ndarray
    rejected: tuple[tuple[str, int], ...]
    status: str
    iterations: int
    n_points: int
    extras: dict[str, Any] = dataclasses.field(default_factory=dict)
    config: FitConfig = dataclasses.field(default_factory=FitConfig)

    @property
    def K(self) -> np.ndarray:
        return np.asarray(self.camera.K)

    @property
    def dist_coeffs(self) -> np.ndarray:
        """Distortion coefficients in the model's documented order (OpenCV's for OpenCV models)."""
        return np.asarray(self.camera.coeffs)

    @property
    def theta(self) -> np.ndarray:
        """(P,) ``fx fy cx cy skew`` then the coefficients (the order of ``param_names``)."""
        return np.concatenate([np.asarray(self.camera.intrinsics), self.dist_coeffs])

    def to_dict(self) -> dict[str, Any]:
        """The ``calibration.json`` schema (see ``docs/file_formats.md``)."""
        return {
            "model": self.model.name,
            "model_config": dataclasses.asdict(self.model),
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "rms_px": float(self.rms_px),
            "per_view_rms_px": {
                n: float(v) for n, v in zip(self.view_names, self.per_view_rms_px, strict=True)
            },
            "camera_matrix": self.K.tolist(),
            "dist_coeffs": self.dist_coeffs.tolist(),
            "dist_names": list(self.model.coeff_names),
            "std_dev": {n: float(s) for n, s in zip(self.param_names, self.std_dev, strict=True)},
            "covariance": np.asarray(self.covariance, np.float64).tolist(),
            "rvecs": {n: r.tolist() for n, r in zip(self.view_names, self.rvecs, strict=True)},
            "tvecs": {n: t.tolist() for n, t in zip(self.view_names, self.tvecs, strict=True)},
            "rejected": [{"view": v, "point": int(i)} for v, i in self.rejected],
            "n_points": int(self.n_points),
            "status": self.status,
            "iterations": int(self.iterations),
            "fit_config": self.config.to_dict(),
            **self.extras,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "calibration") -> Calibration:
        """The inverse of :meth:`to_dict` (``null`` numbers read back as NaN).

        Fields a file may lack take neutral values: no views, NaN RMS and standard deviations,
        status ``"unknown"``, the default :class:`FitConfig` (a file written before the fit
        configuration was recorded). Residuals and masks are not stored: ``residuals_px`` is
        (V, 0, 2) and ``mask`` (V, 0).

        Raises:
          InputError: a missing required field (``model``, ``image_size``, ``camera_matrix``,
            ``dist_coeffs``) or an invalid one, named with ``where``.
        """
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a JSON object at the top level")
        for key in ("model", "image_size", "camera_matrix", "dist_coeffs"):
            if key not in d:
                raise InputError(f"{where}: missing the field {key!r}")
        try:
            model = model_from_config(d["model"], d.get("model_config"))
        except (InputError, TypeError, ValueError) as exc:
            raise InputError(f"{where}: field 'model': {exc}") from None
        camera = camera_from_fields(where, model, d["camera_matrix"], d["dist_coeffs"])
        try:
            return _from_fields(cls, d, model, camera, where)
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            raise InputError(f"{where}: malformed field ({type(exc).__name__}: {exc})") from None


def camera_from_fields(where: str, model: LensModel, K: Any, coeffs: Any) -> Camera:
    """A validated camera from a file's ``camera_matrix`` and ``dist_coeffs`` (an all-zero
    distortion vector is accepted for a model without coefficients).

    Raises:
      InputError: non-numeric or invalid values, prefixed with ``where``.
    """
    try:
        K = np.asarray(K, dtype=np.float64)
        coeffs = np.asarray([] if coeffs is None else coeffs, dtype=np.float64).ravel()
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: camera matrix or distortion is not numeric ({exc})") from None
    if model.n_coeffs == 0 and coeffs.size and np.all(coeffs == 0):
        coeffs = np.zeros(0)
    try:
        return make_camera(model, K, coeffs)
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None


def _floats(x: Any) -> np.ndarray:
    """Numbers of a JSON value as float64, ``null`` → NaN."""
    if isinstance(x, list):
        return np.array([_floats(v) for v in x], np.float64) if x else np.zeros(0)
    return np.float64(np.nan if x is None else x)


def _from_fields(cls, d: dict[str, Any], model: LensModel, camera: Camera, where: str):
    size = d["image_size"]
    if not (isinstance(size, list) and len(size) == 2):
        raise InputError(f"{where}: image_size: expected [width, height], got {size!r}")
    names = parameter_names(model)
    rvecs = d.get("rvecs") or {}
    view_names = tuple(rvecs)
    per_view = d.get("per_view_rms_px") or {}
    tvecs = d.get("tvecs") or {}
    std = d.get("std_dev") or {}
    P = len(names)
    cov = _floats(d["covariance"]) if d.get("covariance") else np.full((P, P), np.nan)
    if cov.shape != (P, P):
        raise InputError(f"{where}: covariance: expected {P}x{P}, got shape {cov.shape}")
    V = len(view_names)
    fit_config = d.get("fit_config")
    return cls(
        model=model,
        image_size=(int(size[0]), int(size[1])),
        camera=camera,
        rms_px=float(_floats(d.get("rms_px"))),
        per_view_rms_px=np.array([_floats(per_view.get(n)) for n in view_names], np.float64),
        view_names=view_names,
        rvecs=np.asarray(_floats([rvecs[n] for n in view_names])).reshape(V, 3),
        tvecs=np.asarray(_floats([tvecs[n] for n in view_names])).reshape(V, 3),
        param_names=names,
        std_dev=np.array([_floats(std.get(n)) for n in names], np.float64),
        covariance=cov,
        residuals_px=np.zeros((V, 0, 2)),
        mask=np.zeros((V, 0), bool),
        rejected=tuple((str(r["view"]), int(r["point"])) for r in d.get("rejected", [])),
        status=str(d.get("status", "unknown")),
        iterations=int(d.get("iterations") or 0),
        n_points=int(d.get("n_points") or 0),
        extras={k: v for k, v in d.items() if k not in _FIELD_KEYS},
        config=FitConfig() if fit_config is None else FitConfig.from_dict(
            fit_config, f"{where}: fit_config"),
    )


# ----------------------------------------------------------------------------- the one builder


def residual_dof(n_points, n_free, n_views):
    """Residual degrees of freedom ``2N − P_free − 6V`` of a planar calibration (N points, P_free
    free intrinsic parameters, V board poses), OpenCV's ``stdDeviationsIntrinsics`` convention.
    Plain arithmetic: works on Python/NumPy numbers and on traced JAX values alike."""
    return 2 * n_points - n_free - 6 * n_views


def fit_statistics(
    r: np.ndarray, use: np.ndarray, tie: np.ndarray
) -> tuple[float, np.ndarray, float]:
    """RMS (px), per-view RMS (V,) and σ² = Σ|e|² / :func:`residual_dof` of residuals ``r``
    (V, N, 2) over the used points ``use`` (V, N)."""
    free = np.any(tie != 0, axis=0)
    n_pts = int(use.sum())
    sq = np.sum(r**2, axis=-1) * use
    ssr = float(sq.sum())
    rms = float(np.sqrt(ssr / n_pts))
    per_view = np.sqrt(sq.sum(axis=1) / np.maximum(use.sum(axis=1), 1))
    dof = residual_dof(n_pts, int(free.sum()), int(np.sum(use.any(axis=1))))
    return rms, per_view, ssr / max(dof, 1)


def covariance_from_reduced(S: np.ndarray, tie: np.ndarray, sigma2: float) -> np.ndarray:
    """Covariance ``σ²·tie·S⁻¹·tieᵀ`` of the shared parameters from the undamped reduced normal
    matrix ``S`` (poses eliminated); fixed parameters get zero rows and columns, a singular
    ``S`` gives NaN."""
    try:
        cov = sigma2 * tie @ np.linalg.inv(S) @ tie.T
    except np.linalg.LinAlgError:
        return np.full(S.shape, np.nan)
    fixed = ~np.any(tie != 0, axis=1)
    cov[fixed] = 0.0
    cov[:, fixed] = 0.0
    return cov


def build_calibration(
    model: LensModel,
    image_size: tuple[int, int],
    view_names: Sequence[str],
    theta: np.ndarray,
    rvecs: np.ndarray,
    tvecs: np.ndarray,
    residuals: np.ndarray,
    use: np.ndarray,
    tie: np.ndarray,
    reduced: np.ndarray,
    status: str,
    iterations: int,
    *,
    rejected: Sequence[tuple[str, int]] = (),
    config: FitConfig | None = None,
    extras: dict[str, Any] | None = None,
    warn_singular: bool = False,
    covariance: np.ndarray | None = None,
    sigma2: float | None = None,
) -> Calibration:
    """The :class:`Calibration` of a solution (every fit path builds its result here).

    Args:
      model, image_size, view_names: the problem's (V names).
      theta: (P,) ``fx fy cx cy skew`` then the coefficients.
      rvecs, tvecs: (≥V, 3) ``T_cam_board`` per view, rotation vectors and translations
        (padding rows are ignored).
      residuals: (V, N, 2) unweighted residuals (projected − observed), pixels.
      use: (V, N) bool, the points in use.
      tie: (P, P) tie matrix of the fit (its zero columns are the fixed parameters).
      reduced: (P', P') undamped reduced normal matrix at the solution (poses eliminated).
      status: the solver's status name; replaced by ``"failed: non-finite result"`` when the
        RMS is not finite.
      iterations: LM iterations.
      rejected, config: outliers removed, fit configuration.
      extras: kept, with ``sigma_px`` (the residual standard deviation, pixels) set.
      warn_singular: warn (:class:`JaxcalWarning`) when the covariance is singular.
      covariance, sigma2: given, they replace the covariance of ``reduced`` and the residual
        variance of this camera's points (a camera of a rig: the block of the joint
        covariance and the rig's σ², :mod:`jaxcal.rig`); ``reduced`` is then not used.
    """
    V = len(view_names)
    tie = np.asarray(tie, np.float64)
    use = np.asarray(use, bool)
    r = np.where(use[..., None], np.asarray(residuals, np.float64), 0.0)
    rms, per_view, own_sigma2 = fit_statistics(r, use, tie)
    sigma2 = own_sigma2 if sigma2 is None else float(sigma2)
    if covariance is None:
        cov = covariance_from_reduced(np.asarray(reduced, np.float64), tie, sigma2)
    else:
        cov = np.asarray(covariance, np.float64)
    if warn_singular and np.all(np.isnan(cov)):
        warnings.warn(
            "covariance: the normal matrix is singular (unobservable parameters)",
            JaxcalWarning,
            stacklevel=3,
        )
    theta = np.asarray(theta, np.float64)
    # NumPy leaves: every jaxcal function takes them, and a device array per result costs
    # host time in large batches
    camera = Camera(theta[:5].copy(), theta[5:].copy(), model)
    if not np.isfinite(rms):
        status = FAILED_NON_FINITE
    return Calibration(
        model=model,
        image_size=(int(image_size[0]), int(image_size[1])),
        camera=camera,
        rms_px=rms,
        per_view_rms_px=per_view,
        view_names=tuple(view_names),
        rvecs=np.asarray(rvecs, np.float64)[:V].copy(),
        tvecs=np.asarray(tvecs, np.float64)[:V].copy(),
        param_names=parameter_names(model),
        std_dev=np.sqrt(np.maximum(np.diag(cov), 0.0)),
        covariance=cov,
        residuals_px=r,
        mask=use,
        rejected=tuple(rejected),
        status=status,
        iterations=int(iterations),
        n_points=int(use.sum()),
        extras={**(extras or {}), "sigma_px": float(np.sqrt(sigma2))},
        config=config or FitConfig(),
    )
