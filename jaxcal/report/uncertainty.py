"""Report panel: the projection-uncertainty heat map (:mod:`jaxcal.diff.uncertainty`).

Not among :data:`jaxcal.report.DEFAULT_PANELS`: importing :mod:`jaxcal.diff` loads its
hand-eye and stability parts and optimistix, which the rest of the report does not need. A
caller that wants the panel passes it,
``write_report(out_dir, cal, data, panels=(*DEFAULT_PANELS, uncertainty_panel))``.
"""

from __future__ import annotations

import numpy as np

from jaxcal.diff.uncertainty import (
    CORNER_LABELS,
    calibration_uncertainty,
    image_corners,
    uncertainty_map,
)
from jaxcal.report.data import ReportData
from jaxcal.report.panels import Panel, _figure, _image_axes

MAP_COLUMNS = 64  # heat-map samples across the image width


def _px(v: float | None) -> str:
    """A pixel figure of the summary, or n/a where the model could not unproject the pixel."""
    return "n/a" if v is None else f"{v:.3g} px"


def uncertainty_panel(data: ReportData) -> Panel | None:
    """Heat map of the 1σ reprojection uncertainty (px, worst direction, camera frame fixed).

    Args:
      data: the report's :class:`~jaxcal.report.data.ReportData`.

    Returns:
      A :class:`~jaxcal.report.panels.Panel`, or None when the calibration has no finite
      covariance.
    """
    cal = data.calibration
    summary = calibration_uncertainty(cal)
    if summary is None:
        return None
    w, h = data.image_size
    u, v, m = uncertainty_map(cal.camera, np.asarray(cal.covariance), (w, h), MAP_COLUMNS)
    fig = _figure(8, 8 * h / w + 0.8)
    ax = fig.subplots()
    im = ax.pcolormesh(u, v, m, shading="auto", cmap="viridis")
    fig.colorbar(im, ax=ax, label="1σ reprojection uncertainty (px)")
    levels = np.nanpercentile(m, [25, 50, 75]) if np.any(np.isfinite(m)) else []
    if len(levels) and np.all(np.diff(levels) > 0):
        cs = ax.contour(u, v, m, levels=levels, colors="w", linewidths=0.8)
        ax.clabel(cs, fmt="%.3g", fontsize=8)
    for q in data.image_points:
        ax.scatter(q[:, 0], q[:, 1], s=2, color="k", alpha=0.4, linewidths=0)
    _image_axes(ax, w, h)
    ax.set_title(
        f"projection uncertainty: centre {_px(summary['centre'])}, worst "
        f"{_px(summary['worst_on_grid'])}"
    )
    for (x, y), val in zip(image_corners((w, h)), summary["corners"], strict=True):
        if val is not None:
            ax.annotate(
                f"{val:.3g}",
                (min(max(x, 0), w - 1), min(max(y, 0), h - 1)),
                color="w",
                fontsize=9,
                ha="left" if x < w / 2 else "right",
                va="top" if y < h / 2 else "bottom",
            )
    return Panel(
        name="uncertainty",
        title="Projection uncertainty",
        figure=fig,
        numbers={"projection_uncertainty_px": summary},
        caption="Expected reprojection error (1σ along the worst direction, pixels) caused by "
        "the uncertainty of the fitted intrinsics and distortion (σ²·S⁻¹, poses eliminated), for "
        "a point fixed in the camera frame; corners (dots) show where the data are. "
        f"Corner values: {', '.join(CORNER_LABELS)}.",
    )
