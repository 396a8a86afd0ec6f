"""Pinhole camera and pixel samplers -> camera rays.

Raster position ``(x, y)``, ``0 <= x <= width``, ``0 <= y <= height``, row 0 at the top, maps
to ``normalize(forward + a right + b true_up)`` with ``b = (1 - 2y/height) tan(fov/2)`` and
``a = (2x/width - 1) tan(fov/2) width/height``. Pixel (row i, column j) covers
``[j, j+1] x [i, i+1]``.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._math import V3, normalize, uniform_at
from ._tricks import computed


def frame(eye, look_at, up):
    """``(forward, right, true_up)`` of the camera, as the format defines them."""
    forward = normalize(look_at - eye)
    right = normalize(jnp.cross(forward, up))
    true_up = jnp.cross(right, forward)
    return forward, right, true_up


def offsets(sampler: str, spp: int, key, pixels, dtype) -> Float[Array, "P S 2"]:
    """Sub-pixel sample positions ``(dx, dy)`` in ``[0, 1]^2`` for the given pixel indices
    (``row * width + column``); random ones depend only on the seed and the pixel."""
    p = pixels.shape[0]
    if sampler == "center":
        return jnp.full((p, 1, 2), 0.5, dtype)
    if sampler == "random":
        return uniform_at(key, pixels, (spp, 2), dtype)
    n = math.isqrt(spp)
    cells = (np.arange(n) + 0.5) / n if sampler == "grid" else np.arange(n) / n
    gx, gy = np.meshgrid(cells, cells, indexing="xy")
    base = jnp.broadcast_to(jnp.asarray(np.stack([gx.ravel(), gy.ravel()], -1), dtype), (p, spp, 2))
    if sampler == "grid":
        return base
    return base + uniform_at(key, pixels, (spp, 2), dtype) / n


def camera_rays(camera, sampler: str, spp: int, key, dtype, row0=0, rows=None):
    """Camera rays of every sample of image rows ``row0 .. row0 + rows - 1`` (default: all),
    ordered (row, column, sample): ``(origins, directions)``, :class:`~jaxrt._math.V3` of ``(N,)``
    components. ``row0`` may be traced.

    Computed on flat ``(N,)`` arrays, one per coordinate: the sample's pixel and cell come
    from its index, its jitter from :func:`~jaxrt._math.uniform_at` of its global index (so a
    tile draws what the whole image draws there), the same positions as :func:`offsets`.
    The directions are computed into memory once (:func:`~jaxrt._math.computed`): each of
    their consumers would otherwise recompute the jitter's hash and the sample's pixel."""
    rows = camera.height if rows is None else rows
    # the screen coordinates, then the directions, each computed into memory once: every
    # component of a direction (a loop of its own) would recompute the jitter's hash, and every
    # intersection test the normalization
    a, b = computed(lambda c, k, r: _screen(c, sampler, spp, k, dtype, r, rows), camera, key, row0)
    d = computed(lambda c, a, b: _direction(c, a, b, dtype), camera, a, b)
    return V3.of(jnp.asarray(camera.eye, dtype)).map(lambda c: jnp.broadcast_to(c, a.shape)), d


def _direction(camera, a, b, dtype) -> V3:
    eye = jnp.asarray(camera.eye, dtype)
    forward, right, true_up = frame(eye, jnp.asarray(camera.look_at, dtype), jnp.asarray(camera.up, dtype))
    f, r, u = V3.of(forward), V3.of(right), V3.of(true_up)
    return normalize(f + r * a + u * b)


def _screen(camera, sampler: str, spp: int, key, dtype, row0, rows: int):
    """The camera plane's coordinates ``(a, b)`` of every sample."""
    h, w = camera.height, camera.width
    i = jnp.arange(rows * w * spp, dtype=jnp.int32)
    pixel, s = i // spp, i % spp
    row = row0 + pixel // w
    col = pixel % w
    gpix = row * w + col
    if sampler == "center":
        dx = dy = jnp.asarray(0.5, dtype)
    else:
        n = math.isqrt(spp) if sampler in ("grid", "stratified") else 1
        if sampler == "random":
            jx, jy = _jitter(key, gpix, s, spp, dtype)
            dx, dy = jx, jy
        else:
            cx, cy = (s % n).astype(dtype) / n, (s // n).astype(dtype) / n
            if sampler == "grid":
                dx, dy = cx + 0.5 / n, cy + 0.5 / n
            else:
                jx, jy = _jitter(key, gpix, s, spp, dtype)
                dx, dy = cx + jx / n, cy + jy / n
    x = col.astype(dtype) + dx
    y = row.astype(dtype) + dy
    tan = jnp.tan(jnp.radians(jnp.asarray(camera.fov, dtype)) / 2)
    a = (2.0 * x / w - 1.0) * (tan * w / h)
    b = (1.0 - 2.0 * y / h) * tan
    return a, b


def _jitter(key, pixel, s, spp: int, dtype):
    """The uniform ``(x, y)`` pair of sample ``s`` of each pixel: the numbers
    ``uniform_at(key, pixel, (spp, 2))`` holds there, drawn one by one."""
    base = pixel.astype(jnp.uint32) * jnp.uint32(2 * spp) + 2 * s.astype(jnp.uint32)
    return uniform_at(key, base, (), dtype), uniform_at(key, base + 1, (), dtype)
