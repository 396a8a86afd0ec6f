"""How far the AD derivative in eta is from the derivative of the rendered loss, when eta slides
high-contrast edges across the pixels.

    python benchmarks/eta_discontinuity.py [--size 64x48] [--spp 64] [--eta 1.45] [--target-eta 1.5]
                                           [--steps 1e-1,...,1e-8] [--float32]

The scene (``glass_checker_doc``): a glass sphere (eta 1.5) in front of, and standing on, a
checker of black and white quads under a point light (hard shadows) and a little ambient light;
two bounces through the glass and a third for the floor's mirror-free shading are within
``max_depth`` 4. Samples are stratified with a fixed seed, so every render (the target, the
loss and its finite differences) uses the same sample positions: the finite difference is taken
on one fixed piecewise-smooth function of eta.

The loss is ``L(eta) = sum (I(eta) - T)^2`` with ``T = I(1.5)``, evaluated at eta 1.45. The
table gives ``jax.grad`` of L (automatic differentiation of the point samples: it sees how each
sample's radiance changes while it keeps hitting the same surface, never a sample crossing an
edge) against central differences ``(L(eta + h) - L(eta - h)) / 2h``, and their relative error.
Large steps average over many edge crossings and measure the derivative of the antialiased
loss; small steps see no crossing at all (and then agree with AD) or one (and then jump).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the checkout's packages

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxrt  # noqa: E402

STEPS = "1e-1,3e-2,1e-2,3e-3,1e-3,3e-4,1e-4,1e-5,1e-6,1e-7,1e-8"


def glass_checker_doc(width=64, height=48, spp=64, tiles=8, size=4.0, seed=0):
    """A glass sphere on a ``tiles x tiles`` checker of quads (white 0.9 / black 0.02) seen from
    above and in front, the far half of the checker behind the sphere."""
    s = size / tiles
    shapes = []
    for i in range(tiles):
        for j in range(tiles):
            shapes.append({"type": "quad", "corner": [-size / 2 + j * s, 0, -size / 2 + i * s],
                           "edge1": [0, 0, s], "edge2": [s, 0, 0],
                           "material": "white" if (i + j) % 2 else "black"})
    shapes.append({"type": "sphere", "center": [0, 0.6, 0.2], "radius": 0.6, "material": "glass"})
    return {
        "camera": {"eye": [0, 1.4, 3.0], "look_at": [0, 0.4, 0], "up": [0, 1, 0], "fov": 40,
                   "width": width, "height": height},
        "render": {"spp": spp, "sampler": "stratified", "seed": seed, "max_depth": 4},
        "background": [0.1, 0.15, 0.3],
        "ambient": 0.3,
        "materials": {"white": {"rho": 0.9}, "black": {"rho": 0.02},
                      "glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5}},
        "shapes": shapes,
        "lights": [{"type": "point", "position": [1.5, 3.0, 2.0], "power": 60}],
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="64x48")
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--eta", type=float, default=1.45)
    ap.add_argument("--target-eta", type=float, default=1.5)
    ap.add_argument("--steps", default=STEPS)
    ap.add_argument("--float32", action="store_true", help="render in float32 (default float64, for clean differences)")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", not args.float32)
    dt = jnp.result_type(float)
    w, h = (int(x) for x in args.size.lower().split("x"))
    scene = jaxrt.scene_from_dict(glass_checker_doc(w, h, args.spp))
    render = jax.jit(lambda eta: jaxrt.render(scene, {"glass.eta": eta}))
    target = render(jnp.asarray(args.target_eta, dt))
    loss = jax.jit(lambda eta: jnp.sum((render(eta) - target) ** 2))
    grad = jax.jit(jax.grad(lambda eta: jnp.sum((render(eta) - target) ** 2)))
    eta = jnp.asarray(args.eta, dt)
    t0 = time.perf_counter()
    value = float(loss(eta))
    t1 = time.perf_counter()
    g = float(grad(eta))
    t2 = time.perf_counter()
    print(f"scene: glass sphere on an 8x8 checker, {w}x{h}, spp {args.spp} stratified (seed 0), max_depth 4, "
          f"{jnp.dtype(dt).name}, jax {jax.__version__}, {jax.devices()[0].platform}")
    print(f"loss L(eta) = sum (I(eta) - I({args.target_eta}))^2 at eta = {args.eta}: L = {value:.6g} "
          f"(first loss {t1 - t0:.1f} s, first grad {t2 - t1:.1f} s, compile included)")
    # the edge-aware alternative (jaxrt._edge): the eta tangent is a central difference of the
    # antialiased image at a step chosen from the pixel footprint
    try:
        edge = jax.jit(jax.grad(lambda eta: jnp.sum((jaxrt.render(scene, {"glass.eta": eta}, edge_grad="fd")
                                                      - target) ** 2)))
        g_edge = float(edge(eta))
    except TypeError:  # a renderer without edge_grad
        g_edge = float("nan")
    print(f"AD: dL/deta = jax.grad = {g:.6g};  edge-aware, render(..., edge_grad='fd'): {g_edge:.6g}")
    print()
    print("| step h | central difference FD = (L(eta+h) - L(eta-h)) / 2h | AD - FD | relative error of AD, "
          "abs(AD - FD) / abs(FD) | relative error of edge_grad='fd' |")
    print("|---|---|---|---|---|")
    for step in (float(s) for s in args.steps.split(",")):
        fd = (float(loss(eta + step)) - float(loss(eta - step))) / (2 * step)
        rel = abs(g - fd) / abs(fd) if fd != 0 else float("inf")
        rel_edge = abs(g_edge - fd) / abs(fd) if fd != 0 else float("inf")
        print(f"| {step:.0e} | {fd:.6g} | {g - fd:.4g} | {rel:.3g} | {rel_edge:.3g} |", flush=True)


if __name__ == "__main__":
    main()
