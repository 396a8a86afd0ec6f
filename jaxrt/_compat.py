"""Work-arounds for known bugs of the JAX releases jaxrt supports (``pyproject.toml``: 0.10.1 and 0.10.2).

jaxlib 0.10.2's CPU backend miscompiles a ratio of two last-axis reductions through its YNNPACK
fusion (wrong shadows and mesh images; ``tests/test_known_issues.py`` keeps the reproducer).
Where jaxlib 0.10.2 or newer is installed, :func:`apply` turns that fusion off through
``XLA_FLAGS`` (``--xla_cpu_experimental_ynn_fusion_type=``) before JAX starts its backend: it runs
when ``jaxrt`` is imported. A ``XLA_FLAGS`` that already names the fusion is left as it is. A
program that started JAX's CPU backend before importing jaxrt must set the flag itself (public
JAX cannot tell whether the backend has started, so nothing here can). 0.10.1 has neither the bug nor the flag (XLA rejects unknown flags), so nothing
is set there.

Both releases' XLA:CPU, loading a program from the persistent compilation cache on an AVX-512
CPU, logs two ERROR lines per program ("Target machine feature +prefer-no-gather is not supported
on the host machine ... could lead to SIGILL"; jax-ml/jax#38445, openxla/xla#44565): LLVM adds
the tuning attributes ``+prefer-no-gather``/``+prefer-no-scatter`` for such CPUs, and the
loader takes them for CPU features the host lacks. The program was compiled on this machine
and runs right, but a warm ``fitting demo`` printed 42 such lines. :func:`quiet_cache_loads`,
called by :func:`jaxrt.enable_cache`, compiles for AVX2 there (``--xla_cpu_max_isa=AVX2``),
whose programs carry no such attributes. The cost (``python benchmarks/bench_isa.py --rounds 5``,
the bundled scene at 160x120): steady renders 39 against 34 ms, gradients 112 against 107 ms,
compiles 2-4% faster; a warm ``fitting demo`` within the noise. A ``XLA_FLAGS`` that already
names an ISA is left as it is.
"""

from __future__ import annotations

import os
import re
from importlib import metadata

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type="
ISA_FLAG = "--xla_cpu_max_isa=AVX2"
FIRST_BAD = (0, 10, 2)


def _version(text: str) -> tuple[int, ...]:
    """``"0.10.2rc1"`` -> ``(0, 10, 2)``: the leading numbers of a release string."""
    return tuple(int(n) for n in re.findall(r"\d+", re.match(r"[\d.]*", text).group())[:3])


def jaxlib_version() -> tuple[int, ...]:
    try:
        return _version(metadata.version("jaxlib"))
    except metadata.PackageNotFoundError:
        return ()


def needs_ynn_flag(version: tuple[int, ...] | None = None) -> bool:
    """Whether this jaxlib has the YNNPACK fusion miscompile (0.10.2 and newer)."""
    return (jaxlib_version() if version is None else version) >= FIRST_BAD


def apply() -> bool:
    """Set the flag where it is needed; ``True`` when it is (now or already) in ``XLA_FLAGS``."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_experimental_ynn_fusion_type" in flags:
        return True
    if not needs_ynn_flag():
        return False
    os.environ["XLA_FLAGS"] = (flags + " " + YNN_FLAG).strip()
    return True


def host_has_avx512(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether the CPU reports AVX-512 (``avx512f`` among ``/proc/cpuinfo``'s flags); ``False``
    where that file is not there (not Linux) or says nothing of it."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                if line.startswith("flags"):
                    return "avx512f" in line.split()
    except OSError:
        pass
    return False


def quiet_cache_loads(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """On an AVX-512 CPU, compile for AVX2, whose cached programs load without the loader's
    false ERROR lines (see the module's docstring). Takes effect only before JAX starts its CPU
    backend. ``True`` when an ISA is (now or already) named in ``XLA_FLAGS``."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_max_isa" in flags:
        return True
    if not host_has_avx512(cpuinfo):
        return False
    os.environ["XLA_FLAGS"] = (flags + " " + ISA_FLAG).strip()
    return True
