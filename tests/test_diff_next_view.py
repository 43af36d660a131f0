"""Next best view: the planned pose beats random reachable poses; the plan-view command."""

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.calib import calibrate, synthetic
from jaxcal.calib.observations import pad_observations
from jaxcal.cli.plan_view import add_plan_view_arguments, main_plan_view
from jaxcal.diff import default_tie
from jaxcal.diff import next_view as nv
from jaxcal.diff.implicit import make_data
from jaxcal.geometry import so3
from jaxcal.io import CornerSet, write_calibration_json, write_corners
from jaxcal.models import make_camera, model_from_name, project

MODEL = model_from_name("opencv4")
SIZE = (640, 480)
CAMERA = make_camera(MODEL, intrinsics=[800.0, 790.0, 322.0, 236.0, 0.0],
                     coeffs=[-0.2, 0.08, 0.001, -0.0005])
N_STARTS, N_STEPS = 16, 300  # planner settings (one compilation for the API and the CLI test)
# random reachable poses to beat: drawn N_STARTS at a time and scored in chunks of N_STARTS
# candidates (the plan itself in the first), the shapes the planner already compiled
N_CHUNKS = 2
N_RANDOM = N_CHUNKS * N_STARTS - 1
DRAW = 4  # poses per random_reachable_poses call: it draws max(4·n, 16) = N_STARTS candidates
REACH = nv.Reachable(distance=(0.3, 1.0), tilt_max_deg=50.0)
INFO_TOL = 1e-8  # planner's predicted worst case vs recomputing S with the view appended
# the 5-view reference state, as one compiled program (plan_state run eagerly compiles each of
# its operations again for the new view count)
_plan_state_jit = jax.jit(nv.plan_state, static_argnums=0)


@pytest.fixture(scope="module")
def start():
    """A calibration so far: 4 views of a 7×5 board seen only in the central half."""
    prob = synthetic.synthetic_problem(CAMERA, SIZE, n_views=4, board=(7, 5), square=0.03,
                                       noise_px=0.2, seed=2, region=0.5)
    names = [f"v{i}.png" for i in range(4)]
    cal = calibrate(prob.object_points, prob.image_points, SIZE, MODEL, view_names=names)
    obs = pad_observations(prob.object_points, prob.image_points)
    theta = jnp.concatenate([cal.camera.intrinsics, cal.camera.coeffs])
    R = so3.exp(jnp.asarray(cal.rvecs))
    data = make_data(obs.object_points, obs.image_points, jnp.asarray(obs.mask, jnp.float64),
                     n_params=theta.shape[0])
    tie = jnp.asarray(default_tie(MODEL))
    sigma2 = cal.extras["sigma_px"] ** 2
    state = nv.plan_state(MODEL, theta, R, jnp.asarray(cal.tvecs), data, tie, sigma2)
    return prob, cal, names, state, data, theta, R


@pytest.fixture(scope="module")
def plan(start):
    prob, _, _, state, *_ = start
    return nv.plan_next_view(state, prob.object_points[0], SIZE, REACH, n_starts=N_STARTS,
                             n_steps=N_STEPS, seed=0)


def _random_poses(camera, board, n):
    """``n`` random reachable poses, ``DRAW`` per call (independent seeds 1, 2, …)."""
    rv, tv = zip(*(nv.random_reachable_poses(camera, board, SIZE, REACH, min(DRAW, n - k),
                                             seed=1 + k // DRAW)
                   for k in range(0, n, DRAW)), strict=True)
    return np.concatenate(rv), np.concatenate(tv)


def test_planned_view_beats_random_reachable_views(start, plan):
    prob, _, _, state, *_ = start
    board = prob.object_points[0]
    rv, tv = _random_poses(state.camera, board, N_RANDOM)
    assert rv.shape == (N_RANDOM, 3) and len({tuple(r) for r in rv}) == N_RANDOM
    # the plan and the random poses scored together, N_STARTS candidates per call
    rv = np.concatenate([plan.rvec[None], rv]).reshape(N_CHUNKS, N_STARTS, 3)
    tv = np.concatenate([plan.tvec[None], tv]).reshape(N_CHUNKS, N_STARTS, 3)
    worst, visible = (np.concatenate(x) for x in zip(
        *(nv.evaluate_views(state, board, SIZE, r, t, REACH) for r, t in zip(rv, tv,
                                                                              strict=True)),
        strict=True))
    worst_plan, visible_plan = worst[:1], visible[:1]
    worst_random = worst[1:]
    assert visible[1:].all()
    print(f"worst now {plan.worst_before:.4f}, planned {worst_plan[0]:.4f}, random best "
          f"{worst_random.min():.4f}, random median {np.median(worst_random):.4f}")
    assert visible_plan[0]
    assert worst_plan[0] < plan.worst_before
    assert worst_plan[0] < worst_random.min()
    # inside the reachable set
    assert REACH.distance[0] - 1e-9 <= plan.distance <= REACH.distance[1] + 1e-9
    assert plan.tilt_deg <= REACH.tilt_max_deg + 1e-9
    q = np.asarray(project(state.camera, board @ np.asarray(so3.exp(plan.rvec)).T + plan.tvec))
    m = REACH.margin_px
    assert np.all((q > -0.5 + m) & (q < np.array(SIZE) - 0.5 - m))


def test_planned_information_matches_refit_information(start, plan):
    """The planner's worst case equals the one from S recomputed with the view appended."""
    prob, _, _, state, data, theta, R = start
    board = np.asarray(prob.object_points[0])
    Rn = np.asarray(so3.exp(plan.rvec))
    q_new = np.asarray(project(state.camera, board @ Rn.T + plan.tvec))
    objs = list(prob.object_points) + [board]
    imgs = [np.asarray(x) for x in prob.image_points] + [q_new]
    obs = pad_observations(objs, imgs)
    data5 = make_data(obs.object_points, obs.image_points, jnp.asarray(obs.mask, jnp.float64),
                      n_params=theta.shape[0])
    R5 = jnp.concatenate([R, jnp.asarray(Rn)[None]])
    t5 = jnp.concatenate([jnp.asarray(start[1].tvecs), jnp.asarray(plan.tvec)[None]])
    state5 = _plan_state_jit(MODEL, theta, R5, t5, data5, state.tie, state.sigma2)
    np.testing.assert_allclose(nv.worst_uncertainty(state5, SIZE), plan.worst_after, rtol=INFO_TOL)


def test_plan_view_command(start, plan, tmp_path, capsys):
    prob, cal, names, *_ = start
    write_calibration_json(tmp_path / "calibration.json", cal)
    cs = CornerSet(SIZE, tuple(names), tuple(np.asarray(o) for o in prob.object_points),
                   tuple(np.asarray(q) for q in prob.image_points), (7, 5), 0.03)
    write_corners(tmp_path / "corners.json", cs)
    parser = argparse.ArgumentParser()
    add_plan_view_arguments(parser)
    args = parser.parse_args([str(tmp_path / "calibration.json"), "--distance", "0.3,1.0",
                              "--tilt-max", "50", "--starts", str(N_STARTS), "--steps",
                              str(N_STEPS), "--json", str(tmp_path / "plan.json")])
    assert main_plan_view(args) == 0
    text = capsys.readouterr().out
    assert "next best view" in text
    out = json.loads((tmp_path / "plan.json").read_text())
    # the command linearises at the calibration file's solution: same plan as the API
    np.testing.assert_allclose(out["worst_uncertainty_after_px"], plan.worst_after, rtol=1e-6)
    np.testing.assert_allclose(out["tvec"], plan.tvec, rtol=1e-6, atol=1e-9)
    assert out["visible"]


def test_plan_view_command_needs_the_corners(start, tmp_path):
    from jaxcal import InputError

    write_calibration_json(tmp_path / "calibration.json", start[1])
    parser = argparse.ArgumentParser()
    add_plan_view_arguments(parser)
    args = parser.parse_args([str(tmp_path / "calibration.json")])
    with pytest.raises(InputError, match="corners"):
        main_plan_view(args)
