"""Work-arounds for known bugs of the JAX releases jaxrt supports (``pyproject.toml``: 0.10.1 and 0.10.2).

jaxlib 0.10.2's CPU backend miscompiles a ratio of two last-axis reductions through its YNNPACK
fusion (wrong shadows and mesh images; ``tests/test_known_issues.py`` keeps the reproducer).
Where jaxlib 0.10.2 or newer is installed, :func:`apply` turns that fusion off through
``XLA_FLAGS`` (``--xla_cpu_experimental_ynn_fusion_type=``) before JAX starts its backend: it runs
when ``jaxrt`` is imported. A ``XLA_FLAGS`` that already names the fusion is left as it is. A
program that started JAX's CPU backend before importing jaxrt must set the flag itself (public
JAX cannot tell whether the backend has started, so nothing here can). 0.10.1 has neither the bug nor the flag (XLA rejects unknown flags), so nothing
is set there.
"""

from __future__ import annotations

import os
import re
from importlib import metadata

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type="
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

