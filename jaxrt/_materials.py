"""Materials: the fields of a material, their per-scene tables, the lookup at a hit, the local
shading terms there (ambient, Lambert, a Phong or Blinn highlight, with shadow rays) and the Fresnel weight of its
child rays. The integrator (:mod:`jaxrt._integrator`) calls these. A textured colour field
(:mod:`jaxrt._texture`) is looked up at the hits' texture coordinates in :func:`at_hits`.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import math

import jax
import jax.numpy as jnp
import numpy as np

from . import _shading, _texture
from . import lights as _lights
from ._math import V3, dot, scale, select, take, where
from ._texture import Texture
from ._optics import fresnel_exact, fresnel_schlick
from ._tricks import computed, derivative_in_memory

FIELDS = ("rho", "rho_s", "p", "rho_r", "rho_t", "eta")  # a material's fields, as the scene format names them
COLOR_FIELDS = ("rho", "rho_s", "rho_r", "rho_t")  # the fields that are colours (3 channels)
FRESNEL = ("none", "exact", "schlick")  # a material's Fresnel model
HIGHLIGHT = ("phong", "blinn")  # a material's highlight model


class Materials(NamedTuple):
    """Per-material parameters, indexed by material id: tables of ``M`` rows given row by row
    (tuples of scalars; colors as :class:`~jaxrt._math.V3` of such tuples), read with
    :func:`~jaxrt._math.take`, so that each material's parameter keeps its own tangent. At the
    hits (:func:`at_hits`), the same fields per ray (``None`` where the plan does not use one)."""

    rho: V3
    rho_s: V3
    p: tuple  # M scalars
    rho_r: V3
    rho_t: V3
    eta: tuple
    # the texels (H, W, 3) of each textured field, in the order of ``plan.textures``
    # (:class:`~jaxrt._texture.Texture`); their rows in the tables above are 0. ``None`` at the hits.
    textures: Optional[tuple] = ()


def table(names, params, dtype, textures: tuple[Texture, ...] = ()) -> Materials:
    """The materials ``names`` (a scene's, in id order) from the parameters ``params`` (paths
    ``name.field``), row by row: a material's parameter that is not differentiated keeps a
    symbolic-zero tangent, and the reverse pass sums cotangents only for the rows that are. No
    materials (no shapes): one inert row keeps the lookups valid. ``textures``: the scene's
    textured fields (:class:`~jaxrt._texture.Texture`), whose parameters are texel arrays."""
    if not names:
        z = jnp.zeros((1,), dtype)
        z3 = V3(z, z, z)
        return Materials(z3, z3, z + 1, z3, z3, z + 1)
    textured = {(t.material, t.field) for t in textures}
    zero = jnp.zeros((3,), dtype)
    get = lambda f: tuple(zero if (i, f) in textured else jnp.asarray(params[f"{m}.{f}"]) for i, m in enumerate(names))
    rgb = lambda f: V3(*(tuple(r[c] for r in get(f)) for c in range(3)))
    tex = tuple(jnp.asarray(params[f"{names[t.material]}.{t.field}"]) for t in textures)
    return Materials(rgb("rho"), rgb("rho_s"), get("p"), rgb("rho_r"), rgb("rho_t"), get("eta"), tex)


def at_hits(plan, mats: Materials, m, uv=None) -> Materials:
    """The material parameters of each ray's hit (material ids ``m``; the fields the plan uses,
    the others ``None``), read once per level into memory (``computed``): every shading term of
    every channel reads them, and the fusions that would each recompute the lookup stop at them.
    A textured field is its texture at the hits' texture coordinates ``uv`` (``Surface.uv``)
    where the hit's material is the textured one."""
    branch = plan.mirror or plan.refract

    def lookup(mats, m, uv):
        out = dict(
            rho=take(mats.rho, m) if plan.ambient or plan.diffuse else None,
            rho_s=take(mats.rho_s, m) if plan.phong else None,
            p=take(mats.p, m) if plan.phong else None,
            rho_r=take(mats.rho_r, m) if branch and plan.mirror else None,
            rho_t=take(mats.rho_t, m) if branch and plan.refract else None,
            eta=take(mats.eta, m) if branch else None,
        )
        for t, texels in zip(plan.textures, mats.textures):
            if out[t.field] is not None:
                value = _texture.lookup(texels, *uv) * V3(*t.scale)
                out[t.field] = where(m == t.material, value, out[t.field])
        return Materials(**out, textures=None)

    return computed(lookup, mats, m, uv)


def local(plan, scene, at: Materials, params, frame) -> V3:
    """Ambient, Lambert and Phong at a level's hits (``frame``: :class:`jaxrt._integrator.Frame`,
    which holds, per light, the direction to each of its points and their visibility times their
    geometric factor, so that ``L_i = parameter * g``); ``at``: :func:`at_hits`. A light with
    ``K`` points per ray (``(N, K)`` entries) sums its terms over them."""
    zero = jnp.zeros(frame.material.shape, frame.n.dtype)
    out = V3(zero, zero, zero)
    if plan.ambient:
        out = out + _shading.ambient(at.rho, V3.of(params["ambient"]))
    if not (plan.diffuse or plan.phong):
        return out
    fixed = _lights.directions(scene.lights)
    for path, l, c, g in zip(scene.lights.paths, frame.light_l, fixed, frame.light_g):
        l = c if l is None else l
        li = scale(V3.of(params[path]), g)
        points = jnp.ndim(g) > 1  # (N, K): K points per ray, each term summed over them
        each = _per_point if points else (lambda a: a)
        total = (lambda t: t.map(lambda a: jnp.sum(a, axis=1))) if points else (lambda t: t)
        if plan.diffuse:
            out = out + total(_shading.lambert(each(at.rho), li, each(frame.n), l))
        if plan.phong:
            at_points = Materials(*(None if f is None else each(f) for f in at[:-1]), textures=None)
            out = out + total(highlight(plan, each(frame.material), at_points, li, each(frame.n), l, each(frame.v)))
    return out


def bound(plan, scene, mats: Materials, params):
    """An upper bound, per channel (:class:`~jaxrt._math.V3` of scalars), on the radiance any
    ray of the scene can return at its next hit: the background, or the largest local term of
    any material (ambient, Lambert and highlight each at their lobe's maximum 1, every light at
    its largest ``L_i`` on a surface, ``lights.reach``); ``inf`` where it does not hold: a light
    kind without a bound, a negative parameter, or a ``rho_r`` or ``rho_t`` above 1 (then a
    child's weight could exceed its parent's). Not differentiated."""
    mats, params = jax.lax.stop_gradient((mats, params))
    reach = _lights.reach(scene.lights, jax.lax.stop_gradient(scene.geometry))
    chan = lambda v: jnp.stack([jnp.asarray(c) for c in (v.x, v.y, v.z)], axis=-1)  # (..., 3)
    rows = lambda f: chan(getattr(mats, f).map(lambda c: jnp.stack([jnp.asarray(a) for a in c])))
    table = {f: rows(f) for f in COLOR_FIELDS}  # (M, 3) each
    for t, texels in zip(plan.textures, mats.textures):  # a textured field's largest texel
        peak = jnp.max(jnp.asarray(texels).reshape(-1, 3), axis=0) * jnp.asarray(t.scale)
        table[t.field] = table[t.field].at[t.material].set(peak)
    vec = lambda a: jnp.broadcast_to(jnp.asarray(a), (3,))
    ambient, background = vec(params["ambient"]), vec(params["background"])
    powers = [vec(params[p]) for p in scene.lights.paths]
    inc = sum((pw * g for pw, g in zip(powers, reach or ())), jnp.zeros((3,), ambient.dtype))
    local = jnp.max(table["rho"] / math.pi * (ambient + inc) + table["rho_s"] * inc, axis=0)
    out = jnp.maximum(local, background) * 1.001  # a margin for the rounding of the terms
    values = [ambient, background, *powers, *table.values()]
    ok = (reach is not None) & jnp.all(jnp.stack([jnp.all(v >= 0) for v in values]))
    ok = ok & jnp.all(table["rho_r"] <= 1) & jnp.all(table["rho_t"] <= 1) & jnp.all(jnp.isfinite(out))
    out = jnp.where(ok, out, jnp.inf)
    return V3(out[0], out[1], out[2])


def _per_point(a):
    """A per-ray field (:class:`V3` or array of ``(N,)``) with an axis of points, ``(N, 1)``."""
    return a.map(lambda c: c[:, None]) if isinstance(a, V3) else a[:, None]


def branch_weights(plan, at: Materials, frame) -> tuple:
    """Per branch kind the plan has (mirror, then refracted), the factor of a ray's path weight
    that its child of that kind carries: ``rho_r`` (times Fresnel's ``F``) and ``rho_t`` (times
    ``1 - F``; 0 under total internal reflection, ``frame.tir``)."""
    cos1 = derivative_in_memory(dot(frame.n, frame.v))
    eta = at.eta
    fres = fresnel(plan, frame.material, cos1, select(frame.inside, eta, 1.0), select(frame.inside, 1.0, eta))
    if fres is not None:
        # the derivatives of the cosine and of Fresnel's F computed into memory
        # (``tangent_in_memory``): in reverse mode, with ``eta`` differentiated, each component of
        # the rays' origins and directions reran the whole Fresnel and refraction derivative chain
        fres = (derivative_in_memory(fres[0]), fres[1])
    out = []
    if plan.mirror:
        w_r = at.rho_r
        out.append(w_r if fres is None else where(fres[1], w_r * fres[0], w_r))
    if plan.refract:
        w_t = at.rho_t
        if fres is not None:
            w_t = where(fres[1], w_t * (1.0 - fres[0]), w_t)
        out.append(where(frame.tir, 0.0, w_t))
    return tuple(out)


def highlight(plan, m, at: Materials, li, n, l, v) -> V3:
    """The highlight term of each hit by its material's model (``plan.highlight``, per material
    id ``m``; an empty tuple means Phong for every material): :func:`~jaxrt._shading.phong` or
    :func:`~jaxrt._shading.blinn`, only the models some material uses compiled in."""
    models = plan.highlight or ("phong",)
    if "blinn" not in models:
        return _shading.phong(at.rho_s, at.p, li, n, l, v)
    blinn = _shading.blinn(at.rho_s, at.p, li, n, l, v)
    if "phong" not in models:
        return blinn
    mode = take(np.array([HIGHLIGHT.index(h) for h in models], np.int32), m)
    return where(mode == HIGHLIGHT.index("blinn"), blinn, _shading.phong(at.rho_s, at.p, li, n, l, v))


def fresnel(plan, m, cos1, eta1, eta2):
    """``(F, has_fresnel)`` per ray: the reflected fraction by each hit material's Fresnel model
    (``plan.fresnel``, per material id ``m``) at incidence cosine ``cos1`` from ``eta1`` into
    ``eta2``, and whether the material has one (the mirror ray is weighted ``F``, the refracted
    ``1 - F``); ``None`` where no material that branches has one."""
    if not plan.uses_fresnel:
        return None
    modes = np.array([FRESNEL.index(f) for f in plan.fresnel], np.int32)
    mode = take(modes, m)
    f = jnp.zeros_like(cos1)
    if "exact" in plan.fresnel:
        f = select(mode == FRESNEL.index("exact"), fresnel_exact(cos1, eta1, eta2), f)
    if "schlick" in plan.fresnel:
        f = select(mode == FRESNEL.index("schlick"), fresnel_schlick(cos1, eta1, eta2), f)
    return f, mode != 0
