"""Hand-eye problems written as polynomial programs with the translations kept as unknowns.

The robot-world problem ``A'_i X = Z B'_i`` in 14 variables, as Heller, Henrion & Pajdla pose
it ("Hand-eye and robot-world calibration by global polynomial optimization", ICRA 2014; the
Frobenius-norm, quaternion formulation solved with GpoSolver):

    minimise    f = Σ_i ‖A'_i X(q_X, t_X) − Z(q_Z, t_Z) B'_i‖²_F
    subject to  ‖q_X‖² = 1,  ‖q_Z‖² = 1,  ‖t_X‖² ≤ s_X,  ‖t_Z‖² ≤ s_Z
                (and, with ``hemisphere=True``, q_X,w ≥ 0, q_Z,w ≥ 0),

``X = [R(q_X), t_X; 0, 1]``, ``Z = [R(q_Z), t_Z; 0, 1]``, ``R(q)`` the homogeneous quadratic
rotation of :mod:`jaxcal.handeye.polynomial` (quaternions ``(w, x, y, z)``). The variables are
``x = (q_X, t_X, q_Z, t_Z)`` (indices 0–3, 4–6, 7–10, 11–13). The ball constraints make the
feasible set compact (GpoSolver found no solution without them, per the ICRA paper); they do
not change the minimum when the minimiser lies inside them.

Each residual is linear in ``z = (m(q_X), m(q_Z), t_X, t_Z, 1)`` (27 entries, ``m`` the 10
quadratic monomials of a quaternion): ``vec(R_A R_X − R_Z R_B)`` and ``R_A t_X + t_A −
R_Z t_B − t_Z``, the translation rows times the weight ``w`` (1/length unit; ``w = 1`` with
metres is the plain Frobenius cost). So ``f = zᵀ Q z``, a quartic (206 monomials on general
data; the ICRA paper counts 209). No
monomial couples ``q_X`` with a translation, so the correlation graph has the two cliques
``{q_X, q_Z}`` (8 variables) and ``{q_Z, t_X, t_Z}`` (10): the correlative-sparse relaxation
(:mod:`jaxcal.polyopt.sparsity`) of order 2 has 45×45 and 66×66 moment matrices instead of
one 120×120.

:func:`jaxcal.handeye.polynomial.axzb_reduced` eliminates the translations instead (an 8-variable
quartic); on the same data, with the balls containing the minimiser, both have the same
minimum.

**The hemisphere constraints through the sign symmetries.** The hemisphere constraints break
the sign symmetries the relaxation would otherwise use: their relaxation has one 65×65 and one
43×43 block where the symmetric one has 37 and 28 (Clarabel's KKT holds a dense block per PSD
cone, of its svec length squared; ``docs/polyopt.md``, "Sparsity", has the times). But they
change neither the minimum nor the minimisers (up to sign), so :func:`solve_axzb_full` with
``hemisphere=True`` solves the sign-symmetric relaxation and returns the hemisphere
representative of its minimiser (``hemisphere_relaxation="symmetric"``, the default; the
relaxation with the constraints is ``"direct"``). Why that is exact: let ``K`` be the feasible
set without the hemisphere constraints, ``H = {q_X,w ≥ 0, q_Z,w ≥ 0}``, and ``G = {±1}²`` act by
``(q_X, t_X, q_Z, t_Z) ↦ (s q_X, t_X, r q_Z, t_Z)``. ``f`` and ``K`` are ``G``-invariant
(``R(−q) = R(q)``: every monomial of ``f`` is even in ``q_X`` and in ``q_Z``; the constraints
hold ``‖q‖²`` and ``‖t‖²`` only). Every orbit meets ``K ∩ H`` (take ``s`` the sign of
``q_X,w``, ``r`` that of ``q_Z,w``, +1 for 0): ``K ∩ H`` contains a fundamental domain of
``G`` on ``K``, so ``min_{K∩H} f = min_K f`` and the minimisers in ``K ∩ H`` are the
representatives of those in ``K``. Hence

1. a lower bound on ``min_K f`` is one on ``min_{K∩H} f``: the verified bound of the symmetric
   relaxation is a rigorous bound for the hemisphere program (its SOS certificate
   ``f − L = σ_0 + Σ σ_i g_i + Σ λ_j h_j`` is one for the hemisphere program too, with zero
   multipliers on ``q_w ≥ 0``);
2. the order-δ relaxation of the hemisphere program has more constraints, so its value lies
   between the symmetric relaxation's and the minimum (the symmetric relaxation's value is
   that of the same relaxation without the reduction: averaging a moment vector over ``G``
   keeps it feasible and its value, Riener et al. 2013); when the symmetric bound is
   attained (``bound_attained``) the two relaxations, the two programs and the bound share
   one value;
3. the representative ``x̂ ∈ K ∩ H`` of a point ``x`` has ``f(x̂) = f(x)`` bit for bit (each
   monomial is even in each quaternion) and satisfies the same constraints; it attains the
   bound when ``x`` does.

The certificate of that route is :attr:`jaxcal.polyopt.PolyoptResult.orbit_certified` (the
symmetric relaxation cannot be flat at order 2: the four atoms ``(±q_X, ±q_Z)`` span a rank-3
``M_1``): the point attains the verified bound and every symmetry block of the two clique
moment matrices has rank one, i.e. the moments are those of the orbit of one point, whose
hemisphere representative is then the hemisphere program's minimiser (unique unless a
``q_w`` vanishes).

C. Riener, T. Theobald, L. J. Andrén, J. B. Lasserre, "Exploiting symmetries in
SDP-relaxations for polynomial optimization", Math. Oper. Res. 38 (2013).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from jaxcal import polyopt
from jaxcal._errors import InputError
from jaxcal.handeye import polynomial as hp

__all__ = ["AXZBProblem", "AXZBSolution", "axzb_problem", "axzb_transforms", "solve_axzb_full"]

NVARS = 14
ROUNDOFF = 1e-13  # coefficients below this (relative to the largest) are cancellation residue
_QX, _TX, _QZ, _TZ = slice(0, 4), slice(4, 7), slice(7, 11), slice(11, 14)


@dataclass(frozen=True)
class AXZBProblem:
    """The 14-variable robot-world program (module docstring).

    Attributes:
      objective: the quartic ``f`` (:class:`jaxcal.polyopt.Polynomial`, 14 variables).
      equalities: ``‖q_X‖² − 1``, ``‖q_Z‖² − 1``.
      inequalities: ``s_X − ‖t_X‖²``, ``s_Z − ‖t_Z‖²`` (then ``q_X,w``, ``q_Z,w`` with
        ``hemisphere``).
      Q: (27, 27) PSD Gram matrix of ``f = zᵀ Q z``.
      radius_x, radius_z: ball radii (length unit of the data).
      scale: ``objective = f / scale`` (``scale`` = largest |coefficient| of ``f``): the
        relaxation's solver accuracy is relative to the objective's coefficients, and a cost
        of O(1) coefficients keeps Clarabel from stalling at reduced accuracy.
    """

    objective: polyopt.Polynomial
    equalities: tuple[polyopt.Polynomial, ...]
    inequalities: tuple[polyopt.Polynomial, ...]
    Q: np.ndarray
    radius_x: float
    radius_z: float
    scale: float = 1.0

    def kwargs(self) -> dict[str, Any]:
        """``objective``, ``inequalities``, ``equalities`` for :func:`jaxcal.polyopt.solve`."""
        return dict(objective=self.objective, inequalities=list(self.inequalities),
                    equalities=list(self.equalities))


def _z_exponents() -> np.ndarray:
    """Exponents (27, 14) of the entries of z = (m(q_X), m(q_Z), t_X, t_Z, 1)."""
    rows = []
    for off in (0, 7):
        for a, b in hp.MONOMIALS:
            e = np.zeros(NVARS, np.int64)
            e[off + a] += 1
            e[off + b] += 1
            rows.append(e)
    for k in list(range(4, 7)) + list(range(11, 14)):
        e = np.zeros(NVARS, np.int64)
        e[k] = 1
        rows.append(e)
    rows.append(np.zeros(NVARS, np.int64))
    return np.array(rows)


def _residual_matrices(A: np.ndarray, B: np.ndarray, w: float) -> np.ndarray:
    """G (n, 12, 27): stacked rotation (9) and weighted translation (3) residuals, G_i z."""
    M = hp._rotation_monomial_matrix()  # vec R(q) = M m(q), row-major vec
    n = A.shape[0]
    R_A, t_A = A[:, :3, :3], A[:, :3, 3]
    R_B, t_B = B[:, :3, :3], B[:, :3, 3]
    eye = np.eye(3)
    G = np.zeros((n, 12, 27))
    # vec(R_A R_X) = (R_A ⊗ I) vec R_X ; vec(R_Z R_B) = (I ⊗ R_Bᵀ) vec R_Z
    G[:, :9, :10] = np.einsum("nij,ab->niajb", R_A, eye).reshape(n, 9, 9) @ M
    G[:, :9, 10:20] = -np.einsum("ij,nba->niajb", eye, R_B).reshape(n, 9, 9) @ M
    # R_A t_X + t_A − R_Z t_B − t_Z ; R_Z t_B = (I ⊗ t_Bᵀ) vec R_Z
    G[:, 9:, 20:23] = w * R_A
    G[:, 9:, 23:26] = -w * eye
    G[:, 9:, 26] = w * t_A
    G[:, 9:, 10:20] = -w * np.einsum("ij,nb->nijb", eye, t_B).reshape(n, 3, 9) @ M
    return G


def axzb_problem(A: Any, B: Any, radius_x: float | None = None, radius_z: float | None = None,
                 translation_weight: float = 1.0, hemisphere: bool = False) -> AXZBProblem:
    """The 14-variable ``A'_i X = Z B'_i`` program from the poses (module docstring).

    Args:
      A, B: ``(n, 4, 4)`` poses ``A'_i``, ``B'_i`` (e.g. ``poses.robot_world_sides``), n ≥ 3.
      radius_x, radius_z: radii of the balls on ``t_X`` and ``t_Z`` (length unit of the data);
        None for ``2·max_i(|t_A_i| + |t_B_i|)``, a generous bound for robot-world set-ups
        (``t_Z = R_A t_X + t_A − R_Z t_B``); pass physical bounds when known.
      translation_weight: ``w`` (1/length unit).
      hemisphere: add ``q_X,w ≥ 0``, ``q_Z,w ≥ 0`` (the ICRA paper's way to remove the sign
        pairs; it also removes the sign symmetries the relaxation would use).

    Raises:
      jaxcal.InputError: bad shapes, non-finite values, non-positive radii or weight.
    """
    A = np.asarray(A, np.float64)
    B = np.asarray(B, np.float64)
    if A.ndim != 3 or A.shape[1:] != (4, 4) or B.shape != A.shape or A.shape[0] < 3:
        raise InputError(f"A, B: expected two (n, 4, 4) pose stacks with n ≥ 3, got "
                         f"{A.shape} and {B.shape}")
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise InputError("A, B: expected finite poses")
    w = float(translation_weight)
    if not w > 0:
        raise InputError(f"translation_weight: expected a positive number, got {w}")
    reach = 2.0 * float(np.max(np.linalg.norm(A[:, :3, 3], axis=1)
                               + np.linalg.norm(B[:, :3, 3], axis=1)))
    rx = reach if radius_x is None else float(radius_x)
    rz = reach if radius_z is None else float(radius_z)
    if not (rx > 0 and rz > 0):
        raise InputError(f"radius_x, radius_z: expected positive radii, got {rx}, {rz}")
    G = _residual_matrices(A, B, w)
    Q = np.einsum("nki,nkj->ij", G, G)
    Q = 0.5 * (Q + Q.T)
    Ez = _z_exponents()
    exps = (Ez[:, None, :] + Ez[None, :, :]).reshape(-1, NVARS)
    f = polyopt.Polynomial(exps, Q.reshape(-1), NVARS)
    coef = np.asarray(f.coefficients)
    scale = float(np.max(np.abs(coef))) or 1.0
    # terms that cancel exactly (e.g. ‖R_A R(q)‖²_F = 3‖q‖⁴ for any R_A) leave round-off
    keep = np.abs(coef) > ROUNDOFF * scale
    f = polyopt.Polynomial(f.exponents[keep], coef[keep] / scale, NVARS)
    x = polyopt.variables(NVARS)

    def sq(sl: slice) -> polyopt.Polynomial:
        return sum((x[k] * x[k] for k in range(sl.start, sl.stop)),
                   polyopt.Polynomial.constant(0.0, NVARS))

    eqs = (sq(_QX) - 1.0, sq(_QZ) - 1.0)
    ineqs = [rx**2 - sq(_TX), rz**2 - sq(_TZ)]
    if hemisphere:
        ineqs += [x[0] + 0.0, x[7] + 0.0]
    return AXZBProblem(f, eqs, tuple(ineqs), Q, rx, rz, scale)


def axzb_transforms(x: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(X, Z)`` (4×4 each) from a point ``x = (q_X, t_X, q_Z, t_Z)`` (quaternions
    normalised, sign fixed to ``w ≥ 0``)."""
    x = np.asarray(x, np.float64).reshape(NVARS)
    M = hp._rotation_monomial_matrix()
    out = []
    for qs, ts in ((_QX, _TX), (_QZ, _TZ)):
        q = x[qs] / np.linalg.norm(x[qs])
        q = q if q[0] >= 0 else -q
        m = np.array([q[a] * q[b] for a, b in hp.MONOMIALS])
        T = np.eye(4)
        T[:3, :3] = (M @ m).reshape(3, 3)
        T[:3, 3] = x[ts]
        out.append(T)
    return out[0], out[1]


@dataclass(frozen=True)
class AXZBSolution:
    """Outcome of :func:`solve_axzb_full` (costs in the data's units, ``f`` unscaled).

    Attributes:
      X, Z: ``(4, 4)`` from the certified minimiser, else from the best feasible point read
        from the moments (None when there is none).
      x: ``(14,)`` that point ``(q_X, t_X, q_Z, t_Z)``, or None.
      cost: ``f(x)``; bound: the relaxation's lower bound on ``f`` (``result.bound · scale``);
        bound_solver: Clarabel's bound (``result.bound_solver · scale``).
      certified: flat extension and extraction (``result.certified``; with term sparsity the
        attained verified bound, ``result.certificate``) or, for the hemisphere
        program solved through the sign symmetries, ``result.orbit_certified`` (module
        docstring); bound_attained: the point attains the bound (``result.bound_attained``):
        either proves ``x`` a global minimiser.
      result: the :class:`jaxcal.polyopt.PolyoptResult` of ``f / scale`` (of the program
        without the hemisphere constraints when ``relaxation`` is "symmetric"; its points are
        not moved to the hemisphere).
      problem: the :class:`AXZBProblem` (with the hemisphere constraints when asked for).
      relaxation: "direct" (the relaxation of ``problem``) or "symmetric" (the hemisphere
        program through the sign-symmetric relaxation).
    """

    X: np.ndarray | None
    Z: np.ndarray | None
    x: np.ndarray | None
    cost: float
    bound: float
    bound_solver: float
    certified: bool
    bound_attained: bool
    result: polyopt.PolyoptResult
    problem: AXZBProblem
    relaxation: str = "direct"


# Clarabel's dynamic regularisation stalls these relaxations at reduced accuracy
# (AlmostSolved, the bound a few per cent of the minimum off); without it they solve.
DEFAULT_SOLVER_OPTIONS = {"dynamic_regularization_enable": False}
HEMISPHERE_RELAXATIONS = ("symmetric", "direct")


def hemisphere_representative(x: Any) -> np.ndarray:
    """The point of the sign orbit ``(±q_X, t_X, ±q_Z, t_Z)`` of ``x`` (14,) with
    ``q_X,w ≥ 0`` and ``q_Z,w ≥ 0`` (a quaternion with ``w = 0`` is kept)."""
    x = np.array(x, np.float64).reshape(NVARS)
    for qs in (_QX, _QZ):
        if x[qs.start] < 0:
            x[qs] = -x[qs]
    return x


def solve_axzb_full(A: Any, B: Any, radius_x: float | None = None,
                    radius_z: float | None = None, translation_weight: float = 1.0,
                    hemisphere: bool = False, order: int = 2, sparsity: str = "auto",
                    options: polyopt.SolveOptions | None = None,
                    hemisphere_relaxation: str = "symmetric") -> AXZBSolution:
    """Solve the 14-variable program by the moment relaxation (:func:`jaxcal.polyopt.solve`).

    Args:
      A, B, radius_x, radius_z, translation_weight, hemisphere: as :func:`axzb_problem`.
      order: relaxation order δ.
      sparsity: as :func:`jaxcal.polyopt.solve` ("auto" takes the two correlative cliques).
      options: :class:`jaxcal.polyopt.SolveOptions`; None for the defaults with
        ``DEFAULT_SOLVER_OPTIONS``.
      hemisphere_relaxation: with ``hemisphere``, "symmetric" solves the sign-symmetric
        relaxation and moves its point to the hemisphere (same minimum and minimiser, a
        rigorous bound for the hemisphere program: module docstring), "direct" the
        relaxation with the hemisphere constraints (no symmetry: larger PSD blocks).

    Raises:
      jaxcal.InputError: as :func:`axzb_problem`, or an unknown ``hemisphere_relaxation``.
    """
    if hemisphere_relaxation not in HEMISPHERE_RELAXATIONS:
        raise InputError(f"hemisphere_relaxation: expected one of "
                         f"{', '.join(map(repr, HEMISPHERE_RELAXATIONS))}, got "
                         f"{hemisphere_relaxation!r}")
    prob = axzb_problem(A, B, radius_x, radius_z, translation_weight, hemisphere)
    if options is None:
        options = polyopt.SolveOptions(solver_options=dict(DEFAULT_SOLVER_OPTIONS))
    symmetric = hemisphere and hemisphere_relaxation == "symmetric"
    # the program without q_w ≥ 0 (the two ball constraints come first): same objective
    solved = dataclasses.replace(prob, inequalities=prob.inequalities[:2]) if symmetric else prob
    res = polyopt.solve(**solved.kwargs(), order=order, sparsity=sparsity, options=options)
    pt = res.minimizers[0] if res.certified else res.best_point
    X = Z = None
    cost = np.nan
    certified = bool(res.certified)
    if pt is not None:
        if symmetric:
            pt = hemisphere_representative(pt)
            feasible = polyopt.make_problem(**prob.kwargs()).violation(pt) \
                <= options.feasibility_tol
            certified = bool((res.certified or res.orbit_certified) and feasible)
        X, Z = axzb_transforms(pt)
        cost = float(prob.objective.evaluate(np.asarray(pt))) * prob.scale
    return AXZBSolution(X, Z, None if pt is None else np.asarray(pt), cost,
                        float(res.bound) * prob.scale,
                        float(getattr(res, "bound_solver", res.bound)) * prob.scale,
                        certified, bool(res.bound_attained), res, prob,
                        "symmetric" if symmetric else "direct")
