"""Derivatives that see edges move: differentiate the antialiased pixel, not the point sample.

Changing ``eta`` slides everything seen through glass: tile borders, silhouettes, shadow edges
and the total-internal-reflection boundary cross pixels. Automatic differentiation of point
samples sees only the smooth part (how each sample's radiance changes while it keeps hitting
the same surface) and misses every crossing, which is most of the derivative of a pixel value
(the mean over the pixel's area): on a glass sphere over a checker (tests/test_edge_gradients.py)
plain AD gives 2% to 8% of the slope of the loss, sometimes with the wrong sign, and a fit of
``eta`` stops at false stationary points.

With ``render(..., edge_grad="fd")`` the derivative of the image in every material's ``eta`` is
the central difference of the *antialiased* image with common sample positions (the same
sampler, seed and compiled program at both points)::

    dI/deta = (render(eta + h) - render(eta - h)) / (2 h)

and the other parameters keep their exact AD tangent. Both sit behind one
:func:`jax.custom_jvp` whose tangent, ``D * t_eta + (AD tangent of the rest)``, is linear in the
input tangents, so reverse mode works by transposition: ``jax.jvp``, ``jax.jacfwd``,
``jax.linearize``, ``jax.grad`` and ``jax.vjp`` all work and agree, eagerly and under ``jax.jit``.

The step comes from the pixel footprint (:func:`auto_step`): through a refracting shape that
spans ``R`` pixels, the picture moves by about ``R`` pixels per unit of ``eta``. The step moves the
edges by ``min(2 / sqrt(spp), 0.35)`` pixels each way: two sample spacings where there are enough
samples (so the difference counts many crossing samples, not the jumps of single ones), but no
more than about a third of a pixel (beyond that the loss's own curvature, pixels changing as
edges enter and leave them, biases it). Measured on that scene at 64x48 and 160x120, spp 4 to
64, against the difference of a 256-spp render: the error is smallest near this step and grows
at half and twice it (benchmarks/bench_edge.py).

Why differences rather than edge sampling, reparameterization or smoothed visibility: ``eta``
is one scalar per material, so a difference costs two renders per differentiated ``eta`` (no
more than an AD tangent costs, and no AD program at all where only ``eta`` is differentiated),
needs no change to the geometry, intersection or integrator, and catches every kind of
discontinuity at once (tile borders, silhouettes, shadows, the TIR boundary, and the branch
choices of ``branching="sample"``); the alternatives would each need a rework of every
primitive's intersection and of the specular chain. Its error is the sampling error of the
difference: a few percent at spp 16 to 64, more at spp 4 on small images (see the benchmark).

Parameters not being differentiated cost nothing (their tangents are symbolic zeros).
"""

from __future__ import annotations

import math
from typing import Callable, Iterable, Mapping, Union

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
            centers, radii = np.asarray(g.spheres.center, np.float64), np.asarray(g.spheres.radius, np.float64)
            spheres += list(zip(centers[sel], radii[sel]))
        if g.patches is not None:
            sel = np.asarray(g.patches.material) == m
            if sel.any():
                v0, e1, e2 = (np.asarray(a, np.float64)[sel] for a in (g.patches.v0, g.patches.e1, g.patches.e2))
                # with the quads' fourth corner (for triangles a bound)
                pts = np.concatenate([v0, v0 + e1, v0 + e2, v0 + e1 + e2])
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


# The step, in pixels that the edges seen through the shape move each way (the benchmark measures
# it): STEP_SAMPLES sample spacings (1 / sqrt(spp) pixels), but at most MAX_PIXELS.
STEP_SAMPLES = 2.0
MAX_PIXELS = 0.35


def auto_step(scene, spp: int, path: str) -> float:
    """The central-difference step for ``path`` (a material's ``eta``) at ``spp`` samples per pixel:
    ``h = min(STEP_SAMPLES / sqrt(spp), MAX_PIXELS) / footprint``, which moves the edges seen
    through the material by ``STEP_SAMPLES`` sample spacings each way, and never more than
    ``MAX_PIXELS`` pixels."""
    material = path[: -len(".eta")] if path.endswith(".eta") else path
    if material in scene.materials:
        r = footprint(scene, material)
    else:
        r = float(max(scene.camera.width, scene.camera.height))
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
