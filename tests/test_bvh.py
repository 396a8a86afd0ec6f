"""The patch search routes (BVH, Embree, brute force): the same hits on triangle soups and closed
meshes, shadow (any-hit) queries consistent with closest hits, the same images, gradients through
a BVH render, and the build's invariants.

Float64 throughout (conftest). Each search is compiled once per route and patch set."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from jax.test_util import check_grads

import jaxrt
from jaxrt.geometry import _bvh, _embree, _patch
from jaxrt.geometry._patch import Patches, accelerate

EMBREE = _embree.available()
ROUTES = ["bvh"] + (["embree"] if EMBREE else [])
needs_embree = pytest.mark.skipif(not EMBREE, reason="embreex is not installed")


def patches_of(a, b, c, quad=None):
    """Host patches (with BVH and key) of triangles ``a, b, c`` (``(T, 3)`` each)."""
    t = len(a)
    quad = np.zeros(t, bool) if quad is None else quad
    return accelerate(Patches(a, b - a, c - a, np.zeros((t, 3, 3)), quad, np.zeros(t, np.int32)), progress=False)


def mesh_patches(mesh):
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    return patches_of(v[f[:, 0]], v[f[:, 1]], v[f[:, 2]])


def soup(n=300, seed=0):
    """Random triangles and quads of mixed sizes in a box, with degenerate ones among them:
    collinear, a repeated vertex, all three vertices equal, and exact duplicates."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(-1, 1, (n, 3))
    size = rng.choice([0.05, 0.3, 1.0], n)[:, None]
    b = a + size * rng.normal(size=(n, 3))
    c = a + size * rng.normal(size=(n, 3))
    quad = rng.uniform(size=n) < 0.2
    k = np.arange(0, n, 17)
    c[k] = a[k] + 0.37 * (b[k] - a[k])  # collinear
    b[k + 1] = a[k + 1]  # repeated vertex
    b[k + 2], c[k + 2] = a[k + 2], a[k + 2]  # a point
    a[k + 3], b[k + 3], c[k + 3], quad[k + 3] = a[k + 4], b[k + 4], c[k + 4], quad[k + 4]  # duplicate
    degenerate = np.zeros(n, bool)
    degenerate[np.concatenate([k, k + 1, k + 2])] = True
    return patches_of(a, b, c, quad), degenerate


def rays(n, seed, origin_box=2.0, toward=None):
    rng = np.random.default_rng(seed)
    o = rng.uniform(-origin_box, origin_box, (n, 3))
    d = rng.normal(size=(n, 3)) if toward is None else toward + 0.7 * rng.normal(size=(n, 3)) - o
    return jnp.asarray(o), jnp.asarray(d / np.linalg.norm(d, axis=1, keepdims=True))


def device(p):
    return jax.tree.map(jnp.asarray, p)


_search = jax.jit(lambda p, o, d, tmin, accel: _patch.search(p, o, d, tmin, accel), static_argnames="accel")
_occluded = jax.jit(lambda p, o, d, tmin, tmax, accel: _patch.occluded(p, o, d, tmin, tmax, accel),
                    static_argnames="accel")


def assert_same_hits(p, o, d, tmin, accel, strict=True):
    """Same patch and the same ``t`` (to rounding) as brute force; with ``strict=False`` (Embree,
    which decides in float32) a different patch is allowed only at a near-tie in ``t``."""
    tb, ib = (np.asarray(x) for x in _search(p, o, d, tmin, "brute"))
    t, i = (np.asarray(x) for x in _search(p, o, d, tmin, accel))
    assert not np.isnan(t).any()
    hit = np.isfinite(tb)
    assert 0.05 < hit.mean() < 0.95  # the rays test both hits and misses
    np.testing.assert_array_equal(np.isfinite(t), hit)
    same = i[hit] == ib[hit]
    if strict:
        assert same.all(), f"{(~same).sum()} of {hit.sum()} hits chose another patch"
        np.testing.assert_allclose(t[hit], tb[hit], rtol=1e-12)
    else:
        np.testing.assert_allclose(t[hit], tb[hit], rtol=1e-5)
        assert same.mean() > 0.99
    return i, hit


@pytest.mark.parametrize("accel", ROUTES)
def test_closest_hits_equal_brute_force_on_a_triangle_soup(accel):
    p, degenerate = soup()  # the host patches stay alive: the Embree route finds them by their key
    dp = device(p)
    o, d = rays(3000, 1)
    for tmin in (0.0, 0.05):
        i, hit = assert_same_hits(dp, o, d, tmin, accel, strict=accel == "bvh")
        assert not degenerate[i[hit]].any()  # degenerate patches are never hit


@pytest.mark.parametrize("accel", ROUTES)
def test_closest_hits_equal_brute_force_on_a_closed_mesh(accel):
    host = mesh_patches(trimesh.creation.icosphere(subdivisions=3))
    p = device(host)
    o, d = rays(3000, 2, origin_box=2.5, toward=np.zeros(3))  # from outside and inside the sphere
    assert_same_hits(p, o, d, 0.0, accel, strict=accel == "bvh")
    # secondary rays: from points on the surface, ignoring hits nearer than epsilon
    t, _ = _search(p, o, d, 0.0, "brute")
    on = np.flatnonzero(np.isfinite(np.asarray(t)))
    k = np.random.default_rng(3).choice(on, len(o))  # as many rays (one compiled search), all from the surface
    x = o[k] + t[k][:, None] * d[k]
    _, d2 = rays(len(o), 3)
    assert_same_hits(p, x, d2, 1e-6, accel, strict=accel == "bvh")


@pytest.mark.parametrize("accel", ROUTES)
def test_shadow_queries_agree_with_closest_hits(accel):
    host, _ = soup(seed=4)
    p = device(host)
    o, d = rays(3000, 5)
    tmax = jnp.asarray(np.random.default_rng(6).uniform(0.0, 3.0, 3000))
    tb, _ = _search(p, o, d, 0.02, "brute")
    want = np.asarray(tb < tmax)
    got = np.asarray(_occluded(p, o, d, 0.02, tmax, accel))
    assert 0.2 < want.mean() < 0.8
    if accel == "bvh":
        np.testing.assert_array_equal(got, want)
    else:  # float32 decisions: only hits within rounding of the segment's end may differ
        off = got != want
        np.testing.assert_allclose(np.asarray(tb)[off], np.asarray(tmax)[off], rtol=1e-5)
    # infinite segments (directional lights) and empty ones
    inf, empty = jnp.full(3000, jnp.inf), jnp.full(3000, 0.02)
    np.testing.assert_array_equal(np.asarray(_occluded(p, o, d, 0.02, inf, accel)), np.isfinite(np.asarray(tb)))
    assert not np.asarray(_occluded(p, o, d, 0.02, empty, accel)).any()


def test_one_patch_and_identical_patches():
    """A one-patch tree, and a hundred copies of one triangle (the SAH cannot separate them):
    the lowest index wins, as in brute force."""
    tri = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    o, d = jnp.asarray([[0.2, 0.2, 1.0], [2.0, 2.0, 1.0]]), jnp.asarray([[0.0, 0, -1], [0, 0, -1]])
    for n in (1, 100):
        p = device(patches_of(*(np.repeat(v[None], n, 0) for v in tri)))
        t, i = _search(p, o, d, 0.0, "bvh")
        np.testing.assert_allclose(np.asarray(t), [1.0, np.inf])
        assert int(i[0]) == 0


def test_build_invariants():
    """Every patch is a child exactly once, every box holds its children's boxes, the depth is
    within the stack, and the build stays shallow on a pathological (geometric) distribution."""
    for p in (soup(2000)[0], mesh_patches(trimesh.creation.icosphere(subdivisions=4))):
        b = p.bvh
        ch = np.asarray(b.child)
        pid = -1 - ch[ch < 0]
        np.testing.assert_array_equal(np.sort(pid), np.arange(p.count))
        inner = ch >= 0
        assert np.sort(ch[inner]).tolist() == list(range(1, b.inner))  # each inner node once, root excepted
        node = np.asarray(b.node).reshape(-1, 2, 12)
        parent, k = np.nonzero(inner)
        box = node[parent, k, :6]
        kids = node[ch[parent, k]]
        for j in range(2):
            is_box = ch[ch[parent, k], j] >= 0
            v0, e1, e2 = kids[:, j, 0:3], kids[:, j, 3:6], kids[:, j, 6:9]
            quad = kids[:, j, 9:10] > 0.5
            corners = np.stack([v0, v0 + e1, v0 + e2, np.where(quad, v0 + e1 + e2, v0)], 1)
            lo = np.where(is_box[:, None], kids[:, j, 0:3], corners.min(1))
            hi = np.where(is_box[:, None], kids[:, j, 3:6], corners.max(1))
            assert (box[:, :3] <= lo).all() and (hi <= box[:, 3:]).all()
    x = 2.0 ** -np.arange(60.0)  # each SAH split peels off one triangle: median splits take over
    a = np.stack([x, np.zeros(60), np.zeros(60)], 1)
    p = patches_of(a, a + [[0, x_, 0] for x_ in x], a + [[0, 0, x_] for x_ in x])
    levels = _bvh.build_boxes(a, a + x[:, None], progress=False)[-1]
    assert len(levels) <= _bvh.STACK
    o = jnp.asarray(np.stack([x + x / 4, x / 4, np.full(60, 1.0)], 1))
    d = jnp.asarray(np.tile([0.0, 0, -1], (60, 1)))
    dp = device(p)
    np.testing.assert_array_equal(np.asarray(_search(dp, o, d, 0.0, "bvh")[1]), np.asarray(_search(dp, o, d, 0.0, "brute")[1]))


def test_search_under_jvp_jacfwd_and_vmap():
    """The search is not differentiable but passes through the AD transforms (its inputs carry no
    tangent; Embree's host callback included) and through vmap (render_batch), on every route."""
    host = mesh_patches(trimesh.creation.icosphere(subdivisions=1))
    p = device(host)
    o, d = rays(64, 7, origin_box=2.5, toward=np.zeros(3))
    want = np.asarray(_patch.search(p, o, d, 0.0, "brute")[1])
    for accel in ROUTES + ["brute"]:
        if accel != "bvh":  # the BVH is a plain while loop; the gradient test covers it under AD
            f = lambda s: _patch.search(p, jax.lax.stop_gradient(o * s), d, 0.0, accel)[0]
            t, dt = jax.jit(lambda s: jax.jvp(f, (s,), (1.0,)))(1.0)
            np.testing.assert_array_equal(t, jax.jit(f)(1.0))
            assert not np.asarray(dt).any()
            assert not np.asarray(jax.jit(jax.jacfwd(f))(1.0)).any()
        tv, iv = jax.jit(jax.vmap(lambda o: _patch.search(p, o, d, 0.0, accel)))(jnp.stack([o, o + 0.01 * d]))
        np.testing.assert_array_equal(np.asarray(iv[0]), want)
        np.testing.assert_allclose(np.asarray(tv[1]), np.asarray(tv[0]) - 0.01, rtol=1e-9)


def test_auto_route_and_forced_routes():
    small = jaxrt.scene_from_dict(scene_doc(trimesh.creation.icosahedron()))
    big = jaxrt.scene_from_dict(scene_doc(trimesh.creation.icosphere(subdivisions=3)))
    assert _patch.resolve(small.geometry.patches, "auto") == "brute"  # 20 triangles + the floor
    assert _patch.resolve(big.geometry.patches, "auto") == ("embree" if EMBREE else "bvh")
    # a program kept between processes (a fit's) never takes Embree's host callback
    assert _patch.resolve(big.geometry.patches, "auto", cacheable=True) == "bvh"
    assert jaxrt.search_route(big, cacheable=True) == "bvh" and jaxrt.search_route(small, cacheable=True) == "brute"
    assert _patch.resolve(None, "bvh") == "brute"  # nothing to search
    bare = Patches(*(small.geometry.patches.v0, small.geometry.patches.e1, small.geometry.patches.e2,
                     small.geometry.patches.normals, small.geometry.patches.quad, small.geometry.patches.material))
    assert _patch.resolve(bare, "auto") == "brute"
    with pytest.raises(ValueError, match="accelerate"):
        _patch.resolve(bare, "bvh")
    with pytest.raises(ValueError, match="accel must be one of"):
        jaxrt.render(small, accel="kd-tree")
    if EMBREE:
        with pytest.raises(RuntimeError, match="freed"):
            _embree.ask(jnp.zeros(4, jnp.int32), jnp.zeros((1, 3)), jnp.ones((1, 3)), 0.0, jnp.inf).block_until_ready()


# ------------------------------------------------------------------------------------------------
# renders


def scene_doc(mesh, smooth=True, size=(24, 16), floor=True, directional=False, **render):
    d = {"camera": {"eye": [0.3, -4, 1.6], "look_at": [0, 0, 0.1], "up": [0, 0, 1], "fov": 38,
                    "width": size[0], "height": size[1]},
         "ambient": 0.1, "background": [0.05, 0.1, 0.2],
         "materials": {"m": {"rho": [0.7, 0.4, 0.3], "rho_s": 0.4, "p": 20, "rho_r": 0.25},
                       "floor": {"rho": 0.5, "rho_r": 0.1}},
         "shapes": [{"type": "mesh", "vertices": np.asarray(mesh.vertices).tolist(),
                     "faces": np.asarray(mesh.faces).tolist(), "smooth": smooth, "material": "m"}],
         "lights": [{"type": "point", "position": [2, -2, 4], "power": 120}],
         "render": {"max_depth": 1, **render}}
    if directional:
        d["lights"].append({"type": "directional", "direction": [-1, -0.5, 1], "irradiance": 0.4})
    if floor:
        d["shapes"].append({"type": "quad", "corner": [-3, -3, -1], "edge1": [6, 0, 0], "edge2": [0, 6, 0],
                            "material": "floor"})
    return d


def with_degenerate_faces(mesh):
    """The mesh plus a collinear face, one with a repeated vertex and one that is a point."""
    v = np.concatenate([mesh.vertices, [[0, 0, 0.2], [0.5, 0, 0.2], [1, 0, 0.2]]])
    n = len(mesh.vertices)
    f = np.concatenate([mesh.faces, [[n, n + 1, n + 2], [n, n, n + 1], [0, 0, 0]]])
    return trimesh.Trimesh(v, f, process=False)


def test_every_route_renders_the_same_image():
    """Primary, shadow (point and directional light) and reflected rays over a smooth mesh with
    degenerate faces and a quad: the same image on every route, and no NaN."""
    s = jaxrt.scene_from_dict(scene_doc(with_degenerate_faces(trimesh.creation.icosphere(subdivisions=2)),
                                        directional=True))
    want = np.asarray(jaxrt.render(s, accel="brute"))
    assert want.std() > 0.05 and np.isfinite(want).all()
    for accel in ROUTES + ["auto"]:
        got = np.asarray(jaxrt.render(s, accel=accel))
        np.testing.assert_allclose(got, want, atol=1e-9, err_msg=accel)


def test_watertight_icosphere_renders_like_the_sphere():
    """A smooth icosphere (subdivisions 4, 5120 triangles) against the analytic unit sphere:
    equal up to the tessellation, which moves the silhouette by under a pixel and the surface
    inward by at most ~5e-4."""
    ico = scene_doc(trimesh.creation.icosphere(subdivisions=4), size=(48, 32), floor=False)
    sph = dict(ico, shapes=[{"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "m"}])
    a = np.asarray(jaxrt.render(jaxrt.scene_from_dict(ico)))
    b = np.asarray(jaxrt.render(jaxrt.scene_from_dict(sph)))
    diff = np.abs(a - b).max(-1)
    on = (b != np.array([0.05, 0.1, 0.2])).any(-1)
    assert on.mean() > 0.2
    assert np.median(diff[on]) < 2e-3
    assert (diff > 0.05).mean() < 0.03  # silhouette pixels only
    assert not np.isnan(a).any()


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
@pytest.mark.parametrize("accel", ROUTES)
def test_gradients_through_a_mesh_render(accel):
    """check_grads (forward and reverse against finite differences, float64) through mesh
    shading with shadows, with the search on each route: material, light and ambient
    parameters. (No bounce: the routes differ only in the search, which every level shares.)"""
    s = jaxrt.scene_from_dict(scene_doc(trimesh.creation.icosphere(subdivisions=2), size=(8, 6), max_depth=0))
    names = ("m.rho", "m.rho_s", "m.p", "floor.rho", "lights[0].power", "ambient")
    p0 = jaxrt.parameters(s)
    x0 = jnp.concatenate([jnp.ravel(p0[k]) for k in names])
    sizes = [int(np.size(p0[k])) for k in names]

    def f(x):
        parts = jnp.split(x, np.cumsum(sizes)[:-1])
        params = {k: v.reshape(np.shape(p0[k])) for k, v in zip(names, parts)}
        return jaxrt.render(s, params, accel=accel)

    check_grads(f, (x0,), order=1, modes=("fwd", "rev"), eps=1e-4)


@pytest.mark.slow  # a glass mesh differentiated per route (40-100 s)
@pytest.mark.parametrize("accel", ROUTES)
def test_eta_of_a_glass_mesh_differentiates_on_every_route(accel):
    """Regression: a glass mesh under a point light, two bounces. The shadow rays' far end (the
    distance to the light) moves with the refracted hit points, so a tangent once reached
    Embree's ``pure_callback`` (which has no JVP) and ``jax.jvp`` in eta failed on that route.
    jacfwd (the jvp, batched over both tangents) and grad in eta (and rho_t) agree with each
    other and with central differences, and the derivative is the same on every route."""
    doc = scene_doc(trimesh.creation.icosphere(subdivisions=2), size=(8, 6), max_depth=2)
    doc["materials"]["m"] = {"rho_r": 1.0, "rho_t": 1.0, "eta": 1.5}
    s = jaxrt.scene_from_dict(doc)
    f = lambda eta, rho_t: jnp.sum(jaxrt.render(s, {"m.eta": eta, "m.rho_t": rho_t}, accel=accel) ** 2)
    eta, rho_t = jnp.asarray(1.4), jnp.asarray(0.9)
    g = jax.grad(f, argnums=(0, 1))(eta, rho_t)
    j = jax.jacfwd(f, argnums=(0, 1))(eta, rho_t)
    np.testing.assert_allclose(j[0], g[0], rtol=1e-10)
    np.testing.assert_allclose(j[1], g[1], rtol=1e-10)
    h = 1e-6  # small enough that no sample crosses an edge: the point-sample derivative
    fd = (f(eta + h, rho_t) - f(eta - h, rho_t)) / (2 * h)
    assert abs(float(g[0])) > 1e-3
    np.testing.assert_allclose(g[0], fd, rtol=1e-5)
    ref = jax.grad(lambda e: jnp.sum(jaxrt.render(s, {"m.eta": e, "m.rho_t": rho_t}, accel="brute") ** 2))(eta)
    np.testing.assert_allclose(g[0], ref, rtol=1e-8)


def test_closest_hit_packs_kind_index_and_far_root_into_one_integer():
    """``closest_hit`` computes the search once, into one integer per ray (``_pack``), and unpacks
    the same kind, index and far-root flag as the search gives: spheres (rays from inside take the
    far root), a plane and patches in one scene; and the packing round-trips at the largest
    index it holds (2^28 - 1)."""
    from jaxrt.geometry import MISS, PATCH, PLANE, SPHERE, _closest, _pack, _unpack, closest_hit

    scene = jaxrt.scene_from_dict({
        "format": 1, "camera": {"eye": [0, 0, 5], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 40, "width": 8, "height": 8},
        "materials": {"m": {"rho": 0.5}},
        "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "m"},
                   {"type": "sphere", "center": [1.5, 0, 0], "radius": 0.4, "material": "m"},
                   {"type": "plane", "point": [0, -1.5, 0], "normal": [0, 1, 0], "material": "m"},
                   {"type": "quad", "corner": [-3, -3, -3], "edge1": [6, 0, 0], "edge2": [0, 6, 0], "material": "m"},
                   {"type": "triangle", "vertices": [[-3, -3, 3.5], [3, -3, 3.5], [0, 3, 3.5]], "material": "m"}],
        "lights": []})
    geom = jax.tree.map(jnp.asarray, scene.geometry)
    o, d = rays(4000, 7, origin_box=1.2)  # some inside the big sphere, some outside everything
    o, d = jaxrt._math.V3.of(o), jaxrt._math.V3.of(d)
    hit = jax.jit(lambda o, d: closest_hit(geom, o, d, 1e-6))(o, d)
    kind, index, far = jax.jit(lambda o, d: _closest(geom, *jaxrt.geometry._full(o, d), 1e-6, None, "brute"))(o, d)
    for a, b in zip(hit, (kind, index, far)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    kinds = set(np.unique(np.asarray(kind)).tolist())
    assert {MISS, SPHERE, PLANE, PATCH} <= kinds and np.asarray(far).any() and not np.asarray(far).all()
    from jaxrt.geometry import FAR_BIT, KINDS, MAX_INDEX

    assert max(KINDS) < FAR_BIT and MAX_INDEX == 2**28 - 1  # every kind below the far-root bit
    k = jnp.asarray([MISS, SPHERE, PLANE, PATCH, SPHERE], jnp.int32)
    i = jnp.asarray([0, 1, 7, MAX_INDEX, MAX_INDEX], jnp.int32)
    f = jnp.asarray([False, True, False, False, True])
    for a, b in zip(_unpack(_pack(k, i, f)), (k, i, f)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_every_kind_implements_the_interface_and_the_dispatcher_loops_over_them():
    """Each kind's file defines its ``KIND`` (search, blocks, probe, rebuild); every field of
    ``Geometry`` is one kind, in the search order; ``nearest`` keeps the lower index on ties, as
    ``argmin``; a probe ray meets its primitive head-on (the rebuild's distance is finite, the
    normal faces the ray)."""
    import dataclasses

    from jaxrt.geometry import KIND_ORDER, KINDS, Geometry, _kind

    fields = [f.name for f in dataclasses.fields(Geometry)]
    assert [k.field for k in KIND_ORDER] == fields and len(KINDS) == len(KIND_ORDER) + 1
    assert all(callable(getattr(k, name)) for k in KIND_ORDER for name in ("search", "blocks", "probe", "rebuild"))
    ts = [jnp.asarray([3.0, 1.0, jnp.inf]), jnp.asarray([2.0, 1.0, jnp.inf]), jnp.asarray([2.0, 0.5, jnp.inf])]
    t, idx, tag = _kind.nearest((tk, jnp.full(3, k)) for k, tk in enumerate(ts))
    np.testing.assert_array_equal(np.asarray(idx), np.argmin(np.stack(ts), axis=0))
    np.testing.assert_array_equal(np.asarray(t), [2.0, 0.5, np.inf])
    np.testing.assert_array_equal(np.asarray(tag), np.asarray(idx))
    scene = jaxrt.scene_from_dict({
        "format": 1, "camera": {"eye": [0, -4, 1], "look_at": [0, 0, 0.5], "up": [0, 0, 1], "fov": 40, "width": 4, "height": 3},
        "materials": {"m": {"rho": 0.5}},
        "shapes": [{"type": "sphere", "center": [0, 0, 0.5], "radius": 0.5, "material": "m"},
                   {"type": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "material": "m"},
                   {"type": "triangle", "vertices": [[1, 0, 0], [2, 0, 0], [1, 1, 0.5]], "material": "m"}]})
    geom = scene.geometry
    for k in KIND_ORDER:
        arrays = getattr(geom, k.field)
        i = jnp.zeros((2,), jnp.int32)
        o, d = k.probe(arrays, i)
        t, ng, _ = k.rebuild(arrays, i, jnp.zeros((2,), bool), o, d)
        assert np.all(np.isfinite(np.asarray(t))) and np.all(np.asarray(t) > 0), k.field
        assert np.all(np.asarray(jaxrt._math.dot(ng, d)) < 0), k.field
        th, ih, _ = k.search(arrays, o, d, 1e-6, "brute")
        np.testing.assert_allclose(np.asarray(th), np.asarray(t), rtol=1e-12)
        assert np.asarray(k.blocks(arrays, o, d, 1e-6, 2.0 * np.asarray(t), "brute")).all()
