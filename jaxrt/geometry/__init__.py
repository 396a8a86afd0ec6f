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
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._math import V3, as_v3, select, take, where
from .._tricks import computed
from . import _patch, _plane, _sphere
from ._patch import Patches
from ._plane import Planes
from ._sphere import Spheres

KIND_ORDER = (_sphere.KIND, _plane.KIND, _patch.KIND)  # searched in this order (ties keep the first)
MISS = 0  # a kind's code is its position in KIND_ORDER plus one
SPHERE, PLANE, PATCH = range(1, len(KIND_ORDER) + 1)
KINDS = tuple(range(len(KIND_ORDER) + 1))  # MISS and every kind; a new kind in KIND_ORDER makes room below
KIND_BITS = max(1, (len(KINDS) - 1).bit_length())  # the low bits of a packed search result (_pack)
FAR_BIT = 1 << KIND_BITS  # the next bit: the sphere's far root
INDEX_SHIFT = KIND_BITS + 1  # the index above them
INDEX_SCALE = 1 << INDEX_SHIFT
MAX_INDEX = (2**31 - 1) // INDEX_SCALE  # the largest primitive index of a kind that packs into int32
SEARCH = "jaxrt.search"  # the name of every intersection search's (non-differentiated) result


class Geometry(eqx.Module):
    """Every surface of a scene; a kind with no primitives is ``None``."""

    spheres: Optional[Spheres]
    planes: Optional[Planes]
    patches: Optional[Patches]


class Hit(NamedTuple):
    """Which surface a ray hits (no gradient); where it hits is :class:`Surface`."""

    kind: Int[Array, " N"]
    index: Int[Array, " N"]
    far: Bool[Array, " N"]  # sphere: the far root (the ray starts inside)


class Surface(NamedTuple):
    """The differentiable local frame at a hit."""

    t: Float[Array, " N"]
    x: V3  # (N,) components
    ng: V3  # geometric normal, outward (the shape's outside)
    ns: V3  # shading normal, not yet turned to the ray
    material: Int[Array, " N"]
    uv: Optional[tuple] = None  # ``(u, v)``, each (N,): texture coordinates, where asked for


def closest_hit(geom: Geometry, o, d, tmin, accel: str = "brute", tmax=None) -> Hit:
    """Nearest surface with ``t > tmin`` along each ray; ``kind == MISS`` where there is none,
    or where the nearest is farther than ``tmax`` (the scene's ``far``: ``jaxrt._scene.FAR``).
    ``accel``: how patches are searched (``_patch.resolve``)."""
    o, d, tmin, tmax = jax.lax.stop_gradient((as_v3(o), as_v3(d), tmin, tmax))
    geom = jax.lax.stop_gradient(geom)
    # computed into memory (``computed``): each consumer would otherwise recompute the whole
    # search; named, so a checkpointed level keeps the search's result for its backward pass
    # instead of searching again (``SEARCH``; ``jaxrt._integrator``)
    code = checkpoint_name(computed(lambda g, o, d, tmin, tmax: _pack(*_closest(g, o, d, tmin, tmax, accel)),
                                    geom, o, d, tmin, tmax), SEARCH)
    return _unpack(code)


def _pack(kind, index, far):
    """The search's result as one integer per ray, ``INDEX_SCALE * index + FAR_BIT * far + kind``
    (``8 * index + 4 * far + kind`` for the four kinds; indices up to ``MAX_INDEX``): XLA CPU computes each output of a fusion in a loop of its own, which runs the
    whole search again for each (measured, against a kind, an index, a far flag and the
    distance: the mirror scene's forward render 0.87x the time at spp 16, 0.91x at spp 4,
    glass 0.96x, diffuse 0.96x). The rebuild (:func:`surface`) recomputes the distance,
    differentiably."""
    return index * INDEX_SCALE + jnp.where(far, FAR_BIT, 0) + kind


def _unpack(code) -> Hit:
    return Hit(code & (FAR_BIT - 1), code >> INDEX_SHIFT, (code & FAR_BIT) != 0)


def _full(o: V3, d: V3):
    """``o`` and ``d`` broadcast to one shape (the camera rays share one origin, of shape
    ``(1,)``: given to a conditional as it is, it would be written out for every ray)."""
    shape = jnp.broadcast_shapes(o.shape, d.shape)
    full = lambda v: v.map(lambda c: jnp.broadcast_to(c, shape))
    return full(o), d if d.shape == shape else full(d)


def _present(geom: Geometry):
    """``(code, kind, arrays)`` of each kind the scene has, in :data:`KIND_ORDER`."""
    for code, kind in enumerate(KIND_ORDER, 1):
        arrays = getattr(geom, kind.field)
        if arrays is not None:
            yield code, kind, arrays


def _closest(geom: Geometry, o: V3, d: V3, tmin, tmax, accel: str):
    o, d = _full(o, d)
    n = o.shape[0]
    t = jnp.full((n,), jnp.inf, o.dtype)
    kind = jnp.full((n,), MISS, jnp.int32)
    index = jnp.zeros((n,), jnp.int32)
    far = jnp.zeros((n,), bool)
    for code, k, arrays in _present(geom):
        tk, i, f = k.search(arrays, o, d, tmin, accel)
        better = tk < t  # ties keep the kind searched first
        t, kind, index = select(better, tk, t), select(better, code, kind), select(better, i, index)
        far = select(better, f, far) if f is not None else far & ~better
    if tmax is not None:
        kind = select(t > tmax, MISS, kind)
    return kind, index.astype(jnp.int32), far


def occluded(geom: Geometry, o, d, tmin, tmax, accel: str = "brute") -> Bool[Array, " N"]:
    """Whether any surface meets the open segment ``(tmin, tmax)`` of each ray: the same
    intersection tests as :func:`closest_hit`, with no nearest hit to pick (any blocker will do).
    ``tmin`` and ``tmax``: scalars or one per ray."""
    # the search is not differentiated: nothing with a tangent (tmax = the distance to a light moves
    # with the hit point) may reach Embree's pure_callback, which has no JVP
    o, d, tmin, tmax = jax.lax.stop_gradient((as_v3(o), as_v3(d), tmin, tmax))
    geom = jax.lax.stop_gradient(geom)
    return checkpoint_name(computed(lambda *a: _blocked(*a, accel), geom, o, d, tmin, tmax), SEARCH)


def _blocked(geom: Geometry, o: V3, d: V3, tmin, tmax, accel: str):
    blocked = jnp.zeros(o.shape[:1], bool)
    for _, k, arrays in _present(geom):
        blocked = blocked | k.blocks(arrays, o, d, tmin, tmax, accel)
    return blocked


def surface(geom: Geometry, hit: Hit, o, d, texcoords: bool = False) -> Surface:
    """Rebuild the hit differentiably from the chosen primitive; with ``texcoords``, its texture
    coordinates too (``Surface.uv``; only scenes with textures ask, the others trace no UV code).

    Each kind is evaluated only on the rays that chose it; the others see a probe ray that
    meets that kind's primitive head-on, so no branch computes with garbage (whose NaN or
    inf would poison the gradient through ``where``).
    """
    # computed into memory once (``computed``): every shading term reads the frame
    return computed(lambda g, h, o, d: _surface(g, h, o, d, texcoords), geom, hit, as_v3(o), as_v3(d))


def _surface(geom: Geometry, hit: Hit, o: V3, d: V3, texcoords: bool = False) -> Surface:
    o, d = _full(o, d)
    n = o.shape[0]
    t = jnp.zeros((n,), o.dtype)
    ng = ns = V3(t, t, t)
    mat = jnp.zeros((n,), jnp.int32)
    first = True

    def pick(sel, o, d, po, pd):
        return where(sel, o, jax.lax.stop_gradient(po)), where(sel, d, jax.lax.stop_gradient(pd))

    uv = None

    def put(sel, tk, gk, sk, mk, uvk):
        nonlocal t, ng, ns, mat, uv, first
        if first:  # the first kind fills every slot (the others overwrite theirs)
            t, ng, ns, mat, uv, first = tk, gk, sk, mk, uvk, False
        else:
            t, ng, ns, mat = select(sel, tk, t), where(sel, gk, ng), where(sel, sk, ns), select(sel, mk, mat)
            if uvk is not None:
                uv = tuple(select(sel, a, b) for a, b in zip(uvk, uv))

    for code, k, arrays in _present(geom):
        sel = hit.kind == code
        i = select(sel, hit.index, 0)
        oo, dd = pick(sel, o, d, *k.probe(arrays, i))
        tk, gk, sk = k.rebuild(arrays, i, hit.far & sel, oo, dd)
        # the texture coordinates at the kind's own hit point (the probe's, for the other rays)
        uvk = k.texcoords(arrays, i, oo + dd * tk, gk) if texcoords else None
        put(sel, tk, gk, sk, take(arrays.material, i), uvk)
    if texcoords and uv is None:  # no shapes
        uv = (t, t)
    x = o + d * t
    return Surface(t, x, ng, ns, mat, uv)


def sealed(geom: Geometry, margin: float) -> tuple[bool, ...]:
    """Per sphere: no other surface comes nearer its centre than ``radius - margin`` (host
    arrays; a shape that only touches it, like a floor it rests on, leaves it sealed).

    Inside a sealed sphere every chord ends on the sphere itself, at the angle of incidence it
    started with (the two ends of a chord make equal angles with the radii), so a ray that meets
    total internal reflection there meets it again at every later hit, for ever
    (``Plan.traps``)."""
    sph = geom.spheres
    if sph is None:
        return ()
    c, r = np.asarray(sph.center, np.float64), np.asarray(sph.radius, np.float64)
    reach = r - margin  # a surface nearer the centre than this enters the sphere
    near = np.zeros(len(r), bool)
    if len(r) > 1:  # the nearest point of another sphere's surface is |distance - its radius| away
        gap = np.abs(np.linalg.norm(c[:, None] - c[None], axis=-1) - r[None])
        np.fill_diagonal(gap, np.inf)
        near |= np.any(gap < reach[:, None], axis=1)
    if geom.planes is not None:
        pt, nn = np.asarray(geom.planes.point, np.float64), np.asarray(geom.planes.normal, np.float64)
        dist = np.abs(np.einsum("spk,pk->sp", c[:, None] - pt[None], nn))
        near |= np.any(dist < reach[:, None], axis=1)
    if geom.patches is not None:
        pa = geom.patches
        v0, e1, e2 = (np.asarray(a, np.float64) for a in (pa.v0, pa.e1, pa.e2))
        quad = np.asarray(pa.quad, bool)[:, None]
        corners = np.stack([v0, v0 + e1, v0 + e2, np.where(quad, v0 + e1 + e2, v0)], axis=1)
        lo, hi = corners.min(axis=1), corners.max(axis=1)  # each patch's bounding box
        for s in range(len(r)):  # the box's nearest point to the centre (a patch is no nearer)
            d = np.linalg.norm(np.clip(c[s], lo, hi) - c[s], axis=1)
            near[s] |= bool(np.any(d < reach[s]))
    return tuple(bool(x) for x in ~near)


def nearest(geom: Geometry, p) -> jnp.ndarray:
    """A lower bound on the distance from the point ``p`` (3,) to every surface of ``geom``
    (traced arrays): exact for spheres and planes, a patch's bounding box for patches; ``inf``
    without shapes."""
    p = jnp.asarray(p)
    out = jnp.asarray(jnp.inf, p.dtype)
    if geom.spheres is not None:
        c, r = jnp.asarray(geom.spheres.center), jnp.asarray(geom.spheres.radius)
        out = jnp.minimum(out, jnp.min(jnp.abs(jnp.linalg.norm(c - p, axis=-1) - r)))
    if geom.planes is not None:
        pt, nn = jnp.asarray(geom.planes.point), jnp.asarray(geom.planes.normal)
        out = jnp.minimum(out, jnp.min(jnp.abs(jnp.sum((p - pt) * nn, axis=-1))))
    if geom.patches is not None:
        pa = geom.patches
        v0, e1, e2 = jnp.asarray(pa.v0), jnp.asarray(pa.e1), jnp.asarray(pa.e2)
        far = jnp.where(jnp.asarray(pa.quad)[:, None], v0 + e1 + e2, v0)
        corners = jnp.stack([v0, v0 + e1, v0 + e2, far], axis=1)
        lo, hi = corners.min(axis=1), corners.max(axis=1)
        out = jnp.minimum(out, jnp.min(jnp.linalg.norm(jnp.clip(p, lo, hi) - p, axis=-1)))
    return out


__all__ = ["Geometry", "Spheres", "Planes", "Patches", "Hit", "Surface", "closest_hit", "occluded", "surface", "sealed",
           "nearest", "MISS", "SPHERE", "PLANE", "PATCH"]
