"""Textures (the scene format's "Textures"): the lookup against the definition, each shape kind's
texture coordinates against an independent NumPy renderer, textures at depth and in every route
against plain colours, texel gradients against finite differences, and the loader's errors."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.io
from jax.test_util import check_grads

import jaxrt
from jaxrt import _texture
from jaxrt._render import make_plan

RNG = np.random.default_rng(7)
TEX = RNG.uniform(0.05, 1.0, (3, 5, 3))  # rows from the top


def bilinear(tex, u, v):
    """The format's lookup, written from its words: texel (i, j), j from the bottom row, centred
    at ((i + 0.5) / W, (j + 0.5) / H); repeat wrapping; bilinear weights that wrap at the borders."""
    h, w, _ = tex.shape
    out = np.zeros((len(u), 3))
    for k, (uu, vv) in enumerate(zip(u, v)):
        x, y = (uu % 1.0) * w - 0.5, (vv % 1.0) * h - 0.5
        i, j = math.floor(x), math.floor(y)
        fx, fy = x - i, y - j
        texel = lambda i, j: tex[h - 1 - (j % h), i % w]
        out[k] = ((1 - fx) * (1 - fy) * texel(i, j) + fx * (1 - fy) * texel(i + 1, j)
                  + (1 - fx) * fy * texel(i, j + 1) + fx * fy * texel(i + 1, j + 1))
    return out


def test_lookup_reads_texel_centres_interpolates_between_them_and_repeats():
    h, w, _ = TEX.shape
    # every texel centre: texel (i, j) counted from the bottom row is array row h - 1 - j
    i, j = np.meshgrid(np.arange(w), np.arange(h), indexing="xy")
    u, v = ((i + 0.5) / w).ravel(), ((j + 0.5) / h).ravel()
    got = np.asarray(_texture.lookup(jnp.asarray(TEX), jnp.asarray(u), jnp.asarray(v)).stack())
    np.testing.assert_allclose(got, TEX[h - 1 - j.ravel(), i.ravel()], rtol=0, atol=1e-15)
    # anywhere, repeated (u + 3, v - 2 read the same), wrapping across every border
    u = np.concatenate([RNG.uniform(-3, 4, 200), [0.0, 1.0, -1e-17, 0.999999, 0.5 / w]])
    v = np.concatenate([RNG.uniform(-3, 4, 200), [0.0, 1.0, 1e-17, 0.5 / h, 1 - 0.5 / h]])
    got = np.asarray(_texture.lookup(jnp.asarray(TEX), jnp.asarray(u), jnp.asarray(v)).stack())
    np.testing.assert_allclose(got, bilinear(TEX, u, v), rtol=0, atol=1e-12)
    shifted = np.asarray(_texture.lookup(jnp.asarray(TEX), jnp.asarray(u + 3), jnp.asarray(v - 2)).stack())
    np.testing.assert_allclose(shifted, got, rtol=0, atol=1e-12)
    # a non-finite coordinate reads as 0 (finite, never NaN)
    bad = np.array([np.nan, np.inf, -np.inf, 1e300])
    got = np.asarray(_texture.lookup(jnp.asarray(TEX), jnp.asarray(bad), jnp.asarray(bad[::-1])).stack())
    assert np.all(np.isfinite(got))


# --- an independent renderer of one textured surface under ambient light -------------------------

W, H, FOV = 12, 9, 50.0


def numpy_rays(eye, look_at, up):
    """The format's pinhole camera, pixel centres (row 0 at the top)."""
    eye, look_at, up = (np.asarray(a, float) for a in (eye, look_at, up))
    f = (look_at - eye) / np.linalg.norm(look_at - eye)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    tu = np.cross(r, f)
    t = math.tan(math.radians(FOV) / 2)
    y, x = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    a = (2 * x / W - 1) * t * W / H
    b = (1 - 2 * y / H) * t
    d = f + a[..., None] * r + b[..., None] * tu
    return eye, d / np.linalg.norm(d, axis=-1, keepdims=True)


def scene(shape, rho, *, eye=(0.3, 2.5, 3.0), look_at=(0, 0, 0), **extra):
    return {"format": 1,
            "camera": {"eye": list(eye), "look_at": list(look_at), "up": [0, 1, 0], "fov": FOV, "width": W,
                       "height": H},
            "render": {"spp": 1, "sampler": "center", "max_depth": 0},
            "ambient": math.pi, "materials": {"m": {"rho": rho}, **extra.pop("materials", {})},
            "shapes": [shape, *extra.pop("shapes", [])], **extra}


def constant(tex=TEX):
    return {"texture": {"width": tex.shape[1], "height": tex.shape[0], "value": 0.0}}


def render(doc, tex=TEX, **kw):
    s = jaxrt.scene_from_dict(doc)
    return np.asarray(jaxrt.render(s, {"m.rho": tex}, **kw))


def test_quad_uv_is_s_t_along_its_edges():
    corner, e1, e2 = np.array([-1.0, 0, 1.2]), np.array([2.2, 0, 0.3]), np.array([0.2, 0.1, -2.0])
    doc = scene({"type": "quad", "corner": list(corner), "edge1": list(e1), "edge2": list(e2), "material": "m"},
                constant(), background=0.25)
    o, d = numpy_rays(doc["camera"]["eye"], doc["camera"]["look_at"], [0, 1, 0])
    n = np.cross(e1, e2)
    t = ((corner - o) @ n) / (d @ n)
    x = o + d * t[..., None]
    st = np.linalg.lstsq(np.stack([e1, e2], 1), (x - corner).reshape(-1, 3).T, rcond=None)[0].T
    inside = np.all((st >= 0) & (st <= 1), axis=1)
    assert 0.15 < inside.mean() < 1  # the quad and the background are both in view
    want = np.where(inside[:, None], bilinear(TEX, st[:, 0], st[:, 1]), 0.25).reshape(H, W, 3)
    np.testing.assert_allclose(render(doc), want, rtol=0, atol=1e-9)


def test_sphere_uv_has_v_1_at_the_top_and_the_seam_on_minus_z():
    c, rad = np.array([0.1, -0.2, 0.0]), 1.1
    for eye in [(0.3, 2.5, 3.0), (0.5, -1.0, -3.5)]:  # from above +z, and from below -z (the seam)
        doc = scene({"type": "sphere", "center": list(c), "radius": rad, "material": "m"}, constant(),
                    eye=eye, look_at=list(c))
        o, d = numpy_rays(eye, c, [0, 1, 0])
        oc = o - c
        bq = d @ oc
        disc = bq * bq - (oc @ oc - rad * rad)
        t = -bq - np.sqrt(np.maximum(disc, 0))
        n = (o + d * t[..., None] - c) / rad
        u = 0.5 + np.arctan2(n[..., 0], n[..., 2]) / (2 * np.pi)
        v = 0.5 + np.arcsin(np.clip(n[..., 1], -1, 1)) / np.pi
        want = np.where((disc > 0)[..., None], bilinear(TEX, u.ravel(), v.ravel()).reshape(H, W, 3), 0.0)
        np.testing.assert_allclose(render(doc), want, rtol=0, atol=1e-9)


def _barycentric_reference(doc, verts, uvs):
    o, d = numpy_rays(doc["camera"]["eye"], doc["camera"]["look_at"], [0, 1, 0])
    a, b, c = (np.asarray(p, float) for p in verts)
    e1, e2 = b - a, c - a
    n = np.cross(e1, e2)
    x = o + d * (((a - o) @ n) / (d @ n))[..., None]
    st = np.linalg.lstsq(np.stack([e1, e2], 1), (x - a).reshape(-1, 3).T, rcond=None)[0].T
    inside = np.all(st >= 0, axis=1) & (st.sum(1) <= 1)
    uv0, uv1, uv2 = (np.asarray(p, float) for p in uvs)
    uv = uv0 + st[:, :1] * (uv1 - uv0) + st[:, 1:] * (uv2 - uv0)
    return np.where(inside[:, None], bilinear(TEX, uv[:, 0], uv[:, 1]), 0.0).reshape(H, W, 3), inside


TRI = [[-1.5, 0, 1], [1.5, 0, 1.2], [0, 0.2, -1.5]]


def test_triangle_uv_defaults_to_its_edges_and_takes_inline_uv():
    for uv in (None, [[0.1, 0.9], [1.7, 0.2], [-0.4, 1.3]]):
        shape = {"type": "triangle", "vertices": TRI, "material": "m"}
        if uv is not None:
            shape["uv"] = uv
        doc = scene(shape, constant())
        want, inside = _barycentric_reference(doc, TRI, uv or [[0, 0], [1, 0], [0, 1]])
        assert inside.mean() > 0.1
        np.testing.assert_allclose(render(doc), want, rtol=0, atol=1e-9)


def test_mesh_uv_inline_and_from_an_obj_file_with_a_seam(tmp_path):
    uv = [[0.2, 0.1], [0.9, 0.3], [0.5, 1.4]]
    inline = scene({"type": "mesh", "vertices": TRI, "faces": [[0, 1, 2]], "uv": uv, "material": "m"}, constant())
    want, _ = _barycentric_reference(inline, TRI, uv)
    np.testing.assert_allclose(render(inline), want, rtol=0, atol=1e-9)
    # two triangles sharing an edge whose shared vertex has a different vt in each face (a seam)
    quad = [[-1.5, 0, 1], [1.5, 0, 1], [1.5, 0, -1], [-1.5, 0, -1]]
    vt = [[0, 0], [1, 0], [1, 1], [0, 1], [0.3, 0.6]]
    (tmp_path / "seam.obj").write_text(
        "".join(f"v {x} {y} {z}\n" for x, y, z in quad) + "".join(f"vt {a} {b}\n" for a, b in vt)
        + "f 1/1 2/2 3/3\nf 1/5 3/3 4/4\n")
    doc = scene({"type": "mesh", "file": "seam.obj", "material": "m"}, constant())
    (tmp_path / "s.json").write_text(json.dumps(doc))
    got = np.asarray(jaxrt.render(jaxrt.load_scene(tmp_path / "s.json"), {"m.rho": TEX}))
    first, in1 = _barycentric_reference(doc, [quad[0], quad[1], quad[2]], [vt[0], vt[1], vt[2]])
    second, in2 = _barycentric_reference(doc, [quad[0], quad[2], quad[3]], [vt[4], vt[2], vt[3]])
    want = np.where(in1.reshape(H, W, 1), first, second)
    assert in1.any() and in2.any()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


# --- textures at depth and in every route, against plain colours ------------------------------------

def _glass_mirror_scene(textured: bool, n_floor=1):
    """A floor (a quad, or a mesh of ``n_floor`` x ``n_floor`` quads), a mirror ball and a glass ball
    (with textured rho_r and rho_t), lit: each colour field a constant texture or its colour."""
    colour = {"floor.rho": [0.6, 0.4, 0.2], "floor.rho_s": 0.3, "ball.rho_r": [0.9, 0.8, 0.7],
              "glass.rho_t": [0.9, 0.95, 1.0], "glass.rho_r": 0.1}
    field = lambda path: ({"texture": {"width": 4, "height": 3, "value": colour[path]}, "scale": [1.0, 0.5, 2.0]}
                          if textured else np.multiply(colour[path], [1.0, 0.5, 2.0]).tolist())
    mats = {"floor": {"rho": field("floor.rho"), "rho_s": field("floor.rho_s"), "p": 20},
            "ball": {"rho": 0.1, "rho_r": field("ball.rho_r")},
            "glass": {"rho_t": field("glass.rho_t"), "rho_r": field("glass.rho_r"), "eta": 1.4}}
    k = n_floor
    xs = np.linspace(-3, 3, k + 1)
    verts = [[x, -1.0, z] for z in xs for x in xs]
    faces = [f for j in range(k) for i in range(k) for f in
             ([j * (k + 1) + i, (j + 1) * (k + 1) + i + 1, j * (k + 1) + i + 1],
              [j * (k + 1) + i, (j + 1) * (k + 1) + i, (j + 1) * (k + 1) + i + 1])]
    uv = [[(x + 3) / 6, (z + 3) / 6] for z in xs for x in xs]
    floor = ({"type": "quad", "corner": [-3, -1, 3], "edge1": [6, 0, 0], "edge2": [0, 0, -6], "material": "floor"}
             if k == 1 else {"type": "mesh", "vertices": verts, "faces": faces, "uv": uv, "material": "floor"})
    return {"format": 1,
            "camera": {"eye": [0, 1.5, 5], "look_at": [0, -0.3, 0], "up": [0, 1, 0], "fov": 45, "width": 16,
                       "height": 12},
            "render": {"spp": 1, "sampler": "center", "max_depth": 3},
            "ambient": 0.2, "background": [0.1, 0.2, 0.3], "materials": mats,
            "shapes": [floor, {"type": "sphere", "center": [-0.8, 0, 0], "radius": 0.7, "material": "ball"},
                       {"type": "sphere", "center": [0.9, 0, 0.2], "radius": 0.7, "material": "glass"}],
            "lights": [{"type": "point", "position": [2, 4, 3], "power": 300}]}


def _plain_and_textured(floor_quads=1):
    plain = jaxrt.scene_from_dict(_glass_mirror_scene(False, floor_quads))
    textured = jaxrt.scene_from_dict(_glass_mirror_scene(True, floor_quads))
    assert len(textured.textures) == 5 and not plain.textures
    return plain, textured


def test_constant_textures_render_as_their_colours_at_every_depth():
    """Seen directly, in a mirror and through glass, as rho, rho_s, rho_r and rho_t (and scaled)."""
    plain, textured = _plain_and_textured()
    want = np.asarray(jaxrt.render(plain))
    assert want.std() > 0.05  # a scene with something in it
    np.testing.assert_allclose(np.asarray(jaxrt.render(textured)), want, rtol=1e-12, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("route", ["bvh and embree", "tiles and batches"])
def test_constant_textures_render_as_their_colours_in_every_route(route):
    if route == "tiles and batches":
        plain, textured = _plain_and_textured()
        want = np.asarray(jaxrt.render(plain))
        np.testing.assert_allclose(np.asarray(jaxrt.render(textured, tile=5)), want, rtol=1e-12, atol=1e-12)
        tex = jaxrt.parameters(textured)["floor.rho"]
        batch = np.asarray(jaxrt.render_batch(textured, {"floor.rho": jnp.stack([tex, 0.5 * tex])}))
        np.testing.assert_allclose(batch[0], want, rtol=1e-12, atol=1e-12)
        half = np.asarray(jaxrt.render(plain, {"floor.rho": 0.5 * np.asarray(plain.params["floor.rho"])}))
        np.testing.assert_allclose(batch[1], half, rtol=1e-12, atol=1e-12)
        return
    plain, textured = _plain_and_textured(6)  # a mesh floor of 72 triangles
    want = np.asarray(jaxrt.render(plain, accel="brute"))
    assert want.std() > 0.05
    routes = ["bvh"] + (["embree"] if jaxrt.geometry._embree.available() else [])
    for accel in routes:
        np.testing.assert_allclose(np.asarray(jaxrt.render(textured, accel=accel)), want, rtol=1e-12, atol=1e-12,
                                   err_msg=accel)


def test_a_scene_without_textures_traces_no_texture_coordinates():
    s = jaxrt.scene_from_dict(_glass_mirror_scene(False))
    assert make_plan(s).textures == () and s.geometry.patches.uv is None
    t = jaxrt.scene_from_dict(_glass_mirror_scene(True))
    assert len(make_plan(t).textures) == 5 and t.geometry.patches.uv.shape == (1, 3, 2)


# --- texel gradients ---------------------------------------------------------------------------------

def _mirror_scene():
    """The textured floor seen directly and in a mirror ball whose rho_r is a texture too (no
    glass: one level of mirror rays)."""
    d = _glass_mirror_scene(True)
    d["shapes"] = d["shapes"][:2]
    d["render"]["max_depth"] = 1
    return d


@pytest.mark.slow  # 40 s of compiles (jvp, vjp and the forward program of a mirror scene)
def test_texel_gradients_match_finite_differences_in_both_modes():
    """Every texel of a texture seen directly and in a mirror (``floor.rho``), and of a textured
    mirror weight (``ball.rho_r``), in float64: jax.grad and jax.jvp against central differences.
    (Through glass and at depth 3 the lookup is the same code: the renders above check it there,
    and the texels' scale.)"""
    s = jaxrt.scene_from_dict(_mirror_scene())
    p = jaxrt.parameters(s)
    const = {k: p[k] for k in ("floor.rho", "ball.rho_r")}
    w = jnp.asarray(RNG.uniform(0, 1, (12, 16, 3)))

    def f(tex):
        return jnp.sum(w * jaxrt.render(s, tex))

    varied = {k: v + jnp.asarray(RNG.uniform(0, 0.2, v.shape)) for k, v in const.items()}
    check_grads(f, (varied,), order=1, modes=("fwd", "rev"), eps=1e-4, atol=1e-7, rtol=1e-6)
    g = jax.grad(f)(const)
    assert all(np.all(np.isfinite(a)) for a in g.values())
    assert np.count_nonzero(np.asarray(g["floor.rho"])) > 30  # the floor's texels are seen
    assert np.count_nonzero(np.asarray(g["ball.rho_r"])) > 3  # and the mirror's


def test_texture_paths_name_every_texel_and_refuse_a_channel():
    s = jaxrt.scene_from_dict(_glass_mirror_scene(True))
    assert jaxrt.parameters(s)["floor.rho"].shape == (3, 4, 3)
    with pytest.raises(jaxrt.PathError, match=r"texture of shape \(3, 4, 3\).*no channel \[1\]"):
        jaxrt.parse_path("floor.rho[1]", s.params)
    # a scalar override fills the texture
    one = np.asarray(jaxrt.render(s, {"floor.rho": 0.5, "floor.rho_s": 0.0}))
    two = np.asarray(jaxrt.render(s, {"floor.rho": jnp.full((3, 4, 3), 0.5), "floor.rho_s": jnp.zeros((3, 4, 3))}))
    np.testing.assert_array_equal(one, two)


# --- files and errors ----------------------------------------------------------------------------------

def test_png_textures_are_srgb_decoded_and_exr_textures_read_as_stored(tmp_path):
    rgb8 = RNG.integers(0, 256, (3, 5, 3), dtype=np.uint8)
    skimage.io.imsave(tmp_path / "t8.png", rgb8, check_contrast=False)
    grey16 = RNG.integers(0, 65536, (3, 5), dtype=np.uint16)
    skimage.io.imsave(tmp_path / "g16.png", grey16, check_contrast=False)
    rgba = np.concatenate([rgb8, np.full((3, 5, 1), 7, np.uint8)], axis=2)
    skimage.io.imsave(tmp_path / "rgba.png", rgba, check_contrast=False)
    lin = RNG.uniform(0, 4, (3, 5, 3)).astype(np.float32)
    jaxrt.save_image(tmp_path / "t.exr", lin)
    srgb = lambda y: np.where(y <= 0.04045, y / 12.92, ((y + 0.055) / 1.055) ** 2.4)
    want = {"t8.png": srgb(rgb8 / 255.0), "g16.png": np.repeat(srgb(grey16 / 65535.0)[..., None], 3, 2),
            "rgba.png": srgb(rgb8 / 255.0), "t.exr": lin}
    for name, texels in want.items():
        doc = scene({"type": "quad", "corner": [-1, 0, 1], "edge1": [2, 0, 0], "edge2": [0, 0, -2], "material": "m"},
                    {"texture": name, "scale": [1, 2, 3]})
        (tmp_path / "s.json").write_text(json.dumps(doc))
        s = jaxrt.load_scene(tmp_path / "s.json")
        np.testing.assert_allclose(s.params["m.rho"], texels, rtol=1e-6, atol=1e-7)
        assert s.textures[0].scale == (1.0, 2.0, 3.0)
