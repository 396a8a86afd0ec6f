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
from jax._src.interpreters.ad import jvp_jaxpr
from jax.custom_batching import custom_vmap
from jax.custom_derivatives import SymbolicZero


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


def _always(tree):
    """A predicate that is always true but that XLA cannot fold: ``(bits of the first element
    | 1) != 0``, of the first traced array of ``tree``, behind an optimization barrier (a
    constant predicate would be folded, and the conditional with it)."""
    leaves = [a for a in jax.tree.leaves(tree) if jnp.size(a) and not jax.dtypes.issubdtype(jnp.result_type(a), jax.dtypes.extended)]
    traced = [a for a in leaves if isinstance(a, jax.core.Tracer)]
    # behind an optimization barrier: inlined into a caller's jit, the scene's arrays are
    # constants, and XLA folds a predicate computed from one
    first = jax.lax.optimization_barrier(jnp.ravel((traced or leaves)[0])[0])
    if first.dtype == bool:
        bits = first.astype(jnp.uint8)
    else:
        bits = jax.lax.bitcast_convert_type(first, jnp.dtype(f"uint{8 * first.dtype.itemsize}"))
    return (bits | 1) != 0


def _boundary(tree):
    return jax.lax.cond(_always(tree), lambda t: t, lambda t: jax.tree.map(jnp.zeros_like, t), tree)


@custom_vmap
def _materialize(tree):
    return _boundary(tree)


@_materialize.def_vmap
def _materialize_vmap(axis_size, in_batched, tree):
    # on the batched arrays: the predicate stays one scalar, the cond stays a cond (vmap of a cond
    # with a batched predicate would turn it into a select, which is no boundary)
    return _materialize(tree), in_batched[0]


@jax.custom_jvp
def materialize(tree):
    """``tree`` itself, computed into memory here rather than recomputed by every consumer.

    XLA fuses cheap elementwise producers (multiply, add, compare, select) into each of their
    consumers, duplicating them: with vectors as components a ray's whole chain (camera,
    intersection, hit rebuild) was recomputed in every fusion that reads one of its results,
    several times over, in run time and in compile time. A ``lax.cond`` is a fusion boundary: its
    operands are materialized. Its predicate is always true (:func:`_always`), so the other
    branch (zeros) never runs; it differs from the identity so that XLA cannot forward the
    operands around the ``cond``. Under ``vmap`` the cond is kept on the batched arrays
    (``custom_vmap``); derivatives pass through unchanged (``custom_jvp``; the primal of a
    rematerialized level keeps its boundaries). ``lax.optimization_barrier`` does not stop fusion
    on CPU.
    """
    if not any(jnp.size(a) for a in jax.tree.leaves(tree)):
        return tree
    return _materialize(tree)


@materialize.defjvp
def _materialize_jvp(primals, tangents):
    (tree,), (dt,) = primals, tangents
    return materialize(tree), dt


def computed(f, *args):
    """``f(*args)``, computed into memory once, where its consumers read it: like
    :func:`materialize` of ``f(*args)``, without its copy.

    :func:`materialize` returns the values a ``lax.cond`` was given, and XLA copies each of them
    into the conditional's results (a read and a write of every array: a fifth of a diffuse
    render's time, measured). Here ``f`` runs inside the taken branch, which writes its results
    straight into the conditional's. ``f`` must be a function of ``args`` alone (it closes over
    no traced value; static configuration is fine).

    Differentiated, the JVP of ``f`` is computed outside the conditional and its primal
    materialized (as :func:`materialize` would), keeping symbolic-zero tangents: a result that
    depends on no differentiated argument has none. Under ``vmap`` the conditional is kept on the
    batched arrays (``f`` vmapped inside it).
    """
    # arrays are the conditional's operands; anything else (Python numbers, configuration)
    # is a constant of ``f``
    leaves, tree = jax.tree.flatten(args)
    dyn = [isinstance(a, (jax.Array, np.ndarray, np.generic)) for a in leaves]
    static = [None if k else a for a, k in zip(leaves, dyn)]

    def whole(*arrays):
        it = iter(arrays)
        return jax.tree.unflatten(tree, [next(it) if k else a for a, k in zip(static, dyn)])

    g = lambda *arrays: f(*whole(*arrays))
    arrays = [a for a, k in zip(leaves, dyn) if k]
    if not any(jnp.size(a) and not jax.dtypes.issubdtype(a.dtype, jax.dtypes.extended) for a in arrays):
        return f(*args)  # nothing to decide a predicate on: constants, folded anyway
    return _computed_jvp(g, *arrays)


def _computed_jvp(f, *args):
    run = jax.custom_jvp(lambda *a: _computed(f, a))

    def rule(primals, tangents):
        flat, tree = jax.tree.flatten(primals)
        flat_t = tree.flatten_up_to(tangents)
        nz = [not isinstance(t, SymbolicZero) for t in flat_t]
        out_tree = []

        def fun(*xs):
            out, t = jax.tree.flatten(f(*jax.tree.unflatten(tree, xs)))
            out_tree.append(t)
            return out

        closed = jax.make_jaxpr(fun)(*flat)
        jvp, out_nz = jvp_jaxpr(closed, nz, instantiate=False)
        outs = jax.core.eval_jaxpr(jvp.jaxpr, jvp.consts, *flat, *(t for t, z in zip(flat_t, nz) if z))
        k = len(closed.out_avals)
        nonzero = iter(outs[k:])
        dout = [next(nonzero) if z else SymbolicZero(a.to_tangent_aval()) for z, a in zip(out_nz, closed.out_avals)]
        return materialize(jax.tree.unflatten(out_tree[0], outs[:k])), jax.tree.unflatten(out_tree[0], dout)

    run.defjvp(rule, symbolic_zeros=True)
    return run(*args)


def _computed(f, args):
    @custom_vmap
    def call(*args):
        shapes = jax.eval_shape(f, *args)
        zeros = lambda *a: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        # three branches: XLA turns a two-way conditional whose branches are all elementwise
        # into a select of both, which is no boundary (``ConditionalSimplifier``)
        return jax.lax.switch(_always(args).astype(jnp.int32), (zeros, f, zeros), *args)

    @call.def_vmap
    def _(axis_size, in_batched, *args):
        # ``f`` batched inside the conditional; the predicate stays one scalar
        axes = jax.tree.map(lambda b: 0 if b else None, list(in_batched))
        out = _computed(jax.vmap(f, in_axes=tuple(axes)), args)
        return out, jax.tree.map(lambda _: True, out)

    return call(*args)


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
    """``v / |v|``; the zero vector maps to zero (with zero gradient)."""
    n2 = dot(v, v)
    ok = n2 > 0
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


# --------------------------------------------------------------------------- moved tangents
# A permutation's tangent map that stays a gather in both AD modes. A compaction gathers the
# kept candidates into slots (``out[i] = t[src[i]]``); differentiated as a gather, reverse mode
# transposes it into a scatter-add, a serial loop on XLA CPU. Two linear primitives, each the
# other's transpose: ``move`` gathers by ``src`` (the slots' candidates) and ``unmove`` by
# ``slot`` (the candidates' slots). Forward mode (``jax.jvp``, ``jacfwd``) runs ``move``, reverse
# mode ``unmove``: both gathers.

def _move_impl(t, src, slot):
    """``t[..., src[i]]`` at each slot ``i`` that its candidate fills (``slot[src[i]] == i``), else 0."""
    valid = jnp.take(slot, src, axis=0) == jnp.arange(src.shape[0], dtype=slot.dtype)
    return jnp.where(valid, jnp.take(t, src, axis=-1), jnp.zeros((), t.dtype))


def _unmove_impl(ct, src, slot):
    """``ct[..., slot[c]]`` for each candidate ``c`` with a slot (``slot[c] < len(src)``), else 0."""
    ok = slot < src.shape[0]
    return jnp.where(ok, jnp.take(ct, jnp.where(ok, slot, 0), axis=-1), jnp.zeros((), ct.dtype))


def _linear_permutation(name, impl, out_len):
    from jax.extend.core import Primitive
    from jax.interpreters import ad, batching, mlir

    prim = Primitive(name)
    prim.def_impl(impl)
    prim.def_abstract_eval(lambda t, src, slot: jax.core.ShapedArray(t.shape[:-1] + (out_len(src, slot),), t.dtype))
    mlir.register_lowering(prim, mlir.lower_fun(impl, multiple_results=False))

    def jvp(primals, tangents):
        dt = tangents[0]
        out = prim.bind(*primals)
        if type(dt) is ad.Zero:
            return out, ad.Zero.from_primal_value(out)
        return out, prim.bind(ad.instantiate_zeros(dt), *primals[1:])

    def batch(args, dims):
        t, src, slot = args
        dt, ds, dl = dims
        if ds is not batching.not_mapped or dl is not batching.not_mapped:  # per-batch permutations
            return jax.vmap(impl, in_axes=(dt, ds, dl))(t, src, slot), 0
        return prim.bind(jnp.moveaxis(t, dt, 0) if dt is not batching.not_mapped else t, src, slot), (
            0 if dt is not batching.not_mapped else batching.not_mapped)

    ad.primitive_jvps[prim] = jvp
    batching.primitive_batchers[prim] = batch
    return prim


_move_p = _linear_permutation("jaxrt_move", _move_impl, lambda src, slot: src.shape[0])
_unmove_p = _linear_permutation("jaxrt_unmove", _unmove_impl, lambda src, slot: slot.shape[0])


def _transposes():
    from jax.interpreters import ad

    def rule(other):
        def transpose(ct, t, src, slot):
            if type(ct) is ad.Zero:
                return [None, None, None]
            return [other.bind(ad.instantiate_zeros(ct), src, slot), None, None]
        return transpose

    ad.primitive_transposes[_move_p] = rule(_unmove_p)
    ad.primitive_transposes[_unmove_p] = rule(_move_p)


_transposes()


def move(t, src, slot):
    """The linear map ``t -> t[..., src]`` of a compaction (each slot ``i`` filled by candidate
    ``src[i]`` where ``slot[src[i]] == i``, zero elsewhere), transposed as a gather by ``slot``
    (``slot[c]``: candidate ``c``'s slot, ``len(src)`` or more where it has none)."""
    return _move_p.bind(t, src, slot)


def _keep_impl(t):
    """``t`` itself, through a three-way ``lax.switch`` whose index is always 1 (``_always``): the
    conditional is a fusion boundary, so ``t`` is computed into memory where its consumers read it."""
    zeros = lambda t: jnp.zeros_like(t)
    return jax.lax.switch(_always(t).astype(jnp.int32), (zeros, lambda t: t, zeros), t)


def _keep_primitive():
    """``jaxrt_keep``: the identity, lowered as :func:`_keep_impl`; linear, its own transpose, and
    batched as itself on the batched array. A primitive rather than the conditional itself: under
    ``vmap`` the predicate of a ``lax.switch`` on a batched array is batched, JAX turns the
    conditional into a select whose operands pass ``stop_gradient``, and that has no transpose."""
    from jax.extend.core import Primitive
    from jax.interpreters import ad, batching, mlir

    prim = Primitive("jaxrt_keep")
    prim.def_impl(_keep_impl)
    prim.def_abstract_eval(lambda t: jax.core.ShapedArray(t.shape, t.dtype))
    mlir.register_lowering(prim, mlir.lower_fun(_keep_impl, multiple_results=False))

    def jvp(primals, tangents):
        (t,), (dt,) = primals, tangents
        out = prim.bind(t)
        if type(dt) is ad.Zero:
            return out, ad.Zero.from_primal_value(out)
        return out, prim.bind(ad.instantiate_zeros(dt))

    def transpose(ct, t):
        if type(ct) is ad.Zero:
            return [None]
        return [prim.bind(ad.instantiate_zeros(ct))]

    ad.primitive_jvps[prim] = jvp
    ad.primitive_transposes[prim] = transpose
    batching.primitive_batchers[prim] = lambda args, dims: (prim.bind(args[0]), dims[0])
    return prim


_keep_p = _keep_primitive()


@jax.custom_jvp
def derivative_in_memory(x):
    """``x`` itself, whose tangent (forward mode) and cotangent (reverse mode) are computed into
    memory here, as :func:`computed` does for values: XLA fuses the derivative's shared chain into
    each consumer (in reverse mode, into the cotangent of every input it flows to) and runs it
    again in each. The tangent passes ``jaxrt_keep``, a linear identity lowered as a conditional
    (a fusion boundary) and transposed into itself, so the cotangent is kept in memory too."""
    return x


@derivative_in_memory.defjvp
def _derivative_in_memory_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    if isinstance(dx, SymbolicZero) or not jnp.size(x):
        return x, dx
    return x, _keep_p.bind(dx)


derivative_in_memory.defjvp(_derivative_in_memory_jvp, symbolic_zeros=True)
