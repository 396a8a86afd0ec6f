"""Render and compile time of a scene (default: the bundled one) against max_depth and branching mode.

    python benchmarks/bench_render.py [--scene SCENE.json] [--depths 1-8] [--grad]

Prints a Markdown table. Compile time is the first call's time minus the steady-state time
(median of several calls)."""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp

import jaxrt
from jaxrt.cli import default_scene_path


def timed(fn, repeats=3):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    steady = statistics.median(times)
    return max(first - steady, 0.0), steady


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default=default_scene_path())
    ap.add_argument("--depths", default="1-8")
    ap.add_argument("--modes", default="wavefront,tree,sample")
    ap.add_argument("--grad", action="store_true", help="also time the reverse-mode gradient in glass.eta etc.")
    ap.add_argument("--tree-max-depth", type=int, default=5, help="skip the exact tree beyond this depth")
    args = ap.parse_args()
    lo, hi = (int(x) for x in args.depths.split("-"))
    scene = jaxrt.load_scene(args.scene)
    cam = scene.camera
    print(f"scene {args.scene}: {cam.width}x{cam.height}, spp {scene.settings.spp}, "
          f"{jnp.dtype(jnp.result_type(float)).name}, jax {jax.__version__}, {jax.devices()[0].platform}")
    print()
    print("| mode | depth | compile (s) | render (ms) | grad compile (s) | grad (ms) | dropped weight |")
    print("|---|---|---|---|---|---|---|")
    names = [k for k in jaxrt.parameters(scene) if not k.startswith(("lights", "background"))]
    p0 = {k: v for k, v in jaxrt.parameters(scene).items() if k in names}
    for mode in args.modes.split(","):
        for depth in range(lo, hi + 1):
            if mode == "tree" and depth > args.tree_max_depth:
                continue
            c, t = timed(lambda: jaxrt.render(scene, max_depth=depth, branching=mode))
            _, info = jaxrt.render(scene, max_depth=depth, branching=mode, return_info=True)
            gc = gt = float("nan")
            if args.grad:
                loss = jax.jit(jax.grad(lambda p: jnp.mean(jaxrt.render(scene, p, max_depth=depth, branching=mode) ** 2)))
                gc, gt = timed(lambda: loss(p0))
            print(f"| {mode} | {depth} | {c:.2f} | {t * 1e3:.0f} | {gc:.2f} | {gt * 1e3:.0f} | "
                  f"{float(info['dropped_weight']):.2e} |", flush=True)


if __name__ == "__main__":
    main()
