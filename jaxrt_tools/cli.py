"""The installed ``jaxrt`` command: ``jaxrt render`` and ``jaxrt scene`` (from :mod:`jaxrt.cli`) and ``jaxrt bench``
(:mod:`jaxrt_tools.bench`, which fits with :mod:`fitting` and compares with Mitsuba 3)."""

from __future__ import annotations

import os
import sys
import time

from jaxrt import cli as _render_cli
from jaxrt.cli import _fail


def _parser():
    p, sub = _render_cli.parser()
    b = sub.add_parser("bench", help="measure every speed/accuracy knob against a float64 reference")
    b.add_argument("scene", nargs="?", default="default", help="scene file, or 'default' for the bundled scene")
    b.add_argument("--out", default="bench_out", help="folder for bench.md, bench.csv and pareto.png")
    b.add_argument("--sweep", default="spp,depth,min_weight,precision,fresnel,branching,specialization,accel,samples",
                   help="comma-separated knobs: spp, depth, min_weight (adaptive depth), precision, fresnel, "
                        "branching, specialization, accel, "
                        "samples (points per face of area lights) (the default), and fit (parameter error of fits "
                        "with cheaper settings) and mitsuba "
                        "(Mitsuba 3 llvm_ad_rgb on the same scene), or all")
    b.add_argument("--size", help="override the camera size, WIDTHxHEIGHT (e.g. 160x120)")
    b.add_argument("--spps", default="1,4,16,64", help="samples per pixel to sweep")
    b.add_argument("--depths", default="0-8", help="max_depth range to sweep, LO-HI")
    b.add_argument("--ref-spp", type=int, default=256, help="reference samples per pixel (float64)")
    b.add_argument("--ref-depth", type=int, default=10, help="reference max_depth")
    b.add_argument("--repeats", type=int, default=3, help="timed calls per setting (median)")
    return p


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
    from jaxrt.cli import default_scene_path

    from . import bench as _bench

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
    rows = _bench.sweep(scene, sweeps=sweeps, ref=ref, ref_depth=args.ref_depth, repeats=args.repeats, spps=spps,
                        depths=range(lo, hi + 1),
                        doc=doc, base_dir=os.path.dirname(os.path.abspath(path)))
    paths = _bench.write(rows, args.out, title=f"jaxrt bench: {os.path.basename(path)} at {cam.width}x{cam.height}")
    print(f"wrote {paths['md']}, {paths['csv']}, {paths['png']}")
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "bench":  # no compile cache: the bench measures compile times
        return bench_command(args)
    return _render_cli.run(args)


if __name__ == "__main__":
    sys.exit(main())
