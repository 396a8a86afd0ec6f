"""What the light dispatcher (:mod:`jaxrt.lights`) needs of a kind of light.

Each kind's own file (``_point.py``, ``_directional.py``, ``_area.py``) defines its ``KIND``; the
loader parses a light through the kind its ``type`` names (:data:`jaxrt.lights.REGISTRY`), and
the trace and shading passes loop over a scene's lights asking their kinds. A new kind (a spot
light, a disk emitter) is a new file with a ``KIND`` and one entry in that registry.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import jax.numpy as jnp

from .._math import V3


class Sampling(NamedTuple):
    """How the points of a light are placed at a level's hits."""

    eps: jnp.ndarray  # the ray offset (``render.epsilon``)
    jitter: bool  # points jittered in their cells (the ``stratified`` and ``random`` samplers)
    key: object  # the level's random key (:func:`jaxrt._math.uniform_at` streams)
    sample: jnp.ndarray  # (N,) int32: the global camera sample of each ray


class Points(NamedTuple):
    """A light's points seen from the hits ``x`` (``(N,)`` rays, or ``(N, K)`` for ``K`` points
    per ray): ``L_i = parameter * g``, unoccluded, and its shadow ray ``(eps, tmax - eps)``."""

    l: V3  # unit direction toward each point (a constant V3 for a light at infinity)
    g: jnp.ndarray | float  # the geometric factor (0 where the point gives no light)
    tmax: jnp.ndarray | float  # the distance to the point (inf at infinity)


class Incident(NamedTuple):
    """The light of one point at the points ``x``, its parameter multiplied in."""

    l: V3 | jnp.ndarray  # (N, 3) unit direction toward the light
    li: V3 | jnp.ndarray  # (N, 3) incident light L_i
    tmax: jnp.ndarray | float  # end of the shadow segment, before the epsilon margin


class LightKind(NamedTuple):
    """A kind of light. ``arrays`` is the kind's own pytree (one light's)."""

    name: str  # the scene format's ``type``
    field: str  # the name of its parameter (``lights[i].FIELD``)
    # (reader, light, field, shapes) -> arrays: the light's document validated (errors name
    # ``field``); ``shapes``: per shape of the scene, its faces (:class:`Faces`) or None
    parse: Callable
    # (arrays, x: V3 (N,), sampling: Sampling) -> Points
    points: Callable
    # arrays -> V3 or None: the direction toward the light where it is the same at every point
    direction: Callable
    # (arrays, hit: jaxrt.geometry.Hit, front: bool (N,)) -> bool (N,): the rays that hit its
    # emitting side (``front``: the ray arrives from the side the hit's geometric normal points
    # to); None for lights that no ray sees
    seen: Optional[Callable] = None
    # (arrays, samples) -> arrays: the light with ``samples`` points per face (kinds that have
    # them; None for the others)
    resample: Optional[Callable] = None
    # (arrays, geometry: jaxrt.geometry.Geometry) -> scalar: an upper bound on the geometric factor
    # ``g`` at any surface point of the scene (traced); None where there is none (an area light
    # seen from a surface that touches it). It bounds the radiance a path can still return
    # (``jaxrt._integrator.radiance_bound``).
    reach: Optional[Callable] = None


class Faces(NamedTuple):
    """A shape's flat faces ``v0 + s e1 + t e2`` (quads or triangles) and the indices of its
    patches in the scene's :class:`~jaxrt.geometry.Patches` (``first .. last - 1``)."""

    type: str  # the shape's type
    v0: object  # (F, 3) float64
    e1: object
    e2: object
    quad: object  # (F,) bool
    first: int
    last: int
