"""Incident light at hit points: point lights ``Phi / (4 pi r^2)`` and directional lights ``Phi``.

Split in two as the render is (:mod:`jaxrt._integrator`): the *geometry* of each light at the
points (:func:`rays`: the direction to it, the distance its shadow ray tests, and the factor
that turns its power into ``L_i``), which the trace pass records with the shadow ray's
verdict, and its *power* (a parameter), which the shading pass multiplies in
(:func:`incident`).
"""

from __future__ import annotations

import math
from typing import Iterator, NamedTuple

import jax.numpy as jnp

from ._math import V3, dot, safe_div, safe_sqrt, scale


class LightRay(NamedTuple):
    """One light seen from the points ``x``: ``L_i = power * factor``."""

    path: str  # the parameter path of its power (point) or irradiance (directional)
    l: V3  # unit direction toward the light (a constant for a directional light)
    factor: jnp.ndarray | float  # (N,) ``1 / (4 pi r^2)`` for a point light; 1 for a directional one
    tmax: jnp.ndarray | float  # end of the shadow segment, before the epsilon margin
    directional: bool


class Incident(NamedTuple):
    l: V3 | jnp.ndarray  # (N, 3) unit direction toward the light
    li: V3 | jnp.ndarray  # (N, 3) incident light L_i
    tmax: jnp.ndarray | float  # end of the shadow segment, before the epsilon margin


def point_geometry(position, x):
    """``(l, 1 / (4 pi r^2), r)``, ``l = (position - x) / r``; a light at ``x`` itself gives 0."""
    to = position - x
    r2 = dot(to, to)
    r = safe_sqrt(r2)
    return scale(to, safe_div(1.0, r)), safe_div(1.0, 4.0 * math.pi * r2), r


def point(position, power, x) -> Incident:
    """``l = (position - x) / r``, ``L_i = power / (4 pi r^2)``; a light at ``x`` itself gives 0."""
    l, factor, r = point_geometry(position, x)
    return Incident(l, scale(power, factor), r)


def directional(direction, irradiance, x) -> Incident:
    """``l = direction`` (toward the light, unit), ``L_i = irradiance`` everywhere."""
    if isinstance(x, V3):  # constant components broadcast where they are used
        return Incident(direction, irradiance, jnp.inf)
    l = jnp.broadcast_to(direction, x.shape)
    return Incident(l, jnp.broadcast_to(irradiance, x.shape), jnp.inf)


def rays(lights, x: V3) -> Iterator[LightRay]:
    """Every light of the scene at the points ``x``, point lights first."""
    for k, path in enumerate(lights.point_paths):
        yield LightRay(path, *point_geometry(V3.of(lights.position[k]), x), False)
    for k, path in enumerate(lights.directional_paths):
        yield LightRay(path, V3.of(lights.direction[k]), 1.0, jnp.inf, True)


def directions(lights) -> list:
    """The constant direction of each light that has one (directional lights), ``None`` for the
    others, in the order of :func:`rays`."""
    return [None] * len(lights.point_paths) + [V3.of(lights.direction[k]) for k in range(len(lights.directional_paths))]


def paths(lights) -> tuple[str, ...]:
    """The parameter path of each light's power, in the order of :func:`rays`."""
    return tuple(lights.point_paths) + tuple(lights.directional_paths)
