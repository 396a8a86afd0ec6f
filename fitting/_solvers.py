"""The solvers of :func:`fitting.fit` built on optimistix (Levenberg-Marquardt, Gauss-Newton,
dogleg, BFGS, L-BFGS) and optax (Adam), stepped from Python with the renderer evaluated outside
their programs. Imported only where one of them solves (a one-unknown fit runs without them)."""

from __future__ import annotations

import functools
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx

import jaxrt

from . import _params
from ._run import LANDING_CHECKS, _grad, _Run
from ._params import forward

TAGS = frozenset()


# optimistix's message for ``singular`` is lineax's advice to whoever calls ``linear_solve``
# (pass ``AutoLinearSolver(well_posed=False)``, ...), which a fit's user cannot act on
SINGULAR = ("a step's linear solve failed: the Jacobian lost rank (a parameter the image stopped "
            "depending on, such as a colour driven to its bound); 'lm', the default, damps such steps")


def result_text(result) -> str:
    """optimistix's ``RESULTS`` item as ``name`` or ``name: message`` (``singular``: the fit's own
    message, :data:`SINGULAR`)."""
    for name, item in getattr(optx.RESULTS, "_name_to_item", {}).items():
        if bool(result == item):
            message = SINGULAR if name == "singular" else optx.RESULTS[result]
            return name if not message else f"{name}: {message}"
    return optx.RESULTS[result] or "successful"


def _model(u, args):
    """The residual's first-order model around the point the host evaluated: at ``u == u_eval``
    its value is ``r`` and its Jacobian ``J dx/du`` exactly, and that is the only point at which
    an optimistix step evaluates its function (``state.y_eval``)."""
    u_eval, r, J, kind, lo, hi = args
    return r + J @ (forward(u, kind, lo, hi) - forward(u_eval, kind, lo, hi))


class _Stepper:
    """An optimistix solver stepped from Python, the renderer evaluated outside its programs.

    Each step, the host evaluates residual and Jacobian at the point the solver asks for
    (``state.y_eval``) with the view programs, and the compiled ``step`` sees them through
    :func:`_model`. ``init`` and ``step`` depend only on (solver, n, k, dtype): compiled once,
    and, holding no host callback, kept in the persistent compilation cache like the renders.
    """

    def __init__(self, solver, least_squares: bool):
        self.solver, self.least_squares = solver, least_squares

    def fn(self, u, args):
        res = _model(u, args)
        return (res if self.least_squares else 0.5 * jnp.sum(res ** 2)), None

    def _metrics(self, state):
        """(loss, gradient) at the accepted iterate, from the solver's state (Gauss-Newton family:
        residual and Jacobian; quasi-Newton: value and gradient)."""
        info = state.f_info
        if self.least_squares:
            return 0.5 * jnp.sum(info.residual ** 2), info.jac.transpose().mv(info.residual)
        return info.f, info.grad

    @eqx.filter_jit
    def init(self, y, args):
        f_struct, aux_struct = jax.eval_shape(self.fn, y, args)
        return self.solver.init(self.fn, y, args, {}, f_struct, aux_struct, TAGS)

    @eqx.filter_jit
    def step(self, y, dynamic, static, args):
        state = eqx.combine(dynamic, static)
        new_y, state, _ = self.solver.step(self.fn, y, args, {}, state, TAGS)
        terminate, result = self.solver.terminate(self.fn, new_y, args, {}, state, TAGS)
        finite = jnp.all(jnp.isfinite(new_y))
        result = optx.RESULTS.where(finite, result, optx.RESULTS.nonfinite)
        loss, grad = self._metrics(state)
        return new_y, eqx.partition(state, eqx.is_array)[0], terminate, result, loss, jnp.linalg.norm(grad)


@functools.lru_cache(maxsize=32)
def stepper(solver: str, rtol: float, atol: float) -> _Stepper:
    if solver in ("bfgs", "lbfgs"):
        return _Stepper((optx.BFGS if solver == "bfgs" else optx.LBFGS)(rtol, atol), least_squares=False)
    cls = {"lm": optx.LevenbergMarquardt, "gauss-newton": optx.GaussNewton, "dogleg": optx.Dogleg}[solver]
    return _Stepper(cls(rtol, atol), least_squares=True)


@functools.lru_cache(maxsize=8)
def _adam(learning_rate: float):
    opt = optax.adam(learning_rate)

    @jax.jit
    def update(u, grad, opt_state):
        updates, opt_state = opt.update(grad, opt_state, u)
        return optax.apply_updates(u, updates), opt_state

    return opt, update


def solve_optx(run: _Run, stepper: _Stepper, u0, ev0, consts, max_steps: int, rtol: float, atol: float) -> str:
    kind, lo, hi = consts

    def pack(u_eval, ev):
        return (u_eval, jnp.asarray(ev.r), jnp.asarray(ev.J), kind, lo, hi)

    def start(u, ev):
        with jaxrt.CompileCounter() as c:
            ts = time.perf_counter()
            state = stepper.init(u, pack(u, ev))
            run.solver_s += 0.0 if c.programs else time.perf_counter() - ts
        return eqx.partition(state, eqx.is_array)

    def jump_to(jump):
        """Go on from a landing check's point: one recorded step, a fresh solver state there."""
        u_j, ev_j = jump
        u_j = jnp.asarray(u_j, u0.dtype)
        run.record(u_j, ev_j.loss, float(np.linalg.norm(_grad(run.comps, u_j, ev_j))))
        return u_j, ev_j, start(u_j, ev_j)

    u0 = jnp.asarray(u0)
    dynamic, static = start(u0, ev0)
    y, ev, landings, steps, fresh = u0, ev0, 0, 0, True
    while steps < max_steps:
        u_eval = dynamic.y_eval
        if not fresh:
            ev = run.evaluate(u_eval)
        ts = time.perf_counter()
        with jaxrt.CompileCounter() as c:
            new_y, dynamic, terminate, result, loss, gnorm = stepper.step(y, dynamic, static, pack(u_eval, ev))
            loss, gnorm = float(loss), float(gnorm)
        run.solver_s += 0.0 if c.programs else time.perf_counter() - ts
        steps += 1
        x_old, x_new = _params.to_user(run.comps, np.asarray(y)), _params.to_user(run.comps, np.asarray(new_y))
        loss_old = run.hist["loss"][-1]
        if not fresh:  # optimistix's first step only evaluates the start: not an iterate of its own
            run.record(new_y, loss, gnorm)
        else:
            steps -= 1
        fresh = False
        if not bool(result == optx.RESULTS.successful):
            return result_text(result)
        if not run.pixel and run.stalled(x_old, x_new, loss_old, loss, rtol, atol):
            terminate = True  # the loss's floor, in the user's units (optimistix reads the solver's)
        was_pixel = run.pixel
        at_new = np.array_equal(np.asarray(u_eval), np.asarray(new_y))
        switched = run.maybe_switch(x_old, x_new, loss_old, loss, bool(terminate), ev if at_new else None,
                                    np.asarray(new_y))
        y = new_y
        if switched:
            # a fresh trust region for the new derivative: the pixel phase's grew on steps that the
            # AD model would overshoot (8 rejected steps in a row in ``fitting demo``); the
            # evaluation at the new iterate has the plain-AD Jacobian too
            same = np.array_equal(np.asarray(u_eval), np.asarray(y))
            ev = ev.plain() if same else run.evaluate(np.asarray(y))
            dynamic, static = start(y, ev)
            fresh = True
            continue
        if bool(terminate) and was_pixel and run.pixel:
            # the pixel derivative's solve stopped where its own step is still long (a trust region
            # shrunk by rejected steps, not an optimum): look along that step for a lower loss
            jump = run.land(np.asarray(y), run.hist["loss"][-1], rtol, ev) if landings < 3 * LANDING_CHECKS else None
            landings += 1
            if jump is None:
                run.hand_over()
            else:
                y, ev, (dynamic, static) = jump_to(jump)
                steps, fresh = steps + 1, True
                continue
        if bool(terminate):
            if was_pixel:
                continue  # the pixel derivative's optimum: plain AD polishes from here
            if run.problem.edge_paths and landings < LANDING_CHECKS and steps < max_steps:
                landings += 1
                jump = run.land(np.asarray(y), run.hist["loss"][-1], rtol)
                if jump is not None:
                    y, ev, (dynamic, static) = jump_to(jump)
                    steps, fresh = steps + 1, True
                    continue
            return result_text(result)
    return result_text(optx.RESULTS.nonlinear_max_steps_reached)


def solve_adam(run: _Run, learning_rate: float, u0, ev0, max_steps: int, rtol: float, atol: float) -> str:
    """optax.adam on the same loss, with optimistix's Cauchy termination on (u, loss)."""
    opt, update = _adam(float(learning_rate))
    u, ev = jnp.asarray(u0), ev0
    opt_state = opt.init(u)
    loss = ev.loss
    for _ in range(max_steps):
        ts = time.perf_counter()
        new_u, opt_state = update(u, jnp.asarray(_grad(run.comps, u, ev), u.dtype), opt_state)
        run.solver_s += time.perf_counter() - ts
        if not bool(jnp.all(jnp.isfinite(new_u))):
            return result_text(optx.RESULTS.nonfinite)
        ev = run.evaluate(np.asarray(new_u))
        new_loss = ev.loss
        run.record(new_u, new_loss, float(np.linalg.norm(_grad(run.comps, new_u, ev))))
        if not math.isfinite(new_loss):
            return result_text(optx.RESULTS.nonfinite)
        du = np.abs(np.asarray(new_u - u))
        y_ok = np.max(du / (atol + rtol * np.abs(np.asarray(new_u)))) < 1
        f_ok = abs(new_loss - loss) < atol + rtol * abs(loss)
        u, loss = new_u, new_loss
        if y_ok and f_ok:
            return result_text(optx.RESULTS.successful)
    return result_text(optx.RESULTS.nonlinear_max_steps_reached)


