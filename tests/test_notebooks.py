"""The tutorial notebooks: committed clean and in step with notebooks/_build.py, and each one
executes top to bottom (small images: JAXRT_NOTEBOOK_WIDTH=32) with its figures drawn, no
error, no NaN printed and no numerical warning.

Most of a notebook's time is the compilation of its handful of render programs, which keeps one
core busy; the notebooks therefore run side by side, one kernel per core (at most ``JOBS``). The
executions are marked ``slow``: CI runs them, ``-m "not slow"`` leaves them out locally.
"""

import glob
import importlib.util
import os
import re
from concurrent.futures import ThreadPoolExecutor

import nbclient
import nbformat
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
FOLDER = os.path.normpath(os.path.join(HERE, "..", "notebooks"))
NOTEBOOKS = sorted(glob.glob(os.path.join(FOLDER, "*.ipynb")))
NAMES = [os.path.basename(p) for p in NOTEBOOKS]
JOBS = max(1, min(2, os.cpu_count() or 1))
NAN = re.compile(r"\bnan\b", re.IGNORECASE)
# stderr text that means a numerical problem, not a harmless notice
BAD_STDERR = re.compile(r"RuntimeWarning|invalid value|divide by zero|overflow encountered|\bnan\b", re.IGNORECASE)


def _builder():
    spec = importlib.util.spec_from_file_location("notebooks_build", os.path.join(FOLDER, "_build.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _outputs(book):
    return [o for c in book.cells if c.cell_type == "code" for o in c.get("outputs", [])]


def _execute(path):
    book = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(book, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": os.path.dirname(path)}})
    client.execute()  # raises CellExecutionError (with the cell's traceback) if a cell fails
    return book


@pytest.fixture(scope="module")
def executed(request):
    """The selected notebooks, each executed once (side by side); by name, the future of its executed copy."""
    selected = [item.callspec.params["name"] for item in request.session.items
                if getattr(item, "originalname", None) == "test_notebook_executes"]
    with pytest.MonkeyPatch.context() as mp:  # the kernels inherit the environment when they start
        mp.setenv("JAXRT_NOTEBOOK_WIDTH", "32")
        # the inline backend draws every figure (a plotting error fails the cell) and keeps it as PNG
        mp.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
        with ThreadPoolExecutor(max_workers=JOBS) as pool:
            futures = {name: pool.submit(_execute, os.path.join(FOLDER, name)) for name in selected}
            for f in futures.values():
                f.exception()  # wait for all, inside the patched environment
    return futures


def test_notebooks_are_built_from_the_cell_lists_and_stored_without_outputs(tmp_path):
    builder = _builder()
    assert sorted(builder.NOTEBOOKS) == NAMES
    for built in builder.build(str(tmp_path)):
        committed = os.path.join(FOLDER, os.path.basename(built))
        with open(built, encoding="utf-8") as a, open(committed, encoding="utf-8") as b:
            assert a.read() == b.read(), f"{committed} is stale: run python notebooks/_build.py"
        book = nbformat.read(committed, as_version=4)
        nbformat.validate(book)
        code = [c for c in book.cells if c.cell_type == "code"]
        assert code and all(c.outputs == [] and c.execution_count is None for c in code), committed


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_notebook_executes(name, executed):
    book = executed[name].result()
    outputs = _outputs(book)
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs), "the notebook drew no figure"
    stdout = "".join(o.get("text", "") for o in outputs if o.get("name") == "stdout")
    assert not NAN.search(stdout), "a notebook printed NaN"
    stderr = "".join(o.get("text", "") for o in outputs if o.get("name") == "stderr")
    assert not BAD_STDERR.search(stderr), f"a numerical warning on stderr: {stderr[-2000:]}"
