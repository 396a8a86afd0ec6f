"""What each of ``jaxrt._tricks`` buys: forward and gradient times with every trick, with none, and
with each one off in turn, on the Mitsuba comparison scenes and the bundled scene.

    python benchmarks/bench_tricks.py [--scenes diffuse,mirror,glass,default] [--size 128] [--spp 4]
                                      [--rounds 5] [--out docs/bench/tricks.md]

One process: every configuration's programs are compiled first (a forward render, ``jaxrt.render``
as a user calls it, and ``jax.jit(jax.value_and_grad(loss))`` of ``mean((image - target)^2)``
w.r.t. the scene's ``bench_mitsuba.py`` gradient parameters, ``glass.eta`` included on the glass
scene; the four fitted parameters on the bundled one), then timed in interleaved rounds (each
round calls every configuration once, so a drifting machine drifts for all). The figure is the
median time of a configuration divided by the median time with every trick on, in float32 as
users render. A trick is worth keeping where switching it off costs at least 10% on one of these.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import jaxrt  # noqa: E402
from jaxrt import _tricks  # noqa: E402

import bench_mitsuba as bm  # noqa: E402

GRADS = {"diffuse": ("clay.rho",), "mirror": ("gold.rho_r",),
         "glass": ("mirror.rho_r", "glass.rho_t", "glass.eta"),
         "default": ("plastic.rho", "plastic.rho_s", "plastic.p", "glass.eta")}


def configs(only=None):
    """(name, names switched off) with every trick, with none, and each one off (or only the
    tricks named in ``only``, each off in turn)."""
    if only:
        return [("all tricks", None)] + [(f"without {t}", (t,)) for t in only]
    out = [("all tricks", None), ("plain (JAXRT_PLAIN=1)", ())]
    out += [(f"without {t}", (t,)) for t in _tricks.TRICKS]
    return out


def context(off):
    if off is None:
        return contextlib.nullcontext()
    return jaxrt.plain(*off)


def programs(name, size, spp, off):
    doc, scene = bm.load(name, size)
    keys = GRADS[name]
    with jax.enable_x64(False), context(off):
        p0 = {k: jnp.asarray(v, jnp.float32) for k, v in jaxrt.parameters(scene).items() if k in keys}
        target = jnp.full((size, size, 3), 0.25, jnp.float32)
        loss = lambda p, seed: jnp.mean((jaxrt.render(scene, p, spp=spp, seed=seed) - target) ** 2)
        vg = jax.jit(jax.value_and_grad(loss))

        def forward(seed):
            with jax.enable_x64(False), context(off):
                return jax.block_until_ready(jaxrt.render(scene, spp=spp, seed=seed))

        def gradient(seed):
            with jax.enable_x64(False):
                return jax.block_until_ready(vg(p0, seed))

        t0 = time.perf_counter()
        forward(0)
        f_compile = time.perf_counter() - t0
        t0 = time.perf_counter()
        gradient(0)
        g_compile = time.perf_counter() - t0
    return forward, gradient, f_compile, g_compile


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="diffuse,mirror,glass,default")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--only", default=None, help="comma-separated tricks: only these, each off in turn")
    ap.add_argument("--out", default=None, help="also write the table (Markdown) here")
    a = ap.parse_args(argv)
    only = [t.strip() for t in a.only.split(",")] if a.only else None
    unknown = sorted(set(only or ()) - set(_tricks.TRICKS))
    if unknown:
        ap.error(f"--only: unknown trick(s) {unknown}; the tricks are {list(_tricks.TRICKS)}")
    cfgs = configs(only)
    rows = []
    for name in a.scenes.split(","):
        progs = []
        for label, off in cfgs:
            f, g, fc, gc = programs(name, a.size, a.spp, off)
            f(1), g(1)  # warm
            progs.append((label, f, g, fc, gc))
            print(f"{name}: {label}: first forward {fc:.1f} s, first gradient {gc:.1f} s", flush=True)
        times = {label: ([], []) for label, *_ in progs}
        for r in range(a.rounds):
            for label, f, g, *_ in progs:
                t0 = time.perf_counter(); f(2 + r); times[label][0].append(time.perf_counter() - t0)
                t0 = time.perf_counter(); g(2 + r); times[label][1].append(time.perf_counter() - t0)
        base_f, base_g = (statistics.median(v) for v in times[cfgs[0][0]])
        for label, f, g, fc, gc in progs:
            mf, mg = (statistics.median(v) for v in times[label])
            rows.append((name, label, mf * 1e3, mf / base_f, mg * 1e3, mg / base_g, fc, gc))
    head = ("| scene | configuration | forward ms | x all | gradient ms | x all | first forward s | first gradient s |\n"
            "|---|---|---|---|---|---|---|---|")
    lines = [head] + [f"| {n} | {l} | {mf:.1f} | {rf:.2f} | {mg:.1f} | {rg:.2f} | {fc:.1f} | {gc:.1f} |"
                      for n, l, mf, rf, mg, rg, fc, gc in rows]
    table = "\n".join(lines)
    print(f"\n{a.size}x{a.size}, spp {a.spp}, float32, median of {a.rounds} interleaved rounds; jax {jax.__version__}\n")
    print(table)
    if a.out:
        from jaxrt.io import atomic_write

        text = (f"{a.size}x{a.size}, spp {a.spp}, float32, median of {a.rounds} interleaved rounds, "
                f"jax {jax.__version__}: `python benchmarks/bench_tricks.py --size {a.size} --spp {a.spp}`\n\n{table}\n")
        with atomic_write(a.out, "w") as fh:
            fh.write(text)


if __name__ == "__main__":
    main()
