"""Numerically safe elementary functions (finite values and gradients at 0)."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array


def safe_norm(v: Array, axis: int = -1) -> Array:
    """Euclidean norm over ``axis`` whose gradient at the origin is 0 instead of NaN."""
    sq = jnp.sum(v * v, axis=axis)
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)
