"""Report panels: each is a function ``ReportData -> Panel | None`` drawing one figure.

A panel function returns a :class:`Panel` (a matplotlib ``Figure`` plus its key numbers) or
None when it does not apply. :func:`jaxcal.report.write_report` draws the panels it is given,
by default :data:`DEFAULT_PANELS` (this module's residual, coverage and distortion panels); a
caller adds others by passing them (e.g. :func:`jaxcal.report.uncertainty.uncertainty_panel`).
Figures are made with ``matplotlib.figure.Figure`` directly, so
no pyplot state or global backend is touched.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp
import numpy as np

from jaxcal.report.data import (
    ReportData,
    cells_with_data,
    coverage_fraction,
    first_fold,
    image_corners_px,
    radius_summary,
    view_hulls,
)

CURVE_SAMPLES = 600
CORNER_LABELS = ("top-left", "top-right", "bottom-right", "bottom-left")


@dataclasses.dataclass
class Panel:
    """One figure of the report.

    Attributes:
      name: file stem of the PNG (``name.png``), unique within a report.
      title: heading in ``index.html``.
      figure: a ``matplotlib.figure.Figure`` (closed by the writer once saved).
      numbers: key numbers shown beside the figure (JSON-serialisable values).
      caption: one or two sentences on how to read the figure.
    """

    name: str
    title: str
    figure: Any
    numbers: dict[str, Any]
    caption: str = ""


PanelFn = Callable[[ReportData], "Panel | None"]


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=100, layout="constrained")


def _image_axes(ax, w: int, h: int, margin: float = 0.0) -> None:
    """Pixel axes over a ``w × h`` image (rows growing downwards), ``margin`` (fraction) around."""
    ax.set_xlim(-0.5 - margin * w, w - 0.5 + margin * w)
    ax.set_ylim(h - 0.5 + margin * h, -0.5 - margin * h)
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")


def _colors(n: int):
    from matplotlib import colormaps

    cmap = colormaps["tab20" if n > 10 else "tab10"]
    return [cmap(i % cmap.N) for i in range(n)]


def residuals_panel(data: ReportData) -> Panel | None:
    """Residual scatter (x/y, px, coloured by view) and per-view RMS bars."""
    cal = data.calibration
    if not any(r.size for r in data.residuals):
        return None
    fig = _figure(12, 5)
    ax_s, ax_b = fig.subplots(1, 2, width_ratios=(1, 1.4))
    colors = _colors(len(data.names))
    for v, (name, r) in enumerate(zip(data.names, data.residuals, strict=True)):
        ax_s.scatter(r[:, 0], r[:, 1], s=6, color=colors[v], alpha=0.8, label=name, linewidths=0)
    t = np.linspace(0, 2 * np.pi, 200)
    ax_s.plot(cal.rms_px * np.cos(t), cal.rms_px * np.sin(t), "k--", lw=1, label="RMS")
    ax_s.axhline(0, color="0.7", lw=0.5)
    ax_s.axvline(0, color="0.7", lw=0.5)
    ax_s.set_aspect("equal", adjustable="datalim")
    ax_s.set_xlabel("x residual (px)")
    ax_s.set_ylabel("y residual (px)")
    ax_s.set_title("reprojection residuals (observed − projected)")
    if len(data.names) <= 20:
        ax_s.legend(fontsize=6, ncol=2, markerscale=2, loc="best")
    per_view = np.asarray(cal.per_view_rms_px, dtype=np.float64)
    x = np.arange(len(per_view))
    ax_b.bar(x, per_view, color=colors)
    ax_b.axhline(cal.rms_px, color="k", ls="--", lw=1, label=f"overall RMS {cal.rms_px:.4f} px")
    ax_b.set_xticks(x, data.names, rotation=60, ha="right", fontsize=7)
    ax_b.set_ylabel("RMS (px)")
    ax_b.set_title("per-view RMS")
    ax_b.legend(fontsize=8)
    err = np.linalg.norm(np.concatenate(data.residuals), axis=1)
    worst = int(np.argmax(per_view))
    return Panel(
        name="residuals",
        title="Residuals",
        figure=fig,
        numbers={
            "rms_px": float(cal.rms_px),
            "max_residual_px": float(err.max()),
            "median_residual_px": float(np.median(err)),
            "worst_view": data.names[worst],
            "worst_view_rms_px": float(per_view[worst]),
            "rejected_points": len(cal.rejected),
        },
        caption="Left: every used corner's residual, one colour per view; the dashed circle "
        "has the overall RMS as radius. Right: RMS per view.",
    )


def coverage_panel(data: ReportData) -> Panel:
    """All corners over the image rectangle, with each view's board outline."""
    w, h = data.image_size
    fig = _figure(8, 8 * h / w + 0.8)
    ax = fig.subplots()
    colors = _colors(len(data.names))
    box = np.vstack([image_corners_px((w, h)), image_corners_px((w, h))[:1]])
    ax.plot(box[:, 0], box[:, 1], "k-", lw=1.5)
    for v, (hull, q, u) in enumerate(
        zip(view_hulls(data), data.image_points, data.used, strict=True)
    ):
        if hull.shape[0] >= 3:
            ax.fill(hull[:, 0], hull[:, 1], color=colors[v], alpha=0.12, lw=0)
            closed = np.vstack([hull, hull[:1]])
            ax.plot(closed[:, 0], closed[:, 1], color=colors[v], lw=0.8)
        ax.scatter(q[u, 0], q[u, 1], s=4, color=colors[v], linewidths=0)
        if np.any(~u):
            ax.scatter(q[~u, 0], q[~u, 1], s=30, marker="x", color="red", linewidths=1)
    _image_axes(ax, w, h, margin=0.02)
    frac = coverage_fraction(data)
    cells = cells_with_data(data)
    ax.set_title(f"coverage: {100 * frac:.1f}% of the image inside a board outline")
    n_rejected = int(sum(int(np.sum(~u)) for u in data.used))
    return Panel(
        name="coverage",
        title="Coverage of the image",
        figure=fig,
        numbers={
            "coverage_fraction": frac,
            "cells_3x3_with_corners": int(np.count_nonzero(cells)),
            "corners_per_cell_3x3": cells.tolist(),
            "n_corners": int(sum(q.shape[0] for q in data.image_points)),
            "rejected_points_shown": n_rejected,
        },
        caption="All corners (one colour per view, rejected points as red crosses) and each "
        "board's outline over the image rectangle. Distortion is only measured where there "
        "are corners.",
    )


def _index(r: np.ndarray, at: float | None) -> int:
    return r.size if at is None else max(int(np.searchsorted(r, at)) + 1, 2)


def distortion_panel(data: ReportData) -> Panel:
    """``L(r)`` and ``r_d(r) = r·L(r)`` with the data's radius range and the image corners."""
    cal = data.calibration
    model, coeffs = cal.camera.model, cal.camera.coeffs
    rs = radius_summary(data)
    r_data_max = float(rs.data_r.max()) if rs.data_r.size else 0.0
    r_data_min = float(rs.data_r.min()) if rs.data_r.size else 0.0
    ok_r = rs.corner_r[rs.corner_ok]
    r_hi = max(r_data_max, float(ok_r.max()) if ok_r.size else 0.0)
    if not rs.corner_ok.all():
        r_hi = max(r_hi, 1.5 * r_data_max)
    r_hi = 1.1 * max(r_hi, 1e-3)
    r = np.linspace(0.0, r_hi, CURVE_SAMPLES)
    L = np.asarray(model.radial_factor(coeffs, jnp.asarray(r)))
    r_d = r * L
    fold = first_fold(r, r_d)

    fig = _figure(12, 4.8)
    ax_l, ax_d = fig.subplots(1, 2)
    for ax, y, label in ((ax_l, L, "L(r) = r_d / r"), (ax_d, r_d, "r_d(r) = r·L(r)")):
        ax.plot(r, y, "C0-", lw=2, label=label)
        ax.axvspan(r_data_min, r_data_max, color="C2", alpha=0.15, label="radius range of the data")
        if fold is not None:
            ax.axvline(fold, color="red", lw=1.5, label=f"fold-over r = {fold:.3f}")
        for j, r_k in enumerate(ok_r):
            ax.axvline(r_k, color="C1", ls=":", lw=1.2, label=None if j else "image corners")
        ax.set_xlabel("undistorted normalised radius r")
        ax.set_xlim(0, r_hi)
        ax.grid(alpha=0.3)
    ax_l.set_ylabel("L(r)")
    ax_l.set_title(f"radial distortion factor ({model.name})")
    ax_d.plot(r, r, color="0.6", ls="--", lw=1, label="no distortion")
    for r_d_k, ok in zip(rs.corner_r_d, rs.corner_ok, strict=True):
        ax_d.axhline(r_d_k, color="C1" if ok else "red", lw=0.8, ls="-." if ok else "-")
    failed = [CORNER_LABELS[k] for k in range(4) if not rs.corner_ok[k]]
    if failed:
        msg = "no undistortion for: " + ", ".join(failed)
        ax_d.text(0.02, 0.97, msg, transform=ax_d.transAxes, va="top", color="red", fontsize=9)
    # past a fold-over r_d may plunge: keep the axis on the part that matters
    top = max(float(np.nanmax(rs.corner_r_d)), float(np.nanmax(r_d[: _index(r, fold)])))
    ax_d.set_ylim(-0.05 * top, 1.2 * top)
    ax_d.set_ylabel("distorted radius r_d")
    ax_d.set_title("radial map (corners' r_d as horizontal lines)")
    ax_l.legend(fontsize=8, loc="best")
    ax_d.legend(fontsize=8, loc="lower right")
    corners = {
        CORNER_LABELS[k]: (float(rs.corner_r[k]) if rs.corner_ok[k] else None) for k in range(4)
    }
    return Panel(
        name="distortion",
        title="Distortion curve",
        figure=fig,
        numbers={
            "model": model.name,
            "data_radius_min": r_data_min,
            "data_radius_max": r_data_max,
            "data_points_not_undistorted": rs.data_failed,
            "image_corner_radius": corners,
            "image_corner_distorted_radius": [float(v) for v in rs.corner_r_d],
            "image_corners_not_undistorted": failed,
            "fold_over_radius_in_plot": fold,
            "L_at_data_radius_max": float(
                np.asarray(model.radial_factor(coeffs, jnp.asarray(r_data_max)))
            ),
        },
        caption="The radial factor L(r) in the undistorted normalised radius r (tangential "
        "and prism terms not shown). Green: radii the data cover; dotted orange: the "
        "undistorted radius of the 4 image corners (missing where the undistortion fails, "
        "listed in red). Beyond the green band the curve is an extrapolation.",
    )


DEFAULT_PANELS: tuple[PanelFn, ...] = (residuals_panel, coverage_panel, distortion_panel)
