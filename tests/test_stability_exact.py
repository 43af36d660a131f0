"""Exact real-root isolation (:mod:`jaxcal.stability._roots`) and the radial map's float
evaluation (:mod:`jaxcal.stability.radius`) against independent references.

Reference: Sturm's theorem with a Euclidean remainder sequence over :class:`fractions.Fraction`
(a different sequence and arithmetic from the module's primitive integer pseudo-remainders:
Sturm's count of distinct roots in ``(a, b]`` does not depend on which Sturm sequence is used),
the square-free part as ``p / gcd(p, p′)`` over the rationals, and the bisection rule that
:func:`jaxcal.stability._roots.isolate_roots` documents (split at midpoints; one root refined
with exact signs to ``|hi − lo| ≤ rel_tol·|mid|``). Since every decision is an exact sign or
an exact count, the two must return the same floats. Also: :func:`_roots.evaluate` against
exact :class:`Fraction` evaluation, numpy's companion eigenvalues as a float cross-check, and
the certificates of :func:`jaxcal.stability.diagnose` (a certified and a failing lens, the
``L_l`` of Heller, Henrion & Pajdla 2014) re-derived with the reference.
"""

from fractions import Fraction

import numpy as np
import pytest
from numpy.polynomial import polynomial as npoly

from jaxcal.stability import _roots, diagnose
from jaxcal.stability.radius import _horner

REL_TOL = 4e-16  # isolate_roots' default
HHP2014_L_L = [-0.218, -0.145, -0.048, -0.227, 0.191, -0.244]  # folds inside [0, 3]
MILD = [0.05, 0.01, -0.002, 0.02, 0.0, 0.0]  # rational-r 3/3, certified on [0, 1.5]


# ----------------------------------------------------------------- reference (rationals)


def _trim(p):
    p = list(p)
    while p and p[-1] == 0:
        p.pop()
    return p


def _rem(a, b):
    """Remainder of ``a`` by ``b`` over the rationals (ascending coefficients)."""
    a = list(a)
    while len(a) >= len(b):
        c = a[-1] / b[-1]
        for i, v in enumerate(b):
            a[len(a) - len(b) + i] -= c * v
        a = _trim(a)
        if not a:
            break
    return a


def _quot(a, b):
    a, q = list(a), [Fraction(0)] * max(len(a) - len(b) + 1, 1)
    while len(a) >= len(b) and a:
        c = a[-1] / b[-1]
        k = len(a) - len(b)
        q[k] = c
        for i, v in enumerate(b):
            a[k + i] -= c * v
        a = _trim(a)
    assert not a
    return q


def _der(p):
    return _trim([k * c for k, c in enumerate(p)][1:])


def _val(p, x):
    acc = Fraction(0)
    for c in reversed(p):
        acc = acc * x + c
    return acc


def _sgn(p, x):
    v = _val(p, Fraction(x))
    return (v > 0) - (v < 0)


def _reference_roots(coeffs, a, b, rel_tol=REL_TOL):
    p = _trim([Fraction(float(c)) for c in coeffs])
    if len(p) == 1:
        return []
    g, r = p, _der(p)  # gcd(p, p′) by Euclid
    while r:
        g, r = r, _rem(g, r)
    h = _quot(p, g) if len(g) > 1 else p
    seq = [h, _der(h)]
    while len(seq[-1]) > 1:
        r = _rem(seq[-2], seq[-1])
        if not r:
            break
        seq.append([-v for v in r])

    def var(x):
        s = [v for v in (_sgn(q, x) for q in seq) if v != 0]
        return sum(1 for u, w in zip(s, s[1:], strict=False) if u != w)

    dh = _der(h)
    found = [float(a)] if _sgn(h, a) == 0 else []

    def refine(lo, hi):
        if _sgn(h, hi) == 0:
            return hi
        s_lo = _sgn(h, lo) or _sgn(dh, lo)
        while True:
            mid = 0.5 * (lo + hi)
            if mid <= lo or mid >= hi or hi - lo <= rel_tol * abs(mid):
                return mid
            s = _sgn(h, mid)
            if s == 0:
                return mid
            lo, hi = (mid, hi) if s == s_lo else (lo, mid)

    stack = [(float(a), float(b), var(a) - var(b))]
    while stack:
        lo, hi, n = stack.pop()
        if n == 0:
            continue
        if n == 1:
            found.append(refine(lo, hi))
            continue
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            found.append(mid)
            continue
        stack.append((lo, mid, var(lo) - var(mid)))
        stack.append((mid, hi, var(mid) - var(hi)))
    return sorted(set(found))


def _polynomials():
    """Random polynomials of degree 1–9 over several scales, some with double roots and a
    root at 0, each with an interval ``[0, b]``."""
    rng = np.random.default_rng(17)
    out = []
    for k in range(36):
        if k % 6 == 0:
            r = rng.uniform(0.1, 2.0, size=2)
            c = npoly.polyfromroots([r[0], r[0], r[1], 0.0, -0.5])
        else:
            d = int(rng.integers(1, 10))
            c = rng.normal(size=d + 1) * 10.0 ** rng.integers(-3, 3, size=d + 1)
        out.append((c, float(rng.uniform(0.1, 3.0))))
    return out


# ----------------------------------------------------------------------------- tests


def test_isolate_roots_equals_the_rational_reference():
    n_roots = 0
    for c, b in _polynomials():
        got = _roots.isolate_roots(c, 0.0, b)
        assert got == _reference_roots(c, 0.0, b)
        n_roots += len(got)
        # float cross-check on the simple, well-separated roots
        for x in _roots.companion_roots_in(c, 0.0, b, imag_tol=1e-12):
            if 1e-6 < x < b - 1e-6 and abs(npoly.polyval(x, npoly.polyder(c))) > 1e-3:
                assert min(abs(x - y) for y in got) < 1e-9 * max(1.0, abs(x))
    assert n_roots >= 20  # the draws do exercise the root refinement


def test_evaluate_is_the_exact_value_rounded():
    rng = np.random.default_rng(3)
    for c, _ in _polynomials():
        for x in (0.0, -1.5, *rng.normal(size=3) * 2.0):
            exact = _val([Fraction(float(v)) for v in c], Fraction(float(x)))
            assert _roots.evaluate(c, x) == float(exact)
    assert _roots.evaluate([], 1.0) == 0.0


def test_radial_map_horner_is_numpys_polyval_bitwise():
    rng = np.random.default_rng(5)
    for c, b in _polynomials():
        for x in (0.0, b, *rng.uniform(0.0, 3.0, size=5)):
            assert _horner(c.tolist(), float(x)) == npoly.polyval(float(x), c)


@pytest.mark.parametrize(("coeffs", "r_max", "stable"), [(MILD, 1.5, True),
                                                         (HHP2014_L_L, 3.0, False)])
def test_diagnosis_roots_equal_the_rational_reference(coeffs, r_max, stable):
    d = diagnose("rational-r", coeffs, r_max, ("stable", "increasing"))
    assert d.stable is stable
    for chk in d.checks:
        h = np.trim_zeros(np.asarray(chk.polynomial, float), "f")
        assert list(chk.roots) == _reference_roots(h, 0.0, r_max)
        assert chk.satisfied is (h[0] > 0 and not chk.roots)
        # the minimum over [0, r̄] from the critical points, exactly evaluated
        crit = [0.0, r_max, *_reference_roots(npoly.polyder(h), 0.0, r_max)]
        ref = min(float(_val([Fraction(float(v)) for v in h], Fraction(x))) for x in crit)
        assert chk.min_reduced == ref
    if not stable:  # the numerator root at 1.6772 and the pole at 1.6805 (Heller et al.)
        assert d.roots["f"] == pytest.approx([1.677], abs=1e-3)
        assert d.roots["g"] == pytest.approx([1.680], abs=1e-3)
