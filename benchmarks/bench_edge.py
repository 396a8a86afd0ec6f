"""Edge-aware eta derivatives (``jaxrt.render(..., edge_grad="fd")``) against plain AD.

    python benchmarks/bench_edge.py [--width 64 --height 48] [--spps 4,16,64] [--etas 1.3,1.4,1.6,1.8]
                                    [--repeats 3] [--no-fit] [--fit-spp 4] [--x32]

The scene is the test scene of ``tests/test_edge_gradients.py``: a glass sphere (eta 1.5) over a
high-contrast checker of quads, ambient light, two bounces, stratified samples. The loss is the
sum of squared differences to a clean target at eta 1.5 rendered with the same settings.

Table 1, per spp and method: the time of one ``jax.grad`` of the loss in eta (compiled program
warm, median of ``--repeats``), its ratio to plain AD's, and the relative error of the gradient
against ``2 sum (I - T) D_256`` where ``D_256`` is the central difference of a 256-spp render
(``grid`` sampler, 16 x 16 samples per pixel): at the method's own step (the sampling error
alone) and at the reference step ``h_ref`` (the auto step for spp 64, which moves the edges across
about 6 sample spacings of the 256-spp render). Mean and max over ``--etas``. Rows ``fd h/2`` and
``fd 2h`` show the step choice.

Table 2 (unless ``--no-fit``): a fit of eta from 1.1, 1.3, 1.6, 2.0 and 2.5 at ``--fit-spp``:
Gauss-Newton on the scalar with a line search on the loss (the same as the test's), with each
derivative: the final error, iterations, derivative evaluations (a ``jax.jvp``: one render plus
two for ``fd``, or one AD tangent) and line-search renders.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the checkout's packages

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxrt  # noqa: E402
from jaxrt import _edge  # noqa: E402

ETA_TRUE = 1.5
STARTS = (1.1, 1.3, 1.6, 2.0, 2.5)


def checker_doc(width=64, height=48, tiles=4, size=3.0):
    """The scene of tests/test_edge_gradients.py."""
    s = size / tiles
    shapes = [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "white"}]
    for i in range(tiles):
        for j in range(tiles):
            if (i + j) % 2:
                shapes.append({"type": "quad", "corner": [-size / 2 + j * s, 1e-3, -size / 2 + i * s],
                               "edge1": [0, 0, s], "edge2": [s, 0, 0], "material": "black"})
    shapes.append({"type": "sphere", "center": [0, 0.5, 0], "radius": 0.5, "material": "glass"})
    return {
        "camera": {"eye": [0, 1.3, 2.4], "look_at": [0, 0.35, 0], "up": [0, 1, 0], "fov": 45,
                   "width": width, "height": height},
        "render": {"spp": 4, "sampler": "stratified", "max_depth": 2},
        "background": [0.1, 0.15, 0.3],
        "ambient": 1.0,
        "materials": {"white": {"rho": 0.9}, "black": {"rho": 0.05},
                      "glass": {"rho_r": 1, "rho_t": 1, "eta": ETA_TRUE}},
        "shapes": shapes,
    }


def make(scene, spp, dtype, **kw):
    def render(eta, **more):
        return jaxrt.render(scene, {"glass.eta": jnp.asarray(eta, dtype)}, spp=spp, **kw, **more)
    return render


def timed(fn, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return out, first, statistics.median(times)


def gradient_table(scene, args, dtype):
    h_ref = _edge.auto_step(scene, 64, "glass.eta")
    ref_render = make(scene, 256, dtype, sampler="grid")
    refs: dict[tuple[float, float], np.ndarray] = {}

    def d_ref(eta, h):
        if (eta, h) not in refs:
            hi, lo = (np.asarray(ref_render(eta + s), np.float64) for s in (h, -h))
            refs[eta, h] = (hi - lo) / (2 * h)
        return refs[eta, h]

    rows = []
    for spp in args.spps:
        render = make(scene, spp, dtype)
        target = render(ETA_TRUE)
        h = _edge.auto_step(scene, spp, "glass.eta")
        methods = [("ad", "ad", None), ("fd (auto)", "fd", h), ("fd h/2", "fd", h / 2), ("fd 2h", "fd", 2 * h)]
        base = None
        for name, mode, step in methods:
            kw = {"edge_grad": mode} if step is None else {"edge_grad": mode, "edge_step": step}
            grad = jax.grad(lambda e: jnp.sum((render(e, **kw) - target) ** 2))
            own, at_ref, firsts, times = [], [], [], []
            for eta in args.etas:
                g, first, t = timed(lambda: grad(jnp.asarray(eta, dtype)), args.repeats)
                firsts.append(first), times.append(t)
                w = 2 * (np.asarray(render(eta), np.float64) - np.asarray(target, np.float64))
                g = float(g)
                if step is not None:
                    own.append(abs(g / float(np.sum(w * d_ref(eta, step))) - 1))
                at_ref.append(abs(g / float(np.sum(w * d_ref(eta, h_ref))) - 1))
            t = statistics.median(times)
            base = t if mode == "ad" else base
            rows.append((spp, name, step, t, t / base, firsts[0], own, at_ref))
            stats = lambda e: f"{np.mean(e):.3f} / {np.max(e):.3f}" if e else "-"
            print(f"| {spp} | {name} | {'-' if step is None else f'{step:.4f}'} | {t * 1e3:.0f} | {t / base:.2f} | "
                  f"{firsts[0]:.1f} | {stats(own)} | {stats(at_ref)} |", flush=True)
    return rows


def newton(residual_and_jacobian, loss, x, lo=1.01, hi=3.0, max_iter=40, xtol=1e-9):
    """The scalar Gauss-Newton with a doubling/halving line search of tests/test_edge_gradients.py."""
    r, jac = residual_and_jacobian(x)
    current = float(r @ r)
    it = 0
    for it in range(1, max_iter + 1):
        g, hess = float(jac @ r), float(jac @ jac)
        if hess == 0 or g == 0:
            break
        s = -g / hess
        at = lambda t: min(max(x + t * s, lo), hi)
        best, best_loss, t = None, current, 1.0
        for _ in range(12):
            if best is not None and at(t) == best:
                break
            value = loss(at(t))
            if value < best_loss:
                best, best_loss = at(t), value
            elif best is not None:
                break
            t *= 2
        t = 1.0
        while best is None and t > 1e-9:
            t /= 2
            value = loss(at(t))
            if value < current:
                best, best_loss = at(t), value
        if best is None:
            break
        step, x, current = best - x, best, best_loss
        if abs(step) < xtol or current == 0:
            break
        r, jac = residual_and_jacobian(x)
    return x, it, current


def fit_table(scene, args, dtype):
    render = make(scene, args.fit_spp, dtype)
    target = np.asarray(render(ETA_TRUE), np.float64)
    one = jnp.asarray(1.0, dtype)
    for mode in ("ad", "fd"):
        count = {"jvp": 0, "loss": 0}

        def residual_and_jacobian(x):
            count["jvp"] += 1
            image, d = jax.jvp(lambda e: render(e, edge_grad=mode), (jnp.asarray(x, dtype),), (one,))
            return np.ravel(np.asarray(image, np.float64) - target), np.ravel(np.asarray(d, np.float64))

        def loss(x):
            count["loss"] += 1
            return float(np.sum((np.asarray(render(x), np.float64) - target) ** 2))

        residual_and_jacobian(1.4)  # compile
        for start in STARTS:
            count.update(jvp=0, loss=0)
            t0 = time.perf_counter()
            eta, iters, final = newton(residual_and_jacobian, loss, start)
            wall = time.perf_counter() - t0
            ok = "yes" if abs(eta - ETA_TRUE) < 1e-5 else "no"
            print(f"| {mode} | {start} | {eta:.9f} | {abs(eta - ETA_TRUE):.1e} | {ok} | {iters} | {count['jvp']} | "
                  f"{count['loss']} | {final:.3g} | {wall:.1f} |", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--height", type=int, default=48)
    ap.add_argument("--spps", default="4,16,64")
    ap.add_argument("--etas", default="1.3,1.4,1.6,1.8")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-fit", action="store_true")
    ap.add_argument("--fit-spp", type=int, default=4)
    ap.add_argument("--x32", action="store_true", help="float32 (default float64)")
    args = ap.parse_args()
    args.spps = [int(s) for s in args.spps.split(",")]
    args.etas = [float(e) for e in args.etas.split(",")]
    jax.config.update("jax_enable_x64", not args.x32)
    dtype = jnp.result_type(float)
    scene = jaxrt.scene_from_dict(checker_doc(args.width, args.height))
    r = _edge.footprint(scene, "glass")
    print(f"glass sphere over a checker, {args.width}x{args.height}, {jnp.dtype(dtype).name}, jax {jax.__version__}, "
          f"{jax.devices()[0].platform}, {os.cpu_count()} CPUs; footprint of the sphere {r:.1f} px; "
          f"h_ref = {_edge.auto_step(scene, 64, 'glass.eta'):.4f}; etas {args.etas}, target {ETA_TRUE}")
    print()
    print("| spp | method | step h | grad (ms) | x AD | first call (s) | rel. err vs FD-256 same h (mean / max) "
          "| rel. err vs FD-256 h_ref (mean / max) |")
    print("|---|---|---|---|---|---|---|---|")
    gradient_table(scene, args, dtype)
    if not args.no_fit:
        print()
        print(f"Fits of eta (truth {ETA_TRUE}), spp {args.fit_spp}, clean target; success = within 1e-5")
        print()
        print("| derivative | start | final eta | error | success | iterations | derivatives | loss renders "
              "| final loss | time (s) |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        fit_table(scene, args, dtype)


if __name__ == "__main__":
    main()
