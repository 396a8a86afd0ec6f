"""Run in its own process with XLA_FLAGS=--xla_force_host_platform_device_count=4 (set before jax
is imported): sharded, tiled and batched renders, gradients and a jacobian equal the
single-device results to rounding. Prints one line per check; exits non-zero on failure."""

import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

import jaxrt

jax.config.update("jax_enable_x64", True)
assert jax.device_count() == 4, f"expected 4 forced host devices, got {jax.device_count()}"

root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
doc = json.load(open(os.path.join(root, "jaxrt", "scenes", "default.json")))
doc["camera"].update(width=20, height=15)  # 15 rows: not a multiple of 4 devices, nor of the tile
doc["render"]["max_depth"] = 2  # the glass's reflection and refraction, one bounce each: the programs compile faster
scene = jaxrt.scene_from_dict(doc)
mesh = jax.make_mesh((4,), ("rows",))
failures = []


def check(name, got, want, tol=1e-10):
    got, want = np.asarray(got), np.asarray(want)
    err = float(np.max(np.abs(got - want))) if got.shape == want.shape else np.inf
    ok = got.shape == want.shape and err <= tol * max(1.0, float(np.max(np.abs(want))))
    print(f"{'ok  ' if ok else 'FAIL'} {name}: max abs difference {err:.3g}")
    if not ok:
        failures.append(name)


for branching in ("wavefront", "sample"):
    kw = dict(spp=4, sampler="random", max_depth=2, branching=branching, seed=3)
    ref = jaxrt.render(scene, **kw)
    check(f"sharded render ({branching})", jaxrt.render(scene, mesh=mesh, **kw), ref)
    if branching == "sample":  # the wavefront's tiles: tests/test_scale_out.py::test_tiles_in_process
        check(f"tiled render ({branching}, tile 4)", jaxrt.render(scene, tile=4, **kw), ref)

# the gradients at max_depth 1 (one bounce of each kind, no loop over levels): the sharding and
# the tiles of a differentiated render are what is checked, and its programs compile in less time
loss = lambda p, **kw: jnp.sum(jaxrt.render(scene, p, spp=1, max_depth=1, **kw) ** 2)
p0 = {"glass.eta": jnp.asarray(1.45), "plastic.rho": jnp.asarray([0.5, 0.2, 0.1]), "plastic.p": jnp.asarray(30.0)}
g_ref = jax.grad(loss)(p0)
for name, kw in (("sharded", dict(mesh=mesh)), ("tiled", dict(tile=4))):
    g = jax.grad(lambda p: loss(p, **kw))(p0)
    check(f"{name} grad", jnp.concatenate([jnp.ravel(g[k]) for k in p0]),
          jnp.concatenate([jnp.ravel(g_ref[k]) for k in p0]), 1e-9)
j = jax.jacfwd(lambda p: loss(p, mesh=mesh))(p0)
check("sharded jacfwd glass.eta", j["glass.eta"], g_ref["glass.eta"], 1e-9)

views = []
for x in (0.0, 0.4, 0.8):
    d = json.loads(json.dumps(doc))
    d["camera"]["eye"] = [x, 1, 4]
    views.append(jaxrt.scene_from_dict(d))
ref = np.stack([np.asarray(jaxrt.render(v, spp=1)) for v in views])
# unsharded batched views: tests/test_scale_out.py::test_views_whose_derived_epsilon_differs_render_as_one_batch
check("batched views sharded (3 views on 4 devices)", jaxrt.render_batch(views, spp=1, mesh=mesh), ref)
etas = jnp.asarray([1.2, 1.5, 1.8, 2.1, 2.4])
check("batched params", jaxrt.render_batch(scene, {"glass.eta": etas}, spp=1),
      np.stack([np.asarray(jaxrt.render(scene, {"glass.eta": e}, spp=1)) for e in etas]))
mv = lambda e, **kw: jnp.sum(jaxrt.render_batch(views, {"glass.eta": e}, spp=1, max_depth=1, **kw) ** 2)
check("multi-view grad, views sharded", jax.grad(lambda e: mv(e, mesh=mesh))(1.5), jax.grad(mv)(1.5), 1e-9)

# a textured scene (issue 25): the texture's lookups and its gradient split over the devices too
tex_doc = {"camera": {"eye": [0, 2, 2.5], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 50, "width": 20, "height": 15},
           "render": {"spp": 1, "max_depth": 2}, "ambient": 0.3,
           "materials": {"wood": {"rho": {"texture": {"width": 5, "height": 4, "value": 0.5}}}, "mirror": {"rho_r": 0.8}},
           "shapes": [{"type": "quad", "corner": [-1.5, 0, 1], "edge1": [3, 0, 0], "edge2": [0, 0, -2], "material": "wood"},
                      {"type": "sphere", "center": [0.4, 0.4, 0], "radius": 0.4, "material": "mirror"}],
           "lights": [{"type": "point", "position": [0, 3, 1], "power": 60}]}
tex_scene = jaxrt.scene_from_dict(tex_doc)
texels = jnp.asarray(np.random.default_rng(0).uniform(0.1, 0.9, (4, 5, 3)))
check("sharded textured render", jaxrt.render(tex_scene, {"wood.rho": texels}, mesh=mesh),
      jaxrt.render(tex_scene, {"wood.rho": texels}))
tex_loss = lambda t, **kw: jnp.sum(jaxrt.render(tex_scene, {"wood.rho": t}, **kw) ** 2)
check("sharded texel gradient", jax.grad(lambda t: tex_loss(t, mesh=mesh))(texels), jax.grad(tex_loss)(texels), 1e-9)

# compiled once: rendering again (other parameter values, another seed) reuses the sharded and
# batched programs instead of tracing and compiling them anew (regression: each call compiled)
from jaxrt import _render  # noqa: E402

before = (_render._sharded_program.cache_info().misses, _render._batch_program.cache_info().misses)
with jax.log_compiles(False):
    jaxrt.render(scene, {"glass.eta": jnp.asarray(1.6)}, mesh=mesh, spp=4, sampler="random", max_depth=2, seed=5)
    jaxrt.render_batch(views, {"glass.eta": 1.7}, spp=1, mesh=mesh)
after = (_render._sharded_program.cache_info().misses, _render._batch_program.cache_info().misses)
check("sharded and batched programs reused", np.asarray(after), np.asarray(before), 0)

sys.exit(1 if failures else 0)
