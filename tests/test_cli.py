"""``jaxrt render``: in-process through ``jaxrt.cli.main`` (fast), and once through a subprocess."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
import trimesh

import jaxrt
from jaxrt.cli import main

SCENE = {
    "camera": {"eye": [0, 1, 4], "look_at": [0, 0.5, 0], "up": [0, 1, 0], "fov": 40, "width": 10, "height": 8},
    "render": {"spp": 1, "max_depth": 1},
    "background": [0.05, 0.07, 0.1],
    "ambient": 0.05,
    "materials": {"floor": {"rho": 0.7, "rho_r": 0.2}, "plastic": {"rho": [0.6, 0.1, 0.1], "rho_s": 0.5, "p": 40}},
    "shapes": [
        {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
        {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "plastic"},
        {"type": "mesh", "file": "meshes/tet.ply", "material": "plastic",
         "transform": {"scale": 0.5, "translate": [0.4, 0, 0]}},
    ],
    "lights": [{"type": "point", "position": [2, 4, 3], "power": 300}],
}


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    """One scene file for the module: the same path keeps jit's cache warm (the file name is part of the
    scene's static structure)."""
    tmp_path = tmp_path_factory.mktemp("cli")
    (tmp_path / "meshes").mkdir()
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    trimesh.Trimesh(v, f, process=False).export(tmp_path / "meshes" / "tet.ply")
    p = tmp_path / "scene.json"
    p.write_text(json.dumps(SCENE))
    return p


def _bad(tmp_path, change, name="bad.json"):
    d = json.loads(json.dumps(SCENE))
    change(d)
    p = tmp_path / name
    p.write_text(json.dumps(d))
    return p


def test_render_writes_an_exr_equal_to_render(scene_file, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out" / "img.exr"
    out.parent.mkdir()
    monkeypatch.chdir(out.parent)  # the mesh path is relative to the scene file, not the working folder
    assert main(["render", str(scene_file), "-o", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "wrote" in stdout and "10x8" in stdout
    got = jaxrt.load_image(out)
    want = np.asarray(jaxrt.render(jaxrt.load_scene(scene_file)), np.float32)
    assert got.dtype == np.float32 and got.shape == (8, 10, 3)
    np.testing.assert_array_equal(got, want)
    assert len(np.unique(got[..., 0])) > 10  # a real image, not a constant


def test_overrides_are_passed_through(scene_file, tmp_path, capsys):
    out = tmp_path / "o.exr"
    assert main(["render", str(scene_file), "-o", str(out), "--spp", "4", "--sampler", "grid", "--max-depth", "0",
                 "--x64"]) == 0
    assert jax.config.jax_enable_x64  # --x64 keeps (here: turns on) float64
    assert "float64" in capsys.readouterr().out
    want = jaxrt.render(jaxrt.load_scene(scene_file), spp=4, sampler="grid", max_depth=0)
    np.testing.assert_array_equal(jaxrt.load_image(out), np.asarray(want, np.float32))


def test_png_output(scene_file, tmp_path):
    out = tmp_path / "img.png"
    assert main(["render", str(scene_file), "-o", str(out)]) == 0
    want = np.clip(np.asarray(jaxrt.render(jaxrt.load_scene(scene_file))), 0, 1)
    np.testing.assert_allclose(jaxrt.load_image(out), want, atol=0.01)


@pytest.mark.parametrize("change,field", [
    (lambda d: d["shapes"][1].__setitem__("radius", -1), "shapes[1].radius"),
    (lambda d: d.__setitem__("colour", 1), "colour"),
    (lambda d: d["camera"].pop("fov"), "camera.fov"),
    (lambda d: d["shapes"][2].__setitem__("file", "meshes/none.ply"), "shapes[2].file"),
    (lambda d: d["materials"]["plastic"].__setitem__("p", 0), "materials.plastic.p"),
], ids=["radius", "unknown", "missing", "mesh", "p"])
def test_bad_scene_exits_2_with_one_line(tmp_path, capsys, change, field):
    p = _bad(tmp_path, change)
    out = tmp_path / "x.exr"
    assert main(["render", str(p), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("jaxrt: error: ")
    assert f"{p}: {field}: " in err
    assert "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("text", ["{", "", "[1, 2]"], ids=["truncated", "empty", "not-an-object"])
def test_unreadable_scene_exits_2(tmp_path, capsys, text):
    p = tmp_path / "s.json"
    p.write_text(text)
    assert main(["render", str(p), "-o", str(tmp_path / "x.exr")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(p) in err


def test_missing_scene_file_and_bad_outputs_exit_2(scene_file, tmp_path, capsys):
    assert main(["render", str(tmp_path / "none.json"), "-o", str(tmp_path / "x.exr")]) == 2
    assert "none.json: <file>: cannot read" in capsys.readouterr().err
    assert main(["render", str(scene_file), "-o", str(tmp_path / "nodir" / "x.exr")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["render", str(scene_file), "-o", str(tmp_path / "x.jpg")]) == 2
    assert ".exr or .png" in capsys.readouterr().err
    assert main(["render", str(scene_file), "-o", str(tmp_path / "x.exr"), "--sampler", "center", "--spp", "4"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "exactly 1 sample" in err
    assert not (tmp_path / "x.exr").exists()


def test_bad_arguments_exit_2(scene_file, tmp_path):
    for argv in (["render", str(scene_file)], ["render", str(scene_file), "-o", "x.exr", "--spp", "many"],
                 ["render", str(scene_file), "-o", "x.exr", "--sampler", "sobol"], ["paint"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2


def test_dropped_weight_is_warned_about(tmp_path, capsys):
    """Under water looking up into Snell's window: reflection and refraction both live from one camera
    ray, so a wavefront with room for half a ray per camera ray must drop a branch, and says so."""
    d = {"camera": {"eye": [0, -1, 0], "look_at": [0.3, 0, 0], "up": [0, 0, 1], "fov": 10, "width": 1, "height": 1},
         "render": {"max_depth": 1}, "background": 1.0,
         "materials": {"water": {"rho_r": 1, "rho_t": 1, "eta": 1.33}},
         "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "water"}]}
    p = tmp_path / "w.json"
    p.write_text(json.dumps(d))
    assert main(["render", str(p), "-o", str(tmp_path / "w.exr"), "--capacity", "0.5"]) == 0
    assert "warning" in capsys.readouterr().err
    assert main(["render", str(p), "-o", str(tmp_path / "w.exr"), "--branching", "tree"]) == 0
    assert "warning" not in capsys.readouterr().err


def test_subprocess_float32_render_and_error(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    small = {**SCENE, "shapes": SCENE["shapes"][:2], "render": {"max_depth": 0},
             "camera": {**SCENE["camera"], "width": 6, "height": 4}}
    scene_file = tmp_path / "small.json"
    scene_file.write_text(json.dumps(small))
    out = tmp_path / "sub.exr"
    r = subprocess.run([sys.executable, "-m", "jaxrt.cli", "render", str(scene_file), "-o", str(out)],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "float32" in r.stdout
    with jax.enable_x64(False):
        want = np.asarray(jaxrt.render(jaxrt.load_scene(scene_file)))
    assert want.dtype == np.float32
    np.testing.assert_allclose(jaxrt.load_image(out), want, rtol=1e-6, atol=1e-7)
    bad = _bad(tmp_path, lambda d: d["shapes"][1].__setitem__("radius", 0))
    r = subprocess.run([sys.executable, "-m", "jaxrt.cli", "render", str(bad), "-o", str(out)],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert f"{bad}: shapes[1].radius: must be > 0" in r.stderr
