"""Hand-eye costs as quartic polynomials in unit quaternions, translations eliminated.

With ``R(q)`` the (homogeneous quadratic) rotation of a quaternion ``q = (w, x, y, z)``,

    vec R(q) = M m(q),   m(q) = (w², wx, wy, wz, x², xy, xz, y², yz, z²)

(row-major ``vec``; ``M`` is 9×10), every residual of ``A X = X B`` and ``A X = Z B`` is linear
in the quadratic monomials and in the translations:

- AX = XB over pairs ``k``: ``vec(R_A R − R R_B) = [(R_A ⊗ I) − (I ⊗ R_Bᵀ)] M m(q)`` and
  ``(R_A − I) t + t_A |q|² − R(q) t_B``;
- AX = ZB over poses ``i``: ``vec(R_A R_X − R_Z R_B)`` and
  ``[R_A, −I](t_X, t_Z) + t_A |q_Z|² − R(q_Z) t_B``.

The coefficient matrix ``C`` of the translations depends on the data only, so minimising over
them in closed form (``t* = −(CᵀC)⁻¹ Cᵀ G_t m``) leaves the reduced cost ``f = mᵀ Q m`` with
``Q = G_rᵀG_r + w²(G_tᵀG_t − G_tᵀC (CᵀC)⁻¹ CᵀG_t)``: a quartic in 4 variables (AX = XB) or 8
(AX = ZB, ``m = (m(q_X), m(q_Z))``), exact on the unit spheres. The translation weight ``w``
(1/length unit) balances the two parts; ``w = 1`` with metres is the plain Frobenius cost
``Σ‖A X − X B‖²_F`` of Heller, Henrion & Pajdla, "Hand-eye and robot-world calibration by
global polynomial optimization", ICRA 2014.

Everything here is pure ``jnp`` (jits and vmaps); :func:`quadratic_form_to_polynomial` is the
host-side conversion to the ``{exponent tuple: coefficient}`` dictionaries of
:func:`jaxcal.polyopt.solve`.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcal.geometry import se3

__all__ = [
    "MONOMIALS",
    "quadratic_monomials",
    "axxb_reduced",
    "axzb_reduced",
    "quadratic_form_to_polynomial",
    "unit_norm_equalities",
]

# The 10 quadratic monomials of a quaternion, as index pairs into (w, x, y, z).
MONOMIALS = tuple(itertools.combinations_with_replacement(range(4), 2))


def _rotation_monomial_matrix() -> np.ndarray:
    idx = {p: k for k, p in enumerate(MONOMIALS)}
    M = np.zeros((9, 10))

    def put(r, c, terms):
        for coef, a, b in terms:
            M[3 * r + c, idx[(min(a, b), max(a, b))]] += coef

    w, x, y, z = range(4)
    put(0, 0, [(1, w, w), (1, x, x), (-1, y, y), (-1, z, z)])
    put(0, 1, [(2, x, y), (-2, w, z)])
    put(0, 2, [(2, x, z), (2, w, y)])
    put(1, 0, [(2, x, y), (2, w, z)])
    put(1, 1, [(1, w, w), (-1, x, x), (1, y, y), (-1, z, z)])
    put(1, 2, [(2, y, z), (-2, w, x)])
    put(2, 0, [(2, x, z), (-2, w, y)])
    put(2, 1, [(2, y, z), (2, w, x)])
    put(2, 2, [(1, w, w), (-1, x, x), (-1, y, y), (1, z, z)])
    return M


_M = _rotation_monomial_matrix()
_E = np.array([1.0 if a == b else 0.0 for a, b in MONOMIALS])  # m(q)·_E = |q|²


def quadratic_monomials(q: Array) -> Array:
    """``m(q)``: ``(..., 4) -> (..., 10)`` in the order of :data:`MONOMIALS`."""
    return jnp.stack([q[..., a] * q[..., b] for a, b in MONOMIALS], axis=-1)


def _kron_left(R: Array) -> Array:  # (R ⊗ I) as a (..., 9, 9) map on row-major vec
    return jnp.einsum("...ij,ab->...iajb", R, jnp.eye(3)).reshape(R.shape[:-2] + (9, 9))


def _kron_right_t(R: Array) -> Array:  # (I ⊗ Rᵀ): vec(X R) = (I ⊗ Rᵀ) vec(X)
    return jnp.einsum("ij,...ba->...iajb", jnp.eye(3), R).reshape(R.shape[:-2] + (9, 9))


def _kron_vec_t(t: Array) -> Array:  # (I ⊗ tᵀ): R t = (I ⊗ tᵀ) vec(R), (..., 3, 9)
    return jnp.einsum("ij,...b->...ijb", jnp.eye(3), t).reshape(t.shape[:-1] + (3, 9))


def _reduce(G_r: Array, G_t: Array, C: Array, w: Array) -> tuple[Array, Array]:
    """``Q`` and the map ``T`` with ``t* = T m`` from stacked residual blocks."""
    CtC = jnp.einsum("kai,kaj->ij", C, C)
    CtG = jnp.einsum("kai,kaj->ij", C, G_t)
    T = -jnp.linalg.solve(CtC, CtG)
    Q = jnp.einsum("kai,kaj->ij", G_r, G_r) + w**2 * (
        jnp.einsum("kai,kaj->ij", G_t, G_t) + CtG.T @ T
    )
    return 0.5 * (Q + Q.T), T


@jax.jit
def axxb_reduced(A: Array, B: Array, translation_weight: float = 1.0) -> tuple[Array, Array]:
    """Reduced AX = XB cost ``f(q) = m(q)ᵀ Q m(q)`` and ``t*(q) = T m(q)``.

    Args:
      A, B: ``(K, 4, 4)`` motion pairs (``A_k X = X B_k``).
      translation_weight: ``w`` (1/length unit).

    Returns:
      ``Q`` (10×10, PSD) and ``T`` (3×10).
    """
    R_A, R_B = se3.rotation(A), se3.rotation(B)
    t_A, t_B = se3.translation(A), se3.translation(B)
    M = jnp.asarray(_M)
    G_r = (_kron_left(R_A) - _kron_right_t(R_B)) @ M
    G_t = t_A[..., :, None] * jnp.asarray(_E)[None, None, :] - _kron_vec_t(t_B) @ M
    C = R_A - jnp.eye(3)[None]
    return _reduce(G_r, G_t, C, jnp.asarray(translation_weight, dtype=jnp.float64))


@jax.jit
def axzb_reduced(A: Array, B: Array, translation_weight: float = 1.0) -> tuple[Array, Array]:
    """Reduced AX = ZB cost ``f = mᵀ Q m``, ``m = (m(q_X), m(q_Z))``, and ``(t_X, t_Z) = T m``.

    Args:
      A, B: ``(n, 4, 4)`` poses (``A_i X = Z B_i``).
      translation_weight: ``w`` (1/length unit).

    Returns:
      ``Q`` (20×20, PSD) and ``T`` (6×20).
    """
    R_A, R_B = se3.rotation(A), se3.rotation(B)
    t_A, t_B = se3.translation(A), se3.translation(B)
    n = A.shape[0]
    M = jnp.asarray(_M)
    G_r = jnp.concatenate([_kron_left(R_A) @ M, -_kron_right_t(R_B) @ M], axis=2)
    G_tz = t_A[..., :, None] * jnp.asarray(_E)[None, None, :] - _kron_vec_t(t_B) @ M
    G_t = jnp.concatenate([jnp.zeros((n, 3, 10)), G_tz], axis=2)
    C = jnp.concatenate([R_A, -jnp.broadcast_to(jnp.eye(3), (n, 3, 3))], axis=2)
    return _reduce(G_r, G_t, C, jnp.asarray(translation_weight, dtype=jnp.float64))


def quadratic_form_to_polynomial(Q: np.ndarray, n_quaternions: int) -> dict[tuple, float]:
    """``m ↦ mᵀ Q m`` as ``{exponent tuple: coefficient}`` in ``4·n_quaternions`` variables.

    ``m`` stacks the 10 monomials of each quaternion in turn (variables ``4k … 4k+3`` are the
    ``w, x, y, z`` of quaternion ``k``). Host-side (numpy).
    """
    Q = np.asarray(Q, dtype=np.float64)
    nv = 4 * n_quaternions
    mons = [(4 * k + a, 4 * k + b) for k in range(n_quaternions) for a, b in MONOMIALS]
    out: dict[tuple, float] = {}
    for i, (a, b) in enumerate(mons):
        for j, (c, d) in enumerate(mons):
            key = tuple(sum(v == u for u in (a, b, c, d)) for v in range(nv))
            out[key] = out.get(key, 0.0) + float(Q[i, j])
    return {k: v for k, v in out.items() if v != 0.0}


def unit_norm_equalities(n_quaternions: int) -> list[dict[tuple, float]]:
    """``|q_k|² − 1 = 0`` for each quaternion, as polynomial dictionaries."""
    nv = 4 * n_quaternions
    squares = [tuple(2 * (v == u) for v in range(nv)) for u in range(nv)]  # the monomials x_u²
    return [
        {(0,) * nv: -1.0, **dict.fromkeys(squares[4 * k : 4 * k + 4], 1.0)}
        for k in range(n_quaternions)
    ]
