"""Small numerically safe building blocks (the double-``where`` pattern, never NaN in a gradient)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def dot(a, b):
    """Dot product over the last axis."""
    return jnp.sum(a * b, axis=-1)


def cross(a, b):
    return jnp.cross(a, b)


def safe_sqrt(x):
    """``sqrt(max(x, 0))`` whose derivative is 0 (not inf or NaN) at and below 0."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def safe_div(a, b, fallback=0.0):
    """``a / b`` where ``b != 0``, ``fallback`` elsewhere, with finite gradients on both sides."""
    ok = b != 0
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), fallback)


def norm(v):
    return safe_sqrt(dot(v, v))


def normalize(v):
    """``v / |v|``; the zero vector maps to zero (with zero gradient)."""
    n2 = dot(v, v)[..., None]
    ok = n2 > 0
    return jnp.where(ok, v * jax.lax.rsqrt(jnp.where(ok, n2, 1.0)), 0.0)


@jax.custom_jvp
def safe_pow(x, p):
    """``x**p`` for ``x > 0`` and ``0`` for ``x <= 0`` (``p > 0``).

    The derivatives ``p x^(p-1)`` and ``x^p log x`` are evaluated in log space, so that a
    tiny ``x`` with a large ``p`` gives 0, not ``0 * inf``.
    """
    pos = x > 0
    lx = jnp.log(jnp.where(pos, x, 1.0))
    return jnp.where(pos, jnp.exp(p * lx), 0.0)


@safe_pow.defjvp
def _safe_pow_jvp(primals, tangents):
    x, p = primals
    dx, dp = tangents
    pos = x > 0
    xs = jnp.where(pos, x, 1.0)
    lx = jnp.log(xs)
    y = jnp.where(pos, jnp.exp(p * lx), 0.0)
    # d/dx: p x^(p-1) = p exp((p-1) log x); finite for every x > 0 and p > 0 that the
    # dtype can hold (it overflows to inf only for p < 1 at x below ~1e-38, where we clip).
    big = jnp.finfo(jnp.result_type(x)).max
    dydx = jnp.where(pos, jnp.minimum(p * jnp.exp((p - 1.0) * lx), big), 0.0)
    dydp = y * lx
    return y, dydx * dx + dydp * dp


def uniform_at(key, index, shape=(), dtype=None):
    """Uniform numbers in [0, 1) that depend only on ``key`` and each integer ``index``
    (not on batch layout), so tiled, sharded and whole renders draw the same samples."""
    dtype = dtype or jnp.result_type(float)
    return jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(key, i), shape, dtype))(index)
