"""Sharded, tiled and batched rendering equal the single-device render (issue: scale out).

The forced host devices must be configured before jax initialises, so the checks run in a
separate process (tests/scripts/scale_out_check.py)."""

import os
import subprocess
import sys

import numpy as np
import pytest

import jaxrt

HERE = os.path.dirname(os.path.abspath(__file__))


def test_sharded_tiled_and_batched_equal_single_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    proc = subprocess.run([sys.executable, os.path.join(HERE, "scripts", "scale_out_check.py")], env=env,
                          capture_output=True, text=True, timeout=900)
    print(proc.stdout)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.count("ok ") == 12 and "FAIL" not in proc.stdout


def test_tiles_in_process(default_scene_path):
    import json

    doc = json.load(open(default_scene_path))
    doc["camera"].update(width=12, height=9)
    scene = jaxrt.scene_from_dict(doc)
    ref = np.asarray(jaxrt.render(scene, spp=4, max_depth=2))
    for tile in (2, 4):
        np.testing.assert_allclose(np.asarray(jaxrt.render(scene, spp=4, max_depth=2, tile=tile)), ref, atol=1e-12)


def test_render_batch_rejects_mismatched_structure(default_scene_path):
    import json

    doc = json.load(open(default_scene_path))
    doc["camera"].update(width=8, height=6)
    a = jaxrt.scene_from_dict(doc)
    doc["shapes"] = doc["shapes"][:2]
    b = jaxrt.scene_from_dict(doc)
    with pytest.raises(ValueError, match="differs in structure"):
        jaxrt.render_batch([a, b])
    with pytest.raises(ValueError, match="batched params"):
        jaxrt.render_batch(a, {"glass.eta": 1.5})
