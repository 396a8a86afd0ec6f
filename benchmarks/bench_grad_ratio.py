"""A gradient's cost against each forward pass it could be compared with, on the Mitsuba bench's scenes.

    python benchmarks/bench_grad_ratio.py [--scene glass] [--spp 4] [--rounds 16]

Four compiled programs (256x256, float32), called in turn, their order reversed every other
round, medians:

- ``forward (render)``: ``jaxrt.render`` with no traced parameter, the forward-only program
  (lazy reads, levels written in place, tiles);
- ``forward (jit(loss))``: the loss with the parameters traced: the program ``value_and_grad``
  differentiates, without the gradient (whole-level reads, one batch). ``bench_mitsuba.py``'s
  gradient ratio is against this one, as Mitsuba's is against its own render without gradient
  tracking;
- ``value_and_grad`` in the scene's reflectances, and (glass) with ``glass.eta`` too.

Ratios are to the first line.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import bench_mitsuba as bm  # noqa: E402
import jaxrt  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="glass", choices=sorted(bm.CONFIG))
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=16)
    a = ap.parse_args(argv)
    cfg = bm.CONFIG[a.scene]
    _, scene = bm.load(a.scene, a.size)
    with jax.enable_x64(False):
        value = lambda k: jnp.asarray(scene.params[k], jnp.float32)
        refl = {k: value(k) for k in cfg["grad"]}
        full = dict(refl, **{k: value(k) for k in cfg["grad_ours"]})
        loss = lambda p, s: jnp.mean(jaxrt.render(scene, p, spp=a.spp, seed=s) ** 2)
        compiled = lambda f, p: (lambda c: lambda s: c(p, s))(jax.jit(f).lower(p, 0).compile())
        progs = {
            "forward (render)": lambda s: jaxrt.render(scene, spp=a.spp, seed=s),
            "forward (jit(loss))": compiled(loss, full),
            "value_and_grad, " + ", ".join(refl): compiled(jax.value_and_grad(loss), refl),
        }
        if cfg["grad_ours"]:
            progs["value_and_grad, " + ", ".join(full)] = compiled(jax.value_and_grad(loss), full)
        for fn in progs.values():  # warm-up: the first calls after a compile run slower
            for s in range(2):
                jax.block_until_ready(fn(s))
        times = {k: [] for k in progs}
        for r in range(a.rounds):
            order = list(progs.items()) if r % 2 == 0 else list(progs.items())[::-1]
            for k, fn in order:
                t0 = time.perf_counter()
                jax.block_until_ready(fn(r))
                times[k].append(time.perf_counter() - t0)
    base = statistics.median(times["forward (render)"])
    print(f"{a.scene}, {a.size}x{a.size}, spp {a.spp}, {a.rounds} rounds")
    print("| program | time (ms) | ratio |\n|---|---|---|")
    for k, ts in times.items():
        m = statistics.median(ts)
        print(f"| {k} | {m * 1e3:.1f} | {m / base:.2f}x |")


if __name__ == "__main__":
    main()
