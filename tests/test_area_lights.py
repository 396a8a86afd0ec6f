"""Area lights (the scene format's addendum): closed forms (a small far emitter is a point light
of power ``4 pi Le A``; the irradiance under a square emitter is its point-to-parallel-rectangle
form factor), the emitter seen directly (its front adds ``Le``, its back nothing, at every
depth), the points' placement per sampler, the loader's errors, the derivatives of
``lights[i].radiance`` against finite differences, NaN-free derivatives at grazing emitters and
on the emitter's plane, and ``shade(trace) == render``.

Tiny images, float64 (``conftest.py``), the centre sampler unless a test says otherwise."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxrt
from jaxrt.lights import Sampling, _area

FLOOR = {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"}
RHO = [0.8, 0.5, 0.2]
LE = [2.0, 3.0, 1.5]


def doc(shapes, lights, materials=None, *, eye=(3, 1, 0), look_at=(0, 0, 0), up=(0, 1, 0), fov=30, width=5,
        height=5, render=None, **top):
    d = {"camera": {"eye": list(eye), "look_at": list(look_at), "up": list(up), "fov": fov, "width": width,
                    "height": height},
         "render": {"spp": 1, "sampler": "center", "max_depth": 2, **(render or {})},
         "materials": materials or {"floor": {"rho": RHO}, "lamp": {}},
         "shapes": list(shapes), "lights": list(lights)}
    d.update(top)
    return d


def img(d, params=None, **kw):
    return np.asarray(jaxrt.render(jaxrt.scene_from_dict(d), params, **kw))


def centre(image):
    h, w, _ = image.shape
    return image[h // 2, w // 2]


def square(h, side, material="lamp", down=True):
    """A square quad of ``side`` centred over the origin at height ``h``, facing down (or up)."""
    e1, e2 = [side, 0, 0], [0, 0, side]
    return {"type": "quad", "corner": [-side / 2, h, -side / 2], "edge1": e1 if down else e2,
            "edge2": e2 if down else e1, "material": material}


def form_factor(px, pz, h, x0, x1, z0, z1):
    """The form factor from a differential area at ``(px, 0, pz)`` facing up to the parallel
    rectangle ``[x0, x1] x [z0, z1]`` at height ``h`` facing down (sum of the corner-rectangle
    closed form, which is odd in each of its arguments)."""
    def f(a, b):
        a, b = a / h, b / h
        p, q = math.sqrt(1 + a * a), math.sqrt(1 + b * b)
        return (a / p * math.atan(b / p) + b / q * math.atan(a / q)) / (2 * math.pi)

    return f(x1 - px, z1 - pz) - f(x0 - px, z1 - pz) - f(x1 - px, z0 - pz) + f(x0 - px, z0 - pz)


# --- closed forms ------------------------------------------------------------------------------

SMALL = {
    "quad": square(2.0, 0.02),
    "triangle": {"type": "triangle", "vertices": [[-0.01, 2, -0.01], [0.02, 2, -0.01], [-0.01, 2, 0.02]],
                 "material": "lamp"},
    "mesh": {"type": "mesh", "vertices": [[-0.01, 2, -0.01], [0.01, 2, -0.01], [0.01, 2, 0.01], [-0.01, 2, 0.01]],
             "faces": [[0, 1, 2], [0, 2, 3]], "material": "lamp"},
}


@pytest.mark.parametrize("kind", SMALL)
def test_small_far_emitter_at_its_foot_is_a_point_light_of_power_4_pi_le_a(kind):
    area = 0.03 * 0.03 / 2 if kind == "triangle" else 0.02 * 0.02  # each centred over the origin, facing down
    area_img = centre(img(doc([FLOOR, SMALL[kind]], [{"type": "area", "shape": 1, "radiance": LE}])))
    power = (4 * math.pi * area * np.array(LE)).tolist()
    point_img = centre(img(doc([FLOOR], [{"type": "point", "position": [0, 2, 0], "power": power}])))
    assert np.all(area_img > 0)
    np.testing.assert_allclose(area_img, point_img, rtol=1e-4)
    np.testing.assert_allclose(point_img, np.array(RHO) / math.pi * np.array(LE) * area / 4.0, rtol=1e-12)


def _floor_points(d):
    """Where each pixel centre's ray meets the floor ``y = 0`` (the scene format's camera)."""
    c = d["camera"]
    eye, look, up = (np.array(c[k], float) for k in ("eye", "look_at", "up"))
    f = (look - eye) / np.linalg.norm(look - eye)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    w, h = c["width"], c["height"]
    tan = math.tan(math.radians(c["fov"]) / 2)
    x, y = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    a, b = (2 * x / w - 1) * tan * w / h, (1 - 2 * y / h) * tan
    dirs = f + a[..., None] * r + b[..., None] * u
    t = -eye[1] / dirs[..., 1]
    assert np.all(t > 0)
    return eye + t[..., None] * dirs


def test_irradiance_under_a_square_emitter_is_its_form_factor():
    """A unit square at height 2 over a diffuse floor, 32 x 32 points (their midpoint rule is
    within 5e-5 of the integral here): every pixel is ``rho Le F`` to 1e-4."""
    d = doc([FLOOR, square(2.0, 1.0)], [{"type": "area", "shape": 1, "radiance": LE, "samples": 1024}],
            eye=(0, 1.5, 3), width=9, height=7, fov=40)
    got = img(d)
    pts = _floor_points(d)
    ff = np.array([[form_factor(p[0], p[2], 2.0, -0.5, 0.5, -0.5, 0.5) for p in row] for row in pts])
    want = ff[..., None] * np.array(RHO) * np.array(LE)
    np.testing.assert_allclose(got, want, rtol=1e-4)
    err = float(np.max(np.abs(got / want - 1)))
    print(f"\nform factor: largest relative error {err:.2e}")


def test_a_face_of_zero_area_carries_no_light():
    good = [[-0.5, 2, -0.5], [0.5, 2, -0.5], [0.5, 2, 0.5]]
    mesh = {"type": "mesh", "vertices": good + [[0.2, 2, 0.2]], "faces": [[0, 2, 1], [0, 3, 2], [3, 3, 1]],
            "material": "lamp"}
    with_bad = img(doc([FLOOR, mesh], [{"type": "area", "shape": 1, "radiance": LE}]))
    mesh["faces"] = mesh["faces"][:2]
    np.testing.assert_allclose(with_bad, img(doc([FLOOR, mesh], [{"type": "area", "shape": 1, "radiance": LE}])),
                               rtol=1e-14, atol=0)


# --- seen directly -----------------------------------------------------------------------------

def _look_up(down=True, two_sided=False, lamp=None, **kw):
    """A camera under the emitter looking up at it (at its front where it faces down)."""
    light = {"type": "area", "shape": 0, "radiance": LE, "two_sided": two_sided}
    return doc([square(2.0, 1.0, down=down)], [light], {"lamp": lamp or {}}, eye=(0.1, 0, 0.05),
               look_at=(0.1, 2, 0.05), up=(0, 0, 1), **kw)


def test_the_emitter_seen_directly_adds_le_from_the_front_and_nothing_from_the_back():
    np.testing.assert_allclose(centre(img(_look_up())), LE, rtol=1e-14)
    np.testing.assert_array_equal(centre(img(_look_up(down=False))), 0.0)
    np.testing.assert_allclose(centre(img(_look_up(down=False, two_sided=True))), LE, rtol=1e-14)
    # still shaded as a surface by its own material: plus its ambient term
    k_a = 0.3
    got = centre(img(_look_up(lamp={"rho": RHO}, ambient=k_a)))
    np.testing.assert_allclose(got, np.array(LE) + np.array(RHO) / math.pi * k_a, rtol=1e-14)
    # and at depth 0 too
    np.testing.assert_allclose(centre(img(_look_up(), max_depth=0)), LE, rtol=1e-14)


def test_the_emitter_seen_in_a_mirror_adds_rho_r_le_at_depth_1_only():
    mirror = {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "mirror"}
    d = doc([mirror, square(2.0, 1.0)], [{"type": "area", "shape": 1, "radiance": LE}],
            {"mirror": {"rho_r": 0.5}, "lamp": {}}, eye=(0.1, 1, 0.05), look_at=(0.1, 0, 0.05), up=(0, 0, 1))
    np.testing.assert_allclose(centre(img(d)), 0.5 * np.array(LE), rtol=1e-14)
    np.testing.assert_array_equal(centre(img(d, max_depth=0)), 0.0)


# --- the points per sampler --------------------------------------------------------------------

def _points(light, jitter, n_rays=3, seed=0):
    x = jaxrt._math.V3(*(jnp.zeros((n_rays,)) for _ in range(3)))
    s = Sampling(jnp.asarray(1e-4), jitter, jax.random.key(seed), jnp.arange(n_rays, dtype=jnp.int32))
    return _area.points(light, x, s)


def _faces(v0, e1, e2, quad):
    from jaxrt.lights import Faces
    return Faces("quad" if quad else "triangle", np.array([v0], float), np.array([e1], float),
                 np.array([e2], float), np.array([quad]), 0, 1)


def test_points_sit_at_the_cell_centres_or_jittered_inside_their_cells():
    quad = _area.area_light(_faces([0, -1, 0], [0, 0, 2], [2, 0, 0], True), 4)  # facing up, toward x = 0
    for jitter in (False, True):
        p = _points(quad, jitter)
        y = np.stack([np.asarray(c) for c in p.l], -1) * np.asarray(p.tmax)[..., None]  # y - x, x = 0
        assert y.shape == (3, 4, 3) and np.allclose(y[..., 1], -1)
        if not jitter:
            np.testing.assert_allclose(y[0, :, [2, 0]].T, [[0.5, 0.5], [1.5, 0.5], [0.5, 1.5], [1.5, 1.5]])
            assert np.all(np.asarray(p.g) > 0)
            assert np.allclose(y[0], y[1])
        else:
            cell = np.floor(y[..., [2, 0]]).astype(int)  # each point in its own cell
            np.testing.assert_array_equal(cell, np.broadcast_to([[0, 0], [1, 0], [0, 1], [1, 1]], (3, 4, 2)))
            assert not np.allclose(y[0], y[1])  # drawn per shading point
            again = _points(quad, True)
            np.testing.assert_array_equal(np.asarray(again.tmax), np.asarray(p.tmax))  # repeatable
            assert not np.allclose(np.asarray(_points(quad, True, seed=1).tmax), np.asarray(p.tmax))


def test_triangle_cells_are_spread_evenly_by_area():
    tri = _area.area_light(_faces([0, -1, 0], [1, 0, 0], [0, 0, 1], False), 64)
    p = _points(tri, False, n_rays=1)
    y = np.stack([np.asarray(c)[0] for c in p.l], -1) * np.asarray(p.tmax)[0, :, None]
    s, t = y[:, 0], y[:, 2]
    assert np.all(s >= 0) and np.all(t >= 0) and np.all(s + t <= 1)
    # the mapping (1 - sqrt(s)) a + sqrt(s)(1 - t) b + sqrt(s) t c at the cell centres
    i, j = np.arange(64) % 8, np.arange(64) // 8
    u, v = (i + 0.5) / 8, (j + 0.5) / 8
    np.testing.assert_allclose(s, np.sqrt(u) * (1 - v), atol=1e-14)
    np.testing.assert_allclose(t, np.sqrt(u) * v, atol=1e-14)
    # the centroid of the points is the triangle's
    np.testing.assert_allclose([s.mean(), t.mean()], [1 / 3, 1 / 3], atol=2e-3)


def test_jittered_samplers_agree_with_the_grid_statistically():
    d = doc([FLOOR, square(1.0, 1.5)], [{"type": "area", "shape": 1, "radiance": LE, "samples": 16}],
            eye=(0, 0.7, 2.5), width=8, height=6)
    grid = img(d, spp=16, sampler="grid")
    strat = img(d, spp=16, sampler="stratified")
    assert np.all(np.isfinite(strat)) and not np.array_equal(grid, strat)
    np.testing.assert_allclose(strat.mean(), grid.mean(), rtol=0.02)
    np.testing.assert_array_equal(strat, img(d, spp=16, sampler="stratified"))  # the same seed: the same image


# --- loader ------------------------------------------------------------------------------------

@pytest.mark.parametrize("light,field", [
    ({"type": "area", "shape": 0, "radiance": 1}, "lights[0].shape"),  # a plane
    ({"type": "area", "shape": 5, "radiance": 1}, "lights[0].shape"),
    ({"type": "area", "shape": 1, "radiance": 1, "samples": 8}, "lights[0].samples"),
    ({"type": "area", "shape": 1}, "lights[0].radiance"),
    ({"type": "area", "shape": 1, "radiance": 1, "two_sided": 1}, "lights[0].two_sided"),
    ({"type": "area", "shape": 1, "radiance": 1, "power": 3}, "lights[0]"),
])
def test_loader_errors_name_the_field(light, field):
    with pytest.raises(jaxrt.SceneError) as e:
        jaxrt.scene_from_dict(doc([FLOOR, square(2, 1)], [light]))
    assert e.value.field.startswith(field), e.value


def test_radiance_is_a_parameter_path():
    s = jaxrt.scene_from_dict(doc([FLOOR, square(2, 1)], [{"type": "area", "shape": 1, "radiance": LE}]))
    np.testing.assert_array_equal(jaxrt.parameters(s)["lights[0].radiance"], LE)


# --- derivatives -------------------------------------------------------------------------------

def _gradient_scene():
    """A lit floor, a mirror wall and the emitter seen directly and in the mirror; the floor
    meets the plane of a second, two-sided emitter lying on it (grazing points, and points at
    distance 0 from its points)."""
    return jaxrt.scene_from_dict(doc(
        [FLOOR, square(1.5, 1.0),
         {"type": "quad", "corner": [-0.4, 0, -0.4], "edge1": [0.3, 0, 0], "edge2": [0, 0, 0.3], "material": "lamp"},
         {"type": "quad", "corner": [-1, 0, -1], "edge1": [0, 0, 2], "edge2": [0, 2, 0], "material": "mirror"}],
        [{"type": "area", "shape": 1, "radiance": LE, "samples": 4},
         {"type": "area", "shape": 2, "radiance": [0.5, 0.4, 0.3], "samples": 4, "two_sided": True}],
        {"floor": {"rho": RHO}, "lamp": {"rho": 0.2}, "mirror": {"rho_r": 0.7}},
        eye=(2.2, 1.2, 1.6), look_at=(0, 0.4, 0), width=8, height=6, fov=60, render={"max_depth": 1}))


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
def test_radiance_derivatives_match_finite_differences_in_both_modes():
    scene = _gradient_scene()
    w = jnp.asarray(np.random.default_rng(0).normal(size=(6, 8, 3)))

    def f(le0, le1):
        return jnp.sum(w * jaxrt.render(scene, {"lights[0].radiance": le0, "lights[1].radiance": le1}))

    check_grads(f, (jnp.asarray(LE), jnp.asarray([0.5, 0.4, 0.3])), order=1, modes=("fwd", "rev"), eps=1e-4)


@pytest.mark.slow
def test_derivatives_are_finite_where_refracted_hits_near_the_emitter_plane_move():
    """A glass sheet over the floor: the floor points seen through it move with its ``eta``, over
    a two-sided emitter lying on the floor (hits on its plane, next to and at its points)."""
    scene = jaxrt.scene_from_dict(doc(
        [FLOOR, {"type": "quad", "corner": [-0.3, 0, -0.3], "edge1": [0.3, 0, 0], "edge2": [0, 0, 0.3],
                 "material": "lamp"},
         {"type": "quad", "corner": [-1, 0.3, 1], "edge1": [2, 0, 0], "edge2": [0, 0, -2], "material": "glass"}],
        [{"type": "area", "shape": 1, "radiance": LE, "samples": 4, "two_sided": True}],
        {"floor": {"rho": RHO}, "lamp": {"rho": 0.2}, "glass": {"rho_t": 1, "eta": 1.5, "fresnel": "none"}},
        eye=(0.8, 1.0, 0.6), look_at=(-0.15, 0, -0.15), width=6, height=4, fov=50, render={"max_depth": 1}))
    p0 = {"lights[0].radiance": jnp.asarray(LE), "glass.eta": jnp.asarray(1.5), "floor.rho": jnp.asarray(RHO)}
    loss = lambda p: jnp.sum(jaxrt.render(scene, p))
    val, tan = jax.jvp(lambda e: loss({**p0, "glass.eta": e}), (p0["glass.eta"],), (jnp.asarray(1.0),))
    gr = jax.grad(loss)(p0)
    assert np.isfinite(float(val)) and np.isfinite(float(tan)) and float(tan) != 0
    for v in gr.values():
        assert np.all(np.isfinite(np.asarray(v)))
    assert float(gr["glass.eta"]) == pytest.approx(float(tan), rel=1e-9)


@pytest.mark.parametrize("jitter", [False, True])
def test_points_derivatives_in_x_are_finite_on_the_plane_and_at_a_point(jitter):
    light = _area.area_light(_faces([0, 0, 0], [1, 0, 0], [0, 0, 1], True), 4, two_sided=jitter)
    # above, on the plane inside and outside the face, at a centre point, grazing
    xs = np.array([[0.3, 0.5, 0.2], [0.3, 0.0, 0.6], [2.0, 0.0, 0.5], [0.25, 0.0, 0.25], [5.0, 1e-9, 0.5]])

    def f(x):
        s = Sampling(jnp.asarray(1e-4), jitter, jax.random.key(0), jnp.arange(5, dtype=jnp.int32))
        p = _area.points(light, jaxrt._math.V3(x[:, 0], x[:, 1], x[:, 2]), s)
        return jnp.sum(p.g) + jnp.sum(p.l.x + 2 * p.l.y + 3 * p.l.z) + jnp.sum(p.tmax)

    x = jnp.asarray(xs)
    val, tan = jax.jvp(f, (x,), (jnp.ones_like(x),))
    g = jax.grad(f)(x)
    assert np.isfinite(float(val)) and np.isfinite(float(tan)) and np.all(np.isfinite(np.asarray(g)))
    assert np.asarray(_area.points(light, jaxrt._math.V3(x[:, 0], x[:, 1], x[:, 2]), Sampling(
        jnp.asarray(1e-4), False, jax.random.key(0), jnp.arange(5, dtype=jnp.int32))).g)[3, 0] == 0.0


# --- the two passes ----------------------------------------------------------------------------

@pytest.mark.slow
def test_shade_of_a_trace_is_the_render_with_area_lights():
    scene = _gradient_scene()
    kw = dict(spp=4, sampler="stratified")  # jittered points: the record keeps what was drawn
    varied = ["lights[0].radiance", "lights[1].radiance", "floor.rho", "mirror.rho_r"]
    record = jaxrt.trace(scene, varied=varied, **kw)
    p = {"lights[0].radiance": jnp.asarray([1.0, 0.5, 2.0]), "floor.rho": jnp.asarray([0.3, 0.6, 0.2])}
    np.testing.assert_allclose(jaxrt.shade(scene, record, p), jaxrt.render(scene, p, **kw), rtol=0, atol=1e-13)
    w = jnp.asarray(np.random.default_rng(1).normal(size=(6, 8, 3)))
    loss = lambda fn: jax.grad(lambda q: jnp.sum(w * fn(q)))(p)
    gs, gr = loss(lambda q: jaxrt.shade(scene, record, q)), loss(lambda q: jaxrt.render(scene, q, **kw))
    for k in p:
        np.testing.assert_allclose(gs[k], gr[k], rtol=1e-12)


def test_a_scene_without_area_lights_records_no_emitters():
    scene = jaxrt.scene_from_dict(doc([FLOOR], [{"type": "point", "position": [0, 2, 0], "power": 10}]))
    record = jaxrt.trace(scene)
    assert record.blocks[0].frame.emitted is None


# --- fitting -----------------------------------------------------------------------------------

def test_radiance_is_constrained_positive_like_a_power():
    import fitting
    assert fitting.default_constraint("lights[0].radiance").describe() == "> 0"


@pytest.mark.slow
def test_fit_recovers_a_radiance_beside_a_floor_colour():
    """``Le`` and the floor's ``rho`` are pinned apart by the emitter seen directly (``Le``
    alone) and the lit floor (their product)."""
    import fitting
    d = doc([FLOOR, square(1.0, 0.6)], [{"type": "area", "shape": 1, "radiance": LE, "samples": 4}],
            eye=(0, 0.3, 1.5), look_at=(0, 0.5, 0), width=8, height=6, fov=70)
    scene = jaxrt.scene_from_dict(d)
    target = jaxrt.render(scene)
    res = fitting.fit(scene, target, ["lights[0].radiance", "floor.rho"],
                      init={"lights[0].radiance": [1.5, 2.0, 1.0], "floor.rho": [0.5, 0.6, 0.3]})
    assert res.success, res.result
    np.testing.assert_allclose(res.recovered["lights[0].radiance"], LE, rtol=1e-6)
    np.testing.assert_allclose(res.recovered["floor.rho"], RHO, rtol=1e-6)
