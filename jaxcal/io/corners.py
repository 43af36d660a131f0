"""Corners files: the JSON schema of the data sets' ``corners.json`` (read, validate, write).

The schema (``docs/file_formats.md``)::

    {
      "image_size": [W, H],                 pixels
      "pattern_size": [cols, rows],         inner corners (optional)
      "square_size": 0.025,                 board unit (optional)
      "images": [
        {"file": "left01.jpg",
         "object_points": [[x, y, 0], ...], board frame, board unit, z = 0
         "image_points": [[u, v], ...],     pixels, OpenCV's pixel-centre convention
         ...any other per-image fields (kept)},
        ...
      ],
      "not_detected": [{"file": ..., "reason": ...}, ...]   (optional)
      ...any other top-level fields (kept)
    }

Point ``i`` of ``object_points`` matches point ``i`` of ``image_points``. Files are parsed with
``json`` only; a file that is unreadable or does not follow the schema raises
:class:`jaxcal.InputError` naming the file and what is wrong.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal._errors import InputError
from jaxcal.io._json import dumps, read_json_file, to_json_value

_KNOWN_TOP = ("image_size", "pattern_size", "square_size", "images", "not_detected")
_KNOWN_VIEW = ("file", "object_points", "image_points")


@dataclasses.dataclass(frozen=True)
class CornerSet:
    """Corners of a planar target in V views.

    Attributes:
      image_size: (width, height) in pixels.
      names: V view names (image file names, as in the file).
      object_points: V arrays (N_i, 3), board frame (z = 0), board unit.
      image_points: V arrays (N_i, 2), pixels (OpenCV's pixel-centre convention).
      pattern_size: (cols, rows) of inner corners, or None.
      square_size: board square side in the board unit, or None.
      skipped: (name, reason) of images that were not used (detection failed, unreadable).
      view_extras: V dicts of the other per-image fields (e.g. ``subpix_win``), kept on write.
      extras: the other top-level fields (e.g. ``description``), kept on write.
    """

    image_size: tuple[int, int]
    names: tuple[str, ...]
    object_points: tuple[np.ndarray, ...]
    image_points: tuple[np.ndarray, ...]
    pattern_size: tuple[int, int] | None = None
    square_size: float | None = None
    skipped: tuple[tuple[str, str], ...] = ()
    view_extras: tuple[dict[str, Any], ...] | None = None
    extras: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.names)
        if len(self.object_points) != n or len(self.image_points) != n:
            raise InputError(
                f"CornerSet: {n} names, {len(self.object_points)} object point arrays and "
                f"{len(self.image_points)} image point arrays; expected the same number"
            )
        if self.view_extras is not None and len(self.view_extras) != n:
            raise InputError(
                f"CornerSet: view_extras has {len(self.view_extras)} entries, expected {n}"
            )

    @property
    def n_views(self) -> int:
        return len(self.names)

    @property
    def n_points(self) -> int:
        return int(sum(q.shape[0] for q in self.image_points))


def _fail(path: str | os.PathLike, what: str) -> InputError:
    return InputError(f"corners file {os.fspath(path)}: {what}")


def _is_positive(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and v > 0


def _positive_pair(path, key: str, value) -> tuple[int, int]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise _fail(path, f"{key!r} must be a list of 2 numbers, got {value!r}")
    for v in value:
        if not _is_positive(v):
            raise _fail(path, f"{key!r} must hold 2 positive numbers, got {value!r}")
        if float(v) != int(v):
            raise _fail(path, f"{key!r} must hold 2 positive integers, got {value!r}")
    return int(value[0]), int(value[1])


def _has_bool(value) -> bool:
    """Whether a JSON array of points (a list of lists) holds ``true``/``false``, which NumPy
    would read as 1 and 0 (the types of all entries collected in one C-level pass)."""
    if not isinstance(value, list):
        return isinstance(value, bool)
    try:
        return bool in set(map(type, itertools.chain.from_iterable(value)))
    except TypeError:  # not a list of lists
        return any(_has_bool(v) for v in value)


def _points(path, label: str, key: str, value, width: int) -> np.ndarray:
    if _has_bool(value):
        raise _fail(path, f"{label}: {key!r} holds true/false, not numbers")
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(path, f"{label}: {key!r} is not an array of numbers") from None
    if a.ndim == 2 and width == 3 and a.shape[1] == 2:  # board points given without z
        a = np.concatenate([a, np.zeros((a.shape[0], 1))], axis=1)
    if a.ndim != 2 or a.shape[1] != width or a.shape[0] == 0:
        raise _fail(
            path, f"{label}: {key!r} must have shape (N, {width}) with N > 0, got {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        bad = np.where(~np.all(np.isfinite(a), axis=1))[0]
        raise _fail(path, f"{label}: {key!r} has NaN or inf at point(s) {bad[:10].tolist()}")
    return a


def _skipped_entry(path, entry) -> tuple[str, str]:
    if isinstance(entry, str):
        return entry, "not detected"
    if isinstance(entry, dict) and isinstance(entry.get("file"), str):
        return entry["file"], str(entry.get("reason", "not detected"))
    raise _fail(
        path, f"'not_detected' entries must be file names or {{file, reason}}, got {entry!r}"
    )


def _view(path, i: int, view) -> tuple[str, np.ndarray, np.ndarray, dict]:
    """One entry of ``images``: (file name, (N, 3) board points, (N, 2) corners, other keys)."""
    label = f"images[{i}]"
    if not isinstance(view, dict):
        raise _fail(path, f"{label} must be an object, got {type(view).__name__}")
    for key in _KNOWN_VIEW:
        if key not in view:
            raise _fail(path, f"{label}: missing the field {key!r}")
    if not isinstance(view["file"], str) or not view["file"]:
        raise _fail(path, f"{label}: 'file' must be a non-empty string, got {view['file']!r}")
    label = f"images[{i}] ({view['file']})"
    o = _points(path, label, "object_points", view["object_points"], 3)
    q = _points(path, label, "image_points", view["image_points"], 2)
    if o.shape[0] != q.shape[0]:
        raise _fail(path, f"{label}: {o.shape[0]} object points but {q.shape[0]} image points")
    return view["file"], o, q, {k: v for k, v in view.items() if k not in _KNOWN_VIEW}


def corner_set_from_dict(data: Any, path: str | os.PathLike = "<dict>") -> CornerSet:
    """Validate the parsed JSON of a corners file (``path`` is used in messages only)."""
    if not isinstance(data, dict):
        raise _fail(path, f"expected a JSON object at the top level, got {type(data).__name__}")
    for key in ("image_size", "images"):
        if key not in data:
            raise _fail(path, f"missing the field {key!r}")
    image_size = _positive_pair(path, "image_size", data["image_size"])
    pattern_size, square_size = data.get("pattern_size"), data.get("square_size")
    if pattern_size is not None:
        pattern_size = _positive_pair(path, "pattern_size", pattern_size)
    if square_size is not None:
        if not _is_positive(square_size):
            raise _fail(path, f"'square_size' must be a positive number, got {square_size!r}")
        square_size = float(square_size)
    images = data["images"]
    if not isinstance(images, list) or not images:
        raise _fail(path, "'images' must be a non-empty list")
    names, objs, imgs, extras = zip(*(_view(path, i, v) for i, v in enumerate(images)), strict=True)
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise _fail(path, f"image names must be unique, repeated: {dup}")
    skipped_raw = data.get("not_detected") or []
    if not isinstance(skipped_raw, list):
        raise _fail(path, f"'not_detected' must be a list, got {type(skipped_raw).__name__}")
    return CornerSet(
        image_size=image_size,
        names=names,
        object_points=objs,
        image_points=imgs,
        pattern_size=pattern_size,
        square_size=square_size,
        skipped=tuple(_skipped_entry(path, e) for e in skipped_raw),
        view_extras=extras,
        extras={k: v for k, v in data.items() if k not in _KNOWN_TOP},
    )


def read_corners(path: str | os.PathLike) -> CornerSet:
    """Read and validate a corners JSON file.

    Raises:
      InputError: the file is missing or unreadable, is not JSON, or does not follow the schema;
        the message names the file and, where it applies, the image.
    """
    p = Path(path)
    return corner_set_from_dict(read_json_file(p, f"corners file {p}"), p)


def corner_set_to_dict(corner_set: CornerSet) -> dict[str, Any]:
    """The JSON object of a corners file (inverse of :func:`corner_set_from_dict`)."""
    cs = corner_set
    out: dict[str, Any] = dict(cs.extras)
    if cs.pattern_size is not None:
        out["pattern_size"] = [int(v) for v in cs.pattern_size]
    if cs.square_size is not None:
        out["square_size"] = float(cs.square_size)
    out["image_size"] = [int(cs.image_size[0]), int(cs.image_size[1])]
    extras = cs.view_extras or tuple({} for _ in cs.names)
    out["images"] = [
        {
            "file": name,
            "object_points": np.asarray(o, dtype=np.float64).tolist(),
            "image_points": np.asarray(q, dtype=np.float64).tolist(),
            **extra,
        }
        for name, o, q, extra in zip(
            cs.names, cs.object_points, cs.image_points, extras, strict=True
        )
    ]
    out["not_detected"] = [{"file": n, "reason": r} for n, r in cs.skipped]
    return out


def write_corners(path: str | os.PathLike, corner_set: CornerSet) -> None:
    """Write ``corner_set`` as a corners JSON file (floats written exactly, by ``repr``)."""
    text = dumps(to_json_value(corner_set_to_dict(corner_set)))
    Path(path).write_text(text + "\n", encoding="utf-8")


def board_points(pattern_size: Sequence[int], square_size: float) -> np.ndarray:
    """Inner corners of a ``cols × rows`` chessboard in OpenCV's order, (cols·rows, 3).

    Row-major over the grid with the x index fastest: point ``i`` is
    ``((i % cols)·s, (i // cols)·s, 0)``, the order of ``cv2.findChessboardCorners``.
    """
    cols, rows = (int(v) for v in pattern_size)
    j, i = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    return np.stack([i.ravel() * square_size, j.ravel() * square_size, np.zeros(cols * rows)], 1)
