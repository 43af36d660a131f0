"""Constraint catalogue against direct numerical definitions (finite differences of L)."""

import numpy as np
import pytest
from numpy.polynomial import polynomial as npoly

from jaxcal.stability import (
    constraint_polynomial,
    radial_coefficients,
    radial_family,
    radial_polynomials,
)
from jaxcal.stability.constraints import affine_form, linearized_form
from jaxcal.stability.families import to_argument, variable_polynomials

FD_STEP = 1e-6
FD_TOL = 1e-7  # central differences of smooth rationals at step 1e-6


def _L(model, k, r, n=None, m=None):
    f, g = radial_polynomials(model, k, n, m)
    return npoly.polyval(r, f) / npoly.polyval(r, g), npoly.polyval(r, g)


@pytest.mark.parametrize(
    "model", ["rational-r", "rational-r2", "opencv8", "polynomial-r2", "fisheye"]
)
def test_catalogue_matches_derivatives(model):
    rng = np.random.default_rng(0)
    fam = radial_family(model)
    k = 0.1 * rng.normal(size=14 if model == "opencv8" else fam.n_radial)
    _, kr = radial_coefficients(model, k)
    F, G = variable_polynomials(fam, kr)
    r = np.linspace(0.05, 1.2, 37)
    t = r**fam.power
    L, g = _L(model, k, r)
    dL = (_L(model, k, r + FD_STEP)[0] - _L(model, k, r - FD_STEP)[0]) / (2 * FD_STEP)
    rp, rm = r + FD_STEP, r - FD_STEP
    drL = (rp * _L(model, k, rp)[0] - rm * _L(model, k, rm)[0]) / (2 * FD_STEP)
    f = L * g
    want = {
        "no_pole": g,
        "positive": f,
        "f_ge_1": f - 1,
        "g_ge_1": g - 1,
        "f_le_1": 1 - f,
        "barrel": g - f,
        "pincushion": f - g,
        "injective": g * g * drL,
    }
    for name, ref in want.items():
        got = npoly.polyval(t, constraint_polynomial(name, F, G, fam.power))
        np.testing.assert_allclose(got, ref, atol=FD_TOL, err_msg=name)
    # monotonicity polynomials are g²·dL/dt; dL/dr = p·r^(p−1)·dL/dt
    w = npoly.polyval(t, constraint_polynomial("increasing", F, G, fam.power))
    np.testing.assert_allclose(fam.power * r ** (fam.power - 1) * w, g * g * dL, atol=FD_TOL)
    dec = npoly.polyval(t, constraint_polynomial("decreasing", F, G, fam.power))
    np.testing.assert_allclose(dec, -w, atol=1e-15)
    # the same constraints in the argument x (power 1) equal those in t
    f_x, g_x = to_argument(F, fam.power), to_argument(G, fam.power)
    inj_x = npoly.polyval(r, constraint_polynomial("injective", f_x, g_x, 1))
    np.testing.assert_allclose(inj_x, g * g * drL, atol=FD_TOL)


def test_affine_and_linearized_forms():
    rng = np.random.default_rng(1)
    fam = radial_family("rational-r")
    k0 = 0.2 * rng.normal(size=6)
    k1 = k0 + 1e-3 * rng.normal(size=6)

    def P(k):
        F, G = variable_polynomials(fam, k)
        return constraint_polynomial("injective", F, G, 1)

    e, E = linearized_form("injective", fam, k0)
    np.testing.assert_allclose((e + E @ k0)[: len(P(k0))], P(k0), atol=1e-14)
    # first-order exact: the error is the bilinear remainder B(Δf, Δg) = O(|Δ|²)
    err = np.abs((e + E @ k1)[: len(P(k1))] - P(k1)).max()
    assert err < 1e-5 and err > 0
    # with g fixed the constraint is exactly affine in f
    free = np.array([True] * 3 + [False] * 3)
    e, E = affine_form("injective", fam, k0, free)
    k2 = k0.copy()
    k2[:3] += rng.normal(size=3)
    np.testing.assert_allclose((e + E @ k2)[: len(P(k2))], P(k2), atol=1e-13)
