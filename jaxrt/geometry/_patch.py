"""Flat patches ``v0 + u e1 + v e2``: triangles (``u, v >= 0, u + v <= 1``) and quads
(``0 <= u, v <= 1``). Analytic triangles, quads and mesh triangles share this code.

Intersection is Moller-Trumbore. A degenerate (zero-area) patch is never hit, nor is a patch
by a ray that runs along its plane (:func:`_crosses`). Shading normals interpolate per-vertex
normals with the barycentrics (flat patches store their face normal at all three vertices).

The search for the nearest patch has three routes (``accel``): ``"brute"`` tests every patch
(a scan over blocks of 64), ``"bvh"`` walks the BVH built when the scene loads
(:mod:`._bvh`, JAX only), ``"embree"`` asks Embree on the host (:mod:`._embree`, CPU, needs
``embreex``). ``"auto"`` picks brute force for a few patches and otherwise Embree where it
is available on CPU, else the BVH (see :func:`resolve`). All give the same hits up to
rounding; the hit itself is always rebuilt here, differentiably, from the chosen patch.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._math import V3, as_v3, cross, dot, normalize, rows, safe_div, select, take, where
from ._kind import Kind, nearest
from . import _bvh, _embree
from ._sphere import UNROLL

BLOCK = 64  # patches tested per step of the brute-force scan
ACCEL = ("auto", "bvh", "embree", "brute")
# "auto" searches this many patches or fewer by brute force: the crossovers of what renders and
# fits run (forward, jvp and vjp; a glass sphere over tiles at 160x120, spp 4, max_depth 5:
# ``python benchmarks/bench_routes.py``, docs/bench/routes.md) are 64-128 patches against the
# Embree route (forward and jvp) and 64-128 against the BVH (128: the BVH's jvp ahead)
BRUTE_MAX_EMBREE = 64
BRUTE_MAX_BVH = 64


class Patches(eqx.Module):
    v0: Float[Array, "T 3"]
    e1: Float[Array, "T 3"]
    e2: Float[Array, "T 3"]
    normals: Float[Array, "T 3 3"]  # shading normal at v0, v0+e1, v0+e2
    quad: Bool[Array, " T"]
    material: Int[Array, " T"]
    bvh: Optional[_bvh.BVH] = None  # built by accelerate(); its patches must match v0, e1, e2, quad
    key: Optional[Int[Array, "4"]] = None  # digest naming the Embree scene of these patches
    # texture coordinates, only in scenes with textures (:func:`with_texcoords`): ``(u, v)`` at
    # v0, v0+e1, v0+e2, and the dual vectors ``a1, a2`` of the edges (``dot(x - v0, a_k)`` is the
    # hit's coordinate along ``e_k``)
    uv: Optional[Float[Array, "T 3 2"]] = None
    dual: Optional[Float[Array, "T 2 3"]] = None

    @property
    def count(self) -> int:
        return int(np.shape(self.material)[0])


def accelerate(patches: Patches, progress: bool = True) -> Patches:
    """``patches`` with their BVH and Embree key: done on the host, once per scene, when it loads
    (the arrays become numpy arrays; the Embree search finds them through the key while they
    live). A patch changed afterwards needs a new call: the structures describe the old ones."""
    v0, e1, e2, normals, quad, material = (np.asarray(a) for a in (patches.v0, patches.e1, patches.e2,
                                                                   patches.normals, patches.quad, patches.material))
    bvh = _bvh.from_patches(v0, e1, e2, quad, progress=progress)
    key = _embree.digest(v0, e1, e2, quad)
    _embree.register(key, v0, e1, e2, quad)
    return Patches(v0, e1, e2, normals, quad, material, bvh, key, patches.uv, patches.dual)


def with_texcoords(patches: Patches, uv: np.ndarray) -> Patches:
    """``patches`` with texture coordinates ``uv`` (T x 3 x 2, at v0, v0+e1, v0+e2) and the dual
    vectors of their edges, computed on the host in float64: ``a1 = (e2 x n) / |n|^2`` and
    ``a2 = (n x e1) / |n|^2`` with ``n = e1 x e2``, so that ``x = v0 + s e1 + t e2`` gives
    ``s = (x - v0).a1``, ``t = (x - v0).a2`` (degenerate patches, never hit, get zeros)."""
    e1, e2 = np.asarray(patches.e1, np.float64), np.asarray(patches.e2, np.float64)
    # the edges scaled to unit size first (then scaled back): no underflow or overflow in |n|^2
    s1 = np.max(np.abs(e1), axis=1, keepdims=True)
    s2 = np.max(np.abs(e2), axis=1, keepdims=True)
    ok = (s1 > 0) & (s2 > 0)
    f1, f2 = np.where(ok, e1 / np.where(ok, s1, 1), 0), np.where(ok, e2 / np.where(ok, s2, 1), 0)
    n = np.cross(f1, f2)
    nn = np.sum(n * n, axis=1, keepdims=True)
    ok &= nn > 0
    inv = np.where(ok, 1.0 / np.where(ok, nn, 1.0), 0.0)
    a1 = np.cross(f2, n) * inv / np.where(ok, s1, 1)
    a2 = np.cross(n, f1) * inv / np.where(ok, s2, 1)
    return dataclasses.replace(patches, uv=np.asarray(uv, np.float64), dual=np.stack([a1, a2], 1))


def resolve(patches: Optional[Patches], accel: str = "auto", cacheable: bool = False) -> str:
    """The search route for ``accel``: ``"auto"`` is Embree on CPU where ``embreex`` imports, else
    the BVH, and brute force for few patches (``BRUTE_MAX_EMBREE``, ``BRUTE_MAX_BVH``);
    ``cacheable`` (a program kept between processes, which a host callback cannot be): never
    Embree under ``"auto"``. A forced route that these patches cannot take (no BVH or key:
    patches made without :func:`accelerate`; Embree not installed) raises ``ValueError``."""
    if accel not in ACCEL:
        raise ValueError(f"accel must be one of {ACCEL}, got {accel!r}")
    if patches is None or accel == "brute":
        return "brute"
    if accel == "auto":
        if patches.bvh is None or patches.key is None:
            return "brute"
        embree = not cacheable and jax.default_backend() == "cpu" and _embree.available()
        if patches.count <= (BRUTE_MAX_EMBREE if embree else BRUTE_MAX_BVH):
            return "brute"
        return "embree" if embree else "bvh"
    if patches.bvh is None or patches.key is None:
        raise ValueError(f"accel={accel!r} needs patches built by jaxrt.geometry._patch.accelerate (a loaded scene)")
    if accel == "embree" and not _embree.available():
        raise ValueError("accel='embree' needs the embreex package (pip install embreex)")
    return accel


def resolve_and_prepare(patches: Optional[Patches], accel: str = "auto") -> str:
    """:func:`resolve`, and on the host (concrete patches) build the Embree scene if that is the
    route, so it exists before the compiled render asks for it."""
    route = resolve(patches, accel)
    if route == "embree" and isinstance(patches.key, np.ndarray):
        _embree.prepare(patches.key)
    return route


def _mt(v0, e1, e2, o, d):
    """Moller-Trumbore: ``(t, u, v, det)``; ``det == 0`` means the ray is parallel.

    On the components (``[..., k]``) of broadcastable ``(..., 3)`` arrays: every step is
    elementwise, so XLA fuses the whole test into one loop (``jnp.cross`` would build
    ``(..., 3)`` temporaries by concatenation)."""
    (vx, vy, vz), (ax, ay, az), (bx, by, bz) = _xyz(v0), _xyz(e1), _xyz(e2)
    (ox, oy, oz), (dx, dy, dz) = _xyz(o), _xyz(d)
    px, py, pz = dy * bz - dz * by, dz * bx - dx * bz, dx * by - dy * bx  # d x e2
    det = ax * px + ay * py + az * pz
    inv = safe_div(1.0, det)
    tx, ty, tz = ox - vx, oy - vy, oz - vz
    u = (tx * px + ty * py + tz * pz) * inv
    qx, qy, qz = ty * az - tz * ay, tz * ax - tx * az, tx * ay - ty * ax  # tvec x e1
    v = (dx * qx + dy * qy + dz * qz) * inv
    t = (bx * qx + by * qy + bz * qz) * inv
    return t, u, v, det


def _xyz(a):
    if isinstance(a, V3):
        return a.x, a.y, a.z
    if isinstance(a, (tuple, list)):  # components already
        return a
    return a[..., 0], a[..., 1], a[..., 2]


def _crosses(det, e1e1, e2e2):
    """Whether Moller-Trumbore's ``det = e1 . (d x e2)`` (unit ``d``; ``e1e1 = |e1|^2``,
    ``e2e2 = |e2|^2``) stands above its rounding noise: ``|det| > 64 eps |e1| |e2|``.

    Below it the ray runs along the patch's plane, or the patch has no area (a repeated vertex
    ``b == c`` makes ``e1 == e2``, whose ``det`` is rounding noise, not exactly 0), and the
    ``t, u, v`` it gives are noise too: no hit.
    """
    tol = 64 * jnp.finfo(jnp.result_type(det)).eps
    return det * det > (tol * tol) * (e1e1 * e2e2)


def _inside(u, v, quad):
    tri = (u >= 0) & (v >= 0) & (u + v <= 1)
    qd = (u >= 0) & (v >= 0) & (u <= 1) & (v <= 1)
    return select(quad, qd, tri)


def _search_block(v0, e1, e2, quad, o, d, tmin):
    t, u, v, det = _mt(v0[None], e1[None], e2[None], o[:, None], d[:, None])
    hit = _crosses(det, dot(e1, e1)[None], dot(e2, e2)[None]) & _inside(u, v, quad[None]) & (t > tmin)
    t = select(hit, t, jnp.inf)
    idx = jnp.argmin(t, axis=1)
    return jnp.take_along_axis(t, idx[:, None], axis=1)[:, 0], idx


def _each(patches: Patches, o: V3, d: V3, tmin):
    """``t`` per patch (``inf`` where it is not hit beyond ``tmin``), one patch at a time: every
    step elementwise over the rays."""
    v0, e1, e2 = (rows(V3.of(a)) for a in (patches.v0, patches.e1, patches.e2))
    quad = rows(patches.quad)
    out = []
    for k in range(patches.count):
        t, u, v, det = _mt(v0[k], e1[k], e2[k], o, d)
        hit = _crosses(det, dot(e1[k], e1[k]), dot(e2[k], e2[k])) & _inside(u, v, quad[k]) & (t > tmin)
        out.append(select(hit, t, jnp.inf))
    return out


def _brute(patches: Patches, o: Float[Array, "N 3"], d: Float[Array, "N 3"], tmin: float):
    """Brute force nearest hit ``(t, index)`` with ``t > tmin``; ``t = inf`` for a miss."""
    n = patches.count
    if n <= UNROLL:
        return nearest((tk,) for tk in _each(patches, o, d, tmin))
    if n <= BLOCK:
        return _search_block(patches.v0, patches.e1, patches.e2, patches.quad, o, d, tmin)
    nb = -(-n // BLOCK)
    pad = nb * BLOCK - n
    d = d.map(lambda c: jnp.broadcast_to(c, o.shape))  # a directional light's shadow rays share one d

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
        return (select(better, t, tb), select(better, (i + base).astype(ib.dtype), ib)), None

    init = (jnp.full(o.shape[:1], jnp.inf, o.dtype), jnp.zeros(o.shape[:1], jnp.int32))
    (tb, ib), _ = jax.lax.scan(step, init, xs)
    return tb, ib


def _hit_columns(quads: bool):
    """Moller-Trumbore (:func:`_mt`) on component arrays (the BVH's patch columns):
    ``t`` where the patch is hit beyond ``tmin``, ``inf`` elsewhere."""

    def hit(c, o, d, tmin):
        (ax, ay, az), (bx, by, bz), q = c[3:6], c[6:9], c[9]
        t, u, v, det = _mt(tuple(c[0:3]), (ax, ay, az), (bx, by, bz), tuple(o), tuple(d))
        inside = _inside(u, v, q > 0.5) if quads else (u >= 0) & (v >= 0) & (u + v <= 1)
        crosses = _crosses(det, ax * ax + ay * ay + az * az, bx * bx + by * by + bz * bz)
        return select(crosses & inside & (t > tmin), t, jnp.inf)

    return hit


NUDGES = 3  # Embree re-asks for a ray that met the surface it starts on


def _embree_first(patches: Patches, o, d, tmin, tmax):
    """Embree's first hit in ``(tmin, tmax)``, checked here: ``(t, patch)``, ``(inf, -1)`` for none.

    Embree decides in float32; its patch's ``t`` is recomputed with the same Moller-Trumbore as
    the other routes. A ray that met the surface it starts on (a grazing secondary ray, whose
    ``tmin`` step hardly leaves that surface in float32) asks again, up to ``NUDGES`` times,
    from an origin nudged off that patch's plane toward the side it travels to, by ~16 float32
    ulps of the scene's size (hits that close to the origin are lost, as they are to Embree)."""
    tmin, tmax = (jnp.asarray(x, o.dtype) for x in (tmin, tmax))
    rb = patches.bvh.root_box
    nudge = 2.0 ** -19 * jnp.max(jnp.abs(rb[3:] - rb[:3])) / 2

    def check(idx):
        j = jnp.maximum(idx, 0)
        e1, e2 = patches.e1[j], patches.e2[j]
        t, _, _, det = _mt(patches.v0[j], e1, e2, o, d)
        found = idx >= 0
        good = found & _crosses(det, dot(e1, e1), dot(e2, e2)) & (t > tmin) & (t < tmax)
        again = found & ~good & ~(t >= tmax)  # met at or before tmin
        return select(good, t, jnp.inf), select(good, idx, -1), again, j

    t, idx, again, j = check(_embree.ask(patches.key, o, d, tmin, tmax))

    def retry(state):
        t, idx, again, j, off, k = state
        nrm = normalize(cross(patches.e1[j], patches.e2[j]))
        side = select(dot(nrm, d) < 0, -1.0, 1.0)
        off = off + select(again, side * nudge, 0.0)[:, None] * nrm
        t2, idx2, again2, j2 = check(_embree.ask(patches.key, o + off, d, tmin, tmax, again))
        keep = lambda a, b: select(again, a, b)
        return keep(t2, t), keep(idx2, idx), again & again2, keep(j2, j), off, k + 1

    state = (t, idx, again, j, jnp.zeros_like(o), 0)
    t, idx, *_ = jax.lax.while_loop(lambda s: jnp.any(s[2]) & (s[5] < NUDGES), retry, state)
    return t, idx


def search(patches: Patches, o: Float[Array, "N 3"], d: Float[Array, "N 3"], tmin, accel: str = "brute"):
    """Nearest hit ``(t, index)`` with ``t > tmin``; ``t = inf`` for a miss. Not differentiable
    (the caller stops gradients). ``accel`` is a route of :func:`resolve`. ``o``, ``d``:
    :class:`~jaxrt._math.V3` or ``(N, 3)`` arrays."""
    accel = resolve(patches, accel)
    if accel == "brute":
        return _brute(patches, as_v3(o), as_v3(d), tmin)
    o, d = _arrays(o, d)  # the BVH and Embree take (N, 3) rays
    if accel == "bvh":
        t, i, _ = _bvh.query(patches.bvh, _hit_columns(patches.bvh.quads), o, d, tmin, jnp.inf)
        return t, jnp.maximum(i, 0)
    if accel == "embree":
        t, idx = _embree_first(patches, o, d, tmin, jnp.inf)
        return t, jnp.maximum(idx, 0)
    raise AssertionError(accel)


def occluded(patches: Patches, o: Float[Array, "N 3"], d: Float[Array, "N 3"], tmin, tmax, accel: str = "brute"):
    """Whether a patch meets the open segment ``(tmin, tmax)`` of each ray (any hit will do)."""
    accel = resolve(patches, accel)
    if accel == "brute":
        o, d = as_v3(o), as_v3(d)
        if patches.count <= UNROLL:
            out = None
            for tk in _each(patches, o, d, tmin):
                b = tk < tmax
                out = b if out is None else out | b
            return out
        return _brute(patches, o, d, tmin)[0] < tmax
    o, d = _arrays(o, d)
    if accel == "bvh":
        _, i, _ = _bvh.query(patches.bvh, _hit_columns(patches.bvh.quads), o, d, tmin, tmax, any_hit=True)
        return i >= 0
    if accel == "embree":
        return _embree_first(patches, o, d, tmin, tmax)[1] >= 0
    raise AssertionError(accel)


def _arrays(o, d):
    """``(N, 3)`` arrays of the rays (a direction with constant components is broadcast)."""
    o = o.stack() if isinstance(o, V3) else o
    d = d.stack() if isinstance(d, V3) else d
    return o, jnp.broadcast_to(d, o.shape)


def rebuild(patches: Patches, idx: Int[Array, " N"], o, d):
    """Differentiable ``(t, geometric normal, shading normal)`` of the chosen patch (the normals
    :class:`~jaxrt._math.V3` where ``o`` is one, else arrays)."""
    arrays = not isinstance(o, V3)
    o, d = as_v3(o), as_v3(d)
    v0, e1, e2 = (take(V3.of(a), idx) for a in (patches.v0, patches.e1, patches.e2))
    t, u, v, _ = _mt(v0, e1, e2, o, d)
    ng = take(V3.of(normalize(cross(patches.e1, patches.e2))), idx)  # once per patch, then read per ray
    n0, n1, n2 = (take(V3.of(patches.normals[:, k]), idx) for k in range(3))
    ns = normalize(n0 * (1.0 - u - v) + n1 * u + n2 * v)
    ns = where(dot(ns, ns) > 0, ns, ng)
    return t, (ng.stack() if arrays else ng), (ns.stack() if arrays else ns)


def probe(patches: Patches, idx):
    """A ray that meets patch ``idx`` head-on at t = 1, at its centroid."""
    x = take(V3.of(patches.v0 + (patches.e1 + patches.e2) / 3.0), idx)  # per patch, then gathered per ray
    n = take(V3.of(patches.normals[:, 0]), idx)
    return x + n, -n


def _search(patches, o, d, tmin, accel):
    t, idx = search(patches, o, d, tmin, accel)
    return t, idx, None


def texcoords(patches: Patches, idx, x, ng):
    """The per-vertex texture coordinates interpolated at ``x``: ``uv0 + s (uv1 - uv0) + t (uv2 -
    uv0)`` with ``x = v0 + s e1 + t e2`` (a quad's ``(s, t)`` itself, with its default UVs)."""
    if patches.uv is None:
        raise ValueError("these patches have no texture coordinates (jaxrt.geometry._patch.with_texcoords)")
    w = x - take(V3.of(patches.v0), idx)
    s = dot(w, take(V3.of(patches.dual[:, 0]), idx))
    t = dot(w, take(V3.of(patches.dual[:, 1]), idx))
    uv0, uv1, uv2 = (patches.uv[:, k] for k in range(3))
    at = lambda a: (take(a[:, 0], idx), take(a[:, 1], idx))
    (u0, v0), (du1, dv1), (du2, dv2) = at(uv0), at(uv1 - uv0), at(uv2 - uv0)
    return u0 + s * du1 + t * du2, v0 + s * dv1 + t * dv2


KIND = Kind("patches", _search, occluded, probe, lambda a, idx, far, o, d: rebuild(a, idx, o, d), texcoords)
