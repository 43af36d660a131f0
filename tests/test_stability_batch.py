"""``calibrate_stable_batch``: the stable pipeline per item, over threads or vmapped.

References: :func:`calibrate_stable` on each item alone (certified flag, method, interval and
RMS), a dense grid of the fitted division model's ``g = 1 + λ r_d²`` and ``q = 1 − λ r_d²`` on
``[0, ρ]`` (ρ the image corners' ``|K⁻¹q|`` computed here), and the bad item's own error.
The division model keeps the refinement program small (one coefficient, two Gram blocks).
Only unbatched refinement programs are compiled here (the one :func:`calibrate_stable` uses):
the default execution on CPU runs them from threads, and the ``"vmap"`` scheduler is checked
with one row per batch, which runs that same program.
"""

import math

import numpy as np
import pytest

from jaxcal.calib import calibrate
from jaxcal.calib.synthetic import synthetic_problem
from jaxcal.models import Division, make_camera
from jaxcal.stability.batch import calibrate_stable_batch
from jaxcal.stability.pipeline import METHOD_UNCONSTRAINED, calibrate_stable

SIZE = (640, 480)
F_PX = 300.0
EXACT_RTOL = 1e-12  # the same unconstrained fit and the same unbatched program: bitwise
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
    unconstrained fits are not certified, so both are refined), a mild one certified as it
    is, and a bad one (a NaN corner in view 2). Default execution (threads on CPU, each
    item's own unconstrained fit)."""
    fold_a, fold_b = _division_item(0.62, 1), _division_item(0.62, 2)
    mild = _division_item(0.1, 3)
    O, Q, size = _division_item(0.1, 4)
    Q = [q.copy() for q in Q]
    Q[2][5, 0] = np.nan
    items = [fold_a, mild, (O, Q, size), fold_b]
    res = calibrate_stable_batch(items, "division", names=["a", "mild", "bad", "b"])
    return items, res


@pytest.fixture(scope="module")
def alone(batch):
    """:func:`calibrate_stable` on each good item alone (the references)."""
    items, _ = batch
    return {k: calibrate_stable(*items[k], "division") for k in (0, 1, 3)}


def test_items_agree_with_calibrate_stable_alone(batch, alone):
    items, res = batch
    assert [it.name for it in res.items] == ["a", "mild", "bad", "b"]
    for k in (0, 1, 3):
        got, ref = res.items[k], alone[k]
        s, r = got.calibration.extras["stability"], ref.extras["stability"]
        assert got.certified == r["certified"] == s["certified"] is True
        assert got.status == "certified" and got.message == ""
        assert s["method"] == r["method"] and s.keys() == r.keys()
        assert s["r_max"] == pytest.approx(r["r_max"], rel=EXACT_RTOL)
        assert got.calibration.rms_px == pytest.approx(ref.rms_px, rel=EXACT_RTOL)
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


def test_bad_item_is_its_own_status_and_the_stats_count_the_work(batch):
    _, res = batch
    bad = res.items[2]
    assert bad.status == "not certified" and not bad.certified and bad.calibration is None
    assert "view" in bad.message and ("nan" in bad.message.lower()
                                      or "finite" in bad.message.lower())
    st = res.stats
    assert st["n_items"] == 4 and st["n_certified"] == 3 and st["execution"] == "threads"
    assert (st["n_as_is"], st["n_repaired"], st["n_fallback"], st["n_failed"]) == (1, 2, 0, 1)
    # each folding lens refined at least once (enlargement rounds add more), nothing vmapped
    assert st["refinements"] >= 2 and st["batches"] == []
    assert st["useful_item_steps"] == st["paid_item_steps"] > 0


def test_vmap_scheduler_gathers_the_refinements(batch, alone):
    """``execution="vmap"`` with one row per batch (the unbatched program, compiled above)
    and the unconstrained fits given: each item is exactly its :func:`calibrate_stable`."""
    items, _ = batch
    pair = [items[0], items[3]]
    plain = [calibrate(*it, "division") for it in pair]
    res = calibrate_stable_batch(pair, "division", execution="vmap", chunk_size=1,
                                 unconstrained=plain)
    for got, k in zip(res.items, (0, 3), strict=True):
        ref = alone[k]
        assert got.certified is ref.extras["stability"]["certified"] is True
        assert got.calibration.rms_px == pytest.approx(ref.rms_px, rel=EXACT_RTOL)
        assert (got.calibration.extras["stability"]["method"]
                == ref.extras["stability"]["method"])
    st = res.stats
    assert st["execution"] == "vmap" and st["n_repaired"] == 2
    # both lenses asked for their first refinement in the same round (then one row each)
    first = [b for b in st["batches"] if b["round"] == 0]
    assert sum(b["items"] for b in first) == 2 and all(b["batch_size"] == 1 for b in first)
    assert st["useful_item_steps"] == st["paid_item_steps"]


def test_input_errors_before_anything_runs():
    from jaxcal import InputError

    with pytest.raises(InputError, match="names"):
        calibrate_stable_batch([], "division", names=["x"])
    with pytest.raises(InputError, match="chunk_size"):
        calibrate_stable_batch([], "division", chunk_size=0)
    with pytest.raises(InputError, match="workers"):
        calibrate_stable_batch([], "division", workers=0)
    with pytest.raises(InputError, match="execution"):
        calibrate_stable_batch([], "division", execution="gpu")
    with pytest.raises(InputError, match="unconstrained"):
        calibrate_stable_batch([], "division", unconstrained=[None])
    with pytest.raises(InputError, match="whole image"):
        calibrate_stable_batch([], "division", r_max=1.0)
    assert len(calibrate_stable_batch([], "division")) == 0


class _ThreadWorker:
    """A stand-in for :mod:`jaxcal.batch.workers`' pool of one worker process: the worker's
    request server (:class:`jaxcal.batch._worker.Server`) on one end of a socket pair, served
    by a thread of this process (the same messages, pickled both ways, without a new
    interpreter and its compilations)."""

    def __init__(self):
        import socket
        import threading
        from multiprocessing.connection import Connection

        from jaxcal.batch._worker import Server

        mine, theirs = socket.socketpair()
        self.conns = [Connection(mine.detach())]
        self._theirs = Connection(theirs.detach())
        self.served = []
        server = Server(self._theirs.send)

        def serve():
            while True:
                try:
                    msg = self._theirs.recv()
                except (EOFError, OSError):
                    return
                self.served.append(msg[2][2])  # the item's name
                server.handle(msg)

        threading.Thread(target=serve, daemon=True).start()


def test_processes_share_the_items_with_a_worker(batch, alone, monkeypatch):
    """``execution="processes"`` (this process and worker processes): items
    shared out between this process and a worker, the worker's sent as pickles through its
    ``("call", ...)`` request: each item is exactly its :func:`calibrate_stable` alone."""
    import jaxcal.stability.batch as sb

    items, _ = batch
    worker = _ThreadWorker()
    monkeypatch.setattr(sb, "_worker_pool", lambda shares: worker)
    order = (0, 1, 3)
    plain = [calibrate(*items[k], "division") for k in order]
    done = []
    res = calibrate_stable_batch([items[k] for k in order], "division", names=["a", "m", "b"],
                                 execution="processes", workers=2, unconstrained=plain,
                                 on_done=lambda i, it: done.append(i))
    assert worker.served and sorted(done) == [0, 1, 2]
    for got, k in zip(res.items, order, strict=True):
        ref = alone[k]
        assert got.certified is ref.extras["stability"]["certified"] is True
        assert got.calibration.rms_px == pytest.approx(ref.rms_px, rel=EXACT_RTOL)
        assert (got.calibration.extras["stability"]["method"]
                == ref.extras["stability"]["method"])
    st = res.stats
    assert st["execution"] == "processes" and st["workers"] == 2
    assert (st["n_as_is"], st["n_repaired"]) == (1, 2) and st["refinements"] >= 2
