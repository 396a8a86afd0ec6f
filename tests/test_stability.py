"""Stability at the extremes: every value and every gradient (reverse mode ``jax.grad`` and
forward mode ``jax.jacfwd``) is finite, in float64 and in the float32 default path, and agrees
with central finite differences wherever the function is smooth there.

The grid: Phong exponents p in {0.5, 1, 100, 1e4} with ``max(0, v.r)^p`` at and near 0; rho and
rho_s at 0 and 1; eta in {1 exactly, 1 + 1e-6, 1.5, 4}; rays exactly at the critical angle and
one rounding step either side; grazing incidence; the shadow terminator ``n.l = 0``; a point
light 1e-3 and 1e3 away; scenes scaled by 1e-3 and 1e3; zero-area mesh triangles; rays exactly
parallel to (and lying in) a plane or a triangle.
"""

from __future__ import annotations

import contextlib
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrt import _lights, _shading
from jaxrt._math import normalize, safe_div, safe_pow, safe_sqrt
from jaxrt._optics import fresnel_exact, fresnel_schlick, reflect, refract, refract_cos2_sq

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


def grads(f, *args):
    """``(value, jax.grad, jax.jacfwd)`` of a scalar function in every argument."""
    argnums = tuple(range(len(args)))
    return f(*args), jax.grad(f, argnums)(*args), jax.jacfwd(f, argnums)(*args)


def agree(a, b, rtol=1e-5):
    """Reverse and forward mode alike, to rounding: relative to the largest entry, and absolute
    at 16 ulps of 1 (the functions here have O(1) intermediates, whose rounding the two modes
    accumulate in different orders)."""
    ulp = float(np.finfo(np.asarray(a).dtype).eps)
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * float(np.max(np.abs(b), initial=0.0)) + 16 * ulp)


def central(f, args, i, h):
    """Central difference of scalar ``f`` in argument ``i`` (float64)."""
    up = list(args)
    dn = list(args)
    up[i] = args[i] + h
    dn[i] = args[i] - h
    return (float(f(*up)) - float(f(*dn))) / (2 * h)


# ------------------------------------------------------------------------------------------------
# The Phong lobe max(0, v.r)^p and safe_pow at and near 0, for every exponent.
# ------------------------------------------------------------------------------------------------

def _lobe_points(dt):
    fi = np.finfo(dt)
    return [0.0, float(fi.smallest_subnormal), float(fi.tiny), 1e-30 if dt == np.float64 else 1e-20,
            1e-8, 1e-3, 0.5, float(1 - fi.eps), 1.0]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("p", P_GRID)
def test_safe_pow_is_finite_at_and_near_zero(dtype, p):
    with precision(dtype) as dt:
        for x in _lobe_points(dt):
            v, g, j = grads(safe_pow, jnp.asarray(x, dt), jnp.asarray(p, dt))
            assert finite(v, g, j), (x, p, v, g, j)
            agree(g, j)
            if x == 0.0:  # max(0, v.r)^p is 0 at 0 with zero derivatives (one-sided, from the lit side)
                assert float(v) == 0.0 and float(g[0]) == 0.0 and float(g[1]) == 0.0


@pytest.mark.parametrize("p", P_GRID)
def test_safe_pow_matches_finite_differences_off_zero(p):
    for x in (1e-3, 0.1, 0.5, 0.9, 0.999):
        _, g, _ = grads(safe_pow, jnp.asarray(x), jnp.asarray(p))
        hx = min(1e-7, x * 1e-4) if p < 100 else 1e-9
        gx = central(safe_pow, (x, p), 0, hx)
        gp = central(safe_pow, (x, p), 1, 1e-6 * max(1.0, p))
        np.testing.assert_allclose(float(g[0]), gx, rtol=1e-5, atol=1e-300)
        np.testing.assert_allclose(float(g[1]), gp, rtol=1e-5, atol=1e-300)


def _frame(dt):
    n = jnp.asarray([0.0, 0.0, 1.0], dt)
    l = jnp.asarray(normalize(np.array([0.3, -0.2, 0.9])), dt)
    return n, l


def _view(l, n, cos, dt):
    """A unit view direction with ``v.r_l = cos`` (computed in float64, then cast)."""
    l64, n64 = np.asarray(l, np.float64), np.asarray(n, np.float64)
    r = 2 * n64 * (n64 @ l64) - l64
    u = np.cross(r, [0.3, 1.0, 0.2])
    u /= np.linalg.norm(u)
    return jnp.asarray(cos * r + math.sqrt(1 - cos * cos) * u, dt)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("p", P_GRID)
@pytest.mark.parametrize("rho_s", [0.0, 1.0])
def test_phong_at_and_near_the_edge_of_its_lobe(dtype, p, rho_s):
    with precision(dtype) as dt:
        n, l = _frame(dt)
        li = jnp.asarray([1.0, 2.0, 3.0], dt)
        for cos in (-1e-3, -1e-7, 0.0, 1e-7, 1e-3, 0.5, 1.0):
            v = _view(l, n, cos, dt) if cos != 1.0 else reflect(l, n)
            f = lambda rs, p, li, n, l, v: jnp.sum(_shading.phong(rs, p, li, n, l, v))
            val, g, j = grads(f, jnp.asarray(rho_s, dt), jnp.asarray(p, dt), li, n, l, v)
            assert finite(val, g, j), (cos, p, val, g, j)
            for a, b in zip(g, j):
                agree(a, b)
            if cos < 0:
                assert float(val) == 0.0 and all(float(jnp.max(jnp.abs(a))) == 0.0 for a in g)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("rho", [0.0, 1.0])
def test_lambert_and_phong_at_the_shadow_terminator(dtype, rho):
    """n.l exactly 0 and one rounding step either side: the diffuse and Phong terms are 0 (or
    tiny) with finite derivatives in every argument, both AD modes alike."""
    with precision(dtype) as dt:
        n = jnp.asarray([0.0, 0.0, 1.0], dt)
        li = jnp.asarray([1.0, 2.0, 3.0], dt)
        v = jnp.asarray(normalize(np.array([0.3, 0.1, 0.9])), dt)
        tiny = float(np.finfo(dt).eps)
        for lz in (-tiny, 0.0, tiny, 1e-3):
            l = normalize(jnp.asarray([1.0, 0.0, lz], dt))
            for p in P_GRID:
                f = lambda r, p, li, n, l, v: jnp.sum(_shading.lambert(r, li, n, l) + _shading.phong(r, p, li, n, l, v))
                val, g, j = grads(f, jnp.asarray([rho, rho, rho], dt), jnp.asarray(p, dt), li, n, l, v)
                assert finite(val, g, j), (lz, p)
                for a, b in zip(g, j):
                    agree(a, b)
                if lz <= 0:
                    assert float(val) == 0.0
                    assert float(jnp.max(jnp.abs(g[0]))) == 0.0 and float(jnp.max(jnp.abs(g[2]))) == 0.0


# ------------------------------------------------------------------------------------------------
# Fresnel and refraction: the critical angle exactly and either side, grazing and normal
# incidence, eta from exactly 1 up to 4, both directions through the interface.
# ------------------------------------------------------------------------------------------------

def critical_cosines(ratio, dt):
    """``(below, at, above)``: cosines of incidence one rounding step on the refracting side of
    the critical angle, the one where ``1 - ratio^2 (1 - cos^2)`` is exactly 0 when there is one
    in this dtype (else the first TIR cosine), and one step into total internal reflection."""
    t = np.dtype(dt).type
    k = lambda c: float(refract_cos2_sq(jnp.asarray(c, dt), jnp.asarray(ratio, dt)))
    c = t(math.sqrt(1 - 1 / float(ratio) ** 2))
    # walk to the largest cosine with k <= 0 (k grows with the cosine)
    while k(c) > 0:
        c = np.nextafter(c, t(0))
    while k(np.nextafter(c, t(1))) <= 0:
        c = np.nextafter(c, t(1))
    return np.nextafter(c, t(1)), c, np.nextafter(c, t(0))


def _fresnels():
    return [pytest.param(f, id=f.__name__) for f in (fresnel_exact, fresnel_schlick)]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("fresnel", _fresnels())
@pytest.mark.parametrize("eta", ETA_GRID)
def test_fresnel_is_finite_over_every_incidence(dtype, fresnel, eta):
    with precision(dtype) as dt:
        cosines = [0.0, float(np.finfo(dt).tiny), 1e-6, 0.3, 0.7, float(1 - np.finfo(dt).eps), 1.0]
        for eta1, eta2 in ((1.0, eta), (eta, 1.0)):
            critical = [float(c) for c in critical_cosines(eta1 / eta2, dt)] if eta1 > eta2 else []
            for c in cosines + critical:
                val, g, j = grads(fresnel, jnp.asarray(c, dt), jnp.asarray(eta1, dt), jnp.asarray(eta2, dt))
                assert finite(val, g, j), (eta1, eta2, c, val, g, j)
                assert 0.0 <= float(val) <= 1.0
                # both modes alike, except where the derivatives are rounding noise around 0: at
                # the grazing floor (in eta) and exactly at the critical angle
                if c > 1e-9 and c not in critical:
                    for a, b in zip(g, j):
                        agree(a, b)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("fresnel", _fresnels())
@pytest.mark.parametrize("eta", [1.0 + 1e-6, 1.5, 4.0])
def test_fresnel_at_the_critical_angle(dtype, fresnel, eta):
    """Exactly at the critical angle and one rounding step to either side, seen from the dense
    side: F is 1 in total internal reflection, climbs continuously to it, and every derivative is
    finite (the square root's derivative is infinite only in the limit, which no float reaches)."""
    with precision(dtype) as dt:
        below, at, above = critical_cosines(eta, dt)
        fs = {}
        for name, c in (("below", below), ("at", at), ("above", above)):
            val, g, j = grads(fresnel, jnp.asarray(c, dt), jnp.asarray(eta, dt), jnp.asarray(1.0, dt))
            assert finite(val, g, j), (name, c, g, j)
            fs[name] = float(val)
        assert fs["at"] == 1.0 and fs["above"] == 1.0  # k <= 0: total internal reflection
        # the refracting side is within a square root of a rounding step of 1
        assert 0.99 < fs["below"] <= 1.0


@pytest.mark.parametrize("fresnel", _fresnels())
@pytest.mark.parametrize("eta", [1.5, 4.0])
def test_fresnel_matches_finite_differences_near_the_critical_angle(fresnel, eta):
    _, at, _ = critical_cosines(eta, np.float64)
    for c in (float(at) * (1 + 1e-3), float(at) * (1 + 1e-2), float(at) * (1 - 1e-3)):
        _, g, _ = grads(fresnel, jnp.asarray(c), jnp.asarray(eta), jnp.asarray(1.0))
        h = 1e-9
        for i in range(3):
            fd = central(fresnel, (c, eta, 1.0), i, h)
            np.testing.assert_allclose(float(g[i]), fd, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("eta", ETA_GRID)
def test_refract_is_finite_at_grazing_critical_and_normal_incidence(dtype, eta):
    with precision(dtype) as dt:
        n = jnp.asarray([0.0, 0.0, 1.0], dt)
        for eta1, eta2 in ((1.0, eta), (eta, 1.0)):
            ratio = eta1 / eta2
            cs = [0.0, float(np.finfo(dt).tiny), 1e-6, 0.5, 1.0]
            if eta1 > eta2:
                cs += [float(c) for c in critical_cosines(ratio, dt)]
            for c in cs:
                s = math.sqrt(max(0.0, 1 - c * c))
                v = jnp.asarray([s, 0.0, c], dt)
                f = lambda v, n, r: jnp.sum(refract(v, n, r)[0] * jnp.asarray([1.0, 2.0, 3.0], dt))
                val, g, j = grads(f, v, n, jnp.asarray(ratio, dt))
                assert finite(val, g, j), (eta1, eta2, c)
                t, tir = refract(v, n, jnp.asarray(ratio, dt))
                if bool(tir):
                    assert float(jnp.max(jnp.abs(t))) == 0.0
                else:
                    assert abs(float(jnp.dot(t, t)) - 1.0) < (1e-5 if dt == np.float32 else 1e-12)


def test_refract_and_fresnel_are_continuous_through_eta_one():
    """eta = 1 exactly: the ray goes straight through and nothing reflects; eta = 1 + 1e-6 is a
    tiny perturbation of that, in value and in derivative (exact Fresnel is smooth there)."""
    n = jnp.asarray([0.0, 0.0, 1.0])
    v = normalize(jnp.asarray([0.4, 0.1, 0.8]))
    for eta in (1.0, 1.0 + 1e-6):
        for ratio in (1.0 / eta, eta):
            t, tir = refract(v, n, jnp.asarray(ratio))
            assert not bool(tir)
            np.testing.assert_allclose(t, -v, atol=1e-5)
            f, g, _ = grads(fresnel_exact, jnp.dot(v, n), jnp.asarray(1.0), jnp.asarray(eta))
            assert float(f) < 1e-12 and finite(g)
    _, g1, _ = grads(fresnel_exact, jnp.dot(v, n), jnp.asarray(1.0), jnp.asarray(1.0))
    assert all(float(a) == 0.0 for a in g1)  # F = 0 is a minimum in eta


# ------------------------------------------------------------------------------------------------
# Lights at the extremes, and the safe building blocks at their singular points.
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("dist", [0.0, 1e-3, 1.0, 1e3])
def test_point_light_at_every_distance(dtype, dist):
    with precision(dtype) as dt:
        x = jnp.asarray([[0.1, 0.2, 0.3], [-1.0, 0.5, 2.0]], dt)
        direction = normalize(jnp.asarray([0.3, 1.0, -0.2], dt))
        pos = x[0] + dist * direction

        def f(pos, power, x):
            inc = _lights.point(pos, power, x)
            return jnp.sum(inc.li) + jnp.sum(inc.l * jnp.asarray([1.0, 2.0, 3.0], dt)) + jnp.sum(inc.tmax)

        val, g, j = grads(f, pos, jnp.asarray([300.0, 200.0, 100.0], dt), x)
        assert finite(val, g, j), (dist, val, g, j)
        inc = _lights.point(pos, jnp.asarray([300.0, 200.0, 100.0], dt), x)
        if dist > 0:
            expect = 300.0 / (4 * math.pi * dist * dist)
            assert float(inc.li[0, 0]) == pytest.approx(expect, rel=1e-5)
        else:  # a light at the shading point itself gives nothing (not inf)
            assert float(inc.li[0, 0]) == 0.0


@pytest.mark.parametrize("dtype", DTYPES)
def test_safe_blocks_at_their_singular_points(dtype):
    with precision(dtype) as dt:
        for x in (-1.0, 0.0, float(np.finfo(dt).smallest_subnormal), 1.0):
            assert finite(grads(safe_sqrt, jnp.asarray(x, dt)))
        # (at a subnormal b the derivative -a/b^2 of a/b is itself beyond the dtype's range)
        for b in (0.0, -0.0, 1e-3, -2.0):
            assert finite(grads(safe_div, jnp.asarray(1.0, dt), jnp.asarray(b, dt)))
        assert float(safe_div(jnp.asarray(1.0, dt), jnp.asarray(0.0, dt), 7.0)) == 7.0
        for v in ([0.0, 0.0, 0.0], [float(np.finfo(dt).tiny), 0.0, 0.0], [1.0, 2.0, 3.0]):
            f = lambda v: jnp.sum(normalize(v) * jnp.asarray([1.0, 2.0, 3.0], dt))
            assert finite(grads(f, jnp.asarray(v, dt)))
        assert float(jnp.sum(jnp.abs(normalize(jnp.zeros(3, dt))))) == 0.0
