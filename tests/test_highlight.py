"""The highlight models: ``"highlight": "blinn"`` (the half-vector lobe of the MTL specification)
against its closed form on a plane under a point light, Phong unchanged beside it, exact
gradients in both AD modes (float64, ``check_grads``), and no NaN where ``l = -v`` or ``p`` is
huge."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxrt
from jaxrt import _shading
from jaxrt._materials import highlight
from jaxrt._render import make_plan

PI = math.pi
EYE, LIGHT, POWER = np.array([1.0, 2.0, 0.5]), np.array([-0.5, 1.5, -0.25]), 40.0
RHO_S = [0.5, 0.25, 1.0]


def _doc(model, p=8.0, size=5):
    m = {"rho": 0, "rho_s": RHO_S, "p": p}
    if model is not None:
        m["highlight"] = model
    return {"camera": {"eye": EYE.tolist(), "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 40, "width": size,
                       "height": size},
            "render": {"spp": 1, "sampler": "center", "max_depth": 0},
            "materials": {"floor": m},
            "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"}],
            "lights": [{"type": "point", "position": LIGHT.tolist(), "power": POWER}]}


def _want(model, p, size):
    """The highlight at every pixel's floor point, straight from the formulas."""
    fw = -EYE / np.linalg.norm(EYE)
    rt = np.cross(fw, [0, 1.0, 0])
    rt /= np.linalg.norm(rt)
    tu = np.cross(rt, fw)
    tan = math.tan(math.radians(40) / 2)
    n = np.array([0, 1.0, 0])
    out = np.zeros((size, size, 3))
    for i in range(size):
        for j in range(size):
            d = fw + (2 * (j + 0.5) / size - 1) * tan * rt + (1 - 2 * (i + 0.5) / size) * tan * tu
            d /= np.linalg.norm(d)
            x = EYE + d * (-EYE[1] / d[1])
            r = np.linalg.norm(LIGHT - x)
            l, v = (LIGHT - x) / r, -d
            li = POWER / (4 * PI * r * r)
            if model == "blinn":
                h = (l + v) / np.linalg.norm(l + v)
                cos = n @ h
            else:
                cos = v @ (2 * n * (n @ l) - l)
            out[i, j] = np.array(RHO_S) * li * max(cos, 0.0) ** p
    return out


@pytest.mark.parametrize("model", ["blinn", "phong", None])
def test_the_highlight_matches_its_formula_at_every_pixel(model):
    got = np.asarray(jaxrt.render(jaxrt.scene_from_dict(_doc(model))))
    np.testing.assert_allclose(got, _want(model or "phong", 8.0, 5), rtol=1e-11, atol=1e-15)


def test_blinn_at_a_known_geometry():
    # n = y, l = normalize(1, 1, 0), v = normalize(-1, 1, 0): h = y, so n.h = 1 whatever p;
    # and with v = y the half vector is at 22.5 degrees from n
    n, l = jnp.array([0.0, 1, 0]), jnp.array([1.0, 1, 0]) / math.sqrt(2)
    li, rho_s = jnp.array([2.0, 2, 2]), jnp.array([0.5, 0.25, 1.0])
    np.testing.assert_allclose(_shading.blinn(rho_s, 7.0, li, n, l, jnp.array([-1.0, 1, 0]) / math.sqrt(2)),
                               rho_s * 2, rtol=1e-14)
    got = _shading.blinn(rho_s, 3.0, li, n, l, jnp.array([0.0, 1, 0]))
    np.testing.assert_allclose(got, rho_s * 2 * math.cos(math.radians(22.5)) ** 3, rtol=1e-14)
    # the light behind the surface: nothing, whatever n.h
    assert np.all(np.asarray(_shading.blinn(rho_s, 3.0, li, n, -l, jnp.array([0.0, 1, 0]))) == 0)


def test_the_two_models_differ_and_a_scene_mixes_them():
    d = _doc("blinn")
    d["materials"]["wall"] = {"rho_s": RHO_S, "p": 8.0}  # Phong
    d["shapes"].append({"type": "quad", "corner": [-3, 0, -3], "edge1": [0, 3, 0], "edge2": [0, 0, 6],
                        "material": "wall"})
    scene = jaxrt.scene_from_dict(d)
    assert scene.highlight == ("blinn", "phong")
    assert make_plan(scene).highlight == ("blinn", "phong")
    got = np.asarray(jaxrt.render(scene))
    np.testing.assert_allclose(got, _want("blinn", 8.0, 5), rtol=1e-11, atol=1e-15)  # the wall is out of view
    assert not np.allclose(_want("blinn", 8.0, 5), _want("phong", 8.0, 5))


def test_an_unknown_model_is_a_loader_error():
    d = _doc("cook-torrance")
    with pytest.raises(jaxrt.SceneError, match=r"materials\.floor\.highlight: must be one of 'phong', 'blinn'"):
        jaxrt.scene_from_dict(d)


N = jnp.asarray(np.array([[0, 0, 1.0], [0.1, -0.2, 1], [0.3, 0.1, 0.9]]))
N = N / jnp.linalg.norm(N, axis=-1, keepdims=True)
L = jnp.asarray(np.array([[0.3, 0.2, 0.9], [-0.4, 0.1, 0.8], [0.2, 0.2, 1.0]]))
L = L / jnp.linalg.norm(L, axis=-1, keepdims=True)
V = jnp.asarray(np.array([[-0.25, -0.2, 0.9], [0.45, -0.1, 0.85], [-0.1, -0.15, 1.0]]))
V = V / jnp.linalg.norm(V, axis=-1, keepdims=True)
LI = jnp.asarray(np.array([[1.0, 2.0, 0.5], [3.0, 0.1, 1.0], [0.7, 0.7, 0.7]]))


@pytest.mark.parametrize("p", [0.5, 1.0, 40.0, 1e3])
def test_blinn_gradients_including_the_exponent(p):
    eps = min(1e-5, 0.1 / p ** 1.5)
    check_grads(_shading.blinn, (jnp.asarray([0.3, 0.6, 0.9]), jnp.asarray(p), LI, N, L, V), order=1,
                modes=("fwd", "rev"), eps=eps)


@pytest.mark.parametrize("model", ["blinn", "phong"])
def test_render_gradients_in_rho_s_and_p(model):
    scene = jaxrt.scene_from_dict(_doc(model, size=3))

    def f(rho_s, p):
        return jaxrt.render(scene, {"floor.rho_s": rho_s, "floor.p": p})

    check_grads(f, (jnp.asarray(RHO_S), jnp.asarray(8.0)), order=1, modes=("fwd", "rev"), eps=1e-6)


def test_no_nan_where_the_light_is_opposite_the_viewer_or_p_is_huge():
    n = jnp.array([0.0, 0, 1])
    l = jnp.array([0.6, 0, 0.8])
    v = -l  # l + v = 0: no half vector
    rho_s, li = jnp.array([0.5, 0.5, 0.5]), jnp.array([1.0, 1, 1])
    for p in (1.0, 1e4, 1e30):
        for args in ((rho_s, p, li, n, l, v), (rho_s, p, li, n, l, jnp.array([0.0, 0.6, 0.8]))):
            out = _shading.blinn(*args)
            assert np.all(np.isfinite(np.asarray(out)))
            for mode in (jax.jacfwd, jax.jacrev):
                jac = mode(lambda rs, pp, ll, vv: _shading.blinn(rs, pp, li, n, ll, vv), argnums=(0, 1, 2, 3))(
                    rho_s, jnp.asarray(p), l, args[5])
                assert all(np.all(np.isfinite(np.asarray(j))) for j in jac), (p, jac)
    assert np.all(np.asarray(_shading.blinn(rho_s, 1.0, li, n, l, v)) == 0)
    assert np.all(np.asarray(_shading.blinn(rho_s, 1e30, li, n, l, jnp.array([0.0, 0.6, 0.8]))) == 0)


def test_highlight_picks_by_material_id():
    class P:  # the one plan field the helper reads
        highlight = ("phong", "blinn")

    class At:
        rho_s, p = jnp.ones((3, 3)), jnp.full((3,), 5.0)

    from jaxrt._math import V3
    at = At()
    at.rho_s = V3(*(jnp.ones(3),) * 3)
    nn, ll, vv = (V3(*(a[:, k] for k in range(3))) for a in (N, L, V))
    li = V3(*(LI[:, k] for k in range(3)))
    got = highlight(P, jnp.array([0, 1, 1]), at, li, nn, ll, vv).stack()
    ph = _shading.phong(jnp.ones(3), 5.0, LI, N, L, V)
    bl = _shading.blinn(jnp.ones(3), 5.0, LI, N, L, V)
    np.testing.assert_allclose(got, jnp.stack([ph[0], bl[1], bl[2]]), rtol=1e-13)
