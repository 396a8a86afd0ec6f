"""Spheres: ``|x - center| = radius``, outward normal."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._math import dot, safe_sqrt


class Spheres(eqx.Module):
    center: Float[Array, "S 3"]
    radius: Float[Array, " S"]
    material: Int[Array, " S"]

    @property
    def count(self) -> int:
        return int(np.shape(self.radius)[0])


def _roots(center, radius, o, d):
    """Both ray parameters of the hits, from the numerically stable form of the quadratic.

    ``d`` is unit length. The discriminant is ``r^2 - |oc - (oc.d) d|^2`` (the squared
    distance of the chord's midpoint to the surface), which stays accurate far from the
    sphere, where ``b^2 - c`` cancels catastrophically.
    """
    oc = o - center
    b = dot(oc, d)
    perp = oc - b[..., None] * d
    disc = radius * radius - dot(perp, perp)
    s = safe_sqrt(disc)
    return -b - s, -b + s, disc >= 0


def search(spheres: Spheres, o: Float[Array, "N 3"], d: Float[Array, "N 3"], tmin: float):
    """Nearest hit with ``t > tmin`` per ray: ``(t, index, far)``; ``t = inf`` for a miss."""
    t0, t1, ok = _roots(spheres.center[None], spheres.radius[None], o[:, None], d[:, None])
    near = ok & (t0 > tmin)
    far = ok & ~near & (t1 > tmin)
    t = jnp.where(near, t0, jnp.where(far, t1, jnp.inf))
    idx = jnp.argmin(t, axis=1)
    chosen = jnp.arange(t.shape[1])[None, :] == idx[:, None]  # one-hot: no gather to compile
    return jnp.min(t, axis=1), idx, jnp.any(far & chosen, axis=1)


def blocks(spheres: Spheres, o: Float[Array, "N 3"], d: Float[Array, "N 3"], tmin, tmax):
    """Whether a sphere meets the open segment ``(tmin, tmax)`` of each ray: the same roots as
    :func:`search`, with no nearest hit to find (a shadow ray asks only this)."""
    t0, t1, ok = _roots(spheres.center[None], spheres.radius[None], o[:, None], d[:, None])
    lo, hi = jnp.asarray(tmin)[..., None], jnp.asarray(tmax)[..., None]
    inside = lambda t: (t > lo) & (t < hi)
    return jnp.any(ok & (inside(t0) | inside(t1)), axis=1)


def rebuild(spheres: Spheres, idx: Int[Array, " N"], far: Bool[Array, " N"], o, d):
    """Differentiable ``(t, geometric normal)`` of the chosen sphere's chosen root."""
    c = spheres.center[idx]
    r = spheres.radius[idx]
    t0, t1, _ = _roots(c, r, o, d)
    t = jnp.where(far, t1, t0)
    x = o + t[:, None] * d
    n = (x - c) / r[:, None]
    return t, n
