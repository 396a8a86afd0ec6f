"""Builds the tutorial notebooks (sources without outputs) from the cell lists below.

    python notebooks/_build.py

Edit the cells here, rebuild, and commit the .ipynb files; CI executes them (tests/test_notebooks.py).
"""

import os

import nbformat as nbf

HERE = os.path.dirname(os.path.abspath(__file__))
SETUP = '''import os
import numpy as np
import matplotlib.pyplot as plt
import jax, jax.numpy as jnp
import jaxrt

# CI runs the notebooks small: JAXRT_NOTEBOOK_WIDTH=64. Interactive default: 160.
W = int(os.environ.get("JAXRT_NOTEBOOK_WIDTH", 160)); H = W * 3 // 4

def show(images, titles, size=3.2):
    """Images side by side, sRGB-encoded for display."""
    fig, axes = plt.subplots(1, len(images), figsize=(size * len(images), size * 0.8))
    for ax, im, t in zip(np.atleast_1d(axes), images, titles):
        im = np.asarray(im)
        srgb = np.where(im <= 0.0031308, 12.92 * im, 1.055 * np.clip(im, 0, 1) ** (1 / 2.4) - 0.055)
        ax.imshow(np.clip(srgb, 0, 1)); ax.set_title(t, fontsize=9); ax.axis("off")
    plt.tight_layout(); plt.show()'''


def nb(name, cells):
    book = nbf.v4.new_notebook()
    book.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    for kind, text in cells:
        book.cells.append(nbf.v4.new_markdown_cell(text) if kind == "md" else nbf.v4.new_code_cell(text))
    nbf.write(book, os.path.join(HERE, name))


def md(t):
    return ("md", t.strip())


def code(t):
    return ("code", t.strip())


SHADING = [
    md("""
# 1. Shading, one term at a time

The empirical ("phenomenological") shading model of image-synthesis courses, built up the way the lecture does:
a blank image, intersections, diffuse, specular highlights, reflections, ambient; then refraction, total
internal reflection and Snell's window, and exact Fresnel against Schlick's approximation.

Every image below is `jaxrt.render` of a scene document; only the materials and lights change."""),
    code(SETUP),
    code('''
def scene(materials, lights=(), ambient=0.0, background=0.0, depth=4, spp=4):
    return jaxrt.scene_from_dict({
        "camera": {"eye": [0, 1, 4], "look_at": [0, 0.5, 0], "up": [0, 1, 0], "fov": 40, "width": W, "height": H},
        "render": {"spp": spp, "max_depth": depth},
        "background": background, "ambient": ambient,
        "materials": materials,
        "shapes": [
            {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
            {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "red"},
            {"type": "sphere", "center": [0.6, 0.5, 0], "radius": 0.5, "material": "blue"},
        ],
        "lights": list(lights),
    })

LIGHT = [{"type": "point", "position": [2, 4, 3], "power": 300}]
steps = {
    "1. blank": scene({"floor": {}, "red": {}, "blue": {}}),
    "2. intersections": scene({"floor": {"rho": 0.7}, "red": {"rho": [0.6, 0.1, 0.1]}, "blue": {"rho": [0.1, 0.2, 0.6]}},
                              ambient=np.pi),
    "3. diffuse": scene({"floor": {"rho": 0.7}, "red": {"rho": [0.6, 0.1, 0.1]}, "blue": {"rho": [0.1, 0.2, 0.6]}}, LIGHT),
    "4. + highlights": scene({"floor": {"rho": 0.7}, "red": {"rho": [0.6, 0.1, 0.1], "rho_s": 0.5, "p": 40},
                              "blue": {"rho": [0.1, 0.2, 0.6], "rho_s": 0.5, "p": 200}}, LIGHT),
    "5. + reflections": scene({"floor": {"rho": 0.7, "rho_r": 0.3}, "red": {"rho": [0.6, 0.1, 0.1], "rho_s": 0.5, "p": 40},
                               "blue": {"rho": [0.1, 0.2, 0.6], "rho_s": 0.5, "p": 200, "rho_r": 0.3}}, LIGHT),
    "6. + ambient": scene({"floor": {"rho": 0.7, "rho_r": 0.3}, "red": {"rho": [0.6, 0.1, 0.1], "rho_s": 0.5, "p": 40},
                           "blue": {"rho": [0.1, 0.2, 0.6], "rho_s": 0.5, "p": 200, "rho_r": 0.3}}, LIGHT, ambient=0.1),
}
images = {k: jaxrt.render(s) for k, s in steps.items()}
show(list(images.values())[:3], list(images)[:3]); show(list(images.values())[3:], list(images)[3:])
for k, im in images.items():
    assert np.isfinite(np.asarray(im)).all()
    print(f"{k:18s} mean radiance {float(jnp.mean(im)):.4f}")'''),
    md("""
## Refraction and total internal reflection

A glass sphere (`rho_r = rho_t = 1`, `eta = 1.5`, exact Fresnel) in front of a checkered wall. Rays entering the
sphere bend by Snell's law `η1 sin θ1 = η2 sin θ2`; inside, rays hitting the surface beyond the critical angle
`asin(1/η)` are totally internally reflected."""),
    code('''
def checker_wall(n=6):
    shapes = []
    for i in range(n):
        for j in range(n):
            shapes.append({"type": "quad", "corner": [-1.5 + 3 * i / n, 3 * j / n - 0.5, -1.5],
                           "edge1": [3 / n, 0, 0], "edge2": [0, 3 / n, 0], "material": "black" if (i + j) % 2 else "white"})
    return shapes

def glass_scene(eta, fresnel="exact", depth=6):
    return jaxrt.scene_from_dict({
        "camera": {"eye": [0, 0.8, 3.5], "look_at": [0, 0.8, 0], "up": [0, 1, 0], "fov": 40, "width": W, "height": H},
        "render": {"spp": 4, "max_depth": depth}, "ambient": 2.0, "background": [0.3, 0.4, 0.6],
        "materials": {"white": {"rho": 0.9}, "black": {"rho": 0.05},
                      "glass": {"rho_r": 1, "rho_t": 1, "eta": eta, "fresnel": fresnel}},
        "shapes": checker_wall() + [{"type": "sphere", "center": [0, 0.8, 0], "radius": 0.7, "material": "glass"}],
    })

ims = [jaxrt.render(glass_scene(e)) for e in (1.0, 1.33, 1.5, 2.4)]
show(ims, ["η = 1 (invisible)", "η = 1.33 (water)", "η = 1.5 (glass)", "η = 2.4 (diamond)"])'''),
    md("""
## Snell's window

Under a flat water surface (η = 1.33) a camera looking up sees the sky only inside a cone of half-angle
`asin(1/1.33) ≈ 48.8°`; outside it, the surface reflects the dark depths totally (the "optical man-hole")."""),
    code('''
eta = 1.33
crit = np.degrees(np.arcsin(1 / eta))
under = jaxrt.scene_from_dict({
    "camera": {"eye": [0, -1, 0], "look_at": [0, 0, 0], "up": [0, 0, 1], "fov": 140, "width": W, "height": W},
    "render": {"spp": 4, "max_depth": 3}, "background": [0.5, 0.7, 1.0],
    "materials": {"water": {"rho_r": 1, "rho_t": 1, "eta": eta}},
    "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "water"}],
})
im = np.asarray(jaxrt.render(under))
# angle from the vertical of each pixel's centre ray
ys, xs = np.mgrid[0:W, 0:W] + 0.5
t = np.tan(np.radians(70))
a, b = (2 * xs / W - 1) * t, (1 - 2 * ys / W) * t
angle = np.degrees(np.arctan(np.hypot(a, b)))
inside = im[angle < crit - 3].mean(axis=0); outside = im[angle > crit + 3].mean(axis=0)
print(f"critical angle {crit:.1f} deg; mean radiance inside the window {inside.round(3)}, outside {outside.round(3)}")
fig, ax = plt.subplots(figsize=(4, 4)); ax.imshow(np.clip(im, 0, 1)); ax.set_title("Snell's window (looking up)")
ax.contour(angle, levels=[crit], colors="r", linewidths=0.8); ax.axis("off"); plt.show()'''),
    md("""
## Exact Fresnel against Schlick

`jaxrt.optics.fresnel_exact` is the unpolarized dielectric reflectance; `fresnel_schlick` is Schlick's
`R0 + (1 - R0)(1 - cos θ)^5` with the cosine on the optically thinner side. Going from the denser side, both
reach 1 at the critical angle."""),
    code('''
theta = np.linspace(0, 90, 500)
cos = jnp.cos(jnp.radians(theta))
fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
for eta in (1.33, 1.5):
    for i, (e1, e2, where) in enumerate(((1.0, eta, "from air"), (eta, 1.0, "from inside"))):
        ax[i].plot(theta, jaxrt.optics.fresnel_exact(cos, e1, e2), label=f"exact, η = {eta}")
        ax[i].plot(theta, jaxrt.optics.fresnel_schlick(cos, e1, e2), "--", label=f"Schlick, η = {eta}")
        ax[i].set_title(f"reflectance {where}"); ax[i].set_xlabel("angle of incidence θ1 (degrees)")
        ax[i].set_ylabel("F"); ax[i].legend(fontsize=8); ax[i].grid(alpha=0.3)
plt.tight_layout(); plt.show()
brewster = np.arctan(1.5)
print("F at normal incidence, eta 1.5:", float(jaxrt.optics.fresnel_exact(1.0, 1.0, 1.5)), "(expected 0.04)")
exact, schlick = jaxrt.render(glass_scene(1.5, "exact")), jaxrt.render(glass_scene(1.5, "schlick"))
show([exact, schlick, 10 * jnp.abs(exact - schlick)], ["exact Fresnel", "Schlick", "10 x |difference|"])
print("largest pixel difference exact vs Schlick:", float(jnp.max(jnp.abs(exact - schlick))))'''),
]

GRADIENTS = [
    md("""
# 2. Gradients

`jaxrt.render` is one differentiable JAX function of every material parameter. This notebook shows what the
derivative of an image with respect to ρ, ρ_s, p and η looks like, checks it against finite differences, and
looks at the extremes: huge Phong exponents, η near 1 and the critical angle."""),
    code(SETUP + '''
jax.config.update("jax_enable_x64", True)  # float64 for gradient checks'''),
    code('''
doc = {
    "camera": {"eye": [0, 1, 4], "look_at": [0, 0.5, 0], "up": [0, 1, 0], "fov": 40, "width": W, "height": H},
    "render": {"spp": 1, "max_depth": 4}, "background": [0.2, 0.3, 0.5], "ambient": 0.05,
    "materials": {"floor": {"rho": 0.7}, "plastic": {"rho": [0.6, 0.1, 0.1], "rho_s": 0.5, "p": 40},
                  "glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5}},
    "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
               {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "plastic"},
               {"type": "sphere", "center": [0.6, 0.5, 0], "radius": 0.5, "material": "glass"}],
    "lights": [{"type": "point", "position": [2, 4, 3], "power": 300}],
}
scene = jaxrt.scene_from_dict(doc)
params = {k: v for k, v in jaxrt.parameters(scene).items() if k in ("plastic.rho", "plastic.rho_s", "plastic.p", "glass.eta")}
image = jaxrt.render(scene, params)
# derivative images: one forward-mode Jacobian-vector product per parameter (direction = all channels together)
def d_image(name):
    tangent = {k: jnp.zeros_like(v) for k, v in params.items()}
    tangent[name] = jnp.ones_like(params[name])
    return jax.jvp(lambda p: jaxrt.render(scene, p), (params,), (tangent,))[1]

grads = {k: d_image(k) for k in params}
fig, axes = plt.subplots(1, 5, figsize=(16, 2.8))
axes[0].imshow(np.clip(np.asarray(image), 0, 1)); axes[0].set_title("image"); axes[0].axis("off")
for ax, (k, g) in zip(axes[1:], grads.items()):
    g = np.asarray(g).sum(-1); m = np.abs(g).max() or 1.0
    im = ax.imshow(g, cmap="RdBu_r", vmin=-m, vmax=m); ax.set_title(f"∂ image / ∂ {k}"); ax.axis("off")
    plt.colorbar(im, ax=ax, fraction=0.04)
plt.tight_layout(); plt.show()'''),
    md("""
## Checked against finite differences

`jax.test_util.check_grads` compares forward and reverse mode with central differences (float64). For the loss
of a render against a target, the smooth parameters agree to many digits."""),
    code('''
from jax.test_util import check_grads
target = jaxrt.render(scene, {"plastic.rho": jnp.array([0.5, 0.2, 0.1]), "plastic.rho_s": 0.3, "plastic.p": 60.0})
def loss(rho, rho_s, p):
    img = jaxrt.render(scene, {"plastic.rho": rho, "plastic.rho_s": rho_s, "plastic.p": p})
    return jnp.sum((img - target) ** 2)
args = (params["plastic.rho"], params["plastic.rho_s"], params["plastic.p"])
check_grads(loss, args, order=1, modes=("fwd", "rev"), eps=1e-4)
g = jax.grad(loss, argnums=(0, 1, 2))(*args)
for name, gi, k in zip(("rho", "rho_s", "p"), g, range(3)):
    h = 1e-5
    up = list(args); dn = list(args); up[k] = up[k] + h; dn[k] = dn[k] - h
    fd = (loss(*up) - loss(*dn)) / (2 * h)
    print(f"d loss / d {name:6s}: AD {float(jnp.sum(gi)):+.8f}   central FD (all channels) {float(fd):+.8f}")'''),
    md("""
## The extremes

No NaN or inf anywhere in the valid range: `max(0, v·r)^p` for huge `p` (its derivative in `p` involves `log`),
η exactly 1 (the glass vanishes) and rays at the critical angle, where the refracted ray disappears."""),
    code('''
def finite_grads(overrides):
    g = jax.grad(lambda p: jnp.sum(jaxrt.render(scene, p) ** 2))(overrides)
    return all(bool(jnp.all(jnp.isfinite(v))) for v in g.values()), g

for p in (0.5, 1.0, 100.0, 1e4):
    ok, g = finite_grads({"plastic.p": jnp.asarray(p), "plastic.rho_s": jnp.asarray(0.5)})
    print(f"p = {p:8g}: finite {ok}, d/dp = {float(g['plastic.p']):+.3e}")
for eta in (1.0, 1.0 + 1e-6, 1.5, 4.0):
    ok, g = finite_grads({"glass.eta": jnp.asarray(eta)})
    print(f"eta = {eta:<10g}: finite {ok}, d/deta = {float(g['glass.eta']):+.3e}")
# the Fresnel reflectance and its derivative across the critical angle, from inside glass
crit = np.arcsin(1 / 1.5)
cos = jnp.cos(jnp.linspace(crit - 0.05, crit + 0.05, 401))
F = jaxrt.optics.fresnel_exact(cos, 1.5, 1.0)
dF = jax.vmap(jax.grad(lambda c: jaxrt.optics.fresnel_exact(c, 1.5, 1.0)))(cos)
fig, ax = plt.subplots(1, 2, figsize=(9, 3))
x = np.degrees(np.arccos(np.asarray(cos)))
ax[0].plot(x, F); ax[0].axvline(np.degrees(crit), color="r", lw=0.8); ax[0].set_xlabel("θ1 (degrees)"); ax[0].set_ylabel("F")
ax[1].plot(x, dF); ax[1].axvline(np.degrees(crit), color="r", lw=0.8); ax[1].set_xlabel("θ1 (degrees)"); ax[1].set_ylabel("dF / d cos θ1")
plt.tight_layout(); plt.show()
print("all finite:", bool(jnp.all(jnp.isfinite(F)) and jnp.all(jnp.isfinite(dF))))'''),
    md("""
## What AD of point samples misses

Plain AD differentiates each sample's path: it sees the smooth change of what a sample hits, not edges sliding
across pixels as η bends the rays. For η this is most of the signal on a high-contrast background; the η
derivative with edge terms is described in the README (the `edge_grad` option of `render`)."""),
]


if __name__ == "__main__":
    nb("01_shading.ipynb", SHADING)
    nb("02_gradients.ipynb", GRADIENTS)
