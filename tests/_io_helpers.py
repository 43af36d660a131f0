"""Shared helpers of the io/report/cli tests: a Calibration made by OpenCV, independent of
jaxcal's solver (``cv2.calibrateCameraExtended`` on a corners file)."""

from __future__ import annotations

import numpy as np

from jaxcal.calib.result import Calibration
from jaxcal.io import CornerSet
from jaxcal.models import make_camera, model_from_name

OPENCV_STD_ORDER = (
    "fx",
    "fy",
    "cx",
    "cy",
    "k1",
    "k2",
    "p1",
    "p2",
    "k3",
    "k4",
    "k5",
    "k6",
    "s1",
    "s2",
    "s3",
    "s4",
    "tx",
    "ty",
)


def opencv_calibration(cs: CornerSet, model_name: str = "opencv5") -> Calibration:
    """``cv2.calibrateCameraExtended`` on ``cs`` (opencv5 or opencv8) as a Calibration."""
    import cv2

    model = model_from_name(model_name)
    flags = {"opencv5": 0, "opencv8": cv2.CALIB_RATIONAL_MODEL}[model_name]
    obj = [o.astype(np.float32) for o in cs.object_points]
    img = [q.astype(np.float32) for q in cs.image_points]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, np.finfo(float).eps)
    rms, K, dist, rvecs, tvecs, std_in, _, per_view = cv2.calibrateCameraExtended(
        obj, img, tuple(cs.image_size), None, None, flags=flags, criteria=crit
    )
    dist = dist.ravel()[: model.n_coeffs]
    n_max = max(q.shape[0] for q in cs.image_points)
    V = cs.n_views
    res = np.zeros((V, n_max, 2))
    mask = np.zeros((V, n_max), bool)
    for v in range(V):
        proj, _ = cv2.projectPoints(cs.object_points[v], rvecs[v], tvecs[v], K, dist)
        n = cs.image_points[v].shape[0]
        res[v, :n] = cs.image_points[v] - proj.reshape(-1, 2)
        mask[v, :n] = True
    std_by_name = dict(zip(OPENCV_STD_ORDER, std_in.ravel(), strict=False))
    names = ("fx", "fy", "cx", "cy", "skew") + model.coeff_names
    std = np.array([std_by_name.get(n, 0.0) for n in names])
    return Calibration(
        model=model,
        image_size=tuple(cs.image_size),
        camera=make_camera(model, K, dist),
        rms_px=float(rms),
        per_view_rms_px=per_view.ravel(),
        view_names=cs.names,
        rvecs=np.array(rvecs).reshape(V, 3),
        tvecs=np.array(tvecs).reshape(V, 3),
        param_names=names,
        std_dev=std,
        covariance=np.diag(std**2),
        residuals_px=res,
        mask=mask,
        rejected=(),
        status="converged",
        iterations=0,
        n_points=int(mask.sum()),
        extras={"source": "cv2.calibrateCameraExtended"},
    )


def reference_calibration(set_dir, fit: str = "pinhole_default") -> tuple[Calibration, CornerSet]:
    """The OpenCV reference fit stored in ``set_dir/opencv_reference.json`` as a Calibration
    (residuals by ``cv2.projectPoints``; standard deviations unknown, NaN)."""
    import json

    import cv2

    from jaxcal.io import read_corners

    cs = read_corners(set_dir / "corners.json")
    ref = json.loads((set_dir / "opencv_reference.json").read_text())["calibrations"][fit]
    model = model_from_name("opencv8" if fit == "pinhole_rational" else "opencv5")
    K, dist = np.array(ref["K"]), np.array(ref["dist"])
    assert np.all(dist[model.n_coeffs :] == 0)
    dist = dist[: model.n_coeffs]
    rvecs, tvecs = np.array(ref["rvecs"]), np.array(ref["tvecs"])
    n_max = max(q.shape[0] for q in cs.image_points)
    res = np.zeros((cs.n_views, n_max, 2))
    mask = np.zeros((cs.n_views, n_max), bool)
    for v in range(cs.n_views):
        proj, _ = cv2.projectPoints(cs.object_points[v], rvecs[v], tvecs[v], K, dist)
        n = cs.image_points[v].shape[0]
        res[v, :n] = cs.image_points[v] - proj.reshape(-1, 2)
        mask[v, :n] = True
    names = ("fx", "fy", "cx", "cy", "skew") + model.coeff_names
    cal = Calibration(
        model=model,
        image_size=tuple(cs.image_size),
        camera=make_camera(model, K, dist),
        rms_px=float(ref["rms_px"]),
        per_view_rms_px=np.array(ref["per_view_rms_px"]),
        view_names=cs.names,
        rvecs=rvecs,
        tvecs=tvecs,
        param_names=names,
        std_dev=np.full(len(names), np.nan),
        covariance=np.full((len(names),) * 2, np.nan),
        residuals_px=res,
        mask=mask,
        rejected=(),
        status="converged",
        iterations=0,
        n_points=int(mask.sum()),
    )
    return cal, cs
