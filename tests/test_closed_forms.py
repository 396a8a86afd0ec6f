"""Whole renders against closed forms: lights, shadows, ambient, mirrors, Snell's window, Phong,
depth budget, background, epsilon, the compiled plan, and the three branching modes.

Every scene is tiny (a few pixels), rendered in float64 with the centre sampler."""

import math

import numpy as np
import pytest

import jaxrt
from jaxrt._render import make_plan
from jaxrt._optics import fresnel_exact

PI = math.pi


def doc(shapes, materials, lights=(), *, eye=(0, 5, 0), look_at=(0, 0, 0), up=(0, 0, -1), fov=20, width=1,
        height=1, render=None, **top):
    d = {"format": 1,
         "camera": {"eye": list(eye), "look_at": list(look_at), "up": list(up), "fov": fov, "width": width,
                    "height": height},
         "render": {"spp": 1, "sampler": "center", "max_depth": 4, **(render or {})},
         "materials": materials, "shapes": list(shapes), "lights": list(lights)}
    d.update(top)
    return d


def img(d, params=None, **kw):
    return np.asarray(jaxrt.render(jaxrt.scene_from_dict(d), params, **kw))


FLOOR = {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"}
RHO = [0.8, 0.5, 0.2]


def centre(image):
    h, w, _ = image.shape
    assert h % 2 == 1 and w % 2 == 1
    return image[h // 2, w // 2]


# --- lights ------------------------------------------------------------------------------------

@pytest.mark.parametrize("h", [0.5, 1.0, 3.0])
def test_point_light_straight_above_the_foot_point(h):
    power = [10.0, 20.0, 5.0]
    d = doc([FLOOR], {"floor": {"rho": RHO}}, [{"type": "point", "position": [0, h, 0], "power": power}],
            eye=(0, 2 * h + 1, 0), width=3, height=3)
    got = centre(img(d))
    want = np.array(RHO) / PI * np.array(power) / (4 * PI * h * h)
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_point_light_plus_ambient():
    k_a = [0.3, 0.1, 0.7]
    d = doc([FLOOR], {"floor": {"rho": RHO}}, [{"type": "point", "position": [0, 2, 0], "power": 7.0}],
            ambient=k_a, width=3, height=3)
    want = np.array(RHO) / PI * (7.0 / (4 * PI * 4) + np.array(k_a))
    np.testing.assert_allclose(centre(img(d)), want, rtol=1e-12)


def test_point_light_over_the_whole_image_matches_lambert_and_inverse_square():
    """Every pixel of an oblique view: (rho/pi) Phi/(4 pi r^2) cos(theta) from the camera formula."""
    eye, look_at, up, fov, w, h = np.array([0.3, 2.0, 3.0]), np.array([0.0, 0.0, 0.0]), np.array([0, 1, 0.0]), 40, 7, 5
    light = np.array([0.5, 1.5, -0.2])
    d = doc([FLOOR], {"floor": {"rho": RHO}}, [{"type": "point", "position": light.tolist(), "power": 30.0}],
            eye=eye, look_at=look_at, up=up, fov=fov, width=w, height=h)
    got = img(d)
    fw = (look_at - eye) / np.linalg.norm(look_at - eye)
    rt = np.cross(fw, up)
    rt /= np.linalg.norm(rt)
    tu = np.cross(rt, fw)
    tan = math.tan(math.radians(fov) / 2)
    want = np.zeros((h, w, 3))
    for i in range(h):
        for j in range(w):
            a = (2 * (j + 0.5) / w - 1) * tan * w / h
            b = (1 - 2 * (i + 0.5) / h) * tan
            dd = fw + a * rt + b * tu
            dd /= np.linalg.norm(dd)
            x = eye + (-eye[1] / dd[1]) * dd
            to = light - x
            r = np.linalg.norm(to)
            want[i, j] = np.array(RHO) / PI * 30.0 / (4 * PI * r * r) * max(0.0, to[1] / r)
    np.testing.assert_allclose(got, want, rtol=1e-11)


@pytest.mark.parametrize("deg", [0, 30, 60, 85])
def test_directional_light_at_an_angle(deg):
    th = math.radians(deg)
    e = [1.0, 2.0, 0.5]
    d = doc([FLOOR], {"floor": {"rho": RHO}},
            [{"type": "directional", "direction": [math.sin(th), math.cos(th), 0], "irradiance": e}],
            width=3, height=3)
    got = img(d)
    want = np.array(RHO) / PI * np.array(e) * math.cos(th)
    np.testing.assert_allclose(got, np.broadcast_to(want, got.shape), rtol=1e-12, atol=1e-15)


def test_light_below_the_surface_adds_nothing_but_both_sides_are_lit():
    """A directional light from below: the floor seen from above is dark; seen from below it is lit
    (two-sided diffuse: the normal is turned to the ray)."""
    light = [{"type": "directional", "direction": [0, -1, 0], "irradiance": 2.0}]
    above = img(doc([FLOOR], {"floor": {"rho": RHO}}, light))
    below = img(doc([FLOOR], {"floor": {"rho": RHO}}, light, eye=(0, -5, 0)))
    np.testing.assert_array_equal(above, 0.0)
    np.testing.assert_allclose(below[0, 0], np.array(RHO) / PI * 2.0, rtol=1e-12)


def test_ambient_alone_and_background_where_nothing_is_hit():
    k_a = [0.2, 0.4, 0.6]
    bg = [0.1, 0.2, 0.3]
    quad = {"type": "quad", "corner": [-1, 0, -1], "edge1": [0, 0, 2], "edge2": [2, 0, 0], "material": "m"}
    d = doc([quad], {"m": {"rho": RHO}}, ambient=k_a, background=bg, fov=60, width=9, height=9)
    got = img(d)
    np.testing.assert_allclose(centre(got), np.array(RHO) / PI * np.array(k_a), rtol=1e-12)
    np.testing.assert_allclose(got[0, 0], bg, rtol=0)  # corner pixel: misses the quad
    on = np.abs(got - np.array(RHO) / PI * np.array(k_a)).max(-1) < 1e-12
    off = np.abs(got - np.array(bg)).max(-1) == 0
    assert np.all(on ^ off) and on.sum() >= 9 and off.sum() >= 40


# --- shadows -----------------------------------------------------------------------------------

def _shadow_scene(blocker_material, blocker="sphere"):
    """Floor lit by a 45-degree directional light; a blocker on the light's line through the origin
    (not on the camera's line), plus a point light straight above a second blocker."""
    if blocker == "sphere":
        b = {"type": "sphere", "center": [1, 1, 0], "radius": 0.3, "material": "blocker"}
    else:  # a quad facing the light, centred on the line
        b = {"type": "quad", "corner": [1 - 0.2, 1 + 0.2, -0.3], "edge1": [0.4, -0.4, 0], "edge2": [0, 0, 0.6],
             "material": "blocker"}
    mats = {"floor": {"rho": RHO}, "blocker": blocker_material}
    lights = [{"type": "directional", "direction": [1, 1, 0], "irradiance": 3.0}]
    # depth 0: visibility alone decides (the glass's own reflection and refraction are not needed)
    return doc([FLOOR, b], mats, lights, ambient=0.25, eye=(0, 5, 0), fov=60, width=9, height=9,
               render={"max_depth": 0})


@pytest.mark.parametrize("blocker", ["sphere", "quad"])
@pytest.mark.parametrize("material", [{"rho": 0.5}, {"rho_r": 1, "rho_t": 1, "eta": 1.5}], ids=["opaque", "glass"])
def test_umbra_is_ambient_only_and_glass_casts_a_hard_shadow(blocker, material):
    got = img(_shadow_scene(material, blocker))
    amb = np.array(RHO) / PI * 0.25
    lit = amb + np.array(RHO) / PI * 3.0 * math.cos(math.radians(45))
    np.testing.assert_allclose(centre(got), amb, rtol=1e-12)  # the origin: in the blocker's shadow
    np.testing.assert_allclose(got[8, 0], lit, rtol=1e-12)  # a far corner of the floor: lit
    # every floor pixel is one of the two values: hard shadows
    h, w = got.shape[:2]
    floor_px = [(i, j) for i in range(h) for j in range(w) if j <= 3]  # columns left of the blocker
    for i, j in floor_px:
        v = got[i, j]
        assert np.allclose(v, amb, rtol=1e-12) or np.allclose(v, lit, rtol=1e-12), (i, j, v)


def test_point_light_shadow_of_a_sphere_between():
    d = doc([FLOOR, {"type": "sphere", "center": [0, 1, 0], "radius": 0.2, "material": "b"}],
            {"floor": {"rho": RHO}, "b": {"rho": 1}}, [{"type": "point", "position": [0, 2, 0], "power": 50}],
            ambient=0.1, eye=(2, 3, 0), look_at=(0, 0, 0), up=(0, 1, 0), width=1, height=1)
    np.testing.assert_allclose(img(d)[0, 0], np.array(RHO) / PI * 0.1, rtol=1e-12)


# --- mirrors, depth budget, background ----------------------------------------------------------

MIRROR_QUAD = {"type": "quad", "corner": [-1, -1, 0], "edge1": [2, 0, 0], "edge2": [0, 2, 0], "material": "mirror"}


def test_mirror_shows_rho_r_times_the_background_and_nothing_at_depth_0():
    rho_r, bg = [0.9, 0.5, 0.25], [0.2, 0.4, 0.8]
    d = doc([MIRROR_QUAD], {"mirror": {"rho_r": rho_r}}, background=bg, eye=(0, 0, 3), up=(0, 1, 0),
            render={"max_depth": 1})
    np.testing.assert_allclose(img(d)[0, 0], np.array(rho_r) * bg, rtol=1e-12)
    np.testing.assert_array_equal(img(d, max_depth=0)[0, 0], 0.0)


def test_mirror_shows_the_lit_floor_it_faces():
    """A 45-degree mirror turns the camera's ray straight down onto a lit floor."""
    mirror = {"type": "quad", "corner": [-0.5, -0.5, -0.5], "edge1": [1, 0, 0], "edge2": [0, 1, 1],
              "material": "mirror"}  # normal (0, -1, 1)/sqrt(2): faces the camera (+z) and the floor (-y)
    floor = {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "floor"}
    light = [{"type": "directional", "direction": [0, 1, 1], "irradiance": 2.0}]  # parallel to the mirror
    d = doc([mirror, floor], {"mirror": {"rho_r": 0.7}, "floor": {"rho": RHO}}, light, background=5.0,
            eye=(0, 0, 3), up=(0, 1, 0), render={"max_depth": 1})
    want = 0.7 * np.array(RHO) / PI * 2.0 * math.cos(math.radians(45))
    np.testing.assert_allclose(img(d)[0, 0], want, rtol=1e-12)
    np.testing.assert_array_equal(img(d, max_depth=0)[0, 0], 0.0)


def test_background_on_escape_at_any_depth_and_the_budget_gives_zero():
    """Through the centre of a clear sphere (no Fresnel): in at depth 1, out at depth 2, then the sky."""
    bg = np.array([0.3, 0.6, 0.9])
    rho_t = np.array([0.5, 0.8, 1.0])
    sph = {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "clear"}
    d = doc([sph], {"clear": {"rho_t": rho_t.tolist(), "eta": 1.5, "fresnel": "none"}}, background=bg.tolist(),
            eye=(0, 0, 4), up=(0, 1, 0), fov=60, width=5, height=5)
    for depth, want in [(0, 0.0), (1, 0.0), (2, rho_t**2 * bg)]:
        got = img(d, max_depth=depth)
        np.testing.assert_allclose(centre(got), np.broadcast_to(want, 3), rtol=1e-12, atol=0, err_msg=str(depth))
        np.testing.assert_allclose(got[0, 0], bg, rtol=0)  # the camera ray misses: background at depth 0


def test_two_parallel_mirrors_attenuate_geometrically():
    """A ray between two facing infinite mirrors bounces max_depth times and never escapes, so the pixel is
    the sum of the ambient terms rho_r^k (rho/pi) k_a at its hits, k = 0..max_depth."""
    m1 = {"type": "plane", "point": [0, 0, -1], "normal": [0, 0, 1], "material": "m"}
    m2 = {"type": "plane", "point": [0, 0, 1], "normal": [0, 0, -1], "material": "m"}
    d = doc([m1, m2], {"m": {"rho": 0.5, "rho_r": 0.6}}, ambient=1.0, eye=(0, 0, 0.5), look_at=(0, 0, -1),
            up=(0, 1, 0))
    for depth in (0, 1, 3):
        want = sum(0.6**k for k in range(depth + 1)) * 0.5 / PI
        np.testing.assert_allclose(img(d, max_depth=depth)[0, 0], want, rtol=1e-12)


# --- Snell's window ----------------------------------------------------------------------------

def _snell_window(deg):
    """Camera under water (plane y = 0, water below: its outside is up), looking up at ``deg`` from the
    normal; a black floor below takes the reflected rays, the sky is the background."""
    th = math.radians(deg)
    water = {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "water"}
    black = {"type": "plane", "point": [0, -3, 0], "normal": [0, 1, 0], "material": "black"}
    mats = {"water": {"rho_r": 1, "rho_t": 1, "eta": 1.33, "fresnel": "exact"}, "black": {}}
    eye = np.array([0.0, -1.0, 0.0])
    return doc([water, black], mats, background=[0.2, 0.5, 1.0], eye=eye,
               look_at=eye + [math.sin(th), math.cos(th), 0], up=(0, 0, 1), render={"max_depth": 1})


def test_snells_window():
    crit = math.degrees(math.asin(1 / 1.33))
    assert 48 < crit < 49.5
    for deg in (0, 20, 45, 48, 52, 60, 80):
        s = jaxrt.scene_from_dict(_snell_window(deg))
        got = np.asarray(jaxrt.render(s, branching="tree"))[0, 0]
        if deg < crit:
            f = float(fresnel_exact(math.cos(math.radians(deg)), 1.33, 1.0))
            np.testing.assert_allclose(got, (1 - f) * np.array([0.2, 0.5, 1.0]), rtol=1e-10, err_msg=str(deg))
            assert got[2] > 0.1
        else:
            np.testing.assert_array_equal(got, 0.0, err_msg=str(deg))
    # a wavefront with room for half a ray per camera ray must drop a branch at the window, and say so
    _, info = jaxrt.render(jaxrt.scene_from_dict(_snell_window(20)), capacity=0.5, return_info=True)
    assert float(info["dropped_weight"]) > 0


# --- Phong -------------------------------------------------------------------------------------

def _phong_doc(p, size=21):
    l = np.array([-1.0, 1.0, 0.0])  # toward the light: the mirror direction is (1, 1, 0)
    return doc([FLOOR], {"floor": {"rho": 0, "rho_s": [0.5, 0.25, 1.0], "p": p}},
               [{"type": "directional", "direction": l.tolist(), "irradiance": 2.0}],
               eye=(3, 3, 0), look_at=(0, 0, 0), up=(0, 1, 0), fov=30, width=size, height=size)


def test_phong_peak_is_at_the_mirror_direction_and_narrows_with_p():
    scene = jaxrt.scene_from_dict(_phong_doc(5))
    widths = []
    for p in (32.0, 128.0, 512.0, 2048.0):
        got = np.asarray(jaxrt.render(scene, {"floor.p": p}))
        g = got[..., 2]
        assert np.unravel_index(np.argmax(g), g.shape) == (10, 10)
        np.testing.assert_allclose(got[10, 10], np.array([0.5, 0.25, 1.0]) * 2.0, rtol=1e-12)  # cos^p(0) = 1
        widths.append(int((g > g.max() / 2).sum()))
    assert all(a > b for a, b in zip(widths, widths[1:])), widths
    assert widths[-1] >= 1


def test_phong_matches_the_formula_at_every_pixel():
    p = 10.0
    got = img(_phong_doc(p, size=7))
    eye, look_at, up = np.array([3.0, 3, 0]), np.zeros(3), np.array([0, 1.0, 0])
    fw = (look_at - eye) / np.linalg.norm(look_at - eye)
    rt = np.cross(fw, up)
    rt /= np.linalg.norm(rt)
    tu = np.cross(rt, fw)
    tan = math.tan(math.radians(30) / 2)
    l = np.array([-1.0, 1, 0]) / math.sqrt(2)
    n = np.array([0, 1.0, 0])
    rl = 2 * n * (n @ l) - l
    for i in range(7):
        for j in range(7):
            dd = fw + (2 * (j + 0.5) / 7 - 1) * tan * rt + (1 - 2 * (i + 0.5) / 7) * tan * tu
            dd /= np.linalg.norm(dd)
            want = np.array([0.5, 0.25, 1.0]) * 2.0 * max(0.0, -dd @ rl) ** p
            np.testing.assert_allclose(got[i, j], want, rtol=1e-11)


def test_phong_vanishes_when_the_light_is_behind_the_surface():
    d = _phong_doc(5, size=3)
    d["lights"][0]["direction"] = [-1, -1, 0]
    np.testing.assert_array_equal(img(d), 0.0)


# --- epsilon -----------------------------------------------------------------------------------

def test_default_epsilon_is_1e4_times_the_bounding_box_diagonal():
    sph = {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "m"}
    far_plane = {"type": "plane", "point": [100, 100, 100], "normal": [0, 1, 0], "material": "m"}
    far_light = {"type": "point", "position": [1000, 0, 0], "power": 1}
    d = doc([sph, far_plane], {"m": {"rho": 1}}, [far_light], eye=(0, 0, 5), up=(0, 1, 0))
    s = jaxrt.scene_from_dict(d)
    assert s.settings.epsilon == pytest.approx(1e-4 * math.sqrt(2**2 + 2**2 + 6**2), rel=1e-12)
    # quads (4 corners), triangles and transformed mesh vertices count
    quad = {"type": "quad", "corner": [0, 0, 0], "edge1": [3, 0, 0], "edge2": [0, 0, 4], "material": "m"}
    tri = {"type": "triangle", "vertices": [[0, -2, 0], [0, 0, 0], [0, 0, 0.5]], "material": "m"}
    mesh = {"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": [[0, 1, 2]],
            "transform": {"scale": 10, "translate": [0, 0, -10]}, "material": "m"}
    for shape, lo, hi in [(quad, [0, 0, 0], [3, 0, 4]), (tri, [0, -2, 0], [0, 0, 0.5]),
                          (mesh, [0, 0, -10], [10, 10, 0])]:
        s = jaxrt.scene_from_dict(doc([shape, far_plane], {"m": {}}, [far_light], eye=(0, 0, 0), look_at=(0, 0, -1),
                                      up=(0, 1, 0)))
        lo, hi = np.minimum(lo, 0), np.maximum(hi, 0)
        assert s.settings.epsilon == pytest.approx(1e-4 * np.linalg.norm(np.subtract(hi, lo)), rel=1e-12), shape
    # only the eye and infinite planes: the box is a point
    s = jaxrt.scene_from_dict(doc([far_plane], {"m": {}}, [far_light]))
    assert s.settings.epsilon == 1e-4
    s = jaxrt.scene_from_dict(doc([sph], {"m": {}}, render={"epsilon": 0.125}))
    assert s.settings.epsilon == 0.125  # test_shadow_rays_ignore_hits_nearer_than_epsilon: the render uses it


def test_rays_see_no_surface_beyond_the_far_limit():
    """The rays a path follows see surfaces up to ``FAR`` (1e8) times the scene's size (the
    diagonal of the box around its shapes and the eye) and none beyond: a floor met at half the
    limit is shaded (ambient only: rho/pi k_a at any angle), one met at twice it is the
    background; a box that is a point (the eye and infinite planes) has no limit."""
    from jaxrt._scene import FAR

    ball = {"type": "sphere", "center": [-2, 1, 0], "radius": 0.5, "material": "floor"}  # behind the eye
    size = math.sqrt(2.5**2 + 1 + 1)  # the box (-2.5, 0.5, -0.5) .. (0, 1.5, 0.5): the ball and the eye at (0, 1, 0)

    def grazing(t):  # the floor met at distance t by the one camera ray
        a = math.asin(1.0 / t)
        return doc([FLOOR, ball], {"floor": {"rho": RHO}}, eye=(0, 1, 0), look_at=(math.cos(a), 1 - math.sin(a), 0),
                   up=(0, 1, 0), fov=1e-3, ambient=1.0, background=[0.1, 0.2, 0.3])

    s = jaxrt.scene_from_dict(grazing(10.0))
    assert float(s.far) == pytest.approx(FAR * size, rel=1e-12)
    np.testing.assert_allclose(img(grazing(0.5 * FAR * size))[0, 0], np.array(RHO) / PI, rtol=1e-9)
    np.testing.assert_array_equal(img(grazing(2.0 * FAR * size))[0, 0], [0.1, 0.2, 0.3])
    assert float(jaxrt.scene_from_dict(doc([FLOOR], {"floor": {}})).far) == math.inf


def test_shadow_rays_ignore_hits_nearer_than_epsilon():
    """A tiny blocker on the shadow ray at distance s from the shaded point shadows it only when s > epsilon."""
    eps = 1e-3
    l = np.array([-1.0, 1.0, 0.0]) / math.sqrt(2)

    def scene(s):
        c = s * l  # the blocker's centre on the shadow ray; it is a small quad facing the light
        w = 0.2 * s
        u, v = np.array([1.0, 1, 0]) / math.sqrt(2) * w, np.array([0, 0, 1.0]) * w
        blocker = {"type": "quad", "corner": (c - (u + v) / 2).tolist(), "edge1": u.tolist(), "edge2": v.tolist(),
                   "material": "floor"}
        return doc([FLOOR, blocker], {"floor": {"rho": RHO}},
                   [{"type": "directional", "direction": l.tolist(), "irradiance": 1.0}],
                   eye=(3, 3, 0), up=(0, 1, 0), render={"epsilon": eps})

    lit = np.array(RHO) / PI * math.cos(math.radians(45))
    np.testing.assert_allclose(img(scene(0.5 * eps))[0, 0], lit, rtol=1e-12)
    np.testing.assert_array_equal(img(scene(2 * eps))[0, 0], 0.0)
    np.testing.assert_array_equal(img(scene(50 * eps))[0, 0], 0.0)


# --- the plan: pay only for what is used ---------------------------------------------------------

PLAN_DOC = doc([FLOOR, {"type": "sphere", "center": [0, 1, 0], "radius": 1, "material": "plastic"}],
               {"floor": {"rho": 0.5, "rho_r": 0.3}, "plastic": {"rho": [0.6, 0.1, 0.1], "rho_s": 0}},
               [{"type": "point", "position": [2, 4, 3], "power": 100}], eye=(0, 2, 5), look_at=(0, 0.5, 0),
               up=(0, 1, 0), fov=50, width=9, height=7, render={"max_depth": 1})


def test_plan_leaves_out_unused_terms_unless_varied():
    s = jaxrt.scene_from_dict(PLAN_DOC)
    plan = make_plan(s)
    assert not plan.refract and not plan.phong and not plan.ambient
    assert plan.mirror and plan.diffuse
    assert plan.can_reflect == (True, False) and plan.can_refract == (False, False)
    for varied in (("plastic.rho_s",), ("plastic.rho_s[1]",)):
        assert make_plan(s, varied).phong
    assert make_plan(s, ("plastic.rho_t",)).refract
    assert make_plan(s, ("plastic.rho_t",)).can_refract == (False, True)
    assert make_plan(s, ("ambient",)).ambient
    assert not make_plan(s, max_depth=0).mirror
    assert not make_plan(s, ("plastic.rho_t",), max_depth=0).refract
    # the values decide when nothing is varied
    d = {**PLAN_DOC, "materials": {"floor": {"rho": 0.5}, "plastic": {"rho_s": 0.5, "rho_t": 0.1}}}
    plan = make_plan(jaxrt.scene_from_dict(d))
    assert plan.phong and plan.refract and not plan.mirror
    d = {**PLAN_DOC, "lights": []}
    plan = make_plan(jaxrt.scene_from_dict(d), ("plastic.rho_s",))
    assert not plan.diffuse and not plan.phong  # no lights: no light loop at all


def test_parameters_overridden_at_zero_render_identically():
    s = jaxrt.scene_from_dict(PLAN_DOC)
    plain = np.asarray(jaxrt.render(s))
    over = {"plastic.rho_s": 0.0, "plastic.rho_t": 0.0, "ambient": 0.0, "plastic.rho_r[2]": 0.0,
            "plastic.eta": 1.0}
    assert make_plan(s, tuple(over)).phong and make_plan(s, tuple(over)).refract
    # the same image up to the order of floating-point additions (the extra terms add exact zeros)
    np.testing.assert_allclose(np.asarray(jaxrt.render(s, over)), plain, rtol=1e-13, atol=1e-16)
    assert plain.max() > 0.01


def test_parameter_overrides_change_the_image_as_the_formula_says():
    """A colour override, a channel override and a light override on the point-light closed form."""
    d = doc([FLOOR], {"floor": {"rho": RHO}}, [{"type": "point", "position": [0, 1, 0], "power": 1.0}])
    s = jaxrt.scene_from_dict(d)
    got = np.asarray(jaxrt.render(s, {"floor.rho[1]": 0.25, "lights[0].power": [4 * PI, 8 * PI, 0]}))[0, 0]
    np.testing.assert_allclose(got, [RHO[0] / PI, 0.25 * 2 / PI, 0.0], rtol=1e-12)


def test_merged_parameters_stay_on_the_host_except_the_overridden_ones():
    """``merge`` leaves every value not overridden a NumPy array of the render's dtype (the compiled
    call moves it on its fast path; a device array per parameter cost more than a small render),
    applies full and single-channel overrides, traced ones included, and never writes into the
    scene's own arrays."""
    import jax
    import jax.numpy as jnp

    from jaxrt._render import merge

    d = doc([FLOOR], {"floor": {"rho": RHO}}, [{"type": "point", "position": [0, 1, 0], "power": 1.0}])
    s = jaxrt.scene_from_dict(d)
    before = {k: np.array(v) for k, v in s.params.items()}
    m = merge(s, {"floor.rho[1]": 0.25, "lights[0].power": 2.0}, jnp.float64)
    untouched = set(s.params) - {"floor.rho", "lights[0].power"}
    assert untouched and all(type(m[k]) is np.ndarray and m[k].dtype == np.float64 for k in untouched)
    np.testing.assert_array_equal(np.asarray(m["floor.rho"]), [RHO[0], 0.25, RHO[2]])
    np.testing.assert_array_equal(np.asarray(m["lights[0].power"]), [2.0, 2.0, 2.0])
    for k, v in s.params.items():
        np.testing.assert_array_equal(v, before[k])
    # traced overrides: a channel set from a tracer differentiates as the formula says
    g = jax.grad(lambda x: merge(s, {"floor.rho[1]": x}, jnp.float64)["floor.rho"].sum() * 3.0)(0.5)
    assert float(g) == 3.0


# --- branching modes -----------------------------------------------------------------------------

GLASS_DOC = doc(
    [FLOOR, {"type": "sphere", "center": [0, 1, 0], "radius": 1, "material": "glass"}],
    {"floor": {"rho": [0.7, 0.6, 0.5]}, "glass": {"rho_r": 1, "rho_t": [1, 0.9, 0.8], "eta": 1.5}},
    [{"type": "point", "position": [2, 4, 3], "power": 200}],
    eye=(0, 1.5, 4), look_at=(0, 1, 0), up=(0, 1, 0), fov=30, width=3, height=3, background=[0.1, 0.2, 0.4],
    ambient=0.05, render={"max_depth": 3, "spp": 64, "sampler": "grid"})


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
def test_tree_and_wavefront_agree_exactly_with_room_and_wavefront_reports_drops():
    s = jaxrt.scene_from_dict(GLASS_DOC)
    tree = np.asarray(jaxrt.render(s, branching="tree"))
    wave, info = jaxrt.render(s, branching="wavefront", capacity=8, return_info=True)
    np.testing.assert_allclose(np.asarray(wave), tree, rtol=1e-12, atol=1e-14)
    assert float(info["dropped_weight"]) == 0.0
    small, info = jaxrt.render(s, branching="wavefront", capacity=0.25, return_info=True)
    assert float(info["dropped_weight"]) > 0
    assert np.all(np.asarray(small) <= tree + 1e-12)  # dropping rays only removes (non-negative) light
    assert np.asarray(small).sum() < tree.sum()
    # the glass really does both at once (otherwise this test proves nothing)
    plan = make_plan(s)
    assert plan.mirror and plan.refract and tree.max() > 0.05


def test_sample_branching_agrees_statistically():
    """Unbiased: over 16 seeds the mean is within 5 standard errors of the exact tree in every pixel,
    and exact where no branch choice can change anything."""
    s = jaxrt.scene_from_dict(GLASS_DOC)
    tree = np.asarray(jaxrt.render(s, branching="tree"))
    runs = np.stack([np.asarray(jaxrt.render(s, branching="sample", seed=k)) for k in range(16)])
    est = runs.mean(0)
    se = runs.std(0, ddof=1) / math.sqrt(len(runs))
    noisy = se > 1e-12
    assert noisy.sum() >= 9  # the glass covers pixels (otherwise this test proves nothing)
    z = np.abs(est - tree)[noisy] / se[noisy]
    assert z.max() < 5, z.max()
    np.testing.assert_allclose(est[~noisy], tree[~noisy], rtol=1e-12, atol=1e-15)
    assert abs(est.mean() - tree.mean()) < 0.01 * tree.mean()
