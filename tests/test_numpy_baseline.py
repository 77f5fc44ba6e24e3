"""The NumPy baseline of benchmarks/bench_baselines.py must stay a faithful port of the closed loop.

Compares the vectorised NumPy port (benchmarks/numpy_baseline.py) with jaxdsc (float64) on the yue2017 preset
(nominal + a perturbed copy) and on a variant with short delays (the ring buffer wraps, d_12 = 0 is read inside
the step), and the scalar per-trajectory flavour with the vectorised one.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdsc
from jaxdsc import scenario

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import numpy_baseline as nb  # noqa: E402


def _batch(sc: jaxdsc.Scenario) -> jaxdsc.Scenario:
    """The scenario and a perturbed copy (plant, hysteresis, gains, initial state), stacked."""
    sc = scenario.as_float(sc)
    f = jnp.asarray
    c = sc.params.coeffs
    pert = sc.replace(
        params=sc.params.replace(
            hysteresis=sc.params.hysteresis.replace(c=f(3.5), alpha=f(5.0)),
            coeffs={**c, "a_h1": c["a_h1"] * 0.9, "a_h2": c["a_h2"] * 1.1, "d11_off": c["d11_off"] * 0.9},
        ),
        gains=sc.gains.replace(lam=sc.gains.lam * 0.95, tau=sc.gains.tau * 0.5),
        x0=sc.x0 + f([0.002, -0.001]),
    )
    return jaxdsc.stack([sc, scenario.as_float(pert)])


def _compare(batch: jaxdsc.Scenario, y_tol: float, v_tol: float) -> None:
    res = jaxdsc.rollout_batch(batch, record=("t", "y", "v"))
    p = nb.params_from_scenario(batch)
    vec = nb.simulate_vectorized(p)
    np.testing.assert_allclose(vec["t"], np.asarray(res.t[0]), atol=1e-12)
    np.testing.assert_allclose(vec["y"], np.asarray(res.y), rtol=0, atol=y_tol)
    np.testing.assert_allclose(vec["v"], np.asarray(res.v), rtol=0, atol=v_tol)
    np.testing.assert_allclose(vec["iz1"], np.asarray(res.integrals.iz1), rtol=1e-8, atol=1e-14)
    sca = nb.simulate_scalar_batch(p)
    np.testing.assert_allclose(sca["y"], vec["y"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(sca["v"], vec["v"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(sca["state"], vec["state"], rtol=1e-12, atol=1e-12)


def test_numpy_port_matches_jaxdsc_on_the_preset():
    with jax.enable_x64(True):
        batch = _batch(jaxdsc.presets.yue2017(t_final=0.1))
        _compare(batch, y_tol=1e-10, v_tol=1e-7)  # v is ~45-80 here; measured 2e-12 / 3e-9 over 2 s


def test_numpy_port_matches_jaxdsc_with_wrapping_buffer_and_zero_delay():
    # short delays: max_delay 0.3 s -> 303-node buffer at dt 1e-3 wraps within 0.5 s; d_12 = max(0, -0.1 sin t) = 0
    sc = jaxdsc.presets.yue2017(t_final=0.5, dt=1e-3)
    plant = dataclasses.replace(sc.plant, max_delay=0.3)
    f = jnp.asarray
    coeffs = {**sc.params.coeffs, "d11_off": f(0.2), "d11_amp": f(0.05), "d12_off": f(0.0), "d12_amp": f(0.1),
              "d21_off": f(0.25), "d21_amp": f(0.04), "d22_off": f(0.1), "d22_amp": f(0.1)}
    sc = dataclasses.replace(sc, plant=plant, params=sc.params.replace(coeffs=coeffs))
    assert nb.buffer_length(0.3, 1e-3) == 303
    with jax.enable_x64(True):
        _compare(_batch(sc), y_tol=1e-10, v_tol=1e-7)


def test_port_refuses_other_plants():
    with pytest.raises(ValueError, match="yue2017"):
        nb.params_from_scenario(jaxdsc.presets.third_order())
