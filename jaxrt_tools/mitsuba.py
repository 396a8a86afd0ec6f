"""Reference-renderer bridge: scene documents (docs/scene-format.md, format 1) -> Mitsuba 3.

This module converts the JSON dict of a scene into a Mitsuba 3 scene dict and renders
it so that Mitsuba estimates the *same* quantity as our Whitted-style renderer, for the
subset of the format that Mitsuba can express.  Anything outside that subset raises
``ValueError`` naming the offending field.  The module is independent of the renderer (it
imports nothing from ``jaxrt`` but the atomic file write of ``jaxrt.io`` and, for ``obj``
shapes, the OBJ + MTL reader ``jaxrt._obj``, host code that tests/test_obj.py checks on its
own) and imports Mitsuba lazily, inside functions.

Mappings (each checked against closed forms or ray casts, see
``tests/test_mitsuba_bridge.py``):

Camera
    ``perspective`` sensor, ``fov_axis: "y"``, ``to_world`` = the matrix with columns
    ``(-right, true_up, forward, eye)``.  Mitsuba's camera-space +x points to the
    *left* of the image, so its first column is ``-right`` (that is exactly what
    Mitsuba's own ``look_at`` builds: no mirroring).  Film position ``(x/W, y/H)`` then
    maps to our raster ``(x, y)``, row 0 at the top; directions agree to float32
    precision.  ``near_clip`` is tiny and ``far_clip`` huge, so camera rays behave like
    our ``t > 0`` rays.  Film: ``hdrfilm``, box filter, ``rgb``, float32.
Samplers
    ``center`` -> ``stratified`` 1 spp without jitter (Mitsuba then samples the pixel
    centre); ``grid`` -> ``stratified`` without jitter (the ``n x n`` cell centres);
    ``stratified`` -> ``stratified``; ``random`` -> ``independent``.
Materials
    diffuse ``rho`` -> ``twosided(diffuse(reflectance=rho))``; mirror (``rho_r``,
    fresnel none) -> ``twosided(conductor(material="none",
    specular_reflectance=rho_r))`` (reflectance exactly ``rho_r``); Fresnel dielectric
    (fresnel exact) -> ``dielectric(int_ior=eta, ext_ior=1, specular_reflectance=rho_r,
    specular_transmittance=rho_t)``.  Mitsuba's diffuse and conductor are one-sided
    (black from the back), ours turn the normal to face the ray, hence ``twosided``.
    All-zero materials become black diffuse.
Textures
    A textured ``rho``, ``rho_r`` or ``rho_t`` -> a ``bitmap`` texture in that slot, with
    ``raw`` (no conversion of the data given), ``filter_type: bilinear``, ``wrap_mode:
    repeat``: our lookup. The image file is read and decoded by Mitsuba (``mi.Bitmap``, PNG
    from sRGB to linear, EXR as stored), constant textures are made here, and ``scale``
    multiplies the texels. Mitsuba's v = 0 is a bitmap's first (top) row, ours the bottom row:
    the rectangle's and the PLY's ``(u, v)`` are ours, so their ``to_uv`` is ``(u, 1 - v)``;
    spheres get a ``to_world`` whose local ``(x, y, z)`` is our ``(-z, -x, y)``, so Mitsuba's
    ``(phi / 2 pi, theta / pi)`` is our ``(u, 1 - v)`` and no ``to_uv`` is needed. Triangles
    and meshes carry their ``uv`` (inline, the triangle's default, or trimesh's
    ``visual.uv``) in the PLY. A textured plane is an error (it is one for ours too).
Lights
    point: ``intensity = power / (4 pi)`` (Mitsuba's radiance is intensity / r^2, ours
    ``L_i = power / (4 pi r^2)``).  directional: Mitsuba's ``direction`` is the way
    light travels, ours points toward the light, so it is negated; ``irradiance`` as
    is.  area (on a quad, triangle or mesh) -> an ``area`` emitter of ``radiance = Le``
    attached to that shape (Mitsuba's is one-sided, emitting on the side of the normal, as
    ours; ``two_sided`` is an error); Mitsuba integrates the emitter by sampling it, ours
    sums ``samples`` points per face, so the two agree to Mitsuba's noise plus our
    quadrature error.  background -> ``constant`` emitter with ``radiance = background``.
OBJ + MTL
    An ``obj`` shape (flat shading only) becomes one inline ``mesh`` shape per material of its
    faces (:func:`expand_obj`): the faces' corners as its vertices (nothing merged, the
    ``vt`` per corner as its ``uv``), the shape's ``transform``; its MTL materials join the
    document's ``materials`` through the scene format's illum table and name rules, so they
    translate like any material (Lambert ``Kd`` as ``diffuse``; a highlight, Phong or Blinn,
    has no Mitsuba equivalent). An emitter (``Ke``) becomes an area light on its material's mesh;
    an area light of the document beside ``obj`` shapes is an error (the expansion moves
    the shapes' indices).
Shapes
    sphere -> ``sphere`` (outward normals, no ``flip_normals``); quad -> ``rectangle``
    whose ``to_world`` has columns ``(edge1/2, edge2/2, n, centre)``, so ``[-1, 1]^2``
    maps onto the parallelogram and the normal is ``normalize(cross(edge1, edge2))``;
    triangle and mesh -> a binary PLY of the (transformed) triangles, written to a
    temporary folder, with trimesh's vertex normals when ``smooth``; plane -> a
    *finite* square rectangle centred at the eye's projection onto the plane, large
    enough that camera rays miss it only within a quarter pixel of the horizon, but at
    most 1000 scene sizes (float32 hit points lose precision on huge rectangles, see
    :func:`_plane_half_size`).  Rays that would meet the plane farther away, including
    grazing reflected/refracted rays, see the background instead.
Integrators and depth
    ``direct`` (``emitter_samples=1, bsdf_samples=0``): one emitter sample evaluates a
    delta light exactly, and with no BSDF samples mirrors and glass return 0, so it
    computes our image at ``max_depth = 0``.  ``path``: Mitsuba's ``max_depth`` counts
    path segments; a background seen after ``k`` of our bounces is on segment ``k+1``
    and a light seen from a diffuse vertex after ``k`` bounces is on segment ``k+2``.
    So ``mitsuba max_depth = our max_depth + 2`` when the scene has diffuse materials
    (the background must then be 0, see below) and ``+ 1`` otherwise; ``rr_depth`` is
    set past ``max_depth`` so Russian roulette never runs.
Background and several lights
    A Mitsuba environment also *lights* diffuse surfaces, and Mitsuba picks one light
    at random per emitter sample.  Both are handled by linearity in :func:`passes`:
    one scene per light (background 0) plus one background-only scene in which every
    diffuse ``rho`` is 0; :func:`render` sums their images.  :func:`to_mitsuba` makes a
    single scene and refuses a non-zero background together with diffuse materials.

Known differences (not detectable from the document, so not errors):
    * Mitsuba scales radiance by ``(eta1/eta2)^2`` at each refraction (solid-angle
      compression), ours does not.  The factors cancel on every path that leaves the
      glass again, i.e. closed glass objects seen from outside against the
      background, but not for a diffuse surface inside glass or an open glass sheet.
    * Mitsuba's path tracer samples reflection *or* refraction at a dielectric (with
      probability F), ours branches; it converges only with many spp.
    * ``path`` continues paths at diffuse surfaces (interreflection, ours has none):
      compare only scenes where no diffuse surface sees another lit diffuse surface.
    * Glass casts hard shadows in both: Mitsuba's shadow rays are blocked by any
      surface, dielectrics included, and delta lights cannot be reached by BSDF
      sampling (no caustics).
    * ``render.epsilon`` is ignored: Mitsuba offsets rays with its own error bounds.
    * For smooth meshes Mitsuba decides inside/outside of a dielectric with the
      interpolated normal, ours with the face normal (differences only near
      silhouettes of smooth glass meshes).
"""

from __future__ import annotations

import atexit
import copy
import hashlib
import math
import os
import shutil
import tempfile

import numpy as np

from jaxrt.io import atomic_write

LIBLLVM19 = "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1"
PLANE_MIN_HALF_SIZE, PLANE_MAX_HALF_SIZE = 10.0, 1e3  # times the scene size, see _plane_half_size

_KEYS = {
    "top": {"format", "camera", "render", "background", "ambient", "materials", "shapes", "lights"},
    "camera": {"eye", "look_at", "up", "fov", "width", "height"},
    "render": {"spp", "sampler", "seed", "max_depth", "epsilon"},
    "material": {"rho", "rho_s", "p", "rho_r", "rho_t", "eta", "fresnel", "highlight"},
    "sphere": {"center", "radius"},
    "plane": {"point", "normal"},
    "quad": {"corner", "edge1", "edge2"},
    "triangle": {"vertices", "uv"},
    "mesh": {"file", "vertices", "faces", "transform", "smooth", "uv"},
    "transform": {"scale", "rotate", "translate", "matrix"},
    "point": {"position", "power"},
    "directional": {"direction", "irradiance"},
    "area": {"shape", "radiance", "samples", "two_sided"},
}


# ----------------------------------------------------------------------------- mitsuba


def _mitsuba(variant=None):
    """Import Mitsuba (pointing Dr.Jit at LLVM 19 first) and set ``variant``.

    ``variant=None`` keeps the current variant, or picks ``scalar_rgb`` if none is set.
    """
    if "DRJIT_LIBLLVM_PATH" not in os.environ and os.path.exists(LIBLLVM19):
        os.environ["DRJIT_LIBLLVM_PATH"] = LIBLLVM19  # the system LLVM 15 aborts
    import mitsuba as mi

    if variant is not None:
        mi.set_variant(variant)
    elif mi.variant() is None:
        mi.set_variant("scalar_rgb")
    return mi


def available(variant="scalar_rgb") -> bool:
    """True when Mitsuba imports and ``variant`` can be set."""
    try:
        _mitsuba(variant)
        return True
    except Exception:
        return False


# ----------------------------------------------------------------------------- helpers


def _check_keys(d, allowed, where):
    for k in d:
        if k not in allowed and not k.startswith("_"):
            raise ValueError(f"{where}.{k}: unknown field")


def _rgb(x, where="colour"):
    if isinstance(x, dict):
        raise ValueError(f"{where}: a texture; this bridge translates colours only")
    a = np.broadcast_to(np.asarray(x, dtype=float), (3,)) if np.ndim(x) == 0 else np.asarray(x, float)
    if a.shape != (3,):
        raise ValueError(f"{where}: expected a number or 3 numbers, got {x!r}")
    return [float(v) for v in a]


def _vec(x, where):
    a = np.asarray(x, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{where}: expected 3 numbers, got {x!r}")
    return a


def _unit(v, where):
    n = np.linalg.norm(v)
    if not n > 0:
        raise ValueError(f"{where}: zero-length vector")
    return v / n


def _spectrum(c):
    return {"type": "rgb", "value": list(c)}


def _material(doc, name, where):
    mats = doc.get("materials", {})
    if name not in mats:
        raise ValueError(f"{where}.material: unknown material {name!r}")
    return mats[name]


def _used_materials(doc):
    return [(s.get("material"), _material(doc, s.get("material"), f"shapes[{i}]"))
            for i, s in enumerate(doc.get("shapes", []))]


def _nonzero(x):
    """A colour with a non-zero channel, or a texture (taken as non-zero)."""
    return isinstance(x, dict) or any(_rgb(x))


def _is_diffuse(m):
    return _nonzero(m.get("rho", 0))


def _is_specular(m):
    return _nonzero(m.get("rho_r", 0)) or _nonzero(m.get("rho_t", 0))


def _scene_size(doc, meshes):
    """Diagonal of the bounding box of the eye and the finite shapes (spec: epsilon)."""
    pts = [np.asarray(doc["camera"]["eye"], float)[None]]
    for s in doc.get("shapes", []):
        t = s.get("type")
        if t == "sphere":
            c, r = np.asarray(s["center"], float), float(s["radius"])
            pts += [(c - r)[None], (c + r)[None]]
        elif t == "quad":
            c, e1, e2 = (np.asarray(s[k], float) for k in ("corner", "edge1", "edge2"))
            pts.append(np.stack([c, c + e1, c + e2, c + e1 + e2]))
        elif t == "triangle":
            pts.append(np.asarray(s["vertices"], float))
    pts += [m[0] for m in meshes]
    p = np.concatenate(pts)
    d = float(np.linalg.norm(p.max(0) - p.min(0)))
    return d if d > 0 else 1.0


# ----------------------------------------------------------------------------- camera, sampler


def camera_to_world(camera):
    """Mitsuba camera-to-world matrix (4x4 numpy) for our pinhole.

    Columns ``(-right, true_up, forward, eye)``: Mitsuba looks down local +z with local
    +x to the left of the image and +y up, so raster x grows along ``right``.
    """
    eye = _vec(camera["eye"], "camera.eye")
    fwd = _unit(_vec(camera["look_at"], "camera.look_at") - eye, "camera.look_at")
    right = _unit(np.cross(fwd, _vec(camera["up"], "camera.up")), "camera.up")
    up = np.cross(right, fwd)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = -right, up, fwd, eye
    return m


def _sampler(doc, spp, seed):
    """Our sampler name and spp (override rules of the format) -> Mitsuba sampler dict."""
    r = doc.get("render", {})
    name = r.get("sampler")
    square = lambda n: math.isqrt(n) ** 2 == n  # noqa: E731
    takes = {"center": lambda n: n == 1, "grid": square, "stratified": square, "random": lambda n: True}
    if name is not None and name not in takes:
        raise ValueError(f"render.sampler: unknown sampler {name!r}")
    if spp is None:
        spp = int(r.get("spp", 1))
    elif name is not None and not takes[name](spp):
        name = None  # an override the scene's sampler cannot take: use the default
    if spp < 1:
        raise ValueError("render.spp: must be >= 1")
    if name is None:
        name = "center" if spp == 1 else "stratified" if square(spp) else "random"
    if not takes[name](spp):
        raise ValueError(f"render.sampler: {name!r} cannot take spp={spp}")
    if seed is None:
        seed = int(r.get("seed", 0))
    if name == "random":
        return {"type": "independent", "sample_count": spp, "seed": seed}
    return {"type": "stratified", "sample_count": spp, "seed": seed, "jitter": name == "stratified"}


# ----------------------------------------------------------------------------- materials


# Mitsuba's texture coordinates -> ours, per shape kind (``to_uv`` of the ``bitmap``). Mitsuba
# reads a bitmap with v = 0 at its first (top) row; ours counts rows from the bottom (v = 0 at
# the bottom row). The rectangle's and the PLY's (u, v) are ours, so v is mirrored; the sphere's
# local frame (its ``to_world`` in :func:`_shapes`) makes Mitsuba's u ours and its v = 1 - ours,
# so nothing is.
_TO_UV = {"quad": ((1, 0, 0), (0, -1, 1)), "mesh": ((1, 0, 0), (0, -1, 1)), "sphere": ((1, 0, 0), (0, 1, 0))}


def _texture(value, where, base_dir, kind, mi):
    """Our texture field (``{"texture": ..., "scale": ...}``) -> a Mitsuba ``bitmap`` texture.

    The image is read and decoded by Mitsuba (PNG: sRGB to linear; EXR as stored); a constant
    texture is made here; ``scale`` multiplies the texels. ``raw`` (no further conversion),
    bilinear, repeat: our lookup (docs/scene-format.md, Textures)."""
    if kind not in _TO_UV:
        raise ValueError(f"{where}: a texture on a {kind}, which has no texture coordinates")
    _check_keys(value, {"texture", "scale"}, where)
    src = value["texture"]
    if isinstance(src, str):
        bmp = mi.Bitmap(os.path.join(base_dir, src))
        lin = bmp.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, srgb_gamma=False)
        texels = np.array(lin, np.float64).reshape(bmp.height(), bmp.width(), 3)
    else:
        texels = np.broadcast_to(_rgb(src.get("value", 0), f"{where}.texture.value"),
                                 (int(src["height"]), int(src["width"]), 3))
    texels = texels * np.asarray(_rgb(value.get("scale", 1), f"{where}.scale"))
    m = np.asarray(_TO_UV[kind], float)
    return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(texels, np.float32)), "raw": True,
            "filter_type": "bilinear", "wrap_mode": "repeat",
            "to_uv": mi.ScalarTransform3f(np.vstack([m, [0, 0, 1]]).tolist())}


def _bsdf(name, m, kind="sphere", base_dir=".", mi=None):
    """Our material -> Mitsuba BSDF dict (see the module docstring), for a shape of ``kind``
    (the texture coordinates of a textured material)."""
    where = f"materials.{name}"
    _check_keys(m, _KEYS["material"], where)
    tex = {k: _texture(m[k], f"{where}.{k}", base_dir, kind, mi)
           for k in ("rho", "rho_r", "rho_t") if isinstance(m.get(k), dict)}
    # a textured field counts as non-zero in the checks below, and goes in its slot as the bitmap
    colour = {k: [1.0, 1.0, 1.0] if k in tex else _rgb(m.get(k, 0), f"{where}.{k}") for k in ("rho", "rho_r", "rho_t")}
    rho, rho_r, rho_t = colour["rho"], colour["rho_r"], colour["rho_t"]
    rho_s = _rgb(m.get("rho_s", 0), f"{where}.rho_s")

    def slot(k):
        return tex[k] if k in tex else _spectrum(colour[k])
    eta = float(m.get("eta", 1.0))
    fresnel = m.get("fresnel", "exact" if "eta" in m else "none")
    if any(rho_s):
        raise ValueError(f"{where}.rho_s: Phong and Blinn highlights have no Mitsuba equivalent")
    if fresnel not in ("none", "exact", "schlick"):
        raise ValueError(f"{where}.fresnel: unknown value {fresnel!r}")
    if fresnel == "schlick":
        raise ValueError(f"{where}.fresnel: Mitsuba has no Schlick dielectric")
    if not eta > 0:
        raise ValueError(f"{where}.eta: must be > 0")
    if not (any(rho_r) or any(rho_t)):
        return {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": slot("rho")}}
    if any(rho):
        raise ValueError(f"{where}.rho: Mitsuba cannot mix diffuse with rho_r/rho_t "
                         "the way ours adds them")
    if fresnel == "none":
        if any(rho_t):
            raise ValueError(f"{where}.rho_t: refraction without Fresnel weights has no "
                             "Mitsuba equivalent")
        return {"type": "twosided", "bsdf": {"type": "conductor", "material": "none",
                                             "specular_reflectance": slot("rho_r")}}
    return {"type": "dielectric", "int_ior": eta, "ext_ior": 1.0,
            "specular_reflectance": slot("rho_r"),
            "specular_transmittance": slot("rho_t")}


# ----------------------------------------------------------------------------- meshes


def _rotation(axis_deg, where):
    """Right-hand-rule rotation matrix for ``[ax, ay, az, degrees]`` (Rodrigues)."""
    if len(axis_deg) != 4:
        raise ValueError(f"{where}: expected [ax, ay, az, degrees]")
    k = _unit(np.asarray(axis_deg[:3], float), where)
    th = math.radians(float(axis_deg[3]))
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def _transform(v, t, where):
    """Apply a mesh ``transform`` (scale, rotate, translate; or a 4x4 ``matrix``)."""
    _check_keys(t, _KEYS["transform"], where)
    if "matrix" in t:
        if set(t) & {"scale", "rotate", "translate"}:
            raise ValueError(f"{where}.matrix: give either matrix or scale/rotate/translate")
        M = np.asarray(t["matrix"], float)
        if M.shape != (4, 4) or not np.allclose(M[3], [0, 0, 0, 1]):
            raise ValueError(f"{where}.matrix: expected a 4x4 matrix with last row [0, 0, 0, 1]")
        return v @ M[:3, :3].T + M[:3, 3]
    v = v * np.broadcast_to(np.asarray(t.get("scale", 1.0), float), (3,))
    if "rotate" in t:
        v = v @ _rotation(t["rotate"], f"{where}.rotate").T
    return v + np.asarray(t.get("translate", [0, 0, 0]), float)


def _mesh_arrays(s, where, base_dir):
    """(vertices, faces, vertex normals or None) of a triangle or mesh shape, transformed."""
    import trimesh

    if s["type"] == "triangle":
        v, f = np.asarray(s["vertices"], float), np.array([[0, 1, 2]])
        if v.shape != (3, 3):
            raise ValueError(f"{where}.vertices: expected three points")
        return v, f, None, np.asarray(s.get("uv", [[0, 0], [1, 0], [0, 1]]), float)
    if ("file" in s) == ("vertices" in s or "faces" in s):
        raise ValueError(f"{where}: give either file or vertices and faces")
    uv = None
    if "file" in s:
        tm = trimesh.load(os.path.join(base_dir, s["file"]), force="mesh")
        v, f = np.asarray(tm.vertices, float), np.asarray(tm.faces, np.int64)
        if getattr(tm.visual, "uv", None) is not None:
            uv = np.asarray(tm.visual.uv, float)
    else:
        v, f = np.asarray(s["vertices"], float), np.asarray(s["faces"], np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"{where}: vertices must be N x 3 and faces M x 3")
    if "transform" in s:
        v = _transform(v, s["transform"], f"{where}.transform")
    n = None
    if s.get("smooth", False):
        n = np.asarray(trimesh.Trimesh(v, f, process=False).vertex_normals, float)
    if "uv" in s:
        uv = np.asarray(s["uv"], float)
    if uv is not None and uv.shape != (len(v), 2):
        raise ValueError(f"{where}.uv: expected one (u, v) per vertex")
    return v, f, n, uv


_MESH_DIR = None


def _mesh_dir():
    global _MESH_DIR
    if _MESH_DIR is None:
        _MESH_DIR = tempfile.mkdtemp(prefix="jaxrt_mitsuba_")
        atexit.register(shutil.rmtree, _MESH_DIR, True)
    return _MESH_DIR


def _write_ply(v, f, n, uv=None):
    """Write a binary PLY (named by its content hash) and return its path."""
    props = "property float x\nproperty float y\nproperty float z\n"
    cols = [v]
    if n is not None:
        props += "property float nx\nproperty float ny\nproperty float nz\n"
        cols.append(n)
    if uv is not None:
        props += "property float u\nproperty float v\n"
        cols.append(uv)
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n{props}"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    verts = np.ascontiguousarray(np.hstack(cols), "<f4").tobytes()
    faces = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", 3)])
    faces["n"], faces["i"] = 3, f
    data = header.encode() + verts + faces.tobytes()
    path = os.path.join(_mesh_dir(), hashlib.sha1(data).hexdigest() + ".ply")
    if not os.path.exists(path):
        def write(tmp):
            with open(tmp, "wb") as fh:
                fh.write(data)
        atomic_write(path, write)
    return path


# ----------------------------------------------------------------------------- shapes


def _plane_half_size(camera, height, size):
    """Half-size of the rectangle that stands in for an infinite plane.

    A camera ray that meets the plane at distance R makes an angle of about
    ``height / R`` with it, so the rectangle's edge lies within a quarter of the
    smallest pixel angle of the horizon when ``R = 4 height / pixel_angle``.  R is kept
    in ``[10, 1000]`` scene sizes: Mitsuba computes hit points from the rectangle's
    local coordinates, so their error grows with R (at ``1e4`` sizes float32 error
    put hundreds of floor pixels of a 128x96 image into false shadow; at 1000 sizes
    the shading error is 6e-5, at 100 sizes 6e-6).
    """
    t = math.tan(math.radians(float(camera["fov"])) / 2)
    w, h = float(camera["width"]), float(camera["height"])
    pixel_angle = 2 * t / h / (1 + t * t + (t * w / h) ** 2)  # smallest, at the corners
    r = 4 * height / pixel_angle
    return float(np.clip(r, PLANE_MIN_HALF_SIZE * size, PLANE_MAX_HALF_SIZE * size))


def _shapes(doc, base_dir, mi):
    out, meshes = {}, []
    shapes = doc.get("shapes", [])
    for i, s in enumerate(shapes):
        if s.get("type") in ("triangle", "mesh"):
            _check_keys(s, _KEYS[s["type"]] | {"type", "material"}, f"shapes[{i}]")
            meshes.append(_mesh_arrays(s, f"shapes[{i}]", base_dir))
    size = _scene_size(doc, meshes)
    meshes = iter(meshes)
    for i, s in enumerate(shapes):
        where, t = f"shapes[{i}]", s.get("type")
        if t not in ("sphere", "plane", "quad", "triangle", "mesh"):
            raise ValueError(f"{where}.type: unknown shape type {t!r}")
        _check_keys(s, _KEYS[t] | {"type", "material"}, where)
        kind = "mesh" if t == "triangle" else t
        bsdf = _bsdf(s.get("material"), _material(doc, s.get("material"), where), kind, base_dir, mi)
        if t == "sphere":
            if not float(s["radius"]) > 0:
                raise ValueError(f"{where}.radius: must be > 0")
            c, r = _vec(s["center"], f"{where}.center"), float(s["radius"])
            m = np.eye(4)  # Mitsuba's local (x, y, z) = our (-z, -x, y), see _TO_UV
            m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = (0, 0, -r), (-r, 0, 0), (0, r, 0), c
            d = {"type": "sphere", "to_world": mi.ScalarTransform4f(m.tolist())}
        elif t in ("quad", "plane"):
            if t == "quad":
                c, e1, e2 = (_vec(s[k], f"{where}.{k}") for k in ("corner", "edge1", "edge2"))
                n = _unit(np.cross(e1, e2), f"{where}.edge2")
                centre, u, v = c + (e1 + e2) / 2, e1 / 2, e2 / 2
            else:
                p0, n = _vec(s["point"], f"{where}.point"), _unit(_vec(s["normal"], f"{where}.normal"), f"{where}.normal")
                eye = np.asarray(doc["camera"]["eye"], float)
                centre = eye - np.dot(eye - p0, n) * n
                a = np.eye(3)[np.argmin(np.abs(n))]
                u = _unit(np.cross(a, n), where)
                v = np.cross(n, u)  # cross(u, v) = n
                half = _plane_half_size(doc["camera"], abs(np.dot(eye - p0, n)), size)
                u, v = u * half, v * half
            m = np.eye(4)
            m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = u, v, n, centre
            d = {"type": "rectangle", "to_world": mi.ScalarTransform4f(m.tolist())}
        else:
            v, f, nrm, uv = next(meshes)
            d = {"type": "ply", "filename": _write_ply(v, f, nrm, uv), "face_normals": nrm is None}
        d["bsdf"] = bsdf
        out[f"shape_{i}"] = d
    return out, size


# ----------------------------------------------------------------------------- lights


def _emitter(light, where):
    t = light.get("type")
    if t not in ("point", "directional"):
        raise ValueError(f"{where}.type: unknown light type {t!r}")
    _check_keys(light, _KEYS[t] | {"type"}, where)
    if t == "point":
        power = _rgb(light["power"], f"{where}.power")
        return {"type": "point", "position": _vec(light["position"], f"{where}.position").tolist(),
                "intensity": _spectrum([p / (4 * math.pi) for p in power])}
    d = _unit(_vec(light["direction"], f"{where}.direction"), f"{where}.direction")
    return {"type": "directional", "direction": (-d).tolist(),
            "irradiance": _spectrum(_rgb(light["irradiance"], f"{where}.irradiance"))}


def _area_emitter(doc, light, where):
    """``(shape key, emitter dict)`` of an area light: an ``area`` emitter for its shape."""
    _check_keys(light, _KEYS["area"] | {"type"}, where)
    shapes = doc.get("shapes", [])
    k = light.get("shape")
    if not isinstance(k, int) or isinstance(k, bool) or not 0 <= k < len(shapes):
        raise ValueError(f"{where}.shape: expected the index of a shape, got {k!r}")
    if shapes[k].get("type") not in ("quad", "triangle", "mesh"):
        raise ValueError(f"{where}.shape: an area light needs a quad, a triangle or a mesh")
    if light.get("two_sided", False):
        raise ValueError(f"{where}.two_sided: Mitsuba's area emitter is one-sided")
    return f"shape_{k}", {"type": "area", "radiance": _spectrum(_rgb(light["radiance"], f"{where}.radiance"))}


# ----------------------------------------------------------------------------- OBJ + MTL


def expand_obj(doc, base_dir="."):
    """``doc`` with each ``obj`` shape replaced by inline ``mesh`` shapes, one per material of
    its faces, and the MTL materials it uses added to ``materials`` (the scene format's rules:
    the document's own first, then the first definition; ``default`` where a face needs it).
    A document without ``obj`` shapes comes back as it is."""
    shapes = doc.get("shapes", [])
    if not any(isinstance(s, dict) and s.get("type") == "obj" for s in shapes):
        return doc
    for i, light in enumerate(doc.get("lights", [])):
        if isinstance(light, dict) and light.get("type") == "area":
            raise ValueError(f"lights[{i}].shape: area lights beside obj shapes are not translated")
    from jaxrt import _obj

    mats = dict(doc.get("materials", {}))
    own = {k for k in mats if not k.startswith("_")}
    defined, out, emitters = {}, [], []
    for i, s in enumerate(shapes):
        if s.get("type") != "obj":
            out.append(s)
            continue
        where = f"shapes[{i}]"
        _check_keys(s, {"type", "file", "transform", "smooth", "light_samples"}, where)
        if s.get("smooth"):
            raise ValueError(f"{where}.smooth: smooth obj shapes are not translated (their normals are the "
                             "whole file's)")
        obj = _obj.load_obj(os.path.join(base_dir, s["file"]), own, defined)
        mesh, which = obj.mesh, obj.face_names()
        # its Ke emitters: an area light on each emissive material's mesh, in the order of their
        # first faces (as the loader appends them)
        by_first = [obj.names[k] for k in dict.fromkeys(which.tolist())]
        shape_of = {}
        for k in np.unique(which).tolist():
            shape_of[obj.names[k]] = len(out) + len(shape_of)
        for name in by_first:
            if name in obj.emits:
                emitters.append({"type": "area", "shape": shape_of[name], "radiance": list(obj.emits[name]),
                                 "samples": s.get("light_samples", 16)})
        for k in np.unique(which).tolist():
            faces = mesh.faces[which == k]
            m = {"type": "mesh", "vertices": mesh.v[faces].reshape(-1, 3).tolist(),
                 "faces": np.arange(3 * len(faces)).reshape(-1, 3).tolist(), "material": obj.names[k]}
            vt = mesh.face_vt[which == k]
            if mesh.vt is not None and np.all(vt >= 0):
                m["uv"] = mesh.vt[vt].reshape(-1, 2).tolist()
            if "transform" in s:
                m["transform"] = s["transform"]
            out.append(m)
            if obj.names[k] == "default" and "default" not in own and "default" not in defined:
                mats["default"] = dict(_obj.DEFAULT_MATERIAL)
    for name, m in defined.items():
        mats[name] = _obj.material_doc(m)
        for key in ("rho", "rho_s"):  # texture paths are absolute: they resolve against any base_dir
            if isinstance(mats[name].get(key), dict):
                mats[name][key] = dict(mats[name][key])
    return dict(doc, shapes=out, materials=mats, lights=list(doc.get("lights", [])) + emitters)


# ----------------------------------------------------------------------------- public API


def _check_doc(doc):
    _check_keys(doc, _KEYS["top"], "scene")
    if doc.get("format", 1) != 1:
        raise ValueError("format: only format 1 is supported")
    cam = doc.get("camera")
    if not isinstance(cam, dict) or set(_KEYS["camera"]) - set(cam):
        raise ValueError(f"camera: needs all of {sorted(_KEYS['camera'])}")
    _check_keys(cam, _KEYS["camera"], "camera")
    _check_keys(doc.get("render", {}), _KEYS["render"], "render")
    for name, m in doc.get("materials", {}).items():
        _check_keys(m, _KEYS["material"], f"materials.{name}")
    if any(_rgb(doc.get("ambient", 0), "ambient")):
        raise ValueError("ambient: Mitsuba has no unshadowed ambient term; it must be 0")


def _resolve_integrator(doc, integrator, max_depth):
    """Pick 'direct' or 'path' and our max_depth (None -> the scene's, default 4)."""
    specular = any(_is_specular(m) for _, m in _used_materials(doc))
    if integrator is None:
        integrator = "path" if specular else "direct"
    if integrator not in ("direct", "path"):
        raise ValueError(f"integrator: expected 'direct' or 'path', got {integrator!r}")
    if integrator == "direct":
        if specular and max_depth not in (None, 0):
            raise ValueError("max_depth: the direct integrator computes max_depth 0 only")
        return integrator, 0
    if max_depth is None:
        max_depth = int(doc.get("render", {}).get("max_depth", 4))
    if max_depth < 0:
        raise ValueError("max_depth: must be >= 0")
    return integrator, max_depth


def to_mitsuba(doc, *, base_dir=".", integrator=None, max_depth=None, spp=None, seed=None,
               variant=None) -> dict:
    """One Mitsuba scene dict whose render estimates our image of ``doc``.

    ``integrator``: ``"direct"`` (our image at ``max_depth`` 0: first-hit terms only),
    ``"path"`` (``max_depth`` bounces, default the scene's, see the module docstring for
    the depth offset) or ``None`` (``path`` if a shape uses a mirror/glass material).
    ``spp``/``seed`` override the scene's render settings.  ``base_dir`` is the folder
    mesh files are relative to.  The dict holds Mitsuba transforms, so Mitsuba must be
    importable; ``variant`` (default: the current one, else ``scalar_rgb``) is set.

    Several lights are kept in one scene: unbiased, but Mitsuba picks one light at
    random per sample, so use :func:`passes` / :func:`render` for noise-free direct
    light.  Raises ``ValueError`` naming the field for anything Mitsuba cannot express,
    including a non-zero ``background`` with diffuse materials (Mitsuba's environment
    would light them; :func:`passes` splits that case).
    """
    mi = _mitsuba(variant)
    doc = expand_obj(doc, base_dir)
    _check_doc(doc)
    integrator, depth = _resolve_integrator(doc, integrator, max_depth)
    diffuse = any(_is_diffuse(m) for _, m in _used_materials(doc))
    background = _rgb(doc.get("background", 0), "background")
    if any(background) and diffuse:
        raise ValueError("background: a non-zero background would light the diffuse "
                         "materials in Mitsuba; use passes() or render()")
    cam = doc["camera"]
    shapes, size = _shapes(doc, base_dir, mi)
    scene = {
        "type": "scene",
        "sensor": {
            "type": "perspective",
            "fov": float(cam["fov"]),
            "fov_axis": "y",
            "near_clip": 1e-6 * size,
            "far_clip": 1e8 * size,
            "to_world": mi.ScalarTransform4f(camera_to_world(cam).tolist()),
            "film": {"type": "hdrfilm", "width": int(cam["width"]), "height": int(cam["height"]),
                     "rfilter": {"type": "box"}, "pixel_format": "rgb",
                     "component_format": "float32"},
            "sampler": _sampler(doc, spp, seed),
        },
    }
    if integrator == "direct":
        scene["integrator"] = {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0}
    else:
        m = depth + (2 if diffuse else 1)
        scene["integrator"] = {"type": "path", "max_depth": m, "rr_depth": m + 1}
    scene.update(shapes)
    for i, light in enumerate(doc.get("lights", [])):
        if light.get("type") == "area":
            key, emitter = _area_emitter(doc, light, f"lights[{i}]")
            if "emitter" in scene[key]:
                raise ValueError(f"lights[{i}].shape: a second area light on one shape")
            scene[key]["emitter"] = emitter
        else:
            scene[f"light_{i}"] = _emitter(light, f"lights[{i}]")
    if any(background):
        scene["background"] = {"type": "constant", "radiance": _spectrum(background)}
    return scene


def passes(doc, **kwargs) -> list:
    """Mitsuba scene dicts whose renders *sum* to our image of ``doc``.

    By linearity: one scene per light with background 0 (so each delta light is
    evaluated exactly by one emitter sample), plus, for a non-zero background, one
    scene with no lights in which every diffuse ``rho`` is 0 (the environment then only
    reaches the image through camera misses and mirror/glass paths, as in ours).  Light
    passes are skipped when no shape is diffuse (they would be black), except area lights'
    (an emitter is also seen directly).  Keyword
    arguments as for :func:`to_mitsuba`; the integrator is resolved once, on ``doc``.
    """
    doc = expand_obj(doc, kwargs.get("base_dir", "."))
    _check_doc(doc)
    kwargs["integrator"], depth = _resolve_integrator(doc, kwargs.get("integrator"),
                                                      kwargs.get("max_depth"))
    kwargs["max_depth"] = depth
    out = []
    diffuse = any(_is_diffuse(m) for _, m in _used_materials(doc))
    for light in doc.get("lights", []):
        if diffuse or light.get("type") == "area":
            out.append(to_mitsuba(dict(doc, lights=[light], background=0), **kwargs))
    if any(_rgb(doc.get("background", 0), "background")):
        black = copy.deepcopy(doc)
        for m in black.get("materials", {}).values():
            m["rho"] = 0
        out.append(to_mitsuba(dict(black, lights=[]), **kwargs))
    return out


def render(doc, *, variant="scalar_rgb", integrator=None, spp=None, seed=None, max_depth=None,
           base_dir=".") -> np.ndarray:
    """Render ``doc`` with Mitsuba: float32 linear RGB, ``(height, width, 3)``, row 0 on top.

    Sums the images of :func:`passes` (all with the same seed, i.e. the same pixel
    sample positions).  ``seed`` defaults to the scene's ``render.seed``.
    """
    mi = _mitsuba(variant)
    cam = doc["camera"]
    img = np.zeros((int(cam["height"]), int(cam["width"]), 3), np.float64)
    if seed is None:
        seed = int(doc.get("render", {}).get("seed", 0))
    for d in passes(doc, base_dir=base_dir, integrator=integrator, max_depth=max_depth,
                    spp=spp, seed=seed):
        img += np.asarray(mi.render(mi.load_dict(d), seed=seed), np.float64)
    return img.astype(np.float32)
