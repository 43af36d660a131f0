"""A batch's output folder, written item by item: names, ``summary.jsonl``, resuming.

Layout of ``OUT`` (``docs/cli.md``, "Writing `--out`"):

- ``OUT/<name>/calibration.json`` for every item with a result, each written under a temporary
  name and renamed into place (:func:`jaxcal.io.staging.replace_file`) as soon as its chunk of
  items is computed;
- ``OUT/summary.jsonl``: one JSON line per item, appended (flushed and ``fsync``-ed) only after
  the item's file is in place, so a line always names a complete file. Lines come in the order
  the items finished (the input order for a run from scratch); when an input has several lines
  (a ``--resume`` that recomputed it), the last one holds;
- ``OUT/batch_options.json``: the options that change results (model, fixed parameters, LM
  caps, ``--stable``), which ``--resume`` checks against its own.

Names (:func:`output_names`) are decided from the input list before any compute and are unique
by construction, compared without regard to case (a case-insensitive file system would merge
``Cam`` and ``cam``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from jaxcal._errors import InputError
from jaxcal.io.calibration_files import write_calibration_json
from jaxcal.io.staging import append_line, remove_stray_files, replace_file

SUMMARY = "summary.jsonl"
OPTIONS = "batch_options.json"
_RESERVED = (SUMMARY, OPTIONS)


def _base_name(f: Path) -> str:
    return (f.parent.name if f.name == "corners.json" and f.parent.name else f.stem) or "item"


def output_names(files: Sequence[Path], fixed: Mapping[int, str] | None = None) -> list[str]:
    """One output folder name per input, unique by construction.

    The base name is ``X`` for ``X/corners.json``, else the file's stem. Each base goes to the
    first input that has it; later inputs with a taken base get ``<base>_<k>`` with the
    smallest ``k ≥ 2`` not taken by any name (so ``A/cam.json``, ``A/cam_2.json``,
    ``B/cam.json`` give ``cam``, ``cam_2``, ``cam_3``). Names are compared case-folded and never
    equal ``summary.jsonl`` or ``batch_options.json``.

    Args:
      files: the inputs, in their order (the order decides who keeps a base name).
      fixed: input index → name already given (``--resume``: the names in ``summary.jsonl``);
        these are kept and taken first.
    """
    fixed = dict(fixed or {})
    names: list[str | None] = [fixed.get(i) for i in range(len(files))]
    taken = {n.casefold() for n in (*fixed.values(), *_RESERVED)}
    bases = [_base_name(f) for f in files]
    for i, base in enumerate(bases):
        if names[i] is None and base.casefold() not in taken:
            names[i] = base
            taken.add(base.casefold())
    for i, base in enumerate(bases):
        if names[i] is None:
            k = 2
            while f"{base}_{k}".casefold() in taken:
                k += 1
            names[i] = f"{base}_{k}"
            taken.add(names[i].casefold())
    return [str(n) for n in names]


def read_summary(out: str | os.PathLike, strict: bool = True) -> list[dict[str, Any]]:
    """The complete lines of ``OUT/summary.jsonl`` (none if it is missing; a torn last line,
    of a process killed while appending, is left out). A line that is not JSON is an
    ``InputError`` (``strict``) or skipped."""
    path = Path(out) / SUMMARY
    if not path.is_file():
        return []
    lines = []
    for k, text in enumerate(path.read_text(encoding="utf-8").split("\n")[:-1], 1):
        try:
            line = json.loads(text)
        except json.JSONDecodeError:
            if not strict:
                continue
            raise InputError(f"{path}: line {k} is not valid JSON; not a jaxcal batch summary "
                             "(or it was edited)") from None
        if isinstance(line, dict) and "file" in line and "name" in line:
            lines.append(line)
    return lines


def products(out: str | os.PathLike) -> set[str]:
    """The entries of an existing batch folder ``OUT`` that a batch wrote: its summary, its
    options and the item folders its summary names (a new run replaces them as a whole)."""
    return set(_RESERVED) | {str(ln["name"]) for ln in read_summary(out, strict=False)}


def finished(out: str | os.PathLike, files: Sequence[Path]) -> dict[int, dict[str, Any]]:
    """Input index → its summary line, for the inputs of ``files`` already done in ``OUT``.

    An input is done when it has a line (the last one, if several) and the calibration file
    that line names is present (a line without a file is done too: the item had no result).
    Inputs are matched by their resolved path (relative paths against the current folder).
    """
    out = Path(out)
    last = {}
    for line in read_summary(out):
        last[Path(str(line["file"])).resolve()] = line
    done = {}
    for i, f in enumerate(files):
        line = last.get(Path(f).resolve())
        if line is not None and (line.get("calibration") is None
                                 or (out / str(line["calibration"])).is_file()):
            done[i] = line
    return done


def check_options(out: str | os.PathLike, options: Mapping[str, Any]) -> None:
    """Refuse to resume ``OUT`` with options that change results (``InputError`` naming them)."""
    path = Path(out) / OPTIONS
    if not path.is_file():
        return
    try:
        before = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError:
        raise InputError(f"{path}: not valid JSON (not written by jaxcal batch?)") from None
    differ = [f"{k}: {before.get(k)!r} then, {v!r} now" for k, v in options.items()
              if before.get(k) != v]
    if differ:
        raise InputError(f"--resume: {out} was computed with other options ("
                         + "; ".join(differ) + "); rerun without --resume, or with them")


class ResultsFolder:
    """Writes items into ``root`` as they finish (a staging folder, or ``OUT`` itself with
    ``--resume``): calibration file first, then its summary line.

    Opening it removes the temporary files of dead processes, cuts a torn last summary line,
    and writes the options file. ``durable``: each file and line is ``fsync``-ed before the
    next is written (a folder written in place, so that a line names a file on disk even after
    a power loss); a staging folder needs none of it (:func:`jaxcal.io.staged_output` syncs
    every file once, before the swap).
    """

    def __init__(self, root: str | os.PathLike, options: Mapping[str, Any], durable: bool = True):
        self.root = Path(root)
        self.durable = durable
        self.root.mkdir(parents=True, exist_ok=True)
        remove_stray_files(self.root)
        summary = self.root / SUMMARY
        if summary.is_file():
            data = summary.read_bytes()
            cut = data.rfind(b"\n") + 1
            if cut < len(data):
                with open(summary, "r+b") as fh:
                    fh.truncate(cut)
        text = json.dumps(dict(options), indent=2) + "\n"
        replace_file(self.root / OPTIONS, lambda p: p.write_text(text, encoding="utf-8"))
        self._fh = open(summary, "a", encoding="utf-8")  # noqa: SIM115 (closed by close())

    def add(self, line: Mapping[str, Any], calibration: Any = None) -> None:
        """Write one item: ``calibration`` (when it has one) at ``root / line["calibration"]``,
        then ``line`` appended to the summary."""
        if calibration is not None and line.get("calibration"):
            path = self.root / str(line["calibration"])
            path.parent.mkdir(parents=True, exist_ok=True)
            remove_stray_files(path.parent)
            replace_file(path, lambda p: write_calibration_json(p, calibration),
                         durable=self.durable)
        append_line(self._fh, json.dumps(dict(line)), durable=self.durable)

    def close(self) -> None:
        self._fh.close()
