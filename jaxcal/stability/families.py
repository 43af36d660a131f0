"""Radial parts of the camera models, as plain polynomials.

Every radial model of ``docs/conventions.md`` is described here by a static
:class:`RadialFamily` and its radial coefficient vector ``(a1 … an, b1 … bm)``:

    f(t) = 1 + a1 t + … + an tⁿ,   g(t) = 1 + b1 t + … + bm tᵐ,   t = x (variable "r") or x²
    (variable "r2"),

where ``x`` is the family's radial *argument* and the radial map is ``x ↦ x·f/g``:

| model | argument x | variable | radial map | radial coefficients from the model vector |
|---|---|---|---|---|
| ``pinhole`` | r | r | ``r_d = r`` | none (n = m = 0) |
| ``rational-r`` (n, m) | r | r | ``r_d = r f(r)/g(r)`` | the whole vector |
| ``rational-r2`` (n, m) | r | r2 | ``r_d = r f(r²)/g(r²)`` | the whole vector |
| ``polynomial-r``/``-r2`` (n) | r | r / r2 | m = 0 | the whole vector |
| ``opencv4`` | r | r2 | n = 2, m = 0 | ``k1 k2`` |
| ``opencv5`` | r | r2 | n = 3, m = 0 | ``k1 k2 k3`` |
| ``opencv8/12/14`` | r | r2 | n = m = 3 | ``k1 k2 k3``, ``k4 k5 k6`` |
| ``division`` (λ) | r_d | r2 | ``r = r_d / (1 + λ r_d²)`` (inverse map) | ``b1 = λ`` (m = 1) |
| ``fisheye`` | θ | r2 | ``θ_d = θ f(θ²)`` | ``k1 … k4`` (n = 4, m = 0) |

(``r``: undistorted normalised radius; ``r_d``: distorted normalised radius; ``θ``: off-axis
angle, radians.) For the division model the certified map is the undistortion
``r_d ↦ r``: it is certified on ``[0, r̄_d]``, with ``r̄_d`` the distorted radius of the image
corners. The tangential, thin-prism and tilt terms of the OpenCV models are not radial; the
radial certificate concerns ``L = f/g`` only.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from jaxcal._errors import InputError

Variable = Literal["r", "r2"]
Argument = Literal["r", "r_d", "theta"]

_OPENCV_NUM = (0, 1, 4)  # k1 k2 k3 in k1 k2 p1 p2 k3 k4 k5 k6 …
_OPENCV_DEN = (5, 6, 7)  # k4 k5 k6
_OPENCV_LEN = {"opencv4": 4, "opencv5": 5, "opencv8": 8, "opencv12": 12, "opencv14": 14}
_FREE_DEGREES = ("rational-r", "rational-r2", "polynomial-r", "polynomial-r2")
_FIXED = {  # model: (n, m, variable, argument) of the families with fixed degrees
    "pinhole": (0, 0, "r", "r"),
    **{  # OpenCV: k1 k2 (k3 from 5 entries), k4 k5 k6 from 8 entries
        name: (2 if ln == 4 else 3, 3 if ln >= 8 else 0, "r2", "r")
        for name, ln in _OPENCV_LEN.items()
    },
    "division": (0, 1, "r2", "r_d"),
    "fisheye": (4, 0, "r2", "theta"),
}
MODEL_NAMES = ("pinhole", *_FREE_DEGREES, *_OPENCV_LEN, "division", "fisheye")


@dataclasses.dataclass(frozen=True)
class RadialFamily:
    """Static description of a radial model: which polynomials, in which variable.

    Attributes:
      name: model name (``docs/conventions.md``).
      n: numerator degree in the variable ``t``.
      m: denominator degree in ``t`` (0: polynomial model, ``g = 1``).
      variable: ``"r"`` (``t = x``) or ``"r2"`` (``t = x²``).
      argument: what ``x`` is: ``"r"`` (undistorted normalised radius), ``"r_d"`` (distorted
        normalised radius, division model) or ``"theta"`` (off-axis angle, fisheye).
    """

    name: str
    n: int
    m: int
    variable: Variable
    argument: Argument

    @property
    def power(self) -> int:
        """``t = x^power``."""
        return 2 if self.variable == "r2" else 1

    @property
    def n_radial(self) -> int:
        """Number of radial coefficients ``n + m``."""
        return self.n + self.m

    @property
    def pinhole(self) -> bool:
        """Whether the argument is the pinhole-plane radius (bounded by tan 90° = ∞)."""
        return self.argument == "r"


def radial_family(model: str, n: int | None = None, m: int | None = None) -> RadialFamily:
    """The :class:`RadialFamily` of a model name.

    Args:
      model: a name of ``docs/conventions.md`` (see :data:`MODEL_NAMES`).
      n, m: degrees for ``rational-*`` (default 3, 3) and ``polynomial-*`` (n, default 3;
        m must be 0 or None); ignored-if-None for the fixed families, which reject other values.
    """
    if model in _FIXED:
        fam = RadialFamily(model, *_FIXED[model])
        if (n is not None and n != fam.n) or (m is not None and m != fam.m):
            raise InputError(f"{model} has fixed degrees n={fam.n}, m={fam.m}; got n={n}, m={m}")
        return fam
    if model not in _FREE_DEGREES:
        raise InputError(f"model must be one of {MODEL_NAMES}, got {model!r}")
    if model.startswith("polynomial"):
        if m not in (None, 0):
            raise InputError(f"m must be 0 for {model}, got {m}")
        m = 0
    var: Variable = "r2" if model.endswith("r2") else "r"
    fam = RadialFamily(model, int(3 if n is None else n), int(3 if m is None else m), var, "r")
    if fam.n < 0 or fam.m < 0 or fam.n + fam.m == 0:
        raise InputError(
            f"degrees of {model} must be non-negative and not both 0, got n={fam.n}, m={fam.m}"
        )
    return fam


def model_length(model: str, family: RadialFamily) -> int:
    """Length of the model's full coefficient vector."""
    if model in _OPENCV_LEN:
        return _OPENCV_LEN[model]
    return family.n_radial


def radial_indices(model: str, family: RadialFamily) -> np.ndarray:
    """Positions of ``(a1 … an, b1 … bm)`` in the model's full coefficient vector."""
    if model in _OPENCV_LEN:
        idx = _OPENCV_NUM[: family.n] + (_OPENCV_DEN if family.m else ())
        return np.array(idx, dtype=int)
    return np.arange(family.n_radial)


def radial_coefficients(model: str, coeffs, n: int | None = None, m: int | None = None):
    """``(family, k)`` with ``k = (a1 … an, b1 … bm)`` taken from the model's coefficients.

    Args:
      model: model name.
      coeffs: (model_length,) the model's coefficient vector in the order of
        ``docs/conventions.md`` (OpenCV's order for ``opencv*``). For ``opencv8`` a 14-vector
        as OpenCV returns it is accepted when its trailing entries are the prism/tilt terms.
    """
    fam = radial_family(model, n, m)
    c = np.asarray(coeffs, dtype=float).reshape(-1)
    need = model_length(model, fam)
    if model in _OPENCV_LEN:
        if c.size < need:
            raise InputError(f"coeffs for {model} must have at least {need} entries, got {c.size}")
    elif c.size != need:
        raise InputError(
            f"coeffs for {model} (n={fam.n}, m={fam.m}) must have {need} entries, got {c.size}"
        )
    if not np.all(np.isfinite(c)):
        raise InputError(f"coeffs must be finite, got {c.tolist()}")
    return fam, c[radial_indices(model, fam)]


def variable_polynomials(family: RadialFamily, k) -> tuple[np.ndarray, np.ndarray]:
    """``(F, G)``: ascending coefficients of ``f``, ``g`` in the family's variable ``t``."""
    k = np.asarray(k, dtype=float)
    F = np.concatenate([[1.0], k[: family.n]])
    G = np.concatenate([[1.0], k[family.n : family.n + family.m]])
    return F, G


def to_argument(coeffs_t: np.ndarray, power: int) -> np.ndarray:
    """Coefficients in ``x`` of a polynomial given in ``t = x^power`` (ascending)."""
    coeffs_t = np.asarray(coeffs_t, dtype=float)
    out = np.zeros(power * (len(coeffs_t) - 1) + 1)
    out[::power] = coeffs_t
    return out


def radial_polynomials(
    model: str, coeffs, n: int | None = None, m: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(f, g)``: ascending coefficients in the radial argument ``x`` (r, r_d or θ).

    ``L(x) = f(x)/g(x)``; e.g. ``opencv8``: ``f = [1, 0, k1, 0, k2, 0, k3]``,
    ``g = [1, 0, k4, 0, k5, 0, k6]``; ``rational-r``: ``f = [1, a1 … an]``; ``division``:
    ``f = [1]``, ``g = [1, 0, λ]`` in ``r_d``; ``fisheye``: ``f = [1, 0, k1, 0, k2, 0, k3, 0, k4]``
    in θ.
    """
    fam, k = radial_coefficients(model, coeffs, n, m)
    F, G = variable_polynomials(fam, k)
    return to_argument(F, fam.power), to_argument(G, fam.power)
