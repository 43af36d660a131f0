"""A light Gaussian prior on the rational distortion coefficients (well-posing the valley).

A rational radial model ``L = (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)``
(OpenCV's ``CALIB_RATIONAL_MODEL``, ``opencv8`` and above) or ``f/g`` of
:class:`jaxcal.models.lens.RationalRadial` is nearly unchanged when numerator and denominator
are multiplied by the same factor ``1 + c r²``: on the radii a board covers, the least-squares
cost has a long, almost flat valley along which the coefficients grow together (to 1e4–1e5)
while the reprojection error falls by a fraction of a pixel's thousandth. Levenberg–Marquardt
walks it in hundreds of short steps. The prior adds the residuals

    ``r_prior,i = √(λ·N) · c_i``     (pixels; N = points used, c_i the rational coefficients)

to the least-squares problem (the zero-mean Gaussian prior ``c_i ~ N(0, σ²/(λN))`` for
image noise σ, i.e. Tikhonov regularisation; Tikhonov & Arsenin 1977, "Solutions of Ill-Posed
Problems"). Scaling by N keeps the prior's share of the cost independent of the number of
points, ``λ Σ c_i² / (2 σ²)`` relative to the data term ``N σ²`` (two residuals per point),
as mrcal's regularisation does (Kogan, mrcal documentation, "Regularization"). It depends on the
shared parameters only, so the structured LM adds it to the intrinsic block of the reduced
system (``global_res_fn`` of :func:`jaxcal.calib.lm.normal_blocks`: ``U += JgᵀJg``,
``gθ += Jgᵀ rg``); the poses' blocks are untouched.

The penalised coefficients (:func:`prior_mask`): OpenCV's radial ``k1…k6`` when the model has
the rational denominator (tangential, thin-prism and tilt terms are free), all ``a``/``b``
coefficients of a rational model with a denominator; none otherwise (polynomial models have no
valley). The strength λ and the measurements that chose it are in ``docs/batch.md``
("The rational valley", ``benchmarks/bench_prior.py``). The reported RMS and per-view errors
are those of the image residuals alone; the covariance (from the reduced matrix) includes the
prior's information.

What the prior gives up: on the benchmark's rational fleets the unregularised optimum of most
cameras is a lens map with a pole–zero pair inside the field (the denominator's minimum over
the covered radii ~1e-4, a near-root of the numerator at the same radius), 0.1–0.5 % lower in
RMS than the prior's bounded solution for a third of the cameras; the prior keeps the
denominator near 1 and the solve at ~14 steps instead of 50–1000. It is off by default because
its fits are not OpenCV's ``calibrateCamera`` fits (``docs/batch.md``, "Why not on by default").
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcal._errors import InputError
from jaxcal.calib import core
from jaxcal.models import LensModel

DEFAULT_STRENGTH = 1e-6  # λ of ``prior=True``: see docs/batch.md, "The rational valley"
# (the smallest strength of the measured sweep at which no camera of the fleets needs more than
# ~80 LM steps). Off unless asked for: results of rational fits stay those of the plain
# least-squares problem (OpenCV's ``calibrateCamera``); docs/batch.md says what it costs and gains.
OPENCV_RATIONAL = ("k1", "k2", "k3", "k4", "k5", "k6")


def is_rational(model: LensModel) -> bool:
    """Whether ``model`` has a rational radial term (a denominator): the valley exists."""
    if model.family == "opencv":
        return "k4" in model.coeff_names
    if model.family == "rational":
        return getattr(model, "den_degree", 0) > 0
    return False


def prior_mask(model: LensModel) -> np.ndarray:
    """(P,) 1.0 on the penalised coefficients of ``model`` (``P = 5 + n_coeffs``), else 0."""
    names = model.coeff_names
    m = np.zeros(5 + len(names))
    if not is_rational(model):
        return m
    for i, n in enumerate(names):
        if model.family == "rational" or n in OPENCV_RATIONAL:
            m[5 + i] = 1.0
    return m


def resolve_strength(model: LensModel, prior: bool | float | None) -> float:
    """λ for a fit: ``True`` → :data:`DEFAULT_STRENGTH` for a rational model (0 otherwise),
    ``None`` or ``False`` → 0 (the default: no prior), a number → that λ (≥ 0; 0 for a
    model without a rational term, :func:`is_rational`).

    Raises:
      InputError: a negative, non-finite or non-numeric value.
    """
    if prior is True:
        return DEFAULT_STRENGTH if is_rational(model) else 0.0
    if prior is None or prior is False:
        return 0.0
    try:
        lam = float(prior)
    except (TypeError, ValueError):
        raise InputError(
            f"prior: expected a bool, None or a strength >= 0, got {prior!r}"
        ) from None
    if not (math.isfinite(lam) and lam >= 0):
        raise InputError(f"prior: expected a strength >= 0, got {prior!r}")
    return lam if is_rational(model) else 0.0


def prior_scale(model: LensModel, strength: float) -> np.ndarray:
    """(P,) ``√λ`` on the penalised coefficients: the argument of :func:`prior_term`."""
    return math.sqrt(strength) * prior_mask(model)


def prior_term(scale: Array, weights: Array) -> tuple[Array, Array]:
    """``(mean, weight)`` (P,) of :func:`jaxcal.calib.core.refine`'s prior for the point
    weights (V, N) of one problem: mean 0, weight ``scale·√N`` with N the points of weight > 0
    (traced; the prior residuals are ``weight·θ``, pixels)."""
    n = jnp.sum(weights > 0).astype(scale.dtype)
    return jnp.zeros_like(scale), scale * jnp.sqrt(n)


@functools.cache
def jitted_fit(model: LensModel, with_theta0: bool = False):
    """:func:`jaxcal.calib.core.jitted_fit` with the prior: the last argument is the
    :func:`prior_scale` (P,) (after ``theta0`` when ``with_theta0``)."""

    def fit(o, q, w, s, tie, a, opt, *rest):
        th0 = rest[0] if with_theta0 else None
        return core.fit_arrays(model, o, q, w, s, tie, a, opt, th0, prior=prior_term(rest[-1], w))

    return jax.jit(fit)


@functools.cache
def jitted_refine(model: LensModel):
    """:func:`jaxcal.calib.core.jitted_refine` with the prior (its :func:`prior_scale` (P,)
    after the options)."""
    return jax.jit(
        lambda th, R, t, o, q, w, tie, opt, scale, resume=None: core.refine(
            model, th, R, t, o, q, w, tie, opt, resume, prior=prior_term(scale, w)
        )
    )
