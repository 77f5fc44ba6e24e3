"""The open-loop plant (74) for an established DDE solver (JiTCDDE) and for ``jaxdsc.openloop``.

Open loop = plant (74) of the example with its discrete delays d_11, d_12 and distributed delays d_21, d_22
(S-7.1, S-7.2), driven by a fixed smooth input in place of the hysteresis output φ(v(t)):

    φ(t) = 1 + sin t + 0.5 sin(3.1 t)                                  (:data:`INPUT`)

    ẋ_1 = x_2 − a_f1 e^{−x_1²} − a_h1 sin(x_1(t − d_11)) − a_m1 ∫_{t−d_21}^t x_1(s) ds
    ẋ_2 = φ(t) − a_f2 cos(x_1 x_2) − a_h2 x_2(t − d_12) − a_m2 ∫_{t−d_22}^t sin x_1(s) ds

(the constant 1 offsets the −cos(x_1 x_2) ≈ −1 bias so the state stays O(1) over 20 s).  History: x(t) =
history (constant) for t < 0, x(0) = history.

JiTCDDE formulation (``build``): the distributed delays use the same cumulative-integral states as jaxdsc,
F_1' = −a_m1 x_1, F_2' = −a_m2 sin x_1, and ∫ = F(t) − F(t − d) (JiTCDDE has no integral term; this is
exact, unlike its ``quadrature`` helper); the state is (x_1, x_2, F_1, F_2).  d_12 = max(0, 0.2 − 0.5 sin t)
is written with ``symengine.Max`` exactly as printed-and-clipped (A5): while it is 0 the lookup x_2(t − 0)
falls inside the current step and JiTCDDE's "past within step" fixed-point iteration handles it (no
positive floor is needed).  The plant coefficients are JiTCDDE control parameters, so one compiled module
serves every trajectory.  The initial past is two Hermite anchors at t = −1.5 and 0 (x constant, F linear
with slope m(history), exact), and the derivative jump at t = 0 is handled with ``adjust_diff`` over a
1.5e-9 s wide interval (the documented way for time-dependent delays, where ``step_on_discontinuities`` is
not available).
"""

from __future__ import annotations

import contextlib
import math
import tempfile
import time
import warnings
from typing import Any

import jax.numpy as jnp
import numpy as np

COEFFS = (
    "a_f1", "a_f2", "a_h1", "a_h2", "a_m1", "a_m2", "d11_off", "d11_amp", "d12_off", "d12_amp",
    "d21_off", "d21_amp", "d22_off", "d22_amp",
)
INPUT = (1.0, ((1.0, 1.0), (0.5, 3.1)))  # φ(t) = offset + Σ amplitude sin(frequency t)
MAX_DELAY = 1.4
PAST_START = -1.5
ADJUST_WIDTH = 1.5e-9  # s, width of the adjust_diff interval before t = 0


def phi_jax(t: Any) -> Any:
    """φ(t) for ``jaxdsc.openloop.simulate_open_loop`` (module-level: one static function object)."""
    off, terms = INPUT
    return off + sum(a * jnp.sin(w * t) for a, w in terms)


def build(verbose: bool = False) -> tuple[Any, float]:
    """Symbolic DDE, compiled to C.  Returns (jitcdde instance, compile wall time in s)."""
    import symengine as se
    from jitcdde import jitcdde, t, y

    c = {k: se.Symbol(k) for k in COEFFS}
    st = se.sin(t)
    d11 = c["d11_off"] + c["d11_amp"] * st
    d12 = se.Max(0, c["d12_off"] - c["d12_amp"] * st)  # A5: clipped at 0
    d21 = c["d21_off"] - c["d21_amp"] * st
    d22 = c["d22_off"] + c["d22_amp"] * st
    off, terms = INPUT
    phi = off + sum(a * se.sin(w * t) for a, w in terms)
    f = [
        y(1) - c["a_f1"] * se.exp(-y(0) ** 2) - c["a_h1"] * se.sin(y(0, t - d11)) + (y(2) - y(2, t - d21)),
        phi - c["a_f2"] * se.cos(y(0) * y(1)) - c["a_h2"] * y(1, t - d12) + (y(3) - y(3, t - d22)),
        -c["a_m1"] * y(0),
        -c["a_m2"] * se.sin(y(0)),
    ]
    dde = jitcdde(f, control_pars=[c[k] for k in COEFFS], max_delay=MAX_DELAY, verbose=verbose)
    t0 = time.perf_counter()
    # jitcxde_common compiles through setuptools' setup(), which reads ./pyproject.toml: from the repository
    # root that is jaxdsc's (PEP 639 license string, rejected by older setuptools), so compile elsewhere
    with tempfile.TemporaryDirectory() as tmp, contextlib.chdir(tmp):
        dde.compile_C(simplify=False, verbose=verbose)
    return dde, time.perf_counter() - t0


class StepCounter:
    """Counts accepted adaptive steps of a jitcdde instance (wraps ``try_single_step``)."""

    def __init__(self, dde: Any) -> None:
        self.n = 0
        orig = dde.try_single_step

        def counted(length: float) -> bool:
            ok = orig(length)
            self.n += bool(ok)
            return ok

        dde.try_single_step = counted


def run(dde: Any, coeffs: dict[str, float], history: tuple[float, float], tol: float, times: np.ndarray) -> np.ndarray:
    """Integrate one trajectory with atol = rtol = ``tol``; returns the state (len(times), 4) at ``times``
    (times[0] must be 0).  Every other integration parameter is JiTCDDE's default except min_step."""
    h1, h2 = float(history[0]), float(history[1])
    m1, m2 = -coeffs["a_m1"] * h1, -coeffs["a_m2"] * math.sin(h1)
    dde.purge_past()
    dde.add_past_points([
        (PAST_START, np.array([h1, h2, PAST_START * m1, PAST_START * m2]), np.array([0.0, 0.0, m1, m2])),
        (0.0, np.array([h1, h2, 0.0, 0.0]), np.array([0.0, 0.0, m1, m2])),
    ])
    dde.set_integration_parameters(atol=tol, rtol=tol, min_step=1e-14)
    dde.set_parameters([float(coeffs[k]) for k in COEFFS])
    dde.adjust_diff(shift_ratio=ADJUST_WIDTH / (0.0 - PAST_START))
    out = np.empty((len(times), 4))
    out[0] = (h1, h2, 0.0, 0.0)
    with warnings.catch_warnings():
        # sampling every 10 ms is finer than the adaptive steps: JiTCDDE then returns the dense (Hermite) output
        warnings.filterwarnings("ignore", message="The target time is smaller than the current time")
        for i in range(1, len(times)):
            out[i] = dde.integrate(float(times[i]))
    return out
