"""Delay lines: a fixed-length ring buffer of past node samples carried by ``lax.scan``.

Discrete time-varying delays ``x(t - d(t))`` are read by linear interpolation between nodes.
A delayed time that falls inside the current step (``d < c h`` at stage fraction ``c``, e.g.
d_12 clipped to 0 in the example) is interpolated between the node ``t_k`` and the current
RK stage value (S-9).  Distributed delays ``int_{t-d}^{t} m(y(s)) ds`` are read as
``F(t) - F(t - d)`` from a cumulative-integral state ``F(t) = int_0^t m(y(s)) ds`` that is
integrated with the plant, so every read is O(1) (S-9, S-13.6).

Layout: ``buf`` has shape (n_signals, L, *batch); node ``i`` (time ``i h``) lives in column
``i mod L``.  Trailing batch axes (the simulator's batch-last layout) are supported throughout.
A step *writes* the current node first and reads afterwards so that XLA can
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


def locate(k: Array, lag: Array, frac: float | Array, length: int) -> tuple[Array, Array, Array, Array]:
    """Where a read at time ``t_k + frac h - lag h`` falls (see :func:`read`).

    Returns ``(inside, w_in, j, w)``, each shaped like ``lag``: ``inside`` is True when the
    delayed time lies in the current step (then the value is ``node (1 - w_in) + stage w_in``);
    otherwise it lies between nodes ``k + j`` and ``k + j + 1`` (``j <= 0``, int32) with weight
    ``w`` in [0, 1) on the later node.  Differentiable in ``lag`` through ``w_in`` and ``w``.
    """
    q = frac - lag  # position relative to node k, in steps
    inside = q >= 0.0
    # inside the current step: interpolate node k -> stage value (frac > 0 whenever q >= 0 > -lag)
    w_in = jnp.where(frac > 0, jnp.clip(q, 0.0, None) / jnp.maximum(frac, 1e-12), 0.0)
    qn = jnp.clip(q, -(length - 2), 0.0)
    j = jnp.floor(qn)
    w = qn - jax.lax.stop_gradient(j)
    return inside, w_in, j.astype(jnp.int32), w


def _slots(k: Array, j: Array, length: int) -> Array:
    """Columns of nodes k + j and k + j + 1 for offsets j (P, S, *batch) of :func:`locate`:
    (2P, S, *batch) int32.  ``j`` lies in [-(L - 2), 0] (:func:`locate` clips it), so one
    conditional add wraps the column into [0, L) (no integer remainder per element)."""
    c0 = jnp.asarray(k % length, jnp.int32) + j
    c0 = jnp.where(c0 < 0, c0 + length, c0)
    return jnp.concatenate([c0, jnp.where(c0 == length - 1, 0, c0 + 1)])


def _index(cols: Array, shape: tuple[int, ...]) -> tuple[Array, ...]:
    """Full index tuple into a buffer of ``shape`` (S, L, *batch) for the columns ``cols`` (2P, S, *batch)."""
    nb = len(shape) - 2
    row = jnp.arange(shape[0]).reshape((1, shape[0]) + (1,) * nb)
    lanes = [jnp.arange(n).reshape((1, 1) + tuple(n if i == a else 1 for i in range(nb))) for a, n in enumerate(shape[2:])]
    return (row, cols, *lanes)


def _gather(buf: Array, cols: Array) -> tuple[Array, Array]:
    """Buffer values in the columns ``cols`` (2P, S, *batch) -> (b0, b1), each (P, S, *batch)."""
    vals = buf.at[_index(cols, buf.shape)].get(mode="promise_in_bounds")
    p = vals.shape[0] // 2
    return vals[:p], vals[p:]


def write_gather_ad(buf: Array, k: Array, sample: Array, j: Array, w: Array) -> tuple[Array, Array]:
    """:func:`write_gather` differentiated by plain JAX autodiff (both modes; the reference for its
    custom VJP, and the op of forward-mode derivatives)."""
    buf = write(buf, k, sample)
    b0, b1 = _gather(buf, _slots(k, j, buf.shape[1]))
    return buf, b0 * (1.0 - w) + b1 * w


@jax.custom_vjp
def write_gather(buf: Array, k: Array, sample: Array, j: Array, w: Array) -> tuple[Array, Array]:
    """Write node ``k``'s sample, then read P past values by linear interpolation.

    buf (S, L, *batch); sample (S, *batch); j, w (P, S, *batch) from :func:`locate`, or with
    batch axes of 1 when every loop reads at the same positions.
    Returns ``(buf', vals)`` with vals (P, S, *batch) = buf'[k + j] (1 - w) + buf'[k + j + 1] w.
    Values equal :func:`write` followed by interpolated reads; cotangents flow to ``buf``,
    ``sample`` and ``w``.

    Custom VJP for reverse mode through ``lax.scan``: the default transpose of
    the in-place write plus gathers makes XLA copy the buffer-sized cotangent every backward
    step (a read of the written column and an update of the same buffer in one step cannot be
    ordered).  Here each backward step only *writes* the cotangent buffer, then *reads* one
    column at the very end:

    1. zero column ``k + 1`` — the column the backward step of node k + 1 extracted as its
       sample's cotangent and left in place (deferred zeroing);
    2. scatter-add this step's read cotangents in place;
    3. extract column ``k`` as the sample's cotangent, leaving it in place.

    Column ``k + 1`` holds node k + 1 - L, which no read of step k can reach (it is the margin
    column of :func:`buffer_length`), so every cotangent that reaches a *sample* is exact.  The
    cotangent returned for the buffer is exact except in column ``k``, which the preceding step
    zeroes before use; the one column left over at node 0 is column 0 of the initial buffer,
    which step 0 overwrites: :func:`detach_first` makes its cotangent exactly zero.  Residuals
    are O(P S) per step.  This op has no JVP rule (use :func:`write_gather_ad` in forward mode).
    """
    return write_gather_ad(buf, k, sample, j, w)


def _write_gather_fwd(buf, k, sample, j, w):  # type: ignore[no-untyped-def]
    buf = write(buf, k, sample)
    idx = _slots(k, j, buf.shape[1])
    b0, b1 = _gather(buf, idx)
    return (buf, b0 * (1.0 - w) + b1 * w), (k, idx, w, b1 - b0)


def _write_gather_bwd(res, cts):  # type: ignore[no-untyped-def]
    k, idx, w, db = res
    ct_buf, ct_vals = cts
    length = ct_buf.shape[1]
    slot = k % length
    ct_buf = jax.lax.dynamic_update_slice_in_dim(  # 1. deferred zeroing of column k + 1
        ct_buf, jnp.zeros_like(ct_buf[:, :1]), (k + 1) % length, axis=1
    )
    contrib = jnp.concatenate([ct_vals * (1.0 - w), ct_vals * w], axis=0)  # (2P, S, *batch), like idx
    ct_buf = ct_buf.at[_index(idx, ct_buf.shape)].add(contrib, mode="promise_in_bounds")  # 2. in-place scatter-add
    ct_sample = jax.lax.dynamic_index_in_dim(ct_buf, slot, axis=1, keepdims=False)  # 3. read last
    ct_w = ct_vals * db
    # read positions shared by the batch (w with a batch axis of 1): their cotangent sums over it
    spread = tuple(i for i, (a, b) in enumerate(zip(w.shape, ct_w.shape, strict=True)) if a == 1 != b)
    return ct_buf, None, ct_sample, None, jnp.sum(ct_w, axis=spread, keepdims=True) if spread else ct_w


write_gather.defvjp(_write_gather_fwd, _write_gather_bwd)


def buffer_at(buf0: Array, tape: Array, k0: Array) -> Array:
    """The ring buffer at the start of step ``k0`` (before its write), rebuilt from the initial
    buffer ``buf0`` (S, L, *batch) and the tape (T, S, *batch) of the node samples that steps
    0 .. T-1 wrote: column c holds the latest node n < k0 with n = c (mod L), or its initial
    value when no step has written it yet."""
    length = buf0.shape[1]
    n = k0 - 1 - jnp.remainder(k0 - 1 - jnp.arange(length), length)  # (L,)
    vals = jnp.moveaxis(jnp.take(tape, jnp.maximum(n, 0), axis=0), 0, 1)  # (S, L, *batch)
    have = (n >= 0).reshape((1, length) + (1,) * (buf0.ndim - 2))
    return jnp.where(have, vals, buf0)


def detach_first(buf: Array) -> Array:
    """Stop the gradient through column 0 of an initial buffer (node 0, overwritten by step 0's
    write; see :func:`write_gather`).  Values unchanged."""
    return buf.at[:, 0].set(jax.lax.stop_gradient(buf[:, 0]))


def combine(inside: Array, w_in: Array, past: Array, node: Array, stage: Array) -> Array:
    """Delayed value from :func:`locate`'s flags and the past value from :func:`write_gather`."""
    return jnp.where(inside, node * (1.0 - w_in) + stage * w_in, past)  # exact at both ends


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
    Returns (S,).  (The simulator reads all stages at once through :func:`write_gather`.)
    """
    inside, w_in, j, w = locate(k, lag, frac, buf.shape[1])
    b0, b1 = _gather(buf, _slots(k, j[None], buf.shape[1]))
    return combine(inside, w_in, b0[0] * (1.0 - w) + b1[0] * w, node, stage)
