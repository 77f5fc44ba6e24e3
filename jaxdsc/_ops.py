"""Reductions over a short *leading* axis, unrolled into elementwise operations.

In the batch-last layout every per-trajectory quantity is a (B,) row; a ``jnp.sum(x, axis=0)``
over 2-7 rows is a separate reduce kernel on XLA:CPU, while the unrolled ``x[0] + x[1] + ...``
fuses with its neighbours into one loop (fewer, larger fusions run faster on XLA:CPU).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

Array = jax.Array

_UNROLL_MAX = 32


def unstack(x: Array) -> list[Array]:
    """The rows ``x[0], x[1], ...`` of axis 0 as one split: in reverse mode their cotangents are
    put together by one concatenate, where separate static slices transpose to a pad and an add
    each (a kernel apiece on XLA:CPU)."""
    return [p.reshape(x.shape[1:]) for p in jnp.split(x, x.shape[0])]


def sum0(x: Array) -> Array:
    """Sum over axis 0."""
    if x.shape[0] == 0:
        return jnp.zeros(x.shape[1:], x.dtype)
    if x.shape[0] > _UNROLL_MAX:
        return jnp.sum(x, axis=0)
    return functools.reduce(jnp.add, unstack(x))


def max0(x: Array) -> Array:
    """Maximum over axis 0."""
    if x.shape[0] > _UNROLL_MAX:
        return jnp.max(x, axis=0)
    return functools.reduce(jnp.maximum, unstack(x))


def softmax0(x: Array, shift: Array | None = None) -> Array:
    """Softmax over axis 0, shifted by ``shift`` (default: the max over axis 0, like
    ``jax.nn.softmax``; any shift with ``x - shift`` bounded above keeps it finite and exact).
    The normaliser is computed once, as a reciprocal."""
    m = jax.lax.stop_gradient(max0(x) if shift is None else shift)
    e = jnp.exp(x - m[None])
    return e * (1.0 / sum0(e))[None]


def rows(x: Array, idx: tuple[int, ...]) -> Array:
    """``x[list(idx)]`` for a static index tuple, from one split (:func:`unstack`; its transpose
    is a concatenate, not a scatter): (len(idx), *x.shape[1:])."""
    if not idx:
        return jnp.zeros((0,) + x.shape[1:], x.dtype)
    r = unstack(x)
    return jnp.stack([r[i] for i in idx])


def flatten_lead(x: Array, nb: int) -> Array:
    """Reshape so that all non-batch (leading) axes form one axis: (*lead, *batch) -> (L, *batch)."""
    batch = x.shape[x.ndim - nb :] if nb else ()
    return jnp.reshape(x, (-1,) + batch)


def rk4(f: Callable[[Any, float, Any], tuple[Any, Any]], y0: Any, h: float) -> tuple[Any, Any]:
    """One classical RK4 step (fixed step ``h``) of dy/dt = f, for a pytree ``y0``.

    ``f(y, c, first) -> (dy/dt, out)`` is evaluated at the four stages; ``c`` is the stage's
    fraction of the step (0, 1/2, 1/2, 1: stage time t_k + c h) and ``first`` the ``out`` of the
    first stage (None there), for quantities frozen over the step.  Returns (y at t_k + h, the
    first stage's ``out``).  The one RK4 core of the closed and the open loop.
    """
    def axpy(a: float, k: Any) -> Any:
        return jax.tree.map(lambda y, d: y + a * d, y0, k)

    k1, out = f(y0, 0.0, None)
    k2, _ = f(axpy(0.5 * h, k1), 0.5, out)
    k3, _ = f(axpy(0.5 * h, k2), 0.5, out)
    k4, _ = f(axpy(h, k3), 1.0, out)
    new = jax.tree.map(lambda y, a, b, c, d: y + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d), y0, k1, k2, k3, k4)
    return new, out
