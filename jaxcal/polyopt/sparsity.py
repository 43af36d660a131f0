"""Correlative and term sparsity of the moment relaxation (host-side NumPy).

**Correlative sparsity** (Waki, Kim, Kojima & Muramatsu, "Sums of squares and semidefinite
program relaxations for polynomial optimization problems with structured sparsity", SIAM J.
Optim. 17 (2006); Lasserre, "Convergent SDP-relaxations in polynomial optimization with
sparsity", SIAM J. Optim. 17 (2006)). The *correlation graph* has one vertex per variable and
an edge ``i — j`` when ``x_i`` and ``x_j`` appear in one monomial of the objective or in one
constraint. A chordal extension of it (here: greedy minimum-degree elimination) has maximal
cliques ``I_1 … I_p``, ordered so that the running intersection property holds. The sparse
relaxation of order δ has one moment matrix per clique, on the monomials of degree ≤ δ in the
clique's variables, every localising matrix in one clique that holds all of its constraint's
variables, and every equality ``L_y(h x^γ) = 0`` for the ``x^γ`` of each clique holding ``h``'s
variables. Moments shared by two cliques (monomials in their common variables) are the same
unknown ``y_α``, which ties the cliques together. The bound is at most the dense one (a
relaxation of it) and often equal; the SDP has blocks of side ``C(|I_k|+δ, δ)`` instead of
``C(n+δ, δ)``.

Certificate: the flat-extension rank test of ``certificate`` runs on each clique's moment
matrices (:class:`SparseRankTest`); when each clique is flat, each clique's atoms are
extracted (Henrion & Lasserre 2005) and joined on the cliques' overlaps, in the running
intersection order (Lasserre 2006, Theorem 3.7: flat cliques whose overlaps determine the
atoms give the global minimisers). Where that fails, only the bound (and ``bound_attained``
from the points read from the moments) is reported.

**Term sparsity** (Wang, Magron & Lasserre, "TSSOS: a moment-SOS hierarchy that exploits term
sparsity", SIAM J. Optim. 31 (2021); "Chordal-TSSOS", 2021). Inside each clique (and each
symmetry block), the *term-sparsity graph* on the basis monomials ``β`` of a moment or
localising matrix has an edge ``β_i — β_j`` when ``β_i + β_j + supp(g)`` meets the support
set ``𝒜`` (the supports of the problem's polynomials, the squares ``2β``, and always ``1``
and every ``x_i``, so that each first moment ``y_{e_i}`` lies in a block with 1). The matrix
is replaced by its principal blocks on the maximal cliques of a chordal extension of that
graph (``term_extension="chordal"``, minimum-degree) or on its connected components
(``"block"``, TSSOS's block closure); ``term_steps`` iterations enlarge ``𝒜`` by the
supports of the blocks. A valid, weaker relaxation. One step can be much weaker than the
correlative relaxation (on the 14-variable hand-eye program of ``jaxcal.handeye.formulations``
it is; two steps are exact there): pass ``sparsity={"kind": "term", "term_steps": 2}``.

Its blocks hold no whole moment matrix, so there is no flat-extension test. The certificate
(``solve.finish``): the first moments ``x* = (y_{e_i})`` (one unknown per variable, shared by
the cliques, so no join is needed: Lasserre 2006), polished, feasible and attaining the
verified bound within the optimality tolerance prove the global minimum and one global
minimiser (``certificate="bound_attained"``); when also the moment blocks holding 1 are rank
one, hold every ``x_i`` and their products determine every moment of the problem's supports
(:class:`~jaxcal.polyopt.certificate.TermRankTest`), the relaxation's moments are those of
the Dirac measure at x* and x* is the only global minimiser (``"term_rank_one"``).

:func:`build_relaxation` picks the relaxation: ``sparsity="none"`` (dense), ``"correlative"``,
``"term"`` (term sparsity inside the correlative cliques) or ``"auto"`` (correlative when its
PSD blocks hold less than ``AUTO_RATIO`` of the dense moment matrix's svec entries, else
dense; term sparsity is never chosen automatically because it may lower the bound). Every
sparse relaxation assembles the same :class:`~jaxcal.polyopt.relaxation.Conic` (Clarabel form,
same cones) as the dense one, with sign-symmetry reduction applied on top.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from math import comb
from typing import Any

import numpy as np

from jaxcal._errors import InputError
from jaxcal.polyopt._monomials import (
    MonomialIndex,
    monomial_basis,
    sign_block_guess,
    sign_symmetries,
    symmetry_class,
)
from jaxcal.polyopt.certificate import (
    Extraction,
    RankTest,
    TermRankTest,
    extract,
    rank_test,
    term_rank_test,
)
from jaxcal.polyopt.problem import Problem
from jaxcal.polyopt.relaxation import (
    MomentRelaxation,
    _Block,
    _coprime_leading_monomials,
    check_order,
    coefficient_slots,
)

__all__ = [
    "AUTO_RATIO",
    "SPARSITY",
    "SparseMomentRelaxation",
    "SparseRankTest",
    "build_relaxation",
    "check_sparsity",
    "chordal_extension",
    "correlation_graph",
    "correlative_cliques",
    "maximal_cliques",
]

SPARSITY = ("auto", "none", "correlative", "term")
# "auto" uses the correlative relaxation when its PSD blocks hold less than this fraction of
# the dense moment matrix's svec entries.
AUTO_RATIO = 0.5
JOIN_TOL = 1e-3  # atoms of two cliques agree on their overlap (relative to 1 + |x|)
MAX_JOINED = 256  # more candidate combinations than this: the join is abandoned


# ------------------------------------------------------------------------------ graphs
def correlation_graph(problem: Problem) -> np.ndarray:
    """(n, n) boolean adjacency of the correlation graph (Waki et al. 2006), no diagonal.

    ``i — j`` when ``x_i x_j`` divides a monomial of the objective, or both variables appear
    in one constraint (inequality, equality, or any entry of one matrix inequality).
    """
    n = problem.nvars
    adj = np.zeros((n, n), bool)
    for e in problem.objective.exponents:
        v = np.nonzero(e)[0]
        adj[np.ix_(v, v)] = True
    for v in _constraint_variables(problem):
        adj[np.ix_(v, v)] = True
    np.fill_diagonal(adj, False)
    return adj


def chordal_extension(adj: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """Chordal extension by greedy minimum-degree elimination.

    Eliminating a vertex joins its remaining neighbours pairwise (fill-in); the elimination
    order is then a perfect elimination ordering of the filled graph.

    Returns:
      (filled adjacency (n, n) bool, elimination order).
    """
    adj = np.array(adj, bool)
    n = adj.shape[0]
    nbrs = [set(np.nonzero(adj[i])[0].tolist()) - {i} for i in range(n)]
    remaining = set(range(n))
    order: list[int] = []
    while remaining:
        v = min(remaining, key=lambda i: (len(nbrs[i] & remaining), i))
        near = sorted(nbrs[v] & remaining)
        for a in near:
            for b in near:
                if a != b:
                    nbrs[a].add(b)
        order.append(v)
        remaining.remove(v)
    filled = np.zeros((n, n), bool)
    for i in range(n):
        filled[i, list(nbrs[i])] = True
    return filled, order


def maximal_cliques(filled: np.ndarray, order: list[int]) -> list[np.ndarray]:
    """Maximal cliques of a chordal graph from a perfect elimination ordering.

    Each vertex and its neighbours eliminated after it form a clique; the maximal ones are all
    the maximal cliques. They are returned (sorted variable indices) in reverse elimination
    order of their first vertex, which satisfies the running intersection property: each
    clique's intersection with the union of the previous ones lies in one of them.
    """
    pos = {v: k for k, v in enumerate(order)}
    cands = []
    for v in order:
        later = [u for u in np.nonzero(filled[v])[0] if pos[u] > pos[v]]
        cands.append((pos[v], frozenset([v, *later])))
    cands.sort(key=lambda c: -len(c[1]))
    keep: list[tuple[int, frozenset]] = []
    for p, c in cands:
        if not any(c <= k for _, k in keep):
            keep.append((p, c))
    keep.sort(key=lambda c: -c[0])
    return [np.array(sorted(c), np.int64) for _, c in keep]


def correlative_cliques(problem: Problem) -> list[np.ndarray]:
    """Maximal cliques of the chordal extension of the correlation graph (RIP order)."""
    filled, order = chordal_extension(correlation_graph(problem))
    return maximal_cliques(filled, order)


def _constraint_variables(problem: Problem) -> list[np.ndarray]:
    """Variables of each constraint: inequalities, equalities, matrix inequalities."""
    out = []
    for g in (*problem.inequalities, *problem.equalities):
        out.append(np.nonzero(g.exponents.sum(axis=0))[0])
    for G in problem.matrix_inequalities:
        tot = sum(q.exponents.sum(axis=0) for row in G.entries for q in row)
        out.append(np.nonzero(np.atleast_1d(tot))[0])
    return out


def _svec_cost(sides: list[int]) -> int:
    return sum(s * (s + 1) // 2 for s in sides)


# ------------------------------------------------------------------------------ factory
def check_sparsity(sparsity: Any) -> tuple[str, dict[str, Any]]:
    """``(kind, term options)`` of a ``sparsity`` argument (see :func:`build_relaxation`).

    Raises:
      jaxcal.InputError: an unknown kind, or a mapping other than ``{"kind": "term",
        "term_steps": k, "term_extension": ...}``.
    """
    opts: dict[str, Any] = {}
    if isinstance(sparsity, Mapping):
        opts = dict(sparsity)
        sparsity = opts.pop("kind", None)
        bad = set(opts) - {"term_steps", "term_extension"}
        if bad or sparsity != "term":
            raise InputError(f"sparsity: a mapping needs kind 'term' and only the keys "
                             f"term_steps, term_extension; got {dict(sparsity=sparsity, **opts)}")
    if not isinstance(sparsity, str) or sparsity not in SPARSITY:
        raise InputError(f"sparsity: expected one of {', '.join(map(repr, SPARSITY))}, got "
                         f"{sparsity!r}")
    return sparsity, opts


def build_relaxation(problem: Problem, order: int | None = None, sign_symmetry: Any = None,
                     sparsity: str = "none", reduce_equalities: bool = True,
                     **term_options: Any) -> MomentRelaxation:
    """The moment relaxation of ``problem``, dense or sparse (module docstring).

    Args:
      problem, order, sign_symmetry, reduce_equalities: as :class:`MomentRelaxation`.
      sparsity: "none", "correlative", "term" or "auto"; or a mapping ``{"kind": "term",
        "term_steps": k, "term_extension": "chordal" | "block"}`` (what ``solve`` passes on).
      term_options: ``term_extension``, ``term_steps`` of :class:`SparseMomentRelaxation`.

    Returns:
      a :class:`MomentRelaxation` (dense) or a :class:`SparseMomentRelaxation`.
    """
    sparsity, opts = check_sparsity(sparsity)
    term_options = {**term_options, **opts}
    order = check_order(problem, order)
    if sparsity == "none":
        return MomentRelaxation(problem, order, sign_symmetry, reduce_equalities)
    cliques = correlative_cliques(problem)
    if sparsity == "auto":
        n = problem.nvars
        dense = _svec_cost([comb(n + order, order)])
        sparse = _svec_cost([comb(len(c) + order, order) for c in cliques])
        if len(cliques) <= 1 or sparse > AUTO_RATIO * dense:
            return MomentRelaxation(problem, order, sign_symmetry, reduce_equalities)
        sparsity = "correlative"
    return SparseMomentRelaxation(problem, order, sign_symmetry, reduce_equalities,
                                  cliques=cliques, term=sparsity == "term", **term_options)


# ------------------------------------------------------------------------------ certificate
@dataclass(frozen=True)
class SparseRankTest:
    """The flat-extension rank test of each clique (:class:`~jaxcal.polyopt.RankTest` each).

    Attributes:
      cliques: one :class:`RankTest` per clique (in the relaxation's clique order). Term
        sparsity has no flat-extension test: its ``rank_test`` is a
        :class:`~jaxcal.polyopt.certificate.TermRankTest` instead.
      d: the constraint half-degree of the flatness condition.
      reason: why no test was run ("" when it was).
    """

    cliques: tuple[RankTest, ...]
    d: int
    reason: str = ""
    eigenvalues: dict = field(default_factory=dict, repr=False)

    @property
    def passed(self) -> bool:
        return bool(self.cliques) and all(r.passed for r in self.cliques)

    @property
    def flat_order(self) -> int | None:
        return max(r.flat_order for r in self.cliques) if self.passed else None

    @property
    def rank(self) -> tuple[int, ...] | None:
        return tuple(r.rank for r in self.cliques) if self.passed else None

    @property
    def ranks(self) -> dict[int, tuple[int, ...]]:
        """Rank of M_t of each clique, by t."""
        ts = self.cliques[0].ranks if self.cliques else {}
        return {t: tuple(r.ranks[t] for r in self.cliques) for t in ts}

    @property
    def gaps(self) -> dict[int, float]:
        """Smallest eigenvalue gap over the cliques, by t."""
        ts = self.cliques[0].gaps if self.cliques else {}
        return {t: min(r.gaps[t] for r in self.cliques) for t in ts}


class _CliqueView:
    """One clique's moments as a dense relaxation in its own variables (for ``certificate``)."""

    def __init__(self, k: int, order: int):
        self.nvars, self.order = k, order
        self.moments = monomial_basis(k, 2 * order)
        self.index = MonomialIndex(self.moments)
        self.basis = self.moments[: comb(k + order, k)]

    def moment_matrix(self, y: np.ndarray, t: int | None = None) -> np.ndarray:
        t = self.order if t is None else t
        v = self.basis[: comb(self.nvars + t, self.nvars)]
        return y[self.index(v[:, None, :] + v[None, :, :])]


def _embed(local: np.ndarray, clique: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((local.shape[0], n), np.int64)
    out[:, clique] = local
    return out


def _graded_sort(exps: np.ndarray) -> np.ndarray:
    """Distinct rows in graded order, lexicographically decreasing within a degree (as
    ``monomial_basis``)."""
    u = np.unique(exps, axis=0)
    n = u.shape[1]
    keys = tuple(-u[:, i] for i in range(n - 1, -1, -1)) + (u.sum(axis=1),)
    return u[np.lexsort(keys)]


# ------------------------------------------------------------------------------ relaxation
class SparseMomentRelaxation(MomentRelaxation):
    """Order-δ moment relaxation with correlative (and optionally term) sparsity.

    Same interface as :class:`MomentRelaxation` (``assemble``, ``assemble_jax``, ``cones``,
    ``moment_vector``, ``size``, ``moments``, ``free``), plus the per-clique certificate
    (:meth:`rank_test`, :meth:`extract`, :meth:`guesses`).

    Args:
      problem, order, sign_symmetry, reduce_equalities: as :class:`MomentRelaxation`
        (equalities reduce a clique's basis when all their variables lie in that clique).
      cliques: variable index groups whose union is all variables, in running-intersection
        order; None for :func:`correlative_cliques`. Every objective monomial and every
        constraint must have its variables inside one clique.
      term: apply term sparsity inside the cliques.
      term_extension: "chordal" (maximal cliques of a minimum-degree chordal extension of the
        term-sparsity graph) or "block" (its connected components).
      term_steps: support-extension iterations (≥ 1).

    Attributes (besides the dense ones):
      cliques: list of (k_c,) variable indices.
      term_blocks: for each clique, the basis exponents ``(s, n)`` of every principal block
        of its moment matrix (term sparsity; empty lists otherwise).
      equality_rows: for each equality h, ``(γ (g, n), supp h (k, n), slots (k,))``: its
        rows ``L_y(h x^γ) = 0`` and the coefficient slots of its monomials.
      clique_moments: for each clique, the positions in ``moments`` of its moments of degree
        ≤ 2δ (in ``monomial_basis(k_c, 2δ)`` order).
      sparsity: "correlative" or "term".
    """

    is_sparse = True

    def __init__(self, problem: Problem, order: int | None = None, sign_symmetry: Any = None,
                 reduce_equalities: bool = True, cliques: Any = None, term: bool = False,
                 term_extension: str = "chordal", term_steps: int = 1):
        n = problem.nvars
        order = check_order(problem, order)
        if term_extension not in ("chordal", "block"):
            raise InputError(f"term_extension: expected 'chordal' or 'block', got "
                             f"{term_extension!r}")
        if not isinstance(term_steps, (int, np.integer)) or term_steps < 1:
            raise InputError(f"term_steps: expected a positive integer, got {term_steps!r}")
        cliques = correlative_cliques(problem) if cliques is None else \
            [np.unique(np.asarray(c, np.int64)) for c in cliques]
        covered = np.zeros(n, bool)
        for c in cliques:
            if c.size == 0 or c.min() < 0 or c.max() >= n:
                raise InputError(f"cliques: a clique names variables outside [0, {n})")
            covered[c] = True
        if not covered.all():
            raise InputError(f"cliques: variables {list(np.nonzero(~covered)[0])} are in no "
                             "clique")
        self.cliques = cliques
        self.sparsity = "term" if term else "correlative"
        self.problem_supports = [s.copy() for s in problem.supports()]
        self.nvars, self.order = n, order
        self.sym = sign_symmetries(self.problem_supports, n, sign_symmetry)

        # moments: every monomial of degree ≤ 2δ in one clique's variables
        local = [monomial_basis(len(c), 2 * order) for c in cliques]
        self.moments = _graded_sort(np.concatenate([_embed(m, c, n)
                                                    for m, c in zip(local, cliques,
                                                                    strict=True)]))
        self.index = MonomialIndex(self.moments)
        self.clique_moments = [self.index(_embed(m, c, n))
                               for m, c in zip(local, cliques, strict=True)]
        self.basis = self.moments[self.moments.sum(axis=1) <= order]

        self.n_slots, obj, ineq, eq, mats, const = coefficient_slots(problem,
                                                                     self.problem_supports)
        cvars = _constraint_variables(problem)
        n_in, n_eq = len(problem.inequalities), len(problem.equalities)
        ineq_vars, eq_vars = cvars[:n_in], cvars[n_in:n_in + n_eq]
        mat_vars = cvars[n_in + n_eq:]
        sets = [set(c.tolist()) for c in cliques]

        def holders(v: np.ndarray) -> list[int]:
            return [k for k, s in enumerate(sets) if set(v.tolist()) <= s]

        self.leading = _coprime_leading_monomials(problem) if reduce_equalities else None
        self._eq_vars, self._holders = eq_vars, holders
        specs = [(self._basis(k, order), {(0, 0): const}, 1, const[0])
                 for k in range(len(cliques))]
        for j, (e, g) in enumerate(zip(ineq, problem.inequalities, strict=True)):
            k = self._home(ineq_vars[j], f"inequalities[{j}]")
            specs.append((self._basis(k, order - (-(-g.degree // 2))), {(0, 0): e}, 1, e[0]))
        for j, (ent, G) in enumerate(zip(mats, problem.matrix_inequalities, strict=True)):
            k = self._home(mat_vars[j], f"matrix_inequalities[{j}]")
            specs.append((self._basis(k, order - (-(-G.degree // 2))), ent, G.size, None))

        splits = [None] * len(specs)
        self.term_blocks: list[list[np.ndarray]] = [[] for _ in cliques]
        if term:
            splits = self._term_splits(specs, term_extension, int(term_steps))
            for k in range(len(cliques)):  # the moment matrices' blocks, for the rank test
                splits[k] = _recording(splits[k], self.term_blocks[k])
        blocks: list[_Block] = []
        for (v, ent, m, _), sp_ in zip(specs, splits, strict=True):
            blocks += self._psd_blocks(v, ent, m, sp_)
        self.equality_rows: list[tuple[np.ndarray, np.ndarray]] = []
        blocks += [self._equality_block(j, E, o, h)
                   for j, ((E, o), h) in enumerate(zip(eq, problem.equalities, strict=True))]
        order_kind = {"zero": 0, "nonneg": 1, "psd": 2}
        blocks.sort(key=lambda b: order_kind[b.kind])

        E, o = obj
        obj_mom = self.index(E)
        if np.any(obj_mom < 0):
            raise InputError("objective: a monomial couples variables that share no clique")
        # unknowns: the moments the rows or the objective use, not odd under a symmetry
        used = np.zeros(len(self.moments), bool)
        used[obj_mom] = True
        for b in blocks:
            used[b.mom[b.mom >= 0]] = True
        mclass = symmetry_class(self.moments, self.sym)
        self.free = np.nonzero(used & (mclass == 0) & (np.arange(len(self.moments)) > 0))[0]
        self._col = np.full(len(self.moments), -2, np.int64)
        self._col[0] = -1
        self._col[self.free] = np.arange(self.free.size)
        self._finish(blocks)

        self._objective_and_size(obj_mom, o, blocks,
                                 max(comb(len(c) + order, order) for c in cliques),
                                 sparsity=self.sparsity, cliques=tuple(len(c) for c in cliques))

    # ------------------------------------------------------------------ structure
    def _basis(self, k: int, t: int) -> np.ndarray:
        """Clique k's monomials of degree ≤ t, less those divisible by the leading monomial
        of an equality whose variables lie in the clique (as the dense basis reduction)."""
        n, clique = self.nvars, self.cliques[k]
        v = _embed(monomial_basis(len(clique), t), clique, n)
        if self.leading is None:
            return v
        own = [j for j, ev in enumerate(self._eq_vars) if k in self._holders(ev)]
        if not own:
            return v
        lead = self.leading[own]
        divisible = np.any(np.all(v[:, None, :] >= lead[None, :, :], axis=2), axis=1)
        return v[~divisible]

    def _home(self, v: np.ndarray, what: str) -> int:
        """The smallest clique holding the variables v."""
        hs = self._holders(v)
        if not hs:
            raise InputError(f"{what}: its variables {list(v)} lie in no single clique")
        return min(hs, key=lambda k: (len(self.cliques[k]), k))

    def _equality_block(self, j: int, E: np.ndarray, o: int, h: Any) -> _Block:
        """Rows L_y(h x^γ) = 0 for the x^γ of every clique holding h's variables."""
        n, order = self.nvars, self.order
        hs = self._holders(self._eq_vars[j])
        if not hs:
            raise InputError(f"equalities[{j}]: its variables {list(self._eq_vars[j])} lie in "
                             "no single clique")
        gam = _graded_sort(np.concatenate([
            _embed(monomial_basis(len(self.cliques[k]), 2 * order - h.degree), self.cliques[k], n)
            for k in hs]))
        gam = gam[symmetry_class(gam, self.sym) == 0]
        self.equality_rows.append((gam, E, o + np.arange(E.shape[0])))
        kk = E.shape[0]
        row = np.repeat(np.arange(gam.shape[0]), kk)
        exps = (gam[:, None, :] + E[None, :, :]).reshape(-1, n)
        slot = np.tile(o + np.arange(kk), gam.shape[0])
        return _Block("zero", gam.shape[0], 1, row, self.index(exps), slot, np.ones(row.size))

    # ------------------------------------------------------------------ term sparsity
    def _term_splits(self, specs: list, extension: str, steps: int) -> list:
        """One ``split`` callable per block spec (None for matrix inequalities)."""
        table = len(self.moments)
        support = np.zeros(table, bool)
        for s in self.problem_supports:
            idx = self.index(s)
            support[idx[idx >= 0]] = True
        for v, *_ in specs:
            idx = self.index(2 * v)
            support[idx[idx >= 0]] = True
        # 1 and every x_i: the edges 1 — x_i put each first moment y_{e_i} into a block, so a
        # point can be read from the moments (every variable lies in a clique, so in the table)
        n = self.nvars
        lin = self.index(np.vstack([np.zeros((1, n), np.int64), np.eye(n, dtype=np.int64)]))
        support[lin[lin >= 0]] = True

        def subsets(v: np.ndarray, S: np.ndarray, sup: np.ndarray) -> list[np.ndarray]:
            idx = self.index(v[:, None, None, :] + v[None, :, None, :] + S[None, None, :, :])
            adj = np.any(np.where(idx >= 0, sup[np.maximum(idx, 0)], False), axis=2)
            np.fill_diagonal(adj, False)
            if extension == "block":
                return _components(adj)
            filled, order = chordal_extension(adj)
            return maximal_cliques(filled, order)

        def classes(v: np.ndarray) -> list[np.ndarray]:
            cls = symmetry_class(v, self.sym)
            return [v[cls == c] for c in np.unique(cls)]

        for _ in range(steps - 1):
            grown = support.copy()
            for v, _, m, S in specs:
                if m != 1:
                    continue
                for vc in classes(v):
                    for k in subsets(vc, S, support):
                        w = vc[k]
                        idx = self.index(w[:, None, None, :] + w[None, :, None, :]
                                         + S[None, None, :, :])
                        grown[idx[idx >= 0]] = True
            if np.array_equal(grown, support):
                break
            support = grown
        final = support

        def make(S: np.ndarray):
            return lambda v: subsets(v, S, final)

        return [make(S) if m == 1 else None for _, _, m, S in specs]

    # ------------------------------------------------------------------ numbers
    def moment_matrix(self, y: np.ndarray, t: int | None = None) -> np.ndarray:
        """M_t(y) on all monomials of degree ≤ t; only when every entry is a moment here."""
        t = self.order if t is None else t
        v = self.basis[self.basis.sum(axis=1) <= t]
        idx = self.index(v[:, None, :] + v[None, :, :])
        if np.any(idx < 0):
            raise ValueError("the sparse relaxation holds no moment matrix over all variables "
                             "(use clique_moment_matrix)")
        return y[idx]

    def clique_moment_matrix(self, y: np.ndarray, k: int, t: int | None = None) -> np.ndarray:
        """M_t of clique k (basis ``monomial_basis(|I_k|, t)`` in the clique's variables)."""
        view = _CliqueView(len(self.cliques[k]), self.order)
        return view.moment_matrix(y[self.clique_moments[k]], t)

    def rank_test(self, y: np.ndarray, d: int, t_min: int, rank_tol: float,
                  min_gap: float, coefficients: Any = None) -> SparseRankTest | TermRankTest:
        """Flat-extension test of each clique's moment matrices (``certificate.rank_test``);
        for term sparsity the rank-one test of the blocks holding 1
        (``certificate.term_rank_test``; ``coefficients``, the slot vector the relaxation was
        assembled from, lets it use the equalities' rows: None leaves them out)."""
        if self.sparsity == "term":
            eqs = []
            if coefficients is not None:
                c = np.asarray(coefficients, np.float64)
                eqs = [(g, E, c[slots]) for g, E, slots in self.equality_rows]
            return term_rank_test([b for bl in self.term_blocks for b in bl], y, self.index,
                                  len(self.moments), self.problem_supports, self.nvars,
                                  rank_tol, min_gap, eqs)
        tests = tuple(rank_test(_CliqueView(len(c), self.order), y[pos], d, t_min, rank_tol,
                                min_gap)
                      for c, pos in zip(self.cliques, self.clique_moments, strict=True))
        return SparseRankTest(tests, d)

    def extract(self, y: np.ndarray, rt: SparseRankTest, seed: int = 0) -> Extraction | None:
        """Atoms of each flat clique joined on the overlaps (None when it fails)."""
        if not rt.passed:
            return None
        n = self.nvars
        partial = [np.full(n, np.nan)]
        resid, comm = 0.0, 0.0
        for c, pos, r in zip(self.cliques, self.clique_moments, rt.cliques, strict=True):
            ex = extract(_CliqueView(len(c), self.order), y[pos], r.flat_order, r.rank, seed)
            if ex is None:
                return None
            resid, comm = max(resid, ex.residual), max(comm, ex.commutator)
            joined = []
            for p in partial:
                known = ~np.isnan(p[c])
                for a in ex.points:
                    if np.all(np.abs(p[c][known] - a[known])
                              <= JOIN_TOL * (1 + np.abs(a[known]))):
                        q = p.copy()
                        q[c] = np.where(known, p[c], a)
                        joined.append(q)
            if not joined or len(joined) > MAX_JOINED:
                return None
            partial = joined
        pts = np.array(partial)
        return Extraction(pts, np.full(len(pts), 1.0 / len(pts)), resid, comm)

    def guesses(self, y: np.ndarray) -> list[np.ndarray]:
        """Points read from the moments: the first moments, and per sign-symmetry block the
        leading eigenvector of its second moments when the block lies in one clique (as the
        dense ``solve._guesses``)."""
        n = self.nvars
        eye = np.eye(n, dtype=np.int64)
        first = y[self.index(eye)]
        if self.sym.shape[0] == 0:
            return [first]
        pair = self.index(eye[:, None, :] + eye[None, :, :])
        second = np.where(pair >= 0, y[pair], np.nan)  # nan: the pair shares no clique
        guess = sign_block_guess(first, second, self.sym)
        return [first, guess]


def _recording(split, out: list):
    """``split`` that also appends the basis rows of each block it makes to ``out``."""
    def run(v: np.ndarray) -> list[np.ndarray]:
        subsets = split(v)
        out.extend(v[np.asarray(k)] for k in subsets)
        return subsets

    return run


def _components(adj: np.ndarray) -> list[np.ndarray]:
    """Connected components of a graph (sorted vertex indices)."""
    n = adj.shape[0]
    label = np.full(n, -1)
    out = []
    for s in range(n):
        if label[s] >= 0:
            continue
        stack, comp = [s], []
        label[s] = len(out)
        while stack:
            v = stack.pop()
            comp.append(v)
            for u in np.nonzero(adj[v])[0]:
                if label[u] < 0:
                    label[u] = len(out)
                    stack.append(u)
        out.append(np.array(sorted(comp), np.int64))
    return out
