"""The 2-D distortion-map certificate (jaxcal.stability.map2d) against independent references:
``jax.jacfwd`` of jaxcal's own distortion, finite differences of its projection, an exact
rational expansion of the Jacobian polynomial, and OpenCV's reference fits."""

import functools
import json
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import BUNDLED_DATA, SHARED_DATA, shared_set

from jaxcal import cli
from jaxcal.models import make_camera, model_from_name, project
from jaxcal.stability import diagnose, map2d, radius_from_image

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)
# a mild barrel lens with a strong tangential p1: its radial part is certified on the image,
# but det J = (1 + 2p1·y)(1 + 6p1·y) + O(k1) on the y axis vanishes near y = −0.53, inside it
FOLDING = [-0.1, 0.01, 0.3, 0.0, 0.0]
MILD = [-0.1, 0.01, 0.003, 0.0, 0.0]


@functools.cache
def _det14():
    """det of ``jax.jacfwd`` of jaxcal's opencv14 distortion at points ``(N, 2)`` (one jit)."""
    model = model_from_name("opencv14")

    def det(c, p):
        return jnp.linalg.det(jax.jacfwd(lambda q: model.distort(c, q))(p))

    return jax.jit(jax.vmap(det, in_axes=(None, 0)))


def _as14(model: str, coeffs) -> np.ndarray:
    c = np.zeros(14)
    n = int(model[len("opencv"):])
    c[:n] = np.asarray(coeffs, float)[:n]
    return c


def _grid_det(model, coeffs, radius, side=81):
    g = np.linspace(-radius, radius, side)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    inside = gx * gx + gy * gy <= radius * radius
    pts = np.stack([gx[inside], gy[inside]], axis=-1)
    return np.asarray(_det14()(jnp.asarray(_as14(model, coeffs)), jnp.asarray(pts)))


def test_folding_tangential_lens_is_rejected_with_a_witness():
    rad = radius_from_image("opencv5", FOLDING, K, SIZE)
    d = diagnose("opencv5", FOLDING, rad.r_max, map2d="image", camera_matrix=K, image_size=SIZE)
    assert d.stable  # the radial certificate alone passes it
    assert not d.certified and d.map2d.status == "folds" and d.map2d.crosscheck_ok
    m = d.map2d
    assert m.witness_in_image is True
    x, y = m.witness
    assert x * x + y * y <= m.radius**2
    # the witness through jaxcal's own code: jacfwd of the distortion ...
    det_ad = float(_det14()(jnp.asarray(_as14("opencv5", FOLDING)), jnp.asarray([[x, y]]))[0])
    assert det_ad <= 0.0
    assert det_ad == pytest.approx(m.witness_det, rel=1e-6, abs=1e-9)
    # ... and central differences of the projection to pixels (det scaled by fx·fy)
    cam = make_camera(model_from_name("opencv5"), K, np.asarray(FOLDING))

    def pix(px, py):
        return np.asarray(project(cam, jnp.asarray([[px, py, 1.0]])))[0]

    h = 1e-6
    ju = (pix(x + h, y) - pix(x - h, y)) / (2 * h)
    jv = (pix(x, y + h) - pix(x, y - h)) / (2 * h)
    det_px = ju[0] * jv[1] - ju[1] * jv[0]
    assert det_px / (K[0, 0] * K[1, 1]) == pytest.approx(det_ad, abs=1e-6)
    np.testing.assert_allclose(pix(x, y), m.witness_pixel, atol=1e-9)
    assert -0.5 <= m.witness_pixel[0] <= SIZE[0] - 0.5 and -0.5 <= m.witness_pixel[1] <= SIZE[1]
    # a thousand times weaker tangential term: certified, and the dense jacfwd grid agrees
    good = map2d.certify_map_on_image("opencv5", MILD, K, SIZE)
    assert good.certified and good.crosscheck_ok
    assert np.min(_grid_det("opencv5", MILD, good.radius)) > 0


def test_diagnose_cli_exits_1_on_the_folding_lens(tmp_path, capsys):
    base = ["diagnose", "--model", "opencv5", "--camera-matrix", "500", "500", "320", "240",
            "--image-size", "640", "480"]
    path = str(tmp_path / "d.json")
    assert cli.main([*base, "--coeffs", *map(str, FOLDING), "--json", path]) == 1
    out = json.loads((tmp_path / "d.json").read_text())
    assert out["certified"] is False and out["radial_certified"] is True
    assert out["map2d"]["status"] == "folds" and out["map2d"]["witness_in_image"] is True
    assert "folds" in capsys.readouterr().out
    assert cli.main([*base, "--coeffs", *map(str, MILD)]) == 0
    assert "verdict: certified stable" in capsys.readouterr().out


def _reference_fits(path):
    ref = json.loads((path / "opencv_reference.json").read_text())
    for key in ("pinhole_default", "pinhole_rational"):
        cal = ref["calibrations"][key]
        yield ("opencv8" if key == "pinhole_rational" else "opencv5"), cal, ref["image_size_wh"]


@pytest.mark.parametrize("where", ["bundled", "shared"])
def test_reference_fits_are_accepted(where):
    path = (BUNDLED_DATA / "opencv_left_chessboard" if where == "bundled"
            else shared_set("handeye_kuka_1"))
    for model, cal, size in _reference_fits(path):
        c = map2d.certify_map_on_image(model, cal["dist"], cal["K"], size)
        assert c.certified, c.message
        assert c.crosscheck_ok
        assert c.grid_min_det > 0
        assert np.min(_grid_det(model, cal["dist"], c.radius)) > 0


def test_rejected_where_the_radial_certificate_rejects():
    """The shared stereo set's OpenCV fits cannot undistort the whole image (their radial map
    folds or has a pole before the corners): the 2-D certificate does not accept them either."""
    if not (SHARED_DATA / "stereo_bumblebee2_chess").exists():
        pytest.skip("../shared/data/stereo_bumblebee2_chess absent")
    ref = json.loads((SHARED_DATA / "stereo_bumblebee2_chess" / "opencv_reference.json")
                     .read_text())["mono"]["left"]
    for key, cal in ref["calibrations"].items():
        model = "opencv8" if key == "pinhole_rational" else "opencv5"
        assert not radius_from_image(model, cal["dist"], cal["K"], ref["image_size_wh"]).reached
        c = map2d.certify_map_on_image(model, cal["dist"], cal["K"], ref["image_size_wh"])
        assert not c.certified and c.crosscheck_ok


def test_random_models_never_disagree_with_the_jacfwd_grid():
    rng = np.random.default_rng(17)
    seen = set()
    for _ in range(16):
        c = np.zeros(14)
        c[[0, 1, 4]] = rng.normal(0, [0.15, 0.05, 0.02])
        c[2:4] = rng.normal(0, 0.1, 2) * rng.choice([0.03, 1.0, 3.0])
        if rng.random() < 0.5:
            c[5:8] = rng.normal(0, 0.1, 3)
        if rng.random() < 0.5:
            c[8:12] = rng.normal(0, 0.05, 4)
        if rng.random() < 0.5:
            c[12:14] = rng.normal(0, 0.05, 2)
        R = float(rng.uniform(0.3, 1.0))
        cert = map2d.certify_map("opencv14", c, R)
        seen.add(cert.status)
        det = _grid_det("opencv14", c, R)
        assert cert.crosscheck_ok
        if cert.status == "certified":
            assert np.all(det > 0)
        elif cert.status == "folds":
            x, y = cert.witness
            assert x * x + y * y <= R * R
            w = float(_det14()(jnp.asarray(c), jnp.asarray([[x, y]]))[0])
            assert w <= 1e-12
        if np.min(det) < -1e-9:  # a fold the grid sees is never certified
            assert cert.status != "certified"
    assert {"certified", "folds"} <= seen


# ---------------------------------------------------------------- exact references


def _pmul(a, b):
    out = {}
    for (i, j), u in a.items():
        for (k, m), v in b.items():
            out[i + k, j + m] = out.get((i + k, j + m), 0) + u * v
    return out


def _padd(*ps, signs=None):
    out = {}
    for p, s in zip(ps, signs or [1] * len(ps), strict=True):
        for k, v in p.items():
            out[k] = out.get(k, 0) + s * v
    return out


def _pd(p, axis):
    return {(i - (axis == 0), j - (axis == 1)): v * (i if axis == 0 else j)
            for (i, j), v in p.items() if (i if axis == 0 else j) > 0}


def test_jacobian_polynomial_radii_enclose_the_exact_expansion():
    """The float expansion of P (det J = P/W³) with its radii, against the exact expansion in
    rationals of the same coefficients (independent code: dictionaries of Fractions)."""
    c = [-0.277, 0.0668, 0.00117, -1.04e-5, 0.188, 0.11, -0.03, 0.02, 1e-3, -2e-4, 3e-4, 5e-5]
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = (Fraction(v) for v in c)
    x, y = {(1, 0): Fraction(1)}, {(0, 1): Fraction(1)}
    rho = {(2, 0): Fraction(1), (0, 2): Fraction(1)}

    def in_rho(cs):
        acc = {(0, 0): cs[-1]}
        for v in reversed(cs[:-1]):
            acc = _padd(_pmul(acc, rho), {(0, 0): v})
        return acc

    N, D = in_rho([Fraction(1), k1, k2, k3]), in_rho([Fraction(1), k4, k5, k6])
    xy = _pmul(x, y)
    tx = _padd({k: 2 * p1 * v for k, v in xy.items()},
               {k: p2 * v for k, v in _padd(rho, _pmul(x, x), _pmul(x, x)).items()},
               in_rho([Fraction(0), s1, s2]))
    ty = _padd({k: p1 * v for k, v in _padd(rho, _pmul(y, y), _pmul(y, y)).items()},
               {k: 2 * p2 * v for k, v in xy.items()}, in_rho([Fraction(0), s3, s4]))
    U, V, W = _padd(_pmul(x, N), _pmul(D, tx)), _padd(_pmul(y, N), _pmul(D, ty)), D
    Ux, Uy, Vx, Vy, Wx, Wy = (_pd(a, ax) for a in (U, V, W) for ax in (0, 1))
    P = _padd(_pmul(W, _padd(_pmul(Ux, Vy), _pmul(Uy, Vx), signs=[1, -1])),
              _pmul(U, _padd(_pmul(Wx, Vy), _pmul(Wy, Vx), signs=[1, -1])),
              _pmul(V, _padd(_pmul(Ux, Wy), _pmul(Uy, Wx), signs=[1, -1])), signs=[1, -1, -1])
    got = map2d.jacobian_numerator(*map2d.map_polynomials(map2d.map_spec("opencv12", c)))
    for (i, j), v in P.items():
        if v == 0:
            continue
        assert i <= got.degree[0] and j <= got.degree[1]
        err = abs(Fraction(float(got.mid[i, j])) - v)
        assert err <= Fraction(float(got.rad[i, j])), (i, j)
    # the radii are rounding-sized, not vacuous
    assert np.all(got.rad <= 1e-13 * np.max(np.abs(got.mid)))


def test_bernstein_prover_on_known_polynomials():
    def poly(coeffs):  # {(i, j): c} → IPoly, exact coefficients
        n = 1 + max(i for i, _ in coeffs)
        m = 1 + max(j for _, j in coeffs)
        mid = np.zeros((n, m))
        for (i, j), v in coeffs.items():
            mid[i, j] = v
        return map2d.IPoly(mid, np.zeros_like(mid))

    # (x − 0.5)² + y² + δ on the unit disk: minimum δ at (0.5, 0)
    for delta, status in ((1e-3, "proved"), (-1e-3, "refuted")):
        p = poly({(0, 0): 0.25 + delta, (1, 0): -1.0, (2, 0): 1.0, (0, 2): 1.0})
        out = map2d.prove_positive(p, 1.0)
        assert out.status == status
        if status == "refuted":
            wx, wy = (Fraction(v) for v in out.witness)
            assert wx * wx + wy * wy <= 1
            assert (wx - Fraction(1, 2)) ** 2 + wy * wy + Fraction(delta) <= 0
    # 1 + x on the closed disk: zero at (−1, 0), which belongs to it: never proved positive
    assert map2d.prove_positive(poly({(0, 0): 1.0, (1, 0): 1.0}), 1.0).status != "proved"
    out = map2d.prove_positive(poly({(0, 0): 1.0 - 1e-6, (1, 0): 1.0}), 1.0)
    assert out.status == "refuted" and out.witness == (-1.0, 0.0)
    # ... and positive on the circle of radius 0.9
    assert map2d.prove_positive(poly({(0, 0): 1.0, (1, 0): 1.0}), 0.9, "circle").status == "proved"


def test_radial_maps_are_left_to_the_radial_certificate():
    assert map2d.certify_map("rational-r", [0.1, 0, 0, 0.2, 0, 0], 1.0).status == "radial"
    ref = json.loads((BUNDLED_DATA / "opencv_left_chessboard" / "opencv_reference.json")
                     .read_text())
    cal = ref["calibrations"]["pinhole_rational"]
    radial_only = np.array(cal["dist"], float)
    radial_only[[2, 3]] = 0.0
    assert not map2d.has_nonradial_terms("opencv8", radial_only)
    assert map2d.certify_map_on_image("opencv8", radial_only, cal["K"],
                                      ref["image_size_wh"]).status == "radial"
    # forced through the 2-D check, the radial model is certified as the radial check says
    forced = map2d.certify_map_on_image("opencv8", radial_only, cal["K"], ref["image_size_wh"],
                                        force=True)
    rad = radius_from_image("opencv8", radial_only, cal["K"], ref["image_size_wh"])
    assert forced.certified == diagnose("opencv8", radial_only, rad.r_max).stable is True


def test_pipeline_verdict_needs_the_2d_certificate():
    """calibrate_stable's verdict: a fit whose radial part passes on the image but whose
    tangential terms fold the map inside it is not certified; opencv12/14 are accepted."""
    from jaxcal.stability import pipeline

    for name in ("opencv12", "opencv14"):
        assert pipeline._request(name, None, None, None)[0].name == name
    rad = radius_from_image("opencv5", FOLDING, K, SIZE)
    family = pipeline.radial_family("opencv5")
    intr = np.array([500.0, 500.0, 320.0, 240.0, 0.0])
    for coeffs, ok in ((FOLDING, False), (MILD, True)):
        d = diagnose("opencv5", coeffs, rad.r_max)
        m2 = map2d.certify_calibration("opencv5", intr, coeffs, SIZE, rad.r_max)
        v = pipeline._verdict(d, family, rad.r_max, True, rad.r_max, "m", None, True, m2)
        assert d.stable and v["certified"] is ok
        assert v["map2d"]["status"] == ("certified" if ok else "folds")
        json.dumps(v)
