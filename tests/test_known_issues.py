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


def test_cache_loads_compile_for_avx2_exactly_on_avx512_cpus(tmp_path, monkeypatch):
    """``quiet_cache_loads`` (called by ``enable_cache``): AVX2 on an AVX-512 CPU, nothing
    elsewhere, and an ISA the user named is kept."""
    with_512, without = tmp_path / "a", tmp_path / "b"
    with_512.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512bw\n")
    without.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512_fake\n")
    assert _compat.host_has_avx512(str(with_512)) and not _compat.host_has_avx512(str(without))
    assert not _compat.host_has_avx512(str(tmp_path / "missing"))
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    assert not _compat.quiet_cache_loads(str(without)) and os.environ["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false"
    assert _compat.quiet_cache_loads(str(with_512))
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false " + _compat.ISA_FLAG
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=AVX512")
    assert _compat.quiet_cache_loads(str(with_512)) and os.environ["XLA_FLAGS"] == "--xla_cpu_max_isa=AVX512"


WARM = """
import sys
import jax, jax.numpy as jnp
import jaxrt
jaxrt.enable_cache(sys.argv[1])
with jaxrt.CompileCounter() as c:
    x = jnp.linspace(0.0, 1.0, 4096).reshape(64, 64)
    print(float(jax.jit(lambda x: jnp.take(jnp.sin(x) @ x.T, jnp.arange(7), axis=0).sum())(x)))
print(c.hits, c.misses)
"""


def test_a_program_loaded_from_the_cache_logs_no_false_cpu_mismatch(tmp_path):
    """jax-ml/jax#38445: on AVX-512 CPUs XLA:CPU's loader logged two ERROR lines ("Target machine
    feature +prefer-no-gather is not supported ... SIGILL") per program read from the cache.
    Through ``enable_cache``, a second process loads the program and logs none."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    runs = [subprocess.run([sys.executable, "-c", WARM, str(tmp_path)], env=env, capture_output=True, text=True,
                           timeout=300) for _ in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr[-2000:]
    assert runs[0].stdout.splitlines()[0] == runs[1].stdout.splitlines()[0]  # the same value
    counts = [tuple(map(int, r.stdout.splitlines()[-1].split())) for r in runs]  # (hits, misses)
    assert counts[0][0] == 0 and counts[0][1] >= 1 and counts[1] == (counts[0][1], 0), counts  # all loaded
    assert "cpu_aot_loader" not in runs[1].stderr, runs[1].stderr[-2000:]
