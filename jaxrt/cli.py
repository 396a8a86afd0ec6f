"""``jaxrt render SCENE.json -o OUT.exr`` (or a bare ``ROOM.obj``), ``jaxrt scene ROOM.obj -o ROOM.json``."""

from __future__ import annotations

import argparse
import os
import sys
import time
from importlib import resources


def default_scene_path() -> str:
    """Path of the scene bundled with the package."""
    return str(resources.files("jaxrt") / "scenes" / "default.json")


def parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    """The ``jaxrt`` command's parser with its ``render`` subcommand, and the subparsers (tools
    add theirs: ``jaxrt_tools.cli`` adds ``bench``)."""
    p = argparse.ArgumentParser(prog="jaxrt", description="Differentiable Whitted ray tracer in JAX.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render a scene file to an image (.exr or .png)")
    r.add_argument("scene", help="scene file (JSON, format 1), or a bare OBJ file (a camera, a light and its "
                                 "materials made around it, as 'jaxrt scene' writes); 'default' for the bundled scene")
    r.add_argument("-o", "--output", required=True, help="output image, .exr (linear float32) or .png (sRGB)")
    r.add_argument("--spp", type=int, help="samples per pixel (overrides the scene)")
    r.add_argument("--max-depth", type=int, help="reflection/refraction bounces (overrides the scene)")
    r.add_argument("--sampler", choices=("center", "grid", "stratified", "random"))
    r.add_argument("--seed", type=int)
    r.add_argument("--fresnel", choices=("none", "exact", "schlick"), help="swap the Fresnel model of materials that have one (none: off)")
    r.add_argument("--branching", choices=("wavefront", "tree", "sample"), help="recursion mode (default wavefront)")
    r.add_argument("--capacity", type=float, help="wavefront rays per level, as a multiple of the camera rays")
    r.add_argument("--min-weight", type=float, help="end a path where its weight falls below this (adaptive "
                   "depth; overrides the scene's render.min_weight, default 0: off)")
    r.add_argument("--accel", choices=("auto", "bvh", "embree", "brute"),
                   help="triangle search route (default auto: Embree on CPU, the JAX BVH elsewhere)")
    r.add_argument("--tile", type=int, metavar="ROWS", help="render in tiles of this many rows (bounded memory)")
    r.add_argument("--x64", action="store_true", help="render in float64")
    sc = sub.add_parser("scene", help="write an editable scene file (JSON) around a bare OBJ file")
    sc.add_argument("obj", help="OBJ file (its mtllib files beside it)")
    sc.add_argument("-o", "--output", required=True, help="the scene file to write (.json)")
    sc.add_argument("--size", default="320x240", help="image size, WIDTHxHEIGHT (default 320x240)")
    return p, sub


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
        scene = load(path)
    except jaxrt.SceneError as e:
        return _fail(str(e))
    out_dir = os.path.dirname(os.path.abspath(args.output))
    if not os.path.isdir(out_dir):
        return _fail(f"{args.output}: output folder {out_dir} does not exist")
    if os.path.splitext(args.output)[1].lower() not in (".exr", ".png"):
        return _fail(f"{args.output}: output must end in .exr or .png")
    kw = dict(spp=args.spp, max_depth=args.max_depth, sampler=args.sampler, seed=args.seed, fresnel=args.fresnel,
              branching=args.branching, capacity=args.capacity, accel=args.accel, tile=args.tile,
              min_weight=args.min_weight)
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


def load(path: str):
    """A scene file, or a bare OBJ file with the scene :func:`jaxrt._obj.scene_around` makes."""
    import jaxrt

    if os.path.splitext(path)[1].lower() != ".obj":
        return jaxrt.load_scene(path)
    from ._obj import scene_around

    return jaxrt.scene_from_dict(scene_around(path, materials=False), base_dir=os.path.dirname(os.path.abspath(path)),
                                 file=path)


def scene_command(args) -> int:
    import json
    import re

    import jaxrt
    from ._obj import scene_around
    from .io import atomic_write

    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
        if w < 1 or h < 1:
            raise ValueError
    except ValueError:
        return _fail(f"--size: expected WIDTHxHEIGHT, got {args.size!r}")
    if os.path.splitext(args.output)[1].lower() != ".json":
        return _fail(f"{args.output}: the scene file must end in .json")
    out_dir = os.path.dirname(os.path.abspath(args.output))
    if not os.path.isdir(out_dir):
        return _fail(f"{args.output}: output folder {out_dir} does not exist")
    try:
        doc = scene_around(args.obj, width=w, height=h, scene_dir=out_dir)
        jaxrt.scene_from_dict(doc, base_dir=out_dir, file=args.output)  # it loads, or nothing is written
    except jaxrt.SceneError as e:
        return _fail(str(e))
    # one line per short list of numbers (points, colours)
    text = re.sub(r"\[\s+([^\[\]{}\"]*?)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]",
                  json.dumps(doc, indent=2)) + "\n"

    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)

    atomic_write(args.output, write)
    print(f"wrote {args.output}: {len(doc.get('materials', {})) - 1} materials, {w}x{h}")
    return 0


def main(argv=None) -> int:
    """``jaxrt render``: this package's own command (the installed ``jaxrt`` command is
    ``jaxrt_tools.cli``, which adds ``bench``)."""
    args = parser()[0].parse_args(argv)
    return run(args)


def run(args) -> int:
    from ._cache import enable_cache

    enable_cache()  # compiled programs persist between runs (JAXRT_NO_CACHE=1: off)
    if args.command == "render":
        return render_command(args)
    if args.command == "scene":
        return scene_command(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
