"""A rigorous lower bound on a conic program's value from an approximate dual solution.

Clarabel solves ``min qᵀx + offset  s.t.  s = b − A x ∈ K`` (K a product of zero, nonnegative
and PSD cones, PSD blocks in svec: upper triangle by columns, off-diagonals times √2) and
returns a dual ``z`` that is only approximately feasible: ``r = q + Aᵀz ≠ 0`` and ``z`` may lie
slightly outside ``K*``. Its dual objective ``offset − bᵀz`` is then not a bound. For every x
with ``s(x) ∈ K`` the identity

    qᵀx = rᵀx − bᵀz + zᵀs(x) = rᵀx − bᵀz + Σ_zero 0 + Σ_nonneg z_i s_i + Σ_psd tr(Z_j S_j)

holds exactly, and ``tr(Z_j S_j) ≥ λ_min(Z_j) tr S_j`` for ``S_j ⪰ 0``. Given bounds
``|x_k| ≤ m_k`` on the points of interest (for a moment relaxation: the moment vectors of the
feasible points, ``|y_α| ≤ ∏ B_i^{α_i}`` on a box ``|u_i| ≤ B_i``), hence upper bounds
``t_j ≥ tr S_j`` and ``t_i ≥ s_i``,

    qᵀx + offset ≥ offset − bᵀz + Σ_j min(0, λ_j) t_j + Σ_i min(0, z_i) t_i − Σ_k |r_k| m_k

(Jansson, Chaykin & Keil, "Rigorous error bounds for the optimal value in semidefinite
programming", SIAM J. Numer. Anal. 46 (2007)), with ``λ_j`` a rigorous lower bound on
``λ_min(Z_j)``. Every quantity is evaluated with a rounding-error bound (Higham, "Accuracy and
stability of numerical algorithms", 2nd ed. 2002, §3: ``|fl(Σ aᵢbᵢ) − Σ aᵢbᵢ| ≤ γ_n Σ|aᵢbᵢ|``,
``γ_n = nu/(1 − nu)``), the last sums in exact rational arithmetic, and the result rounded down.

Columns without a bound (``m_k = inf``: an unbounded variable) need ``r_k = 0`` exactly. Before
the bound is formed, the residual of every column that owns a *pivot row* (a row of ``A`` with
that one nonzero: a moment-matrix entry ``y_α``) is removed by changing ``z`` on that row, in
floating point for bounded columns and in exact rational arithmetic for unbounded ones (the
exact-rounding idea of Peyrl & Parrilo, "Computing sum of squares decompositions with rational
coefficients", Theor. Comput. Sci. 409 (2008), restricted to rows that touch one column). This
needs the data exactly: ``A`` with the svec's √2 removed (``A_unscaled``, the matrix-form
coefficients, which a moment relaxation knows exactly); derived from ``A`` by dividing by √2,
the data carry a rounding error that is accounted for, and unbounded columns then get no bound.

``λ_min`` is bounded below from a floating eigendecomposition ``Z ≈ V Λ Vᵀ``: with
``R = Z − V Λ Vᵀ`` and ``θ ≥ ‖VᵀV − I‖₂`` (both enclosed elementwise), Ostrowski's theorem gives
``λ_min(V Λ Vᵀ) ≥ λ₁(1 ± θ)`` and Weyl's ``λ_min(Z) ≥ λ_min(V Λ Vᵀ) − ‖R‖_F``.

Only the generic conic data (``q, A, b, offset``, the cone layout, ``z``) and the column bounds
are read, so the bound serves any relaxation written in this form (dense, or with correlative
or term sparsity). See ``docs/polyopt.md``, "Verified bounds".
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from math import sqrt

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg  # noqa: F401  (sp.linalg.splu)

__all__ = ["VerifiedBound", "complementary_dual", "cone_layout", "dropped_rows",
           "eig_lower_bound", "moment_bounds", "psd_diagonal_rows", "reduced_layout",
           "refine_dual", "variable_box", "verified_bound"]

_U = 2.0**-53  # unit roundoff of float64
_SQRT2 = sqrt(2.0)


def _gamma(n: int) -> float:
    """Higham's γ_n = nu / (1 − nu), rounded up."""
    return float(np.nextafter(n * _U / (1 - n * _U), np.inf))


def _up(x: float | np.ndarray, terms: int) -> float | np.ndarray:
    """An upper bound on an exact nonnegative sum of ``terms`` terms computed as ``x``."""
    x = np.asarray(x)
    return np.where(x == 0, 0.0, np.nextafter(x * (1 + 2 * _gamma(terms + 1)), np.inf))


def _down(v: Fraction) -> float:
    """The largest float ≤ v."""
    f = float(v)
    return float(np.nextafter(f, -np.inf)) if Fraction(f) > v else f


@dataclass(frozen=True)
class VerifiedBound:
    """A rigorous lower bound and its parts.

    Attributes:
      bound: the bound (−inf when none could be verified).
      dual_value: ``offset − bᵀz`` after the residual correction (exact, rounded down).
      psd_term, nonneg_term, residual_term: the three corrections (≤ 0; −inf when a needed
        bound m_k is infinite).
      min_eigenvalues: the rigorous lower bounds λ_j of the PSD blocks' λ_min(Z_j).
      exact_columns: number of columns whose residual was made exactly zero.
      message: how the bound was obtained, or why it is −inf.
    """

    bound: float
    dual_value: float
    psd_term: float
    nonneg_term: float
    residual_term: float
    min_eigenvalues: tuple[float, ...]
    exact_columns: int
    message: str


def cone_layout(cones: list) -> list[tuple[str, int]]:
    """``(kind, dim)`` pairs ("zero", "nonneg": rows; "psd": the side) of Clarabel cone objects."""
    kinds = {"Zero": "zero", "Nonnegative": "nonneg", "PSDTriangle": "psd"}
    out = []
    for c in cones:
        name = type(c).__name__
        kind = next((v for k, v in kinds.items() if k in name), None)
        if kind is None:
            raise ValueError(f"verified_bound: unsupported cone {name}")
        out.append((kind, int(c.dim)))
    return out


def eig_lower_bound(Z: np.ndarray, e_norm: float = 0.0) -> float:
    """A rigorous lower bound on λ_min(Z + E) for a float symmetric Z and ‖E‖₂ ≤ e_norm.

    See the module docstring (Ostrowski and Weyl). Returns −inf when the computed eigenvectors
    are too far from orthogonal (θ ≥ 1/2) or Z is not finite.
    """
    n = Z.shape[0]
    if not np.all(np.isfinite(Z)):
        return -np.inf
    lam, V = np.linalg.eigh(Z)
    aV = np.abs(V)
    W = V * lam[None, :]
    R = Z - W @ V.T
    # |fl(V diag λ) − V diag λ| ≤ u|V||λ|; the product adds γ_n (|W| + u|V||λ|)|V|ᵀ; the
    # subtraction u|R|
    err = (_gamma(n + 2) * ((np.abs(W) + _U * aV * np.abs(lam)[None, :]) @ aV.T)
           + _U * np.abs(R))
    r_norm = _up(np.sqrt(_up(np.sum((np.abs(R) + err) ** 2), n * n)), 2)
    G = V.T @ V - np.eye(n)
    g_err = _gamma(n + 2) * (aV.T @ aV) + _U * np.abs(G)
    theta = float(_up(np.sqrt(_up(np.sum((np.abs(G) + g_err) ** 2), n * n)), 2))
    if theta >= 0.5:
        return -np.inf
    l1 = Fraction(float(lam[0]))
    scaled = l1 * (1 + Fraction(theta)) if l1 < 0 else l1 * (1 - Fraction(theta))
    return _down(scaled - Fraction(float(r_norm)) - Fraction(float(e_norm)))


@dataclass
class _Rows:
    kind: np.ndarray  # 0 zero, 1 nonneg, 2 psd diagonal, 3 psd off-diagonal
    block: np.ndarray  # PSD block index (−1 elsewhere)
    i: np.ndarray  # position in the block's matrix (PSD rows)
    j: np.ndarray
    sides: list[int]
    starts: list[int]


def _rows(layout: list[tuple[str, int]]) -> _Rows:
    kind, block, ii, jj, sides, starts = [], [], [], [], [], []
    row = 0
    for k, d in layout:
        if k == "psd":
            c, r = np.tril_indices(d)  # svec: column c, row r ≤ c
            kind.append(np.where(r == c, 2, 3))
            block.append(np.full(r.size, len(sides)))
            ii.append(r)
            jj.append(c)
            sides.append(d)
            starts.append(row)
            row += r.size
        else:
            kind.append(np.full(d, 0 if k == "zero" else 1))
            block.append(np.full(d, -1))
            ii.append(np.zeros(d, np.int64))
            jj.append(np.zeros(d, np.int64))
            row += d
    cat = (lambda v: np.concatenate(v).astype(np.int64)) if kind else (
        lambda v: np.zeros(0, np.int64))
    return _Rows(cat(kind), cat(block), cat(ii), cat(jj), sides, starts)


def psd_diagonal_rows(layout: list[tuple[str, int]]) -> np.ndarray:
    """(m,) bool: the rows of ``layout`` that are diagonal entries of a PSD block."""
    return _rows(layout).kind == 2


def dropped_rows(layout: list[tuple[str, int]], zero_diagonals: np.ndarray | None) -> np.ndarray:
    """(m,) bool: the PSD rows ``(i, j)`` with ``i`` or ``j`` a zeroed diagonal index."""
    rows = _rows(layout)
    out = np.zeros(rows.kind.size, bool)
    if zero_diagonals is None:
        return out
    flag = np.asarray(zero_diagonals, bool) & (rows.kind == 2)
    for bl in np.unique(rows.block[flag]):
        idx = rows.i[flag & (rows.block == bl)]
        out |= (rows.block == bl) & (np.isin(rows.i, idx) | np.isin(rows.j, idx))
    return out


def reduced_layout(layout: list[tuple[str, int]], keep: np.ndarray) -> list[tuple[str, int]]:
    """The layout left when only the rows ``keep`` of ``layout`` are kept (PSD blocks lose the
    rows and columns of :func:`dropped_rows`; a block left 1×1 stays PSD of side 1)."""
    rows = _rows(layout)
    out, r, b = [], 0, 0
    for k, d in layout:
        n_rows = d * (d + 1) // 2 if k == "psd" else d
        kept = int(np.count_nonzero(keep[r:r + n_rows]))
        if k == "psd":
            side = int(np.count_nonzero(keep[r:r + n_rows] & (rows.kind[r:r + n_rows] == 2)))
            if side:
                out.append(("psd", side))
            b += 1
        elif kept:
            out.append((k, kept))
        r += n_rows
    return out


def verified_bound(q: np.ndarray, A: sp.spmatrix, b: np.ndarray, offset: float,
                   layout: list[tuple[str, int]], z: np.ndarray, column_bounds: np.ndarray,
                   A_unscaled: sp.spmatrix | None = None,
                   b_unscaled: np.ndarray | None = None,
                   zero_diagonals: np.ndarray | None = None,
                   correct: bool = True,
                   nonnegative_columns: np.ndarray | None = None) -> VerifiedBound:
    """Rigorous lower bound on ``qᵀx + offset`` over ``{x : b − A x ∈ K, |x_k| ≤ m_k}``.

    Args:
      q, A, b, offset: Clarabel's data (``A`` (m, n) sparse, PSD rows in svec).
      layout: the cones as ``(kind, dim)`` (:func:`cone_layout`).
      z: (m,) approximate dual solution (Clarabel's ``z``).
      column_bounds: (n,) ``m_k ≥ 0``, ``inf`` where unknown.
      A_unscaled, b_unscaled: ``A`` and ``b`` with each off-diagonal PSD row divided by √2,
        *exactly* (the matrix-form coefficients). None: derived in floating point, with their
        rounding error accounted for (then unbounded columns cannot be verified).
      zero_diagonals: (m,) bool, PSD diagonal rows ``(i, i)`` whose whole row and column i of
        Z are set to zero (a facial reduction chosen by the caller, e.g. the basis monomials
        outside half the Newton polytope of an unconstrained objective, which no Gram matrix
        can use: Reznick, "Extremal PSD forms with few terms", Duke Math. J. 45 (1978)). A
        choice of certificate only: the bound stays rigorous whatever is zeroed.
      nonnegative_columns: (n,) bool, columns known to be ≥ 0 on the points of interest
        (moments of even monomials): they cost only one side of the residual and bound.
      correct: remove the residual of the bounded columns through their pivot rows (better
        when the residual is large against the dual's smallest eigenvalues; False leaves it
        to the ``|r_k| m_k`` term).

    Returns:
      :class:`VerifiedBound`. The bound holds for every such x, whatever the accuracy of z.
    """
    m_rows, n = A.shape
    rows = _rows(layout)
    if rows.kind.size != m_rows or z.shape != (m_rows,) or column_bounds.shape != (n,):
        raise ValueError("verified_bound: layout, z or column_bounds does not match A")
    mcol = np.asarray(column_bounds, np.float64)
    pos = (np.zeros(n, bool) if nonnegative_columns is None
           else np.asarray(nonnegative_columns, bool))
    exact = A_unscaled is not None and b_unscaled is not None
    d = np.where(rows.kind == 3, _SQRT2, 1.0)
    if exact:
        At = sp.csr_matrix(A_unscaled, dtype=np.float64)
        bt = np.asarray(b_unscaled, np.float64)
        b_err = np.zeros(m_rows)
    else:  # Ã = A / √2 on off-diagonal rows, |fl − exact| ≤ u |fl|
        At = sp.csr_matrix(sp.diags(1.0 / d) @ sp.csr_matrix(A, dtype=np.float64))
        bt = np.asarray(b, np.float64) / d
        b_err = 2 * _U * np.abs(bt)
    At.sum_duplicates()
    mu = np.where(rows.kind == 3, 2.0, 1.0)  # an off-diagonal entry appears twice in tr(ZS)
    zeta = np.asarray(z, np.float64) / d  # matrix-form dual: Z_ij
    if not np.all(np.isfinite(zeta)):
        return _none("the dual solution is not finite")
    AtT = sp.csc_matrix(At)  # column access
    dropped = dropped_rows(layout, zero_diagonals)
    zeta[dropped] = 0.0

    # ------------------------------------------------------------ pivot rows and corrections
    row_nnz = np.diff(At.indptr)
    single = np.nonzero((row_nnz == 1) & ~dropped)[0]
    piv_col = At.indices[At.indptr[single]]
    piv_val = At.data[At.indptr[single]]
    ok = piv_val != 0
    if not exact:
        ok &= np.isfinite(mcol[piv_col])  # an inexact pivot cannot zero a residual
    single, piv_col, piv_val = single[ok], piv_col[ok], piv_val[ok]
    pref = np.array([0, 9, 1, 2])[rows.kind[single]]  # zero rows, then diagonal, off-diagonal
    order = np.lexsort((pref, piv_col))
    first = np.ones(order.size, bool)
    first[1:] = piv_col[order][1:] != piv_col[order][:-1]
    pivot = np.full(n, -1, np.int64)
    pivot[piv_col[order][first]] = single[order][first]
    has = np.nonzero(pivot >= 0)[0]
    value_of_row = np.zeros(m_rows)
    value_of_row[single] = piv_val
    pv = value_of_row[pivot[has]]

    r = q + AtT.T @ (mu * zeta)
    if correct:  # floating correction (else only the exact one of unbounded columns)
        zeta[pivot[has]] -= r[has] / (mu[pivot[has]] * pv)
    unb = np.nonzero(~np.isfinite(mcol))[0]
    override, exact_cols = (_exact_zero(unb, At, AtT, q, mu, zeta, ~dropped, rows.kind)
                            if exact else ({}, set()))

    # ------------------------------------------------------------ residual of the other columns
    r, r_err = _residual(q, AtT, mu, zeta, exact)
    _add_override_rounding(r_err, override, At, mu, zeta)
    residual_term, bad = _residual_term(r, r_err, pos, mcol, exact_cols)
    if bad is not None:
        return _none(f"column {bad} is unbounded and its dual residual could not be made "
                     "exactly zero (no pivot row, or inexact data)")

    # ------------------------------------------------------------ ub(s) per row: b̃ + |Ã| m
    bounds = _Bounds(At, bt + b_err, mcol, pos)
    row_ub, sum_ub = bounds.row_ub, bounds.sum_ub

    # nonnegative rows
    nn = np.nonzero(rows.kind == 1)[0]
    neg = nn[zeta[nn] < 0]
    ub = row_ub(neg) if neg.size else np.zeros(0)
    if np.any(~np.isfinite(ub)):
        return _none("a nonnegative cone's dual is negative on a row without a bound")
    nonneg = sum((Fraction(float(zv)) * Fraction(float(u)) for zv, u in zip(zeta[neg], ub,
                                                                              strict=True)),
                 Fraction(0))

    # PSD blocks
    lams, psd = [], Fraction(0)
    for jb, (side, start) in enumerate(zip(rows.sides, rows.starts, strict=True)):
        lam, diag, e_norm, Zm, keep = _block(side, start, rows, zeta, override, dropped)
        t = sum_ub(diag) if lam < 0 else 0.0
        if lam < 0 and not np.isfinite(t):
            sl = np.arange(start, start + side * (side + 1) // 2)
            lam = _lift(Zm, keep, sl, rows, row_nnz, bt, zeta, e_norm, lam)
        lams.append(lam)
        if lam >= 0:
            continue
        if not np.isfinite(t) or not np.isfinite(lam):
            return _none(f"PSD block {jb} ({side}×{side}): its dual has λ_min ≥ {lam:.3g} < 0 "
                         "and its trace has no bound on the feasible set", tuple(lams))
        psd += Fraction(lam) * Fraction(t)

    # ------------------------------------------------------------ dual value −b̃ᵀ(μζ), exactly
    nzb = np.nonzero(bt)[0]
    dual = Fraction(float(offset))
    for p in nzb:
        zp = override.get(int(p), Fraction(float(zeta[p])))
        dual -= Fraction(float(mu[p])) * zp * Fraction(float(bt[p]))
    if not exact:  # b's rounding: |Δb̃| ≤ b_err
        dual -= Fraction(float(_up(np.sum(mu * np.abs(zeta) * b_err), m_rows)))
    total = dual + psd + nonneg - Fraction(residual_term)
    return VerifiedBound(
        bound=_down(total), dual_value=_down(dual), psd_term=_down(psd),
        nonneg_term=_down(nonneg), residual_term=-residual_term,
        min_eigenvalues=tuple(lams), exact_columns=len(exact_cols),
        message=(f"verified (Jansson et al. 2007): dual value {float(dual):.10g}, PSD term "
                 f"{float(psd):.3g}, nonnegative term {float(nonneg):.3g}, residual term "
                 f"{-residual_term:.3g}, {len(exact_cols)} columns made exact"),
    )


def _residual(q: np.ndarray, AtT: sp.csc_matrix, mu: np.ndarray, zeta: np.ndarray,
              exact: bool) -> tuple[np.ndarray, np.ndarray]:
    """``r = q + Ãᵀ(μζ)`` in floating point and a bound on its error (Higham's γ_k for sums of
    k products; inexact data add their own ``2u|Ã|`` relative error)."""
    r = q + AtT.T @ (mu * zeta)
    absz = mu * np.abs(zeta)
    kmax = int(np.max(np.diff(AtT.indptr), initial=0)) + 2
    mag = np.abs(q) + abs(AtT).T @ absz
    r_err = _gamma(kmax) * (mag + np.abs(r))
    if not exact:
        r_err += 2 * _U * (1 + _gamma(kmax)) * mag
    return r, r_err


@dataclass
class _Bounds:
    """Upper bounds on the slacks ``s̃ = b̃ − Ã x`` over ``|x| ≤ m`` (and ``x_k ≥ 0`` where
    ``pos``), with ``b̃`` already rounded up (``base``)."""

    At: sp.csr_matrix
    base: np.ndarray
    mcol: np.ndarray
    pos: np.ndarray

    def row_ub(self, sel: np.ndarray) -> np.ndarray:
        """Per row of ``sel``: ``b̃_r + Σ_k w_k m_k``, ``w_k = max(0, −Ã_rk)`` for a column
        ≥ 0, else ``|Ã_rk|``."""
        sub = self.At[sel]
        w = sp.csr_matrix((np.where(self.pos[sub.indices], np.maximum(-sub.data, 0.0),
                                    np.abs(sub.data)), sub.indices, sub.indptr), shape=sub.shape)
        return self._ub(w, self.base[sel])

    def sum_ub(self, sel: np.ndarray) -> float:
        """An upper bound on Σ_{r ∈ sel} s̃_r (the columns combined before the bound)."""
        ind = np.zeros(self.At.shape[0])
        ind[sel] = 1.0
        c = -(self.At.T @ ind)
        c_err = _gamma(sel.size + 1) * (abs(self.At).T @ ind)
        w = np.where(self.pos, np.maximum(c + c_err, 0.0), np.abs(c) + c_err)
        base = np.array([float(_up(np.sum(self.base[sel]), sel.size))])
        return float(self._ub(sp.csr_matrix(w[None, :]), base)[0])

    def _ub(self, w: sp.csr_matrix, base: np.ndarray) -> np.ndarray:
        fin = np.isfinite(self.mcol)
        w.eliminate_zeros()
        val = w @ np.where(fin, self.mcol, 0.0)
        inf = (w @ (~fin).astype(np.float64)) > 0
        nnz = int(np.max(np.diff(w.indptr), initial=0)) + 1
        return np.where(inf, np.inf, _up(base + val, nnz))


def _residual_term(r: np.ndarray, r_err: np.ndarray, pos: np.ndarray, mcol: np.ndarray,
                   exact_cols: set) -> tuple[float, int | None]:
    """(an upper bound on −Σ_k r_k x_k over the points of interest, a column that would need a
    bound it lacks or None). ``r_k x_k ≥ −rb_k m_k`` with ``rb = |r| + err``, or
    ``max(0, err − r)`` for a column known ≥ 0; zero for the columns made exact."""
    rb = _up(np.where(pos, np.maximum(r_err - r, 0.0), np.abs(r) + r_err), 2)
    rb[list(exact_cols)] = 0.0
    need = rb > 0
    if np.any(need & ~np.isfinite(mcol)):
        return np.inf, int(np.nonzero(need & ~np.isfinite(mcol))[0][0])
    return float(_up(np.sum(np.where(need, rb * np.where(need, mcol, 0.0), 0.0)), r.size)), None


def _add_override_rounding(r_err: np.ndarray, override: dict, At: sp.csr_matrix,
                           mu: np.ndarray, zeta: np.ndarray) -> None:
    """Add the rounding of the exact entries (``zeta`` holds them rounded) to the residual
    bounds of the columns they touch (in place)."""
    for p, v in override.items():
        e = abs(float(v - Fraction(float(zeta[p]))))
        lo, hi = At.indptr[p], At.indptr[p + 1]
        r_err[At.indices[lo:hi]] += _up(mu[p] * np.nextafter(e, np.inf) * np.abs(At.data[lo:hi]),
                                        2)


def _exact_zero(cols: np.ndarray, At: sp.csr_matrix, AtT: sp.csc_matrix, q: np.ndarray,
                mu: np.ndarray, zeta: np.ndarray, usable: np.ndarray,
                kind: np.ndarray) -> tuple[dict, set]:
    """Make the residual of the columns ``cols`` exactly zero, in rational arithmetic.

    Columns are taken in order of their number of usable rows (zero-cone or PSD rows, not
    dropped); each gets a row that touches it and no column already made exact (a row with
    that one column first, then PSD and zero-cone before nonnegative rows), whose entry absorbs the
    column's exact residual. Later rows leave earlier columns untouched, so all stay exact.
    Returns ({row: exact value}, the columns made exact); the rounded values go into ``zeta``.
    """
    override: dict[int, Fraction] = {}
    fixed: set[int] = set()
    used: set[int] = set()

    def value(p: int) -> Fraction:
        return override.get(p, Fraction(float(zeta[p])))

    cand = {int(k): [int(p) for p, a in zip(AtT.indices[AtT.indptr[k]:AtT.indptr[k + 1]],
                                             AtT.data[AtT.indptr[k]:AtT.indptr[k + 1]],
                                             strict=True) if usable[p] and a != 0]
            for k in cols}
    nnz = np.diff(At.indptr)
    for k in sorted(cand, key=lambda k: len(cand[k])):
        ok = [p for p in cand[k] if p not in used and not (
            fixed & set(At.indices[At.indptr[p]:At.indptr[p + 1]].tolist()))]
        if not ok:
            continue
        p = min(ok, key=lambda p: (nnz[p] != 1, int(kind[p] == 1), int(mu[p] != 1)))
        lo, hi = AtT.indptr[k], AtT.indptr[k + 1]
        rk = Fraction(float(q[k])) + sum(
            (Fraction(float(mu[pp])) * value(int(pp)) * Fraction(float(a))
             for pp, a in zip(AtT.indices[lo:hi], AtT.data[lo:hi], strict=True)), Fraction(0))
        a_pk = Fraction(float(At[p, k]))
        override[p] = value(p) - rk / (Fraction(float(mu[p])) * a_pk)
        used.add(p)
        fixed.add(k)
    for p, v in override.items():
        zeta[p] = float(v)
    return override, fixed


def _block(side: int, start: int, rows: _Rows, zeta: np.ndarray, override: dict,
           dropped: np.ndarray):
    """(λ lower bound, kept diagonal rows, ‖E‖ bound, Z, kept indices) of one PSD block.

    ``tr(Z S) = tr(Z_KK S_KK)`` on the kept indices K (the dropped ones are zero rows of Z);
    E is the rounding of the exactly corrected entries (``override``) to floats."""
    sl = np.arange(start, start + side * (side + 1) // 2)
    Zm = np.zeros((side, side))
    Zm[rows.i[sl], rows.j[sl]] = zeta[sl]
    Zm[rows.j[sl], rows.i[sl]] = zeta[sl]
    e2 = 0.0
    for p in (p for p in override if start <= p <= sl[-1]):
        e = abs(float(override[p] - Fraction(float(zeta[p]))))
        e2 += (1 if rows.kind[p] == 2 else 2) * float(np.nextafter(e, np.inf)) ** 2
    gone = np.isin(np.arange(side), rows.i[sl][dropped[sl] & (rows.kind[sl] == 2)])
    keep = np.nonzero(~gone)[0]
    diag = sl[(rows.kind[sl] == 2) & ~dropped[sl]]
    e_norm = float(_up(np.sqrt(e2), 2)) if e2 else 0.0
    if keep.size == 0:
        return np.inf, diag, e_norm, Zm, keep
    return eig_lower_bound(Zm[np.ix_(keep, keep)], e_norm), diag, e_norm, Zm, keep


def _lift(Zm: np.ndarray, keep: np.ndarray, sl: np.ndarray, rows: _Rows, row_nnz: np.ndarray,
          bt: np.ndarray, zeta: np.ndarray, e_norm: float, lam: float) -> float:
    """Raise λ_min of a PSD block through its *constant* entry: a diagonal row with no column
    (``A`` row empty, ``b > 0``: the ``y_0`` entry of a moment matrix). Adding δ there changes
    no residual, only the dual value (by ``−δ b``): a lower bound lowered by δ instead of an
    unbounded trace term. Used when the block's trace has no bound; ``zeta`` is updated."""
    const = [p for p in sl if rows.kind[p] == 2 and row_nnz[p] == 0 and bt[p] > 0
             and rows.i[p] in keep]
    if not const:
        return lam
    p = const[0]
    k = int(np.nonzero(keep == rows.i[p])[0][0])
    for _ in range(4):
        Zk = Zm[np.ix_(keep, keep)]
        ev, V = np.linalg.eigh(Zk)
        w0 = float(np.sum(V[k, ev < 0] ** 2)) if np.any(ev < 0) else 1.0
        delta = 4.0 * (abs(lam) + e_norm) / max(w0, 1e-12)
        if not delta < 1e-4 * max(1.0, abs(zeta[p])):
            return lam
        zeta[p] += delta
        Zm[rows.i[p], rows.i[p]] = zeta[p]
        lam = eig_lower_bound(Zm[np.ix_(keep, keep)], e_norm)
        if lam >= 0:
            break
    return lam


def _none(why: str, lams: tuple[float, ...] = ()) -> VerifiedBound:
    return VerifiedBound(-np.inf, np.nan, np.nan, np.nan, np.nan, lams, 0,
                         "no verified bound: " + why)


# ---------------------------------------------------------------- bounds on the moments
def _sqrt_up(v: Fraction) -> Fraction:
    """A rational s ≥ √v (v ≥ 0)."""
    s = Fraction(float(np.nextafter(sqrt(float(v)), np.inf)))
    while s * s < v:
        s = Fraction(float(np.nextafter(float(s), np.inf)))
    return s


def variable_box(problem) -> tuple[list, list]:
    """Bounds ``lo_i ≤ x_i ≤ hi_i`` (Fractions, None where unknown) implied by the constraints.

    Read from single constraints — a separable quadratic ``c₀ + Σ (l_i x_i − b_i x_i²) ≥ 0``
    with all ``b_i > 0`` (boxes, balls, ``1 − (x − c)² ≥ 0``) gives ``|x_i − l_i/2b_i| ≤
    √(ρ/b_i)``, ``ρ = c₀ + Σ l_i²/4b_i`` — then tightened by interval propagation through the
    linear inequalities (three rounds). Equalities count as two inequalities, a matrix
    inequality by its diagonal entries (``G ⪰ 0`` ⇒ ``G_aa ≥ 0``). Exact rational arithmetic:
    every feasible point lies in the box.
    """
    n = problem.nvars
    lo: list = [None] * n
    hi: list = [None] * n
    cons = [(g, 1.0) for g in problem.inequalities]
    cons += [(h, s) for h in problem.equalities for s in (1.0, -1.0)]
    cons += [(G.entries[a][a], 1.0) for G in problem.matrix_inequalities for a in range(G.size)]
    linear = []
    for g, sign in cons:
        e, c = g.exponents, sign * np.asarray(g.coefficients, np.float64)
        keep = c != 0
        e, c = e[keep], c[keep]
        deg = e.sum(axis=1)
        if e.shape[0] == 0 or deg.max() > 2:
            continue
        if deg.max() == 1:
            linear.append((e, c))
            continue
        sq = (deg == 2) & (e.max(axis=1) == 2)
        if np.any((deg == 2) & ~sq) or not np.all(c[sq] < 0):
            continue
        idx2 = np.argmax(e[sq], axis=1)
        b = {int(i): -Fraction(float(v)) for i, v in zip(idx2, c[sq], strict=True)}
        lin = {int(np.argmax(r)): Fraction(float(v)) for r, v in zip(e[deg == 1], c[deg == 1],
                                                                      strict=True)}
        if any(i not in b for i in lin):
            continue
        rho = sum((Fraction(float(v)) for v in c[deg == 0]), Fraction(0))
        rho += sum((lv * lv / (4 * b[i]) for i, lv in lin.items()), Fraction(0))
        if rho < 0:
            continue
        for i, bi in b.items():
            ctr = lin.get(i, Fraction(0)) / (2 * bi)
            rad = _sqrt_up(rho / bi)
            lo[i] = max(lo[i], ctr - rad) if lo[i] is not None else ctr - rad
            hi[i] = min(hi[i], ctr + rad) if hi[i] is not None else ctr + rad
    for _ in range(3):
        _propagate(linear, lo, hi)
    return lo, hi


def _propagate(linear: list, lo: list, hi: list) -> None:
    """One round of interval propagation through ``c₀ + Σ a_i x_i ≥ 0`` (in place, exact)."""
    for e, c in linear:
        const = sum((Fraction(float(v)) for v in c[e.sum(axis=1) == 0]), Fraction(0))
        terms = [(int(np.argmax(r)), Fraction(float(v)))
                 for r, v in zip(e, c, strict=True) if r.sum() == 1]
        for i, a in terms:
            rest = const  # c₀ + Σ_{j≠i} a_j x_j ≤ rest, then a_i x_i ≥ −rest
            for j, aj in terms:
                if j == i:
                    continue
                top = hi[j] if aj > 0 else lo[j]
                if top is None:
                    rest = None
                    break
                rest += aj * top
            if rest is None:
                continue
            v = -rest / a
            if a > 0:
                lo[i] = v if lo[i] is None else max(lo[i], v)
            else:
                hi[i] = v if hi[i] is None else min(hi[i], v)


def moment_bounds(problem, exponents: np.ndarray,
                  transform: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Upper bounds ``∏ B_i^{α_i} ≥ |u^α|`` on the feasible set, one per exponent row (inf when
    a variable of α has no bound).

    ``problem`` is in x; the moments are of ``u`` with ``x = c + w ∘ u`` (``transform = (c,
    w)``, None: u = x), so ``B_i = max(|lo_i − c_i|, |hi_i − c_i|) / w_i`` from
    :func:`variable_box`, rounded up.
    """
    n = problem.nvars
    lo, hi = variable_box(problem)
    c, w = transform if transform is not None else (np.zeros(n), np.ones(n))
    B = np.full(n, np.inf)
    for i in range(n):
        if lo[i] is None or hi[i] is None:
            continue
        ci, wi = Fraction(float(c[i])), Fraction(float(w[i]))
        v = max(abs(lo[i] - ci), abs(hi[i] - ci)) / wi
        B[i] = float(np.nextafter(float(v), np.inf))
    E = np.asarray(exponents, np.int64)
    Bf = np.where(np.isfinite(B), B, 1.0)
    val = np.ones(E.shape[0])
    for k in range(int(E.max(initial=0))):  # one rounding per factor: relative γ_deg
        val = val * np.prod(np.where(E > k, Bf[None, :], 1.0), axis=1)
    val = _up(val, int(E.sum(axis=1).max(initial=0)) + n)
    unbounded = np.any((E > 0) & ~np.isfinite(B)[None, :], axis=1)
    out = np.where(unbounded, np.inf, val)
    return np.nextafter(out, np.inf)


def refine_dual(q: np.ndarray, A: sp.spmatrix, layout: list[tuple[str, int]], z: np.ndarray,
                iterations: int = 30, A_unscaled: sp.spmatrix | None = None) -> np.ndarray:
    """Alternating projections of a dual ``z`` between the cones and ``{Aᵀz + q = 0}``.

    Each round projects every PSD block of Z on the PSD cone (negative eigenvalues to zero)
    and the nonnegative part on ``z ≥ 0``, then moves back to the affine set by the
    least-change step (in the Frobenius norm of the blocks: ``δ = Ã λ``,
    ``(Ãᵀ diag(μ) Ã) λ = −r``); the last step is the affine one, so the result has a small
    residual and blocks within about that step of the cone. A heuristic that makes the
    verified bound of a poor dual (Clarabel's AlmostSolved) tighter; its output goes through
    :func:`verified_bound` like any dual (Henrion & Malick, "Projection methods in conic
    optimization", 2012).
    """
    rows = _rows(layout)
    d = np.where(rows.kind == 3, _SQRT2, 1.0)
    mu = np.where(rows.kind == 3, 2.0, 1.0)
    At = sp.csr_matrix(A_unscaled if A_unscaled is not None else sp.diags(1.0 / d) @ A)
    zeta = np.asarray(z, np.float64) / d
    N = sp.csc_matrix(At.T @ sp.diags(mu) @ At) + 1e-14 * sp.identity(At.shape[1], format="csc")
    try:
        lu = sp.linalg.splu(N)
    except (RuntimeError, ValueError):
        return np.asarray(z, np.float64)
    blocks = [(np.arange(st, st + s * (s + 1) // 2), s) for s, st in zip(rows.sides, rows.starts,
                                                                          strict=True)]
    nn = rows.kind == 1
    for _ in range(iterations):
        for sl, s in blocks:
            Z = np.zeros((s, s))
            Z[rows.i[sl], rows.j[sl]] = zeta[sl]
            Z[rows.j[sl], rows.i[sl]] = zeta[sl]
            lam, V = np.linalg.eigh(Z)
            if lam[0] >= 0:
                continue
            Zp = (V * np.maximum(lam, 0.0)) @ V.T
            zeta[sl] = Zp[rows.i[sl], rows.j[sl]]
        zeta[nn] = np.maximum(zeta[nn], 0.0)
        r = q + At.T @ (mu * zeta)
        zeta = zeta + At @ lu.solve(-r)
    return zeta * d


def complementary_dual(q: np.ndarray, A: sp.spmatrix, b: np.ndarray,
                       layout: list[tuple[str, int]], z: np.ndarray, x: np.ndarray,
                       rank_tol: float = 1e-6, min_gap: float = 1e3,
                       A_unscaled: sp.spmatrix | None = None) -> np.ndarray:
    """The least change of a dual ``z`` that makes it exactly feasible for ``Aᵀz + q = 0`` and
    complementary to the primal ``x``: ``Z_j U_j = 0`` with ``U_j`` the range of
    ``S_j = svec⁻¹(b − A x)`` (eigenvalues above ``rank_tol`` times the largest), and
    ``z_i = 0`` where ``s_i > rank_tol``.

    At an exact primal–dual optimum ``Z_j S_j = 0``, so the dual's kernel holds the primal's
    range (for a moment matrix: the minimisers' monomial vectors). Interior-point duals miss
    this by the solver's tolerance, which leaves ``λ_min(Z_j)`` slightly negative on those
    directions; imposing it (a linear least-squares problem, LSQR) leaves ``Z_j`` positive on
    the complement under strict complementarity. A heuristic: its output goes through
    :func:`verified_bound` like any dual.
    """
    rows = _rows(layout)
    d = np.where(rows.kind == 3, _SQRT2, 1.0)
    mu = np.where(rows.kind == 3, 2.0, 1.0)
    At = sp.csr_matrix(A_unscaled if A_unscaled is not None else sp.diags(1.0 / d) @ A)
    zeta = np.asarray(z, np.float64) / d
    s = (np.asarray(b, np.float64) - A @ np.asarray(x, np.float64)) / d
    m = zeta.size
    # kernel conditions K ζ = 0
    kr, kc, kv = [], [], []
    nk = 0
    for side, st in zip(rows.sides, rows.starts, strict=True):
        sl = np.arange(st, st + side * (side + 1) // 2)
        S = np.zeros((side, side))
        S[rows.i[sl], rows.j[sl]] = s[sl]
        S[rows.j[sl], rows.i[sl]] = s[sl]
        lam, V = np.linalg.eigh(S)
        big = lam > rank_tol * max(lam[-1], 1e-300)
        U = V[:, big]
        if U.shape[1] == 0 or U.shape[1] == side:
            continue
        small = np.max(np.abs(lam[~big]))
        if np.min(lam[big]) < min_gap * small:  # no clear rank: no condition on this block
            continue
        r = U.shape[1]
        ii, jj = rows.i[sl], rows.j[sl]
        for c in range(r):  # (Z U)[a, c] = Σ_b Z[a, b] U[b, c]
            kr += [nk + c * side + ii, nk + c * side + jj[ii != jj]]
            kc += [sl, sl[ii != jj]]
            kv += [U[jj, c], U[ii[ii != jj], c]]
        nk += side * r
    nn = np.nonzero((rows.kind == 1) & (s > rank_tol))[0]
    kr.append(nk + np.arange(nn.size))
    kc.append(nn)
    kv.append(np.ones(nn.size))
    nk += nn.size
    K = sp.csr_matrix((np.concatenate(kv), (np.concatenate(kr), np.concatenate(kc))),
                      shape=(nk, m))
    C = sp.vstack([sp.csr_matrix(At.T @ sp.diags(mu)), K]).tocsr()
    rhs = -np.concatenate([q + At.T @ (mu * zeta), K @ zeta])
    delta = sp.linalg.lsqr(C, rhs, atol=1e-16, btol=1e-16, conlim=1e12,
                           iter_lim=min(20 * C.shape[1], 5000))[0]
    return (zeta + delta) * d
