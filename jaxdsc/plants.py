"""Plants with discrete and distributed time-varying delays, eq. (1) and beyond.

A :class:`Plant` is static configuration (callables and index tuples, hashable); the numbers
it uses live in :class:`PlantParams` (traced pytree, vmappable for Monte Carlo).  Dynamics:

    dx_i/dt = x_{i+1} + f_i(x) + h_i(xd) + sum_{k: row_k = i} I_k          (i < n)
    dx_n/dt = phi(v)  + f_n(x) + h_n(xd) + sum_{k: row_k = n} I_k

with discrete delayed samples ``xd_j = x_{s_j}(t - d_j(t))`` of any state component ``s_j``
(class (1) uses only ``y = x_1``; the example's -0.5 x_2(t - d_12) needs ``s_j = 2``) and
distributed-delay integrals ``I_k = int_{t - D_k(t)}^{t} m_k(x(s)) ds``.  ``f`` must respect
the strict-feedback structure (f_i depends on x_1..x_i) for the paper's theory to apply; the
simulator does not need it.

All callables take the ``coeffs`` dict of :class:`PlantParams` first and must be
JAX-traceable; delay callables take a scalar time and return (n_disc,) / (n_dist,) arrays
(seconds, >= 0, at most ``max_delay``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import _ops
from ._pytree import pytree_dataclass
from .hysteresis import Backlash

Array = jax.Array
Coeffs = Mapping[str, Array]


@pytree_dataclass
class PlantParams:
    """Traced plant numbers: the hysteresis of eq. (12) and the coefficients used by the callables."""

    hysteresis: Backlash
    coeffs: dict[str, Any]


def _none_delays(coeffs: Coeffs, t: Array) -> Array:
    return jnp.zeros((0,), dtype=jnp.asarray(t).dtype)


def _zero_h(coeffs: Coeffs, xd: Array) -> Array:
    return jnp.zeros((), dtype=xd.dtype)


def _none_m(coeffs: Coeffs, x: Array) -> Array:
    return jnp.zeros((0,) + jnp.shape(x)[1:], dtype=x.dtype)


@dataclasses.dataclass(frozen=True)
class Plant:
    """Static plant description (see module docstring).

    n:                  state dimension (>= 2).
    f:                  (coeffs, x (n,)) -> (n,)  delay-free drift f_i(x_1..x_i).
    h:                  (coeffs, xd (n_disc,)) -> (n,)  discrete-delay terms.
    delayed_states:     state index (0-based) read by each discrete-delay channel.
    discrete_delays:    (coeffs, t) -> (n_disc,)  d_j(t) in seconds.
    m:                  (coeffs, x (n,)) -> (n_dist,)  integrands of the distributed delays.
    dist_rows:          row (0-based) that each distributed integral enters.
    distributed_delays: (coeffs, t) -> (n_dist,)  D_k(t) in seconds.
    max_delay:          declared bound on every delay (seconds); sizes the history buffer.
    name:               label for reports.
    """

    n: int
    f: Callable[[Coeffs, Array], Array]
    h: Callable[[Coeffs, Array], Array] = _zero_h
    delayed_states: tuple[int, ...] = ()
    discrete_delays: Callable[[Coeffs, Array], Array] = _none_delays
    m: Callable[[Coeffs, Array], Array] = _none_m
    dist_rows: tuple[int, ...] = ()
    distributed_delays: Callable[[Coeffs, Array], Array] = _none_delays
    max_delay: float = 0.0
    name: str = "plant"

    def __post_init__(self) -> None:
        if int(self.n) < 2:
            raise ValueError(f"Plant.n must be >= 2 (got {self.n})")
        for j in self.delayed_states:
            if not 0 <= j < self.n:
                raise ValueError(f"Plant.delayed_states entries must be in [0, {self.n - 1}] (got {j})")
        for r in self.dist_rows:
            if not 0 <= r < self.n:
                raise ValueError(f"Plant.dist_rows entries must be in [0, {self.n - 1}] (got {r})")
        if not (np.isfinite(self.max_delay) and self.max_delay >= 0):
            raise ValueError(f"Plant.max_delay must be finite and >= 0 (got {self.max_delay})")

    @property
    def n_disc(self) -> int:
        return len(self.delayed_states)

    @property
    def n_dist(self) -> int:
        return len(self.dist_rows)


def broadcast_rows(x: Array, n: int, batch: tuple[int, ...] = ()) -> Array:
    """Broadcast a callable's output, (n,) or (n, *batch), to (n, *batch)."""
    x = jnp.asarray(x)
    x = jnp.reshape(x, (n,) + x.shape[1:] if x.ndim else (n,))
    return jnp.broadcast_to(x.reshape(x.shape + (1,) * (1 + len(batch) - x.ndim)), (n,) + batch)


def buffered_signals(plant: Plant, x: Array, F: Array) -> Array:
    """Values of the ring-buffered signals: the delayed state components ``x[delayed_states]``,
    then the cumulative integrals F of the distributed delays.  (S, *batch)"""
    return jnp.concatenate([_ops.rows(x, tuple(plant.delayed_states)), F])


def delays(plant: Plant, coeffs: Coeffs, t: Array, batch: tuple[int, ...] = ()) -> Array:
    """Every delay at time t (s): the discrete ones, then the distributed ones; (n_disc + n_dist, *batch)."""
    parts = []
    if plant.n_disc:
        parts.append(broadcast_rows(plant.discrete_delays(coeffs, t), plant.n_disc, batch))
    if plant.n_dist:
        parts.append(broadcast_rows(plant.distributed_delays(coeffs, t), plant.n_dist, batch))
    return jnp.concatenate(parts) if parts else jnp.zeros((0,) + batch, jnp.result_type(float))


def rhs(plant: Plant, params: PlantParams, x: Array, phi: Array, xd: Array, integrals: Array) -> Array:
    """dx/dt of the plant, eq. (1) generalised (see module docstring).  Returns (n, *batch)."""
    chain = jnp.concatenate([x[1:], jnp.asarray(phi)[None]])
    out = chain + plant.f(params.coeffs, x) + plant.h(params.coeffs, xd)
    if plant.n_dist:  # route each distributed integral to its row (static, no matrix product)
        zero = jnp.zeros_like(integrals[0])
        out = out + jnp.stack([
            functools.reduce(jnp.add, [integrals[k] for k, rk in enumerate(plant.dist_rows) if rk == r], zero)
            for r in range(plant.n)])
    return out


def strict_feedback(
    f: Sequence[Callable[[Coeffs, Array], Array]],
    h: Sequence[Callable[[Coeffs, Array], Array] | None],
    m: Sequence[Callable[[Coeffs, Array], Array] | None],
    d1: Sequence[Callable[[Coeffs, Array], Array] | None],
    d2: Sequence[Callable[[Coeffs, Array], Array] | None],
    max_delay: float,
    name: str = "strict-feedback",
) -> Plant:
    """Build a plant of class (1) from per-row callables.

    f[i](coeffs, xbar_i) -> scalar uses x_1..x_{i+1} (0-based i); h[i](coeffs, y_delayed) and
    m[i](coeffs, y) -> scalar act on y = x_1 only; d1[i], d2[i](coeffs, t) -> scalar delays.
    ``None`` entries drop that term.  Pass the *same* function objects on every call (e.g.
    module-level functions) so equal plants compare equal and jit caches are reused.
    """
    n = len(f)
    if not (len(h) == len(m) == len(d1) == len(d2) == n):
        raise ValueError("strict_feedback: f, h, m, d1 and d2 must all have length n")
    for i in range(n):
        if (h[i] is None) != (d1[i] is None):
            raise ValueError(f"strict_feedback: h[{i}] and d1[{i}] must both be given or both None")
        if (m[i] is None) != (d2[i] is None):
            raise ValueError(f"strict_feedback: m[{i}] and d2[{i}] must both be given or both None")
    disc_rows = tuple(i for i in range(n) if h[i] is not None)
    dist_rows = tuple(i for i in range(n) if m[i] is not None)
    f_t, h_t, m_t, d1_t, d2_t = tuple(f), tuple(h), tuple(m), tuple(d1), tuple(d2)

    def stack(rows: list) -> Array:  # rows of any broadcastable shapes, e.g. one of the coefficients alone
        return jnp.stack(jnp.broadcast_arrays(*rows))

    def f_all(c: Coeffs, x: Array) -> Array:
        return stack([f_t[i](c, x[: i + 1]) for i in range(n)])

    def h_all(c: Coeffs, xd: Array) -> Array:
        out = [jnp.zeros_like(xd[0]) if xd.shape[0] else jnp.zeros((), xd.dtype)] * n
        for j, i in enumerate(disc_rows):
            out[i] = h_t[i](c, xd[j])
        return stack(out)

    def d1_all(c: Coeffs, t: Array) -> Array:
        return stack([d1_t[i](c, t) for i in disc_rows]) if disc_rows else _none_delays(c, t)

    def m_all(c: Coeffs, x: Array) -> Array:
        return stack([m_t[i](c, x[0]) for i in dist_rows]) if dist_rows else _none_m(c, x)

    def d2_all(c: Coeffs, t: Array) -> Array:
        return stack([d2_t[i](c, t) for i in dist_rows]) if dist_rows else _none_delays(c, t)

    return Plant(
        n=n,
        f=f_all,
        h=h_all,
        delayed_states=tuple(0 for _ in disc_rows),
        discrete_delays=d1_all,
        m=m_all,
        dist_rows=dist_rows,
        distributed_delays=d2_all,
        max_delay=float(max_delay),
        name=name,
    )


# --------------------------------------------------------------------------------------------
# The example of S-7.1 (eq. (74)); coefficients are named so Monte Carlo studies can vary them.
# --------------------------------------------------------------------------------------------


def _yue_f(c: Coeffs, x: Array) -> Array:
    # f_1 = -a_f1 exp(-x_1^2) (A1),  f_2 = -a_f2 cos(x_1 x_2)
    return jnp.stack([-c["a_f1"] * jnp.exp(-x[0] ** 2), -c["a_f2"] * jnp.cos(x[0] * x[1])])


def _yue_h(c: Coeffs, xd: Array) -> Array:
    # h_1 = -a_h1 sin(x_1(t - d_11)) (A2),  h_2 = -a_h2 x_2(t - d_12) (A4, outside class (1))
    return jnp.stack([-c["a_h1"] * jnp.sin(xd[0]), -c["a_h2"] * xd[1]])


def _yue_d1(c: Coeffs, t: Array) -> Array:
    # d_11 = 1 + 0.4 sin t;  d_12 = max(0, 0.2 - 0.5 sin t) (A5)
    d11 = c["d11_off"] + c["d11_amp"] * jnp.sin(t)
    d12 = jnp.maximum(0.0, c["d12_off"] - c["d12_amp"] * jnp.sin(t))
    return jnp.stack([d11, d12])


def _yue_m(c: Coeffs, x: Array) -> Array:
    # m_1 = -a_m1 x_1,  m_2 = -a_m2 sin(x_1) (A3)
    return jnp.stack([-c["a_m1"] * x[0], -c["a_m2"] * jnp.sin(x[0])])


def _yue_d2(c: Coeffs, t: Array) -> Array:
    # d_21 = 1 - 0.4 sin t (A6);  d_22 = 0.5 + 0.2 sin t
    return jnp.stack([c["d21_off"] - c["d21_amp"] * jnp.sin(t), c["d22_off"] + c["d22_amp"] * jnp.sin(t)])


YUE2017_PLANT = Plant(
    n=2,
    f=_yue_f,
    h=_yue_h,
    delayed_states=(0, 1),
    discrete_delays=_yue_d1,
    m=_yue_m,
    dist_rows=(0, 1),
    distributed_delays=_yue_d2,
    max_delay=1.4,
    name="yue2017 eq. (74)",
)


def yue2017_params() -> PlantParams:
    """Nominal numbers of S-7.1-S-7.3: hysteresis (75) alpha = 6, c = 3.1635, B1 = 0.345."""
    f = jnp.asarray
    return PlantParams(
        hysteresis=Backlash(alpha=f(6.0), c=f(3.1635), B1=f(0.345)),
        coeffs={
            "a_f1": f(1.0), "a_f2": f(1.0), "a_h1": f(2.0), "a_h2": f(0.5), "a_m1": f(1.0), "a_m2": f(1.0),
            "d11_off": f(1.0), "d11_amp": f(0.4), "d12_off": f(0.2), "d12_amp": f(0.5),
            "d21_off": f(1.0), "d21_amp": f(0.4), "d22_off": f(0.5), "d22_amp": f(0.2),
        },
    )


# --------------------------------------------------------------------------------------------
# A third-order plant of class (1) (not from the paper) used by tests and the custom-plant notebook.
# --------------------------------------------------------------------------------------------


def _p3_f1(c: Coeffs, x: Array) -> Array:
    return -c["a1"] * jnp.tanh(x[0])


def _p3_f2(c: Coeffs, x: Array) -> Array:
    return -c["a2"] * x[1] * jnp.exp(-x[0] ** 2)


def _p3_f3(c: Coeffs, x: Array) -> Array:
    return -c["a3"] * jnp.sin(x[0] + x[2])


def _p3_h1(c: Coeffs, yd: Array) -> Array:
    return -c["b1"] * jnp.sin(yd)


def _p3_h3(c: Coeffs, yd: Array) -> Array:
    return c["b3"] * yd


def _p3_m2(c: Coeffs, y: Array) -> Array:
    return -c["e2"] * jnp.tanh(y)


def _p3_d11(c: Coeffs, t: Array) -> Array:
    return c["d1_off"] + c["d1_amp"] * jnp.sin(t)


def _p3_d13(c: Coeffs, t: Array) -> Array:
    return c["d3_off"] + c["d3_amp"] * jnp.cos(t)


def _p3_d22(c: Coeffs, t: Array) -> Array:
    return c["D2_off"] + c["D2_amp"] * jnp.sin(0.5 * t)


THIRD_ORDER_PLANT = strict_feedback(
    f=[_p3_f1, _p3_f2, _p3_f3],
    h=[_p3_h1, None, _p3_h3],
    m=[None, _p3_m2, None],
    d1=[_p3_d11, None, _p3_d13],
    d2=[None, _p3_d22, None],
    max_delay=0.8,
    name="third-order example",
)


def third_order_params() -> PlantParams:
    """Numbers for :data:`THIRD_ORDER_PLANT` (illustrative, not from the paper)."""
    f = jnp.asarray
    return PlantParams(
        hysteresis=Backlash(alpha=f(5.0), c=f(2.0), B1=f(0.4)),
        coeffs={
            "a1": f(0.5), "a2": f(0.5), "a3": f(0.5), "b1": f(0.3), "b3": f(0.2), "e2": f(0.2),
            "d1_off": f(0.5), "d1_amp": f(0.2), "d3_off": f(0.4), "d3_amp": f(0.3),
            "D2_off": f(0.5), "D2_amp": f(0.2),
        },
    )
