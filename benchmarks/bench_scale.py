"""Scale-out benchmark: render and gradient time against device count, and render time against tile size.

    python benchmarks/bench_scale.py [--size 160x120] [--spp 4]

Each device count runs in its own process (XLA_FLAGS=--xla_force_host_platform_device_count=N
must be set before jax starts). On a CPU the forced devices share the same cores, so this
shows the overhead of sharding, not a speed-up; on several GPUs the same code splits the work.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _child(ndev: int, size: str, spp: int, tiles: list[int]) -> dict:
    import jax
    import jax.numpy as jnp

    import jaxrt

    w, h = (int(v) for v in size.split("x"))
    doc = json.load(open(os.path.join(ROOT, "jaxrt", "scenes", "default.json")))
    doc["camera"].update(width=w, height=h)
    scene = jaxrt.scene_from_dict(doc)
    mesh = jax.make_mesh((ndev,), ("rows",)) if ndev > 1 else None

    def med(fn, n=3):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        first = time.perf_counter() - t0
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            ts.append(time.perf_counter() - t0)
        return first, statistics.median(ts)

    out = {"devices": ndev, "platform": jax.devices()[0].platform}
    out["render_first"], out["render"] = med(lambda: jaxrt.render(scene, spp=spp, mesh=mesh))
    grad = jax.grad(lambda e: jnp.sum(jaxrt.render(scene, {"glass.eta": e, "plastic.rho": jnp.asarray([0.6, 0.1, 0.1])},
                                                   spp=spp, mesh=mesh) ** 2))
    out["grad_first"], out["grad"] = med(lambda: grad(1.5))
    if ndev == 1:
        out["tiles"] = {t: med(lambda: jaxrt.render(scene, spp=spp, tile=t, progress=False))[1] for t in tiles}
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--devices", default="1,2,4")
    ap.add_argument("--tiles", default="8,16,32,64")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    tiles = [int(t) for t in args.tiles.split(",")]
    if args.child:
        print(json.dumps(_child(args.child, args.size, args.spp, tiles)))
        return
    rows = []
    for n in (int(x) for x in args.devices.split(",")):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
        proc = subprocess.run([sys.executable, __file__, "--child", str(n), "--size", args.size, "--spp", str(args.spp),
                               "--tiles", args.tiles], env=env, capture_output=True, text=True, check=True)
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    base = rows[0]
    print(f"bundled scene at {args.size}, spp {args.spp}, platform {base['platform']}, {os.cpu_count()} cores\n")
    print("| devices | render (ms) | vs 1 device | grad (ms) | vs 1 device | first render (s) | first grad (s) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['devices']} | {r['render'] * 1e3:.0f} | {r['render'] / base['render']:.2f} | {r['grad'] * 1e3:.0f} | "
              f"{r['grad'] / base['grad']:.2f} | {r['render_first']:.1f} | {r['grad_first']:.1f} |")
    print("\n| tile (rows) | render (ms) | vs untiled |")
    print("|---|---|---|")
    for t, v in base["tiles"].items():
        print(f"| {t} | {v * 1e3:.0f} | {v / base['render']:.2f} |")


if __name__ == "__main__":
    main()
