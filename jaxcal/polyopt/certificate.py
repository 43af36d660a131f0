"""Flat-extension rank test and extraction of global minimisers from a moment vector.

Henrion & Lasserre, "Detecting global optimality and extracting solutions in GloptiPoly"
(2005): if ``rank M_t(y) = rank M_{t−d}(y) = r`` for some ``t`` (d the constraints' largest
half-degree, ``t`` at least the objective's half-degree), then y (to degree 2t) is the moment
vector of an r-atomic measure supported on the feasible set, the relaxation is exact and its
atoms are global minimisers. They are recovered by linear algebra:

1. factor ``M_t = V Vᵀ`` (V: N_t × r, from the eigen-decomposition);
2. reduce V to column echelon form ``U = V V_w⁻¹``, with ``w`` a set of r monomials of degree
   ≤ t−1 whose rows of V are independent (chosen greedily by degree, like GloptiPoly's
   echelon form); then every row of U expresses a monomial in the basis ``w``;
3. multiplication matrices ``N_i``: row j is the row of U of the monomial ``x_i · w_j``; the
   eigenvalues of ``N_i`` are the i-th coordinates of the atoms, with common eigenvectors;
4. simultaneous diagonalisation: the ordered real Schur form ``N = Q T Qᵀ`` of a random convex
   combination ``N = Σ λ_i N_i`` gives the atoms ``x_i^(k) = q_kᵀ N_i q_k``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from math import comb

import numpy as np
import scipy.linalg

# Relative eigenvalue below which the moment matrix is taken as rank-deficient, and the
# smallest accepted ratio between the last kept and the first dropped eigenvalue. An
# interior-point solution has its "zero" eigenvalues at ~1e-9 (strict complementarity) to
# ~1e-5 (degenerate faces) of the largest; nonzero ones are the atoms' weights × |v(x)|².
RANK_TOL = 1e-5
MIN_GAP = 1e2


@dataclass(frozen=True)
class RankTest:
    """Numerical ranks of the moment matrices M_t, t = 0..δ.

    Attributes:
      ranks: rank of M_t by t.
      gaps: ratio σ_{r}/σ_{r+1} (1-based) between the last kept and the first dropped
        eigenvalue of M_t, by t (inf when M_t has full numerical rank).
      eigenvalues: eigenvalues of M_t, descending, by t.
      d: the constraint half-degree in the flatness condition.
      flat_order: the smallest t with rank M_t = rank M_{t−d} and clear gaps, or None.
      passed: flat_order is not None.
    """

    ranks: dict[int, int]
    gaps: dict[int, float]
    eigenvalues: dict[int, np.ndarray] = field(repr=False)
    d: int
    flat_order: int | None

    @property
    def passed(self) -> bool:
        return self.flat_order is not None

    @property
    def rank(self) -> int | None:
        return None if self.flat_order is None else self.ranks[self.flat_order]


def numerical_rank(M: np.ndarray, rank_tol: float = RANK_TOL) -> tuple[int, float, np.ndarray]:
    """(rank, gap, eigenvalues descending) of a symmetric PSD matrix."""
    ev = np.linalg.eigvalsh(0.5 * (M + M.T))[::-1]
    top = max(ev[0], np.finfo(float).tiny)
    r = int(np.sum(ev > rank_tol * top))
    if r >= ev.size:
        return r, np.inf, ev
    gap = ev[r - 1] / max(ev[r], top * 1e-16) if r > 0 else 0.0
    return r, float(gap), ev


def rank_test(relax, y: np.ndarray, d: int, t_min: int, rank_tol: float = RANK_TOL,
              min_gap: float = MIN_GAP) -> RankTest:
    """Flat-extension test on the moment matrices of ``y`` (see module docstring)."""
    ranks, gaps, evs = {}, {}, {}
    for t in range(relax.order + 1):
        ranks[t], gaps[t], evs[t] = numerical_rank(relax.moment_matrix(y, t), rank_tol)
    flat = next((t for t in range(max(t_min, d), relax.order + 1) if ranks[t] == ranks[t - d]
                 and gaps[t] >= min_gap and gaps[t - d] >= min_gap), None)
    return RankTest(ranks, gaps, evs, d, flat)


@dataclass(frozen=True)
class Extraction:
    points: np.ndarray  # (r, n)
    weights: np.ndarray  # (r,) atom weights fitted to the first column of M_t
    residual: float  # ‖M_t − Σ w_k v_k v_kᵀ‖ / ‖M_t‖
    commutator: float  # max ‖N_i N_j − N_j N_i‖ / ‖N_i‖‖N_j‖


def _select_rows(V: np.ndarray, degrees: np.ndarray, r: int, tau: float = 1e-3) -> list[int]:
    """r rows of V, low degree first, each far from the span of the previous ones."""
    chosen: list[int] = []
    Q = np.zeros((V.shape[1], 0))
    scale = np.max(np.linalg.norm(V, axis=1))
    for deg in np.unique(degrees):
        cand = list(np.nonzero(degrees == deg)[0])
        while cand and len(chosen) < r:
            R = V[cand] - (V[cand] @ Q) @ Q.T
            norms = np.linalg.norm(R, axis=1)
            k = int(np.argmax(norms))
            if norms[k] <= tau * scale:
                break
            chosen.append(cand.pop(k))
            Q = np.concatenate([Q, (R[k] / norms[k])[:, None]], axis=1)
    return chosen


def extract(relax, y: np.ndarray, t: int, r: int, seed: int = 0) -> Extraction | None:
    """Atoms of the r-atomic measure of y from M_t (None when the linear algebra fails)."""
    n = relax.nvars
    basis = relax.basis[: comb(n + t, n)]
    M = relax.moment_matrix(y, t)
    lam, vec = np.linalg.eigh(0.5 * (M + M.T))
    lam, vec = lam[::-1][:r], vec[:, ::-1][:, :r]
    if np.any(lam <= 0):
        return None
    V = vec * np.sqrt(lam)[None, :]
    low = basis.shape[0] if t == 0 else comb(n + t - 1, n)
    w = _select_rows(V[:low], basis[:low].sum(axis=1), r)
    if len(w) < r:
        return None
    U = np.linalg.solve(V[w].T, V.T).T  # U[w] = I
    pos = {tuple(e): i for i, e in enumerate(basis)}
    rows = [[pos.get(tuple(basis[j] + e)) for j in w] for e in np.eye(n, dtype=np.int64)]
    if any(k is None for r in rows for k in r):
        return None
    Ns = [U[r] for r in rows]
    rng = np.random.default_rng(seed)
    lam_mix = rng.uniform(0.1, 1.0, n)
    lam_mix /= lam_mix.sum()
    N = sum(li * Ni for li, Ni in zip(lam_mix, Ns, strict=False))
    _, Q = scipy.linalg.schur(N, output="real")
    pts = np.stack([np.einsum("ik,ij,jk->k", Q, Ni, Q) for Ni in Ns], axis=1)  # (r, n)
    norm = np.linalg.norm
    comm = max([0.0] + [norm(Ns[i] @ Ns[j] - Ns[j] @ Ns[i]) / (norm(Ns[i]) * norm(Ns[j]) + 1e-300)
                        for i in range(n) for j in range(i + 1, n)])
    Bv = np.prod(pts[None, :, :] ** basis[:, None, :], axis=2)  # (N_t, r)
    wts = np.linalg.lstsq(Bv, M[:, 0], rcond=None)[0]
    fit = (Bv * wts[None, :]) @ Bv.T
    resid = float(np.linalg.norm(M - fit) / np.linalg.norm(M))
    return Extraction(pts, wts, resid, float(comm))


# ------------------------------------------------------------------------------ term sparsity
@dataclass(frozen=True)
class TermRankTest:
    """Rank-one test of the term-sparse moment blocks that hold the monomial 1.

    With term sparsity (Wang, Magron & Lasserre, "TSSOS: a moment-SOS hierarchy that exploits
    term sparsity", SIAM J. Optim. 31 (2021)) each clique's moment matrix is replaced by
    principal blocks on subsets ``B`` of its basis, so no whole ``M_t`` exists and the
    flat-extension test does not apply. What does apply, for a feasible moment vector y and
    ``x* = (y_{e_1}, …, y_{e_n})`` (the first moments):

    * a block ``B ∋ 1`` with ``rank M_B(y) = 1`` is ``M_B = y_B y_Bᵀ`` (its (1, 1) entry is
      ``y_0 = 1``), so ``y_{β+γ} = y_β y_γ`` for β, γ ∈ B;
    * starting from ``D = {0, e_1, …, e_n}`` (where ``y_α = x*^α`` by definition of x*), every
      ``β + γ`` with β, γ ∈ B ∩ D joins D; and for an equality h with ``supp h ⊆ D`` (so
      ``h(x*) = L_y(h) = 0``), a row ``L_y(h x^γ) = 0`` with one moment outside D puts it in D
      (``Σ_α h_α x*^{γ+α} = x*^γ h(x*) = 0`` too): ``y_α = x*^α`` on D (``determined``);
    * when D holds the support of the objective and of every constraint, ``L_y(f) = f(x*)``,
      ``g(x*) = L_y(g) ≥ 0`` (the (1, 1) entry of its localising block), ``h(x*) = L_y(h) = 0``
      and ``G(x*) = L_y(G) ⪰ 0``: x* is feasible and attains the relaxation's value, so the
      relaxation is exact and x* a global minimiser (the analogue of the flat extension of
      Curto & Fialkow used by Henrion & Lasserre 2005, for one atom);
    * when moreover every variable's ``x_i`` lies in a block with 1 (``covered``), two global
      minimisers a ≠ b would make ``(δ_a + δ_b)/2`` optimal, with rank 2 on a block holding 1
      and a coordinate where they differ; an interior-point solution, of maximal rank on the
      optimal face, then shows x* is the only global minimiser (the same reliance on maximal
      rank as the dense rank test).

    Sign symmetries leave the odd variables out of the blocks holding 1 (their class differs),
    so those problems are never ``covered``: only bound attainment certifies them.

    Attributes:
      ranks, gaps: numerical rank and eigenvalue ratio at the cut (``numerical_rank``) of each
        moment-matrix block holding 1, over all cliques.
      covered: every variable's degree-1 monomial is in a block holding 1.
      determined: the rank-one products determine every moment of the problem's supports.
      passed: every such block has rank 1 (gap ≥ ``min_gap``), covered and determined.
      reason: why it failed ("" when it passed).
    """

    ranks: tuple[int, ...]
    gaps: tuple[float, ...]
    covered: bool
    determined: bool
    passed: bool
    reason: str = ""

    @property
    def flat_order(self) -> int | None:
        return None

    @property
    def rank(self) -> int | None:
        return 1 if self.passed else None


def term_rank_test(blocks: list[np.ndarray], y: np.ndarray, index, n_moments: int,
                   supports: list[np.ndarray], nvars: int, rank_tol: float = RANK_TOL,
                   min_gap: float = MIN_GAP,
                   equalities: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = ()
                   ) -> TermRankTest:
    """The :class:`TermRankTest` of the moments ``y``.

    Args:
      blocks: the basis exponents ``(s, n)`` of every principal block of every clique's moment
        matrix (``SparseMomentRelaxation.term_blocks``, flattened).
      y: (N,) moments; index: exponents → position in y (−1 when absent); n_moments: N.
      supports: the exponents of the objective and of every constraint polynomial.
      nvars: n. rank_tol, min_gap: as :func:`numerical_rank` and :func:`rank_test`.
      equalities: for each equality h, ``(γ (g, n), supp h (k, n), coefficients (k,))``, its
        relaxation's rows ``L_y(h x^γ) = 0``.
    """
    ones = [b for b in blocks if np.any(np.all(b == 0, axis=1))]
    ranks, gaps = [], []
    for b in ones:
        r, g, _ = numerical_rank(y[index(b[:, None, :] + b[None, :, :])], rank_tol)
        ranks.append(r)
        gaps.append(g)
    lin = np.zeros(nvars, bool)
    for b in ones:
        deg1 = b[b.sum(axis=1) == 1]
        lin[np.argmax(deg1, axis=1)] = True
    known = np.zeros(n_moments, bool)
    start = index(np.vstack([np.zeros((1, nvars), np.int64), np.eye(nvars, dtype=np.int64)]))
    known[start[start >= 0]] = True
    rows = [(index(g[:, None, :] + E[None, :, :]), index(E), np.asarray(h) != 0)
            for g, E, h in equalities]
    grew = True
    while grew:
        grew = False
        for b in ones:
            w = b[known[index(b)]]
            pairs = index(w[:, None, :] + w[None, :, :]).reshape(-1)
            new = pairs[~known[pairs]]
            if new.size:
                known[new] = True
                grew = True
        for idx, own, nz in rows:  # h(x*) = 0 once supp h ⊆ D; a row with one moment left
            if np.any(own < 0) or not np.all(known[own]) or np.any(idx < 0):
                continue
            left = ~known[idx]
            one_left = (left.sum(axis=1) == 1) & ~np.any(left & ~nz[None, :], axis=1)
            if np.any(one_left):
                known[idx[one_left][left[one_left]]] = True
                grew = True
    determined = all(np.all(idx >= 0) and np.all(known[idx])
                     for idx in (index(s) for s in supports if s.shape[0]))
    one = all(r == 1 and g >= min_gap for r, g in zip(ranks, gaps, strict=True))
    passed = bool(ones) and one and bool(lin.all()) and determined
    reason = ""
    if not ones:
        reason = "no moment block holds the monomial 1"
    elif not one:
        reason = (f"a block holding 1 is not rank one (ranks {sorted(set(ranks))}, smallest "
                  f"gap {min(gaps):.3g})")
    elif not lin.all():
        reason = (f"variables {list(np.nonzero(~lin)[0])} are in no block with 1 (odd under a "
                  "sign symmetry, or reduced away)")
    elif not determined:
        reason = ("the rank-one blocks do not determine every moment of the objective and "
                  "constraints")
    return TermRankTest(tuple(ranks), tuple(gaps), bool(lin.all()), bool(determined), passed,
                        reason)
