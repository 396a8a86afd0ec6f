"""Optional patch search by Embree (the ``embreex`` package), on the host, called from the
compiled render through ``jax.pure_callback``.

Only the *search* runs here (which patch a ray meets first, or whether a segment is blocked);
the hit is then rebuilt in JAX from the chosen patch, so ``t`` and every derivative are JAX's.
The search's inputs are ``stop_gradient``-ed, so ``jax.jvp``, ``jax.grad`` and ``jax.jacfwd``
pass through the callback; under ``jax.vmap`` it gets the batched rays (and keys) and loops.

Exactness. Embree works in float32 and starts every ray at ``t = 0`` (embreex sets
``tnear = 0``). A ray's ``tmin`` is honoured by moving its origin to ``o + tmin d``
(coordinates are taken relative to the centre of the patches' box, where float32 is most
precise), and every answer is checked against the chosen patch's float64 Moller-Trumbore
``t``: a ray that met the surface it starts on (a grazing ray, whose ``tmin`` step hardly
leaves that surface in float32) asks again from an origin nudged off that patch's plane by a
few float32 ulps of the scene's size, toward the side it travels to. Quads are two triangles.

Which scene. The patches are registered (weakly) under a 128-bit digest of their data when
the scene loads (:func:`register`); the digest travels with the scene as a small int array
and is all the callback gets besides the rays (handing it the patch arrays would copy them
at every call). The Embree scene is built on first use and a few are cached.
"""

from __future__ import annotations

import collections
import hashlib
import threading
import weakref

import jax
import jax.numpy as jnp
import numpy as np

CACHE = 4  # Embree scenes kept
FAR = 1e37  # "no limit" for float32 Embree
NUDGES = 4  # asks per ray at most (the first and up to three from nudged origins)


def available() -> bool:
    """Whether ``embreex`` imports."""
    try:
        import embreex.rtcore_scene  # noqa: F401
        from embreex.mesh_construction import TriangleMesh  # noqa: F401
    except ImportError:
        return False
    return True


def digest(v0, e1, e2, quad) -> np.ndarray:
    """128-bit digest of the patch data as 4 int32: the pytree leaf that names the Embree scene."""
    h = hashlib.blake2b(digest_size=16)
    for a in (v0, e1, e2, quad):
        a = np.ascontiguousarray(a)
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(a.tobytes())
    return np.frombuffer(h.digest(), np.int32).copy()


_sources: dict[bytes, list] = {}  # digest -> weak references to the host patch arrays
_cache: collections.OrderedDict = collections.OrderedDict()  # digest -> _Mesh
_lock = threading.Lock()


def register(key: np.ndarray, v0, e1, e2, quad) -> None:
    """Let the callback find the patches named ``key`` (host numpy arrays, held weakly: the
    scene keeps them alive)."""
    refs = tuple(weakref.ref(a) for a in (v0, e1, e2, quad))
    with _lock:
        alive = [r for r in _sources.get(key.tobytes(), []) if all(x() is not None for x in r)]
        _sources[key.tobytes()] = alive + [refs]


def prepare(key) -> None:
    """Build (or fetch) the Embree scene of ``key`` now, while its patches are known to be alive."""
    _mesh(np.asarray(key).tobytes())


def _mesh(key: bytes) -> "_Mesh":
    with _lock:
        m = _cache.get(key)
        if m is not None:
            _cache.move_to_end(key)
            return m
        arrays = None
        for refs in _sources.get(key, []):
            arrays = tuple(r() for r in refs)
            if all(a is not None for a in arrays):
                break
            arrays = None
    if arrays is None:
        raise RuntimeError("the scene whose patches this Embree search needs has been freed "
                           "(keep the loaded scene alive, or render with accel='bvh')")
    m = _Mesh(*arrays)
    with _lock:
        _cache[key] = m
        while len(_cache) > CACHE:
            _cache.popitem(last=False)
    return m


class _Mesh:
    """An Embree scene of the patches (triangles; a quad as two), its patch per triangle, and the
    float64 patches (centred) for checking its answers."""

    def __init__(self, v0, e1, e2, quad):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        v0, e1, e2 = (np.asarray(a, np.float64) for a in (v0, e1, e2))
        quad = np.asarray(quad, bool)
        a, b, c = v0, v0 + e1, v0 + e2
        q = v0 + e1 + e2  # a quad's far corner: it splits into (v0, v0+e1, q) and (v0, q, v0+e2)
        lo = np.minimum(np.minimum(a, b), np.where(quad[:, None], np.minimum(c, q), c)).min(0)
        hi = np.maximum(np.maximum(a, b), np.where(quad[:, None], np.maximum(c, q), c)).max(0)
        self.center = 0.5 * (lo + hi)
        tri = [np.stack([a, b, np.where(quad[:, None], q, c)], 1)]
        prim = [np.arange(len(v0))]
        if quad.any():
            k = np.flatnonzero(quad)
            tri.append(np.stack([a[k], q[k], c[k]], 1))
            prim.append(k)
        verts = (np.concatenate(tri) - self.center).reshape(-1, 3).astype(np.float32)
        self.prim = np.concatenate(prim).astype(np.int32)
        self.v0, self.e1, self.e2 = v0 - self.center, e1, e2
        self.nudge = 2.0 ** -19 * max(float(np.abs(verts).max()), 1e-30)  # ~16 float32 ulps of the scene
        self.scene = rtcore_scene.EmbreeScene()
        self._mesh = TriangleMesh(scene=self.scene, vertices=verts,
                                  indices=np.arange(len(verts), dtype=np.int32).reshape(-1, 3))
        self.lock = threading.Lock()  # one query at a time per Embree scene

    def _run(self, org, d32, span):
        with self.lock:
            return self.scene.run(np.ascontiguousarray(org, np.float32), d32, dists=span)

    def first(self, o, d, tmin, tmax):
        """Patch of each ray's first hit in ``(tmin, tmax)``, -1 for none (see the module doc)."""
        o = np.asarray(o, np.float64) - self.center
        d = np.asarray(d, np.float64)
        n = len(o)
        tmin = np.broadcast_to(np.asarray(tmin, np.float64), (n,))
        tmax = np.broadcast_to(np.asarray(tmax, np.float64), (n,))
        span = np.ascontiguousarray(np.clip(np.nan_to_num(tmax - tmin, nan=0.0, posinf=FAR), 0.0, FAR), np.float32)
        org = o + tmin[:, None] * d
        d32 = np.ascontiguousarray(d, np.float32)
        found = np.full(n, -1, np.int32)
        rows = np.arange(n)
        ids = self._run(org, d32, span)
        for attempt in range(NUDGES):
            hit = ids >= 0
            rows, ids = rows[hit], ids[hit]
            if not len(rows):
                break
            p = self.prim[ids]
            t, det = _mt(self.v0[p], self.e1[p], self.e2[p], o[rows], d[rows])
            good = (det != 0) & (t > tmin[rows]) & (t < tmax[rows])
            found[rows[good]] = p[good]
            again = ~good & ~(t >= tmax[rows])  # met at or before tmin: the surface the ray starts on
            if attempt == NUDGES - 1 or not again.any():
                break
            rows, p = rows[again], p[again]
            e1, e2 = self.e1[p], self.e2[p]
            nrm = np.stack([e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1], e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2],
                            e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]], 1)
            nrm /= np.maximum(np.sqrt(np.sum(nrm * nrm, 1, keepdims=True)), 1e-300)
            side = np.where(np.sum(nrm * d[rows], 1) < 0, -1.0, 1.0)
            org[rows] += (side * self.nudge)[:, None] * nrm
            ids = self._run(org[rows], d32[rows], span[rows])
        return found


def _mt(v0, e1, e2, o, d):
    """Moller-Trumbore ``t`` and determinant, as ``_patch._mt`` (numpy, component by component)."""
    (vx, vy, vz), (ax, ay, az), (bx, by, bz) = v0.T, e1.T, e2.T
    (ox, oy, oz), (dx, dy, dz) = o.T, d.T
    px, py, pz = dy * bz - dz * by, dz * bx - dx * bz, dx * by - dy * bx
    det = ax * px + ay * py + az * pz
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=det != 0)
    tx, ty, tz = ox - vx, oy - vy, oz - vz
    qx, qy, qz = ty * az - tz * ay, tz * ax - tx * az, tx * ay - ty * ax
    return (bx * qx + by * qy + bz * qz) * inv, det


def _host(key, o, d, tmin, tmax):
    """The callback: ``key (..., 4)`` and rays with the same leading (vmapped) axes, each of
    size 1 where that argument is not batched."""
    lead = key.shape[:-1]
    if not lead:
        return _mesh(key.tobytes()).first(o, d, tmin, tmax)
    args = (key, o, d, tmin, tmax)
    shape = np.broadcast_shapes(*(a.shape[:len(lead)] for a in args))
    out = np.empty(shape + o.shape[len(lead):-1], np.int32)
    for idx in np.ndindex(*shape):
        k, oi, di, lo, hi = (a[tuple(min(i, s - 1) for i, s in zip(idx, a.shape[:len(lead)]))] for a in args)
        out[idx] = _mesh(k.tobytes()).first(oi, di, lo, hi)
    return out


def first(key, o, d, tmin, tmax):
    """Patch index of each ray's first hit in ``(tmin, tmax)`` (-1 for none), by Embree."""
    n = o.shape[0]
    tmin = jnp.broadcast_to(jnp.asarray(tmin, o.dtype), (n,))
    tmax = jnp.broadcast_to(jnp.asarray(tmax, o.dtype), (n,))
    return jax.pure_callback(_host, jax.ShapeDtypeStruct((n,), jnp.int32), key, o, d, tmin, tmax,
                             vmap_method="expand_dims")
