"""Corners files: reading the shared/bundled sets, round trips, and clear errors for bad files."""

import json

import numpy as np
import pytest
from conftest import BUNDLED_DATA, shared_set

from jaxcal import InputError
from jaxcal.io import CornerSet, board_points, read_corners, write_corners

BUNDLED = BUNDLED_DATA / "opencv_left_chessboard" / "corners.json"
BOARD_TOL = 1e-12  # board coordinates: i·s computed two ways (float products)


@pytest.fixture(scope="module")
def bundled() -> CornerSet:
    return read_corners(BUNDLED)


def test_read_matches_the_npz_copy(bundled):
    """The JSON and the independent .npz copy of the same corners agree."""
    npz = np.load(BUNDLED.with_suffix(".npz"))
    assert bundled.names == tuple(str(n) for n in npz["image_names"])
    assert bundled.image_size == tuple(int(v) for v in npz["image_size"])
    assert bundled.pattern_size == tuple(int(v) for v in npz["pattern_size"])
    assert bundled.square_size == pytest.approx(float(npz["square_size"]), rel=1e-7)
    for v in range(bundled.n_views):
        # the npz holds float32 image points: the JSON holds the same values in float64
        np.testing.assert_array_equal(bundled.image_points[v], npz["image_points"][v].astype(float))
        np.testing.assert_allclose(bundled.object_points[v], npz["object_points"][v], atol=1e-8)
    assert bundled.n_points == 13 * 54
    assert bundled.view_extras[0]["subpix_win"] == 11
    assert "description" in bundled.extras


def test_board_points_are_opencv_order(bundled):
    obj = board_points(bundled.pattern_size, bundled.square_size)
    for o in bundled.object_points:
        np.testing.assert_allclose(o, obj, atol=BOARD_TOL, rtol=0)


@pytest.mark.parametrize("name", ["opencv_left_chessboard", "fisheye_gmsl_mono"])
def test_round_trip_keeps_every_field(name, tmp_path):
    path = shared_set(name) / "corners.json"
    cs = read_corners(path)
    out = tmp_path / "corners.json"
    write_corners(out, cs)
    again = read_corners(out)
    assert again.names == cs.names and again.image_size == cs.image_size
    assert again.pattern_size == cs.pattern_size and again.square_size == cs.square_size
    for a, b in zip(cs.image_points, again.image_points, strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(cs.object_points, again.object_points, strict=True):
        np.testing.assert_array_equal(a, b)
    # the written object equals the original one, extra fields included
    original = json.loads(path.read_text())
    written = json.loads(out.read_text())
    assert written == original


def test_board_points_without_z_and_skipped_views(tmp_path):
    data = {
        "image_size": [100, 80],
        "images": [
            {
                "file": "a.png",
                "object_points": [[0, 0], [1, 0], [0, 1], [1, 1]],
                "image_points": [[1, 2], [3, 4], [5, 6], [7, 8.5]],
            }
        ],
        "not_detected": ["b.png", {"file": "c.png", "reason": "unreadable image"}],
    }
    path = tmp_path / "c.json"
    path.write_text(json.dumps(data))
    cs = read_corners(path)
    np.testing.assert_array_equal(cs.object_points[0][:, 2], 0.0)
    assert cs.skipped == (("b.png", "not detected"), ("c.png", "unreadable image"))
    assert cs.pattern_size is None and cs.square_size is None


def _view(n=4, **kw):
    v = {
        "file": "v.png",
        "object_points": [[i, i % 2, 0] for i in range(n)],
        "image_points": [[i, 2 * i] for i in range(n)],
    }
    v.update(kw)
    return v


BAD_FILES = {
    "not json": ("{ not json", "not valid JSON"),
    "truncated": ('{"image_size": [640, 480], "images": [', "not valid JSON"),
    "top is a list": ("[1, 2]", "JSON object"),
    "no images": (json.dumps({"image_size": [640, 480]}), "'images'"),
    "empty images": (json.dumps({"image_size": [640, 480], "images": []}), "non-empty"),
    "no image_size": (json.dumps({"images": [_view()]}), "'image_size'"),
    "bad image_size": (json.dumps({"image_size": [640], "images": [_view()]}), "image_size"),
    "negative size": (json.dumps({"image_size": [640, -1], "images": [_view()]}), "positive"),
    "point count": (
        json.dumps({"image_size": [9, 9], "images": [_view(image_points=[[0, 0]] * 3)]}),
        "4 object points but 3 image points",
    ),
    "wrong width": (
        json.dumps({"image_size": [9, 9], "images": [_view(image_points=[[0, 0, 0]] * 4)]}),
        "shape (N, 2)",
    ),
    "text in points": (
        json.dumps({"image_size": [9, 9], "images": [_view(image_points=[["a", 1]] * 4)]}),
        "not an array of numbers",
    ),
    "nan": (
        '{"image_size": [9, 9], "images": [{"file": "v.png", "object_points": '
        '[[0,0,0],[1,0,0],[0,1,0],[1,1,0]], "image_points": [[0,0],[1,NaN],[2,2],[3,3]]}]}',
        "NaN or inf at point(s) [1]",
    ),
    "missing file name": (
        json.dumps({"image_size": [9, 9], "images": [{"object_points": [], "image_points": []}]}),
        "'file'",
    ),
    "duplicate names": (json.dumps({"image_size": [9, 9], "images": [_view(), _view()]}), "unique"),
    "bad square": (
        json.dumps({"image_size": [9, 9], "square_size": 0, "images": [_view()]}),
        "square_size",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_file_gives_clear_error(case, tmp_path):
    text, expected = BAD_FILES[case]
    path = tmp_path / "bad corners.json"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        read_corners(path)
    msg = str(info.value)
    assert str(path) in msg and expected in msg


def test_missing_and_directory(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_corners(tmp_path / "absent.json")
    with pytest.raises(InputError, match="is a directory"):
        read_corners(tmp_path)
    binary = tmp_path / "b.json"
    binary.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(InputError, match="cannot be read"):
        read_corners(binary)


def test_error_names_the_view(tmp_path):
    data = {"image_size": [9, 9], "images": [_view(file="left07.jpg", image_points=[[0, 0]])]}
    path = tmp_path / "c.json"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=r"images\[0\] \(left07.jpg\)"):
        read_corners(path)
