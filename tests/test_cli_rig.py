"""``jaxcal calibrate-rig`` on the bundled Bumblebee2 stereo set, its input errors (exit 2,
one line, nothing written), and its parts: frame keys, the board checks, the canonical corner
order of symmetric chessboards (jaxcal.rig.frames) and the rig-geometry panel
(jaxcal.report.rig)."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
from conftest import BUNDLED_DATA
from test_cli import _fails

from jaxcal import InputError, cli
from jaxcal.cli import calibrate_rig as rig_cli
from jaxcal.io import read_corners
from jaxcal.rig import read_rig_json
from jaxcal.rig.frames import (
    canonical,
    canonical_order,
    check_cameras,
    check_shared_frames,
    frame_key,
    keyed,
    symmetries,
)

SET = BUNDLED_DATA / "stereo_bumblebee2_chess"
LEFT, RIGHT = SET / "corners_left.json", SET / "corners_right.json"
REF = json.loads((SET / "opencv_reference.json").read_text())["stereo"]["pinhole_default_joint"]
BASELINE_MM_TOL = 1.0  # the task's bar: baseline within 1 mm of OpenCV's joint stereoCalibrate
RECTIFY_REL = 1e-9  # the stereo file's R1 … Q against cv2.stereoRectify on the file's own inputs
DETECT_TOL_PX = 0.5  # corners detected here vs the bundled ones (a different cornerSubPix window)


@pytest.fixture
def no_cache(monkeypatch):
    """Keep in-process runs from turning on the persistent cache for the whole session."""
    monkeypatch.setattr(rig_cli, "enable_compilation_cache", lambda *a, **k: None)


def _cams(left=LEFT, right=RIGHT):
    return ["--camera", f"left={left}", "--camera", f"right={right}"]


# ----------------------------------------------------------------------------- the command


@pytest.fixture(scope="module")
def corners_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("rig") / "out"
    status = cli.main(["calibrate-rig", *_cams(), "--out", str(out)])
    return status, out


def test_bumblebee_corners(corners_run, capsys):
    status, out = corners_run
    assert status == 0
    rig = read_rig_json(out / "rig.json")
    assert rig.camera_names == ("left", "right")
    assert rig.frame_names == tuple(str(k) for k in range(1, 12))
    inputs = rig.extras["inputs"]
    assert inputs["canonical_order"] is True
    assert inputs["cameras"]["right"]["source"] == str(RIGHT)
    assert inputs["cameras"]["right"]["frames"]["7"] == "right07.jpg"
    _, T = rig.stereo("left", "right")
    assert np.linalg.norm(T) * 1e3 == pytest.approx(REF["baseline_m"] * 1e3, abs=BASELINE_MM_TOL)
    assert np.linalg.norm(np.asarray(REF["T_right_left"]) - T) * 1e3 < BASELINE_MM_TOL
    for name in ("left.yaml", "right.yaml", "stereo_left_right.yaml", "report.html",
                 "report/rig_geometry.png", "report/left/index.html",
                 "report/right/residuals.png", "report/right/uncertainty.png"):
        assert (out / name).is_file(), name
    assert not list(out.glob("corners_*.json"))  # corners given, none detected
    assert "rig_geometry.png" in (out / "report.html").read_text()


def test_stereo_yaml_reads_in_opencv_and_matches_stereo_rectify(corners_run):
    cv2 = pytest.importorskip("cv2")
    _, out = corners_run
    fs = cv2.FileStorage(str(out / "stereo_left_right.yaml"), cv2.FILE_STORAGE_READ)
    m = {k: fs.getNode(k).mat() for k in ("M1", "D1", "M2", "D2", "R", "T", "E", "F", "R1",
                                           "R2", "P1", "P2", "Q")}
    assert all(v is not None for v in m.values())
    assert int(fs.getNode("image_width").real()) == 640
    rig = read_rig_json(out / "rig.json")
    R, T = rig.stereo(0, 1)
    np.testing.assert_allclose(m["R"], R, atol=1e-12)
    np.testing.assert_allclose(m["T"].ravel(), T, atol=1e-12)
    ref = cv2.stereoRectify(m["M1"], m["D1"], m["M2"], m["D2"], (640, 480), m["R"], m["T"],
                            flags=cv2.CALIB_ZERO_DISPARITY, alpha=-1)
    for k, r in zip(("R1", "R2", "P1", "P2", "Q"), ref[:5], strict=True):
        np.testing.assert_allclose(m[k], r, rtol=RECTIFY_REL, atol=RECTIFY_REL * np.abs(r).max())
    cam = cv2.FileStorage(str(out / "left.yaml"), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(cam.getNode("camera_matrix").mat(), m["M1"], rtol=1e-12)


def test_summary_is_printed(tmp_path, capsys, no_cache):
    (tmp_path / "o" / "report").mkdir(parents=True)  # an earlier run's products, and a user file
    for name in ("stereo_old_x.yaml", "report.html", "notes.txt"):
        (tmp_path / "o" / name).write_text("x")
    assert cli.main(["calibrate-rig", *_cams(), "--no-report", "--out", str(tmp_path / "o")]) == 0
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == [
        "left.yaml", "notes.txt", "rig.json", "right.yaml", "stereo_left_right.yaml"]
    text = capsys.readouterr().out
    assert "status: converged" in text
    assert "camera left (opencv5" in text and "camera right (opencv5" in text
    line = next(t for t in text.splitlines() if t.startswith("pair left-right"))
    assert "baseline 120.2" in line and "mm" in line and "deg" in line
    assert not (tmp_path / "o" / "report.html").exists()


def test_pair_outside_the_opencv_family_gets_a_note(corners_run, tmp_path):
    """A pair with a model cv2.stereoRectify does not define gets no stereo file, a note."""
    from types import SimpleNamespace

    from jaxcal.models import Camera, model_from_name

    rig = read_rig_json(corners_run[1] / "rig.json")
    left = rig.cameras[0]
    division = Camera(np.array([525.0, 527.0, 318.0, 246.0, 0.0]), np.array([-0.37]),
                      model_from_name("division"))
    fake = SimpleNamespace(camera=division, image_size=(640, 480), K=division.K,
                           dist_coeffs=division.coeffs)
    mixed = SimpleNamespace(cameras=(left, fake), stereo=rig.stereo)
    path = tmp_path / "stereo_left_right.yaml"
    note = rig_cli.write_stereo(path, mixed, 0, 1)
    assert note.startswith("stereo_left_right.yaml not written: cal2: model 'division'")
    assert not path.exists()
    assert rig_cli.write_stereo(path, rig, 0, 1) is None and path.is_file()


def test_chain_rig_with_detections_from_either_end(tmp_path, capsys, no_cache):
    """Three cameras on a line, diverging (0 and 2 share no frame); every other view of each
    camera listed from the far end, as a detector may list a symmetric 6x4 board: the canonical
    order restores them, the poses come out within 4σ of the truth, and only the pairs that
    share frames get a stereo file. (The Bumblebee2 board: camera 1's 12 views pad to the size
    of the Bumblebee2 cameras' fits, and cameras 0 and 2 (8 views each) share one program.)"""
    from jaxcal.models import Camera, model_from_name
    from jaxcal.rig.init import matrix_to_rotvec
    from jaxcal.rig.synthetic import line_rig, synthetic_rig

    coeffs = ([-0.2, 0.05, 1e-3, -1e-3, 0.0], [-0.1, 0.02, 0.0, 0.0, 0.0],
              [-0.15, 0.03, 0.0, 0.0, 0.0])
    cams = [Camera(np.array([500.0, 505.0, 317.0, 242.0, 0.0]), np.array(c),
                   model_from_name("opencv5")) for c in coeffs]
    T = line_rig(3, spacing=0.2, yaw_step_deg=35.0)
    syn = synthetic_rig(cams, [(640, 480)] * 3, T, 16, board=(6, 4), seed=4)
    assert syn.seen[0].any() and not np.any(syn.seen[0] & syn.seen[2])
    argv = ["calibrate-rig"]
    for c, (obj, img, size, frames) in enumerate(syn.views):
        images = [{"file": f"cam{c}_{int(f):03d}.png", "object_points": np.asarray(o).tolist(),
                   "image_points": np.asarray(q)[::-1 if v % 2 else 1].tolist()}
                  for v, (o, q, f) in enumerate(zip(obj, img, frames, strict=True))]
        path = tmp_path / f"cam{c}.json"
        path.write_text(json.dumps({"image_size": list(size), "pattern_size": [6, 4],
                                    "square_size": 0.04, "images": images}))
        argv += ["--camera", f"cam{c}={path}"]
    out = tmp_path / "out"
    assert cli.main([*argv, "--no-report", "--out", str(out)]) == 0
    rig = read_rig_json(out / "rig.json")
    assert rig.rms_px < 1.1 * 0.3 * np.sqrt(2)  # the noise: 0.3 px per coordinate
    for c in range(3):
        w = matrix_to_rotvec(rig.T_cam_ref[c][:3, :3] @ T[c][:3, :3].T)
        e = np.concatenate([w, rig.T_cam_ref[c][:3, 3] - T[c][:3, 3]])
        assert np.all(np.abs(e) <= 4 * rig.extrinsics_std[c] + 1e-12), (c, e)
    assert sorted(p.name for p in out.glob("stereo_*.yaml")) == [
        "stereo_cam0_cam1.yaml", "stereo_cam1_cam2.yaml"]
    assert "pair cam0-cam2" not in capsys.readouterr().out


def test_not_converged_exits_1_with_the_files_written(tmp_path, capsys, no_cache):
    out = tmp_path / "out"
    assert cli.main(["calibrate-rig", *_cams(), "--max-iter", "2", "--no-report", "--out",
                     str(out)]) == 1
    assert "the solver stopped with status 'max_steps'" in capsys.readouterr().err
    assert read_rig_json(out / "rig.json").status == "max_steps"
    assert (out / "stereo_left_right.yaml").is_file()


@pytest.mark.filterwarnings("default::jaxcal.JaxcalWarning")
def test_corners_from_opposite_ends_are_restored_or_warned(tmp_path, capsys, no_cache):
    """One right view listed from the far end: the canonical order restores it (the fit of the
    bundled files); with --keep-order the cameras disagree and a warning names the frame."""
    flipped = _edited(tmp_path, RIGHT, "right.json", lambda d: d["images"][3].update(
        image_points=d["images"][3]["image_points"][::-1]))
    out = tmp_path / "out"
    assert cli.main(["calibrate-rig", *_cams(right=flipped), "--no-report", "--out",
                     str(out)]) == 0
    assert read_rig_json(out / "rig.json").rms_px < 0.1
    assert cli.main(["calibrate-rig", *_cams(right=flipped), "--keep-order", "--max-iter", "2",
                     "--no-report", "--out", str(tmp_path / "kept")]) == 1
    err = capsys.readouterr().err
    assert "jaxcal: warning: the cameras do not agree on one rig" in err
    assert "worst frames 4 (" in err and "--keep-order kept them as given" in err


def test_fix_intrinsics_is_opencvs_calib_fix_intrinsic(tmp_path, no_cache):
    """``--fix intrinsics``: each camera's intrinsics held at its own fit, only the poses move,
    as ``cv2.stereoCalibrate(..., CALIB_FIX_INTRINSIC)`` after ``calibrateCamera``."""
    from jaxcal.rig.init import matrix_to_rotvec

    ref = json.loads((SET / "opencv_reference.json").read_text())["stereo"][
        "pinhole_default_fix_intrinsic"]
    out = tmp_path / "out"
    assert cli.main(["calibrate-rig", *_cams(), "--fix", "intrinsics", "--no-report", "--out",
                     str(out)]) == 0
    rig = read_rig_json(out / "rig.json")
    R, T = rig.stereo(0, 1)
    assert rig.rms_px <= ref["rms_px"] * 1.001
    assert np.abs(T - np.asarray(ref["T_right_left"])).max() < 0.05e-3  # 0.05 mm
    dR = np.degrees(np.linalg.norm(matrix_to_rotvec(R @ np.asarray(ref["R_right_left"]).T)))
    assert dR < 0.005


def test_given_intrinsics_from_files(corners_run, tmp_path, capsys, no_cache):
    """``--intrinsics CAMERA=FILE``: the joint run's own camera files given back and held
    reproduce its result (the OpenCV YAML keeps enough digits); a file without a camera name
    is a usage error."""
    _, src = corners_run
    ref = read_rig_json(src / "rig.json")
    out = tmp_path / "out"
    argv = ["calibrate-rig", *_cams(), "--no-report", "--out", str(out)]
    for cam in ("left", "right"):
        argv += ["--intrinsics", f"{cam}={src / (cam + '.yaml')}", "--fix", f"{cam}=intrinsics"]
    assert cli.main(argv) == 0
    rig = read_rig_json(out / "rig.json")
    assert rig.rms_px == pytest.approx(ref.rms_px, rel=1e-7)
    np.testing.assert_allclose(rig.T_cam_ref, ref.T_cam_ref, atol=1e-8)
    msg = _fails(capsys, ["calibrate-rig", *_cams(), "--out", str(tmp_path / "o2"),
                          "--intrinsics", str(src / "left.yaml")])
    assert "name the camera" in msg and not (tmp_path / "o2").exists()


def test_bumblebee_images(tmp_path, capsys, no_cache):
    """Detection in the images (two folders), then the same fit: the canonical order makes the
    detected corners those of the bundled files."""
    cv2 = pytest.importorskip("cv2")
    for side in ("left", "right"):
        (tmp_path / side).mkdir()
        for f in sorted((SET / "images").glob(f"{side}*.jpg")):
            shutil.copy(f, tmp_path / side / f.name)
    cv2.imwrite(str(tmp_path / "left" / "left12.png"), np.full((480, 640), 128, np.uint8))
    out = tmp_path / "out"
    argv = ["calibrate-rig", "--camera", f"left={tmp_path / 'left'}",
            "--camera", f"right={SET / 'images' / 'right*.jpg'}", "--board", "6x4",
            "--square", "0.03", "--no-report", "--out", str(out)]
    assert cli.main(argv) == 0
    assert "camera left: skipped left12.png: 6x4 chessboard not found" in capsys.readouterr().err
    for side, path in (("left", LEFT), ("right", RIGHT)):
        got, want = read_corners(out / f"corners_{side}.json"), read_corners(path)
        assert got.names == want.names
        for g, w in zip(got.image_points, want.image_points, strict=True):
            assert np.abs(g - w).max() < DETECT_TOL_PX
        assert [e["reordered_180"] for e in got.view_extras] == [
            e["reordered_180"] for e in want.view_extras]
    _, T = read_rig_json(out / "rig.json").stereo(0, 1)
    assert np.linalg.norm(T) * 1e3 == pytest.approx(REF["baseline_m"] * 1e3, abs=BASELINE_MM_TOL)
    strict = [*argv[:-1], str(tmp_path / "strict"), "--strict"]
    line = _fails(capsys, strict, status=1)
    assert "camera left: image left12.png skipped" in line
    assert not (tmp_path / "strict").exists()


def test_board_with_corners_files_warns(tmp_path, capsys, no_cache):
    out = tmp_path / "out"
    line = _fails(capsys, ["calibrate-rig", *_cams(), "--board", "6x4", "--strict", "--out",
                           str(out)], status=1)
    assert "--board: ignored, every camera is a corners file" in line
    assert not out.exists()


def _edited(tmp_path, path, name, edit):
    d = json.loads(path.read_text())
    edit(d)
    p = tmp_path / name
    p.write_text(json.dumps(d))
    return p


@pytest.mark.parametrize("case", ["no detections", "board size", "square size", "frame keys",
                                  "no digits", "duplicate key", "bad name", "twice",
                                  "unknown camera", "no board", "bad model"])
def test_bad_input_exits_2_and_writes_nothing(case, tmp_path, capsys, no_cache):
    def none(d):
        d["not_detected"] = [{"file": i["file"], "reason": "not found"} for i in d["images"]]
        d["images"] = []

    def board(d):
        d["pattern_size"] = [7, 5]

    def square(d):
        d["square_size"] = 0.025

    def frames(d):
        for k, i in enumerate(d["images"]):
            i["file"] = f"right{k + 21:02d}.jpg"

    def digits(d):
        d["images"][3]["file"] = "right.jpg"

    def duplicate(d):
        d["images"][4]["frame"] = 3

    edits = {"no detections": none, "board size": board, "square size": square,
             "frame keys": frames, "no digits": digits, "duplicate key": duplicate}
    expect = {
        "no detections": "camera right: no board detected in any image",
        "board size": "camera right: board 7x5 (squares 0.03) but camera left: 6x4",
        "square size": "camera right: board 6x4 (squares 0.025) but camera left: 6x4 (squares",
        "frame keys": "camera left: none of its frame keys (1, 2, 3, 4, 5, 6, ...) is shared "
                      "with another camera (right: 21, 22,",
        "no digits": "camera right: right.jpg: no frame key",
        "duplicate key": "camera right: right03.jpg and right05.jpg have the same frame key '3'",
        "bad name": "--camera 'le ft=",
        "twice": "the camera 'left' is given twice",
        "unknown camera": "--model 'middle=pinhole': no camera 'middle'",
        "no board": "camera right: --board COLSxROWS is needed",
        "bad model": "--model (camera left)",
    }[case]
    cams = _cams()
    if case in edits:
        cams = _cams(right=_edited(tmp_path, RIGHT, "right.json", edits[case]))
    extra = {"bad name": ["--camera", f"le ft={LEFT}"], "twice": ["--camera", f"left={LEFT}"],
             "unknown camera": ["--model", "middle=pinhole"],
             "bad model": ["--model", "left=opencv7"]}.get(case, [])
    if case == "no board":
        cams = _cams(right=SET / "images" / "right*.jpg")
    out = tmp_path / "out"
    line = _fails(capsys, ["calibrate-rig", *cams, *extra, "--out", str(out)])
    assert expect in line, line
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_per_camera_options():
    names = ["left", "right"]
    assert rig_cli.per_camera("--model", None, names) == {}
    assert rig_cli.per_camera("--model", ["opencv8", "right=pinhole"], names) == {
        "*": "opencv8", "right": "pinhole"}
    with pytest.raises(InputError, match="two values for every camera"):
        rig_cli.per_camera("--model", ["opencv8", "pinhole"], names)
    with pytest.raises(InputError, match="two values for camera 'left'"):
        rig_cli.per_camera("--fix", ["left=k3", "left=k2"], names)
    assert rig_cli.parse_cameras(["a=x.json", "b = y/*.png"]) == [("a", "x.json"), ("b", "y/*.png")]
    with pytest.raises(InputError, match="NAME=SOURCE"):
        rig_cli.parse_cameras(["x.json"])


def test_products_of_an_earlier_run(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "rig.json").write_text(json.dumps({"kind": "rig", "cameras": [{"name": "a"}]}))
    for f in ("stereo_a_b.yaml", "corners_a.json", "mine.txt", "a.yaml", "b.yaml"):
        (out / f).write_text("x")
    got = set(rig_cli.products(out))
    assert {"rig.json", "report", "report.html", "stereo_a_b.yaml", "corners_a.json",
            "a.yaml"} <= got
    assert not {"mine.txt", "b.yaml"} & got


# ----------------------------------------------------------------------------- frame keys


def test_frame_key():
    assert frame_key("left01.jpg") == "1"
    assert frame_key("cam3_frame_0042.png") == "42"
    assert frame_key("some/dir7/img_12.v2.png") == "2"  # the stem's last digits
    assert frame_key("x.png", {"frame": 42}) == "42"
    assert frame_key("left01.jpg", {"frame": "0042"}) == "42"  # the field wins
    assert frame_key("x.png", {"frame": "pose-a"}) == "pose-a"
    with pytest.raises(InputError, match="'frame' field"):
        frame_key("left.jpg")
    with pytest.raises(InputError, match="integer or a string"):
        frame_key("left01.jpg", {"frame": True})
    with pytest.raises(InputError, match="empty"):
        frame_key("left01.jpg", {"frame": " "})


def test_keyed_renames_views_and_keeps_the_file():
    cs = keyed(read_corners(LEFT), "left")
    assert cs.names == tuple(str(k) for k in range(1, 12))
    assert cs.view_extras[0]["source_file"] == "left01.jpg"
    np.testing.assert_array_equal(cs.image_points[3], read_corners(LEFT).image_points[3])


def test_board_checks():
    left, right = read_corners(LEFT), read_corners(RIGHT)
    check_cameras([left, right], ["left", "right"])
    empty = dataclasses.replace(right, names=(), object_points=(), image_points=(),
                                view_extras=(), skipped=(("right01.jpg", "not found"),))
    with pytest.raises(InputError, match="camera right: no board detected in any image"):
        check_cameras([left, empty], ["left", "right"])
    with pytest.raises(InputError, match="camera right: board 6x4 .* but camera left"):
        check_cameras([left, dataclasses.replace(right, square_size=0.02)], ["left", "right"])
    check_cameras([left, dataclasses.replace(right, pattern_size=None)], ["left", "right"])
    check_shared_frames([keyed(left, "left"), keyed(right, "right")], ["left", "right"])


# ----------------------------------------------------------------------------- 180° order


def test_symmetries_of_chessboards():
    assert len(symmetries((9, 6))) == 1  # odd + even: the colours tell the ends apart
    assert len(symmetries((6, 4))) == 2 and len(symmetries((7, 5))) == 2
    assert len(symmetries((5, 5))) == 2 and len(symmetries((4, 4))) == 4
    for p in symmetries((4, 4)):
        assert sorted(p.tolist()) == list(range(16))


def test_canonical_order_keeps_the_bundled_corners_and_restores_reversed_ones():
    for path in (LEFT, RIGHT):
        cs = read_corners(path)
        for q in cs.image_points:
            np.testing.assert_array_equal(canonical_order(q, (6, 4)), q)
            np.testing.assert_array_equal(canonical_order(q[::-1], (6, 4)), q)
        again = canonical(cs)
        assert all(np.array_equal(a, b)
                   for a, b in zip(again.image_points, cs.image_points, strict=True))
        assert again.view_extras == cs.view_extras
        flipped = dataclasses.replace(cs, image_points=tuple(q[::-1] for q in cs.image_points))
        back = canonical(flipped)
        assert all(np.array_equal(a, b)
                   for a, b in zip(back.image_points, cs.image_points, strict=True))
        assert [e["reordered_180"] for e in back.view_extras] == [
            not e["reordered_180"] for e in cs.view_extras]


def test_canonical_order_of_a_square_board_and_errors():
    n = 4
    y, x = np.divmod(np.arange(n * n), n)
    q = np.stack([100 + 10 * x + 2 * y, 50 + 10 * y - x], axis=1).astype(float)
    for p in symmetries((n, n)):
        np.testing.assert_array_equal(canonical_order(q[p], (n, n)), q)
    asym = np.stack([x[:12] + 0.0, y[:12] + 0.0], axis=1)
    np.testing.assert_array_equal(canonical_order(asym[::-1], (4, 3)), asym[::-1])  # 4+3 odd
    with pytest.raises(InputError, match=r"expected \(24, 2\)"):
        canonical_order(q, (6, 4))


# ----------------------------------------------------------------------------- the panel


def test_rig_geometry_panel_from_synthetic_transforms(tmp_path):
    pytest.importorskip("matplotlib")
    from jaxcal.report.rig import camera_centres, relative_pose, rig_geometry_panel

    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, :3, 3] = [-0.12, 0.0, 0.0]
    a = np.radians(20.0)
    T[2, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[2, :3, 3] = [-0.3, 0.01, 0.05]
    B = np.tile(np.eye(4), (4, 1, 1))
    B[:, :3, 3] = [[0, 0, 1], [0.1, 0, 1.2], [-0.1, 0.05, 0.9], [0, 0, 1.5]]
    seen = np.array([[1, 1, 0, 0], [1, 0, 1, 0], [0, 0, 1, 0]], bool)
    np.testing.assert_allclose(camera_centres(T)[1], [0.12, 0, 0], atol=1e-15)
    base, rot = relative_pose(T, 0, 2)
    assert base == pytest.approx(np.linalg.norm([-0.3, 0.01, 0.05]))
    assert rot == pytest.approx(20.0)
    panel = rig_geometry_panel(T, B, camera_names=["l", "r", "s"], seen=seen, unit="m",
                               board_points=np.array([[0, 0, 0], [0.15, 0.09, 0.0]]))
    assert panel.name == "rig_geometry"
    assert panel.numbers["r: baseline from l (m)"] == pytest.approx(0.12)
    assert panel.numbers["s: rotation from l (deg)"] == pytest.approx(20.0)
    assert panel.numbers["frames seen by no camera"] == ["3"]
    panel.figure.savefig(tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 1000
    alone = rig_geometry_panel(np.eye(4)[None])  # one camera, no frames
    assert alone.numbers == {"cameras": 1, "frames": 0, "0: centre": [0.0, 0.0, 0.0]}
