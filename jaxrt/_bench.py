"""``jaxrt bench``: every speed/accuracy knob, measured against a float64 reference.

For each setting: compile time (first call minus steady state), steady-state time (median of
``repeats`` calls), RMSE and the largest pixel error against a reference rendered in float64
with many samples and deep recursion. Writes a Markdown table, a CSV and a Pareto plot
(error against time).
"""

from __future__ import annotations

import csv
import os
import statistics
import time
from dataclasses import dataclass, field

import jax
import numpy as np

from ._render import render


@dataclass
class Row:
    knob: str
    setting: str
    compile_s: float
    time_ms: float
    rmse: float
    max_err: float
    extra: dict = field(default_factory=dict)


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


SWEEPS = ("spp", "depth", "precision", "fresnel", "branching", "specialization")


def sweep(scene, *, sweeps=SWEEPS, ref=None, ref_spp=256, ref_depth=10, repeats=3, spps=(1, 4, 16, 64),
          depths=range(0, 9), base_spp=None, base_depth=None, progress=print) -> list[Row]:
    """Measure each knob with the others at the scene's settings (or ``base_spp``/``base_depth``)."""
    if ref is None:
        ref = reference(scene, spp=ref_spp, max_depth=ref_depth)
    spp0 = base_spp or scene.settings.spp
    depth0 = scene.settings.max_depth if base_depth is None else base_depth
    rows: list[Row] = []

    def run(knob, setting, x64=False, params=None, **kw):
        kw.setdefault("spp", spp0)
        kw.setdefault("max_depth", depth0)
        with jax.enable_x64(x64):
            img, c, t = _time(lambda: render(scene, params, **kw), repeats)
        err = img - ref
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
        from ._render import parameters

        run("program", "specialized (scene's terms)")
        run("program", "general (every term)", params=parameters(scene))
    return rows


def write(rows: list[Row], out_dir: str, title: str = "") -> dict[str, str]:
    """Write ``bench.md``, ``bench.csv`` and ``pareto.png`` into ``out_dir``; return their paths."""
    from .io import _atomic

    os.makedirs(out_dir, exist_ok=True)
    paths = {k: os.path.join(out_dir, f) for k, f in (("md", "bench.md"), ("csv", "bench.csv"), ("png", "pareto.png"))}
    lines = ([f"# {title}", ""] if title else []) + [
        "| knob | setting | compile (s) | time (ms) | RMSE | max error |", "|---|---|---|---|---|---|"]
    lines += [f"| {r.knob} | {r.setting} | {r.compile_s:.2f} | {r.time_ms:.1f} | {r.rmse:.2e} | {r.max_err:.2e} |"
              for r in rows]
    md = "\n".join(lines) + "\n"

    def write_md(tmp):
        with open(tmp, "w") as f:
            f.write(md)

    def write_csv(tmp):
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["knob", "setting", "compile_s", "time_ms", "rmse", "max_err"])
            for r in rows:
                w.writerow([r.knob, r.setting, f"{r.compile_s:.4f}", f"{r.time_ms:.3f}", f"{r.rmse:.6e}", f"{r.max_err:.6e}"])

    def write_png(tmp):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 5))
        for knob in dict.fromkeys(r.knob for r in rows):
            rs = [r for r in rows if r.knob == knob]
            ax.scatter([r.time_ms for r in rs], [max(r.rmse, 1e-12) for r in rs], label=knob)
            for r in rs:
                ax.annotate(r.setting, (r.time_ms, max(r.rmse, 1e-12)), fontsize=6, alpha=0.7)
        pts = sorted((r.time_ms, max(r.rmse, 1e-12)) for r in rows)
        front, best = [], np.inf
        for t, e in pts:
            if e < best:
                front.append((t, e))
                best = e
        ax.plot(*zip(*front), "k--", lw=0.8, label="Pareto front")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("steady-state render time (ms)")
        ax.set_ylabel("RMSE against the float64 reference")
        ax.set_title(title or "jaxrt: error against time")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(tmp, dpi=120, format="png")
        plt.close(fig)

    _atomic(paths["md"], write_md)
    _atomic(paths["csv"], write_csv)
    _atomic(paths["png"], write_png)
    return paths
