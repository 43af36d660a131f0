"""The fit of screened batch items, shared by :func:`jaxcal.batch.calibrate_batch` and its
worker processes (:mod:`jaxcal.batch.workers`): padding size, the rounds of the traced core,
the run statistics, the progress bar."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

from jaxcal.batch import _engine
from jaxcal.batch.result import BatchResult, assemble
from jaxcal.calib import lm, prior
from jaxcal.calib.config import FitConfig
from jaxcal.calib.problem import ScreenedViews, bucket, pad_views
from jaxcal.models import LensModel


@contextlib.contextmanager
def progress_bar(total: int, enabled: bool) -> Iterator[Any]:
    """A ``tick(n)`` callback advancing a tqdm bar of ``total`` items (None: no bar, when not
    ``enabled``, tqdm is missing, or off process 0), closed on exit."""
    bar = None
    if enabled and jax.process_index() == 0:
        try:
            from tqdm.auto import tqdm
        except ImportError:  # optional: no bar without tqdm
            tqdm = None
        if tqdm is not None:
            bar = tqdm(total=total, unit="cal", desc="calibrating", leave=False)
    try:
        yield (lambda n: bar.update(n)) if bar is not None else None
    finally:
        if bar is not None:
            bar.close()


def padded_size(
    prepared: Sequence[ScreenedViews], padding: str, pad_to: tuple[int, int] | None = None
) -> tuple[int, int]:
    """(V, N) the fit-ready items of ``prepared`` are padded to (at least ``pad_to``)."""
    ok = [p for p in prepared if p.status is None]
    V = max((p.n_views for p in ok), default=1)
    N = max((p.n_points_max for p in ok), default=1)
    if padding == "bucket":
        V, N = bucket(V), bucket(N)
    if pad_to is not None:
        V, N = max(V, pad_to[0]), max(N, pad_to[1])
    return int(V), int(N)


def fit_prepared(
    model: LensModel,
    prepared: Sequence[ScreenedViews],
    tie: np.ndarray,
    V: int,
    N: int,
    *,
    max_iter: int,
    round_steps: int | None,
    chunk_size: int | None,
    mesh: Mesh | None,
    tick: Any = None,
    config: FitConfig | None = None,
) -> BatchResult:
    """Fit the fit-ready items of ``prepared`` padded to (V, N); the screened ones keep their
    status. ``stats`` holds the run's counts; :func:`finish` adds the timings."""
    fitted = np.array([i for i, p in enumerate(prepared) if p.status is None], dtype=np.int64)
    ok = [prepared[i] for i in fitted]
    chunk = chunk_size or _engine.default_chunk_size(mesh)
    if tick is not None and len(prepared) > len(ok):
        tick(len(prepared) - len(ok))
    if ok:
        state, rounds = _engine.run(
            model,
            pad_views(ok, V, N),
            tie,
            max_iter=max_iter,
            round_steps=round_steps,
            chunk_size=chunk,
            mesh=mesh,
            on_done=tick,
            prior_scale=_prior_scale(model, config),
        )
    else:
        state, rounds = _engine.State.empty(0, tie.shape[0], V, N), []
    steps = state.iterations
    paid = sum(r.paid_item_steps for r in rounds)
    useful = int(np.sum(steps)) + lm.N_POLISH * len(ok)
    stats = {
        "n_items": len(prepared),
        "n_fitted": len(ok),
        "padded": [int(V), int(N)],
        "chunk_size": int(chunk),
        "devices": 1 if mesh is None else int(mesh.size),
        "processes": int(jax.process_count()),
        "workers": 1,
        "round_steps": round_steps,
        "max_iter": int(max_iter),
        "rounds": [r.__dict__.copy() for r in rounds],
        "steps_median": float(np.median(steps)) if len(ok) else 0.0,
        "steps_max": int(np.max(steps)) if len(ok) else 0,
        "paid_item_steps": int(paid),
        "useful_item_steps": int(useful),
    }
    return assemble(model, prepared, fitted, state, tie, stats, config)


def _prior_scale(model: LensModel, config: FitConfig | None) -> np.ndarray | None:
    if config is None or config.prior <= 0:
        return None
    return prior.prior_scale(model, config.prior)


WARM_COST = {"refine": 2.5, "init": 1.5, "uncertainty": 1.0}
"""Relative compilation times of a batch's programs (measured for ``opencv5``: the LM refine
program, Zhang's start, the projection uncertainty summary of one image size), used to share
them out between worker processes (:mod:`jaxcal.batch.workers`)."""


def warm_programs(
    model: LensModel,
    jobs: Sequence[tuple[str, Any]],
    tie: np.ndarray,
    V: int,
    N: int,
    B: int,
    config: FitConfig | None = None,
) -> None:
    """Compile (or load) the programs ``jobs`` of a fit at padded size (V, N) with ``B`` items
    per batch: ``("init", None)``, ``("refine", None)`` (:func:`jaxcal.batch._engine.warm_up`)
    and ``("uncertainty", (width, height))`` (the projection uncertainty summary of one image
    size, :func:`jaxcal.diff.uncertainty.uncertainty_summary`, on a placeholder camera).
    Through a shared cache, another process then loads them instead of compiling them."""
    kinds = tuple(k for k, _ in jobs if k in ("init", "refine"))
    if kinds:
        _engine.warm_up(model, kinds, tie, V, N, B, _prior_scale(model, config))
    sizes = [size for k, size in jobs if k == "uncertainty"]
    if sizes:
        from jaxcal.diff.uncertainty import uncertainty_summary
        from jaxcal.models import Camera

        P = 5 + model.n_coeffs
        for w, h in sizes:
            camera = Camera(np.array([w, w, w / 2, h / 2, 0.0], np.float64),
                            np.zeros(model.n_coeffs), model)
            uncertainty_summary(camera, np.eye(P), (w, h))


def add_uncertainty(result: BatchResult) -> BatchResult:
    """Each calibration's ``extras["projection_uncertainty_px"]``, as ``jaxcal calibrate``
    writes it (:func:`jaxcal.diff.uncertainty.calibration_uncertainty`), in place."""
    from jaxcal.diff.uncertainty import calibration_uncertainty

    for item in result.items:
        cal = item.calibration
        if cal is not None and "projection_uncertainty_px" not in cal.extras:
            cal.extras["projection_uncertainty_px"] = calibration_uncertainty(cal)
    return result


def finish(result: BatchResult, t_start: float) -> BatchResult:
    """``result`` with the call's wall time and rate in its ``stats``."""
    elapsed = time.perf_counter() - t_start
    result.stats["time_s"] = elapsed
    result.stats["calibrations_per_s"] = (
        result.stats["n_items"] / elapsed if elapsed > 0 else float("inf")
    )
    return result
