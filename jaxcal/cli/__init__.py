"""The ``jaxcal`` command (``python -m jaxcal`` too): :func:`main` and the sub-commands' wiring.

One module per command (:mod:`~jaxcal.cli.calibrate` with ``demo``, ``handeye``, ``diagnose``,
``batch``, ``plan_view``, ``convert``, ``worker``), the options several take declared once in
:mod:`~jaxcal.cli._options`, exit statuses and errors in :mod:`~jaxcal.cli._common` (a user
error: one line ``jaxcal: error: ...``, status 2; a failed run: status 1; nothing written to
``--out`` then). A command's module is imported only when that command runs or is parsed, it
imports the libraries it runs inside its functions, and its options are declared only when
that command is parsed: running one command imports no other's module or library.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable, Sequence

import jaxcal
from jaxcal.cli import _common, _options

DEMO_SET = "opencv_left_chessboard"
"""The bundled sample of ``jaxcal demo`` (``data/<DEMO_SET>/corners.json``)."""


def _lazy(module: str, name: str, **kwargs) -> Callable:
    """``jaxcal.cli.<module>.<name>`` (called with ``kwargs`` too), its module imported on the
    first call: running one command imports no other command's module (``jaxcal batch``'s
    imports the whole calibration stack at its top)."""

    def call(*args):
        return getattr(importlib.import_module(f"jaxcal.cli.{module}"), name)(*args, **kwargs)

    call.__name__ = call.__qualname__ = name
    return call


class _CommandParser(argparse.ArgumentParser):
    """A sub-command's parser that declares its options (``declare(parser)``) when first used."""

    def __init__(self, *args, declare=None, **kwargs):
        super().__init__(*args, **kwargs)
        self._declare = declare

    def _declare_options(self) -> None:
        declare, self._declare = self._declare, None
        if declare is not None:
            declare(self)

    def parse_known_args(self, args=None, namespace=None):
        self._declare_options()
        return super().parse_known_args(args, namespace)

    def format_help(self) -> str:
        self._declare_options()
        return super().format_help()


# (name, help, description, declare the options, run): the sub-commands in their help order.
COMMANDS = (
    ("calibrate", "calibrate a camera from a corners file or images",
     "Calibrate a camera from views of a chessboard.",
     _lazy("calibrate", "add_calibrate_arguments"), _lazy("calibrate", "cmd_calibrate")),
    ("calibrate-rig", "calibrate the cameras of a rig jointly (stereo pairs, N cameras)",
     "Calibrate N cameras jointly from views of one chessboard (frames matched by file number).",
     _lazy("calibrate_rig", "add_calibrate_rig_arguments"),
     _lazy("calibrate_rig", "cmd_calibrate_rig")),
    ("demo", "calibrate the bundled OpenCV sample",
     f"Calibrate the bundled sample data/{DEMO_SET}/corners.json.",
     _lazy("calibrate", "add_calibrate_arguments", with_inputs=False),
     _lazy("calibrate", "cmd_demo")),
    ("handeye", "hand-eye calibration (robot poses + camera)", None,
     _lazy("handeye", "add_handeye_arguments"), _lazy("handeye", "main_handeye")),
    ("diagnose", "stability diagnosis of a fitted distortion model", None,
     _lazy("diagnose", "add_diagnose_arguments"), _lazy("diagnose", "main_diagnose")),
    ("batch", "calibrate many cameras in one call (one calibration.json each, summary.jsonl)",
     None, _lazy("batch", "add_batch_arguments"), _lazy("batch", "main_batch")),
    ("plan-view", "the next board pose that most reduces the projection uncertainty", None,
     _lazy("plan_view", "add_plan_view_arguments"), _lazy("plan_view", "main_plan_view")),
    ("convert", "convert a calibration between jaxcal, OpenCV, ROS, mrcal, Kalibr and COLMAP "
     "files", None, _lazy("convert", "add_convert_arguments"), _lazy("convert", "main_convert")),
    ("undistort", "undistorted images of a calibrated camera, with the mask of valid pixels",
     None, _lazy("undistort", "add_undistort_arguments"), _lazy("undistort", "main_undistort")),
    ("compare", "projection difference of two calibrations of one camera, against their "
     "uncertainty", None, _lazy("compare", "add_compare_arguments"),
     _lazy("compare", "main_compare")),
    ("worker", "start, stop or query an optional long-lived process that runs calibrate and "
     "demo for a faster start (off by default)", None,
     _lazy("worker", "add_worker_arguments"), _lazy("worker", "main_worker")),
)


def build_parser() -> argparse.ArgumentParser:
    """The ``jaxcal`` parser with every sub-command of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(
        prog="jaxcal", description="Camera calibration in JAX (float64)."
    )
    parser.add_argument("--version", action="version", version=f"jaxcal {jaxcal.__version__}")
    parser.add_argument("--debug", action="store_true",
                        help="let an unexpected error show its traceback")
    sub = parser.add_subparsers(
        dest="command", metavar="COMMAND", required=True, parser_class=_CommandParser
    )
    for name, help_text, description, declare, run in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=description, declare=declare)
        _options.add_strict(p)
        p.set_defaults(func=run)
    return parser


PREFETCHING = ("calibrate", "demo", "calibrate-rig")
"""The commands whose compiled programs are stored (``jaxcal._programs``) and prefetched."""


def prefetch_programs(argv: Sequence[str]) -> None:
    """For a command of :data:`PREFETCHING`, start loading (in a background thread) the stored
    programs that its last run with the same models used, before its modules are imported
    (:func:`jaxcal._programs.prefetch`; the tag is the command and its ``--model`` values)."""
    words = [a for a in argv if not a.startswith("-")]
    if not words or words[0] not in PREFETCHING:
        return
    models = [v.split("=", 1)[1] for v in argv if v.startswith("--model=")]
    models += [argv[i + 1] for i, v in enumerate(argv[:-1]) if v == "--model"]
    from jaxcal import _config, _programs

    _programs.prefetch(os.path.join(_config.cache_folder(), "exported"),
                       " ".join([words[0], *(models or ["opencv5"])]))


def via_worker(argv: Sequence[str]) -> int | None:
    """The exit status of ``argv`` run by a ``jaxcal worker`` (:mod:`jaxcal.cli.worker`), or
    ``None`` to run it in this process: a command that a worker does not run, no worker's
    socket in the cache folder (one stat), ``JAXCAL_WORKER=0``, or a worker that did not run it
    (then a line on stderr says why)."""
    from jaxcal import _config

    words = [a for a in argv if not a.startswith("-")]
    if not words or words[0] not in _config.WORKER_COMMANDS or \
            os.environ.get("JAXCAL_WORKER", "") == "0" or \
            not os.path.exists(os.path.join(_config.cache_folder(), "worker.sock")):
        return None
    from jaxcal.cli import _worker_client

    return _worker_client.request(list(argv))


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 failed run, 2 user error).

    A ``jaxcal calibrate|demo`` process that a worker may serve has not imported JAX yet
    (:func:`jaxcal._config.worker_client`): it does, with float64 on, only when it runs the
    command itself."""
    from jaxcal import _config

    argv = sys.argv[1:] if argv is None else list(argv)
    status = via_worker(argv)
    if status is not None:
        return status
    _config.setup()
    prefetch_programs(argv)
    args = build_parser().parse_args(argv)
    return _common.run(args.func, args)
