"""The integrator's level machinery: compaction of the next level's rays, and levels run in
chunks that skip the chunks with no live ray (``jaxrt._integrator._compact``, ``_chunked``).

Chunking is an execution strategy only: the image and its derivatives must be the same, to
rounding, whatever the chunk size, in every branching mode; and a chunk with no live ray must
compute nothing."""

from __future__ import annotations

import dataclasses
import inspect
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxrt
from jaxrt import _integrator as I
from jaxrt import _render as R

GLASS = {
    "format": 1,
    "camera": {"eye": [0, 1.5, 4], "look_at": [0, 1, 0], "up": [0, 1, 0], "fov": 30, "width": 12, "height": 10},
    "render": {"spp": 4, "sampler": "stratified", "max_depth": 4},
    "background": [0.1, 0.2, 0.4], "ambient": 0.05,
    "materials": {"floor": {"rho": [0.7, 0.6, 0.5], "rho_r": 0.3},
                  "glass": {"rho_r": 1, "rho_t": [1, 0.9, 0.8], "eta": 1.5},
                  "gold": {"rho_r": [0.9, 0.7, 0.3], "rho_s": 0.5, "p": 20}},
    "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
               {"type": "sphere", "center": [-0.3, 1, 0], "radius": 0.6, "material": "glass"},
               {"type": "quad", "corner": [0.4, 0.2, -0.5], "edge1": [0.8, 0, 0], "edge2": [0, 1.2, 0],
                "material": "gold"}],
    "lights": [{"type": "point", "position": [2, 4, 3], "power": 200}],
}


def glass_scene(max_depth=4):
    """The GLASS scene; the plan-variant checks (slow set) render it at depth 2, which runs every
    kind of level (the camera's, the scan over levels, the last) in one program a fifth smaller
    to compile than depth 4's (tree branching: unrolled, its batches doubling per level)."""
    return jaxrt.scene_from_dict(dict(GLASS, render=dict(GLASS["render"], max_depth=max_depth)))


@pytest.fixture
def chunk(monkeypatch):
    """Render with a given chunk size: ``chunk(n)`` makes every plan use ``n`` rays per chunk."""
    make = R.make_plan

    def use(n):
        monkeypatch.setattr(R, "make_plan", lambda *a, **k: dataclasses.replace(make(*a, **k), chunk=n))
    return use


@pytest.mark.slow  # plan variants, each its own program (30-150 s)
@pytest.mark.parametrize("branching", ["wavefront", "tree", "sample"])
def test_chunked_levels_render_the_same_image(chunk, branching):
    scene = glass_scene(2)
    chunk(-1)
    whole, info = jaxrt.render(scene, branching=branching, return_info=True)
    whole = np.asarray(whole)
    assert whole.max() > 0.05 and float(info["dropped_weight"]) == 0.0
    for n in (64, 200):  # levels after the first hold 960 slots: 15 whole chunks, or a partial last one
        chunk(n)
        image, info = jaxrt.render(scene, branching=branching, return_info=True)
        np.testing.assert_allclose(np.asarray(image), whole, rtol=1e-12, atol=1e-14)
        assert float(info["dropped_weight"]) == 0.0


@pytest.mark.slow  # plan variants, each its own program (30-150 s)
def test_chunked_levels_give_the_same_gradients_in_both_modes(chunk):
    scene = glass_scene(2)
    paths = ("glass.eta", "glass.rho_t", "floor.rho", "gold.rho_r", "gold.p")
    p0 = {k: jnp.asarray(scene.params[k]) for k in paths}

    def loss(p):
        return jnp.sum(jaxrt.render(scene, p) ** 2)

    chunk(-1)
    g_whole = jax.grad(loss)(p0)
    chunk(16)
    g_chunk = jax.grad(loss)(p0)
    for k in paths:
        np.testing.assert_allclose(np.asarray(g_chunk[k]), np.asarray(g_whole[k]), rtol=1e-10, atol=1e-12)
        assert np.all(np.isfinite(np.asarray(g_chunk[k])))
    # forward mode through the chunks: the directional derivative along a tangent of every
    # parameter is the whole levels' gradient dotted with it (the whole levels' gradients are
    # checked against finite differences in test_gradients.py: this test compiles two programs
    # fewer than check_grads' forward, JVP and VJP ones)
    rng = np.random.default_rng(0)
    t = {k: jnp.asarray(rng.uniform(0.5, 1.5, np.shape(v))) for k, v in p0.items()}
    _, d_chunk = jax.jvp(loss, (p0,), (t,))
    d_whole = sum(float(jnp.sum(g_whole[k] * t[k])) for k in paths)
    assert float(d_chunk) == pytest.approx(d_whole, rel=1e-10, abs=1e-12)


@pytest.mark.slow  # plan variants, each its own program (30-150 s)
@pytest.mark.parametrize("branching,capacity", [("wavefront", None), ("wavefront", 0.3), ("tree", None),
                                                ("sample", None)])
def test_lazy_reads_give_the_same_image_and_gradients(monkeypatch, branching, capacity):
    """Chunks that read their own rays from the level before (``Plan.lazy``, chosen when nothing
    is differentiated) render what the read-whole-level program renders, overflowing capacity
    and dropped weight included; differentiated anyway (checked on the overflowing wavefront,
    whose reads cover every case: interleaved branches, dropped rays), they give the same
    gradients."""
    scene = glass_scene(2)
    assert R.make_plan(scene).lazy and not R.make_plan(scene, ("glass.eta",)).lazy
    make = R.make_plan
    use = lambda lazy: monkeypatch.setattr(
        R, "make_plan", lambda *a, **k: dataclasses.replace(make(*a, **k), chunk=64, lazy=lazy))
    paths = ("glass.eta", "glass.rho_t", "floor.rho", "gold.rho_r")
    p0 = {k: jnp.asarray(scene.params[k]) for k in paths}
    loss = lambda p: jnp.sum(jaxrt.render(scene, p, branching=branching, capacity=capacity) ** 2)
    out = {}
    for lazy in (False, True):
        use(lazy)
        image, info = jaxrt.render(scene, branching=branching, capacity=capacity, return_info=True)
        out[lazy] = np.asarray(image), float(info["dropped_weight"]), (jax.grad(loss)(p0) if capacity else {})
    np.testing.assert_allclose(out[True][0], out[False][0], rtol=1e-12, atol=1e-14)
    assert out[True][1] == pytest.approx(out[False][1], rel=1e-12)
    assert (out[True][1] > 0) == (capacity is not None)  # the small capacity overflows
    for k in out[True][2]:
        np.testing.assert_allclose(np.asarray(out[True][2][k]), np.asarray(out[False][2][k]), rtol=1e-10,
                                   atol=1e-12)


def test_render_is_lazy_unless_a_parameter_is_traced(monkeypatch):
    """``render`` compiles the lazy (forward-only) program unless a parameter value is a tracer:
    concrete values, given or not, share one program; traced (under ``grad``, ``jit``, ``vmap``)
    it reads whole levels."""
    scene = jaxrt.scene_from_dict(GLASS)
    make, seen = R.make_plan, []
    monkeypatch.setattr(R, "make_plan", lambda *a, **k: seen.append(make(*a, **k)) or seen[-1])
    jaxrt.render(scene)
    jaxrt.render(scene, {"glass.eta": 1.6})
    jax.make_jaxpr(lambda e: jaxrt.render(scene, {"glass.eta": e}))(1.6)  # traced: under jit, grad, vmap
    assert [p.lazy for p in seen] == [True, True, False]
    assert [p.forward_only for p in seen] == [True, True, False]  # the levels' while loop: forward only
    assert dataclasses.replace(seen[1], lazy=False, forward_only=False, rounds_away=False) == seen[2]  # the only differences


def test_chunks_without_live_rays_compute_nothing():
    """Every chunk that holds a live ray runs the level, adds its contributions at the rays'
    pixel samples (two rays per sample here: a scatter-add, onto what the radiance held) and
    places its live children in the next level; no other chunk runs, adds or places anything.
    Placed chunk by chunk, the next level is what compacting the whole level gives, in both
    ways of reading the chunks."""
    n, chunk, live = 1000, 64, 300
    alive = np.zeros(n, bool)
    alive[:live] = True  # compacted: the live rays first
    v3 = lambda a: I.V3.of(jnp.asarray(a))
    rays = I.Rays(v3(np.arange(3 * n, dtype=float).reshape(n, 3)), v3(np.ones((n, 3)) / np.sqrt(3)),
                  v3(np.ones((n, 3))), jnp.arange(n, dtype=jnp.int32) // 2, jnp.asarray(alive))
    calls = []

    def level(r):
        jax.debug.callback(lambda a: calls.append(int(np.sum(a))), r.alive)
        contrib = I.where(r.alive, r.w * 2.0, 0.0)
        odd = r.alive & (r.sample % 2 == 1)  # every other sample's rays go on
        return contrib, I.Branches(r.o, r.sample, (r.d,), (r.w * 0.5,), (odd,))

    before = v3(np.full((n // 2, 3), 0.5))
    size = 400 + chunk  # room for one chunk's children past the capacity (``_place``)
    padded = -(-n // chunk) * chunk
    # the children in a new level (read from the scan's inputs, or lazily), or over the level's own slots
    for lazy, own in ((False, False), (True, False), (True, True)):
        calls.clear()
        run = lambda r, acc: I._chunked(level, r, chunk, acc, lambda s, br: I._place(s, br, 400),
                                        I._in_place(r) if own else I._sink(r, size), lazy)
        if own:  # no level-sized copy: the chunks write into the slots they read
            hlo = jax.jit(run).lower(rays, before).compile().as_text()
            assert not re.search(rf"= f64\[{padded}\]\{{0\}} copy\(", hlo)
        radiance, sink = jax.jit(run)(rays, before)
        jax.effects_barrier()
        assert len(calls) == -(-live // chunk)  # 5 chunks of 16 hold live rays
        assert sum(calls) == live
        radiance = np.asarray(radiance.stack())
        np.testing.assert_array_equal(radiance[:live // 2], 0.5 + 2 * 2.0)
        np.testing.assert_array_equal(radiance[live // 2:], 0.5)
        assert radiance.shape == (n // 2, 3)
        nxt = I._filled(sink, 400)
        whole, dropped = I._compact(I.Branches(rays.o, rays.sample, (rays.d,), (rays.w * 0.5,),
                                               (rays.alive & (rays.sample % 2 == 1),)), 400, size)
        assert int(np.sum(np.asarray(nxt.alive))) == 150 and float(sink.dropped) == float(dropped) == 0.0
        assert nxt.alive.shape == ((padded,) if own else (size,))
        for a, b in zip(jax.tree.leaves(nxt), jax.tree.leaves(whole)):
            np.testing.assert_array_equal(np.asarray(a)[:150], np.asarray(b)[:150])
            assert np.isfinite(np.asarray(a)).all()  # the dead slots hold real rays
        np.testing.assert_array_equal(np.asarray(nxt.alive)[:size], np.asarray(whole.alive))


def test_compaction_keeps_order_interleaves_branches_and_reports_what_does_not_fit():
    n = 6
    alive_r = np.array([1, 0, 1, 1, 0, 0], bool)
    alive_t = np.array([1, 1, 0, 1, 0, 1], bool)
    o = jnp.arange(n * 3, dtype=jnp.float64).reshape(n, 3)
    d_r, d_t = o + 100, o + 200
    w_r, w_t = jnp.full((n, 3), 0.5), jnp.full((n, 3), 0.25)
    v3 = I.V3.of
    br = I.Branches(v3(o), jnp.arange(n, dtype=jnp.int32) + 10, (v3(d_r), v3(d_t)), (v3(w_r), v3(w_t)),
                    (jnp.asarray(alive_r), jnp.asarray(alive_t)))
    order = [(0, 0), (0, 1), (1, 1), (2, 0), (3, 0), (3, 1), (5, 1)]  # (parent, branch), interleaved
    out, dropped = I._compact(br, 10)
    assert float(dropped) == 0.0
    np.testing.assert_array_equal(np.asarray(out.alive), [True] * 7 + [False] * 3)
    np.testing.assert_array_equal(np.asarray(out.sample)[:7], [10 + p for p, _ in order])
    np.testing.assert_array_equal(np.asarray(out.o.stack())[:7], np.asarray(o)[[p for p, _ in order]])
    np.testing.assert_array_equal(np.asarray(out.d.stack())[:7], [np.asarray((d_r, d_t)[b])[p] for p, b in order])
    np.testing.assert_array_equal(np.asarray(out.w.x)[:7], [(0.5, 0.25)[b] for _, b in order])
    small, dropped = I._compact(br, 4)  # the last three live rays do not fit: 0.5 + 0.25 + 0.25
    np.testing.assert_array_equal(np.asarray(small.sample), [10 + p for p, _ in order[:4]])
    assert np.asarray(small.alive).all()
    np.testing.assert_allclose(float(dropped), 1.0)
    # placed two parents at a time (``_place``, as a chunked level does): the same slots, the
    # same overflow
    for cap in (10, 4):
        sink = I._sink(I.Rays(br.o, br.d[0], br.w[0], br.sample, None), cap + 4)
        for j in range(0, n, 2):
            sink = I._place(sink, jax.tree.map(lambda a: a[j:j + 2], br), cap)
        placed, whole = I._filled(sink, cap), I._compact(br, cap, cap + 4)[0]
        live = min(cap, 7)
        np.testing.assert_array_equal(np.asarray(placed.alive), np.asarray(whole.alive))
        for a, b in zip(jax.tree.leaves(placed), jax.tree.leaves(whole)):
            np.testing.assert_array_equal(np.asarray(a)[:live], np.asarray(b)[:live])
        np.testing.assert_allclose(float(sink.dropped), 0.0 if cap == 10 else 1.0)
        assert int(sink.total) == 7


@pytest.mark.parametrize("cap", [10, 4])
def test_compaction_derivatives_move_each_kept_candidate_to_its_slot(cap):
    """``_compact`` scatters tangents to the slots (so that reverse mode gathers, ``_moved``):
    forward and reverse mode agree with central differences and with the plain gather's
    derivative on the kept rays, overflow included; the branches' tangents stay apart."""
    n = 6
    alive = (jnp.asarray([1, 0, 1, 1, 0, 0], bool), jnp.asarray([1, 1, 0, 1, 0, 1], bool))
    sample = jnp.arange(n, dtype=jnp.int32)
    key = jax.random.split(jax.random.key(3), 5)
    o, d_r, d_t, w_r, w_t = (jax.random.normal(k, (n, 3), jnp.float64) for k in key)
    live = min(cap, 7)

    def moved(o, d_r, d_t, w_r, w_t):
        br = I.Branches(I.V3.of(o), sample, (I.V3.of(d_r), I.V3.of(d_t)), (I.V3.of(w_r), I.V3.of(w_t)), alive)
        out = I._compact(br, cap)[0]
        return jnp.concatenate([out.o.stack(), out.d.stack(), out.w.stack()], axis=1)[:live]

    def gathered(o, d_r, d_t, w_r, w_t):  # the same rays by a plain gather of the kept candidates
        order = np.array([0, 1, 3, 4, 6, 7, 11])[:live]  # the live candidates, parent * 2 + branch
        parent, b = order // 2, order % 2
        d = jnp.where(b[:, None] == 1, d_t[parent], d_r[parent])
        w = jnp.where(b[:, None] == 1, w_t[parent], w_r[parent])
        return jnp.concatenate([o[parent], d, w], axis=1)

    args = (o, d_r, d_t, w_r, w_t)
    np.testing.assert_array_equal(np.asarray(moved(*args)), np.asarray(gathered(*args)))
    check_grads(moved, args, order=1, modes=("fwd", "rev"))
    tangents = tuple(jax.random.normal(k, (n, 3), jnp.float64) for k in jax.random.split(jax.random.key(4), 5))
    np.testing.assert_allclose(np.asarray(jax.jvp(moved, args, tangents)[1]),
                               np.asarray(jax.jvp(gathered, args, tangents)[1]), rtol=0, atol=1e-15)
    ct = jax.random.normal(jax.random.key(5), (live, 9), jnp.float64)
    for a, b in zip(jax.vjp(moved, *args)[1](ct), jax.vjp(gathered, *args)[1](ct)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-15)


@pytest.mark.parametrize("varied", [("glass.eta", "glass.rho_t"), ("floor.rho_r",), ("gold.rho_s",)])
def test_the_scan_over_levels_is_linearized_once(monkeypatch, varied):
    """``lax.scan`` finds its carries' nonzero tangents by a fixed point, one more pass over the
    whole level program for each carry that becomes differentiable in the body. The carries
    that will (the radiance; the rays' origins where a refracting ``eta`` varies) enter
    differentiable (``_differentiable_carry``), so no scan's body is linearized twice."""
    from jax._src.lax.control_flow import loops
    passes = []
    linearize = loops.ad.linearize_jaxpr

    def counted(jaxpr, *a, **k):
        if inspect.currentframe().f_back.f_code.co_name == "_scan_linearize":
            passes.append(id(jaxpr))
        return linearize(jaxpr, *a, **k)

    monkeypatch.setattr(loops.ad, "linearize_jaxpr", counted)
    scene = jaxrt.scene_from_dict(GLASS)
    p = {k: v for k, v in jaxrt.parameters(scene).items() if k in varied}
    jax.make_jaxpr(jax.grad(lambda p: jnp.sum(jaxrt.render(scene, p, max_depth=3))))(p)
    assert passes and len(passes) == len(set(passes))
