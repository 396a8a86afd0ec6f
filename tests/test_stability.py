"""Stability at the extremes: every value and every gradient (reverse mode ``jax.grad`` and
forward mode ``jax.jacfwd``) is finite, in float64 and in the float32 default path, and agrees
with central finite differences wherever the function is smooth there.

The grid: Phong exponents p in {0.5, 1, 100, 1e4} with ``max(0, v.r)^p`` at and near 0; rho and
rho_s at 0 and 1; eta in {1 exactly, 1 + 1e-6, 1.5, 4}; rays exactly at the critical angle and
one rounding step either side; grazing incidence; the shadow terminator ``n.l = 0``; a point
light 1e-3 and 1e3 away; scenes scaled by 1e-3 and 1e3; zero-area mesh triangles; rays exactly
parallel to (and lying in) a plane or a triangle.

Each function is evaluated on a whole batch of extreme points at once (``jit(vmap(...))``), so a
test compiles one small program per dtype; the renders are tiny (8 x 7 pixels, depth 1).
"""

from __future__ import annotations

import contextlib
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import jaxrt
from jaxrt import _shading
from jaxrt.lights import _directional, _point
from jaxrt._math import normalize, safe_div, safe_pow, safe_sqrt
from jaxrt._optics import fresnel_exact, fresnel_schlick, refract
from jaxrt.geometry import _patch, _plane

DTYPES = ["float64", "float32"]
P_GRID = [0.5, 1.0, 100.0, 1e4]
ETA_GRID = [1.0, 1.0 + 1e-6, 1.5, 4.0]


@contextlib.contextmanager
def precision(dtype):
    """float64 (the test default) or the library's float32 default path."""
    with jax.enable_x64(dtype == "float64"):
        yield np.dtype(dtype)


def finite(*trees):
    return all(bool(jnp.all(jnp.isfinite(x))) for t in trees for x in jax.tree.leaves(t))


def batched(f):
    """``jit(vmap(x -> (f(x), grad f(x), jacfwd f(x))))`` for scalar ``f`` of a tuple of arrays."""
    def one(args):
        return f(*args), jax.grad(lambda a: f(*a))(args), jax.jacfwd(lambda a: f(*a))(args)
    return jax.jit(jax.vmap(one))


def rows(dt, *columns):
    """A batch of argument tuples: each column stacked to an array of ``dt``."""
    return tuple(jnp.asarray(np.asarray(c, np.float64), dt) for c in columns)


def agree(a, b, rtol=1e-5):
    """Reverse and forward mode alike, to rounding: relative to the largest entry of each row,
    and absolute at 16 ulps of 1 (the functions have O(1) intermediates, whose rounding the two
    modes accumulate in different orders)."""
    ulp = float(np.finfo(np.asarray(a).dtype).eps)
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    a, b = a.reshape(a.shape[0], -1), b.reshape(b.shape[0], -1)
    scale = np.max(np.abs(b), axis=1, keepdims=True)
    bad = np.abs(a - b) > rtol * scale + 16 * ulp
    assert not bad.any(), f"rows {np.argwhere(bad.any(1))[:, 0].tolist()}: {a[bad][:4]} vs {b[bad][:4]}"


def agree_all(g, j, keep=None):
    """Every argument's gradient from both modes alike (on the rows ``keep``)."""
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(j)):
        a, b = np.asarray(a), np.asarray(b)
        if keep is not None:
            a, b = a[keep], b[keep]
        agree(a, b)


# ------------------------------------------------------------------------------------------------
# The Phong lobe max(0, v.r)^p and safe_pow at and near 0, for every exponent.
# ------------------------------------------------------------------------------------------------

def _lobe_points(dt):
    fi = np.finfo(dt)
    return [0.0, float(fi.smallest_subnormal), float(fi.tiny), 1e-30 if dt == np.float64 else 1e-20,
            1e-8, 1e-3, 0.5, float(1 - fi.eps), 1.0]


_pow = batched(safe_pow)


@pytest.mark.parametrize("dtype", DTYPES)
def test_safe_pow_is_finite_at_and_near_zero(dtype):
    with precision(dtype) as dt:
        xs, ps = zip(*itertools.product(_lobe_points(dt), P_GRID))
        val, g, j = _pow(rows(dt, xs, ps))
        assert finite(val, g, j)
        agree_all(g, j)
        zero = np.asarray(xs) == 0.0  # 0 at 0 with zero derivatives (one-sided, from the lit side)
        assert not np.any(np.asarray(val)[zero]) and not np.any(np.asarray(g[0])[zero]) and not np.any(np.asarray(g[1])[zero])


def test_safe_pow_matches_finite_differences_off_zero():
    xs, ps = map(np.array, zip(*itertools.product([1e-3, 0.1, 0.5, 0.9, 0.999], P_GRID)))
    _, g, _ = _pow(rows(np.float64, xs, ps))
    f = jax.jit(jax.vmap(safe_pow))
    hx = np.where(ps < 100, np.minimum(1e-7, xs * 1e-4), 1e-9)
    hp = 1e-6 * np.maximum(1.0, ps)
    fdx = (f(xs + hx, ps) - f(xs - hx, ps)) / (2 * hx)
    fdp = (f(xs, ps + hp) - f(xs, ps - hp)) / (2 * hp)
    np.testing.assert_allclose(g[0], fdx, rtol=1e-5, atol=1e-300)
    np.testing.assert_allclose(g[1], fdp, rtol=1e-5, atol=1e-300)


def _view(l, n, cos):
    """A unit view direction with ``v.r_l = cos`` (float64)."""
    r = 2 * n * (n @ l) - l
    u = np.cross(r, [0.3, 1.0, 0.2])
    u /= np.linalg.norm(u)
    return cos * r + math.sqrt(1 - cos * cos) * u


def _lit(rho, p, li, n, l, v):
    """Lambert plus Phong at one point, summed over the channels."""
    return jnp.sum(_shading.lambert(rho, li, n, l) + _shading.phong(rho, p, li, n, l, v))


_lit_b = batched(_lit)


@pytest.mark.parametrize("dtype", DTYPES)
def test_phong_at_and_near_the_edge_of_its_lobe(dtype):
    """v.r_l from -1e-3 through exactly 0 to 1, every p, rho and rho_s at 0 and 1."""
    n = np.array([0.0, 0.0, 1.0])
    l = np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])
    cosines = [-1e-3, -1e-7, 0.0, 1e-7, 1e-3, 0.5, 1.0]
    grid = list(itertools.product(cosines, P_GRID, [0.0, 1.0]))
    with precision(dtype) as dt:
        vs = [_view(l, n, c) if c != 1.0 else 2 * n * (n @ l) - l for c, _, _ in grid]
        args = rows(dt, [[r] * 3 for _, _, r in grid], [p for _, p, _ in grid], [[1.0, 2.0, 3.0]] * len(grid),
                    [n] * len(grid), [l] * len(grid), vs)
        val, g, j = _lit_b(args)
        assert finite(val, g, j)
        agree_all(g, j)
        lobe = jax.vmap(lambda *a: jnp.sum(_shading.phong(*a)))(args[0], args[1], args[2], args[3], args[4], args[5])
        behind = np.array([c < 0 for c, _, _ in grid])
        assert not np.any(np.asarray(lobe)[behind])  # outside the lobe: exactly 0 ...
        gp = np.asarray(g[1])  # ... and so is its derivative in p (the diffuse term has none)
        assert not np.any(gp[behind])


@pytest.mark.parametrize("dtype", DTYPES)
def test_lambert_and_phong_at_the_shadow_terminator(dtype):
    """n.l exactly 0 and one rounding step to either side: the diffuse and Phong terms are 0 (or
    tiny) with finite derivatives in every argument, both AD modes alike."""
    with precision(dtype) as dt:
        tiny = float(np.finfo(dt).eps)
        n = np.array([0.0, 0.0, 1.0])
        v = np.array([0.3, 0.1, 0.9]) / np.linalg.norm([0.3, 0.1, 0.9])
        grid = list(itertools.product([-tiny, 0.0, tiny, 1e-3], P_GRID, [0.0, 1.0]))
        ls = [np.array([1.0, 0.0, lz]) / np.linalg.norm([1.0, 0.0, lz]) for lz, _, _ in grid]
        args = rows(dt, [[r] * 3 for _, _, r in grid], [p for _, p, _ in grid], [[1.0, 2.0, 3.0]] * len(grid),
                    [n] * len(grid), ls, [v] * len(grid))
        val, g, j = _lit_b(args)
        assert finite(val, g, j)
        agree_all(g, j)
        dark = np.array([lz <= 0 for lz, _, _ in grid])
        assert not np.any(np.asarray(val)[dark])
        assert not np.any(np.asarray(g[0])[dark]) and not np.any(np.asarray(g[2])[dark])  # d/drho, d/dL_i


# ------------------------------------------------------------------------------------------------
# Fresnel and refraction: the critical angle exactly and either side, grazing and normal
# incidence, eta from exactly 1 up to 4, both directions through the interface.
# ------------------------------------------------------------------------------------------------

def critical_window(eta1, eta2, dt, ulps=64):
    """Every float of ``dt`` within ``ulps`` rounding steps of the critical cosine of incidence
    from ``eta1`` (dense) into ``eta2``, in increasing order: exactly at the critical angle,
    wherever the dtype's rounding puts it, and on both sides (total internal reflection below)."""
    t = np.dtype(dt).type
    ratio = float(t(eta1)) / float(t(eta2))
    c = t(math.sqrt((ratio - 1) * (ratio + 1)) / ratio)  # no cancellation for ratio near 1
    lo, hi = [c], [c]
    for _ in range(ulps):
        lo.append(np.nextafter(lo[-1], t(0)))
        hi.append(np.nextafter(hi[-1], t(1)))
    return np.array(lo[::-1] + hi[1:], dt)


FRESNELS = [pytest.param(f, id=f.__name__) for f in (fresnel_exact, fresnel_schlick)]
_fresnel_b = {f: batched(f) for f in (fresnel_exact, fresnel_schlick)}


def _incidences(dt):
    """(cos1, eta1, eta2, where both AD modes must agree) over the whole grid."""
    fi = np.finfo(dt)
    out = []
    for eta in ETA_GRID:
        for e1, e2 in ((1.0, eta), (eta, 1.0)):
            for c in (0.0, float(fi.tiny), 1e-6, 0.3, 0.7, float(1 - fi.eps), 1.0):
                # at the grazing floor the eta derivatives are rounding noise around 0
                out.append((c, e1, e2, c > 1e-9))
            if e1 > e2:  # at the critical angle the derivative is noise around 0 from the TIR side
                out += [(float(c), e1, e2, False) for c in critical_window(e1, e2, dt, 4)]
    return out


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("fresnel", FRESNELS)
def test_fresnel_is_finite_over_every_incidence(dtype, fresnel):
    with precision(dtype) as dt:
        pts = _incidences(dt)
        c, e1, e2, keep = map(np.array, zip(*pts))
        val, g, j = _fresnel_b[fresnel](rows(dt, c, e1, e2))
        assert finite(val, g, j)
        assert bool(jnp.all((val >= 0) & (val <= 1)))
        agree_all(g, j, keep.astype(bool))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("fresnel", FRESNELS)
def test_fresnel_at_the_critical_angle(dtype, fresnel):
    """Every float within 64 rounding steps of the critical angle, seen from the dense side:
    F is 1 in total internal reflection, falls continuously and monotonically from it on the
    refracting side, and every derivative is finite (the square root's derivative is infinite
    only in the limit, which no float reaches)."""
    with precision(dtype) as dt:
        for eta in (1.0 + 1e-6, 1.5, 4.0):
            c = critical_window(eta, 1.0, dt)
            val, g, j = _fresnel_b[fresnel](rows(dt, c, [eta] * len(c), [1.0] * len(c)))
            assert finite(val, g, j), eta
            f = np.asarray(val, np.float64)
            assert f[0] == 1.0 and f[-1] < 1.0, (eta, f[0], f[-1])  # both sides are in the window
            tir = f == 1.0
            first = int(np.argmin(tir))  # the first cosine that refracts
            assert tir[:first].all() and not tir[first:].any()
            assert np.all(np.diff(f) <= 8 * np.finfo(dt).eps), np.diff(f).max()  # F never rises (to rounding)
            # the TIR side has derivative 0 in every argument, exactly
            assert not any(np.any(np.asarray(a)[: max(first - 1, 0)]) for a in g)
            _, tir_refract = jax.vmap(refract)(jnp.asarray(np.stack([np.sqrt(1 - c.astype(np.float64) ** 2),
                                                                     np.zeros_like(c), c], -1), dt),
                                               jnp.asarray([[0.0, 0.0, 1.0]] * len(c), dt),
                                               jnp.asarray([eta] * len(c), dt))
            # refract agrees on which side of the critical angle each ray is, to one rounding step
            switch = int(np.argmin(np.asarray(tir_refract)))
            assert abs(switch - first) <= 1, (switch, first)


@pytest.mark.parametrize("fresnel", FRESNELS)
def test_fresnel_matches_finite_differences_near_the_critical_angle(fresnel):
    pts = []
    for eta in (1.5, 4.0):
        at = math.sqrt(1 - 1 / eta**2)
        pts += [(at * s, eta) for s in (1 + 1e-3, 1 + 1e-2, 1 - 1e-3)]
    c, e1 = map(np.array, zip(*pts))
    e2 = np.ones_like(c)
    _, g, _ = _fresnel_b[fresnel](rows(np.float64, c, e1, e2))
    f = jax.jit(jax.vmap(fresnel))
    h = 1e-9
    for i, args in enumerate([(c, e1, e2)] * 3):
        up, dn = list(args), list(args)
        up[i], dn[i] = args[i] + h, args[i] - h
        fd = (f(*up) - f(*dn)) / (2 * h)
        np.testing.assert_allclose(g[i], fd, rtol=1e-5, atol=1e-7)


def _refracted(v, n, ratio):
    return jnp.sum(refract(v, n, ratio)[0] * jnp.asarray([1.0, 2.0, 3.0], v.dtype))


_refract_b = batched(_refracted)


@pytest.mark.parametrize("dtype", DTYPES)
def test_refract_is_finite_at_grazing_critical_and_normal_incidence(dtype):
    with precision(dtype) as dt:
        pts = []
        for eta in ETA_GRID:
            for e1, e2 in ((1.0, eta), (eta, 1.0)):
                cs = [0.0, float(np.finfo(dt).tiny), 1e-6, 0.5, 1.0]
                if e1 > e2:
                    cs += [float(c) for c in critical_window(e1, e2, dt, 4)]
                pts += [(c, e1 / e2) for c in cs]
        vs = [[math.sqrt(max(0.0, 1 - c * c)), 0.0, c] for c, _ in pts]
        args = rows(dt, vs, [[0.0, 0.0, 1.0]] * len(pts), [r for _, r in pts])
        val, g, j = _refract_b(args)
        assert finite(val, g, j)
        t, tir = jax.vmap(refract)(*args)
        tir = np.asarray(tir)
        assert not np.any(np.asarray(t)[tir])  # no refracted ray in total internal reflection
        norm = np.linalg.norm(np.asarray(t, np.float64)[~tir], axis=1)
        np.testing.assert_allclose(norm, 1.0, atol=1e-5 if dt == np.float32 else 1e-12)


def test_refract_and_fresnel_are_continuous_through_eta_one():
    """eta = 1 exactly: the ray goes straight through and nothing reflects, at any angle (also
    grazing); eta = 1 + 1e-6 is a tiny perturbation of that, in value and in derivative."""
    n = jnp.asarray([0.0, 0.0, 1.0])
    v = normalize(jnp.asarray([0.4, 0.1, 0.8]))
    for eta in (1.0, 1.0 + 1e-6):
        for ratio in (1.0 / eta, eta):
            t, tir = refract(v, n, jnp.asarray(ratio))
            assert not bool(tir)
            np.testing.assert_allclose(t, -v, atol=1e-5)
    c = np.array([0.0, 1e-12, 1e-4, 0.3, 1.0] * 2)
    e2 = np.array([1.0] * 5 + [1.0 + 1e-6] * 5)
    val, g, _ = _fresnel_b[fresnel_exact](rows(np.float64, c, np.ones_like(c), e2))
    assert np.all(np.asarray(val)[:5] == 0.0)  # no interface: F = 0, even at grazing
    assert not np.any(np.asarray(g[0])[:5]) and not np.any(np.asarray(g[2])[:5])  # a minimum in eta
    with jax.enable_x64(False):  # float32 too (the plain 1 - (1 - c^2) rounds to 0 for c < 3e-4)
        val32 = fresnel_exact(jnp.asarray([1e-5, 1e-3], jnp.float32), 1.0, 1.0)
        assert not np.any(np.asarray(val32))


# ------------------------------------------------------------------------------------------------
# Lights at the extremes, and the safe building blocks at their singular points.
# ------------------------------------------------------------------------------------------------

def _point_light(pos, power, x):
    inc = _point.incident(pos, power, x[None])
    return jnp.sum(inc.li) + jnp.sum(inc.l * jnp.asarray([1.0, 2.0, 3.0], x.dtype)) + jnp.sum(inc.tmax)


_point_b = batched(_point_light)


@pytest.mark.parametrize("dtype", DTYPES)
def test_point_light_at_every_distance(dtype):
    with precision(dtype) as dt:
        x = np.array([0.1, 0.2, 0.3])
        u = np.array([0.3, 1.0, -0.2]) / np.linalg.norm([0.3, 1.0, -0.2])
        dists = [0.0, 1e-3, 1.0, 1e3]
        args = rows(dt, [x + d * u for d in dists], [[300.0, 200.0, 100.0]] * 4, [x] * 4)
        val, g, j = _point_b(args)
        assert finite(val, g, j)
        agree_all(g, j)
        li = np.asarray(jax.vmap(lambda p, f, x: _point.incident(p, f, x[None]).li[0, 0])(*args), np.float64)
        assert li[0] == 0.0  # a light at the shading point itself gives nothing, not inf
        np.testing.assert_allclose(li[1:], 300.0 / (4 * math.pi * np.array(dists[1:]) ** 2), rtol=1e-5)


@pytest.mark.parametrize("dtype", DTYPES)
def test_safe_blocks_at_their_singular_points(dtype):
    with precision(dtype) as dt:
        sq = batched(safe_sqrt)
        assert finite(sq(rows(dt, [-1.0, 0.0, float(np.finfo(dt).smallest_subnormal), 1.0])))
        # (at a subnormal b the derivative -a/b^2 of a/b is itself beyond the dtype's range)
        dv = batched(safe_div)
        val, g, j = dv(rows(dt, [1.0] * 4, [0.0, -0.0, 1e-3, -2.0]))
        assert finite(val, g, j) and float(val[0]) == 0.0
        assert float(safe_div(jnp.asarray(1.0, dt), jnp.asarray(0.0, dt), 7.0)) == 7.0
        nz = batched(lambda v: jnp.sum(normalize(v) * jnp.asarray([1.0, 2.0, 3.0], v.dtype)))
        val, g, j = nz(rows(dt, [[0.0, 0.0, 0.0], [float(np.finfo(dt).tiny), 0.0, 0.0], [1.0, 2.0, 3.0]]))
        assert finite(val, g, j) and float(val[0]) == 0.0 and not np.any(np.asarray(g[0])[0])


# ------------------------------------------------------------------------------------------------
# Geometry: zero-area triangles, and rays parallel to or lying in a plane or a triangle.
# ------------------------------------------------------------------------------------------------

def _patches(v0, e1, e2, dt):
    z = np.zeros((len(v0), 3, 3))
    return _patch.Patches(*(jnp.asarray(np.asarray(a, np.float64), dt) for a in (v0, e1, e2, z)),
                          jnp.zeros(len(v0), bool), jnp.zeros(len(v0), jnp.int32))


@pytest.mark.parametrize("dtype", DTYPES)
def test_zero_area_triangles_are_never_hit(dtype):
    """Triangles with a repeated vertex, every ray aimed at the segment they collapse to. A
    repeated last vertex (e1 == e2) leaves Moller-Trumbore's determinant at rounding noise, not
    0; before the fix about 3% of these rays hit it, with a zero normal."""
    rng = np.random.default_rng(0)
    with precision(dtype) as dt:
        a, b = rng.normal(size=(2, 64, 3))
        v0 = np.concatenate([a, a, a])
        e1 = np.concatenate([b - a, b - a, np.zeros_like(a)])  # (a, b, b), (a, b, a), (a, a, b)
        e2 = np.concatenate([b - a, np.zeros_like(a), b - a])
        o = rng.normal(size=(192, 256, 3)) * 3
        target = v0[:, None] + rng.uniform(0, 1, (192, 256, 1)) * (b - a)[np.arange(192) % 64][:, None]
        d = target - o
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        hit = _patch._hit_columns(False)
        for k in range(0, 192, 7):
            pa = _patches(v0[k:k + 1], e1[k:k + 1], e2[k:k + 1], dt)
            oo, dd = jnp.asarray(o[k], dt), jnp.asarray(d[k], dt)
            t, _ = _patch.search(pa, oo, dd, 0.0, "brute")
            assert not bool(jnp.any(jnp.isfinite(t))), k
            cols = jnp.concatenate([pa.v0[0], pa.e1[0], pa.e2[0], jnp.zeros(1, dt)])  # the BVH's route
            tc = jax.vmap(lambda o, d: hit(cols, tuple(o), tuple(d), 0.0))(oo, dd)
            assert not bool(jnp.any(jnp.isfinite(tc))), k


@pytest.mark.parametrize("dtype", DTYPES)
def test_rays_in_a_triangles_plane_miss_it_and_others_still_hit(dtype):
    """Rays lying in the plane of a triangle (aimed through it, edge-on) have a noise
    determinant; they miss it, as rays parallel to a plane miss the plane. Rays that cross the
    plane, even at a shallow angle, still hit exactly where they did."""
    rng = np.random.default_rng(1)
    with precision(dtype) as dt:
        for trial in range(8):
            a, b, c = rng.normal(size=(3, 3))
            pa = _patches([a], [b - a], [c - a], dt)
            s, t = rng.uniform(-3, 3, (2, 256, 1))
            o = a + s * (b - a) + t * (c - a)  # in the plane
            s2, t2 = rng.uniform(0.05, 0.45, (2, 256, 1))
            d = a + s2 * (b - a) + t2 * (c - a) - o  # toward the inside of the triangle
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            tt, _ = _patch.search(pa, jnp.asarray(o, dt), jnp.asarray(d, dt), 0.0, "brute")
            assert not bool(jnp.any(jnp.isfinite(tt)))
            # lifted off the plane by 0.05 and aimed at the same points: ordinary (shallow) hits
            n = np.cross(b - a, c - a)
            n /= np.linalg.norm(n)
            o2 = o + 0.05 * n
            d2 = a + s2 * (b - a) + t2 * (c - a) - o2
            dist = np.linalg.norm(d2, axis=-1)
            d2 /= dist[:, None]
            tt, _ = _patch.search(pa, jnp.asarray(o2, dt), jnp.asarray(d2, dt), 0.0, "brute")
            np.testing.assert_allclose(tt, dist, rtol=1e-3 if dt == np.float32 else 1e-9)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rays_parallel_to_a_plane_miss_it(dtype):
    with precision(dtype) as dt:
        pl = _plane.Planes(jnp.asarray([[0.0, 0.0, 0.5]], dt), jnp.asarray([[0.0, 0.0, 1.0]], dt),
                           jnp.zeros(1, jnp.int32))
        o = jnp.asarray([[0.0, 0.0, 0.5], [1.0, 2.0, 3.0], [0.0, 0.0, 1.0]], dt)  # in, above, above
        d = jnp.asarray([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.6, 0.8, 0.0]], dt)
        t, _ = _plane.search(pl, o, d, 0.0)
        assert not bool(jnp.any(jnp.isfinite(t)))
        tr, nr = _plane.rebuild(pl, jnp.zeros(3, jnp.int32), o, d)  # the rebuild never sees inf
        assert finite(tr, nr)


# ------------------------------------------------------------------------------------------------
# Whole renders over the grid of extremes.
# ------------------------------------------------------------------------------------------------

# A glass half-space (z < 0) with a tilted diffuse + Phong wall inside it, a point light inside
# too, and a directional light exactly along the wall (n.l = 0 on all of it: the terminator).
# Every surface the light reaches is an infinite plane and nothing casts a shadow, so the image
# is smooth in every parameter. Besides: a mesh whose every face repeats a vertex (zero area,
# placed where the camera looks through the glass), and a triangle in the plane z = 0.5 whose
# plane holds the middle row of the grazing camera's rays. The epsilon is given, so that all the
# variants below (cameras, light positions) are one compiled program.
_N_WALL = np.array([0, 0.3, 1.0]) / np.linalg.norm([0, 0.3, 1.0])
_X0 = np.array([0.1, 0.2, -2.06])  # a point of the wall
CAMERAS = {
    "outside": ([0.3, 0.5, 4], [0, 0, 0], [0, 1, 0]),
    # in the glass looking up at its surface, 14..64 degrees off the normal: total internal
    # reflection beyond 41.8 degrees for eta 1.5 (14.5 for eta 4, none for eta 1)
    "inside": ([0, 0, -0.5], [0.8, 0, 0.5], [0, 1, 0]),
    # above the glass looking along it: with 7 rows the middle one is parallel to the surface
    # (and lies in the triangle's plane); the rows below meet the glass at grazing incidence
    "grazing": ([0, 0, 0.5], [-1, 0, 0.5], [0, 0, 1]),
}
POINT_LIGHTS = {
    "mid": [0.4, 0.3, -1.2],
    "near": (_X0 + 1e-3 * _N_WALL).tolist(),  # 1e-3 from the wall
    "far": (_X0 + 1e3 * np.array([0, 1, -0.2]) / np.linalg.norm([0, 1, -0.2])).tolist(),  # 1e3 away, in the glass
}
VARIANTS = [("outside", "mid"), ("inside", "mid"), ("grazing", "mid"), ("outside", "near"), ("outside", "far")]
GRID_PATHS = ["wall.rho", "wall.rho_s", "wall.p", "glass.eta", "glass.rho_r", "glass.rho_t", "lights[0].power",
              "lights[1].irradiance", "ambient", "background"]


def slab_doc(camera, light):
    eye, look, up = CAMERAS[camera]
    return {
        "camera": {"eye": eye, "look_at": look, "up": up, "fov": 50, "width": 8, "height": 7},
        "render": {"epsilon": 1e-4},
        "background": [0.2, 0.3, 0.4],
        "ambient": 0.1,
        "materials": {"glass": {"rho_r": 0.8, "rho_t": 0.9, "eta": 1.5},
                      "wall": {"rho": [0.8, 0.6, 0.4], "rho_s": 0.3, "p": 8}},
        "shapes": [
            {"type": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "material": "glass"},
            {"type": "plane", "point": [0, 0, -2], "normal": [0, 0.3, 1], "material": "wall"},
            {"type": "mesh", "material": "wall",
             "vertices": [[-0.4, -0.3, -1.5], [0.5, 0.2, -1.4], [0.1, 0.6, -1.6]],
             "faces": [[0, 1, 1], [1, 0, 1], [2, 2, 0], [2, 2, 2]]},
            {"type": "triangle", "vertices": [[-6, -0.5, 0.5], [-5, 0.5, 0.5], [-6, 0.5, 0.5]], "material": "wall"},
        ],
        "lights": [{"type": "point", "position": POINT_LIGHTS[light], "power": 30},
                   {"type": "directional", "direction": [1, 0, 0], "irradiance": 2}],
    }


_WEIGHTS = np.random.default_rng(0).uniform(0.5, 1.5, (7, 8, 3))


class Grid:
    """The render of one variant as a scalar loss of the flat parameter vector, and the grid of
    extreme parameter values: p x rho x rho_s x eta = 5 x 2 x 2 x 5 points (p and eta up to 1e30)."""

    def __init__(self, camera, light, dt):
        self.scene = scene = jaxrt.scene_from_dict(slab_doc(camera, light))
        params = {k: jnp.asarray(v, dt) for k, v in jaxrt.parameters(scene).items() if k in GRID_PATHS}
        _, self.unravel = ravel_pytree(params)
        w = jnp.asarray(_WEIGHTS, dt)
        unravel = self.unravel
        self.loss = lambda th: jnp.sum(w * jaxrt.render(scene, unravel(th), spp=1, max_depth=1, branching="tree"))
        points = []
        for p, rho, rho_s, eta in itertools.product(P_GRID + [1e30], [0.0, 1.0], [0.0, 1.0], ETA_GRID + [1e30]):
            q = dict(params, **{"wall.p": jnp.asarray(p, dt), "glass.eta": jnp.asarray(eta, dt),
                                "wall.rho": jnp.full(3, rho, dt), "wall.rho_s": jnp.full(3, rho_s, dt)})
            points.append(ravel_pytree(q)[0])
        self.points = jnp.stack(points)

    def evaluate(self):
        """Loss, gradient and forward-mode Jacobian at every grid point (vmapped, not jitted
        here: the render's own jit is shared by every variant of the same structure)."""
        val, g = jax.vmap(jax.value_and_grad(self.loss))(self.points)
        return val, g, jax.vmap(jax.jacfwd(self.loss))(self.points)


# each dtype's grid is its own compiled program (about a minute on 2 cores): both in the slow set,
# out of the README's command for its 10-minute budget, with the float32-against-float64 check
# that shares them (CI runs the slow set too)
GRID_DTYPES = [pytest.param("float64", marks=pytest.mark.slow), pytest.param("float32", marks=pytest.mark.slow)]


@pytest.mark.parametrize("dtype", GRID_DTYPES)
@pytest.mark.parametrize("camera,light", VARIANTS, ids=[f"{c}-{l}" for c, l in VARIANTS])
def test_render_grid_values_and_gradients_are_finite(camera, light, dtype):
    with precision(dtype) as dt:
        grid = Grid(camera, light, dt)
        val, g, j = grid.evaluate()
        assert finite(val), "a pixel is not finite"
        assert finite(g), "a reverse-mode gradient is not finite"
        assert finite(j), "a forward-mode gradient is not finite"
        # float32 grazing: the parallel row meets the glass far away after a rounding-error dip, where
        # the two modes' roundings differ by a few 1e-4 (float64 agrees to 1e-9 everywhere)
        agree(g, j, rtol=(1e-3 if camera == "grazing" else 1e-4) if dt == np.float32 else 1e-9)


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
@pytest.mark.parametrize("camera,light", VARIANTS, ids=[f"{c}-{l}" for c, l in VARIANTS])
def test_render_grid_matches_finite_differences(camera, light):
    """Central differences in every parameter entry at every grid point, float64. The slab has no
    edge, so the loss is smooth everywhere on the grid (no pixel of the inside camera lies within
    a step of the critical angle)."""
    grid = Grid(camera, light, np.float64)
    _, g = jax.vmap(jax.value_and_grad(grid.loss))(grid.points)
    pts = grid.points
    h = 1e-6 * jnp.maximum(1.0, jnp.abs(pts))
    eye = jnp.eye(pts.shape[1])
    both = jax.vmap(jax.vmap(grid.loss))
    fd = (both(pts[:, None] + h[:, None] * eye) - both(pts[:, None] - h[:, None] * eye)) / (2 * h)
    err = np.asarray(jnp.abs(fd - g) / (1 + jnp.abs(g)))
    names = {int(i): k for k, v in grid.unravel(jnp.arange(pts.shape[1], dtype=jnp.float64)).items()
             for i in np.atleast_1d(np.asarray(v))}
    bad = sorted({(int(a), names[int(b)]) for a, b in np.argwhere(~(err <= 3e-6))})  # NaN disagrees too
    assert not bad, f"(grid point, parameter) disagreeing with central differences: {bad[:10]}"


@pytest.mark.slow  # shares the float32 grid's program (see GRID_DTYPES)
@pytest.mark.parametrize("camera,light", [("outside", "mid"), ("inside", "mid"), ("outside", "far")])
def test_render_grid_float32_gradients_match_float64(camera, light):
    """The float32 default path computes the same gradients, to float32 accuracy. (Not the
    grazing camera, whose parallel row dips by a rounding error in float32 and then meets the
    glass far away, nor the light 1e-3 from the wall, whose grazing shadow rays start within
    rounding of the wall in float32.)"""
    with precision("float64") as dt:
        _, g64, _ = Grid(camera, light, dt).evaluate()
    with precision("float32") as dt:
        _, g32, _ = Grid(camera, light, dt).evaluate()
    g64, g32 = np.asarray(g64), np.asarray(g32, np.float64)
    scale = np.abs(g64) + 1e-3 * np.abs(g64).max(axis=1, keepdims=True)
    assert np.all(np.abs(g32 - g64) <= 2e-3 * scale)


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
def test_zero_area_faces_and_in_plane_triangle_leave_the_image_alone():
    """The same slab without the degenerate mesh and the edge-on triangle renders identically:
    neither is ever hit (float32, where the rounding is coarsest)."""
    with precision("float32"):
        for camera in ("outside", "grazing"):
            doc = slab_doc(camera, "mid")
            with_them = jaxrt.render(jaxrt.scene_from_dict(doc), spp=1, max_depth=1, branching="tree")
            doc["shapes"] = doc["shapes"][:2]
            without = jaxrt.render(jaxrt.scene_from_dict(doc), spp=1, max_depth=1, branching="tree")
            np.testing.assert_array_equal(with_them, without)


# The bundled scene's kind of content (a mirror floor, a Phong sphere, a glass sphere, a point
# and a directional light) scaled by 1e-3 and by 1e3: the default epsilon scales with it, and the
# point light's power with the square of the scale, so loss and gradients must be the same.
def scaled_doc(s):
    return {
        "camera": {"eye": [0, s, 4 * s], "look_at": [0, 0.5 * s, 0], "up": [0, 1, 0], "fov": 40, "width": 8, "height": 6},
        "background": [0.05, 0.07, 0.1],
        "ambient": 0.05,
        "materials": {"floor": {"rho": 0.7, "rho_r": 0.2},
                      "plastic": {"rho": [0.6, 0.1, 0.1], "rho_s": 0.5, "p": 40},
                      "glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5}},
        "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
                   {"type": "sphere", "center": [-0.6 * s, 0.5 * s, 0], "radius": 0.5 * s, "material": "plastic"},
                   {"type": "sphere", "center": [0.6 * s, 0.5 * s, 0], "radius": 0.5 * s, "material": "glass"}],
        "lights": [{"type": "point", "position": [2 * s, 4 * s, 3 * s], "power": 300 * s * s},
                   {"type": "directional", "direction": [-1, 2, 1], "irradiance": [1, 0.95, 0.9]}],
    }


SCALED_PATHS = ["floor.rho", "floor.rho_r", "plastic.rho_s", "plastic.p", "glass.eta", "glass.rho_t",
                "lights[0].power", "lights[1].irradiance", "ambient", "background"]


@pytest.mark.slow  # value, gradient and jacfwd of two scaled scenes (50-60 s)
@pytest.mark.parametrize("dtype", DTYPES)
def test_scenes_scaled_by_1e6_either_way(dtype):
    """The same scene scaled by 1e-6 and by 1e6 (the point light's power by the square): the same
    image and gradients, finite, in float32 and float64 (issue 26's range)."""
    with precision(dtype) as dt:
        out = {}
        w = jnp.asarray(np.random.default_rng(2).uniform(0.5, 1.5, (6, 8, 3)), dt)
        for s in (1e-6, 1e6):
            scene = jaxrt.scene_from_dict(scaled_doc(s))
            params = {k: jnp.asarray(v, dt) for k, v in jaxrt.parameters(scene).items() if k in SCALED_PATHS}
            th, unravel = ravel_pytree(params)
            loss = lambda th: jnp.sum(w * jaxrt.render(scene, unravel(th), spp=1, max_depth=1, branching="tree"))
            # not under an outer jit: the render's own programs take the scene's arrays as
            # arguments, so the two scales share them (compiled once)
            (val, g), j = jax.value_and_grad(loss)(th), jax.jacfwd(loss)(th)
            assert finite(val, g, j), s
            agree(g[None], j[None], rtol=1e-4 if dt == np.float32 else 1e-9)
            gd = unravel(g)
            gd["lights[0].power"] = gd["lights[0].power"] * s * s  # d/dpower scales as 1/s^2
            out[s] = (float(val), ravel_pytree(gd)[0])
        tol = 2e-4 if dt == np.float32 else 1e-9
        assert out[1e-6][0] == pytest.approx(out[1e6][0], rel=tol)
        np.testing.assert_allclose(out[1e-6][1], out[1e6][1], rtol=tol, atol=tol * float(jnp.max(jnp.abs(out[1e6][1]))))
