"""The order-δ moment (Lasserre) relaxation as a sparse conic program for Clarabel.

Moments ``y_α``, ``|α| ≤ 2δ``, ``y_0 = 1``. The relaxation (``docs/polyopt.md``; Lasserre 2001,
Henrion & Lasserre 2006 for matrix inequalities) is

    minimise   L_y(p0)
    subject to M_δ(y) = L_y(v_δ v_δᵀ) ⪰ 0,
               L_y(g_i v v ᵀ) ⪰ 0          v = v_{δ − ⌈deg g_i/2⌉},
               L_y(h_j x^γ) = 0            |γ| ≤ 2δ − deg h_j,
               L_y((v vᵀ) ⊗ G_k) ⪰ 0       v = v_{δ − ⌈deg G_k/2⌉}.

In Clarabel's form ``min qᵀx  s.t.  b − A x ∈ K`` the unknowns are the moments other than
``y_0`` (and other than those that vanish by a sign symmetry, see ``sign_symmetries``); every
row of ``b − A x`` is an affine function of the moments, PSD blocks are stored as Clarabel's
``svec`` (upper triangle column by column, off-diagonals times √2).

Every nonzero of ``A``, ``b`` and ``q`` is a sum of ``weight · c[slot]`` over the coefficient
slots of :class:`~jaxcal.polyopt.problem.Problem` (plus one slot holding the constant 1). The
:class:`MomentRelaxation` holds this pattern, computed from the supports only, so a parametric
problem fills a new instance by one gather and one segment sum (:meth:`assemble`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from math import comb, sqrt
from typing import Any

import numpy as np
import scipy.sparse as sp

from jaxcal import _conic
from jaxcal._errors import InputError
from jaxcal.polyopt._monomials import (
    MonomialIndex,
    monomial_basis,
    sign_symmetries,
    symmetry_class,
)
from jaxcal.polyopt.problem import Problem

__all__ = ["MomentRelaxation", "RelaxationSize", "Conic"]

_SQRT2 = sqrt(2.0)


@dataclass(frozen=True)
class RelaxationSize:
    """Size of a relaxation, known before solving.

    Attributes:
      nvars: number of variables n.
      order: relaxation order δ.
      n_moments: C(n+2δ, n), all moments of degree ≤ 2δ.
      n_unknowns: moments the SDP solves for (without y_0 and moments dropped by symmetry).
      moment_matrix_side: C(n+δ, n).
      psd_blocks: side of each PSD cone (moment matrix blocks first).
      n_nonneg: scalar inequality rows (1×1 localising matrices).
      n_equalities: linear moment equalities.
      n_rows: rows of A; nnz: nonzeros of A.
      n_symmetries: sign symmetries used.
      sparsity: "none" (dense), "correlative" or "term" (:mod:`jaxcal.polyopt.sparsity`).
      cliques: sizes of the correlative cliques (one per clique; ``(n,)`` when dense).
    """

    nvars: int
    order: int
    n_moments: int
    n_unknowns: int
    moment_matrix_side: int
    psd_blocks: tuple[int, ...]
    n_nonneg: int
    n_equalities: int
    n_rows: int
    nnz: int
    n_symmetries: int
    sparsity: str = "none"
    cliques: tuple[int, ...] = ()

    def __str__(self) -> str:
        blocks = sorted(self.psd_blocks, reverse=True)
        shown = _shown(blocks)
        return (
            f"order {self.order} relaxation in {self.nvars} variables: {self.n_moments} moments "
            f"({self.n_unknowns} unknowns), moment matrix {self.moment_matrix_side}×"
            f"{self.moment_matrix_side}, {len(blocks)} PSD blocks {shown}, "
            f"{self.n_nonneg} scalar inequalities, {self.n_equalities} equalities, "
            f"A {self.n_rows}×{self.n_unknowns} with {self.nnz} nonzeros"
            + (f", {self.n_symmetries} sign symmetries" if self.n_symmetries else "")
            + (f", {self.sparsity} sparsity, {len(self.cliques)} cliques of "
               f"{_shown(sorted(self.cliques, reverse=True))} variables"
               if self.sparsity != "none" else "")
        )


def _shown(values: list[int], k: int = 8) -> str:
    return "[" + ", ".join(map(str, values[:k])) + (", …" if len(values) > k else "") + "]"


@dataclass
class Conic:
    """Numeric data for Clarabel: min qᵀx + offset s.t. b − A x ∈ cones."""

    q: np.ndarray
    A: sp.csc_matrix
    b: np.ndarray
    offset: float
    cones: list = field(default_factory=list)


@dataclass
class _Block:
    kind: str  # "zero", "nonneg", "psd"
    rows: int
    side: int
    # triplets, rows relative to the block
    row: np.ndarray
    mom: np.ndarray  # index into the full moment table
    slot: np.ndarray
    weight: np.ndarray


def _upper_pairs(s: int) -> tuple[np.ndarray, np.ndarray]:
    """(i, j), i ≤ j, in Clarabel's svec order (column j by column, i = 0..j)."""
    jj, ii = np.tril_indices(s)
    return ii, jj


class MomentRelaxation:
    """Structure of the order-δ relaxation of a :class:`Problem` (supports only).

    Args:
      problem: the problem (its coefficients are not read here).
      order: δ; None for the smallest valid order.
      sign_symmetry: None (off), ``"auto"`` (every sign symmetry of the supports) or a list of
        variable groups in which the problem is even; see ``_monomials.sign_symmetries``.

    Attributes:
      size: :class:`RelaxationSize`.
      moments: (N, n) exponents of all moments of degree ≤ 2δ, graded order.
      free: (n_unknowns,) indices into ``moments`` of the SDP unknowns.
      basis: (C(n+δ, n), n) exponents of v_δ.
    """

    def __init__(self, problem: Problem, order: int | None = None, sign_symmetry: Any = None,
                 reduce_equalities: bool = True):
        n = problem.nvars
        order = check_order(problem, order)
        self.problem_supports = [s.copy() for s in problem.supports()]
        self.nvars, self.order = n, order
        self.sym = sign_symmetries(self.problem_supports, n, sign_symmetry)

        self.moments = monomial_basis(n, 2 * order)
        self.index = MonomialIndex(self.moments)
        self.basis = self.moments[: comb(n + order, n)]
        mclass = symmetry_class(self.moments, self.sym)
        self.free = np.nonzero((mclass == 0) & (np.arange(len(self.moments)) > 0))[0]
        self._col = np.full(len(self.moments), -2, np.int64)  # −2: dropped, −1: y_0
        self._col[0] = -1
        self._col[self.free] = np.arange(self.free.size)

        # coefficient slots: problem polynomials, then the constant 1
        self.n_slots, obj, ineq, eq, mats, const = coefficient_slots(problem,
                                                                     self.problem_supports)

        self.leading = _coprime_leading_monomials(problem) if reduce_equalities else None

        def basis(t: int) -> np.ndarray:
            v = self.moments[: comb(n + t, n)]
            if self.leading is None:
                return v
            divisible = np.any(np.all(v[:, None, :] >= self.leading[None, :, :], axis=2), axis=1)
            return v[~divisible]

        blocks: list[_Block] = []
        blocks += self._psd_blocks(basis(order), {(0, 0): const}, 1)
        # localising matrices: a scalar inequality is a 1×1 matrix inequality
        loc = [({(0, 0): e}, 1, g.degree) for e, g in zip(ineq, problem.inequalities, strict=True)]
        loc += [(ent, G.size, G.degree) for ent, G in zip(mats, problem.matrix_inequalities,
                                                          strict=True)]
        for entries, m, deg in loc:
            blocks += self._psd_blocks(basis(order - (-(-deg // 2))), entries, m)
        for (E, o), h in zip(eq, problem.equalities, strict=False):
            gam = self.moments[: comb(n + 2 * order - h.degree, n)]
            gam = gam[symmetry_class(gam, self.sym) == 0]
            k = E.shape[0]
            row = np.repeat(np.arange(gam.shape[0]), k)
            exps = (gam[:, None, :] + E[None, :, :]).reshape(-1, n)
            slot = np.tile(o + np.arange(k), gam.shape[0])
            blocks.append(_Block("zero", gam.shape[0], 1, row, self.index(exps), slot,
                                 np.ones(row.size)))
        order_kind = {"zero": 0, "nonneg": 1, "psd": 2}
        blocks.sort(key=lambda b: order_kind[b.kind])
        self._finish(blocks)

        E, o = obj
        self._objective_and_size(self.index(E), o, blocks, len(self.basis), cliques=(n,))

    def _objective_and_size(self, mom: np.ndarray, o: int, blocks: list[_Block],
                            moment_matrix_side: int, **size_fields) -> None:
        """The objective's columns (``q[col] += c[slot]``, the constant term → the offset slot)
        from its moments ``mom`` and first slot ``o``, and :attr:`size` (after
        :meth:`_finish`); ``size_fields``: the sparse relaxation's extra entries."""
        col = self._col[mom]
        if np.any(col == -2):
            raise AssertionError("objective has a moment dropped by symmetry")  # pragma: no cover
        self.q_col, self.q_slot = col[col >= 0], o + np.nonzero(col >= 0)[0]
        self.offset_slot = o + np.nonzero(col == -1)[0]
        self.size = RelaxationSize(
            nvars=self.nvars, order=self.order, n_moments=len(self.moments),
            n_unknowns=int(self.free.size), moment_matrix_side=moment_matrix_side,
            psd_blocks=tuple(b.side for b in blocks if b.kind == "psd"),
            n_nonneg=sum(b.rows for b in blocks if b.kind == "nonneg"),
            n_equalities=sum(b.rows for b in blocks if b.kind == "zero"),
            n_rows=self.n_rows, nnz=self.nnz, n_symmetries=int(self.sym.shape[0]),
            **size_fields,
        )

    # ------------------------------------------------------------------ structure
    def _psd_blocks(self, basis: np.ndarray, entries: dict, m: int,
                    split: Any = None) -> list[_Block]:
        """L_y((v vᵀ) ⊗ G) split by symmetry class of v; G given by its upper entries.

        ``split`` (optional) maps the basis of one symmetry class to a list of index subsets:
        one principal block per subset (term sparsity, :mod:`jaxcal.polyopt.sparsity`).
        """
        n = self.nvars
        cls = symmetry_class(basis, self.sym)
        vs = []
        for c in np.unique(cls):
            v = basis[cls == c]
            vs += [v] if split is None else [v[np.asarray(k)] for k in split(v)]
        out = []
        for v in vs:
            s = v.shape[0] * m
            ii, jj = _upper_pairs(s)
            pos = np.arange(ii.size)
            vi, a = np.divmod(ii, m)
            vj, b = np.divmod(jj, m)
            lo, hi = np.minimum(a, b), np.maximum(a, b)
            rows, moms, slots = ([np.zeros(0, np.int64)] for _ in range(3))
            weights = [np.zeros(0)]
            for (ea, eb), (E, o) in entries.items():
                sel = (lo == ea) & (hi == eb)
                if not np.any(sel) or E.shape[0] == 0:
                    continue
                k = E.shape[0]
                base = v[vi[sel]] + v[vj[sel]]  # (P, n)
                exps = (base[:, None, :] + E[None, :, :]).reshape(-1, n)
                w = np.where(ii[sel] == jj[sel], 1.0, _SQRT2)
                rows.append(np.repeat(pos[sel], k))
                moms.append(self.index(exps))
                slots.append(np.tile(o + np.arange(k), int(sel.sum())))
                weights.append(np.repeat(w, k))
            kind = "nonneg" if s == 1 else "psd"
            out.append(_Block(kind, ii.size, s, *map(np.concatenate, (rows, moms, slots, weights))))
        return out

    def _finish(self, blocks: list[_Block]) -> None:
        offs = np.concatenate([[0], np.cumsum([b.rows for b in blocks])]).astype(np.int64)
        row = np.concatenate([b.row + o for b, o in zip(blocks, offs[:-1], strict=False)])
        mom = np.concatenate([b.mom for b in blocks])
        slot = np.concatenate([b.slot for b in blocks])
        weight = np.concatenate([b.weight for b in blocks])
        if np.any(mom < 0):
            raise AssertionError("relaxation needs a moment beyond 2δ")  # pragma: no cover
        col = self._col[mom]
        if np.any(col == -2):
            raise AssertionError("a block uses a moment dropped by symmetry")  # pragma: no cover
        self.n_rows = int(offs[-1])
        nx = int(self.free.size)
        in_b = col == -1
        self.b_row, self.b_slot, self.b_w = row[in_b], slot[in_b], weight[in_b]
        r, c = row[~in_b], col[~in_b]
        self.a_slot, self.a_w = slot[~in_b], -weight[~in_b]
        keys = c * self.n_rows + r
        uniq, self.a_pos = np.unique(keys, return_inverse=True)
        self.a_pos = self.a_pos.reshape(-1)
        self.nnz = int(uniq.size)
        a_cols, a_rows = np.divmod(uniq, self.n_rows)
        self.a_indices = a_rows.astype(np.int64)
        self.a_indptr = np.concatenate([[0], np.cumsum(np.bincount(a_cols, minlength=nx))])
        self.cone_layout: list[tuple[str, int]] = []
        for b in blocks:
            if b.kind != "psd" and self.cone_layout and self.cone_layout[-1][0] == b.kind:
                self.cone_layout[-1] = (b.kind, self.cone_layout[-1][1] + b.rows)
            else:
                self.cone_layout.append((b.kind, b.side if b.kind == "psd" else b.rows))

    # ------------------------------------------------------------------ numbers
    def assemble(self, coefficients: Any) -> Conic:
        """Clarabel data for the coefficient-slot vector of the problem (NumPy)."""
        c = np.append(np.asarray(coefficients, np.float64), 1.0)
        if c.shape != (self.n_slots,):
            raise InputError(f"coefficients: expected {self.n_slots - 1} values, got "
                             f"{c.shape[0] - 1}")
        nx = int(self.free.size)
        data = np.bincount(self.a_pos, weights=self.a_w * c[self.a_slot], minlength=self.nnz)
        b = np.bincount(self.b_row, weights=self.b_w * c[self.b_slot], minlength=self.n_rows)
        q = np.bincount(self.q_col, weights=c[self.q_slot], minlength=nx)
        A = sp.csc_matrix((data, self.a_indices, self.a_indptr), shape=(self.n_rows, nx))
        return Conic(q, A, b, float(c[self.offset_slot].sum()), self.cones())

    def assemble_jax(self, coefficients: Any) -> tuple[Any, Any, Any, Any]:
        """Traceable :meth:`assemble`: (A data in CSC order, b, q, offset) as JAX arrays."""
        import jax
        import jax.numpy as jnp

        c = jnp.concatenate([jnp.asarray(coefficients, jnp.float64), jnp.ones(1)])
        data = jax.ops.segment_sum(jnp.asarray(self.a_w) * c[self.a_slot], self.a_pos,
                                   num_segments=self.nnz)
        b = jax.ops.segment_sum(jnp.asarray(self.b_w) * c[self.b_slot], self.b_row,
                                num_segments=self.n_rows)
        q = jax.ops.segment_sum(c[self.q_slot], self.q_col, num_segments=int(self.free.size))
        return data, b, q, jnp.sum(c[self.offset_slot])

    def cones(self) -> list:
        return _conic.cones(self.cone_layout)

    def moment_vector(self, x: np.ndarray) -> np.ndarray:
        """All moments (N,) from the SDP unknowns x: y_0 = 1, dropped moments 0."""
        y = np.zeros(len(self.moments))
        y[0] = 1.0
        y[self.free] = x
        return y

    def moment_matrix(self, y: np.ndarray, t: int | None = None) -> np.ndarray:
        """M_t(y) (C(n+t, n) square), t ≤ δ (default δ)."""
        t = self.order if t is None else t
        v = self.basis[: comb(self.nvars + t, self.nvars)]
        idx = self.index(v[:, None, :] + v[None, :, :])
        return y[idx]


def check_order(problem: Problem, order: Any) -> int:
    """The relaxation order δ (None: the smallest valid one), validated."""
    dmin = problem.min_order
    if order is None:
        order = dmin
    if not isinstance(order, (int, np.integer)) or isinstance(order, bool):
        raise InputError(f"order: expected a positive integer, got {order!r}")
    if order < dmin:
        raise InputError(f"order: expected at least {dmin} (the half-degree of the "
                         f"objective and constraints, {_why_order(problem)}), got {order}")
    return int(order)


def coefficient_slots(problem: Problem, supports: list[np.ndarray]):
    """Where each problem polynomial's coefficients sit in the flat coefficient vector that
    :meth:`MomentRelaxation.assemble` takes: the objective, the scalar inequalities, the
    equalities, the upper-triangle entries of each matrix inequality, then one slot for the
    constant 1. Returns ``(n_slots, objective, inequalities, equalities, matrices, constant)``,
    each polynomial as ``(support (k, n), first slot)``, the matrices as ``{(a, b): ...}``."""
    sizes = [s.shape[0] for s in supports]
    starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    n_slots = int(starts[-1]) + 1
    it = zip(supports, starts[:-1], strict=False)
    obj = next(it)
    ineq = [next(it) for _ in problem.inequalities]
    eq = [next(it) for _ in problem.equalities]
    mats = [{(a, b): next(it) for a in range(G.size) for b in range(a, G.size)}
            for G in problem.matrix_inequalities]
    const = (np.zeros((1, problem.nvars), np.int64), n_slots - 1)
    return n_slots, obj, ineq, eq, mats, const


def _coprime_leading_monomials(problem: Problem) -> np.ndarray | None:
    """Leading monomials (graded lex) of the equalities when pairwise coprime, else None.

    Pairwise coprime leading monomials make the equalities a Gröbner basis (Buchberger's
    first criterion). Then every monomial divisible by one of them reduces, modulo the
    equalities and without raising its degree, to the others, so the moment and localising
    matrices can be written on the reduced basis only: ``M = T M' Tᵀ`` given the linear
    moment equalities, the same relaxation. It removes the structural kernel that each
    equality puts in M (e.g. the vector of ``‖q‖² − 1``), which otherwise leaves the SDP
    without a strictly feasible point and interior-point solvers stalling (AlmostSolved).
    """
    lead = []
    for h in problem.equalities:
        e = h.exponents
        if e.shape[0] == 0 or h.degree == 0:
            return None
        top = e[e.sum(axis=1) == h.degree]
        lead.append(top[np.lexsort(top.T[::-1])][-1])  # lexicographically largest
    if not lead:
        return None
    lead = np.array(lead)
    return None if np.any((lead > 0).sum(axis=0) > 1) else lead  # a variable shared: not coprime


def _why_order(problem: Problem) -> str:
    parts = [f"objective degree {problem.objective.degree}"]
    for kind, vals in problem.half_degrees.items():
        for i, hd in enumerate(vals):
            if hd > 1:
                parts.append(f"{kind}[{i}] half-degree {hd}")
    return ", ".join(parts)
