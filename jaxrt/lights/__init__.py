"""Lights as kinds: point, directional and area lights, each in its own file behind one
interface (:class:`~jaxrt.lights._kind.LightKind`), and the loops over a scene's lights.

A light is a set of points seen from the hits ``x`` (a point light: one; a directional light:
one at infinity; an area light: ``N`` per face), each with its direction ``l``, a geometric
factor ``g`` with ``L_i = parameter * g`` (power, irradiance or radiance) and a shadow-ray
segment. The render is split as :mod:`jaxrt._integrator` splits it: the trace pass asks each
light for its points and casts all their shadow rays as one batch (:func:`shadowed`), recording
``l`` and visibility times ``g``; the shading pass multiplies the parameters in
(:func:`jaxrt._materials.local`) and adds the radiance of the emitters that rays see
(:func:`seen`, :func:`emitted`). Only the kinds a scene has are traced.
"""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from .._math import V3, select, where
from . import _area, _directional, _point
from ._area import AreaLight, area_light
from ._directional import DirectionalLight
from ._kind import Faces, LightKind, Points, Sampling
from ._point import PointLight

REGISTRY = {k.name: k for k in (_point.KIND, _directional.KIND, _area.KIND)}  # by the scene format's type


class Lights(eqx.Module):
    """The scene's lights in scene order: per light its kind's arrays (``arrays``), its kind's
    name (``kinds``) and the parameter path of its power, irradiance or radiance (``paths``)."""

    arrays: tuple
    kinds: tuple[str, ...] = eqx.field(static=True)
    paths: tuple[str, ...] = eqx.field(static=True)

    @property
    def count(self) -> int:
        return len(self.kinds)


def parse(r, lights: Any, params: dict, shapes: list) -> Lights:
    """The scene's ``lights`` list through each light's kind; writes each parameter into
    ``params`` (``lights[i].FIELD``). ``shapes``: per shape, its :class:`Faces`."""
    if not isinstance(lights, list):
        raise r.fail("lights", "expected a list of lights")
    arrays, kinds, paths = [], [], []
    for k, light in enumerate(lights):
        field = f"lights[{k}]"
        if not isinstance(light, dict):
            raise r.fail(field, "expected an object")
        if "type" not in light:
            raise r.fail(f"{field}.type", "missing required field")
        kind = REGISTRY[r.string(light["type"], f"{field}.type", tuple(REGISTRY))]
        arrays.append(kind.parse(r, light, field, shapes))
        path = f"{field}.{kind.field}"
        params[path] = r.color(light[kind.field], path)
        kinds.append(kind.name), paths.append(path)
    return Lights(tuple(arrays), tuple(kinds), tuple(paths))


def _each(lights: Lights):
    for k, (name, arrays) in enumerate(zip(lights.kinds, lights.arrays)):
        yield k, REGISTRY[name], arrays


def shadowed(lights: Lights, x: V3, sampling: Sampling, blocked) -> tuple[tuple, tuple]:
    """``(ls, gs)``: per light, the direction toward each of its points (``None`` where it is a
    constant: :func:`directions`) and visibility times the geometric factor, ``(N,)`` or
    ``(N, K)`` for ``K`` points per ray. The shadow rays of every point of every light are one
    batch: ``blocked(o, d, tmin, tmax)`` (``jaxrt.geometry.occluded`` on the plan's route) is
    called once, over the segments ``(eps, r - eps)``."""
    per, os, ds, ts = [], [], [], []
    for k, kind, arrays in _each(lights):
        pts = kind.points(arrays, x, sampling._replace(key=jax.random.fold_in(sampling.key, k)))
        ndim = max(1, jnp.ndim(pts.g), jnp.ndim(pts.tmax), len(pts.l.shape))  # (N,) or (N, K)
        xs = x.map(lambda c: c.reshape(c.shape + (1,) * (ndim - 1)))
        shape = jnp.broadcast_shapes(xs.shape, jnp.shape(pts.g), jnp.shape(pts.tmax), pts.l.shape)
        flat = lambda a, shape=shape: jnp.broadcast_to(a, shape).reshape(-1)
        os.append(xs.map(flat)), ds.append(pts.l.map(flat)), ts.append(flat(pts.tmax))
        per.append((kind, arrays, pts, shape))
    if not per:
        return (), ()
    cat = lambda vs: V3(*(jnp.concatenate([getattr(v, c) for v in vs]) for c in "xyz"))
    hit = blocked(cat(os), cat(ds), sampling.eps, jnp.concatenate(ts) - sampling.eps)
    ls, gs, start = [], [], 0
    for kind, arrays, pts, shape in per:
        size = math.prod(shape)
        mine = hit[start:start + size].reshape(shape)
        start += size
        ls.append(None if kind.direction(arrays) is not None else pts.l)
        gs.append(select(mine, 0.0, pts.g))
    return tuple(ls), tuple(gs)


def directions(lights: Lights) -> list:
    """The constant direction toward each light that has one (directional lights), ``None`` for
    the others, in scene order."""
    return [kind.direction(arrays) for _, kind, arrays in _each(lights)]


def emitters(lights: Lights) -> tuple[int, ...]:
    """The lights that rays can see (area lights), by their position in ``lights``."""
    return tuple(k for k, kind, _ in _each(lights) if kind.seen is not None)


def seen(lights: Lights, hit, front) -> tuple | None:
    """Per emitter (:func:`emitters`), the rays whose hit is on its emitting side (``front``: the
    ray arrives from the side of the hit's geometric normal); ``None`` without emitters."""
    out = tuple(kind.seen(arrays, hit, front) for _, kind, arrays in _each(lights) if kind.seen is not None)
    return out or None


def emitted(lights: Lights, params, flags) -> V3:
    """The radiance the rays see directly: the sum of each emitter's parameter where its flag
    (:func:`seen`) holds."""
    out = 0.0
    for k, flag in zip(emitters(lights), flags):
        out = where(flag, V3.of(params[lights.paths[k]]), 0.0) + out
    return out


def reach(lights: Lights, geom) -> tuple | None:
    """Per light, an upper bound on its geometric factor at any surface point of ``geom``
    (:attr:`LightKind.reach`), or None where some light's kind has none."""
    if not bounded(lights):
        return None
    return tuple(kind.reach(arrays, geom) for _, kind, arrays in _each(lights))


def bounded(lights: Lights) -> bool:
    """Whether every light's kind bounds its geometric factor (:func:`reach`)."""
    return all(kind.reach is not None for _, kind, _ in _each(lights))


def with_samples(lights: Lights, samples: int) -> Lights:
    """``lights`` with ``samples`` points per face on every light that has points per face
    (area lights); the others as they are."""
    arrays = tuple(kind.resample(arrays, samples) if kind.resample is not None else arrays
                   for _, kind, arrays in _each(lights))
    return Lights(arrays, lights.kinds, lights.paths)


__all__ = ["Lights", "LightKind", "Points", "Sampling", "Faces", "REGISTRY", "PointLight", "DirectionalLight",
           "AreaLight", "area_light", "parse", "with_samples", "reach", "bounded", "shadowed", "directions", "emitters", "seen", "emitted"]
