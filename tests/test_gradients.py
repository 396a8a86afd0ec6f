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
from jaxrt import _shading
from jaxrt.lights import _directional, _point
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
        inc = _point.incident(pos, power, x)
        return inc.l, inc.li, inc.tmax
    check_grads(f, (pos, _a(300.0, 200.0, 100.0), x), order=1, modes=("fwd", "rev"), eps=1e-7 * dist)


def test_directional_light():
    def f(direction, irradiance, x):
        inc = _directional.incident(direction, irradiance, x)
        return inc.l, inc.li
    check_grads(f, (_unit(-1, 2, 1), _a(1.0, 0.95, 0.9), X), order=1, modes=("fwd", "rev"))


# ------------------------------------------------------------------------------------------------
# Whole renders, for every kind of parameter.
# ------------------------------------------------------------------------------------------------

# A glass half-space (z < 0) seen from above, with a tilted diffuse + Phong wall inside it, lit by
# a point light and a directional light that are inside the glass too (so no shadow ray crosses
# the interface). Every surface is an infinite plane and no shadow falls anywhere, so the image
# has no edge at all: it is smooth in every parameter, eta included (which bends the camera rays
# onto other wall points and weighs them by Fresnel). The mirror rays leave to the background.
SLAB = {
    "camera": {"eye": [0.3, 0.5, 4], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 50, "width": 12, "height": 8},
    "background": [0.2, 0.3, 0.4],
    "ambient": 0.1,
    "materials": {
        "glass": {"rho_r": 0.8, "rho_t": 0.9, "eta": 1.5},
        "wall": {"rho": [0.8, 0.6, 0.4], "rho_s": 0.3, "p": 8},
    },
    "shapes": [
        {"type": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "material": "glass"},
        {"type": "plane", "point": [0, 0, -2], "normal": [0, 0.3, 1], "material": "wall"},
    ],
    "lights": [
        {"type": "point", "position": [0.4, 0.3, -1.2], "power": 30},
        {"type": "directional", "direction": [0.2, 1, -0.1], "irradiance": 2},
    ],
}

# one parameter of each kind: path, the entry checked (a channel of a colour), FD step
KINDS = {
    "rho": ("wall.rho", 1, 1e-4),
    "rho_s": ("wall.rho_s", 0, 1e-4),
    "p": ("wall.p", None, 1e-5),
    "rho_r": ("glass.rho_r", 2, 1e-4),
    "rho_t": ("glass.rho_t", 0, 1e-4),
    "eta": ("glass.eta", None, 1e-6),
    "light power": ("lights[0].power", 1, 1e-3),
    "irradiance": ("lights[1].irradiance", 0, 1e-4),
    "ambient": ("ambient", 2, 1e-4),
    "background": ("background", 1, 1e-4),
}
# each of these enters a depth-1 render affinely (no product of two of them on any path)
AFFINE = ("rho", "rho_s", "rho_t", "rho_r", "light power", "irradiance", "ambient", "background")


class FlatRender:
    """A scene's render as a function of one flat vector of parameters, jit-compiled once."""

    def __init__(self, doc, paths, **render_kw):
        self.scene = jaxrt.scene_from_dict(doc)
        every = jaxrt.parameters(self.scene)
        self.params = {k: every[k] for k in paths}
        self.theta, self.unravel = ravel_pytree(self.params)
        scene = self.scene
        self.image = jax.jit(lambda th: jaxrt.render(scene, self.unravel(th), **render_kw))

    def index(self, path, channel=None):
        """Position of ``path`` (or one channel of it) in the flat vector."""
        offset = 0
        for k in sorted(self.params):  # ravel_pytree's order: sorted dict keys
            if k == path:
                return offset + (channel or 0)
            offset += int(np.size(self.params[k]))
        raise KeyError(path)

    def of_entry(self, i):
        """The image as a function of entry ``i`` alone (the others at their scene values); the
        tangent it feeds the compiled render is dense, so every entry shares one program."""
        return lambda x: self.image(self.theta.at[i].set(x))


@pytest.fixture(scope="module")
def slab():
    paths = [path for path, _, _ in KINDS.values()]
    return FlatRender(SLAB, paths, spp=1, sampler="center", max_depth=1, branching="tree")


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
def test_slab_image_depends_on_every_parameter_kind(slab):
    img = slab.image(slab.theta)
    assert img.shape == (8, 12, 3) and bool(jnp.all(jnp.isfinite(img)))
    for kind, (path, ch, _) in KINDS.items():
        _, t = jax.jvp(slab.of_entry(slab.index(path, ch)), (slab.theta[slab.index(path, ch)],), (_a(1.0),))
        assert float(jnp.max(jnp.abs(t))) > 1e-3, f"{kind}: the image does not depend on {path}"


@pytest.mark.parametrize("kind", list(KINDS))
def test_render_check_grads_per_parameter_kind(slab, kind):
    path, ch, eps = KINDS[kind]
    i = slab.index(path, ch)
    check_grads(slab.of_entry(i), (slab.theta[i],), order=1, modes=("fwd", "rev"), eps=eps)


@pytest.mark.parametrize("kind", AFFINE)
def test_render_derivative_of_an_affine_parameter_is_the_exact_difference(slab, kind):
    # F(x) = a + b x, so dF/dx = F(x + 1) - F(x) with no truncation error at all
    path, ch, _ = KINDS[kind]
    i = slab.index(path, ch)
    f, x = slab.of_entry(i), slab.theta[i]
    _, tangent = jax.jvp(f, (x,), (_a(1.0),))
    np.testing.assert_allclose(tangent, f(x + 1.0) - f(x), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("eta", [1.0, 1.2, 2.5, 4.0])
def test_render_check_grads_in_eta_across_its_range(slab, eta):
    i = slab.index("glass.eta")
    check_grads(slab.of_entry(i), (_a(eta),), order=1, modes=("fwd", "rev"), eps=1e-6)


def test_render_check_grads_in_every_parameter_at_once(slab):
    check_grads(slab.image, (slab.theta,), order=1, modes=("fwd", "rev"), eps=1e-6)


def test_jvp_jacfwd_linearize_vjp_and_grad_agree(slab):
    th = slab.theta
    w = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, (8, 12, 3)))
    loss = lambda th: jnp.sum(w * slab.image(th))
    g = jax.grad(loss)(th)
    jf = jax.jacfwd(loss)(th)
    np.testing.assert_allclose(jf, g, rtol=1e-12, atol=1e-12)
    # the image's full Jacobian, forward mode, against one reverse-mode pullback
    jac = jax.jacfwd(slab.image)(th)  # (8, 12, 3, n)
    _, pullback = jax.vjp(slab.image, th)
    np.testing.assert_allclose(jnp.einsum("hwc,hwcn->n", w, jac), pullback(w)[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(pullback(w)[0], g, rtol=1e-12, atol=1e-12)
    # directional derivatives: jvp and linearize against the gradient and the Jacobian
    _, lin = jax.linearize(slab.image, th)
    for k, t in enumerate(np.random.default_rng(1).normal(size=(3, th.size))):
        t = jnp.asarray(t)
        _, jt = jax.jvp(slab.image, (th,), (t,))
        np.testing.assert_allclose(jt, jac @ t, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(lin(t), jt, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(jnp.sum(w * jt), jnp.dot(g, t), rtol=1e-11, atol=1e-12)


def test_partial_params_and_single_channels_differentiate_like_the_full_set(slab):
    # naming one channel (``wall.rho[1]``) gives the same derivative as that entry of the full set
    scene = slab.scene
    f = lambda x: jaxrt.render(scene, {**slab.params, "wall.rho[1]": x}, spp=1, max_depth=1, branching="tree")
    i = slab.index("wall.rho", 1)
    _, t_channel = jax.jvp(f, (slab.theta[i],), (_a(1.0),))
    _, t_flat = jax.jvp(slab.of_entry(i), (slab.theta[i],), (_a(1.0),))
    np.testing.assert_allclose(t_channel, t_flat, rtol=1e-13, atol=1e-14)


# A glass sphere (two refractions, entering and leaving) in front of a lit diffuse wall, seen so
# closely that every pixel looks through the sphere: each camera ray refracts in, out, and hits
# the infinite wall, so the image is smooth in eta (no silhouette, no shadow, and no total
# internal reflection inside a sphere). max_depth 2 is camera -> sphere -> sphere -> wall.
SPHERE = {
    "camera": {"eye": [0, 0, 4], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 14, "width": 12, "height": 8},
    "background": [0.2, 0.3, 0.4],
    "materials": {"glass": {"rho_t": 1, "eta": 1.5}, "wall": {"rho": [0.8, 0.6, 0.4]}},
    "shapes": [
        {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "glass"},
        {"type": "plane", "point": [0, 0, -3], "normal": [0, 0, 1], "material": "wall"},
    ],
    "lights": [{"type": "point", "position": [0.4, 0.3, -2.2], "power": 30}],
}


def test_render_check_grads_in_eta_through_a_glass_sphere():
    scene = jaxrt.scene_from_dict(SPHERE)
    f = jax.jit(lambda eta: jaxrt.render(scene, {"glass.eta": eta}, spp=1, max_depth=2, branching="tree"))
    img = f(_a(1.5))
    assert float(jnp.min(img)) > 0.05  # every pixel sees the lit wall through the sphere
    _, t = jax.jvp(f, (_a(1.5),), (_a(1.0),))
    assert float(jnp.max(jnp.abs(t))) > 0.05
    for eta in (1.0, 1.2, 1.5, 4.0):
        check_grads(f, (_a(eta),), order=1, modes=("fwd", "rev"), eps=1e-6)


def test_render_traced_first_then_called_eagerly():
    """Regression: the scene's device copy, made by its first render, was cached as a tracer when
    that first render ran under an outer ``jax.jit`` (or ``grad``), and every later render of the
    scene failed with ``UnexpectedTracerError`` (fixed in ``_render._on_device``)."""
    doc = {
        "camera": {"eye": [0, 0, 3], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 40, "width": 6, "height": 4},
        "ambient": 0.1,
        "materials": {"m": {"rho": [0.2, 0.5, 0.8]}},
        "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 0.8, "material": "m"}],
    }
    scene = jaxrt.scene_from_dict(doc)
    loss = lambda ka: jnp.sum(jaxrt.render(scene, {"ambient": ka}, max_depth=0))
    g = jax.jit(jax.grad(loss))(_a(0.1, 0.1, 0.1))
    img = jaxrt.render(scene, {"ambient": _a(0.1, 0.1, 0.1)}, max_depth=0)  # eagerly, afterwards
    # the image is (rho / pi) k_a on the sphere and 0 elsewhere: linear in k_a per channel
    np.testing.assert_allclose(g, jnp.sum(img, axis=(0, 1)) / 0.1, rtol=1e-12)
    assert float(jnp.min(g)) > 0
