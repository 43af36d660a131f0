"""The projection difference between two calibrations of one camera, against their uncertainty.

Two calibrations of the same lens (two tools' fits of the same data, the same camera before
and after a knock, two lens models) are compared where it matters: where they send the same
world direction in the image. The method is mrcal's ``projection_diff`` (mrcal documentation,
"Model differencing", https://mrcal.secretsauce.net/differencing.html), for central models
and points at infinity:

1. A grid of pixels ``q`` (``grid`` = columns × rows, corner to corner as
   :func:`jaxcal.diff.uncertainty.pixel_grid`) is unprojected by camera A to unit rays
   ``v_a`` and by camera B to ``v_b``.
2. The coordinate frame of a calibration is not the camera housing: each fit floats by a small
   rotation that its intrinsics absorb (the principal point and the rotation trade off). So a
   rotation ``R_b_a`` is fitted that maps A's rays onto B's: it maximises
   ``Σ wᵢ v_bᵢᵀ R v_aᵢ`` (Wahba's problem, solved in closed form by the SVD of
   ``Σ wᵢ v_bᵢ v_aᵢᵀ``: Kabsch, 1976, "A solution for the best rotation to relate two sets of
   vectors"), iterated with Huber weights on the angle between ``v_b`` and ``R v_a``, scaled by
   its median absolute deviation (Huber, 1964, "Robust estimation of a location parameter"):
   regions where the models genuinely disagree (far from the data) are down-weighted, as
   mrcal's robust fit does. ``wᵢ = 1/σᵢ²`` with the combined projection uncertainty when a
   covariance is known (regions the data determine dominate, mrcal's ``use_uncertainties``),
   else 1; only pixels inside ``fit_radius`` and defined in both models take part.
   ``fit="none"`` keeps ``R = I`` (mrcal's ``intrinsics_only``). ``fit="rigid"`` fits a
   rotation and a translation ``t`` for the points ``p = distance · v_a`` (mrcal's fit at a
   finite ``--distance``; :func:`fit_rigid`).
3. The difference is ``project_b(R p + t) − q`` (pixels of B; ``p = v_a``, ``t = 0`` at
   infinity), its length ``diff_px``.

At infinity only a rotation is implied (a translation moves no direction); every jaxcal model is
central, so a rotation-only result is the same at every distance. With all the points at one
distance the rigid fit is the same at every distance up to scale (``t ∝ distance``): its
translation along the axis acts as a small change of scale (of focal length) that the rotation
alone cannot absorb.

A pixel is undefined (NaN, counted in ``stats["n_undefined"]``) where A cannot unproject it
(the undistortion does not converge, does not reproject to the pixel within ``1e-6`` px, or the
ray lies beyond A's fold-over boundary: the pixel has no unique preimage), or where ``R v_a``
lies behind B or beyond B's fold-over boundary
(:func:`jaxcal.models.undistort_map.injective_radius`, ``injective_angle``).

The uncertainty: ``σ_a`` is the 1σ projection uncertainty of A at ``v_a``, ``σ_b`` that of B at
``R v_a`` (:mod:`jaxcal.diff.uncertainty`, ``frame="camera"``, the worst direction, pixels),
from each calibration's ``covariance``; a calibration without one (files of other tools, OpenCV
YAML) has ``None``. The combined ``σ = sqrt(σ_a² + σ_b²)`` over the available ones, and
``stats["frac_over_1sigma"]`` is the fraction of defined pixels where ``diff_px > σ``
(``None`` when neither has a covariance). Two fits of the same data share their noise, so this
fraction overstates their agreement's significance; for independent data sets it is the
fraction of the image where the models differ by more than their noise explains.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal._errors import InputError
from jaxcal.diff.uncertainty import covariance_from_rays, pixel_grid, spread
from jaxcal.models import Camera, project, unproject
from jaxcal.models.undistort_map import on_branch

FITS = ("rotation", "rigid", "none")
REPROJECTION_TOL_PX = 1e-6  # an unprojection must reproject to its pixel within this
HUBER_K = 1.345  # Huber's constant: 95 % efficiency for Gaussian residuals
_MAD_TO_SIGMA = 1.4826  # median absolute deviation → standard deviation (Gaussian)
_MAX_ROUNDS = 50


@dataclasses.dataclass(frozen=True)
class ProjectionDifference:
    """What :func:`projection_difference` found.

    Attributes:
      u: (cols,) and ``v``: (rows,) pixel coordinates of the grid (A's pixels).
      diff_px: (rows, cols) ``|project_b(R_b_a v_a) − q|`` px, NaN where undefined.
      diff_xy: (rows, cols, 2) the difference vectors (B's pixel − A's pixel), NaN likewise.
      R_b_a: (3, 3) the rotation from A's camera frame to B's (identity for ``fit="none"``).
      t_b_a: (3,) the translation (``fit="rigid"`` only; zeros otherwise), ``p_b = R p_a + t``.
      sigma_a, sigma_b: (rows, cols) 1σ projection uncertainty of each model, px (worst
        direction), or None when that calibration has no covariance.
      fit_mask: (rows, cols) bool, the pixels the rotation was fitted on (after the radius
        and validity cuts; all False for ``fit="none"``).
      fit_weight: (rows, cols) their final weights (prior × Huber), 0 elsewhere.
      stats: ``median``, ``max``, ``p95``, ``mean`` (px, over the defined pixels; None when
        none is), ``frac_over_1sigma`` (None without any covariance), ``uncertainty``
        (``"both"``, ``"a"``, ``"b"`` or ``"none"``: whose covariance enters σ),
        ``median_sigma`` px, ``n_pixels``, ``n_undefined``, ``n_not_unprojected_a``,
        ``n_outside_b``, ``n_fit``, ``rotation_deg``, ``rotation_axis``, ``fit``,
        ``fit_radius``, ``distance``, ``translation``, ``fit_rounds``,
        ``fit_weighted_by_uncertainty``, ``grid``, ``image_size``, ``models``.
    """

    u: np.ndarray
    v: np.ndarray
    diff_px: np.ndarray
    diff_xy: np.ndarray
    R_b_a: np.ndarray
    sigma_a: np.ndarray | None
    sigma_b: np.ndarray | None
    fit_mask: np.ndarray
    fit_weight: np.ndarray
    stats: dict[str, Any]
    t_b_a: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))

    @property
    def sigma(self) -> np.ndarray | None:
        """(rows, cols) the combined 1σ ``sqrt(σ_a² + σ_b²)`` of the available ones, or None."""
        return combined_sigma(self.sigma_a, self.sigma_b)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: the stats, ``R_b_a`` and the grid (``u``, ``v``, maps as lists,
        NaN → None)."""

        def grid(a):
            return None if a is None else [[_num(x) for x in row] for row in np.asarray(a)]

        return {
            **self.stats,
            "R_b_a": np.asarray(self.R_b_a).tolist(),
            "t_b_a": np.asarray(self.t_b_a).tolist(),
            "u": np.asarray(self.u).tolist(),
            "v": np.asarray(self.v).tolist(),
            "diff_px": grid(self.diff_px),
            "sigma_a_px": grid(self.sigma_a),
            "sigma_b_px": grid(self.sigma_b),
        }


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def combined_sigma(sigma_a: np.ndarray | None, sigma_b: np.ndarray | None) -> np.ndarray | None:
    """``sqrt(σ_a² + σ_b²)`` of those that are not None (None when both are)."""
    present = [s for s in (sigma_a, sigma_b) if s is not None]
    if not present:
        return None
    return np.sqrt(sum(np.asarray(s) ** 2 for s in present))


def covariance_of(calibration) -> np.ndarray | None:
    """The calibration's (P, P) parameter covariance, or None when it has no finite one."""
    cov = np.asarray(getattr(calibration, "covariance", np.zeros((0, 0))), dtype=np.float64)
    P = 5 + calibration.camera.model.n_coeffs
    if cov.shape != (P, P) or not np.all(np.isfinite(cov)):
        return None
    return cov


def image_size_of(cal_a, cal_b) -> tuple[int, int]:
    """The common image size (width, height) of the two calibrations.

    Raises:
      InputError: either lacks an image size, or the sizes differ (a difference of two
        calibrations is defined over one imager; rescaling one is not done here).
    """
    sa = tuple(int(x) for x in cal_a.image_size)
    sb = tuple(int(x) for x in cal_b.image_size)
    for name, s in (("A", sa), ("B", sb)):
        if len(s) != 2 or s[0] <= 0 or s[1] <= 0:
            raise InputError(f"calibration {name} has no image size ({s[0]}x{s[1]}); the "
                             "comparison needs the imager both were calibrated on")
    if sa != sb:
        raise InputError(f"the calibrations are of different image sizes: A {sa[0]}x{sa[1]}, "
                         f"B {sb[0]}x{sb[1]} px; compare calibrations of one imager (a scaled "
                         "image needs its calibration scaled first)")
    return sa


def _unproject_checked(camera: Camera, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit rays (..., 3) of pixels ``q`` (..., 2) and where they are valid (converged,
    reprojecting to ``q`` within :data:`REPROJECTION_TOL_PX`, on the injective branch)."""
    ray, ok = unproject(camera, jnp.asarray(q, jnp.float64))
    ray, ok = np.asarray(ray), np.asarray(ok)
    ok = ok & np.all(np.isfinite(ray), axis=-1)
    safe = np.where(ok[..., None], ray, np.array([0.0, 0.0, 1.0]))
    back = np.asarray(project(camera, jnp.asarray(safe)))
    ok = ok & (np.linalg.norm(back - q, axis=-1) <= REPROJECTION_TOL_PX)
    ok = ok & on_branch(camera, safe)
    return np.where(ok[..., None], ray, np.nan), ok


def ray_angles(R: np.ndarray, v_a: np.ndarray, v_b: np.ndarray) -> np.ndarray:
    """Angles (N,) radians between ``v_b`` and ``R v_a`` (unit rays (N, 3); atan2 form, exact
    near 0)."""
    w = v_a @ R.T
    return np.arctan2(np.linalg.norm(np.cross(v_b, w), axis=-1), np.sum(v_b * w, axis=-1))


def rotation_angle(R: np.ndarray) -> float:
    """The angle (radians) of a rotation matrix, ``atan2(|axial(R − Rᵀ)|/2, (tr R − 1)/2)``
    (accurate near 0, unlike ``arccos``)."""
    axial = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.arctan2(0.5 * np.linalg.norm(axial), 0.5 * (np.trace(R) - 1.0)))


def wahba_rotation(v_a: np.ndarray, v_b: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The rotation ``R`` (3, 3) maximising ``Σ wᵢ v_bᵢᵀ R v_aᵢ`` (Kabsch, 1976): from the SVD
    ``U S Vᵀ`` of ``Σ wᵢ v_bᵢ v_aᵢᵀ``, ``R = U diag(1, 1, det(U Vᵀ)) Vᵀ`` (a proper rotation).

    Raises:
      InputError: the weighted rays do not determine a rotation (fewer than two independent
        directions).
    """
    M = np.einsum("n,ni,nj->ij", weights, v_b, v_a)
    U, S, Vt = np.linalg.svd(M)
    if not S[1] > 1e-12 * max(S[0], 1e-300):
        raise InputError("the rays to fit the rotation on do not determine it (all along one "
                         "direction); widen fit_radius or use fit='none'")
    d = np.sign(np.linalg.det(U @ Vt)) or 1.0
    return U @ np.diag([1.0, 1.0, d]) @ Vt


def fit_rotation(v_a: np.ndarray, v_b: np.ndarray, prior: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, int]:
    """Robust rotation from rays ``v_a`` (N, 3) onto ``v_b`` (N, 3), weights ``prior`` (N,).

    Iteratively reweighted :func:`wahba_rotation`: each round the normalised residuals
    ``rᵢ = θᵢ·sqrt(priorᵢ)`` (``θ`` the angle between ``v_b`` and ``R v_a``) get Huber weights
    ``min(1, k s / rᵢ)``, ``k`` = :data:`HUBER_K`, ``s`` = 1.4826 × their median (the robust
    scale), until the rotation changes by less than 1e-14 rad (at most 50 rounds).

    Returns:
      ``R`` (3, 3), the final weights (N,) (prior × Huber), the number of rounds.
    """
    prior = np.ones(len(v_a)) if prior is None else np.asarray(prior, dtype=np.float64)
    w = prior.copy()
    R = wahba_rotation(v_a, v_b, w)
    rounds = 1
    while rounds < _MAX_ROUNDS:
        r = ray_angles(R, v_a, v_b) * np.sqrt(prior)
        s = _MAD_TO_SIGMA * float(np.median(r))
        if not s > 0:  # an exact fit: nothing to down-weight
            break
        rounds += 1
        w = prior * np.minimum(1.0, HUBER_K * s / np.maximum(r, 1e-300))
        R_new = wahba_rotation(v_a, v_b, w)
        step = rotation_angle(R_new @ R.T)
        R = R_new
        if step < 1e-14:
            break
    return R, w, rounds


def _skew(a: np.ndarray) -> np.ndarray:
    """(..., 3) → (..., 3, 3) with ``_skew(a) @ b = a × b``."""
    z = np.zeros(a.shape[:-1])
    x, y, w = a[..., 0], a[..., 1], a[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1),
                     np.stack([-y, x, z], -1)], -2)


def _rigid_solve(p_a, v_b, w, R, t, scale):
    """Levenberg–Marquardt on ``Σ wᵢ |unit(R pᵢ + t) − v_bᵢ|²`` with fixed weights, from
    ``(R, t)``; steps ``R ← exp(ω) R``, ``t ← t + scale·τ`` (``τ`` dimensionless)."""
    from jaxcal.geometry import so3

    def cost_of(R, t):
        u = p_a @ R.T + t
        e = u / np.linalg.norm(u, axis=-1, keepdims=True) - v_b
        return float(np.sum(w * np.sum(e * e, axis=-1)))

    cost, lam = cost_of(R, t), 1e-6
    for _ in range(100):
        Rp = p_a @ R.T
        u = Rp + t
        nrm = np.linalg.norm(u, axis=-1, keepdims=True)
        uh = u / nrm
        e = uh - v_b
        P = (np.eye(3) - uh[:, :, None] * uh[:, None, :]) / nrm[..., None]  # d unit(u) / du
        J = np.concatenate([-P @ _skew(Rp), scale * P], axis=-1)  # (N, 3, 6)
        H = np.einsum("n,nki,nkj->ij", w, J, J)
        g = np.einsum("n,nki,nk->i", w, J, e)
        while True:
            step = np.linalg.solve(H + lam * np.diag(np.maximum(np.diag(H), 1e-300)), -g)
            R_new, t_new = so3.exp_host(step[:3]) @ R, t + scale * step[3:]
            new = cost_of(R_new, t_new)
            if new <= cost:
                break
            lam *= 10.0
            if lam > 1e12:
                return R, t
        done = cost - new <= 1e-15 * max(cost, 1e-300) or np.linalg.norm(step) < 1e-15
        R, t, cost, lam = R_new, t_new, new, max(lam / 10.0, 1e-12)
        if done:
            break
    return R, t


def fit_rigid(p_a: np.ndarray, v_b: np.ndarray, prior: np.ndarray | None = None,
              distance: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Robust rigid transform ``(R, t)`` from points ``p_a`` (N, 3) of A's frame onto the unit
    rays ``v_b`` (N, 3) of B's: maximises the agreement of ``unit(R p + t)`` with ``v_b``
    (mrcal's implied transformation at a finite distance), from the rotation of
    :func:`fit_rotation`, by Levenberg–Marquardt on ``Σ wᵢ |unit(R pᵢ + t) − v_bᵢ|²`` (≈ the
    squared angles) inside the same Huber reweighting.

    Returns:
      ``R`` (3, 3), ``t`` (3,) (the units of ``p_a``), the final weights (N,), the rounds.
    """
    prior = np.ones(len(p_a)) if prior is None else np.asarray(prior, dtype=np.float64)
    rays = p_a / np.linalg.norm(p_a, axis=-1, keepdims=True)
    R, _, _ = fit_rotation(rays, v_b, prior)
    t = np.zeros(3)
    w = prior.copy()
    rounds = 0
    while rounds < _MAX_ROUNDS:
        rounds += 1
        R_old, t_old = R, t
        R, t = _rigid_solve(p_a, v_b, w, R, t, distance)
        u = p_a @ R.T + t
        r = np.arctan2(np.linalg.norm(np.cross(v_b, u), axis=-1), np.sum(v_b * u, axis=-1))
        r = r * np.sqrt(prior)
        s = _MAD_TO_SIGMA * float(np.median(r))
        if not s > 0:
            break
        w = prior * np.minimum(1.0, HUBER_K * s / np.maximum(r, 1e-300))
        if (rotation_angle(R @ R_old.T) < 1e-14
                and np.linalg.norm(t - t_old) < 1e-14 * distance and rounds > 1):
            break
    return R, t, w, rounds


@jax.jit
def _sigma_of_rays(camera: Camera, cov: jax.Array, rays: jax.Array) -> jax.Array:
    return spread(covariance_from_rays(camera, cov, rays), "worst")


def _sigma(camera: Camera, cov: np.ndarray | None, rays: np.ndarray, ok: np.ndarray):
    if cov is None:
        return None
    safe = np.where(ok[..., None], rays, np.array([0.0, 0.0, 1.0]))
    s = np.asarray(_sigma_of_rays(camera, jnp.asarray(cov), jnp.asarray(safe)))
    return np.where(ok, s, np.nan)


def _parse_grid(grid) -> tuple[int, int]:
    try:
        cols, rows = (int(g) for g in grid)
    except (TypeError, ValueError):
        raise InputError(f"grid: expected (columns, rows), got {grid!r}") from None
    if cols < 2 or rows < 2:
        raise InputError(f"grid: expected at least 2 columns and 2 rows, got {cols}x{rows}")
    return cols, rows


def projection_difference(
    cal_a,
    cal_b,
    *,
    grid: tuple[int, int] = (60, 40),
    fit: str = "rotation",
    fit_radius: float | None = None,
    distance: float | None = None,
    use_uncertainty: bool = True,
) -> ProjectionDifference:
    """The projection difference of two calibrations of one camera over its image.

    See the module docstring for the method. Any two jaxcal models can be compared (OpenCV,
    fisheye, rational, division, pinhole, of any file :func:`jaxcal.io.read_calibration`
    reads).

    Args:
      cal_a, cal_b: :class:`jaxcal.calib.Calibration` (``camera``, ``image_size``,
        ``covariance``; the covariance is used when finite).
      grid: (columns, rows) of the pixel grid, corner to corner over the image.
      fit: ``"rotation"`` (fit ``R_b_a``, the default), ``"rigid"`` (fit ``R_b_a`` and
        ``t_b_a`` for the points at ``distance``: :func:`fit_rigid`; needs ``distance``) or
        ``"none"`` (``R = I``: the models' own frames taken as the same).
      fit_radius: the fit uses pixels within ``fit_radius × image diagonal`` of the image
        centre (``0.5`` reaches the corners); None (default): every pixel defined in both
        models.
      distance: where the compared points are, along A's rays (the calibration's length
        unit, e.g. the board's); None (default): at infinity. It changes the result only with
        ``fit="rigid"`` (a rotation moves directions alike at every distance, and every
        jaxcal model is central).
      use_uncertainty: weight the fit by ``1/σ²`` of the combined uncertainty when a
        covariance is known (default True); False: equal weights.

    Returns:
      A :class:`ProjectionDifference`.

    Raises:
      InputError: different or missing image sizes, a bad ``grid``/``fit``/``fit_radius``,
        fewer than 3 pixels to fit on, or no pixel defined in both models.
    """
    if fit not in FITS:
        raise InputError(f"fit: expected one of {FITS}, got {fit!r}")
    if distance is not None and not (math.isfinite(distance) and distance > 0):
        raise InputError(f"distance: expected a positive finite distance, got {distance}")
    if fit == "rigid" and distance is None:
        raise InputError("fit='rigid': give the distance of the points (at infinity only a "
                         "rotation is implied: use fit='rotation')")
    if fit_radius is not None and not (math.isfinite(fit_radius) and fit_radius > 0):
        raise InputError(f"fit_radius: expected a positive fraction of the image diagonal, "
                         f"got {fit_radius}")
    cols, rows = _parse_grid(grid)
    size = image_size_of(cal_a, cal_b)
    cam_a, cam_b = cal_a.camera, cal_b.camera
    cov_a, cov_b = covariance_of(cal_a), covariance_of(cal_b)
    u, v, q = pixel_grid(size, cols, rows)

    v_a, ok_a = _unproject_checked(cam_a, q)
    if not ok_a.any():
        raise InputError("camera A unprojects no pixel of the grid")
    sigma_a = _sigma(cam_a, cov_a, v_a, ok_a)

    fit_mask = np.zeros((rows, cols), bool)
    fit_weight = np.zeros((rows, cols))
    R, t, rounds = np.eye(3), np.zeros(3), 0
    d = 1.0 if distance is None else float(distance)
    if fit != "none":
        v_b, ok_b = _unproject_checked(cam_b, q)
        fit_mask = ok_a & ok_b
        if fit_radius is not None:
            centre = np.array([(size[0] - 1) / 2, (size[1] - 1) / 2])
            radius = fit_radius * math.hypot(*size)
            fit_mask &= np.linalg.norm(q - centre, axis=-1) <= radius
        prior = np.ones((rows, cols))
        if use_uncertainty:
            s_b = _sigma(cam_b, cov_b, v_b, ok_b)
            s = combined_sigma(sigma_a, s_b)
            if s is not None:
                fit_mask &= np.isfinite(s) & (s > 0)
                prior = 1.0 / np.where(fit_mask, s, 1.0) ** 2
        if int(fit_mask.sum()) < 3:
            raise InputError(f"only {int(fit_mask.sum())} pixels of the grid are defined in "
                             "both models inside the fit radius; the rotation needs at least 3 "
                             "(widen fit_radius or use fit='none')")
        if fit == "rigid":
            R, t, w, rounds = fit_rigid(d * v_a[fit_mask], v_b[fit_mask], prior[fit_mask], d)
        else:
            R, w, rounds = fit_rotation(v_a[fit_mask], v_b[fit_mask], prior[fit_mask])
        fit_weight[fit_mask] = w

    rays_b = d * np.where(ok_a[..., None], v_a, np.array([0.0, 0.0, 1.0])) @ R.T + t
    ok_b_proj = ok_a & on_branch(cam_b, rays_b)
    q_b = np.asarray(project(cam_b, jnp.asarray(rays_b)))
    ok = ok_b_proj & np.all(np.isfinite(q_b), axis=-1)
    if not ok.any():
        raise InputError("no pixel of the grid is defined in both models (A's rays all fall "
                         "outside B's valid projection region)")
    diff_xy = np.where(ok[..., None], q_b - q, np.nan)
    diff_px = np.where(ok, np.linalg.norm(q_b - q, axis=-1), np.nan)
    sigma_b = _sigma(cam_b, cov_b, rays_b, ok)
    if sigma_a is not None:
        sigma_a = np.where(ok, sigma_a, np.nan)

    stats = _stats(diff_px, sigma_a, sigma_b)
    angle = rotation_angle(R)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    n_axis = np.linalg.norm(axis)
    stats.update({
        "n_pixels": rows * cols,
        "n_undefined": int((~ok).sum()),
        "n_not_unprojected_a": int((~ok_a).sum()),
        "n_outside_b": int((ok_a & ~ok).sum()),
        "n_fit": int(fit_mask.sum()),
        "rotation_deg": math.degrees(angle),
        "rotation_axis": (axis / n_axis).tolist() if angle > 0 and n_axis > 0 else None,
        "fit": fit,
        "fit_radius": fit_radius,
        "distance": distance,
        "translation": t.tolist(),
        "fit_rounds": rounds,
        "fit_weighted_by_uncertainty": bool(use_uncertainty and fit != "none"
                                            and stats["uncertainty"] != "none"),
        "grid": [cols, rows],
        "image_size": list(size),
        "models": [cam_a.model.name, cam_b.model.name],
    })
    return ProjectionDifference(u, v, diff_px, diff_xy, R, sigma_a, sigma_b, fit_mask,
                                fit_weight, stats, t)


def _stats(diff_px: np.ndarray, sigma_a, sigma_b) -> dict[str, Any]:
    d = diff_px[np.isfinite(diff_px)]
    who = {(True, True): "both", (True, False): "a", (False, True): "b", (False, False): "none"}
    out: dict[str, Any] = {
        "median": float(np.median(d)) if d.size else None,
        "max": float(np.max(d)) if d.size else None,
        "p95": float(np.percentile(d, 95)) if d.size else None,
        "mean": float(np.mean(d)) if d.size else None,
        "uncertainty": who[(sigma_a is not None, sigma_b is not None)],
        "frac_over_1sigma": None,
        "median_sigma": None,
    }
    s = combined_sigma(sigma_a, sigma_b)
    if s is not None:
        both = np.isfinite(diff_px) & np.isfinite(s)
        if both.any():
            out["frac_over_1sigma"] = float(np.mean(diff_px[both] > s[both]))
            out["median_sigma"] = float(np.median(s[both]))
    return out
