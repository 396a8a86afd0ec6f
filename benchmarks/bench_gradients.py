"""Cost of gradients: forward render, reverse mode (``value_and_grad``), forward mode (``jacfwd``
in 4 parameters), their compile times and peak memory, for the bundled scene and a glass scene.

    python benchmarks/bench_gradients.py [--size 320x240] [--spp 4] [--depth 4] [--runs 5]
                                         [--scenes default,glass] [--memory-size 512x512]
                                         [--no-memory] [--x64]

Table 1 (per scene): compile time (trace + lower + XLA compile, seconds) and run time (median of
``--runs`` calls after a warm-up call, milliseconds) of

* ``forward``: ``render(scene, params)``;
* ``value_and_grad``: of ``mean((render(params) - 0.5)^2)`` in every parameter that is live in
  the scene (non-zero, and the eta of every material with Fresnel): the gradient a fit needs;
* ``jacfwd (4)``: the image's Jacobian in 4 scalar parameters (forward mode, 4 tangents at once);

with ``ratio`` = that time / the forward time, and the compiled program's temporary memory
(XLA's ``memory_analysis().temp_size_in_bytes``: the peak of the buffers it allocates besides its
arguments and outputs).

Table 2 (the bundled scene at ``--memory-size``, spp 4, depth 4 unless told otherwise): peak
memory of ``value_and_grad``: XLA's temporary memory with the integrator's per-level
``jax.checkpoint`` as it is, the same program compiled with the checkpoint removed (each level's
intermediates then all stay alive for the backward pass), and per ``max_depth``; then the
process's maximum resident set size (``ru_maxrss``) of one ``value_and_grad`` call, each
measured in a fresh child process.

The "glass" scene is the one of ``benchmarks/eta_discontinuity.py``: a glass sphere on an 8 x 8
checker of quads under a point light.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the checkout's packages
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxrt  # noqa: E402
from jaxrt import _integrator  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_SCENE = os.path.join(os.path.dirname(HERE), "jaxrt", "scenes", "default.json")
MiB = 2**20


def scene_doc(name, width, height, spp, depth):
    if name == "default":
        with open(DEFAULT_SCENE) as f:
            doc = json.load(f)
    elif name == "glass":
        from eta_discontinuity import glass_checker_doc

        doc = glass_checker_doc(width, height, spp)
    else:
        with open(name) as f:
            doc = json.load(f)
    doc["camera"].update(width=width, height=height)
    doc["render"] = {"spp": spp, "sampler": "stratified" if spp > 1 else "center", "seed": 0, "max_depth": depth}
    return doc


def live_params(scene):
    """Every parameter the scene uses (non-zero), plus every material's eta that is used."""
    every = jaxrt.parameters(scene)
    keep = {k: v for k, v in every.items() if np.any(np.asarray(v) != 0) and not k.endswith((".p", ".eta"))}
    for m, fres in zip(scene.materials, scene.fresnel):
        if np.any(np.asarray(every[f"{m}.rho_s"]) != 0):
            keep[f"{m}.p"] = every[f"{m}.p"]
        if fres != "none":
            keep[f"{m}.eta"] = every[f"{m}.eta"]
    return keep


def four_scalars(scene):
    """Four scalar parameters for forward mode: an eta, a rho channel, an exponent or rho_s, a light."""
    every = jaxrt.parameters(scene)
    names = []
    for m, fres in zip(scene.materials, scene.fresnel):
        if fres != "none":
            names.append(f"{m}.eta")
            break
    for m in scene.materials:
        if np.any(np.asarray(every[f"{m}.rho"]) != 0):
            names.append(f"{m}.rho[0]")
            break
    for m in scene.materials:
        if np.any(np.asarray(every[f"{m}.rho_s"]) != 0):
            names.append(f"{m}.p")
            break
    names += [k + "[0]" for k in every if k.startswith("lights[")][:1]
    for k in ("ambient[0]", "background[0]"):
        if len(names) < 4:
            names.append(k)
    return names[:4]


def compiled(fn, *args):
    """``(compiled program, seconds to trace + lower + compile)``."""
    t0 = time.perf_counter()
    c = jax.jit(fn).lower(*args).compile()
    return c, time.perf_counter() - t0


def median_time(c, args, runs):
    jax.block_until_ready(c(*args))  # warm-up
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(c(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def temp_mib(c):
    m = c.memory_analysis()
    return float("nan") if m is None else m.temp_size_in_bytes / MiB


def programs(scene, spp, depth):
    """The three functions benchmarked, and their arguments."""
    params = live_params(scene)
    render = lambda p: jaxrt.render(scene, p, spp=spp, max_depth=depth)
    loss = lambda p: jnp.mean((render(p) - 0.5) ** 2)  # any target will do for timing
    names = four_scalars(scene)
    every = jaxrt.parameters(scene)
    x4 = jnp.stack([every[n[:n.rindex("[")]][int(n[-2])] if n.endswith("]") else every[n] for n in names])
    image4 = lambda x: jaxrt.render(scene, {n: x[i] for i, n in enumerate(names)}, spp=spp, max_depth=depth)
    return {"forward": (render, (params,)), "value_and_grad": (jax.value_and_grad(loss), (params,)),
            "jacfwd (4)": (jax.jacfwd(image4), (x4,))}, names


def table1(args):
    w, h = (int(x) for x in args.size.lower().split("x"))
    print(f"Table 1: {w}x{h}, spp {args.spp}, max_depth {args.depth}, {jnp.dtype(jnp.result_type(float)).name}, "
          f"jax {jax.__version__}, {jax.devices()[0].device_kind} ({os.cpu_count()} CPUs), median of {args.runs} runs")
    print()
    print("| scene | program | compile (s) | run (ms) | ratio to forward | XLA temp memory (MiB) |")
    print("|---|---|---|---|---|---|")
    for name in args.scenes.split(","):
        scene = jaxrt.scene_from_dict(scene_doc(name, w, h, args.spp, args.depth))
        progs, names = programs(scene, args.spp, args.depth)
        t_fwd = None
        for label, (fn, fargs) in progs.items():
            c, t_compile = compiled(fn, *fargs)
            t = median_time(c, fargs, args.runs)
            t_fwd = t if label == "forward" else t_fwd
            extra = f" ({', '.join(names)})" if label.startswith("jacfwd") else ""
            print(f"| {name} | {label}{extra} | {t_compile:.1f} | {t * 1e3:.0f} | {t / t_fwd:.2f} | {temp_mib(c):.0f} |",
                  flush=True)
    print()


class _JaxWithoutCheckpoint:
    """The ``jax`` module as the integrator sees it, but with ``jax.checkpoint`` the identity."""

    def __getattr__(self, name):
        return getattr(jax, name)

    @staticmethod
    def checkpoint(fn, *a, **k):
        return fn


def vg_memory(width, height, spp, depth, checkpoint=True):
    """XLA temporary memory (MiB) and compile time of value_and_grad for the bundled scene."""
    scene = jaxrt.scene_from_dict(scene_doc("default", width, height, spp, depth))
    progs, _ = programs(scene, spp, depth)
    fn, fargs = progs["value_and_grad"]
    if not checkpoint:
        _integrator.jax = _JaxWithoutCheckpoint()
        jax.clear_caches()
    try:
        c, t = compiled(fn, *fargs)
    finally:
        _integrator.jax = jax
        jax.clear_caches()
    m = c.memory_analysis()
    return m.temp_size_in_bytes / MiB, (m.argument_size_in_bytes + m.output_size_in_bytes) / MiB, t


def child(argv):
    """Run one value_and_grad (or forward) and print the peak resident set size in MiB."""
    what, size, spp, depth = argv[0], argv[1], int(argv[2]), int(argv[3])
    w, h = (int(x) for x in size.split("x"))
    scene = jaxrt.scene_from_dict(scene_doc("default", w, h, spp, depth))
    progs, _ = programs(scene, spp, depth)
    fn, fargs = progs[what]
    c = jax.jit(fn).lower(*fargs).compile()
    t0 = time.perf_counter()
    jax.block_until_ready(c(*fargs))
    t = time.perf_counter() - t0
    print(json.dumps({"maxrss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "run_s": t}))


def rss_of(what, size, spp, depth, x64):
    cmd = [sys.executable, os.path.abspath(__file__), "--child", what, size, str(spp), str(depth)]
    if x64:
        cmd.append("--x64")
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
    return json.loads(out)


def table2(args):
    w, h = (int(x) for x in args.memory_size.lower().split("x"))
    spp, depth = args.memory_spp, args.memory_depth
    print(f"Table 2: peak memory of value_and_grad, bundled scene at {w}x{h}, spp {spp} "
          f"({w * h * spp} camera rays), {jnp.dtype(jnp.result_type(float)).name}")
    print()
    print("| max_depth | per-level jax.checkpoint | XLA temp memory (MiB) | arguments + outputs (MiB) | compile (s) |")
    print("|---|---|---|---|---|")
    depths = sorted({1, 2, depth})
    for d in depths:
        temp, io, t = vg_memory(w, h, spp, d, checkpoint=True)
        print(f"| {d} | yes | {temp:.0f} | {io:.0f} | {t:.1f} |", flush=True)
    temp, io, t = vg_memory(w, h, spp, depth, checkpoint=False)
    print(f"| {depth} | removed | {temp:.0f} | {io:.0f} | {t:.1f} |", flush=True)
    print()
    size = f"{w}x{h}"
    print("| program (fresh process) | max resident set (MiB) | run (s) |")
    print("|---|---|---|")
    for what in ("forward", "value_and_grad"):
        r = rss_of(what, size, spp, depth, args.x64)
        print(f"| {what}, max_depth {depth} | {r['maxrss_mib']:.0f} | {r['run_s']:.1f} |", flush=True)
    print()


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--child":
        jax.config.update("jax_enable_x64", "--x64" in argv)
        return child([a for a in argv[1:] if a != "--x64"])
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--depth", type=int, default=4)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--scenes", default="default,glass")
    ap.add_argument("--memory-size", default="512x512")
    ap.add_argument("--memory-spp", type=int, default=4)
    ap.add_argument("--memory-depth", type=int, default=4)
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--no-timing", action="store_true")
    ap.add_argument("--x64", action="store_true", help="float64 (default: the library's float32)")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", args.x64)
    if not args.no_timing:
        table1(args)
    if not args.no_memory:
        table2(args)


if __name__ == "__main__":
    main()
