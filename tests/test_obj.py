"""Wavefront OBJ + MTL scenes: the OBJ statements (every face form, negative indices, polygons,
several ``mtllib``), the MTL statements (each case where trimesh's parser loses data, on a tiny
file that shows it), the illum table row by row, name resolution, textures, emitters, the
geometry against a ``mesh`` shape of the same arrays, and every bad input: one line
``FILE:LINE: PROBLEM`` or a one-line warning."""

from __future__ import annotations

import json
import os
import warnings

import numpy as np
import pytest

import jaxrt
from jaxrt import _obj
from jaxrt._obj import ObjError, material_doc, read_mtl, read_obj

SQUARE = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
UVS = "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"


def write(folder, name, text):
    path = os.path.join(folder, name)
    with open(path, "w", newline="") as f:
        f.write(text)
    return path


def scene_doc(shapes, materials=None, lights=None, **kw):
    d = {"camera": {"eye": [0.5, 0.5, 3], "look_at": [0.5, 0.5, 0], "up": [0, 1, 0], "fov": 40, "width": 16,
                    "height": 12},
         "render": {"spp": 1, "sampler": "center", "max_depth": 1},
         "shapes": shapes,
         "lights": [{"type": "point", "position": [0.3, 0.6, 2], "power": 20}] if lights is None else lights}
    if materials is not None:
        d["materials"] = materials
    d.update(kw)
    return d


def load(folder, shapes=None, materials=None, **kw):
    shapes = [{"type": "obj", "file": "a.obj"}] if shapes is None else shapes
    return jaxrt.scene_from_dict(scene_doc(shapes, materials, **kw), base_dir=folder)


# --- OBJ statements ------------------------------------------------------------------------------

@pytest.mark.parametrize("form", ["{v}", "{v}/{t}", "{v}//{v}", "{v}/{t}/{v}"])
def test_every_face_form_gives_the_same_triangles(tmp_path, form):
    f = lambda *ix: "f " + " ".join(form.format(v=i, t=5 - i) for i in ix) + "\n"
    path = write(tmp_path, "a.obj", SQUARE + UVS + "vn 0 0 1\nvn 0 0 1\nvn 0 0 1\nvn 0 0 1\n" + f(1, 2, 3) + f(1, 3, 4))
    m = read_obj(path)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3]])
    if "{t}" in form:
        np.testing.assert_array_equal(m.face_vt, [[3, 2, 1], [3, 1, 0]])
    else:
        np.testing.assert_array_equal(m.face_vt, -1)
    np.testing.assert_array_equal(m.face_line, [13, 14])


def test_negative_indices_count_back_from_the_vertices_read_so_far(tmp_path):
    # trimesh#2364: relative indices taken from the end of the whole file put both faces on the
    # last three vertices; the OBJ specification counts back from the vertices read so far
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 5 0 0\nv 6 0 0\nv 5 1 0\nvt 0 0\nf -3/-1 -2/-1 -1/-1\nf 1 -4 -1\n"
    m = read_obj(write(tmp_path, "a.obj", text))
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [3, 4, 5], [0, 2, 5]])
    np.testing.assert_array_equal(m.face_vt, [[-1, -1, -1], [0, 0, 0], [-1, -1, -1]])


def test_polygons_are_fanned_from_their_first_vertex(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 2 1 0\nv 1 2 0\nv 0 1 0\nf 1 2 3 4 5\nf 5 4 3\nf 1 2 3 4\n"
    m = read_obj(write(tmp_path, "a.obj", text))
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4], [4, 3, 2], [0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(m.face_line, [6, 6, 6, 7, 8, 8])


def test_mixed_forms_tabs_comments_crlf_indents_and_ignored_statements(tmp_path):
    text = ("# a comment\r\no thing\r\ng group\r\ns 1\r\nv 0 0 0 1.0\r\nv\t1 0 0 # with w before\r\n"
            "v 1 1 0 0.5 0.5 0.5\r\n  v 0 1 0\r\nvt 0 0\r\nvt 1\r\nvp 0.5\r\nl 1 2\r\n"
            "f 1/1 2/2 3/1\r\nf\t1//1 3//1 4//1 # quad half\r\ncstype bspline\r\n")
    m = read_obj(write(tmp_path, "a.obj", text))
    np.testing.assert_array_equal(m.v, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(m.vt, [[0, 0], [1, 0]])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(m.face_vt, [[0, 1, 0], [-1, -1, -1]])


def test_coordinates_keep_every_digit(tmp_path):
    xs = ["0.1", "0.30000000000000004", "1e-300", "-123456789.123456789", "3.141592653589793", "2.5e10"]
    text = f"v {xs[0]} {xs[1]} {xs[2]}\nv {xs[3]} {xs[4]} {xs[5]}\nv 0 0 1\nf 1 2 3\n"
    m = read_obj(write(tmp_path, "a.obj", text))
    assert m.v.dtype == np.float64
    np.testing.assert_array_equal(m.v[:2].ravel(), [float(x) for x in xs])


def test_usemtl_and_several_mtllibs(tmp_path):
    write(tmp_path, "one.mtl", "newmtl red\nKd 1 0 0\n")
    write(tmp_path, "two.mtl", "newmtl green\nKd 0 1 0\n")
    write(tmp_path, "three.mtl", "newmtl blue\nKd 0 0 1\nnewmtl red\nKd 0.5 0.5 0.5\n")
    text = ("mtllib one.mtl two.mtl\nmtllib three.mtl\n" + SQUARE + "f 1 2 3\nusemtl red\nf 1 3 4\n"
            "usemtl blue\nf 1 2 4\nusemtl green\nf 2 3 4\n")
    m = read_obj(write(tmp_path, "a.obj", text))
    assert [n for n, _ in m.mtllib] == ["one.mtl", "two.mtl", "three.mtl"]
    assert [n for n, _ in m.usemtl] == ["red", "blue", "green"]
    np.testing.assert_array_equal(m.face_usemtl, [-1, 0, 1, 2])
    s = load(tmp_path)
    assert s.materials == ("red", "blue", "green", "default")  # first use; red from one.mtl (first wins)
    p = jaxrt.parameters(s)
    np.testing.assert_array_equal(p["red.rho"], [1, 0, 0])
    np.testing.assert_array_equal(p["default.rho"], [0.8, 0.8, 0.8])
    np.testing.assert_array_equal(np.asarray(s.geometry.patches.material), [3, 0, 1, 2])


def test_an_mtllib_name_with_spaces(tmp_path):
    write(tmp_path, "my room.mtl", "newmtl red\nKd 1 0 0\n")
    write(tmp_path, "a.obj", "mtllib my room.mtl\n" + SQUARE + "usemtl red\nf 1 2 3\n")
    assert load(tmp_path).materials == ("red",)


# --- MTL statements ------------------------------------------------------------------------------

def test_colours_are_floats_not_bytes(tmp_path):
    # trimesh's parser: Kd 0.123456789 comes back as a uint8, 31/255
    m = read_mtl(write(tmp_path, "a.mtl", "newmtl m\nKd 0.123456789 0.5 1e-7\nKs 0.25\n"))["m"]
    assert m.get("Kd") == (0.123456789, 0.5, 1e-7)
    assert m.get("Ks") == (0.25, 0.25, 0.25)


def test_a_colour_line_with_a_trailing_comment_is_kept(tmp_path):
    # trimesh's parser drops the whole line
    m = read_mtl(write(tmp_path, "a.mtl", "newmtl m\nKd 0.5 0.25 0.125 # the red of the sofa\nNs 20 # shiny\n"))["m"]
    assert m.get("Kd") == (0.5, 0.25, 0.125) and m.get("Ns") == 20.0


def test_ni_tf_and_illum_are_numbers(tmp_path):
    # trimesh's parser keeps them as strings
    m = read_mtl(write(tmp_path, "a.mtl", "newmtl glass\nNi 1.45\nTf 0.9 0.8 0.7\nillum 7\n"))["glass"]
    assert m.get("Ni") == 1.45 and m.get("Tf") == (0.9, 0.8, 0.7) and m.get("illum") == 7


def test_tabs_unknown_statements_and_names_as_found(tmp_path):
    text = ("# exported\n\nnewmtl Material.001\n\tKd\t0.8\t0.7\t0.6\n\tPr 0.5\n\tmap_Bump -bm 0.3 n.png\n"
            "\taniso 0.1\nfoo bar baz\nKa 1 1 1\nnewmtl #1\nKd 0.1\nnewmtl _hidden\nKd 0.2\n")
    mats = read_mtl(write(tmp_path, "a.mtl", text))
    assert list(mats) == ["Material.001", "#1", "_hidden"]
    assert mats["Material.001"].get("Kd") == (0.8, 0.7, 0.6)
    assert set(mats["Material.001"].values) == {"Kd"}


def test_the_first_definition_of_a_name_in_a_file_wins(tmp_path):
    mats = read_mtl(write(tmp_path, "a.mtl", "newmtl m\nKd 0.1\nnewmtl m\nKd 0.9\n"))
    assert mats["m"].get("Kd") == (0.1, 0.1, 0.1)


def _mtl(**values):
    m = _obj.MtlMaterial("m", "a.mtl", 1)
    m.values = {k: (v, 2) for k, v in values.items()}
    return m


KD, KS, TF = (0.5, 0.4, 0.3), (0.2, 0.1, 0.05), (0.9, 0.8, 0.7)
RT = [(1 - s) * t for s, t in zip(KS, TF)]


@pytest.mark.parametrize("illum,want", [
    (0, {}), (1, {}), (10, {}),
    (2, {"rho_s": KS, "p": 30.0}),
    (3, {"rho_s": KS, "p": 30.0, "rho_r": KS}),
    (5, {"rho_s": KS, "p": 30.0, "rho_r": KS}),
    (8, {"rho_s": KS, "p": 30.0, "rho_r": KS}),
    (4, {"rho_s": KS, "p": 30.0, "rho_r": KS, "rho_t": RT}),
    (9, {"rho_s": KS, "p": 30.0, "rho_r": KS, "rho_t": RT}),
    (6, {"rho_s": KS, "p": 30.0, "rho_r": KS, "rho_t": RT, "eta": 1.5}),
    (7, {"rho_s": KS, "p": 30.0, "rho_r": KS, "rho_t": RT, "eta": 1.5, "fresnel": "exact"}),
])
def test_the_illum_table_row_by_row(tmp_path, illum, want):
    write(tmp_path, "a.mtl", f"newmtl m\nKd {' '.join(map(str, KD))}\nKs {' '.join(map(str, KS))}\n"
                             f"Tf {' '.join(map(str, TF))}\nNs 30\nNi 1.5\nillum {illum}\n")
    write(tmp_path, "a.obj", "mtllib a.mtl\n" + SQUARE + "usemtl m\nf 1 2 3\n")
    s = load(tmp_path)
    p = jaxrt.parameters(s)
    full = {"rho": KD, "rho_s": 0, "p": 1.0, "rho_r": 0, "rho_t": 0, "eta": 1.0, **want}
    for key, value in full.items():
        if key != "fresnel":
            np.testing.assert_allclose(p[f"m.{key}"], np.broadcast_to(value, np.shape(p[f"m.{key}"])), rtol=1e-15)
    assert s.fresnel == (want.get("fresnel", "none"),)
    assert s.highlight == ("blinn",)


def test_the_table_defaults(tmp_path):
    assert material_doc(_mtl()) == {"rho": [0, 0, 0], "rho_s": [0, 0, 0], "p": 1.0, "highlight": "blinn",
                                    "fresnel": "none"}
    doc = material_doc(_mtl(illum=7))
    assert doc["rho_t"] == [1, 1, 1] and doc["eta"] == 1.0 and doc["fresnel"] == "exact"


def test_map_kd_and_map_ks_are_textures_scaled_by_kd_and_ks(tmp_path):
    jaxrt.save_image(str(tmp_path / "wood.exr"), np.full((2, 4, 3), 0.5, np.float32))
    jaxrt.save_image(str(tmp_path / "spec.exr"), np.full((2, 2, 3), 0.25, np.float32))
    write(tmp_path, "a.mtl", "newmtl wood\nKd 0.5 1 1\nmap_Kd -s 1 1 1 -o 0 0 0 wood.exr\nmap_Ks spec.exr\n"
                             "newmtl matte\nillum 1\nmap_Ks spec.exr\n")
    write(tmp_path, "a.obj", "mtllib a.mtl\n" + SQUARE + UVS + "usemtl wood\nf 1/1 2/2 3/3\nusemtl matte\nf 1/1 3/3 4/4\n")
    with pytest.warns(UserWarning, match=r"a\.mtl:3: map_Kd: options '-s 1 1 1 -o 0 0 0' are ignored"):
        s = load(tmp_path)
    p = jaxrt.parameters(s)
    assert p["wood.rho"].shape == (2, 4, 3) and p["wood.rho_s"].shape == (2, 2, 3)
    assert p["matte.rho_s"].shape == (3,)  # illum 1 has no rho_s: map_Ks is not used
    tex = {(s.materials[t.material], t.field): t.scale for t in s.textures}
    assert tex == {("wood", "rho"): (0.5, 1.0, 1.0), ("wood", "rho_s"): (1.0, 1.0, 1.0)}
    np.testing.assert_allclose(np.asarray(s.geometry.patches.uv)[0], [[0, 0], [1, 0], [1, 1]])


def test_a_textured_material_on_faces_without_vt_names_the_material_and_the_file(tmp_path):
    jaxrt.save_image(str(tmp_path / "wood.exr"), np.full((2, 2, 3), 0.5, np.float32))
    write(tmp_path, "a.mtl", "newmtl wood\nmap_Kd wood.exr\n")
    write(tmp_path, "a.obj", "mtllib a.mtl\n" + SQUARE + UVS + "usemtl wood\nf 1/1 2/2 3/3\nf 1 3 4\n")
    with pytest.raises(jaxrt.SceneError, match=r"a\.obj:12: material 'wood' is textured, but this face has no "
                                               r"texture coordinates \(vt\)$"):
        load(tmp_path)


# --- the scene -----------------------------------------------------------------------------------

def test_names_with_dots_work_as_parameter_paths(tmp_path):
    write(tmp_path, "a.mtl", "newmtl Material.001\nKd 0.8 0.8 0.8\nillum 1\n")
    write(tmp_path, "a.obj", "mtllib a.mtl\n" + SQUARE + "usemtl Material.001\nf 1 2 3\nf 1 3 4\n")
    s = load(tmp_path)
    assert jaxrt.parse_path("Material.001.rho[1]", jaxrt.parameters(s)) == ("Material.001.rho", 1)
    a = np.asarray(jaxrt.render(s))
    b = np.asarray(jaxrt.render(s, {"Material.001.rho": 0.4}))
    np.testing.assert_allclose(b, a / 2, rtol=1e-12)
    assert a.max() > 0


def test_the_scene_overrides_an_mtl_material_and_defines_default(tmp_path):
    write(tmp_path, "a.mtl", "newmtl red\nKd 1 0 0\nnewmtl Material.001\nKd 0 1 0\n")
    write(tmp_path, "a.obj", "mtllib a.mtl\n" + SQUARE + "f 1 2 4\nusemtl red\nf 1 2 3\nusemtl Material.001\nf 1 3 4\n")
    s = load(tmp_path, materials={"Material.001": {"rho": 0.25}, "default": {"rho": 0.1}})
    p = jaxrt.parameters(s)
    assert s.materials == ("Material.001", "default", "red")
    np.testing.assert_array_equal(p["Material.001.rho"], [0.25] * 3)
    np.testing.assert_array_equal(p["default.rho"], [0.1] * 3)
    assert s.highlight == ("phong", "phong", "blinn")


def test_the_first_definition_wins_across_obj_shapes(tmp_path):
    os.mkdir(tmp_path / "b")
    write(tmp_path, "a.mtl", "newmtl m\nKd 0.1\n")
    write(tmp_path / "b", "b.mtl", "newmtl m\nKd 0.9\nnewmtl n\nKd 0.5\n")
    write(tmp_path, "a.obj", "mtllib a.mtl\n" + SQUARE + "usemtl m\nf 1 2 3\n")
    write(tmp_path / "b", "b.obj", "mtllib b.mtl\n" + SQUARE + "usemtl m\nf 1 3 4\nusemtl n\nf 1 2 4\n")
    s = load(tmp_path, [{"type": "obj", "file": "a.obj"}, {"type": "obj", "file": "b/b.obj"}])
    p = jaxrt.parameters(s)
    assert s.materials == ("m", "n")
    np.testing.assert_array_equal(p["m.rho"], [0.1] * 3)
    np.testing.assert_array_equal(np.asarray(s.geometry.patches.material), [0, 0, 1])


def test_an_unknown_usemtl_warns_and_gets_default(tmp_path):
    write(tmp_path, "a.obj", SQUARE + "usemtl nowhere\nf 1 2 3\n")
    with pytest.warns(UserWarning, match=r"a\.obj:5: usemtl 'nowhere': no mtllib file defines it"):
        s = load(tmp_path)
    assert s.materials == ("default",)
    np.testing.assert_array_equal(jaxrt.parameters(s)["default.rho"], [0.8] * 3)


def _mesh_doc(m, smooth, transform):
    s = {"type": "mesh", "vertices": m.v.tolist(), "faces": m.faces.tolist(), "material": "default",
         "smooth": smooth}
    return dict(s, transform=transform) if transform else s


@pytest.mark.parametrize("smooth", [False, True])
@pytest.mark.parametrize("transform", [None, {"scale": 0.5, "rotate": [0, 1, 0, 30], "translate": [0.2, 0, 0]}])
def test_the_geometry_is_a_mesh_shapes_of_the_same_arrays(tmp_path, smooth, transform):
    # a bent strip whose vertex 5 is unused and whose seam repeats positions: nothing is merged
    text = ("v 0 0 0\nv 1 0 0\nv 1 1 0.5\nv 0 1 0\nv 1 0 0\nv 9 9 9\nv 0 2 1\n"
            "f 1 2 3 4\nf 4 3 7\nf 5 3 1\n")
    write(tmp_path, "a.obj", text)
    shape = {"type": "obj", "file": "a.obj", "smooth": smooth}
    if transform:
        shape["transform"] = transform
    a = load(tmp_path, [shape]).geometry.patches
    b = load(tmp_path, [_mesh_doc(read_obj(str(tmp_path / "a.obj")), smooth, transform)],
             materials={"default": {"rho": 0.8}}).geometry.patches
    for k in ("v0", "e1", "e2", "normals", "quad", "material"):
        np.testing.assert_array_equal(np.asarray(getattr(a, k)), np.asarray(getattr(b, k)), err_msg=k)


def test_an_obj_renders_like_the_same_json_scene(tmp_path):
    write(tmp_path, "a.mtl", "newmtl floor\nKd 0.7 0.6 0.5\nKs 0.3\nNs 12\nillum 2\n")
    write(tmp_path, "a.obj", "mtllib a.mtl\nusemtl floor\n" + SQUARE + "f 1 2 3 4\n")
    got = np.asarray(jaxrt.render(load(tmp_path)))
    quad = {"type": "quad", "corner": [0, 0, 0], "edge1": [1, 0, 0], "edge2": [0, 1, 0], "material": "floor"}
    want = np.asarray(jaxrt.render(jaxrt.scene_from_dict(scene_doc(
        [quad], {"floor": {"rho": [0.7, 0.6, 0.5], "rho_s": 0.3, "p": 12, "highlight": "blinn"}}))))
    assert got.max() > 0
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-14)


def test_load_scene_of_a_json_file_with_an_obj_shape(tmp_path):
    write(tmp_path, "a.mtl", "newmtl red\nKd 1 0 0\n")
    write(tmp_path, "a.obj", "mtllib a.mtl\nusemtl red\n" + SQUARE + "f 1 2 3 4\n")
    (tmp_path / "room.json").write_text(json.dumps(scene_doc([{"type": "obj", "file": "a.obj",
                                                                "light_samples": 4}])))
    s = jaxrt.load_scene(tmp_path / "room.json")
    assert s.materials == ("red",) and s.geometry.patches.count == 2


# --- emitters ------------------------------------------------------------------------------------

@pytest.mark.parametrize("override", [False, True])
def test_an_emissive_material_is_an_area_light_after_the_scene_s_own(tmp_path, override):
    """``Ke`` makes a material's faces an area light (also where the scene overrides the material),
    appended after the scene's own lights, its radiance a parameter; an emitter used by no face
    is none."""
    write(tmp_path, "a.mtl", "newmtl lamp\nKd 0.5\nKe 17 12 4\nnewmtl unused\nKe 1 1 1\n")
    write(tmp_path, "a.obj", "mtllib a.mtl\n" + SQUARE + "usemtl lamp\nf 1 2 3\n")
    s = load(tmp_path, materials={"lamp": {"rho": 0.1}} if override else None)
    assert s.lights.kinds[-1] == "area" and s.lights.paths[-1] == f"lights[{s.lights.count - 1}].radiance"
    np.testing.assert_array_equal(jaxrt.parameters(s)[s.lights.paths[-1]], [17, 12, 4])
    assert s.lights.kinds.count("area") == 1


def test_ke_zero_is_not_an_emitter(tmp_path):
    write(tmp_path, "a.mtl", "newmtl m\nKd 0.5\nKe 0 0 0\n")
    write(tmp_path, "a.obj", "mtllib a.mtl\n" + SQUARE + "usemtl m\nf 1 2 3\n")
    assert load(tmp_path).materials == ("m",)


# --- bad input -----------------------------------------------------------------------------------

OBJ_ERRORS = [
    ("mtllib gone.mtl\n" + SQUARE + "f 1 2 3\n", "a.obj:1", "mtllib file not found"),
    (SQUARE + "f 1 2 5\n", "a.obj:5", "vertex index 5 is past the 4 vertex entries"),
    (SQUARE + "f 1 2 0\n", "a.obj:5", "vertex index 0 (OBJ indices start at 1)"),
    (SQUARE + "f 1 2 -5\n", "a.obj:5", "vertex index -5 reaches before the first vertex (4 read so far)"),
    (SQUARE + UVS + "f 1/1 2/2 3/9\n", "a.obj:9", "vt index 9 is past the 4 vt entries"),
    (SQUARE + "f 1/1 2/2 3/3\n", "a.obj:5", "vt index 1 but the file has no 'vt'"),
    (SQUARE + "f 1 2 3\nf 1 2\n", "a.obj:6", "a face needs at least 3 vertices, got 2"),
    (SQUARE + "f 1 2 3\nf\n", "a.obj:6", "a face needs at least 3 vertices, got 0"),
    ("v 0 0 0\nv 1 nan 0\nv 0 1 0\nf 1 2 3\n", "a.obj:2", "coordinates must be finite"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 inf\nf 1 2 3\n", "a.obj:3", "coordinates must be finite"),
    ("v 0 0 0\nv 1 0x 0\nv 0 1 0\nf 1 2 3\n", "a.obj:2", "cannot parse '0x' as a number"),
    ("v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n", "a.obj:2", "'v' needs at least 3 numbers, got 2"),
    (SQUARE + "f 1 2 3.5\n", "a.obj:5", "cannot parse the face vertex '3.5'"),
    (SQUARE + "f 1 2 a/1\n", "a.obj:5", "cannot parse the face vertex 'a/1'"),
    (SQUARE + "vt 0 x\nf 1 2 3\n", "a.obj:5", "cannot parse 'x' as a number"),
    (SQUARE, "a.obj", "no faces"),
]


@pytest.mark.parametrize("text,where,problem", OBJ_ERRORS)
def test_bad_obj_input_is_one_line_naming_the_file_and_line(tmp_path, text, where, problem):
    write(tmp_path, "a.obj", text)
    with pytest.raises(jaxrt.SceneError) as e:
        load(tmp_path)
    msg = str(e.value)
    assert "\n" not in msg and isinstance(e.value, ObjError)
    assert msg.startswith(os.path.join(str(tmp_path), where) + ": "), msg
    assert problem in msg, msg


MTL_ERRORS = [
    ("newmtl m\nillum 11\n", 2, "illum must be 0 to 10, got 11"),
    ("newmtl m\nillum -1\n", 2, "illum must be 0 to 10, got -1"),
    ("newmtl m\nillum two\n", 2, "illum: cannot parse 'two' as an integer"),
    ("newmtl m\nNs 0\n", 2, "Ns must be > 0, got 0"),
    ("newmtl m\nNs -5\n", 2, "Ns must be > 0, got -5"),
    ("newmtl m\nKd 0.5 0.5 zero\n", 2, "Kd: cannot parse 'zero' as a number"),
    ("newmtl m\nKd 0.5 0.5\n", 2, "Kd: expected 1 or 3 numbers, got 2"),
    ("newmtl m\nKs 0.5 -0.5 0.5\n", 2, "Ks: must be >= 0"),
    ("newmtl m\nNi nan\n", 2, "Ni: must be finite"),
    ("newmtl m\nNi 0\n", 2, "Ni must be > 0"),
    ("newmtl m\n\nmap_Kd missing.png\n", 3, "map_Kd: texture file not found"),
    ("newmtl m\nKs 1.5\nillum 4\n", 2, "Ks above 1 makes rho_t = (1 - Ks) Tf negative"),
]


@pytest.mark.parametrize("text,line,problem", MTL_ERRORS)
def test_bad_mtl_input_is_one_line_naming_the_file_and_line(tmp_path, text, line, problem):
    write(tmp_path, "a.mtl", text)
    write(tmp_path, "a.obj", "mtllib a.mtl\n" + SQUARE + "usemtl m\nf 1 2 3\n")
    with pytest.raises(jaxrt.SceneError) as e:
        load(tmp_path)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(f"{os.path.join(str(tmp_path), 'a.mtl')}:{line}: "), msg
    assert problem in msg, msg


def test_the_cli_writes_nothing_for_a_bad_obj(tmp_path, capsys):
    from jaxrt.cli import main

    write(tmp_path, "a.obj", SQUARE + "f 1 2 9\n")
    (tmp_path / "s.json").write_text(json.dumps(scene_doc([{"type": "obj", "file": "a.obj"}])))
    assert main(["render", str(tmp_path / "s.json"), "-o", str(tmp_path / "out.exr")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith("a.obj:5: vertex index 9 is past the 4 vertex entries of the file"), err
    assert sorted(os.listdir(tmp_path)) == ["a.obj", "s.json"]


@pytest.mark.parametrize("statement,problem", [
    ("d 0.5", r"a\.mtl:3: material 'm': d 0\.5 \(dissolve\) is ignored"),
    ("Tr 0.25", r"a\.mtl:3: material 'm': Tr 0\.25 \(dissolve\) is ignored"),
])
def test_dissolve_warns(tmp_path, statement, problem):
    write(tmp_path, "a.mtl", f"newmtl m\nKd 0.5\n{statement}\n")
    write(tmp_path, "a.obj", "mtllib a.mtl\n" + SQUARE + "usemtl m\nf 1 2 3\n")
    with pytest.warns(UserWarning, match=problem):
        load(tmp_path)


def test_opaque_dissolve_does_not_warn(tmp_path):
    write(tmp_path, "a.mtl", "newmtl m\nKd 0.5\nd 1\nTr 0\n")
    write(tmp_path, "a.obj", "mtllib a.mtl\n" + SQUARE + "usemtl m\nf 1 2 3\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load(tmp_path)


def test_zero_area_faces_warn_once_and_are_kept(tmp_path):
    write(tmp_path, "a.obj", SQUARE + "f 1 2 3\nf 1 2 2\nf 1 1 1\nf 1 2 3 4\n")
    with pytest.warns(UserWarning, match=r"a\.obj:6: 2 face\(s\) of zero area, the first here; kept") as rec:
        s = load(tmp_path)
    assert len([w for w in rec if "zero area" in str(w.message)]) == 1
    assert s.geometry.patches.count == 5


def test_a_missing_obj_file(tmp_path):
    with pytest.raises(jaxrt.SceneError, match=r"gone\.obj: OBJ file not found$"):
        load(tmp_path, [{"type": "obj", "file": "gone.obj"}])


@pytest.mark.parametrize("shape,problem", [
    ({"type": "obj", "file": "a.obj", "material": "m"}, r"shapes\[0\]\.material: unknown field"),
    ({"type": "obj"}, r"shapes\[0\]\.file: missing required field"),
    ({"type": "obj", "file": "a.obj", "light_samples": 5}, r"shapes\[0\]\.light_samples: must be a perfect square"),
    ({"type": "obj", "file": "a.obj", "smooth": 1}, r"shapes\[0\]\.smooth: expected true or false"),
    ({"type": "obj", "file": "a.obj", "transform": {"scale": 0}}, r"shapes\[0\]\.transform\.scale: must be non-zero"),
])
def test_obj_shape_fields(tmp_path, shape, problem):
    write(tmp_path, "a.obj", SQUARE + "f 1 2 3\n")
    with pytest.raises(jaxrt.SceneError, match=problem):
        load(tmp_path, [shape])


# --- a bare OBJ ----------------------------------------------------------------------------------

ROOM = ("mtllib a.mtl\nv -1 0 -1\nv 3 0 -1\nv 3 2 -1\nv -1 2 -1\nv -1 0 1\nv 3 0 1\n"
        "usemtl wall\nf 1 2 3 4\nusemtl floor\nf 1 5 6 2\n")
ROOM_MTL = "newmtl wall\nKd 0.6 0.5 0.4\nnewmtl floor\nKd 0.3\nKs 0.2\nNs 10\n"


def _project(cam, x):
    """The raster position of the point ``x`` (the scene format's camera)."""
    eye, look = np.array(cam["eye"]), np.array(cam["look_at"])
    fw = (look - eye) / np.linalg.norm(look - eye)
    rt = np.cross(fw, cam["up"])
    rt /= np.linalg.norm(rt)
    tu = np.cross(rt, fw)
    d = x - eye
    tan = np.tan(np.radians(cam["fov"]) / 2)
    a, b = d @ rt / (d @ fw), d @ tu / (d @ fw)
    return ((a / (tan * cam["width"] / cam["height"]) + 1) * cam["width"] / 2, (1 - b / tan) * cam["height"] / 2)


def test_jaxrt_scene_writes_an_editable_scene_that_frames_the_obj(tmp_path):
    from jaxrt.cli import main

    write(tmp_path, "a.mtl", ROOM_MTL)
    write(tmp_path, "a.obj", ROOM)
    os.mkdir(tmp_path / "out")
    assert main(["scene", str(tmp_path / "a.obj"), "-o", str(tmp_path / "out" / "room.json"), "--size", "16x12"]) == 0
    doc = json.loads((tmp_path / "out" / "room.json").read_text())
    assert doc["shapes"] == [{"type": "obj", "file": os.path.join("..", "a.obj")}]
    assert [k for k in doc["materials"] if not k.startswith("_")] == ["wall", "floor"]
    assert doc["materials"]["floor"]["rho_s"] == [0.2] * 3 and len(doc["lights"]) == 1
    for x in read_obj(str(tmp_path / "a.obj")).v:
        u, v = _project(doc["camera"], x)
        assert 0 <= u <= 16 and 0 <= v <= 12, (x, u, v)
    from_json = np.asarray(jaxrt.render(jaxrt.load_scene(tmp_path / "out" / "room.json")))
    bare_doc = _obj.scene_around(str(tmp_path / "a.obj"), width=16, height=12, materials=False)
    bare = np.asarray(jaxrt.render(jaxrt.scene_from_dict(bare_doc, base_dir=tmp_path)))
    assert from_json.max() > 0
    np.testing.assert_allclose(from_json, bare, rtol=1e-12, atol=1e-15)


def test_jaxrt_render_of_a_bare_obj(tmp_path):
    from jaxrt.cli import main

    write(tmp_path, "a.mtl", ROOM_MTL)
    write(tmp_path, "a.obj", ROOM)
    assert main(["render", str(tmp_path / "a.obj"), "-o", str(tmp_path / "a.exr")]) == 0
    image = jaxrt.load_image(str(tmp_path / "a.exr"))
    assert image.shape == (240, 320, 3) and image.max() > 0


def test_jaxrt_scene_writes_nothing_for_a_bad_obj(tmp_path, capsys):
    from jaxrt.cli import main

    write(tmp_path, "a.mtl", "newmtl wall\nillum 12\n")
    write(tmp_path, "a.obj", ROOM)
    assert main(["scene", str(tmp_path / "a.obj"), "-o", str(tmp_path / "room.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith("a.mtl:2: illum must be 0 to 10, got 12"), err
    assert sorted(os.listdir(tmp_path)) == ["a.mtl", "a.obj"]


# --- MTL out -------------------------------------------------------------------------------------

ROUND_TRIP_MTL = """\
newmtl matte0
Kd 0.5 0.25 0.125
illum 0
newmtl matte1
Kd 0.1 0.2 0.3
Ns 7
illum 1
newmtl glow10
Kd 0.3
illum 10
newmtl Material.001
Kd 0.64 0.64 0.64
Ks 0.5 0.4 0.3
Ns 96.078431
illum 2
newmtl chrome
Kd 0.01
Ks 0.9 0.8 0.7
Ns 200
illum 3
newmtl mirror5
Ks 0.6
Ns 5
illum 5
newmtl mirror8
Ks 0.3 0.2 0.1
illum 8
newmtl glass4
Ks 0.1 0.05 0.2
Tf 0.9 0.8 0.7
illum 4
newmtl glass9
Ks 0.04
Tf 1
illum 9
newmtl water6
Ks 0.2
Tf 0.95 0.97 0.99
Ni 1.33
Ns 30
illum 6
newmtl glass7
Kd 0.02
Ks 0.04 0.05 0.06
Tf 0.9
Ni 1.5
illum 7
newmtl wood
Kd 0.5 0.75 1
map_Kd wood.exr
Ks 0.2
map_Ks spec.exr
Ns 12
illum 2
newmtl nokd
map_Kd wood.exr
"""


def _round_trip_files(tmp_path):
    jaxrt.save_image(str(tmp_path / "wood.exr"), np.random.default_rng(0).random((3, 4, 3)).astype(np.float32))
    jaxrt.save_image(str(tmp_path / "spec.exr"), np.random.default_rng(1).random((2, 2, 3)).astype(np.float32))
    write(tmp_path, "a.mtl", ROUND_TRIP_MTL)
    names = [line.split()[1] for line in ROUND_TRIP_MTL.splitlines() if line.startswith("newmtl")]
    body = "".join(f"usemtl {n}\nf 1/1 2/2 3/3\n" for n in names)
    write(tmp_path, "a.obj", "mtllib a.mtl\n" + SQUARE + UVS + body)
    return names


def _same_materials(a, b, rtol=1e-6):
    assert a.materials == b.materials and a.fresnel == b.fresnel and a.highlight == b.highlight
    assert [(t.material, t.field, t.scale) for t in a.textures] == [(t.material, t.field, t.scale) for t in b.textures]
    pa, pb = jaxrt.parameters(a), jaxrt.parameters(b)
    for name in a.materials:
        for field in ("rho", "rho_s", "p", "rho_r", "rho_t", "eta"):
            np.testing.assert_allclose(pb[f"{name}.{field}"], pa[f"{name}.{field}"], rtol=rtol, atol=0,
                                       err_msg=f"{name}.{field}")


def test_mtl_to_scene_to_mtl_reads_back_to_the_same_materials(tmp_path):
    names = _round_trip_files(tmp_path)
    first = load(tmp_path)
    assert first.materials == tuple(names)
    os.mkdir(tmp_path / "out")
    written = jaxrt.write_mtl(tmp_path / "out" / "a.mtl", first)
    text = (tmp_path / "out" / "a.mtl").read_text()
    assert "# lost" not in text, text
    assert "map_Kd a.wood.rho.exr" in text and "map_Ks a.wood.rho_s.exr" in text
    assert sorted(os.path.basename(f) for f in written) == ["a.mtl", "a.nokd.rho.exr", "a.wood.rho.exr",
                                                            "a.wood.rho_s.exr"]
    os.replace(tmp_path / "a.obj", tmp_path / "out" / "a.obj")
    second = load(tmp_path / "out")
    _same_materials(first, second)
    again = jaxrt.write_mtl(tmp_path / "out" / "b.mtl", second)
    assert len(again) == 4  # and the text is the same, up to the texture names
    assert (tmp_path / "out" / "b.mtl").read_text() == text.replace("a.wood", "b.wood").replace("a.nokd", "b.nokd")


def test_write_mtl_applies_params_and_says_what_is_lost(tmp_path):
    doc = scene_doc([{"type": "quad", "corner": [0, 0, 0], "edge1": [1, 0, 0], "edge2": [0, 1, 0], "material": m}
                     for m in ("plastic", "mirror", "glass", "schlick")],
                    {"plastic": {"rho": 0.5, "rho_s": 0.3, "p": 20},
                     "mirror": {"rho_r": 0.9},
                     "glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5},
                     "schlick": {"rho_r": 1, "eta": 1.4, "fresnel": "schlick"}})
    s = jaxrt.scene_from_dict(doc)
    jaxrt.write_mtl(tmp_path / "x.mtl", s, {"plastic.rho[1]": 0.25, "plastic.p": 33.0})
    mats = read_mtl(str(tmp_path / "x.mtl"))
    text = (tmp_path / "x.mtl").read_text()
    assert mats["plastic"].get("Kd") == (0.5, 0.25, 0.5) and mats["plastic"].get("Ns") == 33.0
    assert mats["plastic"].get("illum") == 2
    assert "# lost: the Phong highlight" in text
    assert mats["mirror"].get("illum") == 3 and "# lost: rho_s 0.0 0.0 0.0 (illum 3 has rho_s = Ks = rho_r" in text
    assert mats["glass"].get("illum") == 7 and mats["glass"].get("Ni") == 1.5
    assert "# lost: rho_t 1.0 1.0 1.0 (with Ks = 1" in text
    assert mats["schlick"].get("illum") == 7 and mats["schlick"].get("Tf") == (0.0, 0.0, 0.0)
    assert "# lost: fresnel 'schlick'" in text


def test_write_mtl_is_whole_or_not_at_all(tmp_path, monkeypatch):
    write(tmp_path, "a.obj", SQUARE + "f 1 2 3\n")
    s = load(tmp_path)
    (tmp_path / "x.mtl").write_text("old\n")

    def fail(tmp, *a, **k):
        raise OSError("disk full")

    import builtins
    real_open = builtins.open

    def broken_open(file, mode="r", *a, **k):
        f = real_open(file, mode, *a, **k)
        if "w" in mode and os.path.basename(str(file)).startswith(".tmp-"):
            f.write = fail
        return f

    monkeypatch.setattr(builtins, "open", broken_open)
    with pytest.raises(OSError, match="disk full"):
        jaxrt.write_mtl(tmp_path / "x.mtl", s)
    monkeypatch.undo()
    assert (tmp_path / "x.mtl").read_text() == "old\n"
    assert sorted(os.listdir(tmp_path)) == ["a.obj", "x.mtl"]


@pytest.mark.slow
def test_a_fits_result_mtl_reads_back_to_the_fitted_values(tmp_path):
    from fitting.cli import main

    write(tmp_path, "a.mtl", "newmtl Material.001\nKd 0.6 0.4 0.2\nKs 0.3\nNs 20\nillum 2\n"
                             "newmtl wall\nKd 0.5\nillum 1\n")
    write(tmp_path, "a.obj", "mtllib a.mtl\n" + SQUARE + "v 0 0 1\nv 0 1 1\nusemtl Material.001\nf 1 2 3 4\n"
                                              "usemtl wall\nf 1 4 6 5\n")
    doc = scene_doc([{"type": "obj", "file": "a.obj"}], render={"spp": 1, "max_depth": 0},
                    camera={"eye": [1.5, 0.5, 2.5], "look_at": [0.3, 0.5, 0], "up": [0, 1, 0], "fov": 50,
                            "width": 16, "height": 12})
    (tmp_path / "room.json").write_text(json.dumps(doc))
    scene = jaxrt.load_scene(tmp_path / "room.json")
    jaxrt.save_image(str(tmp_path / "target.exr"), np.asarray(jaxrt.render(scene)))
    code = main(["fit", str(tmp_path / "room.json"), "--target", str(tmp_path / "target.exr"), "--params",
                 "Material.001.rho", "--init", "Material.001.rho=[0.3,0.3,0.3]", "--quiet",
                 "-o", str(tmp_path / "fit.json")])
    assert code == 0
    recovered = json.loads((tmp_path / "fit.json").read_text())["recovered"]
    np.testing.assert_allclose(recovered["Material.001.rho"], [0.6, 0.4, 0.2], rtol=1e-6)
    mats = read_mtl(str(tmp_path / "fit.mtl"))
    np.testing.assert_allclose(mats["Material.001"].get("Kd"), recovered["Material.001.rho"], rtol=1e-6)
    assert mats["wall"].get("Kd") == (0.5, 0.5, 0.5) and mats["wall"].get("illum") == 1  # not fitted: as it was
    assert mats["Material.001"].get("Ks") == (0.3, 0.3, 0.3) and mats["Material.001"].get("Ns") == 20.0
    assert "# lost" not in (tmp_path / "fit.mtl").read_text()


# --- real data: the original Cornell box (public domain; tests/data/cornell_box/README.md) -------

CORNELL = os.path.join(os.path.dirname(__file__), "data", "cornell_box")
CORNELL_NAMES = ("floor", "ceiling", "backWall", "rightWall", "leftWall", "shortBox", "tallBox")


def cornell_without_light(folder):
    """The box's OBJ without its light object (an emitter), beside a copy of its MTL."""
    with open(os.path.join(CORNELL, "CornellBox-Original.obj"), newline="") as f:
        text = f.read()
    write(folder, "box.obj", text[: text.index("## Object light")])
    with open(os.path.join(CORNELL, "CornellBox-Original.mtl"), newline="") as f:
        write(folder, "CornellBox-Original.mtl", f.read())
    return os.path.join(folder, "box.obj")


def test_the_cornell_box_reads_as_the_obj_specification_says():
    m = read_obj(os.path.join(CORNELL, "CornellBox-Original.obj"))
    assert len(m.v) == 72 and len(m.faces) == 36 and m.vt is None
    assert [n for n, _ in m.usemtl] == ["floor", "ceiling", "backWall", "rightWall", "leftWall", "shortBox",
                                        "shortBox", "tallBox", "tallBox", "light"]
    np.testing.assert_array_equal(m.v[0], [-1.01, 0.0, 0.99])
    # the short box's 'f -12 -11 -10 -9' counts back from the 44 vertices read so far: its right face
    bottom = m.faces[m.face_line == 107]
    np.testing.assert_array_equal(bottom, [[32, 33, 34], [32, 34, 35]])
    np.testing.assert_array_equal(m.faces[m.face_line == 93], bottom)


def test_the_cornell_box_mtl_as_found():
    mats = read_mtl(os.path.join(CORNELL, "CornellBox-Original.mtl"))  # CRLF, indents, '# Red' comments
    assert list(mats) == ["leftWall", "rightWall", "floor", "ceiling", "backWall", "shortBox", "tallBox", "light"]
    assert mats["leftWall"].get("Kd") == (0.63, 0.065, 0.05) and mats["rightWall"].get("Kd") == (0.14, 0.45, 0.091)
    assert mats["leftWall"].get("Ni") == 1.5 and mats["floor"].get("illum") == 2
    assert mats["light"].get("Ke") == (17.0, 12.0, 4.0) and _obj.emission(mats["floor"]) is None


def test_the_cornell_box_is_lit_by_its_own_ceiling_panel():
    doc = _obj.scene_around(os.path.join(CORNELL, "CornellBox-Original.obj"), width=16, height=12, materials=False)
    assert doc["lights"] == []  # its Ke is the light
    doc["render"] = {"spp": 1, "max_depth": 0}
    s = jaxrt.scene_from_dict(doc, base_dir=CORNELL)
    assert s.lights.paths == ("lights[0].radiance",)
    np.testing.assert_array_equal(jaxrt.parameters(s)["lights[0].radiance"], [17, 12, 4])
    image = np.asarray(jaxrt.render(s))
    left, right = image[6, 3], image[6, 12]
    assert left[0] > 2 * left[1] and right[1] > 2 * right[0], (left, right)  # red left, green right, lit


def test_the_cornell_box_without_its_light_renders_red_left_and_green_right(tmp_path):
    path = cornell_without_light(tmp_path)
    doc = _obj.scene_around(path, width=16, height=12, materials=False)
    doc["lights"] = [{"type": "point", "position": [0, 1.9, 0], "power": 30}]
    s = jaxrt.scene_from_dict(doc, base_dir=tmp_path)
    assert s.materials == CORNELL_NAMES
    np.testing.assert_array_equal(jaxrt.parameters(s)["shortBox.rho"], [0.725, 0.71, 0.68])
    image = np.asarray(jaxrt.render(s))
    left, right = image[4, 3], image[4, 12]  # the walls, seen through the open front
    assert left[0] > 2 * left[1] and right[1] > 2 * right[0], (left, right)
    out = tmp_path / "out.mtl"
    jaxrt.write_mtl(out, s)
    back = read_mtl(str(out))
    for name in CORNELL_NAMES:
        assert back[name].get("Kd") == read_mtl(os.path.join(CORNELL, "CornellBox-Original.mtl"))[name].get("Kd")


def test_the_same_tiny_files_through_trimesh_lose_what_ours_keeps(tmp_path):
    """The module docstring's reasons for parsing OBJ and MTL here, shown on tiny files: where
    trimesh (the installed version) gets them right, the test says so by skipping."""
    import trimesh
    from trimesh.exchange.obj import parse_mtl

    write(tmp_path, "n.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 5 0 0\nv 6 0 0\nv 5 1 0\nf -3 -2 -1\n")
    mtl = "newmtl a\nKd 0.123456789 0.5 0.3 # a comment\nNi 1.45\nillum 7\nTf 0.9 0.8 0.7\n"
    write(tmp_path, "m.mtl", mtl)
    ours_v = read_obj(str(tmp_path / "n.obj")).v[read_obj(str(tmp_path / "n.obj")).faces]
    np.testing.assert_array_equal(ours_v[0], [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    ours_m = read_mtl(str(tmp_path / "m.mtl"))["a"]
    assert ours_m.get("Kd") == (0.123456789, 0.5, 0.3) and ours_m.get("Ni") == 1.45 and ours_m.get("illum") == 7
    theirs = trimesh.load(str(tmp_path / "n.obj"), process=False, force="mesh", maintain_order=True)
    lost = []
    if not np.array_equal(theirs.vertices[theirs.faces][0], ours_v[0]):
        lost.append("negative indices")
    d = parse_mtl(mtl)["a"]
    if "diffuse" not in d and "kd" not in d:
        lost.append("a colour line with a comment")
    if not isinstance(d.get("ni"), float):
        lost.append("Ni as a number")
    if not lost:
        pytest.skip("this trimesh reads these files right: the module docstring's reasons are stale")
    print(f"trimesh {trimesh.__version__} loses: {', '.join(lost)}")


def test_jaxrt_scene_lists_textures_relative_to_the_scene_file(tmp_path):
    from jaxrt.cli import main

    os.mkdir(tmp_path / "model")
    jaxrt.save_image(str(tmp_path / "model" / "wood.exr"), np.full((2, 2, 3), 0.5, np.float32))
    write(tmp_path / "model", "a.mtl", "newmtl wood\nKd 0.5\nmap_Kd wood.exr\n")
    write(tmp_path / "model", "a.obj", "mtllib a.mtl\n" + SQUARE + UVS + "usemtl wood\nf 1/1 2/2 3/3 4/4\n")
    assert main(["scene", str(tmp_path / "model" / "a.obj"), "-o", str(tmp_path / "room.json"), "--size", "8x12"]) == 0
    doc = json.loads((tmp_path / "room.json").read_text())
    assert doc["materials"]["wood"]["rho"] == {"texture": os.path.join("model", "wood.exr"), "scale": [0.5] * 3}
    for x in read_obj(str(tmp_path / "model" / "a.obj")).v:  # a portrait image frames it too
        u, v = _project(doc["camera"], x)
        assert 0 <= u <= 8 and 0 <= v <= 12, (x, u, v)
    s = jaxrt.load_scene(tmp_path / "room.json")
    assert jaxrt.parameters(s)["wood.rho"].shape == (2, 2, 3)


def test_the_default_epsilon_counts_only_the_vertices_faces_use(tmp_path):
    write(tmp_path, "a.obj", SQUARE + "v 1000 1000 1000\nf 1 2 3\n")
    got = float(load(tmp_path).epsilon)
    eye = np.array([0.5, 0.5, 3])
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], eye])
    np.testing.assert_allclose(got, 1e-4 * np.linalg.norm(pts.max(0) - pts.min(0)), rtol=1e-12)


def test_continued_lines_and_long_vertex_lines(tmp_path):
    # a backslash continues a statement on the next line; lines after it keep their numbers.
    # 'v x y z r g b' (vertex colours) and 'vt u v w' on every line: the first numbers are kept
    text = ("v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 1 1 0 0 0 1\nv 0 1 0 1 1 1\nvt 0 0 0\nvt 1 0 0\nvt 1 1 0\n"
            "f 1/1 2/2 \\\n 3/3 \\\n 4/3\nf 1 2 x\n")
    path = write(tmp_path, "a.obj", text)
    with pytest.raises(ObjError, match=r"a\.obj:11: cannot parse the face vertex 'x'"):
        read_obj(path)
    m = read_obj(write(tmp_path, "a.obj", text.replace("f 1 2 x\n", "f 1 3 4\n")))
    np.testing.assert_array_equal(m.v, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(m.vt, [[0, 0], [1, 0], [1, 1]])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 2, 3]])
    np.testing.assert_array_equal(m.face_line, [8, 8, 11])


def test_a_short_vertex_line_is_found_even_where_the_total_count_fits(tmp_path):
    # 2 + 4 numbers on two lines: as many as 3 + 3, and still the short line's error
    write(tmp_path, "a.obj", "v 0 0\nv 1 0 0 1\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ObjError, match=r"a\.obj:1: 'v' needs at least 3 numbers, got 2"):
        read_obj(str(tmp_path / "a.obj"))
