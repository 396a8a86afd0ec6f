"""Reflection, refraction and dielectric Fresnel: small pure functions, tested alone.

Conventions: ``v`` points away from the surface toward where the ray came from
(``v = -ray direction``), ``n`` is the unit normal turned to the side of ``v`` (``n.v >= 0``),
``eta1`` is the index on ``v``'s side and ``eta2`` the index on the other side.
"""

from __future__ import annotations

import jax.numpy as jnp

from ._math import dot, safe_div, safe_sqrt, scale, select, where


def reflect(v, n):
    """Mirror direction ``r = 2 n (n.v) - v``."""
    return scale(n, 2.0 * dot(n, v)) - v


# The index ratio ``eta1/eta2`` the formulas see is clamped to ``[1/RATIO_LIMIT, RATIO_LIMIT]``:
# the format allows eta up to 1e30, whose square overflows float32 (3.4e38), and
# ``refract_cos2_sq`` squares the ratio. Clamping changes a direction only where ``sin1`` lies
# below ``1/RATIO_LIMIT`` (1e-15, below float32's resolution of a unit direction): such a ray
# is totally internally reflected from eta = 1e15 on whatever the index.
RATIO_LIMIT = 1e15


def _ratio(ratio):
    return jnp.clip(ratio, 1.0 / RATIO_LIMIT, RATIO_LIMIT)


def refract_cos2_sq(cos1, ratio):
    """``1 - ratio^2 (1 - cos1^2)`` with ``ratio = eta1/eta2``: below 0 means total internal reflection.
    ``ratio`` is clamped to ``[1e-15, 1e15]`` (``RATIO_LIMIT``), so no square overflows.

    Evaluated as ``(1 - ratio)(1 + ratio) + (ratio cos1)^2``, which has no cancellation where the
    indices match: at ``ratio = 1`` it is exactly ``cos1^2`` (the plain form rounds
    ``1 - (1 - cos1^2)`` to 0 for ``cos1`` below ~3e-4 in float32, so ``eta = 1`` reflected
    everything at grazing incidence).
    """
    return _cos2_sq(cos1, _ratio(ratio))


def _cos2_sq(cos1, ratio):
    """:func:`refract_cos2_sq` of a ratio already clamped."""
    return (1.0 - ratio) * (1.0 + ratio) + jnp.square(ratio * cos1)


def refract(v, n, ratio, vn=None):
    """Snell's law: ``t = ratio ((v.n) n - v) - n sqrt(1 - ratio^2 (1 - (v.n)^2))``.

    Returns ``(t, tir)``; where ``tir`` is true there is no refracted ray and ``t`` is 0. ``ratio``
    is clamped as in :func:`refract_cos2_sq`. ``vn``:
    ``v.n`` where the caller has it already.
    """
    vn = dot(v, n) if vn is None else vn
    ratio = _ratio(ratio)
    k = _cos2_sq(vn, ratio)
    tir = k < 0
    t = scale(scale(n, vn) - v, ratio) - scale(n, safe_sqrt(k))
    return where(tir, 0.0, t), tir


def _grazing_floor(x):
    """The smallest cosine the Fresnel quotients see: ``tiny^(1/4)`` (1.1e-77 in float64, 1.8e-10
    in float32). Below it the quotients' denominators (``~ eta cos``) and their squares, which the
    derivatives divide by, would underflow, and ``0 * inf`` would be NaN (in the total internal
    reflection branch that ``where`` discards too). F moves by less than its rounding there."""
    return jnp.finfo(jnp.result_type(x)).tiny ** 0.25


def fresnel_exact(cos1, eta1, eta2):
    """Unpolarized dielectric reflectance ``F = (rho_par^2 + rho_perp^2) / 2``.

    ``cos1 = clamp(n.v, 0, 1)``; total internal reflection gives ``F = 1``. Toward grazing
    incidence F tends to 1 (where ``eta1 != eta2``; with equal indices there is no interface
    and F is 0 at every angle); ``cos1`` is floored at :func:`_grazing_floor`, so this limit and
    every derivative stay finite.
    """
    cos1 = jnp.clip(cos1, _grazing_floor(cos1), 1.0)
    ratio = eta1 / eta2
    k = refract_cos2_sq(cos1, ratio)
    tir = k < 0
    cos2 = safe_sqrt(k)
    r_par, r_perp = _quotients(cos1, cos2, eta1, eta2, ratio)
    f = 0.5 * (r_par * r_par + r_perp * r_perp)
    return select(tir, 1.0, f)


# Past this index the Fresnel quotients are taken in the (clamped) index ratio: with the indices
# themselves, the squared denominators of their derivatives (~ eta^2) overflowed float32 from
# eta ~1e19 on, and 0 * inf was NaN in a forward-mode derivative (tests/test_extremes.py).
QUOTIENT_LIMIT = 1e4


def _quotients(cos1, cos2, eta1, eta2, ratio):
    """Fresnel's amplitude ratios ``(rho_par, rho_perp)``: with the indices up to
    ``QUOTIENT_LIMIT`` (the rounding every test of the formula was measured with), in the clamped
    ratio past it (the same quotients divided through by ``eta2``). Each form is fed only values
    it can take (the other's inputs are replaced by 1), so no discarded derivative is inf."""
    big = jnp.maximum(eta1, eta2) > QUOTIENT_LIMIT
    e1, e2 = select(big, 1.0, eta1), select(big, 1.0, eta2)
    q = _ratio(select(big, ratio, 1.0))
    r_par = select(big, safe_div(cos1 - q * cos2, cos1 + q * cos2, 1.0),
                   safe_div(e2 * cos1 - e1 * cos2, e2 * cos1 + e1 * cos2, 1.0))
    r_perp = select(big, safe_div(q * cos1 - cos2, q * cos1 + cos2, 1.0),
                    safe_div(e1 * cos1 - e2 * cos2, e1 * cos1 + e2 * cos2, 1.0))
    return r_par, r_perp


def fresnel_schlick(cos1, eta1, eta2):
    """Schlick's ``F = R0 + (1 - R0)(1 - cos)^5`` with the cosine on the optically thinner side."""
    cos1 = jnp.clip(cos1, 0.0, 1.0)
    ratio = eta1 / eta2
    k = refract_cos2_sq(cos1, ratio)
    tir = k < 0
    cos2 = safe_sqrt(k)
    cos = select(eta1 <= eta2, cos1, cos2)
    r0 = jnp.square((eta1 - eta2) / (eta1 + eta2))
    f = r0 + (1.0 - r0) * (1.0 - cos) ** 5
    return select(tir, 1.0, f)
