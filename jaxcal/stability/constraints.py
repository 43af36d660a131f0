"""Catalogue of shape constraints on a radial model ``L = f/g``.

Each constraint is "a polynomial ``P(t)`` is ≥ 0 on ``[0, t̄]``", where ``P``'s coefficients
are polynomial (affine or bilinear) in the radial coefficients ``k = (a1 … an, b1 … bm)``
(see :mod:`jaxcal.stability.families`). With ``t = x^p`` (p = 1 for variable "r", 2 for "r2")
and ``'`` the derivative in ``t``:

| name | inequality | P(t) | in k |
|---|---|---|---|
| ``no_pole`` | g > 0 | g | affine |
| ``positive`` | L > 0 (given g > 0) | f | affine |
| ``f_ge_1`` | f ≥ 1 (Heller 2014) | f − 1 | affine, forced root at 0 |
| ``g_ge_1`` | g ≥ 1 (Heller 2014) | g − 1 | affine, forced root at 0 |
| ``f_le_1`` | f ≤ 1 (polynomial barrel) | 1 − f | affine, forced root at 0 |
| ``barrel`` | L ≤ 1 | g − f | affine, forced root at 0 |
| ``pincushion`` | L ≥ 1 | f − g | affine, forced root at 0 |
| ``decreasing`` | dL/dx ≤ 0 | f g′ − f′ g | bilinear if m > 0 |
| ``increasing`` | dL/dx ≥ 0 | f′ g − f g′ | bilinear if m > 0 |
| ``injective`` | d(x L)/dx > 0 | f g + p·t (f′ g − f g′) | bilinear if m > 0 |

``g² · d(xL)/dx = f g + p t (f′g − f g′)`` and ``g² dL/dt = f′g − fg′``, so with ``g > 0`` these
have the signs of the derivatives (for p = 2 and ``t > 0``, ``dL/dx = 2x dL/dt``).
Aliases: ``seed`` = (f_ge_1, g_ge_1) (the constraints of Heller, Henrion & Pajdla, ACCV 2014),
``polynomial_barrel`` = (positive, f_le_1),
``stable`` = (no_pole, positive, injective).

Everything here is numpy on the host.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.polynomial import polynomial as npoly

from jaxcal._errors import InputError
from jaxcal.stability.families import RadialFamily, variable_polynomials


def _d(p: np.ndarray) -> np.ndarray:
    return npoly.polyder(p) if len(p) > 1 else np.zeros(1)


def _wronskian(F: np.ndarray, G: np.ndarray) -> np.ndarray:
    """``F′G − FG′``."""
    return npoly.polysub(npoly.polymul(_d(F), G), npoly.polymul(F, _d(G)))


_CATALOGUE: dict[str, tuple[str, Callable[[np.ndarray, np.ndarray, int], np.ndarray], bool]] = {
    # name: (description, P(F, G, power), bilinear when both f and g are free)
    "no_pole": ("g > 0: no pole", lambda F, G, p: G, False),
    "positive": ("f > 0: L > 0, no zero crossing (given g > 0)", lambda F, G, p: F, False),
    "f_ge_1": ("f ≥ 1 (seed)", lambda F, G, p: npoly.polysub(F, [1.0]), False),
    "g_ge_1": ("g ≥ 1 (seed)", lambda F, G, p: npoly.polysub(G, [1.0]), False),
    "f_le_1": ("f ≤ 1 (polynomial barrel)", lambda F, G, p: npoly.polysub([1.0], F), False),
    "barrel": ("L ≤ 1: g − f ≥ 0", lambda F, G, p: npoly.polysub(G, F), False),
    "pincushion": ("L ≥ 1: f − g ≥ 0", lambda F, G, p: npoly.polysub(F, G), False),
    "decreasing": ("L non-increasing: f g′ − f′ g ≥ 0", lambda F, G, p: -_wronskian(F, G), True),
    "increasing": ("L non-decreasing: f′ g − f g′ ≥ 0", lambda F, G, p: _wronskian(F, G), True),
    "injective": (
        "d(x L)/dx > 0: the radial map is injective (no fold-over)",
        lambda F, G, p: npoly.polyadd(
            npoly.polymul(F, G), npoly.polymul([0.0, float(p)], _wronskian(F, G))
        ),
        True,
    ),
}
_ALIASES = {
    "seed": ("f_ge_1", "g_ge_1"),
    "polynomial_barrel": ("positive", "f_le_1"),
    "stable": ("no_pole", "positive", "injective"),
}
CONSTRAINT_NAMES = tuple(_CATALOGUE)
DEFAULT_CONSTRAINTS = _ALIASES["stable"]


def describe(name: str) -> str:
    """One-line description of a catalogue constraint."""
    return _CATALOGUE[name][0]


def expand(constraints: str | Sequence[str] | None) -> tuple[str, ...]:
    """Catalogue names from a name, an alias or a sequence of them (None: the default
    ``stable`` set); duplicates removed, order kept."""
    if constraints is None:
        constraints = DEFAULT_CONSTRAINTS
    if isinstance(constraints, str):
        constraints = [constraints]
    out: list[str] = []
    for c in constraints:
        names = _ALIASES.get(c, (c,))
        for n in names:
            if n not in _CATALOGUE:
                raise InputError(
                    f"constraint must be one of {CONSTRAINT_NAMES} or an alias in "
                    f"{tuple(_ALIASES)}, got {c!r}"
                )
            if n not in out:
                out.append(n)
    return tuple(out)


def constraint_polynomial(name: str, F, G, power: int = 1) -> np.ndarray:
    """Ascending coefficients of the constraint polynomial ``P`` for numerator ``F`` and
    denominator ``G`` (ascending, in the variable ``t = x^power``)."""
    if name not in _CATALOGUE:
        raise InputError(f"constraint must be one of {CONSTRAINT_NAMES}, got {name!r}")
    P = np.atleast_1d(_CATALOGUE[name][1](np.asarray(F, float), np.asarray(G, float), power))
    P = np.trim_zeros(P, "b")
    return P if P.size else np.zeros(1)


def is_bilinear(name: str, family: RadialFamily) -> bool:
    """Whether the constraint is bilinear (not affine) in the family's coefficients."""
    return _CATALOGUE[name][2] and family.n > 0 and family.m > 0


def affine_form(
    name: str, family: RadialFamily, k_fixed: np.ndarray, free: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(e, E)`` with ``coeffs_t(P(k)) = e + E k`` for every ``k`` that equals ``k_fixed`` on
    the entries where ``free`` is False.

    Args:
      name: catalogue name.
      family: the radial family (degrees, variable).
      k_fixed: (n + m,) values of the fixed coefficients (free entries are ignored).
      free: (n + m,) bool mask of the coefficients that vary.

    Returns:
      ``e`` (D + 1,), ``E`` (D + 1, n + m) in ascending powers of ``t``; columns of fixed
      coefficients are zero. Raises ``InputError`` if the constraint is bilinear and both
      numerator and denominator coefficients are free.
    """
    k_fixed = np.asarray(k_fixed, float)
    free = np.asarray(free, bool)
    nk = family.n_radial
    if is_bilinear(name, family) and free[: family.n].any() and free[family.n :].any():
        raise InputError(
            f"constraint {name!r} is bilinear in (f, g): fix the numerator or the denominator "
            "coefficients to get an affine form"
        )
    base = np.where(free, 0.0, k_fixed)
    fn = _CATALOGUE[name][1]
    p = family.power

    def P(k):
        F, G = variable_polynomials(family, k)
        return np.atleast_1d(fn(F, G, p))

    p0 = P(base)
    cols = {i: P(np.where(np.arange(nk) == i, 1.0, base)) for i in np.flatnonzero(free)}
    D = max([len(p0)] + [len(c) for c in cols.values()])
    e = np.zeros(D)
    e[: len(p0)] = p0
    E = np.zeros((D, nk))
    for i, c in cols.items():
        E[: len(c), i] = c
        E[: len(p0), i] -= p0
    return e, E


def linearized_form(name: str, family: RadialFamily, k0) -> tuple[np.ndarray, np.ndarray]:
    """``(e, E)`` of the linearisation of ``P`` at ``k0``: ``P_lin(k) = e + E k``.

    For a constraint bilinear in ``(a, b)``,
    ``P(f, g) = P(f0, g) + P(f, g0) − P(f0, g0) + B(f − f0, g − g0)`` exactly, with ``B`` the
    bilinear part; ``P_lin`` drops the last term (second order in the step). Affine
    constraints are returned exactly.
    """
    k0 = np.asarray(k0, float)
    nk = family.n_radial
    if not is_bilinear(name, family):
        return affine_form(name, family, k0, np.ones(nk, bool))
    num = np.zeros(nk, bool)
    num[: family.n] = True
    e_f, E_f = affine_form(name, family, k0, num)  # P(f, g0)
    e_g, E_g = affine_form(name, family, k0, ~num)  # P(f0, g)
    D = max(len(e_f), len(e_g))
    e = np.zeros(D)
    E = np.zeros((D, nk))
    e[: len(e_g)] += e_g
    E[: len(e_g)] += E_g
    E[: len(e_f), : family.n] += E_f[:, : family.n]
    e[: len(e_f)] -= E_f[:, : family.n] @ k0[: family.n]
    return e, E


def structure(e: np.ndarray, E: np.ndarray) -> tuple[int, int]:
    """``(mu, top)``: the forced-root multiplicity at 0 (leading rows of ``e, E`` that are
    exactly zero) and the structural degree (last non-zero row); ``top < mu`` for the zero
    polynomial."""
    nz = np.flatnonzero((e != 0) | np.any(E != 0, axis=1))
    if nz.size == 0:
        return len(e), -1
    return int(nz[0]), int(nz[-1])
