"""Agreement of ``jaxrt.render`` with Mitsuba 3 (through ``jaxrt_tools.mitsuba``) on small scenes.

Each test renders one scene with both renderers, with the same pixel sample positions on both
sides, and bounds the difference with a tolerance explained where it is set.  Every test prints
(``pytest -s``) and records (``record_property``, visible in JUnit XML) its largest difference.

Mitsuba computes our quantity as ``jaxrt_tools/mitsuba.py`` describes: one pass per light, a
background pass with every diffuse ``rho`` set to 0, the ``direct`` integrator for diffuse-only
scenes and the ``path`` integrator (depth offset +2 with diffuse materials, +1 without) for
mirrors and glass.  Deterministic scenes use the ``scalar_rgb`` variant (for these tiny images
it is faster than ``llvm_ad_rgb``, whose kernels are compiled first); the glass scene, which
needs many samples, uses ``llvm_ad_rgb`` when it is available.  Ours renders in float64
(``conftest.py``), Mitsuba in float32.
"""

import math
import os

import numpy as np
import pytest

pytest.importorskip("mitsuba")
import jaxrt  # noqa: E402
from jaxrt_tools import mitsuba as jm  # noqa: E402

# Dr.Jit with an older libLLVM (Debian's 15) sets llvm_ad_rgb but aborts the whole process in
# its first kernel, so that variant is used only with the libLLVM 19 the bridge points it at.
LLVM = (os.environ.get("DRJIT_LIBLLVM_PATH", jm.LIBLLVM19) == jm.LIBLLVM19 and os.path.exists(jm.LIBLLVM19)
        and jm.available("llvm_ad_rgb"))
VARIANT = "scalar_rgb" if jm.available("scalar_rgb") else "llvm_ad_rgb" if LLVM else None  # probed last: set
GLASS_VARIANT = "llvm_ad_rgb" if LLVM else VARIANT
pytestmark = [pytest.mark.slow,  # cross-checks against Mitsuba 3 at high spp
              pytest.mark.skipif(VARIANT is None, reason="no Mitsuba variant (scalar_rgb, llvm_ad_rgb) can be set")]


@pytest.fixture(autouse=True, scope="module")
def _leave_the_deterministic_variant_set():
    """The glass test switches Mitsuba's (global) variant; other modules expect scalar_rgb."""
    yield
    jm.available(VARIANT)


FLOOR = {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"}


def ours(doc, base_dir=".", **kw):
    return np.asarray(jaxrt.render(jaxrt.scene_from_dict(doc, base_dir=base_dir), **kw), np.float64)


def mitsuba(doc, variant=None, **kw):
    return np.asarray(jm.render(doc, variant=variant or VARIANT, **kw), np.float64)


def stats(a, b, mask=None):
    """Largest and RMS difference (over pixels and channels), and pixel counts over 1e-4 and 1e-3."""
    d = np.abs(a - b)
    if mask is not None:
        d = d[mask]
    px = d.reshape(-1, 3).max(-1)
    return {"max": float(d.max(initial=0.0)), "rms": float(np.sqrt(np.mean(d**2))) if d.size else 0.0,
            "over_1e-4": int((px > 1e-4).sum()), "over_1e-3": int((px > 1e-3).sum()), "pixels": int(px.size)}


def report(record_property, name, s):
    print(f"\n{name}: " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in s.items()))
    for k, v in s.items():
        record_property(f"{name}.{k}", v)


# ----------------------------------------------------------------------------- (1) diffuse, two lights, shadows


def test_diffuse_point_and_directional_light_with_hard_shadows(record_property):
    """Floor, wall, two spheres (one resting on the floor: a contact point, where shadow-ray
    offsets matter most), a point and a directional light.  Direct integrator, centre sampler.

    Away from shadow boundaries both renderers compute the same closed expression per pixel,
    so the only difference is float32 (Mitsuba) vs float64 (ours): ~1e-5.  A pixel centre
    whose shadow ray passes within an offset of an occluder can be lit in one renderer and
    shadowed in the other (ours skips hits nearer than ``epsilon = 1e-4 * scene size`` and
    ends point-light segments ``epsilon`` early; Mitsuba offsets by ``~(1 + |p|) * 9e-5``
    along the normal), so up to 1% of the pixels may differ by more than 1e-3.
    """
    doc = {"camera": {"eye": [0.4, 1.3, 4.2], "look_at": [0, 0.4, 0], "up": [0, 1, 0], "fov": 38,
                      "width": 64, "height": 48},
           "materials": {"floor": {"rho": [0.7, 0.7, 0.65]}, "red": {"rho": [0.6, 0.1, 0.1]},
                         "blue": {"rho": [0.1, 0.2, 0.7]}, "wall": {"rho": 0.5}},
           "shapes": [FLOOR,
                      {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "red"},
                      {"type": "sphere", "center": [0.7, 0.45, 0.4], "radius": 0.35, "material": "blue"},
                      {"type": "quad", "corner": [-2, 0, -1.2], "edge1": [4, 0, 0], "edge2": [0, 2, 0],
                       "material": "wall"}],
           "lights": [{"type": "point", "position": [1.5, 3, 2.5], "power": [300, 280, 260]},
                      {"type": "directional", "direction": [-1, 2, 1.5], "irradiance": [0.9, 0.95, 1.0]}]}
    a, b = ours(doc), mitsuba(doc)
    # shadow-boundary pixels: black in one light's own pass with a lit 4-neighbour in it
    boundary = np.zeros(a.shape[:2], bool)
    for light in doc["lights"]:
        p = mitsuba(dict(doc, lights=[light])).max(-1)
        dark = p == 0
        lit = np.zeros_like(dark)
        lit[1:] |= p[:-1] > 0
        lit[:-1] |= p[1:] > 0
        lit[:, 1:] |= p[:, :-1] > 0
        lit[:, :-1] |= p[:, 1:] > 0
        boundary |= dark & lit
    s = stats(a, b)
    s["boundary_pixels"] = int(boundary.sum())
    s["max_off_boundary"] = stats(a, b, ~boundary)["max"]
    report(record_property, "diffuse", s)
    assert a.min() >= 0 and a.max() > 0.1 and boundary.sum() > 50  # a lit scene with shadow edges
    assert s["over_1e-3"] <= 0.01 * s["pixels"]
    assert s["max_off_boundary"] < 1e-4
    assert s["rms"] < 2e-5


# ----------------------------------------------------------------------------- (2) mirrors


def test_mirror_floor_reflects_a_lit_diffuse_sphere_and_the_background(record_property):
    """A coloured mirror quad (rho_r only) under a diffuse sphere, two lights, a coloured
    background, our max_depth 1 (Mitsuba: path, max_depth 3 for the light passes, 2 for the
    background pass).  Only one diffuse shape, so Mitsuba's extra paths (diffuse
    interreflection) need 4 segments and are cut by the depth.

    Directly seen pixels agree to float32 precision.  In the reflection, Mitsuba starts the
    reflected ray ``(1 + max|p|) * 8.9e-5`` (here ~2e-4) above the mirror (its
    ``spawn_ray``), which reflects like a mirror raised by about half that: the reflected
    sphere moves by ~1e-4 and its shading by up to ~3e-4 (checked against a numpy ray cast of one
    pixel during development: ours matched it to 1e-15, Mitsuba's reflected ray origin had
    y = 1.9e-4).  Hence 1e-3 there, and the test checks the explanation.
    """
    doc = {"camera": {"eye": [0, 1.4, 4], "look_at": [0, 0.3, 0], "up": [0, 1, 0], "fov": 40,
                      "width": 64, "height": 48},
           "render": {"epsilon": 5e-4},  # ~ the default, fixed: the raised copy below reuses the program
           "background": [0.2, 0.3, 0.5],
           "materials": {"mirror": {"rho_r": [0.9, 0.85, 0.8]}, "red": {"rho": [0.7, 0.2, 0.1]}},
           "shapes": [{"type": "quad", "corner": [-2, 0, 2], "edge1": [4, 0, 0], "edge2": [0, 0, -4],
                       "material": "mirror"},
                      {"type": "sphere", "center": [0.2, 0.6, 0], "radius": 0.5, "material": "red"}],
           "lights": [{"type": "point", "position": [1.5, 3, 2], "power": 200},
                      {"type": "directional", "direction": [-1, 1.5, 0.5], "irradiance": 0.8}]}
    a, b = ours(doc, max_depth=1), mitsuba(doc, max_depth=1)
    direct = mitsuba(doc, max_depth=0)
    reflected = np.abs(b - direct).max(-1) > 0  # pixels that see something in the mirror
    sphere_in_mirror = reflected & (b[..., 0] > b[..., 2] + 0.01)  # reddish: the lit sphere, not the sky
    # the explanation: Mitsuba's reflected rays start ~2e-4 above the mirror, which reflects
    # like a mirror raised by half that; raising ours by 1e-4 removes most of the difference
    raised = dict(doc, shapes=[dict(doc["shapes"][0], corner=[-2, 1e-4, 2])] + doc["shapes"][1:])
    c = ours(raised, max_depth=1)
    s = stats(a, b)
    s["reflected_pixels"], s["sphere_in_mirror_pixels"] = int(reflected.sum()), int(sphere_in_mirror.sum())
    s["max_direct"] = stats(a, b, ~reflected)["max"]
    s["max_sphere_in_mirror"] = stats(a, b, sphere_in_mirror)["max"]
    s["max_sphere_in_mirror_raised"] = stats(c, b, sphere_in_mirror)["max"]
    report(record_property, "mirror_floor", s)
    assert reflected.sum() > 1000 and sphere_in_mirror.sum() > 50
    assert s["max_direct"] < 1e-4
    assert s["max"] < 1e-3 and s["rms"] < 1e-4
    assert s["max_sphere_in_mirror_raised"] < 1e-4 < s["max_sphere_in_mirror"]


def test_three_mirror_spheres_interreflect_to_depth_three(record_property):
    """Three nearly touching mirror spheres with different coloured rho_r over a black quad,
    in front of a coloured background, seen through a narrow field of view aimed at the gaps,
    our max_depth 3 (Mitsuba: path, max_depth 4).  Every pixel is ``background * product of
    the rho_r met``, or 0, so Mitsuba's ray offset (see the mirror-floor test) only matters
    where a reflected ray grazes an edge.  Mitsuba at depth 2 differs from depth 3 on dozens
    of pixels, so the third bounce is compared too."""
    doc = {"camera": {"eye": [0, 0.25, 3.2], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 12,
                      "width": 64, "height": 48},
           "background": [0.9, 0.7, 0.5],
           "materials": {"a": {"rho_r": [0.9, 0.6, 0.3]}, "b": {"rho_r": [0.3, 0.6, 0.9]},
                         "c": {"rho_r": [0.8, 0.8, 0.5]}, "black": {}},
           "shapes": [{"type": "sphere", "center": [-0.51, 0, 0], "radius": 0.5, "material": "a"},
                      {"type": "sphere", "center": [0.51, 0.08, 0], "radius": 0.5, "material": "b"},
                      {"type": "sphere", "center": [0, 0.1, -0.9], "radius": 0.45, "material": "c"},
                      {"type": "quad", "corner": [-3, -0.55, 3], "edge1": [6, 0, 0], "edge2": [0, 0, -6],
                       "material": "black"}],
           "lights": []}
    a, b = ours(doc, max_depth=3), mitsuba(doc, max_depth=3)
    third = np.abs(b - mitsuba(doc, max_depth=2)).max(-1) > 1e-3
    s = stats(a, b)
    s["third_bounce_pixels"] = int(third.sum())
    s["max_third_bounce"] = stats(a, b, third)["max"]
    report(record_property, "mirror_spheres", s)
    assert third.sum() >= 40
    assert s["over_1e-4"] <= 3 and s["rms"] < 1e-4  # at most a few edge pixels
    assert s["max_third_bounce"] < 1e-4


# ----------------------------------------------------------------------------- (3) glass


def sees_sphere(cam, spp, center, radius):
    """Pixels where a ray through one of the ``grid`` sample positions meets the sphere
    (the format's pinhole, in numpy)."""
    n, w, h = math.isqrt(spp), cam["width"], cam["height"]
    cells = (np.arange(n) + 0.5) / n
    ys = (np.arange(h)[:, None, None, None] + cells[None, None, :, None]) * np.ones((1, w, 1, n))
    xs = (np.arange(w)[None, :, None, None] + cells[None, None, None, :]) * np.ones((h, 1, n, 1))
    eye = np.asarray(cam["eye"], float)
    f = np.asarray(cam["look_at"], float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, cam["up"])
    r /= np.linalg.norm(r)
    t = math.tan(math.radians(cam["fov"]) / 2)
    d = f + ((2 * xs / w - 1) * t * w / h)[..., None] * r + ((1 - 2 * ys / h) * t)[..., None] * np.cross(r, f)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    oc = eye - np.asarray(center, float)
    b = d @ oc
    hit = (b * b - (oc @ oc - radius**2) > 0) & (b < 0)
    return hit.any(axis=(2, 3))


def test_glass_sphere_with_exact_fresnel(record_property):
    """A glass sphere (rho_r = rho_t = 1, eta 1.5, exact Fresnel) in front of a coloured
    background, a black strip behind it and a black floor below, our max_depth 4 (Mitsuba:
    path, max_depth 5).  Both use the grid sampler (Mitsuba's jitter-free ``stratified``):
    the same N pixel sample positions.  Ours is exact (every branch, ``wavefront`` with no
    dropped weight); Mitsuba picks reflection or refraction at random (probability F), so it
    is compared statistically.

    Variance model: with rho_r = rho_t = 1 Mitsuba's path weight is 1 whenever it leaves the
    glass (the ``(eta1/eta2)^2`` factors cancel), so one sample is ``background * X`` with
    ``X`` in {0, 1} (black, or cut by the depth) and ``P(X = 1) = q``, where ``q = ours /
    background`` is the pixel's exact value.  Its per-pixel standard error is then at most
    ``background * sqrt(q (1 - q) / (N - 1))`` (Bernoulli; Mitsuba's permuted strata are a
    Latin hypercube, which is never worse than N/(N-1) times independent sampling).  Its
    jitter-free strata choose each lobe with a probability rounded to a multiple of 1/N, a
    bias below ``0.5 / N * background`` per decision, which changes sign across the sphere
    as F varies (at the centre, F = 0.04 and 0.04 N = 23.04 strata: 6e-5).  The image RMS
    stays under 1.5x the ``0.074 / sqrt(N)`` seen for glass scenes like this one, and the
    mean error over the glass within 4 standard errors of that figure.
    """
    n_spp = 576  # 24 x 24; ours: 32x24 px x 576 samples, exact
    bg = np.array([0.9, 0.8, 0.6])
    doc = {"camera": {"eye": [0, 0.2, 4], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 30,
                      "width": 32, "height": 24},
           "render": {"sampler": "grid"},
           "background": bg.tolist(),
           "materials": {"glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5}, "black": {}},
           "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 0.8, "material": "glass"},
                      {"type": "quad", "corner": [-0.25, -3, -2], "edge1": [0.5, 0, 0], "edge2": [0, 6, 0],
                       "material": "black"},
                      {"type": "quad", "corner": [-3, -0.9, 3], "edge1": [6, 0, 0], "edge2": [0, 0, -6],
                       "material": "black"}],
           "lights": []}
    scene = jaxrt.scene_from_dict(doc)
    a, info = jaxrt.render(scene, spp=n_spp, max_depth=4, return_info=True)
    a = np.asarray(a, np.float64)
    assert float(info["dropped_weight"]) == 0.0  # the wavefront kept every branch: exact
    glass = sees_sphere(doc["camera"], n_spp, [0, 0, 0], 0.8)  # every other pixel is exact
    b = mitsuba(doc, variant=GLASS_VARIANT, spp=n_spp, max_depth=4, seed=0)

    q = np.clip(a / bg, 0, 1).mean(-1)[glass]
    sigma = np.sqrt(q * (1 - q) / (n_spp - 1))  # standard error of b / bg per glass pixel
    e = ((b - a) / bg).mean(-1)[glass]  # the same in every channel: one path serves all three
    z = e / np.maximum(sigma, 0.5 / n_spp)
    mean_z = e.sum() / np.sqrt((sigma**2).sum())
    # radial bins over the sphere's image: centre, middle, rim (grazing Fresnel)
    ys, xs = np.nonzero(glass)
    r = np.hypot(ys - ys.mean(), xs - xs.mean())
    bins = np.minimum((3 * r / (r.max() + 1e-9)).astype(int), 2)
    bin_z = [float(e[bins == k].sum() / np.sqrt((sigma[bins == k] ** 2).sum())) for k in range(3)]
    s = stats(a, b)
    s.update(glass_pixels=int(glass.sum()), max_clear=stats(a, b, ~glass)["max"],
             mean_err=float((b - a)[glass].mean()), rms_glass=float(np.sqrt(((b - a)[glass] ** 2).mean())),
             rms_pred_all=0.074 / math.sqrt(n_spp), mean_z=float(mean_z), bin_z=bin_z,
             max_abs_z=float(np.abs(z).max()), mean_z2=float((z**2).mean()))
    report(record_property, "glass", s)
    assert glass.sum() > 200 and (q > 0.2).sum() > 20 and (q < 0.1).sum() > 20  # bright rim, dark centre
    assert s["max_clear"] < 1e-4  # background and black quads: exact
    assert s["rms"] < 1.5 * 0.074 / math.sqrt(n_spp)
    rms_glass_pred = 0.074 / math.sqrt(n_spp) * math.sqrt(glass.size / glass.sum())  # the image RMS is all glass
    assert abs(s["mean_err"]) < 4 * rms_glass_pred / math.sqrt(glass.sum())
    assert abs(mean_z) < 4 and all(abs(v) < 4 for v in bin_z)  # no bias, overall or by radius
    assert s["mean_z2"] < 1.2 and s["max_abs_z"] < 6  # no pixel far outside its noise


# ----------------------------------------------------------------------------- (4) meshes


def test_triangle_meshes_flat_and_smooth(tmp_path, record_property):
    """Two icospheres (320 faces) read from a PLY file, one flat and one smooth (trimesh's
    vertex normals on both sides), rotated, scaled and moved, on a floor, under a point and a
    directional light; direct integrator, centre sampler.  Mitsuba gets the transformed
    triangles (and for the smooth one their vertex normals) as a PLY file from the bridge.
    Tolerances as for the diffuse scene (shadow edges on the floor, and the terminator of the
    smooth mesh, where the shading normal faces the light but the face does not, may differ
    with the ray offsets)."""
    import trimesh
    trimesh.creation.icosphere(subdivisions=2).export(tmp_path / "ico.ply")
    smooth = {"type": "mesh", "file": "ico.ply", "material": "b", "smooth": True,
              "transform": {"scale": 0.6, "rotate": [0, 1, 1, -40], "translate": [0.75, 0.6, 0.2]}}
    doc = {"camera": {"eye": [0, 1.6, 4], "look_at": [0, 0.5, 0], "up": [0, 1, 0], "fov": 36,
                      "width": 64, "height": 48},
           "materials": {"floor": {"rho": 0.6}, "a": {"rho": [0.8, 0.3, 0.2]}, "b": {"rho": [0.2, 0.5, 0.8]}},
           "shapes": [FLOOR,
                      {"type": "mesh", "file": "ico.ply", "material": "a",
                       "transform": {"scale": 0.6, "rotate": [1, 1, 0, 25], "translate": [-0.75, 0.6, 0]}},
                      smooth],
           "lights": [{"type": "point", "position": [1.0, 3.0, 2.5], "power": 250},
                      {"type": "directional", "direction": [-1, 1.2, 0.8], "irradiance": 0.7}]}
    a, b = ours(doc, base_dir=tmp_path), mitsuba(doc, base_dir=tmp_path)
    faceted = dict(doc, shapes=doc["shapes"][:2] + [dict(smooth, smooth=False)])
    smooth_matters = np.abs(b - mitsuba(faceted, base_dir=tmp_path)).max(-1) > 0.01
    s = stats(a, b)
    s["smooth_vs_flat_pixels"] = int(smooth_matters.sum())
    report(record_property, "meshes", s)
    assert smooth_matters.sum() > 100  # the smooth normals change the shading: they are tested
    assert s["over_1e-3"] <= 0.01 * s["pixels"]
    assert s["over_1e-4"] <= 0.01 * s["pixels"]
    assert s["rms"] < 2e-5


# ----------------------------------------------------------------------------- (6) textures


@pytest.mark.parametrize("kind", ["quad", "sphere", "mesh"])
def test_textured_quad_sphere_and_mesh(tmp_path, record_property, kind):
    """A textured diffuse ``rho`` on each kind with texture coordinates, under a point and a
    directional light (direct integrator, centre sampler). Mitsuba reads and decodes the image
    itself (``mi.Bitmap``: the PNG from sRGB, the EXR as stored) and looks it up with ``bitmap``
    (``raw``, bilinear, repeat); the bridge matches the UV conventions: ``to_uv = (u, 1 - v)`` on
    the rectangle and the PLY (Mitsuba's v = 0 is a bitmap's top row, ours its bottom row), and a
    sphere frame whose local ``(x, y, z)`` is our ``(-z, -x, y)``, which makes Mitsuba's
    ``(phi / 2 pi, theta / pi)`` equal to our ``(u, 1 - v)``. The textures are random (any flip,
    shift or seam difference changes the image by about 0.1), with bilinear weights that wrap at
    the borders (the quad's edges, the sphere's seam); the mesh is a UV sphere with per-vertex ``uv`` inline and its seam kept. Same
    tolerances as the untextured diffuse scenes (float32 against float64, shadow-ray offsets)."""
    import trimesh

    from jaxrt.io import save_image

    rng = np.random.default_rng(7)
    texels = rng.uniform(0.05, 0.95, (6, 8, 3))
    if kind == "sphere":  # 8-bit sRGB PNG with alpha, decoded on both sides
        import skimage.io
        rgba = np.concatenate([np.round(texels * 255), np.full((6, 8, 1), 128)], axis=2).astype(np.uint8)
        skimage.io.imsave(tmp_path / "t.png", rgba, check_contrast=False)
        tex = {"texture": "t.png", "scale": [1.0, 0.9, 0.8]}
    else:
        save_image(tmp_path / "t.exr", texels)
        tex = {"texture": "t.exr", "scale": [1.0, 0.9, 0.8]}
    if kind == "quad":
        shape = {"type": "quad", "corner": [-1.5, -0.55, -0.5], "edge1": [2, 0, 0], "edge2": [0, 1.4, 0]}
    elif kind == "sphere":
        shape = {"type": "sphere", "center": [0, 0.4, 0], "radius": 0.6}
    else:
        m = trimesh.creation.uv_sphere(radius=0.6, count=[16, 16])
        v = np.asarray(m.vertices)
        uv = np.stack([0.5 + np.arctan2(v[:, 0], v[:, 2]) / (2 * np.pi),
                       0.5 + np.arcsin(np.clip(v[:, 1] / 0.6, -1, 1)) / np.pi], axis=1)
        shape = {"type": "mesh", "vertices": (v + [0, 0.4, 0]).tolist(), "faces": m.faces.tolist(),
                 "uv": (2 * uv).tolist()}  # twice round: the lookups repeat
    doc = {"camera": {"eye": [0.2, 0.9, 2.2], "look_at": [0, 0.4, 0], "up": [0, 1, 0], "fov": 45,
                      "width": 48, "height": 36},
           "render": {"spp": 1, "sampler": "center", "max_depth": 0},
           "materials": {"wood": {"rho": tex}},
           "shapes": [dict(shape, material="wood")],
           "lights": [{"type": "point", "position": [1.5, 3, 2.5], "power": 600},
                      {"type": "directional", "direction": [-1, 2, 1.5], "irradiance": 0.8}]}
    a, b = ours(doc, base_dir=tmp_path), mitsuba(doc, base_dir=tmp_path)
    flat = mitsuba(dict(doc, materials={"wood": {"rho": [0.5, 0.45, 0.4]}}), base_dir=tmp_path)
    s = stats(a, b)
    s["shape_pixels"] = int((b.max(-1) > 0).sum())
    s["texture_pixels"] = int((np.abs(b - flat).max(-1) > 1e-3).sum())
    report(record_property, f"texture_{kind}", s)
    assert s["texture_pixels"] > 0.8 * s["shape_pixels"] > 0.1 * s["pixels"]  # the texture is what it shows
    assert s["over_1e-3"] <= 0.01 * s["pixels"]
    assert s["rms"] < 2e-5


# ----------------------------------------------------------------------------- (6) area lights


def test_area_light_over_a_diffuse_scene(record_property):
    """A ceiling quad emitter (``rectangle`` area emitter in Mitsuba) over a diffuse floor, wall
    and sphere, the emitter seen directly; direct integrator, the same 8 x 8 grid of pixel
    samples on both sides. Ours sums 64 fixed points per face (deterministic: its error is the
    quadrature's, ~1e-3 relative next to the emitter and far below elsewhere); Mitsuba samples
    the emitter once per pixel sample, so it is rendered with 16 seeds and its noise estimated
    per pixel from their spread. The two agree within that noise: the differences divided by
    it are distributed as a unit normal (their mean square near 1), and the image means agree
    to a few times the noise of the mean (measured: mean square 1.3, the means within 2.3e-5
    relative of each other, against a noise of 5.7e-5)."""
    doc = {"camera": {"eye": [0, 1, 3.2], "look_at": [0, 0.8, 0], "up": [0, 1, 0], "fov": 50,
                      "width": 32, "height": 24},
           "render": {"spp": 64, "sampler": "grid"},
           "materials": {"white": {"rho": 0.7}, "red": {"rho": [0.6, 0.1, 0.1]}, "lamp": {}},
           "shapes": [{"type": "quad", "corner": [-1.5, 0, 1.5], "edge1": [3, 0, 0], "edge2": [0, 0, -3],
                       "material": "white"},
                      {"type": "quad", "corner": [-1.5, 0, -1], "edge1": [3, 0, 0], "edge2": [0, 2, 0],
                       "material": "white"},
                      {"type": "sphere", "center": [0.3, 0.4, 0], "radius": 0.4, "material": "red"},
                      {"type": "quad", "corner": [-0.4, 1.8, -0.4], "edge1": [0.8, 0, 0], "edge2": [0, 0, 0.8],
                       "material": "lamp"}],
           "lights": [{"type": "area", "shape": 3, "radiance": [4, 3.5, 3], "samples": 64}]}
    a = ours(doc)
    seeds = np.stack([mitsuba(doc, seed=s) for s in range(16)])
    b = seeds.mean(0)
    se = seeds.std(0, ddof=1) / math.sqrt(len(seeds))
    noisy = se > 1e-6  # the emitter seen directly and unlit pixels are exact in both
    z = (a - b)[noisy] / se[noisy]
    s = stats(a, b)
    s["mean_z2"] = float(np.mean(z ** 2))
    s["over_4_sigma"] = int(np.sum(np.abs(z) > 4))
    s["noisy_values"] = int(noisy.sum())
    s["mean_rel_diff"] = float(a.mean() / b.mean() - 1)
    s["mean_rel_noise"] = float(np.sqrt(np.sum(se ** 2)) / se.size / b.mean())
    exact = ~noisy.any(-1)
    s["max_exact"] = stats(a, b, exact & (b.max(-1) > 0))["max"]  # the emitter seen directly
    # unlit in Mitsuba's 1024 samples, faintly lit in ours: a point of ours just above a
    # terminator's horizon (its quadrature error, at most one point in 64)
    s["max_dark"] = stats(a, b, exact & (b.max(-1) == 0))["max"]
    report(record_property, "area_light", s)
    assert a.max() > 1 and noisy.sum() > 0.5 * a.size  # the emitter seen, most of the scene lit
    assert s["max_exact"] < 1e-5 and s["max_dark"] < 1e-3
    # (a t statistic of 15 degrees of freedom: 0.1% of values past 4, the channels of a pixel together)
    assert 0.5 < s["mean_z2"] < 2.0 and s["over_4_sigma"] <= 0.01 * z.size
    assert abs(s["mean_rel_diff"]) < 5 * s["mean_rel_noise"] + 1e-4


# ----------------------------------------------------------------------------- (7) an OBJ + MTL scene


def test_the_cornell_box_obj_with_its_lambert_materials(tmp_path, record_property):
    """The original Cornell box (tests/data/cornell_box) as an ``obj`` shape, its MTL's Lambert
    materials (``Kd``; the light object left out: the next test has it) under a
    point light below the ceiling: direct light at depth 0, ambient 0. The bridge expands the
    ``obj`` shape into one mesh per material (``jaxrt_tools.mitsuba.expand_obj``). Tolerances
    as for the diffuse scene above: float32 against float64 away from the shadow edges of the
    two boxes; a pixel whose shadow ray grazes an edge may differ by more."""
    from jaxrt import _obj

    folder = os.path.join(os.path.dirname(__file__), "data", "cornell_box")
    for name in ("CornellBox-Original.obj", "CornellBox-Original.mtl"):
        with open(os.path.join(folder, name), newline="") as f:
            text = f.read()
        with open(tmp_path / name, "w", newline="") as f:
            f.write(text[: text.index("## Object light")] if name.endswith(".obj") else text)
    path = str(tmp_path / "CornellBox-Original.obj")
    doc = _obj.scene_around(path, width=64, height=48, materials=False)
    doc["lights"] = [{"type": "point", "position": [0.05, 1.85, 0.1], "power": [30, 28, 26]}]
    doc["render"] = {"spp": 1, "sampler": "center", "max_depth": 0}
    a, b = ours(doc, base_dir=tmp_path), mitsuba(doc, base_dir=str(tmp_path))
    p = b.max(-1)
    dark = p == 0
    lit = np.zeros_like(dark)
    lit[1:] |= p[:-1] > 0
    lit[:-1] |= p[1:] > 0
    lit[:, 1:] |= p[:, :-1] > 0
    lit[:, :-1] |= p[:, 1:] > 0
    boundary = dark & lit
    s = stats(a, b)
    s["boundary_pixels"] = int(boundary.sum())
    s["max_off_boundary"] = stats(a, b, ~boundary)["max"]
    report(record_property, "cornell_obj", s)
    assert a.max() > 0.1 and a[20, 12, 0] > 2 * a[20, 12, 1]  # lit; the left wall is red
    assert s["over_1e-3"] <= 0.01 * s["pixels"]
    assert s["max_off_boundary"] < 1e-4 * max(1.0, float(a.max()))


def test_the_cornell_box_obj_under_its_own_emitter(record_property):
    """The original Cornell box as it was found, lit by its MTL's emitter (the ``light`` object's
    ``Ke 17 12 4``: an area light of 256 points per face here) with its Lambert materials: direct
    light at depth 0, ambient 0, against Mitsuba's area emitter on the same triangles (the bridge
    expands the ``obj`` shape). As in the area-light check above, Mitsuba rendered with 16 seeds
    and the differences set against its noise: the image means agree within it (measured: 3.8e-5
    relative, against a noise of 6.4e-5), pixels to a few of its standard errors (mean square
    3.6, 6.2% of values past 4: the boxes' soft shadows, which 256 fixed points per face make a
    quadrature whose error runs alike across a penumbra, against a noise estimate from 16
    seeds; the largest difference 2.4e-3, 2% of its pixel)."""
    from jaxrt import _obj

    folder = os.path.join(os.path.dirname(__file__), "data", "cornell_box")
    doc = _obj.scene_around(os.path.join(folder, "CornellBox-Original.obj"), width=32, height=24, materials=False)
    doc["shapes"][0]["light_samples"] = 256
    doc["render"] = {"spp": 64, "sampler": "grid", "max_depth": 0}
    a = ours(doc, base_dir=folder)
    seeds = np.stack([mitsuba(doc, base_dir=folder, seed=s) for s in range(16)])
    b = seeds.mean(0)
    se = seeds.std(0, ddof=1) / math.sqrt(len(seeds))
    noisy = se > 1e-6
    z = (a - b)[noisy] / se[noisy]
    s = stats(a, b)
    s["mean_z2"] = float(np.mean(z ** 2))
    s["over_4_sigma"] = int(np.sum(np.abs(z) > 4))
    s["mean_rel_diff"] = float(a.mean() / b.mean() - 1)
    s["mean_rel_noise"] = float(np.sqrt(np.sum(se ** 2)) / se.size / b.mean())
    report(record_property, "cornell_emitter", s)
    assert a.max() > 5 and noisy.sum() > 0.5 * a.size  # the panel seen, the box lit
    assert 0.3 < s["mean_z2"] < 5.0 and s["over_4_sigma"] <= 0.08 * z.size and s["max"] < 5e-3
    assert abs(s["mean_rel_diff"]) < 5 * s["mean_rel_noise"]


def test_a_textured_obj_quad_from_map_kd(tmp_path, record_property):
    """An OBJ quad (one polygon, fanned into two faces) with ``vt`` and an MTL material
    ``map_Kd`` (random EXR texels, ``Kd`` as the scale), under a point and a directional light:
    the bridge's per-corner ``uv`` against our patches' texture coordinates. Tolerances of the
    textured scenes above."""
    from jaxrt.io import save_image

    save_image(tmp_path / "t.exr", np.random.default_rng(3).uniform(0.05, 0.95, (6, 8, 3)))
    (tmp_path / "a.mtl").write_text("newmtl wood\nKd 1 0.9 0.8\nmap_Kd t.exr\nillum 1\n")
    (tmp_path / "a.obj").write_text("mtllib a.mtl\nv -1.5 -0.55 -0.5\nv 0.5 -0.55 -0.5\nv 0.5 0.85 -0.5\n"
                                    "v -1.5 0.85 -0.5\nvt 0 0\nvt 2 0\nvt 2 1.5\nvt 0 1.5\nusemtl wood\n"
                                    "f 1/1 2/2 3/3 4/4\n")
    doc = {"camera": {"eye": [0.2, 0.9, 2.2], "look_at": [0, 0.4, 0], "up": [0, 1, 0], "fov": 45,
                      "width": 48, "height": 36},
           "render": {"spp": 1, "sampler": "center", "max_depth": 0},
           "shapes": [{"type": "obj", "file": "a.obj"}],
           "lights": [{"type": "point", "position": [1.5, 3, 2.5], "power": 600},
                      {"type": "directional", "direction": [-1, 2, 1.5], "irradiance": 0.8}]}
    a, b = ours(doc, base_dir=tmp_path), mitsuba(doc, base_dir=str(tmp_path))
    s = stats(a, b)
    s["shape_pixels"] = int((b.max(-1) > 0).sum())
    report(record_property, "texture_obj", s)
    assert s["shape_pixels"] > 0.1 * s["pixels"]
    assert s["over_1e-3"] <= 0.01 * s["pixels"]
    assert s["rms"] < 2e-5
