"""jaxdsc — adaptive fuzzy dynamic surface control of delayed, hysteretic plants in JAX.

Reference implementation of Yue, Wei, Chen & Zhang (2017), Int. J. Adv. Robotic Systems,
DOI 10.1177/1729881417733886, as a pure, jitted, vmappable ``lax.scan``.
"""

from . import (
    adjoint,
    backstepping,
    controller,
    controllers,
    delay,
    fuzzy,
    hysteresis,
    observer,
    openloop,
    pid,
    plants,
    presets,
    reference,
    scenario,
    sim,
)
from .adjoint import Direct, Forward, Nested, Tape
from .controller import ControllerState, Gains
from .fuzzy import FuzzyRules
from .hysteresis import Backlash
from .pid import PIDGains
from .plants import Plant, PlantParams
from .reference import SumOfSines
from .scenario import ControllerInit, Scenario, SimConfig, stack, validate
from .sim import EffortLimits, Result, rollout, rollout_batch, simulate, step

__version__ = "0.1.0"

__all__ = [
    "Backlash", "ControllerInit", "ControllerState", "Direct", "EffortLimits", "Forward", "FuzzyRules", "Gains",
    "Nested", "PIDGains", "Plant", "PlantParams", "Result", "Scenario", "SimConfig", "SumOfSines", "Tape", "adjoint",
    "backstepping", "controller", "controllers", "delay", "fuzzy",
    "hysteresis", "observer", "openloop", "pid", "plants", "presets", "reference", "rollout", "rollout_batch",
    "scenario", "sim",
    "simulate", "stack", "step", "validate",
]

# studies over the loop: tuning (optax, cma), Monte Carlo, analysis and figures (metrics, stats: NumPy
# only; plotting: Matplotlib, no pyplot state), and a tuning run's folder (runs: the CLI's job)
from . import metrics, montecarlo, plotting, runs, stats, tune  # noqa: E402

__all__ += ["metrics", "montecarlo", "plotting", "runs", "stats", "tune"]
