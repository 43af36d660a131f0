"""Choosing the certified interval ``[0, r̄]``.

The guarantee of a certificate holds on ``[0, r̄]`` only, so ``r̄`` must cover the whole sensor,
not only the data (``docs/stability.md``, "Choosing r̄"). Three ways to get it:

- :func:`radius_from_image`: the image corners → normalised distorted radius ``|K⁻¹ q|`` →
  the radial argument whose image under the monotone (increasing) branch of the model's
  radial map ``x ↦ x f(x)/g(x)`` reaches it (``r`` for pinhole models, ``θ`` for
  ``fisheye``, at most π; for ``division`` the certified argument is ``r_d`` itself, reached
  when the undistortion ``r_d ↦ r_d/g`` increases up to the corners). The branch starts at
  0 and ends at the first fold-over (root of ``q = (xf)′g − xfg′``) or pole (root of ``g``);
  if it never reaches the corners, the model cannot undistort the whole image and only a
  certificate restricted to the branch is possible — the result says so.
- :func:`radius_from_fov`: from a full field-of-view angle (``tan(fov/2)`` for pinhole models,
  ``fov/2`` for fisheye). A pinhole model cannot represent rays at or beyond 90° off axis:
  a field of view of 180° or more is refused with a clear error (use ``fisheye``).
- a radius given by the user, passed straight to :func:`jaxcal.stability.diagnose`.

Non-radial terms (tangential, prism, tilt) are ignored: the radius concerns the radial map.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np
from numpy.polynomial import polynomial as npoly

from jaxcal._errors import InputError
from jaxcal.stability import _roots
from jaxcal.stability.constraints import constraint_polynomial
from jaxcal.stability.families import radial_coefficients, radial_family, radial_polynomials

BRANCH_SEARCH_LIMIT = 1e8
PINHOLE_WARN_ANGLE_DEG = 80.0


@dataclasses.dataclass(frozen=True)
class RadiusResult:
    """Result of :func:`radius_from_image`.

    Attributes:
      r_max: the radial argument covering the image corners (None when not reached).
      argument: ``"r"``, ``"r_d"`` or ``"theta"``.
      target: largest normalised distorted radius of the corners (``θ_d`` for fisheye).
      corner_radii: (4,) normalised distorted radius of each corner.
      branch_end: end of the increasing branch of the radial map (first fold-over or pole,
        None if it increases for ever).
      branch_sup: supremum of the radial map on that branch (``inf`` at a pole or unbounded).
      reached: whether the branch reaches ``target``.
      angle_deg: off-axis angle at ``r_max`` (``atan r`` for pinhole models, ``θ`` for fisheye;
        None for division or when not reached).
      message: a plain-language verdict.
    """

    r_max: float | None
    argument: str
    target: float
    corner_radii: tuple[float, ...]
    branch_end: float | None
    branch_sup: float
    reached: bool
    angle_deg: float | None
    message: str

    def require(self) -> float:
        """``r_max``, or an :class:`~jaxcal.InputError` explaining why there is none."""
        if not self.reached or self.r_max is None:
            raise InputError(self.message)
        return self.r_max


def _camera_matrix(K) -> np.ndarray:
    K = np.asarray(K, dtype=float)
    if K.shape in ((4,), (5,)):
        fx, fy, cx, cy, s = (*K, 0.0)[:5]
        K = np.array([[fx, s, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(
            "K must be a 3×3 camera matrix or (fx, fy, cx, cy[, s]) with fx, fy > 0, "
            f"got {K.tolist()}"
        )
    return K


def image_corners(image_size, corners: Literal["extent", "pixel_centres"] = "extent") -> np.ndarray:
    """(4, 2) pixel coordinates of the image corners.

    ``"extent"``: the outer corners of the sensor, ``(−0.5, −0.5) … (W − 0.5, H − 0.5)``
    (OpenCV's pixel-centre convention, ``docs/conventions.md``); ``"pixel_centres"``: the
    centres of the corner pixels, ``(0, 0) … (W − 1, H − 1)`` (what the bundled OpenCV
    references use).
    """
    size = np.asarray(image_size, dtype=float).reshape(-1)
    if size.shape != (2,) or not np.all(size >= 1):
        raise InputError(f"image_size must be (W, H) with W, H ≥ 1, got {image_size!r}")
    W, H = size
    if corners == "extent":
        lo, hx, hy = -0.5, W - 0.5, H - 0.5
    elif corners == "pixel_centres":
        lo, hx, hy = 0.0, W - 1.0, H - 1.0
    else:
        raise InputError(f"corners must be 'extent' or 'pixel_centres', got {corners!r}")
    return np.array([[lo, lo], [hx, lo], [lo, hy], [hx, hy]])


def _horner(c: list[float], x: float) -> float:
    """``Σ c_i x^i`` (ascending ``c``) as :func:`numpy.polynomial.polynomial.polyval`
    computes it for a scalar ``x``: ``c_d + 0·x``, then ``c_i + acc·x``."""
    acc = c[-1] + x * 0.0
    for ci in reversed(c[:-1]):
        acc = ci + acc * x
    return acc


def _first_positive_root(p: np.ndarray) -> float | None:
    p = np.trim_zeros(np.asarray(p, float), "b")
    if p.size <= 1:
        return None
    roots = [x for x in _roots.isolate_roots(p, 0.0, _roots.positive_root_bound(p)) if x > 0]
    return roots[0] if roots else None


def _limit_at_infinity(f: np.ndarray, g: np.ndarray) -> float:
    """``lim x f(x)/g(x)`` as ``x → ∞`` for a map that increases on ``(0, ∞)``."""
    f, g = np.trim_zeros(f, "b"), np.trim_zeros(g, "b")
    df, dg = len(f), len(g) - 1  # degree of x·f is len(f)
    if df > dg:
        return math.inf
    if df == dg:
        return float(f[-1] / g[-1])
    return 0.0


def invert_radial_map(f, g, target: float) -> tuple[float | None, float | None, float]:
    """Invert ``x ↦ x f(x)/g(x)`` on its increasing branch from 0.

    Args:
      f, g: ascending coefficients in the argument ``x``.
      target: the value to reach, ≥ 0.

    Returns:
      ``(x, branch_end, branch_sup)``: ``x`` with ``φ(x) = target`` (None if the branch does
      not reach it), the branch end (first positive root of ``q`` or ``g``; None if none) and
      the supremum of ``φ`` on the branch.
    """
    f, g = np.asarray(f, float), np.asarray(g, float)
    fl, gl = f.tolist(), g.tolist()

    def phi(x):
        # npoly.polyval's Horner, in the same float64 operations on Python floats (the same
        # bits, without numpy's per-call overhead); the division stays numpy's (x / 0 → inf)
        return np.float64(x * _horner(fl, x)) / _horner(gl, x)

    q = constraint_polynomial("injective", f, g, 1)
    fold, pole_at = _first_positive_root(q), _first_positive_root(g)
    end = min((x for x in (fold, pole_at) if x is not None), default=None)
    pole = end is not None and pole_at == end
    if end is None:
        sup = _limit_at_infinity(f, g)
        hi = 1.0
        while phi(hi) < target and hi < BRANCH_SEARCH_LIMIT:
            hi *= 2.0
        if phi(hi) < target:
            return None, None, sup
    else:
        sup = math.inf if pole else float(phi(end))
        hi = end
        if not pole and sup < target:
            return None, end, sup
    lo = 0.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        val = phi(mid)
        if val < target and (not pole or val >= 0):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi), end, sup


def radius_from_image(
    model: str,
    coeffs,
    K,
    image_size,
    *,
    n: int | None = None,
    m: int | None = None,
    corners: Literal["extent", "pixel_centres"] = "extent",
    max_angle_deg: float = PINHOLE_WARN_ANGLE_DEG,
) -> RadiusResult:
    """The radial argument ``r̄`` that covers the image corners under the given model.

    Args:
      model, coeffs, n, m: the model (see :func:`jaxcal.stability.diagnose`).
      K: 3×3 camera matrix or intrinsics ``(fx, fy, cx, cy[, s])`` in pixels.
      image_size: ``(W, H)`` pixels.
      corners: which corners (see :func:`image_corners`).
      max_angle_deg: for pinhole models, a corner off-axis angle ``atan r̄`` above this is
        flagged in the message (a sign the lens may need the fisheye model).

    Returns:
      :class:`RadiusResult`; ``.require()`` gives ``r_max`` or raises with the reason.
    """
    family = radial_coefficients(model, coeffs, n, m)[0]
    Kmat = _camera_matrix(K)
    q = image_corners(image_size, corners)
    pts = np.linalg.solve(Kmat, np.concatenate([q, np.ones((4, 1))], axis=1).T).T
    radii = np.hypot(pts[:, 0] / pts[:, 2], pts[:, 1] / pts[:, 2])
    target = float(np.max(radii))
    if family.argument == "r_d":
        return _division_radius(model, coeffs, target, radii)
    x, end, sup = invert_radial_map(*radial_polynomials(model, coeffs, n, m), target)
    if x is not None and family.argument == "theta" and x > math.pi:
        # the off-axis angle stops at π: a corner θ_d beyond θ_d(π) is not the image of a ray
        msg = (f"{model}: the image corners' θ_d = {target:.6g} is reached only at θ = {x:.6g} "
               "rad, past π: the model cannot undistort the whole image")
        f, _ = radial_polynomials(model, coeffs, n, m)
        return RadiusResult(None, "theta", target, tuple(radii.tolist()), end,
                            float(math.pi * npoly.polyval(math.pi, f)), False, None, msg)
    if x is None:
        where = (
            f"folds over at {family.argument} = {end:.6g}" if end is not None else "stays bounded"
        )
        msg = (
            f"{model}: the radial map's increasing branch {where} and reaches only "
            f"{sup:.6g}, below the image corners' normalised radius {target:.6g}: the model cannot "
            "undistort the whole image; a certificate can only be restricted to a smaller radius"
        )
        if family.pinhole:
            msg += " (for lenses past 90° off axis use the fisheye model)"
        return RadiusResult(
            None, family.argument, target, tuple(radii.tolist()), end, sup, False, None, msg
        )
    angle = math.degrees(math.atan(x)) if family.pinhole else math.degrees(x)
    msg = f"{model}: image corners at {family.argument} = {x:.6g} ({angle:.4g}° off axis)"
    if family.pinhole and angle > max_angle_deg:
        msg += (
            f"; above {max_angle_deg:g}°: a pinhole model cannot reach 90° and may be hiding a "
            "wider lens — consider the fisheye model"
        )
    return RadiusResult(
        x, family.argument, target, tuple(radii.tolist()), end, sup, True, angle, msg
    )


def _division_radius(model: str, coeffs, target: float, radii) -> RadiusResult:
    """The division model is certified in ``r_d`` itself: the corners are reached when the
    undistortion ``r_d ↦ r_d / g(r_d)`` increases up to their ``r_d`` (no root of ``g`` or
    of ``q = g − r_d g′`` in ``(0, target]``, exact root isolation)."""
    f, g = radial_polynomials(model, coeffs)
    q = constraint_polynomial("injective", f, g, 1)
    fold, pole_at = _first_positive_root(q), _first_positive_root(g)
    end = min((x for x in (fold, pole_at) if x is not None), default=None)
    if end is not None and end <= target:
        what = "has a pole" if end == pole_at else "folds over"
        msg = (f"{model}: the undistortion r_d ↦ r {what} at r_d = {end:.6g}, inside the image "
               f"corners' r_d = {target:.6g}: the model cannot undistort the whole image")
        sup = math.inf if end == pole_at else float(end / npoly.polyval(end, g))
        return RadiusResult(None, "r_d", target, tuple(radii.tolist()), end, sup, False, None, msg)
    msg = f"division model: certified in the distorted radius, r_d ≤ {target:.6g}"
    return RadiusResult(target, "r_d", target, tuple(radii.tolist()), end, math.inf, True, None,
                        msg)


def radius_from_fov(
    model: str, fov: float, coeffs=None, *, n: int | None = None, m: int | None = None
) -> float:
    """``r̄`` from a full field-of-view angle ``fov`` (radians, the diagonal one for the corners).

    Pinhole models: ``tan(fov/2)``; refused for ``fov ≥ π`` (no finite radius reaches 90°).
    ``fisheye``: ``θ_max = fov/2`` (``fov ≤ 2π``). ``division``: the distorted radius of
    ``r = tan(fov/2)`` under the forward map ``r_d = 2r/(1 + √(1 − 4λr²))`` (``coeffs`` needed).
    """
    if coeffs is None:
        fam = radial_family(model, n, m)
    else:
        fam = radial_coefficients(model, coeffs, n, m)[0]
    fov = float(fov)
    if not (math.isfinite(fov) and fov > 0):
        raise InputError(f"fov must be a positive angle in radians, got {fov!r}")
    if fam.argument == "theta":
        if fov > 2 * math.pi:
            raise InputError(f"fov must be ≤ 2π radians for fisheye, got {fov}")
        return fov / 2
    if fov >= math.pi:
        raise InputError(
            f"fov = {math.degrees(fov):.4g}° reaches 90° or more off axis, which a pinhole-based "
            f"model ({model}) cannot represent (undistorted radius tan θ → ∞): use the fisheye "
            "model, or give a radius to certify a restricted field of view"
        )
    r = math.tan(fov / 2)
    if fam.argument == "r":
        return r
    if coeffs is None:
        raise InputError(
            "coeffs (λ) are needed to turn a field of view into a distorted radius for division"
        )
    lam = float(np.asarray(coeffs, float).reshape(-1)[0])
    disc = 1.0 - 4.0 * lam * r * r
    if disc < 0:
        raise InputError(
            f"division model with λ = {lam} has no real distorted radius at fov = {fov} rad"
        )
    return 2.0 * r / (1.0 + math.sqrt(disc))
