"""Host side of the constrained refinement: the constraints as exact quadratic forms plus
Markov–Lukács maps, and the most interior Gram matrices of a start (Clarabel).

See :mod:`jaxcal.stability.refine` for how they are used. numpy and Clarabel; never traced.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import numpy as np
from scipy.linalg import block_diag

from jaxcal import _conic
from jaxcal._errors import InputError
from jaxcal.stability.constraints import constraint_polynomial, expand
from jaxcal.stability.families import RadialFamily, variable_polynomials
from jaxcal.stability.gram import markov_lukacs, psd_cones, svec, svec_size, unstack

FORM_CHECK_TOL = 1e-9  # quadratic form vs catalogue at a random point (relative)
GRAM_FLOOR = 1e-9  # eigenvalue floor of a start Gram matrix (relative): strictly inside


@dataclasses.dataclass(frozen=True)
class ConstraintForms:
    """All constraints of a fit as ``v(k, G) = e + E k + ½ kᵀHk − ML·svec(G)`` (host side).

    Attributes:
      family: the radial family; names: constraints requested (catalogue names).
      blocks: names of the non-trivial constraints, one per block.
      sides: per block, the sides ``(side_S, side_T)`` of its Gram matrices (0: no T).
      rows: per block, the number of coefficients ``d + 1`` of its reduced polynomial.
      mu: per block, the forced-root order divided out.
      scale: (B,) per block, the normalisation ``s`` (``P(t̄x) = (t̄x)^μ s ĥ(x)``).
      e: (C,) constant part, margin subtracted from each block's constant coefficient.
      E: (C, n + m) linear part in the radial coefficients ``k``.
      H: (C, n + m, n + m) symmetric quadratic part (0 for affine constraints).
      ML: (C, n_svec) block-diagonal Markov–Lukács matrix on ``[0, 1]``.
      x_max: interval end in the radial argument; t_max = x_max^power.
      margin: the margin of each normalised reduced polynomial.
      dropped: constraints that hold for every ``k`` (constant above the margin).
    """

    family: RadialFamily
    names: tuple[str, ...]
    blocks: tuple[str, ...]
    sides: tuple[tuple[int, int], ...]
    rows: tuple[int, ...]
    mu: tuple[int, ...]
    scale: np.ndarray
    e: np.ndarray
    E: np.ndarray
    H: np.ndarray
    ML: np.ndarray
    x_max: float
    t_max: float
    margin: float
    dropped: tuple[str, ...]

    @property
    def n_svec(self) -> int:
        return self.ML.shape[1]

    def values(self, k) -> np.ndarray:
        """``c(k) = e + E k + ½ kᵀ H k`` (C,), numpy."""
        return _quadratic(self.e, self.E, self.H, np.asarray(k, float))


def _quadratic(e, E, H, k) -> np.ndarray:
    """``e + E k + ½ kᵀ H k``."""
    return e + E @ k + 0.5 * np.einsum("cij,i,j->c", H, k, k)


def _probe_quadratic(fn, nk: int):
    """``(e, E, H)`` of a vector function that is a polynomial of degree ≤ 2 in ``k``."""
    zero = np.zeros(nk)
    f0 = fn(zero)
    E = np.zeros((f0.size, nk))
    H = np.zeros((f0.size, nk, nk))
    for i in range(nk):
        u = np.zeros(nk)
        u[i] = 1.0
        fp, fm = fn(u), fn(-u)
        E[:, i] = 0.5 * (fp - fm)
        H[:, i, i] = fp + fm - 2.0 * f0
    for i in range(nk):
        for j in range(i + 1, nk):
            u = np.zeros(nk)
            u[i] = u[j] = 1.0
            fij = fn(u)
            # f(ei + ej) = f0 + Ei + Ej + ½(Hii + Hjj) + Hij
            hij = fij - f0 - E[:, i] - E[:, j] - 0.5 * (H[:, i, i] + H[:, j, j])
            H[:, i, j] = H[:, j, i] = hij
    return f0, E, H


@functools.lru_cache(maxsize=128)
def _catalogue_form(family: RadialFamily, name: str) -> tuple[np.ndarray, ...]:
    """``(e, E, H)`` of catalogue constraint ``name`` in ``t`` (unscaled, padded to a common
    length), probed from :func:`constraint_polynomial` and checked at a random point. It depends
    on the family and the name only, so it is cached (read-only arrays)."""
    nk = family.n_radial
    length = 1 + 2 * (family.n + family.m) + 2

    def P(k):
        p = constraint_polynomial(name, *variable_polynomials(family, k), family.power)
        return np.pad(p, (0, length - p.size))

    e, E, H = _probe_quadratic(P, nk)
    k_test = np.random.default_rng(0).normal(size=nk) * 0.3
    ref = P(k_test)
    err = np.max(np.abs(_quadratic(e, E, H, k_test) - ref))
    if err > FORM_CHECK_TOL * max(1.0, np.max(np.abs(ref))):
        raise AssertionError(f"constraint {name!r} is not quadratic in the coefficients")
    for a in (e, E, H):
        a.setflags(write=False)
    return e, E, H


def constraint_forms(
    family: RadialFamily,
    constraints: str | Sequence[str] | None,
    x_max: float,
    *,
    margin: float = 1e-6,
    k_ref=None,
) -> ConstraintForms:
    """The constraints of ``family`` on ``[0, x_max]`` as quadratic forms + Markov–Lukács maps.

    Args:
      family: radial family (:func:`jaxcal.stability.radial_family`).
      constraints: catalogue names or aliases (None: ``stable``).
      x_max: interval end in the radial argument (r; θ for fisheye), > 0.
      margin: each normalised reduced polynomial must stay ≥ margin on ``[0, 1]``.
      k_ref: (n + m,) radial coefficients used to normalise each block (its reduced polynomial
        at ``k_ref`` has largest coefficient ≤ 1); default 0.

    Raises:
      InputError: a constraint that no coefficients can satisfy, or a bad ``x_max``.
    """
    x_max = float(x_max)
    if not (np.isfinite(x_max) and x_max > 0):
        raise InputError(f"x_max must be positive and finite, got {x_max!r}")
    names = expand(constraints)
    nk = family.n_radial
    t_max = x_max**family.power
    k_ref = np.zeros(nk) if k_ref is None else np.asarray(k_ref, float)
    blocks, dropped = [], []  # blocks: (name, Markov–Lukács map, μ, s, e, E, H)
    for name in names:
        e, E, H = _catalogue_form(family, name)
        nz = np.flatnonzero((e != 0) | np.any(E != 0, axis=1) | np.any(H != 0, axis=(1, 2)))
        if nz.size == 0:
            raise InputError(f"constraint {name!r} is identically zero for {family.name}")
        mu, top = int(nz[0]), int(nz[-1])
        sc, keep = t_max ** np.arange(0, top - mu + 1, dtype=float), slice(mu, top + 1)
        e, E, H = e[keep] * sc, E[keep] * sc[:, None], H[keep] * sc[:, None, None]
        if not np.any(E) and not np.any(H):  # the same polynomial for every k
            if np.all(e[1:] == 0) and e[0] > margin * max(abs(e[0]), 1.0):
                dropped.append(name)
                continue
            raise InputError(f"constraint {name!r} cannot hold for any coefficients")
        h_ref = _quadratic(e, E, H, k_ref)
        s = float(max(np.max(np.abs(h_ref)), np.max(np.abs(e)), 1e-300))
        e, E, H = e / s, E / s, H / s
        e[0] -= margin
        blocks.append((name, markov_lukacs(top - mu, 0.0, 1.0), mu, s, e, E, H))
    block_names, mls, mus, scales, es, Es, Hs = zip(*blocks, strict=True) if blocks else ((),) * 7
    return ConstraintForms(
        family=family,
        names=names,
        blocks=block_names,
        sides=tuple(tuple(int(v) for v in ml.sizes) for ml in mls),
        rows=tuple(ml.degree + 1 for ml in mls),
        mu=mus,
        scale=np.array(scales),
        e=np.concatenate(es) if es else np.zeros(0),
        E=np.concatenate(Es) if Es else np.zeros((0, nk)),
        H=np.concatenate(Hs) if Hs else np.zeros((0, nk, nk)),
        ML=block_diag(*(ml.matrix for ml in mls)) if mls else np.zeros((0, 0)),
        x_max=x_max,
        t_max=float(t_max),
        margin=float(margin),
        dropped=tuple(dropped),
    )


def _gram_layout(sides: tuple[tuple[int, int], ...]) -> tuple[int, ...]:
    """Sides of every Gram matrix in svec order (S then T of each block; T omitted when 0)."""
    return tuple(side for pair in sides for side in pair if side)


def interior_gram(forms: ConstraintForms, k) -> tuple[np.ndarray, float]:
    """The most interior Gram matrices representing ``c(k)``: per block,
    ``max τ`` s.t. ``ML·svec(G) = c(k)``, ``G − τI ⪰ 0`` (Clarabel).

    Returns:
      ``(gram, tau_min)``: (n_svec,) the stacked svecs, and the smallest ``τ`` over blocks
      (> 0: ``k`` satisfies every constraint strictly; ≤ 0 or ``nan``: it does not).
    """
    c = forms.values(k)
    out = np.zeros(forms.n_svec)
    tau_min = np.inf
    r0 = c0 = 0
    for sides, nr in zip(forms.sides, forms.rows, strict=True):
        lay = _gram_layout((sides,))
        ng = sum(svec_size(s) for s in lay)
        M = forms.ML[r0 : r0 + nr, c0 : c0 + ng]
        eye = np.concatenate([svec(np.eye(s)) for s in lay])
        nx = 2 * ng + 1
        A = np.zeros((nr + ng, nx))
        A[:nr, :ng] = M
        A[nr:, :ng] = np.eye(ng)
        A[nr:, ng : 2 * ng] = -np.eye(ng)
        A[nr:, 2 * ng] = -eye
        b = np.concatenate([c[r0 : r0 + nr], np.zeros(ng)])
        q = np.zeros(nx)
        q[2 * ng] = -1.0
        sol = _conic.solve_qp(None, q, A, b, psd_cones(lay, ng))
        if sol.solved:
            out[c0 : c0 + ng] = sol.x[:ng]
            tau_min = min(tau_min, float(sol.x[2 * ng]))
        else:
            tau_min = np.nan
        r0 += nr
        c0 += ng
    return out, float(tau_min)


def strictly_inside(forms: ConstraintForms, gram, floor: float = GRAM_FLOOR) -> np.ndarray:
    """Stacked Gram svecs moved strictly inside the PSD cone: each matrix's eigenvalues are
    floored at ``floor`` × max(1, its largest |eigenvalue|) (a start for the barrier)."""
    out = []
    for G in unstack(_gram_layout(forms.sides), np.asarray(gram, float)):
        w, V = np.linalg.eigh(0.5 * (G + G.T))
        w = np.maximum(w, floor * max(1.0, float(np.max(np.abs(w)))))
        out.append(svec((V * w) @ V.T))
    return np.concatenate(out) if out else np.zeros(0)
