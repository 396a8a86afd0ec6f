"""The one-pass render of the bundled scene (160x120, spp 4, float64): a value and a four-tangent
Jacobian in plastic.rho, rho_s, p and glass.eta, compile and median of 7 steady calls, printed as
JSON. Run it from two checkouts in alternating processes to compare them:

    for r in 1 2; do for c in BEFORE AFTER; do PYTHONPATH=$c python benchmarks/bench_one_pass.py; done; done
"""
import time, json, numpy as np, jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
import jaxrt
doc = json.load(open("jaxrt/scenes/default.json")); doc["camera"].update(width=160, height=120)
sc = jaxrt.scene_from_dict(doc, base_dir="jaxrt/scenes")
paths = ["plastic.rho", "plastic.rho_s", "plastic.p", "glass.eta"]
base = {p: jnp.asarray(sc.params[p]) for p in paths}
x0 = jnp.concatenate([jnp.ravel(base[p]) for p in paths])
def unflat(x):
    out, o = {}, 0
    for p in paths:
        n = np.size(base[p]); out[p] = x[o:o+n].reshape(np.shape(base[p])); o += n
    return out
f = jax.jit(lambda x: jaxrt.render(sc, unflat(x)))
G = jnp.eye(x0.size)[:4]
j = jax.jit(lambda x: jax.vmap(lambda t: jax.jvp(lambda x: jaxrt.render(sc, unflat(x)), (x,), (t,))[1])(G))
out = {}
for name, fn in (("value", f), ("jacobian4", j)):
    t = time.perf_counter(); jax.block_until_ready(fn(x0)); c = time.perf_counter() - t
    ts = []
    for _ in range(7):
        t = time.perf_counter(); jax.block_until_ready(fn(x0)); ts.append(time.perf_counter() - t)
    out[name] = (round(c, 1), round(1e3 * float(np.median(ts)), 1))
print(json.dumps(out))
