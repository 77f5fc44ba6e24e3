"""Open-loop plant integrator (jaxdsc.openloop): closed-form cases, dt-convergence, vmap, delay checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdsc import openloop, plants
from jaxdsc.hysteresis import Backlash
from jaxdsc.plants import Plant, PlantParams


def _params(**coeffs: float) -> PlantParams:
    f = jnp.asarray
    return PlantParams(hysteresis=Backlash(alpha=f(1.0), c=f(1.0), B1=f(0.0)), coeffs={k: f(v) for k, v in coeffs.items()})


# --- module-level callables (the same objects on every call, so jit caches are reused) -------


def _osc_f(c, x):
    # damped oscillator: x1' = x2, x2' = -w^2 x1 - 2 zeta w x2 (+ phi)
    return jnp.stack([jnp.zeros_like(x[0]), -c["w"] ** 2 * x[0] - 2.0 * c["zeta"] * c["w"] * x[1]])


def _zero_f(c, x):
    return jnp.zeros_like(x)


def _zero_input(t):
    return jnp.zeros_like(t)


def _cos_input(t):
    return jnp.cos(t)


def _scaled_cos_input(t, a):
    return a * jnp.cos(t)


def _neg_h(c, xd):
    # x1' = -x1(t - d) (+ x2 = 0)
    return jnp.stack([-xd[0], jnp.zeros_like(xd[0])])


def _const_delay(c, t):
    return jnp.stack([c["d"] + 0.0 * t])


def _neg_m(c, x):
    return jnp.stack([-x[0]])


OSC = Plant(n=2, f=_osc_f, name="damped oscillator")
DOUBLE_INTEGRATOR = Plant(n=2, f=_zero_f, name="double integrator")
DISCRETE = Plant(n=2, f=_zero_f, h=_neg_h, delayed_states=(0,), discrete_delays=_const_delay, max_delay=1.0,
                 name="x' = -x(t - d)")
DISTRIBUTED = Plant(n=2, f=_zero_f, m=_neg_m, dist_rows=(0,), distributed_delays=_const_delay, max_delay=1.0,
                    name="x' = -int_{t-d}^t x")


def _yue_input(t):
    return 1.0 + jnp.sin(t) + 0.5 * jnp.sin(3.1 * t)


def test_no_delay_linear_plants_match_closed_form():
    with jax.enable_x64(True):
        # damped oscillator from x0 = [1, 0], no input
        w, zeta = 3.0, 0.2
        r = openloop.simulate_open_loop(OSC, _params(w=w, zeta=zeta), jnp.array([1.0, 0.0]), _zero_input, 1e-3, 5.0,
                                        stride=10)
        assert r.x.dtype == jnp.float64 and r.t.shape == (501,) and r.x.shape == (501, 2) and r.F.shape == (501, 0)
        t = np.asarray(r.t)
        wd = w * np.sqrt(1 - zeta**2)
        x1 = np.exp(-zeta * w * t) * (np.cos(wd * t) + zeta * w / wd * np.sin(wd * t))
        np.testing.assert_allclose(np.asarray(r.x[:, 0]), x1, atol=1e-10)
        # double integrator driven by phi = cos t from x0 = [0.3, -0.2] (history differs: a jump at t = 0)
        r = openloop.simulate_open_loop(DOUBLE_INTEGRATOR, _params(), jnp.zeros(2), _cos_input, 1e-2, 4.0,
                                        x0=jnp.array([0.3, -0.2]))
        t = np.asarray(r.t)
        np.testing.assert_allclose(np.asarray(r.x[:, 1]), -0.2 + np.sin(t), atol=1e-9)
        np.testing.assert_allclose(np.asarray(r.x[:, 0]), 0.3 - 0.2 * t + 1.0 - np.cos(t), atol=1e-9)
        assert float(r.t[-1]) == pytest.approx(4.0)


def test_discrete_delay_method_of_steps_and_second_order_convergence():
    # x' = -x(t - 1), x = 1 before 0 (method of steps): 1 - t on [0, 1], t^2/2 - 2t + 3/2 on [1, 2],
    # -s^3/6 + s^2 - 3s/2 + 1/6 with s = t - 1 on [2, 3]
    def exact(t):
        s = t - 1.0
        return np.where(t <= 1.0, 1.0 - t, np.where(t <= 2.0, 0.5 * t**2 - 2.0 * t + 1.5, -s**3 / 6 + s**2 - 1.5 * s + 1 / 6))

    errs = []
    with jax.enable_x64(True):
        for dt in (0.02, 0.01, 0.005):
            r = openloop.simulate_open_loop(DISCRETE, _params(d=1.0), jnp.array([1.0, 0.0]), _zero_input, dt, 3.0)
            x, t = np.asarray(r.x), np.asarray(r.t)
            np.testing.assert_array_equal(x[:, 1], 0.0)
            # up to t = 2 the delayed values are (piecewise) linear: linear interpolation and RK4 are exact
            np.testing.assert_allclose(x[t <= 2.0, 0], exact(t[t <= 2.0]), atol=1e-12)
            errs.append(np.max(np.abs(x[:, 0] - exact(t))))
    # on [2, 3] the history is quadratic: the linear interpolation makes the scheme second order
    assert errs[-1] < 1e-5
    for e_coarse, e_fine in zip(errs, errs[1:], strict=False):
        assert 3.5 < e_coarse / e_fine < 4.5, errs


def test_distributed_delay_closed_form():
    # x' = -int_{t-1}^t x ds with x = 1 before 0:  G = int_0^t x solves G'' + G = t - 1 -> x = 1 - sin t on [0, 1]
    with jax.enable_x64(True):
        r = openloop.simulate_open_loop(DISTRIBUTED, _params(d=1.0), jnp.array([1.0, 0.0]), _zero_input, 2e-3, 1.0)
        t = np.asarray(r.t)
        np.testing.assert_allclose(np.asarray(r.x[:, 0]), 1.0 - np.sin(t), atol=1e-7)
        # F = int_0^t m = -int_0^t x = -(t - 1 + cos t)
        np.testing.assert_allclose(np.asarray(r.F[:, 0]), -(t - 1.0 + np.cos(t)), atol=1e-7)


def test_zero_delay_reads_the_stage_value():
    # d = 0 (inside-step interpolation): x' = -x(t) exactly, so plain RK4 accuracy
    with jax.enable_x64(True):
        r = openloop.simulate_open_loop(DISCRETE, _params(d=0.0), jnp.array([1.0, 0.0]), _zero_input, 1e-2, 2.0)
        np.testing.assert_allclose(np.asarray(r.x[:, 0]), np.exp(-np.asarray(r.t)), rtol=1e-9)


def test_yue_plant_dt_convergence():
    pl, pp = plants.YUE2017_PLANT, plants.yue2017_params()
    with jax.enable_x64(True):
        xs = {}
        for dt in (4e-3, 2e-3, 5e-4):
            r = openloop.simulate_open_loop(pl, pp, jnp.zeros(2), _yue_input, dt, 2.0, stride=int(round(0.02 / dt)))
            xs[dt] = np.asarray(r.x)
    assert np.all(np.isfinite(xs[5e-4]))
    e1 = np.max(np.abs(xs[4e-3] - xs[5e-4]))
    e2 = np.max(np.abs(xs[2e-3] - xs[5e-4]))
    assert e2 < 1e-4
    # second order (linear interpolation of the history): halving dt divides the error by ~4
    # (the reference itself carries 1/16 of e1, so the ratio of the estimates is (1 - 1/16)/(1/4 - 1/16) = 5)
    assert 3.5 < e1 / e2 < 8.0, (e1, e2)  # measured 6.0 (float64)


def test_vmap_over_params_matches_single_runs_and_input_params():
    pl = plants.YUE2017_PLANT
    pp = plants.yue2017_params()
    scales = jnp.array([0.8, 1.0, 1.2])
    batch = pp.replace(coeffs={**pp.coeffs, "a_h1": pp.coeffs["a_h1"] * scales,
                               **{k: jnp.broadcast_to(v, (3,)) for k, v in pp.coeffs.items() if k != "a_h1"}},
                       hysteresis=jax.tree.map(lambda a: jnp.broadcast_to(a, (3,)), pp.hysteresis))
    hist = jnp.array([[0.0, 0.0], [0.01, -0.01], [0.0, 0.02]])
    amps = jnp.array([1.0, 0.5, 2.0])
    run = jax.vmap(lambda p, h, a: openloop.simulate_open_loop(pl, p, h, _scaled_cos_input, 1e-3, 0.5, stride=50,
                                                               input_params=a))
    rb = run(batch, hist, amps)
    assert rb.x.shape == (3, 11, 2)
    for i in range(3):
        p_i = jax.tree.map(lambda a, i=i: a[i], batch)
        ri = openloop.simulate_open_loop(pl, p_i, hist[i], _scaled_cos_input, 1e-3, 0.5, stride=50, input_params=amps[i])
        np.testing.assert_allclose(np.asarray(rb.x[i]), np.asarray(ri.x), rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(rb.x[0]), np.asarray(rb.x[2]))


def test_argument_and_delay_checks():
    pl, pp = plants.YUE2017_PLANT, plants.yue2017_params()
    with pytest.raises(ValueError, match="multiple of dt"):
        openloop.simulate_open_loop(pl, pp, jnp.zeros(2), _yue_input, 3e-3, 0.01)
    with pytest.raises(ValueError, match="multiple of stride"):
        openloop.simulate_open_loop(pl, pp, jnp.zeros(2), _yue_input, 1e-3, 0.01, stride=3)
    openloop.check_delays(pl, pp, 1e-2, 20.0)  # the example's delays fit max_delay = 1.4
    long = pp.replace(coeffs={**pp.coeffs, "d11_off": jnp.asarray(1.2)})
    with pytest.raises(ValueError, match="allowed range"):
        openloop.check_delays(pl, long, 1e-2, 5.0)
    batch = jax.tree.map(lambda a, b: jnp.stack([a, b]), pp, long)
    with pytest.raises(ValueError, match="allowed range"):
        openloop.check_delays(pl, batch, 1e-2, 5.0, n_batch=1)
