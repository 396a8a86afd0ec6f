"""Wavefront OBJ + MTL: reading the files, mapping MTL materials to the model (the scene format's
illum table), and writing materials back out as MTL.

What is parsed here and what comes from trimesh, and why:

- **OBJ** is parsed here, vectorised with NumPy (each run of consecutive ``v``, ``vt`` or ``f``
  lines is one slice of the file, parsed by one ``np.fromstring``): ``v`` (the first three
  numbers; a ``w`` or vertex colours after them are ignored), ``vt`` (``u [v [w]]``, ``v``
  default 0), ``f`` in every form (``v``, ``v/vt``, ``v//vn``, ``v/vt/vn``; ``vn`` indices
  ignored), polygons fanned into ``(v0, vi, vi+1)``, ``usemtl``, ``mtllib`` (several lines, and
  several names on one line). ``vn``, ``o``, ``g``, ``s``, ``l``, ``p`` and every other statement
  are ignored. trimesh's OBJ loader is not used because it merges vertices and groups the
  faces by material (the format keeps the file's ``v`` list and faces as given), and its
  handling of negative indices has an open report (trimesh#2364); here a negative index counts
  back from the vertices read *so far*, as the OBJ specification says. Numbers are parsed to
  float64 (exact decimal conversion, as the file gives them). A line continued with a
  backslash is joined to the next (errors in it name its first line).
- **MTL** is parsed here, line by line: trimesh's parser stores colours as uint8 (``Kd 0.8``
  comes back as 204/255), keeps ``Ni``, ``Tf`` and ``illum`` only as strings, and drops a colour
  line that carries a trailing ``# comment``.
- **trimesh** gives the smooth shading normals (``vertex_normals`` of the whole file as one
  mesh), as it does for ``mesh`` shapes.

Errors are :class:`ObjError` (a :class:`~jaxrt.SceneError`) whose message is one line,
``FILE:LINE: PROBLEM``; where rendering can go on, a one-line warning instead
(``warnings.warn``).
"""

from __future__ import annotations


import math
import os
import re
import warnings
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ._errors import SceneError

ILLUM_MAX = 10
# MTL statements that set a number or a colour of the model (the others are ignored)
_COLOURS = ("Kd", "Ks", "Ke", "Tf")
_NUMBERS = ("Ns", "Ni", "d", "Tr")
_MAPS = ("map_Kd", "map_Ks")
DEFAULT_MATERIAL = {"rho": 0.8}


class ObjError(SceneError):
    """An OBJ or MTL file is invalid. ``str(err)`` is one line, ``FILE:LINE: PROBLEM``."""

    def __init__(self, file: str, line: Optional[int], problem: str):
        super().__init__(file, "", problem)
        self.line = line
        self.args = (f"{self.file}:{line}: {problem}" if line else f"{self.file}: {problem}",)

    def __str__(self) -> str:
        return self.args[0]


def _warn(file: str, line: Optional[int], problem: str) -> None:
    where = f"{file}:{line}" if line else file
    warnings.warn(f"{where}: {problem}", stacklevel=3)


# ---------------------------------------------------------------------------------------- OBJ


@dataclass
class ObjMesh:
    """An OBJ file's geometry as given: ``v`` (V x 3, float64), ``vt`` (T x 2, or None), the
    fanned triangles ``faces`` (F x 3, zero-based into ``v``), ``face_vt`` (F x 3 into ``vt``, -1
    where a face has none), ``face_line`` (F, the 1-based line of each face's ``f``),
    ``face_usemtl`` (F, an index into ``usemtl``, -1 before any), ``usemtl`` (the names of the
    ``usemtl`` statements in file order, with their lines) and ``mtllib`` (the MTL files named,
    in order, as paths relative to the OBJ file, with their lines)."""

    path: str
    v: np.ndarray
    vt: Optional[np.ndarray]
    faces: np.ndarray
    face_vt: np.ndarray
    face_line: np.ndarray
    face_usemtl: np.ndarray
    usemtl: list = field(default_factory=list)  # (name, line)
    mtllib: list = field(default_factory=list)  # (file name, line)


def _rest(line: bytes, keyword_len: int) -> str:
    """The text after a statement's keyword, without a trailing ``# comment`` (a ``#`` after
    blank space that follows the first word: names are never comments, whatever they start
    with) and surrounding blanks."""
    text = line[keyword_len:].decode("utf-8", "replace").strip()
    m = re.search(r"\s#", text)
    return text[: m.start()].rstrip() if m else text


def _runs(idx: np.ndarray) -> list[tuple[int, int]]:
    """Runs of consecutive line numbers in the sorted ``idx``: ``(first, last)`` pairs."""
    if len(idx) == 0:
        return []
    cut = np.flatnonzero(np.diff(idx) != 1)
    firsts = np.concatenate([idx[:1], idx[cut + 1]])
    lasts = np.concatenate([idx[cut], idx[-1:]])
    return list(zip(firsts.tolist(), lasts.tolist()))


def _fromstring(text: bytes, dtype) -> Optional[np.ndarray]:
    """The whitespace-separated numbers of ``text``, or None where one does not parse (the
    caller also compares the count, and parses line by line to name the line)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            return np.fromstring(text, dtype=dtype, sep=" ")
    except ValueError:
        return None


def _clean(chunk: bytes, keyword: bytes) -> bytes:
    """A run of statement lines as numbers and blanks: comments dropped, tabs as spaces, the
    keyword blanked (same length, so the lines stay lines)."""
    if b"#" in chunk:
        chunk = re.sub(rb"#[^\n]*", b"", chunk)
    if b"\t" in chunk:
        chunk = chunk.replace(b"\t", b" ")
    return chunk.replace(keyword, b" " * len(keyword))  # no number of such a line holds its keyword


def _floats_slow(path: str, chunk: bytes, first: int, keyword: bytes, lo: int, cols: int) -> np.ndarray:
    """Line by line: at least ``lo`` numbers per line, the first ``cols`` kept (missing ones 0,
    later ones checked and dropped); an error names the line of a number that does not parse or
    of a short line."""
    rows = []
    for k, line in enumerate(chunk.split(b"\n")):
        toks = line.split(b"#", 1)[0].split()[1:]
        if len(toks) < lo:
            raise ObjError(path, first + k + 1, f"'{keyword.decode()}' needs at least {lo} numbers, got {len(toks)}")
        row = []
        for tok in toks:
            try:
                row.append(float(tok))
            except ValueError:
                raise ObjError(path, first + k + 1, f"cannot parse {tok.decode('utf-8', 'replace')!r} "
                                                   "as a number") from None
        rows.append((row + [0.0] * cols)[:cols])
    return np.array(rows, np.float64).reshape(-1, cols)


def _tokens(text: bytes):
    """The start offset of each blank-separated token of ``text`` (blanks: spaces and newlines)
    and the number of tokens on each of its lines."""
    b = np.frombuffer(text, np.uint8)
    nl = np.flatnonzero(b == 10)
    ch = (b != 32) & (b != 10)
    start = np.flatnonzero(ch & ~np.concatenate([[False], ch[:-1]]))
    return start, np.diff(np.searchsorted(start, np.concatenate([[0], nl + 1, [len(b)]])))


def _floats(path: str, data: bytes, starts, ends, idx, keyword: bytes, cols: int, lo: int) -> np.ndarray:
    """The first ``cols`` numbers of each ``keyword`` line (line indices ``idx``), ``lo`` at
    least; NaN or inf is an error naming the line. Vectorised where every line of a run has the
    same count (``v x y z``, ``v x y z r g b``, ``vt u v w``), line by line otherwise."""
    parts = []
    for first, last in _runs(idx):
        chunk = data[starts[first]:ends[last]]
        n = last - first + 1
        text = _clean(chunk, keyword)
        values = _fromstring(text, np.float64)
        k = values.size // n if values is not None and values.size % n == 0 else 0
        if k >= max(lo, 1) and np.all(_tokens(text)[1] == k):
            values = values.reshape(n, k)[:, :cols]
            if k < cols:
                values = np.concatenate([values, np.zeros((n, cols - k))], axis=1)
        else:  # several counts, or a bad number: line by line (which names the line)
            values = _floats_slow(path, chunk, first, keyword, lo, cols)
        bad = ~np.isfinite(values)
        if bad.any():
            row = int(np.argwhere(bad)[0, 0])
            raise ObjError(path, first + row + 1, f"'{keyword.decode()}' coordinates must be finite, "
                                                  f"got {' '.join(f'{x:g}' for x in values[row])}")
        parts.append(values)
    return np.concatenate(parts) if parts else np.zeros((0, cols))


def _face_tokens(path: str, chunk: bytes, first: int):
    """A run of ``f`` lines -> (per-token vertex index, vt index or None, tokens per line), the
    indices as written (1-based, negative relative); vectorised where every token of the run has
    the same form, line by line otherwise."""
    text = _clean(chunk, b"f")
    tok_start, per_line = _tokens(text)
    slash = np.flatnonzero(np.frombuffer(text, np.uint8) == 47)
    nt = len(tok_start)
    if nt:
        per_tok = np.bincount(np.searchsorted(tok_start, slash, side="right") - 1, minlength=nt)
        k = int(per_tok[0])
        double = text.count(b"//")
        if np.all(per_tok == k) and k <= 2 and double in (0, nt) and (double == 0 or k == 2):
            comps = 1 + k - (1 if double else 0)
            nums = _fromstring(text.replace(b"//", b" ").replace(b"/", b" "), np.int64)
            if nums is not None and nums.size == nt * comps:
                nums = nums.reshape(nt, comps)
                has_vt = comps >= 2 and not double
                return nums[:, 0], (nums[:, 1] if has_vt else None), per_line
    return _face_tokens_slow(path, chunk, first)


def _face_tokens_slow(path: str, chunk: bytes, first: int):
    vi, ti, counts = [], [], []
    any_vt = False
    for k, line in enumerate(chunk.split(b"\n")):
        toks = line.split(b"#", 1)[0].split()[1:]
        counts.append(len(toks))
        for tok in toks:
            parts = tok.split(b"/")
            try:
                vi.append(int(parts[0]))
                has = len(parts) > 1 and parts[1] != b""
                ti.append(int(parts[1]) if has else 0)
                if len(parts) > 2 and parts[2] != b"":
                    int(parts[2])
            except ValueError:
                raise ObjError(path, first + k + 1, f"cannot parse the face vertex "
                                                   f"{tok.decode('utf-8', 'replace')!r} (v, v/vt, v//vn or "
                                                   "v/vt/vn, integers)") from None
            any_vt |= has
    vi, ti = np.array(vi, np.int64), np.array(ti, np.int64)
    return vi, (ti if any_vt else None), np.array(counts, np.int64)


def _resolve(path, raw, before, total, line_of_tok, what):
    """1-based and negative (relative to ``before``, the count read so far) indices -> 0-based;
    0, past the ``total`` or before the first is an error naming the line. A 0 in ``raw`` for a
    vt index means "none" and is resolved to -1 by the caller."""
    out = np.where(raw > 0, raw - 1, before + raw)
    bad = (raw == 0) | (out < 0) | (out >= total)
    if bad.any():
        j = int(np.argmax(bad))
        r = int(raw[j])
        if r == 0:
            problem = f"{what} index 0 (OBJ indices start at 1)"
        elif r > 0:
            problem = f"{what} index {r} is past the {total} {what} entries of the file"
        else:
            problem = f"{what} index {r} reaches before the first {what} ({int(before[j])} read so far)"
        raise ObjError(path, int(line_of_tok[j]), problem)
    return out


def _join_continued(m) -> bytes:
    """A line continued over several (``a \\`` newline ``b``) as one, followed by as many
    blank lines as it took, so that the lines after it keep their numbers."""
    text = m.group()
    return text.replace(b"\\\n", b"  ") + b"\n" * text.count(b"\\\n")


def _index(data: bytes):
    """The bytes (padded with newlines) and each line's start and end offsets."""
    buf = np.frombuffer(data + b"\n\n\n", np.uint8)
    nl = np.flatnonzero(buf[: len(data)] == 10)
    return buf, np.concatenate([[0], nl + 1]), np.concatenate([nl, [len(data)]])


def read_obj(path: str) -> ObjMesh:
    """Parse the OBJ file ``path`` (see the module docstring). Raises :class:`ObjError`."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise ObjError(path, None, f"cannot read: {e.strerror or e}") from None
    if b"\r" in data:
        data = data.replace(b"\r", b" ")
    if b"\\\n" in data:  # lines continued (a backslash at the end): joined, blank lines after them
        data = re.sub(rb"(?:[^\n]*?\\\n)+[^\n]*", _join_continued, data)
    buf, starts, ends = _index(data)
    if np.any(((buf[starts] == 32) | (buf[starts] == 9)) & (starts < len(data))):  # statements indented
        data = re.sub(rb"(?m)^[ \t]+", b"", data)
        buf, starts, ends = _index(data)
    c0, c1, c2 = buf[starts], buf[starts + 1], buf[starts + 2]
    ws1, ws2 = (c1 == 32) | (c1 == 9), (c2 == 32) | (c2 == 9)
    ws1 |= c1 == 10  # a keyword alone on its line: a statement with nothing (an error for v and f)
    is_v = (c0 == ord("v")) & ws1
    is_vt = (c0 == ord("v")) & (c1 == ord("t")) & ws2
    is_vn = (c0 == ord("v")) & (c1 == ord("n")) & ws2
    is_f = (c0 == ord("f")) & ws1
    other = ~(is_v | is_vt | is_vn | is_f) & (c0 != 10) & (c0 != ord("#")) & (c0 != 32) & (c0 != 9)
    other &= starts < len(data)
    iv, ivt, i_f = np.flatnonzero(is_v), np.flatnonzero(is_vt), np.flatnonzero(is_f)
    starts, ends = starts.tolist(), ends.tolist()

    usemtl, usemtl_at, mtllib = [], [], []
    for i in np.flatnonzero(other).tolist():
        line = data[starts[i]:ends[i]]
        word = line.split(None, 1)[0] if line.strip() else b""
        if word == b"usemtl":
            usemtl.append((_rest(line, 6), i + 1))
            usemtl_at.append(i)
        elif word == b"mtllib":
            rest = _rest(line, 6)
            whole = os.path.join(os.path.dirname(path), rest)
            names = [rest] if rest and os.path.isfile(whole) else rest.split()
            mtllib += [(n, i + 1) for n in names]

    v = _floats(path, data, starts, ends, iv, b"v", 3, 3)
    vt = _floats(path, data, starts, ends, ivt, b"vt", 2, 1) if len(ivt) else None

    vi_parts, ti_parts, count_parts, line_parts = [], [], [], []
    for first, last in _runs(i_f):
        vi, ti, counts = _face_tokens(path, data[starts[first]:ends[last]], first)
        lines = np.arange(first, last + 1)
        vi_parts.append(vi), count_parts.append(counts), line_parts.append(lines)
        ti_parts.append(ti if ti is not None else np.zeros(len(vi), np.int64))
    if not vi_parts:
        raise ObjError(path, None, "no faces ('f' statements)")
    vi, ti = np.concatenate(vi_parts), np.concatenate(ti_parts)
    counts, flines = np.concatenate(count_parts), np.concatenate(line_parts)
    short = counts < 3
    if short.any():
        j = int(np.argmax(short))
        raise ObjError(path, int(flines[j]) + 1, f"a face needs at least 3 vertices, got {int(counts[j])}")
    line_of_tok = np.repeat(flines, counts)
    v_before = np.searchsorted(iv, line_of_tok) if (vi < 0).any() else np.zeros_like(vi)
    vi = _resolve(path, vi, v_before, len(v), line_of_tok + 1, "vertex")
    has_vt = ti != 0
    if has_vt.any():
        if vt is None:
            j = int(np.argmax(has_vt))
            raise ObjError(path, int(line_of_tok[j]) + 1, f"vt index {int(ti[j])} but the file has no 'vt'")
        t_before = np.searchsorted(ivt, line_of_tok[has_vt]) if (ti < 0).any() else np.zeros(int(has_vt.sum()), np.int64)
        resolved = np.full(len(ti), -1, np.int64)
        resolved[has_vt] = _resolve(path, ti[has_vt], t_before, len(vt), line_of_tok[has_vt] + 1, "vt")
        ti = resolved
    else:
        ti = np.full(len(ti), -1, np.int64)

    # fan each polygon (v0, vi, vi+1): triangle j of a line with k tokens starting at token o
    ntri = counts - 2
    off = np.cumsum(counts) - counts
    tri_line = np.repeat(np.arange(len(counts)), ntri)
    j = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri)
    o = off[tri_line]
    corners = np.stack([o, o + j + 1, o + j + 2], axis=1)
    faces, face_vt = vi[corners], ti[corners]
    face_line = flines[tri_line] + 1
    which = np.searchsorted(np.array(usemtl_at, np.int64), flines, side="right") - 1
    return ObjMesh(path, v, vt, faces, face_vt, face_line, which[tri_line].astype(np.int32), usemtl, mtllib)


# ---------------------------------------------------------------------------------------- MTL


@dataclass
class MtlMaterial:
    """One ``newmtl`` of an MTL file: the statements the model uses, each ``(value, line)``
    (colours as 3 floats, numbers as floats, ``illum`` an int, maps an absolute path)."""

    name: str
    file: str
    line: int
    values: dict = field(default_factory=dict)

    def get(self, key, default=None):
        return self.values[key][0] if key in self.values else default

    def line_of(self, key) -> int:
        return self.values[key][1] if key in self.values else self.line


def _numbers(path, line_no, key, toks):
    out = []
    for t in toks:
        try:
            x = float(t)
        except ValueError:
            raise ObjError(path, line_no, f"{key}: cannot parse {t!r} as a number") from None
        if not math.isfinite(x):
            raise ObjError(path, line_no, f"{key}: must be finite, got {t}")
        out.append(x)
    return out


def read_mtl(path: str) -> dict[str, MtlMaterial]:
    """Parse the MTL file ``path``: ``{name: MtlMaterial}``, the first definition of a name
    kept. Statements the model does not use are ignored; tabs and trailing ``# comments`` are
    blanks. Raises :class:`ObjError` naming ``file:line``."""
    try:
        with open(path, "rb") as f:
            text = f.read().decode("utf-8", "replace")
    except OSError as e:
        raise ObjError(path, None, f"cannot read: {e.strerror or e}") from None
    mats: dict[str, MtlMaterial] = {}
    cur: Optional[MtlMaterial] = None
    for no, raw in enumerate(text.replace("\r", "").split("\n"), 1):
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        key = stripped.split(None, 1)[0]
        if key == "newmtl":
            name = _rest(stripped.encode(), 6)
            if not name:
                raise ObjError(path, no, "newmtl needs a name")
            cur = MtlMaterial(name, path, no)
            mats.setdefault(name, cur)
            continue
        toks = raw.split("#", 1)[0].split()[1:]
        if cur is None or key not in _COLOURS + _NUMBERS + _MAPS + ("illum",):
            continue
        if key in _COLOURS:
            if toks and toks[0] in ("spectral", "xyz"):
                _warn(path, no, f"{key} {toks[0]} is not supported; the statement is ignored")
                continue
            if len(toks) not in (1, 3):
                raise ObjError(path, no, f"{key}: expected 1 or 3 numbers, got {len(toks)}")
            c = _numbers(path, no, key, toks)
            if any(x < 0 for x in c):
                raise ObjError(path, no, f"{key}: must be >= 0, got {' '.join(toks)}")
            cur.values[key] = (tuple(c * 3 if len(c) == 1 else c), no)
        elif key in _NUMBERS:
            if not toks:
                raise ObjError(path, no, f"{key}: expected a number")
            x = _numbers(path, no, key, toks[-1:])[0]  # 'd -halo 0.5': the number is last
            if key == "Ns" and not x > 0:
                raise ObjError(path, no, f"Ns must be > 0, got {toks[-1]}")
            if key == "Ni" and not x > 0:
                raise ObjError(path, no, f"Ni must be > 0, got {toks[-1]}")
            cur.values[key] = (x, no)
        elif key == "illum":
            if len(toks) != 1:
                raise ObjError(path, no, f"illum: expected one integer, got {len(toks)} values")
            try:
                k = int(toks[0])
            except ValueError:
                raise ObjError(path, no, f"illum: cannot parse {toks[0]!r} as an integer") from None
            if not 0 <= k <= ILLUM_MAX:
                raise ObjError(path, no, f"illum must be 0 to {ILLUM_MAX}, got {k}")
            cur.values[key] = (k, no)
        else:  # map_Kd, map_Ks: options, then the file name (the last token)
            if not toks:
                raise ObjError(path, no, f"{key}: expected a file name")
            if len(toks) > 1:
                _warn(path, no, f"{key}: options {' '.join(toks[:-1])!r} are ignored")
            tex = os.path.join(os.path.dirname(os.path.abspath(path)), toks[-1])
            if not os.path.isfile(tex):
                raise ObjError(path, no, f"{key}: texture file not found: {tex}")
            if os.path.splitext(tex)[1].lower() not in (".png", ".exr"):
                raise ObjError(path, no, f"{key}: unsupported texture type {os.path.splitext(tex)[1]!r} "
                                         "(use .png or .exr)")
            cur.values[key] = (tex, no)
    return mats


def material_doc(m: MtlMaterial) -> dict:
    """An MTL material as a scene material (the scene format's illum table, exactly)."""
    illum = m.get("illum", 2)
    kd, ks, tf = m.get("Kd", (0.0,) * 3), m.get("Ks", (0.0,) * 3), m.get("Tf", (1.0,) * 3)
    doc: dict = {"rho": list(kd), "highlight": "blinn", "fresnel": "exact" if illum == 7 else "none"}
    if "map_Kd" in m.values:
        doc["rho"] = {"texture": m.get("map_Kd"), **({"scale": list(kd)} if "Kd" in m.values else {})}
    if illum not in (0, 1, 10):
        doc["rho_s"] = list(ks)
        doc["p"] = m.get("Ns", 1.0)
        if "map_Ks" in m.values:
            doc["rho_s"] = {"texture": m.get("map_Ks"), **({"scale": list(ks)} if "Ks" in m.values else {})}
    if illum in (3, 4, 5, 6, 7, 8, 9):
        doc["rho_r"] = list(ks)
    if illum in (4, 6, 7, 9):
        rho_t = [(1.0 - s) * t for s, t in zip(ks, tf)]
        if any(x < 0 for x in rho_t):
            raise ObjError(m.file, m.line_of("Ks"), f"material {m.name!r}: Ks above 1 makes rho_t = (1 - Ks) Tf "
                                                    "negative")
        doc["rho_t"] = rho_t
    if illum in (6, 7):
        doc["eta"] = m.get("Ni", 1.0)
    return doc


def emission(m: MtlMaterial) -> Optional[tuple]:
    """``Ke`` where it is > 0 in any channel, else None."""
    ke = m.get("Ke")
    return ke if ke is not None and any(x > 0 for x in ke) else None


def check_dissolve(m: MtlMaterial) -> None:
    """The warning for a material with ``d < 1`` or ``Tr > 0`` (dissolve is not in the model)."""
    d, tr = m.get("d"), m.get("Tr")
    if (d is not None and d < 1) or (tr is not None and tr > 0):
        key = "d" if d is not None and d < 1 else "Tr"
        _warn(m.file, m.line_of(key), f"material {m.name!r}: {key} {m.get(key):g} (dissolve) is ignored: "
                                      "the material renders opaque")


# --------------------------------------------------------------------------- the scene's obj shape


@dataclass
class ObjShape:
    """An ``obj`` shape's file with its materials resolved: ``names`` (the scene material of each
    face's ``usemtl`` entry, ``names[-1]`` is ``"default"``: index -1) and ``mtl`` (the MTL
    definition found for each name, for emitters and warnings; None for the scene's own)."""

    mesh: ObjMesh
    names: list
    emits: dict = field(default_factory=dict)  # name -> Ke, for each emissive material

    def face_names(self) -> np.ndarray:
        """The index into ``names`` of each face."""
        return np.where(self.mesh.face_usemtl >= 0, self.mesh.face_usemtl, len(self.names) - 1)


def load_obj(path: str, own, defined: dict) -> ObjShape:
    """Read the OBJ ``path`` and its ``mtllib`` files, and resolve each face's material by the
    scene format's rules: a name in ``own`` (the scene's ``materials``) is the scene's; else
    the first definition wins, from ``defined`` (``{name: MtlMaterial}`` of earlier ``obj``
    shapes, to which this file's new materials are added, in order of first use), then the
    ``mtllib`` files in order; a name defined nowhere (with a warning), and the faces before any
    ``usemtl``, get ``"default"``. An emissive material (``Ke`` > 0, even where the scene
    overrides it) is recorded in ``emits`` (its faces become an area light); ``d < 1`` or
    ``Tr > 0`` a warning."""
    if not os.path.isfile(path):
        raise ObjError(path, None, "OBJ file not found")
    mesh = read_obj(path)
    libs: dict[str, MtlMaterial] = {}
    for fname, line in mesh.mtllib:
        lib = os.path.join(os.path.dirname(path), fname)
        if not os.path.isfile(lib):
            raise ObjError(path, line, f"mtllib file not found: {lib}")
        for name, m in read_mtl(lib).items():
            libs.setdefault(name, m)
    used = set(np.unique(mesh.face_usemtl).tolist())
    names, emits = [], {}
    for k, (name, line) in enumerate(mesh.usemtl):
        if k not in used:  # no face follows it
            names.append("default")
            continue
        m = defined.get(name) or libs.get(name)
        if m is None and name not in own:
            _warn(path, line, f"usemtl {name!r}: no mtllib file defines it, nor the scene; its faces get 'default'")
            name = "default"
        elif m is not None:
            if emission(m) is not None:  # an area light, also where the scene overrides the material
                emits[name] = emission(m)
            if name not in own and name not in defined:
                defined[name] = m
                check_dissolve(m)
        names.append(name)
    names.append("default")
    return ObjShape(mesh, names, emits)


def uses_default(shape: ObjShape) -> bool:
    """Whether any face of ``shape`` has the material ``"default"``."""
    return "default" in {shape.names[i] for i in np.unique(shape.face_names()).tolist()}


def zero_area(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Which faces have no area (collinear or repeated corners; edges rescaled first, so a tiny
    face is not taken for one)."""
    from .geometry._mesh import _rescaled

    a = v[f[:, 0]]
    n = np.cross(_rescaled(v[f[:, 1]] - a), _rescaled(v[f[:, 2]] - a))
    return ~np.any(n != 0, axis=1)


def warn_zero_area(mesh: ObjMesh, zero: np.ndarray) -> None:
    """One warning for the faces of no area (kept: no ray ever hits them)."""
    first = int(mesh.face_line[np.argmax(zero)])
    _warn(mesh.path, first, f"{int(zero.sum())} face(s) of zero area, the first here; kept (no ray hits them)")


def check_texcoords(mesh: ObjMesh, textured: np.ndarray, names: list, which: np.ndarray) -> None:
    """The faces of textured materials (the mask ``textured``; ``names[which]`` their material)
    must all have texture coordinates."""
    lacking = textured & ~np.all(mesh.face_vt >= 0, axis=1)
    if lacking.any():
        j = int(np.argmax(lacking))
        raise ObjError(mesh.path, int(mesh.face_line[j]), f"material {names[which[j]]!r} is textured, but this "
                                                          "face has no texture coordinates (vt)")


# --------------------------------------------------------------------------- a scene around a bare OBJ

FOV = 40.0


def scene_around(path: str, *, width: int = 320, height: int = 240, materials: bool = True,
                 scene_dir: Optional[str] = None) -> dict:
    """A scene document around the OBJ file ``path``: a camera on the box's ``+z`` side looking
    down ``-z`` (``y`` up, OBJ's convention) that frames the bounding box of its vertices (the
    nearest eye on the box's axis that sees all eight corners in a 40 degree vertical field of
    view, moved back 5%), a point light above the camera that gives an irradiance of about 1 at the box's centre (none where a material of the
    file emits: its ``Ke`` is the light), ambient 0, and with ``materials`` its MTL materials
    listed as scene materials (the table's values: editable, and overriding the MTL's; texture
    paths relative to ``scene_dir``, where the document will be written, default the OBJ's
    folder). Raises :class:`ObjError` for a bad file."""
    path = os.path.abspath(path)
    scene_dir = os.path.abspath(scene_dir or os.path.dirname(path))
    defined: dict = {}
    obj = load_obj(path, set(), defined)
    v = obj.mesh.v[np.unique(obj.mesh.faces)]
    lo, hi = v.min(0), v.max(0)
    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo)) / 2 or 1.0
    # the nearest eye on the axis through the centre that sees every corner of the box, plus 5%
    tan_v = math.tan(math.radians(FOV) / 2)
    tan_h = tan_v * width / height
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    reach = np.maximum(np.abs(corners[:, 0] - centre[0]) / tan_h, np.abs(corners[:, 1] - centre[1]) / tan_v)
    dist = 1.05 * float(np.max(corners[:, 2] + reach)) - 0.05 * float(hi[2]) - float(centre[2])
    eye = centre + np.array([0.0, 0.0, max(dist, radius * 1e-3)])
    light = eye + np.array([0.0, radius, 0.0])
    r2 = float(np.sum((light - centre) ** 2))
    doc: dict = {
        "format": 1,
        "camera": {"eye": eye.tolist(), "look_at": centre.tolist(), "up": [0, 1, 0], "fov": FOV,
                   "width": int(width), "height": int(height)},
        "render": {"spp": 1, "max_depth": 4},
        "ambient": 0.0,
        "shapes": [{"type": "obj", "file": os.path.relpath(path, scene_dir)}],
        "lights": [] if any(emission(m) for m in defined.values())
        else [{"type": "point", "position": light.tolist(), "power": 4 * math.pi * r2}],
    }
    if materials:
        mats = {"_comment": "from the OBJ's MTL files (the illum table); an entry here overrides the MTL's, "
                            "delete it to use the MTL's again"}
        for name, m in defined.items():
            mdoc = material_doc(m)
            for key in ("rho", "rho_s"):
                if isinstance(mdoc.get(key), dict):
                    mdoc[key]["texture"] = os.path.relpath(mdoc[key]["texture"], scene_dir)
            mats[name] = mdoc
        doc["materials"] = mats
    return doc


# --------------------------------------------------------------------------- MTL out


def _num(x) -> str:
    return repr(float(x))


def _rgb(c) -> str:
    return " ".join(_num(x) for x in np.broadcast_to(np.asarray(c, np.float64), (3,)))


def _values(scene, params) -> dict:
    """The scene's parameters (host arrays, float64) with ``params`` applied (full paths or
    single channels, as :func:`jaxrt.render` takes them)."""
    from ._paths import parse_path

    out = {k: np.array(v, np.float64) for k, v in scene.params.items()}
    for path, value in (params or {}).items():
        base, ch = parse_path(path, scene.params)
        value = np.asarray(value, np.float64)
        if ch is None:
            out[base] = np.broadcast_to(value, np.shape(out[base])).copy()
        else:
            out[base][ch] = value
    return out


def _file_name(text: str) -> str:
    return re.sub(r"[^\w.+-]", "_", text)


def material_mtl(name: str, f: dict, fresnel: str, highlight: str, textures: dict, ke=None) -> tuple[list[str], dict]:
    """One material as MTL lines (``newmtl`` first) through the inverse of the illum table, and
    the textures to write (``{field: (file name, texels)}``). ``f``: the fields' values
    (colours (3,), a textured field its texels (H, W, 3)); ``textures``: ``{field: (scale,
    file name)}`` of the textured fields. What the table cannot express goes in ``# lost:``
    comments: the nearest ``illum`` is written."""
    lost, lines, out_tex = [], [], {}
    is_tex = lambda k: k in textures
    has = lambda k: is_tex(k) or bool(np.any(f[k] != 0))
    s, r, t = has("rho_s"), has("rho_r"), has("rho_t")
    eta, p = float(f["eta"]), float(f["p"])
    if not (r or t):
        illum = 2 if (s or p != 1) else 1
    elif fresnel != "none":
        illum = 7  # a Fresnel mirror without transmission: illum 7 with Tf 0
    else:
        illum = 3 if not t else (6 if eta != 1 else 4)
    if fresnel == "schlick" and illum == 7:
        lost.append("fresnel 'schlick' (illum 7 is the exact Fresnel)")
    for k in ("rho_r", "rho_t"):
        if is_tex(k):
            lost.append(f"the {k} texture (MTL has no map for it; its mean is written)")
    colour = {k: (f[k].reshape(-1, 3).mean(0) if is_tex(k) else f[k]) for k in ("rho", "rho_s", "rho_r", "rho_t")}
    if "rho" in textures:
        scale, file = textures["rho"]
        lines += [f"Kd {_rgb(scale)}", f"map_Kd {file}"]
        out_tex["rho"] = (file, f["rho"])
    else:
        lines.append(f"Kd {_rgb(f['rho'])}")
    ks = colour["rho_r"] if illum >= 3 else colour["rho_s"]
    if illum >= 2:
        if is_tex("rho_s"):
            scale, file = textures["rho_s"]
            if illum >= 3 and not np.array_equal(np.asarray(scale), ks):
                lost.append(f"rho_s scale {_rgb(scale)} (illum {illum} ties Ks to rho_r {_rgb(ks)})")
            lines += [f"Ks {_rgb(ks if illum >= 3 else scale)}", f"map_Ks {file}"]
            out_tex["rho_s"] = (file, f["rho_s"])
        else:
            if illum >= 3 and not np.array_equal(colour["rho_s"], ks):
                lost.append(f"rho_s {_rgb(colour['rho_s'])} (illum {illum} has rho_s = Ks = rho_r {_rgb(ks)})")
            lines.append(f"Ks {_rgb(ks)}")
        lines.append(f"Ns {_num(p)}")
        if highlight == "phong" and s:
            lost.append("the Phong highlight max(0, v.r)^p (MTL's is Blinn's max(0, n.h)^Ns)")
    elif s:  # unreachable: a highlight gives illum 2 or more
        lost.append("rho_s")
    if illum in (4, 6, 7):
        rho_t, one = np.asarray(colour["rho_t"], np.float64), 1.0 - np.asarray(ks, np.float64)
        tf = np.divide(rho_t, one, out=np.ones(3), where=one != 0)
        if np.any((one == 0) & (rho_t != 0)):
            lost.append(f"rho_t {_rgb(rho_t)} (with Ks = 1, (1 - Ks) Tf transmits nothing)")
        tf = np.where((one == 0) & (rho_t == 0), 0.0, tf)
        lines.append(f"Tf {_rgb(tf)}")
    if illum in (6, 7):
        lines.append(f"Ni {_num(eta)}")
    elif eta != 1:
        lost.append(f"eta {_num(eta)} (only illum 6 and 7 refract with Ni)")
    if ke is not None:  # the radiance of the area light its faces make
        lines.append(f"Ke {_rgb(ke)}")
    lines.append(f"illum {illum}")
    head = [f"newmtl {name}"] + [f"# lost: {x}" for x in lost]
    return head + lines, out_tex


def write_mtl(path, scene, params=None) -> list[str]:
    """Write the materials of ``scene`` (or of several scenes: each name once, the first
    scene's first) as the MTL file ``path``, ``params`` applied (paths as :func:`jaxrt.render`
    takes them: fitted values, say), through the inverse of the scene format's illum table:
    ``Kd = rho``, ``Ks = rho_s`` (``rho_r`` from illum 3 on), ``Ns = p``, ``Ni = eta``,
    ``Tf = rho_t / (1 - Ks)``, ``Ke`` the radiance of the area light an emissive material's faces
    make (``lights[i].radiance``, fitted or not), ``illum`` from the terms present; a textured ``rho`` or
    ``rho_s`` as ``map_Kd``/``map_Ks`` naming an EXR of its texels written beside the MTL
    (``STEM.NAME.FIELD.exr``), its scale as ``Kd``/``Ks``; what the table cannot express (a
    mirror whose ``rho_r`` differs from ``rho_s``, a Phong highlight, Schlick's Fresnel, ...)
    with the nearest ``illum`` and a ``# lost:`` comment. The file reads back (as an ``obj``
    shape's MTL) to the same materials to 1e-6 relative where nothing is lost. The MTL is
    written whole or not at all (a temporary file, then renamed). Returns the files written."""
    from .io import atomic_write, save_image

    path = os.fspath(path)
    scenes = scene if isinstance(scene, (list, tuple)) else [scene]
    stem = os.path.splitext(os.path.basename(path))[0]
    folder = os.path.dirname(os.path.abspath(path))
    blocks, images, seen = [], [], set()
    for sc in scenes:
        values = _values(sc, params)
        highlight = sc.highlight or ("phong",) * len(sc.materials)
        for i, name in enumerate(sc.materials):
            if name in seen:
                continue
            seen.add(name)
            tex = {t.field: (t.scale, _file_name(f"{stem}.{name}.{t.field}.exr")) for t in sc.textures if t.material == i}
            fields = {k: values[f"{name}.{k}"] for k in ("rho", "rho_s", "p", "rho_r", "rho_t", "eta")}
            ke = next((values[p] for p, m in sc.emitters if m == name), None)
            lines, out = material_mtl(name, fields, sc.fresnel[i], highlight[i], tex, ke)
            blocks.append("\n".join(lines))
            images += [(os.path.join(folder, file), texels) for file, texels in out.values()]
    text = "# jaxrt materials: the scene format's illum table, inverted\n\n" + "\n\n".join(blocks) + "\n"
    written = []
    for file, texels in images:
        save_image(file, np.asarray(texels, np.float32))  # atomic
        written.append(file)

    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)

    atomic_write(path, write)
    return written + [path]
