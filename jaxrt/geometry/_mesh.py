"""Triangle meshes: loading with trimesh, transforms, flat and smooth shading normals."""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

from .._validate import Reader, unit


def rotation(axis: np.ndarray, degrees: float) -> np.ndarray:
    """Right-hand-rule rotation by ``degrees`` about ``axis`` (need not be unit), 3x3."""
    a = unit(np.asarray(axis, np.float64))
    th = np.radians(degrees)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * (k @ k)


def _transform(t, field: str, r: Reader) -> np.ndarray:
    """The 4x4 matrix of a mesh ``transform`` block (scale, then rotate, then translate; or ``matrix``)."""
    t = r.object(t, field, ("scale", "rotate", "translate", "matrix"))
    if "matrix" in t:
        if len(t) > 1:
            raise r.fail(field, "give either 'matrix' or scale/rotate/translate, not both")
        m = r.array(t["matrix"], f"{field}.matrix", 4)
        if m.shape != (4, 4):
            raise r.fail(f"{field}.matrix", f"expected 4 rows of 4 numbers, got {m.shape[0]} rows")
        if not np.array_equal(m[3], [0, 0, 0, 1]):
            raise r.fail(f"{field}.matrix", "the last row must be [0, 0, 0, 1]")
        if np.linalg.matrix_rank(m[:3, :3]) < 3:  # relative to the matrix's size: any scale is fine
            raise r.fail(f"{field}.matrix", "is singular")
        return m
    m = np.eye(4)
    if "scale" in t:
        s = t["scale"]
        if isinstance(s, (list, tuple)):
            s = r.vector(s, f"{field}.scale")
        else:
            s = np.full(3, r.number(s, f"{field}.scale"))
        if np.any(s == 0):
            raise r.fail(f"{field}.scale", "must be non-zero")
        m = np.diag(np.append(s, 1.0)) @ m
    if "rotate" in t:
        rot = r.vector(t["rotate"], f"{field}.rotate", 4)
        if not np.any(rot[:3] != 0):
            raise r.fail(f"{field}.rotate", "the axis (first three numbers) must not be zero")
        rm = np.eye(4)
        rm[:3, :3] = rotation(rot[:3], rot[3])
        m = rm @ m
    if "translate" in t:
        tm = np.eye(4)
        tm[:3, 3] = r.vector(t["translate"], f"{field}.translate")
        m = tm @ m
    return m


def _rescaled(e: np.ndarray) -> np.ndarray:
    """Each row divided by its largest absolute component (zero rows stay zero)."""
    m = np.max(np.abs(e), axis=1, keepdims=True)
    return np.divide(e, m, out=np.zeros_like(e), where=m > 0)


def _read_file(path: str, field: str, r: Reader):
    import trimesh

    if not os.path.isfile(path):
        raise r.fail(f"{field}.file", f"mesh file not found: {path}")
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as e:  # trimesh raises many types for bad files
        raise r.fail(f"{field}.file", f"cannot load mesh {path}: {type(e).__name__}: {e}") from None
    if not isinstance(mesh, trimesh.Trimesh):  # defensive: force="mesh" returns a Trimesh in trimesh 4
        raise r.fail(f"{field}.file", f"{path} holds no triangle mesh")
    v = np.asarray(mesh.vertices, np.float64)
    uv = getattr(mesh.visual, "uv", None)  # OBJ vt, GLB TEXCOORD_0, PLY s, t (seams kept: trimesh
    # merges only vertices whose texture coordinates agree)
    if uv is not None:
        uv = np.asarray(uv, np.float64)
        if uv.shape != (len(v), 2) or not np.all(np.isfinite(uv)):  # defensive: trimesh gives one per vertex
            raise r.fail(f"{field}.file", f"{path}: its texture coordinates are not one finite (u, v) per vertex")
    return v, np.asarray(mesh.faces, np.int64), path, uv


def load_mesh(s: dict, field: str, r: Reader, base_dir: str):
    """Vertices (transformed), faces, per-corner shading normals (F x 3 x 3) and per-vertex texture
    coordinates (V x 2: inline ``uv``, else the file's, else ``None``) of a ``mesh`` shape."""
    has_file = "file" in s
    if has_file == ("vertices" in s or "faces" in s):
        raise r.fail(field, "a mesh needs either 'file' or both 'vertices' and 'faces'")
    if has_file:
        name = r.string(s["file"], f"{field}.file")
        v, f, where, uv = _read_file(os.path.join(base_dir, name), field, r)
    else:
        uv = None
        for key in ("vertices", "faces"):
            if key not in s:
                raise r.fail(f"{field}.{key}", "missing required field")
        v = r.array(s["vertices"], f"{field}.vertices", 3)
        f = r.array(s["faces"], f"{field}.faces", 3, integer=True)
        where = None
    label = f"{field}.file" if where else f"{field}.faces"
    if len(f) == 0 or len(v) == 0:
        raise r.fail(label, f"empty mesh{' in ' + where if where else ''}: no faces")
    if not np.all(np.isfinite(v)):  # defensive: Reader.array checks inline arrays, trimesh drops such vertices
        raise r.fail(f"{field}.file" if where else f"{field}.vertices", "non-finite vertex coordinates")
    if f.min() < 0 or f.max() >= len(v):
        bad = int(np.argwhere((f < 0) | (f >= len(v)))[0, 0])
        raise r.fail(label, f"face {bad} indexes a vertex out of range (there are {len(v)} vertices)")
    if "uv" in s:
        uv = r.array(s["uv"], f"{field}.uv", 2)
        if len(uv) != len(v):
            raise r.fail(f"{field}.uv", f"expected one [u, v] per vertex ({len(v)}), got {len(uv)}")
    v, f, normals = mesh_geometry(v, f, s, field, r, f"{field}.file" if where else f"{field}.vertices")
    return v, f, normals, uv


def mesh_geometry(v: np.ndarray, f: np.ndarray, s: dict, field: str, r: Reader, where_v: Optional[str] = None):
    """The shape ``s``'s ``transform`` applied to the vertices ``v`` and its shading normals
    (``smooth``: trimesh's angle-weighted ``vertex_normals`` of the transformed mesh, else the
    face normals; F x 3 x 3, per corner): ``(v, f, normals)``. ``where_v`` names the vertices
    in errors (default ``FIELD.file``)."""
    import trimesh

    where_v = where_v or f"{field}.file"
    if "transform" in s:
        m = _transform(s["transform"], f"{field}.transform", r)
        with np.errstate(over="ignore", invalid="ignore"):
            v = v @ m[:3, :3].T + m[:3, 3]
        if not np.all(np.isfinite(v)):
            raise r.fail(f"{field}.transform", "the transformed vertex coordinates overflow")
    smooth = r.boolean(s.get("smooth", False), f"{field}.smooth")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    with np.errstate(over="ignore", invalid="ignore"):
        e1, e2 = b - a, c - a
    if not (np.all(np.isfinite(e1)) and np.all(np.isfinite(e2))):
        raise r.fail(f"{field}.transform" if "transform" in s else where_v, "the vertex coordinates overflow")
    if smooth:
        # scaled by a power of two (exact, and the normals do not depend on scale) so that
        # trimesh's cross products cannot overflow or underflow
        top = float(np.max(np.abs(v)))
        s2 = 2.0 ** np.floor(np.log2(top)) if top > 0 else 1.0
        mesh = trimesh.Trimesh(v / s2, f, process=False)
        vn = np.asarray(mesh.vertex_normals, np.float64)
        normals = vn[f]
    else:
        fn = np.cross(_rescaled(e1), _rescaled(e2))  # rescaled edges: neither underflow nor overflow
        ln = np.linalg.norm(fn, axis=1, keepdims=True)
        fn = np.divide(fn, ln, out=np.zeros_like(fn), where=ln > 0)
        normals = np.repeat(fn[:, None], 3, axis=1)
    return v, f, normals
