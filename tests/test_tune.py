"""Gradients of the tracking cost (issue: gain tuning)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdsc
from jaxdsc import montecarlo, scenario, tune


def _short(t_final: float = 0.1, dt: float = 1e-3) -> jaxdsc.Scenario:
    return jaxdsc.presets.yue2017(t_final=t_final, dt=dt, record_dt=0.01)


def test_cost_terms_scale_with_paper_gains():
    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=2.0))
    j, aux = jax.jit(lambda s: tune.tracking_cost(s, checkpoint=False))(sc)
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


def test_grad_matches_central_differences_float64():
    with jax.enable_x64(True):
        sc = scenario.as_float(_short(0.1, 1e-3))
        names = ("lam", "tau", "gamma", "sigma_theta", "sigma_beta", "sigma_c", "sigma_eps", "kappa")
        space = tune.GainSpace(names=names)
        # every term active (the peak too: max|v| = 45 > M); the peak weight is kept small so that
        # J stays O(10) and the differences' rounding (~1e-16 J/eps) stays far below small gradients
        w = scenario.as_float(tune.CostWeights(v_limit=20.0, peak=0.01))
        assert float(tune.tracking_cost(sc, weights=w, checkpoint=False)[1]["peak"]) > 1.0

        def f(u):
            return tune.tracking_cost(sc, space.to_gains(u, sc.gains), w, checkpoint=True)[0]

        u0 = space.to_unconstrained(sc.gains)
        g = jax.jit(jax.grad(f))(u0)
        fj = jax.jit(f)
        eps = 1e-3  # central differences: truncation ~eps², rounding ~1e-16 J/eps
        checked = 0
        for k in names:
            base = np.asarray(u0[k])
            for idx in np.ndindex(base.shape):
                up = dict(u0)
                dn = dict(u0)
                e = np.zeros_like(base)
                e[idx] = eps
                up[k] = jnp.asarray(base + e)
                dn[k] = jnp.asarray(base - e)
                fd = (float(fj(up)) - float(fj(dn))) / (2 * eps)
                ad = float(np.asarray(g[k])[idx])
                scale = max(abs(fd), abs(ad))
                if scale < 1e-9:
                    continue
                assert abs(ad - fd) / scale < 1e-4, (k, idx, ad, fd)
                checked += 1
        assert checked >= 8


def test_grad_of_vmap_equals_vmap_of_grad_and_forward_mode():
    """Per-sample gradients three ways in float64 on samples that differ: jax.grad of the vmapped
    cost, the batch-last reverse mode of batch_value_and_grad, and its forward mode (one pass with
    a tangent per scalar gain)."""
    with jax.enable_x64(True):
        sc = scenario.as_float(_short(0.1, 1e-3))
        unc = montecarlo.default_uncertainty()
        batch = scenario.as_float(montecarlo.sample(sc, unc, jnp.arange(3), seed=3))
        space = tune.GainSpace(names=("lam", "tau", "sigma_c"))
        w = scenario.as_float(tune.CostWeights())
        u = space.to_unconstrained(sc.gains)

        def mean_cost(u):
            return jnp.mean(jax.vmap(lambda s: tune.tracking_cost(s, space.to_gains(u, s.gains), w)[0])(batch))

        g1 = jax.jit(jax.grad(mean_cost))(u)
        jr, g2, ar = tune.batch_value_and_grad(space)(u, batch, w)
        jf, g3, af = tune.batch_value_and_grad(space, "forward")(u, batch, w)
        np.testing.assert_allclose(np.asarray(ar["cost"]), np.asarray(af["cost"]), rtol=1e-12)
        assert float(jr) == pytest.approx(float(jf), rel=1e-12)
        for k in u:
            assert np.any(np.asarray(g1[k]) != 0)
            np.testing.assert_allclose(np.asarray(g1[k]), np.asarray(g2[k]), rtol=1e-8)
            np.testing.assert_allclose(np.asarray(g3[k]), np.asarray(g2[k]), rtol=1e-8, atol=1e-12)


def test_optimize_reduces_cost_and_is_deterministic():
    sc = scenario.as_float(_short(0.3, 1e-3))
    batch = scenario.as_float(jaxdsc.stack([sc]))
    space = tune.GainSpace(names=("tau", "lam"))
    w = scenario.as_float(tune.CostWeights())
    opt = tune.make_optimizer(lr=0.1, iters=4)
    s1 = tune.optimize(space, batch, w, 4, opt, tune.init_state(space, sc.gains, opt))
    costs = [r["cost"] for r in s1.history]
    assert min(costs) < costs[0]
    s_half = tune.optimize(space, batch, w, 2, opt, tune.init_state(space, sc.gains, opt))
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
        res = jaxdsc.sim.simulate(sc, record=("v",), v_limit=w.v_limit, v_soft=w.v_soft)
        it = res.integrals
        peak = soft * float(it.lse_v)
        vmax = float(it.max_v)
        assert vmax == pytest.approx(np.abs(np.asarray(res.v)).max(), rel=1e-5)
        assert vmax * (1 - 1e-6) <= peak <= vmax + soft * np.log(sc.config.steps) * (1 + 1e-6)
        terms = tune.cost_terms(res, w, sc.config.t_final, sc.config.transient_time)
        assert float(terms["peak"]) == pytest.approx(float(w.peak) * max(peak - 5.0, 0.0) ** 2, rel=1e-4)
    # a limit above the peak costs nothing
    w = scenario.as_float(tune.CostWeights(v_limit=1e3))
    assert float(tune.tracking_cost(sc, weights=w, checkpoint=False)[1]["peak"]) == 0.0
