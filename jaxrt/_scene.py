"""Scene files and documents -> :class:`Scene`: static structure plus a parameter pytree.

Everything here runs on the host, once per scene: validation (each error names the file,
the field and the problem), mesh loading, the default epsilon, and the flattening of shapes
into arrays per primitive kind.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from typing import Any, Mapping, Optional

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float

from . import _obj
from ._errors import SceneError
from ._texture import Texture, read_texture
from ._validate import Reader, unit
from .geometry import Geometry, Patches, Planes, Spheres
from .geometry._patch import accelerate, with_texcoords
from .geometry._mesh import load_mesh, mesh_geometry
from .lights import Faces, Lights
from .lights._area import DEFAULT_SAMPLES, area_light
from .lights import parse as parse_lights

from ._materials import COLOR_FIELDS, FRESNEL, HIGHLIGHT
from ._materials import FIELDS as MATERIAL_FIELDS
SAMPLERS = ("center", "grid", "stratified", "random")
# the texture coordinates of a patch's v0, v0 + e1, v0 + e2: a quad's (s, t), a triangle's default
DEFAULT_UV = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])


# Surfaces farther than ``FAR`` times the scene's size (:func:`far_limit`) from a ray's origin are not
# seen by the rays a path follows (camera, mirror and refracted rays; shadow rays keep every
# blocker): an infinite plane is cut within ~1e-8 rad of its horizon, below any pixel's footprint.
# Beyond it float32 tangents overflow: a quad of eta 1e20 bent rays parallel to a floor to 1e-18,
# the floor met them 1e17 away, and the next level's tangents (1e18 x 1e17) were inf, NaN where a
# zero weight multiplied them (tests/test_extremes.py).
FAR = 1e8


def _half_diagonal(points: np.ndarray) -> tuple[float, float]:
    """The half diagonal of the points' bounding box as ``(scale, norm)``, their product (kept
    apart so that no step overflows); ``scale`` 0 where the box is a point."""
    half = points.max(0) / 2 - points.min(0) / 2  # half the box's extent; never overflows
    scale = float(np.max(np.abs(half)))
    return scale, float(np.linalg.norm(half / scale)) if scale > 0 else 0.0


def far_limit(points: np.ndarray) -> float:
    """``FAR`` times the diagonal of the points' bounding box (the shapes' extents, the camera's
    eye); inf (no limit) where the box is a point or the product overflows."""
    scale, norm = _half_diagonal(points)
    with np.errstate(over="ignore"):
        return float(np.float64(2.0 * FAR) * scale * norm) if scale > 0 else math.inf


@dataclass(frozen=True)
class Settings:
    """The scene's ``render`` block, with defaults filled in."""

    spp: int = 1
    sampler: str = "center"
    seed: int = 0
    max_depth: int = 4
    epsilon: float = 1e-4
    min_weight: float = 0.0


class Camera(eqx.Module):
    eye: Float[Array, "3"]
    look_at: Float[Array, "3"]
    up: Float[Array, "3"]
    fov: Float[Array, ""]  # a value: cameras with other fields of view share one program
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)


class Scene(eqx.Module):
    """A loaded scene: what exists (static structure, geometry arrays) and what varies (``params``)."""

    camera: Camera
    geometry: Geometry
    lights: Lights
    params: dict[str, np.ndarray]
    epsilon: np.ndarray  # the ray offset (a value, not structure: it does not change the program)
    # the far limit of the rays a path follows: surfaces farther than this from a ray's origin
    # are not seen (``FAR`` times the scene's size; a value, like ``epsilon``)
    far: np.ndarray
    materials: tuple[str, ...] = eqx.field(static=True)
    fresnel: tuple[str, ...] = eqx.field(static=True)
    settings: Settings = eqx.field(static=True)
    file: Optional[str] = eqx.field(static=True, default=None)
    # the textured colour fields (their texels are the parameters ``name.field``, (H, W, 3))
    textures: tuple[Texture, ...] = eqx.field(static=True, default=())
    # per material: its highlight model, "phong" or "blinn"
    highlight: tuple[str, ...] = eqx.field(static=True, default=())
    # the area lights of the obj shapes' emissive materials: (the light's radiance path, the material)
    emitters: tuple[tuple[str, str], ...] = eqx.field(static=True, default=())


def load_scene(path: str | os.PathLike) -> Scene:
    """Load a scene file (JSON, format 1). Raises :class:`SceneError` on any invalid input."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as e:
        raise SceneError(path, "<file>", f"cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise SceneError(path, "<file>", "not UTF-8 text") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise SceneError(path, "<file>", f"invalid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    except RecursionError:
        raise SceneError(path, "<file>", "invalid JSON: nested too deeply") from None
    return scene_from_dict(doc, base_dir=os.path.dirname(os.path.abspath(path)), file=path)


def scene_from_dict(doc: Mapping[str, Any], *, base_dir: str | os.PathLike = ".", file: str | None = None) -> Scene:
    """Build a scene from a document (the parsed JSON); mesh files resolve against ``base_dir``."""
    return _Loader(file, os.fspath(base_dir)).scene(doc)


class _Loader:
    def __init__(self, file: str | None, base_dir: str):
        self.r = Reader(file)
        self.base_dir = base_dir
        self.emitters: list = []  # (AreaLight, Ke) of the obj shapes' emissive materials, in order

    def scene(self, doc: Any) -> Scene:
        r = self.r
        doc = r.object(doc, "", ("format", "camera", "render", "background", "ambient", "materials", "shapes", "lights"),
                       required=("camera",))
        if "format" in doc:
            fmt = r.integer(doc["format"], "format")
            if fmt != 1:
                raise r.fail("format", f"unsupported format {fmt} (this renderer reads format 1)")
        camera = self.camera(doc["camera"])
        params: dict[str, np.ndarray] = {
            "ambient": r.color(doc.get("ambient", 0.0), "ambient"),
            "background": r.color(doc.get("background", 0.0), "background"),
        }
        objs, extra = self.obj_files(doc.get("shapes", []), doc.get("materials", {}))
        names, fresnel, textures, highlight = self.materials(doc.get("materials", {}), params, extra)
        index = {name: i for i, name in enumerate(names)}
        spheres, planes, patches, points, faces = self.shapes(doc.get("shapes", []), index,
                                                              {names[t.material] for t in textures}, objs)
        lights = parse_lights(self.r, doc.get("lights", []), params, faces)
        if self.emitters:  # the obj shapes' Ke emitters, after the scene's own lights
            paths = tuple(f"lights[{lights.count + k}].radiance" for k in range(len(self.emitters)))
            params.update({p: ke for p, (_, ke, _) in zip(paths, self.emitters)})
            lights = Lights(lights.arrays + tuple(light for light, _, _ in self.emitters),
                            lights.kinds + ("area",) * len(paths), lights.paths + paths)
        points.append(np.asarray(camera.eye)[None])
        pts = np.concatenate([np.reshape(p, (-1, 3)) for p in points])
        settings = self.settings(doc.get("render", {}), pts)
        return Scene(camera=camera, geometry=Geometry(spheres, planes, patches), lights=lights, params=params,
                     epsilon=np.asarray(settings.epsilon), far=np.asarray(far_limit(pts)), materials=names,
                     fresnel=fresnel, settings=settings, file=r.file, textures=textures, highlight=highlight,
                     emitters=tuple((p, name) for p, (_, _, name) in zip(lights.paths[lights.count - len(self.emitters):],
                                                                        self.emitters)))

    def camera(self, c: Any) -> Camera:
        r = self.r
        c = r.object(c, "camera", ("eye", "look_at", "up", "fov", "width", "height"),
                     required=("eye", "look_at", "up", "fov", "width", "height"))
        eye, look_at = r.vector(c["eye"], "camera.eye"), r.vector(c["look_at"], "camera.look_at")
        up = r.vector(c["up"], "camera.up", nonzero=True)
        fov = r.number(c["fov"], "camera.fov", gt=0, lt=180)
        width, height = r.integer(c["width"], "camera.width", ge=1), r.integer(c["height"], "camera.height", ge=1)
        with np.errstate(over="ignore"):
            forward = look_at - eye
        if not np.all(np.isfinite(forward)):
            raise r.fail("camera.look_at", "look_at - eye overflows: the points are too far apart")
        if not np.any(forward != 0):
            raise r.fail("camera.look_at", "must differ from camera.eye")
        f, u = unit(forward), unit(up)
        if np.linalg.norm(np.cross(f, u)) < 1e-9:
            raise r.fail("camera.up", "must not be parallel to the viewing direction (look_at - eye)")
        # only up's direction matters; stored unit so that a tiny or huge up survives float32
        return Camera(eye, look_at, u, fov, width, height)

    def settings(self, s: Any, points: np.ndarray) -> Settings:
        r = self.r
        s = r.object(s, "render", ("spp", "sampler", "seed", "max_depth", "epsilon", "min_weight"))
        spp = r.integer(s.get("spp", 1), "render.spp", ge=1)
        if "sampler" in s:
            sampler = r.string(s["sampler"], "render.sampler", SAMPLERS)
            problem = sampler_problem(sampler, spp)
            if problem:
                raise r.fail("render.sampler", problem)
        else:
            sampler = default_sampler(spp)
        seed = r.integer(s.get("seed", 0), "render.seed", ge=0)
        max_depth = r.integer(s.get("max_depth", 4), "render.max_depth", ge=0)
        if "epsilon" in s:
            epsilon = r.number(s["epsilon"], "render.epsilon", gt=0)
        else:
            scale, norm = _half_diagonal(points)
            epsilon = 2e-4 * scale * norm if scale > 0 else 1e-4
        min_weight = r.number(s.get("min_weight", 0), "render.min_weight", ge=0)
        return Settings(spp, sampler, seed, max_depth, epsilon, float(min_weight))

    def obj_files(self, shapes: Any, mats: Any):
        """The ``obj`` shapes' files read ahead of the materials (their MTL materials join the
        scene's): ``({shape index: ObjShape}, [(name, material document), ...])``, the MTL
        materials the scene does not define, in order of first use, and ``default`` where a face
        needs it and the scene has none."""
        r = self.r
        if not isinstance(shapes, list):
            return {}, []  # shapes() names the problem
        own = {k for k in mats if isinstance(k, str) and not k.startswith("_")} if isinstance(mats, dict) else set()
        objs, defined, default = {}, {}, False
        for k, s in enumerate(shapes):
            if not (isinstance(s, dict) and s.get("type") == "obj"):
                continue
            field = f"shapes[{k}]"
            s = r.object(s, field, ("type", "file", "transform", "smooth", "light_samples"), required=("file",))
            name = r.string(s["file"], f"{field}.file")
            objs[k] = _obj.load_obj(os.path.join(self.base_dir, name), own, defined)
            default |= _obj.uses_default(objs[k])
        extra = [(name, _obj.material_doc(m)) for name, m in defined.items()]
        if default and "default" not in own and "default" not in defined:
            extra.append(("default", dict(_obj.DEFAULT_MATERIAL)))
        return objs, extra

    def materials(self, mats: Any, params: dict, extra=()):
        """``(names, fresnel, textures, highlight)`` of the scene's materials, then of ``extra``
        (``(name, document)`` pairs from MTL files: their names are never comments), their
        parameters added to ``params``. A name may contain ``.`` (a parameter path's field is
        what follows its last ``.``), not ``[`` or ``]``."""
        r = self.r
        if not isinstance(mats, dict):
            raise r.fail("materials", "expected an object from material names to materials")
        names, fresnel, textures, highlight = [], [], [], []
        entries = [(name, m) for name, m in mats.items() if not (isinstance(name, str) and name.startswith("_"))]
        for name, m in entries + list(extra):
            if not isinstance(name, str):
                raise r.fail("materials", f"material names must be strings, got {name!r}")
            field = f"materials.{name}"
            if not name or any(ch in name for ch in "[]"):
                raise r.fail(field, "a material name must be non-empty and contain no '[' or ']'")
            m = r.object(m, field, MATERIAL_FIELDS + ("fresnel", "highlight"))
            for key in COLOR_FIELDS:
                value = m.get(key, 0.0)
                if isinstance(value, dict):
                    params[f"{name}.{key}"], scale = read_texture(r, value, f"{field}.{key}", self.base_dir)
                    textures.append(Texture(len(names), key, scale))
                else:
                    params[f"{name}.{key}"] = r.color(value, f"{field}.{key}")
            params[f"{name}.p"] = np.asarray(r.number(m.get("p", 1.0), f"{field}.p", gt=0))
            params[f"{name}.eta"] = np.asarray(r.number(m.get("eta", 1.0), f"{field}.eta", gt=0))
            default = "exact" if "eta" in m else "none"
            fresnel.append(r.string(m.get("fresnel", default), f"{field}.fresnel", FRESNEL))
            highlight.append(r.string(m.get("highlight", "phong"), f"{field}.highlight", HIGHLIGHT))
            names.append(name)
        return tuple(names), tuple(fresnel), tuple(textures), tuple(highlight)

    def shapes(self, shapes: Any, index: dict[str, int], textured: set = frozenset(), objs=None):
        """The shapes as arrays per kind, the points that bound them and, per shape, its faces
        (:class:`~jaxrt.lights.Faces`, for the area lights on it); ``textured``: the names of the
        textured materials (their shapes need texture coordinates, and the patches carry them
        where any exists); ``objs``: the ``obj`` shapes' files, read (:meth:`obj_files`)."""
        r = self.r
        if not isinstance(shapes, list):
            raise r.fail("shapes", "expected a list of shapes")
        sph = {"center": [], "radius": [], "material": []}
        pln = {"point": [], "normal": [], "material": []}
        pat = {"v0": [], "e1": [], "e2": [], "normals": [], "quad": [], "material": [], "uv": []}
        points, faces = [], []
        keys = {
            "sphere": ("center", "radius"),
            "plane": ("point", "normal"),
            "quad": ("corner", "edge1", "edge2"),
            "triangle": ("vertices",),
            "mesh": (),
            "obj": (),
        }
        for k, s in enumerate(shapes):
            field = f"shapes[{k}]"
            if not isinstance(s, dict):
                raise r.fail(field, "expected an object")
            kind = r.string(s.get("type"), f"{field}.type", tuple(keys)) if "type" in s else None
            if kind is None:
                raise r.fail(f"{field}.type", "missing required field")
            if kind == "obj":
                first = sum(len(a) for a in pat["quad"])
                points += self._obj_patches(pat, (objs or {})[k], s, field, index, textured)
                faces.append(Faces(kind, None, None, None, None, first, first))  # its emitters come from its MTL
                continue
            allowed = ("type", "material") + keys[kind]
            if kind == "mesh":
                allowed += ("file", "vertices", "faces", "transform", "smooth", "uv")
            if kind == "triangle":
                allowed += ("uv",)
            s = r.object(s, field, allowed, required=("type", "material") + keys[kind])
            mname = r.string(s["material"], f"{field}.material")
            if mname not in index:
                known = ", ".join(index) or "none defined"
                raise r.fail(f"{field}.material", f"unknown material {mname!r} (known: {known})")
            mat = index[mname]
            if kind == "plane" and mname in textured:
                raise r.fail(field, f"material {mname!r} is textured, and a plane has no texture coordinates "
                                    "(use a quad)")
            first = sum(len(a) for a in pat["quad"])
            if kind == "sphere":
                c = r.vector(s["center"], f"{field}.center")
                rad = r.number(s["radius"], f"{field}.radius", gt=0)
                with np.errstate(over="ignore"):
                    box = [c - rad, c + rad]
                if not np.all(np.isfinite(box)):
                    raise r.fail(field, "the sphere's bounds (center +- radius) overflow")
                sph["center"].append(c), sph["radius"].append(rad), sph["material"].append(mat)
                points += box
            elif kind == "plane":
                p = r.vector(s["point"], f"{field}.point")
                n = r.direction(s["normal"], f"{field}.normal")
                pln["point"].append(p), pln["normal"].append(n), pln["material"].append(mat)
            elif kind in ("quad", "triangle"):
                with np.errstate(over="ignore", invalid="ignore"):
                    if kind == "quad":
                        v0 = r.vector(s["corner"], f"{field}.corner")
                        e1 = r.vector(s["edge1"], f"{field}.edge1")
                        e2 = r.vector(s["edge2"], f"{field}.edge2")
                        corners = [v0, v0 + e1, v0 + e2, v0 + e1 + e2]
                    else:
                        vs = s["vertices"]
                        if not isinstance(vs, list) or len(vs) != 3:
                            raise r.fail(f"{field}.vertices", "expected a list of three points")
                        a, b, c = (r.vector(v, f"{field}.vertices[{i}]") for i, v in enumerate(vs))
                        v0, e1, e2 = a, b - a, c - a
                        corners = [a, b, c]
                    if not (np.all(np.isfinite(corners)) and np.all(np.isfinite([e1, e2]))):
                        raise r.fail(field, f"the {kind}'s coordinates overflow")
                    # the normal from the edges scaled to unit size: no underflow or overflow
                    n = np.cross(e1 / max(np.max(np.abs(e1)), 1e-300), e2 / max(np.max(np.abs(e2)), 1e-300))
                    ln = np.linalg.norm(n)
                if not ln > 0:
                    what = "edge1 and edge2 are parallel" if kind == "quad" else "the vertices are collinear"
                    raise r.fail(field, f"degenerate {kind}: {what}, so it has no area and no normal")
                points += corners
                uv = DEFAULT_UV
                if "uv" in s:
                    uv = r.array(s["uv"], f"{field}.uv", 2)
                    if len(uv) != 3:
                        raise r.fail(f"{field}.uv", f"expected three [u, v] pairs (one per vertex), got {len(uv)}")
                self._add_patches(pat, v0[None], e1[None], e2[None], np.repeat((n / ln)[None, None], 3, 1),
                                  kind == "quad", mat, uv[None])
            else:
                v, f, normals, uv = load_mesh(s, field, r, self.base_dir)
                if uv is None and mname in textured:
                    raise r.fail(field, f"material {mname!r} is textured but the mesh has no texture coordinates "
                                        "(give 'uv', or a mesh file with them)")
                a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
                self._add_patches(pat, a, b - a, c - a, normals, False, mat,
                                  uv[f] if uv is not None else np.zeros((len(f), 3, 2)))
                points += [v.min(0), v.max(0)]
            if kind in ("sphere", "plane"):
                faces.append(Faces(kind, None, None, None, None, first, first))
            else:
                faces.append(Faces(kind, pat["v0"][-1], pat["e1"][-1], pat["e2"][-1], pat["quad"][-1], first,
                                   first + len(pat["quad"][-1])))
        spheres = planes = patches = None
        if sph["radius"]:
            spheres = Spheres(np.array(sph["center"]), np.array(sph["radius"]), np.array(sph["material"], np.int32))
        if pln["material"]:
            planes = Planes(np.array(pln["point"]), np.array(pln["normal"]), np.array(pln["material"], np.int32))
        if pat["material"]:
            patches = Patches(*(np.concatenate(pat[k]) for k in ("v0", "e1", "e2", "normals")),
                              np.concatenate(pat["quad"]), np.concatenate(pat["material"]).astype(np.int32))
            if textured:  # only a scene with textures carries texture coordinates
                patches = with_texcoords(patches, np.concatenate(pat["uv"]))
            patches = accelerate(patches)  # BVH and Embree key, built once here
        return spheres, planes, patches, points, faces

    def _obj_patches(self, pat, obj, s, field, index, textured) -> list:
        """An ``obj`` shape's faces as patches (the ``mesh`` machinery, per-face materials);
        returns the corners of the bounding box of the vertices its faces use."""
        r = self.r
        if "light_samples" in s:
            n = r.integer(s["light_samples"], f"{field}.light_samples", ge=1)
            if math.isqrt(n) ** 2 != n:
                raise r.fail(f"{field}.light_samples", f"must be a perfect square (n*n), got {n}")
        mesh = obj.mesh
        v, f, normals = mesh_geometry(mesh.v, mesh.faces, s, field, r)
        zero = _obj.zero_area(v, f)
        if zero.any():
            _obj.warn_zero_area(mesh, zero)
        local = obj.face_names()
        mat = np.array([index.get(n, -1) for n in obj.names], np.int32)[local]  # "default" only where used
        uv = np.zeros((len(f), 3, 2))
        is_textured = np.array([n in textured for n in obj.names])[local]
        if is_textured.any():
            _obj.check_texcoords(mesh, is_textured, obj.names, local)
        if mesh.vt is not None:
            has = np.all(mesh.face_vt >= 0, axis=1)
            uv[has] = mesh.vt[mesh.face_vt[has]]
        # each emissive material's faces in one run (by its first face), the others after them, so
        # that an area light's patches are a range of the scene's
        names = [obj.names[i] for i in local]
        emitters = list(dict.fromkeys(n for n in names if n in obj.emits))
        order = np.argsort(np.array([emitters.index(n) if n in obj.emits else len(emitters) for n in names]),
                           kind="stable")
        f, normals, mat, uv = f[order], normals[order], mat[order], uv[order]
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        first = sum(len(q) for q in pat["quad"])
        self._add_patches(pat, a, b - a, c - a, normals, False, mat, uv)
        samples = s.get("light_samples", DEFAULT_SAMPLES)
        for name in emitters:  # one area light per emissive material, by its first face
            run = np.flatnonzero(np.array([names[i] for i in order]) == name)
            lo, hi = int(run[0]), int(run[-1]) + 1
            faces = Faces("obj", a[lo:hi], (b - a)[lo:hi], (c - a)[lo:hi], np.zeros(hi - lo, bool), first + lo,
                          first + hi)
            self.emitters.append((area_light(faces, samples), np.asarray(obj.emits[name], np.float64), name))
        used = v[np.unique(f)]  # the scene's size counts the vertices faces use
        return [used.min(0), used.max(0)]

    @staticmethod
    def _add_patches(pat, v0, e1, e2, normals, quad, mat, uv):
        n = len(v0)
        pat["v0"].append(v0), pat["e1"].append(e1), pat["e2"].append(e2), pat["normals"].append(normals)
        pat["quad"].append(np.full(n, quad)), pat["material"].append(np.full(n, mat)), pat["uv"].append(uv)


def default_sampler(spp: int) -> str:
    """``center`` for 1 sample, ``stratified`` for a perfect square, else ``random``."""
    if spp == 1:
        return "center"
    return "stratified" if math.isqrt(spp) ** 2 == spp else "random"


def sampler_problem(sampler: str, spp: int) -> str | None:
    """Why ``sampler`` cannot take ``spp`` samples per pixel, or None."""
    if sampler == "center" and spp != 1:
        return f"'center' takes exactly 1 sample per pixel, got spp {spp}"
    if sampler in ("grid", "stratified") and math.isqrt(spp) ** 2 != spp:
        return f"{sampler!r} needs spp to be a perfect square (n*n), got {spp}"
    return None
