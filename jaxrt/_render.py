"""``render``: scene + parameters -> image, one jit-compiled, differentiable function."""

from __future__ import annotations

import functools
import re
import weakref
from typing import Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._integrator import BRANCHING, Materials, Plan, Rays, trace
from ._camera import camera_rays
from ._scene import FRESNEL, SAMPLERS, Scene, default_sampler, sampler_problem

DEFAULT_CAPACITY = 2.0  # wavefront rays per level per camera ray: level 1 is always exact
_PATH = re.compile(r"^(?P<base>.+?)(\[(?P<channel>[0-2])\])?$")


def parameters(scene: Scene) -> dict[str, Array]:
    """Every differentiable quantity of the scene, by parameter path (``glass.eta``,
    ``plastic.rho``, ``lights[0].power``, ``ambient``, ``background``, ...)."""
    dtype = jnp.result_type(float)
    return {k: jnp.asarray(v, dtype) for k, v in scene.params.items()}


def split_path(scene: Scene, path: str) -> tuple[str, Optional[int]]:
    """``"floor.rho[1]"`` -> ``("floor.rho", 1)``; raises ``KeyError`` for an unknown path."""
    m = _PATH.match(path)
    base, channel = (m.group("base"), m.group("channel")) if m else (path, None)
    if base not in scene.params:
        raise KeyError(f"unknown parameter path {path!r}; known: {', '.join(sorted(scene.params))}")
    if channel is not None and np.ndim(scene.params[base]) == 0:
        raise KeyError(f"parameter {base!r} is a number, it has no channel [{channel}]")
    return base, None if channel is None else int(channel)


def merge(scene: Scene, overrides: Optional[Mapping[str, Array]], dtype) -> dict[str, Array]:
    """The scene's parameters with ``overrides`` (full paths or single channels) applied."""
    params = {k: jnp.asarray(v, dtype) for k, v in scene.params.items()}
    for path, value in (overrides or {}).items():
        base, channel = split_path(scene, path)
        value = jnp.asarray(value, dtype)
        if channel is None:
            params[base] = jnp.broadcast_to(value, np.shape(scene.params[base])).astype(dtype)
        else:
            params[base] = params[base].at[channel].set(value)
    return params


def make_plan(scene: Scene, varied=(), *, spp=None, max_depth=None, sampler=None, fresnel=None,
              branching=None, capacity=None) -> Plan:
    """Choose the program's structure from the scene and the names of the varied parameters."""
    s = scene.settings
    varied = {split_path(scene, p)[0] for p in varied}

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
    n0 = scene.camera.width * scene.camera.height * spp
    cap = int(np.ceil((DEFAULT_CAPACITY if capacity is None else capacity) * n0))
    return Plan(
        spp=spp, sampler=sampler, max_depth=depth, epsilon=float(s.epsilon), branching=branching,
        capacity=max(cap, 1),
        ambient=any_rho and live("ambient"), diffuse=lights and any_rho,
        phong=lights and any(live(f"{m}.rho_s") for m in names),
        mirror=any(can_reflect), refract=any(can_refract),
        fresnel=fres, can_reflect=can_reflect, can_refract=can_refract,
    )


def _materials(scene: Scene, params, dtype) -> Materials:
    names = scene.materials or ("",)
    if not scene.materials:  # no materials means no shapes; one inert row keeps the gathers valid
        z3, z = jnp.zeros((1, 3), dtype), jnp.zeros((1,), dtype)
        return Materials(z3, z3, z + 1, z3, z3, z + 1)
    get = lambda f: jnp.stack([params[f"{m}.{f}"] for m in names])
    return Materials(get("rho"), get("rho_s"), get("p"), get("rho_r"), get("rho_t"), get("eta"))


def _cast(tree, dtype):
    """Floating leaves to ``dtype``, others as they are, all as JAX arrays."""
    def cast(a):
        a = jnp.asarray(a)
        return a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a
    return jax.tree.map(cast, tree)


@functools.partial(jax.jit, static_argnames=("plan",))
def _render(scene: Scene, params, seed, plan: Plan):
    dtype = jnp.result_type(float)
    scene = _cast(scene, dtype)
    key = jax.random.key(seed)
    o, d = camera_rays(scene.camera, plan.sampler, plan.spp, jax.random.fold_in(key, 0), dtype)
    n = o.shape[0]
    rays = Rays(o, d, jnp.ones((n, 3), dtype), jnp.arange(n, dtype=jnp.int32), jnp.ones((n,), bool))
    radiance, dropped = trace(plan, scene, _materials(scene, params, dtype), params, rays, jax.random.fold_in(key, 1))
    cam = scene.camera
    image = radiance.reshape(cam.height, cam.width, plan.spp, 3).mean(axis=2)
    return image, dropped / n


_device_scenes: dict[int, tuple] = {}


def _on_device(scene: Scene, dtype) -> Scene:
    """The scene's arrays moved to the device once (meshes can be large), cached per dtype."""
    key = (id(scene), np.dtype(dtype).name)
    hit = _device_scenes.get(key)
    if hit is None or hit[0]() is not scene:
        with jax.ensure_compile_time_eval():  # concrete arrays even when render() is traced (jit, grad)
            dev = _cast(scene, dtype)
        ref = weakref.ref(scene, lambda _, key=key: _device_scenes.pop(key, None))
        _device_scenes[key] = hit = (ref, dev)
    return hit[1]


def render(scene: Scene, params: Optional[Mapping[str, Array]] = None, *, spp: Optional[int] = None,
           max_depth: Optional[int] = None, sampler: Optional[str] = None, seed: Optional[int] = None,
           fresnel: Optional[str] = None, branching: Optional[str] = None, capacity: Optional[float] = None,
           return_info: bool = False) -> Float[Array, "H W 3"]:
    """Render ``scene`` as a ``(height, width, 3)`` linear RGB image.

    ``params`` (possibly partial, paths as in :func:`parameters`, single channels as
    ``"floor.rho[0]"``) overrides the scene's values; every parameter named there keeps its
    term in the program even at value 0, so it can be differentiated. ``spp``, ``max_depth``,
    ``sampler`` and ``seed`` override the scene's render settings. ``fresnel`` swaps the
    Fresnel model (``"exact"`` or ``"schlick"``) of every material that has one, or turns
    Fresnel weighting off (``"none"``). ``branching`` is ``"wavefront"`` (default), ``"tree"``
    or ``"sample"`` and ``capacity`` is the wavefront's rays per level as a multiple of the
    camera rays (default 2, so the first bounce is always exact). With ``return_info`` the result is ``(image, info)`` where
    ``info["dropped_weight"]`` is the mean path weight per sample lost to the capacity.

    Differentiable in ``params`` with ``jax.grad``, ``jax.jvp``, ``jax.jacfwd`` and friends.
    """
    dtype = jnp.result_type(float)
    plan = make_plan(scene, tuple(params or ()), spp=spp, max_depth=max_depth, sampler=sampler, fresnel=fresnel,
                     branching=branching, capacity=capacity)
    merged = merge(scene, params, dtype)
    seed = scene.settings.seed if seed is None else seed
    image, dropped = _render(_on_device(scene, dtype), merged, jnp.asarray(seed, jnp.uint32), plan)
    return (image, {"dropped_weight": dropped}) if return_info else image
