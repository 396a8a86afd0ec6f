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

from ._math import normalize


def frame(eye, look_at, up):
    """``(forward, right, true_up)`` of the camera, as the format defines them."""
    forward = normalize(look_at - eye)
    right = normalize(jnp.cross(forward, up))
    true_up = jnp.cross(right, forward)
    return forward, right, true_up


def offsets(sampler: str, spp: int, key, height: int, width: int, dtype) -> Float[Array, "H W S 2"]:
    """Sub-pixel sample positions in ``[0, 1]^2`` as ``(dx, dy)``, per pixel and sample."""
    if sampler == "center":
        return jnp.full((height, width, 1, 2), 0.5, dtype)
    if sampler == "random":
        return jax.random.uniform(key, (height, width, spp, 2), dtype)
    n = math.isqrt(spp)
    cells = (np.arange(n) + 0.5) / n if sampler == "grid" else np.arange(n) / n
    gx, gy = np.meshgrid(cells, cells, indexing="xy")
    base = jnp.asarray(np.stack([gx.ravel(), gy.ravel()], -1), dtype)  # (spp, 2), row-major over cells
    base = jnp.broadcast_to(base, (height, width, spp, 2))
    if sampler == "grid":
        return base
    return base + jax.random.uniform(key, (height, width, spp, 2), dtype) / n


def camera_rays(camera, sampler: str, spp: int, key, dtype):
    """Camera rays for every sample, ordered (row, column, sample): ``(origins, directions)``."""
    h, w = camera.height, camera.width
    eye = jnp.asarray(camera.eye, dtype)
    forward, right, true_up = frame(eye, jnp.asarray(camera.look_at, dtype), jnp.asarray(camera.up, dtype))
    off = offsets(sampler, spp, key, h, w, dtype)
    x = jnp.arange(w, dtype=dtype)[None, :, None] + off[..., 0]
    y = jnp.arange(h, dtype=dtype)[:, None, None] + off[..., 1]
    tan = math.tan(math.radians(camera.fov) / 2)
    a = (2.0 * x / w - 1.0) * (tan * w / h)
    b = (1.0 - 2.0 * y / h) * tan
    d = normalize(forward + a[..., None] * right + b[..., None] * true_up).reshape(-1, 3)
    o = jnp.broadcast_to(eye, d.shape)
    return o, d
