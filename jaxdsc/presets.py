"""Ready-made scenarios.  ``yue2017()`` is the simulation example of S-7 (eq. (74)-(75)) with
the ĉ projection of S-8; ``yue2017(literal=True)`` is the printed design without it (it
diverges: S-8)."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp

from .controller import Gains
from .fuzzy import FuzzyRules, paper_rules
from .plants import THIRD_ORDER_PLANT, YUE2017_PLANT, third_order_params, yue2017_params
from .reference import SumOfSines
from .scenario import ControllerInit, Scenario, SimConfig

# The paper's LMI solution (S-5, A12, A13).
PAPER_P = ((0.1046, -0.0692), (-0.0692, 0.0704))
PAPER_K = (8.2356, 8.4658)
PAPER_LMI = {"Q": ((0.02, 0.0), (0.0, 0.02)), "eps": 75.0, "L": (0.02, 0.02)}

DEFAULT_DT = 2.5e-4  # chosen by the step-halving study (docs/numerics.md)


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
) -> Scenario:
    """The example of S-7 (n = 2).  ``literal=True``: no ĉ projection (S-8) — diverges."""
    q = (rules or paper_rules()).n_rules
    z = jnp.zeros
    return Scenario(
        params=yue2017_params(),
        reference=SumOfSines.paper(),
        gains=paper_gains(),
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
    )


def third_order(dt: float = DEFAULT_DT, t_final: float = 20.0, record_dt: float = 0.01) -> Scenario:
    """A third-order plant of class (1) (not from the paper) under the same controller design.

    Gains were picked by a small grid search (tests/test_sim.py checks that it tracks); P is
    illustrative (only ||P|| enters the ĉ law).
    """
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
        gains=gains,
        x0=z(3),
        history=z(3),
        init=ControllerInit(
            x_hat0=z(3), theta0=z((3, q)), beta0=f(0.001), eps0=f(0.001), omega0=z(2), c0=f(2.0), phi0=f(0.0)
        ),
        plant=THIRD_ORDER_PLANT,
        rules=rules,
        config=SimConfig(dt=dt, t_final=t_final, record_dt=record_dt, projection=True),
    )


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
