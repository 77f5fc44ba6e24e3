"""Gradients of the tracking cost (issue: gain tuning)."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdsc
from jaxdsc import scenario, tune


def _short(t_final: float = 0.1, dt: float = 1e-3) -> jaxdsc.Scenario:
    return jaxdsc.presets.yue2017(t_final=t_final, dt=dt, record_dt=0.01)


def test_import_jaxdsc_exposes_the_study_modules():
    """README's entry points ``jaxdsc.tune`` and ``jaxdsc.montecarlo`` after a bare ``import jaxdsc``
    (a fresh interpreter: here the test module has already imported them)."""
    import subprocess
    import sys

    code = "import jaxdsc; jaxdsc.tune.optimize; jaxdsc.tune.CMAES; jaxdsc.montecarlo.run; jaxdsc.plotting"
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})


def test_cost_terms_scale_with_paper_gains():
    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=2.0))
    j, aux = jax.jit(lambda s: tune.tracking_cost(s, adjoint=jaxdsc.Direct()))(sc)
    assert np.isfinite(float(j)) and not bool(aux["diverged"])
    for k in ("track", "effort", "chatter", "sat"):
        assert float(aux[k]) >= 0


def test_diverged_cost_is_finite_and_gradient_masked():
    sc = jaxdsc.presets.yue2017(literal=True, t_final=0.3, dt=1e-3)
    ok = jaxdsc.presets.yue2017(t_final=0.3, dt=1e-3)
    space = tune.GainSpace(names=("lam", "tau"))
    # projection on/off is static configuration: such scenarios cannot share one batch
    with pytest.raises(ValueError, match="static parts"):
        jaxdsc.stack([sc, ok])
    lit = scenario.as_float(jaxdsc.stack([sc, sc.replace(x0=jnp.array([1e-3, 0.0]))]))
    vg = tune.batch_value_and_grad(space)
    u = space.to_unconstrained(scenario.as_float(sc.gains))
    j, g, aux = vg(u, lit, scenario.as_float(tune.CostWeights()))
    assert bool(np.all(np.asarray(aux["diverged"])))
    assert float(j) == pytest.approx(1e3)
    for leaf in jax.tree.leaves(g):
        assert np.all(np.isfinite(np.asarray(leaf))) and np.all(np.asarray(leaf) == 0)


def test_gain_space_roundtrip_and_bounds():
    sc = jaxdsc.presets.yue2017()
    space = tune.GainSpace(names=("lam", "tau", "sigma_c"), bounds=(("tau", 0.01, 1.0),))
    u = space.to_unconstrained(sc.gains)
    g = space.to_gains(u, sc.gains)
    np.testing.assert_allclose(np.asarray(g.lam), [299.0, 300.0], rtol=1e-4)
    np.testing.assert_allclose(np.asarray(g.tau), [0.5], rtol=1e-4)
    big = {k: v + 1e3 for k, v in u.items()}
    gb = space.to_gains(big, sc.gains)
    assert float(gb.tau[0]) <= 1.0 * (1 + 1e-6) and float(gb.lam[0]) <= 1000.0 * (1 + 1e-6)  # float32 rounding
    with pytest.raises(ValueError, match="cannot tune"):
        tune.GainSpace(names=("P",))
    with pytest.raises(ValueError, match="0 < lo < hi"):
        tune.GainSpace(names=("tau",), bounds=(("tau", 1.0, 0.5),))
    with pytest.raises(ValueError, match="outside its tuning bounds"):
        tune.GainSpace(names=("tau",), bounds=(("tau", 0.6, 1.0),)).to_unconstrained(sc.gains)
    # ĉ_min may not be tuned above ĉ(0) = 5: the projection would start outside [ĉ_min, ∞)
    batch = scenario.as_float(jaxdsc.stack([_short()]))
    tune.GainSpace(names=("c_min",)).check(batch)  # default bounds (0.05, 2.5): fine
    high = tune.GainSpace(names=("c_min",), bounds=(("c_min", 0.1, 6.0),))
    w = scenario.as_float(tune.CostWeights())
    with pytest.raises(ValueError, match="c_min.*exceeds.*c0"):
        tune.random_search(high, batch, w, sc.gains, n_evals=2)
    opt = tune.make_optimizer(iters=2)
    with pytest.raises(ValueError, match="c_min.*exceeds.*c0"):
        tune.optimize(high, batch, w, 2, opt, tune.init(high, sc.gains, opt))


@pytest.mark.slow  # Adam's descent and determinism are also the CLI resume tests' (tests/test_tuning_cli.py)
def test_optimize_reduces_cost_and_is_deterministic():
    sc = scenario.as_float(_short(0.3, 1e-3))
    batch = scenario.as_float(jaxdsc.stack([sc]))
    space = tune.GainSpace(names=("tau", "lam"))
    w = scenario.as_float(tune.CostWeights())
    opt = tune.make_optimizer(lr=0.1, iters=4)
    s1 = tune.optimize(space, batch, w, 4, opt, tune.init(space, sc.gains, opt))
    costs = [r["cost"] for r in s1.history]
    assert min(costs) < costs[0]
    s_half = tune.optimize(space, batch, w, 2, opt, tune.init(space, sc.gains, opt))
    s2 = tune.optimize(space, batch, w, 4, opt, s_half)
    for k in s1.u:
        np.testing.assert_array_equal(np.asarray(s1.u[k]), np.asarray(s2.u[k]))


def test_random_search_budget():
    sc = scenario.as_float(_short(0.1, 1e-3))
    batch = scenario.as_float(jaxdsc.stack([sc]))
    space = tune.GainSpace(names=("tau",))
    u, trace = tune.random_search(space, batch, scenario.as_float(tune.CostWeights()), sc.gains, n_evals=5)
    assert len(trace) == 5 and all(a >= b for a, b in zip(trace, trace[1:], strict=False))


def test_smooth_peak_bounds_max_v_and_prices_it():
    """s * lse_v is within [max|v|, max|v| + s log(steps)]; the peak term is w_peak (that - M)_+²."""
    sc = scenario.as_float(_short(0.2, 1e-3))
    for soft in (0.1, 0.5, 2.0):
        w = scenario.as_float(tune.CostWeights(v_soft=soft, v_limit=5.0))
        res = jaxdsc.sim.simulate(sc, record=("v",), limits=w.limits)
        it = res.integrals
        peak = soft * float(it.lse_v)
        vmax = float(it.max_v)
        assert vmax == pytest.approx(np.abs(np.asarray(res.v)).max(), rel=1e-5)
        assert vmax * (1 - 1e-6) <= peak <= vmax + soft * np.log(sc.config.steps) * (1 + 1e-6)
        terms = tune.cost_terms(res, w, sc.config.t_final, sc.config.transient_time)
        assert float(terms["peak"]) == pytest.approx(float(w.peak) * max(peak - 5.0, 0.0) ** 2, rel=1e-4)
    # a limit above the peak costs nothing
    w = scenario.as_float(tune.CostWeights(v_limit=1e3))
    assert float(tune.tracking_cost(sc, weights=w, adjoint=jaxdsc.Direct())[1]["peak"]) == 0.0


def test_exact_peak_prices_max_v_and_the_objective_keeps_the_smooth_one():
    """The evaluation cost (exact=True) prices max|v| itself; between max|v| and its smooth bound it is
    0 while the training objective is not, and the two differ only in the peak term."""
    sc = scenario.as_float(_short(0.2, 1e-3))
    soft = 5.0  # wide enough to put a limit between max|v| (the start-up spike) and its smooth bound
    res = jaxdsc.sim.simulate(sc, record=(), limits=tune.CostWeights(v_soft=soft).limits)
    vmax, bound = float(res.integrals.max_v), soft * float(res.integrals.lse_v)
    assert bound > vmax + 1.0
    for limit, priced in ((vmax - 1.0, True), ((vmax + bound) / 2, False)):
        w = scenario.as_float(tune.CostWeights(v_limit=limit, v_soft=soft))
        res = jaxdsc.sim.simulate(sc, record=(), limits=w.limits)
        j, aux = tune.loop_cost(res, w, sc.config, exact=True)
        js, auxs = tune.loop_cost(res, w, sc.config)
        assert float(aux["peak"]) == pytest.approx(float(w.peak) * max(vmax - limit, 0.0) ** 2, rel=1e-4)
        assert (float(aux["peak"]) > 0) == priced and float(auxs["peak"]) > float(aux["peak"])
        assert float(aux["objective"]) == pytest.approx(float(js), rel=1e-6)
        assert float(auxs["objective"]) == float(js)
        assert float(j) == pytest.approx(float(js) - float(auxs["peak"]) + float(aux["peak"]), rel=1e-6)
        for k in tune.COST_TERMS:
            if k != "peak":
                assert float(aux[k]) == float(auxs[k])
