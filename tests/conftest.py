"""Tests run in float64 (as optimistix's do); float32 checks use ``jax.enable_x64(False)``."""

import gc
import os

import jax
import pytest

jax.config.update("jax_enable_x64", True)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop every compiled program after each test module. Each XLA:CPU executable keeps its
    machine code in memory mappings of its own; the whole suite in one process compiles
    thousands of programs, and without this their mappings pass Linux's default
    ``vm.max_map_count`` (65530), where the next compilation dies with a segmentation fault."""
    yield
    jax.clear_caches()
    gc.collect()


@pytest.fixture
def default_scene_path():
    return os.path.join(ROOT, "jaxrt", "scenes", "default.json")


# Tests of open issues whose implementation was still being finished when the last session
# stopped: marked `wip` (deselected by default, see pyproject.toml; run them with `-m wip`).
# Each entry is removed by the session that closes its issue.
WIP = {
}
WIP_NOTEBOOKS = ()  # notebooks of an open issue, by name prefix (none now)


def pytest_collection_modifyitems(config, items):
    for item in items:
        name = os.path.basename(str(item.fspath))
        if name in WIP or (name == "test_notebooks.py" and any(n in item.nodeid for n in WIP_NOTEBOOKS)):
            item.add_marker(pytest.mark.wip)
