"""Frame keys of a rig's views, the board checks across cameras, the chessboard's canonical order.

A *frame* is one placement of the board; the cameras of a rig that saw it each hold one view of
it. Views are matched into frames by a **frame key** (``docs/rig.md``, "Command line"):

- an explicit ``frame`` field of the view in the corners file (an integer, or a string; a
  string of digits is read as an integer, so ``"0042"`` and ``42`` are the same key), else
- the last run of digits in the image file's stem, as an integer: ``left01.jpg`` → ``"1"``,
  ``cam3_frame_0042.png`` → ``"42"``.

:func:`keyed` renames a camera's views to their frame keys (what
:func:`jaxcal.rig.calibrate_rig` matches frames by).

**180° ambiguity.** The inner corners of a chessboard of ``cols × rows`` inner corners have
``(cols + 1) × (rows + 1)`` squares; turning the board by 180° in its plane maps the square
``(i, j)`` to ``(cols − i, rows − j)``, whose colour ``(cols + rows − i − j) mod 2`` equals
that of ``(i, j)`` exactly when ``cols + rows`` is even. Such a board (both counts even, like
the 6x4 Bumblebee2 board, or both odd) looks the same turned by 180°, so a detector can list
its corners from either end: corner ``i`` of one camera's list and of another's may be
different physical corners. A square board with an even count also looks the same turned by
90°. :func:`canonical_order` puts every detection of such a board in one order fixed by the
image alone (corner 0 nearest the image's top-left, by ``u + v``); cameras that view the board
with similar roll (every usual rig) then agree. Boards with ``cols + rows`` odd are left as
detected: their colours tell the ends apart.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping, Sequence
from pathlib import PurePath
from typing import Any

import numpy as np

from jaxcal._errors import InputError
from jaxcal.io.corners import CornerSet, board_points

FRAME_FIELD = "frame"
SOURCE_FIELD = "source_file"  # the view's image file, kept in view_extras by keyed()
REORDERED_FIELD = "reordered_180"  # set in view_extras by canonical() where the order changed
_DIGITS = re.compile(r"\d+")


def frame_key(file_name: str, extras: Mapping[str, Any] | None = None) -> str:
    """The frame key of one view: its ``frame`` field, else the last digits of its file stem.

    Args:
      file_name: the view's image file name (a path is reduced to its last part).
      extras: the view's other fields in the corners file (``CornerSet.view_extras[i]``).

    Returns:
      The key as a string: an integer without leading zeros (``"42"``), or a non-numeric
      ``frame`` string as given (stripped).

    Raises:
      InputError: a ``frame`` field that is neither an integer nor a non-empty string, or a
        file name without digits and no ``frame`` field.
    """
    if extras and FRAME_FIELD in extras:
        value = extras[FRAME_FIELD]
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            raise InputError(
                f"{file_name}: the {FRAME_FIELD!r} field must be an integer or a string, got "
                f"{value!r}"
            )
        text = str(value).strip()
        if not text:
            raise InputError(f"{file_name}: the {FRAME_FIELD!r} field is empty")
        return str(int(text)) if text.isdigit() else text
    stem = PurePath(str(file_name)).stem
    runs = _DIGITS.findall(stem)
    if not runs:
        raise InputError(
            f"{file_name}: no frame key (its file name has no digits); name the images with the "
            f"frame number (left01.jpg, right01.jpg) or give each view a {FRAME_FIELD!r} field "
            "in the corners file"
        )
    return str(int(runs[-1]))


def keyed(corner_set: CornerSet, camera_name: str) -> CornerSet:
    """``corner_set`` with its views named by their frame keys (:func:`frame_key`).

    Each view's file name is kept in its ``view_extras`` as ``source_file``.

    Raises:
      InputError: ``camera <name>: ...``: a view without a key, or two views with the same key
        (both files named).
    """
    extras = corner_set.view_extras or tuple({} for _ in corner_set.names)
    keys, seen = [], {}
    for name, extra in zip(corner_set.names, extras, strict=True):
        try:
            key = frame_key(name, extra)
        except InputError as exc:
            raise InputError(f"camera {camera_name}: {exc}") from None
        if key in seen:
            raise InputError(
                f"camera {camera_name}: {seen[key]} and {name} have the same frame key {key!r}; "
                f"each frame must appear once per camera (give the views distinct "
                f"{FRAME_FIELD!r} fields)"
            )
        seen[key] = name
        keys.append(key)
    new_extras = tuple(
        {**extra, SOURCE_FIELD: extra.get(SOURCE_FIELD, name)}
        for name, extra in zip(corner_set.names, extras, strict=True)
    )
    return dataclasses.replace(corner_set, names=tuple(keys), view_extras=new_extras)


def _board(cs: CornerSet) -> str:
    if cs.pattern_size is None:
        return "of unknown size"
    cols, rows = cs.pattern_size
    square = "" if cs.square_size is None else f" (squares {cs.square_size:g})"
    return f"{cols}x{rows}{square}"


def check_cameras(corner_sets: Sequence[CornerSet], names: Sequence[str]) -> None:
    """Check that every camera detected the board at least once and that all use one board.

    Boards are compared by ``pattern_size`` and ``square_size`` where the corner sets give them
    (relative tolerance 1e-9 on the square).

    Raises:
      InputError: ``camera X: no board detected in any image``, or
        ``camera right: board 7x5 but camera left: 6x4``.
    """
    for cs, name in zip(corner_sets, names, strict=True):
        if cs.n_views == 0:
            why = f" ({len(cs.skipped)} images not detected)" if cs.skipped else ""
            raise InputError(f"camera {name}: no board detected in any image{why}")
    ref = next((c for c, cs in enumerate(corner_sets) if cs.pattern_size is not None), None)
    if ref is None:
        return
    a = corner_sets[ref]
    for cs, name in zip(corner_sets, names, strict=True):
        same_pattern = cs.pattern_size is None or tuple(cs.pattern_size) == tuple(a.pattern_size)
        same_square = (cs.square_size is None or a.square_size is None
                       or abs(cs.square_size - a.square_size) <= 1e-9 * abs(a.square_size))
        if not (same_pattern and same_square):
            raise InputError(
                f"camera {name}: board {_board(cs)} but camera {names[ref]}: {_board(a)}; "
                "the cameras of a rig must see the same board"
            )


def symmetries(pattern_size: Sequence[int]) -> list[np.ndarray]:
    """The orderings of a ``cols × rows`` chessboard's corners that look like the board itself.

    Returns:
      Index arrays ``p`` (``cols·rows`` each, identity first): ``image_points[p]`` is the list a
      detector gives when it starts from another end of the board. The 180° turn when
      ``cols + rows`` is even; the 90° and 270° turns too for a square board with an even count.
    """
    cols, rows = (int(v) for v in pattern_size)
    y, x = np.divmod(np.arange(cols * rows), cols)  # OpenCV's row-major order, x fastest
    out = [np.arange(cols * rows)]
    if (cols + rows) % 2 == 0:
        out.append((rows - 1 - y) * cols + (cols - 1 - x))
    if cols == rows and cols % 2 == 0:
        out.append(x * cols + (cols - 1 - y))
        out.append((cols - 1 - x) * cols + y)
    return out


def canonical_order(image_points: Any, pattern_size: Sequence[int]) -> np.ndarray:
    """The corners of one detection in the canonical order of a symmetric chessboard.

    Among the orderings of :func:`symmetries` (for a 6x4 board: as detected, or reversed), the
    one whose corner 0 is nearest the image's top-left, distance measured as ``u + v`` (pixels;
    ties go to the detected order). This is the rule of the bundled Bumblebee2 corners
    (``data/stereo_bumblebee2_chess/README.md``, field ``reordered_180``): applied to them it
    changes nothing. (The Euclidean distance to the corner would reverse 7 of those 22 views.)

    Args:
      image_points: (cols·rows, 2) pixels in a detector's row-major order.
      pattern_size: (cols, rows) inner corners.

    Returns:
      (cols·rows, 2) float64, a new array; the board points stay those of :func:`board_points`.

    Raises:
      InputError: a point count other than ``cols·rows``.
    """
    q = np.asarray(image_points, dtype=np.float64)
    cols, rows = (int(v) for v in pattern_size)
    if q.ndim != 2 or q.shape != (cols * rows, 2):
        raise InputError(
            f"canonical_order: expected ({cols * rows}, 2) image points for a {cols}x{rows} "
            f"board, got {q.shape}"
        )
    orders = symmetries((cols, rows))
    start = [q[p[0]].sum() for p in orders]
    return q[orders[int(np.argmin(start))]].copy()


def canonical(corner_set: CornerSet) -> CornerSet:
    """``corner_set`` with every full-board view of a symmetric chessboard in canonical order.

    A view is reordered only when the set gives ``pattern_size`` and ``square_size``, the
    board is symmetric (:func:`symmetries`), and its board points are the full grid in
    OpenCV's order (:func:`jaxcal.io.board_points`); the others are kept as they are. Each
    reordered view's ``reordered_180`` field in ``view_extras`` says whether its list now differs
    from the detector's (it is flipped where the order changed, false where it was absent).
    """
    cs = corner_set
    if cs.pattern_size is None or cs.square_size is None or len(symmetries(cs.pattern_size)) < 2:
        return cs
    grid = board_points(cs.pattern_size, cs.square_size)
    extras = list(cs.view_extras or tuple({} for _ in cs.names))
    points = list(cs.image_points)
    for v, (o, q) in enumerate(zip(cs.object_points, cs.image_points, strict=True)):
        o = np.asarray(o, dtype=np.float64)
        if o.shape != grid.shape or not np.allclose(o, grid, rtol=0, atol=1e-9 * cs.square_size):
            continue
        c = canonical_order(q, cs.pattern_size)
        prior = bool(extras[v].get(REORDERED_FIELD, False))
        if not np.array_equal(c, np.asarray(q, dtype=np.float64)):
            points[v] = c
            extras[v] = {**extras[v], REORDERED_FIELD: not prior}
        else:
            extras[v] = {**extras[v], REORDERED_FIELD: prior}
    return dataclasses.replace(cs, image_points=tuple(points), view_extras=tuple(extras))


def check_shared_frames(corner_sets: Sequence[CornerSet], names: Sequence[str]) -> None:
    """Check that every camera of a rig of several shares a frame key with another camera.

    (Cameras linked only among themselves, not to the first, are named by
    :func:`jaxcal.calib.problem.build_problem`.)

    Raises:
      InputError: ``camera X: none of its frame keys (...) is shared with another camera``.
    """
    if len(corner_sets) < 2:
        return
    keys = [set(cs.names) for cs in corner_sets]

    def shown(k: set[str]) -> str:
        first = sorted(k, key=lambda s: (len(s), s))
        return ", ".join(first[:6]) + (", ..." if len(first) > 6 else "")

    for c, (k, name) in enumerate(zip(keys, names, strict=True)):
        others = [(n, o) for d, (n, o) in enumerate(zip(names, keys, strict=True)) if d != c]
        if not k & set().union(*(o for _, o in others)):
            theirs = "; ".join(f"{n}: {shown(o)}" for n, o in others[:3])
            raise InputError(
                f"camera {name}: none of its frame keys ({shown(k)}) is shared with another "
                f"camera ({theirs}); views are matched by the last digits of their file names "
                f"or by a {FRAME_FIELD!r} field in the corners file (docs/rig.md)"
            )
