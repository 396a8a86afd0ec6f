"""Patch search routes (brute / bvh / embree) measured on what a fit runs (issue 39).

    python benchmarks/bench_routes.py [--sizes 8,16,24,38,64,128,256,512,2048,20480] [--rounds 5]
        [--big-rounds 3] [--big 2048] [--width 160 --height 120] [--routes brute,bvh,embree]
        [--brute-max N] [--out FILE.md]

For scenes of about P patches (triangles and quads), per route, in one process, float32:

* ``forward``: ``jax.jit(lambda p: jaxrt.render(scene, p, accel=route))`` with
  ``p = {"glass.eta": eta}`` (one traced parameter);
* ``jvp-eta``: ``jax.jvp`` of that render in ``glass.eta`` (a parameter that moves rays: what an
  eta fit repeats), jitted;
* ``jvp-rho``: ``jax.jvp`` in a floor ``rho`` (three channels, tangent ones), for reference: fits of
  such parameters now trace once and shade (``jaxrt.trace`` / ``jaxrt.shade``) and no longer
  search at all when they repeat;
* ``vjp-eta``: ``jax.grad`` of the image's sum in ``glass.eta``, jitted;
* ``compile``: per route, the sum over the four programs of (first call - steady call), i.e.
  trace + lower + compile; the cost a cold fit pays (Embree's programs are never kept by the
  persistent cache or ``jax.export``, so it pays it every process).

Timings are wall-clock medians of ``--rounds`` rounds after a warm-up call (which compiles); the
rounds are interleaved (every route and mode once per round) so that a busy spell of the shared
machine falls on all of them alike. Sizes from ``--big`` up use ``--big-rounds`` rounds.

Scenes (scene-format dicts, ``--width`` x ``--height``, spp 4 ``grid``):

* P < ``--big``: the glass sphere (eta 1.5, ``rho_r = rho_t = 1``, exact Fresnel) of
  ``tests/test_edge_gradients.py``'s ``checker_doc`` over a floor of P - 1 tiled quads (rows of
  equal quads covering a 4 x 4 square, alternating ``white``/``black``) and a back wall quad: P
  patches, plus the sphere; ambient light only, max_depth 5 (P = 38 is issue 39's ``glass38``
  scene but for one more tile). ``jvp-rho`` is in ``white.rho``.
* P >= ``--big``: a smooth trimesh sphere mesh (Phong material ``mesh``; an icosphere where
  ``P - 4`` is one's face count, else the UV sphere nearest P - 4 faces) over a floor of 4
  quads (``floor``), with a small glass sphere beside it (so that the eta modes exist), one point
  light, max_depth 2. ``jvp-rho`` is in ``floor.rho``.

A route that raises is skipped with its reason (Embree without ``embreex``, for one); brute force
above ``--brute-max`` patches is skipped (default: no limit). The table gives per column the
time and its ratio to the best route of that size (1.00 = best); then the crossovers: per mode,
the sizes below which brute force beats the BVH and Embree, and where the BVH beats Embree. The
last column says what ``jaxrt.search_route(scene, "auto")`` picks for forward renders
(``cacheable=False``) and for fits (``cacheable=True``).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
import traceback

import numpy as np

import jaxrt  # before jax runs anything (jaxrt._compat sets XLA flags on some versions)
import jax
import jax.numpy as jnp

MODES = ("forward", "jvp-eta", "jvp-rho", "vjp-eta")
ROUTES = ("brute", "bvh", "embree")
ETA = 1.5


def log(*a):
    print(*a, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- scenes


def floor_tiles(n, size, y, materials):
    """``n`` quads covering ``[-size/2, size/2]^2`` at height ``y`` (facing up): ``r = floor(sqrt(n))``
    rows, the first ``n mod r`` of them one quad longer, each row cut into equal quads."""
    r = max(1, int(math.isqrt(n)))
    per = [n // r + (1 if i < n % r else 0) for i in range(r)]
    shapes, depth = [], size / r
    for i, c in enumerate(per):
        w = size / c
        for j in range(c):
            shapes.append({"type": "quad", "corner": [-size / 2 + j * w, y, -size / 2 + i * depth],
                           "edge1": [0, 0, depth], "edge2": [w, 0, 0],
                           "material": materials[(i + j) % len(materials)]})
    return shapes


def glass_doc(p, width, height):
    shapes = floor_tiles(p - 1, 4.0, 0.0, ["white", "black"])
    shapes.append({"type": "quad", "corner": [-3.0, 0.0, -2.0], "edge1": [6.0, 0, 0], "edge2": [0, 3.0, 0],
                   "material": "white"})  # the back wall, facing the camera
    shapes.append({"type": "sphere", "center": [0, 0.5, 0], "radius": 0.5, "material": "glass"})
    return {
        "format": 1,
        "camera": {"eye": [0, 1.3, 2.4], "look_at": [0, 0.35, 0], "up": [0, 1, 0], "fov": 45,
                   "width": width, "height": height},
        "render": {"spp": 4, "sampler": "grid", "max_depth": 5},
        "background": [0.1, 0.15, 0.3],
        "ambient": 1.0,
        "materials": {"white": {"rho": 0.9}, "black": {"rho": 0.05},
                      "glass": {"rho_r": 1, "rho_t": 1, "eta": ETA}},
        "shapes": shapes,
    }, "white.rho"


def sphere_mesh(faces):
    """A unit sphere of about ``faces`` triangles (vertices, faces)."""
    import trimesh

    for s in range(9):
        if 20 * 4 ** s == faces:
            m = trimesh.creation.icosphere(subdivisions=s)
            return np.asarray(m.vertices), np.asarray(m.faces)
    best = None
    for n in range(4, 400):
        m = trimesh.creation.uv_sphere(count=[n, n])
        if best is None or abs(len(m.faces) - faces) < abs(len(best.faces) - faces):
            best = m
        if len(m.faces) > faces:
            break
    return np.asarray(best.vertices), np.asarray(best.faces)


def mesh_doc(p, width, height):
    v, f = sphere_mesh(p - 4)
    shapes = [{"type": "mesh", "vertices": v.tolist(), "faces": f.tolist(), "material": "mesh", "smooth": True,
               "transform": {"scale": 0.5, "translate": [-0.35, 0.5, 0]}}]
    shapes += floor_tiles(4, 4.0, 0.0, ["floor"])
    shapes.append({"type": "sphere", "center": [0.6, 0.3, 0.5], "radius": 0.3, "material": "glass"})
    return {
        "format": 1,
        "camera": {"eye": [0, 1.5, 3.0], "look_at": [0, 0.45, 0], "up": [0, 1, 0], "fov": 40,
                   "width": width, "height": height},
        "render": {"spp": 4, "sampler": "grid", "max_depth": 2},
        "background": [0.05, 0.07, 0.1],
        "ambient": 0.1,
        "materials": {"mesh": {"rho": [0.6, 0.25, 0.1], "rho_s": [0.4, 0.35, 0.3], "p": 30.0},
                      "floor": {"rho": [0.5, 0.6, 0.7]},
                      "glass": {"rho_r": 1, "rho_t": 1, "eta": ETA}},
        "shapes": shapes,
        "lights": [{"type": "point", "position": [1.5, 3, 2.5], "power": 200}],
    }, "floor.rho"


# ----------------------------------------------------------------------------- programs


def programs(scene, route, rho_path):
    """{mode: (jitted function, args)} for one route."""
    def img(p):
        return jaxrt.render(scene, p, accel=route)

    eta = {"glass.eta": jnp.float32(ETA)}
    rho = {rho_path: jnp.asarray(jaxrt.parameters(scene)[rho_path], jnp.float32)}
    ones = jax.tree.map(jnp.ones_like, rho)
    return {
        "forward": (jax.jit(img), (eta,)),
        "jvp-eta": (jax.jit(lambda p, t: jax.jvp(img, (p,), (t,))), (eta, {"glass.eta": jnp.float32(1.0)})),
        "jvp-rho": (jax.jit(lambda p, t: jax.jvp(img, (p,), (t,))), (rho, ones)),
        "vjp-eta": (jax.jit(jax.grad(lambda p: jnp.sum(img(p)))), (eta,)),
    }


def run_once(fn, args):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def bench_size(p, args):
    """{route: {"patches", "ms": {mode: ms}, "compile": s, "error": str|None, "skipped": {mode: why}}}, auto picks."""
    doc, rho_path = (glass_doc if p < args.big else mesh_doc)(p, args.width, args.height)
    t0 = time.perf_counter()
    scene = jaxrt.scene_from_dict(doc)
    load = time.perf_counter() - t0
    patches = scene.geometry.patches.count
    auto = (jaxrt.search_route(scene, "auto", cacheable=False), jaxrt.search_route(scene, "auto", cacheable=True))
    log(f"P={p}: {patches} patches ({'glass' if p < args.big else 'mesh'} scene), load {load:.2f} s, "
        f"auto: forward {auto[0]}, fit {auto[1]}")
    res, fns, first = {}, {}, {}
    for route in args.routes:
        r = res[route] = {"patches": patches, "ms": {}, "first": {}, "compile": {}, "skipped": {}, "error": None}
        if route == "brute" and args.brute_max is not None and patches > args.brute_max:
            r["error"] = f"brute skipped above --brute-max {args.brute_max}"
            continue
        try:
            got = jaxrt.search_route(scene, route)
            if got != route:
                raise ValueError(f"search_route says {got!r}")
            progs = programs(scene, route, rho_path)
        except Exception as e:  # noqa: BLE001 - a route that cannot run is reported, not fatal
            r["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:120]}"
            log(f"  {route}: skipped ({r['error']})")
            continue
        for mode in args.modes:
            fn, a = progs[mode]
            try:
                first[route, mode] = run_once(fn, a)
                fns[route, mode] = (fn, a)
                log(f"  {route} {mode}: first call {first[route, mode]:.2f} s")
            except Exception as e:  # noqa: BLE001
                r["skipped"][mode] = f"{type(e).__name__}: {str(e).splitlines()[0][:120]}"
                log(f"  {route} {mode}: failed ({r['skipped'][mode]})")
                if args.verbose:
                    traceback.print_exc()
    rounds = args.big_rounds if p >= args.big else args.rounds
    times = {k: [] for k in fns}
    for i in range(rounds):
        t0 = time.perf_counter()
        for k, (fn, a) in fns.items():
            times[k].append(run_once(fn, a))
        log(f"  round {i + 1}/{rounds}: {time.perf_counter() - t0:.1f} s")
    for (route, mode), ts in times.items():
        med = statistics.median(ts)
        res[route]["ms"][mode] = 1e3 * med
        res[route]["compile"][mode] = max(first[route, mode] - med, 0.0)
    return patches, auto, rounds, res


# ----------------------------------------------------------------------------- report


def fmt_cell(v, best):
    if v is None:
        return "-"
    s = f"{v:.0f}" if v >= 100 else f"{v:.1f}"
    return f"{s} ({v / best:.2f})" if best else s


def table(rows, modes):
    head = ["P", "patches", "route"] + [f"{m} ms" for m in modes] + ["compile s", "auto fwd / fit"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p, patches, auto, rounds, res in rows:
        cols = {}
        for m in modes:
            vals = {rt: r["ms"].get(m) for rt, r in res.items() if r["ms"].get(m) is not None}
            cols[m] = (vals, min(vals.values()) if vals else None)
        comp = {rt: sum(r["compile"].values()) for rt, r in res.items() if r["compile"]}
        cbest = min(comp.values()) if comp else None
        for rt, r in res.items():
            if r["error"]:
                cells = [str(p), str(patches), rt] + ["-"] * len(modes) + ["-", f"{auto[0]} / {auto[1]}"]
                cells[3] = r["error"]
            else:
                cells = [str(p), str(patches), rt]
                for m in modes:
                    vals, best = cols[m]
                    cells.append(fmt_cell(vals[rt], best)
                                 if rt in vals else ("skipped: " + r["skipped"].get(m, "?")))
                cells.append(f"{comp[rt]:.1f} ({comp[rt] / cbest:.2f})" if rt in comp and cbest else "-")
                cells.append(f"{auto[0]} / {auto[1]}")
            out.append("| " + " | ".join(cells) + " |")
    return out


def crossovers(rows, modes):
    """Per mode and pair (a, b): the sizes where a is faster than b."""
    lines = []
    pairs = [("brute", "bvh"), ("brute", "embree"), ("bvh", "embree")]
    for m in modes + ["compile"]:
        parts = []
        for a, b in pairs:
            wins, losses = [], []
            for p, patches, auto, rounds, res in rows:
                if a not in res or b not in res:
                    continue
                if m == "compile":
                    ta = sum(res[a]["compile"].values()) if res[a]["compile"] else None
                    tb = sum(res[b]["compile"].values()) if res[b]["compile"] else None
                else:
                    ta, tb = res[a]["ms"].get(m), res[b]["ms"].get(m)
                if ta is None or tb is None:
                    continue
                (wins if ta < tb else losses).append(patches)
            if not wins and not losses:
                continue
            if not losses:
                parts.append(f"{a} beats {b} at every size measured (up to {max(wins)})")
            elif not wins:
                parts.append(f"{b} beats {a} at every size measured (from {min(losses)})")
            else:
                below = [w for w in wins if w < min(losses)]
                s = (f"{a} beats {b} up to {max(below)} patches, loses from {min(losses)}" if below
                     else f"{a} loses to {b} from {min(losses)}")
                stray = sorted(set(wins) - set(below))
                if stray:
                    s += f" (but wins again at {', '.join(map(str, stray))})"
                parts.append(s)
        lines.append(f"- **{m}**: " + "; ".join(parts))
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="8,16,24,38,64,128,256,512,2048,20480")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--big-rounds", type=int, default=3, help="rounds for sizes >= --big")
    ap.add_argument("--big", type=int, default=2048, help="from this P on, the mesh scene")
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--routes", default=",".join(ROUTES))
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--brute-max", type=int, default=None, help="skip brute force above this many patches")
    ap.add_argument("--out", default=None, help="also write the table (Markdown) here")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args()
    args.routes = [r for r in args.routes.split(",") if r]
    args.modes = [m for m in args.modes.split(",") if m]
    for m in args.modes:
        if m not in MODES:
            ap.error(f"unknown mode {m!r}; modes: {', '.join(MODES)}")
    sizes = [int(s) for s in args.sizes.split(",")]
    if jnp.result_type(float) != jnp.float32:
        log("note: running in float64 (JAX_ENABLE_X64); the bench is meant for float32")
    head = (f"jax {jax.__version__}, {jax.default_backend()}, {os.cpu_count()} CPUs ({platform.processor() or platform.machine()}), "
            f"{jnp.dtype(jnp.result_type(float)).name}, {args.width}x{args.height}, spp 4 grid; wall-clock medians of "
            f"{args.rounds} interleaved rounds ({args.big_rounds} from P = {args.big}) after a compiling call; "
            "(ratio) = to the best route of that size and column; compile = sum over the four programs of "
            "first call - steady call")
    t_all = time.perf_counter()
    rows = []

    def report():
        rows.sort(key=lambda r: r[0])  # by P, whatever order they ran in
        lines = [head, ""] + table(rows, args.modes) + ["", "Crossovers (patches):", ""] + crossovers(rows, args.modes)
        lines += ["", f"total bench time {time.perf_counter() - t_all:.0f} s"]
        return lines

    for p in sizes:
        rows.append((p, *bench_size(p, args)))
        if args.out:  # after every size, so an interrupted sweep still leaves its table
            with open(args.out, "w") as f:
                f.write("\n".join(report()) + "\n")
        jax.clear_caches()
    print("\n".join(report()), flush=True)


if __name__ == "__main__":
    main()
