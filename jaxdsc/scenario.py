"""Scenario: plant + reference + gains + initial state + simulation settings, and its validation.

Three kinds of data (see the developers' brief):

* plant parameters (:class:`~jaxdsc.plants.PlantParams`) and the reference — traced, vmappable;
* controller gains (:class:`~jaxdsc.controller.Gains`) — traced, differentiated by the tuner;
* static configuration (:class:`SimConfig`, the :class:`~jaxdsc.plants.Plant` callables, the
  fuzzy rule base) — hashable, passed to ``jax.jit`` as static.

Validation happens here, in Python, before anything is traced: every problem raises a
``ValueError`` that names the field and the allowed range.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import delay, plants
from ._checks import check_shape, np_value
from ._pytree import pytree_dataclass, static_field
from .controller import Gains
from .controllers import DSC
from .fuzzy import FuzzyRules
from .plants import Plant, PlantParams
from .reference import SumOfSines

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static simulation settings.

    dt:          integration step h (s), fixed-step RK4 (S-9).
    t_final:     horizon (s); a multiple of ``record_dt``.
    record_dt:   spacing of the record grid (s); a multiple of ``dt`` (default 10 ms, S-9).
    projection:  apply the ĉ projection of S-8 (preset ``yue2017``); False is the literal paper.
    divergence_bound: a trajectory is flagged diverged once any |state| or |v| exceeds this,
                 or a value is not finite, or ĉ <= 0.
    transient:   start (s) of the "after the transient" window of the metrics and the cost;
                 None means t_final / 2 (25 s on the paper's 50 s horizon).
    noise_dt:    sample period (s) of the measurement noise (a multiple of ``dt``): each noise
                 sample is held for ``noise_dt`` (a sampled sensor); used only when the
                 scenario has ``noise`` (default 1 ms).
    smooth_vdot: smoothing width (v units per s) of |dv/dt| in the backlash law (12):
                 |v̇| -> sqrt(v̇² + s²) - s.  0 (default) is the exact model; > 0 is a training
                 surrogate only (``tune.Gradient(smooth_vdot=...)``), never an evaluation.
    smooth_chat: width (ĉ units) of a sigmoid gate in place of the ĉ projection's gate of S-8
                 (``controller.c_hat_rhs``: one half on the floor, so it is another
                 discretisation of the projection rather than the exact one as the width -> 0).
                 0 (default) is exact; a training surrogate only, like ``smooth_vdot``.
    """

    dt: float = 2.5e-4
    t_final: float = 50.0
    record_dt: float = 0.01
    projection: bool = True
    divergence_bound: float = 1e6
    transient: float | None = None
    noise_dt: float = 1e-3
    smooth_vdot: float = 0.0
    smooth_chat: float = 0.0

    @property
    def noise_stride(self) -> int:
        return max(1, int(round(self.noise_dt / self.dt)))

    @property
    def steps(self) -> int:
        return int(round(self.t_final / self.dt))

    @property
    def stride(self) -> int:
        return int(round(self.record_dt / self.dt))

    @property
    def transient_time(self) -> float:
        return 0.5 * self.t_final if self.transient is None else float(self.transient)

    @property
    def n_records(self) -> int:
        return self.steps // self.stride + 1

    @property
    def stroke_width(self) -> float:
        """Smoothing width of the backlash stroke |Δv| per step (v units): ``smooth_vdot · dt``,
        0 for the exact model (``hysteresis.segment``'s ``width``).  The RK4 mid stages see about half a
        step's stroke, so there the same width rounds the kink relatively more (a surrogate either way)."""
        return self.smooth_vdot * self.dt


@pytree_dataclass
class ControllerInit:
    """Initial values of the controller states (S-7.4); α_i(0) = α_{i,d}(0) is derived (51).

    x_hat0 (n,), theta0 (n, Q), beta0 (), eps0 (), omega0 (n-1,), c0 () = ĉ(0) = ĉ_0 (> 0),
    phi0 () = φ(v(0)) (A11).
    """

    x_hat0: Array
    theta0: Array
    beta0: Array
    eps0: Array
    omega0: Array
    c0: Array
    phi0: Array


@pytree_dataclass
class MeasurementNoise:
    """Additive Gaussian noise on the measured output: the controller and the observer see
    y_m(t) = y(t) + std n_j, with n_j ~ N(0, 1) i.i.d., held for ``config.noise_dt`` seconds
    (sample j covers t in [j noise_dt, (j+1) noise_dt)).  The plant and the metrics use the
    true y.  std () in the units of y; key (2,) uint32 raw PRNG key (``jax.random.PRNGKey``),
    one per closed loop, so a batch carries independent streams."""

    std: Array
    key: Array

    @staticmethod
    def create(std: float | Array, seed: int | Array) -> MeasurementNoise:
        return MeasurementNoise(std=jnp.asarray(std, jnp.result_type(float)),
                                key=jax.random.PRNGKey(seed))


@pytree_dataclass
class Scenario:
    """One closed loop: ``plant`` (static), ``params``, ``reference``, ``gains``, initial plant
    state ``x0`` (n,), constant pre-history ``history`` (n,) for t < 0, controller ``init``,
    static fuzzy ``rules``, optional measurement ``noise`` (None: noise-free, nothing traced),
    static ``config`` and the static ``controller`` (:mod:`jaxdsc.controllers`; default the paper's
    DSC), whose gains type ``gains`` must be.  Immutable; use ``.replace``.
    """

    params: PlantParams
    reference: SumOfSines
    gains: Gains | Any
    x0: Array
    history: Array
    init: ControllerInit
    plant: Plant = static_field()
    rules: FuzzyRules = static_field()
    noise: MeasurementNoise | None = None
    config: SimConfig = static_field(default_factory=SimConfig)
    controller: Any = static_field(default=DSC)

    @property
    def n(self) -> int:
        return self.plant.n

    def with_noise(self, std: float, seed: int = 0, noise_dt: float | None = None) -> Scenario:
        """A copy with measurement noise of standard deviation ``std`` on y (seeded; see
        :class:`MeasurementNoise`); ``noise_dt`` changes its sample-and-hold period (s)."""
        sc = self.replace(noise=MeasurementNoise.create(std, seed))
        return sc if noise_dt is None else sc.with_config(noise_dt=float(noise_dt))

    def with_config(self, **changes: Any) -> Scenario:
        """A copy with fields of :class:`SimConfig` changed (e.g. ``dt=2e-4, t_final=10``)."""
        allowed = {f.name for f in dataclasses.fields(SimConfig)}
        bad = set(changes) - allowed
        if bad:
            raise ValueError(f"unknown simulation setting(s) {sorted(bad)}; allowed: {sorted(allowed)}")
        return self.replace(config=dataclasses.replace(self.config, **changes))


# ----------------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------------

def validate_config(cfg: SimConfig) -> None:
    """Check the static settings (dt, horizon, record grid)."""
    for name in ("dt", "t_final", "record_dt", "divergence_bound"):
        val = getattr(cfg, name)
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a finite number > 0 (got {val!r})")
    if cfg.dt > cfg.record_dt:
        raise ValueError(f"dt ({cfg.dt}) must be <= record_dt ({cfg.record_dt})")
    if abs(cfg.stride * cfg.dt - cfg.record_dt) > 1e-9 * max(1.0, cfg.record_dt):
        raise ValueError(f"record_dt ({cfg.record_dt}) must be an integer multiple of dt ({cfg.dt})")
    n_rec = cfg.t_final / cfg.record_dt
    if abs(n_rec - round(n_rec)) > 1e-6 or round(n_rec) < 1:
        raise ValueError(
            f"t_final ({cfg.t_final}) must be a positive integer multiple of record_dt ({cfg.record_dt})"
        )
    nd = cfg.noise_dt
    if not (isinstance(nd, (int, float)) and math.isfinite(nd) and nd > 0):
        raise ValueError(f"noise_dt must be a finite number > 0 (got {nd!r})")
    if abs(cfg.noise_stride * cfg.dt - nd) > 1e-9 * max(1.0, nd):
        raise ValueError(f"noise_dt ({nd}) must be an integer multiple of dt ({cfg.dt})")
    for name in ("smooth_vdot", "smooth_chat"):
        val = getattr(cfg, name)
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val >= 0):
            raise ValueError(f"{name} must be a finite number >= 0 (got {val!r}; 0 = the exact model)")
    tr = cfg.transient_time
    if not (math.isfinite(tr) and 0 <= tr < cfg.t_final):
        raise ValueError(f"transient must be in [0, t_final) = [0, {cfg.t_final}) s (got {cfg.transient})")


def validate(sc: Scenario, batch: tuple[int, ...] = ()) -> None:
    """Check a scenario (or a stacked batch with leading shape ``batch``) before tracing.

    Raises ``ValueError`` naming the field and its allowed range.
    """
    cfg = sc.config
    validate_config(cfg)
    n, q = sc.plant.n, sc.rules.n_rules
    ini = sc.init
    for name, shape in {"x_hat0": (n,), "theta0": (n, q), "beta0": (), "eps0": (), "omega0": (n - 1,),
                        "c0": (), "phi0": ()}.items():
        if name == "theta0" and np.shape(ini.theta0)[len(batch):] != (n, q):
            raise ValueError(
                f"init.theta0 has shape {np.shape(ini.theta0)[len(batch):]}, expected (n, Q) = ({n}, {q}): "
                f"θ̂ length must equal the rule count Q = {q}"
            )
        check_shape(f"init.{name}", getattr(ini, name), shape, batch)
    sc.controller.validate(sc, batch)  # the gains (and anything else the controller needs)
    check_shape("x0", sc.x0, (n,), batch)
    check_shape("history", sc.history, (n,), batch)
    hp = sc.params.hysteresis
    for name in ("alpha", "c", "B1"):
        check_shape(f"params.hysteresis.{name}", getattr(hp, name), (), batch)
    ref = sc.reference
    m = np.shape(ref.amplitude)[len(batch):]
    for name in ("amplitude", "frequency", "phase"):
        check_shape(f"reference.{name}", getattr(ref, name), m, batch)
    check_shape("reference.offset", ref.offset, (), batch)
    if sc.noise is not None:
        check_shape("noise.std", sc.noise.std, (), batch)
        check_shape("noise.key", sc.noise.key, (2,), batch)
        if np_value(sc.noise.key).dtype != np.uint32:
            raise ValueError("noise.key must be a uint32 PRNG key (jax.random.PRNGKey(seed))")
    bad = violations(sc, batch)
    if bad is not None:
        raise ValueError(bad[1] + (f" (sample {bad[0]} of the batch)" if batch else ""))


def _finite_leaves(sc: Scenario) -> list[tuple[str, Any]]:
    """(name, leaf) of every traced value a scenario's rows must hold finite (the gains are the
    controller's to check)."""
    hp, ref = sc.params.hysteresis, sc.reference
    out = [(f"init.{f.name}", getattr(sc.init, f.name)) for f in dataclasses.fields(sc.init)
           if getattr(sc.init, f.name) is not None]
    out += [("x0", sc.x0), ("history", sc.history)]
    out += [(f"params.hysteresis.{k}", getattr(hp, k)) for k in ("alpha", "c", "B1")]
    out += [(f"params.coeffs[{k!r}]", v) for k, v in sc.params.coeffs.items()]
    out += [(f"reference.{k}", getattr(ref, k)) for k in ("amplitude", "frequency", "phase", "offset")]
    if sc.noise is not None:
        out.append(("noise.std", sc.noise.std))
    return out


def violations(sc: Scenario, batch: tuple[int, ...] = ()) -> tuple[int, str] | None:
    """The first row of a scenario (or of a stacked batch with leading shape ``batch``; rows
    counted in C order) whose values break a range constraint, and why; None when every row is
    valid.  The one place these rules live: :func:`validate`, the Monte Carlo runner, the open-loop
    delay check and the uncertainty-spec check raise from it.  Vectorised (NumPy, plus one
    cached jitted delay scan per plant / horizon / batch rank).

    The rules: finite initial state, history, plant parameters, reference and noise level;
    hysteresis α > 0, c > 0 and c > B1 (eq. (12)); ĉ(0) > 0, and ĉ(0) ≥ c_min when the projection is
    on and the design has a c_min; noise std ≥ 0; every delay in [0, plant.max_delay] on the step
    grid of the horizon.  Shapes are :func:`validate`'s business (this assumes them).
    """
    b = int(np.prod(batch, dtype=np.int64))

    def rows(x: Any) -> np.ndarray:
        return np_value(x).reshape(b, -1)

    def first(ok: np.ndarray) -> int:
        return int(np.flatnonzero(~ok)[0])

    for name, leaf in _finite_leaves(sc):
        fin = np.all(np.isfinite(rows(leaf)), axis=1)
        if not fin.all():
            return first(fin), f"{name} must be finite (contains NaN or inf)"
    hp = sc.params.hysteresis
    alpha, c, b1 = (rows(x)[:, 0] for x in (hp.alpha, hp.c, hp.B1))
    for what, ok in (("params.hysteresis.alpha must be > 0", alpha > 0), ("params.hysteresis.c must be > 0", c > 0),
                     ("params.hysteresis: c must be > B1 (eq. (12))", c > b1)):
        if not ok.all():
            j = first(ok)
            return j, f"{what} (alpha = {alpha[j]:.6g}, c = {c[j]:.6g}, B1 = {b1[j]:.6g})"
    c0 = rows(sc.init.c0)[:, 0]
    if not (c0 > 0).all():
        return first(c0 > 0), "init.c0 (ĉ(0)) must be > 0"
    c_min = getattr(sc.gains, "c_min", None)
    if sc.config.projection and c_min is not None:  # the adaptive designs' ĉ projection (S-8)
        cm = np.broadcast_to(np_value(c_min), np.shape(sc.init.c0)).reshape(b)
        if not (c0 >= cm).all():
            return first(c0 >= cm), "init.c0 (ĉ(0)) must be >= gains.c_min when the projection is on"
    if sc.noise is not None:
        std = rows(sc.noise.std)[:, 0]
        if not (std >= 0).all():
            return first(std >= 0), "noise.std must be >= 0; allowed range [0, inf)"
    plant, cfg = sc.plant, sc.config
    if plant.n_disc + plant.n_dist == 0:
        return None
    lo, hi = (np_value(x) for x in delay_range(sc.params.coeffs, plant, cfg.steps, float(cfg.dt), len(batch)))
    return delay_violation(plant, lo.reshape(b, -1), hi.reshape(b, -1), "[0, t_final]")


def delay_violation(plant: Plant, lo: np.ndarray, hi: np.ndarray, where: str) -> tuple[int, str] | None:
    """The first row of per-row delay ranges ``lo``, ``hi`` (rows, channels), discrete channels
    first, that leaves [0, plant.max_delay] on the time grid ``where``, and why."""
    names = [f"discrete delay {j}" for j in range(plant.n_disc)] + [f"distributed delay {k}" for k in range(plant.n_dist)]
    for j, name in enumerate(names):
        for ok, what in ((np.isfinite(lo[:, j]) & np.isfinite(hi[:, j]), f"is not finite on {where}"),
                         (lo[:, j] >= 0, f"goes negative on {where}"),
                         (hi[:, j] <= plant.max_delay * (1 + 1e-6),
                          f"is longer than the history buffer (plant.max_delay = {plant.max_delay} s)")):
            if not ok.all():
                r = int(np.flatnonzero(~ok)[0])
                return r, (f"{name} of plant {plant.name!r} {what} (range [{lo[r, j]:.4g}, {hi[r, j]:.4g}] s); "
                           f"allowed range [0, {plant.max_delay}] s")
    return None


@functools.partial(jax.jit, static_argnames=("plant", "steps", "dt", "n_batch"))
def delay_range(coeffs: Any, plant: Plant, steps: int, dt: float, n_batch: int = 0) -> tuple[Array, Array]:
    """(min, max) of every delay channel over the step grid t_k = k h, k = 0..steps.

    ``coeffs`` may carry ``n_batch`` leading batch axes; returns two (*batch, n_ch) arrays.
    Jitted once per plant / horizon / batch rank (the values are traced).
    """
    blk = 1024
    n_blk = steps // blk + 1
    n_ch = plant.n_disc + plant.n_dist

    def one(c: Any) -> tuple[Array, Array]:
        def body(carry: tuple[Array, Array], i: Array) -> tuple[tuple[Array, Array], None]:
            t = jnp.minimum(i * blk + jnp.arange(blk), steps).astype(jnp.result_type(float)) * dt
            d = jax.vmap(lambda tt: plants.delays(plant, c, tt))(t)
            return (jnp.minimum(carry[0], d.min(0)), jnp.maximum(carry[1], d.max(0))), None

        init = (jnp.full((n_ch,), jnp.inf), jnp.full((n_ch,), -jnp.inf))
        return jax.lax.scan(body, init, jnp.arange(n_blk))[0]

    for _ in range(n_batch):
        one = jax.vmap(one)
    return one(coeffs)


def history_length(sc: Scenario) -> int:
    """Static ring-buffer length for this scenario's plant and step."""
    return delay.buffer_length(sc.plant.max_delay, sc.config.dt)


def as_float(tree: Any) -> Any:
    """Cast every leaf to the default float dtype (float32, or float64 under jax_enable_x64);
    uint32 leaves (PRNG keys) are kept."""
    dtype = jnp.result_type(float)

    def cast(x: Any) -> Any:
        x = jnp.asarray(x)
        return x if x.dtype == jnp.uint32 else x.astype(dtype)  # PRNG keys stay keys

    return jax.tree.map(cast, tree)


def stack(scenarios: list[Scenario]) -> Scenario:
    """Stack scenarios that differ only in array values along a new leading axis.

    All members must share the plant, rule base, config and every array shape.
    """
    if not scenarios:
        raise ValueError("stack: need at least one scenario")
    s0 = scenarios[0]
    t0 = jax.tree.structure(s0)
    shapes0 = [np.shape(x) for x in jax.tree.leaves(s0)]
    for i, s in enumerate(scenarios[1:], 1):
        if jax.tree.structure(s) != t0:
            raise ValueError(
                f"stack: scenario {i} differs from scenario 0 in its static parts "
                "(plant, rules, config, controller) or tree structure; only array values may differ"
            )
        shapes = [np.shape(x) for x in jax.tree.leaves(s)]
        if shapes != shapes0:
            raise ValueError(f"stack: scenario {i} has array shapes different from scenario 0")
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *scenarios)


def broadcast(tree: Any, n: int) -> Any:
    """Every leaf of ``tree`` repeated along a new leading axis of length ``n`` (a broadcast view:
    e.g. one set of gains for every sample of a batch)."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), tree)


def batch_shape(sc: Scenario) -> tuple[int, ...]:
    """Leading batch shape of a (possibly stacked) scenario, read off x0."""
    return tuple(np.shape(sc.x0)[:-1])
