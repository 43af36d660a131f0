"""Block-structured Levenberg–Marquardt for bundle-type problems (shared parameters + poses).

The problem: minimise ``½ Σ_v |r_v(θ, T_v)|²`` over shared parameters ``θ`` (P,) and one rigid
pose ``T_v = (R_v, t_v)`` per view. The residuals of view v depend only on θ and T_v, so the
normal matrix is block-arrow, ``[[U, W], [Wᵀ, V]]`` with V block-diagonal 6×6. Each step
eliminates the poses (Schur complement ``U − Σ W_v V_v⁻¹ W_vᵀ``), solves the small reduced system
and back-substitutes: the cost of a step is linear in the number of views. The positive
definite systems go through :func:`jaxcal._small_linalg.solve_spd` (LAPACK, or Cholesky in
plain ``jnp`` ops when traced for several CPU devices).

Poses are updated on the manifold, ``R ← exp(ω)·R``, ``t ← t + δt``, so no rotation
parameterisation is singular. Shared parameters are tied by a ``tie`` matrix (P, P): the step is
``δθ = tie · δz``; a zero column fixes a parameter, a column with two entries ties two of them
(e.g. a fixed aspect ratio). The tie matrix and every numeric knob are traced: changing which
parameters are fixed does not recompile. Damping follows Marquardt's scaling (a running maximum of
the diagonal of JᵀJ, as MINPACK does) with Nielsen's update of λ.

Everything is a pure function of arrays: ``solve`` jits and vmaps over a batch of problems.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxcal._small_linalg import solve_spd
from jaxcal._status import Status
from jaxcal.geometry import so3

N_POLISH = 2
GEODESIC_ALPHA = 0.75
# code → name of every Status (the solver reports converged, max_steps, non_finite or stalled;
# the calibration adds degenerate); kept for callers that look names up by code

ResidualFn = Callable[[Array, Array, Array, Any], Array]
"""``res(theta (P,), R (3,3), t (3,), view_data) -> (M,)`` residuals of one view."""

ViewJacobianFn = Callable[[Array, Array, Array, Any], tuple[Array, Array, Array]]
"""``jac(theta, R, t, view_data) -> (r (M,), Jθ (M, P), Jξ (M, 6))``: the residuals of one view
and their Jacobians for the left pose perturbation ``R ← exp(ω)·R``, ``t ← t + δt``,
``ξ = (ω, δt)``. Optional: by default both come from ``jax.jacfwd`` of the residual function."""


class LMOptions(NamedTuple):
    """Numeric knobs (all traced).

    Attributes:
      max_iter: iteration cap (static under jit only through the loop bound; traced here).
      ftol: stop when an accepted step lowers the cost by less than ``ftol·cost``.
      xtol: stop when the scaled step is below ``xtol·(|scaled x| + xtol)``.
      gtol: stop when the scaled gradient's max norm is below ``gtol``.
      lambda0: initial damping relative to the scaled diagonal.
      dtol: stop when an accepted step ends where the Gauss–Newton decrement ``½ gᵀ(JᵀJ)⁻¹g``
        (the decrease the undamped quadratic model still promises) is below ``dtol·cost``.
        Unlike a small decrease of the cost it does not stop in a flat valley where damped
        steps gain little but the undamped model still sees the floor far away (it can, in a
        strongly curved one, where the quadratic model itself is wrong). Measured on the
        fleets of ``benchmarks/bench_batch.py`` after the polishing steps, against solves run
        to rounding: 5-coefficient model, within 1.2e-7 standard deviations of the minimum
        (Mahalanobis, with ``2·cost/dof`` the residual variance) in 2–3 fewer steps; rational
        model, a χ² excess of at most 0.19.
    """

    max_iter: int = 100
    ftol: float = 1e-15
    xtol: float = 1e-13
    gtol: float = 1e-14
    lambda0: float = 1e-5
    dtol: float = 1e-12


class LMResume(NamedTuple):
    """The damping state that continues a solve where it stopped (see ``solve(resume=...)``):
    λ and Nielsen's factor ν, and the running maxima of the diagonals of U (P,) and V (V, 6)
    (Marquardt's scaling). Continuing from the returned point with it repeats the steps an
    uninterrupted solve would have taken."""

    lam: Array
    nu: Array
    dU: Array
    dV: Array


class LMResult(NamedTuple):
    theta: Array
    R: Array
    t: Array
    cost: Array  # ½ Σ r² (including global residuals)
    iterations: Array
    status: Array  # Status code: converged, max_steps, non_finite or stalled
    reduced: Array  # (P, P) undamped Schur complement at the solution (fixed directions = I)
    residuals: Array  # (V, M) per-view residuals at the solution
    resume: LMResume  # damping state to continue from (theta, R, t)


def _apply(theta, R, t, tie, dz, dxi):
    theta = theta + tie @ dz
    R = so3.exp(dxi[:, :3]) @ R
    t = t + dxi[:, 3:]
    return theta, R, t


def _cost(res_fn, theta, R, t, data):
    r = jax.vmap(lambda Ri, ti, di: res_fn(theta, Ri, ti, di))(R, t, data)
    return 0.5 * jnp.sum(r * r)


def linearize(
    res_fn: ResidualFn,
    theta: Array,
    R: Array,
    t: Array,
    data: Any,
    view_jacobian: ViewJacobianFn | None = None,
):
    """Residuals and Jacobians of every view: r (V, M), Jθ (V, M, P), Jξ (V, M, 6)."""
    if view_jacobian is not None:
        return jax.vmap(lambda Ri, ti, di: view_jacobian(theta, Ri, ti, di))(R, t, data)
    P = theta.shape[0]

    def view(Ri, ti, di):
        def f(x):
            Rn = so3.exp(x[P : P + 3]) @ Ri
            return res_fn(x[:P], Rn, ti + x[P + 3 :], di)

        x0 = jnp.concatenate([theta, jnp.zeros((6,), theta.dtype)])
        r = f(x0)
        J = jax.jacfwd(f)(x0)
        return r, J[:, :P], J[:, P:]

    return jax.vmap(view)(R, t, data)


def normal_blocks(
    res_fn,
    theta,
    R,
    t,
    data,
    tie,
    view_mask,
    global_res_fn=None,
    view_jacobian=None,
    return_jacobians=False,
):
    """Gauss–Newton blocks U (P,P), W (V,P,6), V (V,6,6), gradients gθ (P,), gξ (V,6), cost,
    and the per-view residuals r (V, M).

    ``global_res_fn(theta) -> (G,)`` adds residuals that depend on the shared parameters only
    (priors, penalties, augmented-Lagrangian terms); they enter U, gθ and the cost. With
    ``return_jacobians`` the tied Jθ (V, M, P) and Jξ (V, M, 6) are returned as well.
    """
    r, Jt, Jx = linearize(res_fn, theta, R, t, data, view_jacobian)
    P = Jt.shape[-1]
    # one product per view gives every block: [Jθ Jξ r]ᵀ[Jθ Jξ r]; the ties act on the small
    # blocks (tieᵀ U tie, tieᵀ W, tieᵀ gθ) rather than on the Jacobian
    Jall = jnp.concatenate([Jt, Jx, r[..., None]], axis=-1)
    H = jnp.einsum("vmi,vmj->vij", Jall, Jall)
    U = tie.T @ jnp.sum(H[:, :P, :P], axis=0) @ tie
    W = jnp.einsum("pq,vpk->vqk", tie, H[:, :P, P : P + 6])
    V = H[:, P : P + 6, P : P + 6]
    eye6 = jnp.eye(6, dtype=theta.dtype)
    V = jnp.where(view_mask[:, None, None], V, eye6)
    gt = tie.T @ jnp.sum(H[:, :P, -1], axis=0)
    gx = H[:, P : P + 6, -1]
    cost = 0.5 * jnp.sum(r * r)
    if global_res_fn is not None:
        rg = global_res_fn(theta)
        Jg = jax.jacfwd(global_res_fn)(theta) @ tie
        U = U + Jg.T @ Jg
        gt = gt + Jg.T @ rg
        cost = cost + 0.5 * jnp.sum(rg * rg)
    if return_jacobians:
        return U, W, V, gt, gx, cost, r, Jt @ tie, Jx
    return U, W, V, gt, gx, cost, r


def _curvature(res_fn, theta, R, t, data, tie, dz, dxi, global_res_fn):
    """Second directional derivatives ``r_vv`` of the view residuals (V, M) and of the global
    residuals along the step's curve ``θ + h·tie·δz``, ``R ← exp(h·ω)R``, ``t + h·δt``."""

    def second(f):
        return jax.jvp(lambda h: jax.jvp(f, (h,), (jnp.ones_like(h),))[1],
                       (jnp.zeros((), theta.dtype),), (jnp.ones((), theta.dtype),))[1]

    step = tie @ dz

    def view(Ri, ti, di, xi):
        return second(lambda h: res_fn(theta + h * step, so3.exp(h * xi[:3]) @ Ri,
                                       ti + h * xi[3:], di))

    rvv = jax.vmap(view)(R, t, data, dxi)
    if global_res_fn is None:
        return rvv, None
    return rvv, second(lambda h: global_res_fn(theta + h * step))


def reduced_matrix(U, W, V, free, spd_solver=solve_spd):
    """Schur complement ``U − Σ W V⁻¹ Wᵀ`` (undamped), with fixed directions set to identity."""
    Vinv_Wt = spd_solver(V, jnp.swapaxes(W, -1, -2))
    S = U - jnp.einsum("vpk,vkq->pq", W, Vinv_Wt)
    return jnp.where(free[:, None] & free[None, :], S, jnp.diag(jnp.where(free, 0.0, 1.0)))


def solve(
    res_fn: ResidualFn,
    theta0: Array,
    R0: Array,
    t0: Array,
    data: Any,
    tie: Array,
    view_mask: Array,
    options: LMOptions = LMOptions(),
    global_res_fn: Callable[[Array], Array] | None = None,
    view_jacobian: ViewJacobianFn | None = None,
    geodesic: bool = False,
    resume: LMResume | None = None,
    spd_solver: Callable[[Array, Array], Array] = solve_spd,
) -> LMResult:
    """Minimise ``½ Σ_v |res_fn(θ, R_v, t_v, data_v)|²`` (see the module docstring).

    Args:
      res_fn: residual function of one view (static: it decides the traced program).
      theta0: (P,) shared parameters.
      R0, t0: (V, 3, 3), (V, 3) initial poses.
      data: pytree of per-view data with leading axis V.
      tie: (P, P) tie matrix (identity = all free).
      view_mask: (V,) bool; views that are false keep their pose and carry no weight (their
        residuals must be zero).
      options: :class:`LMOptions`.
      global_res_fn: optional residuals of the shared parameters alone (see
        :func:`normal_blocks`), static.
      view_jacobian: optional closed-form residuals and Jacobians of one view
        (:data:`ViewJacobianFn`), static; it must agree with ``res_fn``.
      geodesic: static; add the geodesic acceleration of Transtrum & Sethna (2012) to each
        damped step: the second directional derivative ``r_vv`` of the residuals along the
        step ``v`` gives the correction ``a = −(JᵀJ + λD)⁻¹ Jᵀ r_vv`` and the step
        ``v + a/2``, kept when ``2|a| ≤ GEODESIC_ALPHA·|v|`` (scaled norms), else ``v`` alone.
        It follows curved valleys (the near-degenerate numerator/denominator direction of
        rational models) in fewer steps (rational-r, 12 noisy views: 101 instead of 140), at
        the price of one second-order forward pass per step and of keeping the Jacobians
        (~1.5× per step): measured on the rational fleet of ``benchmarks/bench_batch.py`` it
        does not pay (median 57 → 46 steps), so the calibration does not use it by default.
      resume: the ``resume`` field of an earlier result whose ``theta, R, t`` are the start:
        the solve continues with its damping instead of ``options.lambda0`` (the iteration
        count restarts at 0).
      spd_solver: static; the solver of the positive definite systems (the pose blocks and the
        reduced system), ``spd_solver(A, b)`` as :func:`jaxcal._small_linalg.solve_spd`.
    """
    dtype = theta0.dtype
    free = jnp.any(tie != 0, axis=0)
    opts = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), options._asdict())

    def blocks(theta, R, t):
        out = normal_blocks(
            res_fn, theta, R, t, data, tie, view_mask, global_res_fn, view_jacobian, geodesic
        )
        extra = dict(Jt=out[7], Jx=out[8]) if geodesic else {}
        return out[:7], extra

    (U, W, V, gt, gx, cost, r0), jac0 = blocks(theta0, R0, t0)
    eps = jnp.finfo(dtype).eps
    dU = jnp.diag(U)
    dV = jnp.diagonal(V, axis1=-2, axis2=-1)
    lam0, nu0 = opts["lambda0"], jnp.asarray(2.0, dtype)
    if resume is not None:
        dU, dV = jnp.maximum(dU, resume.dU), jnp.maximum(dV, resume.dV)
        lam0, nu0 = jnp.asarray(resume.lam, dtype), jnp.asarray(resume.nu, dtype)

    init = dict(
        theta=theta0,
        R=R0,
        t=t0,
        U=U,
        W=W,
        V=V,
        gt=gt,
        gx=gx,
        cost=cost,
        r=r0,
        dU=dU,
        dV=dV,
        lam=lam0,
        nu=nu0,
        it=jnp.asarray(0, jnp.int32),
        done=jnp.asarray(False),
        status=jnp.asarray(Status.max_steps),
        pol=jnp.asarray(0, jnp.int32),
        **jac0,
    )

    def cond(s):
        return (~s["done"]) & ((s["it"] < options.max_iter) | (s["pol"] > 0))

    def damped_step(s, lam, dU_f, dV_f):
        """The step ``−(JᵀJ + λD)⁻¹ Jᵀr`` at the state ``s`` by the Schur complement, and the
        factors the geodesic correction reuses."""
        Ud = jnp.where(free[:, None] & free[None, :], s["U"], 0.0) + jnp.diag(
            jnp.where(free, lam * dU_f, 1.0)
        )
        Vd = s["V"] + jax.vmap(jnp.diag)(lam * dV_f)
        gt = jnp.where(free, s["gt"], 0.0)
        X = spd_solver(Vd, jnp.concatenate([jnp.swapaxes(s["W"], -1, -2), s["gx"][..., None]],
                                           -1))
        Vinv_Wt, Vinv_g = X[..., :-1], X[..., -1]  # (V, 6, P), (V, 6)
        S = Ud - jnp.einsum("vpk,vkq->pq", s["W"], Vinv_Wt)
        b = gt - jnp.einsum("vpk,vk->p", s["W"], Vinv_g)
        dz = jnp.where(free, -spd_solver(S, b), 0.0)
        dxi = -(Vinv_g + jnp.einsum("vkp,p->vk", Vinv_Wt, dz))
        dxi = jnp.where(view_mask[:, None], dxi, 0.0)
        return dz, dxi, gt, Vd, S, Vinv_Wt

    def propose(s, lam):
        dU = jnp.maximum(s["dU"], jnp.diag(s["U"]))
        dV = jnp.maximum(s["dV"], jnp.diagonal(s["V"], axis1=-2, axis2=-1))
        dU_f = jnp.where(free, jnp.maximum(dU, eps), 1.0)
        dV_f = jnp.maximum(dV, eps)
        dz, dxi, gt, Vd, S, Vinv_Wt = damped_step(s, lam, dU_f, dV_f)
        pred = 0.5 * (
            lam * (jnp.sum(dU_f * dz * dz * free) + jnp.sum(dV_f * dxi * dxi))
            - jnp.dot(gt, dz)
            - jnp.sum(s["gx"] * dxi)
        )
        if geodesic:
            dz, dxi, pred = accelerate(s, dz, dxi, pred, Vd, S, Vinv_Wt, dU_f, dV_f, lam)
        th_n, R_n, t_n = _apply(s["theta"], s["R"], s["t"], tie, dz, dxi)
        (U_n, W_n, V_n, gt_n, gx_n, cost_n, r_n), jac_n = blocks(th_n, R_n, t_n)
        new = dict(
            theta=th_n, R=R_n, t=t_n, U=U_n, W=W_n, V=V_n, gt=gt_n, gx=gx_n, cost=cost_n, r=r_n,
            **jac_n,
        )
        return new, pred, dz, dxi, dU, dV, dU_f, dV_f

    def decrement(s, dU_f, dV_f):
        """½ gᵀ(JᵀJ)⁻¹g at the state ``s``, from the Gauss–Newton step (a damping of 1e-12 of
        the scaled diagonal keeps the factorisation defined where JᵀJ is singular)."""
        dz, dxi, gt, *_ = damped_step(s, 1e-12, dU_f, dV_f)
        dec = -0.5 * (jnp.dot(gt, dz) + jnp.sum(s["gx"] * dxi))
        return jnp.where(jnp.isfinite(dec), dec, jnp.inf)

    def accelerate(s, vz, vx, pred_v, Vd, S, Vinv_Wt, dU_f, dV_f, lam):
        rvv, rgvv = _curvature(res_fn, s["theta"], s["R"], s["t"], data, tie, vz, vx,
                               global_res_fn)
        ga_t = jnp.einsum("vmp,vm->p", s["Jt"], rvv)
        if global_res_fn is not None:
            _, pull = jax.vjp(global_res_fn, s["theta"])
            ga_t = ga_t + tie.T @ pull(rgvv)[0]
        ga_t = jnp.where(free, ga_t, 0.0)
        ga_x = jnp.einsum("vmk,vm->vk", s["Jx"], rvv)
        Vinv_ga = spd_solver(Vd, ga_x)
        az = -spd_solver(S, ga_t - jnp.einsum("vpk,vk->p", s["W"], Vinv_ga))
        az = jnp.where(free, az, 0.0)
        ax = -(Vinv_ga + jnp.einsum("vkp,p->vk", Vinv_Wt, az))
        ax = jnp.where(view_mask[:, None], ax, 0.0)
        norm_v = jnp.sqrt(jnp.sum(dU_f * vz * vz * free) + jnp.sum(dV_f * vx * vx))
        norm_a = jnp.sqrt(jnp.sum(dU_f * az * az * free) + jnp.sum(dV_f * ax * ax))
        ok = jnp.isfinite(norm_a) & (2.0 * norm_a <= GEODESIC_ALPHA * norm_v)
        dz = jnp.where(ok, vz + 0.5 * az, vz)
        dxi = jnp.where(ok, vx + 0.5 * ax, vx)
        # the gain ratio and the "flat" test keep the damped step's own promise: the linear
        # model misses the curvature term that the acceleration exploits
        return dz, dxi, pred_v

    def body(s):
        # After convergence, N_POLISH Gauss–Newton steps (λ ≈ 0, accepted unless the cost rises
        # above rounding): they solve the gradient equation to the precision of the linear
        # algebra, where comparing cost values alone resolves only √eps.
        polishing = s["pol"] > 0
        lam = s["lam"]
        prop, pred, dz, dxi, dU, dV, dU_f, dV_f = propose(s, jnp.where(polishing, 1e-14, lam))
        cost_n = prop["cost"]
        finite = jnp.isfinite(cost_n)
        rho = (s["cost"] - cost_n) / jnp.maximum(pred, 1e-300)
        accept_lm = finite & (cost_n < s["cost"]) & (pred > 0)
        accept_pol = finite & (cost_n <= s["cost"] * (1 + 1e-10))
        accept = jnp.where(polishing, accept_pol, accept_lm)

        # Nielsen's damping update
        lam_acc = lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        lam_new = jnp.where(accept, lam_acc, lam * s["nu"])
        nu_new = jnp.where(accept, 2.0, 2.0 * s["nu"])

        new = {k: jnp.where(accept, prop[k], s[k]) for k in prop}
        new.update(
            dU=dU,
            dV=dV,
            lam=jnp.where(polishing, lam, lam_new),
            nu=jnp.where(polishing, s["nu"], nu_new),
            it=s["it"] + jnp.where(polishing, 0, 1).astype(s["it"].dtype),
        )
        accept = accept_lm
        # convergence tests (on the scaled problem)
        xs = jnp.concatenate([jnp.sqrt(dU_f) * s["theta"] * free, jnp.zeros(1)])
        step = jnp.sqrt(jnp.sum(dU_f * dz * dz * free) + jnp.sum(dV_f * dxi * dxi))
        small_f = accept & (s["cost"] - cost_n <= opts["ftol"] * s["cost"])
        small_x = accept & (step <= opts["xtol"] * (jnp.linalg.norm(xs) + opts["xtol"]))
        g_scaled = jnp.concatenate(
            [
                jnp.abs(new["gt"] * free) / jnp.sqrt(dU_f),
                (jnp.abs(new["gx"]) / jnp.sqrt(dV_f)).ravel(),
            ]
        )
        small_g = jnp.max(g_scaled) <= opts["gtol"] * jnp.maximum(jnp.sqrt(2 * new["cost"]), 1e-300)
        tiny_cost = new["cost"] <= 1e-30
        # the decrement decides only after an accepted step outside the polishing (a rejected
        # step keeps the state, and the polishing ignores every test): skip its solve otherwise
        dec = jax.lax.cond(accept & ~polishing, lambda: decrement(new, dU_f, dV_f),
                           lambda: jnp.asarray(jnp.inf, dtype))
        small_d = accept & (dec <= opts["dtol"] * new["cost"])
        # the quadratic model promises nothing above rounding: at the optimum
        flat = (~accept) & finite & (pred <= 16 * eps * s["cost"])
        converged = small_f | small_x | small_g | tiny_cost | flat | small_d
        stalled = (~accept) & (lam_new > 1e16)
        nonfinite = ~jnp.isfinite(s["cost"])
        status = jnp.where(
            nonfinite,
            Status.non_finite,
            jnp.where(converged, Status.converged,
                      jnp.where(stalled, Status.stalled, Status.max_steps)),
        )
        pol_new = jnp.where(polishing, s["pol"] + 1, jnp.where(converged, 1, 0))
        done = jnp.where(polishing, pol_new > N_POLISH, stalled | nonfinite)
        new["pol"] = pol_new.astype(s["pol"].dtype)
        new["done"] = done
        new["status"] = jnp.where(polishing, s["status"], status.astype(s["status"].dtype))
        return new

    out = jax.lax.while_loop(cond, body, init)
    status = jnp.where(jnp.isfinite(out["cost"]), out["status"], Status.non_finite)
    S = reduced_matrix(out["U"], out["W"], out["V"], free, spd_solver)
    resume_out = LMResume(out["lam"], out["nu"], out["dU"], out["dV"])
    return LMResult(
        out["theta"], out["R"], out["t"], out["cost"], out["it"], status, S, out["r"], resume_out
    )
