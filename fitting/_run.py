"""The host side of a scalar fit's solve (:class:`_Run`): its evaluations, the derivative in
use (the pixel derivative of a refracting ``eta`` or plain AD, and when one hands over to the
other), the history, the best iterate and the timing. The solvers (:mod:`fitting._bracket`,
:mod:`fitting._solvers`) drive it."""

from __future__ import annotations

import collections
import math
import time
from typing import Sequence

import numpy as np

from . import _params
from ._params import Component
from ._result import Iteration

SWITCH_RATIO, CRAWL, REJECTS = 0.5, 3, 2  # see _Run.maybe_switch
POLISH_RTOL, POLISH_ATOL = 1e-3, 1e-6  # ... where the pixel derivative's solve has converged
LANDING_CHECKS = 2  # at most this many jumps off a stationary point of the point-sampled loss
RECENT = 4  # evaluations a solve keeps, to reuse at a point it comes back to (a landing check at Brent's best)


class _Run:
    """The host side of one solve: evaluations, the derivative in use, history, best iterate, timing."""

    def __init__(self, problem, comps, callback, t0):
        self.problem, self.comps, self.callback, self.t0 = problem, comps, callback, t0
        self.pixel = bool(problem.edge_paths)  # start with the pixel derivative where there is one
        self.switched_at = None
        self.crawl, self.last_d = 0, None  # accepted crawling steps in a row, the last eta step (maybe_switch)
        self.rejected, self.rejects = False, 0  # whether the last step was rejected; how many in a row
        self.solver_s = 0.0
        self.hist = {"loss": [], "grad": [], "step": [], "elapsed": [], "values": []}
        self.best_u, self.best_loss, self.last_u = None, math.inf, None
        self.recent = collections.OrderedDict()  # u's bytes -> evaluation, the last RECENT of them

    def evaluate(self, u, pixel=None):
        ev = self.problem.evaluate(_params.to_user(self.comps, u), self.pixel if pixel is None else pixel)
        key = np.asarray(u, np.float64).tobytes()
        self.recent.pop(key, None)
        self.recent[key] = ev
        while len(self.recent) > RECENT:
            self.recent.popitem(last=False)
        return ev

    def plain_at(self, u):
        """A recent evaluation at ``u`` with its plain-AD Jacobian, else None."""
        ev = self.recent.get(np.asarray(u, np.float64).tobytes())
        return ev.plain() if ev is not None else None

    def pixel_at(self, u):
        """The evaluation at ``u`` with the pixel derivative: a recent one at ``u`` (with the two
        values of the difference added where it has none, :meth:`Problem.with_pixel`), else a new one."""
        ev = self.recent.get(np.asarray(u, np.float64).tobytes())
        return self.problem.with_pixel(ev) if ev is not None else self.evaluate(u, pixel=True)

    def record(self, u, loss, gnorm):
        u = np.asarray(u, np.float64)
        step_size = 0.0 if self.last_u is None else float(np.linalg.norm(u - self.last_u))
        self.last_u = u
        if loss < self.best_loss:
            self.best_u, self.best_loss = u, loss
        values = _params.by_path(self.comps, _params.to_user(self.comps, u))
        elapsed = time.perf_counter() - self.t0
        for key, v in zip(("loss", "grad", "step", "elapsed", "values"), (loss, gnorm, step_size, elapsed, values)):
            self.hist[key].append(v)
        if self.callback is not None and len(self.hist["loss"]) > 1:
            self.callback(Iteration(len(self.hist["loss"]) - 1, loss, gnorm, step_size, elapsed, values))

    @staticmethod
    def _gauss_newton_step(ev) -> np.ndarray:
        """The Gauss-Newton step in user units from an evaluation (columns scaled to unit norm)."""
        scale = np.linalg.norm(ev.J, axis=0)
        scale[scale == 0] = 1.0
        return np.linalg.lstsq(ev.J / scale, -ev.r, rcond=None)[0] / scale

    def _near(self, ev) -> bool:
        """Whether the pixel derivative's Gauss-Newton step from ``ev`` (a pixel evaluation) moves
        every edge eta by less than its difference step: the optimum is within what the
        difference resolves, where plain AD is the better derivative. Far away, plain AD is
        blind to the edges' motion and stops wherever a piece of the sampled loss is flat."""
        delta = self._gauss_newton_step(ev)
        return all(abs(delta[c]) < self.problem.steps[p] for c, p in zip(self.problem.edge_columns,
                                                                          self.problem.edge_paths))

    def hand_over(self) -> bool:
        """Leave the pixel derivative for plain AD, for good, from the last recorded iterate."""
        self.pixel = False
        self.switched_at = len(self.hist["loss"]) - 1
        return True

    def maybe_switch(self, x_old, x_new, loss_old, loss_new, converged, ev=None, u=None) -> bool:
        """Hand over from the pixel derivative to plain AD (for good) where the former has done its
        part; True when it does. The pixel derivative leads into the right basin from far starts,
        but near the optimum it is steeper than the slope of the sampled loss and the steps crawl
        (the loss falling ~15% a step for 18 steps in ``fitting demo``), where plain AD converges
        quadratically. The hand-over: ``CRAWL`` accepted steps in a row, each lowering the loss by
        less than half (``SWITCH_RATIO``) while eta moves less than its difference step (finer
        than the difference resolves) and less than, in the direction of, its last step (linear
        convergence; a rejected step in between means the trust region, not the optimum, keeps
        the steps small), or the pixel phase converging at ``POLISH_RTOL`` (the
        difference resolves eta to about its step), or the solver converging. Neither of the
        first two counts a step right after a rejected one (the trust region made it small), nor
        where the pixel derivative's own Gauss-Newton step would still move eta by more than its
        difference step (:meth:`_near`: from 1.1 on a 160x120 checker, a hand-over 0.75 away
        from the optimum stopped there). Also ``REJECTS`` rejected steps in a row where the pixel
        derivative's Gauss-Newton step from the iterate ``u`` is near: at the optimum the
        difference resolves, its model (steeper than the sampled loss, and biased by the
        samples that cross edges) proposes steps the loss refuses at every length (started at
        the truth of the bundled scene at 320x240: 22 rejected steps, 21 s, before plain AD took
        over and converged in 3)."""
        if not self.pixel:
            return False
        accepted = bool(np.any(x_new != x_old))
        after_rejection, self.rejected = self.rejected, not accepted
        self.rejects = 0 if accepted else self.rejects + 1
        if not accepted:
            self.crawl, self.last_d = 0, None
            if not converged and not (self.rejects >= REJECTS and u is not None and self._near(self.pixel_at(u))):
                return False
            return self.hand_over()
        d = np.asarray([x_new[c] - x_old[c] for c in self.problem.edge_columns])
        if after_rejection and not converged:
            self.last_d = d  # the trust region, not the optimum, made this step small
            return False
        small = all(abs(di) < self.problem.steps[p] for di, p in zip(d, self.problem.edge_paths))
        # (an accepted step from here on) linear convergence: each eta step shorter than the last and in the same direction
        shrinking = self.last_d is not None and bool(np.all(d * self.last_d > 0) and np.all(abs(d) < abs(self.last_d)))
        self.crawl = self.crawl + 1 if small and shrinking and loss_new > SWITCH_RATIO * loss_old else 0
        self.last_d = d
        loose = np.all(np.abs(x_new - x_old) <= POLISH_ATOL + POLISH_RTOL * np.abs(x_new)) \
            and abs(loss_old - loss_new) <= POLISH_ATOL + POLISH_RTOL * abs(loss_new)
        near = ev is None or not ev.pixel or self._near(ev)
        if (converged or loose or self.crawl >= CRAWL) and near:
            return self.hand_over()
        return False

    def stalled(self, x_old, x_new, loss_old, loss_new, rtol: float, atol: float) -> bool:
        """Whether an accepted step lowered the loss by at most ``rtol`` of itself while moving
        every parameter by at most ``atol + rtol`` of its value, in the user's units: the loss has
        reached its floor (a target the render cannot match, such as one made elsewhere, with
        other samples). optimistix's Cauchy test reads the solver's variables, where a value at
        the middle of its range (``rho_s`` 0.5 is 0 as a logit) must settle to ``atol`` (1e-9): on
        the piecewise-smooth sampled loss that took 35 steps of rejections and 1e-7 steps (a
        160x120 fit to a 64-spp target). The loss's test has no ``atol``, so a loss falling
        towards 0 (a target the render matches) is never stalled: it converges as before."""
        if not np.any(x_new != x_old) or not loss_new <= loss_old:
            return False
        return bool(loss_old - loss_new <= rtol * abs(loss_new)
                    and np.all(np.abs(x_new - x_old) <= atol + rtol * np.abs(x_new)))

    def land(self, u, loss, rtol, evp=None):
        """A landing check at a stationary point of plain AD: the Gauss-Newton step of the pixel
        derivative, and the loss along it at 1, 2, 4, ... times its length up to twice the
        difference step. Returns a point of lower loss (the solve goes on from there) or None.

        Plain AD is the exact derivative of the point-sampled loss between sample crossings, and
        stops where a piece of it is stationary: near the optimum, a few samples that crossed an
        edge make such a piece a false minimum (8.7e-5 off eta on a glass sphere). The
        pixel derivative sees across the crossings; at the true optimum its step is ~0 or leads
        nowhere lower."""
        p = self.problem
        delta = self._gauss_newton_step(evp if evp is not None else self.pixel_at(u))
        x = _params.to_user(self.comps, u)
        cols = p.edge_columns
        d_eta = np.abs(delta[cols])
        if np.all(d_eta <= 0.1 * rtol * np.abs(x[cols])):
            return None
        best = (loss, None)
        h = np.array([p.steps[q] for q in p.edge_paths])
        if np.all(d_eta <= 2.0 * h):  # near: 1, 2, 4, ... times the step, up to twice the difference step
            ts = [2.0 ** i for i in range(13) if i == 0 or np.all(2.0 ** i * d_eta <= 2.0 * h)]
        else:  # a step longer than the difference resolves: the step and its halves
            ts = [1.0, 0.5, 0.25, 0.125]
        for t in ts:
            xt = np.array([c.constraint.inside(v) for c, v in zip(self.comps, x + t * delta)])
            ut = _params.to_unconstrained(self.comps, xt)
            evt = self.evaluate(ut, pixel=self.pixel)
            if evt.loss < best[0]:
                best = (evt.loss, (ut, evt))
            elif best[1] is not None:
                break  # past the lowest point found along the step
        return best[1]

    def timing(self) -> dict:
        t = dict(self.problem.timing)
        t["solver_s"] = self.solver_s
        t["steps"] = max(0, len(self.hist["loss"]) - 1)
        t["per_step_render_s"] = t["render_s"] / max(1, t["calls"])
        t["pixel_steps"] = self.switched_at if self.switched_at is not None else (
            t["steps"] if self.problem.edge_paths else 0)
        return t


def _grad(comps, u, ev) -> np.ndarray:
    """The loss gradient in the solver's variables: ``(J dx/du)^T r``."""
    return (ev.J * _dxdu(comps, u)).T @ ev.r


def _dxdu(comps: Sequence[Component], u) -> np.ndarray:
    """d x / d u per component (the chain rule from user units to the solver's variables)."""
    return np.array([c.constraint.derivative(v) for c, v in zip(comps, np.asarray(u, np.float64))])
