"""``jaxrt._linearize``: reverse mode through ``lax.cond`` with the conditional's operand residuals
forwarded. The same values and derivatives as JAX's own rule, to the bit; fewer residuals stacked
by an enclosing scan; higher orders, ``vmap`` both ways; the rule swapped only while active."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxrt
from jaxrt import _linearize as L
from jax._src.interpreters import ad
from jax._src.lax.control_flow import conditionals as C

pytestmark = pytest.mark.skipif(L._internals() is None, reason="this JAX's cond internals differ: the rule is off")


def chunks(p, xs):
    """A scan over chunks whose live ones (positive sum) run a nonlinear branch of the
    operands and the parameters, the others a cheap one, as ``jaxrt._integrator._chunked`` does."""

    def live(acc, x, p):
        y = jnp.sin(x * p[0]) * jnp.exp(-x * p[1]) + x * x * p[2]
        return acc + jnp.sum(y * y), y * p[0]

    def skip(acc, x, p):
        return acc, jnp.zeros_like(x)

    def step(acc, x):
        return jax.lax.cond(jnp.sum(x) > 0, live, skip, acc, x, p)

    acc, ys = jax.lax.scan(step, jnp.zeros((), xs.dtype), xs)
    return acc + jnp.sum(ys * ys)


P = jnp.asarray([1.3, 0.4, -0.7])
XS = jnp.asarray(np.random.default_rng(0).normal(size=(6, 5)) + np.array([1, -3, 1, 1, -3, 1])[:, None])


def with_rule(fn, on):
    if not on:
        return fn()
    with L.forwarding_operands():
        return fn()


def test_the_same_values_and_gradients_to_the_bit():
    for f in (jax.value_and_grad(chunks), jax.value_and_grad(chunks, argnums=1), jax.jacrev(chunks)):
        a = with_rule(lambda: jax.jit(f)(P, XS), False)
        b = with_rule(lambda: jax.jit(f)(P, XS), True)
        for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


def test_an_enclosing_scan_stacks_fewer_residuals():
    """The conditional's operands (each chunk, the parameters) are forwarded, not returned by
    the primal conditional: the scan stacks fewer arrays for the backward pass."""

    def stacked(on):
        jaxpr = with_rule(lambda: jax.make_jaxpr(jax.grad(chunks))(P, XS), on)
        scans = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"]
        primal = scans[0]  # the forward scan: its stacked outputs are the residuals (and ys)
        return sum(1 for v in primal.outvars if v.aval.ndim and v.aval.shape[0] == XS.shape[0])

    assert stacked(True) < stacked(False)


def test_gradients_in_both_modes_to_second_order_under_the_rule():
    with L.forwarding_operands():
        check_grads(chunks, (P, XS), order=2, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)
        batched = lambda p, xs: jnp.sum(jax.vmap(chunks, in_axes=(None, 0))(p, jnp.stack([xs, -xs, 2 * xs])))
        check_grads(batched, (P, XS), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)
        g = jax.vmap(jax.grad(chunks), in_axes=(0, None))(jnp.stack([P, 2 * P]), XS)
    want = jax.vmap(jax.grad(chunks), in_axes=(0, None))(jnp.stack([P, 2 * P]), XS)
    np.testing.assert_allclose(np.asarray(g), np.asarray(want), rtol=1e-12)


def test_the_rule_is_swapped_only_while_active_and_nests():
    jax_rule = ad.primitive_linearizations[C.cond_p]
    with L.forwarding_operands() as on:
        assert on and ad.primitive_linearizations[C.cond_p] is not jax_rule
        with L.forwarding_operands():
            inner = ad.primitive_linearizations[C.cond_p]
        assert ad.primitive_linearizations[C.cond_p] is inner
    assert ad.primitive_linearizations[C.cond_p] is jax_rule
    with pytest.raises(ZeroDivisionError):
        with L.forwarding_operands():
            1 / 0
    assert ad.primitive_linearizations[C.cond_p] is jax_rule


@pytest.mark.slow  # two gradient programs of a glass scene (90 s)
def test_render_gradients_are_the_same_with_and_without_the_rule(monkeypatch):
    """The glass scene (mirror and glass: chunked levels, refraction bending the rays) at a small
    size: value and gradient w.r.t. reflectances and ``eta`` bitwise equal to JAX's own rule."""
    import json
    import os

    doc = json.load(open(os.path.join(os.path.dirname(jaxrt.__file__), "scenes", "glass.json")))
    doc["camera"].update(width=24, height=24)
    doc["render"].update(spp=1, max_depth=3)
    scene = jaxrt.scene_from_dict(doc)
    keys = ("mirror.rho_r", "glass.rho_t", "glass.eta")
    p0 = {k: jnp.asarray(scene.params[k]) for k in keys}
    loss = jax.jit(jax.value_and_grad(lambda p: jnp.mean(jaxrt.render(scene, p) ** 2)))
    on = loss(p0)
    jax.clear_caches()
    monkeypatch.setattr(L, "_internals", lambda: None)  # the rule off: JAX's own
    off = loss(p0)
    assert float(on[0]) == float(off[0])
    for k in keys:
        np.testing.assert_array_equal(np.asarray(on[1][k]), np.asarray(off[1][k]))
    assert all(np.isfinite(np.asarray(on[1][k])).all() for k in keys)
