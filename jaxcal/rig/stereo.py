"""Stereo products of a calibrated camera pair: E, F, rectification, rectification maps, files.

A stereo pair is camera 1 (left, the reference) and camera 2 (right) with

    x_2 = R x_1 + T          (R = R_right_left, T = t_right_left; OpenCV's stereoCalibrate R, T)

for a point with coordinates ``x_1`` in camera 1's frame and ``x_2`` in camera 2's frame
(``docs/conventions.md``: ``T_a_b`` maps frame b to frame a). Lengths are in the unit of ``T``
(metres for the bundled sets), image coordinates in pixels with OpenCV's pixel-centre convention.

What is here (see ``docs/rig_stereo.md``):

- :func:`essential_fundamental`: ``E = [T]ₓ R`` and ``F = K2⁻ᵀ E K1⁻¹`` scaled to ``F[2, 2] = 1``,
  as ``cv2.stereoCalibrate`` returns them.
- :func:`stereo_rectify`: the rectifying rotations ``R1``, ``R2``, the rectified projection
  matrices ``P1``, ``P2``, the disparity-to-depth matrix ``Q`` and the valid regions, by the
  algorithm of ``cv2.stereoRectify`` (Bouguet's method, as described in OpenCV's documentation
  of ``stereoRectify`` and in Bradski & Kaehler (2008) "Learning OpenCV", chapter 12; the idea of
  rotating both cameras to a common orientation whose x axis is the baseline is that of Fusiello,
  Trucco & Verri (2000) "A compact algorithm for rectification of stereo pairs"). It reproduces
  OpenCV 5.1's numbers, including OpenCV's five-step fixed-point undistortion of the image
  corners (:func:`undistort_points_fixed_point`), which is not jaxcal's exact undistortion.
  :func:`fisheye_stereo_rectify` does the same for fisheye pairs as
  ``cv2.fisheye.stereoRectify``, and :func:`rectify_pair` picks one of the two for two jaxcal
  calibrations or cameras.
- :func:`rectification_maps`: the ``map_x``, ``map_y`` of ``cv2.initUndistortRectifyMap`` for any
  jaxcal lens model (fisheye included), and :func:`rectify_points` / :func:`vertical_disparity`
  to measure how well a rectification aligns corresponding points (exact undistortion).
- :func:`write_stereo_yaml` / :func:`read_stereo_yaml`: an OpenCV ``FileStorage`` YAML file with
  the names of OpenCV's ``stereo_calib`` sample (``M1 D1 M2 D2 R T R1 R2 P1 P2 Q``) plus ``E``,
  ``F``, ``image_width`` and ``image_height``.

Everything but the maps and :func:`rectify_points` is host-side NumPy float64.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxcal._errors import InputError
from jaxcal.geometry import so3
from jaxcal.io.calibration_files import _matrix, read_opencv_yaml
from jaxcal.models import Camera, Fisheye, OpenCV, Pinhole, unproject
from jaxcal.models.undistort_map import map_sources

__all__ = [
    "ZERO_DISPARITY",
    "StereoRectification",
    "essential_fundamental",
    "fisheye_stereo_rectify",
    "read_stereo_yaml",
    "rectification_maps",
    "rectify_pair",
    "rectify_points",
    "stereo_rectify",
    "undistort_points_fixed_point",
    "vertical_disparity",
    "write_stereo_yaml",
]

#: ``cv2.CALIB_ZERO_DISPARITY``: give both rectified views the same principal point.
ZERO_DISPARITY = 1024

#: Iterations of OpenCV's fixed-point undistortion when ``undistortPoints`` gets no criteria.
OPENCV_UNDISTORT_ITERATIONS = 5

# OpenCV distortion vector lengths: none, k1 k2 p1 p2, + k3, + k4 k5 k6, + s1..s4, + τx τy
_OPENCV_COUNTS = (0, 4, 5, 8, 12, 14)

# getUndistortRectangles samples an N×N grid of the image
_GRID = 9

# the order of the matrices in a stereo YAML file (OpenCV's stereo_calib sample, plus E and F)
_YAML_MATRICES = ("M1", "D1", "M2", "D2", "R", "T", "E", "F", "R1", "R2", "P1", "P2", "Q")


class StereoRectification(NamedTuple):
    """The result of :func:`stereo_rectify` (``cv2.stereoRectify``'s outputs).

    Attributes:
      R1, R2: (3, 3) rectifying rotations: ``x_rect1 = R1 x_1``, ``x_rect2 = R2 x_2``
        (``R_rect1_cam1``, ``R_rect2_cam2``).
      P1, P2: (3, 4) projection matrices of the rectified views, both acting on points in the
        rectified frame of camera 1: ``P1 = [K' | 0]``, ``P2 = [K' | K'·b]`` with ``b`` the
        baseline along the x axis (horizontal rigs) or the y axis (vertical rigs), ``K'`` the
        common rectified camera matrix (focal length ``f``, pixels).
      Q: (4, 4) disparity-to-depth matrix: ``[X Y Z W]ᵀ = Q [u v d 1]ᵀ`` (``d`` = disparity in
        pixels) gives the point ``(X, Y, Z)/W`` in the rectified frame of camera 1.
      roi1, roi2: ``(x, y, width, height)`` of the region of each rectified image in which
        every pixel comes from inside the source image (ints, pixels); None from
        :func:`fisheye_stereo_rectify`.
    """

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    roi1: tuple[int, int, int, int] | None
    roi2: tuple[int, int, int, int] | None


# ----------------------------------------------------------------------------- checks


def _array(name: str, a: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected a numeric array of shape {shape} ({exc})") from None
    if a.size == math.prod(shape) and a.shape != shape and len(shape) == 1:
        a = a.reshape(shape)  # a (3, 1) or (1, 3) translation
    if a.shape != shape:
        raise InputError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name}: expected finite values, got {a.tolist()}")
    return a


def _camera_matrix(name: str, K: Any) -> np.ndarray:
    K = _array(name, K, (3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(
            f"{name}: expected fx = K[0, 0] > 0 and fy = K[1, 1] > 0, got {K.tolist()}"
        )
    return K


def _opencv_coeffs(name: str, D: Any) -> np.ndarray:
    """An OpenCV distortion vector (0, 4, 5, 8, 12 or 14 values) padded to 14 values."""
    try:
        d = np.zeros(0) if D is None else np.asarray(D, dtype=np.float64).ravel()
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected OpenCV distortion coefficients ({exc})") from None
    if d.size not in _OPENCV_COUNTS:
        raise InputError(
            f"{name}: expected 0, 4, 5, 8, 12 or 14 OpenCV distortion coefficients "
            f"(k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]]), got {d.size}"
        )
    if not np.all(np.isfinite(d)):
        raise InputError(f"{name}: expected finite values, got {d.tolist()}")
    if d.size == 14 and np.any(d[12:] != 0):
        raise InputError(
            f"{name}: the tilted-sensor coefficients tx, ty = {d[12:].tolist()} are not supported "
            "by jaxcal's stereo rectification (only zero tilt)"
        )
    return np.concatenate([d, np.zeros(14 - d.size)])


def _size(name: str, size: Any, allow_zero: bool = False) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected (width, height) in pixels, got {size!r}") from None
    if not ((w > 0 and h > 0) or (allow_zero and w * h == 0 and w >= 0 and h >= 0)):
        raise InputError(f"{name}: expected positive (width, height), got {(w, h)}")
    return w, h


# ----------------------------------------------------------------------------- E and F


def essential_fundamental(K1: Any, K2: Any, R: Any, T: Any) -> tuple[np.ndarray, np.ndarray]:
    """The essential and fundamental matrices of a calibrated pair, as ``cv2.stereoCalibrate``.

    ``E = [T]ₓ R`` (so ``x_2ᵀ E x_1 = 0`` for normalised homogeneous points of one 3-D point) and
    ``F = K2⁻ᵀ E K1⁻¹`` (``q_2ᵀ F q_1 = 0`` for pixels ``(u, v, 1)``), ``F`` divided by ``F[2, 2]``
    unless that is zero (OpenCV's normalisation; ``E`` is not normalised and carries the unit
    of ``T``). Hartley & Zisserman (2004) "Multiple View Geometry", section 9.6.

    Args:
      K1, K2: (3, 3) camera matrices of camera 1 (left) and camera 2 (right), pixels.
      R: (3, 3) ``R_right_left``.
      T: (3,) ``t_right_left`` (a (3, 1) column is accepted).

    Returns:
      ``E`` (3, 3) and ``F`` (3, 3), float64.
    """
    K1, K2 = _camera_matrix("K1", K1), _camera_matrix("K2", K2)
    R, T = _array("R", R, (3, 3)), _array("T", T, (3,))
    E = np.asarray(so3.hat(T)) @ R
    F = np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)
    if F[2, 2] != 0:
        F = F / F[2, 2]
    return E, F


# ----------------------------------------------------------------------------- undistortion


def undistort_points_fixed_point(
    q: Any,
    K: Any,
    D: Any,
    R: Any = None,
    P: Any = None,
    iterations: int = OPENCV_UNDISTORT_ITERATIONS,
) -> np.ndarray:
    """OpenCV's approximate undistortion (``cv2.undistortPoints`` without criteria).

    The fixed-point scheme ``p ← (p_d − δ(p)) / L(p)`` (``L`` the radial factor, ``δ`` the
    tangential and thin-prism terms of ``docs/conventions.md``), started at ``p = p_d`` and
    stopped after ``iterations`` steps (OpenCV's default is 5), or frozen at ``p_d`` where
    ``1/L`` turns negative, as OpenCV does. It is *not* converged in general (far from the
    centre of a strongly distorted lens it is off by pixels); it is here only to reproduce
    OpenCV's rectification. For an exact, checked undistortion use
    :func:`jaxcal.models.undistort_pixels`.

    Args:
      q: (..., 2) pixels.
      K: (3, 3) camera matrix (its skew ``K[0, 1]`` is ignored, as by OpenCV).
      D: OpenCV distortion coefficients (0, 4, 5, 8, 12 or 14; zero tilt only).
      R: optional (3, 3) rotation (or homography) applied to the undistorted ray.
      P: optional (3, 3) or (3, 4) new camera matrix (its left 3×3 block is used).
      iterations: fixed-point steps.

    Returns:
      (..., 2): normalised undistorted coordinates, or, with ``R``/``P``,
      ``dehomogenise(P[:, :3] R [x, y, 1]ᵀ)``; float64.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.ndim < 1 or q.shape[-1] != 2:
        raise InputError(f"q: expected shape (..., 2), got {q.shape}")
    K, k = _camera_matrix("K", K), _opencv_coeffs("D", D)
    x0 = (q[..., 0] - K[0, 2]) * (1.0 / K[0, 0])
    y0 = (q[..., 1] - K[1, 2]) * (1.0 / K[1, 1])
    x, y = x0, y0
    active = np.ones(x0.shape, dtype=bool)
    for _ in range(int(iterations)):
        r2 = x * x + y * y
        num = 1 + ((k[7] * r2 + k[6]) * r2 + k[5]) * r2
        den = 1 + ((k[4] * r2 + k[1]) * r2 + k[0]) * r2
        icdist = num / den
        active = active & ~(icdist < 0)  # OpenCV gives up on such a point and keeps p_d
        dx = 2 * k[2] * x * y + k[3] * (r2 + 2 * x * x) + k[8] * r2 + k[9] * r2 * r2
        dy = k[2] * (r2 + 2 * y * y) + 2 * k[3] * x * y + k[10] * r2 + k[11] * r2 * r2
        x = np.where(active, (x0 - dx) * icdist, x0)
        y = np.where(active, (y0 - dy) * icdist, y0)
    M = np.eye(3)
    if R is not None:
        M = _array("R", R, (3, 3))
    if P is not None:
        P = np.asarray(P, dtype=np.float64)
        if P.shape not in ((3, 3), (3, 4)):
            raise InputError(f"P: expected shape (3, 3) or (3, 4), got {P.shape}")
        M = P[:, :3] @ M
    if R is None and P is None:
        return np.stack([x, y], axis=-1)
    w = 1.0 / (M[2, 0] * x + M[2, 1] * y + M[2, 2])
    xx = (M[0, 0] * x + M[0, 1] * y + M[0, 2]) * w
    yy = (M[1, 0] * x + M[1, 1] * y + M[1, 2]) * w
    return np.stack([xx, yy], axis=-1)


# ----------------------------------------------------------------------------- rectification


def _rectified_centre(K, D, R_k, fc: float, width: int, height: int) -> np.ndarray:
    """The principal point that centres the image of camera k in its rectified view.

    The four image corners (as float32, like OpenCV) are undistorted (fixed point), rotated by
    ``R_k`` and projected with focal length ``fc`` about (0, 0) (float32 results); the
    principal point moves their mean to the image centre ``((W − 1)/2, (H − 1)/2)``.
    """
    corners = np.array(
        [[0, 0], [width - 1, 0], [0, height - 1], [width - 1, height - 1]], dtype=np.float32
    )
    p = undistort_points_fixed_point(corners.astype(np.float64), K, D).astype(np.float32)
    X = np.concatenate([p, np.ones((4, 1), np.float32)], axis=1).astype(np.float64) @ R_k.T
    z = np.where(X[:, 2] != 0, 1.0 / np.where(X[:, 2] != 0, X[:, 2], 1.0), 1.0)
    proj = (fc * X[:, :2] * z[:, None]).astype(np.float32).astype(np.float64)
    mean = proj.mean(axis=0)
    return np.array([(width - 1) / 2 - mean[0], (height - 1) / 2 - mean[1]])


def _undistort_rectangles(K, D, R_k, P_k, width: int, height: int):
    """Inscribed and circumscribed rectangles ``(x, y, width, height)`` of the rectified image of
    a 9×9 grid over ``[0, W − 1] × [0, H − 1]`` (OpenCV's ``getUndistortRectangles``): the
    inner one is bounded by the grid's border rows and columns, the outer one by all points."""
    n = _GRID
    gx = np.arange(n, dtype=np.float64) * (width - 1) / (n - 1)
    gy = np.arange(n, dtype=np.float64) * (height - 1) / (n - 1)
    grid = np.stack(np.meshgrid(gx, gy, indexing="xy"), axis=-1)  # (y, x, 2)
    p = undistort_points_fixed_point(grid, K, D, R_k, P_k)
    px, py = p[..., 0], p[..., 1]
    x0, y0, x1, y1 = px[:, 0].max(), py[0, :].max(), px[:, -1].min(), py[-1, :].min()
    inner = (x0, y0, x1 - x0, y1 - y0)
    x0, y0, x1, y1 = px.min(), py.min(), px.max(), py.max()
    return inner, (x0, y0, x1 - x0, y1 - y0)


def _scale(alpha: float, rects, centres0, centres, new_size) -> float:
    """OpenCV's free scaling: ``s0`` makes the inscribed rectangles fill the new images
    (alpha = 0: only valid pixels), ``s1`` makes the circumscribed ones fit (alpha = 1: every
    source pixel kept); ``s = (1 − alpha) s0 + alpha s1``."""
    W, H = new_size
    s0, s1 = -math.inf, math.inf
    for (inner, outer), (cx0, cy0), (cx, cy) in zip(rects, centres0, centres, strict=True):
        for rect, pick in ((inner, "in"), (outer, "out")):
            x, y, w, h = rect
            ratios = (cx / (cx0 - x), cy / (cy0 - y), (W - 1 - cx) / (x + w - cx0),
                      (H - 1 - cy) / (y + h - cy0))  # fmt: skip
            if pick == "in":
                s0 = max(s0, *ratios)
            else:
                s1 = min(s1, *ratios)
    return s0 * (1 - alpha) + s1 * alpha


def _roi(inner, c0, c, s: float, new_size) -> tuple[int, int, int, int]:
    """The valid-pixel rectangle of a rectified image (ints), clipped to the image."""
    x0, y0, w0, h0 = inner
    x = math.ceil((x0 - c0[0]) * s + c[0])
    y = math.ceil((y0 - c0[1]) * s + c[1])
    w, h = math.floor(w0 * s), math.floor(h0 * s)
    ax, ay = max(x, 0), max(y, 0)
    bx, by = min(x + w, new_size[0]), min(y + h, new_size[1])
    if bx <= ax or by <= ay:
        return (0, 0, 0, 0)
    return (ax, ay, bx - ax, by - ay)


def _rotations(
    R: np.ndarray, T: np.ndarray, x_only: bool = False
) -> tuple[np.ndarray, np.ndarray, int]:
    """``R1``, ``R2`` and the baseline axis (0 = x, 1 = y).

    Each camera turns by half of the relative rotation (``R1 = W·r_halfᵀ``, ``R2 = W·r_half``
    with ``r_half = Rodrigues(−rvec(R)/2)``), so that both look the same way; then ``W`` turns
    the baseline ``r_half·T`` onto the x axis, or onto the y axis when ``|t_x| ≤ |t_y|``
    (unless ``x_only``, the rule of ``cv2.fisheye.stereoRectify``).
    """
    r_half = np.asarray(so3.exp(-0.5 * np.asarray(so3.log(R))))
    t = r_half @ T
    idx = 0 if x_only or abs(t[0]) > abs(t[1]) else 1
    c, nt = t[idx], float(np.linalg.norm(t))
    if not nt > 0:
        raise InputError("T: the baseline is zero; a stereo pair needs distinct camera centres")
    u = np.zeros(3)
    u[idx] = 1.0 if c > 0 else -1.0
    w = np.cross(t, u)
    nw = float(np.linalg.norm(w))
    if nw > 0:
        w = w * (math.acos(min(abs(c) / nt, 1.0)) / nw)
    W = np.asarray(so3.exp(w))
    return W @ r_half.T, W @ r_half, idx


def _pair_inputs(K1, K2, image_size, R, T, new_image_size):
    """Checked ``K1``, ``K2``, image size, new image size ((0, 0) → the image size), ``R``
    (a rotation vector becomes its matrix) and ``T``."""
    K1, K2 = _camera_matrix("K1", K1), _camera_matrix("K2", K2)
    size = _size("image_size", image_size)
    new = _size("new_image_size", new_image_size, allow_zero=True)
    new = new if new[0] * new[1] != 0 else size
    R = _array("R", R, (3,)) if np.size(R) == 3 else _array("R", R, (3, 3))
    R = np.asarray(so3.exp(R)) if R.shape == (3,) else R
    return K1, K2, size, new, R, _array("T", T, (3,))


def _share_centres(cc: list[np.ndarray], flags: int, idx: int) -> list[np.ndarray]:
    """``ZERO_DISPARITY``: both principal points become their mean; otherwise only the
    coordinate across the baseline (y for a horizontal rig) is shared."""
    cc = [np.array(c, dtype=np.float64) for c in cc]
    if int(flags) & ZERO_DISPARITY:
        mean = 0.5 * (cc[0] + cc[1])
        return [mean, mean.copy()]
    j = 1 - idx
    cc[0][j] = cc[1][j] = 0.5 * (cc[0][j] + cc[1][j])
    return cc


def _projection(f: float, c: np.ndarray, idx: int, shift: float) -> np.ndarray:
    """``[[f, 0, cx, ·], [0, f, cy, ·], [0, 0, 1, 0]]`` with ``shift`` at ``[idx, 3]``."""
    P = np.array([[f, 0.0, c[0], 0.0], [0.0, f, c[1], 0.0], [0.0, 0.0, 1.0, 0.0]])
    P[idx, 3] = shift
    return P


def _disparity_to_depth(f: float, c1, c2, t: float, idx: int) -> np.ndarray:
    """OpenCV's ``Q``: ``[[1, 0, 0, −c1x], [0, 1, 0, −c1y], [0, 0, 0, f],
    [0, 0, −1/t, (c1 − c2)[idx]/t]]`` with ``t`` the rectified baseline (``P2[idx, 3]/f``)."""
    Q = np.zeros((4, 4))
    Q[0, 0] = Q[1, 1] = 1.0
    Q[0, 3], Q[1, 3] = -c1[0], -c1[1]
    Q[2, 3] = f
    Q[3, 2] = -1.0 / t
    Q[3, 3] = (c1[idx] - c2[idx]) / t
    return Q


def stereo_rectify(
    K1: Any,
    D1: Any,
    K2: Any,
    D2: Any,
    image_size: tuple[int, int],
    R: Any,
    T: Any,
    alpha: float = -1.0,
    flags: int = ZERO_DISPARITY,
    new_image_size: tuple[int, int] = (0, 0),
) -> StereoRectification:
    """Rectification of a calibrated stereo pair, by the algorithm of ``cv2.stereoRectify``.

    Bouguet's method (OpenCV's documentation of ``stereoRectify``; Bradski & Kaehler (2008)
    "Learning OpenCV", ch. 12), which follows the construction of Fusiello, Trucco & Verri
    (2000) "A compact algorithm for rectification of stereo pairs": both cameras keep their
    centres and turn, each by half of ``R``, then together so that the baseline is the new x
    axis (y axis for a vertical rig, ``|t_x| ≤ |t_y|``). The rectified views share the focal
    length ``f`` = the mean of the two cameras' ``fy`` (``fx`` for vertical rigs), scaled by the
    new image size; each principal point centres the rectified image of its image corners
    (undistorted with OpenCV's 5-step fixed point), and with ``ZERO_DISPARITY`` both take their
    mean (otherwise only the coordinate across the baseline is shared). For ``alpha ≥ 0`` the
    focal length is scaled between the inscribed (alpha = 0) and circumscribed (alpha = 1)
    rectangles of a rectified 9×9 grid of the images. This is the algorithm of OpenCV 5.1
    (older OpenCV versions took the smaller focal length with a k1 correction instead).

    Args:
      K1, D1: camera 1 (left, reference): (3, 3) matrix (skew ignored, as OpenCV) and OpenCV
        distortion coefficients (0, 4, 5, 8, 12 or 14 values; zero tilt only).
      K2, D2: camera 2 (right).
      image_size: (width, height) of the calibration images, pixels.
      R: (3, 3) ``R_right_left`` (or its (3,) rotation vector); ``x_2 = R x_1 + T``.
      T: (3,) ``t_right_left``, any length unit (``P2`` and ``Q`` carry it).
      alpha: free scaling in [0, 1], or negative for none (OpenCV's −1); values above 1 act
        as 1.
      flags: ``ZERO_DISPARITY`` (OpenCV's default, ``cv2.CALIB_ZERO_DISPARITY``) or 0.
      new_image_size: (width, height) of the rectified images; (0, 0) = ``image_size``.

    Returns:
      :class:`StereoRectification` (float64 matrices, int ROIs), the outputs of
      ``cv2.stereoRectify`` in its order.

    Raises:
      InputError: bad shapes or values, tilted-sensor coefficients, zero baseline.
    """
    K1, K2, size, new, R, T = _pair_inputs(K1, K2, image_size, R, T, new_image_size)
    D1, D2 = _opencv_coeffs("D1", D1), _opencv_coeffs("D2", D2)
    alpha = float(alpha)

    R1, R2, idx = _rotations(R, T)
    t = R2 @ T
    ratio = (new[0] / size[0] if idx == 1 else new[1] / size[1]) / 2
    fc = (K1[1 - idx, 1 - idx] + K2[1 - idx, 1 - idx]) * ratio
    cc = [_rectified_centre(K, D, Rk, fc, *size) for K, D, Rk in ((K1, D1, R1), (K2, D2, R2))]
    cc = _share_centres(cc, flags, idx)

    def projection(f: float, c: np.ndarray, shift: float) -> np.ndarray:
        return _projection(f, c, idx, shift)

    P1, P2 = projection(fc, cc[0], 0.0), projection(fc, cc[1], t[idx] * fc)
    rects = [
        _undistort_rectangles(K1, D1, R1, P1, *size),
        _undistort_rectangles(K2, D2, R2, P2, *size),
    ]
    cc_new = [np.array([new[0] * c[0] / size[0], new[1] * c[1] / size[1]]) for c in cc]
    alpha = min(alpha, 1.0)
    s = _scale(alpha, rects, cc, cc_new, new) if alpha >= 0 else 1.0
    fc = fc * s
    P1, P2 = projection(fc, cc_new[0], 0.0), projection(fc, cc_new[1], t[idx] * fc)
    roi1 = _roi(rects[0][0], cc[0], cc_new[0], s, new)
    roi2 = _roi(rects[1][0], cc[1], cc_new[1], s, new)
    Q = _disparity_to_depth(fc, cc_new[0], cc_new[1], t[idx], idx)
    return StereoRectification(R1, R2, P1, P2, Q, roi1, roi2)


# OpenCV's default criteria of cv2.fisheye.undistortPoints: Newton, 10 steps or |step| < 1e-8
_FISHEYE_ITERATIONS, _FISHEYE_EPS = 10, 1e-8


def _fisheye_coeffs(name: str, D: Any) -> np.ndarray:
    try:
        d = np.zeros(4) if D is None else np.asarray(D, dtype=np.float64).ravel()
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected 4 fisheye coefficients k1..k4 ({exc})") from None
    d = np.zeros(4) if d.size == 0 else d
    if d.size != 4 or not np.all(np.isfinite(d)):
        raise InputError(f"{name}: expected 4 finite fisheye coefficients k1..k4, got {d.tolist()}")
    return d


def _fisheye_undistort(q: np.ndarray, K: np.ndarray, k: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``cv2.fisheye.undistortPoints(q, K, D, R)`` with its default criteria: Newton on
    ``θ_d(θ) = r_d`` (``docs/conventions.md``), ``r_d`` clipped to π/2, then the ray
    ``(tan θ/r_d · p_d, 1)`` turned by ``R`` and dehomogenised; a point whose Newton iteration
    does not converge, or converges to a θ of the wrong sign, becomes (−1e6, −1e6), as in OpenCV.
    """
    pw = np.stack([(q[..., 0] - K[0, 2]) / K[0, 0], (q[..., 1] - K[1, 2]) / K[1, 1]], axis=-1)
    theta_d = np.clip(np.hypot(pw[..., 0], pw[..., 1]), -np.pi / 2, np.pi / 2)
    theta = theta_d.copy()
    iterate = np.abs(theta_d) > _FISHEYE_EPS
    active, converged = iterate.copy(), ~iterate
    for _ in range(_FISHEYE_ITERATIONS):
        t2 = theta * theta
        a, b, c, d = k[0] * t2, k[1] * t2**2, k[2] * t2**3, k[3] * t2**4
        fix = (theta * (1 + a + b + c + d) - theta_d) / (1 + 3 * a + 5 * b + 7 * c + 9 * d)
        theta = np.where(active, theta - fix, theta)
        done = active & (np.abs(fix) < _FISHEYE_EPS)
        converged, active = converged | done, active & ~done
    scale = np.where(iterate, np.tan(theta) / np.where(iterate, theta_d, 1.0), 0.0)
    ok = converged & ~(((theta_d < 0) & (theta > 0)) | ((theta_d > 0) & (theta < 0)))
    h = np.concatenate([pw * scale[..., None], np.ones(theta.shape + (1,))], axis=-1) @ R.T
    out = h[..., :2] / h[..., 2:3]
    return np.where(ok[..., None], out, -1e6)


def _fisheye_new_camera(K, k, size, R, balance: float, new, fov_scale: float) -> np.ndarray:
    """``cv2.fisheye.estimateNewCameraMatrixForUndistortRectify``: the focal length that fits
    the undistorted, rotated mid-points of the four image edges into the image, between the
    largest (balance 0) and the smallest (balance 1) fit, divided by ``fov_scale``; the
    principal point centres their mean; ``fy`` keeps the aspect ratio ``fx/fy`` of ``K``."""
    w, h = size
    balance = min(max(balance, 0.0), 1.0)
    edges = np.array([[w // 2, 0], [w, h // 2], [w // 2, h], [0, h // 2]], dtype=np.float64)
    p = _fisheye_undistort(edges, K, k, R)
    cn = p.mean(axis=0)
    aspect = K[0, 0] / K[1, 1]
    cn[1] *= aspect
    p[:, 1] *= aspect
    lo, hi = p.min(axis=0), p.max(axis=0)
    fits = (w * 0.5 / (cn[0] - lo[0]), w * 0.5 / (hi[0] - cn[0]),
            h * 0.5 * aspect / (cn[1] - lo[1]), h * 0.5 * aspect / (hi[1] - cn[1]))  # fmt: skip
    f = balance * min(fits) + (1.0 - balance) * max(fits)
    f *= 1.0 / fov_scale if fov_scale > 0 else 1.0
    c = -cn * f + np.array([w, h * aspect]) * 0.5
    fxy = np.array([f, f / aspect]) * (new[0] / w, new[1] / h)
    c = np.array([c[0], c[1] / aspect]) * (new[0] / w, new[1] / h)
    return np.array([[fxy[0], 0.0, c[0]], [0.0, fxy[1], c[1]], [0.0, 0.0, 1.0]])


def fisheye_stereo_rectify(
    K1: Any,
    D1: Any,
    K2: Any,
    D2: Any,
    image_size: tuple[int, int],
    R: Any,
    T: Any,
    flags: int = ZERO_DISPARITY,
    new_image_size: tuple[int, int] = (0, 0),
    balance: float = 0.0,
    fov_scale: float = 1.0,
) -> StereoRectification:
    """Rectification of a calibrated fisheye pair, by the algorithm of
    ``cv2.fisheye.stereoRectify``.

    The rotations are those of :func:`stereo_rectify` (the baseline always goes to the x
    axis); each view's new camera matrix is OpenCV's
    ``fisheye.estimateNewCameraMatrixForUndistortRectify`` (the mid-points of the image edges,
    undistorted with OpenCV's converged Newton iteration and rotated, fitted into the image:
    ``balance`` 0 keeps the largest focal length, 1 the smallest; ``fov_scale`` divides it).
    The rectified focal length is the smaller of the two ``fy``; principal points as in
    :func:`stereo_rectify`. Rectified images of a wide lens are perspective images, so only
    the central part of a fisheye's field of view can be kept.

    Args:
      K1, D1, K2, D2: the cameras: (3, 3) matrices (skew ignored) and ``cv2.fisheye``'s
        ``k1..k4``.
      image_size, R, T, flags, new_image_size: as :func:`stereo_rectify`.
      balance: in [0, 1]; fov_scale: > 0 (others act as 1).

    Returns:
      :class:`StereoRectification` with ``roi1 = roi2 = None`` (OpenCV computes none).
    """
    K1, K2, size, new, R, T = _pair_inputs(K1, K2, image_size, R, T, new_image_size)
    D1, D2 = _fisheye_coeffs("D1", D1), _fisheye_coeffs("D2", D2)
    R1, R2, _ = _rotations(R, T, x_only=True)
    t = R2 @ T
    news = [
        _fisheye_new_camera(K, D, size, Rk, float(balance), new, float(fov_scale))
        for K, D, Rk in ((K1, D1, R1), (K2, D2, R2))
    ]
    fc = min(news[0][1, 1], news[1][1, 1])
    cc = _share_centres([news[0][:2, 2], news[1][:2, 2]], flags, 0)
    P1, P2 = _projection(fc, cc[0], 0, 0.0), _projection(fc, cc[1], 0, t[0] * fc)
    Q = _disparity_to_depth(fc, cc[0], cc[1], t[0], 0)
    return StereoRectification(R1, R2, P1, P2, Q, None, None)


def _camera_and_size(name: str, cal: Any, image_size: Any) -> tuple[Camera, tuple[int, int] | None]:
    if isinstance(cal, Camera):
        return cal, None if image_size is None else _size("image_size", image_size)
    camera = getattr(cal, "camera", None)
    if not isinstance(camera, Camera):
        raise InputError(
            f"{name}: expected a jaxcal Calibration or Camera, got {type(cal).__name__}"
        )
    return camera, _size(f"{name}.image_size", cal.image_size)


def _family(name: str, camera: Camera) -> str:
    """``"opencv"`` (pinhole, opencvN) or ``"fisheye"``; other models and skew are refused."""
    model = camera.model
    if not isinstance(model, (OpenCV, Pinhole, Fisheye)):
        raise InputError(
            f"{name}: model {model.name!r}: stereo rectification is defined (as in OpenCV) for "
            "the pinhole, opencvN and fisheye models only; rectification_maps accepts every "
            "model given R_rect and P_rect"
        )
    skew = float(np.asarray(camera.intrinsics)[4])
    if skew != 0:
        raise InputError(f"{name}: skew {skew} px: OpenCV's stereo rectification assumes none")
    return "fisheye" if isinstance(model, Fisheye) else "opencv"


def rectify_pair(
    cal1: Any,
    cal2: Any,
    R: Any,
    T: Any,
    *,
    image_size: tuple[int, int] | None = None,
    alpha: float = -1.0,
    zero_disparity: bool = True,
    new_image_size: tuple[int, int] = (0, 0),
    balance: float = 0.0,
    fov_scale: float = 1.0,
) -> StereoRectification:
    """Rectification of two jaxcal calibrations (or cameras): :func:`stereo_rectify` for the
    ``pinhole`` and ``opencvN`` models, :func:`fisheye_stereo_rectify` for two ``fisheye``
    cameras (OpenCV's ``cv2.fisheye.stereoRectify``).

    Args:
      cal1, cal2: :class:`jaxcal.calib.result.Calibration` or :class:`jaxcal.models.Camera` of
        camera 1 (left, reference) and camera 2 (right); both of the OpenCV family (zero
        tilt) or both fisheye; zero skew.
      R, T: ``R_right_left`` (3, 3), ``t_right_left`` (3,): ``x_2 = R x_1 + T``.
      image_size: (width, height); required when both are cameras, otherwise it must agree
        with the calibrations' image size.
      alpha: as :func:`stereo_rectify` (OpenCV family only).
      zero_disparity: ``flags = ZERO_DISPARITY`` (True) or 0.
      new_image_size: as :func:`stereo_rectify`.
      balance, fov_scale: as :func:`fisheye_stereo_rectify` (fisheye only).

    Raises:
      InputError: another model, a fisheye camera paired with a non-fisheye one, non-zero
        skew, missing or inconsistent image sizes.
    """
    cam1, size1 = _camera_and_size("cal1", cal1, None)
    cam2, size2 = _camera_and_size("cal2", cal2, None)
    sizes = {s for s in (size1, size2) if s is not None}
    if image_size is not None:
        sizes.add(_size("image_size", image_size))
    if len(sizes) != 1:
        raise InputError(
            "image_size: expected one (width, height) for both cameras (give image_size= "
            f"with two cameras), got {sorted(sizes) if sizes else 'none'}"
        )
    families = (_family("cal1", cam1), _family("cal2", cam2))
    if families[0] != families[1]:
        raise InputError(
            f"cal1, cal2: models {cam1.model.name!r} and {cam2.model.name!r}: OpenCV rectifies "
            "a pair of fisheye cameras or a pair of pinhole/opencvN cameras, not one of each"
        )
    K1, D1 = np.asarray(cam1.K), np.asarray(cam1.coeffs)
    K2, D2 = np.asarray(cam2.K), np.asarray(cam2.coeffs)
    flags = ZERO_DISPARITY if zero_disparity else 0
    if families[0] == "fisheye":
        return fisheye_stereo_rectify(
            K1, D1, K2, D2, sizes.pop(), R, T, flags, new_image_size, balance, fov_scale
        )
    return stereo_rectify(K1, D1, K2, D2, sizes.pop(), R, T, alpha, flags, new_image_size)


# ----------------------------------------------------------------------------- maps and checks


def rectification_maps(
    camera: Camera, R_rect: Any, P_rect: Any, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel source coordinates of a rectified (or undistorted) view, for ``cv2.remap``.

    For each pixel ``(u, v)`` of the new view the ray ``(P_rect[:, :3] R_rect)⁻¹ [u, v, 1]ᵀ``
    in the camera's frame is projected with the camera's own jaxcal model; that is
    ``cv2.initUndistortRectifyMap`` with ``m1type = CV_32FC1`` for the OpenCV models, and the
    same construction for every other model (fisheye included, where it matches
    ``cv2.fisheye.initUndistortRectifyMap``).

    Args:
      camera: the source camera (any jaxcal model).
      R_rect: (3, 3) rectifying rotation of this camera (``R1`` or ``R2``; identity to only
        undistort).
      P_rect: (3, 3) or (3, 4) new projection matrix (``P1`` or ``P2``); its left 3×3 block
        is used.
      size: (width, height) of the new view, pixels.

    Returns:
      ``map_x``, ``map_y``: (height, width) float32 source pixel coordinates (built by
      :func:`jaxcal.models.undistort_map.map_sources`; ``undistortion_map`` there gives them
      with the mask of the pixels that have a preimage).
    """
    R = _array("R_rect", R_rect, (3, 3))
    P = np.asarray(P_rect, dtype=np.float64)
    if P.shape not in ((3, 3), (3, 4)) or not np.all(np.isfinite(P)):
        raise InputError(f"P_rect: expected a finite (3, 3) or (3, 4) matrix, got {P.shape}")
    q, _ = map_sources(camera, R, P[:, :3], _size("size", size))
    return q[..., 0].astype(np.float32), q[..., 1].astype(np.float32)


def rectify_points(
    camera: Camera, q: Any, R_rect: Any, P_rect: Any
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of a source image → pixels of its rectified view, with jaxcal's exact inverse.

    ``q`` is unprojected to rays with :func:`jaxcal.models.unproject` (converged Newton, any
    model), turned by ``R_rect`` and projected with ``P_rect[:, :3]``: what
    ``cv2.undistortPoints(q, K, D, R=R_rect, P=P_rect)`` computes, without OpenCV's fixed-point
    approximation.

    Args:
      camera: the source camera.
      q: (..., 2) pixels.
      R_rect: (3, 3); P_rect: (3, 3) or (3, 4).

    Returns:
      (..., 2) rectified pixels (float64) and (...,) ``converged`` flags of the undistortion.
    """
    R = _array("R_rect", R_rect, (3, 3))
    P = np.asarray(P_rect, dtype=np.float64)
    if P.shape not in ((3, 3), (3, 4)):
        raise InputError(f"P_rect: expected shape (3, 3) or (3, 4), got {P.shape}")
    rays, ok = unproject(camera, jnp.asarray(q, dtype=jnp.float64))
    h = np.asarray(rays) @ (P[:, :3] @ R).T
    return h[..., :2] / h[..., 2:3], np.asarray(ok)


def vertical_disparity(q1_rect: Any, q2_rect: Any, vertical_rig: bool = False) -> np.ndarray:
    """The disparity across the epipolar lines of corresponding rectified points.

    After an exact rectification corresponding points lie on the same row (horizontal rig),
    so ``y_2 − y_1`` is zero; its size measures the rectification (and calibration) error.
    For a vertical rig (``P2[1, 3] ≠ 0``) the epipolar lines are columns and ``x_2 − x_1`` is
    returned.

    Args:
      q1_rect, q2_rect: (..., 2) rectified pixels of the same points in views 1 and 2.
      vertical_rig: measure along x instead of y.

    Returns:
      (...,) pixels, signed.
    """
    a = np.asarray(q1_rect, dtype=np.float64)
    b = np.asarray(q2_rect, dtype=np.float64)
    if a.shape != b.shape or a.ndim < 1 or a.shape[-1] != 2:
        raise InputError(
            f"q1_rect, q2_rect: expected two arrays of the same shape (..., 2), got "
            f"{a.shape} and {b.shape}"
        )
    j = 0 if vertical_rig else 1
    return b[..., j] - a[..., j]


# ----------------------------------------------------------------------------- files


def write_stereo_yaml(
    path: str | os.PathLike,
    K1: Any,
    D1: Any,
    K2: Any,
    D2: Any,
    R: Any,
    T: Any,
    E: Any,
    F: Any,
    R1: Any,
    R2: Any,
    P1: Any,
    P2: Any,
    Q: Any,
    image_size: tuple[int, int],
) -> None:
    """Write a stereo calibration as an OpenCV ``FileStorage`` YAML file (no OpenCV needed).

    Fields, in order: ``image_width``, ``image_height`` (ints), then ``!!opencv-matrix``
    nodes (``dt: d``) named as OpenCV's ``stereo_calib`` sample names them: ``M1`` (3×3),
    ``D1`` (1×n), ``M2``, ``D2``, ``R`` (3×3), ``T`` (3×1), then ``E``, ``F`` (3×3), ``R1``,
    ``R2`` (3×3), ``P1``, ``P2`` (3×4), ``Q`` (4×4). ``cv2.FileStorage`` reads it; so does
    :func:`read_stereo_yaml` without OpenCV. See ``docs/rig_stereo.md``.
    """
    w, h = _size("image_size", image_size)
    shapes = {"M1": (3, 3), "M2": (3, 3), "R": (3, 3), "T": (3,), "E": (3, 3), "F": (3, 3),
              "R1": (3, 3), "R2": (3, 3), "P1": (3, 4), "P2": (3, 4), "Q": (4, 4)}  # fmt: skip
    given = dict(M1=K1, D1=D1, M2=K2, D2=D2, R=R, T=T, E=E, F=F, R1=R1, R2=R2, P1=P1, P2=P2, Q=Q)
    out = ["%YAML:1.0", "---", f"image_width: {w}", f"image_height: {h}"]
    for name in _YAML_MATRICES:
        if name in ("D1", "D2"):
            n = np.size(given[name]) if given[name] is not None else 0
            a = _opencv_coeffs(name, given[name])[: n or 5][None, :]  # none: OpenCV's zero 5
        else:
            a = _array(name, given[name], shapes[name])
            a = a[:, None] if name == "T" else a
        out.append(_matrix(name, a))
    Path(path).write_text("\n".join(out) + "\n", encoding="utf-8")


def read_stereo_yaml(path: str | os.PathLike, *, use_cv2: bool | None = None) -> dict[str, Any]:
    """Read a stereo YAML file (:func:`write_stereo_yaml`'s layout, or OpenCV's
    ``stereo_calib`` intrinsics/extrinsics files).

    Args:
      path: the file.
      use_cv2: parse with ``cv2.FileStorage`` (True), jaxcal's parser (False) or OpenCV when
        installed (None).

    Returns:
      A dict with the matrices present among ``M1 D1 M2 D2 R T E F R1 R2 P1 P2 Q`` as float64
      arrays (``D1``, ``D2``, ``T`` flattened to 1-D, the others 2-D), ``image_size``
      ``(width, height)`` when the file has ``image_width`` and ``image_height``, and any other
      top-level field as read.

    Raises:
      InputError: unreadable file, or a file with none of those matrices.
    """
    fields, _ = read_opencv_yaml(path, use_cv2=use_cv2)
    out: dict[str, Any] = {}
    for key, value in fields.items():
        if key in _YAML_MATRICES:
            a = np.asarray(value, dtype=np.float64)
            out[key] = a.ravel() if key in ("D1", "D2", "T") else a
        else:
            out[key] = value
    if not any(k in out for k in _YAML_MATRICES):
        raise InputError(
            f"stereo YAML {path}: none of the fields {' '.join(_YAML_MATRICES)} is present"
        )
    if isinstance(out.get("image_width"), int) and isinstance(out.get("image_height"), int):
        out["image_size"] = (out["image_width"], out["image_height"])
    return out
