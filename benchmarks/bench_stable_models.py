"""Whole-image certificate per model: the synthetic wide-angle suite and the shared fisheye set.

For each model, on the seeded suite of ``benchmarks/bench_stable.py`` (equidistant lens,
120–145° diagonal, 640×480, 13 views of a 9×6 board in the central half of the image, 0.3 px
noise) and on ``../shared/data/fisheye_gmsl_mono`` (skipped when absent):

- ``unc. cert.``: the unconstrained fit (:func:`jaxcal.calib.calibrate`) certified on the whole
  image: the corners' radius on the increasing branch and ``diagnose`` (``stable``) passing on
  ``[0, r_corner]`` — what the pipeline returns unchanged;
- ``certified``: :func:`jaxcal.stability.pipeline.calibrate_stable` certified on the whole
  image (``extras["stability"]["certified"]``), and how many needed the fall-back order
  (``fallback``: the model finally fitted);
- ``RMS ratio``: the returned fit's RMS over the unconstrained fit's of the *requested* model;
- ``time``: median wall time of a pipeline call (includes the compilations of the first case).

Usage: ``python benchmarks/bench_stable_models.py [--suite N] [--models a,b] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import statistics
import sys
import time

import numpy as np

SIZE = (640, 480)
SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "fisheye_gmsl_mono"


def suite_case(seed: int):
    """The problem of suite case ``seed`` (as benchmarks/bench_stable.py)."""
    from jaxcal.calib.synthetic import synthetic_problem
    from jaxcal.models import make_camera, model_from_name

    rng = np.random.default_rng(seed)
    fov = math.radians(rng.uniform(120.0, 145.0))
    f = math.hypot(*SIZE) / 2 / (fov / 2)
    K = np.array([[f, 0.0, (SIZE[0] - 1) / 2], [0.0, f, (SIZE[1] - 1) / 2], [0.0, 0.0, 1.0]])
    cam = make_camera(model_from_name("fisheye"), K, np.zeros(4))
    p = synthetic_problem(cam, SIZE, n_views=13, region=0.5, noise_px=0.3, seed=seed, board=(9, 6))
    return p.object_points, p.image_points, SIZE


def shared_case():
    d = json.loads((SHARED / "corners.json").read_text())
    O = [np.array(v["object_points"], float) for v in d["images"]]
    Q = [np.array(v["image_points"], float) for v in d["images"]]
    return O, Q, tuple(d["image_size"])


def unconstrained_certified(model: str, O, Q, size) -> tuple[bool, float]:
    from jaxcal.calib import calibrate
    from jaxcal.stability import diagnose, radius_from_image

    cal = calibrate(O, Q, size, model)
    rad = radius_from_image(model, np.asarray(cal.dist_coeffs), cal.K, size)
    ok = bool(rad.reached and diagnose(model, np.asarray(cal.dist_coeffs),
                                       rad.r_max * (1 + 1e-6)).stable)
    return ok, float(cal.rms_px)


def run_case(model: str, O, Q, size) -> dict:
    from jaxcal.stability.pipeline import calibrate_stable

    unc_ok, unc_rms = unconstrained_certified(model, O, Q, size)
    t = time.perf_counter()
    try:
        cal = calibrate_stable(O, Q, size, model)
    except Exception as exc:  # noqa: BLE001 - a refusal is a result of the benchmark
        return {"unc_certified": unc_ok, "certified": False, "error": str(exc)[:200],
                "time_s": time.perf_counter() - t}
    s = cal.extras["stability"]
    fb = s.get("fallback") or {}
    return {"unc_certified": unc_ok, "certified": bool(s["certified"]),
            "fitted": fb.get("model", cal.model.name), "fallback": bool(fb.get("taken")),
            "rms_ratio": float(cal.rms_px) / unc_rms, "method": s["method"],
            "time_s": time.perf_counter() - t}


def summarise(rows: list[dict]) -> dict:
    ratios = [r["rms_ratio"] for r in rows if "rms_ratio" in r]
    return {
        "cases": len(rows),
        "unc_certified": sum(r["unc_certified"] for r in rows),
        "certified": sum(r["certified"] for r in rows),
        "fallback": sum(bool(r.get("fallback")) for r in rows),
        "fitted": sorted({r.get("fitted", "error") for r in rows}),
        "rms_ratio_max": max(ratios) if ratios else None,
        "rms_ratio_median": statistics.median(ratios) if ratios else None,
        "time_median_s": statistics.median(r["time_s"] for r in rows),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", type=int, default=20, help="synthetic suite cases")
    ap.add_argument("--models", default="fisheye,division,opencv8",
                    help="comma-separated models (default fisheye,division,opencv8)")
    ap.add_argument("--json", help="write the results to this file")
    args = ap.parse_args(argv)
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    out: dict = {"suite": {}, "fisheye_gmsl_mono": {}}
    cases = [suite_case(s) for s in range(args.suite)]
    for model in models if cases else ():
        rows = []
        for i, c in enumerate(cases):
            rows.append(run_case(model, *c))
            print(f"{model} case {i}: {rows[-1]}", file=sys.stderr, flush=True)
        out["suite"][model] = {"summary": summarise(rows), "cases": rows}
    if SHARED.exists():
        shared = shared_case()
        for model in models:
            out["fisheye_gmsl_mono"][model] = run_case(model, *shared)
            print(f"{model} fisheye_gmsl_mono: {out['fisheye_gmsl_mono'][model]}",
                  file=sys.stderr, flush=True)
    else:
        print(f"(shared set absent at {SHARED}: skipped)", file=sys.stderr)
    print(f"# whole-image certificate, synthetic wide-angle suite ({args.suite} cases)")
    print("| model | unc. cert. | certified | fallback (fitted) | RMS ratio max (median) | "
          "time median |")
    print("|---|---|---|---|---|---|")
    for model, res in out["suite"].items():
        s = res["summary"]
        ratio = ("" if s["rms_ratio_max"] is None
                 else f"{s['rms_ratio_max']:.4f} ({s['rms_ratio_median']:.4f})")
        print(f"| {model} | {s['unc_certified']}/{s['cases']} | {s['certified']}/{s['cases']} | "
              f"{s['fallback']} ({', '.join(s['fitted'])}) | {ratio} | "
              f"{s['time_median_s']:.1f} s |")
    if out["fisheye_gmsl_mono"]:
        print("\n# fisheye_gmsl_mono")
        print("| model | unc. cert. | certified | fitted | RMS ratio | method | time |")
        print("|---|---|---|---|---|---|---|")
        for model, r in out["fisheye_gmsl_mono"].items():
            ratio = f"{r['rms_ratio']:.4f}" if "rms_ratio" in r else r.get("error", "")
            print(f"| {model} | {r['unc_certified']} | {r['certified']} | {r.get('fitted', '')} "
                  f"| {ratio} | {r.get('method', '')} | {r['time_s']:.1f} s |")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
