"""The bad-input catalogue: every command fed broken files, lying data and bad options.

Each case runs ``jaxcal.cli.main`` in-process and asserts the exit status (2 bad input or usage,
1 ran but not trustworthy; ``docs/cli.md``), a one-line message naming the input and what is
wrong, no traceback, and an ``--out`` folder left exactly as it was (a sentinel file in it).
Cases are made by mutating the bundled corner sets (``data/opencv_left_chessboard``, the
Bumblebee2 left camera) and small handmade files. Nothing here compiles a fit except the few
cases marked as needing one: the data are refused before any program is traced.
"""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from conftest import BUNDLED_DATA, SHARED_DATA
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxcal import InputError, cli
from jaxcal.calib.problem import screen_views
from jaxcal.cli import calibrate as calibrate_cli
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


# ----------------------------------------------------------------------------- the harness

SENTINEL = "sentinel.txt"
STAGING = re.compile(r"^\..+\.(new|old|tmp)-")


@pytest.fixture
def out(tmp_path):
    """An existing ``--out`` folder holding one sentinel file, which no failed run may touch."""
    d = tmp_path / "out"
    d.mkdir()
    (d / SENTINEL).write_text("keep me")
    return d


def _untouched(out):
    assert sorted(p.name for p in out.iterdir()) == [SENTINEL]
    assert (out / SENTINEL).read_text() == "keep me"
    assert not [p.name for p in out.parent.iterdir() if STAGING.match(p.name)]


def _run(capsys, argv):
    """``jaxcal ARGV`` in-process: (status, the last line of stderr), with no traceback."""
    try:
        code = cli.main([str(a) for a in argv])
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    printed, err = capsys.readouterr()
    assert "Traceback" not in printed + err
    lines = err.strip().splitlines()
    return code, (lines[-1] if lines else "")


def _fails(capsys, argv, out, status, *patterns):
    code, line = _run(capsys, argv)
    assert code == status, line
    assert re.match(r"jaxcal( [\w-]+)?: error: ", line), line
    for p in patterns:
        assert re.search(p, line), (p, line)
    _untouched(out)
    return line


@pytest.fixture(autouse=True)
def _no_cache(monkeypatch):
    """In-process runs must not turn the persistent compilation cache on for the session."""
    monkeypatch.setattr(calibrate_cli, "enable_compilation_cache", lambda *a, **k: None)


BASE = json.loads(LEFT.read_text())


def _doc(mutate):
    d = json.loads(json.dumps(BASE))
    return mutate(d)


def _img(d, k, key="image_points"):
    return d["images"][k][key]


def _set(d, path, value):
    *head, last = path
    x = d
    for p in head:
        x = x[p]
    x[last] = value
    return d


def _permuted(d, k, perm):
    q = _img(d, k)
    d["images"][k]["image_points"] = [q[i] for i in perm]
    return d


def _rows_swapped(d, k):
    q, c = _img(d, k), 9
    d["images"][k]["image_points"] = q[c:2 * c] + q[:c] + q[2 * c:]
    return d


def _mirrored(d, k):
    q = np.asarray(_img(d, k))
    q[:, 0] = 639 - q[:, 0]
    d["images"][k]["image_points"] = q.tolist()
    return d


def _collinear(d, k):
    q = np.asarray(_img(d, k))
    q[:, 1] = 100 + 0.5 * q[:, 0]
    d["images"][k]["image_points"] = q.tolist()
    return d


def _board_collinear(d, k):
    o = np.asarray(_img(d, k, "object_points"))
    o[:, 1] = 0.0
    d["images"][k]["object_points"] = o.tolist()
    return d


def _scaled(d, s):
    for im in d["images"]:
        im["image_points"] = (np.asarray(im["image_points"]) * s).tolist()
    return d


# (id, the file's text from BASE, the message's patterns); status 2, file named as bad.json
CORNER_FILES = [
    ("truncated JSON", lambda: LEFT.read_text()[:500], ["bad.json", "not valid JSON"]),
    ("empty file", lambda: "", ["bad.json"]),
    ("binary junk", lambda: "\x00\x01\x02", ["bad.json"]),
    ("a JSON list", lambda: "[1, 2, 3]", ["bad.json", "object"]),
    ("a JSON number", lambda: "42", ["bad.json"]),
    ("no image_size", lambda: json.dumps(_doc(lambda d: (d.pop("image_size"), d)[1])),
     ["bad.json", "image_size"]),
    ("no images", lambda: json.dumps(_doc(lambda d: (d.pop("images"), d)[1])),
     ["bad.json", "images"]),
    ("images empty", lambda: json.dumps(_doc(lambda d: _set(d, ["images"], []))),
     ["bad.json", "images"]),
    ("images not a list", lambda: json.dumps(_doc(lambda d: _set(d, ["images"], {"a": 1}))),
     ["bad.json", "images"]),
    ("image_size one number", lambda: json.dumps(_doc(lambda d: _set(d, ["image_size"], [640]))),
     ["bad.json", "image_size"]),
    ("image_size three numbers",
     lambda: json.dumps(_doc(lambda d: _set(d, ["image_size"], [640, 480, 3]))),
     ["bad.json", "image_size"]),
    ("image_size negative",
     lambda: json.dumps(_doc(lambda d: _set(d, ["image_size"], [-640, 480]))),
     ["bad.json", "image_size"]),
    ("image_size zero", lambda: json.dumps(_doc(lambda d: _set(d, ["image_size"], [0, 0]))),
     ["bad.json", "image_size"]),
    ("image_size fractional",
     lambda: json.dumps(_doc(lambda d: _set(d, ["image_size"], [640.5, 480]))),
     ["bad.json", "image_size"]),
    ("image_size text", lambda: json.dumps(_doc(lambda d: _set(d, ["image_size"], "640x480"))),
     ["bad.json", "image_size"]),
    ("image_size NaN", lambda: json.dumps(_doc(lambda d: _set(d, ["image_size"], [math.nan, 480]))),
     ["bad.json", "image_size"]),
    ("a view without object_points",
     lambda: json.dumps(_doc(lambda d: (d["images"][1].pop("object_points"), d)[1])),
     ["bad.json", "object_points"]),
    ("a view without image_points",
     lambda: json.dumps(_doc(lambda d: (d["images"][1].pop("image_points"), d)[1])),
     ["bad.json", "image_points"]),
    ("a view without a file name",
     lambda: json.dumps(_doc(lambda d: (d["images"][1].pop("file"), d)[1])),
     ["bad.json", "file"]),
    ("two views with one file name",
     lambda: json.dumps(_doc(lambda d: _set(d, ["images", 1, "file"], d["images"][0]["file"]))),
     ["bad.json", "left01.jpg"]),
    ("a view not an object", lambda: json.dumps(_doc(lambda d: _set(d, ["images", 1], [1, 2]))),
     ["bad.json"]),
    ("object points N x 4",
     lambda: json.dumps(_doc(lambda d: _set(d, ["images", 1, "object_points"],
                                            [p + [0] for p in _img(d, 1, "object_points")]))),
     ["bad.json", "left02.jpg", "object_points"]),
    ("image points N x 3",
     lambda: json.dumps(_doc(lambda d: _set(d, ["images", 1, "image_points"],
                                            [p + [1] for p in _img(d, 1)]))),
     ["bad.json", "left02.jpg", "image_points"]),
    ("image points flat",
     lambda: json.dumps(_doc(lambda d: _set(d, ["images", 1, "image_points"],
                                            sum(_img(d, 1), [])))),
     ["bad.json", "left02.jpg", "image_points"]),
    ("ragged image points",
     lambda: json.dumps(_doc(lambda d: _set(d, ["images", 1, "image_points", 3], [1.0]))),
     ["bad.json", "left02.jpg"]),
    ("one image point fewer",
     lambda: json.dumps(_doc(lambda d: _set(d, ["images", 1, "image_points"], _img(d, 1)[:-1]))),
     ["bad.json", "left02.jpg", "54|53"]),
    ("a NaN image point",
     lambda: json.dumps(_doc(lambda d: _set(d, ["images", 1, "image_points", 5], [math.nan, 1]))),
     ["bad.json", "left02.jpg", "NaN|finite"]),
    ("an infinite board point",
     lambda: json.dumps(_doc(lambda d: _set(d, ["images", 2, "object_points", 0],
                                            [math.inf, 0, 0]))),
     ["bad.json", "left03.jpg", "inf|finite"]),
    ("a text coordinate",
     lambda: json.dumps(_doc(lambda d: _set(d, ["images", 1, "image_points", 5], ["x", 1]))),
     ["bad.json", "left02.jpg"]),
    ("a null coordinate",
     lambda: json.dumps(_doc(lambda d: _set(d, ["images", 1, "image_points", 5], [None, 1]))),
     ["bad.json", "left02.jpg"]),
    ("a boolean coordinate",
     lambda: json.dumps(_doc(lambda d: _set(d, ["images", 1, "image_points", 5], [True, 1]))),
     ["bad.json", "left02.jpg"]),
    ("image points a number",
     lambda: json.dumps(_doc(lambda d: _set(d, ["images", 1, "image_points"], 3))),
     ["bad.json", "left02.jpg", "image_points"]),
    ("points nested too deep",
     lambda: json.dumps(_doc(lambda d: _set(d, ["images", 1, "image_points"],
                                            [[p] for p in _img(d, 1)]))),
     ["bad.json", "left02.jpg", "image_points"]),
    ("square_size negative", lambda: json.dumps(_doc(lambda d: _set(d, ["square_size"], -1))),
     ["bad.json", "square_size"]),
    ("pattern_size nonsense",
     lambda: json.dumps(_doc(lambda d: _set(d, ["pattern_size"], "nine by six"))),
     ["bad.json", "pattern_size"]),
    ("not_detected not a list",
     lambda: json.dumps(_doc(lambda d: _set(d, ["not_detected"], 7))),
     ["bad.json", "not_detected"]),
]

# data that parse but lie: refused by the builder before anything is compiled (status 2)
LYING_DATA = [
    ("shuffled view", lambda d: _permuted(d, 2, np.random.default_rng(0).permutation(54)),
     ["left03.jpg", "do not fit a homography", "shuffled"]),
    ("reversed view order", lambda d: _permuted(d, 2, list(range(53, -1, -1))[:27]
                                                + list(range(27))),
     ["left03.jpg", "homography"]),
    ("two rows swapped", lambda d: _rows_swapped(d, 4), ["left05.jpg", "fold over"]),
    ("two points swapped", lambda d: _permuted(d, 3, [1, 0] + list(range(2, 54))),
     ["left04.jpg", "1 of 80 grid triangles fold over"]),
    ("mirrored view", lambda d: _mirrored(d, 5), ["left06.jpg", "mirrored"]),
    ("identical image points",
     lambda d: _set(d, ["images", 1, "image_points"], [[100.0, 100.0]] * 54),
     ["left02.jpg", "collinear|coincide"]),
    ("collinear image points", lambda d: _collinear(d, 1), ["left02.jpg", "collinear"]),
    ("collinear board points", lambda d: _board_collinear(d, 1),
     ["left02.jpg", "board points are collinear|listed twice"]),
    ("duplicated view",
     lambda d: _set(d, ["images", 3, "image_points"], d["images"][2]["image_points"]),
     ["left04.jpg", "same image points as left03.jpg"]),
    ("a duplicated corner",
     lambda d: _set(d, ["images", 1, "image_points", 7], d["images"][1]["image_points"][6]),
     ["left02.jpg", "coincide"]),
    ("a board point listed twice",
     lambda d: _set(d, ["images", 1, "object_points", 7], d["images"][1]["object_points"][6]),
     ["left02.jpg", "listed twice"]),
    ("every point listed twice",
     lambda d: [_set(d, ["images", k, key], _img(d, k, key) * 2) for k in range(len(d["images"]))
                for key in ("image_points", "object_points")][0],
     ["left01.jpg", "listed twice|coincide"]),
    ("a view with 3 points",
     lambda d: [_set(d, ["images", 1, key], _img(d, 1, key)[:3])
                for key in ("image_points", "object_points")][0],
     ["left02.jpg", "at least 4 points, got 3"]),
    ("a point at 1e12", lambda d: _set(d, ["images", 1, "image_points", 0], [1e12, 5.0]),
     ["outside the 640x480 image"]),
    ("image size far too small", lambda d: _set(d, ["image_size"], [64, 48]),
     ["outside the 64x48 image", "wrong image_size"]),
    ("width and height swapped", lambda d: _set(d, ["image_size"], [480, 640]),
     ["outside the 480x640 image", "swapped"]),
    ("points in another unit (x10)", lambda d: _scaled(d, 10.0), ["outside the 640x480 image"]),
    ("negative image points", lambda d: _scaled(d, -1.0), ["outside the 640x480 image"]),
    ("board off the plane",
     lambda d: _set(d, ["images", 1, "object_points", 3], [3.0, 0.0, 0.5]),
     ["left02.jpg", "plane z = 0"]),
    ("only two views", lambda d: _set(d, ["images"], d["images"][:2]), ["at least 3"]),
    ("every view but two bad",
     lambda d: [_collinear(d, k) for k in range(2, len(d["images"]))][0],
     ["left03.jpg", "collinear"]),
]


@pytest.mark.parametrize("text, patterns", [c[1:] for c in CORNER_FILES],
                         ids=[c[0] for c in CORNER_FILES])
def test_broken_corner_files(text, patterns, tmp_path, out, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(text())
    _fails(capsys, ["calibrate", bad, "--out", out, "--no-report"], out, 2, *patterns)


@pytest.mark.parametrize("mutate, patterns", [c[1:] for c in LYING_DATA],
                         ids=[c[0] for c in LYING_DATA])
def test_data_that_parse_but_lie(mutate, patterns, tmp_path, out, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(_doc(mutate)))
    _fails(capsys, ["calibrate", bad, "--out", out, "--no-report"], out, 2, "bad.json",
           *patterns)


# ----------------------------------------------------------------------------- calibrate options

IMAGES = BUNDLED_DATA / "opencv_left_chessboard" / "images"

CALIBRATE_OPTIONS = [
    ("unknown model", [LEFT, "--model", "opencv7"], 2, ["opencv7"]),
    ("empty model", [LEFT, "--model", ""], 2, ["model"]),
    ("unknown --fix name", [LEFT, "--fix", "k9"], 2, ["k9"]),
    ("--fix of another model", [LEFT, "--fix", "k6"], 2, ["k6"]),
    ("negative --square", [IMAGES, "--board", "9x6", "--square", "-1"], 2, ["--square", "-1"]),
    ("zero --square", [IMAGES, "--board", "9x6", "--square", "0"], 2, ["--square"]),
    ("NaN --square", [IMAGES, "--board", "9x6", "--square", "nan"], 2, ["--square"]),
    ("--square not a number", [LEFT, "--square", "big"], 2, ["--square"]),
    ("--board 9by6", [IMAGES, "--board", "9by6"], 2, ["--board", "9by6"]),
    ("--board 1x6", [IMAGES, "--board", "1x6"], 2, ["--board", "at least 2x2"]),
    ("--board 9x6x2", [IMAGES, "--board", "9x6x2"], 2, ["--board"]),
    ("images without --board", [IMAGES], 2, ["--board"]),
    ("no such corners file", ["nope.json"], 2, ["nope.json"]),
    ("no such images", ["nothing/*.png", "--board", "9x6"], 2, ["matches no file"]),
    ("--max-iter 0", [LEFT, "--max-iter", "0"], 2, ["--max-iter"]),
    ("--max-iter text", [LEFT, "--max-iter", "many"], 2, ["--max-iter"]),
    ("--loss tukey", [LEFT, "--loss", "tukey"], 2, ["--loss"]),
    ("--loss-scale 0", [LEFT, "--loss", "huber", "--loss-scale", "0"], 2, ["--loss-scale"]),
    ("--loss-scale -1", [LEFT, "--loss-scale", "-1"], 2, ["--loss-scale"]),
    ("--reject-outliers 0", [LEFT, "--reject-outliers", "0"], 2, ["--reject-outliers"]),
    ("--r-max -1", [LEFT, "--r-max", "-1"], 2, ["--r-max"]),
    ("--fov 400", [LEFT, "--fov", "400"], 2, ["--fov"]),
    ("--r-max with --fov", [LEFT, "--r-max", "1", "--fov", "60"], 2, ["--r-max and --fov"]),
    ("--r-max 1e200", [LEFT, "--r-max", "1e200"], 2, ["--r-max", "at most 1000"]),
    ("--r-max beyond 180 deg (fisheye)", [LEFT, "--model", "fisheye", "--r-max", "3.5"], 2,
     ["--r-max", "π"]),
    ("unknown constraint", [LEFT, "--constraints", "smooth"], 2, ["--constraints", "smooth"]),
    ("--board ignored, --strict", [LEFT, "--board", "9x6", "--strict"], 1,
     ["--board: ignored with a corners file", "--strict"]),
    ("--square ignored, --strict", [LEFT, "--square", "0.025", "--strict"], 1,
     ["--square: ignored with a corners file", "defines the board"]),
]


@pytest.mark.parametrize("argv, status, patterns", [c[1:] for c in CALIBRATE_OPTIONS],
                         ids=[c[0] for c in CALIBRATE_OPTIONS])
def test_calibrate_options(argv, status, patterns, out, capsys, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    _fails(capsys, ["calibrate", *argv, "--out", out, "--no-report"], out, status, *patterns)


@pytest.mark.filterwarnings("default::jaxcal.JaxcalWarning")
def test_ignored_board_options_warn(capsys, monkeypatch):
    def stop(*args, **kwargs):
        raise InputError("stopped before calibrating")

    monkeypatch.setattr(calibrate_cli, "run_calibration", stop)
    assert cli.main(["calibrate", str(LEFT), "--board", "9x6", "--square", "2"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0] == (f"jaxcal: warning: --board, --square: ignored with a corners file ({LEFT} "
                      "defines the board and its square size)")
    assert err[-1] == "jaxcal: error: stopped before calibrating"


# ----------------------------------------------------------------------------- batch options


def _batch_inputs(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    (d / "cam.json").write_text(LEFT.read_text())
    return d


BATCH_OPTIONS = [
    ("no such input", lambda d: [d / "nope.json"], 2, ["nope.json", "no such file"]),
    ("empty folder", lambda d: [d.parent / "empty"], 2, ["empty", "no \\*\\.json"]),
    ("unknown model", lambda d: [d, "--model", "pinhole3"], 2, ["pinhole3"]),
    ("--workers bogus", lambda d: [d, "--workers", "lots"], 2, ["--workers"]),
    ("--workers with --devices all", lambda d: [d, "--workers", "2", "--devices", "all"], 2,
     ["--workers"]),
    ("--num-processes without --coordinator", lambda d: [d, "--num-processes", "2"], 2,
     ["--coordinator"]),
    ("--coordinator without --process-id", lambda d: [d, "--coordinator", "h:1",
                                                      "--num-processes", "2"], 2,
     ["--process-id"]),
    ("--devices bogus", lambda d: [d, "--devices", "some"], 2, ["--devices"]),
    ("--max-iter text", lambda d: [d, "--max-iter", "x"], 2, ["--max-iter"]),
]


@pytest.mark.parametrize("argv, status, patterns", [c[1:] for c in BATCH_OPTIONS],
                         ids=[c[0] for c in BATCH_OPTIONS])
def test_batch_options(argv, status, patterns, out, capsys, tmp_path):
    (tmp_path / "empty").mkdir()
    _fails(capsys, ["batch", *argv(_batch_inputs(tmp_path)), "--out", out, "--no-progress"], out,
           status, *patterns)


# ----------------------------------------------------------------------------- diagnose

YAML = BUNDLED_DATA / "opencv_left_chessboard" / "upstream_left_intrinsics.yml"
CAL_DICT = {"model": "opencv5", "image_size": [640, 480],
            "camera_matrix": [[536.0, 0, 342.3], [0, 536.0, 235.6], [0, 0, 1]],
            "dist_coeffs": [-0.266, -0.0466, 0.00183, -0.00031, 0.252]}


def _cal_file(tmp_path, text):
    p = tmp_path / "cal.json"
    p.write_text(text if isinstance(text, str) else json.dumps(text))
    return p


DIAGNOSE = [
    ("corrupt calibration", lambda t: [_cal_file(t, '{"model": "opencv5", ')], 2,
     ["cal.json", "JSON"]),
    ("no such calibration", lambda t: [t / "none.json"], 2, ["none.json"]),
    ("unknown model in the file", lambda t: [_cal_file(t, {**CAL_DICT, "model": "zoom9"})], 2,
     ["cal.json", "model", "zoom9"]),
    ("too few coefficients", lambda t: [_cal_file(t, {**CAL_DICT, "dist_coeffs": [0.1, 0.2]})],
     2, ["cal.json", "coefficient|dist_coeffs|5"]),
    ("no camera matrix", lambda t: [_cal_file(t, {k: v for k, v in CAL_DICT.items()
                                                  if k != "camera_matrix"})], 2,
     ["cal.json", "camera_matrix"]),
    ("camera matrix of text", lambda t: [_cal_file(t, {**CAL_DICT, "camera_matrix": "K"})], 2,
     ["cal.json"]),
    ("a JSON list", lambda t: [_cal_file(t, "[]")], 2, ["cal.json", "object"]),
    ("unknown --model", lambda t: ["--model", "opencv7", "--coeffs", "0", "--r-max", "1"], 2,
     ["opencv7"]),
    ("wrong --coeffs count", lambda t: ["--model", "opencv5", "--coeffs", "0.1", "--r-max", "1"],
     2, ["coefficient|5"]),
    ("--coeffs without --model", lambda t: ["--coeffs", "0.1", "--r-max", "1"], 2, ["--model"]),
    ("nothing to diagnose", lambda t: [], 2, ["calibration file|--model"]),
    ("file and --model", lambda t: [YAML, "--model", "opencv5"], 2, ["not both"]),
    ("--r-max NaN", lambda t: [YAML, "--r-max", "nan"], 2, ["--r-max", "positive"]),
    ("--r-max -1", lambda t: [YAML, "--r-max", "-1"], 2, ["--r-max", "positive"]),
    ("--r-max 0", lambda t: [YAML, "--r-max", "0"], 2, ["--r-max"]),
    ("--r-max inf", lambda t: [YAML, "--r-max", "inf"], 2, ["--r-max"]),
    ("--r-max 1e200", lambda t: ["--model", "opencv5", "--coeffs", "-0.1", "0.02", "0", "0", "0",
                                 "--r-max", "1e200"], 2, ["--r-max", "at most 1000"]),
    ("--r-max beyond 180 deg (fisheye)", lambda t: ["--model", "fisheye", "--coeffs", "0", "0",
                                                    "0", "0", "--r-max", "4"], 2,
     ["--r-max", "π"]),
    ("--r-max far beyond the image", lambda t: [YAML, "--r-max", "500"], 2,
     ["--r-max", "100 times the image corners' radius", "640x480"]),
    ("--r-max with --fov", lambda t: [YAML, "--r-max", "1", "--fov", "60"], 2,
     ["--r-max and --fov"]),
    ("--fov -10", lambda t: [YAML, "--fov", "-10"], 2, ["--fov"]),
    ("--margin -1", lambda t: [YAML, "--margin", "-1"], 2, ["--margin"]),
    ("--camera-matrix of 7", lambda t: [YAML, "--camera-matrix", *"1234567"], 2,
     ["--camera-matrix", "7"]),
    ("--constraints unknown", lambda t: [YAML, "--constraints", "round"], 2, ["round"]),
    ("--json into a missing folder", lambda t: [YAML, "--json", t / "no" / "d.json"], 2,
     ["--json", "does not exist"]),
    ("--image-size of text", lambda t: [YAML, "--image-size", "w", "h"], 2, ["--image-size"]),
    ("not certified", lambda t: ["--model", "opencv5", "--coeffs", "0", "-1", "0", "0", "0",
                                 "--r-max", "2"], 1, None),
]


@pytest.mark.parametrize("argv, status, patterns", [c[1:] for c in DIAGNOSE],
                         ids=[c[0] for c in DIAGNOSE])
def test_diagnose(argv, status, patterns, out, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(out)  # a diagnosis writes nothing unless --json
    argv = ["diagnose", *argv(tmp_path)]
    if patterns is None:  # ran: the verdict says why the status is 1
        code, _ = _run(capsys, argv)
        assert code == status
        _untouched(out)
        return
    _fails(capsys, argv, out, status, *patterns)


# ----------------------------------------------------------------------------- plan-view


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """calibration.json of the bundled chessboard (one fit, opencv5) beside its corners."""
    from jaxcal.calib import calibrate
    from jaxcal.io import write_calibration_json

    d = tmp_path_factory.mktemp("fitted")
    cs = read_corners(LEFT)
    cal = calibrate(list(cs.object_points), list(cs.image_points), cs.image_size, "opencv5",
                    view_names=cs.names)
    write_calibration_json(d / "calibration.json", cal)
    (d / "corners.json").write_text(LEFT.read_text())
    return d


def _cal_variant(fitted, tmp_path, change, corners=True):
    d = json.loads((fitted / "calibration.json").read_text())
    p = tmp_path / "variant" / "calibration.json"
    p.parent.mkdir()
    p.write_text(change(d) if callable(change) else change)
    if corners:
        (p.parent / "corners.json").write_text(LEFT.read_text())
    return p


def _without(d, *keys):
    return json.dumps({k: v for k, v in d.items() if k not in keys})


PLAN_VIEW = [
    ("corrupt calibration", lambda f, t: [_cal_variant(f, t, "{")], ["calibration.json", "JSON"]),
    ("no such calibration", lambda f, t: [t / "none.json"], ["none.json"]),
    ("no corners beside it", lambda f, t: [_cal_variant(f, t, json.dumps, corners=False)],
     ["--corners", "corners file"]),
    ("corners of other views",
     lambda f, t: [f / "calibration.json", "--corners",
                   _write(t / "c.json", json.dumps(_doc(lambda d: _set(
                       d, ["images"], [{**im, "file": "x" + im["file"]} for im in d["images"]]))))],
     ["c.json", "not in the corners file"]),
    ("no per-view poses", lambda f, t: [_cal_variant(f, t, lambda d: _without(d, "rvecs",
                                                                            "tvecs"))],
     ["calibration.json", "poses|rvecs"]),
    ("unknown model", lambda f, t: [_cal_variant(f, t, lambda d: json.dumps({**d,
                                                                             "model": "zoom"}))],
     ["calibration.json", "model"]),
    ("wrong coefficient count",
     lambda f, t: [_cal_variant(f, t, lambda d: json.dumps({**d, "dist_coeffs": [0.1]}))],
     ["calibration.json"]),
    ("corners of another image size",
     lambda f, t: [f / "calibration.json", "--corners",
                   _write(t / "c.json", json.dumps(_doc(lambda d: _set(d, ["image_size"],
                                                                       [1280, 960]))))],
     ["c.json", "1280x960 image", "640x480"]),
    ("a view of the corners shuffled after the fit",
     lambda f, t: [f / "calibration.json", "--corners",
                   _write(t / "c.json", json.dumps(_doc(lambda d: _permuted(
                       d, 4, np.random.default_rng(1).permutation(54)))))],
     ["--corners .*c.json", "left05.jpg", "homography"]),
    ("--json into a missing folder",
     lambda f, t: [f / "calibration.json", "--json", t / "no" / "plan.json"],
     ["--json", "does not exist", "before planning"]),
    ("--starts 0", lambda f, t: [f / "calibration.json", "--starts", "0"], ["--starts"]),
    ("--region of 3", lambda f, t: [f / "calibration.json", "--region", "0,1,0"], ["--region"]),
    ("--distance of text", lambda f, t: [f / "calibration.json", "--distance", "near,far"],
     ["--distance"]),
    ("--steps text", lambda f, t: [f / "calibration.json", "--steps", "x"], ["--steps"]),
]


def _write(p, text):
    p.write_text(text)
    return p


@pytest.mark.parametrize("argv, patterns", [c[1:] for c in PLAN_VIEW],
                         ids=[c[0] for c in PLAN_VIEW])
def test_plan_view(argv, patterns, fitted, out, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(out)
    _fails(capsys, ["plan-view", *argv(fitted, tmp_path)], out, 2, *patterns)


# ----------------------------------------------------------------------------- hand-eye


@pytest.fixture(scope="module")
def scene():
    from jaxcal.handeye.synthetic import make_scene

    return make_scene(seed=4, n_poses=12)


def _pose_rows(T, keys=None):
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()  # x y z w
    rows = ["pose_row,x_m,y_m,z_m,qx,qy,qz,qw"]
    for i, (t, qi) in enumerate(zip(T[:, :3, 3], q, strict=True)):
        key = i + 1 if keys is None else keys[i]
        rows.append(",".join([str(key), *(repr(float(v)) for v in (*t, *qi))]))
    return rows


def _csvs(tmp_path, scene, robot=lambda r: r, camera=lambda r: r, Tb=None, Tc=None):
    Tb = scene.T_base_gripper if Tb is None else Tb
    Tc = scene.T_cam_target if Tc is None else Tc
    rb, rc = tmp_path / "robot.csv", tmp_path / "camera.csv"
    rb.write_text("\n".join(robot(_pose_rows(Tb))) + "\n")
    rc.write_text("\n".join(camera(_pose_rows(Tc))) + "\n")
    return ["--robot", rb, "--camera", rc]


def _edit(k, f):
    def go(rows):
        rows = list(rows)
        rows[k] = f(rows[k])
        return rows
    return go


HANDEYE = [
    ("a row with an extra field", dict(robot=_edit(3, lambda r: r + ",0.5")), 2,
     ["robot.csv", "row 3", "more field"]),
    ("a row with a field missing", dict(camera=_edit(2, lambda r: r.rsplit(",", 1)[0])), 2,
     ["camera.csv", "row 2"]),
    ("a missing column", dict(robot=lambda rows: [",".join(r.split(",")[:-1]) for r in rows]), 2,
     ["robot.csv", "missing \\['qw'\\]"]),
    ("duplicate robot keys", dict(robot=_edit(3, lambda r: "1" + r[r.index(","):])), 2,
     ["robot.csv", "duplicate keys \\['1'\\]"]),
    ("duplicate camera keys", dict(camera=_edit(5, lambda r: "2" + r[r.index(","):])), 2,
     ["camera.csv", "duplicate keys \\['2'\\]"]),
    ("a camera key without robot pose", dict(camera=_edit(5, lambda r: "99" + r[r.index(","):])),
     2, ["camera.csv", "99", "no robot pose"]),
    ("a text value", dict(robot=_edit(2, lambda r: r.replace(r.split(",")[1], "one", 1))), 2,
     ["robot.csv", "row 2", "numbers"]),
    ("a NaN value", dict(robot=_edit(4, lambda r: r.replace(r.split(",")[2], "nan", 1))), 2,
     ["robot.csv", "finite", "\\[4\\]"]),
    ("a quaternion not of norm 1", dict(camera=_edit(1, lambda r: r.rsplit(",", 1)[0] + ",2.0")), 2,
     ["camera.csv", "unit quaternions"]),
    ("a header only", dict(robot=lambda rows: rows[:1]), 2, ["robot.csv", "at least one pose"]),
    ("an empty file", dict(camera=lambda rows: []), 2, ["camera.csv"]),
    ("different row counts without keys",
     dict(robot=lambda rows: [r.split(",", 1)[1] for r in rows][:-1],
          camera=lambda rows: [r.split(",", 1)[1] for r in rows]), 2,
     ["expected the same number of poses"]),
]


@pytest.mark.parametrize("files, status, patterns", [c[1:] for c in HANDEYE],
                         ids=[c[0] for c in HANDEYE])
def test_handeye_files(files, status, patterns, scene, out, capsys, tmp_path):
    _fails(capsys, ["handeye", *_csvs(tmp_path, scene, **files), "--out", out], out, status,
           *patterns)


HANDEYE_OPTIONS = [
    ("--corners without --intrinsics", ["--corners", LEFT], ["--intrinsics"]),
    ("--intrinsics with --camera", ["--intrinsics", YAML], ["--intrinsics"]),
    ("--rotation-loss without --refine", ["--rotation-loss", "l1"], ["--refine"]),
    ("unknown --method", ["--method", "magic"], ["--method"]),
    ("unknown --setup", ["--setup", "eye-on-wall"], ["--setup"]),
]


@pytest.mark.parametrize("argv, patterns", [c[1:] for c in HANDEYE_OPTIONS],
                         ids=[c[0] for c in HANDEYE_OPTIONS])
def test_handeye_options(argv, patterns, scene, out, capsys, tmp_path):
    files = _csvs(tmp_path, scene)
    if argv[0] == "--corners":
        files = files[:2]
    _fails(capsys, ["handeye", *files, *argv, "--out", out], out, 2, *patterns)


@pytest.mark.parametrize("what", ["shuffled rows", "robot in millimetres"])
def test_handeye_data_that_lie_fail_with_strict(what, scene, out, capsys, tmp_path):
    Tb, Tc = scene.T_base_gripper.copy(), scene.T_cam_target.copy()
    if what == "shuffled rows":
        Tc = Tc[np.random.default_rng(0).permutation(len(Tc))]
        pattern = "not paired correctly"
    else:
        Tb[:, :3, 3] *= 1000.0
        pattern = "different length units"
    files = _csvs(tmp_path, scene, Tb=Tb, Tc=Tc)
    _fails(capsys, ["handeye", *files, "--out", out, "--strict"], out, 1, pattern, "--strict")


# ----------------------------------------------------------------------------- batch (one fit)


def test_batch_drops_a_shuffled_view_and_strict_fails_on_it(tmp_path, out, capsys):
    inputs = tmp_path / "in"
    inputs.mkdir()
    shuffled = _doc(lambda d: _permuted(d, 2, np.random.default_rng(0).permutation(54)))
    (inputs / "cam.json").write_text(json.dumps(shuffled))
    _fails(capsys, ["batch", inputs, "--out", out, "--no-progress", "--strict"], out, 1,
           "cam: view left03.jpg dropped: its points do not fit a homography", "--strict")
    fresh = tmp_path / "fresh"
    code, _ = _run(capsys, ["batch", inputs, "--out", fresh, "--no-progress"])
    assert code == 0
    cal = json.loads((fresh / "cam" / "calibration.json").read_text())
    assert [d["view"] for d in cal["dropped_views"]] == ["left03.jpg"]
    unc = cal["projection_uncertainty_px"]  # as jaxcal calibrate writes it
    assert unc["frame"] == "camera" and len(unc["corners"]) == 4 and unc["centre"] > 0


# ----------------------------------------------------------------------------- detection


def test_a_thumbnail_sorting_first_does_not_make_the_good_images_the_wrong_size(tmp_path, out,
                                                                              capsys):
    cv2 = pytest.importorskip("cv2")
    from jaxcal.io import detect_corners

    for name in ("left01.jpg", "left02.jpg", "left03.jpg"):
        (tmp_path / name).write_bytes((IMAGES / name).read_bytes())
    small = cv2.resize(cv2.imread(str(IMAGES / "left04.jpg")), (320, 240))
    cv2.imwrite(str(tmp_path / "a_thumb.jpg"), small)
    cs = detect_corners(tmp_path, (9, 6))
    assert cs.image_size == (640, 480) and cs.names == ("left01.jpg", "left02.jpg", "left03.jpg")
    assert cs.skipped == (("a_thumb.jpg", "image size 320x240 differs from 640x480, the size of "
                                          "3 of the 4 images"),)
    _fails(capsys, ["calibrate", tmp_path, "--board", "9x6", "--out", out, "--strict"], out, 1,
           "image a_thumb.jpg skipped: image size 320x240 differs from 640x480", "--strict")


# ----------------------------------------------------------------------------- generated files

SMALL = {"image_size": [640, 480], "pattern_size": [3, 2], "images": [
    {"file": f"v{k}.png",
     "object_points": [[i, j, 0] for j in range(2) for i in range(3)],
     "image_points": [[100 + 40 * i + 7 * k, 100 + 40 * j + 3 * k * i] for j in range(2)
                      for i in range(3)]} for k in range(4)]}

JSON_LEAF = st.one_of(st.none(), st.booleans(), st.integers(-10**15, 10**15),
                      st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=5))
JSON_VALUE = st.recursive(JSON_LEAF, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=5), inner, max_size=3)),
    max_leaves=12)


def _paths(d, prefix=()):
    """Every path into a JSON document (dict keys, list indices)."""
    yield prefix
    items = d.items() if isinstance(d, dict) else enumerate(d) if isinstance(d, list) else ()
    for k, v in items:
        yield from _paths(v, (*prefix, k))


PATHS = [p for p in _paths(SMALL) if p]


@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(PATHS), st.one_of(JSON_VALUE, st.just("DELETE"))),
                min_size=1, max_size=3))
def test_the_corner_reader_never_breaks(edits):
    """Any mutation of a valid corners document is read and screened, or refused with an
    InputError naming the file: no other exception."""
    from jaxcal.io.corners import corner_set_from_dict

    d = json.loads(json.dumps(SMALL))
    for path, value in edits:
        try:
            parent = d
            for k in path[:-1]:
                parent = parent[k]
            if value == "DELETE":
                del parent[path[-1]]
            else:
                parent[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue  # an earlier edit removed the place
    try:
        cs = corner_set_from_dict(d, "gen.json")
    except InputError as exc:
        assert "gen.json" in str(exc)
        return
    sv = screen_views(cs)
    if sv.status is None:
        assert all(np.isfinite(q).all() for q in sv.image_points)


def test_errors_never_name_the_staging_folder(tmp_path, out, capsys, monkeypatch):
    def disk_full(corner_set, args, out_dir, detected, source=""):
        staged = out_dir.with_name(f".{out_dir.name}.new-123-0badf00d")
        raise OSError(28, "No space left on device", str(staged / "calibration.json"))

    monkeypatch.setattr(calibrate_cli, "run_calibration", disk_full)
    line = _fails(capsys, ["calibrate", LEFT, "--out", out], out, 2, "No space left on device")
    assert f"{out}/calibration.json" in line and ".new-" not in line


def test_every_command_takes_strict():
    from jaxcal.cli import COMMANDS, build_parser

    parser = build_parser()
    for name, *_ in COMMANDS:
        sub = parser._subparsers._group_actions[0].choices[name]
        assert "--strict" in sub._option_string_actions, name
