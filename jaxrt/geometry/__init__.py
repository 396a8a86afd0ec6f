"""Scene geometry: arrays per primitive kind, a non-differentiable search for the nearest hit,
and a differentiable rebuild of the chosen hit (pbrt's two-stage intersection).

Only the kinds a scene contains are traced: a scene without patches has no triangle code.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name
from jaxtyping import Array, Bool, Float, Int

from .._math import dot
from . import _patch, _plane, _sphere
from ._patch import Patches
from ._plane import Planes
from ._sphere import Spheres

MISS, SPHERE, PLANE, PATCH = 0, 1, 2, 3
SEARCH = "jaxrt.search"  # the name of every intersection search's (non-differentiated) result


class Geometry(eqx.Module):
    """Every surface of a scene; a kind with no primitives is ``None``."""

    spheres: Optional[Spheres]
    planes: Optional[Planes]
    patches: Optional[Patches]


class Hit(NamedTuple):
    """Which surface a ray hits (no gradient)."""

    kind: Int[Array, " N"]
    index: Int[Array, " N"]
    far: Bool[Array, " N"]  # sphere: the far root (the ray starts inside)
    t: Float[Array, " N"]


class Surface(NamedTuple):
    """The differentiable local frame at a hit."""

    t: Float[Array, " N"]
    x: Float[Array, "N 3"]
    ng: Float[Array, "N 3"]  # geometric normal, outward (the shape's outside)
    ns: Float[Array, "N 3"]  # shading normal, not yet turned to the ray
    material: Int[Array, " N"]


def closest_hit(geom: Geometry, o, d, tmin, accel: str = "brute") -> Hit:
    """Nearest surface with ``t > tmin`` along each ray; ``kind == MISS`` where there is none.
    ``accel``: how patches are searched (``_patch.resolve``)."""
    o, d, tmin = jax.lax.stop_gradient((o, d, tmin))
    geom = jax.lax.stop_gradient(geom)
    n = o.shape[0]
    t = jnp.full((n,), jnp.inf, o.dtype)
    kind = jnp.full((n,), MISS, jnp.int32)
    index = jnp.zeros((n,), jnp.int32)
    far = jnp.zeros((n,), bool)
    if geom.spheres is not None:
        ts, i, f = _sphere.search(geom.spheres, o, d, tmin)
        better = ts < t
        t, kind = jnp.where(better, ts, t), jnp.where(better, SPHERE, kind)
        index, far = jnp.where(better, i, index), jnp.where(better, f, far)
    if geom.planes is not None:
        tp, i = _plane.search(geom.planes, o, d, tmin)
        better = tp < t
        t, kind, index = jnp.where(better, tp, t), jnp.where(better, PLANE, kind), jnp.where(better, i, index)
    if geom.patches is not None:
        tt, i = _patch.search(geom.patches, o, d, tmin, accel)
        better = tt < t
        t, kind, index = jnp.where(better, tt, t), jnp.where(better, PATCH, kind), jnp.where(better, i, index)
    # named, so a checkpointed level keeps the search's result for its backward pass instead of
    # searching again (``SEARCH``; ``jaxrt._integrator``)
    return Hit(*checkpoint_name((kind, index.astype(jnp.int32), far & (kind == SPHERE), t), SEARCH))


def occluded(geom: Geometry, o, d, tmin, tmax, accel: str = "brute") -> Bool[Array, " N"]:
    """Whether any surface meets the open segment ``(tmin, tmax)`` of each ray: the same
    intersection tests as :func:`closest_hit`, with no nearest hit to pick (any blocker will do).
    ``tmin`` and ``tmax``: scalars or one per ray."""
    # the search is not differentiated: nothing with a tangent (tmax = the distance to a light moves
    # with the hit point) may reach Embree's pure_callback, which has no JVP
    o, d, tmin, tmax = jax.lax.stop_gradient((o, d, tmin, tmax))
    geom = jax.lax.stop_gradient(geom)
    blocked = jnp.zeros(o.shape[:1], bool)
    if geom.spheres is not None:
        blocked = blocked | _sphere.blocks(geom.spheres, o, d, tmin, tmax)
    if geom.planes is not None:
        blocked = blocked | _plane.blocks(geom.planes, o, d, tmin, tmax)
    if geom.patches is not None:
        blocked = blocked | _patch.occluded(geom.patches, o, d, tmin, tmax, accel)
    return checkpoint_name(blocked, SEARCH)


def _probe(x, n):
    """A ray that meets the surface point ``x`` with normal ``n`` head-on at t = 1."""
    return x + n, -n


def surface(geom: Geometry, hit: Hit, o, d) -> Surface:
    """Rebuild the hit differentiably from the chosen primitive.

    Each kind is evaluated only on the rays that chose it; the others see a probe ray that
    meets that kind's primitive head-on, so no branch computes with garbage (whose NaN or
    inf would poison the gradient through ``where``).
    """
    n = o.shape[0]
    zeros3 = jnp.zeros((n, 3), o.dtype)
    t = jnp.zeros((n,), o.dtype)
    x, ng, ns = zeros3, zeros3, zeros3
    mat = jnp.zeros((n,), jnp.int32)

    def pick(sel, o, d, po, pd):
        s = sel[:, None]
        return jnp.where(s, o, jax.lax.stop_gradient(po)), jnp.where(s, d, jax.lax.stop_gradient(pd))

    if geom.spheres is not None:
        sp = geom.spheres
        sel = hit.kind == SPHERE
        i = jnp.where(sel, hit.index, 0)
        c, r = sp.center[i], sp.radius[i]
        up = jnp.zeros_like(c).at[:, 2].set(1.0)
        oo, dd = pick(sel, o, d, c + 2.0 * r[:, None] * up, -up)
        tk, nk = _sphere.rebuild(sp, i, hit.far & sel, oo, dd)
        t, ng, ns = jnp.where(sel, tk, t), jnp.where(sel[:, None], nk, ng), jnp.where(sel[:, None], nk, ns)
        mat = jnp.where(sel, sp.material[i], mat)
    if geom.planes is not None:
        pl = geom.planes
        sel = hit.kind == PLANE
        i = jnp.where(sel, hit.index, 0)
        oo, dd = pick(sel, o, d, *_probe(pl.point[i], pl.normal[i]))
        tk, nk = _plane.rebuild(pl, i, oo, dd)
        t, ng, ns = jnp.where(sel, tk, t), jnp.where(sel[:, None], nk, ng), jnp.where(sel[:, None], nk, ns)
        mat = jnp.where(sel, pl.material[i], mat)
    if geom.patches is not None:
        pa = geom.patches
        sel = hit.kind == PATCH
        i = jnp.where(sel, hit.index, 0)
        centroid = pa.v0[i] + (pa.e1[i] + pa.e2[i]) / 3.0
        oo, dd = pick(sel, o, d, *_probe(centroid, pa.normals[i, 0]))
        tk, gk, sk = _patch.rebuild(pa, i, oo, dd)
        t, ng, ns = jnp.where(sel, tk, t), jnp.where(sel[:, None], gk, ng), jnp.where(sel[:, None], sk, ns)
        mat = jnp.where(sel, pa.material[i], mat)
    x = o + t[:, None] * d
    return Surface(t, x, ng, ns, mat)


__all__ = ["Geometry", "Spheres", "Planes", "Patches", "Hit", "Surface", "closest_hit", "occluded", "surface",
           "MISS", "SPHERE", "PLANE", "PATCH"]
