"""Tools built on :mod:`jaxrt` and :mod:`fitting`: the speed/accuracy bench (``jaxrt bench``) and
the bridge to Mitsuba 3 that the cross-checks and benchmarks use.

The layers import downwards only: ``jaxrt`` (the renderer) <- ``fitting`` (the solvers) <-
``jaxrt_tools``.
"""
