"""The figure of ``jaxcal compare``: the projection difference of two calibrations as a heat map.

:func:`compare_figure` draws a :class:`jaxcal.diff.compare.ProjectionDifference`: the
difference ``|project_b(R v_a) − q|`` (px) over the image with contours, the pixels where it
exceeds the combined 1σ projection uncertainty hatched, and one side panel per calibration that
has a covariance with its 1σ uncertainty map (px, worst direction). matplotlib is imported only
here, when a figure is drawn (:func:`matplotlib_available` tells a caller beforehand).
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jaxcal.report.panels import _figure, _image_axes

if TYPE_CHECKING:
    from jaxcal.diff.compare import ProjectionDifference


def matplotlib_available() -> bool:
    """Whether matplotlib can be imported (the figure needs it; the numbers do not)."""
    return importlib.util.find_spec("matplotlib") is not None


def _levels(m: np.ndarray, n: int = 6) -> np.ndarray:
    """Up to ``n`` contour levels of the 1-2-5 sequence between the 20th percentile and the
    maximum of the finite values of ``m`` (the largest ones when there are more)."""
    finite = m[np.isfinite(m)]
    if finite.size < 4 or not np.ptp(finite) > 0:
        return np.zeros(0)
    lo, hi = float(np.percentile(finite, 20)), float(finite.max())
    lo = max(lo, hi * 1e-6)
    decades = np.arange(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)
    nice = np.sort(np.outer(10.0 ** decades, [1.0, 2.0, 5.0]).ravel())
    nice = nice[(nice > lo) & (nice < hi)]
    return nice[-n:]


def _short(name: str, n: int = 36) -> str:
    """``name`` cut to ``n`` characters (its end kept) for a title."""
    return name if len(name) <= n else "…" + name[-(n - 1):]


def _heat(fig, ax, u, v, m, label: str, cmap: str):
    im = ax.pcolormesh(u, v, m, shading="auto", cmap=cmap)
    fig.colorbar(im, ax=ax, label=label, shrink=0.9)
    levels = _levels(m)
    if levels.size:
        cs = ax.contour(u, v, m, levels=levels, colors="w", linewidths=0.8)
        ax.clabel(cs, fmt="%.3g", fontsize=7)
    return im


def compare_figure(result: ProjectionDifference, name_a: str = "A", name_b: str = "B"):
    """The comparison figure (a ``matplotlib.figure.Figure``).

    Args:
      result: what :func:`jaxcal.diff.compare.projection_difference` returned.
      name_a, name_b: labels of the two calibrations (file names).
    """
    stats = result.stats
    w, h = stats["image_size"]
    sides = [(f"A: {name_a}", result.sigma_a), (f"B: {name_b}", result.sigma_b)]
    sides = [(t, s) for t, s in sides if s is not None]
    n = 1 + len(sides)
    panel_w = 6.0
    fig = _figure(panel_w * n, panel_w * h / w + 1.2)
    axes = np.atleast_1d(fig.subplots(1, n))
    ax = axes[0]
    _heat(fig, ax, result.u, result.v, result.diff_px, "projection difference (px)", "magma")
    sigma = result.sigma
    if sigma is not None:
        over = np.where(np.isfinite(result.diff_px) & np.isfinite(sigma),
                        (result.diff_px > sigma).astype(float), np.nan)
        if np.nansum(over) > 0:
            ax.contourf(result.u, result.v, over, levels=[0.5, 1.5], colors="none",
                        hatches=["///"])
            ax.contour(result.u, result.v, over, levels=[0.5], colors="c", linewidths=1.0)
    _image_axes(ax, w, h)
    if stats["fit"] == "none":
        fit = "no rotation fitted"
    elif stats["fit"] == "rigid":
        fit = (f"after the best rigid motion at distance {stats['distance']:g} "
               f"({stats['rotation_deg']:.3g}°)")
    else:
        fit = f"after the best rotation ({stats['rotation_deg']:.3g}°)"
    med, mx = stats["median"], stats["max"]
    line2 = f"median {med:.3g} px, max {mx:.3g} px, p95 {stats['p95']:.3g} px"
    if stats["frac_over_1sigma"] is not None:
        line2 += f"; > 1σ on {100 * stats['frac_over_1sigma']:.1f} % (hatched)"
    else:
        line2 += "; no covariance: no 1σ"
    ax.set_title(f"B − A, {fit}\nA: {_short(name_a)}   B: {_short(name_b)}\n{line2}",
                 fontsize=9)
    for ax_s, (title, s) in zip(axes[1:], sides, strict=True):
        _heat(fig, ax_s, result.u, result.v, s, "1σ projection uncertainty (px)", "viridis")
        _image_axes(ax_s, w, h)
        finite = s[np.isfinite(s)]
        med_s = f", median {np.median(finite):.3g} px" if finite.size else ""
        ax_s.set_title(f"{_short(title)}\nuncertainty (worst direction){med_s}", fontsize=9)
    return fig


def write_compare_png(path: str | Path, result: ProjectionDifference, name_a: str = "A",
                      name_b: str = "B", dpi: int = 100) -> None:
    """:func:`compare_figure` saved as a PNG file at ``path``."""
    fig = compare_figure(result, name_a, name_b)
    fig.savefig(str(path), dpi=dpi, format="png")
