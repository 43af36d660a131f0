"""Where the model misfits: the residuals over the image, as arrows and binned by region.

The residual scatter of :func:`jaxcal.report.panels.residuals_panel` says how large the errors
are; these two panels say *where* they are. A well-fitted model leaves residuals that look like
noise everywhere: short arrows in random directions and cells whose mean residual vector is
small against their RMS. A model that misfits (too few distortion terms, a wrong principal
point, a decentred lens) leaves arrows that line up, and cells (typically at the border or in
the corners of the image) whose mean residual is a sizeable part of their RMS. This is the
"residuals over the image" view of mrcal (Kogan, mrcal documentation, "Interpreting the
residuals").

:func:`residual_cells` computes the binned statistics (numpy only, testable without drawing);
:func:`residual_field_panel` and :func:`residual_cells_panel` draw them. All positions are
pixels of the image (``docs/conventions.md``: the centre of the top-left pixel is ``(0, 0)``),
residuals are observed − projected, pixels.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxcal.report.data import ReportData, image_corners_px
from jaxcal.report.panels import Panel, _figure, _image_axes

CELL_COLUMNS = 8  # cells across the image width; rows follow from the aspect ratio
FIELD_ARROW_FRACTION = 0.035  # the 95th-percentile arrow spans this fraction of the image width
CELL_ARROW_FRACTION = 0.8  # the largest mean-residual arrow spans this fraction of a cell
MIN_BIAS_POINTS = 5  # cells with fewer corners are left out of the "largest mean / RMS" figure


@dataclasses.dataclass(frozen=True)
class ResidualCells:
    """Residuals binned by image region (an ``rows × cols`` grid of equal cells).

    Attributes:
      u_edges: (cols + 1,) cell boundaries along u, px (from ``-0.5`` to ``W - 0.5``).
      v_edges: (rows + 1,) cell boundaries along v, px.
      count: (rows, cols) number of used corners in each cell.
      mean: (rows, cols, 2) mean residual vector of each cell, px (NaN where empty).
      rms: (rows, cols) RMS of the residual length in each cell, px (NaN where empty).
    """

    u_edges: np.ndarray
    v_edges: np.ndarray
    count: np.ndarray
    mean: np.ndarray
    rms: np.ndarray

    @property
    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell centres ``(u (cols,), v (rows,))``, px."""
        return (0.5 * (self.u_edges[1:] + self.u_edges[:-1]),
                0.5 * (self.v_edges[1:] + self.v_edges[:-1]))


def used_points_and_residuals(data: ReportData) -> tuple[np.ndarray, np.ndarray]:
    """``(q (M, 2), e (M, 2))``: the observed position and the residual of every used corner."""
    q = [p[u] for p, u in zip(data.image_points, data.used, strict=True)]
    q = np.concatenate(q, axis=0) if q else np.zeros((0, 2))
    e = np.concatenate(data.residuals, axis=0) if data.residuals else np.zeros((0, 2))
    return q.reshape(-1, 2), e.reshape(-1, 2)


def cell_grid(image_size: tuple[int, int], cols: int = CELL_COLUMNS) -> tuple[int, int]:
    """``(cols, rows)``: ``cols`` across, rows so that the cells are about square."""
    w, h = image_size
    return cols, max(1, int(round(cols * h / w)))


def residual_cells(data: ReportData, cols: int = CELL_COLUMNS, rows: int | None = None
                   ) -> ResidualCells:
    """Bin the used corners' residuals by where the corner was observed.

    Args:
      data: the report data.
      cols, rows: the grid (default: :data:`CELL_COLUMNS` across, about square cells). A point
        on a boundary belongs to the cell on its right / below; points outside the image
        (possible for observed corners near the border) go to the nearest cell.
    """
    w, h = data.image_size
    if rows is None:
        cols, rows = cell_grid((w, h), cols)
    q, e = used_points_and_residuals(data)
    u_edges = np.linspace(-0.5, w - 0.5, cols + 1)
    v_edges = np.linspace(-0.5, h - 0.5, rows + 1)
    iu = np.clip(np.floor((q[:, 0] + 0.5) / w * cols).astype(int), 0, cols - 1)
    iv = np.clip(np.floor((q[:, 1] + 0.5) / h * rows).astype(int), 0, rows - 1)
    count = np.zeros((rows, cols), int)
    total = np.zeros((rows, cols, 2))
    sq = np.zeros((rows, cols))
    np.add.at(count, (iv, iu), 1)
    np.add.at(total, (iv, iu), e)
    np.add.at(sq, (iv, iu), np.sum(e**2, axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count[..., None] > 0, total / count[..., None], np.nan)
        rms = np.where(count > 0, np.sqrt(sq / count), np.nan)
    return ResidualCells(u_edges, v_edges, count, mean, rms)


def _nice(x: float) -> float:
    """The 1-2-5 number nearest below ``x`` (> 0), for an arrow key."""
    if not (np.isfinite(x) and x > 0):
        return 1.0
    p = 10.0 ** np.floor(np.log10(x))
    return float(max(m for m in (1.0, 2.0, 5.0, 10.0) if m * p <= x * (1 + 1e-12)) * p)


def _image_box(ax, w: int, h: int) -> None:
    box = np.vstack([image_corners_px((w, h)), image_corners_px((w, h))[:1]])
    ax.plot(box[:, 0], box[:, 1], "k-", lw=1.0)


def residual_field_panel(data: ReportData) -> Panel | None:
    """Every used corner's residual as an arrow at the corner, magnified by a stated factor."""
    q, e = used_points_and_residuals(data)
    if q.shape[0] == 0:
        return None
    w, h = data.image_size
    length = np.linalg.norm(e, axis=1)
    p95 = float(np.percentile(length, 95))
    key = _nice(p95) if p95 > 0 else 1.0
    magnify = FIELD_ARROW_FRACTION * w / key  # image px drawn per px of residual
    fig = _figure(9, 9 * h / w + 0.9)
    ax = fig.subplots()
    _image_box(ax, w, h)
    arrows = ax.quiver(q[:, 0], q[:, 1], e[:, 0], e[:, 1], length,
                       cmap="viridis", angles="xy", scale_units="xy", scale=1.0 / magnify,
                       width=0.0025, headwidth=3.5, headlength=4.0)
    fig.colorbar(arrows, ax=ax, label="residual length (px)", shrink=0.8)
    ax.quiverkey(arrows, 0.82, 1.03, key, f"{key:g} px", labelpos="E", coordinates="axes",
                 color="k")
    _image_axes(ax, w, h, margin=0.03)
    ax.set_title(f"residuals over the image (arrows × {magnify:.3g})", loc="left")
    mean = e.mean(axis=0)
    return Panel(
        name="residual_field",
        title="Residuals over the image",
        figure=fig,
        numbers={
            "arrows": int(q.shape[0]),
            "arrow_magnification": magnify,
            "arrow_key_px": key,
            "residual_length_p95_px": p95,
            "residual_length_max_px": float(length.max()),
            "mean_residual_px": mean.tolist(),
        },
        caption=f"Each used corner's residual (observed − projected) drawn as an arrow from "
        f"where the corner was observed, magnified {magnify:.3g} times (the key arrow is "
        f"{key:g} px of residual); colour: its length in px. Noise looks random; arrows that "
        "line up over a region are a systematic misfit there.",
    )


def residual_cells_panel(data: ReportData) -> Panel | None:
    """RMS per image cell (colour) with the cell's mean residual vector (arrow)."""
    q, e = used_points_and_residuals(data)
    if q.shape[0] == 0:
        return None
    w, h = data.image_size
    cells = residual_cells(data)
    rows, cols = cells.count.shape
    fig = _figure(9, 9 * h / w + 0.9)
    ax = fig.subplots()
    rms = np.ma.masked_invalid(cells.rms)
    mesh = ax.pcolormesh(cells.u_edges, cells.v_edges, rms, cmap="magma_r", shading="flat",
                         vmin=0.0, edgecolors="0.85", linewidth=0.5)
    fig.colorbar(mesh, ax=ax, label="RMS residual in the cell (px)", shrink=0.8)
    uc, vc = cells.centres
    gu, gv = np.meshgrid(uc, vc)
    mean_len = np.linalg.norm(cells.mean, axis=-1)
    top = float(np.nanmax(mean_len)) if np.any(np.isfinite(mean_len)) else 0.0
    key = _nice(top) if top > 0 else 1.0
    cell = min(w / cols, h / rows)
    magnify = CELL_ARROW_FRACTION * cell / key
    ok = np.isfinite(mean_len)
    arrows = ax.quiver(gu[ok], gv[ok], cells.mean[..., 0][ok], cells.mean[..., 1][ok],
                       color="tab:cyan", angles="xy", scale_units="xy", scale=1.0 / magnify,
                       width=0.004, edgecolor="k", linewidth=0.4)
    ax.quiverkey(arrows, 0.8, 1.03, key, f"mean {key:g} px", labelpos="E",
                 coordinates="axes", color="tab:cyan")
    for i in range(rows):
        for j in range(cols):
            if cells.count[i, j]:
                ax.text(cells.u_edges[j] + 0.04 * w / cols, cells.v_edges[i] + 0.04 * h / rows,
                        str(cells.count[i, j]), fontsize=6, va="top", ha="left", color="0.3")
    _image_axes(ax, w, h, margin=0.0)
    ax.set_title(f"residuals binned in {cols}×{rows} cells (mean vector × {magnify:.3g})",
                 loc="left")
    filled = cells.count > 0
    worst = np.unravel_index(np.nanargmax(cells.rms), cells.rms.shape)
    enough = cells.count >= MIN_BIAS_POINTS
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(enough, mean_len / np.where(enough, cells.rms, 1.0), np.nan)
    if np.any(enough):
        worst_bias = np.unravel_index(np.nanargmax(ratio), ratio.shape)
        bias, bias_at = float(ratio[worst_bias]), [float(uc[worst_bias[1]]),
                                                  float(vc[worst_bias[0]])]
    else:
        bias, bias_at = None, None
    return Panel(
        name="residual_cells",
        title="Residuals by image region",
        figure=fig,
        numbers={
            "grid_cols_rows": [cols, rows],
            "cells_with_points": int(filled.sum()),
            "cell_rms_px_min_max": [float(np.nanmin(cells.rms)), float(np.nanmax(cells.rms))],
            "worst_cell_rms_px": float(cells.rms[worst]),
            "worst_cell_centre_px": [float(uc[worst[1]]), float(vc[worst[0]])],
            "largest_mean_residual_px": top,
            f"largest_mean_over_rms_cells_with_{MIN_BIAS_POINTS}_points": bias,
            "largest_mean_over_rms_cell_centre_px": bias_at,
            "mean_arrow_magnification": magnify,
        },
        caption=f"The image split into {cols}×{rows} cells; colour: RMS residual of the corners "
        f"observed in the cell (px, blank: no corner), arrow: their mean residual vector "
        f"magnified {magnify:.3g} times, small number: how many corners. A mean arrow that is "
        "a large part of the cell's RMS is a bias the model does not explain there.",
    )
