"""Flat patches ``v0 + u e1 + v e2``: triangles (``u, v >= 0, u + v <= 1``) and quads
(``0 <= u, v <= 1``). Analytic triangles, quads and mesh triangles share this code.

Intersection is Moller-Trumbore. A degenerate (zero-area) patch has a zero determinant for
every ray and is never hit. Shading normals interpolate per-vertex normals with the
barycentrics (flat patches store their face normal at all three vertices).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._math import cross, dot, normalize, safe_div

BLOCK = 64  # patches tested per step of the brute-force scan


class Patches(eqx.Module):
    v0: Float[Array, "T 3"]
    e1: Float[Array, "T 3"]
    e2: Float[Array, "T 3"]
    normals: Float[Array, "T 3 3"]  # shading normal at v0, v0+e1, v0+e2
    quad: Bool[Array, " T"]
    material: Int[Array, " T"]

    @property
    def count(self) -> int:
        return int(np.shape(self.material)[0])


def _mt(v0, e1, e2, o, d):
    """Moller-Trumbore: ``(t, u, v, det)``; ``det == 0`` means the ray is parallel."""
    pvec = cross(d, e2)
    det = dot(e1, pvec)
    inv = safe_div(1.0, det)
    tvec = o - v0
    u = dot(tvec, pvec) * inv
    qvec = cross(tvec, e1)
    v = dot(d, qvec) * inv
    t = dot(e2, qvec) * inv
    return t, u, v, det


def _inside(u, v, quad):
    tri = (u >= 0) & (v >= 0) & (u + v <= 1)
    qd = (u >= 0) & (v >= 0) & (u <= 1) & (v <= 1)
    return jnp.where(quad, qd, tri)


def _search_block(v0, e1, e2, quad, o, d, tmin):
    t, u, v, det = _mt(v0[None], e1[None], e2[None], o[:, None], d[:, None])
    hit = (det != 0) & _inside(u, v, quad[None]) & (t > tmin)
    t = jnp.where(hit, t, jnp.inf)
    idx = jnp.argmin(t, axis=1)
    return jnp.take_along_axis(t, idx[:, None], axis=1)[:, 0], idx


def search(patches: Patches, o: Float[Array, "N 3"], d: Float[Array, "N 3"], tmin: float):
    """Brute force nearest hit ``(t, index)`` with ``t > tmin``; ``t = inf`` for a miss."""
    n = patches.count
    if n <= BLOCK:
        return _search_block(patches.v0, patches.e1, patches.e2, patches.quad, o, d, tmin)
    nb = -(-n // BLOCK)
    pad = nb * BLOCK - n

    def blocks(a):  # zero padding makes degenerate patches, never hit
        a = jnp.concatenate([a, jnp.zeros((pad,) + a.shape[1:], a.dtype)])
        return a.reshape((nb, BLOCK) + a.shape[1:])

    xs = (blocks(patches.v0), blocks(patches.e1), blocks(patches.e2), blocks(patches.quad),
          jnp.arange(nb) * BLOCK)

    def step(carry, x):
        tb, ib = carry
        v0, e1, e2, quad, base = x
        t, i = _search_block(v0, e1, e2, quad, o, d, tmin)
        better = t < tb
        return (jnp.where(better, t, tb), jnp.where(better, (i + base).astype(ib.dtype), ib)), None

    init = (jnp.full(o.shape[:1], jnp.inf, o.dtype), jnp.zeros(o.shape[:1], jnp.int32))
    (tb, ib), _ = jax.lax.scan(step, init, xs)
    return tb, ib


def rebuild(patches: Patches, idx: Int[Array, " N"], o, d):
    """Differentiable ``(t, geometric normal, shading normal)`` of the chosen patch."""
    v0, e1, e2 = patches.v0[idx], patches.e1[idx], patches.e2[idx]
    t, u, v, _ = _mt(v0, e1, e2, o, d)
    ng = normalize(cross(e1, e2))
    nv = patches.normals[idx]
    ns = normalize((1.0 - u - v)[:, None] * nv[:, 0] + u[:, None] * nv[:, 1] + v[:, None] * nv[:, 2])
    ns = jnp.where(dot(ns, ns)[:, None] > 0, ns, ng)
    return t, ng, ns
