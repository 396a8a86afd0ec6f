"""The building blocks of ``jaxrt._math``: V3 (vectors as components), ``select``, ``take`` and
``rows`` (few-equation selects and small-table lookups), ``tangent_zero`` and the counter-based
``uniform_at``."""

import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrt._camera import camera_rays, offsets
from jaxrt._math import (TAKE_SELECT_MAX, V3, as_v3, cross, dot, normalize, rows, scale, select, take, tangent_zero,
                         uniform_at, where)
from jaxrt._optics import reflect, refract
from jaxrt._shading import lambert, phong

RNG = np.random.default_rng(7)
A, B = RNG.normal(size=(50, 3)), RNG.normal(size=(50, 3))
S = RNG.uniform(0.5, 2.0, size=50)


def test_v3_arithmetic_and_helpers_equal_the_array_forms():
    a, b = V3.of(A), V3.of(B)
    np.testing.assert_allclose((a + b).stack(), A + B)
    np.testing.assert_allclose((a - 2.0).stack(), A - 2.0)
    np.testing.assert_allclose((1.0 - a).stack(), 1.0 - A)
    np.testing.assert_allclose((a * b / 3.0).stack(), A * B / 3.0)
    np.testing.assert_allclose((2.0 / (a * a + 1.0)).stack(), 2.0 / (A * A + 1.0))
    np.testing.assert_allclose((-a).stack(), -A)
    np.testing.assert_allclose((a * S).stack(), A * S[:, None])  # an (N,) field scales every component
    np.testing.assert_allclose(dot(a, b), np.sum(A * B, -1))
    np.testing.assert_allclose(cross(a, b).stack(), np.cross(A, B))
    np.testing.assert_allclose(normalize(a).stack(), np.asarray(normalize(jnp.asarray(A))))
    np.testing.assert_allclose(scale(a, S).stack(), np.asarray(scale(jnp.asarray(A), S)))
    c = S > 1.0
    np.testing.assert_allclose(where(c, a, b).stack(), np.where(c[:, None], A, B))
    np.testing.assert_allclose(where(c, a, 0.0).stack(), np.where(c[:, None], A, 0.0))
    np.testing.assert_allclose(a[3:7].stack(), A[3:7])
    idx = np.array([4, 4, 0, 9])
    np.testing.assert_allclose(a[idx].stack(), A[idx])
    assert as_v3(a) is a and a.shape == (50,)
    # a pytree: jit, tree.map and vmap see three leaves
    assert len(jax.tree.leaves(a)) == 3
    np.testing.assert_allclose(jax.jit(lambda v: v * 2.0)(a).stack(), 2 * A)


def test_shading_and_optics_give_the_same_values_on_v3_and_on_arrays():
    n = np.asarray(normalize(jnp.asarray(A)))
    v = np.asarray(normalize(jnp.asarray(B)))
    v = np.where(np.sum(n * v, -1, keepdims=True) < 0, -v, v)  # v on n's side
    rho = RNG.uniform(0, 1, size=(50, 3))
    li = RNG.uniform(0, 3, size=(50, 3))
    l = np.asarray(normalize(jnp.asarray(RNG.normal(size=(50, 3)))))
    ratio = RNG.uniform(0.6, 1.6, size=50)
    pairs = [
        (lambert(rho, li, n, l), lambert(V3.of(rho), V3.of(li), V3.of(n), V3.of(l))),
        (phong(rho, 20.0, li, n, l, v), phong(V3.of(rho), 20.0, V3.of(li), V3.of(n), V3.of(l), V3.of(v))),
        (reflect(v, n), reflect(V3.of(v), V3.of(n))),
        (refract(v, n, ratio)[0], refract(V3.of(v), V3.of(n), ratio)[0]),
    ]
    for arrays, comps in pairs:
        np.testing.assert_allclose(comps.stack(), arrays, rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(refract(v, n, ratio)[1], refract(V3.of(v), V3.of(n), ratio)[1])


@pytest.mark.parametrize("x64", [False, True])
def test_select_equals_jnp_where_in_value_dtype_and_gradient(x64):
    with jax.enable_x64(x64):
        x = jnp.asarray(A[:, 0])
        c = x > 0
        cases = [(c, x, 0.0), (c, 1.0, x), (c, -1.0, 1.0), (c, x, jnp.inf), (c[:, None], jnp.asarray(A), 0.0),
                 (c, jnp.arange(50), 7), (c, x.astype(jnp.float32), x), (jnp.asarray(True), x, 2 * x),
                 (c.astype(jnp.int32), x, -x), (c, c, ~c)]
        for args in cases:
            want, got = jnp.where(*args), select(*args)
            assert got.shape == want.shape and got.dtype == want.dtype, args
            np.testing.assert_array_equal(got, want)
        f = lambda x: jnp.sum(select(x > 0, jnp.sin(x), x * x) * select(x < 1, 2.0, x))
        g = lambda x: jnp.sum(jnp.where(x > 0, jnp.sin(x), x * x) * jnp.where(x < 1, 2.0, x))
        np.testing.assert_allclose(jax.grad(f)(x), jax.grad(g)(x), rtol=1e-6)
        # one select_n, no nested jit
        eqns = jax.make_jaxpr(lambda x: select(x > 0, x, 0.0))(x).jaxpr.eqns
        assert [e.primitive.name for e in eqns if e.primitive.name in ("select_n", "jit", "pjit")] == ["select_n"]


@pytest.mark.parametrize("n", [1, 2, 5, TAKE_SELECT_MAX, TAKE_SELECT_MAX + 1])
def test_take_reads_rows_like_indexing_and_rows_splits_them(n):
    table = RNG.normal(size=(n, 3))
    index = RNG.integers(-1, n + 1, size=(7, 11))  # -1 and n: outside, read the nearest row
    want = table[np.clip(index, 0, n - 1)]
    np.testing.assert_array_equal(take(jnp.asarray(table), index), want)  # (R, 3) array
    v = take(V3.of(table), jnp.asarray(index))  # V3 of (R,) tables
    np.testing.assert_array_equal(v.stack(), want)
    np.testing.assert_array_equal(take(jnp.asarray(table[:, 0]), 3 % n), table[3 % n, 0])  # scalar index
    np.testing.assert_array_equal(take(np.arange(n) > 0, index), (np.clip(index, 0, n - 1) > 0))  # bools
    assert [np.asarray(r).tolist() for r in rows(jnp.asarray(table))] == table.tolist()
    np.testing.assert_array_equal(np.stack([r.stack() for r in rows(V3.of(table))]), np.asarray(V3.of(table).stack()))
    # the gradient of a lookup sums each row's cotangents (the gather's, whichever route)
    w = jnp.asarray(RNG.normal(size=(7, 11)))
    g = jax.grad(lambda t: jnp.sum(take(t, index) * w[..., None]))(jnp.asarray(table))
    want_g = np.zeros((n, 3))
    np.add.at(want_g, np.clip(index, 0, n - 1), np.asarray(w)[..., None] * np.ones(3))
    np.testing.assert_allclose(g, want_g, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("n", [1, 2, 5, TAKE_SELECT_MAX + 1])
def test_take_of_a_table_given_row_by_row_reads_the_same_and_differentiates_only_its_varied_rows(n):
    """A table given as a tuple of rows (``Materials``) reads like the stacked array, and its
    derivative sums cotangents only for the rows that have a tangent: with one varied row of
    five, the reverse pass stages one reduction for it, not five."""
    table = RNG.normal(size=(n, 3))
    index = jnp.asarray(RNG.integers(-1, n + 1, size=(7, 11)))
    rows_ = tuple(jnp.asarray(r) for r in table)
    np.testing.assert_array_equal(take(rows_, index), take(jnp.asarray(table), index))
    v3 = V3(*(tuple(jnp.asarray(r[c]) for r in table) for c in range(3)))
    np.testing.assert_array_equal(take(v3, index).stack(), take(V3.of(table), index).stack())
    w = jnp.asarray(RNG.normal(size=(7, 11)))
    g = jax.grad(lambda r: jnp.sum(take((*rows_[:-1], r), index) * w[..., None]))(rows_[-1])
    want = np.zeros((n, 3))
    np.add.at(want, np.clip(np.asarray(index), 0, n - 1), np.asarray(w)[..., None] * np.ones(3))
    np.testing.assert_allclose(g, want[-1], rtol=1e-5, atol=1e-5)
    if n == 5:
        col = tuple(jnp.asarray(r[0]) for r in table)
        count = lambda f, x: str(jax.make_jaxpr(jax.grad(f))(x)).count("reduce_sum")
        by_rows = count(lambda x: jnp.sum(take((*col[:2], x, *col[3:]), index) * w), col[2])
        stacked = count(lambda x: jnp.sum(take(jnp.stack([*col[:2], x, *col[3:]]), index) * w), col[2])
        assert (by_rows, stacked) == (2, n + 1)  # the loss's own sum, and one per row differentiated


def test_tangent_zero_is_exactly_zero_and_makes_a_carry_differentiable_from_the_start(monkeypatch):
    """``tangent_zero(like)``: 0.0 whatever ``like`` holds (inf and NaN included), derivative 0
    (finite), and a scan carry that starts at a constant and is made differentiable with it is
    linearized once instead of twice (``lax.scan``'s fixed point over the carries' nonzero
    tangents)."""
    for v in (1.5, np.inf, -np.inf, np.nan):
        like = {"a": jnp.asarray(v), "b": jnp.ones(3), "i": jnp.arange(2)}
        assert float(tangent_zero(like)) == 0.0
        g = jax.grad(lambda x: tangent_zero({"a": x, "i": jnp.arange(2)}) * 3.0)(jnp.asarray(v))
        assert float(g) == 0.0
    assert tangent_zero({"i": jnp.arange(2)}) == 0.0  # nothing differentiable

    from jax._src.lax.control_flow import loops
    passes = []
    linearize = loops.ad.linearize_jaxpr

    def counted(*a, **k):  # the scan's passes over its body, not the other programs linearized
        if inspect.currentframe().f_back.f_code.co_name == "_scan_linearize":
            passes.append(1)
        return linearize(*a, **k)

    monkeypatch.setattr(loops.ad, "linearize_jaxpr", counted)

    def f(x, inst):
        c0 = jnp.zeros(3) + (tangent_zero(x) if inst else 0.0)
        return jnp.sum(jax.lax.scan(lambda c, _: (c * 0.5 + x, None), c0, None, length=3)[0])

    count = {}
    for inst in (False, True):
        passes.clear()
        g = jax.grad(f)(2.0, inst)
        count[inst] = len(passes)
        np.testing.assert_allclose(float(g), 3 * 1.75, rtol=1e-6)  # c3 = 1.75 x per component
    assert count == {False: 2, True: 1}


def test_uniform_at_depends_only_on_key_and_index_and_is_uniform():
    key = jax.random.key(3)
    idx = jnp.arange(200_000)
    u = np.asarray(uniform_at(key, idx, (), jnp.float64))
    assert u.min() >= 0 and u.max() < 1
    # moments and a 20-bin histogram of a uniform variable (200k draws: 5 sigma bounds)
    assert abs(u.mean() - 0.5) < 5 * np.sqrt(1 / 12 / u.size)
    counts = np.histogram(u, bins=20, range=(0, 1))[0]
    assert np.all(np.abs(counts - u.size / 20) < 5 * np.sqrt(u.size / 20))
    # neighbours are uncorrelated
    assert abs(np.corrcoef(u[:-1], u[1:])[0, 1]) < 0.01
    # the same numbers for an index wherever it sits in the batch, other numbers for another key
    perm = RNG.permutation(1000)
    np.testing.assert_array_equal(np.asarray(uniform_at(key, idx[:1000][perm], (), jnp.float64)), u[:1000][perm])
    assert not np.allclose(np.asarray(uniform_at(jax.random.key(4), idx[:1000], (), jnp.float64)), u[:1000])
    # shaped draws: index i's block of 6 is the counters 6 i .. 6 i + 5
    blocks = np.asarray(uniform_at(key, jnp.arange(10), (3, 2), jnp.float64)).reshape(-1)
    np.testing.assert_array_equal(blocks, np.asarray(uniform_at(key, jnp.arange(60), (), jnp.float64)))
    with jax.enable_x64(False):
        u32 = np.asarray(uniform_at(key, idx[:1000], (), jnp.float32))
        assert u32.dtype == np.float32 and u32.min() >= 0 and u32.max() < 1


@pytest.mark.parametrize("sampler,spp", [("center", 1), ("grid", 4), ("stratified", 9), ("random", 3)])
def test_camera_rays_put_each_sample_where_offsets_says(sampler, spp):
    """The camera computes its samples on flat arrays; they are exactly the sub-pixel positions
    of :func:`offsets` (the per-pixel description the tests of the format check)."""

    class Cam:
        eye, look_at, up, fov, width, height = (0.0, 1.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 40.0, 5, 4

    key = jax.random.key(11)
    o, d = camera_rays(Cam, sampler, spp, key, jnp.float64)
    off = np.asarray(offsets(sampler, spp, key, jnp.arange(20), jnp.float64)).reshape(4, 5, -1, 2)
    x = np.arange(5)[None, :, None] + off[..., 0]
    y = np.arange(4)[:, None, None] + off[..., 1]
    tan = np.tan(np.radians(40.0) / 2)
    a, b = ((2 * x / 5 - 1) * tan * 5 / 4).reshape(-1), ((1 - 2 * y / 4) * tan).reshape(-1)
    f = -np.array([0.0, 1.0, 3.0]) / np.linalg.norm([0.0, 1.0, 3.0])
    r = np.cross(f, [0.0, 1.0, 0.0]); r /= np.linalg.norm(r)
    u = np.cross(r, f)
    want = f + a[:, None] * r + b[:, None] * u
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    np.testing.assert_allclose(d.stack(), want, atol=1e-14)
    np.testing.assert_array_equal(o.stack(), np.broadcast_to([0.0, 1.0, 3.0], want.shape))


def test_refract_with_the_cosine_given_is_refract():
    """``refract(v, n, ratio, vn)`` with ``vn = v.n`` (the integrator passes its cosine, whose
    derivative it keeps in memory) is the same function, values and derivatives."""
    v, n = normalize(V3.of(A[:10])), normalize(V3.of(B[:10]))
    n = where(dot(n, v) < 0, -n, n)
    ratio = jnp.asarray(1 / 1.5, jnp.float64)
    t0, tir0 = refract(v, n, ratio)
    t1, tir1 = refract(v, n, ratio, dot(v, n))
    np.testing.assert_array_equal(np.asarray(t0.stack()), np.asarray(t1.stack()))
    np.testing.assert_array_equal(np.asarray(tir0), np.asarray(tir1))
    g0 = jax.grad(lambda r: jnp.sum(refract(v, n, r)[0].stack()))(ratio)
    g1 = jax.grad(lambda r: jnp.sum(refract(v, n, r, dot(v, n))[0].stack()))(ratio)
    np.testing.assert_allclose(float(g0), float(g1), rtol=1e-14)
