"""Verified bounds of the moment relaxations on random instances with known optima.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_polyopt_bounds.py [--n 1000]
        [--seed 0] [--json PATH]

Three seeded families (``instances``), the optimum known independently of the relaxation:

- ``box_qp``: ``min xᵀQx + cᵀx`` on ``[−1, 1]ⁿ`` (n = 2..4, Q symmetric indefinite); the
  optimum by enumerating the 3ⁿ faces (each coordinate at −1, +1 or free; the stationary point
  of the free ones, kept when inside the box).
- ``binary_qp``: the same objective with ``x_i² = 1`` (n = 3..5); the optimum by enumerating
  the 2ⁿ points.
- ``sphere_quartic``: a random quartic form plus a quadratic on ``‖x‖ = 1`` (n = 3); the
  reference by dense sampling (20 000 points) and SLSQP polishing of the best 5 (a feasible
  value, so ≥ the true minimum: a bound above it is a violation too).

For each instance: ``bound`` (verified) and ``bound_solver`` against the optimum (a
*violation* is a value above it, beyond 1e-13 relative for the reference's own rounding), the
gap ``bound_solver − bound``, the certificate, and the time of the verification
(``verify_time``) against Clarabel's solve (ratio = verification / solve). Prints a table per
family and the totals.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

from jaxcal import polyopt as po  # noqa: E402

REF_RTOL = 1e-13  # rounding of the reference optimum itself


def _quadratic(rng, n):
    Q = rng.normal(size=(n, n))
    return 0.5 * (Q + Q.T), rng.normal(size=n)


def _qp_poly(Q, c):
    x = po.variables(len(c))
    return sum(Q[i, j] * x[i] * x[j] for i in range(len(c)) for j in range(len(c))) + sum(
        c[i] * x[i] for i in range(len(c)))


def box_qp_optimum(Q, c):
    """min xᵀQx + cᵀx on [−1, 1]ⁿ by enumerating the faces (exact up to rounding)."""
    n = len(c)
    best = np.inf
    for face in itertools.product((-1.0, 1.0, None), repeat=n):
        free = [i for i, v in enumerate(face) if v is None]
        x = np.array([0.0 if v is None else v for v in face])
        if free:
            fixed = [i for i in range(n) if i not in free]
            H = 2 * Q[np.ix_(free, free)]
            g = c[free] + 2 * Q[np.ix_(free, fixed)] @ x[fixed]
            try:
                x[free] = np.linalg.solve(H, -g)
            except np.linalg.LinAlgError:
                continue  # a singular face: its minimum lies on its boundary, enumerated too
            if np.any(np.abs(x[free]) > 1):
                continue
        best = min(best, float(x @ Q @ x + c @ x))
    return best


def binary_qp_optimum(Q, c):
    pts = np.array(list(itertools.product((-1.0, 1.0), repeat=len(c))))
    return float(np.min(np.einsum("ki,ij,kj->k", pts, Q, pts) + pts @ c))


def sphere_reference(f, n, rng, samples=20000, polish=5):
    """A feasible value near the minimum of f on the unit sphere: sampling, then SLSQP."""
    X = rng.normal(size=(samples, n))
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    vals = np.asarray(f.evaluate(X)).reshape(-1)
    best = float(vals.min())
    cons = [{"type": "eq", "fun": lambda x: float(x @ x - 1)}]
    for k in np.argsort(vals)[:polish]:
        res = scipy.optimize.minimize(lambda x: float(f.evaluate(x)), X[k], method="SLSQP",
                                      constraints=cons, options={"ftol": 1e-15, "maxiter": 200})
        x = res.x / np.linalg.norm(res.x)  # exactly feasible up to rounding
        best = min(best, float(f.evaluate(x)))
    return best


def instances(kind: str, count: int, seed: int = 0):
    """``count`` seeded instances ``(name, solve kwargs, reference optimum)`` of a family."""
    rng = np.random.default_rng([seed, {"box_qp": 1, "binary_qp": 2, "sphere_quartic": 3}[kind]])
    for k in range(count):
        if kind == "box_qp":
            n = 2 + k % 3
            Q, c = _quadratic(rng, n)
            x = po.variables(n)
            yield (f"box_qp/{k}", dict(objective=_qp_poly(Q, c),
                                       inequalities=[1 - xi * xi for xi in x], order=2),
                   box_qp_optimum(Q, c))
        elif kind == "binary_qp":
            n = 3 + k % 3
            Q, c = _quadratic(rng, n)
            x = po.variables(n)
            yield (f"binary_qp/{k}", dict(objective=_qp_poly(Q, c),
                                          equalities=[xi * xi - 1 for xi in x], order=2),
                   binary_qp_optimum(Q, c))
        else:
            n = 3
            x = po.variables(n)
            quart = [a * b * c_ * d for a, b, c_, d in
                     itertools.combinations_with_replacement(x, 4)]
            quad = [a * b for a, b in itertools.combinations_with_replacement(x, 2)]
            f = sum(float(w) * m for w, m in zip(rng.normal(size=len(quart)), quart,
                                                   strict=True))
            f = f + sum(float(w) * m for w, m in zip(rng.normal(size=len(quad)), quad,
                                                       strict=True))
            yield (f"sphere_quartic/{k}", dict(objective=f,
                                               equalities=[sum(xi * xi for xi in x) - 1],
                                               order=2),
                   sphere_reference(f, n, np.random.default_rng([seed, 3, k])))


def check(kw, fstar):
    """Solve one instance; the row of the table."""
    t0 = time.perf_counter()
    r = po.solve(**kw)
    wall = time.perf_counter() - t0
    tol = REF_RTOL * max(1.0, abs(fstar))
    return dict(
        bound=r.bound, bound_solver=r.bound_solver, fstar=fstar,
        violation=bool(r.bound > fstar + tol),
        solver_violation=bool(r.bound_solver > fstar + tol),
        gap=r.bound_solver - r.bound, certified=r.certified, status=r.status,
        finite=bool(np.isfinite(r.bound)), solve=r.solve_time, certify=r.certify_time,
        verify=r.verify_time, wall=wall,
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1000, help="instances in all (split in 3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    kinds = ("box_qp", "binary_qp", "sphere_quartic")
    counts = [a.n // 3 + (1 if i < a.n % 3 else 0) for i in range(3)]
    rows = {}
    print(f"{'family':16s} {'n':>5s} {'viol.':>6s} {'solver viol.':>12s} {'no bound':>8s} "
          f"{'certified':>9s} {'median gap':>11s} {'max gap':>9s} {'solve s':>8s} "
          f"{'verify s':>8s} {'ratio':>6s}")
    for kind, cnt in zip(kinds, counts, strict=True):
        out = [check(kw, fstar) for _, kw, fstar in instances(kind, cnt, a.seed)]
        rows[kind] = out
        gaps = np.array([o["gap"] for o in out if o["finite"]])
        print(f"{kind:16s} {cnt:5d} {sum(o['violation'] for o in out):6d} "
              f"{sum(o['solver_violation'] for o in out):12d} "
              f"{sum(not o['finite'] for o in out):8d} {sum(o['certified'] for o in out):9d} "
              f"{np.median(gaps) if gaps.size else np.nan:11.2e} "
              f"{gaps.max() if gaps.size else np.nan:9.2e} "
              f"{sum(o['solve'] for o in out):8.2f} {sum(o['verify'] for o in out):8.2f} "
              f"{sum(o['verify'] for o in out) / sum(o['solve'] for o in out):6.2f}")
    allr = [o for v in rows.values() for o in v]
    print(f"total: {len(allr)} instances, {sum(o['violation'] for o in allr)} verified bounds "
          f"above the optimum (the solver's: {sum(o['solver_violation'] for o in allr)}), "
          f"{sum(not o['finite'] for o in allr)} without a verified bound; time solve "
          f"{sum(o['solve'] for o in allr):.1f} s, verification "
          f"{sum(o['verify'] for o in allr):.1f} s, rank test + extraction + polish "
          f"{sum(o['certify'] - o['verify'] for o in allr):.1f} s")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1, default=float)


if __name__ == "__main__":
    main()
