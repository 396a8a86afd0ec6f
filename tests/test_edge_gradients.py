"""Derivatives that see edges move (``jaxrt.render(..., edge_grad="fd")``, :mod:`jaxrt._edge`).

The scene: a glass sphere over a high-contrast checker of quads, lit by the ambient term alone
(no shadow rays: half the cost), 64x48, two bounces (camera -> sphere -> sphere -> floor).
Changing ``eta`` slides the tile borders, the horizon and the sphere's own inverted picture
across pixels, so plain AD of the point samples misses nearly all of the derivative.

Cost: every render program is compiled once per module (spp 4, spp 64, and one AD program);
the slow study (three spp, five starts, timings) is ``benchmarks/bench_edge.py``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrt
from jaxrt import _edge

ETA_TRUE = 1.5


def checker_doc(width=64, height=48, tiles=4, size=3.0):
    """A glass sphere (eta 1.5) on a checker floor: a white plane with black quads on it."""
    s = size / tiles
    shapes = [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "white"}]
    for i in range(tiles):
        for j in range(tiles):
            if (i + j) % 2:
                shapes.append({"type": "quad", "corner": [-size / 2 + j * s, 1e-3, -size / 2 + i * s],
                               "edge1": [0, 0, s], "edge2": [s, 0, 0], "material": "black"})
    shapes.append({"type": "sphere", "center": [0, 0.5, 0], "radius": 0.5, "material": "glass"})
    return {
        "camera": {"eye": [0, 1.3, 2.4], "look_at": [0, 0.35, 0], "up": [0, 1, 0], "fov": 45,
                   "width": width, "height": height},
        "render": {"spp": 4, "sampler": "stratified", "max_depth": 2},
        "background": [0.1, 0.15, 0.3],
        "ambient": 1.0,
        "materials": {"white": {"rho": 0.9}, "black": {"rho": 0.05},
                      "glass": {"rho_r": 1, "rho_t": 1, "eta": ETA_TRUE}},
        "shapes": shapes,
    }


@pytest.fixture(scope="module")
def scene():
    return jaxrt.scene_from_dict(checker_doc())


def _a(x):
    return jnp.asarray(x, jnp.float64)


def _render(scene, eta, **kw):
    return jaxrt.render(scene, {"glass.eta": eta}, **kw)


# ------------------------------------------------------------------------------------- the option


def test_the_option_is_checked_before_anything_renders(scene):
    with pytest.raises(ValueError, match="edge_grad must be one of"):
        jaxrt.render(scene, edge_grad="edges")
    with pytest.raises(ValueError, match="unknown parameter path 'glass.etaa'"):
        jaxrt.render(scene, edge_grad={"glass.etaa"})
    with pytest.raises(ValueError, match="moves no edge"):
        jaxrt.render(scene, edge_grad={"white.rho"})
    with pytest.raises(ValueError, match="edge_step needs edge_grad"):
        jaxrt.render(scene, edge_step=0.01)
    with pytest.raises(ValueError, match="positive"):
        jaxrt.render(scene, edge_grad="fd", edge_step=-0.01)
    with pytest.raises(ValueError, match="not differenced"):
        jaxrt.render(scene, edge_grad={"glass.eta"}, edge_step={"black.eta": 0.01})
    assert _edge.edge_paths(scene, "fd") == ("white.eta", "black.eta", "glass.eta")
    assert _edge.edge_paths(scene, "ad") == _edge.edge_paths(scene, None) == _edge.edge_paths(scene, ()) == ()


def test_the_step_comes_from_the_pixel_footprint(scene):
    # the sphere (radius 0.5 at 2.53 from the eye, 45 degree field of view, 48 rows) spans 11.7 pixels
    r = 0.5 * 48 / math.tan(math.radians(22.5)) * 0.5 / math.sqrt(0.8**2 + 2.4**2 - 0.25)
    assert _edge.footprint(scene, "glass") == pytest.approx(r, rel=1e-9)
    # the floor is an infinite plane: what is seen through a refracting one spans the image
    assert _edge.footprint(scene, "white") == 64
    steps = [_edge.auto_step(scene, spp, "glass.eta") for spp in (1, 4, 16, 64, 256, 1024)]
    assert steps[0] == steps[1]  # few samples: capped where the curvature of the loss would bias it
    assert all(a >= b for a, b in zip(steps, steps[1:])) and steps[-1] < steps[0] / 4  # shrinks with spp
    assert all(s * r <= _edge.MAX_PIXELS * (1 + 1e-12) for s in steps)  # edges move < MAX_PIXELS pixels
    # twice the image size: twice the footprint, half the step
    big = jaxrt.scene_from_dict(checker_doc(128, 96))
    assert _edge.auto_step(big, 64, "glass.eta") == pytest.approx(_edge.auto_step(scene, 64, "glass.eta") / 2)


# ------------------------------------------------------------------ spp 4: AD modes and the fit


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
def test_the_image_is_the_same_and_the_derivative_is_the_difference_in_both_modes(scene):
    """Only eta is differentiated: jvp, grad and vjp run the compiled primal program three times
    (no AD program) and give exactly the central difference of the image."""
    kw = dict(spp=4)
    eta = _a(1.45)
    h = _edge.auto_step(scene, 4, "glass.eta")
    f = lambda e: _render(scene, e, edge_grad="fd", **kw)
    image = _render(scene, eta, **kw)
    np.testing.assert_array_equal(f(eta), image)
    np.testing.assert_array_equal(_render(scene, eta, edge_grad="ad", **kw), image)
    want = (_render(scene, eta + h, **kw) - _render(scene, eta - h, **kw)) / (2 * h)
    assert float(jnp.max(jnp.abs(want))) > 1.0  # edges cross pixels: the derivative is not small

    y, t = jax.jvp(f, (eta,), (_a(2.0),))
    np.testing.assert_array_equal(y, image)
    np.testing.assert_allclose(t, 2.0 * want, rtol=1e-12, atol=1e-12)
    w = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, image.shape))
    g = jax.grad(lambda e: jnp.sum(w * f(e)))(eta)
    np.testing.assert_allclose(g, jnp.sum(w * want), rtol=1e-12)
    _, pullback = jax.vjp(f, eta)
    np.testing.assert_allclose(pullback(w)[0], g, rtol=1e-12)
    # the dropped weight has a zero tangent; edge_step overrides the step
    with_info = lambda e: _render(scene, e, edge_grad="fd", return_info=True, **kw)
    _, (t_img, t_info) = jax.jvp(with_info, (eta,), (_a(1.0),))
    np.testing.assert_allclose(t_img, want, rtol=1e-12, atol=1e-12)
    assert float(t_info["dropped_weight"]) == 0.0
    _, t2 = jax.jvp(lambda e: _render(scene, e, edge_grad={"glass.eta"}, edge_step=2 * h, **kw), (eta,), (_a(1.0),))
    np.testing.assert_allclose(t2, (_render(scene, eta + 2 * h, **kw) - _render(scene, eta - 2 * h, **kw)) / (4 * h),
                               rtol=1e-12, atol=1e-12)


def _newton(residual_and_jacobian, loss, x, lo=1.01, hi=3.0, max_iter=40, xtol=1e-9):
    """Gauss-Newton on one scalar with a line search on the loss that doubles the step while the
    loss falls (a staircase of point samples can block a too-short step) and halves it when the
    first doubling finds no descent. Stops where the derivative's direction gives no descent."""
    r, jac = residual_and_jacobian(x)
    current = float(r @ r)
    for _ in range(max_iter):
        g, hess = float(jac @ r), float(jac @ jac)
        if hess == 0 or g == 0:
            return x
        s = -g / hess
        at = lambda t: min(max(x + t * s, lo), hi)
        best, best_loss, t = None, current, 1.0
        for _ in range(12):
            if best is not None and at(t) == best:
                break
            value = loss(at(t))
            if value < best_loss:
                best, best_loss = at(t), value
            elif best is not None:
                break
            t *= 2
        t = 1.0
        while best is None and t > 1e-9:
            t /= 2
            value = loss(at(t))
            if value < current:
                best, best_loss = at(t), value
        if best is None:
            return x  # no descent along the derivative: a stationary point of the method
        step, x, current = best - x, best, best_loss
        if abs(step) < xtol or current == 0:
            return x
        r, jac = residual_and_jacobian(x)
    return x


@pytest.mark.parametrize("start", [1.1, 1.3, 1.6, 2.0, 2.5])
def test_a_fit_of_eta_from_far_starts_finds_the_truth(scene, start):
    """Clean target (same spp and seed): the fit with the edge-aware derivative reaches the true
    eta to 1e-5 from both ends of the range (benchmarks/bench_edge.py: with plain AD 4 of those
    5 starts stop at false stationary points 0.46 to 1.0 away)."""
    kw = dict(spp=4)
    target = np.asarray(_render(scene, _a(ETA_TRUE), **kw))

    def residual_and_jacobian(x):
        image, d = jax.jvp(lambda e: _render(scene, e, edge_grad="fd", **kw), (_a(x),), (_a(1.0),))
        return np.ravel(np.asarray(image) - target), np.ravel(np.asarray(d))

    def loss(x):
        return float(np.sum((np.asarray(_render(scene, _a(x), **kw)) - target) ** 2))

    eta = _newton(residual_and_jacobian, loss, start)
    assert abs(eta - ETA_TRUE) < 1e-5, f"stopped at {eta} from {start}"


@pytest.mark.slow  # several programs / plain-AD fits that run to their step limit (50-100 s)
def test_every_mode_agrees_under_jit_with_eta_alone_and_with_a_smooth_parameter(scene):
    """eta by difference, ``ambient`` (which enters affinely, so its exact derivative is a unit
    difference) by AD, in one jit-compiled program: forward mode (``jacfwd``, the jvp batched
    over both tangents), reverse mode (``grad``, the jvp linearized and transposed) and, for eta
    alone, ``linearize`` agree with the differences. (``jvp`` and ``vjp`` one by one, for eta
    alone: ``test_the_image_is_the_same_and_the_derivative_is_the_difference_in_both_modes``.)"""
    kw = dict(spp=4)
    h = _edge.auto_step(scene, 4, "glass.eta")
    img = lambda th: jaxrt.render(scene, {"glass.eta": th[0], "ambient": th[1]}, edge_grad="fd", **kw)
    plain = lambda th: jaxrt.render(scene, {"glass.eta": th[0], "ambient": th[1]}, **kw)
    th = _a([1.45, 0.8])
    w = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (48, 64, 3)))
    t = _a([0.7, -1.3])

    @jax.jit
    def modes(th):
        g = jax.grad(lambda th: jnp.sum(w * img(th)))(th)
        # eta alone: the other parameters' tangents are symbolic zeros, no AD program is traced
        f = lambda e: jaxrt.render(scene, {"glass.eta": e, "ambient": th[1]}, edge_grad="fd", **kw)
        _, lin_eta = jax.linearize(f, th[0])
        return jax.jacfwd(img)(th), g, lin_eta(t[0])

    jac, g, lt_eta = modes(th)
    # the differences outside the jit: one forward program for the four renders (inside, each
    # was a copy of its own in the modes' program: the test took 28 s, 23 s without them)
    want = jnp.stack([(plain(th.at[0].add(h)) - plain(th.at[0].add(-h))) / (2 * h),
                      plain(th.at[1].add(1.0)) - plain(th)], -1)
    assert float(jnp.max(jnp.abs(want[..., 1]))) > 0.01  # the image depends on the ambient term
    np.testing.assert_allclose(jac, want, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(g, jnp.einsum("hwc,hwcn->n", w, want), rtol=1e-9)
    np.testing.assert_allclose(lt_eta, t[0] * want[..., 0], rtol=1e-9, atol=1e-10)


# ---------------------------------------------------- spp 64: against a 256-spp finite difference


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
def test_the_eta_derivative_matches_a_256_spp_difference_where_plain_ad_does_not(scene):
    """d/d eta of the sum of squared differences to a target at eta 1.5, at eta 1.4 and spp 64,
    against the same loss differentiated through the central difference of a 256-spp render (four
    other seeds of the stratified sampler: 4 x 64 jittered samples per pixel) with the same step,
    which moves the edges across about 6 of its sample spacings."""
    kw = dict(spp=64)
    eta = _a(1.4)
    h = _edge.auto_step(scene, 64, "glass.eta")
    assert 2 * h * _edge.footprint(scene, "glass") * 16 > 4  # the reference crosses many samples
    target = _render(scene, _a(ETA_TRUE), **kw)
    image = _render(scene, eta, **kw)

    def slope(**mode):  # forward mode: one AD program (reverse mode would compile two)
        _, d = jax.jvp(lambda e: _render(scene, e, **mode, **kw), (eta,), (_a(1.0),))
        return float(jnp.sum(2 * (image - target) * d))

    g_edge = slope(edge_grad="fd")
    d_ref = sum(_render(scene, eta + h, seed=s, **kw) - _render(scene, eta - h, seed=s, **kw)
                for s in (1, 2, 3, 4)) / (4 * 2 * h)
    g_ref = float(jnp.sum(2 * (image - target) * d_ref))
    g_ad = slope(edge_grad="ad")
    assert abs(g_edge / g_ref - 1) < 0.05, (g_edge, g_ref)
    assert abs(g_ad / g_ref - 1) > 0.5, (g_ad, g_ref)  # the point samples miss the edges
    assert slope() == g_ad  # plain AD is still the default, unchanged


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
@pytest.mark.parametrize("start", [1.1, 1.3, 1.6, 2.0, 2.5])
def test_fitting_fit_uses_the_pixel_derivative_for_eta_by_default(scene, start):
    """``fitting.fit`` (Levenberg-Marquardt) differentiates a refracting material's eta as the
    pixel by default at spp > 1, then polishes with plain AD, and recovers it to 1e-8."""
    import fitting

    target = np.asarray(_render(scene, _a(ETA_TRUE), spp=4))
    res = fitting.fit(scene, target, ["glass.eta"], init={"glass.eta": start}, spp=4, solver="lm")
    assert res.edge_grad == ["glass.eta"] and res.success, res.result
    assert abs(res.recovered["glass.eta"] - ETA_TRUE) < 1e-8, res.recovered
    assert res.steps <= 30, res.steps  # one solve: no crawl, no restart (74 steps from 1.1 before)
    assert res.steps == len(res.loss_history) - 1 and res.loss == min(res.loss_history)


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
@pytest.mark.parametrize("sampler", ["stratified", "grid", "random"])
def test_one_eta_is_bracketed_from_every_start(sampler):
    """One unknown: ``solver="auto"`` brackets the minimum and shrinks the bracket on the loss
    values (Brent), checking the landing with the pixel derivative: every start lands on the
    minimiser of the antialiased loss to 1e-8 relative, with every sampler, in at most 40
    renders (issue 23: Levenberg-Marquardt from 1.1 ended at 2.24 on a 160x120 checker). The
    other samplers put the samples elsewhere, so other crossings make other small minima of the
    sampled loss; Levenberg-Marquardt with the pixel derivative, still what several unknowns
    with an eta use, keeps its own five starts with the stratified sampler (above)."""
    import fitting

    doc = checker_doc()
    doc["render"]["sampler"] = sampler
    scene = jaxrt.scene_from_dict(doc)
    target = np.asarray(_render(scene, _a(ETA_TRUE), spp=4))
    for start in (1.1, 1.3, 1.6, 2.0, 2.5):
        res = fitting.fit(scene, target, ["glass.eta"], init={"glass.eta": start}, spp=4)
        assert res.solver == "bracket" and res.success and res.edge_grad == ["glass.eta"], (start, res.result)
        assert abs(res.recovered["glass.eta"] / ETA_TRUE - 1) < 1e-8, (start, res.recovered)
        assert res.timing["calls"] <= 40 and res.timing["pixel_calls"] >= 1, (start, res.timing)
        assert res.loss == min(res.loss_history) and res.steps == len(res.loss_history) - 1


WATER_ETA = 1.33


def water_doc(width=64, height=48, tiles=6, size=6.0):
    """A water surface (eta 1.33) seen from below, near its critical angle (48.8 degrees): inside
    Snell's window a checker ceiling, outside it the pool floor by total internal reflection."""
    s = size / tiles
    shapes = [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "water"},
              {"type": "plane", "point": [0, 2, 0], "normal": [0, -1, 0], "material": "white"},
              {"type": "plane", "point": [0, -2, 0], "normal": [0, 1, 0], "material": "floor"}]
    for i in range(tiles):
        for j in range(tiles):
            if (i + j) % 2:
                shapes.append({"type": "quad", "corner": [-size / 2 + j * s, 2 - 1e-3, -size + i * s],
                               "edge1": [s, 0, 0], "edge2": [0, 0, s], "material": "black"})
    return {"camera": {"eye": [0, -1, 0.5], "look_at": [0, 0, -0.8], "up": [0, 1, 0], "fov": 60,
                       "width": width, "height": height},
            "render": {"spp": 4, "sampler": "stratified", "max_depth": 3},
            "background": [0.1, 0.15, 0.3], "ambient": 1.0,
            "materials": {"white": {"rho": 0.9}, "black": {"rho": 0.05}, "floor": {"rho": 0.4},
                          "water": {"rho_r": 1, "rho_t": 1, "eta": WATER_ETA}},
            "shapes": shapes}


@pytest.mark.slow  # out of the README's command for its 10-minute budget (CI runs the slow set too)
def test_the_eta_of_water_seen_from_below_is_found_from_every_start():
    """Snell's window's edge (the total-internal-reflection boundary) moves with eta; from 1.6 up
    the loss falls as eta grows towards 4 (the window shrinks away from a misaligned checker), so
    a bracket from the start alone ends at 2.4-3.2: the scan across eta's interval finds the
    basin, and every start lands on 1.33 to 1e-8."""
    import fitting

    scene = jaxrt.scene_from_dict(water_doc())
    target = np.asarray(jaxrt.render(scene))
    for start in (1.1, 1.3, 1.6, 2.0, 2.5):
        res = fitting.fit(scene, target, ["water.eta"], init={"water.eta": start})
        assert res.solver == "bracket" and res.success and res.edge_grad == ["water.eta"], (start, res.result)
        assert abs(res.recovered["water.eta"] / WATER_ETA - 1) < 1e-8, (start, res.recovered)
        assert res.timing["calls"] <= 40, (start, res.timing)


@pytest.mark.slow  # several programs / plain-AD fits that run to their step limit (50-100 s)
def test_fitting_fit_with_plain_ad_stops_at_false_stationary_points(scene):
    """The same fits forced to plain AD: from 2.0 and 2.5 they stop far from the truth (so the
    test above can fail); with one sample per pixel ``"auto"`` keeps plain AD (the pixel is the
    point sample)."""
    import fitting

    target = np.asarray(_render(scene, _a(ETA_TRUE), spp=4))
    for start in (2.0, 2.5):
        plain = fitting.fit(scene, target, ["glass.eta"], init={"glass.eta": start}, spp=4, edge_grad="ad",
                            solver="lm")
        assert plain.edge_grad == []
        assert abs(plain.recovered["glass.eta"] - ETA_TRUE) > 0.1, plain.recovered
    one = fitting.fit(scene, np.asarray(_render(scene, _a(ETA_TRUE), spp=1)), ["glass.eta"],
                      init={"glass.eta": 1.45}, spp=1, max_steps=2)
    assert one.edge_grad == []
    with pytest.raises(fitting.FitError, match="edge_grad must be one of"):
        fitting.fit(scene, target, ["glass.eta"], spp=4, edge_grad="fd")
