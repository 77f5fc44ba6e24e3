"""Gradient-based tuning of the design gains (optax), over batches of perturbed closed loops.

* :func:`tracking_cost` — differentiable cost of one closed loop from the scan's integrals.
* :class:`GainSpace` — an unconstrained parametrisation of the selected gains (log-space,
  squashed into user bounds) and the map back to :class:`~jaxdsc.controller.Gains`.
* :func:`batch_value_and_grad` — per-sample value and gradient (reverse mode in one pass or
  through a tape of node samples, :func:`gradient_adjoint`; or forward mode), diverged samples
  masked so one bad sample never NaNs a batch.
* :func:`optimize` — Adam + clipping + cosine schedule + early stopping, resumable.
* :func:`random_search` — derivative-free baseline with the same simulation budget.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import pickle
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from . import controllers, fuzzy, sim
from ._pytree import pytree_dataclass
from .adjoint import Adjoint, Direct, Forward, Nested, Tape
from .adjoint import check as check_adjoint
from .controller import Gains
from .scenario import Scenario, SimConfig, as_float, broadcast
from .scenario import validate_config as scenario_validate_config

Array = jax.Array
TAPE = Tape()  # the default adjoint of a long or large gradient
ONE_PASS = Nested(levels=1)  # ... and of one that fits: every step's residuals stored, nothing recomputed
DIRECT = Direct()
ONE_PASS_LOOP_STEPS = 2_000_000  # loops × steps up to which the default gradient is ONE_PASS (~0.9 GB in float32)


def gradient_adjoint(adjoint: Adjoint | None, batch: Scenario) -> Adjoint:
    """``adjoint``, or for None the default of a gradient over ``batch`` (one scenario or a
    stacked batch, loops on its leading axes): ``Nested(levels=1)`` — one forward pass storing every
    step's residuals (about 0.43 KB per loop and step in float32 on yue2017) and one backward pass,
    the fastest — when loops × steps <= :data:`ONE_PASS_LOOP_STEPS`, else ``Tape()`` (memory
    independent of the buffer length, one recomputation; docs/numerics.md).  The count is of the
    loops this call sees: under ``jax.vmap(tracking_cost)`` that is one per call, so pass a large
    vmapped batch an explicit adjoint (or use :func:`batch_tracking_cost`)."""
    if adjoint is not None:
        return check_adjoint(adjoint)
    loops = math.prod(np.shape(batch.x0)[:-1])
    return ONE_PASS if loops * batch.config.steps <= ONE_PASS_LOOP_STEPS else TAPE


@pytree_dataclass
class CostWeights:
    """Weights and reference scales of :func:`tracking_cost` (traced scalars).

    J = w_track  <z_1²>/z_ref²  +  w_late <z_1²>_{t >= transient}/z_ref²
      + w_effort <v²>/v_ref²     +  w_chatter <v̇²>/vdot_ref²
      + w_sat <max(|v| - M, 0)²> (in v units²)
      + w_peak max(peak_s|v| - M, 0)²   (in v units²)
    where peak_s|v| = s log Σ_k exp(|v_k| / s) is a smooth maximum of |v| over the step grid
    (an upper bound, above max |v| by at most s log(steps); s = ``v_soft``): the sat integral
    barely sees a peak lasting a few steps (the start-up v(0), set by the initial error), this
    term prices the peak itself, so tuning can keep max |v| <= M (Assumption 4).  The smooth
    peak is the *training* objective's; an evaluation (``exact=True``: held-out and nominal costs,
    :mod:`jaxdsc.runs`) prices the exact max |v| instead, w_peak max(max|v| - M, 0)².  The bound's
    excess grows with the time |v| spends near its peak and with log(steps) (0.4-1.8 on tuned
    designs over 50 s at dt 2.5e-4), so a loop whose max |v| is 24 can pay the smooth term.
    <·> is the time average over the horizon (or the late window).  Defaults are scaled so each term but
    the peak is O(1) for the paper's gains (whose start-up peak of 45 on the nominal plant costs
    about 4000; w_peak = 10 makes staying under M worth more than any other term):
    z_ref = 0.006 (RMS z_1 of the paper's gains as simulated here, 0.0059 over 50 s; the paper prints
    no RMS, S-12), v_ref = 10, vdot_ref = 400 1/s (the paper's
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

    @property
    def limits(self) -> sim.EffortLimits:
        """The part of the weights the loop itself needs (M and the softness s)."""
        return sim.EffortLimits(self.v_limit, self.v_soft)


COST_TERMS = ("track", "late", "effort", "chatter", "sat", "peak")  # the keys of cost_terms


def cost_terms(res: sim.Result, w: CostWeights, t_final: float, transient: float,
               exact: bool = False) -> dict[str, Array]:
    """The weighted terms of J from a Result's integrals (see :class:`CostWeights`).  ``exact``
    (static): the peak term prices the exact max |v| instead of its smooth upper bound."""
    it = res.integrals
    T = t_final
    peak_v = it.max_v if exact else w.v_soft * it.lse_v
    return {
        "track": w.track * it.iz1 / (T * w.z_ref**2),
        "late": w.late * it.iz1_late / ((T - transient) * w.z_ref**2),
        "effort": w.effort * it.iv2 / (T * w.v_ref**2),
        "chatter": w.chatter * it.idv2 / (T * w.vdot_ref**2),
        "sat": w.sat * it.ipen / T,
        "peak": w.peak * jnp.square(jnp.maximum(peak_v - w.v_limit, 0.0)),
    }


def tracking_cost(
    sc: Scenario,
    gains: Gains | None = None,
    weights: CostWeights | None = None,
    adjoint: Adjoint | None = None,
    exact: bool = False,
) -> tuple[Array, dict[str, Array]]:
    """Cost J of one closed loop (pure; use under jit/grad/vmap).  Returns (J, aux) with the
    terms, ``diverged`` and ``rms_z1``.  A diverged loop costs ``diverged_cost`` (finite,
    constant: its gradient is zero) — see :func:`batch_value_and_grad` for the masking.
    ``adjoint``: how the scan is differentiated (:mod:`jaxdsc.adjoint`; None: :func:`gradient_adjoint`);
    ``exact`` (static): the exact peak instead of the smooth one (:class:`CostWeights`)."""
    w = weights if weights is not None else CostWeights()
    w = as_float(w)
    if gains is not None:
        sc = sc.replace(gains=gains)
    res = sim.simulate(sc, record=(), limits=w.limits, adjoint=gradient_adjoint(adjoint, sc))
    return loop_cost(res, w, sc.config, exact)


def batch_tracking_cost(
    batch: Scenario,
    gains: Gains | None = None,
    weights: CostWeights | None = None,
    adjoint: Adjoint | None = None,
    exact: bool = False,
) -> tuple[Array, dict[str, Array]]:
    """:func:`tracking_cost` of every closed loop of a stacked batch (leading axis B) in one
    batch-last scan (:func:`jaxdsc.sim.simulate_batch`): the same numbers as
    ``jax.vmap(tracking_cost)``, faster, and with reverse mode through the ring buffer's custom
    VJP.  ``gains``: stacked (B, ...) gains or None (the batch's own); ``adjoint``, ``exact``: as
    :func:`tracking_cost`.  Returns (J (B,), aux)."""
    w = as_float(weights if weights is not None else CostWeights())
    if gains is not None:
        batch = batch.replace(gains=gains)
    res = sim.simulate_batch(batch, record=(), limits=w.limits, adjoint=gradient_adjoint(adjoint, batch))
    return loop_cost(res, w, batch.config, exact)


def loop_cost(res: sim.Result, w: CostWeights, cfg: SimConfig, exact: bool = False) -> tuple[Array, dict[str, Array]]:
    """J and its aux from a Result's integrals (elementwise: one loop or a batch).  A loop that
    diverged or whose J is not finite costs ``w.diverged_cost``; aux holds the terms
    (``COST_TERMS``), 'diverged', 'rms_z1' (exact, from the integral), 'max_v' and 'objective',
    the training objective of the same loop (J itself unless ``exact``: then J with the smooth
    peak, to set beside an optimiser's log).  ``exact``: the exact peak (:func:`cost_terms`)."""
    terms = cost_terms(res, w, cfg.t_final, cfg.transient_time, exact)
    j = sum(terms.values())
    bad = res.diverged | ~jnp.isfinite(j)
    j = jnp.where(bad, w.diverged_cost, j)
    objective = j
    if exact:
        smooth = cost_terms(res, w, cfg.t_final, cfg.transient_time)["peak"]
        objective = jnp.where(bad | ~jnp.isfinite(smooth), w.diverged_cost, j - terms["peak"] + smooth)
    aux = dict(terms, diverged=bad, rms_z1=jnp.sqrt(res.integrals.iz1 / cfg.t_final),
               max_v=res.integrals.max_v, objective=objective)
    return j, aux


# ----------------------------------------------------------------------------------------------
# parametrisation
# ----------------------------------------------------------------------------------------------

# tuning bounds of the adaptive designs' gains and the default tuned set (:mod:`jaxdsc.controllers`
# holds them with every controller's own; GainSpace accepts the gains of any controller)
DEFAULT_BOUNDS: dict[str, tuple[float, float]] = controllers.ADAPTIVE_BOUNDS
DEFAULT_TUNED = controllers.ADAPTIVE_TUNED
ALL_GAINS = tuple(DEFAULT_BOUNDS)  # every positive gain with tuning bounds (17 scalars for n = 2)
# design parameters beyond the gains (see GainSpace): the rule base, shared by every input ("rules")
# or per approximator and input ("rules_input"), and θ̂(0) ("theta0")
DESIGN_EXTRAS = ("rules", "rules_input", "theta0")
RULE_WIDTH_BOUNDS = (0.05, 20.0)  # the widths of a tuned rule base stay in this range

# The design-space ladder (d = number of tuned scalars on yue2017, n = 2, Q = 7):
LADDER: dict[str, dict[str, Any]] = {
    "d10": {"names": DEFAULT_TUNED},  # the default: 7 gain groups
    "d17": {"names": ALL_GAINS},  # every gain with bounds
    "d45": {"names": ALL_GAINS + ("rules", "theta0")},  # + one shared rule base (2Q) and θ̂(0) (nQ)
    # + per-input rules of every approximator (2 Q Σ d_a = 70) and per-rule γ_i, σ̄_i (2 n Q)
    "d125": {"names": ALL_GAINS + ("rules_input", "theta0"), "per_rule": True},
}


def default_names(controller: Any) -> tuple[str, ...]:
    """The design parameters tuned by default (the tuning CLI's ``--tune``) for a controller (an
    object of :mod:`jaxdsc.controllers` or its name): for the adaptive designs the default gains, the
    observer gain K and the shared rule base (without τ for backstepping, which has no filters);
    for PID its ``default_tuned``."""
    ctrl = controllers.get(controller) if isinstance(controller, str) else controller
    if ctrl.name == "pid":
        return tuple(ctrl.default_tuned)
    return tuple(ctrl.default_tuned) + ("K", "rules")


RULE_MIN_SPACING = 1e-3  # tuned centres stay at least this far apart (distinct even in float32)


def _ordered(u: Array) -> Array:
    """Strictly increasing centres along the last axis: c_0 = u_0, c_l = c_{l-1} + δ + softplus(u_l),
    δ = ``RULE_MIN_SPACING``."""
    steps = RULE_MIN_SPACING + jax.nn.softplus(u[..., 1:])
    return jnp.concatenate([u[..., :1], u[..., :1] + jnp.cumsum(steps, axis=-1)], axis=-1)


def _ordered_inverse(c: np.ndarray, what: str) -> np.ndarray:
    d = np.diff(c, axis=-1) - RULE_MIN_SPACING
    if not np.all(d > 0):
        raise ValueError(f"{what}: the rule centres must be strictly increasing, at least {RULE_MIN_SPACING} apart, "
                         f"to be tuned (got {c.tolist()})")
    return np.concatenate([c[..., :1], np.log(np.expm1(d))], axis=-1)


def _squash(u: Array, lo: float, hi: float) -> Array:
    return jnp.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * jax.nn.sigmoid(u))


def _unsquash(g: Any, lo: float, hi: float, what: str) -> Array:
    g = jnp.asarray(g)
    if np.any(np.asarray(g) <= lo) or np.any(np.asarray(g) >= hi):
        raise ValueError(f"{what} = {np.asarray(g)} is outside its tuning bounds ({lo}, {hi})")
    s = (jnp.log(g) - math.log(lo)) / (math.log(hi) - math.log(lo))
    return jnp.log(s) - jnp.log1p(-s)  # logit


@dataclasses.dataclass(frozen=True)
class GainSpace:
    """Unconstrained coordinates u for the named design parameters.

    Positive gains: g = exp(log lo + (log hi - log lo) sigmoid(u)), so every g stays strictly
    inside (lo, hi) and the map is smooth.  ``names``: fields of :class:`Gains` to tune, and any of

    * ``"rules"`` — one rule base shared by every input of every approximator: Q centres, kept
      strictly ordered (c_0 = u_0, c_l = c_{l-1} + δ + softplus(u_l)), and Q widths squashed into
      ``RULE_WIDTH_BOUNDS`` (2Q scalars);
    * ``"rules_input"`` — the same per approximator and input (2 Q Σ_a d_a scalars, d_a of
      :func:`jaxdsc.fuzzy.input_dims`);
    * ``"theta0"`` — θ̂_i(0) (n Q scalars, unbounded).

    ``bounds``: {name: (lo, hi)} overrides of ``DEFAULT_BOUNDS``.  ``per_rule``: γ_i and σ̄_i of (61)
    become one value per rule, (n, Q).  :meth:`explicit` puts the tuned extras into a scenario's
    gains (from its static rule base and ``init.theta0``) so that the map has something to replace.
    """

    names: tuple[str, ...] = DEFAULT_TUNED
    bounds: tuple[tuple[str, float, float], ...] = ()
    per_rule: bool = False

    def __post_init__(self) -> None:
        allowed = set(controllers.ALL_BOUNDS) | set(DESIGN_EXTRAS)
        for nme in self.names:
            if nme not in allowed:
                raise ValueError(f"cannot tune {nme!r}; tunable: {sorted(allowed)}")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"tuned names repeat: {list(self.names)}")
        if "rules" in self.names and "rules_input" in self.names:
            raise ValueError("tune either 'rules' (one shared rule base) or 'rules_input' (per input), not both")
        for nme, lo, hi in self.bounds:
            if nme not in controllers.ALL_BOUNDS:
                raise ValueError(f"bounds for unknown gain {nme!r}")
            if not (0 < lo < hi and math.isfinite(hi)):
                raise ValueError(f"bounds for {nme!r} must satisfy 0 < lo < hi < inf (got {lo}, {hi})")

    @staticmethod
    def ladder(rung: str) -> GainSpace:
        """The design space of one rung of :data:`LADDER` ('d10', 'd17', 'd45', 'd125')."""
        if rung not in LADDER:
            raise ValueError(f"unknown ladder rung {rung!r}; allowed: {sorted(LADDER)}")
        return GainSpace(**LADDER[rung])

    @property
    def rule_mode(self) -> str | None:
        return "rules" if "rules" in self.names else "rules_input" if "rules_input" in self.names else None

    def bound(self, name: str) -> tuple[float, float]:
        for nme, lo, hi in self.bounds:
            if nme == name:
                return lo, hi
        return controllers.ALL_BOUNDS[name]

    def explicit(self, sc: Scenario) -> Scenario:
        """``sc`` (one scenario or a stacked batch) with the design parameters this space tunes
        beyond the plain gains written into ``sc.gains``: the static rule base as
        :class:`~jaxdsc.fuzzy.RuleParams`, ``init.theta0`` as ``gains.theta0``, per-rule γ and σ̄.
        The closed loop is unchanged; parts already explicit are kept."""
        g = sc.gains
        lead = tuple(np.shape(sc.x0)[:-1])
        n, q = sc.n, sc.rules.n_rules
        ch: dict[str, Any] = {}
        if self.rule_mode and g.rules is None:
            rp = fuzzy.RuleParams.from_rules(sc.rules, n, jnp.asarray(g.lam).dtype)
            ch["rules"] = jax.tree.map(lambda x: jnp.broadcast_to(x, lead + x.shape), rp)
        if "theta0" in self.names and g.theta0 is None:
            ch["theta0"] = sc.init.theta0
        if self.per_rule:
            for nme in ("gamma", "sigma_theta"):
                x = jnp.asarray(getattr(g, nme))
                if x.shape[len(lead):] == (n,):
                    ch[nme] = jnp.broadcast_to(x[..., None], lead + (n, q))
        return sc.replace(gains=g.replace(**ch)) if ch else sc

    def to_unconstrained(self, gains: Gains) -> dict[str, Array]:
        """u of one design (unbatched gains, with the tuned extras explicit: see :meth:`explicit`)."""
        out = {}
        for nme in self.names:
            if nme in ("rules", "rules_input"):
                if gains.rules is None:
                    raise ValueError(f"tuning {nme!r} needs gains.rules (GainSpace.explicit(scenario) sets them)")
                c = np.concatenate([np.asarray(x) for x in gains.rules.centres])
                w = np.concatenate([np.asarray(x) for x in gains.rules.widths])
                if nme == "rules":
                    if not (np.all(c == c[:1]) and np.all(w == w[:1])):
                        raise ValueError("tuning 'rules' needs one rule base shared by every input; "
                                         "tune 'rules_input' for per-input rules")
                    c, w = c[0], w[0]
                out["rules_centres"] = jnp.asarray(_ordered_inverse(c, "gains.rules.centres"), gains.lam.dtype)
                out["rules_widths"] = _unsquash(jnp.asarray(w, gains.lam.dtype), *RULE_WIDTH_BOUNDS, "gains.rules.widths")
            elif nme == "theta0":
                if gains.theta0 is None:
                    raise ValueError("tuning 'theta0' needs gains.theta0 (GainSpace.explicit(scenario) sets it)")
                out["theta0"] = jnp.asarray(gains.theta0)
            else:
                out[nme] = _unsquash(getattr(gains, nme), *self.bound(nme), f"gain {nme}")
        return out

    def to_gains(self, u: Mapping[str, Array], base: Gains) -> Gains:
        """The design of u: ``base`` (unbatched) with the tuned fields replaced."""
        changes: dict[str, Any] = {}
        for nme in self.names:
            if nme in ("rules", "rules_input"):
                c = _ordered(u["rules_centres"])
                w = _squash(u["rules_widths"], *RULE_WIDTH_BOUNDS)
                dims = [x.shape[0] for x in base.rules.centres]
                if nme == "rules":
                    cs = tuple(jnp.broadcast_to(c, (d,) + c.shape) for d in dims)
                    ws = tuple(jnp.broadcast_to(w, (d,) + w.shape) for d in dims)
                else:
                    cuts = np.cumsum(dims)[:-1]
                    cs, ws = tuple(jnp.split(c, cuts)), tuple(jnp.split(w, cuts))
                changes["rules"] = fuzzy.RuleParams(centres=cs, widths=ws)
            elif nme == "theta0":
                changes["theta0"] = u["theta0"]
            else:
                changes[nme] = _squash(u[nme], *self.bound(nme))
        return base.replace(**changes)

    def size(self, u: Mapping[str, Array]) -> int:
        """Number of tuned scalars d."""
        return int(sum(np.size(v) for v in jax.tree.leaves(u)))

    def check(self, batch: Scenario) -> None:
        """Raise ValueError if ``batch``'s controller does not have a tuned parameter, or if a gain
        inside its bounds could break ``batch``'s invariants: ĉ_min's upper bound must not exceed
        ĉ(0) (the projection starts inside [ĉ_min, ∞))."""
        ctrl = batch.controller
        tunable = [b[0] for b in ctrl.bounds] + (list(DESIGN_EXTRAS) if isinstance(batch.gains, Gains) else [])
        bad = [nme for nme in self.names if nme not in tunable]
        if bad:
            raise ValueError(f"controller {ctrl.name!r} has no tunable {bad}; tunable: {tunable}")
        if "c_min" in self.names and batch.config.projection:
            hi = self.bound("c_min")[1]
            c0 = float(np.min(np.asarray(batch.init.c0)))
            if hi > c0:
                raise ValueError(f"bounds for 'c_min': upper bound {hi} exceeds the scenario's ĉ(0) = {c0} "
                                 f"(init.c0); allowed: hi <= {c0}")


# ----------------------------------------------------------------------------------------------
# gradients over a batch
# ----------------------------------------------------------------------------------------------


OBJECTIVES = ("mean", "log", "unit")


@functools.lru_cache(maxsize=32)
def batch_value_and_grad(
    space: GainSpace,
    adjoint: Adjoint | None = None,
    objective: str = "mean",
    micro_batch: int | None = None,
) -> Callable[[dict[str, Array], Scenario, CostWeights], tuple[Array, dict[str, Array], dict[str, Array]]]:
    """A jitted ``f(u, batch, weights) -> (mean J, mean grad wrt u, per-sample aux)``.

    Each sample's value and gradient is computed on its own (vmap of value_and_grad), and a
    diverged or non-finite sample contributes its constant cost and a zero gradient.
    adjoint: how the gradient is taken (:mod:`jaxdsc.adjoint`): None (the default: one pass
    storing every step, or a tape for long or large batches, :func:`gradient_adjoint`),
    ``Tape(chunk)`` or ``Nested(levels)``, reverse mode through the ring buffer's custom VJP (see
    those for time and memory), ``Direct()`` (plain reverse mode, memory ∝ steps × buffer), or ``Forward()`` (one
    batch-last pass carrying one tangent per tuned scalar: memory flat in the horizon, time ~
    proportional to the number of tuned scalars; for a few gains).
    objective: 'mean' — the gradient of mean J; 'log' — the gradient of mean log J (each
    sample's gradient divided by its J), which keeps one badly-behaved plant whose J is 100×
    the others' from dictating the step; 'unit' — the mean of the per-sample gradients each
    scaled to unit norm (a per-sample normalisation instead of one global clip: only
    directions are averaged).  The returned value is mean J in every case.
    micro_batch: evaluate the batch in sequential slices of this many samples (gradient
    accumulation): peak memory is that of one slice, the result is the same.  None: all at once.
    """
    if adjoint is not None:
        check_adjoint(adjoint)
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES} (got {objective!r})")
    if micro_batch is not None and micro_batch < 1:
        raise ValueError(f"micro_batch must be a positive int or None (got {micro_batch!r})")

    def f(u: dict[str, Array], batch: Scenario, w: CostWeights) -> tuple[Array, dict[str, Array], dict[str, Array]]:
        per = functools.partial(per_sample_gradients, space, adjoint, u, w=w)
        return reduce_gradients(*sim.map_tiles(per, batch, micro_batch), objective)

    return jax.jit(f)


def per_sample_gradients(space: GainSpace, adjoint: Adjoint | None, u: dict[str, Array], batch: Scenario,
                         w: CostWeights) -> tuple[Array, dict[str, Array], dict[str, Array]]:
    """(J (B,), aux (B,), dJ_b/du (B, ...)) of every loop of a stacked batch, each on its own
    (traceable; ``adjoint`` as in :func:`batch_value_and_grad`)."""
    nb = batch.x0.shape[0]
    adjoint = gradient_adjoint(adjoint, batch)
    if not isinstance(adjoint, Forward):
        # batch-last scan; each sample gets its own copy of u, so d(sum J)/d(u_b) = dJ_b/du
        ub = broadcast(u, nb)

        def total(ub: dict[str, Array]) -> tuple[Array, tuple[Array, dict]]:
            g = jax.vmap(space.to_gains)(ub, batch.gains)
            j, aux = batch_tracking_cost(batch, g, w, adjoint)
            return jnp.sum(j), (j, aux)

        grad, (j, aux) = jax.grad(total, has_aux=True)(ub)
        return j, aux, grad

    # forward mode: one batch-last pass carrying one tangent per scalar of u
    # (sim.simulate_batch_jvp).  The direction e_p perturbs every sample's own copy of u, so the
    # output tangent is dJ_b/du_p for all b together.
    flat, unravel = jax.flatten_util.ravel_pytree(u)
    fb = jnp.broadcast_to(flat, (nb,) + flat.shape)

    def gains_of(fb: Array) -> Gains:
        return jax.vmap(lambda f, g0: space.to_gains(unravel(f), g0))(fb, batch.gains)

    eye = jnp.eye(flat.shape[0], dtype=flat.dtype)
    g, dg = jax.vmap(lambda e: jax.jvp(gains_of, (fb,), (jnp.broadcast_to(e, fb.shape),)),
                     out_axes=(None, 0))(eye)
    res, dint = sim.simulate_batch_jvp(batch.replace(gains=g), dg, w.limits)
    j, aux = loop_cost(res, w, batch.config)
    dj = jax.vmap(lambda d: jax.jvp(lambda it: loop_cost(res.replace(integrals=it), w, batch.config)[0],
                                    (res.integrals,), (d,))[1])(dint)  # (P, B)
    return j, aux, jax.vmap(unravel)(dj.T)


def reduce_gradients(j: Array, aux: dict[str, Array], grad: dict[str, Array],
                     objective: str) -> tuple[Array, dict[str, Array], dict[str, Array]]:
    """(mean J, the batch gradient of ``objective``, aux with the per-sample ``cost``) from the
    per-sample values of :func:`per_sample_gradients`: a diverged or non-finite sample's gradient
    is zero, leaf by leaf (see :func:`batch_value_and_grad` for the objectives); aux's
    ``grad_zeroed`` (B,) says which samples' gradients were zeroed, in some leaf or all."""
    leaves, treedef = jax.tree.flatten(grad)
    zero = [aux["diverged"] | ~jnp.all(jnp.isfinite(gr), axis=tuple(range(1, gr.ndim))) for gr in leaves]  # (B,)
    grad = treedef.unflatten([jnp.where(z[(...,) + (None,) * (gr.ndim - 1)], 0.0, gr)
                              for z, gr in zip(zero, leaves, strict=True)])
    if objective in ("log", "unit"):
        if objective == "log":
            scale = j
        else:  # each sample's gradient to unit norm (zero ones stay zero)
            sq = sum(jnp.sum(gr * gr, axis=tuple(range(1, gr.ndim))) for gr in jax.tree.leaves(grad))
            scale = jnp.where(sq > 0, jnp.sqrt(sq), 1.0)
        grad = jax.tree.map(lambda gr: gr / scale[(...,) + (None,) * (gr.ndim - 1)], grad)
    zeroed = functools.reduce(jnp.logical_or, zero)
    return jnp.mean(j), jax.tree.map(lambda gr: jnp.mean(gr, axis=0), grad), dict(aux, cost=j, grad_zeroed=zeroed)


@functools.lru_cache(maxsize=32)
def _batch_costs(space: GainSpace) -> Callable[[dict[str, Array], Scenario, CostWeights], tuple]:
    """One compiled program for both costs of :func:`batch_cost` from one simulation: ((mean J,
    aux) of the training objective, (mean J, aux) of the evaluation cost)."""

    def f(u: dict[str, Array], batch: Scenario, w: CostWeights) -> tuple:
        w = as_float(w)
        g = jax.vmap(space.to_gains, in_axes=(None, 0))(u, batch.gains)
        batch = batch.replace(gains=g)
        res = sim.simulate_batch(batch, record=(), limits=w.limits, adjoint=DIRECT)
        costs = [loop_cost(res, w, batch.config, exact) for exact in (False, True)]
        return tuple((jnp.mean(j), dict(aux, cost=j)) for j, aux in costs)

    return jax.jit(f)


@functools.lru_cache(maxsize=64)
def batch_cost(space: GainSpace, exact: bool = False) -> Callable[[dict[str, Array], Scenario, CostWeights],
                                                                  tuple[Array, dict]]:
    """``f(u, batch, weights) -> (mean J, per-sample aux)`` (no gradient, jitted).  ``exact``: the
    evaluation cost, with the exact peak (:class:`CostWeights`); False: the training objective.
    Both come from one compiled program (:func:`_batch_costs`), so scoring a design after tuning
    compiles nothing new."""
    program = _batch_costs(space)

    def f(u: dict[str, Array], batch: Scenario, w: CostWeights) -> tuple[Array, dict[str, Array]]:
        return program(u, batch, w)[int(exact)]

    return f


@functools.lru_cache(maxsize=32)
def population_cost(space: GainSpace) -> Callable[[dict[str, Array], Scenario, CostWeights], tuple[Array, dict]]:
    """Jitted ``f(U, batch, weights) -> (mean J per candidate (P,), per-sample aux (P, B))``: P
    candidate designs (every leaf of U with a leading axis P) on the same batch of B plants, run
    as one batch-last scan of P × B closed loops (how the population of CMA-ES is evaluated)."""

    def f(U: dict[str, Array], batch: Scenario, w: CostWeights) -> tuple[Array, dict[str, Array]]:
        p = jax.tree.leaves(U)[0].shape[0]
        nb = batch.x0.shape[0]
        big = jax.tree.map(lambda x: jnp.broadcast_to(x[None], (p,) + x.shape).reshape((p * nb,) + x.shape[1:]),
                           batch)
        ub = jax.tree.map(lambda v: jnp.repeat(v, nb, axis=0), U)
        j, aux = batch_tracking_cost(big, jax.vmap(space.to_gains)(ub, big.gains), w, DIRECT)
        aux = jax.tree.map(lambda x: x.reshape((p, nb) + x.shape[1:]), dict(aux, cost=j))
        return jnp.mean(aux["cost"], axis=1), aux

    return jax.jit(f)


def evaluate_population(space: GainSpace, U: dict[str, Array], batch: Scenario, w: CostWeights,
                        workers: int | None = None) -> tuple[Array, dict[str, Array]]:
    """:func:`population_cost` of P candidates, split by candidate into ``workers`` equal parts run
    at once from as many threads (:func:`jaxdsc.sim.map_threads`; None: every core on a CPU).  The
    numbers are those of one call (each candidate's loops are the same; tests/test_methods.py)."""
    f = population_cost(space)
    parts = min(sim.check_workers(workers), jax.tree.leaves(U)[0].shape[0])
    return sim.map_parts(lambda c: f(c, batch, w), U, parts, parts)  # positional: population_cost's own calls share its trace


# ----------------------------------------------------------------------------------------------
# the optimiser loop and its methods
# ----------------------------------------------------------------------------------------------


class TuneState(NamedTuple):
    """Everything needed to resume: iteration, parameters, the method's state, best so far,
    history, and the wall time (s, compilation excluded), compile time (s) and closed-loop
    simulations spent so far."""

    it: int
    u: dict[str, Array]
    opt_state: Any
    best_u: dict[str, Array]
    best_cost: float
    stale: int
    history: list[dict[str, float]]
    wall_s: float = 0.0
    compile_s: float = 0.0
    sims: int = 0
    last_eval: dict[str, Array] | None = None  # the design whose cost the last history row reports


def make_optimizer(lr: float = 0.1, iters: int = 100, clip: float = 1.0) -> optax.GradientTransformation:
    """Adam with global-norm clipping and a warmup-cosine learning-rate schedule.

    ``iters`` is the schedule length (warmup over the first 10 %, from lr/10, then cosine decay
    to lr/20); keep it fixed across a resumed run so the iterates match an uninterrupted one."""
    sched = optax.warmup_cosine_decay_schedule(0.1 * lr, lr, max(1, iters // 10), max(2, iters), lr * 0.05)
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(sched))


class Step(NamedTuple):
    """What one iteration of a method returns to :func:`optimize`.

    u_eval, cost: the best design evaluated in this iteration and its mean batch cost J;
    u_next, opt_state: where the method goes next; sims: closed-loop simulations this iteration
    (one plant over the training horizon; a reverse-mode gradient counts as one); row: extra
    entries for the history; rebase: the cost is over another training batch than the previous
    iterations' (:class:`Switch` with ``first_batch``), so :func:`optimize`'s best starts over."""

    u_eval: dict[str, Array]
    cost: float
    u_next: dict[str, Array]
    opt_state: Any
    sims: int
    row: dict[str, float]
    rebase: bool = False


def _row(aux: dict[str, Array]) -> dict[str, float]:
    return {"diverged_frac": float(np.mean(np.asarray(aux["diverged"]))),
            "rms_z1": float(np.mean(np.asarray(aux["rms_z1"])))}


def _nb(batch: Scenario) -> int:
    return int(batch.x0.shape[0])


class _JittedStep:
    """Shared by the gradient methods: an optax state, one jitted step function ``_f(space)`` of
    (u, opt_state, train, w) -> (J, aux, grad, u_next, opt_state), compiled in :meth:`warmup`, and
    the state saved as its list of leaves."""

    exact = True  # the gradient is taken on the training problem itself (no surrogate to score apart)

    def init(self, u: dict[str, Array]) -> Any:
        return self.opt.init(u)

    def _inner(self, opt_state: Any) -> Any:
        """The optax state within the method's state."""
        return opt_state

    def _programs(self, space: GainSpace) -> tuple[Callable, ...]:
        """The step functions :meth:`warmup` compiles."""
        return (self._f(space),)

    def warmup(self, space: GainSpace, u: dict[str, Array], opt_state: Any, train: Scenario, w: CostWeights) -> None:
        """Compile (and run, results discarded) the step for the start and for the state after one
        update (whose optimiser state may differ in dtype or weak type from the initial one), and
        if the gradient is a surrogate's, the exact batch cost and the exact step (its fallback)."""
        for f in self._programs(space):
            out = f(u, self._inner(opt_state), train, w)
            jax.block_until_ready(f(out[3], out[4], train, w))
        if not self.exact:
            jax.block_until_ready(batch_cost(space)(u, train, w))

    def payload(self, opt_state: Any) -> Any:
        return [np.asarray(x) for x in jax.tree.leaves(opt_state)]

    def restore(self, data: Any, u: dict[str, Array]) -> Any:
        return _restore_leaves(self.init(u), data)


@dataclasses.dataclass(frozen=True)
class Gradient(_JittedStep):
    """A first-order optax method on the batch gradient (:func:`batch_value_and_grad`): one
    value-and-gradient of the batch per iteration.  ``opt``: any optax transformation (default
    :func:`make_optimizer`: Adam, global clip, warmup-cosine); ``adjoint``, ``objective``: see
    :func:`batch_value_and_grad`.  The gradient may be taken on a *surrogate* of the training
    problem: ``horizon``, a truncated window (s) over the first ``horizon`` seconds of every loop
    (cheaper, and fewer kinks), and ``smooth_vdot`` / ``smooth_chat``, smoothing widths of the
    backlash reversals and the ĉ projection (:class:`jaxdsc.scenario.SimConfig`).  With a
    surrogate, the cost reported (and used for the best iterate) stays the exact training cost,
    from one extra forward pass per iteration.  ``workers``: the batch's per-sample gradients are
    computed in that many parts at once, from as many threads (None: every core on a CPU); the
    numbers do not depend on it (:func:`per_sample_gradients`, then :func:`reduce_gradients`).

    ``reject``: a safeguard against excursions (None: off).  When the exact training cost of an
    iterate exceeds ``reject`` × the best cost so far (or is not finite), the iterate is rejected:
    the next one is the best iterate again, with a fresh optimiser state (Adam's moments and the
    learning-rate schedule start over, so the steps warm up again) and every later step scaled by
    a further 1/2.  With a surrogate the exact cost is computed first, so a rejected
    iterate costs one forward pass and no gradient.  The method's state then holds the optimiser
    state, the best iterate, its cost and the step scale.

    A surrogate can fail where the exact model does not: near the ĉ projection's bound a smoothed
    gate lets the surrogate's loops blow up, and their gradients overflow.  Such a sample's
    gradient would be zero (as a diverged loop's is), and with every sample failing the iterate
    would never move; a finite one too large for float32's norm makes the clipped step zero as
    well.  So when the surrogate gives a zero gradient (not finite, or diverged) to a loop that
    the exact model ran without diverging, or the batch gradient's norm is not finite, the
    iteration takes the exact gradient instead (one more gradient of the batch, compiled in
    :meth:`warmup`; the row says ``exact_fallback``)."""

    opt: optax.GradientTransformation = dataclasses.field(default_factory=make_optimizer)
    adjoint: Adjoint | None = None
    objective: str = "mean"
    horizon: float | None = None
    smooth_vdot: float = 0.0
    smooth_chat: float = 0.0
    name: str = "adam"
    workers: int | None = None
    reject: float | None = None

    def __post_init__(self) -> None:
        if self.reject is not None and (isinstance(self.reject, bool) or not float(self.reject) >= 1):
            raise ValueError(f"Gradient.reject (CLI --reject) must be None or a number >= 1 (got {self.reject!r})")

    @property
    def exact(self) -> bool:
        """Whether the gradient is taken on the training problem itself (no surrogate)."""
        return self.horizon is None and self.smooth_vdot == 0 and self.smooth_chat == 0

    def _f(self, space: GainSpace) -> Callable:
        return functools.partial(_gradient_iteration, space, self)

    def init(self, u: dict[str, Array]) -> Any:
        if self.reject is None:
            return self.opt.init(u)
        f = jnp.result_type(float)  # the dtype of the costs (float64 under jax_enable_x64)
        return {"opt": self.opt.init(u), "best_u": u, "best": jnp.asarray(jnp.inf, f), "scale": jnp.asarray(1.0, f)}

    def _inner(self, opt_state: Any) -> Any:
        return opt_state if self.reject is None else opt_state["opt"]

    def step(self, space: GainSpace, u: dict[str, Array], opt_state: Any, train: Scenario, w: CostWeights) -> Step:
        guard = opt_state if self.reject is not None else None
        row: dict[str, float] = {}
        if not self.exact:  # the exact training cost of u: reported, and judged, instead of the surrogate's
            j, aux = batch_cost(space)(u, train, w)
            row.update(_row(aux))
            if guard is not None and self._rejects(j, guard):
                return self._back(u, j, guard, _nb(train), row)
        jg, auxg, grad, u_next, inner = self._f(space)(u, self._inner(opt_state), train, w)
        sims, norm = _nb(train), float(optax.tree.norm(grad))
        if self.exact:
            j = jg
        else:
            share = 1.0 if self.horizon is None else self.horizon / train.config.t_final
            sims = _nb(train) * (1 + share)  # a window counts as its share of the horizon
            zeroed = np.asarray(auxg["grad_zeroed"]) & ~np.asarray(aux["diverged"])
            failed = bool(np.any(zeroed)) or not math.isfinite(norm)
            row.update(surrogate_cost=float(jg), exact_fallback=float(failed))
            if failed:  # the surrogate failed where the exact model did not: this iteration's gradient is exact
                _, auxg, grad, u_next, inner = self._exact_twin()._f(space)(u, self._inner(opt_state), train, w)
                norm = float(optax.tree.norm(grad))
                sims += _nb(train)
        row = dict(_row(auxg), grad_norm=norm, **row)
        if guard is None:
            return Step(u, float(j), u_next, inner, sims, row)
        if self.exact and self._rejects(j, guard):  # (a surrogate's u was judged before its gradient)
            return self._back(u, j, guard, sims, row)
        scale = guard["scale"]
        better = float(j) < float(guard["best"])
        guard = {"opt": inner, "best_u": u if better else guard["best_u"],
                 "best": jnp.asarray(j, guard["best"].dtype) if better else guard["best"], "scale": scale}
        if float(scale) != 1.0:
            u_next = jax.tree.map(lambda a, b: a + scale * (b - a), u, u_next)
        return Step(u, float(j), u_next, guard, sims, dict(row, rejected=0.0, step_scale=float(scale)))

    def _exact_twin(self) -> Gradient:
        """This method on the training problem itself (the fallback of a failed surrogate)."""
        return dataclasses.replace(self, horizon=None, smooth_vdot=0.0, smooth_chat=0.0)

    def _programs(self, space: GainSpace) -> tuple[Callable, ...]:
        return (self._f(space),) if self.exact else (self._f(space), self._exact_twin()._f(space))

    def _rejects(self, j: Array, guard: dict) -> bool:
        return not math.isfinite(float(j)) or float(j) > self.reject * float(guard["best"])

    def _back(self, u: dict[str, Array], j: Array, guard: dict, sims: float, row: dict) -> Step:
        """A rejected iterate: the next one is the best iterate, with a fresh optimiser state and half the step scale."""
        scale = guard["scale"] * 0.5
        guard = dict(guard, opt=self.opt.init(guard["best_u"]), scale=scale)
        return Step(u, float(j), guard["best_u"], guard, sims, dict(row, rejected=1.0, step_scale=float(scale)))

    def surrogate(self, train: Scenario) -> Scenario:
        """The training batch the gradient is taken on (``horizon``, smoothing), validated."""
        if self.exact:
            return train
        t_final = train.config.t_final
        if self.horizon is not None and not 0 < self.horizon <= t_final:
            raise ValueError(f"Gradient.horizon must be in (0, t_final = {t_final}] s (got {self.horizon})")
        short = train.with_config(t_final=float(self.horizon or t_final),
                                  transient=None if self.horizon is not None else train.config.transient,
                                  smooth_vdot=float(self.smooth_vdot), smooth_chat=float(self.smooth_chat))
        scenario_validate_config(short.config)
        return short



@functools.lru_cache(maxsize=16)
def _gradient_programs(space: GainSpace, method: Gradient, adjoint: Adjoint) -> tuple[Callable, Callable]:
    """The two compiled halves of a :class:`Gradient` iteration: the per-sample values and
    gradients of (a part of) the batch with ``adjoint``, and the reduction with the optax update."""

    def update(u: dict, opt_state: Any, j: Array, aux: dict, grad: dict) -> tuple:
        jm, gm, aux = reduce_gradients(j, aux, grad, method.objective)
        updates, opt_state = method.opt.update(gm, opt_state, u)
        return jm, aux, gm, optax.apply_updates(u, updates), opt_state

    return jax.jit(functools.partial(per_sample_gradients, space, adjoint)), jax.jit(update)


def _gradient_iteration(space: GainSpace, method: Gradient, u: dict, opt_state: Any, train: Scenario,
                        w: CostWeights) -> tuple:
    """(J, aux, grad, u_next, opt_state) of one iteration; the per-sample part in ``method.workers``
    parts at once (equal parts, the last padded; the padding is dropped before the reduction)."""
    batch = method.surrogate(train)
    # the adjoint is chosen for the whole batch: its parts run at the same time, so their memory adds up
    per, update = _gradient_programs(space, method, gradient_adjoint(method.adjoint, batch))
    parts = min(sim.check_workers(method.workers), _nb(batch))
    j, aux, grad = sim.map_parts(functools.partial(per, u, w=w), batch, parts, parts)
    return update(u, opt_state, j, aux, grad)


def _restore_leaves(template: Any, leaves: Any) -> Any:
    leaves_t, treedef = jax.tree.flatten(template)
    if len(leaves) != len(leaves_t) or any(np.shape(a) != np.shape(b) or np.asarray(a).dtype != np.asarray(b).dtype
                                           for a, b in zip(leaves, leaves_t, strict=True)):
        raise ValueError("the saved optimiser state does not fit this method (different settings or optax?)")
    return jax.tree.unflatten(treedef, [jnp.asarray(x) for x in leaves])


@functools.lru_cache(maxsize=16)
def _lbfgs_step(space: GainSpace, method: LBFGS) -> Callable:
    objective, opt = method.objective, method.opt
    vg = batch_value_and_grad(space, method.adjoint, "log" if objective == "log" else "mean")
    cost = batch_cost(space)

    def value(j: Array) -> Array:  # the objective L-BFGS minimises, from the per-sample costs
        return jnp.mean(jnp.log(j)) if objective == "log" else jnp.mean(j)

    def f(u: dict, opt_state: Any, train: Scenario, w: CostWeights) -> tuple:
        j, grad, aux = vg(u, train, w)
        updates, opt_state = opt.update(grad, opt_state, u, value=value(aux["cost"]), grad=grad,
                                        value_fn=lambda uu: value(cost(uu, train, w)[1]["cost"]))
        return j, aux, grad, optax.apply_updates(u, updates), opt_state

    return jax.jit(f)


@dataclasses.dataclass(frozen=True)
class LBFGS(_JittedStep):
    """L-BFGS (``optax.lbfgs``, ``memory`` pairs) on the deterministic training batch, with a
    backtracking (Armijo) line search that needs only batch costs (forward simulations, at most
    ``linesearch_steps`` per iteration).  ``objective``: 'mean' (minimise mean J) or 'log'
    (minimise mean log J); its value and gradient are consistent, as the line search needs."""

    memory: int = 10
    linesearch_steps: int = 12
    max_step: float = 1.0
    objective: str = "log"
    adjoint: Adjoint | None = None
    name: str = "lbfgs"

    def __post_init__(self) -> None:
        if self.objective not in ("mean", "log"):
            raise ValueError(f"LBFGS objective must be 'mean' or 'log' (got {self.objective!r})")

    @property
    def opt(self) -> optax.GradientTransformationExtraArgs:
        ls = optax.scale_by_backtracking_linesearch(max_backtracking_steps=self.linesearch_steps,
                                                    max_learning_rate=self.max_step)
        return optax.lbfgs(memory_size=self.memory, linesearch=ls)

    def _f(self, space: GainSpace) -> Callable:
        return _lbfgs_step(space, self)

    def step(self, space: GainSpace, u: dict[str, Array], opt_state: Any, train: Scenario, w: CostWeights) -> Step:
        j, aux, grad, u_next, opt_state = self._f(space)(u, opt_state, train, w)
        n_ls = int(optax.tree.get(opt_state, "num_linesearch_steps"))
        return Step(u, float(j), u_next, opt_state, _nb(train) * (1 + n_ls),
                    dict(_row(aux), grad_norm=float(optax.tree.norm(grad)), linesearch_steps=n_ls,
                         step_size=float(optax.tree.get(opt_state, "learning_rate"))))


class _Randn:
    """N(0, 1) draws for ``cma`` from a seeded NumPy Generator (picklable, so a checkpoint of the
    strategy carries its random stream: a resumed run draws what an uninterrupted one would)."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, *shape: int) -> np.ndarray:
        return self.rng.standard_normal(shape)


def _flat(u: dict[str, Array]) -> tuple[np.ndarray, Callable[[np.ndarray], dict[str, Array]]]:
    flat, unravel = jax.flatten_util.ravel_pytree(u)
    dtype = flat.dtype
    return np.asarray(flat, np.float64), lambda x: unravel(jnp.asarray(x, dtype))


@dataclasses.dataclass(frozen=True)
class CMAES:
    """CMA-ES (Hansen's reference implementation, the ``cma`` package) in the unconstrained
    coordinates u.  Each iteration asks for a population of ``popsize`` designs (default
    4 + 3 ln d), evaluates them together as one batch-last scan of popsize × B closed loops
    (:func:`population_cost`, in ``workers`` parts at once: :func:`evaluate_population`), and
    tells their mean batch costs.  The first iteration evaluates the start.  ``sigma0``: initial
    step size in u; ``seed``: its random stream; ``workers`` changes the wall time only."""

    sigma0: float = 0.5
    popsize: int | None = None
    seed: int = 0
    name: str = "cmaes"
    workers: int | None = None

    def init(self, u: dict[str, Array]) -> Any:
        import cma

        x0, _ = _flat(u)
        opts = {"seed": self.seed + 1, "verbose": -9, "randn": _Randn(self.seed)}
        if self.popsize is not None:
            opts["popsize"] = int(self.popsize)
        return {"started": False, "es": cma.CMAEvolutionStrategy(x0, float(self.sigma0), opts)}

    def warmup(self, space: GainSpace, u: dict[str, Array], opt_state: Any, train: Scenario, w: CostWeights) -> None:
        lam = opt_state["es"].popsize
        jax.block_until_ready(evaluate_population(space, broadcast(u, lam), train, w, self.workers))
        jax.block_until_ready(batch_cost(space)(u, train, w))

    def step(self, space: GainSpace, u: dict[str, Array], opt_state: Any, train: Scenario, w: CostWeights) -> Step:
        if not opt_state["started"]:
            j, aux = batch_cost(space)(u, train, w)
            return Step(u, float(j), u, {"started": True, "es": opt_state["es"]}, _nb(train), _row(aux))
        es = copy.deepcopy(opt_state["es"])  # the state passed in stays as it was (pure update)
        _, unravel = _flat(u)
        xs = es.ask()
        cand = jax.tree.map(lambda *v: jnp.stack(v), *[unravel(x) for x in xs])
        jm, aux = evaluate_population(space, cand, train, w, self.workers)
        jm = np.asarray(jm, np.float64)
        es.tell(xs, jm.tolist())
        b = int(np.argmin(jm))
        row = {"diverged_frac": float(np.mean(np.asarray(aux["diverged"])[b])),
               "rms_z1": float(np.mean(np.asarray(aux["rms_z1"])[b])),
               "pop_median_cost": float(np.median(jm)), "sigma": float(es.sigma)}
        return Step(unravel(xs[b]), float(jm[b]), unravel(es.mean), {"started": True, "es": es},
                    len(xs) * _nb(train), row)

    def payload(self, opt_state: Any) -> Any:
        return pickle.dumps(opt_state, protocol=pickle.HIGHEST_PROTOCOL)

    def restore(self, data: Any, u: dict[str, Array]) -> Any:
        return pickle.loads(data)


@dataclasses.dataclass(frozen=True)
class OnePlusOneES:
    """(1+1)-ES in the unconstrained coordinates: each iteration evaluates one candidate
    u + scale N(0, I) around the incumbent and keeps it if its batch cost is lower; after
    ``population`` candidates in a row without an improvement the scale shrinks by 0.7.  The
    first iteration evaluates the start.  (This was ``random_search``.)"""

    scale: float = 0.5
    seed: int = 0
    population: int = 8
    name: str = "random"

    def init(self, u: dict[str, Array]) -> Any:
        return {"started": False, "scale": float(self.scale), "tried": 0, "improved": False,
                "rng": np.random.default_rng(self.seed).bit_generator.state}

    def warmup(self, space: GainSpace, u: dict[str, Array], opt_state: Any, train: Scenario, w: CostWeights) -> None:
        jax.block_until_ready(batch_cost(space)(u, train, w))

    def step(self, space: GainSpace, u: dict[str, Array], opt_state: Any, train: Scenario, w: CostWeights) -> Step:
        st = dict(opt_state)
        cost = batch_cost(space)
        if not st["started"]:
            j, aux = cost(u, train, w)
            st.update(started=True, best=float(j))
            return Step(u, float(j), u, st, _nb(train), _row(aux))
        rng = np.random.default_rng()
        rng.bit_generator.state = st["rng"]
        # draws in sorted key order (the pytree order), so a restored dict draws the same
        cand = {k: u[k] + st["scale"] * jnp.asarray(rng.standard_normal(np.shape(u[k])), u[k].dtype) for k in sorted(u)}
        st["rng"] = rng.bit_generator.state
        j, aux = cost(cand, train, w)
        j = float(j)
        better = j < st["best"]
        if better:
            st.update(best=j, improved=True)
        st["tried"] += 1
        if st["tried"] == self.population:
            if not st["improved"]:
                st["scale"] *= 0.7
            st.update(tried=0, improved=False)
        return Step(cand, j, cand if better else u, st, _nb(train), dict(_row(aux), scale=st["scale"]))

    def payload(self, opt_state: Any) -> Any:
        return dict(opt_state)

    def restore(self, data: Any, u: dict[str, Array]) -> Any:
        return dict(data)


@dataclasses.dataclass(frozen=True)
class Switch:
    """Two methods in sequence: ``first`` for ``after`` iterations (or longer, with ``below``),
    then ``then`` from the best design ``first`` evaluated (e.g. CMA-ES to get away from a
    diverging start, then the gradient to descend).  Both are compiled before the first timed
    iteration.  The state says the phase:
    {"phase": 0, "k": iterations done, "best_u", "best", "inner": first's state} or
    {"phase": 1, "inner": then's state}.

    ``first_batch``: the first method sees only the first ``first_batch`` loops of the training
    batch (None: all), the second the whole batch.  Exploration then costs what a small batch
    costs, while the gradient, whose iteration grows slowly with the batch, fits more plants.  The
    batch's first loops should be a sample of the whole (a :func:`jaxdsc.montecarlo.sample` of
    ``first_batch`` plants is the first ``first_batch`` of a larger one with the same seed).  The
    costs before and after the switch are then over different batches, so at the switch the best
    iterate of :func:`optimize` starts over (``Step.rebase``): the result is the best design on
    the whole batch (a run that stops before the switch returns the first method's best on the
    first loops, with its cost there), and the history's best cost may rise at the switch.

    ``below``: a switch on the first method's progress.  None: the switch comes after exactly
    ``after`` iterations.  A cost C: it comes at the first iteration k >= ``after`` at which the
    best cost the first method evaluated is <= C, or at ``latest`` (None: never forced; the run
    may then stay with the first method to its end).  C is a training cost, so its scale is the
    problem's (docs/methods.md, "A switch on progress")."""

    first: Any = dataclasses.field(default_factory=lambda: CMAES())
    then: Any = dataclasses.field(default_factory=lambda: Gradient())
    after: int = 20
    first_batch: int | None = None
    below: float | None = None
    latest: int | None = None

    def __post_init__(self) -> None:
        if isinstance(self.after, bool) or not isinstance(self.after, int) or self.after < 1:
            raise ValueError(f"Switch.after (CLI --switch-after) must be an integer >= 1 (got {self.after!r})")
        b = self.below
        if b is not None and (isinstance(b, bool) or not isinstance(b, (int, float)) or not 0 < b < math.inf):
            raise ValueError(f"Switch.below (CLI --switch-below) must be None or a finite cost > 0 (got {b!r})")
        lt = self.latest
        if lt is not None and b is None:
            raise ValueError(f"Switch.latest (CLI --switch-latest; got {lt!r}) needs below: without it the switch "
                             "comes at after")
        if lt is not None and (isinstance(lt, bool) or not isinstance(lt, int) or lt < self.after):
            raise ValueError(f"Switch.latest (CLI --switch-latest) must be None or an integer >= after = {self.after} "
                             f"(got {lt!r})")
        fb = self.first_batch
        if fb is not None and (isinstance(fb, bool) or not isinstance(fb, int) or fb < 1):
            raise ValueError(f"Switch.first_batch must be None or an integer >= 1 (got {fb!r})")

    def _first_train(self, train: Scenario) -> Scenario:
        """The first method's batch: the first ``first_batch`` loops of ``train``."""
        if self.first_batch is None:
            return train
        if self.first_batch > _nb(train):
            raise ValueError(f"Switch.first_batch must be <= the training batch's {_nb(train)} loops "
                             f"(got {self.first_batch})")
        return jax.tree.map(lambda x: x[: self.first_batch], train)

    @property
    def name(self) -> str:
        return f"{self.first.name}+{self.then.name}"

    def init(self, u: dict[str, Array]) -> Any:
        return {"phase": 0, "k": 0, "best_u": u, "best": math.inf, "inner": self.first.init(u)}

    def warmup(self, space: GainSpace, u: dict[str, Array], opt_state: Any, train: Scenario, w: CostWeights) -> None:
        if opt_state["phase"] == 0:
            self.first.warmup(space, u, opt_state["inner"], self._first_train(train), w)
            self.then.warmup(space, u, self.then.init(u), train, w)
        else:
            self.then.warmup(space, u, opt_state["inner"], train, w)

    def _due(self, st: dict[str, Any]) -> bool:
        """Whether the first phase ends before this iteration (``st``: the phase-0 state)."""
        if st["k"] < self.after:
            return False
        return self.below is None or st["best"] <= self.below or (self.latest is not None and st["k"] >= self.latest)

    def step(self, space: GainSpace, u: dict[str, Array], opt_state: Any, train: Scenario, w: CostWeights) -> Step:
        if opt_state["phase"] == 1 or self._due(opt_state):
            switch = opt_state["phase"] == 0
            if switch:  # the second method's first step, from the first's best
                u = opt_state["best_u"]
                opt_state = {"phase": 1, "inner": self.then.init(u)}
            r = self.then.step(space, u, opt_state["inner"], train, w)
            return r._replace(opt_state={"phase": 1, "inner": r.opt_state}, row=dict(r.row, phase=1.0),
                              rebase=switch and self.first_batch is not None)
        r = self.first.step(space, u, opt_state["inner"], self._first_train(train), w)
        better = r.cost < opt_state["best"]
        st = {"phase": 0, "k": opt_state["k"] + 1, "best_u": r.u_eval if better else opt_state["best_u"],
              "best": r.cost if better else opt_state["best"], "inner": r.opt_state}
        return r._replace(opt_state=st, row=dict(r.row, phase=0.0))

    def payload(self, opt_state: Any) -> Any:
        if opt_state["phase"] == 1:
            return {"phase": 1, "inner": self.then.payload(opt_state["inner"])}
        return dict(opt_state, best_u={k: np.asarray(v) for k, v in opt_state["best_u"].items()},
                    inner=self.first.payload(opt_state["inner"]))

    def restore(self, data: Any, u: dict[str, Array]) -> Any:
        if data["phase"] == 1:
            return {"phase": 1, "inner": self.then.restore(data["inner"], u)}
        return dict(data, best_u={k: jnp.asarray(v) for k, v in data["best_u"].items()},
                    inner=self.first.restore(data["inner"], u))


METHODS = ("adam", "lbfgs", "cmaes", "random", "cmaes+adam")


def make_method(name: str, **kw: Any) -> Any:
    """A method object by its CLI name: 'adam' (:class:`Gradient` with :func:`make_optimizer`;
    keywords lr, iters, clip, and :class:`Gradient`'s), 'lbfgs' (:class:`LBFGS`), 'cmaes' (:class:`CMAES`),
    'random' (:class:`OnePlusOneES`), 'cmaes+adam' (:class:`Switch`: CMA-ES with the keywords
    sigma0, popsize, seed for ``after`` iterations on the first ``first_batch`` loops, or until
    ``below`` and at the latest ``latest``, then 'adam' with the others)."""
    if name == "cmaes+adam":
        first = CMAES(**{k: kw.pop(k) for k in ("sigma0", "popsize", "seed") if k in kw})
        sw = {k: kw.pop(k) for k in ("after", "first_batch", "below", "latest") if k in kw}
        return Switch(first, make_method("adam", **kw), **sw)
    if name == "adam":
        opt = make_optimizer(kw.pop("lr", 0.1), kw.pop("iters", 100), kw.pop("clip", 1.0))
        return Gradient(opt=opt, **kw)
    cls = {"lbfgs": LBFGS, "cmaes": CMAES, "random": OnePlusOneES}.get(name)
    if cls is None:
        raise ValueError(f"unknown method {name!r}; allowed: {list(METHODS)}")
    return cls(**kw)


def _as_method(method: Any) -> Any:
    """A method object from a method object, its name, an optax transformation (:class:`Gradient`
    with it) or None (the default :class:`Gradient`)."""
    if method is None:
        return Gradient()
    if isinstance(method, str):
        return make_method(method)
    if isinstance(method, optax.GradientTransformation):
        return Gradient(opt=method)
    return method


def start_point(space: GainSpace, sc: Scenario | Gains) -> dict[str, Array]:
    """u of a starting design: an unbatched scenario (its gains, made explicit for ``space``) or gains."""
    g = space.explicit(sc).gains if isinstance(sc, Scenario) else sc
    return space.to_unconstrained(as_float(g))


def init(space: GainSpace, start: Scenario | Gains, method: Any = None) -> TuneState:
    """The tuning state before the first iteration.  ``start``: the starting design (a scenario,
    whose gains are made explicit for ``space``, or gains); ``method``: as in :func:`optimize`."""
    u = start_point(space, start)
    m = _as_method(method)
    return TuneState(it=0, u=u, opt_state=m.init(u), best_u=u, best_cost=float("inf"), stale=0, history=[])


def optimize(
    space: GainSpace,
    train: Scenario,
    weights: CostWeights,
    iters: int,
    method: Any = None,
    state: TuneState | None = None,
    patience: int = 20,
    callback: Callable[[TuneState, dict[str, float]], None] | None = None,
    *,
    budget_s: float | None = None,
) -> TuneState:
    """Run (or continue) the optimisation from ``state`` (None: :func:`init` at the batch's first
    design) up to ``iters`` iterations.

    method: a method object (:class:`Gradient`, :class:`LBFGS`, :class:`CMAES`,
    :class:`OnePlusOneES`), its name (:func:`make_method`), an optax transformation
    (:class:`Gradient` with it) or None (the default :class:`Gradient`).
    budget_s: stop once the wall time spent in iterations (``state.wall_s``, summed over resumed
    sessions) reaches this many seconds.  Compilation is excluded: before the first timed
    iteration of a call each program is compiled and run once, and that time goes to
    ``state.compile_s``.  Early stopping after ``patience`` iterations without a 0.1 %
    improvement of the best batch cost.  ``callback(state, row)`` runs after each iteration
    (checkpointing, progress).  Each history row has iter, cost (of the design evaluated),
    best_cost, wall_s, sims.  Deterministic: the same inputs give the same iterates (so a
    resumed run ends identically).
    """
    m = _as_method(method)
    space.check(train)
    train = space.explicit(train)
    if state is None:
        state = init(space, jax.tree.map(lambda x: x[0], train), m)

    def more(st: TuneState) -> bool:
        return st.it < iters and st.stale < patience and (budget_s is None or st.wall_s < budget_s)

    if more(state):
        t0 = time.perf_counter()
        m.warmup(space, state.u, state.opt_state, train, weights)
        state = state._replace(compile_s=state.compile_s + time.perf_counter() - t0)
    while more(state):
        t0 = time.perf_counter()
        r = m.step(space, state.u, state.opt_state, train, weights)
        wall = state.wall_s + time.perf_counter() - t0
        if r.rebase:  # the costs from here on are over another batch: the best starts over
            state = state._replace(best_cost=math.inf)
        improved = r.cost < state.best_cost * (1 - 1e-3)
        best = r.cost < state.best_cost
        row = {"iter": state.it, "cost": r.cost, **r.row, "best_cost": min(r.cost, state.best_cost),
               "wall_s": wall, "sims": state.sims + r.sims}
        state = TuneState(
            it=state.it + 1,
            u=r.u_next,
            opt_state=r.opt_state,
            best_u=r.u_eval if best else state.best_u,
            best_cost=min(r.cost, state.best_cost),
            stale=0 if improved else state.stale + 1,
            history=state.history + [row],
            wall_s=wall,
            compile_s=state.compile_s,
            sims=state.sims + r.sims,
            last_eval=r.u_eval,
        )
        if callback is not None:
            callback(state, row)
    return state


def state_to_payload(state: TuneState, method: Any) -> dict[str, Any]:
    """A picklable dict of a TuneState (arrays as NumPy; the method's state by ``method.payload``:
    the optax state as its list of leaves, so the pickle holds no optax classes)."""
    np_tree = functools.partial(jax.tree.map, np.asarray)
    return {"it": int(state.it), "u": np_tree(state.u), "opt": method.payload(state.opt_state),
            "best_u": np_tree(state.best_u), "best_cost": float(state.best_cost), "stale": int(state.stale),
            "history": [dict(r) for r in state.history], "wall_s": float(state.wall_s),
            "compile_s": float(state.compile_s), "sims": int(state.sims)}


def state_from_payload(d: Mapping[str, Any], method: Any) -> TuneState:
    """Inverse of :func:`state_to_payload`; ValueError if the saved method state does not fit."""
    u = {k: jnp.asarray(v) for k, v in d["u"].items()}
    saved = d["opt"] if "opt" in d else d["opt_leaves"]  # "opt_leaves": checkpoints of the Adam-only tuner
    return TuneState(it=int(d["it"]), u=u, opt_state=method.restore(saved, u),
                     best_u={k: jnp.asarray(v) for k, v in d["best_u"].items()}, best_cost=float(d["best_cost"]),
                     stale=int(d["stale"]), history=[dict(r) for r in d["history"]],
                     wall_s=float(d.get("wall_s", 0.0)), compile_s=float(d.get("compile_s", 0.0)),
                     sims=int(d.get("sims", 0)))


def one_plus_one_es(
    space: GainSpace,
    train: Scenario,
    weights: CostWeights,
    base: Gains | Scenario,
    n_evals: int,
    seed: int = 0,
    scale: float = 0.5,
    population: int = 8,
) -> tuple[dict[str, Array], list[float]]:
    """:class:`OnePlusOneES` for ``n_evals`` batch-cost evaluations (each simulates the whole
    training batch, like one gradient iteration's forward pass; the first is the start ``base``).
    Returns (best u, best cost after each evaluation)."""
    st = optimize(space, train, weights, n_evals, state=init(space, base, OnePlusOneES(scale, seed, population)),
                  patience=n_evals + 1, method=OnePlusOneES(scale, seed, population))
    return st.best_u, [r["best_cost"] for r in st.history]


random_search = one_plus_one_es  # the earlier name


def gains_to_dict(g: Gains) -> dict[str, Any]:
    """JSON-friendly dict of a Gains pytree (optional fields that are None are left out; a traced
    rule base as {"centres": [...], "widths": [...]}, one nested list per approximator)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(g):
        v = getattr(g, f.name)
        if v is None:
            continue
        if isinstance(v, fuzzy.RuleParams):
            out[f.name] = {"centres": [np.asarray(x).tolist() for x in v.centres],
                           "widths": [np.asarray(x).tolist() for x in v.widths]}
        else:
            out[f.name] = np.asarray(v).tolist()
    return out


def gains_from_dict(d: Mapping[str, Any], like: Any) -> Any:
    """Inverse of :func:`gains_to_dict` (missing fields are taken from ``like``)."""
    known = {f.name for f in dataclasses.fields(like)}
    bad = set(d) - known
    if bad:
        raise ValueError(f"unknown gain field(s) {sorted(bad)}")
    dtype = jnp.asarray(jax.tree.leaves(like)[0]).dtype
    ch: dict[str, Any] = {}
    for k, v in d.items():
        if k == "rules":
            if not isinstance(v, Mapping) or set(v) != {"centres", "widths"}:
                raise ValueError("gains field 'rules' must be {'centres': [...], 'widths': [...]}")
            ch[k] = fuzzy.RuleParams(centres=tuple(jnp.asarray(x, dtype) for x in v["centres"]),
                                     widths=tuple(jnp.asarray(x, dtype) for x in v["widths"]))
        else:
            ch[k] = jnp.asarray(v, dtype)
    return like.replace(**ch)


def design_dict(space: GainSpace, g: Gains) -> dict[str, Any]:
    """The tuned part of a design as JSON-friendly values (for logs): the named gains, the rule
    base ('rules'/'rules_input') and θ̂(0)."""
    full = gains_to_dict(g)
    return {n: full["rules" if n in ("rules", "rules_input") else n] for n in space.names}


def tune_design(
    sc: Scenario,
    uncertainty: Any = None,
    budget_s: float | None = 60.0,
    batch: int = 8,
    horizon: float = 5.0,
    dt: float = 5e-4,
    seed: int = 0,
    names: tuple[str, ...] | None = None,
    bounds: tuple[tuple[str, float, float], ...] = (),
    method: str = "cmaes",
    patience: int = 20,
    iters: int = 10**6,
    weights: CostWeights | None = None,
) -> tuple[Any, dict[str, Any]]:
    """Tune the design of ``sc``'s controller as the tuning CLI does by default, in one call.

    Training set: ``batch`` plants drawn from ``uncertainty`` (a :class:`~jaxdsc.montecarlo.Uncertainty`)
    with ``seed``, or the nominal plant alone when ``uncertainty`` is None; ``horizon`` s at step ``dt``.
    names: the tuned parameters (default :func:`default_names` of the controller); bounds: overrides of
    their tuning bounds; method: :func:`make_method` name (CMA-ES with σ0 = 0.5 and the default
    population; (1+1)-ES with scale 0.5; Adam / L-BFGS with their defaults; cmaes+adam: both); budget_s, patience, iters:
    when to stop (:func:`optimize`).  Returns (the best design's gains, info: names, d, iterations,
    wall_s, compile_s, train_cost_start, train_cost_best), the gains as full gains of ``sc`` (unbatched).
    """
    from . import montecarlo  # studies layer: sampling the training plants

    train_sc = as_float(sc.with_config(dt=dt, t_final=horizon))
    if uncertainty is None:
        train = jax.tree.map(lambda x: jnp.asarray(x)[None], train_sc)
    else:
        train = montecarlo.sample(train_sc, uncertainty, jnp.arange(batch), seed)
    space = GainSpace(names=names or default_names(sc.controller), bounds=bounds)
    train = space.explicit(train)
    base = jax.tree.map(lambda x: x[0], train.gains)
    kw = {"cmaes": {"sigma0": 0.5, "popsize": None, "seed": seed}, "random": {"scale": 0.5, "seed": seed},
          "cmaes+adam": {"sigma0": 0.5, "seed": seed}}
    st = optimize(space, train, as_float(weights if weights is not None else CostWeights()), iters=iters,
                  method=make_method(method, **kw.get(method, {})), budget_s=budget_s, patience=patience)
    info = {"names": list(space.names), "d": space.size(st.best_u), "iterations": st.it,
            "wall_s": round(st.wall_s, 1), "compile_s": round(st.compile_s, 1),
            "train_cost_start": st.history[0]["cost"], "train_cost_best": st.best_cost}
    return space.to_gains(st.best_u, base), info
