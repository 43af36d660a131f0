"""Benchmark: the global warm start (moment relaxation, jaxcal.polyopt) vs the local one.

The warm start of ``jaxcal.stability.warm_start`` with bilinear constraints (``injective``,
``decreasing`` for rational models) is solved twice: by the local sequential-convex method
(``global_step=False``) and with the global step of ``jaxcal.stability.global_warm`` (the
problem as polynomial inequalities in the 6 coefficients, order-2 moment relaxation, exchange,
certificate). Per case: both objectives ``½|A k − c|²`` and their ratio, the relaxation's lower
bound, whether the result is certified globally optimal, which method was kept, and the times.

Cases (``docs/stability.md``, "Global warm start"):

- ``hhp``: 140 residuals from the unstable ``L_l`` of Heller, Henrion & Pajdla, "Stable radial
  distortion calibration by polynomial matrix inequalities programming", ACCV 2014, seen for
  r ≤ 1.4 with noise 1e-4, certified on ``[0, 3]``; rational-r 3/3; constraint sets
  ``stable``, ``stable + barrel``, ``stable + barrel + decreasing``; seeds 0 … N−1;
- ``suite``: the warm-start problems of the seeded wide-angle suite of
  ``benchmarks/bench_stable.py`` (equidistant lens, 120–145°, board in the central half):
  K and poses of the unconstrained rational-r fit, the interval covering the image corners
  (``warm_start_covering_image``), ``stable``;
- ``chessboard``: the same for the bundled OpenCV left chessboard (rational-r, ``stable``).

Usage: ``python benchmarks/bench_stable_warm.py [--seeds N] [--suite N] [--no-chessboard]
[--json PATH]``.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from numpy.polynomial import polynomial as npoly  # noqa: E402

import jaxcal  # noqa: E402,F401
from jaxcal.stability import radial_polynomials, warm_start  # noqa: E402

HHP2014_L_L = [-0.218, -0.145, -0.048, -0.227, 0.191, -0.244]
HHP_SETS = (("stable",), ("stable", "barrel"), ("stable", "barrel", "decreasing"))
ROOT = Path(__file__).resolve().parent.parent


def _hhp_case(seed: int):
    rng = np.random.default_rng(seed)
    r = 1.4 * np.sqrt(rng.uniform(0, 1, 70))
    phi = rng.uniform(0, 2 * np.pi, 70)
    p = np.stack([r * np.cos(phi), r * np.sin(phi)], 1)
    f, g = radial_polynomials("rational-r", HHP2014_L_L)
    u = p * (npoly.polyval(r, f) / npoly.polyval(r, g))[:, None]
    return p, u + 1e-4 * rng.normal(size=p.shape)


def _compare(label: str, run) -> dict:
    """``run(global_step)`` → WarmStart; both, timed."""
    t0 = time.perf_counter()
    loc = run(False)
    t_loc = time.perf_counter() - t0
    t0 = time.perf_counter()
    glo = run(True)
    t_glo = time.perf_counter() - t0
    g = glo.global_fit
    row = {
        "case": label,
        "objective_local": loc.objective,
        "objective_global_step": glo.objective,
        "ratio": glo.objective / loc.objective,
        "unconstrained_objective": loc.unconstrained_objective,
        "method": glo.method,
        "certified_global": glo.certified_global,
        "local_from_polyopt": glo.local_from_polyopt,
        "certified_stable": bool(glo.certified and loc.certified),
        "local_s": t_loc,
        "with_global_s": t_glo,
        "polyopt_s": None if g is None else g.time_s,
    }
    if g is not None:
        row.update(bound=g.bound, relaxation_certified=g.certified, rounds=g.rounds,
                   samples=g.samples, order=g.order, message=g.message)
        # the local method's gap to the global optimum, in units of its excess over least squares
        row["local_gap"] = (loc.objective - g.bound) / (loc.objective - loc.unconstrained_objective)
    return row


def _hhp_rows(n_seeds: int) -> list[dict]:
    rows = []
    for seed in range(n_seeds):
        p, u = _hhp_case(seed)
        for cons in HHP_SETS:
            rows.append(_compare(
                f"hhp seed {seed}, {'+'.join(cons)}",
                lambda gs, p=p, u=u, cons=cons: warm_start("rational-r", p, u, 3.0, cons,
                                                           global_step=gs)))
            print(f"  {rows[-1]['case']}: done", flush=True)
    return rows


def _pipeline_problem(O, Q, size, model="rational-r"):
    """(p, û, K) of the warm start that calibrate_stable runs: K and poses of the unconstrained
    fit fixed, the points of its inlier mask."""
    import jax.numpy as jnp

    from jaxcal.calib import calibrate
    from jaxcal.geometry import so3

    cal = calibrate(O, Q, size, model)
    R = np.asarray(so3.exp(jnp.asarray(cal.rvecs)))
    t = np.asarray(cal.tvecs)
    K = np.asarray(cal.K)
    pts, uh = [], []
    for v, (o, q) in enumerate(zip(O, Q, strict=True)):
        use = np.asarray(cal.mask)[v, : len(o)]
        o3 = np.concatenate([np.asarray(o, float)[:, :2], np.zeros((len(o), 1))], 1) \
            if np.asarray(o).shape[1] == 2 else np.asarray(o, float)
        pc = o3 @ R[v].T + t[v]
        qh = np.concatenate([np.asarray(q, float), np.ones((len(q), 1))], 1) @ np.linalg.inv(K).T
        pts.append(pc[use])
        uh.append(qh[use, :2])
    return np.concatenate(pts), np.concatenate(uh), K


def _covering_rows(label, O, Q, size) -> dict:
    from jaxcal.stability import warm_start_covering_image

    p, u, K = _pipeline_problem(O, Q, size)

    def run(gs):
        return warm_start_covering_image("rational-r", p, u, K, size, "stable", grow=1.15,
                                         max_rounds=12, global_step=gs).warm_start

    return _compare(label, run)


def _suite_rows(n_cases: int) -> list[dict]:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_stable import SUITE_SIZE, _suite_case

    rows = []
    for seed in range(n_cases):
        _, prob, fov = _suite_case(seed)
        rows.append(_covering_rows(f"suite seed {seed} ({np.degrees(fov):.0f}°), stable",
                                   prob.object_points, prob.image_points, SUITE_SIZE))
        print(f"  {rows[-1]['case']}: done", flush=True)
    return rows


def _chessboard_row() -> list[dict]:
    path = ROOT / "data" / "opencv_left_chessboard" / "corners.json"
    if not path.exists():
        return []
    d = json.loads(path.read_text())
    O = [np.array(v["object_points"], float) for v in d["images"]]
    Q = [np.array(v["image_points"], float) for v in d["images"]]
    return [_covering_rows("bundled left chessboard, stable", O, Q, tuple(d["image_size"]))]


def _print(rows: list[dict]) -> None:
    hdr = (f"{'case':<40} {'local':>11} {'global step':>11} {'ratio':>8} {'bound':>11} "
           f"{'method':>17} {'cert.':>5} {'local s':>7} {'+glob s':>7}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        b = r.get("bound")
        print(f"{r['case']:<40} {r['objective_local']:11.5e} {r['objective_global_step']:11.5e} "
              f"{r['ratio']:8.6f} {b if b is not None else float('nan'):11.5e} "
              f"{r['method'] + ('*' if r['local_from_polyopt'] else ''):>17} "
              f"{'yes' if r['certified_global'] else 'no':>5} {r['local_s']:7.2f} "
              f"{r['with_global_s']:7.2f}")
    ran = [r for r in rows if r.get("bound") is not None]
    cert = [r for r in ran if r["certified_global"]]
    print(f"\nglobal step ran on {len(ran)}/{len(rows)} cases; certified globally optimal on "
          f"{len(cert)}; objective ratio global/local: max {max(r['ratio'] for r in rows):.6f}, "
          f"min {min(r['ratio'] for r in rows):.6f}")
    if ran:
        print(f"median time: local {statistics.median(r['local_s'] for r in ran):.2f} s, "
              f"polyopt {statistics.median(r['polyopt_s'] for r in ran):.2f} s")
    print("(* the relaxation was not tight; the local method restarted from its point)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5, help="hhp seeds (× 3 constraint sets)")
    ap.add_argument("--suite", type=int, default=5, help="wide-angle suite cases (0: skip)")
    ap.add_argument("--no-chessboard", action="store_true")
    ap.add_argument("--json", help="write the rows to this file")
    args = ap.parse_args()
    rows = _hhp_rows(args.seeds)
    if args.suite:
        rows += _suite_rows(args.suite)
    if not args.no_chessboard:
        rows += _chessboard_row()
    _print(rows)
    if args.json:
        meta = {"machine": platform.processor() or platform.machine(),
                "python": platform.python_version(), "cpus": os.cpu_count()}
        Path(args.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1,
                                              default=float))


if __name__ == "__main__":
    main()
