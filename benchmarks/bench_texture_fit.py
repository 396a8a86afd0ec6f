"""The two-view texture fit of issue 25: a 24x16 photograph (scikit-image's astronaut) on a
floor, two 128x96 views at spp 4 (stratified), one point light, recovered from a constant 0.5
start. Prints the time to a texel RMSE of 2e-2, 1e-2 and 5e-3 (seconds since the fit's start,
compiles included; L-BFGS runs as one optimistix program, so it reports only its end), for each
solver, cold (the first fit in the process) and warm (the same fit again: nothing compiled), and
for Mitsuba 3 on the same problem in the same run: the same scenes through
``jaxrt_tools.mitsuba`` (the texture a ``bitmap``), ``prb`` (max_depth 2: direct light, as
ours), ``llvm_ad_rgb``, ``mi.ad.Adam`` on the texture's data clipped to [0, 1], spp 4 with a new
seed every iteration (its gradients are Monte Carlo estimates), both views per iteration, fitted
to the same targets (ours, float32), for each learning rate.

    python benchmarks/bench_texture_fit.py [--solvers lm,lbfgs] [--cold] [--mitsuba-lrs 0.01,0.03,0.1]
        [--mitsuba-iters 400]

``--cold`` turns the persistent compilation cache off (every program compiled in this process).
The scene has no ambient term (Mitsuba has none).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def views():
    return [{"format": 1,
             "camera": {"eye": eye, "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 50, "width": 128, "height": 96},
             "render": {"spp": 4, "sampler": "stratified", "max_depth": 1},
             "materials": {"floor": {"rho": {"texture": {"width": 24, "height": 16, "value": 0.5}}}},
             "shapes": [{"type": "quad", "corner": [-1.5, 0, 1], "edge1": [3, 0, 0], "edge2": [0, 0, -2],
                         "material": "floor"}],
             "lights": [{"type": "point", "position": [0, 3, 1], "power": 100}]}
            for eye in ([0, 2.2, 1.8], [0.8, 2.0, -1.5])]


def mitsuba_fit(docs, targets, truth, lr, iters, spp=4):
    """Mitsuba 3 (``prb``, ``mi.ad.Adam``) on the same views: ``[(elapsed, texel RMSE)]`` after
    every iteration (the first includes Dr.Jit's kernel compiles)."""
    import drjit as dr

    from jaxrt_tools import mitsuba as jm

    mi = jm._mitsuba("llvm_ad_rgb")
    scenes = []
    for d in docs:
        m = jm.to_mitsuba(d, integrator="path", max_depth=1)
        m["integrator"] = {"type": "prb", "max_depth": 2}
        scenes.append(mi.load_dict(m))
    params = [mi.traverse(sc) for sc in scenes]
    key = [k for k in params[0].keys() if k.endswith("reflectance.data")][0]
    tgts = [mi.TensorXf(np.asarray(t, np.float32)) for t in targets]
    opt = mi.ad.Adam(lr=lr)
    opt[key] = mi.TensorXf(np.full(np.shape(truth), 0.5, np.float32))
    trace, t0 = [], time.perf_counter()
    for it in range(iters):
        for p in params:
            p.update(opt)
        loss = 0
        for i, (sc, p, t) in enumerate(zip(scenes, params, tgts)):
            img = mi.render(sc, p, spp=spp, seed=2 * it + i)
            loss = loss + dr.mean(dr.square(img - t), axis=None)
        dr.backward(loss)
        opt.step()
        opt[key] = dr.clip(opt[key], 0.0, 1.0)
        texels = np.asarray(opt[key])
        trace.append((time.perf_counter() - t0, float(np.sqrt(np.mean((texels - truth) ** 2)))))
    return trace


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--solvers", default="lm,lbfgs")
    ap.add_argument("--cold", action="store_true")
    ap.add_argument("--mitsuba-lrs", default="0.01,0.03,0.1", help="Adam learning rates ('' for none)")
    ap.add_argument("--mitsuba-iters", type=int, default=400)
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
        for run in ("cold", "warm"):  # warm: the same fit again in this process, which compiles nothing
            trace = []  # (elapsed, texel RMSE) after every step

            def callback(it):
                trace.append((it.elapsed, float(np.sqrt(np.mean((it.values["floor.rho"] - truth) ** 2)))))

            t0 = time.perf_counter()
            res = fitting.fit(scenes, targets, ["floor.rho"], solver=solver,
                              max_steps=300 if solver == "lbfgs" else 30, callback=callback)
            wall = time.perf_counter() - t0
            reach = lambda level: next((f"{t:.1f}" for t, e in trace if e < level), "n/a")
            print(f"| {solver} ({run}) | {res.steps} | {wall:.1f} | {reach(2e-2)} | {reach(1e-2)} | {reach(5e-3)} | "
                  f"{trace[-1][1]:.2e} |", flush=True)
    for lr in [float(x) for x in args.mitsuba_lrs.split(",") if x]:
        trace = mitsuba_fit(views(), targets, truth, lr, args.mitsuba_iters)
        reach = lambda level: next((f"{t:.1f}" for t, e in trace if e < level), "n/a")
        best = min(e for _, e in trace)
        print(f"| Mitsuba 3 prb, Adam lr {lr} | {len(trace)} | {trace[-1][0]:.1f} | {reach(2e-2)} | {reach(1e-2)} | "
              f"{reach(5e-3)} | {trace[-1][1]:.2e} (best {best:.2e}) |", flush=True)


if __name__ == "__main__":
    main()
