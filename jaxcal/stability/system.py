"""Constraints of the catalogue as Markov–Lukács equalities on Gram matrices.

For a radial family, an interval ``[0, x̄]`` in the radial argument (``t̄ = x̄^power`` in the
family's variable) and a constraint ``P(t; k) ≥ 0`` whose coefficients are affine in ``k``
(:func:`constraints.affine_form`), the constraint becomes, with ``x = t/t̄ ∈ [0, 1]``:

    P(t̄ x) = (t̄ x)^μ · s · ĥ(x),      ĥ(x) = e + E k    (ascending in x, degree d)
    ĥ − margin = ML_d(svec S, svec T),  S, T ⪰ 0          (Markov–Lukács on [0, 1])

``μ`` is the forced-root order at 0 (rows of ``P`` that vanish for every ``k``, e.g. ``f − 1``),
divided out so that the Gram blocks have interior (``docs/stability.md``); ``s > 0`` normalises the
largest coefficient of ``(e, E)`` to 1, so ``margin`` is relative. Rescaling to ``[0, 1]``
keeps the monomial Gram bases well conditioned. A constraint whose polynomial is the same
constant for every ``k`` is dropped when that constant exceeds the margin, and makes the
system infeasible otherwise.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from jaxcal._errors import InputError
from jaxcal.stability.constraints import affine_form, expand, linearized_form, structure
from jaxcal.stability.families import RadialFamily
from jaxcal.stability.gram import MarkovLukacs, markov_lukacs


@dataclasses.dataclass(frozen=True)
class GramConstraint:
    """One constraint as ``e + E k − margin·δ₀ = ml.matrix @ (svec S, svec T)``.

    Attributes:
      name: catalogue name.
      mu: forced-root order divided out.
      degree: degree ``d`` of ``ĥ`` in ``x = t/t̄``.
      e: (d + 1,) constant part of ``ĥ``.
      E: (d + 1, n + m) linear part of ``ĥ`` in the (unscaled) radial coefficients ``k``.
      scale: the normalisation ``s`` (``P(t̄x) = (t̄x)^μ s ĥ(x)``).
      ml: the Markov–Lukács map of degree ``d`` on ``[0, 1]``.
      t_max: ``t̄``.
    """

    name: str
    mu: int
    degree: int
    e: np.ndarray
    E: np.ndarray
    scale: float
    ml: MarkovLukacs
    t_max: float


@dataclasses.dataclass(frozen=True)
class ConstraintSystem:
    """All Gram constraints of a fit.

    Attributes:
      family: the radial family; names: the constraints requested.
      blocks: the non-trivial :class:`GramConstraint` s.
      dropped: names of constraints that hold for every ``k`` (constant above the margin).
      infeasible: names of constraints that fail for every ``k``.
      margin: the margin imposed on each ``ĥ``.
    """

    family: RadialFamily
    names: tuple[str, ...]
    blocks: tuple[GramConstraint, ...]
    dropped: tuple[str, ...]
    infeasible: tuple[str, ...]
    margin: float

    @property
    def n_gram(self) -> int:
        """Total number of svec entries of all blocks."""
        return sum(b.ml.n_gram for b in self.blocks)


_FORM_CACHE: dict = {}
_FORM_CACHE_SIZE = 4096


def _form(name: str, family: RadialFamily, linearize_at, k_fixed: np.ndarray, free: np.ndarray):
    """``(e, E)`` in ``t`` of one constraint (:func:`constraints.linearized_form` at
    ``linearize_at``, else :func:`constraints.affine_form`), cached on the exact input values
    (bytes; the interval does not enter): the warm start asks for the same forms again across
    its covering rounds and backtracking steps. Read-only arrays."""
    if linearize_at is not None:
        k0 = np.asarray(linearize_at, float)
        key = (name, family, True, k0.tobytes())
    else:  # affine_form reads k_fixed on the fixed entries only
        key = (name, family, False, np.where(free, 0.0, k_fixed).tobytes(), free.tobytes())
    hit = _FORM_CACHE.get(key)
    if hit is not None:
        return hit
    if linearize_at is not None:
        e_t, E_t = linearized_form(name, family, k0)
    else:
        e_t, E_t = affine_form(name, family, k_fixed, free)
    e_t.setflags(write=False)
    E_t.setflags(write=False)
    if len(_FORM_CACHE) >= _FORM_CACHE_SIZE:
        _FORM_CACHE.clear()
    _FORM_CACHE[key] = (e_t, E_t)
    return e_t, E_t


def build_system(
    family: RadialFamily,
    constraints: str | Sequence[str] | None,
    x_max: float,
    *,
    margin: float = 1e-6,
    k_fixed=None,
    free=None,
    linearize_at=None,
) -> ConstraintSystem:
    """Gram form of the constraints on ``[0, x_max]`` (``x_max`` in the radial argument).

    Args:
      family: radial family.
      constraints: catalogue names/aliases (None: ``stable``).
      x_max: interval end in the radial argument (r, r_d or θ), > 0.
      margin: each normalised reduced polynomial must be ≥ margin on the interval.
      k_fixed, free: (n + m,) values and mask of free coefficients (default: all free);
        bilinear constraints need either the numerator or the denominator fixed.
      linearize_at: (n + m,) if given, every coefficient is free and bilinear constraints
        are replaced by their linearisation at this point
        (:func:`constraints.linearized_form`).
    """
    if not (np.isfinite(x_max) and x_max > 0):
        raise InputError(f"x_max must be positive and finite, got {x_max!r}")
    nk = family.n_radial
    k_fixed = np.zeros(nk) if k_fixed is None else np.asarray(k_fixed, float)
    free = np.ones(nk, bool) if free is None else np.asarray(free, bool)
    if k_fixed.shape != (nk,) or free.shape != (nk,):
        raise InputError(
            f"k_fixed and free must have shape ({nk},), got {k_fixed.shape}, {free.shape}"
        )
    t_max = float(x_max) ** family.power
    names = expand(constraints)
    blocks, dropped, infeasible = [], [], []
    for name in names:
        e_t, E_t = _form(name, family, linearize_at, k_fixed, free)
        mu, top = structure(e_t, E_t)
        if top < mu:  # identically zero: holds with equality (non-strict), no margin possible
            (dropped if margin <= 0 else infeasible).append(name)
            continue
        sc = t_max ** np.arange(mu, top + 1, dtype=float)
        e = e_t[mu : top + 1] * sc / t_max**mu
        E = E_t[mu : top + 1] * (sc / t_max**mu)[:, None]
        if not np.any(E) and np.all(e[1:] == 0) and e[0] >= margin * max(abs(e[0]), 1.0):
            dropped.append(name)
            continue
        s = float(max(np.max(np.abs(e)), np.max(np.abs(E))))
        e, E = e / s, E / s
        d = top - mu
        blocks.append(GramConstraint(name, mu, d, e, E, s, markov_lukacs(d, 0.0, 1.0), t_max))
    return ConstraintSystem(
        family, names, tuple(blocks), tuple(dropped), tuple(infeasible), float(margin)
    )
