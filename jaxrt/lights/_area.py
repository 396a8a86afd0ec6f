"""Area lights: a quad, triangle or mesh that emits radiance ``Le`` from its front (the side its
geometric normal ``n_e`` points to; both sides where ``two_sided``).

Each face of area ``A`` carries ``N = n x n`` points ``y_k``, one per cell of its ``(s, t)``
parameter square: at the cell's centre, or (``Sampling.jitter``) uniform inside it, drawn per
ray (its global camera sample), light, face and cell from :func:`~jaxrt._math.uniform_at` under
the level's key. A quad's point is ``v0 + s e1 + t e2``; a triangle's
``(1 - sqrt(s)) a + sqrt(s)(1 - t) b + sqrt(s) t c``, i.e. ``v0 + sqrt(s)(1 - t) e1 + sqrt(s) t e2``.
Each point lights ``x`` as a point light with
``L_i = Le max(0, n_e.(x - y_k)/r) (A / N) / r^2`` (two-sided: ``|n_e.(x - y_k)|/r``),
``r = |y_k - x|``, shadowed over ``(eps, r - eps)``; a point with ``r <= 2 eps`` and a face of
zero area give 0. Values and derivatives stay finite where ``x`` nears the emitter's plane or
one of its points (double ``where``).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._math import V3, dot, safe_sqrt, scale, select, uniform_at
from ..geometry import PATCH
from ._kind import Faces, LightKind, Points

DEFAULT_SAMPLES = 16


class AreaLight(eqx.Module):
    """One emitter's faces ``v0 + s e1 + t e2`` with their unit normals ``n_e`` and the weight
    ``A / N`` of each of their points (0 for a face of zero area)."""

    v0: Float[Array, "F 3"]
    e1: Float[Array, "F 3"]
    e2: Float[Array, "F 3"]
    quad: Bool[Array, " F"]
    normal: Float[Array, "F 3"]
    weight: Float[Array, " F"]
    n: int = eqx.field(static=True)  # cells per side of a face's parameter square
    two_sided: bool = eqx.field(static=True)
    first: int = eqx.field(static=True)  # the emitter's patches in the scene's Patches
    last: int = eqx.field(static=True)

    @property
    def count(self) -> int:
        """Points per ray: faces times ``n * n``."""
        return int(np.shape(self.weight)[0]) * self.n * self.n


def area_light(faces: Faces, samples: int = DEFAULT_SAMPLES, two_sided: bool = False) -> AreaLight:
    """The area light of ``faces`` with ``samples`` (a perfect square) points per face; the faces'
    areas and normals are computed on the host in float64, from edges scaled to unit size (no
    overflow or underflow in the cross product)."""
    v0, e1, e2 = (np.asarray(a, np.float64).reshape(-1, 3) for a in (faces.v0, faces.e1, faces.e2))
    quad = np.asarray(faces.quad, bool).reshape(-1)
    s1 = np.max(np.abs(e1), axis=1, keepdims=True)
    s2 = np.max(np.abs(e2), axis=1, keepdims=True)
    ok = ((s1 > 0) & (s2 > 0))[:, 0]
    c = np.cross(e1 / np.where(s1 > 0, s1, 1.0), e2 / np.where(s2 > 0, s2, 1.0))
    length = np.linalg.norm(c, axis=1)
    ok &= length > 0
    with np.errstate(over="ignore"):
        area = np.where(ok, length * s1[:, 0] * s2[:, 0] * np.where(quad, 1.0, 0.5), 0.0)
    ok &= np.isfinite(area)
    normal = np.where(ok[:, None], c / np.where(ok, length, 1.0)[:, None], 0.0)
    weight = np.where(ok, area, 0.0) / samples
    return AreaLight(v0, e1, e2, quad, normal, weight, math.isqrt(samples), bool(two_sided), faces.first, faces.last)


def parse(r, light, field, shapes) -> AreaLight:
    light = r.object(light, field, ("type", "shape", "radiance", "samples", "two_sided"),
                     required=("shape", "radiance"))
    k = r.integer(light["shape"], f"{field}.shape", ge=0)
    if k >= len(shapes):
        raise r.fail(f"{field}.shape", f"no shape {k}: the scene has {len(shapes)} shape(s)")
    faces = shapes[k]
    if faces.v0 is None:
        raise r.fail(f"{field}.shape", f"shapes[{k}] is a {faces.type}; an area light needs a quad, a triangle "
                                       "or a mesh")
    samples = r.integer(light.get("samples", DEFAULT_SAMPLES), f"{field}.samples", ge=1)
    if math.isqrt(samples) ** 2 != samples:
        raise r.fail(f"{field}.samples", f"must be a perfect square (n*n), got {samples}")
    two_sided = r.boolean(light.get("two_sided", False), f"{field}.two_sided")
    return area_light(faces, samples, two_sided)


def _params(light: AreaLight, sampling, dtype):
    """The ``(S, T)`` of every point on its face's edges (``y = v0 + S e1 + T e2``): ``(K,)`` at
    the cells' centres, ``(N, K)`` jittered per ray."""
    n = light.n
    faces = int(np.shape(light.weight)[0])
    cell = np.arange(n * n)
    i, j = np.tile(cell % n, faces).astype(np.float64), np.tile(cell // n, faces).astype(np.float64)
    if sampling.jitter:
        u = uniform_at(sampling.key, sampling.sample, (faces * n * n, 2), dtype)
        s, t = (i + u[..., 0]) / n, (j + u[..., 1]) / n
    else:
        s, t = jnp.asarray((i + 0.5) / n, dtype), jnp.asarray((j + 0.5) / n, dtype)
    quad = jnp.repeat(jnp.asarray(light.quad), n * n)
    root = safe_sqrt(s)
    return select(quad, s, root * (1.0 - t)), select(quad, t, root * t)


def points(light: AreaLight, x: V3, sampling) -> Points:
    """The light's ``K`` points seen from each of the ``N`` hits ``x``: ``(N, K)`` arrays."""
    per_point = lambda a: V3.of(jnp.repeat(jnp.asarray(a), light.n * light.n, axis=0))
    s, t = _params(light, sampling, x.dtype)
    y = per_point(light.v0) + per_point(light.e1) * s + per_point(light.e2) * t
    to = y - x.map(lambda c: c[:, None])
    r = safe_sqrt(dot(to, to))
    weight = jnp.repeat(jnp.asarray(light.weight), light.n * light.n)
    ok = (r > 2.0 * sampling.eps) & (weight > 0)
    rs = select(ok, r, 1.0)  # the double where: no 1 / 0 in either pass
    l = scale(to, 1.0 / rs)
    cos = -dot(per_point(light.normal), l)  # n_e.(x - y) / r
    cos = jnp.abs(cos) if light.two_sided else jnp.maximum(cos, 0.0)
    return Points(l, select(ok, cos * weight / (rs * rs), 0.0), r)


def seen(light: AreaLight, hit, front):
    """The rays whose nearest hit is one of the emitter's patches, on its emitting side."""
    mine = (hit.kind == PATCH) & (hit.index >= light.first) & (hit.index < light.last)
    return mine if light.two_sided else mine & front


def resample(light: AreaLight, samples: int) -> AreaLight:
    """``light`` with ``samples`` (a perfect square) points per face."""
    if math.isqrt(samples) ** 2 != samples:
        raise ValueError(f"samples must be a perfect square (n*n), got {samples}")
    faces = Faces("", light.v0, light.e1, light.e2, light.quad, light.first, light.last)
    return area_light(faces, samples, light.two_sided)


KIND = LightKind("area", "radiance", parse, points, lambda light: None, seen, resample)
