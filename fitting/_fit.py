"""``fit``: recover material parameters from target images with optimistix (or optax's Adam)."""

from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence

import jax.numpy as jnp
import numpy as np
from threadpoolctl import threadpool_limits

import jaxrt

from . import _params
from ._params import Component, FitError
from ._report import Uncertainty, uncertainty
from ._residuals import Problem, as_list, prepare_targets

SOLVERS = ("auto", "lm", "gauss-newton", "dogleg", "bfgs", "adam", "bracket", "lbfgs")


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
    timing: dict = field(default_factory=dict)  # where the time went (see fit)
    unseen: dict = field(default_factory=dict)  # per fitted texture: (H, W) bool, texels no view sees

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
            "timing": self.timing,
        }


# ----------------------------------------------------------------------------- fit


EDGE_GRAD = ("auto", "ad")
SWITCH_RATIO, CRAWL, REJECTS = 0.5, 3, 2  # see _Run.maybe_switch
POLISH_RTOL, POLISH_ATOL = 1e-3, 1e-6  # ... where the pixel derivative's solve has converged
LANDING_CHECKS = 2  # at most this many jumps off a stationary point of the point-sampled loss
RECENT = 4  # evaluations a solve keeps, to reuse at a point it comes back to (a landing check at Brent's best)


def edge_paths(scenes, comps: Sequence[Component], spp: Optional[int]) -> tuple[str, ...]:
    """What ``edge_grad="auto"`` differentiates as the pixel: the fitted ``eta`` paths of
    materials that refract in some view (``rho_t`` non-zero or fitted), when the pixels are
    antialiased (more than one sample per pixel in every view). With one sample per pixel the
    pixel *is* the point sample: a difference would only count single samples jumping across
    edges, and plain AD fits better (``fitting demo`` at spp 1: 9.6e-5 relative error of
    ``glass.eta`` with AD, 3.9e-4 with differences)."""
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
        edge make such a piece a false minimum (8.7e-5 off eta on a glass sphere, issue 23). The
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


CGOLD = 0.5 * (3.0 - math.sqrt(5.0))  # the golden section's fraction, 0.382
BRACKET_GROW, BRACKET_MAX_STEP = 2.0, 1.0  # bracketing: each step twice the last, at most 1 in u
SCAN = np.linspace(-4.0, 1.5, 12)  # a bounded unknown's scan, in u (eta in (1, 4): 1.05 .. 3.45)


def _result_text(name: str) -> str:
    """optimistix's text for its result ``name`` (``"successful"``, ``"nonlinear_max_steps_reached"``,
    ...; see :func:`fitting._solvers.result_text`), optimistix imported only for one that is not
    a success: the bracket (one unknown) runs without it."""
    if name == "successful":
        return name
    import optimistix as optx

    from ._solvers import result_text

    return result_text(getattr(optx.RESULTS, name))


def _solve_bracket(run: _Run, u0, ev0, max_steps: int, rtol: float) -> str:
    """One unknown: bracket the minimum of the loss, shrink the bracket with Brent's method on
    the loss values, and check the landing with the pixel derivative.

    - **Scan** (:func:`_scan`): a bounded unknown (eta, a colour channel) is first scanned at 12
      points across its interval, values alone (:meth:`Problem.value`, about 0.7 of a
      Jacobian's cost); the bracket is the lowest point and its neighbours, and Brent starts
      with the Jacobian at that point.
    - **Bracket** (:func:`_bracket`, an unbounded unknown or a lowest point at the scan's end),
      from the derivative at the start (the pixel derivative for
      an edge eta): a first step of its Gauss-Newton length downhill (at least 4 difference
      steps, at most ``BRACKET_MAX_STEP`` in the solver's variable ``u``), then steps of twice
      the length until the loss rises; a first step that does not lower the loss is tried on
      the other side too (both higher: the start brackets itself).
    - **Brent** (:func:`_brent`, Numerical Recipes' ``brent``): golden sections, and
      interpolating steps accepted only inside the bracket and shorter than half the step before
      last; the interpolating step is plain AD's Gauss-Newton step from the best point (exact
      within a piece of the sampled loss between sample crossings: quadratic convergence at a
      zero-residual optimum), else the parabola through the three best points. It stops when
      the bracket is narrower than ``0.04 * rtol * |x|`` in user units: the answer is a
      minimiser of the rendered loss itself, not a zero of a derivative, so neither plain AD's
      false stationary points nor the pixel derivative's bias near the optimum stop it.
    - **Landing** (:meth:`_Run.land`, at most ``LANDING_CHECKS`` times, edge etas only): at spp
      > 1 the loss has small local minima of its own where samples cross edges (1.4e-3 off eta
      from 2.0 on a 160x120 ``grid`` checker); the pixel derivative sees across them, and a
      lower loss along its Gauss-Newton step starts a new bracket there.

    Issue 23: from 1.1 on that checker, Levenberg-Marquardt with the pixel derivative ended at
    2.24, past the optimum 1.5 of a loss monotone in between. Every evaluation counts as a step
    against ``max_steps``; the history records the evaluations with a Jacobian that lower the
    loss (of the scan's values, the lowest, evaluated again with its Jacobian).
    """
    c = run.comps[0]
    budget = {"evals": 0, "max": max_steps}
    gn = {}  # u -> plain AD's Gauss-Newton step from u (in u)

    def gauss_newton(u, ev):
        Ju = (ev.J * _dxdu(run.comps, np.array([u])))[:, 0]
        JJ = float(Ju @ Ju)
        return (-float(Ju @ ev.r) / JJ if JJ > 0 and math.isfinite(JJ) else math.nan), float(Ju @ ev.r), JJ

    def keep(u, ev) -> float:
        """The loss at ``u``: its Gauss-Newton step kept, recorded when it is the lowest yet."""
        uu = np.array([u])
        loss = _finite_loss(ev)
        gn[u] = gauss_newton(u, ev)[0]
        if loss < run.best_loss:
            run.record(uu, loss, float(np.linalg.norm(_grad(run.comps, uu, ev))))
        return loss

    def f(u):
        budget["evals"] += 1
        return keep(u, run.evaluate(np.array([u]), pixel=False))

    def value(u):  # the loss alone (the scan): about 0.7 of a Jacobian's cost
        budget["evals"] += 1
        return _finite_loss(run.problem.value(_params.to_user(run.comps, np.array([u]))))

    def tol(u):  # Brent's tolerance in u: 0.01 rtol of the user value
        return 0.01 * rtol * max(abs(float(c.constraint.forward(u))), 1e-12) / max(
            abs(float(c.constraint.derivative(u))), 1e-300) + 1e-12 * (1.0 + abs(u))

    def diff_step(u):  # the largest difference step of an edge eta, in u
        d = max(abs(float(c.constraint.derivative(u))), 1e-300)
        return max([run.problem.steps[p] / d for p in run.problem.edge_paths], default=0.0)

    u, loss, ev = float(np.asarray(u0)[0]), float(ev0.loss), ev0
    gn[u] = gauss_newton(u, ev0.plain() if ev0.pixel else ev0)[0]
    run.pixel, run.switched_at = False, 0  # the start's derivative gives the direction; values from here
    t = None  # the first bracketing step: from the derivative at the start, the landing's length after a jump
    found = _scan(value, u, loss, budget) if c.constraint.kind == _params.INTERVAL and max_steps > len(SCAN) else None
    if found is not None and found[1] != u:  # the scan's lowest point, with its Jacobian (Brent's first step)
        lo, mid, hi, _ = found
        found = (lo, mid, hi, f(mid))
    for landing in range(LANDING_CHECKS + 1):
        if found is None and landing == 0 and run.problem.edge_paths:
            ev = run.problem.with_pixel(ev)  # the start's pixel derivative gives the bracket's direction
        _, g, H = gauss_newton(u, ev)
        if t is None:
            t_min = max(4.0 * diff_step(u), 100.0 * tol(u))
            t = min(max(abs(g) / H if H > 0 else t_min, t_min), BRACKET_MAX_STEP)
        if found is None:
            found = _bracket(f, u, loss, -1.0 if g > 0 else 1.0, t, budget)
        if found is None:
            return _result_text("nonlinear_max_steps_reached")
        checks = bool(run.problem.edge_paths) and landing < LANDING_CHECKS
        a, x, b, fx, kink = _brent(f, *found, tol, gn, budget, stop_at_kink=checks)
        if x is None:
            return _result_text("nonlinear_max_steps_reached")
        if not checks or budget["evals"] >= max_steps:
            break
        n0 = run.problem.timing["calls"]
        jump = run.land(np.array([x]), fx, rtol)
        budget["evals"] += run.problem.timing["calls"] - n0
        if jump is None:
            if kink:  # no lower loss across the kink: shrink the bracket to the tolerance
                a, x, b, fx, _ = _brent(f, a, x, b, fx, tol, gn, budget)
                if x is None:
                    return _result_text("nonlinear_max_steps_reached")
            break
        u_j, ev = jump
        found = None
        u = float(np.asarray(u_j)[0])
        t, loss = max(abs(u - x), 100.0 * tol(u)), keep(u, ev)
    return _result_text("successful")


def _finite_loss(ev) -> float:
    """An evaluation's loss, inf where it is not finite (Brent compares losses)."""
    return float(ev.loss) if math.isfinite(ev.loss) else math.inf


def _scan(f, u0: float, f0: float, budget):
    """A bounded unknown's scan: the loss at ``SCAN`` (12 points across the interval, in u) and at
    the start; ``(lo, mid, hi, f(mid))`` around the lowest, or None (then bracketed from the
    start) when the lowest is at an end of the scan. A loss can fall towards the far end of the
    interval from a start on the wrong side of a ridge: a water surface seen from below
    (eta 1.33), where from 1.6 on the loss falls as eta grows towards 4 (Snell's window shrinks
    away from a misaligned checker); a start-based bracket follows it there."""
    pts = sorted({float(x): None for x in SCAN} | {u0: None})
    vals = [f0 if x == u0 else f(x) for x in pts]
    i = int(np.argmin(vals))
    if i in (0, len(pts) - 1):
        return None
    return pts[i - 1], pts[i], pts[i + 1], vals[i]


def _bracket(f, ua: float, fa: float, s: float, t: float, budget):
    """``(lo, mid, hi, f(mid))`` with ``f(mid)`` below ``f`` at both ends, searched from ``ua``
    in the direction ``s`` with a first step ``t`` (see :func:`_solve_bracket`); None when the
    evaluation budget runs out."""
    ub = ua + s * t
    fb = f(ub)
    if fb >= fa:  # uphill or overshot: look on the other side too
        uc = ua - s * t
        fc = f(uc)
        if fc >= fa:
            return min(ub, uc), ua, max(ub, uc), fa
        ub, fb, s = uc, fc, -s
    while budget["evals"] < budget["max"]:  # (ua, fa) -> (ub, fb) downhill: longer steps until the loss rises
        t = min(BRACKET_GROW * abs(ub - ua), max(BRACKET_MAX_STEP, abs(ub - ua)))
        uc = ub + s * t
        fc = f(uc)
        if fc > fb:
            return min(ua, uc), ub, max(ua, uc), fb
        ua, fa, ub, fb = ub, fb, uc, fc
    return None


def _brent(f, a: float, x: float, b: float, fx: float, tol, gn, budget, stop_at_kink: bool = False):
    """Brent's minimisation in the bracket ``a < x < b`` (``f(x)`` below both ends): ``(a, x, b,
    f(x), kink)`` once the bracket is narrower than ``4 tol(x)`` (``kink`` False), or, with
    ``stop_at_kink``, as soon as it is narrower than a quarter of the Gauss-Newton step from its
    best point (``kink`` True: a minimum made by samples crossing an edge, not a stationary point
    of a smooth piece); ``x`` None when the evaluation budget runs out. ``gn[x]``: a Gauss-Newton
    step from ``x``, tried before the parabola."""
    w = v = x
    fw = fv = fx
    d, e = 0.0, b - a  # e: the step before last (the bracket at first: a Gauss-Newton step may go first)
    while True:
        xm = 0.5 * (a + b)
        tol1 = tol(x)
        tol2 = 2.0 * tol1
        if abs(x - xm) <= tol2 - 0.5 * (b - a):
            return a, x, b, fx, False
        if stop_at_kink and b - a < 0.25 * abs(gn.get(x, 0.0)):
            return a, x, b, fx, True
        if budget["evals"] >= budget["max"]:
            return a, None, b, None, False
        golden = True
        if abs(e) > tol1:  # an interpolating step: Gauss-Newton from x, else a parabola through x, w, v
            etemp, e = e, d
            step = gn.get(x, math.nan)
            if math.isfinite(step) and abs(step) < 0.5 * abs(etemp) and a + tol2 <= x + step <= b - tol2:
                d, golden = step, False
            else:
                r = (x - w) * (fx - fv)
                q = (x - v) * (fx - fw)
                p = (x - v) * q - (x - w) * r
                q = 2.0 * (q - r)
                if q > 0.0:
                    p = -p
                q = abs(q)
                if abs(p) < abs(0.5 * q * etemp) and q * (a - x) < p < q * (b - x):
                    d, golden = p / q, False
                    if (x + d) - a < tol2 or b - (x + d) < tol2:
                        d = math.copysign(tol1, xm - x)
        if golden:
            e = (a - x) if x >= xm else (b - x)
            d = CGOLD * e
        u = x + (d if abs(d) >= tol1 else math.copysign(tol1, d))
        fu = f(u)
        if fu <= fx:
            if u >= x:
                a = x
            else:
                b = x
            v, w, x, fv, fw, fx = w, x, u, fw, fx, fu
        else:
            if u < x:
                a = u
            else:
                b = u
            if fu <= fw or w == x:
                v, w, fv, fw = w, u, fw, fu
            elif fu <= fv or v == x or v == w:
                v, fv = u, fu


def _grad(comps, u, ev) -> np.ndarray:
    """The loss gradient in the solver's variables: ``(J dx/du)^T r``."""
    return (ev.J * _dxdu(comps, u)).T @ ev.r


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

    plist = list(params) if not isinstance(params, str) else [params]
    textures = _params.texture_paths(plist, scenes[0].params)
    if textures:
        scalars = [p for p in plist if _params.parse_path(p, scenes[0].params)[0] not in textures]
        comps = _params.components(scalars, scenes[0].params, bounds and {k: v for k, v in bounds.items()
                                                                          if k not in textures}) if scalars else []
        for i, s in enumerate(scenes[1:], 1):
            for path in textures:
                if np.shape(s.params.get(path)) != np.shape(scenes[0].params[path]):
                    raise FitError(f"texture {path!r} is not in scene {i} with the shape {np.shape(scenes[0].params[path])}"
                                   f" ({s.file or 'views must share materials'})")
        tgts, sqrtws, _ = prepare_targets(scenes, targets, mask, weights, warnings)
        render_kw = dict(render_options or {}, spp=spp, max_depth=max_depth)
        from . import _texels  # lineax, optimistix: imported where a texture is fitted

        try:
            return _texels.fit_textures(scenes, tgts, sqrtws, plist, comps, solver=solver, init=init, bounds=bounds,
                                        max_steps=int(max_steps), rtol=rtol, atol=atol, render_kw=render_kw, prior=prior,
                                        callback=callback, t0=t0, warnings=warnings, noise_sigma=noise_sigma)
        except ValueError as e:
            if isinstance(e, FitError):
                raise
            raise FitError(str(e)) from None
    if prior is not None:
        raise FitError("prior applies to textures; none of the fitted parameters is one")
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
    render_kw = dict(render_options or {})
    unknown = set(render_kw) - {"sampler", "seed", "fresnel", "branching", "capacity", "accel", "tile"}
    if unknown:
        raise FitError(f"render_options: unknown option(s) {', '.join(sorted(unknown))}")
    render_kw.update(spp=spp, max_depth=max_depth)
    if edge_grad not in EDGE_GRAD:
        raise FitError(f"edge_grad must be one of {', '.join(EDGE_GRAD)}, got {edge_grad!r}")
    paths = edge_paths(scenes, comps, spp) if edge_grad == "auto" else ()
    try:
        problem = Problem(scenes, comps, tgts, sqrtws, render_kw, paths)
        setup_s = time.perf_counter() - t0
        # the bracket takes its direction from the start's pixel derivative only where its scan fails
        ev0 = problem.evaluate(x0, pixel=bool(paths) and solver != "bracket")
    except ValueError as e:  # jaxrt's checks of spp, max_depth, sampler, ...
        raise FitError(str(e)) from None
    _check_start(ev0, comps)

    kind, lo, hi = _params.constraint_arrays(comps)
    dtype = problem.dtype
    consts = (jnp.asarray(kind), jnp.asarray(lo, dtype), jnp.asarray(hi, dtype))
    u0 = _params.to_unconstrained(comps, x0).astype(dtype)
    run = _Run(problem, comps, callback, t0)
    run.record(u0, ev0.loss, float(np.linalg.norm(_grad(comps, u0, ev0))))
    run.hist["values"][0] = _params.by_path(comps, x0)  # exactly the start (not through u and back)
    try:
        if solver == "bracket":
            result = _solve_bracket(run, u0, ev0, int(max_steps), rtol)
        else:  # optimistix, optax (and equinox): imported where they solve, 0.6 s of a one-unknown fit's start
            from . import _solvers

            if solver == "adam":
                result = _solvers.solve_adam(run, learning_rate, u0, ev0, int(max_steps), rtol, atol)
            else:
                result = _solvers.solve_optx(run, _solvers.stepper(solver, rtol, atol), u0, ev0, consts,
                                             int(max_steps), rtol, atol)
    except KeyboardInterrupt:
        result = "interrupted"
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
    timing["total_s"] = time.perf_counter() - t0
    return FitResult(
        recovered=_params.by_path(comps, x_hat), initial=_params.by_path(comps, x0),
        stderr=_params.by_path(comps, unc.stderr), loss_history=hist["loss"], grad_norm_history=hist["grad"],
        step_size_history=hist["step"], elapsed_history=hist["elapsed"], steps=len(hist["loss"]) - 1,
        wall_time_s=time.perf_counter() - t0, solver=solver, result=result, success=success, warnings=warnings,
        cond=unc.cond, cond_scaled=unc.cond_scaled, covariance=unc.covariance, components=[c.name for c in comps],
        sigma=unc.sigma, n_residuals=problem.n_used,
        residual_images=problem.images(ev) if ev is not None else [], history_values=hist["values"],
        edge_grad=list(paths), timing=timing,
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
