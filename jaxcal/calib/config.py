"""How a calibration is fitted: the one configuration object, recorded in ``calibration.json``.

A :class:`FitConfig` says everything that shaped a fit beyond the data and the lens model:
which parameters were held fixed (including OpenCV's ``CALIB_FIX_ASPECT_RATIO``), the robust
loss and its scale, outlier rejection, the iteration caps and, for a certified-stable fit, the
shape constraints and the interval they were asked for. :func:`jaxcal.calib.calibrate` and
:func:`jaxcal.stability.calibrate_stable` record theirs in the result, ``Calibration.to_dict``
writes it as ``fit_config`` and :meth:`FitConfig.from_dict` reads it back, so a command that
continues from a calibration (``plan-view``, ``handeye``, ``diagnose``) uses exactly the fixes
the fit used instead of guessing them.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Sequence
from typing import Any

from jaxcal._errors import InputError

LOSSES = ("linear", "huber", "cauchy")
DEFAULT_FIX = ("skew",)


def _names(value: Any, what: str) -> tuple[str, ...]:
    if value is None:
        return ()
    if isinstance(value, str):
        value = value.split(",")
    if not isinstance(value, Sequence) or not all(isinstance(v, str) for v in value):
        raise InputError(f"{what}: expected a list of names, got {value!r}")
    return tuple(v.strip() for v in value if v.strip())


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """The configuration of one fit (host-side; nothing here is traced).

    Attributes:
      fix: parameters held at their start value, as :func:`jaxcal.calib.tie_matrix` takes them:
        names (``fx fy cx cy skew`` and the model's coefficients), groups
        (``principal_point``, ``focal_length``, ``tangential``, ``prism``, ``tilt``) and
        ``aspect_ratio`` (fx/fy held at 1). Default: the skew only.
      loss: ``linear`` (least squares), ``huber`` or ``cauchy`` on the per-point error.
      loss_scale_px: the robust loss's scale, pixels.
      reject_outliers: points beyond this many robust standard deviations are removed and the
        fit repeated (None: no rejection).
      max_iter: Levenberg–Marquardt iteration cap per solve.
      irls_rounds: reweighting rounds of a robust loss.
      stable: a certified-stable fit (:func:`jaxcal.stability.calibrate_stable`).
      constraints: its shape constraints (catalogue names, expanded), empty otherwise.
      r_max: the interval asked for by the user (radial argument), None = the image corners.
      fov_deg: the diagonal field of view asked for instead of ``r_max``, None if not.
      prior: the strength λ of the prior on the rational coefficients
        (:mod:`jaxcal.calib.prior`), 0 = none.
    """

    fix: tuple[str, ...] = DEFAULT_FIX
    loss: str = "linear"
    loss_scale_px: float = 1.0
    reject_outliers: float | None = None
    max_iter: int = 100
    irls_rounds: int = 5
    stable: bool = False
    constraints: tuple[str, ...] = ()
    r_max: float | None = None
    fov_deg: float | None = None
    prior: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "fix", _names(self.fix, "fix"))
        object.__setattr__(self, "constraints", _names(self.constraints, "constraints"))
        if self.loss not in LOSSES:
            raise InputError(f"loss: expected one of {LOSSES}, got {self.loss!r}")
        if not (_finite(self.loss_scale_px) and self.loss_scale_px > 0):
            raise InputError(f"loss_scale_px: expected a positive number, got {self.loss_scale_px}")
        if self.reject_outliers is not None and not (
            _finite(self.reject_outliers) and self.reject_outliers > 0
        ):
            raise InputError(
                f"reject_outliers: expected a positive number of standard deviations, "
                f"got {self.reject_outliers}"
            )
        if not (_finite(self.prior) and self.prior >= 0):
            raise InputError(f"prior: expected a strength >= 0, got {self.prior!r}")
        for name in ("max_iter", "irls_rounds"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 0:
                raise InputError(f"{name}: expected a non-negative integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in ("loss_scale_px", "reject_outliers", "r_max", "fov_deg", "prior"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, float(v))

    @property
    def aspect_ratio_fixed(self) -> bool:
        """Whether fx/fy was held at 1 (OpenCV's ``CALIB_FIX_ASPECT_RATIO``)."""
        return "aspect_ratio" in self.fix

    def to_dict(self) -> dict[str, Any]:
        """The ``fit_config`` object of ``calibration.json`` (``docs/file_formats.md``)."""
        d = dataclasses.asdict(self)
        d["fix"] = list(self.fix)
        d["constraints"] = list(self.constraints)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "fit_config") -> FitConfig:
        """The inverse of :meth:`to_dict`; unknown keys are an error (a newer writer).

        Raises:
          InputError: not an object, unknown keys or invalid values (named).
        """
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected an object, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"{where}: unknown fields {unknown}; known: {sorted(known)}")
        try:
            return cls(**d)
        except (InputError, TypeError) as exc:
            raise InputError(f"{where}: {exc}") from None


def _finite(x: Any) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)
