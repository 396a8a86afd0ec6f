"""``render``: scene + parameters -> image, one jit-compiled, differentiable function."""

from __future__ import annotations

import dataclasses
import functools
import os
import weakref
from typing import Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _edge
from . import _materials
from . import lights as _lights
from ._integrator import BRANCHING, Plan, Rays, trace
from ._camera import camera_rays
from . import _tricks
from ._math import V3
from ._paths import parse_path
from ._scene import FRESNEL, SAMPLERS, Scene, Settings, default_sampler, sampler_problem
from .geometry import sealed as sealed_spheres
from .geometry._patch import resolve_and_prepare as resolve_accel

DEFAULT_CAPACITY = 2.0  # wavefront rays per level per camera ray: level 1 is always exact


def parameters(scene: Scene) -> dict[str, Array]:
    """Every differentiable quantity of the scene, by parameter path (``glass.eta``,
    ``plastic.rho``, ``lights[0].power``, ``ambient``, ``background``, ...)."""
    dtype = jnp.result_type(float)
    return {k: jnp.asarray(v, dtype) for k, v in scene.params.items()}


def merge(scene: Scene, overrides: Optional[Mapping[str, Array]], dtype) -> dict[str, Array]:
    """The scene's parameters with ``overrides`` (full paths or single channels) applied.

    The values not overridden stay host (NumPy) arrays, which the compiled program's call moves
    to the device on its fast path: a ``jnp.asarray`` per parameter costs more than a small
    render (measured: 1.7 ms a call for the 33 parameters of the mirror scene, against 0.9 ms
    for the whole 32x32 render)."""
    params: dict = {k: np.asarray(v, dtype) for k, v in scene.params.items()}
    for path, value in (overrides or {}).items():
        base, channel = parse_path(path, scene.params)
        value = jnp.asarray(value, dtype)
        if channel is None:
            params[base] = jnp.broadcast_to(value, np.shape(scene.params[base])).astype(dtype)
        else:
            params[base] = jnp.asarray(params[base]).at[channel].set(value)
    return params


def make_plan(scene: Scene, varied=(), *, spp=None, max_depth=None, sampler=None, fresnel=None,
              branching=None, capacity=None, accel=None, lazy=None, min_weight=None) -> Plan:
    """Choose the program's structure from the scene and the names of the varied parameters.

    ``lazy`` (``Plan.lazy``: chunks read their own rays, for programs that are not
    differentiated) defaults to "nothing is varied"; :func:`render` passes "no parameter value is
    traced", so a render with concrete parameter values is lazy too."""
    s = scene.settings
    varied = {parse_path(p, scene.params)[0] for p in varied}

    def live(path):
        return path in varied or bool(np.any(scene.params[path] != 0))

    spp = s.spp if spp is None else int(spp)
    if spp < 1:
        raise ValueError(f"spp must be >= 1, got {spp}")
    if sampler is None:
        sampler = s.sampler if sampler_problem(s.sampler, spp) is None else default_sampler(spp)
    elif sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
    problem = sampler_problem(sampler, spp)
    if problem:
        raise ValueError(problem)
    depth = s.max_depth if max_depth is None else int(max_depth)
    if depth < 0:
        raise ValueError(f"max_depth must be >= 0, got {depth}")
    branching = branching or "wavefront"
    if branching not in BRANCHING:
        raise ValueError(f"branching must be one of {BRANCHING}, got {branching!r}")
    if fresnel is not None and fresnel not in FRESNEL:
        raise ValueError(f"fresnel must be one of {FRESNEL}, got {fresnel!r}")
    names = scene.materials
    # the override swaps the Fresnel model of the materials that have one ("none" turns it off)
    fres = tuple(f if fresnel is None or f == "none" else fresnel for f in scene.fresnel)
    has_shapes = any(g is not None for g in (scene.geometry.spheres, scene.geometry.planes, scene.geometry.patches))
    lights = scene.lights.count > 0 and has_shapes
    any_rho = any(live(f"{m}.rho") for m in names)
    can_reflect = tuple(depth > 0 and live(f"{m}.rho_r") for m in names)
    can_refract = tuple(depth > 0 and live(f"{m}.rho_t") for m in names)
    traps = ()
    concrete = not any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves((scene.geometry, scene.epsilon)))
    if any(can_refract) and scene.geometry.spheres is not None and concrete:  # (traced geometry: no rule)
        # no local term: nothing a trapped ray's later hits could add (``Plan.traps``)
        dark = [can_refract[i] and not (live(f"{m}.rho") or live(f"{m}.rho_s")) for i, m in enumerate(names)]
        mats = np.asarray(scene.geometry.spheres.material)
        traps = tuple(bool(sealed and dark[k]) for sealed, k in zip(_sealed(scene), mats))
        traps = traps if any(traps) else ()
    mw = s.min_weight if min_weight is None else float(min_weight)
    if not (mw >= 0 and np.isfinite(mw)):
        raise ValueError(f"min_weight must be a number >= 0, got {min_weight!r}")
    if any(f"{m}.{f}" in varied for m in names for f in ("rho_r", "rho_t", "eta")):
        mw = 0.0  # a weight that is differentiated is never pruned (its derivative need not be small)
    cap = float(DEFAULT_CAPACITY if capacity is None else capacity)
    if not (cap > 0 and np.isfinite(cap)):
        raise ValueError(f"capacity must be a positive number, got {capacity!r}")
    forward = not varied if lazy is None else bool(lazy)  # nothing differentiated
    return Plan(
        spp=spp, sampler=sampler, max_depth=depth, branching=branching,
        capacity=cap,
        ambient=any_rho and live("ambient"), diffuse=lights and any_rho,
        phong=lights and any(live(f"{m}.rho_s") for m in names),
        mirror=any(can_reflect), refract=any(can_refract),
        fresnel=fres, can_reflect=can_reflect, can_refract=can_refract,
        accel=resolve_accel(scene.geometry.patches, accel or "auto"),
        lazy=forward,  # chunks read their own rays
        forward_only=forward,  # and the levels end with the last ray
        tricks=_tricks.active(),
        textures=scene.textures,
        highlight=scene.highlight,
        traps=traps,
        min_weight=mw if any(can_reflect) or any(can_refract) else 0.0,
        # (not where "sample" branching chooses between two kinds: the chosen child's weight,
        # divided by its probability, can exceed its parent's in a channel)
        rounds_away=forward and (any(can_reflect) or any(can_refract)) and _lights.bounded(scene.lights)
        and not (branching == "sample" and any(can_reflect) and any(can_refract)),
    )


def _cast(tree, dtype):
    """Floating leaves to ``dtype``, others as they are, all as JAX arrays."""
    def cast(a):
        a = jnp.asarray(a)
        return a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a
    return jax.tree.map(cast, tree)


def _rows(scene: Scene, params, seed, plan: Plan, row0, rows: int, record: bool = False):
    """Image rows ``row0 .. row0 + rows - 1`` (``row0`` may be traced) and the dropped weight;
    with ``record``, also the trace's level blocks (:func:`jaxrt._integrator.trace`)."""
    dtype = jnp.result_type(float)
    scene = _cast(scene, dtype)
    key = jax.random.key(seed)
    cam = scene.camera
    _, d = camera_rays(cam, plan.sampler, plan.spp, jax.random.fold_in(key, 0), dtype, row0, rows)
    o = V3.of(jnp.asarray(cam.eye, dtype)[None])  # one origin, shape (1,): broadcast where it is used
    n = d.shape[0]
    one = jnp.ones((n,), dtype)
    rays = Rays(o, d, V3(one, one, one), jnp.arange(n, dtype=jnp.int32), jnp.ones((n,), bool))
    offset = row0 * cam.width * plan.spp
    eps = jnp.asarray(scene.epsilon, dtype)
    radiance, dropped, *blocks = trace(plan, scene, _materials.table(scene.materials, params, dtype, plan.textures),
                                       params, rays, jax.random.fold_in(key, 1), eps, offset, record)
    image = film(radiance, rows, cam.width, plan.spp)
    return (image, dropped, blocks[0]) if record else (image, dropped)


def film(radiance: V3, rows: int, width: int, spp: int):
    """The pixels ``(rows, width, 3)``: the mean over each pixel's samples per channel (the samples'
    radiance never exists as an ``(N, 3)`` array)."""
    return radiance.map(lambda c: c.reshape(rows, width, spp).mean(axis=2)).stack()


_render_rows = jax.jit(_rows, static_argnames=("plan", "rows"))


def _sharded(scene: Scene, params, seed, plan: Plan, mesh, rows: int):
    """The image split by rows over the devices of ``mesh`` (one axis), padded to a multiple."""
    image, dropped = _sharded_program(plan, mesh, rows)(scene, params, seed)
    return image[: scene.camera.height], dropped / mesh.devices.size


@functools.lru_cache(maxsize=64)
def _sharded_program(plan: Plan, mesh, rows: int):
    """The jit-compiled ``shard_map`` of :func:`_rows` over ``mesh``, built once per plan, mesh and
    shard height (a new function object per call would be traced and compiled again each time)."""
    from jax.sharding import AxisType, Mesh
    from jax.sharding import PartitionSpec as P

    # an Auto-typed copy of the caller's mesh: no explicit-sharding types leak into the caller's
    # arrays (parameters and gradients stay ordinary replicated arrays)
    mesh = Mesh(mesh.devices, mesh.axis_names, axis_types=(AxisType.Auto,) * len(mesh.axis_names))
    axis = mesh.axis_names[0]

    def shard(scene, params, seed):
        row0 = jax.lax.axis_index(axis) * rows
        image, dropped = _rows(scene, params, seed, plan, row0, rows)
        return image, jax.lax.psum(dropped, axis)

    return jax.jit(jax.shard_map(shard, mesh=mesh, in_specs=(P(), P(), P()), out_specs=(P(axis), P()),
                                 check_vma=False))


_per_object: dict[tuple, tuple] = {}


def _cached(obj, tag, make):
    """``make()`` computed once per live ``obj`` and ``tag`` (dropped when ``obj`` is collected)."""
    key = (id(obj), tag)
    hit = _per_object.get(key)
    if hit is None or hit[0]() is not obj:
        ref = weakref.ref(obj, lambda _, key=key: _per_object.pop(key, None))
        _per_object[key] = hit = (ref, make())
    return hit[1]


def _on_device(scene: Scene, dtype) -> Scene:
    """The scene's arrays moved to the device once (meshes can be large), cached per dtype."""
    def make():
        # drop what the program does not read (file name, render settings: they are in the
        # plan), so scenes that differ only there share one compiled program
        light = dataclasses.replace(scene, file=None, settings=Settings())
        with jax.ensure_compile_time_eval():  # concrete arrays even when render() is traced (jit, grad)
            return _cast(light, dtype)
    return _cached(scene, ("device", np.dtype(dtype).name), make)


def _sealed(scene: Scene) -> tuple[bool, ...]:
    """``geometry.sealed`` of the scene's spheres, once per scene (it reads every patch)."""
    return _cached(scene, "sealed", lambda: sealed_spheres(scene.geometry, float(scene.epsilon)))


def render(scene: Scene, params: Optional[Mapping[str, Array]] = None, *, spp: Optional[int] = None,
           max_depth: Optional[int] = None, sampler: Optional[str] = None, seed: Optional[int] = None,
           fresnel: Optional[str] = None, branching: Optional[str] = None, capacity: Optional[float] = None,
           tile: Optional[int] = None, mesh=None, progress: Optional[bool] = None,
           accel: Optional[str] = None, return_info: bool = False, edge_grad=None,
           edge_step: Optional[float] = None, min_weight: Optional[float] = None) -> Float[Array, "H W 3"]:
    """Render ``scene`` as a ``(height, width, 3)`` linear RGB image.

    ``params`` (possibly partial, paths as in :func:`parameters`, single channels as
    ``"floor.rho[0]"``) overrides the scene's values; every parameter named there keeps its
    term in the program even at value 0, so it can be differentiated. ``spp``, ``max_depth``,
    ``sampler`` and ``seed`` override the scene's render settings. ``fresnel`` swaps the
    Fresnel model (``"exact"`` or ``"schlick"``) of every material that has one, or turns
    Fresnel weighting off (``"none"``). ``branching`` is ``"wavefront"`` (default), ``"tree"``
    or ``"sample"`` and ``capacity`` is the wavefront's rays per level as a multiple of the
    camera rays (default 2, so the first bounce is always exact). ``min_weight`` (default: the
    scene's ``render.min_weight``, 0) ends a path where its weight (the product of the ``w_r``,
    ``w_t`` along it) falls below it in every channel (adaptive depth); it is ignored, so nothing
    is pruned, where ``params`` names a weight parameter (a material's ``rho_r``, ``rho_t``,
    ``eta``). With ``return_info`` the result is ``(image, info)`` where
    ``info["dropped_weight"]`` is the mean path weight per sample lost to the capacity.

    Large images: ``tile`` renders ``tile`` rows at a time (memory bounded by one tile; a
    tqdm progress bar appears when it takes more than a few seconds, or as ``progress``
    says). Without ``tile``, a forward render (no traced parameter) of more than
    ``AUTO_TILE_SAMPLES`` camera samples is tiled to about that many per tile, which keeps a
    level in cache (except where a wavefront's capacity could bind: ``_auto_tile``). Several devices: ``mesh`` (a one-axis ``jax.sharding.Mesh``, e.g.
    ``jax.make_mesh((jax.device_count(),), ("rows",))``) splits the rows over its devices.
    The image is the same, to rounding, whichever way it is split: random numbers depend only
    on the seed and the pixel sample.

    ``accel`` chooses how triangles and quads are searched: ``"auto"`` (default: brute force
    for a few patches, else Embree on CPU when ``embreex`` is installed, else the BVH built at
    load), ``"bvh"``, ``"embree"`` or ``"brute"``. The image is the same on every route, to
    rounding.

    Differentiable in ``params`` with ``jax.grad``, ``jax.jvp``, ``jax.jacfwd`` and friends.
    ``edge_grad`` chooses the derivative of parameters that move edges (see :mod:`jaxrt._edge`):
    ``None``/``"ad"`` (default) differentiates the point samples (exact for the smooth part, blind
    to edges crossing pixels); ``"fd"`` differentiates every material's ``eta`` as the central
    difference of the antialiased image (common samples, step ``edge_step``, default from the
    pixel footprint), the other parameters by AD; or a collection of paths to difference.
    """
    dtype = jnp.result_type(float)
    # concrete parameter values cannot be differentiated through this call: the forward-only
    # program (lazy reads), the same one as without ``params``
    traced = any(isinstance(v, jax.core.Tracer) for v in jax.tree.leaves(dict(params or {})))
    plan = make_plan(scene, tuple(params or ()), spp=spp, max_depth=max_depth, sampler=sampler, fresnel=fresnel,
                     branching=branching, capacity=capacity, accel=accel, lazy=not traced, min_weight=min_weight)
    h = scene.camera.height
    check_size(scene.camera.width, h, plan, dtype, tile=tile, traced=traced, mesh=mesh)
    merged = merge(scene, params, dtype)
    seed = jnp.asarray(scene.settings.seed if seed is None else seed, jnp.uint32)
    dev = _on_device(scene, dtype)

    def core(merged):
        if mesh is not None and mesh.devices.size > 1:
            return _sharded(dev, merged, seed, plan, mesh, -(-h // mesh.devices.size))
        rows = _auto_tile(plan, scene.camera.width, h) if tile is None and not traced else tile
        if rows is not None and int(rows) < h:
            return _tiled(dev, merged, seed, plan, int(rows), progress)
        return _render_rows(dev, merged, seed, plan, 0, h)

    image, dropped = _edge.render_with(core, merged, scene, plan.spp, edge_grad, edge_step)
    return (image, {"dropped_weight": dropped}) if return_info else image


# camera samples per batch of a forward render (``_auto_tile``): measured on the bench scenes
# (256x256, spp 16, 2 cores), batches of 2^18 samples take 0.65x the time of the whole image
# on the diffuse scene and 0.84x on the mirror scene; 2^17 and 2^16 were no faster on the
# diffuse scene and slower on the mirror scene (``docs/bench/mitsuba.md``)
AUTO_TILE_SAMPLES = 1 << 18

# Camera samples one render can hold: sample indices (and the random streams keyed on them)
# are int32.
MAX_SAMPLES = 2**31 - 1
# Working memory per camera sample of one program, float32 (``compiled.memory_analysis()`` of
# the bundled scene at 64x48 to 128x96, spp 1 and 4, depth 4): 260-320 bytes forward, about
# 1100 bytes for the gradient of one parameter. The floor of what a render needs, doubled in
# float64; reverse mode keeps more per level at greater depths.
BYTES_PER_SAMPLE = {False: 256, True: 1024}


def available_memory() -> Optional[int]:
    """Bytes of memory a render may use: the device's limit where it reports one (GPU), else
    the host's available memory (``MemAvailable`` of ``/proc/meminfo``, or physical memory);
    None where neither is known."""
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # a backend without memory statistics
        stats = {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_size(width: int, height: int, plan: Plan, dtype, *, tile=None, traced=False, mesh=None):
    """Raise ``ValueError`` (one line: the limit, the figures and what to do) before anything is
    allocated for a render past what one program can index (:data:`MAX_SAMPLES` camera
    samples) or past the memory available (:func:`available_memory`): the image itself, plus
    the working memory of the samples one program holds at once (:data:`BYTES_PER_SAMPLE`; a
    forward render runs in tiles of about :data:`AUTO_TILE_SAMPLES`, a differentiated one holds
    the whole image, or ``tile`` rows)."""
    n = width * height * plan.spp
    if n > MAX_SAMPLES:
        raise ValueError(
            f"{width}x{height} pixels at {plan.spp} samples per pixel are {n:.4g} camera samples, more than the "
            f"{MAX_SAMPLES} one render can index; use fewer samples per pixel (render.spp, --spp) or a smaller "
            "image (camera.width, camera.height)")
    item = jnp.dtype(dtype).itemsize
    image = width * height * 3 * item
    if tile is not None:
        held = min(height, max(1, int(tile))) * width * plan.spp
    elif traced:
        held = n
    else:
        rows = _auto_tile(plan, width, height)
        held = n if rows is None else rows * width * plan.spp
    if mesh is not None and mesh.devices.size > 1:
        held = -(-held // mesh.devices.size)  # each device holds its own rows
    need = image + held * BYTES_PER_SAMPLE[bool(traced)] * item // 4
    avail = available_memory() if need > 1 << 28 else None  # a small render is not checked
    if avail is not None and need > avail:
        hint = "fewer samples per pixel or a smaller image" if traced else \
            "fewer samples per pixel, a smaller image or fewer rows per tile (tile, --tile)"
        if image > avail:
            hint = "a smaller image (camera.width, camera.height)"
        raise ValueError(
            f"a {width}x{height} render at {plan.spp} samples per pixel needs at least {need / 2**30:.3g} GiB "
            f"(the image {image / 2**30:.3g} GiB), more than the {avail / 2**30:.3g} GiB of memory available; "
            f"use {hint}")


def _auto_tile(plan: Plan, width: int, height: int) -> Optional[int]:
    """Rows per tile for a forward render with no ``tile`` given: about
    :data:`AUTO_TILE_SAMPLES` camera samples, whose levels stay in cache, where the image has
    more; ``None`` (the whole image at once) otherwise, or where the wavefront's capacity could
    bind (mirror and refraction both branching: a tile holds its own capacity, so a band of glass
    could drop weight that the whole image would not). The image is the same either way."""
    can_drop = plan.branching == "wavefront" and plan.mirror and plan.refract
    rows = max(1, AUTO_TILE_SAMPLES // max(1, width * plan.spp))
    if can_drop or rows >= height:
        return None
    return -(-height // -(-height // rows))  # tiles of equal rows, the last one barely padded


def _tiled(scene: Scene, params, seed, plan: Plan, tile: int, progress: Optional[bool]):
    """Render ``tile`` rows at a time with one compiled program; the last tile is padded."""
    import time

    from tqdm.auto import tqdm

    if tile < 1:
        raise ValueError(f"tile must be >= 1 rows, got {tile}")
    h = scene.camera.height
    starts = list(range(0, h, tile))
    bar, parts, dropped = None, [], 0.0
    concrete = not isinstance(params, jax.core.Tracer) and not any(
        isinstance(v, jax.core.Tracer) for v in jax.tree.leaves(params))
    t_prev = None
    for k, row0 in enumerate(starts):
        image, lost = _render_rows(scene, params, seed, plan, jnp.asarray(row0, jnp.int32), tile)
        parts.append(image)
        dropped = dropped + lost * tile
        if bar is not None:
            bar.update(1)
        elif concrete and progress is not False:
            jax.block_until_ready(image)
            now = time.perf_counter()
            # after the first tile (which compiles), estimate the rest from one tile's time
            if progress or (t_prev is not None and (now - t_prev) * (len(starts) - k - 1) > 3.0):
                bar = tqdm(total=len(starts), initial=k + 1, desc="render tiles", unit="tile", leave=False)
            t_prev = now
    if bar is not None:
        bar.close()
    image = jnp.concatenate(parts)[:h]
    return image, dropped / (len(starts) * tile)


def _batch_structure(scene: Scene):
    """What must match for scenes to render as one batch: the pytree structure and the leaves'
    shapes, less the file name and the derived ``epsilon`` (a leaf of the scene: it differs
    with the eye, and batches as a value)."""
    light = dataclasses.replace(scene, file=None, settings=dataclasses.replace(scene.settings, epsilon=0.0))
    return jax.tree.structure(light), [np.shape(x) for x in jax.tree.leaves(light)]


def batch_mismatch(scenes) -> Optional[int]:
    """The index of the first scene that cannot share ``scenes[0]``'s batch in
    :func:`render_batch`, or ``None`` when all can."""
    first = _batch_structure(scenes[0])
    return next((k for k, sc in enumerate(scenes[1:], 1) if _batch_structure(sc) != first), None)


def _batch_traps(plan: Plan, scenes) -> Plan:
    """``plan`` (made from the first scene) ending trapped rays only in the spheres sealed in
    every scene of a batch (``Plan.traps``: the scenes' geometry differs, their plan is one)."""
    if not plan.traps:
        return plan
    each = [_sealed(sc) for sc in scenes]
    traps = tuple(t and all(e[i] for e in each) for i, t in enumerate(plan.traps))
    return dataclasses.replace(plan, traps=traps if any(traps) else ())


def render_batch(scenes, params=None, *, mesh=None, spp: Optional[int] = None, max_depth: Optional[int] = None,
                 sampler: Optional[str] = None, seed: Optional[int] = None, fresnel: Optional[str] = None,
                 branching: Optional[str] = None, capacity: Optional[float] = None) -> Float[Array, "B H W 3"]:
    """Render many scenes of the same structure in one vmapped call: ``(B, height, width, 3)``.

    ``scenes`` is a list of scenes that differ only in values (cameras, light positions,
    geometry coordinates, materials; the same shapes, lights and materials), or one scene
    rendered ``B`` times with batched ``params`` (each value with a leading axis of size B).
    ``params`` is a dict of overrides (batched along axis 0 when given per scene) or a list
    of dicts, one per scene. ``mesh`` (a one-axis ``jax.sharding.Mesh``) splits the batch
    over its devices. Render settings are shared and come from the first scene; each scene keeps
    its own ``epsilon`` (the default one follows the eye: views from other eyes still batch).
    """

    dtype = jnp.result_type(float)
    if isinstance(scenes, Scene):  # one scene, params batched along axis 0
        if not isinstance(params, Mapping) or not params:
            raise ValueError("render_batch with one scene needs a dict of batched params (leading batch axis)")
        sizes = {int(np.shape(v)[0]) if np.ndim(v) else -1 for v in params.values()}
        if len(sizes) != 1 or -1 in sizes:
            raise ValueError(f"batched params must all have the same leading batch axis, got sizes {sorted(sizes)}")
        b = sizes.pop()
        scenes, per_scene = [scenes] * b, [{k: v[i] for k, v in params.items()} for i in range(b)]
    else:
        scenes = list(scenes)
        if isinstance(params, Mapping) or params is None:
            per_scene = [params] * len(scenes)  # the same overrides for every scene
        else:
            per_scene = list(params)
            if len(per_scene) != len(scenes):
                raise ValueError(f"got {len(per_scene)} parameter dicts for {len(scenes)} scenes")
    if not scenes:
        raise ValueError("render_batch needs at least one scene")
    b = len(scenes)
    first = scenes[0]
    k = batch_mismatch(scenes)
    if k is not None:
        raise ValueError(f"scene {k} differs in structure from scene 0 (shapes, lights, materials, "
                         "image size and render settings must match)")
    names = set().union(*(p or {} for p in per_scene))
    for sc in scenes:
        names |= {k for k, v in sc.params.items() if np.any(v != 0)}
    plan = make_plan(first, tuple(sorted(names)), spp=spp, max_depth=max_depth, sampler=sampler, fresnel=fresnel,
                     branching=branching, capacity=capacity)
    # whole levels: under vmap the chunks' lax.cond is a select that computes every chunk anyway
    plan = dataclasses.replace(plan, chunk=-1)
    plan = _batch_traps(plan, scenes)
    stacked_scene = jax.tree.map(lambda *xs: jnp.stack(xs), *(_on_device(sc, dtype) for sc in scenes))
    stacked_params = jax.tree.map(lambda *xs: jnp.stack(xs), *(merge(sc, p, dtype) for sc, p in zip(scenes, per_scene)))
    seed = jnp.asarray(first.settings.seed if seed is None else seed, jnp.uint32)
    h = first.camera.height
    if mesh is not None and mesh.devices.size > 1:
        ndev = mesh.devices.size
        pad = (-b) % ndev
        if pad:
            rep = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)])
            stacked_scene, stacked_params = jax.tree.map(rep, (stacked_scene, stacked_params))
        return _batch_program(plan, h, mesh)(stacked_scene, stacked_params, seed)[:b]
    return _batch_program(plan, h, None)(stacked_scene, stacked_params, seed)


@functools.lru_cache(maxsize=64)
def _batch_program(plan: Plan, rows: int, mesh):
    """The jit-compiled vmap of :func:`_rows` over stacked scenes and parameters (views split over
    the devices of ``mesh`` when given), built once per plan, height and mesh."""
    from jax.sharding import AxisType, Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    fn = jax.vmap(lambda sc, p, seed: _rows(sc, p, seed, plan, 0, rows)[0], in_axes=(0, 0, None))
    if mesh is None:
        return jax.jit(fn)
    mesh = Mesh(mesh.devices, mesh.axis_names, axis_types=(AxisType.Auto,) * len(mesh.axis_names))
    sh = NamedSharding(mesh, P(mesh.axis_names[0]))

    def fn_sharded(sc, p, seed):  # views split over the devices; XLA partitions the vmapped batch
        sc, p = jax.lax.with_sharding_constraint((sc, p), sh)
        return jax.lax.with_sharding_constraint(fn(sc, p, seed), sh)

    return jax.jit(fn_sharded)
