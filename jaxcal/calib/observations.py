"""Corner observations of a planar target, padded and masked so views of any size batch together."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcal._errors import InputError


class Observations(eqx.Module):
    """Board corners seen in V views, padded to N points per view.

    Attributes:
      object_points: (V, N, 3) corner positions in the board frame (z = 0), board units.
      image_points: (V, N, 2) detected corners in pixels (OpenCV's pixel-centre convention).
      mask: (V, N) bool, true for real points (padding and rejected points are false).
    Masked entries carry finite filler values and no weight.
    """

    object_points: Array
    image_points: Array
    mask: Array

    @property
    def n_views(self) -> int:
        return self.object_points.shape[0]

    def view_mask(self) -> Array:
        """(V,) true for views with at least one point."""
        return jnp.any(self.mask, axis=-1)


def _as_points(name: str, a, last: int) -> np.ndarray:
    try:
        x = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: not a numeric array ({exc})") from None
    if x.ndim == 2 and last == 3 and x.shape[1] == 2:  # board points given without z
        x = np.concatenate([x, np.zeros((x.shape[0], 1))], axis=1)
    if x.ndim != 2 or x.shape[1] != last:
        raise InputError(f"{name}: expected shape (N, {last}), got {x.shape}")
    return x


def make_observations(
    object_points: Sequence,
    image_points: Sequence,
    names: Sequence[str] | None = None,
    min_points: int = 4,
) -> Observations:
    """Validate and pad per-view lists of corners.

    Args:
      object_points: V arrays (N_i, 3) (or (N_i, 2), z = 0 implied) in the board frame.
      image_points: V arrays (N_i, 2) in pixels.
      names: view names used in error messages (default ``view 0``, ``view 1``, ...).
      min_points: fewest points a view may have.

    Raises:
      InputError: naming the view, for mismatched counts, too few points, NaN/inf, board points
        off the z = 0 plane, or collinear board points.
    """
    if len(object_points) != len(image_points):
        raise InputError(
            f"object_points/image_points: {len(object_points)} views of board points but "
            f"{len(image_points)} views of image points"
        )
    names = list(names) if names is not None else [f"view {i}" for i in range(len(object_points))]
    if len(names) != len(object_points):
        raise InputError(f"names: expected {len(object_points)} names, got {len(names)}")
    objs, imgs = [], []
    for name, o, q in zip(names, object_points, image_points, strict=True):
        o = _as_points(f"object_points of {name}", o, 3)
        q = _as_points(f"image_points of {name}", q, 2)
        if o.shape[0] != q.shape[0]:
            raise InputError(f"{name}: {o.shape[0]} board points but {q.shape[0]} image points")
        if o.shape[0] < min_points:
            raise InputError(f"{name}: needs at least {min_points} points, got {o.shape[0]}")
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(q))):
            bad = np.where(~(np.all(np.isfinite(o), 1) & np.all(np.isfinite(q), 1)))[0]
            raise InputError(f"{name}: NaN or inf coordinates at point(s) {bad[:10].tolist()}")
        if np.max(np.abs(o[:, 2])) > 1e-9 * max(1.0, np.max(np.abs(o[:, :2]))):
            raise InputError(f"{name}: board points must lie on the plane z = 0")
        centred = o[:, :2] - o[:, :2].mean(0)
        sv = np.linalg.svd(centred, compute_uv=False)
        if sv[1] <= 1e-9 * max(sv[0], 1e-300):
            raise InputError(f"{name}: board points are collinear")
        objs.append(o)
        imgs.append(q)
    return pad_observations(objs, imgs)


def pad_observations(
    objs: Sequence[np.ndarray], imgs: Sequence[np.ndarray], n_max: int | None = None
):
    """Stack per-view arrays into an :class:`Observations`, padding with masked copies."""
    n_max = n_max or max(o.shape[0] for o in objs)
    V = len(objs)
    O = np.zeros((V, n_max, 3))
    Q = np.zeros((V, n_max, 2))
    M = np.zeros((V, n_max), bool)
    for i, (o, q) in enumerate(zip(objs, imgs, strict=True)):
        n = o.shape[0]
        O[i, :n], Q[i, :n], M[i, :n] = o, q, True
        if 0 < n < n_max:  # finite, harmless filler
            O[i, n:], Q[i, n:] = o[0], q[0]
    return Observations(jnp.asarray(O), jnp.asarray(Q), jnp.asarray(M))
