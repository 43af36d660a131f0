"""Project points with mrcal itself: the reference for jaxcal's reading of ``.cameramodel`` files.

Run with a Python that has mrcal (mrcal 2.5 needs Python 3.12: ``pip install --no-deps mrcal``
plus ``numpysane`` and ``numpy``):

    python mrcal_project.py OUT.json MODEL.cameramodel [MODEL.cameramodel ...]

For each model: the directions ``v`` (camera frame) through the pixels of a 9 x 7 grid spanning
the whole image (corners included) for the pinhole camera of the model's fx, fy, cx, cy
(no undistortion needed, which a strongly distorted model may not have at the corners), and
``q = mrcal.project(v, *model.intrinsics())`` are recorded, as
``{file name: {"lensmodel", "v": [[x, y, z], ...], "q": [[u, v], ...], "rt_cam_ref",
"Rt_cam_ref"}}`` (``Rt_cam_ref``: mrcal's 4 x 3 form, the rotation's rows then the translation). jaxcal's
``tests/test_io_formats.py`` projects the same ``v`` through the model as jaxcal reads it.
"""

import json
import sys
from pathlib import Path

import mrcal
import numpy as np


def main(out: str, models: list[str]) -> None:
    result = {}
    for path in models:
        m = mrcal.cameramodel(path)
        lensmodel, intrinsics = m.intrinsics()
        w, h = (int(x) for x in m.imagersize())
        u, v = np.meshgrid(np.linspace(0, w - 1, 9), np.linspace(0, h - 1, 7))
        q0 = np.stack([u.ravel(), v.ravel()], axis=-1)
        fx, fy, cx, cy = intrinsics[:4]
        rays = np.stack([(q0[:, 0] - cx) / fx, (q0[:, 1] - cy) / fy, np.ones(len(q0))], -1)
        q = mrcal.project(rays, lensmodel, intrinsics)
        result[Path(path).name] = {"lensmodel": lensmodel, "v": rays.tolist(), "q": q.tolist(),
                                   "rt_cam_ref": m.rt_cam_ref().tolist(),
                                   "Rt_cam_ref": m.Rt_cam_ref().tolist()}
    Path(out).write_text(json.dumps(result) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
