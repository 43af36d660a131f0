"""Monomial bases, exponent lookup tables and sign symmetries (host-side NumPy)."""

from __future__ import annotations

from itertools import combinations_with_replacement
from math import comb

import numpy as np

from jaxcal._errors import InputError


def monomial_basis(n: int, degree: int) -> np.ndarray:
    """All exponents of total degree ≤ ``degree`` in ``n`` variables, (C(n+d, n), n) int64.

    Graded order: by total degree, then lexicographically decreasing (x_0² before x_0 x_1),
    as GloptiPoly orders its moment matrices; row 0 is the constant monomial.
    """
    rows = [np.zeros((1, n), np.int64)]
    for k in range(1, degree + 1):
        idx = np.array(list(combinations_with_replacement(range(n), k)), dtype=np.int64)
        block = np.zeros((idx.shape[0], n), np.int64)
        np.add.at(block, (np.repeat(np.arange(idx.shape[0]), k), idx.reshape(-1)), 1)
        rows.append(block)
    out = np.concatenate(rows)
    assert out.shape[0] == comb(n + degree, n)
    return out


class MonomialIndex:
    """Position of exponent rows in a fixed table of distinct exponent rows."""

    def __init__(self, table: np.ndarray):
        self.table = np.asarray(table, np.int64)
        n = self.table.shape[1]
        self._radix = int(self.table.max(initial=0)) + 1
        self._use_int = self._radix ** n < 2**62
        if self._use_int:
            self._weights = self._radix ** np.arange(n, dtype=np.int64)
            keys = self.table @ self._weights
            self._order = np.argsort(keys, kind="stable")
            self._sorted = keys[self._order]
        else:  # too many variables for an integer key: hash rows as bytes
            self._dict = {r.tobytes(): i for i, r in enumerate(self.table)}

    def __call__(self, exps: np.ndarray) -> np.ndarray:
        """Indices of ``exps`` rows (..., n) in the table; −1 where absent."""
        exps = np.asarray(exps, np.int64)
        shape = exps.shape[:-1]
        flat = exps.reshape(-1, exps.shape[-1])
        if self._use_int:
            inside = np.all(flat < self._radix, axis=1)
            keys = np.where(inside, flat @ self._weights, -1)
            pos = np.clip(np.searchsorted(self._sorted, keys), 0, len(self._sorted) - 1)
            found = inside & (self._sorted[pos] == keys)
            out = np.where(found, self._order[pos], -1)
        else:
            out = np.array([self._dict.get(r.tobytes(), -1) for r in flat], dtype=np.int64)
        return out.reshape(shape)


def _gf2_nullspace(parity: np.ndarray) -> np.ndarray:
    """Basis (k, n) of {s ∈ GF(2)^n : parity @ s = 0 mod 2}."""
    a = (np.asarray(parity, np.int64) % 2).astype(np.uint8)
    m, n = a.shape
    pivots = []
    row = 0
    for col in range(n):
        if row >= m:
            break
        nz = np.nonzero(a[row:, col])[0]
        if nz.size == 0:
            continue
        p = row + nz[0]
        a[[row, p]] = a[[p, row]]
        others = np.nonzero(a[:, col])[0]
        others = others[others != row]
        a[others] ^= a[row]
        pivots.append(col)
        row += 1
    # one vector per free column f: s_f = 1, s_pivot(r) = a[r, f] (a in reduced echelon form)
    free = [c for c in range(n) if c not in pivots]
    basis = np.zeros((len(free), n), np.int64)
    basis[np.arange(len(free)), free] = 1
    basis[:, pivots] = a[: len(pivots)][:, free].T
    return basis


def sign_symmetries(supports: list[np.ndarray], n: int, groups=None) -> np.ndarray:
    """Sign symmetries shared by all supports, as a (k, n) 0/1 matrix (one row per generator).

    A row ``s`` means: every monomial ``α`` in every support has ``s·α`` even, i.e. all the
    polynomials are invariant under ``x_i → −x_i`` for the variables with ``s_i = 1``. Then an
    optimal moment vector exists whose moments with ``s·α`` odd vanish (average a measure and
    its reflection), so those moments can be dropped and the moment matrices split into blocks.

    ``groups`` is None (no symmetry), ``"auto"`` (all sign symmetries, found as a null space
    over GF(2)) or a sequence of variable-index groups, each checked.
    """
    if groups is None or groups is False:
        return np.zeros((0, n), np.int64)
    parity = np.concatenate([s % 2 for s in supports if s.shape[0]] or [np.zeros((0, n))])
    if isinstance(groups, str) and groups != "auto":
        raise InputError(f"sign_symmetry: expected None, 'auto' or variable groups, "
                         f"got {groups!r}")
    if isinstance(groups, str) or groups is True:  # "auto"
        return _gf2_nullspace(parity) if parity.shape[0] else np.eye(n, dtype=np.int64)
    rows = []
    for g in groups:
        s = np.zeros(n, np.int64)
        idx = np.atleast_1d(np.asarray(g, np.int64))
        if idx.size == 0 or idx.min() < 0 or idx.max() >= n:
            raise InputError(f"sign_symmetry: group {list(idx)} names variables outside "
                             f"[0, {n})")
        s[idx] = 1
        bad = (parity @ s) % 2 != 0
        if np.any(bad):
            mono = tuple(int(v) for v in parity[np.argmax(bad)])
            raise InputError(
                f"sign_symmetry: the problem is not even in variables {list(idx)} (a monomial "
                f"with exponent parities {mono} is odd in them)"
            )
        rows.append(s)
    return np.array(rows, np.int64).reshape(len(rows), n)


def symmetry_class(exps: np.ndarray, sym: np.ndarray) -> np.ndarray:
    """Class of each exponent row under the symmetries: an int whose bit k is (s_k·α) mod 2."""
    if sym.shape[0] == 0:
        return np.zeros(exps.shape[0], np.int64)
    bits = (exps @ sym.T) % 2
    return bits @ (1 << np.arange(sym.shape[0], dtype=np.int64))


def sign_block_guess(first: np.ndarray, second: np.ndarray, sym: np.ndarray) -> np.ndarray:
    """A point read from the moments block by block of the sign symmetries (shared by the
    dense ``solve._guesses`` and ``SparseMomentRelaxation.guesses``).

    The variables odd under some symmetry fall into blocks whose pairwise products are
    invariant; for a measure on the orbit of one point x* the second moments of a block are
    ``x*_B x*_Bᵀ``, so the leading eigenvector of that block (times the square root of its
    eigenvalue) is ``±x*_B``. The other variables keep their first moments.

    Args:
      first: (n,) first moments E[x].
      second: (n, n) second moments E[x xᵀ]; a non-finite entry marks a moment the relaxation
        does not have (a pair of variables in no common clique): its block keeps ``first``.
      sym: (s, n) sign-symmetry generators (``_monomials.sign_symmetries``).

    Returns:
      (n,) the point.
    """
    n = first.size
    eye = np.eye(n, dtype=np.int64)
    odd = symmetry_class(eye, sym) != 0
    pair_class = symmetry_class((eye[:, None, :] + eye[None, :, :]).reshape(-1, n), sym)
    same = (pair_class.reshape(n, n) == 0) & odd[:, None] & odd[None, :]
    guess = first.copy()
    seen = np.zeros(n, bool)
    for i in np.nonzero(odd)[0]:
        if seen[i]:
            continue
        block = np.nonzero(same[i])[0]
        seen[block] = True
        sub = second[np.ix_(block, block)]
        if not np.all(np.isfinite(sub)):
            continue
        lam, vec = np.linalg.eigh(sub)
        guess[block] = vec[:, -1] * np.sqrt(max(lam[-1], 0.0))
    return guess
