"""The bad-input catalogue: every command fed broken files, lying data and bad options.

Each case runs ``jaxcal.cli.main`` in-process and asserts the exit status (2 bad input or usage,
1 ran but not trustworthy; ``docs/cli.md``), a one-line message naming the input and what is
wrong, no traceback, and an ``--out`` folder left exactly as it was (a sentinel file in it).
Cases are made by mutating the bundled corner sets (``data/opencv_left_chessboard``, the
Bumblebee2 left camera) and small handmade files. Nothing here compiles a fit except the few
cases marked as needing one: the data are refused before any program is traced.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from conftest import BUNDLED_DATA, SHARED_DATA

from jaxcal import InputError
from jaxcal.calib.problem import screen_views
from jaxcal.io import read_corners

LEFT = BUNDLED_DATA / "opencv_left_chessboard" / "corners.json"
BUMBLEBEE = BUNDLED_DATA / "stereo_bumblebee2_chess" / "corners_left.json"
FISHEYE = SHARED_DATA / "fisheye_gmsl_mono" / "corners.json"
REAL_SETS = [LEFT, BUMBLEBEE, BUNDLED_DATA / "stereo_bumblebee2_chess" / "corners_right.json",
             FISHEYE, SHARED_DATA / "handeye_kuka_1" / "corners.json"]


# ----------------------------------------------------------------------------- homography test


def _views(path):
    cs = read_corners(path)
    return ([np.asarray(o, float) for o in cs.object_points],
            [np.asarray(q, float).copy() for q in cs.image_points], cs.image_size, list(cs.names))


def _cols(o):
    return int(np.sum(o[:, 1] == o[0, 1]))


def _shuffle(o, q, rng):
    return q[rng.permutation(q.shape[0])]


def _swap_rows(o, q, rng):
    c, q = _cols(o), q.copy()
    q[c:2 * c], q[2 * c:3 * c] = q[2 * c:3 * c].copy(), q[c:2 * c].copy()
    return q


def _swap_two_points(o, q, rng):
    q = q.copy()
    q[[3, 4]] = q[[4, 3]]
    return q


def _mirror(o, q, rng):
    q = q.copy()
    q[:, 0] = q[:, 0].max() + q[:, 0].min() - q[:, 0]
    return q


@pytest.mark.parametrize("path", REAL_SETS, ids=lambda p: p.parent.name + "/" + p.name)
def test_no_good_view_of_real_data_is_flagged(path):
    if not path.exists():
        pytest.skip(f"{path} absent (it lives in ../shared/data)")
    sv = screen_views(_views(path))
    assert sv.status is None and sv.dropped_views == ()


@pytest.mark.parametrize("path", [LEFT, BUMBLEBEE, FISHEYE], ids=["opencv", "bumblebee", "fisheye"])
@pytest.mark.parametrize(
    "mutate, reason",
    [(_shuffle, r"do not fit a homography of the board \(median error [\d.e+]+ px; \d+ of \d+ "
                r"grid triangles fold over\): points shuffled or mis-ordered\?"),
     (_swap_rows, "do not fit a homography of the board"),
     (_swap_two_points, "1 of .* grid triangles fold over"),
     (_mirror, r"run the other way round from those of the other \d+ views \(mirrored")],
    ids=["shuffled", "two rows swapped", "two points swapped", "mirrored"])
def test_a_view_that_no_homography_explains_is_flagged(path, mutate, reason):
    if not path.exists():
        pytest.skip(f"{path} absent (it lives in ../shared/data)")
    objs, imgs, size, names = _views(path)
    imgs[2] = mutate(objs[2], imgs[2], np.random.default_rng(7))
    sv = screen_views((objs, imgs, size, names))
    assert [v for v, _ in sv.dropped_views] == [names[2]]
    assert re.search(reason, sv.dropped_views[0][1])
    with pytest.raises(InputError, match=re.escape(names[2]) + ": its points"):
        sv.raise_if_bad("raise")


def test_a_board_without_a_grid_falls_back_on_the_homography_error():
    objs, imgs, size, names = _views(LEFT)
    rng = np.random.default_rng(3)
    keep = rng.permutation(objs[0].shape[0])[:30]  # a sparse subset: no complete grid cell
    rot = np.array([[math.cos(0.3), -math.sin(0.3), 0], [math.sin(0.3), math.cos(0.3), 0],
                    [0, 0, 1]])
    objs = [o[keep] @ rot.T for o in objs]  # a board not aligned with its axes: no lattice
    imgs = [q[keep] for q in imgs]
    assert screen_views((objs, imgs, size, names)).dropped_views == ()
    imgs[1] = imgs[1][rng.permutation(30)]
    (view, why), = screen_views((objs, imgs, size, names)).dropped_views
    assert view == names[1] and "do not fit a homography" in why and "fold" not in why


def test_a_mirrored_set_is_consistent():
    objs, imgs, size, names = _views(LEFT)
    imgs = [_mirror(o, q, None) for o, q in zip(objs, imgs, strict=True)]
    assert screen_views((objs, imgs, size, names)).dropped_views == ()
