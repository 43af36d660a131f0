"""Corner detection (OpenCV) reproduces the bundled corners; failures are named and skipped."""

import shutil
import sys

import numpy as np
import pytest
from conftest import BUNDLED_DATA

from jaxcal import InputError
from jaxcal.io import detect_corners, expand_image_paths, read_corners
from jaxcal.io.detect import subpix_window

cv2 = pytest.importorskip("cv2")
pytestmark = pytest.mark.opencv

SET = BUNDLED_DATA / "opencv_left_chessboard"
DETECT_TOL_PX = 1e-3  # same recipe, same OpenCV version: the corners agree to float32 rounding


@pytest.fixture(scope="module")
def reference():
    return read_corners(SET / "corners.json")


def test_detection_reproduces_the_corners_file(reference):
    cs = detect_corners(SET / "images", reference.pattern_size, reference.square_size)
    assert cs.skipped == ()
    assert cs.names == reference.names
    assert cs.image_size == reference.image_size
    err = max(
        np.abs(a - b).max() for a, b in zip(cs.image_points, reference.image_points, strict=True)
    )
    assert err <= DETECT_TOL_PX
    for a, b in zip(cs.object_points, reference.object_points, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12, rtol=0)
    # the per-image sub-pixel window and board-direction flag are those recorded in the file
    assert [e["subpix_win"] for e in cs.view_extras] == [
        e["subpix_win"] for e in reference.view_extras
    ]
    assert [e["row0_points_towards_minus_x"] for e in cs.view_extras] == [
        e["row0_points_towards_minus_x"] for e in reference.view_extras
    ]


def test_failures_are_named_and_skipped(tmp_path, reference):
    for name in ("left01.jpg", "left02.jpg", "left03.jpg"):
        shutil.copy(SET / "images" / name, tmp_path / name)
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((480, 640), 128, np.uint8))
    cv2.imwrite(str(tmp_path / "small.png"), np.full((240, 320), 128, np.uint8))
    cs = detect_corners(tmp_path, reference.pattern_size, reference.square_size)
    assert cs.names == ("left01.jpg", "left02.jpg", "left03.jpg")
    reasons = dict(cs.skipped)
    assert set(reasons) == {"broken.png", "blank.png", "small.png"}
    assert reasons["broken.png"] == "unreadable image"
    assert "not found" in reasons["blank.png"]
    assert "differs" in reasons["small.png"]
    for name, q in zip(cs.names, cs.image_points, strict=True):
        ref = reference.image_points[reference.names.index(name)]
        assert np.abs(q - ref).max() <= DETECT_TOL_PX


def test_glob_and_explicit_files(reference):
    files = expand_image_paths(
        [str(SET / "images" / "left0[1-3].jpg"), SET / "images" / "left14.jpg"]
    )
    assert [f.name for f in files] == ["left01.jpg", "left02.jpg", "left03.jpg", "left14.jpg"]
    with pytest.raises(InputError, match="matches no file"):
        expand_image_paths(str(SET / "images" / "*.tiff"))
    with pytest.raises(InputError, match="no such file or folder"):
        expand_image_paths(SET / "nothing_here")


def test_no_board_anywhere_is_an_error(tmp_path):
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((48, 64), 0, np.uint8))
    with pytest.raises(InputError, match="found in none of the 1 images"):
        detect_corners(tmp_path, (9, 6), 1.0)
    with pytest.raises(InputError, match="pattern_size"):
        detect_corners(tmp_path, (1, 6), 1.0)
    with pytest.raises(InputError, match="square_size"):
        detect_corners(tmp_path, (9, 6), -2.0)


def test_subpix_window_rule():
    # a 3x2 grid with 10 px columns and 30 px rows: min spacing 10 → round(4.0) = 4
    q = np.array([[0, 0], [10, 0], [20, 0], [0, 30], [10, 30], [20, 30]], float)
    assert subpix_window(q, (3, 2)) == 4
    assert subpix_window(q * 0.1, (3, 2)) == 3  # clipped below
    assert subpix_window(q * 10, (3, 2)) == 11  # clipped above


def test_missing_opencv_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "cv2", None)  # makes `import cv2` raise ImportError
    with pytest.raises(InputError, match=r"pip install jaxcal\[io\]"):
        detect_corners(tmp_path, (9, 6), 1.0)
