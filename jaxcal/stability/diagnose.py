"""Diagnosis and certificate of a radial model on ``[0, r̄]``, independent of any Gram matrix.

For the model's numerator ``f`` and denominator ``g`` written in the radial argument ``x``
(:func:`jaxcal.stability.families.radial_polynomials`), each requested constraint of the
catalogue (:mod:`jaxcal.stability.constraints`, taken with ``power = 1`` in ``x``) gives a
polynomial ``P(x)``. Its forced roots at ``x = 0`` (coefficients that are exactly zero, e.g.
``f − 1``) are divided out, ``P = x^μ h``, and the constraint is **certified** when ``h > 0``
on the closed interval ``[0, r̄]`` (``h > margin`` if a margin is given): ``h(0) > 0`` and
``h`` has no real root in ``(0, r̄]``. Roots are counted with Sturm sequences in exact
rational arithmetic on the float64 coefficients as given (``_roots``), so the verdict is a
statement about exactly those coefficients, with no tolerance. The minimum of ``P`` and of
``h`` on the interval is found from the real roots of their derivatives and the endpoints,
and a dense-grid evaluation cross-checks the result.

Also reported, whatever the constraints: the roots in ``[0, r̄]`` of ``f``, ``g``, of the
injectivity polynomial ``q = (x f)′ g − x f g′ = g² d(xL)/dx`` and of the monotonicity
polynomial ``w = f′ g − f g′ = g² dL/dx``.

On request (``map2d``), the certificate of the whole 2-D map with its tangential, thin-prism
and tilt terms (:mod:`jaxcal.stability.map2d`): no pole, ``det J > 0``, injective on a disk,
and (``map2d="image"``) that disk covering the image.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from fractions import Fraction
from typing import Any

import numpy as np

from jaxcal._errors import InputError
from jaxcal.stability import _roots
from jaxcal.stability.constraints import constraint_polynomial, describe, expand
from jaxcal.stability.families import RadialFamily, radial_coefficients, radial_polynomials
from jaxcal.stability.map2d import (
    MapCertificate,
    certify_calibration,
    certify_map,
    certify_map_on_image,
)

GRID_POINTS = 4097


@dataclasses.dataclass(frozen=True)
class ConstraintCheck:
    """The check of one constraint ``P(x) ≥ 0`` on ``[0, r_max]``.

    Attributes:
      name, description: catalogue entry.
      polynomial: ascending coefficients of ``P`` in the radial argument ``x``.
      forced_root_order: ``μ``, the power of ``x`` divided out (``P = x^μ h``).
      roots: distinct real roots of ``h`` in ``[0, r_max]`` (empty when satisfied).
      min_value, argmin: minimum of ``P`` over ``[0, r_max]`` and where it is reached.
      min_reduced, argmin_reduced: the same for ``h`` (equal to ``P``'s when ``μ = 0``).
      satisfied: ``h > margin`` on the whole closed interval (exact).
      grid_min_reduced: minimum of ``h`` over a dense grid (float evaluation), a cross-check.
      crosscheck_ok: the grid agrees with the exact result (no negative value where the exact
        result says positive, no more sign changes than exact roots).
    """

    name: str
    description: str
    polynomial: tuple[float, ...]
    forced_root_order: int
    roots: tuple[float, ...]
    min_value: float
    argmin: float
    min_reduced: float
    argmin_reduced: float
    satisfied: bool
    grid_min_reduced: float
    crosscheck_ok: bool


@dataclasses.dataclass(frozen=True)
class Diagnosis:
    """Verdict on a radial model over ``[0, r_max]``.

    Attributes:
      model: model name; family: its :class:`RadialFamily`.
      coefficients: the radial coefficients ``(a1 … an, b1 … bm)`` examined.
      argument: what the radius is (``"r"``, ``"r_d"`` or ``"theta"``), r_max its bound.
      f, g: ascending coefficients in the argument.
      stable: every requested constraint is satisfied (exact).
      checks: one :class:`ConstraintCheck` per constraint.
      roots: real roots in ``[0, r_max]`` of ``"f"``, ``"g"``, ``"injectivity"`` (q) and
        ``"monotonicity"`` (w, forced roots at 0 divided out).
      first_pole, first_zero, fold_over: smallest root of g, f, q in ``[0, r_max]`` or None.
      margin: the margin the constraints were checked with.
      map2d: the 2-D certificate (:class:`jaxcal.stability.map2d.MapCertificate`) when asked
        for, else None.
    """

    model: str
    family: RadialFamily
    coefficients: tuple[float, ...]
    argument: str
    r_max: float
    f: tuple[float, ...]
    g: tuple[float, ...]
    stable: bool
    checks: tuple[ConstraintCheck, ...]
    roots: dict[str, tuple[float, ...]]
    first_pole: float | None
    first_zero: float | None
    fold_over: float | None
    margin: float
    map2d: MapCertificate | None = None

    @property
    def certified(self) -> bool:
        """``stable`` and, when the 2-D map was examined, not failing it (a radial map's 2-D
        verdict is the radial one)."""
        return bool(self.stable) and (self.map2d is None or self.map2d.certified is not False)

    @property
    def min_margin(self) -> dict[str, float]:
        """``{constraint: min over [0, r_max] of its reduced polynomial h}``."""
        return {c.name: c.min_reduced for c in self.checks}

    def check(self, name: str) -> ConstraintCheck:
        """The check of constraint ``name``."""
        return {c.name: c for c in self.checks}[name]

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (``json.dumps`` works on it)."""
        return {
            "model": self.model,
            "family": dataclasses.asdict(self.family),
            "coefficients": list(self.coefficients),
            "argument": self.argument,
            "r_max": self.r_max,
            "certified": self.certified,
            "radial_certified": self.stable,
            "map2d": None if self.map2d is None else self.map2d.to_dict(),
            "constraints": [c.name for c in self.checks],
            "f": list(self.f),
            "g": list(self.g),
            "roots": {k: list(v) for k, v in self.roots.items()},
            "first_pole": self.first_pole,
            "first_zero": self.first_zero,
            "fold_over": self.fold_over,
            "min_margin": self.min_margin,
            "margin": self.margin,
            "checks": [
                {**dataclasses.asdict(c), "polynomial": list(c.polynomial), "roots": list(c.roots)}
                for c in self.checks
            ],
        }


def _exact_min(p: Sequence[float], r_max: float) -> tuple[float, float]:
    """Minimum of ``p`` over ``[0, r_max]`` and its argmin, from the critical points."""
    p = np.trim_zeros(np.asarray(p, float), "b")
    if p.size <= 1:
        return (float(p[0]) if p.size else 0.0), 0.0
    dp = np.polynomial.polynomial.polyder(p)
    cand = [0.0, float(r_max)]
    if np.any(dp != 0):
        cand += _roots.isolate_roots(dp, 0.0, r_max)
    vals = [_roots.evaluate(p, c) for c in cand]
    i = int(np.argmin(vals))
    return vals[i], cand[i]


def _reduce(p: np.ndarray) -> tuple[int, np.ndarray]:
    """``(μ, h)`` with ``p = x^μ h`` and ``h(0) ≠ 0`` (``(0, [0])`` for the zero polynomial)."""
    nz = np.flatnonzero(p != 0)
    if nz.size == 0:
        return 0, np.zeros(1)
    return int(nz[0]), p[int(nz[0]) :]


def _grid_crosscheck(h: np.ndarray, r_max: float, n_roots: int, satisfied: bool, margin: float):
    x = np.linspace(0.0, r_max, GRID_POINTS)
    v = np.polynomial.polynomial.polyval(x, h)
    # rounding bound of the float evaluation at each grid point
    bound = 1e-13 * np.polynomial.polynomial.polyval(x, np.abs(h)) + 1e-300
    robust = np.abs(v - margin) > bound
    s = np.sign(v[robust] - margin)
    changes = int(np.sum(s[1:] != s[:-1]))
    ok = changes <= n_roots and (not satisfied or bool(np.all(v - margin > -bound)))
    return float(np.min(v)), ok


def check_constraint(name: str, f, g, r_max: float, margin: float = 0.0) -> ConstraintCheck:
    """Check one catalogue constraint for ``f``, ``g`` (ascending in the argument x) on
    ``[0, r_max]``; see the module docstring."""
    P = constraint_polynomial(name, f, g, 1)
    mu, h = _reduce(P)
    if not np.any(P != 0):  # identically zero: a non-strict constraint holding with equality
        return ConstraintCheck(name, describe(name), tuple(P.tolist()), 0, (), 0.0, 0.0, 0.0, 0.0,
                               margin <= 0.0, 0.0, True)
    shifted = h.copy()
    shifted[0] -= margin
    roots = tuple(_roots.isolate_roots(shifted, 0.0, r_max)) if np.any(shifted != 0) else (0.0,)
    satisfied = Fraction(float(h[0])) > Fraction(float(margin)) and not roots
    min_h, arg_h = _exact_min(h, r_max)
    min_p, arg_p = (min_h, arg_h) if mu == 0 else _exact_min(P, r_max)
    grid_min, ok = _grid_crosscheck(h, r_max, len(roots), satisfied, margin)
    return ConstraintCheck(
        name=name,
        description=describe(name),
        polynomial=tuple(float(c) for c in P),
        forced_root_order=mu,
        roots=roots,
        min_value=min_p,
        argmin=arg_p,
        min_reduced=min_h,
        argmin_reduced=arg_h,
        satisfied=bool(satisfied),
        grid_min_reduced=grid_min,
        crosscheck_ok=ok,
    )


def _validate_r_max(r_max: float, family: RadialFamily) -> float:
    try:
        r = float(r_max)
    except (TypeError, ValueError) as err:
        raise InputError(f"r_max must be a positive finite number, got {r_max!r}") from err
    if not (math.isfinite(r) and r > 0):
        raise InputError(f"r_max must be a positive finite number, got {r_max!r}")
    if family.argument == "theta" and r > math.pi:
        raise InputError(f"r_max is θ_max (radians) for {family.name} and must be ≤ π, got {r}")
    return r


def diagnose(
    model: str,
    coeffs,
    r_max: float,
    constraints: str | Sequence[str] | None = None,
    *,
    n: int | None = None,
    m: int | None = None,
    margin: float = 0.0,
    map2d: str | None = None,
    camera_matrix=None,
    image_size=None,
) -> Diagnosis:
    """Certify (or not) a radial distortion model on ``[0, r_max]``.

    Args:
      model: model name of ``docs/conventions.md`` (``rational-r``, ``opencv8``, …).
      coeffs: the model's coefficient vector in its documented order (OpenCV's order for
        ``opencv*``: ``k1 k2 p1 p2 k3 k4 k5 k6 …``; pasted OpenCV output works as is).
      r_max: the interval's end in the model's radial argument: the undistorted normalised
        radius ``r`` (pinhole models), the distorted one ``r_d`` (``division``), or ``θ_max``
        in radians (``fisheye``). See :mod:`jaxcal.stability.radius` to compute it.
      constraints: catalogue names or aliases (default ``stable``: no pole, L > 0, injective).
      n, m: degrees for ``rational-*`` / ``polynomial-*`` (defaults 3, 3).
      margin: a constraint holds when its reduced polynomial exceeds ``margin`` (default 0:
        strictly positive).
      map2d: also certify the 2-D map (:mod:`jaxcal.stability.map2d`): ``"disk"`` on
        ``|p| ≤ r_max`` (pinhole-plane models), ``"image"`` on the disk whose image covers the
        image of ``camera_matrix`` (3×3 or ``fx fy cx cy [s]``) and ``image_size`` ``(W, H)``,
        ``"within"`` on the smaller of the two (the image's disk when it lies inside
        ``|p| ≤ r_max``: :func:`jaxcal.stability.map2d.certify_calibration`); None (default):
        radial only. ``camera_matrix`` and ``image_size`` also place a fold's
        witness in pixels.

    Returns:
      A frozen :class:`Diagnosis`; ``stable`` is the verdict. Example: the ``L_l`` of Heller et
      al. 2014, ``diagnose("rational-r", [-0.218, -0.145, -0.048, -0.227, 0.191, -0.244],
      3.0)``, finds the numerator root at 1.6772 and the pole at 1.6805 and is not stable.
    """
    family, k = radial_coefficients(model, coeffs, n, m)
    r = _validate_r_max(r_max, family)
    names = expand(constraints)
    f, g = radial_polynomials(model, coeffs, n, m)
    checks = tuple(check_constraint(nm, f, g, r, margin) for nm in names)

    by_name = {c.name: c for c in checks} if margin == 0 else {}

    def reduced_roots(name: str) -> tuple[float, ...]:
        if name in by_name:
            return by_name[name].roots
        h = _reduce(constraint_polynomial(name, f, g, 1))[1]
        return tuple(_roots.isolate_roots(h, 0.0, r)) if np.any(h != 0) else ()

    roots = {
        "f": reduced_roots("positive"),
        "g": reduced_roots("no_pole"),
        "injectivity": reduced_roots("injective"),
        "monotonicity": reduced_roots("increasing"),
    }

    m2 = None
    if map2d == "image":
        if camera_matrix is None or image_size is None:
            raise InputError("diagnose: map2d='image' needs camera_matrix and image_size")
        m2 = certify_map_on_image(model, coeffs, camera_matrix, image_size, n=n, m=m)
    elif map2d == "disk":
        m2 = certify_map(model, coeffs, r, n=n, m=m, camera_matrix=camera_matrix,
                         image_size=image_size)
    elif map2d == "within":
        if camera_matrix is None or image_size is None:
            raise InputError("diagnose: map2d='within' needs camera_matrix and image_size")
        m2 = certify_calibration(model, camera_matrix, coeffs, image_size, r, whole_image=False,
                                 n=n, m=m)
    elif map2d is not None:
        raise InputError(f"map2d must be None, 'disk', 'image' or 'within', got {map2d!r}")

    return Diagnosis(
        model=model,
        family=family,
        coefficients=tuple(float(c) for c in k),
        argument=family.argument,
        r_max=r,
        f=tuple(f.tolist()),
        g=tuple(g.tolist()),
        stable=all(c.satisfied for c in checks),
        checks=checks,
        roots=roots,
        first_pole=next(iter(roots["g"]), None),
        first_zero=next(iter(roots["f"]), None),
        fold_over=next(iter(roots["injectivity"]), None),
        margin=float(margin),
        map2d=m2,
    )
