"""Clarabel warm start: recovery of known distortions, certification of unstable data, and an
independent cvxpy model of the same convex problem."""

import numpy as np
import pytest
from numpy.polynomial import polynomial as npoly

from jaxcal import InputError
from jaxcal.stability import (
    build_system,
    design_matrix,
    diagnose,
    radial_family,
    radial_polynomials,
    warm_start,
)

RECOVER_TOL = 1e-8  # noise-free recovery of coefficients (well-conditioned designs)
L_TOL = 1e-8  # noise-free recovery of L on the data range
CVXPY_REL_TOL = 1e-5  # objective vs cvxpy's model (two interior-point runs, 1e-8 gaps)
HHP2014_L_L = [-0.218, -0.145, -0.048, -0.227, 0.191, -0.244]


def _points(rng, n, r_max):
    r = r_max * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)


def _distort(model, coeffs, p, n=None, m=None):
    f, g = radial_polynomials(model, coeffs, n, m)
    r = np.hypot(p[:, 0], p[:, 1])
    return p * (npoly.polyval(r, f) / npoly.polyval(r, g))[:, None]


def test_recovers_stable_rational_noise_free():
    rng = np.random.default_rng(0)
    p = _points(rng, 70, 1.0)  # 140 residuals
    k = np.array([-0.3, 0.05, -0.002, -0.1, 0.02, 0.004])
    ws = warm_start("rational-r", p, _distort("rational-r", k, p), 1.4)
    assert ws.solved and ws.certified
    r = np.linspace(0, 1.4, 500)
    f0, g0 = radial_polynomials("rational-r", k)
    f1, g1 = radial_polynomials("rational-r", ws.coefficients)
    L0, L1 = (
        npoly.polyval(r, f0) / npoly.polyval(r, g0),
        npoly.polyval(r, f1) / npoly.polyval(r, g1),
    )
    assert np.abs(L1 - L0).max() < L_TOL
    assert all(b.min_eigenvalue > 0 for b in ws.gram)  # forced roots divided out: interior


def test_recovers_opencv8_with_fixed_tangential_offset():
    rng = np.random.default_rng(1)
    p = _points(rng, 80, 0.6)
    k = np.array([-0.28, 0.07, 1e-3, -5e-4, 0.01, 0.02, 0.01, 0.003])
    u_rad = _distort("opencv8", k, p)
    x, y = p[:, 0], p[:, 1]
    r2 = x * x + y * y
    tang = np.stack(
        [2 * k[2] * x * y + k[3] * (r2 + 2 * x * x), k[2] * (r2 + 2 * y * y) + 2 * k[3] * x * y],
        axis=1,
    )
    ws = warm_start(
        "opencv8", p, u_rad + tang, 0.9, offset=tang, coeffs0=np.r_[0, 0, k[2:4], 0, 0, 0, 0]
    )
    assert ws.certified
    np.testing.assert_allclose(ws.model_coefficients, k, atol=1e-6)
    np.testing.assert_allclose(ws.model_coefficients[[2, 3]], k[[2, 3]], rtol=0, atol=0)


def test_recovers_fisheye_past_90_degrees_and_division():
    rng = np.random.default_rng(2)
    theta = rng.uniform(0, np.radians(105), 60)
    phi = rng.uniform(0, 2 * np.pi, 60)
    p_cam = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
    k = np.array([-0.03, -0.02, 0.006, 1e-4])
    th2 = theta**2
    theta_d = theta * (1 + k[0] * th2 + k[1] * th2**2 + k[2] * th2**3 + k[3] * th2**4)
    u = theta_d[:, None] * np.stack([np.cos(phi), np.sin(phi)], 1)
    ws = warm_start("fisheye", p_cam, u, np.radians(111))
    assert ws.certified
    np.testing.assert_allclose(ws.coefficients, k, atol=RECOVER_TOL)
    # division: p = û / (1 + λ|û|²)
    lam = -0.2
    u = _points(rng, 50, 1.2)
    p = u / (1 + lam * np.sum(u * u, 1))[:, None]
    ws = warm_start("division", p, u, 1.5)
    assert ws.certified and ws.coefficients == pytest.approx([lam], abs=RECOVER_TOL)


def test_unstable_data_gives_certified_fit():
    # data from Heller, Henrion & Pajdla's (2014) L_l (pole at 1.680) seen only for r ≤ 1.4,
    # certified on [0, 3]
    rng = np.random.default_rng(3)
    p = _points(rng, 70, 1.4)
    u = _distort("rational-r", HHP2014_L_L, p)
    assert not diagnose("rational-r", HHP2014_L_L, 3.0).stable
    ws = warm_start("rational-r", p, u, 3.0)
    assert ws.solved and ws.certified
    d = ws.diagnosis
    assert d.stable and not any(d.roots[k] for k in ("f", "g", "injectivity"))
    # independent dense check of the certified coefficients on [0, 3]
    f, g = radial_polynomials("rational-r", ws.coefficients)
    r = np.linspace(0, 3.0, 30001)
    assert npoly.polyval(r, f).min() > 0 and npoly.polyval(r, g).min() > 0
    assert np.all(np.diff(r * npoly.polyval(r, f) / npoly.polyval(r, g)) > 0)
    # it fits: far better than the identity (k = 0 is feasible) and no better than least squares
    A, c = design_matrix(radial_family("rational-r"), p, u)
    assert ws.objective >= ws.unconstrained_objective
    assert ws.objective < 1e-2 * 0.5 * float(c @ c)


def _cvxpy_polynomial_barrel(A, c, n, t_max):
    """Independent model: polynomial-r2 f(t) = 1 + Σ a_i t^i with 0 ≤ f ≤ 1 on [0, t_max],
    written with cvxpy's PSD variables and the Markov–Lukács identities expanded by hand
    (no forced-root division, no scaling)."""
    cp = pytest.importorskip("cvxpy")
    a = cp.Variable(n)
    cons = []

    def ml(coeffs):
        d = n
        half = d // 2
        if d % 2 == 0:
            S = cp.Variable((half + 1, half + 1), PSD=True)
            T = cp.Variable((half, half), PSD=True) if half else None
            terms = [0] * (d + 1)
            for i in range(half + 1):
                for j in range(half + 1):
                    terms[i + j] = terms[i + j] + S[i, j]
            if T is not None:
                for i in range(half):
                    for j in range(half):
                        # (x)(t_max − x) T_ij x^{i+j}
                        terms[i + j + 1] = terms[i + j + 1] + t_max * T[i, j]
                        terms[i + j + 2] = terms[i + j + 2] - T[i, j]
        else:
            S = cp.Variable((half + 1, half + 1), PSD=True)
            T = cp.Variable((half + 1, half + 1), PSD=True)
            terms = [0] * (d + 1)
            for i in range(half + 1):
                for j in range(half + 1):
                    terms[i + j + 1] = terms[i + j + 1] + S[i, j] - T[i, j]
                    terms[i + j] = terms[i + j] + t_max * T[i, j]
        return [coeffs[i] == terms[i] for i in range(d + 1)]

    f = [1.0] + [a[i] for i in range(n)]
    cons += ml(f)
    cons += ml([0.0] + [-a[i] for i in range(n)])
    scale = 1.0 / float(np.sum((A @ np.linalg.lstsq(A, c, rcond=None)[0] - c) ** 2))  # optimum ~1
    prob = cp.Problem(cp.Minimize(0.5 * scale * cp.sum_squares(A @ a - c)), cons)
    prob.solve(solver="CLARABEL")
    return prob.value / scale, a.value


@pytest.fixture(scope="module")
def barrel():
    """A lens whose least-squares quartic turns up (f > 1) before r̄ = 1.2, and its convex
    (polynomial_barrel) warm start with the default margin."""
    rng = np.random.default_rng(4)
    p = _points(rng, 70, 0.7)
    u = _distort("polynomial-r2", [-0.25, 0.35, -0.05, 0.08], p, n=4)
    u += 2e-4 * rng.normal(size=u.shape)
    return p, u, warm_start("polynomial-r2", p, u, 1.2, "polynomial_barrel", n=4)


def test_polynomial_barrel_matches_cvxpy_model(barrel):
    p, u, ws_default = barrel
    ls = np.linalg.lstsq(*design_matrix(radial_family("polynomial-r2", 4), p, u), rcond=None)[0]
    assert not diagnose("polynomial-r2", ls, 1.2, "polynomial_barrel", n=4).stable
    ws = warm_start("polynomial-r2", p, u, 1.2, "polynomial_barrel", n=4, margin=0.0)
    assert ws.solved and ws.bilinear_steps == 0
    A, c = design_matrix(radial_family("polynomial-r2", 4), p, u)
    value, a_ref = _cvxpy_polynomial_barrel(A, c, 4, 1.2**2)
    assert ws.objective == pytest.approx(value, rel=CVXPY_REL_TOL)
    np.testing.assert_allclose(ws.coefficients, a_ref, atol=1e-4)
    # with the default margin the result is certified strictly
    ws = ws_default
    assert ws.certified and ws.objective == pytest.approx(value, rel=1e-3)


def test_system_structure_and_bad_input():
    fam = radial_family("rational-r")
    sysm = build_system(fam, ["seed", "no_pole"], 2.0)
    by = {b.name: b for b in sysm.blocks}
    assert by["f_ge_1"].mu == 1 and by["f_ge_1"].degree == 2  # f − 1 = r·(quadratic)
    assert by["no_pole"].mu == 0 and by["no_pole"].degree == 3
    with pytest.raises(InputError, match="bilinear"):
        build_system(fam, ["injective"], 2.0)
    rng = np.random.default_rng(5)
    p = _points(rng, 10, 1.0)
    with pytest.raises(InputError, match="u_hat"):
        warm_start("rational-r", p, p[:5], 1.0)
    with pytest.raises(InputError, match="r_max"):
        warm_start("rational-r", p, p, 0.0)


def test_covering_image_enlarges_radius():
    from jaxcal.stability import radius_from_image, warm_start_covering_image

    # equidistant lens (r_d = atan r) seen for r ≤ 0.9; the corners of a 640×480, f = 300
    # sensor need r ≈ 4: the certified interval must grow from the data's radius to cover them
    rng = np.random.default_rng(6)
    p = _points(rng, 100, 0.9)
    r = np.hypot(p[:, 0], p[:, 1])
    u = p * (np.arctan(r) / r)[:, None]
    K = [300.0, 300.0, 319.5, 239.5]
    res = warm_start_covering_image("rational-r2", p, u, K, (640, 480))
    assert res.covered and len(res.radii_tried) >= 2 and res.radii_tried[0] < 1.0
    rad = radius_from_image("rational-r2", res.warm_start.model_coefficients, K, (640, 480))
    assert rad.r_max == pytest.approx(res.corner_radius) and rad.r_max <= res.r_max
    assert diagnose("rational-r2", res.warm_start.model_coefficients, res.r_max).stable


# ---- the global step (jaxcal.stability.global_warm): moment relaxation vs the local method

GLOBAL_REL_TOL = 1e-9  # the global step's objective vs the local one's (both from one design)


def _hhp_noisy(seed):
    rng = np.random.default_rng(seed)
    p = _points(rng, 70, 1.4)
    return p, _distort("rational-r", HHP2014_L_L, p) + 1e-4 * rng.normal(size=p.shape)


@pytest.fixture(scope="module")
def hhp_warm_starts():
    """(local, global) warm starts of the noisy L_l data (Heller et al. 2014) on [0, 3]."""
    p, u = _hhp_noisy(0)
    out = {}
    for cons in (("stable",), ("stable", "barrel"), ("stable", "barrel", "decreasing")):
        out[cons] = (warm_start("rational-r", p, u, 3.0, cons, global_step=False),
                     warm_start("rational-r", p, u, 3.0, cons))
    return p, u, out


@pytest.mark.parametrize("cons", [("stable",), ("stable", "barrel")])
def test_global_step_certified_on_rational_3_3(hhp_warm_starts, cons):
    p, u, runs = hhp_warm_starts
    loc, glo = runs[cons]
    assert loc.method == "sequential-convex" and not loc.certified_global
    assert loc.global_fit is None and loc.objective_polyopt is None
    assert glo.method == "polyopt" and glo.certified_global and glo.global_fit.certified
    # not worse than the local method, and the certificate's bound is attained
    assert glo.objective_local == pytest.approx(loc.objective, rel=1e-12)
    assert glo.objective <= loc.objective * (1 + GLOBAL_REL_TOL)
    g = glo.global_fit
    excess = loc.objective - loc.unconstrained_objective
    assert g.bound <= glo.objective <= g.bound + 1e-4 * excess
    # the bound is a lower bound: every feasible point we know lies above it (the local result,
    # the identity k = 0, which satisfies stable and barrel)
    A, c = design_matrix(radial_family("rational-r"), p, u)
    for k in (loc.coefficients, np.zeros(6)):
        assert diagnose("rational-r", k, 3.0, cons).stable
        r = A @ k - c
        assert 0.5 * float(r @ r) >= g.bound
    # the extracted minimiser satisfies the constraints: exact root isolation (diagnose) and a
    # dense grid, independently of the relaxation and of the Gram matrices
    d = diagnose("rational-r", glo.coefficients, 3.0, cons)
    assert d.stable and not any(d.roots[k] for k in ("f", "g", "injectivity"))
    f, gg = radial_polynomials("rational-r", glo.coefficients)
    r = np.linspace(0, 3.0, 30001)
    L = npoly.polyval(r, f) / npoly.polyval(r, gg)
    assert npoly.polyval(r, gg).min() > 0 and L.min() > 0 and np.all(np.diff(r * L) > 0)
    if "barrel" in cons:
        assert L.max() <= 1 + 1e-12
    s = glo.summary()
    assert s["method"] == "polyopt" and s["certified_global"] is True
    assert s["objective_local"] == glo.objective_local and s["polyopt"]["certified"] is True
    import json

    json.dumps(s)


def test_global_step_not_tight_falls_back_and_improves(hhp_warm_starts):
    # stable + barrel + decreasing: the order-2 relaxation is not tight here; its point (feasible)
    # restarts the local method, which then ends far below its first result
    p, u, runs = hhp_warm_starts
    loc, glo = runs[("stable", "barrel", "decreasing")]
    assert glo.method == "sequential-convex" and not glo.certified_global
    assert not glo.global_fit.certified and glo.local_from_polyopt
    assert glo.objective < 0.1 * loc.objective
    assert glo.global_fit.bound <= glo.objective
    assert glo.certified and diagnose("rational-r", glo.coefficients, 3.0,
                                      ("stable", "barrel", "decreasing")).stable
    f, g = radial_polynomials("rational-r", glo.coefficients)
    r = np.linspace(0, 3.0, 30001)
    L = npoly.polyval(r, f) / npoly.polyval(r, g)
    assert np.all(np.diff(L) <= 1e-15) and L.max() <= 1 + 1e-12


def test_convex_warm_start_is_globally_optimal(barrel):
    # no bilinear constraint: the convex QP's optimum is global, no relaxation runs
    ws = barrel[2]
    assert ws.method == "convex" and ws.certified_global and ws.global_fit is None


def test_summary_says_coverage_and_warm_start(capsys):
    # `jaxcal calibrate --stable` prints the warm start's method and, when the observed points
    # do not reach the image corners, both radii and that the rest is extrapolated
    from jaxcal.cli.calibrate import _say_stability

    stab = {"certified": True, "r_max": 1.3, "constraints": ["no_pole"], "method": "m",
            "unconstrained_rms_px": 0.2, "argument": "r", "data_radius": 0.6,
            "corner_radius": 1.2, "warm_start": {"method": "polyopt", "certified_global": True}}
    _say_stability(stab)
    out = capsys.readouterr().out
    assert "warm start: polyopt, certified globally optimal" in out
    assert "observed points reach r = 0.6, the image corners 1.2 (50 %)" in out
    assert "extrapolated" in out
    _say_stability({**stab, "data_radius": 1.2, "warm_start": {"method": "sequential-convex"}})
    out = capsys.readouterr().out
    assert "(100 %)" in out and "extrapolated" not in out and "globally" not in out
