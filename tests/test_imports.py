"""The package's import structure: no import cycles (among the modules' top-level imports, and
also counting the imports inside functions), no module importing a higher layer (:data:`LAYERS`),
and ``import jaxcal.report`` stays light (no hand-eye, stability or optimistix).

The imports are read from the source with :mod:`ast` (nothing is imported):
``import jaxcal.a.b``, ``from jaxcal.a import b`` (``b`` a submodule of ``jaxcal.a``, or a name
in it) and relative forms. An import is module-level when it runs on import of the module:
outside every function body and outside ``if TYPE_CHECKING:`` (those count as deferred).
``from jaxcal.a import b`` is an edge to ``jaxcal.a.b`` when that is a module, else to
``jaxcal.a``; the implicit import of parent packages is not an edge (a package's ``__init__``
importing its own submodules, which import each other, is the ordinary layout).
"""

from __future__ import annotations

import ast
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import jaxcal

HEAVY_FOR_REPORT = ("jaxcal.handeye", "jaxcal.stability", "optimistix")
# The layers, lowest first: a module imports only from its own layer or lower ones. The
# package root and its private top-level modules (``jaxcal._*``) are the bottom layer.
LAYERS = (
    ("jaxcal",),
    ("jaxcal.geometry",),
    ("jaxcal.models",),
    ("jaxcal.calib",),
    ("jaxcal.stability", "jaxcal.polyopt", "jaxcal.handeye", "jaxcal.diff", "jaxcal.batch"),
    ("jaxcal.report", "jaxcal.io"),
    ("jaxcal.rig",),
    ("jaxcal.cli", "jaxcal.__main__"),
)


def package_modules() -> dict[str, Path]:
    """``{module name: source file}`` of ``jaxcal`` and every module below it.

    :func:`pkgutil.walk_packages` without its imports: :func:`pkgutil.iter_modules` on each
    package folder, recursively, so a module that fails to import is still read."""
    mods = {}

    def walk(name: str, folder: Path):
        mods[name] = folder / "__init__.py"
        for info in pkgutil.iter_modules([str(folder)], name + "."):
            leaf = info.name.rsplit(".", 1)[1]
            if info.ispkg:
                walk(info.name, folder / leaf)
            else:
                mods[info.name] = folder / f"{leaf}.py"

    walk("jaxcal", Path(jaxcal.__file__).parent)
    return mods


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.Module):
    """``(node, module_level)`` for every ``import``/``from`` statement of the module."""

    def visit(node, top):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                yield child, top
            elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                yield from visit(child, False)
            elif isinstance(child, ast.If) and _is_type_checking(child.test):
                for stmt in child.body:
                    yield from visit(ast.Module(body=[stmt], type_ignores=[]), False)
                for stmt in child.orelse:
                    yield from visit(ast.Module(body=[stmt], type_ignores=[]), top)
            else:
                yield from visit(child, top)

    yield from visit(tree, True)


def import_edges(mods: dict[str, Path]) -> dict[str, dict[str, set[str]]]:
    """``{module: {"module": {targets}, "function": {targets}}}``, targets in ``mods``."""
    edges = {}
    for name, path in mods.items():
        is_pkg = path.name == "__init__.py"
        out = {"module": set(), "function": set()}
        for node, top in _imports(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                if node.level:
                    parts = name.split(".") if is_pkg else name.split(".")[:-1]
                    parts = parts[: len(parts) - (node.level - 1)]
                    base = ".".join(parts + ([node.module] if node.module else []))
                else:
                    base = node.module
                for a in node.names:
                    sub = f"{base}.{a.name}"
                    targets.append(sub if sub in mods else base)
            out["module" if top else "function"].update(t for t in targets if t in mods)
        out["module"].discard(name)
        out["function"].discard(name)
        edges[name] = out
    return edges


def strong_components(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one node (Tarjan, 1972, "Depth-first
    search and linear graph algorithms")."""
    index, low, stack, on_stack, comps = {}, {}, [], set(), []

    def strong(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while not comp or w != v:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
            if len(comp) > 1:
                comps.append(comp)

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return comps


def shortest_cycle(graph: dict[str, set[str]], comp: set[str]) -> list[str]:
    """``[a, ..., a]`` from the smallest node of a component back to itself, breadth first."""
    start = min(comp)
    prev, frontier = {start: None}, [start]
    while frontier and start not in [w for v in frontier for w in graph[v]]:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & comp):
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    last = next(v for v in frontier if start in graph[v])
    path = [start]
    while last is not None:
        path.append(last)
        last = prev[last]
    return path[::-1]


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle through each strongly connected component that has one."""
    return [shortest_cycle(graph, comp) for comp in strong_components(graph)]


def test_cycle_finder_names_a_cycle():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e"}}
    assert find_cycles(g) == [["a", "b", "c", "a"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_level_import_cycles():
    edges = import_edges(package_modules())
    graph = {m: e["module"] for m, e in edges.items()}
    cycles = find_cycles(graph)
    assert not cycles, "module-level import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_no_import_cycles_through_deferred_imports():
    """Also the imports inside functions: a deferred import that closes a cycle (each module
    importing the other when called) hides a dependency loop rather than removing it."""
    edges = import_edges(package_modules())
    graph = {m: e["module"] | e["function"] for m, e in edges.items()}
    cycles = find_cycles(graph)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def layer(module: str) -> int:
    """Index in :data:`LAYERS` of the module's package (``jaxcal`` and ``jaxcal._*``: 0)."""
    parts = module.split(".")
    if len(parts) == 1 or (len(parts) == 2 and parts[1].startswith("_") and parts[1] != "__main__"):
        return 0
    top = ".".join(parts[:2])
    for i, names in enumerate(LAYERS):
        if top in names:
            return i
    raise AssertionError(f"{module}: its package {top} is in no layer of LAYERS")


def test_no_module_imports_a_higher_layer():
    """Deferred (in-function) imports count too: they are dependencies all the same."""
    edges = import_edges(package_modules())
    up = [
        f"{m} -> {t}"
        for m, e in sorted(edges.items())
        for t in sorted(e["module"] | e["function"])
        if layer(t) > layer(m)
    ]
    assert not up, "imports of a higher layer: " + "; ".join(up)


def test_importing_the_report_loads_no_handeye_stability_or_optimistix():
    code = (
        "import sys, jaxcal.report\n"
        f"heavy = {HEAVY_FOR_REPORT!r}\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy or "
        "any(m == h or m.startswith(h + '.') for h in heavy)))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300
    )
    assert out.stdout.strip() == "[]", f"import jaxcal.report loaded {out.stdout.strip()}"


HEAVY_FOR_CALIBRATE = ("equinox", "optimistix", "jaxcal.handeye", "jaxcal.stability",
                       "jaxcal.polyopt", "jaxcal.batch", "jaxcal.rig", "jaxcal.report",
                       "matplotlib", "scipy.linalg._basic", "scipy.sparse", "clarabel")


def test_plain_calibrate_loads_no_heavy_module():
    """``jaxcal calibrate`` without ``--stable`` (and without a report) imports only what it
    runs: its command line parsed and the modules its run imports, none of
    :data:`HEAVY_FOR_CALIBRATE` (each costs start-up time; docs/cli.md, "Start-up")."""
    code = (
        "import sys\n"
        "from jaxcal.cli import build_parser\n"
        "args = build_parser().parse_args(['calibrate', 'c.json', '--model', 'opencv8',"
        " '--no-report'])\n"
        "import jaxcal.calib, jaxcal.calib.problem, jaxcal.io, jaxcal.models\n"
        "import jaxcal.diff.uncertainty\n"
        f"heavy = {HEAVY_FOR_CALIBRATE!r}\n"
        "print(sorted(m for m in sys.modules if any(m == h or m.startswith(h + '.') "
        "for h in heavy)))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300
    )
    assert out.stdout.strip() == "[]", f"jaxcal calibrate loaded {out.stdout.strip()}"


DEFERRED = """
import sys
import jaxcal
print("jax" in sys.modules, "numpy" in sys.modules)
jaxcal._config.setup()
import jax
print(jax.config.jax_enable_x64)
"""


def test_a_command_a_worker_may_serve_imports_no_jax(tmp_path):
    """``jaxcal calibrate`` with a worker's socket in the cache folder imports neither JAX nor
    NumPy with jaxcal (it asks the worker first; ``jaxcal._config.worker_client``), and
    :func:`jaxcal._config.setup` then gives float64 JAX; without the socket, or for another
    command, ``import jaxcal`` imports JAX at once."""
    script = tmp_path / "jaxcal"  # run as the installed script is: sys.argv[0] ends in jaxcal
    script.write_text(DEFERRED)
    env = {**os.environ, "JAXCAL_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("JAXCAL_WORKER", None)

    def run(*argv):
        p = subprocess.run([sys.executable, str(script), *argv], env=env, capture_output=True,
                           text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-2000:]
        return p.stdout.split()

    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / "worker.sock").write_text("")  # only its existence is looked at
    assert run("calibrate", "c.json", "--model", "opencv5") == ["False", "False", "True"]
    assert run("batch", "d") == ["True", "True", "True"]
    (tmp_path / "cache" / "worker.sock").unlink()
    assert run("demo") == ["True", "True", "True"]
