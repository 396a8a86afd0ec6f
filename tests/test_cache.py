"""``jaxrt.Stored``: programs kept on disk between processes (``jax.export``), and what happens
when they cannot be."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrt
from jaxrt import _cache


@pytest.fixture
def folder(tmp_path, monkeypatch):
    """The folder of stored programs, as :func:`jaxrt.enable_cache` would set it (without
    changing this process's XLA cache)."""
    path = tmp_path / "exported"
    monkeypatch.setattr(_cache, "_exported_dir", str(path))
    monkeypatch.delenv("JAXRT_NO_CACHE", raising=False)
    return path


def _f(x, y):
    return jnp.sin(x) * y.sum(), {"twice": 2 * x}


def test_stored_program_is_exported_then_loaded_with_equal_results(folder):
    x, y = np.linspace(0, 1, 5), np.ones((2, 3))
    want = jax.jit(_f)(x, y)
    with jaxrt.CompileCounter() as c:
        got = jaxrt.Stored(jax.jit(_f), "f", "key-1")(x, y)
    assert c.exported == 1 and c.loaded == 0
    assert [p.name for p in folder.iterdir()] and all(p.suffix == ".jaxexport" for p in folder.iterdir())
    jax.tree.map(np.testing.assert_array_equal, got, want)

    with jaxrt.CompileCounter() as c:  # a new Stored, as in a new process: read, not traced
        fresh = jaxrt.Stored(jax.jit(_f), "f", "key-1")
        got = fresh(x, y)
        again = fresh(x + 1, y)  # same shapes: the same program
    assert c.loaded == 1 and c.exported == 0 and c.trace_s < 0.5
    jax.tree.map(np.testing.assert_array_equal, got, want)
    np.testing.assert_array_equal(again[0], jax.jit(_f)(x + 1, y)[0])

    with jaxrt.CompileCounter() as c:  # another key, other shapes: other programs
        jaxrt.Stored(jax.jit(_f), "f", "key-2")(x, y)
        jaxrt.Stored(jax.jit(_f), "f", "key-1")(x[:3], y)
    assert c.exported == 2 and len(list(folder.iterdir())) == 3


def test_a_damaged_file_is_exported_again(folder):
    x, y = np.arange(4.0), np.ones(2)
    jaxrt.Stored(jax.jit(_f), "f", "k")(x, y)
    (path,) = folder.iterdir()
    path.write_bytes(b"not a program")
    with jaxrt.CompileCounter() as c:
        got = jaxrt.Stored(jax.jit(_f), "f", "k")(x, y)
    assert c.exported == 1 and c.loaded == 0
    np.testing.assert_array_equal(got[0], jax.jit(_f)(x, y)[0])
    assert path.read_bytes() != b"not a program"


def test_a_program_with_a_host_callback_runs_as_it_is(folder):
    def g(x):
        return jax.pure_callback(lambda a: np.asarray(a) * 3, jax.ShapeDtypeStruct(x.shape, x.dtype), x) + 1

    x = np.arange(3.0)
    with jaxrt.CompileCounter() as c:
        got = jaxrt.Stored(jax.jit(g), "g", "k")(x)
    np.testing.assert_array_equal(got, 3 * x + 1)
    assert c.exported == c.loaded == 0 and not (folder.exists() and os.listdir(folder))


def test_without_the_cache_nothing_is_written(tmp_path, monkeypatch):
    monkeypatch.setattr(_cache, "_exported_dir", None)
    with jaxrt.CompileCounter() as c:
        got = jaxrt.Stored(jax.jit(_f), "f", "k")(np.ones(2), np.ones(2))
    assert c.exported == c.loaded == 0
    np.testing.assert_array_equal(got[0], jax.jit(_f)(np.ones(2), np.ones(2))[0])
    monkeypatch.setattr(_cache, "_exported_dir", str(tmp_path / "e"))
    monkeypatch.setenv("JAXRT_NO_CACHE", "1")
    jaxrt.Stored(jax.jit(_f), "f", "k")(np.ones(2), np.ones(2))
    assert not (tmp_path / "e").exists()


def test_the_key_holds_the_source_and_the_configuration(folder, monkeypatch):
    """A stored program is never used by other code or another configuration: the file name's
    digest holds jaxrt's source digest and the flags that change a trace."""
    x, y = np.ones(2), np.ones(2)
    jaxrt.Stored(jax.jit(_f), "f", "k")(x, y)
    monkeypatch.setenv("JAXRT_PLAIN", "1")
    with jaxrt.CompileCounter() as c:
        jaxrt.Stored(jax.jit(_f), "f", "k")(x, y)
    assert c.exported == 1 and len(list(folder.iterdir())) == 2
    _cache.source_hash.cache_clear()
    monkeypatch.setattr(_cache, "source_hash", lambda *p: "other source")
    with jaxrt.CompileCounter() as c:
        jaxrt.Stored(jax.jit(_f), "f", "k")(x, y)
    assert c.exported == 1 and len(list(folder.iterdir())) == 3


def test_python_scalars_and_arrays_share_one_compiled_program(folder):
    """A float, a NumPy scalar and a weak-typed JAX scalar in the same slot, and an argument
    that an earlier call placed on the device (committed) or not, are one program: one
    export, one XLA compile."""
    f = jax.jit(lambda x, mu: x * mu)
    stored = jaxrt.Stored(f, "scaled", "k")
    x = np.arange(3.0)
    with jaxrt.CompileCounter() as c:
        outs = [stored(x, mu) for mu in (2.0, np.float64(3.0), jnp.asarray(4.0) * 1.0)]
        again = stored(outs[0], 1.0)  # a result of the program itself: committed
    np.testing.assert_array_equal(again, x * 2.0)
    assert c.exported == 1
    assert [n for n, _ in c.programs].count("jit(call)") == 1, c.programs
    for out, mu in zip(outs, (2.0, 3.0, 4.0)):
        np.testing.assert_array_equal(out, x * mu)


def test_called_inside_a_trace_it_is_the_function_itself(folder):
    """A solver that jit-compiles its loss (optimistix's L-BFGS in a texture fit) calls the
    stored program with tracers: it is the function itself there, in value and derivative
    (regression: with the cache on, as every command-line tool has it, such a fit raised a
    ConcretizationTypeError)."""
    stored = jaxrt.Stored(jax.jit(_f), "f", "k")
    x, y = np.linspace(0, 1, 5), np.ones((2, 3))
    loss = lambda x: jnp.sum(stored(x, y)[0] ** 2)
    with jaxrt.CompileCounter() as c:
        value, grad = jax.jit(jax.value_and_grad(loss))(x)
    assert c.exported == 0 and not (folder.exists() and any(folder.iterdir()))  # nothing exported inside
    want_value, want_grad = jax.value_and_grad(lambda x: jnp.sum(_f(x, y)[0] ** 2))(x)
    np.testing.assert_allclose(value, want_value, rtol=1e-12)
    np.testing.assert_allclose(grad, want_grad, rtol=1e-12)
    np.testing.assert_array_equal(stored(x, y)[0], jax.jit(_f)(x, y)[0])  # outside a trace: exported as before
    assert len(list(folder.iterdir())) == 1
