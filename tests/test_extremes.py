"""Extremes of size and value (issue 26): a render past what one program can index or past the
memory available stops at once with one line, before anything is allocated; levels end when
no ray is left alive. (Extreme parameter values, p and eta up to 1e30 included, are
``tests/test_stability.py``'s grid.)"""

import json

import numpy as np
import pytest

import jaxrt
from jaxrt import _render as R
from jaxrt.cli import main

SCENE = {
    "camera": {"eye": [0, 1, 4], "look_at": [0, 0.5, 0], "up": [0, 1, 0], "fov": 40, "width": 8, "height": 6},
    "render": {"spp": 1, "max_depth": 8},
    "background": [0.2, 0.3, 0.5],
    "materials": {"floor": {"rho": 0.5, "rho_r": 0.5}, "mirror": {"rho_r": [0.9, 0.8, 0.7]}},
    "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
               {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "mirror"},
               {"type": "sphere", "center": [0.6, 0.5, 0], "radius": 0.5, "material": "mirror"}],
    "lights": [{"type": "point", "position": [2, 4, 3], "power": 300}],
}


def scene(**change):
    doc = json.loads(json.dumps(SCENE))
    for k, v in change.items():
        doc[k].update(v)
    return jaxrt.scene_from_dict(doc)


@pytest.mark.parametrize("camera,render", [({"width": 200000, "height": 200000}, {}),
                                           ({}, {"spp": 10**9, "sampler": "random"})],
                         ids=["200000x200000", "spp-1e9"])
def test_more_samples_than_one_render_can_index_stop_before_anything_is_allocated(camera, render, tmp_path, capsys):
    big = scene(camera=camera, render=render)
    with pytest.raises(ValueError, match=r"camera samples, more than the 2147483647 one render can index; use fewer"):
        jaxrt.render(big)
    path = tmp_path / "big.json"
    doc = json.loads(json.dumps(SCENE))
    doc["camera"].update(camera), doc["render"].update(render)
    path.write_text(json.dumps(doc))
    assert main(["render", str(path), "-o", str(tmp_path / "big.exr")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith(f"jaxrt: error: {path}: ") and "camera samples" in err
    assert not (tmp_path / "big.exr").exists()


def test_a_render_past_the_memory_available_says_so_in_one_line(monkeypatch):
    monkeypatch.setattr(R, "available_memory", lambda: 1 << 30)  # 1 GiB
    wide = scene(camera={"width": 20000, "height": 10000})  # the image alone: 4.5 GiB in float64
    with pytest.raises(ValueError, match=r"needs at least 4\.\d+ GiB \(the image 4\.47 GiB\), more than the 1 GiB "
                                         r"of memory available; use a smaller image"):
        jaxrt.render(wide)
    # the image fits, but a differentiated render holds all its samples at once
    mid = scene(camera={"width": 4000, "height": 3000}, render={"spp": 16})
    assert R.check_size(4000, 3000, R.make_plan(mid), np.float32) is None  # forward: in tiles
    with pytest.raises(ValueError, match="more than the 1 GiB of memory available; use fewer samples per pixel or a "
                                         "smaller image"):
        R.check_size(4000, 3000, R.make_plan(mid, ("floor.rho",)), np.float32, traced=True)
    with pytest.raises(ValueError, match="fewer rows per tile"):
        R.check_size(4000, 3000, R.make_plan(mid), np.float32, tile=3000)
    R.check_size(4000, 3000, R.make_plan(mid), np.float32, tile=10)  # a tile's samples fit


def test_a_max_depth_far_beyond_the_longest_path_renders_the_same_image():
    """The mirrors' paths end within a few bounces (each weight falls to 0 or the ray escapes):
    a forward render stops its levels when no ray is left alive, so max_depth 10**6 renders the
    image of max_depth 8 in the time of a few levels, not a million (which would run for hours)."""
    sc = scene()
    np.testing.assert_array_equal(np.asarray(jaxrt.render(sc, max_depth=10**6)), np.asarray(jaxrt.render(sc)))
