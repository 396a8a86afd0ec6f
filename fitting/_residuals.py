"""Residuals ``sqrt(w) (render - target)`` per pixel and channel, and their forward-mode Jacobian.

The *view program* (one per scene content, varied parameter set and render options) is
``x -> (r, J, D, dropped)``: the residual, its forward-mode Jacobian in user units (one tangent
per fitted parameter, a colour's channels split by image channel), and, when asked at run time,
the pixel derivative ``D`` of the refracting ``eta`` paths (:func:`view_program`).
It is the expensive program (the whole renderer and its JVP); it is cached by the scene's
content, so fits with other start values, other solvers or other parameters of the same scene
reuse it, and JAX's persistent cache (:func:`jaxrt.enable_cache`) keeps it between processes.
``x`` is padded with inert slots (free: a slot is a scalar) to a multiple of 4, or to the size
of an already compiled program of at most twice the slots. The tangents are not free (each is
about as costly as the render itself: at 160x120, spp 4, the glass checker's view program takes
0.2 s with one tangent and 0.49 s with four), so their count is the parameter count rounded up
to a power of two (:func:`tangent_count`): exactly one for a one-parameter fit.

The solvers never call the renderer from inside their programs: :class:`Problem` evaluates
``(r, J)`` at the point the solver asks for, and the solver's step sees the first-order model
around it (``fitting._fit``), which has exactly that value and Jacobian there. So the solver
programs hold no host callback and are cached on disk like the view programs.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import os
import time
from dataclasses import dataclass
from typing import Any, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import jaxrt

from ._params import Component, FitError


# ----------------------------------------------------------------------------- targets


def as_list(x, what: str) -> list:
    if isinstance(x, (list, tuple)):
        if not x:
            raise FitError(f"{what} is empty")
        return list(x)
    return [x]


def load_target(target, name: str, warnings: list[str]) -> np.ndarray:
    """An array (H, W, 3) or a path (.exr; .png with a warning); a clear one-line error otherwise."""
    if isinstance(target, (str, os.PathLike)):
        path = os.fspath(target)
        ext = os.path.splitext(path)[1].lower()
        if ext == ".png":
            warnings.append(f"{path}: PNG is 8-bit sRGB for viewing, not linear radiance; it is decoded to linear, "
                            "but clipping and quantisation bias the fit (use .exr)")
        try:
            return np.asarray(jaxrt.load_image(path), np.float64)
        except FileNotFoundError as e:
            raise FitError(str(e)) from None
        except ValueError as e:
            raise FitError(str(e)) from None
    a = np.asarray(target)
    if a.dtype == object or not np.issubdtype(a.dtype, np.number):
        raise FitError(f"{name}: expected an image array (height, width, 3) or an image path, got {type(target).__name__}")
    if a.ndim != 3 or a.shape[2] != 3:
        raise FitError(f"{name}: expected an image of shape (height, width, 3), got {a.shape}")
    return a.astype(np.float64)


def _per_view(value, count: int, what: str) -> list:
    if value is None or isinstance(value, bool):
        return [value] * count
    if isinstance(value, (list, tuple)):
        if len(value) != count:
            raise FitError(f"{what}: expected one entry per target ({count}), got {len(value)}")
        return list(value)
    return [value] * count


def _broadcast(a, shape, what: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 2:
        a = a[..., None]
    try:
        return np.broadcast_to(a, shape)
    except ValueError:
        raise FitError(f"{what}: shape {np.shape(a)} does not fit the target's {shape}") from None


def prepare_targets(scenes: Sequence[jaxrt.Scene], targets: Sequence[Any], mask, weights,
                    warnings: list[str]) -> tuple[list[np.ndarray], list[np.ndarray], list[str]]:
    """Targets (non-finite pixels set to 0), ``sqrt(weight) * mask`` per view, and the views' names."""
    names = [os.fspath(t) if isinstance(t, (str, os.PathLike)) else f"targets[{i}]" for i, t in enumerate(targets)]
    masks = _per_view(mask, len(targets), "mask")
    wts = _per_view(weights, len(targets), "weights")
    out_t, out_w = [], []
    for scene, target, name, m, w in zip(scenes, targets, names, masks, wts):
        t = load_target(target, name, warnings)
        cam = scene.camera
        if t.shape[:2] != (cam.height, cam.width):
            raise FitError(f"{name}: target is {t.shape[1]}x{t.shape[0]} (width x height) but the camera of "
                           f"{scene.file or 'the scene'} renders {cam.width}x{cam.height}")
        finite = np.isfinite(t)
        bad_pixels = ~np.all(finite, axis=2)
        if m is None or m is False:
            keep = np.ones(t.shape, bool)
            if bad_pixels.any():
                raise FitError(f"{name}: {int(bad_pixels.sum())} pixel(s) are NaN or infinite; fix the image or "
                               "mask them (mask=True, or --mask on the command line)")
        elif m is True:
            keep = np.broadcast_to(~bad_pixels[..., None], t.shape)
            if bad_pixels.any():
                warnings.append(f"{name}: masked {int(bad_pixels.sum())} NaN/infinite pixel(s)")
        else:
            keep = _broadcast(np.asarray(m, bool), t.shape, f"mask for {name}")
            if np.any(keep & ~finite):
                raise FitError(f"{name}: {int(np.any(keep & ~finite, axis=2).sum())} pixel(s) inside the mask are "
                               "NaN or infinite")
        if w is None:
            sw = np.ones(t.shape)
        else:
            w = _broadcast(np.asarray(w, np.float64), t.shape, f"weights for {name}")
            if not np.all(np.isfinite(w)) or np.any(w < 0):
                raise FitError(f"weights for {name}: weights must be finite and >= 0")
            sw = np.sqrt(w)
        sw = np.where(keep, sw, 0.0)
        if not np.any(sw > 0):
            raise FitError(f"{name}: no pixel is left to fit (everything is masked or has weight 0)")
        out_t.append(np.where(finite, t, 0.0))
        out_w.append(sw)
    return out_t, out_w, names


# ----------------------------------------------------------------------------- view programs


class _SceneKey:
    """A scene, hashed and compared by content (its pytree structure and array bytes)."""

    def __init__(self, scene: jaxrt.Scene):
        # the file name only labels errors: equal content from another file renders the same
        leaves, treedef = jax.tree_util.tree_flatten(dataclasses.replace(scene, file=None))
        h = hashlib.sha256()
        for leaf in leaves:
            a = np.ascontiguousarray(np.asarray(leaf))
            h.update(f"{a.shape}{a.dtype.str}".encode())
            h.update(a.tobytes())
        self.scene = scene
        self.key = (treedef, h.hexdigest())

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, _SceneKey) and self.key == other.key


@dataclass(frozen=True)
class ViewLayout:
    """Where each varied parameter of one scene lives in a flat vector (plus one dummy slot at the end)."""

    names: tuple[str, ...]
    offsets: tuple[int, ...]
    shapes: tuple[tuple[int, ...], ...]

    @property
    def size(self) -> int:
        return sum(math.prod(s) for s in self.shapes) + 1


def view_layout(scene: jaxrt.Scene, comps: Sequence[Component]) -> tuple[ViewLayout, np.ndarray, np.ndarray]:
    """The layout, the flat start vector and the slot of each component.

    The varied set is every parameter that is non-zero in the scene plus the fitted ones: it
    gives the same program structure as varying the fitted ones alone (a non-zero term is
    always kept), and the same program for every choice of fitted parameters.
    """
    fitted = {c.base for c in comps}
    names, offsets, shapes, base = [], [], [], []
    off = 0
    for name, value in scene.params.items():
        value = np.asarray(value, np.float64)
        if name in fitted or np.any(value != 0):
            names.append(name), offsets.append(off), shapes.append(value.shape), base.append(value.ravel())
            off += value.size
    base.append(np.zeros(1))  # the dummy slot that padding components write to
    lay = ViewLayout(tuple(names), tuple(offsets), tuple(shapes))
    where = dict(zip(names, offsets))
    idx = np.array([where[c.base] + (c.channel or 0) for c in comps], np.int32)
    return lay, np.concatenate(base), idx


def groups(comps: Sequence[Component]) -> tuple[np.ndarray, list[Optional[int]]]:
    """The tangent group of each component (one per parameter path) and its channel (``None``:
    a scalar, every image channel)."""
    order: dict[str, int] = {}
    group = np.array([order.setdefault(c.base, len(order)) for c in comps], np.int64)
    return group, [c.channel for c in comps]


def padded(k: int, compiled=()) -> int:
    """The program size for ``k`` unknowns: a compiled size in ``[k, max(8, 2k)]``, else k rounded up to 4."""
    fits = [size for size in compiled if k <= size <= max(8, 2 * k)]
    return min(fits) if fits else 4 * max(1, math.ceil(k / 4))


def tangent_count(g: int, compiled=()) -> int:
    """The tangents of a program for ``g`` tangent groups: ``g`` rounded up to a power of two, or a
    compiled count in ``[g, 2g)`` (a spare tangent costs about a render per call, a compile 15-20 s
    once and then nothing: the persistent cache keeps it)."""
    fits = [c for c in compiled if g <= c < 2 * g]
    return min(fits) if fits else 1 << (max(g, 1) - 1).bit_length()


@functools.lru_cache(maxsize=32)
def view_program(key: _SceneKey, layout: ViewLayout, render_kw: tuple, edges: tuple = ()):
    """``(x, idx, base, target, sqrtw, G, pixel, steps) -> (r, T, D, dropped)`` for one view, jit-compiled
    (cached).

    ``T[j] = (dr/dx) G[j]``: the plain-AD derivative (of the point samples) along each row of
    ``G``, one forward-mode tangent each. :class:`Problem` gives one row per fitted *parameter*
    (the three channels of a colour together) and splits the result into the Jacobian's
    columns by image channel: channel ``c`` of a colour (``rho``, ``rho_s``, ``rho_r``, ``rho_t``,
    light power or irradiance, ``ambient``, ``background``) reaches only channel ``c`` of the
    image, the shading being per channel and every branch choice carrying no derivative. A colour
    costs one tangent instead of three (the bundled scene's four parameters: 4 tangents, not 8;
    0.51 s against 0.74 s a Jacobian at 160x120, spp 4). ``edges`` lists the
    offsets of the ``eta`` entries whose *pixel* derivative ``D`` (one column each) is the
    central difference of the antialiased residual with common samples,
    ``(r(eta + h) - r(eta - h)) / 2h`` (see :mod:`jaxrt._edge`; ``h`` from ``steps``, one per
    edge, an argument: any step, one program), computed only where ``pixel`` is
    true (a ``lax.cond`` on an argument: zeros otherwise, at no cost), with both renders from
    one renderer body (``lax.map``). So one compiled program serves the value, the Jacobian and
    the pixel derivative, in both phases of a fit.
    """
    scene, kw = key.scene, dict(render_kw)
    sizes: set[tuple[int, int]] = set()  # the sizes of (x, G) compiled so far

    def params_of(full):
        return {name: full[o:o + math.prod(s)].reshape(s)
                for name, o, s in zip(layout.names, layout.offsets, layout.shapes)}

    def residual(x, idx, base, target, sqrtw):
        full = base.at[idx].set(x)
        image, info = jaxrt.render(scene, params_of(full), return_info=True, **kw)
        r = (sqrtw * (image - target)).ravel()
        return r, (r, info["dropped_weight"])

    def differences(x, idx, base, sqrtw, steps):
        full = base.at[idx].set(x)
        cols = []
        for off, step in zip(edges, steps):
            eta = full[off]
            # a step of at most a quarter of eta keeps it positive
            h = jnp.minimum(step, 0.25 * eta)
            images = jax.lax.map(lambda s: jaxrt.render(scene, params_of(full.at[off].add(s * h)), **kw),
                                 jnp.asarray([1.0, -1.0], eta.dtype))
            cols.append((sqrtw * (images[0] - images[1])).ravel() / (2.0 * h))
        return jnp.stack(cols, axis=1)

    @jax.jit
    def program(x, idx, base, target, sqrtw, G, pixel, steps):
        def along(t):
            return jax.jvp(lambda x: residual(x, idx, base, target, sqrtw), (x,), (t,), has_aux=True)

        # the primal does not depend on the tangent: computed once, as in jax.jacfwd
        r, jac, (_, dropped) = jax.vmap(along, out_axes=(None, 0, None))(G)
        if edges:
            D = jax.lax.cond(pixel, lambda: differences(x, idx, base, sqrtw, steps),
                             lambda: jnp.zeros((r.size, len(edges)), r.dtype))
        else:
            D = jnp.zeros((r.size, 0), r.dtype)
        return r, jac, D, dropped

    # kept on disk between processes (traced once per structure, ever) once the cache is on
    stored = jaxrt.Stored(program, "view", repr((str(key.key[0]), key.key[1], layout, render_kw, edges)),
                          packages=("fitting",))
    return stored, sizes


# ----------------------------------------------------------------------------- the problem


class Evaluation:
    """Residuals ``r`` (n,), Jacobian ``J`` (n, k) in user units, dropped path weight per view.
    ``pixel``: whether the ``eta`` columns of ``J`` are the pixel derivative (else plain AD)."""

    __slots__ = ("x", "r", "J", "dropped", "pixel", "J_ad")

    def __init__(self, x, r, J, dropped, pixel=False, J_ad=None):
        self.x, self.r, self.J, self.dropped, self.pixel = x, r, J, dropped, pixel
        self.J_ad = J if J_ad is None else J_ad  # the plain-AD Jacobian (the same program computes both)

    def plain(self) -> "Evaluation":
        """The same evaluation with the plain-AD Jacobian."""
        return Evaluation(self.x, self.r, self.J_ad, self.dropped)

    @property
    def loss(self) -> float:
        return 0.5 * float(np.dot(self.r, self.r))


class Problem:
    """The residual vector over all views as a function of the components' user-unit values.

    ``edge_paths``: the ``eta`` paths whose derivative can be taken as the pixel's
    (``evaluate(x, pixel=True)``), with the step of :func:`jaxrt._edge.auto_step`.
    Times every evaluation (``timing``): the first call of each program apart (it compiles).
    """

    def __init__(self, scenes, comps: Sequence[Component], targets, sqrtws, render_kw: dict,
                 edge_paths: Sequence[str] = ()):
        from jaxrt import _edge

        self.k = len(comps)
        self.group, self.channel = groups(comps)
        g = int(self.group.max()) + 1 if self.k else 0
        kw = tuple(sorted((a, b) for a, b in render_kw.items() if b is not None))
        dtype = jnp.result_type(float)
        self.dtype = dtype
        self.device = jax.devices()[0]
        self.edge_paths = tuple(edge_paths)
        # the component (column) of each edge path; eta is a scalar: one component
        self.edge_columns = [next(i for i, c in enumerate(comps) if c.base == p) for p in self.edge_paths]
        self.steps = {}
        self.views = []
        for scene, t, w in zip(scenes, targets, sqrtws):
            layout, base, idx = view_layout(scene, comps)
            spp = int(render_kw.get("spp") or scene.settings.spp)
            steps = [_edge.auto_step(scene, spp, p) for p in self.edge_paths]
            for p, h in zip(self.edge_paths, steps):
                self.steps[p] = min(self.steps.get(p, math.inf), h)
            edges = tuple(layout.offsets[layout.names.index(p)] for p in self.edge_paths)
            program, sizes = view_program(_SceneKey(scene), layout, kw, edges)
            size = padded(self.k, {a for a, _ in sizes})
            gsize = tangent_count(g, {b for a, b in sizes if a == size})
            idx = np.concatenate([idx, np.full(size - self.k, layout.size - 1, np.int32)])
            G = np.zeros((gsize, size))
            G[self.group, np.arange(self.k)] = 1.0
            self.views.append((program, sizes, (size, gsize), jnp.asarray(idx), jnp.asarray(base, dtype),
                               jnp.asarray(t, dtype), jnp.asarray(w, dtype), jnp.asarray(G, dtype)))
        self.sqrtw = np.concatenate([np.asarray(w).ravel() for w in sqrtws])
        self.n = self.sqrtw.size
        self.n_used = int(np.count_nonzero(self.sqrtw))
        self.shapes = [np.shape(t) for t in targets]
        self.h = np.array([self.steps[p] for p in self.edge_paths], dtype)  # the difference steps
        # which entries of a column the tangent of its group fills: a colour channel's own image
        # channel (residuals are (H, W, 3) raveled), every entry for a scalar
        chan = np.arange(self.n) % 3
        self.column_mask = np.stack([np.ones(self.n, bool) if c is None else chan == c for c in self.channel],
                                    axis=1) if self.k else np.zeros((self.n, 0), bool)
        self.timing = {"first_call_s": 0.0, "compile": {}, "calls": 0, "render_s": 0.0, "pixel_calls": 0}

    def evaluate(self, x, pixel: bool = False) -> Evaluation:
        """Residuals, Jacobian (n, k) and dropped path weight per view at user-unit values ``x``;
        with ``pixel`` the edge paths' columns are their pixel derivative, with the difference
        steps :attr:`steps` (from the pixel footprint)."""
        x = np.asarray(x, np.float64)
        pixel = bool(pixel and self.edge_paths)
        rs, js, ads, dropped = [], [], [], []
        row = 0
        with jax.default_device(self.device):
            for program, sizes, size, idx, base, t, w, G in self.views:
                xp = np.concatenate([x, np.zeros(size[0] - self.k)]).astype(self.dtype)
                t0 = time.perf_counter()
                with jaxrt.CompileCounter() as counter:
                    r, T, D, d = program(xp, idx, base, t, w, G, np.bool_(pixel), self.h)
                    r, T, D = np.asarray(r), np.asarray(T), np.asarray(D)
                # a colour channel's column is its group's tangent in that image channel
                jac = np.where(self.column_mask[row:row + r.size], T[self.group].T, 0.0)
                row += r.size
                elapsed = time.perf_counter() - t0
                if counter.programs:  # compiled (or loaded from the persistent cache) in this call
                    self.timing["first_call_s"] += elapsed
                    for name, sec in counter.programs:
                        self.timing["compile"][name] = self.timing["compile"].get(name, 0.0) + sec
                    self.timing["compile"]["trace+lower"] = (self.timing["compile"].get("trace+lower", 0.0)
                                                             + counter.trace_s + counter.lower_s)
                else:
                    self.timing["render_s"] += elapsed
                    self.timing["calls"] += 1
                    self.timing["pixel_calls"] += int(pixel)
                ads.append(jac)
                if pixel:
                    jac = jac.copy()
                    jac[:, self.edge_columns] = D
                rs.append(r), js.append(jac), dropped.append(float(d))
                sizes.add(size)
        J = np.concatenate(js)
        return Evaluation(x, np.concatenate(rs), J, dropped, pixel, np.concatenate(ads) if pixel else J)

    def images(self, ev: Evaluation) -> list[np.ndarray]:
        """Weighted residual images per view (masked pixels 0), from an evaluation."""
        out, off = [], 0
        for shape in self.shapes:
            size = math.prod(shape)
            out.append(ev.r[off:off + size].reshape(shape))
            off += size
        return out


def render(scene: jaxrt.Scene, values: dict, *, spp=None, max_depth=None, render_options=None,
           edge_paths: Sequence[str] = ()) -> np.ndarray:
    """Render ``scene`` with ``values`` (by parameter path) through the program a fit of those paths uses
    (``edge_paths``: the fit's, see :func:`fitting._fit.edge_paths`).

    A target made this way costs no compilation of its own when the same paths are fitted next.
    """
    from ._params import components, initial_values

    comps = components(list(values), scene.params)
    initial_values(comps, scene.params, values)  # checks the values' keys and shapes
    x = []
    for c in comps:  # exact values (a fit's start would be nudged off the bounds)
        raw = np.asarray(values[c.path], np.float64)
        x.append(float(raw if raw.ndim == 0 else raw[c.channel if c.channel is not None else 0]))
    cam = scene.camera
    zero = np.zeros((cam.height, cam.width, 3))
    kw = dict(render_options or {}, spp=spp, max_depth=max_depth)
    problem = Problem([scene], comps, [zero], [np.ones_like(zero)], kw, edge_paths)
    return problem.images(problem.evaluate(x))[0]
