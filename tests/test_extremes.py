"""Extremes of size and value (issue 26): a render past what one program can index or past the
memory available stops at once with one line, before anything is allocated; levels end when
no ray is left alive. (Extreme parameter values, p and eta up to 1e30 included, are
``tests/test_stability.py``'s grid.)"""

import dataclasses
import json

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings

import jaxrt
from jaxrt import _render as R
from jaxrt.cli import main
from test_stability import precision

SCENE = {
    "camera": {"eye": [0, 1, 4], "look_at": [0, 0.5, 0], "up": [0, 1, 0], "fov": 40, "width": 8, "height": 6},
    "render": {"spp": 1, "max_depth": 8},
    "background": [0.2, 0.3, 0.5],
    "materials": {"floor": {"rho": 0.5, "rho_r": 0.5}, "mirror": {"rho_r": [0.9, 0.8, 0.7]}},
    "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
               {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "mirror"},
               {"type": "sphere", "center": [0.6, 0.5, 0], "radius": 0.5, "material": "mirror"}],
    "lights": [{"type": "point", "position": [2, 4, 3], "power": 300}],
}


def scene(**change):
    doc = json.loads(json.dumps(SCENE))
    for k, v in change.items():
        doc[k].update(v)
    return jaxrt.scene_from_dict(doc)


@pytest.mark.parametrize("camera,render", [({"width": 200000, "height": 200000}, {}),
                                           ({}, {"spp": 10**9, "sampler": "random"})],
                         ids=["200000x200000", "spp-1e9"])
def test_more_samples_than_one_render_can_index_stop_before_anything_is_allocated(camera, render, tmp_path, capsys):
    big = scene(camera=camera, render=render)
    with pytest.raises(ValueError, match=r"camera samples, more than the 2147483647 one render can index; use fewer"):
        jaxrt.render(big)
    path = tmp_path / "big.json"
    doc = json.loads(json.dumps(SCENE))
    doc["camera"].update(camera)
    doc["render"].update(render)
    path.write_text(json.dumps(doc))
    assert main(["render", str(path), "-o", str(tmp_path / "big.exr")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith(f"jaxrt: error: {path}: ") and "camera samples" in err
    assert not (tmp_path / "big.exr").exists()


def test_a_render_past_the_memory_available_says_so_in_one_line(monkeypatch):
    monkeypatch.setattr(R, "available_memory", lambda: 1 << 30)  # 1 GiB
    wide = scene(camera={"width": 20000, "height": 10000})  # the image alone: 4.5 GiB in float64
    with pytest.raises(ValueError, match=r"needs at least 4\.\d+ GiB \(the image 4\.47 GiB\), more than the 1 GiB "
                                         r"of memory available; use a smaller image"):
        jaxrt.render(wide)
    # the image fits, but a differentiated render holds all its samples at once
    mid = scene(camera={"width": 4000, "height": 3000}, render={"spp": 16})
    assert R.check_size(4000, 3000, R.make_plan(mid), np.float32) is None  # forward: in tiles
    with pytest.raises(ValueError, match="more than the 1 GiB of memory available; use fewer samples per pixel or a "
                                         "smaller image"):
        R.check_size(4000, 3000, R.make_plan(mid, ("floor.rho",)), np.float32, traced=True)
    with pytest.raises(ValueError, match="fewer rows per tile"):
        R.check_size(4000, 3000, R.make_plan(mid), np.float32, tile=3000)
    R.check_size(4000, 3000, R.make_plan(mid), np.float32, tile=10)  # a tile's samples fit


def test_a_max_depth_far_beyond_the_longest_path_renders_the_same_image():
    """The mirrors' paths end within a few bounces (each weight falls to 0 or the ray escapes):
    a forward render stops its levels when no ray is left alive, so max_depth 10**6 renders the
    image of max_depth 8 in the time of a few levels, not a million (which would run for hours)."""
    sc = scene()
    np.testing.assert_array_equal(np.asarray(jaxrt.render(sc, max_depth=10**6)), np.asarray(jaxrt.render(sc)))


# ------------------------------------------------- a property: every allowed value gives finite numbers


def _log_uniform(lo, hi, extra=()):
    """Floats spread over decades from ``lo`` to ``hi``, with the ends and ``extra`` drawn often."""
    return st.one_of(st.sampled_from([lo, hi, *extra]),
                     st.floats(np.log10(lo), np.log10(hi)).map(lambda e: float(10.0 ** e)))


COLOR = st.one_of(st.sampled_from([0.0, 1.0]), st.floats(0.0, 1.0))
# what the format allows, at its extremes: eta from 1 + 1e-12 to 1e30, Phong exponents from 0 to
# 1e30, light powers and irradiances from 1e-30 to LIGHT_MAX[dtype]
VALUES = {
    "eta": _log_uniform(1.0 + 1e-12, 1e30, (1.0, 1.5, 1.0 + 1e-6, 1e15)),
    "p": st.one_of(st.just(0.0), _log_uniform(1e-30, 1e30, (1.0, 40.0, 1e4))),
    "ambient": st.one_of(st.just(0.0), _log_uniform(1e-30, 1e3)),
}
# The image and its derivatives are linear in the light powers, and a reverse-mode pass multiplies
# the lights' scale by each local derivative on a path before the path's small factors: leaving a
# sphere of eta 5.6e4 multiplies a direction's cotangent by the index ratio and by its square (3e9)
# before the entry's 1/eta^2 brings it back. float32 ends at 3.4e38, so a 1e30 light overflows
# there (a float32 gradient of glass.eta was NaN at an irradiance of 1e30 and finite at 1e26, with
# eta 56234). float32 renders are checked to 1e20 (18 decades for the derivative factors) and
# float64 ones to 1e30; README "Precision" says the same.
LIGHT_MAX = {"float32": 1e20, "float64": 1e30}


def _kind(path):
    name = path.rsplit(".", 1)[-1]
    if name in ("eta", "p"):
        return name
    if name in ("power", "irradiance"):
        return "power"
    if name in ("ambient", "background"):
        return "ambient"
    return "color"


@st.composite
def parameter_sets(draw, paths_and_shapes, dtype):
    out = {}
    power = _log_uniform(1e-30, LIGHT_MAX[dtype], (1.0, 300.0))
    for path, shape in paths_and_shapes:
        kind = _kind(path)
        strategy = COLOR if kind == "color" else power if kind == "power" else VALUES[kind]
        out[path] = np.asarray(draw(st.lists(strategy, min_size=3, max_size=3)) if shape == (3,) else draw(strategy))
    return out


# The scene hypothesis draws: every kind of surface (a plane, two spheres, a quad and a
# triangle), both kinds of light, a glass sphere, mirrors; every value in it is drawn: the
# materials' and lights' parameters, and the geometry itself (positions, sizes, the camera),
# scaled as a whole by 1e-6 to 1e6.
WHOLE = {
    "camera": {"eye": [0, 1, 4], "look_at": [0, 0.5, 0], "up": [0, 1, 0], "fov": 40, "width": 8, "height": 6},
    "render": {"spp": 1, "max_depth": 2},
    "materials": {"floor": {"rho": 0.5, "rho_r": 0.2}, "plastic": {"rho": 0.5, "rho_s": 0.5, "p": 40},
                  "glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5}, "tile": {"rho": 0.3, "rho_r": 0.5, "rho_t": 0.5}},
    "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
               {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "plastic"},
               {"type": "sphere", "center": [0.6, 0.5, 0], "radius": 0.5, "material": "glass"},
               {"type": "quad", "corner": [-1, 0.2, -1], "edge1": [2, 0, 0], "edge2": [0, 1, 0], "material": "tile"},
               {"type": "triangle", "vertices": [[0, 0.1, 1], [1, 0.1, 1], [0, 1, 1]], "material": "glass"}],
    "lights": [{"type": "point", "position": [2, 4, 3], "power": 300},
               {"type": "directional", "direction": [-1, 2, 1], "irradiance": 1}],
}

_PROGRAMS = {}


def _program(dtype):
    """:data:`WHOLE` with every parameter traced and its geometry, camera, lights and ray offset
    arguments too: its image, the gradient of a weighted sum of it (reverse mode) and its
    derivative along a tangent (forward mode), in one compiled program per precision, for any
    scene of that structure."""
    if dtype not in _PROGRAMS:
        base = jaxrt.scene_from_dict(WHOLE)
        keys = sorted(jaxrt.parameters(base))
        w = np.random.default_rng(0).uniform(0.5, 1.5, (6, 8, 3))

        def f(g, p):
            sc = dataclasses.replace(base, camera=g[0], geometry=g[1], lights=g[2], epsilon=g[3], far=g[4])
            image = jaxrt.render(sc, p)
            return jnp.sum(jnp.asarray(w, image.dtype) * image), image

        @jax.jit
        def program(g, p):
            (_, image), grad = jax.value_and_grad(f, argnums=1, has_aux=True)(g, p)
            t = {k: jnp.ones_like(v) for k, v in p.items()}
            _, (_, d_image) = jax.jvp(lambda p: f(g, p), (p,), (t,))
            return image, grad, d_image

        shapes = [(k, np.shape(jaxrt.parameters(base)[k])) for k in keys]
        _PROGRAMS[dtype] = program, shapes
    return _PROGRAMS[dtype]


def _geometry(sc):
    """The traced arguments of :func:`_program` from a scene of :data:`WHOLE`'s structure."""
    return (sc.camera, sc.geometry, sc.lights, sc.epsilon, sc.far)


SCALE = _log_uniform(1e-6, 1e6, (1.0,))
COORD = st.floats(-2.0, 2.0)


@st.composite
def whole_scenes(draw):
    """A document of :data:`WHOLE`'s structure: the camera, every shape and light placed anew,
    sizes over three decades, fields of view from 1 to 179 degrees, all of it scaled by 1e-6 to
    1e6 (point lights' powers by the scale squared: the same image)."""
    s = draw(SCALE)
    v3 = lambda lo=-2.0, hi=2.0: [draw(st.floats(lo, hi)) for _ in range(3)]
    doc = json.loads(json.dumps(WHOLE))
    cam = doc["camera"]
    cam["eye"] = [draw(COORD), draw(st.floats(0.2, 3.0)), draw(st.floats(2.0, 6.0))]
    cam["look_at"] = v3(-1.0, 1.0)
    cam["fov"] = draw(st.one_of(st.sampled_from([1.0, 40.0, 179.0]), st.floats(1.0, 179.0)))
    plane, ball, glass, quad, tri = doc["shapes"]
    plane["point"] = [0.0, draw(st.floats(-1.0, 0.5)), 0.0]
    plane["normal"] = [draw(st.floats(-1.0, 1.0)), 1.0, draw(st.floats(-1.0, 1.0))]
    for sphere in (ball, glass):
        sphere["center"] = v3()
        sphere["radius"] = draw(_log_uniform(1e-3, 2.0))
    quad["corner"] = v3()
    quad["edge1"] = [draw(st.floats(0.01, 2.0)), 0.0, draw(st.floats(-1.0, 1.0))]
    quad["edge2"] = [0.0, draw(st.floats(0.01, 2.0)), draw(st.floats(-1.0, 1.0))]
    a = v3()
    tri["vertices"] = [a, [a[0] + draw(st.floats(0.01, 2.0)), a[1], a[2]], [a[0], a[1] + draw(st.floats(0.01, 2.0)), a[2]]]
    doc["lights"][0]["position"] = [draw(COORD), draw(st.floats(0.5, 4.0)), draw(COORD)]
    doc["lights"][1]["direction"] = [draw(COORD), draw(st.floats(0.1, 2.0)), draw(COORD)]
    scaled = lambda v: [s * x for x in v]
    cam["eye"], cam["look_at"] = scaled(cam["eye"]), scaled(cam["look_at"])
    plane["point"] = scaled(plane["point"])
    for sphere in (ball, glass):
        sphere["center"], sphere["radius"] = scaled(sphere["center"]), s * sphere["radius"]
    quad["corner"], quad["edge1"], quad["edge2"] = scaled(quad["corner"]), scaled(quad["edge1"]), scaled(quad["edge2"])
    tri["vertices"] = [scaled(v) for v in tri["vertices"]]
    doc["lights"][0]["position"] = scaled(doc["lights"][0]["position"])
    return doc, s


def _glass_under_the_brightest_light(shapes, light):
    """A case hypothesis found on another CPU, kept: only the glass sphere (eta 56234, blue
    transmission) over a blue floor lit by the brightest directional light; with a 1e30 light,
    float32's gradient of glass.eta was NaN (the reason for ``LIGHT_MAX``)."""
    values = {k: np.zeros(s) for k, s in shapes}
    values.update({k: np.ones(()) for k, s in shapes if k.endswith(".eta")})
    values.update({"glass.eta": np.asarray(56234.13251903), "glass.rho_t": np.asarray([0.0, 0.0, 1.0]),
                   "floor.rho": np.asarray([0.0, 0.0, 1.0]), "lights[0].power": np.full(3, 1e-30),
                   "lights[1].irradiance": np.asarray([1e-30, 1e-30, light])})
    return (json.loads(json.dumps(WHOLE)), 1.0), values


# float32 (the default, where overflow comes first) in the main set; float64 in the slow set
@pytest.mark.parametrize("dtype", [pytest.param("float64", marks=pytest.mark.slow), "float32"])
def test_every_allowed_value_renders_and_differentiates_to_finite_numbers(dtype):
    """Hypothesis draws whole scenes (:func:`whole_scenes`: the camera, every surface and light
    placed and sized anew, the scene scaled by 1e-6 to 1e6) and every parameter in them (colours
    in [0, 1] with their ends; eta, p, light powers and the ambient term over all their decades,
    their ends included), and renders and differentiates each in both modes: no traceback, no
    non-finite value, and each case within a time budget (hypothesis's ``deadline``: the
    program is compiled first). A drawn document the format does not allow is a
    :class:`jaxrt.SceneError` (one line), never a traceback; its case is not rendered."""
    with precision(dtype) as dt:
        program, shapes = _program(dtype)
        base = jaxrt.scene_from_dict(WHOLE)
        jax.block_until_ready(program(_geometry(base), {k: jnp.zeros(s, dt) + 0.5 for k, s in shapes}))  # compile first
        rejected = []

        @settings(max_examples=30, deadline=10_000, derandomize=True,
                  suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
        @given(whole_scenes(), parameter_sets(shapes, dtype))
        @example(*_glass_under_the_brightest_light(shapes, LIGHT_MAX[dtype]))
        def check(drawn, values):
            doc, s = drawn
            try:
                sc = jaxrt.scene_from_dict(doc)
            except jaxrt.SceneError as e:
                assert "\n" not in str(e)
                rejected.append(str(e))
                return
            values = dict(values)
            values["lights[0].power"] = np.asarray(values["lights[0].power"]) * s * s
            image, g, d_image = program(_geometry(sc), {k: jnp.asarray(v, dt) for k, v in values.items()})
            case = (doc, values)
            assert np.all(np.isfinite(np.asarray(image))), ("image", case)
            assert np.all(np.isfinite(np.asarray(d_image))), ("forward-mode derivative", case)
            bad = [k for k, v in g.items() if not np.all(np.isfinite(np.asarray(v)))]
            assert not bad, ("gradient", bad, case)

        check()
        assert len(rejected) <= 3, rejected  # the draws are meant to be valid scenes


def test_float32_derivative_along_a_ray_grazing_the_floor_far_away():
    """Found by the whole-scene property in a longer run (300 examples): a quad of ``eta`` 1e20
    bends the camera's rays onto its normal, parallel to the floor to 1e-18; the floor, met about
    1e17 away at a cosine of 1e-18, refracts them (``floor.eta`` 1 with a tangent), and the
    tangents of the next level overflow float32 (1e18 x 1e17), to NaN where a zero weight
    multiplies them. float64 is finite. The scene's far limit (``jaxrt._scene.FAR``: 1e8 times
    its size) ends those rays before the floor: finite in both modes."""
    with precision("float32") as dt:
        program, shapes = _program("float32")
        doc = json.loads(json.dumps(WHOLE))
        doc["camera"].update(eye=[0.0, 1.0, 2.0], look_at=[0, 0, 0], fov=40.0)
        plane, ball, glass, quad, tri = doc["shapes"]
        ball.update(center=[0, 0, 0], radius=1e-3)
        glass.update(center=[0, 0, 0], radius=1e-3)
        quad.update(corner=[0, 0, 0], edge1=[1, 0, 0], edge2=[0, 1, 0])
        tri["vertices"] = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
        doc["lights"][0]["position"] = [0, 1, 0]
        doc["lights"][1]["direction"] = [0, 1, 0]
        values = {k: np.zeros(s) for k, s in shapes}
        values.update({k: np.ones(()) for k, s in shapes if k.endswith(".eta")})
        values.update({"tile.eta": np.asarray(1e20), "lights[0].power": np.full(3, 1e-30),
                       "lights[1].irradiance": np.full(3, 1e-30)})
        image, g, d_image = program(_geometry(jaxrt.scene_from_dict(doc)),
                                    {k: jnp.asarray(v, dt) for k, v in values.items()})
        assert np.all(np.isfinite(np.asarray(image)))
        assert np.all(np.isfinite(np.asarray(d_image)))
        assert all(np.all(np.isfinite(np.asarray(v))) for v in g.values())


def _whole_with(camera, shapes, lights, values, dtype):
    """:data:`WHOLE` with its camera, shapes (in order) and lights updated, every colour 0, every
    eta 1, and then ``values``: its image, gradient and forward-mode derivative (:func:`_program`)."""
    program, shapes_of = _program(dtype)
    doc = json.loads(json.dumps(WHOLE))
    doc["camera"].update(camera)
    for shape, fields in zip(doc["shapes"], shapes):
        shape.update(fields)
    for light, fields in zip(doc["lights"], lights):
        light.update(fields)
    vals = {k: np.zeros(s) for k, s in shapes_of}
    vals.update({k: np.ones(()) for k, s in shapes_of if k.endswith(".eta")})
    vals.update({k: np.asarray(v) for k, v in values.items()})
    dt = np.dtype(dtype)
    return program(_geometry(jaxrt.scene_from_dict(doc)), {k: jnp.asarray(v, dt) for k, v in vals.items()})


def test_float32_forward_derivative_with_a_huge_eta_beside_an_index_of_1():
    """Found by the whole-scene property (500 examples, seed 2): a glass of eta 1e30 and a floor
    of eta 1 + 1e-12 (1 in float32), every colour 0: the derivative along ``floor.eta`` was NaN.
    Fresnel's quotients took the indices themselves, and their derivatives divide by the squared
    denominators (~ eta^2 = 1e60, past float32's 3.4e38); past ``QUOTIENT_LIMIT`` they are now
    taken in the clamped ratio (``jaxrt._optics._quotients``)."""
    with precision("float32"):
        image, g, d_image = _whole_with(
            {"eye": [0.0, 9020.0, 15000.0], "look_at": [-1910.0, -1320.0, 328.0]},
            [{"point": [0.0, -386.0, 0.0], "normal": [0.119, 1.0, 0.238]},
             {"center": [0.0, 6630.0, 0.0], "radius": 10.9},
             {"center": [3960.0, -5950.0, -0.0337], "radius": 6730.0},
             {"corner": [6730.0, 5410.0, -6260.0], "edge1": [2820.0, 0.0, 2480.0], "edge2": [0.0, 3350.0, -951.0]},
             {"vertices": [[4150.0, 0.0, -4950.0], [6950.0, 0.0, -4950.0], [4150.0, 6730.0, -4950.0]]}],
            [{"position": [-3650.0, 8530.0, 3190.0]}, {"direction": [0.684, 0.147, -0.39]}],
            {"glass.eta": 1e30, "floor.eta": 1.000000000001}, "float32")
        assert np.all(np.isfinite(np.asarray(image))) and np.all(np.isfinite(np.asarray(d_image)))
        assert all(np.all(np.isfinite(np.asarray(v))) for v in g.values())


def test_float32_gradient_of_an_eta_of_1e30():
    """Found by the whole-scene property (500 examples, seed 3): a plastic sphere (which also
    refracts, ``rho_t`` in the structure) of eta 1e30, every colour 0: the float32 gradient of
    ``plastic.eta`` was NaN (float64 was finite, and so was the forward-mode derivative). A
    ray has a refracted direction it never follows (its weight is 0), of length 2e-16 here;
    ``rsqrt``'s derivative in its normalization, ``|v|^-3``, overflowed float32, and the zero
    cotangent times inf was NaN. :func:`jaxrt._math.normalize` now scales the vector by a power
    of two first (the same value and derivative, bit for bit; found with a ``custom_vjp`` probe
    printing the cotangents around it)."""
    with precision("float32"):
        image, g, d_image = _whole_with(
            {"eye": [0.25, 2.52, 4.0], "look_at": [0.25, 0.0, -1.0], "fov": 179.0},
            [{"point": [0.0, 0.228, 0.0], "normal": [0.882, 1.0, 0.694]},
             {"center": [2.22e-16, 0.0, 3.67e-16], "radius": 2.0},
             {"center": [0.0, -2.0, 1.23], "radius": 1.0},
             {"corner": [-1.4, 0.055, 1.64], "edge1": [0.496, 0.0, -3.14e-05], "edge2": [0.0, 1.51, 0.0]},
             {"vertices": [[0.0, 0.0, 1.12], [0.346, 0.0, 1.12], [0.0, 1.82, 1.12]]}],
            [{"position": [-0.876, 3.75, 0.0]}, {"direction": [0.17, 1.68, 0.0]}],
            {"plastic.eta": 1e30}, "float32")
        assert np.all(np.isfinite(np.asarray(image))) and np.all(np.isfinite(np.asarray(d_image)))
        assert all(np.all(np.isfinite(np.asarray(v))) for v in g.values())
