"""Sparse moment relaxations (jaxcal.polyopt.sparsity) against the dense one and against cvxpy.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_polyopt_sparse.py \
        [--dense-hemisphere] [--no-cvxpy] [--sizes 20 30] [--skip-axzb] [--skip-literature]
        [--json PATH]

Tables:
1. The 14-variable robot-world program A'X = ZB' (docs/polyopt.md, "Sparsity";
   ``jaxcal.handeye.formulations``) on a synthetic scene (10 poses, 0.1°, 1 mm), order 2:
   correlative cliques {q_X, q_Z}, {q_Z, t_X, t_Z} against the dense relaxation, with the sign
   symmetries (no hemisphere constraints) and with the hemisphere constraints q_w ≥ 0 of the
   ICRA 2014 formulation (no symmetry; the dense one takes minutes: ``--dense-hemisphere``);
   and term sparsity (TSSOS, one and two steps, chordal) inside the cliques. The hemisphere
   program is solved both ways (``solve_axzb_full(hemisphere_relaxation=...)``): "direct",
   the relaxation with the constraints (before), and "symmetric", the sign-symmetric
   relaxation with the point moved to the hemisphere (after; exact, see
   ``jaxcal.handeye.formulations``); the summary lines compare their times and bounds in the
   same run, and give the term-sparse route's certificate (``PolyoptResult.certificate``:
   the polished first moments attaining the verified bound; docs/polyopt.md, "Sparsity").
   Reference: the least-squares minimum from the truth (and the reduced 8-variable solve).
   Times are wall-clock and process CPU (the machine is shared: wall times grow with the
   load average, printed with each case).
2. Two of the test functions of Waki, Kim, Kojima & Muramatsu (2006), Section 6, in n = 20
   and 30 variables, on boxes (ours, for compactness), order 2: the generalised Rosenbrock
   function on |x_i| ≤ 2 (objective / 1600) and the Broyden tridiagonal function on
   |x_i| ≤ 1. Ours sparse (Clarabel) against the same dense relaxation modelled in cvxpy and
   solved by SCS (n ≤ --dense-peer-max), and the sparse one through cvxpy+Clarabel / SCS.
   The dense relaxation through Clarabel is out of reach here (one 231×231 or 496×496
   moment matrix: Clarabel's KKT holds a dense svec² block per PSD cone).

Ratios are peer time / ours.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402

import jaxcal  # noqa: E402, F401
from jaxcal import polyopt as po  # noqa: E402
from jaxcal.handeye import formulations as fm  # noqa: E402
from jaxcal.handeye import globalopt, poses, synthetic  # noqa: E402
from jaxcal.polyopt.sparsity import build_relaxation  # noqa: E402


# ------------------------------------------------------------------------------ cvxpy peer
def _cvxpy_solve(relax, conic, solver):
    """min qᵀx + offset s.t. b − A x ∈ K (our conic data) modelled and solved in cvxpy."""
    import cvxpy as cp

    t0 = time.perf_counter()
    x = cp.Variable(conic.A.shape[1])
    cons, r0 = [], 0
    for kind, size in relax.cone_layout:
        if kind == "psd":
            rows = size * (size + 1) // 2
            jj, ii = np.tril_indices(size)  # svec order: column j, i = 0..j
            w = np.where(ii == jj, 1.0, 1.0 / np.sqrt(2.0))
            k = np.arange(rows)
            off = ii != jj  # vec(M) (column-major) from svec: M_ij = M_ji = svec_k / √2
            T = sp.csr_matrix((np.r_[w, w[off]], (np.r_[jj * size + ii, (ii * size + jj)[off]],
                                                  np.r_[k, k[off]])), shape=(size * size, rows))
        else:
            rows = size
        e = conic.b[r0:r0 + rows] - conic.A[r0:r0 + rows] @ x
        if kind == "zero":
            cons.append(e == 0)
        elif kind == "nonneg":
            cons.append(e >= 0)
        else:
            M = cp.reshape(T @ e, (size, size), order="F")
            cons.append(0.5 * (M + M.T) >> 0)
        r0 += rows
    prob = cp.Problem(cp.Minimize(conic.q @ x + conic.offset), cons)
    kw = {"eps": 1e-7, "max_iters": 20000} if solver == "SCS" else {}
    prob.solve(solver=solver, **kw)
    return time.perf_counter() - t0, float(prob.value), prob.status


def _dense_conic(problem, order, sparsity):
    relax = build_relaxation(problem, order, "auto", sparsity)
    return relax, relax.assemble(np.asarray(problem.coefficient_vector()))


# ------------------------------------------------------------------------------ tables
def table_axzb(dense_hemisphere):
    sc = synthetic.make_scene(0, n_poses=10)
    A, B = (np.asarray(a) for a in poses.robot_world_sides(sc.T_base_gripper, sc.T_cam_target))
    g = globalopt.solve_axzb(A, B)
    rows = []
    term2 = {"kind": "term", "term_steps": 2}
    # (hemisphere, sparsity, hemisphere_relaxation): "direct" is the relaxation with q_w ≥ 0
    cases = [(False, "correlative", "direct"), (False, "term", "direct"),
             (False, term2, "direct"), (False, "none", "direct"),
             (True, "correlative", "direct"), (True, term2, "direct"),
             (True, "correlative", "symmetric"), (True, "none", "symmetric"),
             (True, term2, "symmetric")]
    if dense_hemisphere:
        cases.append((True, "none", "direct"))
    scale = fm.axzb_problem(A, B).scale
    print(f"\n1. load average {os.getloadavg()[0]:.1f} at the start; each case as it ends:",
          flush=True)
    for hemi, sparsity, route in cases:
        c0, t0 = time.process_time(), time.perf_counter()
        s = fm.solve_axzb_full(A, B, hemisphere=hemi, sparsity=sparsity,
                               hemisphere_relaxation=route)
        total, cpu = time.perf_counter() - t0, time.process_time() - c0
        r = s.result
        print(f"   {'hemisphere' if hemi else 'symmetric'} {s.relaxation} {sparsity}: "
              f"{total:.2f} s ({cpu:.2f} s CPU), {r.status}, load {os.getloadavg()[0]:.1f}",
              flush=True)
        rows.append(dict(
            formulation="hemisphere" if hemi else "symmetric",
            relaxation=s.relaxation,
            sparsity=sparsity if isinstance(sparsity, str) else "term, 2 steps",
            blocks=str(sorted(r.size.psd_blocks, reverse=True)[:4]), build_s=r.build_time,
            solve_s=r.solve_time, certify_s=r.certify_time, total_s=total, cpu_s=cpu,
            status=r.status, bound_solver=s.bound_solver, bound=s.bound, cost=s.cost,
            attained=s.bound_attained, certified=s.certified, certificate=r.certificate,
            q_w=None if s.x is None else [float(s.x[0]), float(s.x[7])]))
    ref = min(rw["cost"] for rw in rows if np.isfinite(rw["cost"]))
    for rw in rows:
        rw["bound_err_rel_scale"] = abs(rw["bound_solver"] - ref) / scale
    print("\n1. 14-variable A'X = ZB' (10 poses), order 2; reference minimum "
          f"{ref:.10g} (reduced 8-variable solve: cost {g.cost:.10g}); cost scale {scale:.4g}")
    print(f"{'formulation':<11} {'relaxation':<10} {'sparsity':<13} {'largest blocks':<18} "
          f"{'build':>6} {'solve':>7} {'certify':>7} {'total':>7} {'CPU':>7} {'status':<19} "
          f"{'bound (Clarabel)':>17} {'|Δ|/scale':>9} {'verified bound':>15} attained certified "
          "certificate")
    for rw in rows:
        print(f"{rw['formulation']:<11} {rw['relaxation']:<10} {rw['sparsity']:<13} "
              f"{rw['blocks']:<18} {rw['build_s']:6.2f} {rw['solve_s']:7.2f} "
              f"{rw['certify_s']:7.2f} {rw['total_s']:7.2f} {rw['cpu_s']:7.2f} {rw['status']:<19} "
              f"{rw['bound_solver']:17.10g} {rw['bound_err_rel_scale']:9.1e} "
              f"{rw['bound']:15.6e} {rw['attained']!s:<8} {rw['certified']!s:<9} "
              f"{rw['certificate']}")
    by = {(rw["formulation"], rw["relaxation"], rw["sparsity"]): rw for rw in rows}
    for form in ("symmetric", "hemisphere"):
        if (form, "direct", "none") in by:
            a, b = by[(form, "direct", "correlative")], by[(form, "direct", "none")]
            print(f"   {form}: dense/sparse solve time {b['solve_s'] / a['solve_s']:.1f}×, "
                  f"bounds differ by {abs(a['bound_solver'] - b['bound_solver']):.2e}")
    for route in ("direct", "symmetric"):  # the term-sparse route's certificate
        rw = by.get(("hemisphere", route, "term, 2 steps"))
        if rw is not None:
            print(f"   hemisphere program, term sparsity, 2 steps ({route}): certified "
                  f"{rw['certified']} ({rw['certificate']}); cost {rw['cost']:.10g} − verified "
                  f"bound {rw['bound']:.6e} = {(rw['cost'] - rw['bound']) / scale:.1e} of the "
                  f"scale; total {rw['total_s']:.2f} s ({rw['cpu_s']:.2f} s CPU)")
    after = by[("hemisphere", "symmetric", "correlative")]
    for sp_ in ("correlative", "none"):
        before = by.get(("hemisphere", "direct", sp_))
        if before is None:
            continue
        dv = abs(after["bound"] - before["bound"])
        ds = abs(after["bound_solver"] - before["bound_solver"])
        print(f"   hemisphere program, before (direct, {sp_}) → after (symmetric, correlative): "
              f"total {before['total_s']:.2f} s → {after['total_s']:.2f} s "
              f"({before['total_s'] / after['total_s']:.1f}×; CPU {before['cpu_s']:.2f} s → "
              f"{after['cpu_s']:.2f} s); verified bounds differ by "
              f"{dv:.2e} ({dv / scale:.1e} of the scale, {dv / abs(before['bound']):.1e} of "
              f"the bound), Clarabel's by {ds:.2e} ({ds / scale:.1e} of the scale); costs "
              f"{before['cost']:.10g} and {after['cost']:.10g}; certified "
              f"{before['certified']} → {after['certified']}")
    return rows


def _rosenbrock(n):
    """Generalised Rosenbrock on |x_i| ≤ 2, / 1600 (its largest coefficient in x = 2u)."""
    x = po.variables(n)
    f = sum(100 * (x[i] - x[i - 1] ** 2) ** 2 + (1 - x[i]) ** 2 for i in range(1, n)) / 1600
    return f, [4 - v * v for v in x], 2.0


def _broyden(n):
    """Broyden tridiagonal Σ ((3 − 2x_i) x_i − x_{i−1} − 2x_{i+1} + 1)², x_0 = x_{n+1} = 0,
    on |x_i| ≤ 1, divided by its largest coefficient."""
    x = po.variables(n)
    X = [0.0, *x, 0.0]
    f = sum(((3 - 2 * X[i]) * X[i] - X[i - 1] - 2 * X[i + 1] + 1) ** 2 for i in range(1, n + 1))
    return f / float(np.max(np.abs(f.coefficients))), [1 - v * v for v in x], 1.0


LITERATURE = {"rosenbrock": _rosenbrock, "broyden": _broyden}


def table_literature(sizes, cvxpy, dense_peer_max):
    rows = []
    print("\n2. Waki, Kim, Kojima & Muramatsu (2006), Section 6: generalised Rosenbrock on "
          "|x_i| ≤ 2 (minimum 0 at (±1, 1, …, 1)) and Broyden tridiagonal on |x_i| ≤ 1 "
          "(minimum 0), boxes ours, order 2")
    print(f"{'problem':<10} {'n':>3} {'method':<26} {'PSD blocks':<12} {'time s':>8} "
          f"{'bound':>12} {'status':<28} {'peer/ours':>9}")
    for name, n in ((nm, k) for nm in LITERATURE for k in sizes):
        f, box, half = LITERATURE[name](n)
        t0 = time.perf_counter()
        r = po.solve(f, box, order=2, sparsity="correlative")
        ours = time.perf_counter() - t0
        blocks = f"{len(r.size.psd_blocks)}× ≤{max(r.size.psd_blocks)}"
        rows.append(dict(problem=name, n=n, method="ours sparse (Clarabel)", time_s=ours,
                         bound=r.bound,
                         status=f"{r.status}, certified={r.certified}",
                         minimizers=len(r.minimizers), blocks=blocks))
        if cvxpy:
            # the scaled problem solve() builds (x = half · u), as the peer's input
            prob = po.make_problem(f, box)
            scaled = prob.substitute(np.zeros(n), np.full(n, half)).normalised()
            peers = [("correlative", "CLARABEL"), ("correlative", "SCS")]
            peers += [("none", "SCS")] if n <= dense_peer_max else []
            for sparsity, solver in peers:
                relax, conic = _dense_conic(scaled, 2, sparsity)
                try:
                    t, val, st = _cvxpy_solve(relax, conic, solver)
                except Exception as e:  # noqa: BLE001 - report the peer's failure
                    t, val, st = np.nan, np.nan, f"failed: {type(e).__name__}"
                side = max(relax.size.psd_blocks)
                kind = "dense" if sparsity == "none" else "sparse"
                rows.append(dict(problem=name, n=n, method=f"cvxpy+{solver} {kind}",
                                 time_s=t, bound=val, status=st,
                                 blocks=f"{len(relax.size.psd_blocks)}× ≤{side}"))
        for rw in rows:
            if rw["n"] == n and rw["problem"] == name:
                ratio = rw["time_s"] / ours
                print(f"{name:<10} {n:3d} {rw['method']:<26} {rw['blocks']:<12} "
                      f"{rw['time_s']:8.2f} {rw['bound']:12.3e} {rw['status']:<28} "
                      f"{ratio:9.1f}")
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dense-hemisphere", action="store_true",
                    help="also the dense relaxation of the hemisphere formulation (minutes)")
    ap.add_argument("--no-cvxpy", action="store_true", help="skip the cvxpy peers")
    ap.add_argument("--sizes", type=int, nargs="*", default=[20, 30])
    ap.add_argument("--skip-axzb", action="store_true")
    ap.add_argument("--skip-literature", action="store_true",
                    help="only the 14-variable hand-eye table")
    ap.add_argument("--dense-peer-max", type=int, default=20,
                    help="largest n for the dense cvxpy+SCS peer (n = 20: minutes)")
    ap.add_argument("--json", help="write the rows as JSON")
    a = ap.parse_args(argv)
    cvx = not a.no_cvxpy
    if cvx:
        try:
            import cvxpy  # noqa: F401
        except ImportError:
            print("cvxpy not installed: peers skipped")
            cvx = False
    print(f"python {sys.version.split()[0]}, {platform.machine()}, "
          f"{os.cpu_count()} CPUs, OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}")
    out = {}
    if not a.skip_axzb:
        out["axzb"] = table_axzb(a.dense_hemisphere)
    if not a.skip_literature:
        out["literature"] = table_literature(a.sizes, cvx, a.dense_peer_max)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1, default=str)


if __name__ == "__main__":
    main()
