"""The prior on the rational coefficients (jaxcal.calib.prior): which coefficients, the option's
validation, the record in fit_config, and that the prior fit minimises the penalised cost."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal._errors import InputError
from jaxcal.calib import calibrate, prior
from jaxcal.calib.config import FitConfig
from jaxcal.calib.synthetic import synthetic_problem
from jaxcal.models import make_camera, model_from_name

SIZE = (640, 480)
K = [[600.0, 0.0, 330.0], [0.0, 605.0, 245.0], [0.0, 0.0, 1.0]]
COEFFS = [-0.05, -0.10, 0.001, -0.0005, 0.01, 0.23, -0.05, 0.02]  # opencv8, rational


def test_mask_covers_the_rational_coefficients_only():
    m8 = prior.prior_mask(model_from_name("opencv8"))
    names = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
    assert [n for n, v in zip(names, m8[5:], strict=True) if v] == ["k1", "k2", "k3", "k4",
                                                                      "k5", "k6"]
    assert not m8[:5].any()
    assert prior.prior_mask(model_from_name("opencv14"))[13:].sum() == 0  # prism, tilt free
    assert prior.prior_mask(model_from_name("rational-r"))[5:].all()
    for name in ("opencv5", "polynomial-r", "fisheye", "division"):
        assert not prior.prior_mask(model_from_name(name)).any()


def test_strength_option():
    m8, m5 = model_from_name("opencv8"), model_from_name("opencv5")
    assert prior.resolve_strength(m8, None) == 0.0  # default: off
    assert prior.resolve_strength(m8, False) == 0.0
    assert prior.resolve_strength(m8, True) == prior.DEFAULT_STRENGTH
    assert prior.resolve_strength(m8, 1e-5) == 1e-5
    assert prior.resolve_strength(m5, True) == 0.0
    for bad in (-1.0, float("nan"), "strong"):
        with pytest.raises(InputError, match="prior"):
            prior.resolve_strength(m8, bad)
    c = FitConfig(prior=1e-6)
    assert FitConfig.from_dict(c.to_dict()) == c and c.to_dict()["prior"] == 1e-6
    assert FitConfig.from_dict({}).prior == 0.0  # files written before the option
    with pytest.raises(InputError, match="prior"):
        FitConfig(prior=-1e-3)


@pytest.fixture(scope="module")
def fitted():
    model = model_from_name("opencv8")
    sp = synthetic_problem(make_camera(model, K, COEFFS), SIZE, n_views=12, board=(9, 6),
                           seed=3, noise_px=0.2)
    lam = 1e-4  # stronger than the default: the prior's pull is well above the solver's tolerance
    cal = calibrate(sp.object_points, sp.image_points, SIZE, model, prior=lam)
    return model, sp, lam, cal


def test_prior_fit_minimises_the_penalised_cost(fitted):
    """Independent check of the objective: the gradient of ½Σ|r|² + ½λNΣk² (reprojection
    through the model, written here) vanishes at the returned parameters and poses."""
    model, sp, lam, cal = fitted
    assert cal.status == "converged" and cal.config.prior == lam
    O = jnp.asarray(np.stack(sp.object_points))  # (V, N, 3): every view sees the whole board
    Q = jnp.asarray(np.stack(sp.image_points))
    n = O.shape[0] * O.shape[1]
    mask = jnp.asarray(prior.prior_mask(model))
    theta = jnp.concatenate([jnp.asarray(cal.camera.intrinsics), jnp.asarray(cal.camera.coeffs)])
    rv, tv = jnp.asarray(cal.rvecs), jnp.asarray(cal.tvecs)

    def rodrigues(w):
        a = jnp.linalg.norm(w)
        k = w / a
        Kx = jnp.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        return jnp.eye(3) + jnp.sin(a) * Kx + (1 - jnp.cos(a)) * Kx @ Kx

    def view_cost(th, w, t, o, q):
        p = o @ rodrigues(w).T + t[None, :]
        pd = model.distort_ray(th[5:], p)
        u = th[0] * pd[:, 0] + th[4] * pd[:, 1] + th[2]
        v = th[1] * pd[:, 1] + th[3]
        return 0.5 * jnp.sum((u - q[:, 0]) ** 2 + (v - q[:, 1]) ** 2)

    def cost(th, rv, tv):
        data = jnp.sum(jax.vmap(view_cost, in_axes=(None, 0, 0, 0, 0))(th, rv, tv, O, Q))
        return data + 0.5 * lam * n * jnp.sum((mask * th) ** 2)

    g = jax.jit(jax.grad(cost))(theta, rv, tv)  # one compiled program, not op by op
    g_prior = lam * n * mask * theta  # the prior's own pull: what must be balanced
    free = np.ones(theta.size, bool)
    free[4] = False  # skew fixed
    assert np.max(np.abs(g_prior[free])) > 1e-2
    np.testing.assert_array_less(np.abs(np.asarray(g)[free]), 1e-4 * np.max(np.abs(g_prior)))
    # the RMS is that of the image residuals alone, above the unpenalised fit's: the same
    # compiled program with a strength of no consequence (λ·N·|k|² ~ 1e-290 px²) is the
    # unpenalised least-squares fit, without compiling the plain program in this file
    plain = calibrate(sp.object_points, sp.image_points, SIZE, model, prior=1e-300)
    assert plain.config.prior == 1e-300
    assert plain.rms_px <= cal.rms_px <= 1.01 * plain.rms_px
    assert np.sum(np.asarray(cal.camera.coeffs)[mask[5:] > 0] ** 2) < np.sum(
        np.asarray(plain.camera.coeffs)[mask[5:] > 0] ** 2
    )
