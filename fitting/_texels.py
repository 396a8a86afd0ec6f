"""Fits with textures: every texel an unknown (``floor.rho`` of shape (H, W, 3) is ``3 H W`` of
them), so nothing here forms a Jacobian.

* ``"lm"`` (the default): projected, matrix-free Levenberg-Marquardt. Each step solves
  ``(J_F^T J_F + mu D) delta = -g_F`` by conjugate gradients (lineax ``CG``, preconditioned with
  ``D^-1``) on products with ``J`` (``jax.linearize``, forward mode) and ``J^T`` (its transpose),
  over the free unknowns ``F`` (seen, and not held at a bound by the gradient). ``D`` is
  ``diag(J^T J)`` by probing (:func:`_probes`: 9 to 25 products for any texture size), floored at
  ``DIAG_FLOOR`` of its largest entry: Marquardt's scale-free damping, and a Jacobi
  preconditioner that lets CG converge for texels seen weakly (in shadow, at grazing angles, in
  a mirror) as fast as for the others. The step is clipped into the box and kept where it lowers
  the loss (``mu`` falls), else ``mu`` grows and the step is solved again. The whole step (the
  render of every view, one ``render_batch`` where the views share a structure, its
  linearization and transpose, the probes and the CG loop) is one compiled program, which also
  returns the loss: nothing else is compiled for an LM fit.
* ``"lbfgs"``: optimistix's L-BFGS on ``0.5 |r|^2`` in the unconstrained variables of
  :mod:`fitting._params` (a sigmoid into the bounds), the render's gradient by reverse mode.

Bounds: texels of a colour field in ``[0, 1]`` (``bounds`` as for scalars); scalar parameters
beside a texture keep their usual bounds. A texel that no view sees (its column of ``J`` is
zero at the start: ``|J^T 1| + |J^T s| = 0`` for a random sign vector ``s``) stays at its start
and is reported. ``prior``: ``"smooth"`` adds ``sqrt(w) (t_a - t_b)`` for every pair of
neighbouring texels, ``"tv"`` adds ``sqrt(w) ((t_a - t_b)^2 + eps^2)^(1/4)`` (a smoothed total
variation, ``eps = 1e-3``), so the loss gains ``0.5 w sum (t_a - t_b)^2`` or about
``0.5 w sum |t_a - t_b|``.

Standard errors (LM only, up to ``STDERR_MAX_UNKNOWNS`` free unknowns): ``sigma
sqrt(diag((J_F^T J_F)^-1))`` with ``J^T J`` rebuilt from the last step's probe products
(:func:`_stderr`); per texel an array like the texture, NaN where a texel is unseen or at a bound.

An LM fit that runs longer than ``PROGRESS_AFTER_S`` shows a tqdm bar (steps, loss) on stderr.
"""

from __future__ import annotations

import functools
import sys
import time
from typing import Optional

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from tqdm import tqdm

import jaxrt

from . import _params
from ._params import FitError, texture_paths
from ._residuals import _SceneKey, record_structure, view_image

TEXTURE_SOLVERS = ("lm", "lbfgs")
PRIORS = ("smooth", "tv")
TV_EPS = 1e-3
CG_STEPS = 200  # conjugate-gradient iterations per LM step at most
CG_RTOL = 1e-6
DIAG_FLOOR = 1e-8  # of the largest diagonal entry of J^T J: the smallest damping and preconditioner entry
STDERR_MAX_UNKNOWNS = 4096  # free unknowns up to which texture fits report standard errors
PROGRESS_AFTER_S = 5.0  # an LM fit shows a progress bar once it has run this long


def parse_prior(prior) -> Optional[tuple[str, float]]:
    """``"tv=1e-3"``, ``"smooth=0.01"``, ``("tv", 1e-3)`` or None -> ``(kind, weight)`` or None."""
    if prior is None:
        return None
    if isinstance(prior, str):
        kind, _, w = prior.partition("=")
        try:
            weight = float(w)
        except ValueError:
            raise FitError(f"prior {prior!r}: expected kind=weight, e.g. tv=1e-3 or smooth=1e-2") from None
    else:
        kind, weight = prior
    if kind not in PRIORS:
        raise FitError(f"prior {kind!r}: choose one of {', '.join(PRIORS)}")
    if not (np.isfinite(weight) and weight >= 0):
        raise FitError(f"prior {kind}: the weight must be a finite number >= 0, got {weight!r}")
    return kind, float(weight)


class _Layout:
    """Where each unknown lives in the flat vector ``x`` (user units): the textures' texels, then
    the scalar components."""

    def __init__(self, scene: jaxrt.Scene, tex_paths, comps, init, bounds):
        self.tex = []  # (path, shape, offset)
        x0, lo, hi = [], [], []
        offset = 0
        init, bounds = dict(init or {}), dict(bounds or {})
        for path in tex_paths:
            shape = np.shape(scene.params[path])
            start = np.asarray(scene.params[path], np.float64)
            if path in init:
                try:
                    start = np.broadcast_to(np.asarray(init.pop(path), np.float64), shape).copy()
                except ValueError:
                    raise FitError(f"init {path}: expected a number, a colour or an array of shape {shape}") from None
            c = _params.default_constraint(path)
            b_lo, b_hi = c.lo, c.hi
            if path in bounds:
                b = bounds.pop(path)
                b_lo, b_hi = (float(b[0]), np.inf if b[1] is None else float(b[1])) if isinstance(b, (tuple, list)) \
                    else (c.lo, float(b))
            if not np.all(np.isfinite(start)):
                raise FitError(f"init {path}: texels must be finite")
            self.tex.append((path, shape, offset))
            size = int(np.prod(shape))
            x0.append(np.clip(start, b_lo, b_hi).ravel())
            lo.append(np.full(size, b_lo)), hi.append(np.full(size, b_hi))
            offset += size
        self.n_texels = offset
        self.comps = comps
        if comps:
            xs, nudged = _params.initial_values(comps, scene.params, init or None)
            self.warnings = nudged
            x0.append(np.asarray(xs, np.float64))
            lo.append(np.array([c.constraint.lo for c in comps]))
            hi.append(np.array([c.constraint.hi for c in comps]))
        else:
            if init:
                raise FitError(f"init names {', '.join(init)}, which is not being fitted")
            self.warnings = []
        self.x0, self.lo, self.hi = (np.concatenate(a) for a in (x0, lo, hi))

    @property
    def spec(self) -> tuple:
        """What the compiled programs depend on (hashable)."""
        return tuple(self.tex), tuple(c.name for c in self.comps), self.n_texels

    def values(self, x) -> dict:
        return _values(self.spec, x)

    def by_path(self, x) -> dict:
        x = np.asarray(x, np.float64)
        out = {path: x[o:o + int(np.prod(shape))].reshape(shape) for path, shape, o in self.tex}
        if self.comps:
            out.update(_params.by_path(self.comps, x[self.n_texels:]))
        return out


def _values(spec, x) -> dict:
    """The render's overrides at ``x`` (``spec``: :attr:`_Layout.spec`)."""
    tex, names, n_texels = spec
    out = {path: x[o:o + int(np.prod(shape))].reshape(shape) for path, shape, o in tex}
    for k, name in enumerate(names):
        out[name] = x[n_texels + k]
    return out


def _prior_residuals(spec, x, tv, sqrt_w):
    """The prior's residuals for every pair of neighbouring texels: ``sqrt_w d`` (smooth) or
    ``sqrt_w (d^2 + eps^2)^(1/4)`` (``tv``; both traced values, so one program serves every
    prior and none, with ``sqrt_w = 0``)."""
    out = []
    for path, shape, o in spec[0]:
        t = x[o:o + int(np.prod(shape))].reshape(shape)
        for d in (t[:, 1:] - t[:, :-1], t[1:] - t[:-1]):
            d = d.ravel()
            out.append(sqrt_w * jnp.where(tv, jnp.sqrt(jnp.sqrt(d * d + TV_EPS ** 2)), d))
    return jnp.concatenate(out) if out else jnp.zeros((0,), x.dtype)


def _colours(n: int) -> np.ndarray:
    """Colours of ``n`` cells on a cycle (a texture's rows or columns wrap) such that two cells of
    one colour are at least 3 apart: ``i % 3``, and the ``n % 3`` cells past the last whole
    period (all of them when ``n < 3``) each a colour of its own (3, 4)."""
    i = np.arange(n)
    base = 3 * (n // 3)
    return np.where(i < base, i % 3, 3 + i - base)


def _texel_colours(h: int, w: int) -> np.ndarray:
    """The probe index (0, 1, ...) of each texel of an ``h x w`` texture: 9 classes when both are
    multiples of 3, at most 25; any two texels of a class are at least 3 apart, wrapping."""
    pair = _colours(h)[:, None] * 5 + _colours(w)[None, :]
    return np.unique(pair, return_inverse=True)[1].reshape(h, w)


def _probes(spec) -> np.ndarray:
    """Probe vectors (P, n) whose products with ``J^T J`` give its diagonal: the texels of a
    texture in classes by position (:func:`_texel_colours`; all channels of a texel in one
    probe: they share no residual), so that two texels of one probe are at least 3 apart and
    share no pixel where a pixel's footprint spans at most two texels (a bilinear lookup reads a
    2x2 block; a wider footprint, a mirror or another texture on the same pixel only adds to the
    estimate, which serves as damping and preconditioner); one probe per scalar unknown."""
    tex, names, n_texels = spec
    n = n_texels + len(names)
    colours = [_texel_colours(h, w) for _, (h, w, _), _ in tex]
    n_tex = max((int(c.max()) + 1 for c in colours), default=0)
    out = np.zeros((n_tex + len(names), n))
    for (path, (h, w, c), o), colour in zip(tex, colours):
        flat = np.repeat(colour[:, :, None], c, axis=2).ravel()
        out[flat, o + np.arange(h * w * c)] = 1.0
    for k in range(len(names)):
        out[n_tex + k, n_texels + k] = 1.0
    return out


BATCH_OPTIONS = ("spp", "max_depth", "sampler", "seed", "fresnel", "branching", "capacity")


def _batchable(scenes, opts) -> bool:
    """Whether the views render as one :func:`jaxrt.render_batch`: several scenes of one
    structure (shapes, materials, lights, image size and settings; other cameras or values)
    and only the render options it takes (no ``accel``, no ``tile``)."""
    if len(scenes) < 2 or set(opts) - set(BATCH_OPTIONS):
        return False
    return jaxrt.batch_mismatch(scenes) is None


def _stderr(spec, free, prods, loss, n_used, noise_sigma, warnings) -> Optional[np.ndarray]:
    """Standard errors of the unknowns ``sigma sqrt(diag((J_F^T J_F)^-1))`` over the free ones
    ``F`` (seen, strictly inside their bounds; the others get NaN), with ``J^T J`` rebuilt from
    the probe products of the last step (``prods``: ``J^T J z_k`` for the probes of
    :func:`_probes`): a texel's entries with the texels of its 3 x 3 neighbourhood (same channel,
    wrapping at the borders) are read from its colour's product, exact wherever a pixel's
    footprint spans at most two texels and no mirror or scalar couples texels farther apart; a
    scalar's column is exact. ``sigma`` is ``noise_sigma``, else estimated as
    ``sqrt(2 loss / (n - |F|))`` (the prior's residuals counted in the loss). ``None`` (with a
    warning) past ``STDERR_MAX_UNKNOWNS`` free unknowns."""
    tex, names, n_texels = spec
    n, k = n_texels + len(names), int(free.sum())
    if k > STDERR_MAX_UNKNOWNS:
        warnings.append(f"standard errors are not computed for more than {STDERR_MAX_UNKNOWNS} free unknowns "
                        f"({k} here): (J^T J)^-1 would be too large to form")
        return None
    idx = np.flatnonzero(free)
    pos = np.full(n, -1)
    pos[idx] = np.arange(k)
    pairs = []  # (row, column, value) of J^T J among the free unknowns
    for _, (h, w, c), o in tex:
        i, j, ch = (a.ravel() for a in np.meshgrid(np.arange(h), np.arange(w), np.arange(c), indexing="ij"))
        col, colour = o + (i * w + j) * c + ch, _texel_colours(h, w)[i, j]  # the texel whose column is read
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                row = o + (((i + di) % h) * w + (j + dj) % w) * c + ch
                keep = free[row] & free[col]
                pairs.append(np.stack([pos[row[keep]], pos[col[keep]], prods[colour[keep], row[keep]]]))
    a_mat = np.zeros((k, k))
    if pairs:
        r, cl, v = np.concatenate(pairs, axis=1)
        _, first = np.unique(np.stack([r, cl]), axis=1, return_index=True)  # small textures: a wrapped neighbour repeats
        a_mat[r[first].astype(int), cl[first].astype(int)] = v[first]
    a_mat = 0.5 * (a_mat + a_mat.T)
    n_tex = len(prods) - len(names)  # the scalars' probes come last
    for q in range(len(names)):  # a scalar's probe is one-hot: its column (and row) exactly
        if free[n_texels + q]:
            p = pos[n_texels + q]
            a_mat[:, p] = a_mat[p, :] = prods[n_tex + q][idx]
    dof = n_used - k
    if noise_sigma is not None:
        sigma2 = float(noise_sigma) ** 2
    elif dof > 0:
        sigma2 = 2.0 * float(loss) / dof
    else:
        warnings.append("standard errors are not computed: no more residuals than free unknowns")
        return None
    out = np.full(n, np.nan)
    if k:
        cov = np.linalg.pinv(a_mat, hermitian=True)
        out[idx] = np.sqrt(np.maximum(np.diag(cov), 0.0) * sigma2)
    return out


def _traced(scenes, vals, opts) -> list:
    """Each view's record (:func:`jaxrt.trace`) at the values ``vals``, every one of them varied."""
    return [jaxrt.trace(s, vals, **opts) for s in scenes]


@functools.lru_cache(maxsize=8)
def _programs(keys: tuple, spec: tuple, kw: tuple, once: bool = False):
    """The compiled programs of a texture fit: ``loss``, ``seen`` and the LM ``step``, for the
    scenes ``keys`` (by content), the layout ``spec`` and the render options ``kw``. Targets,
    weights, the prior, bounds and damping are arguments: a second fit of the same scenes
    compiles nothing. ``once`` (no fitted parameter moves a ray): the views are shaded from
    their records (``a["records"]``, each view's :func:`jaxrt.trace` arrays), no ray intersected."""
    scenes = [k.scene for k in keys]
    opts = dict(kw)
    probes = jnp.asarray(_probes(spec))

    batched = _batchable(scenes, opts)

    record_trees = functools.cache(lambda: record_structure(
        lambda x: _traced(scenes, _values(spec, x), opts), jax.ShapeDtypeStruct((spec[2] + len(spec[1]),), jnp.result_type(float))))

    def data(x, tgts, sws, records=None):
        vals = _values(spec, x)
        if records:  # shaded from the views' records
            recs = jax.tree.unflatten(record_trees(), records)
            return jnp.concatenate([(w * (view_image(s, vals, opts, rec)[0] - t)).ravel()
                                    for s, rec, t, w in zip(scenes, recs, tgts, sws)])
        if batched:  # one vmapped render of every view: one render's program to compile, not one per view
            images = jaxrt.render_batch(scenes, vals, **opts)
            return jnp.concatenate([(w * (images[i] - t)).ravel() for i, (t, w) in enumerate(zip(tgts, sws))])
        return jnp.concatenate([(w * (view_image(s, vals, opts)[0] - t)).ravel() for s, t, w in zip(scenes, tgts, sws)])

    def residuals(x, a):
        return jnp.concatenate([data(x, a["tgts"], a["sws"], a.get("records")),
                                _prior_residuals(spec, x, a["tv"], a["sqrt_w"])])

    loss = jax.jit(lambda x, a: 0.5 * jnp.sum(residuals(x, a) ** 2))

    def on_data(r):
        """True for the residuals of the views (then come the prior's)."""
        n_prior = sum((h * (w - 1) + (h - 1) * w) * c for _, (h, w, c), _ in spec[0])
        return jnp.arange(r.shape[0]) < r.shape[0] - n_prior

    def seen_cotangents(r):
        """The cotangents of the seen test: ones and random signs on the views' residuals, zero on
        the prior's (``|J_data^T 1| + |J_data^T s| > 0`` where some residual of a view depends on
        an unknown)."""
        m = on_data(r)
        s = jnp.where(jax.random.bernoulli(jax.random.key(1), 0.5, r.shape), 1.0, -1.0).astype(r.dtype)
        return jnp.stack([jnp.where(m, 1.0, 0.0).astype(r.dtype), jnp.where(m, s, 0.0)])

    @jax.jit
    def seen(x, a):
        """Which unknowns some residual of the data depends on (:func:`seen_cotangents`)."""
        r, jvp = jax.linearize(lambda x: residuals(x, a), x)
        vjp = jax.linear_transpose(jvp, x)
        ones, s = jax.vmap(lambda v: vjp(v)[0])(seen_cotangents(r))
        return (jnp.abs(ones) + jnp.abs(s)) > 0

    @jax.jit
    def step(x, mu, a):
        """At ``x``: the loss, the norm of the projected gradient, the seen unknowns, and the
        LM candidate for the damping ``mu``."""
        lo, hi = a["lo"], a["hi"]
        r, jvp = jax.linearize(lambda x: residuals(x, a), x)
        vjp = jax.linear_transpose(jvp, x)
        jt = lambda v: vjp(v)[0]
        # every product with J^T but those of the CG loop in one batched transpose (one copy of
        # the transposed render to compile): the gradient, the seen test (as in ``seen``) and
        # the probes of diag(J^T J) (_probes: one per colour class)
        cots = jnp.concatenate([r[None], seen_cotangents(r), jax.vmap(jvp)(probes)])
        out = jax.vmap(jt)(cots)
        g, is_seen = out[0], (jnp.abs(out[1]) + jnp.abs(out[2])) > 0
        # free: seen, and not held at a bound by the gradient
        free = is_seen & ~((x <= lo) & (g > 0)) & ~((x >= hi) & (g < 0))
        mask = lambda v: jnp.where(free, v, 0.0)
        # the diagonal, floored so that a barely seen unknown is damped and preconditioned
        # like a weakly seen one
        d = jnp.abs(jnp.sum(probes * out[3:], axis=0))
        d = jnp.where(free, jnp.maximum(d, DIAG_FLOOR * jnp.max(jnp.where(free, d, 0.0))), 1.0)
        d = jnp.where(d > 0, d, 1.0)
        # Marquardt's damping (mu diag(J^T J)); CG preconditioned with the inverse diagonal (Jacobi)
        op = lx.FunctionLinearOperator(lambda v: mask(jt(jvp(mask(v)))) + mu * d * v,
                                       jax.ShapeDtypeStruct(x.shape, x.dtype), tags=lx.positive_semidefinite_tag)
        pre = lx.TaggedLinearOperator(lx.DiagonalLinearOperator(1.0 / ((1.0 + mu) * d)), lx.positive_semidefinite_tag)
        sol = lx.linear_solve(op, -mask(g), lx.CG(rtol=CG_RTOL, atol=0.0, max_steps=CG_STEPS), throw=False,
                              options={"preconditioner": pre})
        return (0.5 * jnp.sum(r * r), jnp.linalg.norm(mask(g)), is_seen, jnp.clip(x + mask(sol.value), lo, hi),
                out[3:])

    # kept on disk between processes once the cache is on (a warm fit traces none of them)
    key = repr(([(str(k.key[0]), k.key[1]) for k in keys], spec, kw, once))
    return tuple(jaxrt.Stored(f, name, key, packages=("fitting",))
                 for f, name in ((loss, "texels-loss"), (seen, "texels-seen"), (step, "texels-step")))


def fit_textures(scenes, tgts, sqrtws, paths, comps, *, solver: str, init, bounds, max_steps: int, rtol: float,
                 atol: float, render_kw: dict, prior, callback, t0: float, warnings: list,
                 noise_sigma: Optional[float] = None):
    """The fit of :func:`fitting.fit` when a path names a texture (see the module docstring)."""
    from ._result import FitResult, Iteration

    if solver == "auto":
        solver = "lm"
    if solver not in TEXTURE_SOLVERS:
        raise FitError(f"solver {solver!r} does not fit textures; choose one of {', '.join(TEXTURE_SOLVERS)} "
                       "(a texture has thousands of unknowns)")
    prior = parse_prior(prior)
    tex_paths = texture_paths(paths, scenes[0].params)
    layout = _Layout(scenes[0], tex_paths, comps, init, bounds)
    warnings += layout.warnings
    kw = tuple(sorted((k, v) for k, v in render_kw.items() if v is not None))
    dtype = jnp.result_type(float)
    keys = tuple(_SceneKey(s) for s in scenes)
    # no fitted parameter moves a ray (textures never do): each view is traced once, then shaded
    moving = set().union(*(jaxrt.ray_parameters(s, paths, render_kw.get("max_depth")) for s in scenes))
    once = not {c.base for c in comps} & moving
    loss_p, seen_p, step_p = _programs(keys, layout.spec, kw, once)
    kind, weight = prior or ("smooth", 0.0)
    x0 = jnp.asarray(layout.x0, dtype)
    args = {"tgts": [jnp.asarray(t, dtype) for t in tgts], "sws": [jnp.asarray(w, dtype) for w in sqrtws],
            "tv": jnp.asarray(kind == "tv"), "sqrt_w": jnp.asarray(np.sqrt(weight), dtype),
            "lo": jnp.asarray(layout.lo, dtype), "hi": jnp.asarray(layout.hi, dtype)}
    timing: dict = {"compile": {}}
    if once:
        tc = time.perf_counter()
        args["records"] = jax.tree.leaves(_traced(scenes, layout.values(x0), dict(kw)))
        timing["trace_s"] = time.perf_counter() - tc
    hist = {"loss": [], "grad": [], "step": [], "elapsed": [], "values": []}

    def record(x, loss, gnorm, step):
        hist["loss"].append(float(loss)), hist["grad"].append(float(gnorm)), hist["step"].append(float(step))
        hist["elapsed"].append(time.perf_counter() - t0)
        if callback is not None:  # the values (textures as arrays) only for a callback: a copy per step
            callback(Iteration(len(hist["loss"]) - 1, float(loss), float(gnorm), float(step),
                               hist["elapsed"][-1], layout.by_path(np.asarray(x))))

    def check(seen) -> np.ndarray:
        """The unseen texels (at the start); an error if no texel, or a scalar, is seen."""
        seen = np.asarray(seen)
        if not seen[: layout.n_texels].any():
            raise FitError(f"no view sees any texel of {', '.join(tex_paths)}: is the textured surface in view and lit?")
        for k, c in enumerate(comps):
            if not seen[layout.n_texels + k]:
                raise FitError(f"no pixel depends on {c.name} at the start; {_params.hint(c.base)}")
        return ~seen[: layout.n_texels]

    t_solve = time.perf_counter()
    if solver == "lm":
        x, result, unseen, prods, loss = _solve_lm(lambda x, mu: step_p(x, mu, args), x0, max_steps, rtol, atol,
                                                   record, timing, check)
    else:
        tc = time.perf_counter()
        seen = np.asarray(seen_p(x0, args))
        timing["compile"]["seen (first call)"] = time.perf_counter() - tc
        unseen = check(seen)
        x, result = _solve_lbfgs(lambda x: loss_p(x, args), x0, args["lo"], args["hi"], jnp.asarray(~seen),
                                 max_steps, rtol, record, timing)
    timing["solve_s"] = time.perf_counter() - t_solve
    x = np.asarray(x, np.float64)
    n_unseen = int(unseen.sum())
    if n_unseen:
        warnings.append(f"{n_unseen} of {layout.n_texels} texel channels are seen by no view; they are left at "
                        "their start (see the unseen masks)")
    n_used = int(sum(np.count_nonzero(np.asarray(w)) for w in sqrtws))
    stderr = {p: None for p in layout.by_path(x)}
    if solver != "lm":
        warnings.append("standard errors of texture fits are computed by the lm solver only")
    else:
        free = ~np.concatenate([unseen.ravel(), np.zeros(len(comps), bool)]) & (x > layout.lo) & (x < layout.hi)
        est = _stderr(layout.spec, free, prods, loss, n_used, noise_sigma, warnings)
        if est is not None:  # textures: arrays (NaN where undetermined); scalars: numbers or None
            stderr = layout.by_path(est)
    success = result.startswith("successful")
    if not success and result != "interrupted":
        warnings.append(f"the solver stopped without converging ({result.split(':')[0]}) after "
                        f"{len(hist['loss']) - 1} steps")
    masks = {}
    for path, shape, o in layout.tex:
        masks[path] = unseen[o:o + int(np.prod(shape))].reshape(shape).all(axis=2)
    rec, ini = layout.by_path(x), layout.by_path(layout.x0)
    vals = layout.values(jnp.asarray(x, dtype))
    images = [np.asarray(w * (jaxrt.render(s, vals, **dict(kw)) - t)) for s, t, w in zip(scenes, tgts, sqrtws)]
    timing["total_s"] = time.perf_counter() - t0
    return FitResult(
        recovered=rec, initial=ini, stderr=stderr, loss_history=hist["loss"],
        grad_norm_history=hist["grad"], step_size_history=hist["step"], elapsed_history=hist["elapsed"],
        steps=len(hist["loss"]) - 1, wall_time_s=time.perf_counter() - t0, solver=solver, result=result,
        success=success, warnings=warnings, cond=None, cond_scaled=None, covariance=None,
        components=list(tex_paths) + [c.name for c in comps], sigma=None, n_residuals=n_used,
        residual_images=images, history_values=hist["values"], edge_grad=[], timing=timing, unseen=masks)


def _solve_lm(step, x0, max_steps, rtol, atol, record, timing, check):
    """Projected LM with one program (``step``: the loss and gradient at a point and the candidate
    from it). The candidate's own candidate is computed with the next damping as if it were
    accepted, so an accepted step costs one call; a rejected one a second call from the kept
    point. Stops (Cauchy, as optimistix) when an accepted step lowers the loss by at most
    ``atol + rtol * loss`` or moves no unknown by more than ``atol + rtol * max |x|``. Returns the
    solution, the result, the unseen texels (at the start), and the probe products ``J^T J Z`` and
    the loss at the solution."""
    mu = 1e-4
    tc = time.perf_counter()
    loss, gnorm, seen, cand, prods = step(x0, mu)
    timing["compile"]["lm step (first call)"] = time.perf_counter() - tc
    unseen = check(seen)
    x, loss = x0, float(loss)
    record(x, loss, gnorm, 0.0)
    result = "nonlinear_max_steps_reached"
    # a progress bar on stderr, shown once the fit has taken PROGRESS_AFTER_S
    bar = tqdm(total=max_steps, desc="texture fit (LM steps)", unit="step", leave=False, file=sys.stderr,
               delay=PROGRESS_AFTER_S)
    try:
        for _ in range(max_steps):
            nxt = max(mu / 4.0, 1e-9)
            new, g_new, _, cand_next, prods_new = step(cand, nxt)
            new = float(new)
            moved = float(jnp.max(jnp.abs(cand - x)))
            if np.isfinite(new) and new <= loss:
                done = (loss - new <= atol + rtol * loss or new == 0.0
                        or moved <= atol + rtol * float(jnp.max(jnp.abs(cand))))
                x, loss, mu, cand, prods = cand, new, nxt, cand_next, prods_new
                record(x, loss, float(g_new), moved)
                if done:
                    result = "successful"
                    break
            else:
                mu *= 8.0
                if mu > 1e8:
                    result = "successful"  # no step lowers the loss: a (bounded) minimum
                    break
                cand = step(x, mu)[3]
            bar.set_postfix(loss=f"{loss:.3e}", refresh=False)
            bar.update(1)
    except KeyboardInterrupt:
        result = "interrupted"
    finally:
        bar.close()
    return x, result, unseen, np.asarray(prods), loss


def _solve_lbfgs(loss_fn, x0, lo, hi, fixed, max_steps, rtol, record, timing):
    """L-BFGS (optimistix) in unconstrained variables: ``x = lo + (hi - lo) sigmoid(u)`` for bounded
    unknowns, ``lo + exp(u)`` for those bounded below only; the unseen texels stay fixed."""
    bounded = jnp.isfinite(hi)
    kind = jnp.where(bounded, _params.INTERVAL, _params.POSITIVE)
    span = jnp.where(bounded, hi - lo, 1.0)
    xin = jnp.clip(x0, lo + 1e-3 * span, jnp.where(bounded, hi - 1e-3 * span, jnp.inf))  # strictly inside
    t = (xin - lo) / span
    u0 = jnp.where(bounded, jnp.log(t) - jnp.log1p(-t), jnp.log(jnp.maximum(xin - lo, 1e-300)))

    top = jnp.where(bounded, hi, lo + 1.0)  # finite: an infinite hi would make forward's unused branch NaN

    def to_x(u):
        return jnp.where(fixed, x0, _params.forward(u, kind, lo, top))

    fn = lambda u, _: loss_fn(to_x(u))
    record(x0, float(loss_fn(x0)), np.nan, 0.0)
    tc = time.perf_counter()
    sol = optx.minimise(fn, optx.LBFGS(rtol=rtol, atol=1e-12), u0, max_steps=max(max_steps, 1), throw=False)
    timing["compile"]["lbfgs (compile and solve)"] = time.perf_counter() - tc
    x = to_x(sol.value)
    steps = int(sol.stats["num_steps"])
    record(x, float(loss_fn(x)), np.nan, float(jnp.max(jnp.abs(x - x0))))
    ok = bool(sol.result == optx.RESULTS.successful)
    return x, ("successful" if ok else "nonlinear_max_steps_reached") + f" ({steps} L-BFGS steps)"
