"""Dense linear algebra for the small matrices of calibration, written in plain ``jnp`` ops.

Why not ``jnp.linalg``: on CPU those are LAPACK custom calls, one call per matrix of a batch,
which under ``vmap`` costs more than the arithmetic of a 6×6 system, and which (jaxlib < 0.11.2,
XLA:CPU) may deadlock when several CPU devices run them at once. The functions here are
unrolled over the (small) matrix size, or loop over it with ``fori_loop``, and are vectorised
over every leading axis, so a batch of systems is a handful of small kernels and a program
traced with them has no custom call (:func:`has_lapack_calls` checks a lowered program). The
calibration code calls the dispatchers at the end of this module, which pick ``jnp.linalg``
unless traced inside :func:`lapack_free_tracing` (the batch engine).

Sizes up to :data:`UNROLL_MAX` are unrolled; sizes above :data:`LOOP_MAX`
fall back to ``jnp.linalg`` in :func:`spd_solve` (n sequential steps of O(n²) work lose to
LAPACK there).
"""

from __future__ import annotations

import contextlib
import contextvars

import jax
import jax.numpy as jnp
import jax.scipy.linalg
from jax import Array

UNROLL_MAX = 9  # sizes up to this are unrolled (9: the DLT's 9×9): fast, the program grows as n²
LOOP_MAX = 24  # up to this a fori_loop over the columns; above, jnp.linalg (LAPACK)


def _cholesky_unrolled(A: Array) -> Array:
    n = A.shape[-1]
    idx = jnp.arange(n).reshape((1,) * (A.ndim - 2) + (n,))
    cols: list[Array] = []
    for j in range(n):
        v = A[..., :, j]
        if j:
            Lj = jnp.stack(cols, axis=-1)  # (..., n, j)
            v = v - jnp.einsum("...ik,...k->...i", Lj, Lj[..., j, :])
        d = jnp.sqrt(v[..., j])
        col = jnp.where(idx > j, v / d[..., None], 0.0)
        cols.append(jnp.where(idx == j, d[..., None], col))
    return jnp.stack(cols, axis=-1)


def _cho_solve_unrolled(L: Array, B: Array) -> Array:
    n = L.shape[-1]
    ys: list[Array] = []
    for i in range(n):
        s = B[..., i, :]
        if i:
            s = s - jnp.einsum("...k,...kc->...c", L[..., i, :i], jnp.stack(ys, axis=-2))
        ys.append(s / L[..., i, i, None])
    xs: list[Array] = [None] * n  # type: ignore[list-item]
    for i in reversed(range(n)):
        s = ys[i]
        if i < n - 1:
            s = s - jnp.einsum(
                "...k,...kc->...c", L[..., i + 1 :, i], jnp.stack(xs[i + 1 :], axis=-2)
            )
        xs[i] = s / L[..., i, i, None]
    return jnp.stack(xs, axis=-2)


def cholesky(A: Array) -> Array:
    """Lower Cholesky factor ``L`` (``A = L Lᵀ``) of symmetric positive definite ``A`` (..., n, n).

    Unrolled up to :data:`UNROLL_MAX`, else column by column in a ``fori_loop``; not positive
    definite ⇒ NaN entries (the caller treats them as a failed step)."""
    n = A.shape[-1]
    if n <= UNROLL_MAX:
        return _cholesky_unrolled(A)
    lead = (1,) * (A.ndim - 2)
    idx = jnp.arange(n).reshape(lead + (n,))

    def column(j, L):
        e = (idx == j).astype(A.dtype)  # (..., n) one-hot, broadcast over the batch
        # columns ≥ j of L are still zero, so L·L[j]ᵀ only sums over k < j
        Lrow = jnp.einsum("...jk,...j->...k", L, e)  # row j of L
        v = jnp.einsum("...ij,...j->...i", A, e) - jnp.einsum("...ik,...k->...i", L, Lrow)
        d = jnp.sqrt(jnp.sum(v * e, axis=-1, keepdims=True))
        col = jnp.where(idx > j, v / d, 0.0) + e * d
        return L + col[..., :, None] * e[..., None, :]

    return jax.lax.fori_loop(0, n, column, jnp.zeros_like(A))


def cho_solve(L: Array, b: Array) -> Array:
    """Solve ``L Lᵀ x = b``, ``b`` (..., n) or (..., n, k), given the factor of :func:`cholesky`."""
    vec = b.ndim == L.ndim - 1
    B = b[..., None] if vec else b
    n = L.shape[-1]
    if n <= UNROLL_MAX:
        X = _cho_solve_unrolled(L, B)
        return X[..., 0] if vec else X
    idx = jnp.arange(n)
    diag = jnp.diagonal(L, axis1=-2, axis2=-1)[..., None]  # (..., n, 1)
    Lt = jnp.swapaxes(L, -1, -2)
    lead = (1,) * (B.ndim - 2)

    def substitute(M, rhs, reverse):
        # unknowns not yet solved are zero, so row i of M·X sums over the solved ones only
        def step(k, X):
            i = n - 1 - k if reverse else k
            e = (idx == i).astype(L.dtype)
            s = jnp.einsum("i,...ic->...c", e, rhs - M @ X)
            xi = s / jnp.einsum("i,...ic->...c", e, diag)  # (..., c)
            return X + e.reshape(lead + (n, 1)) * xi[..., None, :]

        return jax.lax.fori_loop(0, n, step, jnp.zeros_like(rhs))

    X = substitute(Lt, substitute(L, B, False), True)
    return X[..., 0] if vec else X


def spd_solve(A: Array, b: Array) -> Array:
    """``A⁻¹ b`` for SPD ``A`` (..., n, n), ``b`` (..., n) or (..., n, k)."""
    return _lapack_solve(A, b) if A.shape[-1] > LOOP_MAX else cho_solve(cholesky(A), b)


def _lapack_solve(A: Array, b: Array) -> Array:
    """``jnp.linalg.solve`` for ``b`` (..., n) or (..., n, k)."""
    if b.ndim == A.ndim - 1:
        return jnp.linalg.solve(A, b[..., None])[..., 0]
    return jnp.linalg.solve(A, b)


def _cofactor3(A: Array) -> Array:
    c0 = jnp.cross(A[..., 1, :], A[..., 2, :])
    c1 = jnp.cross(A[..., 2, :], A[..., 0, :])
    c2 = jnp.cross(A[..., 0, :], A[..., 1, :])
    return jnp.stack([c0, c1, c2], axis=-2)  # rows: cofactors of rows 0, 1, 2


def det3(A: Array) -> Array:
    """Determinant of (..., 3, 3)."""
    return jnp.sum(A[..., 0, :] * jnp.cross(A[..., 1, :], A[..., 2, :]), axis=-1)


def inv3(A: Array) -> Array:
    """Inverse of (..., 3, 3) by the adjugate (NaN/inf where singular)."""
    C = _cofactor3(A)
    return jnp.swapaxes(C, -1, -2) / det3(A)[..., None, None]


def smallest_eigvec_psd(M: Array, iters: int = 16) -> Array:
    """Unit eigenvector of the smallest eigenvalue of symmetric PSD ``M`` (..., n, n).

    Inverse iteration on ``M + δI`` with a tiny shift ``δ = 1e-13·tr(M)``, so the factor exists
    when ``M`` is singular (the exact case); each iteration divides the other components by
    ``λ_k / λ_min``. The sign is arbitrary."""
    n = M.shape[-1]
    tr = jnp.trace(M, axis1=-2, axis2=-1)
    shift = 1e-13 * tr + jnp.finfo(M.dtype).tiny
    eye = jnp.eye(n, dtype=M.dtype).reshape((1,) * (M.ndim - 2) + (n, n))
    L = cholesky(M + shift[..., None, None] * eye)
    def step(_, x):
        x = cho_solve(L, x)
        return x / jnp.linalg.norm(x, axis=-1, keepdims=True)

    return jax.lax.fori_loop(0, iters, step, jnp.ones(M.shape[:-1], M.dtype) / jnp.sqrt(n))


def nearest_rotation(M: Array, iters: int = 10) -> Array:
    """Orthogonal polar factor of (..., 3, 3) ``M`` with ``det M > 0``: the rotation nearest to M
    in the Frobenius norm. Scaled Newton iteration ``X ← ½(γX + (γX)⁻ᵀ)``, ``γ = |det X|^(-1/3)``,
    which converges quadratically."""
    def step(_, X):
        d = det3(X)
        g = jnp.abs(d) ** (-1.0 / 3.0)
        return 0.5 * (g[..., None, None] * X + _cofactor3(X) / (g * d)[..., None, None])

    return jax.lax.fori_loop(0, iters, step, M)


def has_lapack_calls(lowered_text: str) -> bool:
    """Whether a lowered program (``jax.jit(f).lower(...).as_text()``) calls LAPACK."""
    return "lapack_" in lowered_text


# --- the switch: which implementation the calibration code traces ---------------------------
#
# ``jaxcal.calib`` and ``jaxcal.geometry`` call the dispatchers below. By default they trace the
# ``jnp.linalg`` (LAPACK) versions: fastest to compile and the reference numerics. Inside
# :func:`lapack_free_tracing` (the batch engine traces its programs there) they trace the
# plain-``jnp`` versions above, so that several CPU devices can run the program at once.

_LAPACK_FREE = contextvars.ContextVar("jaxcal_lapack_free", default=False)


@contextlib.contextmanager
def lapack_free_tracing(on: bool = True):
    """Within the block, programs traced by jaxcal's calibration code call no LAPACK kernel."""
    token = _LAPACK_FREE.set(on)
    try:
        yield
    finally:
        _LAPACK_FREE.reset(token)


def solve_spd(A: Array, b: Array) -> Array:
    """``A⁻¹ b`` for symmetric positive definite ``A``; ``b`` (..., n) or (..., n, k)."""
    return spd_solve(A, b) if _LAPACK_FREE.get() else _lapack_solve(A, b)


def solve_spd_cholesky(A: Array, b: Array) -> Array:
    """:func:`solve_spd` by a Cholesky factorisation (LAPACK ``potrf`` and two triangular solves)
    instead of ``jnp.linalg.solve``'s pivoted LU, whose pivots become a permutation in a small
    loop per call; NaN where ``A`` is not numerically positive definite. Inside
    :func:`lapack_free_tracing`, :func:`solve_spd`."""
    if _LAPACK_FREE.get():
        return spd_solve(A, b)
    L = jnp.linalg.cholesky(A)
    B = b[..., None] if b.ndim == A.ndim - 1 else b
    X = jax.scipy.linalg.cho_solve((L, True), B)
    return X[..., 0] if b.ndim == A.ndim - 1 else X


def solve3(A: Array, B: Array) -> Array:
    """``A⁻¹ B`` for a (..., 3, 3) ``A``."""
    return inv3(A) @ B if _LAPACK_FREE.get() else jnp.linalg.solve(A, B)


def null_vector(A: Array) -> Array:
    """Unit vector minimising ``|A x|`` (the smallest right singular vector of (m, n) ``A``)."""
    if _LAPACK_FREE.get():
        return smallest_eigvec_psd(A.T @ A)
    return jnp.linalg.svd(A, full_matrices=False)[2][-1]


def lstsq(A: Array, b: Array) -> Array:
    """Least-squares solution of ``A x ≈ b`` for (m, n) ``A`` of full column rank (0 if A = 0)."""
    if _LAPACK_FREE.get():
        n = A.shape[-1]
        return spd_solve(A.T @ A + 1e-300 * jnp.eye(n, dtype=A.dtype), A.T @ b)
    return jnp.linalg.lstsq(A, b)[0]


def rotation_from(M: Array) -> Array:
    """The rotation nearest to (3, 3) ``M`` with ``det M > 0`` (Frobenius norm)."""
    if _LAPACK_FREE.get():
        return nearest_rotation(M)
    u, _, vt = jnp.linalg.svd(M)
    d = jnp.sign(jnp.linalg.det(u @ vt))
    return u @ jnp.diag(jnp.array([1.0, 1.0, 1.0]).at[2].set(d)) @ vt
