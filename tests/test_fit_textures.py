"""Fitting textures (issue 25): every texel recovered from views, matrix-free (projected LM with
CG normal equations; L-BFGS), a scalar beside the texture, texels no view sees left at their start
and reported, priors, and the CLI's files."""

import json

import numpy as np
import pytest

import fitting
import jaxrt
from fitting import cli

pytestmark = pytest.mark.slow  # one set of fit programs, shared by the file's tests: about 1.5 min

RNG = np.random.default_rng(3)
TRUTH = RNG.uniform(0.1, 0.9, (4, 6, 3))
BALL = [0.7, 0.3, 0.2]


def view(eye, width=32, height=24, floor_x=(-1.5, 3.0)):
    return {"format": 1,
            "camera": {"eye": eye, "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 50, "width": width, "height": height},
            "render": {"spp": 1, "sampler": "center", "max_depth": 1}, "ambient": 0.3,
            "materials": {"floor": {"rho": {"texture": {"width": 6, "height": 4, "value": 0.5}}},
                          "ball": {"rho": 0.5}},
            "shapes": [{"type": "quad", "corner": [floor_x[0], 0, 1], "edge1": [floor_x[1], 0, 0], "edge2": [0, 0, -2],
                        "material": "floor"},
                       {"type": "sphere", "center": [0.9, 0.3, -0.2], "radius": 0.3, "material": "ball"}],
            "lights": [{"type": "point", "position": [0, 3, 1], "power": 60}]}


EYES = ([0, 2.2, 1.8], [0.6, 2.0, -1.6])


@pytest.fixture(scope="module")
def views():
    scenes = [jaxrt.scene_from_dict(view(e)) for e in EYES]
    targets = [np.asarray(jaxrt.render(s, {"floor.rho": TRUTH, "ball.rho": BALL})) for s in scenes]
    return scenes, targets


def test_lm_recovers_every_texel_and_a_colour_beside_it(views):
    scenes, targets = views
    res = fitting.fit(scenes, targets, ["floor.rho", "ball.rho"], max_steps=20)
    assert res.solver == "lm" and res.success, res.result
    np.testing.assert_allclose(res.recovered["floor.rho"], TRUTH, atol=1e-6)
    np.testing.assert_allclose(res.recovered["ball.rho"], BALL, atol=1e-6)
    assert res.steps <= 8 and res.loss < 1e-12
    assert not res.unseen["floor.rho"].any()
    assert np.allclose(res.initial["floor.rho"], 0.5)


def test_standard_errors_per_texel_match_the_exact_inverse(views, tmp_path):
    """``sigma sqrt(diag((J^T J)^-1))`` from the probe products of the last LM step equals the
    exact one (``J`` by ``jax.jacfwd``) where every pixel's footprint spans at most two texels,
    as here (a 4-row texture: its wrapped rows get probes of their own); texels at a bound get
    NaN; RESULT.json names an EXR of them. With a known noise level, ``sigma`` is it."""
    import jax
    import jax.numpy as jnp

    scenes, targets = views
    res = fitting.fit(scenes, targets, ["floor.rho", "ball.rho"], max_steps=20, noise_sigma=0.01)
    x = np.concatenate([res.recovered["floor.rho"].ravel(), res.recovered["ball.rho"]])

    def residuals(x):
        vals = {"floor.rho": x[:72].reshape(4, 6, 3), "ball.rho": x[72:]}
        return jnp.concatenate([jaxrt.render(s, vals).ravel() for s in scenes])

    j = np.asarray(jax.jacfwd(residuals)(jnp.asarray(x)))
    exact = 0.01 * np.sqrt(np.diag(np.linalg.inv(j.T @ j)))
    np.testing.assert_allclose(res.stderr["floor.rho"], exact[:72].reshape(4, 6, 3), rtol=1e-6)
    np.testing.assert_allclose(res.stderr["ball.rho"], exact[72:], rtol=1e-6)
    assert not any("standard errors" in w for w in res.warnings), res.warnings
    # a texel held at a bound has none
    at_bound = fitting.fit(scenes, targets, ["floor.rho"], max_steps=20, bounds={"floor.rho": (0.0, 0.3)})
    held = at_bound.recovered["floor.rho"] >= 0.3
    assert held.any() and (~held).any()
    assert np.isnan(at_bound.stderr["floor.rho"][held]).all() and np.isfinite(at_bound.stderr["floor.rho"][~held]).all()
    out = tmp_path / "fit.json"
    from fitting._report import write_outputs

    write_outputs(str(out), res)
    doc = json.loads(out.read_text())
    assert doc["stderr"]["floor.rho"] == "fit.floor.rho.stderr.exr" == doc["textures"]["floor.rho"]["stderr"]
    np.testing.assert_allclose(jaxrt.load_image(tmp_path / "fit.floor.rho.stderr.exr"), res.stderr["floor.rho"],
                               rtol=1e-6)


def test_lbfgs_fits_textures_too(views):
    scenes, targets = views
    res = fitting.fit(scenes, targets, ["floor.rho", "ball.rho"], solver="lbfgs", max_steps=300)
    rec = res.recovered["floor.rho"]
    assert res.loss < 1e-3 * res.loss_history[0]
    assert np.sqrt(np.mean((rec - TRUTH) ** 2)) < 2e-2


def test_unseen_texels_stay_at_their_start_and_are_reported(tmp_path):
    # a floor 4x as wide as the view: its outer texel columns are out of every view
    s = jaxrt.scene_from_dict(view(EYES[0], 16, 12, floor_x=(-6.0, 12.0)))
    target = np.asarray(jaxrt.render(s, {"floor.rho": TRUTH, "ball.rho": BALL}))
    res = fitting.fit(s, target, ["floor.rho"], init={"floor.rho": 0.25}, max_steps=10)
    unseen = res.unseen["floor.rho"]
    assert unseen[:, 0].all() and unseen[:, -1].all() and not unseen.all()
    np.testing.assert_array_equal(res.recovered["floor.rho"][unseen], 0.25)
    assert any("seen by no view" in w for w in res.warnings)


def test_priors_smooth_the_texture_and_bad_priors_are_errors(views):
    scenes, targets = views
    # the same unknowns as the LM test's fit: one program for every prior (its kind and weight are values)
    params = ["floor.rho", "ball.rho"]
    plain = fitting.fit(scenes, targets, params, max_steps=6).recovered["floor.rho"]
    smooth = fitting.fit(scenes, targets, params, max_steps=6, prior="smooth=10").recovered["floor.rho"]
    tv = fitting.fit(scenes, targets, params, max_steps=6, prior="tv=1").recovered["floor.rho"]
    rough = lambda t: np.abs(np.diff(t, axis=0)).sum() + np.abs(np.diff(t, axis=1)).sum()
    assert rough(smooth) < 0.9 * rough(plain) and rough(tv) < rough(plain)
    for bad, message in [("tv", "expected kind=weight"), ("l1=1", "choose one of"), ("tv=-1", ">= 0")]:
        with pytest.raises(fitting.FitError, match=message):
            fitting.fit(scenes, targets, ["floor.rho"], prior=bad)
    with pytest.raises(fitting.FitError, match="prior applies to textures"):
        fitting.fit(scenes, targets, ["ball.rho"], prior="tv=1")
    with pytest.raises(fitting.FitError, match="does not fit textures"):
        fitting.fit(scenes, targets, ["floor.rho"], solver="bracket")
    with pytest.raises(fitting.FitError, match=r"floor.rho.*no channel \[0\]"):
        fitting.fit(scenes, targets, ["floor.rho[0]"])


def test_cli_writes_the_texture_beside_result_json(views, tmp_path):
    scenes, targets = views
    names = []
    for i, (e, t) in enumerate(zip(EYES, targets)):
        (tmp_path / f"view{i}.json").write_text(json.dumps(view(e)))
        jaxrt.save_image(tmp_path / f"t{i}.exr", t)
        names.append(i)
    out = tmp_path / "fit.json"
    code = cli.main(["fit", str(tmp_path / "view0.json"), str(tmp_path / "view1.json"), "--target",
                     str(tmp_path / "t0.exr"), "--target", str(tmp_path / "t1.exr"), "--params", "floor.rho,ball.rho",
                     "-q", "-o", str(out)])
    assert code == 0
    data = json.loads(out.read_text())
    assert data["recovered"]["floor.rho"] == "fit.floor.rho.exr"
    assert data["textures"]["floor.rho"]["unseen_texels"] == 0 and data["textures"]["floor.rho"]["shape"] == [4, 6, 3]
    texture = jaxrt.load_image(tmp_path / "fit.floor.rho.exr")
    np.testing.assert_allclose(texture, TRUTH, atol=1e-5)  # the targets are float32 EXR
    assert (tmp_path / "fit.floor.rho.unseen.png").exists()
    np.testing.assert_allclose(data["recovered"]["ball.rho"], BALL, atol=1e-5)
