"""Corner observations of a planar target, padded and masked so views of any size batch together."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcal.calib.problem import check_views, normalise_views


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Observations:
    """Board corners seen in V views, padded to N points per view.

    Attributes:
      object_points: (V, N, 3) corner positions in the board frame (z = 0), board units.
      image_points: (V, N, 2) detected corners in pixels (OpenCV's pixel-centre convention).
      mask: (V, N) bool, true for real points (padding and rejected points are false).
    Masked entries carry finite filler values and no weight. A pytree (a frozen dataclass
    registered with ``jax.tree_util``), all three fields traced.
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


def make_observations(
    object_points: Sequence,
    image_points: Sequence,
    names: Sequence[str] | None = None,
) -> Observations:
    """Validate and pad per-view lists of corners, each view usable on its own (the per-view
    checks of :func:`jaxcal.calib.problem.check_views`; none across views).

    Args:
      object_points: V arrays (N_i, 3) (or (N_i, 2), z = 0 implied) in the board frame.
      image_points: V arrays (N_i, 2) in pixels.
      names: view names used in error messages (default ``view 0``, ``view 1``, ...).

    Raises:
      InputError: naming the view, for mismatched counts, too few points, NaN/inf, board points
        off the z = 0 plane, or collinear board or image points.
    """
    objs, imgs, _, names = normalise_views((object_points, image_points, (1, 1), names))
    check_views(objs, imgs, names)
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
