"""The ``jaxcal`` command end to end (subprocess, real entry point) and its failure modes
(in-process: exit status 2, one-line message, nothing written to --out)."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from conftest import BUNDLED_DATA, REPO

from jaxcal import InputError, cli
from jaxcal.cli import _options
from jaxcal.cli import calibrate as calibrate_cli
from jaxcal.io import read_opencv_yaml

SET = BUNDLED_DATA / "opencv_left_chessboard"
CORNERS = SET / "corners.json"
REF = json.loads((SET / "opencv_reference.json").read_text())["calibrations"]["pinhole_default"]
RMS_REL = 1e-3  # acceptance bar: our RMS <= OpenCV's * 1.001 on the same corners
F_REL = 2e-3  # fx, fy within 0.2 % of OpenCV's
C_ABS_PX = 0.5  # cx, cy within 0.5 px
DETECT_TOL_PX = 1e-3  # detection reproduces the corners file (see test_io_detect)


def _run(args, cache, cwd):
    env = dict(os.environ, JAXCAL_CACHE_DIR=str(cache), OPENBLAS_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-m", "jaxcal", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("jax_cache")


@pytest.fixture(scope="module")
def corners_run(tmp_path_factory, cache):
    work = tmp_path_factory.mktemp("cli")
    proc = _run(["calibrate", str(CORNERS), "--model", "opencv5", "--out", "out"], cache, work)
    return proc, work / "out"


def test_calibrate_corners_file(corners_run, cache):
    proc, out = corners_run
    assert proc.returncode == 0, proc.stderr
    for name in (
        "calibration.json",
        "calibration.yaml",
        "report/index.html",
        "report/residuals.png",
        "report/coverage.png",
        "report/distortion.png",
    ):
        assert (out / name).is_file(), name
    assert not (out / "corners.json").exists()  # only written when corners were detected
    data = json.loads((out / "calibration.json").read_text())
    printed = float(re.search(r"^RMS: (\S+) px$", proc.stdout, re.M).group(1))
    assert f"{printed:.10f}" == f"{data['rms_px']:.10f}"
    assert data["rms_px"] <= REF["rms_px"] * (1 + RMS_REL)
    K = np.array(data["camera_matrix"])
    np.testing.assert_allclose(np.diag(K)[:2], np.diag(REF["K"])[:2], rtol=F_REL)
    np.testing.assert_allclose(K[:2, 2], np.array(REF["K"])[:2, 2], atol=C_ABS_PX)
    # printed distortion and per-view RMS, with names
    for name, value in zip(data["dist_names"], data["dist_coeffs"], strict=True):
        m = re.search(rf"^\s+{name} =\s+(\S+) ±", proc.stdout, re.M)
        assert m and float(m.group(1)) == pytest.approx(value, rel=1e-7)
    for view, value in data["per_view_rms_px"].items():
        assert re.search(rf"^\s+{re.escape(view)}\s+{value:.4f}$", proc.stdout, re.M)
    assert str(out.name) in proc.stdout and "index.html" in proc.stdout
    # the YAML holds the same camera (read by cv2 when present)
    fields, camera = read_opencv_yaml(out / "calibration.yaml")
    np.testing.assert_array_equal(fields["camera_matrix"], K)
    np.testing.assert_array_equal(np.asarray(camera.coeffs), data["dist_coeffs"])
    assert fields["image_width"] == 640 and fields["image_height"] == 480
    assert any(cache.iterdir())  # the persistent compilation cache was filled


def test_images_path_detects_and_writes_corners(tmp_path, monkeypatch, capsys, no_cache):
    """Images + --board: the corners handed to calibrate are the corners file's, and the
    detected set is saved. (calibrate is replaced by OpenCV's fit here: the real solver runs
    in the subprocess tests above; this keeps the test free of a second compilation.)"""
    pytest.importorskip("cv2")
    from _io_helpers import opencv_calibration

    import jaxcal.calib
    import jaxcal.stability.pipeline  # noqa: F401  (binds the real calibrate before it is replaced)
    from jaxcal.io import CornerSet, read_corners

    seen = {}

    def fake_calibrate(obj, img, size, model, *, view_names, **kwargs):
        seen.update(obj=obj, img=img, size=size, names=view_names, kwargs=kwargs)
        return opencv_calibration(CornerSet(tuple(size), tuple(view_names), tuple(obj), tuple(img)))

    monkeypatch.setattr(jaxcal.calib, "calibrate", fake_calibrate)
    out = tmp_path / "o"
    argv = [
        "calibrate",
        str(SET / "images" / "*.jpg"),
        "--board",
        "9x6",
        "--square",
        "0.025",
        "--out",
        str(out),
        "--no-report",
        "--fix",
        "k3",
        "--loss",
        "huber",
    ]
    assert cli.main(argv) == 0
    ref = read_corners(CORNERS)
    assert seen["names"] == ref.names and tuple(seen["size"]) == ref.image_size
    assert (
        max(np.abs(a - b).max() for a, b in zip(seen["img"], ref.image_points, strict=True))
        <= DETECT_TOL_PX
    )
    np.testing.assert_allclose(np.array(seen["obj"]), np.array(ref.object_points), atol=1e-12)
    assert seen["kwargs"]["fix"] == ("skew", "k3") and seen["kwargs"]["loss"] == "huber"
    saved = read_corners(out / "corners.json")
    assert saved.names == ref.names and saved.pattern_size == (9, 6)
    assert (out / "calibration.json").is_file() and (out / "calibration.yaml").is_file()
    assert not (out / "report").exists()
    printed = float(re.search(r"^RMS: (\S+) px$", capsys.readouterr().out, re.M).group(1))
    data = json.loads((out / "calibration.json").read_text())
    assert f"{printed:.10f}" == f"{data['rms_px']:.10f}"


def test_demo(tmp_path, monkeypatch, capsys, no_cache):
    """``jaxcal demo`` calibrates the bundled corners into ./demo_out (calibrate replaced by
    OpenCV's fit: the real solver runs in the subprocess test above)."""
    pytest.importorskip("cv2")
    from _io_helpers import opencv_calibration

    import jaxcal.calib
    import jaxcal.stability.pipeline  # noqa: F401  (binds the real calibrate before it is replaced)
    from jaxcal.io import CornerSet

    def fake_calibrate(obj, img, size, model, *, view_names, **kwargs):
        assert model.name == "opencv5"
        return opencv_calibration(CornerSet(tuple(size), tuple(view_names), tuple(obj), tuple(img)))

    monkeypatch.setattr(jaxcal.calib, "calibrate", fake_calibrate)
    monkeypatch.chdir(tmp_path)
    assert cli.main(["demo", "--no-report"]) == 0
    data = json.loads((tmp_path / "demo_out" / "calibration.json").read_text())
    assert data["rms_px"] == pytest.approx(REF["rms_px"], rel=1e-6)  # OpenCV's fit, passed through
    assert len(data["per_view_rms_px"]) == 13
    out = capsys.readouterr().out
    assert str(CORNERS) in out and "demo_out" in out


# ----------------------------------------------------------------------------- failures


@pytest.fixture
def no_cache(monkeypatch):
    """Keep in-process runs from turning on the persistent cache for the whole test session."""
    monkeypatch.setattr(calibrate_cli, "enable_compilation_cache", lambda *a, **k: None)


def _fails(capsys, argv, status=2):
    assert cli.main(argv) == status
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("jaxcal: error: ")
    assert "Traceback" not in "\n".join(err)
    return err[-1]


def _two_views(tmp_path):
    d = json.loads(CORNERS.read_text())
    d["images"] = d["images"][:2]
    p = tmp_path / "two.json"
    p.write_text(json.dumps(d))
    return p


@pytest.mark.parametrize(
    "case",
    [
        "corrupt",
        "missing",
        "two views",
        "bad model",
        "bad fix",
        "no board",
        "bad board",
        "missing images",
    ],
)
def test_user_errors_exit_2_and_write_nothing(case, tmp_path, capsys, no_cache):
    out = tmp_path / "out"
    bad = tmp_path / "bad.json"
    bad.write_text('{"image_size": [640, 480], "images": [{"file": "a"')
    argv, expect = {
        "corrupt": ([str(bad)], "bad.json: not valid JSON"),
        "missing": ([str(tmp_path / "nope.json")], "no such file"),
        "two views": ([str(_two_views(tmp_path))], "at least 3"),
        "bad model": ([str(CORNERS), "--model", "opencv7"], "model name"),
        "bad fix": ([str(CORNERS), "--fix", "k9"], "k9"),
        "no board": ([str(SET / "images")], "--board"),
        "bad board": ([str(SET / "images"), "--board", "9by6"], "--board"),
        "missing images": ([str(tmp_path / "imgs" / "*.png"), "--board", "9x6"], "matches no file"),
    }[case]
    line = _fails(capsys, ["calibrate", *argv, "--out", str(out)])
    assert expect in line
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]  # no staging left


def test_failed_run_leaves_existing_out_untouched(tmp_path, capsys, no_cache):
    out = tmp_path / "out"
    out.mkdir()
    (out / "calibration.json").write_text('{"old": true}')
    _fails(capsys, ["calibrate", str(_two_views(tmp_path)), "--out", str(out)])
    assert (out / "calibration.json").read_text() == '{"old": true}'
    assert [p.name for p in out.iterdir()] == ["calibration.json"]


def test_out_is_a_file(tmp_path, capsys, no_cache):
    out = tmp_path / "out"
    out.write_text("x")
    line = _fails(capsys, ["calibrate", str(_two_views(tmp_path)), "--out", str(out)])
    assert "not a folder" in line


def test_usage_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["calibrate"])
    assert info.value.code == 2
    with pytest.raises(SystemExit) as info:
        cli.main(["calibrate", str(CORNERS), "--loss", "tukey"])
    assert info.value.code == 2


def test_demo_data_is_found_from_the_package():
    assert calibrate_cli.bundled_data_dir() == REPO / "data"
    assert (calibrate_cli.bundled_data_dir() / calibrate_cli.DEMO_SET / "corners.json").is_file()


def test_parse_helpers():
    assert calibrate_cli.parse_board("9x6") == (9, 6)
    assert calibrate_cli.parse_board("28X17") == (28, 17)
    assert _options.parse_fix("k3, tangential", fit_skew=False) == ("skew", "k3", "tangential")
    assert _options.parse_fix(None, fit_skew=True) == ()


def test_entry_point_declared():
    text = (REPO / "pyproject.toml").read_text()
    assert 'jaxcal = "jaxcal.cli:main"' in text


def test_skipped_images_are_printed(tmp_path, capsys, monkeypatch, no_cache):
    pytest.importorskip("cv2")
    for name in ("left01.jpg", "left02.jpg", "left03.jpg"):
        (tmp_path / name).write_bytes((SET / "images" / name).read_bytes())
    (tmp_path / "broken.jpg").write_bytes(b"not an image")

    def stop(*args, **kwargs):  # the calibration itself is tested above
        raise InputError("stopped before calibrating")

    monkeypatch.setattr(calibrate_cli, "run_calibration", stop)
    assert cli.main(["calibrate", str(tmp_path), "--board", "9x6"]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == "jaxcal: error: stopped before calibrating"
    assert "skipped broken.jpg: unreadable image" in err
    assert "1 image(s) skipped; 3 used" in err


# ----------------------------------------------------------------------------- diagnose, hooks

FOLD_TOL = 1e-4  # exact root vs the reference's 1e-5 radius scan


def test_diagnose_certifies_or_rejects(tmp_path, capsys):
    pytest.importorskip("cv2")
    from _io_helpers import reference_calibration
    from conftest import shared_set

    from jaxcal.io import write_calibration_json

    good, _ = reference_calibration(SET)
    write_calibration_json(tmp_path / "good.json", good)
    assert cli.main(["diagnose", str(tmp_path / "good.json")]) == 0
    out = capsys.readouterr().out
    assert "verdict: certified stable" in out
    fisheye = shared_set("fisheye_gmsl_mono")
    ref = json.loads((fisheye / "opencv_reference.json").read_text())
    checks = ref["calibrations"]["pinhole_default"]["distortion_checks"]
    bad, _ = reference_calibration(fisheye)
    write_calibration_json(tmp_path / "bad.json", bad)
    # the 5-coefficient fit of the fisheye lens cannot reach the image corners
    assert checks["image_corners_reachable_by_monotonic_branch"] is False
    assert cli.main(["diagnose", str(tmp_path / "bad.json")]) == 1
    assert "NOT certified" in capsys.readouterr().out
    status = cli.main(
        [
            "diagnose",
            str(tmp_path / "bad.json"),
            "--r-max",
            "2.2",
            "--json",
            str(tmp_path / "d.json"),
        ]
    )
    assert status == 1
    d = json.loads((tmp_path / "d.json").read_text())
    assert d["certified"] is False
    assert d["fold_over"] == pytest.approx(
        checks["first_radius_where_d(r_d)/dr<=0 (fold-over)"], abs=FOLD_TOL
    )
    line = _fails(capsys, ["diagnose", str(tmp_path / "good.json"), "--constraints", "nope"])
    assert "constraint" in line


def test_calibrate_imports_no_other_command_library(tmp_path, cache):
    """The options of a command are declared when it is parsed and its libraries imported when
    it runs: ``jaxcal calibrate`` (``--help`` too, and a whole calibration with its projection
    uncertainty) imports neither hand-eye, stability, optimistix nor matplotlib. (In the cache
    folder of the subprocess test above, which holds the programs of this calibration.)"""
    corners = BUNDLED_DATA / "opencv_left_chessboard" / "corners.json"
    code = f"""if True:
        import contextlib, sys
        from jaxcal.cli import build_parser, main
        with contextlib.suppress(SystemExit):
            build_parser().parse_args(["calibrate", "--help"])
        assert main(["calibrate", {str(corners)!r}, "--no-report", "--out",
                     {str(tmp_path / "out")!r}]) == 0
        heavy = ("jaxcal.handeye", "jaxcal.stability", "optimistix", "matplotlib")
        print(sorted(m for m in sys.modules if m.startswith(heavy)))"""
    env = dict(os.environ, JAXCAL_CACHE_DIR=str(cache), OPENBLAS_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                          env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "[]"


def test_summary_prints_corners_the_model_cannot_unproject(tmp_path, capsys):
    """A corner whose uncertainty is None (not invertible under the fitted model) is printed as
    such instead of crashing the command after the files are written."""
    from _io_helpers import opencv_calibration

    from jaxcal.io import read_corners

    cs = read_corners(BUNDLED_DATA / "opencv_left_chessboard" / "corners.json")
    cal = opencv_calibration(cs)
    cal.extras["projection_uncertainty_px"] = {"centre": 0.5, "corners": [1.0, None, 2.0, None]}
    calibrate_cli.print_summary(cal, cs, tmp_path, None, False)
    out = capsys.readouterr().out
    assert "corners 1, n/a (not invertible), 2, n/a (not invertible)" in out


def test_not_converged_exits_1_with_the_files_written(tmp_path, capsys, cache):
    """Exit status 1 means the command ran but the result is not trustworthy: a solver stopped
    by its iteration cap writes its files, says why, and exits 1 (as jaxcal batch does)."""
    out = tmp_path / "out"
    corners = str(BUNDLED_DATA / "opencv_left_chessboard" / "corners.json")
    assert cli.main(["calibrate", corners, "--model", "opencv8", "--max-iter", "3",
                     "--no-report", "--out", str(out)]) == 1
    assert "status 'max_steps'" in capsys.readouterr().err
    assert json.loads((out / "calibration.json").read_text())["status"] == "max_steps"


def test_no_traceback_reaches_the_user(capsys):
    """An unexpected error is one line with a hint (status 1), --debug lets it through, Ctrl-C
    is one line (status 130)."""
    import argparse

    from jaxcal.cli import _common

    def broken(args):
        raise ValueError("something inside")

    def interrupted(args):
        raise KeyboardInterrupt

    assert _common.run(broken, argparse.Namespace(debug=False)) == 1
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [
        "jaxcal: error: unexpected ValueError: something inside (rerun with --debug for the "
        "traceback)"]
    with pytest.raises(ValueError, match="something inside"):
        _common.run(broken, argparse.Namespace(debug=True))
    assert _common.run(interrupted, argparse.Namespace(debug=False)) == 130
    assert capsys.readouterr().err.strip() == "jaxcal: interrupted"
    assert cli.build_parser().parse_args(["--debug", "demo"]).debug
