"""Benchmark of ``fitting.fit``: solvers x scenes x noise levels, and Mitsuba 3 as the outside baseline.

    python benchmarks/bench_fitting.py [--starts 3] [--quick] [--out RESULTS.md]

Prints Markdown tables:

1. per scene, noise level (0, 1%, 5% of the target's mean, Gaussian) and solver: the success
   rate over several random starts 30-50% off the truth, the mean number of steps, the mean
   wall time of a fit (compiled programs warm: each scene is compiled once, first) and the
   median final relative error (max over components). A fit *succeeds* when every component
   is within ``max(1e-3 |true|, 3 standard errors)`` of the truth, the standard errors being those
   of the lowest-loss fit of that case (so a noisy case asks for what the data can give);
2. the same diffuse ``rho`` fitted on the same scene by our LM and by Mitsuba 3 (``mi.ad.Adam``,
   ``direct`` integrator, ``llvm_ad_rgb``; the best of three learning rates), each against its
   own renderer's target: time and iterations to reach a relative error of 1e-3, cold (first
   run in the process: compilation included) and warm (a second run), and the ratio.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

os.environ.setdefault("DRJIT_LIBLLVM_PATH", "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the checkout's packages

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxrt  # noqa: E402
import fitting  # noqa: E402
from fitting._residuals import render  # noqa: E402

W, H = 48, 36


def _camera(eye, look_at, width=W, height=H):
    return {"eye": eye, "look_at": look_at, "up": [0, 1, 0], "fov": 40, "width": width, "height": height}


GLASS = {
    "camera": _camera([0, 0.5, 4], [0, 0.5, 0]),
    "render": {"spp": 1, "max_depth": 2},
    "ambient": 0.05,
    "materials": {"wall": {"rho": [0.7, 0.6, 0.5]},
                  "plastic": {"rho": [0.6, 0.2, 0.1], "rho_s": 0.5, "p": 30},
                  "glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5}},
    "shapes": [{"type": "plane", "point": [0, 0, -3], "normal": [0, 0, 1], "material": "wall"},
               {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "plastic"},
               {"type": "sphere", "center": [0.6, 0.5, 0], "radius": 0.5, "material": "glass"}],
    "lights": [{"type": "point", "position": [-1, 3, 1], "power": 200}],
}
QUAD = {
    "camera": _camera([0, 0, 3], [0, 0, 0]),
    "render": {"spp": 1, "max_depth": 0},
    "ambient": 0.1,
    "materials": {"plastic": {"rho": [0.5, 0.4, 0.3], "rho_s": 0.5, "p": 40}},
    "shapes": [{"type": "quad", "corner": [-2, -1.5, 0], "edge1": [4, 0, 0], "edge2": [0, 3, 0], "material": "plastic"}],
    "lights": [{"type": "directional", "direction": [0.3, 0, 1], "irradiance": 1.0}],
}
DIFFUSE = {  # also the Mitsuba comparison: no ambient, black background, direct light only
    "camera": _camera([0, 1.2, 4], [0, 0.5, 0]),
    "render": {"spp": 1, "max_depth": 0},
    "materials": {"floor": {"rho": [0.7, 0.7, 0.7]}, "plastic": {"rho": [0.6, 0.2, 0.1]}},
    "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
               {"type": "sphere", "center": [0, 0.5, 0], "radius": 0.5, "material": "plastic"}],
    "lights": [{"type": "point", "position": [2, 4, 3], "power": 300}],
}
CASES = [  # (name, document, true values)
    ("diffuse sphere: rho", DIFFUSE, {"plastic.rho": [0.6, 0.2, 0.1]}),
    ("plastic quad: rho, rho_s, p", QUAD, {"plastic.rho": [0.5, 0.4, 0.3], "plastic.rho_s": [0.5] * 3,
                                           "plastic.p": 40.0}),
    ("glass over a wall: eta", GLASS, {"glass.eta": 1.5}),
    ("glass scene: rho, rho_s, p, eta", GLASS, {"plastic.rho": [0.6, 0.2, 0.1], "plastic.rho_s": [0.5] * 3,
                                                "plastic.p": 30.0, "glass.eta": 1.5}),
]
NOISE = (0.0, 0.01, 0.05)
MAX_STEPS = {"adam": 300}


def start(truth: dict, rng) -> dict:
    """Each component 30-50% off (eta: its distance from 1), in a random direction."""
    out = {}
    for path, v in truth.items():
        v = np.asarray(v, np.float64)
        f = 1 + rng.choice([-1, 1], v.shape) * rng.uniform(0.3, 0.5, v.shape)
        s = 1 + (v - 1) * f if path.endswith(".eta") else v * f
        if path.rsplit(".", 1)[-1] in ("rho", "rho_s"):
            s = np.clip(s, 0.02, 0.95)
        out[path] = s.tolist()
    return out


def max_rel_err(truth: dict, got: dict) -> float:
    return max(float(np.max(np.abs(np.asarray(got[p]) - np.asarray(t)) / np.abs(np.asarray(t)))) for p, t in truth.items())


def success(truth: dict, got: dict, ref_stderr: dict) -> bool:
    for p, t in truth.items():
        t, g = np.asarray(t, np.float64), np.asarray(got[p], np.float64)
        se = np.asarray([np.nan if s is None else s for s in np.atleast_1d(ref_stderr[p])], np.float64)
        tol = np.maximum(1e-3 * np.abs(t), np.nan_to_num(3 * se, nan=0.0))
        if np.any(np.abs(g - t) > tol):
            return False
    return True


def solver_table(starts: int, solvers, noises, cases) -> str:
    rows = ["| scene | noise | solver | success | steps (mean) | wall time s (mean) | final rel. error (median) |",
            "|---|---|---|---|---|---|---|"]
    for name, doc, truth in cases:
        scene = jaxrt.scene_from_dict(doc)
        clean = render(scene, truth)
        t0 = time.perf_counter()
        for solver in solvers:  # compile once per scene and solver, outside the timings
            fitting.fit(scene, clean, list(truth), init=start(truth, np.random.default_rng(99)), solver=solver,
                        max_steps=2)
        print(f"# {name}: compiled in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
        for noise in noises:
            rng = np.random.default_rng(1)
            target = clean + rng.normal(0.0, noise * float(np.mean(clean)), clean.shape) if noise else clean
            inits = [start(truth, np.random.default_rng(100 + i)) for i in range(starts)]
            results = {s: [fitting.fit(scene, target, list(truth), init=i, solver=s,
                                       max_steps=MAX_STEPS.get(s, 100)) for i in inits] for s in solvers}
            for solver in solvers:
                ok, steps, wall, errs = 0, [], [], []
                for j, res in enumerate(results[solver]):
                    best = min((results[s][j] for s in solvers), key=lambda r: r.loss)
                    ok += success(truth, res.recovered, best.stderr)
                    steps.append(res.steps), wall.append(res.wall_time_s), errs.append(max_rel_err(truth, res.recovered))
                rows.append(f"| {name} | {noise:.0%} | {solver} | {ok}/{len(inits)} | {statistics.mean(steps):.1f} | "
                            f"{statistics.mean(wall):.3f} | {statistics.median(errs):.1e} |")
                print(rows[-1], file=sys.stderr, flush=True)
    return "\n".join(rows)


# ----------------------------------------------------------------------------- Mitsuba baseline


def _time_to(history_values, elapsed, truth, level=1e-3):
    for i, (vals, t) in enumerate(zip(history_values, elapsed)):
        if max_rel_err(truth, vals) <= level:
            return t, i
    return None, None


def ours_to_1e3(scene, target, truth, init, **kw):
    res = fitting.fit(scene, target, list(truth), init=init, **kw)
    t, it = _time_to(res.history_values, res.elapsed_history, truth)
    return t, it, max_rel_err(truth, res.recovered)


def mitsuba_to_1e3(doc, truth, init, lr, max_iter=400):
    import drjit as dr
    import mitsuba as mi

    from jaxrt_tools import mitsuba as jm

    mi.set_variant("llvm_ad_rgb")
    true = np.asarray(truth["plastic.rho"])
    scene = mi.load_dict(jm.to_mitsuba(doc, integrator="direct"))
    params = mi.traverse(scene)
    key = [k for k in params.keys() if k.endswith("reflectance.value") and
           np.allclose(np.asarray(params[k]).ravel(), true, atol=1e-6)][0]
    target = mi.TensorXf(np.asarray(mi.render(scene, params, spp=1, seed=0)))
    t0 = time.perf_counter()
    opt = mi.ad.Adam(lr=lr)
    opt[key] = mi.Color3f(*init["plastic.rho"])
    params.update(opt)
    for it in range(1, max_iter + 1):
        img = mi.render(scene, params, spp=1, seed=0)
        loss = dr.mean(dr.square(img - target), axis=None)
        dr.backward(loss)
        opt.step()
        opt[key] = dr.clip(opt[key], 0.0, 1.0)
        params.update(opt)
        err = float(np.max(np.abs(np.asarray(opt[key]).ravel() - true) / true))
        if err <= 1e-3:
            return time.perf_counter() - t0, it, err
    return None, None, err


def mitsuba_table() -> str:
    truth = {"plastic.rho": [0.6, 0.2, 0.1]}
    init = {"plastic.rho": [0.35, 0.29, 0.14]}
    rows = ["| optimiser | renderer | run | time to rel. error 1e-3 (s) | iterations | final rel. error |",
            "|---|---|---|---|---|---|"]
    # ours: a scene content (other size) not compiled before, so that the cold run includes compilation
    doc = dict(DIFFUSE, camera=_camera([0, 1.2, 4], [0, 0.5, 0], 64, 48))
    scene = jaxrt.scene_from_dict(doc)
    target = np.asarray(jaxrt.render(scene))  # jaxrt's own program: the fit still compiles its own
    ours = {}
    for run in ("cold", "warm"):
        ours[run] = ours_to_1e3(scene, target, truth, init)
        t, it, err = ours[run]
        rows.append(f"| fitting LM (optimistix), float64 | jaxrt (JAX, CPU) | {run} | "
                    f"{'n/a' if t is None else f'{t:.3f}'} | {it} | {err:.1e} |")
    for _ in range(2):  # the first run compiles Adam's step
        t, it, err = ours_to_1e3(scene, target, truth, init, solver="adam", learning_rate=0.05, max_steps=400)
    ours["adam"] = (t, it, err)
    rows.append(f"| fitting Adam (optax, lr 0.05), float64 | jaxrt (JAX, CPU) | warm | "
                f"{'n/a' if t is None else f'{t:.3f}'} | {it} | {err:.1e} |")
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        rows.append("| mi.ad.Adam | Mitsuba 3 | - | not installed | | |")
        return "\n".join(rows)
    best = {}
    runs = [("cold", 0.05)] + [("warm", lr) for lr in (0.05, 0.02, 0.01)]  # cold: the first run in the process
    found = {"cold": [], "warm": []}
    for run, lr in runs:
        t, it, err = mitsuba_to_1e3(doc, truth, init, lr)
        found[run].append((np.inf if t is None else t, lr, it, err))
    for run in ("cold", "warm"):
        t, lr, it, err = min(found[run])
        best[run] = t
        rows.append(f"| mi.ad.Adam (lr {lr}) | Mitsuba 3.{mitsuba.__version__.split('.', 1)[1]} llvm_ad_rgb, direct | "
                    f"{run} | {'n/a' if not np.isfinite(t) else f'{t:.3f}'} | {it} | {err:.1e} |")
    for run in ("cold", "warm"):
        if ours[run][0] and np.isfinite(best[run]):
            rows.append(f"| ratio Mitsuba Adam / our LM | | {run} | {best[run] / ours[run][0]:.1f}x | | |")
    if ours["adam"][0] and np.isfinite(best["warm"]):
        rows.append(f"| ratio Mitsuba Adam / our Adam | | warm | {best['warm'] / ours['adam'][0]:.1f}x | | |")
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--starts", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="two scenes, noise 0 and 1%%, LM and Adam only")
    p.add_argument("--no-mitsuba", action="store_true")
    p.add_argument("--out", help="also write the tables to this Markdown file")
    a = p.parse_args(argv)
    solvers = ("lm", "adam") if a.quick else fitting.SOLVERS
    noises = NOISE[:2] if a.quick else NOISE
    cases = CASES[:2] if a.quick else CASES
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    head = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load average {load:.1f}; "
            f"jax {jax.__version__}, float64, {W}x{H} images, spp 1")
    t0 = time.perf_counter()
    parts = [f"fitting benchmark ({head})", "", solver_table(a.starts, solvers, noises, cases)]
    if not a.no_mitsuba:
        parts += ["", mitsuba_table()]
    parts += ["", f"total {time.perf_counter() - t0:.0f} s"]
    text = "\n".join(parts)
    print(text)
    if a.out:
        with open(a.out, "w", encoding="utf-8") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
