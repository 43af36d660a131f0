"""Exact real-root isolation of univariate polynomials (Sturm sequences over the integers).

A float64 coefficient is a dyadic rational, so multiplying every coefficient by a common power
of two gives integers *exactly*: the root counts below are exact statements about the
polynomial whose coefficients are the given floats, not approximations. The Sturm sequence is
a primitive pseudo-remainder sequence (every element rescaled by a positive factor, which
leaves the sign counts unchanged); signs at dyadic points ``a / 2^k`` (every float is one) are
evaluated by homogenised Horner in integers. Roots are refined by bisection with exact signs.
Host side only (Python integers), never traced.

Polynomials are ascending coefficient sequences ``(c0, c1, …, cd)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

IntPoly = list[int]


def to_integer(coeffs: Sequence[float]) -> IntPoly:
    """Integers proportional (by a positive power of two) to the float coefficients, trailing
    zeros removed and the content divided out."""
    ratios = [float(c).as_integer_ratio() for c in coeffs]
    if not all(math.isfinite(float(c)) for c in coeffs):
        raise ValueError("coefficients must be finite")
    den = max((d for _, d in ratios), default=1)
    p = [n * (den // d) for n, d in ratios]
    return _primitive(_trim(p))


def _trim(p: IntPoly) -> IntPoly:
    p = list(p)
    while p and p[-1] == 0:
        p.pop()
    return p


def _primitive(p: IntPoly) -> IntPoly:
    g = math.gcd(*p)
    return [v // g for v in p] if g > 1 else list(p)


def _derivative(p: IntPoly) -> IntPoly:
    return _trim([k * c for k, c in enumerate(p)][1:])


def _pseudo_divmod(a: IntPoly, b: IntPoly) -> tuple[IntPoly, IntPoly]:
    """``|lc(b)|^(δ+1) · a = q·b + r`` with ``deg r < deg b`` (integers; δ = deg a − deg b)."""
    db = len(b) - 1
    lc = b[-1]
    delta = len(a) - 1 - db
    if delta < 0:
        return [], list(a)
    r = list(a)
    q = [0] * (delta + 1)
    for shift in range(delta, -1, -1):
        # multiply everything by lc, then cancel the top coefficient
        top = r[shift + db] if shift + db < len(r) else 0
        r = [lc * v for v in r]
        q = [lc * v for v in q]
        q[shift] += top
        for i, c in enumerate(b):
            r[i + shift] -= top * c
    if lc < 0 and (delta + 1) % 2 == 1:  # make the factor |lc|^(δ+1) positive
        r = [-v for v in r]
        q = [-v for v in q]
    return _trim(q), _trim(r[:db] if db > 0 else [])


def sign(p: IntPoly, x: float) -> int:
    """Exact sign of ``p`` at the float ``x``."""
    num, den = float(x).as_integer_ratio()
    # homogenised Horner: Σ_i c_i num^i den^(d−i) = den^d p(x), a positive factor, same sign.
    acc, den_pow = 0, 1
    for c in reversed(p):
        acc = acc * num + c * den_pow
        den_pow *= den
    return (acc > 0) - (acc < 0)


def sturm_sequence(p: IntPoly) -> list[IntPoly]:
    """Primitive Sturm sequence ``p, p′, −prem(p_{k−1}, p_k), …`` (positive rescalings)."""
    seq = [_primitive(p), _primitive(_derivative(p))]
    while len(seq[-1]) > 1:
        _, r = _pseudo_divmod(seq[-2], seq[-1])
        if not r:
            break
        seq.append(_primitive([-v for v in r]))
    return [s for s in seq if s]


def _variations(seq: list[IntPoly], x: float) -> int:
    signs = [s for s in (sign(q, x) for q in seq) if s != 0]
    return sum(1 for u, w in zip(signs, signs[1:], strict=False) if u != w)


def _squarefree_sequence(p: IntPoly) -> tuple[IntPoly, list[IntPoly]]:
    """``(squarefree(p), sturm_sequence(squarefree(p)))`` for a primitive ``p``.

    The last element of ``p``'s own Sturm sequence is ``gcd(p, p′)`` up to a positive factor;
    when it is a constant, ``p`` is already square-free and that sequence is the one wanted
    (the same integers: :func:`sturm_sequence` is deterministic), so it is not built twice."""
    seq = sturm_sequence(p)
    g = seq[-1]
    if len(g) <= 1:
        return p, seq
    q, r = _pseudo_divmod(p, g)
    assert not r, "division by the gcd left a remainder"
    h = _primitive(q)
    return h, sturm_sequence(h)


def squarefree(p: IntPoly) -> IntPoly:
    """``p / gcd(p, p′)`` up to a positive factor: the same real roots, all simple."""
    g = sturm_sequence(p)[-1]
    if len(g) <= 1:
        return p
    q, r = _pseudo_divmod(p, g)
    assert not r, "division by the gcd left a remainder"
    return _primitive(q)


def isolate_roots(
    coeffs: Sequence[float], a: float, b: float, rel_tol: float = 4e-16
) -> list[float]:
    """Every distinct real root of the polynomial in the closed interval ``[a, b]``, ascending.

    Exact Sturm counting isolates each root; bisection with exact signs refines it to
    ``|hi − lo| ≤ rel_tol·|x|`` (float64 resolution by default). The zero polynomial raises
    ``ValueError`` (every point is a root).
    """
    p = to_integer(coeffs)
    if not p:
        raise ValueError("the zero polynomial has every point as a root")
    if len(p) == 1:
        return []
    h, seq = _squarefree_sequence(p)
    dh = _derivative(h)
    fa, fb = float(a), float(b)
    found = [fa] if sign(h, fa) == 0 else []
    counted: dict[float, int] = {}  # sign variations at the points met (each counted once)

    def variations(x: float) -> int:
        v = counted.get(x)
        if v is None:
            v = counted[x] = _variations(seq, x)
        return v

    def refine(lo: float, hi: float) -> float:
        # exactly one simple root in (lo, hi]
        if sign(h, hi) == 0:
            return hi
        s_lo = sign(h, lo) or sign(dh, lo)
        while True:
            mid = 0.5 * (lo + hi)
            if mid <= lo or mid >= hi or hi - lo <= rel_tol * abs(mid):
                return mid
            s_mid = sign(h, mid)
            if s_mid == 0:
                return mid
            if s_mid == s_lo:
                lo = mid
            else:
                hi = mid

    stack = [(fa, fb, variations(fa) - variations(fb))]
    while stack:
        lo, hi, n = stack.pop()
        if n == 0:
            continue
        if n == 1:
            found.append(refine(lo, hi))
            continue
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:  # cannot split further at float resolution
            found.append(mid)
            continue
        v_mid = variations(mid)
        stack.append((lo, mid, variations(lo) - v_mid))
        stack.append((mid, hi, v_mid - variations(hi)))
    return sorted(set(found))


def evaluate(coeffs: Sequence[float], x: float) -> float:
    """``p(x)`` computed exactly, then rounded to float (correctly rounded: the exact value is
    a ratio of integers, and Python's integer true division rounds it to nearest).

    Every float is ``n / 2^k``: with the coefficients over their common denominator ``D`` and
    ``x = u / v``, ``D v^d p(x) = Σ C_i u^i v^(d−i)`` (homogenised Horner in integers)."""
    ratios = [float(c).as_integer_ratio() for c in coeffs]
    if not ratios:
        return 0.0
    den = max(d for _, d in ratios)
    u, v = float(x).as_integer_ratio()
    acc, v_pow = 0, 1
    for n, d in reversed(ratios):
        acc = acc * u + n * (den // d) * v_pow
        v_pow *= v
    # v_pow = v^(d+1) now; the sum above is D v^d p(x)
    return acc / (den * (v_pow // v))


def positive_root_bound(coeffs: Sequence[float]) -> float:
    """Cauchy bound: every root has modulus below ``1 + max_i |c_i / c_d|``."""
    c = np.trim_zeros(np.asarray(coeffs, float), "b")
    if c.size <= 1:
        return 1.0
    return float(1.0 + np.max(np.abs(c[:-1] / c[-1])))


def companion_roots_in(
    coeffs: Sequence[float], a: float, b: float, imag_tol: float = 1e-7
) -> np.ndarray:
    """Real roots in ``[a, b]`` from companion-matrix eigenvalues (numpy), for cross-checks:
    eigenvalues with ``|Im| ≤ imag_tol·max(1, |λ|)`` and real part within the interval widened
    by the same margin."""
    c = np.trim_zeros(np.asarray(coeffs, float), "b")
    if c.size <= 1:
        return np.zeros(0)
    lam = np.roots(c[::-1])
    scale = np.maximum(1.0, np.abs(lam))
    keep = (
        (np.abs(lam.imag) <= imag_tol * scale)
        & (lam.real >= a - imag_tol * scale)
        & (lam.real <= b + imag_tol * scale)
    )
    return np.sort(lam.real[keep])
