"""Execute every notebook in ``notebooks/`` (small sizes) so that none can rot.

The kernel is this interpreter (``sys.executable``), whatever kernelspecs the machine has: the
test writes a throw-away kernelspec into a temporary folder and hands nbclient a kernel manager
that looks only there. So a fresh venv needs ``ipykernel``, ``nbclient`` and ``nbformat`` (the
``dev`` extra) and nothing else: no ``python -m ipykernel install``, and a ``python3`` kernelspec
in ``~/.local/share/jupyter`` that points at another Python cannot shadow the venv's.
The kernel runs with ``JAXCAL_NOTEBOOK_SMALL=1`` (notebooks shrink their sizes) and
``MPLBACKEND=Agg``.

One kernel serves every notebook of the module (a kernel start and the imports of JAX, jaxcal
and matplotlib cost seconds each): before each notebook its namespace is cleared
(``%reset -f``) and its figures closed, so a notebook that uses a name it does not define or
import itself still fails. What a notebook changes in imported modules stays for the next, so
the one that turns JAX's persistent compilation cache on (``rig.ipynb``) runs last.
"""

import json
import pathlib
import sys
import time

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
from jupyter_client.kernelspec import KernelSpecManager  # noqa: E402
from jupyter_client.manager import KernelManager  # noqa: E402

NOTEBOOK_DIR = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
# rig.ipynb last: it enables JAX's persistent compilation cache in the shared kernel
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"), key=lambda p: (p.name == "rig.ipynb", p.name))
CELL_TIMEOUT_S = 120
KERNEL_NAME = "jaxcal-test-python"
# run first in the shared kernel for each notebook: a clean namespace, no figures left open
RESET_CELL = """%reset -f
import sys as _sys
if "matplotlib.pyplot" in _sys.modules:
    _sys.modules["matplotlib.pyplot"].close("all")
del _sys"""


def _kernel_manager(tmp_path: pathlib.Path) -> KernelManager:
    kernels = tmp_path / "kernels"
    spec = kernels / KERNEL_NAME
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(
        json.dumps(
            {
                "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
                "display_name": "jaxcal tests (this interpreter)",
                "language": "python",
            }
        )
    )
    ksm = KernelSpecManager(kernel_dirs=[str(kernels)])
    return KernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=ksm)


def test_there_are_notebooks():
    assert NOTEBOOKS, f"no notebooks in {NOTEBOOK_DIR}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_is_stored_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert not cell.outputs, f"{path.name}: cell {i} has saved outputs (strip them)"
            assert cell.execution_count is None, f"{path.name}: cell {i} has an execution count"


def _start_kernel(km: KernelManager) -> None:
    with pytest.MonkeyPatch.context() as mp:  # the kernel inherits the environment at start
        mp.setenv("JAXCAL_NOTEBOOK_SMALL", "1")
        mp.setenv("MPLBACKEND", "Agg")
        mp.setenv("OPENBLAS_NUM_THREADS", "1")
        km.start_kernel(cwd=str(NOTEBOOK_DIR))


@pytest.fixture(scope="module")
def kernel(tmp_path_factory):
    """One running kernel for the module's notebooks (module docstring)."""
    km = _kernel_manager(tmp_path_factory.mktemp("notebook-kernel"))
    _start_kernel(km)
    try:
        yield km
    finally:
        km.shutdown_kernel(now=True)


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, kernel):
    if not kernel.is_alive():  # an earlier notebook killed it: a fresh one
        kernel.cleanup_resources()
        _start_kernel(kernel)
    nb = nbformat.read(path, as_version=4)
    nb.cells.insert(0, nbformat.v4.new_code_cell(RESET_CELL))
    client = nbclient.NotebookClient(
        nb,
        km=kernel,  # not owned: the client leaves it running
        timeout=CELL_TIMEOUT_S,
        resources={"metadata": {"path": str(path.parent)}},
    )
    start = time.perf_counter()
    try:
        client.execute()  # raises CellExecutionError, with the traceback, if a cell fails
    finally:
        if client.kc is not None:
            client.kc.stop_channels()
    elapsed = time.perf_counter() - start
    errors = [
        out
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.outputs
        if out.output_type == "error"
    ]
    assert not errors
    # times are not asserted (shared CI machines); the budget is < 30 s, see -s output
    print(f"{path.name}: executed in {elapsed:.1f} s (in the shared kernel)")
