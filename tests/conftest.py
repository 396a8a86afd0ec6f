"""Tests run in float64 (as optimistix's do); float32 checks use ``jax.enable_x64(False)``."""

import gc
import os
import shutil
import tempfile

import jax
import pytest

import jaxrt  # noqa: F401  first: its known-issue work-arounds set XLA_FLAGS before JAX's backend starts

jax.config.update("jax_enable_x64", True)

# Compiled programs are shared through a persistent compilation cache, one per test run (a fresh
# folder made by the run's first process, inherited by the xdist workers and by every subprocess
# a test starts: CLI runs, notebook kernels, the multi-device check). The suite compiles many of
# the same programs in several places (the bundled scene's renders, after each module's
# ``jax.clear_caches()``); a hit skips only XLA's compile of an identical program under the
# same flags, so what runs is what would have been compiled. Measured: the suite's tests took
# 14 min 9 s with it against 16 min 6-19 s without. ``JAXRT_TEST_CACHE=0`` turns it off; a
# ``JAX_COMPILATION_CACHE_DIR`` already set is used as it is.
CACHE_ENV = {"JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.3", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}


def pytest_configure(config):
    # numpy's OpenBLAS on one thread in every test process (the workers and the subprocesses
    # inherit it): its idle threads spin after each call and take a core from the other worker's
    # compile (fitting.fit limits itself the same way: fitting/_fit.py)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if os.environ.get("JAXRT_TEST_CACHE") == "0":
        # nor the CLIs' own cache (which tests call in-process and in subprocesses): nothing is
        # written under the user's ~/.cache by a test run
        os.environ["JAXRT_NO_CACHE"] = "1"
    if hasattr(config, "workerinput") or os.environ.get("JAXRT_TEST_CACHE") == "0" \
            or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    folder = tempfile.mkdtemp(prefix="jaxrt-tests-xla-cache-")
    config._jaxrt_cache = folder
    os.environ["JAX_COMPILATION_CACHE_DIR"] = folder  # before the workers start: they inherit it
    for k, v in CACHE_ENV.items():
        os.environ.setdefault(k, v)
    # this process read jax's settings at import: set them here too (``-n 0`` runs tests here)
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(os.environ[
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", int(os.environ[
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]))


def pytest_unconfigure(config):
    folder = getattr(config, "_jaxrt_cache", None)
    if folder:
        shutil.rmtree(folder, ignore_errors=True)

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


# The files in the order their tests start, the longest first (measured totals, heaviest first, of
# each run: the README's command and the slow set). ``--dist loadfile`` hands each worker whole
# files in collection order; in alphabetical order a long file (the 4-device check, 5 min) started
# last and ran alone at the end. Largest first keeps the two workers busy to the end. Files not
# named follow in their usual order.
FIRST = {
    "main": ("test_stability.py", "test_passes.py", "test_edge_gradients.py", "test_bvh.py", "test_fitting.py", "test_gradients.py",
             "test_fitting_cli.py", "test_closed_forms.py", "test_extremes.py", "test_tricks.py", "test_textures.py",
             "test_integrator.py", "test_depth.py", "test_meshes.py"),
    "slow": ("test_passes.py", "test_integrator.py", "test_scale_out.py", "test_edge_gradients.py", "test_notebooks.py",
             "test_bench.py", "test_textures.py", "test_bench_fit.py", "test_bvh.py", "test_tricks.py",
             "test_fit_textures.py", "test_stability.py", "test_extremes.py"),
}


def pytest_collection_modifyitems(config, items):
    run = "main" if "not slow" in (config.getoption("markexpr", "") or "") else "slow"
    rank = {name: i for i, name in enumerate(FIRST[run])}
    items.sort(key=lambda item: rank.get(os.path.basename(str(item.fspath)), len(rank)))  # stable: files keep their tests' order
    for item in items:
        name = os.path.basename(str(item.fspath))
        if name in WIP or (name == "test_notebooks.py" and any(n in item.nodeid for n in WIP_NOTEBOOKS)):
            item.add_marker(pytest.mark.wip)
