"""``jaxrt._tricks``: each trick is its plain counterpart in value and in both derivatives, does
what it is for (a fusion boundary, a gather in both modes, a tangent kept in memory), and can be
switched off: ``JAXRT_PLAIN`` and :func:`jaxrt.plain` give programs free of them, whose images and
gradients of the bundled scene and a glass scene equal the tricked ones to rounding."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxrt
from jaxrt import _tricks as T
from jaxrt._math import V3
from jaxrt._tricks import computed, derivative_in_memory, materialize, move

RNG = np.random.default_rng(7)
A = RNG.normal(size=(50, 3))
S = RNG.uniform(0.5, 2.0, size=50)


def test_materialize_is_the_identity_in_value_and_in_both_derivatives():
    tree = (V3.of(A), jnp.asarray(S), jnp.arange(50), jnp.asarray(S) > 1.0)
    out = jax.jit(materialize)(tree)
    for x, y in zip(jax.tree.leaves(tree), jax.tree.leaves(out)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # zeros, NaN and negative zero as the first element: the predicate is still true
    for first in (0.0, -0.0, np.nan, -np.inf):
        x = jnp.asarray(S).at[0].set(first)
        np.testing.assert_array_equal(np.asarray(jax.jit(materialize)(x)), np.asarray(x))
    np.testing.assert_array_equal(np.asarray(jax.jit(materialize)(jnp.zeros(4, bool))), np.zeros(4, bool))
    f = lambda s: jnp.sum(jnp.sin(materialize(V3.of(A) * s).stack()))
    check_grads(f, (jnp.asarray(S),), order=2, modes=("fwd", "rev"))
    # under vmap the cond becomes a select: still the identity
    np.testing.assert_allclose(np.asarray(jax.vmap(materialize)(jnp.asarray(A))), A)


def test_materialize_is_a_fusion_boundary():
    """The point of it: XLA may not recompute the producer of a materialized value in its
    consumers, so the compiled program holds a conditional."""
    f = lambda x: jnp.sum(materialize(jnp.sin(x) * 2.0)) + jnp.max(materialize(jnp.sin(x) * 2.0))
    text = jax.jit(f).lower(jnp.ones(1000)).compile().as_text()
    assert "conditional" in text


def test_computed_is_f_in_value_and_in_both_derivatives_and_keeps_symbolic_zeros():
    f = lambda x, y, i, c: (jnp.sin(x) * y + c, y * 2.0, i * 3)  # c: a Python number, a constant
    x, y, i = jnp.asarray(S), jnp.asarray(S)[::-1] + 1.0, jnp.arange(S.size)
    out = jax.jit(lambda x, y: computed(f, x, y, i, 0.5))(x, y)
    for a, b in zip(out, f(x, y, i, 0.5)):  # jit against op by op: rounding (fused multiply-adds)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)
    check_grads(lambda x, y: computed(f, x, y, i, 0.5)[0], (x, y), order=2, modes=("fwd", "rev"))
    check_grads(lambda x, y: jnp.sum(computed(f, x, y, i, 0.5)[1] * x), (x, y), order=1, modes=("fwd", "rev"))
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda x: computed(f, x, y, i, 0.5)[0])(jnp.stack([x, 2 * x]))),
                               np.asarray(jnp.stack([f(x, y, i, 0.5)[0], f(2 * x, y, i, 0.5)[0]])))
    # a result that depends on no differentiated argument has no tangent: differentiated in x
    # only, the JVP of ``out[1] * x`` has no ``0 * x`` (``materialize``'s rule makes the zero)
    muls = lambda fn: str(jax.make_jaxpr(lambda x, t: jax.jvp(fn, (x,), (t,)))(x, x)).count(" mul ")
    assert muls(lambda x: computed(f, x, y, i, 0.5)[1] * x) == muls(lambda x: materialize(f(x, y, i, 0.5))[1] * x) - 1


def test_computed_is_a_fusion_boundary_without_a_copy():
    """Its point: consumers read ``f``'s results from memory (the compiled program keeps the
    conditional, ``f`` in it once, even where ``f`` is elementwise and XLA would turn a two-way
    conditional into a select), and nothing is copied; also inlined into a caller's ``jit`` whose
    arrays are constants (the predicate is not folded) and under ``vmap``."""
    f = lambda x: jnp.sin(x) * 2.0 + jnp.cos(x)
    g = lambda x: (lambda s: jnp.sum(s) + jnp.max(s))(computed(f, x))

    def check(text):
        assert " conditional(" in text and text.count(" sine(") == 1
        assert "f32[1000]{0} copy(" not in text

    check(jax.jit(g).lower(jnp.ones(1000, jnp.float32)).compile().as_text())
    c = jnp.ones(1000, jnp.float32)
    check(jax.jit(lambda s: jax.jit(g)(c) * s).lower(1.0).compile().as_text())
    vm = jax.jit(jax.vmap(g)).lower(jnp.ones((2, 1000), jnp.float32)).compile().as_text()
    assert " conditional(" in vm and vm.count(" sine(") == 1
    # nothing traced to decide on: f itself, folded by XLA
    np.testing.assert_allclose(np.asarray(jax.jit(lambda: computed(f, np.ones(3)))()), f(np.ones(3)), rtol=1e-6)


def test_move_is_the_compaction_gather_and_stays_a_gather_in_both_modes():
    """``move`` (a compaction's tangent map): slots filled by ``src``, zero where no candidate
    fills them; forward and reverse mode against differences (order 2), the reverse mode a
    gather by ``slot`` (no scatter in the gradient's program); under ``vmap`` and ``jacfwd``."""
    src = jnp.asarray([0, 2, 3, 0])  # slots 0-2 hold candidates 0, 2, 3; slot 3 is dead
    slot = jnp.asarray([0, 4, 1, 2])  # candidate 1 has no slot (4 = len(src))
    x = jnp.asarray([1.0, 2.0, 3.0, 4.0], jnp.float64)
    np.testing.assert_array_equal(np.asarray(move(x, src, slot)), [1.0, 3.0, 4.0, 0.0])
    np.testing.assert_array_equal(np.asarray(jax.jit(move)(x, src, slot)), [1.0, 3.0, 4.0, 0.0])
    f = lambda x: move(x * x, src, slot)
    check_grads(f, (x,), order=2, modes=("fwd", "rev"))
    expect = np.zeros((4, 4))
    expect[0, 0], expect[1, 2], expect[2, 3] = 2.0, 6.0, 8.0
    np.testing.assert_allclose(np.asarray(jax.jacfwd(f)(x)), expect)
    np.testing.assert_allclose(np.asarray(jax.jacrev(f)(x)), expect)
    batch = jnp.stack([x, 2 * x])
    np.testing.assert_array_equal(np.asarray(jax.vmap(lambda x: move(x, src, slot))(batch)),
                                  [[1.0, 3.0, 4.0, 0.0], [2.0, 6.0, 8.0, 0.0]])
    # per-batch permutations (vmapped indices) take the plain gather
    np.testing.assert_array_equal(np.asarray(jax.vmap(move)(batch, jnp.stack([src, src]), jnp.stack([slot, slot]))),
                                  [[1.0, 3.0, 4.0, 0.0], [2.0, 6.0, 8.0, 0.0]])
    text = str(jax.make_jaxpr(jax.grad(lambda x: jnp.sum(f(x) * jnp.arange(4.0))))(x))
    assert "jaxrt_unmove" in text and "scatter" not in text
    hlo = jax.jit(jax.grad(lambda x: jnp.sum(f(x) * jnp.arange(4.0)))).lower(x).as_text()
    assert "scatter" not in hlo


def test_derivative_in_memory_is_the_identity_whose_derivatives_pass_a_conditional():
    """``derivative_in_memory``: the value itself; derivatives in both modes against differences
    (order 2) and exact Jacobians; the tangent and, transposed, the cotangent pass through a
    conditional (the fusion boundary), a symbolic-zero tangent passes through as none; under
    ``vmap`` (a batched predicate: a select, same values) and ``jit``."""
    x = jnp.asarray([0.5, -1.0, 2.0], jnp.float64)
    np.testing.assert_array_equal(np.asarray(derivative_in_memory(x)), np.asarray(x))
    np.testing.assert_array_equal(np.asarray(jax.jit(derivative_in_memory)(x)), np.asarray(x))
    f = lambda x: jnp.sin(derivative_in_memory(x * x)) * x
    check_grads(f, (x,), order=2, modes=("fwd", "rev"))
    exact = np.diag(np.cos(np.asarray(x) ** 2) * 2 * np.asarray(x) ** 2 + np.sin(np.asarray(x) ** 2))
    np.testing.assert_allclose(np.asarray(jax.jacfwd(f)(x)), exact, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(jax.jacrev(f)(x)), exact, rtol=1e-13)
    loss = lambda x: jnp.sum(f(x))
    assert "jaxrt_keep" in str(jax.make_jaxpr(jax.grad(loss))(x))
    assert "jaxrt_keep" in str(jax.make_jaxpr(lambda x, t: jax.jvp(f, (x,), (t,)))(x, x))
    assert "case" in jax.jit(jax.grad(loss)).lower(x).as_text()  # lowered as a conditional
    # no tangent, no boundary: a value that nothing differentiates costs nothing
    g = lambda y, c: derivative_in_memory(jax.lax.stop_gradient(c) * 2.0) + y
    assert "jaxrt_keep" not in str(jax.make_jaxpr(jax.grad(lambda y, c: jnp.sum(g(y, c))))(x, x))
    # batched both ways round: vmap of grad, and grad of vmap (a conditional on a batched predicate
    # would become a select with stop_gradient operands, which cannot be transposed)
    batch = jnp.stack([x, 2 * x])
    each = np.stack([np.asarray(jax.grad(loss)(b)) for b in batch])
    np.testing.assert_allclose(np.asarray(jax.vmap(jax.grad(loss))(batch)), each, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(jax.grad(lambda b: jnp.sum(jax.vmap(loss)(b)))(batch)), each, rtol=1e-13)
    check_grads(jax.vmap(f), (batch,), order=2, modes=("fwd", "rev"))
    # edges: zero, a huge value and an empty array stay finite and exact
    for y in (jnp.zeros(3), jnp.full(3, 1e300), jnp.zeros((0,))):
        assert np.all(np.isfinite(np.asarray(jax.grad(lambda y: jnp.sum(derivative_in_memory(y)))(y))))


def test_the_switch_reads_the_environment_and_names_what_it_does_not_know():
    code = ("import jaxrt, jaxrt._tricks as T; print(','.join(T.active()) or '-')")
    run = lambda value: subprocess.run([sys.executable, "-c", code], env={**os.environ, "JAXRT_PLAIN": value},
                                       capture_output=True, text=True)
    assert run("1").stdout.strip() == "-"
    assert run("0").stdout.strip() == ",".join(T.TRICKS)
    assert run("gather_tangent ").stdout.strip() == "fusion_boundary,tangent_in_memory"
    bad = run("fusion_boundary,fast")
    assert bad.returncode != 0 and "JAXRT_PLAIN" in bad.stderr and "'fast'" in bad.stderr
    with pytest.raises(ValueError, match="unknown trick"):
        with jaxrt.plain("fast"):
            pass


def test_plain_turns_every_trick_off_for_the_programs_traced_inside_and_nests():
    x = jnp.asarray(S)
    src, slot = jnp.asarray([0, 2, 3, 0]), jnp.asarray([0, 4, 1, 2])
    f = lambda x: jnp.sum(computed(jnp.sin, x)) + jnp.sum(derivative_in_memory(x * x)) + jnp.sum(move(x[:4], src, slot))
    tricked = str(jax.make_jaxpr(jax.grad(f))(x))
    assert "jaxrt_unmove" in tricked and "jaxrt_keep" in tricked and "cond" in tricked
    with jaxrt.plain():
        assert T.active() == ()
        text = str(jax.make_jaxpr(jax.grad(f))(x))
        assert "jaxrt_" not in text and "cond" not in text and "optimization_barrier" not in text
        plain_grad = jax.grad(f)(x)
    with jaxrt.plain("gather_tangent"):
        assert "gather_tangent" not in T.active() and "fusion_boundary" in T.active()
        with jaxrt.plain():
            assert T.active() == ()
        assert "fusion_boundary" in T.active()
    assert T.active() == tuple(t for t in T.TRICKS if T._available(t))
    np.testing.assert_allclose(np.asarray(plain_grad), np.asarray(jax.grad(f)(x)), rtol=1e-14)


def _scene(name, width, height, spp, depth):
    with open(os.path.join(os.path.dirname(jaxrt.__file__), "scenes", f"{name}.json")) as f:
        doc = json.load(f)
    doc["camera"].update(width=width, height=height)
    doc["render"].update(spp=spp, max_depth=depth)
    return jaxrt.scene_from_dict(doc)


def _both_ways(scene, keys, forward_mode=True):
    """With the tricks and without: the image, the loss gradient (reverse mode) and, with
    ``forward_mode``, a forward-mode derivative of the image (the image then comes with it; else
    with the gradient, as its auxiliary output)."""
    p0 = {k: jnp.asarray(scene.params[k]) for k in keys}
    target = jnp.asarray(np.linspace(0.0, 0.5, scene.camera.height * scene.camera.width * 3)).reshape(
        scene.camera.height, scene.camera.width, 3)

    def loss(p):
        image = jaxrt.render(scene, p)
        return jnp.mean((image - target) ** 2), image

    tangent = {k: jnp.ones_like(v) * (0.1 + 0.05 * i) for i, (k, v) in enumerate(p0.items())}
    results = []
    for plain in (False, True):
        with (jaxrt.plain() if plain else contextlib.nullcontext()):
            (value, image), grad = jax.jit(jax.value_and_grad(loss, has_aux=True))(p0)
            dimage = None
            if forward_mode:
                image, dimage = jax.jit(lambda p, t: jax.jvp(lambda q: jaxrt.render(scene, q), (p,), (t,)))(p0, tangent)
        results.append((image, value, grad, dimage))
    return results


def _assert_equal_to_rounding(tricked, plain, keys):
    (im, v, g, dim), (im_p, v_p, g_p, dim_p) = tricked, plain
    np.testing.assert_allclose(np.asarray(im_p), np.asarray(im), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(float(v_p), float(v), rtol=1e-12)
    for k in keys:
        assert np.all(np.isfinite(np.asarray(g[k]))) and np.all(np.isfinite(np.asarray(g_p[k])))
        np.testing.assert_allclose(np.asarray(g_p[k]), np.asarray(g[k]), rtol=1e-10, atol=1e-14, err_msg=k)
    if dim is not None:
        assert np.all(np.isfinite(np.asarray(dim)))
        np.testing.assert_allclose(np.asarray(dim_p), np.asarray(dim), rtol=1e-10, atol=1e-13)


@pytest.mark.slow  # 50 s; the README's command keeps the per-trick equality checks above
def test_the_bundled_scene_renders_and_differentiates_the_same_without_the_tricks():
    """The default scene (Phong plastic, glass sphere, mirror floor) at a small size, in float64:
    the image and the loss gradient w.r.t. the four fitted parameters equal, to rounding, with
    every trick and with none (one program each way; forward mode: the glass scene's test)."""
    scene = _scene("default", 24, 18, 1, 2)  # depth 2: the loop over levels (the camera's in it) and the last level
    keys = ("plastic.rho", "plastic.rho_s", "plastic.p", "glass.eta")
    tricked, plain = _both_ways(scene, keys, forward_mode=False)
    _assert_equal_to_rounding(tricked, plain, keys)


@pytest.mark.slow  # four programs of a mirror + glass scene
def test_the_glass_scene_renders_and_differentiates_the_same_without_the_tricks():
    """The Mitsuba comparison's glass scene (a mirror and a glass sphere: compacted chunked
    levels, refraction), its reflectances and ``eta``, in both modes (reverse and forward)."""
    scene = _scene("glass", 24, 24, 1, 2)
    keys = ("mirror.rho_r", "glass.rho_t", "glass.eta")
    tricked, plain = _both_ways(scene, keys)
    _assert_equal_to_rounding(tricked, plain, keys)
