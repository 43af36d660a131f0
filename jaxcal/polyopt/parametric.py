"""Parametric problems: analyse once, then solve each data instance by a coefficient fill.

GpoSolver's idea (Heller & Pajdla, "GpoSolver: a Matlab/C++ toolbox for global polynomial
optimization", Optim. Methods Softw. 31 (2016)): when the coefficients of a polynomial problem
are functions of data but its supports are not, the monomial bases and the sparsity pattern of
the SDP are computed once. Here the user's ``build(data)`` is traced by JAX once; the jitted
function ``data → (coefficients, A data, b, q)`` then fills Clarabel's arrays in the
precomputed CSC pattern (a gather and a segment sum), and Clarabel solves.

With ``sparsity`` the pattern is that of a sparse relaxation (:mod:`jaxcal.polyopt.sparsity`:
correlative cliques of Waki, Kim, Kojima & Muramatsu 2006, optionally term sparsity): the
cliques depend on the supports only (the correlation graph joins the variables of each
monomial and of each constraint), so they too are found once, and each instance fills the
same :class:`~jaxcal.polyopt.relaxation.MomentRelaxation` slots as the dense relaxation does.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np
import scipy.sparse as sp

from jaxcal import _conic
from jaxcal._errors import InputError
from jaxcal.polyopt.polynomial import Polynomial
from jaxcal.polyopt.problem import Problem, make_problem
from jaxcal.polyopt.relaxation import Conic, MomentRelaxation, RelaxationSize
from jaxcal.polyopt.solve import PolyoptResult, SolveOptions, finish
from jaxcal.polyopt.sparsity import build_relaxation, check_sparsity

__all__ = ["ParametricProblem"]


def _as_problem(out: Any) -> Problem:
    if isinstance(out, Problem):
        return out
    if isinstance(out, Polynomial):
        return make_problem(out)
    if isinstance(out, Mapping):
        return make_problem(**out)
    if isinstance(out, tuple):
        return make_problem(*out)
    raise InputError("build: expected it to return a Polynomial, a Problem, a mapping with keys "
                     "objective/inequalities/equalities/matrix_inequalities or a tuple of them, "
                     f"got {type(out).__name__}")


def _signature(problem: Problem) -> tuple:
    return tuple((p.exponents.shape, p.exponents.tobytes()) for p in problem.polynomials()) + (
        len(problem.inequalities), len(problem.equalities),
        tuple(G.size for G in problem.matrix_inequalities))


class ParametricProblem:
    """A polynomial problem whose coefficients are a JAX function of data.

    Args:
      build: ``build(data)`` returns the problem (a Polynomial objective, or a mapping / tuple
        of objective, inequalities, equalities, matrix_inequalities) built with the polynomial
        arithmetic from the (traced) data. Its supports must not depend on the data values
        (no Python branching on data; coefficients that happen to be zero are kept). Of a
        traced matrix inequality only the upper triangle is read.
      example_data: a data pytree of the shapes later instances will have.
      order: relaxation order (None: the smallest valid one).
      sign_symmetry, options: as in :func:`jaxcal.polyopt.solve`.
      sparsity: "none" (default: the dense relaxation), "correlative", "term", "auto" or a
        term-sparsity mapping, as in :func:`jaxcal.polyopt.solve`; the cliques (and term
        blocks) are computed once, from the supports.
      reuse_solver: keep one Clarabel solver and update its q, A, b for each instance (with
        presolve and chordal decomposition off) instead of creating a new one.
      host_fill: optional NumPy function ``data → coefficient slots`` returning exactly
        ``build(data)``'s coefficient vector (checked bit for bit on ``example_data``, so give
        an example with generic values). Instances are then filled on the host by
        :meth:`MomentRelaxation.assemble`, without a JAX dispatch (which costs more than the
        fill itself for small problems).

    Attributes:
      relaxation: the :class:`MomentRelaxation` (pattern; a
        :class:`~jaxcal.polyopt.sparsity.SparseMomentRelaxation` with ``sparsity``); size: its
        :class:`RelaxationSize`;
      analysis_time: seconds spent tracing and analysing.
    """

    def __init__(self, build: Callable[[Any], Any], example_data: Any, order: int | None = None,
                 *, sign_symmetry: Any = "auto", options: SolveOptions | None = None,
                 reuse_solver: bool = True, host_fill: Callable[[Any], Any] | None = None,
                 sparsity: Any = "none"):
        t0 = time.perf_counter()
        check_sparsity(sparsity)  # a bad option fails here, before tracing
        self._build = build
        self.options = options or SolveOptions()
        self.reuse_solver = reuse_solver
        state: dict[str, Any] = {}

        def analyse(data):
            prob = _as_problem(build(data))
            state["relax"] = build_relaxation(prob, order, sign_symmetry, sparsity)
            state["signature"] = _signature(prob)
            state["skeleton"] = prob.with_coefficients(
                np.ones(sum(p.nterms for p in prob.polynomials())))
            return prob.coefficient_vector()

        jax.eval_shape(analyse, example_data)
        self.relaxation: MomentRelaxation = state["relax"]
        self._skeleton: Problem = state["skeleton"]
        self._signature = state["signature"]
        relax = self.relaxation

        def fill(data):
            prob = _as_problem(build(data))
            if _signature(prob) != self._signature:
                raise InputError("build: the supports of the problem changed with the data "
                                 "(a parametric problem needs fixed supports)")
            c = prob.coefficient_vector()
            return (c,) + relax.assemble_jax(c)

        self._fill = jax.jit(fill)
        self._cones = relax.cones()
        self._settings = _conic.settings(self.options.solver_options,
                                         psd_sides=relax.size.psd_blocks, reusable=reuse_solver)
        self._solver = None
        self._host_fill = host_fill
        if host_fill is not None:
            ref = np.asarray(jax.block_until_ready(self._fill(example_data))[0])
            got = np.asarray(host_fill(example_data), np.float64)
            if got.shape != ref.shape or not np.array_equal(got, ref):
                raise InputError("host_fill: its coefficient slots differ from build's on "
                                 "example_data (it must return build(data)'s coefficient "
                                 "vector exactly)")
        self.analysis_time = time.perf_counter() - t0

    @property
    def size(self) -> RelaxationSize:
        return self.relaxation.size

    def coefficients(self, data: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                               float]:
        """(coefficient slots, A data (CSC order), b, q, offset) for one instance, NumPy."""
        if self._host_fill is not None:
            c, conic = self._instance(data)
            return c, conic.A.data, conic.b, conic.q, conic.offset
        c, a, b, q, off = jax.block_until_ready(self._fill(data))
        return (np.asarray(c), np.asarray(a), np.asarray(b), np.asarray(q), float(off))

    def _instance(self, data: Any) -> tuple[np.ndarray, Conic]:
        relax = self.relaxation
        if self._host_fill is not None:
            c = np.asarray(self._host_fill(data), np.float64)
            if c.shape != (relax.n_slots - 1,):
                raise InputError(f"host_fill: expected {relax.n_slots - 1} coefficient slots, "
                                 f"got shape {c.shape}")
        else:
            c, a, b, q, off = self.coefficients(data)
        if not (np.all(np.isfinite(c))):
            raise InputError("data: the problem's coefficients are not finite for this data")
        if self._host_fill is not None:
            conic = relax.assemble(c)
            conic.cones = self._cones
            return c, conic
        A = sp.csc_matrix((a, relax.a_indices, relax.a_indptr),
                          shape=(relax.n_rows, relax.free.size))
        return c, Conic(q, A, b, off, self._cones)

    def conic(self, data: Any) -> Conic:
        """The conic program of one instance (what :meth:`solve` hands to Clarabel).

        Equal to ``build_relaxation(problem, order, sign_symmetry, sparsity).assemble(c)``
        (``MomentRelaxation(problem, order, sign_symmetry)`` when dense) for the problem
        ``build(data)`` with its coefficient slots ``c`` (the first element of
        :meth:`coefficients`), without building that relaxation again.
        """
        return self._instance(data)[1]

    def solve(self, data: Any) -> PolyoptResult:
        """Fill the coefficients for ``data`` and solve; see :func:`jaxcal.polyopt.solve`.

        The result's ``build_time`` is the fill (coefficients and conic data), the stage that
        :func:`jaxcal.polyopt.solve`'s ``build_time`` spends building the relaxation.
        """
        t0 = time.perf_counter()
        c, conic = self._instance(data)
        fill_time = time.perf_counter() - t0  # like solve's build_time: before the solver
        if not self.reuse_solver:  # a solver of its own: the problem may be shared (cached)
            solver = _conic.make_solver(conic.q, conic.A, conic.b, self._cones, self._settings)
        elif self._solver is None:
            solver = self._solver = _conic.make_solver(conic.q, conic.A, conic.b, self._cones,
                                                       self._settings)
        else:
            solver = self._solver
            solver.update(q=conic.q, A=conic.A.data, b=conic.b)
        sol = _conic.run(solver)
        problem = self._skeleton.with_coefficients(c)
        # the exact coefficient slots: the bound is verified as solve verifies it
        return finish(problem, self.relaxation, conic, sol, self.options, fill_time,
                      coefficients=c)
