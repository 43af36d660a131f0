"""Benchmark of the certified-stable distortion pieces (host side: Clarabel, exact arithmetic).

Rows:
- warm start (Clarabel QP with PSD cones, residual lifted, our formulation) vs the same convex
  problem modelled in cvxpy (solved by Clarabel through cvxpy) and vs the Schur-complement
  epigraph form (``min τ`` s.t. ``[[I, Ak − c], [(Ak − c)ᵀ, τ]] ⪰ 0``: one (2N+1)² LMI block,
  the habilitation summary's formulation), 140 residuals, rational-r 3/3, convex constraints
  (``no_pole``, ``positive``, ``barrel``) on data from the slides' unstable ``L_l``;
- the full ``stable`` warm start (bilinear injectivity by sequential convex steps);
- ``diagnose`` (exact Sturm certificate) on OpenCV's rational fit.

Usage: ``python benchmarks/bench_stable.py [--json PATH] [--repeat N]``.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from numpy.polynomial import polynomial as npoly  # noqa: E402

import jaxcal  # noqa: E402,F401
from jaxcal.stability import (  # noqa: E402
    _clarabel,  # noqa: E402
    design_matrix,
    diagnose,
    radial_family,
    radial_polynomials,
    svec,
    warm_start,
)

SLIDES_L_L = [-0.218, -0.145, -0.048, -0.227, 0.191, -0.244]
CONVEX = ("no_pole", "positive", "barrel")


def _data(n_points: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    r = 1.4 * np.sqrt(rng.uniform(0, 1, n_points))
    phi = rng.uniform(0, 2 * np.pi, n_points)
    p = np.stack([r * np.cos(phi), r * np.sin(phi)], 1)
    f, g = radial_polynomials("rational-r", SLIDES_L_L)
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
            sp.csc_matrix((nx, nx)), q, Am, bm, cones, _clarabel.settings()
        )
        sol = solver.solve()
        k = np.asarray(sol.x[:nk])
        r = A @ k - c
        return 0.5 * float(r @ r), k, str(sol.status)

    return run


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write results to this file")
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--points", type=int, default=70, help="points (2 residuals each)")
    args = ap.parse_args()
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
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"header": header, "rows": rows}, fh, indent=2, default=float)


if __name__ == "__main__":
    main()
