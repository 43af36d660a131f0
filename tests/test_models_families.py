"""Every lens family: independent formula references, distort∘undistort on a full-image grid,
the division model's closed-form inverse, the fisheye past 90°, the registry, bad input and
float64 results."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal import InputError
from jaxcal.models import (
    MODEL_NAMES,
    Camera,
    Division,
    Fisheye,
    OpenCV,
    Pinhole,
    RationalRadial,
    distort,
    intrinsics_to_matrix,
    make_camera,
    model_from_name,
    normalized_to_pixels,
    pixels_to_normalized,
    project,
    undistort,
    undistort_pixels,
    unproject,
)

ROUNDTRIP_TOL_PX = 1e-9  # issue 2
FORMULA_TOL = 1e-13  # normalised units: same formula evaluated two ways in float64
RAY_TOL = 1e-12
W, H = 640, 480
K = np.array([[500.0, 0.0, 319.5], [0.0, 505.0, 239.5], [0.0, 0.0, 1.0]])

# The public functions jit their Newton loop internally (cached per model and shape): calling
# them directly, on grids of one shape, reuses one compiled program per model across tests.

# (name, num_degree, den_degree): every family, the generic ones at several degrees
CONFIGS = [
    ("pinhole", None, None),
    ("opencv4", None, None),
    ("opencv5", None, None),
    ("opencv8", None, None),
    ("opencv12", None, None),
    ("opencv14", None, None),
    ("rational-r", None, None),
    ("rational-r", 1, 2),
    ("rational-r", 4, 1),
    ("rational-r2", None, None),
    ("rational-r2", 2, 1),
    ("polynomial-r", None, None),
    ("polynomial-r", 5, None),
    ("polynomial-r2", 1, None),
    ("polynomial-r2", 4, None),
    ("division", None, None),
    ("fisheye", None, None),
]
# the round trip compiles a Newton loop per configuration (~2 s each): every family once, the
# generic families at a non-default degree too
ROUNDTRIP_CONFIGS = [
    c
    for c in CONFIGS
    if c
    not in [
        ("rational-r", 4, 1),
        ("polynomial-r", None, None),
        ("polynomial-r2", None, None),
        ("rational-r2", None, None),
    ]
]


def config_id(cfg):
    name, n, m = cfg
    return name if n is None and m is None else f"{name}-{n}-{m}"


def build_model(cfg):
    name, n, m = cfg
    return model_from_name(name, n, m)


def mild_coeffs(model, rng):
    """Random coefficients of a mild lens: injective over the whole image of ``K`` (r ≲ 1)."""
    if isinstance(model, OpenCV):
        c = np.concatenate(
            [
                [rng.uniform(-0.2, 0.1), rng.uniform(-0.03, 0.03)],
                rng.uniform(-0.003, 0.003, 2),
                [rng.uniform(-0.01, 0.01)],
                rng.uniform(-0.03, 0.03, 3),
                rng.uniform(-0.003, 0.003, 4),
                rng.uniform(-0.02, 0.02, 2),
            ]
        )
        return c[: model.n]
    if isinstance(model, RationalRadial):
        scale = np.array([0.05 / 2**i for i in range(model.n_coeffs)])
        return rng.uniform(-1.0, 1.0, model.n_coeffs) * scale
    if isinstance(model, Division):
        return np.array([rng.uniform(-0.2, -0.05)])
    if isinstance(model, Fisheye):
        return rng.uniform(-0.02, 0.02, 4)
    return np.zeros(0)


def image_grid(nx=33, ny=25):
    u, v = np.meshgrid(np.linspace(-0.5, W - 0.5, nx), np.linspace(-0.5, H - 0.5, ny))
    return np.stack([u, v], -1).reshape(-1, 2)


# ---------------------------------------------------------------- formulas, independently


def _ref_rational(a, b, variable, p):
    r = np.linalg.norm(p, axis=-1)
    s = r if variable == "r" else r * r
    f = 1.0 + sum(ai * s ** (i + 1) for i, ai in enumerate(a))
    g = 1.0 + sum(bj * s ** (j + 1) for j, bj in enumerate(b))
    return p * (f / g)[:, None]


def _ref_fisheye(k, p_cam):
    rxy = np.hypot(p_cam[:, 0], p_cam[:, 1])
    th = np.arctan2(rxy, p_cam[:, 2])
    td = th * (1 + k[0] * th**2 + k[1] * th**4 + k[2] * th**6 + k[3] * th**8)
    return p_cam[:, :2] * (td / rxy)[:, None]


@pytest.mark.parametrize(
    "cfg", [c for c in CONFIGS if c[0].startswith(("rational", "polynomial"))], ids=config_id
)
def test_rational_polynomial_match_their_formula(cfg):
    model = build_model(cfg)
    rng = np.random.default_rng(1)
    c = rng.uniform(-0.3, 0.3, model.n_coeffs)
    p = rng.uniform(-0.8, 0.8, (50, 2))
    ours = np.asarray(model.distort(jnp.asarray(c), jnp.asarray(p)))
    ref = _ref_rational(c[: model.num_degree], c[model.num_degree :], model.variable, p)
    assert np.abs(ours - ref).max() < FORMULA_TOL
    # the radial factor is the same L
    r = np.linalg.norm(p, axis=-1)
    L = np.asarray(model.radial_factor(jnp.asarray(c), jnp.asarray(r)))
    assert np.abs(L[:, None] * p - ref).max() < FORMULA_TOL


def test_fisheye_matches_its_formula_past_90_degrees():
    rng = np.random.default_rng(2)
    k = rng.uniform(-0.02, 0.02, 4)
    th = rng.uniform(0.05, np.radians(170.0), 50)
    ph = rng.uniform(-np.pi, np.pi, 50)
    p_cam = np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
    ours = np.asarray(Fisheye().distort_ray(jnp.asarray(k), jnp.asarray(p_cam)))
    assert np.abs(ours - _ref_fisheye(k, p_cam)).max() < FORMULA_TOL


def test_division_forward_is_inverse_of_closed_form():
    """p_d = D(p) must satisfy Fitzgibbon's p = p_d / (1 + λ r_d²)."""
    rng = np.random.default_rng(3)
    lam = -0.3
    p = rng.uniform(-1.0, 1.0, (100, 2))
    p_d = np.asarray(Division().distort(jnp.array([lam]), jnp.asarray(p)))
    back = p_d / (1 + lam * np.sum(p_d**2, -1))[:, None]
    assert np.abs(back - p).max() < FORMULA_TOL


def test_division_undistort_equals_closed_form():
    lam = -0.25
    cam = make_camera(Division(), K, [lam])
    q = image_grid()
    p_d = np.asarray(pixels_to_normalized(cam.intrinsics, q))
    res = undistort_pixels(cam, q)
    assert bool(np.all(res.converged))
    closed = p_d / (1 + lam * np.sum(p_d**2, -1))[:, None]
    assert np.abs(np.asarray(res.p) - closed).max() < FORMULA_TOL


def test_pinhole_undistort_is_identity():
    cam = make_camera(Pinhole(), K)
    q = image_grid()
    res = undistort_pixels(cam, q)
    np.testing.assert_array_equal(
        np.asarray(res.p), np.asarray(pixels_to_normalized(cam.intrinsics, q))
    )
    assert bool(np.all(res.converged))


# ---------------------------------------------------------------- round trip on the full image


@pytest.mark.parametrize("cfg", ROUNDTRIP_CONFIGS, ids=config_id)
def test_distort_undistort_roundtrip_full_image(cfg):
    model = build_model(cfg)
    rng = np.random.default_rng(4)
    cam = make_camera(model, K, mild_coeffs(model, rng))
    q = image_grid()
    res = undistort_pixels(cam, q)
    assert bool(np.all(res.converged))
    if isinstance(model, Fisheye):  # its distort takes the Z = 1 point of the ray
        p_d = model.distort(cam.coeffs, res.p)
    else:
        p_d = distort(cam, res.p)
    back = np.asarray(normalized_to_pixels(cam.intrinsics, p_d))
    assert np.abs(back - q).max() < ROUNDTRIP_TOL_PX
    # and undistort inverts project: the ray through the solution projects back onto q
    rays = jnp.concatenate([res.p, jnp.ones((len(q), 1))], axis=-1)
    assert np.abs(np.asarray(project(cam, rays)) - q).max() < ROUNDTRIP_TOL_PX


def test_fisheye_unproject_past_90_degrees():
    """Rays up to 110° off axis: project, unproject, recover the ray; ``undistort`` (to Z = 1)
    flags the points past 90°, where no normalised point exists."""
    k = np.array([-0.01, 0.002, -0.0005, 0.0001])
    cam = make_camera(Fisheye(), np.array([[200.0, 0, 319.5], [0, 200.0, 239.5], [0, 0, 1]]), k)
    # 33 × 25 rays, as the image grids (one compiled loop); 90° itself is not a sample
    th, ph = (
        a.ravel()
        for a in np.meshgrid(
            np.radians(np.linspace(0.0, 110.0, 33) + 0.1), np.linspace(-3.0, 3.0, 25)
        )
    )
    rays = np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
    q = np.asarray(project(cam, rays))
    back, ok = unproject(cam, q)
    assert bool(np.all(ok))
    assert np.abs(np.asarray(back) - rays).max() < RAY_TOL
    res = undistort_pixels(cam, q)
    np.testing.assert_array_equal(np.asarray(res.converged), th < np.pi / 2)


# ---------------------------------------------------------------- registry


def test_registry_names_and_coefficient_counts():
    expected = {
        "pinhole": 0, "opencv4": 4, "opencv5": 5, "opencv8": 8, "opencv12": 12, "opencv14": 14,
        "rational-r": 6, "rational-r2": 6, "polynomial-r": 3, "polynomial-r2": 3,
        "division": 1, "fisheye": 4,
    }  # fmt: skip
    assert set(MODEL_NAMES) == set(expected)
    for name, n in expected.items():
        model = model_from_name(name)
        assert model.name == name and model.n_coeffs == n
    assert model_from_name("rational-r", 2, 4).n_coeffs == 6
    assert model_from_name("polynomial-r2", 7).n_coeffs == 7
    assert model_from_name(" OpenCV8 ").name == "opencv8"


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "call,exc,match",
    [
        (lambda: model_from_name("opencv6"), InputError, r"model name: expected one of"),
        (lambda: model_from_name(5), TypeError, r"model name: expected a str"),
        (lambda: model_from_name("opencv5", 3), InputError, r"num_degree/den_degree"),
        (lambda: model_from_name("polynomial-r", 3, 2), InputError, r"den_degree"),
        (lambda: OpenCV(n=6), ValueError, r"n must be 4, 5, 8, 12 or 14"),
        (lambda: RationalRadial(3, 3, "r3"), ValueError, r"variable must be 'r' or 'r2'"),
        (lambda: RationalRadial(0, 0), ValueError, r"degrees must be"),
        (lambda: make_camera("opencv5", K), TypeError, r"model: expected a jaxcal LensModel"),
        (lambda: make_camera(OpenCV(5), np.eye(2)), InputError, r"K: expected shape \(3, 3\)"),
        (lambda: make_camera(OpenCV(5), K * 2), InputError, r"K: expected an upper-triangular"),
        (
            lambda: make_camera(OpenCV(5), intrinsics=[500, 500, 320]),
            InputError,
            r"intrinsics: expected shape \(5,\)",
        ),
        (
            lambda: make_camera(OpenCV(5), np.diag([-500.0, 500.0, 1.0])),
            InputError,
            r"K: expected focal lengths fx > 0 and fy > 0, got fx=-500",
        ),
        (
            lambda: make_camera(OpenCV(5), intrinsics=[500, np.nan, 320, 240, 0]),
            InputError,
            r"intrinsics: expected finite values",
        ),
        (
            lambda: make_camera(OpenCV(5), K, [0.1, 0.2, 0.0, 0.0]),
            InputError,
            r"coeffs: model 'opencv5' takes 5 coefficients \(k1 k2 p1 p2 k3\), got 4",
        ),
        (
            lambda: make_camera(OpenCV(5), K, [0.1, np.inf, 0, 0, 0]),
            InputError,
            r"coeffs: expected finite values",
        ),
        (lambda: make_camera(OpenCV(5)), InputError, r"give exactly one of K"),
    ],
)
def test_bad_camera_input_raises_with_message(call, exc, match):
    with pytest.raises(exc, match=match):
        call()


@pytest.mark.parametrize(
    "fn,arg,bad,match",
    [
        (project, "p_cam", np.ones((4, 2)), r"p_cam: expected shape \(\.\.\., 3\), got \(4, 2\)"),
        (project, "p_cam", np.ones(()), r"p_cam: expected shape \(\.\.\., 3\), got \(\)"),
        (distort, "p", np.ones((3,)), r"p: expected shape \(\.\.\., 2\), got \(3,\)"),
        (undistort, "p_d", np.ones((2, 3)), r"p_d: expected shape \(\.\.\., 2\)"),
        (undistort_pixels, "q", np.ones((5, 1)), r"q: expected shape \(\.\.\., 2\)"),
        (unproject, "q", np.ones((5, 3)), r"q: expected shape \(\.\.\., 2\)"),
        (
            project,
            "p_cam",
            np.array([[0.0, 0.0, 1.0], [np.nan, 0, 1]]),
            r"p_cam: expected finite values, got 1 NaN/inf entries \(first at index \(1, 0\)\)",
        ),
        (undistort_pixels, "q", np.array([[1.0, np.inf]]), r"q: expected finite values"),
        (unproject, "q", np.array([[np.nan, np.nan]]), r"q: expected finite values, got 2"),
        (distort, "p", np.array([[-np.inf, 0.0]]), r"p: expected finite values"),
    ],
)
def test_bad_points_raise_with_message(fn, arg, bad, match):
    cam = make_camera(OpenCV(5), K)
    with pytest.raises(InputError, match=match):
        fn(cam, bad)


# ---------------------------------------------------------------- float64 everywhere


@pytest.mark.parametrize("dtype", [np.float32, np.int32])
@pytest.mark.parametrize("model", [OpenCV(8), Fisheye()], ids=["opencv8", "fisheye"])
def test_public_functions_return_float64(dtype, model):
    cam = make_camera(model, K.astype(dtype), np.zeros(model.n_coeffs, dtype))
    assert cam.intrinsics.dtype == jnp.float64 and cam.coeffs.dtype == jnp.float64
    p_cam = np.array([[1, 2, 5], [0, 0, 3]], dtype)
    # 4 points: the shape test_models_autodiff.py compiles undistort for
    p = np.array([[0, 0], [1, 0], [0, 1], [1, 1]], dtype)
    q = np.array([[300, 200], [320, 240], [100, 50], [600, 400]], dtype)
    outs = [
        project(cam, p_cam),
        distort(cam, p),
        *undistort(cam, p)[:3],
        *undistort_pixels(cam, q)[:3],
        unproject(cam, q)[0],
        normalized_to_pixels(np.asarray(cam.intrinsics, dtype), p),
        pixels_to_normalized(np.asarray(cam.intrinsics, dtype), q),
        intrinsics_to_matrix(np.asarray(cam.intrinsics, dtype)),
        cam.K,
        model.zero_coeffs(),
    ]
    for out in outs:
        if out.dtype != jnp.bool_:
            assert out.dtype == jnp.float64, out.dtype
    # a Camera built by hand from float32 arrays still projects in float64
    cam32 = Camera(
        jnp.asarray(cam.intrinsics, jnp.float32), jnp.asarray(cam.coeffs, jnp.float32), model
    )
    assert project(cam32, p_cam).dtype == jnp.float64
