"""Extrapolation to the image corners: the stable pipeline with and without the automatic shape
choice (``jaxcal.stability.shape_choice``) on the synthetic wide-angle suite of
``benchmarks/bench_stable.py`` (equidistant lens, 120–145° diagonal, board in the central half of
the image, 0.3 px noise, 640×480, 13 views of a 9×6 board).

Per case and model (``rational-r``, ``opencv8``): the unconstrained fit, then
``calibrate_stable`` with the default constraints (``stable``) and ``shape="none"`` (plain, the
default) or ``shape="auto"``, both handed the same unconstrained fit. Columns: certified (and
covering the image), RMS over the unconstrained RMS, the corner error against the true camera
(largest distance over the 4 image corners between the corner and its true ray projected by
the fit, px), the call's wall time and auto / plain time ratio, and what the choice did.

Usage: ``python benchmarks/bench_stable_extrapolation.py [--suite N] [--quick] [--json PATH]``
(``--quick``: 6 cases).
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_stable import SUITE_SIZE, _corner_error, _suite_case  # noqa: E402

MODELS = ("rational-r", "opencv8")


def _one(prob, true_cam, unc, model, shape):
    from jaxcal.stability.pipeline import calibrate_stable

    t0 = time.perf_counter()
    cal = calibrate_stable(prob.object_points, prob.image_points, SUITE_SIZE, model,
                           shape=shape, unconstrained=unc)
    t = time.perf_counter() - t0
    st = cal.extras["stability"]
    shape = st.get("shape") or {}
    return {"certified": bool(st["certified"] and st["covers_image"]),
            "rms_ratio": float(cal.rms_px) / float(unc.rms_px),
            "corner_px": _corner_error(true_cam, cal.camera, SUITE_SIZE), "time_s": t,
            "method": st["method"], "fitted": cal.model.name,
            "chosen": shape.get("chosen"), "suggested": shape.get("suggested"),
            "kept": shape.get("kept"), "shape_rms_ratio": shape.get("rms_ratio"),
            "coverage_px_ratio": shape.get("coverage_px_ratio"),
            "data_radius": st.get("data_radius"), "corner_radius": st.get("corner_radius")}


def run(n_cases: int) -> dict:
    from jaxcal.calib import calibrate

    cases = []
    for seed in range(n_cases):
        true_cam, prob, fov = _suite_case(seed)
        row = {"seed": seed, "fov_deg": float(np.degrees(fov))}
        for model in MODELS:
            unc = calibrate(prob.object_points, prob.image_points, SUITE_SIZE, model)
            row[model] = {"unc_corner_px": _corner_error(true_cam, unc.camera, SUITE_SIZE),
                          "plain": _one(prob, true_cam, unc, model, "none"),
                          "auto": _one(prob, true_cam, unc, model, "auto")}
            p, a = row[model]["plain"], row[model]["auto"]
            print(f"  case {seed:2d} {model:10s} plain {p['corner_px']:6.1f} px "
                  f"×{p['rms_ratio']:.4f} {p['time_s']:5.2f} s | auto {a['corner_px']:6.1f} px "
                  f"×{a['rms_ratio']:.4f} "
                  f"{a['time_s']:5.2f} s chosen {a['chosen']} (suggested {a['suggested']}, "
                  f"shape fit ×{a['shape_rms_ratio'] or float('nan'):.4f})", flush=True)
        cases.append(row)
    summary = {}
    for model in MODELS:
        rows = [c[model] for c in cases]
        later = rows[1:] or rows  # the first case carries the compilations
        s = {"cases": len(rows)}
        for lab in ("plain", "auto"):
            x = [r[lab] for r in rows]
            s[lab] = {"certified": sum(r["certified"] for r in x),
                      "rms_ratio_max": max(r["rms_ratio"] for r in x),
                      "rms_ratio_median": float(np.median([r["rms_ratio"] for r in x])),
                      "corner_px_median": float(np.median([r["corner_px"] for r in x])),
                      "corner_px_max": float(np.max([r["corner_px"] for r in x])),
                      "time_s_median": float(np.median([r[lab]["time_s"] for r in later]))}
        s["unc_corner_px_median"] = float(np.median([r["unc_corner_px"] for r in rows]))
        s["auto_kept"] = sum(bool(r["auto"]["kept"]) for r in rows)
        s["auto_suggested"] = sum(bool(r["auto"]["suggested"]) for r in rows)
        s["time_ratio_median"] = float(np.median([r["auto"]["time_s"] / r["plain"]["time_s"]
                                                  for r in later]))
        s["corner_improved"] = sum(r["auto"]["corner_px"] < r["plain"]["corner_px"] for r in rows)
        summary[model] = s
    return {"cases": cases, "summary": summary}


def _print(res: dict) -> None:
    sm = res["summary"]
    n = sm[MODELS[0]]["cases"]
    print(f"\n# extrapolation to the image corners, synthetic wide-angle suite ({n} cases)")
    print(f"{'fit':26s} {'cert.':>6s} {'RMS ratio max':>13s} {'RMS ratio med':>13s} "
          f"{'corner px med':>13s} {'corner px max':>13s} {'call s*':>7s} {'auto/plain t*':>13s}")
    for model in MODELS:
        s = sm[model]
        print(f"{model + ' unconstrained':26s} {'':>6s} {'':>13s} {'':>13s} "
              f"{s['unc_corner_px_median']:13.1f}")
        for lab in ("plain", "auto"):
            x = s[lab]
            name = f"{model} " + ("stable" if lab == "plain" else "stable, shape auto")
            print(f"{name:26s} {x['certified']:>6d} {x['rms_ratio_max']:13.4f} "
                  f"{x['rms_ratio_median']:13.4f} {x['corner_px_median']:13.1f} "
                  f"{x['corner_px_max']:13.1f} {x['time_s_median']:7.2f} "
                  + (f"{s['time_ratio_median']:13.2f}" if lab == "auto" else ""))
        print(f"{'':26s} shape suggested on {s['auto_suggested']}/{n}, kept on "
              f"{s['auto_kept']}/{n}; corner error lower with auto on {s['corner_improved']}/{n}")
    print("(* median over the cases after the first, which carries the compilations; corner px: "
          "largest distance over the 4 image corners between the corner and its true ray "
          "projected by the fit; RMS ratio: over the unconstrained fit's RMS)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", type=int, default=20, help="synthetic suite cases")
    ap.add_argument("--quick", action="store_true", help="6 cases")
    ap.add_argument("--json", help="write results to this file")
    ap.add_argument("--barrel-set", default=None, metavar="a,b",
                    help="the names the choice adds for a barrel lens (default: the library's "
                    "shape_choice.SHAPE_CONSTRAINTS, barrel,decreasing), for comparisons")
    args = ap.parse_args()
    if args.barrel_set:
        from jaxcal.stability import shape_choice

        shape_choice.SHAPE_CONSTRAINTS = {**shape_choice.SHAPE_CONSTRAINTS,
                                          "barrel": tuple(args.barrel_set.split(","))}
    import jax

    n = 6 if args.quick else args.suite
    header = (f"# bench_stable_extrapolation  python {platform.python_version()}  jax "
              f"{jax.__version__}  numpy {np.__version__}  float64  {platform.machine()}  "
              f"OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}")
    print(header)
    res = run(n)
    _print(res)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"header": header, "barrel_set": args.barrel_set, **res}, fh, indent=2,
                      default=float)


if __name__ == "__main__":
    main()
