"""``calibrate_batch``: many planar-target calibrations of one lens model in one call."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

from jaxcal._errors import InputError
from jaxcal.batch.fit import add_uncertainty, finish, fit_prepared, padded_size, progress_bar
from jaxcal.batch.result import BatchResult
from jaxcal.batch.workers import calibrate_in_workers
from jaxcal.calib.calibrate import tie_matrix
from jaxcal.calib.config import FitConfig
from jaxcal.calib.prior import resolve_strength
from jaxcal.calib.problem import screen_many
from jaxcal.models import LensModel, as_model

ROUND_STEPS = 20  # LM steps per round: most items of a well-posed problem converge in one
PADDING = ("bucket", "max")


def device_mesh(devices: Sequence[jax.Device] | None = None, axis: str = "batch") -> Mesh:
    """A 1-D :class:`jax.sharding.Mesh` named ``axis`` over ``devices`` (default: every device
    of every process, ``jax.devices()``)."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise InputError("devices: expected at least one device, got none")
    return Mesh(np.array(devs), (axis,))


def _check_pad_to(pad_to: Any) -> tuple[int, int] | None:
    if pad_to is None:
        return None
    try:
        out = (int(pad_to[0]), int(pad_to[1]))
    except (TypeError, ValueError, IndexError):
        raise InputError(f"pad_to: expected (views, points), got {pad_to!r}") from None
    if min(out) < 1:
        raise InputError(f"pad_to: expected positive sizes, got {pad_to!r}")
    return out


def calibrate_batch(
    problems: Sequence[Any],
    model: str | LensModel = "opencv5",
    *,
    names: Sequence[str] | None = None,
    fix: Sequence[str] = ("skew",),
    max_iter: int = 100,
    round_steps: int | None = ROUND_STEPS,
    chunk_size: int | None = None,
    padding: str = "bucket",
    progress: bool = False,
    mesh: Mesh | None = None,
    workers: int | None = None,
    prior: bool | float | None = None,
    pad_to: tuple[int, int] | None = None,
    uncertainty: bool = False,
    host_share: bool = False,
) -> BatchResult:
    """Calibrate many cameras (one lens model) at once: padded, masked, vmapped, sharded.

    Each item is screened on the host first (:mod:`jaxcal.calib.problem`): items with NaN/inf,
    no points, fewer than 3 usable views or parallel board planes get their status and never
    enter the batch. The others are padded to one (V, N) and fitted by the traced core
    (:func:`jaxcal.calib.core.fit_arrays`: Zhang start + structured LM), in chunks, in rounds of
    ``round_steps`` LM steps with compaction (only unconverged items continue), optionally
    sharded over the devices of ``mesh``. Each item's result equals
    :func:`jaxcal.calib.calibrate` on it alone (to the solver's precision, ~1e-10 relative) and
    does not depend on the other items.

    Args:
      problems: B items, each ``(object_points, image_points, image_size[, view_names])`` with
        V_i arrays (N_ij, 3) (or (N_ij, 2)) of board points (z = 0) and (N_ij, 2) pixels, or a
        :class:`jaxcal.io.CornerSet`. Items may differ in views and points.
      model: a model name or :class:`jaxcal.models.LensModel`, shared by the batch.
      names: B item names (default ``item 0``, ``item 1``, …).
      fix: parameters held at their start value, as :func:`jaxcal.calib.calibrate`.
      max_iter: total LM iteration cap per item (over all rounds).
      round_steps: LM steps per round (compaction); ``None``: a single round of ``max_iter``
        (no compaction: every batch runs as long as its slowest item).
      chunk_size: items per device in one vmapped batch (default 16 on CPU, 1024 on an
        accelerator); more items are run as several batches of this size (memory). Every batch
        of a call has ``min(chunk_size, next power of two ≥ fitted items / devices)`` items per
        device; results are bitwise identical between runs with the same such size, whatever
        the mesh, and equal to rounding otherwise.
      padding: ``"bucket"`` (V and N rounded up to a grid of sizes, fewer compilations) or
        ``"max"`` (the batch's largest V and N exactly).
      progress: show a progress bar (tqdm, when installed; on process 0 only).
      mesh: a :class:`jax.sharding.Mesh` (e.g. :func:`device_mesh`) to shard the batch axis over
        its devices, across processes under ``jax.distributed``; None: the default device.
      workers: run the batch in this many local worker processes, each pinned to one CPU
        core with one CPU device (:mod:`jaxcal.batch.workers`; kept alive for later calls);
        on a CPU this is faster than several devices in one process. None or 1: in this
        process. Not with ``mesh``.
      prior: the prior on the rational coefficients, as :func:`jaxcal.calib.calibrate`
        (:mod:`jaxcal.calib.prior`; default none).
      pad_to: pad to at least (V, N) views and points (None: the size ``padding`` gives):
        successive calls with the largest size seen so far run the same compiled programs
        (``jaxcal batch`` does so across its chunks). Padding does not change the results
        beyond rounding.
      uncertainty: also put each calibration's ``projection_uncertainty_px`` (what ``jaxcal
        calibrate`` writes: :func:`jaxcal.diff.uncertainty.calibration_uncertainty`) into its
        ``extras`` (computed in the worker processes with ``workers``).
      host_share: with ``workers``, this process fits one share of the items itself and
        starts ``workers - 1`` worker processes (one interpreter and JAX start-up fewer:
        ``jaxcal batch`` does so, pinned to a core of its own before JAX starts;
        :func:`jaxcal.batch.workers.calibrate_in_workers`).

    Returns:
      A :class:`BatchResult` (items in input order, with statuses and run statistics).

    Raises:
      InputError: a malformed item (named), an unknown model or parameter name, bad options.
    """
    t_start = time.perf_counter()
    model = as_model(model)
    problems = list(problems)
    if names is None:
        names = [f"item {i}" for i in range(len(problems))]
    names = [str(n) for n in names]
    if len(names) != len(problems):
        raise InputError(f"names: expected {len(problems)} names, got {len(names)}")
    for label, v in (
        ("max_iter", max_iter),
        ("round_steps", round_steps),
        ("chunk_size", chunk_size),
    ):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1):
            raise InputError(f"{label}: expected a positive integer, got {v!r}")
    if padding not in PADDING:
        raise InputError(f"padding: expected one of {PADDING}, got {padding!r}")
    pad_to = _check_pad_to(pad_to)
    if mesh is not None and not isinstance(mesh, Mesh):
        raise InputError(f"mesh: expected a jax.sharding.Mesh or None, got {type(mesh).__name__}")
    config = FitConfig(fix=fix, max_iter=max_iter, prior=resolve_strength(model, prior))
    tie, _aspect = tie_matrix(model, config.fix)
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1
    ):
        raise InputError(f"workers: expected a positive integer or None, got {workers!r}")
    if workers is not None and workers > 1 and mesh is not None:
        raise InputError("workers and mesh: choose one (worker processes use one CPU each)")
    if workers is not None and workers > 1 and len(problems) > 1:
        return calibrate_in_workers(
            int(workers),
            problems,
            model,
            names,
            tie,
            dict(
                max_iter=max_iter, round_steps=round_steps, chunk_size=chunk_size,
                padding=padding, config=config, pad_to=pad_to, uncertainty=uncertainty,
            ),
            progress,
            t_start,
            host_share=host_share,
        )
    prepared = screen_many(problems, names)
    V, N = padded_size(prepared, padding, pad_to)
    with progress_bar(len(problems), progress) as tick:
        result = fit_prepared(
            model, prepared, tie, V, N, max_iter=max_iter, round_steps=round_steps,
            chunk_size=chunk_size, mesh=mesh, tick=tick, config=config,
        )
    if uncertainty:
        add_uncertainty(result)
    return finish(result, t_start)
