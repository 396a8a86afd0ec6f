"""Trace once, shade many (issue 39): fit times of two scenes a user might bring, and the cost of
one evaluation (value and Jacobian of 10 unknowns) through ``jaxrt.render`` against
``jaxrt.shade`` on a record of ``jaxrt.trace``.

    python benchmarks/bench_trace_shade.py [--out FILE.md] [--code DIR | --compare BEFORE_DIR]
        [--cases glass38,mesh20k] [--parts fits,eval] [--rounds 5] [--fit-rounds 1]
        [--accel auto|bvh|embree|brute] [--quick]

    python benchmarks/bench_trace_shade.py --compare /work/before --out docs/bench/trace_shade.md

Scenes (scene-format JSON written to a temporary folder, 160x120; ``--quick``: 80x60, spp 1):
``glass38``: a glass sphere (eta 1.5) over a floor of 36 tiled quads (6x6, ``white``/``black``)
and a back wall quad, 38 shapes, spp 4 ``grid``, max_depth 5, ambient light only (the first
scene of issue 39; more than 24 patches, so ``accel="auto"`` takes Embree);
``mesh20k``: a smooth icosphere of 20,480 triangles (trimesh, a PLY next to the scene) with a
Phong material ``mesh`` over a floor of 36 quads (material ``floor``), one point light, spp 4,
max_depth 2.

Fits (``--parts fits``): ``fitting fit`` in a fresh process each, with ``PYTHONPATH`` set to the
checkout under test; cold = an empty cache folder (``JAXRT_CACHE_DIR``), warm = the same job
again with the folder the cold run filled. ``glass38`` fits ``glass.eta`` from 1.3;
``mesh20k`` fits ``mesh.rho, mesh.rho_s, mesh.p, floor.rho`` (10 unknowns) from a start 30-45%
off. Targets are rendered by ``jaxrt render --x64`` of the scene at the true values (the first
checkout's, shared by both sides of ``--compare``). Reported: wall time of the process, the
fit's own ``wall_time_s``, steps, evaluations, XLA compiles, persistent-cache hits, programs
exported / loaded (from ``timing.process`` of the result JSON, where the checkout has it) and
the largest relative error of a recovered value (per channel) against the truth.

Per evaluation (``--parts eval``), in one process per checkout, rounds interleaved, medians of
``--rounds``: the 10 unknowns of ``mesh20k``, and of the bundled scene at 160x120, spp 4
(``plastic.rho, plastic.rho_s, plastic.p, floor.rho``: none moves a ray); the value (a jitted
render taking the 10 values as a vector) and the Jacobian (``jax.jacfwd`` of it, jitted), for
``jaxrt.render(scene, params)`` and for ``jaxrt.shade(scene, record, params)`` with
``record = jaxrt.trace(scene, varied=paths)`` (the record traced once, outside the timing; its
own time is a column). A checkout without ``jaxrt.trace`` prints ``n/a`` for shade. float64, as
the fits run (``--x32``: float32).

``--compare BEFORE`` runs both checkouts in one invocation, interleaved (fits: before cold,
after cold, before warm, after warm, per case; evaluations: one process each, one after the
other); the "after" checkout is ``--code`` (default: the checkout holding this script).
``--accel`` goes to every fit's command line and to render/trace (default: none, so ``auto``);
a checkout whose ``fitting fit`` has no ``--accel`` gets ``n/a`` for its fits then.
Times on a shared 2-core machine vary by 10-30% from one run to the next: compare columns of
one invocation, not across days.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)

# ----------------------------------------------------------------------------- the scenes

ETA_TRUE, ETA_START = 1.5, 1.3
MESH_TRUTH = {"mesh.rho": [0.6, 0.25, 0.1], "mesh.rho_s": [0.4, 0.35, 0.3], "mesh.p": 30.0,
              "floor.rho": [0.5, 0.6, 0.7]}
MESH_INIT = {"mesh.rho": [0.84, 0.16, 0.14], "mesh.rho_s": [0.24, 0.5, 0.42], "mesh.p": 18.0,
             "floor.rho": [0.7, 0.36, 0.45]}  # each value 30-45% off
DEFAULT_PATHS = ["plastic.rho", "plastic.rho_s", "plastic.p", "floor.rho"]


def tiles(n, size, y, materials):
    """An ``n x n`` floor of quads over ``[-size/2, size/2]^2`` at height ``y``, facing up;
    material ``materials[(i + j) % len(materials)]``."""
    s = size / n
    return [{"type": "quad", "corner": [-size / 2 + j * s, y, -size / 2 + i * s], "edge1": [0, 0, s],
             "edge2": [s, 0, 0], "material": materials[(i + j) % len(materials)]}
            for i in range(n) for j in range(n)]


def glass38_doc(width, height, spp):
    """The glass sphere of ``tests/test_edge_gradients.py``'s ``checker_doc`` (camera, materials,
    ambient light) over 36 tiled quads and a back wall: 38 shapes."""
    shapes = tiles(6, 4.0, 0.0, ["white", "black"])
    shapes.append({"type": "quad", "corner": [-3.0, 0.0, -2.0], "edge1": [6.0, 0, 0], "edge2": [0, 3.0, 0],
                   "material": "white"})  # the back wall, facing the camera
    shapes.append({"type": "sphere", "center": [0, 0.5, 0], "radius": 0.5, "material": "glass"})
    return {
        "format": 1,
        "camera": {"eye": [0, 1.3, 2.4], "look_at": [0, 0.35, 0], "up": [0, 1, 0], "fov": 45,
                   "width": width, "height": height},
        "render": {"spp": spp, "sampler": "grid", "max_depth": 5},
        "background": [0.1, 0.15, 0.3],
        "ambient": 1.0,
        "materials": {"white": {"rho": 0.9}, "black": {"rho": 0.05},
                      "glass": {"rho_r": 1, "rho_t": 1, "eta": ETA_TRUE}},
        "shapes": shapes,
    }


def mesh20k_doc(width, height, spp, mesh_file):
    return {
        "format": 1,
        "camera": {"eye": [0, 1.5, 3.0], "look_at": [0, 0.45, 0], "up": [0, 1, 0], "fov": 40,
                   "width": width, "height": height},
        "render": {"spp": spp, "sampler": "grid", "max_depth": 2},
        "background": [0.05, 0.07, 0.1],
        "ambient": 0.1,
        "materials": {"mesh": {"rho": MESH_TRUTH["mesh.rho"], "rho_s": MESH_TRUTH["mesh.rho_s"],
                               "p": MESH_TRUTH["mesh.p"]},
                      "floor": {"rho": MESH_TRUTH["floor.rho"]}},
        "shapes": [{"type": "mesh", "file": mesh_file, "material": "mesh", "smooth": True,
                    "transform": {"scale": 0.5, "translate": [0, 0.5, 0]}}] + tiles(6, 4.0, 0.0, ["floor"]),
        "lights": [{"type": "point", "position": [1.5, 3, 2.5], "power": 200}],
    }


def default_doc(width, height, spp):
    with open(os.path.join(REPO, "jaxrt", "scenes", "default.json")) as f:
        doc = json.load(f)
    doc["camera"].update(width=width, height=height)
    doc["render"]["spp"] = spp
    if spp == 1:
        doc["render"]["sampler"] = "center"
    return doc


def write_scenes(work, quick):
    """The three scene files (and the mesh's PLY) in ``work``; returns {name: path}."""
    import trimesh

    w, h, spp = (80, 60, 1) if quick else (160, 120, 4)
    mesh = trimesh.creation.icosphere(subdivisions=5)  # 20,480 faces, radius 1
    mesh.export(os.path.join(work, "sphere20k.ply"))
    docs = {"glass38": glass38_doc(w, h, spp), "mesh20k": mesh20k_doc(w, h, spp, "sphere20k.ply"),
            "default": default_doc(w, h, spp)}
    paths = {}
    for name, doc in docs.items():
        paths[name] = os.path.join(work, f"{name}.json")
        with open(paths[name], "w") as f:
            json.dump(doc, f, indent=1)
    return paths


FITS = {
    "glass38": dict(params="glass.eta", init=f"glass.eta={ETA_START}", truth={"glass.eta": ETA_TRUE},
                    what=f"glass38: glass.eta from {ETA_START}"),
    "mesh20k": dict(params=",".join(MESH_TRUTH), init=",".join(f"{k}={json.dumps(v)}" for k, v in MESH_INIT.items()),
                    truth=MESH_TRUTH, what="mesh20k: 10 unknowns from 30-45% off"),
}

# ----------------------------------------------------------------------------- subprocesses


def env_for(code, cache):
    env = dict(os.environ, PYTHONPATH=os.path.abspath(code), JAXRT_CACHE_DIR=cache, JAX_COMPILATION_CACHE_DIR=cache)
    env.pop("JAXRT_NO_CACHE", None)
    return env


def run(argv, env, check=True):
    t0 = time.perf_counter()
    r = subprocess.run(argv, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if check and r.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return wall, r


def has_fit_accel(code):
    _, r = run([sys.executable, "-m", "fitting.cli", "fit", "--help"], env_for(code, tempfile.gettempdir()),
               check=False)
    return "--accel" in r.stdout


def render_target(code, scene, target, work):
    env = env_for(code, os.path.join(work, "cache-targets"))
    run([sys.executable, "-m", "jaxrt.cli", "render", scene, "-o", target, "--x64"], env)


def rel_error(recovered, truth):
    errs = []
    for k, v in truth.items():
        got = recovered.get(k)
        if got is None:
            return float("nan")
        for a, b in zip(got if isinstance(got, list) else [got], v if isinstance(v, list) else [v]):
            errs.append(abs(a - b) / abs(b))
    return max(errs)


def fit_once(case, label, code, scene, target, cache, work, accel, tag):
    spec = FITS[case]
    out = os.path.join(work, f"fit-{case}-{label}-{tag}.json")
    argv = [sys.executable, "-m", "fitting.cli", "fit", scene, "--target", target, "--params", spec["params"],
            "--init", spec["init"], "-q", "-o", out] + (["--accel", accel] if accel else [])
    row = dict(case=spec["what"], code=label, run=tag)
    try:
        wall, _ = run(argv, env_for(code, cache))
    except RuntimeError as e:
        print(f"bench_trace_shade: {case} ({label}, {tag}) failed: {str(e)[-800:]}", file=sys.stderr)
        return dict(row, wall=float("nan"), failed=True)
    with open(out) as f:
        data = json.load(f)
    timing = data.get("timing", {}) or {}
    proc = timing.get("process", {}) or {}
    return dict(row, wall=wall, fit_s=data.get("wall_time_s", float("nan")), steps=data.get("iterations", ""),
                calls=timing.get("calls", ""), compiles=proc.get("xla_compiles", ""),
                hits=proc.get("cache_hits", ""),
                stored=f"{proc.get('programs_exported', '')} / {proc.get('programs_loaded', '')}" if proc else "",
                err=rel_error(data.get("recovered", {}), spec["truth"]), result=data.get("result", ""))


def fits(codes, cases, scenes, work, accel, fit_rounds):
    rows = []
    ok = {label: (not accel) or has_fit_accel(code) for label, code in codes}
    for case in cases:
        target = os.path.join(work, f"{case}-target.exr")
        render_target(codes[0][1], scenes[case], target, work)
        for rnd in range(fit_rounds):
            caches = {label: tempfile.mkdtemp(prefix=f"cache-{case}-{label}-", dir=work) for label, _ in codes}
            for tag in ("cold", "warm"):
                for label, code in codes:
                    if not ok[label]:
                        rows.append(dict(case=FITS[case]["what"], code=label, run=tag, wall=float("nan"),
                                         failed=True, note="no --accel"))
                        continue
                    row = fit_once(case, label, code, scenes[case], target, caches[label], work, accel,
                                   f"{tag}{rnd}")
                    row["run"] = tag if fit_rounds == 1 else f"{tag} #{rnd + 1}"
                    rows.append(row)
                    print(f"  {row['case']} [{label}, {row['run']}]: {row.get('wall', float('nan')):.1f} s, "
                          f"error {row.get('err', float('nan')):.1e}", file=sys.stderr, flush=True)
            for c in caches.values():
                shutil.rmtree(c, ignore_errors=True)
    return rows


def evals(codes, scenes, work, rounds, accel, x32):
    out = []
    for label, code in codes:
        result = os.path.join(work, f"eval-{label}.json")
        argv = [sys.executable, os.path.abspath(__file__), "--_worker", result, "--rounds", str(rounds),
                "--_scenes", json.dumps({k: scenes[k] for k in ("mesh20k", "default")})]
        argv += (["--accel", accel] if accel else []) + (["--x32"] if x32 else [])
        env = env_for(code, os.path.join(work, "cache-eval"))
        env["JAXRT_NO_CACHE"] = "1"
        try:
            run(argv, env)
        except RuntimeError as e:
            print(f"bench_trace_shade: evaluations with {label} failed: {str(e)[-1500:]}", file=sys.stderr)
            continue
        with open(result) as f:
            for row in json.load(f):
                out.append(dict(row, code=label))
    return out

# ----------------------------------------------------------------------------- the worker (one checkout)



def shade_fns(jaxrt, jax, scene, paths, unflat, x0, kw, fns, args, row):
    """Adds the shade value/Jacobian and the trace to ``fns`` (with their arguments)."""
    t0 = time.perf_counter()
    record = jax.block_until_ready(jaxrt.trace(scene, varied=paths, **kw))
    row["trace_first_s"] = time.perf_counter() - t0
    shade = lambda x, rec: jaxrt.shade(scene, rec, unflat(x))
    try:  # the record as an argument (a pytree): no constants baked into the program
        jax.jit(shade).lower(x0, record)
        fns["shade value"], fns["shade Jacobian"] = jax.jit(shade), jax.jit(jax.jacfwd(shade))
        args["shade value"] = args["shade Jacobian"] = (x0, record)
    except Exception as e:  # not a pytree: close over it
        row["shade_note"] = f"record closed over ({type(e).__name__})"
        fns["shade value"] = jax.jit(lambda x: shade(x, record))
        fns["shade Jacobian"] = jax.jit(jax.jacfwd(lambda x: shade(x, record)))
        args["shade value"] = args["shade Jacobian"] = (x0,)
    fns["trace"] = lambda: jaxrt.trace(scene, varied=paths, **kw)
    args["trace"] = ()


def worker(result_path, scene_paths, rounds, accel, x32):
    """Runs with PYTHONPATH = the checkout under test: per scene, value and Jacobian through
    render and (where the checkout has it) shade, interleaved rounds, medians in ms."""
    import jaxrt  # before any JAX code (jaxrt._compat sets XLA flags)
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", not x32)
    kw = {"accel": accel} if accel else {}
    unknowns = {"mesh20k": list(MESH_TRUTH), "default": DEFAULT_PATHS}
    rows = []
    for name, path in scene_paths.items():
        scene = jaxrt.load_scene(path)
        paths = unknowns[name]
        base = jaxrt.parameters(scene)
        sizes = [int(np.size(base[p])) for p in paths]
        x0 = jnp.concatenate([jnp.ravel(jnp.asarray(base[p], float)) for p in paths])

        def unflat(x):
            out, i = {}, 0
            for p, n in zip(paths, sizes):
                out[p] = x[i] if np.ndim(base[p]) == 0 else x[i:i + n]
                i += n
            return out

        render = lambda x: jaxrt.render(scene, unflat(x), **kw)
        fns = {"render value": jax.jit(render), "render Jacobian": jax.jit(jax.jacfwd(render))}
        row = dict(scene=name, unknowns=int(x0.size), trace_ms=None, trace_first_s=None, shade_diff=None,
                   shade_note="")
        args = {k: (x0,) for k in fns}
        if hasattr(jaxrt, "trace") and hasattr(jaxrt, "shade"):
            try:
                shade_fns(jaxrt, jax, scene, paths, unflat, x0, kw, fns, args, row)
            except Exception as e:  # a checkout where trace/shade fail here: render figures still come
                for k in ("shade value", "shade Jacobian", "trace"):
                    fns.pop(k, None)
                    args.pop(k, None)
                row["shade_note"] = f"{type(e).__name__}: {str(e).splitlines()[0][:160]}"
                print(f"  eval {name}: trace/shade failed: {row['shade_note']}", file=sys.stderr, flush=True)
        else:
            row["shade_note"] = "no jaxrt.trace"
        times = {k: [] for k in fns}
        first = {}
        for k, f in list(fns.items()):  # the first call: compile (not in the medians)
            t0 = time.perf_counter()
            try:
                val = jax.block_until_ready(f(*args[k]))
            except Exception as e:
                if not k.startswith(("shade", "trace")):
                    raise
                row["shade_note"] = f"{k}: {type(e).__name__}: {str(e).splitlines()[0][:160]}"
                print(f"  eval {name}: {row['shade_note']}", file=sys.stderr, flush=True)
                for j in ("shade value", "shade Jacobian", "trace"):
                    fns.pop(j, None)
                continue
            first[k] = time.perf_counter() - t0
            if k in ("render value", "shade value"):
                row["_" + k] = np.asarray(val)
        if "shade value" in fns and "_shade value" in row:
            row["shade_diff"] = float(np.max(np.abs(row["_shade value"] - row["_render value"])))
        row.pop("_shade value", None)
        row.pop("_render value", None)
        for _ in range(rounds):
            for k, f in fns.items():  # interleaved: each round times every function once
                t0 = time.perf_counter()
                jax.block_until_ready(f(*args[k]))
                times[k].append(time.perf_counter() - t0)
        for k in fns:
            row[k] = 1e3 * statistics.median(times[k])
            row[k + " compile"] = first[k]
        row["trace_ms"] = row.pop("trace", None)
        if "trace compile" in row:  # the trace's first call was the one that made the record
            row["trace compile"] = row["trace_first_s"]
        rows.append(row)
        print(f"  eval {name}: " + ", ".join(f"{k} {row[k]:.0f} ms" for k in fns if k != "trace"),
              file=sys.stderr, flush=True)
    with open(result_path, "w") as f:
        json.dump(rows, f)

# ----------------------------------------------------------------------------- tables


def ms(v):
    return "n/a" if v is None else (f"{v:.1f}" if v < 100 else f"{v:.0f}")


def fmt(v, spec):
    return "n/a" if v is None or v == "" or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def fit_table(rows):
    lines = ["| fit | code | run | wall s | fit s | steps | evaluations | XLA compiles | cache hits "
             "| programs exported / loaded | relative error |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r.get("failed"):
            lines.append(f"| {r['case']} | {r['code']} | {r['run']} | n/a ({r.get('note', 'failed')}) "
                         "| | | | | | | |")
            continue
        lines.append(f"| {r['case']} | {r['code']} | {r['run']} | {r['wall']:.1f} | {fmt(r['fit_s'], '.1f')} "
                     f"| {r['steps']} | {r['calls']} | {r['compiles']} | {r['hits']} | {r['stored']} "
                     f"| {fmt(r['err'], '.1e')} |")
    return lines


def eval_table(rows):
    names = {"mesh20k": "mesh20k (20,480 triangles + 36 quads)", "default": "bundled scene"}
    lines = ["| scene, 10 unknowns | code | render value ms | render Jacobian ms | shade value ms "
             "| shade Jacobian ms | speed-up value | speed-up Jacobian | trace ms | max abs shade - render |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        sv, sj = r.get("shade value"), r.get("shade Jacobian")
        up_v = r["render value"] / sv if sv else None
        up_j = r["render Jacobian"] / sj if sj else None
        lines.append(f"| {names.get(r['scene'], r['scene'])} | {r['code']} | {ms(r['render value'])} "
                     f"| {ms(r['render Jacobian'])} | {ms(sv)} | {ms(sj)} | {fmt(up_v, '.1f')} "
                     f"| {fmt(up_j, '.1f')} | {ms(r.get('trace_ms'))} | {fmt(r.get('shade_diff'), '.1e')} |")
    lines.append("")
    lines += [f"{r['scene']} [{r['code']}]: {r['shade_note']}" for r in rows if r.get("shade_note")]
    lines.append("")
    lines.append("First calls (compile), s: " + "; ".join(
        f"{r['scene']} [{r['code']}] " + ", ".join(f"{k[:-8]} {r[k]:.1f}" for k in r if k.endswith(" compile"))
        for r in rows))
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--code", default=REPO, help="checkout to run (PYTHONPATH); default: this script's")
    ap.add_argument("--compare", metavar="BEFORE_DIR", help="also run this checkout, interleaved, as 'before'")
    ap.add_argument("--cases", default="glass38,mesh20k")
    ap.add_argument("--parts", default="fits,eval")
    ap.add_argument("--rounds", type=int, default=5, help="timed rounds per evaluation (medians)")
    ap.add_argument("--fit-rounds", type=int, default=1, help="cold+warm pairs per fit (fresh cache each)")
    ap.add_argument("--accel", choices=("auto", "bvh", "embree", "brute"), help="route (default: none given)")
    ap.add_argument("--quick", action="store_true", help="80x60, spp 1 (a check of the script, not figures)")
    ap.add_argument("--x32", action="store_true", help="evaluations in float32 (default float64)")
    ap.add_argument("--out", help="also write the tables here")
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder (scenes, targets, results)")
    ap.add_argument("--_worker", help=argparse.SUPPRESS)
    ap.add_argument("--_scenes", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._worker:
        return worker(args._worker, json.loads(args._scenes), args.rounds, args.accel, args.x32)

    codes = [("before", args.compare), ("after", args.code)] if args.compare else \
        [(os.path.basename(os.path.abspath(args.code)) or "code", args.code)]
    cases = [c for c in args.cases.split(",") if c]
    parts = set(args.parts.split(","))
    work = tempfile.mkdtemp(prefix="bench-trace-shade-")
    try:
        scenes = write_scenes(work, args.quick)
        size = "80x60, spp 1 (--quick)" if args.quick else "160x120, spp 4"
        text = [f"Issue 39 benchmark, {size}; {platform.node()}, {os.cpu_count()} cores, "
                f"{time.strftime('%Y-%m-%d %H:%M')}; " + ", ".join(f"{label}: {os.path.abspath(code)}"
                                                                   for label, code in codes)
                + (f"; --accel {args.accel}" if args.accel else "; accel: auto"), ""]
        if "fits" in parts:
            rows = fits(codes, cases, scenes, work, args.accel, args.fit_rounds)
            text += fit_table(rows) + [""]
        if "eval" in parts:
            rows = evals(codes, scenes, work, args.rounds, args.accel, args.x32)
            text += [f"Per evaluation, medians of {args.rounds} interleaved rounds, "
                     f"{'float32' if args.x32 else 'float64'}:", ""] + eval_table(rows) + [""]
        text.append("Times on a shared 2-core machine: expect 10-30% noise between runs; compare within one table.")
        out = "\n".join(text)
        print(out)
        if args.out:
            with open(args.out, "w") as f:
                f.write(out + "\n")
    finally:
        if args.keep:
            print(f"(kept {work})", file=sys.stderr)
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
