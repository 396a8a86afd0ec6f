"""Exact gradients, in both AD modes: ``jax.test_util.check_grads`` (forward and reverse against
central finite differences, float64) on every shading and optics function at smooth points,
then on whole renders for every kind of parameter, and the AD entry points against each other.

Whole renders use tiny images, one centre sample per pixel and shallow recursion, and every
scene is compiled once per AD mode: the render is a function of *all* its parameters as one
flat vector (so the varied set, hence the compiled program, is the same for every parameter
kind) and each check moves one entry of that vector.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree
from jax.test_util import check_grads

import jaxrt
from jaxrt import _lights, _shading
from jaxrt._math import normalize, safe_div, safe_pow, safe_sqrt
from jaxrt._optics import fresnel_exact, fresnel_schlick, reflect, refract


def _a(*x):
    """A float64 array: a scalar for one number, a vector for several."""
    return jnp.asarray(np.array(x[0] if len(x) == 1 else x, np.float64))


def _unit(*x):
    v = np.array(x, np.float64)
    return jnp.asarray(v / np.linalg.norm(v))


def _rows(*vs):
    """Several unit vectors as an ``(N, 3)`` batch."""
    return jnp.stack([_unit(*v) for v in vs])


# ------------------------------------------------------------------------------------------------
# The building blocks, one by one, at points where they are smooth (kinks are in test_stability).
# ------------------------------------------------------------------------------------------------

N = _rows((0, 0, 1), (0.1, -0.2, 1), (0.3, 0.1, 0.9))
L = _rows((0.3, 0.2, 0.9), (-0.4, 0.1, 0.8), (0.2, 0.2, 1.0))
V = _rows((-0.25, -0.2, 0.9), (0.45, -0.1, 0.85), (-0.1, -0.15, 1.0))
LI = jnp.asarray(np.array([[1.0, 2.0, 0.5], [3.0, 0.1, 1.0], [0.7, 0.7, 0.7]]))


def test_ambient():
    check_grads(_shading.ambient, (_a(0.2, 0.5, 0.9), _a(0.05, 0.1, 0.3)), order=1, modes=("fwd", "rev"))


def test_lambert():
    check_grads(_shading.lambert, (_a(0.2, 0.5, 0.9), LI, N, L), order=1, modes=("fwd", "rev"))


def _views(l, n, cos):
    """Unit view directions at angle ``acos(cos)`` from each mirror direction ``r_l``."""
    r = reflect(l, n)
    u = jnp.cross(r, jnp.asarray(np.array([0.3, 1.0, 0.2])))
    u = u / jnp.linalg.norm(u, axis=-1, keepdims=True)
    cos = jnp.asarray(cos)[:, None]
    return cos * r + jnp.sqrt(1 - cos * cos) * u


@pytest.mark.parametrize("p", [0.5, 1.0, 40.0, 100.0, 1e4])
def test_phong_including_the_exponent(p):
    # v.r_l is put where the lobe max(0, v.r_l)^p is 0.8, 0.5 and 0.2: smooth and not negligible.
    # Central differences are accurate to eps^2 f3 / 6, the third derivative f3 ~ p^3 in the cosine.
    cos = np.array([0.8, 0.5, 0.2]) ** (1.0 / p)
    v = _views(L, N, cos)
    np.testing.assert_allclose(jnp.sum(v * reflect(L, N), -1), cos, rtol=1e-12)
    eps = min(1e-5, 0.1 / p ** 1.5)
    check_grads(_shading.phong, (_a(0.3, 0.6, 0.9), _a(p), LI, N, L, v), order=1, modes=("fwd", "rev"), eps=eps)


@pytest.mark.parametrize("x", [1e-3, 0.2, 0.5, 0.99, 1.5])
@pytest.mark.parametrize("p", [0.5, 1.0, 3.0, 100.0])
def test_safe_pow(x, p):
    # central differences are accurate to eps^2 f'''; f''' ~ p^3 x^(p-3) near 0 and for big p
    eps = 1e-7 if (x < 0.01 or p >= 100) else 1e-5
    check_grads(safe_pow, (_a(x), _a(p)), order=1, modes=("fwd", "rev"), eps=eps)


def test_safe_pow_at_a_huge_exponent():
    # 1e4 needs x very close to 1 for a value that is not 0: (1 - 1e-4)^1e4 = 0.37
    check_grads(safe_pow, (_a(1 - 1e-4), _a(1e4)), order=1, modes=("fwd", "rev"), eps=1e-9)


def test_safe_pow_matches_the_plain_power_and_its_derivatives():
    x, p = jnp.linspace(0.05, 1.0, 20), jnp.array(7.5)
    np.testing.assert_allclose(safe_pow(x, p), x**p, rtol=1e-13)
    gx, gp = jax.vmap(jax.grad(safe_pow, (0, 1)), (0, None))(x, p)
    np.testing.assert_allclose(gx, p * x ** (p - 1), rtol=1e-13)
    np.testing.assert_allclose(gp, x**p * np.log(x), rtol=1e-12, atol=1e-300)


def test_reflect():
    check_grads(reflect, (V, N), order=1, modes=("fwd", "rev"))


# (eta1, eta2, cosines of incidence): both directions through an interface, the cosines kept
# off the clip at 0 and 1 and away from the critical angle by more than the FD step.
INTERFACES = [
    (1.0, 1.5, [0.05, 0.3, 0.7, 0.99]),
    (1.5, 1.0, [0.76, 0.85, 0.99]),  # critical cosine 0.745
    (1.0, 4.0, [0.1, 0.5, 0.9]),
    (4.0, 1.0, [0.975, 0.99]),  # critical cosine 0.968
    (1.0, 1.0 + 1e-6, [0.2, 0.8]),
    (1.0 + 1e-6, 1.0, [0.2, 0.8]),  # critical cosine 1.4e-3
    (1.0, 1.0, [0.2, 0.8]),
    (1.33, 2.4, [0.3, 0.9]),
]


def _interfaces():
    for e1, e2, cs in INTERFACES:
        for c in cs:
            yield pytest.param(e1, e2, c, id=f"{e1:g}->{e2:g}@{c:g}")


@pytest.mark.parametrize("eta1,eta2,c", list(_interfaces()))
def test_fresnel_exact(eta1, eta2, c):
    check_grads(fresnel_exact, (_a(c), _a(eta1), _a(eta2)), order=1, modes=("fwd", "rev"), eps=1e-7)


@pytest.mark.parametrize("eta1,eta2,c", list(_interfaces()))
def test_fresnel_schlick(eta1, eta2, c):
    if eta1 == eta2:
        # Schlick switches the cosine it uses at eta1 == eta2 (the thinner side's), so its
        # derivative in eta jumps there; check the cosine alone (a kink of the model, not a bug).
        check_grads(lambda c: fresnel_schlick(c, _a(eta1), _a(eta2)), (_a(c),), order=1, modes=("fwd", "rev"))
        return
    # within 1e-6 of eta1 == eta2 the step must not reach the switch
    eps = 1e-9 if abs(eta1 - eta2) < 1e-3 else 1e-7
    check_grads(fresnel_schlick, (_a(c), _a(eta1), _a(eta2)), order=1, modes=("fwd", "rev"), eps=eps)


@pytest.mark.parametrize("eta1,eta2,c", list(_interfaces()))
def test_refract(eta1, eta2, c):
    n = _unit(0.1, 0.2, 1.0)
    side = _unit(1.0, -0.3, 0.0)
    side = side - jnp.dot(side, n) * n
    v = c * n + math.sqrt(1 - c * c) * side / jnp.linalg.norm(side)
    ratio = _a(eta1 / eta2)
    t, tir = refract(v, n, ratio)
    assert not bool(tir)
    assert jnp.dot(t, t) == pytest.approx(1.0, abs=1e-12)
    check_grads(lambda v, n, r: refract(v, n, r)[0], (v, n, ratio), order=1, modes=("fwd", "rev"), eps=1e-7)


def test_safe_sqrt_div_normalize():
    check_grads(safe_sqrt, (_a(1e-3, 0.5, 4.0),), order=1, modes=("fwd", "rev"), eps=1e-7)
    check_grads(safe_div, (_a(1.0, -2.0, 3.0), _a(0.5, 4.0, -1e-2)), order=1, modes=("fwd", "rev"), eps=1e-7)
    check_grads(normalize, (jnp.asarray(np.array([[1.0, 2.0, -0.5], [1e-3, 0.0, 2e-3]])),), order=1,
                modes=("fwd", "rev"), eps=1e-8)


X = jnp.asarray(np.array([[0.0, 0.0, 0.0], [0.5, -0.2, 0.1], [-1.0, 0.3, 2.0]]))


@pytest.mark.parametrize("dist", [1e-3, 1.0, 1e3])
def test_point_light(dist):
    pos = _a(0.3, 1.0, -0.2) * dist
    x = X * dist * 0.1
    def f(pos, power, x):
        inc = _lights.point(pos, power, x)
        return inc.l, inc.li, inc.tmax
    check_grads(f, (pos, _a(300.0, 200.0, 100.0), x), order=1, modes=("fwd", "rev"), eps=1e-7 * dist)


def test_directional_light():
    def f(direction, irradiance, x):
        inc = _lights.directional(direction, irradiance, x)
        return inc.l, inc.li
    check_grads(f, (_unit(-1, 2, 1), _a(1.0, 0.95, 0.9), X), order=1, modes=("fwd", "rev"))
