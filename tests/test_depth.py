"""Paths that end: rays trapped for ever by total internal reflection inside a sealed sphere
(``Plan.traps``), and renders at a depth far beyond the scene's longest path."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

import jaxrt
from jaxrt import _render as R
from jaxrt.geometry import Geometry, Patches, Planes, Spheres, sealed



def _spheres(*cr):
    return Spheres(np.array([c for c, _ in cr], float), np.array([r for _, r in cr], float), np.zeros(len(cr), np.int32))


def _plane(point, normal):
    return Planes(np.array([point], float), np.array([normal], float), np.zeros(1, np.int32))


def _triangle(v0, e1, e2, quad=False):
    z = np.zeros((1, 3, 3))
    return Patches(np.array([v0], float), np.array([e1], float), np.array([e2], float), z, np.array([quad]),
                   np.zeros(1, np.int32))


@pytest.mark.parametrize("others, expected", [
    ({}, True),
    ({"planes": _plane([0, 0, 0], [0, 1, 0])}, True),  # resting on a floor: touches, does not enter
    ({"planes": _plane([0, 0.1, 0], [0, 1, 0])}, False),  # the floor cuts it
    ({"planes": _plane([0.6, 0.5, 0], [1, 0, 0])}, False),  # a wall through its centre
    ({"patches": _triangle([2, 0, 0], [1, 0, 0], [0, 1, 0])}, True),  # far away
    ({"patches": _triangle([0.8, 0.4, -0.1], [0.1, 0, 0], [0, 0.1, 0])}, False),  # a triangle inside
    ({"patches": _triangle([-1, 0, -1], [0, 0, 2], [2, 0, 0], quad=True)}, True),  # a quad floor it rests on
])
def test_a_sphere_is_sealed_unless_another_surface_enters_it(others, expected):
    geom = Geometry(_spheres(([0.6, 0.5, 0], 0.5)), others.get("planes"), others.get("patches"))
    assert sealed(geom, 1e-4) == (expected,)


def test_spheres_seal_each_other_unless_a_surface_enters():
    far = _spheres(([0, 0, 0], 1.0), ([3, 0, 0], 1.0))
    inner = _spheres(([0, 0, 0], 1.0), ([0.2, 0, 0], 0.3))  # the small one inside the big one
    crossing = _spheres(([0, 0, 0], 1.0), ([1.5, 0, 0], 1.0))
    shell = _spheres(([0, 0, 0], 1.0), ([0, 0, 0], 3.0))  # the big one around the small one
    assert sealed(Geometry(far, None, None), 1e-4) == (True, True)
    assert sealed(Geometry(inner, None, None), 1e-4) == (False, True)
    assert sealed(Geometry(crossing, None, None), 1e-4) == (False, False)
    assert sealed(Geometry(shell, None, None), 1e-4) == (True, False)


INSIDE = {
    "_": "the eye inside a glass ball, off its centre: the rays that meet the ball at more than the "
         "critical angle are trapped at once (a sphere's chords keep their angle)",
    "camera": {"eye": [0.8, 0, 0], "look_at": [0.8, 0, -1], "up": [0, 1, 0], "fov": 60, "width": 24, "height": 18},
    "render": {"spp": 1, "max_depth": 3},
    "background": [0.1, 0.2, 0.3], "ambient": 0.1,
    "materials": {"glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5}, "floor": {"rho": [0.6, 0.5, 0.4], "rho_r": 0.3}},
    "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "glass"},
               {"type": "plane", "point": [0, -2, 0], "normal": [0, 1, 0], "material": "floor"}],
    "lights": [{"type": "point", "position": [0, 4, 0], "power": 200}],
}


def _bundled():
    scene = jaxrt.load_scene(jaxrt.__path__[0] + "/scenes/default.json")
    return scene


def test_only_a_dark_refracting_sphere_in_a_sealed_place_ends_trapped_rays():
    scene = _bundled()
    assert R.make_plan(scene, max_depth=8).traps == (False, True)  # plastic: not refracting; glass: yes
    assert R.make_plan(scene, ("glass.rho",), max_depth=8).traps == ()  # a varied local term stays
    assert R.make_plan(scene, max_depth=0).traps == ()  # no refraction planned


def _without_traps(monkeypatch):
    make = R.make_plan
    monkeypatch.setattr(R, "make_plan", lambda *a, **k: dataclasses.replace(make(*a, **k), traps=()))


def test_ending_trapped_rays_changes_no_image(monkeypatch):
    """Ended, or traced to the end, the image is the same (a trapped ray's later hits add
    nothing); and they are trapped: the trace has rays in total internal reflection inside the
    ball at its first level."""
    scene = jaxrt.scene_from_dict(INSIDE)
    first = jax.tree.map(lambda a: np.asarray(a)[0], jaxrt.trace(scene).blocks[0])  # tile 0, the loop's levels
    trapped = first.frame.tir[0] & first.frame.inside[0] & first.alive[0]
    assert trapped.sum() > 50  # of 432 camera rays
    ended = np.asarray(jaxrt.render(scene))
    _without_traps(monkeypatch)
    np.testing.assert_allclose(ended, np.asarray(jaxrt.render(scene)), rtol=0, atol=1e-12)


@pytest.mark.slow  # two gradient programs (40-60 s)
def test_ending_trapped_rays_changes_no_derivative(monkeypatch):
    scene = jaxrt.scene_from_dict(INSIDE)
    paths = ("floor.rho_r", "glass.rho_r", "glass.eta", "floor.rho")
    x, t = np.array([0.3, 1.0, 1.5, 0.6]), np.array([1.0, -0.5, 0.3, 0.7])
    jvp = lambda: np.asarray(jax.jvp(lambda x: jaxrt.render(scene, dict(zip(paths, x))), (x,), (t,))[1])
    ended = jvp()
    _without_traps(monkeypatch)
    np.testing.assert_allclose(ended, jvp(), rtol=0, atol=1e-12)


def test_a_million_levels_end_with_the_last_live_ray():
    """``max_depth`` 10^6 renders (the levels stop when no ray is left alive; the trapped rays,
    whose weight never falls, have ended), the same image as a depth past which every path's
    weight has run out."""
    scene = jaxrt.scene_from_dict(INSIDE)
    with jax.enable_x64(False):
        deep = np.asarray(jaxrt.render(scene, max_depth=10**6))
        shallow = np.asarray(jaxrt.render(scene, max_depth=300))
    assert np.all(np.isfinite(deep))
    np.testing.assert_allclose(deep, shallow, rtol=0, atol=1e-6)


# --- adaptive depth (min_weight) ---------------------------------------------------------------

MIRRORS = {
    "camera": {"eye": [0, 0, 0.5], "look_at": [0, 0, -1], "up": [0, 1, 0], "fov": 10, "width": 1, "height": 1},
    "render": {"max_depth": 40},
    "ambient": 1.0,
    "materials": {"m": {"rho": 0.5, "rho_r": 0.6}},
    "shapes": [{"type": "plane", "point": [0, 0, -1], "normal": [0, 0, 1], "material": "m"},
               {"type": "plane", "point": [0, 0, 1], "normal": [0, 0, -1], "material": "m"}],
}


@pytest.mark.parametrize("min_weight", [0.0, 0.01])
def test_between_two_mirrors_a_path_ends_where_its_weight_falls_below_min_weight(min_weight):
    """The ray bounces between two facing mirrors (weight 0.6^k at its k-th hit) for ever: with
    ``min_weight`` it ends at the first hit whose mirror ray would weigh less, so the pixel is
    the ambient terms ``0.6^k (rho/pi) k_a`` for ``k`` up to ``floor(log(min_weight)/log(0.6))``."""
    scene = jaxrt.scene_from_dict(MIRRORS)
    last = 40 if min_weight == 0 else min(40, int(np.floor(np.log(min_weight) / np.log(0.6))))
    want = sum(0.6**k for k in range(last + 1)) * 0.5 / np.pi
    np.testing.assert_allclose(np.asarray(jaxrt.render(scene, min_weight=min_weight))[0, 0], want, rtol=1e-12)
    doc = dict(MIRRORS, render=dict(MIRRORS["render"], min_weight=min_weight))  # the format's field
    np.testing.assert_allclose(np.asarray(jaxrt.render(jaxrt.scene_from_dict(doc)))[0, 0], want, rtol=1e-12)
    # differentiated in a parameter that weighs no path: pruned alike, and the derivative is the
    # pruned image's (d/d rho of the sum above)
    d = jax.grad(lambda r: jaxrt.render(scene, {"m.rho": r}, min_weight=min_weight)[0, 0, 0])(0.5)
    np.testing.assert_allclose(d, want / 0.5, rtol=1e-12)


def test_a_weight_that_is_varied_or_recorded_is_never_pruned():
    scene = jaxrt.scene_from_dict(MIRRORS)
    assert R.make_plan(scene, min_weight=0.01).min_weight == 0.01
    for path in ("m.rho_r", "m.rho_r[1]", "m.eta", "m.rho_t"):
        assert R.make_plan(scene, (path,), min_weight=0.01).min_weight == 0.0, path
    full = sum(0.6**k for k in range(41)) * 0.5 / np.pi
    got = jaxrt.render(scene, {"m.rho_r": 0.6}, min_weight=0.01)  # named: a fit's parameter
    np.testing.assert_allclose(np.asarray(got)[0, 0], full, rtol=1e-12)
    record = jaxrt.trace(jaxrt.scene_from_dict(dict(MIRRORS, render=dict(MIRRORS["render"], min_weight=0.01))))
    assert record.plan.min_weight == 0.0
    np.testing.assert_allclose(np.asarray(record.image)[0, 0], full, rtol=1e-12)


@pytest.mark.parametrize("bad", [-0.1, "x", float("nan")])
def test_a_bad_min_weight_is_an_error_naming_the_field(bad):
    with pytest.raises(jaxrt.SceneError, match="render.min_weight"):
        jaxrt.scene_from_dict(dict(MIRRORS, render={"min_weight": bad}))


@pytest.mark.slow  # two gradient programs compiled (20-40 s)
def test_the_gradient_program_is_the_same_size_at_every_depth():
    """Compile time flat in ``max_depth``: the levels after the camera's run as one loop, so the
    optimized gradient program (XLA's HLO after its passes: no loop unrolled by depth) has the
    same loops at depth 2 as at depth 8 and, to a few constants, the same instructions
    (measured: 27,009 and 27,010 lines; counters, not a clock)."""
    scene = jaxrt.scene_from_dict(INSIDE)
    paths = ("glass.eta", "glass.rho_t", "floor.rho_r")

    def size(depth):
        loss = lambda x: jaxrt.render(scene, dict(zip(paths, x)), max_depth=depth).sum()
        text = jax.jit(jax.grad(loss)).lower(np.array([1.5, 1.0, 0.3])).compile().as_text()
        return text.count("\n"), text.count(" while(")

    two, eight = size(2), size(8)
    assert two[1] == eight[1] and abs(two[0] - eight[0]) <= 10
    assert two[1] > 0  # the levels' loop, forward and backward


def test_a_batch_ends_trapped_rays_only_in_spheres_sealed_in_every_scene():
    """``render_batch`` shares one plan: a sphere ends trapped rays where it is sealed in every
    scene of the batch (here a wall enters the ball in the second scene)."""
    wall = {"type": "plane", "point": [0.5, 0, 0], "normal": [1, 0, 0], "material": "floor"}
    far = jaxrt.scene_from_dict(dict(INSIDE, shapes=INSIDE["shapes"] + [dict(wall, point=[9, 0, 0])]))
    cut = jaxrt.scene_from_dict(dict(INSIDE, shapes=INSIDE["shapes"] + [wall]))
    plan = R.make_plan(far)
    assert plan.traps == (True,) and R.make_plan(cut).traps == ()
    assert R._batch_traps(plan, [far, far]).traps == (True,)
    assert R._batch_traps(plan, [far, cut]).traps == ()


@pytest.mark.slow  # a batch program and two renders (20-30 s)
def test_a_batch_with_a_sphere_sealed_in_one_scene_renders_each_scene_as_alone(monkeypatch):
    wall = {"type": "plane", "point": [0.5, 0, 0], "normal": [1, 0, 0], "material": "floor"}
    far = jaxrt.scene_from_dict(dict(INSIDE, shapes=INSIDE["shapes"] + [dict(wall, point=[9, 0, 0])]))
    cut = jaxrt.scene_from_dict(dict(INSIDE, shapes=INSIDE["shapes"] + [wall]))
    batch = R._batch_traps
    used = []
    monkeypatch.setattr(R, "_batch_traps", lambda plan, scenes: used.append(batch(plan, scenes)) or used[-1])
    images = np.asarray(jaxrt.render_batch([far, cut], max_depth=2))
    assert [p.traps for p in used] == [()]
    for image, scene in zip(images, (far, cut)):
        np.testing.assert_allclose(image, np.asarray(jaxrt.render(scene, max_depth=2)), rtol=0, atol=1e-12)


# --- contributions that round away (Plan.rounds_away) ------------------------------------------

def test_the_nearest_surface_bounds_the_distance_from_a_point():
    from jaxrt.geometry import nearest
    geom = Geometry(_spheres(((0, 0, 0), 1.0)), _plane((0, -3, 0), (0, 1, 0)),
                    _triangle((4, 0, 0), (1, 0, 0), (0, 1, 0)))
    np.testing.assert_allclose(nearest(geom, np.array([0.0, 0.0, 2.5])), 1.5)  # the sphere, from outside
    np.testing.assert_allclose(nearest(geom, np.array([0.0, 0.2, 0.0])), 0.8)  # from inside
    np.testing.assert_allclose(nearest(geom, np.array([0.0, -2.5, 0.0])), 0.5)  # the plane
    np.testing.assert_allclose(nearest(geom, np.array([4.5, 0.5, 0.25])), 0.25)  # the triangle's box
    assert np.isinf(nearest(Geometry(None, None, None), np.zeros(3)))


LIT = {
    "camera": {"eye": [0, 1, 3], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 40, "width": 4, "height": 3},
    "render": {"max_depth": 4}, "background": [0.1, 0.2, 0.3], "ambient": 0.5,
    "materials": {"a": {"rho": [0.6, 0.5, 0.4], "rho_s": 0.3, "rho_r": 0.5}, "b": {"rho": 0.9}},
    "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "a"},
               {"type": "sphere", "center": [0, 0.5, 0], "radius": 0.5, "material": "b"}],
    "lights": [{"type": "point", "position": [0, 2, 0], "power": 100},
               {"type": "directional", "direction": [0, 1, 0], "irradiance": [1, 2, 3]}],
}


def test_the_radiance_bound_is_the_largest_local_term_at_the_nearest_surface():
    """The point light is 1 from the sphere's top (its nearest surface): ``L_i <= 100 / (4 pi)``;
    the directional light's ``L_i`` is its irradiance everywhere."""
    from jaxrt import _integrator as I, _materials as M
    scene = jaxrt.scene_from_dict(LIT)
    plan = R.make_plan(scene)
    assert plan.rounds_away
    p = {k: np.asarray(v) for k, v in scene.params.items()}
    li = 100 / (4 * np.pi) + np.array([1.0, 2, 3])
    a = np.array([0.6, 0.5, 0.4]) / np.pi * (0.5 + li) + 0.3 * li
    b = 0.9 / np.pi * (0.5 + li)
    want = np.maximum(np.maximum(a, b), [0.1, 0.2, 0.3]) * 1.001
    got = M.bound(plan, scene, M.table(scene.materials, p, np.float64), p)
    np.testing.assert_allclose([got.x, got.y, got.z], want, rtol=1e-12)
    # no bound: a child could outweigh its parent, or a negative value could lower a radiance
    for change in ({"a.rho_r": np.array([0.5, 1.5, 0.5])}, {"b.rho": np.array([0.9, -0.1, 0.9])}):
        got = M.bound(plan, scene, M.table(scene.materials, dict(p, **change), np.float64), dict(p, **change))
        assert np.all(np.isinf([got.x, got.y, got.z])), change


def test_only_forward_renders_with_bounded_lights_cut_what_rounds_away():
    scene = jaxrt.scene_from_dict(LIT)
    assert R.make_plan(scene).rounds_away
    assert not R.make_plan(scene, ("b.rho",)).rounds_away  # differentiated: every tangent is kept
    assert not R.make_plan(scene, max_depth=0).rounds_away  # no child rays
    glass = jaxrt.scene_from_dict(dict(LIT, materials=dict(LIT["materials"], b={"rho_r": 1, "rho_t": 1, "eta": 1.5})))
    assert R.make_plan(glass).rounds_away and R.make_plan(scene, branching="sample").rounds_away
    # a sampled branch's weight is divided by its probability: it can outweigh its parent
    assert not R.make_plan(glass, branching="sample").rounds_away
    assert not _record_plan(scene).rounds_away  # a record is shaded at other values
    panel = {"type": "quad", "corner": [-0.5, 2, -0.5], "edge1": [1, 0, 0], "edge2": [0, 0, 1], "material": "b"}
    area = dict(LIT, shapes=LIT["shapes"] + [panel], lights=[{"type": "area", "shape": 2, "radiance": 1.0}])
    assert not R.make_plan(jaxrt.scene_from_dict(area)).rounds_away  # an area light bounds no L_i


def _record_plan(scene):
    """The plan ``jaxrt.trace`` would trace ``scene`` with (stopped at its size check: nothing compiled)."""
    from jaxrt import _passes

    class Planned(Exception):
        pass

    def stop(w, h, plan, *a, **k):
        raise Planned(plan)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_passes, "check_size", stop)
        with pytest.raises(Planned) as got:
            jaxrt.trace(scene)
    return got.value.args[0]


def test_a_child_stays_a_ray_while_its_subtree_can_change_its_sample():
    from jaxrt import _integrator as I
    from jaxrt._math import V3
    one = lambda *v: V3(*(np.array(v, np.float32),) * 3)
    frac = 2.0**-26
    radiance = one(1.0, 0.0)  # sample 0 at 1, sample 1 at 0 (nothing rounds away from 0)
    w = V3(np.array([0.9 * frac, 1.1 * frac, 1e-30], np.float32), np.zeros(3, np.float32), np.zeros(3, np.float32))
    br = I.Branches(None, np.array([0, 0, 1]), (None,), (w,), (np.ones(3, bool),))
    out = I._audible(br, radiance, one(1.0))
    assert out.alive[0].tolist() == [False, True, True]


def test_cutting_what_rounds_away_changes_no_bit_of_the_image(monkeypatch):
    """The bundled scene at depth 20, where its weights fall below 1e-10 by the
    thousand: the image with the cut is the image without it, bit for bit (a capacity that never
    binds, so the render without it drops nothing either)."""
    kw = dict(max_depth=20, capacity=64.0, spp=1, sampler="center")
    small = jaxrt.scene_from_dict(dict(json.load(open(jaxrt.__path__[0] + "/scenes/default.json")),
                                       camera=dict(scene_camera(), width=32, height=24)))
    with jax.enable_x64(False):
        cut = np.asarray(jaxrt.render(small, **kw))
        make = R.make_plan
        monkeypatch.setattr(R, "make_plan", lambda *a, **k: dataclasses.replace(make(*a, **k), rounds_away=False))
        whole = np.asarray(jaxrt.render(small, **kw))
    assert np.array_equal(cut, whole)


def scene_camera():
    return json.load(open(jaxrt.__path__[0] + "/scenes/default.json"))["camera"]


def test_between_two_mirrors_for_ever_the_pixel_is_the_whole_series():
    """Two facing mirrors and ``max_depth`` 10^6: the path ends where its terms round away, the
    pixel is the geometric series' sum ``(rho/pi) k_a / (1 - 0.6)``."""
    scene = jaxrt.scene_from_dict(dict(MIRRORS, render={"max_depth": 10**6}))
    want = 0.5 / np.pi / (1 - 0.6)
    np.testing.assert_allclose(np.asarray(jaxrt.render(scene))[0, 0], want, rtol=1e-14)
    with jax.enable_x64(False):
        np.testing.assert_allclose(np.asarray(jaxrt.render(scene))[0, 0], want, rtol=1e-6)
