"""Strict JSON text that stays readable: objects one key per line, number arrays on one line."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from jaxcal._errors import InputError

_SCALARS = (str, int, float, bool, type(None))


def _flat(x: Any) -> bool:
    """A list of scalars, or a list of lists of scalars (a matrix or a point array)."""
    if not isinstance(x, list):
        return False
    return all(isinstance(v, _SCALARS) for v in x) or all(
        isinstance(v, list) and all(isinstance(u, _SCALARS) for u in v) for v in x
    )


def dumps(obj: Any, indent: int = 2, _level: int = 0) -> str:
    """``json.dumps`` (``allow_nan=False``) with short arrays inline."""
    pad, inner = " " * (indent * _level), " " * (indent * (_level + 1))
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [
            f"{inner}{json.dumps(str(k))}: {dumps(v, indent, _level + 1)}" for k, v in obj.items()
        ]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(obj, list) and obj and not _flat(obj):
        items = [inner + dumps(v, indent, _level + 1) for v in obj]
        return "[\n" + ",\n".join(items) + "\n" + pad + "]"
    return json.dumps(obj, allow_nan=False, separators=(", ", ": "))


def to_json_value(x: Any) -> Any:
    """``x`` with numpy values turned into Python ones and non-finite floats into ``None``."""
    if isinstance(x, dict):
        return {str(k): to_json_value(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_json_value(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_json_value(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if hasattr(x, "__array__"):  # jax arrays
        return to_json_value(np.asarray(x))
    return x


def read_json_file(path: Path, where: str) -> Any:
    """The parsed JSON of the file ``path``; ``where`` (e.g. ``"corners file x.json"``) starts the
    message of the :class:`jaxcal.InputError` raised when it is missing, a folder, unreadable or
    not JSON."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{where}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{where}: is a directory, expected a JSON file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{where}: cannot be read ({exc})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        msg = f"not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})"
        raise InputError(f"{where}: {msg}") from None
