"""Regression test for the XLA:CPU YNNPACK fusion miscompile of jaxlib 0.10.2 (see pyproject.toml):
a ratio of two last-axis reductions, at a shape where the bad version is wrong on half its rows."""

import jax
import jax.numpy as jnp
import numpy as np


def test_ratio_of_reductions_is_computed_correctly():
    rng = np.random.default_rng(0)
    x, y = (rng.uniform(1, 2, (1024, 64, 3)).astype(np.float32) for _ in range(2))
    a, b = (rng.uniform(1, 2, (64, 3)).astype(np.float32) for _ in range(2))
    f = lambda x, y, a, b: (a[None] * x).sum(-1) / (b[None] * y).sum(-1)
    with jax.enable_x64(False):
        got = np.asarray(jax.jit(f)(x, y, a, b))
    want = f(x, y, a, b)
    bad = np.abs(got - want) > 1e-5 * np.abs(want)
    assert not bad.any(), f"{int(bad.sum())} of {bad.size} wrong (jax {jax.__version__}): the YNNPACK fusion bug is back"
