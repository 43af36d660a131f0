"""Implicit gradients of the certified-stable calibration, through its active constraints.

The stable solve of :mod:`jaxcal.stability` minimises the reprojection cost
``C(θ, poses) = ½ Σ w|project − q|²`` subject to shape constraints "``ĥ_j(s; k) ≥ 0`` for every
``s ∈ [0, 1]``" (the constraint polynomials of :func:`jaxcal.stability.refine.constraint_forms`:
forced roots at 0 divided out, ``s = t/t̄`` with ``t = x^power`` and ``x ∈ [0, x̄]`` the radial
argument, normalised, the margin subtracted; ``k`` the radial coefficients inside θ). Its
refinement (augmented Lagrangian over Gram entries, inverse barrier) ends slightly inside the
feasible set, so it is not an exact stationary point of anything simple. Here it is polished to
the exact optimum and differentiated there, in function space:

1. **Active set** (host, :func:`find_active_points`): each constraint's polynomial is minimised
   on ``[0, 1]`` (a dense grid, then Newton on ``ĥ′ = 0``); a local minimum whose value is below
   ``active_tol`` is a *touching point* — interior (``ĥ = 0`` and ``∂_s ĥ = 0`` there) or at an
   end of the interval (``ĥ = 0``).
2. **KKT point** (traced, :func:`stable_kkt`): with the Lagrangian

       L(x, s, μ) = C(x) − Σ_a μ_a ĥ_{j(a)}(s_a; k(x)),

   (``x`` = the free camera parameters and every pose, in the local coordinates of
   :mod:`jaxcal.diff.implicit`; ``s_a`` the touching points, unknowns), the optimality
   conditions of the problem with that active set are ``F(y) = 0``, ``y = (x, s, μ)``:
   stationarity ``∇ₓL = 0``, ``ĥ(s_a) = 0``, and ``μ_a ∂_s ĥ(s_a) = 0`` for an interior point
   (it stays a minimum of ``ĥ``) or ``s_a = 1`` (or 0) for an end point — ``F`` is ``∇L`` with
   that row replaced. Newton's method on ``F = 0`` with the exact Jacobian (autodiff: the
   Hessian of ``L``, residual curvature included) converges quadratically from the stable start.
3. **Implicit gradients**: ``dy = −(∂F/∂y)⁻¹ ∂F/∂data · d(data)``, a
   ``jax.custom_jvp`` (reverse mode by transposition), so ``jax.grad``/``jacrev``/``jvp``/``jit``
   and ``vmap`` work; nothing is unrolled. The active set is fixed: the gradient is that of the
   solution under the same active constraints (valid while the multipliers stay positive and no
   other constraint becomes active, i.e. in a neighbourhood of the data).

:func:`polish_stable` runs all three from a :func:`jaxcal.stability.pipeline.calibrate_stable`
result, drops touching points with a negative multiplier, and certifies the polished
coefficients again with :func:`jaxcal.stability.diagnose` (independent of this code). The image
corner coverage barrier of the refinement is not part of the KKT system (it is reported,
``covers_image``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcal._errors import InputError
from jaxcal.calib import Calibration, tie_matrix
from jaxcal.calib.problem import build_views, pad_views
from jaxcal.diff.implicit import implicit_root, local_pose, residual_ssr
from jaxcal.geometry import so3
from jaxcal.models import LensModel
from jaxcal.stability.diagnose import Diagnosis, diagnose
from jaxcal.stability.families import radial_family, radial_indices
from jaxcal.stability.radius import radius_from_image
from jaxcal.stability.refine import constraint_forms, model_degrees

__all__ = [
    "ActivePoint",
    "KKTData",
    "KKTProblem",
    "StableKKT",
    "StablePolish",
    "find_active_points",
    "jitted_stable_kkt",
    "polish_stable",
    "prepare_kkt",
    "stable_kkt",
]

DEFAULT_MARGIN = 1e-7  # the refinement's margin (jaxcal.stability.pipeline.REFINE_MARGIN)
# A local minimum of a normalised constraint polynomial below this touches. The refinement
# stops at a relative cost gain of 1e-6 and can leave ĥ ~1e-3 above 0 at the point that
# binds; a point taken that does not bind gets a negative multiplier and is dropped.
ACTIVE_TOL = 1e-2
GRID_POINTS = 4001  # dense grid of [0, 1] for the minima of the constraint polynomials
NEWTON_ITERS = 30  # most Newton steps on the KKT conditions
NEWTON_STEP_TOL = 1e-12  # stop when max |step| / max(|y|, 1) falls below this, or stops falling
MAX_DROP_ROUNDS = 4  # touching points dropped for a negative multiplier, one per round


class KKTData(NamedTuple):
    """The differentiable inputs.

    Attributes:
      object_points: (V, N, 3) board points (board frame, board units).
      image_points: (V, N, 2) corners, pixels.
      weights: (V, N) point weights (0 = unused).
    """

    object_points: Array
    image_points: Array
    weights: Array


@dataclasses.dataclass(frozen=True)
class _Structure:
    """Static part of a KKT problem: it decides the traced program."""

    model: LensModel
    radial: tuple[int, ...]  # positions of k in the model's coefficient vector
    blocks: tuple[tuple[int, int], ...]  # per constraint block: (first row, rows)
    active: tuple[int, ...]  # per touching point: its block (interior or end: traced, below)
    n_free: int
    n_views: int


class KKTProblem(eqx.Module):
    """A stable start, its constraint forms and its active set (a pytree; structure static).

    Attributes:
      theta0: (P,) start ``fx fy cx cy skew`` + coefficients; R0, t0: (V, 3, 3), (V, 3) poses.
      T: (P, F) free directions (``θ = θ0 + T z``), the nonzero columns of the tie matrix.
      e, E, H: the forms ``c(k) = e + E k + ½ kᵀHk`` (margin subtracted), all blocks stacked.
      s0: (K,) start touching points on ``[0, 1]`` (fixed for end points).
      interior: (K,) 1.0 for an interior touching point (``s`` free), 0.0 for an end point.
      x_max, power: the interval end in the radial argument and ``t = x^power``.

    Whether a point is interior is data, not structure, so problems with the same model,
    constraints, sizes and number of touching points share one compiled program.
    """

    theta0: Array
    R0: Array
    t0: Array
    T: Array
    e: Array
    E: Array
    H: Array
    s0: Array
    interior: Array
    x_max: Array
    power: int = eqx.field(static=True)
    structure: _Structure = eqx.field(static=True)


class StableKKT(NamedTuple):
    """Output of :func:`stable_kkt` (float fields differentiable w.r.t. the data).

    Attributes:
      theta: (P,) intrinsics ``fx fy cx cy skew`` (px) and coefficients.
      rvecs, tvecs: (V, 3) ``T_cam_board`` (radians, board units).
      touch_s: (K,) touching points on ``[0, 1]`` (``s = t/t̄``); touch_x: (K,) the same in the
        radial argument ``x`` (r, or θ for fisheye).
      multipliers: (K,) ``μ ≥ 0`` for an optimum (px², per unit of the normalised polynomial).
      rms_px: () weighted RMS reprojection error.
      constraint_values: (K,) ``ĥ`` at the touching points (0 at the solution).
      kkt_residual: () ``max |∇L|`` at the last Newton linearisation, before a final step that
        was below tolerance (px² units); iterations: () Newton steps.
    """

    theta: Array
    rvecs: Array
    tvecs: Array
    touch_s: Array
    touch_x: Array
    multipliers: Array
    rms_px: Array
    constraint_values: Array
    kkt_residual: Array
    iterations: Array


@dataclasses.dataclass(frozen=True)
class ActivePoint:
    """A touching point of a constraint (host side).

    Attributes:
      constraint: catalogue name; block: its index in the forms.
      s: position on ``[0, 1]`` (``s = t/t̄``); x: in the radial argument.
      interior: ``0 < s < 1`` (``∂_s ĥ = 0`` there) or an end point.
      value: the normalised polynomial there (margin subtracted).
    """

    constraint: str
    block: int
    s: float
    x: float
    interior: bool
    value: float


# ----------------------------------------------------------------------------- traced part


def _constraint_values(prob: KKTProblem, theta: Array, s: Array) -> Array:
    """``ĥ_{j(a)}(s_a; k(θ))`` (K,)."""
    st = prob.structure
    k = theta[5 + np.asarray(st.radial, dtype=int)]
    c = prob.e + prob.E @ k + 0.5 * jnp.einsum("cij,i,j->c", prob.H, k, k)
    vals = []
    for a, b in enumerate(st.active):
        r0, nr = st.blocks[b]
        vals.append(jnp.sum(c[r0 : r0 + nr] * s[a] ** jnp.arange(nr, dtype=s.dtype)))
    return jnp.stack(vals) if vals else jnp.zeros((0,), theta.dtype)


def _unpack(prob: KKTProblem, y: Array):
    """``y = (z, ξ, s, μ)`` → θ (P,), R (V, 3, 3), t (V, 3), s (K,), μ (K,)."""
    st = prob.structure
    F, V, K = st.n_free, st.n_views, len(st.active)
    R, t = jax.vmap(local_pose)(prob.R0, prob.t0, y[F : F + 6 * V].reshape(V, 6))
    return prob.theta0 + prob.T @ y[:F], R, t, y[F + 6 * V : F + 6 * V + K], y[F + 6 * V + K :]


def _lagrangian(prob: KKTProblem, y: Array, data: KKTData) -> Array:
    theta, R, t, s, mu = _unpack(prob, y)
    cost = 0.5 * residual_ssr(prob.structure.model, theta, R, t, data)
    return cost - jnp.sum(mu * _constraint_values(prob, theta, s))


def _conditions(prob: KKTProblem, y: Array, data: KKTData) -> Array:
    """``F(y) = ∇L`` with, for an end point, ``∂L/∂s_a`` replaced by ``s_a − s0_a``."""
    st = prob.structure
    g = jax.grad(_lagrangian, argnums=1)(prob, y, data)
    i0 = st.n_free + 6 * st.n_views
    s = slice(i0, i0 + len(st.active))
    return g.at[s].set(jnp.where(prob.interior > 0, g[s], y[s] - prob.s0))


def _solve_equilibrated(J: Array, b: Array) -> Array:
    """``J⁻¹ b`` with the scaling ``D = diag(1/√max_j |J_ij|)`` on both sides (poses, pixels
    and multipliers differ by orders of magnitude)."""
    d = 1.0 / jnp.sqrt(jnp.maximum(jnp.max(jnp.abs(J), axis=1), jnp.finfo(J.dtype).tiny))
    u = jnp.linalg.solve(J * d[:, None] * d[None, :], b * d)
    return u * d


def _start(prob: KKTProblem, data: KKTData) -> Array:
    """``y`` at the stable start: ``x = 0``, the touching points, and the least-squares
    multipliers of ``∇ₓC = Σ μ_a ∇ₓ ĥ_a``."""
    st = prob.structure
    nx = st.n_free + 6 * st.n_views
    K = len(st.active)
    dtype = prob.theta0.dtype
    y0 = jnp.concatenate([jnp.zeros((nx,), dtype), prob.s0, jnp.zeros((K,), dtype)])
    if not K:
        return y0
    gC = jax.grad(_lagrangian, argnums=1)(prob, y0, data)[:nx]  # μ = 0: ∇C

    def h(x):
        theta, _, _, s, _ = _unpack(prob, y0.at[:nx].set(x))
        return _constraint_values(prob, theta, s)

    Jh = jax.jacfwd(h)(y0[:nx])  # (K, nx), cheap: polynomials of the coefficients only
    mu, *_ = jnp.linalg.lstsq(Jh.T, gC)
    return y0.at[nx + K :].set(mu)


def _newton(prob: KKTProblem, data: KKTData, max_iter: int):
    """Newton on ``F(y) = 0`` from the stable start: ``(y, iterations, ∂F/∂y, max|F|)`` with
    the Jacobian and the residual of the last linearisation."""
    y0 = _start(prob, data)
    n = y0.shape[0]

    def cond(c):
        y, it, step, prev, J, res = c
        # quadratic convergence ends in rounding noise: stop when the step no longer shrinks
        return (it < max_iter) & (step > NEWTON_STEP_TOL) & ((it < 2) | (step < prev))

    def body(c):
        y, it, step, _, _, _ = c
        F, J = _conditions(prob, y, data), jax.jacfwd(_conditions, argnums=1)(prob, y, data)
        dy = _solve_equilibrated(J, -F)
        scale = jnp.maximum(jnp.abs(y), 1.0)
        ok = jnp.all(jnp.isfinite(dy))
        new = jnp.where(ok, jnp.max(jnp.abs(dy) / scale), 0.0)
        return (jnp.where(ok, y + dy, y), it + 1, new, step, J,
                jnp.max(jnp.abs(F), initial=0.0))

    inf = jnp.asarray(jnp.inf, y0.dtype)
    init = (y0, jnp.asarray(0), inf, inf, jnp.zeros((n, n), y0.dtype), inf)
    y, it, _, _, J, res = jax.lax.while_loop(cond, body, init)
    return y, it, J, res


def stable_kkt(prob: KKTProblem, data: KKTData, max_iter: int = NEWTON_ITERS) -> StableKKT:
    """The exact KKT point of the stable calibration with ``prob``'s active set (pure,
    jittable, vmappable over data; differentiable w.r.t. ``data`` by the implicit function
    theorem — see the module docstring).

    Args:
      prob: from :func:`prepare_kkt` (or :attr:`StablePolish.problem`).
      data: :class:`KKTData` with the shapes of the start's problem.
      max_iter: most Newton steps (static).
    """
    sg = jax.lax.stop_gradient
    d0 = jax.tree_util.tree_map(sg, data)
    y, it, J, res = _newton(prob, d0, max_iter)
    # the implicit tangent with J = ∂F/∂y of the last Newton linearisation (not traced twice)
    y = implicit_root(lambda y, aux, d: _conditions(aux[0], y, d),
                      lambda y, aux, d, dF: _solve_equilibrated(aux[1], dF), sg(y), (prob, sg(J)),
                      data)
    theta, R, t, s, mu = _unpack(prob, y)
    rms = jnp.sqrt(residual_ssr(prob.structure.model, theta, R, t, data) / jnp.sum(data.weights))
    pos = s > 0
    x = jnp.where(pos, prob.x_max * jnp.where(pos, s, 1.0) ** (1.0 / prob.power), 0.0)
    return StableKKT(theta, so3.log(R), t, s, x, mu, rms, _constraint_values(prob, theta, s),
                     sg(res), it)


# ----------------------------------------------------------------------------- host side


def _block_layout(forms) -> tuple[tuple[int, int], ...]:
    """(first row, rows) of each constraint block of the stacked forms."""
    rows = [int(nr) for nr in forms.rows]
    return tuple(zip(np.cumsum([0] + rows)[:-1].tolist(), rows, strict=True))


def find_active_points(forms, k, active_tol: float = ACTIVE_TOL) -> tuple[ActivePoint, ...]:
    """Touching points of the constraints at radial coefficients ``k`` (host, numpy).

    Each block's normalised polynomial ``ĥ(s) = Σ c_i sⁱ`` (margin subtracted) is evaluated on
    a dense grid of ``[0, 1]``; every grid-local minimum is refined (Newton on ``ĥ′ = 0`` for
    interior ones) and kept when ``ĥ ≤ active_tol``.

    Args:
      forms: :class:`jaxcal.stability.refine.ConstraintForms`.
      k: (n + m,) radial coefficients.
      active_tol: threshold on the normalised polynomial.
    """
    c = forms.values(np.asarray(k, float))
    P = np.polynomial.polynomial
    s = np.linspace(0.0, 1.0, GRID_POINTS)
    out = []
    for b, ((r0, nr), name) in enumerate(zip(_block_layout(forms), forms.blocks, strict=True)):
        cb = c[r0 : r0 + nr]
        v = P.polyval(s, cb)
        d1, d2 = P.polyder(cb), P.polyder(cb, 2)
        cand = []
        if v[0] <= v[1]:
            cand.append((0.0, False))
        if v[-1] <= v[-2]:
            cand.append((1.0, False))
        for i in np.flatnonzero((v[1:-1] <= v[:-2]) & (v[1:-1] <= v[2:])) + 1:
            si = float(s[i])
            for _ in range(50):
                h2 = float(P.polyval(si, d2))
                if h2 <= 0:
                    break
                step = float(P.polyval(si, d1)) / h2
                si = min(max(si - step, s[i - 1]), s[i + 1])
                if abs(step) < 1e-15:
                    break
            cand.append((si, True))
        for si, interior in cand:
            val = float(P.polyval(si, cb))
            if val <= active_tol and not any(abs(si - a.s) < 1e-9 for a in out if a.block == b):
                x = forms.x_max * si ** (1.0 / forms.family.power)
                out.append(ActivePoint(name, b, si, float(x), interior, val))
    return tuple(out)


def prepare_kkt(
    model: LensModel,
    theta: Array,
    R: Array,
    t: Array,
    tie: Array,
    x_max: float,
    constraints: str | Sequence[str] | None = None,
    active: Sequence[ActivePoint] | None = None,
    *,
    margin: float = DEFAULT_MARGIN,
    active_tol: float = ACTIVE_TOL,
) -> tuple[KKTProblem, tuple[ActivePoint, ...]]:
    """Build the :class:`KKTProblem` of a stable start (host).

    Args:
      model: lens model (one of :data:`jaxcal.stability.pipeline.SUPPORTED_MODELS`).
      theta: (P,) start intrinsics + coefficients (e.g. a stable calibration's).
      R, t: (V, 3, 3), (V, 3) start poses ``T_cam_board``.
      tie: (P, P) tie matrix (:func:`jaxcal.calib.tie_matrix`).
      x_max: certified interval end (radial argument).
      constraints: catalogue names/aliases (None: ``stable``).
      active: the active set; default :func:`find_active_points` at ``theta``.
      margin: the margin of each normalised constraint polynomial (the polished point has
        ``ĥ = margin`` at its touching points, so it is certified with ``diagnose``'s margin 0).
      active_tol: threshold of :func:`find_active_points`.

    Returns:
      ``(problem, active)``.
    """
    theta = np.asarray(theta, float)
    P = 5 + model.n_coeffs
    if theta.shape != (P,):
        raise InputError(f"theta: expected shape ({P},) for model {model.name!r}, got "
                         f"{theta.shape}")
    R, t = np.asarray(R, float), np.asarray(t, float)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (R.shape[0], 3):
        raise InputError(f"R, t: expected shapes (V, 3, 3) and (V, 3), got {R.shape}, {t.shape}")
    tie = np.asarray(tie, float)
    if tie.shape != (P, P):
        raise InputError(f"tie: expected shape ({P}, {P}), got {tie.shape}")
    family = radial_family(model.name, *model_degrees(model))
    radial = tuple(int(i) for i in radial_indices(model.name, family))
    k = theta[5 + np.asarray(radial, dtype=int)]
    forms = constraint_forms(family, constraints, x_max, margin=margin, k_ref=k)
    if active is None:
        active = find_active_points(forms, k, active_tol)
    active = tuple(active)
    free = np.flatnonzero(np.any(tie != 0, axis=0))
    st = _Structure(model, radial, _block_layout(forms), tuple(a.block for a in active),
                    int(free.size), int(R.shape[0]))
    nk = family.n_radial
    prob = KKTProblem(
        theta0=jnp.asarray(theta), R0=jnp.asarray(R), t0=jnp.asarray(t),
        T=jnp.asarray(tie[:, free]), e=jnp.asarray(forms.e),
        E=jnp.asarray(forms.E.reshape(-1, nk)), H=jnp.asarray(forms.H.reshape(-1, nk, nk)),
        s0=jnp.asarray([a.s for a in active], float).reshape(-1),
        interior=jnp.asarray([float(a.interior) for a in active], float).reshape(-1),
        x_max=jnp.asarray(float(forms.x_max)), power=int(family.power), structure=st)
    return prob, active


def jitted_stable_kkt(max_iter: int = NEWTON_ITERS):
    """``jax.jit`` of :func:`stable_kkt` (cached per ``max_iter``, whether given or defaulted;
    what :func:`polish_stable` runs)."""
    return _jitted_stable_kkt(int(max_iter))


@functools.cache
def _jitted_stable_kkt(max_iter: int):
    return jax.jit(functools.partial(stable_kkt, max_iter=max_iter))


@dataclasses.dataclass(frozen=True)
class StablePolish:
    """Result of :func:`polish_stable`.

    Attributes:
      problem: the :class:`KKTProblem` (pass it to :func:`stable_kkt` to differentiate).
      data: the :class:`KKTData` it was solved on.
      solution: the :class:`StableKKT` (numpy leaves).
      active: the touching points kept (:class:`ActivePoint`, at the start).
      dropped: touching points dropped for a negative multiplier.
      multipliers_ok: every multiplier ≥ 0 (a KKT point of the inequality problem).
      converged: Newton's last step was below tolerance within the step limit.
      diagnosis: :func:`jaxcal.stability.diagnose` of the polished coefficients on
        ``[0, x_max]`` (exact, margin 0); certified: its verdict.
      covers_image: the image corners undistort inside ``[0, x_max]`` (None: no image size).
      start_rms_px, rms_px: RMS at the stable start and after polishing.
    """

    problem: KKTProblem
    data: KKTData
    solution: StableKKT
    active: tuple[ActivePoint, ...]
    dropped: tuple[ActivePoint, ...]
    multipliers_ok: bool
    converged: bool
    diagnosis: Diagnosis
    certified: bool
    covers_image: bool | None
    start_rms_px: float
    rms_px: float


def polish_stable(
    cal: Calibration,
    object_points: Sequence,
    image_points: Sequence,
    *,
    fix: Sequence[str] | None = None,
    margin: float = DEFAULT_MARGIN,
    active_tol: float = ACTIVE_TOL,
    max_iter: int = NEWTON_ITERS,
) -> StablePolish:
    """Polish a :func:`~jaxcal.stability.pipeline.calibrate_stable` result to the exact KKT
    point of its active constraints, ready for implicit differentiation.

    Args:
      cal: the stable calibration (its ``extras["stability"]`` gives the interval and the
        constraints; its mask the points used).
      object_points, image_points: the per-view lists it was fitted to.
      fix: the parameters it held fixed; default: those its fit configuration records
        (``cal.config.fix``).
      margin, active_tol: see :func:`prepare_kkt`.
      max_iter: most Newton steps.

    Returns:
      :class:`StablePolish`. Derivatives: ``stable_kkt(result.problem, data)`` under
      ``jax.grad``/``jacrev``/``jvp``, with ``data`` a :class:`KKTData` (``result.data`` with
      the image points replaced, for instance).
    """
    info = cal.extras.get("stability")
    if not info:
        raise InputError("cal: expected a calibrate_stable result (extras['stability'] missing)")
    model = cal.model
    use = np.asarray(cal.mask)
    views = build_views(object_points, image_points, cal.image_size, cal.view_names,
                        on_bad_view="drop")
    if (views.n_views, views.n_points_max) != use.shape:
        raise InputError(f"object_points/image_points: expected the calibration's "
                         f"{use.shape} views × points, got {(views.n_views, views.n_points_max)}")
    padded = pad_views([views], *use.shape)
    data = KKTData(jnp.asarray(padded.o[0]), jnp.asarray(padded.q[0]), jnp.asarray(use, float))
    theta = np.concatenate([np.asarray(cal.camera.intrinsics), np.asarray(cal.camera.coeffs)])
    R = np.asarray(so3.exp(jnp.asarray(cal.rvecs)))
    tie, _ = tie_matrix(model, cal.config.fix if fix is None else fix)
    x_max = float(info["r_max"])
    prepare = functools.partial(prepare_kkt, model, theta, R, np.asarray(cal.tvecs), tie, x_max,
                                info["constraints"], margin=margin)
    prob, active = prepare(active_tol=active_tol)
    solve = jitted_stable_kkt(int(max_iter))
    dropped: list[ActivePoint] = []
    for _ in range(MAX_DROP_ROUNDS + 1):
        sol = jax.tree_util.tree_map(np.asarray, solve(prob, data))
        mu = sol.multipliers
        if mu.size == 0 or np.all(mu >= 0):
            break
        worst = int(np.argmin(mu))
        dropped.append(active[worst])
        active = active[:worst] + active[worst + 1 :]
        prob, active = prepare(active)
    n, m = model_degrees(model)
    coeffs = sol.theta[5:]
    d = diagnose(model.name, coeffs, x_max, info["constraints"], n=n, m=m)
    covers = None
    if cal.image_size is not None:
        rad = radius_from_image(model.name, coeffs, sol.theta[:5], cal.image_size, n=n, m=m)
        covers = bool(rad.reached and rad.r_max is not None and rad.r_max <= x_max)
    return StablePolish(
        problem=prob, data=data, solution=sol, active=active, dropped=tuple(dropped),
        multipliers_ok=bool(np.all(sol.multipliers >= 0)),
        converged=bool(int(sol.iterations) < max_iter), diagnosis=d, certified=bool(d.stable),
        covers_image=covers, start_rms_px=float(cal.rms_px), rms_px=float(sol.rms_px))
