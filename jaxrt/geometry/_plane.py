"""Infinite planes through ``point`` with normal ``normal``."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._math import V3, as_v3, dot, rows, safe_div, select, take
from ._kind import Kind, nearest
from ._sphere import UNROLL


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


def _each(planes: Planes, o, d):
    """``(t, denom)`` per plane (rays as components), one plane at a time."""
    p, n = rows(V3.of(planes.point)), rows(V3.of(planes.normal))
    return [_t(p[k], n[k], o, d) for k in range(planes.count)]


def search(planes: Planes, o: Float[Array, "N 3"], d: Float[Array, "N 3"], tmin: float):
    o, d = as_v3(o), as_v3(d)
    if planes.count <= UNROLL:
        return nearest((select((denom != 0) & (tk > tmin), tk, jnp.inf),) for tk, denom in _each(planes, o, d))
    d = d.map(lambda a: jnp.broadcast_to(a, o.shape))  # a directional light's shadow rays share one d
    t, denom = _t(V3.of(planes.point)[None], V3.of(planes.normal)[None], o[:, None], d[:, None])
    t = select((denom != 0) & (t > tmin), t, jnp.inf)
    return jnp.min(t, axis=1), jnp.argmin(t, axis=1)


def blocks(planes: Planes, o: Float[Array, "N 3"], d: Float[Array, "N 3"], tmin, tmax):
    """Whether a plane meets the open segment ``(tmin, tmax)`` of each ray."""
    o, d = as_v3(o), as_v3(d)
    if planes.count <= UNROLL:
        out = None
        for t, denom in _each(planes, o, d):
            b = (denom != 0) & (t > tmin) & (t < tmax)
            out = b if out is None else out | b
        return out
    d = d.map(lambda a: jnp.broadcast_to(a, o.shape))  # a directional light's shadow rays share one d
    t, denom = _t(V3.of(planes.point)[None], V3.of(planes.normal)[None], o[:, None], d[:, None])
    lo, hi = jnp.asarray(tmin)[..., None], jnp.asarray(tmax)[..., None]
    return jnp.any((denom != 0) & (t > lo) & (t < hi), axis=1)


def rebuild(planes: Planes, idx: Int[Array, " N"], o, d):
    """Differentiable ``(t, normal)`` (the normal a :class:`~jaxrt._math.V3` where ``o`` is one)."""
    arrays = not isinstance(o, V3)
    o, d = as_v3(o), as_v3(d)
    n = take(V3.of(planes.normal), idx)
    t, _ = _t(take(V3.of(planes.point), idx), n, o, d)
    return select(jnp.isfinite(t), t, 0.0), (n.stack() if arrays else n)


def probe(planes: Planes, idx):
    """A ray that meets plane ``idx`` head-on at t = 1, at its point."""
    x, n = take(V3.of(planes.point), idx), take(V3.of(planes.normal), idx)
    return x + n, -n


def _search(planes, o, d, tmin, accel):
    t, idx = search(planes, o, d, tmin)
    return t, idx, None


def _rebuild(planes, idx, far, o, d):
    t, n = rebuild(planes, idx, o, d)
    return t, n, n


def texcoords(planes, idx, x, ng):
    """A plane takes no texture (the loader refuses a textured material on one): ``(0, 0)``."""
    zero = jnp.zeros_like(x.x)
    return zero, zero


KIND = Kind("planes", _search, lambda a, o, d, tmin, tmax, accel: blocks(a, o, d, tmin, tmax), probe, _rebuild,
            texcoords)
