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

    ``None`` or ``"ad"``: none (plain AD, derivatives of the point samples). ``"fd"``: every
    material's ``eta`` (the parameters that move what is seen through refraction). A collection
    of paths (``{"glass.eta"}``): those, by their full path (no single channels).
    """
    if edge_grad is None or (isinstance(edge_grad, str) and edge_grad == "ad"):
        return ()
    if isinstance(edge_grad, str):
        if edge_grad == "fd":
            return tuple(f"{m}.eta" for m in scene.materials)
        if edge_grad in scene.params:  # one path given as a string
            return (edge_grad,)
        raise ValueError(f"edge_grad must be one of {EDGE_GRAD} or a collection of parameter paths, got {edge_grad!r}")
    paths = tuple(dict.fromkeys(edge_grad))
    for p in paths:
        if not isinstance(p, str) or p not in scene.params:
            known = ", ".join(sorted(scene.params))
            raise ValueError(f"edge_grad: unknown parameter path {p!r} (a full path, no channel); known: {known}")
    return paths


def auto_step(scene, spp: int) -> float:
    """The difference step for ``eta`` from the pixel footprint (see the module docstring)."""
    raise NotImplementedError


def _is_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


def _materialize(t, like):
    return jnp.zeros(np.shape(like), jnp.result_type(like)) if _is_zero(t) else t


def differentiate_pixels(core: Callable, params: Mapping[str, jax.Array], paths: tuple[str, ...],
                         step: float):
    """``core(params) -> (image, dropped)`` with the derivative in ``paths`` taken as a central
    difference of the image (step ``step``, common samples) and plain AD for the rest."""
    paths = tuple(p for p in paths if p in params)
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
                continue
            value = p[k]
            flat_v, flat_t = jnp.ravel(value), jnp.ravel(t[k])
            for i in range(flat_v.shape[0]):
                # a step no bigger than a quarter of the value keeps eta positive
                h = jnp.minimum(jnp.asarray(step, flat_v.dtype), 0.25 * jnp.abs(flat_v[i]) + 1e-12)
                h = jax.lax.stop_gradient(h)
                plus = flat_v.at[i].add(h).reshape(np.shape(value))
                minus = flat_v.at[i].add(-h).reshape(np.shape(value))
                hi = core({**p, k: plus})[0]
                lo = core({**p, k: minus})[0]
                t_image = t_image + (hi - lo) / (2.0 * h) * flat_t[i]
        return (image, dropped), (t_image, jnp.zeros_like(dropped))

    f.defjvp(jvp, symbolic_zeros=True)
    return f(tuple(params[k] for k in names))
