"""A 256x256 texture (scikit-image's astronaut) fitted from 8 views of 256x256 (issue 25): the
memory peak and the time per LM step, with the fit's progress bar on stderr.

    python benchmarks/bench_texture_large.py [--texture 256] [--size 256] [--views 8] [--spp 1] [--steps 3]

The views circle a textured floor quad at two heights (a point light and ambient light), spp 1
(pixel centres), max_depth 1, float64, targets rendered from the true texture. Prints one table
row: texels, pixels, steps, the seconds to the first step (compiles), the mean seconds per step
after it, the texel RMSE reached, and the peak resident memory of the process (``ru_maxrss``).
"""

from __future__ import annotations

import argparse
import math
import resource
import time

import numpy as np


def views(n: int, size: int, texture: int) -> list[dict]:
    out = []
    for k in range(n):
        a = 2 * math.pi * k / n
        h = 2.4 if k % 2 == 0 else 1.6
        out.append({"format": 1,
                    "camera": {"eye": [1.7 * math.sin(a), h, 1.7 * math.cos(a)], "look_at": [0, 0, 0],
                               "up": [0, 1, 0], "fov": 60, "width": size, "height": size},
                    "render": {"spp": 1, "sampler": "center", "max_depth": 1}, "ambient": 0.5,
                    "materials": {"floor": {"rho": {"texture": {"width": texture, "height": texture, "value": 0.5}}}},
                    "shapes": [{"type": "quad", "corner": [-1, 0, 1], "edge1": [2, 0, 0], "edge2": [0, 0, -2],
                                "material": "floor"}],
                    "lights": [{"type": "point", "position": [0, 3, 0.5], "power": 80}]})
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--texture", type=int, default=256)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--spp", type=int, default=1)
    ap.add_argument("--steps", type=int, default=3)
    args = ap.parse_args()
    import jax
    import skimage.data
    import skimage.transform

    import fitting
    import jaxrt

    jax.config.update("jax_enable_x64", True)
    truth = np.clip(skimage.transform.resize(skimage.data.astronaut(), (args.texture, args.texture),
                                             anti_aliasing=True), 0.02, 0.98)
    docs = views(args.views, args.size, args.texture)
    for d in docs:
        d["render"]["spp"] = args.spp
    scenes = [jaxrt.scene_from_dict(d) for d in docs]
    targets = [np.asarray(jaxrt.render(s, {"floor.rho": truth})) for s in scenes]
    trace = []
    t0 = time.perf_counter()
    res = fitting.fit(scenes, targets, ["floor.rho"], max_steps=args.steps,
                      callback=lambda it: trace.append((time.perf_counter() - t0, it.values["floor.rho"])))
    seen = ~res.unseen["floor.rho"]
    rmse = float(np.sqrt(np.mean((res.recovered["floor.rho"] - truth)[seen] ** 2)))
    first = trace[1][0] if len(trace) > 1 else float("nan")
    per = (trace[-1][0] - first) / (len(trace) - 2) if len(trace) > 2 else float("nan")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB (Linux)
    print("| texels | views x pixels | spp | steps | to the first step (s) | per step after (s) | texel RMSE "
          "(seen) | unseen texels | peak RSS (GiB) |")
    print("|---|---|---|---|---|---|---|---|---|")
    print(f"| {args.texture}x{args.texture} | {args.views} x {args.size}x{args.size} | {args.spp} | {res.steps} | "
          f"{first:.1f} | {per:.1f} | {rmse:.2e} | {int((~seen).sum())} | {peak:.2f} |")


if __name__ == "__main__":
    main()
