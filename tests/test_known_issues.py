"""Regression test for the XLA:CPU YNNPACK fusion miscompile of jaxlib 0.10.2 (see pyproject.toml):
a ratio of two last-axis reductions, at a shape where the bad version is wrong on half its rows."""

import os
import subprocess
import sys

import jax
import numpy as np

import jaxrt  # noqa: F401  first, as a user would: its work-arounds set XLA_FLAGS
from jaxrt import _compat

CHECK = """
import jaxrt, jax, numpy as np
rng = np.random.default_rng(0)
x, y = (rng.uniform(1, 2, (1024, 64, 3)).astype(np.float32) for _ in range(2))
a, b = (rng.uniform(1, 2, (64, 3)).astype(np.float32) for _ in range(2))
f = lambda x, y, a, b: (a[None] * x).sum(-1) / (b[None] * y).sum(-1)
got, want = np.asarray(jax.jit(f)(x, y, a, b)), f(x, y, a, b)
print(int((np.abs(got - want) > 1e-5 * np.abs(want)).sum()))
"""


def test_ratio_of_reductions_is_computed_correctly():
    rng = np.random.default_rng(0)
    x, y = (rng.uniform(1, 2, (1024, 64, 3)).astype(np.float32) for _ in range(2))
    a, b = (rng.uniform(1, 2, (64, 3)).astype(np.float32) for _ in range(2))
    f = lambda x, y, a, b: (a[None] * x).sum(-1) / (b[None] * y).sum(-1)
    with jax.enable_x64(False):
        got = np.asarray(jax.jit(f)(x, y, a, b))
    want = f(x, y, a, b)
    bad = np.abs(got - want) > 1e-5 * np.abs(want)
    assert not bad.any(), f"{int(bad.sum())} of {bad.size} wrong (jax {jax.__version__}): the YNNPACK fusion bug is back"


def test_the_work_around_is_set_exactly_where_the_release_needs_it():
    """0.10.1 has neither the bug nor the flag (XLA aborts on an unknown flag); 0.10.2 and newer
    get the flag when jaxrt is imported, before JAX's backend starts."""
    assert not _compat.needs_ynn_flag((0, 10, 1)) and _compat.needs_ynn_flag((0, 10, 2))
    assert _compat._version("0.10.2rc1") == (0, 10, 2) and _compat._version("0.11.0.dev20260101") == (0, 11, 0)
    flags = os.environ.get("XLA_FLAGS", "")
    assert (_compat.YNN_FLAG in flags) == _compat.needs_ynn_flag(), (jax.__version__, flags)


def test_a_fresh_process_that_imports_jaxrt_computes_the_pattern_correctly():
    """As a user runs it: a new process, ``import jaxrt`` first, the user's own XLA_FLAGS kept."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["XLA_FLAGS"] = "--xla_cpu_enable_fast_math=false"
    out = subprocess.run([sys.executable, "-c", CHECK], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "0", f"{out.stdout.strip()} wrong with jax {jax.__version__}"
