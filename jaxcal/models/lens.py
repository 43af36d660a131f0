"""Lens models: static configuration plus a pure distortion function of a coefficient vector.

A lens model is a frozen, hashable dataclass that holds the *static* configuration of a family
(number of coefficients, degrees, radial variable). It is used as a static field of
:class:`jaxcal.models.Camera`, so it decides the traced program while the coefficients are traced.

Every model maps normalised undistorted coordinates ``p = (X/Z, Y/Z)`` to normalised distorted
coordinates ``p_d`` (``distort``); ``distort_ray`` does the same from a point in the camera frame
and is what ``project`` uses (it differs only for the fisheye model, which is defined on the ray
angle and so reaches past 90° off axis). Arrays carry any leading batch shape ``(...)``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
from jax import Array

from jaxcal.models._safe import safe_norm


@dataclasses.dataclass(frozen=True)
class LensModel:
    """Base of all lens models (abstract). Subclasses are final."""

    family: ClassVar[str] = "abstract"

    @property
    def name(self) -> str:
        """The name the model has on the command line and in ``calibration.json``."""
        raise NotImplementedError

    @property
    def coeff_names(self) -> tuple[str, ...]:
        raise NotImplementedError

    @property
    def n_coeffs(self) -> int:
        return len(self.coeff_names)

    def zero_coeffs(self) -> Array:
        """Coefficients of the identity distortion."""
        return jnp.zeros((self.n_coeffs,))

    def distort(self, coeffs: Array, p: Array) -> Array:
        """Normalised undistorted ``p (..., 2)`` to normalised distorted ``(..., 2)``."""
        raise NotImplementedError

    def distort_ray(self, coeffs: Array, p_cam: Array) -> Array:
        """Point in the camera frame ``(..., 3)`` to normalised distorted ``(..., 2)``."""
        return self.distort(coeffs, p_cam[..., :2] / p_cam[..., 2:3])

    def radial_factor(self, coeffs: Array, r: Array) -> Array:
        """``L(r) = r_d / r`` of the radial part at undistorted normalised radius ``r``."""
        raise NotImplementedError

    def ray_jacobian(self, coeffs: Array, p_cam: Array) -> tuple[Array, Array, Array]:
        """``distort_ray`` of points ``p_cam (N, 3)`` and its Jacobians.

        Returns ``p_d (N, 2)``, ``∂p_d/∂p_cam (N, 2, 3)`` and ``∂p_d/∂coeffs (N, 2, n_coeffs)``.
        By forward-mode autodiff, per point, with ``3 + n_coeffs`` tangents; models may
        override it with closed-form derivatives (the calibration's Jacobian uses it).
        """
        nc = self.n_coeffs
        n = p_cam.shape[0]

        def lens(x):
            return self.distort_ray(x[3:], x[None, :3])[0]

        x = jnp.concatenate([p_cam, jnp.broadcast_to(coeffs, (n, nc))], axis=1)
        basis = jnp.broadcast_to(jnp.eye(3 + nc, dtype=x.dtype)[:, None, :], (3 + nc,) + x.shape)
        lens_all = jax.vmap(lens)
        p_d, J = jax.vmap(lambda v: jax.jvp(lens_all, (x,), (v,)), out_axes=(None, 2))(basis)
        return p_d, J[:, :, :3], J[:, :, 3:]


@dataclasses.dataclass(frozen=True)
class Pinhole(LensModel):
    """No distortion: ``p_d = p``."""

    family: ClassVar[str] = "pinhole"
    name: ClassVar[str] = "pinhole"
    coeff_names: ClassVar[tuple[str, ...]] = ()

    def distort(self, coeffs: Array, p: Array) -> Array:
        return p

    def radial_factor(self, coeffs: Array, r: Array) -> Array:
        return jnp.ones_like(r)


_OPENCV_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tx", "ty")


@dataclasses.dataclass(frozen=True)
class OpenCV(LensModel):
    """OpenCV's radial–tangential model with 4, 5, 8, 12 or 14 coefficients.

    Coefficient order is OpenCV's: ``k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 τx τy``; see
    ``docs/conventions.md`` for the formula (that of ``cv2.projectPoints``).
    """

    n: int = 5
    family: ClassVar[str] = "opencv"
    SIZES: ClassVar[tuple[int, ...]] = (4, 5, 8, 12, 14)  # the coefficient counts OpenCV has

    def __post_init__(self) -> None:
        if self.n not in self.SIZES:
            raise ValueError(f"OpenCV model: n must be 4, 5, 8, 12 or 14, got {self.n!r}")

    @property
    def name(self) -> str:
        return f"opencv{self.n}"

    @property
    def coeff_names(self) -> tuple[str, ...]:
        return _OPENCV_NAMES[: self.n]

    def _full(self, coeffs: Array) -> Array:
        return jnp.concatenate([coeffs, jnp.zeros((14 - self.n,), coeffs.dtype)])

    def radial_factor(self, coeffs: Array, r: Array) -> Array:
        c = self._full(coeffs)
        rho = r * r
        num = 1 + rho * (c[0] + rho * (c[1] + rho * c[4]))
        den = 1 + rho * (c[5] + rho * (c[6] + rho * c[7]))
        return num / den

    def distort(self, coeffs: Array, p: Array) -> Array:
        # terms of coefficients the model does not have are left out, not multiplied by zero:
        # the values are the same (exactly, for finite input) and the traced program is smaller
        c = coeffs
        n = self.n
        x, y = p[..., 0], p[..., 1]
        rho = x * x + y * y
        k3 = c[4] if n >= 5 else 0.0
        L = 1 + rho * (c[0] + rho * (c[1] + rho * k3))
        if n >= 8:
            L = L / (1 + rho * (c[5] + rho * (c[6] + rho * c[7])))
        p1, p2 = c[2], c[3]
        xy2 = 2 * x * y
        xd = x * L + p1 * xy2 + p2 * (rho + 2 * x * x)
        yd = y * L + p1 * (rho + 2 * y * y) + p2 * xy2
        if n >= 12:
            xd = xd + rho * (c[8] + c[9] * rho)
            yd = yd + rho * (c[10] + c[11] * rho)
        if n < 14:
            return jnp.stack([xd, yd], axis=-1)
        return _tilt(c[12], c[13], xd, yd)

    def ray_jacobian(self, coeffs: Array, p_cam: Array) -> tuple[Array, Array, Array]:
        """Closed-form :meth:`LensModel.ray_jacobian` (the tilted model, n = 14, by autodiff).

        With ``x = X/Z``, ``y = Y/Z``, ``ρ = x² + y²``, ``L = num(ρ)/den(ρ)``:
        ``∂x_d/∂x = L + 2x²L' + 2p1·y + 6p2·x + 2x·(s1 + 2s2ρ)`` and the like, the coefficient
        columns are the basis functions of the (linear in k1…k3, p, s; rational in k4…k6) model,
        and ``∂(x, y)/∂(X, Y, Z) = [[1, 0, −x], [0, 1, −y]]/Z``.
        """
        n = self.n
        if n >= 14:
            return super().ray_jacobian(coeffs, p_cam)
        c = coeffs
        iz = 1.0 / p_cam[:, 2]
        x, y = p_cam[:, 0] * iz, p_cam[:, 1] * iz
        rho = x * x + y * y
        rho2 = rho * rho
        k3 = c[4] if n >= 5 else 0.0
        L = 1 + rho * (c[0] + rho * (c[1] + rho * k3))
        dL = c[0] + rho * (2 * c[1] + 3 * k3 * rho)
        inv_den = 1.0
        if n >= 8:
            inv_den = 1.0 / (1 + rho * (c[5] + rho * (c[6] + rho * c[7])))
            L = L * inv_den
            dL = (dL - L * (c[5] + rho * (2 * c[6] + 3 * c[7] * rho))) * inv_den
        p1, p2 = c[2], c[3]
        xy = x * y
        xd = x * L + 2 * p1 * xy + p2 * (rho + 2 * x * x)
        yd = y * L + p1 * (rho + 2 * y * y) + 2 * p2 * xy
        gx = gy = 0.0  # 2·d(ρ·(s1 + s2ρ))/dρ, the thin prism's share of ∂/∂x, ∂/∂y
        if n >= 12:
            xd = xd + rho * (c[8] + c[9] * rho)
            yd = yd + rho * (c[10] + c[11] * rho)
            gx = 2 * (c[8] + 2 * c[9] * rho)
            gy = 2 * (c[10] + 2 * c[11] * rho)
        g = 2 * dL
        dxx = L + x * x * g + 2 * p1 * y + 6 * p2 * x + gx * x
        dxy = xy * g + 2 * p1 * x + 2 * p2 * y + gx * y
        dyx = xy * g + 2 * p1 * x + 2 * p2 * y + gy * x
        dyy = L + y * y * g + 6 * p1 * y + 2 * p2 * x + gy * y
        J_p = jnp.stack(
            [
                jnp.stack([dxx * iz, dxy * iz, -(dxx * x + dxy * y) * iz], axis=-1),
                jnp.stack([dyx * iz, dyy * iz, -(dyx * x + dyy * y) * iz], axis=-1),
            ],
            axis=1,
        )
        rx, ry = rho * inv_den, rho2 * inv_den
        cols_x = [x * rx, x * ry, 2 * xy, rho + 2 * x * x]
        cols_y = [y * rx, y * ry, rho + 2 * y * y, 2 * xy]
        if n >= 5:
            cols_x.append(x * rho * ry)
            cols_y.append(y * rho * ry)
        if n >= 8:
            for pw in (rx, ry, rho * ry):
                cols_x.append(-x * L * pw)
                cols_y.append(-y * L * pw)
        if n >= 12:
            zero = jnp.zeros_like(x)
            cols_x += [rho, rho2, zero, zero]
            cols_y += [zero, zero, rho, rho2]
        J_c = jnp.stack([jnp.stack(cols_x, axis=-1), jnp.stack(cols_y, axis=-1)], axis=1)
        return jnp.stack([xd, yd], axis=-1), J_p, J_c


def _tilt(tau_x: Array, tau_y: Array, xd: Array, yd: Array) -> Array:
    """``(xd, yd)`` through OpenCV's tilted-sensor projection matrix
    (``computeTiltProjectionMatrix``, (3, 3)), dehomogenised."""
    cx, sx = jnp.cos(tau_x), jnp.sin(tau_x)
    cy, sy = jnp.cos(tau_y), jnp.sin(tau_y)
    rot_x = jnp.array([[1.0, 0.0, 0.0], [0.0, cx, sx], [0.0, -sx, cx]])
    rot_y = jnp.array([[cy, 0.0, -sy], [0.0, 1.0, 0.0], [sy, 0.0, cy]])
    rot = rot_y @ rot_x
    proj_z = jnp.array(
        [[rot[2, 2], 0.0, -rot[0, 2]], [0.0, rot[2, 2], -rot[1, 2]], [0.0, 0.0, 1.0]]
    )
    m = proj_z @ rot
    h = jnp.stack([xd, yd, jnp.ones_like(xd)], axis=-1) @ m.T
    return h[..., :2] / h[..., 2:3]


@dataclasses.dataclass(frozen=True)
class RationalRadial(LensModel):
    """Radial model ``L = f/g``, ``f = 1 + Σ aᵢ sⁱ`` (i ≤ n), ``g = 1 + Σ bⱼ sʲ`` (j ≤ m).

    ``s = r`` (``variable="r"``, the form of Heller, Henrion & Pajdla, ACCV 2014, odd powers
    allowed) or ``s = r²`` (``variable="r2"``, OpenCV's). ``p_d = L(r)·p``. Coefficients
    ``(a1..an, b1..bm)``. The polynomial model is ``m = 0``.
    """

    num_degree: int = 3
    den_degree: int = 3
    variable: str = "r"
    family: ClassVar[str] = "rational"

    def __post_init__(self) -> None:
        if self.variable not in ("r", "r2"):
            raise ValueError(f"RationalRadial: variable must be 'r' or 'r2', got {self.variable!r}")
        if self.num_degree < 0 or self.den_degree < 0 or self.num_degree + self.den_degree == 0:
            raise ValueError(
                "RationalRadial: degrees must be >= 0 and not both 0, got "
                f"num_degree={self.num_degree}, den_degree={self.den_degree}"
            )

    @property
    def name(self) -> str:
        kind = "polynomial" if self.den_degree == 0 else "rational"
        return f"{kind}-{self.variable}"

    @property
    def coeff_names(self) -> tuple[str, ...]:
        return tuple(f"a{i}" for i in range(1, self.num_degree + 1)) + tuple(
            f"b{j}" for j in range(1, self.den_degree + 1)
        )

    def numerator(self, coeffs: Array) -> Array:
        """Coefficients of f in ascending powers of the radial variable, constant 1 first."""
        return jnp.concatenate([jnp.ones((1,), coeffs.dtype), coeffs[: self.num_degree]])

    def denominator(self, coeffs: Array) -> Array:
        return jnp.concatenate([jnp.ones((1,), coeffs.dtype), coeffs[self.num_degree :]])

    def _ratio(self, coeffs: Array, s: Array) -> Array:
        """``f(s) / g(s)`` at the radial variable ``s``."""
        f = jnp.polyval(self.numerator(coeffs)[::-1], s)
        return f / jnp.polyval(self.denominator(coeffs)[::-1], s)

    def radial_factor(self, coeffs: Array, r: Array) -> Array:
        return self._ratio(coeffs, r if self.variable == "r" else r * r)

    def distort(self, coeffs: Array, p: Array) -> Array:
        s = safe_norm(p) if self.variable == "r" else jnp.sum(p * p, axis=-1)
        return p * self._ratio(coeffs, s)[..., None]


@dataclasses.dataclass(frozen=True)
class Division(LensModel):
    """Fitzgibbon's one-parameter division model, ``p = p_d / (1 + λ r_d²)``.

    Forward (distortion) map in closed form: ``p_d = 2p / (1 + √(1 − 4λr²))``; defined where
    ``4λr² ≤ 1`` (always for barrel lenses, λ < 0). Outside that, the result is NaN.
    """

    family: ClassVar[str] = "division"
    name: ClassVar[str] = "division"
    coeff_names: ClassVar[tuple[str, ...]] = ("lambda",)

    def radial_factor(self, coeffs: Array, r: Array) -> Array:
        return 2.0 / (1.0 + jnp.sqrt(1.0 - 4.0 * coeffs[0] * r * r))

    def distort(self, coeffs: Array, p: Array) -> Array:
        rho = jnp.sum(p * p, axis=-1)
        return p * (2.0 / (1.0 + jnp.sqrt(1.0 - 4.0 * coeffs[0] * rho)))[..., None]


@dataclasses.dataclass(frozen=True)
class Fisheye(LensModel):
    """OpenCV's ``cv2.fisheye`` model (Kannala–Brandt, equidistant with a θ-polynomial).

    ``θ = atan2(√(X²+Y²), Z)``, ``θ_d = θ(1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸)``,
    ``p_d = θ_d · (X, Y) / √(X²+Y²)``. Coefficients ``k1 k2 k3 k4``.
    """

    family: ClassVar[str] = "fisheye"
    name: ClassVar[str] = "fisheye"
    coeff_names: ClassVar[tuple[str, ...]] = ("k1", "k2", "k3", "k4")

    @staticmethod
    def theta_d(coeffs: Array, theta: Array) -> Array:
        t2 = theta * theta
        return theta * (1 + t2 * (coeffs[0] + t2 * (coeffs[1] + t2 * (coeffs[2] + t2 * coeffs[3]))))

    def radial_factor(self, coeffs: Array, r: Array) -> Array:
        theta = jnp.arctan(r)
        safe_r = jnp.where(r > 0, r, 1.0)
        return jnp.where(r > 0, self.theta_d(coeffs, theta) / safe_r, 1.0)

    def distort(self, coeffs: Array, p: Array) -> Array:
        ones = jnp.ones(p.shape[:-1] + (1,), p.dtype)
        return self.distort_ray(coeffs, jnp.concatenate([p, ones], axis=-1))

    def distort_ray(self, coeffs: Array, p_cam: Array) -> Array:
        xy = p_cam[..., :2]
        rxy = safe_norm(xy)
        theta = jnp.arctan2(rxy, p_cam[..., 2])
        td = self.theta_d(coeffs, theta)
        # θ_d / r_xy → (1/Z) as r_xy → 0; the double where keeps the gradient finite there.
        small = rxy < 1e-12 * jnp.abs(p_cam[..., 2])
        safe_rxy = jnp.where(small, 1.0, rxy)
        scale = jnp.where(small, 1.0 / p_cam[..., 2], td / safe_rxy)
        return xy * scale[..., None]
