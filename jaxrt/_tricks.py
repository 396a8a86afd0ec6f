"""The renderer's tricks: the one module whose code leans on JAX internals or on XLA:CPU behaviour.

Each trick buys time on a figure a user sees and has a plain counterpart in public JAX with the
same values and derivatives (to rounding; ``tests/test_tricks.py`` renders and differentiates the
bundled scene and a glass scene both ways). ``JAXRT_PLAIN=1`` in the environment turns every trick
off; ``JAXRT_PLAIN=name,name`` turns off the named ones; :func:`plain` does the same for the
programs traced inside it. A trick whose JAX internals are not the expected ones (another JAX) is
off, never an error. The switch is read when a program is traced: the render's plan records the
active tricks, so a program traced with them and one traced without are two programs.

What each trick buys, measured with ``python benchmarks/bench_tricks.py`` (forward and gradient
times of the Mitsuba comparison scenes, each trick off in turn, one process; ``docs/bench/tricks.md``):

``fusion_boundary``
    :func:`computed` and :func:`materialize`: a value computed into memory once, where XLA would
    fuse its producer into every consumer and run it again in each. XLA:CPU drops optimization
    barriers before fusion, but always materializes a conditional's operands and results: the
    value is routed through a ``lax.switch`` whose index is always 1 (a predicate it cannot fold:
    a bitcast behind an optimization barrier; three branches, since a two-way conditional of
    elementwise branches is simplified into a select). Its JVP rule keeps symbolic zeros through
    ``jax._src.interpreters.ad.jvp_jaxpr``. Without it (128x128, spp 4, float32) a forward render
    takes 2.6x the time on the bundled scene, 2.7x on glass, 3.9x on mirrors; the bundled scene's
    gradient 1.15x, and the glass scene's gradient compiles in 23 s instead of 18 s.
``gather_tangent``
    :func:`move`: the compaction's gather differentiated as a gather in both modes, through two
    linear primitives (``jaxrt_move``, ``jaxrt_unmove``), each the other's transpose; plain JAX
    transposes the gather into a scatter-add, a serial loop on XLA:CPU. Without it the glass
    scene's gradient takes 1.19x the time (mirrors 1.09x, the bundled scene 1.06x).
``tangent_in_memory``
    :func:`derivative_in_memory`: a tangent and its cotangent computed into memory (the
    ``jaxrt_keep`` primitive, a linear identity lowered as a conditional), so the Fresnel and
    refraction derivative chain is not rerun by every consumer of the rays' origins and
    directions. Without it the glass scene's gradient (256x256, spp 4) takes 1.14x the time;
    at 128x128 1.03x, the bundled scene 1.06x.

One more was measured and removed, buying less than 10% (``docs/bench/tricks.md``): ``lax.cond``
linearized with its operand residuals forwarded (JAX's rule, ``jax._src.lax.control_flow.
conditionals._cond_linearize``, swapped while a render traced): without it the gradients take
1.00-1.08x the time, and compile faster.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap
from jax.custom_derivatives import SymbolicZero

TRICKS = ("fusion_boundary", "gather_tangent", "tangent_in_memory")
ENV = "JAXRT_PLAIN"


def _off_from_env() -> frozenset:
    value = os.environ.get(ENV, "").strip()
    if value.lower() in ("", "0", "false", "no"):
        return frozenset()
    if value.lower() in ("1", "true", "yes", "all"):
        return frozenset(TRICKS)
    names = {v.strip() for v in value.split(",") if v.strip()}
    unknown = sorted(names - set(TRICKS))
    if unknown:
        raise ValueError(f"{ENV}={value!r}: unknown trick(s) {unknown}; use 1 (all) or a comma list of {list(TRICKS)}")
    return frozenset(names)


_state = {"off": _off_from_env()}
_lock = threading.RLock()


@contextlib.contextmanager
def plain(*names: str):
    """Programs traced inside run without the named tricks (every trick when none is named).

    Re-entrant; process-wide while active (a program another thread traces meanwhile may be
    traced either way: both give the same values)."""
    unknown = sorted(set(names) - set(TRICKS))
    if unknown:
        raise ValueError(f"unknown trick(s) {unknown}; the tricks are {list(TRICKS)}")
    with _lock:
        before = _state["off"]
        _state["off"] = before | frozenset(names or TRICKS)
    try:
        yield
    finally:
        with _lock:
            _state["off"] = before


def on(name: str) -> bool:
    """Whether the trick ``name`` is switched on and this JAX has what it needs."""
    return name not in _state["off"] and _available(name)


def active() -> tuple[str, ...]:
    """The tricks in use for programs traced now (part of every render plan)."""
    return tuple(t for t in TRICKS if on(t))


@functools.cache
def _available(name: str) -> bool:
    if name == "fusion_boundary":
        return _jvp_jaxpr() is not None
    if name == "gather_tangent":
        return _permutation_primitives() is not None
    if name == "tangent_in_memory":
        return _keep_primitive() is not None
    raise ValueError(f"unknown trick {name!r}")


@functools.cache
def _jvp_jaxpr():
    try:
        from jax._src.interpreters.ad import jvp_jaxpr
        return jvp_jaxpr
    except ImportError:
        return None


# --------------------------------------------------------------------------- fusion_boundary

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
    if not on("fusion_boundary") or not any(jnp.size(a) for a in jax.tree.leaves(tree)):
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
    if not on("fusion_boundary"):
        return f(*args)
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
        jvp, out_nz = _jvp_jaxpr()(closed, nz, instantiate=False)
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




def materialize_by(tree, token):
    """``tree``, computed into memory (as :func:`materialize`) inside a loop whose ``token >= 0``
    always holds (a loop counter): the predicate needs no barrier there."""
    if not on("fusion_boundary"):
        return tree
    return jax.lax.cond(token >= 0, lambda x: x, lambda x: jax.tree.map(jnp.zeros_like, x), tree)


# --------------------------------------------------------------------------- gather_tangent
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
        # an unbatched operand's dimension is None (``batching.not_mapped`` before jax 0.10.2)
        if ds is not None or dl is not None:  # per-batch permutations
            return jax.vmap(impl, in_axes=(dt, ds, dl))(t, src, slot), 0
        return prim.bind(jnp.moveaxis(t, dt, 0) if dt is not None else t, src, slot), (0 if dt is not None else None)

    ad.primitive_jvps[prim] = jvp
    batching.primitive_batchers[prim] = batch
    return prim


@functools.cache
def _permutation_primitives():
    """``(jaxrt_move, jaxrt_unmove)``, registered on first use; ``None`` where this JAX lacks the
    extension points."""
    try:
        from jax.interpreters import ad

        move_p = _linear_permutation("jaxrt_move", _move_impl, lambda src, slot: src.shape[0])
        unmove_p = _linear_permutation("jaxrt_unmove", _unmove_impl, lambda src, slot: slot.shape[0])

        def rule(other):
            def transpose(ct, t, src, slot):
                if type(ct) is ad.Zero:
                    return [None, None, None]
                return [other.bind(ad.instantiate_zeros(ct), src, slot), None, None]
            return transpose

        ad.primitive_transposes[move_p] = rule(unmove_p)
        ad.primitive_transposes[unmove_p] = rule(move_p)
        return move_p, unmove_p
    except (ImportError, AttributeError):
        return None


def move(t, src, slot):
    """The linear map ``t -> t[..., src]`` of a compaction (each slot ``i`` filled by candidate
    ``src[i]`` where ``slot[src[i]] == i``, zero elsewhere), transposed as a gather by ``slot``
    (``slot[c]``: candidate ``c``'s slot, ``len(src)`` or more where it has none)."""
    if not on("gather_tangent"):
        return _move_impl(t, src, slot)  # plain JAX: a gather, transposed into a scatter-add
    return _permutation_primitives()[0].bind(t, src, slot)


# --------------------------------------------------------------------------- tangent_in_memory

def _keep_impl(t):
    """``t`` itself, through a three-way ``lax.switch`` whose index is always 1 (``_always``): the
    conditional is a fusion boundary, so ``t`` is computed into memory where its consumers read it."""
    zeros = lambda t: jnp.zeros_like(t)
    return jax.lax.switch(_always(t).astype(jnp.int32), (zeros, lambda t: t, zeros), t)


@functools.cache
def _keep_primitive():
    """``jaxrt_keep``: the identity, lowered as :func:`_keep_impl`; linear, its own transpose, and
    batched as itself on the batched array. A primitive rather than the conditional itself: under
    ``vmap`` the predicate of a ``lax.switch`` on a batched array is batched, JAX turns the
    conditional into a select whose operands pass ``stop_gradient``, and that has no transpose."""
    try:
        from jax.extend.core import Primitive
        from jax.interpreters import ad, batching, mlir
    except ImportError:
        return None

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


def derivative_in_memory(x):
    """``x`` itself; with ``tangent_in_memory`` on, its derivatives are kept in memory
    (:func:`_derivative_in_memory`)."""
    return _derivative_in_memory(x) if on("tangent_in_memory") else x


@jax.custom_jvp
def _derivative_in_memory(x):
    """``x`` itself, whose tangent (forward mode) and cotangent (reverse mode) are computed into
    memory here, as :func:`computed` does for values: XLA fuses the derivative's shared chain into
    each consumer (in reverse mode, into the cotangent of every input it flows to) and runs it
    again in each. The tangent passes ``jaxrt_keep``, a linear identity lowered as a conditional
    (a fusion boundary) and transposed into itself, so the cotangent is kept in memory too."""
    return x


def _derivative_in_memory_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    if isinstance(dx, SymbolicZero) or not jnp.size(x):
        return x, dx
    return x, _keep_primitive().bind(dx)


_derivative_in_memory.defjvp(_derivative_in_memory_jvp, symbolic_zeros=True)
