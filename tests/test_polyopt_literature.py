"""Literature problems with known global optima: bound, certificate and minimisers.

Each problem names its source. Where the optimum is taken from memory of a paper rather than
proven here, the test also verifies it independently (closed form, a 1-D reduction on a dense
grid refined by a scalar minimiser, or multi-start SLSQP), and says so.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize

from jaxcal import polyopt as po

BOUND_RTOL = 1e-6  # |bound − f*| ≤ BOUND_RTOL · max(1, |f*|)
MIN_TOL = 1e-5  # each known minimiser matched by an extracted one within this distance
INDEPENDENT_RTOL = 1e-7  # independent verification of a recalled optimum


def _multistart(f, bounds, cons=(), n_starts=60, seed=0):
    """Best local minimum from SLSQP multi-starts inside the box (independent reference)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(bounds, float).T
    best = None
    for _ in range(n_starts):
        x0 = lo + (hi - lo) * rng.uniform(size=lo.size)
        res = scipy.optimize.minimize(f, x0, method="SLSQP", bounds=list(zip(lo, hi, strict=False)),
                                      constraints=list(cons), options={"ftol": 1e-14,
                                                                       "maxiter": 500})
        feasible = all(c["fun"](res.x) >= -1e-9 if c["type"] == "ineq" else
                       abs(c["fun"](res.x)) <= 1e-9 for c in cons)
        if res.success and feasible and (best is None or res.fun < best.fun):
            best = res
    return best


def _scalar_min(phi, a, b, n=200001):
    """Global minimum of a 1-D function on [a, b]: dense grid, then bounded Brent refinement."""
    t = np.linspace(a, b, n)
    v = phi(t)
    k = int(np.argmin(v))
    lo, hi = t[max(k - 1, 0)], t[min(k + 1, n - 1)]
    res = scipy.optimize.minimize_scalar(phi, bounds=(lo, hi), method="bounded",
                                         options={"xatol": 1e-13})
    return (res.fun, res.x) if res.fun < v[k] else (v[k], t[k])


# ----------------------------------------------------------------------------- problems
def camel6():
    # GloptiPoly 3 manual (Henrion, Lasserre, Löfberg 2009), §"unconstrained": the six-hump
    # camel back function, order 3, f* = −1.0316 attained at two points ±(0.0898, −0.7127).
    x1, x2 = po.variables(2)
    f = 4 * x1**2 + x1 * x2 - 4 * x2**2 - 2.1 * x1**4 + 4 * x2**4 + x1**6 / 3
    return dict(objective=f), 3


def camel6_reference():
    # refine the recalled 4-digit values by multi-start (verification, not a recollection)
    obj = camel6()[0]["objective"]
    best = _multistart(lambda x: float(obj(x)), [(-2, 2), (-1, 1)])
    xs = best.x if best.x[0] > 0 else -best.x
    return best.fun, [xs, -xs]


def camel3():
    # Three-hump camel: standard test function (e.g. Jamil & Yang, "A literature survey of
    # benchmark functions for global optimisation problems", 2013, f* = 0 at the origin).
    x1, x2 = po.variables(2)
    return dict(objective=2 * x1**2 - 1.05 * x1**4 + x1**6 / 6 + x1 * x2 + x2**2), 3


def diag_quartic():
    # (x1² + 1)² + (x2² + 1)² − 2(x1 + x2 + 1)²: a GloptiPoly (Henrion & Lasserre 2003)
    # unconstrained test problem, as recalled. Verified here: on the diagonal the gradient
    # vanishes where t³ = t + 1 (t = 1.3247…), and multi-start finds no better point.
    x1, x2 = po.variables(2)
    return dict(objective=(x1**2 + 1) ** 2 + (x2**2 + 1) ** 2 - 2 * (x1 + x2 + 1) ** 2), 2


def diag_quartic_reference():
    t = np.roots([1, 0, -1, -1])
    t = float(t[np.isreal(t)].real[0])
    fstar = 2 * (t * t + 1) ** 2 - 2 * (2 * t + 1) ** 2
    obj = diag_quartic()[0]["objective"]
    best = _multistart(lambda x: float(obj(x)), [(-3, 3), (-3, 3)])
    assert best.fun >= fstar - 1e-9
    return fstar, [np.array([t, t])]


def rosenbrock_box():
    # Rosenbrock's function on the box [−2, 2]², f* = 0 at (1, 1) (Rosenbrock 1960).
    x1, x2 = po.variables(2)
    return dict(objective=100 * (x2 - x1**2) ** 2 + (1 - x1) ** 2,
                inequalities=[4 - x1**2, 4 - x2**2]), 2


def rosenbrock4():
    # Rosenbrock's chained function in 4 variables, f* = 0 at (1, 1, 1, 1).
    x = po.variables(4)
    return dict(objective=sum(100 * (x[i + 1] - x[i] ** 2) ** 2 + (1 - x[i]) ** 2
                              for i in range(3))), 2


def floudas_410():
    # Floudas et al., "Handbook of test problems in local and global optimization" (1999),
    # problem 4.10, solved in Lasserre (2001): relaxations −7, −6.6667, −5.5080 at orders
    # 2, 3, 4; f* = −5.5080 at (2.3295, 3.1785). Verified here by a 1-D reduction: for fixed
    # x1 the best x2 is min(4, u1(x1), u2(x1)).
    x1, x2 = po.variables(2)
    return dict(objective=-x1 - x2,
                inequalities=[2 * x1**4 - 8 * x1**3 + 8 * x1**2 + 2 - x2,
                              4 * x1**4 - 32 * x1**3 + 88 * x1**2 - 96 * x1 + 36 - x2,
                              x1, 3 - x1, x2, 4 - x2]), 4


def floudas_410_reference():
    u1 = lambda t: 2 * t**4 - 8 * t**3 + 8 * t**2 + 2  # noqa: E731
    u2 = lambda t: 4 * t**4 - 32 * t**3 + 88 * t**2 - 96 * t + 36  # noqa: E731

    def phi(t):
        x2 = np.minimum(np.minimum(u1(t), u2(t)), 4.0)
        return np.where(x2 >= 0, -t - x2, np.inf)

    fstar, t = _scalar_min(phi, 0.0, 3.0)
    return float(fstar), [np.array([t, -fstar - t])]


def floudas_47():
    # Floudas et al. (1999) problem 4.7 (in Lasserre 2001 and the GloptiPoly papers):
    # min −12x1 − 7x2 + x2² s.t. x2 = 2 − 2x1⁴, 0 ≤ x1 ≤ 2, 0 ≤ x2 ≤ 3; f* = −16.7389 at
    # (0.7175, 1.4698). The order-2 relaxation already gives the bound but its moment matrix is
    # not flat; the certificate comes at order 3. Verified here by eliminating x2.
    x1, x2 = po.variables(2)
    return dict(objective=-12 * x1 - 7 * x2 + x2**2, equalities=[2 - 2 * x1**4 - x2],
                inequalities=[x1, 2 - x1, x2, 3 - x2]), 3


def floudas_47_reference():
    phi = lambda t: -12 * t - 7 * (2 - 2 * t**4) + (2 - 2 * t**4) ** 2  # noqa: E731
    fstar, t = _scalar_min(phi, 0.0, 1.0)  # x2 = 2 − 2t⁴ ∈ [0, 3] ⇔ t ∈ [0, 1]
    return float(fstar), [np.array([t, 2 - 2 * t**4])]


def hl_three_minimisers():
    # Henrion & Lasserre, "Detecting global optimality and extracting solutions in GloptiPoly"
    # (2005): min −(x1−1)² − (x1−x2)² − (x2−3)² s.t. 1−(x1−1)² ≥ 0, 1−(x1−x2)² ≥ 0,
    # 1−(x2−3)² ≥ 0; f* = −2 at (1, 2), (2, 2), (2, 3), rank 3 at order 2.
    x1, x2 = po.variables(2)
    return dict(objective=-(x1 - 1) ** 2 - (x1 - x2) ** 2 - (x2 - 3) ** 2,
                inequalities=[1 - (x1 - 1) ** 2, 1 - (x1 - x2) ** 2, 1 - (x2 - 3) ** 2]), 2


def gloptipoly_constrained():
    # GloptiPoly 3 manual, constrained example (a Floudas et al. 1999 test problem, as quoted
    # there): min −2x1 + x2 − x3 over a nonconvex quadratic and linear constraints; bounds
    # −6, −5.6923, −4.0685, −4 at orders 1–4, certified at order 4 with two minimisers
    # (2, 0, 0) and (0.5, 0, 3). Both attain −4 (checked: objective and active constraint).
    x1, x2, x3 = po.variables(3)
    g = (24 - 20 * x1 + 9 * x2 - 13 * x3 + 4 * x1**2 - 4 * x1 * x2 + 4 * x1 * x3 + 2 * x2**2
         - 2 * x2 * x3 + 2 * x3**2)
    return dict(objective=-2 * x1 + x2 - x3,
                inequalities=[g, 4 - x1 - x2 - x3, 6 - 3 * x2 - x3, x1, 2 - x1, x2, x3,
                              3 - x3]), 4


def styblinski_tang3():
    # Styblinski–Tang function (1990) in 3 variables on [−5, 5]³: f* = 3·min φ with
    # φ(t) = (t⁴ − 16t² + 5t)/2, minimiser t = −2.9035… (root of 4t³ − 32t + 5), separable.
    x = po.variables(3)
    return dict(objective=sum((xi**4 - 16 * xi**2 + 5 * xi) / 2 for xi in x),
                inequalities=[25 - xi**2 for xi in x]), 2


def styblinski_tang3_reference():
    r = np.roots([4, 0, -32, 5])
    r = r[np.isreal(r)].real
    phi = (r**4 - 16 * r**2 + 5 * r) / 2
    t = float(r[np.argmin(phi)])
    return 3 * float(phi.min()), [np.full(3, t)]


def pmi_gloptipoly():
    # GloptiPoly 3 manual, polynomial matrix inequality example (from Henrion & Lasserre,
    # "Convergent relaxations of polynomial matrix inequalities and static output feedback",
    # IEEE TAC 2006): min −x1² − x2² s.t. [[1 − 4x1x2, x1], [x1, 4 − x1² − x2²]] ⪰ 0.
    # Proof of the optimum: the (2,2) entry gives x1² + x2² ≤ 4, so f ≥ −4; on that circle the
    # entry is 0 and G ⪰ 0 forces x1 = 0: the minimisers are exactly (0, ±2).
    x1, x2 = po.variables(2)
    G = [[1 - 4 * x1 * x2, x1], [x1, 4 - x1**2 - x2**2]]
    return dict(objective=-(x1**2) - x2**2, matrix_inequalities=[G]), 2


def pmi_disk():
    # Constructed here (not from the literature): [[1 − x1², x1x2], [x1x2, 1 − x2²]] ⪰ 0 iff
    # x1², x2² ≤ 1 and det = 1 − x1² − x2² ≥ 0, i.e. the unit disk; min x1x2 on the disk is
    # −1/2 at ±(1/√2, −1/√2) (x1x2 ≥ −(x1² + x2²)/2 ≥ −1/2).
    x1, x2 = po.variables(2)
    G = [[1 - x1**2, x1 * x2], [x1 * x2, 1 - x2**2]]
    return dict(objective=x1 * x2, matrix_inequalities=[G]), 2


def motzkin_ball():
    # Motzkin's polynomial (1967) x1⁴x2² + x1²x2⁴ − 3x1²x2² + 1 ≥ 0 (AM–GM), zero exactly at
    # (±1, ±1); not a sum of squares, but on the ball x1² + x2² ≤ 4 Putinar's certificate
    # exists at order 3 (Lasserre's hierarchy with a ball constraint).
    x1, x2 = po.variables(2)
    return dict(objective=x1**4 * x2**2 + x1**2 * x2**4 - 3 * x1**2 * x2**2 + 1,
                inequalities=[4 - x1**2 - x2**2]), 3


S = 1 / np.sqrt(2)
PROBLEMS = {
    "camel6": (camel6, camel6_reference),
    "camel3": (camel3, lambda: (0.0, [np.zeros(2)])),
    "diag_quartic": (diag_quartic, diag_quartic_reference),
    "rosenbrock_box": (rosenbrock_box, lambda: (0.0, [np.ones(2)])),
    "rosenbrock4": (rosenbrock4, lambda: (0.0, [np.ones(4)])),
    "floudas_410": (floudas_410, floudas_410_reference),
    "floudas_47": (floudas_47, floudas_47_reference),
    "hl_three_minimisers": (hl_three_minimisers,
                            lambda: (-2.0, [np.array(p, float) for p in [(1, 2), (2, 2), (2, 3)]])),
    "gloptipoly_constrained": (gloptipoly_constrained,
                               lambda: (-4.0, [np.array([2.0, 0, 0]), np.array([0.5, 0, 3])])),
    "styblinski_tang3": (styblinski_tang3, styblinski_tang3_reference),
    "pmi_gloptipoly": (pmi_gloptipoly, lambda: (-4.0, [np.array([0, 2.0]), np.array([0, -2.0])])),
    "pmi_disk": (pmi_disk, lambda: (-0.5, [np.array([S, -S]), np.array([-S, S])])),
    "motzkin_ball": (motzkin_ball,
                     lambda: (0.0, [np.array(p, float) for p in [(1, 1), (1, -1), (-1, 1),
                                                                 (-1, -1)]])),
}


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_literature_problem(name):
    make, reference = PROBLEMS[name]
    problem, order = make()
    fstar, minimisers = reference()
    res = po.solve(**problem, order=order)
    assert res.status in ("optimal", "optimal_inaccurate"), res.message
    assert abs(res.bound - fstar) <= BOUND_RTOL * max(1.0, abs(fstar)), (res.bound, fstar)
    assert res.certified, res.message
    assert res.order == order
    assert res.minimizers.shape == (len(minimisers), len(minimisers[0]))
    for m in minimisers:
        d = np.min(np.linalg.norm(res.minimizers - m, axis=1))
        assert d <= MIN_TOL, (name, m, res.minimizers)
    # every reported minimiser is feasible and attains the bound
    prob = po.make_problem(**problem)
    for x, v in zip(res.minimizers, res.values, strict=False):
        assert prob.violation(x) <= 1e-7
        assert abs(v - res.bound) <= BOUND_RTOL * max(1.0, abs(fstar))


def test_recalled_optima_agree_with_independent_checks():
    """The recalled 4–5 digit literature values agree with the independent verifications."""
    recalled = {  # value, minimiser as printed in the sources
        "camel6": (-1.0316, [0.0898, -0.7127]),
        "floudas_410": (-5.5080, [2.3295, 3.1785]),
        "floudas_47": (-16.7389, [0.7175, 1.4698]),
    }
    for name, (v, x) in recalled.items():
        fstar, mins = PROBLEMS[name][1]()
        assert abs(fstar - v) <= 1e-4, name
        assert np.min([np.max(np.abs(m - x)) for m in mins]) <= 1e-4, name


@pytest.mark.parametrize("name,lower_orders,reported", [
    # Lasserre (2001) on Floudas 4.10: −7 and −6.6667 at orders 2 and 3
    ("floudas_410", (2, 3), (-7.0, -6.6667)),
    # GloptiPoly 3 manual: −6.0000, −5.6923, −4.0685 at orders 1, 2, 3
    ("gloptipoly_constrained", (1, 2, 3), (-6.0, -5.6923, -4.0685)),
])
def test_bound_rises_until_the_right_order(name, lower_orders, reported):
    make, reference = PROBLEMS[name]
    problem, order = make()
    fstar, _ = reference()
    bounds = []
    for o, rep in zip(lower_orders, reported, strict=False):
        res = po.solve(**problem, order=o)
        assert res.status in ("optimal", "optimal_inaccurate")
        assert not res.certified
        assert res.next_order == o + 1
        assert res.minimizers.shape[0] == 0
        assert abs(res.bound - rep) <= 1e-4, (o, res.bound, rep)  # sources print 4 decimals
        assert res.bound < fstar - 1e-2
        bounds.append(res.bound)
    assert np.all(np.diff(bounds) > 0)


@pytest.mark.parametrize("order", [3, 4])
def test_motzkin_unconstrained_not_certified(order):
    # Motzkin's polynomial is nonnegative but p − γ is a sum of squares for no γ (and no
    # degree), so every unconstrained relaxation is unbounded: no bound, no certificate.
    x1, x2 = po.variables(2)
    f = x1**4 * x2**2 + x1**2 * x2**4 - 3 * x1**2 * x2**2 + 1
    res = po.solve(f, order=order)
    assert not res.certified
    assert res.minimizers.shape == (0, 2)
    assert res.status in ("unbounded", "numerical_trouble")
    assert not np.isfinite(res.bound)
    assert res.next_order == order + 1
