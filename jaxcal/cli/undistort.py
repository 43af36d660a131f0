"""``jaxcal undistort``: undistorted images of a calibrated camera, and where they are valid.

    jaxcal undistort IMAGE... --calibration CAL [--camera NAME] [--alpha A] [--new-size WxH]
                     [--center-principal-point] [--remap auto|opencv|jax] --out DIR
    jaxcal undistort A=FILES B=FILES --rig RIG.json --pair A,B [--alpha A] ... --out DIR

``CAL`` is any calibration file :func:`jaxcal.io.read_calibration` reads (jaxcal's JSON, OpenCV
YAML, ``rig.json`` with ``--camera``, mrcal, Kalibr, ROS, COLMAP); its image size is required.
The map is built once (:func:`jaxcal.models.undistort_map.undistortion_map`), with the new
camera matrix of :func:`~jaxcal.models.undistort_map.optimal_new_camera_matrix` (the rule of
``cv2.getOptimalNewCameraMatrix``; ``--alpha 0`` keeps only valid pixels, ``1`` every source
pixel), and every image is remapped with it: ``cv2.remap`` (bilinear, black outside) when
OpenCV is installed, else jaxcal's bilinear gather in JAX (``--remap`` chooses).

``DIR`` receives, all at once (:func:`jaxcal.io.staged_output`; ``docs/cli.md``):
``<name>.png`` per image (names unique by construction, as ``jaxcal batch``'s), ``valid_mask.png``
(255 where the output pixel has a preimage in the image: the sample is inside the image and the
ray is inside the lens's fold-over boundary; 0 elsewhere), ``new_camera.json`` (a jaxcal
calibration of the undistorted pinhole view, with the source, ``alpha``, the valid rectangle
``roi`` and the valid fraction under ``undistortion``) and ``new_camera.yaml`` (the same in
OpenCV's FileStorage form). Exit status 0; 1 when no output pixel has a preimage (nothing
written); 2 for bad input (a bad calibration file, an image that cannot be read or has another
size than the calibration's), nothing written.

With ``--rig RIG.json --pair A,B`` (a ``rig.json`` of ``jaxcal calibrate-rig``) the images of
cameras A (left) and B (right), given as ``A=FILES B=FILES`` (files, folders or glob patterns,
comma-separated), are rectified: :func:`jaxcal.rig.stereo.rectify_pair` (``cv2.stereoRectify``'s
algorithm, ``--alpha`` its free scaling, zero disparity) gives ``R1 R2 P1 P2``, and each camera's
map is :func:`~jaxcal.models.undistort_map.undistortion_map` with ``new_K = P_i``, ``R = R_i``.
``DIR`` receives ``<name>.png`` per image, ``valid_mask_<A>.png``, ``valid_mask_<B>.png``,
``stereo_<A>_<B>.yaml`` (``M1 D1 M2 D2 R T E F R1 R2 P1 P2 Q``) and ``rectification.json``.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal.cli._common import EXIT_OK, InputError, RunFailed, say
from jaxcal.cli._options import add_out

__all__ = ["add_undistort_arguments", "main_undistort", "parse_size"]

MASK, NEW_CAMERA_JSON, NEW_CAMERA_YAML = "valid_mask.png", "new_camera.json", "new_camera.yaml"
_FIXED = (MASK, NEW_CAMERA_JSON, NEW_CAMERA_YAML)


def add_undistort_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``undistort`` options to ``parser`` (a sub-command parser)."""
    parser.add_argument("images", nargs="+", metavar="IMAGE",
                        help="image files, folders (their images) or glob patterns")
    parser.add_argument("--calibration", default=None, metavar="CAL",
                        help="calibration file (jaxcal JSON, OpenCV YAML, rig.json, ...)")
    parser.add_argument("--rig", default=None, metavar="RIG.json",
                        help="rectify a stereo pair of this rig (with --pair; each IMAGE is "
                             "then CAMERA=FILES)")
    parser.add_argument("--pair", default=None, metavar="A,B",
                        help="the rig's left and right cameras (with --rig)")
    parser.add_argument("--camera", default=None, metavar="NAME",
                        help="the camera of a calibration file that holds several")
    parser.add_argument("--alpha", type=float, default=0.0, metavar="A",
                        help="free scaling of the new camera matrix: 0 only valid pixels "
                             "(default), 1 every source pixel kept")
    parser.add_argument("--new-size", default=None, metavar="WxH",
                        help="size of the undistorted images (default: the calibration's)")
    parser.add_argument("--center-principal-point", action="store_true",
                        help="put the new principal point at the image centre")
    parser.add_argument("--remap", choices=("auto", "opencv", "jax"), default="auto",
                        help="cv2.remap (opencv), jaxcal's JAX bilinear gather (jax), or "
                             "OpenCV when installed (auto, the default)")
    add_out(parser, help="output folder (required)")


def parse_size(text: str | None, what: str = "--new-size") -> tuple[int, int] | None:
    """``"800x600"`` → ``(800, 600)``; ``None`` passes."""
    if text is None:
        return None
    parts = text.lower().replace("×", "x").split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise InputError(f"{what}: expected WIDTHxHEIGHT in pixels (e.g. 800x600), got "
                         f"{text!r}") from None
    if w <= 0 or h <= 0:
        raise InputError(f"{what}: expected positive width and height, got {text!r}")
    return w, h


def _image_io(backend: str):
    """``(read, write, remap, name)``: OpenCV's, or Pillow's with jaxcal's gather."""
    from jaxcal.io.detect import import_cv2
    from jaxcal.models.undistort_map import remap_bilinear

    cv2 = import_cv2(required=backend == "opencv")
    if cv2 is not None:
        def read(path: Path):
            return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)

        def write(path: Path, image: np.ndarray) -> None:
            if not cv2.imwrite(str(path), image):
                raise OSError(f"could not write {path}")

        def remap_cv2(image, mx, my):
            return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

        if backend == "jax":
            return read, write, remap_bilinear, "jaxcal's JAX bilinear gather"
        return read, write, remap_cv2, "cv2.remap (INTER_LINEAR)"
    try:
        from PIL import Image
    except ImportError:
        raise InputError("jaxcal undistort reads and writes images with OpenCV (pip install "
                         "jaxcal[io]) or Pillow; neither is installed") from None

    def read_pil(path: Path):
        try:
            with Image.open(path) as im:
                return np.asarray(im)
        except OSError:
            return None

    def write_pil(path: Path, image: np.ndarray) -> None:
        Image.fromarray(image).save(path, format="PNG")

    return read_pil, write_pil, remap_bilinear, "jaxcal's JAX bilinear gather"


def _output_names(files: list[Path]) -> list[str]:
    """``<name>.png`` per image, unique (:func:`jaxcal.io.batch_folder.output_names`) and never
    one of the fixed products."""
    from jaxcal.io.batch_folder import output_names

    names = output_names(files)
    taken = {n.casefold() for n in names} | {Path(f).stem.casefold() for f in _FIXED}
    out = []
    for n in names:
        if n.casefold() in {Path(f).stem.casefold() for f in _FIXED}:
            k = 2
            while f"{n}_{k}".casefold() in taken:
                k += 1
            n = f"{n}_{k}"
            taken.add(n.casefold())
        out.append(f"{n}.png")
    return out


def _previous_products(folder: Path) -> list[str]:
    """What an earlier ``jaxcal undistort`` wrote into ``folder`` (listed in its
    ``new_camera.json``): replaced as a set by this run."""
    import json

    names = list(_FIXED)
    try:
        data = json.loads((folder / NEW_CAMERA_JSON).read_text(encoding="utf-8"))
        names += [str(n) for n in data.get("undistortion", {}).get("images", {}).values()]
    except (OSError, ValueError, AttributeError):
        pass
    return [n for n in names if n and "/" not in n and "\\" not in n and n not in (".", "..")]


def _new_camera(K: np.ndarray, size: tuple[int, int], info: dict[str, Any]):
    from jaxcal.calib.result import Calibration

    cal = Calibration.from_dict(
        {"model": "pinhole", "model_config": {}, "image_size": list(size),
         "camera_matrix": np.asarray(K).tolist(), "dist_coeffs": [], "status": "unknown"},
        "new camera")
    cal.extras["undistortion"] = info
    return cal


def _remap_all(tmp: Path, jobs, names, size, source, io) -> float:
    """Read, remap and write every image of ``jobs`` (``(files, map_x, map_y)``) into ``tmp``
    under ``names``; returns the seconds spent remapping."""
    read, write, remap, _ = io
    t_remap, k = 0.0, 0
    for files, map_x, map_y in jobs:
        for f in files:
            image = read(f)
            if image is None:
                raise InputError(f"image {f}: cannot be read as an image")
            h, w = image.shape[:2]
            if (w, h) != tuple(size):
                raise InputError(f"image {f}: {w}x{h}, but the calibration {source} is of a "
                                 f"{size[0]}x{size[1]} image")
            t1 = time.perf_counter()
            out = remap(image, map_x, map_y)
            t_remap += time.perf_counter() - t1
            write(tmp / names[k], np.asarray(out))
            k += 1
    return t_remap


def _common_checks(args: argparse.Namespace) -> tuple[int, int] | None:
    if args.out is None:
        raise InputError("--out: give the output folder (jaxcal undistort ... --out DIR)")
    if not (math.isfinite(args.alpha) and 0.0 <= args.alpha <= 1.0):
        raise InputError(f"--alpha: expected a number from 0 to 1, got {args.alpha}")
    if (args.calibration is None) == (args.rig is None):
        raise InputError("give --calibration CAL (one camera) or --rig RIG.json --pair A,B "
                         "(a stereo pair), not both")
    if args.rig is not None and args.pair is None:
        raise InputError("--rig: give the pair to rectify with --pair A,B (camera names)")
    if args.pair is not None and args.rig is None:
        raise InputError("--pair: give the rig with --rig RIG.json")
    return parse_size(args.new_size)


def _image_size(cal, source: str) -> tuple[int, int]:
    size = tuple(int(v) for v in cal.image_size)
    if size[0] <= 0 or size[1] <= 0:
        raise InputError(f"calibration {source}: the file gives no image size (image_width, "
                         "image_height), which the undistortion needs")
    return size


def main_undistort(args: argparse.Namespace) -> int:
    """Run ``undistort`` for parsed ``args``; returns the exit status.

    Raises:
      InputError: bad files or options (the ``jaxcal`` command prints them, exits with 2).
      RunFailed: no output pixel has a preimage (exit 1).
    """
    from jaxcal._config import enable_compilation_cache
    from jaxcal.io import read_calibration, staged_output, write_calibration_json, write_opencv_yaml
    from jaxcal.io.detect import expand_image_paths
    from jaxcal.models.undistort_map import optimal_new_camera_matrix, undistortion_map

    new_size = _common_checks(args)
    enable_compilation_cache()
    if args.rig is not None:
        return _main_rig(args, new_size)
    files = expand_image_paths(args.images)
    cal = read_calibration(args.calibration, camera=args.camera)
    size = _image_size(cal, args.calibration)
    new_size = new_size or size
    io = _image_io(args.remap)
    camera = cal.camera
    t0 = time.perf_counter()
    new_K, roi = optimal_new_camera_matrix(camera, size, args.alpha, new_size,
                                           args.center_principal_point)
    map_x, map_y, valid = undistortion_map(camera, size, new_K=new_K, new_size=new_size)
    t_map = time.perf_counter() - t0
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise RunFailed(f"no pixel of the {new_size[0]}x{new_size[1]} undistorted view has a "
                        "preimage in the image (new camera matrix "
                        f"{np.round(new_K, 3).tolist()}); nothing written to {args.out}")
    names = _output_names(files)
    info = {
        "source_calibration": str(args.calibration),
        "camera": args.camera,
        "source_model": camera.model.name,
        "source_image_size": list(size),
        "alpha": float(args.alpha),
        "center_principal_point": bool(args.center_principal_point),
        "roi": list(roi),
        "valid_fraction": n_valid / valid.size,
        "remap": io[3],
        "images": {str(f): n for f, n in zip(files, names, strict=True)},
    }
    with staged_output(args.out, drop=_previous_products) as tmp:
        t_remap = _remap_all(tmp, [(files, map_x, map_y)], names, size, args.calibration, io)
        io[1](tmp / MASK, valid.astype(np.uint8) * 255)
        new_cal = _new_camera(new_K, new_size, info)
        write_calibration_json(tmp / NEW_CAMERA_JSON, new_cal)
        write_opencv_yaml(tmp / NEW_CAMERA_YAML, new_cal)
    fx, fy, cx, cy = new_K[0, 0], new_K[1, 1], new_K[0, 2], new_K[1, 2]
    say(f"calibration: {args.calibration} ({camera.model.name}, {size[0]}x{size[1]})")
    say(f"new camera: fx {fx:.3f} fy {fy:.3f} cx {cx:.3f} cy {cy:.3f} ({new_size[0]}x"
        f"{new_size[1]}, alpha {args.alpha:g}); valid {100 * n_valid / valid.size:.2f} % of "
        f"the pixels, valid rectangle x {roi[0]} y {roi[1]} w {roi[2]} h {roi[3]}")
    say(f"map built in {t_map:.3f} s; {len(files)} image(s) remapped with {io[3]} in "
        f"{t_remap:.3f} s")
    say(f"wrote {len(files)} image(s), {MASK}, {NEW_CAMERA_JSON}, {NEW_CAMERA_YAML} to {args.out}")
    return EXIT_OK


def _main_rig(args: argparse.Namespace, new_size: tuple[int, int] | None) -> int:
    """``--rig RIG.json --pair A,B``: rectified images of cameras A and B
    (:func:`jaxcal.rig.stereo.rectify_pair`, then one map per camera)."""
    import json

    from jaxcal.cli._options import comma_list
    from jaxcal.cli.calibrate_rig import parse_cameras
    from jaxcal.io import staged_output
    from jaxcal.io.detect import expand_image_paths
    from jaxcal.models.undistort_map import undistortion_map
    from jaxcal.rig import read_rig_json
    from jaxcal.rig.stereo import essential_fundamental, rectify_pair, write_stereo_yaml

    pair = comma_list(args.pair, keep_empty=True)
    if len(pair) != 2 or not all(pair) or pair[0] == pair[1]:
        raise InputError(f"--pair: expected two different camera names A,B, got {args.pair!r}")
    try:
        sources = dict(parse_cameras(args.images))
    except InputError as exc:
        raise InputError(f"IMAGE (with --rig): each item is CAMERA=FILES ({exc})") from None
    unknown = sorted(set(sources) - set(pair))
    if unknown:
        raise InputError(f"IMAGE: cameras {unknown} are not in --pair {args.pair}")
    rig = read_rig_json(args.rig)
    a, b = (rig.index(n) for n in pair)
    cal_a, cal_b = rig.cameras[a], rig.cameras[b]
    size = _image_size(cal_a, args.rig)
    R, T = rig.stereo(a, b)
    rect = rectify_pair(cal_a, cal_b, R, T, alpha=args.alpha, new_image_size=new_size or (0, 0))
    new_size = new_size or size
    io = _image_io(args.remap)
    t0 = time.perf_counter()
    maps = {
        pair[0]: undistortion_map(cal_a.camera, size, new_K=rect.P1, R=rect.R1, new_size=new_size),
        pair[1]: undistortion_map(cal_b.camera, size, new_K=rect.P2, R=rect.R2, new_size=new_size),
    }
    t_map = time.perf_counter() - t0
    for name, (_, _, valid) in maps.items():
        if not valid.any():
            raise RunFailed(f"camera {name}: no pixel of the rectified view has a preimage in "
                            f"the image; nothing written to {args.out}")
    cams = [n for n in pair if n in sources]
    files = {n: expand_image_paths(comma_list(sources[n]) or [sources[n]]) for n in cams}
    all_files = [f for n in cams for f in files[n]]
    names = _output_names(all_files)
    masks = {n: f"valid_mask_{n}.png" for n in pair}
    stereo_name = f"stereo_{pair[0]}_{pair[1]}.yaml"
    info = {
        "rig": str(args.rig), "pair": pair, "alpha": float(args.alpha), "remap": io[3],
        "roi": {pair[0]: rect.roi1 and list(rect.roi1), pair[1]: rect.roi2 and list(rect.roi2)},
        "valid_fraction": {n: float(m[2].mean()) for n, m in maps.items()},
        "images": {str(f): n for f, n in zip(all_files, names, strict=True)},
        "masks": list(masks.values()), "stereo": stereo_name,
    }  # fmt: skip

    def previous(folder: Path) -> list[str]:
        old = []
        try:
            data = json.loads((folder / "rectification.json").read_text(encoding="utf-8"))
            old = [*data.get("images", {}).values(), *data.get("masks", []), data.get("stereo")]
        except (OSError, ValueError, AttributeError, TypeError):
            pass
        return [str(n) for n in old if n and "/" not in str(n)] + ["rectification.json"]

    with staged_output(args.out, drop=previous) as tmp:
        jobs = [(files[n], *maps[n][:2]) for n in cams]
        t_remap = _remap_all(tmp, jobs, names, size, args.rig, io)
        for n in pair:
            io[1](tmp / masks[n], maps[n][2].astype(np.uint8) * 255)
        E, F = essential_fundamental(cal_a.K, cal_b.K, R, T)
        write_stereo_yaml(tmp / stereo_name, cal_a.K, cal_a.dist_coeffs, cal_b.K,
                          cal_b.dist_coeffs, R, T, E, F, rect.R1, rect.R2, rect.P1, rect.P2,
                          rect.Q, size)  # fmt: skip
        (tmp / "rectification.json").write_text(json.dumps(info, indent=2) + "\n",
                                                encoding="utf-8")
    say(f"rig: {args.rig}, pair {pair[0]} (left), {pair[1]} (right), {size[0]}x{size[1]} -> "
        f"{new_size[0]}x{new_size[1]}, alpha {args.alpha:g}; valid "
        + ", ".join(f"{n} {100 * m[2].mean():.2f} %" for n, m in maps.items()))
    say(f"maps built in {t_map:.3f} s; {len(all_files)} image(s) remapped with {io[3]} in "
        f"{t_remap:.3f} s")
    say(f"wrote {len(all_files)} image(s), {', '.join(masks.values())}, {stereo_name}, "
        f"rectification.json to {args.out}")
    return EXIT_OK
