"""Global warm start for bilinear constraints: a polynomial problem solved by moment relaxation.

The warm start of :mod:`jaxcal.stability.warm_start` minimises the linear design-matrix fit
``½|A k − c|²`` over the radial coefficients ``k = (a1 … an, b1 … bm)`` subject to shape
constraints "``P_j(x; k) ≥ 0`` on ``[0, x̄]``". For rational models ``injective``,
``increasing`` and ``decreasing`` are bilinear in ``(f, g)``: the problem is non-convex and the
sequential convex method there is local. Heller, Henrion & Pajdla (ACCV 2014, "Stable Radial
Distortion Calibration by Polynomial Matrix Inequalities Programming") initialise with a global
polynomial (PMI) programme instead; this module does that with :func:`jaxcal.polyopt.solve`
(Lasserre's moment relaxations, flat-extension rank test, extraction of the minimisers).

Formulation (``docs/stability.md``, "Global warm start"):

- **variables**: whitened coefficients ``z = w R (κ − κ_ls)``, ``k = D κ`` (``D = diag(t̄^−deg)``,
  ``A D = Q R``, ``κ_ls`` the unconstrained least-squares solution), so the objective is
  ``obj(k) = obj_ls + ½|z|²/w²`` (6 variables for the 3/3 rational model); ``w`` makes
  ``½|z|² = 1`` at the best feasible point known (first the local method's result ``k_loc``;
  re-whitened each round). Lifting the residual this way keeps the
  conditioning of ``R`` (rational design matrices reach ~1e8) instead of ``RᵀR``;
- **the ball**: ``|z|² ≤ 2 (1 + BALL_SLACK)``, the objective's sublevel set at the best
  feasible point known: it holds every point at least as good, so it removes no candidate for
  the minimum, and it makes the relaxation compact;
- **constraints**: each constraint polynomial, forced roots at 0 divided out and rescaled to
  ``x = t/t̄ ∈ [0, 1]`` (:func:`jaxcal.stability._forms.constraint_forms`: its coefficients
  are exact quadratic forms in ``k``), is imposed at sample points ``x_i``:
  ``ĥ_j(x_i; k)/s_j ≥ τ`` — one scalar polynomial inequality of degree ≤ 2 in ``z`` per sample
  (the Gram matrices of the Markov–Lukács form would add ~20 variables, out of reach of an
  order-2 relaxation). ``s_j`` is the largest coefficient of ``ĥ_j(·; k_loc)`` (the
  normalisation of the Gram check) and ``τ = margin/2``, the margin the local method accepts
  its iterates at. ``T`` below is the set of ``k`` with ``ĥ_j/s_j ≥ τ`` on the whole ``[0, 1]``;
  the first samples are the near-active local minima of ``ĥ_j(·; k_loc)`` and the violated
  ones of ``ĥ_j(·; k_hint)``;
- **exchange**: the sampled problem is a relaxation of the semi-infinite one (its feasible set
  contains ``T``), so its global minimum is a lower bound on the minimum over ``T``. After each
  solve the minimum of every ``ĥ_j`` on ``[0, 1]`` at the candidate (extracted minimiser, or
  the relaxation's best point) is found; where it falls below ``τ/2`` its argmin joins the
  samples and the problem is solved again (Hettich & Kortanek, "Semi-infinite programming:
  theory, methods, and applications", SIAM Review 35 (1993));
- **not tight** (the rank test fails at order ``MAX_ORDER``): if the relaxation's best point
  is feasible and better than the best known, the local method restarts from it
  (``improve``), the ball shrinks to the new objective, and the relaxation is solved again —
  a smaller ball often makes it tight. Otherwise the best point found is returned,
  uncertified, with the bound.

**Certificate.** ``certified`` is true when the moment relaxation is certified (rank test,
extracted minimiser feasible and attaining the bound to ``CERT_TOL`` of the objective
``½|A k − c|²``: ``PolyoptResult.certified``; or, the rank test failing, the relaxation's best point
feasible and attaining it: ``PolyoptResult.bound_attained``) and ``k*`` satisfies the
constraints on the whole interval — the exact :func:`jaxcal.stability.diagnose` and a Gram
feasibility solve with margin ``τ/2``. Then no coefficient vector of ``T`` has an objective
below ``bound`` (up to the relaxation's tolerance) and ``k*`` attains it. The ball shrinks only
to points that meet the sampled margin to ``CONTAINS_TOL`` (the local method's points sit on
``τ`` in their own normalisation, a few % from ``s_j``): a margin short by 10 % of ``τ`` moves
the minimum over ``T`` by about ``0.1 τ ≈ 5e-8`` of ``½|z|²``, far inside the ball's slack.
Everything is host-side numpy and Clarabel.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import numpy as np

from jaxcal import polyopt as po
from jaxcal.stability._forms import constraint_forms
from jaxcal.stability.families import RadialFamily

BALL_SLACK = 1e-3  # relative slack of the ball ½|z|² ≤ (that of the best known point)
MIN_ORDER = 2  # lowest relaxation order tried (order 1, Shor's, is seldom tight here)
MAX_ORDER = 2  # highest relaxation order tried
MAX_ROUNDS = 8  # exchange rounds
MIN_EXCESS = 1e-14  # relative: below this k_loc is the least-squares fit, nothing to do
MAX_CONDITION = 1e13  # of R (A D = QR): beyond it the whitening k = k_ls + R⁻¹ z/w is unsafe
CERT_TOL = 1e-4  # optimality tolerance of the certificate, relative to the objective
NEAR_ACTIVE = 1e-2  # first samples: local minima of ĥ(·; k_loc) below this (normalised)
CONTAINS_TOL = 0.1  # relative, on τ: a point counts as meeting the sampled margin
EXCHANGE_GRID = 2001  # grid of [0, 1] refined by the derivative's roots, for min ĥ


@dataclasses.dataclass(frozen=True)
class GlobalFit:
    """Result of :func:`global_fit`.

    Attributes:
      coefficients: (n + m,) the certified global minimiser ``k*``; or, not certified, the
        better feasible point found from the relaxation's (``improved``); else None.
      certified: certified globally optimal (module docstring); ``k*`` is then feasible.
      feasible: ``coefficients`` pass the exact diagnosis and the Gram check.
      bound: lower bound on ``½|A k − c|²`` over every ``k`` meeting the constraints with
        margin ``τ`` (the largest over the rounds; −inf if no round gave one, nan when
        nothing ran): the local result is within ``objective_local − bound`` of the global
        minimum even when not certified.
      objective: ``½|A k − c|²`` at ``coefficients`` (nan if None).
      order: relaxation order of the last solve; rounds: rounds run (exchange, ball shrink);
      samples: sample points in the last round (all constraints together).
      status: the last :class:`jaxcal.polyopt.PolyoptResult` status ("not run" if none ran).
      message: why it stopped.
      gram: the Gram matrices of ``coefficients`` (as :func:`warm_start` returns them) or ().
      improved: not certified, but the relaxation's point was feasible and better than the
        local result, and the local method restarted from it (``improve``) gave
        ``coefficients``.
      time_s: wall time.
    """

    coefficients: np.ndarray | None
    certified: bool
    feasible: bool
    bound: float
    objective: float
    order: int
    rounds: int
    samples: int
    status: str
    message: str
    gram: tuple
    improved: bool
    time_s: float


def _quadratic_polynomial(c0: float, b: np.ndarray, Q: np.ndarray) -> po.Polynomial:
    """``c0 + b·z + ½ zᵀ Q z`` as a :class:`jaxcal.polyopt.Polynomial` in ``len(b)`` variables."""
    n = b.size
    eye = np.eye(n, dtype=np.int64)
    iu, ju = np.triu_indices(n)
    exps = np.concatenate([np.zeros((1, n), np.int64), eye, eye[iu] + eye[ju]])
    quad = np.where(iu == ju, 0.5, 1.0) * Q[iu, ju]
    return po.Polynomial(exps, np.concatenate([[c0], b, quad]), n)


def _min_on_unit(h: np.ndarray) -> tuple[float, float]:
    """(min, argmin) of the ascending polynomial ``h`` on ``[0, 1]`` (float: grid + the
    real roots of ``h′`` — for choosing exchange points; the certificate is exact elsewhere)."""
    x = np.linspace(0.0, 1.0, EXCHANGE_GRID)
    if h.size > 2:
        r = np.polynomial.polynomial.polyroots(np.polynomial.polynomial.polyder(h))
        r = r.real[(np.abs(r.imag) < 1e-9) & (r.real > 0) & (r.real < 1)]
        x = np.concatenate([x, r])
    v = np.polynomial.polynomial.polyval(x, h)
    i = int(np.argmin(v))
    return float(v[i]), float(x[i])


def _merge(pts: list[float], tol: float = 1e-12) -> list[float]:
    """Sorted points with near-duplicates (closer than ``tol``) removed."""
    out: list[float] = []
    for x in sorted(pts):
        if not out or x - out[-1] > tol:
            out.append(float(x))
    return out


def _local_minima(h: np.ndarray) -> list[float]:
    """Points of ``[0, 1]`` where ``h`` has a local minimum (grid), endpoints included."""
    x = np.linspace(0.0, 1.0, 257)
    v = np.polynomial.polynomial.polyval(x, h)
    left = np.concatenate([[np.inf], v[:-1]])
    right = np.concatenate([v[1:], [np.inf]])
    return [float(t) for t in x[(v <= left) & (v <= right)]]


class _Sampled:
    """The constraints of the sampled problem in the whitened variables ``z``.

    ``blocks``: per constraint ``(name, e, E, H)`` with ``ĥ_j(x; k)/s_j`` = ``Σ_i x^i (e_i +
    E_i k + ½ kᵀ H_i k)`` (ascending in ``x ∈ [0, 1]``); ``k = k0 + N z`` (``N`` is set for each
    round's whitening).
    """

    def __init__(self, family, names, r_max, k_ref, k0, N, tau):
        forms = constraint_forms(family, names, r_max, margin=0.0)
        self.blocks = []
        r0 = 0
        for name, rows, s in zip(forms.blocks, forms.rows, forms.scale, strict=True):
            rng = slice(r0, r0 + rows)
            blk = (name, forms.e[rng] * s, forms.E[rng] * s, forms.H[rng] * s)
            r0 += rows
            s_j = float(np.max(np.abs(self._h(blk, k_ref))))
            self.blocks.append((name, blk[1] / s_j, blk[2] / s_j, blk[3] / s_j))
        self.k0, self.N, self.tau = k0, N, tau

    @staticmethod
    def _h(blk, k) -> np.ndarray:
        _, e, E, H = blk
        return e + E @ k + 0.5 * np.einsum("cij,i,j->c", H, k, k)

    def h(self, k) -> list[np.ndarray]:
        """Per constraint, the ascending coefficients of ``ĥ_j(·; k)/s_j`` in ``x``."""
        return [self._h(blk, np.asarray(k, float)) for blk in self.blocks]

    def initial(self, k_local, k_hint) -> list[list[float]]:
        """First samples: the local minima of ``ĥ_j`` at ``k_local`` within ``NEAR_ACTIVE`` of
        the bound, and those where ``k_hint`` violates it."""
        out = [[] for _ in self.blocks]
        for k, lim in ((k_local, NEAR_ACTIVE), (k_hint, self.tau)):
            if k is None:
                continue
            for pts, h in zip(out, self.h(k), strict=True):
                pts += [x for x in _local_minima(h)
                        if np.polynomial.polynomial.polyval(x, h) < lim]
        return [_merge(pts) for pts in out]

    def polynomials(self, samples) -> list[po.Polynomial]:
        """``ĥ_j(x_i; k0 + N z)/s_j − τ ≥ 0`` for every sample, as polynomials in ``z``."""
        k0, N = self.k0, self.N
        polys = []
        for (name, e, E, H), xs in zip(self.blocks, samples, strict=True):
            for x in xs:
                v = x ** np.arange(e.size)
                ex, Ex, Hx = v @ e, v @ E, np.einsum("c,cij->ij", v, H)
                c = ex + Ex @ k0 + 0.5 * k0 @ Hx @ k0 - self.tau
                b = (Ex + Hx @ k0) @ N
                Q = N.T @ Hx @ N
                if not (np.any(b) or np.any(Q)):  # e.g. ĥ(0) = 1 for every k
                    if c < 0:
                        raise AssertionError(f"constraint {name!r} fails for every k at x={x}")
                    continue
                polys.append(_quadratic_polynomial(c, b, Q))
        return polys

    def contains(self, k) -> bool:
        """``ĥ_j(x; k)/s_j ≥ τ (1 − CONTAINS_TOL)`` on ``[0, 1]`` for every constraint (float
        minimum: the local method's points sit on ``τ`` at their active constraints)."""
        return all(_min_on_unit(h)[0] >= self.tau * (1.0 - CONTAINS_TOL) for h in self.h(k))

    def exchange(self, samples, k) -> bool:
        """Add to ``samples`` the argmin of each ``ĥ_j(·; k)`` that falls below ``τ/2``;
        whether any was added."""
        added = False
        for xs, h in zip(samples, self.h(k), strict=True):
            v, x = _min_on_unit(h)
            if v < 0.5 * self.tau and all(abs(x - t) > 1e-12 for t in xs):
                xs.append(x)
                added = True
        return added


def global_fit(
    prob,
    family: RadialFamily,
    names: Sequence[str],
    r_max: float,
    margin: float,
    k_local: np.ndarray,
    feasible_at: Callable[[np.ndarray, float], tuple | None],
    is_stable: Callable[[np.ndarray], bool],
    *,
    k_hint: np.ndarray | None = None,
    improve: Callable[[np.ndarray, tuple], tuple[np.ndarray, tuple]] | None = None,
    max_order: int = MAX_ORDER,
    max_rounds: int = MAX_ROUNDS,
    options: po.SolveOptions | None = None,
) -> GlobalFit:
    """Globally optimal warm-start coefficients by moment relaxation (module docstring).

    Args:
      prob: the least-squares data of :func:`jaxcal.stability.warm_start` (attributes ``R``,
        ``col_scale``, ``k_ls``, ``obj_ls`` and ``objective(k)``, with ``A D = Q R``).
      family, names, r_max: radial family, constraint names, interval ``[0, r_max]``.
      margin: the warm start's margin ``μ``; samples are imposed with ``τ = μ/2``.
      k_local: (n + m,) a feasible point (the local method's result): sets ``w``, the first
        ball and the normalisations ``s_j``.
      feasible_at: ``feasible_at(k, margin)`` → Gram matrices or None (the warm start's Gram
        feasibility solve).
      is_stable: ``is_stable(k)`` → the exact diagnosis passes.
      k_hint: (n + m,) another point whose violated constraint minima seed the samples (e.g.
        the fit under the affine constraints, which violates the bilinear ones).
      improve: ``improve(k, gram)`` → ``(k', gram')``, a local method started from a feasible
        ``k`` (the warm start's sequential convex steps). When the relaxation is not tight but
        its point is feasible and better, it is improved this way and the ball shrunk to the
        new objective before the next round.
      max_order: highest relaxation order (from ``MIN_ORDER``); max_rounds: rounds (exchange
        or ball shrinking).
      options: :class:`jaxcal.polyopt.SolveOptions` (default: ``optimality_tol = CERT_TOL``,
        taken relative to the objective at the best point).
    """
    t0 = time.perf_counter()
    options = options or po.SolveOptions(optimality_tol=CERT_TOL)
    k_local = np.asarray(k_local, float)
    tau = 0.5 * margin
    excess = prob.objective(k_local) - prob.obj_ls
    why = ("the local result is the least-squares fit: nothing to improve"
           if not excess > MIN_EXCESS * max(prob.obj_ls, 1e-300) else
           "the design matrix is rank-deficient: the whitening is undefined"
           if not np.linalg.cond(prob.R) < MAX_CONDITION else None)
    if why:
        return GlobalFit(None, False, False, np.nan, np.nan, 0, 0, 0, "not run", why, (), False,
                         time.perf_counter() - t0)
    r_inv = prob.col_scale[:, None] * np.linalg.inv(prob.R)  # k = k_ls + r_inv · (z / w)
    sampled = _Sampled(family, names, r_max, k_local, prob.k_ls, r_inv, tau)
    samples = sampled.initial(k_local, k_hint)
    z = po.variables(family.n_radial)
    objective = sum(0.5 * zi * zi for zi in z)
    ball = 2.0 * (1.0 + BALL_SLACK) - sum(zi * zi for zi in z)
    best, best_gram, improved = k_local, (), False  # the best point known to lie in T
    bound, msg, res, order = -np.inf, "", None, MIN_ORDER
    for rounds in range(1, max_rounds + 1):
        # whitened at the best point: ½|z_best|² = 1, so every k of T at least as good lies in
        # the ball, and the solver's accuracy is relative to the current excess
        w = 1.0 / np.sqrt(prob.objective(best) - prob.obj_ls)
        sampled.N = r_inv / w
        ineq = [ball, *sampled.polynomials(samples)]
        # the certificate's tolerance: CERT_TOL of the objective itself (not of ½|z|²)
        opts = dataclasses.replace(options, optimality_tol=options.optimality_tol
                                   * prob.objective(best) * w**2)
        for order in range(min(MIN_ORDER, max_order), max_order + 1):
            res = po.solve(objective, inequalities=ineq, order=order, options=opts)
            if res.certified or res.status not in ("optimal", "optimal_inaccurate"):
                break
        if np.isfinite(res.bound):
            bound = max(bound, prob.obj_ls + res.bound / w**2)  # each round's is a lower bound
        # a certified minimiser, or (rank test failed) the best point, which may still attain
        # the bound: that certifies the minimum too (PolyoptResult.bound_attained)
        tight = bool(res.certified or res.bound_attained)
        zs = res.minimizers[np.argmin(res.values)] if res.certified else res.best_point
        if zs is None:
            msg = f"no point from the relaxation: {res.message}"
            break
        k_star = prob.k_ls + sampled.N @ zs
        if sampled.exchange(samples, k_star):  # violates between samples: sample there
            msg = f"the exchange did not converge in {max_rounds} rounds"
            continue
        gram = feasible_at(k_star, 0.5 * tau)
        feas = gram is not None and is_stable(k_star)
        if tight and feas:
            return GlobalFit(k_star, True, True, bound, prob.objective(k_star), order, rounds,
                             sum(map(len, samples)), res.status,
                             "certified: the sampled relaxation is tight and its minimiser "
                             "satisfies the constraints on the whole interval", gram, False,
                             time.perf_counter() - t0)
        if tight:
            msg = "the minimiser of the sampled problem fails the exact or the Gram check"
            break
        msg = (f"the relaxation is not certified at order ≤ {max_order} ({res.message})")
        if not (feas and prob.objective(k_star) < prob.objective(best) and improve):
            break
        k_new, g_new = improve(k_star, gram)
        if not prob.objective(k_new) < prob.objective(best):
            break
        best, best_gram, improved = k_new, g_new, True
        if not sampled.contains(k_new):  # the ball may only shrink to a point of T
            break
    k_out = best if improved else None
    return GlobalFit(k_out, False, improved, bound,
                     prob.objective(k_out) if improved else np.nan, order, rounds,
                     sum(map(len, samples)), res.status if res is not None else "not run",
                     msg, best_gram if improved else (), improved, time.perf_counter() - t0)
