"""The Whitted recursion, level by level.

A *level* is a batch of rays with the same number of bounces behind them. Each level is
intersected, shaded (its local terms are added, times the path weight, to the pixel sample
the ray belongs to) and turned into the next level's rays: mirror rays with weight
``w_r`` and refracted rays with weight ``w_t``. Every level but the last (the camera's
included, its rays in the slots of a level) runs as the body of one loop (:func:`trace`), so
compile time does not grow with ``max_depth``; the exact tree is unrolled, its batches doubling
per level. Each level is rematerialized in reverse mode (``jax.checkpoint``), so memory holds one
level's intermediates at a time.

Every level's rays are *compacted* (its live rays first, in order: ``_compact``) and
run in chunks, a ``lax.scan`` whose chunks without a live ray take a ``lax.cond`` branch that
computes nothing (``_chunked``): a level costs in proportion to the rays still alive, not to
its slots. (Rays die where they escape to the background or meet a material that neither
reflects nor transmits; in the bundled mirror scene 23% of the slots of levels 1-6 are live.)

Rays, hit frames and colors are :class:`~jaxrt._math.V3`: three ``(N,)`` arrays, so that
every step is elementwise and XLA fuses a level into a few vectorized loops; the search's and
the rebuild's results are computed into memory once (``jaxrt._math.computed``) instead of being
recomputed in each fusion that reads them, and small tables (materials, shapes) are read by
selects rather than gathers (``jaxrt._math.take``).

How the next level is formed (``branching``) is the speed/accuracy knob:

* ``"tree"``: every branch of every ray; level ``k`` has ``2^k`` times as many slots as
  level 0 where both reflection and refraction exist. Exact.
* ``"wavefront"``: the live rays (those whose material reflects or transmits at all) are
  compacted into a fixed capacity per level. Exact while no level overflows; otherwise the
  rays beyond the capacity are dropped and the dropped weight is reported.
* ``"sample"``: one branch per ray, chosen with probability proportional to its weight, the
  weight divided by that probability (unbiased; the probability carries no gradient, so the
  gradient is unbiased too). Level size stays constant.

Where only one of reflection and refraction exists there is nothing to branch on and all
three modes are the same exact computation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from . import _materials, lights as _lights
from ._materials import Materials
from ._math import V3, dot, normalize, select, take, tangent_zero, uniform_at, where
from ._tricks import computed, derivative_in_memory
from ._tricks import move as move_tangent
from ._optics import refract
from .geometry import MISS, SEARCH, SPHERE, closest_hit, occluded, surface

BRANCHING = ("tree", "wavefront", "sample")


@dataclass(frozen=True)
class Plan:
    """What the compiled program contains: chosen from the scene's structure plus the parameters
    being varied, never from values alone (a term whose parameter is differentiated stays)."""

    spp: int
    sampler: str
    max_depth: int
    branching: str
    capacity: float  # "wavefront": rays per level, as a multiple of the batch's camera rays
    ambient: bool
    diffuse: bool
    phong: bool
    mirror: bool
    refract: bool
    fresnel: tuple[str, ...]  # per material
    can_reflect: tuple[bool, ...]  # per material: a mirror ray can carry weight
    can_refract: tuple[bool, ...]
    # rays per chunk of a compacted level (``_chunked``); 0: automatic (1/16 of the camera
    # rays, at least 1024); -1: whole levels (``render_batch``: under ``vmap`` every chunk runs)
    chunk: int = 0
    accel: str = "brute"  # how patches are searched: "brute", "bvh" or "embree" (geometry._patch.resolve)
    # each chunk of a compacted level reads its own rays inside its branch (``_chunked``), so the
    # dead chunks read nothing: for renders with no varied parameter. Differentiated, it is exact
    # but slower (each read's transpose adds a whole level's cotangents per chunk).
    lazy: bool = False
    # nothing is differentiated (set with ``lazy``): the levels stop when no ray is left alive
    # (a ``lax.while_loop``, which reverse mode cannot differentiate) and children of weight 0
    # are no rays (``_carries``)
    forward_only: bool = False
    tricks: tuple[str, ...] = ()  # the active ``jaxrt._tricks`` when the plan was made (a program per set)
    # the scene's textured fields (``jaxrt._texture.Texture``): looked up at the hits' texture
    # coordinates, which only a plan with textures computes
    textures: tuple = ()
    # per material: its highlight model, "phong" or "blinn" (``_materials.highlight``); empty: all Phong
    highlight: tuple[str, ...] = ()
    # per sphere: a ray that meets total internal reflection inside it ends there. The sphere is
    # sealed (``geometry.sealed``: no other surface enters it), so the ray would meet it at every
    # later hit, for ever, and its material has no local term (``rho``, ``rho_s`` neither
    # non-zero nor varied) and emits nothing: the path's every later contribution is exactly 0.
    # Such paths arise where the ray offset starts a ray inside a sphere (a floor's reflection
    # near the point where a glass ball rests on it) and, forward, would never end (their weight
    # stays ``rho_r``). Empty where no sphere qualifies (the test is not compiled).
    traps: tuple[bool, ...] = ()
    # adaptive depth (Hall and Greenberg): a child whose path weight is below this in every
    # channel is no ray. 0 where a weight parameter (``rho_r``, ``rho_t``, ``eta``) is varied or
    # the trace is recorded (``make_plan``): what a fit differentiates is never pruned.
    min_weight: float = 0.0
    # forward renders (nothing differentiated, no record): a child is no ray where every
    # contribution of its subtree would round away. Contributions are never negative, so a camera
    # sample's radiance ``r`` only grows, and a child of weight ``w`` whose subtree's rays each
    # return at most ``w * L`` (``L``: ``_materials.bound``, the scene's largest radiance at a hit)
    # adds, at each of its hits, less than a quarter of half an ulp of ``r`` in every channel: an
    # addition that leaves ``r`` as it is. Off (False) where a light kind has no bound (area lights)
    # and under ``"sample"`` branching between two kinds (a chosen child's weight, divided by its
    # probability, can exceed its parent's).
    rounds_away: bool = False

    @property
    def uses_fresnel(self) -> bool:
        return any(f != "none" for f, a, b in zip(self.fresnel, self.can_reflect, self.can_refract) if a or b)


class Rays(NamedTuple):
    """A batch of rays; vectors and colors as :class:`~jaxrt._math.V3` of ``(N,)`` components."""

    o: V3
    d: V3  # unit
    w: V3  # path weight (RGB)
    sample: jnp.ndarray  # (N,) index of the pixel sample the ray contributes to
    alive: jnp.ndarray  # (N,) bool
    # only where a trace is recorded (``trace(..., record=True)``): the candidate each ray came
    # from, ``parent_slot * K + branch`` (``K`` the branch kinds of the plan, mirror first), and
    # (``"sample"`` branching with both kinds) the inverse of its branch's probability
    link: Optional[jnp.ndarray] = None
    inv: Optional[jnp.ndarray] = None


class Branches(NamedTuple):
    """A level's candidate children: one ray per branch kind (mirror, refracted) per parent ray.
    The branches share the origin (the hit point) and the pixel sample, stored once."""

    o: V3
    sample: jnp.ndarray  # (N,)
    d: tuple  # per branch: V3, unit
    w: tuple  # per branch: V3
    alive: tuple  # per branch: (N,) bool
    link: Optional[tuple] = None  # per branch: (N,) int32, recorded traces only (``Rays.link``)
    inv: Optional[tuple] = None  # per branch: (N,), sampled branches of recorded traces only


class Frame(NamedTuple):
    """What the shading pass needs of a level's hits, and all that a recorded trace keeps of
    them (:class:`LevelRecord`): no position, no search result, nothing of a parameter but the
    refracting materials' ``eta`` (through ``tir``, and the rays that led here)."""

    missed: jnp.ndarray  # (N,) bool: the ray left the scene (it returns the background)
    inside: jnp.ndarray  # (N,) bool: it arrived from its shape's inside
    n: V3  # unit shading normal turned to face the ray
    v: V3  # unit, toward the ray's origin
    material: jnp.ndarray  # (N,) int32
    uv: Optional[tuple]  # ``(u, v)`` texture coordinates, in scenes with textures
    # per light (scene order), per point: V3 toward it, (N,) for one point per ray, (N, K) for K;
    # None where the direction is a constant (``jaxrt.lights.directions``)
    light_l: tuple
    light_g: tuple  # per light: its points' visibility times geometric factor (``L_i = parameter * g``)
    tir: Optional[jnp.ndarray] = None  # (N,) bool, where refraction is planned: total internal reflection
    # per emitter (``jaxrt.lights.emitters``), in scenes with one: (N,) bool, the ray hit its
    # emitting side (the shading adds its radiance)
    emitted: Optional[tuple] = None


class LevelRecord(NamedTuple):
    """Levels of a recorded trace, stacked on a leading axis: each slot's :class:`Frame`, the
    camera sample it adds to, the candidate of the level before it came from (``Rays.link``: 0
    on the camera's level), the inverse branch probability of ``"sample"`` branching (else
    ``None``) and whether it is a ray at all."""

    frame: Frame
    sample: jnp.ndarray
    link: jnp.ndarray
    inv: Optional[jnp.ndarray]
    alive: jnp.ndarray


def _trace_level(plan: Plan, scene, mats: Materials, rays: Rays, tmin, eps, children: bool, key=None, offset=0):
    """The geometry of one level: its hits' :class:`Frame` (nearest hit, shading frame, each
    light's points and their shadow rays, the emitters seen), the hit points, and, with
    ``children``, the candidate children's directions and whether each can be a ray (``None``
    without). ``key``: the level's random key (jittered light points, drawn per global camera
    sample: ``rays.sample + offset``)."""
    hit = closest_hit(scene.geometry, rays.o, rays.d, tmin, plan.accel, scene.far)
    surf = surface(scene.geometry, hit, rays.o, rays.d, texcoords=bool(plan.textures))
    missed = hit.kind == MISS
    v = -rays.d
    facing = dot(surf.ng, rays.d)
    inside = facing > 0  # the ray arrives from the shape's inside
    ng = surf.ng * select(inside, -1.0, 1.0)
    n = where(dot(surf.ns, ng) < 0, -surf.ns, surf.ns)
    ls, gs = (), ()
    if plan.diffuse or plan.phong:
        key = jax.random.key(0) if key is None else key
        sampling = _lights.Sampling(eps, plan.sampler in ("stratified", "random"), key, rays.sample + offset)
        ls, gs = _lights.shadowed(scene.lights, surf.x, sampling,
                                  lambda o, d, t0, t1: occluded(scene.geometry, o, d, t0, t1, plan.accel))
    emitted = _lights.seen(scene.lights, hit, facing < 0)
    frame = Frame(missed, inside, n, v, surf.material, surf.uv, ls, gs, emitted=emitted)
    if not children:
        return frame, surf.x, None, None
    m = surf.material
    live = rays.alive & ~missed
    cos1 = derivative_in_memory(dot(n, v))
    ds, oks = [], []
    if plan.refract:
        eta = take(mats.eta, m)
        t, tir = refract(v, n, select(inside, eta, 1.0) / select(inside, 1.0, eta), cos1)
        frame = frame._replace(tir=tir)
    if plan.mirror:
        ds.append(normalize(n * (2.0 * cos1) - v))
        ok = live & take(np.array(plan.can_reflect), m)
        if any(plan.traps):  # trapped for ever by total internal reflection: its subtree adds 0
            sphere = hit.kind == SPHERE
            ok = ok & ~(inside & tir & sphere & take(np.array(plan.traps), select(sphere, hit.index, 0)))
        oks.append(ok)
    if plan.refract:
        ds.append(normalize(t))
        oks.append(live & ~tir & take(np.array(plan.can_refract), m))
    return frame, surf.x, tuple(ds), tuple(oks)


def _shade_level(plan: Plan, scene, mats: Materials, params, frame: Frame, w: V3, alive, children: bool):
    """The shading of one level from its :class:`Frame`: each ray's contribution (its path weight
    ``w`` times the radiance its hit returns) and, with ``children``, the path weight of each
    candidate child (mirror, refracted: ``w`` times ``w_r``, ``w_t``)."""
    at = _materials.at_hits(plan, mats, frame.material, frame.uv)
    local = _materials.local(plan, scene, at, params, frame)
    if frame.emitted is not None:  # the emitters seen directly
        local = local + _lights.emitted(scene.lights, params, frame.emitted)
    radiance = where(frame.missed, V3.of(params["background"]), local)
    contrib = where(alive, w * radiance, 0.0)
    if not children:
        return contrib, None
    return contrib, tuple(w * b for b in _materials.branch_weights(plan, at, frame))


def _level(plan: Plan, scene, mats: Materials, params, rays: Rays, tmin, eps, depth: int, key, record=False,
           offset=0):
    """Trace and shade one level; return its contribution per ray, the candidate children and,
    with ``record``, its :class:`Frame`. ``key``: the level's; ``offset``: the global index of the
    batch's first camera sample."""
    children = depth < plan.max_depth and (plan.mirror or plan.refract)
    frame, x, ds, oks = _trace_level(plan, scene, mats, rays, tmin, eps, children, key, offset)
    contrib, ws = _shade_level(plan, scene, mats, params, frame, rays.w, rays.alive, children)
    br = None
    if children:
        br = Branches(x, rays.sample, ds, ws, tuple(_carries(plan, ok, w) for ok, w in zip(oks, ws)))
    return (contrib, br, frame) if record else (contrib, br)


def _linked(br: Optional[Branches], start) -> Optional[Branches]:
    """``br`` with each candidate's ``link`` (``Rays.link``), its parents in slots ``start, start + 1, ...``."""
    if br is None:
        return None
    k = len(br.d)
    slot = jnp.asarray(start, jnp.int32) + jnp.arange(br.sample.shape[0], dtype=jnp.int32)
    return br._replace(link=tuple(slot * k + b for b in range(k)))


def _gather(br: Branches, src) -> Rays:
    """Candidates ``src`` of ``br`` (interleaved: ``parent * k + branch`` for ``k`` branch kinds)
    as rays, one gather per field from the parents' arrays; ``alive`` left ``None``."""
    k = len(br.d)
    parent, which = src // k, src % k

    def take(parts):
        out = parts[0][parent]
        for j in range(1, k):
            out = (where if isinstance(out, V3) else select)(which == j, parts[j][parent], out)
        return out

    return Rays(br.o[parent], take(br.d), take(br.w), br.sample[parent], None,
                None if br.link is None else take(br.link), None if br.inv is None else take(br.inv))


def _slots(br: Branches):
    """The live candidates of ``br``, interleaved (ray 0's mirror ray, ray 0's refracted ray, ray
    1's ...: a capacity overflow drops both branches alike instead of all refracted rays first),
    and the slot of each among them."""
    alive = jnp.stack(br.alive, axis=1).reshape(-1)
    # ``cumsum`` (a reduce-window that XLA rewrites into a tree) runs as fast as
    # ``lax.associative_scan`` and compiles into a few kernels instead of ~50 slices and pads
    return alive, jnp.cumsum(alive.astype(jnp.int32)) - 1


def _lost(br: Branches, lost):
    """The path weight (mean over channels) of the candidates flagged in ``lost`` (interleaved)."""
    k, n = len(br.d), br.o.shape[0]
    lost = lost.reshape(n, k)
    w = [jax.lax.stop_gradient(x.x + x.y + x.z) / 3.0 for x in br.w]
    return sum(jnp.sum(select(lost[:, j], w[j], 0.0)) for j in range(k))


def _compact(br: Branches, capacity: int, size: int | None = None):
    """The live rays of all branches in order (:func:`_slots`), the first ``capacity`` of them,
    in ``size`` slots (``capacity`` by default), dead rays filling the rest; and the path weight
    of the live rays that did not fit."""
    size = capacity if size is None else size
    alive, pos = _slots(br)
    keep = alive & (pos < capacity)
    src = jnp.zeros((size,), jnp.int32).at[select(keep, pos, size)].set(
        jnp.arange(alive.shape[0], dtype=jnp.int32), mode="drop")  # the rest all go to one dropped index
    count = jnp.minimum(pos[-1] + 1, capacity)
    rays = _moved(br, src, select(keep, pos, size))._replace(alive=jnp.arange(size) < count)
    return rays, _lost(br, alive & (pos >= capacity))


def _moved(br: Branches, src, slot) -> Rays:
    """``_gather(br, src)``, computed into memory (as in :func:`_place`), with tangents moved by
    :func:`~jaxrt._math.move`: gathered by ``src`` in forward mode and, transposed, by ``slot``
    (each interleaved candidate's slot, ``size`` or more where it is not kept) in reverse mode,
    where the gather's own transpose is a scatter-add per field, a serial loop on XLA CPU
    (measured: 18% of the glass scene's gradient time). The dead slots' tangents, which no
    contribution reads, are zero instead of ray 0's."""
    fields = (br.o, br.d, br.w)
    k = len(br.d)

    @jax.custom_jvp
    def move(fields, sample, src, slot):
        return computed(lambda f, sample, src: _gather(Branches(f[0], sample, f[1], f[2], ()), src)[:4], fields, sample, src)

    def jvp(primals, tangents):
        fields, sample, src, slot = primals
        (to, td, tw), _, _, _ = tangents
        out = move(fields, sample, src, slot)
        idx = slot.reshape(-1)

        def moved(parts, like):  # parts: one tangent (n,) per branch (interleaved), or one for all
            if all(isinstance(t, SymbolicZero) for t in parts):
                return SymbolicZero(jax.typeof(like).to_tangent_aval())
            parts = [jnp.zeros(sample.shape, like.dtype) if isinstance(t, SymbolicZero) else t for t in parts]
            flat = jnp.stack(parts, axis=1).reshape(-1) if len(parts) > 1 else parts[0]
            return move_tangent(flat, src, idx)

        t_o = V3(*(moved([c] * k, ref) for c, ref in zip(to, out[0])))
        t_d = V3(*(moved([list(t)[i] for t in td], list(out[1])[i]) for i in range(3)))
        t_w = V3(*(moved([list(t)[i] for t in tw], list(out[2])[i]) for i in range(3)))
        return out, (t_o, t_d, t_w, SymbolicZero(jax.typeof(out[3]).to_tangent_aval()))

    move.defjvp(jvp, symbolic_zeros=True)
    rays = Rays(*move(fields, br.sample, src, slot), None)
    if br.link is None:
        return rays
    # the record's integers (and branch probabilities, which carry no derivative): plain gathers
    rest = _gather(br._replace(d=br.link, w=br.link), src)
    return rays._replace(link=rest.link, inv=rest.inv)


class Sink(NamedTuple):
    """The next level, filled chunk by chunk as a level runs (:func:`_place`)."""

    rays: Rays  # its slots; ``alive`` is ``None`` until :func:`_filled`
    total: jnp.ndarray  # () int32: live candidates placed so far (including those that did not fit)
    dropped: jnp.ndarray  # () path weight of those that did not fit


def _sink(like: Rays, size: int) -> Sink:
    """An empty next level of ``size`` slots, each a copy of ``like``'s first ray: a dead slot
    holds a real ray, so the computations on it (masked, but in the same vectors) stay finite."""
    fill = lambda a: jnp.broadcast_to(a[0], (size,) + a.shape[1:])
    opt = lambda a: None if a is None else fill(a)
    rays = Rays(like.o.map(fill), like.d.map(fill), like.w.map(fill), fill(like.sample), None, opt(like.link),
                opt(like.inv))
    return Sink(rays, jnp.zeros((), jnp.int32), jnp.zeros((), like.o.dtype))


def _in_place(like: Rays) -> Sink:
    """The next level written over this one's slots (``_chunked``), for levels whose rays have
    one child at most: the children of the chunks up to ``j`` are no more than their rays, so
    chunk ``j``'s block lands on slots that chunk ``j`` or one before it has read. No level is
    allocated, filled with copies of a ray (:func:`_sink`) and copied out of the scan: the
    bundled mirror scene's forward render took 0.85x the time at spp 16, 0.90x at spp 1 and 4
    (one process, both programs, calls interleaved). Each chunk's rays are read into memory
    first (``_chunked``), so that XLA need not copy the level to keep the reads apart from the
    writes. The dead slots hold the level's own (finite) rays."""
    return Sink(None, jnp.zeros((), jnp.int32), jnp.zeros((), like.o.dtype))


def _place(sink: Sink, br: Branches, capacity: int) -> Sink:
    """A chunk's candidate children appended to the next level, live ones in order after those
    placed before them: the same slots as compacting the whole level at once (:func:`_compact`),
    at the cost of the chunk alone. The chunk's compacted block is written whole at the first
    free slot (the slots past its live rays are overwritten by the next chunk, or stay dead), so
    the sink needs ``len(br.d) * chunk`` slots beyond ``capacity``."""
    alive, pos = _slots(br)
    m = alive.shape[0]
    src = jnp.zeros((m,), jnp.int32).at[select(alive, pos, m)].set(jnp.arange(m, dtype=jnp.int32), mode="drop")
    # gathered from the children computed into memory (``computed``): fused into the gather,
    # each field's whole computation (Fresnel included) runs again per gathered element, scalar
    # (measured: 0.3 ms a chunk per field on the glass scene)
    block = computed(_gather, br, src)
    start = jnp.minimum(sink.total, capacity)
    rays = jax.tree.map(lambda a, b: jax.lax.dynamic_update_slice_in_dim(a, b, start, 0), sink.rays, block)
    lost = _lost(br, alive & (sink.total + pos >= capacity))
    return Sink(rays, sink.total + pos[-1] + 1, sink.dropped + lost)


def _filled(sink: Sink, capacity: int) -> Rays:
    """The next level's rays, once every chunk is placed."""
    n = sink.rays.sample.shape[0]
    return sink.rays._replace(alive=jnp.arange(n) < jnp.minimum(sink.total, capacity))


def _sample_branch(br: Branches, key, offset) -> Branches:
    """One branch per ray, chosen with probability proportional to its mean weight."""
    (d_r, d_t), (w_r, w_t), (ok_r, ok_t) = br.d, br.w, br.alive
    mean = lambda w: (w.x + w.y + w.z) / 3.0
    a = jax.lax.stop_gradient(select(ok_r, mean(w_r), 0.0))
    b = jax.lax.stop_gradient(select(ok_t, mean(w_t), 0.0))
    total = a + b
    p_r = select(total > 0, a / select(total > 0, total, 1.0), 1.0)
    u = uniform_at(key, br.sample + offset, (), p_r.dtype)  # per camera sample, not per batch slot
    take_r = u < p_r
    prob = select(take_r, p_r, 1.0 - p_r)
    inv = select(prob > 0, 1.0 / select(prob > 0, prob, 1.0), 0.0)
    out = Branches(br.o, br.sample, (where(take_r, d_r, d_t),), (where(take_r, w_r, w_t) * inv,),
                   (select(take_r, ok_r, ok_t),))
    if br.link is None:
        return out
    # recorded: the chosen candidate, and the inverse probability its weight was divided by
    return out._replace(link=(select(take_r, br.link[0], br.link[1]),), inv=(inv,))


def _samples(plan: Plan) -> bool:
    """Whether the plan samples one branch per ray (``"sample"``, where a ray has two kinds)."""
    return plan.branching == "sample" and plan.mirror and plan.refract


def _carries(plan: Plan, ok, w: V3):
    """``ok`` for a child of weight ``w``: in a program that differentiates nothing
    (``plan.forward_only``) a child whose weight is exactly 0 in every channel (underflowed after many
    bounces inside glass, or a Fresnel factor of 0) is no ray, so the levels end when every path
    has (the while loop in :func:`trace`); the image is the same. Where parameters are
    differentiated it stays a ray: its weight's derivative need not be 0."""
    if plan.min_weight > 0:  # adaptive depth (``Plan.min_weight``): below the threshold in every channel
        w = jax.lax.stop_gradient(w)
        ok = ok & ((w.x >= plan.min_weight) | (w.y >= plan.min_weight) | (w.z >= plan.min_weight))
    if not plan.forward_only:
        return ok
    return ok & ((w.x != 0) | (w.y != 0) | (w.z != 0))


def _audible(br: Branches, radiance: V3, bound: V3) -> Branches:
    """``br`` without the children whose every later contribution rounds away (``Plan.rounds_away``):
    a child of weight ``w`` stays where, in some channel, ``w * bound`` exceeds ``2^-(m+3)`` times
    its sample's ``radiance`` so far (``m`` the mantissa's bits: a quarter of half an ulp)."""
    frac = 2.0 ** -(jnp.finfo(radiance.dtype).nmant + 3)
    r = radiance.map(lambda a: a[br.sample] * frac)
    def heard(w):
        loud = lambda wc, lc, rc: select(wc > 0, wc * lc, 0.0) > rc
        return loud(w.x, bound.x, r.x) | loud(w.y, bound.y, r.y) | loud(w.z, bound.z, r.z)
    return br._replace(alive=tuple(a & heard(w) for a, w in zip(br.alive, br.w)))


def _pick(plan: Plan, br: Branches, key, offset) -> Branches:
    """The branches that become the next level: all of them, or (``"sample"``) one per ray."""
    if len(br.d) > 1 and plan.branching == "sample":
        return _sample_branch(br, key, offset)
    return br


# Rematerialization keeps the searches' results (hit kind, index, t; shadow-ray blocked flags:
# a few bytes per ray) and recomputes only the differentiable rebuild and shading: the search,
# most of a level's cost in a scene of many shapes, is not repeated in the backward pass.
_KEEP_SEARCH = jax.checkpoint_policies.save_only_these_names(SEARCH)


def _chunked(fn, rays: Rays, chunk: int, radiance: V3, place=None, sink: Sink | None = None,
             lazy: bool = False, record: bool = False, cut=None):
    """``fn`` (one level: rays -> ``(contrib, children)``) on the live rays only; returns
    ``radiance`` plus the level's contributions (added at the rays' pixel samples), and the
    children: placed in ``sink`` chunk by chunk (``place(sink, children) -> sink``,
    :func:`_place`), or, without ``place``, as they are, slot by slot (``None`` at the last level).

    ``rays`` is compacted (the live rays first). It is cut into chunks of ``chunk`` slots, run
    as one ``lax.scan``; a chunk with no live ray takes a branch of ``lax.cond`` that computes
    nothing (also in the backward pass), so a level costs in proportion to its live rays, not to
    its slots. The radiance is the scan's carry, which each live chunk updates in place, so the
    dead chunks scatter no contributions; so is the sink, so the dead chunks write no children
    and the next level is compacted as it is written, with no pass over the whole level.
    ``sink`` from :func:`_in_place`: the children overwrite the level's own slots (read lazily).
    ``lazy``: each chunk reads its own rays inside its branch, so the dead chunks read nothing;
    otherwise the chunks are the scan's inputs. Both the sink and the lazy reads are for programs
    that are not differentiated: transposed, a read adds a whole level's cotangents per chunk,
    and XLA copies the sink's cotangents through every chunk's conditional (measured: the glass
    scene's gradient took 1.9x the time). Under ``vmap`` the ``cond`` becomes a select and every
    chunk is computed. ``cut(children, radiance) -> children``: applied to each chunk's children
    after its contributions are added (:func:`_audible`).
    """
    n = rays.alive.shape[0]
    chunks = -(-n // chunk)
    rays = _pad(rays, chunks * chunk)
    count = jnp.sum(rays.alive.astype(jnp.int32))
    inplace = sink is not None and sink.rays is None
    if inplace:  # the level's own slots receive its children (``_in_place``)
        sink = sink._replace(rays=rays._replace(alive=None))
    slice_ = lambda j, a: jax.lax.dynamic_slice_in_dim(a, j * chunk, chunk)
    if inplace:
        split = None
        # into memory first: every read of the slots is then done before the children overwrite them
        read = lambda j, _, out: computed(lambda rs, j: jax.tree.map(lambda a: slice_(j, a), rs),
                                          out.rays._replace(alive=rays.alive), j)
    elif lazy:
        split = None
        read = lambda j, _, out: jax.tree.map(lambda a: slice_(j, a), rays)
    else:
        split = jax.tree.map(lambda a: a.reshape((chunks, chunk) + a.shape[1:]), rays)
        read = lambda j, r, out: r
    first = jax.tree.map(lambda a: a[:chunk], rays)

    def run(j, r):
        if not record:
            return (*fn(r), None)
        contrib, children, frame = fn(r)
        return contrib, _linked(children, j * chunk), LevelRecord(frame, r.sample, r.link, r.inv, r.alive)

    # what each chunk stacks: the children (unless placed) and the chunk's record
    shapes = jax.eval_shape(lambda r: (None if place else run(0, r)[1], run(0, r)[2]), first)

    def live(carry, j, x):
        acc, out = carry
        r = read(j, x, out)
        contrib, children, rec = run(j, r)
        acc = acc.map(lambda a, c: a.at[r.sample].add(c), contrib)
        if cut is not None and children is not None:
            children = cut(children, acc)
        return (acc, out if place is None else place(out, children)), (None if place else children, rec)

    def skip(carry, j, x):
        return carry, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

    def step(carry, xs):
        j, x = xs
        return jax.lax.cond(j * chunk < count, live, skip, carry, j, x)

    (radiance, sink), (out, rec) = jax.lax.scan(step, (radiance, sink), (jnp.arange(chunks), split))
    unchunk = lambda tree, cut=n: jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:])[:cut], tree)
    result = (radiance, sink) if place else (radiance, unchunk(out))
    # the record keeps the level's whole chunks (its shading runs in the same chunks: ``shade``)
    return (*result, unchunk(rec, None)) if record else result


@dataclass(frozen=True)
class Schedule:
    """How one batch's levels run: decided once, here (:func:`schedule`), from the plan and the
    batch's camera rays; :func:`trace` and its levels only read it."""

    n0: int  # the batch's camera rays
    capacity: int  # "wavefront": the most live rays a level keeps
    chunk: Optional[int]  # slots per chunk of a compacted level (``_chunked``); None: whole levels
    both: bool  # a ray can have two children (reflection and refraction, not sampled)
    lazy: bool  # each chunk reads its own rays and places its children (``plan.lazy``)
    # "one": the camera's level alone (max_depth 0, or nothing reflects or refracts);
    # "unrolled": the exact tree, its batches doubling per level; "while": the levels in a
    # ``lax.while_loop`` that ends when no ray is left alive (nothing differentiated);
    # "scan": the levels in a ``lax.scan`` of max_depth steps (reverse mode needs its length)
    levels: str

    @property
    def placed(self) -> int:
        """Children per parent that can become rays."""
        return 2 if self.both else 1

    def cap_after(self, cap: int) -> int:
        """Most live rays in the level after one of at most ``cap``."""
        if not self.both:
            return cap
        return 2 * cap if self.levels == "unrolled" else self.capacity

    def slots(self, cap: int) -> int:
        """Slots of a level of at most ``cap`` live rays: whole chunks when it is run in chunks,
        with room for one chunk's children beyond ``cap`` where the chunks place them (``_place``)."""
        if self.chunk is None or cap <= self.chunk:
            return cap
        return -(-(cap + (self.placed * self.chunk if self.lazy else 0)) // self.chunk) * self.chunk

    def chunked(self, n: int, first) -> bool:
        """Whether a level of ``n`` slots runs in chunks (``_chunked``); the camera's own level
        (``first`` True: its rays are all alive) runs whole."""
        return not (first is True or self.chunk is None or n <= self.chunk)

    def places(self, last: bool) -> bool:
        """Whether a chunked level's chunks place their children in the next level as they go
        (``_place``), rather than the whole level being compacted after it."""
        return self.lazy and not last

    def in_place(self, n: int, size: int) -> bool:
        """Whether a placing level's children go to its own slots (``_in_place``): one child per
        ray at most, so each chunk's children fit in the slots already read."""
        return not self.both and size == n and size % self.chunk == 0


def schedule(plan: Plan, n0: int) -> Schedule:
    """The :class:`Schedule` of a batch of ``n0`` camera rays."""
    # slots per wavefront level, from this batch's camera rays (a tile's or a shard's, not the image's)
    capacity = max(1, int(np.ceil(plan.capacity * n0)))
    chunk = plan.chunk or max(1024, -(-n0 // 16))
    both = plan.mirror and plan.refract and plan.branching != "sample"
    if plan.max_depth == 0 or not (plan.mirror or plan.refract):
        levels = "one"
    elif plan.branching == "tree" and both:
        levels = "unrolled"
    else:
        levels = "while" if plan.forward_only else "scan"
    return Schedule(n0, capacity, None if chunk < 0 else chunk, both, plan.lazy, levels)


def trace(plan: Plan, scene, mats: Materials, params, rays: Rays, key, eps, offset=0, record: bool = False):
    """Radiance of each camera sample (:class:`~jaxrt._math.V3` of ``(N0,)``) and the path weight
    dropped by capacity limits; with ``record``, also the levels as :class:`LevelRecord` blocks
    (a tuple; each block's arrays have a leading axis of levels), which :func:`shade` turns into
    the same radiance for any values of the parameters that move no ray.

    ``rays``: the camera batch, in sample order (``rays.sample == arange(N0)``).

    ``eps`` is the ray offset against self-intersection (a traced scalar, so scenes of
    different sizes share one compiled program). ``offset`` is the global index of the batch's first camera sample (for tiles and shards),
    so random choices depend only on the sample, not on how the image is split.

    Levels whose ray batches have the same size (all but the last, the camera's in the slots of
    a level, except in the exact tree) run as one loop, so compile time does not grow with
    ``max_depth``: a ``lax.while_loop`` that ends when no ray is left alive where nothing is differentiated
    (``plan.forward_only``), else a ``lax.scan`` over every level (reverse mode needs its length);
    the exact tree is unrolled, its batches doubling per level. Every level holds its live rays
    first and runs in chunks (``_chunked``), each placing its children in
    the next level as it goes (``_place``): a level's cost follows the rays still alive. Which
    of these a batch does is its :class:`Schedule`, decided in :func:`schedule`.
    """
    n0 = rays.alive.shape[0]
    blank = jnp.zeros((n0,), rays.o.dtype)
    radiance = V3(blank, blank, blank)
    dropped = jnp.zeros((), rays.o.dtype)
    sched = schedule(plan, n0)  # every choice of how the levels run
    zero = tangent_zero(params)
    cut = None
    if plan.rounds_away and not record:
        bound = _materials.bound(plan, scene, mats, params)
        cut = lambda br, radiance: _audible(br, radiance, bound)

    def level(rays, cap, radiance, depth, key, last, first=False, room=0):
        """One level; ``first``: the camera's (no offset from the origin: True, False, or traced
        where the camera's level runs in the loop with the others); ``room``: the fewest slots
        of the next level (the loop's, where the camera's rays outnumber a level's capacity)."""
        def tmin(e):
            return 0.0 if first is True else e if first is False else select(first, jnp.zeros_like(e), e)

        body = lambda s, m, p, r, e, k: _level(plan, s, m, p, r, tmin(e), e,
                                                plan.max_depth if last else 0, k, record, offset)
        run = lambda r: jax.checkpoint(body, policy=_KEEP_SEARCH)(scene, mats, params, r, eps, jax.random.fold_in(key, depth))
        n = rays.alive.shape[0]
        nxt = sched.cap_after(cap)
        size = max(sched.slots(nxt), room)
        pick = lambda br: _pick(plan, br, jax.random.fold_in(key, 1_000_003 + depth), offset)
        if sched.chunked(n, first):
            # the scan's carry, differentiable after its first live chunk anyway: instantiated,
            # the scan is linearized once
            placed = sched.places(last)
            sink = (_in_place(rays) if sched.in_place(n, size) else _sink(rays, size)) if placed else None
            radiance, out, *rec = _chunked(run, rays, sched.chunk, radiance.map(lambda r: r + zero),
                                           (lambda s, br: _place(s, pick(br), nxt)) if placed else None,
                                           sink, sched.lazy, record, cut)
            rec = rec[0] if record else None
            if placed:
                return _filled(out, nxt), radiance, out.dropped, rec
            children = out
        else:
            contrib, children, *frame = run(rays)
            rec = LevelRecord(frame[0], rays.sample, rays.link, rays.inv, rays.alive) if record else None
            children = _linked(children, 0) if record else children
            # the camera batch is in sample order (``rays.sample == arange``): a plain add, no scatter
            radiance = radiance + contrib if first is True else radiance.map(lambda r, c: r.at[rays.sample].add(c), contrib)
            if cut is not None and children is not None:
                children = cut(children, radiance)
        if last:
            return None, radiance, jnp.zeros((), radiance.dtype), rec
        rays, lost = _compact(pick(children), nxt, size)
        return rays, radiance, lost, rec

    if record:  # every ray says where it came from (``Rays.link``): the camera's from nowhere
        rays = rays._replace(link=jnp.zeros((n0,), jnp.int32),
                             inv=jnp.ones((n0,), rays.o.dtype) if _samples(plan) else None)
    stack = lambda r: jax.tree.map(lambda a: a[None], r)  # one level as a block
    done = lambda radiance, dropped, blocks: (radiance, dropped, tuple(blocks)) if record else (radiance, dropped)
    if sched.levels == "one":
        _, radiance, _, rec = level(rays, n0, radiance, 0, key, True, first=True)
        return done(radiance, dropped, [stack(rec)] if record else ())
    if sched.levels == "unrolled":  # batches doubling per level
        rays, radiance, lost, rec = level(rays, n0, radiance, 0, key, False, first=True)
        cap, dropped, blocks = sched.cap_after(n0), dropped + lost, [rec]
        for depth in range(1, plan.max_depth):
            rays, radiance, lost, rec = level(rays, cap, radiance, depth, key, False)
            cap, dropped = sched.cap_after(cap), dropped + lost
            blocks.append(rec)
        _, radiance, _, rec = level(rays, cap, radiance, plan.max_depth, key, True)
        return done(radiance, dropped, [stack(b) for b in blocks + [rec]] if record else ())
    # The camera's level runs in the loop with the levels after it (one copy of the level's
    # code to compile, not two: the compile time of the bundled scene's gradient 10.3 -> 7.2 s,
    # the same run time), its rays in the slots of a level. The last level, which makes no
    # children, runs after the loop (in the loop, the children it would make and drop cost
    # 20-30% of the run time and saved no compile time).
    cap = sched.cap_after(n0)
    room = max(sched.slots(cap), n0)  # a wavefront capacity below 1 keeps fewer rays than the camera's
    rays = _pad(jax.tree.map(lambda a: jnp.broadcast_to(a, (n0,) + a.shape[1:]), rays), room)

    def next_level(depth, rays, radiance, dropped):
        rays, radiance, lost, rec = level(rays, cap, radiance, depth, key, False, first=depth == 0, room=room)
        return (rays, radiance, dropped + lost), rec

    if sched.levels == "while":
        # nothing differentiated: the levels stop when no ray is left alive (the live rays come
        # first, so ``alive[0]`` says whether there is one), and a max_depth far beyond the
        # scene's longest path costs nothing
        def more(carry):
            depth, rays = carry[0], carry[1]
            return (depth < plan.max_depth) & rays.alive[0]

        def step(carry):
            return carry[0] + 1, *next_level(*carry)[0]

        _, rays, radiance, dropped = jax.lax.while_loop(more, step, (jnp.int32(0), rays, radiance, dropped))
    else:
        rays, radiance = _differentiable_carry(plan, mats, zero, rays, radiance)

        def scan_step(carry, depth):
            return next_level(depth, *carry)

        (rays, radiance, dropped), recs = jax.lax.scan(scan_step, (rays, radiance, dropped), jnp.arange(plan.max_depth))
    _, radiance, _, rec = level(rays, cap, radiance, plan.max_depth, key, True)
    return done(radiance, dropped, [recs, stack(rec)] if record else ())


def _differentiable_carry(plan: Plan, mats: Materials, zero, rays: Rays, radiance: V3):
    """The loop over levels' carry, given the camera's rays, with the tangents it will have after
    one level anyway.

    ``lax.scan`` finds which carries have a nonzero tangent by a fixed point: a carry that
    enters with a symbolic-zero tangent and leaves the body with a nonzero one makes it
    linearize the whole level program again (everything nested in it included). The camera's
    rays and the zero radiance have no tangent; after one level the radiance has one (the
    shading), the path weights have the tangents of the materials' ``rho_r``, ``rho_t`` and
    ``eta`` (Fresnel), and the origins and directions move wherever a refracting material's
    ``eta`` is differentiated (refraction bends the rays it makes). Each is made differentiable
    here with :func:`~jaxrt._math.tangent_zero` (exact zeros), so the level program is
    linearized once. ``zero``: ``tangent_zero`` of all the parameters. Where only the local
    terms' parameters are differentiated, the weights and the geometry keep their symbolic-zero
    tangents and the program computes no derivative of them.
    """
    radiance = radiance.map(lambda r: r + zero)
    textured = [a for t, a in zip(plan.textures, mats.textures) if t.field in ("rho_r", "rho_t")]
    weights = tangent_zero([mats.rho_r, mats.rho_t] + textured + ([mats.eta] if plan.uses_fresnel else []))
    rays = rays._replace(w=rays.w.map(lambda a: a + weights))
    bends = np.flatnonzero(plan.can_refract) if plan.refract else np.zeros((0,), int)
    if bends.size:
        moved = tangent_zero([mats.eta[int(i)] for i in bends])
        rays = rays._replace(o=rays.o.map(lambda a: a + moved), d=rays.d.map(lambda a: a + moved))
    return rays, radiance


def _pad(rays: Rays, size: int) -> Rays:
    """Append dead rays up to ``size``."""
    n = rays.alive.shape[0]
    if n >= size:
        return rays
    pad = lambda a: jnp.concatenate([a, jnp.zeros((size - n,) + a.shape[1:], a.dtype)])
    return jax.tree.map(pad, rays)


def shade(plan: Plan, scene, mats: Materials, params, blocks: tuple, n0: int) -> V3:
    """Radiance of each camera sample (:class:`~jaxrt._math.V3` of ``(n0,)``) from a recorded
    trace (``trace(..., record=True)``'s blocks): every level's local terms and child weights
    (:func:`_shade_level`, the same code the one-pass render runs) from its :class:`Frame`, the
    path weights carried from each level to the next through the rays' ``link``, no ray
    intersected. Equal to the render for any values of the parameters that move no ray, where the
    trace was planned with them (``plan``).

    The camera's level is shaded whole, in sample order (no gather, no scatter); every level
    after it in the render's chunks, a chunk with no live ray skipped (``lax.cond``, as in
    :func:`_chunked`): a level costs what its live rays cost, in every AD mode."""
    dtype = blocks[0].frame.n.dtype
    blank = jnp.zeros((n0,), dtype) + tangent_zero(params)
    acc = V3(blank, blank, blank)
    branches = plan.max_depth > 0 and (plan.mirror or plan.refract)
    k = max(1, int(plan.mirror) + int(plan.refract))
    chunk = schedule(plan, n0).chunk

    def interleave(ws, size):  # the children's weights as the next level's links read them
        flat = V3(*(jnp.stack([getattr(b, c) for b in ws], axis=1).reshape(-1) for c in "xyz"))
        return flat.map(lambda a: jnp.pad(a, (0, size * k - a.shape[0])))

    # the path weights' tangents, where a parameter of the weights is differentiated (as in
    # ``_differentiable_carry``): elsewhere they stay symbolic zeros, and no derivative of a
    # weight is computed
    textured = [a for t, a in zip(plan.textures, mats.textures) if t.field in ("rho_r", "rho_t")]
    weighted = tangent_zero([mats.rho_r, mats.rho_t] + textured + ([mats.eta] if plan.uses_fresnel else []))

    def camera(acc, rec: LevelRecord, children: bool):
        rec = jax.tree.map(lambda a: a[:n0], rec)  # the camera's rays, in sample order
        one = jnp.ones((n0,), dtype)
        contrib, ws = _shade_level(plan, scene, mats, params, rec.frame, V3(one, one, one), rec.alive, children)
        return acc + contrib, ws

    def level(acc, prev, rec: LevelRecord, children: bool):
        n = rec.alive.shape[0]
        size = n if chunk is None or n <= chunk or n % chunk else chunk
        count = jnp.sum(rec.alive.astype(jnp.int32))
        out = None
        if children:
            zero = jnp.zeros((n * k,), dtype) + weighted
            out = V3(zero, zero, zero)

        def live(carry, j):
            acc, out = carry
            r = jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, j * size, size), rec)
            w = prev.map(lambda a: a[r.link])
            if r.inv is not None:
                w = w * r.inv
            contrib, ws = _shade_level(plan, scene, mats, params, r.frame, w, r.alive, children)
            acc = acc.map(lambda a, c: a.at[r.sample].add(c), contrib)
            if ws is not None:
                out = out.map(lambda o, b: jax.lax.dynamic_update_slice_in_dim(o, b, j * size * k, 0),
                              interleave(ws, size))
            return acc, out

        def step(carry, j):
            return jax.lax.cond(j * size < count, live, lambda c, j: c, carry, j), None

        (acc, out), _ = jax.lax.scan(step, (acc, out), jnp.arange(n // size))
        return acc, (out if children else prev)

    prev = None  # the previous level's candidate children's weights, interleaved (``Rays.link``)
    for b, block in enumerate(blocks):
        children = branches and b < len(blocks) - 1
        if prev is None:  # the camera's level comes first
            acc, ws = camera(acc, jax.tree.map(lambda a: a[0], block), children)
            if ws is None:
                continue
            prev = interleave(ws, block.alive.shape[1]).map(lambda a: a + weighted)
            block = jax.tree.map(lambda a: a[1:], block)
            if block.alive.shape[0] == 0:
                continue
        if block.alive.shape[0] == 1:
            acc, prev = level(acc, prev, jax.tree.map(lambda a: a[0], block), children)
            continue

        def scan_step(carry, rec):
            return level(*carry, rec, children), None

        (acc, prev), _ = jax.lax.scan(scan_step, (acc, prev), block)
    return acc
