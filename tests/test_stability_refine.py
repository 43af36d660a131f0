"""The augmented-Lagrangian refinement of :mod:`jaxcal.stability.refine`, checked from inside.

One small case (the endpoint case of ``tests/test_diff_stable.py``: an equidistant lens, 4
views of a 6×4 board in the central half of the image, fitted with ``opencv5`` on ``[0, 2]``,
where the unconstrained fit folds over), refined by
:func:`jaxcal.stability.pipeline.calibrate_stable` (the refinements it runs are captured).
The references are independent of the loop: the final constraint violation recomputed on the
host from the returned coefficients and Gram matrices (``c(k) − ML·g``), the eigenvalues of
every Gram matrix (numpy), the exact certificate (:func:`jaxcal.stability.diagnose`), and the
stationarity of the AL in the Gram entries: the cone multiplier ``Z = smat(−MLᵀλ)`` must be
positive semidefinite and equal the barrier's gradient at the last inner solve (``μ G⁻²`` for
the inverse barrier ``μ tr G⁻¹``, ``μ G⁻¹`` for the log-det barrier; ``docs/stability.md``).
"""

import math

import numpy as np
import pytest

from jaxcal.calib.synthetic import synthetic_problem
from jaxcal.models import make_camera, model_from_name
from jaxcal.stability import diagnose
from jaxcal.stability import pipeline as stable_pipeline
from jaxcal.stability._forms import _gram_layout
from jaxcal.stability.families import radial_indices
from jaxcal.stability.gram import unstack
from jaxcal.stability.refine import DEFAULT_BARRIER, ALOptions, model_degrees

SIZE = (640, 480)
MODEL = "opencv5"
R_MAX = 2.0
TOL = ALOptions().tol  # |v|∞ the loop stops at
STATIONARY_RTOL = 1e-3  # −MLᵀλ vs μ·svec(G⁻¹), relative to its largest entry


def _endpoint_problem():
    rng = np.random.default_rng(3)
    fov = math.radians(rng.uniform(110.0, 140.0))
    f = math.hypot(*SIZE) / 2 / (fov / 2)
    K = np.array([[f, 0.0, (SIZE[0] - 1) / 2], [0.0, f, (SIZE[1] - 1) / 2], [0.0, 0.0, 1.0]])
    cam = make_camera(model_from_name("fisheye"), K, np.zeros(4))
    return synthetic_problem(cam, SIZE, n_views=4, region=0.5, noise_px=0.3, seed=3,
                             board=(6, 4))


@pytest.fixture(scope="module")
def refined():
    """(calibration, [StableRefinement of every refinement the pipeline ran])."""
    prob = _endpoint_problem()
    seen = []
    original = stable_pipeline.refine_stable

    def capture(*args, **kwargs):
        out = original(*args, **kwargs)
        seen.append(out)
        return out

    stable_pipeline.refine_stable = capture
    try:
        cal = stable_pipeline.calibrate_stable(prob.object_points, prob.image_points, SIZE,
                                               MODEL, r_max=R_MAX)
    finally:
        stable_pipeline.refine_stable = original
    assert seen, "the unconstrained fit was already certified: the case no longer binds"
    return cal, seen


def test_final_violation_within_tolerance(refined):
    cal, seen = refined
    assert cal.extras["stability"]["certified"]
    for ref in seen:
        forms = ref.forms
        k = ref.theta[5:][radial_indices(MODEL, forms.family)]
        v = forms.values(k) - forms.ML @ ref.gram  # recomputed on the host
        assert ref.status == "converged"
        assert np.max(np.abs(v)) <= 10 * TOL, np.max(np.abs(v))
        assert abs(ref.violation - np.max(np.abs(v))) <= TOL
        n, m = model_degrees(model_from_name(MODEL))
        assert diagnose(MODEL, ref.theta[5:], forms.x_max, forms.names, n=n, m=m).stable


def test_gram_blocks_positive_definite_at_every_outer_iterate(refined):
    _, seen = refined
    for ref in seen:
        h = ref.history
        assert len(h["min_gram_eigenvalue"]) == ref.outer_iterations >= 2
        assert np.all(h["min_gram_eigenvalue"] > 0), h["min_gram_eigenvalue"]
        eigs = [np.linalg.eigvalsh(G)[0] for G in unstack(_gram_layout(ref.forms.sides),
                                                           ref.gram)]
        assert min(eigs) > 0
        assert abs(min(eigs) - h["min_gram_eigenvalue"][-1]) <= 1e-9 * max(1.0, max(eigs))
        # the barrier weight falls every outer iteration until its floor; the violation ends
        # at least 1e4 times below where it started
        assert np.all(np.diff(h["mu"]) <= 0) and h["mu"][-1] < h["mu"][0]
        assert h["violation"][-1] <= 1e-4 * max(h["violation"][0], TOL)


def test_multipliers_updated_and_cone_multiplier_nonnegative(refined):
    _, seen = refined
    for ref in seen:
        lam = ref.multipliers
        assert np.any(lam != 0)  # updated from their start at 0
        z = -ref.forms.ML.T @ lam  # svec of the cone multiplier
        scale = np.max(np.abs(z))
        layout = _gram_layout(ref.forms.sides)
        mu_last = ref.history["mu"][-1]
        for Z, G in zip(unstack(layout, z), unstack(layout, ref.gram), strict=True):
            assert np.linalg.eigvalsh(Z)[0] >= -STATIONARY_RTOL * scale  # Z ⪰ 0
            Gi = np.linalg.inv(G)
            # the barrier's gradient: μ G⁻¹ (log-det) or μ G⁻² (inverse barrier tr G⁻¹)
            expect = mu_last * (Gi if DEFAULT_BARRIER == "logdet" else Gi @ Gi)
            assert np.max(np.abs(Z - expect)) <= STATIONARY_RTOL * scale, (Z, expect)


def test_batch_stable_numerical_failure_is_the_items_own_status(tmp_path, monkeypatch):
    """``jaxcal batch --stable``: an item whose stable fit fails numerically is reported not
    certified, with the reason; the other items are not affected."""
    import argparse
    import json

    from test_batch import SIZE as BATCH_SIZE
    from test_batch import make_item

    from jaxcal.cli.batch import SUMMARY, add_batch_arguments, main_batch
    from jaxcal.io import CornerSet, write_corners

    original = stable_pipeline.calibrate_stable

    def flaky(object_points, *args, **kwargs):
        if len(object_points) == 7:  # the bad item: 7 views
            raise FloatingPointError("overflow in the warm start (test)")
        return original(object_points, *args, **kwargs)

    monkeypatch.setattr(stable_pipeline, "calibrate_stable", flaky)
    data = tmp_path / "in"
    data.mkdir()
    for name, seed, views in (("cam_good", 504, 8), ("cam_bad", 505, 7)):
        objs, imgs = make_item(seed, views)
        names = tuple(f"img{i:02d}.png" for i in range(views))
        write_corners(data / f"{name}.json", CornerSet(image_size=BATCH_SIZE, names=names,
                                                       object_points=tuple(objs),
                                                       image_points=tuple(imgs)))
    p = argparse.ArgumentParser()
    add_batch_arguments(p)
    out = tmp_path / "out"
    main_batch(p.parse_args([str(data), "--out", str(out), "--no-progress", "--stable"]))
    lines = {ln["name"]: ln for ln in map(json.loads, (out / SUMMARY).read_text().splitlines())}
    assert lines["cam_good"]["certified"] is True
    assert lines["cam_bad"]["certified"] is False
    assert "stable fit failed" in lines["cam_bad"]["message"]
    assert "overflow" in lines["cam_bad"]["message"]


@pytest.mark.parametrize("side", [3])
def test_inverse_barrier_derivatives_match_autodiff(side):
    """The closed-form gradient and Hessian of ``tr(G⁻¹)`` in the svec entries (the inner
    Newton step's barrier curvature) equal JAX's autodiff of ``tr(inv(smat(x)))``; NaN outside
    the cone."""
    import jax
    import jax.numpy as jnp

    from jaxcal.stability.gram import smat, svec
    from jaxcal.stability.refine import _inverse_barrier_derivatives

    rng = np.random.default_rng(side)
    A = rng.normal(size=(side, side))
    x = jnp.asarray(svec(A @ A.T + 0.3 * np.eye(side)))

    def f(v):
        return jnp.trace(jnp.linalg.inv(smat(v)))

    closed = jax.jit(lambda v: _inverse_barrier_derivatives(v, side))  # one compile each
    g, h = closed(x)
    g_ad, h_ad = jax.jit(lambda v: (jax.grad(f)(v), jax.hessian(f)(v)))(x)
    np.testing.assert_allclose(g, g_ad, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(h, h_ad, rtol=1e-10, atol=1e-12)
    g_out, _ = closed(jnp.asarray(svec(-np.eye(side))))
    assert np.all(np.isnan(np.asarray(g_out)))
