"""Benchmark of the certified-stable distortion pieces (host side: Clarabel, exact arithmetic).

Rows:
- warm start (Clarabel QP with PSD cones, residual lifted, our formulation) vs the same convex
  problem modelled in cvxpy (solved by Clarabel through cvxpy) and vs the Schur-complement
  epigraph form (``min τ`` s.t. ``[[I, Ak − c], [(Ak − c)ᵀ, τ]] ⪰ 0``: one (2N+1)² LMI block,
  the formulation of Pajdla, "Global Optimization in Camera and Robot Calibration", habilitation
  lecture summary, CTU Prague), 140 residuals, rational-r 3/3, convex constraints (``no_pole``,
  ``positive``, ``barrel``) on data from the unstable ``L_l`` of Heller, Henrion & Pajdla 2014,
  "Stable radial distortion calibration by polynomial matrix inequalities programming",
  ACCV/arXiv:1409.5753 (docs/stability.md, "Checked against");
- the full ``stable`` warm start (bilinear injectivity by sequential convex steps);
- ``diagnose`` (exact Sturm certificate) on OpenCV's rational fit;
- the stable pipeline (``jaxcal.stability.pipeline.calibrate_stable``): the seeded synthetic
  wide-angle suite (equidistant lens, 120–145° diagonal, board in the central half of the
  image, 0.3 px noise, 640×480, 13 views of a 9×6 board) fitted with ``rational-r`` and
  ``opencv8``, unconstrained vs ``stable`` vs ``stable + barrel + decreasing``, and OpenCV's
  rational fit (``cv2.calibrateCamera``, ``CALIB_RATIONAL_MODEL``) diagnosed by ``diagnose``:
  how often the unconstrained fits fail on the image, RMS ratios, the error against the true
  camera at the image corners, and the time of the unconstrained fit, the warm start and the
  constrained refinement; then the real image sets.

Usage: ``python benchmarks/bench_stable.py [--json PATH] [--repeat N] [--suite N]``
(``--suite 0`` skips the pipeline part).
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from numpy.polynomial import polynomial as npoly  # noqa: E402

import jaxcal  # noqa: E402,F401
from jaxcal import _conic  # noqa: E402
from jaxcal.stability import (  # noqa: E402
    design_matrix,
    diagnose,
    radial_family,
    radial_polynomials,
    svec,
    warm_start,
)

# The unstable rational L_l of Heller, Henrion & Pajdla 2014 (docs/stability.md).
HHP2014_L_L = [-0.218, -0.145, -0.048, -0.227, 0.191, -0.244]
CONVEX = ("no_pole", "positive", "barrel")


def _data(n_points: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    r = 1.4 * np.sqrt(rng.uniform(0, 1, n_points))
    phi = rng.uniform(0, 2 * np.pi, n_points)
    p = np.stack([r * np.cos(phi), r * np.sin(phi)], 1)
    f, g = radial_polynomials("rational-r", HHP2014_L_L)
    u = p * (npoly.polyval(r, f) / npoly.polyval(r, g))[:, None]
    return p, u + 1e-4 * rng.normal(size=u.shape)


def _time(fn, repeat):
    t0 = time.perf_counter()
    out = fn()  # first call apart (imports, caches)
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, first, statistics.median(times)


def _cvxpy_model(A, c, r_max):
    import cvxpy as cp

    k = cp.Variable(6)
    cons = []

    def nonneg_on(coeffs, deg):
        # ML for degree deg on [0, r_max], plain (no forced-root division)
        half = deg // 2
        terms = [0] * (deg + 1)
        if deg % 2:
            S = cp.Variable((half + 1, half + 1), PSD=True)
            T = cp.Variable((half + 1, half + 1), PSD=True)
            for i in range(half + 1):
                for j in range(half + 1):
                    terms[i + j + 1] += S[i, j] - T[i, j]
                    terms[i + j] += r_max * T[i, j]
        else:
            S = cp.Variable((half + 1, half + 1), PSD=True)
            T = cp.Variable((half, half), PSD=True)
            for i in range(half + 1):
                for j in range(half + 1):
                    terms[i + j] += S[i, j]
            for i in range(half):
                for j in range(half):
                    terms[i + j + 1] += r_max * T[i, j]
                    terms[i + j + 2] -= T[i, j]
        return [coeffs[i] == terms[i] for i in range(deg + 1)]

    f = [1.0, k[0], k[1], k[2]]
    g = [1.0, k[3], k[4], k[5]]
    cons += nonneg_on(g, 3) + nonneg_on(f, 3) + nonneg_on([g[i] - f[i] for i in range(4)], 3)
    scale = 1.0 / float(np.sum((A @ np.linalg.lstsq(A, c, rcond=None)[0] - c) ** 2))
    prob = cp.Problem(cp.Minimize(0.5 * scale * cp.sum_squares(A @ k - c)), cons)

    def run():
        prob.solve(solver="CLARABEL")
        return prob.value / scale, prob.solver_stats.solve_time

    return run


def _schur_epigraph(A, c, r_max):
    """min τ s.t. [[I, Ak − c], [(Ak − c)ᵀ, τ]] ⪰ 0 plus the same Gram constraints, by
    Clarabel directly: variables (k, τ, grams)."""
    from jaxcal.stability.system import build_system

    fam = radial_family("rational-r")
    sysm = build_system(fam, CONVEX, r_max, margin=1e-6)
    nres = A.shape[0]
    side = nres + 1
    nk = 6
    nx = nk + 1 + sysm.n_gram
    rows, rhs, psd = [], [], []
    off = nk + 1
    for blk in sysm.blocks:
        R = np.zeros((blk.degree + 1, nx))
        R[:, :nk] = blk.E
        R[:, off : off + blk.ml.n_gram] = -blk.ml.matrix
        r = -blk.e.copy()
        r[0] += sysm.margin
        rows.append(R)
        rhs.append(r)
        psd.append((off, blk.ml.sizes[0]))
        if blk.ml.sizes[1]:
            psd.append((off + blk.ml.sizes[0] * (blk.ml.sizes[0] + 1) // 2, blk.ml.sizes[1]))
        off += blk.ml.n_gram
    # LMI block: svec(M(k, τ)) = b − G x ∈ PSD; M = [[I, Ak−c],[·, τ]]
    ln = side * (side + 1) // 2
    G = np.zeros((ln, nx))
    base = np.zeros((side, side))
    base[:nres, :nres] = np.eye(nres)
    base[:nres, nres] = -c
    base[nres, :nres] = -c
    b_lmi = svec(base)
    for j in range(nk):
        E = np.zeros((side, side))
        E[:nres, nres] = A[:, j]
        E[nres, :nres] = A[:, j]
        G[:, j] = -svec(E)
    E = np.zeros((side, side))
    E[nres, nres] = 1.0
    G[:, nk] = -svec(E)
    import clarabel
    import scipy.sparse as sp

    Aeq = np.concatenate(rows)
    blocks = [sp.csc_matrix(Aeq)]
    bs = [np.concatenate(rhs)]
    cones = [clarabel.ZeroConeT(Aeq.shape[0])]
    for start, s in psd:
        lnb = s * (s + 1) // 2
        sel = sp.csc_matrix(
            (-np.ones(lnb), (np.arange(lnb), np.arange(start, start + lnb))), shape=(lnb, nx)
        )
        blocks.append(sel)
        bs.append(np.zeros(lnb))
        cones.append(clarabel.NonnegativeConeT(1) if s == 1 else clarabel.PSDTriangleConeT(s))
    blocks.append(sp.csc_matrix(G))
    bs.append(b_lmi)
    cones.append(clarabel.PSDTriangleConeT(side))
    Am = sp.vstack(blocks, format="csc")
    bm = np.concatenate(bs)
    q = np.zeros(nx)
    q[nk] = 1.0

    def run():
        solver = clarabel.DefaultSolver(
            sp.csc_matrix((nx, nx)), q, Am, bm, cones, _conic.settings()
        )
        sol = solver.solve()
        k = np.asarray(sol.x[:nk])
        r = A @ k - c
        return 0.5 * float(r @ r), k, str(sol.status)

    return run


SUITE_SIZE = (640, 480)
BARREL = ("stable", "barrel", "decreasing")


def _suite_case(seed: int):
    """(true camera, problem, fov) of suite case ``seed`` (as tests/test_stability_suite.py)."""
    import math

    from jaxcal.calib.synthetic import synthetic_problem
    from jaxcal.models import make_camera, model_from_name

    rng = np.random.default_rng(seed)
    fov = math.radians(rng.uniform(120.0, 145.0))
    w, h = SUITE_SIZE
    f = math.hypot(w, h) / 2 / (fov / 2)
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    cam = make_camera(model_from_name("fisheye"), K, np.zeros(4))
    prob = synthetic_problem(cam, SUITE_SIZE, n_views=13, region=0.5, noise_px=0.3, seed=seed,
                             board=(9, 6))
    return cam, prob, fov


def _corner_error(true_cam, fit_cam, size) -> float:
    import jax.numpy as jnp

    from jaxcal.models import project, unproject
    from jaxcal.stability import image_corners

    q = jnp.asarray(image_corners(size))
    rays, _ = unproject(true_cam, q)
    e = np.linalg.norm(np.asarray(project(fit_cam, rays)) - np.asarray(q), axis=-1)
    return float(np.max(np.where(np.isfinite(e), e, np.inf)))


def _image_certified(model, coeffs, K, size) -> bool:
    """The unconstrained fit's verdict on the image: corners reachable and ``stable`` holds."""
    from jaxcal.stability import radius_from_image

    rad = radius_from_image(model, coeffs, K, size)
    return bool(rad.reached and diagnose(model, coeffs, rad.r_max).stable)


def _opencv_rational(prob):
    import cv2

    from jaxcal.models import OpenCV, make_camera

    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, np.finfo(float).eps)
    t0 = time.perf_counter()
    rms, K, dist, _, _ = cv2.calibrateCamera(
        [o.astype(np.float32) for o in prob.object_points],
        [q.astype(np.float32).reshape(-1, 1, 2) for q in prob.image_points],
        SUITE_SIZE, None, None, flags=cv2.CALIB_RATIONAL_MODEL, criteria=crit)
    t = time.perf_counter() - t0
    dist = np.asarray(dist, float).ravel()[:8]
    return rms, make_camera(OpenCV(8), np.asarray(K), dist), t


LEGACY = "legacy"  # the refinement before the Newton inner solve, for comparison


def _use_barrier(barrier: str | None) -> None:
    """Make the pipeline's refinements use ``barrier`` (``jaxcal.stability.refine.BARRIERS``),
    or, with ``legacy``, the earlier method: the LM on the inverse barrier's residuals with its
    schedule (``mu0=1e-2``, ``mu_decay=0.3``, 200 inner LM iterations)."""
    if barrier is None:
        return
    from jaxcal.calib import lm
    from jaxcal.stability import pipeline, refine

    def refine_stable(*args, **kwargs):
        if barrier == LEGACY:
            kwargs.update(barrier="inverse", al_options=refine.ALOptions(mu0=1e-2, mu_decay=0.3),
                          lm_options=lm.LMOptions(max_iter=200))
        else:
            kwargs["barrier"] = barrier
        return refine.refine_stable(*args, **kwargs)

    pipeline.refine_stable = refine_stable


BEFORE = "before"  # the settings before the issue-17 speed work
PREVIOUS = "previous"  # the settings after its second profile, before the third
THIRD = "third"  # the settings after its third profile, before the fourth
# per schedule: the warm start's bilinear budget (steps, relative decrease), the refinement's
# first penalty, inner solve (steps, ftol), outer loop (mu_decay, mu_min, grow), the first
# barrier weight (mu0, default the library's), whether an enlargement round may be skipped when
# the RMS is already within ENLARGE_RMS_RATIO (the pipeline's other savings, repeated work
# removed, are not undone; the third profile's retry of a failed refinement with a slower
# schedule, pipeline.RETRY_OPTIONS, was removed: no suite case nor real set needed it)
SCHEDULES = {
    BEFORE: dict(warm=(20, 1e-6), rho_scale=1.0, inner=(50, 1e-10), outer=(0.1, 1e-12, 10.0),
                 enlarge_early_stop=False),
    PREVIOUS: dict(warm=(3, 1e-3), rho_scale=1e-4, inner=(20, 1e-10),
                   outer=(0.03, 1e-12, 10.0), enlarge_early_stop=False),
    THIRD: dict(warm=(3, 1e-3), rho_scale=1e-4, inner=(10, 1e-6), outer=(1e-3, 1e-10, 100.0),
                mu0=1e-2, enlarge_early_stop=True),
}


def _with_schedule(schedule: str | None, fn):
    """Run ``fn()`` with the pipeline's current settings (None) or with those of
    :data:`SCHEDULES` (``before``: before the issue-17 speed work; ``previous``: after its
    second profile; ``third``: after its third), restored afterwards."""
    if schedule is None:
        return fn()
    from jaxcal.stability import pipeline

    cfg = SCHEDULES[schedule]
    saved = (pipeline.WARM_BILINEAR_STEPS, pipeline.WARM_REL_TOL, pipeline.refine_stable,
             pipeline.ENLARGE_RMS_RATIO)

    def refine_schedule(*args, **kwargs):
        decay, mu_min, grow = cfg["outer"]
        al = kwargs["al_options"]._replace(mu_decay=decay, mu_min=mu_min, grow=grow)
        kwargs.update(rho_scale=cfg["rho_scale"],
                      lm_options=kwargs["lm_options"]._replace(max_iter=cfg["inner"][0],
                                                               ftol=cfg["inner"][1]),
                      al_options=al._replace(mu0=cfg.get("mu0", al.mu0)))
        return saved[2](*args, **kwargs)

    pipeline.WARM_BILINEAR_STEPS, pipeline.WARM_REL_TOL = cfg["warm"]
    pipeline.refine_stable = refine_schedule
    if not cfg["enlarge_early_stop"]:
        pipeline.ENLARGE_RMS_RATIO = 0.0
    try:
        return fn()
    finally:
        (pipeline.WARM_BILINEAR_STEPS, pipeline.WARM_REL_TOL, pipeline.refine_stable,
         pipeline.ENLARGE_RMS_RATIO) = saved


def _suite(n_cases: int, quick: bool = False, compare: str | None = None) -> dict:
    from jaxcal.calib import calibrate
    from jaxcal.stability.pipeline import calibrate_stable

    try:
        import cv2  # noqa: F401

        have_cv2 = True
    except ImportError:
        have_cv2 = False
    cases = []
    for seed in range(n_cases):
        true_cam, prob, fov = _suite_case(seed)
        row = {"seed": seed, "fov_deg": float(np.degrees(fov))}
        for model in ("rational-r", "opencv8"):
            t0 = time.perf_counter()
            unc = calibrate(prob.object_points, prob.image_points, SUITE_SIZE, model)
            t_unc = time.perf_counter() - t0
            m = {"unc_rms": unc.rms_px, "unc_time_s": t_unc,
                 "unc_certified": _image_certified(model, unc.dist_coeffs, unc.K, SUITE_SIZE),
                 "unc_corner_px": _corner_error(true_cam, unc.camera, SUITE_SIZE)}
            labels = [("stable", None, None), ("barrel", BARREL, None)][: 1 if quick else 2]
            if compare:
                labels.append(("stable_before", None, compare))
            for label, cons, schedule in labels:
                t0 = time.perf_counter()
                cal = _with_schedule(schedule, functools.partial(
                    calibrate_stable, prob.object_points, prob.image_points, SUITE_SIZE, model,
                    constraints=cons))
                st = cal.extras["stability"]
                m[label] = {
                    "rms": cal.rms_px,
                    "rms_ratio": cal.rms_px / st["unconstrained_rms_px"],
                    "certified": bool(st["certified"] and st["covers_image"]),
                    "method": st["method"],
                    "corner_px": _corner_error(true_cam, cal.camera, SUITE_SIZE),
                    "time_s": time.perf_counter() - t0,
                    "warm_start_s": st["time_s"]["warm_start"],
                    "refinement_s": st["time_s"]["refinement"],
                    "rounds": len((st.get("refinement") or {}).get("rounds", [])),
                }
            row[model] = m
        if have_cv2:
            rms, cam, t = _opencv_rational(prob)
            row["opencv_rational"] = {
                "rms": float(rms), "time_s": t,
                "certified": _image_certified("opencv8", np.asarray(cam.coeffs), np.asarray(cam.K),
                                              SUITE_SIZE),
                "corner_px": _corner_error(true_cam, cam, SUITE_SIZE)}
        cases.append(row)
        print(f"  case {seed}: done", flush=True)
    return {"cases": cases, "summary": _summarise(cases, quick)}


def _labels(row: dict) -> list[str]:
    return [lb for lb in ("stable", "barrel", "stable_before") if lb in row]


def _summarise(cases, quick: bool = False) -> dict:
    out = {}
    n = len(cases)
    for model in ("rational-r", "opencv8"):
        rows = [c[model] for c in cases]
        later = rows[1:] or rows  # the first case carries the compilations
        s = {
            "unconstrained_not_certified": sum(not r["unc_certified"] for r in rows),
            "cases": n,
            "unc_corner_px_median": float(np.median([r["unc_corner_px"] for r in rows])),
            "unc_time_s_median": float(np.median([r["unc_time_s"] for r in later])),
        }
        for label in _labels(rows[0]):
            rr = [r[label] for r in rows]
            repaired = [x for x in rr if not x["method"].startswith("unconstrained")]
            s[label] = {
                "certified": sum(x["certified"] for x in rr),
                "rms_ratio_max": float(max(x["rms_ratio"] for x in rr)),
                "rms_ratio_median_repaired": float(np.median([x["rms_ratio"] for x in repaired]))
                if repaired else 1.0,
                "corner_px_median": float(np.median([x["corner_px"] for x in rr])),
                "warm_start_s_median_repaired": float(np.median(
                    [x["warm_start_s"] for x in repaired[1:] or repaired])) if repaired else 0.0,
                "refinement_s_median_repaired": float(np.median(
                    [x["refinement_s"] for x in repaired[1:] or repaired])) if repaired else 0.0,
                "repaired": len(repaired),
                # the whole calibrate_stable call against the unconstrained fit of the same case
                "time_s_median": float(np.median([x["time_s"] for x in rr[1:] or rr])),
                "time_ratio_median": float(np.median([
                    x["time_s"] / r["unc_time_s"]
                    for x, r in zip(rr[1:] or rr, later, strict=True)])),
                "time_s_median_repaired": float(np.median(
                    [x["time_s"] for x in repaired[1:] or repaired])) if repaired else 0.0,
            }
        out[model] = s
    if "opencv_rational" in cases[0]:
        rr = [c["opencv_rational"] for c in cases]
        out["opencv_rational"] = {
            "not_certified": sum(not r["certified"] for r in rr), "cases": n,
            "corner_px_median": float(np.median([r["corner_px"] for r in rr])),
            "time_s_median": float(np.median([r["time_s"] for r in rr])),
        }
    return out


def _real_sets(compare: str | None = None, repeat: int = 2, only: str | None = None
               ) -> list[dict]:
    here = os.path.dirname(os.path.abspath(__file__))
    sets = [os.path.join(here, "..", "data", "opencv_left_chessboard"),
            os.path.join(here, "..", "..", "shared", "data", "handeye_kuka_1"),
            os.path.join(here, "..", "..", "shared", "data", "fisheye_gmsl_mono")]
    rows = []
    for path in sets:
        if not os.path.exists(os.path.join(path, "corners.json")) or (
                only is not None and only not in path):
            continue
        d = json.load(open(os.path.join(path, "corners.json")))
        O = [np.array(v["object_points"], float) for v in d["images"]]
        Q = [np.array(v["image_points"], float) for v in d["images"]]
        size = tuple(d["image_size"])
        for model in ("rational-r", "opencv8", "fisheye"):
            if model == "fisheye" and "fisheye" not in path:
                continue
            for schedule in (None, compare) if compare else (None,):
                rows.append(_real_row(os.path.basename(path), O, Q, size, model, schedule,
                                      repeat))
                print(f"  {rows[-1]}", flush=True)
    return rows


def _real_row(name, O, Q, size, model, schedule, repeat: int) -> dict:
    """One real set and model: the unconstrained fit and ``calibrate_stable`` called
    ``repeat`` times each; the last call's times (compiled programs warm) and the first's."""
    from jaxcal.calib import calibrate
    from jaxcal.stability.pipeline import calibrate_stable, model_label

    first = None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        calibrate(O, Q, size, model)
        t_unc = time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            cal = _with_schedule(schedule, lambda: calibrate_stable(O, Q, size, model))
        except jaxcal.InputError as exc:
            return {"set": name, "model": model, "error": str(exc)}
        t_call = time.perf_counter() - t0
        first = t_call if first is None else first
    st = cal.extras["stability"]
    return {"set": name, "model": model, "schedule": schedule or "current",
            "rms": cal.rms_px, "unc_rms": st["unconstrained_rms_px"],
            "rms_ratio": cal.rms_px / st["unconstrained_rms_px"],
            "certified": bool(st["certified"] and st["covers_image"]),
            "method": st["method"], "fitted": model_label(cal.model), "r_max": st["r_max"],
            "time_s": t_call, "time_s_first": first, "unc_time_s": t_unc,
            "time_split_s": st.get("time_s")}


_METHOD_LETTER = {"unconstrained already stable": "u", "warm start + AL refinement": "r",
                  "warm start only": "w"}


def _print_suite(res: dict) -> None:
    sm = res["summary"]
    print(f"\n# stable pipeline, synthetic wide-angle suite ({sm['rational-r']['cases']} cases)")
    print(f"{'fit':34s} {'not cert.':>9s} {'cert.':>6s} {'RMS ratio max':>13s} "
          f"{'RMS ratio med*':>14s} {'corner px med':>13s} {'ws s*':>6s} {'refine s*':>9s} "
          f"{'call s':>7s} {'call/unc':>8s} {'call s*':>7s}")
    for model in ("rational-r", "opencv8"):
        s = sm[model]
        print(f"{model + ' unconstrained (jaxcal)':34s} {s['unconstrained_not_certified']:>9d} "
              f"{'':>6s} {'':>13s} {'':>14s} {s['unc_corner_px_median']:13.1f}  "
              f"(fit {s['unc_time_s_median']:.2f} s)")
        for label in [lb for lb in ("stable", "barrel", "stable_before") if lb in s]:
            x = s[label]
            name = f"{model} " + {"stable": "stable", "barrel": "stable+barrel+decreasing",
                                  "stable_before": "stable (before)"}[label]
            print(f"{name:34s} {'':>9s} {x['certified']:>6d} {x['rms_ratio_max']:13.4f} "
                  f"{x['rms_ratio_median_repaired']:14.4f} {x['corner_px_median']:13.1f} "
                  f"{x['warm_start_s_median_repaired']:6.2f} "
                  f"{x['refinement_s_median_repaired']:9.2f} {x['time_s_median']:7.2f} "
                  f"{x['time_ratio_median']:8.1f} {x['time_s_median_repaired']:7.2f}")
    if "opencv_rational" in sm:
        s = sm["opencv_rational"]
        print(f"{'OpenCV calibrateCamera rational':34s} {s['not_certified']:>9d} {'':>6s} "
              f"{'':>13s} {'':>14s} {s['corner_px_median']:13.1f}  "
              f"(fit {s['time_s_median']:.2f} s)")
    print("(* over the cases the pipeline had to repair, compile-carrying first case excluded "
          "from times; corner px: largest distance over the 4 image corners between the corner "
          "and its true ray projected by the fit; call s: median wall time of the whole "
          "calibrate_stable call over all cases, call/unc: median of its ratio to the "
          "unconstrained fit of the same case)")
    print("\n# per case: unconstrained fit ms; stable call ms and its ratio to the fit "
          "(method: u = certified as it is, r = repaired, w = warm start only)")
    for model in ("rational-r", "opencv8"):
        labels = _labels(res["cases"][0][model])
        print(f"{model:10s} {'case':>4s} {'unc ms':>7s} " + " ".join(
            f"{lb + ' ms':>17s} {'ratio':>6s} {'RMS×':>7s} {'m':>1s}" for lb in labels))
        for c in res["cases"]:
            m = c[model]
            print(f"{'':10s} {c['seed']:4d} {1e3 * m['unc_time_s']:7.0f} " + " ".join(
                f"{1e3 * m[lb]['time_s']:17.0f} {m[lb]['time_s'] / m['unc_time_s']:6.1f} "
                f"{m[lb]['rms_ratio']:7.4f} {_METHOD_LETTER[m[lb]['method']]:>1s}"
                for lb in labels))
        print(f"{'':10s} {'med*':>4s} {'':>7s} " + " ".join(
            f"{1e3 * sm[model][lb]['time_s_median']:17.0f} "
            f"{sm[model][lb]['time_ratio_median']:6.1f} {'':>7s} {'':>1s}" for lb in labels))
    print("(med*: medians over the cases after the first, which carries the compilations)")


def _batch(n_items: int, model: str = "rational-r") -> dict:
    """``jaxcal batch --stable``'s work on ``n_items`` synthetic wide-angle cameras (suite
    seeds 1000…): the plain batch fit (:func:`jaxcal.calibrate_batch`) and ``calibrate_stable``
    on every item (what ``--stable`` runs), timed after one warm-up item; certified/s."""
    from jaxcal.batch import calibrate_batch
    from jaxcal.stability.pipeline import calibrate_stable

    probs = [_suite_case(1000 + i)[1] for i in range(n_items)]
    items = [(p.object_points, p.image_points, SUITE_SIZE) for p in probs]
    calibrate_batch(items[:2], model)  # compile the plain fit
    calibrate_stable(probs[0].object_points, probs[0].image_points, SUITE_SIZE, model)
    t0 = time.perf_counter()
    calibrate_batch(items, model)
    t_plain = time.perf_counter() - t0
    t0 = time.perf_counter()
    certified, failed, repaired = 0, 0, 0
    for p in probs:
        try:
            cal = calibrate_stable(p.object_points, p.image_points, SUITE_SIZE, model)
        except jaxcal.InputError:
            failed += 1
            continue
        st = cal.extras["stability"]
        certified += bool(st["certified"])
        repaired += not st["method"].startswith("unconstrained")
    t_stable = time.perf_counter() - t0
    return {"items": n_items, "model": model, "plain_s": t_plain,
            "plain_per_s": n_items / t_plain, "stable_s": t_stable,
            "certified": certified, "repaired": repaired, "refused": failed,
            "certified_per_s": certified / t_stable}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write results to this file")
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--points", type=int, default=70, help="points (2 residuals each)")
    ap.add_argument("--suite", type=int, default=20, help="synthetic suite cases (0: skip)")
    ap.add_argument("--quick", action="store_true",
                    help="suite: the stable constraint set only, no real sets, no warm-start rows")
    ap.add_argument("--compare", nargs="?", const=PREVIOUS, default=None,
                    choices=sorted(SCHEDULES),
                    help="also run every stable fit with earlier settings (same process: "
                    "before/after from the same run): 'previous' (default; after the second "
                    "issue-17 profile), 'third' (after the third) or 'before' (before the "
                    "issue-17 speed work)")
    ap.add_argument("--real", action="store_true", help="the real sets even with --quick")
    ap.add_argument("--sets", default=None, help="only the real sets whose path contains this")
    ap.add_argument("--batch", type=int, default=0,
                    help="batch throughput on this many synthetic cameras (0: skip)")
    ap.add_argument("--barrier", default=None,
                    help="refinement barrier (jaxcal.stability.refine.BARRIERS, or 'legacy': the "
                    "earlier LM method and schedule; default: the library's)")
    args = ap.parse_args()
    _use_barrier(args.barrier)
    import clarabel
    import jax

    p, u = _data(args.points)
    r_max = 3.0
    fam = radial_family("rational-r")
    A, c = design_matrix(fam, p, u)
    rows = []

    ws, first, t_ours = _time(lambda: warm_start("rational-r", p, u, r_max, CONVEX), args.repeat)
    try:
        run_cvx = _cvxpy_model(A, c, r_max)
        (v_cvx, solve_cvx), _, t_cvx = _time(run_cvx, max(3, args.repeat // 4))
    except ImportError:
        v_cvx, t_cvx, solve_cvx = float("nan"), float("nan"), float("nan")
    run_schur = _schur_epigraph(A, c, r_max)
    (v_schur, _, st_schur), _, t_schur = _time(run_schur, 3)
    rows.append(
        dict(
            task=f"warm start, convex constraints, {A.shape[0]} residuals",
            ours_s=t_ours,
            ours_clarabel_s=ws.solve_time_s,
            peer="cvxpy+Clarabel",
            peer_s=t_cvx,
            ratio=t_cvx / t_ours,
            peer_clarabel_s=solve_cvx,
            objective_ours=ws.objective,
            objective_peer=v_cvx,
            certified=ws.certified,
        )
    )
    rows.append(
        dict(
            task="  same, Schur-complement epigraph LMI (Clarabel)",
            ours_s=t_ours,
            peer=f"one {A.shape[0] + 1}² LMI block",
            peer_s=t_schur,
            ratio=t_schur / t_ours,
            objective_ours=ws.objective,
            objective_peer=v_schur,
            peer_status=st_schur,
        )
    )
    ws2, _, t_stable = _time(
        lambda: warm_start("rational-r", p, u, r_max), max(3, args.repeat // 4)
    )
    rows.append(
        dict(
            task="warm start, 'stable' (injective: sequential convex)",
            ours_s=t_stable,
            ours_clarabel_s=ws2.solve_time_s,
            bilinear_steps=ws2.bilinear_steps,
            objective_ours=ws2.objective,
            unconstrained=ws2.unconstrained_objective,
            certified=ws2.certified,
        )
    )
    ref_path = os.path.join(
        os.path.dirname(__file__),
        "..",
        "..",
        "shared",
        "data",
        "opencv_left_chessboard",
        "opencv_reference.json",
    )
    if os.path.exists(ref_path):
        cal = json.load(open(ref_path))["calibrations"]["pinhole_rational"]
        d, _, t_diag = _time(lambda: diagnose("opencv8", cal["dist"], 0.99383), args.repeat)
        rows.append(
            dict(
                task="diagnose opencv8 (exact Sturm), OpenCV rational fit",
                ours_s=t_diag,
                certified=d.stable,
            )
        )

    header = (
        f"# bench_stable  python {platform.python_version()}  jax {jax.__version__}  "
        f"clarabel {clarabel.__version__}  numpy {np.__version__}  float64  "
        f"{platform.machine()}  OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}"
    )
    print(header)
    print(f"{'task':58s} {'ours ms':>9s} {'peer ms':>9s} {'peer/ours':>9s}  notes")
    for r in rows:
        peer = r.get("peer_s", float("nan"))
        notes = {k: v for k, v in r.items() if k not in ("task", "ours_s", "peer_s", "ratio")}
        print(
            f"{r['task']:58s} {1e3 * r['ours_s']:9.2f} {1e3 * peer:9.2f} "
            f"{r.get('ratio', float('nan')):9.1f}  "
            + ", ".join(
                f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in notes.items()
            )
        )
    print(f"(first call of the convex warm start: {1e3 * first:.2f} ms; all times median wall)")
    out = {"header": header, "rows": rows, "barrier": args.barrier or "default"}
    if args.suite > 0:
        print(f"\nstable pipeline: {args.suite} synthetic cases"
              f"{'' if args.quick else ' and the real sets'} ...")
        out["suite"] = _suite(args.suite, args.quick, args.compare)
        out["real_sets"] = [] if args.quick and not args.real else _real_sets(args.compare,
                                                                          only=args.sets)
        _print_suite(out["suite"])
        if out["real_sets"]:
            print("\n# real sets")
        for r in out["real_sets"]:
            if "error" in r:
                print(f"{r['set']:24s} {r['model']:12s} refused: {r['error'][:110]}...")
            else:
                print(f"{r['set']:24s} {r['model']:12s} {r['schedule']:8s} RMS {r['rms']:.4f} "
                      f"(unconstrained {r['unc_rms']:.4f}, ratio {r['rms_ratio']:.4f}) certified "
                      f"{r['certified']} {r['method']} ({r['fitted']}), {r['time_s']:.2f} s "
                      f"(first call {r['time_s_first']:.2f} s; unconstrained fit "
                      f"{r['unc_time_s']:.3f} s)")
    if args.batch > 0:
        b = _batch(args.batch)
        out["batch"] = b
        print(f"\n# batch --stable work, {b['items']} synthetic wide-angle cameras, {b['model']}")
        print(f"plain batch fit {b['plain_s']:.2f} s ({b['plain_per_s']:.1f}/s); stable "
              f"{b['stable_s']:.2f} s: {b['certified']} certified ({b['repaired']} repaired, "
              f"{b['refused']} refused), {b['certified_per_s']:.2f} certified/s; stable/plain "
              f"time {b['stable_s'] / b['plain_s']:.1f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2, default=float)


if __name__ == "__main__":
    main()
