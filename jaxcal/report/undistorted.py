"""Report panel: one calibration image undistorted, with the pixels that have no preimage masked.

When the report knows the images (``ReportData.extra["image_paths"]``, ``{view name: path}``,
given by ``jaxcal calibrate IMAGES…``), the view with the most corners is undistorted with
:func:`jaxcal.models.undistort_map.undistortion_map` at ``alpha = 1`` (the new camera matrix of
``cv2.getOptimalNewCameraMatrix`` that keeps every source pixel, ``docs/undistortion.md``), so
that the whole field of view is shown. Pixels of the new view without a preimage — a sample
outside the source image, a ray behind the camera, or a ray past the lens map's fold-over where
the undistortion is not unique (``docs/stability.md``) — are tinted red. Straight lines of the
scene should look straight everywhere else.

Images are read with OpenCV when installed, else with Pillow (``matplotlib.image.imread``);
without either, or without images, the panel is left out (None).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxcal.models.undistort_map import (
    optimal_new_camera_matrix,
    remap_bilinear,
    undistortion_map,
)
from jaxcal.report.panels import Panel, _figure, _image_axes

ALPHA = 1.0  # keep every source pixel: the no-preimage region is then visible
MASK_RGBA = (1.0, 0.0, 0.0, 0.45)


def _read_gray(path: Path) -> np.ndarray | None:
    """The image as (H, W) float in [0, 1], or None when it cannot be read."""
    try:
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        return None if img is None else img.astype(np.float64) / 255.0
    except ImportError:
        pass
    try:
        from matplotlib.image import imread

        img = np.asarray(imread(str(path)), dtype=np.float64)
    except (OSError, ValueError):
        return None
    if img.ndim == 3:
        img = img[..., :3].mean(axis=-1)
    return img / 255.0 if img.max() > 1.0 else img


def undistorted_image_panel(data) -> Panel | None:
    """The source image with its corners, and its undistortion with the invalid pixels masked."""
    paths = data.extra.get("image_paths") or {}
    if not paths:
        return None
    counts = {n: int(u.sum()) for n, u in zip(data.names, data.used, strict=True) if n in paths}
    if not counts:
        return None
    name = max(counts, key=counts.get)
    img = _read_gray(Path(paths[name]))
    w, h = data.image_size
    if img is None or img.shape != (h, w):
        return None
    cam = data.calibration.camera
    new_K, roi = optimal_new_camera_matrix(cam, (w, h), ALPHA)
    map_x, map_y, valid = undistortion_map(cam, (w, h), new_K)
    out = remap_bilinear(img, map_x, map_y)
    fig = _figure(12, 12 * h / w / 2 + 1.2)
    ax_src, ax_new = fig.subplots(1, 2)
    ax_src.imshow(img, cmap="gray", vmin=0, vmax=1, extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    v = data.names.index(name)
    q = data.image_points[v][data.used[v]]
    ax_src.scatter(q[:, 0], q[:, 1], s=5, color="tab:cyan", linewidths=0)
    _image_axes(ax_src, w, h)
    ax_src.set_title(f"{name} as recorded ({q.shape[0]} corners)", loc="left")
    ax_new.imshow(out, cmap="gray", vmin=0, vmax=1, extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    overlay = np.zeros((h, w, 4))
    overlay[~valid] = MASK_RGBA
    ax_new.imshow(overlay, extent=(-0.5, w - 0.5, h - 0.5, -0.5), interpolation="nearest")
    _image_axes(ax_new, w, h)
    ax_new.set_xlabel("u of the undistorted view (px)")
    ax_new.set_ylabel("v of the undistorted view (px)")
    frac = float(valid.mean())
    ax_new.set_title(f"undistorted (alpha = {ALPHA:g}); red: no preimage, "
                     f"{100 * (1 - frac):.1f}%", loc="left")
    return Panel(
        name="undistorted",
        title="Undistorted image",
        figure=fig,
        numbers={
            "image": name,
            "alpha": ALPHA,
            "new_camera_matrix": np.asarray(new_K).tolist(),
            "valid_roi_xywh": list(roi),
            "valid_fraction": frac,
        },
        caption="Left: the calibration image with the most corners (cyan dots). Right: the same "
        "image undistorted by the fitted model into a pinhole view that keeps every source "
        "pixel (alpha = 1, pixels of the new view); red: pixels with no preimage (outside the "
        "source image, or past a fold-over of the lens map, where the model's undistortion is "
        "not unique). Straight edges should look straight wherever the image is not red.",
    )
