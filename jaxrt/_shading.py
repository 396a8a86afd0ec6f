"""The local terms of the empirical übermodel at a hit, one small function each: ambient, Lambert,
and the two highlight models (Phong's mirror-direction lobe, Blinn's half-vector lobe)."""

from __future__ import annotations

import math

import jax.numpy as jnp

from ._math import dot, normalize, safe_pow, scale, select
from ._optics import reflect


def ambient(rho, k_a):
    """``(rho / pi) k_a``."""
    return rho / math.pi * k_a


def lambert(rho, li, n, l):
    """``(rho / pi) L_i max(0, n.l)`` (visibility applied by the caller)."""
    return scale(rho / math.pi * li, jnp.maximum(dot(n, l), 0.0))


def phong(rho_s, p, li, n, l, v):
    """``rho_s L_i max(0, v.r_l)^p`` for ``n.l > 0``, else 0, with ``r_l = 2 n (n.l) - l``."""
    cos = dot(v, reflect(l, n))
    lobe = select(dot(n, l) > 0, safe_pow(jnp.maximum(cos, 0.0), p), 0.0)
    return scale(rho_s * li, lobe)


def blinn(rho_s, p, li, n, l, v):
    """``rho_s L_i max(0, n.h)^p`` for ``n.l > 0``, else 0, with ``h = normalize(l + v)`` (the
    Wavefront MTL highlight). Where ``l = -v`` the half vector is the zero vector and the lobe
    is 0, with finite (zero) derivatives; a huge ``p`` underflows to 0, never NaN."""
    h = normalize(l + v)
    lobe = select(dot(n, l) > 0, safe_pow(jnp.maximum(dot(n, h), 0.0), p), 0.0)
    return scale(rho_s * li, lobe)
