"""Undistortion maps and remapping, jaxcal against OpenCV on the same cameras, in one run.

For each camera (the bundled OpenCV 5.1 fits of data/opencv_left_chessboard, opencv5 and
opencv8; an opencv5 polynomial fitted to a 152° equidistant lens over its central 45°, whose
radial map folds over inside the image; a fisheye with a fold at 60°):

- map build: ``jaxcal.models.undistort_map.undistortion_map`` (map + validity mask; first call,
  with compilation, apart) vs ``cv2.initUndistortRectifyMap(..., CV_32FC1)``, both with the same
  new camera matrix; ``optimal_new_camera_matrix`` vs ``cv2.getOptimalNewCameraMatrix``;
- map accuracy: every output pixel's sample unprojected with jaxcal's exact (converged)
  undistortion and projected back with the new camera matrix; the distance to the pixel, max
  over the pixels jaxcal marks valid: jaxcal's float64 map, its float32 cast, OpenCV's float32
  map; and over the pixels whose OpenCV sample lies inside the image but that jaxcal marks
  invalid (beyond the fold: samples of other rays), their number and error;
- remap: ``cv2.remap`` (INTER_LINEAR) vs jaxcal's JAX bilinear gather ``remap_bilinear`` on the
  bundled image left01.jpg (8-bit grey), with the largest difference over valid pixels.

``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_undistort_map.py [--repeat 5]
[--json PATH]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "opencv_left_chessboard"
SIZE = (640, 480)


def _timed(fn, repeat: int):
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times), out


def cameras():
    from jaxcal.models import Fisheye, OpenCV, make_camera

    ref = json.loads((DATA / "opencv_reference.json").read_text())["calibrations"]
    out = []
    bundled = (("pinhole_default", "bundled opencv5"), ("pinhole_rational", "bundled opencv8"))
    for key, name in bundled:
        K, D = np.array(ref[key]["K"]), np.array(ref[key]["dist"])
        D = D[:8] if D.size == 14 else D
        out.append((name, make_camera(OpenCV(D.size), K, D), K, D, None, "opencv"))
    K = np.array([[300.0, 0, 319.5], [0, 300.0, 239.5], [0, 0, 1]])
    D = np.array([-0.328, 0.162, 0.0, 0.0, -0.049])
    wide = K.copy()
    wide[0, 0] = wide[1, 1] = 200.0
    out.append(("fold-over opencv5 (new f 200)", make_camera(OpenCV(5), K, D), K, D, wide,
                "opencv"))  # fmt: skip
    Kf = np.array([[250.0, 0, 319.5], [0, 250.0, 239.5], [0, 0, 1]])
    kf = np.array([-0.3, 0.0, 0.0, 0.0])
    widef = Kf.copy()
    widef[0, 0] = widef[1, 1] = 120.0
    out.append(("fold-over fisheye (new f 120)", make_camera(Fisheye(), Kf, kf), Kf, kf, widef,
                "fisheye"))  # fmt: skip
    return out


def camera_row(name, cam, K, D, new_K, family, image, repeat: int) -> dict:
    """The measurements of one camera (module docstring)."""
    import cv2

    from jaxcal.models import undistort_map as um

    row: dict = {"camera": name, "model": cam.model.name}
    if new_K is None:  # the optimal new camera matrix, alpha = 1 (every source pixel)
        first, ours, (new_K, roi) = _timed(
            lambda: um.optimal_new_camera_matrix(cam, SIZE, 1.0), repeat
        )
        _, peer, (Kc, roic) = _timed(lambda: cv2.getOptimalNewCameraMatrix(K, D, SIZE, 1.0), repeat)
        rel = np.abs(new_K - Kc) / np.abs(Kc).clip(1e-300) * (Kc != 0)
        row["new_K"] = dict(ours_s=ours, first_s=first, opencv_s=peer, ratio=ours / peer,
                            max_rel_diff=float(rel.max()),
                            roi_equal=tuple(roi) == tuple(roic))  # fmt: skip
    first, ours, (mx, my, valid) = _timed(
        lambda: um.undistortion_map(cam, SIZE, new_K=new_K, dtype=np.float64), repeat
    )
    if family == "fisheye":
        def cvmap():
            return cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), new_K, SIZE, cv2.CV_32FC1)
    else:
        def cvmap():
            return cv2.initUndistortRectifyMap(K, D, None, new_K, SIZE, cv2.CV_32FC1)
    _, peer, (cx, cy) = _timed(cvmap, repeat)
    row["map"] = dict(ours_s=ours, first_s=first, opencv_s=peer, ratio=ours / peer,
                      valid_fraction=float(valid.mean()))  # fmt: skip
    e64, ok = um.map_inverse_error(cam, mx, my, new_K)
    e32, _ = um.map_inverse_error(cam, mx.astype(np.float32), my.astype(np.float32), new_K)
    ecv, _ = um.map_inverse_error(cam, cx, cy, new_K)
    inside = (cx >= 0) & (cx <= SIZE[0] - 1) & (cy >= 0) & (cy <= SIZE[1] - 1)
    wrong = inside & ~valid
    row["accuracy_px"] = dict(
        ours_f64_max=float(e64[valid].max()), ours_f32_max=float(e32[valid].max()),
        opencv_max_on_valid=float(ecv[valid].max()), all_valid_converged=bool(ok[valid].all()),
        opencv_inside_but_no_preimage=int(wrong.sum()),
        opencv_error_there_median=float(np.median(ecv[wrong])) if wrong.any() else None,
        opencv_error_there_max=float(ecv[wrong].max()) if wrong.any() else None,
        max_abs_map_diff_vs_opencv=float(max(np.abs(mx - cx)[valid].max(),
                                             np.abs(my - cy)[valid].max())),
    )  # fmt: skip
    fx, fy = mx.astype(np.float32), my.astype(np.float32)
    first, ours, img_ours = _timed(lambda: um.remap_bilinear(image, fx, fy), repeat)
    _, peer, img_cv = _timed(
        lambda: cv2.remap(image, fx, fy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
        repeat,
    )
    diff = np.abs(img_ours.astype(int) - img_cv.astype(int))
    row["remap"] = dict(ours_s=ours, first_s=first, opencv_s=peer, ratio=ours / peer,
                        max_grey_diff_valid=int(diff[valid].max()))  # fmt: skip
    return row


def run(repeat: int) -> list[dict]:
    import cv2

    image = cv2.imread(str(DATA / "images" / "left01.jpg"), cv2.IMREAD_GRAYSCALE)
    return [camera_row(*c, image, repeat) for c in cameras()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    import cv2

    import jaxcal

    rows = run(args.repeat)
    print(f"jaxcal {jaxcal.__version__}, OpenCV {cv2.__version__}, {SIZE[0]}x{SIZE[1]} maps, "
          f"median of {args.repeat} (first call apart)")  # fmt: skip
    print("| camera | map ms (first) | cv2 map ms | ratio | valid % | err f64 px | err f32 px | "
          "cv2 err px (valid) | cv2 in-image, no preimage: pixels, median/max err px | "
          "remap ms (first) | cv2.remap ms | ratio | max grey diff |")  # fmt: skip
    print("|" + "---|" * 13)
    for r in rows:
        m, a, rm = r["map"], r["accuracy_px"], r["remap"]
        wrong = (f"{a['opencv_inside_but_no_preimage']}, {a['opencv_error_there_median']:.1f}/"
                 f"{a['opencv_error_there_max']:.1f}" if a["opencv_inside_but_no_preimage"]
                 else "0")  # fmt: skip
        print(f"| {r['camera']} | {1e3 * m['ours_s']:.1f} ({1e3 * m['first_s']:.0f}) | "
              f"{1e3 * m['opencv_s']:.2f} | {m['ratio']:.1f} | {100 * m['valid_fraction']:.2f} | "
              f"{a['ours_f64_max']:.1e} | {a['ours_f32_max']:.1e} | {a['opencv_max_on_valid']:.1e} "
              f"| {wrong} | {1e3 * rm['ours_s']:.1f} ({1e3 * rm['first_s']:.0f}) | "
              f"{1e3 * rm['opencv_s']:.2f} | {rm['ratio']:.1f} | {rm['max_grey_diff_valid']} |")
    for r in rows:
        if "new_K" in r:
            k = r["new_K"]
            print(f"{r['camera']}: optimal_new_camera_matrix(alpha=1) {1e3 * k['ours_s']:.2f} ms "
                  f"vs cv2.getOptimalNewCameraMatrix {1e3 * k['opencv_s']:.3f} ms; max relative "
                  f"difference {k['max_rel_diff']:.1e}, roi equal: {k['roi_equal']}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
