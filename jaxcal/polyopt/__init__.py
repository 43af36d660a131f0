"""Global polynomial optimisation by moment (Lasserre) relaxations, with a certificate.

``solve(objective, inequalities, equalities, matrix_inequalities, order)`` builds the order-δ
moment relaxation (scalar and matrix inequalities, equalities), solves it with Clarabel,
tests flat extension on the moment matrices, extracts and polishes the global minimisers and
says whether the bound is certified. :class:`ParametricProblem` analyses a problem whose
coefficients are a function of data once and then solves each data instance by a jitted
coefficient fill. See ``docs/polyopt.md``.
"""

from jaxcal.polyopt.certificate import RankTest
from jaxcal.polyopt.parametric import ParametricProblem
from jaxcal.polyopt.polynomial import Polynomial, PolynomialMatrix, as_polynomial, variables
from jaxcal.polyopt.problem import Problem, make_problem
from jaxcal.polyopt.relaxation import MomentRelaxation, RelaxationSize
from jaxcal.polyopt.solve import PolyoptResult, SolveOptions, solve

__all__ = [
    "MomentRelaxation",
    "ParametricProblem",
    "Polynomial",
    "PolynomialMatrix",
    "PolyoptResult",
    "Problem",
    "RankTest",
    "RelaxationSize",
    "SolveOptions",
    "as_polynomial",
    "make_problem",
    "solve",
    "variables",
]
