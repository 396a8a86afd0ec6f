"""Directional lights: ``L_i = irradiance`` everywhere, ``l = direction`` (toward the light)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._math import V3
from ._kind import Incident, LightKind, Points


class DirectionalLight(eqx.Module):
    direction: Float[Array, "3"]  # unit, toward the light


def parse(r, light, field, shapes) -> DirectionalLight:
    light = r.object(light, field, ("type", "direction", "irradiance"), required=("direction", "irradiance"))
    return DirectionalLight(r.direction(light["direction"], f"{field}.direction"))


def incident(direction, irradiance, x) -> Incident:
    """``l = direction`` (toward the light, unit), ``L_i = irradiance`` everywhere."""
    if isinstance(x, V3):  # constant components broadcast where they are used
        return Incident(direction, irradiance, jnp.inf)
    l = jnp.broadcast_to(direction, x.shape)
    return Incident(l, jnp.broadcast_to(irradiance, x.shape), jnp.inf)


def points(light: DirectionalLight, x: V3, sampling) -> Points:
    return Points(V3.of(light.direction), 1.0, jnp.inf)


KIND = LightKind("directional", "irradiance", parse, points, lambda light: V3.of(light.direction),
                 reach=lambda light, geom: 1.0)
