"""fitting: recovery of rho, rho_s, p and eta, uncertainties, identifiability, views, solvers.

Targets are rendered with known values, then fitted from a start 30-50% off. Scenes are tiny
(32x24 and 24x18, one centre sample per pixel) and built once per module: compiled programs
are shared by scene content, so every fit after the first of a kind costs milliseconds.

The glass scene shows, through the glass, only a smoothly lit diffuse wall (the spheres'
shadows fall far outside the view), so the point-sample derivatives in eta are exact there;
``test_eta_derivative_is_exact_in_the_glass_scene`` checks that premise.
"""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

import jaxrt
import fitting
from fitting import _params
from fitting._residuals import render

GLASS_DOC = {
    "camera": {"eye": [0, 0.5, 4], "look_at": [0, 0.5, 0], "up": [0, 1, 0], "fov": 40, "width": 32, "height": 24},
    "render": {"spp": 1, "max_depth": 2},
    "ambient": 0.05,
    "materials": {"wall": {"rho": [0.7, 0.6, 0.5]},
                  "plastic": {"rho": [0.6, 0.2, 0.1], "rho_s": 0.5, "p": 30},
                  "glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5}},
    "shapes": [{"type": "plane", "point": [0, 0, -3], "normal": [0, 0, 1], "material": "wall"},
               {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "plastic"},
               {"type": "sphere", "center": [0.6, 0.5, 0], "radius": 0.5, "material": "glass"}],
    "lights": [{"type": "point", "position": [-1, 3, 1], "power": 200}],
}
TRUE = {"plastic.rho": [0.6, 0.2, 0.1], "plastic.rho_s": [0.5, 0.5, 0.5], "plastic.p": 30.0, "glass.eta": 1.5}
START = {"plastic.rho": [0.35, 0.29, 0.14], "plastic.rho_s": 0.3, "plastic.p": 42.0, "glass.eta": 1.95}
ALL = list(TRUE)


def quad_doc(light_direction, width=24, height=18):
    """A plastic quad facing the camera under one directional light."""
    return {
        "camera": {"eye": [0, 0, 3], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 40, "width": width,
                   "height": height},
        "render": {"spp": 1, "max_depth": 0},
        "ambient": 0.1,
        "background": 0.02,
        "materials": {"plastic": {"rho": [0.5, 0.4, 0.3], "rho_s": 0.5, "p": 40}},
        "shapes": [{"type": "quad", "corner": [-2, -1.5, 0], "edge1": [4, 0, 0], "edge2": [0, 3, 0],
                    "material": "plastic"}],
        "lights": [{"type": "directional", "direction": light_direction, "irradiance": 1.0}],
    }


QUAD_TRUE = {"plastic.rho": [0.5, 0.4, 0.3], "plastic.rho_s": [0.5, 0.5, 0.5], "plastic.p": 40.0}
QUAD_START = {"plastic.rho": [0.3, 0.25, 0.2], "plastic.rho_s": 0.3, "plastic.p": 25.0}


@pytest.fixture(scope="module")
def glass():
    scene = jaxrt.scene_from_dict(GLASS_DOC)
    return scene, render(scene, TRUE)


@pytest.fixture(scope="module")
def quads():
    """(no highlight in view, highlight in view): the same plastic under a grazing and a frontal light."""
    dark = jaxrt.scene_from_dict(quad_doc([1, 0, 0.35]))
    lit = jaxrt.scene_from_dict(quad_doc([0.3, 0, 1]))
    return (dark, render(dark, QUAD_TRUE)), (lit, render(lit, QUAD_TRUE))


def rel_err(true, got):
    t, g = np.asarray(true, np.float64), np.asarray(got, np.float64)
    return float(np.max(np.abs(g - t) / np.abs(t)))


# ----------------------------------------------------------------------------- constraints


@pytest.mark.parametrize("path,bounds", [("plastic.rho", None), ("glass.eta", None), ("plastic.p", None),
                                         ("lights[0].power", None), ("glass.eta", (1.2, 2.5)),
                                         ("plastic.p", (5.0, None))])
def test_constraint_maps_round_trip(path, bounds):
    scene_params = jaxrt.scene_from_dict(GLASS_DOC).params
    comps = _params.components([path], scene_params, {path: bounds} if bounds else None)
    con = comps[0].constraint
    u = np.linspace(-8, 8, 33)
    x = con.forward(u)
    assert np.all(x > con.lo) and (con.kind == _params.POSITIVE or np.all(x < con.hi))
    np.testing.assert_allclose(con.inverse(x), u, rtol=1e-9, atol=1e-9)
    kind, lo, hi = _params.constraint_arrays(comps[:1])
    np.testing.assert_allclose(np.asarray(_params.forward(jnp.asarray(u), kind[0], lo[0], hi[0])), x, rtol=1e-12)
    # derivative used for the unconstrained gradient matches finite differences
    h = 1e-6
    np.testing.assert_allclose(con.derivative(u), (con.forward(u + h) - con.forward(u - h)) / (2 * h), rtol=1e-5)


def test_default_constraints():
    assert fitting.default_constraint("floor.rho").describe() == "(0, 1)"
    assert fitting.default_constraint("plastic.rho_s").describe() == "(0, 1)"
    assert fitting.default_constraint("glass.eta").describe() == "(1, 4)"
    assert fitting.default_constraint("plastic.p").describe() == "> 0"
    assert fitting.default_constraint("lights[1].irradiance").describe() == "> 0"


def test_start_on_a_bound_is_moved_inside_with_a_warning():
    scene_params = jaxrt.scene_from_dict(GLASS_DOC).params
    comps = _params.components(["plastic.rho", "glass.eta"], scene_params)
    x, warnings = _params.initial_values(comps, scene_params, {"plastic.rho": [0.0, 1.0, 0.5], "glass.eta": 1.0})
    np.testing.assert_allclose(x, [1e-3, 1 - 1e-3, 0.5, 1.0 + 3e-3])
    assert np.all(np.isfinite(_params.to_unconstrained(comps, x)))
    assert len(warnings) == 3 and "plastic.rho[0]" in warnings[0] and "glass.eta" in warnings[2]


def test_bad_bounds_and_init_are_errors():
    scene_params = jaxrt.scene_from_dict(GLASS_DOC).params
    with pytest.raises(fitting.FitError, match="must exceed"):
        _params.components(["glass.eta"], scene_params, {"glass.eta": (2.0, 1.5)})
    comps = _params.components(["glass.eta"], scene_params)
    with pytest.raises(fitting.FitError, match="not being fitted"):
        _params.initial_values(comps, scene_params, {"plastic.p": 3})
    with pytest.raises(fitting.FitError, match="overlaps"):
        _params.components(["plastic.rho", "plastic.rho[1]"], scene_params)


# ----------------------------------------------------------------------------- recovery


def test_eta_derivative_is_exact_in_the_glass_scene(glass):
    """The premise of the eta tests: nothing with an edge is seen through the glass."""
    scene, _ = glass
    fd_h = 1e-5
    plus = render(scene, {**TRUE, "glass.eta": 1.5 + fd_h})
    minus = render(scene, {**TRUE, "glass.eta": 1.5 - fd_h})
    fd = (plus - minus) / (2 * fd_h)
    from fitting._residuals import Problem  # the Jacobian the fit uses

    comps = _params.components(["glass.eta"], scene.params)
    zero = np.zeros_like(fd)
    ev = Problem([scene], comps, [zero], [np.ones_like(zero)], {}).evaluate([1.5])
    assert np.max(np.abs(fd)) > 0.05
    np.testing.assert_allclose(ev.J[:, 0], fd.ravel(), atol=1e-7)


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
def test_jacobian_by_parameter_equals_jacfwd(glass):
    """The fit's Jacobian takes one tangent per parameter and splits a colour's columns by image
    channel: equal to ``jax.jacfwd`` of the render in every channel of every colour (surface
    colours, a light's power, the ambient term, the glass's mirror and transmission weights)
    and in the scalars, with single channels fitted beside whole colours."""
    import jax

    from fitting._residuals import Problem

    scene, _ = glass
    paths = ["plastic.rho", "plastic.p", "glass.eta", "glass.rho_t", "lights[0].power", "ambient[1]",
             "glass.rho_r[2]"]
    comps = _params.components(paths, scene.params)
    x0, _ = _params.initial_values(comps, scene.params, None)
    zero = np.zeros((scene.camera.height, scene.camera.width, 3))
    ev = Problem([scene], comps, [zero], [np.ones_like(zero)], {}).evaluate(x0)

    def image(x):
        vals = {}
        for c, v in zip(comps, x):
            base = jnp.asarray(scene.params[c.base], jnp.float64)
            vals[c.base] = vals.get(c.base, base)
            vals[c.base] = v if c.channel is None else vals[c.base].at[c.channel].set(v)
        return jaxrt.render(scene, vals).ravel()

    ref = jax.jacfwd(image)(jnp.asarray(x0))
    assert ev.J.shape == ref.shape == (zero.size, len(comps))
    np.testing.assert_allclose(ev.J, np.asarray(ref), rtol=1e-10, atol=1e-12)
    assert np.all(np.abs(ev.J).max(axis=0) > 0)  # every column is seen


@pytest.mark.parametrize("path", ALL)
def test_the_default_solver_recovers_one_parameter(glass, path):
    """A colour (three unknowns) by Levenberg-Marquardt, a scalar by the bracket."""
    scene, target = glass
    res = fitting.fit(scene, target, [path], init={path: START[path]})
    assert res.success and res.solver == ("lm" if isinstance(TRUE[path], list) else "bracket"), res.result
    assert 0.3 <= rel_err(TRUE[path], res.initial[path]) <= 0.5
    assert rel_err(TRUE[path], res.recovered[path]) < 1e-4
    assert not res.warnings


def test_lm_recovers_all_four_together(glass):
    scene, target = glass
    res = fitting.fit(scene, target, ALL, init=START)
    assert res.success, res.result
    for path in ALL:
        assert rel_err(TRUE[path], res.recovered[path]) < 1e-4, path
    assert res.loss < 1e-20
    assert res.loss_history[0] > 1e-3
    assert res.cond is not None and res.cond_scaled < 1e4
    assert not res.warnings


def test_single_channel_path(glass):
    scene, target = glass
    res = fitting.fit(scene, target, ["plastic.rho[0]"], init={"plastic.rho[0]": 0.4})
    assert isinstance(res.recovered["plastic.rho[0]"], float)
    assert abs(res.recovered["plastic.rho[0]"] - 0.6) < 1e-6


def test_a_fit_runs_numpy_on_one_blas_thread_and_restores_the_setting(glass):
    """OpenBLAS's idle workers spin after each call and take a core from the next render; a fit
    limits BLAS to one thread while it runs (threadpoolctl), and gives the setting back."""
    import threadpoolctl

    def blas_threads():
        return [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]

    before, seen = blas_threads(), []
    scene, target = glass
    with threadpoolctl.threadpool_limits(2, user_api="blas"):
        outside = blas_threads()
        fitting.fit(scene, target, ["plastic.rho[0]"], init={"plastic.rho[0]": 0.4}, max_steps=3,
                    callback=lambda it: seen.append(blas_threads()))
        assert blas_threads() == outside
    assert seen and all(s == [1] * len(s) for s in seen) and blas_threads() == before


def test_noise_true_values_within_three_standard_errors(glass):
    scene, target = glass
    sigma = 0.01 * float(np.mean(target))
    noisy = target + np.random.default_rng(1).normal(0.0, sigma, target.shape)
    res = fitting.fit(scene, noisy, ALL, init=START)
    assert res.success, res.result
    assert res.sigma == pytest.approx(sigma, rel=0.1)  # RSS / (n - k) estimates the noise
    for path in ALL:
        true, got, se = (np.atleast_1d(np.asarray(v, np.float64)) for v in
                         (TRUE[path], res.recovered[path], res.stderr[path]))
        assert np.all(se > 0), path
        assert np.all(np.abs(got - true) < 3 * se), (path, got, true, se)
    # a known noise level gives the same errors up to the ratio of sigmas
    res2 = fitting.fit(scene, noisy, ALL, init=START, noise_sigma=2 * res.sigma)
    np.testing.assert_allclose(res2.stderr["plastic.p"], 2 * res.stderr["plastic.p"], rtol=1e-6)


def test_no_highlight_warns_rho_s_and_p_not_identifiable(quads):
    (dark, target), _ = quads
    res = fitting.fit(dark, target, list(QUAD_TRUE), init=QUAD_START)
    assert rel_err(QUAD_TRUE["plastic.rho"], res.recovered["plastic.rho"]) < 1e-4
    text = "\n".join(res.warnings)
    assert "plastic.rho[" not in text
    assert "plastic.rho_s is not identifiable" in text
    assert "plastic.p is not identifiable" in text
    assert "highlight" in text


def test_parameter_no_pixel_depends_on_is_an_error(quads):
    (dark, target), _ = quads  # the quad fills the view: the background is never seen
    with pytest.raises(fitting.FitError, match=r"no pixel depends on background\[0\], background\[1\], "
                                               r"background\[2\] at the start values"):
        fitting.fit(dark, target, ["background", "plastic.rho"])


def test_two_views_fit_jointly(quads):
    """The dark view alone cannot see rho_s and p; with a second light they are recovered jointly."""
    (dark, t_dark), (lit, t_lit) = quads
    paths = list(QUAD_TRUE)
    res = fitting.fit([dark, lit], [t_dark, t_lit], paths, init=QUAD_START)
    assert res.success, res.result
    for path in paths:
        assert rel_err(QUAD_TRUE[path], res.recovered[path]) < 1e-4, path
    assert len(res.residual_images) == 2 and res.n_residuals == t_dark.size + t_lit.size
    assert not [w for w in res.warnings if "identifiable" in w]


# ----------------------------------------------------------------------------- solvers and results


@pytest.mark.parametrize("solver", [s for s in fitting.SOLVERS if s not in ("auto", "bracket")])
def test_every_solver_reduces_the_loss(glass, solver):
    scene, target = glass
    seen = []
    res = fitting.fit(scene, target, ALL, init=START, solver=solver, max_steps=40, callback=seen.append)
    assert res.solver == solver and res.result
    assert res.loss < 0.1 * res.loss_history[0]
    assert [it.step for it in seen] == list(range(1, res.steps + 1))
    assert all(np.isfinite(it.loss) and it.step_size >= 0 and it.elapsed > 0 for it in seen)
    if solver != "adam":
        assert rel_err(TRUE["plastic.p"], res.recovered["plastic.p"]) < 1e-3


def test_auto_brackets_one_unknown_and_runs_lm_on_several(glass):
    """``solver="auto"``: one scalar unknown is bracketed and shrunk with Brent's method (here
    ``p``, no edge derivative: the start's plain-AD derivative gives the direction); several go
    to Levenberg-Marquardt; ``"bracket"`` refuses several unknowns."""
    scene, target = glass
    one = fitting.fit(scene, target, ["plastic.p"], init={"plastic.p": START["plastic.p"]})
    assert one.solver == "bracket" and one.success, one.result
    assert rel_err(TRUE["plastic.p"], one.recovered["plastic.p"]) < 1e-6
    assert one.loss == min(one.loss_history) and one.steps == len(one.loss_history) - 1
    assert fitting.fit(scene, target, ALL, init=START, max_steps=1).solver == "lm"
    with pytest.raises(fitting.FitError, match=r"solver 'bracket' fits one scalar unknown, got 3 \(plastic\.rho\[0\]"):
        fitting.fit(scene, target, ["plastic.rho"], solver="bracket")


def test_result_fields(glass):
    scene, target = glass
    init = {"plastic.rho": START["plastic.rho"], "glass.eta": START["glass.eta"]}
    res = fitting.fit(scene, target, ["plastic.rho", "glass.eta"], init=init, max_steps=3)
    assert res.steps == 3 and res.result.startswith("nonlinear_max_steps_reached")
    assert not res.success and any("without converging" in w for w in res.warnings)
    n = res.steps + 1
    assert len(res.loss_history) == len(res.grad_norm_history) == len(res.step_size_history) == n
    assert len(res.history_values) == n and res.history_values[0] == res.initial
    assert set(res.recovered) == set(res.stderr) == set(res.initial) == {"plastic.rho", "glass.eta"}
    assert isinstance(res.recovered["plastic.rho"], list) and len(res.recovered["plastic.rho"]) == 3
    assert res.components == ["plastic.rho[0]", "plastic.rho[1]", "plastic.rho[2]", "glass.eta"]
    assert res.wall_time_s > 0 and np.asarray(res.covariance).shape == (4, 4)
    d = json.loads(json.dumps(res.to_dict(), allow_nan=False))
    for key in ("recovered", "stderr", "initial", "iterations", "wall_time_s", "loss_history", "solver", "result",
                "warnings"):
        assert key in d


def test_ctrl_c_returns_the_best_result_so_far(glass):
    scene, target = glass

    def stop(it):
        if it.step == 3:
            raise KeyboardInterrupt

    res = fitting.fit(scene, target, ALL, init=START, callback=stop)
    assert res.result == "interrupted" and res.steps == 3
    assert any("interrupted" in w for w in res.warnings)
    assert res.loss_history[-1] < res.loss_history[0]
    assert res.recovered == res.history_values[-1]  # LM's accepted iterates only improve


def test_weights_and_mask(quads):
    _, (lit, target) = quads
    bad = target.copy()
    bad[3, 4] = np.nan
    with pytest.raises(fitting.FitError, match=r"targets\[0\]: 1 pixel\(s\) are NaN"):
        fitting.fit(lit, bad, list(QUAD_TRUE))
    res = fitting.fit(lit, bad, list(QUAD_TRUE), init=QUAD_START, mask=True)
    assert any("masked 1 NaN" in w for w in res.warnings)
    assert res.n_residuals == target.size - 3
    assert rel_err(QUAD_TRUE["plastic.p"], res.recovered["plastic.p"]) < 1e-4
    weights = np.ones(target.shape[:2])
    weights[:, :12] = 4.0
    res = fitting.fit(lit, target, list(QUAD_TRUE), init=QUAD_START, weights=weights)
    assert rel_err(QUAD_TRUE["plastic.p"], res.recovered["plastic.p"]) < 1e-4


def test_bad_input_errors(glass, tmp_path):
    scene, target = glass
    with pytest.raises(fitting.FitError, match=r"unknown parameter path 'plastic\.rhoo'; valid paths: .*glass\.eta"):
        fitting.fit(scene, target, ["plastic.rhoo"])
    with pytest.raises(fitting.FitError, match=r"targets\[0\]: target is 16x24 .* renders 32x24"):
        fitting.fit(scene, target[:, :16], ["glass.eta"])
    with pytest.raises(fitting.FitError, match="unknown solver"):
        fitting.fit(scene, target, ["glass.eta"], solver="newton")
    with pytest.raises(fitting.FitError, match="2 scenes but 3 targets"):
        fitting.fit([scene, scene], [target] * 3, ["glass.eta"])
    with pytest.raises(fitting.FitError, match="no such image file"):
        fitting.fit(scene, str(tmp_path / "missing.exr"), ["glass.eta"])
    png = tmp_path / "t.png"
    jaxrt.save_image(png, target)
    res = fitting.fit(scene, str(png), ["plastic.p"], init={"plastic.p": 20.0})
    assert any("PNG" in w and "not linear radiance" in w for w in res.warnings)


def test_rejected_steps_at_the_pixel_optimum_hand_over_to_plain_ad(monkeypatch):
    """``_Run.maybe_switch``: ``REJECTS`` rejected steps in a row hand over to plain AD where the
    pixel derivative's Gauss-Newton step from the iterate moves eta by less than its difference
    step (its model is off there: from the truth of the bundled scene at 320x240 LM rejected 22
    steps in a row, 21 s, before this rule), never where that step is still long (far from the
    optimum, the trust region is what shrinks), never after one rejection alone, and an accepted
    step starts the count again."""
    from fitting._run import REJECTS, _Run
    from fitting._residuals import Evaluation

    class Stub:  # one unknown, eta, differenced with a step of 1e-3; gn: the pixel Gauss-Newton step
        edge_paths, edge_columns, steps = ("glass.eta",), [0], {"glass.eta": 1e-3}

        def __init__(self, gn):
            self.gn = gn

        def evaluate(self, x, pixel):
            return Evaluation(np.asarray(x, float), np.asarray([-self.gn]), np.ones((1, 1)), [0.0], pixel)

        def with_pixel(self, ev):
            return ev

    monkeypatch.setattr(_params, "to_user", lambda comps, u: np.asarray(u, float))  # solver units = user units
    u = x = np.array([1.5])

    def rejections(gn, accepted_after=None):
        run = _Run(Stub(gn), [], None, 0.0)
        run.evaluate(u)  # the iterate's evaluation, as the solve made it
        out = []
        for i in range(REJECTS):
            if i == accepted_after:
                out.append(run.maybe_switch(x, x + 1e-4, 1.0, 0.99, False, None, u))
            out.append(run.maybe_switch(x, x, 1.0, 1.0, False, None, u))
        return out, run.pixel

    assert rejections(2e-4) == ([False] * (REJECTS - 1) + [True], False)  # near: plain AD from here
    assert rejections(0.05) == ([False] * REJECTS, True)  # far: the trust region shrinks, the pixel derivative stays
    assert rejections(2e-4, accepted_after=REJECTS - 1) == ([False] * (REJECTS + 1), True)


def test_a_loss_at_its_floor_is_stalled_one_falling_towards_zero_is_not():
    """``_Run.stalled``, the Cauchy test in the user's units that ends a plain-AD solve at the
    loss's floor (a target the render cannot match: a 160x120 fit of the bundled scene's four
    materials to a 64-spp target took 44 steps before it, 22 after, to the same values to 5
    digits): an accepted step that lowers the loss by at most ``rtol`` of itself and moves each
    parameter by at most ``atol + rtol`` of its value. Never a rejected step, a rise, or a loss
    that still falls by more than ``rtol`` of itself however small it is (quadratic convergence
    to a matching target)."""
    from fitting._run import _Run

    run = _Run(type("P", (), {"edge_paths": ()})(), [], None, 0.0)
    x = np.array([1.5, 0.5, 40.0])
    rtol, atol = 1e-6, 1e-9
    assert run.stalled(x, x + [1e-7, -1e-7, 1e-5], 0.5468133, 0.5468132999, rtol, atol)
    assert not run.stalled(x, x, 0.5, 0.5, rtol, atol)  # rejected
    assert not run.stalled(x, x + [1e-7, 0, 0], 0.5, 0.5000001, rtol, atol)  # the loss rose
    assert not run.stalled(x, x + [1e-5, 0, 0], 0.5, 0.4999999999, rtol, atol)  # eta still moves by 7e-6 of itself
    assert not run.stalled(x, x + [1e-7, 0, 0], 0.5, 0.49999, rtol, atol)  # the loss still falls by 2e-5 of itself
    assert not run.stalled(x, x + [1e-12, 0, 0], 1e-14, 1e-24, rtol, atol)  # towards 0: converging, not stalled


def test_a_singular_step_is_reported_in_the_fit_s_words():
    """optimistix's ``singular`` message is lineax's advice to a ``linear_solve`` caller (pass
    ``AutoLinearSolver(well_posed=False)``), which a fit's user cannot act on: the result says
    what happened in the fit's terms instead, and every other result keeps optimistix's text."""
    import optimistix as optx

    from fitting._solvers import SINGULAR, result_text

    assert result_text(optx.RESULTS.singular) == f"singular: {SINGULAR}"
    assert "well_posed" not in result_text(optx.RESULTS.singular)
    assert result_text(optx.RESULTS.successful) == "successful"
    assert result_text(optx.RESULTS.nonlinear_max_steps_reached).startswith("nonlinear_max_steps_reached: ")
