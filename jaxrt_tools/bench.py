"""``jaxrt bench``: every speed/accuracy knob, measured against a float64 reference.

For each setting: compile time (first call minus steady state), steady-state time (median of
``repeats`` calls), RMSE and the largest pixel error against a reference rendered in float64
with many samples and deep recursion. Writes a Markdown table, a CSV and a Pareto plot
(error against time).

Knobs (``SWEEPS``): ``spp`` (with each sampler), ``depth``, ``min_weight`` (adaptive depth, at the
reference's ``max_depth``), ``precision``, ``fresnel``,
``branching``, ``specialization`` (the scene's program against the general one), ``accel``
(each patch-search route, for scenes with triangles or quads), ``samples`` (the points per face
of the area lights, at the scene's spp and sampler, for scenes with area lights; its error is
against the same pixel samples with ``SAMPLES_REF`` points per face), ``fit`` (the error of the
parameters recovered by a fit with a cheaper setting from a target that is the reference) and
``mitsuba`` (Mitsuba 3's ``llvm_ad_rgb`` on the same scene, where it can express it, at each
spp: its time and its error against the same reference).
"""

from __future__ import annotations

import csv
import dataclasses
import os
import statistics
import time
from dataclasses import dataclass, field

import jax
import numpy as np

from jaxrt import render
from jaxrt.lights import REGISTRY, with_samples


@dataclass
class Row:
    knob: str
    setting: str
    compile_s: float
    time_ms: float
    rmse: float
    max_err: float
    extra: dict = field(default_factory=dict)  # "param_err": largest relative error of a fit's parameters


def _time(fn, repeats: int):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    steady = statistics.median(times)
    return np.asarray(out, np.float64), max(first - steady, 0.0), steady


def reference(scene, *, spp: int = 256, max_depth: int = 10) -> np.ndarray:
    """The reference image: float64, ``spp`` stratified samples, deep exact recursion."""
    with jax.enable_x64(True):
        sampler = "stratified" if int(np.sqrt(spp)) ** 2 == spp else "random"
        return np.asarray(render(scene, spp=spp, sampler=sampler, max_depth=max_depth, capacity=4.0), np.float64)


SWEEPS = ("spp", "depth", "min_weight", "precision", "fresnel", "branching", "specialization", "accel", "samples", "fit", "mitsuba")
DEFAULT_SWEEPS = SWEEPS[:9]  # "fit" and "mitsuba" take longer: asked for by name
SAMPLES_REF = 1024  # the points per face of the ``samples`` knob's reference


def fit_parameters(scene) -> list[str]:
    """What the ``fit`` knob recovers: each material's ``rho`` (if non-zero), ``rho_s`` and ``p``
    (if it has highlights) and ``eta`` (if it refracts)."""
    out = []
    for m in scene.materials:
        nz = lambda k: bool(np.any(np.asarray(scene.params[f"{m}.{k}"]) != 0))
        if nz("rho"):
            out.append(f"{m}.rho")
        if nz("rho_s"):
            out += [f"{m}.rho_s", f"{m}.p"]
        if nz("rho_t"):
            out.append(f"{m}.eta")
    return out


def sweep(scene, *, sweeps=DEFAULT_SWEEPS, ref=None, ref_spp=256, ref_depth=10, repeats=3, spps=(1, 4, 16, 64),
          depths=range(0, 9), base_spp=None, base_depth=None, progress=print, doc=None, base_dir=".",
          samples=(1, 4, 16, 64), min_weights=(0.0, 1e-3, 1e-2, 1e-1)) -> list[Row]:
    """Measure each knob with the others at the scene's settings (or ``base_spp``/``base_depth``).

    ``doc``/``base_dir``: the scene's document and its folder, for the ``mitsuba`` knob."""
    if ref is None:
        ref = reference(scene, spp=ref_spp, max_depth=ref_depth)
    spp0 = base_spp or scene.settings.spp
    depth0 = scene.settings.max_depth if base_depth is None else base_depth
    rows: list[Row] = []

    def run(knob, setting, x64=False, params=None, on=None, against=None, **kw):
        kw.setdefault("spp", spp0)
        kw.setdefault("max_depth", depth0)
        with jax.enable_x64(x64):
            img, c, t = _time(lambda: render(scene if on is None else on, params, **kw), repeats)
        err = img - (ref if against is None else against)
        row = Row(knob, setting, c, t * 1e3, float(np.sqrt(np.mean(err**2))), float(np.abs(err).max()))
        rows.append(row)
        if progress:
            progress(f"  {knob:10s} {setting:24s} compile {c:6.2f} s  time {t * 1e3:8.1f} ms  "
                     f"rmse {row.rmse:.2e}  max {row.max_err:.2e}")

    if "spp" in sweeps:
        for spp in spps:
            samplers = ["center"] if spp == 1 else (["grid", "stratified", "random"]
                                                    if int(np.sqrt(spp)) ** 2 == spp else ["random"])
            for s in samplers:
                run("spp", f"{spp} {s}", spp=spp, sampler=s)
    if "depth" in sweeps:
        for d in depths:
            run("max_depth", str(d), max_depth=d)
    if "min_weight" in sweeps:  # adaptive depth, at the reference's depth (where it has paths to end)
        for mw in min_weights:
            run("min_weight", f"{mw:g} at max_depth {ref_depth}" if mw else f"0 (off) at max_depth {ref_depth}",
                max_depth=ref_depth, min_weight=mw)
    if "precision" in sweeps:
        run("precision", "float32", x64=False)
        run("precision", "float64", x64=True)
    if "fresnel" in sweeps:
        for f in ("exact", "schlick"):
            run("fresnel", f, fresnel=f)
    if "branching" in sweeps:
        run("branching", "tree (exact)", branching="tree", max_depth=min(depth0, 5))
        for cap in (2.0, 1.0, 0.5):
            run("branching", f"wavefront capacity {cap:g}", branching="wavefront", capacity=cap, max_depth=min(depth0, 5))
        run("branching", "sample", branching="sample", max_depth=min(depth0, 5))
    if "specialization" in sweeps:
        # the program the scene needs against the general one (every term kept, as when every
        # parameter is being differentiated): what "a scene pays only for what it uses" saves
        from jaxrt import parameters

        run("program", "specialized (scene's terms)")
        run("program", "general (every term)", params=parameters(scene))
    if "accel" in sweeps and scene.geometry.patches is not None:
        from jaxrt.geometry import _embree

        for route in ("bvh", "embree", "brute"):
            if route == "embree" and not _embree.available():
                continue
            if route == "brute" and scene.geometry.patches.count > 20_000:
                continue  # hours at a million triangles
            run("accel", route, accel=route)
    if "samples" in sweeps and any(k.resample is not None for k in map(REGISTRY.get, scene.lights.kinds)):
        # against the same pixel samples with converged lights (float64, SAMPLES_REF points per
        # face): the error of the lights' points alone, not the pixels' (an emitter's edges)
        many = dataclasses.replace(scene, lights=with_samples(scene.lights, SAMPLES_REF))
        with jax.enable_x64(True):
            converged = np.asarray(render(many, spp=spp0, max_depth=depth0), np.float64)
        for n in samples:
            run("samples", f"{n} per face", on=dataclasses.replace(scene, lights=with_samples(scene.lights, n)),
                against=converged)
    if "fit" in sweeps:
        rows += _fit_rows(scene, ref, spp0, depth0, spps, progress)
    if "mitsuba" in sweeps:
        rows += _mitsuba_rows(doc, base_dir, ref, spps, depth0, repeats, progress)
    return rows


def _fit_rows(scene, ref, spp0, depth0, spps, progress) -> list[Row]:
    """Fit :func:`fit_parameters` from 20% off the truth, with a cheaper setting each, to the
    reference image; the row's time is the fit's, its error columns those of the recovered
    render, and ``param_err`` the largest relative error of a recovered parameter."""
    import fitting

    paths = fit_parameters(scene)
    if not paths:
        return []
    truth = {p: np.asarray(scene.params[p], np.float64) for p in paths}
    init = {p: (np.minimum(v * 1.2, 0.95) if not p.endswith((".p", ".eta")) else v * 1.2).tolist()
            for p, v in truth.items()}
    settings = [(f"spp {s}", dict(spp=s)) for s in spps if s <= 16]
    settings += [(f"max_depth {d}", dict(max_depth=d)) for d in sorted({1, depth0}) if d <= depth0]
    settings += [("fresnel schlick", dict(render_options={"fresnel": "schlick"})),
                 ("float32", dict(x32=True))]
    rows = []
    for name, kw in settings:
        kw = dict(kw)
        x32 = kw.pop("x32", False)
        kw.setdefault("spp", spp0)
        kw.setdefault("max_depth", depth0)
        # the fit's solver calls the renderer back from its own thread, where a context manager's
        # precision does not reach: switch the process's precision for the fit, then restore it
        before = bool(jax.config.jax_enable_x64)
        jax.config.update("jax_enable_x64", not x32)
        try:
            t0 = time.perf_counter()
            res = fitting.fit(scene, ref, paths, init=init, max_steps=50, **kw)
            t = time.perf_counter() - t0
            opts = dict(kw.get("render_options") or {})
            img = np.asarray(render(scene, {p: np.asarray(v) for p, v in res.recovered.items()},
                                    spp=kw["spp"], max_depth=kw["max_depth"], **opts), np.float64)
        finally:
            jax.config.update("jax_enable_x64", before)
        err = img - ref
        perr = max(float(np.max(np.abs(np.asarray(res.recovered[p]) - v) / np.maximum(np.abs(v), 1e-12)))
                   for p, v in truth.items())
        row = Row("fit", name, 0.0, t * 1e3, float(np.sqrt(np.mean(err**2))), float(np.abs(err).max()),
                  {"param_err": perr})
        rows.append(row)
        if progress:
            progress(f"  {'fit':10s} {name:24s} fit {t:6.2f} s  rmse {row.rmse:.2e}  parameters off by {perr:.2e}")
    return rows


def _mitsuba_rows(doc, base_dir, ref, spps, depth, repeats, progress) -> list[Row]:
    """Mitsuba 3 (``llvm_ad_rgb``) on the same scene at each spp: steady-state time (its scene
    loaded once, kernels compiled in the warm-up) and error against the same reference."""
    from . import mitsuba

    if doc is None or not mitsuba.available("llvm_ad_rgb"):
        if progress:
            progress("  mitsuba: not available (pip install mitsuba; libLLVM 19), skipped")
        return []
    mi = mitsuba._mitsuba("llvm_ad_rgb")
    try:
        mitsuba._check_doc(doc)
        loaded = {spp: [mi.load_dict(d) for d in mitsuba.passes(doc, base_dir=base_dir, spp=spp, max_depth=depth)]
                  for spp in spps}
    except ValueError as e:
        if progress:
            progress(f"  mitsuba: cannot express this scene ({e}), skipped")
        return []
    rows = []
    for spp in spps:
        scenes = loaded[spp]
        calls = iter(range(10**6))

        def once():
            seed = next(calls)
            return sum(np.asarray(mi.render(sc, spp=spp, seed=seed), np.float64) for sc in scenes)

        img, c, t = _time(once, repeats)
        err = img - ref
        row = Row("mitsuba", f"llvm_ad_rgb spp {spp}", c, t * 1e3, float(np.sqrt(np.mean(err**2))),
                  float(np.abs(err).max()))
        rows.append(row)
        if progress:
            progress(f"  {'mitsuba':10s} {row.setting:24s} compile {c:6.2f} s  time {t * 1e3:8.1f} ms  "
                     f"rmse {row.rmse:.2e}  max {row.max_err:.2e}")
    return rows


def write(rows: list[Row], out_dir: str, title: str = "") -> dict[str, str]:
    """Write ``bench.md``, ``bench.csv`` and ``pareto.png`` into ``out_dir``; return their paths."""
    from jaxrt.io import atomic_write

    os.makedirs(out_dir, exist_ok=True)
    paths = {k: os.path.join(out_dir, f) for k, f in (("md", "bench.md"), ("csv", "bench.csv"), ("png", "pareto.png"))}
    lines = ([f"# {title}", ""] if title else []) + [
        "| knob | setting | compile (s) | time (ms) | RMSE | max error | fit: parameter error |",
        "|---|---|---|---|---|---|---|"]
    perr = lambda r: f"{r.extra['param_err']:.2e}" if "param_err" in r.extra else ""
    lines += [f"| {r.knob} | {r.setting} | {r.compile_s:.2f} | {r.time_ms:.1f} | {r.rmse:.2e} | {r.max_err:.2e} "
              f"| {perr(r)} |" for r in rows]
    md = "\n".join(lines) + "\n"

    def write_md(tmp):
        with open(tmp, "w") as f:
            f.write(md)

    def write_csv(tmp):
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["knob", "setting", "compile_s", "time_ms", "rmse", "max_err", "param_err"])
            for r in rows:
                w.writerow([r.knob, r.setting, f"{r.compile_s:.4f}", f"{r.time_ms:.3f}", f"{r.rmse:.6e}",
                            f"{r.max_err:.6e}", f"{r.extra['param_err']:.6e}" if "param_err" in r.extra else ""])

    def write_png(tmp):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 5))
        rows_ = [r for r in rows if r.knob != "fit"]  # a fit's time is not a render's
        for knob in dict.fromkeys(r.knob for r in rows_):
            rs = [r for r in rows_ if r.knob == knob]
            ax.scatter([r.time_ms for r in rs], [max(r.rmse, 1e-12) for r in rs], label=knob)
            for r in rs:
                ax.annotate(r.setting, (r.time_ms, max(r.rmse, 1e-12)), fontsize=6, alpha=0.7)
        pts = sorted((r.time_ms, max(r.rmse, 1e-12)) for r in rows_ if r.knob != "mitsuba")
        front, best = [], np.inf
        for t, e in pts:
            if e < best:
                front.append((t, e))
                best = e
        ax.plot(*zip(*front), "k--", lw=0.8, label="Pareto front (jaxrt)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("steady-state render time (ms)")
        ax.set_ylabel("RMSE against the float64 reference")
        ax.set_title(title or "jaxrt: error against time")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(tmp, dpi=120, format="png")
        plt.close(fig)

    atomic_write(paths["md"], write_md)
    atomic_write(paths["csv"], write_csv)
    atomic_write(paths["png"], write_png)
    return paths
