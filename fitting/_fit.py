"""``fit``: recover material parameters from target images with optimistix (or optax's Adam)."""

from __future__ import annotations

import time
from typing import Any, Callable, Mapping, Optional, Sequence

import jax.numpy as jnp
import numpy as np
from threadpoolctl import threadpool_limits

import jaxrt

from . import _params
from ._params import Component, FitError
from ._report import Uncertainty, uncertainty
from ._bracket import _solve_bracket
from ._residuals import Problem, as_list, prepare_targets
from ._result import FitResult, Iteration
from ._run import _grad, _Run

SOLVERS = ("auto", "lm", "gauss-newton", "dogleg", "bfgs", "adam", "bracket", "lbfgs")
EDGE_GRAD = ("auto", "ad")


def edge_paths(scenes, comps: Sequence[Component], spp: Optional[int]) -> tuple[str, ...]:
    """What ``edge_grad="auto"`` differentiates as the pixel: the fitted ``eta`` paths of
    materials that refract in some view (``rho_t`` non-zero or fitted), when the pixels are
    antialiased (more than one sample per pixel in every view). With one sample per pixel the
    pixel *is* the point sample: a difference would only count single samples jumping across
    edges, and plain AD fits better (measured: ``docs/bench/fit_time.md``)."""
    if any((s.settings.spp if spp is None else int(spp)) <= 1 for s in scenes):
        return ()
    fitted = {c.base for c in comps}
    out = []
    for path in sorted(fitted):
        if not path.endswith(".eta"):
            continue
        rho_t = path[: -len(".eta")] + ".rho_t"
        if rho_t in fitted or any(np.any(np.asarray(s.params.get(rho_t, 0.0)) != 0) for s in scenes):
            out.append(path)
    return tuple(out)


# The fit's numpy products (J^T r, lstsq, the standard errors' SVD) are matrix-vector sized and
# run between renders; with more than one BLAS thread, OpenBLAS's workers spin for a while after
# each call and take a core from the next render (14% of a warm one-eta fit's CPU samples on this
# 2-core machine, by perf). One thread for the fit's duration; the user's setting is restored after.
@threadpool_limits.wrap(limits=1, user_api="blas")
def fit(scene, targets, params: Sequence[str], *, solver: str = "auto", init: Optional[Mapping[str, Any]] = None,
        mask=None, weights=None, max_steps: int = 100, rtol: Optional[float] = None, atol: Optional[float] = None,
        spp: Optional[int] = None, max_depth: Optional[int] = None, noise_sigma: Optional[float] = None,
        callback: Optional[Callable[[Iteration], Any]] = None, bounds: Optional[Mapping[str, Any]] = None,
        learning_rate: float = 0.05, render_options: Optional[Mapping[str, Any]] = None,
        edge_grad: str = "auto", prior=None) -> FitResult:
    """Recover the parameters ``params`` of ``scene`` from ``targets``.

    ``scene``: a :class:`jaxrt.Scene`, or a list of scenes that share materials (several views:
    other cameras or lights), fitted jointly with their residuals concatenated; one scene with
    several targets uses it for each. ``targets``: per view an array ``(H, W, 3)`` of linear
    radiance or an image path (``.exr``; ``.png`` with a warning). ``params``: parameter paths
    (``plastic.rho``, ``glass.eta``, ``floor.rho[0]``; see :func:`jaxrt.parameters`).

    ``solver``: ``"auto"`` (default: ``"bracket"`` for one scalar unknown, else ``"lm"``),
    ``"lm"`` (optx.LevenbergMarquardt), ``"gauss-newton"``, ``"dogleg"``, ``"bfgs"`` (optx.BFGS
    on ``0.5 * sum r^2``; ``"lbfgs"``: optx.LBFGS), ``"adam"`` (optax, ``learning_rate``) or ``"bracket"`` (one unknown
    only: the minimum bracketed from the start's derivative, then Brent's method on the loss
    values, :func:`_solve_bracket`; ``result.solver`` names the one that ran). ``init``: start
    values by path (number, or 3 values for a colour), else the scene's. ``mask``: ``True`` masks
    NaN/inf target pixels (otherwise they are an error) or a boolean array ``(H, W[, 3])`` (or a
    list per view) of pixels to use; ``weights``: non-negative per-pixel weights, same shapes.
    ``bounds``: by path, ``(lo, hi)`` (``hi`` None: only a lower bound) or a number (new upper
    bound); defaults ``(0, 1)`` for colours, ``(1, 4)`` for ``eta``, ``> 0`` otherwise.
    ``rtol``/``atol``: optimistix's Cauchy termination (defaults 1e-6/1e-9 in float64,
    1e-4/1e-6 in float32), and the same test in the user's units at the loss's floor (an
    accepted step that lowers the loss by at most ``rtol`` of itself and moves each value by at
    most ``atol + rtol`` of itself ends the solve: a target the render cannot match). ``spp``, ``max_depth`` and ``render_options`` (``sampler``, ``seed``,
    ``fresnel``, ``branching``, ``capacity``, ``accel``, ``tile``) go to :func:`jaxrt.render`.
    ``noise_sigma``: the known noise standard deviation of the (weighted) residuals; default:
    estimated as ``RSS / (n - k)``. ``callback(Iteration)`` runs after every step.

    ``edge_grad``: the derivative in ``eta``. ``"auto"`` (default): every fitted ``eta`` of a
    material that refracts (``rho_t`` non-zero or fitted) is differentiated as the pixel, not the
    point sample, when the render has more than one sample per pixel (:func:`edge_paths`): the
    central difference of the antialiased image with common samples, which sees the edges seen
    through the glass move (plain AD misses that motion and stops at false stationary points far
    from the truth; two renders of the value program beside the Jacobian). One solve: the pixel
    derivative leads into the basin; once a step lowers the loss by less than half while eta
    moves less than the difference step (or the solver converges), plain AD takes over for good,
    the exact derivative of the sampled loss between sample crossings, which converges
    quadratically there; where plain AD converges, a landing check (:meth:`_Run.land`) looks
    along the pixel derivative's step for a lower loss and goes on from there if it finds one
    (at most ``LANDING_CHECKS`` times).
    ``"ad"``: plain AD for every parameter.

    Textures (a path naming a textured field, such as ``floor.rho``: every texel an unknown)
    are fitted matrix-free (:mod:`fitting._texels`): ``solver`` ``"lm"`` (the default there:
    projected Levenberg-Marquardt, the normal equations by conjugate gradients on ``jvp`` and
    ``vjp``) or ``"lbfgs"`` (optimistix); texels in ``[0, 1]``; ``prior`` ``"tv=w"`` or
    ``"smooth=w"`` adds a total-variation or smoothness term of weight ``w``; texels no view sees
    stay at their start (``result.unseen``: a mask per texture). ``result.recovered[path]`` is the
    texture, an array (H, W, 3), and ``result.stderr[path]`` its standard errors per texel (an
    array of that shape, NaN where undetermined; LM, up to 4096 free unknowns; else ``None``
    with a warning).

    ``result.timing`` says where the time went: set-up, the first call of each program
    (compile, or load from the persistent cache), per-step render and solver time.

    Raises :class:`FitError` (a ``ValueError`` with a one-line message) on bad input, including
    a parameter that no pixel depends on at the start. Ctrl-C during the iterations stops them
    and returns the best result so far (``result == "interrupted"``).
    """
    t0 = time.perf_counter()
    scenes, targets = _views(scene, targets, solver, max_steps)
    f64 = jnp.result_type(float) == jnp.float64
    rtol = (1e-6 if f64 else 1e-4) if rtol is None else float(rtol)
    atol = (1e-9 if f64 else 1e-6) if atol is None else float(atol)
    warnings: list[str] = []
    plist = list(params) if not isinstance(params, str) else [params]
    textures = _params.texture_paths(plist, scenes[0].params)
    common = dict(init=init, bounds=bounds, max_steps=int(max_steps), rtol=rtol, callback=callback, t0=t0,
                  warnings=warnings, noise_sigma=noise_sigma)
    if textures:
        return _fit_textures(scenes, targets, plist, textures, mask, weights, solver, atol=atol, prior=prior,
                             render_kw=dict(render_options or {}, spp=spp, max_depth=max_depth), **common)
    if prior is not None:
        raise FitError("prior applies to textures; none of the fitted parameters is one")
    render_kw = dict(render_options or {})
    unknown = set(render_kw) - {"sampler", "seed", "fresnel", "branching", "capacity", "accel", "tile"}
    if unknown:
        raise FitError(f"render_options: unknown option(s) {', '.join(sorted(unknown))}")
    render_kw.update(spp=spp, max_depth=max_depth)
    if edge_grad not in EDGE_GRAD:
        raise FitError(f"edge_grad must be one of {', '.join(EDGE_GRAD)}, got {edge_grad!r}")
    return _fit_scalars(scenes, targets, plist, mask, weights, solver, atol=atol, learning_rate=learning_rate,
                        render_kw=render_kw, edge_grad=edge_grad, spp=spp, **common)


def _views(scene, targets, solver, max_steps):
    """The views (a scene per target) and the targets, after the checks of :func:`fit`'s arguments."""
    if solver not in SOLVERS:
        raise FitError(f"unknown solver {solver!r}; choose one of {', '.join(SOLVERS)}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 0:
        raise FitError(f"max_steps must be an integer >= 0, got {max_steps!r}")
    scenes = as_list(scene, "scene")
    targets = as_list(targets, "targets")
    if not all(isinstance(s, jaxrt.Scene) for s in scenes):
        raise FitError("scene must be a jaxrt.Scene or a list of them (see jaxrt.load_scene)")
    if len(scenes) == 1 and len(targets) > 1:
        scenes = scenes * len(targets)
    if len(scenes) != len(targets):
        raise FitError(f"{len(scenes)} scenes but {len(targets)} targets: give one target per scene")
    return scenes, targets


def _fit_textures(scenes, targets, plist, textures, mask, weights, solver, *, init, bounds, max_steps, rtol, atol,
                  callback, t0, warnings, noise_sigma, prior, render_kw) -> FitResult:
    """:func:`fit` of textures (and scalars beside them): :mod:`fitting._texels`."""
    scalars = [p for p in plist if _params.parse_path(p, scenes[0].params)[0] not in textures]
    comps = _params.components(scalars, scenes[0].params, bounds and {k: v for k, v in bounds.items()
                                                                      if k not in textures}) if scalars else []
    for i, s in enumerate(scenes[1:], 1):
        for path in textures:
            if np.shape(s.params.get(path)) != np.shape(scenes[0].params[path]):
                raise FitError(f"texture {path!r} is not in scene {i} with the shape {np.shape(scenes[0].params[path])}"
                               f" ({s.file or 'views must share materials'})")
    tgts, sqrtws, _ = prepare_targets(scenes, targets, mask, weights, warnings)
    from . import _texels  # lineax, optimistix: imported where a texture is fitted

    try:
        return _texels.fit_textures(scenes, tgts, sqrtws, plist, comps, solver=solver, init=init, bounds=bounds,
                                    max_steps=max_steps, rtol=rtol, atol=atol, render_kw=render_kw, prior=prior,
                                    callback=callback, t0=t0, warnings=warnings, noise_sigma=noise_sigma)
    except ValueError as e:
        if isinstance(e, FitError):
            raise
        raise FitError(str(e)) from None


def _fit_scalars(scenes, targets, plist, mask, weights, solver, *, init, bounds, max_steps, rtol, atol, callback,
                 t0, warnings, noise_sigma, learning_rate, render_kw, edge_grad, spp) -> FitResult:
    """:func:`fit` of scalar unknowns: the residuals' :class:`~fitting._residuals.Problem`, a solve
    (:mod:`fitting._bracket` or :mod:`fitting._solvers`) and the report."""
    comps = _params.components(plist, scenes[0].params, bounds)
    for i, s in enumerate(scenes[1:], 1):
        for c in comps:
            if c.base not in s.params:
                raise FitError(f"parameter {c.path!r} is not in scene {i} ({s.file or 'views must share materials'})")
    if solver == "auto":
        solver = "bracket" if len(comps) == 1 else "lm"
    if solver == "bracket" and len(comps) != 1:
        raise FitError(f"solver 'bracket' fits one scalar unknown, got {len(comps)} ({', '.join(c.name for c in comps)}); "
                       "use 'lm'")
    x0, nudged = _params.initial_values(comps, scenes[0].params, init)
    warnings += nudged
    tgts, sqrtws, _ = prepare_targets(scenes, targets, mask, weights, warnings)
    paths = edge_paths(scenes, comps, spp) if edge_grad == "auto" else ()
    try:
        problem = Problem(scenes, comps, tgts, sqrtws, render_kw, paths)
        setup_s = time.perf_counter() - t0
        # the bracket takes its direction from the start's pixel derivative only where its scan fails
        ev0 = problem.evaluate(x0, pixel=bool(paths) and solver != "bracket")
    except ValueError as e:  # jaxrt's checks of spp, max_depth, sampler, ...
        raise FitError(str(e)) from None
    _check_start(ev0, comps)
    run = _Run(problem, comps, callback, t0)
    result = _solve(run, solver, x0, ev0, max_steps, rtol, atol, learning_rate)
    return _report(run, problem, comps, solver, result, x0, tgts, sqrtws, noise_sigma, warnings, paths, setup_s)


def _solve(run: _Run, solver: str, x0, ev0, max_steps: int, rtol: float, atol: float, learning_rate: float) -> str:
    """Run ``solver`` from ``x0`` (evaluated: ``ev0``); its result's text."""
    comps, problem = run.comps, run.problem
    kind, lo, hi = _params.constraint_arrays(comps)
    dtype = problem.dtype
    consts = (jnp.asarray(kind), jnp.asarray(lo, dtype), jnp.asarray(hi, dtype))
    u0 = _params.to_unconstrained(comps, x0).astype(dtype)
    run.record(u0, ev0.loss, float(np.linalg.norm(_grad(comps, u0, ev0))))
    run.hist["values"][0] = _params.by_path(comps, x0)  # exactly the start (not through u and back)
    try:
        if solver == "bracket":
            return _solve_bracket(run, u0, ev0, max_steps, rtol)
        # optimistix, optax (and equinox): imported where they solve, 0.6 s of a one-unknown fit's start
        from . import _solvers

        if solver == "adam":
            return _solvers.solve_adam(run, learning_rate, u0, ev0, max_steps, rtol, atol)
        return _solvers.solve_optx(run, _solvers.stepper(solver, rtol, atol), u0, ev0, consts, max_steps, rtol, atol)
    except KeyboardInterrupt:
        return "interrupted"


def _report(run: _Run, problem, comps, solver, result, x0, tgts, sqrtws, noise_sigma, warnings, paths,
            setup_s) -> FitResult:
    """The :class:`FitResult` of a finished solve: the best iterate, its standard errors, warnings."""
    hist = run.hist
    if result == "interrupted":
        warnings.append(f"interrupted after {len(hist['loss']) - 1} steps; reporting the best iterate so far")
    x_hat = _params.to_user(comps, run.best_u)
    try:
        ev = run.plain_at(run.best_u) or problem.evaluate(x_hat)
        unc = uncertainty(ev, comps, problem.n_used, noise_sigma, tgts, sqrtws)
    except KeyboardInterrupt:
        ev, unc = None, Uncertainty.unknown(len(comps))
        warnings.append("interrupted while computing the standard errors; they are not reported")
    warnings += unc.warnings
    if ev is not None and any(d > 0 for d in ev.dropped):
        warnings.append(f"the wavefront capacity dropped path weight ({max(ev.dropped):.3g} per sample); the "
                        "renders are approximate: raise render_options={'capacity': ...} or use {'branching': 'tree'}")
    success = result.startswith("successful")
    if not success and result != "interrupted":
        warnings.append(f"the solver stopped without converging ({result.split(':')[0]}) after "
                        f"{len(hist['loss']) - 1} steps")
    timing = run.timing()
    timing["setup_s"] = setup_s
    timing["total_s"] = time.perf_counter() - run.t0
    return FitResult(
        recovered=_params.by_path(comps, x_hat), initial=_params.by_path(comps, x0),
        stderr=_params.by_path(comps, unc.stderr), loss_history=hist["loss"], grad_norm_history=hist["grad"],
        step_size_history=hist["step"], elapsed_history=hist["elapsed"], steps=len(hist["loss"]) - 1,
        wall_time_s=time.perf_counter() - run.t0, solver=solver, result=result, success=success, warnings=warnings,
        cond=unc.cond, cond_scaled=unc.cond_scaled, covariance=unc.covariance, components=[c.name for c in comps],
        sigma=unc.sigma, n_residuals=problem.n_used,
        residual_images=problem.images(ev) if ev is not None else [], history_values=hist["values"],
        edge_grad=list(paths), timing=timing,
    )


def _check_start(ev, comps: Sequence[Component]) -> None:
    """Refuse a start whose render is not finite or that some fitted parameter does not affect at all."""
    if not np.all(np.isfinite(ev.r)) or not np.all(np.isfinite(ev.J)):
        raise FitError("the render or its derivatives at the start values are not finite (please report this)")
    dead = [c.name for c, col in zip(comps, ev.J.T) if not np.any(col != 0)]
    if dead:
        hints = dict.fromkeys(f"{c.base}: {_params.hint(c.base)}" for c in comps if c.name in dead)
        raise FitError(f"no pixel depends on {', '.join(dead)} at the start values (its Jacobian column is 0); "
                       f"{'; '.join(hints)}")
