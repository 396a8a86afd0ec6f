"""One eta fitted from the five starts 1.1, 1.3, 1.6, 2.0, 2.5 in one process (issue 23).

    python benchmarks/eta_starts.py [checker|water] [WIDTH HEIGHT [SAMPLER [MAX_DEPTH]]]

``checker``: a glass sphere (eta 1.5) over a black-and-white checker; ``water``: a water
surface (eta 1.33) seen from below near its critical angle (the scenes of
``tests/test_edge_gradients.py``). Targets are rendered in-process at the same settings (spp 4).
Prints, per start: the solver, its result, the fitted eta, its relative error, the recorded
steps, the renders and the wall time (the first includes compiling).
"""

import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import fitting  # noqa: E402
import jaxrt  # noqa: E402
from test_edge_gradients import ETA_TRUE, WATER_ETA, checker_doc, water_doc  # noqa: E402


def main(argv):
    which = argv[0] if argv else "checker"
    size = dict(width=int(argv[1]), height=int(argv[2])) if len(argv) > 2 else {}
    doc, path, truth = (checker_doc(**size), "glass.eta", ETA_TRUE) if which == "checker" else (
        water_doc(**size), "water.eta", WATER_ETA)
    if len(argv) > 3:
        doc["render"]["sampler"] = argv[3]
    if len(argv) > 4:
        doc["render"]["max_depth"] = int(argv[4])
    doc["render"]["spp"] = 4
    scene = jaxrt.scene_from_dict(doc)
    target = np.asarray(jaxrt.render(scene))
    for start in (1.1, 1.3, 1.6, 2.0, 2.5):
        t = time.perf_counter()
        res = fitting.fit(scene, target, [path], init={path: start})
        got = res.recovered[path]
        print(f"start {start}: {res.solver} {res.result.split(':')[0]}, eta {got:.10f}, error {abs(got / truth - 1):.1e}, "
              f"{res.steps} steps, {res.timing['calls']} renders, {time.perf_counter() - t:.1f} s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
