"""Whole-process start-up of the ``jaxcal`` command, against ``import jax`` and an OpenCV script.

What a user meets: the wall time, CPU time and peak memory (``resource.getrusage`` of the
child) of

- ``python -c "import jax"`` (the floor every JAX program pays),
- ``jaxcal calibrate CORNERS --model opencv5 --no-report`` on the bundled chessboard corners,
  with an empty cache folder (first run after install) and then warm (its persistent
  compilation cache and stored exported programs, ``jaxcal._programs``),
- ``jaxcal calibrate-rig`` on the bundled Bumblebee2 pair, empty and warm,
- a short Python script calling ``cv2.calibrateCamera`` on the same corners (when cv2 is
  installed).

Each command runs ``--repeat`` times (warm rows) in fresh processes; the table gives the median
and the excess over ``import jax`` of the same run. ``--json PATH`` writes every measurement.

Usage: ``python benchmarks/bench_cli.py [--repeat N] [--json PATH]``.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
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


def run(argv: list[str], env: dict) -> dict:
    """One child process: wall s, CPU s (user + system), peak RSS MB, exit status."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    p = subprocess.run(argv, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    # ru_maxrss of RUSAGE_CHILDREN is the largest child so far: run the largest last, or
    # read it per child through /usr/bin/time when present
    return {"wall_s": wall, "cpu_s": cpu, "peak_mb": after.ru_maxrss / 1024, "rc": p.returncode,
            "stderr": p.stderr[-400:] if p.returncode else ""}


def peak_mb(argv: list[str], env: dict) -> float | None:
    """Peak RSS of one run by GNU time (None when /usr/bin/time is absent)."""
    if not Path("/usr/bin/time").exists():
        return None
    p = subprocess.run(["/usr/bin/time", "-f", "%M", *argv], env=env, capture_output=True,
                       text=True)
    try:
        return int(p.stderr.strip().splitlines()[-1]) / 1024
    except (ValueError, IndexError):
        return None


def rows(repeat: int) -> list[dict]:
    py = sys.executable
    jaxcal = [py, "-m", "jaxcal"]
    out_dir = Path(tempfile.mkdtemp(prefix="bench_cli_"))
    cases = [
        ("import jax", [py, "-c", "import jax"], False),
        ("jaxcal calibrate opencv5", [*jaxcal, "calibrate", str(CORNERS), "--model", "opencv5",
                                      "--no-report", "--out", str(out_dir / "cal")], True),
        ("jaxcal calibrate-rig (2 cams)", [*jaxcal, "calibrate-rig", "--camera",
                                           f"left={BB / 'corners_left.json'}", "--camera",
                                           f"right={BB / 'corners_right.json'}", "--no-report",
                                           "--out", str(out_dir / "rig")], True),
    ]
    try:
        import cv2  # noqa: F401

        script = out_dir / "cv2_calibrate.py"
        script.write_text(CV2_SCRIPT.format(path=str(CORNERS)))
        cases.append(("python + cv2.calibrateCamera", [py, str(script)], False))
    except ImportError:
        print("cv2 not installed: no OpenCV row")
    results = []
    for name, argv, cached in cases:
        env = dict(os.environ)
        if cached:
            env["JAXCAL_CACHE_DIR"] = str(out_dir / f"cache_{len(results)}")
            cold = run(argv, env)
            results.append({"case": name, "cache": "empty", **cold,
                            "peak_mb": peak_mb(argv, {**env, "JAXCAL_CACHE_DIR":
                                                      str(out_dir / f"cache_p{len(results)}")})})
        warm = [run(argv, env) for _ in range(repeat)]
        results.append({
            "case": name, "cache": "warm" if cached else "-",
            "wall_s": statistics.median(r["wall_s"] for r in warm),
            "cpu_s": statistics.median(r["cpu_s"] for r in warm),
            "peak_mb": peak_mb(argv, env), "rc": max(r["rc"] for r in warm),
            "stderr": next((r["stderr"] for r in warm if r["rc"]), ""),
        })
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    res = rows(a.repeat)
    base = next(r for r in res if r["case"] == "import jax")
    print(f"{'case':32s} {'cache':6s} {'wall s':>7s} {'CPU s':>6s} {'peak MB':>8s} "
          f"{'wall - import jax':>18s} {'rc':>3s}")
    for r in res:
        pk = "-" if r["peak_mb"] is None else f"{r['peak_mb']:.0f}"
        print(f"{r['case']:32s} {r['cache']:6s} {r['wall_s']:7.2f} {r['cpu_s']:6.2f} {pk:>8s} "
              f"{r['wall_s'] - base['wall_s']:18.2f} {r['rc']:3d}")
        if r["stderr"]:
            print("   ", r["stderr"].strip().splitlines()[-1])
    print(f"({platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load {os.getloadavg()[0]:.1f})")
    if a.json:
        a.json.write_text(json.dumps({"rows": res, "load": os.getloadavg()}, indent=2))


if __name__ == "__main__":
    main()
