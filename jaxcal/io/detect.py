"""Chessboard corner detection with OpenCV (optional extra ``jaxcal[io]``).

The recipe is that of OpenCV's references in the real data sets (``docs/file_formats.md``):
``cv2.findChessboardCorners(gray, (cols, rows), CALIB_CB_ADAPTIVE_THRESH |
CALIB_CB_NORMALIZE_IMAGE)``, then ``cv2.cornerSubPix`` with window ``(w, w)``,
``w = clip(round(0.4 · min corner spacing in px), 3, 11)``, zero zone ``(-1, -1)`` and criteria
``EPS + MAX_ITER, 100, 1e-4``. The corner order is OpenCV's (row-major, x fastest); the
180° ambiguity of the board frame is not resolved.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxcal._errors import InputError
from jaxcal.io.corners import CornerSet, board_points

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")
SUBPIX_MIN, SUBPIX_MAX, SUBPIX_SCALE = 3, 11, 0.4
SUBPIX_MAX_ITER, SUBPIX_EPS = 100, 1e-4


def import_cv2(required: bool = True):
    """``cv2``; if it is not installed, None or (``required``) an :class:`InputError` telling how
    to install it."""
    try:
        import cv2
    except ImportError as exc:
        if not required:
            return None
        raise InputError(
            "corner detection and OpenCV files need OpenCV, which is not installed "
            f"({exc}); install it with: pip install jaxcal[io]"
        ) from None
    return cv2


def expand_image_paths(paths: str | os.PathLike | Sequence[str | os.PathLike]) -> list[Path]:
    """Image files named by ``paths``: files, folders (their images, sorted) and glob patterns.

    Raises:
      InputError: a path that does not exist, a pattern or folder with no image, or no image.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out: list[Path] = []
    for item in paths:
        p = Path(item)
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_EXTENSIONS)
            if not found:
                raise InputError(
                    f"images: folder {p} holds no image ({', '.join(IMAGE_EXTENSIONS)})"
                )
            out.extend(found)
        elif p.is_file():
            out.append(p)
        elif glob.has_magic(str(item)):
            found = sorted(Path(f) for f in glob.glob(str(item)) if Path(f).is_file())
            if not found:
                raise InputError(f"images: the pattern {str(item)!r} matches no file")
            out.extend(found)
        else:
            raise InputError(f"images: no such file or folder: {p}")
    if not out:
        raise InputError("images: no image given")
    return out


def subpix_window(corners: np.ndarray, pattern_size: tuple[int, int]) -> int:
    """``clip(round(0.4 · d), 3, 11)``, ``d`` the smallest distance between grid neighbours (px).

    Args:
      corners: (cols·rows, 2) corners in OpenCV's order.
    """
    cols, rows = pattern_size
    g = corners.reshape(rows, cols, 2)
    d_row = np.linalg.norm(np.diff(g, axis=1), axis=-1)
    d_col = np.linalg.norm(np.diff(g, axis=0), axis=-1)
    d = min(d_row.min() if d_row.size else np.inf, d_col.min() if d_col.size else np.inf)
    return int(np.clip(round(SUBPIX_SCALE * float(d)), SUBPIX_MIN, SUBPIX_MAX))


def detect_corners(
    paths: str | os.PathLike | Sequence[str | os.PathLike],
    pattern_size: tuple[int, int],
    square_size: float = 1.0,
) -> CornerSet:
    """Detect chessboard corners in images (OpenCV) and return them as a :class:`CornerSet`.

    Args:
      paths: image files, folders of images, or glob patterns (see :func:`expand_image_paths`).
      pattern_size: ``(cols, rows)`` of inner corners (OpenCV's ``patternSize``).
      square_size: side of a square in the board unit (object points are in that unit).

    Returns:
      The detected views (names are the file names), with ``skipped`` listing by name every
      image that was unreadable, had a size other than the majority's of the readable images
      (with both sizes), or where the board was not found; ``view_extras`` records each
      view's ``subpix_win`` and ``row0_points_towards_minus_x``.

    Raises:
      InputError: OpenCV missing, bad ``pattern_size``/``square_size``, no image, or the
        board found in no image.
    """
    try:
        cols, rows = (int(v) for v in pattern_size)
    except (TypeError, ValueError):
        raise InputError(f"pattern_size: expected (cols, rows), got {pattern_size!r}") from None
    if cols < 2 or rows < 2:
        raise InputError(f"pattern_size: expected at least 2x2 inner corners, got {cols}x{rows}")
    if not (np.isfinite(square_size) and square_size > 0):
        raise InputError(f"square_size: expected a positive number, got {square_size!r}")
    cv2 = import_cv2()
    files = expand_image_paths(paths)
    names = [f.name for f in files]
    if len(set(names)) != len(names):
        # Views are named by file name; fall back to the given paths when those clash.
        names = [str(f) for f in files]
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, SUBPIX_MAX_ITER, SUBPIX_EPS)
    obj = board_points((cols, rows), float(square_size))
    found_in: list[tuple[str, tuple[int, int], np.ndarray | None, dict]] = []
    skipped: list[tuple[str, str]] = []
    for name, f in zip(names, files, strict=True):
        gray = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            skipped.append((name, "unreadable image"))
            continue
        h, w = gray.shape[:2]
        found, corners = cv2.findChessboardCorners(gray, (cols, rows), flags=flags)
        if not found or corners is None or corners.shape[0] != cols * rows:
            found_in.append((name, (w, h), None, {}))
            continue
        win = subpix_window(corners.reshape(-1, 2).astype(np.float64), (cols, rows))
        corners = cv2.cornerSubPix(gray, corners, (win, win), (-1, -1), criteria)
        q = corners.reshape(-1, 2).astype(np.float64)
        flipped = bool(q[cols - 1, 0] < q[0, 0])
        extra = {"subpix_win": win, "row0_points_towards_minus_x": flipped}
        found_in.append((name, (w, h), q, extra))
    if not found_in:
        raise InputError(f"images: none of the {len(files)} images could be read")
    # the image size is the majority's (a thumbnail sorting first must not make every other
    # image "the wrong size"); ties go to the first image's size
    sizes = [s for _, s, _, _ in found_in]
    size = max(dict.fromkeys(sizes), key=sizes.count)
    n_size = sizes.count(size)
    kept_names, kept_q, extras = [], [], []
    for name, wh, q, extra in found_in:
        if wh != size:
            skipped.append((name, f"image size {wh[0]}x{wh[1]} differs from {size[0]}x{size[1]}, "
                                  f"the size of {n_size} of the {len(sizes)} images"))
        elif q is None:
            skipped.append((name, f"{cols}x{rows} chessboard not found"))
        else:
            kept_names.append(name)
            kept_q.append(q)
            extras.append(extra)
    order = {n: k for k, n in enumerate(names)}
    skipped.sort(key=lambda item: order.get(item[0], len(names)))
    if not kept_names:
        raise InputError(
            f"images: the {cols}x{rows} chessboard was found in none of the {len(files)} images"
        )
    return CornerSet(
        image_size=size,
        names=tuple(kept_names),
        object_points=tuple(obj.copy() for _ in kept_names),
        image_points=tuple(kept_q),
        pattern_size=(cols, rows),
        square_size=float(square_size),
        skipped=tuple(skipped),
        view_extras=tuple(extras),
        extras={"description": _DESCRIPTION},
    )


_DESCRIPTION = (
    "Chessboard corners detected by jaxcal: findChessboardCorners(ADAPTIVE_THRESH|NORMALIZE_IMAGE)"
    " + cornerSubPix(win=clip(round(0.4*min corner spacing px),3,11), zeroZone=(-1,-1), "
    "EPS+MAX_ITER 100 1e-4). image_points in pixels (OpenCV pixel-centre convention); "
    "object_points in the board frame (z=0) in the unit of square_size; OpenCV's corner order "
    "(row-major, x index fastest, pattern_size = [cols, rows])."
)
