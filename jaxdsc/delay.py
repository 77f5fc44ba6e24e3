"""Delay lines: a fixed-length ring buffer of past node samples carried by ``lax.scan``.

Discrete time-varying delays ``x(t - d(t))`` are read by linear interpolation between nodes.
A delayed time that falls inside the current step (``d < c h`` at stage fraction ``c``, e.g.
d_12 clipped to 0 in the example) is interpolated between the node ``t_k`` and the current
RK stage value (S-9).  Distributed delays ``int_{t-d}^{t} m(y(s)) ds`` are read as
``F(t) - F(t - d)`` from a cumulative-integral state ``F(t) = int_0^t m(y(s)) ds`` that is
integrated with the plant, so every read is O(1) (S-9, S-13.6).

Layout: ``buf`` has shape (n_signals, L, *batch); node ``i`` (time ``i h``) lives in column
``i mod L``.  Trailing batch axes (the simulator's batch-last layout) are supported throughout.
Per PERF_NOTES, a step *writes* the current node first and reads afterwards so that XLA can
update the buffer in place.  Columns for negative node indices hold the prescribed history.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

Array = jax.Array


def buffer_length(max_delay: float, dt: float) -> int:
    """Ring-buffer length L (nodes) that covers delays up to ``max_delay`` seconds at step ``dt``.

    A read at lag ``q`` steps needs nodes ``k - ceil(q)`` and ``k - ceil(q) + 1``; at stage
    fraction 0 and ``q = max_delay/dt`` that is ``ceil(q) + 1`` distinct nodes, plus one
    column of margin for rounding.
    """
    return int(math.ceil(max_delay / dt - 1e-9)) + 3


def init_buffer(history: Array, length: int, dt: float, slopes: Array | None = None) -> Array:
    """Buffer pre-filled with the history for node times ``i h``, i = -(L-1) .. 0.

    history: (S,) signal values at t = 0^- (constant pre-history).
    slopes:  optional (S,) d/dt of each signal before t = 0 (for cumulative integrals
             F(s) = s m(x_hist) for s < 0).  Returns (S, L).
    """
    i = jnp.arange(length)
    node = jnp.where(i == 0, 0, i - length)  # column i holds node i - L (negative), column 0 node 0
    t_node = node.astype(history.dtype) * dt
    tail = history.shape[1:]  # trailing batch axes, if any
    t_node = t_node.reshape((1, length) + (1,) * len(tail))
    buf = jnp.broadcast_to(history[:, None], (history.shape[0], length) + tail)
    if slopes is not None:
        buf = buf + slopes[:, None] * t_node
    return buf


def write(buf: Array, k: Array, sample: Array) -> Array:
    """Store node ``k``'s sample (S,) in column ``k mod L`` (do this before any read)."""
    return jax.lax.dynamic_update_slice_in_dim(buf, sample[:, None], k % buf.shape[1], axis=1)


def read(
    buf: Array, k: Array, lag: Array, frac: float | Array, node: Array, stage: Array
) -> Array:
    """Delayed values at time ``t_k + frac h - lag h``.

    buf:   (S, L) ring buffer, node k already written.
    k:     current node index (int).
    lag:   (S,) delays in steps, d/h >= 0.
    frac:  RK stage fraction c in [0, 1] (stage time t_k + c h).
    node:  (S,) signal values at node k.
    stage: (S,) signal values at the current stage.
    Returns (S,).
    """
    length = buf.shape[1]
    q = frac - lag  # position relative to node k, in steps
    inside = q >= 0.0
    # inside the current step: interpolate node k -> stage value (frac > 0 whenever q >= 0 > -lag)
    w_in = jnp.where(frac > 0, jnp.clip(q, 0.0, None) / jnp.maximum(frac, 1e-12), 0.0)
    val_in = node * (1.0 - w_in) + stage * w_in  # exact at both ends (d = 0 returns the stage value)
    # in the past: between nodes k + j and k + j + 1
    qn = jnp.clip(q, -(length - 2), 0.0)
    j = jnp.floor(qn)
    w = qn - j
    j = j.astype(jnp.int32)
    i0 = (k + j) % length
    i1 = (k + j + 1) % length
    b0 = jnp.take_along_axis(buf, i0[:, None], axis=1)[:, 0]
    b1 = jnp.take_along_axis(buf, i1[:, None], axis=1)[:, 0]
    val_out = b0 * (1.0 - w) + b1 * w
    return jnp.where(inside, val_in, val_out)
