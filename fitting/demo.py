"""``fitting demo``: render jaxrt's bundled scene with known materials and recover them.

The scene (``jaxrt/scenes/default.json``: a Phong plastic, a glass sphere and a lightly
mirroring floor) is rendered at a reduced size, then ``plastic.rho``, ``plastic.rho_s``,
``plastic.p`` and ``glass.eta`` are fitted from a start 30-50% off.

About ``glass.eta``: through the glass one sees the floor's shadow edges and the horizon, and
these edges move with ``eta``. The renderer's derivatives are those of point samples, which
miss edge motion, so with one sample per pixel (``--spp 1``: the pixel is the point sample) the
fit of ``eta`` stops a little short of the truth (9.6e-5 relative). At the default spp 4 the fit
differentiates ``eta`` as the antialiased pixel, then, in the same solve, polishes with plain AD
(``fit(..., edge_grad="auto")``), and recovers every parameter to about 1e-12 in 17 steps. The
target is rendered through the fit's own program, so the whole demo compiles one large program
(kept in the persistent compilation cache: a second run compiles nothing).
"""

from __future__ import annotations

import json
import os
import time
from importlib import resources

import numpy as np

TRUE_PATHS = ("plastic.rho", "plastic.rho_s", "plastic.p", "glass.eta")
START = {"plastic.rho": [0.35, 0.15, 0.15], "plastic.rho_s": 0.3, "plastic.p": 25.0, "glass.eta": 1.3}


def default_scene_path() -> str:
    return str(resources.files("jaxrt") / "scenes" / "default.json")


def demo_document(width: int = 160, height: int = 120, spp: int = 4) -> dict:
    """The bundled scene's document at another size and sample count."""
    with resources.files("jaxrt").joinpath("scenes", "default.json").open("r", encoding="utf-8") as f:
        doc = json.load(f)
    doc["camera"].update(width=int(width), height=int(height))
    doc.setdefault("render", {}).update(spp=int(spp))
    doc["render"].pop("sampler", None)  # the default sampler for this spp
    return doc


def _relative_error(true, got):
    t, g = np.asarray(true, np.float64), np.asarray(got, np.float64)
    return float(np.max(np.abs(g - t) / np.abs(t)))


def run_demo(out=None, width: int = 160, height: int = 120, spp: int = 4, solver: str = "auto",
             max_steps: int = 50, callback=None, printer=print):
    import jaxrt

    from ._fit import edge_paths, fit
    from ._params import components
    from ._report import table, write_outputs
    from ._residuals import render

    t0 = time.perf_counter()
    scene = jaxrt.scene_from_dict(demo_document(width, height, spp), base_dir=os.path.dirname(default_scene_path()),
                                  file=default_scene_path())
    truth = {p: np.asarray(v).tolist() for p, v in jaxrt.parameters(scene).items() if p in TRUE_PATHS}
    printer(f"fitting demo: {default_scene_path()} at {width}x{height}, spp {spp}; "
            f"recovering {', '.join(TRUE_PATHS)}")
    # through the value program that the fit's pixel derivative of glass.eta uses: no compile of its own
    target = render(scene, truth, edge_paths=edge_paths([scene], components(list(truth), scene.params), None))
    t1 = time.perf_counter()
    printer(f"target rendered (with compilation) in {t1 - t0:.1f} s")
    result = fit(scene, target, list(TRUE_PATHS), solver=solver, init=START, max_steps=max_steps, callback=callback)
    printer("")
    printer(table(result, truth))
    printer("")
    errs = {p: _relative_error(truth[p], result.recovered[p]) for p in TRUE_PATHS}
    printer("relative error: " + ", ".join(f"{p} {e:.1e}" for p, e in errs.items()))
    eta_off = abs(result.recovered["glass.eta"] - truth["glass.eta"])
    se = result.stderr["glass.eta"]
    if errs["glass.eta"] > 1e-6:
        within = "within" if se is not None and eta_off <= 3 * se else "outside"
        how = ("the eta derivative was that of the antialiased pixels (edge_grad), whose sampling error remains"
               if result.edge_grad else
               "with one sample per pixel the eta derivative is that of point samples, which misses the shadow edges "
               "and the horizon moving through the glass (spp 4, the default, uses the pixel's derivative)")
        printer(f"note: glass.eta is {eta_off:.2g} off ({within} 3 standard errors): {how}")
    printer(f"{result.solver}: {result.result.split(':')[0]} after {result.steps} steps; fit {result.wall_time_s:.1f} s, "
            f"total {time.perf_counter() - t0:.1f} s")
    for w in result.warnings:
        printer(f"warning: {w}")
    if out:
        jaxrt.save_image(os.path.join(out, "target.exr"), target)
        jaxrt.save_image(os.path.join(out, "target.png"), target)
        written = write_outputs(os.path.join(out, "result.json"), result,
                                {"true": truth, "relative_error": errs, "scene": default_scene_path(),
                                 "width": width, "height": height, "spp": spp})
        printer("wrote " + ", ".join([os.path.join(out, "target.exr"), os.path.join(out, "target.png")] + written))
    return result
