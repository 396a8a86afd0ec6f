"""Time to an answer of ``fitting`` runs, each in a fresh process, cold (an empty compilation
cache) and warm (the cache the cold run filled), as a user runs them.

    python benchmarks/bench_fit_time.py [--out docs/bench/fit_time.md] [--cases demo,eta,four]

Cases: ``demo`` (``fitting demo``: the bundled scene at 160x120, spp 4, four parameters);
``eta`` (one refractive index on a glass sphere over tiles, 160x120, spp 4, ``grid``, max_depth
5, from the starts 1.1, 1.3, 1.6, 2.0, 2.5: the first start cold, the others and a second pass
warm); ``four`` (``fitting fit`` of three of the bundled scene's parameters, p, eta, rho_s, at 160x120
from its EXR target).
Prints a Markdown table: wall time from the command to its end, steps, XLA compiles, cache hits,
the error of the answer.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))


def eta_doc():
    from test_edge_gradients import checker_doc

    doc = checker_doc(width=160, height=120)
    doc["render"].update(spp=4, sampler="grid", max_depth=5)
    return doc


def run(argv, env):
    t0 = time.perf_counter()
    r = subprocess.run(argv, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed:\n{r.stderr[-2000:]}")
    return wall, r.stdout


def fit_case(name, scene, target, params, init, env, truth):
    out = os.path.join(env["_WORK"], f"{name}.json")
    argv = [sys.executable, "-m", "fitting.cli", "fit", scene, "--target", target, "--params", params,
            "-q", "-o", out] + (["--init", init] if init else [])
    wall, _ = run(argv, env)
    data = json.load(open(out))
    err = max(abs(data["recovered"][k] - v) / abs(v) for k, v in truth.items()) if truth else float("nan")
    proc = data.get("timing", {}).get("process", {})  # absent in revisions before the timing
    return dict(case=name, wall=wall, steps=data["iterations"], renders=data.get("timing", {}).get("calls", ""),
                solver=data.get("solver", ""), compiles=proc.get("xla_compiles", ""),
                hits=proc.get("cache_hits", ""), err=err)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", default="demo,eta,four")
    ap.add_argument("--out")
    ap.add_argument("--once", action="store_true",
                    help="cold runs only (for a revision without the compilation cache: PYTHONPATH=its checkout)")
    args = ap.parse_args()
    cases = args.cases.split(",")
    rows = []
    work = tempfile.mkdtemp(prefix="bench-fit-")
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=os.path.join(work, "cache"), _WORK=work)
    env.pop("JAXRT_NO_CACHE", None)
    import numpy as np

    import jaxrt
    if "demo" in cases:
        cache = os.path.join(work, "cache-demo")
        e = dict(env, JAX_COMPILATION_CACHE_DIR=cache)
        for label in ("cold",) if args.once else ("cold", "warm"):
            wall, out = run([sys.executable, "-m", "fitting.cli", "demo", "-q"], e)
            steps = next((ln.split("after ")[1].split(" steps")[0] for ln in out.splitlines() if " steps; fit " in ln), "?")
            err = next((ln for ln in out.splitlines() if ln.startswith("relative error")), "")
            rows.append(dict(case=f"fitting demo ({label})", wall=wall, steps=steps, renders="", solver="lm",
                             compiles="", hits="",
                             err=max(float(t.split()[-1]) for t in err.split(":")[1].split(","))))
    if "eta" in cases:
        import jax
        jax.config.update("jax_enable_x64", True)
        scene_path = os.path.join(work, "eta.json")
        json.dump(eta_doc(), open(scene_path, "w"))
        target = os.path.join(work, "eta.exr")
        img = np.asarray(jaxrt.render(jaxrt.load_scene(scene_path)))
        jaxrt.save_image(target, img)
        e = dict(env, JAX_COMPILATION_CACHE_DIR=os.path.join(work, "cache-eta"))
        for rnd in ("cold",) if args.once else ("cold", "warm"):
            for start in (1.1, 1.3, 1.6, 2.0, 2.5):
                label = "cold" if (rnd == "cold" and start == 1.1) else "warm"
                row = fit_case(f"eta-{rnd}-{start}", scene_path, target, "glass.eta", f"glass.eta={start}", e,
                               {"glass.eta": 1.5})
                row["case"] = f"one eta from {start} ({label})"
                rows.append(row)
    if "four" in cases:
        import jax
        jax.config.update("jax_enable_x64", True)
        from fitting.demo import default_scene_path, demo_document
        doc = demo_document()
        scene_path = os.path.join(os.path.dirname(default_scene_path()), ".bench-four.json")
        json.dump(doc, open(scene_path, "w"))
        scene = jaxrt.load_scene(scene_path)
        target = os.path.join(work, "four.exr")
        jaxrt.save_image(target, np.asarray(jaxrt.render(scene)))
        e = dict(env, JAX_COMPILATION_CACHE_DIR=os.path.join(work, "cache-four"))
        for label in ("cold",) if args.once else ("cold", "warm"):
            row = fit_case(f"four-{label}", scene_path, target, "plastic.p,glass.eta,plastic.rho_s",
                           "plastic.p=25,glass.eta=1.3,plastic.rho_s=0.3", e, {"plastic.p": 40.0, "glass.eta": 1.5})
            row["case"] = f"bundled scene 160x120: p, eta, rho_s ({label})"
            rows.append(row)
        os.remove(scene_path)
    lines = ["| case | solver | wall s | steps | renders | XLA compiles | cache hits | relative error |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['solver']} | {r['wall']:.1f} | {r['steps']} | {r['renders']} | {r['compiles']} "
                     f"| {r['hits']} | {r['err']:.1e} |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
