"""Polynomials: arithmetic, evaluation, gradient, degree, traced coefficients, bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal import polyopt as po

EVAL_RTOL = 1e-12
FD_STEP = 1e-6
FD_RTOL = 1e-6


def _reference(x):
    # p(x, y, z) = 3x²y − 2yz³ + 0.5, written out by hand
    return 3 * x[..., 0] ** 2 * x[..., 1] - 2 * x[..., 1] * x[..., 2] ** 3 + 0.5


def _poly():
    return po.Polynomial.from_dict({(2, 1, 0): 3.0, (0, 1, 3): -2.0, (0, 0, 0): 0.5})


def test_dict_and_builder_agree_and_evaluate():
    x, y, z = po.variables(3)
    built = 3 * x**2 * y - 2 * y * z**3 + 0.5
    p = _poly()
    assert built.to_dict() == p.to_dict()
    assert p.degree == 4 and p.nvars == 3 and p.nterms == 3
    pts = np.random.default_rng(0).normal(size=(5, 7, 3))
    np.testing.assert_allclose(p(pts), _reference(pts), rtol=EVAL_RTOL)
    np.testing.assert_allclose(built.evaluate(pts[0, 0]), _reference(pts[0, 0]), rtol=EVAL_RTOL)


def test_arithmetic_identities():
    x, y = po.variables(2)
    p = (x + y) ** 3
    assert p.to_dict() == {(3, 0): 1.0, (2, 1): 3.0, (1, 2): 3.0, (0, 3): 1.0}
    assert (p - p).nterms == 0 and (p - p).degree == 0
    q = (x - 2.0) * (y + 1) / 2
    pts = np.random.default_rng(1).normal(size=(10, 2))
    np.testing.assert_allclose(q(pts), (pts[:, 0] - 2) * (pts[:, 1] + 1) / 2, rtol=EVAL_RTOL)
    np.testing.assert_allclose((1 - x)(pts), 1 - pts[:, 0], rtol=EVAL_RTOL)
    np.testing.assert_allclose((np.float64(2.0) * x)(pts), 2 * pts[:, 0], rtol=EVAL_RTOL)


def test_gradient_matches_finite_differences():
    p = _poly()
    x0 = np.array([0.3, -1.2, 0.7])
    fd = np.array([(p(x0 + FD_STEP * e) - p(x0 - FD_STEP * e)) / (2 * FD_STEP)
                   for e in np.eye(3)])
    np.testing.assert_allclose(p.gradient(x0), fd, rtol=FD_RTOL)
    assert p.derivative(2).to_dict() == {(0, 1, 2): -6.0}


def test_traced_coefficients_keep_support_and_jit():
    x, y = po.variables(2)

    def value(a, pt):
        p = a[0] * x**2 + a[1] * x * y + (a[0] - a[0]) * y  # a traced zero stays in the support
        assert p.is_traced and p.nterms == 3
        return p.evaluate(pt)

    a = jnp.array([2.0, -1.0])
    pt = jnp.array([0.5, 3.0])
    got = jax.jit(value)(a, pt)
    np.testing.assert_allclose(float(got), 2 * 0.25 - 1.5, rtol=EVAL_RTOL)


@pytest.mark.parametrize("terms,match", [
    ({(1, 0): 1.0, (0, 0, 1): 2.0}, "same length"),
    ({(1, -1): 1.0}, "non-negative"),
    ({(1.5, 0): 1.0}, "non-negative integers"),
])
def test_bad_dicts(terms, match):
    with pytest.raises(jaxcal.InputError, match=match):
        po.Polynomial.from_dict(terms)


def test_out_of_range_variables_and_mismatch():
    with pytest.raises(jaxcal.InputError, match="out of range"):
        po.Polynomial.from_dict({(0, 0, 1): 1.0}, nvars=2)
    x, _ = po.variables(2)
    (z,) = po.variables(1)
    with pytest.raises(jaxcal.InputError, match="cannot be combined"):
        _ = x + z
    with pytest.raises(jaxcal.InputError, match="finite"):
        po.Polynomial.from_dict({(1, 0): np.nan})


def test_polynomial_matrix_checks_symmetry_and_shape():
    x, y = po.variables(2)
    G = po.PolynomialMatrix([[1 - x**2, x * y], [x * y, 1 - y**2]])
    np.testing.assert_allclose(G.evaluate(np.array([0.5, 0.2])),
                               [[0.75, 0.1], [0.1, 0.96]], rtol=EVAL_RTOL)
    assert G.degree == 2 and G.size == 2
    with pytest.raises(jaxcal.InputError, match="symmetric"):
        po.PolynomialMatrix([[1 - x**2, x], [y, 1.0]])
    with pytest.raises(jaxcal.InputError, match="square"):
        po.PolynomialMatrix([[x, y]])
