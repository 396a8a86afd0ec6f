"""Render and gradient of the bundled scene compiled for the host's ISA against AVX2
(``--xla_cpu_max_isa=AVX2``, what ``jaxrt.enable_cache`` sets on an AVX-512 CPU: see
``jaxrt/_compat.py``), each in a fresh process (XLA reads its flags when the backend starts),
alternated round by round.

    python benchmarks/bench_isa.py [--rounds 3] [--size 160x120]

Prints a Markdown table: first call (trace + compile + run) and steady time (median of 5) of
the forward render and of the gradient of the sum of squares in ``glass.eta`` and ``plastic.p``
(float64, spp 4, max_depth 4), medians over the rounds, and the largest difference of the
images.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

CHILD = r"""
import json, sys, time
import jax, jax.numpy as jnp, numpy as np
import jaxrt
jax.config.update("jax_enable_x64", True)
w, h = map(int, sys.argv[1].split("x"))
doc = json.load(open(sys.argv[2])); doc["camera"].update(width=w, height=h)
s = jaxrt.scene_from_dict(doc)
p0 = {"glass.eta": jnp.asarray(1.45), "plastic.p": jnp.asarray(40.0)}
f = jax.jit(lambda p: jaxrt.render(s, p))
g = jax.jit(jax.grad(lambda p: jnp.sum(jaxrt.render(s, p) ** 2)))
out = {}
for name, fn in (("render", f), ("grad", g)):
    t = time.perf_counter(); r = jax.block_until_ready(fn(p0)); first = time.perf_counter() - t
    ts = []
    for _ in range(5):
        t = time.perf_counter(); jax.block_until_ready(fn(p0)); ts.append(time.perf_counter() - t)
    out[name] = (first, float(np.median(ts)))
np.save(sys.argv[3], np.asarray(f(p0)))
print(json.dumps(out))
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--size", default="160x120")
    args = ap.parse_args()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    scene = os.path.join(root, "jaxrt", "scenes", "default.json")
    settings = {"host ISA": "", "AVX2": "--xla_cpu_max_isa=AVX2"}
    runs = {k: [] for k in settings}
    images = {}
    for _ in range(args.rounds):
        for name, flag in settings.items():
            env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + flag).strip(),
                       JAXRT_NO_CACHE="1")
            npy = os.path.join("/tmp", f"bench_isa_{name.replace(' ', '_')}.npy")
            r = subprocess.run([sys.executable, "-c", CHILD, args.size, scene, npy], env=env,
                               capture_output=True, text=True, check=True)
            runs[name].append(json.loads(r.stdout.strip().splitlines()[-1]))
            images[name] = npy
    import numpy as np

    diff = float(np.max(np.abs(np.load(images["host ISA"]) - np.load(images["AVX2"]))))
    print(f"bundled scene {args.size}, spp 4, max_depth 4, float64; medians of {args.rounds} rounds\n")
    print("| code | render first (s) | render (ms) | gradient first (s) | gradient (ms) |")
    print("|---|---|---|---|---|")
    for name, rs in runs.items():
        med = lambda k, i: statistics.median(r[k][i] for r in rs)
        print(f"| {name} | {med('render', 0):.2f} | {med('render', 1) * 1e3:.0f} | {med('grad', 0):.2f} "
              f"| {med('grad', 1) * 1e3:.0f} |")
    print(f"\nlargest difference of the two images: {diff:.3g}")


if __name__ == "__main__":
    main()
