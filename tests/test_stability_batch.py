"""``calibrate_stable_batch``: the stable pipeline per item, the refinements vmapped together.

References: :func:`calibrate_stable` on each item alone (certified flag, method, interval and
RMS), a dense grid of the fitted division model's ``g = 1 + λ r_d²`` and ``q = 1 − λ r_d²`` on
``[0, ρ]`` (ρ the image corners' ``|K⁻¹q|`` computed here), and the bad item's own error.
The division model keeps the refinement program small (one coefficient, two Gram blocks).
"""

import math

import numpy as np
import pytest

from jaxcal.calib.synthetic import synthetic_problem
from jaxcal.models import Division, make_camera
from jaxcal.stability.batch import calibrate_stable_batch
from jaxcal.stability.pipeline import METHOD_UNCONSTRAINED, calibrate_stable

SIZE = (640, 480)
F_PX = 300.0
RMS_RTOL = 1e-6  # batched vs single refinement: the same program, vmapped (docs/stability.md)
DENSE = 20001


def _division_item(lam: float, seed: int):
    K = np.array([[F_PX, 0.0, 319.5], [0.0, F_PX, 239.5], [0.0, 0.0, 1.0]])
    cam = make_camera(Division(), K, np.array([lam]))
    p = synthetic_problem(cam, SIZE, n_views=8, region=0.5, noise_px=0.3, seed=seed,
                          board=(9, 6))
    return list(p.object_points), list(p.image_points), SIZE


@pytest.fixture(scope="module")
def batch():
    """Four items: two division lenses that fold just inside the image (λ ρ² ≈ 1.1: their
    unconstrained fits are not certified, so both are refined, in one vmapped batch), a mild
    one certified as it is, and a bad one (a NaN corner in view 2)."""
    fold_a, fold_b = _division_item(0.62, 1), _division_item(0.62, 2)
    mild = _division_item(0.1, 3)
    O, Q, size = _division_item(0.1, 4)
    Q = [q.copy() for q in Q]
    Q[2][5, 0] = np.nan
    items = [fold_a, mild, (O, Q, size), fold_b]
    res = calibrate_stable_batch(items, "division", names=["a", "mild", "bad", "b"])
    return items, res


def test_items_agree_with_calibrate_stable_alone(batch):
    items, res = batch
    assert [it.name for it in res.items] == ["a", "mild", "bad", "b"]
    for k in (0, 1, 3):
        got = res.items[k]
        ref = calibrate_stable(*items[k], "division")
        s, r = got.calibration.extras["stability"], ref.extras["stability"]
        assert got.certified == r["certified"] == s["certified"] is True
        assert got.status == "certified" and got.message == ""
        assert s["method"] == r["method"] and s.keys() == r.keys()
        assert s["r_max"] == pytest.approx(r["r_max"], rel=RMS_RTOL)
        assert got.calibration.rms_px == pytest.approx(ref.rms_px, rel=RMS_RTOL)
        assert got.calibration.model.name == ref.model.name == "division"
    assert res.items[1].calibration.extras["stability"]["method"] == METHOD_UNCONSTRAINED


def test_refined_items_are_stable_on_a_dense_grid(batch):
    _, res = batch
    for k in (0, 3):
        cal = res.items[k].calibration
        lam = float(cal.dist_coeffs[0])
        corners = np.array([[-0.5, -0.5], [639.5, -0.5], [-0.5, 479.5], [639.5, 479.5]])
        Kinv = np.linalg.inv(cal.K)
        rho = max(math.hypot(*(Kinv @ np.array([u, v, 1.0]))[:2]) for u, v in corners)
        x = np.linspace(0.0, rho, DENSE)
        assert np.min(1 + lam * x**2) > 0 and np.min(1 - lam * x**2) > 0
        assert cal.extras["stability"]["method"] != METHOD_UNCONSTRAINED


def test_bad_item_is_its_own_status_and_the_batch_ran_vmapped(batch):
    _, res = batch
    bad = res.items[2]
    assert bad.status == "not certified" and not bad.certified and bad.calibration is None
    assert "view" in bad.message and ("nan" in bad.message.lower()
                                      or "finite" in bad.message.lower())
    st = res.stats
    assert st["n_items"] == 4 and st["n_certified"] == 3
    # the two folding lenses were refined together: one batch row each
    assert st["batches"] and st["batches"][0]["items"] == 2
    assert st["useful_item_steps"] <= st["paid_item_steps"]


def test_input_errors_before_anything_runs():
    from jaxcal import InputError

    with pytest.raises(InputError, match="names"):
        calibrate_stable_batch([], "division", names=["x"])
    with pytest.raises(InputError, match="chunk_size"):
        calibrate_stable_batch([], "division", chunk_size=0)
    with pytest.raises(InputError, match="whole image"):
        calibrate_stable_batch([], "division", r_max=1.0)
    assert len(calibrate_stable_batch([], "division")) == 0
