"""Builds the tutorial notebooks (sources without outputs) from the cell lists below.

    python notebooks/_build.py

Edit the cells here, rebuild, and commit the .ipynb files (they are written without outputs);
CI executes them (tests/test_notebooks.py, at JAXRT_NOTEBOOK_WIDTH=32).

Every distinct render program costs seconds to compile, so each notebook keeps their number
small: one scene per topic, variations passed as parameter values (a parameter named in
``params`` keeps its term in the program even at 0) rather than as new scenes or settings.
"""

import os

import nbformat as nbf

HERE = os.path.dirname(os.path.abspath(__file__))
SETUP = '''import os, time
import numpy as np
import matplotlib.pyplot as plt
import jax, jax.numpy as jnp
import jaxrt

jaxrt.enable_cache()  # compiled programs persist on disk: a second run compiles nothing (jaxrt.cache_dir())

# CI runs the notebooks small: JAXRT_NOTEBOOK_WIDTH=32. Interactive default: 160.
W = int(os.environ.get("JAXRT_NOTEBOOK_WIDTH", 160)); H = W * 3 // 4

def srgb(im):
    """Linear radiance -> sRGB-encoded [0, 1], for display only."""
    im = np.clip(np.asarray(im, np.float64), 0, 1)
    return np.where(im <= 0.0031308, 12.92 * im, 1.055 * im ** (1 / 2.4) - 0.055)

def show(images, titles, size=3.2):
    """Images side by side, sRGB-encoded for display."""
    fig, axes = plt.subplots(1, len(images), figsize=(size * len(images), size * 0.8))
    for ax, im, t in zip(np.atleast_1d(axes), images, titles):
        ax.imshow(srgb(im)); ax.set_title(t, fontsize=9); ax.axis("off")
    plt.tight_layout(); plt.show()'''


def notebook(cells) -> nbf.NotebookNode:
    """A notebook without outputs from ``(kind, text)`` cells."""
    book = nbf.v4.new_notebook()
    book.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    book.metadata["language_info"] = {"name": "python"}
    for i, (kind, text) in enumerate(cells):
        cell = nbf.v4.new_markdown_cell(text) if kind == "md" else nbf.v4.new_code_cell(text)
        cell["id"] = f"cell-{i:02d}"  # stable ids: rebuilding unchanged cells changes no byte
        book.cells.append(cell)
    nbf.validate(book)
    return book


def md(t):
    return ("md", t.strip())


def code(t):
    return ("code", t.strip())


# ============================================================================= 1. shading

SHADING = [
    md("""
# 1. Shading, one term at a time

The empirical ("phenomenological") shading model of image-synthesis courses, built up the way the lecture does:
the rays that miss, intersections, diffuse, specular highlights, reflections, ambient; then refraction, total
internal reflection and Snell's window, and exact Fresnel against Schlick's approximation.

At a hit point (`n` the normal, `v` toward the eye, `l` toward a light, `r_l` the mirrored `l`):

    L = (ρ/π) k_a + Σ (ρ/π) L_i V max(0, n·l) + Σ ρ_s L_i V max(0, v·r_l)^p + w_r trace(r) + w_t trace(t)

Every image below is `jaxrt.render` of a scene document; only parameter values change."""),
    code(SETUP),
    md("""
## The terms one by one

One scene, rendered six times with some parameters set to 0. Every parameter named in `params` keeps its term
in the compiled program even at value 0, so all six images come from **one** compiled program: the first call
compiles (seconds), the others take milliseconds."""),
    code('''
scene = jaxrt.scene_from_dict({
    "camera": {"eye": [0, 1, 4], "look_at": [0, 0.5, 0], "up": [0, 1, 0], "fov": 40, "width": W, "height": H},
    "render": {"spp": 4, "max_depth": 4},
    "materials": {"floor": {}, "red": {}, "blue": {}},
    "shapes": [
        {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
        {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "red"},
        {"type": "sphere", "center": [0.6, 0.5, 0], "radius": 0.5, "material": "blue"},
    ],
    "lights": [{"type": "point", "position": [2, 4, 3], "power": 300}],
})
full = {"background": [0.25, 0.35, 0.5], "ambient": 0.1, "lights[0].power": 300.0,
        "floor.rho": 0.7, "floor.rho_r": 0.3,
        "red.rho": [0.6, 0.1, 0.1], "red.rho_s": 0.5, "red.p": 40.0,
        "blue.rho": [0.1, 0.2, 0.6], "blue.rho_s": 0.5, "blue.p": 200.0, "blue.rho_r": 0.3}
off = lambda *names: {k: 0.0 for k in names}
RHO, SPEC, MIRROR = ("floor.rho", "red.rho", "blue.rho"), ("red.rho_s", "blue.rho_s"), ("floor.rho_r", "blue.rho_r")
steps = {
    "1. rays that miss: background": off(*RHO, *SPEC, *MIRROR, "ambient", "lights[0].power"),
    "2. intersections: flat colour ρ": {**off(*SPEC, *MIRROR, "lights[0].power"), "ambient": np.pi},
    "3. + diffuse (Lambert), shadows": off(*SPEC, *MIRROR, "ambient"),
    "4. + Phong highlights": off(*MIRROR, "ambient"),
    "5. + mirror reflections": off("ambient"),
    "6. + ambient": {},
}
images = {}
for k, changes in steps.items():
    t0 = time.perf_counter()
    images[k] = np.asarray(jaxrt.render(scene, {**full, **changes}))
    print(f"{k:34s} mean radiance {images[k].mean():.4f}   {time.perf_counter() - t0:6.2f} s")
    assert np.isfinite(images[k]).all()
show(list(images.values())[:3], list(images)[:3]); show(list(images.values())[3:], list(images)[3:])'''),
    md("""
Step 2 uses `k_a = π`, so the ambient term is exactly `ρ`: a flat colour per object, what the first ray tracer
of the lecture draws. In step 3 the point light falls off as `1/r²` and the shadows are hard (visibility `V` is
0 or 1). The red sphere's highlight (`p = 40`) is broad, the blue one's (`p = 200`) small. The floor and the
blue sphere mirror 30%: the floor shows the spheres upside down, and the sky near the horizon.

## Refraction and total internal reflection

A glass sphere (`rho_r = rho_t = 1`, exact Fresnel) just in front of a checkered wall, for four indices of
refraction (one compiled program again: `eta` is a value). Rays entering the sphere bend by Snell's law
`η1 sin θ1 = η2 sin θ2`; inside, rays meeting the surface beyond the critical angle `asin(1/η)` are totally
internally reflected. A ball lens focuses at `η R / (2 (η - 1))` from its centre: beyond the wall for water and
glass (an upright, magnified image of the checks), before it for diamond (an inverted one, ringed by total
internal reflection)."""),
    code('''
def checker_wall(n=10, size=3.0, z=-0.9):
    return [{"type": "quad", "corner": [size * (i / n - 0.5), 0.8 + size * (j / n - 0.5), z],
             "edge1": [size / n, 0, 0], "edge2": [0, size / n, 0], "material": "black" if (i + j) % 2 else "white"}
            for i in range(n) for j in range(n)]

def glass_scene(sphere="glass"):
    """The wall and a glass sphere; the scene holds an exact and a Schlick glass, the sphere wears `sphere`."""
    return jaxrt.scene_from_dict({
        "camera": {"eye": [0, 0.8, 3.5], "look_at": [0, 0.8, 0], "up": [0, 1, 0], "fov": 40, "width": W, "height": H},
        "render": {"spp": 4, "max_depth": 6}, "ambient": 2.0, "background": [0.3, 0.4, 0.6],
        "materials": {"white": {"rho": 0.9}, "black": {"rho": 0.05},
                      "glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5, "fresnel": "exact"},
                      "glass_schlick": {"rho_r": 1, "rho_t": 1, "eta": 1.5, "fresnel": "schlick"}},
        "shapes": checker_wall() + [{"type": "sphere", "center": [0, 0.8, 0], "radius": 0.7, "material": sphere}],
    })

glass = glass_scene()
etas = {1.0: "η = 1 (invisible)", 1.33: "η = 1.33 (water)", 1.5: "η = 1.5 (glass)", 2.4: "η = 2.4 (diamond)"}
ims = {e: np.asarray(jaxrt.render(glass, {"glass.eta": e})) for e in etas}
show(list(ims.values()), list(etas.values()))
for e in etas:
    print(f"eta {e:4}: focus {e * 0.7 / (2 * (e - 1)) if e > 1 else float('inf'):.2f} from the centre "
          f"(the wall is 0.90 behind it)")'''),
    md("""
## Snell's window

Under a flat water surface (η = 1.33) a camera looking straight up sees the sky only inside a cone of half-angle
`asin(1/1.33) ≈ 48.8°`. Outside it the surface reflects totally: it mirrors the sandy bottom, whose radiance is
exactly its ambient term `(ρ/π) k_a`. The red circle is the predicted edge of the window."""),
    code('''
eta = 1.33
crit = np.degrees(np.arcsin(1 / eta))
sand = np.array([0.15, 0.3, 0.25])
under = jaxrt.scene_from_dict({
    "camera": {"eye": [0, -1, 0], "look_at": [0, 0, 0], "up": [0, 0, 1], "fov": 140, "width": W, "height": W},
    "render": {"spp": 4, "max_depth": 3}, "background": [0.5, 0.7, 1.0], "ambient": 1.0,
    "materials": {"water": {"rho_r": 1, "rho_t": 1, "eta": eta}, "sand": {"rho": sand.tolist()}},
    "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "water"},
               {"type": "plane", "point": [0, -4, 0], "normal": [0, 1, 0], "material": "sand"}],
})
im = np.asarray(jaxrt.render(under))
# the angle from the vertical of each pixel's centre ray (the camera model of the scene format)
ys, xs = np.mgrid[0:W, 0:W] + 0.5
t = np.tan(np.radians(70))
angle = np.degrees(np.arctan(np.hypot((2 * xs / W - 1) * t, (1 - 2 * ys / W) * t)))
inside, outside = im[angle < crit - 3].mean(axis=0), im[angle > crit + 3].mean(axis=0)
print(f"critical angle {crit:.1f} degrees")
print(f"mean radiance inside the window {inside.round(3)}  (the sky [0.5 0.7 1.0] through the surface)")
print(f"mean radiance outside           {outside.round(4)}  (the sand, rho k_a / pi = {(sand / np.pi).round(4)})")
fig, ax = plt.subplots(figsize=(4, 4)); ax.imshow(srgb(im)); ax.set_title("Snell's window (looking up)")
ax.contour(angle, levels=[crit], colors="r", linewidths=0.8); ax.axis("off"); plt.show()'''),
    md("""
## Exact Fresnel against Schlick

`jaxrt.optics.fresnel_exact` is the unpolarized dielectric reflectance; `fresnel_schlick` is Schlick's
`R0 + (1 - R0)(1 - cos θ)^5` with the cosine on the optically thinner side. From the denser side both reach 1 at
the critical angle. In a render the difference grows with the angle of incidence: nothing in the middle of
the sphere, most toward its rim, and more where a ray has met several interfaces.

The scene above already holds a Schlick glass, and which material a shape wears is a value, not structure: the
sphere in Schlick glass is the same compiled program. (The `fresnel` option of `render` swaps the model of every
material without editing the scene, but that is a new program.)"""),
    code('''
theta = np.linspace(0, 90, 500)
cos = jnp.cos(jnp.radians(theta))
fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
for eta in (1.33, 1.5):
    for i, (e1, e2, where) in enumerate(((1.0, eta, "entering (η1 = 1, η2 = η)"), (eta, 1.0, "leaving (η1 = η, η2 = 1)"))):
        ax[i].plot(theta, jaxrt.optics.fresnel_exact(cos, e1, e2), label=f"exact, η = {eta}")
        ax[i].plot(theta, jaxrt.optics.fresnel_schlick(cos, e1, e2), "--", label=f"Schlick, η = {eta}")
        ax[i].set_title(f"reflectance, {where}"); ax[i].set_xlabel("angle of incidence θ1 (degrees)")
        ax[i].set_ylabel("reflectance F"); ax[i].legend(fontsize=8); ax[i].grid(alpha=0.3)
plt.tight_layout(); plt.show()
print("F at normal incidence, eta 1.5:", round(float(jaxrt.optics.fresnel_exact(1.0, 1.0, 1.5)), 6), "(expected 0.04)")
exact = ims[1.5]
t0 = time.perf_counter()
schlick = np.asarray(jaxrt.render(glass_scene("glass_schlick")))
print(f"the sphere in Schlick glass: {time.perf_counter() - t0:.2f} s (no compilation)")
show([exact, schlick, 10 * np.abs(exact - schlick)], ["exact Fresnel", "Schlick", "10 x |difference|"])
print(f"largest pixel difference exact vs Schlick: {np.abs(exact - schlick).max():.4f}")'''),
]

# ============================================================================= 2. gradients

GRADIENTS = [
    md("""
# 2. Gradients

`jaxrt.render` is one differentiable JAX function of every material parameter. This notebook shows what the
derivative of an image with respect to ρ, ρ_s, p and η looks like, checks it against finite differences, looks
at the extremes (huge Phong exponents, η near 1, the critical angle), and shows what the derivative of point
samples cannot see: edges that move.

All derivatives here are taken with respect to the same four parameters, so the notebook compiles one forward,
one forward-mode and one reverse-mode program and reuses them."""),
    code(SETUP + '''
jax.config.update("jax_enable_x64", True)  # float64 for the gradient checks'''),
    code('''
scene = jaxrt.scene_from_dict({
    "camera": {"eye": [0, 1, 4], "look_at": [0, 0.5, 0], "up": [0, 1, 0], "fov": 40, "width": W, "height": H},
    "render": {"spp": 1, "max_depth": 4}, "background": [0.2, 0.3, 0.5], "ambient": 0.05,
    "materials": {"floor": {"rho": 0.7}, "plastic": {"rho": [0.6, 0.1, 0.1], "rho_s": 0.5, "p": 40},
                  "glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5}},
    "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
               {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "plastic"},
               {"type": "sphere", "center": [0.6, 0.5, 0], "radius": 0.5, "material": "glass"}],
    "lights": [{"type": "point", "position": [2, 4, 3], "power": 300}],
})
NAMES = ("plastic.rho", "plastic.rho_s", "plastic.p", "glass.eta")
params = {k: v for k, v in jaxrt.parameters(scene).items() if k in NAMES}
image = jaxrt.render(scene, params)

def d_image(name):
    """The derivative image: one forward-mode JVP, tangent 1 on every channel of `name`, 0 elsewhere."""
    tangent = {k: jnp.zeros_like(v) for k, v in params.items()}
    tangent[name] = jnp.ones_like(params[name])
    return jax.jvp(lambda p: jaxrt.render(scene, p), (params,), (tangent,))[1]

grads = {k: d_image(k) for k in NAMES}
fig, axes = plt.subplots(1, 5, figsize=(16, 2.8))
axes[0].imshow(srgb(image)); axes[0].set_title("image"); axes[0].axis("off")
for ax, (k, g) in zip(axes[1:], grads.items()):
    g = np.asarray(g).sum(-1)
    m = np.percentile(np.abs(g[g != 0]), 98) if np.any(g != 0) else 1.0  # a few edge pixels would swamp the scale
    im = ax.imshow(g, cmap="RdBu_r", vmin=-m, vmax=m); ax.set_title(f"∂ (R+G+B) / ∂ {k}", fontsize=10); ax.axis("off")
    plt.colorbar(im, ax=ax, fraction=0.04)
plt.tight_layout(); plt.show()'''),
    md("""
Read them like this: ρ brightens the whole lit plastic sphere (and its reflection on the glass); ρ_s only the
highlight; a larger `p` narrows the highlight (`d/dp x^p = x^p log x < 0` for `x = v·r < 1`: blue around
its centre); η moves
what is seen through the glass, so its derivative is large where the refracted image has contrast (here the
horizon and the floor).

## Checked against finite differences

The loss of a render against a target, `Σ (image - target)²`, differentiated three ways (float64): reverse
mode (`jax.grad`), forward mode (from the JVP images above: `Σ 2 (image - target) ∂image`) and central
differences. For ρ, ρ_s and p all three agree to many digits. For η, forward and reverse mode agree with each
other, and with central differences only while no sample's ray crosses an edge within `±h` (the last section
shows why; at some image sizes one does)."""),
    code('''
target = jaxrt.render(scene, {"plastic.rho": jnp.array([0.5, 0.2, 0.1]), "plastic.rho_s": 0.3, "plastic.p": 60.0,
                              "glass.eta": 1.45})

def loss(p):
    return jnp.sum((jaxrt.render(scene, p) - target) ** 2)

g = jax.grad(loss)(params)
h = 1e-5
print(f"d loss / d ...  (all channels)  {'reverse mode':>14s} {'forward mode':>14s} {'central FD':>14s}")
for k in NAMES:
    rev, fwd = float(jnp.sum(g[k])), float(jnp.sum(2 * (image - target) * grads[k]))
    step = jnp.full_like(params[k], h)
    fd = float(loss({**params, k: params[k] + step}) - loss({**params, k: params[k] - step})) / (2 * h)
    print(f"{k:30s} {rev:+14.9f} {fwd:+14.9f} {fd:+14.9f}")
    assert abs(rev - fwd) <= 1e-9 * max(1.0, abs(rev)), k
    if k != "glass.eta":
        assert abs(rev - fd) <= 1e-6 * max(1.0, abs(rev)), k'''),
    md("""
## The extremes

No NaN or inf anywhere in the valid range: `max(0, v·r)^p` for huge `p` (its derivative in `p` is
`x^p log x`, with `log 0` where the highlight ends), η exactly 1 (the glass vanishes) and rays at the critical
angle, where the refracted ray disappears: `F` reaches 1 with a slope that grows like `1/sqrt(θc - θ1)`,
large but finite at every sample, and stays 1 beyond."""),
    code('''
def grad_sq(overrides):
    """Gradient of sum(image^2) with respect to the four parameters, and whether it is finite."""
    g = jax.grad(lambda p: jnp.sum(jaxrt.render(scene, p) ** 2))({**params, **overrides})
    return all(bool(jnp.all(jnp.isfinite(v))) for v in g.values()), g

for p in (0.5, 1.0, 100.0, 1e4):
    ok, g = grad_sq({"plastic.p": jnp.asarray(p)})
    print(f"p   = {p:<10g}  finite {ok}  d/dp   = {float(g['plastic.p']):+.3e}")
for eta in (1.0, 1.0 + 1e-6, 1.5, 4.0):
    ok, g = grad_sq({"glass.eta": jnp.asarray(eta)})
    print(f"eta = {eta!r:<10}  finite {ok}  d/deta = {float(g['glass.eta']):+.3e}")
# the Fresnel reflectance and its derivative across the critical angle, from inside glass
crit = np.arcsin(1 / 1.5)
cos = jnp.cos(jnp.linspace(crit - 0.05, crit + 0.05, 401))
F = jaxrt.optics.fresnel_exact(cos, 1.5, 1.0)
dF = jax.vmap(jax.grad(lambda c: jaxrt.optics.fresnel_exact(c, 1.5, 1.0)))(cos)
fig, ax = plt.subplots(1, 2, figsize=(9, 3))
x = np.degrees(np.arccos(np.asarray(cos)))
ax[0].plot(x, F); ax[0].set_ylabel("reflectance F")
ax[1].semilogy(x, np.abs(np.asarray(dF))); ax[1].set_ylabel("|dF / d cos θ1| (log scale)")
ax[1].set_title("0 beyond the critical angle (not drawn)", fontsize=9)
for a in ax:
    a.axvline(np.degrees(crit), color="r", lw=0.8, label="critical angle")
    a.set_xlabel("angle of incidence θ1 inside the glass (degrees)"); a.legend(fontsize=8); a.grid(alpha=0.3)
plt.tight_layout(); plt.show()
print("all finite:", bool(jnp.all(jnp.isfinite(F)) and jnp.all(jnp.isfinite(dF))))
# jax.test_util.check_grads: forward and reverse mode against central differences (step 1e-5),
# at angles away from the kinks (normal and grazing incidence, where cos θ is clamped, and the critical angle)
from jax.test_util import check_grads
theta = np.radians(np.concatenate([np.linspace(5, np.degrees(crit) - 3, 20), np.linspace(np.degrees(crit) + 3, 85, 10)]))
for e1, e2 in ((1.0, 1.5), (1.5, 1.0)):
    for f in (jaxrt.optics.fresnel_exact, jaxrt.optics.fresnel_schlick):
        check_grads(jax.jit(lambda c: f(c, e1, e2)), (jnp.cos(jnp.asarray(theta)),), order=1, modes=("fwd", "rev"),
                    eps=1e-5)
print("check_grads passes for fresnel_exact and fresnel_schlick, both ways through the interface")'''),
    md("""
## What AD of point samples misses

Which surface a sample's ray hits is not differentiated: AD gives the derivative of each sample's smooth piece
of the image. When η bends the rays, edges seen through the glass (the horizon, the plastic sphere, the
shadows) also slide across the samples, and each crossing is a jump that no derivative of a point sample sees.
Below, the derivative of the mean image in η by AD and by central differences with a growing step `h`. For tiny
`h` no sample crosses an edge and the two agree. Once `h` is large enough for some sample to cross one, its jump
divided by `2h` takes over (a single crossing at small `h` gives a spike); as `h` grows and many samples cross,
the quotient settles near the derivative of the pixel integrals, here more than twice the AD value.

`render` differentiates the point samples (the default), so these edge terms are not in its derivatives. For
fitting η, choose views in which the glass shows smooth content (as in notebook 3), or more samples per pixel;
the standard error of a fit, estimated from its residuals, accounts for the mismatch."""),
    code('''
ad = float(jnp.mean(grads["glass.eta"]))
mean_at = lambda e: float(jnp.mean(jaxrt.render(scene, {**params, "glass.eta": jnp.asarray(e)})))
hs = np.logspace(-6, -1, 11)
fd = [(mean_at(1.5 + h) - mean_at(1.5 - h)) / (2 * h) for h in hs]
fig, ax = plt.subplots(figsize=(6, 3.4))
ax.semilogx(hs, fd, "o-", label="central difference, step h")
ax.axhline(ad, color="k", ls="--", lw=1, label="AD (point samples)")
ax.set_xlabel("finite-difference step h in η"); ax.set_ylabel("d mean(image) / d η")
ax.set_title("η derivative at η = 1.5"); ax.legend(fontsize=8); ax.grid(alpha=0.3, which="both")
plt.tight_layout(); plt.show()
print(f"AD {ad:.6f}; central difference at h = 1e-6: {fd[0]:.6f}, at h = 1e-1: {fd[-1]:.6f}")'''),
]

# ============================================================================= 3. fitting

FITTING = [
    md("""
# 3. Fitting materials

`fitting.fit(scene, target, paths, ...)` recovers material parameters from target images: residuals per pixel
and channel, the renderer's forward-mode Jacobian, optimistix's Levenberg-Marquardt (or another solver), and
standard errors with identifiability warnings at the solution. Here: recover ρ, ρ_s, p and η from a noisy
target, watch the convergence, read the uncertainties, see a view that cannot determine ρ_s and p and a second
view that fixes it, and compare the solvers.

The compiled Jacobian program is cached by scene content, so every fit of a scene after the first reuses it."""),
    code(SETUP + '''
from IPython.display import Markdown, display
import fitting'''),
    md("""
## A target with known materials

A plastic sphere and a glass sphere in front of a diffuse wall. Through the glass one sees only the smoothly
lit wall (the spheres' shadows fall outside the view), so the point-sample derivatives in η are exact here
(notebook 2 shows what happens otherwise). The target gets 1% Gaussian noise; the fit starts 30-50% off."""),
    code('''
scene = jaxrt.scene_from_dict({
    "camera": {"eye": [0, 0.5, 4], "look_at": [0, 0.5, 0], "up": [0, 1, 0], "fov": 40, "width": W, "height": H},
    "render": {"spp": 1, "max_depth": 2}, "ambient": 0.05,
    "materials": {"wall": {"rho": [0.7, 0.6, 0.5]}, "plastic": {"rho": [0.6, 0.2, 0.1], "rho_s": 0.5, "p": 30},
                  "glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5}},
    "shapes": [{"type": "plane", "point": [0, 0, -3], "normal": [0, 0, 1], "material": "wall"},
               {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5, "material": "plastic"},
               {"type": "sphere", "center": [0.6, 0.5, 0], "radius": 0.5, "material": "glass"}],
    "lights": [{"type": "point", "position": [-1, 3, 1], "power": 200}],
})
TRUE = {"plastic.rho": [0.6, 0.2, 0.1], "plastic.rho_s": 0.5, "plastic.p": 30.0, "glass.eta": 1.5}
START = {"plastic.rho": [0.35, 0.29, 0.14], "plastic.rho_s": 0.3, "plastic.p": 42.0, "glass.eta": 1.95}
PATHS = list(TRUE)
target = np.asarray(jaxrt.render(scene, TRUE))
sigma = 0.01 * target.mean()
noisy = target + np.random.default_rng(0).normal(0.0, sigma, target.shape)
show([noisy, jaxrt.render(scene, START)], ["target (1% noise)", "start values"])'''),
    code('''
result = fitting.fit(scene, noisy, PATHS, init=START)      # solver="auto": "lm" for several unknowns
print(f"{result.solver}: {result.result} after {result.steps} steps, {result.wall_time_s:.1f} s "
      f"(the first fit of a scene includes compiling its Jacobian program)")
display(Markdown(fitting.table(result, TRUE)))
print("warnings:", result.warnings or "none")'''),
    md("""
## Convergence

`loss_history` is `0.5 Σ r²` at the start and after every step; `history_values` holds the parameters, so the
error of each one can be followed too. Levenberg-Marquardt converges in a handful of steps; the loss then sits
at the noise floor `0.5 n σ²` (dotted)."""),
    code('''
def rel_err(true, got):
    t, g = np.asarray(true, float), np.asarray(got, float)
    return float(np.max(np.abs(g - t) / np.abs(t)))

fig, ax = plt.subplots(1, 2, figsize=(11, 3.6))
ax[0].semilogy(result.loss_history, "o-", ms=3)
ax[0].axhline(0.5 * noisy.size * sigma ** 2, color="k", ls=":", lw=1, label="noise floor 0.5 n σ²")
ax[0].set_xlabel("iteration"); ax[0].set_ylabel("loss 0.5 Σ r² (log scale)"); ax[0].legend(fontsize=8)
ax[0].set_title("loss"); ax[0].grid(alpha=0.3, which="both")
for path in PATHS:
    ax[1].semilogy([rel_err(TRUE[path], v[path]) for v in result.history_values], "o-", ms=3, label=path)
ax[1].set_xlabel("iteration"); ax[1].set_ylabel("relative error (log scale)"); ax[1].legend(fontsize=8)
ax[1].set_title("parameters"); ax[1].grid(alpha=0.3, which="both")
plt.tight_layout(); plt.show()'''),
    md("""
## Reading the uncertainties

`stderr` is `sqrt(diag(σ² (JᵀJ)⁻¹))` at the solution, with `σ² = RSS / (n - k)` estimated from the residuals
(or `noise_sigma=` when it is known). With the right noise model, the truth should lie within about 2 standard
errors of the recovered values. `covariance` (over `components`, colours split into channels) shows which
parameters trade against each other: here p with each channel of ρ_s (a narrower highlight needs a brighter
one to give the same pixels), while η, seen only through the glass, is independent of the plastic."""),
    code('''
print(f"estimated noise sigma {result.sigma:.5f} (true {sigma:.5f}); cond(JᵀJ), scale-free: {result.cond_scaled:.3g}")
for path in PATHS:
    t, r, s = (np.atleast_1d(np.asarray(v, float)) for v in (TRUE[path], result.recovered[path], result.stderr[path]))
    print(f"{path:14s} |recovered - true| / stderr = {np.round(np.abs(r - t) / s, 2)}")
cov = np.asarray(result.covariance)
corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
fig, ax = plt.subplots(1, 2, figsize=(11, 4))
m = ax[0].imshow(corr, cmap="RdBu_r", vmin=-1, vmax=1)
ax[0].set_xticks(range(len(result.components)), result.components, rotation=60, ha="right", fontsize=8)
ax[0].set_yticks(range(len(result.components)), result.components, fontsize=8)
ax[0].set_title("correlation of the estimates"); plt.colorbar(m, ax=ax[0], fraction=0.046)
i, j = np.unravel_index(np.argmax(np.abs(corr - np.eye(len(corr)))), corr.shape)
print(f"strongest correlation: {result.components[i]} with {result.components[j]}: {corr[i, j]:+.2f}")
res = result.residual_images[0].sum(-1)
m = ax[1].imshow(res, cmap="RdBu_r", vmin=-4 * sigma, vmax=4 * sigma); ax[1].axis("off")
ax[1].set_title("residual render - target (R+G+B): noise only")
plt.colorbar(m, ax=ax[1], fraction=0.046).set_label("radiance")
plt.tight_layout(); plt.show()'''),
    md("""
## A view that cannot tell: no highlight

A plastic tile under a grazing directional light: the mirror direction of the light never reaches the camera,
so no pixel shows a highlight and nothing in the image depends on ρ_s or p. The fit still recovers ρ, but
warns that ρ_s and p are not identifiable and never settles (it stops at `max_steps`): their values are wherever
the solver wandered, and their standard errors mean nothing (the noise-free target makes σ tiny, so they even
look small). A second photograph of the same tile under a frontal light shows the highlight; fitting both views
jointly (a list of scenes and a list of targets, sharing materials) determines all three."""),
    code('''
def tile(direction):
    return jaxrt.scene_from_dict({
        "camera": {"eye": [0, 0, 3], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 40, "width": W // 2, "height": H // 2},
        "render": {"spp": 1, "max_depth": 0}, "ambient": 0.1, "background": 0.02,
        "materials": {"plastic": {"rho": [0.5, 0.4, 0.3], "rho_s": 0.5, "p": 40}},
        "shapes": [{"type": "quad", "corner": [-2, -1.5, 0], "edge1": [4, 0, 0], "edge2": [0, 3, 0], "material": "plastic"}],
        "lights": [{"type": "directional", "direction": direction, "irradiance": 1.0}],
    })

TILE_TRUE = {"plastic.rho": [0.5, 0.4, 0.3], "plastic.rho_s": 0.5, "plastic.p": 40.0}
TILE_START = {"plastic.rho": [0.3, 0.25, 0.2], "plastic.rho_s": 0.3, "plastic.p": 25.0}
grazing, frontal = tile([1, 0, 0.35]), tile([0.3, 0, 1])
t_grazing, t_frontal = (np.asarray(jaxrt.render(s, TILE_TRUE)) for s in (grazing, frontal))
show([t_grazing, t_frontal], ["view 1: grazing light, no highlight", "view 2: frontal light"])

one = fitting.fit(grazing, t_grazing, list(TILE_TRUE), init=TILE_START, max_steps=30)
print("view 1 alone:")
display(Markdown(fitting.table(one, TILE_TRUE)))
for w in one.warnings:
    print("warning:", w)'''),
    code('''
both = fitting.fit([grazing, frontal], [t_grazing, t_frontal], list(TILE_TRUE), init=TILE_START)
print(f"views 1 and 2 jointly: {both.result} after {both.steps} steps")
display(Markdown(fitting.table(both, TILE_TRUE)))
print("warnings:", both.warnings or "none")'''),
    md("""
## Comparing the solvers

The same problem (the noise-free target this time, so the error can go to zero) with every solver:
Levenberg-Marquardt, Gauss-Newton and dogleg use the Jacobian (least squares); BFGS and Adam see only the loss
and its gradient. Each fit reuses the compiled Jacobian program; only the solver's small step is compiled
anew. Time is wall time of the fit."""),
    code('''
rows, runs = [], {}
for solver in ("lm", "gauss-newton", "dogleg", "bfgs", "adam"):  # "bracket" fits one unknown only
    r = fitting.fit(scene, target, PATHS, init=START, solver=solver, max_steps=60)
    runs[solver] = r
    err = max(rel_err(TRUE[p], r.recovered[p]) for p in PATHS)
    rows.append(f"| {solver} | {r.steps} | {r.wall_time_s:.2f} | {r.loss:.2e} | {err:.1e} | {r.result.split(':')[0]} |")
display(Markdown("| solver | steps | time (s) | final loss | max relative error | result |\\n|---|---|---|---|---|---|\\n"
                 + "\\n".join(rows)))
fig, ax = plt.subplots(figsize=(6.5, 3.8))
for solver, r in runs.items():
    ax.semilogy(np.maximum(r.loss_history, 1e-30), "o-", ms=2, label=solver)
ax.set_xlabel("iteration"); ax.set_ylabel("loss 0.5 Σ r² (log scale)"); ax.set_title("convergence by solver")
ax.legend(fontsize=8); ax.grid(alpha=0.3, which="both"); plt.tight_layout(); plt.show()'''),
    md("""
The least-squares solvers converge in a few steps to the float32 limit; BFGS needs more steps, and Adam (a
first-order method with a fixed learning rate) is still far off after 60. For material fitting from images,
use `lm` (the default); `dogleg` and `gauss-newton` are close alternatives on well-posed problems."""),
]

# ============================================================================= 4. speed and accuracy

BENCH = [
    md("""
# 4. Speed against accuracy

`jaxrt bench SCENE --out DIR` measures every knob that trades time for accuracy, one at a time, against a
float64 reference with many samples and deep recursion: samples per pixel and sampler, `max_depth`, float32
against float64, exact Fresnel against Schlick, the branching of the recursion (the exact tree, the wavefront
with its capacity, one sampled branch), and a specialized program (only the terms the scene needs) against the
general one (every term kept, as when all parameters are differentiated). It writes `bench.md`, `bench.csv`
and `pareto.png` (error against time).

Each setting is its own compiled program, so the sweep below is small: the bundled scene (a plastic sphere, a
glass sphere, a slightly mirroring floor; 4 stratified samples, depth 4, float32) at the notebook's size, most
knobs once (in CI only spp 1, depth 1 and float64; the branching modes, the acceleration routes, fits with
cheaper settings and Mitsuba 3 on the same scene are `--sweep branching,accel,fit,mitsuba` from a shell). Every row changes one knob from those scene settings, so the
`float32` row is the scene as it is. For real numbers run the full sweep from a shell:
`jaxrt bench default --size 320x240 --out bench_out`."""),
    code(SETUP + '''
import csv, shlex, subprocess, sys, tempfile
from IPython.display import Image, Markdown, display'''),
    code('''
out = tempfile.mkdtemp(prefix="jaxrt-bench-")
if W <= 64:   # CI: three programs and a small reference
    knobs = ["--sweep", "spp,depth,precision", "--spps", "1", "--depths", "1-1",
             "--ref-spp", "16", "--ref-depth", "6", "--repeats", "1"]
else:         # most knobs once: about 10 programs, a couple of minutes (branching: from a shell)
    knobs = ["--sweep", "spp,depth,precision,fresnel,specialization", "--spps", "1,4",
             "--depths", "1-2", "--ref-spp", "16", "--repeats", "2"]
args = ["bench", "default", "--size", f"{W}x{H}", "--out", out] + knobs
print("jaxrt " + " ".join(shlex.quote(a) for a in args))
t0 = time.perf_counter()
run = subprocess.run([sys.executable, "-m", "jaxrt_tools.cli"] + args, capture_output=True, text=True)
print(run.stdout[-4000:], run.stderr[-2000:] if run.returncode else "")
assert run.returncode == 0, run.stderr
print(f"bench took {time.perf_counter() - t0:.0f} s")
with open(os.path.join(out, "bench.csv")) as f:
    rows = list(csv.DictReader(f))
for r in rows:
    for k in ("compile_s", "time_ms", "rmse", "max_err"):
        r[k] = float(r[k])
display(Markdown(open(os.path.join(out, "bench.md")).read()))'''),
    md("""
## The Pareto plot

Error (RMSE against the reference) against steady-state time, log-log: a setting is worth considering only if
no other one is both faster and more accurate (the dashed front). The timings of a small image are dominated
by fixed costs, and this machine may be shared: read the order of magnitude, not the digits."""),
    code('''
display(Image(filename=os.path.join(out, "pareto.png"), width=560))
fig, ax = plt.subplots(figsize=(7, 0.28 * len(rows) + 1))
labels = [f"{r['knob']}: {r['setting']}" for r in rows]
ax.barh(labels, [r["compile_s"] for r in rows], color="C1")
ax.set_xlabel("compile time (s), paid once per program"); ax.invert_yaxis(); ax.grid(alpha=0.3, axis="x")
ax.set_title("what each setting costs before its first image"); plt.tight_layout(); plt.show()
print("A compile time of 0 means an earlier row had already compiled that very program (same settings).")'''),
    md("""
## What to pick

* **Previews**: float32, 1 sample per pixel (`center`) or 4 `stratified`, the scene's `max_depth` or less; the
  default `wavefront` branching. Milliseconds per frame once compiled; the error is aliasing at edges.
* **Fitting**: float32 (or float64 for the last digits and for gradient checks), a *fixed* sampler (`center`
  or `stratified` with a fixed seed, so every iteration sees the same samples and the loss is smooth), spp 1
  to 4 (4 or more when fitting a glass's η: `fitting.fit` then differentiates η as the antialiased pixel, which
  sees the edges seen through the glass move), depth just enough for the light paths that matter (glass needs
  2 or more), and the same program for every iteration: `fitting.fit` varies only values, so it compiles once.
* **References**: float64, many `stratified` samples (64 or more), deep recursion (8-10) and `branching="tree"`
  or a capacity large enough that nothing is dropped (`render(..., return_info=True)` reports it).

The settings of this sweep on the Pareto front, fastest first (each one more accurate than every faster one):"""),
    code('''
best = np.inf
for r in sorted(rows, key=lambda r: r["time_ms"]):
    if r["rmse"] < best:
        best = r["rmse"]
        print(f"{r['knob']:10s} {r['setting']:28s} {r['time_ms']:8.1f} ms   RMSE {r['rmse']:.2e}   max error {r['max_err']:.2e}")'''),
]

# ============================================================================= 5. meshes

MESHES = [
    md("""
# 5. Meshes

Triangle meshes enter a scene as `{"type": "mesh", "file": ...}` (any format trimesh reads, relative to the
scene's folder) or inline `vertices` and `faces`, with an optional `transform` and `smooth` shading
(interpolated vertex normals). Here: a torus made with trimesh and written to a PLY file, rendered flat and
smooth with highlights, a glass copy of it, and its plastic material recovered by a fit."""),
    code(SETUP + '''
import tempfile, trimesh
from IPython.display import Markdown, display
import fitting'''),
    code('''
folder = tempfile.mkdtemp(prefix="jaxrt-mesh-")
torus = trimesh.creation.torus(major_radius=0.35, minor_radius=0.15, major_sections=24, minor_sections=12)
torus.export(os.path.join(folder, "torus.ply"))
print(f"torus.ply: {len(torus.vertices)} vertices, {len(torus.faces)} triangles, watertight {torus.is_watertight}")

def torus_scene(smooth):
    return jaxrt.scene_from_dict({
        "camera": {"eye": [0, 1.6, 3.2], "look_at": [0, 0.25, 0], "up": [0, 1, 0], "fov": 40, "width": W, "height": H},
        "render": {"spp": 1, "max_depth": 3}, "ambient": 0.3, "background": [0.3, 0.4, 0.55],
        "materials": {"floor": {"rho": 0.6}, "plastic": {"rho": [0.2, 0.35, 0.6], "rho_s": 0.6, "p": 30},
                      "glass": {"rho_r": 1, "rho_t": 1, "eta": 1.5}},
        "shapes": [
            {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
            {"type": "mesh", "file": "torus.ply", "material": "plastic", "smooth": smooth,
             "transform": {"rotate": [1, 0, 0, -45], "translate": [-0.6, 0.45, 0]}},
            {"type": "mesh", "file": "torus.ply", "material": "glass", "smooth": smooth,
             "transform": {"rotate": [1, 0, 0, -45], "translate": [0.6, 0.45, 0]}},
        ],
        "lights": [{"type": "point", "position": [2, 4, 3], "power": 250}],
    }, base_dir=folder)

flat, smooth = torus_scene(False), torus_scene(True)
t0 = time.perf_counter(); im_flat = np.asarray(jaxrt.render(flat)); t1 = time.perf_counter()
im_smooth = np.asarray(jaxrt.render(smooth)); t2 = time.perf_counter()
print(f"flat: {t1 - t0:.2f} s (compiles); smooth: {t2 - t1:.2f} s (the same program: normals are values)")
show([im_flat, im_smooth], ["flat shading (face normals)", "smooth shading (vertex normals)"], size=4.5)'''),
    md("""
Flat shading shows the facets, in the plastic's highlight and even more through the glass, where every facet
bends the rays its own way. Smooth shading interpolates trimesh's vertex normals for the shading (the geometry
is still the same triangles: the silhouette stays polygonal). Shadows and the refracted floor are traced through
the real triangles.

## Fitting the mesh's material

The target is the smooth render with the plastic's true ρ, ρ_s and p; the fit starts elsewhere and uses the
same scene. The triangles are searched with the acceleration structure that `render` picks (Embree on the CPU
when it is installed, else a BVH); the hit point and normal are rebuilt differentiably from the triangle found."""),
    code('''
TRUE = {"plastic.rho": [0.2, 0.35, 0.6], "plastic.rho_s": 0.6, "plastic.p": 30.0}
START = {"plastic.rho": [0.4, 0.4, 0.4], "plastic.rho_s": 0.3, "plastic.p": 15.0}
target = np.asarray(jaxrt.render(smooth, TRUE))
result = fitting.fit(smooth, target, list(TRUE), init=START)
print(f"{result.solver}: {result.result} after {result.steps} steps, {result.wall_time_s:.1f} s")
display(Markdown(fitting.table(result, TRUE)))
print("warnings:", result.warnings or "none")
start_image, fit_image = (np.asarray(jaxrt.render(smooth, v)) for v in (START, result.recovered))
fig, ax = plt.subplots(1, 2, figsize=(12, 3.2), gridspec_kw={"width_ratios": [1, 2]})
ax[0].semilogy(result.loss_history, "o-", ms=3); ax[0].set_xlabel("iteration"); ax[0].set_ylabel("loss 0.5 Σ r² (log scale)")
ax[0].set_title("convergence"); ax[0].grid(alpha=0.3, which="both")
gap = np.ones((H, 2, 3))
ax[1].imshow(srgb(np.concatenate([start_image, gap, target, gap, fit_image], axis=1))); ax[1].axis("off")
ax[1].set_title("start  |  target  |  render with the recovered material", fontsize=10)
plt.tight_layout(); plt.show()'''),
]

# ============================================================================= 6. textures

TEXTURES = [
    md("""
# 6. Textures, fitted per texel

Any colour field of a material (`rho`, `rho_s`, `rho_r`, `rho_t`) can be a texture: an image file (PNG,
sRGB-decoded; EXR, linear) or a constant texture of a given size to fit from. A texture is one parameter of shape
`(H, W, 3)`, rows from the top (`floor.rho`), looked up bilinearly between texel centres with repeat wrap, at
every depth (here also in a mirror). This notebook puts a photograph from scikit-image's bundled data on a floor,
renders it from three views, and recovers every texel from those images, starting from a flat grey.

With thousands of unknowns, forward-mode Jacobians do not scale; `fitting.fit` uses a matrix-free, projected
Levenberg-Marquardt for textures: each step solves the damped normal equations by conjugate gradients on the
render's `jvp` and its transpose (lineax), with the texels kept in [0, 1]."""),
    code(SETUP + '''
import skimage.data, skimage.transform
from IPython.display import Markdown, display
import fitting'''),
    code('''
# texels: 15x12 in CI, 39x30 at the interactive size (about 2 pixels a texel); multiples of 3 make the
# fit's probes of diag(JᵀJ) fewest (9)
TW, TH = 3 * (W // 12), 3 * (W // 16)
# the photograph (cropped to 5:4) as the floor's albedo: its sRGB values read as linear albedo, kept off 0 and 1
photo = skimage.data.astronaut()[:410]
truth = np.clip(skimage.transform.resize(photo, (TH, TW), anti_aliasing=True), 0.02, 0.98)

def view(eye):
    return jaxrt.scene_from_dict({
        "camera": {"eye": eye, "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 50, "width": W, "height": H},
        "render": {"spp": 4, "sampler": "stratified", "max_depth": 2}, "ambient": 1.0, "background": [0.35, 0.45, 0.6],
        "materials": {"floor": {"rho": {"texture": {"width": TW, "height": TH, "value": 0.5}}},
                      "card": {"rho": 0.8}, "mirror": {"rho_r": 0.9}},
        "shapes": [
            {"type": "quad", "corner": [-1, 0, 0.75], "edge1": [2, 0, 0], "edge2": [0, 0, -1.5], "material": "floor"},
            {"type": "quad", "corner": [-0.7, 0.02, 0.1], "edge1": [0.45, 0, 0], "edge2": [0, 0, -0.45], "material": "card"},
            {"type": "sphere", "center": [0.55, 0.25, -0.35], "radius": 0.25, "material": "mirror"}],
        "lights": [{"type": "point", "position": [0.5, 3, 1.5], "power": 150}],
    })

views = [view(e) for e in ([0, 1.7, 1.2], [-1.3, 1.5, 0.5], [1.0, 1.6, -0.9])]
print("parameters:", {k: np.shape(v) for k, v in jaxrt.parameters(views[0]).items() if k.startswith("floor.rho")})
t0 = time.perf_counter()
targets = [np.asarray(jaxrt.render(v, {"floor.rho": truth})) for v in views]
print(f"three targets in {time.perf_counter() - t0:.1f} s (the first compiles; the others are the same program)")
show(targets, ["view 0", "view 1", "view 2"])'''),
    md("""
The three views share the scene's materials (one `floor.rho`); they differ only in the camera, so the fit renders
them as one batch (`jaxrt.render_batch`: one program). The sphere is a mirror: the floor it shows is seen at depth 2
and counts in the fit too. The white card lies on the floor and hides the texels under it from every view."""),
    code('''
history = []  # the texture after every step (the callback sees the current values)
result = fitting.fit(views, targets, ["floor.rho"], callback=lambda it: history.append(it.values["floor.rho"]))
rec, unseen = result.recovered["floor.rho"], result.unseen["floor.rho"]
seen = ~unseen
texel_rmse = [np.sqrt(np.mean((h - truth)[seen] ** 2)) for h in history]  # over the texels some view sees
print(f"{result.solver}: {result.result} after {result.steps} steps, {result.wall_time_s:.1f} s "
      f"(of which compiling the step: {result.timing['compile']['lm step (first call)']:.1f} s)")
print(f"texel RMSE over the {seen.sum()} seen texels: {texel_rmse[-1]:.2e};  unseen texels: {unseen.sum()} of {unseen.size}")
print("warnings:", *result.warnings, sep="\\n  ")'''),
    code('''
fig, ax = plt.subplots(1, 5, figsize=(16, 2.9), gridspec_kw={"width_ratios": [1.1, 1.1, 1.1, 1.1, 1.3]})
for a, im, t in zip(ax, (truth, rec, np.abs(rec - truth).max(axis=2), unseen),
                    ("true texture", "recovered", "|recovered - true| (max over RGB)", "unseen texels (left at 0.5)")):
    a.imshow(im if im.ndim == 3 else im, cmap=None if im.ndim == 3 else "magma", interpolation="nearest")
    a.set_title(t, fontsize=9); a.axis("off")
ax[4].semilogy(result.loss_history, "o-", ms=3, label="loss 0.5 Σ r²")
ax[4].semilogy(texel_rmse, "s-", ms=3, label="texel RMSE (seen texels)")
ax[4].set_xlabel("LM step"); ax[4].set_title("convergence", fontsize=9); ax[4].grid(alpha=0.3, which="both")
ax[4].legend(fontsize=8)
plt.tight_layout(); plt.show()'''),
    md("""
The texture is shown as stored (its values as albedo, no display transform). Texels that no view sees, here under
the card, get no residual: the fit leaves them at their start and reports them (`result.unseen`, and from the
command line a mask PNG beside the fitted EXR). The texels next to them are seen only through the edge of their
bilinear footprint, so the images determine them weakly: that is where the fit converges last (the remaining
error), and where noise moves the texture most (below, also at the foot of the sphere). Each LM step solves its
normal equations by conjugate gradients preconditioned with `diag(JᵀJ)`, so texels seen weakly but clearly (in
shadow, at grazing angles, in the mirror) converge as fast as the others.

## Noise and a prior

From noisy targets, each texel is estimated from the few pixels that see it. A total-variation prior
(`prior=("tv", w)`, on the command line `--prior tv=W`) adds residuals on the differences of neighbouring texels;
its kind and weight are values in the compiled programs, so these fits compile nothing new. Every LM fit of a
texture also reports standard errors per texel (`result.stderr["floor.rho"]`, from `diag((JᵀJ)⁻¹)` and the noise
level estimated from the residuals, or `noise_sigma=` if known): they show where the images determine the texture
least."""),
    code('''
rng = np.random.default_rng(0)
sigma = 0.05 * np.mean(targets)  # 5% of the mean radiance, per pixel and channel
noisy = [t + rng.normal(0, sigma, t.shape) for t in targets]
rows = []
for prior in (None, ("tv", 1e-3)):
    r = fitting.fit(views, noisy, ["floor.rho"], prior=prior)
    e = np.sqrt(np.mean((r.recovered["floor.rho"] - truth)[seen] ** 2))
    rows.append((prior, r, e))
    print(f"prior {prior}: {r.steps} steps, {r.wall_time_s:.1f} s, texel RMSE {e:.3e}")
err = rows[0][1].stderr["floor.rho"]  # per texel (noise estimated from the residuals), NaN where unseen
actual = np.abs(rows[0][1].recovered["floor.rho"] - truth)
print(f"no prior: median standard error {np.nanmedian(err):.3f}, median actual error {np.median(actual[seen]):.3f}")
fig, ax = plt.subplots(1, 4, figsize=(13, 2.8))
for a, im, t in zip(ax, (truth, rows[0][1].recovered["floor.rho"], rows[1][1].recovered["floor.rho"]),
                    ("true", f"5% noise, no prior (RMSE {rows[0][2]:.3f})", f"tv 1e-3 (RMSE {rows[1][2]:.3f})")):
    a.imshow(np.clip(im, 0, 1), interpolation="nearest"); a.set_title(t, fontsize=9); a.axis("off")
ax[3].imshow(np.nan_to_num(err).max(axis=2), cmap="magma", interpolation="nearest")  # unseen: 0
ax[3].set_title("standard error (max over RGB), no prior", fontsize=9); ax[3].axis("off")
plt.tight_layout(); plt.show()'''),
    md("""
From the command line the same fit is `fitting fit view0.json view1.json view2.json --target t0.exr --target
t1.exr --target t2.exr --params floor.rho -o fit.json`: `RESULT.json`'s `recovered["floor.rho"]` names the EXR
written beside it (`fit.floor.rho.exr`, H x W x 3, rows from the top) and `fit.floor.rho.unseen.png` the mask."""),
]


OBJ_SCENES = [
    md("""
# 7. Scenes from a modeller: Wavefront OBJ + MTL

Modellers (Blender, Maya, 3ds Max) export OBJ + MTL, and the classic test scenes ship that way. An `obj` shape
brings in every face of an OBJ file with its MTL materials, mapped to the shading model by MTL's `illum` table
(`Kd` is ρ, `Ks` ρ_s, `Ns` p, `Ni` η; a `Ke` makes the faces an area light); a fit writes its materials back as
MTL. Here: the original Cornell box (public domain), loaded as it was found, rendered under its own ceiling
light, one wall's colour refitted from a target, and the fitted MTL diffed against the original."""),
    code(SETUP + '''
import difflib, tempfile
import fitting

BOX = os.path.join(os.path.dirname(os.path.abspath(jaxrt.__file__)), "..", "tests", "data", "cornell_box",
                   "CornellBox-Original.obj")'''),
    md("""
## Loading

`jaxrt.obj_scene_doc` writes a scene around an OBJ file: a camera framing its bounding box, its MTL materials
listed (editable, overriding the MTL's), and no point light here, since a material emits (`Ke 17 12 4`: the
ceiling panel is an area light). The material names are the file's and work as parameter paths."""),
    code('''
doc = jaxrt.obj_scene_doc(BOX, width=W, height=H)
doc["render"] = {"spp": 4, "sampler": "grid", "max_depth": 0}   # direct light only
scene = jaxrt.scene_from_dict(doc, base_dir=os.path.dirname(BOX))
print("materials:", ", ".join(scene.materials))
print("lights:", [k for k in jaxrt.parameters(scene) if k.startswith("lights")])
t0 = time.perf_counter(); image = np.asarray(jaxrt.render(scene)); print(f"render {time.perf_counter() - t0:.1f} s")
show([image], ["the Cornell box under its ceiling light"], size=4)'''),
    md("""
## Refitting a wall's colour

A target at the file's values, and a fit of the left wall's ρ from grey. ρ moves no ray, so the fit traces the box
once (`jaxrt.trace`) and from then on only shades it (`jaxrt.shade`)."""),
    code('''
target = image
result = fitting.fit(scene, target, ["leftWall.rho"], init={"leftWall.rho": [0.4, 0.4, 0.4]})
print(f"{result.solver}: {result.result} after {result.steps} steps, {result.wall_time_s:.1f} s")
print("recovered leftWall.rho:", np.round(result.recovered["leftWall.rho"], 6), " (the MTL's Kd: 0.63 0.065 0.05)")'''),
    md("""
## The fitted materials as MTL

`jaxrt.write_mtl` writes a scene's materials through the inverse of the `illum` table (a fit's `RESULT.mtl`
is the same) and reads back to the same materials. Diffed against the original file (its colour, emission,
exponent and `illum` lines), only the fitted wall's numbers can differ, by the fit's precision."""),
    code('''
folder = tempfile.mkdtemp()
out = os.path.join(folder, "fitted.mtl")
jaxrt.write_mtl(out, scene, result.recovered)

def statements(path):
    """{(material, statement): numbers} of an MTL file (comments dropped)."""
    out, name = {}, None
    with open(path) as f:
        for line in f:
            words = line.split("#")[0].split()
            if words[:1] == ["newmtl"]:
                name = words[1]
            elif words and name and words[0] in ("Kd", "Ke", "Ns", "illum"):  # what these materials use
                out[name, words[0]] = np.array(words[1:], float)
    return out

old, new = statements(BOX[:-4] + ".mtl"), statements(out)
for key in sorted(set(old) | set(new)):
    a, b = old.get(key), new.get(key)
    a = np.zeros_like(b) if a is None else a  # a statement left out is its default, 0
    b = np.zeros_like(a) if b is None else b
    if not np.allclose(a, b, rtol=1e-6, atol=0):
        print(f"{key[0]:10s} {key[1]:5s} original {a}  fitted {b}")
'''),
]


NOTEBOOKS = {
    "01_shading.ipynb": SHADING,
    "02_gradients.ipynb": GRADIENTS,
    "03_fitting.ipynb": FITTING,
    "04_speed_accuracy.ipynb": BENCH,
    "05_meshes.ipynb": MESHES,
    "06_textures.ipynb": TEXTURES,
    "07_obj_scenes.ipynb": OBJ_SCENES,
}


def build(folder: str = HERE) -> list[str]:
    """Write every notebook into ``folder``; return the paths."""
    paths = []
    for name, cells in NOTEBOOKS.items():
        paths.append(os.path.join(folder, name))
        nbf.write(notebook(cells), paths[-1])
    return paths


if __name__ == "__main__":
    for path in build():
        print("wrote", os.path.relpath(path))
