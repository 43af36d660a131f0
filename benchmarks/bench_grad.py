"""Time of an implicit gradient vs the solve it differentiates (and vs finite differences).

For synthetic calibrations (opencv5, a 10×7 board, V views, 0.3 px noise) it times, jitted and
steady-state (median of repeats, ``block_until_ready``), compile time apart:

- ``solve``: :func:`jaxcal.diff.differentiable_calibrate` forward (Zhang + structured LM);
- ``grad``: ``jax.grad`` of fx with respect to all image points (the solve plus one implicit
  adjoint solve);
- ``jacrev``: the Jacobian of all P intrinsics/coefficients w.r.t. all image points;
- ``FD (est.)``: the central differences the gradient replaces, 2·(2·V·N) solves;

and checks the gradient against central differences on a few corners (max relative error).

Two more tables, for the other solvers with implicit gradients:

- hand-eye (:mod:`jaxcal.diff.handeye`, synthetic eye-in-hand scenes of n poses, 0.1°/1 mm
  noise): the geometric SE(3) refinement (``grad`` of ``T_gripper_cam``'s x translation w.r.t. all
  robot poses, ``jacrev`` of X and Z w.r.t. them) and the chain reprojection refinement
  (opencv5 camera, a 5×4 board; ``grad`` w.r.t. all image corners, ``jacrev`` of X and Z);
- certified-stable (:mod:`jaxcal.diff.stable`): the endpoint case of ``tests/test_diff_stable.py``
  (opencv5, ``stable``, V views of a 6×4 board): ``solve`` is the KKT polish from the stable start
  (the function the gradient differentiates), ``pipeline`` the ``calibrate_stable`` run that
  produced the start; ``grad`` of fx and ``jacrev`` of all parameters w.r.t. all image points.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_grad.py [--views 10,20,40]
        [--handeye-poses 15,40] [--stable-views 4,8] [--json PATH]
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcal  # noqa: E402,F401
from jaxcal.calib import synthetic  # noqa: E402
from jaxcal.calib.observations import pad_observations  # noqa: E402
from jaxcal.diff import default_tie, differentiable_calibrate  # noqa: E402
from jaxcal.models import make_camera, model_from_name  # noqa: E402

FD_STEP_PX = 1e-2


def _timed(fn, *args, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    steady = float(np.median(times))
    return steady, max(first - steady, 0.0)


def run(n_views: int, repeats: int) -> dict:
    model = model_from_name("opencv5")
    cam = make_camera(model, intrinsics=[800.0, 790.0, 322.0, 236.0, 0.0],
                      coeffs=[-0.2, 0.08, 0.001, -0.0005, 0.0])
    prob = synthetic.synthetic_problem(cam, (640, 480), n_views=n_views, board=(10, 7),
                                       square=0.03, noise_px=0.3, seed=n_views)
    obs = pad_observations(prob.object_points, prob.image_points)
    o, q = obs.object_points, obs.image_points
    w = jnp.asarray(obs.mask, jnp.float64)
    size = jnp.array([640.0, 480.0])
    tie = jnp.asarray(default_tie(model))

    def calib(q):
        return differentiable_calibrate(model, o, q, w, size, tie)

    solve = jax.jit(lambda q: calib(q).theta)
    grad = jax.jit(jax.grad(lambda q: calib(q).theta[0]))
    jac = jax.jit(jax.jacrev(lambda q: calib(q).theta))
    t_solve, c_solve = _timed(solve, q, repeats=repeats)
    t_grad, c_grad = _timed(grad, q, repeats=repeats)
    t_jac, c_jac = _timed(jac, q, repeats=repeats)
    n_inputs = int(np.prod(q.shape))
    g = np.asarray(grad(q))
    rng = np.random.default_rng(0)
    errs = []
    floor = 1e-3 * float(np.max(np.abs(g)))  # entries below are compared absolutely (FD noise)
    for _ in range(4):
        idx = (int(rng.integers(n_views)), int(rng.integers(q.shape[1])), int(rng.integers(2)))
        fd = (float(solve(q.at[idx].add(FD_STEP_PX))[0])
              - float(solve(q.at[idx].add(-FD_STEP_PX))[0])) / (2 * FD_STEP_PX)
        errs.append(abs(g[idx] - fd) / max(abs(fd), floor))
    return {
        "views": n_views, "points": int(w.sum()), "solve_s": t_solve, "grad_s": t_grad,
        "jacrev_s": t_jac, "fd_estimate_s": 2 * n_inputs * t_solve,
        "grad_over_solve": t_grad / t_solve, "jacrev_over_solve": t_jac / t_solve,
        "compile_solve_s": c_solve, "compile_grad_s": c_grad, "compile_jacrev_s": c_jac,
        "grad_vs_fd_max_rel_err": float(max(errs)),
    }


def _fd_errors(grad_at, value, x, n, h, rng, floor_frac=1e-3):
    """Max relative error of ``grad_at(idx)`` vs central differences of ``value`` on n entries."""
    errs = []
    for _ in range(n):
        idx = tuple(int(rng.integers(s)) for s in x.shape)
        fd = (float(value(x.at[idx].add(h))) - float(value(x.at[idx].add(-h)))) / (2 * h)
        errs.append((grad_at(idx), fd))
    floor = floor_frac * max(abs(fd) for _, fd in errs)
    return float(max(abs(g - fd) / max(abs(fd), floor) for g, fd in errs))


def run_handeye(n_poses: int, repeats: int) -> list[dict]:
    from jaxcal import handeye
    from jaxcal.diff import differentiable_handeye, differentiable_reprojection
    from jaxcal.geometry import se3
    from jaxcal.models import project

    sc = handeye.make_scene(n_poses, n_poses, 0.1, 1.0)
    X0 = sc.X_true @ np.asarray(se3.exp(jnp.array([0.01, 0.0, 0.005, 0.01, 0.0, -0.01])))
    Z0 = sc.Z_true
    sigma = jnp.array([np.radians(0.1), 1e-3])
    Tb, Tc = jnp.asarray(sc.T_base_gripper), jnp.asarray(sc.T_cam_target)
    rng = np.random.default_rng(0)
    rows = []

    def geo(Tb):
        r = differentiable_handeye(Tb, Tc, X0, Z0, sigma)
        return jnp.concatenate([r.X[:3].ravel(), r.Z[:3].ravel()])

    cam = make_camera(model_from_name("opencv5"), intrinsics=[600.0, 610.0, 320.0, 240.0, 0.0],
                      coeffs=[-0.1, 0.02, 0.001, -0.001, 0.0])
    gx, gy = np.meshgrid(np.arange(5) - 2.0, np.arange(4) - 1.5)
    obj = np.stack([0.05 * gx.ravel(), 0.05 * gy.ravel(), np.zeros(gx.size)], axis=-1)
    Tct = np.asarray(sc.T_cam_target)
    p_cam = np.einsum("nij,pj->npi", Tct[:, :3, :3], obj) + Tct[:, None, :3, 3]
    img = jnp.asarray(np.asarray(project(cam, jnp.asarray(p_cam)))
                      + 0.2 * rng.normal(size=p_cam.shape[:2] + (2,)))

    def chain(q):
        r = differentiable_reprojection(X0, Z0, Tb, cam, obj, q)
        return jnp.concatenate([r.X[:3].ravel(), r.Z[:3].ravel()])

    def fd_error_geometric(solve):
        i = 1  # a twist on robot pose i, through the chain rule of T exp(δ)
        g = np.asarray(jax.grad(lambda d: geo(Tb.at[i].set(Tb[i] @ se3.exp(d)))[3])(jnp.zeros(6)))
        return _fd_errors(lambda idx: float(g[idx]),
                          lambda d: solve(Tb.at[i].set(Tb[i] @ se3.exp(d)))[3], jnp.zeros(6), 3,
                          1e-3, rng)

    def fd_error_chain(solve, grad):
        g = np.asarray(grad(img))
        return _fd_errors(lambda idx: float(g[idx]), lambda q: solve(q)[3], img, 3, 1e-1, rng)

    for name, fn, x, n_inputs in (("geometric", geo, Tb, 6 * n_poses),
                                  ("chain", chain, img, int(np.prod(img.shape)))):
        solve = jax.jit(fn)
        grad = jax.jit(jax.grad(lambda x, fn=fn: fn(x)[3]))
        jac = jax.jit(jax.jacrev(fn))
        t_solve, c_solve = _timed(solve, x, repeats=repeats)
        t_grad, c_grad = _timed(grad, x, repeats=repeats)
        t_jac, c_jac = _timed(jac, x, repeats=repeats)
        err = fd_error_geometric(solve) if name == "geometric" else fd_error_chain(solve, grad)
        rows.append({
            "solver": f"handeye {name}", "size": f"{n_poses} poses", "inputs": n_inputs,
            "solve_s": t_solve, "grad_s": t_grad, "jacrev_s": t_jac,
            "fd_estimate_s": 2 * n_inputs * t_solve, "grad_over_solve": t_grad / t_solve,
            "jacrev_over_solve": t_jac / t_solve, "compile_solve_s": c_solve,
            "compile_grad_s": c_grad, "compile_jacrev_s": c_jac, "grad_vs_fd_max_rel_err": err,
        })
    return rows


def run_stable(n_views: int, repeats: int) -> dict:
    import math

    from jaxcal.diff.stable import jitted_stable_kkt, polish_stable, stable_kkt
    from jaxcal.stability.pipeline import calibrate_stable

    size = (640, 480)
    rng = np.random.default_rng(3)
    fov = math.radians(rng.uniform(110.0, 140.0))
    f = math.hypot(*size) / 2 / (fov / 2)
    K = np.array([[f, 0.0, (size[0] - 1) / 2], [0.0, f, (size[1] - 1) / 2], [0.0, 0.0, 1.0]])
    cam = make_camera(model_from_name("fisheye"), K, np.zeros(4))
    prob = synthetic.synthetic_problem(cam, size, n_views=n_views, region=0.5, noise_px=0.3,
                                       seed=3, board=(6, 4))
    for _ in range(2):  # the second run is timed (compiled)
        t0 = time.perf_counter()
        cal = calibrate_stable(prob.object_points, prob.image_points, size, "opencv5", r_max=2.0)
        t_pipe = time.perf_counter() - t0
    res = polish_stable(cal, prob.object_points, prob.image_points)
    kkt, data = res.problem, res.data
    polish = jitted_stable_kkt()

    def theta(q):
        return stable_kkt(kkt, data._replace(image_points=q)).theta

    solve = jax.jit(lambda q: polish(kkt, data._replace(image_points=q)).theta)
    grad = jax.jit(jax.grad(lambda q: theta(q)[0]))
    jac = jax.jit(jax.jacrev(theta))
    q = data.image_points
    t_solve, c_solve = _timed(solve, q, repeats=repeats)
    t_grad, c_grad = _timed(grad, q, repeats=repeats)
    t_jac, c_jac = _timed(jac, q, repeats=repeats)
    g = np.asarray(grad(q))
    err = _fd_errors(lambda idx: float(g[idx]), lambda x: solve(x)[0], q, 3, FD_STEP_PX,
                     np.random.default_rng(0))
    n_inputs = int(2 * np.asarray(data.weights).sum())
    return {
        "solver": "stable (KKT polish)", "size": f"{n_views} views",
        "active": [f"{a.constraint}@{'interior' if a.interior else 'end'}" for a in res.active],
        "inputs": n_inputs, "pipeline_s": t_pipe, "solve_s": t_solve, "grad_s": t_grad,
        "jacrev_s": t_jac, "fd_estimate_s": 2 * n_inputs * t_solve,
        "grad_over_solve": t_grad / t_solve, "jacrev_over_solve": t_jac / t_solve,
        "grad_over_pipeline": t_grad / t_pipe, "compile_solve_s": c_solve,
        "compile_grad_s": c_grad, "compile_jacrev_s": c_jac, "grad_vs_fd_max_rel_err": err,
    }


def _print_solver_rows(rows: list[dict]) -> None:
    print(f"{'solver':>20} {'size':>9} {'inputs':>6} {'solve ms':>9} {'grad ms':>8} "
          f"{'grad/solve':>10} {'jacrev ms':>9} {'jac/solve':>9} {'FD est. s':>9} "
          f"{'compile s (solve/grad/jac)':>27} {'|g-FD|/|FD|':>11}")
    for r in rows:
        print(f"{r['solver']:>20} {r['size']:>9} {r['inputs']:>6} {1e3 * r['solve_s']:>9.2f} "
              f"{1e3 * r['grad_s']:>8.2f} {r['grad_over_solve']:>10.2f} "
              f"{1e3 * r['jacrev_s']:>9.2f} {r['jacrev_over_solve']:>9.2f} "
              f"{r['fd_estimate_s']:>9.2f} "
              f"{r['compile_solve_s']:>8.1f}/{r['compile_grad_s']:.1f}/{r['compile_jacrev_s']:.1f}"
              f"{'':>9} {r['grad_vs_fd_max_rel_err']:>11.1e}")
        if "pipeline_s" in r:
            print(f"{'':>20} calibrate_stable (the start): {r['pipeline_s']:.2f} s (compiled); "
                  f"grad/pipeline {r['grad_over_pipeline']:.1e}; active: "
                  f"{', '.join(r['active']) or 'none'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", default="10,20,40")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--handeye-poses", default="15", help="comma list; empty to skip")
    ap.add_argument("--stable-views", default="4", help="comma list; empty to skip")
    ap.add_argument("--json", default=None, metavar="PATH")
    args = ap.parse_args()
    header = {
        "machine": platform.platform(), "processor": platform.processor() or platform.machine(),
        "jax": jax.__version__, "dtype": "float64", "device": str(jax.devices()[0]),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
    }
    print(" ".join(f"{k}={v}" for k, v in header.items()))
    rows = [run(int(v), args.repeats) for v in filter(None, args.views.split(","))]
    print(f"{'views':>5} {'points':>6} {'solve ms':>9} {'grad ms':>8} {'grad/solve':>10} "
          f"{'jacrev ms':>9} {'jac/solve':>9} {'FD est. s':>9} {'compile s (solve/grad/jac)':>27} "
          f"{'|g-FD|/|FD|':>11}")
    for r in rows:
        print(f"{r['views']:>5} {r['points']:>6} {1e3 * r['solve_s']:>9.2f} "
              f"{1e3 * r['grad_s']:>8.2f} {r['grad_over_solve']:>10.2f} "
              f"{1e3 * r['jacrev_s']:>9.2f} {r['jacrev_over_solve']:>9.2f} "
              f"{r['fd_estimate_s']:>9.2f} "
              f"{r['compile_solve_s']:>8.1f}/{r['compile_grad_s']:.1f}/{r['compile_jacrev_s']:.1f}"
              f"{'':>9} {r['grad_vs_fd_max_rel_err']:>11.1e}")
    other = []
    for v in filter(None, args.handeye_poses.split(",")):
        other += run_handeye(int(v), args.repeats)
    for v in filter(None, args.stable_views.split(",")):
        other.append(run_stable(int(v), args.repeats))
    if other:
        print()
        _print_solver_rows(other)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"header": header, "rows": rows, "solvers": other}, fh, indent=2)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
