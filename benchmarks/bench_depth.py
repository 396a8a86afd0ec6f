"""Deep renders of the bundled scene: time per call and the image's change with ``max_depth``.

    python benchmarks/bench_depth.py [--depths 4,20,60,1000000] [--size 320x240] [--x64]
        [--min-weight W] [--without-cut]

For each depth: the first call (compile included) and the second call of ``jaxrt.render``
(forward, float32 unless ``--x64``), then the largest pixel difference of each image against
the one before it in the list. A forward render stops its levels when no ray is left alive, so
the time past the scene's longest path is the cost of the paths still alive (in the bundled
scene, internal reflections in the glass ball near its critical angle, which lose about 18% a
bounce); a ray trapped by total internal reflection in the ball ends (``Plan.traps``), and so
does a child whose every later contribution rounds away (``Plan.rounds_away``; ``--without-cut``
turns that rule off, to measure it: each ray is then traced until its weight underflows, and
the levels at the wavefront's capacity drop rays). The table's last column compares each image
with the deepest one.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import dataclasses  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

import jaxrt  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--depths", default="4,20,60,1000000")
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--x64", action="store_true")
    ap.add_argument("--min-weight", type=float, default=None)
    ap.add_argument("--without-cut", action="store_true", help="no Plan.rounds_away")
    args = ap.parse_args(argv)
    if args.without_cut:
        from jaxrt import _render

        make = _render.make_plan
        _render.make_plan = lambda *a, **k: dataclasses.replace(make(*a, **k), rounds_away=False)
    jax.config.update("jax_enable_x64", args.x64)
    scene = jaxrt.load_scene(os.path.join(os.path.dirname(jaxrt.__file__), "scenes", "default.json"))
    w, h = (int(v) for v in args.size.lower().split("x"))
    scene = dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, width=w, height=h))
    print(f"bundled scene {w}x{h}, spp {scene.settings.spp}, {'float64' if args.x64 else 'float32'}, "
          f"min_weight {args.min_weight or 0}{', without the rounding cut' if args.without_cut else ''}; "
          f"load {os.getloadavg()[0]:.1f}")
    rows, images = [], []
    for d in (int(x) for x in args.depths.split(",")):
        t0 = time.perf_counter()
        jax.block_until_ready(jaxrt.render(scene, max_depth=d, min_weight=args.min_weight))
        t1 = time.perf_counter()
        im = np.asarray(jaxrt.render(scene, max_depth=d, min_weight=args.min_weight))
        t2 = time.perf_counter()
        rows.append((d, t1 - t0, t2 - t1))
        images.append(im)
        print(f"  max_depth {d}: {t2 - t1:.2f} s", file=sys.stderr, flush=True)
    print("| max_depth | first call (s) | second call (s) | max difference from the depth before | "
          "from the deepest |")
    print("|---|---|---|---|---|")
    for k, (d, first, second) in enumerate(rows):
        prev = "" if k == 0 else f"{np.abs(images[k] - images[k - 1]).max():.2e}"
        last = f"{np.abs(images[k] - images[-1]).max():.2e}"
        print(f"| {d} | {first:.2f} | {second:.2f} | {prev} | {last} |")


if __name__ == "__main__":
    main()
