"""Gradient-based tuning of the design gains (optax), over batches of perturbed closed loops.

* :func:`tracking_cost` — differentiable cost of one closed loop from the scan's integrals.
* :class:`GainSpace` — an unconstrained parametrisation of the selected gains (log-space,
  squashed into user bounds) and the map back to :class:`~jaxdsc.controller.Gains`.
* :func:`batch_value_and_grad` — per-sample value and gradient (reverse mode through a tape
  of node samples, or forward mode), diverged samples masked so one bad sample never NaNs a batch.
* :func:`optimize` — Adam + clipping + cosine schedule + early stopping, resumable.
* :func:`random_search` — derivative-free baseline with the same simulation budget.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from . import sim
from ._pytree import pytree_dataclass
from .controller import Gains
from .scenario import Scenario, SimConfig, as_float, broadcast

Array = jax.Array


@pytree_dataclass
class CostWeights:
    """Weights and reference scales of :func:`tracking_cost` (all traced scalars).

    J = w_track  <z_1²>/z_ref²  +  w_late <z_1²>_{t >= transient}/z_ref²
      + w_effort <v²>/v_ref²     +  w_chatter <v̇²>/vdot_ref²
      + w_sat <max(|v| - M, 0)²> (in v units²)
      + w_peak max(peak_s|v| - M, 0)²   (in v units²)
    where peak_s|v| = s log Σ_k exp(|v_k| / s) is a smooth maximum of |v| over the step grid
    (an upper bound, above max |v| by at most s log(steps); s = ``v_soft``): the sat integral
    barely sees a peak lasting a few steps (the start-up v(0), set by the initial error), this
    term prices the peak itself, so tuning can keep max |v| <= M (Assumption 4).  <·> is the
    time average over the horizon (or the late window).  Defaults are scaled so each term but
    the peak is O(1) for the paper's gains (whose start-up peak of 45 on the nominal plant costs
    about 4000; w_peak = 10 makes staying under M worth more than any other term):
    z_ref = 0.006 (RMS z_1 of the paper, S-12), v_ref = 10, vdot_ref = 400 1/s (the paper's
    ≈10 Hz chatter), M = 25 (Fig. 3, Assumption 4), s = 0.5.
    """

    track: Array = 1.0
    late: Array = 0.0
    effort: Array = 0.1
    chatter: Array = 1.0
    sat: Array = 1.0
    peak: Array = 10.0
    z_ref: Array = 0.006
    v_ref: Array = 10.0
    vdot_ref: Array = 400.0
    v_limit: Array = 25.0
    v_soft: Array = 0.5
    diverged_cost: Array = 1e3


def cost_terms(res: sim.Result, w: CostWeights, t_final: float, transient: float) -> dict[str, Array]:
    """The weighted terms of J from a Result's integrals (see :class:`CostWeights`)."""
    it = res.integrals
    T = t_final
    return {
        "track": w.track * it.iz1 / (T * w.z_ref**2),
        "late": w.late * it.iz1_late / ((T - transient) * w.z_ref**2),
        "effort": w.effort * it.iv2 / (T * w.v_ref**2),
        "chatter": w.chatter * it.idv2 / (T * w.vdot_ref**2),
        "sat": w.sat * it.ipen / T,
        "peak": w.peak * jnp.square(jnp.maximum(w.v_soft * it.lse_v - w.v_limit, 0.0)),
    }


def tracking_cost(
    sc: Scenario,
    gains: Gains | None = None,
    weights: CostWeights | None = None,
    checkpoint: bool | str = True,
) -> tuple[Array, dict[str, Array]]:
    """Cost J of one closed loop (pure; use under jit/grad/vmap).  Returns (J, aux) with the
    terms, ``diverged`` and ``rms_z1``.  A diverged loop costs ``diverged_cost`` (finite,
    constant: its gradient is zero) — see :func:`batch_value_and_grad` for the masking.
    ``checkpoint``: the reverse-mode scheme (see :func:`jaxdsc.sim.simulate`)."""
    w = weights if weights is not None else CostWeights()
    w = as_float(w)
    if gains is not None:
        sc = sc.replace(gains=gains)
    res = sim.simulate(sc, record=(), v_limit=w.v_limit, checkpoint=checkpoint, v_soft=w.v_soft)
    return _cost(res, w, sc.config)


def batch_tracking_cost(
    batch: Scenario,
    gains: Gains | None = None,
    weights: CostWeights | None = None,
    checkpoint: bool | str = True,
    levels: int = 3,
    chunk: int = sim.TAPE_CHUNK,
) -> tuple[Array, dict[str, Array]]:
    """:func:`tracking_cost` of every closed loop of a stacked batch (leading axis B) in one
    batch-last scan (:func:`jaxdsc.sim.simulate_batch`): the same numbers as
    ``jax.vmap(tracking_cost)``, faster, and with reverse mode through the ring buffer's custom
    VJP.  ``gains``: stacked (B, ...) gains or None (the batch's own); ``checkpoint``, ``levels``,
    ``chunk``: the reverse-mode scheme (see :func:`jaxdsc.sim.simulate`).  Returns (J (B,), aux)."""
    w = as_float(weights if weights is not None else CostWeights())
    if gains is not None:
        batch = batch.replace(gains=gains)
    res = sim.simulate_batch(batch, record=(), v_limit=w.v_limit, checkpoint=checkpoint, levels=levels,
                               v_soft=w.v_soft, chunk=chunk)
    return _cost(res, w, batch.config)


def _cost(res: sim.Result, w: CostWeights, cfg: SimConfig) -> tuple[Array, dict[str, Array]]:
    """J and its aux from a Result's integrals (elementwise: one loop or a batch)."""
    terms = cost_terms(res, w, cfg.t_final, cfg.transient_time)
    j = sum(terms.values())
    bad = res.diverged | ~jnp.isfinite(j)
    j = jnp.where(bad, w.diverged_cost, j)
    aux = dict(terms, diverged=bad, rms_z1=jnp.sqrt(res.integrals.iz1 / cfg.t_final),
               max_v=res.integrals.max_v)
    return j, aux


# ----------------------------------------------------------------------------------------------
# parametrisation
# ----------------------------------------------------------------------------------------------

DEFAULT_BOUNDS: dict[str, tuple[float, float]] = {
    "lam": (1.0, 1000.0),
    "tau": (1e-3, 2.0),
    "gamma": (1e-3, 100.0),
    "sigma_theta": (1e-3, 10.0),
    "sigma_omega": (1e-3, 10.0),
    "sigma_beta": (1e-3, 10.0),
    "sigma_c": (1e-3, 10.0),
    "sigma_eps": (1e-3, 10.0),
    "kappa": (1e-3, 10.0),
    "ell": (1e-2, 10.0),
    "varsigma": (1e-6, 1.0),
    "K": (0.1, 100.0),
    # floor of the ĉ projection (S-8): v = N/ĉ is at most |N|/ĉ_min, so ĉ_min bounds the start-up
    # peak of v.  Its upper bound must stay <= ĉ(0) (5 in yue2017); :func:`optimize` checks it.
    "c_min": (0.05, 2.5),
}
DEFAULT_TUNED = ("lam", "tau", "gamma", "sigma_theta", "sigma_beta", "sigma_c", "sigma_eps")


@dataclasses.dataclass(frozen=True)
class GainSpace:
    """Unconstrained coordinates u for the named positive gains:

        g = exp(log lo + (log hi - log lo) sigmoid(u)),

    so every g stays strictly inside (lo, hi) and the map is smooth.  ``names``: fields of
    :class:`Gains` to tune; ``bounds``: {name: (lo, hi)} (defaults: ``DEFAULT_BOUNDS``)."""

    names: tuple[str, ...] = DEFAULT_TUNED
    bounds: tuple[tuple[str, float, float], ...] = ()

    def __post_init__(self) -> None:
        allowed = set(DEFAULT_BOUNDS)
        for nme in self.names:
            if nme not in allowed:
                raise ValueError(f"cannot tune gain {nme!r}; tunable: {sorted(allowed)}")
        for nme, lo, hi in self.bounds:
            if nme not in allowed:
                raise ValueError(f"bounds for unknown gain {nme!r}")
            if not (0 < lo < hi and math.isfinite(hi)):
                raise ValueError(f"bounds for {nme!r} must satisfy 0 < lo < hi < inf (got {lo}, {hi})")

    def bound(self, name: str) -> tuple[float, float]:
        for nme, lo, hi in self.bounds:
            if nme == name:
                return lo, hi
        return DEFAULT_BOUNDS[name]

    def to_unconstrained(self, gains: Gains) -> dict[str, Array]:
        out = {}
        for nme in self.names:
            lo, hi = self.bound(nme)
            g = jnp.asarray(getattr(gains, nme))
            if np.any(np.asarray(g) <= lo) or np.any(np.asarray(g) >= hi):
                raise ValueError(f"gain {nme} = {np.asarray(g)} is outside its tuning bounds ({lo}, {hi})")
            s = (jnp.log(g) - math.log(lo)) / (math.log(hi) - math.log(lo))
            out[nme] = jnp.log(s) - jnp.log1p(-s)  # logit
        return out

    def to_gains(self, u: Mapping[str, Array], base: Gains) -> Gains:
        changes = {}
        for nme in self.names:
            lo, hi = self.bound(nme)
            changes[nme] = jnp.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * jax.nn.sigmoid(u[nme]))
        return base.replace(**changes)

    def check(self, batch: Scenario) -> None:
        """Raise ValueError if a gain inside its bounds could break ``batch``'s invariants:
        ĉ_min's upper bound must not exceed ĉ(0) (the projection starts inside [ĉ_min, ∞))."""
        if "c_min" in self.names and batch.config.projection:
            hi = self.bound("c_min")[1]
            c0 = float(np.min(np.asarray(batch.init.c0)))
            if hi > c0:
                raise ValueError(f"bounds for 'c_min': upper bound {hi} exceeds the scenario's ĉ(0) = {c0} "
                                 f"(init.c0); allowed: hi <= {c0}")


# ----------------------------------------------------------------------------------------------
# gradients over a batch
# ----------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=32)
def batch_value_and_grad(
    space: GainSpace,
    mode: str = "reverse",
    objective: str = "mean",
    micro_batch: int | None = None,
    levels: int = 3,
    scheme: str = "tape",
    chunk: int = sim.TAPE_CHUNK,
) -> Callable[[dict[str, Array], Scenario, CostWeights], tuple[Array, dict[str, Array], dict[str, Array]]]:
    """A jitted ``f(u, batch, weights) -> (mean J, mean grad wrt u, per-sample aux)``.

    Each sample's value and gradient is computed on its own (vmap of value_and_grad), and a
    diverged or non-finite sample contributes its constant cost and a zero gradient.
    mode: 'reverse' (through the ring buffer's custom VJP; time checkpointing by ``scheme``) or 'forward'
    (one batch-last pass carrying one tangent per scalar gain: memory flat in the horizon, time
    ~ proportional to the number of tuned scalars; for a few gains).
    objective: 'mean' — the gradient of mean J; 'log' — the gradient of mean log J (each
    sample's gradient divided by its J), which keeps one badly-behaved plant whose J is 100×
    the others' from dictating the step.  The returned value is mean J either way.
    micro_batch: evaluate the batch in sequential slices of this many samples (gradient
    accumulation): peak memory is that of one slice, the result is the same.  None: all at once.
    scheme: how reverse mode stores the trajectory: 'tape' (default; a tape of the node samples
    and the small carry every ``chunk`` steps, one recomputation, memory ~ T × S + chunk
    steps of residuals per sample) or 'nested' (``levels``-deep nested checkpointing, memory
    ~ levels T^(1/levels) buffer-sized carries per sample, ``levels`` recomputations).  See
    :func:`jaxdsc.sim.simulate`.
    """
    if scheme not in ("tape", "nested"):
        raise ValueError(f"scheme must be 'tape' or 'nested' (got {scheme!r})")
    if mode not in ("reverse", "forward"):
        raise ValueError(f"mode must be 'reverse' or 'forward' (got {mode!r})")
    if objective not in ("mean", "log"):
        raise ValueError(f"objective must be 'mean' or 'log' (got {objective!r})")
    if micro_batch is not None and micro_batch < 1:
        raise ValueError(f"micro_batch must be a positive int or None (got {micro_batch!r})")

    def per_sample(u: dict[str, Array], batch: Scenario, w: CostWeights) -> tuple[Array, dict, dict]:
        """(J (B,), aux, per-sample gradients (B, ...)) of one (micro-)batch."""
        if mode == "reverse":
            # batch-last scan; each sample gets its own copy of u, so d(sum J)/d(u_b) = dJ_b/du
            nb = batch.x0.shape[0]
            ub = broadcast(u, nb)

            def total(ub: dict[str, Array]) -> tuple[Array, tuple[Array, dict]]:
                g = jax.vmap(space.to_gains)(ub, batch.gains)
                j, aux = batch_tracking_cost(batch, g, w, checkpoint=scheme, levels=levels, chunk=chunk)
                return jnp.sum(j), (j, aux)

            grad, (j, aux) = jax.grad(total, has_aux=True)(ub)
            return j, aux, grad

        # forward mode: one batch-last pass carrying one tangent per scalar of u
        # (sim.simulate_batch_jvp).  The direction e_p perturbs every sample's own copy of u, so the
        # output tangent is dJ_b/du_p for all b together.
        nb = batch.x0.shape[0]
        flat, unravel = jax.flatten_util.ravel_pytree(u)
        fb = jnp.broadcast_to(flat, (nb,) + flat.shape)

        def gains_of(fb: Array) -> Gains:
            return jax.vmap(lambda f, g0: space.to_gains(unravel(f), g0))(fb, batch.gains)

        eye = jnp.eye(flat.shape[0], dtype=flat.dtype)
        g, dg = jax.vmap(lambda e: jax.jvp(gains_of, (fb,), (jnp.broadcast_to(e, fb.shape),)),
                         out_axes=(None, 0))(eye)
        res, dint = sim.simulate_batch_jvp(batch.replace(gains=g), dg, w.v_limit, w.v_soft)
        j, aux = _cost(res, w, batch.config)
        dj = jax.vmap(lambda d: jax.jvp(lambda it: _cost(res.replace(integrals=it), w, batch.config)[0],
                                        (res.integrals,), (d,))[1])(dint)  # (P, B)
        grad = jax.vmap(unravel)(dj.T)
        return j, aux, grad

    def f(u: dict[str, Array], batch: Scenario, w: CostWeights) -> tuple[Array, dict[str, Array], dict[str, Array]]:
        j, aux, grad = _micro_batched(functools.partial(per_sample, u, w=w), batch, micro_batch)
        bad = aux["diverged"]
        grad = jax.tree.map(
            lambda gr: jnp.where(
                (bad | ~jnp.all(jnp.isfinite(gr), axis=tuple(range(1, gr.ndim))))[(...,) + (None,) * (gr.ndim - 1)],
                0.0, gr),
            grad,
        )
        if objective == "log":
            grad = jax.tree.map(lambda gr: gr / j[(...,) + (None,) * (gr.ndim - 1)], grad)
        return jnp.mean(j), jax.tree.map(lambda gr: jnp.mean(gr, axis=0), grad), dict(aux, cost=j)

    return jax.jit(f)


def _micro_batched(fn: Callable[[Scenario], Any], batch: Scenario, micro_batch: int | None) -> Any:
    """``fn(batch)`` (outputs with leading axis B) computed in sequential slices of ``micro_batch``
    samples by ``lax.map`` (the last slice padded with copies of sample 0, then dropped)."""
    nb = batch.x0.shape[0]
    if micro_batch is None or micro_batch >= nb:
        return fn(batch)
    n_chunks = -(-nb // micro_batch)
    pad = n_chunks * micro_batch - nb
    chunks = jax.tree.map(
        lambda x: jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])]).reshape(
            (n_chunks, micro_batch) + x.shape[1:]),
        batch,
    )
    out = jax.lax.map(fn, chunks)
    return jax.tree.map(lambda x: x.reshape((n_chunks * micro_batch,) + x.shape[2:])[:nb], out)


@functools.lru_cache(maxsize=32)
def batch_cost(space: GainSpace) -> Callable[[dict[str, Array], Scenario, CostWeights], tuple[Array, dict]]:
    """Jitted ``f(u, batch, weights) -> (mean J, per-sample aux)`` (no gradient)."""

    def f(u: dict[str, Array], batch: Scenario, w: CostWeights) -> tuple[Array, dict[str, Array]]:
        g = jax.vmap(space.to_gains, in_axes=(None, 0))(u, batch.gains)
        j, aux = batch_tracking_cost(batch, g, w, checkpoint=False)
        return jnp.mean(j), dict(aux, cost=j)

    return jax.jit(f)


# ----------------------------------------------------------------------------------------------
# the optimiser loop
# ----------------------------------------------------------------------------------------------


class TuneState(NamedTuple):
    """Everything needed to resume: iteration, parameters, optimiser state, best so far, history."""

    it: int
    u: dict[str, Array]
    opt_state: Any
    best_u: dict[str, Array]
    best_cost: float
    stale: int
    history: list[dict[str, float]]


def make_optimizer(lr: float = 0.1, iters: int = 100, clip: float = 1.0) -> optax.GradientTransformation:
    """Adam with global-norm clipping and a warmup-cosine learning-rate schedule.

    ``iters`` is the schedule length (warmup over the first 10 %, from lr/10, then cosine decay
    to lr/20); keep it fixed across a resumed run so the iterates match an uninterrupted one."""
    sched = optax.warmup_cosine_decay_schedule(0.1 * lr, lr, max(1, iters // 10), max(2, iters), lr * 0.05)
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(sched))


def init_state(space: GainSpace, gains: Gains, opt: optax.GradientTransformation) -> TuneState:
    u = space.to_unconstrained(as_float(gains))
    return TuneState(it=0, u=u, opt_state=opt.init(u), best_u=u, best_cost=float("inf"), stale=0, history=[])


def optimize(
    space: GainSpace,
    train: Scenario,
    weights: CostWeights,
    iters: int,
    opt: optax.GradientTransformation,
    state: TuneState,
    patience: int = 20,
    mode: str = "reverse",
    callback: Callable[[TuneState, dict[str, float]], None] | None = None,
    objective: str = "mean",
) -> TuneState:
    """Run (or continue) the optimisation from ``state`` up to ``iters`` iterations.

    Early stopping after ``patience`` iterations without a 0.1 % improvement of the best
    batch cost.  ``callback(state, row)`` runs after each iteration (checkpointing, progress).
    Deterministic: the same inputs give the same iterates (so a resumed run ends identically).
    """
    space.check(train)
    vg = batch_value_and_grad(space, mode, objective)
    while state.it < iters and state.stale < patience:
        j, grad, aux = vg(state.u, train, weights)
        j = float(j)
        updates, opt_state = opt.update(grad, state.opt_state, state.u)
        u_new = optax.apply_updates(state.u, updates)
        improved = j < state.best_cost * (1 - 1e-3)
        row = {"iter": state.it, "cost": j, "grad_norm": float(optax.tree.norm(grad)),
               "diverged_frac": float(np.mean(np.asarray(aux["diverged"]))),
               "rms_z1": float(np.mean(np.asarray(aux["rms_z1"])))}
        state = TuneState(
            it=state.it + 1,
            u=u_new,
            opt_state=opt_state,
            best_u=state.u if j < state.best_cost else state.best_u,
            best_cost=min(j, state.best_cost),
            stale=0 if improved else state.stale + 1,
            history=state.history + [row],
        )
        if callback is not None:
            callback(state, row)
    return state


def random_search(
    space: GainSpace,
    train: Scenario,
    weights: CostWeights,
    base: Gains,
    n_evals: int,
    seed: int = 0,
    scale: float = 0.5,
    population: int = 8,
) -> tuple[dict[str, Array], list[float]]:
    """(1+λ)-style random search in the unconstrained space: each generation perturbs the
    incumbent with N(0, scale²) noise (``population`` candidates), keeps the best, and shrinks
    the scale when nothing improves.  ``n_evals`` counts batch-cost evaluations (each one
    simulates the whole training batch, like one gradient iteration's forward pass).
    Returns (best u, best cost after each evaluation)."""
    space.check(train)
    cost = batch_cost(space)
    rng = np.random.default_rng(seed)
    u = space.to_unconstrained(as_float(base))
    best = float(cost(u, train, weights)[0])
    trace = [best]
    while len(trace) < n_evals:
        improved = False
        for _ in range(population):
            if len(trace) >= n_evals:
                break
            cand = {k: v + scale * jnp.asarray(rng.standard_normal(np.shape(v)), v.dtype) for k, v in u.items()}
            j = float(cost(cand, train, weights)[0])
            if j < best:
                best, u, improved = j, cand, True
            trace.append(best)
        if not improved:
            scale *= 0.7
    return u, trace


def gains_to_dict(g: Gains) -> dict[str, Any]:
    """JSON-friendly dict of a Gains pytree."""
    return {f.name: np.asarray(getattr(g, f.name)).tolist() for f in dataclasses.fields(g)}


def gains_from_dict(d: Mapping[str, Any], like: Gains) -> Gains:
    """Inverse of :func:`gains_to_dict` (missing fields are taken from ``like``)."""
    known = {f.name for f in dataclasses.fields(like)}
    bad = set(d) - known
    if bad:
        raise ValueError(f"unknown gain field(s) {sorted(bad)}")
    return like.replace(**{k: jnp.asarray(v, jnp.asarray(getattr(like, k)).dtype) for k, v in d.items()})


