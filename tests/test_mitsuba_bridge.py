"""Tests of the Mitsuba bridge (jaxrt_tools/mitsuba.py) against closed forms and a numpy ray
caster of the format's pinhole camera.  They do not need our renderer.  scalar_rgb only,
tiny images."""

import math

import numpy as np
import pytest

pytest.importorskip("mitsuba")
from jaxrt_tools import mitsuba as jm  # noqa: E402

VARIANT = "scalar_rgb"
pytestmark = pytest.mark.skipif(not jm.available(VARIANT), reason="mitsuba scalar_rgb unavailable")


@pytest.fixture(scope="module")
def mi():
    import mitsuba

    mitsuba.set_variant(VARIANT)
    return mitsuba


# ----------------------------------------------------------------------------- numpy pinhole


def pinhole(cam, xs, ys):
    """SCENE_FORMAT.md's pinhole: raster (xs, ys) -> (eye, unit directions)."""
    eye = np.asarray(cam["eye"], float)
    f = np.asarray(cam["look_at"], float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, cam["up"])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    w, h, t = cam["width"], cam["height"], math.tan(math.radians(cam["fov"]) / 2)
    a = (2 * np.asarray(xs) / w - 1) * t * w / h
    b = (1 - 2 * np.asarray(ys) / h) * t
    d = f + a[..., None] * r + b[..., None] * u
    return eye, d / np.linalg.norm(d, axis=-1, keepdims=True)


def _hits(o, d, shapes):
    """Nearest t > 1e-6 of rays (o, d) against spheres and planes, and the shape index."""
    best, idx = np.full(d.shape[:-1], np.inf), np.full(d.shape[:-1], -1)
    for i, s in enumerate(shapes):
        if s["type"] == "sphere":
            oc = o - np.asarray(s["center"], float)
            b = (d * oc).sum(-1)
            disc = b * b - ((oc * oc).sum(-1) - s["radius"] ** 2)
            sq = np.sqrt(np.maximum(disc, 0))
            ts = [np.where(disc > 0, t, np.inf) for t in (-b - sq, -b + sq)]
        else:  # plane
            n = np.asarray(s["normal"], float)
            with np.errstate(divide="ignore", invalid="ignore"):
                ts = [((np.asarray(s["point"], float) - o) @ n) / (d @ n)]
        for t in ts:
            h = (t > 1e-6) & (t < best)
            best[h], idx[h] = t[h], i
    return best, idx


def cast(doc):
    """Pixel-centre render of diffuse spheres and planes under point and directional
    lights with hard shadows: the format's camera and diffuse term, in numpy."""
    cam, shapes = doc["camera"], doc["shapes"]
    ys, xs = np.mgrid[0:cam["height"], 0:cam["width"]] + 0.5
    o, d = pinhole(cam, xs, ys)
    t, idx = _hits(o, d, shapes)
    x = o + np.where(np.isfinite(t), t, 1)[..., None] * d  # misses: any safe point
    n = np.zeros_like(x)
    rho = np.zeros_like(x)
    for i, s in enumerate(shapes):
        m = idx == i
        g = x[m] - s["center"] if s["type"] == "sphere" else np.asarray(s["normal"], float)
        n[m] = g / np.linalg.norm(g, axis=-1, keepdims=True)
        rho[m] = doc["materials"][s["material"]]["rho"]
    n *= np.where((n * d).sum(-1) > 0, -1, 1)[..., None]  # face the ray
    img = np.zeros_like(x)
    for light in doc["lights"]:
        if light["type"] == "point":
            l = np.asarray(light["position"], float) - x
            r = np.linalg.norm(l, axis=-1)
            l, li = l / r[..., None], np.asarray(light["power"], float) / (4 * np.pi * r[..., None] ** 2)
        else:
            l = np.broadcast_to(np.asarray(light["direction"], float), x.shape)
            l, r, li = l / np.linalg.norm(l, axis=-1, keepdims=True), np.inf, np.asarray(light["irradiance"], float)
        ts, _ = _hits(x + 1e-6 * l, l, shapes)
        lit = ts >= r - 2e-6
        img += rho / np.pi * li * (np.maximum(0, (n * l).sum(-1)) * lit)[..., None]
    return np.where((idx >= 0)[..., None], img, 0)


# ----------------------------------------------------------------------------- camera


CAM = {"eye": [0.3, 1.2, 4.0], "look_at": [0.1, 0.4, -0.2], "up": [0.1, 1, 0.05],
       "fov": 40, "width": 64, "height": 48}


def test_camera_ray_directions(mi):
    scene = mi.load_dict(jm.to_mitsuba({"camera": CAM, "shapes": [], "lights": []}))
    sensor = scene.sensors()[0]
    w, h = CAM["width"], CAM["height"]
    for x, y in [(0, 0), (w, 0), (0, h), (w, h), (10.3, 33.7), (w / 2, h / 2)]:
        ray, _ = sensor.sample_ray(0.0, 0.5, [x / w, y / h], [0.5, 0.5])
        eye, d = pinhole(CAM, np.array(x), np.array(y))
        np.testing.assert_allclose(np.array(ray.d), d, atol=1e-6)
        np.testing.assert_allclose(np.array(ray.o), eye, atol=1e-5)


def test_camera_image_matches_numpy_pinhole():
    eye = [0.3, 0.2, 5.0]
    doc = {
        "camera": {"eye": eye, "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 40,
                   "width": 64, "height": 48},
        "materials": {"r": {"rho": [0.9, 0.1, 0.1]}, "g": {"rho": [0.1, 0.9, 0.1]},
                      "b": {"rho": [0.1, 0.1, 0.9]}},
        "shapes": [{"type": "sphere", "center": [-1.2, 0.5, 0], "radius": 0.5, "material": "r"},
                   {"type": "sphere", "center": [0.8, -0.6, 0.3], "radius": 0.35, "material": "g"},
                   {"type": "sphere", "center": [0.2, 0.9, -1], "radius": 0.4, "material": "b"}],
        "lights": [{"type": "point", "position": eye, "power": 400}],
    }
    img, ref = jm.render(doc, variant=VARIANT), cast(doc)  # spp 1: pixel centres
    assert img.shape == (48, 64, 3) and img.dtype == np.float32
    assert (ref.max(-1) > 0).mean() > 0.05
    np.testing.assert_allclose(img, ref, atol=1e-4)
    assert np.abs(img - ref[::-1]).max() > 0.2 and np.abs(img - ref[:, ::-1]).max() > 0.2  # not symmetric


# ----------------------------------------------------------------------------- lights

DOWN = {"eye": [0, 5, 0], "look_at": [0, 0, 0], "up": [0, 0, -1], "fov": 20, "width": 5, "height": 5}
FLOOR = {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "f"}
RHO = np.array([0.8, 0.5, 0.3])


def _floor_doc(lights):
    return {"camera": DOWN, "materials": {"f": {"rho": RHO.tolist()}}, "shapes": [FLOOR],
            "lights": lights}


def test_point_light_intensity():
    h, power = 2.0, np.array([100.0, 50.0, 25.0])
    img = jm.render(_floor_doc([{"type": "point", "position": [0, h, 0], "power": power.tolist()}]))
    np.testing.assert_allclose(img[2, 2], RHO / np.pi * power / (4 * np.pi * h * h), rtol=1e-5)


def test_directional_light_irradiance_and_sign():
    e, direction = np.array([1.0, 0.9, 0.8]), [1, 2, 0.5]
    img = jm.render(_floor_doc([{"type": "directional", "direction": direction, "irradiance": e.tolist()}]))
    cos = 2 / np.linalg.norm(direction)
    np.testing.assert_allclose(img, np.broadcast_to(RHO / np.pi * e * cos, img.shape), rtol=1e-5)
    below = _floor_doc([{"type": "directional", "direction": [0, -1, 0], "irradiance": 1}])
    assert jm.render(below).max() == 0


def test_several_lights_sum_exactly():
    lights = [{"type": "point", "position": [0, 2, 0], "power": 100},
              {"type": "directional", "direction": [0, 1, 0], "irradiance": 0.5}]
    img = jm.render(_floor_doc(lights))
    np.testing.assert_allclose(img[2, 2], RHO / np.pi * (100 / (16 * np.pi) + 0.5), rtol=1e-5)


def test_plane_with_shadows_matches_numpy():
    """Two lights, hard shadows, and the infinite plane's stand-in rectangle (too large a
    rectangle gave float32 shadow acne; too small a one would cut off the horizon)."""
    doc = {"camera": {"eye": [0, 1, 4], "look_at": [0, 0.5, 0], "up": [0, 1, 0], "fov": 40,
                      "width": 64, "height": 48},
           "materials": {"f": {"rho": 0.7}, "r": {"rho": [0.6, 0.1, 0.1]}},
           "shapes": [FLOOR, {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "r"},
                      {"type": "sphere", "center": [0.6, 0.5, 0], "radius": 0.5, "material": "r"}],
           "lights": [{"type": "point", "position": [2, 4, 3], "power": 300},
                      {"type": "directional", "direction": [-1, 2, 1], "irradiance": [1, 0.95, 0.9]}]}
    img, ref = jm.render(doc, variant=VARIANT), cast(doc)
    assert (ref.max(-1) == 0).sum() > 100  # shadows and sky
    np.testing.assert_allclose(img, ref, atol=1e-4)


def test_glass_casts_hard_shadows():
    doc = _floor_doc([{"type": "point", "position": [0, 2, 0], "power": 100}])
    doc["materials"]["g"] = {"rho_r": 1, "rho_t": 1, "eta": 1.5}
    doc["shapes"] = [FLOOR, {"type": "sphere", "center": [0, 1, 0], "radius": 0.3, "material": "g"}]
    doc["camera"] = dict(DOWN, eye=[3, 4, 0], width=9, height=9)  # centre pixel: floor at origin
    for integrator in ("direct", "path"):
        img = jm.render(doc, integrator=integrator)
        assert img[4, 4].max() == 0 and img[0, 4].min() > 0


# ----------------------------------------------------------------------------- specular


def _quad(centre, normal, size, material):
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross([0, 1.0, 0], n)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    corner = np.asarray(centre, float) - size / 2 * (u + v)
    return {"type": "quad", "corner": corner.tolist(), "edge1": (size * u).tolist(),
            "edge2": (size * v).tolist(), "material": material}


AHEAD = {"eye": [0, 0, 0], "look_at": [0, 0, -1], "up": [0, 1, 0], "fov": 2, "width": 3, "height": 3}
MIRROR_A = _quad([0, 0, -2], [1, 0, 1], 0.5, "A")  # turns the view ray to +x


def test_mirror_reflectance_and_depth_offset():
    # camera -> mirror A -> mirror B -> background: 2 bounces
    doc = {"camera": AHEAD, "background": [0.5, 0.4, 0.3],
           "materials": {"A": {"rho_r": [0.9, 0.8, 0.7]}, "B": {"rho_r": 0.5}},
           "shapes": [MIRROR_A, _quad([2, 0, -2], [-1, 0, 0.3], 0.5, "B")], "lights": []}
    expect = np.array([0.9, 0.8, 0.7]) * 0.5 * np.array([0.5, 0.4, 0.3])
    assert jm.render(doc, max_depth=1).max() == 0
    for depth in (2, 3):
        np.testing.assert_allclose(jm.render(doc, max_depth=depth)[1, 1], expect, rtol=1e-5)
    # camera -> mirror -> diffuse lit by a point light at distance 1: 1 bounce
    doc = {"camera": AHEAD, "materials": {"A": {"rho_r": 0.7}, "d": {"rho": 0.6}},
           "shapes": [MIRROR_A, _quad([2, 0, -2], [-1, 0, 0], 1.0, "d")],
           "lights": [{"type": "point", "position": [1, 0, -2], "power": 10}]}
    assert jm.render(doc, max_depth=0).max() == 0
    for depth in (1, 2):
        img = jm.render(doc, max_depth=depth)
        np.testing.assert_allclose(img[1, 1], 0.7 * 0.6 / np.pi * 10 / (4 * np.pi), rtol=1e-5)


def test_glass_fresnel_at_normal_incidence():
    eta = 1.5
    f = ((eta - 1) / (eta + 1)) ** 2
    sphere = {"type": "sphere", "center": [0, 0, -3], "radius": 1, "material": "g"}
    black = _quad([0, 0, -5], [0, 0, 1], 4, "k")  # stops the transmitted light
    doc = {"camera": AHEAD, "background": 1.0, "render": {"sampler": "grid"},
           "materials": {"g": {"rho_r": 1, "rho_t": 1, "eta": eta}, "k": {}},
           "shapes": [sphere, black], "lights": []}
    # Mitsuba picks reflection with probability F; with the jitter-free grid sampler the
    # 1024 lobe choices are stratified, so the estimate is within 1/1024 of F.
    img = jm.render(doc, spp=1024, max_depth=1)
    np.testing.assert_allclose(img[1, 1], f, atol=1e-3)
    # 3 bounces add: enter, reflect off the back, leave
    img = jm.render(doc, spp=4096, max_depth=3)
    np.testing.assert_allclose(img[1, 1], f + (1 - f) ** 2 * f, atol=3e-3)


# ----------------------------------------------------------------------------- mapping details


def test_shape_normals(mi):
    shapes = [
        ({"type": "sphere", "center": [0.3, 0.2, -0.1], "radius": 0.7}, [0.3, 0.2, 5], [0, 0, -1], [0, 0, 1]),
        ({"type": "quad", "corner": [-1, -1, 1], "edge1": [2, 0.5, 0], "edge2": [0.3, 1.5, 0.2]},
         [0.15, 0, 5], [0, 0, -1], np.cross([2, 0.5, 0], [0.3, 1.5, 0.2])),
        ({"type": "triangle", "vertices": [[0, 0, 2], [1, 0, 2], [0, 1, 2.5]]}, [0.2, 0.2, 5], [0, 0, -1],
         [0, -1, 2]),
        ({"type": "plane", "point": [0, -3, 0], "normal": [0, 2, 0.1]}, [0, 0, 5], [0, -1, 0], [0, 2, 0.1]),
        ({"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": [[0, 2, 1]],
          "transform": {"rotate": [0, 0, 1, 90], "translate": [5, 0, 0]}}, [4.8, 0.2, 3], [0, 0, -1], [0, 0, -1]),
    ]
    for shape, o, d, n in shapes:
        doc = {"camera": CAM, "materials": {"m": {"rho": 0.5}}, "shapes": [dict(shape, material="m")]}
        si = mi.load_dict(jm.to_mitsuba(doc)).ray_intersect(mi.Ray3f(o, d))
        assert si.is_valid(), shape["type"]
        np.testing.assert_allclose(np.array(si.n), np.asarray(n, float) / np.linalg.norm(n), atol=1e-6)


def test_sampler_mapping():
    doc = {"camera": CAM, "render": {"spp": 4, "sampler": "grid", "seed": 7}}
    sampler = lambda **kw: jm.to_mitsuba(doc, **kw)["sensor"]["sampler"]  # noqa: E731
    assert sampler() == {"type": "stratified", "sample_count": 4, "seed": 7, "jitter": False}
    assert sampler(spp=9)["jitter"] is False  # grid takes 9
    assert sampler(spp=1) == {"type": "stratified", "sample_count": 1, "seed": 7, "jitter": False}  # center
    assert sampler(spp=5)["type"] == "independent"  # grid cannot take 5: default random
    doc["render"]["sampler"] = "stratified"
    assert sampler(seed=3) == {"type": "stratified", "sample_count": 4, "seed": 3, "jitter": True}


def test_integrator_and_depth_mapping():
    base = {"camera": CAM, "materials": {"m": {"rho_r": 0.5}, "d": {"rho": 0.5}}, "lights": []}
    mirror = dict(base, shapes=[{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "m"}])
    both = dict(base, shapes=mirror["shapes"] + [dict(FLOOR, material="d")])
    assert jm.to_mitsuba(mirror, max_depth=3)["integrator"] == {"type": "path", "max_depth": 4, "rr_depth": 5}
    assert jm.to_mitsuba(both, max_depth=3)["integrator"]["max_depth"] == 5
    assert jm.to_mitsuba(dict(both, shapes=both["shapes"][1:]))["integrator"]["type"] == "direct"
    assert len(jm.passes(dict(both, background=0.5, lights=[{"type": "point", "position": [0, 3, 0],
                                                             "power": 1}] * 2))) == 3


@pytest.mark.parametrize("change, field", [
    ({"materials": {"m": {"rho": 0.5, "rho_s": 0.2}}}, "materials.m.rho_s"),
    ({"materials": {"m": {"rho": 0.5, "rho_s": 0.2, "highlight": "blinn"}}}, "materials.m.rho_s"),
    ({"materials": {"m": {"rho_r": 1, "rho_t": 1, "eta": 1.5, "fresnel": "schlick"}}}, "materials.m.fresnel"),
    ({"materials": {"m": {"rho": 0.5, "rho_r": 0.2}}}, "materials.m.rho"),
    ({"materials": {"m": {"rho_t": 0.5}}}, "materials.m.rho_t"),
    ({"materials": {"m": {"rho": 0.5, "colour": 1}}}, "materials.m.colour"),
    ({"ambient": 0.1}, "ambient"),
    ({"background": 0.1}, "background"),
    ({"format": 2}, "format"),
    ({"materials": {"m": {"rho_s": {"texture": {"width": 2, "height": 2}}}}}, "materials.m.rho_s"),
    ({"materials": {"m": {"rho": {"texture": {"width": 2, "height": 2}, "gain": 2}}}}, "materials.m.rho.gain"),
    ({"materials": {"m": {"rho": {"texture": {"width": 2, "height": 2}}}}, "plane": True}, "materials.m.rho"),
])
def test_inexpressible_scenes_raise(change, field):
    doc = {"camera": CAM, "materials": {"m": {"rho": 0.5}},
           "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "m"}]}
    if change.pop("plane", False):  # a textured plane: no texture coordinates
        doc["shapes"] = [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "m"}]
    doc.update(change)
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        jm.to_mitsuba(doc)


# ----------------------------------------------------------------------------- area lights


def _lamp_doc(edges, **light):
    """A camera under a unit quad at height 2, looking up at it; the quad an area light."""
    cam = {"eye": [0.1, 0, 0.05], "look_at": [0.1, 2, 0.05], "up": [0, 0, 1], "fov": 20, "width": 5, "height": 5}
    quad = {"type": "quad", "corner": [-0.5, 2, -0.5], "edge1": edges[0], "edge2": edges[1], "material": "lamp"}
    return {"camera": cam, "materials": {"lamp": {}}, "shapes": [quad],
            "lights": [{"type": "area", "shape": 0, "radiance": [2, 3, 1.5], **light}]}


def test_area_light_is_an_area_emitter_seen_from_its_front_only():
    front = jm.render(_lamp_doc(([1, 0, 0], [0, 0, 1])))  # cross(edge1, edge2) points down, to the camera
    np.testing.assert_allclose(front, np.broadcast_to([2, 3, 1.5], front.shape), rtol=1e-6)
    assert jm.render(_lamp_doc(([0, 0, 1], [1, 0, 0]))).max() == 0


@pytest.mark.parametrize("light, field", [({"two_sided": True}, "lights[0].two_sided"),
                                          ({"shape": 3}, "lights[0].shape"), ({"gain": 1}, "lights[0].gain")])
def test_inexpressible_area_lights_raise(light, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.").replace("[", r"\[").replace("]", r"\]")):
        jm.to_mitsuba(_lamp_doc(([1, 0, 0], [0, 0, 1]), **light))


# ----------------------------------------------------------------------------- obj shapes


def test_an_obj_shape_becomes_one_mesh_per_material(tmp_path):
    (tmp_path / "a.mtl").write_text("newmtl red\nKd 1 0 0\nnewmtl shiny\nKd 0.1\nKs 0.5\nNs 9\n")
    (tmp_path / "a.obj").write_text("mtllib a.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 1\n"
                                    "f 1 2 3\nusemtl red\nf 1/1 3/2 4/1\nf 1/1 2/1 3/2\n")
    doc = {"camera": CAM, "materials": {"shiny": {"rho": 0.3}},
           "shapes": [{"type": "obj", "file": "a.obj", "transform": {"scale": 2}}], "lights": []}
    out = jm.expand_obj(doc, str(tmp_path))
    assert [s["material"] for s in out["shapes"]] == ["red", "default"]
    red = out["shapes"][0]
    assert red["faces"] == [[0, 1, 2], [3, 4, 5]] and red["transform"] == {"scale": 2}
    np.testing.assert_array_equal(red["vertices"], [[0, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0], [1, 0, 0], [1, 1, 0]])
    np.testing.assert_array_equal(red["uv"], [[0, 0], [1, 1], [0, 0], [0, 0], [0, 0], [1, 1]])
    assert "uv" not in out["shapes"][1]
    assert out["materials"]["red"]["rho"] == [1, 0, 0] and out["materials"]["default"] == {"rho": 0.8}
    assert out["materials"]["shiny"] == {"rho": 0.3}  # the document's own entry wins
    assert jm.expand_obj(out, str(tmp_path)) is out  # nothing left to expand
    with pytest.raises(ValueError, match=r"shapes\[0\]\.smooth"):
        jm.expand_obj(dict(doc, shapes=[{"type": "obj", "file": "a.obj", "smooth": True}]), str(tmp_path))
    (tmp_path / "a.mtl").write_text("newmtl red\nKe 1 1 1\n")  # an emitter: an area light on its mesh
    lit = jm.expand_obj(doc, str(tmp_path))
    assert lit["lights"][-1] == {"type": "area", "shape": 0, "radiance": [1.0, 1.0, 1.0], "samples": 16}
