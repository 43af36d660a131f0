"""The traced joint fit of a rig: one residual per frame over every camera that saw it.

Unknowns: the shared vector θ = every camera's intrinsics and coefficients (camera c's block
``fx fy cx cy skew`` then its model's coefficients, cameras in order), then for cameras
1 … C−1 the extrinsic correction ``(ω_c, t_c)`` (6 each); and one pose per frame, the board in
the reference frame (camera 0), ``T_ref_board_f = (R_f, t_f)``. Camera c's extrinsics are
``R_cam_ref = exp(ω_c)·R̂_c``, ``t_cam_ref = t_c`` with ``R̂_c`` the start (a constant of the
solve, so ω stays near zero and no rotation parameterisation is singular). A board point X of
frame f is seen by camera c at ``R_cam_ref (R_f X + t_f) + t_cam_ref``, projected by camera c's
own lens model (:func:`jaxcal.calib.core.make_residual`, the same residual as one camera's fit).

Each frame's residuals depend only on θ and that frame's pose, so the problem has the structure
the block LM of :mod:`jaxcal.calib.lm` exploits: frames play the part of views, their poses are
eliminated by the Schur complement and a step costs time linear in the number of frames. A
camera that did not see a frame has weight 0 there: its residuals are 0 and carry no
derivative. A rig of one camera is exactly the mono fit.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxcal.calib import lm
from jaxcal.calib.core import ViewData, make_residual, make_view_jacobian
from jaxcal.geometry import so3
from jaxcal.models import LensModel


class FrameData(NamedTuple):
    """One frame's observations by every camera: board points (C, N, 3), pixels (C, N, 2),
    weights (C, N) (0 where the camera did not see the point or the frame)."""

    object_points: Array
    image_points: Array
    weights: Array


class Layout(NamedTuple):
    """Where each camera's parameters are in θ: intrinsics ``[intr[c], intr[c] + size[c])``,
    extrinsics ``[ext[c], ext[c] + 6)`` (camera 0 has none: ``ext[0] = -1``)."""

    intr: tuple[int, ...]
    size: tuple[int, ...]
    ext: tuple[int, ...]
    n: int


def layout(models: tuple[LensModel, ...]) -> Layout:
    """The θ layout of a rig of cameras with these lens models."""
    sizes = tuple(5 + m.n_coeffs for m in models)
    intr = tuple(int(sum(sizes[:c])) for c in range(len(models)))
    n_intr = int(sum(sizes))
    ext = (-1,) + tuple(n_intr + 6 * (c - 1) for c in range(1, len(models)))
    return Layout(intr, sizes, ext, n_intr + 6 * (len(models) - 1))


def camera_pose(theta: Array, R_base: Array, lay: Layout, c: int) -> tuple[Array, Array]:
    """``(R_cam_ref, t_cam_ref)`` of camera c from θ and the start rotations (C, 3, 3)."""
    if c == 0:
        return jnp.eye(3, dtype=theta.dtype), jnp.zeros((3,), theta.dtype)
    e = lay.ext[c]
    return so3.exp(theta[e : e + 3]) @ R_base[c], theta[e + 3 : e + 6]


def make_rig_residual(models: tuple[LensModel, ...], R_base: Array):
    """``res(theta, R_f, t_f, FrameData) -> (C·2N,)``: residuals of one frame in pixels,
    ``√w·(projected − observed)`` per camera, cameras in order (zero where w = 0)."""
    lay = layout(models)
    mono = tuple(make_residual(m) for m in models)

    def res(theta, R, t, d: FrameData):
        out = []
        for c, f in enumerate(mono):
            Rc, tc = camera_pose(theta, R_base, lay, c)
            th = theta[lay.intr[c] : lay.intr[c] + lay.size[c]]
            view = ViewData(d.object_points[c], d.image_points[c], d.weights[c])
            out.append(f(th, Rc @ R, Rc @ t + tc, view))
        return jnp.concatenate(out)

    return res


def _left_jacobian(w: Array) -> Array:
    """``J_l(w)`` of SO(3): ``exp(w + δ) = exp(J_l(w)·δ)·exp(w)`` to first order (3, 3);
    series below θ = 1e-4."""
    th2 = jnp.sum(w * w)
    small = th2 < 1e-8
    t2 = jnp.where(small, 1.0, th2)
    t = jnp.sqrt(t2)
    a = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(t)) / t2)
    b = jnp.where(small, 1.0 / 6.0 - th2 / 120.0, (t - jnp.sin(t)) / (t2 * t))
    K = so3.hat(w)
    return jnp.eye(3, dtype=w.dtype) + a * K + b * (K @ K)


def make_rig_jacobian(models: tuple[LensModel, ...], R_base: Array):
    """Residuals of one frame (as :func:`make_rig_residual`) and their Jacobians by the chain
    rule from each camera's own (:func:`jaxcal.calib.core.make_view_jacobian`).

    Camera c's view has the composed pose ``(R_c R_f, R_c t_f + t_c)``; its Jacobian ``[J_α,
    J_δ]`` is for the left perturbation of that pose. The frame's perturbation ``(ω, δt)`` maps
    to ``α = R_c ω``, ``δ = R_c δt``; the extrinsic rotation's, ``δw``, to ``α = J_l(w) δw`` and
    ``δ = −[R_c t_f]× α``; the extrinsic translation's to ``δ``.
    """
    lay = layout(models)
    mono = tuple(make_view_jacobian(m) for m in models)

    def jac(theta, R, t, d: FrameData):
        rs, Jts, Jxs = [], [], []
        for c, f in enumerate(mono):
            Rc, tc = camera_pose(theta, R_base, lay, c)
            i, n = lay.intr[c], lay.size[c]
            view = ViewData(d.object_points[c], d.image_points[c], d.weights[c])
            r, Jt_c, Jx_c = f(theta[i : i + n], Rc @ R, Rc @ t + tc, view)
            Ja, Jd = Jx_c[:, :3], Jx_c[:, 3:]
            Jt = jnp.zeros((r.shape[0], lay.n), r.dtype).at[:, i : i + n].set(Jt_c)
            if c:
                e = lay.ext[c]
                Jw = (Ja - Jd @ so3.hat(Rc @ t)) @ _left_jacobian(theta[e : e + 3])
                Jt = Jt.at[:, e : e + 3].set(Jw).at[:, e + 3 : e + 6].set(Jd)
            rs.append(r)
            Jts.append(Jt)
            Jxs.append(jnp.concatenate([Ja @ Rc, Jd @ Rc], axis=1))
        return jnp.concatenate(rs), jnp.concatenate(Jts), jnp.concatenate(Jxs)

    return jac


def _uniform_poses(theta: Array, R_base: Array, lay: Layout) -> tuple[Array, Array, Array]:
    """Every camera's ``(R_cam_ref, t_cam_ref)`` (C, 3, 3), (C, 3) and extrinsic rotation
    vectors (C, 3) (camera 0's: zero, with ``R_base[0] = I``)."""
    C = len(lay.intr)
    n_intr = lay.intr[-1] + lay.size[-1]
    ext = jnp.concatenate([jnp.zeros((1, 6), theta.dtype), theta[n_intr:].reshape(C - 1, 6)])
    R = jax.vmap(so3.exp)(ext[:, :3]) @ R_base
    return R, ext[:, 3:], ext[:, :3]


def make_uniform_rig_jacobian(model: LensModel, n_cameras: int, R_base: Array):
    """:func:`make_rig_jacobian` for cameras that all have the same lens model: one camera's
    Jacobian mapped over the cameras (a compiled program of one camera's size)."""
    lay = layout((model,) * n_cameras)
    C, Pc = n_cameras, lay.size[0]
    mono = jax.vmap(make_view_jacobian(model))
    onehot_ext = jnp.eye(C)[:, 1:]  # (C, C − 1): camera c ≥ 1 owns extrinsic block c − 1

    def jac(theta, R, t, d: FrameData):
        Rc, tc, w = _uniform_poses(theta, R_base, lay)
        th = theta[: C * Pc].reshape(C, Pc)
        r, Jt_c, Jx_c = mono(th, Rc @ R, Rc @ t + tc, ViewData(*d))
        Ja, Jd = Jx_c[..., :3], Jx_c[..., 3:]
        Rt = jnp.einsum("cij,j->ci", Rc, t)
        Jl = jax.vmap(_left_jacobian)(w)
        Jw = (Ja - jnp.einsum("cmi,cij->cmj", Jd, jax.vmap(so3.hat)(Rt))) @ Jl
        M = r.shape[1]
        J_int = (Jt_c[:, :, None, :] * jnp.eye(C)[:, None, :, None]).reshape(C, M, C * Pc)
        Je = jnp.concatenate([Jw, Jd], axis=-1)
        J_ext = (Je[:, :, None, :] * onehot_ext[:, None, :, None]).reshape(C, M, 6 * (C - 1))
        Jt = jnp.concatenate([J_int, J_ext], axis=-1).reshape(C * M, lay.n)
        Jx = jnp.concatenate([Ja @ Rc, Jd @ Rc], axis=-1).reshape(C * M, 6)
        return r.reshape(-1), Jt, Jx

    return jac


def make_uniform_rig_residual(model: LensModel, n_cameras: int, R_base: Array):
    """:func:`make_rig_residual` for cameras that all have the same lens model (mapped)."""
    lay = layout((model,) * n_cameras)
    C, Pc = n_cameras, lay.size[0]
    mono = jax.vmap(make_residual(model))

    def res(theta, R, t, d: FrameData):
        Rc, tc, _ = _uniform_poses(theta, R_base, lay)
        return mono(theta[: C * Pc].reshape(C, Pc), Rc @ R, Rc @ t + tc, ViewData(*d)).reshape(-1)

    return res


def rig_functions(models: tuple[LensModel, ...], R_base: Array):
    """The residual and Jacobian functions of a rig's frame: mapped over the cameras when they
    share one lens model (and there are several), unrolled per camera otherwise."""
    if len(models) > 1 and all(m == models[0] for m in models):
        return (make_uniform_rig_residual(models[0], len(models), R_base),
                make_uniform_rig_jacobian(models[0], len(models), R_base))
    return make_rig_residual(models, R_base), make_rig_jacobian(models, R_base)


def refine_rig(
    models: tuple[LensModel, ...],
    theta0: Array,
    R_base: Array,
    R0: Array,
    t0: Array,
    data: FrameData,
    tie: Array,
    options: lm.LMOptions,
    resume: lm.LMResume | None = None,
) -> lm.LMResult:
    """The block LM of a rig from ``theta0`` and frame poses ``R0 (F, 3, 3)``, ``t0 (F, 3)``
    (``T_ref_board``); ``data`` holds (F, C, N, …) arrays. Frames without any point (padding)
    are left out of the solve."""
    frame_mask = jnp.any(data.weights > 0, axis=(1, 2))
    res_fn, jac_fn = rig_functions(models, R_base)
    return lm.solve(
        res_fn, theta0, R0, t0, data, tie, frame_mask, options, view_jacobian=jac_fn,
        resume=resume,
    )


@functools.cache
def jitted_refine_rig(models: tuple[LensModel, ...]):
    """:func:`refine_rig` jitted for a tuple of lens models (compiled once per models and
    padded size in a process)."""
    return jax.jit(functools.partial(refine_rig, models))
