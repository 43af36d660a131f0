"""The options several ``jaxcal`` commands take, each declared once (``add_*``), and the parsers
of their values: one comma-list parser (:func:`comma_list`) for every comma-separated option.
:func:`stable_requested` says whether any option of :func:`add_stable_arguments` was given (each
implies ``--stable``); :func:`stable_kwargs` turns them into keyword arguments of
:func:`jaxcal.stability.pipeline.calibrate_stable`. :func:`add_strict` is the ``--strict`` of
every command (added to each by :func:`jaxcal.cli.build_parser`), :func:`strict_check` the
failure of a data warning a command found itself.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from typing import Any

from jaxcal._errors import InputError, JaxcalWarning

LOSSES = ("linear", "huber", "cauchy")
FIX_HELP = (
    "parameters to hold fixed: fx fy cx cy skew, coefficient names, or groups "
    "principal_point, focal_length, aspect_ratio, tangential, prism, tilt"
)


def comma_list(text: str | None, keep_empty: bool = False) -> list[str]:
    """``"a, b,,c"`` → ``["a", "b", "c"]`` (``None`` → ``[]``); with ``keep_empty`` the empty
    items stay (``["a", "b", "", "c"]``) for a caller that rejects them."""
    items = [t.strip() for t in (text or "").split(",")]
    return items if keep_empty else [t for t in items if t]


def parse_fix(text: str | None, fit_skew: bool) -> tuple[str, ...]:
    """``"k3,tangential"`` → the names for ``calibrate(fix=...)`` (skew added unless fitted)."""
    names = comma_list(text)
    if not fit_skew and "skew" not in names:
        names.insert(0, "skew")
    return tuple(names)


def parse_constraints(text: str | None) -> list[str] | None:
    """``--constraints a,b,...`` → the names, checked against the catalogue (``None`` passes)."""
    if text is None:
        return None
    from jaxcal.stability.constraints import expand

    names = comma_list(text)
    if not names:
        raise InputError(f"--constraints: expected names separated by commas, got {text!r}")
    try:
        expand(names)
    except InputError as exc:
        raise InputError(f"--constraints: {exc}") from None
    return names


def add_strict(p: argparse.ArgumentParser) -> None:
    """``--strict``: data warnings fail the run (every command has it; ``docs/cli.md``)."""
    p.add_argument(
        "--strict",
        action="store_true",
        help="treat data warnings (jaxcal.JaxcalWarning, dropped views, skipped images, "
        "ignored options) as failures: exit status 1 with the warning, nothing written",
    )


def strict_check(args: argparse.Namespace, problems: Sequence[str]) -> None:
    """With ``--strict``, raise :class:`jaxcal.JaxcalWarning` for the first of ``problems`` (data
    warnings a command found itself: dropped views, skipped images); without, do nothing. The
    command line turns it into exit status 1 (``jaxcal.cli._common.run``)."""
    if getattr(args, "strict", False) and problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise JaxcalWarning(f"{problems[0]}{more}")


def positive(name: str, value: float | None) -> float | None:
    """``value`` as a float when finite and > 0 (``None`` passes); else an :class:`InputError`."""
    if value is None:
        return None
    if not (math.isfinite(value) and value > 0):
        raise InputError(f"{name}: expected a positive number, got {value}")
    return float(value)


def add_model_fix(p: argparse.ArgumentParser, model_help: str = "lens model",
                  fix_help: str = FIX_HELP,
                  skew_help: str = "fit the skew too (fixed at 0 by default)",
                  per_camera: bool = False) -> None:
    """``--model NAME`` (default opencv5), ``--fix a,b,...`` and ``--fit-skew``; with
    ``per_camera`` (``jaxcal calibrate-rig``) ``--model`` and ``--fix`` may be repeated, each
    ``VALUE`` or ``CAMERA=VALUE`` (lists, default None)."""
    from jaxcal.models import MODEL_NAMES

    each = dict(action="append", default=None) if per_camera else dict(default=None)
    pre = "[CAMERA=]" if per_camera else ""
    p.add_argument(
        "--model",
        **(each if per_camera else dict(default="opencv5")),
        metavar=f"{pre}NAME",
        help=f"{model_help}: {', '.join(MODEL_NAMES)} (default opencv5)",
    )
    p.add_argument("--fix", **each, metavar=f"{pre}a,b,...", help=fix_help)
    p.add_argument("--fit-skew", action="store_true", help=skew_help)


def add_loss(p: argparse.ArgumentParser) -> None:
    """``--loss``, ``--loss-scale PX`` and ``--reject-outliers K``."""
    p.add_argument("--loss", choices=LOSSES, default="linear", help="robust loss (default linear)")
    p.add_argument(
        "--loss-scale",
        type=float,
        default=1.0,
        metavar="PX",
        help="scale of the robust loss in pixels (default 1)",
    )
    p.add_argument(
        "--reject-outliers",
        type=float,
        default=None,
        metavar="K",
        help="reject points beyond K robust standard deviations, and refit",
    )


def add_max_iter(p: argparse.ArgumentParser) -> None:
    """``--max-iter`` (default 100)."""
    p.add_argument("--max-iter", type=int, default=100, help="LM iteration cap (default 100)")


def add_out(p: argparse.ArgumentParser, help: str = "output folder", report: bool = False) -> None:
    """``--out DIR`` (default ``None``: the command's own folder), and ``--no-report``."""
    p.add_argument("--out", default=None, metavar="DIR", help=help)
    if report:
        p.add_argument("--no-report", action="store_true", help="do not draw the report")


def add_stable_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--stable``, ``--constraints``, ``--r-max``, ``--fov``, ``--global-warm-start`` and
    ``--shape`` to a calibrate parser."""
    g = parser.add_argument_group("certified-stable distortion (jaxcal.stability)")
    g.add_argument(
        "--stable",
        action="store_true",
        help="fit a distortion certified free of poles, zero crossings and fold-overs on the "
        "whole image (unconstrained fit, diagnosis, warm start, constrained refinement)",
    )
    g.add_argument(
        "--constraints",
        default=None,
        metavar="a,b,...",
        help="shape constraints (implies --stable): no_pole, positive, injective, barrel, "
        "pincushion, decreasing, increasing, f_ge_1, g_ge_1, f_le_1, or the aliases stable "
        "(default: no_pole,positive,injective), seed (f_ge_1,g_ge_1), polynomial_barrel",
    )
    g.add_argument(
        "--r-max",
        type=float,
        default=None,
        metavar="R",
        help="certify on [0, R] in the model's radial argument (r; θ in radians for fisheye) "
        "instead of the image corners' radius (implies --stable)",
    )
    g.add_argument(
        "--fov",
        type=float,
        default=None,
        metavar="DEG",
        help="certify up to this diagonal field of view in degrees (implies --stable)",
    )
    g.add_argument(
        "--global-warm-start",
        action="store_true",
        help="also solve the warm start globally by the moment relaxation (jaxcal.polyopt), "
        "with a certificate of global optimality where it is tight (implies --stable; slower)",
    )
    g.add_argument(
        "--shape",
        choices=("auto", "none"),
        default="none",
        help="none (default): the constraints as given (stable); auto: without --constraints, "
        "when the board does not reach the image corners and the unconstrained fit is barrel "
        "(pincushion) over the whole observed range, add barrel,decreasing "
        "(pincushion,increasing), kept only at RMS <= 1.02x the unconstrained fit's (on the "
        "synthetic wide-angle suite it did not lower the corner error: docs/stability.md)",
    )


R_MAX_ABSURD = 1e3  # r = tan(89.94°): beyond it a pinhole-plane radius is no real lens's
IMAGE_FACTOR_ABSURD = 100.0  # --r-max beyond this multiple of the image corners' radius


def check_r_max(r_max: float | None, name: str, n, m, K, size) -> float | None:
    """``--r-max`` when it is a sensible end of the interval, else an :class:`InputError`.

    It must be finite and positive, at most π for an angle (fisheye: θ in radians), at most
    :data:`R_MAX_ABSURD` for a radius, and, when the camera matrix and image size are known, at
    most :data:`IMAGE_FACTOR_ABSURD` times the image corners' distorted radius (``K⁻¹`` of the
    farthest corner; about θ for fisheye): a bound far beyond the image certifies nothing about
    it.
    """
    import numpy as np

    from jaxcal.stability.families import radial_family

    r_max = positive("--r-max", r_max)
    if r_max is None:
        return None
    try:
        angle = radial_family(name, n, m).argument == "theta"
    except InputError:  # not a radial family: the stable fit names the model itself
        angle = False
    limit, what = ((math.pi, "an angle θ of at most π (180°), in radians") if angle else (
        R_MAX_ABSURD, f"a normalised radius r of at most {R_MAX_ABSURD:g} (tan 89.94°)"))
    if r_max > limit:
        raise InputError(f"--r-max: expected {what}, got {r_max:g}")
    if K is not None and size is not None:
        w, h = size
        corners = np.array([[-0.5, -0.5, 1], [w - 0.5, -0.5, 1], [-0.5, h - 0.5, 1],
                            [w - 0.5, h - 0.5, 1]])
        try:
            xy = np.linalg.solve(np.asarray(K, float), corners.T).T
        except np.linalg.LinAlgError:
            return r_max
        r_img = float(np.max(np.hypot(xy[:, 0] / xy[:, 2], xy[:, 1] / xy[:, 2])))
        if math.isfinite(r_img) and r_img > 0 and r_max > IMAGE_FACTOR_ABSURD * r_img:
            raise InputError(
                f"--r-max: {r_max:g} is more than {IMAGE_FACTOR_ABSURD:g} times the image "
                f"corners' radius ({r_img:.4g} for the {w}x{h} image and its camera matrix): "
                "give a bound on the image")
    return r_max


def stable_requested(args: argparse.Namespace) -> bool:
    """Whether the command line asks for a stable fit (``--stable`` or any of its options)."""
    return bool(
        getattr(args, "stable", False)
        or getattr(args, "constraints", None) is not None
        or getattr(args, "r_max", None) is not None
        or getattr(args, "fov", None) is not None
        or getattr(args, "global_warm_start", False)
    )


def stable_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """Keyword arguments of :func:`jaxcal.stability.pipeline.calibrate_stable` from the
    options of :func:`add_stable_arguments` (``constraints``, ``r_max``, ``fov_deg``,
    ``global_warm_start``).

    Raises:
      InputError: both ``--r-max`` and ``--fov``, a non-positive value, an unknown constraint.
    """
    r_max = getattr(args, "r_max", None)
    if r_max is not None:
        r_max = check_r_max(r_max, getattr(args, "model", "opencv5"), None, None, None, None)
    fov = positive("--fov", getattr(args, "fov", None))
    if r_max is not None and fov is not None:
        raise InputError("--r-max and --fov: give one of them, not both")
    if fov is not None and fov >= 360:
        raise InputError(f"--fov: expected degrees below 360, got {fov}")
    return {
        "constraints": parse_constraints(getattr(args, "constraints", None)),
        "r_max": r_max,
        "fov_deg": fov,
        "global_warm_start": bool(getattr(args, "global_warm_start", False)),
        # the automatic shape choice (off by default, as in the library): passed only when on
        **({"shape": "auto"} if getattr(args, "shape", "none") == "auto" else {}),
    }
