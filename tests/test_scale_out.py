"""Sharded, tiled and batched rendering equal the single-device render (issue: scale out).

The forced host devices must be configured before jax initialises, so the checks run in a
separate process (tests/scripts/scale_out_check.py)."""

import os
import subprocess
import sys

import numpy as np
import pytest

import jaxrt

pytestmark = pytest.mark.slow  # four simulated devices in a subprocess (3-5 min)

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


def test_forward_renders_of_many_samples_are_tiled_to_the_same_image(default_scene_path, monkeypatch):
    """A forward render of more than ``AUTO_TILE_SAMPLES`` camera samples runs in tiles of
    about that many (``_auto_tile``: equal tiles), to the image of the whole batch; not where
    the wavefront's capacity could bind (mirrors and glass both), nor under a trace."""
    import json

    import jax

    from jaxrt import _render as R

    doc = json.load(open(default_scene_path))
    doc["camera"].update(width=12, height=9)
    glass = jaxrt.scene_from_dict(doc)
    for m in doc["materials"].values():
        m.pop("rho_t", None)
    mirrors = jaxrt.scene_from_dict(doc)
    assert R.make_plan(mirrors).mirror and not R.make_plan(mirrors).refract and R.make_plan(glass).refract
    whole = {k: np.asarray(jaxrt.render(s, spp=4, max_depth=2, tile=9)) for k, s in (("m", mirrors), ("g", glass))}
    monkeypatch.setattr(R, "AUTO_TILE_SAMPLES", 12 * 4 * 2)  # two rows of samples
    tiles = []
    tiled = R._tiled
    monkeypatch.setattr(R, "_tiled", lambda *a: tiles.append(a[4]) or tiled(*a))
    np.testing.assert_allclose(np.asarray(jaxrt.render(mirrors, spp=4, max_depth=2)), whole["m"], atol=1e-12)
    assert tiles == [2]  # 9 rows: 5 tiles of 2 (the last one padded by 1)
    np.testing.assert_allclose(np.asarray(jaxrt.render(glass, spp=4, max_depth=2)), whole["g"], atol=1e-12)
    traced = jax.jit(lambda r: jaxrt.render(mirrors, {"floor.rho_r": r}, spp=4, max_depth=2))(0.2)
    np.testing.assert_allclose(np.asarray(traced), whole["m"], atol=1e-6)
    assert tiles == [2]  # neither the glass scene nor the traced render was tiled
    assert R._auto_tile(R.make_plan(mirrors, spp=4), 12, 9) == 2
    assert R._auto_tile(R.make_plan(mirrors, spp=1), 12, 9) == 5  # 8 rows a tile: two equal tiles of 5
    assert R._auto_tile(R.make_plan(mirrors, spp=4), 12, 2) is None


def test_views_whose_derived_epsilon_differs_render_as_one_batch(default_scene_path):
    """The default ``epsilon`` depends on the eye (the scene's bounding box includes it), so views
    from other eyes differ in it; it is a value of the scene, not its structure: they batch,
    each with its own epsilon, in ``render_batch`` and in a texture fit (regression: the views
    of notebook 06 each compiled their own programs, the fit's step 68 s against 25 s)."""
    import json

    from fitting._texels import _batchable

    doc = json.load(open(default_scene_path))
    doc["camera"].update(width=8, height=6)
    views = []
    for eye in ([0, 1, 4], [3, 2, 6]):
        doc["camera"]["eye"] = eye
        views.append(jaxrt.scene_from_dict(doc))
    assert views[0].settings.epsilon != views[1].settings.epsilon
    assert _batchable(views, {"spp": 1, "max_depth": 2})
    got = np.asarray(jaxrt.render_batch(views, spp=1, max_depth=2))
    want = np.stack([np.asarray(jaxrt.render(v, spp=1, max_depth=2)) for v in views])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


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
