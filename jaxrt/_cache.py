"""The persistent compilation cache, and counters of what a run compiled.

A render or a fit compiles a few large XLA programs (a fit's Jacobian program takes 10-20 s on
two CPU cores) whose shape depends only on the scene's structure and the render settings, not
on the parameter values. JAX's persistent compilation cache keeps the compiled programs on disk,
so a second run of the same render or fit, in a new process, loads them instead of compiling.

The command-line tools (``jaxrt render``, ``fitting fit``, ``fitting demo``; not ``jaxrt bench``,
whose table reports compile times) and the notebooks turn the cache on by default (:func:`enable_cache`); ``JAXRT_NO_CACHE=1``
turns it off. The library leaves the user's JAX configuration alone unless asked:
:func:`enable_cache` turns it on from Python.

Where it lives: ``$JAXRT_CACHE_DIR``, else ``${XDG_CACHE_HOME:-~/.cache}/jaxrt``. Delete the
folder to clear it (entries are keyed by the program, JAX/jaxlib version and XLA flags, so a
stale entry is never used, only left behind).
"""

from __future__ import annotations

import contextlib
import os
import threading
from typing import Optional

import jax

__all__ = ["cache_dir", "enable_cache", "CompileCounter"]


def cache_dir() -> str:
    """The default cache folder: ``$JAXRT_CACHE_DIR``, else ``${XDG_CACHE_HOME:-~/.cache}/jaxrt``."""
    if os.environ.get("JAXRT_CACHE_DIR"):
        return os.path.abspath(os.path.expanduser(os.environ["JAXRT_CACHE_DIR"]))
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(os.path.abspath(base), "jaxrt")


def enable_cache(path: Optional[str] = None) -> Optional[str]:
    """Keep compiled programs in JAX's persistent compilation cache at ``path`` (default
    :func:`cache_dir`; an already set ``jax_compilation_cache_dir`` or ``JAX_COMPILATION_CACHE_DIR``
    wins when ``path`` is not given). Every program is cached, however quick its compile, so a
    second run of the same job compiles nothing. Returns the folder, or ``None`` when it cannot
    be made or ``JAXRT_NO_CACHE`` is set (other than to ``0``): the cache then stays as it was,
    and everything still works.

    Call it before the first render: JAX decides once per process, at the first compile,
    whether the cache is used; a later call resets that decision (public
    ``jax.experimental.compilation_cache`` API).
    """
    if os.environ.get("JAXRT_NO_CACHE", "") not in ("", "0"):
        return None
    current = jax.config.jax_compilation_cache_dir
    folder = path or current or os.environ.get("JAX_COMPILATION_CACHE_DIR") or cache_dir()
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    if folder != current:
        from jax.experimental.compilation_cache import compilation_cache as cc

        cc.reset_cache()  # JAX reads the folder again at the next compile
    return folder


class CompileCounter:
    """Counts XLA compiles, persistent-cache hits and misses, and the time spent tracing,
    lowering and compiling while it is active (``with CompileCounter() as c: ...``), from JAX's
    public ``jax.monitoring`` events. ``c.programs`` lists ``(name, seconds)`` per XLA compile.

    Counters nest and are per thread (events of other threads are not counted).
    """

    _TRACE = "/jax/core/compile/jaxpr_trace_duration"
    _LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
    _COMPILE = "/jax/core/compile/backend_compile_duration"
    _HIT = "/jax/compilation_cache/cache_hits"
    _MISS = "/jax/compilation_cache/cache_misses"
    _active: list["CompileCounter"] = []
    _installed = False
    _lock = threading.Lock()

    def __init__(self):
        self.trace_s = self.lower_s = self.compile_s = 0.0
        self.hits = self.misses = 0
        self.programs: list[tuple[str, float]] = []
        self._thread = threading.get_ident()

    @classmethod
    def _install(cls):
        with cls._lock:
            if cls._installed:
                return
            jax.monitoring.register_event_duration_secs_listener(cls._on_duration)
            jax.monitoring.register_event_listener(cls._on_event)
            cls._installed = True

    @classmethod
    def _mine(cls):
        me = threading.get_ident()
        return [c for c in cls._active if c._thread == me]

    @classmethod
    def _on_duration(cls, event: str, duration: float, **kw):
        for c in cls._mine():
            if event == cls._TRACE:
                c.trace_s += duration
            elif event == cls._LOWER:
                c.lower_s += duration
            elif event == cls._COMPILE:
                c.compile_s += duration
                c.programs.append((str(kw.get("fun_name", "?")), duration))

    @classmethod
    def _on_event(cls, event: str, **kw):
        for c in cls._mine():
            if event == cls._HIT:
                c.hits += 1
            elif event == cls._MISS:
                c.misses += 1

    @property
    def seconds(self) -> float:
        """Tracing, lowering and XLA compiling together."""
        return self.trace_s + self.lower_s + self.compile_s

    def as_dict(self) -> dict:
        return {"trace_s": self.trace_s, "lower_s": self.lower_s, "compile_s": self.compile_s,
                "xla_compiles": self.compiled, "cache_hits": self.hits, "cache_writes": self.misses}

    @property
    def compiled(self) -> int:
        """Programs XLA compiled (not loaded from the persistent cache)."""
        return len(self.programs) - self.hits

    def __enter__(self):
        self._install()
        CompileCounter._active.append(self)
        return self

    def __exit__(self, *exc):
        with contextlib.suppress(ValueError):
            CompileCounter._active.remove(self)
