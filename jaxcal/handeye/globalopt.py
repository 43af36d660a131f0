"""Globally optimal AX = XB and AX = ZB by the moment relaxation, with its certificate.

The reduced quartic of :mod:`jaxcal.handeye.polynomial` (translations eliminated) is minimised
on the unit sphere(s) by :func:`jaxcal.polyopt.solve` (order 2: 70 moments and a 15×15 moment
matrix for AX = XB, 495 moments and 45×45 for AX = ZB, before the sign-symmetry split). The
cost is even in each quaternion, so the minimisers come in sign pairs ``±q``; each is polished
by Levenberg–Marquardt on the same cost and the sign is fixed to ``w ≥ 0``. The translations
follow in closed form.

``certified`` is True when the relaxation's lower bound is attained: the polished minimiser's
cost exceeds the bound by at most ``OPTIMALITY_TOL`` (relative to max(1, |bound|) of the cost
scaled to unit largest coefficient). Since the bound is below the global minimum, the returned
``X`` (and ``Z``) is then the global minimiser of the cost, not just a local one.
``certificate`` says how it was shown: ``"flat_extension"`` when the moment matrices also
passed the rank test (AX = XB: two minimisers ±q), ``"bound_attained"`` when only the gap closed
(AX = ZB: the four sign combinations (±q_X, ±q_Z) make the order-1 and order-2 moment matrices of
rank 3 and 4, so flat extension cannot hold at order 2 even though the bound is exact).

The translation weight ``w`` balances the two parts of the cost. :func:`solve_auto_weight`
estimates it from the data: with isotropic Gaussian rotation errors of per-axis variance ``s_r²``
(a rotation residual ``δθ`` has ``‖R − R'‖²_F = 2|δθ|²``, to second order) and translation
errors of per-axis variance ``s_t²``, the negative log-likelihood is proportional to
``Σ‖rotation part‖²_F + (2 s_r²/s_t²) Σ|translation part|²``, so ``w² = 2 s_r²/s_t²``. Both
variances are estimated from the residuals of the previous global solve
(``s_r² = Σ‖·‖²_F/(6n)``, ``s_t² = Σ|·|²/(3n)``), which gives ``w² = Σ‖rotation part‖²_F /
Σ|translation part|²``. This is two-step feasible generalised least squares: the first solve
(``w = 1``, a consistent estimate) gives consistent variance estimates, and one re-solve with
them is asymptotically as efficient as iterating to the fixed point (where the two parts
contribute equally; more ``rounds`` iterate towards it, the alternating maximisation of the
likelihood over the transforms and the two variances). Each solve is a certified global solve
of its weighted cost.

Model once, solve many (Heller & Pajdla, "GpoSolver: a Matlab/C++ toolbox for global polynomial
optimization", Optim. Methods Softw. 31 (2016)): the support of ``mᵀ Q m`` does not depend on
the data, so the relaxation of each shape (one or two unit quaternions) is analysed once per
process as a :class:`jaxcal.polyopt.ParametricProblem` (:func:`parametric_problem`, cached by
shape and options) and each data set only fills its coefficients into the fixed pattern (on
the host, NumPy). The fill sums the entries of ``Q`` into each monomial's coefficient in the
order of :func:`jaxcal.handeye.polynomial.quadratic_form_to_polynomial`, so the conic program
given to Clarabel is bitwise the one a fresh build of that polynomial gives, and so is the
solution.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from jaxcal import polyopt
from jaxcal._errors import InputError
from jaxcal.geometry import se3, so3
from jaxcal.handeye import polynomial as hp

__all__ = [
    "KINDS",
    "GlobalSolution",
    "cost_parts",
    "global_minimum",
    "parametric_problem",
    "quartic_support",
    "reduced_cost",
    "solve_auto_weight",
    "solve_axxb",
    "solve_axzb",
]

OPTIMALITY_TOL = 1e-6  # polished value − bound, relative to max(1, |bound|) of the scaled cost
AUTO_WEIGHT_ROUNDS = 1  # re-solves: two-step feasible GLS (module docstring)
# No re-solve when the re-estimated weight moves by less than this (relative): well below its
# own sampling error, about 1/√(3n) (10–18 % for 10–30 poses).
AUTO_WEIGHT_RTOL = 0.05
AUTO_WEIGHT_RANGE = (1e-4, 1e4)  # 1/length unit: clamp of the estimated weight
_TINY = 1e-24  # squared residual sums below this: noise-free data, keep the weight
# The library's quartic problems on unit quaternions: name → number of quaternions. "axxb" and
# "worldbase" (jaxcal.handeye.worldbase) share the shape, hence the parametric problem.
KINDS = {"axxb": 1, "axzb": 2, "worldbase": 1}


@dataclass(frozen=True)
class GlobalSolution:
    """Outcome of a global hand-eye solve (host-side, numpy).

    Attributes:
      X: ``(4, 4)`` the solved transform (``A X = X B``, or ``X`` of ``A X = Z B``).
      Z: ``(4, 4)`` for AX = ZB, else None.
      q: ``(4,)`` or ``(8,)`` unit quaternion(s), ``w ≥ 0`` each.
      cost: the (unscaled) reduced cost at the solution.
      bound: the relaxation's lower bound on the cost (unscaled).
      certified: global optimality certified (see module docstring).
      certificate: "flat_extension", "bound_attained" or None.
      status: "certified", "not_certified" or the relaxation's failure status.
      message: the relaxation's explanation.
      relaxation: the :class:`jaxcal.polyopt.PolyoptResult`.
      translation_weight: the weight ``w`` of the cost that was solved.
      weight_rounds: re-solves with an estimated weight (:func:`solve_auto_weight`; 0 else).
    """

    X: np.ndarray
    Z: np.ndarray | None
    q: np.ndarray
    cost: float
    bound: float
    certified: bool
    certificate: str | None
    status: str
    message: str
    relaxation: polyopt.PolyoptResult
    translation_weight: float = 1.0
    weight_rounds: int = 0


def _normalise_blocks(u, nq):
    blocks = [u[4 * k : 4 * k + 4] / jnp.linalg.norm(u[4 * k : 4 * k + 4]) for k in range(nq)]
    return jnp.concatenate(blocks)


def _monomials(q, nq):
    return jnp.concatenate([hp.quadratic_monomials(q[4 * k : 4 * k + 4]) for k in range(nq)])


def reduced_cost(Q: np.ndarray, q: np.ndarray) -> float:
    """``m(q)ᵀ Q m(q)`` for one (4) or two (8) stacked quaternions (normalised first)."""
    nq = len(q) // 4
    m = _monomials(_normalise_blocks(jnp.asarray(q), nq), nq)
    return float(m @ jnp.asarray(Q) @ m)


def _make_polisher(nq: int):
    solver = optx.LevenbergMarquardt(rtol=1e-14, atol=1e-14)

    def residual(u, L):
        return L @ _monomials(_normalise_blocks(u, nq), nq)

    @jax.jit
    def polish(u0, Q):
        lam, V = jnp.linalg.eigh(Q)
        L = jnp.sqrt(jnp.maximum(lam, 0.0))[:, None] * V.T
        sol = optx.least_squares(residual, solver, u0, args=L, max_steps=100, throw=False)
        q = _normalise_blocks(sol.value, nq)
        m = _monomials(q, nq)
        return q, m @ Q @ m

    return polish


_POLISH = {1: _make_polisher(1), 2: _make_polisher(2)}


@jax.jit
def _transform(q, t):
    return se3.from_rotation_translation(so3.from_quaternion(q), t)


def _sign_fix(q: np.ndarray) -> np.ndarray:
    """Each stacked quaternion of ``q`` with the sign that makes its ``w ≥ 0``."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    return (q * np.where(q[:, :1] < 0, -1.0, 1.0)).reshape(-1)


@functools.cache
def quartic_support(n_quaternions: int) -> tuple[np.ndarray, np.ndarray]:
    """The fixed support of ``m ↦ mᵀ Q m`` and where each coefficient comes from in ``Q``.

    Returns:
      ``(exponents, sources)``: ``exponents`` ``(K, 4·n_quaternions)``, sorted
      lexicographically (the order of :class:`jaxcal.polyopt.Polynomial`); ``sources``
      ``(K, L)`` indices into ``Q.ravel()`` (``Q`` is ``10·n_quaternions`` square) of the
      entries that sum to each coefficient, in the order of
      :func:`jaxcal.handeye.polynomial.quadratic_form_to_polynomial`, padded with ``Q.size``
      (an appended zero). Read-only arrays.
    """
    nv, nm = 4 * n_quaternions, 10 * n_quaternions
    mons = [(4 * k + a, 4 * k + b) for k in range(n_quaternions) for a, b in hp.MONOMIALS]
    terms: dict[tuple, list[int]] = {}
    for i, (a, b) in enumerate(mons):
        for j, (c, d) in enumerate(mons):
            key = tuple(sum(v == u for u in (a, b, c, d)) for v in range(nv))
            terms.setdefault(key, []).append(i * nm + j)
    keys = sorted(terms)
    width = max(len(v) for v in terms.values())
    exps = np.array(keys, dtype=np.int64)
    src = np.full((len(keys), width), nm * nm, dtype=np.int64)
    for r, k in enumerate(keys):
        src[r, : len(terms[k])] = terms[k]
    exps.setflags(write=False)
    src.setflags(write=False)
    return exps, src


def _quartic_build(n_quaternions: int):
    """``build(Q)`` of the parametric problem (``min mᵀ Q m`` on the unit spheres) and its
    host-side coefficient fill."""
    exps, src = quartic_support(n_quaternions)
    nv = 4 * n_quaternions
    equalities = [polyopt.Polynomial.from_dict(h, nv)
                  for h in hp.unit_norm_equalities(n_quaternions)]

    def build(Q):
        flat = jnp.concatenate([jnp.reshape(Q, (-1,)), jnp.zeros(1)])
        terms = flat[src]
        c = terms[:, 0]
        for k in range(1, src.shape[1]):  # left to right, as the host-side sum: same bits
            c = c + terms[:, k]
        return dict(objective=polyopt.Polynomial(exps, c, nv), equalities=equalities)

    def host_fill(Q):  # the same sums on the host: build(Q)'s coefficient slots, bit for bit
        flat = np.append(np.asarray(Q, dtype=np.float64).reshape(-1), 0.0)
        terms = flat[src]
        c = terms[:, 0].copy()
        for k in range(1, src.shape[1]):
            c += terms[:, k]
        return np.concatenate([c, equality_slots])

    equality_slots = np.concatenate([np.asarray(h.coefficients) for h in equalities])
    return build, host_fill


def _options_key(options) -> tuple | None:
    """A hashable key of :class:`jaxcal.polyopt.SolveOptions` (None: cannot be cached)."""
    o = options or polyopt.SolveOptions()
    extra = tuple(sorted((o.solver_options or {}).items()))
    key = dataclasses.replace(o, solver_options=None), extra
    try:
        hash(key)
    except TypeError:
        return None
    return key


@functools.lru_cache(maxsize=32)
def _cached_parametric(n_quaternions: int, key: tuple) -> polyopt.ParametricProblem:
    base, extra = key
    options = dataclasses.replace(base, solver_options=dict(extra) if extra else None)
    return _new_parametric(n_quaternions, options)


def _new_parametric(n_quaternions: int, options) -> polyopt.ParametricProblem:
    nm = 10 * n_quaternions
    example = np.cos(np.add.outer(np.arange(nm), 1.7 * np.arange(nm)))  # generic values
    build, host_fill = _quartic_build(n_quaternions)
    # A fresh Clarabel solver per data set, with the settings of jaxcal.polyopt.solve (updating
    # one solver in place needs presolve and chordal decomposition off: other iterates).
    return polyopt.ParametricProblem(build, example, order=2, options=options,
                                     reuse_solver=False, host_fill=host_fill)


def parametric_problem(kind: str, options=None) -> polyopt.ParametricProblem:
    """The order-2 relaxation of ``min mᵀ Q m`` on the unit quaternion sphere(s), built once.

    Args:
      kind: a key of :data:`KINDS` ("axxb", "axzb", "worldbase"); kinds of the same shape
        share one problem.
      options: :class:`jaxcal.polyopt.SolveOptions` (None: the defaults).

    Returns:
      the :class:`jaxcal.polyopt.ParametricProblem` whose data is ``Q`` (``10·nq`` square,
      ``nq`` quaternions; its coefficients are those of
      :func:`jaxcal.handeye.polynomial.quadratic_form_to_polynomial`), cached per shape and
      options for the process (options whose Clarabel settings cannot be hashed are built
      anew on each call).
    """
    if kind not in KINDS:
        raise InputError(f"kind: expected one of {sorted(KINDS)}, received {kind!r}")
    nq = KINDS[kind]
    key = _options_key(options)
    return _new_parametric(nq, options) if key is None else _cached_parametric(nq, key)


def _solve(Q, T, nq, initial_guesses, options, translation_weight) -> GlobalSolution:
    """Relax, polish and certify ``min mᵀ Q m`` over ``nq`` unit quaternions; ``t = T m``."""
    q, val, res, ok, certificate, status, scale = global_minimum(Q, nq, initial_guesses, options)
    m = np.asarray(_monomials(jnp.asarray(q), nq))
    t = np.asarray(T) @ m
    X = np.asarray(_transform(q[:4], t[:3]))
    Z = np.asarray(_transform(q[4:], t[3:])) if nq == 2 else None
    return GlobalSolution(
        X, Z, q, val * scale, res.bound * scale, ok, certificate, status, res.message, res,
        float(translation_weight),
    )


def global_minimum(Q, nq, initial_guesses=(), options=None, kind=None):
    """Certified minimum of ``mᵀ Q m`` over ``nq`` unit quaternions (host-side).

    ``Q`` is scaled to unit largest entry, the cached parametric relaxation of ``kind``
    (:func:`parametric_problem`; default "axxb" or "axzb" by ``nq``) gives the bound and
    candidate points, each candidate (and each
    of ``initial_guesses``, and the identity) is polished by LM and the best is kept.

    Returns:
      ``(q, value, relaxation, certified, certificate, status, scale)``: ``q`` ``(4·nq,)``
      with ``w ≥ 0`` per quaternion, ``value`` its cost and ``relaxation.bound`` the bound,
      both of the scaled cost (multiply by ``scale`` for ``Q``'s units).
    """
    Q = np.asarray(Q)
    scale = float(np.abs(Q).max())
    scale = scale if scale > 0 else 1.0
    Qs = Q / scale
    kind = kind or ("axxb" if nq == 1 else "axzb")
    if KINDS.get(kind) != nq:
        raise InputError(f"kind: expected a kind of {nq} quaternion(s), received {kind!r}")
    res = parametric_problem(kind, options).solve(Qs)
    starts = [np.asarray(p) for p in res.minimizers]
    if res.best_point is not None:
        starts.append(np.asarray(res.best_point))
    starts += [np.asarray(g) for g in initial_guesses]
    starts.append(np.tile([1.0, 0.0, 0.0, 0.0], nq))  # last resort: identity rotation(s)
    best_q, best_val = None, np.inf
    for s in starts:
        if not np.all(np.isfinite(s)) or np.linalg.norm(s.reshape(nq, 4), axis=1).min() < 1e-6:
            continue
        q, val = _POLISH[nq](jnp.asarray(s), jnp.asarray(Qs))
        if float(val) < best_val:
            best_q, best_val = np.asarray(q), float(val)
    bound = float(res.bound)
    ok = bool(
        res.status in ("optimal", "optimal_inaccurate")
        and np.isfinite(bound)
        and best_q is not None
        and best_val - bound <= OPTIMALITY_TOL * max(1.0, abs(bound))
    )
    certificate = ("flat_extension" if res.certified else "bound_attained") if ok else None
    status = (
        "certified" if ok else ("not_certified" if res.status.startswith("optimal") else res.status)
    )
    return _sign_fix(best_q), best_val, res, ok, certificate, status, scale


def solve_axxb(
    A, B, translation_weight: float = 1.0, initial_guesses=(), options=None
) -> GlobalSolution:
    """Global minimiser of ``Σ_k ‖R_A R_X − R_X R_B‖²_F + w²‖(R_A − I)t_X + t_A − R_X t_B‖²``.

    Args:
      A, B: ``(K, 4, 4)`` motion pairs, ``A_k X = X B_k``.
      translation_weight: ``w`` (1/length unit; 1 with metres is the plain 4×4 Frobenius cost).
      initial_guesses: extra ``(4,)`` quaternions (wxyz) to polish from, e.g. a classical
        solution; used, with the relaxation's points, to find the best local solution when the
        relaxation does not certify.
      options: :class:`jaxcal.polyopt.SolveOptions`.

    Returns:
      :class:`GlobalSolution` (``Z`` is None).
    """
    Q, T = hp.axxb_reduced(jnp.asarray(A), jnp.asarray(B), translation_weight)
    return _solve(Q, T, 1, initial_guesses, options, translation_weight)


def solve_axzb(
    A, B, translation_weight: float = 1.0, initial_guesses=(), options=None
) -> GlobalSolution:
    """Global minimiser of ``Σ_i ‖R_A R_X − R_Z R_B‖²_F + w²‖R_A t_X + t_A − R_Z t_B − t_Z‖²``.

    Args:
      A, B: ``(n, 4, 4)`` poses, ``A_i X = Z B_i``.
      translation_weight: ``w`` (1/length unit).
      initial_guesses: extra ``(8,)`` stacked quaternions ``(q_X, q_Z)`` to polish from.
      options: :class:`jaxcal.polyopt.SolveOptions`.

    Returns:
      :class:`GlobalSolution`.
    """
    Q, T = hp.axzb_reduced(jnp.asarray(A), jnp.asarray(B), translation_weight)
    return _solve(Q, T, 2, initial_guesses, options, translation_weight)


def cost_parts(kind: str, A, B, X, Z=None) -> tuple[float, float]:
    """``(Σ‖rotation part‖²_F, Σ|translation part|²)`` of the AX = XB or AX = ZB residuals.

    Args:
      kind: "axxb" (``A_k X = X B_k``, ``Z`` unused) or "axzb" (``A_i X = Z B_i``).
      A, B: ``(n, 4, 4)``; X, Z: ``(4, 4)``.
    """
    A, B, X = np.asarray(A), np.asarray(B), np.asarray(X)
    Z = X if kind == "axxb" else np.asarray(Z)
    R_A, t_A, R_B, t_B = A[:, :3, :3], A[:, :3, 3], B[:, :3, :3], B[:, :3, 3]
    rot = R_A @ X[:3, :3] - Z[:3, :3] @ R_B
    tr = np.einsum("nij,j->ni", R_A, X[:3, 3]) + t_A - t_B @ Z[:3, :3].T - Z[:3, 3]
    return float(np.sum(rot**2)), float(np.sum(tr**2))


def solve_auto_weight(
    kind: str,
    A,
    B,
    initial_weight: float = 1.0,
    initial_guesses=(),
    options=None,
    rounds: int = AUTO_WEIGHT_ROUNDS,
) -> GlobalSolution:
    """Global solve with the translation weight estimated from the residuals (module docstring).

    Solves at ``initial_weight``, sets ``w = sqrt(Σ‖rotation part‖²_F / Σ|translation part|²)``
    at that solution and re-solves; ``rounds`` re-solves at most, fewer when ``w`` moves by less
    than ``AUTO_WEIGHT_RTOL``. Noise-free data keep ``initial_weight``.

    Args:
      kind: "axxb" (:func:`solve_axxb`) or "axzb" (:func:`solve_axzb`).
      A, B: the poses or motion pairs, as for those functions.
      initial_weight: ``w`` of the first solve (1/length unit).
      initial_guesses, options: as for those functions.
      rounds: re-solves at most (1: two-step feasible GLS).

    Returns:
      the :class:`GlobalSolution` of the last solve (its ``certified`` refers to that solve's
      weighted cost; ``translation_weight`` and ``weight_rounds`` say which).
    """
    solve = solve_axxb if kind == "axxb" else solve_axzb
    guesses = list(initial_guesses)
    w = float(initial_weight)
    g = solve(A, B, w, guesses, options)
    done = 0
    for _ in range(rounds):
        s_rot, s_tr = cost_parts(kind, A, B, g.X, g.Z)
        if not (s_rot > _TINY and s_tr > _TINY):
            break
        w_new = float(np.clip(np.sqrt(s_rot / s_tr), *AUTO_WEIGHT_RANGE))
        if abs(w_new - w) <= AUTO_WEIGHT_RTOL * w:
            break
        w = w_new
        g = solve(A, B, w, guesses + [g.q], options)
        done += 1
    return dataclasses.replace(g, weight_rounds=done)
