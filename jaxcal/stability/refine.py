"""Constrained refinement of everything (K, poses, distortion) on the true reprojection error.

The shape constraints of :mod:`jaxcal.stability.constraints` are kept exactly as in the warm
start: each constraint ``j`` is "``ĥ_j(x; k) ≥ margin`` on ``x ∈ [0, 1]``" (the constraint
polynomial on ``[0, t̄]``, forced roots at 0 divided out, rescaled to ``x = t/t̄`` and
normalised; see :mod:`jaxcal.stability.system`), and holds when its coefficients match a
Markov–Lukács combination of PSD Gram blocks:

    c_j(k) := coeffs(ĥ_j(·; k)) − margin·δ₀ = ML_j · svec(G_j),   G_j ⪰ 0.

``c_j`` is affine in the radial coefficients ``k`` for most constraints and bilinear for
``injective`` / ``increasing`` / ``decreasing`` of rational models; here every ``c_j`` is written
as the exact quadratic form ``e + E k + ½ kᵀ H k`` (probed from the catalogue on the host,
checked at a random point), so bilinear constraints need no linearisation.

**Parameterisation.** The svec entries ``g`` of every Gram block are parameters next to the
intrinsics, the coefficients and the poses, so the equalities
``v(θ) = c(k) − ML·g = 0`` are linear in ``g``. The blocks are kept positive definite by the
**inverse barrier** ``μ Σ tr(G⁻¹) = μ |vec(L⁻¹)|²`` (``G = LLᵀ``), a barrier on the
eigenvalues bounded below by 0 (the log-det barrier, ``barrier="logdet"``, is unbounded below
as the Gram matrices grow, and drifts along the near-common-factor valley of rational models;
``docs/stability.md`` has the comparison). Optionally (``corners``) the image corners are kept
inside the interval by one barrier term per corner on ``x̄ f(t̄) − ρ_i g(t̄) > 0``,
``ρ_i = |K⁻¹q_i|``.

**Augmented Lagrangian.** The inner problem

    min ½ Σ_views |r_v(θ, T_v)|² + ½ ρ |v(θ) + λ/ρ|² + μ B(θ)

is solved approximately by a damped structured Newton method (:func:`_newton_solve`): the
block-arrow normal matrix of :mod:`jaxcal.calib.lm` (poses eliminated by the Schur complement)
with the Gauss–Newton curvature of the reprojection error and of the penalty and the exact
Hessian of the barrier ``B``, Marquardt's damping scaled by the reprojection diagonal, and a
**fraction-to-the-boundary** search (the largest of ``1, ½, ¼, …`` that keeps every block
positive definite and every corner inside, × 0.9), so every accepted iterate is strictly inside.
Then ``λ ← λ + ρ v``, ``ρ ← grow·ρ`` when ``|v|∞`` fell by less than ``shrink``, and
``μ ← mu_decay·μ``; the loop stops when ``|v|∞ ≤ tol`` with ``μ`` at its floor. The earlier
inner solver, the LM of :mod:`jaxcal.calib.lm` on the residuals ``√μ·vec(L⁻¹)`` (a step
leaving the cone rejected), is ``barrier="inverse"``. Outer and inner loops are ``lax`` loops:
the whole refinement is one jitted pure function of arrays (cached per model and constraint
structure) that also ``vmap``s over a batch of problems (:func:`jitted_refine_batch`).

The result's certificate never comes from the Gram matrices: :func:`refine_stable` re-runs
:func:`jaxcal.stability.diagnose` on the final coefficients.
"""

from __future__ import annotations

import contextvars
import dataclasses
import functools
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcal import _programs
from jaxcal._errors import InputError
from jaxcal._small_linalg import solve_spd
from jaxcal._status import Status, status_name
from jaxcal.calib import core, lm
from jaxcal.geometry import so3
from jaxcal.models import LensModel, RationalRadial
from jaxcal.stability._forms import (
    ConstraintForms,
    _gram_layout,
    constraint_forms,
    interior_gram,
    strictly_inside,
)
from jaxcal.stability.diagnose import Diagnosis, diagnose
from jaxcal.stability.families import radial_family, radial_indices
from jaxcal.stability.gram import _smat_lift, psd_cones, smat, svec_size, unstack

__all__ = [
    "ALOptions",
    "ALResult",
    "ConstraintArrays",
    "ConstraintForms",
    "StableRefinement",
    "al_refine_arrays",
    "constraint_forms",
    "interior_gram",
    "jitted_refine",
    "jitted_refine_batch",
    "model_degrees",
    "prepare_start",
    "refine_stable",
    "strictly_inside",
]


# the refinement's barrier and inner solver: inverse barrier tr(G⁻¹) with the Newton inner
# solve (default), log-det with the Newton inner solve, inverse barrier with the LM (earlier)
BARRIERS = ("inverse-newton", "logdet", "inverse")
DEFAULT_BARRIER = "inverse-newton"
HISTORY = 64  # outer iterations recorded in ALResult.history (later ones overwrite the last)
LAMBDA_FLOOR = 1e-10  # of the Newton damping (relative to the scaled diagonal)
N_BACKTRACK = 12  # step fractions tried to stay inside the cone (1 … 2⁻¹¹)
BOUNDARY_FRACTION = 0.9  # of the largest inside fraction, when the full step leaves
# who runs refine_stable's traced program: None = this call, through jaxcal._programs; a
# callable runner(st, args) -> ALResult (args: the positional arguments of
# al_refine_arrays after st) lets jaxcal.stability.batch gather the refinements of many
# calibrate_stable calls, one per thread, into vmapped batches (set in those threads only)
REFINE_RUNNER: contextvars.ContextVar = contextvars.ContextVar("REFINE_RUNNER", default=None)

# --------------------------------------------------------------------------- traced part


def inverse_barrier_residuals(sides: tuple[tuple[int, int], ...], gram: Array) -> Array:
    """``vec(L⁻¹)`` (lower triangles) of every Gram block ``G = L Lᵀ``: its squared norm is the
    inverse barrier ``Σ tr(G⁻¹)``, which grows without bound at the boundary of the PSD cone;
    NaN when a block is not positive definite (Cholesky fails)."""
    parts = []
    for G in unstack(_gram_layout(sides), gram):
        s = G.shape[0]
        L = jnp.linalg.cholesky(G)
        Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(s, dtype=gram.dtype), lower=True)
        parts.append(Linv[np.tril_indices(s)])
    return jnp.concatenate(parts) if parts else jnp.zeros((0,), gram.dtype)


def logdet_barrier(sides: tuple[tuple[int, int], ...], gram: Array) -> Array:
    """``−Σ log det G`` over the Gram blocks (``2 Σ log diag L``, ``G = L Lᵀ``): the
    self-concordant barrier of the PSD cone (Nesterov & Nemirovskii 1994, *Interior-Point
    Polynomial Algorithms in Convex Programming*); NaN when a block is not positive definite."""
    total = jnp.zeros((), gram.dtype)
    for G in unstack(_gram_layout(sides), gram):
        L = jnp.linalg.cholesky(G)
        total = total - 2.0 * jnp.sum(jnp.log(jnp.diagonal(L)))
    return total


class ALOptions(NamedTuple):
    """Knobs of the augmented-Lagrangian / barrier loop (traced).

    Attributes:
      max_outer: most outer iterations (multiplier and barrier updates).
      tol: stop when the largest equality violation ``|v|∞`` is at most this (the reduced
        polynomials are normalised to coefficients of order one, so it is relative) and the
        barrier weight has reached ``mu_min``.
      grow: ``ρ ← grow·ρ`` when the violation fell by less than ``shrink``.
      shrink: required decrease of ``|v|∞`` per outer iteration.
      rho_max: cap of ``ρ``.
      mu0, mu_min, mu_decay: barrier weight, relative to the start's reprojection cost
        (``μ = mu0·cost₀`` first, ``μ ← mu_decay·μ`` per outer iteration, down to
        ``mu_min·cost₀``). The start is the warm start's, strictly inside with a margin, so a
        small first weight (1e-4) suffices: it reaches the floor one outer iteration sooner
        than 1e-2 and its first inner solves move the fit rather than centre the Gram
        matrices (``docs/stability.md``, "Fourth profile").
    """

    max_outer: int = 40
    tol: float = 1e-10
    grow: float = 100.0
    shrink: float = 0.25
    rho_max: float = 1e16
    mu0: float = 1e-4
    mu_min: float = 1e-10
    mu_decay: float = 1e-3


# inner solve per outer iteration: inexact (≤ 10 steps, stopping when a step gains less than
# 1e-5 of the start's cost); with the barrier weight starting at 1e-4 of the cost and falling
# 1000× per outer iteration and ρ growing 100× when the violation stalls, a refinement of the
# synthetic suite takes 25–40 inner steps (median 32, opencv8) where 1e-6 and μ₀ = 1e-2 took
# 37–97 and one case failed (retried then with the earlier schedule: 244 steps), and the earlier
# schedule (20 steps to 1e-10, μ ← 0.03μ, ρ ← 10ρ) 150–340, at the same RMS
# (docs/stability.md, "Third profile" and "Fourth profile")
INNER_OPTIONS = lm.LMOptions(max_iter=10, ftol=1e-5)
# the first penalty relative to the balance of curvatures (see al_refine_arrays): a soft one
# lets the first inner solves move across the constraint manifold instead of along it; the
# multipliers and ρ's growth reach the tolerance in as many outer iterations
# (docs/stability.md, "Where the time goes")
DEFAULT_RHO_SCALE = 1e-4


class ALResult(NamedTuple):
    theta: Array  # (5 + n_coeffs + n_svec,) intrinsics, coefficients, Gram svecs
    R: Array
    t: Array
    reprojection_cost: Array  # ½ Σ r² of the views
    violation: Array  # |v|∞
    lam: Array
    rho: Array
    mu: Array
    outer_iterations: Array
    lm_iterations: Array
    status: Array  # Status code: converged (|v|∞ ≤ tol), max_outer or non_finite
    reduced: Array  # (5 + n_coeffs,)² undamped Schur complement of the reprojection cost alone
    residuals: Array  # (V, M) per-view reprojection residuals (weighted), px
    start_cost: Array  # ½ Σ r² at theta0
    history: Array  # (4, HISTORY) per outer iteration: min Gram eigenvalue, |v|∞, μ, ρ (NaN: none)


@dataclasses.dataclass(frozen=True)
class _Structure:
    """The static part of a refinement problem (decides the traced program)."""

    model: LensModel
    sides: tuple[tuple[int, int], ...]
    radial: tuple[int, ...]  # positions of k = (a1 … an, b1 … bm) in the model's coefficients
    n: int  # numerator degree in the family's variable
    power: int  # t = x^power
    n_corners: int  # image corners whose coverage is kept (0: none)
    barrier: str = DEFAULT_BARRIER  # one of BARRIERS


def _min_gram_eig(sides: tuple[tuple[int, int], ...], gram: Array) -> Array:
    """Smallest eigenvalue over the Gram blocks (traced; +inf without blocks)."""
    eigs = [jnp.linalg.eigvalsh(G)[0] for G in unstack(_gram_layout(sides), gram)]
    return jnp.min(jnp.stack(eigs)) if eigs else jnp.asarray(jnp.inf, gram.dtype)


class ConstraintArrays(NamedTuple):
    """The traced data of the constraints.

    Attributes:
      ML, e, E, H: the forms of :class:`ConstraintForms` (``v = e + Ek + ½kᵀHk − ML g``).
      x_max: the interval end ``x̄`` (radial argument).
      corners: (n_corners, 2) pixels whose normalised distorted radius ``ρ_i = |K⁻¹q_i|``
        must be reached by the radial map on ``[0, x̄]``: ``x̄ f(t̄) − ρ_i g(t̄) > 0`` (with the
        map increasing on the interval, the whole image then undistorts inside ``[0, x̄]``).
    """

    ML: Array
    e: Array
    E: Array
    H: Array
    x_max: Array
    corners: Array


def _problem_fns(st: _Structure, ca: ConstraintArrays):
    n_cam = 5 + st.model.n_coeffs
    base = core.make_residual(st.model)
    radial = np.asarray(st.radial, dtype=int)

    base_jac = core.make_view_jacobian(st.model)

    def res_fn(theta, R, t, d):
        return base(theta[:n_cam], R, t, d)

    def view_jac(theta, R, t, d):
        """Residuals and Jacobians of one view: the reprojection error depends on the camera
        parameters only, so the Gram columns of ``Jθ`` are zeros (no autodiff through them)."""
        r, Jt, Jx = base_jac(theta[:n_cam], R, t, d)
        return r, jnp.pad(Jt, ((0, 0), (0, theta.shape[0] - n_cam))), Jx

    def violation(theta):
        k = theta[5 + radial]
        c = ca.e + ca.E @ k + 0.5 * jnp.einsum("cij,i,j->c", ca.H, k, k)
        return c - ca.ML @ theta[n_cam:]

    def reach(theta):
        """``(x̄ f(t̄) − ρ_i g(t̄)) / ρ_i`` per corner (> 0: corner reached inside [0, x̄])."""
        k = theta[5 + radial]
        t_max = ca.x_max**st.power
        pw = t_max ** jnp.arange(1, k.shape[0] + 1, dtype=k.dtype)
        num = 1.0 + jnp.sum(k[: st.n] * pw[: st.n])
        den = 1.0 + jnp.sum(k[st.n :] * pw[: k.shape[0] - st.n])
        fx, fy, cx, cy, sk = (theta[i] for i in range(5))
        yd = (ca.corners[:, 1] - cy) / fy
        xd = (ca.corners[:, 0] - cx - sk * yd) / fx
        rho = jnp.sqrt(xd * xd + yd * yd)
        if st.model.family == "division":  # the argument is r_d itself: ρ_i ≤ x̄
            return (ca.x_max - rho) / rho
        return (ca.x_max * num - rho * den) / rho

    def barrier(theta):
        parts = [inverse_barrier_residuals(st.sides, theta[n_cam:])]
        if st.n_corners:
            s = reach(theta)
            parts.append(jnp.where(s > 0, 1.0 / jnp.sqrt(jnp.where(s > 0, s, 1.0)), jnp.nan))
        return jnp.concatenate(parts)

    def log_barrier(theta):
        """``−Σ log det G − Σ log s_i`` (NaN outside the cone or past a corner)."""
        out = logdet_barrier(st.sides, theta[n_cam:])
        if st.n_corners:
            s = reach(theta)
            out = out - jnp.sum(jnp.where(s > 0, jnp.log(jnp.where(s > 0, s, 1.0)), jnp.nan))
        return out

    derivatives = functools.partial(_barrier_derivatives, st, n_cam, reach)
    return res_fn, view_jac, violation, barrier, log_barrier, derivatives


def _barrier_derivatives(st: _Structure, n_cam: int, reach, theta: Array):
    """Gradient (P,) and Hessian (P, P) of the scalar barrier of ``st.barrier`` (the
    squared norm of :func:`barrier`'s residuals, or the log-det one), block by block: each
    Gram block depends on its own svec entries only and the corner terms on the camera
    parameters only, so each part is differentiated over its own few variables."""
    P = theta.shape[0]
    grad = jnp.zeros((P,), theta.dtype)
    hess = jnp.zeros((P, P), theta.dtype)
    logdet = st.barrier == "logdet"

    def block(x, side):
        L = jnp.linalg.cholesky(smat(x))
        if logdet:
            return -2.0 * jnp.sum(jnp.log(jnp.diagonal(L)))
        Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(side, dtype=x.dtype), lower=True)
        return jnp.sum(Linv * Linv)

    for off, side in psd_cones(_gram_layout(st.sides), n_cam):
        sl = slice(off, off + svec_size(side))
        if logdet:
            f = functools.partial(block, side=side)
            g, h = jax.grad(f)(theta[sl]), jax.hessian(f)(theta[sl])
        else:
            g, h = _inverse_barrier_derivatives(theta[sl], side)
        grad = grad.at[sl].set(g)
        hess = hess.at[sl, sl].set(h)
    if st.n_corners:
        def corner(x):
            s = reach(jnp.concatenate([x, theta[n_cam:]]))
            ok = s > 0
            s = jnp.where(ok, s, 1.0)
            return jnp.sum(jnp.where(ok, -jnp.log(s) if logdet else 1.0 / s, jnp.nan))

        grad = grad.at[:n_cam].add(jax.grad(corner)(theta[:n_cam]))
        hess = hess.at[:n_cam, :n_cam].add(jax.hessian(corner)(theta[:n_cam]))
    return grad, hess


def _inverse_barrier_derivatives(x: Array, side: int) -> tuple[Array, Array]:
    """Gradient and Hessian of ``tr(G⁻¹)`` in the svec entries ``x`` of ``G``, in closed form.

    With ``vec(G) = Λᵀx`` (:func:`jaxcal.stability.gram.smat`'s lift ``Λ``, row-major vec):
    ``d tr(G⁻¹) = −tr(G⁻¹ dG G⁻¹)`` and ``d² tr(G⁻¹)[X, Y] = 2 tr(G⁻¹XG⁻¹YG⁻¹)``, so the
    gradient is ``−Λ vec(G⁻²)`` and the Hessian ``Λ (G⁻² ⊗ G⁻¹ + G⁻¹ ⊗ G⁻²) Λᵀ`` (Magnus &
    Neudecker 1999, *Matrix Differential Calculus*, ch. 8): the same values as ``jax.hessian``
    through the Cholesky factor, at a fraction of its operations. ``G⁻¹ = L⁻ᵀL⁻¹`` from the
    Cholesky factor: NaN when ``G`` is not positive definite, as the barrier itself."""
    lift = jnp.asarray(_smat_lift(side), x.dtype)
    L = jnp.linalg.cholesky((x @ lift).reshape(side, side))
    Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(side, dtype=x.dtype), lower=True)
    Gi = Linv.T @ Linv
    Gi2 = Gi @ Gi
    grad = -(lift @ Gi2.reshape(-1))
    hess = lift @ (jnp.kron(Gi2, Gi) + jnp.kron(Gi, Gi2)) @ lift.T
    return grad, hess


class _Inner(NamedTuple):
    theta: Array
    R: Array
    t: Array
    cost: Array  # the inner objective
    iterations: Array


def _newton_solve(res_fn, view_jac, violation, log_barrier, theta0, R0, t0, data, tie,
                  view_mask, lam_v, rho, mu, n_cam, options: lm.LMOptions, scale,
                  derivatives=None) -> _Inner:
    """Damped structured Newton on ``½|r|² + ½ρ|v + λ/ρ|² + μ·(−log det G − Σ log s_i)``.

    The normal matrix is the Gauss–Newton one of the reprojection error and of the penalty plus
    the **exact** Hessian of the log-det barrier (``jax.hessian``, convex), in the block-arrow
    form of :mod:`jaxcal.calib.lm` (poses eliminated by the Schur complement). The damping
    ``λD`` uses Marquardt's scaling of the *reprojection* diagonal only for the camera
    parameters (the barrier's and the penalty's curvature would otherwise damp the directions
    along the constraint boundary) and the barrier's and penalty's own diagonal for the Gram
    entries; Nielsen's update of λ. A step that leaves the cone (Cholesky NaN) is rejected:
    every accepted iterate is strictly inside.
    """
    free = jnp.any(tie != 0, axis=0)
    dtype = theta0.dtype
    eps = jnp.finfo(dtype).eps
    is_cam = jnp.arange(theta0.shape[0]) < n_cam

    def phi(theta):
        v = violation(theta)
        return 0.5 * rho * jnp.sum((v + lam_v / rho) ** 2) + mu * log_barrier(theta)

    def blocks(theta, R, t):
        U, W, V, gt, gx, cost, _ = lm.normal_blocks(res_fn, theta, R, t, data, tie, view_mask,
                                                     view_jacobian=view_jac)
        Jv = jax.jacfwd(violation)(theta) @ tie
        v = violation(theta)
        if derivatives is None:
            hb, gb = jax.hessian(log_barrier)(theta), jax.grad(log_barrier)(theta)
        else:
            gb, hb = derivatives(theta)
        Hp = rho * Jv.T @ Jv + mu * tie.T @ hb @ tie
        gp = Jv.T @ (rho * v + lam_v) + mu * tie.T @ gb
        F = cost + phi(theta)
        return dict(theta=theta, R=R, t=t, U=U, Hp=Hp, W=W, V=V, gt=gt + gp, gx=gx, F=F,
                    dU=jnp.diag(U))

    s0 = blocks(theta0, R0, t0)
    init = dict(s0, lam=jnp.asarray(options.lambda0, dtype), nu=jnp.asarray(2.0, dtype),
                it=jnp.asarray(0, jnp.int32), done=jnp.asarray(False),
                dUmax=jnp.diag(s0["U"]))

    def cond(s):
        return (~s["done"]) & (s["it"] < options.max_iter)

    def body(s):
        lam = s["lam"]
        dUmax = jnp.maximum(s["dUmax"], s["dU"])
        D = jnp.where(is_cam, dUmax, jnp.diag(s["Hp"]))
        D = jnp.where(free, jnp.maximum(D, eps * jnp.max(D)), 1.0)
        dV = jnp.maximum(jnp.diagonal(s["V"], axis1=-2, axis2=-1), eps)
        A = s["U"] + s["Hp"]
        Ud = jnp.where(free[:, None] & free[None, :], A, 0.0) + jnp.diag(
            jnp.where(free, lam * D, 1.0))
        Vd = s["V"] + jax.vmap(jnp.diag)(lam * dV)
        g = jnp.where(free, s["gt"], 0.0)
        X = solve_spd(Vd, jnp.concatenate([jnp.swapaxes(s["W"], -1, -2), s["gx"][..., None]],
                                          -1))
        Vinv_Wt, Vinv_g = X[..., :-1], X[..., -1]
        S = Ud - jnp.einsum("vpk,vkq->pq", s["W"], Vinv_Wt)
        b = g - jnp.einsum("vpk,vk->p", s["W"], Vinv_g)
        dz = jnp.where(free, -solve_spd(S, b), 0.0)
        dxi = -(Vinv_g + jnp.einsum("vkp,p->vk", Vinv_Wt, dz))
        dxi = jnp.where(view_mask[:, None], dxi, 0.0)
        # fraction to the boundary: the largest α in 1, ½, ¼, … (N_BACKTRACK of them) whose
        # point stays inside; the barrier alone is evaluated, usually once
        step = tie @ dz

        def outside(c):
            return (c[1] < N_BACKTRACK - 1) & ~jnp.isfinite(log_barrier(s["theta"] + c[0] * step))

        alpha, _ = jax.lax.while_loop(outside, lambda c: (0.5 * c[0], c[1] + 1),
                                      (jnp.ones((), dtype), jnp.zeros((), jnp.int32)))
        alpha = jnp.where(alpha < 1, BOUNDARY_FRACTION * alpha, alpha)
        gd = jnp.dot(g, dz) + jnp.sum(s["gx"] * dxi)
        dDd = jnp.sum(D * dz * dz * free) + jnp.sum(dV * dxi * dxi)
        pred = -alpha * gd * (1 - 0.5 * alpha) + 0.5 * alpha**2 * lam * dDd
        dz, dxi = alpha * dz, alpha * dxi
        th_n = s["theta"] + tie @ dz
        R_n = so3.exp(dxi[:, :3]) @ s["R"]
        t_n = s["t"] + dxi[:, 3:]
        new = blocks(th_n, R_n, t_n)
        finite = jnp.isfinite(new["F"]) & jnp.all(jnp.isfinite(new["gt"]))
        gain = (s["F"] - new["F"]) / jnp.maximum(pred, 1e-300)
        accept = finite & (new["F"] < s["F"]) & (pred > 0)
        lam_new = jnp.where(accept, lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3),
                            lam * s["nu"])
        lam_new = jnp.maximum(lam_new, LAMBDA_FLOOR)
        nu_new = jnp.where(accept, 2.0, 2.0 * s["nu"])
        out = {k: jnp.where(accept, new[k], s[k]) for k in new}
        small = accept & (s["F"] - new["F"] <= options.ftol * scale)
        flat = (~accept) & finite & (pred >= 0) & (pred <= 16 * eps * scale)
        stalled = (~accept) & (lam_new > 1e16)
        out.update(lam=lam_new, nu=nu_new, it=s["it"] + 1, dUmax=dUmax,
                   done=small | flat | stalled | ~jnp.isfinite(s["F"]))
        return out

    out = jax.lax.while_loop(cond, body, init)
    return _Inner(out["theta"], out["R"], out["t"], out["F"], out["it"])


def al_refine_arrays(
    st: _Structure,
    theta0: Array,
    R0: Array,
    t0: Array,
    data: core.ViewData,
    tie: Array,
    ca: ConstraintArrays,
    rho_scale: Array,
    lm_options: lm.LMOptions,
    al_options: ALOptions,
) -> ALResult:
    """The augmented-Lagrangian refinement of one problem (pure; see the module docstring).

    Args:
      st: static structure (model, Gram sides, radial positions, corner count).
      theta0: (5 + n_coeffs + n_svec,) intrinsics, model coefficients, Gram svecs (every
        Gram matrix positive definite, every corner reached).
      R0, t0: (V, 3, 3), (V, 3) poses ``T_cam_board``.
      data: per-view :class:`jaxcal.calib.core.ViewData` (weights 0 on padding).
      tie: (P, P) tie matrix over theta (identity on the Gram entries).
      ca: the constraint data (:class:`ConstraintArrays`).
      rho_scale: the initial penalty is ``rho_scale · ‖∂r/∂k‖²_F / ‖∂v/∂k‖²_F`` (the
        penalty's curvature in the radial coefficients ``k`` is ``rho_scale`` times the
        reprojection cost's).
    """
    res_fn, view_jac, violation, barrier, log_barrier, derivatives = _problem_fns(st, ca)
    n_cam = 5 + st.model.n_coeffs
    if st.barrier == "logdet":
        scalar_barrier = log_barrier
    else:
        def scalar_barrier(theta):
            b = barrier(theta)
            return jnp.sum(b * b)
    view_mask = jnp.any(data.weights > 0, axis=-1)
    dtype = theta0.dtype
    opts = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), al_options._asdict())
    v0 = violation(theta0)
    r0, Jt, _ = lm.linearize(res_fn, theta0, R0, t0, data, view_jac)
    idx = 5 + np.asarray(st.radial, dtype=int)
    a = jnp.sum(Jt[..., idx] ** 2)
    b = jnp.sum(jax.jacfwd(violation)(theta0)[:, idx] ** 2)
    rho0 = rho_scale * jnp.where((a > 0) & (b > 0) & jnp.isfinite(a / b), a / b, 1.0)
    cost0 = jnp.maximum(0.5 * jnp.sum(r0 * r0), jnp.finfo(dtype).tiny)
    init = dict(
        theta=theta0, R=R0, t=t0, lam=jnp.zeros_like(v0), rho=rho0.astype(dtype),
        mu=opts["mu0"] * cost0, viol=jnp.max(jnp.abs(v0), initial=0.0),
        it=jnp.asarray(0, jnp.int32), lm_it=jnp.asarray(0, jnp.int32),
        bad=~jnp.all(jnp.isfinite(barrier(theta0))),
        hist=jnp.full((4, HISTORY), jnp.nan, dtype),
    )
    mu_min = opts["mu_min"] * cost0

    def cond(s):
        converged = (s["viol"] <= opts["tol"]) & (s["mu"] <= mu_min * (1 + 1e-12))
        return (s["it"] < al_options.max_outer) & ((s["it"] == 0) | ~converged) & ~s["bad"]

    def body(s):
        lam, rho, mu = s["lam"], s["rho"], s["mu"]

        def penalty(theta):
            return jnp.concatenate([jnp.sqrt(rho) * (violation(theta) + lam / rho),
                                    jnp.sqrt(mu) * barrier(theta)])

        if st.barrier in ("logdet", "inverse-newton"):
            r = _newton_solve(res_fn, view_jac, violation, scalar_barrier, s["theta"],
                              s["R"], s["t"], data, tie, view_mask, lam, rho, mu, n_cam,
                              lm_options, cost0, derivatives)
        else:
            r = lm.solve(res_fn, s["theta"], s["R"], s["t"], data, tie, view_mask, lm_options,
                         global_res_fn=penalty, view_jacobian=view_jac)
        ok = jnp.isfinite(r.cost) & jnp.all(jnp.isfinite(r.theta))
        theta = jnp.where(ok, r.theta, s["theta"])
        R = jnp.where(ok, r.R, s["R"])
        t = jnp.where(ok, r.t, s["t"])
        v = violation(theta)
        vn = jnp.max(jnp.abs(v), initial=0.0)
        lam_n = lam + rho * v
        rho_n = jnp.where(vn > opts["shrink"] * s["viol"],
                          jnp.minimum(rho * opts["grow"], opts["rho_max"]), rho)
        mu_n = jnp.maximum(mu * opts["mu_decay"], mu_min)
        row = jnp.stack([_min_gram_eig(st.sides, theta[n_cam:]), vn, mu, rho])
        hist = s["hist"].at[:, jnp.minimum(s["it"], HISTORY - 1)].set(row)
        return dict(theta=theta, R=R, t=t, lam=lam_n, rho=rho_n, mu=mu_n, viol=vn,
                    it=s["it"] + 1, lm_it=s["lm_it"] + r.iterations, bad=~ok, hist=hist)

    out = jax.lax.while_loop(cond, body, init)
    # covariance data of the camera parameters from the reprojection cost alone
    tie_cam = tie.at[n_cam:, :].set(0.0).at[:, n_cam:].set(0.0)
    blocks = lm.normal_blocks(res_fn, out["theta"], out["R"], out["t"], data, tie_cam,
                              view_mask, view_jacobian=view_jac)
    U, W, V, cost = blocks[0], blocks[1], blocks[2], blocks[5]
    S = lm.reduced_matrix(U, W, V, jnp.any(tie_cam != 0, axis=0))[:n_cam, :n_cam]
    resid = jax.vmap(lambda Ri, ti, di: res_fn(out["theta"], Ri, ti, di))(out["R"], out["t"], data)
    status = jnp.where(
        out["bad"] | ~jnp.isfinite(cost), Status.non_finite,
        jnp.where(out["viol"] <= opts["tol"], Status.converged, Status.max_outer),
    )
    return ALResult(out["theta"], out["R"], out["t"], cost, out["viol"], out["lam"], out["rho"],
                    out["mu"], out["it"], out["lm_it"], status, S, resid,
                    0.5 * jnp.sum(r0 * r0), out["hist"])


@functools.cache
def jitted_refine(st: _Structure):
    """Jitted :func:`al_refine_arrays` for one static structure (cached: compiles once per
    model, constraint structure and array shapes)."""
    return jax.jit(functools.partial(al_refine_arrays, st))


@functools.cache
def jitted_refine_batch(st: _Structure):
    """Jitted, vmapped :func:`al_refine_arrays` over a leading batch axis of
    ``(theta0, R0, t0, data, ca (except ML), rho_scale)`` (tie, ML and the options shared)."""
    ca_axes = ConstraintArrays(None, 0, 0, 0, 0, 0)
    f = functools.partial(al_refine_arrays, st)
    return jax.jit(jax.vmap(f, in_axes=(0, 0, 0, 0, None, ca_axes, 0, None, None)))


# --------------------------------------------------------------------------- host wrapper


@dataclasses.dataclass(frozen=True)
class StableRefinement:
    """Result of :func:`refine_stable`.

    Attributes:
      theta: (5 + n_coeffs,) intrinsics ``fx fy cx cy s`` and the model's coefficients.
      R, t: (V, 3, 3), (V, 3) refined poses ``T_cam_board``.
      reprojection_cost: ½ Σ |e|² in px².
      violation: final ``|v|∞`` of the Gram equalities.
      status: ``"converged"``, ``"max_outer"`` or ``"non_finite"`` (names of
        :class:`jaxcal._status.Status`).
      outer_iterations, lm_iterations: work done.
      forms: the constraint forms used; gram: (n_svec,) final stacked Gram svecs.
      min_gram_eigenvalue: smallest eigenvalue over the final Gram matrices.
      diagnosis: :func:`diagnose` of the final coefficients on ``[0, x_max]`` (independent of
        the Gram matrices); certified: its verdict.
      rho, mu: final penalty and barrier weight.
      reduced: (5 + n_coeffs,)² undamped reduced normal matrix of the reprojection cost (poses
        eliminated; fixed directions = identity) at the result, for covariances.
      residuals: (V, N, 2) reprojection residuals ``projected − observed`` (weighted), px.
      start_cost: ½ Σ |e|² at the start (px²).
      multipliers: (C,) final multipliers ``λ`` of the equalities ``v = 0`` (after the last
        update ``λ ← λ + ρv``): ``−MLᵀλ`` is the svec of the PSD cone's multiplier, ``μ G⁻¹``
        for the log-det barrier at the last inner solve.
      history: per outer iteration, ``min_gram_eigenvalue`` (of the accepted iterate),
        ``violation`` ``|v|∞``, and the ``mu`` and ``rho`` of its inner solve.
    """

    theta: np.ndarray
    R: np.ndarray
    t: np.ndarray
    reprojection_cost: float
    violation: float
    status: str
    outer_iterations: int
    lm_iterations: int
    forms: ConstraintForms
    gram: np.ndarray
    min_gram_eigenvalue: float
    diagnosis: Diagnosis
    certified: bool
    rho: float
    mu: float
    reduced: np.ndarray
    residuals: np.ndarray
    start_cost: float
    multipliers: np.ndarray | None = None
    history: dict | None = None


def model_degrees(model: LensModel) -> tuple[int | None, int | None]:
    """``(n, m)`` to pass to the stability functions for ``model`` (None for fixed families)."""
    if isinstance(model, RationalRadial):
        return model.num_degree, model.den_degree
    return None, None


def prepare_start(
    model: LensModel,
    coeffs,
    x_max: float,
    constraints: str | Sequence[str] | None = None,
    *,
    margin: float = 1e-7,
) -> tuple[ConstraintForms, np.ndarray, float]:
    """Constraint forms on ``[0, x_max]`` and start Gram matrices at ``coeffs``.

    Returns ``(forms, gram0, tau)``: ``gram0`` (n_svec,) positive definite (the most interior
    Gram matrices, eigenvalues floored by :func:`strictly_inside`), ``tau`` > 0 when
    ``coeffs`` satisfy every constraint with the margin.
    """
    family = radial_family(model.name, *model_degrees(model))
    k0 = np.asarray(coeffs, float)[radial_indices(model.name, family)]
    forms = constraint_forms(family, constraints, x_max, margin=margin, k_ref=k0)
    gram, tau = interior_gram(forms, k0)
    return forms, strictly_inside(forms, gram), tau


def _history(out: ALResult) -> dict[str, np.ndarray]:
    """The recorded outer iterations of ``out.history`` as named arrays (NaN rows dropped)."""
    h = np.asarray(out.history)[:, : min(int(out.outer_iterations), HISTORY)]
    return dict(zip(("min_gram_eigenvalue", "violation", "mu", "rho"), h, strict=True))


def _min_eig(forms: ConstraintForms, gram: np.ndarray) -> float:
    Gs = unstack(_gram_layout(forms.sides), gram)
    return min((float(np.linalg.eigvalsh(G)[0]) for G in Gs), default=np.inf)


def refine_stable(
    model: LensModel,
    theta0,
    R0,
    t0,
    object_points,
    image_points,
    weights,
    tie,
    x_max: float,
    constraints: str | Sequence[str] | None = None,
    *,
    margin: float = 1e-7,
    lm_options: lm.LMOptions = INNER_OPTIONS,
    al_options: ALOptions = ALOptions(),
    rho_scale: float = DEFAULT_RHO_SCALE,
    corners=None,
    barrier: str = DEFAULT_BARRIER,
) -> StableRefinement:
    """Refine intrinsics, poses and distortion on the reprojection error under the constraints.

    Args:
      model: lens model (``rational-*``, ``polynomial-*``, ``opencv4/5/8``, ``fisheye``).
      theta0: (5 + n_coeffs,) start: intrinsics ``fx fy cx cy s`` and coefficients, which
        should satisfy the constraints on ``[0, x_max]`` (e.g. the warm start's).
      R0, t0: (V, 3, 3), (V, 3) start poses ``T_cam_board``.
      object_points: (V, N, 3) board points; image_points: (V, N, 2) pixels; weights:
        (V, N) (0 = unused point).
      tie: (5 + n_coeffs, 5 + n_coeffs) tie matrix of the camera parameters
        (:func:`jaxcal.calib.tie_matrix`); the Gram entries are always free.
      x_max: certified interval ``[0, x_max]`` in the model's radial argument.
      constraints: catalogue names or aliases (default ``stable``).
      margin: relative margin of each reduced constraint polynomial.
      lm_options, al_options: inner LM and outer loop knobs.
      rho_scale: initial penalty relative to the balance of curvatures in the radial
        coefficients (see :func:`al_refine_arrays`).
      corners: (C, 2) pixels (e.g. the image corners, :func:`jaxcal.stability.image_corners`)
        that must stay inside the certified interval: their normalised distorted radius is
        kept below the radial map's value at ``x_max`` (a barrier term), so that the image
        undistorts inside ``[0, x_max]``. They must satisfy it at the start. None: no such
        constraint (a certificate on a user-given interval).
      barrier: one of :data:`BARRIERS` (see the module docstring).

    Returns:
      :class:`StableRefinement`; ``certified`` from :func:`diagnose` on the result.
    """
    theta0 = np.asarray(theta0, float)
    n_cam = 5 + model.n_coeffs
    if theta0.shape != (n_cam,):
        raise InputError(f"theta0 must have shape ({n_cam},) for {model.name}, got {theta0.shape}")
    tie = np.asarray(tie, float)
    if tie.shape != (n_cam, n_cam):
        raise InputError(f"tie must have shape ({n_cam}, {n_cam}), got {tie.shape}")
    forms, gram0, _ = prepare_start(model, theta0[5:], x_max, constraints, margin=margin)
    family = forms.family
    radial = tuple(int(i) for i in radial_indices(model.name, family))
    corners = np.zeros((0, 2)) if corners is None else np.asarray(corners, float).reshape(-1, 2)
    if barrier not in BARRIERS:
        raise InputError(f"barrier: expected one of {BARRIERS}, got {barrier!r}")
    st = _Structure(model, forms.sides, radial, family.n, family.power, int(corners.shape[0]),
                    barrier)
    ng = forms.n_svec
    tie_x = np.zeros((n_cam + ng, n_cam + ng))
    tie_x[:n_cam, :n_cam] = tie
    tie_x[n_cam:, n_cam:] = np.eye(ng)
    th = jnp.asarray(np.concatenate([theta0, gram0]))
    data = core.ViewData(jnp.asarray(object_points, float), jnp.asarray(image_points, float),
                         jnp.asarray(weights, float))
    R0, t0 = jnp.asarray(R0, float), jnp.asarray(t0, float)
    ca = ConstraintArrays(*(jnp.asarray(a) for a in (forms.ML, forms.e, forms.E, forms.H)),
                          jnp.asarray(forms.x_max), jnp.asarray(corners))
    # through the stored exported programs when enabled (the command line): one program per
    # structure and padded shape, read back in milliseconds by a later process
    runner = REFINE_RUNNER.get()
    if runner is not None:  # batched by jaxcal.stability.batch (same program, vmapped)
        out = runner(st, (th, R0, t0, data, jnp.asarray(tie_x), ca,
                          jnp.asarray(float(rho_scale)), lm_options, al_options))
    else:
        out = _programs.call(f"stable refine {st!r}", jitted_refine(st), th, R0, t0, data,
                             jnp.asarray(tie_x), ca, jnp.asarray(float(rho_scale)), lm_options,
                             al_options)
    theta = np.asarray(out.theta)
    n, m = model_degrees(model)
    diag = diagnose(model.name, theta[5:n_cam], forms.x_max, forms.names, n=n, m=m)
    gram = theta[n_cam:]
    return StableRefinement(
        theta=theta[:n_cam],
        R=np.asarray(out.R),
        t=np.asarray(out.t),
        reprojection_cost=float(out.reprojection_cost),
        violation=float(out.violation),
        status=status_name(out.status),
        outer_iterations=int(out.outer_iterations),
        lm_iterations=int(out.lm_iterations),
        forms=forms,
        gram=gram,
        min_gram_eigenvalue=_min_eig(forms, gram),
        diagnosis=diag,
        certified=bool(diag.stable),
        rho=float(out.rho),
        mu=float(out.mu),
        reduced=np.asarray(out.reduced),
        residuals=np.asarray(out.residuals).reshape(np.shape(image_points)),
        start_cost=float(out.start_cost),
        multipliers=np.asarray(out.lam),
        history=_history(out),
    )
