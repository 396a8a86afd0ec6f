"""Point lights: ``L_i = power / (4 pi r^2)``, ``l = (position - x) / r``."""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._math import V3, dot, safe_div, safe_sqrt, scale
from ..geometry import nearest
from ._kind import Incident, LightKind, Points


class PointLight(eqx.Module):
    position: Float[Array, "3"]


def parse(r, light, field, shapes) -> PointLight:
    light = r.object(light, field, ("type", "position", "power"), required=("position", "power"))
    return PointLight(r.vector(light["position"], f"{field}.position"))


def geometry(position, x):
    """``(l, 1 / (4 pi r^2), r)``, ``l = (position - x) / r``; a light at ``x`` itself gives 0."""
    to = position - x
    r2 = dot(to, to)
    r = safe_sqrt(r2)
    return scale(to, safe_div(1.0, r)), safe_div(1.0, 4.0 * math.pi * r2), r


def incident(position, power, x) -> Incident:
    """``l = (position - x) / r``, ``L_i = power / (4 pi r^2)``; a light at ``x`` itself gives 0."""
    l, factor, r = geometry(position, x)
    return Incident(l, scale(power, factor), r)


def points(light: PointLight, x: V3, sampling) -> Points:
    return Points(*geometry(V3.of(light.position), x))


def reach(light: PointLight, geom):
    """``1 / (4 pi d^2)``, ``d`` the distance from the light to the nearest surface (a bound)."""
    d = nearest(geom, light.position)
    return safe_div(1.0, 4.0 * math.pi * d * d, jnp.inf)


KIND = LightKind("point", "power", parse, points, lambda light: None, reach=reach)
