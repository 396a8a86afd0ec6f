"""Spheres: ``|x - center| = radius``, outward normal."""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._math import V3, as_v3, dot, rows, safe_sqrt, scale, select, take
from ._kind import Kind, nearest

UNROLL = 16  # up to this many shapes are tested one after the other (elementwise), more as (N, S) arrays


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
    perp = oc - scale(d, b)
    disc = radius * radius - dot(perp, perp)
    s = safe_sqrt(disc)
    return -b - s, -b + s, disc >= 0


def _pairs(spheres: Spheres, o, d):
    """The roots of every (ray, sphere) pair, ``(N, S)``."""
    c = V3.of(spheres.center)[None]
    d = d.map(lambda a: jnp.broadcast_to(a, o.shape))  # a directional light's shadow rays share one d
    return _roots(c, spheres.radius[None], o[:, None], d[:, None])


def search(spheres: Spheres, o: Float[Array, "N 3"], d: Float[Array, "N 3"], tmin: float):
    """Nearest hit with ``t > tmin`` per ray: ``(t, index, far)``; ``t = inf`` for a miss.
    ``o``, ``d``: :class:`~jaxrt._math.V3` or ``(N, 3)`` arrays."""
    o, d = as_v3(o), as_v3(d)
    if spheres.count <= UNROLL:  # one sphere at a time: every step elementwise over the rays
        c, r = rows(V3.of(spheres.center)), rows(spheres.radius)

        def each(k):
            t0, t1, ok = _roots(c[k], r[k], o, d)
            near = ok & (t0 > tmin)
            far = ok & ~near & (t1 > tmin)
            return select(near, t0, select(far, t1, jnp.inf)), far

        return nearest(each(k) for k in range(spheres.count))
    t0, t1, ok = _pairs(spheres, o, d)
    near = ok & (t0 > tmin)
    far = ok & ~near & (t1 > tmin)
    t = select(near, t0, select(far, t1, jnp.inf))
    idx = jnp.argmin(t, axis=1)
    chosen = jnp.arange(t.shape[1])[None, :] == idx[:, None]  # one-hot: no gather to compile
    return jnp.min(t, axis=1), idx, jnp.any(far & chosen, axis=1)


def blocks(spheres: Spheres, o: Float[Array, "N 3"], d: Float[Array, "N 3"], tmin, tmax):
    """Whether a sphere meets the open segment ``(tmin, tmax)`` of each ray: the same roots as
    :func:`search`, with no nearest hit to find (a shadow ray asks only this)."""
    o, d = as_v3(o), as_v3(d)
    if spheres.count <= UNROLL:
        c, r = rows(V3.of(spheres.center)), rows(spheres.radius)
        inside = lambda t: (t > tmin) & (t < tmax)
        out = None
        for k in range(spheres.count):
            t0, t1, ok = _roots(c[k], r[k], o, d)
            b = ok & (inside(t0) | inside(t1))
            out = b if out is None else out | b
        return out
    t0, t1, ok = _pairs(spheres, o, d)
    lo, hi = jnp.asarray(tmin)[..., None], jnp.asarray(tmax)[..., None]
    inside = lambda t: (t > lo) & (t < hi)
    return jnp.any(ok & (inside(t0) | inside(t1)), axis=1)


def rebuild(spheres: Spheres, idx: Int[Array, " N"], far: Bool[Array, " N"], o, d):
    """Differentiable ``(t, geometric normal)`` of the chosen sphere's chosen root (the normal a
    :class:`~jaxrt._math.V3` where ``o`` is one, else an array)."""
    arrays = not isinstance(o, V3)
    o, d = as_v3(o), as_v3(d)
    c = take(V3.of(spheres.center), idx)
    r = take(spheres.radius, idx)
    t0, t1, _ = _roots(c, r, o, d)
    t = select(far, t1, t0)
    x = o + d * t
    n = (x - c) / r
    return t, (n.stack() if arrays else n)


def probe(spheres: Spheres, idx):
    """A ray that meets sphere ``idx`` head-on, from above its top (its near root, at t = r)."""
    c, r = take(V3.of(spheres.center), idx), take(spheres.radius, idx)
    zero = jnp.zeros_like(r)
    return c + V3(zero, zero, 2.0 * r), V3(zero, zero, zero - 1.0)


def _rebuild(spheres, idx, far, o, d):
    t, n = rebuild(spheres, idx, far, o, d)
    return t, n, n


def _atan2(y, x):
    """``atan2(y, x)``, with finite derivatives at the origin (where it is 0)."""
    ok = (y != 0) | (x != 0)
    return select(ok, jnp.arctan2(select(ok, y, 0.0), select(ok, x, 1.0)), 0.0)


def texcoords(spheres: Spheres, idx, x, ng):
    """``u = 0.5 + atan2(d_x, d_z) / (2 pi)``, ``v = 0.5 + asin(d_y) / pi`` with ``d`` the outward
    unit normal ``ng`` (``(x - center) / radius``): ``v = 1`` at the top (+y), the seam ``u = 0 = 1``
    on the -z side. ``asin(d_y)`` is taken as ``atan2(d_y, |(d_x, d_z)|)``, equal on the sphere
    and with finite derivatives at the poles."""
    u = 0.5 + _atan2(ng.x, ng.z) / (2.0 * math.pi)
    v = 0.5 + _atan2(ng.y, safe_sqrt(ng.x * ng.x + ng.z * ng.z)) / math.pi
    return u, v


KIND = Kind("spheres", lambda a, o, d, tmin, accel: search(a, o, d, tmin),
            lambda a, o, d, tmin, tmax, accel: blocks(a, o, d, tmin, tmax), probe, _rebuild, texcoords)
