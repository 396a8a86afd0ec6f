"""A bounding volume hierarchy over patches: built once on the host (numpy) when the scene
loads, walked inside the compiled render (JAX).

**Build.** Binned SAH (pbrt-v4's ``BVHAggregate::buildRecursive``: 12 centroid bins per axis,
split cost ``area(L) n(L) + area(R) n(R)``), done breadth first: all nodes of a level are split
at once with array operations over that level's patches, so a level costs a few passes over
the patches and there is no per-patch or per-node Python loop (about 10 s of CPU and 1.6 GB for
1.3M triangles). Nodes are split down to single patches. A node whose centroids the bins
cannot separate is split at its middle; nodes of at most ``SMALL`` patches, and all nodes below
the depth that keeps the tree within ``STACK`` levels, are halved along their longest
centroid axis. Boxes are padded outward by ``PAD`` relative to their size and position, so
neither the slab test's rounding nor a float32 copy of the scene loses a hit that
Moller-Trumbore finds.

**Layout** (Aila and Laine's): one row per inner node holds both children, so one gather
fetches everything a traversal step needs. A child is an inner node (its box) or a single
patch (``v0, e1, e2`` and a quad flag, stored inline: the patch is tested where a box would
be). Rows are in depth-first order.

**Query.** Rays are traversed side by side in ``W`` lanes with ``lax.while_loop``; a lane whose
ray is done writes its answer and takes the next waiting ray, so the long traversals of a few
(grazing) rays do not keep the whole batch waiting. Each lane has a stack of ``STACK`` entries.
A step visits one inner node: its patch children are intersected (Moller-Trumbore, as in the
brute-force search; among equal ``t`` the lower patch index wins, as there), its box children
are slab-tested against ``(tmin, t_best)``; of two boxes hit the nearer (by entry distance) is
visited next and the other pushed with its entry distance, and a popped node whose entry is
already beyond ``t_best`` is dropped. The any-hit query (shadow rays) stops a ray at its first
hit in ``(tmin, tmax)``.
"""

from __future__ import annotations

import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._tricks import materialize_by

BINS = 12
SMALL = 4  # nodes of at most this many patches are halved along their longest axis (SAH buys little)
PAD = 2.0 ** -18  # relative box padding, ~32 float32 ulps
ROW = 12  # floats per child in a node row: box (lo, hi) or patch (v0, e1, e2, quad flag)
STACK = 64  # the deepest tree built (levels): the traversal stack's size
LANES_CPU = 1024  # rays in flight per traversal on CPU (measured: 256-1024 best, 8192 is 1.6x slower); elsewhere all


class BVH(eqx.Module):
    """Flat arrays of a binary BVH with single-patch leaves, in the layout the traversal reads.

    Row ``n`` of ``node`` is inner node ``n`` (the root is 0): for ``k = 0, 1`` the columns
    ``12 k .. 12 k + 11`` describe child ``k``: when ``child[n, k] >= 0`` it is that inner node
    and the columns start with its box ``lo, hi``; when ``child[n, k] = -1 - p`` it is patch
    ``p`` and the columns hold its ``v0, e1, e2`` and a quad flag (1.0 for a quad). A patch
    child of zeros is degenerate and never hit (it pads a one-patch tree). The tree has at
    most ``STACK`` levels, so the shapes depend on the patch count alone (scenes with the same
    shapes stack for ``render_batch``).
    """

    node: Float[Array, "I 24"]
    child: Int[Array, "I 2"]
    root_box: Float[Array, "6"]
    quads: bool = eqx.field(static=True)  # whether any patch is a quad

    @property
    def inner(self) -> int:
        return int(np.shape(self.child)[0])


# ----------------------------------------------------------------------------------------------
# build (host, numpy)


class _Progress:
    """A tqdm bar on stderr (levels built, the share of patches already in leaves), shown only
    once the build has taken more than ``after`` seconds."""

    def __init__(self, total: int, desc: str, after: float = 1.0):
        self.total, self.desc, self.after = total, desc, after
        self.t0, self.levels, self.placed, self.bar = time.perf_counter(), 0, 0, None

    def update(self, placed: int):
        self.levels += 1
        self.placed += placed
        if self.bar is None and time.perf_counter() - self.t0 > self.after:
            from tqdm import tqdm

            self.bar = tqdm(desc=self.desc, unit="level", file=sys.stderr, leave=False, initial=self.levels - 1)
        if self.bar is not None:
            self.bar.set_postfix_str(f"{self.placed / self.total:.0%} of {self.total:,} patches in leaves", refresh=False)
            self.bar.update(1)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _segments(start, count):
    """Positions covered by the ranges ``[start, start + count)`` and the range of each position."""
    total = int(count.sum())
    seg = np.repeat(np.arange(len(count)), count)
    offs = np.cumsum(count) - count
    pos = np.arange(total) - offs[seg] + start[seg]
    return pos, seg, offs


def _area(lo, hi):
    e = np.maximum(hi - lo, 0.0)
    return e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0]


def _split_level(start, count, order, plo, phi, cen, bins, median=False):
    """For the nodes ``[start, start + count)`` of one level (each with more than a leaf's worth of
    patches): reorder ``order`` in place so each node's left child comes first; return the left
    counts. ``median``: split each node in half along its longest centroid axis instead (keeps
    the depth logarithmic)."""
    m = len(count)
    pos, seg, offs = _segments(start, count)
    tri = order[pos]
    c = cen[tri]
    cmin = np.minimum.reduceat(c, offs, axis=0)
    cmax = np.maximum.reduceat(c, offs, axis=0)
    ext = cmax - cmin
    if median:
        axis = np.argmax(ext, axis=1)
        srt = np.lexsort((c[np.arange(len(pos)), axis[seg]], seg))
        half = count // 2
        order[pos] = tri[srt]
        return half
    scale = np.divide(bins * (1 - 1e-9), ext, out=np.zeros_like(ext), where=ext > 0)
    b = np.clip(((c - cmin[seg]) * scale[seg]).astype(np.int64), 0, bins - 1)  # (P, 3)
    best_cost = np.full(m, np.inf)
    best_axis = np.zeros(m, np.int64)
    best_bin = np.zeros(m, np.int64)
    tlo, thi = plo[tri], phi[tri]
    for a in range(3):
        key = seg * bins + b[:, a]
        n = np.bincount(key, minlength=m * bins).reshape(m, bins)
        lo = np.full((3, m * bins), np.inf, tlo.dtype)
        hi = np.full((3, m * bins), -np.inf, thi.dtype)
        for k in range(3):
            np.minimum.at(lo[k], key, tlo[:, k])
            np.maximum.at(hi[k], key, thi[:, k])
        lo = lo.T.reshape(m, bins, 3)
        hi = hi.T.reshape(m, bins, 3)
        left_n = np.cumsum(n, axis=1)[:, :-1]
        right_n = np.cumsum(n[:, ::-1], axis=1)[:, ::-1][:, 1:]
        left_a = _area(np.minimum.accumulate(lo, axis=1), np.maximum.accumulate(hi, axis=1))[:, :-1]
        rlo = np.minimum.accumulate(lo[:, ::-1], axis=1)[:, ::-1]
        rhi = np.maximum.accumulate(hi[:, ::-1], axis=1)[:, ::-1]
        right_a = _area(rlo, rhi)[:, 1:]
        with np.errstate(invalid="ignore"):
            cost = left_a * left_n + right_a * right_n
        cost = np.where((left_n > 0) & (right_n > 0), cost, np.inf)
        i = np.argmin(cost, axis=1)
        ci = cost[np.arange(m), i]
        better = ci < best_cost
        best_cost = np.where(better, ci, best_cost)
        best_axis = np.where(better, a, best_axis)
        best_bin = np.where(better, i, best_bin)
    rank = np.arange(len(pos)) - offs[seg]
    sah = np.isfinite(best_cost)
    left = np.where(sah[seg], b[np.arange(len(pos)), best_axis[seg]] <= best_bin[seg], rank < (count // 2)[seg])
    cl = np.cumsum(left)
    before = (cl - left)[offs]  # lefts before each segment
    rank_l = cl - left - before[seg]
    n_left = np.add.reduceat(left.astype(np.int64), offs)
    newpos = start[seg] + np.where(left, rank_l, n_left[seg] + rank - rank_l)
    order[newpos] = tri
    return n_left


def build_boxes(plo, phi, leaf_size: int = 1, bins: int = BINS, progress: bool = True):
    """Binary BVH over boxes ``[plo, phi]`` (``(T, 3)`` each), leaves of at most ``leaf_size``.

    Returns ``(order, lo, hi, first, count, levels)`` over the nodes in breadth-first order (root
    0, children of an inner node ``first[n], first[n] + 1``, a leaf holds
    ``order[first[n] : first[n] + count[n]]``, ``count == 0`` for inner nodes; ``lo, hi``
    padded) and the number of nodes per level.
    """
    plo = np.asarray(plo, np.float64)
    phi = np.asarray(phi, np.float64)
    t = len(plo)
    if t == 0:
        raise ValueError("a BVH needs at least one patch")
    # the split decisions only need float32 (the boxes stored are float64): half the memory traffic.
    # Coordinates beyond float32 become infinite there: those nodes are halved, which is still correct.
    with np.errstate(over="ignore"):
        cen, blo, bhi = (x.astype(np.float32) for x in (0.5 * plo + 0.5 * phi, plo, phi))
    order = np.arange(t, dtype=np.int64)
    firsts, counts, ns = [], [], []
    start, count = np.zeros(1, np.int64), np.array([t], np.int64)
    next_id, depth = 1, 0
    bar = _Progress(t, "building BVH") if progress else None
    # SAH down to this level, then halving: at most STACK levels in all
    sah_levels = STACK - 1 - int(np.ceil(np.log2(t)))
    while len(count):
        depth += 1
        split = count > leaf_size
        first = np.where(split, 0, start)
        if split.any():
            s, c = start[split], count[split]
            n_left = np.empty(len(s), np.int64)
            sah = c > SMALL if depth <= sah_levels else np.zeros(len(c), bool)
            for sel, median in ((sah, False), (~sah, True)):
                if sel.any():
                    with np.errstate(invalid="ignore", over="ignore"):
                        n_left[sel] = _split_level(s[sel], c[sel], order, blo, bhi, cen, bins, median=median)
            k = np.arange(len(s))
            first[split] = next_id + 2 * k
            next_id += 2 * len(s)
            start = np.stack([s, s + n_left], 1).ravel()
            count_next = np.stack([n_left, c - n_left], 1).ravel()
        else:
            start, count_next = np.zeros(0, np.int64), np.zeros(0, np.int64)
        firsts.append(first)
        counts.append(np.where(split, 0, count))
        ns.append(len(count))
        if bar is not None:
            bar.update(int(count[~split].sum()))
        count = count_next
    if bar is not None:
        bar.close()
    first = np.concatenate(firsts)
    count = np.concatenate(counts)
    lo, hi = _node_bounds(first, count, order, plo, phi, ns)
    return order, lo, hi, first.astype(np.int32), count.astype(np.int32), np.array(ns)


def _node_bounds(first, count, order, plo, phi, level_sizes):
    """Leaf boxes from their patches, inner boxes from their children (bottom up), padded."""
    n = len(first)
    lo = np.empty((n, 3))
    hi = np.empty((n, 3))
    leaf = count > 0
    ids = np.flatnonzero(leaf)
    pos, seg, offs = _segments(first[ids], count[ids])
    tri = order[pos]
    lo[ids] = np.minimum.reduceat(plo[tri], offs, axis=0)
    hi[ids] = np.maximum.reduceat(phi[tri], offs, axis=0)
    ends = np.cumsum(level_sizes)
    for e, size in zip(ends[::-1], level_sizes[::-1]):
        ids = np.arange(e - size, e)
        ids = ids[~leaf[ids]]
        c = first[ids]
        lo[ids] = np.minimum(lo[c], lo[c + 1])
        hi[ids] = np.maximum(hi[c], hi[c + 1])
    with np.errstate(over="ignore"):  # coordinates near the float64 limit: an infinite box, still correct
        pad = PAD * (np.maximum(np.abs(lo), np.abs(hi)).max(1, keepdims=True) + (hi - lo).max(1, keepdims=True))
    return lo - pad, hi + pad


def _preorder(first, leaf, levels):
    """Depth-first (pre-order, first child first) index of each inner node among the inner nodes."""
    n = len(first)
    ends = np.cumsum(levels)
    spans = list(zip(ends - levels, ends))
    size = (~leaf).astype(np.int64)  # inner nodes in each subtree
    for a, b in reversed(spans):
        ids = np.arange(a, b)
        ids = ids[~leaf[ids]]
        c = first[ids]
        size[ids] = 1 + size[c] + size[c + 1]
    pre = np.zeros(n, np.int64)
    for a, b in spans:
        ids = np.arange(a, b)
        ids = ids[~leaf[ids]]
        c = first[ids]
        pre[c] = pre[ids] + 1
        pre[c + 1] = pre[ids] + 1 + size[c]
    return pre


def from_patches(v0, e1, e2, quad, bins: int = BINS, progress: bool = True) -> BVH:
    """The BVH (numpy arrays) of patches ``v0 + u e1 + v e2`` (``(T, 3)`` each; quads where ``quad``)."""
    v0, e1, e2 = (np.asarray(a, np.float64) for a in (v0, e1, e2))
    quad = np.asarray(quad, bool)
    a, b, c = v0, v0 + e1, v0 + e2
    plo = np.minimum(np.minimum(a, b), c)
    phi = np.maximum(np.maximum(a, b), c)
    if quad.any():
        q = v0 + e1 + e2
        plo = np.where(quad[:, None], np.minimum(plo, q), plo)
        phi = np.where(quad[:, None], np.maximum(phi, q), phi)
    order, lo, hi, first, count, levels = build_boxes(plo, phi, 1, bins, progress)
    depth = len(levels)
    patch = np.concatenate([v0, e1, e2, quad[:, None].astype(np.float64), np.zeros((len(v0), 2))], 1)
    leaf = count > 0
    inner = np.flatnonzero(~leaf)
    inner_id = _preorder(first, leaf, levels)  # depth-first rows: a descent reads nearby memory
    if len(inner) == 0:  # one patch: a root whose second child is a degenerate (all-zero) patch
        p = order[0]
        node = np.concatenate([patch[p], np.zeros(ROW)])[None]
        return BVH(node, np.array([[-1 - p, -1]], np.int32), np.concatenate([lo[0], hi[0]]), bool(quad.any()))
    node = np.zeros((len(inner), 2 * ROW))
    child = np.zeros((len(inner), 2), np.int64)
    row = inner_id[inner]
    for k in range(2):
        c = first[inner] + k
        is_leaf = leaf[c]
        p = order[np.where(is_leaf, first[c], 0)]
        child[row, k] = np.where(is_leaf, -1 - p, inner_id[c])
        box = np.concatenate([lo[c], hi[c], np.zeros((len(c), ROW - 6))], 1)
        node[row, ROW * k:ROW * (k + 1)] = np.where(is_leaf[:, None], patch[p], box)
    assert depth <= STACK, depth
    return BVH(node, child.astype(np.int32), np.concatenate([lo[0], hi[0]]), bool(quad.any()))


# ----------------------------------------------------------------------------------------------
# query (inside jit)


def _slab(lo, hi, o, inv, t0, t1):
    """Entry distance and whether the box ``[lo, hi]`` meets each ray's ``[t0, t1]``
    (conservatively: a few ulps wide). Vectors are tuples of component arrays."""
    ent, tf = None, t1
    for k in range(3):
        a = (lo[k] - o[k]) * inv[k]
        b = (hi[k] - o[k]) * inv[k]
        ent = jnp.minimum(a, b) if ent is None else jnp.maximum(ent, jnp.minimum(a, b))
        tf = jnp.minimum(tf, jnp.maximum(a, b))
    eps = 4 * jnp.finfo(ent.dtype).eps
    ent = ent - eps * jnp.abs(ent)
    return ent, jnp.maximum(ent, t0) <= tf + eps * jnp.abs(tf)


def _inverse(d):
    """``1 / d`` with zero components replaced by a huge number of either sign (no inf * 0)."""
    tiny = jnp.finfo(d.dtype).tiny ** 0.5
    return 1.0 / jnp.where(jnp.abs(d) < tiny, jnp.where(d < 0, -tiny, tiny), d)


def lanes_for(n: int) -> int:
    """Rays traversed side by side for a batch of ``n``."""
    return n if jax.default_backend() != "cpu" else min(n, LANES_CPU)


def query(bvh: BVH, hit_fn, o, d, tmin, tmax, any_hit: bool = False, lanes: int | None = None):
    """Walk the BVH for rays ``o + t d`` (``(N, 3)`` each) for patches with ``tmin < t < tmax``
    (``tmin``, ``tmax``: scalars or ``(N,)``).

    ``hit_fn(cols, o, d, tmin)`` intersects patches given as 10 column arrays (``v0, e1, e2``
    components and the quad flag, each ``(W,)``) with the rays (component tuples): ``t``
    where hit beyond ``tmin``, ``inf`` elsewhere. Returns ``(t, patch, steps)``: the nearest hit
    (``tmax`` and -1 where none) or, with ``any_hit``, some hit in the segment (the search
    stops there); ``steps`` counts each ray's traversal steps.
    """
    n = o.shape[0]
    dtype = o.dtype
    s = STACK
    w = lanes_for(n) if lanes is None else int(min(lanes, n))
    lane = jnp.arange(w)
    tmin = jnp.broadcast_to(jnp.asarray(tmin, dtype), (n,))
    tmax = jnp.broadcast_to(jnp.asarray(tmax, dtype), (n,))
    rays = jnp.concatenate([o, d, _inverse(d), tmin[:, None], tmax[:, None]], 1)  # one gather per refill
    rb = bvh.root_box
    rlo, rhi = (rb[0], rb[1], rb[2]), (rb[3], rb[4], rb[5])

    def start(rid):
        r = rays[jnp.minimum(rid, n - 1)]
        ent, hit = _slab(rlo, rhi, (r[:, 0], r[:, 1], r[:, 2]), (r[:, 6], r[:, 7], r[:, 8]), r[:, 9], r[:, 10])
        return r, ent, hit

    r, ent, hit = start(lane)
    init = dict(rid=lane.astype(jnp.int32), r=r, node=jnp.zeros((w,), jnp.int32), ent=ent, live=hit,
                sp=jnp.zeros((w,), jnp.int32), stack=jnp.zeros((w, s), jnp.int32), dstack=jnp.zeros((w, s), dtype),
                t=r[:, 10], i=jnp.full((w,), -1, jnp.int32), steps=jnp.zeros((w,), jnp.int32), next=jnp.int32(w),
                out_t=tmax, out_i=jnp.full((n,), -1, jnp.int32), out_s=jnp.zeros((n,), jnp.int32))

    def step(st):
        node, sp, stack, dstack, t, i, live, r = (st[k] for k in ("node", "sp", "stack", "dstack", "t", "i", "live", "r"))
        oc, dc, ic = ((r[:, j], r[:, j + 1], r[:, j + 2]) for j in (0, 3, 6))
        tlo = r[:, 9]
        proc = live & (st["ent"] <= t)  # a node popped after a nearer hit was found is dropped
        row = bvh.node[node]
        ch = bvh.child[node]
        cols = [tuple(row[:, ROW * k + j] for j in range(10)) for k in range(2)]
        # patch children
        tt = [jnp.where(ch[:, k] < 0, hit_fn(cols[k], oc, dc, tlo), jnp.inf) for k in range(2)]
        pid = [-1 - ch[:, k] for k in range(2)]
        take1 = (tt[1] < tt[0]) | ((tt[1] == tt[0]) & (pid[1] < pid[0]))
        bt = jnp.where(take1, tt[1], tt[0])
        bp = jnp.where(take1, pid[1], pid[0])
        better = proc & (bt < jnp.inf) & ((bt < t) | ((bt == t) & (bp < i)))
        t = jnp.where(better, bt, t)
        i = jnp.where(better, bp, i)
        # box children
        e, h = [], []
        for k in range(2):
            ek, hk = _slab(cols[k][0:3], cols[k][3:6], oc, ic, tlo, t)
            e.append(ek)
            h.append(hk & proc & (ch[:, k] >= 0))
        # computed once: XLA would fuse the box and patch tests into each of their consumers
        t, i, better, e0, h0, e1, h1 = materialize_by((t, i, better, e[0], h[0], e[1], h[1]), st["next"])
        both = h0 & h1
        pick0 = jnp.where(both, e0 <= e1, h0)
        go = jnp.where(pick0, ch[:, 0], ch[:, 1])
        go_e = jnp.where(pick0, e0, e1)
        far = jnp.where(pick0, ch[:, 1], ch[:, 0])
        e_far = jnp.where(pick0, e1, e0)
        slot = jnp.where(both, sp, s - 1)  # slot s-1 is never read: a harmless write when not pushing
        stack = stack.at[lane, slot].set(far, unique_indices=True)
        dstack = dstack.at[lane, slot].set(e_far, unique_indices=True)
        sp = sp + both
        descend = h0 | h1
        top = jnp.maximum(sp - 1, 0)
        node = jnp.where(descend, go, stack[lane, top])
        ent = jnp.where(descend, go_e, dstack[lane, top])
        steps = st["steps"] + live
        live = live & (descend | (sp > 0))
        if any_hit:
            live = live & ~better
        sp = jnp.where(descend, sp, top)
        return dict(st, node=node, ent=ent, sp=sp, stack=stack, dstack=dstack, t=t, i=i, live=live, steps=steps)

    def refill(st):
        """Lanes whose ray is done write its answer and take the next waiting ray."""
        free = ~st["live"]
        idx = jnp.where(free & (st["rid"] < n), st["rid"], n)
        out = {k: st[k].at[idx].set(st[v], mode="drop", unique_indices=True)
               for k, v in (("out_t", "t"), ("out_i", "i"), ("out_s", "steps"))}
        rid = jnp.where(free, st["next"] + jnp.cumsum(free) - 1, st["rid"]).astype(jnp.int32)
        r, ent, hit = start(rid)
        new = free & (rid < n)
        sel = lambda a, b: jnp.where(new.reshape(new.shape + (1,) * (a.ndim - 1)), a, b)
        return dict(st, **out, rid=jnp.where(free & ~new, n, rid), r=sel(r, st["r"]),
                    node=jnp.where(free, 0, st["node"]), ent=sel(ent, st["ent"]), live=jnp.where(free, new & hit, st["live"]),
                    sp=jnp.where(free, 0, st["sp"]), t=sel(r[:, 10], st["t"]), i=jnp.where(free, -1, st["i"]),
                    steps=jnp.where(free, 0, st["steps"]),
                    next=jnp.minimum(st["next"] + jnp.sum(free).astype(jnp.int32), n))

    def cond(st):
        return jnp.any(st["live"]) | (st["next"] < n) | jnp.any(st["rid"] < n)

    st = jax.lax.while_loop(cond, lambda st: refill(step(st)), init)
    return st["out_t"], st["out_i"], st["out_s"]
