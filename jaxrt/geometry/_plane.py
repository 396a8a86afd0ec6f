"""Infinite planes through ``point`` with normal ``normal``."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._math import dot, safe_div


class Planes(eqx.Module):
    point: Float[Array, "P 3"]
    normal: Float[Array, "P 3"]  # unit
    material: Int[Array, " P"]

    @property
    def count(self) -> int:
        return int(np.shape(self.material)[0])


def _t(point, normal, o, d):
    denom = dot(d, normal)
    return safe_div(dot(point - o, normal), denom, jnp.inf), denom


def search(planes: Planes, o: Float[Array, "N 3"], d: Float[Array, "N 3"], tmin: float):
    t, denom = _t(planes.point[None], planes.normal[None], o[:, None], d[:, None])
    t = jnp.where((denom != 0) & (t > tmin), t, jnp.inf)
    return jnp.min(t, axis=1), jnp.argmin(t, axis=1)


def blocks(planes: Planes, o: Float[Array, "N 3"], d: Float[Array, "N 3"], tmin, tmax):
    """Whether a plane meets the open segment ``(tmin, tmax)`` of each ray."""
    t, denom = _t(planes.point[None], planes.normal[None], o[:, None], d[:, None])
    lo, hi = jnp.asarray(tmin)[..., None], jnp.asarray(tmax)[..., None]
    return jnp.any((denom != 0) & (t > lo) & (t < hi), axis=1)


def rebuild(planes: Planes, idx: Int[Array, " N"], o, d):
    n = planes.normal[idx]
    t, _ = _t(planes.point[idx], n, o, d)
    return jnp.where(jnp.isfinite(t), t, 0.0), n
