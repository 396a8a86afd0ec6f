"""One unknown: the minimum of the loss bracketed from the start, then Brent's method on the
loss values (:func:`_solve_bracket`)."""

from __future__ import annotations

import math

import numpy as np

from . import _params
from ._run import LANDING_CHECKS, _dxdu, _grad, _Run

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

    From 1.1 on that checker, Levenberg-Marquardt with the pixel derivative ended at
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
