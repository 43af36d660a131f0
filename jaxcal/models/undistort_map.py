"""Undistortion and rectification maps of images, with a mask of the pixels that have a preimage.

An undistorted (or rectified) view is a pinhole camera ``new_K`` looking along the rotated axes
``R`` (``x_new = R x_cam``). For each pixel ``(u, v)`` of the new view, :func:`map_sources` takes
the ray ``(new_K R)⁻¹ [u, v, 1]ᵀ`` in the source camera's frame and projects it with the
camera's jaxcal model: the source pixel to sample, what ``cv2.initUndistortRectifyMap`` computes
for the OpenCV models (its ``map1``, ``map2`` with ``m1type = CV_32FC1``). The forward map needs
no inversion, so the sample is exact up to rounding; what OpenCV does not say is whether the
sample *belongs* to the ray.

It does not when the ray lies beyond a fold-over of the lens map (``docs/stability.md``): past
the first maximum of the distorted radius ``r_d(r) = r·L(r)`` the map folds back, and the ray's
projection lands on a pixel whose own (orientation-preserving) preimage is another, closer ray.
An undistorted image built from such samples repeats a ring of the image mirrored outside the
fold. :func:`undistortion_map` marks those pixels, with the samples that fall outside the
source image and rays behind the camera, in a boolean ``valid`` mask.

The fold-over boundary (:func:`injective_radius`) is where the Jacobian determinant of the
distortion ``det D′(p)`` first reaches 0 going out from the optical axis along each direction,
the branch on which :func:`jaxcal.models.undistort` solves (``jaxcal/models/undistort.py``):
a scan in ``atan r`` refined by bisection, over one direction for purely radial models (where
``det D′ = L·(rL)′``) and ``n_directions`` for models with tangential, prism or tilt terms
(linear interpolation in the angle between them). For the fisheye model the variable is the
ray angle θ and the boundary the first root of ``dθ_d/dθ`` (capped at π).

:func:`optimal_new_camera_matrix` chooses ``new_K`` by the rule of
``cv2.getOptimalNewCameraMatrix`` (``docs/undistortion.md``): a 9×9 grid over the image is
undistorted; ``alpha = 0`` scales the inscribed rectangle of the border points to the new
image (every pixel valid), ``alpha = 1`` the circumscribed one (every source pixel kept). With
``undistortion="opencv"`` the grid is undistorted as ``cv2.undistortPoints`` does without
criteria (five fixed-point steps), which reproduces OpenCV's matrix; with ``"exact"`` by
jaxcal's converged Newton, grid points without a preimage left out.

:func:`remap_bilinear` samples an image at a map (``cv2.remap`` with ``INTER_LINEAR`` and
``BORDER_CONSTANT``) in JAX, for where OpenCV is not installed.

Conventions: pixels with OpenCV's pixel-centre convention (``docs/conventions.md``); sizes are
``(width, height)``; maps are ``(height, width)``.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcal._errors import InputError
from jaxcal.models.camera import (
    Camera,
    pixels_to_normalized,
    project,
    undistort_pixels,
)
from jaxcal.models.lens import Division, Fisheye, OpenCV, Pinhole, RationalRadial

__all__ = [
    "OPENCV_UNDISTORT_ITERATIONS",
    "injective_angle",
    "injective_radius",
    "is_radial",
    "map_inverse_error",
    "map_sources",
    "optimal_new_camera_matrix",
    "remap_bilinear",
    "undistort_fixed_point",
    "undistortion_map",
]

#: Steps of OpenCV's fixed-point undistortion when ``cv2.undistortPoints`` gets no criteria.
OPENCV_UNDISTORT_ITERATIONS = 5

# cv2.getOptimalNewCameraMatrix undistorts an N×N grid of the image (getUndistortRectangles)
_GRID = 9

# the fold-over scan: samples in atan(r) and bisection steps
_SCAN_SAMPLES = 1024  # one direction (radial models)
_SCAN_SAMPLES_PER_DIRECTION = 512  # each of _DIRECTIONS (other models)
_BISECTIONS = 44
_DIRECTIONS = 256

# the OpenCV coefficients that are not radial: p1 p2, s1..s4, τx τy
_OPENCV_NON_RADIAL = (2, 3, 8, 9, 10, 11, 12, 13)


# ----------------------------------------------------------------------------- checks


def _size(name: str, size: Any) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected (width, height) in pixels, got {size!r}") from None
    if w <= 0 or h <= 0:
        raise InputError(f"{name}: expected positive (width, height), got {(w, h)}")
    return w, h


def _matrix(name: str, M: Any) -> np.ndarray:
    try:
        M = np.asarray(M, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected a numeric (3, 3) matrix ({exc})") from None
    if M.shape == (3, 4):
        M = M[:, :3]  # a projection matrix P: its left 3×3 block
    if M.shape != (3, 3) or not np.all(np.isfinite(M)):
        raise InputError(f"{name}: expected a finite (3, 3) matrix, got shape {M.shape}")
    if abs(np.linalg.det(M)) < 1e-300:
        raise InputError(f"{name}: expected an invertible matrix, got {M.tolist()}")
    return M


# ----------------------------------------------------------------------------- the map


def map_sources(
    camera: Camera, R: Any, new_K: Any, new_size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Source pixels and rays of every pixel of a new (undistorted, rectified) view.

    The one map builder of jaxcal (:func:`jaxcal.rig.stereo.rectification_maps` uses it too).

    Args:
      camera: the source camera (any jaxcal model).
      R: (3, 3) rotation of the new view (``x_new = R x_cam``; identity to only undistort).
      new_K: (3, 3) camera matrix of the new view (a (3, 4) ``P`` gives its left block).
      new_size: (width, height) of the new view, pixels.

    Returns:
      ``q`` (height, width, 2) float64 source pixels (``project`` of the rays; meaningless where
      a ray is behind a non-fisheye camera), and ``rays`` (height, width, 3) float64, the rays
      ``(new_K R)⁻¹ [u, v, 1]ᵀ`` in the camera frame (not normalised).
    """
    R = _matrix("R", R)
    K = _matrix("new_K", new_K)
    w, h = _size("new_size", new_size)
    q, rays = _sources(camera, jnp.asarray(np.linalg.inv(K @ R)), w, h)
    return np.asarray(q), np.asarray(rays)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _sources(camera: Camera, iR: Array, w: int, h: int) -> tuple[Array, Array]:
    u = jnp.arange(w, dtype=jnp.float64)
    v = jnp.arange(h, dtype=jnp.float64)
    rays = (
        iR[None, None, :, 0] * u[None, :, None]
        + iR[None, None, :, 1] * v[:, None, None]
        + iR[None, None, :, 2]
    )
    return project(camera, rays), rays


def is_radial(camera: Camera) -> bool:
    """Whether the camera's distortion is a function of the radius only (``p_d = L(r)·p``):
    the pinhole, rational/polynomial and division models, the OpenCV model with its tangential,
    prism and tilt coefficients all zero, and the fisheye model (radial in θ)."""
    model = camera.model
    if isinstance(model, (Pinhole, RationalRadial, Division, Fisheye)):
        return True
    if isinstance(model, OpenCV):
        c = np.asarray(camera.coeffs)
        return not np.any(c[[i for i in _OPENCV_NON_RADIAL if i < model.n]] != 0)
    return False


@jax.jit
def _jacobian_det(camera: Camera, p: Array) -> Array:
    """``det D′(p)`` of the distortion at normalised points ``p (..., 2)``."""

    def one(x):
        J = jax.jacfwd(lambda y: camera.model.distort(camera.coeffs, y))(x)
        return J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0]

    return jax.vmap(one)(p.reshape(-1, 2)).reshape(p.shape[:-1])


def injective_radius(
    camera: Camera, r_max: float, n_directions: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Where the distortion of a non-fisheye camera stops being injective, per direction.

    Along the direction ``φ`` from the optical axis, the first normalised undistorted radius
    ``r ≤ r_max`` at which ``det D′(r cos φ, r sin φ) ≤ 0`` (or is not finite: a pole, the
    division model's domain), found on a grid uniform in ``atan r`` (1024 samples for one
    direction, 512 each for more; a band of ``det D′ ≤ 0`` narrower than a step can be missed)
    and refined by bisection (to ~1e-16); ``inf`` where there is none up to ``r_max``.

    Args:
      camera: a camera whose model is not fisheye (use :func:`injective_angle`).
      r_max: the largest radius to examine (normalised, > 0).
      n_directions: directions ``φ_k = 2πk/n`` (default: 1 for a radial distortion,
        :func:`is_radial`, else 256).

    Returns:
      ``phi`` (n,) and ``r_fold`` (n,), float64.
    """
    if isinstance(camera.model, Fisheye):
        raise InputError("injective_radius: the fisheye model folds in θ; use injective_angle")
    n = n_directions or (1 if is_radial(camera) else _DIRECTIONS)
    phi = 2 * np.pi * np.arange(n) / n
    u = np.stack([np.cos(phi), np.sin(phi)], axis=-1)

    def ok(p):
        d = np.asarray(_jacobian_det(camera, jnp.asarray(p)))
        return np.isfinite(d) & (d > 0)

    samples = _SCAN_SAMPLES if n == 1 else _SCAN_SAMPLES_PER_DIRECTION
    t = np.tan(np.linspace(0.0, math.atan(float(r_max)), samples + 1)[1:])
    return phi, _bisect(ok(t[:, None, None] * u[None]), t, lambda r: ok(r[:, None] * u))


def _bisect(ok: np.ndarray, t: np.ndarray, ok_at) -> np.ndarray:
    """The first failure of ``ok (samples, n)`` at the radii ``t``, refined by bisection with
    ``ok_at(r (n,)) -> (n,)``; ``inf`` where every sample is ok."""
    bad = ~ok
    any_bad = bad.any(axis=0)
    if not any_bad.any():
        return np.full(ok.shape[1], np.inf)
    k = np.argmax(bad, axis=0)
    lo = np.where(k > 0, t[np.maximum(k - 1, 0)], 0.0)
    hi = t[k]
    for _ in range(_BISECTIONS):
        mid = 0.5 * (lo + hi)
        good = ok_at(mid)
        lo, hi = np.where(good, mid, lo), np.where(good, hi, mid)
    return np.where(any_bad, hi, np.inf)


def injective_angle(camera: Camera) -> float:
    """The fisheye model's fold-over angle: the first θ in (0, π] where
    ``dθ_d/dθ = 1 + 3k1θ² + 5k2θ⁴ + 7k3θ⁶ + 9k4θ⁸`` reaches 0 (π when it does not), radians."""
    if not isinstance(camera.model, Fisheye):
        raise InputError(f"injective_angle: expected the fisheye model, got {camera.model.name!r}")
    k = np.asarray(camera.coeffs, dtype=np.float64)
    deriv = np.polynomial.Polynomial([1, 0, 3 * k[0], 0, 5 * k[1], 0, 7 * k[2], 0, 9 * k[3]])
    roots = deriv.roots()
    real = roots[np.abs(roots.imag) <= 1e-12 * np.maximum(1.0, np.abs(roots))].real
    real = real[(real > 0) & (real <= np.pi)]
    return float(real.min()) if real.size else float(np.pi)


def on_branch(camera: Camera, rays: np.ndarray) -> np.ndarray:
    """``(...,)`` bool: the rays (..., 3) are on the lens's injective branch: in front of the
    camera and inside its fold-over radius (:func:`injective_radius`, per direction,
    interpolated in the azimuth); for fisheye, the off-axis angle below
    :func:`injective_angle`."""
    rays = np.asarray(rays, np.float64)
    X, Y, Z = rays[..., 0], rays[..., 1], rays[..., 2]
    if isinstance(camera.model, Fisheye):
        return np.arctan2(np.hypot(X, Y), Z) < injective_angle(camera)
    front = Z > 0
    safe = np.where(front, Z, 1.0)
    rad = np.where(front, np.hypot(X / safe, Y / safe), np.inf)
    r_max = float(np.max(np.where(front, rad, 0.0), initial=0.0))
    if not r_max > 0:
        return front
    phi, r_fold = injective_radius(camera, min(r_max, 1e3))
    if not np.isfinite(r_fold).any():
        return front
    if phi.size == 1:
        return rad < r_fold[0]
    big = 4.0 * r_max + 1.0  # "no fold up to r_max": any value above r_max will do
    angle = np.arctan2(Y, X) % (2 * np.pi)
    limit = np.interp(angle, phi, np.minimum(r_fold, big), period=2 * np.pi)
    return front & (rad < limit)


def undistortion_map(
    camera: Camera,
    size: tuple[int, int],
    new_K: Any = None,
    alpha: float = 0.0,
    R: Any = None,
    new_size: tuple[int, int] | None = None,
    *,
    dtype: Any = np.float32,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The undistortion (or rectification) map of an image, and where it is valid.

    For each pixel of the new view, the source pixel to sample (``cv2.remap(image, map_x,
    map_y, ...)``): ``cv2.initUndistortRectifyMap(K, D, R, new_K, new_size, CV_32FC1)`` for the
    OpenCV models, the same construction for every jaxcal model (:func:`map_sources`).

    Args:
      camera: the camera of the source image (any jaxcal model).
      size: (width, height) of the source image, pixels.
      new_K: (3, 3) camera matrix of the new view; default
        ``optimal_new_camera_matrix(camera, size, alpha, new_size)[0]``.
      alpha: free scaling of the default ``new_K`` (0: only valid pixels; 1: every source
        pixel kept); ignored when ``new_K`` is given.
      R: (3, 3) rotation of the new view (``x_new = R x_cam``; a rectifying ``R1``); default
        identity.
      new_size: (width, height) of the new view; default ``size``.
      dtype: of the maps (float32 as OpenCV's; float64 keeps the exact samples).

    Returns:
      ``map_x``, ``map_y`` (height, width) of ``dtype``, source pixel coordinates, and
      ``valid`` (height, width) bool: the pixel has a preimage in the source image — its ray is
      in front of the camera and inside the lens's fold-over boundary
      (:func:`injective_radius`, :func:`injective_angle`), and the sample lies in
      ``[0, W − 1] × [0, H − 1]`` (all four taps of a bilinear interpolation inside the image).
      Invalid samples keep their values (as OpenCV's map has them), NaN and inf aside, which
      become -1 (outside the image).
    """
    w, h = _size("size", size)
    nw, nh = (w, h) if new_size is None else _size("new_size", new_size)
    if new_K is None:
        new_K, _ = optimal_new_camera_matrix(camera, (w, h), alpha, (nw, nh))
    R = np.eye(3) if R is None else R
    q, rays = map_sources(camera, R, new_K, (nw, nh))
    finite = np.all(np.isfinite(q), axis=-1)
    inside = (
        finite & (q[..., 0] >= 0) & (q[..., 0] <= w - 1) & (q[..., 1] >= 0) & (q[..., 1] <= h - 1)
    )
    valid = inside & on_branch(camera, rays)
    q = np.where(finite[..., None], q, -1.0)
    return q[..., 0].astype(dtype), q[..., 1].astype(dtype), valid


def map_inverse_error(
    camera: Camera, map_x: Any, map_y: Any, new_K: Any, R: Any = None, pixels: Any = None
) -> tuple[np.ndarray, np.ndarray]:
    """How far each sample of a map is from belonging to its pixel, by the exact inverse.

    The sample ``(map_x, map_y)`` of the new pixel ``(u, v)`` is unprojected with jaxcal's
    converged undistortion (:func:`jaxcal.models.unproject`, on the lens's injective branch),
    turned by ``R`` and projected with ``new_K``; the error is the distance of that pixel from
    ``(u, v)``. A correct sample gives 0 (up to the inverse's tolerance); a sample beyond a
    fold-over gives the distance to the pixel whose ray it really shows.

    Args:
      camera: the source camera; map_x, map_y: (h, w) samples (any float dtype; computed in
        float64); new_K: (3, 3); R: (3, 3) or None (identity).
      pixels: (..., 2) the new pixels ``(u, v)`` the samples belong to, when ``map_x`` and
        ``map_y`` (then of shape (...)) are a selection of a map; default the whole grid.

    Returns:
      ``error`` (h, w) (or (...)) pixels (inf where the back-projected ray is behind the new
      view) and ``converged`` of the same shape, bool (the undistortion's verdict).
    """
    from jaxcal.models.camera import unproject

    K = _matrix("new_K", new_K)
    R = np.eye(3) if R is None else _matrix("R", R)
    mx = np.asarray(map_x, dtype=np.float64)
    my = np.asarray(map_y, dtype=np.float64)
    q = np.stack([mx, my], axis=-1)
    finite = np.all(np.isfinite(q), axis=-1)
    rays, ok = unproject(camera, jnp.asarray(np.where(finite[..., None], q, 0.0)))
    hom = np.asarray(rays) @ (K @ R).T
    front = hom[..., 2] > 0
    z = np.where(front, hom[..., 2], 1.0)
    if pixels is None:
        h, w = mx.shape
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    else:
        uv = np.asarray(pixels, dtype=np.float64)
        if uv.shape != mx.shape + (2,):
            raise InputError(f"pixels: expected shape {mx.shape + (2,)}, got {uv.shape}")
        u, v = uv[..., 0], uv[..., 1]
    err = np.hypot(hom[..., 0] / z - u, hom[..., 1] / z - v)
    return np.where(front & finite, err, np.inf), np.asarray(ok) & finite


# ----------------------------------------------------------------------------- new camera matrix


def undistort_fixed_point(
    camera: Camera, q: Any, iterations: int = OPENCV_UNDISTORT_ITERATIONS
) -> np.ndarray:
    """OpenCV's approximate undistortion of pixels, for any non-fisheye, untilted jaxcal model.

    The scheme of ``cv2.undistortPoints`` without criteria: ``p ← (p_d − δ(p)) / L(|p|)``
    started at ``p = p_d``, where ``L`` is the model's radial factor and ``δ(p) = D(p) − L·p``
    its non-radial (tangential, prism) part, for ``iterations`` steps; a point where ``1/L``
    turns negative is frozen at ``p_d``, as OpenCV does. Not converged in general (see
    :func:`jaxcal.rig.stereo.undistort_points_fixed_point`, the same scheme on OpenCV's
    coefficient vectors); here only to reproduce OpenCV's choice of a new camera matrix.

    Returns:
      (..., 2) normalised undistorted coordinates, float64.
    """
    if isinstance(camera.model, Fisheye):
        raise InputError("undistort_fixed_point: not defined for the fisheye model")
    return np.asarray(_fixed_point(camera, np.asarray(q, np.float64), int(iterations)))


@functools.partial(jax.jit, static_argnums=2)
def _fixed_point(camera: Camera, q: Array, iterations: int) -> Array:
    model, coeffs = camera.model, camera.coeffs
    p_d = pixels_to_normalized(camera.intrinsics, q)
    p = p_d
    active = jnp.ones(p_d.shape[:-1], dtype=bool)
    for _ in range(iterations):
        L = model.radial_factor(coeffs, jnp.linalg.norm(p, axis=-1))
        active = active & ~(1.0 / L < 0)
        delta = model.distort(coeffs, p) - L[..., None] * p
        p = jnp.where(active[..., None], (p_d - delta) / L[..., None], p_d)
    return p


def _tilted(camera: Camera) -> bool:
    return (
        isinstance(camera.model, OpenCV)
        and camera.model.n == 14
        and bool(np.any(np.asarray(camera.coeffs)[12:] != 0))
    )


def _rectangles(camera: Camera, size, M, undistortion: str):
    """Inscribed and circumscribed rectangles ``(x, y, w, h)`` of the undistorted 9×9 grid over
    ``[0, W − 1] × [0, H − 1]`` (OpenCV's ``getUndistortRectangles``, float32 bounds as
    there), in normalised coordinates or, with ``M`` (3, 3), in the pixels of ``M``."""
    w, h = size
    n = _GRID
    gx = np.arange(n, dtype=np.float64) * (w - 1) / (n - 1)
    gy = np.arange(n, dtype=np.float64) * (h - 1) / (n - 1)
    grid = np.stack(np.meshgrid(gx, gy, indexing="xy"), axis=-1)  # (y, x, 2)
    if undistortion == "opencv":
        p = undistort_fixed_point(camera, grid)
        ok = np.ones((n, n), dtype=bool)
    else:
        res = undistort_pixels(camera, jnp.asarray(grid))
        p, ok = np.asarray(res.p), np.asarray(res.converged)
    if M is not None:
        M = np.asarray(M, dtype=np.float64)
        X = p[..., 0] * M[0, 0] + p[..., 1] * M[0, 1] + M[0, 2]
        Y = p[..., 0] * M[1, 0] + p[..., 1] * M[1, 1] + M[1, 2]
        W = p[..., 0] * M[2, 0] + p[..., 1] * M[2, 1] + M[2, 2]
        p = np.stack([X / W, Y / W], axis=-1)
    ok = ok & np.all(np.isfinite(p), axis=-1)
    px, py = p[..., 0], p[..., 1]
    borders = (px[:, 0][ok[:, 0]], py[0, :][ok[0, :]], px[:, -1][ok[:, -1]], py[-1, :][ok[-1, :]])
    if not ok.any() or any(b.size == 0 for b in borders):
        raise InputError(
            f"optimal_new_camera_matrix: a side of the {w}x{h} image has no point with a "
            "preimage (the lens map cannot reach it: a fold-over inside the image); give new_K"
        )
    f32 = np.float32
    ix0, iy0 = f32(borders[0].max()), f32(borders[1].max())
    ix1, iy1 = f32(borders[2].min()), f32(borders[3].min())
    ox0, oy0 = f32(px[ok].min()), f32(py[ok].min())
    ox1, oy1 = f32(px[ok].max()), f32(py[ok].max())
    d = np.float64
    inner = (d(ix0), d(iy0), d(ix1) - d(ix0), d(iy1) - d(iy0))
    outer = (d(ox0), d(oy0), d(ox1) - d(ox0), d(oy1) - d(oy0))
    return inner, outer


def _clip_roi(x: int, y: int, w: int, h: int, size) -> tuple[int, int, int, int]:
    """``Rect(x, y, w, h) & Rect(0, 0, W, H)`` (OpenCV's rectangle intersection)."""
    ax, ay = max(x, 0), max(y, 0)
    bx, by = min(x + w, size[0]), min(y + h, size[1])
    if bx <= ax or by <= ay:
        return (0, 0, 0, 0)
    return (ax, ay, bx - ax, by - ay)


def _round(v: float) -> int:
    """OpenCV's ``cvRound`` (to nearest, ties to even)."""
    return int(np.rint(v))


def optimal_new_camera_matrix(
    camera: Camera,
    size: tuple[int, int],
    alpha: float = 0.0,
    new_size: tuple[int, int] | None = None,
    center_principal_point: bool = False,
    *,
    undistortion: str | None = None,
) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """The new camera matrix of an undistorted view: ``cv2.getOptimalNewCameraMatrix``'s rule.

    A 9×9 grid over ``[0, W − 1] × [0, H − 1]`` is undistorted. Without
    ``center_principal_point``, ``(fx0, fy0, cx0, cy0)`` map the inscribed rectangle of the
    grid's border points onto ``[0, W' − 1] × [0, H' − 1]`` and ``(fx1, …)`` the circumscribed
    rectangle of all points; the result interpolates them, ``(1 − alpha)·0 + alpha·1``. With
    it, the principal point is the new image's centre ``((W' − 1)/2, (H' − 1)/2)`` (as OpenCV
    5.1 has it) and one scale ``s`` (likewise interpolated) multiplies both focal lengths.
    Skew is kept.

    Args:
      camera: the camera (any jaxcal model).
      size: (width, height) of the source image.
      alpha: 0 (every new pixel has a source pixel) … 1 (every source pixel is kept).
      new_size: (width, height) of the new view; default ``size``.
      center_principal_point: as OpenCV's ``centerPrincipalPoint``.
      undistortion: how the grid is undistorted: ``"opencv"`` (OpenCV's five fixed-point steps,
        :func:`undistort_fixed_point`: the matrix of ``cv2.getOptimalNewCameraMatrix`` for the
        OpenCV models), or ``"exact"`` (:func:`jaxcal.models.undistort_pixels`; grid points
        without a converged preimage are left out). Default: ``"opencv"`` for the pinhole and
        untilted OpenCV models, ``"exact"`` for the others, for which OpenCV has no such
        function (``cv2.fisheye`` has another rule, ``estimateNewCameraMatrixForUndistortRectify``).

    Returns:
      ``new_K`` (3, 3) float64 and the valid-pixel rectangle ``(x, y, width, height)`` (ints,
      OpenCV's ``validPixROI``: inside it every pixel of the new view has a source pixel).

    Raises:
      InputError: bad size or alpha, ``"opencv"`` asked for a fisheye or tilted model, or a
        side of the image without any point that has a preimage.
    """
    w, h = _size("size", size)
    nw, nh = (w, h) if new_size is None else _size("new_size", new_size)
    alpha = float(alpha)
    if not math.isfinite(alpha):
        raise InputError(f"alpha: expected a finite number (0..1), got {alpha}")
    if undistortion is None:
        opencv_like = isinstance(camera.model, (OpenCV, Pinhole)) and not _tilted(camera)
        undistortion = "opencv" if opencv_like else "exact"
    if undistortion not in ("opencv", "exact"):
        raise InputError(f"undistortion: expected 'opencv' or 'exact', got {undistortion!r}")
    if undistortion == "opencv" and (isinstance(camera.model, Fisheye) or _tilted(camera)):
        raise InputError(
            f"undistortion='opencv': OpenCV's fixed-point scheme is not defined here for model "
            f"{camera.model.name!r}{' with a tilt' if _tilted(camera) else ''}; use 'exact'"
        )
    K = np.asarray(camera.K, dtype=np.float64)
    M = K.copy()
    if center_principal_point:
        cx0, cy0 = K[0, 2], K[1, 2]
        cx, cy = (nw - 1) * 0.5, (nh - 1) * 0.5  # OpenCV 5.1 (4.x: nw/2, nh/2)
        inner, outer = _rectangles(camera, (w, h), K, undistortion)

        def scale(rect, pick):
            x, y, rw, rh = rect
            return pick(cx / (cx0 - x), cy / (cy0 - y), cx / (x + rw - cx0), cy / (y + rh - cy0))

        s = scale(inner, max) * (1 - alpha) + scale(outer, min) * alpha
        M[0, 0] *= s
        M[1, 1] *= s
        M[0, 2], M[1, 2] = cx, cy
        x, y, rw, rh = inner
        ix, iy, iw, ih = (x - cx0) * s + cx, (y - cy0) * s + cy, rw * s, rh * s
        roi = _clip_roi(math.ceil(ix), math.ceil(iy), math.floor(iw), math.floor(ih), (nw, nh))
        return M, roi
    inner, outer = _rectangles(camera, (w, h), None, undistortion)
    fx0, fy0 = (nw - 1) / inner[2], (nh - 1) / inner[3]
    cx0, cy0 = -fx0 * inner[0], -fy0 * inner[1]
    fx1, fy1 = (nw - 1) / outer[2], (nh - 1) / outer[3]
    cx1, cy1 = -fx1 * outer[0], -fy1 * outer[1]
    M[0, 0] = fx0 * (1 - alpha) + fx1 * alpha
    M[1, 1] = fy0 * (1 - alpha) + fy1 * alpha
    M[0, 2] = cx0 * (1 - alpha) + cx1 * alpha
    M[1, 2] = cy0 * (1 - alpha) + cy1 * alpha
    inner, _ = _rectangles(camera, (w, h), M, undistortion)
    roi = _clip_roi(*(_round(v) for v in inner), (nw, nh))
    return M, roi


# ----------------------------------------------------------------------------- remapping


@jax.jit
def _remap(image: Array, map_x: Array, map_y: Array, border: Array) -> Array:
    h, w = image.shape[:2]
    img = image.reshape(h, w, -1).astype(jnp.float64)
    mx = jnp.where(jnp.isfinite(map_x), map_x, -2.0).astype(jnp.float64)
    my = jnp.where(jnp.isfinite(map_y), map_y, -2.0).astype(jnp.float64)
    x0, y0 = jnp.floor(mx), jnp.floor(my)
    ax, ay = (mx - x0)[..., None], (my - y0)[..., None]
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)

    def tap(xi, yi):
        inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        v = img[jnp.clip(yi, 0, h - 1), jnp.clip(xi, 0, w - 1)]
        return jnp.where(inside[..., None], v, border)

    top = tap(x0, y0) * (1 - ax) + tap(x0 + 1, y0) * ax
    bottom = tap(x0, y0 + 1) * (1 - ax) + tap(x0 + 1, y0 + 1) * ax
    return top * (1 - ay) + bottom * ay


def remap_bilinear(image: Any, map_x: Any, map_y: Any, border_value: float = 0.0) -> np.ndarray:
    """Sample ``image`` at ``(map_x, map_y)`` by bilinear interpolation, in JAX.

    ``cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
    borderValue=border_value)``: each output pixel blends the four pixels around its sample,
    a tap outside the image counting as ``border_value``; NaN samples give ``border_value``.
    The weights are exact (OpenCV quantises them to 1/32 pixel), so the two differ by up to
    about one grey level on 8-bit images.

    Args:
      image: (H, W) or (H, W, C) array (integer or floating).
      map_x, map_y: (h, w) source coordinates, pixels.
      border_value: the value outside the image.

    Returns:
      (h, w) or (h, w, C) array of ``image``'s dtype (integers rounded to nearest, saturated).
    """
    image = np.asarray(image)
    map_x, map_y = np.asarray(map_x), np.asarray(map_y)
    if image.ndim not in (2, 3):
        raise InputError(f"image: expected (H, W) or (H, W, C), got shape {image.shape}")
    if map_x.shape != map_y.shape or map_x.ndim != 2:
        raise InputError(
            f"map_x, map_y: expected two (h, w) maps, got {map_x.shape}, {map_y.shape}"
        )
    out = np.asarray(
        _remap(
            jnp.asarray(image),
            jnp.asarray(map_x),
            jnp.asarray(map_y),
            jnp.asarray(float(border_value)),
        )
    )
    out = out.reshape(map_x.shape + image.shape[2:])
    if np.issubdtype(image.dtype, np.integer):
        info = np.iinfo(image.dtype)
        return np.clip(np.rint(out), info.min, info.max).astype(image.dtype)
    return out.astype(image.dtype)
