"""Output folders never half-written (``jaxcal.io.staging``) and a batch folder written item by item
(``jaxcal.io.batch_folder``): the swap, recovery from each interrupted state, stray clean-up,
signals during the swap, unique output names, resuming."""

import json
import os
import signal
import subprocess
import threading
from pathlib import Path

import pytest

from jaxcal import InputError
from jaxcal.io import batch_folder, staging
from jaxcal.io.batch_folder import SUMMARY, ResultsFolder, check_options, finished, output_names
from jaxcal.io.staging import recover, remove_stray_files, replace_file, staged_output


def _dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def _listing(folder: Path) -> dict[str, str]:
    """Relative path → content of every file under ``folder``."""
    return {
        str(p.relative_to(folder)): p.read_text() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def _leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.rglob("*") if staging.is_staging_name(p.name))


@pytest.fixture
def old_out(tmp_path):
    out = tmp_path / "out"
    (out / "report").mkdir(parents=True)
    (out / "calibration.json").write_text("old")
    (out / "report" / "x.png").write_text("old png")
    (out / "notes.txt").write_text("mine")
    return out


def test_swap_replaces_the_folder_and_carries_other_entries(old_out, tmp_path):
    with staged_output(old_out, drop=("report",)) as tmp:
        assert tmp.parent == tmp_path and staging.is_staging_name(tmp.name)
        assert list(tmp.iterdir()) == []
        (tmp / "calibration.json").write_text("new")
    assert _listing(old_out) == {"calibration.json": "new", "notes.txt": "mine"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    with staged_output(old_out) as tmp:  # without drop: report (absent now) and notes carried
        (tmp / "report").mkdir()
        (tmp / "report" / "y.png").write_text("y")
    assert _listing(old_out) == {"calibration.json": "new", "notes.txt": "mine",
                                 "report/y.png": "y"}


def test_failed_block_leaves_the_folder_as_it_was(old_out, tmp_path):
    before = _listing(old_out)
    with pytest.raises(RuntimeError), staged_output(old_out) as tmp:
        (tmp / "calibration.json").write_text("half")
        raise RuntimeError("boom")
    assert _listing(old_out) == before and _leftovers(tmp_path) == []
    fresh = tmp_path / "a" / "b"
    with pytest.raises(RuntimeError), staged_output(fresh):
        raise RuntimeError("boom")
    assert not fresh.exists() and _leftovers(tmp_path) == []


def test_an_error_names_the_output_path_not_the_staging(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(OSError) as info, staged_output(out) as tmp:
        open(tmp / "missing" / "f.txt", "w")
    assert info.value.filename == str(out / "missing" / "f.txt")


def test_refuses_the_current_folder_and_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for bad in (".", str(tmp_path), str(tmp_path.parent)):
        with pytest.raises(InputError, match="current folder"), staged_output(bad):
            pass
    (tmp_path / "f").write_text("x")
    with pytest.raises(NotADirectoryError), staged_output(tmp_path / "f"):
        pass


def test_a_symlinked_out_keeps_its_link(old_out, tmp_path):
    link = tmp_path / "link"
    link.symlink_to(old_out)
    with staged_output(link) as tmp:
        (tmp / "calibration.json").write_text("via link")
    assert link.is_symlink() and (link / "calibration.json").read_text() == "via link"
    assert (old_out / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize("state", ["between renames", "removing old", "staging", "both"])
def test_recovery_from_each_interrupted_state(old_out, tmp_path, state):
    """What a process killed outright (SIGKILL) leaves, and what the next run makes of it."""
    dead = _dead_pid()
    old = tmp_path / f".out.old-{dead}-00aa"
    new = tmp_path / f".out.new-{dead}-00bb"
    expect = _listing(old_out)
    if state in ("between renames", "both"):  # out → old done, new → out not yet
        old_out.rename(old)
        new.mkdir()
        (new / "calibration.json").write_text("new, complete")
    elif state == "removing old":  # the swap is done, the old folder half removed
        old.mkdir()
        (old / "calibration.json").write_text("older")
    else:  # killed while staging
        new.mkdir()
        (new / "calibration.json").write_text("half")
    if state == "both":
        did = recover(old_out)
        assert any("restored" in d for d in did)
    else:
        with staged_output(old_out) as tmp:  # the next run recovers first, then swaps
            assert _listing(old_out) == expect
            (tmp / "calibration.json").write_text("next run")
        expect["calibration.json"] = "next run"
    assert _listing(old_out) == expect
    assert _leftovers(tmp_path) == []


def test_recovery_leaves_live_processes_alone(old_out, tmp_path):
    live = subprocess.Popen(["sleep", "30"])
    try:
        mine = tmp_path / f".out.new-{live.pid}-00cc"
        mine.mkdir()
        stray = tmp_path / f".out.new-{_dead_pid()}-00dd"
        stray.mkdir()
        other = tmp_path / f".other.new-{_dead_pid()}-00ee"  # another folder's: not ours
        other.mkdir()
        recover(old_out)
        assert mine.exists() and not stray.exists() and other.exists()
    finally:
        live.kill()
        live.wait()


@pytest.fixture
def python_sigint():
    """Python's own SIGINT handler (KeyboardInterrupt), which a pytest-xdist worker, ignoring
    SIGINT, does not have."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, old)


def _signal_soon(sig, delay=0.3):
    timer = threading.Timer(delay, os.kill, (os.getpid(), sig))
    timer.start()
    return timer


def test_a_signal_in_the_swap_window_waits_for_the_swap(old_out, tmp_path, monkeypatch,
                                                        python_sigint):
    monkeypatch.setenv(staging.PAUSE_IN_SWAP_ENV, "1.0")
    timer = _signal_soon(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt), staged_output(old_out) as tmp:
        (tmp / "calibration.json").write_text("new")
    timer.join()
    assert _listing(old_out)["calibration.json"] == "new"  # the complete new folder
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_while_staging_removes_the_staging(old_out, tmp_path, sig, python_sigint):
    before = _listing(old_out)
    timer = _signal_soon(sig, 0.2)
    with pytest.raises((KeyboardInterrupt, SystemExit)) as info, staged_output(old_out) as tmp:
        (tmp / "calibration.json").write_text("half")
        threading.Event().wait(5)
    timer.join()
    if sig == signal.SIGTERM:
        assert info.value.code == 143
    assert _listing(old_out) == before and _leftovers(tmp_path) == []
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # restored


def test_replace_file_and_stray_files(tmp_path):
    path = tmp_path / "f.json"
    replace_file(path, lambda p: p.write_text("1"))
    with pytest.raises(RuntimeError):
        replace_file(path, lambda p: (p.write_text("2"), (_ for _ in ()).throw(RuntimeError())))
    assert path.read_text() == "1" and sorted(os.listdir(tmp_path)) == ["f.json"]
    with pytest.raises(FileNotFoundError) as info:  # the error names the file, not its tmp
        replace_file(tmp_path / "no" / "g.json", lambda p: p.write_text("x"))
    assert info.value.filename == str(tmp_path / "no" / "g.json")
    (tmp_path / f".f.json.tmp-{_dead_pid()}-0a0a").write_text("x")
    (tmp_path / f".f.json.tmp-{os.getppid()}-0b0b").write_text("live")
    assert remove_stray_files(tmp_path) == 1
    assert sorted(os.listdir(tmp_path)) == [f".f.json.tmp-{os.getppid()}-0b0b", "f.json"]


def test_output_names_are_unique_by_construction():
    files = [Path("A/cam.json"), Path("A/cam_2.json"), Path("B/cam.json")]
    assert output_names(files) == ["cam", "cam_2", "cam_3"]
    files = [Path("B/cam.json"), Path("A/cam_2.json"), Path("A/cam.json")]
    assert output_names(files) == ["cam", "cam_2", "cam_3"]
    files = [Path("x/Cam.json"), Path("y/cam.json"), Path("summary.jsonl.json"),
             Path("batch_options.json"), Path("z/corners.json"), Path("z.json")]
    names = output_names(files)
    assert names == ["Cam", "cam_2", "summary.jsonl_2", "batch_options", "z", "z_2"]
    assert not {n.casefold() for n in names} & {SUMMARY, batch_folder.OPTIONS}
    # --resume: names already given are kept, the new ones avoid them
    assert output_names([Path("a/cam.json"), Path("b/cam.json")], {1: "cam"}) == ["cam_2", "cam"]


def test_results_folder_summary_is_consistent_and_resumable(tmp_path):
    out = tmp_path / "out"
    files = [tmp_path / f"cam{i}.json" for i in range(4)]
    opts = {"model": "opencv5", "fix": ["skew"]}
    folder = ResultsFolder(out, opts)
    folder.add({"file": str(files[0]), "name": "cam0", "calibration": None, "status": "empty"})
    folder.close()
    (out / "cam1").mkdir()  # a file written but its line never appended (killed between)
    (out / "cam1" / "calibration.json").write_text("{}")
    line = {"file": str(files[2]), "name": "cam2", "calibration": "cam2/calibration.json"}
    with open(out / SUMMARY, "a") as fh:  # a line naming a file that is missing
        fh.write(json.dumps(line) + "\n")
        fh.write('{"file": "torn')  # a torn last line
    assert set(finished(out, files)) == {0}
    check_options(out, opts)
    with pytest.raises(InputError, match="model"):
        check_options(out, {**opts, "model": "opencv8"})
    folder = ResultsFolder(out, opts)  # reopening cuts the torn line
    folder.close()
    assert (out / SUMMARY).read_text().endswith("}\n")
    assert batch_folder.products(out) == {"cam0", "cam2", SUMMARY, batch_folder.OPTIONS}
