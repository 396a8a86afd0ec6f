"""Size and compile cost of the depth-8 gradient: staged equations, trace, lower and XLA compile.

    python benchmarks/bench_compile.py [--scene glass] [--size 256] [--depth 8] [--rounds 3]
                                       [--baseline REV]

The program is ``jax.jit(jax.value_and_grad(loss))`` of the ``benchmarks/bench_mitsuba.py``
scene (``glass``: mirrors and a glass sphere; spp 1, float32) in ``glass.eta``, ``glass.rho_t``
and ``mirror.rho_r``, the one that bench's "compile time of a depth-8 gradient" line measures as
first call minus steady call. Here each stage is timed apart, with ``jax.clear_caches()``
before each round: trace (``jit(...).trace``), lower (``.lower()``) and XLA compile
(``.compile()``), and the staged equations are counted (``jax.make_jaxpr``, nested programs
included), forward and gradient.

``--baseline REV`` (a git revision of this repository) adds the same measurements of that
revision's ``jaxrt``, extracted to a temporary folder and imported under another name, in the
same process and interleaved round by round with the working tree's: on a shared machine whose
speed drifts, only such a comparison is fair.
"""

from __future__ import annotations

import argparse
import importlib
import os
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)  # the checkout's packages
sys.path.insert(0, HERE)

import jax  # noqa: E402
import jax.extend as jex  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import bench_mitsuba as bm  # noqa: E402


def baseline_package(rev: str, folder: str) -> str:
    """Extract ``jaxrt/`` at ``rev`` into ``folder`` as package ``jaxrt_<rev>``; its name."""
    name = "jaxrt_" + "".join(c if c.isalnum() else "_" for c in rev)
    tar = subprocess.run(["git", "-C", ROOT, "archive", rev, "jaxrt"], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", folder], input=tar, check=True)
    os.rename(os.path.join(folder, "jaxrt"), os.path.join(folder, name))
    sys.path.insert(0, folder)
    return name


def count(jaxpr) -> int:
    n = 0
    for e in jaxpr.eqns:
        n += 1 + sum(count(j) for j in jex.core.jaxprs_in_params(e.params))
    return n


def programs(pkg, doc, size, depth):
    scene = pkg.scene_from_dict(doc)
    keep = ("glass.eta", "mirror.rho_r", "glass.rho_t")
    p0 = {k: jnp.asarray(v, jnp.float32) for k, v in pkg.parameters(scene).items() if k in keep}
    target = jnp.zeros((size, size, 3), jnp.float32)

    def loss(p, seed):
        return jnp.mean((pkg.render(scene, p, spp=1, max_depth=depth, seed=seed) - target) ** 2)

    return loss, p0


def measure(pkg, doc, size, depth):
    loss, p0 = programs(pkg, doc, size, depth)
    jax.clear_caches()
    f = jax.jit(jax.value_and_grad(loss))
    t0 = time.perf_counter()
    traced = f.trace(p0, 0)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    lowered.compile()
    t3 = time.perf_counter()
    return t1 - t0, t2 - t1, t3 - t2


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="glass", help="a bench_mitsuba scene (diffuse, mirror, glass)")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--depth", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--baseline", help="git revision to compare with, in the same process")
    args = ap.parse_args(argv)

    doc, _ = bm.load(args.scene, args.size)
    variants = [("working tree", importlib.import_module("jaxrt"))]
    with tempfile.TemporaryDirectory() as tmp:
        if args.baseline:
            variants.insert(0, (args.baseline, importlib.import_module(baseline_package(args.baseline, tmp))))
        with jax.enable_x64(False):
            sizes = {}
            for label, pkg in variants:
                loss, p0 = programs(pkg, doc, args.size, args.depth)
                sizes[label] = (count(jax.make_jaxpr(lambda p: loss(p, 0))(p0).jaxpr),
                                count(jax.make_jaxpr(jax.value_and_grad(loss))(p0, 0).jaxpr))
            times = {label: [] for label, _ in variants}
            for r in range(args.rounds):
                for label, pkg in variants if r % 2 == 0 else variants[::-1]:  # alternate who goes first
                    times[label].append(measure(pkg, doc, args.size, args.depth))
                    print(f"round {r + 1} {label}: trace {times[label][-1][0]:.2f} s, lower {times[label][-1][1]:.2f} s, "
                          f"compile {times[label][-1][2]:.2f} s", file=sys.stderr, flush=True)

    print(f"\n{args.scene}, {args.size}x{args.size}, max_depth {args.depth}, spp 1, float32, value_and_grad; "
          f"jax {jax.__version__}, medians of {args.rounds} rounds (s)\n")
    print("| code | equations (forward) | equations (gradient) | trace | lower | XLA compile | total |")
    print("|---|---|---|---|---|---|---|")
    for label, _ in variants:
        med = [statistics.median(t[k] for t in times[label]) for k in range(3)]
        print(f"| {label} | {sizes[label][0]} | {sizes[label][1]} | {med[0]:.2f} | {med[1]:.2f} | {med[2]:.2f} | "
              f"{statistics.median(sum(t) for t in times[label]):.2f} |")


if __name__ == "__main__":
    main()
