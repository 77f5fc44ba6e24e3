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

import functools
import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import _ops, delay, hysteresis, plants
from ._pytree import pytree_dataclass
from .controller import ControllerState
from .scenario import Scenario, SimConfig, as_float, batch_shape, history_length, validate

Array = jax.Array

TAPE_CHUNK = 500  # steps per recomputed segment of the tape reverse mode (see _tape_scan)

RECORD_FIELDS = (  # the default record: everything the paper's DSC has
    "t", "y", "yr", "z1", "x", "x_hat", "v", "phi", "c_hat", "beta1_hat", "eps1_hat",
    "theta_hat_norm", "z", "alpha", "omega_hat", "valid",
)
ALL_RECORD_FIELDS = RECORD_FIELDS + ("pid_integral",)  # every field a Result can hold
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


@pytree_dataclass
class SimState:
    """``lax.scan`` carry.  k: node index; dyn: states at node k; u, v_prev: hysteresis offset
    φ - c v and control at node k - 1; buf: (S, L) ring buffer; acc: integrals; diverged,
    t_diverged: divergence flag and the time it was raised (inf if never)."""

    k: Array
    dyn: Dyn
    u: Array
    v_prev: Array
    buf: Array
    acc: Integrals
    diverged: Array
    t_diverged: Array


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


def _delays(sc: Scenario, t: Array) -> Array:
    """All delays at time t (s): discrete then distributed, (S, *batch)."""
    return plants.delays(sc.plant, sc.params.coeffs, t, _batch(sc))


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


def _zero_integrals(dtype: Any, batch: tuple[int, ...]) -> Integrals:
    z = jnp.zeros(batch, dtype)
    # lse_v starts at a large finite negative number (exp of it is 0; -inf would NaN gradients)
    return Integrals(z, z, z, z, z, jnp.full(batch, -1e4, dtype), z, z, z)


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
    return SimState(
        k=jnp.zeros((), jnp.int32),
        dyn=dyn,
        u=u0,
        v_prev=v0,
        buf=buf,
        acc=_zero_integrals(dtype, b),
        diverged=jnp.zeros(b, bool),
        t_diverged=jnp.full(b, jnp.inf, dtype),
    )


def _derivative(
    sc: Scenario, a: Array, noise: Array | None, t: Array, loc: tuple[Array, Array, Array],
    node_sig: Array, dyn: Dyn, u_ref: Array, v_ref: Array,
) -> tuple[Dyn, tuple[Array, Any, Array]]:
    """d(dyn)/dt at one RK stage; also returns (v, aux, u_stage).  ``loc`` = (inside, w_in, past)
    of the stage's delayed reads (:func:`_read_stages`); ``noise``: this step's noise on y;
    ``a``: the controller's per-run constants (``controller.prepare``)."""
    plant, p = sc.plant, sc.params
    x, F = dyn.x, dyn.F
    sig = delay.combine(*loc, node_sig, _signals(sc, x, F))
    xd = sig[: plant.n_disc]
    integrals = F - sig[plant.n_disc :]  # ∫_{t-d}^{t} m = F(t) - F(t-d)
    y = x[0] if noise is None else x[0] + noise  # measured output
    v, aux = _control_at(sc, dyn, t, noise)
    cfg = sc.config
    u = hysteresis.segment(u_ref, v_ref, v, p.hysteresis, cfg.stroke_width)  # backlash update, S-2
    phi = hysteresis.output(u, v, p.hysteresis)
    d = Dyn(
        x=_lead(plants.rhs(plant, p, x, phi, xd, integrals), plant.n, _batch(sc)),  # eq. (1) / (74)
        F=_lead(plant.m(p.coeffs, x), plant.n_dist, _batch(sc)),
        ctrl=sc.controller.derivatives(sc, a, dyn.ctrl, aux, y, v),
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


def _axpy(a: Any, x: Dyn, y: Dyn) -> Dyn:
    return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)


def _stack_lead(tree: Any, nb: int) -> Array:
    """All values of a tree as one (N, *batch) array (batch axes last)."""
    return jnp.concatenate([_ops.flatten_lead(x, nb) for x in jax.tree.leaves(tree)])


def _all_finite(tree: Any, nb: int) -> Array:
    """Per trajectory (the last ``nb`` axes are batch axes): every value finite."""
    return _ops.all0(jnp.isfinite(_stack_lead(tree, nb)))


def _max_abs(tree: Any, nb: int) -> Array:
    """Per trajectory: the largest |value| over the tree."""
    return _ops.max0(jnp.abs(_stack_lead(tree, nb)))


def _node(sc: Scenario, safe: Dyn, dyn: Dyn, diverged: Array) -> tuple[Dyn, Array]:
    """The states a step starts from (``safe`` once diverged) and the node sample (S, *batch)
    it writes into the ring buffer."""
    dyn0 = jax.tree.map(lambda a_, b_: jnp.where(diverged, a_, b_), safe, dyn)
    return dyn0, _signals(sc, dyn0.x, dyn0.F)


def step(
    sc: Scenario, a: Array, safe: Dyn, v_limit: Array, s: SimState, buffer_vjp: bool = False,
    v_soft: Array | float = 0.5, remat: bool | None = None,
) -> SimState:
    """One RK4 step of the closed loop (pure).  ``a`` = 16 ς ε ||P||²; ``safe`` is a finite
    state substituted once diverged (so no inf/NaN is ever computed on a frozen trajectory);
    ``v_limit`` is M of the effort-penalty integral, ``v_soft`` the softness (v units) of the
    smooth peak ``Integrals.lse_v``; ``buffer_vjp`` uses the ring buffer's custom
    VJP (fast reverse mode, no forward mode); ``remat`` (default: ``buffer_vjp``) checkpoints
    the RK stages, so reverse mode keeps only the step's small inputs and recomputes them."""
    cfg = sc.config
    h = cfg.dt
    dtype = s.dyn.x.dtype
    k = s.k
    t = k.astype(dtype) * h
    dyn0, node_sig = _node(sc, safe, s.dyn, s.diverged)
    buf, locs = _read_stages(sc, s.buf, k, t, node_sig, buffer_vjp)
    advance = functools.partial(_advance, sc, a, (v_limit, v_soft))
    if buffer_vjp if remat is None else remat:
        # the buffer is out of this function: checkpointing it per step keeps only its small
        # inputs as residuals and recomputes the RK stages in the backward pass
        advance = jax.checkpoint(advance)  # type: ignore[assignment]
    noise = measurement_noise(sc, k)
    return advance(t, dyn0, node_sig, locs, noise, s.replace(buf=None)).replace(buf=buf)


def _advance(
    sc: Scenario, a: Array, limits: tuple[Array, Array], t: Array, dyn0: Dyn, node_sig: Array,
    locs: list[tuple[Array, Array, Array]], noise: Array | None, s: SimState,
) -> SimState:
    """The RK4 stages, ĉ projection, cost integrals and divergence check of :func:`step`, given
    the delayed reads (``s.buf`` is not used); ``limits`` = (v_limit, v_soft)."""
    cfg = sc.config
    v_limit, v_soft = limits
    h = cfg.dt
    k = s.k
    l0, lh, l1 = locs
    deriv = functools.partial(_derivative, sc, a, noise)
    k1, (v_k, _, u_k) = deriv(t, l0, node_sig, dyn0, s.u, s.v_prev)
    k2, _ = deriv(t + 0.5 * h, lh, node_sig, _axpy(0.5 * h, k1, dyn0), u_k, v_k)
    k3, _ = deriv(t + 0.5 * h, lh, node_sig, _axpy(0.5 * h, k2, dyn0), u_k, v_k)
    k4, _ = deriv(t + h, l1, node_sig, _axpy(h, k3, dyn0), u_k, v_k)
    new = jax.tree.map(
        lambda y0, a1, a2, a3, a4: y0 + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4), dyn0, k1, k2, k3, k4
    )
    new = new.replace(ctrl=sc.controller.project(sc, new.ctrl))  # e.g. the ĉ projection (S-8)
    # cost integrals at node k (left-point rule)
    z1 = dyn0.x[0] - sc.reference.value(t)  # true tracking error (the controller sees y + noise)
    late = t >= cfg.transient_time
    dv = v_k - s.v_prev
    acc = s.acc
    excess = jnp.maximum(jnp.abs(v_k) - v_limit, 0.0)
    acc_new = Integrals(
        iz1=acc.iz1 + h * z1 * z1,
        iz1_late=acc.iz1_late + jnp.where(late, h * z1 * z1, 0.0),
        iv2=acc.iv2 + h * v_k * v_k,
        idv2=acc.idv2 + dv * dv / h,
        ipen=acc.ipen + h * excess * excess,
        lse_v=jnp.logaddexp(acc.lse_v, jnp.abs(v_k) / v_soft),
        max_z1_late=jnp.where(late, jnp.maximum(acc.max_z1_late, jnp.abs(z1)), acc.max_z1_late),
        max_v=jnp.maximum(acc.max_v, jnp.abs(v_k)),
        max_v_late=jnp.where(late, jnp.maximum(acc.max_v_late, jnp.abs(v_k)), acc.max_v_late),
    )
    bound = cfg.divergence_bound
    nb = s.diverged.ndim
    bad = (
        ~_all_finite(new, nb)
        | ~jnp.isfinite(v_k)
        | (_max_abs(new, nb) > bound)
        | (jnp.abs(v_k) > bound)
        | sc.controller.invalid(new.ctrl)
    )
    now = bad & ~s.diverged
    frozen = s.diverged | bad
    keep = functools.partial(jnp.where, frozen)
    return SimState(
        k=k + 1,
        dyn=jax.tree.map(keep, s.dyn, new),
        u=keep(s.u, u_k),
        v_prev=keep(s.v_prev, v_k),
        buf=None,
        acc=jax.tree.map(keep, acc, acc_new),
        diverged=frozen,
        t_diverged=jnp.where(now, t + h, s.t_diverged),
    )


def _observe(sc: Scenario, s: SimState, fields: Sequence[str]) -> dict[str, Array]:
    """Node outputs at the carry's node k (the record of one grid point)."""
    dtype = s.dyn.x.dtype
    t = s.k.astype(dtype) * sc.config.dt
    dyn = s.dyn
    v, aux = _control_at(sc, dyn, t, measurement_noise(sc, s.k))
    u = hysteresis.segment(s.u, s.v_prev, v, sc.params.hysteresis, sc.config.stroke_width)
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
    out = {}
    for f in fields:
        val = allf[f]
        if f not in ("t", "valid"):
            val = jnp.nan_to_num(val, nan=0.0, posinf=_bound(sc), neginf=-_bound(sc))
        out[f] = val
    return out


def _bound(sc: Scenario) -> float:
    return float(sc.config.divergence_bound)


def simulate(
    sc: Scenario,
    record: Sequence[str] | None = RECORD_FIELDS,
    v_limit: float | Array = 25.0,
    checkpoint: bool | str = False,
    levels: int = 3,
    v_soft: float | Array = 0.5,
    chunk: int = TAPE_CHUNK,
) -> Result:
    """Run one closed loop (un-batched, pure, traceable: use under jit/vmap/grad).

    record:     names of the fields to record every ``config.stride`` steps (see ``Result``);
                ``None`` or ``()`` records nothing (cheapest; for costs and gradients).
    v_limit:    M of the effort penalty integral (traced).
    v_soft:     softness s (v units, traced) of the smooth peak ``Integrals.lse_v``.
    checkpoint: how reverse mode stores the trajectory (False: plain autodiff, O(T) buffers).
                With nothing recorded: ``True`` or ``"tape"`` keeps a tape of the node samples
                and the small carry every ``chunk`` steps (one recomputation; memory ≈ T × S +
                chunk × per-step residuals; the default of the gradient path, see
                :func:`_tape_scan`); ``"nested"`` runs the steps as a ``levels``-deep nest of
                checkpointed scans (memory ≈ levels · T^(1/levels) buffer-sized carries,
                ``levels`` recomputations).  With records, each record interval is checkpointed.
    levels:     nesting depth of ``checkpoint="nested"`` (default 3).
    chunk:      steps per recomputed segment of ``checkpoint="tape"``.

    ``sc`` must already be validated (see :func:`rollout`).  Shapes: see :class:`Result`.
    """
    return _run(sc, sc.controller.prepare(sc.gains), record, v_limit, checkpoint, levels, v_soft, chunk)


def to_batch_last(batch: Scenario) -> Scenario:
    """Move the leading batch axis of every leaf of a stacked scenario to the end."""
    return jax.tree.map(lambda x: jnp.moveaxis(jnp.asarray(x), 0, -1), batch)


def simulate_batch(
    batch: Scenario,
    record: Sequence[str] | None = RECORD_FIELDS,
    v_limit: float | Array = 25.0,
    checkpoint: bool | str = False,
    levels: int = 3,
    v_soft: float | Array = 0.5,
    chunk: int = TAPE_CHUNK,
) -> Result:
    """Run a stacked batch (leading axis B, see :func:`jaxdsc.stack`) as one scan.

    Numerically the same as ``jax.vmap(simulate)`` but internally *batch-last*: every per-trajectory
    quantity is a contiguous (B,) vector and component axes lead, which XLA fuses into far fewer,
    larger loops than the vmapped batch-first layout.  Result fields have the leading batch axis.
    """
    a = jax.vmap(batch.controller.prepare)(batch.gains)
    res = _run(to_batch_last(batch), a, record, v_limit, checkpoint, levels, v_soft, chunk)
    # records are (R, ..., B) -> (B, R, ...); per-trajectory fields are already (B,)
    return jax.tree.map(lambda x: jnp.moveaxis(x, -1, 0) if x.ndim >= 2 else x, res)


def _run(
    sc: Scenario,
    a: Array,
    record: Sequence[str] | None,
    v_limit: float | Array,
    checkpoint: bool | str,
    levels: int,
    v_soft: float | Array = 0.5,
    chunk: int = TAPE_CHUNK,
) -> Result:
    cfg: SimConfig = sc.config
    if checkpoint not in (False, True, "tape", "nested"):
        raise ValueError(f"checkpoint must be False, True, 'tape' or 'nested' (got {checkpoint!r})")
    bad = set(record or ()) - set(ALL_RECORD_FIELDS)
    if bad:
        raise ValueError(f"unknown record field(s) {sorted(bad)}; allowed: {list(ALL_RECORD_FIELDS)}")
    have = set(LOOP_FIELDS) | set(sc.controller.record_fields)
    fields = tuple(f for f in record or () if f in have)  # the others stay None
    s0 = init_state(sc)
    safe = s0.dyn
    v_limit = jnp.asarray(v_limit, sc.x0.dtype)
    v_soft = jnp.asarray(v_soft, sc.x0.dtype)
    body = functools.partial(step, sc, a, safe, v_limit, buffer_vjp=checkpoint, v_soft=v_soft)

    def inner(s: SimState, _: None) -> tuple[SimState, None]:
        return body(s), None

    def interval(s: SimState, _: None) -> tuple[SimState, dict[str, Array]]:
        s, _ = jax.lax.scan(inner, s, None, length=cfg.stride)
        return s, _observe(sc, s, fields)

    if checkpoint and not fields:
        if checkpoint == "nested":
            s_final = _nested_scan(body, s0, cfg.steps, levels)
        else:
            s_final = _tape_scan(sc, a, (v_limit, v_soft), chunk)
        return Result(diverged=s_final.diverged, t_diverged=s_final.t_diverged, integrals=s_final.acc)
    if checkpoint:
        interval = jax.checkpoint(interval)  # type: ignore[assignment]
    n_int = cfg.steps // cfg.stride
    s_final, recs = jax.lax.scan(interval, s0, None, length=n_int)
    rec0 = _observe(sc, s0, fields)
    recs = jax.tree.map(lambda r0, r: jnp.concatenate([r0[None], r], axis=0), rec0, recs)
    return Result(diverged=s_final.diverged, t_diverged=s_final.t_diverged, integrals=s_final.acc, **recs)


def _nested_scan(f: Any, s: SimState, steps: int, levels: int) -> SimState:
    """Apply ``f`` ``steps`` times as a ``levels``-deep nest of checkpointed scans."""
    if steps <= 0:
        return s
    if levels <= 1 or steps <= 64:
        return jax.lax.scan(lambda c, _: (f(c), None), s, None, length=steps)[0]
    m = int(math.ceil(steps ** (1.0 / levels)))
    inner = steps // m
    rem = steps - m * inner
    inner_fn = jax.checkpoint(lambda c: _nested_scan(f, c, inner, levels - 1))
    s = jax.lax.scan(lambda c, _: (inner_fn(c), None), s, None, length=m)[0]
    return _nested_scan(f, s, rem, levels - 1)


# ----------------------------------------------------------------------------------------------
# reverse mode with a tape of node samples
# ----------------------------------------------------------------------------------------------


def _buffer_at(buf0: Array, tape: Array, k0: Array) -> Array:
    """The ring buffer at the start of step ``k0`` (before its write), rebuilt from the initial
    buffer ``buf0`` (S, L, *batch) and the tape (T, S, *batch) of the node samples that steps
    0 .. T-1 wrote: column c holds the latest node n < k0 with n = c (mod L), or its initial
    value when no step has written it yet."""
    length = buf0.shape[1]
    n = k0 - 1 - jnp.remainder(k0 - 1 - jnp.arange(length), length)  # (L,)
    vals = jnp.moveaxis(jnp.take(tape, jnp.maximum(n, 0), axis=0), 0, 1)  # (S, L, *batch)
    have = (n >= 0).reshape((1, length) + (1,) * (buf0.ndim - 2))
    return jnp.where(have, vals, buf0)


def _float_part(s: SimState) -> tuple:
    """The differentiable fields of a carry (everything but k, diverged and buf)."""
    return (s.dyn, s.u, s.v_prev, s.acc, s.t_diverged)


def _with_float(fp: tuple, k: Array, diverged: Array, buf: Array | None) -> SimState:
    dyn, u, v_prev, acc, t_div = fp
    return SimState(k=k, dyn=dyn, u=u, v_prev=v_prev, buf=buf, acc=acc, diverged=diverged, t_diverged=t_div)


def _segment_length(steps: int, chunk: int) -> int:
    """``chunk`` (clipped to [1, steps]), lowered to a divisor of ``steps`` if one lies in
    [chunk/2, chunk]: without a shorter tail segment the step is compiled into fewer loops."""
    chunk = max(1, min(int(chunk), steps))
    for d in range(chunk, (chunk + 1) // 2 - 1, -1):
        if d > 0 and steps % d == 0:
            return d
    return chunk


def _tape_scan(sc: Scenario, a: Array, limits: tuple[Array, Array], chunk: int) -> SimState:
    """The carry (``buf=None``) after ``config.steps`` steps, with a reverse-mode rule that
    needs no buffer-sized checkpoints.

    The carry is ~40 numbers per trajectory plus the ring buffer (S × L, 22,412 numbers in the
    example at the default step), so checkpointing carries means checkpointing buffers.  Every
    buffer the step ever holds is, however, a window of the node samples written so far.  The
    forward pass of the gradient therefore keeps a *tape* of those samples (T × S per
    trajectory, written in place by the scan) and the small carry every ``chunk`` steps.  The
    backward pass walks the chunks in reverse: it rebuilds the chunk's starting buffer from the
    tape (:func:`_buffer_at`), recomputes the chunk with its residuals (the ring buffer's custom
    VJP, no per-step rematerialisation) and pulls the cotangents of the carry, of the
    buffer and of the scenario back through it.  Cost: one forward pass, one recomputation and
    one backward pass; memory: tape + chunk × per-step residuals, independent of L.
    """
    steps = sc.config.steps
    chunk = _segment_length(steps, chunk)
    n_full, rem = divmod(steps, chunk)
    p = (sc, a, limits)
    for leaf in jax.tree.leaves(p):
        if not jnp.issubdtype(jnp.result_type(leaf), jnp.inexact):
            raise ValueError(f"tape reverse mode needs a floating-point scenario (got a {jnp.result_type(leaf)} leaf)")

    def parts(p_: tuple, grad: bool) -> tuple[Scenario, SimState, Any]:
        sc_, a_, (vl, vs) = p_
        s0 = init_state(sc_)
        return sc_, s0, functools.partial(step, sc_, a_, s0.dyn, vl, v_soft=vs, buffer_vjp=grad, remat=False)

    def scan_n(body: Any, s: SimState, n: int) -> SimState:
        return jax.lax.scan(lambda c, _: (body(c), None), s, None, length=n)[0]

    @jax.custom_vjp
    def run(p_: tuple) -> SimState:
        _, s0, body = parts(p_, False)
        return scan_n(body, s0, steps).replace(buf=None)

    def run_fwd(p_: tuple) -> tuple[SimState, tuple]:
        sc_, s0, body = parts(p_, False)

        def one(s: SimState, _: None) -> tuple[SimState, Array]:
            return body(s), _node(sc_, s0.dyn, s.dyn, s.diverged)[1]

        def block(s: SimState, _: None) -> tuple[SimState, tuple[SimState, Array]]:
            s_next, sig = jax.lax.scan(one, s, None, length=chunk)
            return s_next, (s.replace(buf=None), sig)

        s, (starts, sig) = jax.lax.scan(block, s0, None, length=n_full)
        tail = s.replace(buf=None)
        s, sig_tail = jax.lax.scan(one, s, None, length=rem)
        tape = jnp.concatenate([sig.reshape((n_full * chunk,) + sig.shape[2:]), sig_tail])
        return s.replace(buf=None), (p_, starts, tail, tape)

    def run_bwd(res: tuple, ct: SimState) -> tuple[tuple]:
        p_, starts, tail, tape = res
        buf0 = init_state(p_[0]).buf

        def pull(n: int, start: SimState, k0: Array, cts: tuple) -> tuple:
            def seg(q: tuple, fp: tuple, buf: Array) -> tuple[tuple, Array]:
                _, _, body = parts(q, True)
                s = scan_n(body, _with_float(fp, start.k, start.diverged, buf), n)
                return _float_part(s), s.buf

            _, vjp = jax.vjp(seg, p_, _float_part(start), _buffer_at(buf0, tape, k0))
            return vjp(cts)

        add = functools.partial(jax.tree.map, jnp.add)
        d_p = jax.tree.map(jnp.zeros_like, p_)
        cts = (_float_part(ct), jnp.zeros_like(buf0))
        if rem:
            d, *cts = pull(rem, tail, jnp.asarray(n_full * chunk), cts)
            d_p = add(d_p, d)

        def back(carry: tuple, xs: tuple) -> tuple[tuple, None]:
            d_p_, cts_ = carry
            j, start = xs
            d, *cts_ = pull(chunk, start, j * chunk, tuple(cts_))
            return (add(d_p_, d), tuple(cts_)), None

        (d_p, cts), _ = jax.lax.scan(back, (d_p, tuple(cts)), (jnp.arange(n_full), starts), reverse=True)

        def first(q: tuple) -> tuple[tuple, Array]:
            s0 = init_state(q[0])
            return _float_part(s0), s0.buf

        _, vjp0 = jax.vjp(first, p_)
        (d0,) = vjp0(tuple(cts))
        return (add(d_p, d0),)

    run.defvjp(run_fwd, run_bwd)
    return run(p)


def simulate_batch_jvp(
    batch: Scenario, dgains: Any, v_limit: float | Array = 25.0, v_soft: float | Array = 0.5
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
    limits = (jnp.asarray(v_limit, dtype), jnp.asarray(v_soft, dtype))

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
        s0 = init_state(sc.replace(gains=last(g)))
        # aux: k, flags and the buffer (the history does not depend on the gains)
        return (last(g), jax.vmap(sc.controller.prepare)(g), s0.dyn, (s0.dyn, s0.u, s0.v_prev, s0.acc)), s0

    (gl, a, safe, fl), (dgl, da, dsafe, dfl), s0 = along(setup, (batch.gains,), (dgains,), has_aux=True)
    n_dir = jax.tree.leaves(dgains)[0].shape[0]
    aug = jnp.concatenate([s0.buf[None], jnp.zeros((n_dir,) + s0.buf.shape, dtype)])
    length = s0.buf.shape[1]

    def body(carry: tuple, _: None) -> tuple:
        (k, diverged, t_div), fl, dfl, aug = carry
        t = k.astype(dtype) * h

        def pre(safe_: Dyn, fl_: tuple) -> tuple[Dyn, Array]:
            return _node(sc, safe_, fl_[0], diverged)

        (dyn0, node), (ddyn0, dnode) = along(pre, (safe, fl), (dsafe, dfl))
        locs, j, w = _stage_positions(sc, k, t, length)
        # value and tangents of the buffered signals in one buffer: write node k, then read
        aug, past = jax.vmap(delay.write_gather_ad, in_axes=(0, None, 0, None, None))(
            aug, k, jnp.concatenate([node[None], dnode]), j, w)
        noise = measurement_noise(sc, k)

        def post(gl_: Any, a_: Array, dyn0_: Dyn, node_: Array, past_: Array, fl_: tuple) -> tuple:
            st = SimState(k=k, dyn=fl_[0], u=fl_[1], v_prev=fl_[2], buf=None, acc=fl_[3], diverged=diverged,
                          t_diverged=t_div)
            lc = [(lc_[0], lc_[1], past_[i]) for i, lc_ in enumerate(locs)]
            new = _advance(sc.replace(gains=gl_), a_, limits, t, dyn0_, node_, lc, noise, st)
            return (new.dyn, new.u, new.v_prev, new.acc), (new.k, new.diverged, new.t_diverged)

        fl, dfl, flags = along(post, (gl, a, dyn0, node, past[0], fl), (dgl, da, ddyn0, dnode, past[1:], dfl),
                               has_aux=True)
        return (flags, fl, dfl, aug), None

    carry = ((s0.k, s0.diverged, s0.t_diverged), fl, dfl, aug)
    ((_, diverged, t_div), fl, dfl, _), _ = jax.lax.scan(body, carry, None, length=cfg.steps)
    return Result(diverged=diverged, t_diverged=t_div, integrals=fl[3]), dfl[3]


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
def _simulate_jit(sc: Scenario, record: tuple[str, ...], v_limit: Array, v_soft: Array) -> Result:
    return simulate(sc, record, v_limit, v_soft=v_soft)


@functools.partial(jax.jit, static_argnames=("record",))
def _simulate_batch_jit(sc: Scenario, record: tuple[str, ...], v_limit: Array, v_soft: Array) -> Result:
    return simulate_batch(sc, record, v_limit, v_soft=v_soft)


def rollout(
    sc: Scenario,
    dt: float | None = None,
    t_final: float | None = None,
    record: Sequence[str] = RECORD_FIELDS,
    v_limit: float = 25.0,
    v_soft: float = 0.5,
) -> Result:
    """Validate and run one closed loop (jitted; cached across calls with equal static parts).

    dt, t_final: override the scenario's step (s) and horizon (s); v_limit, v_soft: M and the
    softness of the effort integrals (see :class:`Integrals`).  Returns :class:`Result`.
    """
    sc = _prepare(sc, dt, t_final, batched=False)
    dtype = sc.x0.dtype
    return _simulate_jit(sc, tuple(record), jnp.asarray(v_limit, dtype), jnp.asarray(v_soft, dtype))


def rollout_batch(
    batch: Scenario,
    dt: float | None = None,
    t_final: float | None = None,
    record: Sequence[str] = RECORD_FIELDS,
    v_limit: float = 25.0,
    v_soft: float = 0.5,
) -> Result:
    """Validate once and run a stacked batch (:func:`jaxdsc.stack`) in one vmapped, jitted scan.

    Every Result field gains the leading batch axis.  New values of the same shapes reuse the
    compiled program.
    """
    batch = _prepare(batch, dt, t_final, batched=True)
    dtype = batch.x0.dtype
    return _simulate_batch_jit(batch, tuple(record), jnp.asarray(v_limit, dtype), jnp.asarray(v_soft, dtype))
