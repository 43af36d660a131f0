"""Time of an implicit gradient vs the solve it differentiates (and vs finite differences).

For synthetic calibrations (opencv5, a 10×7 board, V views, 0.3 px noise) it times, jitted and
steady-state (median of repeats, ``block_until_ready``), compile time apart:

- ``solve``: :func:`jaxcal.diff.differentiable_calibrate` forward (Zhang + structured LM);
- ``grad``: ``jax.grad`` of fx with respect to all image points (the solve plus one implicit
  adjoint solve);
- ``jacrev``: the Jacobian of all P intrinsics/coefficients w.r.t. all image points;
- ``FD (est.)``: the central differences the gradient replaces, 2·(2·V·N) solves;

and checks the gradient against central differences on a few corners (max relative error).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_grad.py [--views 10,20,40] [--json PATH]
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", default="10,20,40")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=None, metavar="PATH")
    args = ap.parse_args()
    header = {
        "machine": platform.platform(), "processor": platform.processor() or platform.machine(),
        "jax": jax.__version__, "dtype": "float64", "device": str(jax.devices()[0]),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
    }
    print(" ".join(f"{k}={v}" for k, v in header.items()))
    rows = [run(int(v), args.repeats) for v in args.views.split(",")]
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
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"header": header, "rows": rows}, fh, indent=2)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
