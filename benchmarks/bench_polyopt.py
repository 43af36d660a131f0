"""Moment relaxations: build and solve time by size, symmetry, parametric re-solve vs rebuild.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_polyopt.py [--large] [--json PATH]

Tables:
1. random dense quartics (sextics for order 3) on the unit ball, by number of variables n and
   order δ: build (problem → sparse conic data), Clarabel solve, certificate; the peer is the
   same relaxation written in cvxpy and solved by Clarabel through cvxpy (small sizes only).
   ``--large`` adds the 14-variable order-2 case (3060 moments, 120×120 moment matrix: the
   robot-world AX = ZB size of docs/handeye.md; about a minute).
2. the hand-eye shapes (quartic even in each unit quaternion, ‖q‖ = 1): 4 variables (AX = XB
   reduced) and 8 variables (AX = ZB reduced), order 2, with and without sign symmetry.
3. parametric re-solve (jitted coefficient fill into the fixed pattern) against rebuilding
   from scratch, on the 4- and 8-variable hand-eye shapes; JIT compile time apart.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal import polyopt as po  # noqa: E402


def _random_problem(rng, n, deg):
    x = po.variables(n)
    monos = po.MomentRelaxation(po.make_problem(x[0] ** deg), deg // 2).moments
    monos = monos[monos.sum(axis=1) <= deg]
    f = po.Polynomial(monos, rng.normal(size=len(monos)), n)
    return dict(objective=f, inequalities=[1 - sum(v * v for v in x)])


def _cvxpy_time(problem, order):
    """Model and solve the same relaxation in cvxpy (peer); returns (seconds, bound)."""
    import cvxpy as cp

    t0 = time.perf_counter()
    prob = po.make_problem(**problem)
    relax = po.MomentRelaxation(prob, order, sign_symmetry=None)  # only for the moment list
    n = prob.nvars
    y = cp.Variable(len(relax.moments))
    cons = [y[0] == 1]

    def loc(g, t):
        v = relax.moments[: len(po.MomentRelaxation(po.make_problem(
            po.variables(n)[0] ** (2 * t)), t).basis)] if t > 0 else relax.moments[:1]
        rows = []
        for a in v:
            row = []
            for b in v:
                idx = relax.index((a + b)[None, :] + g.exponents)
                row.append(g.coefficients @ y[idx])
            rows.append(row)
        M = cp.bmat([[cp.reshape(e, (1, 1), order="F") for e in r] for r in rows])
        return 0.5 * (M + M.T) >> 0

    one = po.Polynomial.constant(1.0, n)
    cons.append(loc(one, order))
    for g in prob.inequalities:
        cons.append(loc(g, order - (g.degree + 1) // 2))
    obj = prob.objective.coefficients @ y[relax.index(prob.objective.exponents)]
    cp.Problem(cp.Minimize(obj), cons).solve(solver=cp.CLARABEL)
    return time.perf_counter() - t0, float(obj.value)


def table_sizes(large, peer):
    rng = np.random.default_rng(0)
    cases = [(2, 2), (2, 3), (3, 2), (3, 3), (4, 2), (4, 3), (6, 2), (8, 2)]
    if large:
        cases.append((14, 2))
    rows = []
    for n, order in cases:
        problem = _random_problem(rng, n, 2 * order)
        t0 = time.perf_counter()
        prob = po.make_problem(**problem)
        relax = po.MomentRelaxation(prob, order)
        relax.assemble(prob.coefficient_vector())
        build = time.perf_counter() - t0
        res = po.solve(**problem, order=order)
        row = dict(n=n, order=order, moments=relax.size.n_moments,
                   side=relax.size.moment_matrix_side, build_s=build, solve_s=res.solve_time,
                   certify_s=res.certify_time, status=res.status, bound=res.bound,
                   certified=res.certified)
        if peer and relax.size.moment_matrix_side <= 15:
            tp, bp = _cvxpy_time(problem, order)
            row.update(peer_s=tp, peer_bound=bp)
        rows.append(row)
        ours = build + res.solve_time
        peer_txt = (f"{row['peer_s']:9.3f} {row['peer_s'] / ours:7.1f}x"
                    if "peer_s" in row else f"{'-':>9} {'-':>8}")
        print(f"{n:3d} {order:3d} {row['moments']:6d} {row['side']:5d} {build:9.4f} "
              f"{res.solve_time:9.3f} {res.certify_time:9.3f} {peer_txt}  {res.status}",
              flush=True)
    return rows


_EYE8 = np.eye(8, dtype=np.int64)


def _handeye_build(nq):
    """Σ_k r_k² with r_k linear in q⊗q (nq = 1: 4 variables) or q⊗p (nq = 2: 8 variables)."""
    n = 4 * nq
    eye = np.eye(n, dtype=np.int64)
    if nq == 1:
        prods = np.array([eye[i] + eye[j] for i in range(4) for j in range(4)])
    else:
        prods = np.array([eye[i] + eye[4 + j] for i in range(4) for j in range(4)])
    quartic = (prods[:, None, :] + prods[None, :, :]).reshape(-1, n)

    def build(A):
        gram = A.T @ A
        x = po.variables(n)
        eqs = [sum(v * v for v in x[4 * k: 4 * k + 4]) - 1 for k in range(nq)]
        return dict(objective=po.Polynomial(quartic, gram.reshape(-1), n), equalities=eqs)

    return build


def table_handeye():
    rng = np.random.default_rng(1)
    rows = []
    for nq in (1, 2):
        build = _handeye_build(nq)
        A = rng.normal(size=(12, 16))
        for sym in (None, "auto"):
            res = po.solve(**build(A), order=2, sign_symmetry=sym)
            rows.append(dict(n=4 * nq, sign_symmetry=str(sym), blocks=res.size.psd_blocks,
                             unknowns=res.size.n_unknowns, build_s=res.build_time,
                             solve_s=res.solve_time, status=res.status, bound=res.bound,
                             bound_attained=res.bound_attained))
            print(f"{4 * nq:3d} {str(sym):>6} {str(res.size.psd_blocks):>18} "
                  f"{res.size.n_unknowns:6d} {res.build_time:9.4f} {res.solve_time:9.4f} "
                  f"{res.bound:12.6g} {res.status}", flush=True)
    return rows


def table_parametric(repeats=5):
    rng = np.random.default_rng(2)
    rows = []
    for nq in (1, 2):
        build = _handeye_build(nq)
        t0 = time.perf_counter()
        pp = po.ParametricProblem(build, rng.normal(size=(12, 16)), order=2)
        analysis = time.perf_counter() - t0
        t0 = time.perf_counter()
        pp.coefficients(rng.normal(size=(12, 16)))
        compile_s = time.perf_counter() - t0
        fill, param, rebuild, diffs, setup_p, setup_r = [], [], [], [], [], []
        for _ in range(repeats):
            A = rng.normal(size=(12, 16))
            t0 = time.perf_counter()
            pp.coefficients(A)
            fill.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            r1 = pp.solve(A)
            param.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            r2 = po.solve(**build(A), order=2)
            rebuild.append(time.perf_counter() - t0)
            diffs.append(abs(r1.bound - r2.bound))
            # the certificate work is the same on both paths: report it apart
            param[-1] -= r1.certify_time
            rebuild[-1] -= r2.certify_time
            setup_p.append(param[-1] - r1.solve_time)
            setup_r.append(rebuild[-1] - r2.solve_time)
        row = dict(n=4 * nq, analysis_s=analysis, compile_s=compile_s,
                   fill_s=float(np.median(fill)), parametric_s=float(np.median(param)),
                   rebuild_s=float(np.median(rebuild)), max_bound_diff=float(max(diffs)),
                   setup_parametric_s=float(np.median(setup_p)),
                   setup_rebuild_s=float(np.median(setup_r)))
        row["speedup"] = row["rebuild_s"] / row["parametric_s"]
        row["setup_speedup"] = row["setup_rebuild_s"] / row["setup_parametric_s"]
        rows.append(row)
        print(f"{4 * nq:3d} {analysis:9.3f} {compile_s:9.3f} {row['fill_s'] * 1e3:9.3f} "
              f"{row['parametric_s'] * 1e3:11.3f} {row['rebuild_s'] * 1e3:10.3f} "
              f"{row['speedup']:7.2f}x {row['setup_parametric_s'] * 1e3:9.3f} "
              f"{row['setup_rebuild_s'] * 1e3:10.3f} {row['setup_speedup']:7.2f}x "
              f"{row['max_bound_diff']:9.1e}", flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--large", action="store_true", help="add the 14-variable order-2 case")
    ap.add_argument("--no-peer", action="store_true", help="skip the cvxpy peer")
    ap.add_argument("--json", help="write results to this JSON file")
    args = ap.parse_args(argv)
    import clarabel

    header = dict(machine=platform.platform(), cpu_count=os.cpu_count(),
                  python=sys.version.split()[0], jax=jax.__version__,
                  clarabel=clarabel.__version__, jaxcal=jaxcal.__version__, dtype="float64")
    print("# " + ", ".join(f"{k}={v}" for k, v in header.items()))
    print("\n## random quartic/sextic on the unit ball (peer: same relaxation in cvxpy+Clarabel)")
    print("  n   δ  moms  side   build_s   solve_s  certify_s    peer_s   peer/ours  status")
    sizes = table_sizes(args.large, not args.no_peer)
    print("\n## hand-eye shapes, order 2: sign symmetry off vs auto")
    print("  n    sym             blocks  unkn   build_s   solve_s        bound status")
    handeye = table_handeye()
    print("\n## parametric re-solve vs rebuild (median ms, certificate excluded; setup = all "
          "but Clarabel's solve)")
    print("  n analysis_s compile_s   fill_ms  param_ms  rebuild_ms  speedup  setup_par "
          "setup_rebld  speedup  |Δbound|")
    param = table_parametric()
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(header=header, sizes=sizes, handeye=handeye, parametric=param), fh,
                      indent=2, default=str)


if __name__ == "__main__":
    main()
