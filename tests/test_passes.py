"""Trace once, shade many (``jaxrt.trace``, ``jaxrt.shade``): the shading of a record equals the
one-pass render in values and in both AD modes, for every shape kind, search route, branching
mode, texture, highlight model and light type (area lights: tests/test_area_lights.py); it is NaN-free at the parameters' edges; it refuses what it cannot
shade (a parameter that moves rays, a term it did not trace) and keeps what a varied parameter
needs (a mirror ray of weight 0)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrt
from jaxrt import _passes

# every shape kind, both light kinds, a texture, a glass sphere (refraction, Fresnel), a mirror
# floor, a Phong triangle and a smooth mesh
DOC = {
    "camera": {"eye": [0, 1.2, 4], "look_at": [0, 0.4, 0], "up": [0, 1, 0], "fov": 45, "width": 16, "height": 12},
    "render": {"spp": 4, "sampler": "grid", "max_depth": 2},
    "ambient": 0.1,
    "background": [0.05, 0.1, 0.2],
    "materials": {
        "floor": {"rho": [0.6, 0.6, 0.5], "rho_r": 0.2},
        "glass": {"rho_r": 1, "rho_t": [1, 0.9, 0.8], "eta": 1.5},
        "wall": {"rho": {"texture": {"width": 4, "height": 3, "value": [0.3, 0.5, 0.7]}}},
        "shiny": {"rho": [0.2, 0.3, 0.6], "rho_s": 0.5, "p": 30, "rho_r": 0.1, "eta": 1.4},
        "matte": {"rho": [0.7, 0.3, 0.2], "rho_s": 0.2, "p": 8, "highlight": "blinn"},
    },
    "shapes": [
        {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
        {"type": "sphere", "center": [0.5, 0.5, 0], "radius": 0.5, "material": "glass"},
        {"type": "quad", "corner": [-2, 0, -1.5], "edge1": [4, 0, 0], "edge2": [0, 2, 0], "material": "wall"},
        {"type": "triangle", "vertices": [[-1.5, 0.01, 0.5], [-0.4, 0.01, 0.8], [-0.9, 1.0, 0.2]], "material": "shiny"},
        {"type": "mesh", "vertices": [[-0.4, 0.0, -0.6], [0.2, 0.0, -0.8], [-0.1, 0.7, -0.5], [-0.1, 0.1, -0.2]],
         "faces": [[0, 1, 2], [0, 2, 3], [1, 3, 2], [0, 3, 1]], "material": "matte", "smooth": True},
    ],
    "lights": [
        {"type": "point", "position": [1.5, 3, 2], "power": [120, 110, 100]},
        {"type": "directional", "direction": [-1, 2, 1], "irradiance": [0.4, 0.35, 0.3]},
    ],
}

# what shading varies: every kind of parameter that moves no ray (a Fresnel-only eta included)
SHADING = ("floor.rho", "floor.rho_r", "glass.rho_r", "glass.rho_t", "wall.rho", "shiny.rho_s", "shiny.p",
           "shiny.eta", "matte.rho", "lights[0].power", "lights[1].irradiance", "ambient", "background")
MODES = [("wavefront", "brute")]  # the fast set's
# the slow set's (values and derivatives in float64): with the fast set's, every branching mode
# and every search route
DERIVATIVE_MODES = [("tree", "bvh"), ("sample", "embree")]


def _doc(small=False):
    """The test scene's document; ``small``: without the mesh, at max_depth 1: for the fast set's
    derivative checks (the slow set's take the whole scene)."""
    if not small:
        return DOC
    return {**DOC, "shapes": DOC["shapes"][:4], "render": {**DOC["render"], "max_depth": 1},
            "materials": {k: v for k, v in DOC["materials"].items() if k != "matte"}}


def _scene(small=False):
    return jaxrt.scene_from_dict(_doc(small), base_dir=".")


def _paths(scene):
    """The shading parameters this scene has."""
    return tuple(p for p in SHADING if p in scene.params)


def _moved(scene, scale=0.7):
    """The shading parameters moved off the scene's values (a different point than the trace's)."""
    out = {}
    for path in _paths(scene):
        v = np.asarray(scene.params[path], np.float64)
        out[path] = jnp.asarray(v * scale + (0.05 if path.endswith(("rho", "rho_s")) else 0.0))
    return out


def _close(a, b, tol):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = max(1.0, float(np.max(np.abs(b))))
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
    np.testing.assert_allclose(a, b, rtol=0, atol=tol * scale)


def _check_values(branching, accel):
    with jax.enable_x64(False):
        scene = _scene()
        kw = dict(branching=branching, accel=accel)
        record = jaxrt.trace(scene, varied=_paths(scene), **kw)
        _close(jaxrt.shade(scene, record), jaxrt.render(scene, **kw), 1e-6)
        p = _moved(scene)
        _close(jaxrt.shade(scene, record, p), jaxrt.render(scene, p, **kw), 1e-6)


@pytest.mark.parametrize("branching,accel", MODES)
def test_shade_of_a_trace_is_the_render_float32(branching, accel):
    _check_values(branching, accel)


def _flat(scene):
    """The shading parameters as one vector and the map back (the same program for every entry)."""
    base = _moved(scene)
    paths = _paths(scene)
    sizes = [int(np.size(base[p])) for p in paths]
    x0 = jnp.concatenate([jnp.ravel(base[p]) for p in paths])

    def unflat(x):
        out, off = {}, 0
        for p, n in zip(paths, sizes):
            out[p] = x[off:off + n].reshape(np.shape(base[p]))
            off += n
        return out

    return x0, unflat


def _check_derivatives(branching, accel, reverse_render=False, small=False):
    scene = _scene(small)
    kw = dict(branching=branching, accel=accel)
    x0, unflat = _flat(scene)
    record = jaxrt.trace(scene, varied=_paths(scene), **kw)
    shade = jax.jit(lambda x: jaxrt.shade(scene, record, unflat(x)))
    render = jax.jit(lambda x: jaxrt.render(scene, unflat(x), **kw))
    rng = np.random.default_rng(0)
    t = jnp.asarray(rng.normal(size=x0.shape))
    s_val, s_tan = jax.jvp(shade, (x0,), (t,))
    r_val, r_tan = jax.jvp(render, (x0,), (t,))
    _close(s_val, r_val, 1e-12)
    _close(s_tan, r_tan, 1e-12)
    ct = jnp.asarray(rng.normal(size=s_val.shape))
    (s_ct,) = jax.vjp(shade, x0)[1](ct)
    # reverse mode: the adjoint of the (checked) forward mode, <ct, J t> = <J^T ct, t>, along
    # several directions; the render's own reverse mode (a heavy compile) in the slow set
    ts = jnp.asarray(rng.normal(size=(4,) + x0.shape))
    jt = jax.vmap(lambda u: jax.jvp(shade, (x0,), (u,))[1])(ts)
    _close(jnp.tensordot(jt, ct, axes=ct.ndim), ts @ s_ct, 1e-12)
    if reverse_render:
        (r_ct,) = jax.vjp(render, x0)[1](ct)
        _close(s_ct, r_ct, 1e-12)
    return shade, x0, t


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
def test_derivatives_of_shade_are_the_render_s_float64():
    shade, x0, t = _check_derivatives("wavefront", "brute", small=True)
    # and against central finite differences, along the same direction
    h = 1e-6
    fd = (shade(x0 + h * t) - shade(x0 - h * t)) / (2 * h)
    _close(jax.jvp(shade, (x0,), (t,))[1], fd, 1e-7)


@pytest.mark.slow
@pytest.mark.parametrize("branching,accel", DERIVATIVE_MODES)
def test_derivatives_of_shade_are_the_render_s_in_the_other_modes(branching, accel):
    # the render's own reverse mode compiled for "sample" only, for the slow set's time (the
    # exact tree's levels are unrolled, doubling); shade's reverse mode is checked in every mode,
    # as the adjoint of its forward mode, which equals the render's
    _check_derivatives(branching, accel, reverse_render=branching == "sample")


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
def test_a_varied_term_of_weight_zero_is_traced_and_can_grow():
    small = _doc(small=True)
    doc = {**small, "materials": {**small["materials"], "floor": {"rho": [0.6, 0.6, 0.5]}}}  # no mirror
    scene = jaxrt.scene_from_dict(doc, base_dir=".")
    record = jaxrt.trace(scene, varied=["floor.rho_r"])
    p = {"floor.rho_r": jnp.asarray([0.3, 0.2, 0.1])}
    _close(jaxrt.shade(scene, record, p), jaxrt.render(scene, p), 1e-12)
    with pytest.raises(ValueError, match=r"floor\.rho_r: its term was not traced"):
        jaxrt.shade(scene, jaxrt.trace(scene), p)


def test_a_parameter_that_bends_rays_is_refused():
    scene = _scene(small=True)
    record = jaxrt.trace(scene)
    with pytest.raises(ValueError, match=r"glass\.eta bends rays"):
        jaxrt.shade(scene, record, {"glass.eta": 1.4})
    # (a Fresnel-only eta moves no ray: ``shiny.eta`` is among the shaded parameters above)
    assert _passes.ray_paths(scene, record.plan) == ("glass.eta",)
    assert jaxrt.ray_parameters(scene) == ("glass.eta",) and jaxrt.ray_parameters(scene, max_depth=0) == ()


@pytest.mark.parametrize("edge", [0.0, 1.0])
def test_shade_is_nan_free_at_the_edges_of_the_parameters(edge):
    scene = _scene(small=True)
    record = jaxrt.trace(scene, varied=_paths(scene))
    x0, unflat = _flat(scene)
    rhos = [p for p in _paths(scene) if p.split(".")[-1].startswith("rho")]

    def at_edge(x):
        p = unflat(x)
        p.update({k: jnp.full_like(p[k], edge) for k in rhos})
        p["shiny.p"] = jnp.asarray(1e4)  # a huge exponent
        return jnp.sum(jaxrt.shade(scene, record, p) ** 2)

    g = jax.grad(at_edge)(x0)
    f = jax.jvp(at_edge, (x0,), (jnp.ones_like(x0),))
    assert np.all(np.isfinite(np.asarray(g))) and np.all(np.isfinite(np.asarray(f)))


def test_the_record_s_size_is_stated_and_checked_before_allocating(monkeypatch):
    # the small scene: its trace is the program test_a_parameter_that_bends_rays_is_refused compiled
    scene = _scene(small=True)
    record = jaxrt.trace(scene)
    per = record.bytes_per_sample
    assert 0 < per < 4096 and record.nbytes == per * 16 * 12 * 4
    monkeypatch.setattr(_passes, "available_memory", lambda: 1 << 20)
    big = jaxrt.scene_from_dict({**DOC, "camera": {**DOC["camera"], "width": 1024, "height": 1024}}, base_dir=".")
    with pytest.raises(ValueError, match="bytes per camera sample"):
        jaxrt.trace(big, max_depth=3)


@pytest.mark.slow
def test_a_record_traced_in_tiles_shades_as_the_render_in_those_tiles():
    scene = _scene()
    record = jaxrt.trace(scene, varied=_paths(scene), tile=5)  # 12 rows: tiles of 5, 5 and 2 (padded)
    assert record.rows == 5 and jax.tree.leaves(record.blocks)[0].shape[0] == 3
    p = _moved(scene)
    _close(jaxrt.shade(scene, record, p), jaxrt.render(scene, p, tile=5), 1e-12)
