"""Rig reports: the rig-geometry panel and ``report.html`` of :func:`jaxcal.rig.calibrate_rig`.

:func:`rig_geometry_panel` draws a rig from its transforms alone: every camera as a small
frustum (apex at its centre, opening along its optical axis z) and every frame's board as its
outline, in the reference camera's frame (``docs/conventions.md``: x right, y down, z forward),
seen from above (x–z) and from the side (z–y). :func:`write_rig_report` writes one
:func:`jaxcal.report.write_report` per camera (the panels it is given) into
``report/<camera>/`` and a ``report.html`` beside the folder with the rig's key numbers, the
geometry figure and links to the per-camera reports. matplotlib is imported only when drawing;
without it nothing is written and ``skipped`` says why.
"""

from __future__ import annotations

import dataclasses
import html
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal.io._json import dumps, to_json_value
from jaxcal.report.panels import Panel, _colors, _figure
from jaxcal.report.writer import MATPLOTLIB_MISSING, PNG_DPI, _have_matplotlib, _table

FRUSTUM_HALF_FOV = 0.35  # tan of the half opening drawn for a camera (drawing only)


def camera_centres(T_cam_ref: Any) -> np.ndarray:
    """(C, 3): the centre of camera c in the reference frame, ``-R_cam_refᵀ t_cam_ref``."""
    T = np.asarray(T_cam_ref, dtype=np.float64)
    return -np.einsum("cji,cj->ci", T[:, :3, :3], T[:, :3, 3])


def relative_pose(T_cam_ref: Any, a: int, b: int) -> tuple[float, float]:
    """Baseline ``|t_b_a|`` (length unit) and rotation angle (degrees) of camera b from a."""
    T = np.asarray(T_cam_ref, dtype=np.float64)
    T_b_a = T[b] @ np.linalg.inv(T[a])
    cos = (np.trace(T_b_a[:3, :3]) - 1.0) / 2.0
    return float(np.linalg.norm(T_b_a[:3, 3])), float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def _outline(board_points: Any | None) -> np.ndarray:
    """(5, 3) closed outline of the board's points in the board frame (unit square if None)."""
    if board_points is None:
        lo, hi = np.zeros(2), np.ones(2)
    else:
        P = np.asarray(board_points, dtype=np.float64).reshape(-1, 3)
        lo, hi = P[:, :2].min(axis=0), P[:, :2].max(axis=0)
    xy = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]], [lo[0], lo[1]]])
    return np.concatenate([xy, np.zeros((5, 1))], axis=1)


def _frustum(T_ref_cam: np.ndarray, size: float) -> list[np.ndarray]:
    """Line strips (reference frame) of a frustum of depth ``size`` for a camera at T_ref_cam."""
    a = FRUSTUM_HALF_FOV * size
    far = np.array([[-a, -a, size], [a, -a, size], [a, a, size], [-a, a, size], [-a, -a, size]])
    o = np.zeros(3)
    strips = [far] + [np.stack([o, c]) for c in far[:4]] + [np.stack([o, [0, -a, 0]])]  # y up
    return [s @ T_ref_cam[:3, :3].T + T_ref_cam[:3, 3] for s in strips]


def rig_geometry_panel(
    T_cam_ref: Any,
    T_ref_board: Any | None = None,
    *,
    camera_names: Sequence[str] | None = None,
    frame_names: Sequence[str] | None = None,
    board_points: Any | None = None,
    seen: Any | None = None,
    unit: str = "",
) -> Panel:
    """The rig seen from above (x–z) and from the side (z–y), in the reference camera's frame.

    Args:
      T_cam_ref: (C, 4, 4), camera c from the reference camera (``x_c = T_cam_ref[c] x_ref``).
      T_ref_board: (F, 4, 4), each frame's board in the reference frame (None: cameras only).
      camera_names: C names (default ``0 … C−1``).
      frame_names: F names, for the key numbers (default ``0 … F−1``).
      board_points: (N, 3) board points in the board frame (its outline is drawn; default a
        unit square).
      seen: (C, F) bool, which camera saw which frame (frames seen by none are drawn grey).
      unit: the length unit of the transforms, for the axis labels (e.g. ``"m"``).

    Returns:
      A :class:`~jaxcal.report.panels.Panel` named ``rig_geometry``; its numbers are each
      camera's centre and its baseline and rotation from the reference camera.
    """
    T = np.asarray(T_cam_ref, dtype=np.float64).reshape(-1, 4, 4)
    C = T.shape[0]
    names = [str(n) for n in (camera_names if camera_names is not None else range(C))]
    boards = (np.zeros((0, 4, 4)) if T_ref_board is None
              else np.asarray(T_ref_board, dtype=np.float64).reshape(-1, 4, 4))
    F = boards.shape[0]
    fnames = [str(n) for n in (frame_names if frame_names is not None else range(F))]
    seen_any = (np.ones(F, bool) if seen is None
                else np.asarray(seen, dtype=bool).reshape(C, F).any(axis=0))
    centres = camera_centres(T)
    outline = _outline(board_points)
    board_pts = [outline @ B[:3, :3].T + B[:3, 3] for B in boards]
    extent_pts = np.concatenate([centres, *board_pts]) if board_pts else centres
    extent = float(np.ptp(extent_pts, axis=0).max()) if len(extent_pts) > 1 else 1.0
    spread = float(np.ptp(centres, axis=0).max()) if C > 1 else 0.0
    size = max(0.3 * spread, 0.08 * extent, 1e-9)  # frustum depth: visible, below the baseline
    fig = _figure(12, 5.5)
    ax_top, ax_side = fig.subplots(1, 2)
    colors = _colors(C)
    lab = f" ({unit})" if unit else ""
    views = ((ax_top, 0, 2, "from above (x–z)", f"x{lab}", f"z{lab}", False),
             (ax_side, 2, 1, "from the side (z–y)", f"z{lab}", f"y{lab}, down", True))
    for ax, i, j, title, xl, yl, flip in views:
        for f, P in enumerate(board_pts):
            ax.plot(P[:, i], P[:, j], color="0.35" if seen_any[f] else "0.8", lw=0.8)
        for c in range(C):
            T_ref_cam = np.linalg.inv(T[c])
            for k, s in enumerate(_frustum(T_ref_cam, size)):
                ax.plot(s[:, i], s[:, j], color=colors[c], lw=1.4 if k else 1.0)
            ax.plot(centres[c, i], centres[c, j], "o", color=colors[c], ms=4,
                    label=names[c] if ax is ax_top else None)
        ax.set_aspect("equal", adjustable="datalim")
        if flip:
            ax.invert_yaxis()
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_title(title)
        ax.grid(True, lw=0.3)
    if C <= 20:
        ax_top.legend(fontsize=7, loc="best")
    numbers: dict[str, Any] = {"cameras": C, "frames": F}
    for c in range(1, C):
        base, rot = relative_pose(T, 0, c)
        numbers[f"{names[c]}: baseline from {names[0]}{lab}"] = base
        numbers[f"{names[c]}: rotation from {names[0]} (deg)"] = rot
    for c in range(C):
        numbers[f"{names[c]}: centre{lab}"] = centres[c].tolist()
    if F:
        dist = [float(np.linalg.norm(B[:3, 3])) for B in boards]
        numbers[f"board distance from {names[0]}, min–max{lab}"] = [min(dist), max(dist)]
        numbers["frames seen by no camera"] = [n for n, s in zip(fnames, seen_any, strict=True)
                                               if not s]
    return Panel(
        name="rig_geometry",
        title="Rig geometry",
        figure=fig,
        numbers=numbers,
        caption=f"Cameras (frustum along the optical axis, apex at the centre, short tick "
        f"towards −y) and boards (outline, one per frame) in camera {names[0]}'s frame. "
        "Left: seen from above; right: from the side, y pointing down.",
    )


@dataclasses.dataclass(frozen=True)
class RigReportResult:
    """What :func:`write_rig_report` wrote.

    Attributes:
      index: ``report.html`` (None when skipped).
      figures: the rig's PNGs.
      cameras: per camera the :class:`~jaxcal.report.ReportResult` of its own report.
      numbers: the rig panel's key numbers.
      skipped: why nothing was written (matplotlib missing), else None.
      failed_panels: ``(panel, error)`` of every panel that raised, camera panels prefixed.
    """

    index: Path | None
    figures: tuple[Path, ...]
    cameras: tuple[Any, ...]
    numbers: dict[str, Any]
    skipped: str | None = None
    failed_panels: tuple[tuple[str, str], ...] = ()


def write_rig_report(
    out_dir: str | os.PathLike,
    rig: Any,
    corner_sets: Sequence[Any],
    *,
    pairs: Sequence[tuple[int, int]] = (),
    panels: Sequence[Any] | None = None,
    unit: str = "",
    notes: Sequence[str] = (),
) -> RigReportResult:
    """Write ``report.html`` and ``report/`` (rig figure, one report per camera) in ``out_dir``.

    Args:
      out_dir: the folder of ``report.html`` (created).
      rig: a :class:`jaxcal.rig.RigCalibration` (``camera_names``, ``cameras``, ``T_cam_ref``,
        ``T_ref_board``, ``frame_names``, ``seen``, RMS figures, ``status``, ``iterations``).
      corner_sets: per camera the data it was fitted to, views named by frame key.
      pairs: camera index pairs ``(a, b)`` whose baseline and rotation are tabulated.
      panels: each camera report's panels (default :data:`jaxcal.report.DEFAULT_PANELS`).
      unit: the length unit (board unit), for labels.
      notes: lines shown under the result table (e.g. skipped stereo files).
    """
    from jaxcal.report import DEFAULT_PANELS, write_report

    out = Path(out_dir)
    if not _have_matplotlib():
        return RigReportResult(None, (), (), {}, skipped=MATPLOTLIB_MISSING)
    folder = out / "report"
    folder.mkdir(parents=True, exist_ok=True)
    names = [str(n) for n in rig.camera_names]
    failed: list[tuple[str, str]] = []
    figures: list[Path] = []
    numbers: dict[str, Any] = {}
    board = np.asarray(corner_sets[0].object_points[0]) if corner_sets else None
    try:
        panel = rig_geometry_panel(rig.T_cam_ref, rig.T_ref_board, camera_names=names,
                                   frame_names=rig.frame_names, board_points=board,
                                   seen=rig.seen, unit=unit)
        path = folder / f"{panel.name}.png"
        panel.figure.savefig(path, dpi=PNG_DPI)
        figures.append(path)
        numbers = to_json_value(panel.numbers)
    except Exception as exc:  # noqa: BLE001 - the camera reports must still be written
        panel = None
        failed.append(("rig_geometry_panel", f"{type(exc).__name__}: {exc}"))
    cams = []
    for name, cal, cs in zip(names, rig.cameras, corner_sets, strict=True):
        r = write_report(folder / name, cal, cs,
                         panels=DEFAULT_PANELS if panels is None else panels)
        cams.append(r)
        failed.extend((f"{name}: {p}", e) for p, e in r.failed_panels)
    (folder / "summary.json").write_text(dumps(to_json_value(
        {"rig": _key_numbers(rig, pairs, unit), "panels": {"rig_geometry": numbers},
         "failed_panels": [{"panel": p, "error": e} for p, e in failed]})) + "\n")
    index = out / "report.html"
    index.write_text(_html(rig, pairs, unit, panel, numbers, names, notes, failed),
                     encoding="utf-8")
    return RigReportResult(index, tuple(figures), tuple(cams), numbers, None, tuple(failed))


def _key_numbers(rig: Any, pairs: Sequence[tuple[int, int]], unit: str) -> dict[str, Any]:
    names = [str(n) for n in rig.camera_names]
    out: dict[str, Any] = {
        "status": str(rig.status),
        "iterations": int(rig.iterations),
        "rms_px": float(rig.rms_px),
        "per_camera_rms_px": dict(zip(names, np.asarray(rig.per_camera_rms_px).tolist(),
                                      strict=True)),
        "frames": len(rig.frame_names),
    }
    for a, b in pairs:
        base, rot = relative_pose(rig.T_cam_ref, a, b)
        out[f"{names[a]}-{names[b]}"] = {f"baseline{f' ({unit})' if unit else ''}": base,
                                         "rotation_deg": rot}
    return out


def _html(rig, pairs, unit, panel, numbers, names, notes, failed) -> str:
    lab = f" ({unit})" if unit else ""
    head = [("status", rig.status), ("iterations", rig.iterations),
            ("RMS (px)", f"{float(rig.rms_px):.6f}"), ("cameras", len(names)),
            ("frames", len(rig.frame_names))]
    cams = []
    for c, (name, cal) in enumerate(zip(names, rig.cameras, strict=True)):
        K = np.asarray(cal.K)
        cams.append((f"{name} ({cal.model.name}, {int(np.asarray(rig.seen)[c].sum())} frames)",
                     f"RMS {float(rig.per_camera_rms_px[c]):.4f} px; fx {K[0, 0]:.6g}, "
                     f"fy {K[1, 1]:.6g}, cx {K[0, 2]:.6g}, cy {K[1, 2]:.6g}"))
    pair_rows = []
    for a, b in pairs:
        base, rot = relative_pose(rig.T_cam_ref, a, b)
        pair_rows.append((f"{names[a]} → {names[b]}", f"baseline {base:.6g}{lab}, rotation "
                                                       f"{rot:.4f}°"))
    frames = [(n, f"{v:.4f}") for n, v in zip(rig.frame_names, rig.per_frame_rms_px, strict=True)]
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>jaxcal rig report</title>",
        "<style>body{font-family:sans-serif;max-width:1250px;margin:auto}"
        "table{border-collapse:collapse;margin:0.5em 0}th,td{border:1px solid #ccc;"
        "padding:2px 8px;text-align:left}img{max-width:100%}.cols{display:flex;gap:2em;"
        "flex-wrap:wrap}</style></head><body>",
        "<h1>jaxcal rig report</h1><div class='cols'>",
        "<div><h3>Result</h3>" + _table(head) + "</div>",
        "<div><h3>Cameras</h3>" + _table(cams) + "</div>",
    ]
    if pair_rows:
        parts.append("<div><h3>Pairs</h3>" + _table(pair_rows) + "</div>")
    parts.append("<div><h3>Per-frame RMS (px)</h3>" + _table(frames) + "</div></div>")
    parts.extend(f"<p>{html.escape(n)}</p>" for n in notes)
    if panel is not None:
        parts.append(f"<h2>{html.escape(panel.title)}</h2>")
        parts.append(f"<img src='report/{html.escape(panel.name)}.png' "
                     f"alt='{html.escape(panel.title)}'>")
        parts.append(f"<p>{html.escape(panel.caption)}</p>")
        parts.append(_table(list(numbers.items())))
    parts.append("<h2>Per-camera reports</h2><ul>")
    parts.extend(f"<li><a href='report/{html.escape(n)}/index.html'>{html.escape(n)}</a></li>"
                 for n in names)
    parts.append("</ul>")
    if failed:
        parts.append("<h2>Panels that failed</h2>" + _table(failed))
    parts.append("</body></html>\n")
    return "\n".join(parts)
