"""Building a calibration problem: validate, screen and pad the views (host-side, NumPy only).

Every fit path (:func:`jaxcal.calib.calibrate`, :func:`jaxcal.batch.calibrate_batch`,
:func:`jaxcal.stability.calibrate_stable`, the hand-eye corner path) takes its data through
:func:`screen_views`, so bad data never reaches a traced program and is reported the same way:

- ``empty``: no views, or no view with any point;
- ``non_finite``: a NaN or inf coordinate anywhere;
- ``degenerate``: image points outside the image (the image size does not fit the data), board
  points off the plane z = 0, fewer than :data:`MIN_VIEWS` usable views,
  or every board plane parallel to the first one (Zhang's degenerate configuration: views of
  parallel planes give homographies whose first two columns span the same plane, whatever K is;
  Zhang 2000, "A flexible new technique for camera calibration", IEEE TPAMI 22(11), §3.3).

A view with fewer than :data:`MIN_POINTS` points, with collinear board or image points, with a
point listed twice, with the image points of an earlier view (a duplicated view), with image
points that no homography of the board explains (shuffled or mis-ordered points: a triangle of
the board's grid folds over in the image, :func:`_grid_consistency`), or mirrored against the
other views (a one-sided board seen from behind) is a bad
view: ``on_bad_view="raise"`` names it in an :class:`InputError`, ``"drop"`` leaves it out
and records it in ``dropped_views``. Fit-ready views are padded to a size bucket (:func:`bucket`,
:func:`coarse_size`) with finite filler of weight 0, so problems of similar sizes share one
compiled program.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from jaxcal._errors import InputError
from jaxcal._status import Status
from jaxcal.geometry.homography import COLLINEAR_RTOL, find_homographies_host

MIN_POINTS = 4
MIN_VIEWS = 3
SCATTER_RTOL = 1e-14  # λ_min/λ_max of a 2x2 scatter matrix below this: rounding, collinear
PLANE_RTOL = 1e-9  # |z| of board points relative to their extent
PARALLEL_PLANES_DEG = 3.0  # board normals all within this angle of the first: degenerate
ON_BAD_VIEW = ("raise", "drop")
IMAGE_MARGIN = 0.01  # image points may lie this fraction of the larger side outside the image
HOMOGRAPHY_RTOL = 0.25  # median DLT transfer error / image extent of a board without a grid
VIEW_BUCKET = 8  # coarse padding of single calibrations: views to a multiple of this
POINT_BUCKET = 32  # and points per view to a multiple of this


@dataclasses.dataclass(frozen=True)
class ScreenedViews:
    """The views of one camera after screening.

    Attributes:
      name: the problem's name ('' for a single calibration; a batch item's name otherwise).
      status: ``None`` when the views are fit-ready, else the name of a screening
        :class:`jaxcal._status.Status` (``empty``, ``non_finite`` or ``degenerate``).
      message: why the problem was screened out ('' otherwise).
      image_size: (width, height), pixels.
      view_names: names of the views kept.
      object_points, image_points: the kept views, (N_i, 3) board units and (N_i, 2) pixels.
      dropped_views: (view name, reason) of the bad views left out.
    """

    name: str
    status: str | None
    message: str
    image_size: tuple[int, int]
    view_names: tuple[str, ...]
    object_points: tuple[np.ndarray, ...]
    image_points: tuple[np.ndarray, ...]
    dropped_views: tuple[tuple[str, str], ...] = ()

    @property
    def n_views(self) -> int:
        return len(self.view_names)

    @property
    def n_points_max(self) -> int:
        return max((o.shape[0] for o in self.object_points), default=0)

    def raise_if_bad(self, on_bad_view: str = "raise") -> ScreenedViews:
        """``self`` if fit-ready (and, for ``"raise"``, without dropped views), else an
        :class:`InputError` naming the first bad view or the reason."""
        if on_bad_view not in ON_BAD_VIEW:
            raise InputError(f"on_bad_view: expected one of {ON_BAD_VIEW}, got {on_bad_view!r}")
        if on_bad_view == "raise" and self.dropped_views:
            view, reason = self.dropped_views[0]
            raise InputError(_named(self.name, f"{view}: {reason}"))
        if self.status is not None:
            raise InputError(_named(self.name, self.message))
        return self


def _named(name: str, message: str) -> str:
    return f"{name}: {message}" if name else message


def _as_array(where: str, what: str, a: Any, width: int) -> np.ndarray:
    try:
        x = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(_named(where, f"{what} is not a numeric array ({exc})")) from None
    if x.size == 0:
        return np.zeros((0, width))
    if x.ndim == 2 and width == 3 and x.shape[1] == 2:  # board points given without z
        x = np.concatenate([x, np.zeros((x.shape[0], 1))], axis=1)
    if x.ndim != 2 or x.shape[1] != width:
        raise InputError(_named(where, f"{what}: expected shape (N, {width}), got {x.shape}"))
    return x


def image_size_of(where: str, size: Any) -> tuple[int, int]:
    """``(width, height)`` as two positive ints.

    Raises:
      InputError: anything else, prefixed with ``where``.
    """
    try:
        w, h = (float(size[0]), float(size[1]))
        if len(size) != 2:
            raise ValueError
    except (TypeError, ValueError, IndexError):
        raise InputError(
            _named(where, f"image_size: expected (width, height), got {size!r}")
        ) from None
    if not (
        math.isfinite(w) and math.isfinite(h) and w > 0 and h > 0 and w == int(w) and h == int(h)
    ):
        raise InputError(
            _named(where, f"image_size: expected two positive integers, got {size!r}")
        )
    return int(w), int(h)


def normalise_views(
    problem: Any, name: str = ""
) -> tuple[list[np.ndarray], list[np.ndarray], tuple[int, int], list[str]]:
    """``(object_points, image_points, image_size[, view_names])`` or a ``CornerSet`` → lists of
    float64 arrays (N_i, 3) and (N_i, 2), the image size and the view names.

    Raises:
      InputError: naming the problem and view, for a malformed problem (not a tuple of 3 or 4,
        counts that do not match, arrays of the wrong shape, a bad image size).
    """
    if (
        hasattr(problem, "object_points")
        and hasattr(problem, "image_points")
        and hasattr(problem, "image_size")
    ):
        objs, imgs, size = problem.object_points, problem.image_points, problem.image_size
        names = getattr(problem, "names", None)
    elif isinstance(problem, (tuple, list)) and len(problem) in (3, 4):
        objs, imgs, size = problem[0], problem[1], problem[2]
        names = problem[3] if len(problem) == 4 else None
    else:
        raise InputError(
            _named(name, "expected (object_points, image_points, image_size[, view_names]) or "
                   f"a CornerSet, got {type(problem).__name__}")
        )
    objs, imgs = list(objs), list(imgs)
    if len(objs) != len(imgs):
        raise InputError(
            _named(name, f"{len(objs)} views of board points but {len(imgs)} views of image "
                   "points")
        )
    names = [f"view {i}" for i in range(len(objs))] if names is None else [str(n) for n in names]
    if len(names) != len(objs):
        raise InputError(_named(name, f"{len(names)} view names for {len(objs)} views"))
    o_list, q_list = [], []
    for vn, o, q in zip(names, objs, imgs, strict=True):
        o = _as_array(name, f"object_points of {vn}", o, 3)
        q = _as_array(name, f"image_points of {vn}", q, 2)
        if o.shape[0] != q.shape[0]:
            raise InputError(
                _named(name, f"{vn}: {o.shape[0]} board points but {q.shape[0]} image points")
            )
        o_list.append(o)
        q_list.append(q)
    return o_list, q_list, image_size_of(name, size), names


def _collinear_views(views: Sequence[np.ndarray]) -> np.ndarray:
    """Whether each (N_v, 2) point set (N_v ≥ 1) is collinear, ``σ_min < COLLINEAR_RTOL·σ_max``
    for the singular values of the centred points (``σ_min² < SCATTER_RTOL·σ_max²`` at least:
    the rounding floor of the scatter matrix), in one pass over all points: the eigenvalues of
    each 2×2 scatter matrix in closed form (``λ_min = det/λ_max``)."""
    counts = np.array([v.shape[0] for v in views])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    p = np.concatenate(views, axis=0)
    mean = np.add.reduceat(p, starts, axis=0) / counts[:, None]
    c = p - np.repeat(mean, counts, axis=0)
    a = np.add.reduceat(c[:, 0] * c[:, 0], starts)
    b = np.add.reduceat(c[:, 0] * c[:, 1], starts)
    d = np.add.reduceat(c[:, 1] * c[:, 1], starts)
    half_tr = 0.5 * (a + d)
    det = a * d - b * b
    lam_max = half_tr + np.sqrt(np.maximum(half_tr * half_tr - det, 0.0))
    lam_min = np.maximum(det, 0.0) / np.where(lam_max > 0, lam_max, 1.0)
    # det = a·d − b² loses about eps·a·d to rounding: a ratio below ~1e-14 cannot be told from 0
    return (lam_max == 0.0) | (lam_min < max(COLLINEAR_RTOL**2, SCATTER_RTOL) * lam_max)


def _start_matrix(image_size: tuple[int, int]) -> np.ndarray:
    """The camera matrix the parallel-planes test assumes: f = max(w, h), centred."""
    w, h = image_size
    f0 = max(w, h)
    return np.array([[f0, 0, (w - 1) / 2], [0, f0, (h - 1) / 2], [0, 0, 1.0]])


def _board_normals(K: np.ndarray, Hs: np.ndarray) -> np.ndarray:
    """Unit board normals (V, 3) in the camera frame from homographies (V, 3, 3) and camera
    matrices K (V or 1, 3, 3): the cross product of the first two columns of K⁻¹H."""
    M = np.linalg.solve(K, Hs)
    n = np.cross(M[:, :, 0], M[:, :, 1])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def planes_parallel(
    objs: Sequence[np.ndarray], imgs: Sequence[np.ndarray], image_size: tuple[int, int]
) -> bool:
    """Every board normal (from the homography, with f = max(w, h)) within
    :data:`PARALLEL_PLANES_DEG` of the first view's."""
    K = _start_matrix(image_size)
    cos_max = math.cos(math.radians(PARALLEL_PLANES_DEG))

    def normals(idx):
        """Board normals of views ``idx``: stacked where their point counts agree."""
        sizes = {objs[i].shape[0] for i in idx}
        if len(sizes) == 1:
            Hs = find_homographies_host(np.stack([objs[i][:, :2] for i in idx]),
                                        np.stack([imgs[i] for i in idx]))
        else:
            Hs = np.concatenate(
                [find_homographies_host(objs[i][None, :, :2], imgs[i][None]) for i in idx]
            )
        return _board_normals(K[None], Hs)

    if len(objs) < 2:
        return True
    # the second view is nearly always off the first one's orientation: test it alone first
    n = normals([0, 1])
    if abs(n[1] @ n[0]) <= cos_max:
        return False
    if len(objs) > 2:
        rest = normals(list(range(2, len(objs))))
        if np.any(np.abs(rest @ n[0]) <= cos_max):
            return False
    return True


def _parallel(views: ScreenedViews) -> ScreenedViews:
    return dataclasses.replace(
        views,
        status=Status.degenerate.name,
        message=f"all {views.n_views} board planes are parallel (normals within "
        f"{PARALLEL_PLANES_DEG}°): Zhang's method needs views of the board at different "
        "orientations",
    )


@functools.lru_cache(maxsize=64)
def _grid_triangles_of(key: bytes) -> np.ndarray | None:
    """:func:`_grid_triangles` of the board points (N, 2) whose float64 bytes are ``key`` (a
    batch of cameras with one board finds its triangles once)."""
    return _grid_triangles(np.frombuffer(key, np.float64).reshape(-1, 2))


def _grid_triangles(board: np.ndarray) -> np.ndarray | None:
    """The triangles (T, 3) of point indices that split every cell of a board's grid in two,
    each counter-clockwise in board coordinates (x, y); None when the board points (N, 2) are
    not on an axis-aligned lattice (a circle grid, a rotated board: no local grid to test).

    The lattice steps are the smallest gaps between the points' distinct x and y values; a
    cell is a unit square of the lattice whose four corners are all board points.
    """
    lo = board.min(axis=0)
    d = board - lo
    ext = float(np.max(d)) if d.size else 0.0
    steps = []
    for k in (0, 1):
        gaps = np.diff(np.unique(d[:, k]))
        gaps = gaps[gaps > 1e-9 * ext]
        if gaps.size == 0:
            return None
        steps.append(gaps.min())
    fidx = d / np.array(steps)
    idx = np.rint(fidx)
    if np.max(np.abs(fidx - idx)) > 1e-6:
        return None
    idx = idx.astype(np.int64)
    nx, ny = idx.max(axis=0) + 1
    if nx * ny > 4 * board.shape[0] + 16:  # a sparse "lattice": not a grid board
        return None
    grid = np.full((nx, ny), -1, np.int64)
    grid[idx[:, 0], idx[:, 1]] = np.arange(board.shape[0])
    a, b, c, e = grid[:-1, :-1], grid[1:, :-1], grid[:-1, 1:], grid[1:, 1:]
    cell = (a >= 0) & (b >= 0) & (c >= 0) & (e >= 0)
    if not cell.any():
        return None
    return np.concatenate([np.stack([a[cell], b[cell], c[cell]], 1),
                           np.stack([e[cell], c[cell], b[cell]], 1)])


def _cross(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Twice the signed areas (..., T) of the triangles ``tri`` (T, 3) of points p (..., N, 2)."""
    a, b, c = p[..., tri[:, 0], :], p[..., tri[:, 1], :], p[..., tri[:, 2], :]
    u, v = b - a, c - a
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _homography_error(objs: Sequence[np.ndarray], imgs: Sequence[np.ndarray]
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Per view, the median transfer error (px) of the DLT homography board → image fitted to
    all its points, and the orientation (±1) of that homography at the board's centroid (the
    sign of the determinant of its Jacobian there, ``det H · (h₃ᵀ c)``)."""
    med, sign = np.zeros(len(objs)), np.ones(len(objs))
    for v, (o, q) in enumerate(zip(objs, imgs, strict=True)):
        H = find_homographies_host(o[None, :, :2], q[None])[0]
        ph = np.concatenate([o[:, :2], np.ones((o.shape[0], 1))], axis=1) @ H.T
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.linalg.norm(ph[:, :2] / ph[:, 2:] - q, axis=1)
        med[v] = np.median(np.where(np.isfinite(err), err, np.inf))
        w = H[2] @ np.append(o[:, :2].mean(axis=0), 1.0)
        sign[v] = 1.0 if np.linalg.det(H) * w >= 0 else -1.0
    return med, sign


def _grid_consistency(objs: Sequence[np.ndarray], imgs: Sequence[np.ndarray]
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Whether each view's image points are consistent with a homography of its board points,
    in a test that lens distortion cannot fail: ``(folded, n_tri, orientation)`` per view.

    A homography of a plane seen from one side, and any lens distortion that does not fold the
    image over, keep the orientation of every small triangle of the board: the triangles of
    the board's grid cells (:func:`_grid_triangles`) must all turn the same way in the image.
    ``folded`` counts the triangles that turn against the view's majority (a shuffled view,
    rows or points swapped); a triangle whose image area is below 1 % of the mean is not
    counted (noise on a grazing view). ``orientation`` is the majority's sign (+1 for a board
    seen from its −z side, OpenCV's convention; −1 for a mirrored view). For a board without a
    grid (``n_tri`` 0), the DLT homography's median transfer error above
    :data:`HOMOGRAPHY_RTOL` of the image points' extent counts as folded (``folded`` −1) and
    its orientation is the homography's. The triangles are found once per distinct board and
    the areas computed for all views of that board at once (NumPy, no fit).
    """
    V = len(objs)
    folded, n_tri, orient = np.zeros(V, np.int64), np.zeros(V, np.int64), np.ones(V)
    groups: dict[bytes, list[int]] = {}
    for v, o in enumerate(objs):
        groups.setdefault(np.ascontiguousarray(o[:, :2]).tobytes(), []).append(v)
    no_grid = []
    for vs in groups.values():
        tri = _grid_triangles_of(np.ascontiguousarray(objs[vs[0]][:, :2]).tobytes())
        if tri is None:
            no_grid.extend(vs)
            continue
        cq = _cross(np.stack([imgs[v] for v in vs]), tri)  # (G, T)
        big = np.abs(cq) >= 0.01 * np.mean(np.abs(cq), axis=1, keepdims=True)
        pos, neg = np.sum(big & (cq > 0), axis=1), np.sum(big & (cq < 0), axis=1)
        folded[vs], n_tri[vs] = np.minimum(pos, neg), tri.shape[0]
        orient[vs] = np.where(neg > pos, -1.0, 1.0)
    if no_grid:
        med, sign = _homography_error([objs[v] for v in no_grid], [imgs[v] for v in no_grid])
        ext = np.array([np.sqrt(np.prod(np.ptp(imgs[v], axis=0))) for v in no_grid])
        folded[no_grid] = np.where(med > HOMOGRAPHY_RTOL * ext, -1, 0)
        orient[no_grid] = sign
    return folded, n_tri, orient


def _not_a_homography(o: np.ndarray, q: np.ndarray, folded: int, n_tri: int) -> str:
    med = _homography_error([o], [q])[0][0]
    grid = f"; {folded} of {n_tri} grid triangles fold over" if folded > 0 else ""
    return (f"its points do not fit a homography of the board (median error {med:.3g} px"
            f"{grid}): points shuffled or mis-ordered?")


def _mirrored(keep: list[int], orient: np.ndarray, names: Sequence[str]
              ) -> tuple[list[int], list[tuple[str, str]]]:
    """Views whose orientation differs from the majority's of the kept views (ties: OpenCV's
    +1) are mirrored: a one-sided board cannot be seen from behind."""
    if not keep:
        return keep, []
    s = orient[keep]
    major = -1.0 if np.sum(s < 0) > np.sum(s > 0) else 1.0
    odd = [i for i in keep if orient[i] != major]
    reason = (f"its points run the other way round from those of the other {len(keep) - len(odd)} "
              "views (mirrored: a flipped image, or the board seen from behind?)")
    return [i for i in keep if orient[i] == major], [(names[i], reason) for i in odd]


def _bad_views(objs, imgs, names) -> tuple[list[int], list[tuple[str, str]], str | None]:
    """(kept view indices, dropped (name, reason), the name of a view off the plane z = 0)."""
    keep, dropped = [], []
    enough = [i for i, o in enumerate(objs) if o.shape[0] >= MIN_POINTS]
    if enough:
        # every usable view's checks in one pass over its points
        o_all = np.concatenate([objs[i] for i in enough])
        starts = np.concatenate([[0], np.cumsum([objs[i].shape[0] for i in enough])[:-1]])
        z_max = np.maximum.reduceat(np.abs(o_all[:, 2]), starts)
        xy_max = np.maximum.reduceat(np.max(np.abs(o_all[:, :2]), axis=1), starts)
        off_plane = z_max > PLANE_RTOL * np.maximum(1.0, xy_max)
        boards = [objs[i][:, :2] for i in enough]
        flat_board = _per_board(boards, _collinear_views)
        flat_image = _collinear_views([imgs[i] for i in enough])
        twice_board = _per_board(boards, _repeated_points)
        twice_image = _repeated_points([imgs[i] for i in enough])
    usable = {i: k for k, i in enumerate(enough)}
    first_seen: dict[bytes, str] = {}
    for i, vn in enumerate(names):
        if i not in usable:
            dropped.append((vn, f"needs at least {MIN_POINTS} points, got {objs[i].shape[0]}"))
            continue
        k = usable[i]
        if off_plane[k]:
            return keep, dropped, vn
        if flat_board[k] or flat_image[k]:
            dropped.append((vn, f"{'board' if flat_board[k] else 'image'} points are collinear"))
            continue
        if twice_board[k] or twice_image[k]:
            what = "a board point is listed twice" if twice_board[k] else "two corners coincide"
            dropped.append((vn, f"{what} (duplicated points)"))
            continue
        same = first_seen.setdefault(imgs[i].tobytes(), vn)
        if same != vn:
            dropped.append((vn, f"the same image points as {same} (a duplicated view)"))
            continue
        keep.append(i)
    if not keep:
        return keep, dropped, None
    folded, n_tri, orient = _grid_consistency([objs[i] for i in keep], [imgs[i] for i in keep])
    bad = {i: k for k, i in enumerate(keep) if folded[k] != 0}
    for i, k in bad.items():
        dropped.append((names[i], _not_a_homography(objs[i], imgs[i], folded[k], n_tri[k])))
    keep_k = [k for k, i in enumerate(keep) if i not in bad]
    kept, mirrored = _mirrored(keep_k, orient, [names[i] for i in keep])
    dropped.extend(mirrored)
    order = {vn: j for j, vn in enumerate(names)}
    dropped.sort(key=lambda d: order.get(d[0], len(names)))
    return [keep[k] for k in kept], dropped, None


def _per_board(boards: Sequence[np.ndarray], test) -> np.ndarray:
    """``test(boards)`` (one value per point set) evaluated once per distinct board: the views
    of one calibration usually show the same board points, so the board-side checks run on
    one point set instead of all."""
    first: dict[bytes, int] = {}
    distinct, which = [], []
    for b in boards:
        k = first.setdefault(b.tobytes(), len(distinct))
        if k == len(distinct):
            distinct.append(b)
        which.append(k)
    return np.asarray(test(distinct))[np.array(which, np.int64)]


def _repeated_points(views: Sequence[np.ndarray]) -> np.ndarray:
    """Whether each (N_v, 2) point set holds the same point twice, in one sort of all points
    (by view, then x, then y: equal points become neighbours)."""
    counts = np.array([v.shape[0] for v in views])
    vid = np.repeat(np.arange(len(views)), counts)
    p = np.concatenate(views)
    order = np.lexsort((p[:, 1], p[:, 0], vid))
    sv, sp = vid[order], p[order]
    same = (sv[1:] == sv[:-1]) & (sp[1:, 0] == sp[:-1, 0]) & (sp[1:, 1] == sp[:-1, 1])
    return np.bincount(sv[1:][same], minlength=len(views)) > 0


def _outside_image(imgs: Sequence[np.ndarray], size: tuple[int, int]) -> str | None:
    """Why the image points do not fit the image size (None when they do): a detected corner
    lies inside the image, up to :data:`IMAGE_MARGIN` of its larger side."""
    q = np.concatenate(imgs)
    lo, hi = q.min(axis=0), q.max(axis=0)
    w, h = size
    tol = IMAGE_MARGIN * max(w, h)

    def fits(w, h):
        return bool(np.all(lo >= -0.5 - tol) and hi[0] <= w - 0.5 + tol and hi[1] <= h - 0.5 + tol)

    if fits(w, h):
        return None
    hint = " (width and height swapped?)" if fits(h, w) else " (wrong image_size?)"
    return (f"image points span x {lo[0]:.1f}…{hi[0]:.1f}, y {lo[1]:.1f}…{hi[1]:.1f} px, "
            f"outside the {w}x{h} image{hint}")


def _non_finite(objs, imgs, names) -> str | None:
    """The first view with a NaN or inf coordinate and its points, or None (one pass when
    everything is finite)."""
    if not objs or (np.isfinite(np.concatenate(objs)).all()
                    and np.isfinite(np.concatenate(imgs)).all()):
        return None
    for vn, o, q in zip(names, objs, imgs, strict=True):
        bad = np.flatnonzero(~(np.all(np.isfinite(o), 1) & np.all(np.isfinite(q), 1)))
        if bad.size:
            return f"{vn}: NaN or inf coordinates at point(s) {bad[:10].tolist()}"
    return None


def check_views(
    objs: Sequence[np.ndarray], imgs: Sequence[np.ndarray], names: Sequence[str]
) -> None:
    """Raise an :class:`InputError` naming the first view that is not usable on its own
    (NaN/inf, fewer than :data:`MIN_POINTS` points, board points off z = 0, collinear board or
    image points); normalised input as :func:`normalise_views` returns it."""
    non_finite = _non_finite(objs, imgs, names)
    if non_finite is not None:
        raise InputError(non_finite)
    _, dropped, off_plane = _bad_views(objs, imgs, names)
    if off_plane is not None:
        raise InputError(f"{off_plane}: board points must lie on the plane z = 0")
    if dropped:
        raise InputError(f"{dropped[0][0]}: {dropped[0][1]}")


def screen_views(problem: Any, name: str = "", check_planes: bool = True) -> ScreenedViews:
    """Normalise (:func:`normalise_views`) and screen one camera's views (module docstring).

    ``check_planes=False`` leaves out the parallel-planes test (:func:`screen_many` runs it for
    many problems at once). Malformed input raises; bad data gives a status (see
    :meth:`ScreenedViews.raise_if_bad`).
    """
    objs, imgs, size, names = normalise_views(problem, name)

    def out(status, message, keep=(), dropped=()):
        keep = list(keep)
        return ScreenedViews(
            name,
            status,
            message,
            size,
            tuple(names[i] for i in keep),
            tuple(objs[i] for i in keep),
            tuple(imgs[i] for i in keep),
            tuple(dropped),
        )

    if not objs or all(o.shape[0] == 0 for o in objs):
        return out(Status.empty.name, "no views with points")
    non_finite = _non_finite(objs, imgs, names)
    if non_finite is not None:
        return out(Status.non_finite.name, non_finite)
    outside = _outside_image([q for q in imgs if q.size], size)
    if outside is not None:
        return out(Status.degenerate.name, outside)
    keep, dropped, off_plane = _bad_views(objs, imgs, names)
    if off_plane is not None:
        return out(Status.degenerate.name,
                   f"{off_plane}: board points must lie on the plane z = 0", keep, dropped)
    if len(keep) < MIN_VIEWS:
        return out(
            Status.degenerate.name,
            f"calibration needs at least {MIN_VIEWS} usable views ({MIN_POINTS}+ points in "
            f"general position), got {len(keep)}",
            keep,
            dropped,
        )
    views = out(None, "", keep, dropped)
    if check_planes and planes_parallel(views.object_points, views.image_points, size):
        return _parallel(views)
    return views


def _first_pair_may_be_parallel(items: Sequence[ScreenedViews]) -> np.ndarray:
    """Per problem, whether its first two board normals are within the parallel threshold (so
    that :func:`planes_parallel` must look at the others): all problems whose two views have
    the same point count in one batched homography computation."""
    out = np.ones(len(items), bool)
    cos_max = math.cos(math.radians(PARALLEL_PLANES_DEG))
    groups: dict[int, list[int]] = {}
    for k, it in enumerate(items):
        n0, n1 = it.object_points[0].shape[0], it.object_points[1].shape[0]
        if n0 == n1:
            groups.setdefault(n0, []).append(k)
    for ks in groups.values():
        src = np.stack([items[k].object_points[v][:, :2] for k in ks for v in (0, 1)])
        dst = np.stack([items[k].image_points[v] for k in ks for v in (0, 1)])
        K = np.repeat(np.stack([_start_matrix(items[k].image_size) for k in ks]), 2, axis=0)
        n = _board_normals(K, find_homographies_host(src, dst)).reshape(len(ks), 2, 3)
        out[ks] = ~(np.abs(np.sum(n[:, 0] * n[:, 1], axis=1)) <= cos_max)
    return out


def screen_many(problems: Sequence[Any], names: Sequence[str]) -> list[ScreenedViews]:
    """:func:`screen_views` of every problem, the common case of the parallel-planes test (the
    first two views already differ) batched over the problems."""
    screened = [screen_views(p, n, check_planes=False) for p, n in zip(problems, names,
                                                                       strict=True)]
    ok = [k for k, p in enumerate(screened) if p.status is None]
    maybe = _first_pair_may_be_parallel([screened[k] for k in ok])
    for k in np.asarray(ok, dtype=np.int64)[maybe]:
        it = screened[k]
        if planes_parallel(it.object_points, it.image_points, it.image_size):
            screened[k] = _parallel(it)
    return screened


# ----------------------------------------------------------------------------- padding


def bucket(n: int) -> int:
    """Round ``n`` up to the grid 1…16, then eight sizes per octave (16, 18, …, 32, 36, …, 64,
    72, …): padding costs at most 12.5 % and batches whose sizes differ a little share one
    shape."""
    if n <= 16:
        return max(int(n), 1)
    e = 2 ** (math.floor(math.log2(n)) - 3)
    return int(math.ceil(n / e) * e)


def coarse_size(n_views: int, n_points: int) -> tuple[int, int]:
    """The padded (V, N) of a single calibration: multiples of :data:`VIEW_BUCKET` and
    :data:`POINT_BUCKET`, so that calibrations of most sizes share a few compiled programs."""
    return (-(-n_views // VIEW_BUCKET) * VIEW_BUCKET, -(-n_points // POINT_BUCKET) * POINT_BUCKET)


FIT_VIEWS_EXACT = 16  # single calibrations of 9…16 views are not padded in views (see fit_size)


def fit_size(n_views: int, n_points: int) -> tuple[int, int]:
    """The padded (V, N) of the program :func:`jaxcal.calib.calibrate` runs: finer than
    :func:`coarse_size`, since the fit's work grows with V·N (the Jacobian and ``JᵀJ`` of every
    padded point are computed, with weight 0) while a new size only costs one more compiled
    program. Views: up to 8 → 8, 9…:data:`FIT_VIEWS_EXACT` as they are, more → a multiple of
    :data:`VIEW_BUCKET`. Points per view: a multiple of 8 up to 64, of 16 up to 128, else of
    :data:`POINT_BUCKET`. The bundled 13 views of 54 points run at 13×56 instead of 16×64 (29 %
    fewer padded points; docs/startup.md, "Steady-state latency of ``calibrate()``")."""
    if n_views <= VIEW_BUCKET:
        V = VIEW_BUCKET
    elif n_views <= FIT_VIEWS_EXACT:
        V = int(n_views)
    else:
        V = -(-n_views // VIEW_BUCKET) * VIEW_BUCKET
    step = 8 if n_points <= 64 else 16 if n_points <= 128 else POINT_BUCKET
    return V, max(-(-int(n_points) // step) * step, step)


def next_pow2(n: int) -> int:
    """The smallest power of two ≥ ``n`` (1 for n ≤ 1)."""
    return 1 << max(int(n) - 1, 0).bit_length()


@dataclasses.dataclass(frozen=True)
class Padded:
    """Problems stacked to a common shape: o (B, V, N, 3), q (B, V, N, 2), w (B, V, N) point
    weights (1 real, 0 filler), size (B, 2)."""

    o: np.ndarray
    q: np.ndarray
    w: np.ndarray
    size: np.ndarray


def pad_views(items: Sequence[ScreenedViews], V: int, N: int) -> Padded:
    """Stack fit-ready problems into (B, V, N) arrays; padding copies real data with weight 0.

    Padded points repeat the view's first point and padded views repeat the problem's first
    view, so every entry is finite and well-conditioned, and weight 0 keeps it out of the fit.
    """
    B = len(items)
    o = np.zeros((B, V, N, 3))
    q = np.zeros((B, V, N, 2))
    w = np.zeros((B, V, N))
    size = np.zeros((B, 2))
    for b, it in enumerate(items):
        size[b] = it.image_size
        for v, (ov, qv) in enumerate(zip(it.object_points, it.image_points, strict=True)):
            n = ov.shape[0]
            o[b, v, :n], q[b, v, :n], w[b, v, :n] = ov, qv, 1.0
            o[b, v, n:], q[b, v, n:] = ov[0], qv[0]
        nv = it.n_views
        o[b, nv:], q[b, nv:] = o[b, 0], q[b, 0]
    return Padded(o, q, w, size)


def build_views(
    object_points: Sequence,
    image_points: Sequence,
    image_size: Any,
    view_names: Sequence[str] | None = None,
    *,
    on_bad_view: str = "raise",
    name: str = "",
) -> ScreenedViews:
    """Screened, fit-ready views of one camera, or an :class:`InputError`: the camera of a
    one-camera :func:`build_problem` (:func:`screen_views` for the status form).

    Args:
      object_points: V arrays (N_i, 3) (or (N_i, 2), z = 0 implied), board units.
      image_points: V arrays (N_i, 2), pixels (OpenCV's pixel centres).
      image_size: (width, height), pixels.
      view_names: V names used in messages and results (default ``view 0``, ``view 1``, …).
      on_bad_view: ``"raise"`` (an :class:`InputError` naming the first bad view) or ``"drop"``
        (bad views are left out and listed in ``dropped_views``).
      name: prefix of the messages ('' for none).
    """
    views = (object_points, image_points, image_size, view_names)
    return build_problem([views], [name], on_bad_view=on_bad_view).cameras[0]


# ----------------------------------------------------------------------------- N cameras


@dataclasses.dataclass(frozen=True)
class Problem:
    """The screened observations of N cameras × F frames (a mono calibration is N = 1).

    A frame is one placement of the board; each camera sees any subset of the frames. Camera
    ``c``'s kept views are ``cameras[c]`` (a view's name is its frame's name) and
    ``frame_index[c]`` (V_c,) says which frame each one is.

    Attributes:
      cameras: N :class:`ScreenedViews`, fit-ready.
      frame_names: F names, the union of the cameras' view names in order of first appearance.
      frame_index: N int arrays, the frame of each kept view.
    """

    cameras: tuple[ScreenedViews, ...]
    frame_names: tuple[str, ...]
    frame_index: tuple[np.ndarray, ...]

    @property
    def seen(self) -> np.ndarray:
        """(N, F) bool: camera c saw frame f."""
        out = np.zeros((len(self.cameras), len(self.frame_names)), bool)
        for c, idx in enumerate(self.frame_index):
            out[c, idx] = True
        return out

    def padded(self, F: int, N: int) -> Padded:
        """(N cameras, F ≥ frames, N ≥ points) arrays: camera c's view of frame f at ``[c, f]``;
        a frame a camera did not see (and every padding entry) holds finite filler of weight 0.
        """
        P = pad_views(self.cameras, F, N)
        for c, idx in enumerate(self.frame_index):
            order = np.zeros(F, np.int64)  # filler rows: copies of the first kept view
            order[idx] = np.arange(len(idx))
            w = np.zeros((F, N))
            w[idx] = P.w[c, : len(idx)]
            P.o[c], P.q[c], P.w[c] = P.o[c][order], P.q[c][order], w
        return P


def build_problem(
    cameras: Sequence[Any], names: Sequence[str] | None = None, *, on_bad_view: str = "raise"
) -> Problem:
    """Screen every camera's views and match them into frames by view name.

    Args:
      cameras: per camera ``(object_points, image_points, image_size[, view_names])`` or a
        ``CornerSet`` (:func:`normalise_views`); views of the same frame share their name.
      names: camera names for messages (default ``camera 0``, … ; '' for a single camera).
      on_bad_view: as :func:`build_views`, per camera.

    Raises:
      InputError: a camera's views (named, see :meth:`ScreenedViews.raise_if_bad`), or cameras
        that share no frame with camera 0, directly or through other cameras (the relative
        poses of a rig cannot be linked).
    """
    if not cameras:
        raise InputError("cameras: expected at least one camera, got none")
    if names is None:
        names = [""] if len(cameras) == 1 else [f"camera {c}" for c in range(len(cameras))]
    if len(names) != len(cameras):
        raise InputError(f"names: {len(names)} names for {len(cameras)} cameras")
    views = tuple(screen_views(cam, str(n)).raise_if_bad(on_bad_view)
                  for cam, n in zip(cameras, names, strict=True))
    frames = list(dict.fromkeys(v for cam in views for v in cam.view_names))
    where = {f: k for k, f in enumerate(frames)}
    index = tuple(np.array([where[v] for v in cam.view_names], np.int64) for cam in views)
    problem = Problem(views, tuple(frames), index)
    linked = np.zeros(len(views), bool)
    linked[0], seen = True, problem.seen
    for _ in range(len(views)):  # grow camera 0's component over shared frames
        linked |= (seen & seen[linked].any(axis=0)).any(axis=1)
    if not linked.all():
        lost = [str(names[c]) for c in np.flatnonzero(~linked)]
        raise InputError(f"cameras {lost} share no frame with {names[0]!r}, directly or through "
                         "other cameras: their poses cannot be linked to it")
    return problem
