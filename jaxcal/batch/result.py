"""Results of a batch: one :class:`BatchItem` per input, in input order (host-side, numpy)."""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from jaxcal._status import Status, status_name
from jaxcal.batch._engine import State
from jaxcal.calib.config import FitConfig
from jaxcal.calib.problem import ScreenedViews
from jaxcal.calib.result import Calibration, build_calibration
from jaxcal.geometry import so3
from jaxcal.models import LensModel

STATUSES = tuple(
    s.name for s in (Status.converged, Status.max_steps, Status.stalled, Status.non_finite,
                     Status.degenerate, Status.empty)
)
"""Item statuses: the solver's (``converged``: a convergence test passed; ``max_steps``: the
``max_iter`` cap was reached first; ``stalled``: no step lowered the cost at any damping;
``non_finite``: NaN/inf in the data or the iterates) and the host's screening
(``degenerate``: too few usable views or all board planes parallel; ``empty``: no points)."""


@dataclasses.dataclass(frozen=True)
class BatchItem:
    """The outcome of one item.

    Attributes:
      name: the item's name.
      status: one of :data:`STATUSES`.
      message: why, for a screened or failed item ('' for a converged one).
      calibration: the :class:`jaxcal.calib.Calibration` (same content and ``to_dict()``
        schema as :func:`jaxcal.calib.calibrate`; its camera holds NumPy arrays), or None when
        no fit ran or it is not finite.
      iterations: LM iterations over all rounds (0 when no fit ran).
      rounds: rounds the item took part in.
    """

    name: str
    status: str
    message: str
    calibration: Calibration | None
    iterations: int
    rounds: int

    @property
    def rms_px(self) -> float:
        return float("nan") if self.calibration is None else float(self.calibration.rms_px)


@dataclasses.dataclass(frozen=True)
class BatchResult:
    """Per-item results in input order, and the run's statistics.

    Attributes:
      model: the lens model shared by the batch.
      items: one :class:`BatchItem` per input.
      stats: JSON-serialisable facts of the run: ``time_s``, ``calibrations_per_s``, ``padded``
        (V, N), ``chunk_size``, ``devices``, ``processes``, ``rounds`` (per round: step cap,
        items, batch size, longest item, paid item-steps, seconds), ``steps_median``,
        ``steps_max``, ``paid_item_steps``, ``useful_item_steps`` (their ratio is the fraction
        of the vmapped work that was not spent waiting for the slowest item).
    """

    model: LensModel
    items: tuple[BatchItem, ...]
    stats: dict[str, Any]

    def __len__(self) -> int:
        return len(self.items)

    def __iter__(self) -> Iterator[BatchItem]:
        return iter(self.items)

    def __getitem__(self, i: int) -> BatchItem:
        return self.items[i]

    @property
    def statuses(self) -> tuple[str, ...]:
        return tuple(it.status for it in self.items)

    @property
    def theta(self) -> np.ndarray:
        """(B, 5 + n_coeffs) ``fx fy cx cy skew`` then the coefficients; NaN rows without a fit."""
        P = 5 + self.model.n_coeffs
        out = np.full((len(self.items), P), np.nan)
        for i, it in enumerate(self.items):
            if it.calibration is not None:
                c = it.calibration.camera
                out[i] = np.concatenate([np.asarray(c.intrinsics), np.asarray(c.coeffs)])
        return out

    @property
    def rms_px(self) -> np.ndarray:
        return np.array([it.rms_px for it in self.items])

    @property
    def iterations(self) -> np.ndarray:
        return np.array([it.iterations for it in self.items])

    def counts(self) -> dict[str, int]:
        """Number of items per status."""
        return dict(Counter(self.statuses))


def calibration_of(
    model: LensModel,
    item: ScreenedViews,
    st: State,
    k: int,
    rvecs: np.ndarray,
    tie: np.ndarray,
    config: FitConfig | None = None,
) -> Calibration:
    """The :class:`Calibration` of fitted row ``k`` (:func:`jaxcal.calib.build_calibration`, as
    :func:`jaxcal.calib.calibrate` builds its own)."""
    V, N = item.n_views, item.n_points_max
    use = np.zeros((V, N), bool)
    for v, o in enumerate(item.object_points):
        use[v, : o.shape[0]] = True
    extras: dict[str, Any] = {"rounds": int(st.rounds[k])}
    if item.dropped_views:
        extras["dropped_views"] = [{"view": v, "reason": why} for v, why in item.dropped_views]
    return build_calibration(
        model,
        item.image_size,
        item.view_names,
        st.theta[k],
        rvecs[k, :V],
        st.t[k, :V],
        st.residuals[k, :V, :N],
        use,
        tie,
        st.reduced[k],
        status_name(st.status[k]),
        int(st.iterations[k]),
        config=config,
        extras=extras,
    )


def assemble(
    model: LensModel,
    prepared: Sequence[ScreenedViews],
    fitted: np.ndarray,
    st: State,
    tie: np.ndarray,
    stats: dict[str, Any],
    config: FitConfig | None = None,
) -> BatchResult:
    """Items in input order: screened ones with their status, fitted ones from row ``k`` of
    ``st`` where ``fitted[k]`` is their input index."""
    # NumPy (so3.log_host): the eager jnp log would trace and compile some thirty small
    # programs in every process
    rvecs = so3.log_host(st.R) if len(fitted) else np.zeros((0, 0, 3))
    row = {int(i): k for k, i in enumerate(fitted)}
    items = []
    for i, p in enumerate(prepared):
        if i not in row:
            items.append(BatchItem(p.name, str(p.status), p.message, None, 0, 0))
            continue
        k = row[i]
        code = int(st.status[k])
        status = status_name(code)
        cal = None
        message = ""
        if np.all(np.isfinite(st.theta[k])) and np.isfinite(st.cost[k]):
            cal = calibration_of(model, p, st, k, rvecs, tie, config)
            if not np.isfinite(cal.rms_px):
                status, cal = "non_finite", None
        else:
            status = "non_finite"
        if status == "non_finite":
            message = "the iterates became NaN or inf"
        elif status == "max_steps":
            message = f"not converged in {int(st.iterations[k])} iterations"
        elif status == "stalled":
            message = "no step lowered the cost (damping exhausted)"
        items.append(
            BatchItem(p.name, status, message, cal, int(st.iterations[k]), int(st.rounds[k]))
        )
    return BatchResult(model, tuple(items), stats)
