"""Choosing and constraining the parameters to fit.

A fit names parameters by path (``plastic.rho``, ``glass.eta``, ``floor.rho[0]``). Each path
becomes one or three *components* (a colour is three), and each component gets a smooth
bijection between an unconstrained number ``u`` (what the solver moves) and the value ``x``
in user units (what the renderer sees and what is reported):

* interval ``(lo, hi)``: ``x = lo + (hi - lo) sigmoid(u)``; colours ``rho``, ``rho_s``, ``rho_r``,
  ``rho_t`` in ``(0, 1)``, ``eta`` in ``(1, 4)``;
* positive ``x > lo``: ``x = lo + exp(u)``; ``p``, light powers, irradiances and radiances, ``ambient``,
  ``background`` (``lo = 0``).

A start on or outside a bound has no finite ``u``; it is moved inside by ``NUDGE`` of the
interval's width (or ``NUDGE * max(1, |lo|)`` above a lower bound), with a warning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import jaxrt

INTERVAL, POSITIVE = 0, 1
NUDGE = 1e-3


class FitError(ValueError):
    """Bad input to a fit (unknown path, target of the wrong size, NaN pixels, ...); one line."""


@dataclass(frozen=True)
class Constraint:
    """``kind`` is ``INTERVAL`` (``lo < x < hi``) or ``POSITIVE`` (``x > lo``; ``hi`` unused)."""

    kind: int
    lo: float
    hi: float = math.inf

    def forward(self, u):
        """Unconstrained -> user units (NumPy)."""
        u = np.asarray(u, np.float64)
        if self.kind == INTERVAL:
            return self.lo + (self.hi - self.lo) / (1.0 + np.exp(-u))
        return self.lo + np.exp(np.minimum(u, 700.0))

    def inverse(self, x):
        """User units -> unconstrained (NumPy); ``x`` must lie strictly inside."""
        x = np.asarray(x, np.float64)
        if self.kind == INTERVAL:
            t = (x - self.lo) / (self.hi - self.lo)
            return np.log(t) - np.log1p(-t)
        return np.log(x - self.lo)

    def derivative(self, u):
        """``dx/du`` (NumPy)."""
        u = np.asarray(u, np.float64)
        if self.kind == INTERVAL:
            s = 1.0 / (1.0 + np.exp(-u))
            return (self.hi - self.lo) * s * (1.0 - s)
        return np.exp(np.minimum(u, 700.0))

    def inside(self, x: float) -> float:
        """``x`` moved strictly inside the constraint (unchanged when it already is, by the nudge margin)."""
        if self.kind == INTERVAL:
            m = NUDGE * (self.hi - self.lo)
            return float(min(max(x, self.lo + m), self.hi - m))
        return float(max(x, self.lo + NUDGE * max(1.0, abs(self.lo))))

    def describe(self) -> str:
        return f"({self.lo:g}, {self.hi:g})" if self.kind == INTERVAL else f"> {self.lo:g}"


def field_of(base: str) -> str:
    """``plastic.rho_s`` -> ``rho_s``; ``lights[0].power`` -> ``power``; ``ambient`` -> ``ambient``."""
    return base.rsplit(".", 1)[-1]


def default_constraint(base: str) -> Constraint:
    field = field_of(base)
    if field in jaxrt.COLOR_FIELDS:
        return Constraint(INTERVAL, 0.0, 1.0)
    if field == "eta":
        return Constraint(INTERVAL, 1.0, 4.0)
    return Constraint(POSITIVE, 0.0)  # p, power, irradiance, radiance, ambient, background


def hint(base: str) -> str:
    """What usually makes ``base`` invisible: a question for warnings and errors."""
    field = field_of(base)
    mat = f"material {base.rsplit('.', 1)[0]!r}" if "." in base and not base.startswith("lights[") else base
    if field in ("rho_s", "p"):
        return f"is a highlight of {mat} in view?"
    if field == "eta":
        return f"is something with detail seen through {mat} (rho_t or rho_r non-zero)?"
    if field == "rho_r":
        return f"is anything reflected in {mat} in view?"
    if field == "rho_t":
        return f"is anything seen through {mat}?"
    if field in ("ambient", "background", "power", "irradiance", "radiance"):
        return f"does {base} reach any visible pixel?"
    return f"is a surface of {mat} visible and lit?"


def forward(u, kind, lo, hi):
    """Unconstrained -> user units for arrays of components (JAX, traceable, finite gradients)."""
    sig = lo + (hi - lo) * jax.nn.sigmoid(u)
    cap = math.log(jnp.finfo(jnp.result_type(u)).max) - 1.0
    pos = lo + jnp.exp(jnp.minimum(u, cap))
    return jnp.where(kind == POSITIVE, pos, sig)


@dataclass(frozen=True)
class Component:
    """One scalar unknown: ``base`` (a key of ``jaxrt.parameters``) and a channel for colours."""

    path: str  # the path the user asked for (``plastic.rho`` or ``plastic.rho[0]``)
    base: str
    channel: Optional[int]  # None for numbers (p, eta)
    constraint: Constraint

    @property
    def name(self) -> str:
        return self.base if self.channel is None else f"{self.base}[{self.channel}]"


def parse_path(path: str, scene_params: Mapping[str, np.ndarray]) -> tuple[str, Optional[int]]:
    """``"floor.rho[1]"`` -> ``("floor.rho", 1)``, checked against the scene's parameters
    (:func:`jaxrt.parse_path`; its errors as :class:`FitError`)."""
    try:
        return jaxrt.parse_path(path, scene_params)
    except jaxrt.PathError as e:
        raise FitError(str(e)) from None


def components(paths: Sequence[str], scene_params: Mapping[str, np.ndarray],
               bounds: Optional[Mapping[str, object]] = None) -> list[Component]:
    """The scalar unknowns of ``paths`` in order (a full colour gives three), with their constraints."""
    if isinstance(paths, str):
        paths = [paths]
    if not paths:
        raise FitError("no parameters to fit (params is empty)")
    out, seen = [], {}
    for path in paths:
        base, channel = parse_path(path, scene_params)
        channels = [channel] if channel is not None or np.ndim(scene_params[base]) == 0 else [0, 1, 2]
        for ch in channels:
            key = (base, ch)
            if key in seen:
                raise FitError(f"parameter {path!r} overlaps {seen[key]!r}: name each component once")
            seen[key] = path
            out.append(Component(path, base, ch, default_constraint(base)))
    if bounds:
        out = _apply_bounds(out, bounds)
    return out


def _lookup(mapping: Mapping[str, object], comp: Component, what: str):
    """The entry of ``mapping`` for ``comp``: by component name, else by base (a number or 3 values)."""
    for key in (comp.name, comp.base):
        if key in mapping:
            value = mapping[key]
            if key == comp.base and comp.channel is not None and _is_sequence(value):
                if len(value) != 3:
                    raise FitError(f"{what} {key}: expected a number or a list of 3, got {len(value)} values")
                value = value[comp.channel]
            elif key == comp.base and comp.channel is None and _is_sequence(value):
                raise FitError(f"{what} {key}: expected a number, got a list")
            return key, value
    return None, None


def _is_sequence(v) -> bool:
    return isinstance(v, (list, tuple)) or (isinstance(v, np.ndarray) and v.ndim > 0)


def _check_keys(mapping: Mapping[str, object], comps: Sequence[Component], what: str) -> None:
    known = {c.name for c in comps} | {c.base for c in comps} | {c.path for c in comps}
    for key in mapping:
        if key not in known:
            fitted = ", ".join(dict.fromkeys(c.path for c in comps))
            raise FitError(f"{what} names {key!r}, which is not being fitted (fitted: {fitted})")


def _apply_bounds(comps: list[Component], bounds: Mapping[str, object]) -> list[Component]:
    _check_keys(bounds, comps, "bounds")
    out = []
    for c in comps:
        key, b = None, None
        for k in (c.name, c.base, c.path):
            if k in bounds:
                key, b = k, bounds[k]
                break
        if key is None:
            out.append(c)
            continue
        if isinstance(b, (int, float)):  # a number: a new upper bound
            lo, hi = c.constraint.lo, float(b)
        elif isinstance(b, (list, tuple)) and len(b) == 2:
            lo = c.constraint.lo if b[0] is None else float(b[0])
            hi = None if b[1] is None else float(b[1])
        else:
            raise FitError(f"bounds {key}: expected (lo, hi) or a number (the upper bound), got {b!r}")
        if not math.isfinite(lo) or (hi is not None and not math.isfinite(hi)):
            raise FitError(f"bounds {key}: bounds must be finite numbers (use None for no upper bound)")
        if hi is None:
            out.append(Component(c.path, c.base, c.channel, Constraint(POSITIVE, lo)))
        else:
            if not hi > lo:
                raise FitError(f"bounds {key}: the upper bound {hi:g} must exceed the lower bound {lo:g}")
            out.append(Component(c.path, c.base, c.channel, Constraint(INTERVAL, lo, hi)))
    return out


def initial_values(comps: Sequence[Component], scene_params: Mapping[str, np.ndarray],
                   init: Optional[Mapping[str, object]]) -> tuple[np.ndarray, list[str]]:
    """Start values in user units (from ``init``, else the scene), moved inside the constraints."""
    init = dict(init or {})
    _check_keys(init, comps, "init")
    x, warnings = [], []
    for c in comps:
        key, value = _lookup(init, c, "init")
        if key is None:
            v = np.asarray(scene_params[c.base], np.float64)
            value = float(v if c.channel is None else v[c.channel])
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise FitError(f"init {key}: expected a number, got {value!r}") from None
        if not math.isfinite(value):
            raise FitError(f"init {key or c.name}: the start value must be finite, got {value}")
        moved = c.constraint.inside(value)
        if moved != value:
            warnings.append(f"start of {c.name} = {value:g} is on or outside its bounds {c.constraint.describe()}; "
                            f"starting at {moved:g} instead")
        x.append(moved)
    return np.asarray(x, np.float64), warnings


def constraint_arrays(comps: Sequence[Component]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(kind, lo, hi)`` per component, for :func:`forward`; ``hi`` of a positive one is a dummy."""
    kind = np.array([c.constraint.kind for c in comps], np.int32)
    lo = np.array([c.constraint.lo for c in comps], np.float64)
    hi = np.array([c.constraint.hi if c.constraint.kind == INTERVAL else c.constraint.lo + 1.0 for c in comps])
    return kind, lo, hi


def to_unconstrained(comps: Sequence[Component], x) -> np.ndarray:
    return np.array([c.constraint.inverse(v) for c, v in zip(comps, np.asarray(x, np.float64))])


def to_user(comps: Sequence[Component], u) -> np.ndarray:
    return np.array([c.constraint.forward(v) for c, v in zip(comps, np.asarray(u, np.float64))])


def by_path(comps: Sequence[Component], values) -> dict[str, object]:
    """Component values grouped back by the user's paths: a number, or a list of 3 for a full colour."""
    out: dict[str, object] = {}
    for c, v in zip(comps, values):
        v = None if v is None or not math.isfinite(float(v)) else float(v)
        if c.path == c.base and c.channel is not None:
            out.setdefault(c.path, []).append(v)
        else:
            out[c.path] = v
    return out


def texture_paths(paths: Sequence[str], scene_params: Mapping[str, Any]) -> list[str]:
    """The paths of ``paths`` that name a texture (a parameter of shape (H, W, 3))."""
    out = []
    for p in paths:
        base, _ = parse_path(p, scene_params)  # a channel of a texture is an error there
        if np.ndim(scene_params[base]) == 3:
            out.append(base)
    return out
