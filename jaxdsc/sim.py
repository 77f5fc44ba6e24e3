"""The closed loop as one pure, jitted ``lax.scan`` (S-9).

One step (fixed-step explicit RK4, step h):

1. write the node sample of the delayed signals into the ring buffer (write first: XLA then updates it in place);
2. at each RK stage (t_k, t_k + h/2, t_k + h/2, t_k + h): read the delayed values at the stage
   time, evaluate the scenario's controller (:mod:`jaxdsc.controllers`; the paper's DSC: observer
   states -> z_i, filters, v), the hysteresis
   φ = c v + H(u_k, v_k -> v) exactly (S-2), the plant, observer and adaptive derivatives;
3. RK4 combine, clamp ĉ (S-8 projection), accumulate the cost integrals, check divergence
   (a diverged trajectory is frozen and flagged, never NaN), and every ``stride`` steps
   record the node outputs.

``simulate`` is the single implementation; ``rollout``, ``rollout_batch``, the cost, the
tuner and Monte Carlo are thin layers over it.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import functools
import itertools
import math
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _ops, delay, hysteresis, plants
from ._checks import np_value
from ._pytree import pytree_dataclass, static_field
from .adjoint import Adjoint, Direct, Loop
from .adjoint import check as check_adjoint
from .controller import ControllerState
from .scenario import Scenario, SimConfig, as_float, batch_shape, history_length, validate

Array = jax.Array

DIRECT = Direct()  # the default adjoint of a simulation

RECORD_FIELDS = (  # the default record: everything the paper's DSC has
    "t", "y", "yr", "z1", "x", "x_hat", "v", "phi", "c_hat", "beta1_hat", "eps1_hat",
    "theta_hat_norm", "z", "alpha", "omega_hat", "valid",
)
ALL_RECORD_FIELDS = RECORD_FIELDS + ("pid_integral",)  # every field a Result can hold
# scenario fields a batch may share (simulate_batch's ``shared``): every loop reads one copy, so what
# depends on them alone is computed once per step instead of once per loop
SHAREABLE = ("reference", "params")
# the fields every controller has; the others come from the controller (``record_fields``)
LOOP_FIELDS = ("t", "y", "yr", "z1", "x", "v", "phi", "valid")


@pytree_dataclass
class Integrals:
    """Running integrals and extremes over the step grid (left-point rule), per trajectory.

    iz1:      ∫_0^t z_1² dt              iz1_late: ∫_{transient}^t z_1² dt
    iv2:      ∫ v² dt                    idv2:     ∫ v̇² dt, v̇ as (v_k - v_{k-1})/h
    ipen:     ∫ max(|v| - M, 0)² dt     (M = ``v_limit``, Assumption 4)
    lse_v:    log Σ_k exp(|v_k| / s) over the steps (s = ``v_soft``): s * lse_v is a smooth
              upper bound of max |v|, above it by at most s log(steps)
    max_z1_late: max |z_1| after the transient;  max_v: max |v|;  max_v_late: max |v| after it.
    """

    iz1: Array
    iz1_late: Array
    iv2: Array
    idv2: Array
    ipen: Array
    lse_v: Array
    max_z1_late: Array
    max_v: Array
    max_v_late: Array


@pytree_dataclass
class Dyn:
    """The integrated state: plant x (n,), cumulative integrals F (n_dist,), controller states
    (the controller's own pytree, e.g. :class:`~jaxdsc.controller.ControllerState`)."""

    x: Array
    F: Array
    ctrl: ControllerState | Any


INTEGRAL_FIELDS = tuple(f.name for f in dataclasses.fields(Integrals))


@dataclasses.dataclass(frozen=True)
class Layout:
    """Static row layout of the packed carry :attr:`SimState.z`, shape (N, *batch).

    Rows: the integrated state :class:`Dyn` (its leaves in tree order, each flattened to rows:
    ``n_dyn`` rows in all), then u, v_prev, the integrals (:data:`INTEGRAL_FIELDS` order) and
    t_diverged.  One array lets the RK4 combine, the divergence check and the freeze of a
    diverged loop run as one vectorised loop each, and the scan carry one buffer.
    """

    treedef: Any
    shapes: tuple[tuple[int, ...], ...]

    @staticmethod
    def of(dyn: Dyn, nb: int) -> Layout:
        leaves, treedef = jax.tree.flatten(dyn)
        return Layout(treedef, tuple(tuple(x.shape[: x.ndim - nb]) for x in leaves))

    @property
    def n_dyn(self) -> int:
        return sum(math.prod(s) for s in self.shapes)

    @property
    def rows(self) -> int:
        return self.n_dyn + 3 + len(INTEGRAL_FIELDS)

    def pack(self, dyn: Dyn, nb: int) -> Array:
        """The state's rows, (n_dyn, *batch)."""
        return jnp.concatenate([_ops.flatten_lead(x, nb) for x in jax.tree.leaves(dyn)])

    def unpack(self, y: Array) -> Dyn:
        """The state from its ``n_dyn`` rows ``y`` (one split: see :func:`jaxdsc._ops.unstack`)."""
        sizes = [math.prod(shape) for shape in self.shapes]
        parts = jnp.split(y, list(itertools.accumulate(sizes))[:-1])
        leaves = [p.reshape(shape + y.shape[1:]) for p, shape in zip(parts, self.shapes, strict=True)]
        return jax.tree.unflatten(self.treedef, leaves)

    def split(self, z: Array) -> Rows:
        """The parts of a packed carry ``z`` (N, *batch), from one split."""
        n = self.n_dyn
        parts = jnp.split(z, list(range(n, self.rows)))
        one = [p.reshape(z.shape[1:]) for p in parts[1:]]
        return Rows(parts[0], one[0], one[1], Integrals(*one[2:-1]), one[-1])


class Rows(NamedTuple):
    """:meth:`Layout.split` of a packed carry: the state's rows (n_dyn, *batch), u, v_prev, the
    integrals and t_diverged (each (*batch))."""

    dyn: Array
    u: Array
    v_prev: Array
    acc: Integrals
    t_diverged: Array


@pytree_dataclass
class SimState:
    """``lax.scan`` carry.  k: node index; z: the packed float carry (:class:`Layout`), read as
    ``dyn`` (states at node k), ``u`` and ``v_prev`` (hysteresis offset φ - c v and control at
    node k - 1), ``acc`` (integrals) and ``t_diverged`` (the time divergence was flagged, inf if
    never); buf: (S, L, *batch) ring buffer; diverged: the divergence flag."""

    k: Array
    z: Array
    diverged: Array
    buf: Array | None
    layout: Layout = static_field()

    @property
    def rows(self) -> Rows:
        return self.layout.split(self.z)

    @property
    def dyn(self) -> Dyn:
        return self.layout.unpack(self.rows.dyn)

    @property
    def u(self) -> Array:
        return self.rows.u

    @property
    def v_prev(self) -> Array:
        return self.rows.v_prev

    @property
    def acc(self) -> Integrals:
        return self.rows.acc

    @property
    def t_diverged(self) -> Array:
        return self.rows.t_diverged


@pytree_dataclass
class EffortLimits:
    """The cost's settings the loop itself needs (traced scalars, see :class:`Integrals`):
    M of the effort penalty (``v_limit``) and the softness (v units) of the smooth peak (``v_soft``).
    The traced part of ``tune.CostWeights`` that enters the loop (``CostWeights.limits``)."""

    v_limit: Array = 25.0
    v_soft: Array = 0.5


@pytree_dataclass
class Prepared:
    """Per-run constants of :func:`step`, derived once before the scan (:func:`prepare`).

    sc: the scenario (batch-last when batched); a: the controller's constants
    (``controller.prepare``, e.g. a = 16 ς ε ||P||² of the ĉ law); safe: (n_dyn, *batch) the
    packed initial state, substituted once a loop has diverged (so no inf/NaN is ever computed on
    a frozen trajectory); limits: :class:`EffortLimits`.
    """

    sc: Scenario
    a: Any
    safe: Array
    limits: EffortLimits


@pytree_dataclass
class Result:
    """Output of :func:`simulate`: records on the record grid (leading axis: record index,
    after any batch axes) plus per-trajectory flags and integrals.

    t (R,) s; y, yr, z1, v, phi, c_hat, beta1_hat, eps1_hat (R,); x, x_hat, z (R, n);
    theta_hat_norm (R, n) = ||θ̂_i||_2; alpha (R, n-1) DSC filter outputs; omega_hat (R, n-1);
    valid (R,) False after divergence (values there are the frozen last state);
    pid_integral (R,) the PID's integral term; diverged () bool; t_diverged () s (inf if not
    diverged); integrals: :class:`Integrals`.  Fields not requested by ``record``, and the
    controller fields (x_hat .. omega_hat, pid_integral) the scenario's controller does not have,
    are None.
    """

    diverged: Array
    t_diverged: Array
    integrals: Integrals
    t: Array | None = None
    y: Array | None = None
    yr: Array | None = None
    z1: Array | None = None
    x: Array | None = None
    x_hat: Array | None = None
    v: Array | None = None
    phi: Array | None = None
    c_hat: Array | None = None
    beta1_hat: Array | None = None
    eps1_hat: Array | None = None
    theta_hat_norm: Array | None = None
    z: Array | None = None
    alpha: Array | None = None
    omega_hat: Array | None = None
    valid: Array | None = None
    pid_integral: Array | None = None


# ----------------------------------------------------------------------------------------------
# building blocks
# ----------------------------------------------------------------------------------------------


def _batch(sc: Scenario) -> tuple[int, ...]:
    """Trailing batch shape of a (batch-last) scenario: () for one closed loop."""
    return tuple(sc.x0.shape[1:])


_lead = plants.broadcast_rows


def _signals(sc: Scenario, x: Array, F: Array) -> Array:
    """Values of the buffered signals: delayed states, then cumulative integrals.  (S, *batch)"""
    return plants.buffered_signals(sc.plant, x, F)


def _params_batch(sc: Scenario) -> tuple[int, ...]:
    """Trailing batch shape of the plant parameters: :func:`_batch`'s, or (1,) when the batch
    shares them (``simulate_batch(shared=("params",))``)."""
    return tuple(jnp.shape(sc.params.hysteresis.c))


def _delays(sc: Scenario, t: Array) -> Array:
    """All delays at time t (s): discrete then distributed, (S, *pb), pb = :func:`_params_batch`
    (with shared parameters, the delay lines' read positions are computed once for every loop)."""
    return plants.delays(sc.plant, sc.params.coeffs, t, _params_batch(sc))


def _control_at(sc: Scenario, dyn: Dyn, t: Array, noise: Array | None) -> tuple[Array, Any]:
    """Control law at time t; the controller sees the measured output y + noise."""
    y = dyn.x[0] if noise is None else dyn.x[0] + noise
    return sc.controller.output(sc, dyn.ctrl, y, t)


def measurement_noise(sc: Scenario, k: Array) -> Array | None:
    """Noise on y during step k (held over ``config.noise_dt``, see
    :class:`~jaxdsc.scenario.MeasurementNoise`), shape = batch shape; None without noise."""
    nz = sc.noise
    if nz is None:
        return None
    b = _batch(sc)
    j = k // sc.config.noise_stride
    keys = jnp.moveaxis(nz.key, 0, -1).reshape(-1, 2)  # key (2, *batch) -> (prod(batch), 2)
    draw = jax.vmap(lambda kk: jax.random.normal(jax.random.fold_in(kk, j), (), nz.std.dtype))(keys)
    return nz.std * draw.reshape(b)


def _zero_integrals(dtype: Any, batch: tuple[int, ...]) -> list[Array]:
    z = jnp.zeros(batch, dtype)
    # lse_v starts at a large finite negative number (exp of it is 0; -inf would NaN gradients)
    return [jnp.full(batch, -1e4, dtype) if f == "lse_v" else z for f in INTEGRAL_FIELDS]


def init_state(sc: Scenario) -> SimState:
    """Initial scan carry: plant at x0, F = 0, controller at ĉ(0) etc., buffer = history.

    Works for one closed loop and for a batch-last scenario (every leaf with trailing batch axes).
    """
    dtype = sc.x0.dtype
    b = _batch(sc)
    t0 = jnp.zeros((), dtype)
    n_dist = sc.plant.n_dist
    n0 = measurement_noise(sc, jnp.zeros((), jnp.int32))
    y0 = sc.x0[0] if n0 is None else sc.x0[0] + n0
    dyn = Dyn(x=sc.x0, F=jnp.zeros((n_dist,) + b, dtype), ctrl=sc.controller.init(sc, y0, t0))
    v0, _ = _control_at(sc, dyn, t0, n0)
    hp = sc.params.hysteresis
    u0 = sc.init.phi0 - hp.c * v0  # φ(v(0)) = φ_0 (A11)
    # history: delayed states constant = history; F(s) = s m(x_hist) for s < 0
    hist = _signals(sc, sc.history, jnp.zeros((n_dist,) + b, dtype))
    slopes = jnp.concatenate(
        [jnp.zeros((sc.plant.n_disc,) + b, dtype), _lead(sc.plant.m(sc.params.coeffs, sc.history), n_dist, b)]
    )
    buf = delay.detach_first(delay.init_buffer(hist, history_length(sc), sc.config.dt, slopes))
    layout = Layout.of(dyn, len(b))
    rest = [u0, v0, *_zero_integrals(dtype, b), jnp.full(b, jnp.inf, dtype)]
    z = jnp.concatenate([layout.pack(dyn, len(b)), jnp.stack(rest)])
    return SimState(k=jnp.zeros((), jnp.int32), z=z, diverged=jnp.zeros(b, bool), buf=buf, layout=layout)


def prepare(sc: Scenario, limits: EffortLimits | None = None, a: Any = None) -> tuple[Prepared, SimState]:
    """The per-run constants of :func:`step` and the initial carry, for one loop or a batch-last
    scenario (one trailing batch axis).  ``a``: the controller's constants, if already computed
    (default: ``controller.prepare`` of the gains)."""
    if a is None:
        prep_fn = sc.controller.prepare
        a = jax.vmap(prep_fn, in_axes=-1)(sc.gains) if _batch(sc) else prep_fn(sc.gains)
    s0 = init_state(sc)
    dtype = sc.x0.dtype
    lim = EffortLimits() if limits is None else limits
    limits = EffortLimits(jnp.asarray(lim.v_limit, dtype), jnp.asarray(lim.v_soft, dtype))
    return Prepared(sc=sc, a=a, safe=s0.rows.dyn, limits=limits), s0


def _derivative(
    prep: Prepared, noise: Array | None, t: Array, loc: tuple[Array, Array, Array],
    node_sig: Array, dyn: Dyn, u_ref: Array, v_ref: Array,
) -> tuple[Dyn, tuple[Array, Any, Array]]:
    """d(dyn)/dt at one RK stage; also returns (v, aux, u_stage).  ``loc`` = (inside, w_in, past)
    of the stage's delayed reads (:func:`_read_stages`); ``noise``: this step's noise on y."""
    sc = prep.sc
    plant, p = sc.plant, sc.params
    x, F = dyn.x, dyn.F
    sig = delay.combine(*loc, node_sig, _signals(sc, x, F))
    xd = sig[: plant.n_disc]
    integrals = F - sig[plant.n_disc :]  # ∫_{t-d}^{t} m = F(t) - F(t-d)
    y_m = x[0] if noise is None else x[0] + noise  # measured output
    v, aux = _control_at(sc, dyn, t, noise)
    cfg = sc.config
    u = hysteresis.segment(u_ref, v_ref, v, p.hysteresis, cfg.stroke_width)  # backlash update, S-2
    phi = hysteresis.output(u, v, p.hysteresis)
    b = _batch(sc)
    d = Dyn(
        x=_lead(plants.rhs(plant, p, x, phi, xd, integrals), plant.n, b),  # eq. (1) / (74)
        F=_lead(plant.m(p.coeffs, x), plant.n_dist, b),
        ctrl=sc.controller.derivatives(sc, prep.a, dyn.ctrl, aux, y_m, v),
    )
    return d, (v, aux, u)


_STAGE_FRACS = (0.0, 0.5, 1.0)  # distinct RK4 stage times t_k + c h (stages 2 and 3 coincide)


def _stage_positions(sc: Scenario, k: Array, t: Array, length: int) -> tuple[list, Array, Array]:
    """:func:`delay.locate` of the delayed reads at the distinct stage times of step k, and their
    node offsets j and weights w stacked (3, S, *batch) for :func:`delay.write_gather`."""
    h = sc.config.dt
    locs = [delay.locate(k, _delays(sc, t + c * h) / h, c, length) for c in _STAGE_FRACS]
    return locs, jnp.stack([lc[2] for lc in locs]), jnp.stack([lc[3] for lc in locs])


def _read_stages(
    sc: Scenario, buf: Array, k: Array, t: Array, node_sig: Array, buffer_vjp: bool
) -> tuple[Array, list[tuple[Array, Array, Array]]]:
    """Write node k, then read the delayed signals at the three distinct stage times at once.

    Returns the updated buffer and, per stage time, (inside, w_in, past) for :func:`delay.combine`.
    ``buffer_vjp`` selects the custom-VJP buffer op (reverse mode) — it has no JVP
    rule, so forward-mode differentiation uses the plain one.
    """
    locs, j, w = _stage_positions(sc, k, t, buf.shape[1])
    op = delay.write_gather if buffer_vjp else delay.write_gather_ad
    buf, past = op(buf, k, node_sig, j, w)  # write first, then read (in place, no copy)
    return buf, [(lc[0], lc[1], past[i]) for i, lc in enumerate(locs)]


def _node(prep: Prepared, s: SimState, rows: Rows) -> tuple[Array, Array]:
    """The packed state a step starts from (``prep.safe`` once diverged) and the node sample
    (S, *batch) it writes into the ring buffer (``rows``: ``s.rows``)."""
    y0 = jnp.where(s.diverged, prep.safe, rows.dyn)
    dyn0 = s.layout.unpack(y0)
    return y0, _signals(prep.sc, dyn0.x, dyn0.F)


def step(prep: Prepared, s: SimState, buffer_vjp: bool = False, remat: bool | None = None) -> SimState:
    """One RK4 step of the closed loop (pure): (prepared constants, carry) -> carry.

    ``buffer_vjp`` uses the ring buffer's custom VJP (fast reverse mode, no forward mode);
    ``remat`` (default: ``buffer_vjp``) checkpoints the RK stages, so reverse mode keeps only the
    step's small inputs and recomputes them."""
    sc = prep.sc
    h = sc.config.dt
    k = s.k
    t = k.astype(s.z.dtype) * h
    rows = s.rows  # the carry's one split (its transpose is one concatenate)
    y0, node_sig = _node(prep, s, rows)
    buf, locs = _read_stages(sc, s.buf, k, t, node_sig, buffer_vjp)
    advance = _advance
    if buffer_vjp if remat is None else remat:
        # the buffer is out of this function: checkpointing it per step keeps only its small
        # inputs as residuals and recomputes the RK stages in the backward pass
        advance = jax.checkpoint(advance)  # type: ignore[assignment]
    noise = measurement_noise(sc, k)
    return advance(prep, t, y0, node_sig, locs, noise, rows, s.replace(buf=None)).replace(buf=buf)


def _advance(
    prep: Prepared, t: Array, y0: Array, node_sig: Array, locs: list[tuple[Array, Array, Array]],
    noise: Array | None, rows: Rows, s: SimState,
) -> SimState:
    """The RK4 stages, ĉ projection, cost integrals and divergence check of :func:`step`, given
    the packed start state ``y0``, the delayed reads and ``s.rows`` (``s.buf`` is not used)."""
    sc = prep.sc
    cfg = sc.config
    lay = s.layout
    h = cfg.dt
    l0, lh, l1 = locs
    nb = s.diverged.ndim
    deriv = functools.partial(_derivative, prep, noise)
    dyn0 = lay.unpack(y0)

    stage_loc = {0.0: l0, 0.5: lh, 1.0: l1}

    def f(y: Array, c: float, first: Any) -> tuple[Array, Any]:  # the packed derivative at stage t_k + c h
        # the backlash segment starts from (u_k, v_k) of the step's first stage (S-2)
        u_ref, v_ref = (rows.u, rows.v_prev) if first is None else (first[2], first[0])
        d, out = deriv(t + c * h, stage_loc[c], node_sig, lay.unpack(y), u_ref, v_ref)
        return lay.pack(d, nb), out

    # packed: the RK4 combine is one vectorised loop over the rows
    new, (v_k, _, u_k) = _ops.rk4(f, y0, h)
    dyn = lay.unpack(new)
    ctrl = sc.controller.project(sc, dyn.ctrl)  # e.g. the ĉ projection (S-8)
    new = lay.pack(dyn.replace(ctrl=ctrl), nb)
    # cost integrals at node k (left-point rule)
    z1 = dyn0.x[0] - sc.reference.value(t)  # true tracking error (the controller sees y + noise)
    late = t >= cfg.transient_time
    dv = v_k - rows.v_prev
    acc = rows.acc
    av = jnp.abs(v_k)
    excess = jnp.maximum(av - prep.limits.v_limit, 0.0)
    acc_new = Integrals(
        iz1=acc.iz1 + h * z1 * z1,
        iz1_late=acc.iz1_late + jnp.where(late, h * z1 * z1, 0.0),
        iv2=acc.iv2 + h * v_k * v_k,
        idv2=acc.idv2 + dv * dv / h,
        ipen=acc.ipen + h * excess * excess,
        lse_v=jnp.logaddexp(acc.lse_v, av / prep.limits.v_soft),
        max_z1_late=jnp.where(late, jnp.maximum(acc.max_z1_late, jnp.abs(z1)), acc.max_z1_late),
        max_v=jnp.maximum(acc.max_v, av),
        max_v_late=jnp.where(late, jnp.maximum(acc.max_v_late, av), acc.max_v_late),
    )
    bound = cfg.divergence_bound
    # ~(m <= bound) is also True for inf and NaN (a NaN propagates through the max)
    bad = ~(jnp.maximum(_ops.max0(jnp.abs(new)), av) <= bound) | sc.controller.invalid(ctrl)
    now = bad & ~s.diverged
    # computed once per loop: without the barrier XLA copies the whole test into the freeze of every row
    frozen = s.diverged | bad
    t_div = jnp.where(now, t + h, rows.t_diverged)
    z_new = jnp.concatenate([new, jnp.stack([u_k, v_k, *jax.tree.leaves(acc_new), t_div])])
    # a diverged loop keeps its last values (every row but t_diverged, the last)
    keep = jnp.arange(lay.rows).reshape((-1,) + (1,) * nb) < lay.rows - 1
    return s.replace(k=s.k + 1, z=jnp.where(keep & frozen, s.z, z_new), diverged=frozen)


def _observe(sc: Scenario, s: SimState, fields: Sequence[str]) -> dict[str, Array]:
    """Node outputs at the carry's node k (the record of one grid point)."""
    rows = s.rows  # one split of the carry
    dyn = s.layout.unpack(rows.dyn)
    dtype = dyn.x.dtype
    t = s.k.astype(dtype) * sc.config.dt
    v, aux = _control_at(sc, dyn, t, measurement_noise(sc, s.k))
    u = hysteresis.segment(rows.u, rows.v_prev, v, sc.params.hysteresis, sc.config.stroke_width)
    allf = {
        "t": jnp.broadcast_to(t, s.diverged.shape),
        "y": dyn.x[0],
        "yr": sc.reference.value(t),
        "z1": dyn.x[0] - sc.reference.value(t),  # true tracking error
        "x": dyn.x,
        "v": v,
        "phi": hysteresis.output(u, v, sc.params.hysteresis),
        "valid": ~s.diverged,
    }
    allf.update(sc.controller.observe(dyn.ctrl, aux))
    b = _batch(sc)
    out = {}
    for f in fields:
        val = allf[f]
        if f not in ("t", "valid"):
            val = jnp.nan_to_num(val, nan=0.0, posinf=_bound(sc), neginf=-_bound(sc))
        # a record of shared fields alone (e.g. y_r) has a batch axis of 1: give it every loop's
        out[f] = jnp.broadcast_to(val, val.shape[: val.ndim - len(b)] + b)
    return out


def _bound(sc: Scenario) -> float:
    return float(sc.config.divergence_bound)


def simulate(
    sc: Scenario,
    record: Sequence[str] | None = RECORD_FIELDS,
    limits: EffortLimits | None = None,
    adjoint: Adjoint = DIRECT,
) -> Result:
    """Run one closed loop (un-batched, pure, traceable: use under jit/vmap/grad).

    record:  names of the fields to record every ``config.stride`` steps (see ``Result``);
             ``None`` or ``()`` records nothing (cheapest; for costs and gradients).
    limits:  :class:`EffortLimits` of the effort integrals (traced; default M = 25, s = 0.5).
    adjoint: how the scan is differentiated (:mod:`jaxdsc.adjoint`: ``Direct()``, the default;
             ``Tape(chunk)``, ``Nested(levels)``, ``Forward()``).  With records, the schemes with
             the buffer's custom VJP checkpoint each record interval instead.

    ``sc`` must already be validated (see :func:`rollout`).  Shapes: see :class:`Result`.
    """
    return _run(sc, sc.controller.prepare(sc.gains), record, limits, adjoint)


def to_batch_last(batch: Scenario) -> Scenario:
    """Move the leading batch axis of every leaf of a stacked scenario to the end."""
    return jax.tree.map(lambda x: jnp.moveaxis(jnp.asarray(x), 0, -1), batch)


def simulate_batch(
    batch: Scenario,
    record: Sequence[str] | None = RECORD_FIELDS,
    limits: EffortLimits | None = None,
    adjoint: Adjoint = DIRECT,
    shared: Sequence[str] = (),
) -> Result:
    """Run a stacked batch (leading axis B, see :func:`jaxdsc.stack`) as one scan; arguments as
    :func:`simulate`.

    Numerically the same as ``jax.vmap(simulate)`` but internally *batch-last*: every per-trajectory
    quantity is a contiguous (B,) vector and component axes lead, which XLA fuses into far fewer,
    larger loops than the vmapped batch-first layout.  Result fields have the leading batch axis.

    shared: names of scenario fields (of :data:`SHAREABLE`: ``"reference"``, ``"params"``) that are
            the same for every loop of the batch (static).  Loop 0's values then serve every loop, so
            what depends on them alone (the reference and its derivatives; with ``"params"`` the
            delays and the delay lines' read positions) is computed once per step instead of once
            per loop; the values do not change.  The caller vouches for the equality (traced values
            cannot be compared); :func:`rollout_batch` checks it, :func:`jaxdsc.montecarlo.run` shares
            the fields its uncertainty leaves alone.  Differentiated with respect to a shared
            field, the whole batch's derivative lands on loop 0's copy (the others get zero).
    """
    a = jax.vmap(batch.controller.prepare)(batch.gains)
    res = _run(share(to_batch_last(batch), shared), a, record, limits, adjoint)
    # records are (R, ..., B) -> (B, R, ...); per-trajectory fields are already (B,)
    return jax.tree.map(lambda x: jnp.moveaxis(x, -1, 0) if x.ndim >= 2 else x, res)


def _loop(steps: int) -> Loop:
    """The closed loop as :mod:`jaxdsc.adjoint` drivers see it; p = (scenario, limits, a)."""
    return Loop(start=lambda p: prepare(*p), step=step, node=lambda prep, s: _node(prep, s, s.rows)[1], steps=steps)


def _run(sc: Scenario, a: Any, record: Sequence[str] | None, limits: EffortLimits | None, adjoint: Adjoint) -> Result:
    cfg: SimConfig = sc.config
    check_adjoint(adjoint)
    bad = set(record or ()) - set(ALL_RECORD_FIELDS)
    if bad:
        raise ValueError(f"unknown record field(s) {sorted(bad)}; allowed: {list(ALL_RECORD_FIELDS)}")
    have = set(LOOP_FIELDS) | set(sc.controller.record_fields)
    fields = tuple(f for f in record or () if f in have)  # the others stay None
    if not fields:
        s_final = adjoint.run(_loop(cfg.steps), (sc, limits, a))
        return Result(diverged=s_final.diverged, t_diverged=s_final.t_diverged, integrals=s_final.acc)
    prep, s0 = prepare(sc, limits, a)
    body = functools.partial(step, prep, buffer_vjp=adjoint.vjp)

    def inner(s: SimState, _: None) -> tuple[SimState, None]:
        return body(s), None

    def interval(s: SimState, _: None) -> tuple[SimState, dict[str, Array]]:
        s, _ = jax.lax.scan(inner, s, None, length=cfg.stride)
        return s, _observe(sc, s, fields)

    s_final, recs = jax.lax.scan(adjoint.interval(interval), s0, None, length=cfg.steps // cfg.stride)
    rec0 = _observe(sc, s0, fields)
    recs = jax.tree.map(lambda r0, r: jnp.concatenate([r0[None], r], axis=0), rec0, recs)
    return Result(diverged=s_final.diverged, t_diverged=s_final.t_diverged, integrals=s_final.acc, **recs)


def simulate_batch_jvp(
    batch: Scenario, dgains: Any, limits: EffortLimits | None = None
) -> tuple[Result, Integrals]:
    """Forward-mode derivatives of a stacked batch's integrals along directions in gain space.

    batch:  stacked scenarios (leading axis B, see :func:`jaxdsc.stack`).
    dgains: a :class:`~jaxdsc.controller.Gains` of tangent directions, every leaf (D, B, ...).
    Returns (Result without records, as :func:`simulate_batch` with ``record=()``, and the
    directional derivatives of its :class:`Integrals`, every leaf (D, B)).

    The same step as :func:`simulate` (``_advance`` differentiated by ``jax.jvp`` at every step,
    the primal computed once for all D directions), but the tangents of the ring buffer live in
    the *primal* buffer, stacked as (1 + D, S, L, *batch), and are written and read with it.
    Differentiating the plain scan instead (``jax.jvp`` of :func:`simulate_batch`) makes XLA fuse
    the tangent buffer's write into its gather and copy the whole tangent buffer twice a step
    (22x the primal's cost per direction at B = 256).  Only the gains carry tangents: the delays,
    and with them the buffer's read positions and weights, do not depend on them.
    """
    sc = to_batch_last(batch)
    cfg = sc.config
    h = cfg.dt
    dtype = sc.x0.dtype

    def last(g: Any) -> Any:
        return jax.tree.map(lambda x: jnp.moveaxis(jnp.asarray(x), 0, -1), g)

    def along(f: Any, primals: tuple, tangents: tuple, has_aux: bool = False) -> Any:
        """f's value once and its derivative along each of the D directions (leading axis)."""
        if has_aux:
            def one(*ts: Any) -> Any:
                return jax.jvp(f, primals, ts, has_aux=True)

            return jax.vmap(one, out_axes=(None, 0, None))(*tangents)
        return jax.vmap(lambda *ts: jax.jvp(f, primals, ts), out_axes=(None, 0))(*tangents)

    def setup(g: Any) -> tuple:
        prep, s0 = prepare(sc.replace(gains=last(g)), limits, jax.vmap(sc.controller.prepare)(g))
        # aux: the rest of the prepared constants, k, flags and the buffer (the history does not
        # depend on the gains)
        return (prep.sc.gains, prep.a, prep.safe, s0.z), (prep, s0)

    def prepared(g: Any, a: Any, safe: Array) -> Prepared:
        return prep0.replace(sc=sc.replace(gains=g), a=a, safe=safe)

    (gl, a, safe, z), (dgl, da, dsafe, dz), (prep0, s0) = along(setup, (batch.gains,), (dgains,), has_aux=True)
    prep, dprep = (gl, a, safe), (dgl, da, dsafe)
    n_dir = jax.tree.leaves(dgains)[0].shape[0]
    aug = jnp.concatenate([s0.buf[None], jnp.zeros((n_dir,) + s0.buf.shape, dtype)])
    length = s0.buf.shape[1]

    def body(carry: tuple, _: None) -> tuple:
        (k, diverged), z, dz, aug = carry
        t = k.astype(dtype) * h
        st = s0.replace(k=k, z=z, diverged=diverged, buf=None)

        def pre(prep_: tuple, z_: Array) -> tuple[Array, Array]:
            st_ = st.replace(z=z_)
            return _node(prepared(*prep_), st_, st_.rows)

        (y0, node), (dy0, dnode) = along(pre, (prep, z), (dprep, dz))
        locs, j, w = _stage_positions(sc, k, t, length)
        # value and tangents of the buffered signals in one buffer: write node k, then read
        aug, past = jax.vmap(delay.write_gather_ad, in_axes=(0, None, 0, None, None))(
            aug, k, jnp.concatenate([node[None], dnode]), j, w)
        noise = measurement_noise(sc, k)

        def post(prep_: tuple, y0_: Array, node_: Array, past_: Array, z_: Array) -> tuple:
            lc = [(lc_[0], lc_[1], past_[i]) for i, lc_ in enumerate(locs)]
            st_ = st.replace(z=z_)
            new = _advance(prepared(*prep_), t, y0_, node_, lc, noise, st_.rows, st_)
            return new.z, (new.k, new.diverged)

        z, dz, flags = along(post, (prep, y0, node, past[0], z), (dprep, dy0, dnode, past[1:], dz), has_aux=True)
        return (flags, z, dz, aug), None

    carry = ((s0.k, s0.diverged), z, dz, aug)
    ((_, diverged), z, dz, _), _ = jax.lax.scan(body, carry, None, length=cfg.steps)
    end = s0.layout.split(z)
    d_acc = jax.vmap(s0.layout.split)(dz).acc  # the integrals' tangents, one row set per direction
    return Result(diverged=diverged, t_diverged=end.t_diverged, integrals=end.acc), d_acc


# ----------------------------------------------------------------------------------------------
# public entry points
# ----------------------------------------------------------------------------------------------


def _prepare(sc: Scenario, dt: float | None, t_final: float | None, batched: bool) -> Scenario:
    changes = {}
    if dt is not None:
        changes["dt"] = float(dt)
    if t_final is not None:
        changes["t_final"] = float(t_final)
    for k, v in changes.items():
        if not np.isfinite(v) or v <= 0:
            raise ValueError(f"{k} must be a finite number > 0 (got {v!r})")
    if changes:
        sc = sc.with_config(**changes)
    sc = as_float(sc)
    b = batch_shape(sc)
    if batched and len(b) != 1:
        raise ValueError(f"rollout_batch needs scenarios stacked along one leading axis (got batch shape {b})")
    if not batched and b:
        raise ValueError(f"rollout takes one scenario (got batch shape {b}); use rollout_batch")
    validate(sc, b)
    return sc


@functools.partial(jax.jit, static_argnames=("record",))
def _simulate_jit(sc: Scenario, record: tuple[str, ...], limits: EffortLimits) -> Result:
    return simulate(sc, record, limits)


@functools.partial(jax.jit, static_argnames=("record", "tile", "shared"))
def _simulate_batch_jit(sc: Scenario, record: tuple[str, ...], limits: EffortLimits, tile: int | None,
                        shared: tuple[str, ...] = ()) -> Result:
    return map_tiles(lambda b: simulate_batch(b, record, limits, shared=shared), sc, tile)


def share(sc: Scenario, shared: Sequence[str]) -> Scenario:
    """A batch-last scenario with the fields ``shared`` (checked by :func:`check_shared`) cut to loop 0's
    values, a trailing batch axis of 1 that broadcasts over the loops (see :func:`simulate_batch`)."""
    return sc.replace(**{f: jax.tree.map(lambda x: x[..., :1], getattr(sc, f)) for f in check_shared(shared)})


def check_shared(shared: Sequence[str]) -> tuple[str, ...]:
    """``shared`` as a tuple in :data:`SHAREABLE`'s order; ValueError for a name not in it."""
    if isinstance(shared, str):
        raise ValueError(f"shared must be a sequence of field names, e.g. ('reference',) (got {shared!r})")
    bad = set(shared) - set(SHAREABLE)
    if bad:
        raise ValueError(f"shared: unknown field(s) {sorted(bad)}; allowed: {list(SHAREABLE)}")
    return tuple(f for f in SHAREABLE if f in shared)


def check_shared_values(batch: Scenario, shared: Sequence[str]) -> tuple[str, ...]:
    """:func:`check_shared`, and ValueError naming the first leaf of a ``shared`` field whose value
    differs between the loops of a stacked batch with concrete values (leading axis B; compared
    exactly, on the host)."""
    shared = check_shared(shared)
    for f in shared:
        for path, x in jax.tree_util.tree_flatten_with_path(getattr(batch, f))[0]:
            x = np_value(x)
            if x.size == 0:
                continue
            differs = np.flatnonzero(np.any((x != x[:1]).reshape(x.shape[0], -1), axis=1))
            if differs.size:
                raise ValueError(f"shared: {f}{jax.tree_util.keystr(path)} differs between loops (loop "
                                 f"{int(differs[0])} vs loop 0); share only fields that every loop has alike")
    return shared


def map_tiles(fn: Any, batch: Scenario, tile: int | None) -> Any:
    """``fn(batch)`` for a stacked batch (leading axis B; every output leaf with leading axis B),
    computed in sequential tiles of ``tile`` loops by ``lax.map`` (the last tile padded with
    copies of loop 0, which are then dropped).  Loops are independent, so the numbers are those
    of one call; what changes is the working set of a step (its intermediates stay in cache) and
    the peak memory (one tile's ring buffer).  ``tile=None`` or ``>= B``: one call."""
    nb = batch.x0.shape[0]
    if tile is None or tile >= nb:
        return fn(batch)
    n = -(-nb // tile)
    padded, _, _ = _pad_batch(batch, n)
    out = jax.lax.map(fn, jax.tree.map(lambda x: x.reshape((n, tile) + x.shape[1:]), padded))
    return jax.tree.map(lambda x: x.reshape((n * tile,) + x.shape[2:])[:nb], out)


THREAD_PART = 256  # loops per call when rollout_batch runs calls from several threads


def default_workers(devices_per_call: int = 1) -> int:
    """How many compiled calls to run at once by default: on a CPU backend one per core this process
    may use (``os.sched_getaffinity``, so ``taskset`` is respected) ÷ the devices each call spans;
    elsewhere 1.  XLA:CPU runs one compiled call on one core, and calls made from different Python
    threads run in parallel (JAX releases the GIL while a call runs), so independent calls from
    ``workers`` threads use the whole CPU without ``XLA_FLAGS`` (benchmarks/RESULTS.md "cores")."""
    if jax.default_backend() != "cpu":
        return 1
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, cores // max(1, int(devices_per_call)))


def check_workers(workers: int | None, devices_per_call: int = 1) -> int:
    """``workers`` (None: :func:`default_workers`); ValueError unless a positive int."""
    if workers is None:
        return default_workers(devices_per_call)
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be a positive int or None (got {workers!r})")
    return int(workers)


# JAX settings that a context manager can set for one thread only (e.g. ``with jax.enable_x64(True)``):
# the caller's values are set again in the threads of map_threads, or those would trace under the global ones
_THREAD_LOCAL_SETTINGS = ("enable_x64", "default_device", "disable_jit", "debug_nans", "debug_infs",
                          "default_matmul_precision", "numpy_dtype_promotion", "numpy_rank_promotion")


def _in_callers_context(fn: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """``fn`` run under the calling thread's values of ``_THREAD_LOCAL_SETTINGS``."""
    values = {k: getattr(jax.config, f"jax_{k}") for k in _THREAD_LOCAL_SETTINGS}

    def run(x: Any) -> Any:
        with contextlib.ExitStack() as stack:
            for k, v in values.items():
                stack.enter_context(getattr(jax, k)(v))
            return fn(x)

    return run


def map_threads(fn: Callable[[Any], Any], items: Iterable[Any], workers: int) -> Iterator[Any]:
    """``fn(item)`` for each item, in order, with up to ``workers`` calls running at once in threads
    (``workers`` = 1: in this thread, one after the other).  The results are those of the
    sequential loop; only the wall time changes.  The threads run under the caller's thread-local
    JAX settings (``jax.enable_x64``, ``jax.default_device``, ...).  If the consumer stops (an
    exception, e.g. KeyboardInterrupt, or ``close``), calls not yet started are cancelled and the
    running ones are waited for (as a single running call is)."""
    if workers <= 1:
        yield from map(fn, items)
        return
    fn = _in_callers_context(fn)
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="jaxdsc")
    try:
        it = iter(items)
        pending = [pool.submit(fn, x) for x in itertools.islice(it, workers)]
        while pending:
            out = pending.pop(0).result()
            pending += [pool.submit(fn, x) for x in itertools.islice(it, 1)]
            yield out
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def map_parts(fn: Callable[[Any], Any], batch: Any, parts: int, workers: int) -> Any:
    """``fn(batch)`` for a stacked pytree (every leaf, and every leaf of fn's output, with leading
    axis B), computed as ``parts`` equal contiguous pieces (the last padded with copies of element 0
    by :func:`_pad_batch`, so one compiled program serves them all) run ``workers`` at a time from
    threads (:func:`map_threads`), the outputs joined and the padding dropped.  ``parts`` <= 1: one
    call.  Elements are independent, so the numbers are those of one call."""
    if parts <= 1:
        return fn(batch)
    padded, nb, size = _pad_batch(batch, parts)
    pieces = [jax.tree.map(lambda x, i=i: x[i * size:(i + 1) * size], padded) for i in range(parts)]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs)[:nb], *map_threads(fn, pieces, workers))


def _pad_batch(batch: Any, parts: int) -> tuple[Any, int, int]:
    """(batch padded to ``parts`` × size elements with copies of element 0, B, size)."""
    nb = jax.tree.leaves(batch)[0].shape[0]
    size = -(-nb // parts)
    pad = parts * size - nb
    if pad:
        batch = jax.tree.map(lambda x: jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])]), batch)
    return batch, nb, size


def rollout(
    sc: Scenario,
    dt: float | None = None,
    t_final: float | None = None,
    record: Sequence[str] = RECORD_FIELDS,
    limits: EffortLimits | None = None,
) -> Result:
    """Validate and run one closed loop (jitted; cached across calls with equal static parts).

    dt, t_final: override the scenario's step (s) and horizon (s); limits: M and the softness
    of the effort integrals (:class:`EffortLimits`, default 25 and 0.5).  Returns :class:`Result`.
    """
    sc = _prepare(sc, dt, t_final, batched=False)
    return _simulate_jit(sc, tuple(record), _checked_limits(limits, sc.x0.dtype))


def rollout_batch(
    batch: Scenario,
    dt: float | None = None,
    t_final: float | None = None,
    record: Sequence[str] = RECORD_FIELDS,
    limits: EffortLimits | None = None,
    tile: int | None = None,
    workers: int | None = None,
    shared: Sequence[str] = (),
) -> Result:
    """Validate once and run a stacked batch (:func:`jaxdsc.stack`) as batch-last scans.

    Every Result field gains the leading batch axis.  New values of the same shapes reuse the
    compiled program.  ``workers``: calls run at once from as many threads (:func:`map_threads`;
    None, the default: :func:`default_workers`, every core on a CPU); with more than one the batch is
    split into equal parts, at least ``workers`` of them and of at most ``THREAD_PART`` loops each.
    ``tile``: loops simulated together within a part (:func:`map_tiles`; None, the default: the
    whole part at once, which keeps the time per loop-step flat in B up to B = 16384 at least, see
    benchmarks/RESULTS.md "kernels"); a tile bounds the peak memory.  The numbers are the same for
    any ``workers`` and ``tile``: loops are independent.  ``shared``: fields every loop has alike,
    e.g. ``("reference", "params")`` for a sweep of designs on one plant (:func:`simulate_batch`;
    checked against the batch's values): computed once per step, the same numbers, 1.3× faster in
    that case (benchmarks/RESULTS.md "kernels").  It is part of the compiled program, so it is
    never inferred from the values: new values never compile anew.
    """
    if tile is not None and (isinstance(tile, bool) or not isinstance(tile, int) or tile < 1):
        raise ValueError(f"tile must be a positive int or None (got {tile!r})")
    workers = check_workers(workers)
    batch = _prepare(batch, dt, t_final, batched=True)
    shared = check_shared_values(batch, shared)
    limits = _checked_limits(limits, batch.x0.dtype)
    nb = int(batch.x0.shape[0])
    # with threads, parts of at most THREAD_PART loops: two threads on larger parts ran slower than one
    # (their working sets share the caches; benchmarks/RESULTS.md "cores")
    parts = 1 if workers == 1 else min(nb, max(workers, -(-nb // THREAD_PART)))
    run = functools.partial(_simulate_batch_jit, record=tuple(record), limits=limits, tile=tile, shared=shared)
    return map_parts(run, batch, parts, workers)


def _checked_limits(limits: EffortLimits | None, dtype: Any) -> EffortLimits:
    """``limits`` (default :class:`EffortLimits`) as arrays of ``dtype``; ValueError unless M is
    finite and >= 0 and the softness finite and > 0."""
    lim = EffortLimits() if limits is None else limits
    m, s = float(lim.v_limit), float(lim.v_soft)
    if not (np.isfinite(m) and m >= 0):
        raise ValueError(f"limits.v_limit must be a finite number >= 0 (got {m!r})")
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"limits.v_soft must be a finite number > 0 (got {s!r})")
    return EffortLimits(jnp.asarray(m, dtype), jnp.asarray(s, dtype))
