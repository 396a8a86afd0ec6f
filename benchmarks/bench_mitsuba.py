"""jaxrt against Mitsuba 3 on the same scenes: time, error, time at equal error, gradients.

    python benchmarks/bench_mitsuba.py [--scenes diffuse,mirror,glass] [--size 256] [--repeats 5]
        [--rounds 9] [--per-round 3] [--threads 2] [--profile] [--json RUN.json] [--out RUN.md]
    python benchmarks/bench_mitsuba.py --merge RUN1.json RUN2.json [--out MEDIANS.md]

Both renderers run in this process on the CPU: ours is ``jaxrt.render`` (float32, the default
``wavefront`` branching), Mitsuba's is the ``llvm_ad_rgb`` variant limited to ``--threads``
threads (it takes every core by default). The scenes are ``jaxrt/scenes/{diffuse,mirror,glass}.json``,
which Mitsuba can express identically: ``jaxrt_tools/mitsuba.py`` converts each document into a
Mitsuba scene that estimates the same image (``direct`` integrator for the diffuse scene, ``path``
with the depth offset for mirrors and glass in front of a constant background; see its
docstring and ``tests/test_mitsuba.py``).

What is measured, per scene:

* **Forward**: for each spp, our steady-state time (median of ``--repeats`` calls after a
  warm-up call; the warm-up's extra time is the compile time, shown separately) and Mitsuba's
  (the same, with its kernel compilation in the warm-up), and the RMSE of each against a common
  reference: our float64 render, exact (no wavefront weight dropped), averaged over
  ``--ref-calls`` stratified renders of ``--ref-spp`` samples each (cached on disk). The RMSE is
  the mean over the timed renders (different seeds). The time ratio *at equal error* divides our
  time by Mitsuba's time interpolated (log-log) on its own time-against-RMSE curve at our RMSE.
* **Interleaved rounds** (``--rounds``, ``--per-round``): both renderers, one after the other
  in each round, at equal error (the glass scene: Mitsuba at the spp it needed to match ours):
  the median of the rounds' medians, the spread (slowest round / fastest) of each, and the
  median of the per-round ratios, the figure least moved by the machine's other tenants.
* **Agreement** (diffuse scene): both renderers at the same jitter-free sample positions
  (``grid``, float64 ours) differ only by float32 rounding and shadow-ray offsets; Mitsuba
  averaged over as many samples as the reference is compared with the reference against the
  noise of the two (the reference *is* Mitsuba's converged value). Every scene also reports
  Mitsuba's mean signed error at its highest spp, in standard errors (no bias).
* **Glass**: Mitsuba's path tracer picks reflection *or* refraction at the glass, ours follows
  both, so Mitsuba needs many samples to reach our error; the spp it needs to match our spp-4
  RMSE is estimated from its curve, rounded up to a square, rendered and reported.
* **Gradients**: our ``jax.value_and_grad`` (jitted) of the L2 loss ``mean((image - target)^2)``,
  ``target`` = 0.8 x the reference, w.r.t. a reflectance (``clay.rho``, ``gold.rho_r``, and on the
  glass scene ``mirror.rho_r`` + ``glass.rho_t``), against Mitsuba's gradient of the same loss
  w.r.t. the same reflectance (``dr.backward``): with the ``prb`` integrator and the ``direct``
  integrator differentiated by Dr.Jit's AD for direct lighting; with the ``path`` integrator
  differentiated by Dr.Jit's AD for mirrors and glass (``prb`` samples "detached" and cannot
  differentiate the reflectance of a delta BSDF: it raises). Each renderer's gradient
  time is divided by its own forward time of the same program. Ours also w.r.t. ``glass.eta``
  (Mitsuba's dielectric ``eta`` is not differentiable). Then the compile time of our depth-8
  gradient on the glass scene.
* **Profile** (``--profile``): where our forward time goes. Each stage of the integrator is
  wrapped in a ``jax.named_scope`` (in this process only), one render is traced with
  ``jax.profiler``, and the XLA CPU op times are summed by stage (intersection, hit rebuild,
  shading and shadow rays, Fresnel/refraction, compaction, the pixel scatter-add, ...). Also the
  live rays per level of the wavefront against the slots it computes.

``--json`` keeps the raw numbers; ``--merge`` takes the median of each time over several runs
(errors do not change: the seeds are fixed) and prints the tables again. Timings are wall-clock
on a shared machine: check the load averages printed in the header.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import json
import math
import os
import platform
import re
import statistics
import sys
import tempfile
import time

os.environ.setdefault("DRJIT_LIBLLVM_PATH", "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)  # the checkout's packages

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxrt  # noqa: E402
from jaxrt_tools import mitsuba as jm  # noqa: E402

SCENE_DIR = os.path.join(ROOT, "jaxrt", "scenes")
# per scene: our spps, Mitsuba's spps (its curve must reach our errors), the reflectances to
# differentiate (both renderers), extra parameters for ours only, and the spp whose error
# Mitsuba must match
CONFIG = {
    "diffuse": dict(ours=(1, 4, 16), mitsuba=(1, 4, 16, 64), grad=("clay.rho",), grad_ours=(),
                    mi_grad=("prb", "direct"), steady=16),
    "mirror": dict(ours=(1, 4, 16), mitsuba=(1, 4, 16, 64), grad=("gold.rho_r",), grad_ours=(),
                   mi_grad=("path",), steady=16),
    "glass": dict(ours=(1, 4, 16, 64), mitsuba=(1, 4, 16, 64, 256, 1024), grad=("mirror.rho_r", "glass.rho_t"),
                  grad_ours=("glass.eta",), mi_grad=("path",), match=4, steady=4),
}
GRAD_SPPS = (4, 16)
FIELD_KEYS = {"rho": "reflectance", "rho_r": "specular_reflectance", "rho_t": "specular_transmittance"}


# ----------------------------------------------------------------------------- scenes


def load(name: str, size: int):
    with open(os.path.join(SCENE_DIR, f"{name}.json"), encoding="utf-8") as f:
        doc = json.load(f)
    doc["camera"].update(width=size, height=size)
    return doc, jaxrt.scene_from_dict(doc, base_dir=SCENE_DIR)


def depth_of(doc) -> int:
    return int(doc.get("render", {}).get("max_depth", 4))


def sampler_for(spp: int) -> str:
    return "center" if spp == 1 else "stratified" if math.isqrt(spp) ** 2 == spp else "random"


# ----------------------------------------------------------------------------- timing


def timed(fn, seeds):
    """Call ``fn(seed)`` once to compile and warm up, once more untimed, then once per remaining
    seed: (first call s, times s, outputs). The second untimed call is part of the warm-up: the
    first calls after a compile run slower (fresh buffers; measured on the diffuse scene at spp 1:
    5.6 ms a call in the first five, 2.8 ms in the next five), for both renderers."""
    outs, times = [], []
    t0 = time.perf_counter()
    outs.append(fn(seeds[0]))
    first = time.perf_counter() - t0
    fn(seeds[0])
    for s in seeds[1:]:
        t0 = time.perf_counter()
        outs.append(fn(s))
        times.append(time.perf_counter() - t0)
    return first, times, outs


def timed_pair(fa, fb, seeds, min_s: float = 1.0):
    """Two programs (a forward pass and its gradient) warmed up as :func:`timed` does, then called
    alternately, once per remaining seed and then cycling over the seeds until both have run for
    ``min_s`` together (at most 8 rounds of seeds): their ratio is taken under the same load.
    Timed apart, five calls each, the diffuse scene's spp-4 gradient read 1.7-3.3x its forward
    pass between runs (2.3x in 30 interleaved calls). Returns (first_a, first_b, times_a, times_b,
    outputs of ``fb`` for ``seeds``)."""
    firsts, outs = [], []
    for f in (fa, fb):
        t0 = time.perf_counter()
        out = f(seeds[0])
        firsts.append(time.perf_counter() - t0)
        f(seeds[0])
    outs.append(out)
    ta, tb = [], []
    rest = seeds[1:] or seeds
    for k in range(8 * len(rest)):
        s = rest[k % len(rest)]
        for f, ts in ((fa, ta), (fb, tb)):
            t0 = time.perf_counter()
            out = f(s)
            ts.append(time.perf_counter() - t0)
            if f is fb and k < len(rest):
                outs.append(out)
        if k + 1 >= len(rest) and sum(ta) + sum(tb) >= min_s:
            break
    return firsts[0], firsts[1], ta, tb, outs


def rmse(img, ref) -> float:
    return float(np.sqrt(np.mean((np.asarray(img, np.float64) - ref) ** 2)))


def loadavg() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


# ----------------------------------------------------------------------------- reference


def reference(name, doc, scene, spp: int, calls: int, cache_dir: str, log):
    """Float64 exact render averaged over ``calls`` stratified renders of ``spp`` samples each:
    ``(mean image, mean over pixels of the variance of that mean)``, cached on disk."""
    key = hashlib.sha1(json.dumps([doc, spp, calls, depth_of(doc), "v1"], sort_keys=True).encode()).hexdigest()[:16]
    path = os.path.join(cache_dir, f"ref_{name}_{key}.npz")
    if os.path.exists(path):
        z = np.load(path)
        log(f"  reference: cached {path}")
        return z["mean"], float(z["noise_var"])
    t0 = time.perf_counter()
    total = np.zeros((scene.camera.height, scene.camera.width, 3))
    total2 = np.zeros_like(total)
    with jax.enable_x64(True):
        for k in range(calls):
            img, info = jaxrt.render(scene, spp=spp, sampler=sampler_for(spp), seed=100_000 + k,
                                     max_depth=depth_of(doc), capacity=4.0, return_info=True)
            if float(info["dropped_weight"]) > 0:
                raise RuntimeError(f"{name}: the reference dropped wavefront weight; raise its capacity")
            img = np.asarray(img, np.float64)
            total += img
            total2 += img * img
    mean = total / calls
    var_of_mean = np.maximum(total2 / calls - mean**2, 0.0) / max(calls - 1, 1)
    noise_var = float(var_of_mean.mean())
    os.makedirs(cache_dir, exist_ok=True)
    np.savez(path + ".tmp.npz", mean=mean, noise_var=noise_var)
    os.replace(path + ".tmp.npz", path)
    log(f"  reference: float64, {calls} x {spp} spp, depth {depth_of(doc)} in {time.perf_counter() - t0:.0f} s "
        f"(its own noise: RMSE {math.sqrt(noise_var):.1e})")
    return mean, noise_var


# ----------------------------------------------------------------------------- the two renderers


class Mitsuba:
    """Mitsuba 3 (``llvm_ad_rgb``) on our scene documents, through ``jaxrt_tools.mitsuba``."""

    def __init__(self, threads: int):
        self.mi = jm._mitsuba("llvm_ad_rgb")
        import drjit as dr

        self.dr = dr
        dr.set_thread_count(threads)

    def scene(self, doc, spp, *, grid=False, integrator=None):
        passes = jm.passes(doc, spp=spp, base_dir=SCENE_DIR)
        if len(passes) != 1:
            raise ValueError("these benchmark scenes must be one Mitsuba pass (one light, or background only)")
        d = passes[0]
        if grid:
            d["sensor"]["sampler"]["jitter"] = False
        if integrator is not None:
            d["integrator"] = integrator
        return self.mi.load_dict(d), d

    def render(self, sc, seed, params=None, spp=0):
        img = self.mi.render(sc, params, seed=seed, spp=spp)
        self.dr.eval(img)
        self.dr.sync_thread()
        return img

    def keys(self, doc, d, path):
        """Mitsuba parameter keys of ``MATERIAL.FIELD`` (one per shape using the material)."""
        mat, field = path.split(".")
        keys = []
        for i, s in enumerate(doc["shapes"]):
            if s["material"] == mat:
                prefix = "brdf_0." if d[f"shape_{i}"]["bsdf"]["type"] == "twosided" else ""
                keys.append(f"shape_{i}.bsdf.{prefix}{FIELD_KEYS[field]}.value")
        return keys


def ours_forward(scene, spp, seeds):
    def fn(s):
        return jax.block_until_ready(jaxrt.render(scene, spp=spp, seed=s))
    return timed(fn, seeds)


# ----------------------------------------------------------------------------- measurements


def measure_forward(name, doc, scene, ref, mits, repeats, log):
    cfg = CONFIG[name]
    seeds = list(range(repeats + 1))
    rows = []
    for spp in cfg["ours"]:
        with jax.enable_x64(False):
            first, times, outs = ours_forward(scene, spp, seeds)
            _, info = jaxrt.render(scene, spp=spp, seed=0, return_info=True)
        med = statistics.median(times)
        rows.append(dict(renderer="jaxrt", spp=spp, compile_s=max(first - med, 0.0), time_ms=med * 1e3,
                         rmse=statistics.mean(rmse(o, ref) for o in outs), dropped=float(info["dropped_weight"])))
        log(f"  jaxrt   spp {spp:5d}: {med * 1e3:9.1f} ms (compile {first - med:5.1f} s)  RMSE {rows[-1]['rmse']:.3e}")
    for spp in cfg["mitsuba"]:
        sc, _ = mits.scene(doc, spp)
        first, times, outs = timed(lambda s: mits.render(sc, s), seeds)
        med = statistics.median(times)
        imgs = [np.asarray(o, np.float64) for o in outs]
        rows.append(dict(renderer="mitsuba", spp=spp, compile_s=max(first - med, 0.0), time_ms=med * 1e3,
                         rmse=statistics.mean(rmse(o, ref) for o in imgs)))
        if spp == cfg["mitsuba"][-1]:  # bias check at the highest spp: mean signed error in standard errors
            diff = np.mean(imgs, axis=0) - ref
            sem = diff.std() / math.sqrt(diff.size)
            rows[-1]["bias"] = float(diff.mean())
            rows[-1]["bias_z"] = float(diff.mean() / sem) if sem > 0 else 0.0
        log(f"  mitsuba spp {spp:5d}: {med * 1e3:9.1f} ms (compile {first - med:5.2f} s)  RMSE {rows[-1]['rmse']:.3e}")
    return rows


def measure_steady(name, doc, scene, mits, rounds, per_round, log, match=None):
    """Both renderers interleaved: ``rounds`` rounds, each ``per_round`` calls of ours and then as
    many of Mitsuba's (warmed up once before the first round); per renderer, the median of each
    round's median, and the spread over the rounds (largest round median / smallest). The spp are
    equal-error ones: ours at ``CONFIG[name]['steady']``, Mitsuba's at the same spp, or at the spp
    it needed to match our error (``match``: :func:`measure_match`). Each round's ratio is taken
    under that round's load, so the median ratio is steadier than either renderer's times."""
    spp = CONFIG[name]["steady"]
    mspp = match["tries"][-1]["spp"] if match else spp
    sc, _ = mits.scene(doc, mspp)
    fo = lambda s: jax.block_until_ready(jaxrt.render(scene, spp=spp, seed=s))
    fm = lambda s: mits.render(sc, s)
    with jax.enable_x64(False):
        for f in (fo, fm):  # compile, then the slower first calls after it (``timed``)
            f(0), f(0)
        med_o, med_m = [], []
        for k in range(rounds):
            for f, meds in ((fo, med_o), (fm, med_m)):
                ts = []
                for j in range(per_round):
                    t0 = time.perf_counter()
                    f(1 + k * per_round + j)
                    ts.append(time.perf_counter() - t0)
                meds.append(statistics.median(ts) * 1e3)
            log(f"  round {k + 1}/{rounds}: jaxrt {med_o[-1]:8.1f} ms  Mitsuba {med_m[-1]:8.1f} ms  "
                f"ratio {med_o[-1] / med_m[-1]:.2f}")
    ratios = [a / b for a, b in zip(med_o, med_m)]
    return dict(spp=spp, mitsuba_spp=mspp, rounds=rounds, per_round=per_round, jaxrt_ms=med_o, mitsuba_ms=med_m,
                jaxrt_median=statistics.median(med_o), mitsuba_median=statistics.median(med_m),
                jaxrt_spread=max(med_o) / min(med_o), mitsuba_spread=max(med_m) / min(med_m),
                ratio_median=statistics.median(ratios), ratio_min=min(ratios), ratio_max=max(ratios))


def interp_loglog(xs, ys, x):
    """y at x on the piecewise log-log line through (xs, ys) (xs any order); extrapolates from the
    two nearest points. Returns (y, extrapolated)."""
    pts = sorted(zip(np.log(xs), np.log(ys)))
    lx, ly = [p[0] for p in pts], [p[1] for p in pts]
    v = math.log(x)
    if lx[0] <= v <= lx[-1]:
        return float(math.exp(np.interp(v, lx, ly))), False
    i, j = (0, 1) if v < lx[0] else (-2, -1)
    slope = (ly[j] - ly[i]) / (lx[j] - lx[i]) if lx[j] != lx[i] else 0.0
    return float(math.exp(ly[i] + slope * (v - lx[i]))), True


def measure_match(name, doc, ref, mits, rows, repeats, log):
    """Mitsuba's spp (a square) and time to reach our RMSE at spp ``CONFIG[name]['match']``."""
    target = next(r for r in rows if r["renderer"] == "jaxrt" and r["spp"] == CONFIG[name]["match"])["rmse"]
    mi_rows = [r for r in rows if r["renderer"] == "mitsuba"]
    spp_est, _ = interp_loglog([r["rmse"] for r in mi_rows], [r["spp"] for r in mi_rows], target)
    spp = math.isqrt(max(int(math.ceil(spp_est)) - 1, 0)) + 1
    spp = spp * spp
    tries = []
    for _ in range(3):
        sc, _ = mits.scene(doc, spp)
        first, times, outs = timed(lambda s: mits.render(sc, s), list(range(50, 50 + max(repeats, 2) + 1)))
        e = statistics.mean(rmse(np.asarray(o, np.float64), ref) for o in outs)
        tries.append(dict(spp=spp, time_ms=statistics.median(times) * 1e3, rmse=e))
        log(f"  mitsuba spp {spp:5d}: {tries[-1]['time_ms']:9.1f} ms  RMSE {e:.3e} (target {target:.3e})")
        if e <= target:
            break
        n = math.isqrt(int(math.ceil(spp * (e / target) ** 2 * 1.05)) - 1) + 1
        spp = n * n
    return dict(target_spp=CONFIG[name]["match"], target_rmse=target, estimate_spp=spp_est, tries=tries)


def verify_diffuse(doc, scene, ref, ref_noise_var, mits, calls, spp, log):
    """(a) same sample positions: our float64 grid render against Mitsuba's jitter-free strata;
    (b) Mitsuba averaged over as many samples as the reference, against it."""
    n = 16
    with jax.enable_x64(True):
        ours = np.asarray(jaxrt.render(scene, spp=n, sampler="grid"), np.float64)
    sc, _ = mits.scene(doc, n, grid=True)
    theirs = np.asarray(mits.render(sc, 0), np.float64)
    d = np.abs(ours - theirs)
    px = d.max(-1)
    grid = dict(spp=n, rms=float(np.sqrt(np.mean(d**2))), max=float(d.max()), over_1e3=int((px > 1e-3).sum()),
                over_1e4=int((px > 1e-4).sum()), pixels=int(px.size))
    sc, _ = mits.scene(doc, spp)
    total = np.zeros_like(ref)
    total2 = np.zeros_like(ref)
    for k in range(calls):
        img = np.asarray(mits.render(sc, 200_000 + k), np.float64)
        total += img
        total2 += img * img
    mean = total / calls
    mi_var = float((np.maximum(total2 / calls - mean**2, 0.0) / max(calls - 1, 1)).mean())
    conv = dict(spp=spp * calls, rmse=rmse(mean, ref), expected=math.sqrt(mi_var + ref_noise_var),
                mean_diff=float((mean - ref).mean()))
    log(f"  agreement: grid {n} spp: RMS {grid['rms']:.1e}, max {grid['max']:.1e}, {grid['over_1e3']} px > 1e-3; "
        f"Mitsuba {spp * calls} spp vs reference RMSE {conv['rmse']:.2e} (noise alone {conv['expected']:.2e})")
    return dict(grid=grid, converged=conv)


def measure_grads(name, doc, scene, ref, mits, repeats, log):
    cfg = CONFIG[name]
    target = (0.8 * ref).astype(np.float32)
    seeds = list(range(repeats + 1))
    depth = depth_of(doc)
    diffuse = any(np.any(np.asarray(m.get("rho", 0)) != 0) for m in doc["materials"].values())
    mi_depth = depth + (2 if diffuse else 1)
    rows = []
    tgt = jnp.asarray(target)
    for paths in (cfg["grad"],) + ((cfg["grad"] + cfg["grad_ours"],) if cfg["grad_ours"] else ()):
        p0 = {k: v for k, v in jaxrt.parameters(scene).items() if k in paths}
        for spp in GRAD_SPPS:
            with jax.enable_x64(False):
                p0 = {k: jnp.asarray(v, jnp.float32) for k, v in p0.items()}

                def loss(p, seed, spp=spp):
                    return jnp.mean((jaxrt.render(scene, p, spp=spp, seed=seed) - tgt) ** 2)

                fwd = jax.jit(loss)
                vg = jax.jit(jax.value_and_grad(loss))
                f_first, g_first, f_times, g_times, outs = timed_pair(
                    lambda s: jax.block_until_ready(fwd(p0, s)), lambda s: jax.block_until_ready(vg(p0, s)), seeds)
            grad = [float(x) for k in paths for x in np.atleast_1d(np.asarray(outs[0][1][k]))]
            fm, gm = statistics.median(f_times), statistics.median(g_times)
            rows.append(dict(renderer="jaxrt", method="value_and_grad", params=list(paths), spp=spp,
                             fwd_ms=fm * 1e3, grad_ms=gm * 1e3, grad_compile_s=max(g_first - gm, 0.0), grad=grad))
            log(f"  jaxrt   grad {'+'.join(paths)} spp {spp}: fwd {fm * 1e3:.1f} ms, value_and_grad {gm * 1e3:.1f} ms "
                f"(x{gm / fm:.2f}; compile {g_first - gm:.1f} s)")
    for integ in cfg["mi_grad"]:
        for spp in GRAD_SPPS:
            spec = ({"type": integ, "max_depth": mi_depth, "rr_depth": mi_depth + 1} if integ in ("prb", "path")
                    else {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0})
            sc, d = mits.scene(doc, spp, integrator=spec)
            params = mits.mi.traverse(sc)
            keys = {p: mits.keys(doc, d, p) for p in cfg["grad"]}
            for ks in keys.values():
                for k in ks:
                    mits.dr.enable_grad(params[k])
            params.update()
            T = mits.mi.TensorXf(target)
            dr = mits.dr

            def step(seed):
                img = mits.mi.render(sc, params, seed=seed, seed_grad=seed + 10_000)
                loss = dr.mean(dr.square(img - T), axis=None)
                dr.backward(loss)
                gs = [dr.grad(params[k]) for ks in keys.values() for k in ks]
                dr.eval(*gs)
                dr.sync_thread()
                out = [np.asarray(g, np.float64).ravel() for g in gs]
                for ks in keys.values():
                    for k in ks:
                        dr.set_grad(params[k], 0)
                return out

            def forward(seed):  # the same render, no gradient tracking
                with dr.suspend_grad():
                    return mits.render(sc, seed)

            f_first, g_first, f_times, g_times, outs = timed_pair(forward, step, seeds)
            per_path, i = [], 0
            for p in cfg["grad"]:  # a material on several shapes: the sum of their gradients
                n = len(keys[p])
                per_path.extend(np.sum(outs[0][i:i + n], axis=0).tolist())
                i += n
            fm, gm = statistics.median(f_times), statistics.median(g_times)
            method = integ if integ == "prb" else f"{integ} + dr.backward"
            rows.append(dict(renderer="mitsuba", method=method, params=list(cfg["grad"]), spp=spp, fwd_ms=fm * 1e3,
                             grad_ms=gm * 1e3, grad_compile_s=max(g_first - gm, 0.0), grad=per_path))
            log(f"  mitsuba grad {integ} spp {spp}: fwd {fm * 1e3:.1f} ms, grad {gm * 1e3:.1f} ms (x{gm / fm:.2f})")
    return rows


def measure_depth8_compile(repeats, size, log):
    doc, scene = load("glass", size)
    p0 = {k: v for k, v in jaxrt.parameters(scene).items() if k in ("glass.eta", "mirror.rho_r", "glass.rho_t")}
    with jax.enable_x64(False):
        p0 = {k: jnp.asarray(v, jnp.float32) for k, v in p0.items()}
        tgt = jnp.zeros((size, size, 3), jnp.float32)

        def loss(p, seed):
            return jnp.mean((jaxrt.render(scene, p, spp=1, max_depth=8, seed=seed) - tgt) ** 2)

        vg = jax.jit(jax.value_and_grad(loss))
        first, times, _ = timed(lambda s: jax.block_until_ready(vg(p0, s)), list(range(max(repeats, 2) + 1)))
    med = statistics.median(times)
    log(f"  depth-8 gradient (glass, spp 1): compile {first - med:.1f} s, steady {med * 1e3:.0f} ms")
    return dict(compile_s=max(first - med, 0.0), time_ms=med * 1e3, params=sorted(p0))


# ----------------------------------------------------------------------------- profile

STAGES = ("camera", "closest_hit", "surface", "shading", "shadow_rays", "fresnel_refract", "compaction",
          "concat", "sample_branch")
STAGE_LABELS = {
    "camera": "camera rays", "closest_hit": "intersection (closest hit)", "surface": "hit rebuild (surface)",
    "shading": "shading (lights, Lambert)", "shadow_rays": "shadow rays (occlusion)",
    "fresnel_refract": "Fresnel + refraction", "compaction": "wavefront compaction (nonzero + gathers)",
    "concat": "children concatenation", "sample_branch": "branch sampling",
    "scatter": "pixel scatter-add", "glue": "level glue (normal flip, dots, weights, child rays)",
}


@contextlib.contextmanager
def _scoped_stages():
    """Wrap each integrator stage in a ``jax.named_scope`` (module globals, restored after)."""
    from jaxrt import _integrator as I
    from jaxrt import _materials as M
    from jaxrt import _render as R

    targets = [(I, "closest_hit", "closest_hit"), (I, "occluded", "shadow_rays"), (I, "surface", "surface"),
               (M, "local", "shading"), (I, "_compact", "compaction"), (I, "_place", "compaction"),
               (I, "_sample_branch", "sample_branch"), (I, "refract", "fresnel_refract"),
               (M, "fresnel_exact", "fresnel_refract"), (M, "fresnel_schlick", "fresnel_refract"),
               (R, "camera_rays", "camera")]
    saved = [(mod, attr, getattr(mod, attr)) for mod, attr, _ in targets]

    def scoped(fn, scope):
        @functools.wraps(fn)
        def wrapper(*a, **k):
            with jax.named_scope(scope):
                return fn(*a, **k)
        return wrapper

    for mod, attr, scope in targets:
        setattr(mod, attr, scoped(getattr(mod, attr), scope))
    jax.clear_caches()
    try:
        yield
    finally:
        for mod, attr, fn in saved:
            setattr(mod, attr, fn)
        jax.clear_caches()


def _stage(op_name: str) -> str:
    parts = op_name.split("/")
    for p in reversed(parts):
        if p in STAGES:
            return p
    last = parts[-1] if parts else ""
    if last.startswith("scatter-add") or last.startswith("scatter_add"):
        return "scatter"
    return "glue"


def _op_names(text: str) -> dict[str, str]:
    """Instruction name -> ``op_name`` metadata in compiled HLO text. An instruction without
    metadata takes the first one in the computation it calls, else its first operand's (a cumsum's
    reduce-window carries none, but its input does)."""
    import re

    names, first_in, calls, operands = {}, {}, {}, {}
    comp = None
    for line in text.splitlines():
        head = re.match(r"^(?:ENTRY )?%([\w.\-]+) \(", line)
        if head:
            comp = head.group(1)
            continue
        ins = re.match(r"^\s*(?:ROOT )?%([\w.\-]+) = [^(]*?[\w\-]+\(([^)]*)\)", line)
        if not ins:
            continue
        name = ins.group(1)
        operands[name] = re.findall(r"%([\w.\-]+)", ins.group(2))
        meta = re.search(r'metadata=\{op_name="([^"]*)"', line)
        if meta:
            names[name] = meta.group(1)
            if comp is not None:
                first_in.setdefault(comp, meta.group(1))
        called = re.search(r"calls=%([\w.\-]+)", line)
        if called:
            calls[name] = called.group(1)

    def resolve(name, depth=0):
        if name in names:
            return names[name]
        if calls.get(name) in first_in:
            return first_in[calls[name]]
        if depth < 8:
            for op in operands.get(name, []):
                found = resolve(op, depth + 1)
                if found:
                    return found
        return ""

    return {name: resolve(name) for name in operands}


def profile(name, scene, spp, log):
    """Sum the XLA CPU op times of one forward render by integrator stage."""
    import glob
    import gzip

    from jaxrt import _render as R

    dtype = jnp.float32
    out = {}
    with jax.enable_x64(False), _scoped_stages():
        plan = R.make_plan(scene, (), spp=spp)
        merged = R.merge(scene, None, dtype)
        dev = R._on_device(scene, dtype)
        h = scene.camera.height
        compiled = R._render_rows.lower(dev, merged, jnp.asarray(0, jnp.uint32), plan, 0, h).compile()
        text = compiled.as_text()
        op_names = _op_names(text)
        # the instructions that hold others (a conditional named after JAX's ``cond``: ``cond.105``),
        # whose time is their contents': counted, they doubled a profile's "glue"
        containers = set(re.findall(r"%([\w.\-]+) = [^\n]*? (?:while|conditional|call)\(", text))
        run = lambda s: jax.block_until_ready(compiled(dev, merged, jnp.asarray(s, jnp.uint32), 0))  # noqa: E731
        run(0)
        t0 = time.perf_counter()
        run(1)
        wall = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as tmp:
            jax.profiler.start_trace(tmp, create_perfetto_trace=True)
            run(2)
            jax.profiler.stop_trace()
            files = sorted(glob.glob(os.path.join(tmp, "**", "*.trace.json.gz"), recursive=True))
            with gzip.open(files[-1]) as f:
                events = json.load(f)["traceEvents"]
    by = {}
    for e in events:
        if e.get("ph") != "X" or "hlo_op" not in e.get("args", {}):
            continue
        op = e["args"]["hlo_op"]
        if op in containers:  # while loops, conditionals, calls: their ops are counted inside
            continue
        st = _stage(op_names.get(op, ""))
        by[st] = by.get(st, 0.0) + e.get("dur", 0.0) / 1e3
    total = sum(by.values())
    out = dict(spp=spp, wall_ms=wall * 1e3, op_ms=total, stages={k: v for k, v in sorted(by.items(), key=lambda kv: -kv[1])})
    out["levels"] = level_occupancy(scene, spp)
    log(f"  profile spp {spp}: wall {wall * 1e3:.0f} ms, op time {total:.0f} ms (both threads): " +
        ", ".join(f"{k} {100 * v / total:.0f}%" for k, v in out["stages"].items()))
    return out


def layout_experiment(n=1 << 20, repeats=7):
    """The array layout alone, on the sphere search: rays as ``(N, 3)`` arrays with dots as
    reductions over the last axis (the renderer's layout until the structure-of-arrays change)
    against our ``geometry._sphere.search`` on :class:`~jaxrt._math.V3` components (every step
    elementwise). Returns milliseconds per call and the largest difference."""
    from jaxrt._math import V3
    from jaxrt.geometry import _sphere

    rng = np.random.default_rng(0)
    o = rng.normal(size=(n, 3)).astype(np.float32) * 0.1 + np.array([0, 0.5, 4], np.float32)
    d = rng.normal(size=(n, 3)).astype(np.float32) * 0.2 + np.array([0, 0, -1], np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    center = np.array([[-0.55, 0.5, 0], [0.55, 0.5, 0]], np.float32)
    radius = np.array([0.5, 0.5], np.float32)
    sp = _sphere.Spheres(jnp.asarray(center), jnp.asarray(radius), jnp.asarray([0, 1], jnp.int32))

    def arrays(o, d, tmin=1e-4):  # o, d: (N, 3); the former search, verbatim
        oc = o[:, None] - sp.center[None]
        b = jnp.sum(oc * d[:, None], -1)
        perp = oc - b[..., None] * d[:, None]
        disc = sp.radius[None] ** 2 - jnp.sum(perp * perp, -1)
        s = jnp.sqrt(jnp.maximum(disc, 0.0))
        ok = disc >= 0
        t0, t1 = -b - s, -b + s
        t = jnp.where(ok & (t0 > tmin), t0, jnp.where(ok & (t1 > tmin), t1, jnp.inf))
        return jnp.min(t, axis=1), jnp.argmin(t, axis=1)

    variants = {"(N, 3) arrays, dots as reductions": (jax.jit(arrays), (o, d)),
                "ours, V3 components": (jax.jit(lambda o, d: _sphere.search(sp, V3(*o), V3(*d), 1e-4)[:2]),
                                        (o.T.copy(), d.T.copy()))}
    out = {}
    with jax.enable_x64(False):
        results = []
        for label, (fn, args) in variants.items():
            args = tuple(jnp.asarray(a) for a in args)
            results.append(jax.block_until_ready(fn(*args)))
            _, times, _ = timed(lambda s: jax.block_until_ready(fn(*args)), list(range(repeats + 1)))
            out[label] = statistics.median(times) * 1e3
    (ta, _), (tb, _) = results
    finite = np.isfinite(np.asarray(ta))
    same = bool((finite == np.isfinite(np.asarray(tb))).all())
    diff = float(np.abs(np.asarray(ta)[finite] - np.asarray(tb)[finite]).max(initial=0.0))
    return dict(rays=n, spheres=len(radius), ms=out, max_diff=diff, same_hits=same)


def level_occupancy(scene, spp):
    """Slots computed and live rays per wavefront level (the integrator's loop, run eagerly)."""
    from jaxrt import _integrator as I
    from jaxrt import _render as R
    from jaxrt._camera import camera_rays

    dtype = jnp.float32
    with jax.enable_x64(False):
        plan = R.make_plan(scene, (), spp=spp)
        sc = R._cast(R._on_device(scene, dtype), dtype)
        params = R.merge(scene, None, dtype)
        mats = jaxrt._materials.table(sc.materials, params, dtype)
        key = jax.random.key(0)
        o, d = camera_rays(sc.camera, plan.sampler, plan.spp, jax.random.fold_in(key, 0), dtype)
        n = o.shape[0]
        one = jnp.ones((n,), dtype)
        rays = I.Rays(o, d, I.V3(one, one, one), jnp.arange(n, dtype=jnp.int32), jnp.ones((n,), bool))
        eps = jnp.asarray(sc.epsilon, dtype)
        levels = []
        for depth in range(plan.max_depth + 1):
            hit = I.closest_hit(sc.geometry, rays.o, rays.d, 0.0 if depth == 0 else eps, plan.accel)
            levels.append(dict(level=depth, slots=int(rays.alive.shape[0]), alive=int(rays.alive.sum()),
                               alive_hit=int((rays.alive & (hit.kind != 0)).sum())))
            _, children = I._level(plan, sc, mats, params, rays, 0.0 if depth == 0 else eps, eps, depth,
                                   jax.random.fold_in(key, depth))
            if not children:
                break
            cap = max(1, int(np.ceil(plan.capacity * n)))
            rays, _ = I._compact(I._pick(plan, children, jax.random.fold_in(key, 1_000_003 + depth), 0), cap, cap)
    return dict(camera_rays=n, levels=levels)


# ----------------------------------------------------------------------------- the report


def _fmt_ms(x):
    return f"{x:.0f}" if x >= 100 else f"{x:.1f}" if x >= 10 else f"{x:.2f}"


def report(res) -> str:
    m = res["meta"]
    out = [f"# jaxrt vs Mitsuba 3 ({m['size']}x{m['size']}, CPU)", "",
           f"{m['cpu']}, {m['cores']} cores; jax {m['jax']} (float32, wavefront), Mitsuba {m['mitsuba']} "
           f"(llvm_ad_rgb, {m['threads']} threads). Runs merged: {m.get('runs', 1)} (medians of times). "
           "1/5/15-minute load averages at the start -> end of each run: "
           + "; ".join(" -> ".join("/".join(f"{x:.1f}" for x in la) for la in pair) for pair in m["load"]) + ".", ""]
    for name, s in res["scenes"].items():
        rows = s["forward"]
        ours = [r for r in rows if r["renderer"] == "jaxrt"]
        mits = {r["spp"]: r for r in rows if r["renderer"] == "mitsuba"}
        mcurve = sorted(mits.values(), key=lambda r: r["spp"])
        out += [f"## {name} (max_depth {s['depth']}; Mitsuba `{s['integrator']}`)", "",
                f"Reference: our float64 exact render, {s['ref']['calls']} x {s['ref']['spp']} spp stratified "
                f"(its own noise: RMSE {math.sqrt(s['ref']['noise_var']):.1e}). Times in ms; compile in s.", "",
                "| spp | jaxrt compile | jaxrt time | jaxrt RMSE | Mitsuba compile | Mitsuba time | Mitsuba RMSE "
                "| time ratio (same spp) | Mitsuba time at our RMSE | ratio at equal error |",
                "|---|---|---|---|---|---|---|---|---|---|"]
        for spp in sorted({r["spp"] for r in rows}):
            o = next((r for r in ours if r["spp"] == spp), None)
            mr = mits.get(spp)
            cells = [str(spp)]
            cells += [f"{o['compile_s']:.1f}", _fmt_ms(o["time_ms"]), f"{o['rmse']:.2e}"] if o else ["", "", ""]
            cells += [f"{mr['compile_s']:.2f}", _fmt_ms(mr["time_ms"]), f"{mr['rmse']:.2e}"] if mr else ["", "", ""]
            cells.append(f"{o['time_ms'] / mr['time_ms']:.1f}x" if o and mr else "")
            if o:
                t, extra = interp_loglog([r["rmse"] for r in mcurve], [r["time_ms"] for r in mcurve], o["rmse"])
                cells += [("~" if extra else "") + _fmt_ms(t), ("~" if extra else "") + f"{o['time_ms'] / t:.1f}x"]
            else:
                cells += ["", ""]
            out.append("| " + " | ".join(cells) + " |")
        top = mcurve[-1]
        out += ["", f"Ratios are jaxrt time / Mitsuba time (above 1: we are slower); `~` marks an extrapolated "
                f"Mitsuba time. Mitsuba at spp {top['spp']}: mean signed error {top.get('bias', 0):+.1e} "
                f"({top.get('bias_z', 0):+.1f} standard errors). jaxrt dropped wavefront weight: "
                f"{max(r.get('dropped', 0) for r in ours):.1e}."]
        if "match" in s:
            mt = s["match"]
            last = mt["tries"][-1]
            o = next(r for r in ours if r["spp"] == mt["target_spp"])
            out += ["", f"**Equal error, measured**: our spp {mt['target_spp']} RMSE is {mt['target_rmse']:.2e} in "
                    f"{_fmt_ms(o['time_ms'])} ms; Mitsuba's curve gives spp ~{mt['estimate_spp']:.0f}; rendered at spp "
                    + ", ".join(f"{t['spp']} ({_fmt_ms(t['time_ms'])} ms, RMSE {t['rmse']:.2e})" for t in mt["tries"])
                    + f": Mitsuba needs spp {last['spp']} and {_fmt_ms(last['time_ms'])} ms; our time is "
                    f"{o['time_ms'] / last['time_ms']:.2f}x Mitsuba's" + ("" if last["rmse"] <= mt["target_rmse"] * 1.02
                                                                         else " (still above our error)") + "."]
        if "steady" in s:
            st = s["steady"]
            out += ["", f"**Interleaved rounds** ({st['rounds']} rounds of {st['per_round']} calls each, jaxrt at spp "
                    f"{st['spp']}, Mitsuba at spp {st['mitsuba_spp']}, the two at equal error where they differ; "
                    "medians of the rounds' medians; spread = slowest round / fastest):", "",
                    "| renderer | median (ms) | spread (max/min) | round medians (ms) |", "|---|---|---|---|",
                    f"| jaxrt | {_fmt_ms(st['jaxrt_median'])} | {st['jaxrt_spread']:.2f} | "
                    + ", ".join(_fmt_ms(x) for x in st["jaxrt_ms"]) + " |",
                    f"| Mitsuba | {_fmt_ms(st['mitsuba_median'])} | {st['mitsuba_spread']:.2f} | "
                    + ", ".join(_fmt_ms(x) for x in st["mitsuba_ms"]) + " |", "",
                    f"Ratio jaxrt / Mitsuba per round: median {st['ratio_median']:.2f} (from {st['ratio_min']:.2f} to "
                    f"{st['ratio_max']:.2f}); jaxrt's spread over Mitsuba's: "
                    f"{st['jaxrt_spread'] / st['mitsuba_spread']:.2f}."]
        if "verify" in s:
            g, c = s["verify"]["grid"], s["verify"]["converged"]
            out += ["", f"**Agreement**: same {g['spp']} jitter-free sample positions, ours float64 vs Mitsuba: RMS "
                    f"difference {g['rms']:.1e}, max {g['max']:.1e}, {g['over_1e3']} of {g['pixels']} pixels differ by "
                    f"more than 1e-3 ({g['over_1e4']} by more than 1e-4: shadow-edge pixels, where the two renderers' "
                    f"shadow-ray offsets decide differently). Mitsuba averaged over {c['spp']} stratified spp vs the "
                    f"reference: RMSE {c['rmse']:.2e}, against {c['expected']:.2e} expected from the two renders' "
                    f"noise alone; mean difference {c['mean_diff']:+.1e}: the reference is Mitsuba's converged value."]
        if s.get("grad"):
            out += ["", "| renderer | method | parameters | spp | forward (ms) | forward+backward (ms) | ratio "
                    "| grad compile (s) | gradient |", "|---|---|---|---|---|---|---|---|---|"]
            for r in s["grad"]:
                out.append(f"| {r['renderer']} | {r['method']} | {', '.join(r['params'])} | {r['spp']} | "
                           f"{_fmt_ms(r['fwd_ms'])} | {_fmt_ms(r['grad_ms'])} | {r['grad_ms'] / r['fwd_ms']:.2f}x | "
                           f"{r['grad_compile_s']:.1f} | " + ", ".join(f"{x:.3e}" for x in r["grad"]) + " |")
            out += ["", "Forward = the same program without the gradient (ours: `jit(loss)`; Mitsuba: `mi.render` with "
                    "the same integrator, no gradient tracking). Loss: mean squared difference to 0.8 x the reference."]
        if "profile" in s:
            p = s["profile"]
            out += ["", f"**Where our forward time goes** (spp {p['spp']}, one render: wall {_fmt_ms(p['wall_ms'])} ms, "
                    f"XLA op time {_fmt_ms(p['op_ms'])} ms summed over threads):", "",
                    "| stage | op time (ms) | share |", "|---|---|---|"]
            total = sum(p["stages"].values())
            for k, v in p["stages"].items():
                out.append(f"| {STAGE_LABELS.get(k, k)} | {_fmt_ms(v)} | {100 * v / total:.0f}% |")
            lv = p["levels"]
            out += ["", f"Wavefront occupancy ({lv['camera_rays']} camera rays): " + "; ".join(
                f"level {x['level']}: {x['slots']} slots, {x['alive']} live ({100 * x['alive'] / x['slots']:.0f}%), "
                f"{x['alive_hit']} hit a surface" for x in lv["levels"]) + "."]
        out.append("")
    if "depth8" in res:
        d8 = res["depth8"]
        out += ["## Compile time of a depth-8 gradient (glass)", "",
                f"`jax.jit(jax.value_and_grad(loss))`, max_depth 8, spp 1, w.r.t. {', '.join(d8['params'])}: "
                f"compile {d8['compile_s']:.1f} s, then {_fmt_ms(d8['time_ms'])} ms per call.", ""]
    if "layout" in res:
        la = res["layout"]
        (a_label, a), (b_label, b) = la["ms"].items()
        out += ["## The array layout alone (sphere search)", "",
                f"{la['rays']} rays against {la['spheres']} spheres, float32: {a_label} {_fmt_ms(a)} ms; "
                f"{b_label} (`geometry._sphere.search`) {_fmt_ms(b)} ms, {a / b:.1f}x faster "
                f"(same hits: {la['same_hits']}, largest t difference {la['max_diff']:.1e}).", ""]
    return "\n".join(out)


def merge(results: list[dict]) -> dict:
    """Medians of the times over several runs (errors, gradients: the first run's)."""
    base = json.loads(json.dumps(results[0]))
    base["meta"]["runs"] = len(results)
    base["meta"]["load"] = [pair for r in results for pair in r["meta"]["load"]]

    def med(values):
        return statistics.median(values)

    for name, s in base["scenes"].items():
        for sect in ("forward", "grad"):
            for i, row in enumerate(s.get(sect, [])):
                for k in ("time_ms", "compile_s", "fwd_ms", "grad_ms", "grad_compile_s"):
                    if k in row:
                        row[k] = med([r["scenes"][name][sect][i][k] for r in results if name in r["scenes"]])
        if "match" in s:
            for j, t in enumerate(s["match"]["tries"]):
                vals = [r["scenes"][name]["match"]["tries"][j]["time_ms"] for r in results
                        if len(r["scenes"][name]["match"]["tries"]) > j]
                t["time_ms"] = med(vals)
    if "depth8" in base:
        for k in ("compile_s", "time_ms"):
            base["depth8"][k] = med([r["depth8"][k] for r in results if "depth8" in r])
    if "layout" in base:
        for k in base["layout"]["ms"]:
            base["layout"]["ms"][k] = med([r["layout"]["ms"][k] for r in results if "layout" in r])
    for name, s in base["scenes"].items():
        if "profile" in s:
            runs = [r["scenes"][name]["profile"] for r in results if "profile" in r["scenes"].get(name, {})]
            s["profile"]["wall_ms"] = med([p["wall_ms"] for p in runs])
            s["profile"]["op_ms"] = med([p["op_ms"] for p in runs])
            s["profile"]["stages"] = {k: med([p["stages"].get(k, 0.0) for p in runs]) for k in s["profile"]["stages"]}
    return base


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default="diffuse,mirror,glass")
    ap.add_argument("--size", type=int, default=256, help="image width = height")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls after the warm-up (median)")
    ap.add_argument("--threads", type=int, default=2, help="Mitsuba (Dr.Jit) threads")
    ap.add_argument("--ref-spp", type=int, default=16, help="samples per reference render (float64)")
    ap.add_argument("--ref-calls", type=int, default=64, help="reference renders averaged")
    ap.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "jaxrt_bench_mitsuba"),
                    help="folder for the cached references")
    ap.add_argument("--rounds", type=int, default=9, help="interleaved rounds of both renderers (0: none)")
    ap.add_argument("--per-round", type=int, default=3, help="calls of each renderer per round")
    ap.add_argument("--no-grad", action="store_true", help="skip the gradient and compile measurements")
    ap.add_argument("--profile", action="store_true", help="profile our forward pass by stage")
    ap.add_argument("--profile-spp", type=int, default=4)
    ap.add_argument("--json", help="write the raw results here")
    ap.add_argument("--out", help="write the Markdown report here (it is printed too)")
    ap.add_argument("--merge", nargs="+", metavar="RUN.json", help="report the medians of earlier --json runs")
    args = ap.parse_args(argv)

    if args.merge:
        results = []
        for p in args.merge:
            with open(p, encoding="utf-8") as f:
                results.append(json.load(f))
        md = report(merge(results))
    else:
        log = functools.partial(print, file=sys.stderr, flush=True)
        import mitsuba

        mits = Mitsuba(args.threads)
        res = {"meta": dict(size=args.size, cpu=platform.processor() or platform.machine(), cores=os.cpu_count(),
                            jax=jax.__version__, mitsuba=mitsuba.__version__, threads=args.threads, load=[loadavg()]),
               "scenes": {}}
        for name in args.scenes.split(","):
            doc, scene = load(name, args.size)
            log(f"{name}: {args.size}x{args.size}, max_depth {depth_of(doc)}")
            ref, noise_var = reference(name, doc, scene, args.ref_spp, args.ref_calls, args.cache, log)
            integ = mits.scene(doc, 1)[1]["integrator"]
            s = res["scenes"][name] = dict(depth=depth_of(doc), integrator=f"{integ['type']}" + (
                f", max_depth {integ['max_depth']}" if "max_depth" in integ else ""),
                ref=dict(spp=args.ref_spp, calls=args.ref_calls, noise_var=noise_var))
            s["forward"] = measure_forward(name, doc, scene, ref, mits, args.repeats, log)
            if "match" in CONFIG[name]:
                s["match"] = measure_match(name, doc, ref, mits, s["forward"], args.repeats, log)
            if name == "diffuse":
                s["verify"] = verify_diffuse(doc, scene, ref, noise_var, mits, args.ref_calls, args.ref_spp, log)
            if args.rounds:
                s["steady"] = measure_steady(name, doc, scene, mits, args.rounds, args.per_round, log, s.get("match"))
            if not args.no_grad:
                s["grad"] = measure_grads(name, doc, scene, ref, mits, args.repeats, log)
            if args.profile:
                s["profile"] = profile(name, scene, args.profile_spp, log)
        if not args.no_grad and "glass" in args.scenes.split(","):
            res["depth8"] = measure_depth8_compile(args.repeats, args.size, log)
        if args.profile:
            res["layout"] = layout_experiment()
            log(f"  layout: {res['layout']['ms']}")
        res["meta"]["load"] = [res["meta"]["load"] + [loadavg()]]  # one [start, end] pair per run
        if args.json:
            with open(args.json, "w", encoding="utf-8") as f:
                json.dump(res, f, indent=1)
        md = report(res)
    print(md)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            f.write(md + "\n")


if __name__ == "__main__":
    main()
