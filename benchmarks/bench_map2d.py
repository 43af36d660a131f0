"""Benchmark of the 2-D distortion-map certificate (``jaxcal.stability.map2d``).

Rows:
- seeded random OpenCV models per family (``opencv5/8/12/14``: radial, tangential from weak to
  folding, prism and tilt terms), each certified on a disk of random radius 0.3–1.2: how many
  are certified / fold / stay undecided, whether the verdict ever disagrees with the dense
  reference (``det`` of ``jax.jacfwd`` of jaxcal's own ``OpenCV.distort`` on a 201 × 201 grid
  of the disk: a certified model with a grid point ``det J ≤ 0``, or a fold witness where
  ``det J > 0``), and the time of the certificate against that grid check (the baseline: a
  dense check, which proves nothing between its points);
- OpenCV's reference fits of the bundled and shared image sets, on the disk covering the image
  (``certify_map_on_image``).

Usage: ``python benchmarks/bench_map2d.py [--n N] [--seed S] [--json PATH]``.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcal  # noqa: E402,F401
from jaxcal.models import model_from_name  # noqa: E402
from jaxcal.stability import map2d  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]
GRID = 201


def _det_fn():
    model = model_from_name("opencv14")

    def det(c, p):
        return jnp.linalg.det(jax.jacfwd(lambda q: model.distort(c, q))(p))

    return jax.jit(jax.vmap(det, in_axes=(None, 0)))


def _random_model(rng, n):
    c = np.zeros(14)
    c[[0, 1, 4]] = rng.normal(0, [0.15, 0.05, 0.02])
    c[2:4] = rng.normal(0, 0.1, 2) * rng.choice([0.01, 0.3, 1.0, 3.0])
    if n >= 8:
        c[5:8] = rng.normal(0, 0.1, 3) * rng.choice([0, 1])
    if n >= 12:
        c[8:12] = rng.normal(0, 0.05, 4)
    if n >= 14:
        c[12:14] = rng.normal(0, 0.05, 2)
    if n == 5:
        c[5:] = 0
    return c


def random_rows(n_models, seed):
    det = _det_fn()
    g = np.linspace(-1, 1, GRID)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    unit = np.stack([gx[gx**2 + gy**2 <= 1], gy[gx**2 + gy**2 <= 1]], axis=-1)
    det(jnp.zeros(14), jnp.asarray(unit)).block_until_ready()  # compiled before timing
    rng = np.random.default_rng(seed)
    rows = []
    for n in (5, 8, 12, 14):
        counts: dict[str, int] = {}
        t_cert, t_cpu, t_grid, disagree = [], [], [], 0
        for _ in range(n_models):
            c = _random_model(rng, n)
            R = float(rng.uniform(0.3, 1.2))
            t0, c0 = time.perf_counter(), time.process_time()
            cert = map2d.certify_map(f"opencv{n}", c[:n], R, force=True)
            t_cert.append(time.perf_counter() - t0)
            t_cpu.append(time.process_time() - c0)
            t0 = time.perf_counter()
            d = np.asarray(det(jnp.asarray(c), jnp.asarray(unit * R)))
            t_grid.append(time.perf_counter() - t0)
            counts[cert.status] = counts.get(cert.status, 0) + 1
            if cert.status == "certified" and not np.all(d > 0):
                disagree += 1
            if cert.status == "folds":
                w = float(det(jnp.asarray(c), jnp.asarray([cert.witness]))[0])
                disagree += w > 1e-12
            disagree += not cert.crosscheck_ok
        rows.append({
            "family": f"opencv{n}", "models": n_models, "statuses": counts,
            "disagreements": int(disagree),
            "certificate_ms_median": 1e3 * statistics.median(t_cert),
            "certificate_ms_max": 1e3 * max(t_cert),
            "certificate_cpu_ms_median": 1e3 * statistics.median(t_cpu),
            "grid_ms_median": 1e3 * statistics.median(t_grid),
        })
    return rows


def real_rows():
    sets = [REPO / "data" / "opencv_left_chessboard",
            REPO.parent / "shared" / "data" / "handeye_kuka_1",
            REPO.parent / "shared" / "data" / "fisheye_gmsl_mono"]
    rows = []
    for path in sets:
        if not (path / "opencv_reference.json").exists():
            continue
        ref = json.loads((path / "opencv_reference.json").read_text())
        for key in ("pinhole_default", "pinhole_rational"):
            cal = ref["calibrations"][key]
            model = "opencv8" if key == "pinhole_rational" else "opencv5"
            map2d.certify_map_on_image(model, cal["dist"], cal["K"], ref["image_size_wh"])
            t0, c0 = time.perf_counter(), time.process_time()
            c = map2d.certify_map_on_image(model, cal["dist"], cal["K"], ref["image_size_wh"])
            rows.append({"set": path.name, "fit": key, "status": c.status, "radius": c.radius,
                         "ms": 1e3 * (time.perf_counter() - t0),
                         "cpu_ms": 1e3 * (time.process_time() - c0), "message": c.message})
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100, help="random models per family")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, metavar="PATH")
    args = ap.parse_args()
    rand = random_rows(args.n, args.seed)
    print(f"random models, certificate vs a {GRID}x{GRID} jacfwd grid of the disk")
    print(f"{'family':<9} {'models':>6} {'statuses':<46} {'disagree':>8} {'cert ms med':>11} "
          f"{'max':>7} {'cpu med':>7} {'grid ms':>8} {'ratio':>6}")
    for r in rand:
        st = ", ".join(f"{k} {v}" for k, v in sorted(r["statuses"].items()))
        print(f"{r['family']:<9} {r['models']:>6} {st:<46} {r['disagreements']:>8} "
              f"{r['certificate_ms_median']:>11.1f} {r['certificate_ms_max']:>7.1f} "
              f"{r['certificate_cpu_ms_median']:>7.1f} "
              f"{r['grid_ms_median']:>8.1f} "
              f"{r['certificate_ms_median'] / r['grid_ms_median']:>6.2f}")
    real = real_rows()
    print("\nOpenCV reference fits, disk covering the image")
    for r in real:
        print(f"{r['set']:<24} {r['fit']:<17} {r['status']:<10} R {r['radius']:.4g} "
              f"{r['ms']:7.1f} ms ({r['cpu_ms']:.1f} CPU)  {r['message']}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(
            {"random": rand, "real": real, "machine": platform.platform(),
             "cpus": os.cpu_count()}, indent=1) + "\n")


if __name__ == "__main__":
    main()
