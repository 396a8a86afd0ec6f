"""Triangle search at scale: jaxrt's routes against Embree on this CPU.

    python benchmarks/bench_bvh.py [--sizes 1k,80k,1M] [--rays 65536] [--repeats 3] [--no-render]

For trimesh icospheres and a marching-cubes surface (a gyroid clipped to a ball, from
``skimage.measure.marching_cubes``) of about 1k, 80k and 1M triangles, and for coherent rays
(a 256 x 256 pinhole camera) and incoherent ones (random origins in the mesh's box, random
directions), prints a Markdown table of closest-hit rays per second (wall clock, median of
``--repeats`` calls interleaved with the other methods', float32, compile excluded):

* ``bvh``: the JAX BVH traversal (:mod:`jaxrt.geometry._bvh`) inside ``jax.jit``;
* ``embree``: jaxrt's Embree route (``jax.pure_callback`` into embreex, with the float64
  check of each answer and the nudged retries), inside ``jax.jit``;
* ``brute``: the brute-force scan (small meshes only);
* ``Embree``: embreex called directly (``EmbreeScene.run``, float32 arrays prepared
  beforehand: Embree's best case here; embreex loops over the rays in one thread holding the
  GIL, so it cannot use the second core);

and the ratio of each of ours to Embree, the build times (jaxrt's: BVH plus Embree key, at load;
Embree's: its scene build at first query), and the BVH's mean and largest traversal steps per
ray. Then the rays per second of whole jaxrt renders (camera, shadow and one mirror bounce, so
4 rays per pixel) of a mesh scene at 256 x 256 on each route.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

import jaxrt
from jaxrt.geometry import _bvh, _patch
from jaxrt.geometry._patch import Patches, accelerate

SIZES = {"1k": (3, 10), "80k": (6, 80), "1M": (8, 280)}  # icosphere subdivisions, marching-cubes grid


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def gyroid(n: int) -> trimesh.Trimesh:
    """A gyroid clipped to a ball: a closed, many-tunnelled surface."""
    from skimage.measure import marching_cubes

    x = np.linspace(-1, 1, n, dtype=np.float32)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    s = 2 * np.pi
    f = np.sin(s * X) * np.cos(s * Y) + np.sin(s * Y) * np.cos(s * Z) + np.sin(s * Z) * np.cos(s * X)
    f = np.maximum(f, 8 * (np.sqrt(X * X + Y * Y + Z * Z) - 0.95))
    v, faces, _, _ = marching_cubes(f, 0.0, spacing=(2 / (n - 1),) * 3)
    return trimesh.Trimesh(v - 1.0, faces, process=False)


def camera_rays(center, radius, n):
    """A square pinhole image of ``n`` rays looking at the mesh (coherent)."""
    w = int(np.sqrt(n))
    eye = center + np.array([0.3, -0.4, 0.866]) * 3.2 * radius
    f = center - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0, 0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    j, i = np.meshgrid(np.arange(w), np.arange(w))
    a = (2 * (j + 0.5) / w - 1) * np.tan(np.radians(20))
    b = (1 - 2 * (i + 0.5) / w) * np.tan(np.radians(20))
    d = f + a.reshape(-1, 1) * r + b.reshape(-1, 1) * u
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(eye, d.shape).copy(), d


def random_rays(lo, hi, n, seed=0):
    """Random origins in the box and random directions (incoherent)."""
    rng = np.random.default_rng(seed)
    o = rng.uniform(lo, hi, (n, 3))
    d = rng.normal(size=(n, 3))
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def timed_together(fns, repeats):
    """Median wall and median CPU (this process, all threads) seconds of ``repeats`` calls of each
    function after a warm-up call (which compiles), the calls interleaved (round robin) so that a
    busy spell of the shared machine falls on all of them alike. CPU time is the steadier measure
    there."""
    for fn in fns.values():
        jax.block_until_ready(fn())
    ws = {k: [] for k in fns}
    cs = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(fn())
            ws[k].append(time.perf_counter() - t0)
            cs[k].append(time.process_time() - c0)
    return {k: (statistics.median(ws[k]), statistics.median(cs[k])) for k in fns}


def bench_mesh(name, mesh, ray_sets, repeats, routes):
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    t = len(f)
    host = Patches(a, b - a, c - a, np.zeros((t, 3, 3)), np.zeros(t, bool), np.zeros(t, np.int32))
    t0 = time.perf_counter()
    host = accelerate(host)
    build = time.perf_counter() - t0
    t0 = time.perf_counter()
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene=scene, vertices=v.astype(np.float32), indices=f.astype(np.int32))
    scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))  # commits: builds the BVH
    build_embree = time.perf_counter() - t0
    dev = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) if np.issubdtype(np.asarray(x).dtype, np.floating)
                       else jnp.asarray(x), host)
    rows = []
    for kind, (o, d) in ray_sets.items():
        n = len(o)
        o32, d32 = np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32)
        jo, jd = jnp.asarray(o32), jnp.asarray(d32)
        fns = {"Embree": lambda: scene.run(o32, d32)}
        for route in routes:
            if route == "brute" and t > 5000:
                continue
            fn = jax.jit(lambda p, o, d, route=route: _patch.search(p, o, d, 0.0, route))
            fns[route] = lambda fn=fn: fn(dev, jo, jd)
        log(f"  {name} {kind} ...")
        ours = {k: n / np.array(v) for k, v in timed_together(fns, repeats).items()}
        emb = ours.pop("Embree")
        _, _, steps = jax.jit(lambda p, o, d: _bvh.query(p.bvh, _patch._hit_columns(False), o, d, 0.0, jnp.inf))(dev, jo, jd)
        steps = np.asarray(steps)
        rows.append((name, t, build, build_embree, kind, ours, emb, float(steps.mean()), int(steps.max())))
        log(f"  {name} {kind}: " + ", ".join(f"{k} {v[0] / 1e6:.3f}" for k, v in ours.items()) + f", Embree {emb[0] / 1e6:.3f} Mrays/s")
    return rows


def render_scene(mesh, path, size):
    mesh.export(path)
    lo, hi = mesh.bounds
    center, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)
    eye = center + np.array([0.3, -0.4, 0.866]) * 3.2 * radius
    return {
        "camera": {"eye": eye.tolist(), "look_at": center.tolist(), "up": [0, 0, 1], "fov": 40,
                   "width": size, "height": size},
        "ambient": 0.05,
        "materials": {"mesh": {"rho": [0.6, 0.5, 0.4], "rho_s": 0.3, "p": 30, "rho_r": 0.3},
                      "floor": {"rho": 0.5}},
        "shapes": [{"type": "mesh", "file": os.path.basename(path), "material": "mesh", "smooth": True},
                   {"type": "quad", "corner": (center + [-3 * radius, -3 * radius, -radius]).tolist(),
                    "edge1": [6 * radius, 0, 0], "edge2": [0, 6 * radius, 0], "material": "floor"}],
        "lights": [{"type": "point", "position": (center + np.array([1, -1, 2]) * 2 * radius).tolist(),
                    "power": 40 * radius * radius}],
        "render": {"max_depth": 1},
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="1k,80k,1M")
    ap.add_argument("--rays", type=int, default=65536)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--routes", default="bvh,embree,brute")
    ap.add_argument("--render-size", type=int, default=256)
    ap.add_argument("--render-mesh", default="80k", help="size of the gyroid in the render scene")
    ap.add_argument("--no-render", action="store_true")
    args = ap.parse_args()
    routes = args.routes.split(",")
    log(f"jax {jax.__version__} {jax.devices()[0].platform}, {os.cpu_count()} CPUs, float32")
    rows = []
    for size in args.sizes.split(","):
        sub, grid = SIZES[size]
        for name, mesh in ((f"icosphere({sub})", trimesh.creation.icosphere(subdivisions=sub)),
                           (f"gyroid({grid}^3)", gyroid(grid))):
            lo, hi = mesh.bounds
            center, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)
            sets = {"coherent": camera_rays(center, radius, args.rays),
                    "incoherent": random_rays(lo, hi, args.rays)}
            log(f"{name}: {len(mesh.faces)} triangles")
            rows += bench_mesh(name, mesh, sets, args.repeats, routes)
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, {os.cpu_count()} CPUs, float32, "
          f"{args.rays} rays per set; Mrays/s by wall clock (median of {args.repeats}); ratios to Embree "
          "by wall clock and, in brackets, by CPU time (steadier on a shared machine)")
    print()
    cols = [r for r in routes if r != "brute"] + (["brute"] if "brute" in routes else [])
    head = ["mesh", "triangles", "build (s) ours / Embree", "rays"] + cols + ["Embree"] + \
           [f"{r}/Embree" for r in cols if r != "brute"] + ["BVH steps mean / max"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for name, t, build, build_e, kind, ours, emb, smean, smax in rows:
        cells = [name, f"{t:,}", f"{build:.2f} / {build_e:.2f}", kind]
        cells += [f"{ours[r][0] / 1e6:.3f}" if r in ours else "-" for r in cols]
        cells += [f"{emb[0] / 1e6:.3f}"]
        cells += [f"{ours[r][0] / emb[0]:.2f} ({ours[r][1] / emb[1]:.2f})" if r in ours else "-"
                  for r in cols if r != "brute"]
        cells += [f"{smean:.1f} / {smax}"]
        print("| " + " | ".join(cells) + " |", flush=True)
    if args.no_render:
        return
    sub, grid = SIZES[args.render_mesh]
    mesh = gyroid(grid)
    with tempfile.TemporaryDirectory() as tmp:
        doc = render_scene(mesh, os.path.join(tmp, "gyroid.ply"), args.render_size)
        t0 = time.perf_counter()
        scene = jaxrt.scene_from_dict(doc, base_dir=tmp)
        load = time.perf_counter() - t0
    n = args.render_size ** 2
    print()
    print(f"Whole renders, gyroid({grid}^3) ({len(mesh.faces):,} triangles) on a floor quad, {args.render_size}^2 "
          f"pixels, 1 point light, max_depth 1 (camera + shadow + mirror + its shadow = {4 * n:,} rays); "
          f"load and build {load:.2f} s")
    print()
    print("| route | compile (s) | render (s) | Mrays/s | render CPU (s) |")
    print("|---|---|---|---|---|")
    fns, first = {}, {}
    for route in [r for r in routes if r != "brute"]:
        log(f"  render {route}: compiling ...")
        t0 = time.perf_counter()
        jax.block_until_ready(jaxrt.render(scene, accel=route))
        first[route] = time.perf_counter() - t0
        fns[route] = lambda route=route: jaxrt.render(scene, accel=route)
    for route, (t, c) in timed_together(fns, args.repeats).items():
        print(f"| {route} | {max(first[route] - t, 0):.1f} | {t:.3f} | {4 * n / t / 1e6:.3f} | {c:.3f} |", flush=True)


if __name__ == "__main__":
    main()
