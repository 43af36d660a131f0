"""``write_report``: draw the panels to PNGs and an ``index.html`` with the key numbers.

With ``embed=True`` every figure is also written into ``index.html`` itself, as a base64 PNG
``data:`` URI (RFC 2397), so that the one file shows the whole report wherever it is copied;
the PNGs beside it are written either way. :func:`page`, :func:`image_tag` and
:func:`panel_section` are the HTML pieces the other reports (:mod:`jaxcal.report.rig`,
:mod:`jaxcal.report.handeye`) share.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import io
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from jaxcal.io._json import dumps, to_json_value
from jaxcal.report.data import make_report_data
from jaxcal.report.panels import DEFAULT_PANELS, PanelFn

if TYPE_CHECKING:
    from jaxcal.calib.result import Calibration

PNG_DPI = 100
MATPLOTLIB_MISSING = "the report needs matplotlib, which is not installed: pip install jaxcal[plot]"


@dataclasses.dataclass(frozen=True)
class ReportResult:
    """What :func:`write_report` wrote.

    Attributes:
      out_dir: the report folder.
      index: path of ``index.html`` (None when skipped).
      figures: paths of the PNGs, in panel order.
      numbers: ``{panel name: key numbers}`` (also written to ``summary.json``).
      skipped: why no report was written (matplotlib missing), else None.
      failed_panels: ``(panel function name, error)`` for panels that raised.
    """

    out_dir: Path
    index: Path | None
    figures: tuple[Path, ...]
    numbers: dict[str, dict[str, Any]]
    skipped: str | None = None
    failed_panels: tuple[tuple[str, str], ...] = ()


def _have_matplotlib() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def save_png(figure: Any, path: Path, embed: bool = False) -> str:
    """Save ``figure`` as ``path`` (PNG, :data:`PNG_DPI`); return the ``src`` of its ``<img>``:
    a ``data:image/png;base64,…`` URI with ``embed``, else the file name (relative path)."""
    buf = io.BytesIO()
    figure.savefig(buf, format="png", dpi=PNG_DPI)
    png = buf.getvalue()
    path.write_bytes(png)
    if embed:
        return "data:image/png;base64," + base64.b64encode(png).decode("ascii")
    return path.name


STYLE = (
    "<style>body{font-family:sans-serif;max-width:1250px;margin:auto}"
    "table{border-collapse:collapse;margin:0.5em 0}th,td{border:1px solid #ccc;"
    "padding:2px 8px;text-align:left}img{max-width:100%}.cols{display:flex;gap:2em;"
    "flex-wrap:wrap}</style>"
)


def page(title: str, parts: Sequence[str]) -> str:
    """A whole HTML page: ``title`` as ``<title>`` and ``<h1>``, then ``parts`` (HTML)."""
    t = html.escape(title)
    head = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{t}</title>"
            "<link rel='icon' href='data:,'>" + STYLE + f"</head><body><h1>{t}</h1>")
    return "\n".join([head, *parts, "</body></html>\n"])


def image_tag(src: str, alt: str) -> str:
    """``<img>`` with ``src`` (a relative path or a ``data:`` URI; quoted, not escaped)."""
    return f"<img src='{html.escape(src, quote=True)}' alt='{html.escape(alt)}'>"


def panel_section(panel: Any, src: str, numbers: dict[str, Any]) -> str:
    """A panel's heading, image, caption and key-number table."""
    parts = [f"<section id='{html.escape(panel.name)}'><h2>{html.escape(panel.title)}</h2>",
             image_tag(src, panel.title)]
    if panel.caption:
        parts.append(f"<p>{html.escape(panel.caption)}</p>")
    parts.append(_table(list(numbers.items())) + "</section>")
    return "\n".join(parts)


def draw_panels(panels: Sequence[Any], data: Any, out: Path, embed: bool):
    """Draw every panel of ``data`` and save its PNG in ``out`` (every report's loop).

    A panel function returns a ``Panel`` or None (nothing to show); one that raises is left
    out and listed. Returns ``(PNG paths, {name: key numbers}, [(function, error)], the
    panels drawn, {name: image source for the page})``.

    Raises:
      ValueError: two panels with the same name.
    """
    written, numbers, failed, shown, sources = [], {}, [], [], {}
    for fn in panels:
        try:
            panel = fn(data)
        except Exception as exc:  # noqa: BLE001 - one broken panel must not lose the others
            failed.append((getattr(fn, "__name__", repr(fn)), f"{type(exc).__name__}: {exc}"))
            continue
        if panel is None:
            continue
        if panel.name in numbers:
            raise ValueError(f"report: two panels are named {panel.name!r}")
        path = out / f"{panel.name}.png"
        sources[panel.name] = save_png(panel.figure, path, embed)
        written.append(path)
        numbers[panel.name] = to_json_value(panel.numbers)
        shown.append(panel)
    return written, numbers, failed, shown, sources


def write_report(
    out_dir: str | os.PathLike,
    calibration: Calibration,
    observations_or_corner_set: Any,
    panels: Sequence[PanelFn] = DEFAULT_PANELS,
    *,
    embed: bool = False,
    extra: dict[str, Any] | None = None,
) -> ReportResult:
    """Write the calibration report: one PNG per panel, ``index.html`` and ``summary.json``.

    Args:
      out_dir: folder to write into (created).
      calibration: the result.
      observations_or_corner_set: the data it was fitted to (``Observations`` or ``CornerSet``).
      panels: the panel functions to draw, in order (default
        :data:`jaxcal.report.panels.DEFAULT_PANELS`: residual scatter and per-view RMS,
        coverage, distortion curve; add e.g.
        :func:`jaxcal.report.uncertainty.uncertainty_panel`, or all of
        :func:`jaxcal.report.catalogue.calibration_panels`).
      embed: also put the figures into ``index.html`` as ``data:`` URIs (a self-contained
        page); otherwise it refers to the PNGs beside it by relative path.
      extra: added to ``ReportData.extra`` for the panels (e.g. ``{"image_paths": {view name:
        image file}}`` for :func:`jaxcal.report.undistorted.undistorted_image_panel`).

    Returns:
      A :class:`ReportResult`. If matplotlib is not installed nothing is written and
      ``skipped`` says why. A panel that raises is left out and listed in ``failed_panels``
      (the others are still written).
    """
    out = Path(out_dir)
    if not _have_matplotlib():
        return ReportResult(out, None, (), {}, skipped=MATPLOTLIB_MISSING)
    data = make_report_data(calibration, observations_or_corner_set)
    data.extra.update(extra or {})
    out.mkdir(parents=True, exist_ok=True)
    written, numbers, failed, shown, sources = draw_panels(panels, data, out, embed)
    summary = {
        "calibration": _key_numbers(calibration),
        "panels": numbers,
        "failed_panels": [{"panel": n, "error": e} for n, e in failed],
    }
    (out / "summary.json").write_text(dumps(summary) + "\n")
    index = out / "index.html"
    index.write_text(_html(calibration, shown, numbers, failed, sources), encoding="utf-8")
    return ReportResult(out, index, tuple(written), numbers, None, tuple(failed))


def _key_numbers(cal: Calibration) -> dict[str, Any]:
    return to_json_value(
        {
            "model": cal.model.name,
            "status": cal.status,
            "iterations": int(cal.iterations),
            "rms_px": float(cal.rms_px),
            "n_views": len(cal.view_names),
            "n_points": int(cal.n_points),
            "camera_matrix": np.asarray(cal.K).tolist(),
            "dist_coeffs": dict(
                zip(cal.model.coeff_names, np.asarray(cal.dist_coeffs).tolist(), strict=True)
            ),
            "std_dev": dict(zip(cal.param_names, np.asarray(cal.std_dev).tolist(), strict=True)),
            "rejected": len(cal.rejected),
        }
    )


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):
        return "; ".join(f"{k}: {_fmt(x)}" for k, x in v.items())
    return "—" if v is None else str(v)


def _table(rows: Sequence[tuple[str, Any]]) -> str:
    body = "".join(
        f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(_fmt(v))}</td></tr>" for k, v in rows
    )
    return f"<table>{body}</table>"


def _html(cal, panels, numbers, failed, sources) -> str:
    K = np.asarray(cal.K)
    std = dict(zip(cal.param_names, np.asarray(cal.std_dev, dtype=float), strict=True))

    def with_std(names, values) -> list[tuple[str, str]]:
        return [
            (n, f"{v:.6g} ± {std.get(n, float('nan')):.2g}")
            for n, v in zip(names, values, strict=True)
        ]

    intr = with_std(("fx", "fy", "cx", "cy", "skew"), (K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]))
    dist = with_std(cal.model.coeff_names, np.asarray(cal.dist_coeffs))
    head = [
        ("model", cal.model.name),
        ("status", cal.status),
        ("iterations", cal.iterations),
        ("RMS (px)", f"{cal.rms_px:.6f}"),
        ("views", len(cal.view_names)),
        ("points", cal.n_points),
        ("rejected points", len(cal.rejected)),
        ("image size (px)", f"{cal.image_size[0]} x {cal.image_size[1]}"),
    ]
    views = [(n, f"{v:.4f}") for n, v in zip(cal.view_names, cal.per_view_rms_px, strict=True)]
    parts = [
        "<div class='cols'>",
        "<div><h3>Result</h3>" + _table(head) + "</div>",
        "<div><h3>Intrinsics (± 1σ)</h3>" + _table(intr) + "</div>",
        "<div><h3>Distortion (± 1σ)</h3>" + _table(dist) + "</div>",
        "<div><h3>Per-view RMS (px)</h3>" + _table(views) + "</div></div>",
    ]
    parts.extend(panel_section(p, sources[p.name], numbers[p.name]) for p in panels)
    if failed:
        parts.append("<h2>Panels that failed</h2>" + _table(failed))
    return page("jaxcal calibration report", parts)
