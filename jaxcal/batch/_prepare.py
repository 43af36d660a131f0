"""Host-side preparation of a batch: normalise the items, screen them, pad them (numpy only).

Each item is screened before anything is traced, so bad data never enters the batch:

- ``empty``: no views, or no view with any point;
- ``non_finite``: a NaN or inf coordinate anywhere in the item;
- ``degenerate``: board points off the plane z = 0, fewer than 3 usable views, or every board
  plane parallel to the first one (Zhang's degenerate configuration, the same test as
  :func:`jaxcal.calib.calibrate`: normals within ``PARALLEL_PLANES_DEG``).

A view with fewer than 4 points, or with collinear board or image points, is dropped from its
item (and reported in the item's ``dropped_views``); :func:`jaxcal.calib.calibrate` raises on such
a view instead. Items that pass are padded to a common ``(V, N)`` taken from a grid of sizes
(:func:`bucket`), so batches of similar items share one compiled program.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from jaxcal._errors import InputError
from jaxcal.calib.calibrate import PARALLEL_PLANES_DEG
from jaxcal.geometry.homography import COLLINEAR_RTOL

MIN_POINTS = 4
MIN_VIEWS = 3
PLANE_RTOL = 1e-9  # |z| of board points relative to their extent (as make_observations)


@dataclasses.dataclass(frozen=True)
class PreparedItem:
    """One screened item.

    Attributes:
      name: item name.
      status: ``None`` when the item is to be fitted, else ``empty``/``non_finite``/``degenerate``.
      message: why the item was screened out ('' otherwise).
      image_size: (width, height).
      view_names: names of the views kept.
      object_points, image_points: the kept views, (N_i, 3) and (N_i, 2) float64.
      dropped_views: (view name, reason) of views left out.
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


def bucket(n: int) -> int:
    """Round ``n`` up to the grid 1…16, then eight sizes per octave (16, 18, …, 32, 36, …, 64,
    72, …).

    Padding costs at most 12.5 % and batches whose sizes differ a little share one shape.
    """
    if n <= 16:
        return max(int(n), 1)
    e = 2 ** (math.floor(math.log2(n)) - 3)
    return int(math.ceil(n / e) * e)


def next_pow2(n: int) -> int:
    """The smallest power of two ≥ ``n`` (1 for n ≤ 1)."""
    return 1 << max(int(n) - 1, 0).bit_length()


def _as_array(item: str, what: str, a: Any, width: int) -> np.ndarray:
    try:
        x = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{item}: {what} is not a numeric array ({exc})") from None
    if x.size == 0:
        return np.zeros((0, width))
    if x.ndim == 2 and width == 3 and x.shape[1] == 2:  # board points given without z
        x = np.concatenate([x, np.zeros((x.shape[0], 1))], axis=1)
    if x.ndim != 2 or x.shape[1] != width:
        raise InputError(f"{item}: {what}: expected shape (N, {width}), got {x.shape}")
    return x


def _image_size(item: str, size: Any) -> tuple[int, int]:
    try:
        w, h = (float(size[0]), float(size[1]))
        if len(size) != 2:
            raise ValueError
    except (TypeError, ValueError, IndexError):
        raise InputError(f"{item}: image_size: expected (width, height), got {size!r}") from None
    if not (
        math.isfinite(w) and math.isfinite(h) and w > 0 and h > 0 and w == int(w) and h == int(h)
    ):
        raise InputError(f"{item}: image_size: expected two positive integers, got {size!r}")
    return int(w), int(h)


def normalise_item(problem: Any, name: str) -> tuple[list, list, tuple[int, int], list[str]]:
    """``(object_points, image_points, image_size[, view_names])`` or a ``CornerSet`` → lists.

    Raises:
      InputError: naming the item, for a malformed item (not a tuple of 3 or 4, counts that do
        not match, arrays of the wrong shape).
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
            f"{name}: expected (object_points, image_points, image_size[, view_names]) or a "
            f"CornerSet, got {type(problem).__name__}"
        )
    objs, imgs = list(objs), list(imgs)
    if len(objs) != len(imgs):
        raise InputError(
            f"{name}: {len(objs)} views of board points but {len(imgs)} of image points"
        )
    names = [f"view {i}" for i in range(len(objs))] if names is None else [str(n) for n in names]
    if len(names) != len(objs):
        raise InputError(f"{name}: {len(names)} view names for {len(objs)} views")
    o_list, q_list = [], []
    for vn, o, q in zip(names, objs, imgs, strict=True):
        o = _as_array(name, f"object_points of {vn}", o, 3)
        q = _as_array(name, f"image_points of {vn}", q, 2)
        if o.shape[0] != q.shape[0]:
            raise InputError(
                f"{name}: {vn}: {o.shape[0]} board points but {q.shape[0]} image points"
            )
        o_list.append(o)
        q_list.append(q)
    return o_list, q_list, _image_size(name, size), names


def _collinear_views(views: Sequence[np.ndarray]) -> np.ndarray:
    """Whether each (N_v, 2) point set (N_v ≥ 1) is collinear, ``σ_min < COLLINEAR_RTOL·σ_max``
    for the singular values of the centred points, in one pass over all points: the
    eigenvalues of each 2×2 scatter matrix in closed form (``λ_min = det/λ_max``)."""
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
    return (lam_max == 0.0) | (lam_min < COLLINEAR_RTOL**2 * lam_max)


def homography_np(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Normalised DLT homography ``dst ~ H [src, 1]`` (numpy twin of ``find_homography``)."""
    return _homographies_np(src[None], dst[None])[0]


def _hartley_batch(p: np.ndarray) -> np.ndarray:
    """Hartley similarities (V, 3, 3) taking each of the (V, N, 2) point sets to centroid 0 and
    mean distance √2."""
    c = p.mean(axis=1)
    d = np.linalg.norm(p - c[:, None], axis=2).mean(axis=1)
    s = np.where(d > 0, math.sqrt(2.0) / np.where(d > 0, d, 1.0), 1.0)
    T = np.zeros((p.shape[0], 3, 3))
    T[:, 0, 0] = T[:, 1, 1] = s
    T[:, 0, 2], T[:, 1, 2] = -s * c[:, 0], -s * c[:, 1]
    T[:, 2, 2] = 1.0
    return T


def _homographies_np(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """:func:`homography_np` of a stack of views (V, N, 2) → (V, 3, 3)."""
    Ts, Td = _hartley_batch(src), _hartley_batch(dst)
    x = src[..., 0] * Ts[:, 0, 0, None] + Ts[:, 0, 2, None]
    y = src[..., 1] * Ts[:, 1, 1, None] + Ts[:, 1, 2, None]
    u = dst[..., 0] * Td[:, 0, 0, None] + Td[:, 0, 2, None]
    v = dst[..., 1] * Td[:, 1, 1, None] + Td[:, 1, 2, None]
    z, o = np.zeros_like(x), np.ones_like(x)
    A = np.concatenate(
        [
            np.stack([z, z, z, -x, -y, -o, v * x, v * y, v], -1),
            np.stack([x, y, o, z, z, z, -u * x, -u * y, -u], -1),
        ],
        axis=1,
    )
    _, _, vt = np.linalg.svd(A, full_matrices=False)
    H = np.linalg.solve(Td, vt[:, -1].reshape(-1, 3, 3) @ Ts)
    return H / H[:, 2:, 2:]


def planes_parallel(
    objs: Sequence[np.ndarray], imgs: Sequence[np.ndarray], image_size: tuple[int, int]
) -> bool:
    """Every board normal (from the homography, with f = max(w, h)) within the threshold."""
    K = _start_matrix(image_size)
    cos_max = math.cos(math.radians(PARALLEL_PLANES_DEG))

    def normals(idx):
        """Board normals of views ``idx``: stacked where their point counts agree."""
        sizes = {objs[i].shape[0] for i in idx}
        if len(sizes) == 1:
            Hs = _homographies_np(np.stack([objs[i][:, :2] for i in idx]),
                                  np.stack([imgs[i] for i in idx]))
        else:
            Hs = np.stack([homography_np(objs[i][:, :2], imgs[i]) for i in idx])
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


def screen_item(problem: Any, name: str, check_planes: bool = True) -> PreparedItem:
    """Normalise and screen one item (see the module docstring); ``check_planes=False`` leaves
    out the parallel-planes test (:func:`screen_items` runs it for many items at once)."""
    objs, imgs, size, names = normalise_item(problem, name)

    def out(status, message, keep=(), dropped=()):
        keep = list(keep)
        return PreparedItem(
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
        return out("empty", "no views with points")
    if not (np.isfinite(np.concatenate(objs)).all() and np.isfinite(np.concatenate(imgs)).all()):
        finite = [
            bool(np.all(np.isfinite(o)) and np.all(np.isfinite(q)))
            for o, q in zip(objs, imgs, strict=True)
        ]
        v = finite.index(False)
        o, q = objs[v], imgs[v]
        bad = np.flatnonzero(~(np.all(np.isfinite(o), 1) & np.all(np.isfinite(q), 1)))
        return out("non_finite", f"{names[v]}: NaN or inf at point(s) {bad[:10].tolist()}")
    keep, dropped = [], []
    enough = [i for i, o in enumerate(objs) if o.shape[0] >= MIN_POINTS]
    if enough:
        # every usable view's checks in one pass over its points
        o_all = np.concatenate([objs[i] for i in enough])
        starts = np.concatenate([[0], np.cumsum([objs[i].shape[0] for i in enough])[:-1]])
        z_max = np.maximum.reduceat(np.abs(o_all[:, 2]), starts)
        xy_max = np.maximum.reduceat(np.max(np.abs(o_all[:, :2]), axis=1), starts)
        off_plane = z_max > PLANE_RTOL * np.maximum(1.0, xy_max)
        flat = _collinear_views([objs[i][:, :2] for i in enough]) | _collinear_views(
            [imgs[i] for i in enough]
        )
    usable = {i: k for k, i in enumerate(enough)}
    for i, vn in enumerate(names):
        if i not in usable:
            dropped.append((vn, f"{objs[i].shape[0]} points (needs {MIN_POINTS})"))
            continue
        k = usable[i]
        if off_plane[k]:
            return out("degenerate", f"{vn}: board points must lie on the plane z = 0")
        if flat[k]:
            dropped.append((vn, "collinear points"))
            continue
        keep.append(i)
    if len(keep) < MIN_VIEWS:
        return out(
            "degenerate",
            f"{len(keep)} usable views (needs {MIN_VIEWS} with "
            f"{MIN_POINTS}+ points in general position)",
            keep,
            dropped,
        )
    item = out(None, "", keep, dropped)
    if check_planes and planes_parallel(item.object_points, item.image_points, size):
        return _parallel(item)
    return item


def _parallel(item: PreparedItem) -> PreparedItem:
    return dataclasses.replace(
        item,
        status="degenerate",
        message=f"all {item.n_views} board planes are parallel (normals within "
        f"{PARALLEL_PLANES_DEG}°): Zhang's method needs different orientations",
    )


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


def _first_pair_may_be_parallel(items: Sequence[PreparedItem]) -> np.ndarray:
    """Per item, whether its first two board normals are within the parallel threshold (so
    that :func:`planes_parallel` must look at the others): all items whose two views have the
    same point count in one batched homography computation."""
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
        n = _board_normals(K, _homographies_np(src, dst)).reshape(len(ks), 2, 3)
        out[ks] = ~(np.abs(np.sum(n[:, 0] * n[:, 1], axis=1)) <= cos_max)
    return out


def screen_items(problems: Sequence[Any], names: Sequence[str]) -> list[PreparedItem]:
    """:func:`screen_item` of every item, the common case of the parallel-planes test (the first
    two views already differ) batched over the items."""
    prepared = [screen_item(p, n, check_planes=False) for p, n in zip(problems, names, strict=True)]
    ok = [k for k, p in enumerate(prepared) if p.status is None]
    maybe = _first_pair_may_be_parallel([prepared[k] for k in ok])
    for k in np.asarray(ok, dtype=np.int64)[maybe]:
        it = prepared[k]
        if planes_parallel(it.object_points, it.image_points, it.image_size):
            prepared[k] = _parallel(it)
    return prepared


@dataclasses.dataclass(frozen=True)
class Padded:
    """Items stacked to a common shape: o (B, V, N, 3), q (B, V, N, 2), w (B, V, N), size (B, 2)."""

    o: np.ndarray
    q: np.ndarray
    w: np.ndarray
    size: np.ndarray


def pad_items(items: Sequence[PreparedItem], V: int, N: int) -> Padded:
    """Stack fit-ready items into (B, V, N) arrays; padding copies real data with zero weight.

    Padded points repeat the view's first point and padded views repeat the item's first view,
    so every array entry is finite and well-conditioned, and weight 0 keeps them out of the fit.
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
