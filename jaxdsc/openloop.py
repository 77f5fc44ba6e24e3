"""Open-loop simulation of a delayed plant driven by a given input signal (no controller, no hysteresis).

    dx_i/dt = x_{i+1} + f_i(x) + h_i(xd) + sum_k I_k          (i < n)        eq. (1) / (74)
    dx_n/dt = phi(t)  + f_n(x) + h_n(xd) + sum_k I_k

with ``phi(t)`` supplied by the caller in place of the hysteresis output phi(v(t)), discrete delayed samples
``xd_j = x_{s_j}(t - d_j(t))`` and distributed-delay integrals ``I_k = int_{t-D_k(t)}^{t} m_k(x(s)) ds``
(see :mod:`jaxdsc.plants`).  The numerics are those of the closed-loop simulator (:mod:`jaxdsc.sim`, S-9):

* fixed-step classical RK4 at step ``dt``;
* the delayed signals (the delayed state components, then the cumulative integrals) live in a ring buffer
  (:mod:`jaxdsc.delay`) written at the start of each step and read by linear interpolation at every stage
  time; a delayed time inside the current step (e.g. d_12 clipped to 0) is interpolated between node t_k and
  the stage value;
* each distributed delay is F_k(t) - F_k(t - D_k) of a cumulative-integral state F_k = int_0^t m_k(x), dF_k/dt
  = m_k(x), integrated with the plant; before t = 0, F_k(s) = s m_k(history) (constant pre-history).

It exists so that the delay machinery can be compared with an established DDE solver on the plant alone
(``benchmarks/bench_baselines.py``) and used for plant-only studies.  Everything is pure and traceable:
:func:`simulate_open_loop` is jitted (plant, input function, step, horizon and stride static) and can be
``jax.vmap``-ed over ``params``, ``history``, ``x0`` and ``input_params``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import _ops, delay, plants
from ._pytree import pytree_dataclass
from .plants import Plant, PlantParams
from .scenario import delay_violation

Array = jax.Array


@pytree_dataclass
class OpenLoopResult:
    """Node trajectory of :func:`simulate_open_loop` every ``stride`` steps (R = steps // stride + 1 records).

    t: (R,) s, record times 0, stride dt, ..., t_final.
    x: (R, n) plant state at those times.
    F: (R, n_dist) cumulative integrals F_k(t) = int_0^t m_k(x(s)) ds.
    """

    t: Array
    x: Array
    F: Array


def _steps(dt: float, t_final: float, stride: int) -> int:
    if not (np.isfinite(dt) and dt > 0 and np.isfinite(t_final) and t_final > 0):
        raise ValueError(f"dt and t_final must be finite and > 0 (got dt={dt!r}, t_final={t_final!r})")
    if int(stride) < 1:
        raise ValueError(f"stride must be an integer >= 1 (got {stride!r})")
    steps = int(round(t_final / dt))
    if steps < 1 or abs(steps * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise ValueError(f"t_final ({t_final}) must be a positive integer multiple of dt ({dt})")
    if steps % int(stride):
        raise ValueError(f"the step count t_final/dt = {steps} must be a multiple of stride ({stride})")
    return steps


@functools.partial(jax.jit, static_argnames=("plant", "input_fn", "dt", "t_final", "stride"))
def simulate_open_loop(
    plant: Plant,
    params: PlantParams,
    history: Array,
    input_fn: Callable[..., Array],
    dt: float,
    t_final: float,
    x0: Array | None = None,
    stride: int = 1,
    input_params: Any = None,
) -> OpenLoopResult:
    """Integrate the plant driven by ``phi(t) = input_fn(t)`` from t = 0 to ``t_final``.

    plant:        static :class:`~jaxdsc.plants.Plant` (its ``max_delay`` sizes the history buffer).
    params:       :class:`~jaxdsc.plants.PlantParams` (only ``coeffs`` is used; the hysteresis is not part of
                  the open loop).
    history:      (n,) constant pre-history, x(t) = history for t < 0.
    input_fn:     ``input_fn(t) -> ()`` (or ``input_fn(t, input_params)`` when ``input_params`` is given):
                  the signal that enters the last row in place of phi(v(t)); t is a scalar (s).  Static:
                  pass the same function object to reuse the compiled program.
    dt:           RK4 step h (s), static.
    t_final:      horizon (s), an integer multiple of dt, static.
    x0:           (n,) state at t = 0 (default: ``history``, i.e. a continuous start).
    stride:       record every ``stride`` steps (static); t_final/dt must be a multiple of it.
    input_params: optional traced pytree passed to ``input_fn`` (vmappable, e.g. input amplitudes).

    Every delay must lie in [0, plant.max_delay] on [0, t_final]; this is not checked here (traced
    parameters), see :func:`check_delays`.  Returns :class:`OpenLoopResult` (records at t = 0, stride dt, ...).
    Works in float32 or float64 (``jax_enable_x64``): all inputs are cast to the default float dtype.
    """
    steps = _steps(dt, t_final, stride)
    dtype = jnp.result_type(float)
    cast = functools.partial(jax.tree.map, lambda a: jnp.asarray(a, dtype))
    params, history = cast(params), cast(history)
    x0 = history if x0 is None else cast(x0)
    coeffs = params.coeffs
    n, n_disc, n_dist = plant.n, plant.n_disc, plant.n_dist
    h = float(dt)

    def phi_at(t: Array) -> Array:
        return jnp.asarray(input_fn(t) if input_params is None else input_fn(t, input_params), dtype)

    # ring buffer = pre-history: delayed states constant, F(s) = s m(history) for s < 0 (S-9)
    F0 = jnp.zeros((n_dist,), dtype)
    slopes = jnp.concatenate([jnp.zeros((n_disc,), dtype), plants.broadcast_rows(plant.m(coeffs, history), n_dist)])
    buf0 = delay.init_buffer(plants.buffered_signals(plant, history, F0), delay.buffer_length(plant.max_delay, h), h, slopes)

    def deriv(t: Array, frac: float, k: Array, buf: Array, node: Array, x: Array, F: Array) -> tuple[Array, Array]:
        """(dx/dt, dF/dt) at one RK stage (stage time t = t_k + frac h)."""
        lag = plants.delays(plant, coeffs, t) / h  # d(t)/h: discrete then distributed
        sig = delay.read(buf, k, lag, frac, node, plants.buffered_signals(plant, x, F))  # linear interpolation (S-9)
        xd = sig[:n_disc]  # x_{s_j}(t - d_j(t))
        integrals = F - sig[n_disc:]  # int_{t-D}^{t} m = F(t) - F(t - D)
        dx = plants.broadcast_rows(plants.rhs(plant, params, x, phi_at(t), xd, integrals), n)  # eq. (1) / (74)
        dF = plants.broadcast_rows(plant.m(coeffs, x), n_dist)
        return dx, dF

    def step(carry: tuple[Array, Array, Array, Array], _: None) -> tuple[tuple[Array, Array, Array, Array], None]:
        k, x, F, buf = carry
        t = k.astype(dtype) * h
        node = plants.buffered_signals(plant, x, F)
        buf = delay.write(buf, k, node)  # write first, then read (in place, no copy)
        (x, F), _ = _ops.rk4(lambda y, c, _: (deriv(t + c * h, c, k, buf, node, *y), None), (x, F), h)
        return (k + 1, x, F, buf), None

    def interval(carry: tuple[Array, Array, Array, Array], _: None) -> tuple[tuple, tuple[Array, Array]]:
        carry, _ = jax.lax.scan(step, carry, None, length=stride)
        return carry, (carry[1], carry[2])

    carry0 = (jnp.zeros((), jnp.int32), x0, F0, buf0)
    _, (xs, Fs) = jax.lax.scan(interval, carry0, None, length=steps // stride)
    t = jnp.arange(steps // stride + 1, dtype=dtype) * (stride * h)
    return OpenLoopResult(
        t=t, x=jnp.concatenate([x0[None], xs]), F=jnp.concatenate([F0[None], Fs])
    )


def check_delays(plant: Plant, params: PlantParams, dt: float, t_final: float, n_batch: int = 0) -> None:
    """Raise ``ValueError`` unless every delay lies in [0, plant.max_delay] at every RK stage time of the
    step grid on [0, t_final].  ``params`` may carry ``n_batch`` leading batch axes (all members checked)."""
    steps = _steps(dt, t_final, 1)
    if plant.n_disc + plant.n_dist == 0:
        return
    t = jnp.arange(2 * steps + 1) * (0.5 * float(dt))  # nodes and half steps

    def one(c: Any) -> Array:
        return jax.vmap(lambda tt: plants.delays(plant, c, tt))(t)

    for _ in range(int(n_batch)):
        one = jax.vmap(one)
    d = np.asarray(one(params.coeffs))  # (*batch, times, channels)
    d = d.reshape(-1, *d.shape[-2:])
    bad = delay_violation(plant, d.min(axis=1), d.max(axis=1), f"the RK4 stage times of [0, {t_final}] s")
    if bad is not None:
        raise ValueError(bad[1])
