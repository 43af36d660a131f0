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
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from jaxcal import polyopt
from jaxcal.geometry import se3, so3
from jaxcal.handeye import polynomial as hp

__all__ = ["GlobalSolution", "solve_axxb", "solve_axzb", "reduced_cost"]

OPTIMALITY_TOL = 1e-6  # polished value − bound, relative to max(1, |bound|) of the scaled cost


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
    q = np.array(q, dtype=np.float64)
    for k in range(len(q) // 4):
        if q[4 * k] < 0:
            q[4 * k : 4 * k + 4] *= -1.0
    return q


def _solve(Q, T, nq, initial_guesses, options):
    Q = np.asarray(Q)
    scale = float(np.abs(Q).max())
    scale = scale if scale > 0 else 1.0
    Qs = Q / scale
    obj = hp.quadratic_form_to_polynomial(Qs, nq)
    res = polyopt.solve(obj, equalities=hp.unit_norm_equalities(nq), order=2, options=options)
    starts = [np.asarray(p) for p in res.minimizers]
    if res.best_point is not None:
        starts.append(np.asarray(res.best_point))
    starts += [np.asarray(g) for g in initial_guesses]
    starts.append(np.tile([1.0, 0.0, 0.0, 0.0], nq))  # last resort: identity rotation(s)
    best_q, best_val = None, np.inf
    for s in starts:
        if not np.all(np.isfinite(s)) or any(
            np.linalg.norm(s[4 * k : 4 * k + 4]) < 1e-6 for k in range(nq)
        ):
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
    q = _sign_fix(best_q)
    m = np.asarray(_monomials(jnp.asarray(q), nq))
    t = np.asarray(T) @ m
    status = (
        "certified" if ok else ("not_certified" if res.status.startswith("optimal") else res.status)
    )
    return q, t, best_val * scale, bound * scale, ok, certificate, status, res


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
    q, t, val, bound, ok, cert, status, res = _solve(Q, T, 1, initial_guesses, options)
    X = np.asarray(_transform(q, t))
    return GlobalSolution(X, None, q, val, bound, ok, cert, status, res.message, res)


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
    q, t, val, bound, ok, cert, status, res = _solve(Q, T, 2, initial_guesses, options)
    X = np.asarray(_transform(q[:4], t[:3]))
    Z = np.asarray(_transform(q[4:], t[3:]))
    return GlobalSolution(X, Z, q, val, bound, ok, cert, status, res.message, res)
