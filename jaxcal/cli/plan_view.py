"""``jaxcal plan-view``: the next best board pose for a calibration.

    jaxcal plan-view CALIBRATION.json [--corners CORNERS.json] [--distance MIN,MAX]
                     [--tilt-max DEG] [--region U0,U1,V0,V1] [--margin PX] [--starts N]
                     [--steps N] [--seed S] [--compare-random N] [--json PATH]

``calibration.json`` alone lacks the observations: the corners file it was fitted to is needed
too (default: ``corners.json`` beside the calibration, which ``jaxcal calibrate`` writes when it
detected the corners). Views are matched by name and screened as a fit screens them
(:mod:`jaxcal.calib.problem`); points listed as rejected are left out; the fit's fixes come from
the calibration's ``fit_config``. The linearisation is at the
calibration's own solution (no refit).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from jaxcal.cli._common import EXIT_OK, InputError, say
from jaxcal.cli._options import comma_list

__all__ = ["add_plan_view_arguments", "main_plan_view", "load_plan_inputs"]


def add_plan_view_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``plan-view`` options to ``parser`` (a sub-command parser)."""
    parser.add_argument("calibration", metavar="CALIBRATION.json", help="jaxcal calibration.json")
    parser.add_argument("--corners", default=None, metavar="CORNERS.json",
                        help="the corners the calibration was fitted to (default: corners.json "
                             "beside CALIBRATION.json)")
    parser.add_argument("--distance", default=None, metavar="MIN,MAX",
                        help="board-centre distance range, board units (default: the range of "
                             "the calibration's views)")
    parser.add_argument("--tilt-max", type=float, default=45.0, metavar="DEG",
                        help="largest board tilt away from facing the camera (default 45)")
    parser.add_argument("--region", default="0,1,0,1", metavar="U0,U1,V0,V1",
                        help="where the board centre may be, as fractions of the image width "
                             "and height (default 0,1,0,1)")
    parser.add_argument("--margin", type=float, default=2.0, metavar="PX",
                        help="every corner at least this far inside the image (default 2)")
    parser.add_argument("--starts", type=int, default=16, help="random starts (default 16)")
    parser.add_argument("--steps", type=int, default=300, help="descent steps (default 300)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the starts (default 0)")
    parser.add_argument("--compare-random", type=int, default=0, metavar="N",
                        help="also report the best of N random reachable poses")
    parser.add_argument("--json", default=None, metavar="PATH", help="write the plan as JSON")
    return parser


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in comma_list(text, keep_empty=True))
    except ValueError:
        raise InputError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise InputError(f"{what}: expected {n} comma-separated finite numbers, got {text!r}")
    return vals


def load_plan_inputs(calibration_path: str, corners_path: str | None):
    """Read the calibration and its corners; returns everything the planner needs.

    Returns:
      dict with ``model, camera, image_size, theta, R, t, data`` (:class:`CalibData`),
      ``tie, sigma2, board`` (N, 3) and ``names``.

    Raises:
      InputError: missing files or fields, views of the calibration not in the corners file,
        point counts or image sizes that do not match.
    """
    import jax.numpy as jnp

    from jaxcal.calib import tie_matrix
    from jaxcal.calib.observations import pad_observations
    from jaxcal.calib.problem import screen_views
    from jaxcal.calib.result import residual_dof
    from jaxcal.diff.implicit import make_data, view_residual
    from jaxcal.geometry import so3
    from jaxcal.io import read_calibration, read_corners

    cal = read_calibration(calibration_path)
    cpath = Path(corners_path) if corners_path else Path(calibration_path).with_name("corners.json")
    if not cpath.is_file():
        raise InputError(f"--corners: the calibration file lacks the observations; give the "
                         f"corners file it was fitted to (looked for {cpath})")
    cs = read_corners(cpath)
    if tuple(cs.image_size) != tuple(cal.image_size):
        raise InputError(f"--corners {cpath}: a {cs.image_size[0]}x{cs.image_size[1]} image, but "
                         f"the calibration {calibration_path} is of a {cal.image_size[0]}x"
                         f"{cal.image_size[1]} image (not the corners it was fitted to?)")
    if not cal.view_names:
        raise InputError(f"calibration file {calibration_path}: missing the per-view poses "
                         "('rvecs', 'tvecs')")
    names = list(cal.view_names)
    by_name = dict(zip(cs.names, zip(cs.object_points, cs.image_points, strict=True), strict=True))
    missing = [n for n in names if n not in by_name]
    if missing:
        raise InputError(f"--corners {cpath}: views {missing[:5]} of the calibration are not in "
                         "the corners file")
    objs = [np.asarray(by_name[n][0]) for n in names]
    imgs = [np.asarray(by_name[n][1]) for n in names]
    # the builder's checks on the views the calibration used (a corners file edited after the
    # fit, points outside the calibration's image): refused before anything is planned
    screen_views((objs, imgs, cal.image_size, names), f"--corners {cpath}").raise_if_bad()
    obs = pad_observations(objs, imgs)
    mask = np.asarray(obs.mask).copy()
    for view, i in cal.rejected:
        if i >= mask.shape[1]:
            raise InputError(f"calibration file: rejected point {i} of {view} does not "
                             "exist in the corners file")
        mask[names.index(view), i] = False
    model, camera = cal.model, cal.camera
    tie, _ = tie_matrix(model, cal.config.fix)  # exactly the fit's fixes (fit_config)
    theta = jnp.asarray(cal.theta)
    R = so3.exp(jnp.asarray(cal.rvecs))
    t = jnp.asarray(cal.tvecs)
    cdata = make_data(obs.object_points, obs.image_points, mask.astype(np.float64),
                      n_params=theta.shape[0])
    if cal.extras.get("sigma_px") is not None:
        sigma2 = float(cal.extras["sigma_px"]) ** 2
    else:
        import jax

        res = jax.vmap(lambda Rv, tv, o, q, w: view_residual(model)(theta, Rv, tv, o, q, w))(
            R, t, cdata.object_points, cdata.image_points, cdata.weights)
        dof = residual_dof(int(mask.sum()), int(np.any(tie != 0, axis=0).sum()), len(names))
        sigma2 = float(jnp.sum(res**2)) / max(dof, 1)
    board = objs[int(np.argmax([o.shape[0] for o in objs]))]
    return dict(model=model, camera=camera, image_size=cal.image_size, theta=theta, R=R, t=t,
                data=cdata, tie=tie, sigma2=sigma2, board=board, names=names)


def main_plan_view(args: argparse.Namespace) -> int:
    """Run ``plan-view`` for parsed ``args``; prints the plan, returns 0.

    Raises:
      InputError: bad files or options (the ``jaxcal`` command prints them and exits with 2).
    """
    from jaxcal.diff import next_view as nv
    from jaxcal.diff.uncertainty import uncertainty_summary
    from jaxcal.io._json import dumps, to_json_value

    if args.starts < 1 or args.steps < 1:
        raise InputError(f"--starts/--steps: expected positive integers, got {args.starts}, "
                         f"{args.steps}")
    if args.json and not Path(args.json).parent.is_dir():
        raise InputError(f"--json {args.json}: the folder {Path(args.json).parent} does not exist "
                         "(checked before planning)")
    inp = load_plan_inputs(args.calibration, args.corners)
    t = np.asarray(inp["t"])
    centre = np.asarray(inp["board"]).mean(axis=0)
    R = np.asarray(inp["R"])
    dists = np.linalg.norm(np.einsum("vij,j->vi", R, centre) + t, axis=1)
    if args.distance is None:
        distance = (float(dists.min()), float(dists.max()))
    else:
        distance = _floats(args.distance, 2, "--distance")
    reach = nv.Reachable(distance=distance, tilt_max_deg=args.tilt_max,
                         region=_floats(args.region, 4, "--region"), margin_px=args.margin)
    state = nv.plan_state(inp["model"], inp["theta"], inp["R"], inp["t"], inp["data"],
                          inp["tie"], inp["sigma2"])
    size = inp["image_size"]
    plan = nv.plan_next_view(state, inp["board"], size, reach, n_starts=args.starts,
                             n_steps=args.steps, seed=args.seed)
    tie = np.asarray(state.tie)
    cov = inp["sigma2"] * tie @ np.linalg.inv(np.asarray(state.S)) @ tie.T
    now = uncertainty_summary(state.camera, cov, size)
    say(f"calibration: {args.calibration} ({inp['model'].name}, {len(inp['names'])} views, "
        f"σ = {math.sqrt(inp['sigma2']):.4f} px)")
    say(f"projection uncertainty now (1σ, worst direction, px): centre {now['centre']:.4f}, "
        "corners " + ", ".join(f"{c:.4f}" if c is not None else "n/a" for c in now["corners"]))
    say(f"reachable: distance {distance[0]:.4g}..{distance[1]:.4g}, tilt <= "
        f"{args.tilt_max:g} deg, region {reach.region}, margin {args.margin:g} px")
    say("next best view (T_cam_board):")
    say(f"  rvec = [{', '.join(f'{v:.6f}' for v in plan.rvec)}] rad")
    say(f"  tvec = [{', '.join(f'{v:.6f}' for v in plan.tvec)}]")
    say(f"  board centre at pixel ({plan.centre_px[0]:.1f}, {plan.centre_px[1]:.1f}), "
        f"distance {plan.distance:.4g}, tilt {plan.tilt_deg:.1f} deg")
    lo, hi = plan.corners_px.min(axis=0), plan.corners_px.max(axis=0)
    say(f"  corners span u {lo[0]:.1f}..{hi[0]:.1f}, v {lo[1]:.1f}..{hi[1]:.1f} px")
    say(f"worst uncertainty on the image grid: {plan.worst_before:.4f} px -> "
        f"{plan.worst_after:.4f} px with this view")
    out = {"calibration": str(args.calibration), "reachable": reach._asdict(),
           "uncertainty_now": now, **plan.to_dict()}
    if args.compare_random > 0:
        rv, tv = nv.random_reachable_poses(state.camera, inp["board"], size, reach,
                                           args.compare_random, seed=args.seed + 1)
        worst, _ = nv.evaluate_views(state, inp["board"], size, rv, tv, reach)
        say(f"best of {args.compare_random} random reachable poses: {worst.min():.4f} px")
        out["best_random_worst_uncertainty_px"] = float(worst.min())
    if args.json:
        from jaxcal.io.staging import replace_file

        text = dumps(to_json_value(out)) + "\n"
        replace_file(args.json, lambda p: p.write_text(text, encoding="utf-8"))
        say(f"wrote {args.json}")
    return EXIT_OK

