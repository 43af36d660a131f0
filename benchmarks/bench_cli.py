"""Whole-process start-up of the ``jaxcal`` command, against ``import jax``, mrcal and OpenCV.

What a user meets: the wall time, CPU time (user + system) and peak memory (maximum resident
set, ``os.wait4``'s ``ru_maxrss`` of each child alone) of

- ``python -c "import jax"`` (the floor every JAX program pays),
- ``jaxcal calibrate CORNERS --model opencv5 --no-report`` on the bundled chessboard corners
  (``data/opencv_left_chessboard/corners.json``), with an empty cache folder (first run after
  install) and then warm (its stored compiled programs, ``jaxcal._programs``, and JAX's
  persistent compilation cache); the empty-cache run again with ``JAXCAL_COMPILE_NICE=0``
  (XLA's compiling thread at its normal priority, ``jaxcal._programs._yield_to_codegen``:
  the peak memory without that), before the default one,
- ``jaxcal calibrate-rig`` on the bundled Bumblebee2 pair, empty and warm (``--rig``),
- mrcal's ``mrcal-calibrate-cameras`` on the same corners (``LENSMODEL_OPENCV5``, its outlier
  rejection and board-warp solve; a corners cache written from the JSON file, ``--imagersize``
  so no image is read) when it is found: ``--mrcal PATH``, ``$MRCAL_CALIBRATE_CAMERAS``, the
  ``PATH``, ``.mrcal-venv/bin`` of the repository, or ``/tmp/mrcal-venv/bin`` (mrcal 2.5 needs
  Python 3.12: ``python3.12 -m venv .mrcal-venv && .mrcal-venv/bin/pip install numpy scipy
  && .mrcal-venv/bin/pip install --no-deps mrcal numpysane``),
- a short Python script calling ``cv2.calibrateCamera`` on the same corners (when cv2 is
  installed),
- the same ``jaxcal calibrate`` served by a ``jaxcal worker`` (``jaxcal.cli.worker``, started on
  the warm cache folder: the command sends its command line to it and imports neither JAX nor
  NumPy), with the worker's start as a row of its own; ``same files`` says whether its
  ``calibration.json`` (but the run time) and ``calibration.yaml`` equal the in-process run's
  (``--no-worker`` leaves these rows out).

Each warm row is the median of ``--repeat`` fresh processes, run one at a time; each empty row
is one process with a new cache folder. ``over import jax`` is the row's wall time minus the
``import jax`` row's (same run). On a shared machine wall times follow its load: the load
average is printed, and CPU time is the steadier figure. ``--json PATH`` writes every run.

Usage: ``python benchmarks/bench_cli.py [--repeat N] [--rig] [--mrcal PATH] [--no-worker]
[--json PATH]``.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CORNERS = REPO / "data" / "opencv_left_chessboard" / "corners.json"
BB = REPO / "data" / "stereo_bumblebee2_chess"
CV2_SCRIPT = """
import json, numpy as np, cv2
d = json.load(open({path!r}))
obj = [np.asarray(v["object_points"], np.float32) for v in d["images"]]
img = [np.asarray(v["image_points"], np.float32) for v in d["images"]]
rms, K, D, r, t = cv2.calibrateCamera(obj, img, tuple(d["image_size"]), None, None)
print(rms)
"""


def run(argv: list[str], env: dict, cwd: Path | None = None) -> dict:
    """One child process: wall s, CPU s (user + system), peak RSS MB of that child, status.

    Linux counts in a child's peak the memory of the process it was started from (``vfork``,
    then ``exec``: the kernel keeps the larger high-water mark), so this process imports
    nothing large (about 20 MB): a smaller peak reads as that."""
    with tempfile.TemporaryFile() as err:
        t = time.perf_counter()
        p = subprocess.Popen(argv, env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t
        p.returncode = rc = os.waitstatus_to_exitcode(status)
        err.seek(0)
        tail = err.read().decode(errors="replace")[-400:] if rc else ""
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime,
            "peak_mb": usage.ru_maxrss / 1024, "rc": rc, "stderr": tail}


def find_mrcal(given: str | None) -> str | None:
    """``mrcal-calibrate-cameras``: ``given``, ``$MRCAL_CALIBRATE_CAMERAS``, the ``PATH``,
    ``<repo>/.mrcal-venv/bin`` or ``/tmp/mrcal-venv/bin`` (None when none exists)."""
    for c in (given, os.environ.get("MRCAL_CALIBRATE_CAMERAS"),
              shutil.which("mrcal-calibrate-cameras"),
              REPO / ".mrcal-venv" / "bin" / "mrcal-calibrate-cameras",
              Path("/tmp/mrcal-venv/bin/mrcal-calibrate-cameras")):
        if c and Path(c).is_file():
            return str(c)
    return None


def mrcal_case(exe: str, folder: Path) -> tuple[list[str], Path]:
    """The ``mrcal-calibrate-cameras`` command on the bundled corners (a corners cache written
    from the JSON file, in ``folder``) and the folder to run it in."""
    d = json.loads(CORNERS.read_text())
    lines = ["# filename x y level"]
    for v in d["images"]:
        lines += [f"{v['file']} {x!r} {y!r} 0" for x, y in v["image_points"]]
    (folder / "corners.vnl").write_text("\n".join(lines) + "\n")
    cols, rows = d["pattern_size"]
    stem = Path(d["images"][0]["file"]).suffix
    argv = [exe, "--corners-cache", "corners.vnl", "--lensmodel", "LENSMODEL_OPENCV5",
            "--focal", "530", "--object-spacing", str(d["square_size"]),
            "--object-width-n", str(cols), "--object-height-n", str(rows),
            "--imagersize", *(str(s) for s in d["image_size"]), "--outdir", str(folder),
            f"*{stem}"]
    return argv, folder


def _files(out: Path) -> tuple[str, str] | None:
    """calibration.json with its run time blanked, and calibration.yaml (None when absent)."""
    try:
        text = (out / "calibration.json").read_text()
        return re.sub(r'"time_s": [0-9.e+-]+', '"time_s": 0', text), \
            (out / "calibration.yaml").read_text()
    except OSError:
        return None


def worker_rows(repeat: int, jaxcal: list[str], env: dict, out_dir: Path) -> list[dict]:
    """A worker started on the warm cache of ``env``; ``repeat`` calibrate processes it serves;
    the worker stopped. The rows, with ``same files`` against an in-process run."""
    argv = [*jaxcal, "calibrate", str(CORNERS), "--model", "opencv5", "--no-report"]
    inproc = run([*argv, "--out", str(out_dir / "inproc")], {**env, "JAXCAL_WORKER": "0"})
    start = run([*jaxcal, "worker", "start", "--idle-minutes", "10"], env)
    res = [{"case": "jaxcal worker start (once)", "cache": "warm", **start}]
    if start["rc"] == 0:
        served = [run([*argv, "--out", str(out_dir / "served")], env) for _ in range(repeat)]
        run([*jaxcal, "worker", "stop"], env)
        same = inproc["rc"] == 0 and _files(out_dir / "served") == _files(out_dir / "inproc")
        res.append({
            "case": "jaxcal calibrate via worker", "cache": "warm",
            **{k: statistics.median(r[k] for r in served) for k in ("wall_s", "cpu_s", "peak_mb")},
            "rc": max(r["rc"] for r in served),
            "stderr": next((r["stderr"] for r in served if r["rc"]), ""),
            "runs": served, "same_files": same,
        })
    return res


def rows(repeat: int, rig: bool, mrcal: str | None, worker: bool = True) -> list[dict]:
    py = sys.executable
    jaxcal = [py, "-m", "jaxcal"]
    out_dir = Path(tempfile.mkdtemp(prefix="bench_cli_"))
    cases = [
        ("import jax", [py, "-c", "import jax"], False, None),
        ("jaxcal calibrate opencv5", [*jaxcal, "calibrate", str(CORNERS), "--model", "opencv5",
                                      "--no-report", "--out", str(out_dir / "cal")], True, None),
    ]
    if rig:
        cases.append(("jaxcal calibrate-rig (2 cams)", [
            *jaxcal, "calibrate-rig", "--camera", f"left={BB / 'corners_left.json'}",
            "--camera", f"right={BB / 'corners_right.json'}", "--no-report",
            "--out", str(out_dir / "rig")], True, None))
    if mrcal:
        (out_dir / "mrcal").mkdir()
        argv, cwd = mrcal_case(mrcal, out_dir / "mrcal")
        cases.append(("mrcal-calibrate-cameras OPENCV5", argv, False, cwd))
    else:
        print("mrcal-calibrate-cameras not found (see --mrcal): no mrcal row")
    import importlib.util

    if importlib.util.find_spec("cv2") is not None:  # not imported: see run() on peak memory
        script = out_dir / "cv2_calibrate.py"
        script.write_text(CV2_SCRIPT.format(path=str(CORNERS)))
        cases.append(("python + cv2.calibrateCamera", [py, str(script)], False, None))
    else:
        print("cv2 not installed: no OpenCV row")
    results = []
    for name, argv, cached, cwd in cases:
        env = dict(os.environ)
        if cached:
            if name == "jaxcal calibrate opencv5":
                env0 = {**env, "JAXCAL_CACHE_DIR": str(out_dir / "cache_nice0"),
                        "JAXCAL_COMPILE_NICE": "0"}
                results.append({"case": "calibrate opencv5, nice 0", "cache": "empty",
                                **run(argv, env0, cwd)})
            env["JAXCAL_CACHE_DIR"] = str(out_dir / f"cache_{len(results)}")
            results.append({"case": name, "cache": "empty", **run(argv, env, cwd)})
        warm = [run(argv, env, cwd) for _ in range(repeat)]
        results.append({
            "case": name, "cache": "warm" if cached else "-",
            **{k: statistics.median(r[k] for r in warm) for k in ("wall_s", "cpu_s", "peak_mb")},
            "rc": max(r["rc"] for r in warm),
            "stderr": next((r["stderr"] for r in warm if r["rc"]), ""),
            "runs": warm,
        })
        if worker and name == "jaxcal calibrate opencv5":
            results += worker_rows(repeat, jaxcal, env, out_dir)
    shutil.rmtree(out_dir, ignore_errors=True)
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5, help="fresh processes per warm row")
    ap.add_argument("--rig", action="store_true", help="also time jaxcal calibrate-rig")
    ap.add_argument("--mrcal", help="the mrcal-calibrate-cameras to time")
    ap.add_argument("--no-worker", action="store_true", help="no jaxcal worker rows")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    load0 = os.getloadavg()[0]
    res = rows(a.repeat, a.rig, find_mrcal(a.mrcal), worker=not a.no_worker)
    base = next(r for r in res if r["case"] == "import jax")
    print(f"{'case':32s} {'cache':6s} {'wall s':>7s} {'CPU s':>6s} {'peak MB':>8s} "
          f"{'over import jax':>16s} {'rc':>3s}")
    for r in res:
        print(f"{r['case']:32s} {r['cache']:6s} {r['wall_s']:7.2f} {r['cpu_s']:6.2f} "
              f"{r['peak_mb']:8.0f} {r['wall_s'] - base['wall_s']:16.2f} {r['rc']:3d}")
        if r["stderr"]:
            print("   ", r["stderr"].strip().splitlines()[-1])
        if "same_files" in r:
            print(f"    same files as in process: {'yes' if r['same_files'] else 'NO'}")
    print(f"({platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load {load0:.1f} -> {os.getloadavg()[0]:.1f}; warm rows: median of {a.repeat})")
    if a.json:
        a.json.write_text(json.dumps({"rows": res, "load": [load0, os.getloadavg()[0]]},
                                     indent=2))


if __name__ == "__main__":
    main()
