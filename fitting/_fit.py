"""``fit``: recover material parameters from target images with optimistix (or optax's Adam)."""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx

import jaxrt

from . import _params
from ._params import Component, FitError
from ._report import Uncertainty, uncertainty
from ._residuals import Problem, as_list, prepare_targets, solver_residual

SOLVERS = ("lm", "gauss-newton", "dogleg", "bfgs", "adam")
_TAGS = frozenset()


class Iteration(NamedTuple):
    """What the callback receives after every solver step."""

    step: int
    loss: float  # 0.5 * sum of squared residuals at the current iterate
    grad_norm: float  # 2-norm of the loss gradient in the solver's (unconstrained) variables
    step_size: float  # 2-norm of the change of the iterate in the solver's variables (0: rejected)
    elapsed: float  # seconds since the fit started
    values: dict  # current values by parameter path, user units


@dataclass
class FitResult:
    """The outcome of :func:`fit`. Values are by parameter path: a number, or a list of 3 for a colour."""

    recovered: dict
    initial: dict
    stderr: dict  # None where not determined
    loss_history: list  # loss at the start, then after each step
    grad_norm_history: list
    step_size_history: list
    elapsed_history: list
    steps: int
    wall_time_s: float
    solver: str
    result: str  # optimistix's RESULTS as text ("successful", "nonlinear_max_steps_reached: ...", "interrupted")
    success: bool
    warnings: list
    cond: Optional[float]  # condition number of J^T J in user units (None if singular)
    cond_scaled: Optional[float]  # ... with each parameter scaled by 10% of its value (scale-free)
    covariance: Optional[list]  # k x k over `components`, user units
    components: list  # names of the scalar unknowns (colours split into channels)
    sigma: Optional[float]  # residual noise level used for the standard errors
    n_residuals: int  # residual entries that count (unmasked, weight > 0)
    residual_images: list = field(repr=False, default_factory=list)  # sqrt(w) (render - target) per view
    history_values: list = field(repr=False, default_factory=list)  # values by path after each step
    edge_grad: list = field(default_factory=list)  # paths differentiated as the pixel (see fit's edge_grad)

    @property
    def loss(self) -> float:
        return self.loss_history[-1]

    def to_dict(self) -> dict:
        """The JSON-ready summary (no images)."""
        return {
            "recovered": self.recovered, "stderr": self.stderr, "initial": self.initial,
            "iterations": self.steps, "wall_time_s": self.wall_time_s, "loss_history": self.loss_history,
            "grad_norm_history": self.grad_norm_history, "step_size_history": self.step_size_history,
            "elapsed_history": self.elapsed_history, "solver": self.solver, "result": self.result,
            "success": self.success, "warnings": self.warnings, "loss": self.loss, "cond": self.cond,
            "cond_scaled": self.cond_scaled, "covariance": self.covariance, "components": self.components,
            "sigma": self.sigma, "n_residuals": self.n_residuals, "edge_grad": self.edge_grad,
        }


# ----------------------------------------------------------------------------- solvers


def _result_text(result) -> str:
    """optimistix's ``RESULTS`` item as ``name`` or ``name: message``."""
    for name, item in getattr(optx.RESULTS, "_name_to_item", {}).items():
        if bool(result == item):
            message = optx.RESULTS[result]
            return name if not message else f"{name}: {message}"
    return optx.RESULTS[result] or "successful"


class _OptxDriver:
    """An optimistix solver stepped from Python: one compiled ``step`` reused for every iteration and fit.

    ``fn`` returns residuals (least-squares solvers) or the scalar loss (minimisers).
    """

    def __init__(self, solver, fn, least_squares: bool):
        self.solver, self.fn, self.least_squares = solver, fn, least_squares

    def _metrics(self, y, args, state):
        """(loss, gradient) at the accepted iterate ``y``: read from the solver's state where it keeps them
        (Gauss-Newton family: residual and Jacobian; quasi-Newton: value and gradient), else recomputed."""
        info = getattr(state, "f_info", None)
        if self.least_squares and hasattr(info, "residual") and hasattr(info, "jac"):
            return 0.5 * jnp.sum(info.residual ** 2), info.jac.transpose().mv(info.residual)
        if not self.least_squares and hasattr(info, "f") and hasattr(info, "grad"):
            return info.f, info.grad

        def loss(u):
            out, _ = self.fn(u, args)
            return 0.5 * jnp.sum(out ** 2) if self.least_squares else out
        return jax.value_and_grad(loss)(y)

    @eqx.filter_jit
    def init(self, y, args):
        f_struct, aux_struct = jax.eval_shape(self.fn, y, args)
        return self.solver.init(self.fn, y, args, {}, f_struct, aux_struct, _TAGS)

    @eqx.filter_jit
    def step(self, y, dynamic, static, args):
        state = eqx.combine(dynamic, static)
        new_y, state, _ = self.solver.step(self.fn, y, args, {}, state, _TAGS)
        terminate, result = self.solver.terminate(self.fn, new_y, args, {}, state, _TAGS)
        finite = jnp.all(jnp.isfinite(new_y))
        result = optx.RESULTS.where(finite, result, optx.RESULTS.nonfinite)
        loss, grad = self._metrics(new_y, args, state)
        return new_y, eqx.partition(state, eqx.is_array)[0], terminate, result, loss, jnp.linalg.norm(grad)

    def run(self, y0, args, max_steps, on_step):
        state = self.init(y0, args)
        dynamic, static = eqx.partition(state, eqx.is_array)
        y = y0
        for _ in range(max_steps):
            new_y, dynamic, terminate, result, loss, gnorm = self.step(y, dynamic, static, args)
            if not on_step(np.asarray(new_y), float(loss), float(gnorm)):
                return "interrupted"
            y = new_y
            if bool(terminate) or not bool(result == optx.RESULTS.successful):
                return _result_text(result)
        return _result_text(optx.RESULTS.nonlinear_max_steps_reached)


class _AdamDriver:
    """optax.adam on the same loss, with optimistix's Cauchy termination on (u, loss)."""

    def __init__(self, learning_rate, rtol, atol, fn):
        self.opt, self.rtol, self.atol, self.fn = optax.adam(learning_rate), rtol, atol, fn

    def _loss(self, u, args):
        r, _ = self.fn(u, args)
        return 0.5 * jnp.sum(r ** 2)

    @eqx.filter_jit
    def value_and_grad(self, u, args):
        return jax.value_and_grad(self._loss)(u, args)

    @eqx.filter_jit
    def step(self, u, grad, opt_state, args):
        updates, opt_state = self.opt.update(grad, opt_state, u)
        new_u = optax.apply_updates(u, updates)
        loss, new_grad = jax.value_and_grad(self._loss)(new_u, args)
        return new_u, new_grad, opt_state, loss

    def run(self, y0, args, max_steps, on_step):
        u = jnp.asarray(y0)
        loss, grad = self.value_and_grad(u, args)
        opt_state = self.opt.init(u)
        for _ in range(max_steps):
            new_u, grad, opt_state, new_loss = self.step(u, grad, opt_state, args)
            if not on_step(np.asarray(new_u), float(new_loss), float(jnp.linalg.norm(grad))):
                return "interrupted"
            if not bool(jnp.all(jnp.isfinite(new_u))) or not math.isfinite(float(new_loss)):
                return _result_text(optx.RESULTS.nonfinite)
            du = np.abs(np.asarray(new_u - u))
            y_ok = np.max(du / (self.atol + self.rtol * np.abs(np.asarray(new_u)))) < 1
            f_ok = abs(float(new_loss - loss)) < self.atol + self.rtol * abs(float(loss))
            u, loss = new_u, new_loss
            if y_ok and f_ok:
                return _result_text(optx.RESULTS.successful)
        return _result_text(optx.RESULTS.nonlinear_max_steps_reached)


@functools.lru_cache(maxsize=32)
def _driver(solver: str, rtol: float, atol: float, learning_rate: float, n: int, k: int, dtype: str):
    fn = solver_residual(n, k, dtype)
    if solver == "adam":
        return _AdamDriver(learning_rate, rtol, atol, fn)
    if solver == "bfgs":
        def loss(u, args):
            r, _ = fn(u, args)
            return 0.5 * jnp.sum(r ** 2), None
        return _OptxDriver(optx.BFGS(rtol, atol), loss, least_squares=False)
    cls = {"lm": optx.LevenbergMarquardt, "gauss-newton": optx.GaussNewton, "dogleg": optx.Dogleg}[solver]
    return _OptxDriver(cls(rtol, atol), fn, least_squares=True)


# ----------------------------------------------------------------------------- fit


EDGE_GRAD = ("auto", "ad")
POLISH_RTOL, POLISH_ATOL = 1e-3, 1e-6  # where the pixel-derivative phase of an "auto" fit hands over


def edge_paths(scenes, comps: Sequence[Component], spp: Optional[int]) -> tuple[str, ...]:
    """What ``edge_grad="auto"`` differentiates as the pixel: the fitted ``eta`` paths of
    materials that refract in some view (``rho_t`` non-zero or fitted), when the pixels are
    antialiased (more than one sample per pixel in every view). With one sample per pixel the
    pixel *is* the point sample: a difference would only count single samples jumping across
    edges, and plain AD fits better (``fitting demo``: 9.6e-5 relative error of ``glass.eta``
    with AD, 3.9e-4 with differences, at spp 1; 1.7e-6 with differences at spp 4)."""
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


def _auto_paths(scene, params, bounds, spp) -> tuple[str, ...]:
    """:func:`edge_paths` from :func:`fit`'s raw arguments; () where they are bad (the fit then
    reports that itself)."""
    try:
        scenes = as_list(scene, "scene")
        if not all(isinstance(s, jaxrt.Scene) for s in scenes):
            return ()
        names = list(params) if not isinstance(params, str) else [params]
        return edge_paths(scenes, _params.components(names, scenes[0].params, bounds), spp)
    except (FitError, ValueError, TypeError, KeyError):
        return ()


def fit(scene, targets, params: Sequence[str], *, solver: str = "lm", init: Optional[Mapping[str, Any]] = None,
        mask=None, weights=None, max_steps: int = 100, rtol: Optional[float] = None, atol: Optional[float] = None,
        spp: Optional[int] = None, max_depth: Optional[int] = None, noise_sigma: Optional[float] = None,
        callback: Optional[Callable[[Iteration], Any]] = None, bounds: Optional[Mapping[str, Any]] = None,
        learning_rate: float = 0.05, render_options: Optional[Mapping[str, Any]] = None,
        edge_grad: str = "auto") -> FitResult:
    """Recover the parameters ``params`` of ``scene`` from ``targets``.

    ``scene``: a :class:`jaxrt.Scene`, or a list of scenes that share materials (several views:
    other cameras or lights), fitted jointly with their residuals concatenated; one scene with
    several targets uses it for each. ``targets``: per view an array ``(H, W, 3)`` of linear
    radiance or an image path (``.exr``; ``.png`` with a warning). ``params``: parameter paths
    (``plastic.rho``, ``glass.eta``, ``floor.rho[0]``; see :func:`jaxrt.parameters`).

    ``solver``: ``"lm"`` (optx.LevenbergMarquardt), ``"gauss-newton"``, ``"dogleg"``, ``"bfgs"``
    (optx.BFGS on ``0.5 * sum r^2``) or ``"adam"`` (optax, ``learning_rate``). ``init``: start
    values by path (number, or 3 values for a colour), else the scene's. ``mask``: ``True`` masks
    NaN/inf target pixels (otherwise they are an error) or a boolean array ``(H, W[, 3])`` (or a
    list per view) of pixels to use; ``weights``: non-negative per-pixel weights, same shapes.
    ``bounds``: by path, ``(lo, hi)`` (``hi`` None: only a lower bound) or a number (new upper
    bound); defaults ``(0, 1)`` for colours, ``(1, 4)`` for ``eta``, ``> 0`` otherwise.
    ``rtol``/``atol``: optimistix's Cauchy termination (defaults 1e-6/1e-9 in float64,
    1e-4/1e-6 in float32). ``spp``, ``max_depth`` and ``render_options`` (``sampler``, ``seed``,
    ``fresnel``, ``branching``, ``capacity``, ``accel``, ``tile``) go to :func:`jaxrt.render`.
    ``noise_sigma``: the known noise standard deviation of the (weighted) residuals; default:
    estimated as ``RSS / (n - k)``. ``callback(Iteration)`` runs after every step.

    ``edge_grad``: the derivative in ``eta``. ``"auto"`` (default): every fitted ``eta`` of a
    material that refracts (``rho_t`` non-zero or fitted) is differentiated as the pixel, not the
    point sample (``jaxrt.render(..., edge_grad=...)``: a central difference of the antialiased
    image with common samples, so the motion of edges seen through the glass is in the Jacobian;
    plain AD misses it and stops at false stationary points) when the render has more than one
    sample per pixel; other parameters, and ``eta`` of a material that only reflects (Fresnel
    weights, smooth), keep exact AD (:func:`edge_paths`). The solve then runs in two phases: with
    the pixel's derivative (that of the antialiased loss, which sees the edges move: it leads into
    the right basin from far starts), then, from its result, with plain AD, which is the exact
    derivative of the sampled loss between sample crossings and so converges quickly there
    (the pixel's derivative alone crawls the last 1e-4: near the optimum it is larger than the
    slope of the sampled loss). The first phase stops at ``rtol`` 1e-3 (its derivative resolves
    ``eta`` to about its difference step), the second at ``rtol``; each takes at most ``max_steps``
    steps; the result with the lower loss is returned, with both phases' history (on the scene of
    tests/test_edge_gradients.py, from starts 1.1 to 2.5: the truth to 1e-10 in 15 to 38 steps,
    where plain AD stops 0.5 to 1.0 away from 3 of 5 starts). ``"ad"``: plain AD for every parameter.

    Raises :class:`FitError` (a ``ValueError`` with a one-line message) on bad input, including
    a parameter that no pixel depends on at the start. Ctrl-C during the iterations stops them
    and returns the best result so far (``result == "interrupted"``).
    """
    kw = dict(solver=solver, mask=mask, weights=weights, spp=spp, max_depth=max_depth,
              noise_sigma=noise_sigma, bounds=bounds, learning_rate=learning_rate, render_options=render_options)
    t0 = time.perf_counter()
    # the first phase only has to reach the basin: its derivative resolves eta to about its
    # difference step (1e-2 at spp 4), so it stops at a looser tolerance (POLISH_RTOL)
    loose = dict(rtol=rtol, atol=atol)
    if edge_grad == "auto" and _auto_paths(scene, params, bounds, spp):
        loose = dict(rtol=max(POLISH_RTOL, rtol or 0.0), atol=max(POLISH_ATOL, atol or 0.0))
    first = _fit_once(scene, targets, params, init=init, max_steps=max_steps, callback=callback,
                      edge_grad=edge_grad, **kw, **loose)
    if not first.edge_grad or first.result == "interrupted":
        return first
    offset = first.steps

    def shifted(it):
        if callback is not None:
            callback(it._replace(step=it.step + offset, elapsed=it.elapsed + first.wall_time_s))

    second = _fit_once(scene, targets, params, init=first.recovered, max_steps=max_steps, callback=shifted,
                       edge_grad="ad", rtol=rtol, atol=atol, **kw)
    if second.loss > first.loss:  # the polish found nothing lower: keep the first phase's answer
        first.warnings.append("the plain-AD polish did not lower the loss; kept the result of the pixel derivative")
        first.wall_time_s = time.perf_counter() - t0
        return first
    out = dataclasses.replace(second, initial=first.initial, edge_grad=first.edge_grad)
    out.loss_history = first.loss_history + second.loss_history[1:]
    out.grad_norm_history = first.grad_norm_history + second.grad_norm_history[1:]
    out.step_size_history = first.step_size_history + second.step_size_history[1:]
    out.elapsed_history = first.elapsed_history + [e + first.wall_time_s for e in second.elapsed_history[1:]]
    out.history_values = first.history_values + second.history_values[1:]
    out.steps = first.steps + second.steps
    out.wall_time_s = time.perf_counter() - t0
    return out


def _fit_once(scene, targets, params: Sequence[str], *, solver: str, init: Optional[Mapping[str, Any]],
              mask, weights, max_steps: int, rtol: Optional[float], atol: Optional[float], spp: Optional[int],
              max_depth: Optional[int], noise_sigma: Optional[float], callback: Optional[Callable[[Iteration], Any]],
              bounds: Optional[Mapping[str, Any]], learning_rate: float, render_options: Optional[Mapping[str, Any]],
              edge_grad: str) -> FitResult:
    """:func:`fit` with one derivative throughout (``edge_grad``: ``"auto"``, ``"ad"``)."""
    t0 = time.perf_counter()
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
    f64 = jnp.result_type(float) == jnp.float64
    rtol = (1e-6 if f64 else 1e-4) if rtol is None else float(rtol)
    atol = (1e-9 if f64 else 1e-6) if atol is None else float(atol)
    warnings: list[str] = []

    comps = _params.components(list(params) if not isinstance(params, str) else [params], scenes[0].params, bounds)
    for i, s in enumerate(scenes[1:], 1):
        for c in comps:
            if c.base not in s.params:
                raise FitError(f"parameter {c.path!r} is not in scene {i} ({s.file or 'views must share materials'})")
    x0, nudged = _params.initial_values(comps, scenes[0].params, init)
    warnings += nudged
    tgts, sqrtws, _ = prepare_targets(scenes, targets, mask, weights, warnings)
    render_kw = dict(render_options or {})
    unknown = set(render_kw) - {"sampler", "seed", "fresnel", "branching", "capacity", "accel", "tile"}
    if unknown:
        raise FitError(f"render_options: unknown option(s) {', '.join(sorted(unknown))}")
    render_kw.update(spp=spp, max_depth=max_depth)
    if edge_grad not in EDGE_GRAD:
        raise FitError(f"edge_grad must be one of {', '.join(EDGE_GRAD)}, got {edge_grad!r}")
    if edge_grad == "auto":
        paths = edge_paths(scenes, comps, spp)
        if paths:
            render_kw["edge_grad"] = paths
    try:
        problem = Problem(scenes, comps, tgts, sqrtws, render_kw)
        ev0 = problem.evaluate(x0)
    except ValueError as e:  # jaxrt's checks of spp, max_depth, sampler, ...
        raise FitError(str(e)) from None
    _check_start(ev0, comps)

    kind, lo, hi = _params.constraint_arrays(comps)
    dtype = problem.dtype
    # The solvers' own arithmetic is tiny (a QR of n x k): it runs on the CPU, and its host callback runs the
    # renderer on the default device, so an accelerator is never re-entered from inside its own program.
    cpu = jax.devices("cpu")[0]
    args = jax.device_put((np.int32(problem.token), kind, lo.astype(dtype), hi.astype(dtype)), cpu)
    u0 = jax.device_put(_params.to_unconstrained(comps, x0).astype(dtype), cpu)
    driver = _driver(solver, rtol, atol, float(learning_rate), problem.n, len(comps), np.dtype(dtype).name)

    hist = {"loss": [ev0.loss], "grad": [float(np.linalg.norm((ev0.J * _dxdu(comps, u0)).T @ ev0.r))],
            "step": [0.0], "elapsed": [time.perf_counter() - t0], "values": [_params.by_path(comps, x0)]}
    best = {"u": np.asarray(u0), "loss": ev0.loss}
    last = {"u": np.asarray(u0)}

    def on_step(u, loss, gnorm):
        if problem.interrupted or not np.all(np.isfinite(u)):
            return not problem.interrupted
        values = _params.to_user(comps, u)
        step_size = float(np.linalg.norm(u - last["u"]))
        last["u"] = u
        if loss < best["loss"]:
            best.update(u=u, loss=loss)
        it = Iteration(len(hist["loss"]), loss, gnorm, step_size, time.perf_counter() - t0,
                       _params.by_path(comps, values))
        hist["loss"].append(loss), hist["grad"].append(gnorm), hist["step"].append(step_size)
        hist["elapsed"].append(it.elapsed), hist["values"].append(it.values)
        if callback is not None:
            callback(it)
        return True

    with problem:
        try:
            result = driver.run(u0, args, int(max_steps), on_step)
        except KeyboardInterrupt:
            result = "interrupted"
        if problem.interrupted:
            result = "interrupted"
    if result == "interrupted":
        warnings.append(f"interrupted after {len(hist['loss']) - 1} steps; reporting the best iterate so far")
    x_hat = _params.to_user(comps, best["u"])
    try:
        ev = problem.evaluate(x_hat)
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
    return FitResult(
        recovered=_params.by_path(comps, x_hat), initial=_params.by_path(comps, x0),
        stderr=_params.by_path(comps, unc.stderr), loss_history=hist["loss"], grad_norm_history=hist["grad"],
        step_size_history=hist["step"], elapsed_history=hist["elapsed"], steps=len(hist["loss"]) - 1,
        wall_time_s=time.perf_counter() - t0, solver=solver, result=result, success=success, warnings=warnings,
        cond=unc.cond, cond_scaled=unc.cond_scaled, covariance=unc.covariance, components=[c.name for c in comps],
        sigma=unc.sigma, n_residuals=problem.n_used,
        residual_images=problem.images(ev) if ev is not None else [], history_values=hist["values"],
        edge_grad=list(render_kw.get("edge_grad", ())),
    )


def _dxdu(comps: Sequence[Component], u) -> np.ndarray:
    """d x / d u per component (the chain rule from user units to the solver's variables)."""
    return np.array([c.constraint.derivative(v) for c, v in zip(comps, np.asarray(u, np.float64))])


def _check_start(ev, comps: Sequence[Component]) -> None:
    """Refuse a start whose render is not finite or that some fitted parameter does not affect at all."""
    if not np.all(np.isfinite(ev.r)) or not np.all(np.isfinite(ev.J)):
        raise FitError("the render or its derivatives at the start values are not finite (please report this)")
    dead = [c.name for c, col in zip(comps, ev.J.T) if not np.any(col != 0)]
    if dead:
        hints = dict.fromkeys(f"{c.base}: {_params.hint(c.base)}" for c in comps if c.name in dead)
        raise FitError(f"no pixel depends on {', '.join(dead)} at the start values (its Jacobian column is 0); "
                       f"{'; '.join(hints)}")
