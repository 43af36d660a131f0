"""``jaxcal batch``: one calibration.json per input (as ``jaxcal calibrate``), summary.jsonl."""

import argparse
import json

import numpy as np
from test_batch import SIZE, make_item

from jaxcal.calib import calibrate
from jaxcal.cli.batch import SUMMARY, add_batch_arguments, expand_inputs, main_batch, output_names
from jaxcal.io import CornerSet, read_calibration_json, write_corners

EQ_REL = 1e-9


def _corner_set(objs, imgs):
    names = tuple(f"img{i:02d}.png" for i in range(len(objs)))
    return CornerSet(
        image_size=SIZE, names=names, object_points=tuple(objs), image_points=tuple(imgs)
    )


def _run(argv):
    p = argparse.ArgumentParser()
    add_batch_arguments(p)
    return main_batch(p.parse_args(argv))


def test_batch_command_writes_calibrations_and_summary(tmp_path, capsys):
    data = tmp_path / "in"
    (data / "cam_a").mkdir(parents=True)
    # two sizes (cam_b is padded in the batch) with one coarse size for the reference fits, and
    # the padded batch of test_batch_command_stable_reports_certificate (no new compilation)
    good = {"cam_a": make_item(501, 8), "cam_b": make_item(502, 6, n_points=65)}
    write_corners(data / "cam_a" / "corners.json", _corner_set(*good["cam_a"]))
    write_corners(data / "cam_b.json", _corner_set(*good["cam_b"]))
    objs, imgs = make_item(503, 8)
    write_corners(data / "cam_c.json", _corner_set(objs[:2], imgs[:2]))  # 2 views: degenerate
    (data / "cam_d.json").write_text("{not json")
    out = tmp_path / "out"
    rc = _run([str(data), "--out", str(out), "--no-progress", "--round-steps", "5"])
    assert rc == 1  # not every item converged
    lines = [json.loads(s) for s in (out / SUMMARY).read_text().splitlines()]
    by_name = {ln["name"]: ln for ln in lines}
    assert set(by_name) == {"cam_a", "cam_b", "cam_c", "cam_d"}
    assert by_name["cam_c"]["status"] == "degenerate" and by_name["cam_c"]["calibration"] is None
    assert (
        by_name["cam_d"]["status"] == "unreadable"
        and "not valid JSON" in by_name["cam_d"]["message"]
    )
    for name, (o, q) in good.items():
        ln = by_name[name]
        assert ln["status"] == "converged"
        views = [f"img{i:02d}.png" for i in range(len(o))]
        ref = calibrate(o, q, SIZE, "opencv5", view_names=views)
        d, camera = read_calibration_json(out / ln["calibration"])
        assert abs(ln["rms_px"] - ref.rms_px) <= EQ_REL * ref.rms_px
        assert abs(d["rms_px"] - ref.rms_px) <= EQ_REL * ref.rms_px
        np.testing.assert_allclose(np.asarray(camera.K), ref.K, rtol=EQ_REL)
        np.testing.assert_allclose(np.asarray(camera.coeffs), ref.dist_coeffs, rtol=0, atol=EQ_REL)
        expected = json.loads(json.dumps(ref.to_dict(), default=str)).keys() - {"time_s"}
        assert expected <= d.keys()
        assert d["per_view_rms_px"].keys() == ref.to_dict()["per_view_rms_px"].keys()
    printed = capsys.readouterr().out
    assert "calibrations in" in printed and "converged 2" in printed


def test_input_expansion_and_names(tmp_path):
    (tmp_path / "x").mkdir()
    for p in (tmp_path / "x" / "corners.json", tmp_path / "b.json", tmp_path / "x.json"):
        p.write_text("{}")
    files = expand_inputs([str(tmp_path), str(tmp_path / "b.json")])
    assert [f.name for f in files] == ["b.json", "x.json", "corners.json"]
    assert output_names(files) == ["b", "x", "x_2"]


def test_batch_command_stable_reports_certificate(tmp_path):
    data = tmp_path / "in"
    data.mkdir()
    # two items of the sizes of test_batch_command_writes_calibrations_and_summary: the same
    # padded batch, so the fit's programs are compiled once for both tests
    items = {"cam_s": make_item(504, 8), "cam_t": make_item(505, 6, n_points=65)}
    for name, (objs, imgs) in items.items():
        write_corners(data / f"{name}.json", _corner_set(objs, imgs))
    out = tmp_path / "out"
    rc = _run([str(data), "--out", str(out), "--no-progress", "--stable"])
    assert rc == 0
    lines = [json.loads(s) for s in (out / SUMMARY).read_text().splitlines()]
    assert sorted(ln["name"] for ln in lines) == sorted(items)
    for line in lines:
        d, camera = read_calibration_json(out / line["calibration"])
        # a moderate barrel lens: its unconstrained fit is monotonic over the image, so certified
        assert line["certified"] is True and d["stability"]["certified"] is True
        objs, imgs = items[line["name"]]
        ref = calibrate(objs, imgs, SIZE, "opencv5")
        np.testing.assert_allclose(np.asarray(camera.K), ref.K, rtol=EQ_REL)
        assert abs(line["rms_px"] - ref.rms_px) <= EQ_REL * ref.rms_px


def test_batch_command_workers_option_is_checked(tmp_path):
    import pytest

    from jaxcal import InputError
    from jaxcal.batch.workers import available_cores
    from jaxcal.cli.batch import _suggest_workers

    many_cores = len(available_cores()) > 1
    assert _suggest_workers(None, None, 100) == many_cores
    assert not _suggest_workers(2, None, 100) and not _suggest_workers(None, None, 10)

    objs, imgs = make_item(504, 8)
    write_corners(tmp_path / "cam.json", _corner_set(objs, imgs))
    for argv, match in (
        (["--workers", "two"], "--workers"),
        (["--workers", "0"], "--workers"),
        (["--workers", "2", "--devices", "all"], "not with --devices all"),
    ):
        with pytest.raises(InputError, match=match):
            _run([str(tmp_path / "cam.json"), "--out", str(tmp_path / "out"), *argv])


def test_execution_is_chosen_by_the_machine_unless_forced(monkeypatch):
    import pytest

    from jaxcal import InputError
    from jaxcal.batch import workers as worker_pool
    from jaxcal.cli import batch as cli_batch

    p = argparse.ArgumentParser()
    add_batch_arguments(p)

    def choose(argv, n, cores=4, memory=64e9):
        monkeypatch.setattr(worker_pool, "available_cores", lambda: list(range(cores)))
        monkeypatch.setattr(cli_batch, "_available_memory_b", lambda: memory)
        return cli_batch.choose_execution(p.parse_args(["x", *argv]), n)

    # this test process runs on a CPU (the default backend): workers for many items
    assert choose([], 400) == ("workers", 4)
    assert choose([], 40) == ("workers", 2)  # at most one worker per 16 items
    assert choose([], 400, memory=2.5e9) == ("workers", 2)  # one per GB available
    assert choose([], 400, memory=0.5e9) == ("one", None)
    assert choose([], 400, cores=1) == ("one", None)
    assert choose([], cli_batch.AUTO_WORKERS_MIN_ITEMS - 1) == ("one", None)
    # forced
    assert choose(["--workers", "1"], 400) == ("one", None)
    assert choose(["--devices", "one"], 400) == ("one", None)
    assert choose(["--devices", "all"], 400) == ("mesh", None)
    assert choose(["--workers", "3"], 10, cores=1) == ("workers", 3)
    assert choose(["--workers", "auto"], 10, cores=2) == ("workers", 2)
    with pytest.raises(InputError, match="not with --devices all"):
        choose(["--workers", "2", "--devices", "all"], 400)
