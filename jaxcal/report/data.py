"""What a report is made of, and the numbers its panels show (numpy only, no matplotlib).

:class:`ReportData` gathers, per view, the observed corners, the points the fit used and their
residuals, from a :class:`~jaxcal.calib.result.Calibration` and either the
:class:`~jaxcal.calib.observations.Observations` or the :class:`~jaxcal.io.CornerSet` it was
fitted to. The functions below compute the figures' key numbers so they can be tested without
drawing anything.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal._errors import InputError
from jaxcal.models import Camera, pixels_to_normalized, undistort_pixels

if TYPE_CHECKING:
    from jaxcal.calib.result import Calibration

COVERAGE_GRID = 100  # samples along the longer image side for the coverage fraction


@dataclasses.dataclass(frozen=True)
class ReportData:
    """Per-view data of a report, aligned with ``calibration.view_names``.

    Attributes:
      calibration: the result.
      image_points: V arrays (N_i, 2), all observed corners, pixels.
      used: V bool arrays (N_i,), the points used in the final fit (false: rejected).
      residuals: V arrays (M_i, 2) of the used points' residuals (observed − projected), px.
      extra: anything a custom panel needs (free for other panels to use);
        :func:`make_report_data` puts the board points there, ``extra["object_points"]``: V
        arrays (N_i, 3) aligned with ``image_points`` (board unit).
    """

    calibration: Calibration
    image_points: tuple[np.ndarray, ...]
    used: tuple[np.ndarray, ...]
    residuals: tuple[np.ndarray, ...]
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.calibration.view_names)

    @property
    def image_size(self) -> tuple[int, int]:
        w, h = self.calibration.image_size
        return int(w), int(h)


def make_report_data(calibration: Calibration, observations_or_corner_set: Any) -> ReportData:
    """Align the views of ``observations_or_corner_set`` with those of ``calibration``.

    Args:
      calibration: the result; its ``mask``/``residuals_px`` are (V, N_max) as the padded
        observations it was fitted to.
      observations_or_corner_set: an ``Observations`` (same view order as the calibration) or
        a ``CornerSet`` (views matched by name; views not in the calibration are ignored).

    Raises:
      InputError: views or point counts that do not match the calibration.
    """
    cal = calibration
    names = list(cal.view_names)
    data = observations_or_corner_set
    mask = np.asarray(cal.mask, dtype=bool)
    res = np.asarray(cal.residuals_px, dtype=np.float64)
    if hasattr(data, "mask") and hasattr(data, "image_points") and not hasattr(data, "names"):
        q_all = np.asarray(data.image_points)
        m_all = np.asarray(data.mask, dtype=bool)
        if q_all.shape[0] != len(names):
            raise InputError(
                f"report: the observations have {q_all.shape[0]} views, "
                f"the calibration {len(names)}"
            )
        pts = [q_all[v][m_all[v]] for v in range(len(names))]
        o_all = np.asarray(data.object_points) if hasattr(data, "object_points") else None
        obj = None if o_all is None else [o_all[v][m_all[v]] for v in range(len(names))]
    elif hasattr(data, "names") and hasattr(data, "image_points"):
        by_name = dict(zip(data.names, data.image_points, strict=True))
        missing = [n for n in names if n not in by_name]
        if missing:
            raise InputError(
                f"report: views {missing[:5]} of the calibration are not in the corner set"
            )
        pts = [np.asarray(by_name[n], dtype=np.float64) for n in names]
        obj_by_name = (dict(zip(data.names, data.object_points, strict=True))
                       if hasattr(data, "object_points") else None)
        obj = (None if obj_by_name is None
               else [np.asarray(obj_by_name[n], dtype=np.float64) for n in names])
    else:
        raise TypeError("report: expected Observations or a CornerSet, got " + type(data).__name__)
    used, resid = [], []
    for v, q in enumerate(pts):
        n = q.shape[0]
        if mask.shape[1] < n:
            raise InputError(
                f"report: {names[v]} has {n} points, the calibration at most {mask.shape[1]}"
            )
        used.append(mask[v, :n].copy())
        resid.append(res[v, :n][mask[v, :n]])
    extra = {} if obj is None else {"object_points": tuple(obj)}
    return ReportData(cal, tuple(pts), tuple(used), tuple(resid), extra)


def image_corners_px(image_size: tuple[int, int]) -> np.ndarray:
    """The 4 outer corners of the image, (4, 2) px: ``(-0.5, -0.5)`` … ``(W − 0.5, H − 0.5)``."""
    w, h = image_size
    return np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull, counter-clockwise (monotone chain), (K, 2)."""
    pts = np.unique(points, axis=0)
    if pts.shape[0] < 3:
        return pts
    pts = pts[np.lexsort((pts[:, 1], pts[:, 0]))]

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def chain(points) -> list[np.ndarray]:
        out: list[np.ndarray] = []
        for p in points:
            while len(out) >= 2 and cross(out[-2], out[-1], p) <= 0:
                out.pop()
            out.append(p)
        return out[:-1]

    return np.array(chain(pts) + chain(pts[::-1]))


def view_hulls(data: ReportData) -> list[np.ndarray]:
    """The convex hull (K, 2) of each view's corners, pixels."""
    return [_convex_hull(q) for q in data.image_points]


def _inside_convex(hull: np.ndarray, x: np.ndarray) -> np.ndarray:
    if hull.shape[0] < 3:
        return np.zeros(x.shape[0], bool)
    a = hull
    b = np.roll(hull, -1, axis=0)
    e = b - a  # (K, 2)
    d = x[:, None, :] - a[None, :, :]  # (M, K, 2)
    cr = e[None, :, 0] * d[..., 1] - e[None, :, 1] * d[..., 0]
    return np.all(cr >= 0, axis=1)


def coverage_fraction(data: ReportData, grid: int = COVERAGE_GRID) -> float:
    """Fraction of the image inside at least one view's board (union of the convex hulls).

    Sampled at cell centres of a grid with ``grid`` cells along the longer side.
    """
    w, h = data.image_size
    step = max(w, h) / grid
    xs = -0.5 + step * (np.arange(int(np.ceil(w / step))) + 0.5)
    ys = -0.5 + step * (np.arange(int(np.ceil(h / step))) + 0.5)
    xs, ys = xs[xs < w - 0.5], ys[ys < h - 0.5]
    gx, gy = np.meshgrid(xs, ys)
    x = np.stack([gx.ravel(), gy.ravel()], axis=1)
    inside = np.zeros(x.shape[0], bool)
    for hull in view_hulls(data):
        inside |= _inside_convex(hull, x)
    return float(inside.mean())


def cells_with_data(data: ReportData, n: int = 3) -> np.ndarray:
    """(n, n) counts of observed corners in an n×n split of the image (row = image row band)."""
    w, h = data.image_size
    q = np.concatenate(data.image_points, axis=0)
    ix, iy = np.clip(((q + 0.5) / np.array([w, h]) * n).astype(int), 0, n - 1).T
    counts = np.zeros((n, n), int)
    np.add.at(counts, (iy, ix), 1)
    return counts


@jax.jit
def _radii(camera: Camera, q: jax.Array):
    res = undistort_pixels(camera, q)
    r = jnp.linalg.norm(res.p, axis=-1)
    r_d = jnp.linalg.norm(pixels_to_normalized(camera.intrinsics, q), axis=-1)
    return r, r_d, res.converged


@dataclasses.dataclass(frozen=True)
class RadiusSummary:
    """Radii in the normalised image plane (``docs/conventions.md``).

    Attributes:
      data_r: (M,) undistorted radii of the used corners (converged ones only).
      data_failed: number of used corners whose undistortion did not converge.
      corner_r: (4,) undistorted radius of each image corner (NaN where it failed).
      corner_r_d: (4,) distorted normalised radius ``|K⁻¹ q|`` of each image corner.
      corner_ok: (4,) whether each image corner's undistortion converged.
    """

    data_r: np.ndarray
    data_failed: int
    corner_r: np.ndarray
    corner_r_d: np.ndarray
    corner_ok: np.ndarray


def radius_summary(data: ReportData) -> RadiusSummary:
    """Undistort the used corners and the 4 image corners with the calibrated camera."""
    cam = data.calibration.camera
    q_used = np.concatenate([q[u] for q, u in zip(data.image_points, data.used, strict=True)])
    q = np.concatenate([image_corners_px(data.image_size), q_used], axis=0)
    r, r_d, ok = (np.asarray(a) for a in _radii(cam, jnp.asarray(q)))
    ok_data = ok[4:]
    return RadiusSummary(
        data_r=r[4:][ok_data],
        data_failed=int(np.sum(~ok_data)),
        corner_r=np.where(ok[:4], r[:4], np.nan),
        corner_r_d=r_d[:4],
        corner_ok=ok[:4].astype(bool),
    )


def first_fold(r: np.ndarray, r_d: np.ndarray) -> float | None:
    """First grid radius where ``r_d(r)`` stops increasing (fold-over), or None."""
    dr = np.diff(r_d)
    bad = np.nonzero(~(dr > 0))[0]
    return float(r[bad[0]]) if bad.size else None
