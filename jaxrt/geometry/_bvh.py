"""A bounding volume hierarchy over patches: built once on the host (numpy), walked inside the
compiled render (JAX).

**Build.** Binned SAH (pbrt-v4's ``BVHAggregate::buildRecursive``, 12 bins per axis, split cost
``area(L) n(L) + area(R) n(R)``), done breadth first: every node of a level is split at once
with array operations over all of that level's patches, so a level costs a few passes over the
patches and there is no per-patch (or per-node) Python loop. A node with at most ``leaf_size``
patches becomes a leaf (the traversal tests a leaf's ``leaf_size`` slots in one step, so a
fuller leaf costs nothing more); a node whose centroids cannot be separated by the bins is split
at its middle. The two children of a node are stored next to each other, the patches are
reordered so every leaf holds a contiguous range, and each box is padded outward by a few float
ulps (relative to its size and position) so that rounding in the slab test or in a float32
copy of the scene never loses a hit Moller-Trumbore would find.

**Query.** One ray at a time (vmapped): ``lax.while_loop`` with a fixed-size stack of deferred
nodes (the stack needs at most the tree's depth). The current node is an inner node whose box
the ray meets, or a leaf. For an inner node both children's boxes are slab-tested against the
open interval ``(tmin, t_best)``; the nearer child (by entry distance) is visited next and the
farther is pushed with its entry distance; a popped node whose entry distance is already beyond
``t_best`` is dropped. A leaf tests its patches with the same Moller-Trumbore as the brute-force
search, and among equal ``t`` the lower patch index wins, as in the brute force, so both give
the same answer. The any-hit query stops at the first hit in ``(tmin, tmax)``.
"""

from __future__ import annotations

import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

LEAF_SIZE = 4
BINS = 12
PAD = 2.0 ** -18  # relative box padding: ~32 float32 ulps


class BVH(eqx.Module):
    """Flat arrays of a binary BVH in the layout the traversal reads (Aila and Laine's: an inner
    node holds its two children's boxes, so one gather fetches both).

    ``child[n, k] >= 0`` is an inner node; ``-1 - j`` is leaf ``j``, whose patches fill the
    slots ``j * leaf_size .. (j + 1) * leaf_size - 1`` of ``tri`` (``v0, e1, e2`` per row,
    plus a quad flag column where the scene has quads; unused slots are all-zero patches,
    which are degenerate and never hit) and ``prim`` (the patch index, -1 for unused slots).
    """

    box: Float[Array, "I 12"]  # child 0 lo, child 0 hi, child 1 lo, child 1 hi
    child: Int[Array, "I 2"]
    tri: Float[Array, "S C"]
    prim: Int[Array, " S"]
    root_box: Float[Array, "6"]
    root: int = eqx.field(static=True)  # 0 (an inner node) or -1 (the whole BVH is one leaf)
    depth: int = eqx.field(static=True)  # the longest root-to-leaf path, in nodes
    leaf_size: int = eqx.field(static=True)

    @property
    def inner(self) -> int:
        return int(np.shape(self.child)[0])


# ----------------------------------------------------------------------------------------------
# build (host, numpy)


class _Progress:
    """A tqdm bar on stderr that appears only once the work has taken more than ``after`` seconds."""

    def __init__(self, total: int, desc: str, after: float = 1.0):
        self.total, self.desc, self.after = total, desc, after
        self.t0, self.done, self.bar = time.perf_counter(), 0, None

    def update(self, n: int):
        self.done += n
        if self.bar is None and time.perf_counter() - self.t0 > self.after:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, desc=self.desc, unit="patch", file=sys.stderr, leave=False)
            self.bar.update(self.done)
        elif self.bar is not None:
            self.bar.update(n)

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


def _split_level(start, count, order, plo, phi, cen, bins):
    """For the nodes ``[start, start + count)`` of one level (each with more than a leaf's worth of
    patches): reorder ``order`` in place so each node's left child comes first; return the left
    counts."""
    m = len(count)
    pos, seg, offs = _segments(start, count)
    tri = order[pos]
    c = cen[tri]
    cmin = np.minimum.reduceat(c, offs, axis=0)
    cmax = np.maximum.reduceat(c, offs, axis=0)
    ext = cmax - cmin
    scale = np.divide(bins * (1 - 1e-9), ext, out=np.zeros_like(ext), where=ext > 0)
    b = np.clip(((c - cmin[seg]) * scale[seg]).astype(np.int64), 0, bins - 1)  # (P, 3)
    best_cost = np.full(m, np.inf)
    best_axis = np.zeros(m, np.int64)
    best_bin = np.zeros(m, np.int64)
    tlo, thi = plo[tri], phi[tri]
    for a in range(3):
        key = seg * bins + b[:, a]
        n = np.bincount(key, minlength=m * bins).reshape(m, bins)
        lo = np.full((3, m * bins), np.inf)
        hi = np.full((3, m * bins), -np.inf)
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


def build(v0, v1, v2, leaf_size: int = LEAF_SIZE, bins: int = BINS, progress: bool = True):
    """Build over the patches whose bounding boxes are ``min/max(v0, v1, v2)`` (all ``(T, 3)``;
    a quad passes its fourth corner folded into the boxes by the caller).

    Returns ``(order, lo, hi, first, count, depth)``: patch ``order[k]`` goes to slot ``k``.
    """
    plo = np.minimum(np.minimum(v0, v1), v2)
    phi = np.maximum(np.maximum(v0, v1), v2)
    return build_boxes(plo, phi, leaf_size, bins, progress)


def build_boxes(plo, phi, leaf_size: int = LEAF_SIZE, bins: int = BINS, progress: bool = True):
    """:func:`build` from per-patch boxes ``(T, 3)`` each."""
    plo = np.asarray(plo, np.float64)
    phi = np.asarray(phi, np.float64)
    t = len(plo)
    if t == 0:
        raise ValueError("a BVH needs at least one patch")
    cen = 0.5 * (plo + phi)
    order = np.arange(t, dtype=np.int64)
    firsts, counts, ns = [], [], []
    start, count = np.zeros(1, np.int64), np.array([t], np.int64)
    next_id, depth = 1, 0
    bar = _Progress(t, "building BVH") if progress else None
    while len(count):
        depth += 1
        split = count > leaf_size
        first = np.where(split, 0, start)
        if split.any():
            s, c = start[split], count[split]
            n_left = _split_level(s, c, order, plo, phi, cen, bins)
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
    return order, lo, hi, first.astype(np.int32), count.astype(np.int32), depth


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
    pad = PAD * (np.maximum(np.abs(lo), np.abs(hi)).max(1, keepdims=True) + (hi - lo).max(1, keepdims=True))
    return lo - pad, hi + pad




def from_patches(v0, e1, e2, quad, leaf_size: int = LEAF_SIZE, bins: int = BINS, progress: bool = True) -> BVH:
    """The BVH (numpy arrays) of patches ``v0 + u e1 + v e2`` (quads where ``quad``)."""
    v0, e1, e2 = (np.asarray(a, np.float64) for a in (v0, e1, e2))
    quad = np.asarray(quad, bool)
    a, b, c = v0, v0 + e1, v0 + e2
    plo = np.minimum(np.minimum(a, b), c)
    phi = np.maximum(np.maximum(a, b), c)
    if quad.any():
        q = v0 + e1 + e2
        plo = np.where(quad[:, None], np.minimum(plo, q), plo)
        phi = np.where(quad[:, None], np.maximum(phi, q), phi)
    order, lo, hi, first, count, depth = build_boxes(plo, phi, leaf_size, bins, progress)
    return _flatten(order, lo, hi, first, count, depth, leaf_size, v0, e1, e2, quad)


def _flatten(order, lo, hi, first, count, depth, leaf_size, v0, e1, e2, quad) -> BVH:
    leaf = count > 0
    inner_id = np.cumsum(~leaf) - 1
    leaf_id = np.cumsum(leaf) - 1
    ref = np.where(leaf, -1 - leaf_id, inner_id).astype(np.int32)
    inner = np.flatnonzero(~leaf)
    c = first[inner]
    child = np.stack([ref[c], ref[c + 1]], 1)
    box = np.concatenate([lo[c], hi[c], lo[c + 1], hi[c + 1]], 1)
    if len(inner) == 0:  # one leaf: a dummy inner row keeps the gathers valid
        child = np.zeros((1, 2), np.int32)
        box = np.zeros((1, 12))
    # leaf slots, each leaf's patches in ascending index order (ties then break like the brute force)
    leaves = np.flatnonzero(leaf)
    pos, seg, offs = _segments(first[leaves], count[leaves])
    tri = order[pos]
    srt = np.lexsort((tri, seg))
    tri, seg = tri[srt], seg[srt]
    slot = seg * leaf_size + (np.arange(len(pos)) - offs[seg])
    nslot = len(leaves) * leaf_size
    prim = np.full(nslot, -1, np.int32)
    prim[slot] = tri
    cols = [v0, e1, e2] + ([quad[:, None].astype(np.float64)] if quad.any() else [])
    rows = np.zeros((nslot, 3 * 3 + (1 if quad.any() else 0)))
    rows[slot] = np.concatenate(cols, 1)[tri]
    root_box = np.concatenate([lo[0], hi[0]])
    return BVH(box, child, rows, prim, root_box, int(ref[0]), int(depth), int(leaf_size))


# ----------------------------------------------------------------------------------------------
# query (inside jit)


def _slab(lo, hi, o, inv, t0, t1):
    """Entry distance and whether the box ``[lo, hi]`` meets the rays' intervals ``[t0, t1]``
    (conservatively: a few ulps wide). Components are separate arrays (x, y, z)."""
    tn, tf = t0, t1
    ent = None
    for k in range(3):
        a = (lo[k] - o[k]) * inv[k]
        b = (hi[k] - o[k]) * inv[k]
        near, farr = jnp.minimum(a, b), jnp.maximum(a, b)
        ent = near if ent is None else jnp.maximum(ent, near)
        tf = jnp.minimum(tf, farr)
    eps = 4 * jnp.finfo(ent.dtype).eps
    ent = ent - eps * jnp.abs(ent)
    ext = None
    return ent, jnp.maximum(ent, tn) <= tf + eps * jnp.abs(tf)


def _barrier(x, it):
    """Materialize ``x``: without it XLA fuses the box and patch tests into each of their several
    consumers and computes them several times per step. (XLA:CPU drops optimization barriers
    before fusion; a conditional's operands and results are always materialized.)"""
    return jax.lax.cond(it >= 0, lambda x: x, lambda x: jax.tree.map(jnp.zeros_like, x), x)


def _inverse(d):
    """``1 / d`` with zero components replaced by a huge number of either sign (no inf * 0)."""
    tiny = jnp.finfo(d.dtype).tiny ** 0.5
    return 1.0 / jnp.where(jnp.abs(d) < tiny, jnp.where(d < 0, -tiny, tiny), d)


def lanes_for(n: int) -> int:
    """How many rays are traversed side by side: rays that finish hand their lane to the next
    waiting ray, so a few long traversals do not keep the whole batch waiting."""
    return int(min(n, max(LANES_MIN, n // LANES_DIV)))


LANES_MIN, LANES_DIV = 1024, 16


def query(bvh: BVH, hit_fn, o, d, tmin, tmax, any_hit: bool = False, lanes: int | None = None):
    """Walk the BVH for rays ``o + t d`` (``(N, 3)`` each) looking for patches with
    ``tmin < t < tmax`` (``tmin``, ``tmax`` scalars or ``(N,)``).

    ``hit_fn(cols, o, d, tmin)`` gets a leaf's slots as ``C`` column arrays ``(W, L)`` (the
    rays as component tuples of ``(W, 1)`` arrays) and returns ``t`` ``(W, L)``, ``inf``
    where the slot's patch is not hit beyond ``tmin``. Returns ``(t, patch, steps)``: the
    nearest hit (``tmax``, -1 where none), or with ``any_hit`` a hit that blocks the segment,
    found with less work; ``steps`` is the number of traversal steps of each ray.

    ``W = lanes`` rays are in flight at once; a lane whose ray is done takes the next one.
    """
    n = o.shape[0]
    dtype = o.dtype
    L = bvh.leaf_size
    s = bvh.depth + 1
    w = lanes_for(n) if lanes is None else int(min(lanes, n))
    lane = jnp.arange(w)
    tmin = jnp.broadcast_to(jnp.asarray(tmin, dtype), (n,))
    tmax = jnp.broadcast_to(jnp.asarray(tmax, dtype), (n,))
    inv = _inverse(d)
    rays = jnp.concatenate([o, d, inv, tmin[:, None], tmax[:, None]], 1)  # (N, 11): one gather per refill
    rb = bvh.root_box
    rlo, rhi = tuple(rb[k] for k in range(3)), tuple(rb[3 + k] for k in range(3))

    def start(rid):
        """Lane state for rays ``rid`` (clipped; the caller masks lanes without a ray)."""
        r = rays[jnp.minimum(rid, n - 1)]
        oc, ic = tuple(r[:, k] for k in range(3)), tuple(r[:, 6 + k] for k in range(3))
        ent, hit = _slab(rlo, rhi, oc, ic, r[:, 9], r[:, 10])
        return r, jnp.full(rid.shape, bvh.root, jnp.int32), ent, hit

    r, node, ent, hit = start(lane)
    init = dict(rid=lane.astype(jnp.int32), r=r, node=node, ent=ent, live=hit, sp=jnp.zeros((w,), jnp.int32),
                stack=jnp.zeros((w, s), jnp.int32), dstack=jnp.zeros((w, s), dtype), t=r[:, 10],
                i=jnp.full((w,), -1, jnp.int32), steps=jnp.zeros((w,), jnp.int32), next=jnp.int32(w),
                out_t=tmax, out_i=jnp.full((n,), -1, jnp.int32), out_s=jnp.zeros((n,), jnp.int32))

    def cond(st):
        return jnp.any(st["live"]) | (st["next"] < n)

    def body(st):
        st = _step(st)
        # lanes whose ray is done: write it out and take the next ray
        done = ~st["live"] & (st["rid"] < n)
        idx = jnp.where(done, st["rid"], n)
        out_t = st["out_t"].at[idx].set(st["t"], mode="drop", unique_indices=True)
        out_i = st["out_i"].at[idx].set(st["i"], mode="drop", unique_indices=True)
        out_s = st["out_s"].at[idx].set(st["steps"], mode="drop", unique_indices=True)
        free = ~st["live"]
        k = jnp.cumsum(free) - 1
        rid = jnp.where(free, st["next"] + k, st["rid"]).astype(jnp.int32)
        nxt = st["next"] + jnp.sum(free).astype(jnp.int32)
        r, node, ent, hit = start(rid)
        new = free & (rid < n)
        sel = lambda a, b: jnp.where(new.reshape(new.shape + (1,) * (a.ndim - 1)), a, b)
        rid = jnp.where(free & ~new, n, rid)
        return dict(rid=rid, r=sel(r, st["r"]), node=sel(node, st["node"]), ent=sel(ent, st["ent"]),
                    live=jnp.where(free, new & hit, st["live"]), sp=jnp.where(free, 0, st["sp"]),
                    stack=st["stack"], dstack=st["dstack"], t=sel(r[:, 10], st["t"]), i=jnp.where(free, -1, st["i"]),
                    steps=jnp.where(free, 0, st["steps"]), next=jnp.minimum(nxt, n),
                    out_t=out_t, out_i=out_i, out_s=out_s)

    def _step(st):
        node, ent, sp, stack, dstack, t, i, live = (st[k] for k in ("node", "ent", "sp", "stack", "dstack", "t", "i", "live"))
        r = st["r"]
        oc, ic = tuple(r[:, k] for k in range(3)), tuple(r[:, 6 + k] for k in range(3))
        o1 = tuple(r[:, k:k + 1] for k in range(3))
        d1 = tuple(r[:, 3 + k:4 + k] for k in range(3))
        tlo = r[:, 9]
        it = st["next"]
        proc = live & (ent <= t)  # a node popped after a nearer hit was found is skipped
        is_leaf = node < 0
        # leaf: test its slots
        leaf = jnp.where(is_leaf, -1 - node, 0)
        rows_ = bvh.tri[leaf[:, None] * L + jnp.arange(L, dtype=jnp.int32)]
        tt = hit_fn(tuple(rows_[..., k] for k in range(rows_.shape[-1])), o1, d1, tlo[:, None])
        bt, bk = tt[:, 0], jnp.zeros((w,), jnp.int32)
        for k in range(1, L):
            take = tt[:, k] < bt
            bt, bk = jnp.where(take, tt[:, k], bt), jnp.where(take, k, bk)
        bt, bk = _barrier((bt, bk), it)
        bp = bvh.prim[leaf * L + bk]
        better = proc & is_leaf & ((bt < t) | ((bt == t) & (bp < i)))
        t = jnp.where(better, bt, t)
        i = jnp.where(better, bp, i)
        # inner: test both children
        inner = jnp.where(is_leaf, 0, node)
        bx = bvh.box[inner]
        ch = bvh.child[inner]
        ok = proc & ~is_leaf
        e0, h0 = _slab(tuple(bx[:, k] for k in range(3)), tuple(bx[:, 3 + k] for k in range(3)), oc, ic, tlo, t)
        e1, h1 = _slab(tuple(bx[:, 6 + k] for k in range(3)), tuple(bx[:, 9 + k] for k in range(3)), oc, ic, tlo, t)
        h0, h1 = h0 & ok, h1 & ok
        e0, h0, e1, h1 = _barrier((e0, h0, e1, h1), it)
        both = h0 & h1
        pick0 = jnp.where(both, e0 <= e1, h0)
        go = jnp.where(pick0, ch[:, 0], ch[:, 1])
        go_e = jnp.where(pick0, e0, e1)
        far = jnp.where(pick0, ch[:, 1], ch[:, 0])
        e_far = jnp.where(pick0, e1, e0)
        slot = jnp.where(both, sp, s - 1)  # the last slot is never read: a dummy write when not pushing
        stack = stack.at[lane, slot].set(far, unique_indices=True)
        dstack = dstack.at[lane, slot].set(e_far, unique_indices=True)
        sp = sp + both
        descend = h0 | h1
        top = jnp.maximum(sp - 1, 0)
        node = jnp.where(descend, go, stack[lane, top])
        ent = jnp.where(descend, go_e, dstack[lane, top])
        steps = st["steps"] + live
        live = live & (descend | (sp > 0))
        sp = jnp.where(descend, sp, top)
        if any_hit:
            live = live & ~better
        return dict(st, node=node, ent=ent, sp=sp, stack=stack, dstack=dstack, t=t, i=i, live=live, steps=steps)

    st = jax.lax.while_loop(cond, body, init)
    return st["out_t"], st["out_i"], st["out_s"]
