"""Pinhole camera and pixel samplers -> camera rays.

Raster position ``(x, y)``, ``0 <= x <= width``, ``0 <= y <= height``, row 0 at the top, maps
to ``normalize(forward + a right + b true_up)`` with ``b = (1 - 2y/height) tan(fov/2)`` and
``a = (2x/width - 1) tan(fov/2) width/height``. Pixel (row i, column j) covers
``[j, j+1] x [i, i+1]``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._math import normalize, uniform_at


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
    ordered (row, column, sample): ``(origins, directions)``. ``row0`` may be traced."""
    h, w = camera.height, camera.width
    rows = h if rows is None else rows
    eye = jnp.asarray(camera.eye, dtype)
    forward, right, true_up = frame(eye, jnp.asarray(camera.look_at, dtype), jnp.asarray(camera.up, dtype))
    row = row0 + jnp.arange(rows)
    pixels = (row[:, None] * w + jnp.arange(w)[None, :]).reshape(-1)
    off = offsets(sampler, spp, key, pixels, dtype).reshape(rows, w, -1, 2)
    x = jnp.arange(w, dtype=dtype)[None, :, None] + off[..., 0]
    y = row.astype(dtype)[:, None, None] + off[..., 1]
    tan = jnp.tan(jnp.radians(jnp.asarray(camera.fov, dtype)) / 2)
    a = (2.0 * x / w - 1.0) * (tan * w / h)
    b = (1.0 - 2.0 * y / h) * tan
    d = normalize(forward + a[..., None] * right + b[..., None] * true_up).reshape(-1, 3)
    o = jnp.broadcast_to(eye, d.shape)
    return o, d
