"""The shape constraints that bound the extrapolation, chosen from the data's own curvature.

A board seen only in the central part of a wide-angle image fixes the radial function
``L = f/g`` on ``[0, r_data]`` only; out to the image corners' radius the fitted ``L`` is an
extrapolation, and the default ``stable`` set (no pole, ``L > 0``, injective) lets it bend
anywhere in between. When the unconstrained fit's own ``L`` is barrel-shaped (``L < 1``) or
pincushion-shaped (``L > 1``) over the *whole* observed range, the matching catalogue
constraints (:mod:`jaxcal.stability.constraints`: ``barrel`` ``L ≤ 1`` and ``decreasing``
``dL/dx ≤ 0``, or ``pincushion`` and ``increasing``) hold the extrapolation to that shape out to
the corners — the constraints of Heller, Henrion & Pajdla, "Stable radial distortion calibration
by polynomial matrix inequalities programming", ACCV 2014, chosen per lens instead of by hand.
``docs/stability.md``, "Extrapolation to the image corners", has the measured effect: on the
synthetic wide-angle suite it did not lower the median corner error, so
:func:`jaxcal.stability.pipeline.calibrate_stable` runs it only with ``shape="auto"``.

The decision (:func:`choose_shape`) is made on host (numpy) from the unconstrained fit:

- only on the whole image, for the pinhole-plane models whose radial argument is the
  undistorted radius ``r`` (``rational-*``, ``polynomial-*``, ``opencv*``; not ``fisheye``
  (θ) nor ``division`` (``r_d``)), and only when the observed points fall short of the image
  corners: their largest pixel distance from the principal point is below
  :data:`COVERAGE_RATIO` times the farthest image corner's (:func:`pixel_coverage`);
- on a grid of ``[0, r_data]`` (``r_data`` the largest undistorted radius of the observed
  points under that fit): no pole (``g > 0``); ``|L(r_data) − 1| ≥`` :data:`MIN_DISTORTION`;
  ``L − 1`` of that sign everywhere and ``dL/dr`` of that sign everywhere, each up to
  :data:`AGREE_MARGIN` of the whole range's change (``|L(r_data) − 1|``, resp. that over
  ``r_data``) with the other sign — the whole observed range must agree.

:func:`fit_with_shape` then runs the constrained fit with the chosen names added and keeps it
only when it is certified and its RMS is at most :data:`RMS_RATIO` times the unconstrained
fit's; otherwise the plain set's fit is returned, and the record says why.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.polynomial import polynomial as npoly

from jaxcal._errors import InputError
from jaxcal.stability.families import radial_family, radial_polynomials

COVERAGE_RATIO = 0.9  # auto choice when the observed pixels reach < this × the corners' radius
MIN_DISTORTION = 0.01  # |L(r_data) − 1| at least this to call the lens barrel / pincushion
AGREE_MARGIN = 0.05  # the wrong sign tolerated, as a fraction of the whole range's change
RMS_RATIO = 1.02  # the shape-constrained fit is kept at RMS ≤ this × the unconstrained RMS
GRID = 513  # points of [0, r_data] the signs are checked on
# the constraints added per shape (docs/stability.md, "Extrapolation to the image corners")
SHAPE_CONSTRAINTS = {"barrel": ("barrel", "decreasing"),
                     "pincushion": ("pincushion", "increasing")}
MODES = ("auto", "none")


@dataclasses.dataclass(frozen=True)
class ShapeChoice:
    """What :func:`choose_shape` decided.

    Attributes:
      shape: ``"barrel"``, ``"pincushion"`` or None (no choice).
      extra: catalogue names to add to the plain set (empty: none).
      reason: why, in words.
      coverage: largest pixel distance of the observed points from the principal point over
        the farthest image corner's (None when not computed).
      l_edge: ``L(r_data)`` of the unconstrained fit (None when not computed).
    """

    shape: str | None
    extra: tuple[str, ...]
    reason: str
    coverage: float | None = None
    l_edge: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"shape": self.shape, "suggested": list(self.extra), "reason": self.reason,
                "coverage_px_ratio": self.coverage, "l_at_data_radius": self.l_edge}


def check_mode(shape: str) -> str:
    """``shape`` when it is one of :data:`MODES`, else an :class:`InputError`."""
    if shape not in MODES:
        raise InputError(f"shape: expected one of {MODES}, got {shape!r}")
    return shape


def pixel_coverage(q_obs: np.ndarray, K: np.ndarray, image_size) -> tuple[float, float]:
    """``(observed, corner)`` pixel radii about the principal point ``(K[0,2], K[1,2])``.

    Args:
      q_obs: (M, 2) observed pixels; K: (3, 3) camera matrix; image_size: (W, H). The corners
        are the sensor's outer corners ``(−0.5, −0.5) … (W − 0.5, H − 0.5)``.
    """
    c = np.array([K[0, 2], K[1, 2]], float)
    q = np.asarray(q_obs, float).reshape(-1, 2)
    q = q[np.all(np.isfinite(q), axis=1)]
    w, h = float(image_size[0]), float(image_size[1])
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    data = float(np.max(np.linalg.norm(q - c, axis=1))) if len(q) else 0.0
    return data, float(np.max(np.linalg.norm(corners - c, axis=1)))


def choose_shape(model: str, coeffs, data_r: float, coverage: float, *, n: int | None = None,
                 m: int | None = None) -> ShapeChoice:
    """The shape of the unconstrained fit's ``L`` on ``[0, data_r]`` (module docstring).

    Args:
      model: model name; coeffs: the unconstrained fit's distortion coefficients; n, m: the
        degrees of ``rational-*`` / ``polynomial-*``.
      data_r: the largest radial argument (undistorted ``r``) of the observed points.
      coverage: :func:`pixel_coverage`'s observed / corner ratio.
    """
    fam = radial_family(model, n, m)
    if fam.argument != "r" or fam.n_radial == 0:
        return ShapeChoice(None, (), f"no automatic shape for {model} (radial argument "
                           f"{fam.argument}, {fam.n_radial} radial coefficients)", coverage)
    if not coverage < COVERAGE_RATIO:
        return ShapeChoice(None, (), f"the observed points reach {100 * coverage:.0f} % of the "
                           f"image corners' pixel radius (≥ {100 * COVERAGE_RATIO:.0f} %): "
                           "little to extrapolate", coverage)
    f, g = radial_polynomials(model, coeffs, n, m)
    x = np.linspace(0.0, float(data_r), GRID)
    with np.errstate(divide="ignore", invalid="ignore"):
        L = npoly.polyval(x, f) / npoly.polyval(x, g)
    if not (math.isfinite(data_r) and data_r > 0 and np.all(np.isfinite(L))):
        return ShapeChoice(None, (), "the unconstrained fit's L is not finite on the observed "
                           "range", coverage)
    edge = float(L[-1] - 1.0)
    if abs(edge) < MIN_DISTORTION:
        return ShapeChoice(None, (), f"|L − 1| = {abs(edge):.3g} at the data's edge (< "
                           f"{MIN_DISTORTION:g}): no clear barrel or pincushion", coverage,
                           float(L[-1]))
    s = math.copysign(1.0, edge)
    shape = "barrel" if s < 0 else "pincushion"
    # the wrong sign: L − 1 against the shape, and the largest change of L against the
    # monotony (a rise of L after a lower value, for barrel), both in units of L
    wrong_l = float(np.max(-s * (L - 1.0)))
    sl = -s * L  # non-increasing when L has the shape's monotony
    wrong_d = float(np.max(sl - np.minimum.accumulate(sl)))
    tol = AGREE_MARGIN * abs(edge)
    if wrong_l > tol or wrong_d > tol:
        return ShapeChoice(None, (), f"L − 1 = {edge:.3g} at the data's edge, but the observed "
                           f"range does not agree throughout (L − 1 of the other sign up to "
                           f"{wrong_l:.3g}, L {'rising' if s < 0 else 'falling'} by up to "
                           f"{wrong_d:.3g}; tolerance {tol:.3g})", coverage, float(L[-1]))
    extra = SHAPE_CONSTRAINTS[shape]
    return ShapeChoice(shape, extra, f"{shape} on the whole observed range (L = {L[-1]:.4f} at "
                       f"r = {data_r:.4g}, {'decreasing' if s < 0 else 'increasing'} "
                       f"throughout) and the observed points reach {100 * coverage:.0f} % of "
                       "the image corners' pixel radius", coverage, float(L[-1]))


def fit_with_shape(choice: ShapeChoice, fit: Callable[[tuple[str, ...]], Any],
                   base: Sequence[str], unconstrained_rms: float):
    """``fit(base + choice.extra)`` when it is certified within :data:`RMS_RATIO` of the
    unconstrained RMS, else ``fit(base)``; ``extras["stability"]["shape"]`` records it.

    Args:
      choice: :func:`choose_shape`'s; fit: names → :class:`jaxcal.calib.Calibration` (the
        pipeline with those constraints); base: the plain names; unconstrained_rms: px.

    Returns:
      The kept calibration, with ``shape`` = :meth:`ShapeChoice.to_dict` plus ``mode``
      ``"auto"``, ``chosen`` (the names added, possibly empty), ``rms_ratio`` (the
      shape-constrained fit's RMS over the unconstrained one, None when not fitted) and
      ``kept`` (whether the shape-constrained fit was kept).
    """
    base = tuple(base)
    ratio, why = None, None
    if choice.extra:
        names = base + tuple(c for c in choice.extra if c not in base)
        try:
            cal = fit(names)
        except InputError as exc:  # ConstraintsNotMet: the shape cannot be met on the image
            why = f"not met ({exc})"
        else:
            st = cal.extras["stability"]
            ratio = float(cal.rms_px) / float(unconstrained_rms)
            if st["certified"] and ratio <= RMS_RATIO:
                return _with(cal, shape_record(choice, list(choice.extra), ratio, True,
                                               choice.reason))
            why = ("not certified" if not st["certified"]
                   else f"RMS ×{ratio:.4f} of the unconstrained fit (> ×{RMS_RATIO:g})")
    cal = fit(base)
    reason = choice.reason if why is None else (
        f"{choice.reason}; but with {'+'.join(choice.extra)} the fit was {why}: kept "
        f"{'+'.join(base)}")
    return _with(cal, shape_record(choice, [], ratio, False, reason))


def shape_record(choice: ShapeChoice, chosen: list[str], ratio: float | None, kept: bool,
                 reason: str) -> dict[str, Any]:
    """``extras["stability"]["shape"]``: :meth:`ShapeChoice.to_dict` with ``mode``,
    ``chosen``, ``rms_ratio``, ``kept`` and ``reason`` (see :func:`fit_with_shape`)."""
    return {**choice.to_dict(), "mode": "auto", "chosen": list(chosen), "rms_ratio": ratio,
            "kept": kept, "reason": reason}


def cover_px(cover: tuple[float, float]) -> dict[str, float]:
    """:func:`pixel_coverage`'s pair as the record's ``data_radius_px``, ``corner_radius_px``."""
    return {"data_radius_px": float(cover[0]), "corner_radius_px": float(cover[1])}


def _with(cal, rec: dict[str, Any]):
    stab = {**cal.extras["stability"], "shape": rec}
    return dataclasses.replace(cal, extras={**cal.extras, "stability": stab})
