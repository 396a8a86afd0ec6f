"""Textures: images of a colour over a surface's texture coordinates ``(u, v)``, repeated outside
``[0, 1)`` and filtered bilinearly between texel centres (the scene format's "Textures").

A texture is an array of shape ``(H, W, 3)``, rows from the **top** (as image files store
them); texel ``(i, j)`` (column ``i``, row ``j`` counted from the **bottom**, as UVs count) has
its centre at ``((i + 0.5) / W, (j + 0.5) / H)``, and the bilinear weights wrap around at the
borders. The lookup is differentiable in every texel (a gather, whose transpose adds each ray's
cotangent into its four texels) and in ``(u, v)`` (piecewise linear), and finite for any input.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._math import V3, select

MAX_TEXELS = 1 << 26  # a constant texture's size limit (1.5 GiB of float64 texels)


class Texture(NamedTuple):
    """A textured colour field of a material (static: part of the scene's structure). Its texels
    are the parameter ``"<material>.<field>"`` of shape ``(H, W, 3)``; ``scale`` multiplies them
    (not a parameter)."""

    material: int  # the material's id
    field: str  # "rho", "rho_s", "rho_r" or "rho_t"
    scale: tuple[float, float, float]


def wrap(u):
    """``u - floor(u)``, in ``[0, 1]`` (repeat wrapping); a non-finite ``u`` reads as 0."""
    u = select(jnp.isfinite(u), u, 0.0)
    return u - jnp.floor(u)


def _axis(u, n: int):
    """The two texels along one axis (of ``n``) that a coordinate ``u`` falls between, and the
    weight of the second: texel ``k``'s centre is at ``(k + 0.5) / n``."""
    x = wrap(u) * n - 0.5  # in [-0.5, n - 0.5]
    k = jnp.floor(x)
    f = x - k
    k0 = k.astype(jnp.int32)
    k0 = select(k0 < 0, k0 + n, k0)  # the first half texel wraps to the last texel
    k0 = select(k0 >= n, k0 - n, k0)
    k1 = select(k0 + 1 >= n, k0 + 1 - n, k0 + 1)
    return k0, k1, f


def lookup(texels: Float[Array, "H W 3"], u, v) -> V3:
    """The texture ``texels`` (rows from the top) at ``(u, v)`` (``(N,)`` each), bilinear with
    repeat wrapping: a :class:`~jaxrt._math.V3` of ``(N,)`` components."""
    h, w = texels.shape[0], texels.shape[1]
    i0, i1, fx = _axis(u, w)
    j0, j1, fy = _axis(v, h)
    flat = texels.reshape(h * w, 3)
    # row j counted from the bottom is array row h - 1 - j
    at = lambda i, j: flat[(h - 1 - j) * w + i]  # (N, 3): one gather per corner
    c00, c10, c01, c11 = at(i0, j0), at(i1, j0), at(i0, j1), at(i1, j1)
    gx, gy = 1.0 - fx, 1.0 - fy
    out = (c00 * (gx * gy)[:, None] + c10 * (fx * gy)[:, None]
           + c01 * (gx * fy)[:, None] + c11 * (fx * fy)[:, None])
    return V3.of(out)


def read_texture(r, value, field: str, base_dir: str) -> tuple[np.ndarray, tuple[float, float, float]]:
    """A colour field's ``{"texture": ..., "scale": ...}`` (``r``: the scene's
    :class:`~jaxrt._validate.Reader`, ``field``: its path, such as ``materials.wood.rho``): the
    texels (H, W, 3, float64, linear, rows from the top) and the scale. A ``.png`` is decoded
    from sRGB (8 or 16 bits; greyscale as r = g = b; alpha ignored), an ``.exr`` read as stored."""
    from .io import load_image

    value = r.object(value, field, ("texture", "scale"), required=("texture",))
    src, where = value["texture"], f"{field}.texture"
    if isinstance(src, str):
        path = os.path.join(base_dir, src)
        ext = os.path.splitext(src)[1].lower()
        if ext not in (".png", ".exr"):
            raise r.fail(where, f"unsupported texture type {ext or src!r} (use .png or .exr)")
        if not os.path.isfile(path):
            raise r.fail(where, f"no such file {path}")
        try:
            texels = np.asarray(load_image(path), np.float64)
        except Exception as e:  # skimage and OpenEXR raise many types for bad files
            reason = (str(e).strip().splitlines() or [type(e).__name__])[0]  # one line
            raise r.fail(where, f"cannot read {path}: {reason}") from None
        bad = ~(np.isfinite(texels) & (texels >= 0))
        if bad.any():
            row, col, ch = map(int, np.argwhere(bad)[0])
            raise r.fail(where, f"{path}: texel at row {row}, column {col} (channel {ch}) is "
                                f"{texels[row, col, ch]:g}; texels must be finite and >= 0")
    elif isinstance(src, dict):
        src = r.object(src, where, ("width", "height", "value"), required=("width", "height"))
        w = r.integer(src["width"], f"{where}.width", ge=1)
        h = r.integer(src["height"], f"{where}.height", ge=1)
        if w * h > MAX_TEXELS:
            raise r.fail(where, f"{w} x {h} texels is more than this renderer holds ({MAX_TEXELS})")
        c = r.color(src.get("value", 0.0), f"{where}.value")
        texels = np.broadcast_to(c, (h, w, 3)).copy()
    else:
        raise r.fail(where, "expected an image file name (.png or .exr) or an object "
                            "{\"width\": W, \"height\": H, \"value\": colour}")
    scale = r.color(value.get("scale", 1.0), f"{field}.scale")
    return texels, tuple(float(x) for x in scale)
