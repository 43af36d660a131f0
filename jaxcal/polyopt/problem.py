"""A polynomial optimisation problem, validated and normalised.

    minimise p0(x)  s.t.  g_i(x) ≥ 0,  h_j(x) = 0,  G_k(x) ⪰ 0,   x ∈ ℝⁿ.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from jaxcal._errors import InputError
from jaxcal.polyopt.polynomial import Polynomial, PolynomialMatrix, _xp, as_polynomial
from jaxcal.polyopt.polynomial import variables as variables_like

__all__ = ["Problem", "make_problem"]


@dataclass(frozen=True)
class Problem:
    """Validated problem data; every polynomial has ``nvars`` variables.

    The *coefficient slots* are the concatenation, in this order, of the coefficients of the
    objective, each inequality, each equality and, for each matrix inequality, its upper
    triangle entries row by row (``[0][0], [0][1], …, [1][1], …``).
    """

    objective: Polynomial
    inequalities: tuple[Polynomial, ...]
    equalities: tuple[Polynomial, ...]
    matrix_inequalities: tuple[PolynomialMatrix, ...]
    nvars: int

    def polynomials(self) -> list[Polynomial]:
        """All polynomials in coefficient-slot order."""
        out = [self.objective, *self.inequalities, *self.equalities]
        for G in self.matrix_inequalities:
            out += [G.entries[a][b] for a in range(G.size) for b in range(a, G.size)]
        return out

    def supports(self) -> list[np.ndarray]:
        return [p.exponents for p in self.polynomials()]

    def coefficient_vector(self) -> Any:
        """Coefficients of :meth:`polynomials`, concatenated (NumPy, or JAX when traced)."""
        cs = [p.coefficients for p in self.polynomials()]
        xp = _xp(*cs)
        return xp.concatenate([xp.asarray(c, dtype=np.float64) for c in cs])

    def with_coefficients(self, c: np.ndarray) -> Problem:
        """The same supports with coefficients taken from the slot vector ``c`` (NumPy)."""
        c = np.asarray(c, np.float64)
        polys = self.polynomials()
        ends = np.cumsum([p.nterms for p in polys], dtype=np.int64)
        it = (Polynomial(p.exponents, c[e - p.nterms : e], self.nvars)
              for p, e in zip(polys, ends, strict=True))
        obj = next(it)
        ineq = tuple(next(it) for _ in self.inequalities)
        eq = tuple(next(it) for _ in self.equalities)
        mats = []
        for G in self.matrix_inequalities:
            m = G.size
            upper = {(a, b): next(it) for a in range(m) for b in range(a, m)}
            rows = [[upper[min(a, b), max(a, b)] for b in range(m)] for a in range(m)]
            mats.append(PolynomialMatrix(rows, self.nvars))
        return Problem(obj, ineq, eq, tuple(mats), self.nvars)

    @property
    def half_degrees(self) -> dict[str, list[int]]:
        """⌈deg/2⌉ of each constraint, by kind."""
        return {
            "inequalities": [-(-g.degree // 2) for g in self.inequalities],
            "equalities": [-(-h.degree // 2) for h in self.equalities],
            "matrix_inequalities": [-(-G.degree // 2) for G in self.matrix_inequalities],
        }

    @property
    def min_order(self) -> int:
        """The smallest valid relaxation order: max(1, ⌈deg p0/2⌉, ⌈deg of each constraint/2⌉)."""
        hd = self.half_degrees
        return max([1, -(-self.objective.degree // 2)] + [v for vs in hd.values() for v in vs])

    @property
    def constraint_half_degree(self) -> int:
        """d in the flat-extension test rank M_t = rank M_{t−d}: max(1, constraints' ⌈deg/2⌉)."""
        hd = self.half_degrees
        return max([1] + [v for vs in hd.values() for v in vs])

    # ---------------------------------------------------------------- scaling
    def variable_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds on each variable implied by single constraints, (lo, hi), ±inf if none.

        Recognised: ``a + b x_i ≥ 0`` (one variable, degree 1) and ``a − Σ b_i x_i² ≥ 0``
        with all ``b_i > 0`` (boxes ``r − x_i² ≥ 0`` and balls), and ``Σ b_i x_i² = a``.
        """
        n = self.nvars
        lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
        quad = [(g, False) for g in self.inequalities] + [(h, True) for h in self.equalities]
        for g, is_eq in quad:
            e, c = g.exponents, np.asarray(g.coefficients)
            deg = e.sum(axis=1)
            const = float(c[deg == 0].sum())
            if not is_eq and g.degree == 1 and np.count_nonzero(e.sum(axis=0)) == 1:
                i = int(np.nonzero(e.sum(axis=0))[0][0])
                b = float(c[deg == 1][0])
                if b > 0:
                    lo[i] = max(lo[i], -const / b)
                else:
                    hi[i] = min(hi[i], -const / b)
                continue
            sq = (deg == 2) & (e.max(axis=1) == 2)
            if g.degree == 2 and np.all(sq | (deg == 0)) and np.any(sq):
                b = c[sq] * (-1.0 if not is_eq else 1.0)
                a = const if not is_eq else -const
                if np.all(b > 0) and a >= 0:
                    idx = np.argmax(e[sq], axis=1)
                    r = np.sqrt(a / b)
                    hi[idx] = np.minimum(hi[idx], r)
                    lo[idx] = np.maximum(lo[idx], -r)
        return lo, hi

    def substitute(self, center: np.ndarray, halfwidth: np.ndarray) -> Problem:
        """The problem in u with x = center + halfwidth ∘ u (NumPy coefficients only)."""
        n = self.nvars
        center, halfwidth = np.asarray(center, float), np.asarray(halfwidth, float)
        u = variables_like(n)
        maxdeg = max(int(p.exponents.max(initial=0)) for p in self.polynomials())
        powers = []
        for i in range(n):
            xi = center[i] + halfwidth[i] * u[i]
            pw = [Polynomial.constant(1.0, n)]
            for _ in range(maxdeg):
                pw.append(pw[-1] * xi)
            powers.append(pw)

        def sub(p: Polynomial) -> Polynomial:
            out = Polynomial(np.zeros((0, n), np.int64), np.zeros(0), n)
            for e, c in zip(p.exponents, np.asarray(p.coefficients), strict=False):
                term = Polynomial.constant(float(c), n)
                for i in np.nonzero(e)[0]:
                    term = term * powers[i][e[i]]
                out = out + term
            return out

        mats = tuple(PolynomialMatrix([[sub(q) for q in row] for row in G.entries], n)
                     for G in self.matrix_inequalities)
        return Problem(sub(self.objective), tuple(sub(g) for g in self.inequalities),
                       tuple(sub(h) for h in self.equalities), mats, n)

    def normalised(self) -> Problem:
        """Each constraint divided by its largest |coefficient| (a matrix inequality by that of
        all its entries): same feasible set and minimisers (NumPy coefficients only)."""

        def size(p: Polynomial) -> float:  # largest |coefficient|; 1 for the zero polynomial
            return float(np.max(np.abs(np.asarray(p.coefficients)), initial=0.0)) or 1.0

        mats = []
        for G in self.matrix_inequalities:
            m = max(size(q) for row in G.entries for q in row)
            mats.append(PolynomialMatrix([[q * (1.0 / m) for q in row] for row in G.entries],
                                         self.nvars))
        return Problem(self.objective, tuple(g * (1.0 / size(g)) for g in self.inequalities),
                       tuple(h * (1.0 / size(h)) for h in self.equalities), tuple(mats),
                       self.nvars)

    # ---------------------------------------------------------------- feasibility
    def violation(self, x: np.ndarray) -> float:
        """Largest constraint violation at x (n,): max(−g, |h|, −λ_min(G), 0)."""
        x = np.asarray(x, np.float64)
        return max([0.0] + [-float(g.evaluate(x)) for g in self.inequalities]
                   + [abs(float(h.evaluate(x))) for h in self.equalities]
                   + [-float(np.linalg.eigvalsh(G.evaluate(x))[0])
                      for G in self.matrix_inequalities])


def _as_tuple(x: Any, name: str) -> tuple:
    if isinstance(x, (Polynomial, Mapping, PolynomialMatrix)):
        return (x,)
    if isinstance(x, (list, tuple)):
        return tuple(x)
    raise InputError(f"{name}: expected a sequence of polynomials, got {type(x).__name__}")


def make_problem(objective: Any, inequalities: Any = (), equalities: Any = (),
                 matrix_inequalities: Any = ()) -> Problem:
    """Validate and normalise; the number of variables comes from the objective.

    Polynomials may be :class:`Polynomial` or ``{exponent tuple: coefficient}`` mappings; a
    matrix inequality is a :class:`PolynomialMatrix` or a square symmetric nested list.
    Raises :class:`jaxcal.InputError` naming the offending argument.
    """
    if not isinstance(objective, Polynomial) and not (isinstance(objective, Mapping) and objective):
        raise InputError(
            "objective: expected a Polynomial or a non-empty mapping {exponent tuple: "
            f"coefficient}}, got {type(objective).__name__}"
        )
    obj = as_polynomial(objective, None, "objective")
    n = obj.nvars
    ineq = tuple(as_polynomial(g, n, f"inequalities[{i}]")
                 for i, g in enumerate(_as_tuple(inequalities, "inequalities")))
    eq = tuple(as_polynomial(h, n, f"equalities[{i}]")
               for i, h in enumerate(_as_tuple(equalities, "equalities")))
    mats_in = matrix_inequalities
    if isinstance(mats_in, PolynomialMatrix):
        mats_in = (mats_in,)
    elif isinstance(mats_in, (list, tuple)) and mats_in and isinstance(mats_in[0], (list, tuple)) \
            and mats_in[0] and not isinstance(mats_in[0][0], (list, tuple)):
        raise InputError(
            "matrix_inequalities: expected a sequence of matrices (nested lists); got a single "
            "nested list — wrap it: matrix_inequalities=[G]"
        )
    mats = tuple(PolynomialMatrix(G, n, f"matrix_inequalities[{k}]")
                 for k, G in enumerate(_as_tuple(mats_in, "matrix_inequalities")))
    return Problem(obj, ineq, eq, mats, n)
