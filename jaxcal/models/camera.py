"""The camera: intrinsics, a lens model and its coefficients; projection and its inverses.

``Camera`` is a pytree (a frozen dataclass registered with ``jax.tree_util``; no equinox import
on the command line's path) whose lens model is a static field: the model's
configuration decides the traced program, the intrinsics and coefficients are traced. All
functions here broadcast over leading axes ``(...)`` of the points; to batch over cameras,
``jax.vmap`` over a stacked ``Camera``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcal._errors import InputError
from jaxcal.models._safe import safe_norm
from jaxcal.models.lens import Fisheye, LensModel
from jaxcal.models.undistort import DEFAULT_MAX_ITER, DEFAULT_TOL, UndistortResult
from jaxcal.models.undistort_batch import solve_distortion_batch, solve_theta_batch


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated camera.

    Attributes:
      intrinsics: (5,) ``fx, fy, cx, cy, s`` in pixels (``s`` = skew, ``K[0, 1]``).
      coeffs: (model.n_coeffs,) distortion coefficients in the model's order
        (``docs/conventions.md``).
      model: the lens model (static).
    """

    intrinsics: Array
    coeffs: Array
    model: LensModel = dataclasses.field(metadata={"static": True})

    @property
    def K(self) -> Array:
        """The 3×3 camera matrix."""
        return intrinsics_to_matrix(self.intrinsics)


def intrinsics_to_matrix(intrinsics: Array) -> Array:
    """``(fx, fy, cx, cy, s)`` → the 3×3 matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``
    (NumPy in, NumPy out: host code builds it without a JAX dispatch)."""
    xp = np if isinstance(intrinsics, np.ndarray) else jnp
    intrinsics = xp.asarray(intrinsics, xp.float64)
    fx, fy, cx, cy, s = (intrinsics[..., i] for i in range(5))
    z, o = xp.zeros_like(fx), xp.ones_like(fx)
    return xp.stack(
        [xp.stack([fx, s, cx], -1), xp.stack([z, fy, cy], -1), xp.stack([z, z, o], -1)], -2
    )


def make_camera(
    model: LensModel,
    K: Array | np.ndarray | None = None,
    coeffs: Array | np.ndarray | None = None,
    *,
    intrinsics: Array | np.ndarray | None = None,
) -> Camera:
    """Build a validated :class:`Camera` from a 3×3 matrix ``K`` or an ``intrinsics`` vector.

    Raises:
      InputError: wrong shapes, non-finite values, non-positive focal lengths, or a
        coefficient vector whose length does not match the model.
      TypeError: ``model`` is not a :class:`LensModel`.
    """
    if not isinstance(model, LensModel):
        raise TypeError(f"model: expected a jaxcal LensModel, got {type(model).__name__}")
    if (K is None) == (intrinsics is None):
        raise InputError("make_camera: give exactly one of K (3x3) or intrinsics (5,)")
    if K is not None:
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise InputError(f"K: expected shape (3, 3), got {K.shape}")
        if np.all(np.isfinite(K)) and not (
            K[1, 0] == 0 and K[2, 0] == 0 and K[2, 1] == 0 and K[2, 2] == 1
        ):
            raise InputError(
                "K: expected an upper-triangular camera matrix with K[2, 2] = 1 "
                f"(rows [fx, s, cx], [0, fy, cy], [0, 0, 1]), got {K.tolist()}"
            )
        intr = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]])
    else:
        intr = np.asarray(intrinsics, dtype=np.float64)
        if intr.shape != (5,):
            raise InputError(
                f"intrinsics: expected shape (5,) (fx, fy, cx, cy, s), got {intr.shape}"
            )
    arg = "K" if K is not None else "intrinsics"
    if not np.all(np.isfinite(intr)):
        raise InputError(f"{arg}: expected finite values, got {intr.tolist()}")
    if intr[0] <= 0 or intr[1] <= 0:
        raise InputError(
            f"{arg}: expected focal lengths fx > 0 and fy > 0, got fx={intr[0]}, fy={intr[1]}"
        )
    c = np.zeros(model.n_coeffs) if coeffs is None else np.asarray(coeffs, dtype=np.float64).ravel()
    if c.shape != (model.n_coeffs,):
        raise InputError(
            f"coeffs: model {model.name!r} takes {model.n_coeffs} coefficients "
            f"({' '.join(model.coeff_names)}), got {c.shape[0]}"
        )
    if not np.all(np.isfinite(c)):
        raise InputError(f"coeffs: expected finite values, got {c.tolist()}")
    return Camera(jnp.asarray(intr), jnp.asarray(c), model)


def _check_points(name: str, x: Array, last: int) -> Array:
    x = jnp.asarray(x)
    if x.ndim < 1 or x.shape[-1] != last:
        raise InputError(f"{name}: expected shape (..., {last}), got {tuple(x.shape)}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float64)
    if not isinstance(x, jax.core.Tracer):
        finite = np.isfinite(np.asarray(x))
        if not finite.all():
            first = tuple(int(i) for i in np.argwhere(~finite)[0])
            raise InputError(
                f"{name}: expected finite values, got {int((~finite).sum())} NaN/inf "
                f"entries (first at index {first})"
            )
    return x.astype(jnp.float64)


def normalized_to_pixels(intrinsics: Array, p_d: Array) -> Array:
    """Normalised distorted coordinates (..., 2) → pixels (..., 2)."""
    intrinsics, p_d = jnp.asarray(intrinsics, jnp.float64), jnp.asarray(p_d, jnp.float64)
    fx, fy, cx, cy, s = (intrinsics[i] for i in range(5))
    x, y = p_d[..., 0], p_d[..., 1]
    return jnp.stack([fx * x + s * y + cx, fy * y + cy], axis=-1)


def pixels_to_normalized(intrinsics: Array, q: Array) -> Array:
    """Pixels (..., 2) → normalised distorted coordinates (..., 2) (inverse of ``K``)."""
    intrinsics, q = jnp.asarray(intrinsics, jnp.float64), jnp.asarray(q, jnp.float64)
    fx, fy, cx, cy, s = (intrinsics[i] for i in range(5))
    y = (q[..., 1] - cy) / fy
    x = (q[..., 0] - cx - s * y) / fx
    return jnp.stack([x, y], axis=-1)


def project(camera: Camera, p_cam: Array) -> Array:
    """Project points in the camera frame to pixels.

    Args:
      camera: the camera.
      p_cam: (..., 3) points in the camera frame (any unit; Z > 0 in front of the camera, and
        for the fisheye model any direction off the optical axis up to 180°).

    Returns:
      (..., 2) pixels, OpenCV's pixel-centre convention (``docs/conventions.md``).
    """
    p_cam = _check_points("p_cam", p_cam, 3)
    return normalized_to_pixels(camera.intrinsics, camera.model.distort_ray(camera.coeffs, p_cam))


def distort(camera: Camera, p: Array) -> Array:
    """Normalised undistorted (..., 2) → normalised distorted (..., 2) coordinates."""
    p = _check_points("p", p, 2)
    return camera.model.distort(camera.coeffs, p)


def undistort(
    camera: Camera,
    p_d: Array,
    max_iter: int = DEFAULT_MAX_ITER,
    tol: float = DEFAULT_TOL,
) -> UndistortResult:
    """Normalised distorted (..., 2) → normalised undistorted coordinates, with a verdict.

    Solves ``D(p) = p_d`` per point: a few Newton steps from a fitted inverse of the radial
    part, the safeguarded solver of :mod:`jaxcal.models.undistort` for the points they do not
    settle (:mod:`jaxcal.models.undistort_batch`, ``docs/undistortion.md``). Differentiable
    with respect to ``p_d`` and the camera by implicit differentiation.

    Returns:
      :class:`UndistortResult` with ``p`` (..., 2), ``converged`` (...,), ``residual`` (...,)
      and ``iterations`` (...,).
    """
    p_d = _check_points("p_d", p_d, 2)
    return _undistort_flat(camera, p_d, max_iter, tol)


# Jitted (cached per lens model and shape; max_iter and tol are traced) so that an eager call
# does not re-trace the solver each time. The batched solver (fitted start, fixed Newton
# steps, the safeguarded solver as fallback) is in jaxcal.models.undistort_batch.
@jax.jit
def _undistort_flat(camera: Camera, p_d: Array, max_iter: int, tol: float) -> UndistortResult:
    shape = p_d.shape[:-1]
    flat = p_d.reshape(-1, 2)
    model, coeffs = camera.model, camera.coeffs
    if isinstance(model, Fisheye):
        # safe_norm with the two squares added element-wise: XLA on the CPU runs a reduction
        # over an axis of 2 as a generic kernel, the slowest loop of this program on 10^6 points
        sq = flat[:, 0] * flat[:, 0] + flat[:, 1] * flat[:, 1]
        rd = jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)
        theta, conv, res, it = solve_theta_batch(model.theta_d, coeffs, rd, max_iter, tol)
        nz = rd > 0
        scale = jnp.where(nz, jnp.tan(theta) / jnp.where(nz, rd, 1.0), 1.0)
        out = UndistortResult(flat * scale[:, None], conv & (theta < 0.5 * jnp.pi), res, it)
    else:
        out = UndistortResult(*solve_distortion_batch(model, coeffs, flat, max_iter, tol))
    return jax.tree.map(lambda a: a.reshape(shape + a.shape[1:]), out)


def undistort_pixels(
    camera: Camera, q: Array, max_iter: int = DEFAULT_MAX_ITER, tol: float = DEFAULT_TOL
) -> UndistortResult:
    """Pixels (..., 2) → normalised undistorted coordinates (..., 2), with a verdict.

    The equivalent of ``cv2.undistortPoints(q, K, dist)`` (without ``R``, ``P``), except that
    non-converged points are flagged.
    """
    q = _check_points("q", q, 2)
    return _undistort_pixels_flat(camera, q, max_iter, tol)


# K⁻¹ inside the compiled program: run eagerly, each of its element-wise operations is one
# more pass over the points (on 10^6 points, as long as the undistortion itself)
@jax.jit
def _undistort_pixels_flat(camera: Camera, q: Array, max_iter: int, tol: float) -> UndistortResult:
    return _undistort_flat(camera, pixels_to_normalized(camera.intrinsics, q), max_iter, tol)


def unproject(
    camera: Camera, q: Array, max_iter: int = DEFAULT_MAX_ITER, tol: float = DEFAULT_TOL
) -> tuple[Array, Array]:
    """Pixels (..., 2) → unit rays (..., 3) in the camera frame, and the ``converged`` flags.

    For the fisheye model the ray is built from the angle θ directly, so it is valid past 90°
    off axis, where no normalised (``Z = 1``) point exists.
    """
    q = _check_points("q", q, 2)
    p_d = pixels_to_normalized(camera.intrinsics, q)
    if isinstance(camera.model, Fisheye):
        rays, ok = _unproject_fisheye_flat(camera.coeffs, p_d.reshape(-1, 2), max_iter, tol)
        return rays.reshape(p_d.shape[:-1] + (3,)), ok.reshape(p_d.shape[:-1])
    res = _undistort_flat(camera, p_d, max_iter, tol)
    ones = jnp.ones(res.p.shape[:-1] + (1,), res.p.dtype)
    h = jnp.concatenate([res.p, ones], axis=-1)
    return h / jnp.linalg.norm(h, axis=-1, keepdims=True), res.converged


@jax.jit
def _unproject_fisheye_flat(
    coeffs: Array, p_d: Array, max_iter: int, tol: float
) -> tuple[Array, Array]:
    rd = safe_norm(p_d)
    nz = rd > 0
    theta, conv, _, _ = solve_theta_batch(Fisheye.theta_d, coeffs, rd, max_iter, tol)
    direction = jnp.where(nz[:, None], p_d / jnp.where(nz, rd, 1.0)[:, None], 0.0)
    ray = jnp.concatenate([jnp.sin(theta)[:, None] * direction, jnp.cos(theta)[:, None]], -1)
    return ray, conv & (theta < jnp.pi)
