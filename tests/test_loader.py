"""The scene loader: defaults, comments, and one test per error path (each message names the file,
the field path and the problem), plus a property test on random and mutated documents."""

import copy
import json
import math
import os

import hypothesis.strategies as st
import jax
import numpy as np
import pytest
import trimesh
from hypothesis import example, HealthCheck, given, settings

import jaxrt
from jaxrt._render import parameters

DELETE = object()

VALID = {
    "_comment": "every shape type, both light types and every material field",
    "format": 1,
    "camera": {"eye": [0, 1, 4], "look_at": [0, 0.5, 0], "up": [0, 1, 0], "fov": 40, "width": 8, "height": 6,
               "_note": "comments are allowed at any level"},
    "render": {"spp": 4, "sampler": "stratified", "seed": 0, "max_depth": 4},
    "background": [0.0, 0.1, 0.2],
    "ambient": 0.05,
    "materials": {
        "floor": {"rho": [0.7, 0.7, 0.7], "rho_r": 0.2},
        "plastic": {"rho": [0.6, 0.1, 0.1], "rho_s": 0.5, "p": 40},
        "glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5},
        "lacquer": {"rho": 0.3, "rho_r": 1, "eta": 1.4, "fresnel": "schlick"},
        "_unused": "a comment in the materials table",
    },
    "shapes": [
        {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
        {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "plastic"},
        {"type": "sphere", "center": [0.6, 0.5, 0], "radius": 0.5, "material": "glass"},
        {"type": "quad", "corner": [-2, 0, -2], "edge1": [4, 0, 0], "edge2": [0, 2.5, 0], "material": "lacquer"},
        {"type": "triangle", "vertices": [[1.2, 0, -1], [2.0, 0, -1], [1.6, 1.0, -1]], "material": "plastic"},
        {"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
         "faces": [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
         "transform": {"scale": 0.6, "rotate": [0, 1, 0, 30], "translate": [-1.6, 0, -0.8]}, "smooth": True,
         "material": "plastic"},
        {"type": "mesh", "file": "tet.obj", "transform": {"matrix": [[0.5, 0, 0, 1.3], [0, 0.5, 0, 0],
                                                                      [0, 0, 0.5, 0.8], [0, 0, 0, 1]]},
         "material": "floor"},
    ],
    "lights": [
        {"type": "point", "position": [2, 4, 3], "power": 300},
        {"type": "directional", "direction": [-1, 2, 1], "irradiance": [1.0, 0.95, 0.9]},
    ],
}


def _write_mesh(folder):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    trimesh.Trimesh(v, f, process=False).export(folder / "tet.obj")
    # textures that are not: a PNG that is text, an EXR with a negative texel
    (folder / "text.png").write_text("not an image")
    neg = np.ones((2, 3, 3), np.float32)
    neg[1, 2, 0] = -0.5
    jaxrt.save_image(folder / "neg.exr", neg)


@pytest.fixture
def scene_dir(tmp_path):
    _write_mesh(tmp_path)
    return tmp_path


def mutated(path, value):
    d = copy.deepcopy(VALID)
    *head, last = path
    target = d
    for k in head:
        target = target[k]
    if value is DELETE:
        del target[last]
    else:
        target[last] = value
    return d


def load_error(scene_dir, d, name="scene.json"):
    p = scene_dir / name
    p.write_text(json.dumps(d))
    with pytest.raises(jaxrt.SceneError) as e:
        jaxrt.load_scene(p)
    err = e.value
    assert err.file == str(p)
    assert str(err) == f"{p}: {err.field}: {err.problem}"
    assert "\n" not in str(err)
    return err


# --- the valid document ------------------------------------------------------------------------

def test_valid_document_loads_with_everything(scene_dir):
    p = scene_dir / "scene.json"
    p.write_text(json.dumps(VALID))
    s = jaxrt.load_scene(p)
    assert s.file == str(p)
    assert s.materials == ("floor", "plastic", "glass", "lacquer")
    assert s.fresnel == ("none", "none", "exact", "schlick")
    assert s.geometry.spheres.count == 2 and s.geometry.planes.count == 1
    assert s.geometry.patches.count == 1 + 1 + 4 + 4
    assert s.settings == jaxrt._scene.Settings(spp=4, sampler="stratified", seed=0, max_depth=4,
                                               epsilon=s.settings.epsilon)
    params = parameters(s)
    np.testing.assert_array_equal(params["plastic.rho"], [0.6, 0.1, 0.1])
    np.testing.assert_array_equal(params["floor.rho_r"], [0.2, 0.2, 0.2])  # a number means [x, x, x]
    np.testing.assert_array_equal(params["lights[0].power"], [300, 300, 300])
    np.testing.assert_array_equal(params["lights[1].irradiance"], [1.0, 0.95, 0.9])
    np.testing.assert_array_equal(params["ambient"], [0.05] * 3)
    assert float(params["glass.eta"]) == 1.5 and float(params["plastic.p"]) == 40
    assert set(params) == {"ambient", "background", "lights[0].power", "lights[1].irradiance"} | {
        f"{m}.{f}" for m in s.materials for f in ("rho", "rho_s", "p", "rho_r", "rho_t", "eta")}
    np.testing.assert_allclose(np.asarray(s.lights.arrays[1].direction), np.array([-1, 2, 1]) / math.sqrt(6), atol=1e-15)


def test_defaults():
    s = jaxrt.scene_from_dict({"camera": VALID["camera"], "materials": {"m": {}},
                               "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "m"}]})
    p = parameters(s)
    for f, want in (("rho", 0), ("rho_s", 0), ("p", 1), ("rho_r", 0), ("rho_t", 0), ("eta", 1)):
        np.testing.assert_array_equal(p[f"m.{f}"], np.broadcast_to(want, np.shape(p[f"m.{f}"])))
    np.testing.assert_array_equal(p["ambient"], 0)
    np.testing.assert_array_equal(p["background"], 0)
    assert s.fresnel == ("none",)
    assert (s.settings.spp, s.settings.sampler, s.settings.seed, s.settings.max_depth) == (1, "center", 0, 4)
    s = jaxrt.scene_from_dict({"camera": VALID["camera"]})  # no materials, shapes or lights at all
    assert s.materials == () and s.lights.count == 0
    img = np.asarray(jaxrt.render(s, {"background": [0.1, 0.2, 0.3]}))
    np.testing.assert_array_equal(img, np.broadcast_to([0.1, 0.2, 0.3], (6, 8, 3)))
    # fresnel follows the key eta, not its value
    s = jaxrt.scene_from_dict({"camera": VALID["camera"], "materials": {"a": {"eta": 1}, "b": {"eta": 1.5,
                                                                                           "fresnel": "none"}}})
    assert s.fresnel == ("exact", "none")


def test_comment_keys_are_ignored_everywhere():
    d = copy.deepcopy(VALID)
    d["_x"] = {"anything": [1, 2]}
    d["render"]["_why"] = 1
    d["materials"]["floor"]["_tint"] = "blue"
    d["shapes"][1]["_about"] = None
    d["shapes"][5]["transform"]["_t"] = 0
    d["lights"][0]["_l"] = True
    a = jaxrt.scene_from_dict(d, base_dir=_tmp_mesh_dir())
    b = jaxrt.scene_from_dict(VALID, base_dir=_tmp_mesh_dir())
    assert a.settings == b.settings and a.materials == b.materials
    for k in b.params:
        np.testing.assert_array_equal(a.params[k], b.params[k])


def test_format_1_may_be_given_as_1_0_or_left_out():
    for fmt in (1, 1.0, DELETE):
        d = mutated(("format",), fmt)
        assert jaxrt.scene_from_dict(d, base_dir=_tmp_mesh_dir()).materials[0] == "floor"


# --- file-level errors --------------------------------------------------------------------------

def test_missing_file(tmp_path):
    with pytest.raises(jaxrt.SceneError) as e:
        jaxrt.load_scene(tmp_path / "nope.json")
    assert e.value.field == "<file>" and "cannot read" in e.value.problem and "nope.json" in str(e.value)


@pytest.mark.parametrize("text,problem", [("{\"camera\": ", "invalid JSON"), ("", "invalid JSON"),
                                          (b"\xff\xfe{}", "not UTF-8"), ("[" * 100000, "invalid JSON")],
                         ids=["truncated", "empty", "latin1", "deep"])
def test_unreadable_contents(tmp_path, text, problem):
    p = tmp_path / "bad.json"
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(jaxrt.SceneError) as e:
        jaxrt.load_scene(p)
    assert e.value.field == "<file>" and problem in e.value.problem and str(p) in str(e.value)


# --- one test per error path ---------------------------------------------------------------------

CAM = ("camera",)
ERRORS = [
    # top level
    ((), ["not", "an", "object"], "<root>", "expected an object"),
    (("colour",), 1, "colour", "unknown field"),
    (("format",), 2, "format", "unsupported format 2"),
    (("format",), "1", "format", "expected an integer"),
    (("format",), 1.5, "format", "expected an integer"),
    (("camera",), DELETE, "camera", "missing required field"),
    (("ambient",), -0.1, "ambient", "must be >= 0"),
    (("ambient",), [0.1, 0.2], "ambient", "list of 3 numbers"),
    (("background",), [0.1, -0.2, 0], "background[1]", "must be >= 0"),
    (("background",), "black", "background", "expected a number"),
    (("background",), [0, float("nan"), 0], "background[1]", "finite"),
    (("ambient",), True, "ambient", "expected a number"),
    # camera
    (CAM, [0, 0, 0], "camera", "expected an object"),
    (CAM + ("zoom",), 2, "camera.zoom", "unknown field"),
    *[(CAM + (k,), DELETE, f"camera.{k}", "missing required field")
      for k in ("eye", "look_at", "up", "fov", "width", "height")],
    (CAM + ("eye",), [0, 1], "camera.eye", "list of 3 numbers"),
    (CAM + ("eye",), [0, "1", 4], "camera.eye[1]", "expected a number"),
    (CAM + ("eye",), [0, float("inf"), 4], "camera.eye[1]", "finite"),
    (CAM + ("look_at",), [0, 1, 4], "camera.look_at", "must differ from camera.eye"),
    (CAM + ("up",), [0, 0, 0], "camera.up", "zero vector"),
    (CAM + ("up",), [0, -0.5, -4], "camera.up", "parallel"),
    (CAM + ("fov",), 0, "camera.fov", "must be > 0"),
    (CAM + ("fov",), 180, "camera.fov", "must be < 180"),
    (CAM + ("fov",), "wide", "camera.fov", "expected a number"),
    (CAM + ("width",), 0, "camera.width", "must be >= 1"),
    (CAM + ("height",), 2.5, "camera.height", "expected an integer"),
    (CAM + ("width",), True, "camera.width", "expected an integer"),
    # render
    (("render",), 4, "render", "expected an object"),
    (("render", "samples"), 4, "render.samples", "unknown field"),
    (("render", "spp"), 0, "render.spp", "must be >= 1"),
    (("render", "spp"), 2, "render.sampler", "perfect square"),
    (("render", "sampler"), "center", "render.sampler", "exactly 1 sample"),
    (("render", "sampler"), "sobol", "render.sampler", "must be one of"),
    (("render", "seed"), -1, "render.seed", "must be >= 0"),
    (("render", "seed"), 0.5, "render.seed", "expected an integer"),
    (("render", "max_depth"), -1, "render.max_depth", "must be >= 0"),
    (("render", "epsilon"), 0, "render.epsilon", "must be > 0"),
    (("render", "epsilon"), "small", "render.epsilon", "expected a number"),
    # materials
    (("materials",), [], "materials", "expected an object"),
    (("materials", "a]b"), {}, "materials.a]b", "must be non-empty"),
    (("materials", "x[0]"), {}, "materials.x[0]", "must be non-empty"),
    (("materials", "floor"), 0.5, "materials.floor", "expected an object"),
    (("materials", "floor", "albedo"), 0.5, "materials.floor.albedo", "unknown field"),
    (("materials", "floor", "rho"), -0.5, "materials.floor.rho", "must be >= 0"),
    (("materials", "floor", "rho_s"), [1, 1], "materials.floor.rho_s", "list of 3 numbers"),
    (("materials", "floor", "rho_r"), [1, -1, 1], "materials.floor.rho_r[1]", "must be >= 0"),
    (("materials", "glass", "rho_t"), "clear", "materials.glass.rho_t", "expected a number"),
    (("materials", "plastic", "p"), 0, "materials.plastic.p", "must be > 0"),
    (("materials", "plastic", "p"), -3, "materials.plastic.p", "must be > 0"),
    (("materials", "plastic", "p"), [40, 40, 40], "materials.plastic.p", "expected a number"),
    (("materials", "glass", "eta"), 0, "materials.glass.eta", "must be > 0"),
    (("materials", "glass", "eta"), -1.5, "materials.glass.eta", "must be > 0"),
    (("materials", "glass", "fresnel"), "fast", "materials.glass.fresnel", "must be one of"),
    (("materials", "glass", "fresnel"), 1, "materials.glass.fresnel", "expected a string"),
    # shapes
    (("shapes",), {}, "shapes", "expected a list"),
    (("shapes", 1), "sphere", "shapes[1]", "expected an object"),
    (("shapes", 1, "type"), DELETE, "shapes[1].type", "missing required field"),
    (("shapes", 1, "type"), "cube", "shapes[1].type", "must be one of"),
    (("shapes", 1, "type"), 3, "shapes[1].type", "expected a string"),
    (("shapes", 1, "material"), DELETE, "shapes[1].material", "missing required field"),
    (("shapes", 1, "material"), "steel", "shapes[1].material", "unknown material 'steel'"),
    (("shapes", 1, "material"), 0, "shapes[1].material", "expected a string"),
    (("shapes", 1, "material"), "_unused", "shapes[1].material", "unknown material"),
    (("shapes", 1, "colour"), 1, "shapes[1].colour", "unknown field"),
    (("shapes", 1, "normal"), [0, 1, 0], "shapes[1].normal", "unknown field"),  # a plane's field on a sphere
    (("shapes", 1, "radius"), 0, "shapes[1].radius", "must be > 0"),
    (("shapes", 1, "radius"), -0.5, "shapes[1].radius", "must be > 0"),
    (("shapes", 1, "radius"), DELETE, "shapes[1].radius", "missing required field"),
    (("shapes", 1, "center"), [0, 0], "shapes[1].center", "list of 3 numbers"),
    (("shapes", 1, "center"), DELETE, "shapes[1].center", "missing required field"),
    (("shapes", 0, "normal"), [0, 0, 0], "shapes[0].normal", "zero vector"),
    (("shapes", 0, "point"), DELETE, "shapes[0].point", "missing required field"),
    (("shapes", 3, "edge2"), [8, 0, 0], "shapes[3]", "degenerate quad"),
    (("shapes", 3, "edge2"), [0, 0, 0], "shapes[3]", "degenerate quad"),
    (("shapes", 3, "edge1"), DELETE, "shapes[3].edge1", "missing required field"),
    (("shapes", 3, "corner"), [0, 0, None], "shapes[3].corner[2]", "expected a number"),
    (("shapes", 4, "vertices"), [[0, 0, 0], [1, 0, 0]], "shapes[4].vertices", "three points"),
    (("shapes", 4, "vertices"), [[0, 0, 0], [1, 0, 0], [2, 0, 0]], "shapes[4]", "degenerate triangle"),
    (("shapes", 4, "vertices"), [[0, 0, 0], [1, 0, 0], [2, 0]], "shapes[4].vertices[2]", "list of 3 numbers"),
    (("shapes", 5, "faces"), [[0, 1, 9]], "shapes[5].faces", "out of range"),
    (("shapes", 5, "smooth"), "yes", "shapes[5].smooth", "true or false"),
    (("shapes", 5, "transform", "rotate"), [0, 1, 0], "shapes[5].transform.rotate", "4 numbers"),
    (("shapes", 6, "file"), "missing.obj", "shapes[6].file", "not found"),
    (("shapes", 6, "transform", "matrix"), [[1, 0, 0, 0]] * 4, "shapes[6].transform.matrix", "last row"),
    # lights
    (("lights",), {"type": "point"}, "lights", "expected a list"),
    (("lights", 0), [2, 4, 3], "lights[0]", "expected an object"),
    (("lights", 0, "type"), DELETE, "lights[0].type", "missing required field"),
    (("lights", 0, "type"), "spot", "lights[0].type", "must be one of"),
    (("lights", 0, "power"), DELETE, "lights[0].power", "missing required field"),
    (("lights", 0, "power"), -300, "lights[0].power", "must be >= 0"),
    (("lights", 0, "position"), DELETE, "lights[0].position", "missing required field"),
    (("lights", 0, "irradiance"), 1, "lights[0].irradiance", "unknown field"),
    (("lights", 0, "direction"), [0, 1, 0], "lights[0].direction", "unknown field"),
    (("lights", 1, "direction"), [0, 0, 0], "lights[1].direction", "zero vector"),
    (("lights", 1, "irradiance"), DELETE, "lights[1].irradiance", "missing required field"),
    (("lights", 1, "irradiance"), [1, 1, -1], "lights[1].irradiance[2]", "must be >= 0"),
    (("lights", 1, "power"), 1, "lights[1].power", "unknown field"),
    # values beyond the float range
    (("shapes", 1, "radius"), 10**400, "shapes[1].radius", "finite"),
    (("shapes", 5, "vertices", 1, 0), 10**400, "shapes[5].vertices[1][0]", "finite"),
    (("shapes", 5, "vertices", 1, 0), "1", "shapes[5].vertices[1][0]", "expected a number"),
    (("shapes", 1), {"type": "sphere", "center": [1e308, 0, 0], "radius": 1e308, "material": "glass"}, "shapes[1]",
     "overflow"),
    (CAM, {**VALID["camera"], "eye": [1e308, 0, 0], "look_at": [-1e308, 0, 0]}, "camera.look_at", "overflow"),
    (("shapes", 3), {"type": "quad", "corner": [1e308, 0, 0], "edge1": [1e308, 0, 0], "edge2": [0, 1, 0],
                     "material": "glass"}, "shapes[3]", "overflow"),
    (("shapes", 4, "vertices"), [[-1e308, 0, 0], [1e308, 0, 0], [0, 1, 0]], "shapes[4]", "overflow"),
    # textures (the format's "Textures")
    (("materials", "lacquer", "rho"), {"texture": "missing.png"}, "materials.lacquer.rho.texture", "no such file"),
    (("materials", "lacquer", "rho"), {"texture": "wood.jpg"}, "materials.lacquer.rho.texture",
     "unsupported texture type '.jpg'"),
    (("materials", "lacquer", "rho"), {"texture": "text.png"}, "materials.lacquer.rho.texture", "cannot read"),
    (("materials", "lacquer", "rho"), {"texture": "neg.exr"}, "materials.lacquer.rho.texture",
     "texel at row 1, column 2 (channel 0) is -0.5"),
    (("materials", "lacquer", "rho"), {"texture": 3}, "materials.lacquer.rho.texture", "expected an image file name"),
    (("materials", "lacquer", "rho"), {"texture": {"width": 0, "height": 2}}, "materials.lacquer.rho.texture.width",
     "must be >= 1"),
    (("materials", "lacquer", "rho"), {"texture": {"width": 2, "height": 2, "value": -1}},
     "materials.lacquer.rho.texture.value", "must be >= 0"),
    (("materials", "lacquer", "rho"), {"texture": {"width": 2, "height": 2, "colour": 1}},
     "materials.lacquer.rho.texture.colour", "unknown field"),
    (("materials", "lacquer", "rho"), {"texture": {"width": 10**5, "height": 10**5}}, "materials.lacquer.rho.texture",
     "more than this renderer holds"),
    (("materials", "lacquer", "rho"), {"texture": {"width": 2, "height": 2}, "scale": [1, -1, 1]},
     "materials.lacquer.rho.scale[1]", "must be >= 0"),
    (("materials", "lacquer", "rho"), {"texture": {"width": 2, "height": 2}, "wrap": "clamp"},
     "materials.lacquer.rho.wrap", "unknown field"),
    (("materials", "lacquer", "rho"), {"scale": 2}, "materials.lacquer.rho.texture", "missing required field"),
    (("materials", "floor", "rho"), {"texture": {"width": 2, "height": 2}}, "shapes[0]",
     "a plane has no texture coordinates (use a quad)"),
    (("materials", "plastic", "rho_s"), {"texture": {"width": 2, "height": 2}}, "shapes[5]",
     "material 'plastic' is textured but the mesh has no texture coordinates"),
    (("shapes", 5, "uv"), [[0, 0]], "shapes[5].uv", "expected one [u, v] per vertex (4), got 1"),
    (("shapes", 4, "uv"), [[0, 0], [1, 0]], "shapes[4].uv", "expected three [u, v] pairs"),
    (("shapes", 4, "uv"), [[0, 0], [1, 0], [0, "1"]], "shapes[4].uv[2][1]", "expected a number"),
]


def _id(case):
    path, value, field, _ = case
    return f"{field}={'DELETE' if value is DELETE else repr(value)[:20]}"


@pytest.mark.parametrize("path,value,field,problem", ERRORS, ids=[_id(c) for c in ERRORS])
def test_error_names_file_field_and_problem(scene_dir, path, value, field, problem):
    d = value if path == () else mutated(path, value)
    err = load_error(scene_dir, d)
    assert err.field == field, str(err)
    assert problem in err.problem, str(err)


# mesh cases beyond VALID's two meshes (test_meshes.py checks each of these messages in detail)
_TRI = {"type": "mesh", "vertices": [[1, 0, 0], [0, 1, 0], [1, 1, 1]], "faces": [[0, 1, 2]], "material": "floor"}
MESH_CASES = [
    {**_TRI, "file": "tet.obj"},
    {k: v for k, v in _TRI.items() if k != "faces"},
    {**_TRI, "vertices": [[0, 0, 0], [1, 0, 0], [0, 0, 10**400]]},
    {**_TRI, "faces": []},
    {**_TRI, "faces": [[0, 1, -1]]},
    {**_TRI, "faces": [[0, 1, 2.5]]},
    {**_TRI, "faces": [[0, 1, 2**70]]},
    {**_TRI, "vertices": 1},
    {**_TRI, "transform": {"matrix": np.eye(4).tolist(), "scale": 2}},
    {**_TRI, "transform": {"matrix": np.eye(4)[:3].tolist()}},
    {**_TRI, "transform": {"matrix": np.diag([1, 1, 0, 1.0]).tolist()}},
    {**_TRI, "transform": {"scale": 0}},
    {**_TRI, "transform": {"rotate": [0, 0, 0, 5]}},
    {**_TRI, "transform": {"scale": 1e308, "translate": [1e308, 0, 0]}},
    {**_TRI, "faces": [[0, 1]]},
    {**_TRI, "vertices": [[0, 0, 0], [1, 0, 0], [0, float("nan"), 0]]},
    {**_TRI, "vertices": [[-1e308, 0, 0], [1e308, 0, 0], [0, 1, 0]]},
    {"type": "mesh", "file": "tet.obj", "material": "floor", "transform": {"scale": 1e308}},
    {"type": "mesh", "file": "tet.txt", "material": "floor"},
    {"type": "mesh", "file": "garbage.ply", "material": "floor"},
    {"type": "mesh", "file": "empty.obj", "material": "floor"},
    {"type": "mesh", "file": "points.ply", "material": "floor"},
    {"type": "obj", "file": "tet.obj", "light_samples": 5},
]


def test_every_raise_in_the_loader_is_reached(scene_dir):
    """Run every error case above under a line tracer: each ``raise`` of the loader modules must run."""
    import inspect
    import sys

    from jaxrt import _scene, _texture, _validate
    from jaxrt.geometry import _mesh

    (scene_dir / "garbage.ply").write_text("not a mesh")
    (scene_dir / "empty.obj").write_text("# nothing")
    trimesh.PointCloud([[0, 0, 0], [1, 0, 0]]).export(scene_dir / "points.ply")
    files = {inspect.getsourcefile(m): m for m in (_scene, _validate, _mesh, _texture)}
    hit = set()

    def tracer(frame, event, arg):
        if frame.f_code.co_filename in files:
            hit.add((frame.f_code.co_filename, frame.f_lineno))
            return tracer
        return None

    docs = [v if p == () else mutated(p, v) for p, v, _, _ in ERRORS]
    docs += [mutated(("shapes", 1), shape) for shape in MESH_CASES]
    sys.settrace(tracer)
    try:
        for d in docs:
            (scene_dir / "s.json").write_text(json.dumps(d))
            try:
                jaxrt.load_scene(scene_dir / "s.json")
            except jaxrt.SceneError:
                pass
        for text in (b"{", b"\xff", b"[" * 100000):
            (scene_dir / "t.json").write_bytes(text)
            try:
                jaxrt.load_scene(scene_dir / "t.json")
            except jaxrt.SceneError:
                pass
        try:
            jaxrt.load_scene(scene_dir / "none.json")
        except jaxrt.SceneError:
            pass
        for d in ({"camera": VALID["camera"], "materials": {1: {}}}, {"camera": {**VALID["camera"], 2: 0}}):
            try:
                jaxrt.scene_from_dict(d, base_dir=scene_dir)
            except jaxrt.SceneError:
                pass
    finally:
        sys.settrace(None)
    missed = []
    for path in files:
        lines = open(path).read().splitlines()
        for no, line in enumerate(lines, 1):
            defensive = "# defensive" in lines[no - 2] or "unreachable" in line
            if line.strip().startswith("raise") and (path, no) not in hit and not defensive:
                missed.append(f"{os.path.basename(path)}:{no}: {line.strip()}")
    assert not missed, "error paths no test reaches:\n" + "\n".join(missed)


def test_non_string_keys_from_python_dicts():
    with pytest.raises(jaxrt.SceneError) as e:
        jaxrt.scene_from_dict({"camera": VALID["camera"], "materials": {1: {}}})
    assert e.value.field == "materials" and "strings" in e.value.problem
    with pytest.raises(jaxrt.SceneError) as e:
        jaxrt.scene_from_dict({"camera": {**VALID["camera"], 2: 0}})
    assert e.value.field == "camera" and "strings" in e.value.problem


def test_extreme_but_finite_inputs_load_with_finite_derived_values():
    """Tiny and huge direction vectors normalize exactly; a huge scene gets a finite epsilon."""
    d = copy.deepcopy(VALID)
    d["camera"]["up"] = [0, 1e-320, 0]
    d["shapes"][0]["normal"] = [0, 1e308, 1e308]
    d["lights"][1]["direction"] = [-1e-310, 2e-310, 1e-310]
    d["shapes"][5]["transform"]["rotate"] = [0, 1e-315, 0, 30]
    s = jaxrt.scene_from_dict(d, base_dir=_tmp_mesh_dir())
    np.testing.assert_allclose(np.asarray(s.camera.up), [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(np.asarray(s.geometry.planes.normal[0]), [0, 2**-0.5, 2**-0.5], atol=1e-15)
    np.testing.assert_allclose(np.asarray(s.lights.arrays[1].direction), np.array([-1, 2, 1]) / math.sqrt(6), atol=1e-15)
    ref = jaxrt.scene_from_dict(VALID, base_dir=_tmp_mesh_dir())
    np.testing.assert_allclose(np.asarray(s.geometry.patches.v0), np.asarray(ref.geometry.patches.v0), atol=1e-15)
    big = {"camera": {**VALID["camera"], "eye": [1e307, 1e307, 1e307], "look_at": [-1e307, -1e307, 0]},
           "materials": {"m": {}}, "shapes": [{"type": "sphere", "center": [-1e307] * 3, "radius": 1e306,
                                               "material": "m"}]}
    s = jaxrt.scene_from_dict(big)
    assert math.isfinite(s.settings.epsilon) and s.settings.epsilon > 0
    assert s.settings.epsilon == pytest.approx(1e-4 * math.sqrt(3) * 2.1e307, rel=1e-12)


# --- property test -------------------------------------------------------------------------------

_MESH_DIR = []


def _tmp_mesh_dir():
    """One folder with the mesh file, shared by the hypothesis examples (not function-scoped)."""
    if not _MESH_DIR:
        import pathlib
        import tempfile

        folder = pathlib.Path(tempfile.mkdtemp(prefix="jaxrt-loader-"))
        _write_mesh(folder)
        _MESH_DIR.append(folder)
    return _MESH_DIR[0]


scalars = (st.none() | st.booleans() | st.integers(-3, 5) | st.integers() | st.sampled_from([10**400, -10**400])
           | st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from([0.0, -0.0, 1e-320, 1e308, 0.5])
           | st.text(max_size=6) | st.sampled_from(["sphere", "plane", "quad", "triangle", "mesh", "point",
                                                     "directional", "floor", "grid", "exact", "tet.obj", "_c"]))
json_values = st.recursive(scalars, lambda kids: st.lists(kids, max_size=5) | st.dictionaries(
    st.text(max_size=6) | st.sampled_from(["type", "material", "_x", "rho"]), kids, max_size=4), max_leaves=12)


def _paths(node, prefix=()):
    """Every position in the document: (container path, key)."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append((prefix, k))
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.append((prefix, i))
            out += _paths(v, prefix + (i,))
    return out


def _containers(node, prefix=()):
    out = [prefix] if isinstance(node, (dict, list)) else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _containers(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _containers(v, prefix + (i,))
    return out


def _get(d, path):
    for k in path:
        d = d[k]
    return d


@st.composite
def mutated_documents(draw):
    d = copy.deepcopy(VALID)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["delete", "replace", "replace", "add", "swap"]))
        if op in ("delete", "replace", "swap"):
            paths = _paths(d)
            if not paths:
                break
            parent, key = draw(st.sampled_from(paths))
            container = _get(d, parent)
            if op == "delete":
                del container[key]
            elif op == "replace":
                container[key] = draw(json_values)
            else:  # a valid value from elsewhere in the document: wrong in type or meaning, rarely in form
                other_parent, other_key = draw(st.sampled_from(paths))
                container[key] = copy.deepcopy(_get(d, other_parent)[other_key])
        else:
            parent = draw(st.sampled_from(_containers(d)))
            container = _get(d, parent)
            if isinstance(container, dict):
                container[draw(st.text(max_size=6))] = draw(json_values)
            else:
                container.append(draw(json_values))
    return d


def _check_outcome(d):
    try:
        s = jaxrt.scene_from_dict(d, base_dir=_tmp_mesh_dir(), file="fuzz.json")
    except jaxrt.SceneError as e:
        assert isinstance(e.field, str) and e.field and e.problem
        assert str(e) == f"fuzz.json: {e.field}: {e.problem}" and "\n" not in str(e)
        return None
    # whatever loads is usable: every derived number is finite
    for leaf in [*s.params.values(), s.camera.eye, s.camera.look_at, s.camera.up, *jax.tree.leaves(s.lights)]:
        assert np.all(np.isfinite(np.asarray(leaf)))
    for g in (s.geometry.spheres, s.geometry.planes, s.geometry.patches):
        if g is not None:
            for leaf in (g.center, g.radius) if hasattr(g, "radius") else (
                    (g.point, g.normal) if hasattr(g, "point") else (g.v0, g.e1, g.e2, g.normals)):
                assert np.all(np.isfinite(np.asarray(leaf)))
    assert math.isfinite(s.settings.epsilon) and s.settings.epsilon > 0
    return s


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_documents())
def test_mutated_documents_load_or_raise_scene_error(d):
    _check_outcome(d)


@settings(max_examples=100, deadline=None)
@given(json_values)
@example({"\n": None})  # a field named by a newline: the message stays one line (found by this test)
def test_random_json_values_raise_scene_error(value):
    assert _check_outcome(value) is None or isinstance(value, dict)


@settings(max_examples=50, deadline=None)
@given(st.data())
def test_comment_keys_never_change_the_outcome(data):
    d = copy.deepcopy(VALID)
    for _ in range(data.draw(st.integers(1, 4))):
        obj = data.draw(st.sampled_from([c for c in _containers(d) if isinstance(_get(d, c), dict)]))
        _get(d, obj)["_" + data.draw(st.text(max_size=4))] = data.draw(json_values)
    assert _check_outcome(d) is not None


def test_parameter_paths_parse_in_one_place():
    """``jaxrt.parse_path`` is the one parser of parameter paths (``render``'s overrides,
    ``fitting``'s ``--params``): a whole parameter, one channel of a colour, blanks ignored;
    an unknown path names the valid ones, and a number has no channel."""
    params = {"floor.rho": np.ones(3), "glass.eta": np.asarray(1.5)}
    assert jaxrt.parse_path("floor.rho", params) == ("floor.rho", None)
    assert jaxrt.parse_path(" floor.rho[2] ", params) == ("floor.rho", 2)
    assert jaxrt.parse_path("glass.eta", params) == ("glass.eta", None)
    with pytest.raises(jaxrt.PathError, match=r"unknown parameter path 'floor\.rhoo'; valid paths: floor\.rho, glass\.eta"):
        jaxrt.parse_path("floor.rhoo", params)
    with pytest.raises(KeyError, match=r"'glass\.eta' is a number; it has no channel \[0\]"):
        jaxrt.parse_path("glass.eta[0]", params)
    with pytest.raises(jaxrt.PathError, match=r"'floor\.rho\[3\]': channel must be 0, 1 or 2"):
        jaxrt.parse_path("floor.rho[3]", params)
    assert jaxrt.COLOR_FIELDS == ("rho", "rho_s", "rho_r", "rho_t")
