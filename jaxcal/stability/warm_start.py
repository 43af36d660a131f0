"""Warm start: the linearised distortion fit under Gram constraints, solved by Clarabel.

With the intrinsics and poses fixed, let ``p_i`` be the undistorted normalised points (from the
poses) and ``û_i`` the observed normalised distorted points (``K⁻¹ q_i``). The radial model
``û = L(x) p`` with ``L = f/g`` gives the residual (``docs/stability.md``, "Warm start")

    ρ_i = w_i · ( g(x_i) (û_i − o_i) − f(x_i) p_i ) ∈ ℝ²,

linear in the radial coefficients ``k = (a1 … an, b1 … bm)`` (``o_i``: the non-radial part of
the distortion at ``p_i``, held fixed; 0 by default). For ``fisheye`` the input point is
``θ_i · p_i/|p_i|`` (``x_i = θ_i``); for ``division`` (whose certified map is the
undistortion) the roles swap: ``g(x_i) p_i − û_i`` with ``x_i = |û_i|``.

Minimising ``½ Σ |ρ_i|²`` subject to the Markov–Lukács equalities of
:mod:`jaxcal.stability.system` and ``S_j, T_j ⪰ 0`` is a convex QP with PSD cones; Clarabel
takes the quadratic objective directly (no Schur complement / epigraph LMI).

**Bilinear constraints** (``injective``, ``increasing``, ``decreasing`` for rational models)
are not convex in ``k``. They are handled by a local method that keeps every iterate feasible:

1. the fit with the affine constraints only; if it already satisfies the bilinear ones (checked
   by a Gram feasibility solve at fixed ``k``) it is returned;
2. otherwise a feasible start: the denominator is fixed (at that fit's ``g`` when it stays
   above ``HEALTHY_DENOMINATOR`` on the interval, else ``g = 1``) and the numerator solved —
   with ``g`` fixed every constraint is affine in ``f``;
3. sequential convex steps: each bilinear constraint is linearised at the current point
   (``P(f,g) = P(f0,g) + P(f,g0) − P(f0,g0) + B(f−f0, g−g0)``, the last term dropped), the
   convex QP solved jointly in ``(f, g)``, and the step halved until the true constraints hold
   (with half the margin, checked by a Gram feasibility solve). The objective is convex, so
   every accepted step decreases it.

The result is feasible and locally improved, not a global optimum of the non-convex problem.
4. the global step (``global_step=True``, the default): the same problem posed as a polynomial
   problem and solved by the moment relaxations of :mod:`jaxcal.polyopt`, as Heller, Henrion &
   Pajdla (ACCV 2014) initialise with a polynomial matrix inequality programme
   (:mod:`jaxcal.stability.global_warm`). Its result is kept when the relaxation is certified
   (rank test, extraction, the exact diagnosis) and not worse than step 3's (``method =
   "polyopt"``, ``certified_global``); when it is not tight but its point is feasible and
   better, step 3 is run again from there; otherwise step 3's result stays
   (``method = "sequential-convex"``).

The constrained refinement on the true reprojection error comes after.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import numpy as np

from jaxcal import _conic
from jaxcal._errors import InputError
from jaxcal._status import Status
from jaxcal.stability.constraints import expand, is_bilinear
from jaxcal.stability.diagnose import Diagnosis, diagnose
from jaxcal.stability.families import (
    RadialFamily,
    model_length,
    radial_coefficients,
    radial_family,
    radial_indices,
)
from jaxcal.stability.global_warm import GlobalFit, global_fit
from jaxcal.stability.gram import markov_lukacs, psd_cones
from jaxcal.stability.system import ConstraintSystem, build_system

METHOD_UNCONSTRAINED = "unconstrained"
METHOD_CONVEX = "convex"
METHOD_LOCAL = "sequential-convex"
METHOD_GLOBAL = "polyopt"
HEALTHY_DENOMINATOR = 0.05  # min of g on [0, r̄] (g(0) = 1) to start the bilinear fit from it
MAX_BACKTRACK = 12


@dataclasses.dataclass(frozen=True)
class GramBlocks:
    """Gram matrices of one constraint (in the scaled variable ``x = t/t̄``, see
    :mod:`jaxcal.stability.system`): ``ĥ − margin = ML(svec S, svec T)``; ``min_eigenvalue``
    their smallest eigenvalue (computed when first read: most solves' Gram matrices never are)."""

    name: str
    S: np.ndarray
    T: np.ndarray

    @functools.cached_property
    def min_eigenvalue(self) -> float:
        return _min_eigenvalue(self.S, self.T)


@dataclasses.dataclass(frozen=True)
class WarmStart:
    """Result of :func:`warm_start`.

    Attributes:
      coefficients: (n + m,) radial coefficients ``(a1 … an, b1 … bm)``.
      model_coefficients: the model's full vector with the radial entries replaced (other
        entries, e.g. OpenCV's p1 p2, from ``coeffs0`` or 0).
      gram: Gram matrices of the last solve, one entry per constraint block.
      status: Clarabel's status name of the last solve (``ConicSolution.clarabel_status``:
        "Solved", "AlmostSolved", ...; "Infeasible" when the fixed-denominator systems are
        infeasible, "NotRun" when no solve ran); solved: whether it was Solved/AlmostSolved
        (:class:`jaxcal._status.Status` ``optimal`` or ``optimal_inaccurate``).
      objective: ``½ Σ |ρ_i|²`` at the result.
      unconstrained_objective: the same for the unconstrained least-squares fit (reference).
      bilinear_steps: conic solves spent on bilinear constraints (0: none was needed).
      certified: the independent :func:`diagnose` passes on ``[0, r_max]``.
      diagnosis: that diagnosis (None when :func:`warm_start` ran with ``certify=False``).
      solve_time_s: total Clarabel solve time of the convex subproblems (its own clock).
      method: which fit the coefficients come from: ``"unconstrained"`` (the least-squares
        fit satisfies every constraint), ``"convex"`` (the fit under the affine constraints,
        which satisfies the bilinear ones too, or no bilinear constraint), ``"polyopt"`` (the
        moment relaxation of :mod:`jaxcal.stability.global_warm`, certified) or
        ``"sequential-convex"`` (the local method: the relaxation was not run, not tight, or
        not better).
      certified_global: the coefficients are certified globally optimal: the least-squares
        minimum, a convex problem solved to optimality, or the certified relaxation
        (:mod:`jaxcal.stability.global_warm` says for which feasible set); and the exact
        diagnosis passes. False for the local method.
      objective_local, objective_polyopt: the objectives of the local method's and of the
        relaxation's results when they ran (None otherwise).
      global_fit: the :class:`jaxcal.stability.global_warm.GlobalFit` when it ran.
      local_from_polyopt: the relaxation was not tight but its point was feasible and better
        than the local result; the local method was run again from it and its result kept
        (``method`` stays ``"sequential-convex"``; ``objective_local`` is the first run's).
    """

    coefficients: np.ndarray
    model_coefficients: np.ndarray
    gram: tuple[GramBlocks, ...]
    status: str
    solved: bool
    objective: float
    unconstrained_objective: float
    bilinear_steps: int
    certified: bool
    diagnosis: Diagnosis | None
    solve_time_s: float
    method: str = "unconstrained"
    certified_global: bool = False
    objective_local: float | None = None
    objective_polyopt: float | None = None
    global_fit: GlobalFit | None = None
    local_from_polyopt: bool = False

    def summary(self) -> dict:
        """JSON-ready summary (the ``warm_start`` entry of ``extras["stability"]``)."""
        g = self.global_fit
        return {
            "status": self.status,
            "objective": self.objective,
            "unconstrained_objective": self.unconstrained_objective,
            "method": self.method,
            "certified_global": self.certified_global,
            "objective_local": self.objective_local,
            "objective_polyopt": self.objective_polyopt,
            "local_from_polyopt": self.local_from_polyopt,
            "polyopt": None if g is None else {
                "certified": g.certified, "bound": g.bound, "order": g.order,
                "rounds": g.rounds, "samples": g.samples, "status": g.status,
                "message": g.message, "time_s": g.time_s},
        }


def design_matrix(
    family: RadialFamily, p, u_hat, offset=None, weights=None
) -> tuple[np.ndarray, np.ndarray]:
    """``(A, c)`` with residuals ``ρ = A k − c`` stacked as (2N,) (x then y per point).

    Args:
      family: radial family.
      p: (N, 2) undistorted normalised points (or (N, 3) camera-frame points, needed for
        fisheye rays past 90°).
      u_hat: (N, 2) observed normalised distorted points.
      offset: (N, 2) non-radial part of the distortion held fixed (default 0).
      weights: (N,) residual weights (default 1).
    """
    p = np.asarray(p, float)
    u = np.asarray(u_hat, float)
    N = u.shape[0]
    if u.ndim != 2 or u.shape[1] != 2 or p.ndim != 2 or p.shape[0] != N or p.shape[1] not in (2, 3):
        raise InputError(f"p must be (N, 2) or (N, 3) and u_hat (N, 2), got {p.shape}, {u.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(u))):
        raise InputError("p and u_hat must be finite")
    if p.shape[1] == 3:
        if family.argument == "theta":
            rho = np.hypot(p[:, 0], p[:, 1])
            theta = np.arctan2(rho, p[:, 2])
            unit = np.where(rho[:, None] > 0, p[:, :2] / np.where(rho > 0, rho, 1.0)[:, None], 0.0)
            p_in = theta[:, None] * unit
        else:
            if np.any(p[:, 2] <= 0):
                raise InputError("camera-frame points must have Z > 0 for pinhole models")
            p_in = p[:, :2] / p[:, 2:3]
    elif family.argument == "theta":
        rho = np.hypot(p[:, 0], p[:, 1])
        scale = np.where(rho > 0, np.arctan(rho) / np.where(rho > 0, rho, 1.0), 1.0)
        p_in = p * scale[:, None]
    else:
        p_in = p
    if offset is not None:
        o = np.asarray(offset, float)
        if o.shape != u.shape:
            raise InputError(f"offset must have shape {u.shape}, got {o.shape}")
        u = u - o
    w = np.ones(N) if weights is None else np.asarray(weights, float)
    if w.shape != (N,) or np.any(w < 0) or not np.all(np.isfinite(w)):
        raise InputError(f"weights must be (N,) = ({N},) non-negative, got shape {w.shape}")
    if family.argument == "r_d":  # division: g(|û|) p − f û, f = 1
        src, dst = u, p_in
    else:
        src, dst = p_in, u
    x = np.hypot(src[:, 0], src[:, 1])
    t = x**family.power
    pw_f = t[:, None] ** np.arange(1, family.n + 1)[None, :]
    pw_g = t[:, None] ** np.arange(1, family.m + 1)[None, :]
    # ρ = (g·dst − f·src) w = (dst − src) w + Σ b_j t^j dst w − Σ a_i t^i src w
    A = np.concatenate([-pw_f[:, None, :] * src[:, :, None], pw_g[:, None, :] * dst[:, :, None]],
                       axis=2).reshape(2 * N, family.n_radial) * np.repeat(w, 2)[:, None]
    c = -((dst - src) * w[:, None]).reshape(2 * N)
    return A, c


class _Problem:
    """The least-squares data of a warm start, shared by its subproblems.

    Variables of each conic subproblem: ``x = (κ, y, gram)`` with ``k = D κ``
    (``D = diag(t̄^−deg)``, so ``κ`` are the coefficients in ``t/t̄``), ``y = w R (κ − κ_ls)``
    (``A D = Q R``; ``κ_ls`` the unconstrained least-squares solution) and objective ``½|y|²``
    = ``w²`` × (the fit's objective − its unconstrained minimum). Lifting the residual keeps
    the conditioning of ``R`` rather than of ``RᵀR`` (rational design matrices reach
    condition numbers ~1e8); the weight ``w`` is chosen so that the optimum is of order one,
    because Clarabel's absolute gap tolerance would otherwise stop far from it.
    """

    def __init__(self, family: RadialFamily, A, c, t_max: float, opts):
        self.family = family
        self.A, self.c = A, c
        self.nk = family.n_radial
        self.col_scale = t_max ** -np.concatenate(
            [np.arange(1, family.n + 1), np.arange(1, family.m + 1)]
        ).astype(float)
        As = A * self.col_scale[None, :]
        _, self.R = np.linalg.qr(As)
        self.kappa_ls = np.linalg.lstsq(As, c, rcond=None)[0]
        self.k_ls = self.kappa_ls * self.col_scale
        self.obj_ls = self.objective(self.k_ls)
        self.opts = opts
        self.solve_time = 0.0

    def objective(self, k) -> float:
        r = self.A @ k - self.c
        return 0.5 * float(r @ r)

    def solve(self, system: ConstraintSystem, k_fixed, free, weight: float):
        nk = self.nk
        nx = 2 * nk + system.n_gram
        P = np.zeros((nx, nx))
        P[nk : 2 * nk, nk : 2 * nk] = np.eye(nk)
        R0 = np.zeros((nk, nx))
        R0[:, :nk] = weight * self.R
        R0[:, nk : 2 * nk] = -np.eye(nk)
        rows, rhs, psd = [R0], [weight * self.R @ self.kappa_ls], []
        off = 2 * nk
        for blk in system.blocks:
            # e + E D κ − margin δ0 − ML gram = 0
            R = np.zeros((blk.degree + 1, nx))
            R[:, :nk] = blk.E * self.col_scale[None, :]
            R[:, off : off + blk.ml.n_gram] = -blk.ml.matrix
            r = -blk.e.copy()
            r[0] += system.margin
            rows.append(R)
            rhs.append(r)
            psd += psd_cones(blk.ml.sizes, off)
            off += blk.ml.n_gram
        fixed = np.flatnonzero(~np.asarray(free, bool))
        if fixed.size:
            R = np.zeros((fixed.size, nx))
            R[np.arange(fixed.size), fixed] = 1.0
            rows.append(R)
            rhs.append(np.asarray(k_fixed, float)[fixed] / self.col_scale[fixed])
        sol = _conic.solve_qp(
            P, np.zeros(nx), np.concatenate(rows, axis=0), np.concatenate(rhs), psd, self.opts
        )
        self.solve_time += sol.solve_time_s
        k = sol.x[:nk] * self.col_scale
        grams = []
        off = 2 * nk
        for blk in system.blocks:
            S, T = blk.ml.split(sol.x[off : off + blk.ml.n_gram])
            grams.append(GramBlocks(blk.name, S, T))
            off += blk.ml.n_gram
        return k, tuple(grams), sol

    def solve_scaled(self, system: ConstraintSystem, k_fixed, free, max_passes: int = 4,
                     excess_hint: float | None = None):
        """Solve, re-weighting the objective until its optimum is of order one.

        ``excess_hint``: the objective excess over the least-squares minimum
        (``objective − obj_ls``) of a point near this subproblem's optimum (the current iterate
        of the sequential convex steps, feasible for their linearisation; the affine fit, a
        relaxation's optimum, for the fixed-denominator solve): the first weight is then
        ``1/√hint`` (within the bounds the passes keep), so the first solve is usually the
        only one, where from ``1/|c|`` every solve took a second pass."""
        c_norm = max(float(np.linalg.norm(self.c)), 1e-300)
        weight = 1.0 / c_norm
        if excess_hint is not None and np.isfinite(excess_hint) and excess_hint > 0:
            weight = min(max(weight, 1.0 / np.sqrt(excess_hint)), 1e8 / c_norm)
        for _ in range(max_passes):
            k, grams, sol = self.solve(system, k_fixed, free, weight)
            if not sol.solved:
                return k, grams, sol
            excess = weight**2 * max(self.objective(k) - self.obj_ls, 0.0)
            if excess >= 1e-2 or weight**2 * float(self.c @ self.c) > 1e16:
                break
            weight /= np.sqrt(max(excess, 1e-6))
        return k, grams, sol


def warm_start(
    model: str,
    p,
    u_hat,
    r_max: float,
    constraints: str | Sequence[str] | None = None,
    *,
    n: int | None = None,
    m: int | None = None,
    coeffs0=None,
    offset=None,
    weights=None,
    margin: float = 1e-6,
    max_bilinear_steps: int = 20,
    rel_tol: float = 1e-6,
    solver_settings: dict | None = None,
    global_step: bool = True,
    polyopt_options=None,
    certify: bool = True,
) -> WarmStart:
    """Linearised, Gram-constrained distortion fit with K and poses fixed.

    Args:
      model: model name (``docs/conventions.md``); n, m: degrees for rational/polynomial.
      p: (N, 2) undistorted normalised points, or (N, 3) camera-frame points.
      u_hat: (N, 2) observed normalised distorted points ``K⁻¹ q``.
      r_max: interval end in the radial argument (r; θ for fisheye; r_d for division),
        e.g. from :func:`jaxcal.stability.radius_from_image`.
      constraints: catalogue names/aliases (default ``stable``).
      coeffs0: the model's current coefficient vector (non-radial entries are copied to the
        result). Default zeros.
      offset: (N, 2) non-radial distortion at ``p`` held fixed (e.g. OpenCV tangential terms).
      weights: (N,) residual weights.
      margin: relative margin of each reduced constraint polynomial (keeps the certificate
        strict after the solver's tolerance).
      max_bilinear_steps, rel_tol: budget of sequential convex steps and their stopping rule
        (relative objective decrease) for bilinear constraints.
      solver_settings: Clarabel settings overrides (e.g. ``{"tol_gap_rel": 1e-10}``).
      global_step: when bilinear constraints are active, also solve the problem globally by
        moment relaxation (:func:`jaxcal.stability.global_warm.global_fit`) after the local
        method, and keep its result when it is certified and not worse.
      polyopt_options: :class:`jaxcal.polyopt.SolveOptions` of that relaxation.
      certify: run the exact :func:`diagnose` on the result (False: ``diagnosis`` None and
        ``certified`` False, for a result that is only looked at for its corners, e.g. a
        covering round that does not cover; :func:`_certified` adds it later).

    Returns:
      :class:`WarmStart`. ``certified`` comes from :func:`diagnose` on the result, not from
      the Gram matrices.
    """

    family = radial_family(model, n, m)
    nk = family.n_radial
    if coeffs0 is None:
        coeffs0 = np.zeros(model_length(model, family))
    radial_coefficients(model, coeffs0, n, m)
    coeffs0 = np.asarray(coeffs0, float).reshape(-1)
    r_max = float(r_max)
    if not (np.isfinite(r_max) and r_max > 0):
        raise InputError(f"r_max must be positive and finite, got {r_max!r}")
    if margin < 0:
        raise InputError(f"margin must be ≥ 0, got {margin}")
    names = expand(constraints)
    A, c = design_matrix(family, p, u_hat, offset, weights)
    if A.shape[0] < nk:
        raise InputError(f"need at least {nk} residuals for {nk} coefficients, got {A.shape[0]}")
    opts = _conic.settings(solver_settings, argument="solver_settings")
    prob = _Problem(family, A, c, r_max**family.power, opts)
    all_free = np.ones(nk, bool)
    none_free = np.zeros(nk, bool)

    def feasible_at(k, margin=margin):
        sysk = build_system(family, names, r_max, margin=margin, k_fixed=k, free=none_free)
        if sysk.infeasible:
            return None
        _, grams, sol = prob.solve(sysk, k, none_free, 1.0)
        return grams if sol.status is Status.optimal else None

    affine = [nm for nm in names if not is_bilinear(nm, family)]
    bilinear = [nm for nm in names if is_bilinear(nm, family)]
    system = build_system(family, affine, r_max, margin=margin)
    if system.infeasible:
        raise InputError(f"constraints {system.infeasible} cannot hold for any coefficients")
    k, bilinear_steps = prob.k_ls, 0
    grams = feasible_at(k)  # the unconstrained fit may already satisfy everything
    status, ok = "Solved", grams is not None
    method, glob, obj_local, local_from_polyopt = METHOD_UNCONSTRAINED, None, None, False
    if grams is None:
        k, grams, sol = prob.solve_scaled(system, k, all_free)
        status, ok = sol.clarabel_status, sol.solved
        method = METHOD_CONVEX
        if bilinear and ok:
            g_fixed = feasible_at(k)
            if g_fixed is not None:
                grams = g_fixed
            else:
                k_aff = k
                k, grams, status, ok, bilinear_steps = _bilinear_fit(
                    prob, model, family, names, k, coeffs0, r_max, margin, max_bilinear_steps,
                    rel_tol, n, m, feasible_at)
                method, obj_local = METHOD_LOCAL, prob.objective(k)
                if global_step and ok:
                    k, grams, method, local_from_polyopt, glob, steps = _global_step(
                        prob, model, family, names, r_max, margin, k, grams, k_aff, coeffs0,
                        n, m, max_bilinear_steps, rel_tol, feasible_at, polyopt_options)
                    bilinear_steps += steps
    full = _full(model, family, coeffs0, k)
    if method == METHOD_LOCAL:
        certified_global = False
    elif method == METHOD_GLOBAL:
        certified_global = glob.certified
    else:  # the least-squares minimum, or a convex problem solved to optimality
        certified_global = bool(ok)
    ws = WarmStart(
        coefficients=k,
        model_coefficients=full,
        gram=grams,
        status=status,
        solved=bool(ok),
        objective=prob.objective(k),
        unconstrained_objective=prob.obj_ls,
        bilinear_steps=bilinear_steps,
        certified=False,
        diagnosis=None,
        solve_time_s=prob.solve_time,
        method=method,
        certified_global=bool(certified_global),
        objective_local=obj_local,
        objective_polyopt=(glob.objective if glob is not None and glob.coefficients is not None
                           else None),
        global_fit=glob,
        local_from_polyopt=local_from_polyopt,
    )
    return _certified(ws, model, r_max, names, n, m) if certify else ws


def _certified(ws: WarmStart, model: str, r_max: float, names, n, m) -> WarmStart:
    """``ws`` with the exact :func:`diagnose` of its coefficients on ``[0, r_max]``:
    ``certified`` its verdict, ``certified_global`` only if it passes."""
    diag = diagnose(model, ws.model_coefficients, r_max, names, n=n, m=m)
    return dataclasses.replace(ws, diagnosis=diag, certified=bool(diag.stable),
                               certified_global=bool(ws.certified_global) and bool(diag.stable))


def _global_step(prob, model, family, names, r_max, margin, k, grams, k_aff, coeffs0, n, m,
                 max_iter, rel_tol, feasible_at, options):
    """Step 4 of the module docstring after the local result ``k``. Returns ``(k, grams,
    method, local_from_polyopt, GlobalFit, extra conic solves)``."""
    steps = [0]

    def improve(kk, gg):  # the local method from the relaxation's point
        kn, gn, st = _sequential_convex(prob, family, names, r_max, margin, kk, gg, max_iter,
                                        rel_tol, feasible_at)
        steps[0] += st
        return kn, gn

    def is_stable(kk):
        return diagnose(model, _full(model, family, coeffs0, kk), r_max, names, n=n, m=m).stable

    glob = global_fit(prob, family, names, r_max, margin, k, feasible_at, is_stable,
                      k_hint=k_aff, improve=improve, options=options)
    if glob.feasible and glob.objective <= prob.objective(k):
        method = METHOD_GLOBAL if glob.certified else METHOD_LOCAL
        return glob.coefficients, glob.gram, method, glob.improved, glob, steps[0]
    return k, grams, METHOD_LOCAL, False, glob, steps[0]


def _bilinear_fit(
    prob, model, family, names, k, coeffs0, r_max, margin, max_iter, rel_tol, n, m, feasible_at
):
    """Feasible start by one numerator solve at fixed denominator, then sequential convex
    steps with backtracking (see the module docstring). Returns
    ``(k, grams, status, ok, iterations)``."""
    nk = family.n_radial
    num = np.zeros(nk, bool)
    num[: family.n] = True
    starts = []
    chk = diagnose(model, _full(model, family, coeffs0, k), r_max, ["no_pole"], n=n, m=m)
    if chk.stable and chk.check("no_pole").min_value >= HEALTHY_DENOMINATOR:
        starts.append(k.copy())
    starts.append(np.concatenate([k[: family.n], np.zeros(family.m)]))
    status = "NotRun"
    for kk in starts:
        sysk = build_system(family, names, r_max, margin=margin, k_fixed=kk, free=num)
        if sysk.infeasible:
            status = "Infeasible"
            continue
        k0, grams, sol = prob.solve_scaled(sysk, kk, num,
                                           excess_hint=prob.objective(k) - prob.obj_ls)
        status = sol.clarabel_status
        if sol.status is Status.optimal:
            break
    else:
        return k, (), status, False, 0
    k0, grams, steps = _sequential_convex(prob, family, names, r_max, margin, k0, grams,
                                          max_iter, rel_tol, feasible_at)
    return k0, grams, "Solved", True, steps + 1


def _sequential_convex(prob, family, names, r_max, margin, k0, grams, max_iter, rel_tol,
                       feasible_at):
    """Sequential convex steps with backtracking from the feasible ``k0`` (module docstring,
    step 3). Returns ``(k, grams, conic solves)``."""
    obj0 = prob.objective(k0)
    all_free = np.ones(family.n_radial, bool)
    steps = 0
    for _ in range(max_iter):
        sysl = build_system(family, names, r_max, margin=margin, linearize_at=k0)
        kt, _, sol = prob.solve_scaled(sysl, k0, all_free,
                                       excess_hint=obj0 - prob.obj_ls)
        steps += 1
        if not sol.solved or prob.objective(kt) >= obj0 * (1.0 - rel_tol):
            break
        alpha, accepted = 1.0, None
        for _ in range(MAX_BACKTRACK):
            kc = k0 + alpha * (kt - k0)
            accepted = feasible_at(kc, 0.5 * margin)
            if accepted is not None:
                break
            alpha *= 0.5
        if accepted is None:
            break
        obj = prob.objective(kc)
        k0, grams = kc, accepted
        done = obj0 - obj <= rel_tol * max(obj, 1e-300)
        obj0 = obj
        if done:
            break
    return k0, grams, steps


def _full(model: str, family: RadialFamily, coeffs0: np.ndarray, k: np.ndarray) -> np.ndarray:
    out = coeffs0.astype(float).copy()
    out[radial_indices(model, family)] = k
    return out


def _min_eigenvalue(S: np.ndarray, T: np.ndarray) -> float:
    """Smallest eigenvalue of the Gram matrices ``S`` and ``T`` (T may be 0×0)."""
    return float(min(np.linalg.eigvalsh(S)[0], np.linalg.eigvalsh(T)[0] if T.size else np.inf))


def data_radius(family: RadialFamily, pts) -> np.ndarray:
    """(N,) radial argument of points: (N, 3) camera-frame points (``ρ/Z``, or ``θ`` for
    fisheye) or (N, 2) normalised ones (``|p|``, or ``atan |p|`` for fisheye)."""
    pts = np.asarray(pts, float)
    rho = np.hypot(pts[:, 0], pts[:, 1])
    if pts.shape[-1] == 3:
        return np.arctan2(rho, pts[:, 2]) if family.argument == "theta" else rho / pts[:, 2]
    return np.arctan(rho) if family.argument == "theta" else rho


@dataclasses.dataclass(frozen=True)
class NonnegativityCertificate:
    """Result of :func:`nonnegativity_certificate`: Clarabel's status name, feasibility
    (Solved), infeasibility (Clarabel's infeasibility certificate), Gram matrices
    (``p = ML(S, T)`` on ``[a, b]``) and their smallest eigenvalue."""

    status: str
    feasible: bool
    infeasible: bool
    S: np.ndarray
    T: np.ndarray
    min_eigenvalue: float


def nonnegativity_certificate(
    p, a: float, b: float, solver_settings: dict | None = None
) -> NonnegativityCertificate:
    """Look for Markov–Lukács Gram matrices proving ``p ≥ 0`` on ``[a, b]`` (Clarabel).

    Args:
      p: ascending coefficients of a fixed polynomial.
      a, b: the interval.

    Returns:
      :class:`NonnegativityCertificate`; ``infeasible`` is Clarabel's verdict that no
      ``S, T ⪰ 0`` exist (``p`` is negative somewhere on ``[a, b]``).
    """
    p = np.asarray(p, float).reshape(-1)
    if p.size == 0 or not np.all(np.isfinite(p)):
        raise InputError(f"p must be a non-empty finite coefficient vector, got {p!r}")
    ml = markov_lukacs(p.size - 1, a, b)
    opts = _conic.settings(solver_settings, argument="solver_settings")
    sol = _conic.solve_qp(None, np.zeros(ml.n_gram), ml.matrix, p, psd_cones(ml.sizes), opts)
    S, T = ml.split(sol.x)
    return NonnegativityCertificate(sol.clarabel_status, sol.status is Status.optimal,
                                    sol.status is Status.infeasible, S, T, _min_eigenvalue(S, T))


@dataclasses.dataclass(frozen=True)
class CoveringWarmStart:
    """Result of :func:`warm_start_covering_image`: the last warm start, the certified radius
    ``r_max`` (≥ the image corners' radius under the result when ``covered``), the corners'
    radius under the result, and the radii tried."""

    warm_start: WarmStart
    r_max: float
    corner_radius: float | None
    covered: bool
    radii_tried: tuple[float, ...]


def warm_start_covering_image(
    model: str,
    p,
    u_hat,
    K,
    image_size,
    constraints: str | Sequence[str] | None = None,
    *,
    r_max0: float | None = None,
    grow: float = 1.05,
    max_rounds: int = 6,
    corners: str = "extent",
    **kwargs,
) -> CoveringWarmStart:
    """Warm start whose certified interval covers the image corners (``docs/stability.md``,
    "Choosing r̄"): fit on ``[0, r̄]``, undistort the corners with the result, and if they need a
    larger radius set ``r̄ ← grow · r_corners`` and refit, until covered or ``max_rounds``.

    Args:
      model, p, u_hat, constraints, kwargs: as :func:`warm_start`.
      K, image_size, corners: as :func:`jaxcal.stability.radius_from_image`.
      The enlarging rounds run the local method only; the global step (``global_step``,
      default True) runs on the final interval and is kept if its corners are covered too.
      r_max0: first radius (default: ``grow`` × the largest radius of the data, i.e. of ``p``
        for pinhole models, ``θ`` for fisheye, ``|û|`` for division).
    """
    from jaxcal.stability.radius import radius_from_image

    family = radial_family(model, kwargs.get("n"), kwargs.get("m"))
    if r_max0 is None:
        r_max0 = grow * float(np.max(data_radius(family, u_hat if family.argument == "r_d" else p)))
    r_bar = float(r_max0)
    tried: list[float] = []
    ws, rc = None, None
    glob = kwargs.pop("global_step", True)

    def corner_radius(w):
        return radius_from_image(model, w.model_coefficients, K, image_size, n=kwargs.get("n"),
                                 m=kwargs.get("m"), corners=corners)

    names = expand(constraints)
    for _ in range(max_rounds):
        tried.append(r_bar)
        # the exact diagnosis only on the round that covers (the others' is never read)
        ws = warm_start(model, p, u_hat, r_bar, names, global_step=False, certify=False,
                        **kwargs)
        rad = corner_radius(ws)
        rc = rad.r_max
        if rc is not None and rc <= r_bar:
            ws = _certified(ws, model, r_bar, names, kwargs.get("n"), kwargs.get("m"))
            if glob and ws.method == METHOD_LOCAL:  # the global step on the final interval
                wg = warm_start(model, p, u_hat, r_bar, constraints, global_step=True, **kwargs)
                rg = corner_radius(wg).r_max
                if rg is not None and rg <= r_bar:
                    return CoveringWarmStart(wg, r_bar, rg, True, tuple(tried))
                # its corners fall outside the interval: keep the local result, say why
                why = "; its result's corners fall outside the interval: not used"
                g = wg.global_fit
                ws = dataclasses.replace(
                    ws, objective_polyopt=wg.objective_polyopt,
                    global_fit=None if g is None else dataclasses.replace(
                        g, message=g.message + why))
            return CoveringWarmStart(ws, r_bar, rc, True, tuple(tried))
        # not reached: the branch folds inside; certify further out so the fold is pushed away
        r_bar = grow * (rc if rc is not None else max(r_bar, rad.branch_end or r_bar))
        if family.argument == "theta":
            r_bar = min(r_bar, np.pi)
    ws = _certified(ws, model, tried[-1], names, kwargs.get("n"), kwargs.get("m"))
    return CoveringWarmStart(ws, tried[-1], rc, False, tuple(tried))
