"""Trace once, shade many: a render as its two passes.

:func:`trace` runs the geometry of a render once (every level's nearest hits, shading frames,
texture coordinates and shadow rays, and which ray came from which) and keeps it as a
:class:`Record`; :func:`shade` computes the image from a record for any values of the
parameters that move no ray: colours (``rho``, ``rho_s``, ``rho_r``, ``rho_t``, textures
included), ``p``, the ``eta`` of materials that do not refract (their Fresnel weights), light
powers, ``ambient`` and ``background``. Only a refracting material's ``eta`` bends rays; a
record keeps the values it was traced with, and a new ``eta`` needs a new trace (or
:func:`jaxrt.render`).

``shade(scene, trace(scene, params), params)`` equals ``render(scene, params)`` (to rounding),
and so do their derivatives in the parameters it takes: both run the same shading code
(:func:`jaxrt._integrator._shade_level`) on the same frames, and :func:`render` keeps the fused
one-pass program for what it does alone. The shading program holds no intersection and no host
callback, so it compiles small and is kept by JAX's persistent cache and ``jax.export`` on every
route, Embree's included.

A record holds every branch whose weight a varied parameter can change, even where that weight
is 0 when traced (``varied``: a fitted ``rho_r`` of 0 can still grow its mirror rays). Its size
is stated per camera sample (:attr:`Record.bytes_per_sample`) and checked against the memory
available before anything is allocated.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Mapping, Optional, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _integrator, _materials
from ._paths import parse_path
from ._render import _auto_tile, _on_device, _rows, available_memory, check_size, film, make_plan, merge
from ._scene import Scene


class Record(eqx.Module):
    """The geometry of a render, traced once (:func:`trace`): what :func:`shade` needs.

    ``blocks``: the levels (:class:`jaxrt._integrator.LevelRecord`, stacked by level, behind a
    leading axis of tiles of ``rows`` image rows: a large image is traced a tile at a time);
    ``image``: the render at the traced values; ``dropped``: the path weight the wavefront's
    capacity dropped (at the traced values); ``fixed``: the values of the parameters that move
    rays (refracting ``eta``), as traced. ``varied``: the parameter paths the trace kept terms for
    at any value (besides those non-zero in the scene)."""

    blocks: tuple
    image: Float[Array, "H W 3"]
    dropped: Array
    fixed: dict
    plan: _integrator.Plan = eqx.field(static=True)
    varied: frozenset = eqx.field(static=True)
    rows: int = eqx.field(static=True)  # rows per tile of ``blocks`` (the image's height: one tile)

    @property
    def nbytes(self) -> int:
        """Bytes of the levels' arrays."""
        return sum(int(np.prod(np.shape(a))) * jnp.dtype(a.dtype).itemsize for a in jax.tree.leaves(self.blocks))

    @property
    def bytes_per_sample(self) -> float:
        """Bytes of the levels per camera sample (a pixel's sample)."""
        h, w, _ = self.image.shape
        return self.nbytes / (h * w * self.plan.spp)  # the padding of a last tile included


def ray_paths(scene: Scene, plan: _integrator.Plan) -> tuple[str, ...]:
    """The parameters that move rays under ``plan``: the ``eta`` of every material that refracts."""
    if not plan.refract:
        return ()
    return tuple(f"{m}.eta" for m, bends in zip(scene.materials, plan.can_refract) if bends)


def ray_parameters(scene: Scene, varied: Sequence[str] = (), max_depth: Optional[int] = None) -> tuple[str, ...]:
    """The parameters that move rays when ``varied`` are varied: the ``eta`` of every material that
    refracts (``rho_t`` non-zero or varied, with ``max_depth`` above 0). A fit of parameters none of
    which is one traces its rays once (:func:`trace`) and only shades them after."""
    return ray_paths(scene, make_plan(scene, varied, max_depth=max_depth))


def search_route(scene: Scene, accel: str = "auto", cacheable: bool = False) -> str:
    """The route the patches of ``scene`` are searched by for ``accel`` (see :func:`jaxrt.render`):
    ``"brute"``, ``"bvh"`` or ``"embree"``. ``cacheable``: a program that is run again in other
    processes (a fit's, kept by JAX's persistent cache and ``jax.export``) never takes Embree's
    host callback under ``"auto"``: brute force for a few patches, else the BVH."""
    from .geometry._patch import resolve

    return resolve(scene.geometry.patches, accel, cacheable=cacheable)


def trace(scene: Scene, params: Optional[Mapping[str, Array]] = None, *, varied: Sequence[str] = (),
          spp: Optional[int] = None, max_depth: Optional[int] = None, sampler: Optional[str] = None,
          seed: Optional[int] = None, fresnel: Optional[str] = None, branching: Optional[str] = None,
          capacity: Optional[float] = None, accel: Optional[str] = None, tile: Optional[int] = None) -> Record:
    """Trace ``scene`` once (with ``params`` overriding its values, as in :func:`jaxrt.render`) and
    keep what shading needs: a :class:`Record` for :func:`shade`.

    ``varied``: parameter paths :func:`shade` may be given besides those non-zero in the scene
    (every path in ``params`` is one too); their terms are traced at any value, 0 included. The
    render options are :func:`jaxrt.render`'s; ``tile`` rows are traced at a time (default: the
    forward render's tiles, one for an image of up to ``AUTO_TILE_SAMPLES`` camera samples). Not
    differentiable (nothing of it carries a
    derivative); raises ``ValueError`` before allocating where the record would not fit in the
    memory available."""
    dtype = jnp.result_type(float)
    names = tuple(params or ()) + tuple(varied)
    bases = frozenset(parse_path(p, scene.params)[0] for p in names)
    # the chunks read their own rays and place their children as a forward render's do; every
    # planned branch stays a ray, whatever its weight (``_carries``)
    plan = make_plan(scene, names, spp=spp, max_depth=max_depth, sampler=sampler, fresnel=fresnel,
                     branching=branching, capacity=capacity, accel=accel, lazy=True)
    # and nothing is pruned by weight: a record is shaded at other weights (``Plan.min_weight``)
    plan = dataclasses.replace(plan, forward_only=False, min_weight=0.0, rounds_away=False)
    h, w = scene.camera.height, scene.camera.width
    rows = h if tile is None else max(1, min(h, int(tile)))
    if tile is None:  # a large image is traced in tiles, as a forward render is (its levels stay in cache)
        rows = _auto_tile(plan, w, h) or h
    tiles = -(-h // rows)
    check_size(w, h, plan, dtype, tile=rows, traced=True)
    merged = jax.lax.stop_gradient(merge(scene, params, dtype))
    seed = jnp.asarray(scene.settings.seed if seed is None else seed, jnp.uint32)
    dev = _on_device(scene, dtype)
    one = jax.eval_shape(functools.partial(_trace_rows, plan=plan, rows=rows), dev, merged, seed, 0)[2]
    need = tiles * sum(int(np.prod(a.shape)) * a.dtype.itemsize for a in jax.tree.leaves(one))
    avail = available_memory() if need > 1 << 28 else None
    if avail is not None and need > avail:
        raise ValueError(
            f"a record of this {w}x{h} render at {plan.spp} samples per pixel and max_depth {plan.max_depth} needs "
            f"{need / 2**30:.3g} GiB ({need / (w * h * plan.spp):.0f} bytes per camera sample), more than the "
            f"{avail / 2**30:.3g} GiB available; use fewer samples per pixel, a smaller image or a lower max_depth")
    parts = [_trace_rows(dev, merged, seed, jnp.asarray(t * rows, jnp.int32), plan=plan, rows=rows)
             for t in range(tiles)]
    image = jnp.concatenate([p[0] for p in parts])[:h]
    dropped = sum(p[1] for p in parts) / tiles
    blocks = jax.tree.map(lambda *a: jnp.stack(a), *(tuple(p[2]) for p in parts))  # a leading axis of tiles
    fixed = {p: merged[p] for p in ray_paths(scene, plan)}
    return Record(blocks, image, dropped, fixed, plan, bases, rows)


@functools.partial(jax.jit, static_argnames=("plan", "rows"))
def _trace_rows(scene, params, seed, row0, plan, rows):
    return _rows(scene, params, seed, plan, row0, rows, record=True)


def shade(scene: Scene, record: Record, params: Optional[Mapping[str, Array]] = None) -> Float[Array, "H W 3"]:
    """The image of ``scene`` from its ``record`` (:func:`trace`) with ``params`` overriding the
    scene's values (paths as in :func:`jaxrt.parameters`, single channels too), differentiable in
    them with every JAX transformation.

    ``params`` may name any parameter that moves no ray; one that does (a refracting material's
    ``eta``) raises ``ValueError``, and so does one whose term the record lacks (0 in the scene
    and not ``varied`` when traced). ``shade(scene, trace(scene, p), p) == render(scene, p)``
    to rounding, for the same render options."""
    plan = record.plan
    moving = set(ray_paths(scene, plan))
    for path in params or ():
        base = parse_path(path, scene.params)[0]
        if base in moving:
            raise ValueError(f"{path} bends rays, and a record keeps the rays it was traced with: trace again "
                             "(jaxrt.trace) with the new value, or render (jaxrt.render)")
        if base not in record.varied and not np.any(scene.params[base] != 0):
            raise ValueError(f"{path}: its term was not traced (0 in the scene and not varied); trace with "
                             f"varied=[{base!r}] to shade it")
    dtype = jnp.result_type(float)
    merged = merge(scene, {**record.fixed, **dict(params or {})}, dtype)
    return _shade_rows(_on_device(scene, dtype), merged, record.blocks, plan=plan, rows=record.rows)


@functools.partial(jax.jit, static_argnames=("plan", "rows"))
def _shade_rows(scene, params, blocks, plan, rows):
    """The image from the record's ``blocks`` (a leading axis of tiles of ``rows`` rows: one
    program for all of them)."""
    cam = scene.camera
    mats = _materials.table(scene.materials, params, jnp.result_type(float), plan.textures)

    def one(b):
        radiance = _integrator.shade(plan, scene, mats, params, b, rows * cam.width * plan.spp)
        return film(radiance, rows, cam.width, plan.spp)

    tiles = jax.tree.leaves(blocks)[0].shape[0]
    if tiles == 1:
        return one(jax.tree.map(lambda a: a[0], blocks))
    return jax.lax.map(one, blocks).reshape((-1, cam.width, 3))[: cam.height]
