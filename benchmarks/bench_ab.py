"""The working tree against a baseline revision, in one process: forward and gradient times of
``bench_mitsuba.py``'s scenes.

    python benchmarks/bench_ab.py --baseline REV [--scenes diffuse,mirror,glass] [--size 256]
                                  [--spp 4] [--rounds 10]

The baseline's ``jaxrt/`` is extracted to a temporary folder and imported under another name
(``bench_compile.baseline_package``). Per scene and version: the forward render as a user calls
it (``render(scene)``) and ``jax.jit(jax.value_and_grad(loss))`` of ``mean((image - 0.25)^2)``
w.r.t. the bench's gradient parameters (``glass.eta`` included), float32. Calls are interleaved
round by round (who goes first alternates), so a drifting machine drifts for both; the table
gives medians and the ratio working tree / baseline.
"""

from __future__ import annotations

import argparse
import importlib
import os
import statistics
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import bench_mitsuba as bm  # noqa: E402
from bench_compile import baseline_package  # noqa: E402
from bench_tricks import GRADS  # noqa: E402


def programs(pkg, name, doc, size, spp):
    scene = pkg.scene_from_dict(doc, base_dir=bm.SCENE_DIR)
    keys = GRADS[name]
    p0 = {k: jnp.asarray(v, jnp.float32) for k, v in pkg.parameters(scene).items() if k in keys}
    target = jnp.full((size, size, 3), 0.25, jnp.float32)
    vg = jax.jit(jax.value_and_grad(lambda p, s: jnp.mean((pkg.render(scene, p, spp=spp, seed=s) - target) ** 2)))
    forward = lambda s: jax.block_until_ready(pkg.render(scene, spp=spp, seed=s))
    gradient = lambda s: jax.block_until_ready(vg(p0, s))
    return forward, gradient


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="git revision to compare with")
    ap.add_argument("--scenes", default="diffuse,mirror,glass")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=10)
    a = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp, jax.enable_x64(False):
        variants = [(a.baseline, importlib.import_module(baseline_package(a.baseline, tmp))),
                    ("working tree", importlib.import_module("jaxrt"))]
        for name in a.scenes.split(","):
            doc, _ = bm.load(name, a.size)
            progs = {}
            for label, pkg in variants:
                f, g = programs(pkg, name, doc, a.size, a.spp)
                t0 = time.perf_counter(); f(0); fc = time.perf_counter() - t0
                t0 = time.perf_counter(); g(0); gc = time.perf_counter() - t0
                f(1), g(1)
                progs[label] = (f, g, fc, gc)
                print(f"{name}: {label}: first forward {fc:.1f} s, first gradient {gc:.1f} s", file=sys.stderr, flush=True)
            times = {label: ([], []) for label, _ in variants}
            for r in range(a.rounds):
                for label, _ in variants if r % 2 == 0 else variants[::-1]:
                    f, g, *_ = progs[label]
                    t0 = time.perf_counter(); f(2 + r); times[label][0].append(time.perf_counter() - t0)
                    t0 = time.perf_counter(); g(2 + r); times[label][1].append(time.perf_counter() - t0)
            med = {label: [statistics.median(v) for v in times[label]] for label, _ in variants}
            b, w = med[a.baseline], med["working tree"]
            rows.append((name, b[0] * 1e3, w[0] * 1e3, w[0] / b[0], b[1] * 1e3, w[1] * 1e3, w[1] / b[1],
                         progs[a.baseline][3], progs["working tree"][3]))
    print(f"\n{a.size}x{a.size}, spp {a.spp}, float32, medians of {a.rounds} interleaved rounds; jax {jax.__version__}\n")
    print(f"| scene | forward ms, {a.baseline} | forward ms, now | x | gradient ms, {a.baseline} | gradient ms, now | x "
          f"| first gradient s, {a.baseline} | first gradient s, now |")
    print("|---|---|---|---|---|---|---|---|---|")
    for n, bf, wf, rf, bg, wg, rg, bc, wc in rows:
        print(f"| {n} | {bf:.1f} | {wf:.1f} | {rf:.2f} | {bg:.1f} | {wg:.1f} | {rg:.2f} | {bc:.1f} | {wc:.1f} |")


if __name__ == "__main__":
    main()
