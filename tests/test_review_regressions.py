"""Regression tests for bugs found in review of the certificate and covariance modules.

Each test holds a small counterexample that the code got wrong before its fix.
"""

import math

import numpy as np
import pytest

from jaxcal._errors import InputError
from jaxcal.stability.map2d import IPoly, prove_positive


def _x_only(coeffs) -> IPoly:
    """``Σ c_i x^i`` (degree 0 in y) as an exact :class:`IPoly`."""
    mid = np.asarray(coeffs, float)[:, None]
    return IPoly(mid, np.zeros_like(mid))


def test_circle_proof_of_a_polynomial_in_x_alone_covers_all_of_the_circle():
    # p = x² − 0.01 is negative on the unit circle near (0, ±1): at x = 0.05, y = √(1 − x²)
    # (exact reference value x² − 0.01 = −0.0075). A polynomial in x alone was checked only on
    # the quadtree boxes meeting the circle *on the x axis* (t = 0), i.e. near x = ±R, and was
    # "proved" positive on the circle.
    p = _x_only([-0.01, 0.0, 1.0])
    x = 0.05
    assert x * x - 0.01 < 0 and math.hypot(x, math.sqrt(1 - x * x)) == pytest.approx(1.0)
    assert prove_positive(p, 1.0, "circle").status != "proved"
    assert prove_positive(p, 1.0, "disk").status == "refuted"
    # and a polynomial in x alone that is positive on [−R, R] is still proved on the circle
    assert prove_positive(_x_only([0.01, 0.0, 1.0]), 1.0, "circle").status == "proved"


def test_residual_covariances_rejects_an_unknown_setup_and_mismatched_sides():
    from jaxcal.handeye import weights

    eye = np.broadcast_to(np.eye(4), (3, 4, 4))
    # "eye_to_hand" (underscore) used to be silently taken as eye-in-hand
    with pytest.raises(InputError, match="setup"):
        weights.residual_covariances(np.eye(4), np.eye(4), eye, eye, "eye_to_hand",
                                     np.eye(6))
    with pytest.raises(InputError, match="A_prime, B_prime"):
        weights.residual_covariances(np.eye(4), np.eye(4), eye, eye[:2], "eye-in-hand",
                                     np.eye(6))
    with pytest.raises(InputError, match="setup"):
        weights.refine_weighted(np.eye(4), np.eye(4), eye, eye, "eye to hand", np.eye(6))
