"""Backlash-like hysteresis, eq. (12)-(13) (Su et al. 2000), S-2.

    dphi/dt = alpha |dv/dt| (c v - phi) + B_1 dv/dt,   c > 0, c > B_1.

The model is rate independent.  With u := phi - c v (= d_1(v) of eq. (13)) the exact update
over a monotone stroke v_a -> v_b, s = sgn(v_b - v_a), is

    u_b = u_a E + s (B_1 - c)/alpha (1 - E),   E = exp(-alpha |v_b - v_a|),

so no dv/dt is ever needed (S-2, S-9).  ``ode_rhs`` is the ODE form (12), kept as a
reference for tests.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._pytree import pytree_dataclass

Array = jax.Array


@pytree_dataclass
class Backlash:
    """Hysteresis parameters of eq. (12): ``alpha`` > 0, slope ``c`` > 0 and ``B1`` < c (scalars)."""

    alpha: Array
    c: Array
    B1: Array


def segment(u: Array, v_a: Array, v_b: Array, p: Backlash, width: float = 0.0) -> Array:
    """Exact u = phi - c v after a monotone stroke v_a -> v_b (S-2); shapes broadcast.

    ``width`` > 0 (v units, a training surrogate only): |dv| -> sqrt(dv² + w²) - w and
    sgn(dv) -> dv / sqrt(dv² + w²), which removes the kink of (12) at every reversal of v."""
    dv = v_b - v_a
    if width > 0:
        r = jnp.sqrt(dv * dv + width * width)
        mag, sgn = r - width, dv / r
    else:
        mag, sgn = jnp.abs(dv), jnp.sign(dv)
    one_minus_e = -jnp.expm1(-p.alpha * mag)  # 1 - E, accurate for small |dv|
    return u * (1.0 - one_minus_e) + sgn * (p.B1 - p.c) / p.alpha * one_minus_e


def output(u: Array, v: Array, p: Backlash) -> Array:
    """phi = c v + d_1(v) = c v + u, eq. (13)."""
    return p.c * v + u


def ode_rhs(phi: Array, v: Array, v_dot: Array, p: Backlash) -> Array:
    """dphi/dt of eq. (12) (needs dv/dt; reference form only)."""
    return p.alpha * jnp.abs(v_dot) * (p.c * v - phi) + p.B1 * v_dot


def bound(p: Backlash) -> Array:
    """Limit of |d_1| on a long monotone stroke, (c - B_1)/alpha."""
    return (p.c - p.B1) / p.alpha
