"""Reflection, refraction and dielectric Fresnel against closed forms (jaxrt._optics)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrt._optics import fresnel_exact, fresnel_schlick, reflect, refract

ETAS = [1.1, 1.33, 1.5, 2.4]


def _f(fn, theta, eta1, eta2):
    """Fresnel ``fn`` at incidence angle ``theta`` (radians) on ``eta1``'s side, as a float."""
    return float(fn(jnp.asarray(math.cos(theta)), jnp.asarray(eta1), jnp.asarray(eta2)))


def _textbook_fresnel(theta1, eta1, eta2):
    """Unpolarized reflectance from the angle forms (sin/tan of sums and differences): an
    independent route to ``(rho_par^2 + rho_perp^2) / 2``."""
    s2 = eta1 / eta2 * math.sin(theta1)
    if s2 >= 1:
        return 1.0
    theta2 = math.asin(s2)
    if theta1 == 0:
        return ((eta1 - eta2) / (eta1 + eta2)) ** 2
    rs = math.sin(theta1 - theta2) ** 2 / math.sin(theta1 + theta2) ** 2
    rp = math.tan(theta1 - theta2) ** 2 / math.tan(theta1 + theta2) ** 2
    return 0.5 * (rs + rp)


# --- Fresnel -----------------------------------------------------------------------------------

@pytest.mark.parametrize("eta", ETAS)
@pytest.mark.parametrize("fn", [fresnel_exact, fresnel_schlick], ids=["exact", "schlick"])
def test_normal_incidence_is_r0_both_ways(fn, eta):
    r0 = ((eta - 1) / (eta + 1)) ** 2
    assert _f(fn, 0.0, 1.0, eta) == pytest.approx(r0, rel=1e-12)
    assert _f(fn, 0.0, eta, 1.0) == pytest.approx(r0, rel=1e-12)


@pytest.mark.parametrize("eta", ETAS)
def test_exact_parallel_reflectance_vanishes_at_brewster(eta):
    tb = math.atan(eta)  # Brewster's angle from air into eta
    c1 = math.cos(tb)
    c2 = math.sqrt(1 - (math.sin(tb) / eta) ** 2)
    rho_par = (eta * c1 - 1 * c2) / (eta * c1 + 1 * c2)
    rho_perp = (1 * c1 - eta * c2) / (1 * c1 + eta * c2)
    assert abs(rho_par) < 1e-12  # the closed form itself: tan(theta_B) = eta
    f = _f(fresnel_exact, tb, 1.0, eta)
    assert f == pytest.approx(rho_perp**2 / 2, rel=1e-10)
    # and the same inside the dense medium, at its Brewster angle atan(1/eta)
    tbi = math.atan(1 / eta)
    c1 = math.cos(tbi)
    c2 = math.sqrt(1 - (eta * math.sin(tbi)) ** 2)
    rho_perp = (eta * c1 - c2) / (eta * c1 + c2)
    assert _f(fresnel_exact, tbi, eta, 1.0) == pytest.approx(rho_perp**2 / 2, rel=1e-10)


@pytest.mark.parametrize("eta1,eta2", [(1.0, 1.5), (1.5, 1.0), (1.0, 1.33), (1.33, 1.0), (1.2, 2.0), (2.4, 1.1)])
def test_exact_matches_the_angle_form_everywhere(eta1, eta2):
    for deg in np.linspace(0, 89.9, 200):
        th = math.radians(deg)
        assert _f(fresnel_exact, th, eta1, eta2) == pytest.approx(_textbook_fresnel(th, eta1, eta2), abs=1e-12)


@pytest.mark.parametrize("eta", [1.33, 1.5, 2.4])
def test_total_internal_reflection_beyond_the_critical_angle(eta):
    tc = math.asin(1 / eta)  # dense (eta) -> thin (1)
    for fn in (fresnel_exact, fresnel_schlick):
        for th in (tc + 1e-9, tc + 1e-3, tc + 0.1, (tc + math.pi / 2) / 2, math.pi / 2 - 1e-6):
            assert _f(fn, th, eta, 1.0) == 1.0
        # continuity: F climbs to 1 as the angle reaches the critical angle from below
        below = [_f(fn, tc - d, eta, 1.0) for d in (1e-1, 1e-2, 1e-4, 1e-6, 1e-10)]
        assert all(b < a for a, b in zip(below[1:], below[:-1])), below
        assert 1 - below[-1] < 1e-3
        assert below[-1] < 1.0
    # the same angles from the thin side never reflect totally
    assert _f(fresnel_exact, tc + 0.1, 1.0, eta) < 0.2


@pytest.mark.parametrize("fn", [fresnel_exact, fresnel_schlick], ids=["exact", "schlick"])
def test_grazing_limit_is_one_and_range_is_unit(fn):
    for e1, e2 in [(1.0, 1.5), (1.5, 1.0)]:
        assert _f(fn, math.pi / 2, e1, e2) == pytest.approx(1.0, abs=1e-12)
        f = fn(jnp.cos(jnp.linspace(0, math.pi / 2, 501)), e1, e2)
        assert bool(jnp.all((f >= 0) & (f <= 1)))


def test_exact_is_reciprocal():
    """The reflectance of an interface is the same from either side along the same ray path."""
    eta = 1.5
    for deg in (5, 20, 35, 40):
        t1 = math.radians(deg)  # inside glass
        t2 = math.asin(eta * math.sin(t1))  # in air
        assert _f(fresnel_exact, t1, eta, 1.0) == pytest.approx(_f(fresnel_exact, t2, 1.0, eta), rel=1e-12)


def test_schlick_formula_and_thinner_side_cosine():
    eta = 1.5
    r0 = ((1 - eta) / (1 + eta)) ** 2
    for deg in (0, 10, 30, 60, 80, 89):
        th = math.radians(deg)
        assert _f(fresnel_schlick, th, 1.0, eta) == pytest.approx(r0 + (1 - r0) * (1 - math.cos(th)) ** 5, rel=1e-12)
    for deg in (0, 10, 25, 40):  # dense -> thin: the cosine of the refracted (air-side) angle
        th = math.radians(deg)
        c2 = math.sqrt(1 - (eta * math.sin(th)) ** 2)
        assert _f(fresnel_schlick, th, eta, 1.0) == pytest.approx(r0 + (1 - r0) * (1 - c2) ** 5, rel=1e-12)
    # eta = 1: F = (1 - cos)^5 (scene-format reading 8)
    assert _f(fresnel_schlick, math.radians(60), 1.0, 1.0) == pytest.approx(0.5**5, rel=1e-12)


@pytest.mark.parametrize("eta1,eta2", [(1.0, 1.5), (1.5, 1.0), (1.0, 1.33)])
def test_schlick_is_close_to_exact_at_small_angles(eta1, eta2):
    # small on the thinner side: up to 30 degrees there (under 20 degrees inside eta 1.5)
    degs = (0, 5, 10, 20, 30) if eta1 < eta2 else (0, 5, 10, 15, 19)
    for deg in degs:
        th = math.radians(deg)
        e, s = _f(fresnel_exact, th, eta1, eta2), _f(fresnel_schlick, th, eta1, eta2)
        assert abs(e - s) < 0.005, (deg, e, s)
    # ... and is only an approximation: clearly different near grazing from the thin side
    if eta1 < eta2:
        th = math.radians(80)
        assert abs(_f(fresnel_exact, th, eta1, eta2) - _f(fresnel_schlick, th, eta1, eta2)) > 0.01


def test_fresnel_gradients_are_finite_at_the_edges():
    """Normal, grazing and critical incidence: no NaN or inf in the derivative (float32 too)."""
    tc = math.cos(math.asin(1 / 1.5))
    for x64 in (True, False):
        with jax.enable_x64(x64):
            dt = jnp.result_type(float)
            cs = jnp.asarray([1.0, 0.0, tc, 0.5], dt)
            for fn in (fresnel_exact, fresnel_schlick):
                g = jax.jit(jax.vmap(jax.grad(lambda c, e: fn(c, e, 1.0) + fn(c, 1.0, e), argnums=(0, 1)),
                                     in_axes=(0, None)))
                dc, de = g(cs, jnp.asarray(1.5, dt))
                assert bool(jnp.all(jnp.isfinite(dc)) & jnp.all(jnp.isfinite(de))), (fn.__name__, x64, dc, de)


# --- Directions --------------------------------------------------------------------------------

def _random_pairs(seed, n=200):
    """Unit ``v`` and ``n`` with ``n.v > 0`` (the optics conventions)."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    nn = rng.normal(size=(n, 3))
    nn /= np.linalg.norm(nn, axis=1, keepdims=True)
    nn *= np.sign(np.sum(nn * v, axis=1, keepdims=True))
    return v, nn


def test_reflect_is_the_mirror_formula():
    v, n = _random_pairs(0)
    r = np.asarray(reflect(jnp.asarray(v), jnp.asarray(n)))
    vn = np.sum(v * n, axis=1, keepdims=True)
    np.testing.assert_allclose(r, 2 * vn * n - v, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1, atol=1e-13)
    np.testing.assert_allclose(np.sum(r * n, axis=1), vn[:, 0], atol=1e-13)  # equal angles
    np.testing.assert_allclose(np.cross(r + v, n), 0, atol=1e-13)  # r + v along n: coplanar, mirror
    # the concrete case: a ray going down at 45 degrees bounces up at 45 degrees
    v1 = jnp.asarray([[-1.0, 1.0, 0.0]]) / math.sqrt(2)  # toward the eye: up and to -x
    r1 = reflect(v1, jnp.asarray([[0.0, 1.0, 0.0]]))
    np.testing.assert_allclose(r1, [[1 / math.sqrt(2), 1 / math.sqrt(2), 0]], atol=1e-15)


@pytest.mark.parametrize("eta1,eta2", [(1.0, 1.5), (1.5, 1.0), (1.33, 1.0), (1.0, 2.4)])
def test_refract_obeys_snell(eta1, eta2):
    v, n = _random_pairs(1)
    t, tir = refract(jnp.asarray(v), jnp.asarray(n), jnp.full(len(v), eta1 / eta2))
    t, tir = np.asarray(t), np.asarray(tir)
    cos1 = np.sum(v * n, axis=1)
    sin1 = np.sqrt(np.maximum(0, 1 - cos1**2))
    want_tir = eta1 / eta2 * sin1 > 1
    np.testing.assert_array_equal(tir, want_tir)
    if eta1 > eta2:
        assert want_tir.any() and (~want_tir).any()
    else:
        assert not want_tir.any()
    ok = ~tir
    tt = t[ok]
    np.testing.assert_allclose(np.linalg.norm(tt, axis=1), 1, atol=1e-12)
    nn, vv = n[ok], v[ok]
    assert np.all(np.sum(tt * nn, axis=1) < 0)  # goes through to the other side
    sin2 = np.linalg.norm(np.cross(tt, nn), axis=1)
    np.testing.assert_allclose(eta1 * sin1[ok], eta2 * sin2, atol=1e-12)
    # in the plane of incidence, on the far side of the normal from v
    np.testing.assert_allclose(np.sum(np.cross(vv, nn) * tt, axis=1), 0, atol=1e-12)
    tang_v = vv - np.sum(vv * nn, 1, keepdims=True) * nn
    tang_t = tt - np.sum(tt * nn, 1, keepdims=True) * nn
    assert np.all(np.sum(tang_v * tang_t, axis=1) <= 1e-12)
    np.testing.assert_array_equal(t[tir], 0.0)


def test_refract_straight_through_and_at_normal_incidence():
    v = jnp.asarray([[0.6, 0.8, 0.0]])
    n = jnp.asarray([[0.0, 1.0, 0.0]])
    t, tir = refract(v, n, jnp.asarray([1.0]))  # equal indices: no bending
    np.testing.assert_allclose(t, -v, atol=1e-15)
    assert not bool(tir[0])
    t, tir = refract(n, n, jnp.asarray([1 / 1.5]))
    np.testing.assert_allclose(t, -n, atol=1e-15)
    assert not bool(tir[0])
