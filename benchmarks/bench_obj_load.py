"""Load time of a 1M-triangle OBJ: jaxrt's reader (``jaxrt._obj.read_obj``, and the whole ``obj``
shape through the scene loader) against trimesh's own ``trimesh.load(path)`` of the same file.

With ``--scene``, also the whole scene load (``jaxrt.scene_from_dict``: parse, patches, BVH,
Embree key) of the file as an ``obj`` shape and as a ``mesh`` shape (trimesh's reader).

Writes the OBJ files (a 501 x 1001 vertex grid, 1,000,000 triangles; one with faces ``v``, one
with ``v/vt``, one of quads ``v/vt/vn`` fanned to the same triangles) to a temporary folder,
then times each reader in interleaved rounds (each round runs every reader once, in turn, so
that the machine's drift hits all alike) and prints the median and the range per reader and
file, and the ratio of medians to trimesh.

    python benchmarks/bench_obj_load.py [--rounds 5] [--scene]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time

import numpy as np

NU, NV = 1001, 501  # vertices per row and column: 2 * 1000 * 500 = 1e6 triangles


def _grid():
    u, w = np.meshgrid(np.linspace(0, 1, NU), np.linspace(0, 1, NV))
    v = np.stack([u.ravel(), 0.1 * np.sin(7 * u.ravel()) * np.cos(5 * w.ravel()), w.ravel()], 1)
    uv = np.stack([u.ravel(), w.ravel()], 1)
    i = np.arange(NV - 1)[:, None] * NU + np.arange(NU - 1)[None, :]
    quads = np.stack([i, i + NU, i + NU + 1, i + 1], -1).reshape(-1, 4) + 1  # 1-based, counter-clockwise
    return v, uv, quads


def write_objs(folder: str) -> dict[str, str]:
    v, uv, quads = _grid()
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    head = "".join(f"v {a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in v)
    vts = "".join(f"vt {a:.9g} {b:.9g}\n" for a, b in uv)
    paths = {}
    for name, body in (
        ("f v", "".join(f"f {a} {b} {c}\n" for a, b, c in tris)),
        ("f v/vt", "".join(f"f {a}/{a} {b}/{b} {c}/{c}\n" for a, b, c in tris)),
        ("f v/vt/vn quads", "vn 0 1 0\n" + "".join(f"f {a}/{a}/1 {b}/{b}/1 {c}/{c}/1 {d}/{d}/1\n"
                                                   for a, b, c, d in quads)),
    ):
        path = os.path.join(folder, name.replace(" ", "_").replace("/", "-") + ".obj")
        with open(path, "w") as f:
            f.write(head + (vts if "vt" in name else "") + body)
        paths[name] = path
    return paths


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--scene", action="store_true", help="also time the whole scene load of the file as an obj shape "
                                                         "and as a mesh shape (BVH and Embree key included)")
    args = ap.parse_args()
    import trimesh

    import jaxrt
    from jaxrt._obj import read_obj

    with tempfile.TemporaryDirectory() as folder:
        paths = write_objs(folder)
        readers = {"trimesh.load": lambda p: trimesh.load(p), "jaxrt read_obj": read_obj}
        if args.scene:
            def scene(shape):
                def load(p):
                    doc = {"camera": {"eye": [0.5, 2, 2], "look_at": [0.5, 0, 0.5], "up": [0, 1, 0], "fov": 40,
                                      "width": 16, "height": 12},
                           "materials": {"m": {"rho": 0.5}}, "shapes": [dict(shape, file=p)], "lights": []}
                    return jaxrt.scene_from_dict(doc)
                return load
            readers["jaxrt scene, obj shape"] = scene({"type": "obj"})
            readers["jaxrt scene, mesh shape (trimesh)"] = scene({"type": "mesh", "material": "m"})
        times = {(f, r): [] for f in paths for r in readers}
        for name, path in paths.items():  # a warm-up of each (imports, the page cache)
            for fn in readers.values():
                fn(path)
        for _ in range(args.rounds):
            for name, path in paths.items():
                for r, fn in readers.items():
                    t0 = time.perf_counter()
                    out = fn(path)
                    times[name, r].append(time.perf_counter() - t0)
                    del out
        size = {name: os.path.getsize(p) / 1e6 for name, p in paths.items()}
        print(f"1,000,000 triangles, {NU * NV} vertices; {args.rounds} interleaved rounds, median [min-max] s")
        print()
        print("| file | MB | reader | time (s) | / trimesh.load |")
        print("|---|---|---|---|---|")
        for name in paths:
            base = statistics.median(times[name, "trimesh.load"])
            for r in readers:
                t = times[name, r]
                med = statistics.median(t)
                print(f"| {name} | {size[name]:.0f} | {r} | {med:.2f} [{min(t):.2f}-{max(t):.2f}] | {med / base:.2f} |")
        print(json.dumps({f"{k[0]} | {k[1]}": v for k, v in times.items()}))


if __name__ == "__main__":
    main()
