"""A lower bound of an unconstrained polynomial by an exact rational sum-of-squares certificate.

For ``f`` with no constraints the moment traces have no bound, so the Jansson–Chaykin–Keil
bound of :mod:`jaxcal.polyopt.safe_bound` needs a dual that is PSD with a margin beyond its
rounding errors, which the solver's dual at the optimum never has (its kernel holds the
minimisers' monomial vectors). Instead, for a ``γ`` slightly below the solver's value, this
module proves ``f − γ = m(x)ᵀ G m(x)`` with ``G ⪰ 0`` exactly, hence ``f(x) ≥ γ`` for every
real ``x`` (Peyrl & Parrilo, "Computing sum of squares decompositions with rational
coefficients", Theor. Comput. Sci. 409 (2008)):

1. the basis ``m`` is the set of monomials ``x^β`` with ``2β`` in the Newton polytope of
   ``f`` (Reznick, "Extremal PSD forms with few terms", Duke Math. J. 45 (1978): no Gram
   matrix of ``f − γ`` uses any other), less those whose diagonal entry would have to vanish
   (``x^{2β}`` absent from ``f`` and from every other product of the basis). The choice is a
   floating-point one (a linear programme per monomial); the certificate does not depend on
   it being exact, only its existence does;
2. the face: directions ``v`` with ``vᵀ G v = 0`` for *every* Gram matrix ``G`` of ``f − γ``
   leaves no positive definite one (chained Rosenbrock: the face polynomial ``(x₄ − x₃²)²``
   of its Newton polytope vanishes on the curve ``x₄ = x₃²`` to infinity, so ``v = e_{x₄} +
   e_{x₃²}`` is one: the certificate uses ``x₃² − x₄`` in place of both; then ``e_{x₁x₃}``,
   ``e_{x₂x₃}``). They are the kernel of the Gram
   matrix of largest ``λ_min`` (one SDP, Clarabel: ``max t`` s.t. ``G = H + tI``, ``H ⪰ 0``,
   ``Σ_{β_i+β_j=α} G_ij = c_α``), snapped to rationals of small denominator; the basis is
   restricted to their exact complement, ``G = W G' Wᵀ`` with ``W`` integer, and the step
   repeated (facial reduction: Borwein & Wolkowicz, "Facial reduction for a cone-convex
   programming problem", J. Austral. Math. Soc. 30 (1981); Permenter & Parrilo, "Partial
   facial reduction", Math. Program. 171 (2018)). Again only a choice: a wrong face makes
   the exact check fail, never pass;
3. the same SDP on the face gives a floating ``G̃'``; it is read exactly (every float is a
   rational) and moved onto the affine set ``⟨Wᵀ E_α W, G'⟩ = c_α`` by ``Δ = Aᵀλ``,
   ``(A Aᵀ) λ = c − A g̃`` solved by exact elimination (the projection of Peyrl & Parrilo);
4. the exact ``G'`` is shown PSD exactly: a rational LDLᵀ with positive pivots (small
   bases), or the rigorous eigenvalue bound :func:`safe_bound.eig_lower_bound` of its rounding
   to floats, the rounding counted in ``‖E‖`` (larger bases).

The bound is ``γ`` itself (a float), rigorous for ``f``'s float64 coefficients. ``γ`` is tried
at the solver's value less growing margins: the farther below the minimum, the larger the
margin ``λ_min(G)`` that absorbs the solver's inaccuracy and the projection's change.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
import scipy.sparse as sp

from jaxcal import _conic
from jaxcal.polyopt.safe_bound import eig_lower_bound

__all__ = ["ExactSOS", "exact_sos_bound", "face", "gram_exact", "newton_basis", "rational_psd"]

# Larger bases are not attempted: the exact elimination of the projection is cubic in the number
# of coefficients (up to N(N+1)/2) in rational arithmetic
MAX_BASIS = 24
MAX_COEFFICIENTS = 150  # distinct products of the basis (the rows of the exact elimination)
MAX_CANDIDATES = 3000  # monomials tested against the Newton polytope (one LP each)
EXACT_LDL_MAX = 40  # rational LDLᵀ up to this side, the rigorous eigenvalue bound above
# Clarabel settings of the Gram SDPs: tight, so that the forced kernel stands out (its
# eigenvalues fall to the solver's tolerance, the others do not) and snaps to rationals
GRAM_SOLVER = dict(tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, tol_ktratio=1e-10,
                   max_iter=300)


@dataclass(frozen=True)
class ExactSOS:
    """An exact SOS certificate ``f − bound = mᵀ G m``, ``G ⪰ 0`` (or why there is none).

    Attributes:
      bound: the certified lower bound ``γ`` on ``f`` over ℝⁿ (−inf when none was found).
      basis: (N, n) exponents of the basis monomials ``m``.
      margin: a rigorous lower bound on ``λ_min`` of the exact Gram matrix (> 0), or the
        smallest LDLᵀ pivot rounded down (exact path), nan when none.
      method: "ldl" (rational LDLᵀ) or "eig" (eigenvalue bound), "" when none.
      message: a sentence.
      W: (N, k) integers, the polynomials ``p = Wᵀ m`` of the certificate (None when none).
      gram: the exact ``k × k`` Gram matrix ``G'`` (Fractions), ``f − bound = pᵀ G' p``.
    """

    bound: float
    basis: np.ndarray
    margin: float
    method: str
    message: str
    W: np.ndarray | None = None
    gram: list | None = None


def _in_hull(points: np.ndarray, target: np.ndarray) -> bool:
    from scipy.optimize import linprog

    k = points.shape[0]
    lp = linprog(np.zeros(k), A_eq=np.vstack([points.T, np.ones((1, k))]),
                 b_eq=np.append(target, 1.0), bounds=(0, None), method="highs")
    return lp.status == 0


def newton_basis(exponents: np.ndarray) -> np.ndarray:
    """(N, n) exponents ``β`` with ``2β ∈ conv(supp f)`` (the half Newton polytope, Reznick
    1978), less the monomials whose Gram diagonal is forced to zero; sorted by degree.

    ``exponents``: (K, n) the support of ``f`` (the constant monomial is added: ``f − γ``).
    """
    E = np.asarray(exponents, np.int64)
    n = E.shape[1]
    supp = np.unique(np.vstack([E, np.zeros((1, n), np.int64)]), axis=0)
    half = int(supp.sum(axis=1).max()) // 2
    top = supp.max(axis=0) // 2
    cand = [np.array(b, np.int64) for d in range(half + 1)
            for b in _degree(n, d) if np.all(np.array(b) <= top)]
    if len(cand) > MAX_CANDIDATES:
        return np.zeros((len(cand), n), np.int64)  # too many to test: the caller refuses it
    pts = supp.astype(np.float64)
    basis = [b for b in cand if _in_hull(pts, 2.0 * b)]
    keys = {tuple(r) for r in supp}
    while True:  # x^{2β} in no product but its own square: G_ββ = 0, β leaves
        B = np.array(basis).reshape(-1, n)
        pair = {}
        for i, j in itertools.combinations(range(len(basis)), 2):
            pair[tuple(B[i] + B[j])] = True
        keep = [b for b in basis if tuple(2 * b) in keys or tuple(2 * b) in pair]
        if len(keep) == len(basis):
            break
        basis = keep
    return np.array(basis, np.int64).reshape(-1, n)


def _degree(n: int, d: int):
    for c in itertools.combinations_with_replacement(range(n), d):
        e = [0] * n
        for i in c:
            e[i] += 1
        yield tuple(e)


def _gram_structure(basis: np.ndarray):
    """({α: [(i, j), ...] with i ≤ j and β_i + β_j = α}, N)."""
    N = basis.shape[0]
    groups: dict[tuple, list[tuple[int, int]]] = {}
    for j in range(N):
        for i in range(j + 1):
            groups.setdefault(tuple(basis[i] + basis[j]), []).append((i, j))
    return groups, N


def _constraints(groups: dict, W: np.ndarray) -> tuple[list, np.ndarray, tuple]:
    """(the α's, (m, p) integer matrix): ``⟨W^T E_α W, G'⟩`` as a row over the upper triangle of
    the ``k × k`` matrix ``G'`` in svec order without the √2 (off-diagonals counted twice);
    ``E_α`` the 0/1 pattern of the basis products equal to ``x^α``. ``W`` (N, k) integers."""
    k = W.shape[1]
    jj, ii = np.triu_indices(k)[1], np.triu_indices(k)[0]
    order = np.lexsort((ii, jj))  # Clarabel's svec: by columns
    ii, jj = ii[order], jj[order]
    alphas, rows = [], []
    for alpha, pairs in groups.items():
        M = np.zeros((k, k))
        for i, j in pairs:
            o = np.outer(W[i], W[j])
            M += o if i == j else o + o.T
        alphas.append(alpha)
        rows.append(np.where(ii == jj, 1.0, 2.0) * M[ii, jj])
    return alphas, np.array(rows).reshape(len(alphas), ii.size), (ii, jj)


def _float_gram(coef: dict, alphas: list, Acon: np.ndarray, idx: tuple, k: int,
                t_max: float, solver_options: dict | None) -> tuple[np.ndarray, float] | None:
    """The ``k × k`` Gram matrix ``G'`` (``G = W G' Wᵀ``) of ``Σ c_α x^α`` with the largest
    ``λ_min`` (≤ ``t_max``), by Clarabel: ``G' = H + tI``, ``H ⪰ 0``; and that ``t``."""
    ii, jj = idx
    nh = ii.size
    diag = (ii == jj).astype(np.float64)
    b0 = np.array([float(coef.get(a, Fraction(0))) for a in alphas])
    eq = sp.hstack([sp.csr_matrix(Acon), sp.csr_matrix((Acon @ diag)[:, None])])
    psd = sp.hstack([sp.diags(-np.where(ii == jj, 1.0, np.sqrt(2.0))), sp.csr_matrix((nh, 1))])
    tt = sp.csr_matrix(([1.0], ([0], [nh])), shape=(1, nh + 1))
    A = sp.vstack([eq, psd, tt]).tocsc()
    b = np.concatenate([b0, np.zeros(nh), [t_max]])
    q = np.zeros(nh + 1)
    q[-1] = -1.0
    s = _conic.settings({**GRAM_SOLVER, **(solver_options or {})}, psd_sides=[k])
    sol = _conic.run(_conic.make_solver(q, A, b, _conic.cones(
        [("zero", len(alphas)), ("psd", k), ("nonneg", 1)]), s))
    if not sol.solved or not np.all(np.isfinite(sol.x)):
        return None
    G = np.zeros((k, k))
    G[ii, jj] = sol.x[:nh]
    G[jj, ii] = sol.x[:nh]
    return G + sol.x[-1] * np.eye(k), float(sol.x[-1])


def _rref(M: list[list[Fraction]]) -> tuple[list[list[Fraction]], list[int]]:
    """Reduced row echelon form (exact) and the pivot columns."""
    R = [row[:] for row in M]
    piv, r = [], 0
    ncol = len(R[0]) if R else 0
    for c in range(ncol):
        p = next((i for i in range(r, len(R)) if R[i][c] != 0), None)
        if p is None:
            continue
        R[r], R[p] = R[p], R[r]
        inv = 1 / R[r][c]
        R[r] = [v * inv for v in R[r]]
        for i in range(len(R)):
            if i != r and R[i][c] != 0:
                f = R[i][c]
                R[i] = [a - f * b for a, b in zip(R[i], R[r], strict=True)]
        piv.append(c)
        r += 1
        if r == len(R):
            break
    return R[:r], piv


def _snap_kernel(U: np.ndarray, tol: float = 1e-2) -> list[list[Fraction]] | None:
    """Rational vectors spanning the float subspace ``span U`` ((k, r), orthonormal columns):
    its reduced row echelon form, entries rounded to fractions of denominator ≤ 100 (None
    when an entry is not that close to one). A choice of face only: the certificate is checked
    exactly whatever it is."""
    k, r = U.shape
    T = U.T.copy()
    cols = []
    for row in range(r):  # float RREF with partial pivoting over the columns
        c = int(np.argmax(np.abs(T[row:, :]).max(axis=0) * ~np.isin(np.arange(k), cols)))
        p = row + int(np.argmax(np.abs(T[row:, c])))
        T[[row, p]] = T[[p, row]]
        T[row] /= T[row, c]
        for i in range(r):
            if i != row:
                T[i] -= T[i, c] * T[row]
        cols.append(c)
    out = []
    for row in T:
        snapped = [Fraction(float(v)).limit_denominator(100) for v in row]
        if max(abs(float(a) - v) for a, v in zip(snapped, row, strict=True)) > tol:
            return None
        out.append(snapped)
    return out


def _complement(K: list[list[Fraction]], k: int) -> np.ndarray:
    """(k, k − rank) integer matrix whose columns span ``{u : K u = 0}`` exactly."""
    R, piv = _rref(K)
    free = [c for c in range(k) if c not in piv]
    cols = []
    for f in free:
        v = [Fraction(0)] * k
        v[f] = Fraction(1)
        for row, c in zip(R, piv, strict=True):
            v[c] = -row[f]
        den = 1
        for a in v:
            den = den * a.denominator // np.gcd(den, a.denominator)
        cols.append([int(a * den) for a in v])
    return np.array(cols, np.int64).T.reshape(k, len(free))


def gram_exact(coef: dict, alphas: list, Acon: np.ndarray, idx: tuple,
               G: np.ndarray) -> list[list[Fraction]] | None:
    """An exact Gram matrix ``G'`` of ``Σ c_α x^α`` (``⟨W^T E_α W, G'⟩ = c_α`` for every α)
    near the float ``G``: ``G`` read exactly, plus the correction of least norm in the rows'
    span found by exact elimination (Peyrl & Parrilo 2008); None when the system has no
    exact solution (the face ``W`` holds no Gram matrix of the polynomial)."""
    ii, jj = idx
    k = G.shape[0]
    g = [Fraction(float(G[i, j])) for i, j in zip(ii, jj, strict=True)]
    A = [[Fraction(int(v)) for v in row] for row in Acon]
    if not np.array_equal(Acon, np.round(Acon)):
        return None
    rho = [coef.get(a, Fraction(0)) - sum((x * y for x, y in zip(row, g, strict=True) if x),
                                          Fraction(0)) for a, row in zip(alphas, A, strict=True)]
    # Δ = Aᵀλ with (A Aᵀ) λ = ρ: eliminate on [A Aᵀ | ρ] (A Aᵀ in exact integers)
    Ai = np.array([[int(v) for v in row] for row in Acon], dtype=object)  # Python integers
    AAt = [[Fraction(v) for v in row] for row in Ai @ Ai.T]
    R, piv = _rref([row + [rv] for row, rv in zip(AAt, rho, strict=True)])
    if len(A) in piv:
        return None  # inconsistent
    lam = [Fraction(0)] * len(A)
    for row, c in zip(R, piv, strict=True):
        lam[c] = row[-1]
    delta = [sum((A[a][p] * lam[a] for a in range(len(A)) if A[a][p] and lam[a]), Fraction(0))
             for p in range(len(g))]
    Q = [[Fraction(0)] * k for _ in range(k)]
    for (i, j), v, dv in zip(zip(ii, jj, strict=True), g, delta, strict=True):
        Q[i][j] = Q[j][i] = v + dv
    return Q


def rational_psd(Q: list[list[Fraction]]) -> tuple[bool, float, str]:
    """Whether the rational symmetric ``Q`` is positive definite: (yes, margin, method).

    Up to :data:`EXACT_LDL_MAX` rows an exact LDLᵀ (all pivots > 0; margin = the smallest
    pivot, rounded down); above, :func:`safe_bound.eig_lower_bound` of ``fl(Q)`` with
    ``‖Q − fl(Q)‖_F ≤ u ‖fl(Q)‖_F`` (margin = that bound on ``λ_min``)."""
    N = len(Q)
    if N <= EXACT_LDL_MAX:
        M = [row[:] for row in Q]
        pivots = []
        for k in range(N):
            p = M[k][k]
            if p <= 0:
                return False, float(p), "ldl"
            pivots.append(p)
            for i in range(k + 1, N):
                if M[i][k] == 0:
                    continue
                f = M[i][k] / p
                for j in range(k + 1, i + 1):
                    M[i][j] -= f * M[k][j]
                    M[j][i] = M[i][j]
        low = min(pivots, default=Fraction(1))
        v = float(low)
        return True, (float(np.nextafter(v, -np.inf)) if Fraction(v) > low else v), "ldl"
    F = np.array([[float(v) for v in row] for row in Q])
    e = float(np.nextafter(np.sqrt(np.sum(F * F)) * 2.0**-53 * (1 + 1e-10), np.inf))
    lam = eig_lower_bound(F, e)
    return bool(lam > 0), lam, "eig"


def _coef(f_coef: dict, zero: tuple, gamma: float) -> dict:
    coef = dict(f_coef)
    coef[zero] = coef.get(zero, Fraction(0)) - Fraction(float(gamma))
    return coef


def face(groups: dict, coef: dict, t_max: float,
         solver_options: dict | None = None) -> tuple[np.ndarray | None, str]:
    """(W, "") with ``G = W G' Wᵀ`` the face of the Gram matrices of ``Σ c_α x^α`` (``W`` (N, k)
    integers), or (None, why). Each round solves the max-``λ_min`` SDP on the current face and
    removes the directions with eigenvalue ≤ 1e-8 of the largest (snapped to rationals,
    :func:`_snap_kernel`), until none is left (see :func:`exact_sos_bound`)."""
    N = len({i for pairs in groups.values() for p in pairs for i in p})
    W = np.eye(N, dtype=np.int64)
    for _ in range(N):
        alphas, Acon, idx = _constraints(groups, W)
        out = _float_gram(coef, alphas, Acon, idx, W.shape[1], t_max, solver_options)
        if out is None:
            return None, "the Gram SDP of the facial reduction failed"
        lam, V = np.linalg.eigh(out[0])
        small = lam <= 1e-8 * max(1.0, lam[-1])
        if not np.any(small):
            return W, ""
        K = _snap_kernel(V[:, small])
        if K is None or int(np.count_nonzero(small)) >= W.shape[1]:
            return None, "the forced kernel of the Gram matrices has no small rational basis"
        W = W @ _complement(K, W.shape[1])
        if np.abs(W).max() > 2**20:
            return None, "the facial reduction's basis grew too large"
    return W, ""


def exact_sos_bound(exponents: np.ndarray, coefficients: np.ndarray, gammas: list[float],
                    reduce_gamma: float | None = None,
                    solver_options: dict | None = None) -> ExactSOS:
    """The first ``γ`` of ``gammas`` with an exact SOS certificate of ``f − γ`` (module doc).

    ``exponents`` (K, n), ``coefficients`` (K,): ``f`` (float64; read exactly). ``gammas``:
    candidates in the order to try (a certificate for ``γ`` proves ``f ≥ γ`` on ℝⁿ).
    ``reduce_gamma``: the ``γ`` (well below the minimum) at which the face is found: the
    directions that every Gram matrix of ``f − γ`` annihilates (``v`` with ``vᵀ G v = 0``
    forced, e.g. from a zero at infinity of the face polynomial of ``f``'s Newton polytope:
    chained Rosenbrock's ``(x₄ − x₃²)²``) are the kernel of the max-``λ_min`` solution; they
    are snapped to rationals and the basis restricted to their exact complement, ``G = W G'
    Wᵀ`` (facial reduction: Borwein & Wolkowicz 1981; Permenter & Parrilo, "Partial facial
    reduction", Math. Program. 171 (2018)). Default: ``min(gammas)`` less 1e-3 of the
    largest coefficient.
    """
    E = np.asarray(exponents, np.int64)
    c = np.asarray(coefficients, np.float64)
    none = lambda why, B=np.zeros((0, E.shape[1]), np.int64): ExactSOS(  # noqa: E731
        -np.inf, B, np.nan, "", "no exact SOS certificate: " + why)
    if E.shape[0] == 0 or not np.all(np.isfinite(c)) or not gammas:
        return none("no finite objective or no γ")
    if int(E.sum(axis=1).max()) % 2:
        return none("odd degree")
    basis = newton_basis(E[c != 0])
    N = basis.shape[0]
    if N == 0 or N > MAX_BASIS:
        return none(f"basis of {N} monomials", basis)
    groups, _ = _gram_structure(basis)
    if len(groups) > MAX_COEFFICIENTS:
        return none(f"{len(groups)} coefficients: too many for exact elimination", basis)
    f_coef: dict[tuple, Fraction] = {}
    for e, v in zip(E, c, strict=True):
        if v != 0:
            key = tuple(int(a) for a in e)
            f_coef[key] = f_coef.get(key, Fraction(0)) + Fraction(float(v))
    if any(a not in groups for a in f_coef):
        return none("a term of f lies outside the products of the basis", basis)
    zero = tuple([0] * E.shape[1])
    c_max = max(1.0, float(np.max(np.abs(c))))
    g_red = reduce_gamma if reduce_gamma is not None else min(gammas) - 1e-3 * c_max
    W, why = face(groups, _coef(f_coef, zero, g_red), c_max, solver_options)
    if W is None:
        return none(why, basis)
    alphas, Acon, idx = _constraints(groups, W)
    k = W.shape[1]
    why = "no γ tried"
    for gamma in gammas:
        coef = _coef(f_coef, zero, gamma)
        out = _float_gram(coef, alphas, Acon, idx, k, c_max, solver_options)
        if out is None:
            why = f"the Gram SDP failed at γ = {gamma:.17g}"
            continue
        Q = gram_exact(coef, alphas, Acon, idx, out[0])
        if Q is None:
            return none("the reduced face holds no exact Gram matrix", basis)
        ok, margin, method = rational_psd(Q)
        if ok:
            return ExactSOS(float(gamma), basis, margin, method, W=W, gram=Q, message=
                            f"exact SOS certificate (Peyrl & Parrilo 2008): f − γ = pᵀG'p, "
                            f"p = Wᵀm, {N} monomials m in half the Newton polytope, {k} "
                            f"polynomials p after facial reduction, G' ⪰ 0 by "
                            + ("a rational LDLᵀ (smallest pivot " if method == "ldl"
                               else "the eigenvalue bound (λ_min ≥ ") + f"{margin:.2e})")
        why = (f"the exact Gram matrix is not PSD at γ = {gamma:.17g} ({method}: "
               f"{margin:.2e})")
    return none(why, basis)
