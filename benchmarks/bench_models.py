"""Throughput of project and undistort, jaxcal (jitted) against OpenCV, on the same points.

For each lens (opencv5, opencv8, fisheye, rational-r) and N points (default 10⁶):
  project:   jaxcal ``project`` vs ``cv2.projectPoints`` / ``cv2.fisheye.projectPoints``;
  undistort: jaxcal ``undistort_pixels`` vs ``cv2.undistortPoints`` with its default criteria
             (5 fixed-point iterations, unchecked) and with tight criteria (COUNT+EPS, 100,
             1e-12; ``cv2.undistortPointsIter`` in OpenCV 4, the ``criteria`` argument in 5),
             ``cv2.fisheye.undistortPoints`` for the fisheye (OpenCV has no rational-r model:
             its row has no peer);
  --baseline adds the previous path, ``solve_inverse`` (the safeguarded Newton) vmapped over
             the points alone, as ``jaxcal solve_inverse`` rows (ratio = batched / it).
The undistort rows time jaxcal three ways: ``ours`` is the jitted ``undistort_pixels`` on points
already in a JAX array, one call (the default, what the ratio column compares); ``numpy`` is the
plain ``undistort_pixels(camera, q)`` call on the NumPy array, its result read back with
``np.asarray`` (input check, copy in and out included, as cv2 is timed); ``pool2`` splits the
points in two halves undistorted by a pool of two threads, each calling the compiled program
(XLA releases the GIL), and uses the second core, which cv2.undistortPoints does not: it is not
the default, and is reported apart.
Points/s, best of ``--repeat`` runs; jaxcal's compile time is reported apart (first call minus a
steady-state call), every jaxcal timing ends with ``block_until_ready``. The table also gives each
undistortion's largest re-projection miss |K·D(p) − q| in pixels over the points (over jaxcal's
converged points for jaxcal, with the share of converged points), and the largest distance
f·|p_ours − p_peer| between jaxcal's converged points and the peer's: against the tight peer
(1e-12), jaxcal's error against an independent tight reference.

Usage: python benchmarks/bench_models.py [--n 1000000] [--repeat 3] [--baseline] [--json out.json]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ThreadPoolExecutor  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal.models import (  # noqa: E402
    Fisheye,
    make_camera,
    model_from_name,
    normalized_to_pixels,
    pixels_to_normalized,
    project,
    solve_inverse,
    undistort_pixels,
)

W, H = 1280, 960
K = np.array([[800.0, 0.0, 639.5], [0.0, 800.0, 479.5], [0.0, 0.0, 1.0]])
LENSES = {
    "opencv5": [-0.28, 0.07, 0.0008, -0.0005, 0.0],  # injective on the whole image
    "opencv8": [-0.3, 0.1, 0.0008, -0.0005, 0.01, -0.1, 0.05, 0.01],
    "fisheye": [-0.02, 0.003, -0.001, 0.0002],
    "rational-r": [-0.05, 0.02, -0.01, 0.03, 0.01, -0.02],  # jaxcal only
}
TIGHT = None  # set in main() once cv2 is imported


def _best(fn, repeat):
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _ours(fn, repeat):
    """(compile seconds, steady seconds, result) of a jitted fn, with block_until_ready."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    steady, out = _best(lambda: jax.block_until_ready(fn()), repeat)
    return max(first - steady, 0.0), steady, out


def _miss_px(cam, p, q, mask=None):
    back = np.asarray(
        normalized_to_pixels(cam.intrinsics, cam.model.distort(cam.coeffs, jnp.asarray(p)))
    )
    miss = np.nan_to_num(np.linalg.norm(back - q, axis=-1), nan=np.inf)
    return float(miss[mask].max() if mask is not None else miss.max())


def bench_lens(name, n, repeat, cv2, rng, baseline=False):
    model = model_from_name(name)
    cam = make_camera(model, K, LENSES[name])
    coeffs = np.asarray(LENSES[name])
    fisheye = isinstance(model, Fisheye)
    half = np.tan(np.radians(50.0))
    z = rng.uniform(1.0, 5.0, n)
    p_cam = np.column_stack(
        [rng.uniform(-half, half, n) * z, rng.uniform(-half, half, n) * 0.75 * z, z]
    )
    q = np.column_stack([rng.uniform(-0.5, W - 0.5, n), rng.uniform(-0.5, H - 0.5, n)])
    rows = []
    no_peer = name not in ("opencv5", "opencv8", "fisheye")

    project_jit = jax.jit(project)
    p_cam_dev = jnp.asarray(p_cam)
    comp, steady, q_ours = _ours(lambda: project_jit(cam, p_cam_dev), repeat)
    if no_peer:
        cv_t, q_cv = np.nan, np.asarray(q_ours)[:, None]
    elif fisheye:
        cv_t, q_cv = _best(
            lambda: cv2.fisheye.projectPoints(p_cam[:, None], np.zeros(3), np.zeros(3), K, coeffs)[
                0
            ],
            repeat,
        )
    else:
        cv_t, q_cv = _best(
            lambda: cv2.projectPoints(p_cam, np.zeros(3), np.zeros(3), K, coeffs)[0], repeat
        )
    diff = float(np.abs(np.asarray(q_ours) - q_cv[:, 0]).max())
    rows.append(
        dict(
            lens=name,
            op="project",
            peer="(none)"
            if no_peer
            else ("cv2.fisheye.projectPoints" if fisheye else "cv2.projectPoints"),
            ours_pts_s=n / steady,
            peer_pts_s=n / cv_t,
            compile_s=comp,
            max_diff_px=diff,
        )
    )

    undistort_jit = jax.jit(undistort_pixels)
    q_dev = jnp.asarray(q)
    comp, steady, res = _ours(lambda: undistort_jit(cam, q_dev), repeat)
    np.asarray(undistort_pixels(cam, q).p)  # compiles
    np_t, _ = _best(lambda: np.asarray(undistort_pixels(cam, q).p), repeat)
    halves = [q_dev[: n // 2], q_dev[n // 2 :]]
    with ThreadPoolExecutor(2) as pool:

        def pooled():
            return list(pool.map(lambda h: jax.block_until_ready(undistort_jit(cam, h)), halves))

        pooled()  # compiles the half size
        pool_t, _ = _best(pooled, repeat)
    conv = np.asarray(res.converged)
    ours_miss = _miss_px(cam, res.p, q, conv)
    peers = []
    if no_peer:
        pass
    elif fisheye:
        peers.append(
            (
                "cv2.fisheye.undistortPoints (default)",
                lambda: cv2.fisheye.undistortPoints(q[:, None], K, coeffs),
            )
        )
        peers.append(
            (
                "cv2.fisheye.undistortPoints (tight)",
                lambda: cv2.fisheye.undistortPoints(q[:, None], K, coeffs, criteria=TIGHT),
            )
        )
    else:
        peers.append(
            ("cv2.undistortPoints (default)", lambda: cv2.undistortPoints(q[:, None], K, coeffs))
        )
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4
            tight = lambda: cv2.undistortPointsIter(q[:, None], K, coeffs, None, None, TIGHT)  # noqa: E731
        else:  # OpenCV 5: criteria argument of undistortPoints
            tight = lambda: cv2.undistortPoints(q[:, None], K, coeffs, None, None, None, TIGHT)  # noqa: E731
        peers.append(("cv2.undistortPoints (tight)", tight))
    if no_peer:
        peers.append(("(none: not an OpenCV model)", None))
    if baseline and not fisheye:
        solve_all = jax.jit(
            jax.vmap(lambda t, c: solve_inverse(lambda x: model.distort(c, x), t), (0, None))
        )
        p_d = pixels_to_normalized(cam.intrinsics, q_dev)
        _, base_t, base = _ours(lambda: solve_all(p_d, cam.coeffs), 1)
        peers.append(("jaxcal solve_inverse alone (previous path)", (base_t, base)))
    for peer, fn in peers:
        if fn is None:
            cv_t, p_cv = np.nan, np.asarray(res.p)[:, None]
        elif isinstance(fn, tuple):
            cv_t, p_cv = fn[0], np.asarray(fn[1].p)[:, None]
        else:
            cv_t, p_cv = _best(fn, repeat)
        rows.append(
            dict(
                lens=name,
                op="undistort",
                peer=peer,
                ours_pts_s=n / steady,
                ours_numpy_pts_s=n / np_t,
                ours_pool2_pts_s=n / pool_t,
                peer_pts_s=n / cv_t,
                compile_s=comp,
                ours_converged=float(conv.mean()),
                ours_max_miss_px=ours_miss,
                peer_max_miss_px=_miss_px(cam, p_cv[:, 0], q),
                # distance to the peer's solution over our converged points, in pixels (f·|Δp|):
                # against the tight peer, our error against an independent tight reference
                ours_vs_peer_px=float(
                    K[0, 0] * np.abs(np.asarray(res.p)[conv] - p_cv[:, 0][conv]).max()
                )
                if conv.any()
                else float("nan"),
            )
        )
    return rows


def main(argv=None):
    global TIGHT
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--n", type=int, default=1_000_000, help="number of points (default 10^6)")
    ap.add_argument("--repeat", type=int, default=3, help="steady-state runs, best kept")
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON")
    ap.add_argument(
        "--baseline", action="store_true", help="time the previous solver (solve_inverse) too"
    )
    ap.add_argument(
        "--lenses", default=",".join(LENSES), help="comma-separated subset of " + ",".join(LENSES)
    )
    args = ap.parse_args(argv)
    import cv2

    TIGHT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rng = np.random.default_rng(0)
    header = dict(
        machine=platform.machine(),
        processor=platform.processor(),
        cpus=os.cpu_count(),
        python=platform.python_version(),
        jax=jax.__version__,
        jaxcal=jaxcal.__version__,
        opencv=cv2.__version__,
        device=str(jax.devices()[0]),
        dtype="float64",
        n=args.n,
        openblas_threads=os.environ.get("OPENBLAS_NUM_THREADS"),
    )
    print(" ".join(f"{k}={v}" for k, v in header.items()))
    rows = []
    for name in args.lenses.split(","):
        rows += bench_lens(name.strip(), args.n, args.repeat, cv2, rng, args.baseline)

    fmt = "{:<8} {:<10} {:<40} {:>12} {:>12} {:>7} {:>7} {:>7} {:>9}  {}"
    print(
        fmt.format(
            "lens",
            "op",
            "peer",
            "ours pts/s",
            "peer pts/s",
            "ratio",
            "numpy",
            "pool2",
            "compile",
            "accuracy",
        )
    )
    for r in rows:
        if r["op"] == "project":
            acc = f"max |ours - peer| = {r['max_diff_px']:.1e} px"
        else:
            acc = (
                f"max miss: ours {r['ours_max_miss_px']:.1e} px "
                f"({100 * r['ours_converged']:.1f}% conv.), peer {r['peer_max_miss_px']:.1e} px; "
                f"max |ours - peer| {r['ours_vs_peer_px']:.1e} px"
            )
        print(
            fmt.format(
                r["lens"],
                r["op"],
                r["peer"],
                f"{r['ours_pts_s']:.3g}",
                f"{r['peer_pts_s']:.3g}",
                f"{r['ours_pts_s'] / r['peer_pts_s']:.2f}",
                f"{r.get('ours_numpy_pts_s', np.nan) / r['peer_pts_s']:.2f}",
                f"{r.get('ours_pool2_pts_s', np.nan) / r['peer_pts_s']:.2f}",
                f"{r['compile_s']:.2f}s",
                acc,
            )
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(header=header, rows=rows), f, indent=2)
        print("wrote", args.json)


if __name__ == "__main__":
    main()
