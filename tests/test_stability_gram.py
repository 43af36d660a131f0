"""Markov–Lukács Gram map, svec convention and the Clarabel non-negativity certificate."""

import numpy as np
import pytest
from numpy.polynomial import polynomial as npoly

from jaxcal import InputError, _conic
from jaxcal.stability import (
    _roots,
    gram_polynomial,
    markov_lukacs,
    nonnegativity_certificate,
    smat,
    svec,
)

COEFF_TOL = 1e-12  # ML map vs direct polynomial products (float rounding only)
EIG_TOL = 1e-7  # Clarabel's PSD feasibility tolerance on returned Gram matrices
RECON_TOL = 1e-7  # |ML(S, T) − p| for Clarabel's certificate (equality tolerance)
DEGREES = range(1, 9)
INTERVALS = [(0.0, 1.0), (-1.0, 2.0), (0.5, 3.0)]


def _random_psd(rng, n):
    if n == 0:
        return np.zeros((0, 0))
    B = rng.normal(size=(n, n))
    return B @ B.T + 1e-3 * np.eye(n)


def test_svec_roundtrip_and_trace_identity():
    rng = np.random.default_rng(0)
    for n in range(1, 6):
        X, Y = _random_psd(rng, n), rng.normal(size=(n, n))
        Y = Y + Y.T
        np.testing.assert_allclose(smat(svec(X)), X, atol=1e-14)
        assert svec(X) @ svec(Y) == pytest.approx(np.trace(X @ Y), rel=1e-12)


def test_clarabel_svec_convention_min_eigenvalue():
    # max t s.t. X − t I ⪰ 0 has optimum λ_min(X) only with Clarabel's svec order and √2 scaling
    rng = np.random.default_rng(1)
    for n in (2, 3, 5):
        X = rng.normal(size=(n, n))
        X = X + X.T
        # variables (t, z): z = svec(X − tI) in the PSD cone, written as equalities
        nz = n * (n + 1) // 2
        A = np.zeros((nz, 1 + nz))
        A[:, 0] = svec(np.eye(n))
        A[:, 1:] = np.eye(nz)
        q = np.zeros(1 + nz)
        q[0] = -1.0
        sol = _conic.solve_qp(None, q, A, svec(X), [(1, n)])
        assert sol.clarabel_status == "Solved"
        assert sol.x[0] == pytest.approx(np.linalg.eigvalsh(X)[0], abs=1e-7)


@pytest.mark.parametrize("a,b", INTERVALS)
def test_map_matches_direct_products(a, b):
    rng = np.random.default_rng(2)
    for d in range(0, 9):
        ml = markov_lukacs(d, a, b)
        S, T = _random_psd(rng, ml.sizes[0]), _random_psd(rng, ml.sizes[1])
        gram = np.concatenate([svec(S), svec(T)]) if T.size else svec(S)
        p = ml.matrix @ gram
        np.testing.assert_allclose(p, gram_polynomial(S, T, a, b)[: d + 1], atol=COEFF_TOL)
        S2, T2 = ml.split(gram)
        np.testing.assert_allclose(S2, S, atol=1e-13)


@pytest.mark.parametrize("a,b", INTERVALS)
def test_random_psd_gives_positive_polynomial(a, b):
    rng = np.random.default_rng(3)
    for d in DEGREES:
        ml = markov_lukacs(d, a, b)
        for _ in range(5):
            S, T = _random_psd(rng, ml.sizes[0]), _random_psd(rng, ml.sizes[1])
            p = ml.matrix @ np.concatenate([svec(S), svec(T)])
            # exact Sturm count: no root on the closed interval; strictly positive inside
            assert _roots.isolate_roots(p, a, b) == []
            assert npoly.polyval(0.5 * (a + b), p) > 0
            x = np.linspace(a, b, 2001)
            assert npoly.polyval(x, p).min() > 0


def _with_roots(rng, d, a, b, inside):
    """Degree-d polynomial with one simple root at ``inside`` (or none) and the other roots
    outside [a, b] (real ones left of a − 0.5, complex pairs)."""
    roots = [] if inside is None else [inside]
    while len(roots) < d:
        if d - len(roots) >= 2 and rng.uniform() < 0.5:
            z = complex(rng.uniform(a, b), rng.uniform(0.3, 1.0))
            roots += [z, z.conjugate()]
        else:
            roots.append(a - 0.5 - rng.uniform(0, 1))
    p = np.real(npoly.polyfromroots(roots))
    if npoly.polyval(b, p) < 0:
        p = -p
    return p


@pytest.mark.parametrize("a,b", [(0.0, 1.0), (-1.0, 2.0)])
def test_clarabel_reports_infeasible_with_root_inside(a, b):
    rng = np.random.default_rng(4)
    for d in DEGREES:
        x0 = a + (b - a) * rng.uniform(0.2, 0.8)
        p = _with_roots(rng, d, a, b, x0)
        assert _roots.isolate_roots(p, a, b)  # the root really is inside
        cert = nonnegativity_certificate(p, a, b)
        assert cert.infeasible, (d, cert.status)


@pytest.mark.parametrize("a,b", [(0.0, 1.0), (-1.0, 2.0)])
def test_clarabel_certifies_positive_polynomial(a, b):
    rng = np.random.default_rng(5)
    for d in DEGREES:
        p = _with_roots(rng, d, a, b, None)
        assert not _roots.isolate_roots(p, a, b)
        cert = nonnegativity_certificate(p, a, b)
        assert cert.feasible, (d, cert.status)
        assert cert.min_eigenvalue > -EIG_TOL
        np.testing.assert_allclose(
            gram_polynomial(cert.S, cert.T, a, b)[: d + 1],
            p,
            atol=RECON_TOL * max(1.0, np.abs(p).max()),
        )


def test_bad_input():
    with pytest.raises(InputError, match="degree"):
        markov_lukacs(-1)
    with pytest.raises(InputError, match="interval"):
        markov_lukacs(3, 1.0, 1.0)
    with pytest.raises(InputError, match="svec length"):
        smat(np.zeros(4))
