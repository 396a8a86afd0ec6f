"""Meshes: every file format and inline arrays render like the same analytic triangles; transforms;
smooth normals; and each mesh error names its field."""

import json
import os

import numpy as np
import pytest
import trimesh

import jaxrt
from jaxrt.geometry._mesh import rotation

# A closed, outward-wound octahedron whose coordinates are exact in float32 (STL and GLB store float32).
OCTA_V = np.array([[0.75, 0, 0], [-0.75, 0, 0], [0, 0.75, 0], [0, -0.75, 0], [0, 0, 0.75], [0, 0, -0.75]])
OCTA_F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])


def doc(shapes, **kw):
    d = {"camera": {"eye": [1.5, 1.2, 3.0], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 30, "width": 16,
                    "height": 12},
         "ambient": 0.1, "background": [0.05, 0.1, 0.2],
         "materials": {"m": {"rho": [0.8, 0.6, 0.4], "rho_s": 0.3, "p": 12}},
         "shapes": shapes,
         "lights": [{"type": "point", "position": [2, 3, 4], "power": 150},
                    {"type": "directional", "direction": [-1, 0.5, 0.2], "irradiance": 0.5}],
         "render": {"max_depth": 0}}
    d.update(kw)
    return d


def render(d, base_dir="."):
    return np.asarray(jaxrt.render(jaxrt.scene_from_dict(d, base_dir=base_dir)))


def triangles(v, f):
    return [{"type": "triangle", "vertices": v[face].tolist(), "material": "m"} for face in f]


@pytest.fixture(scope="module")
def analytic():
    return render(doc(triangles(OCTA_V, OCTA_F)))


BG = np.array([0.05, 0.1, 0.2])


def covered(image):
    return np.any(image != BG, axis=-1)


def test_analytic_octahedron_is_visible(analytic):
    assert covered(analytic).sum() > 20 and not covered(analytic)[0, 0]
    assert len(np.unique(np.round(analytic[covered(analytic)][:, 0], 6))) >= 4  # several lit faces


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "off", "glb"])
def test_mesh_file_renders_like_the_analytic_triangles(ext, tmp_path, analytic):
    trimesh.Trimesh(OCTA_V, OCTA_F, process=False).export(tmp_path / f"octa.{ext}")
    d = doc([{"type": "mesh", "file": f"octa.{ext}", "material": "m"}])
    np.testing.assert_allclose(render(d, tmp_path), analytic, rtol=1e-12, atol=1e-14)
    # the path is relative to the scene file
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "scene.json").write_text(json.dumps({**d, "shapes": [{**d["shapes"][0],
                                                                             "file": f"../octa.{ext}"}]}))
    s = jaxrt.load_scene(tmp_path / "sub" / "scene.json")
    assert s.geometry.patches.count == len(OCTA_F)


def test_inline_mesh_renders_like_the_analytic_triangles(analytic):
    d = doc([{"type": "mesh", "vertices": OCTA_V.tolist(), "faces": OCTA_F.tolist(), "material": "m"}])
    np.testing.assert_allclose(render(d), analytic, rtol=1e-12, atol=1e-14)


def test_two_triangle_mesh_renders_like_the_quad():
    quad = {"type": "quad", "corner": [-1, -1, 0], "edge1": [2, 0, 0], "edge2": [0, 2, 0], "material": "m"}
    mesh = {"type": "mesh", "vertices": [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]],
            "faces": [[0, 1, 2], [0, 2, 3]], "material": "m"}
    a, b = render(doc([quad])), render(doc([mesh]))
    np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-14)
    assert covered(a).sum() > 20


# --- transforms ----------------------------------------------------------------------------------

TRI = np.array([[1.0, 0, 0], [0, 1, 0], [1, 1, 1]])


def _vertices(transform):
    """The transformed vertices of an inline triangle, as the loader stores them."""
    s = jaxrt.scene_from_dict(doc([{"type": "mesh", "vertices": TRI.tolist(), "faces": [[0, 1, 2]],
                                    "transform": transform, "material": "m"}]))
    p = s.geometry.patches
    v0, e1, e2 = (np.asarray(a)[0] for a in (p.v0, p.e1, p.e2))
    return np.stack([v0, v0 + e1, v0 + e2])


def test_scale_number_and_vector():
    np.testing.assert_allclose(_vertices({"scale": 2.5}), 2.5 * TRI, atol=1e-15)
    np.testing.assert_allclose(_vertices({"scale": [1, 2, -3]}), TRI * [1, 2, -3], atol=1e-15)


def test_rotate_by_the_right_hand_rule_about_an_unnormalized_axis():
    # +90 degrees about +z takes +x to +y and +y to -x
    np.testing.assert_allclose(_vertices({"rotate": [0, 0, 5, 90]}), [[0, 1, 0], [-1, 0, 0], [-1, 1, 1]],
                               atol=1e-15)
    # +90 about +x takes +y to +z; 120 about (1,1,1) cycles the axes x -> y -> z
    np.testing.assert_allclose(_vertices({"rotate": [2, 0, 0, 90]}), [[1, 0, 0], [0, 0, 1], [1, -1, 1]],
                               atol=1e-15)
    np.testing.assert_allclose(_vertices({"rotate": [1, 1, 1, 120]}), [[0, 1, 0], [0, 0, 1], [1, 1, 1]],
                               atol=1e-15)
    r = rotation(np.array([0.3, -1.0, 2.0]), 37.0)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_transform_order_is_scale_then_rotate_then_translate():
    t = {"translate": [1, 2, 3], "rotate": [0, 0, 1, 90], "scale": [2, 1, 1]}  # key order must not matter
    # (1,0,0) -> scale (2,0,0) -> rotate (0,2,0) -> translate (1,4,3)
    want = np.array([[0, 2, 0], [-1, 0, 0], [-1, 2, 1]]) + [1, 2, 3]
    np.testing.assert_allclose(_vertices(t), want, atol=1e-14)


def test_matrix_maps_column_vectors_and_matches_scale_rotate_translate():
    m = [[0, -2, 0, 1], [2, 0, 0, 2], [0, 0, 2, 3], [0, 0, 0, 1]]  # scale 2, rotate z 90, translate (1, 2, 3)
    want = _vertices({"scale": 2, "rotate": [0, 0, 1, 90], "translate": [1, 2, 3]})
    np.testing.assert_allclose(_vertices({"matrix": m}), want, atol=1e-14)
    np.testing.assert_allclose(_vertices({"matrix": m}), TRI @ np.array(m)[:3, :3].T + [1, 2, 3], atol=1e-14)


def test_transformed_file_mesh_renders_like_transformed_analytic_triangles(tmp_path):
    trimesh.Trimesh(OCTA_V, OCTA_F, process=False).export(tmp_path / "octa.ply")
    t = {"scale": [1.2, 0.8, 1.0], "rotate": [0, 1, 0, 30], "translate": [0.1, -0.2, 0.3]}
    m = np.eye(4)
    m[:3, :3] = rotation(np.array([0, 1.0, 0]), 30) @ np.diag([1.2, 0.8, 1.0])
    v = OCTA_V @ m[:3, :3].T + [0.1, -0.2, 0.3]
    a = render(doc(triangles(v, OCTA_F)))
    b = render(doc([{"type": "mesh", "file": "octa.ply", "transform": t, "material": "m"}]), tmp_path)
    np.testing.assert_allclose(b, a, rtol=1e-11, atol=1e-13)


# --- smooth normals ------------------------------------------------------------------------------

def test_smooth_normals_are_trimesh_vertex_normals_of_the_transformed_mesh(tmp_path):
    ico = trimesh.creation.icosphere(subdivisions=1)
    ico.export(tmp_path / "ico.obj")
    t = {"scale": [1, 2, 0.5], "rotate": [1, 0, 0, 40]}
    s = jaxrt.scene_from_dict(doc([{"type": "mesh", "file": "ico.obj", "transform": t, "smooth": True,
                                    "material": "m"}]), base_dir=tmp_path)
    loaded = trimesh.load(tmp_path / "ico.obj", force="mesh")
    m = rotation(np.array([1.0, 0, 0]), 40) @ np.diag([1, 2, 0.5])
    v = np.asarray(loaded.vertices) @ m.T
    want = trimesh.Trimesh(v, loaded.faces, process=False).vertex_normals[loaded.faces]
    np.testing.assert_allclose(np.asarray(s.geometry.patches.normals), want, atol=1e-12)
    # not the original normals carried through the transform
    naive = loaded.vertex_normals[loaded.faces] @ m.T
    naive /= np.linalg.norm(naive, axis=-1, keepdims=True)
    assert np.abs(naive - want).max() > 0.1
    # flat: the face normal at all three corners
    s = jaxrt.scene_from_dict(doc([{"type": "mesh", "file": "ico.obj", "material": "m"}]), base_dir=tmp_path)
    fn = np.repeat(np.asarray(loaded.face_normals)[:, None], 3, axis=1)
    np.testing.assert_allclose(np.asarray(s.geometry.patches.normals), fn, atol=1e-12)


def test_smooth_icosphere_renders_closer_to_the_sphere_than_a_flat_one():
    ico = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    mesh = {"type": "mesh", "vertices": ico.vertices.tolist(), "faces": ico.faces.tolist(), "material": "m"}
    cam = {"eye": [0, 0, 3.2], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 45, "width": 16, "height": 16}
    sphere = render(doc([{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "m"}], camera=cam))
    flat = render(doc([mesh], camera=cam))
    smooth = render(doc([{**mesh, "smooth": True}], camera=cam))
    inside = covered(sphere) & covered(flat)
    assert inside.sum() > 50
    e_flat = np.abs(flat - sphere)[inside].mean()
    e_smooth = np.abs(smooth - sphere)[inside].mean()
    assert e_smooth < 0.6 * e_flat, (e_smooth, e_flat)


# --- errors --------------------------------------------------------------------------------------

def _err(shape, base_dir=".", file=None):
    with pytest.raises(jaxrt.SceneError) as e:
        jaxrt.scene_from_dict(doc([shape]), base_dir=base_dir, file=file)
    return e.value


INLINE = {"type": "mesh", "vertices": TRI.tolist(), "faces": [[0, 1, 2]], "material": "m"}


@pytest.mark.parametrize("change,field,problem", [
    ({"vertices": [[0, 0, 0], [1, 0, 0], [0, float("nan"), 0]]}, "shapes[0].vertices[2][1]", "finite"),
    ({"vertices": [[0, 0, 0], [1, 0, 0], [0, float("inf"), 0]]}, "shapes[0].vertices[2][1]", "finite"),
    ({"faces": [[0, 1, 3]]}, "shapes[0].faces", "out of range"),
    ({"faces": [[0, 1, 2], [0, -1, 2]]}, "shapes[0].faces", "out of range"),
    ({"faces": [[0, 1, 1.5]]}, "shapes[0].faces[0][2]", "integer"),
    ({"faces": [[0, 1]]}, "shapes[0].faces[0]", "3 numbers"),
    ({"vertices": [[0, 0], [1, 0], [0, 1]]}, "shapes[0].vertices[0]", "3 numbers"),
    ({"vertices": [], "faces": []}, "shapes[0].faces", "empty mesh"),
    ({"faces": []}, "shapes[0].faces", "empty mesh"),
    ({"vertices": "abc"}, "shapes[0].vertices", "expected a list"),
    ({"transform": {"matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]}},
     "shapes[0].transform.matrix", "last row"),
    ({"transform": {"matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]}}, "shapes[0].transform.matrix", "4 rows"),
    ({"transform": {"matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]]}},
     "shapes[0].transform.matrix", "singular"),
    ({"transform": {"matrix": np.eye(4).tolist(), "scale": 2}}, "shapes[0].transform", "not both"),
    ({"transform": {"scale": 0}}, "shapes[0].transform.scale", "non-zero"),
    ({"transform": {"scale": [1, 0, 1]}}, "shapes[0].transform.scale", "non-zero"),
    ({"transform": {"scale": "big"}}, "shapes[0].transform.scale", "number"),
    ({"transform": {"rotate": [0, 0, 0, 30]}}, "shapes[0].transform.rotate", "axis"),
    ({"transform": {"rotate": [0, 0, 1]}}, "shapes[0].transform.rotate", "4 numbers"),
    ({"transform": {"translate": [0, 0]}}, "shapes[0].transform.translate", "3 numbers"),
    ({"transform": {"shear": 1}}, "shapes[0].transform.shear", "unknown field"),
    ({"transform": [1, 2]}, "shapes[0].transform", "expected an object"),
    ({"smooth": 1}, "shapes[0].smooth", "true or false"),
    ({"file": "x.obj"}, "shapes[0]", "either 'file' or"),
    ({"colour": 1}, "shapes[0].colour", "unknown field"),
])
def test_inline_mesh_errors_name_the_field(change, field, problem):
    e = _err({**INLINE, **change}, file="s.json")
    assert (e.field, e.file) == (field, "s.json"), str(e)
    assert problem in e.problem, str(e)
    assert str(e) == f"s.json: {field}: {e.problem}"


def test_mesh_needs_vertices_and_faces_or_a_file():
    e = _err({"type": "mesh", "vertices": TRI.tolist(), "material": "m"})
    assert e.field == "shapes[0].faces" and "missing" in e.problem
    e = _err({"type": "mesh", "faces": [[0, 1, 2]], "material": "m"})
    assert e.field == "shapes[0].vertices" and "missing" in e.problem
    e = _err({"type": "mesh", "material": "m"})
    assert e.field == "shapes[0]"


def test_transform_on_other_shapes_is_an_unknown_field():
    for shape in ({"type": "sphere", "center": [0, 0, 0], "radius": 1},
                  {"type": "triangle", "vertices": TRI.tolist()}):
        e = _err({**shape, "material": "m", "transform": {"scale": 2}})
        assert e.field == "shapes[0].transform" and "unknown field" in e.problem


def test_file_mesh_errors_name_the_file_field(tmp_path):
    e = _err({"type": "mesh", "file": "missing.obj", "material": "m"}, tmp_path)
    assert e.field == "shapes[0].file" and "not found" in e.problem and "missing.obj" in e.problem
    (tmp_path / "bad.ply").write_text("this is not a mesh\n")
    e = _err({"type": "mesh", "file": "bad.ply", "material": "m"}, tmp_path)
    assert e.field == "shapes[0].file" and "cannot load" in e.problem
    (tmp_path / "empty.obj").write_text("# nothing\n")
    e = _err({"type": "mesh", "file": "empty.obj", "material": "m"}, tmp_path)
    assert e.field == "shapes[0].file" and "empty" in e.problem
    (tmp_path / "nan.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    e = _err({"type": "mesh", "file": "nan.obj", "material": "m"}, tmp_path)
    assert e.field == "shapes[0].file"
    e = _err({"type": "mesh", "file": 3, "material": "m"}, tmp_path)
    assert e.field == "shapes[0].file" and "string" in e.problem
    os.mkdir(tmp_path / "dir.obj")
    e = _err({"type": "mesh", "file": "dir.obj", "material": "m"}, tmp_path)
    assert e.field == "shapes[0].file"
