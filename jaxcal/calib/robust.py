"""Robust losses and outlier rejection around a weighted least-squares solve (host-side loop).

A robust loss is minimised by iteratively reweighted least squares: each round sets every
point's weight from its current reprojection error (Huber: ``min(1, s/e)``; Cauchy:
``1/(1 + (e/s)²)``, Holland and Welsch 1977, "Robust regression using iteratively reweighted
least-squares") and resumes the solve. Outlier rejection removes the points whose error exceeds
``k`` robust standard deviations (σ from the median error, which for 2-D Gaussian noise follows
a Rayleigh law: ``median = σ·√(2 ln 2)``) and repeats until none is left. The loop is the same
for one camera (weights (V, N)) and a rig (weights (F, C, N)): only the solve and the labels
of the points differ.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from jaxcal._errors import InputError

MAX_REJECTION_ROUNDS = 10


def robust_weights(res_px: np.ndarray, mask: np.ndarray, loss: str, scale: float) -> np.ndarray:
    """Per-point IRLS weights (…,) of residuals (…, 2) pixels, 0 where ``mask`` is False."""
    e = np.linalg.norm(res_px, axis=-1)
    if loss == "huber":
        w = np.where(e <= scale, 1.0, scale / np.maximum(e, 1e-300))
    elif loss == "cauchy":
        w = 1.0 / (1.0 + (e / scale) ** 2)
    else:
        w = np.ones_like(e)
    return np.where(mask, w, 0.0)


def unweighted(weighted_residuals: Any, w: np.ndarray) -> np.ndarray:
    """Residuals (…, 2) of the points in use from the solver's ``√w·e`` (zero elsewhere)."""
    rr = np.asarray(weighted_residuals).reshape(w.shape + (2,))
    return np.where(w[..., None] > 0, rr / np.sqrt(np.where(w > 0, w, 1.0))[..., None], 0.0)


def robust_refit(
    res: Any,
    mask: np.ndarray,
    resume: Callable[[Any, np.ndarray], Any],
    label: Callable[[tuple[int, ...]], Any],
    view_label: Callable[[tuple[int, ...]], str],
    *,
    loss: str,
    loss_scale_px: float,
    reject_outliers: float | None,
    irls_rounds: int,
) -> tuple[Any, np.ndarray, np.ndarray, list, int]:
    """Reweight and reject around a solve that has already run with weights ``mask``.

    Args:
      res: the first solve's result (``.residuals`` weighted, ``.iterations``).
      mask: (…, N) bool, the points of the problem; the last axis holds one view's points.
      resume: ``resume(res, weights) -> res``, the solve continued with new weights.
      label: index of a point in ``mask`` → its entry in the list of rejected points.
      view_label: index of a view (``mask`` without its last axis) → its name for messages.

    Returns:
      ``(res, weights, use, rejected, iterations)``: the last solve, its weights, the points
      still in use, the rejected points' labels and the iterations spent here.

    Raises:
      InputError: a view left with fewer than 4 points after outlier rejection.
    """
    iters = 0
    rejected: list = []
    use = np.asarray(mask, bool).copy()
    had = use.sum(axis=-1) >= 4
    weights = use.astype(np.float64)
    for _round in range(MAX_REJECTION_ROUNDS):
        weights = use.astype(np.float64)
        if loss != "linear":
            for _ in range(irls_rounds):
                e = unweighted(res.residuals, weights)
                weights = robust_weights(e, use, loss, loss_scale_px)
                res = resume(res, weights)
                iters += int(res.iterations)
        if reject_outliers is None:
            break
        e = np.linalg.norm(unweighted(res.residuals, weights), axis=-1)
        sigma = np.median(e[use]) / np.sqrt(2 * np.log(2))  # Rayleigh median → σ
        bad = use & (e > reject_outliers * sigma)
        if not bad.any():
            break
        rejected.extend(label(tuple(int(i) for i in idx)) for idx in zip(*np.nonzero(bad),
                                                                          strict=True))
        use = use & ~bad
        short = had & (use.sum(axis=-1) < 4)
        if short.any():
            count = np.where(short, use.sum(axis=-1), np.iinfo(np.int64).max)
            v = tuple(int(i) for i in np.unravel_index(np.argmin(count), count.shape))
            raise InputError(f"{view_label(v)}: fewer than 4 points left after outlier rejection")
        weights = use.astype(np.float64)
        res = resume(res, weights)
        iters += int(res.iterations)
    return res, weights, use, rejected, iters
