"""``jaxrt render SCENE.json -o OUT.exr`` (and ``jaxrt bench``, later)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from importlib import resources


def default_scene_path() -> str:
    """Path of the scene bundled with the package."""
    return str(resources.files("jaxrt") / "scenes" / "default.json")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxrt", description="Differentiable Whitted ray tracer in JAX.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render a scene file to an image (.exr or .png)")
    r.add_argument("scene", help="scene file (JSON, format 1); 'default' for the bundled scene")
    r.add_argument("-o", "--output", required=True, help="output image, .exr (linear float32) or .png (sRGB)")
    r.add_argument("--spp", type=int, help="samples per pixel (overrides the scene)")
    r.add_argument("--max-depth", type=int, help="reflection/refraction bounces (overrides the scene)")
    r.add_argument("--sampler", choices=("center", "grid", "stratified", "random"))
    r.add_argument("--seed", type=int)
    r.add_argument("--fresnel", choices=("none", "exact", "schlick"), help="swap the Fresnel model of materials that have one (none: off)")
    r.add_argument("--branching", choices=("wavefront", "tree", "sample"), help="recursion mode (default wavefront)")
    r.add_argument("--capacity", type=float, help="wavefront rays per level, as a multiple of the camera rays")
    r.add_argument("--accel", choices=("auto", "bvh", "embree", "brute"),
                   help="triangle search route (default auto: Embree on CPU, the JAX BVH elsewhere)")
    r.add_argument("--tile", type=int, metavar="ROWS", help="render in tiles of this many rows (bounded memory)")
    r.add_argument("--x64", action="store_true", help="render in float64")
    b = sub.add_parser("bench", help="measure every speed/accuracy knob against a float64 reference")
    b.add_argument("scene", nargs="?", default="default", help="scene file, or 'default' for the bundled scene")
    b.add_argument("--out", default="bench_out", help="folder for bench.md, bench.csv and pareto.png")
    b.add_argument("--sweep", default="spp,depth,precision,fresnel,branching,specialization,accel",
                   help="comma-separated knobs: spp, depth, precision, fresnel, branching, specialization, accel "
                        "(the default), and fit (parameter error of fits with cheaper settings) and mitsuba "
                        "(Mitsuba 3 llvm_ad_rgb on the same scene), or all")
    b.add_argument("--size", help="override the camera size, WIDTHxHEIGHT (e.g. 160x120)")
    b.add_argument("--spps", default="1,4,16,64", help="samples per pixel to sweep")
    b.add_argument("--depths", default="0-8", help="max_depth range to sweep, LO-HI")
    b.add_argument("--ref-spp", type=int, default=256, help="reference samples per pixel (float64)")
    b.add_argument("--ref-depth", type=int, default=10, help="reference max_depth")
    b.add_argument("--repeats", type=int, default=3, help="timed calls per setting (median)")
    return p


def _fail(message: str) -> int:
    print(f"jaxrt: error: {message}", file=sys.stderr)
    return 2


def render_command(args) -> int:
    if args.x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    import jax
    import numpy as np

    import jaxrt

    path = default_scene_path() if args.scene == "default" else args.scene
    try:
        scene = jaxrt.load_scene(path)
    except jaxrt.SceneError as e:
        return _fail(str(e))
    out_dir = os.path.dirname(os.path.abspath(args.output))
    if not os.path.isdir(out_dir):
        return _fail(f"{args.output}: output folder {out_dir} does not exist")
    if os.path.splitext(args.output)[1].lower() not in (".exr", ".png"):
        return _fail(f"{args.output}: output must end in .exr or .png")
    kw = dict(spp=args.spp, max_depth=args.max_depth, sampler=args.sampler, seed=args.seed, fresnel=args.fresnel,
              branching=args.branching, capacity=args.capacity, accel=args.accel, tile=args.tile)
    try:
        t0 = time.perf_counter()
        image, info = jaxrt.render(scene, return_info=True, **kw)
        image.block_until_ready()
        t1 = time.perf_counter()
        image, info = jaxrt.render(scene, return_info=True, **kw)
        image.block_until_ready()
        t2 = time.perf_counter()
    except ValueError as e:
        return _fail(f"{path}: {e}")
    cam = scene.camera
    first, steady = t1 - t0, t2 - t1
    print(f"{path}: {cam.width}x{cam.height}, {jax.numpy.dtype(jax.numpy.result_type(float)).name}")
    print(f"compile time {max(first - steady, 0.0):.2f} s, render time {steady * 1e3:.1f} ms")
    dropped = float(info["dropped_weight"])
    if dropped > 0:
        print(f"warning: the wavefront capacity dropped {dropped:.3g} of path weight per sample; "
              "raise --capacity or use --branching tree for the exact image", file=sys.stderr)
    img = np.asarray(image)
    if not np.all(np.isfinite(img)):
        return _fail("the render has non-finite pixels (please report this as a bug)")
    jaxrt.save_image(args.output, img)
    print(f"wrote {args.output}")
    return 0


def _load_doc_scene(path: str, size: str | None):
    """Load a scene, optionally with another camera size (the document is edited, not the file)."""
    import json

    import jaxrt

    if not size:
        return jaxrt.load_scene(path)
    try:
        w, h = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise jaxrt.SceneError(path, "--size", f"expected WIDTHxHEIGHT, got {size!r}") from None
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, json.JSONDecodeError):
        return jaxrt.load_scene(path)  # raises the loader's own error
    if isinstance(doc, dict) and isinstance(doc.get("camera"), dict):
        doc["camera"] = dict(doc["camera"], width=w, height=h)
    return jaxrt.scene_from_dict(doc, base_dir=os.path.dirname(os.path.abspath(path)), file=path)


def bench_command(args) -> int:
    import jaxrt
    from jaxrt import _bench

    path = default_scene_path() if args.scene == "default" else args.scene
    try:
        scene = _load_doc_scene(path, args.size)
        lo, hi = (int(x) for x in args.depths.split("-"))
        spps = tuple(int(x) for x in args.spps.split(","))
    except jaxrt.SceneError as e:
        return _fail(str(e))
    except ValueError:
        return _fail(f"--depths must be LO-HI and --spps a comma-separated list, got {args.depths!r}, {args.spps!r}")
    sweeps = tuple(x.strip() for x in args.sweep.split(",") if x.strip())
    if sweeps == ("all",):
        sweeps = _bench.SWEEPS
    unknown = [x for x in sweeps if x not in _bench.SWEEPS]
    if unknown:
        return _fail(f"--sweep: unknown knob(s) {', '.join(unknown)} (known: {', '.join(_bench.SWEEPS)})")
    cam = scene.camera
    print(f"{path}: {cam.width}x{cam.height}; reference: float64, spp {args.ref_spp}, depth {args.ref_depth}")
    t0 = time.perf_counter()
    ref = _bench.reference(scene, spp=args.ref_spp, max_depth=args.ref_depth)
    print(f"reference rendered in {time.perf_counter() - t0:.1f} s")
    doc = None
    if "mitsuba" in sweeps:  # the bridge converts the document (with the --size camera)
        import json

        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
        if args.size:
            w, h = (int(v) for v in args.size.lower().split("x"))
            doc["camera"] = dict(doc["camera"], width=w, height=h)
    rows = _bench.sweep(scene, sweeps=sweeps, ref=ref, repeats=args.repeats, spps=spps, depths=range(lo, hi + 1),
                        doc=doc, base_dir=os.path.dirname(os.path.abspath(path)))
    paths = _bench.write(rows, args.out, title=f"jaxrt bench: {os.path.basename(path)} at {cam.width}x{cam.height}")
    print(f"wrote {paths['md']}, {paths['csv']}, {paths['png']}")
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from ._cache import enable_cache

    if args.command != "bench":  # the bench measures compile times: a cache hit would read as a compile
        enable_cache()  # compiled programs persist between runs (JAXRT_NO_CACHE=1: off)
    if args.command == "render":
        return render_command(args)
    if args.command == "bench":
        return bench_command(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
