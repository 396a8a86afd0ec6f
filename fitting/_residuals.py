"""Residuals ``sqrt(w) (render - target)`` per pixel and channel, and their forward-mode Jacobian.

The *view programs* (two per scene content, varied parameter set and render options,
:func:`view_programs`): the *value* ``x -> r``, the residual alone, and the *Jacobian*
``x -> (r, J)``, with its forward-mode Jacobian in user units (one tangent per fitted parameter,
a colour's channels split by image channel). The pixel derivative of a refracting ``eta``
(:meth:`Problem.with_pixel`) is two values. They are cached by the scene's content, so fits
with other start values, other solvers or other parameters of the same scene reuse them, and
JAX's persistent cache (:func:`jaxrt.enable_cache`) keeps them between processes; each
compiles at its first call, so a fit pays only for the one it uses.
``x`` is padded with inert slots (free: a slot is a scalar) to a multiple of 4, or to the size
of an already compiled program of at most twice the slots. The tangents are not free (each is
about as costly as the render itself: at 160x120, spp 4, the glass checker's Jacobian takes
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
from typing import Any, NamedTuple, Optional, Sequence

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


def view_image(scene: jaxrt.Scene, params: dict, render_kw: dict, record: Optional[jaxrt.Record] = None):
    """A view's image at ``params`` inside a fit's program, and the path weight its wavefront
    dropped: the shading of its ``record`` (:func:`jaxrt.shade`; ``params`` move no ray) where it
    has one, else the render. Scalar and texture fits both compute their residuals through it."""
    if record is not None:
        return jaxrt.shade(scene, record, params), record.dropped
    image, info = jaxrt.render(scene, params, return_info=True, **render_kw)
    return image, info["dropped_weight"]


def record_structure(trace, arg: jax.ShapeDtypeStruct):
    """The pytree structure of ``trace(arg)``'s records (their plans), found without running it:
    a fit's programs take a record's arrays and rebuild it inside (only when they are traced)."""
    return jax.tree.structure(jax.eval_shape(trace, arg))


class ViewPrograms(NamedTuple):
    """The compiled programs of one view (:func:`view_programs`) and the sizes of ``(x, G)``
    the Jacobian program has been called with so far."""

    value: Any  # (x, idx, base, target, sqrtw, *record) -> (r, dropped)
    jacobian: Any  # (x, idx, base, target, sqrtw, G, *record) -> (r, T, dropped)
    sizes: set
    # (base) -> the record's arrays (``jaxrt.trace``), which value and jacobian take after their
    # own arguments; None where the fitted parameters move rays (they render whole)
    trace: Any = None


@functools.lru_cache(maxsize=32)
def view_programs(key: _SceneKey, layout: ViewLayout, render_kw: tuple, once: bool = False) -> ViewPrograms:
    """The value and the Jacobian program of one view, jit-compiled (cached) and kept on disk
    between processes (:class:`jaxrt.Stored`) once the cache is on.

    ``value(x, idx, base, target, sqrtw) -> (r, dropped)``: the residual alone (the render and
    nothing else). ``jacobian(x, idx, base, target, sqrtw, G) -> (r, T, dropped)``: the residual
    and ``T[j] = (dr/dx) G[j]``, the plain-AD derivative (of the point samples) along each row
    of ``G``, one forward-mode tangent each. :class:`Problem` gives one row per fitted
    *parameter* (the three channels of a colour together) and splits the result into the
    Jacobian's columns by image channel: channel ``c`` of a colour (``rho``, ``rho_s``,
    ``rho_r``, ``rho_t``, light power, irradiance or radiance, ``ambient``, ``background``) reaches only
    channel ``c`` of the image, the shading being per channel and every branch choice carrying
    no derivative. A colour costs one tangent instead of three (the bundled scene's four
    parameters: 4 tangents, not 8; 0.51 s against 0.74 s a Jacobian at 160x120, spp 4).

    Why two programs and not one: a value costs about 0.7 of a Jacobian of one tangent (0.11-0.15 s
    against 0.17-0.20 s for the glass checker at 160x120, spp 4, max_depth 5), and a third of a
    one-unknown fit's evaluations need the value alone (its scan of the interval, the pixel
    derivative's two renders); the two together compile in the time one program holding both
    took (a cold one-eta fit's first calls: 20.2 s either way) and load from the persistent
    cache as fast; a fit that needs no value (no refraction fitted, more than one unknown)
    never compiles it. Both take the parameters as values (any start, any step, one program).

    ``once`` (no fitted parameter moves a ray: :func:`jaxrt.ray_parameters`): the view's rays are
    traced once, at the layout's base values (``trace(base) -> record``, :func:`jaxrt.trace`, every
    parameter of the layout varied), and the value and the Jacobian only shade that record
    (:func:`jaxrt.shade`): their programs hold no intersection and no host callback, and each
    evaluation costs the shading alone.
    """
    scene, kw = key.scene, dict(render_kw)
    moving = set(jaxrt.ray_parameters(scene, layout.names, kw.get("max_depth"))) if once else set()

    def params_of(full, skip=()):
        return {name: full[o:o + math.prod(s)].reshape(s)
                for name, o, s in zip(layout.names, layout.offsets, layout.shapes) if name not in skip}

    def traced(base):
        return jaxrt.trace(scene, params_of(base), varied=layout.names, **kw)

    record_tree = functools.cache(lambda: record_structure(traced, jax.ShapeDtypeStruct((layout.size,), jnp.result_type(float))))

    def residual(x, idx, base, target, sqrtw, record):
        full = base.at[idx].set(x)
        record = jax.tree.unflatten(record_tree(), record) if record else None
        image, dropped = view_image(scene, params_of(full, moving), kw, record)
        r = (sqrtw * (image - target)).ravel()
        return r, (r, dropped)

    @jax.jit
    def value(x, idx, base, target, sqrtw, *record):
        r, (_, dropped) = residual(x, idx, base, target, sqrtw, record)
        return r, dropped

    @jax.jit
    def jacobian(x, idx, base, target, sqrtw, G, *record):
        def along(t):
            return jax.jvp(lambda x: residual(x, idx, base, target, sqrtw, record), (x,), (t,), has_aux=True)

        # the primal does not depend on the tangent: computed once, as in jax.jacfwd
        r, jac, (_, dropped) = jax.vmap(along, out_axes=(None, 0, None))(G)
        return r, jac, dropped

    # kept on disk between processes (traced once per structure, ever) once the cache is on
    what = repr((str(key.key[0]), key.key[1], layout, render_kw, once))
    stored = lambda f, name: jaxrt.Stored(f, name, what, packages=("fitting",))
    trace = stored(jax.jit(lambda base: tuple(jax.tree.leaves(traced(base)))), "trace") if once else None
    return ViewPrograms(stored(value, "value"), stored(jacobian, "view"), set(), trace)


# ----------------------------------------------------------------------------- the problem


class Evaluation:
    """Residuals ``r`` (n,), Jacobian ``J`` (n, k) in user units (``None``: a value alone, see
    :meth:`Problem.value`), dropped path weight per view. ``pixel``: whether the ``eta`` columns
    of ``J`` are the pixel derivative (else plain AD)."""

    __slots__ = ("x", "r", "J", "dropped", "pixel", "J_ad")

    def __init__(self, x, r, J, dropped, pixel=False, J_ad=None):
        self.x, self.r, self.J, self.dropped, self.pixel = x, r, J, dropped, pixel
        self.J_ad = J if J_ad is None else J_ad  # the plain-AD Jacobian (the pixel columns replace its eta columns)

    def plain(self) -> "Evaluation":
        """The same evaluation with the plain-AD Jacobian."""
        return Evaluation(self.x, self.r, self.J_ad, self.dropped)

    @property
    def loss(self) -> float:
        return 0.5 * float(np.dot(self.r, self.r))


class Problem:
    """The residual vector over all views as a function of the components' user-unit values.

    ``edge_paths``: the ``eta`` paths whose derivative can be taken as the pixel's
    (``evaluate(x, pixel=True)``), with the step of :func:`jaxrt.edge_step`.
    Times every evaluation (``timing``): the first call of each program apart (it compiles, or
    loads from the persistent cache). ``timing["calls"]`` counts the renders after those (a
    Jacobian or a value each), ``value_calls`` those of the value program, ``pixel_calls`` the
    evaluations with the pixel derivative.
    """

    def __init__(self, scenes, comps: Sequence[Component], targets, sqrtws, render_kw: dict,
                 edge_paths: Sequence[str] = ()):
        self.timing = {"first_call_s": 0.0, "compile": {}, "calls": 0, "render_s": 0.0, "pixel_calls": 0,
                       "value_calls": 0}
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
            steps = [jaxrt.edge_step(scene, spp, p) for p in self.edge_paths]
            for p, h in zip(self.edge_paths, steps):
                self.steps[p] = min(self.steps.get(p, math.inf), h)
            # a fit's programs run again in other processes: no host callback (Embree) under "auto"
            accel = jaxrt.search_route(scene, render_kw.get("accel") or "auto", cacheable=True)
            view_kw = tuple(sorted(dict(kw, accel=accel).items()))
            # no fitted parameter moves a ray: the rays are traced once and then only shaded
            once = not {c.base for c in comps} & set(jaxrt.ray_parameters(scene, layout.names, render_kw.get("max_depth")))
            programs = view_programs(_SceneKey(scene), layout, view_kw, once)
            size = padded(self.k, {a for a, _ in programs.sizes})
            gsize = tangent_count(g, {b for a, b in programs.sizes if a == size})
            idx = np.concatenate([idx, np.full(size - self.k, layout.size - 1, np.int32)])
            G = np.zeros((gsize, size))
            G[self.group, np.arange(self.k)] = 1.0
            base = jnp.asarray(base, dtype)
            record = self._call(programs.trace, (base,), False, keep=True) if programs.trace else ()
            self.views.append((programs, (size, gsize), jnp.asarray(idx), base,
                               jnp.asarray(t, dtype), jnp.asarray(w, dtype), jnp.asarray(G, dtype), record))
        self.sqrtw = np.concatenate([np.asarray(w).ravel() for w in sqrtws])
        self.n = self.sqrtw.size
        self.n_used = int(np.count_nonzero(self.sqrtw))
        self.shapes = [np.shape(t) for t in targets]
        self.h = np.array([self.steps[p] for p in self.edge_paths], np.float64)  # the difference steps
        # which entries of a column the tangent of its group fills: a colour channel's own image
        # channel (residuals are (H, W, 3) raveled), every entry for a scalar
        chan = np.arange(self.n) % 3
        self.column_mask = np.stack([np.ones(self.n, bool) if c is None else chan == c for c in self.channel],
                                    axis=1) if self.k else np.zeros((self.n, 0), bool)

    def _call(self, program, args, value: bool, keep: bool = False):
        """One program call, timed: its outputs as host arrays (``keep``: as they are, on the device)."""
        t0 = time.perf_counter()
        with jaxrt.CompileCounter() as counter:
            out = program(*args)
            out = jax.block_until_ready(tuple(out)) if keep else tuple(np.asarray(o) for o in out)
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
            self.timing["value_calls"] += int(value)
        return out

    def _padded(self, x, size: int) -> np.ndarray:
        return np.concatenate([np.asarray(x, np.float64), np.zeros(size - self.k)]).astype(self.dtype)

    def evaluate(self, x, pixel: bool = False) -> Evaluation:
        """Residuals, Jacobian (n, k) and dropped path weight per view at user-unit values ``x``;
        with ``pixel`` the edge paths' columns are their pixel derivative (:meth:`with_pixel`)."""
        x = np.asarray(x, np.float64)
        rs, js, dropped = [], [], []
        row = 0
        with jax.default_device(self.device):
            for programs, size, idx, base, t, w, G, record in self.views:
                r, T, d = self._call(programs.jacobian, (self._padded(x, size[0]), idx, base, t, w, G, *record), False)
                # a colour channel's column is its group's tangent in that image channel
                js.append(np.where(self.column_mask[row:row + r.size], T[self.group].T, 0.0))
                row += r.size
                rs.append(r), dropped.append(float(d))
                programs.sizes.add(size)
        ev = Evaluation(x, np.concatenate(rs), np.concatenate(js), dropped)
        return self.with_pixel(ev) if pixel and self.edge_paths else ev

    def value(self, x) -> Evaluation:
        """Residuals and dropped path weight at ``x``, no Jacobian (``J`` is ``None``): the value
        program, about 0.7 of the cost of a Jacobian of one tangent."""
        x = np.asarray(x, np.float64)
        rs, dropped = [], []
        with jax.default_device(self.device):
            for programs, size, idx, base, t, w, _, record in self.views:
                r, d = self._call(programs.value, (self._padded(x, size[0]), idx, base, t, w, *record), True)
                rs.append(r), dropped.append(float(d))
        return Evaluation(x, np.concatenate(rs), None, dropped)

    def with_pixel(self, ev: Evaluation) -> Evaluation:
        """``ev`` (a plain evaluation) with the edge paths' columns replaced by their pixel
        derivative: the central difference of the antialiased residual with common samples,
        ``(r(eta + h) - r(eta - h)) / (eta_+ - eta_-)``, two values per edge path (``h`` the
        difference step :attr:`steps`, at most a quarter of eta, which keeps it positive;
        ``eta_+-`` the values rendered, in the render's precision), as ``jaxrt.render(edge_grad="fd")`` differentiates."""
        if ev.pixel or not self.edge_paths:
            return ev
        J = ev.J.copy()
        for c, step in zip(self.edge_columns, self.h):
            h = min(float(step), 0.25 * float(ev.x[c]))
            up, down = ev.x.copy(), ev.x.copy()
            up[c] += h
            down[c] -= h
            rp, rm = self.value(up).r, self.value(down).r
            span = float(self.dtype.type(up[c])) - float(self.dtype.type(down[c]))  # as rendered
            J[:, c] = (rp - rm) / span
        self.timing["pixel_calls"] += 1
        return Evaluation(ev.x, ev.r, J, ev.dropped, True, ev.J)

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
    """Render ``scene`` with ``values`` (by parameter path) through a program that a fit of those
    paths uses (``edge_paths``: the fit's, see :func:`fitting._fit.edge_paths`): the value program
    where such a fit uses it (one unknown, or a pixel derivative), else the Jacobian program.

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
    uses_value = bool(edge_paths) or len(comps) == 1
    return problem.images(problem.value(x) if uses_value else problem.evaluate(x))[0]
