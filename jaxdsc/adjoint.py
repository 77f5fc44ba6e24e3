"""How the closed loop is differentiated: one object per scheme, each owning its scan driver.

``sim.simulate``, ``sim.simulate_batch``, the costs of :mod:`jaxdsc.tune` and its gradient methods take
one argument, ``adjoint=``:

* :class:`Direct` — plain ``lax.scan`` and plain autodiff.  Reverse mode keeps every step's
  residuals, ring buffer included (memory ∝ steps × buffer); ``jax.jvp`` works through it.  The
  default of a simulation.
* :class:`Tape` — reverse mode with a tape of the node samples and the small carry every
  ``chunk`` steps, and the ring buffer's custom VJP (one recomputation; memory ≈ steps × S +
  chunk × per-step residuals, independent of the buffer length).  The default of a long or large gradient.
* :class:`Nested` — reverse mode through a ``levels``-deep nest of checkpointed scans (memory ≈
  levels · steps^(1/levels) buffer-sized carries, ``levels`` recomputations).  ``Nested(levels=1)``
  is one pass that stores every step's small residuals (memory ∝ steps, nothing recomputed but
  the RK stages inside each backward step): the fastest when it fits, and the tuner's default
  for small batches (:func:`jaxdsc.tune.gradient_adjoint`).
* :class:`Forward` — forward mode: the scan has no custom VJP (it has no JVP rule), and the
  tuner's gradient is one batch-last pass carrying one tangent per tuned scalar
  (:func:`jaxdsc.sim.simulate_batch_jvp`: memory flat in the horizon, time ∝ tuned scalars).

The objects are frozen dataclasses: hashable static configuration (``jax.jit`` static arguments,
``functools.lru_cache`` keys).  A driver sees the loop only through :class:`Loop`, so this module
knows nothing of controllers or plants (diffrax's ``_adjoint.py`` is the model).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import delay

TAPE_CHUNK = 500  # steps per recomputed segment of the tape (Tape.chunk); see docs/numerics.md


class Loop(NamedTuple):
    """What a driver needs of a closed-loop scan (built by :mod:`jaxdsc.sim`).

    start(p) -> (prepared, s0): the per-run constants and the initial carry from the
    differentiable inputs ``p`` (a pytree of floats); step(prepared, s, buffer_vjp, remat) -> s: one
    step (``buffer_vjp``: with the ring buffer's custom VJP; ``remat``: checkpoint its RK stages);
    node(prepared, s) -> (S, *batch): the node sample that step writes into the buffer;
    steps: the number of steps.  A carry has the fields ``z`` (the packed floats) and ``buf``
    (the ring buffer, (S, L, *batch)) and a ``replace`` method.
    """

    start: Callable[[Any], tuple[Any, Any]]
    step: Callable[..., Any]
    node: Callable[[Any, Any], Any]
    steps: int


def _scan(body: Callable[[Any], Any], s: Any, n: int) -> Any:
    return jax.lax.scan(lambda c, _: (body(c), None), s, None, length=n)[0]


class Adjoint:
    """Base of the schemes.  ``vjp``: whether the step uses the ring buffer's custom VJP."""

    vjp: bool = False

    def run(self, loop: Loop, p: Any) -> Any:
        """The carry after ``loop.steps`` steps (its ``buf`` dropped), differentiable in ``p``."""
        prep, s0 = loop.start(p)
        return _scan(functools.partial(loop.step, prep, buffer_vjp=self.vjp, remat=None), s0, loop.steps).replace(buf=None)

    def interval(self, f: Callable) -> Callable:
        """How a record interval (``stride`` steps and one record) is wrapped when fields are recorded."""
        return jax.checkpoint(f) if self.vjp else f


@dataclasses.dataclass(frozen=True)
class Direct(Adjoint):
    """Plain ``lax.scan``, plain autodiff (reverse mode stores every step; forward mode works)."""


@dataclasses.dataclass(frozen=True)
class Forward(Adjoint):
    """Forward mode.  The scan is :class:`Direct`'s (``jax.jvp`` works through it); the tuner's
    gradient (:func:`jaxdsc.tune.batch_value_and_grad`) carries one tangent per tuned scalar in
    the primal ring buffer instead (:func:`jaxdsc.sim.simulate_batch_jvp`)."""


def _positive_int(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"{name} must be an integer >= 1 (got {v!r})")


@dataclasses.dataclass(frozen=True)
class Nested(Adjoint):
    """Reverse mode through a ``levels``-deep nest of checkpointed scans (memory ≈ levels ·
    steps^(1/levels) carries, ring buffer included; ``levels`` recomputations)."""

    levels: int = 3
    vjp = True

    def __post_init__(self) -> None:
        _positive_int("Nested.levels", self.levels)

    def run(self, loop: Loop, p: Any) -> Any:
        prep, s0 = loop.start(p)
        body = functools.partial(loop.step, prep, buffer_vjp=True, remat=None)
        return _nested_scan(body, s0, loop.steps, self.levels).replace(buf=None)


def _nested_scan(f: Callable[[Any], Any], s: Any, steps: int, levels: int) -> Any:
    """Apply ``f`` ``steps`` times as a ``levels``-deep nest of checkpointed scans."""
    if steps <= 0:
        return s
    if levels <= 1 or steps <= 64:
        return _scan(f, s, steps)
    m = int(math.ceil(steps ** (1.0 / levels)))
    inner = steps // m
    rem = steps - m * inner
    inner_fn = jax.checkpoint(lambda c: _nested_scan(f, c, inner, levels - 1))
    s = _scan(inner_fn, s, m)
    return _nested_scan(f, s, rem, levels - 1)


def _segment_length(steps: int, chunk: int) -> int:
    """``chunk`` (clipped to [1, steps]), lowered to a divisor of ``steps`` if one lies in
    [chunk/2, chunk]: without a shorter tail segment the step is compiled into fewer loops."""
    chunk = max(1, min(int(chunk), steps))
    for d in range(chunk, (chunk + 1) // 2 - 1, -1):
        if d > 0 and steps % d == 0:
            return d
    return chunk


@dataclasses.dataclass(frozen=True)
class Tape(Adjoint):
    """Reverse mode with a tape of node samples: no buffer-sized checkpoints.

    The carry is ~40 numbers per trajectory plus the ring buffer (S × L, 22,412 numbers in the
    paper's example at the default step), so checkpointing carries means checkpointing buffers.
    Every buffer the step ever holds is, however, a window of the node samples written so far.
    The forward pass therefore keeps a *tape* of those samples (steps × S per trajectory, written
    in place by the scan) and the small carry every ``chunk`` steps.  The backward pass walks the
    segments in reverse: it rebuilds a segment's starting buffer from the tape
    (:func:`jaxdsc.delay.buffer_at`), recomputes the segment keeping each step's small inputs
    (the ring buffer's custom VJP; the RK stages checkpointed per step and recomputed in the
    backward step) and pulls the cotangents of the carry, of the buffer and of ``p`` back
    through it.  Cost: one forward pass, one recomputation, one backward pass; memory: tape +
    chunk × per-step residuals.
    """

    chunk: int = TAPE_CHUNK
    vjp = True

    def __post_init__(self) -> None:
        _positive_int("Tape.chunk", self.chunk)

    def run(self, loop: Loop, p: Any) -> Any:
        steps = loop.steps
        chunk = _segment_length(steps, self.chunk)
        n_full, rem = divmod(steps, chunk)
        for leaf in jax.tree.leaves(p):
            if not jnp.issubdtype(jnp.result_type(leaf), jnp.inexact):
                raise ValueError(f"Tape needs a floating-point scenario (got a {jnp.result_type(leaf)} leaf)")

        def parts(p_: Any, grad: bool) -> tuple[Any, Any, Callable]:
            prep, s0 = loop.start(p_)
            return prep, s0, functools.partial(loop.step, prep, buffer_vjp=grad, remat=None)

        @jax.custom_vjp
        def run(p_: Any) -> Any:
            _, s0, body = parts(p_, False)
            return _scan(body, s0, steps).replace(buf=None)

        def run_fwd(p_: Any) -> tuple[Any, tuple]:
            prep, s0, body = parts(p_, False)

            def one(s: Any, _: None) -> tuple[Any, Any]:
                return body(s), loop.node(prep, s)

            def block(s: Any, _: None) -> tuple[Any, tuple[Any, Any]]:
                s_next, sig = jax.lax.scan(one, s, None, length=chunk)
                return s_next, (s.replace(buf=None), sig)

            s, (starts, sig) = jax.lax.scan(block, s0, None, length=n_full)
            tail = s.replace(buf=None)
            s, sig_tail = jax.lax.scan(one, s, None, length=rem)
            tape = jnp.concatenate([sig.reshape((n_full * chunk,) + sig.shape[2:]), sig_tail])
            return s.replace(buf=None), (p_, starts, tail, tape)

        def run_bwd(res: tuple, ct: Any) -> tuple[Any]:
            p_, starts, tail, tape = res
            buf0 = loop.start(p_)[1].buf

            def pull(n: int, start: Any, k0: Any, cts: tuple) -> tuple:
                def seg(q: Any, z: Any, buf: Any) -> tuple[Any, Any]:
                    _, _, body = parts(q, True)
                    s = _scan(body, start.replace(z=z, buf=buf), n)
                    return s.z, s.buf

                _, vjp = jax.vjp(seg, p_, start.z, delay.buffer_at(buf0, tape, k0))
                return vjp(cts)

            add = functools.partial(jax.tree.map, jnp.add)
            d_p = jax.tree.map(jnp.zeros_like, p_)
            cts = (ct.z, jnp.zeros_like(buf0))
            if rem:
                d, *cts = pull(rem, tail, jnp.asarray(n_full * chunk), cts)
                d_p = add(d_p, d)

            def back(carry: tuple, xs: tuple) -> tuple[tuple, None]:
                d_p_, cts_ = carry
                j, start = xs
                d, *cts_ = pull(chunk, start, j * chunk, tuple(cts_))
                return (add(d_p_, d), tuple(cts_)), None

            (d_p, cts), _ = jax.lax.scan(back, (d_p, tuple(cts)), (jnp.arange(n_full), starts), reverse=True)

            def first(q: Any) -> tuple[Any, Any]:
                s0 = loop.start(q)[1]
                return s0.z, s0.buf

            _, vjp0 = jax.vjp(first, p_)
            (d0,) = vjp0(tuple(cts))
            return (add(d_p, d0),)

        run.defvjp(run_fwd, run_bwd)
        return run(p)


def check(adjoint: Any, what: str = "adjoint") -> Adjoint:
    """``adjoint`` if it is one of the schemes, else ValueError naming them."""
    if not isinstance(adjoint, Adjoint):
        raise ValueError(f"{what} must be jaxdsc.adjoint.Direct(), Tape(chunk=...), Nested(levels=...) or Forward() "
                         f"(got {adjoint!r})")
    return adjoint
