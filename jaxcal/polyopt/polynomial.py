"""Sparse multivariate polynomials and polynomial matrices.

A :class:`Polynomial` in ``n`` variables is a support (an integer array of exponents, one row
per monomial ``x^α = x_1^α_1 ⋯ x_n^α_n``) and a coefficient vector. The lowest common form is a
mapping ``{exponent tuple: coefficient}``, e.g. ``{(2, 0): 1.0, (0, 2): 1.0}`` for x² + y²;
:func:`variables` gives the builder form (``x, y = variables(2); x**2 + y**2``).

Coefficients are either a NumPy array (exact zeros are dropped) or a JAX array (then the
support is structural and never pruned, so the same support comes out of every trace: this is
what :class:`jaxcal.polyopt.ParametricProblem` relies on). Exponents are always NumPy, i.e.
static.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from numbers import Number
from typing import Any

import numpy as np

from jaxcal._errors import InputError

__all__ = ["Polynomial", "PolynomialMatrix", "as_polynomial", "variables"]


def _is_jax(a: Any) -> bool:
    return type(a).__module__.startswith("jax")


def _xp(*arrays: Any):
    if any(_is_jax(a) for a in arrays):
        import jax.numpy as jnp

        return jnp
    return np


def _combine(exps: np.ndarray, coefs: Any) -> tuple[np.ndarray, Any]:
    """Sum the coefficients of equal exponent rows; rows come out sorted lexicographically."""
    if exps.shape[0] == 0:
        return exps, coefs
    uniq, inv = np.unique(exps, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    if _is_jax(coefs):
        if np.array_equal(inv, np.arange(inv.size)):  # distinct rows, already sorted
            return uniq, coefs
        return uniq, _xp(coefs).zeros(uniq.shape[0], dtype=coefs.dtype).at[inv].add(coefs)
    out = np.zeros(uniq.shape[0], dtype=np.float64)
    np.add.at(out, inv, coefs)
    keep = out != 0.0
    return uniq[keep], out[keep]


class Polynomial:
    """A real polynomial ``p(x) = Σ_k c_k x^{α_k}`` in ``nvars`` variables.

    Attributes:
      exponents: (K, nvars) int64 array, distinct rows (the support), sorted lexicographically.
      coefficients: (K,) float64 NumPy or JAX array.
      nvars: number of variables.

    Supports ``+ - *`` with polynomials and scalars (NumPy or JAX scalars), ``**`` with a
    non-negative integer, evaluation ``p(x)`` on ``(..., nvars)`` arrays, :meth:`gradient`,
    :meth:`derivative`, :attr:`degree`.
    """

    __slots__ = ("exponents", "coefficients", "nvars")
    __array_ufunc__ = None  # make NumPy scalars defer to our reflected operators

    def __init__(self, exponents: Any, coefficients: Any, nvars: int | None = None):
        exps = np.asarray(exponents)
        if exps.ndim == 1 and exps.size == 0:
            exps = exps.reshape(0, 0 if nvars is None else nvars)
        if exps.ndim != 2:
            raise InputError(
                f"exponents: expected a (K, nvars) integer array, got shape {exps.shape}"
            )
        if nvars is None:
            nvars = exps.shape[1]
        if exps.shape[1] != nvars:
            raise InputError(
                f"exponents: expected {nvars} columns (one per variable), got {exps.shape[1]}"
            )
        if nvars < 1:
            raise InputError("nvars: a polynomial needs at least one variable, got 0")
        if exps.size and (exps.dtype.kind not in "iu" and not np.all(np.mod(exps, 1) == 0)):
            raise InputError("exponents: expected non-negative integers, got non-integer values")
        exps = exps.astype(np.int64)
        if exps.size and exps.min() < 0:
            raise InputError(f"exponents: expected non-negative integers, got {exps.min()}")
        coefs = _xp(coefficients).asarray(coefficients, dtype=np.float64).reshape(-1)
        if not _is_jax(coefs) and not np.all(np.isfinite(coefs)):
            raise InputError("coefficients: expected finite numbers, got inf or nan")
        if coefs.shape[0] != exps.shape[0]:
            raise InputError(
                f"coefficients: expected {exps.shape[0]} values (one per exponent row), "
                f"got {coefs.shape[0]}"
            )
        self.exponents, self.coefficients = _combine(exps, coefs)
        self.nvars = int(nvars)

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_dict(cls, terms: Mapping[Sequence[int], Any], nvars: int | None = None) -> Polynomial:
        """Build from ``{exponent tuple: coefficient}``; ``nvars`` defaults to the tuple length."""
        if not isinstance(terms, Mapping):
            raise InputError(f"terms: expected a mapping {{exponent tuple: coefficient}}, "
                             f"got {type(terms).__name__}")
        keys = [tuple(k) if isinstance(k, Iterable) else (k,) for k in terms]
        lengths = {len(k) for k in keys}
        if nvars is None:
            if len(lengths) != 1:
                raise InputError(
                    "terms: all exponent tuples must have the same length (the number of "
                    f"variables), got lengths {sorted(lengths)}"
                )
            nvars = lengths.pop()
        elif lengths and lengths != {nvars}:
            bad = next(k for k in keys if len(k) != nvars)
            raise InputError(
                f"terms: exponent tuple {bad} names variables out of range for nvars={nvars}"
            )
        for k in keys:
            if any((not isinstance(e, (int, np.integer))) or e < 0 for e in k):
                raise InputError(f"terms: exponent tuple {k} must hold non-negative integers")
        vals = list(terms.values())
        if any(_is_jax(v) for v in vals):
            xp = _xp(*vals)
            coefs = xp.stack([xp.asarray(v, dtype=np.float64).reshape(()) for v in vals])
        else:
            coefs = np.array([float(v) for v in vals], dtype=np.float64)
        exps = np.array(keys, dtype=np.int64).reshape(len(keys), nvars)
        return cls(exps, coefs, nvars)

    @classmethod
    def constant(cls, value: Any, nvars: int) -> Polynomial:
        """The constant polynomial ``value`` in ``nvars`` variables."""
        c = _xp(value).reshape(value, (1,)) if _is_jax(value) else np.array([float(value)])
        return cls(np.zeros((1, nvars), np.int64), c, nvars)

    def to_dict(self) -> dict[tuple[int, ...], float]:
        """``{exponent tuple: coefficient}`` (coefficients as Python floats)."""
        c = np.asarray(self.coefficients)
        return {tuple(int(v) for v in e): float(ci)
                for e, ci in zip(self.exponents, c, strict=True)}

    # ----------------------------------------------------------------- properties
    @property
    def degree(self) -> int:
        """Total degree (0 for constants and for the zero polynomial)."""
        return int(self.exponents.sum(axis=1).max()) if self.exponents.shape[0] else 0

    @property
    def nterms(self) -> int:
        return int(self.exponents.shape[0])

    @property
    def is_traced(self) -> bool:
        """Whether the coefficients are a JAX array."""
        return _is_jax(self.coefficients)

    # ----------------------------------------------------------------- arithmetic
    def _coerce(self, other: Any) -> Polynomial | None:
        if isinstance(other, Polynomial):
            if other.nvars != self.nvars:
                raise InputError(
                    f"polynomials in {self.nvars} and {other.nvars} variables cannot be combined"
                )
            return other
        if isinstance(other, Number) or (hasattr(other, "shape") and other.shape == ()):
            return Polynomial.constant(other, self.nvars)
        return None

    def __add__(self, other: Any) -> Polynomial:
        o = self._coerce(other)
        if o is None:
            return NotImplemented
        xp = _xp(self.coefficients, o.coefficients)
        return Polynomial(
            np.concatenate([self.exponents, o.exponents]),
            xp.concatenate([xp.asarray(self.coefficients), xp.asarray(o.coefficients)]),
            self.nvars,
        )

    __radd__ = __add__

    def __neg__(self) -> Polynomial:
        return Polynomial(self.exponents, -self.coefficients, self.nvars)

    def __pos__(self) -> Polynomial:
        return self

    def __sub__(self, other: Any) -> Polynomial:
        o = self._coerce(other)
        return NotImplemented if o is None else self + (-o)

    def __rsub__(self, other: Any) -> Polynomial:
        o = self._coerce(other)
        return NotImplemented if o is None else o + (-self)

    def __mul__(self, other: Any) -> Polynomial:
        o = self._coerce(other)
        if o is None:
            return NotImplemented
        exps = (self.exponents[:, None, :] + o.exponents[None, :, :]).reshape(-1, self.nvars)
        xp = _xp(self.coefficients, o.coefficients)
        coefs = (xp.asarray(self.coefficients)[:, None] * xp.asarray(o.coefficients)[None, :])
        return Polynomial(exps, coefs.reshape(-1), self.nvars)

    __rmul__ = __mul__

    def __truediv__(self, other: Any) -> Polynomial:
        if isinstance(other, Polynomial):
            return NotImplemented
        return self * (1.0 / other)

    def __pow__(self, k: int) -> Polynomial:
        if not isinstance(k, (int, np.integer)) or k < 0:
            return NotImplemented
        result = Polynomial.constant(1.0, self.nvars)
        base = self
        while k:
            if k & 1:
                result = result * base
            k >>= 1
            if k:
                base = base * base
        return result

    # ----------------------------------------------------------------- calculus
    def __call__(self, x: Any) -> Any:
        return self.evaluate(x)

    def evaluate(self, x: Any) -> Any:
        """Value at ``x``: (..., nvars) → (...). NumPy in, NumPy out; JAX in, JAX out."""
        xp = _xp(x, self.coefficients)
        x = xp.asarray(x, dtype=np.float64)
        if x.shape[-1:] != (self.nvars,):
            raise InputError(f"x: expected shape (..., {self.nvars}), got {tuple(x.shape)}")
        if self.exponents.shape[0] == 0:
            return xp.zeros(x.shape[:-1])
        lead = (1,) * (x.ndim - 1)
        exps = self.exponents.reshape(lead + self.exponents.shape)
        mono = xp.prod(x[..., None, :] ** exps, axis=-1)  # (..., K)
        return xp.sum(mono * xp.reshape(self.coefficients, lead + (-1,)), axis=-1)

    def derivative(self, i: int) -> Polynomial:
        """∂p/∂x_i as a polynomial."""
        if not 0 <= i < self.nvars:
            raise InputError(f"i: expected a variable index in [0, {self.nvars}), got {i}")
        a = self.exponents[:, i]
        keep = a > 0
        exps = self.exponents[keep].copy()
        exps[:, i] -= 1
        return Polynomial(exps, self.coefficients[keep] * a[keep], self.nvars)

    def gradient(self, x: Any) -> Any:
        """∇p(x): (..., nvars) → (..., nvars)."""
        xp = _xp(x, self.coefficients)
        return xp.stack([self.derivative(i).evaluate(x) for i in range(self.nvars)], axis=-1)

    def __repr__(self) -> str:
        if not self.nterms:
            return f"Polynomial(0, nvars={self.nvars})"
        if self.is_traced:
            return f"Polynomial(<{self.nterms} traced terms>, nvars={self.nvars})"
        parts = []
        for e, c in zip(self.exponents, self.coefficients, strict=False):
            mono = "*".join(
                f"x{i}" + (f"^{p}" if p > 1 else "") for i, p in enumerate(e) if p > 0
            )
            parts.append(f"{c:+.6g}" + (f"*{mono}" if mono else ""))
        return "Polynomial(" + " ".join(parts) + f", nvars={self.nvars})"


def variables(n: int) -> tuple[Polynomial, ...]:
    """The ``n`` coordinate polynomials ``x_0, …, x_{n-1}`` (builder form)."""
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"n: expected a positive number of variables, got {n!r}")
    eye = np.eye(n, dtype=np.int64)
    return tuple(Polynomial(eye[i : i + 1], np.ones(1), n) for i in range(n))


def as_polynomial(p: Any, nvars: int | None = None, name: str = "polynomial") -> Polynomial:
    """Coerce a :class:`Polynomial`, a ``{exponents: coefficient}`` mapping or a number.

    ``nvars`` (when given) must match; ``name`` is used in error messages.
    """
    if isinstance(p, Polynomial):
        if nvars is not None and p.nvars != nvars:
            raise InputError(
                f"{name}: expected a polynomial in {nvars} variables, got one in {p.nvars}"
            )
        return p
    if isinstance(p, Mapping):
        try:
            return Polynomial.from_dict(p, nvars)
        except InputError as err:
            raise InputError(f"{name}: {err}") from None
    if isinstance(p, Number) or (hasattr(p, "shape") and getattr(p, "shape", None) == ()):
        if nvars is None:
            raise InputError(f"{name}: a constant needs a known number of variables")
        return Polynomial.constant(p, nvars)
    raise InputError(
        f"{name}: expected a Polynomial or a mapping {{exponent tuple: coefficient}}, "
        f"got {type(p).__name__}"
    )


class PolynomialMatrix:
    """A symmetric m×m matrix of polynomials ``G(x)`` for constraints ``G(x) ⪰ 0``.

    Build from a square nested list whose entries are polynomials, mappings or numbers.
    Symmetry is checked: exactly for NumPy coefficients (up to ``1e-12`` relative), on the
    supports for traced ones.
    """

    __slots__ = ("entries", "nvars", "size")

    def __init__(self, entries: Sequence[Sequence[Any]], nvars: int | None = None,
                 name: str = "matrix"):
        if isinstance(entries, PolynomialMatrix):
            entries = entries.entries
        rows = [list(r) for r in entries] if isinstance(entries, Sequence) else None
        if not rows or any(len(r) != len(rows) for r in rows):
            shape = [len(r) for r in rows] if rows else "empty"
            raise InputError(f"{name}: expected a square nested list of polynomials, "
                             f"got row lengths {shape}")
        if nvars is None:
            nvars = next((e.nvars if isinstance(e, Polynomial) else len(next(iter(e)))
                          for r in rows for e in r
                          if isinstance(e, Polynomial) or (isinstance(e, Mapping) and e)), None)
        m = len(rows)
        polys = [[as_polynomial(rows[i][j], nvars, f"{name}[{i}][{j}]") for j in range(m)]
                 for i in range(m)]
        for i in range(m):
            for j in range(i + 1, m):
                if not _same_polynomial(polys[i][j], polys[j][i]):
                    raise InputError(
                        f"{name}: expected a symmetric matrix, entry [{i}][{j}] differs from "
                        f"[{j}][{i}]"
                    )
        self.entries = polys
        self.nvars = polys[0][0].nvars
        self.size = m

    @property
    def degree(self) -> int:
        return max(p.degree for r in self.entries for p in r)

    def __getitem__(self, ij: tuple[int, int]) -> Polynomial:
        i, j = ij
        return self.entries[i][j]

    def evaluate(self, x: Any) -> np.ndarray:
        """G(x): (..., nvars) → (..., m, m), NumPy."""
        x = np.asarray(x, dtype=np.float64)
        vals = [[np.asarray(p.evaluate(x)) for p in r] for r in self.entries]
        return np.stack([np.stack(r, axis=-1) for r in vals], axis=-2)


def _same_polynomial(p: Polynomial, q: Polynomial) -> bool:
    if p.exponents.shape != q.exponents.shape or not np.array_equal(p.exponents, q.exponents):
        # NumPy supports drop exact zeros, so differing supports mean different polynomials
        return False
    if p.is_traced or q.is_traced:
        return True
    scale = max(1.0, float(np.max(np.abs(p.coefficients), initial=0.0)))
    return bool(np.all(np.abs(p.coefficients - q.coefficients) <= 1e-12 * scale))
