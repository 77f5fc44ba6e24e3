"""Ready-made scenarios.  ``yue2017()`` is the simulation example of S-7 (eq. (74)-(75)) with
the ĉ projection of S-8; ``yue2017(literal=True)`` is the printed design without it (it
diverges: S-8)."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from . import controllers, plants
from .controller import Gains
from .fuzzy import FuzzyRules, paper_rules
from .pid import PIDGains
from .plants import THIRD_ORDER_PLANT, YUE2017_PLANT, PlantParams, third_order_params, yue2017_params
from .reference import SumOfSines
from .scenario import ControllerInit, Scenario, SimConfig

# The paper's LMI solution (S-5, A12, A13).
PAPER_P = ((0.1046, -0.0692), (-0.0692, 0.0704))
PAPER_K = (8.2356, 8.4658)
PAPER_LMI = {"Q": ((0.02, 0.0), (0.0, 0.02)), "eps": 75.0, "L": (0.02, 0.02)}
# the data of the matrix inequality (17) per preset (Q and the Lipschitz constants L; ε is a gain):
# a design's K and P are checked against it (jaxdsc.runs.observer_warnings)
LMI_DATA = {"yue2017": PAPER_LMI, "yue2017-literal": PAPER_LMI}

Array = jax.Array

DEFAULT_DT = 2.5e-4  # chosen by the step-halving study (docs/numerics.md)


def pid_gains(kp: float, ki: float, kd: float, tf: float, kaw: float, v_max: float = 25.0) -> PIDGains:
    """PID gains (see :class:`~jaxdsc.pid.PIDGains`); v_max = 25 is M of Assumption 4."""
    f = jnp.asarray
    return PIDGains(kp=f(kp), ki=f(ki), kd=f(kd), tf=f(tf), kaw=f(kaw), v_max=f(v_max))


# PID gains tuned once on each nominal plant: CMA-ES from kp = ki = 50, kd = 10, tf = 0.01, kaw = 10
# (`python benchmarks/bench_controllers.py --pid-defaults`: 5 s at dt = 5e-4 s, default cost; rounded).
# Plain numbers (``pid_gains(**YUE2017_PID)``): importing jaxdsc must not start the XLA backend.
YUE2017_PID = dict(kp=496.1, ki=385.0, kd=10.97, tf=0.0054, kaw=122.5)
THIRD_ORDER_PID = dict(kp=0.1545, ki=88.96, kd=67.16, tf=0.002001, kaw=372.7)  # tf just above its bound


def paper_gains() -> Gains:
    """Design parameters of S-7.4."""
    f = jnp.asarray
    return Gains(
        lam=f([299.0, 300.0]),  # λ_1, λ_2 (A7)
        tau=f([0.5]),  # τ_1 (A8)
        gamma=f([1.0, 1.0]),  # γ_1, γ_2
        sigma_theta=f([0.1, 0.1]),  # σ̄_1, σ̄_2 (A9)
        sigma_omega=f([0.1]),  # σ̃_2 (A9)
        sigma_beta=f(0.2),  # σ_1
        sigma_c=f(0.1),  # σ_2
        sigma_eps=f(0.2),  # σ_3
        kappa=f(0.1),  # κ
        ell=f(0.5),  # ℓ_1 (A7)
        varsigma=f(0.0028),  # ς
        eps=f(75.0),  # ε
        P=f(PAPER_P),
        K=f(PAPER_K),
        c_min=f(0.5),  # S-8
    )


def yue2017(
    literal: bool = False,
    dt: float = DEFAULT_DT,
    t_final: float = 50.0,
    record_dt: float = 0.01,
    rules: FuzzyRules | None = None,
    controller: str = "dsc",
) -> Scenario:
    """The example of S-7 (n = 2).  ``literal=True``: no ĉ projection (S-8) — diverges.

    controller: ``"dsc"`` (the paper's design), ``"backstepping"`` (the same design with exact
    virtual-control derivatives, the paper's gains, τ unused) or ``"pid"`` (:data:`YUE2017_PID`).
    """
    ctrl = controllers.get(controller)
    q = (rules or paper_rules()).n_rules
    z = jnp.zeros
    return Scenario(
        params=yue2017_params(),
        reference=SumOfSines.paper(),
        gains=pid_gains(**YUE2017_PID) if ctrl is controllers.PID else paper_gains(),
        x0=z(2),  # A10
        history=z(2),  # x(t) = 0 for t in [-1.4, 0)
        init=ControllerInit(
            x_hat0=z(2),
            theta0=z((2, q)),
            beta0=jnp.asarray(0.001),
            eps0=jnp.asarray(0.001),  # A10
            omega0=z(1),
            c0=jnp.asarray(5.0),
            phi0=jnp.asarray(0.0),  # A11
        ),
        plant=YUE2017_PLANT,
        rules=rules or paper_rules(),
        config=SimConfig(dt=dt, t_final=t_final, record_dt=record_dt, projection=not literal),
        controller=ctrl,
    )


def third_order(
    dt: float = DEFAULT_DT, t_final: float = 20.0, record_dt: float = 0.01, controller: str = "dsc"
) -> Scenario:
    """A third-order plant of class (1) (not from the paper) under the same controller design.

    Gains were picked by a small grid search (tests/test_sim.py checks that it tracks); P is
    illustrative (only ||P|| enters the ĉ law).  ``controller``: as in :func:`yue2017`
    (``"pid"`` uses :data:`THIRD_ORDER_PID`).
    """
    ctrl = controllers.get(controller)
    f = jnp.asarray
    rules = paper_rules()
    q = rules.n_rules
    gains = Gains(
        lam=f([5.0, 5.0, 5.0]),
        tau=f([0.05, 0.05]),
        gamma=f([1.0, 1.0, 1.0]),
        sigma_theta=f([0.1, 0.1, 0.1]),
        sigma_omega=f([0.1, 0.1]),
        sigma_beta=f(0.2),
        sigma_c=f(0.1),
        sigma_eps=f(0.2),
        kappa=f(0.1),
        ell=f(0.5),
        varsigma=f(5e-5),
        eps=f(75.0),
        P=f([[0.2, -0.1, 0.0], [-0.1, 0.2, -0.05], [0.0, -0.05, 0.1]]),
        K=f([15.0, 75.0, 125.0]),  # observer poles at -5 (triple)
        c_min=f(0.5),
    )
    z = jnp.zeros
    return Scenario(
        params=third_order_params(),
        reference=SumOfSines(amplitude=f([0.3]), frequency=f([0.5]), phase=f([0.0]), offset=f(0.0)),
        gains=pid_gains(**THIRD_ORDER_PID) if ctrl is controllers.PID else gains,
        x0=z(3),
        history=z(3),
        init=ControllerInit(
            x_hat0=z(3), theta0=z((3, q)), beta0=f(0.001), eps0=f(0.001), omega0=z(2), c0=f(2.0), phi0=f(0.0)
        ),
        plant=THIRD_ORDER_PLANT,
        rules=rules,
        config=SimConfig(dt=dt, t_final=t_final, record_dt=record_dt, projection=True),
        controller=ctrl,
    )


def _chain_f(c: dict, x: Array) -> Array:
    return -c["a"] * jnp.tanh(x[-1])


def _chain_last(c: dict, x: Array) -> Array:
    return -c["a"] * jnp.sin(x[0] * x[-1])


def _chain_h(c: dict, yd: Array) -> Array:
    return -c["b"] * jnp.sin(yd)


def _chain_d(c: dict, t: Array) -> Array:
    return 0.3 + 0.1 * jnp.sin(t)


def chain(n: int, controller: str = "dsc", dt: float = DEFAULT_DT, t_final: float = 20.0,
          record_dt: float = 0.01) -> Scenario:
    """An order-n plant of class (1) for scaling studies (not from the paper; n >= 2):

        ẋ_i = x_{i+1} - 0.5 tanh(x_i) (+ -0.3 sin(y(t - d(t))) in row 1, d = 0.3 + 0.1 sin t),
        ẋ_n = φ(v) - 0.5 sin(x_1 x_n),

    with the third_order preset's hysteresis, reference, rule base and kind of gains (λ_i = 5,
    τ_i = 0.05, k_i = 15 i, P = 0.2 I; PID: :data:`THIRD_ORDER_PID`).  Built with
    :func:`jaxdsc.plants.strict_feedback`; ``controller`` as in :func:`yue2017`.
    """
    if n < 2:
        raise ValueError(f"chain: n must be >= 2 (got {n})")
    plant = plants.strict_feedback([_chain_f] * (n - 1) + [_chain_last], [_chain_h] + [None] * (n - 1), [None] * n,
                                   [_chain_d] + [None] * (n - 1), [None] * n, max_delay=0.5, name=f"chain-{n}")
    base = third_order(dt=dt, t_final=t_final, record_dt=record_dt, controller=controller)
    f, z = jnp.asarray, jnp.zeros
    gains = base.gains
    if base.controller is not controllers.PID:
        gains = gains.replace(lam=jnp.full(n, 5.0), tau=jnp.full(n - 1, 0.05), gamma=jnp.ones(n),
                              sigma_theta=jnp.full(n, 0.1), sigma_omega=jnp.full(n - 1, 0.1), P=0.2 * jnp.eye(n),
                              K=f([15.0 * (i + 1) for i in range(n)]))
    q = base.rules.n_rules
    return base.replace(
        plant=plant, params=PlantParams(hysteresis=base.params.hysteresis, coeffs={"a": f(0.5), "b": f(0.3)}),
        gains=gains, x0=z(n), history=z(n), init=base.init.replace(x_hat0=z(n), theta0=z((n, q)), omega0=z(n - 1)))


PRESETS: dict[str, Callable[..., Scenario]] = {"yue2017": yue2017, "third_order": third_order}


def get(name: str, **kwargs: Any) -> Scenario:
    """Preset by name (``yue2017``, ``yue2017-literal``, ``third_order``)."""
    if name == "yue2017-literal":
        name, kwargs = "yue2017", {"literal": True, **kwargs}
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; allowed: {sorted(PRESETS) + ['yue2017-literal']}")
    fn = PRESETS[name]
    allowed = set(inspect.signature(fn).parameters)
    bad = set(kwargs) - allowed
    if bad:
        raise ValueError(f"preset {name!r}: unknown keyword argument(s) {sorted(bad)}; allowed: {sorted(allowed)}")
    return fn(**kwargs)
