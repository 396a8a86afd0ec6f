"""The two-view texture fit of issue 25: a 24x16 photograph (scikit-image's astronaut) on a
floor, two 128x96 views at spp 4 (stratified), recovered from a constant 0.5 start. Prints the
time to a texel RMSE of 2e-2, 1e-2 and 5e-3 (seconds since the fit's start, compiles included;
L-BFGS runs as one optimistix program, so it reports only its end), for each solver.

    python benchmarks/bench_texture_fit.py [--solvers lm,lbfgs] [--cold]

``--cold`` turns the persistent compilation cache off (every program compiled in this process).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def views():
    return [{"format": 1,
             "camera": {"eye": eye, "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 50, "width": 128, "height": 96},
             "render": {"spp": 4, "sampler": "stratified", "max_depth": 1}, "ambient": 0.3,
             "materials": {"floor": {"rho": {"texture": {"width": 24, "height": 16, "value": 0.5}}}},
             "shapes": [{"type": "quad", "corner": [-1.5, 0, 1], "edge1": [3, 0, 0], "edge2": [0, 0, -2],
                         "material": "floor"}],
             "lights": [{"type": "point", "position": [0, 3, 1], "power": 60}]}
            for eye in ([0, 2.2, 1.8], [0.8, 2.0, -1.5])]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--solvers", default="lm,lbfgs")
    ap.add_argument("--cold", action="store_true")
    args = ap.parse_args()
    if args.cold:
        os.environ["JAXRT_NO_CACHE"] = "1"
    import jax
    import skimage.data
    import skimage.transform

    import fitting
    import jaxrt

    jax.config.update("jax_enable_x64", True)
    if not args.cold:
        jaxrt.enable_cache()
    truth = np.clip(skimage.transform.resize(skimage.data.astronaut(), (16, 24), anti_aliasing=True), 0.02, 0.98)
    scenes = [jaxrt.scene_from_dict(v) for v in views()]
    targets = [np.asarray(jaxrt.render(s, {"floor.rho": truth})) for s in scenes]
    print("| solver | steps | time (s) | RMSE 2e-2 at (s) | 1e-2 at (s) | 5e-3 at (s) | final RMSE |")
    print("|---|---|---|---|---|---|---|")
    for solver in args.solvers.split(","):
        trace = []  # (elapsed, texel RMSE) after every step

        def callback(it):
            trace.append((it.elapsed, float(np.sqrt(np.mean((it.values["floor.rho"] - truth) ** 2)))))

        t0 = time.perf_counter()
        res = fitting.fit(scenes, targets, ["floor.rho"], solver=solver, max_steps=300 if solver == "lbfgs" else 30,
                          callback=callback)
        wall = time.perf_counter() - t0
        reach = lambda level: next((f"{t:.1f}" for t, e in trace if e < level), "n/a")
        print(f"| {solver} | {res.steps} | {wall:.1f} | {reach(2e-2)} | {reach(1e-2)} | {reach(5e-3)} | "
              f"{trace[-1][1]:.2e} |")


if __name__ == "__main__":
    main()
