"""Entry point: ``solve`` a polynomial optimisation problem by its moment relaxation."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np
import scipy.sparse as sp

from jaxcal import _conic
from jaxcal._errors import InputError
from jaxcal._status import Status, status_name
from jaxcal.polyopt._monomials import monomial_basis, sign_block_guess, symmetry_class
from jaxcal.polyopt._polish import polish as _polish
from jaxcal.polyopt.certificate import (
    MIN_GAP,
    RANK_TOL,
    RankTest,
    extract,
    numerical_rank,
    rank_test,
)
from jaxcal.polyopt.exact_sos import exact_sos_bound
from jaxcal.polyopt.problem import Problem, make_problem
from jaxcal.polyopt.relaxation import Conic, MomentRelaxation, RelaxationSize
from jaxcal.polyopt.safe_bound import (
    VerifiedBound,
    complementary_dual,
    cone_layout,
    dropped_rows,
    moment_bounds,
    psd_diagonal_rows,
    reduced_layout,
    refine_dual,
    variable_box,
    verified_bound,
)
from jaxcal.polyopt.sparsity import build_relaxation

__all__ = ["OrbitRankTest", "PolyoptResult", "SolveOptions", "orbit_rank_test", "solve"]

# Moments beyond this mean the relaxation is unbounded (Clarabel may still say Solved, e.g. on
# the Motzkin polynomial) or the variables are badly scaled; no bound is reported then.
MAX_MOMENT = 1e8
# The verified bound may lie this fraction of the optimality tolerance below the solver's
# before a second solve with a strictly feasible dual is tried (``_verify_shifted``).
VERIFY_SLACK = 0.1
# Below this fraction the cheap repair (the complementary dual) is tried too.
VERIFY_TARGET = 1e-3
SHIFT_TRIES = 3  # shifts ε, 10ε, 100ε


@dataclass(frozen=True)
class SolveOptions:
    """Numerical knobs of :func:`solve` (all have defaults).

    Attributes:
      optimality_tol: a point attains the bound when ``|f(x) − bound| ≤ optimality_tol ·
        scale``, ``scale = max(1, |bound|, max |objective coefficient|)``: the solver's
        accuracy is relative to the size of the data, not of the minimum (a least-squares
        objective with large coefficients and a minimum near 0 is only known to ~1e-8 of its
        coefficients).
      feasibility_tol: largest accepted constraint violation of a minimiser (g ≥ −tol,
        |h| ≤ tol, λ_min(G) ≥ −tol).
      rank_tol: relative eigenvalue threshold of the numerical rank (``certificate.RANK_TOL``).
      min_gap: smallest eigenvalue ratio at the rank cut for a clear rank.
      max_polish_move: largest distance (relative to 1 + |x|) a polished point may move from
        the extracted one and still count as extracted.
      polish: run SLSQP from each extracted point.
      seed: seed of the random combination in the extraction.
      solver_options: extra Clarabel settings (``clarabel.DefaultSettings`` attribute names).
    """

    optimality_tol: float = 1e-6
    feasibility_tol: float = 1e-7
    rank_tol: float = RANK_TOL
    min_gap: float = MIN_GAP
    max_polish_move: float = 1e-3
    polish: bool = True
    seed: int = 0
    solver_options: dict | None = None


@dataclass(frozen=True)
class PolyoptResult:
    """Outcome of a moment relaxation.

    Attributes:
      bound: verified lower bound on the minimum (:mod:`jaxcal.polyopt.safe_bound`, Jansson,
        Chaykin & Keil 2007; ``docs/polyopt.md``, "Verified bounds"); +inf when the solver finds
        the relaxation (hence the problem) infeasible, −inf when it is unbounded or no bound
        could be verified (see ``verification.message``), nan on numerical trouble.
      bound_solver: ``min`` of Clarabel's primal and dual objectives plus the objective's
        constant: the solver's value, only approximately a bound.
      verification: the :class:`~jaxcal.polyopt.safe_bound.VerifiedBound` behind ``bound``
        (None when the solve failed); verify_time: seconds spent on it (in certify_time).
      certified: True only when the flat-extension rank test passed, the minimisers were
        extracted, and each is feasible and attains the verified bound within tolerance.
        For term sparsity (no flat-extension test: its blocks hold no whole moment matrix)
        True when the point read from the first moments, polished, is feasible and attains
        the verified bound within the same tolerance (``bound_attained``); ``certificate``
        says which certificate applied (``docs/polyopt.md``, "Sparsity").
      minimizers: (k, n) global minimisers (polished), empty unless extraction succeeded;
        for a certified term-sparse relaxation the one point that attains the bound.
      order: relaxation order δ used.
      status: the name of the solver's :class:`jaxcal._status.Status`: "optimal",
        "optimal_inaccurate" (Clarabel's AlmostSolved), "infeasible", "unbounded" or
        "numerical_trouble".
      next_order: order to try next when not certified (None when certified or infeasible).
      values: (k,) objective at the minimisers.
      best_point: the best feasible point found (extracted, or polished first-order moments),
        or None; best_value its objective; gap = best_value − bound (≥ 0 up to accuracy).
      bound_attained: best_point is feasible and attains the bound within tolerance: the bound
        is then the global minimum even without the rank test. This is the certificate that
        sign-symmetric problems (hand-eye: minimisers ±q) get at low orders, where the
        symmetric atoms cannot give a flat moment matrix (rank M_1 < number of atoms).
      rank_test: ranks and eigenvalue gaps of the moment matrices (a
        ``sparsity.SparseRankTest`` per clique; for term sparsity a
        ``certificate.TermRankTest`` of the blocks holding 1).
      size: the relaxation's size.
      message: a sentence explaining the outcome.
      build_time, solve_time, certify_time: seconds.
      solver_status, iterations: Clarabel's raw status and iteration count.
      moments: (N,) the moment vector y; moment_exponents: (N, n) its exponents (moments of
        the scaled variables u when ``scaling`` is not None).
      scaling: (lower, upper) mapped to [−1, 1] by the change of variables, or None.
      orbit_test: for sign-symmetric problems whose rank test failed, the
        :class:`OrbitRankTest` of the moments (None otherwise).
      orbit_certified: the orbit test passed and best_point attains the verified bound: the
        bound is the global minimum, best_point a global minimiser, and the relaxation's
        moments are those of the uniform measure on the sign orbit of one point (the
        certificate of sign-symmetric problems at orders where the moment matrix cannot be
        flat; ``docs/polyopt.md``, "Symmetry"). ``certified`` stays the flat-extension one.
      certificate: the strongest certificate of global optimality that holds:
        "flat_extension" (``certified`` by the rank test: every global minimiser extracted),
        "term_rank_one" (term sparsity: the blocks holding 1 are rank one and determine the
        problem's moments, and the point attains the verified bound: the only global
        minimiser, ``certificate.TermRankTest``), "orbit" (``orbit_certified``),
        "bound_attained" (best_point attains the verified bound: the global minimum and one
        global minimiser; ``certified`` is True for it on the term-sparse route only) or
        "none".
    """

    bound: float
    certified: bool
    minimizers: np.ndarray
    order: int
    status: str
    next_order: int | None
    values: np.ndarray
    best_point: np.ndarray | None
    best_value: float
    gap: float
    bound_attained: bool
    rank_test: RankTest | None
    size: RelaxationSize
    message: str
    build_time: float
    solve_time: float
    certify_time: float
    solver_status: str
    iterations: int
    moments: np.ndarray = field(repr=False)
    moment_exponents: np.ndarray = field(repr=False)
    scaling: tuple[np.ndarray, np.ndarray] | None = None
    bound_solver: float = np.nan
    verification: VerifiedBound | None = field(default=None, repr=False)
    verify_time: float = 0.0
    orbit_test: OrbitRankTest | None = field(default=None, repr=False)
    orbit_certified: bool = False
    certificate: str = "none"


@dataclass(frozen=True)
class OrbitRankTest:
    """Numerical ranks of the sign-symmetry blocks of the order-δ moment matrices.

    Under sign symmetries the moment vector is that of a measure averaged over the sign group
    (the odd moments vanish), and each moment matrix ``M_δ`` (one per clique for a sparse
    relaxation) splits into blocks, one per symmetry class of its basis monomials. For the
    uniform measure on the orbit of one point x* every block is rank one: the block of class
    χ is the average over the group of ``v_χ(g x*) v_χ(g x*)ᵀ = v_χ(x*) v_χ(x*)ᵀ`` (each
    monomial of the class changes sign the same way). A second orbit of minimisers adds a
    second rank-one term to the invariant block, whose monomials (1, the squares and products
    inside a symmetry block, the invariant variables) separate orbits; so, as for the rank
    test, an interior-point solution (of maximal rank on the optimal face) with every block of
    rank ≤ 1 shows one orbit. The full moment matrix of that measure has rank |orbit| > rank
    ``M_{δ−1}``: it is not flat, which is why symmetric problems are not ``certified`` at low
    orders.

    Attributes:
      ranks: per clique (one entry when dense), the rank of each class block (class order).
      gaps: the ratio of each block's last kept to its first dropped eigenvalue (inf when
        none is dropped or the rank is 0).
      passed: every block has rank ≤ 1, with a gap of at least ``min_gap`` where it is 1.
    """

    ranks: tuple[tuple[int, ...], ...]
    gaps: tuple[tuple[float, ...], ...]
    passed: bool


def orbit_rank_test(relax: MomentRelaxation, y: np.ndarray, rank_tol: float = RANK_TOL,
                    min_gap: float = MIN_GAP) -> OrbitRankTest | None:
    """The :class:`OrbitRankTest` of the moments ``y`` of a relaxation with sign symmetries
    (None without symmetries, or for term sparsity, whose blocks hold no whole moment
    matrix). A block's rank counts its eigenvalues above ``rank_tol`` times the largest
    eigenvalue of its moment matrix (all blocks together, as ``certificate.numerical_rank``)."""
    if relax.sym.shape[0] == 0 or getattr(relax, "sparsity", "none") == "term":
        return None
    n, order = relax.nvars, relax.order
    bases = [relax.basis[relax.basis.sum(axis=1) <= order]]
    if getattr(relax, "is_sparse", False):
        bases = []
        for c in relax.cliques:
            local = monomial_basis(len(c), order)
            v = np.zeros((local.shape[0], n), np.int64)
            v[:, c] = local
            bases.append(v)
    ranks, gaps = [], []
    for v in bases:
        cls = symmetry_class(v, relax.sym)
        evs = []
        for k in np.unique(cls):
            vc = v[cls == k]
            idx = relax.index(vc[:, None, :] + vc[None, :, :])
            if np.any(idx < 0):  # pragma: no cover - every clique moment is in the table
                return None
            evs.append(numerical_rank(y[idx], 1.0)[2])  # eigenvalues, descending
        top = max(max(float(ev[0]) for ev in evs), np.finfo(float).tiny)
        r = tuple(int(np.sum(ev > rank_tol * top)) for ev in evs)
        g = tuple(float(ev[rk - 1] / max(ev[rk], top * 1e-16)) if 0 < rk < ev.size
                  else np.inf for ev, rk in zip(evs, r, strict=True))
        ranks.append(r)
        gaps.append(g)
    ok = all(rk == 0 or (rk == 1 and gp >= min_gap)
             for r, g in zip(ranks, gaps, strict=True) for rk, gp in zip(r, g, strict=True))
    return OrbitRankTest(tuple(ranks), tuple(gaps), ok)


def solve(objective: Any, inequalities: Any = (), equalities: Any = (),
          matrix_inequalities: Any = (), order: int | None = None, *,
          sign_symmetry: Any = "auto", sparsity: str = "auto", scaling: Any = "auto",
          options: SolveOptions | None = None, verbose: bool = False) -> PolyoptResult:
    """Globally minimise a polynomial by the order-δ moment relaxation, with a certificate.

        minimise p0(x)  s.t.  g_i(x) ≥ 0,  h_j(x) = 0,  G_k(x) ⪰ 0.

    Args:
      objective: p0, a :class:`Polynomial` or ``{exponent tuple: coefficient}`` (its tuple
        length is the number of variables n).
      inequalities: sequence of g_i (same forms), meaning ``g_i(x) ≥ 0``.
      equalities: sequence of h_j, meaning ``h_j(x) = 0``.
      matrix_inequalities: sequence of square symmetric nested lists of polynomials (or
        :class:`PolynomialMatrix`), meaning ``G_k(x) ⪰ 0``.
      order: relaxation order δ; None for the smallest valid one
        (max(1, ⌈deg/2⌉ of objective and constraints)).
      sign_symmetry: "auto" drops the moments that vanish by every sign symmetry
        ``x_S → −x_S`` of the (scaled) problem (exact: the bound is unchanged; the moment
        matrices split into blocks); None keeps them all; or a list of variable groups to use.
      sparsity: "auto" (correlative sparsity when it shrinks the PSD blocks, else dense),
        "none", "correlative" or "term" (:mod:`jaxcal.polyopt.sparsity`; Waki, Kim, Kojima &
        Muramatsu 2006; Wang, Magron & Lasserre 2021).
      scaling: the relaxation is built in ``u`` with ``x = c + w ∘ u`` (exact change of
        variables; minimisers are reported in x). "auto" maps each variable with bounds
        implied by a single constraint (``a ± x_i ≥ 0``, ``r − x_i² ≥ 0``, a ball or sphere)
        to [−1, 1] — moments of very different sizes are what makes interior-point solvers
        stall; None for no scaling; or ``(lower, upper)`` arrays of your own (not imposed as
        constraints, only used for the change of variables).
      options: :class:`SolveOptions`.
      verbose: print the relaxation size before solving.

    Returns:
      :class:`PolyoptResult`. Never raises on solver trouble: see ``status`` and ``message``.

    Raises:
      jaxcal.InputError: malformed polynomials, variables out of range, a non-symmetric matrix
        inequality, or an order below the constraints' half-degree.

    References: Lasserre, "Global optimization with polynomials and the problem of moments",
    SIAM J. Optim. 11 (2001); Henrion & Lasserre, "Detecting global optimality and extracting
    solutions in GloptiPoly" (2005), "Convergent relaxations of polynomial matrix inequalities
    and static output feedback", IEEE TAC 51 (2006).
    """
    t0 = time.perf_counter()
    problem = make_problem(objective, inequalities, equalities, matrix_inequalities)
    if problem.objective.is_traced:
        raise InputError("objective: traced (JAX) coefficients; use ParametricProblem to solve "
                         "problems whose coefficients are functions of data")
    problem = problem.with_coefficients(np.asarray(problem.coefficient_vector()))
    transform = _scaling(problem, scaling)
    scaled = problem if transform is None else _substitute(problem, *transform)
    scaled = scaled.normalised()
    relax = build_relaxation(scaled, order, sign_symmetry, sparsity)
    conic = relax.assemble(np.asarray(scaled.coefficient_vector()))
    build_time = time.perf_counter() - t0
    if verbose:
        print(relax.size)
    opts = options or SolveOptions()
    s = _conic.settings(opts.solver_options, psd_sides=relax.size.psd_blocks)
    solver = _conic.make_solver(conic.q, conic.A, conic.b, conic.cones, s)
    return finish(problem, relax, conic, _conic.run(solver), opts, build_time, transform,
                  coefficients=np.asarray(scaled.coefficient_vector()))


def _substitute(problem: Problem, center: np.ndarray, halfwidth: np.ndarray) -> Problem:
    """``problem.substitute(center, halfwidth)`` (x = center + halfwidth ∘ u), by one array
    product when the centre is 0: each coefficient ``c_α`` becomes ``c_α · Π_i w_i^{α_i}``,
    multiplied in the order ``Problem.substitute`` multiplies (``w_i^k`` by repeated products,
    the variables in increasing order), so the result is the same bit for bit; otherwise, or
    when a coefficient would underflow to 0 (``substitute`` drops it), ``substitute`` itself."""
    center, halfwidth = np.asarray(center, float), np.asarray(halfwidth, float)
    if np.any(center != 0.0):
        return problem.substitute(center, halfwidth)
    exps = np.concatenate([p.exponents for p in problem.polynomials()])
    c = np.asarray(problem.coefficient_vector(), np.float64).copy()
    top = int(exps.max(initial=0))
    powers = np.ones((problem.nvars, top + 1))
    for k in range(1, top + 1):
        powers[:, k] = powers[:, k - 1] * halfwidth
    for i in range(problem.nvars):
        rows = np.nonzero(exps[:, i])[0]
        c[rows] = c[rows] * powers[i, exps[rows, i]]
    if np.any(c == 0.0) or not np.all(np.isfinite(c)):
        return problem.substitute(center, halfwidth)
    return problem.with_coefficients(c)


def _scaling(problem: Problem, scaling: Any) -> tuple[np.ndarray, np.ndarray] | None:
    n = problem.nvars
    if scaling is None or scaling is False:
        return None
    if isinstance(scaling, str):
        if scaling != "auto":
            raise InputError(f"scaling: expected None, 'auto' or (lower, upper), got {scaling!r}")
        lo, hi = problem.variable_bounds()
        # tightened by the box the constraints imply together (safe_bound.variable_box)
        blo, bhi = variable_box(problem)
        lo = np.maximum(lo, [float(v) if v is not None else -np.inf for v in blo])
        hi = np.minimum(hi, [float(v) if v is not None else np.inf for v in bhi])
    else:
        try:
            lo, hi = (np.asarray(v, np.float64).reshape(n) for v in scaling)
        except (TypeError, ValueError):
            raise InputError(f"scaling: expected (lower, upper), two arrays of {n} numbers") \
                from None
        if not np.all(np.isfinite(lo) & np.isfinite(hi) & (hi > lo)):
            raise InputError("scaling: expected finite lower < upper for every variable")
    ok = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
    lo, hi = np.where(ok, lo, -1.0), np.where(ok, hi, 1.0)
    center, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    if np.allclose(center, 0.0, atol=1e-12) and np.allclose(half, 1.0, rtol=1e-12):
        return None
    return center, half


def finish(problem: Problem, relax: MomentRelaxation, conic: Conic,
           sol: _conic.ConicSolution, opts: SolveOptions, build_time: float,
           transform: tuple[np.ndarray, np.ndarray] | None = None,
           coefficients: np.ndarray | None = None) -> PolyoptResult:
    """Verified bound, certificate, extraction and polishing after a Clarabel solve (shared
    with parametric).

    ``problem`` is in the user's variables x; the relaxation may be in u, x = c + w ∘ u
    (``transform = (c, w)``), its constraints normalised (:meth:`Problem.normalised`).
    ``coefficients``: the coefficient slots the relaxation was assembled from (its data are
    then known exactly, see :func:`verify`); None derives them from ``conic``.
    """
    t0 = time.perf_counter()
    n, order = problem.nvars, relax.order
    empty = np.zeros((0, n))
    c_, w_ = transform if transform is not None else (np.zeros(n), np.ones(n))
    common = dict(order=order, size=relax.size, build_time=build_time,
                  solve_time=sol.wall_time_s, solver_status=sol.clarabel_status,
                  iterations=sol.iterations, moment_exponents=relax.moments,
                  scaling=(c_ - w_, c_ + w_) if transform is not None else None)
    y = relax.moment_vector(sol.x) if sol.x.size == relax.free.size else None
    big = float(np.max(np.abs(y))) if y is not None else np.nan
    if sol.solved and not big <= MAX_MOMENT:
        sol = dataclasses.replace(sol, status=Status.numerical_trouble,
                                  clarabel_status=sol.clarabel_status
                                  + f" (moments reach {big:.2g})")
    if not sol.solved:
        bound, nxt, msg = {
            Status.infeasible: (np.inf, None, "the relaxation is infeasible, so the problem "
                                "is infeasible"),
            Status.unbounded: (-np.inf, order + 1, "the relaxation is unbounded below: no "
                               "finite bound at this order (a compact feasible set, e.g. a ball "
                               "constraint, makes the bounds finite)"),
        }.get(sol.status, (np.nan, order + 1,
                           f"Clarabel stopped with {sol.clarabel_status}: no reliable bound"
                           + (" (moments beyond 1e8 mean the relaxation is probably unbounded "
                              "or badly scaled: add a ball constraint or rescale)"
                              if big > MAX_MOMENT else "")))
        return PolyoptResult(bound=bound, bound_solver=bound, certified=False, minimizers=empty,
                             status=status_name(sol.status),
                             next_order=nxt, values=np.zeros(0), best_point=None,
                             best_value=np.nan, gap=np.nan, bound_attained=False,
                             rank_test=None, message=msg,
                             certify_time=time.perf_counter() - t0,
                             moments=np.full(len(relax.moments), np.nan), **common)

    bound_solver = min(sol.objective, sol.dual_objective) + conic.offset
    c_max = float(np.max(np.abs(np.asarray(problem.objective.coefficients)), initial=0.0))
    scale = max(1.0, abs(bound_solver) if np.isfinite(bound_solver) else 0.0, c_max)
    tol = opts.optimality_tol * scale
    t_verify = time.perf_counter()
    vb = _verified(problem, relax, conic, sol, opts, transform, coefficients,
                   bound_solver - VERIFY_TARGET * tol, bound_solver - VERIFY_SLACK * tol)
    t_verify = time.perf_counter() - t_verify
    bound = vb.bound
    # flatness is tested from t = d up; for t below the objective's half-degree the rank test
    # alone does not prove exactness, the attained bound below does
    d = problem.constraint_half_degree
    sparse = getattr(relax, "is_sparse", False)  # per-clique certificate (polyopt.sparsity)
    term = getattr(relax, "sparsity", "none") == "term"  # rank-one test, bound attainment
    rt = (partial(relax.rank_test, coefficients=coefficients) if term
          else relax.rank_test if sparse else partial(rank_test, relax))(
        y, d, d, opts.rank_tol, opts.min_gap)
    # the solver's accuracy is relative to the data (SolveOptions.optimality_tol)
    f = problem.objective

    def refine(x: np.ndarray) -> np.ndarray:
        return _polish(problem, x, opts.feasibility_tol) if opts.polish else x

    mins, vals, reason = empty, np.zeros(0), ""
    extracted_ok = False
    if term:
        reason = ("term sparsity: no flat-extension test, and the point read from the first "
                  "moments (polished) does not attain the verified bound")
    elif rt.passed:
        ex = (relax.extract(y, rt, opts.seed) if sparse
              else extract(relax, y, rt.flat_order, rt.rank, opts.seed))
        if ex is None:
            reason = "the rank test passed but the extraction's linear algebra failed"
        else:
            mins, vals, extracted_ok, reason = _check_extracted(
                problem, c_ + w_ * ex.points, refine, bound, tol, opts, vb)
    else:
        reason = getattr(rt, "reason", "") or (
            f"rank test failed (ranks {rt.ranks}, gaps "
            f"{ {t: float(f'{g:.3g}') for t, g in rt.gaps.items()} })")

    # best feasible point: the extracted ones, else polished guesses read from the moments
    cands = list(mins)
    if not extracted_ok:
        cands += [refine(c_ + w_ * u) for u in (relax.guesses(y) if sparse
                                                 else _guesses(relax, y))]
    cvals = [float(f.evaluate(c)) for c in cands]
    feas = [problem.violation(c) <= opts.feasibility_tol for c in cands]
    best_point, best_value = None, np.nan
    if any(feas):
        k = int(np.argmin([v if ok else np.inf for v, ok in zip(cvals, feas, strict=False)]))
        best_point, best_value = np.asarray(cands[k]), cvals[k]
    gap = best_value - bound
    below = bool(np.isfinite(best_value) and np.isfinite(bound_solver)
                 and best_value - bound_solver < -10 * tol)
    attained = bool(np.isfinite(gap) and abs(gap) <= tol)
    certified = bool(rt.passed and extracted_ok and not below)
    orbit = None if rt.passed else orbit_rank_test(relax, y, opts.rank_tol, opts.min_gap)
    orbit_certified = bool(orbit is not None and orbit.passed and attained and not below)
    certified, certificate = _certificate(term, rt.passed, certified, orbit_certified,
                                          attained and not below)
    if certified and term:
        mins = np.asarray(best_point, np.float64).reshape(1, n)
        vals = np.asarray(f.evaluate(mins)).reshape(-1)
        msg = _term_message(order, rt)
    elif certified:
        msg = (f"global minimum certified at order {order}: rank {rt.rank} flat at t = "
               f"{rt.flat_order}, {len(mins)} minimiser(s)")
        mins = _unique_rows(mins, 1e-6)
        vals = np.asarray(f.evaluate(mins)).reshape(-1)
    elif below:
        msg = (f"a feasible point lies {-gap:.3g} below the bound: the solver's bound is not "
               "reliable (numerical trouble); try solver_options with tighter tolerances")
        mins, vals = empty, np.zeros(0)
    else:
        msg = f"not certified at order {order}: {reason}; try order {order + 1}"
        if not np.isfinite(bound):
            msg += f" ({vb.message})"
        if attained:
            msg += (" (but best_point is feasible and attains the bound: the bound is the "
                    "global minimum and best_point a global minimiser)")
        if orbit_certified:
            msg += (" (orbit certified: the moments are those of the sign orbit of "
                    "best_point)")
        mins, vals = empty, np.zeros(0)
    return PolyoptResult(
        bound=float(bound), bound_solver=float(bound_solver), verification=vb,
        verify_time=t_verify, orbit_test=orbit, orbit_certified=orbit_certified,
        certified=certified, minimizers=mins,
        status=status_name(sol.status),
        next_order=None if certified else order + 1, values=vals, best_point=best_point,
        best_value=float(best_value), gap=float(gap), bound_attained=attained and not below,
        rank_test=rt, message=msg, certificate=certificate,
        certify_time=time.perf_counter() - t0, moments=y, **common,
    )


def _check_extracted(problem: Problem, raw: np.ndarray, refine, bound: float, tol: float,
                     opts: SolveOptions, vb: VerifiedBound):
    """Polish the extracted atoms ``raw`` (k, n) and check each is feasible, attains the
    verified ``bound`` within ``tol`` and stayed within ``max_polish_move``. Returns
    ``(points, values, all passed, reason)``."""
    n = problem.nvars
    pts = np.array([refine(p) for p in raw]).reshape(-1, n)
    moved = np.linalg.norm(pts - raw, axis=1) / (1 + np.linalg.norm(raw, axis=1))
    vals = np.asarray(problem.objective.evaluate(pts)).reshape(-1)
    viol = np.array([problem.violation(p) for p in pts])
    feasible = viol <= opts.feasibility_tol
    attains = np.abs(vals - bound) <= tol  # the verified bound (−inf: never)
    close = moved <= opts.max_polish_move
    ok = bool(np.all(feasible & attains & close))
    reason = ""
    if not ok:
        bad = int(np.argmin(feasible & attains & close))
        reason = (f"extracted point {bad} does not certify: violation {viol[bad]:.2e}, "
                  f"f − bound = {vals[bad] - bound:.2e} (bound verified: "
                  f"{vb.message}), polish moved it {moved[bad]:.2e}")
    return pts, vals, ok, reason


def _certificate(term: bool, rank_passed: bool, flat: bool, orbit: bool,
                 attained: bool) -> tuple[bool, str]:
    """``(certified, certificate)`` (``PolyoptResult.certificate``). Dense and correlative
    relaxations are ``certified`` by the flat extension only; term-sparse ones, which have
    no flat-extension test, by the verified bound attained (``attained``: feasible, within
    the optimality tolerance, no point below the solver's value), named "term_rank_one"
    when the blocks holding 1 also pass the rank-one test (``rank_passed``)."""
    if term:
        return attained, ("term_rank_one" if attained and rank_passed
                          else "bound_attained" if attained else "none")
    return flat, ("flat_extension" if flat else "orbit" if orbit
                  else "bound_attained" if attained else "none")


def _term_message(order: int, rt: Any) -> str:
    return (f"global minimum certified at order {order} (term sparsity): the point read from "
            "the first moments, polished, is feasible and attains the verified bound"
            + (" and the blocks holding 1 are rank one (the only global minimiser)"
               if rt.passed else f" (rank-one test: {rt.reason})"))


def _guesses(relax: MomentRelaxation, y: np.ndarray) -> list[np.ndarray]:
    """Candidate points (in the relaxation's variables) read from the moments.

    The first-order moments; the leading eigenvector of the second moments E[x xᵀ] (for a
    measure on ±x* it is ±x*); and, under sign symmetries, that of each symmetric block of
    E[x xᵀ] (for a measure on the orbit of one point x* each block is x*_B x*_Bᵀ).
    """
    n = relax.nvars
    first = y[1 : n + 1].copy()
    second = relax.moment_matrix(y, 1)[1:, 1:]
    lam, vec = np.linalg.eigh(second)
    whole = vec[:, -1] * np.sqrt(max(lam[-1], 0.0))  # the orbit ±x* without symmetry blocks
    if relax.sym.shape[0] == 0:
        return [first, whole]
    return [first, sign_block_guess(first, second, relax.sym), whole]


def _unique_rows(pts: np.ndarray, tol: float) -> np.ndarray:
    out: list[np.ndarray] = []
    for p in pts:
        if all(np.linalg.norm(p - q) > tol * (1 + np.linalg.norm(q)) for q in out):
            out.append(p)
    return np.array(out).reshape(-1, pts.shape[1])


def _verified(problem: Problem, relax: MomentRelaxation, conic: Conic,
              sol: _conic.ConicSolution, opts: SolveOptions,
              transform: tuple[np.ndarray, np.ndarray] | None,
              coefficients: np.ndarray | None, target: float,
              good: float) -> VerifiedBound:
    """The best verified bound, trying better duals until one reaches ``target`` (the cheap
    repairs) or ``good`` (the second solve).

    1. Clarabel's dual; 2. alternating projections (``safe_bound.refine_dual``); 3. its least
    change complementary to the primal (``safe_bound.complementary_dual``: exact at the
    optimum, it repairs AlmostSolved duals); 4. for unconstrained objectives, an exact rational
    SOS certificate below the solver's value (:func:`_exact_sos`, :mod:`jaxcal.polyopt.exact_sos`:
    no dual of the relaxation is needed, so the unbounded moment traces do not matter); 5. a
    second solve with a strictly feasible dual (:func:`_verify_shifted`, only after a
    full-accuracy solve and above ``good``).
    """
    vb = verify(problem, relax, conic, sol, transform, coefficients)
    if vb.bound >= target or sol.z is None or sol.z.shape != conic.b.shape:
        return vb
    _, _, A_u, _, layout = _verify_data(problem, relax, conic, transform, coefficients)
    tries = (lambda: refine_dual(conic.q, conic.A, layout, sol.z, A_unscaled=A_u),
             lambda: complementary_dual(conic.q, conic.A, conic.b, layout, sol.z, sol.x,
                                        opts.rank_tol, A_unscaled=A_u))
    for make in tries:
        vb = max(vb, verify(problem, relax, conic, sol, transform, coefficients, duals=[make()]),
                 key=lambda v: v.bound)
        if vb.bound >= target:
            return vb
    unconstrained = not (problem.inequalities or problem.equalities
                         or problem.matrix_inequalities)
    if unconstrained and vb.bound < good:
        vb = max(vb, _exact_sos(problem, good, target), key=lambda v: v.bound)
        if vb.bound >= target:
            return vb
    if sol.status == Status.optimal and vb.bound < good:
        vb = max(vb, _verify_shifted(problem, relax, conic, sol, opts, transform, coefficients,
                                     vb), key=lambda v: v.bound)
    return vb


def _exact_sos(problem: Problem, good: float, target: float) -> VerifiedBound:
    """An exact rational SOS certificate of an unconstrained objective below the solver's value
    (:mod:`jaxcal.polyopt.exact_sos`; Peyrl & Parrilo 2008): ``γ = bound_solver − δ`` with
    ``δ`` = 1e-5, 1e-4, 1e-3, 1e-2 of the optimality tolerance (``target`` and ``good`` are
    the solver's value less 1e-3 and 1e-1 of it). The objective is read in the user's
    variables, so the bound needs no change of variables."""
    f = problem.objective
    tol = (target - good) / (VERIFY_SLACK - VERIFY_TARGET)
    solver_value = target + VERIFY_TARGET * tol
    gammas = [solver_value - tol * 10.0**k for k in range(-5, -1)]
    es = exact_sos_bound(np.asarray(f.exponents), np.asarray(f.coefficients, np.float64), gammas)
    if not np.isfinite(es.bound):
        return verified_bound_unavailable(es.message.removeprefix("no exact SOS certificate: ")
                                          + " (exact SOS)")
    return VerifiedBound(es.bound, es.bound, 0.0, 0.0, 0.0, (es.margin,), 0, es.message)


def verify(problem: Problem, relax: MomentRelaxation, conic: Conic, sol: _conic.ConicSolution,
           transform: tuple[np.ndarray, np.ndarray] | None = None,
           coefficients: np.ndarray | None = None,
           zero_diagonals: np.ndarray | None = None,
           duals: list | None = None) -> VerifiedBound:
    """The verified lower bound of a solved relaxation (``safe_bound.verified_bound``).

    The columns are bounded by :func:`safe_bound.moment_bounds` on the box that the user's
    constraints imply (read in the relaxation's variables u). With ``coefficients`` (the slot
    vector the relaxation was assembled from) the svec-unscaled data are rebuilt exactly from
    the relaxation's pattern, which lets unbounded columns be verified. ``duals``: the dual
    vectors to try (default Clarabel's); the best bound is returned.
    """
    if sol.z is None or sol.z.shape != conic.b.shape:
        return verified_bound_unavailable("the solver returned no dual solution")
    m, even, A_u, b_u, layout = _verify_data(problem, relax, conic, transform, coefficients)
    # with and without the floating correction of the bounded columns' residual: the better
    return max((verified_bound(conic.q, conic.A, conic.b, conic.offset, layout, z, m, A_u,
                               b_u, zero_diagonals, correct, even)
                for z in (duals if duals is not None else [sol.z])
                for correct in (True, False)), key=lambda v: v.bound)


def _verify_data(problem: Problem, relax: MomentRelaxation, conic: Conic,
                 transform: tuple[np.ndarray, np.ndarray] | None,
                 coefficients: np.ndarray | None) -> tuple:
    """(column bounds, even columns, A_unscaled, b_unscaled, layout) for :func:`verify`,
    computed once per conic (kept on it)."""
    cached = getattr(conic, "_verify_data", None)
    if cached is not None:
        return cached
    exps = getattr(relax, "moments", None)
    free = getattr(relax, "free", None)
    if exps is not None and free is not None and free.size == conic.A.shape[1]:
        m = moment_bounds(problem, exps[free], transform)
        even = np.all(exps[free] % 2 == 0, axis=1)  # u^α ≥ 0
    else:
        m, even = np.full(conic.A.shape[1], np.inf), None
    A_u, b_u = _unscaled(relax, conic, coefficients)
    layout = getattr(relax, "cone_layout", None) or cone_layout(conic.cones)
    out = (m, even, A_u, b_u, layout)
    conic._verify_data = out
    return out


def verified_bound_unavailable(why: str) -> VerifiedBound:
    return VerifiedBound(-np.inf, np.nan, np.nan, np.nan, np.nan, (), 0,
                         "no verified bound: " + why)


def _unscaled(relax: MomentRelaxation, conic: Conic, coefficients: np.ndarray | None):
    """``A`` and ``b`` without the svec's √2, exactly, from the relaxation's pattern
    (``Σ ±c[slot]`` per entry); (None, None) when the pattern is not the dense relaxation's or a
    sum of several terms is not exact in floating point."""
    names = ("a_pos", "a_slot", "a_w", "b_row", "b_slot", "b_w", "a_indices", "a_indptr", "nnz")
    if coefficients is None or not all(hasattr(relax, k) for k in names):
        return None, None
    c = np.append(np.asarray(coefficients, np.float64), 1.0)
    sq2 = np.sqrt(2.0)
    out = []
    for pos, slot, w, size in ((relax.a_pos, relax.a_slot, relax.a_w, relax.nnz),
                               (relax.b_row, relax.b_slot, relax.b_w, conic.b.size)):
        aw = np.abs(w)
        if not np.all((aw == 1.0) | (aw == sq2)) or slot.size and slot.max() >= c.size:
            return None, None
        terms = np.sign(w) * c[slot]
        vals = np.bincount(pos, weights=terms, minlength=size)
        dup = np.nonzero(np.bincount(pos, minlength=size) > 1)[0]
        for p in dup:  # a sum of several terms must be exact
            from fractions import Fraction

            if sum((Fraction(float(t)) for t in terms[pos == p]), Fraction(0)) != vals[p]:
                return None, None
        out.append(vals)
    A = sp.csc_matrix((out[0], relax.a_indices, relax.a_indptr), shape=conic.A.shape)
    return A, out[1]


def _verify_shifted(problem: Problem, relax: MomentRelaxation, conic: Conic,
                    sol: _conic.ConicSolution, opts: SolveOptions,
                    transform: tuple[np.ndarray, np.ndarray] | None,
                    coefficients: np.ndarray | None, first: VerifiedBound,
                    tries: int = SHIFT_TRIES) -> VerifiedBound:
    """A second solve whose dual is strictly inside the PSD cones, then :func:`verify`.

    An interior-point dual at the optimum has singular ``Z_j`` (their kernels hold the
    minimisers' monomial vectors), so rounding makes ``λ_min`` slightly negative; that costs
    ``λ_min · tr S`` in the bound, and everything when ``tr S`` has no bound (unconstrained
    problems). Solving ``min qᵀx − ε Σ_{r ∈ D} s_r(x)`` (``D``: the PSD diagonal rows) instead
    gives a dual ``z_ε`` with ``z = z_ε + ε 1_D`` feasible for the original problem and
    ``Z_j ⪰ εI`` (Jansson et al. 2007 perturb the same way). Unconstrained problems leave out
    the basis monomials outside half the Newton polytope of the objective (a penalty there
    would make the relaxation unbounded) and zero them in the certificate instead. The bound
    loses about ``ε Σ_D s_r(x*)``; ``ε`` is ten times the first attempt's negativity.
    """
    from scipy.optimize import linprog

    layout = getattr(relax, "cone_layout", None) or cone_layout(conic.cones)
    diag = psd_diagonal_rows(layout)
    zero = None
    unconstrained = not (problem.inequalities or problem.equalities
                         or problem.matrix_inequalities)
    if unconstrained:
        supp = relax.problem_supports[0].astype(np.float64)
        col = conic.A.tocsr()
        zero = np.zeros(diag.size, bool)
        for r in np.nonzero(diag)[0]:
            lo, hi = col.indptr[r], col.indptr[r + 1]
            if hi - lo != 1:
                continue  # the constant entry (no column) or a sum: kept
            alpha = relax.moments[relax.free[col.indices[lo]]].astype(np.float64)
            k = supp.shape[0]
            lp = linprog(np.zeros(k), A_eq=np.vstack([supp.T, np.ones((1, k))]),
                         b_eq=np.append(alpha, 1.0), bounds=(0, None), method="highs")
            zero[r] = lp.status != 0  # 2β outside conv(supp f): β not in ½ N(f)
        # a diagonal entry that alone carries a moment absent from f must vanish too
        for _ in range(len(layout) * max((d for _, d in layout), default=1)):
            keep = ~dropped_rows(layout, zero)
            cnt = np.diff(col[np.nonzero(keep)[0]].tocsc().indptr)
            nnz1 = diag & keep & ~zero & (np.diff(col.indptr) == 1)
            cols = col.indices[col.indptr[:-1][nnz1]]
            forced = (cnt[cols] == 1) & (conic.q[cols] == 0)
            if not np.any(forced):
                break
            zero[np.nonzero(nnz1)[0][forced]] = True
    lams = [v for v in first.min_eigenvalues if np.isfinite(v)]
    eps = 10.0 * max([1e-9] + [-v for v in lams])
    best = first
    for _ in range(tries):
        vb = _solve_shifted(problem, relax, conic, opts, transform, coefficients, layout, diag,
                            zero, eps, sol.z)
        best = max(best, vb, key=lambda v: v.bound)
        if np.isfinite(vb.bound) and min(vb.min_eigenvalues, default=0.0) >= 0:
            break
        eps *= 10.0
    return best


def _solve_shifted(problem, relax, conic, opts, transform, coefficients, layout, diag, zero,
                   eps, first_lams=None) -> VerifiedBound:
    """One solve of :func:`_verify_shifted` with the shift ``eps`` (``first_lams``: the first
    dual, svec; the blocks where its λ_min exceeds ``eps`` are not shifted)."""
    first = verified_bound_unavailable(f"the shifted solve (ε = {eps:.1e}) failed")
    keep = ~dropped_rows(layout, zero)
    D = diag & keep
    if first_lams is not None:  # shift only the blocks whose dual is not well inside the cone
        block = np.cumsum(np.concatenate([[0], [d * (d + 1) // 2 if k == "psd" else d
                                                for k, d in layout]])).astype(int)
        neg = np.zeros(diag.size, bool)
        for (k, d), lo, hi in zip(layout, block[:-1], block[1:], strict=True):
            if k == "psd":
                Z = np.zeros((d, d))
                jj, ii = np.tril_indices(d)  # svec order: column jj, row ii ≤ jj
                Z[ii, jj] = first_lams[lo:hi] / np.where(ii == jj, 1.0, np.sqrt(2.0))
                Z = Z + np.triu(Z, 1).T
                neg[lo:hi] = np.linalg.eigvalsh(Z)[0] < eps  # not comfortably inside
        D &= neg
    A = conic.A.tocsr()
    q_eps = conic.q + eps * np.asarray(A[np.nonzero(D)[0]].sum(axis=0)).reshape(-1)
    # the relaxation without the zeroed rows (columns left in no row dropped too)
    A_red = A[np.nonzero(keep)[0]].tocsc()
    used = np.diff(A_red.indptr) > 0
    if np.any(~used & (q_eps != 0)):
        return first
    red_layout = reduced_layout(layout, keep)
    s = _conic.settings(opts.solver_options, psd_sides=[d for k, d in red_layout if k == "psd"])
    sol2 = _conic.run(_conic.make_solver(q_eps[used], A_red[:, np.nonzero(used)[0]],
                                         conic.b[keep], _conic.cones(red_layout), s))
    if not sol2.solved or sol2.z is None:
        return first
    z = np.zeros(conic.b.size)
    z[keep] = sol2.z
    z[D] += eps
    return verify(problem, relax, conic, dataclasses.replace(sol2, z=z), transform,
                  coefficients, zero)
