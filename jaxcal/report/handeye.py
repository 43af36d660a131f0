"""Hand-eye report: per-pose residuals, consistency spread and motion diversity (``jaxcal handeye
--report``).

For a solution ``(X, Z)`` of ``A'_i X = Z B'_i`` (:mod:`jaxcal.handeye.poses`; ``A'_i`` the
robot pose ``T_base_gripper_i``, ``B'_i`` the camera's target pose or its inverse), the report
draws, from a :class:`jaxcal.handeye.HandEyeResult` and the poses it was solved from:

- **residuals**: each pose's residual of ``Z⁻¹ A'_i X B'_i⁻¹``, rotation (degrees) and
  translation (mm) (:func:`jaxcal.handeye.diagnostics.pose_residuals`), outlier poses in red;
  from corners also the chain reprojection RMS per view (px);
- **consistency**: the constant transform predicted by every pose, ``Z_i = A'_i X B'_i⁻¹``,
  about its chordal mean: translation offsets (mm) and rotation angle (degrees) per pose, the
  spread of :func:`jaxcal.handeye.diagnostics.consistency`;
- **motion**: the relative robot motions of all pairs ``i < j``, ``A_ij = A'_j⁻¹ A'_i``: their
  rotation axes on a sphere (an equal-area map of the hemisphere, axes of either sign folded onto
  it) and a histogram of their angles, the singular values of the angle-weighted axes
  (:class:`jaxcal.handeye.poses.MotionReport`), and how well each pair's robot and camera
  rotation angles agree (the screw-angle invariant of Chen, 1991, "A screw motion approach to
  uniqueness analysis of head-eye geometry": ``angle(A_ij) = angle(B_ij)`` for consistent data).

Rotation axes spread over the sphere and angles well above
:data:`jaxcal.handeye.poses.MIN_PAIR_ANGLE_DEG` make ``X`` well determined (Tsai and Lenz, 1989,
"A new technique for fully autonomous and efficient 3D robotics hand/eye calibration").
:func:`write_handeye_report` writes ``index.html`` (figures embedded as ``data:`` URIs unless
``embed=False``), one PNG per panel and ``summary.json``. matplotlib is imported only when drawing.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal.geometry import so3
from jaxcal.handeye import diagnostics
from jaxcal.handeye.poses import MIN_PAIR_ANGLE_DEG, all_pairs
from jaxcal.io._json import dumps, to_json_value
from jaxcal.report.panels import Panel, _figure
from jaxcal.report.writer import (
    MATPLOTLIB_MISSING,
    ReportResult,
    _have_matplotlib,
    _table,
    draw_panels,
    page,
    panel_section,
)

MAX_BAR_LABELS = 40  # pose names on the bar charts' axis up to this many poses


def _inv(T: np.ndarray) -> np.ndarray:
    return diagnostics._inv(np.asarray(T, dtype=np.float64))


@dataclasses.dataclass(frozen=True)
class HandEyeData:
    """What the hand-eye panels draw (host-side numpy).

    Attributes:
      result: the :class:`jaxcal.handeye.HandEyeResult`.
      A_prime, B_prime: ``(n, 4, 4)`` the sides of ``A'_i X = Z B'_i`` (metres).
      names: n pose names (the CSV keys or the view names).
    """

    result: Any
    A_prime: np.ndarray
    B_prime: np.ndarray
    names: tuple[str, ...]


def make_handeye_data(result: Any, T_base_gripper: Any, T_cam_target: Any | None = None,
                      names: Sequence[str] | None = None) -> HandEyeData:
    """The report data of ``result`` solved from these poses.

    Args:
      result: a :class:`jaxcal.handeye.HandEyeResult`.
      T_base_gripper: ``(n, 4, 4)`` robot poses, metres.
      T_cam_target: ``(n, 4, 4)`` target in the camera, metres (None: the PnP poses of a
        calibration from corners, ``result.corners.camera_poses.T_cam_target``).
      names: pose names (default ``0 … n−1``).
    """
    A = np.asarray(T_base_gripper, dtype=np.float64)
    if T_cam_target is None:
        if result.corners is None:
            raise ValueError("hand-eye report: T_cam_target is needed (no corner fit in result)")
        T_cam_target = result.corners.camera_poses.T_cam_target
    Tc = np.asarray(T_cam_target, dtype=np.float64)
    B = _inv(Tc) if result.setup == "eye-in-hand" else Tc
    n = A.shape[0]
    keys = tuple(str(k) for k in (names if names is not None else range(n)))
    return HandEyeData(result, A, B, keys)


def pair_motions(data: HandEyeData) -> dict[str, np.ndarray]:
    """Rotation vectors of the robot pair motions and both sides' pair angles.

    Returns ``{"i", "j": (K,) pair indices (i < j), "axis_angle": (K, 3) rotation vector of
    A_ij = A'_j⁻¹ A'_i (radians), "robot_deg", "camera_deg": (K,) rotation angle of A_ij and
    of B_ij = B'_j⁻¹ B'_i (degrees)}``.
    """
    i, j = all_pairs(data.A_prime.shape[0])
    A_ij = _inv(data.A_prime[j]) @ data.A_prime[i]
    B_ij = _inv(data.B_prime[j]) @ data.B_prime[i]
    rv = so3.log_host(A_ij[:, :3, :3])
    rb = so3.log_host(B_ij[:, :3, :3])
    return {"i": i, "j": j, "axis_angle": rv,
            "robot_deg": np.degrees(np.linalg.norm(rv, axis=1)),
            "camera_deg": np.degrees(np.linalg.norm(rb, axis=1))}


def hemisphere_map(axes: np.ndarray) -> np.ndarray:
    """Unit axes (K, 3) → (K, 2) Lambert azimuthal equal-area map of the upper hemisphere
    (an axis with z < 0 is flipped first: a rotation about −a by −θ is the same rotation);
    the equator maps to the circle of radius 1."""
    a = np.asarray(axes, dtype=np.float64)
    a = np.where(a[:, 2:3] < 0, -a, a)
    k = np.sqrt(1.0 / (1.0 + np.clip(a[:, 2], 0.0, 1.0)))  # radius √2 sin(φ/2), scaled to 1
    return a[:, :2] * k[:, None]


def _bar_axis(ax, names, values, bad, ylabel, title, median_label):
    x = np.arange(len(values))
    ax.bar(x, values, color=np.where(bad, "tab:red", "tab:blue"))
    med = float(np.median(values)) if len(values) else 0.0
    ax.axhline(med, color="k", ls="--", lw=1, label=f"median {med:.3g} {median_label}")
    if len(names) <= MAX_BAR_LABELS:
        ax.set_xticks(x, names, rotation=60, ha="right", fontsize=7)
    if ax.get_subplotspec() is None or ax.get_subplotspec().is_last_row():
        ax.set_xlabel("pose")
    ax.set_ylabel(ylabel)
    ax.set_title(title, loc="left")
    ax.legend(fontsize=8)


def residuals_panel(data: HandEyeData) -> Panel:
    """Per-pose rotation (deg) and translation (mm) residuals, outliers in red."""
    res = data.result
    r = res.residuals
    bad = np.zeros(len(data.names), bool)
    bad[np.asarray(res.outliers, dtype=int)] = True
    chain = res.corners
    fig = _figure(12, 7.5 if chain is not None else 5)
    axes = fig.subplots(3 if chain is not None else 2, 1, sharex=True)
    _bar_axis(axes[0], data.names, r.rotation_deg, bad, "rotation residual (deg)",
              "per-pose residual of A'X = ZB': rotation", "deg")
    _bar_axis(axes[1], data.names, r.translation_mm, bad, "translation residual (mm)",
              "translation", "mm")
    numbers: dict[str, Any] = {
        "poses": len(data.names),
        "rotation_deg_median_max": [float(np.median(r.rotation_deg)),
                                    float(np.max(r.rotation_deg))],
        "translation_mm_median_max": [float(np.median(r.translation_mm)),
                                      float(np.max(r.translation_mm))],
        "worst_rotation_pose": data.names[int(np.argmax(r.rotation_deg))],
        "worst_translation_pose": data.names[int(np.argmax(r.translation_mm))],
        "outliers": [data.names[k] for k in np.asarray(res.outliers, dtype=int)],
    }
    if chain is not None:
        _bar_axis(axes[2], data.names, np.asarray(chain.chain_per_view_rms_px), bad,
                  "chain reprojection RMS (px)", "corners through base → gripper → camera",
                  "px")
        numbers["chain_reprojection_rms_px"] = float(chain.chain_rms_px)
    return Panel(
        name="handeye_residuals",
        title="Per-pose residuals",
        figure=fig,
        numbers=numbers,
        caption="For every pose i, the rotation angle (deg) and the translation length (mm) of "
        "Z⁻¹ A'ᵢ X B'ᵢ⁻¹, the disagreement of that pose with the solution; red bars: poses "
        "flagged as outliers (far above the median). A single tall bar is usually a mispaired or "
        "badly detected pose.",
    )


def consistency_panel(data: HandEyeData) -> Panel:
    """The constant transform predicted by every pose, about its mean (mm, deg)."""
    res = data.result
    Zi = diagnostics.predicted_constants(data.A_prime, data.B_prime, res.X)
    Zm = diagnostics.mean_transform(Zi)
    d_mm = 1e3 * (Zi[:, :3, 3] - Zm[None, :3, 3])
    ang = np.degrees(np.linalg.norm(so3.log_host(np.swapaxes(Zm[None, :3, :3], -1, -2)
                                                 @ Zi[:, :3, :3]), axis=1))
    c = res.consistency
    fig = _figure(12, 4.8)
    ax_xy, ax_xz, ax_r = fig.subplots(1, 3)
    for ax, (a, b), (la, lb) in ((ax_xy, (0, 1), ("x", "y")), (ax_xz, (0, 2), ("x", "z"))):
        sc = ax.scatter(d_mm[:, a], d_mm[:, b], c=ang, cmap="viridis", s=22, edgecolors="k",
                        linewidths=0.3)
        ax.axhline(0, color="0.7", lw=0.6)
        ax.axvline(0, color="0.7", lw=0.6)
        t = np.linspace(0, 2 * np.pi, 200)
        ax.plot(c.translation_mm * np.cos(t), c.translation_mm * np.sin(t), "k--", lw=0.8,
                label=f"RMS {c.translation_mm:.3g} mm")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(f"{la} offset from the mean (mm)")
        ax.set_ylabel(f"{lb} offset from the mean (mm)")
        ax.legend(fontsize=8, loc="best")
    fig.colorbar(sc, ax=ax_xz, label="rotation from the mean (deg)")
    nz = res.transforms
    z_name = list(nz)[1]
    ax_xy.set_title(f"{z_name} predicted by each pose", loc="left")
    x = np.arange(len(ang))
    ax_r.bar(x, ang, color="tab:purple")
    ax_r.axhline(c.rotation_deg, color="k", ls="--", lw=1, label=f"mean {c.rotation_deg:.3g}°")
    if len(data.names) <= MAX_BAR_LABELS:
        ax_r.set_xticks(x, data.names, rotation=60, ha="right", fontsize=7)
    ax_r.set_xlabel("pose")
    ax_r.set_ylabel("angle to the mean rotation (deg)")
    ax_r.set_title("rotation spread", loc="left")
    ax_r.legend(fontsize=8)
    return Panel(
        name="handeye_consistency",
        title="Consistency spread",
        figure=fig,
        numbers={**c.to_json(), "predicted": z_name,
                 "largest_offset_pose": data.names[int(np.argmax(np.linalg.norm(d_mm, axis=1)))]},
        caption=f"Every pose predicts the fixed transform {z_name} = A'ᵢ X B'ᵢ⁻¹. Left and "
        "middle: each prediction's translation offset from their mean (mm; dashed: the RMS "
        "distance), coloured by its rotation from the mean rotation; right: that angle per pose "
        "(deg). The spread does not depend on the estimate of the fixed transform itself: it is "
        "what the data and X leave unexplained.",
    )


def motion_panel(data: HandEyeData) -> Panel:
    """Rotation axes of the pair motions (equal-area hemisphere) and their angle histogram."""
    res = data.result
    pm = pair_motions(data)
    ang = pm["robot_deg"]
    informative = ang >= MIN_PAIR_ANGLE_DEG
    rv = pm["axis_angle"]
    axes_unit = rv[informative] / np.linalg.norm(rv[informative], axis=1, keepdims=True)
    xy = hemisphere_map(axes_unit) if axes_unit.size else np.zeros((0, 2))
    disagree = np.abs(pm["robot_deg"] - pm["camera_deg"])
    fig = _figure(12, 5)
    ax_s, ax_h, ax_d = fig.subplots(1, 3, width_ratios=(1.1, 1, 1))
    t = np.linspace(0, 2 * np.pi, 300)
    for phi in (30, 60):  # axes at φ from z lie on the circle of radius √2 sin(φ/2)
        rad = np.sqrt(2) * np.sin(np.radians(phi) / 2)
        ax_s.plot(rad * np.cos(t), rad * np.sin(t), color="0.8", lw=0.6)
    ax_s.plot(np.cos(t), np.sin(t), "k-", lw=0.8)
    sc = ax_s.scatter(xy[:, 0], xy[:, 1], c=ang[informative], cmap="plasma", s=14,
                      edgecolors="none")
    fig.colorbar(sc, ax=ax_s, label="pair rotation angle (deg)", shrink=0.8)
    ax_s.set_aspect("equal")
    ax_s.set_xlim(-1.08, 1.08)
    ax_s.set_ylim(-1.08, 1.08)
    ax_s.set_xlabel("axis x (gripper frame, equal-area map)")
    ax_s.set_ylabel("axis y (equal-area map)")
    ax_s.set_title("rotation axes of the robot motions", loc="left")
    ax_h.hist(ang, bins=min(30, max(5, ang.size // 10)), color="tab:blue")
    ax_h.axvline(MIN_PAIR_ANGLE_DEG, color="tab:red", lw=1.2,
                 label=f"{MIN_PAIR_ANGLE_DEG:g}° (less: little information)")
    ax_h.set_xlabel("pair rotation angle (deg)")
    ax_h.set_ylabel("number of pose pairs")
    ax_h.set_title("rotation angles of the pairs", loc="left")
    ax_h.legend(fontsize=8)
    ax_d.hist(disagree, bins=min(30, max(5, ang.size // 10)), color="tab:green")
    ax_d.set_xlabel("|angle(A_ij) − angle(B_ij)| (deg)")
    ax_d.set_ylabel("number of pose pairs")
    ax_d.set_title("robot vs camera pair angle", loc="left")
    sv = np.asarray(res.motion.axis_singular_values, dtype=float)
    return Panel(
        name="handeye_motion",
        title="Motion diversity",
        figure=fig,
        numbers={
            "pairs": int(ang.size),
            "informative_pairs": int(informative.sum()),
            "pair_angle_deg_min_median_max": [float(ang.min()), float(np.median(ang)),
                                              float(ang.max())],
            "axis_singular_values": sv.tolist(),
            "fewer_than_3_axes": bool(res.motion.weak),
            "pair_angle_disagreement_deg_median_max": [float(np.median(disagree)),
                                                       float(disagree.max())],
        },
        caption="Left: the rotation axis of every robot motion between two poses (pairs "
        f"rotating by ≥ {MIN_PAIR_ANGLE_DEG:g}°), on an equal-area map of the hemisphere "
        "(centre: the gripper's z axis, rim: axes in the x–y plane; circles at 30° and 60° from "
        "z); axes spread over the disc determine the rotation of X, axes on a line do not. "
        "Middle: the pairs' rotation angles (deg). Right: how much each pair's robot and camera "
        "rotation angles differ (deg; they are equal for exact, correctly paired data).",
    )


HANDEYE_PANELS = (residuals_panel, consistency_panel, motion_panel)


def write_handeye_report(out_dir: str | os.PathLike, result: Any, T_base_gripper: Any,
                         T_cam_target: Any | None = None, names: Sequence[str] | None = None,
                         *, embed: bool = True,
                         panels: Sequence[Any] = HANDEYE_PANELS) -> ReportResult:
    """Write the hand-eye report (``index.html``, a PNG per panel, ``summary.json``).

    Args:
      out_dir: folder (created).
      result, T_base_gripper, T_cam_target, names: see :func:`make_handeye_data`.
      embed: figures inside ``index.html`` as ``data:`` URIs (default) or by relative path.
      panels: ``HandEyeData -> Panel`` functions (default :data:`HANDEYE_PANELS`).
    """
    out = Path(out_dir)
    if not _have_matplotlib():
        return ReportResult(out, None, (), {}, skipped=MATPLOTLIB_MISSING)
    data = make_handeye_data(result, T_base_gripper, T_cam_target, names)
    out.mkdir(parents=True, exist_ok=True)
    figures, numbers, failed, shown, sources = draw_panels(panels, data, out, embed)
    sections = [panel_section(p, sources[p.name], numbers[p.name]) for p in shown]
    head = [("set-up", result.setup), ("method", result.method), ("status", result.status),
            ("certified", result.certified), ("refined", result.refined),
            ("poses", len(data.names))]
    tr = [(k, np.array2string(np.asarray(v), precision=6, suppress_small=True))
          for k, v in result.transforms.items()]
    std = [("std rotation of X (deg, x y z)", list(np.asarray(result.std_rotation_deg))),
           ("std translation of X (mm, x y z)", list(np.asarray(result.std_translation_mm)))]
    parts = ["<div class='cols'>", "<div><h3>Result</h3>" + _table(head) + "</div>",
             "<div><h3>Transforms (metres)</h3>" + _table(tr) + "</div>",
             "<div><h3>Uncertainty</h3>" + _table([(k, [float(x) for x in v]) for k, v in std])
             + "</div></div>", *sections]
    if failed:
        parts.append("<h2>Panels that failed</h2>" + _table(failed))
    summary = {"result": {k: v for k, v in result.to_json().items() if k != "residuals"},
               "panels": numbers, "failed_panels": [{"panel": n, "error": e} for n, e in failed]}
    (out / "summary.json").write_text(dumps(to_json_value(summary)) + "\n")
    index = out / "index.html"
    index.write_text(page("jaxcal hand-eye report", parts), encoding="utf-8")
    return ReportResult(out, index, tuple(figures), numbers, None, tuple(failed))
