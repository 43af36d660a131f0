"""Generalised robot-world/hand-eye calibration: several cameras, several targets, certified.

Wise, Kaveti, Chen, Wang, Singh, Kelly, Rosen & Giamou, "A Certifiably Correct Algorithm for
Generalized Robot-World and Hand-Eye Calibration" (2025): cameras ``c = 0 … C−1`` rigidly on
the robot's hand, targets ``t = 0 … T−1`` fixed in the world, and measurement ``i`` a robot
pose ``T_base_gripper_i`` with the pose ``T_cam_target_i`` of target ``t_i`` seen by camera
``c_i`` (PnP). Each measurement is the robot-world equation of :mod:`jaxcal.handeye`
(``docs/handeye.md``, "Frames"), eye-in-hand, with its own pair of unknowns:

    A'_i X_{c_i} = Z_{t_i} B'_i,   A'_i = T_base_gripper_i,  B'_i = T_target_cam_i,
    X_c = T_gripper_cam_c,  Z_t = T_base_target_t   (metres).

Wise et al. write ``A_i X = Y B_i``; theirs is the same equation with the scale on the side
written ``A``. With an unknown metric scale of the camera's translations (a monocular camera
or a target of unknown size: the PnP translations are in target units), the metric camera
translation is ``α t_B`` (``scale = α``, metres per target unit). Dividing the translation
equation by ``α`` makes it linear in the unknowns: with ``s = 1/α``, ``t̃ = s t``,

    e_i = R_A t̃_X + s t_A − R_Z t_B − t̃_Z        (target units; s = 1, t̃ = t when α is known)

(Wise et al.'s parameterisation: the robot's translation carries the scale). The cost is their
maximum-likelihood objective for isotropic noise,

    J = Σ_i κ_i ‖R_A R_X − R_Z R_B‖²_F + e_iᵀ W_i e_i,

``κ_i`` the rotation precision (``κ_i = 1/(2σ_r²)`` for a per-axis rotation error of variance
``σ_r²``, since ``‖R − R'‖²_F = 2|δθ|²`` to second order) and ``W_i`` the translation precision
(scalar ``τ_i`` or a 3×3 information matrix), so that ``J`` is a χ² when they are the true
ones. ``J`` is a quadratic form in ``u = (t̃_X…, t̃_Z…, s)`` and ``ρ = (r, 1)``,
``r = (vec R_X…, vec R_Z…)`` (column-major vec), and the coefficient matrix of ``u``
depends on the data only, so the translations and the scale are eliminated in closed form
(a Schur complement): ``J* (r) = ρᵀ Q ρ``, ``u* = −M_uu⁻¹ M_uρ ρ``.

Global solution with a certificate: ``min ρᵀ Q ρ`` over the rotations is a quadratically
constrained quadratic program once each ``R`` is constrained by ``RᵀR = I``, ``RRᵀ = I``
(redundant, but they tighten the relaxation) and the handedness ``c_i × c_j = c_k`` of its
columns (Wise et al.; Briales & Gonzalez-Jimenez, "Convex global 3D registration with Lagrangian
duality", CVPR 2017). Its Shor relaxation is the order-1 moment relaxation of
:mod:`jaxcal.polyopt` (moment matrix of side ``9(C + T) + 1``), solved by Clarabel and built
once per number of rotations as a :class:`jaxcal.polyopt.ParametricProblem` (the support of
``ρᵀ Q ρ`` is fixed; each data set fills ``Q``). The extracted rotations are polished on ``SO(3)^N``
and ``certified`` means that they attain polyopt's *verified* lower bound (``docs/polyopt.md``)
within ``OPTIMALITY_TOL``; ``certificate`` is ``"rank_one"`` when the moment matrix also passed
the rank test (rank 1) and ``"bound_attained"`` otherwise. Either proves that the returned
rotations minimise ``J``.

Clarabel's interior point factorises a dense block of the moment matrix's ``svec`` size,
``(9N + 1)(9N + 2)/2`` (1081 for 5 rotations, 23 653 for 24), so beyond ``SDP_MAX_ROTATIONS``
the default (``relaxation="auto"``) certifies by duality instead (``relaxation="dual"``): a
local minimisation from the linear initialisation (the rotation equations without the
orthogonality, one null vector per connected group of cameras and targets, projected on
SO(3)), then the Lagrange multipliers of ``R_kᵀR_k = I`` at that point give the matrix ``S``
of :func:`dual_certificate` and the verified bound ``d + min(0, λ_min(S) − ε)(3N + 1)``; the
point is certified (``"dual_psd"``) when it attains it (else ``DUAL_RESTARTS`` random starts
are tried and the lowest minimum kept). This is the certificate of the Shor
relaxation with the orthogonality constraints alone (Rosen et al., "SE-Sync", IJRR 2019),
weaker than Wise et al.'s redundant set but a proof whenever it holds.

Weights (``docs/handeye.md``, "Generalised calibration"): given precisions; or, by default,
one ratio estimated from the residuals as :func:`jaxcal.handeye.globalopt.solve_auto_weight`
does (``κ = 1``, ``τ = w²``, two-step feasible generalised least squares); or per-measurement
precisions from the pose covariances (PnP, robot), propagated to first order by the machinery
of :mod:`jaxcal.handeye.weights` at a first global solution, then a second certified solve.

Local maximum-likelihood refinement (by default when pose covariances are given;
``refine_result=True`` forces it, with isotropic weights estimated without them):
Levenberg–Marquardt on all
unknowns (right perturbations of every ``X_c`` and ``Z_t``, and ``log α``) of
``Σ_i r_iᵀ Σ_i⁻¹ r_i``, ``r_i = (t_D, log R_D)`` of the discrepancy
``D_i = Z_t⁻¹ A'_i X_c B'_i(α)⁻¹`` (metres, radians; :mod:`jaxcal.handeye.refine`), with
``Σ_i`` propagated from the pose covariances (:mod:`jaxcal.handeye.weights`) or, without
them, isotropic with the two variances estimated from the residuals (three rounds). Its
covariance is the inverse Gauss–Newton Hessian of the whitened residuals.
"""

from __future__ import annotations

import dataclasses
import functools
import time
import warnings
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from jaxcal import polyopt
from jaxcal._errors import InputError, JaxcalWarning
from jaxcal._status import Status, status_name
from jaxcal.geometry import so3
from jaxcal.handeye import globalopt, poses, weights

__all__ = [
    "GeneralisedResult",
    "GeneralisedScene",
    "calibrate_generalised",
    "constraint_equalities",
    "cost_matrices",
    "make_generalised_scene",
    "parametric_problem",
    "reduced_cost",
]

OPTIMALITY_TOL = globalopt.OPTIMALITY_TOL  # polished value − bound, relative (scaled cost)
MIN_MEASUREMENTS = 3
# The rotations are undetermined when the linear rotation system (orthogonality dropped) has
# more than one null direction per connected group of cameras and targets: relative singular
# value below this (exact degeneracy gives ~1e-8; the library's motion check uses 1e-3).
ROTATION_DEGENERATE_RTOL = 1e-4
TRANSLATION_COND_MAX = 1e12  # condition number of the translations' normal matrix
REFINE_TOL = 1e-12  # relative decrease of the cost (and largest step) at convergence
REFINE_MAX_STEPS = 200
ISOTROPIC_ROUNDS = 3  # refine, re-estimate the two variances (as refine.refine_geometric)
WEIGHT_ROUNDS = weights.WEIGHT_ROUNDS  # covariance-weighted refinement rounds
# The relaxation's own polishing (SLSQP on the 21N equalities) is skipped: the extracted
# rotations are polished on SO(3)^N here (_polish_rotations), then compared with the bound.
DEFAULT_OPTIONS = polyopt.SolveOptions(polish=False)
# Largest number of rotations (cameras + targets) solved by the SDP with relaxation="auto":
# moment matrix side 9N + 1 = 46, svec size 1081, the dense block Clarabel factorises.
SDP_MAX_ROTATIONS = 5
DUAL_RESTARTS = 4  # random starts tried when the dual certificate fails at the first minimum


# --------------------------------------------------------------------------- cost
def _kron_I_R(R):  # vec(R X) = (I ⊗ R) vec X, column-major vec: (..., 9, 9)
    return np.einsum("ab,...ij->...aibj", np.eye(3), R).reshape(R.shape[:-2] + (9, 9))


def _kron_Rt_I(R):  # vec(X R) = (Rᵀ ⊗ I) vec X: (..., 9, 9)
    return np.einsum("...ba,ij->...aibj", R, np.eye(3)).reshape(R.shape[:-2] + (9, 9))


def _kron_t_I(t):  # R t = (tᵀ ⊗ I) vec R: (..., 3, 9)
    return np.einsum("...b,ij->...ibj", t, np.eye(3)).reshape(t.shape[:-1] + (3, 9))


def _vec(R):  # column-major vec of (..., 3, 3)
    return np.swapaxes(R, -1, -2).reshape(R.shape[:-2] + (9,))


def _unvec(r):
    return np.swapaxes(np.asarray(r).reshape(r.shape[:-1] + (3, 3)), -1, -2)


def cost_matrices(A_prime, B_prime, camera_index, target_index, n_cameras, n_targets,
                  rotation_precision, translation_precision, estimate_scale, normal_only=False):
    """The quadratic form of the cost in ``(u, ρ)`` and its Schur complement (host, NumPy).

    Args:
      A_prime, B_prime: ``(n, 4, 4)`` ``T_base_gripper`` and ``T_target_cam`` (target units).
      camera_index, target_index: ``(n,)`` integers.
      n_cameras, n_targets: ``C``, ``T``.
      rotation_precision: ``(n,)`` ``κ_i``; translation_precision: ``(n, 3, 3)`` ``W_i``.
      estimate_scale: unknown scale (``s`` among the unknowns ``u``).
      normal_only: return only ``M_uu``, the translations' normal matrix.

    Returns:
      ``(Q, T, M_uu)``: ``Q`` ``(9N + 1, 9N + 1)`` with ``J*(r) = ρᵀ Q ρ`` (``N = C + T``),
      ``T = −M_uu⁻¹ M_uρ`` ``(3N [+1], 9N + 1)`` with ``u* = T ρ``, and ``M_uu``.
    """
    A, B = np.asarray(A_prime, np.float64), np.asarray(B_prime, np.float64)
    n = A.shape[0]
    C, Tn = int(n_cameras), int(n_targets)
    N = C + Tn
    nr, nu = 9 * N + 1, 3 * N + int(bool(estimate_scale))
    ci, ti = np.asarray(camera_index), np.asarray(target_index)
    kappa = np.asarray(rotation_precision, np.float64)
    W = np.asarray(translation_precision, np.float64)
    R_A, t_A, R_B, t_B = A[:, :3, :3], A[:, :3, 3], B[:, :3, :3], B[:, :3, 3]
    # rotation residual G_i r: (I ⊗ R_A) vec R_X − (R_Bᵀ ⊗ I) vec R_Z
    G = np.zeros((n, 9, nr))
    rows = np.arange(n)[:, None, None]
    ix = 9 * ci[:, None] + np.arange(9)
    iz = 9 * (C + ti)[:, None] + np.arange(9)
    G[rows, np.arange(9)[None, :, None], ix[:, None, :]] = _kron_I_R(R_A)
    G[rows, np.arange(9)[None, :, None], iz[:, None, :]] -= _kron_Rt_I(R_B)
    # translation residual H_i u + K_i ρ
    H = np.zeros((n, 3, nu))
    K = np.zeros((n, 3, nr))
    jx = 3 * ci[:, None] + np.arange(3)
    jz = 3 * (C + ti)[:, None] + np.arange(3)
    r3 = np.arange(3)[None, :, None]
    H[rows, r3, jx[:, None, :]] = R_A
    H[rows, r3, jz[:, None, :]] -= np.eye(3)
    K[rows, r3, iz[:, None, :]] = -_kron_t_I(t_B)
    if estimate_scale:
        H[:, :, -1] = t_A
    else:
        K[:, :, -1] = t_A
    WH = np.matmul(W, H).reshape(3 * n, nu)  # (BLAS products of the stacked rows)
    H2 = H.reshape(3 * n, nu)
    M_uu = H2.T @ WH
    if normal_only:
        return M_uu
    K2 = K.reshape(3 * n, nr)
    WK = np.matmul(W, K).reshape(3 * n, nr)
    M_ur = WH.T @ K2
    Gk = (np.sqrt(kappa)[:, None, None] * G).reshape(9 * n, nr)
    M_rr = Gk.T @ Gk + K2.T @ WK
    T = -np.linalg.solve(M_uu, M_ur)
    Q = M_rr + M_ur.T @ T
    return 0.5 * (Q + Q.T), T, M_uu


def reduced_cost(Q, R) -> float:
    """``ρᵀ Q ρ`` at rotations ``R`` ``(N, 3, 3)`` (cameras first, then targets)."""
    rho = np.append(_vec(np.asarray(R)).reshape(-1), 1.0)
    return float(rho @ Q @ rho)


def _cost_parts(A, B, X, Z, alpha, ci, ti):
    """``(‖R_A R_X − R_Z R_B‖²_F, |e_i|²)`` per measurement, ``e_i`` in target units."""
    Xi, Zi = X[ci], Z[ti]
    rot = A[:, :3, :3] @ Xi[:, :3, :3] - Zi[:, :3, :3] @ B[:, :3, :3]
    s = 1.0 / alpha
    e = (np.einsum("nij,nj->ni", A[:, :3, :3], s * Xi[:, :3, 3]) + s * A[:, :3, 3]
         - np.einsum("nij,nj->ni", Zi[:, :3, :3], B[:, :3, 3]) - s * Zi[:, :3, 3])
    return np.sum(rot**2, axis=(1, 2)), np.sum(e**2, axis=1)


# --------------------------------------------------------------------------- relaxation
def constraint_equalities(n_rotations: int) -> list[dict[tuple, float]]:
    """The 21 quadratic equalities per rotation (``{exponent: coefficient}``, ``9N`` variables):
    ``RᵀR = I`` (6), ``RRᵀ = I`` (6), ``c_i × c_j − c_k = 0`` for the cyclic column triples
    (9); column-major ``vec R`` of rotation ``k`` in variables ``9k … 9k + 8``."""
    nv = 9 * n_rotations

    def e(*idx):
        out = [0] * nv
        for i in idx:
            out[i] += 1
        return tuple(out)

    eqs = []
    for k in range(n_rotations):
        col = [[9 * k + 3 * j + i for i in range(3)] for j in range(3)]  # col[j][i] = R[i, j]
        row = [[col[j][i] for j in range(3)] for i in range(3)]
        for vecs in (col, row):
            for a in range(3):
                for b in range(a, 3):
                    h: dict[tuple, float] = {}
                    for m in range(3):
                        key = e(vecs[a][m], vecs[b][m])
                        h[key] = h.get(key, 0.0) + 1.0
                    if a == b:
                        h[e()] = -1.0
                    eqs.append(h)
        for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
            u, v, w = col[a], col[b], col[c]
            for m in range(3):  # (u × v)_m − w_m
                p, q = (m + 1) % 3, (m + 2) % 3
                h = {}
                h[e(u[p], v[q])] = h.get(e(u[p], v[q]), 0.0) + 1.0
                h[e(u[q], v[p])] = h.get(e(u[q], v[p]), 0.0) - 1.0
                h[e(w[m])] = -1.0
                eqs.append(h)
    return eqs


@functools.cache
def _quadratic_support(n_rotations: int) -> tuple[np.ndarray, np.ndarray]:
    """Support of ``ρ ↦ ρᵀ Q ρ`` (sorted lexicographically) and the ``Q.ravel()`` entries
    summing to each coefficient (padded with ``Q.size``, an appended zero). Read-only."""
    nv = 9 * n_rotations
    m = nv + 1
    a, b = np.triu_indices(m)
    exps = np.zeros((a.size, nv), np.int64)
    for idx in (a, b):
        keep = idx < nv
        np.add.at(exps, (np.flatnonzero(keep), idx[keep]), 1)
    order = np.lexsort(exps.T[::-1])
    exps, a, b = exps[order], a[order], b[order]
    src = np.stack([a * m + b, np.where(a == b, m * m, b * m + a)], axis=1)
    exps.setflags(write=False)
    src.setflags(write=False)
    return exps, src


def _build(n_rotations: int):
    exps, src = _quadratic_support(n_rotations)
    nv = 9 * n_rotations
    equalities = [polyopt.Polynomial.from_dict(h, nv) for h in constraint_equalities(n_rotations)]
    eq_slots = np.concatenate([np.asarray(h.coefficients) for h in equalities])

    def build(Q):
        flat = jnp.concatenate([jnp.reshape(Q, (-1,)), jnp.zeros(1)])
        c = flat[src[:, 0]] + flat[src[:, 1]]
        return dict(objective=polyopt.Polynomial(exps, c, nv), equalities=equalities)

    def host_fill(Q):  # build(Q)'s coefficient slots, bit for bit
        flat = np.append(np.asarray(Q, np.float64).reshape(-1), 0.0)
        return np.concatenate([flat[src[:, 0]] + flat[src[:, 1]], eq_slots])

    return build, host_fill


@functools.lru_cache(maxsize=16)
def _cached_parametric(n_rotations: int, key: tuple) -> polyopt.ParametricProblem:
    base, extra = key
    options = dataclasses.replace(base, solver_options=dict(extra) if extra else None)
    return _new_parametric(n_rotations, options)


def _new_parametric(n_rotations: int, options) -> polyopt.ParametricProblem:
    m = 9 * n_rotations + 1
    example = np.cos(np.add.outer(np.arange(m), 1.7 * np.arange(m)))  # generic values
    build, host_fill = _build(n_rotations)
    return polyopt.ParametricProblem(build, example, order=1, options=options,
                                     reuse_solver=False, host_fill=host_fill)


def parametric_problem(n_rotations: int, options=None) -> polyopt.ParametricProblem:
    """The Shor (order-1 moment) relaxation of ``min ρᵀ Q ρ`` over ``n_rotations`` rotations
    (the 21 equalities of :func:`constraint_equalities` each), built once per size and
    :class:`jaxcal.polyopt.SolveOptions` for the process; its data is ``Q``."""
    key = globalopt._options_key(options)
    n = int(n_rotations)
    return _new_parametric(n, options) if key is None else _cached_parametric(n, key)


# --------------------------------------------------------------------------- rotations
def _project_so3(M):
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(M.shape[:-2] + (3,))
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vt


_GEN = np.array([[[0, 0, 0], [0, 0, -1], [0, 1, 0]],
                 [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
                 [[0, -1, 0], [1, 0, 0], [0, 0, 0]]], np.float64)


def _polish_rotations(Q, R0, max_iter=50):
    """Levenberg–Marquardt on ``ρᵀ Q ρ`` over ``SO(3)^N`` (right perturbations), host-side."""
    N = R0.shape[0]
    lam, V = np.linalg.eigh(Q)
    L = np.sqrt(np.maximum(lam, 0.0))[:, None] * V.T
    R = R0.copy()
    f = reduced_cost(Q, R)
    mu = 1e-6
    for _ in range(max_iter):
        rho = np.append(_vec(R).reshape(-1), 1.0)
        res = L @ rho
        # d vec(R exp(δ))/dδ_j at 0 = vec(R G_j)
        Jb = _vec(np.einsum("nab,jbc->njac", R, _GEN))  # (N, 3, 9)
        Jr = np.zeros((9 * N + 1, 3 * N))
        for k in range(N):
            Jr[9 * k : 9 * k + 9, 3 * k : 3 * k + 3] = Jb[k].T
        J = L @ Jr
        g = J.T @ res
        H = J.T @ J
        improved = False
        for _ in range(20):
            step = -np.linalg.solve(H + mu * (np.diag(np.diag(H)) + 1e-12 * np.eye(3 * N)), g)
            Rn = R @ so3.exp_host(step.reshape(N, 3))
            fn = reduced_cost(Q, Rn)
            if fn <= f:
                R, improved = Rn, f - fn
                f = fn
                mu = max(mu / 10, 1e-12)
                break
            mu *= 10
        if not improved or improved <= 1e-16 * max(1.0, abs(f)) or np.abs(step).max() < 1e-14:
            break
    return R, f


def dual_certificate(Q, R) -> tuple[float, float]:
    """A verified lower bound on ``min ρᵀ Q ρ`` over ``SO(3)^N`` from the Lagrangian dual at
    the rotations ``R`` ``(N, 3, 3)``, and the smallest eigenvalue of its certificate matrix.

    With multipliers ``Λ_k = sym(R_kᵀ G_k)`` (``vec G_k`` the block ``k`` of ``Q ρ``) for
    ``R_kᵀR_k = I`` and ``γ = (Q ρ)_last`` for the homogenising coordinate,
    ``S = Q − blockdiag(Λ_k ⊗ I₃) − γ e eᵀ`` satisfies ``ρᵀ Q ρ = ρᵀ S ρ + d`` on every
    feasible point, ``d = Σ tr Λ_k + γ``, and ``|ρ|² = 3N + 1``, so
    ``ρᵀ Q ρ ≥ d + min(0, λ_min(S) − ε)(3N + 1)`` whatever the multipliers (weak duality; ``ε``
    bounds the eigenvalue's rounding error). When ``R`` is the global minimiser and the Shor
    relaxation of the orthogonality-constrained problem is tight, ``S ⪰ 0`` and the bound
    equals the cost (the certificate of Rosen, Carlone, Bandeira & Leonard, "SE-Sync", IJRR
    38 (2019), for these constraints; Wise et al. 2025 certify the same way with their
    redundant set).
    """
    R = np.asarray(R, np.float64)
    N = R.shape[0]
    rho = np.append(_vec(R).reshape(-1), 1.0)
    g = Q @ rho
    G = _unvec(g[:-1].reshape(N, 9))
    Lam = np.einsum("nji,njk->nik", R, G)
    Lam = 0.5 * (Lam + np.swapaxes(Lam, 1, 2))
    S = np.array(Q, np.float64, copy=True)
    for k in range(N):
        S[9 * k : 9 * k + 9, 9 * k : 9 * k + 9] -= np.kron(Lam[k], np.eye(3))
    gamma = float(g[-1])
    S[-1, -1] -= gamma
    lam_min = float(np.linalg.eigvalsh(0.5 * (S + S.T))[0])
    eps = 10 * S.shape[0] * np.finfo(float).eps * float(np.linalg.norm(S))
    d = float(np.einsum("nii->", Lam)) + gamma
    return d + min(0.0, lam_min - eps) * (3 * N + 1), lam_min


def _linear_start(A, B, ci, ti, C, Tn):
    """Rotations from the linear rotation system (orthogonality dropped): per connected
    group its smallest eigenvector, signed to positive determinants, projected on SO(3)."""
    Gram = _rotation_system(A, B, ci, ti, C, Tn)
    labels = _component_labels(ci, ti, C, Tn)
    R = np.zeros((C + Tn, 3, 3))
    for k in range(int(labels.max()) + 1):
        idx = np.flatnonzero(labels == k)
        cols = (9 * idx[:, None] + np.arange(9)).reshape(-1)
        v = np.linalg.eigh(Gram[np.ix_(cols, cols)])[1][:, 0]
        M = _unvec(v.reshape(-1, 9))
        if np.sum(np.linalg.det(M)) < 0:
            M = -M
        R[idx] = _project_so3(M)
    return R


def _global_rotations(Q, N, options, guesses=(), relaxation="sdp", start=None):
    """Certified minimum of ``ρᵀ Q ρ`` over N rotations: ``(R, value, res, ok, certificate,
    status, scale, bound)`` (value and bound of the scaled cost; multiply by ``scale``).
    ``relaxation="sdp"``: the Shor relaxation solved by Clarabel (``res`` its
    :class:`jaxcal.polyopt.PolyoptResult`); ``"dual"``: local minimisation from ``start`` and
    the guesses, certified by :func:`dual_certificate` (``res`` None)."""
    scale = float(np.abs(Q).max()) or 1.0
    Qs = Q / scale
    res = None
    starts = [np.asarray(g) for g in guesses]
    if relaxation == "sdp":
        res = parametric_problem(N, DEFAULT_OPTIONS if options is None else options).solve(Qs)
        starts += [np.asarray(p) for p in res.minimizers]
        if res.best_point is not None:
            starts.append(np.asarray(res.best_point))
        if res.moments is not None and np.all(np.isfinite(res.moments)):
            starts.append(np.asarray(res.moments[1 : 9 * N + 1]))
    elif start is not None:
        starts.append(_vec(start).reshape(-1))
    best_R, best_val = None, np.inf
    for s in starts:
        if s.size != 9 * N or not np.all(np.isfinite(s)):
            continue
        R, val = _polish_rotations(Qs, _project_so3(_unvec(s.reshape(N, 9))))
        if val < best_val:
            best_R, best_val = R, val
    if best_R is None:
        best_R = np.broadcast_to(np.eye(3), (N, 3, 3)).copy()
        best_R, best_val = _polish_rotations(Qs, best_R)
    if relaxation == "sdp":
        bound = float(res.bound)
        solved = res.status in ("optimal", "optimal_inaccurate")
        rank_one = bool(res.rank_test is not None and res.rank_test.passed
                        and res.rank_test.rank == 1)
    else:
        bound, _ = dual_certificate(Qs, best_R)
        rng = np.random.default_rng(0)
        for _ in range(DUAL_RESTARTS):  # not certified: other local minima from random starts
            if best_val - bound <= OPTIMALITY_TOL * max(1.0, abs(bound)):
                break
            R, val = _polish_rotations(Qs, Rotation.random(N, random_state=rng).as_matrix())
            if val < best_val:
                best_R, best_val = R, val
                bound, _ = dual_certificate(Qs, best_R)
        solved, rank_one = True, False
    ok = bool(solved and np.isfinite(bound)
              and best_val - bound <= OPTIMALITY_TOL * max(1.0, abs(bound)))
    if relaxation == "dual":
        certificate = "dual_psd" if ok else None
    else:
        certificate = ("rank_one" if rank_one else "bound_attained") if ok else None
    status = "certified" if ok else (
        "not_certified" if solved and res is None or res.status.startswith("optimal")
        else res.status)
    return best_R, best_val, res, ok, certificate, status, scale, bound


# --------------------------------------------------------------------------- validation
def _as_index(name, idx, n, count):
    a = np.asarray(idx)
    if a.shape != (n,) or not np.issubdtype(a.dtype, np.integer):
        raise InputError(f"{name}: expected {n} integers (one per measurement), received "
                         f"shape {a.shape} of {a.dtype}")
    if n and a.min() < 0:
        raise InputError(f"{name}: expected non-negative indices, received {int(a.min())}")
    count = int(a.max()) + 1 if count is None else int(count)
    if n and a.max() >= count:
        raise InputError(f"{name}: index {int(a.max())} out of range for {count}")
    missing = np.setdiff1d(np.arange(count), a)
    if missing.size:
        raise InputError(f"{name}: no measurement for index(es) {missing.tolist()} (each "
                         "camera and each target needs measurements)")
    return a.astype(np.int64), count


def _component_labels(ci, ti, C, Tn):
    """Connected group of each rotation (cameras, then targets) in the camera–target graph
    whose edges are the measurements."""
    parent = list(range(C + Tn))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for c, t in zip(ci, ti, strict=True):
        parent[find(int(c))] = find(C + int(t))
    roots = [find(k) for k in range(C + Tn)]
    return np.unique(roots, return_inverse=True)[1].reshape(-1)


def _rotation_system(A, B, ci, ti, C, Tn):
    """``Σ GᵢᵀGᵢ`` ``(9N, 9N)`` of the linear rotation equations ``R_A R_X − R_Z R_B = 0``
    (orthogonality dropped, unit weights)."""
    n = A.shape[0]
    G = np.zeros((n, 9, 9 * (C + Tn)))
    rows, r9 = np.arange(n)[:, None, None], np.arange(9)[None, :, None]
    G[rows, r9, (9 * ci[:, None] + np.arange(9))[:, None, :]] = _kron_I_R(A[:, :3, :3])
    G[rows, r9, (9 * (C + ti)[:, None] + np.arange(9))[:, None, :]] -= _kron_Rt_I(B[:, :3, :3])
    G = G.reshape(9 * n, -1)
    return G.T @ G


def _check_identifiable(A, B, ci, ti, C, Tn, estimate_scale):
    """Raise :class:`InputError` when the measurements leave the translations (and scale) or
    the rotations undetermined; returns the number of connected camera–target groups."""
    n = A.shape[0]
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    sv = np.sqrt(np.maximum(np.linalg.eigvalsh(_rotation_system(A, B, ci, ti, C, Tn)), 0.0))
    k = int(_component_labels(ci, ti, C, Tn).max()) + 1
    if sv[k] < ROTATION_DEGENERATE_RTOL * sv[-1]:
        raise InputError(
            f"T_base_gripper, T_cam_target: the rotations are not determined by these "
            f"{n} measurements (relative singular value {sv[k] / sv[-1]:.2g} of the linear "
            "rotation system: too few poses per camera and target, or rotations about "
            "parallel axes only)")
    M_uu = cost_matrices(A, B, ci, ti, C, Tn, np.ones(n), eye, estimate_scale,
                         normal_only=True)
    cond = np.linalg.cond(M_uu)
    if not np.isfinite(cond) or cond > TRANSLATION_COND_MAX:
        what = "translations and the scale" if estimate_scale else "translations"
        raise InputError(
            f"T_base_gripper, T_cam_target: the {what} are not determined by these "
            f"measurements (normal matrix condition {cond:.3g}); each camera and target "
            "needs poses with different rotations (and, for the scale, translations)")
    return k


def _as_precision(name, v, n, matrix_ok):
    a = np.asarray(v, np.float64)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if matrix_ok and a.shape == (n,):
        a = a[:, None, None] * np.eye(3)
    want = (n, 3, 3) if matrix_ok else (n,)
    if a.shape != want and not (matrix_ok and a.shape == (3, 3)):
        raise InputError(f"{name}: expected a positive number, ({n},)"
                         + (f" or ({n}, 3, 3)" if matrix_ok else "") + f", received {a.shape}")
    if matrix_ok and a.shape == (3, 3):
        a = np.broadcast_to(a, (n, 3, 3)).copy()
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name}: expected finite values")
    if matrix_ok:
        if np.abs(a - np.swapaxes(a, 1, 2)).max() > 1e-9 * max(np.abs(a).max(), 1e-300) \
                or np.linalg.eigvalsh(a).min() <= 0:
            raise InputError(f"{name}: expected symmetric positive definite matrices")
    elif a.min() <= 0:
        raise InputError(f"{name}: expected positive values")
    return a


# --------------------------------------------------------------------------- result
@dataclass(frozen=True)
class GeneralisedResult:
    """Outcome of :func:`calibrate_generalised` (host-side, NumPy; metres, radians).

    Attributes:
      T_gripper_cam: ``(C, 4, 4)`` each camera in the gripper frame.
      T_base_target: ``(T, 4, 4)`` each target in the robot's base frame.
      scale: metres per target unit of the camera translations (1.0 when known).
      certified: the global step proved its rotations minimise the cost it solved.
      certificate: "rank_one", "bound_attained", "dual_psd" or None (module docstring).
      status: "certified", "not_certified" or the relaxation's failure status.
      bound: the verified lower bound on that cost; cost: its value at the global solution.
      global_T_gripper_cam, global_T_base_target, global_scale: the certified global
        solution (before the refinement).
      rotation_precision: ``(n,)`` ``κ_i`` of the solved cost; translation_precision:
        ``(n, 3, 3)`` ``W_i`` (target units⁻², when the scale is estimated).
      weight_rounds: global re-solves with estimated weights.
      refined: the refinement ran; refine_status: its LM status name (None when not run).
      refine_cost: ``Σ_i |W̃_i r_i|²`` of the refinement at its solution; chi2_per_dof that
        over ``6n − 6(C + T) − [1]``.
      covariance: ``(6(C + T) [+1], same)`` of the right perturbations ``(rho, omega)`` of
        every ``T_gripper_cam`` then every ``T_base_target``, then ``log scale`` when
        estimated (the refinement's inverse Gauss–Newton Hessian; None without refinement).
      relaxation: the :class:`jaxcal.polyopt.PolyoptResult` of the last global solve (None
        with ``relaxation="dual"``).
      message: the relaxation's explanation.
      timings: seconds, ``{"global": …, "refine": …}``.
    """

    T_gripper_cam: np.ndarray
    T_base_target: np.ndarray
    scale: float
    certified: bool
    certificate: str | None
    status: str
    bound: float
    cost: float
    global_T_gripper_cam: np.ndarray
    global_T_base_target: np.ndarray
    global_scale: float
    rotation_precision: np.ndarray
    translation_precision: np.ndarray
    weight_rounds: int
    refined: bool
    refine_status: str | None
    refine_cost: float
    chi2_per_dof: float
    covariance: np.ndarray | None
    relaxation: polyopt.PolyoptResult | None
    message: str
    timings: dict

    @property
    def std_camera(self) -> np.ndarray | None:
        """``(C, 6)`` standard deviations of each camera's ``(rho, omega)`` (m, rad)."""
        if self.covariance is None:
            return None
        d = np.sqrt(np.maximum(np.diag(self.covariance), 0.0))
        return d[: 6 * self.T_gripper_cam.shape[0]].reshape(-1, 6)

    @property
    def std_target(self) -> np.ndarray | None:
        """``(T, 6)`` standard deviations of each target's ``(rho, omega)`` (m, rad)."""
        if self.covariance is None:
            return None
        d = np.sqrt(np.maximum(np.diag(self.covariance), 0.0))
        C, Tn = self.T_gripper_cam.shape[0], self.T_base_target.shape[0]
        return d[6 * C : 6 * (C + Tn)].reshape(-1, 6)


# --------------------------------------------------------------------------- refinement
def _inv(T):
    out = np.zeros(T.shape)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _skew(v):
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    return K - np.swapaxes(K, -1, -2)


def _adjoint(T):
    """``(…, 6, 6)`` adjoint of ``T`` on twists ``(rho, omega)``: ``T exp(ξ) T⁻¹ = exp(Ad ξ)``."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    Ad = np.zeros(T.shape[:-2] + (6, 6))
    Ad[..., :3, :3] = R
    Ad[..., :3, 3:] = _skew(t) @ R
    Ad[..., 3:, 3:] = R
    return Ad


def _left_jacobian_inv(phi):
    """``(…, 3, 3)`` inverse left Jacobian of SO(3): ``log(exp(ω) R) ≈ log R + J_l⁻¹ ω``."""
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = _skew(phi)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    coef = np.where(small, 1.0 / 12.0 + th**2 / 720.0,
                    1.0 / ths**2 - (1 + np.cos(ths)) / (2 * ths * np.sin(ths)))
    return np.eye(3) - 0.5 * K + coef * (K @ K)


def _discrepancy(X, Z, A, B, alpha):
    """``D_i = Z_i⁻¹ A_i X_i B_i(α)⁻¹`` and its residual ``(t_D, log R_D)`` ``(n, 6)``; ``X``,
    ``Z`` gathered per measurement, ``B`` the measured ``T_target_cam`` (target units)."""
    Bs = B.copy()
    Bs[:, :3, 3] *= alpha
    D = _inv(Z) @ A @ X @ _inv(Bs)
    return D, Bs, np.concatenate([D[:, :3, 3], so3.log_host(D[:, :3, :3])], axis=1)


def _residual_jacobians(X, Z, A, B, alpha):
    """Residuals ``(n, 6)`` and their Jacobians (analytic, first order) with respect to the
    right perturbations of ``X_i`` and ``Z_i`` ``(n, 6, 6)``, ``log α`` ``(n, 6)``, the
    camera pose (``T_cam_target = T̂ exp(ε)``, metric, target frame) and the robot pose
    (``T_base_gripper = T̂ exp(η)``, gripper frame) ``(n, 6, 6)`` each.

    A left perturbation ``exp(η) D`` changes the residual by ``M η``,
    ``M = [[I, −[t_D]×], [0, J_l⁻¹(log R_D)]]``; ``X exp(ξ)`` is ``exp(Ad_{Z⁻¹A X} ξ) D``,
    ``Z exp(ξ)`` is ``exp(−ξ) D``, ``α e^λ`` moves ``t_D`` by ``−λ α R_D t_B``, the camera
    pose's ``ε`` is ``exp(Ad_D ε) D`` and the robot's ``η`` is ``exp(Ad_{Z⁻¹A} η) D``.
    """
    D, Bs, r = _discrepancy(X, Z, A, B, alpha)
    n = A.shape[0]
    M = np.zeros((n, 6, 6))
    M[:, :3, :3] = np.eye(3)
    M[:, :3, 3:] = -_skew(D[:, :3, 3])
    M[:, 3:, 3:] = _left_jacobian_inv(r[:, 3:])
    ZA = _inv(Z) @ A
    Jx = M @ _adjoint(ZA @ X)
    Jz = -M
    Ja = -np.einsum("nij,nj->ni", D[:, :3, :3], Bs[:, :3, 3])
    Ja = np.einsum("nij,nj->ni", M[:, :, :3], Ja)
    Je = M @ _adjoint(D)
    Jn = M @ _adjoint(ZA)
    return r, Jx, Jz, Ja, Je, Jn


def _whitened_system(X, Z, alpha, A, B, ci, ti, Wh, est):
    """Whitened residuals ``(6n,)``, Jacobian ``(6n, 6(C + T) [+1])`` and raw residuals."""
    C, Tn, n = X.shape[0], Z.shape[0], A.shape[0]
    r, Jx, Jz, Ja, _, _ = _residual_jacobians(X[ci], Z[ti], A, B, alpha)
    J = np.zeros((n, 6, 6 * (C + Tn) + int(est)))
    rows = np.arange(n)[:, None, None]
    r6 = np.arange(6)[None, :, None]
    J[rows, r6, (6 * ci[:, None] + np.arange(6))[:, None, :]] = Jx
    J[rows, r6, (6 * (C + ti)[:, None] + np.arange(6))[:, None, :]] += Jz
    if est:
        J[:, :, -1] = Ja
    rw = np.einsum("nij,nj->ni", Wh, r).reshape(-1)
    Jw = np.einsum("nij,njk->nik", Wh, J).reshape(6 * n, -1)
    return rw, Jw, r


def _retract(T, xi):
    """``T · (exp(ω), ρ)``: a retraction with the first order of ``T exp(ξ)``."""
    out = T.copy()
    out[..., :3, :3] = T[..., :3, :3] @ so3.exp_host(xi[..., 3:])
    out[..., :3, 3] = T[..., :3, 3] + np.einsum("...ij,...j->...i", T[..., :3, :3],
                                                xi[..., :3])
    return out


def _apply(X, Z, alpha, step, est):
    C = X.shape[0]
    xi = step[: 6 * (C + Z.shape[0])].reshape(-1, 6)
    return (_retract(X, xi[:C]), _retract(Z, xi[C:]),
            alpha * float(np.exp(step[-1])) if est else alpha)


def _pose_covariances(X, Z, A, B, alpha, cov_cam, cov_rob):
    """Per measurement (``X``, ``Z`` gathered): the ``(6, 6)`` covariance of the discrepancy
    residual and the ``(3, 3)`` covariance of the algebraic translation residual
    ``t(A X − Z B)`` (metres), first order in the camera (metric, target frame) and robot
    (gripper frame) perturbations, as :func:`jaxcal.handeye.weights.residual_covariances`."""
    _, _, _, _, Je, Jn = _residual_jacobians(X, Z, A, B, alpha)
    S = Je @ cov_cam @ np.swapaxes(Je, 1, 2) + Jn @ cov_rob @ np.swapaxes(Jn, 1, 2)
    Bs = B.copy()
    Bs[:, :3, 3] *= alpha
    # δt(A X) = R_A (ρ_η − [t_X]× ω_η); B' = exp(−ε) B̂': δt(−Z B') = R_Z (ρ_ε − [t_B]× ω_ε)
    Ke = np.concatenate([Z[:, :3, :3], -Z[:, :3, :3] @ _skew(Bs[:, :3, 3])], axis=2)
    Kn = np.concatenate([A[:, :3, :3], -A[:, :3, :3] @ _skew(X[:, :3, 3])], axis=2)
    St = Ke @ cov_cam @ np.swapaxes(Ke, 1, 2) + Kn @ cov_rob @ np.swapaxes(Kn, 1, 2)
    return 0.5 * (S + np.swapaxes(S, 1, 2)), 0.5 * (St + np.swapaxes(St, 1, 2))


def _lm(X, Z, alpha, A, B, ci, ti, Wh, est, max_steps=REFINE_MAX_STEPS):
    """Levenberg–Marquardt on the whitened discrepancies (host loop, jitted linearisation)."""
    rw, J, _ = _whitened_system(X, Z, alpha, A, B, ci, ti, Wh, est)
    f = float(rw @ rw)
    mu = 1e-4
    status = Status.max_steps
    for _ in range(max_steps):
        H, g = J.T @ J, J.T @ rw
        D = np.diag(np.diag(H)) + 1e-12 * np.trace(H) / H.shape[0] * np.eye(H.shape[0])
        accepted = False
        for _ in range(30):
            step = -np.linalg.solve(H + mu * D, g)
            Xn, Zn, an = _apply(X, Z, alpha, step, est)
            rn, Jn, _ = _whitened_system(Xn, Zn, an, A, B, ci, ti, Wh, est)
            fn = float(rn @ rn)
            if np.isfinite(fn) and fn <= f:
                accepted = True
                break
            mu *= 10.0
        if not accepted:
            status = Status.converged if f - 0.0 <= REFINE_TOL * max(f, 1.0) or mu > 1e10 \
                else Status.stalled
            break
        small = (f - fn <= REFINE_TOL * max(f, 1e-300)) or np.abs(step).max() < REFINE_TOL
        X, Z, alpha, rw, J, f = Xn, Zn, an, rn, Jn, fn
        mu = max(mu / 10.0, 1e-12)
        if small:
            status = Status.converged
            break
    return X, Z, alpha, status, rw, J


def _metric_camera_covariance(cov, alpha):
    D = np.r_[np.full(3, alpha), np.ones(3)]
    return cov * D[:, None] * D[None, :]


# --------------------------------------------------------------------------- main
def _transforms(R, t):
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def _global_solve(A, B, ci, ti, C, Tn, kappa, W, est, options, guesses, relaxation):
    Q, Tm, _ = cost_matrices(A, B, ci, ti, C, Tn, kappa, W, est)
    N = C + Tn
    start = _linear_start(A, B, ci, ti, C, Tn) if relaxation == "dual" else None
    R, val, res, ok, cert, status, scale, bound = _global_rotations(
        Q, N, options, guesses, relaxation, start)
    rho = np.append(_vec(R).reshape(-1), 1.0)
    u = Tm @ rho
    s = float(u[-1]) if est else 1.0
    t = u[: 3 * N].reshape(N, 3) / s
    X = _transforms(R[:C], t[:C])
    Z = _transforms(R[C:], t[C:])
    message = res.message if res is not None else (
        f"dual certificate: cost − verified bound = {val - bound:.3g} (scaled cost)")
    return dict(X=X, Z=Z, alpha=1.0 / s, cost=val * scale, bound=bound * scale,
                certified=ok, certificate=cert, status=status, res=res, R=R, message=message)


def _check_weighting(translation_weight, rotation_precision, translation_precision,
                     camera_covariance, robot_covariance):
    given = rotation_precision is not None or translation_precision is not None
    cov_given = camera_covariance is not None or robot_covariance is not None
    if given and (rotation_precision is None or translation_precision is None):
        raise InputError("rotation_precision, translation_precision: give both or neither")
    if sum([given, cov_given, translation_weight is not None]) > 1:
        raise InputError("translation_weight, rotation_precision/translation_precision, "
                         "camera_covariance/robot_covariance: give at most one weighting")
    if translation_weight is not None and not (np.isfinite(translation_weight)
                                               and translation_weight > 0):
        raise InputError(f"translation_weight: expected a positive number, received "
                         f"{translation_weight!r}")
    return given, cov_given


def _weighted_global(A, B, ci, ti, C, Tn, est, options, relaxation, translation_weight,
                     rotation_precision, translation_precision, given, cov_given, Sc, Sr):
    """The global solve with the weights given, estimated (feasible GLS) or from the pose
    covariances: ``(solution, κ, W, re-solves)``."""
    n = A.shape[0]
    eye = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    rounds = 0
    if given:
        kappa = _as_precision("rotation_precision", rotation_precision, n, False)
        W = _as_precision("translation_precision", translation_precision, n, True)
        g = _global_solve(A, B, ci, ti, C, Tn, kappa, W, est, options, (), relaxation)
    else:
        w = 1.0 if translation_weight is None else float(translation_weight)
        kappa, W = np.ones(n), w * w * eye
        g = _global_solve(A, B, ci, ti, C, Tn, kappa, W, est, options, (), relaxation)
        if translation_weight is None and not cov_given:
            for _ in range(globalopt.AUTO_WEIGHT_ROUNDS):
                rot, tr = _cost_parts(A, B, g["X"], g["Z"], g["alpha"], ci, ti)
                s_rot, s_tr = float(rot.sum()), float(tr.sum())
                if not (s_rot > globalopt._TINY and s_tr > globalopt._TINY):
                    break
                w_new = float(np.clip(np.sqrt(s_rot / s_tr), *globalopt.AUTO_WEIGHT_RANGE))
                if abs(w_new - w) <= globalopt.AUTO_WEIGHT_RTOL * w:
                    break
                w = w_new
                kappa, W = np.ones(n), w * w * eye
                g = _global_solve(A, B, ci, ti, C, Tn, kappa, W, est, options,
                                  [_vec(g["R"]).reshape(-1)], relaxation)
                rounds += 1
        elif cov_given:
            kappa, W = _covariance_precisions(A, B, ci, ti, g, Sc, Sr)
            g = _global_solve(A, B, ci, ti, C, Tn, kappa, W, est, options,
                              [_vec(g["R"]).reshape(-1)], relaxation)
            rounds = 1
    return g, kappa, W, rounds


def calibrate_generalised(
    T_base_gripper,
    T_cam_target,
    camera_index,
    target_index,
    *,
    n_cameras: int | None = None,
    n_targets: int | None = None,
    estimate_scale: bool = False,
    translation_weight: float | None = None,
    rotation_precision=None,
    translation_precision=None,
    camera_covariance=None,
    robot_covariance=None,
    refine_result: bool | None = None,
    relaxation: str = "auto",
    options: polyopt.SolveOptions | None = None,
) -> GeneralisedResult:
    """Certified generalised robot-world/hand-eye calibration (module docstring).

    Args:
      T_base_gripper: ``(n, 4, 4)`` the robot pose of each measurement (metres).
      T_cam_target: ``(n, 4, 4)`` the pose of target ``target_index[i]`` in camera
        ``camera_index[i]`` (PnP; metres, or target units with ``estimate_scale``).
      camera_index, target_index: ``(n,)`` integers; every camera ``0 … C−1`` and every
        target ``0 … T−1`` must occur.
      n_cameras, n_targets: ``C``, ``T`` (default: largest index + 1).
      estimate_scale: the camera translations have an unknown metric scale (estimated).
      translation_weight: ``w`` (1/length unit): ``κ = 1``, ``τ = w²`` for every measurement
        (the cost of :func:`jaxcal.handeye.globalopt.solve_axzb`); None (with no precisions
        or covariances) estimates it from the residuals as
        :func:`jaxcal.handeye.globalopt.solve_auto_weight`.
      rotation_precision: ``κ_i`` (scalar or ``(n,)``), with translation_precision ``τ_i``
        (scalar, ``(n,)``, ``(3, 3)`` or ``(n, 3, 3)``; target units⁻² with
        ``estimate_scale``): the weights of the cost, given.
      camera_covariance: ``(n, 6, 6)`` or ``(6, 6)`` of the right perturbation of each
        ``T_cam_target`` (target frame, :func:`jaxcal.handeye.weights.camera_pose_covariance`),
        robot_covariance: ``(6, 6)`` or ``(n, 6, 6)`` of each ``T_base_gripper`` (gripper
        frame, :func:`jaxcal.handeye.weights.robot_covariance`): the per-measurement weights
        follow from them (first order), for the global step and the refinement.
      refine_result: run the local refinement; None (default): when pose covariances are
        given (the maximum-likelihood refinement to first order); without them the certified
        global minimum of ``J``, already the maximum-likelihood estimate of its noise model,
        is the result.
      relaxation: "sdp" (the Shor relaxation solved by Clarabel through
        :func:`parametric_problem`), "dual" (a local minimisation from the linear
        initialisation, certified by :func:`dual_certificate`), or "auto": "sdp" up to
        ``SDP_MAX_ROTATIONS`` rotations, "dual" beyond (Clarabel's interior point factorises
        a dense block of the moment matrix's ``svec`` size, ``(9N + 1)(9N + 2)/2``).
      options: :class:`jaxcal.polyopt.SolveOptions` of the relaxation.

    Returns:
      :class:`GeneralisedResult`.

    Raises:
      jaxcal.InputError: bad shapes or rotations, fewer than 3 measurements, indices out of
        range or unused, non-positive precisions, both precisions and a weight or
        covariances, rotations or translations (and scale) the measurements do not determine.
    """
    t0 = time.perf_counter()
    if relaxation not in ("auto", "sdp", "dual"):
        raise InputError(f"relaxation: expected 'auto', 'sdp' or 'dual', received "
                         f"{relaxation!r}")
    A = poses._as_transforms("T_base_gripper", T_base_gripper)
    Tc = poses._as_transforms("T_cam_target", T_cam_target)
    n = A.shape[0]
    if Tc.shape[0] != n:
        raise InputError(f"T_base_gripper, T_cam_target: expected the same number of poses, "
                         f"received {n} and {Tc.shape[0]}")
    if n < MIN_MEASUREMENTS:
        raise InputError(f"T_base_gripper, T_cam_target: expected at least {MIN_MEASUREMENTS} "
                         f"measurements, received {n}")
    ci, C = _as_index("camera_index", camera_index, n, n_cameras)
    ti, Tn = _as_index("target_index", target_index, n, n_targets)
    est = bool(estimate_scale)
    B = _inv(Tc)
    given, cov_given = _check_weighting(translation_weight, rotation_precision,
                                        translation_precision, camera_covariance,
                                        robot_covariance)
    Sc = weights._as_covariances("camera_covariance", camera_covariance, n)
    Sr = weights._as_covariances("robot_covariance", robot_covariance, n)
    _check_identifiable(A, B, ci, ti, C, Tn, est)
    if relaxation == "auto":
        relaxation = "sdp" if C + Tn <= SDP_MAX_ROTATIONS else "dual"
    g, kappa, W, rounds = _weighted_global(
        A, B, ci, ti, C, Tn, est, options, relaxation, translation_weight,
        rotation_precision, translation_precision, given, cov_given, Sc, Sr)
    t_global = time.perf_counter() - t0
    if not g["certified"]:
        warnings.warn(f"calibrate_generalised: the global step is not certified "
                      f"({g['status']}: {g['message']}); the result is the best local "
                      "solution found", JaxcalWarning, stacklevel=2)
    if est and not g["alpha"] > 0:
        warnings.warn(f"calibrate_generalised: the estimated scale is not positive "
                      f"({g['alpha']:.3g}): the data do not fit the model", JaxcalWarning,
                      stacklevel=2)

    X, Z, alpha = g["X"], g["Z"], g["alpha"]
    refined, rstatus, rcost, chi2, cov = False, None, np.nan, np.nan, None
    t1 = time.perf_counter()
    if refine_result is None:
        refine_result = cov_given
    if refine_result:
        X, Z, alpha, rstatus, rcost, chi2, cov = _refine(
            A, B, ci, ti, X, Z, alpha, est, Sc if cov_given else None,
            Sr if cov_given else None, kappa, W, given)
        refined = True
    return GeneralisedResult(
        T_gripper_cam=X, T_base_target=Z, scale=float(alpha), certified=g["certified"],
        certificate=g["certificate"], status=g["status"], bound=g["bound"], cost=g["cost"],
        global_T_gripper_cam=g["X"], global_T_base_target=g["Z"], global_scale=g["alpha"],
        rotation_precision=kappa, translation_precision=W, weight_rounds=rounds,
        refined=refined, refine_status=rstatus, refine_cost=rcost, chi2_per_dof=chi2,
        covariance=cov, relaxation=g["res"], message=g["message"],
        timings={"global": t_global, "refine": time.perf_counter() - t1},
    )


def _covariance_precisions(A, B, ci, ti, g, Sc, Sr):
    """Per-measurement ``κ_i`` and ``W_i`` at the solution ``g`` from the pose covariances:
    ``κ_i = 3/(2 tr Σ_rot,i)`` (``Σ_rot,i`` the covariance of ``log R_D``, so that
    ``κ_i‖ΔR‖²_F ≈ |δθ|²/σ²`` with ``σ² = tr Σ_rot,i/3``) and ``W_i`` the inverse covariance
    of the algebraic translation residual ``t(A X − Z B)``, times ``α²`` (the cost's residual
    is the metric one divided by ``α``)."""
    alpha = g["alpha"]
    S, St = _pose_covariances(g["X"][ci], g["Z"][ti], A, B, alpha,
                              _metric_camera_covariance(Sc, alpha), Sr)
    tr_rot = np.einsum("nii->n", S[:, 3:, 3:])
    if np.any(tr_rot <= 0) or np.any(np.linalg.eigvalsh(St).min(axis=1) <= 0):
        raise InputError("camera_covariance, robot_covariance: the residual covariance of "
                         "some measurement is singular (give covariances covering all six "
                         "directions)")
    kappa = 3.0 / (2.0 * tr_rot)
    # the cost's translation residual is the metric one divided by α
    W = np.linalg.inv(St) * alpha**2
    return kappa, 0.5 * (W + np.swapaxes(W, 1, 2))


def _refine(A, B, ci, ti, X, Z, alpha, est, Sc, Sr, kappa, W, given):
    n = A.shape[0]
    dof = max(6 * n - 6 * (X.shape[0] + Z.shape[0]) - int(est), 1)
    if Sc is not None:
        for _ in range(WEIGHT_ROUNDS):
            S, _ = _pose_covariances(X[ci], Z[ti], A, B, alpha,
                                     _metric_camera_covariance(Sc, alpha), Sr)
            Wh = weights.whitening(S)
            X, Z, alpha, status, rw, J = _lm(X, Z, alpha, A, B, ci, ti, Wh, est)
    elif given:
        # the cost's own weights: rotation 2κ|δθ|², translation (metric) τ/α² (trace/3)
        tau = np.einsum("nii->n", W) / 3.0 / alpha**2
        Wd = np.concatenate([np.sqrt(tau)[:, None] * np.ones(3),
                             np.sqrt(2 * kappa)[:, None] * np.ones(3)], axis=1)
        Wh = np.einsum("ni,ij->nij", Wd, np.eye(6))
        X, Z, alpha, status, rw, J = _lm(X, Z, alpha, A, B, ci, ti, Wh, est)
    else:  # isotropic, the two variances estimated from the residuals
        eye6 = np.broadcast_to(np.eye(6), (n, 6, 6))
        for _ in range(ISOTROPIC_ROUNDS):
            r = _whitened_system(X, Z, alpha, A, B, ci, ti, eye6, est)[2]
            st = max(float(np.sqrt(np.mean(r[:, :3] ** 2))), 1e-15)
            sr = max(float(np.sqrt(np.mean(r[:, 3:] ** 2))), 1e-15)
            Wh = np.broadcast_to(np.diag(np.r_[np.full(3, 1 / st), np.full(3, 1 / sr)]),
                                 (n, 6, 6))
            X, Z, alpha, status, rw, J = _lm(X, Z, alpha, A, B, ci, ti, Wh, est)
    cost = float(rw @ rw)
    return X, Z, alpha, status_name(status), cost, cost / dof, np.linalg.pinv(J.T @ J)


# --------------------------------------------------------------------------- synthetic
@dataclass(frozen=True)
class GeneralisedScene:
    """Synthetic multi-camera multi-target data and its truth (metres).

    Attributes:
      T_base_gripper: ``(n, 4, 4)`` robot poses (noisy).
      T_cam_target: ``(n, 4, 4)`` target poses in the camera (noisy; translations divided
        by ``scale``, i.e. in target units).
      camera_index, target_index: ``(n,)``.
      X_true: ``(C, 4, 4)`` ``T_gripper_cam``; Z_true: ``(T, 4, 4)`` ``T_base_target``.
      scale: metres per target unit (the truth of ``GeneralisedResult.scale``).
    """

    T_base_gripper: np.ndarray
    T_cam_target: np.ndarray
    camera_index: np.ndarray
    target_index: np.ndarray
    X_true: np.ndarray
    Z_true: np.ndarray
    scale: float


def make_generalised_scene(
    seed: int | np.random.Generator = 0,
    n_cameras: int = 2,
    n_targets: int = 3,
    n_per_pair: int | np.ndarray = 6,
    rot_noise_deg: float = 0.1,
    trans_noise_mm: float = 1.0,
    scale: float = 1.0,
    cone_deg: float = 35.0,
    roll_deg: float = 30.0,
    distance_m: tuple[float, float] = (0.5, 1.5),
) -> GeneralisedScene:
    """Random scene: ``C`` cameras on the gripper (any orientation, within 20 cm of it),
    ``T`` targets in the world (within 2 m of the base), and for each (camera, target) pair
    ``n_per_pair[c, t]`` measurements (0: the pair is never seen), each a view of the target
    from a cap of directions around its normal (as :func:`jaxcal.handeye.synthetic.make_scene`)
    and the robot pose that puts the camera there. Noise: right perturbations of both poses,
    isotropic Gaussian, RMS magnitudes ``rot_noise_deg`` and ``trans_noise_mm``; then the
    camera's translations are divided by ``scale``.
    """
    from jaxcal.handeye.synthetic import _perturb

    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    counts = np.broadcast_to(np.asarray(n_per_pair, np.int64), (n_cameras, n_targets))
    X = _transforms(Rotation.random(n_cameras, random_state=rng).as_matrix(),
                    rng.uniform(-0.2, 0.2, (n_cameras, 3)))
    Z = _transforms(Rotation.random(n_targets, random_state=rng).as_matrix(),
                    rng.uniform(-2.0, 2.0, (n_targets, 3)))
    ci = np.repeat(np.arange(n_cameras), counts.sum(axis=1))
    ti = np.concatenate([np.repeat(np.arange(n_targets), counts[c]) for c in range(n_cameras)])
    n = ci.size
    T_target_cam = np.zeros((n, 4, 4))
    for k in range(n):
        while True:
            v = rng.normal(size=3)
            v /= np.linalg.norm(v)
            v = v if v[2] > 0 else -v
            if np.degrees(np.arccos(v[2])) <= cone_deg:
                break
        zc = -v
        xc = np.cross([0.0, 1.0, 0.0], zc)
        xc /= np.linalg.norm(xc)
        R = np.stack([xc, np.cross(zc, xc), zc], axis=1)
        roll = Rotation.from_rotvec([0, 0, np.radians(rng.uniform(-roll_deg, roll_deg))])
        T_target_cam[k] = _transforms(R @ roll.as_matrix(), v * rng.uniform(*distance_m))
    inv = _inv(T_target_cam)
    A = Z[ti] @ T_target_cam @ _inv(X)[ci]
    A = _perturb(rng, A, rot_noise_deg, trans_noise_mm * 1e-3)
    Tc = _perturb(rng, inv, rot_noise_deg, trans_noise_mm * 1e-3)
    Tc[:, :3, 3] /= scale
    return GeneralisedScene(A, Tc, ci, ti, X, Z, float(scale))

