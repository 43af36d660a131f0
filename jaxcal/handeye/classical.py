"""Classical closed-form hand-eye (``A X = X B``) and robot-world (``A X = Z B``) solvers.

Pure ``jnp`` functions of stacked 4×4 transforms; they jit and vmap. The ``A X = X B`` solvers
take relative motions ``A, B: (K, 4, 4)`` (see :func:`jaxcal.handeye.poses.motion_pairs`) and
return ``X: (4, 4)``; the robot-world solvers take poses ``A, B: (n, 4, 4)`` and return
``(X, Z)``. Quaternions are wxyz with ``w ≥ 0`` (every relative rotation below 180°).

They follow the papers, with the pair construction and normalisations of OpenCV's
``calibrateHandEye`` / ``calibrateRobotWorldHandEye`` (all pairs ``i < j``, least squares by
SVD), so on the same data they give the same answer.

References:
  Tsai & Lenz, "A new technique for fully autonomous and efficient 3D robotics hand/eye
  calibration", IEEE T-RA 5(3), 1989.
  Park & Martin, "Robot sensor calibration: solving AX = XB on the Euclidean group",
  IEEE T-RA 10(5), 1994.
  Horaud & Dornaika, "Hand-eye calibration", IJRR 14(3), 1995.
  Andreff, Horaud & Espiau, "On-line hand-eye calibration", 3DIM 1999.
  Daniilidis, "Hand-eye calibration using dual quaternions", IJRR 18(3), 1999.
  Shah, "Solving the robot-world/hand-eye calibration problem using the Kronecker product",
  J. Mechanisms Robotics 5(3), 2013.
  Li, Wang & Wu, "Simultaneous robot-world and hand-eye calibration using dual-quaternions
  and Kronecker product", Int. J. Phys. Sci. 5(10), 2010.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from jaxcal.geometry import se3, so3

__all__ = [
    "AXXB_METHODS",
    "AXZB_METHODS",
    "tsai",
    "park",
    "horaud",
    "andreff",
    "daniilidis",
    "shah",
    "li",
    "translation_least_squares",
    "tsai_pair_mask",
    "nearest_rotation",
    "quaternion_left",
    "quaternion_right",
]


def nearest_rotation(M: Array) -> Array:
    """Closest rotation (Frobenius) to ``sign(det M)·M``: ``U Vᵀ`` of its SVD, det fixed to +1."""
    M = jnp.where(jnp.linalg.det(M) < 0.0, -M, M)
    U, _, Vt = jnp.linalg.svd(M)
    d = jnp.sign(jnp.linalg.det(U @ Vt))
    return U @ jnp.diag(jnp.array([1.0, 1.0, 1.0]).at[2].set(d)) @ Vt


def _stack_rows(rows) -> Array:
    """``(..., 4, 4)`` from four rows of four ``(...)`` arrays."""
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def quaternion_left(q: Array) -> Array:
    """``L(q)`` with ``q ⊗ p = L(q) p`` (wxyz). ``(..., 4) -> (..., 4, 4)``."""
    w, x, y, z = (q[..., i] for i in range(4))
    return _stack_rows([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def quaternion_right(q: Array) -> Array:
    """``R(q)`` with ``p ⊗ q = R(q) p`` (wxyz). ``(..., 4) -> (..., 4, 4)``."""
    w, x, y, z = (q[..., i] for i in range(4))
    return _stack_rows([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])


def translation_least_squares(
    A: Array, B: Array, R_X: Array, weights: Array | None = None
) -> Array:
    """``t_X`` minimising ``Σ w‖(R_A − I) t_X − (R_X t_B − t_A)‖²`` (the translation of AX = XB).

    ``weights``: ``(K,)`` 0/1 pair mask (default all ones).
    """
    R_A, t_A, t_B = se3.rotation(A), se3.translation(A), se3.translation(B)
    K = A.shape[0]
    w = jnp.ones(K) if weights is None else weights
    M = ((R_A - jnp.eye(3)[None]) * w[:, None, None]).reshape(3 * K, 3)
    rhs = ((so3.rotate(R_X[None], t_B) - t_A) * w[:, None]).reshape(3 * K)
    return jnp.linalg.lstsq(M, rhs)[0]


# Tsai pairs are kept when 2 sin(θ/2) of both rotations lies in this range (θ from 17.3° to
# 116.4°): pairs with small rotations, or near 180°, make the Tsai system ill-conditioned. The
# same selection as OpenCV's calibrateHandEye (TSAI) since 4.10 (opencv/opencv PR #24897).
TSAI_MIN_P = 0.3
TSAI_MAX_P = 1.7


def tsai_pair_mask(A: Array, B: Array) -> Array:
    """``(K,)`` 1.0 for the pairs Tsai uses (``TSAI_MIN_P ≤ 2 sin(θ/2) ≤ TSAI_MAX_P``), else 0."""
    P = 2.0 * jnp.linalg.norm(so3.to_quaternion(se3.rotation(jnp.stack([A, B])))[..., 1:], axis=-1)
    return jnp.all((P >= TSAI_MIN_P) & (P <= TSAI_MAX_P), axis=0).astype(jnp.float64)


def tsai(A: Array, B: Array) -> Array:
    """Tsai–Lenz: rotation from the modified Rodrigues vectors, then translation.

    With ``P = 2 sin(θ/2)·axis`` of each rotation, ``skew(P_A + P_B) c = P_B − P_A`` (least
    squares) gives the Cayley vector ``c = tan(θ_X/2)·axis_X``; ``q_X = (1, c)/√(1 + |c|²)``;
    then ``(R_A − I) t_X = R_X t_B − t_A``. Both solves use only the pairs of
    :func:`tsai_pair_mask` (at least two are needed; :func:`jaxcal.handeye.calibrate` checks).
    """
    Pa, Pb = (2.0 * so3.to_quaternion(se3.rotation(T))[:, 1:] for T in (A, B))
    w = tsai_pair_mask(A, B)
    K = A.shape[0]
    M = (so3.hat(Pa + Pb) * w[:, None, None]).reshape(3 * K, 3)
    c = jnp.linalg.lstsq(M, ((Pb - Pa) * w[:, None]).reshape(3 * K))[0]
    R_X = so3.from_quaternion(jnp.concatenate([jnp.ones(1), c]))
    return se3.from_rotation_translation(R_X, translation_least_squares(A, B, R_X, w))


def park(A: Array, B: Array) -> Array:
    """Park–Martin: ``R_X = (MᵀM)^{-1/2} Mᵀ``, ``M = Σ β αᵀ``, ``α = log R_A``, ``β = log R_B``."""
    alpha = so3.log(se3.rotation(A))
    beta = so3.log(se3.rotation(B))
    M = jnp.einsum("ki,kj->ij", beta, alpha)
    U, _, Vt = jnp.linalg.svd(M)
    R_X = Vt.T @ U.T  # = (MᵀM)^{-1/2} Mᵀ
    return se3.from_rotation_translation(R_X, translation_least_squares(A, B, R_X))


def horaud(A: Array, B: Array) -> Array:
    """Horaud–Dornaika: ``q_X`` minimises ``Σ‖q_A ⊗ q_X − q_X ⊗ q_B‖²`` (smallest eigenvector)."""
    qa = so3.to_quaternion(se3.rotation(A))
    qb = so3.to_quaternion(se3.rotation(B))
    Q = quaternion_left(qa) - quaternion_right(qb)
    S = jnp.einsum("kij,kil->jl", Q, Q)
    _, V = jnp.linalg.eigh(S)
    R_X = so3.from_quaternion(V[:, 0])
    return se3.from_rotation_translation(R_X, translation_least_squares(A, B, R_X))


def andreff(A: Array, B: Array) -> Array:
    """Andreff–Horaud–Espiau: linear least squares in ``(vec R_X, t_X)`` (12 unknowns).

    Per pair ``(I₉ − R_A ⊗ R_B) vec(R_X) = 0`` and ``(I₃ ⊗ t_Bᵀ) vec(R_X) + (I₃ − R_A) t_X = t_A``
    (row-major ``vec``); ``R_X`` is then the nearest rotation to the solution's block, ``t_X`` is
    kept from the joint solve.
    """
    R_A, R_B = se3.rotation(A), se3.rotation(B)
    t_A, t_B = se3.translation(A), se3.translation(B)
    K = A.shape[0]
    top = jnp.concatenate(
        [
            jnp.eye(9)[None] - jnp.einsum("kij,kab->kiajb", R_A, R_B).reshape(K, 9, 9),
            jnp.zeros((K, 9, 3)),
        ],
        axis=2,
    )
    kron_t = jnp.einsum("ij,kb->kijb", jnp.eye(3), t_B).reshape(K, 3, 9)
    bottom = jnp.concatenate([kron_t, jnp.eye(3)[None] - R_A], axis=2)
    M = jnp.concatenate([top, bottom], axis=1).reshape(12 * K, 12)
    rhs = jnp.concatenate([jnp.zeros((K, 9)), t_A], axis=1).reshape(12 * K)
    sol = jnp.linalg.lstsq(M, rhs)[0]
    R_X = nearest_rotation(sol[:9].reshape(3, 3))
    return se3.from_rotation_translation(R_X, sol[9:])


def _dual_quaternion(T: Array) -> tuple[Array, Array]:
    q = so3.to_quaternion(se3.rotation(T))
    t = se3.translation(T)
    tq = jnp.concatenate([jnp.zeros(t.shape[:-1] + (1,)), t], axis=-1)
    return q, 0.5 * so3.quaternion_multiply(tq, q)


def daniilidis(A: Array, B: Array) -> Array:
    """Daniilidis: rotation and translation together from the dual quaternions of the motions.

    Per pair the 6×8 block ``[[a − b, [a + b]×, 0, 0], [a' − b', [a' + b']×, a − b, [a + b]×]]``
    (``a, a'``: vector parts of the real and dual quaternions of ``A``) annihilates
    ``(q, q')``; the two smallest right singular vectors span the solution, fixed by
    ``|q| = 1`` and ``qᵀq' = 0`` (the root of the quadratic with the larger norm).
    """
    qa, qa_d = _dual_quaternion(A)
    qb, qb_d = _dual_quaternion(B)
    a, ad, b, bd = qa[:, 1:], qa_d[:, 1:], qb[:, 1:], qb_d[:, 1:]
    K = A.shape[0]
    z31, z33 = jnp.zeros((K, 3, 1)), jnp.zeros((K, 3, 3))
    row1 = jnp.concatenate([(a - b)[..., None], so3.hat(a + b), z31, z33], axis=2)
    row2 = jnp.concatenate(
        [(ad - bd)[..., None], so3.hat(ad + bd), (a - b)[..., None], so3.hat(a + b)], axis=2
    )
    T = jnp.concatenate([row1, row2], axis=1).reshape(6 * K, 8)
    _, _, Vt = jnp.linalg.svd(T, full_matrices=False)
    v1, v2 = Vt[6], Vt[7]
    u1, w1, u2, w2 = v1[:4], v1[4:], v2[:4], v2[4:]
    ca, cb, cc = u1 @ w1, u1 @ w2 + u2 @ w1, u2 @ w2
    disc = jnp.sqrt(jnp.maximum(cb * cb - 4.0 * ca * cc, 0.0))
    s1 = (-cb + disc) / (2.0 * ca)
    s2 = (-cb - disc) / (2.0 * ca)
    val1 = s1 * s1 * (u1 @ u1) + 2.0 * s1 * (u1 @ u2) + u2 @ u2
    val2 = s2 * s2 * (u1 @ u1) + 2.0 * s2 * (u1 @ u2) + u2 @ u2
    s, val = jnp.where(val1 > val2, s1, s2), jnp.maximum(val1, val2)
    lam2 = jnp.sqrt(1.0 / val)
    dq = s * lam2 * v1 + lam2 * v2
    q, qd = dq[:4], dq[4:]
    t = 2.0 * so3.quaternion_multiply(qd, so3.quaternion_conjugate(q))[1:]
    return se3.from_rotation_translation(so3.from_quaternion(q), t)


def _unvec_colmajor(v: Array) -> Array:
    return v.reshape(3, 3).T


def shah(A: Array, B: Array) -> tuple[Array, Array]:
    """Shah: robot-world ``A_i X = Z B_i`` by the Kronecker product, rotations then translations.

    ``vec(R_Z) = (R_B ⊗ R_A) vec(R_X)`` (column-major) for every pose; the top singular pair
    ``(u, v)`` of ``Σ R_B ⊗ R_A`` gives ``R_X ∝ unvec(v)``, ``R_Z ∝ unvec(u)`` (sign from the
    determinant, then the nearest rotation); the translations solve
    ``[R_A, −I] (t_X, t_Z) = R_Z t_B − t_A`` in least squares.

    Returns:
      ``(X, Z)``, each ``(4, 4)``.
    """
    R_A, R_B = se3.rotation(A), se3.rotation(B)
    t_A, t_B = se3.translation(A), se3.translation(B)
    n = A.shape[0]
    Kp = jnp.einsum("nij,nab->iajb", R_B, R_A).reshape(9, 9)
    U, _, Vt = jnp.linalg.svd(Kp)
    R_X = nearest_rotation(_unvec_colmajor(Vt[0]))
    R_Z = nearest_rotation(_unvec_colmajor(U[:, 0]))
    M = jnp.concatenate([R_A, -jnp.broadcast_to(jnp.eye(3), (n, 3, 3))], axis=2).reshape(3 * n, 6)
    rhs = (so3.rotate(R_Z[None], t_B) - t_A).reshape(3 * n)
    t = jnp.linalg.lstsq(M, rhs)[0]
    return se3.from_rotation_translation(R_X, t[:3]), se3.from_rotation_translation(R_Z, t[3:])


def li(A: Array, B: Array) -> tuple[Array, Array]:
    """Li–Wang–Wu: robot-world ``A_i X = Z B_i`` as one linear least squares in 24 unknowns.

    Unknowns ``(vec R_X, vec R_Z, t_X, t_Z)`` (column-major ``vec``); per pose
    ``(I₃ ⊗ R_A) vec R_X − (R_Bᵀ ⊗ I₃) vec R_Z = 0`` and
    ``R_A t_X − t_Z − (t_Bᵀ ⊗ I₃) vec R_Z = −t_A``. The rotations are then projected to the
    nearest rotations; the translations are kept from the joint solve.

    Returns:
      ``(X, Z)``, each ``(4, 4)``.
    """
    R_A, R_B = se3.rotation(A), se3.rotation(B)
    t_A, t_B = se3.translation(A), se3.translation(B)
    n = A.shape[0]
    eye3 = jnp.eye(3)
    kron_IA = jnp.einsum("ij,nab->niajb", eye3, R_A).reshape(n, 9, 9)
    kron_BI = jnp.einsum("nji,ab->niajb", R_B, eye3).reshape(n, 9, 9)
    kron_tI = jnp.einsum("nj,ab->najb", t_B, eye3).reshape(n, 3, 9)
    top = jnp.concatenate([kron_IA, -kron_BI, jnp.zeros((n, 9, 6))], axis=2)
    bottom = jnp.concatenate(
        [jnp.zeros((n, 3, 9)), -kron_tI, R_A, -jnp.broadcast_to(eye3, (n, 3, 3))], axis=2
    )
    M = jnp.concatenate([top, bottom], axis=1).reshape(12 * n, 24)
    rhs = jnp.concatenate([jnp.zeros((n, 9)), -t_A], axis=1).reshape(12 * n)
    sol = jnp.linalg.lstsq(M, rhs)[0]
    X = se3.from_rotation_translation(nearest_rotation(_unvec_colmajor(sol[:9])), sol[18:21])
    Z = se3.from_rotation_translation(nearest_rotation(_unvec_colmajor(sol[9:18])), sol[21:24])
    return X, Z


AXXB_METHODS = {f.__name__: f for f in (tsai, park, horaud, andreff, daniilidis)}
AXZB_METHODS = {f.__name__: f for f in (shah, li)}
