"""Reductions over a short *leading* axis, unrolled into elementwise operations.

In the batch-last layout every per-trajectory quantity is a (B,) row; a ``jnp.sum(x, axis=0)``
over 2-7 rows is a separate reduce kernel on XLA:CPU, while the unrolled ``x[0] + x[1] + ...``
fuses with its neighbours into one loop (fewer, larger fusions run faster on XLA:CPU).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

Array = jax.Array

_UNROLL_MAX = 32


def sum0(x: Array) -> Array:
    """Sum over axis 0."""
    if x.shape[0] == 0:
        return jnp.zeros(x.shape[1:], x.dtype)
    if x.shape[0] > _UNROLL_MAX:
        return jnp.sum(x, axis=0)
    return functools.reduce(jnp.add, [x[i] for i in range(x.shape[0])])


def max0(x: Array) -> Array:
    """Maximum over axis 0."""
    if x.shape[0] > _UNROLL_MAX:
        return jnp.max(x, axis=0)
    return functools.reduce(jnp.maximum, [x[i] for i in range(x.shape[0])])


def softmax0(x: Array, shift: Array | None = None) -> Array:
    """Softmax over axis 0, shifted by ``shift`` (default: the max over axis 0, like
    ``jax.nn.softmax``; any shift with ``x - shift`` bounded above keeps it finite and exact).
    The normaliser is computed once, as a reciprocal."""
    m = jax.lax.stop_gradient(max0(x) if shift is None else shift)
    e = jnp.exp(x - m[None])
    return e * (1.0 / sum0(e))[None]


def rows(x: Array, idx: tuple[int, ...]) -> Array:
    """``x[list(idx)]`` for a static index tuple, as static slices (its transpose is a pad and
    an add, not a scatter): (len(idx), *x.shape[1:])."""
    if not idx:
        return jnp.zeros((0,) + x.shape[1:], x.dtype)
    return jnp.stack([x[i] for i in idx])


def flatten_lead(x: Array, nb: int) -> Array:
    """Reshape so that all non-batch (leading) axes form one axis: (*lead, *batch) -> (L, *batch)."""
    batch = x.shape[x.ndim - nb :] if nb else ()
    return jnp.reshape(x, (-1,) + batch)
