"""The persistent compilation cache, and counters of what a run compiled.

A render or a fit compiles a few large XLA programs (a fit's Jacobian program takes 10-20 s on
two CPU cores) whose shape depends only on the scene's structure and the render settings, not
on the parameter values. JAX's persistent compilation cache keeps the compiled programs on disk,
so a second run of the same render or fit, in a new process, loads them instead of compiling.

The command-line tools (``jaxrt render``, ``fitting fit``, ``fitting demo``; not ``jaxrt bench``,
whose table reports compile times) and the notebooks turn the cache on by default (:func:`enable_cache`); ``JAXRT_NO_CACHE=1``
turns it off. The library leaves the user's JAX configuration alone unless asked:
:func:`enable_cache` turns it on from Python.

XLA's output is not all a warm run would redo: tracing and lowering a fit's view program takes
5-6 s of Python. :class:`Stored` keeps a program's lowered form too (``jax.export``, public API)
in the cache folder's ``exported/``, keyed by the program's name and arguments' shapes, the
caller's structural key (a scene's structure and arrays, the render settings), the source of
``jaxrt`` (and of the caller's package), the JAX version and the configuration that changes a
trace; a warm run loads it instead of tracing, and XLA's persistent cache then has its compile.
A program that cannot be exported (a host callback: Embree) runs as it is.

Where it lives: ``$JAXRT_CACHE_DIR``, else ``${XDG_CACHE_HOME:-~/.cache}/jaxrt``. Delete the
folder to clear it (entries are keyed by the program, JAX/jaxlib version and XLA flags, so a
stale entry is never used, only left behind).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import os
import threading
from typing import Any, Callable, Optional

import jax
import numpy as np

from . import _compat

__all__ = ["cache_dir", "enable_cache", "CompileCounter", "Stored"]

_log = logging.getLogger("jaxrt.cache")
_exported_dir: Optional[str] = None  # where Stored keeps lowered programs (set by enable_cache)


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
    ``jax.experimental.compilation_cache`` API). Called before JAX starts its CPU backend on an
    AVX-512 CPU, it also has XLA compile for AVX2 (``jaxrt._compat.quiet_cache_loads``: the
    loader's false ERROR lines on such CPUs), unless ``XLA_FLAGS`` names an ISA.
    """
    global _exported_dir
    if os.environ.get("JAXRT_NO_CACHE", "") not in ("", "0"):
        return None
    current = jax.config.jax_compilation_cache_dir
    folder = path or current or os.environ.get("JAX_COMPILATION_CACHE_DIR") or cache_dir()
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return None
    _compat.quiet_cache_loads()  # before the backend starts: no false loader errors on AVX-512
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    if folder != current:
        from jax.experimental.compilation_cache import compilation_cache as cc

        cc.reset_cache()  # JAX reads the folder again at the next compile
    _exported_dir = os.path.join(folder, "exported")
    return folder


@functools.lru_cache(maxsize=None)
def source_hash(*packages: str) -> str:
    """A digest of the ``.py`` files of the named (imported) packages, so that a stored program
    of an older source is never loaded."""
    import sys

    h = hashlib.sha256()
    for name in packages:
        root = os.path.dirname(os.path.abspath(sys.modules[name].__file__))
        for folder, dirs, files in sorted(os.walk(root)):
            dirs.sort()
            for f in sorted(files):
                if f.endswith(".py"):
                    h.update(os.path.relpath(os.path.join(folder, f), root).encode())
                    with open(os.path.join(folder, f), "rb") as fh:
                        h.update(fh.read())
    return h.hexdigest()


def _environment() -> str:
    """What, besides the source and the arguments, changes a trace."""
    import jaxlib

    flags = sorted((k, v) for k, v in os.environ.items()
                   if k.startswith("JAXRT_") and k not in ("JAXRT_CACHE_DIR", "JAXRT_NO_CACHE"))
    return repr((jax.__version__, jaxlib.__version__, bool(jax.config.jax_enable_x64),
                 str(jax.config.jax_default_matmul_precision), jax.default_backend(), flags))


class Stored:
    """A ``jax.jit`` function whose lowered program is kept on disk between processes
    (``jax.export``), once :func:`enable_cache` is on; without it, the function itself.

    ``key`` must name everything the trace depends on besides the arguments' shapes and dtypes
    and the source of ``packages`` (always ``jaxrt``): the values closed over, the static
    settings. Every call goes through the exported program (the same XLA program cold and warm,
    so the persistent cache serves it); a program that cannot be exported is called as it is.
    Arguments are arrays (a pytree of them); called with tracers (inside another trace), it is
    the function itself.
    """

    def __init__(self, jitted: Callable, name: str, key: str, packages: tuple[str, ...] = ()):
        self.jitted, self.name = jitted, name
        self.key = key
        self.packages = ("jaxrt",) + tuple(p for p in packages if p != "jaxrt")
        self._calls: dict[Any, Callable] = {}

    def __call__(self, *args):
        folder = _exported_dir
        if folder is None or os.environ.get("JAXRT_NO_CACHE", "") not in ("", "0"):
            return self.jitted(*args)
        leaves, treedef = jax.tree_util.tree_flatten(args)
        if any(isinstance(a, jax.core.Tracer) for a in leaves):
            # called inside a trace (a solver that jit-compiles its loss, such as optimistix's
            # L-BFGS): the program is part of the caller's, which the persistent cache keeps
            return self.jitted(*args)
        specs = [jax.ShapeDtypeStruct(np.shape(a), jax.dtypes.canonicalize_dtype(
            a.dtype if hasattr(a, "dtype") else np.result_type(a))) for a in leaves]
        sig = (folder, str(treedef), tuple((s.shape, str(s.dtype)) for s in specs))
        fn = self._calls.get(sig)
        if fn is None:
            fn = self._calls[sig] = self._program(folder, sig, jax.tree_util.tree_unflatten(treedef, specs))
        # as the exported program's arguments, every call alike: a Python scalar, a weak-typed
        # array, or an array placed on the device by an earlier call (committed) next to one that
        # is not, makes ``jit(exported.call)`` compile again (a texture fit compiled its 11 s
        # step program twice: its iterate came back committed)
        device = self._device(leaves)
        leaves = [jax.device_put(a if isinstance(a, jax.Array) and not a.weak_type else np.asarray(a, s.dtype), device)
                  for a, s in zip(leaves, specs)]
        return fn(*jax.tree_util.tree_unflatten(treedef, leaves))

    @staticmethod
    def _device(leaves):
        """The device of the call: that of a committed argument, else the default one."""
        for a in leaves:
            if isinstance(a, jax.Array) and a.committed and len(a.devices()) == 1:
                return next(iter(a.devices()))
        default = jax.config.jax_default_device
        return default if isinstance(default, jax.Device) else jax.devices()[0]

    def _program(self, folder: str, sig, specs) -> Callable:
        digest = hashlib.sha256(repr((self.name, self.key, sig[1:], source_hash(*self.packages),
                                      _environment())).encode()).hexdigest()
        path = os.path.join(folder, f"{self.name}-{digest[:40]}.jaxexport")
        exported = None
        if os.path.exists(path):
            try:
                with open(path, "rb") as f:
                    exported = jax.export.deserialize(bytearray(f.read()))
            except Exception as e:  # a truncated or foreign file: export again
                _log.debug("jaxrt: cannot load %s (%s); exporting again", path, e)
                exported = None
            else:
                jax.monitoring.record_event(CompileCounter._LOADED)
        if exported is None:
            try:
                exported = jax.export.export(self.jitted)(*specs)
                data = exported.serialize()
            except Exception as e:  # host callbacks and the like: no export, the program as it is
                _log.debug("jaxrt: %s is not exported (%s)", self.name, e)
                return self.jitted
            try:
                from .io import atomic_write

                os.makedirs(folder, exist_ok=True)

                def write(tmp):
                    with open(tmp, "wb") as f:
                        f.write(data)

                atomic_write(path, write)  # whole or not at all
                jax.monitoring.record_event(CompileCounter._EXPORTED)
            except OSError as e:
                _log.debug("jaxrt: cannot write %s (%s)", path, e)
        return jax.jit(exported.call)


class CompileCounter:
    """Counts XLA compiles, persistent-cache hits and misses, :class:`Stored` programs loaded
    from disk or exported to it, and the time spent tracing,
    lowering and compiling while it is active (``with CompileCounter() as c: ...``), from JAX's
    public ``jax.monitoring`` events. ``c.programs`` lists ``(name, seconds)`` per XLA compile.

    Counters nest and are per thread (events of other threads are not counted).
    """

    _TRACE = "/jax/core/compile/jaxpr_trace_duration"
    _LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
    _COMPILE = "/jax/core/compile/backend_compile_duration"
    _HIT = "/jax/compilation_cache/cache_hits"
    _LOADED = "/jaxrt/stored/loaded"  # a Stored program read from disk (no trace, no lowering)
    _EXPORTED = "/jaxrt/stored/exported"  # a Stored program traced, lowered and written
    _MISS = "/jax/compilation_cache/cache_misses"
    _active: list["CompileCounter"] = []
    _installed = False
    _lock = threading.Lock()

    def __init__(self):
        self.trace_s = self.lower_s = self.compile_s = 0.0
        self.hits = self.misses = 0
        self.loaded = self.exported = 0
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
            elif event == cls._LOADED:
                c.loaded += 1
            elif event == cls._EXPORTED:
                c.exported += 1

    @property
    def seconds(self) -> float:
        """Tracing, lowering and XLA compiling together."""
        return self.trace_s + self.lower_s + self.compile_s

    def as_dict(self) -> dict:
        return {"trace_s": self.trace_s, "lower_s": self.lower_s, "compile_s": self.compile_s,
                "xla_compiles": self.compiled, "cache_hits": self.hits, "cache_writes": self.misses,
                "programs_loaded": self.loaded, "programs_exported": self.exported}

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
