"""Certificate of the whole 2-D distortion map: no fold, injective, covering the image.

The radial certificate (:mod:`jaxcal.stability.diagnose`) concerns ``L = f/g`` only. OpenCV's
tangential ``p1 p2``, thin prism ``s1…s4`` and tilt ``τx τy`` make the map

    F : (x, y) ↦ (x_d, y_d)      (normalised undistorted → normalised distorted coordinates)

non-radial, and strong tangential terms can fold it where the radial map does not. Every model
whose map is rational in ``(x, y)`` (``opencv4/5/8/12/14``, ``rational-r2``,
``polynomial-r2``, ``pinhole``) is written ``F = (U/W, V/W)`` with polynomials ``U, V, W``
(OpenCV: ``W`` the radial denominator ``1 + k4ρ + k5ρ² + k6ρ³``, ``ρ = x² + y²``, times
``tilt``'s third row when ``τ ≠ 0``). Then ``det J_F = P / W³`` with

    P = W (U_x V_y − U_y V_x) − U (W_x V_y − W_y V_x) − V (U_x W_y − U_y W_x).

On the closed disk ``Ω = {|p| ≤ R}`` the certificate proves, for the coefficients exactly as
given (floats are exact dyadic rationals; the tilt's cos/sin bounded with their rounding):

1. ``W > 0`` on ``Ω`` (no pole; the sensor plane in front for the tilt);
2. ``P > 0`` on ``Ω``, hence ``det J_F > 0``: ``F`` is a local, orientation-preserving
   diffeomorphism on ``Ω`` (no fold);
3. on the circle ``|p| = R``: ``⟨F(p), p⟩ > 0`` (``xU + yV > 0``) and
   ``F × ∂F/∂φ > 0`` (``U V_φ − V U_φ > 0``, ``∂_φ = −y∂_x + x∂_y``). The first makes the
   boundary curve ``Γ = F(∂Ω)`` wind once around 0 (it is homotopic to the circle through
   ``(1 − t) p + t F(p)``, never 0); the second makes its polar angle strictly increasing, so
   ``Γ`` is a simple closed curve, star-shaped about 0;
4. with an image radius ``ρ_c`` (the largest ``|K⁻¹ q|`` over the image corners ``q``):
   ``|F(p)| > ρ_c`` on the circle (``U² + V² − ρ_c² W² > 0``).

From 2 and 3, by the degree argument (a local homeomorphism of a closed disk that is injective
on the boundary circle is injective, e.g. Meisters & Olech, *Locally one-to-one mappings and a
classical theorem on schlicht functions*, Duke Math. J. 1963), ``F`` is **injective** on ``Ω``
and ``F(Ω)`` is the closed region bounded by ``Γ``. With 4 that region contains the disk of
radius ``ρ_c``, which contains the image (the rectangle's farthest points are its corners): every
pixel of the image has exactly one undistorted point in ``Ω``, and the undistortion is smooth
there. **Not proven**: anything outside ``Ω`` (the polynomial map has other, far preimages
outside it, which no undistortion started near the optical axis meets), and the quality of the
fit. Conditions 3–4 are sufficient, not necessary: a map that fails them is "not certified",
not proven wrong; only a failure of 1 or 2 comes with a witness point.

**Method** (validated numerics, no tolerance in the verdict). ``U, V, W`` and the derived
polynomials are expanded in the monomial basis in floating point with a rigorous radius for
every coefficient (midpoint–radius arithmetic: each product and sum carries the bound
``γ_k Σ|terms|`` of its rounding, ``γ_k = ku/(1 − ku)``, Higham, *Accuracy and Stability of
Numerical Algorithms*, 2002, ch. 3). Each polynomial is taken to the four quadrant boxes of
``[−R, R]²``, converted to the tensor Bernstein basis on ``[0, 1]²`` and subdivided at the
midpoint by de Casteljau's algorithm (quadtree); by the enclosure property of the Bernstein
form (Garloff, *Convergent bounds for the range of multivariate polynomials*, 1986;
Farouki & Rajan, *On the numerical condition of polynomials in Bernstein form*, CAGD 1987) a
box is **proved** when every Bernstein coefficient, less the accumulated rounding bound, is
positive, and **refuted** when the value at one of its corners lying in the region (a corner
Bernstein coefficient) plus that bound is ≤ 0 — that corner is the witness. Boxes that do not
meet the region are dropped (the disk, or for conditions 3–4 the circle). A box still
undecided at ``max_depth`` makes the verdict "undecided". A dense grid of ``det J`` by central
differences of a direct evaluation of the map (not of the expanded polynomials) cross-checks
every verdict (``crosscheck_ok``).

Radial maps (``rational-r``, ``polynomial-r``, ``division``, ``fisheye``, and the OpenCV models
whose non-radial terms are all zero) need no 2-D check: for ``F(p) = L(r) p``,
``det J = L(r) · d(rL)/dr``, positive exactly where the radial certificate's ``f, g > 0`` and
``q > 0`` hold, and a strictly increasing radial map is injective; :func:`certify_map` returns
``status = "radial"`` for them at no cost.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from fractions import Fraction
from typing import Any, Literal, NamedTuple

import numpy as np

from jaxcal._errors import InputError
from jaxcal.stability.families import _OPENCV_LEN, radial_coefficients, radial_family

UNIT_ROUNDOFF = 2.0**-53
MAX_DEPTH = 10  # quadtree levels (boxes of side R·2⁻¹⁰)
MAX_FRONTIER = 2000  # boxes held at once (each (deg+1)² floats)
GRID_SIDE = 129  # grid points per axis of the dense cross-check (inside the disk)
BOUNDARY_SAMPLES = 1024  # points of the circle sampled when choosing R
COVER_MARGIN = 1e-2  # R is chosen so that min |F| on the circle ≥ (1 + this)·ρ_c
_NONRADIAL = (2, 3, 8, 9, 10, 11, 12, 13)  # p1 p2 s1 s2 s3 s4 τx τy in OpenCV's order
Status = Literal["certified", "folds", "pole", "boundary", "undecided", "radial"]
_TINY = 1e-300  # absolute slack covering underflow in the rounding bounds


def _gamma(k: int) -> float:
    return k * UNIT_ROUNDOFF / (1.0 - k * UNIT_ROUNDOFF)


def _up(v, k: int, support=None):
    """An upper bound of a non-negative quantity computed in floats by ``k`` operations
    (``support``: where it has any non-zero contribution; elsewhere it is an exact 0)."""
    return v * (1.0 + 2.0 * _gamma(k + 2)) + (_TINY if support is None else _TINY * support)


# --------------------------------------------------------------------------------------------
# bivariate polynomials with rigorous coefficient radii: mid[i, j] ± rad[i, j] of x^i y^j


class IPoly(NamedTuple):
    """``Σ c_ij x^i y^j`` with ``|c_ij − mid[i, j]| ≤ rad[i, j]`` (arrays ``(dx+1, dy+1)``)."""

    mid: np.ndarray
    rad: np.ndarray

    @property
    def degree(self) -> tuple[int, int]:
        return self.mid.shape[0] - 1, self.mid.shape[1] - 1

    def __call__(self, x, y):
        """Float value at points (the midpoint polynomial; no bound)."""
        return np.polynomial.polynomial.polyval2d(x, y, self.mid)


def _const(c: float) -> IPoly:
    return IPoly(np.array([[float(c)]]), np.zeros((1, 1)))


def _pad(a: np.ndarray, shape) -> np.ndarray:
    out = np.zeros(shape)
    out[: a.shape[0], : a.shape[1]] = a
    return out


def _pattern(a: IPoly) -> np.ndarray:
    return (a.mid != 0) | (a.rad != 0)


def _trim(a: IPoly) -> IPoly:
    nz = _pattern(a)
    if not nz.any():
        return _const(0.0)
    i = int(np.max(np.nonzero(nz.any(axis=1)))) + 1
    j = int(np.max(np.nonzero(nz.any(axis=0)))) + 1
    return IPoly(a.mid[:i, :j], a.rad[:i, :j])


def _add(a: IPoly, b: IPoly, sign: float = 1.0) -> IPoly:
    shape = (max(a.mid.shape[0], b.mid.shape[0]), max(a.mid.shape[1], b.mid.shape[1]))
    mid = _pad(a.mid, shape) + sign * _pad(b.mid, shape)
    support = _pad(_pattern(a), shape) + _pad(_pattern(b), shape)
    rad = _up(_pad(a.rad, shape) + _pad(b.rad, shape) + UNIT_ROUNDOFF * np.abs(mid), 3,
              support > 0)
    return _trim(IPoly(mid, rad))


def _scale(a: IPoly, s: float, s_rad: float = 0.0) -> IPoly:
    """``(s ± s_rad) · a``."""
    mid = s * a.mid
    rad = _up(abs(s) * a.rad + s_rad * (np.abs(a.mid) + a.rad) + UNIT_ROUNDOFF * np.abs(mid), 4,
              _pattern(a) & (s != 0 or s_rad != 0))
    return _trim(IPoly(mid, rad))


@functools.lru_cache(maxsize=256)
def _convolution_index(ai: int, aj: int, bi: int, bj: int) -> np.ndarray:
    """Flat output index ``(i + k)·(aj + bj − 1) + (j + l)`` of the product ``a_ij b_kl``."""
    i, j, k, l_ = np.meshgrid(np.arange(ai), np.arange(aj), np.arange(bi), np.arange(bj),
                              indexing="ij")
    return ((i + k) * (aj + bj - 1) + (j + l_)).ravel()


def _convolve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Full 2-D convolution of coefficient arrays (the product of the polynomials). The
    products are summed in some order (``np.bincount``); the rounding bound of :func:`_mul`
    holds for any order."""
    (ai, aj), (bi, bj) = a.shape, b.shape
    out = np.bincount(_convolution_index(ai, aj, bi, bj), weights=np.multiply.outer(a, b).ravel(),
                      minlength=(ai + bi - 1) * (aj + bj - 1))
    return out.reshape(ai + bi - 1, aj + bj - 1)


def _mul(a: IPoly, b: IPoly) -> IPoly:
    """Product (direct 2-D convolution). Each output coefficient is a sum of at most ``k``
    non-zero products (zero terms add exactly), so its rounding is within ``γ_k Σ|terms|``."""
    count = _convolve(_pattern(a).astype(float), _pattern(b).astype(float))
    k = max(1, int(np.max(count)))
    am, bm = np.abs(a.mid), np.abs(b.mid)
    mid = _convolve(a.mid, b.mid)
    rad = _convolve(am, b.rad) + _convolve(a.rad, bm + b.rad) + _gamma(k) * _convolve(am, bm)
    return _trim(IPoly(mid, _up(rad, 2 * k + 4, count > 0)))


def _derivative(a: IPoly, axis: int) -> IPoly:
    if a.mid.shape[axis] == 1:
        return _const(0.0)
    k = np.arange(1, a.mid.shape[axis], dtype=float)
    k = k[:, None] if axis == 0 else k[None, :]
    sl = (slice(1, None), slice(None)) if axis == 0 else (slice(None), slice(1, None))
    mid = a.mid[sl] * k
    return _trim(IPoly(mid, _up(a.rad[sl] * k + UNIT_ROUNDOFF * np.abs(mid), 2,
                                _pattern(a)[sl])))


_X = IPoly(np.array([[0.0], [1.0]]), np.zeros((2, 1)))
_Y = IPoly(np.array([[0.0, 1.0]]), np.zeros((1, 2)))
_RHO = IPoly(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), np.zeros((3, 3)))


def _in_rho(coeffs) -> IPoly:
    """``c0 + c1 ρ + c2 ρ² + …``."""
    return _polynomial_of(_RHO, coeffs)


def _polynomial_of(var: IPoly, coeffs) -> IPoly:
    """``c0 + c1 v + c2 v² + …`` of a polynomial ``v`` (Horner)."""
    acc = _const(coeffs[-1])
    for c in reversed(coeffs[:-1]):
        acc = _add(_mul(acc, var), _const(c))
    return acc


# --------------------------------------------------------------------------------------------
# the models as F = (U/W, V/W)


class MapSpec(NamedTuple):
    """A distortion map rational in ``(x, y)``: OpenCV's coefficients padded to 14
    (``k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 τx τy``), or the ``(f, g)`` of an ``r2`` radial
    model (ascending in ``ρ = x² + y²``)."""

    model: str
    opencv: np.ndarray | None
    f_rho: np.ndarray | None
    g_rho: np.ndarray | None


def tilt_matrix(tau_x: float, tau_y: float) -> np.ndarray:
    """OpenCV's tilted-sensor projection matrix (``computeTiltProjectionMatrix``), (3, 3)."""
    cx, sx, cy, sy = math.cos(tau_x), math.sin(tau_x), math.cos(tau_y), math.sin(tau_y)
    rot = np.array([[cy, 0.0, -sy], [0.0, 1.0, 0.0], [sy, 0.0, cy]]) @ np.array(
        [[1.0, 0.0, 0.0], [0.0, cx, sx], [0.0, -sx, cx]])
    proj = np.array([[rot[2, 2], 0.0, -rot[0, 2]], [0.0, rot[2, 2], -rot[1, 2]], [0, 0, 1.0]])
    return proj @ rot


def map_spec(model: str, coeffs, n: int | None = None, m: int | None = None) -> MapSpec | None:
    """The :class:`MapSpec` of a model, or None when its map is not rational in ``(x, y)``
    (odd powers of ``r``: ``rational-r``, ``polynomial-r``; ``division``; ``fisheye``)."""
    fam, k = radial_coefficients(model, coeffs, n, m)
    if model in _OPENCV_LEN:
        c = np.zeros(14)
        ln = _OPENCV_LEN[model]
        c[:ln] = np.asarray(coeffs, float).reshape(-1)[:ln]
        return MapSpec(model, c, None, None)
    if model == "pinhole" or fam.variable == "r2" and fam.argument == "r":
        F = np.concatenate([[1.0], k[: fam.n]])
        G = np.concatenate([[1.0], k[fam.n : fam.n + fam.m]])
        return MapSpec(model, None, F, G)
    return None


def has_nonradial_terms(model: str, coeffs) -> bool:
    """Whether an OpenCV model has a non-zero tangential, thin-prism or tilt coefficient."""
    if model not in _OPENCV_LEN:
        return False
    c = np.asarray(coeffs, float).reshape(-1)[: _OPENCV_LEN[model]]
    return bool(np.any(c[[i for i in _NONRADIAL if i < c.size]] != 0))


def _tilt_bound(tau_x: float, tau_y: float) -> tuple[np.ndarray, np.ndarray]:
    """The tilt matrix and a bound of its rounding error (cos/sin within 1 ulp, products)."""
    return tilt_matrix(tau_x, tau_y), _up(_gamma(16) * _abs_tilt(tau_x, tau_y), 8)


def _abs_tilt(tau_x: float, tau_y: float) -> np.ndarray:
    """``|proj| · |rot_y| · |rot_x|`` entrywise, computed with absolute values (the sum of the
    absolute terms of each entry of the tilt matrix)."""
    cx, sx = abs(math.cos(tau_x)), abs(math.sin(tau_x))
    cy, sy = abs(math.cos(tau_y)), abs(math.sin(tau_y))
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [sy, 0.0, cy]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, sx], [0.0, sx, cx]])
    rot = ry @ rx
    proj = np.array([[rot[2, 2], 0.0, rot[0, 2]], [0.0, rot[2, 2], rot[1, 2]], [0, 0, 1.0]])
    return proj @ rot


def map_polynomials(spec: MapSpec) -> tuple[IPoly, IPoly, IPoly]:
    """``(U, V, W)`` with ``F = (U/W, V/W)`` (coefficients with rigorous radii)."""
    if spec.opencv is None:
        f = _in_rho(spec.f_rho)
        return _mul(_X, f), _mul(_Y, f), _in_rho(spec.g_rho)
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tx, ty = (float(v) for v in spec.opencv)
    N, D = _in_rho([1.0, k1, k2, k3]), _in_rho([1.0, k4, k5, k6])
    xy = _mul(_X, _Y)
    tx_ = _add(_add(_scale(xy, 2 * p1), _scale(_add(_RHO, _scale(_mul(_X, _X), 2.0)), p2)),
               _in_rho([0.0, s1, s2]))
    ty_ = _add(_add(_scale(_add(_RHO, _scale(_mul(_Y, _Y), 2.0)), p1), _scale(xy, 2 * p2)),
               _in_rho([0.0, s3, s4]))
    U = _add(_mul(_X, N), _mul(D, tx_))
    V = _add(_mul(_Y, N), _mul(D, ty_))
    if tx == 0 and ty == 0:
        return U, V, D
    mat, err = _tilt_bound(tx, ty)
    rows = []
    for r in range(3):
        acc = _const(0.0)
        for term, c, e in zip((U, V, D), mat[r], err[r], strict=True):
            acc = _add(acc, _scale(term, float(c), float(e)))
        rows.append(acc)
    return rows[0], rows[1], rows[2]


def jacobian_numerator(U: IPoly, V: IPoly, W: IPoly) -> IPoly:
    """``P`` with ``det ∂(U/W, V/W)/∂(x, y) = P / W³``."""
    Ux, Uy, Vx, Vy = (_derivative(a, ax) for a in (U, V) for ax in (0, 1))
    Wx, Wy = _derivative(W, 0), _derivative(W, 1)
    t1 = _mul(W, _add(_mul(Ux, Vy), _mul(Uy, Vx), -1.0))
    t2 = _mul(U, _add(_mul(Wx, Vy), _mul(Wy, Vx), -1.0))
    t3 = _mul(V, _add(_mul(Ux, Wy), _mul(Uy, Wx), -1.0))
    return _add(_add(t1, t2, -1.0), t3, -1.0)


def _perturbation_polynomials(spec: MapSpec) -> dict[str, IPoly]:
    """The radial margins over the non-radial Jacobian, univariate in ``r`` (as ``x``).

    OpenCV without tilt: ``J = J_rad + J_T``, ``J_rad = L I + 2L′ p pᵀ`` (symmetric,
    eigenvalues ``L`` and ``(rL)′``), ``J_T`` the Jacobian of the tangential and prism terms.
    If both eigenvalues exceed ``‖J_T‖₂`` then ``σ_min(J_rad + tJ_T) > 0`` for ``t ∈ [0, 1]``,
    so ``det J`` keeps the sign of ``det J_rad > 0``. With the tilt ``H``, ``det J`` is this
    times ``det ∂H = det(H) / w³ > 0``, ``w = W/g > 0`` given ``W > 0`` and ``g > 0`` (the
    ``radial_denominator`` check; without a tilt ``W = g``). ``‖J_T‖₂`` is at most the sum of
    its entries' absolute values, ``≤ r (A0 + A1 r²)``. The conditions
    ``f − g r (A0 + A1 r²) > 0`` and ``q − g² r (A0 + A1 r²) > 0``
    (``q = (rf)′g − rfg′ = g² (rL)′``) are checked on ``[−R, R]``: for ``r < 0`` they are
    implied by ``f, q > 0`` (even in ``r``), so this is the check on ``[0, R]``. Sufficient,
    not necessary, and cheap: tried before the full expansion ``P``, which is ill-conditioned
    for rational models whose numerator and denominator nearly vanish together (there
    ``P = det J · W³`` is tiny next to its coefficients).
    """
    p1, p2, s1, s2, s3, s4 = (abs(float(spec.opencv[i])) for i in (2, 3, 8, 9, 10, 11))
    a0 = 12 * p1 + 12 * p2 + 4 * s1 + 4 * s3  # rounded up below
    a1 = 8 * s2 + 8 * s4
    c = spec.opencv
    r = _X
    rr = _mul(r, r)
    f = _polynomial_of(rr, [1.0, c[0], c[1], c[4]])
    g = _polynomial_of(rr, [1.0, c[5], c[6], c[7]])
    amp = _mul(r, _add(_const(_up(a0, 12)), _scale(rr, _up(a1, 4))))
    rf = _mul(r, f)
    q = _add(_mul(_derivative(rf, 0), g), _mul(rf, _derivative(g, 0)), -1.0)
    return {"margin_L": _add(f, _mul(g, amp), -1.0),
            "margin_rL": _add(q, _mul(_mul(g, g), amp), -1.0)}


def boundary_polynomials(U: IPoly, V: IPoly, W: IPoly, image_radius: float | None):
    """``{name: polynomial}`` of conditions 3–4 of the module docstring (on the circle)."""
    def phi(a):  # ∂/∂φ = −y ∂/∂x + x ∂/∂y
        return _add(_mul(_X, _derivative(a, 1)), _mul(_Y, _derivative(a, 0)), -1.0)

    out = {
        "outward": _add(_mul(_X, U), _mul(_Y, V)),
        "star": _add(_mul(U, phi(V)), _mul(V, phi(U)), -1.0),
    }
    if image_radius is not None:
        rc2 = float(image_radius) ** 2
        w2 = _scale(_mul(W, W), rc2, _up(UNIT_ROUNDOFF * rc2, 1))
        out["covers"] = _add(_add(_mul(U, U), _mul(V, V)), w2, -1.0)
    return out


def upper_value(p: IPoly, x: float, y: float) -> float:
    """An upper bound of the exact polynomial at the real point ``(x, y)`` (floats as given)."""
    dx, dy = p.degree
    xp = np.ones(dx + 1)
    yp = np.ones(dy + 1)
    for i in range(1, dx + 1):
        xp[i] = xp[i - 1] * x
    for j in range(1, dy + 1):
        yp[j] = yp[j - 1] * y
    terms = p.mid * np.outer(xp, yp)
    k = (dx + 1) * (dy + 1) + dx + dy + 4
    bound = _gamma(k) * np.sum(np.abs(terms)) + np.sum(p.rad * np.abs(np.outer(xp, yp))) * (
        1 + _gamma(k))
    return float(np.sum(terms) + _up(bound, k))


# --------------------------------------------------------------------------------------------
# Bernstein subdivision


@functools.lru_cache(maxsize=64)
def _bernstein_matrix(n: int) -> np.ndarray:
    """``A[k, i] = C(k, i)/C(n, i)``: power coefficients on [0, 1] → Bernstein coefficients."""
    A = np.zeros((n + 1, n + 1))
    for k in range(n + 1):
        for i in range(k + 1):
            A[k, i] = float(Fraction(math.comb(k, i), math.comb(n, i)))
    return A


def _quadrant(p: IPoly, R: float, sx: int, sy: int) -> IPoly:
    """``p(sx·R·s, sy·R·t)`` in ``(s, t)`` (signs ±1)."""
    dx, dy = p.degree
    powers = np.ones(dx + dy + 1)
    for k in range(1, dx + dy + 1):
        powers[k] = powers[k - 1] * R
    ii, jj = np.meshgrid(np.arange(dx + 1), np.arange(dy + 1), indexing="ij")
    S = powers[ii + jj] * (float(sx) ** ii) * (float(sy) ** jj)
    mid = p.mid * S
    k = (ii + jj + 2) * UNIT_ROUNDOFF
    g = k / (1.0 - k)  # γ_{i+j+2}
    return IPoly(mid, _up(p.rad * np.abs(S) * (1 + g) + g * np.abs(mid), 4))


def _to_bernstein(p: IPoly) -> tuple[np.ndarray, float]:
    """Bernstein coefficients on ``[0, 1]²`` and a bound of their error (max over entries)."""
    dx, dy = p.degree
    Ax, Ay = _bernstein_matrix(dx), _bernstein_matrix(dy)
    beta = Ax @ p.mid @ Ay.T
    k = dx + dy + 8
    err = _gamma(k) * (Ax @ np.abs(p.mid) @ Ay.T) + (Ax @ p.rad @ Ay.T) * (1 + _gamma(k))
    return beta, float(np.max(_up(err, k)))


@functools.lru_cache(maxsize=64)
def _halves(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(S_L, S_R)``: Bernstein coefficients of degree ``n`` on ``[0, 1]`` → on its halves
    (de Casteljau at 1/2 as matrices: ``S_L[k, j] = C(k, j)/2^k``, ``S_R = S_L`` flipped).
    Every entry is exact in binary floating point (an integer below 2⁵³ over a power of 2)."""
    SL = np.zeros((n + 1, n + 1))
    for k in range(n + 1):
        for j in range(k + 1):
            SL[k, j] = math.comb(k, j) / 2.0**k
    return SL, SL[::-1, ::-1].copy()


class _Outcome(NamedTuple):
    status: str  # proved / refuted / undecided
    witness: tuple[float, float] | None
    boxes: int
    depth: int
    lowest: float  # smallest Bernstein lower bound among the undecided boxes (or nan)
    where: tuple[float, float] | None  # a point of the worst undecided box


_QUADRANTS = np.array([(1, 1), (-1, 1), (-1, -1), (1, -1)], dtype=float)


def prove_positive(p: IPoly, R: float, region: Literal["disk", "circle"] = "disk",
                   max_depth: int = MAX_DEPTH, max_frontier: int = MAX_FRONTIER) -> _Outcome:
    """Prove ``p > 0`` on the closed disk ``|(x, y)| ≤ R`` (or on the circle ``|(x, y)| = R``)
    by Bernstein subdivision, or refute it with a point of the disk where ``p ≤ 0``.

    The four quadrant boxes ``[0, 1]²`` (``x = ±R s``, ``y = ±R t``) are subdivided together
    (a quadtree, all boxes of a level at once). Rounding: the Bernstein coefficients of a box
    at depth ``d`` are within ``e0 + d · (γ_{dx+1} + γ_{dy+1}) · b_max`` of the exact ones
    (``e0`` from the conversion, :func:`_to_bernstein`; each midpoint split is a convex
    combination with exact weights, ``b_max`` bounds every coefficient)."""
    dx, dy = p.degree
    # a polynomial in x alone: positive on the disk iff on [−R, R], and so on the circle too
    # (its points have every x in [−R, R]): the circle's box pruning does not apply
    flat = dy == 0
    quads = _QUADRANTS[:2] if flat else _QUADRANTS
    conv = [_to_bernstein(_quadrant(p, R, int(sx), int(sy))) for sx, sy in quads]
    beta = np.stack([c[0] for c in conv])
    e0 = np.array([c[1] for c in conv])
    bmax = 1.01 * (np.max(np.abs(beta), axis=(1, 2)) + e0)
    per_level = 1.01 * (_gamma(dx + 2) + _gamma(dy + 2)) * bmax
    quad = np.arange(len(quads))
    org, h = np.zeros((len(quads), 2)), 1.0
    SLx, SRx = _halves(dx)
    SLy, SRy = _halves(dy)
    boxes = deepest = 0
    for depth in range(max_depth + 1):
        e = e0[quad] + depth * per_level[quad] + _TINY
        s0, t0 = org[:, 0], org[:, 1]
        keep = s0 * s0 + t0 * t0 <= 1.0  # exact: dyadic with few bits
        if flat:
            keep &= t0 == 0
        if region == "circle" and not flat:
            keep &= (s0 + h) ** 2 + (t0 + h) ** 2 >= 1.0
        beta, org, quad, e = beta[keep], org[keep], quad[keep], e[keep]
        if beta.shape[0] == 0:
            break
        boxes += beta.shape[0]
        deepest = depth
        if region == "disk":
            best = None
            for val, ds, dt in ((beta[:, 0, 0], 0, 0), (beta[:, dx, 0], h, 0),
                                (beta[:, 0, dy], 0, h), (beta[:, dx, dy], h, h)):
                cs, ct = org[:, 0] + ds, org[:, 1] + dt
                bad = (val <= -e) & (cs * cs + ct * ct <= 1.0)
                if bad.any():
                    i = int(np.argmin(np.where(bad, val, np.inf)))
                    if best is None or val[i] < best[0]:
                        best = (float(val[i]), cs[i], ct[i], quad[i])
            if best is not None:
                sx, sy = quads[best[3]]
                w = (float(sx * R * best[1]), float(sy * R * best[2]))
                return _Outcome("refuted", w, boxes, depth, best[0], w)
        lo = beta.min(axis=(1, 2)) - e
        open_ = lo <= 0
        beta, org, quad, lo = beta[open_], org[open_], quad[open_], lo[open_]
        if beta.shape[0] == 0:
            return _Outcome("proved", None, boxes, deepest, math.nan, None)
        if depth == max_depth or 4 * beta.shape[0] > max_frontier:
            i = int(np.argmin(lo))
            c = org[i] + h / 2
            sx, sy = quads[quad[i]]
            return _Outcome("undecided", None, boxes, depth, float(lo[i]),
                            (float(sx * R * c[0]), float(sy * R * c[1])))
        left, right = SLx @ beta, SRx @ beta
        h2 = h / 2
        beta = np.concatenate([left @ SLy.T, left @ SRy.T, right @ SLy.T, right @ SRy.T])
        org = np.concatenate([org, org + (0, h2), org + (h2, 0), org + (h2, h2)])
        quad = np.concatenate([quad, quad, quad, quad])
        h = h2
    return _Outcome("proved", None, boxes, deepest, math.nan, None)


# --------------------------------------------------------------------------------------------
# direct evaluation of the map (the cross-check's reference, independent of the expansion)


def evaluate_map(spec: MapSpec, x, y) -> tuple[np.ndarray, np.ndarray]:
    """``F(x, y)`` evaluated directly from the coefficients (float, broadcasting)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    rho = x * x + y * y
    if spec.opencv is None:
        L = np.polynomial.polynomial.polyval(rho, spec.f_rho) / np.polynomial.polynomial.polyval(
            rho, spec.g_rho)
        return x * L, y * L
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tx, ty = spec.opencv
    L = (1 + rho * (k1 + rho * (k2 + rho * k3))) / (1 + rho * (k4 + rho * (k5 + rho * k6)))
    xd = x * L + 2 * p1 * x * y + p2 * (rho + 2 * x * x) + rho * (s1 + s2 * rho)
    yd = y * L + p1 * (rho + 2 * y * y) + 2 * p2 * x * y + rho * (s3 + s4 * rho)
    if tx == 0 and ty == 0:
        return xd, yd
    mat = tilt_matrix(tx, ty)
    hz = mat[2, 0] * xd + mat[2, 1] * yd + mat[2, 2]
    return (mat[0, 0] * xd + mat[0, 1] * yd + mat[0, 2]) / hz, (
        mat[1, 0] * xd + mat[1, 1] * yd + mat[1, 2]) / hz


def det_jacobian(spec: MapSpec, x, y, step: float = 1e-6) -> np.ndarray:
    """``det ∂F/∂(x, y)`` by central differences of :func:`evaluate_map` (float)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    hx = step * np.maximum(1.0, np.abs(x))
    hy = step * np.maximum(1.0, np.abs(y))
    ax, ay = evaluate_map(spec, x + hx, y)
    bx, by = evaluate_map(spec, x - hx, y)
    cx, cy = evaluate_map(spec, x, y + hy)
    dx_, dy_ = evaluate_map(spec, x, y - hy)
    return ((ax - bx) * (cy - dy_) - (ay - by) * (cx - dx_)) / (4 * hx * hy)


# --------------------------------------------------------------------------------------------
# the certificate


@dataclasses.dataclass(frozen=True)
class ConditionCheck:
    """One polynomial condition ``c > 0`` of the certificate.

    Attributes:
      name: ``radial_denominator`` (``g(r)``, with a tilt: the map is evaluated as the
        distortion, then the tilt), ``denominator`` (W), ``margin_L`` and ``margin_rL`` (the
        sufficient condition of
        :func:`_perturbation_polynomials`, tried first for OpenCV models), ``jacobian`` (P,
        when the margins are not proven), ``outward``, ``star``, ``covers``.
      region: ``disk`` or ``circle`` (radius ``R``).
      status: ``proved``, ``refuted`` (a point of the disk where ``c ≤ 0``) or ``undecided``;
        for the sufficient ``margin_*`` conditions ``proved`` or ``not proved``.
      degree: degrees in x and y of the polynomial.
      boxes, depth: quadtree boxes examined and the deepest level reached.
      witness: the refuting point ``(x, y)`` (normalised undistorted) or None.
      lowest, where: for ``undecided``, the lowest Bernstein lower bound left and a point of
        its box.
    """

    name: str
    region: str
    status: str
    degree: tuple[int, int]
    boxes: int
    depth: int
    witness: tuple[float, float] | None
    lowest: float | None
    where: tuple[float, float] | None


@dataclasses.dataclass(frozen=True)
class MapCertificate:
    """Verdict on the 2-D map on the disk ``|p| ≤ radius`` (see the module docstring).

    Attributes:
      model: model name.
      status: ``certified``; ``folds`` (det J ≤ 0 at ``witness``); ``pole`` (W ≤ 0 at
        ``witness``); ``boundary`` (no fold, but injectivity or the image coverage on the
        circle not proven); ``undecided`` (subdivision limit); ``radial`` (a radial map: the
        radial certificate decides).
      certified: ``status == "certified"`` (None for ``radial``).
      radius: ``R`` of the disk (normalised undistorted); image_radius: ``ρ_c`` or None.
      checks: the :class:`ConditionCheck` of each condition examined.
      witness: point ``(x, y)`` where the map folds (or has a pole), None otherwise.
      witness_det: ``det J`` there (float, from the direct evaluation).
      witness_distorted: ``F(witness)``; witness_pixel: with ``K``; witness_in_image: that
        pixel lies inside the image rectangle.
      grid_min_det, grid_argmin, grid_points: dense-grid ``det J`` (central differences).
      crosscheck_ok: the grid agrees (no grid point with ``det J < 0`` when certified, the
        witness's ``det J ≤ 0`` within rounding when refuted).
      message: plain-language verdict.
    """

    model: str
    status: str
    certified: bool | None
    radius: float | None
    image_radius: float | None
    checks: tuple[ConditionCheck, ...]
    witness: tuple[float, float] | None
    witness_det: float | None
    witness_distorted: tuple[float, float] | None
    witness_pixel: tuple[float, float] | None
    witness_in_image: bool | None
    grid_min_det: float | None
    grid_argmin: tuple[float, float] | None
    grid_points: int
    crosscheck_ok: bool
    message: str

    @property
    def folds(self) -> bool:
        """The map is proven to fold (or have a pole) inside the disk."""
        return self.status in ("folds", "pole")

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form."""
        d = dataclasses.asdict(self)
        d["checks"] = [dataclasses.asdict(c) for c in self.checks]
        return d


def _radial(model: str) -> MapCertificate:
    return MapCertificate(model, "radial", None, None, None, (), None, None, None, None, None,
                          None, None, 0, True,
                          "radial map: det J = L·d(rL)/dr, decided by the radial certificate")


def certify_map(
    model: str,
    coeffs,
    radius: float,
    *,
    image_radius: float | None = None,
    n: int | None = None,
    m: int | None = None,
    camera_matrix=None,
    image_size=None,
    max_depth: int = MAX_DEPTH,
    force: bool = False,
) -> MapCertificate:
    """Certify the 2-D distortion map on the disk ``|(x, y)| ≤ radius``.

    Args:
      model, coeffs, n, m: as :func:`jaxcal.stability.diagnose` (OpenCV's order).
      radius: ``R``, in normalised undistorted coordinates.
      image_radius: ``ρ_c``: also prove ``|F| > ρ_c`` on the circle (the image disk covered).
      camera_matrix, image_size: only to report the witness's pixel and whether it is inside
        the image.
      max_depth: quadtree levels before "undecided".
      force: run the 2-D check on a radial map too (otherwise ``status = "radial"``).

    Returns:
      :class:`MapCertificate`. Example: ``certify_map("opencv5", [0, 0, 0.5, 0, 0], 0.6)``
      folds (``det J = (1 + y)(1 + 3y)`` on the y axis: zero at ``y = −1/3``).
    """
    spec = map_spec(model, coeffs, n, m)
    R = float(radius)
    if not (math.isfinite(R) and R > 0):
        raise InputError(f"radius must be a positive finite number, got {radius!r}")
    if spec is None or not (force or has_nonradial_terms(model, coeffs)):
        return _radial(model)
    U, V, W = map_polynomials(spec)
    checks: list[ConditionCheck] = []

    def run(name, poly, region, sufficient=False):
        out = prove_positive(poly, R, region, max_depth)
        if sufficient and out.status != "proved":  # a shortcut that does not apply, no more
            out = out._replace(status="not proved", witness=None)
        checks.append(ConditionCheck(name, region, out.status, poly.degree, out.boxes, out.depth,
                                     out.witness, None if out.status == "proved" else out.lowest,
                                     out.where))
        return out

    status, witness, P = "certified", None, None
    tilted = spec.opencv is not None and bool(np.any(spec.opencv[12:] != 0))
    if tilted:  # the map as evaluated (distortion, then tilt) also needs g > 0 before the tilt
        c = spec.opencv
        first = run("radial_denominator", _polynomial_of(_mul(_X, _X), [1.0, *c[5:8]]), "disk")
    if not tilted or first.status == "proved":
        first = run("denominator", W, "disk")
    if first.status != "proved":
        status, witness = ("pole", first.witness) if first.status == "refuted" else (
            "undecided", None)
    else:
        jac = None
        if spec.opencv is not None:  # the cheap sufficient condition first
            margins = _perturbation_polynomials(spec)
            if all(run(name, poly, "disk", True).status == "proved"
                   for name, poly in margins.items()):
                jac = first
        if jac is None:
            P = jacobian_numerator(U, V, W)
            jac = run("jacobian", P, "disk")
        if jac.status == "refuted":
            status, witness = "folds", jac.witness
        elif jac.status == "undecided":
            status = "undecided"
        else:
            for name, poly in boundary_polynomials(U, V, W, image_radius).items():
                if run(name, poly, "circle").status != "proved":
                    status = "boundary"
                    break
    # the polynomial whose sign a grid witness may prove: an undecided det J (W > 0 proven)
    # becomes a fold when some grid point has P ≤ 0, proven with the rounding bound
    refuted = {"folds": P, "pole": W, "undecided": P}.get(status)
    return _finish(model, spec, status, R, image_radius, tuple(checks), witness, refuted,
                   camera_matrix, image_size)


def _pixels(K, xd, yd) -> tuple[np.ndarray, np.ndarray]:
    Km = np.asarray(K, float)
    Km = Km if Km.shape == (3, 3) else _matrix(Km)
    return Km[0, 0] * xd + Km[0, 1] * yd + Km[0, 2], Km[1, 1] * yd + Km[1, 2]


def _in_image(u, v, size):
    return (u >= -0.5) & (u <= size[0] - 0.5) & (v >= -0.5) & (v <= size[1] - 0.5)


def _finish(model, spec, status, R, image_radius, checks, witness, refuted, K, size
            ) -> MapCertificate:
    g = np.linspace(-R, R, GRID_SIDE)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    inside = gx * gx + gy * gy <= R * R
    gx, gy = gx[inside], gy[inside]
    with np.errstate(all="ignore"):
        det = det_jacobian(spec, gx, gy)
    finite = np.isfinite(det)
    i = int(np.argmin(np.where(finite, det, np.inf))) if finite.any() else 0
    grid_min = float(det[i]) if finite.any() else math.nan
    scale = 1e-6 * max(1.0, float(np.max(np.abs(det[finite]))) if finite.any() else 1.0)
    w_det = w_d = w_px = w_in = None
    ok = True
    if status == "certified":
        ok = bool(finite.all()) and grid_min > -scale
    if refuted is not None:
        # a grid witness: the grid point nearest the axis where the polynomial is ≤ 0 (inside
        # the image first, with K and the image size), kept when proven ≤ 0 with the bound
        with np.errstate(all="ignore"):
            cand = np.flatnonzero(refuted(gx, gy) <= 0)
            key = gx[cand] ** 2 + gy[cand] ** 2
            if K is not None and size is not None:
                u, v = _pixels(K, *evaluate_map(spec, gx[cand], gy[cand]))
                key = key + np.where(_in_image(u, v, size), 0.0, 4 * R * R)
        for j in cand[np.argsort(key)][:16]:
            if upper_value(refuted, float(gx[j]), float(gy[j])) <= 0:
                witness = (float(gx[j]), float(gy[j]))
                status = "folds" if status == "undecided" else status
                break
    if witness is not None:
        with np.errstate(all="ignore"):
            w_det = float(det_jacobian(spec, *witness))
            xd, yd = evaluate_map(spec, *witness)
        w_d = (float(xd), float(yd))
        if status == "folds":
            ok = not (w_det > scale)
        if K is not None:
            u, v = _pixels(K, np.float64(w_d[0]), np.float64(w_d[1]))
            w_px = (float(u), float(v))
            if size is not None:
                w_in = bool(_in_image(u, v, size))
    msg = _message(status, R, image_radius, witness, w_det, w_px, w_in, checks)
    return MapCertificate(model, status, status == "certified", R, image_radius, checks, witness,
                          w_det, w_d, w_px, w_in, grid_min, (float(gx[i]), float(gy[i])),
                          int(gx.size), ok, msg)


def _matrix(v: np.ndarray) -> np.ndarray:
    fx, fy, cx, cy, s = (*v.reshape(-1), 0.0)[:5]
    return np.array([[fx, s, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _message(status, R, rc, witness, w_det, w_px, w_in, checks) -> str:
    disk = f"on the disk |p| ≤ {R:.6g}"
    if status == "certified":
        tail = f", covering the image (|F| > {rc:.6g} on its boundary)" if rc is not None else ""
        return f"2-D map certified {disk}: det J > 0, injective{tail}"
    if status in ("folds", "pole"):
        what = "det J" if status == "folds" else "the denominator W"
        where = ""
        if w_px is not None:
            where = f", pixel ({w_px[0]:.1f}, {w_px[1]:.1f})" + (
                " inside the image" if w_in else (" outside the image" if w_in is not None
                                                  else ""))
        return (f"2-D map {'folds' if status == 'folds' else 'has a pole'} {disk}: {what} ≤ 0 at "
                f"(x, y) = ({witness[0]:.6g}, {witness[1]:.6g}) (det J = {w_det:.4g}){where}")
    if status == "boundary":
        failed = next(c for c in checks if c.status != "proved" and c.region == "circle")
        meaning = {"outward": "F(p)·p > 0", "star": "the boundary curve simple (angle increasing)",
                   "covers": f"|F| > {rc:.6g} (the image covered)"}[failed.name]
        return (f"2-D map not certified {disk}: no fold, but {meaning} not proven on the circle "
                f"({failed.status})")
    failed = next((c for c in checks if c.status != "proved"), None)
    return f"2-D map not certified {disk}: undecided ({failed.name if failed else '?'})"


def image_radius_of(K, image_size, corners: str = "extent") -> float:
    """``ρ_c``: the largest normalised distorted radius ``|K⁻¹ q|`` of the image corners."""
    from jaxcal.stability.radius import _camera_matrix, image_corners

    Km = _camera_matrix(K)
    q = np.concatenate([image_corners(image_size, corners), np.ones((4, 1))], axis=1)
    u = np.linalg.solve(Km, q.T).T
    return float(np.max(np.hypot(u[:, 0], u[:, 1])))


def covering_radius(spec: MapSpec, image_radius: float, max_rounds: int = 60) -> tuple[float, bool]:
    """``(R, reached)``: a disk radius whose boundary maps just outside the image disk,
    ``(1 + m) ρ_c ≤ min_φ |F(R e^{iφ})| ≤ (1 + 3m) ρ_c`` (``m`` = :data:`COVER_MARGIN`) on a
    dense sample of the circle — a float search (a fixed-point iteration on ``R``); the
    certificate then proves ``|F| > ρ_c`` on the circle. ``reached`` False: ``|F|`` on the
    circle stopped growing first (the map cannot cover the image); ``R`` is then the radius
    with the largest ``min |F|`` found."""
    phi = np.linspace(0.0, 2 * math.pi, BOUNDARY_SAMPLES, endpoint=False)
    c, s = np.cos(phi), np.sin(phi)
    lo_t, hi_t = (1 + COVER_MARGIN) * image_radius, (1 + 3 * COVER_MARGIN) * image_radius
    R, prev = image_radius, None
    seen: list[tuple[float, float]] = []
    for _ in range(max_rounds):
        with np.errstate(all="ignore"):
            xd, yd = evaluate_map(spec, R * c, R * s)
        rad = np.hypot(xd, yd)
        low = float(np.min(rad)) if np.all(np.isfinite(rad)) else -math.inf
        if lo_t <= low <= hi_t:
            return R, True
        if low <= 0 or (prev is not None and R > prev[0] and low <= prev[1]):
            break
        seen.append((R, low))
        prev = (R, low)
        R *= min(2.0, max(0.5, (1 + 2 * COVER_MARGIN) * image_radius / low))
    ok = [r for r, v in seen if v >= lo_t]
    if ok:
        return min(ok), True
    return (max(seen, key=lambda rv: rv[1])[0] if seen else R), False


def certify_map_on_image(
    model: str,
    coeffs,
    camera_matrix,
    image_size,
    *,
    corners: str = "extent",
    n: int | None = None,
    m: int | None = None,
    max_depth: int = MAX_DEPTH,
    force: bool = False,
) -> MapCertificate:
    """:func:`certify_map` on the disk whose image covers the whole image.

    ``ρ_c`` = the image corners' largest ``|K⁻¹ q|`` (:func:`image_radius_of`; ``corners`` as
    :func:`jaxcal.stability.image_corners`), ``R`` from :func:`covering_radius`; certified
    means every pixel has exactly one undistorted point in the disk, with ``det J > 0``.
    """
    spec = map_spec(model, coeffs, n, m)
    if spec is None or not (force or has_nonradial_terms(model, coeffs)):
        return _radial(model)
    rc = image_radius_of(camera_matrix, image_size, corners)
    R, _ = covering_radius(spec, rc)
    return certify_map(model, coeffs, R, image_radius=rc, n=n, m=m, camera_matrix=camera_matrix,
                       image_size=image_size, max_depth=max_depth, force=force)


def certify_calibration(
    model: str,
    intrinsics,
    coeffs,
    image_size,
    r_max: float,
    *,
    whole_image: bool = True,
    n: int | None = None,
    m: int | None = None,
) -> MapCertificate:
    """The 2-D certificate of a calibrated camera, as :func:`jaxcal.stability.calibrate_stable`
    records it: on the disk covering the image (:func:`certify_map_on_image`). With a radius
    the user chose (``whole_image`` False, ``r_max`` in the undistorted radius), on the smaller
    of the two regions: the disk covering the image when it lies inside ``|p| ≤ r_max``,
    else the user's disk ``|p| ≤ r_max`` (no coverage; as the radial certificate, which
    certifies that radius only). ``intrinsics``: ``fx fy cx cy [s]`` or a 3×3 ``K``. Models
    whose argument is not the undistorted radius (``fisheye``, ``division``) and radial maps
    give ``status = "radial"``."""
    if whole_image:
        return certify_map_on_image(model, coeffs, intrinsics, image_size, n=n, m=m)
    spec = map_spec(model, coeffs, n, m)
    if radial_family(model, n, m).argument != "r" or spec is None or not has_nonradial_terms(
            model, coeffs):
        return _radial(model)
    rc = image_radius_of(intrinsics, image_size)
    R, reached = covering_radius(spec, rc)
    kw = dict(n=n, m=m, camera_matrix=intrinsics, image_size=image_size)
    if reached and R <= r_max:
        return certify_map(model, coeffs, R, image_radius=rc, **kw)
    return certify_map(model, coeffs, r_max, **kw)


__all__ = [
    "ConditionCheck",
    "IPoly",
    "MapCertificate",
    "MapSpec",
    "boundary_polynomials",
    "certify_calibration",
    "certify_map",
    "certify_map_on_image",
    "covering_radius",
    "det_jacobian",
    "evaluate_map",
    "has_nonradial_terms",
    "image_radius_of",
    "jacobian_numerator",
    "map_polynomials",
    "map_spec",
    "prove_positive",
    "upper_value",
    "tilt_matrix",
]
