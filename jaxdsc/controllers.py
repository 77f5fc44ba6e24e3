"""Controllers as a choice: the protocol the closed loop runs, and its three implementations.

A controller is a static, hashable object (``Scenario.controller``) whose methods are pure
functions of the scenario's traced parts (``sc.gains``, ``sc.init``, ``sc.reference``) and of
its own state pytree.  The loop (:mod:`jaxdsc.sim`), the cost, the tuner and Monte Carlo call
only these methods, so they work for any controller without knowing which:

=================  ==============================================================================
``prepare(g)``     per-run constants of the gains (computed once per run, vmappable over gains)
``init(sc, y, t)`` controller state at t = 0 from the measured output y(0)
``output(sc, cs, y, t)``  control v and the intermediate signals ``aux`` (y: measured output)
``derivatives(sc, prep, cs, aux, y, v)``  time derivative of the state (same pytree as cs)
``project(sc, cs)``  applied after every RK4 step (e.g. the ĉ projection, S-8)
``invalid(cs)``    per trajectory: the state left its domain (counts as divergence)
``observe(cs, aux)``  the controller's record fields (names in ``record_fields``)
``validate(sc, batch)``  checks of the gains / initial values before tracing (ValueError)
=================  ==============================================================================

``bounds`` are the tuning bounds of the gains (positive, log-scaled by :class:`jaxdsc.tune.GainSpace`),
``default_tuned`` the gains tuned by default.  Implementations: :data:`DSC` (the paper's design,
:mod:`jaxdsc.controller`), :data:`BACKSTEPPING` (exact derivatives by AD,
:mod:`jaxdsc.backstepping`) and :data:`PID` (:mod:`jaxdsc.pid`).  :func:`get` looks one up by name.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from . import _ops, backstepping, controller, fuzzy, pid
from ._checks import check_finite, check_shape, np_value
from .controller import ControllerState, Gains

if TYPE_CHECKING:  # pragma: no cover
    from .scenario import Scenario

Array = jax.Array

# Tuning bounds of the adaptive designs' gains (shared by DSC and backstepping).
ADAPTIVE_BOUNDS: dict[str, tuple[float, float]] = {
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
    # peak of v.  Its upper bound must stay <= ĉ(0) (5 in yue2017); the tuner checks it.
    "c_min": (0.05, 2.5),
}
ADAPTIVE_TUNED = ("lam", "tau", "gamma", "sigma_theta", "sigma_beta", "sigma_c", "sigma_eps")

PID_BOUNDS: dict[str, tuple[float, float]] = {
    "kp": (0.1, 1e4),
    "ki": (1e-2, 1e5),
    "kd": (1e-3, 1e3),
    "tf": (2e-3, 1.0),  # >= 4 steps of the training dt (5e-4 s): the derivative filter stays resolved
    "kaw": (1e-2, 1e3),
    "v_max": (1.0, 100.0),
}

_POSITIVE_GAINS = (
    "lam", "tau", "gamma", "sigma_theta", "sigma_omega", "sigma_beta", "sigma_c", "sigma_eps",
    "kappa", "ell", "varsigma", "eps", "c_min",
)

_ADAPTIVE_RECORDS = ("x_hat", "c_hat", "beta1_hat", "eps1_hat", "theta_hat_norm", "z", "alpha", "omega_hat")


def _theta0(sc: Scenario) -> Array:
    return sc.init.theta0 if sc.gains.theta0 is None else sc.gains.theta0  # θ̂(0) may be a design parameter


def _validate_adaptive(sc: Scenario, batch: tuple[int, ...]) -> None:
    """Gains and initial values of the adaptive fuzzy designs (S-6, S-7.4)."""
    n, q = sc.plant.n, sc.rules.n_rules
    g = sc.gains
    if not isinstance(g, Gains):
        raise ValueError(f"controller {sc.controller.name!r} needs gains of type jaxdsc.Gains (got {type(g).__name__})")
    shapes = {
        "lam": (n,), "tau": (n - 1,), "gamma": (n,), "sigma_theta": (n,), "sigma_omega": (n - 1,),
        "sigma_beta": (), "sigma_c": (), "sigma_eps": (), "kappa": (), "ell": (), "varsigma": (),
        "eps": (), "P": (n, n), "K": (n,), "c_min": (),
    }
    for name in ("gamma", "sigma_theta"):  # one value per approximator, or one per rule (61)
        if np.shape(getattr(g, name))[len(batch):] == (n, q):
            shapes[name] = (n, q)
    for name, shape in shapes.items():
        check_shape(f"gains.{name}", getattr(g, name), shape, batch)
        check_finite(f"gains.{name}", getattr(g, name))
    if g.theta0 is not None:
        check_shape("gains.theta0", g.theta0, (n, q), batch)
        check_finite("gains.theta0", g.theta0)
    if g.rules is not None:
        dims = fuzzy.input_dims(n)
        for part in ("centres", "widths"):
            arrs = getattr(g.rules, part)
            if len(arrs) != len(dims):
                raise ValueError(f"gains.rules.{part} must hold {len(dims)} arrays (ψ_1..ψ_{n}, ψ_Z), got {len(arrs)}")
            for a, (arr, d) in enumerate(zip(arrs, dims, strict=True)):
                check_shape(f"gains.rules.{part}[{a}]", arr, (d, q), batch)
                check_finite(f"gains.rules.{part}[{a}]", arr)
                if part == "widths" and not np.all(np_value(arr) > 0):
                    raise ValueError(f"gains.rules.widths[{a}] must be > 0; allowed range (0, inf)")
    for name in _POSITIVE_GAINS:
        a = np_value(getattr(g, name))
        if not np.all(a > 0):
            raise ValueError(f"gains.{name} must be > 0 (got min {a.min():g}); allowed range (0, inf)")
    pe = np.linalg.eigvalsh(np_value(g.P).reshape((-1, n, n)))
    if not np.all(pe > 0):
        raise ValueError("gains.P must be symmetric positive definite (eigenvalues > 0)")


def _adaptive_observe(cs: Any, aux: Any) -> dict[str, Array]:
    return {
        "x_hat": cs.x_hat,
        "c_hat": cs.c_hat,
        "beta1_hat": cs.beta,
        "eps1_hat": cs.eps,
        "theta_hat_norm": jnp.sqrt(jnp.stack([_ops.sum0(th * th) for th in cs.theta])),
        "z": aux.z,
        "omega_hat": cs.omega,
    }


@dataclasses.dataclass(frozen=True)
class _Adaptive:
    """What the paper's DSC and exact backstepping share: the observer (15), the fuzzy
    approximators, the adaptive laws (60)-(61) and the ĉ projection (S-8)."""

    name: str = ""
    bounds: tuple[tuple[str, float, float], ...] = tuple((k, lo, hi) for k, (lo, hi) in ADAPTIVE_BOUNDS.items())
    default_tuned: tuple[str, ...] = ADAPTIVE_TUNED
    record_fields: tuple[str, ...] = _ADAPTIVE_RECORDS

    def prepare(self, gains: Gains) -> Array:
        return controller.c_law_gain(gains)  # a = 16 ς ε ||P||², the ĉ law's coefficient (60)

    def project(self, sc: Scenario, cs: Any) -> Any:
        if sc.config.projection:  # S-8: clamp ĉ <- max(ĉ, ĉ_min) after every step
            return cs.replace(c_hat=jnp.maximum(cs.c_hat, sc.gains.c_min))
        return cs

    def invalid(self, cs: Any) -> Array:
        return cs.c_hat <= 0

    def validate(self, sc: Scenario, batch: tuple[int, ...]) -> None:
        _validate_adaptive(sc, batch)


@dataclasses.dataclass(frozen=True)
class DSCController(_Adaptive):
    """The paper's adaptive fuzzy dynamic surface control (S-6): :mod:`jaxdsc.controller`."""

    name: str = "dsc"

    def init(self, sc: Scenario, y: Array, t: Array) -> ControllerState:
        """α_i(0) = α_{i,d}(0) (51)."""
        ini = sc.init
        cs = ControllerState(
            x_hat=ini.x_hat0,
            alpha=jnp.zeros((sc.n - 1,) + jnp.shape(y), ini.x_hat0.dtype),
            theta=_theta0(sc),
            beta=ini.beta0,
            eps=ini.eps0,
            omega=ini.omega0,
            c_hat=ini.c0,
        )
        _, aux = controller.control(
            sc.gains, sc.rules, cs, y, sc.reference.value(t), sc.reference.derivative(t), init=True
        )
        return cs.replace(alpha=aux.alpha)

    def output(self, sc: Scenario, cs: ControllerState, y: Array, t: Array) -> tuple[Array, controller.Aux]:
        return controller.control(sc.gains, sc.rules, cs, y, sc.reference.value(t), sc.reference.derivative(t))

    def derivatives(self, sc: Scenario, prep: Array, cs: ControllerState, aux: controller.Aux, y: Array,
                    v: Array) -> ControllerState:
        cfg = sc.config
        return controller.derivatives(sc.gains, cs, aux, y, v, sc.init.c0, prep, cfg.projection, cfg.smooth_chat)

    def observe(self, cs: ControllerState, aux: controller.Aux) -> dict[str, Array]:
        return dict(_adaptive_observe(cs, aux), alpha=cs.alpha)  # DSC filter outputs (50)


@dataclasses.dataclass(frozen=True)
class BacksteppingController(_Adaptive):
    """Exact adaptive fuzzy backstepping, α̇_i by AD (:mod:`jaxdsc.backstepping`); τ_i unused."""

    name: str = "backstepping"
    bounds: tuple[tuple[str, float, float], ...] = tuple(
        (k, lo, hi) for k, (lo, hi) in ADAPTIVE_BOUNDS.items() if k != "tau")
    default_tuned: tuple[str, ...] = tuple(k for k in ADAPTIVE_TUNED if k != "tau")

    def init(self, sc: Scenario, y: Array, t: Array) -> backstepping.BacksteppingState:
        ini = sc.init
        return backstepping.BacksteppingState(
            x_hat=ini.x_hat0, theta=_theta0(sc), beta=ini.beta0, eps=ini.eps0, omega=ini.omega0, c_hat=ini.c0)

    def output(self, sc: Scenario, cs: backstepping.BacksteppingState, y: Array,
               t: Array) -> tuple[Array, backstepping.BacksteppingAux]:
        return backstepping.control(sc.gains, sc.rules, sc.reference, cs, y, t)

    def derivatives(self, sc: Scenario, prep: Array, cs: backstepping.BacksteppingState,
                    aux: backstepping.BacksteppingAux, y: Array, v: Array) -> backstepping.BacksteppingState:
        cfg = sc.config
        d = controller.adaptive_derivatives(sc.gains, cs, aux.z, aux.psi, aux.theta_psi, aux.psiz_sq, y, v,
                                            sc.init.c0, prep, cfg.projection, cfg.smooth_chat)
        return backstepping.BacksteppingState(**d)

    def observe(self, cs: backstepping.BacksteppingState, aux: backstepping.BacksteppingAux) -> dict[str, Array]:
        return dict(_adaptive_observe(cs, aux), alpha=aux.alpha)  # the exact virtual controls α_i


@dataclasses.dataclass(frozen=True)
class PIDController:
    """PID on z_1 = y - y_r with a filtered derivative and back-calculation anti-windup (:mod:`jaxdsc.pid`)."""

    name: str = "pid"
    bounds: tuple[tuple[str, float, float], ...] = tuple((k, lo, hi) for k, (lo, hi) in PID_BOUNDS.items())
    default_tuned: tuple[str, ...] = ("kp", "ki", "kd", "tf", "kaw")
    record_fields: tuple[str, ...] = ("pid_integral",)

    def prepare(self, gains: pid.PIDGains) -> Array:
        return jnp.zeros_like(gains.kp)

    def init(self, sc: Scenario, y: Array, t: Array) -> pid.PIDState:
        return pid.init(y, sc.reference.value(t))

    def output(self, sc: Scenario, cs: pid.PIDState, y: Array, t: Array) -> tuple[Array, pid.PIDAux]:
        return pid.control(sc.gains, cs, y, sc.reference.value(t))

    def derivatives(self, sc: Scenario, prep: Array, cs: pid.PIDState, aux: pid.PIDAux, y: Array,
                    v: Array) -> pid.PIDState:
        return pid.derivatives(sc.gains, aux, v)

    def project(self, sc: Scenario, cs: pid.PIDState) -> pid.PIDState:
        return cs

    def invalid(self, cs: pid.PIDState) -> Array:
        return jnp.zeros(jnp.shape(cs.q), bool)

    def observe(self, cs: pid.PIDState, aux: pid.PIDAux) -> dict[str, Array]:
        return {"pid_integral": cs.q}

    def validate(self, sc: Scenario, batch: tuple[int, ...]) -> None:
        g = sc.gains
        if not isinstance(g, pid.PIDGains):
            raise ValueError(f"controller 'pid' needs gains of type jaxdsc.pid.PIDGains (got {type(g).__name__})")
        for f in dataclasses.fields(g):
            x = getattr(g, f.name)
            check_shape(f"gains.{f.name}", x, (), batch)
            check_finite(f"gains.{f.name}", x)
            if not np.all(np_value(x) > 0):
                raise ValueError(f"gains.{f.name} must be > 0 (got min {np_value(x).min():g}); allowed range (0, inf)")


DSC = DSCController()
BACKSTEPPING = BacksteppingController()
PID = PIDController()
CONTROLLERS = {c.name: c for c in (DSC, BACKSTEPPING, PID)}
ALL_BOUNDS: dict[str, tuple[float, float]] = {**ADAPTIVE_BOUNDS, **PID_BOUNDS}  # every tunable gain name


def get(name: str) -> Any:
    """The controller called ``name`` ('dsc', 'backstepping', 'pid')."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; allowed: {sorted(CONTROLLERS)}")
    return CONTROLLERS[name]
