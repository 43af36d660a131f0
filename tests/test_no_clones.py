"""No piece of logic of 10 or more lines stands twice in the package (exact clones).

Each module is reduced to its significant lines (stripped; blank lines, comments, imports and
lines of closing brackets alone left out); every run of :data:`MIN_LINES` consecutive
significant lines is hashed, and a run found in two places (two files, or two places of one
file that do not overlap) fails the test with both locations.
"""

from __future__ import annotations

import re
from collections import defaultdict
from pathlib import Path

import jaxcal

MIN_LINES = 10
_SKIP = re.compile(r"^(#|import |from \S+ import |[)\]}],?:?$|\"\"\"$)")


def significant_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, stripped text) of the lines that carry logic."""
    out = []
    for k, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        s = line.strip()
        if s and not _SKIP.match(s):
            out.append((k, s))
    return out


def clones(files: list[Path], n: int = MIN_LINES) -> list[tuple[str, str]]:
    """Pairs of ``file:line`` where the same ``n`` significant lines start."""
    seen: dict[tuple[str, ...], list[tuple[Path, int, int]]] = defaultdict(list)
    for f in files:
        lines = significant_lines(f)
        for i in range(len(lines) - n + 1):
            seen[tuple(s for _, s in lines[i : i + n])].append((f, i, lines[i][0]))
    pairs = []
    for places in seen.values():
        (f0, i0, l0), *rest = places
        for f, i, line in rest:
            if f != f0 or abs(i - i0) >= n:
                pairs.append((f"{f0}:{l0}", f"{f}:{line}"))
    return pairs


def test_the_detector_finds_a_clone(tmp_path):
    body = "".join(f"    x{i} = f(x{i - 1}, {i})\n" for i in range(1, 13))
    (tmp_path / "a.py").write_text("def a(x0):\n" + body)
    (tmp_path / "b.py").write_text("def b(x0):\n    y = 0\n" + body)
    assert clones([tmp_path / "a.py", tmp_path / "b.py"])
    assert not clones([tmp_path / "a.py"])


def test_no_ten_line_clones_in_the_package():
    files = sorted(Path(jaxcal.__file__).parent.rglob("*.py"))
    found = clones(files)
    assert not found, f"repeated {MIN_LINES}-line runs (first places): {found[:10]}"
