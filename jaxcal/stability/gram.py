"""Markov–Lukács parameterisation of polynomials non-negative on an interval.

A univariate polynomial ``p`` of degree ``d`` is non-negative on ``[a, b]`` (``a < b``) if and
only if (Markov–Lukács theorem; Heller, Henrion, Pajdla, ACCV 2014; ``docs/stability.md``)

- ``d = 2n``:   ``p = s + (x - a)(b - x) t``,  ``s = v_nᵀ S v_n``,  ``t = v_{n-1}ᵀ T v_{n-1}``;
- ``d = 2n+1``: ``p = (x - a) s + (b - x) t``, ``s = v_nᵀ S v_n``,  ``t = v_nᵀ T v_n``;

with ``v_n = (1, x, …, xⁿ)`` and ``S, T ⪰ 0``. The representation at degree bound ``d`` also
covers every polynomial of lower degree that is non-negative on ``[a, b]``.

The coefficients of ``p`` are a linear map of the Gram entries. Gram matrices are stored as
Clarabel's ``svec``: the upper triangle, column by column, off-diagonal entries scaled by √2
(so that ``svec(X)·svec(Y) = trace(X Y)``). Polynomial coefficients are in ascending powers.

Everything here is plain numpy (host side); ``svec``/``smat`` also accept jax arrays.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
from numpy.polynomial import polynomial as npoly

from jaxcal._errors import InputError

SQRT2 = math.sqrt(2.0)


def svec_size(n: int) -> int:
    """Length of the svec of an ``n × n`` symmetric matrix: ``n(n+1)/2``."""
    return n * (n + 1) // 2


def svec_side(length: int) -> int:
    """Side ``n`` of the symmetric matrix whose svec has ``length`` entries."""
    n = int(round((math.sqrt(8 * length + 1) - 1) / 2))
    if svec_size(n) != length:
        raise InputError(f"svec length must be n(n+1)/2 for some n, got {length}")
    return n


def psd_cones(sides, start: int = 0) -> list[tuple[int, int]]:
    """``(offset, side)`` of each matrix in stacked svecs of symmetric matrices with the given
    sides (0: no matrix), the first at ``start``: the PSD cones of
    :func:`jaxcal._conic.solve_qp`."""
    out = []
    for s in sides:
        if s:
            out.append((start, s))
            start += svec_size(s)
    return out


def unstack(sides, v) -> list:
    """The symmetric matrices of stacked svecs ``v`` (numpy or jax), sides as :func:`psd_cones`."""
    return [smat(v[off : off + svec_size(s)]) for off, s in psd_cones(sides)]


def _frozen(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    for a in arrays:
        a.setflags(write=False)
    return arrays


@functools.lru_cache(maxsize=64)
def _svec_index(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row index, column index (row ≤ col) and scale of each svec entry, in Clarabel order
    (cached, read-only)."""
    cols, rows = np.tril_indices(n)  # (j, i) with i ≤ j, by j then i
    return _frozen(rows, cols, np.where(rows == cols, 1.0, SQRT2))


@functools.lru_cache(maxsize=64)
def _smat_lift(n: int) -> np.ndarray:
    """(n², n(n+1)/2) linear map of :func:`smat` (cached, read-only)."""
    rows, cols, scale = _svec_index(n)
    m = rows.size
    lift = np.zeros((n * n, m))
    k = np.arange(m)
    lift[rows * n + cols, k] = lift[cols * n + rows, k] = 1.0 / scale
    return _frozen(lift.T.copy())[0]


def svec(X):
    """Clarabel svec of symmetric ``X`` (..., n, n) → (..., n(n+1)/2): upper triangle by columns,
    off-diagonal entries times √2. Works on numpy and jax arrays."""
    n = X.shape[-1]
    rows, cols, scale = _svec_index(n)
    return X[..., rows, cols] * scale


def smat(v):
    """Inverse of :func:`svec`: (..., n(n+1)/2) → symmetric (..., n, n). numpy or jax input."""
    n = svec_side(v.shape[-1])
    # a fixed linear map, so that the same code serves numpy and jax arrays
    flat = v @ _smat_lift(n)
    return flat.reshape(*v.shape[:-1], n, n)


def gram_coefficient_map(n: int) -> np.ndarray:
    """Matrix ``G`` (2n−1, n(n+1)/2) with ``coeffs(v_{n−1}ᵀ X v_{n−1}) = G · svec(X)``.

    ``n`` is the side of the Gram matrix (``v`` has ``n`` monomials, degree ``n − 1``); the
    coefficient of ``x^k`` is the sum of the k-th anti-diagonal of ``X``.
    """
    rows, cols, scale = _svec_index(n)
    G = np.zeros((max(2 * n - 1, 1), svec_size(n)))
    # diagonal entry contributes once; an off-diagonal pair contributes 2·X_ij = √2·svec.
    G[rows + cols, np.arange(rows.size)] = np.where(rows == cols, 1.0, 2.0 / scale)
    return G


def _poly_mul_matrix(mult: np.ndarray, n_in: int) -> np.ndarray:
    """Matrix of ``c ↦ coeffs(mult · c)`` for ascending coefficient vectors of length ``n_in``."""
    out = np.zeros((n_in + len(mult) - 1, n_in))
    for j in range(n_in):
        out[j : j + len(mult), j] = mult
    return out


@dataclasses.dataclass(frozen=True)
class MarkovLukacs:
    """Linear map from Gram matrices to the coefficients of a polynomial ≥ 0 on ``[a, b]``.

    ``coeffs(p) = matrix @ concatenate([svec(S), svec(T)])``.

    Attributes:
      degree: degree bound ``d`` of ``p``.
      a, b: the interval.
      sizes: sides of the Gram blocks ``(side_S, side_T)``; ``side_T`` is 0 for ``d = 0``.
      matrix: (d + 1, svec_size(side_S) + svec_size(side_T)).
    """

    degree: int
    a: float
    b: float
    sizes: tuple[int, int]
    matrix: np.ndarray

    @property
    def n_gram(self) -> int:
        """Number of svec entries of S and T together."""
        return svec_size(self.sizes[0]) + svec_size(self.sizes[1])

    def split(self, gram: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Split a stacked svec vector into the matrices ``(S, T)`` (T is 0×0 for d = 0)."""
        ns = svec_size(self.sizes[0])
        S = smat(np.asarray(gram[:ns]))
        T = smat(np.asarray(gram[ns:])) if self.sizes[1] else np.zeros((0, 0))
        return S, T


def markov_lukacs(degree: int, a: float = 0.0, b: float = 1.0) -> MarkovLukacs:
    """Markov–Lukács map for polynomials of degree ≤ ``degree`` non-negative on ``[a, b]``.

    Args:
      degree: d ≥ 0.
      a, b: interval ends, ``a < b``, finite.

    Returns:
      A :class:`MarkovLukacs` whose ``matrix`` maps ``(svec S, svec T)`` to ascending
      coefficients of ``p`` (length d + 1).
    """
    if int(degree) != degree or degree < 0:
        raise InputError(f"degree must be a non-negative integer, got {degree!r}")
    a, b = float(a), float(b)
    if not (math.isfinite(a) and math.isfinite(b) and a < b):
        raise InputError(f"interval [a, b] must be finite with a < b, got [{a}, {b}]")
    return _markov_lukacs(int(degree), a, b)


@functools.lru_cache(maxsize=256)
def _markov_lukacs(d: int, a: float, b: float) -> MarkovLukacs:
    """:func:`markov_lukacs` after its checks (cached; the matrix is read-only)."""
    if d == 0:
        return MarkovLukacs(0, a, b, (1, 0), _frozen(np.ones((1, 1)))[0])
    half = d // 2
    if d % 2 == 0:
        side_s, side_t = half + 1, half
        mult_s = np.array([1.0])
        mult_t = np.array([-a * b, a + b, -1.0])  # (x − a)(b − x)
    else:
        side_s = side_t = half + 1
        mult_s = np.array([-a, 1.0])  # x − a
        mult_t = np.array([b, -1.0])  # b − x
    Ms = _poly_mul_matrix(mult_s, 2 * side_s - 1) @ gram_coefficient_map(side_s)
    Mt = _poly_mul_matrix(mult_t, 2 * side_t - 1) @ gram_coefficient_map(side_t)
    M = np.zeros((d + 1, Ms.shape[1] + Mt.shape[1]))
    M[: Ms.shape[0], : Ms.shape[1]] = Ms
    M[: Mt.shape[0], Ms.shape[1] :] = Mt
    return MarkovLukacs(d, a, b, (side_s, side_t), _frozen(M)[0])


def gram_polynomial(S: np.ndarray, T: np.ndarray, a: float, b: float) -> np.ndarray:
    """Coefficients (ascending) of the Markov–Lukács polynomial built from ``S`` and ``T``.

    The parity follows the shapes: ``T`` one smaller than ``S`` gives the even form
    ``s + (x − a)(b − x) t``, equal sides the odd form ``(x − a)s + (b − x)t``. Computed by
    direct polynomial products (no svec), so it is an independent check of
    :func:`markov_lukacs`.
    """
    S, T = np.asarray(S, float), np.asarray(T, float)

    def quad(X):
        i = np.arange(X.shape[0])
        c = np.zeros(max(2 * i.size - 1, 1))
        np.add.at(c, i[:, None] + i, X)
        return c

    s = quad(S)
    if T.size == 0:
        return s
    t = quad(T)
    if T.shape[0] == S.shape[0] - 1:
        return npoly.polyadd(s, npoly.polymul([-a * b, a + b, -1.0], t))
    if T.shape[0] == S.shape[0]:
        return npoly.polyadd(npoly.polymul([-a, 1.0], s), npoly.polymul([b, -1.0], t))
    raise InputError(f"T must have side {S.shape[0]} or {S.shape[0] - 1}, got {T.shape[0]}")
