"""A PID baseline on the tracking error, with a filtered derivative and anti-windup.

    z_1 = y - y_r,   D = (z_1 - w)/T_f,   ẇ = D                 (first-order filtered ż_1)
    v_u = -(k_p z_1 + q + k_d D),   v = clip(v_u, -v_max, v_max)  (actuator limit)
    q̇ = k_i z_1 + k_aw (v_u - v)                                 (integral with back-calculation)

q is the integral term itself (k_i ∫ z_1), so k_i may be tuned down to zero-ish without a division.
Back-calculation bleeds the integrator whenever the command saturates: at a sustained error the
integrator settles where k_i z_1 = k_aw (v - v_u), so |v_u| <= v_max + k_i |z_1| / k_aw and q stays
bounded (without it, q grows as k_i ∫ z_1 for as long as the error persists).

The controller sees only the measured output (output feedback, like the DSC design); it knows
nothing of the plant, the delays or the hysteresis.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._pytree import pytree_dataclass

Array = jax.Array


@pytree_dataclass
class PIDGains:
    """PID design parameters (all traced: tunable and vmappable).

    kp:    ()  proportional gain (v per unit of y) (> 0).
    ki:    ()  integral gain (v per unit of y and s) (> 0).
    kd:    ()  derivative gain (v s per unit of y) (> 0).
    tf:    ()  derivative filter time constant T_f (s) (> 0).
    kaw:   ()  back-calculation (anti-windup) gain (1/s) (> 0).
    v_max: ()  actuator limit |v| <= v_max (v units) (> 0).
    """

    kp: Array
    ki: Array
    kd: Array
    tf: Array
    kaw: Array
    v_max: Array


@pytree_dataclass
class PIDState:
    """q (): the integral term k_i ∫ z_1 (with anti-windup);  w (): the derivative filter's state."""

    q: Array
    w: Array


class PIDAux(NamedTuple):
    """z1: tracking error; d: filtered derivative of z_1; v_u: the unsaturated command."""

    z1: Array
    d: Array
    v_u: Array


def control(g: PIDGains, cs: PIDState, y: Array, yr: Array) -> tuple[Array, PIDAux]:
    """Saturated control v and the intermediate signals (measured y, reference y_r)."""
    z1 = y - yr
    d = (z1 - cs.w) / g.tf
    v_u = -(g.kp * z1 + cs.q + g.kd * d)
    v = jnp.clip(v_u, -g.v_max, g.v_max)
    return v, PIDAux(z1=z1, d=d, v_u=v_u)


def derivatives(g: PIDGains, aux: PIDAux, v: Array) -> PIDState:
    """q̇ = k_i z_1 + k_aw (v_u - v),  ẇ = D."""
    return PIDState(q=g.ki * aux.z1 + g.kaw * (aux.v_u - v), w=aux.d)


def init(y: Array, yr: Array) -> PIDState:
    """q(0) = 0 and w(0) = z_1(0): no derivative kick at t = 0."""
    z1 = y - yr
    return PIDState(q=jnp.zeros_like(z1), w=z1)
