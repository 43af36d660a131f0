"""Report panel: the stability certificate of the radial distortion, or the fit's diagnosis.

The radial factor ``L(x) = f(x)/g(x)`` of the model in its radial argument ``x`` (the
undistorted normalised radius ``r`` for the pinhole models, ``θ`` in radians for ``fisheye``,
the distorted radius ``r_d`` for ``division``; :mod:`jaxcal.stability.families`) is drawn over
``[0, x_hi]`` with what decides whether the undistortion is well defined on the image (Heller,
Henrion and Pajdla, ACCV 2014, "Stable radial distortion calibration by polynomial matrix
inequalities programming"; ``docs/stability.md``):

- the roots of ``f`` (``L = 0``), the poles (roots of ``g``) and the fold-overs (roots of
  ``q = g² d(xL)/dx``, where ``x ↦ xL(x)`` stops being injective), found exactly by
  :func:`jaxcal.stability.diagnose`;
- ``r̄``, the end of the interval the verdict is about;
- the data's radius (largest radius of the observed, used corners: undistorted by the fitted
  model, or from the fitted poses where the undistortion has no solution) and the image
  corners' radius (:func:`jaxcal.stability.radius_from_image`).

With ``calibration.extras["stability"]`` (a ``--stable`` fit, :func:`jaxcal.stability.
calibrate_stable`) the panel shows that certificate (verdict, r̄, method). Without it, the
fitted model is diagnosed on ``[0, r̄]`` with ``r̄`` its image corners' radius (beyond the data
when the model cannot reach the corners), as :func:`jaxcal.stability.pipeline.calibrate_stable`
checks an unconstrained fit; this is host-side exact arithmetic on a handful of coefficients.

Not among :data:`jaxcal.report.DEFAULT_PANELS`: importing it loads :mod:`jaxcal.stability`.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import numpy as np

from jaxcal.geometry import so3
from jaxcal.models import pixels_to_normalized, unproject
from jaxcal.report.data import ReportData, radius_summary
from jaxcal.report.panels import Panel, _figure
from jaxcal.stability import diagnose, radial_family, radial_polynomials, radius_from_image
from jaxcal.stability.families import MODEL_NAMES
from jaxcal.stability.refine import model_degrees

CURVE_SAMPLES = 1500
PLOT_GROW = 1.15  # the curve runs to this factor times the largest radius of interest
BEYOND_DATA = 1.05  # r̄ beyond the data when the model cannot reach the corners (as the pipeline)
ARGUMENT_LABELS = {
    "r": "undistorted normalised radius r",
    "theta": "off-axis angle θ (rad)",
    "r_d": "distorted normalised radius r_d",
}
_unproject = jax.jit(unproject)


def data_radii(data: ReportData, argument: str) -> dict[str, Any]:
    """The radial argument of the used corners: undistorted (and from the fitted poses).

    Returns ``{"undistorted": (M,) radii of the corners the model unprojects, "failed": how
    many it does not, "from_poses": (M,) radii of ``R o + t`` (None without board points)}``;
    radii in the family's argument (``r``, ``θ`` or ``r_d``).
    """
    cal = data.calibration
    q = np.concatenate([p[u] for p, u in zip(data.image_points, data.used, strict=True)])
    if argument == "r_d":
        p_d = np.asarray(pixels_to_normalized(cal.camera.intrinsics, q))
        undist, failed = np.hypot(p_d[:, 0], p_d[:, 1]), 0
    elif argument == "r":  # the distortion panel's undistortion (same compiled function)
        rs = radius_summary(data)
        undist, failed = rs.data_r, rs.data_failed
    else:
        rays, ok = (np.asarray(a) for a in _unproject(cal.camera, q))
        x = np.arctan2(np.hypot(rays[:, 0], rays[:, 1]), rays[:, 2])  # θ, valid past 90°
        undist, failed = x[ok], int(np.sum(~ok))
    poses = None
    obj = data.extra.get("object_points")
    if obj is not None and argument != "r_d":
        R = so3.exp_host(np.asarray(cal.rvecs))
        t = np.asarray(cal.tvecs)
        pts = []
        for v, (o, u) in enumerate(zip(obj, data.used, strict=True)):
            o = np.asarray(o, dtype=np.float64)
            o = np.concatenate([o, np.zeros((o.shape[0], 1))], axis=1) if o.shape[1] == 2 else o
            pts.append(o[u] @ R[v].T + t[v])
        P = np.concatenate(pts)
        rho = np.hypot(P[:, 0], P[:, 1])
        poses = np.arctan2(rho, P[:, 2]) if argument == "theta" else rho / P[:, 2]
    return {"undistorted": undist, "failed": failed, "from_poses": poses}


def _interval(name, coeffs, K, size, n, m, data_r) -> tuple[float, float | None, bool]:
    """(r̄ of the diagnosis, the corners' radius or None, whether the model reaches them)."""
    rad = radius_from_image(name, coeffs, K, size, n=n, m=m)
    if rad.reached and rad.r_max is not None:
        return float(rad.r_max), float(rad.r_max), True
    end = rad.branch_end if rad.branch_end is not None else data_r
    return BEYOND_DATA * max(end, data_r), None, False


def _first(v) -> float | None:
    return float(v[0]) if len(v) else None


def stability_panel(data: ReportData) -> Panel | None:
    """``L(x)`` with its roots, poles and fold-overs, ``r̄``, the data's and the corners' radius.

    Returns None for a model the stability package does not describe (no radial family).
    """
    cal = data.calibration
    model = cal.model
    if model.name not in MODEL_NAMES:
        return None
    n, m = model_degrees(model)
    coeffs = np.asarray(cal.dist_coeffs, dtype=np.float64)
    family = radial_family(model.name, n, m)
    arg = family.argument
    radii = data_radii(data, arg)
    und, poses = radii["undistorted"], radii["from_poses"]
    data_r = float(und.max()) if und.size else 0.0
    data_r_poses = float(poses.max()) if poses is not None and poses.size else None
    data_r_any = max(data_r, data_r_poses or 0.0)
    stab = cal.extras.get("stability") or None
    r_diag, corner_r, reaches = _interval(model.name, coeffs, np.asarray(cal.K),
                                          data.image_size, n, m, data_r_any)
    if stab:
        r_bar = float(stab["r_max"])
        constraints = stab.get("constraints") or None
        corner_r = stab.get("corner_radius", corner_r)
    else:
        r_bar, constraints = r_diag, None
    verdict = diagnose(model.name, coeffs, r_bar, constraints, n=n, m=m)
    x_hi = PLOT_GROW * max(r_bar, corner_r or 0.0, data_r_any, 1e-3)
    if arg == "theta":
        x_hi = min(x_hi, math.pi)
    wide = diagnose(model.name, coeffs, x_hi, constraints, n=n, m=m)
    f, g = radial_polynomials(model.name, coeffs, n, m)
    x = np.linspace(0.0, x_hi, CURVE_SAMPLES)
    fx = np.polynomial.polynomial.polyval(x, f)
    gx = np.polynomial.polynomial.polyval(x, g)
    with np.errstate(divide="ignore", invalid="ignore"):
        L = fx / gx
    L[np.abs(gx) < 1e-9 * np.max(np.abs(gx))] = np.nan
    # a pole makes L unbounded: keep the axis on the values away from it
    finite = L[np.isfinite(L)]
    lo, hi = (np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0))
    lo, hi = min(lo, 0.0), max(hi, 1.0)
    pad = 0.1 * (hi - lo)

    certified = bool(stab["certified"]) if stab else bool(verdict.stable)
    fig = _figure(12, 5)
    ax, ax_map = fig.subplots(1, 2, width_ratios=(1.4, 1))
    for a, y, label in ((ax, L, "L = f/g"), (ax_map, x * L, "x·L(x)")):
        a.plot(x, y, "C0-", lw=2, label=label)
        a.axvspan(0, r_bar, color="C2" if certified else "C3", alpha=0.10,
                  label=f"[0, r̄]: {'certified' if certified else 'not certified'}")
        a.axvline(r_bar, color="C2" if certified else "C3", lw=1.5, label=f"r̄ = {r_bar:.4g}")
        a.axvline(data_r, color="k", ls="--", lw=1.2, label=f"data radius {data_r:.4g}")
        if data_r_poses is not None and data_r_poses > data_r * (1 + 1e-3):
            a.axvline(data_r_poses, color="k", ls="-.", lw=1.0,
                      label=f"data radius from the poses {data_r_poses:.4g}")
        if corner_r is not None:
            a.axvline(corner_r, color="C1", ls=":", lw=1.6,
                      label=f"image corners' radius {corner_r:.4g}")
        for key, marker, color, what in (("f", "o", "C3", "root of f (L = 0)"),
                                         ("g", "X", "m", "pole (g = 0)"),
                                         ("injectivity", "v", "C4", "fold-over")):
            pts = wide.roots[key]
            if pts:
                ymark = np.zeros(len(pts)) if key != "injectivity" else np.interp(pts, x, y)
                ymark = np.where(np.isfinite(ymark), ymark, 0.0)
                a.plot(pts, ymark, marker, color=color, ms=9, ls="none", mec="k", label=what)
        a.set_xlim(0, x_hi)
        a.set_xlabel(ARGUMENT_LABELS[arg])
        a.grid(alpha=0.3)
    ax.set_ylim(lo - pad, hi + pad)
    ax.axhline(0, color="0.5", lw=0.8)
    ax.set_ylabel("radial factor L (dimensionless)")
    src = "certificate of the --stable fit" if stab else "diagnosis of the fitted model"
    ax.set_title(f"{model.name}: {src}", loc="left")
    top = np.nanmax(np.abs((x * L)[np.isfinite(L)])) if np.any(np.isfinite(L)) else 1.0
    ax_map.set_ylim(-0.1 * top, 1.1 * min(top, 4 * x_hi))
    ax_map.set_ylabel("x·L(x) (same unit as x)")
    ax_map.set_title("radial map (must increase on [0, r̄])", loc="left")
    ax.legend(fontsize=7, loc="best")
    if corner_r is None:
        ax.text(0.02, 0.03, "the model's increasing branch does not reach the image corners: "
                "they have no undistortion", transform=ax.transAxes, color="C3", fontsize=8)
    numbers: dict[str, Any] = {
        "source": "extras.stability" if stab else "diagnose",
        "certified": certified,
        "argument": arg,
        "r_max": r_bar,
        "constraints": [c.name for c in verdict.checks],
        "data_radius": data_r,
        "data_radius_from_poses": data_r_poses,
        "data_points_not_undistorted": radii["failed"],
        "image_corner_radius": corner_r,
        "model_reaches_image_corners": bool(reaches),
        "roots_of_f": list(verdict.roots["f"]),
        "poles": list(verdict.roots["g"]),
        "fold_overs": list(verdict.roots["injectivity"]),
        "first_zero": verdict.first_zero,
        "first_pole": verdict.first_pole,
        "fold_over": verdict.fold_over,
        "min_margin": verdict.min_margin,
        "plot_range": [0.0, x_hi],
        "roots_of_f_in_plot": list(wide.roots["f"]),
        "poles_in_plot": list(wide.roots["g"]),
        "fold_overs_in_plot": list(wide.roots["injectivity"]),
    }
    if stab:
        numbers.update({k: stab.get(k) for k in ("method", "covers_image", "fallback_reason",
                                                 "unconstrained_certified", "warning")})
        numbers["recomputed_verdict_agrees"] = bool(verdict.stable) == certified
    where = ("the image corners' radius" if reaches and not stab else
             "where the model's increasing branch ends, beyond the data" if not stab else
             "the certificate's interval")
    return Panel(
        name="stability",
        title="Stability of the radial distortion",
        figure=fig,
        numbers=numbers,
        caption=f"Left: the radial factor L in the model's radial argument ({ARGUMENT_LABELS[arg]}"
        f"); right: the radial map x·L(x), which must increase for the undistortion to be "
        f"unique. r̄ (solid, {where}) ends the interval the verdict is about: "
        f"{'certified' if certified else 'NOT certified'} (exact root counts: no pole, L > 0, "
        "injective unless other constraints were asked). Dots: roots of f (L = 0); crosses: "
        "poles; triangles: fold-overs. Dashed: the data's radius; dotted: the image corners'. "
        "A root, pole or fold-over left of the corners' radius means part of the image has no "
        "undistortion under this model.",
    )
