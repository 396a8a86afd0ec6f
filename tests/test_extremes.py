"""Extremes of size and value (issue 26): a render past what one program can index or past the
memory available stops at once with one line, before anything is allocated; levels end when
no ray is left alive. (Extreme parameter values, p and eta up to 1e30 included, are
``tests/test_stability.py``'s grid.)"""

import json
import os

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


_PROGRAMS = {}


def _program(dtype):
    """The bundled scene, small, with every parameter traced: its image, the gradient of a
    weighted sum of it (reverse mode) and its derivative along a tangent (forward mode), in one
    compiled program per precision, for any values."""
    if dtype not in _PROGRAMS:
        with open(os.path.join(os.path.dirname(jaxrt.__file__), "scenes", "default.json")) as f:
            doc = json.load(f)
        doc["camera"].update(width=8, height=6)
        doc["render"].update(spp=1, max_depth=2)
        sc = jaxrt.scene_from_dict(doc)
        keys = sorted(jaxrt.parameters(sc))
        w = np.random.default_rng(0).uniform(0.5, 1.5, (6, 8, 3))

        def f(p):
            image = jaxrt.render(sc, p)
            return jnp.sum(jnp.asarray(w, image.dtype) * image), image

        @jax.jit
        def program(p):
            (_, image), g = jax.value_and_grad(f, has_aux=True)(p)
            t = {k: jnp.ones_like(v) for k, v in p.items()}
            _, (_, d_image) = jax.jvp(f, (p,), (t,))
            return image, g, d_image

        shapes = [(k, np.shape(jaxrt.parameters(sc)[k])) for k in keys]
        _PROGRAMS[dtype] = program, shapes
    return _PROGRAMS[dtype]


def _glass_under_the_brightest_light(shapes, light):
    """A case hypothesis found on another CPU, kept: only the glass sphere (eta 56234, blue
    transmission) over a blue floor lit by the brightest directional light; with a 1e30 light,
    float32's gradient of glass.eta was NaN (the reason for ``LIGHT_MAX``)."""
    values = {k: np.zeros(s) for k, s in shapes}
    values.update({k: np.ones(()) for k, s in shapes if k.endswith(".eta")})
    values.update({"glass.eta": np.asarray(56234.13251903), "glass.rho_t": np.asarray([0.0, 0.0, 1.0]),
                   "floor.rho": np.asarray([0.0, 0.0, 1.0]), "lights[0].power": np.full(3, 1e-30),
                   "lights[1].irradiance": np.asarray([1e-30, 1e-30, light])})
    return values


# float32 (the default, where overflow comes first) in the main set; float64 in the slow set
@pytest.mark.parametrize("dtype", [pytest.param("float64", marks=pytest.mark.slow), "float32"])
def test_every_allowed_value_renders_and_differentiates_to_finite_numbers(dtype):
    """Hypothesis draws every parameter of the bundled scene (colours in [0, 1] with their ends;
    eta, p, light powers and the ambient term over all their decades, their ends included) and
    renders and differentiates the scene in both modes: no traceback, no non-finite value, and
    each case within a time budget (hypothesis's ``deadline``: the program is compiled first)."""
    with precision(dtype) as dt:
        program, shapes = _program(dtype)
        jax.block_until_ready(program({k: jnp.zeros(s, dt) + 0.5 for k, s in shapes}))  # compile first

        @settings(max_examples=30, deadline=10_000, derandomize=True,
                  suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
        @given(parameter_sets(shapes, dtype))
        @example(_glass_under_the_brightest_light(shapes, LIGHT_MAX[dtype]))
        def check(values):
            image, g, d_image = program({k: jnp.asarray(v, dt) for k, v in values.items()})
            assert np.all(np.isfinite(np.asarray(image))), ("image", values)
            assert np.all(np.isfinite(np.asarray(d_image))), ("forward-mode derivative", values)
            bad = [k for k, v in g.items() if not np.all(np.isfinite(np.asarray(v)))]
            assert not bad, ("gradient", bad, values)

        check()
