"""Optional patch search by Embree (the ``embreex`` package), on the host, called from the
compiled render through ``jax.pure_callback``.

Only the *search* runs here (which patch a ray meets first, or whether a segment is blocked);
the hit is then rebuilt in JAX from the chosen patch, so ``t`` and every derivative are JAX's.
The search's inputs are ``stop_gradient``-ed, so ``jax.jvp``, ``jax.grad`` and ``jax.vmap``
pass through the callback (under ``vmap`` it receives the batched arrays and loops).

Embree works in float32 and starts every ray at ``t = 0`` (embreex sets ``tnear = 0``): a ray's
``tmin`` is honoured by moving its origin to ``o + tmin d`` (so a patch is found when
``t - tmin`` is positive in float32), and coordinates are taken relative to the centre of
the patches' box to keep float32 precision where the geometry is. Quads are two triangles.

The Embree scene is built on first use and cached (a few, least recently used first out)
by a digest of the patch data, which travels with the scene as a small int array: the
callback gets the patch arrays too and rebuilds a scene that was evicted.
"""

from __future__ import annotations

import collections
import hashlib
import threading

import jax
import jax.numpy as jnp
import numpy as np

CACHE = 4  # Embree scenes kept
NUDGES = 4  # asks per ray at most (the first and up to three from nudged origins)
FAR = 1e37  # "no limit" for float32 Embree


def available() -> bool:
    """Whether ``embreex`` imports."""
    try:
        import embreex.rtcore_scene  # noqa: F401
        from embreex.mesh_construction import TriangleMesh  # noqa: F401
    except ImportError:
        return False
    return True


def digest(v0, e1, e2, quad) -> np.ndarray:
    """128-bit digest of the patch data, as 4 int32 (a pytree leaf that names the Embree scene)."""
    h = hashlib.blake2b(digest_size=16)
    for a in (v0, e1, e2, quad):
        a = np.ascontiguousarray(a)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return np.frombuffer(h.digest(), np.int32).copy()


class _Mesh:
    """An Embree scene of the patches (triangles; a quad as two) and its patch index per triangle."""

    def __init__(self, v0, e1, e2, quad):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        v0, e1, e2 = (np.asarray(a, np.float64) for a in (v0, e1, e2))
        quad = np.asarray(quad, bool)
        a, b, c = v0, v0 + e1, v0 + e2
        pts = np.concatenate([a, b, c])
        self.center = 0.5 * (pts.min(0) + pts.max(0))
        q = v0 + e1 + e2  # a quad's far corner: it splits into (v0, v0+e1, q) and (v0, q, v0+e2)
        tri = [np.stack([a, b, np.where(quad[:, None], q, c)], 1)]
        prim = [np.arange(len(v0))]
        if quad.any():
            k = np.flatnonzero(quad)
            tri.append(np.stack([a[k], q[k], c[k]], 1))
            prim.append(k)
        tri = np.concatenate(tri) - self.center
        self.prim = np.concatenate(prim).astype(np.int32)
        self.scene = rtcore_scene.EmbreeScene()
        verts = tri.reshape(-1, 3).astype(np.float32)
        self._mesh = TriangleMesh(scene=self.scene, vertices=verts,
                                  indices=np.arange(len(verts), dtype=np.int32).reshape(-1, 3))
        self.nudge = 2.0 ** -19 * max(float(np.abs(tri).max()), 1e-30)  # ~16 float32 ulps of the scene
        self.lock = threading.Lock()  # one query at a time per scene

    def _first(self, v0, e1, e2, o, d, tmin, tmax):
        """Patch of each ray's first hit in ``(tmin, tmax)`` (-1 for none).

        Embree's float32 answer is checked against the patch's float64 Moller-Trumbore ``t``:
        a ray that met the surface it starts on (a grazing ray, whose ``tmin`` step hardly
        leaves that surface in float32) asks again from an origin nudged off that patch's
        plane, toward the side it travels to, by a few float32 ulps of the scene's size."""
        o = np.asarray(o, np.float64) - self.center
        d = np.asarray(d, np.float64)
        tmin = np.broadcast_to(np.asarray(tmin, np.float64), o.shape[:1])
        tmax = np.broadcast_to(np.asarray(tmax, np.float64), o.shape[:1])
        span = np.clip(np.nan_to_num(tmax - tmin, nan=0.0, posinf=FAR), 0.0, FAR).astype(np.float32)
        org = o + tmin[:, None] * d
        d32 = np.ascontiguousarray(d, np.float32)
        rows = np.arange(len(o))
        ids = self._run(org, d32, span)
        found = np.full(len(o), -1, np.int32)
        for _ in range(NUDGES):
            hit = ids >= 0
            p = self.prim[np.where(hit, ids, 0)]
            t, det = _mt(v0[p], e1[p], e2[p], o[rows], d[rows])
            good = hit & (det != 0) & (t > tmin[rows]) & (t < tmax[rows])
            found[rows[good]] = p[good]
            bad = hit & ~good & ~(t >= tmax[rows])  # met before tmin: the surface the ray starts on
            if not bad.any():
                break
            rows, p = rows[bad], p[bad]
            n = np.cross(e1[p], e2[p])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
            side = np.where(np.sum(n * d[rows], 1) < 0, -1.0, 1.0)
            org[rows] += (side * self.nudge)[:, None] * n
            ids = self._run(org[rows], d32[rows], span[rows])
        return found

    def _run(self, org, d32, span):
        with self.lock:
            return self.scene.run(np.ascontiguousarray(org, np.float32), d32, dists=np.ascontiguousarray(span))

    def closest(self, v0, e1, e2, o, d, tmin):
        """Patch index of the first hit beyond ``tmin`` (-1 for none)."""
        v0, e1, e2 = _f64(v0, e1, e2)
        return self._first(v0 - self.center, e1, e2, o, d, tmin, np.inf)

    def occluded(self, v0, e1, e2, o, d, tmin, tmax):
        """Whether a patch meets ``(tmin, tmax)``."""
        v0, e1, e2 = _f64(v0, e1, e2)
        return self._first(v0 - self.center, e1, e2, o, d, tmin, tmax) >= 0


def _f64(*a):
    return tuple(np.asarray(x, np.float64) for x in a)


def _mt(v0, e1, e2, o, d):
    """Moller-Trumbore ``t`` and determinant, as ``_patch._mt`` (numpy)."""
    p = np.cross(d, e2)
    det = np.sum(e1 * p, 1)
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=det != 0)
    q = np.cross(o - v0, e1)
    return np.sum(e2 * q, 1) * inv, det


_cache: collections.OrderedDict = collections.OrderedDict()
_cache_lock = threading.Lock()


def _mesh(key: bytes, v0, e1, e2, quad) -> _Mesh:
    with _cache_lock:
        m = _cache.get(key)
        if m is not None:
            _cache.move_to_end(key)
            return m
    m = _Mesh(v0, e1, e2, quad)
    with _cache_lock:
        _cache[key] = m
        while len(_cache) > CACHE:
            _cache.popitem(last=False)
    return m


def _batched(fn, nbatch_of, *args):
    """Call ``fn`` per element of the leading (vmapped) axes; an axis of size 1 broadcasts."""
    lead = nbatch_of(args)
    if not lead:
        return fn(*args)
    shape = np.broadcast_shapes(*(a.shape[:len(lead)] for a in args))
    out = None
    for idx in np.ndindex(*shape):
        part = [a[tuple(min(i, s - 1) for i, s in zip(idx, a.shape[:len(lead)]))] for a in args]
        r = fn(*part)
        if out is None:
            out = np.empty(shape + r.shape, r.dtype)
        out[idx] = r
    return out


def _lead(args):
    """The vmapped leading axes: the digest (first argument) is (..., 4)."""
    return args[0].shape[:-1]


def closest(key, v0, e1, e2, quad, o, d, tmin):
    """Patch index of each ray's first hit beyond ``tmin`` (-1 for none), by Embree."""
    n = o.shape[0]
    tmin = jnp.broadcast_to(jnp.asarray(tmin, o.dtype), (n,))

    def host(key, v0, e1, e2, quad, o, d, tmin):
        return _batched(lambda k, *a: _mesh(k.tobytes(), *a[:4]).closest(*a[:3], *a[4:]), _lead,
                        key, v0, e1, e2, quad, o, d, tmin)

    return jax.pure_callback(host, jax.ShapeDtypeStruct((n,), jnp.int32), key, v0, e1, e2, quad, o, d, tmin,
                             vmap_method="expand_dims")


def occluded(key, v0, e1, e2, quad, o, d, tmin, tmax):
    """Whether some patch meets each ray's open segment ``(tmin, tmax)``, by Embree."""
    n = o.shape[0]
    tmin = jnp.broadcast_to(jnp.asarray(tmin, o.dtype), (n,))
    tmax = jnp.broadcast_to(jnp.asarray(tmax, o.dtype), (n,))

    def host(key, v0, e1, e2, quad, o, d, tmin, tmax):
        return _batched(lambda k, *a: _mesh(k.tobytes(), *a[:4]).occluded(*a[:3], *a[4:]), _lead,
                        key, v0, e1, e2, quad, o, d, tmin, tmax)

    return jax.pure_callback(host, jax.ShapeDtypeStruct((n,), jnp.bool_), key, v0, e1, e2, quad, o, d, tmin, tmax,
                             vmap_method="expand_dims")
