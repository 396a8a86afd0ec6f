"""``fitting fit`` and ``fitting demo`` end to end, in-process through ``fitting.cli.main``.

Bad input must give exit status 2 and exactly one ``fitting: error:`` line, never a traceback.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

import jaxrt
from fitting._residuals import render
from fitting.cli import main

TRUE = {"plastic.rho": [0.5, 0.4, 0.3], "plastic.rho_s": [0.5, 0.5, 0.5], "plastic.p": 40.0}
PARAMS = "plastic.rho,plastic.rho_s,plastic.p"
INIT = "plastic.rho=[0.3,0.25,0.2],plastic.rho_s=0.3,plastic.p=25"
KEYS = ("recovered", "stderr", "initial", "iterations", "wall_time_s", "loss_history", "solver", "result", "warnings")


def quad_doc(light_direction):
    return {
        "camera": {"eye": [0, 0, 3], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 40, "width": 24, "height": 18},
        "render": {"spp": 1, "max_depth": 0},
        "ambient": 0.1,
        "background": 0.02,
        "materials": {"plastic": {"rho": [0.5, 0.4, 0.3], "rho_s": 0.5, "p": 40}},
        "shapes": [{"type": "quad", "corner": [-2, -1.5, 0], "edge1": [4, 0, 0], "edge2": [0, 3, 0],
                    "material": "plastic"}],
        "lights": [{"type": "directional", "direction": light_direction, "irradiance": 1.0}],
    }


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Two views (a frontal and a grazing light) of one plastic quad: scene files and EXR targets."""
    d = tmp_path_factory.mktemp("views")
    out = {}
    for name, light in (("lit", [0.3, 0, 1]), ("dark", [1, 0, 0.35])):
        doc = quad_doc(light)
        scene_path = d / f"{name}.json"
        scene_path.write_text(json.dumps(doc))
        target = render(jaxrt.scene_from_dict(doc), TRUE)
        jaxrt.save_image(d / f"{name}.exr", target)
        out[name] = (str(scene_path), str(d / f"{name}.exr"), target)
    return out


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    return code, captured.out, captured.err


def test_fit_end_to_end(files, tmp_path, capsys):
    scene, target, _ = files["lit"]
    out = tmp_path / "result.json"
    code, stdout, stderr = run(capsys, "fit", scene, "--target", target, "--params", PARAMS, "--init", INIT,
                               "-o", out)
    assert code == 0, stderr
    data = json.loads(out.read_text())
    for key in KEYS:
        assert key in data
    steps = [line for line in stdout.splitlines() if line.startswith("step ")]
    assert len(steps) == data["iterations"] > 0
    assert data["solver"] == "lm" and data["result"] == "successful"
    assert len(data["loss_history"]) == data["iterations"] + 1
    assert data["initial"]["plastic.p"] == 25 and data["initial"]["plastic.rho"] == [0.3, 0.25, 0.2]
    for path, true in TRUE.items():
        np.testing.assert_allclose(data["recovered"][path], true, rtol=1e-5)  # float32 EXR target
        assert np.all(np.asarray(data["stderr"][path]) > 0)
    for f in ("result.residual.exr", "result.residual.png", "result.convergence.png"):
        assert (tmp_path / f).stat().st_size > 0, f
    assert jaxrt.load_image(tmp_path / "result.residual.exr").shape == (18, 24, 3)
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp-")]  # atomic writes leave no temp files
    assert "| plastic.p |" in stdout


def test_two_views_one_scene_per_target(files, tmp_path, capsys):
    (lit, t_lit, _), (dark, t_dark, _) = files["lit"], files["dark"]
    out = tmp_path / "joint.json"
    code, _, stderr = run(capsys, "fit", dark, lit, "--target", t_dark, "--target", t_lit, "--params", PARAMS,
                          "--init", INIT, "--quiet", "-o", out)
    assert code == 0, stderr
    data = json.loads(out.read_text())
    np.testing.assert_allclose(data["recovered"]["plastic.p"], 40.0, rtol=1e-5)
    assert data["scenes"] == [dark, lit]
    assert (tmp_path / "joint.residual-0.exr").exists() and (tmp_path / "joint.residual-1.png").exists()


def _one_error_line(code, stderr):
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert code == 2, stderr
    assert len(lines) == 1 and lines[0].startswith("fitting: error: "), stderr
    return lines[0]


def test_size_mismatch_names_the_file_and_both_sizes(files, tmp_path, capsys):
    scene, _, target = files["lit"]
    small = tmp_path / "small.exr"
    jaxrt.save_image(small, target[:9, :12])
    code, _, stderr = run(capsys, "fit", scene, "--target", small, "--params", PARAMS, "-o", tmp_path / "r.json")
    line = _one_error_line(code, stderr)
    assert str(small) in line and "12x9" in line and "24x18" in line


def test_nan_target_is_an_error_unless_masked(files, tmp_path, capsys):
    scene, _, target = files["lit"]
    bad = target.copy()
    bad[2, 3, 1] = np.nan
    bad[5, 6] = np.inf
    path = tmp_path / "nan.exr"
    jaxrt.save_image(path, bad)
    code, _, stderr = run(capsys, "fit", scene, "--target", path, "--params", PARAMS, "-o", tmp_path / "r.json")
    line = _one_error_line(code, stderr)
    assert str(path) in line and "2 pixel(s) are NaN or infinite" in line and "--mask" in line
    code, _, stderr = run(capsys, "fit", scene, "--target", path, "--params", PARAMS, "--init", INIT, "--mask",
                          "-q", "-o", tmp_path / "r.json")
    assert code == 0 and "fitting: warning: " in stderr and "masked 2 NaN/infinite pixel(s)" in stderr


def test_unknown_path_lists_the_valid_ones(files, tmp_path, capsys):
    scene, target, _ = files["lit"]
    code, _, stderr = run(capsys, "fit", scene, "--target", target, "--params", "plastic.rhoo", "-o",
                          tmp_path / "r.json")
    line = _one_error_line(code, stderr)
    assert "'plastic.rhoo'" in line and "plastic.rho_s" in line and "lights[0].irradiance" in line


def test_parameter_no_pixel_depends_on(files, tmp_path, capsys):
    scene, target, _ = files["lit"]
    code, _, stderr = run(capsys, "fit", scene, "--target", target, "--params", "background", "-o",
                          tmp_path / "r.json")
    assert "no pixel depends on background" in _one_error_line(code, stderr)


def test_png_target_warns(files, tmp_path, capsys):
    scene, _, target = files["lit"]
    png = tmp_path / "t.png"
    jaxrt.save_image(png, target)
    code, _, stderr = run(capsys, "fit", scene, "--target", png, "--params", "plastic.rho", "-q", "-o",
                          tmp_path / "r.json")
    assert code == 0
    assert any(ln.startswith("fitting: warning: ") and "not linear radiance" in ln for ln in stderr.splitlines())


@pytest.mark.parametrize("argv,needle", [
    (["--params", PARAMS, "--init", "plastic.p"], "expected PATH=VALUE"),
    (["--params", PARAMS, "--init", "plastic.p=abc"], "expected a number or [r, g, b]"),
    (["--params", PARAMS, "--bounds", "plastic.p=3"], "expected LO:HI"),
    (["--params", PARAMS, "--solver", "lm", "--max-steps", "-1"], "max_steps must be"),
    (["--params", PARAMS, "--init", "glass.eta=1.3"], "not being fitted"),
])
def test_bad_arguments(files, tmp_path, capsys, argv, needle):
    scene, target, _ = files["lit"]
    code, _, stderr = run(capsys, "fit", scene, "--target", target, *argv, "-o", tmp_path / "r.json")
    assert needle in _one_error_line(code, stderr)


def test_bad_files(files, tmp_path, capsys):
    scene, target, _ = files["lit"]
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    code, _, stderr = run(capsys, "fit", broken, "--target", target, "--params", "plastic.p", "-o", tmp_path / "r.json")
    assert "invalid JSON" in _one_error_line(code, stderr)
    code, _, stderr = run(capsys, "fit", scene, "--target", tmp_path / "none.exr", "--params", "plastic.p",
                          "-o", tmp_path / "r.json")
    assert "no such image file" in _one_error_line(code, stderr)
    code, _, stderr = run(capsys, "fit", scene, scene, "--target", target, "--params", "plastic.p",
                          "-o", tmp_path / "r.json")
    assert "2 scenes for 1 targets" in _one_error_line(code, stderr)
    code, _, stderr = run(capsys, "fit", scene, "--target", target, "--params", "plastic.p",
                          "-o", tmp_path / "missing" / "r.json")
    assert "does not exist" in _one_error_line(code, stderr)


def test_help_documents_views(capsys):
    with pytest.raises(SystemExit) as e:
        main(["fit", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "one SCENE per --target" in out and "RESULT.convergence.png" in out


def test_demo_small(tmp_path, capsys):
    code, stdout, stderr = run(capsys, "demo", "--width", 32, "--height", 24, "--quiet", "--out", tmp_path)
    assert code == 0, stderr
    assert "| parameter | true | initial | recovered | std. error |" in stdout
    data = json.loads((tmp_path / "result.json").read_text())
    assert set(data["recovered"]) == {"plastic.rho", "plastic.rho_s", "plastic.p", "glass.eta"}
    for path in ("plastic.rho", "plastic.rho_s", "plastic.p"):
        assert data["relative_error"][path] < 1e-4, path
    assert data["relative_error"]["glass.eta"] < 1e-2  # edge motion seen through the glass: see fitting.demo
    assert (tmp_path / "target.exr").exists() and (tmp_path / "result.convergence.png").exists()


def test_ctrl_c_writes_the_best_result_so_far(files, tmp_path, capsys, monkeypatch):
    import fitting.cli

    scene, target, _ = files["lit"]

    def interrupt(it):
        if it.step == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(fitting.cli, "print_iteration", interrupt)
    out = tmp_path / "r.json"
    code, _, stderr = run(capsys, "fit", scene, "--target", target, "--params", PARAMS, "--init", INIT, "-o", out)
    assert code == 130
    data = json.loads(out.read_text())
    assert data["result"] == "interrupted" and data["iterations"] == 2
    assert data["loss_history"][-1] < data["loss_history"][0]
    assert "interrupted after 2 steps" in stderr


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
def test_a_second_fit_in_a_fresh_process_compiles_nothing(files, tmp_path):
    """The persistent compilation cache (on by default in the CLIs): a second ``fitting fit`` of
    the same problem, in a new process, loads every program and compiles none (JAX's own
    compile and cache-hit events, counted in RESULT.json's ``timing.process``); with
    ``JAXRT_NO_CACHE=1`` it compiles again and writes nothing."""
    import subprocess
    import sys

    scene, target, _ = files["lit"]
    cache = tmp_path / "cache"
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(cache))
    env.pop("JAXRT_NO_CACHE", None)

    def once(name, **extra):
        out = tmp_path / f"{name}.json"
        r = subprocess.run([sys.executable, "-m", "fitting.cli", "fit", scene, "--target", target, "--params", PARAMS,
                            "--init", INIT, "-q", "--profile", "-o", str(out)], env=dict(env, **extra),
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        assert "profile: XLA compiles" in r.stdout
        data = json.loads(out.read_text())
        return data["timing"], data["recovered"]

    first, rec1 = once("first")
    assert first["process"]["xla_compiles"] > 0 and first["process"]["cache_writes"] > 0
    assert first["cache_dir"] == str(cache) and os.listdir(cache)
    # the view program, traced and lowered once, is kept on disk (jax.export)
    assert first["process"]["programs_exported"] >= 1 and first["process"]["programs_loaded"] == 0
    assert any(f.endswith(".jaxexport") for f in os.listdir(cache / "exported"))
    second, rec2 = once("second")
    assert second["process"]["xla_compiles"] == 0, second
    # (fewer hits than the first run's writes: the small programs that tracing runs eagerly are
    # not run again)
    assert second["process"]["cache_hits"] > 0
    # ... and loaded, not traced again
    assert second["process"]["programs_exported"] == 0, second
    assert second["process"]["programs_loaded"] == first["process"]["programs_exported"]
    assert rec2 == rec1
    entries = sorted(os.listdir(cache))
    third, _ = once("third", JAXRT_NO_CACHE="1", JAX_COMPILATION_CACHE_DIR="")
    assert third["process"]["xla_compiles"] > 0 and third["process"]["cache_hits"] == 0
    assert third["process"]["programs_loaded"] == third["process"]["programs_exported"] == 0
    assert sorted(os.listdir(cache)) == entries
    for t in (first, second):
        assert t["steps"] > 0 and t["render_s"] > 0 and t["solver_s"] > 0 and t["load_s"] >= 0


def test_the_command_line_imports_no_solver_library_before_it_solves():
    """optimistix, optax and lineax load where a solver of theirs runs (0.3-0.4 s of a process's
    start): ``fitting.cli``, ``fitting`` and the one-unknown bracket import none of them."""
    import subprocess
    import sys

    code = ("import sys, fitting, fitting.cli, fitting._fit; "
            "print(sorted(m for m in ('optimistix', 'optax', 'lineax') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


@pytest.mark.slow
def test_a_warm_fit_of_a_mesh_scene_in_a_fresh_process_compiles_nothing(tmp_path):
    """A mesh past brute force's reach (auto's BVH in a fit, never Embree's host callback): its
    trace, traced once, and the shading programs its fit repeats are all kept, so a second
    ``fitting fit`` in a new process compiles nothing and traces nothing (JAX's own counters)."""
    import subprocess
    import sys

    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.6)  # 320 triangles: the BVH's
    sphere.export(tmp_path / "ball.ply")
    doc = quad_doc([0.3, 0.4, 1])
    doc["materials"]["floor"] = {"rho": 0.4}
    doc["shapes"] = [{"type": "mesh", "file": "ball.ply", "material": "plastic", "smooth": True},
                     {"type": "quad", "corner": [-2, -1.5, -0.7], "edge1": [4, 0, 0], "edge2": [0, 3, 0],
                      "material": "floor"}]
    (tmp_path / "mesh.json").write_text(json.dumps(doc))
    scene = jaxrt.load_scene(tmp_path / "mesh.json")
    assert scene.geometry.patches.count > 128 and jaxrt.search_route(scene, cacheable=True) == "bvh"
    jaxrt.save_image(tmp_path / "mesh.exr", render(scene, TRUE))
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "cache"))
    env.pop("JAXRT_NO_CACHE", None)

    def once(name):
        out = tmp_path / f"{name}.json"
        r = subprocess.run([sys.executable, "-m", "fitting.cli", "fit", str(tmp_path / "mesh.json"), "--target",
                            str(tmp_path / "mesh.exr"), "--params", PARAMS, "--init", INIT, "-q", "-o", str(out)],
                           env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        data = json.loads(out.read_text())
        return data["timing"]["process"], data["recovered"]

    first, rec1 = once("first")
    assert first["xla_compiles"] > 0 and first["programs_exported"] >= 2  # the trace and the Jacobian
    second, rec2 = once("second")
    assert second["xla_compiles"] == 0 and second["programs_exported"] == 0, second
    assert second["programs_loaded"] == first["programs_exported"]
    assert rec2 == rec1
    np.testing.assert_allclose(rec2["plastic.p"], TRUE["plastic.p"], rtol=1e-6)
