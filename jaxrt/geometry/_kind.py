"""What the geometry dispatcher (:mod:`jaxrt.geometry`) needs of a kind of surface.

Each kind's own file (``_sphere.py``, ``_plane.py``, ``_patch.py``) defines its ``KIND``; the
dispatcher loops over the kinds a scene has, in :data:`jaxrt.geometry.KIND_ORDER`. A new kind
(a disk, a cylinder) is a new file with a ``KIND`` and one entry in that tuple: the search
result's packing makes room for it (:data:`jaxrt.geometry.KIND_BITS`).
"""

from __future__ import annotations

from typing import Callable, Iterable, NamedTuple

import jax.numpy as jnp

from .._math import select


class Kind(NamedTuple):
    """A kind of surface. Rays are :class:`~jaxrt._math.V3` of ``(N,)`` components (or ``(N, 3)``
    arrays); ``arrays`` is the kind's own pytree (:class:`~jaxrt.geometry.Spheres`, ...), with a
    ``material`` array (one index per primitive) and a ``count``."""

    field: str  # the :class:`~jaxrt.geometry.Geometry` attribute that holds the kind's arrays
    # (arrays, o, d, tmin, accel) -> (t, index, far): the nearest hit with t > tmin (t = inf for
    # none) and, for kinds with two roots, whether it is the far one (else None). Not differentiated.
    search: Callable
    # (arrays, o, d, tmin, tmax, accel) -> bool (N,): whether a primitive meets the open segment
    blocks: Callable
    # (arrays, index) -> (o, d): a ray that meets primitive ``index`` head-on, for the rays that did
    # not choose this kind (the rebuild never computes with garbage)
    probe: Callable
    # (arrays, index, far, o, d) -> (t, geometric normal, shading normal): the hit rebuilt
    # differentiably from the chosen primitive (normals as ``o`` is: V3 or arrays)
    rebuild: Callable
    # (arrays, index, x, ng) -> (u, v): the texture coordinates at hit points ``x`` (V3) of the
    # chosen primitives, ``ng`` their outward geometric normal (the scene format's convention per
    # kind); called only where a scene has textures
    texcoords: Callable


def nearest(per_primitive: Iterable[tuple]):
    """``(t, index, *rest)``: the nearest of the candidates ``(t_k, *rest_k)``, k = 0, 1, ...,
    one primitive at a time (every step elementwise over the rays; ties keep the lower index, as
    ``argmin`` does). ``rest`` (a sphere's far-root flag) follows the chosen candidate."""
    t = index = rest = None
    for k, (tk, *rk) in enumerate(per_primitive):
        if t is None:
            t, index, rest = tk, jnp.zeros(jnp.shape(tk), jnp.int32), rk
            continue
        better = tk < t
        t, index = select(better, tk, t), select(better, k, index)
        rest = [select(better, a, b) for a, b in zip(rk, rest)]
    return (t, index, *rest)
