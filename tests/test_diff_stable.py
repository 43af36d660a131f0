"""Implicit gradients of the certified-stable calibration through its active constraints.

Two small synthetic cases where the unconstrained opencv5 fit is not certified, so the stable
solve (:func:`jaxcal.stability.pipeline.calibrate_stable`, constraints ``stable``) ends on the
boundary: the injectivity constraint touches zero at the **end** of the interval (a wide
equidistant lens seen in the central half of the image) or at an **interior** point (a lens
whose injectivity polynomial nearly has a double root inside the interval). The polish
(:func:`jaxcal.diff.stable.polish_stable`) is checked against the exact certificate
(:func:`jaxcal.stability.diagnose`: certified, and its minimum of the active polynomial sits at
the touching point), and the implicit gradients against central differences of re-running the
whole polish (Newton on the KKT system) from the same stable start, on perturbed image points.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal import InputError
from jaxcal.calib import tie_matrix
from jaxcal.calib.synthetic import synthetic_problem
from jaxcal.diff.stable import (
    NEWTON_ITERS,
    jitted_stable_kkt,
    polish_stable,
    prepare_kkt,
    stable_kkt,
)
from jaxcal.models import make_camera, model_from_name
from jaxcal.stability import diagnose
from jaxcal.stability.pipeline import calibrate_stable

SIZE = (640, 480)
MODEL = "opencv5"
RTOL = 1e-4  # tolerance: gradient vs central differences
COL_FLOOR = 1e-3  # entries below this fraction of the largest are compared absolutely
H_DIRECTION = 1e-3  # px, step along a random direction of all corners (truncation ~5e-6)
H_CORNER = 1e-2  # px, step on one corner
KKT_TOL = 1e-12  # |ĥ| at the touching point after polishing (normalised polynomial)
TOUCH_TOL = 1e-6  # diagnose's argmin of the active polynomial vs the touching point (x units)


def _endpoint_case():
    """Equidistant lens, ~113° diagonal, 4 views in the central half: the opencv5 fit folds
    over beyond the data; certified on [0, 2]."""
    rng = np.random.default_rng(3)
    fov = math.radians(rng.uniform(110.0, 140.0))
    f = math.hypot(*SIZE) / 2 / (fov / 2)
    K = np.array([[f, 0.0, (SIZE[0] - 1) / 2], [0.0, f, (SIZE[1] - 1) / 2], [0.0, 0.0, 1.0]])
    cam = make_camera(model_from_name("fisheye"), K, np.zeros(4))
    prob = synthetic_problem(cam, SIZE, n_views=4, region=0.5, noise_px=0.3, seed=3,
                             board=(6, 4))
    return prob, 2.0


def _interior_case():
    """opencv5 lens with injectivity polynomial ``h(t) = (1 − t)²(1 + t/2) + 0.002 t`` (t = r²):
    injective, but nearly folding at r = 1; certified on [0, 1.35] (the corners are at r ≈ 1.30)."""
    b, eps = 0.5, 0.002
    coeffs = [(b - 2 + eps) / 3, (1 - 2 * b) / 5, 0.0, 0.0, b / 7]
    f = 400 / 0.65
    cam = make_camera(model_from_name(MODEL), intrinsics=[f, f, 319.5, 239.5, 0.0],
                      coeffs=coeffs)
    prob = synthetic_problem(cam, SIZE, n_views=4, region=1.0, noise_px=0.3, seed=0,
                             board=(6, 4))
    return prob, 1.35


CASES = {"endpoint": _endpoint_case, "interior": _interior_case}


@pytest.fixture(scope="module", params=list(CASES))
def case(request):
    prob, r_max = CASES[request.param]()
    cal = calibrate_stable(prob.object_points, prob.image_points, SIZE, MODEL, r_max=r_max)
    res = polish_stable(cal, prob.object_points, prob.image_points)
    return request.param, prob, cal, res


def test_polish_is_a_certified_kkt_point_with_an_active_constraint(case):
    name, _, cal, res = case
    info = cal.extras["stability"]
    assert not info["unconstrained_certified"]  # the constraint binds
    assert info["method"] == "warm start + AL refinement"
    # the radial certificate holds (checked exactly below); the whole verdict also needs the
    # 2-D map, which the radial constraints do not control: in the interior case the tangential
    # terms fitted to the noise fold it inside the image, and the verdict says so
    m2 = info["map2d"]
    assert info["certified"] == (m2 is None or m2["certified"] is not False)
    if name == "endpoint":
        assert info["certified"]
    assert len(res.active) == 1 and not res.dropped
    a = res.active[0]
    assert a.constraint == "injective" and a.interior == (name == "interior")
    sol = res.solution
    assert res.converged and res.multipliers_ok and float(sol.multipliers[0]) > 0
    assert abs(float(sol.constraint_values[0])) < KKT_TOL
    # the polished point is the optimum the AL refinement approaches from inside
    assert res.rms_px <= res.start_rms_px * (1 + 1e-12)
    # independent exact certificate of the polished coefficients; the minimum of the active
    # polynomial is tiny (the margin) and sits at the touching point
    d = diagnose(MODEL, sol.theta[5:], info["r_max"], info["constraints"])
    assert d.stable and res.certified and res.covers_image == info["covers_image"]
    c = d.check("injective")
    assert 0 < c.min_reduced < 1e-5
    assert abs(c.argmin_reduced - float(sol.touch_x[0])) < TOUCH_TOL, (c.argmin_reduced,
                                                                        sol.touch_x)


def _outputs(sol):
    """fx, fy, cx, cy, the 5 coefficients, a pose, the touching point, μ, RMS, ĥ(touch)."""
    return jnp.concatenate([sol.theta[jnp.array([0, 1, 2, 3, 5, 6, 7, 8, 9])], sol.rvecs[1],
                            sol.tvecs[2], sol.touch_x, sol.multipliers, sol.rms_px[None],
                            sol.constraint_values])


def _assert_close(grad, fd, what):
    floor = COL_FLOOR * np.max(np.abs(fd))
    bad = np.abs(grad - fd) > RTOL * np.maximum(np.abs(fd), floor)
    assert not bad.any(), f"{what}: rows {np.flatnonzero(bad)}: {grad[bad]} vs {fd[bad]}"


def _outputs_at(prob, data, q):
    return _outputs(stable_kkt(prob, data._replace(image_points=q)))


# jax.vmap of jax.jacrev over a batch of data sets; the problem is an argument (not a closure
# constant), and whether a touching point is interior is data, so both cases share one program
_batched_jacobian = jax.jit(jax.vmap(jax.jacrev(_outputs_at, argnums=2), in_axes=(None, None, 0)))


def test_gradient_wrt_image_points(case):
    """jax.vmap(jax.jacrev) of every output over two data sets (the stable start's and a
    perturbed one, same active set), against central differences of the whole polish from the
    stable start: along a random direction of all corners, and on two single corners."""
    name, _, _, res = case
    prob, data = res.problem, res.data
    q = np.asarray(data.image_points)
    w = np.asarray(data.weights)[..., None]
    # the program polish_stable compiled (its max_iter: jitted_stable_kkt() would be another
    # cache entry of functools.cache, so another jit and another compilation)
    polish = jitted_stable_kkt(NEWTON_ITERS)

    def rerun(q):
        return np.asarray(_outputs(polish(prob, data._replace(image_points=jnp.asarray(q)))))

    rng = np.random.default_rng(7)
    q2 = q + 0.05 * rng.normal(size=q.shape) * w
    J = np.asarray(_batched_jacobian(prob, data, jnp.asarray(np.stack([q, q2]))))
    for b, qb in enumerate([q, q2]):
        d = rng.normal(size=q.shape) * w
        g = np.einsum("kvnc,vnc->k", J[b], d)
        fd = (rerun(qb + H_DIRECTION * d) - rerun(qb - H_DIRECTION * d)) / (2 * H_DIRECTION)
        assert np.abs(fd[:4]).max() > 1e-1  # the corners do move the intrinsics
        _assert_close(g[:-1], fd[:-1], f"{name}[{b}]: d/d image points along a random direction")
        # the active constraint stays active to first order: dĥ(s*) = 0
        assert abs(g[-1]) < 1e-9 * np.abs(g).max()
    for idx in [(0, 0, 0), (2, 17, 1)]:
        e = np.zeros_like(q)
        e[idx] = H_CORNER
        fd = (rerun(q + e) - rerun(q - e)) / (2 * H_CORNER)
        _assert_close(J[0][(slice(None),) + idx][:-1], fd[:-1], f"{name}: d/d image point {idx}")


def test_bad_input_rejected(case):
    _, prob, cal, _ = case
    with pytest.raises(InputError, match="calibrate_stable"):
        polish_stable(dataclasses.replace(cal, extras={}), prob.object_points, prob.image_points)
    model = model_from_name(MODEL)
    tie = tie_matrix(model, ("skew",))[0]
    with pytest.raises(InputError, match="theta"):
        prepare_kkt(model, np.zeros(4), np.eye(3)[None], np.zeros((1, 3)), tie, 1.0)
    with pytest.raises(InputError, match="tie"):
        prepare_kkt(model, np.zeros(10), np.eye(3)[None], np.zeros((1, 3)), tie[:5], 1.0)
