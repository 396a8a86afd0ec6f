"""Small numerically safe building blocks (the double-``where`` pattern, never NaN in a gradient),
and :class:`V3`, the renderer's vectors and colors stored as three arrays (structure of arrays).

The vector helpers (:func:`dot`, :func:`cross`, :func:`normalize`, :func:`scale`, :func:`where`)
take either a :class:`V3` or an array whose last axis holds the 3 components.
"""

from __future__ import annotations

import operator

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_pytree_node_class
class V3:
    """Three arrays of one shape: a field of 3-vectors (or RGB colors), one array per component.

    The renderer keeps every per-ray vector and color this way. With ``(N, 3)`` arrays XLA:CPU
    computes each dot product as a reduction over a minor axis of 3 (a scalar loop that also
    becomes the root of a fusion, recomputing everything before it) and each ``(N, 1)`` scaling as
    a broadcast; on components, every step is elementwise over ``N``, XLA fuses whole chains into
    vectorized loops, and nothing is computed three times. Arithmetic is componentwise, with a
    :class:`V3` or with anything that broadcasts against a component (a scalar, a ``(N,)`` array).
    """

    __slots__ = ("x", "y", "z")
    __array_priority__ = 1000  # ``ndarray * V3`` defers to V3.__rmul__

    def __init__(self, x, y, z):
        self.x, self.y, self.z = x, y, z

    def tree_flatten(self):
        return (self.x, self.y, self.z), None

    @classmethod
    def tree_unflatten(cls, _, children):
        return cls(*children)

    @classmethod
    def of(cls, a) -> "V3":
        """From an array whose last axis holds the components."""
        a = jnp.asarray(a)
        return cls(*(jax.lax.index_in_dim(a, k, axis=a.ndim - 1, keepdims=False) for k in range(3)))

    def stack(self):
        """The array ``(..., 3)``."""
        return jnp.stack(jnp.broadcast_arrays(self.x, self.y, self.z), axis=-1)

    def map(self, f, *others) -> "V3":
        """``f`` per component (of ``self`` and of the :class:`V3` ``others``)."""
        return V3(*(f(*c) for c in zip(self, *others)))

    def __iter__(self):
        return iter((self.x, self.y, self.z))

    @property
    def shape(self):
        return jnp.broadcast_shapes(jnp.shape(self.x), jnp.shape(self.y), jnp.shape(self.z))

    @property
    def dtype(self):
        return jnp.result_type(self.x, self.y, self.z)

    def __getitem__(self, index) -> "V3":
        return V3(self.x[index], self.y[index], self.z[index])

    def _op(self, other, f):
        if isinstance(other, V3):
            return V3(f(self.x, other.x), f(self.y, other.y), f(self.z, other.z))
        return V3(f(self.x, other), f(self.y, other), f(self.z, other))

    def _rop(self, other, f):
        return V3(f(other, self.x), f(other, self.y), f(other, self.z))

    __add__ = lambda s, o: s._op(o, operator.add)
    __sub__ = lambda s, o: s._op(o, operator.sub)
    __mul__ = lambda s, o: s._op(o, operator.mul)
    __truediv__ = lambda s, o: s._op(o, operator.truediv)
    __radd__ = lambda s, o: s._rop(o, operator.add)
    __rsub__ = lambda s, o: s._rop(o, operator.sub)
    __rmul__ = lambda s, o: s._rop(o, operator.mul)
    __rtruediv__ = lambda s, o: s._rop(o, operator.truediv)

    def __neg__(self):
        return V3(-self.x, -self.y, -self.z)

    def __repr__(self):
        return f"V3(x={self.x!r}, y={self.y!r}, z={self.z!r})"


def tangent_zero(like):
    """A scalar exactly zero whose tangent is nonzero wherever ``like`` has a tangent.

    Added to a loop's carry, it makes the carry's symbolic-zero tangent an array of zeros. A loop
    whose carry starts with a symbolic-zero tangent and becomes differentiable in the body is
    linearized twice (``lax.scan`` finds the carries' nonzero tangents by a fixed point), and
    everything nested in it with it; a carry that is differentiable after the first step anyway
    (the radiance) can start instantiated, and its loop is linearized once. The zero is a select,
    exact whatever ``like`` holds (no ``0 * inf``); added to a carry, its tangent is a broadcast
    and its transpose one sum per carry.
    """
    leaves = [jnp.sum(a) for a in jax.tree.leaves(like) if jnp.issubdtype(jnp.result_type(a), jnp.inexact)]
    if not leaves:
        return 0.0
    probe = sum(leaves[1:], leaves[0])
    return jax.lax.select(jnp.zeros((), bool), probe, jnp.zeros_like(probe))


def select(c, a, b):
    """``jnp.where(c, a, b)`` staged as one ``select_n`` (and the broadcasts it needs).

    ``jnp.where`` is a ``jit`` of its own: every call stages a nested program that tracing,
    differentiation, rematerialization and lowering each walk again. A render has thousands of
    selects (several per vector operation, per shape, per level), so this is the renderer's
    ``where``: same promotion and broadcasting, fewer staged equations."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    c = jnp.asarray(c)
    if c.dtype != bool:
        c = c != 0
    dt = jnp.result_type(a, b)
    shape = jnp.broadcast_shapes(c.shape, a.shape, b.shape)

    def fit(x, dt):
        if x.dtype != dt:
            x = jax.lax.convert_element_type(x, dt)
        return x if x.shape == shape else jnp.broadcast_to(x, shape)

    return jax.lax.select(fit(c, bool), fit(a, dt), fit(b, dt))


def rows(table):
    """The rows ``table[0], table[1], ...`` of an array (or of each component of a :class:`V3`,
    as :class:`V3` rows), sliced in one operation."""
    if isinstance(table, V3):
        return [V3(*r) for r in zip(*(rows(c) for c in table))]
    table = jnp.asarray(table)
    n = table.shape[0]
    if n == 0:
        return []
    return [jnp.reshape(r, table.shape[1:]) for r in jax.lax.split(table, (1,) * n)]


TAKE_SELECT_MAX = 16  # tables up to this many rows are read by selects, larger ones by a gather


def take(table, index):
    """``table[index]`` (rows of an array, or of each component of a :class:`V3`); an index outside
    the table reads its nearest row (a miss's ``-1`` reads row 0).

    A table may also be given row by row (a tuple of rows, or a :class:`V3` of such tuples):
    then each row keeps its own tangent, and a row that is not differentiated (a symbolic zero)
    costs nothing in the derivative. (Rows stacked into one array all share the array's
    tangent: the reverse pass then sums every row's cotangent over all rays, one reduction per
    row and field, wanted or not.)

    A table of a few rows (a scene's materials, spheres, planes, quads) is read by one n-way
    select (``lax.select_n``), elementwise and fused into the consumer; XLA:CPU runs each gather
    as a loop of its own, one per component and table."""
    comps = list(table) if isinstance(table, V3) else [table]
    index = jnp.asarray(index)
    out = [_take(c, index) for c in comps]
    return V3(*out) if isinstance(table, V3) else out[0]


def _take(c, index):
    if isinstance(c, (tuple, list)):
        cases = [jnp.asarray(r) for r in c]
        if len(cases) > TAKE_SELECT_MAX:
            c, cases = jnp.stack(cases), None
    else:
        c, cases = jnp.asarray(c), None
    n = len(cases) if cases is not None else c.shape[0]
    if n > TAKE_SELECT_MAX:
        index = jax.lax.clamp(jnp.asarray(0, index.dtype), index, jnp.asarray(n - 1, index.dtype))
        return c[index]
    row = cases[0].shape if cases is not None else c.shape[1:]
    shape = index.shape + row
    if n == 1:
        return jnp.broadcast_to(cases[0] if cases is not None else c[0], shape)
    which = jax.lax.clamp(jnp.int32(0), index.astype(jnp.int32), jnp.int32(n - 1))
    if n == 2:
        which = which == 1
    w = which if not row else jax.lax.broadcast_in_dim(which, shape, tuple(range(index.ndim)))
    if cases is not None:  # rows as they are, each broadcast to the output's shape
        cases = [jax.lax.broadcast_in_dim(r, shape, tuple(range(index.ndim, len(shape)))) for r in cases]
    else:
        # each (1, ...) row broadcast straight to the output's shape (its leading 1 against
        # the index's last axis): one equation per row
        lead = (index.ndim - 1,) if index.ndim else ()
        cases = [jax.lax.broadcast_in_dim(r, shape, lead + tuple(range(index.ndim, len(shape))))
                 if index.ndim else jnp.reshape(r, shape) for r in jax.lax.split(c, (1,) * n)]
    return jax.lax.select_n(w, *cases)


def dot(a, b):
    """Dot product (over the last axis of arrays)."""
    if isinstance(a, V3) or isinstance(b, V3):
        a, b = _v3(a), _v3(b)
        return a.x * b.x + a.y * b.y + a.z * b.z
    return jnp.sum(a * b, axis=-1)


def cross(a, b):
    if isinstance(a, V3) or isinstance(b, V3):
        a, b = _v3(a), _v3(b)
        return V3(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x)
    return jnp.cross(a, b)


def as_v3(a) -> V3:
    """``a`` as a :class:`V3` (an array's last axis split into components)."""
    return a if isinstance(a, V3) else V3.of(a)


_v3 = as_v3


def scale(v, s):
    """``v`` times the scalar field ``s`` (one number per vector)."""
    if isinstance(v, V3):
        return v * s
    return v * jnp.asarray(s)[..., None]


def where(c, a, b):
    """``a`` where the boolean field ``c`` holds (one flag per vector), else ``b``; ``a`` and ``b``
    are vectors (:class:`V3` or arrays) or scalars."""
    if isinstance(a, V3) or isinstance(b, V3):
        a, b = (x if isinstance(x, V3) else V3(x, x, x) if jnp.ndim(x) == 0 else V3.of(x) for x in (a, b))
        return V3(select(c, a.x, b.x), select(c, a.y, b.y), select(c, a.z, b.z))
    return select(jnp.asarray(c)[..., None], a, b)


def safe_sqrt(x):
    """``sqrt(max(x, 0))`` whose derivative is 0 (not inf or NaN) at and below 0."""
    pos = x > 0
    return select(pos, jnp.sqrt(select(pos, x, 1.0)), 0.0)


def safe_div(a, b, fallback=0.0):
    """``a / b`` where ``b != 0``, ``fallback`` elsewhere, with finite gradients on both sides."""
    ok = b != 0
    return select(ok, a / select(ok, b, 1.0), fallback)


def norm(v):
    return safe_sqrt(dot(v, v))


def normalize(v):
    """``v / |v|``; the zero vector maps to zero (with zero gradient).

    ``v`` is first divided by the power of two at or above its largest component (exact, and
    ``v / |v|`` does not depend on the scale, so the value and the derivative are those of
    ``v`` itself, bit for bit): ``rsqrt``'s derivative, ``|v|^-3``, overflowed float32 for a
    vector of length 2e-16 (a refracted direction the ray does not follow, at eta 1e30), and
    its zero cotangent times inf was NaN in reverse mode."""
    ok = dot(v, v) > 0  # as before: a vector whose square underflows is the zero vector
    big = jnp.maximum(jnp.maximum(jnp.abs(v.x), jnp.abs(v.y)), jnp.abs(v.z)) if isinstance(v, V3) \
        else jnp.max(jnp.abs(v), axis=-1)
    e = jnp.clip(jnp.frexp(big)[1], -100, 100)  # |v| >= 4e-23 where ok, in float32: |e| <= 75
    v = scale(v, jax.lax.stop_gradient(jnp.ldexp(jnp.ones_like(big), -e)))
    n2 = dot(v, v)
    return where(ok, scale(v, jax.lax.rsqrt(select(ok, n2, 1.0))), 0.0)


@jax.custom_jvp
def safe_pow(x, p):
    """``x**p`` for ``x > 0`` and ``0`` for ``x <= 0`` (``p > 0``).

    The derivatives ``p x^(p-1)`` and ``x^p log x`` are evaluated in log space, so that a
    tiny ``x`` with a large ``p`` gives 0, not ``0 * inf``.
    """
    pos = x > 0
    lx = jnp.log(select(pos, x, 1.0))
    return select(pos, jnp.exp(p * lx), 0.0)


@safe_pow.defjvp
def _safe_pow_jvp(primals, tangents):
    x, p = primals
    dx, dp = tangents
    pos = x > 0
    xs = select(pos, x, 1.0)
    lx = jnp.log(xs)
    y = select(pos, jnp.exp(p * lx), 0.0)
    # d/dx: p x^(p-1) = p exp((p-1) log x); finite for every x > 0 and p > 0 that the
    # dtype can hold (it overflows to inf only for p < 1 at x below ~1e-38, where we clip).
    big = jnp.finfo(jnp.result_type(x)).max
    dydx = select(pos, jnp.minimum(p * jnp.exp((p - 1.0) * lx), big), 0.0)
    dydp = y * lx
    return y, dydx * dx + dydp * dp


def _fmix(h):
    """MurmurHash3's 32-bit finalizer: every input bit flips each output bit with probability ~1/2."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def uniform_at(key, index, shape=(), dtype=None):
    """Uniform numbers in [0, 1) that depend only on ``key`` and each integer ``index``
    (not on batch layout), so tiled, sharded and whole renders draw the same samples.

    A counter-based hash (two rounds of MurmurHash3's finalizer keyed by the two words of
    ``key``, the counter spread by the golden ratio), elementwise over the indices: threefry per index (``fold_in`` under ``vmap``) ran
    as a loop over rounds on (N, ...) arrays and cost more than the camera rays it jittered.
    24 random bits in float32, 32 in float64 (sub-pixel steps of 2^-32)."""
    dtype = dtype or jnp.result_type(float)
    # the key's words through threefry once (a scalar): well mixed even for seed 0's zero key
    k = jax.random.key_data(jax.random.fold_in(key, 0x5EED)).reshape(-1).astype(jnp.uint32)
    count = int(np.prod(shape, dtype=np.int64))
    c = jnp.asarray(index).astype(jnp.uint32)
    if count != 1:
        c = c[..., None] * jnp.uint32(count) + jnp.arange(count, dtype=jnp.uint32)
    h = _fmix(_fmix(c * jnp.uint32(0x9E3779B9) + k[0]) ^ k[-1])
    if jnp.finfo(dtype).nmant >= 32:
        u = h.astype(dtype) * (2.0 ** -32)
    else:
        u = (h >> 8).astype(dtype) * (2.0 ** -24)
    return u.reshape(jnp.shape(index) + tuple(shape))
