"""Optional patch search by Embree (the ``embreex`` package), on the host, called from the
compiled render through ``jax.pure_callback``.

Only the *search* runs here (which patch a ray meets first, or whether a segment is blocked);
the answer is checked and the hit rebuilt in JAX from the chosen patch
(:func:`jaxrt.geometry._patch.search`), so ``t`` and every derivative are JAX's. The search's
inputs are ``stop_gradient``-ed, so ``jax.jvp``, ``jax.grad`` and ``jax.jacfwd`` pass through
the callback; under ``jax.vmap`` it gets the batched rays (and keys) and loops over them.

Embree works in float32 and starts every ray at ``t = 0`` (embreex sets ``tnear = 0``): a
ray's ``tmin`` is honoured by moving its origin to ``o + tmin d``, with coordinates relative to
the centre of the patches' box (where float32 is most precise). Quads are two triangles.

Which scene. The patches are registered (weakly) under a 128-bit digest of their data when
the scene loads (:func:`register`); the digest travels with the scene as a small int array
and is all the callback gets besides the rays (handing it the patch arrays would copy them at
every call). The Embree scene is built before the first render (:func:`prepare`) or at the
first call, and a few are cached.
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
    """An Embree scene of the patches (triangles; a quad as two) and its patch per triangle."""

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
        self.split = bool(quad.any())
        self.scene = rtcore_scene.EmbreeScene()
        self._mesh = TriangleMesh(scene=self.scene, vertices=verts,
                                  indices=np.arange(len(verts), dtype=np.int32).reshape(-1, 3))
        self.lock = threading.Lock()  # one query at a time per Embree scene

    def ask(self, o, d, tmin, tmax, mask=None):
        """Patch of each (masked) ray's first hit in ``[tmin, tmax]`` by Embree (float32), -1 for
        none. ``tmin``, ``tmax``: scalars or per ray."""
        n = len(o)
        rows = None if mask is None or mask.all() else np.flatnonzero(mask)
        if rows is not None:
            o, d = o[rows], d[rows]
            tmin, tmax = (x if x.ndim == 0 else x[rows] for x in (tmin, tmax))
        org = o - self.center.astype(o.dtype)
        if tmin.ndim or tmin != 0:
            org += np.asarray(tmin)[..., None] * d
        span = None  # embreex's default: no limit
        if tmax.ndim or np.isfinite(tmax):
            span = np.empty(len(o), np.float32)  # writable: embreex asks for that
            span[:] = np.clip(np.nan_to_num(tmax - tmin, nan=0.0, posinf=FAR), 0.0, FAR)
        with self.lock:
            ids = self.scene.run(np.ascontiguousarray(org, np.float32), np.ascontiguousarray(d, np.float32),
                                 dists=span)
        if self.split:  # quads: Embree's triangle -> patch
            ids = np.where(ids >= 0, self.prim[np.maximum(ids, 0)], -1)
        ids = ids.astype(np.int32, copy=False)
        if rows is None:
            return ids
        out = np.full(n, -1, np.int32)
        out[rows] = ids
        return out


def _host(key, o, d, tmin, tmax, *mask):
    """The callback: ``key (..., 4)`` and rays with the same leading (vmapped) axes, each of
    size 1 where that argument is not batched."""
    lead = key.shape[:-1]
    if not lead:
        return _mesh(key.tobytes()).ask(o, d, tmin, tmax, *mask)
    args = (key, o, d, tmin, tmax, *mask)
    shape = np.broadcast_shapes(*(a.shape[:len(lead)] for a in args))
    out = np.empty(shape + o.shape[len(lead):-1], np.int32)
    for idx in np.ndindex(*shape):
        k, *rest = (a[tuple(min(i, s - 1) for i, s in zip(idx, a.shape[:len(lead)]))] for a in args)
        out[idx] = _mesh(k.tobytes()).ask(*rest)
    return out


def ask(key, o, d, tmin, tmax, mask=None):
    """Patch index of each (masked) ray's first hit in ``[tmin, tmax]`` (-1 for none or unmasked),
    as Embree sees it in float32 (the caller checks it: :func:`jaxrt.geometry._patch.search`).
    ``tmin``, ``tmax``: scalars or ``(N,)``."""
    n = o.shape[0]
    tmin, tmax = (jnp.asarray(x, o.dtype) for x in (tmin, tmax))
    args = (key, o, d, tmin, tmax) + (() if mask is None else (mask,))
    return jax.pure_callback(_host, jax.ShapeDtypeStruct((n,), jnp.int32), *args, vmap_method="expand_dims")
