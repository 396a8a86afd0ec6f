"""Derivatives that see edges move: differentiate the antialiased pixel, not the point sample.

Changing ``eta`` slides everything seen through glass: tile borders, silhouettes, shadow edges
and the total-internal-reflection boundary cross pixels. Automatic differentiation of point
samples sees only the smooth part (how each sample's radiance changes while it keeps hitting
the same thing) and misses every crossing, so it underestimates the derivative of the pixel
value, the mean over the pixel's area, often by a factor of 5 to 20 (the edge term).

Here the derivative of the rendered image in the chosen parameters (by default every
material's ``eta``) is the central difference of the *antialiased* image with common sample
positions (same sampler, same seed, same compiled program)::

    dI/deta ~ (render(eta + h) - render(eta - h)) / (2 h)

with ``h`` chosen from the pixel footprint: large enough that the edges cross many samples of
each pixel (so the difference measures the antialiased pixel, not the jumps of single
samples), small enough for the curvature (:func:`auto_step`). The other parameters keep their
exact forward-mode AD tangent. Both sit behind one :func:`jax.custom_jvp` whose tangent is
linear in the input tangents, so reverse mode works by transposition: ``jax.grad``,
``jax.vjp``, ``jax.jvp``, ``jax.jacfwd`` and ``jax.linearize`` all work and agree.

Cost: two extra renders per scalar differenced parameter whose tangent is not a symbolic zero
(parameters not being differentiated cost nothing), instead of the AD tangent of that
parameter; where only differenced parameters are differentiated no AD program runs at all.
"""

from __future__ import annotations

import math
from typing import Callable, Iterable, Mapping, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

EDGE_GRAD = ("ad", "fd")

EdgeGrad = Union[None, str, Iterable[str]]


def edge_paths(scene, edge_grad: EdgeGrad) -> tuple[str, ...]:
    """The parameter paths whose derivative is the difference of antialiased images.

    ``None`` or ``"ad"``: none (plain AD: derivatives of the point samples). ``"fd"``: every
    material's ``eta`` (the only parameters that move what is seen: through refraction). A
    collection of ``eta`` paths (``{"glass.eta"}``): those; an empty one means plain AD.
    """
    if edge_grad is None or (isinstance(edge_grad, str) and edge_grad == "ad"):
        return ()
    if isinstance(edge_grad, str):
        if edge_grad == "fd":
            return tuple(f"{m}.eta" for m in scene.materials)
        raise ValueError(f"edge_grad must be one of {EDGE_GRAD} or a collection of eta paths, got {edge_grad!r}")
    paths = tuple(dict.fromkeys(edge_grad))
    for p in paths:
        if not isinstance(p, str) or p not in scene.params:
            raise ValueError(f"edge_grad: unknown parameter path {p!r}; known: {', '.join(sorted(scene.params))}")
        if not p.endswith(".eta"):
            raise ValueError(f"edge_grad: {p!r} moves no edge (only a material's eta does); "
                             "its plain AD derivative is already the pixel's")
    return paths


def steps(scene, spp: int, paths: tuple[str, ...], edge_step) -> dict[str, float]:
    """The difference step of each path: ``edge_step`` (a number, or a mapping by path, missing
    paths taking the default) or :func:`auto_step`."""
    out = {}
    for p in paths:
        h = edge_step.get(p) if isinstance(edge_step, Mapping) else edge_step
        h = auto_step(scene, spp, p) if h is None else float(h)
        if not (h > 0 and math.isfinite(h)):
            raise ValueError(f"edge_step must be a positive number, got {h!r} for {p!r}")
        out[p] = h
    if isinstance(edge_step, Mapping):
        extra = set(edge_step) - set(paths)
        if extra:
            raise ValueError(f"edge_step names paths that are not differenced: {', '.join(sorted(extra))}")
    return out


def render_with(core: Callable, params: Mapping[str, jax.Array], scene, spp: int, edge_grad: EdgeGrad, edge_step):
    """``core(params) -> (image, dropped)`` with the derivatives that ``edge_grad`` asks for."""
    paths = edge_paths(scene, edge_grad)
    if edge_step is not None and not paths:
        raise ValueError("edge_step needs edge_grad='fd' (or a collection of eta paths)")
    if not paths:
        return core(params)
    return differentiate_pixels(core, params, steps(scene, spp, paths, edge_step))


def footprint(scene, material: str) -> float:
    """How many pixels what is seen through ``material`` spans: the largest projected radius of
    its shapes (a sphere's angular radius, the bounding sphere of its triangles and quads; an
    infinite plane, or a camera inside the shape, counts as the whole image).

    Through a refracting shape of radius ``R`` pixels the picture behind it moves by about ``R``
    pixels per unit of ``eta`` (its magnification changes by order 1), so ``1 / R`` is the change
    of ``eta`` that moves the edges seen through it by about one pixel: its pixel footprint.
    """
    cam = scene.camera
    whole = float(max(cam.width, cam.height))
    try:
        eye = np.asarray(cam.eye, np.float64)
        focal = 0.5 * cam.height / math.tan(math.radians(float(cam.fov)) / 2)  # pixels per unit tangent
        m = scene.materials.index(material)
        g = scene.geometry
        spheres = []
        if g.spheres is not None:
            sel = np.asarray(g.spheres.material) == m
            spheres += list(zip(np.asarray(g.spheres.center, np.float64)[sel], np.asarray(g.spheres.radius, np.float64)[sel]))
        if g.patches is not None:
            sel = np.asarray(g.patches.material) == m
            if sel.any():
                v0, e1, e2 = (np.asarray(a, np.float64)[sel] for a in (g.patches.v0, g.patches.e1, g.patches.e2))
                pts = np.concatenate([v0, v0 + e1, v0 + e2, v0 + e1 + e2])  # quads' fourth corner (a bound for triangles)
                lo, hi = pts.min(0), pts.max(0)
                spheres.append(((lo + hi) / 2, np.linalg.norm(hi - lo) / 2))
        if g.planes is not None and bool(np.any(np.asarray(g.planes.material) == m)):
            return whole
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError, ValueError):
        return whole  # traced geometry: assume the shape fills the image (the smallest step)
    best = 0.0
    for center, radius in spheres:
        dist = float(np.linalg.norm(center - eye))
        if dist <= radius * (1 + 1e-9):
            return whole
        best = max(best, focal * radius / math.sqrt(dist * dist - radius * radius))
    return float(min(max(best, 1.0), whole))


# The step in units of the pixel footprint 1 / R (benchmarks/bench_edge.py measures it): the edges
# move by STEP_SAMPLES sample spacings (1 / sqrt(spp) pixels) over +-h, but never more than
# MAX_PIXELS pixels, where the curvature of the loss (pixels changing as edges enter and leave
# them) starts to bias the difference.
STEP_SAMPLES = 2.0
MAX_PIXELS = 0.35


def auto_step(scene, spp: int, path: str) -> float:
    """The central-difference step for ``path`` (a material's ``eta``) at ``spp`` samples per pixel:
    ``h = min(STEP_SAMPLES / sqrt(spp), MAX_PIXELS) / footprint``, so edges seen through the
    material cross about ``STEP_SAMPLES`` sample spacings of each pixel within ``+-h``, and move no
    more than ``MAX_PIXELS`` pixels."""
    material = path[: -len(".eta")] if path.endswith(".eta") else path
    r = footprint(scene, material) if material in scene.materials else float(max(scene.camera.width, scene.camera.height))
    return min(STEP_SAMPLES / math.sqrt(max(int(spp), 1)), MAX_PIXELS) / r


def _is_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


def differentiate_pixels(core: Callable, params: Mapping[str, jax.Array], step: Mapping[str, float]):
    """``core(params) -> (image, dropped)`` whose derivative in the paths of ``step`` is the central
    difference of the image with that step (common samples: the same program and seed), and plain
    AD in the other parameters, behind one ``custom_jvp``."""
    paths = tuple(p for p in step if p in params)
    if not paths:
        return core(params)
    names = tuple(params)

    def as_dict(values):
        return dict(zip(names, values))

    @jax.custom_jvp
    def f(values):
        return core(as_dict(values))

    def jvp(primals, tangents):
        (values,), (tans,) = primals, tangents
        p, t = as_dict(values), as_dict(tans)
        smooth = [k for k in names if k not in paths and not _is_zero(t[k])]
        if smooth:
            fixed = {k: v for k, v in p.items() if k not in smooth}
            (image, dropped), (t_image, _) = jax.jvp(
                lambda sub: core({**fixed, **sub}), ({k: p[k] for k in smooth},), ({k: t[k] for k in smooth},))
        else:
            image, dropped = core(p)
            t_image = jnp.zeros_like(image)
        for k in paths:
            if _is_zero(t[k]):
                continue  # not differentiated in this parameter: no renders
            eta = p[k]
            # common samples: the same program and seed at eta +- h; a step of at most a quarter
            # of eta keeps it positive
            h = jax.lax.stop_gradient(jnp.minimum(jnp.asarray(step[k], eta.dtype), 0.25 * eta))
            hi = core({**p, k: eta + h})[0]
            lo = core({**p, k: eta - h})[0]
            t_image = t_image + (hi - lo) * (t[k] / (2.0 * h))
        return (image, dropped), (t_image, jnp.zeros_like(dropped))

    f.defjvp(jvp, symbolic_zeros=True)
    return f(tuple(params[k] for k in names))
