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

``--rules``: instead, the selection rules tried for a default (``docs/stability.md``,
"Extrapolation to the image corners"), all from the same run's fits per case and model: the
unconstrained fit; ``stable`` (plain); ``shape="auto"``; ``stable`` plus ``barrel`` alone and
plus ``decreasing`` alone; and a hold-out: the points beyond :data:`HOLD_OUT` of the observed
pixel radius left out, plain and ``stable,barrel,decreasing`` fitted on the rest (views left
with fewer than :data:`MIN_VIEW_POINTS` points dropped), their RMS on the held-out points
(the inner fits' poses). Rules: ``plain``; ``auto``; ``holdout`` (auto's shaped fit when kept
and its hold-out RMS is the lower, else plain); ``guard`` (auto's unless its projections of the
plain fit's corner rays differ from plain's by more than :data:`GUARD_PX`); ``medoid`` (of the
certified candidates within 1.02× RMS, the one whose projections of the plain fit's corner rays
have the smallest median distance, max over the 4 corners, to the other candidates', the
unconstrained fit voting).

Usage: ``python benchmarks/bench_stable_extrapolation.py [--suite N] [--quick] [--rules]
[--json PATH]`` (``--quick``: 6 cases).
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
STABLE = ("no_pole", "positive", "injective")
HOLD_OUT = 0.85  # --rules hold-out: points beyond this × the observed pixel radius held out
MIN_VIEW_POINTS = 8  # a view left with fewer points is dropped from the hold-out fits
GUARD_PX = 50.0  # --rules guard: shaped fit rejected past this disagreement with plain, px
RMS_BOUND = 1.02
RULES = ("plain", "auto", "holdout", "guard", "medoid")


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


def _hold_out(prob, K):
    """(inner object points, inner image points, [(inner view index, held-out o, q)])."""
    c = np.array([K[0, 2], K[1, 2]])
    rad = [np.linalg.norm(np.asarray(q) - c, axis=1) for q in prob.image_points]
    cut = HOLD_OUT * max(float(r.max()) for r in rad)
    io, iq, held = [], [], []
    for o, q, r in zip(prob.object_points, prob.image_points, rad, strict=True):
        k = r <= cut
        if k.sum() >= MIN_VIEW_POINTS:
            io.append(np.asarray(o)[k])
            iq.append(np.asarray(q)[k])
            held.append((len(io) - 1, np.asarray(o)[~k], np.asarray(q)[~k]))
    return io, iq, held


def _held_rms(cal, held) -> float:
    import jax.numpy as jnp

    from jaxcal.geometry import so3
    from jaxcal.models import project

    R, t = so3.exp_host(np.asarray(cal.rvecs)), np.asarray(cal.tvecs)
    e2, n = 0.0, 0
    for v, o, q in held:
        if len(o):
            qq = np.asarray(project(cal.camera, jnp.asarray(o @ R[v].T + t[v])))
            e2, n = e2 + float(np.sum((qq - q) ** 2)), n + len(o)
    return float(np.sqrt(e2 / max(n, 1)))


def _corner_projections(cams, ref):
    """Per camera, the projections (4, 2) of the corner rays of camera ``ref``."""
    import jax.numpy as jnp

    from jaxcal.models import project, unproject
    from jaxcal.stability import image_corners

    rays, _ = unproject(cams[ref], jnp.asarray(image_corners(SUITE_SIZE)))
    return {k: np.asarray(project(c, rays)) for k, c in cams.items()}


def _dist(a, b) -> float:
    e = np.linalg.norm(a - b, axis=-1)
    return float(np.max(np.where(np.isfinite(e), e, np.inf)))


def run_rules(n_cases: int) -> dict:
    """The selection rules of ``--rules`` (module docstring), per case and model."""
    from jaxcal.calib import calibrate
    from jaxcal.stability.pipeline import calibrate_stable

    def stable(o, q, model, unc, **kw):
        t0 = time.perf_counter()
        try:
            cal = calibrate_stable(o, q, SUITE_SIZE, model, unconstrained=unc, **kw)
        except Exception as exc:  # noqa: BLE001 - a candidate that cannot be fitted is left out
            print(f"    {model} {kw}: {type(exc).__name__}: {str(exc)[:120]}", flush=True)
            return None, time.perf_counter() - t0
        return cal, time.perf_counter() - t0

    cases = []
    for seed in range(n_cases):
        true_cam, prob, fov = _suite_case(seed)
        P = (prob.object_points, prob.image_points)
        row = {"seed": seed, "fov_deg": float(np.degrees(fov))}
        for model in MODELS:
            unc = calibrate(*P, SUITE_SIZE, model)
            fits = {"unc": (unc, 0.0),
                    "plain": stable(*P, model, unc),
                    "auto": stable(*P, model, unc, shape="auto"),
                    "b": stable(*P, model, unc, constraints=STABLE + ("barrel",)),
                    "d": stable(*P, model, unc, constraints=STABLE + ("decreasing",))}
            cand = {k: {"corner_px": _corner_error(true_cam, c.camera, SUITE_SIZE),
                        "rms_ratio": float(c.rms_px) / float(unc.rms_px), "time_s": t,
                        "certified": k == "unc" or bool(c.extras["stability"]["certified"]
                                                        and c.extras["stability"]["covers_image"])}
                    for k, (c, t) in fits.items() if c is not None}
            shape_rec = fits["auto"][0].extras["stability"].get("shape") or {}
            kept = bool(shape_rec.get("kept"))
            # hold-out: plain and barrel,decreasing on the inner points
            io, iq, held = _hold_out(prob, np.asarray(unc.K))
            t0 = time.perf_counter()
            unc_in = calibrate(io, iq, SUITE_SIZE, model)
            hp, _ = stable(io, iq, model, unc_in)
            hs, _ = stable(io, iq, model, unc_in, constraints=STABLE + ("barrel", "decreasing"))
            t_hold = time.perf_counter() - t0
            h_plain = _held_rms(hp, held) if hp is not None else float("inf")
            h_shape = _held_rms(hs, held) if hs is not None and hs.extras["stability"][
                "certified"] else float("inf")
            cams = {k: c.camera for k, (c, _t) in fits.items() if c is not None}
            proj = _corner_projections(cams, "plain")
            elig = [k for k in ("plain", "auto", "b", "d") if k in cand
                    and cand[k]["certified"] and cand[k]["rms_ratio"] <= RMS_BOUND]
            medoid = min(elig, key=lambda k: np.median([_dist(proj[k], proj[o])
                                                        for o in proj if o != k]))
            pick = {"plain": "plain", "auto": "auto",
                    "holdout": "auto" if kept and h_shape < h_plain else "plain",
                    "guard": "auto" if _dist(proj["auto"], proj["plain"]) <= GUARD_PX
                    else "plain",
                    "medoid": medoid}
            row[model] = {"candidates": cand, "pick": pick, "auto_kept": kept,
                          "holdout_rms": {"plain": h_plain, "shaped": h_shape},
                          "holdout_time_s": t_hold,
                          "rules": {r: {**cand[k], "from": k} for r, k in pick.items()}}
            print(f"  case {seed:2d} {model:10s} " + " ".join(
                f"{k} {v['corner_px']:.1f}px x{v['rms_ratio']:.4f}" for k, v in cand.items())
                + f" | held-out rms plain {h_plain:.3f} shaped {h_shape:.3f} | picks {pick}",
                flush=True)
        cases.append(row)
    summary = {}
    for model in MODELS:
        rows = [c[model] for c in cases]
        summary[model] = {"cases": len(rows), "unc_corner_px_median": float(np.median(
            [r["candidates"]["unc"]["corner_px"] for r in rows])), "unc_corner_px_max": float(
            np.max([r["candidates"]["unc"]["corner_px"] for r in rows]))}
        for rule in RULES:
            x = [r["rules"][rule] for r in rows]
            summary[model][rule] = {
                "corner_px_median": float(np.median([v["corner_px"] for v in x])),
                "corner_px_max": float(np.max([v["corner_px"] for v in x])),
                "rms_ratio_max": float(np.max([v["rms_ratio"] for v in x])),
                "rms_ratio_median": float(np.median([v["rms_ratio"] for v in x])),
                "lower_than_plain": sum(v["corner_px"] < r["rules"]["plain"]["corner_px"] - 1e-9
                                        for v, r in zip(x, rows, strict=True)),
                "higher_than_plain": sum(v["corner_px"] > r["rules"]["plain"]["corner_px"] + 1e-9
                                         for v, r in zip(x, rows, strict=True))}
    return {"cases": cases, "summary": summary}


def _print_rules(res: dict) -> None:
    sm = res["summary"]
    n = sm[MODELS[0]]["cases"]
    print(f"\n# selection rules, synthetic wide-angle suite ({n} cases)")
    print(f"{'model':10s} {'rule':14s} {'corner px med':>13s} {'corner px max':>13s} "
          f"{'RMS ratio max':>13s} {'lower/higher than plain':>24s}")
    for model in MODELS:
        s = sm[model]
        print(f"{model:10s} {'unconstrained':14s} {s['unc_corner_px_median']:13.1f} "
              f"{s['unc_corner_px_max']:13.1f}")
        for rule in RULES:
            x = s[rule]
            print(f"{model:10s} {rule:14s} {x['corner_px_median']:13.1f} "
                  f"{x['corner_px_max']:13.1f} {x['rms_ratio_max']:13.4f} "
                  f"{x['lower_than_plain']:>11d}/{x['higher_than_plain']:<12d}")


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
    ap.add_argument("--rules", action="store_true",
                    help="the selection rules (plain, auto, holdout, guard, medoid) instead")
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
    if args.rules:
        res = run_rules(n)
        _print_rules(res)
    else:
        res = run(n)
        _print(res)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"header": header, "barrel_set": args.barrel_set, **res}, fh, indent=2,
                      default=float)


if __name__ == "__main__":
    main()
