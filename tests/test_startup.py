"""The start-up guard of the training objective, ``tune.CostWeights.startup``: every loop restarted
from given initial states over a short window, its smooth peak term added to J."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdsc
from jaxdsc import montecarlo, scenario, tune

UNC = montecarlo.default_uncertainty()


def _batch(n: int = 3, t_final: float = 0.2) -> tuple[jaxdsc.Scenario, jaxdsc.Scenario]:
    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=t_final, dt=1e-3))
    return sc, montecarlo.sample(sc, UNC, jnp.arange(n), 0)


def _corners(sc: jaxdsc.Scenario) -> tuple[tuple[float, ...], ...]:
    return tune.startup_states(montecarlo.corners(sc, UNC))


def test_startup_term_is_each_plants_peak_restarted_from_each_state():
    """startup_peaks (one batch-last scan of B × C restarts) equals, plant by plant, the sum over the
    states of the smooth peak term of that plant simulated alone from the state over startup_s; J gains
    exactly that, the evaluation cost (exact) does not, and every cost program agrees."""
    sc, batch = _batch()
    batch = batch.replace(gains=batch.gains.replace(lam=batch.gains.lam * jnp.asarray([[1.0], [1.4], [2.0]])))
    states = _corners(sc)
    w0 = scenario.as_float(tune.CostWeights())
    w = w0.replace(startup=states)
    peaks = jax.jit(tune.startup_peaks)
    s = np.asarray(peaks(batch, w))
    smooth_peak = jax.jit(lambda one: w.v_soft * jaxdsc.sim.simulate(one, record=(), limits=w.limits).integrals.lse_v)
    ref = np.zeros(3)
    for b in range(3):
        for x0 in states:
            one = jax.tree.map(lambda x, b=b: x[b], batch).replace(x0=jnp.asarray(x0, jnp.float32))
            ref[b] += float(w.peak) * max(float(smooth_peak(one.with_config(t_final=0.05))) - float(w.v_limit), 0.0) ** 2
    np.testing.assert_allclose(s, ref, rtol=2e-5)
    assert np.ptp(ref) > 0.01 * np.max(ref)  # the plants' designs differ, so a mis-paired restart would show
    np.testing.assert_allclose(np.asarray(peaks(batch, w.replace(startup_weight=0.125))), s / 8, rtol=1e-6)
    assert np.all(s > 1e3)  # the paper's gains: v(0) at the corners is far above M (the test is not vacuous)

    j0, _ = tune.batch_tracking_cost(batch, None, w0)
    j, aux = tune.batch_tracking_cost(batch, None, w)
    np.testing.assert_allclose(np.asarray(j), np.asarray(j0) + s, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(aux["startup"]), s, rtol=1e-6)
    je0, _ = tune.batch_tracking_cost(batch, None, w0, exact=True)
    je, auxe = tune.batch_tracking_cost(batch, None, w, exact=True)
    np.testing.assert_array_equal(np.asarray(je), np.asarray(je0))
    np.testing.assert_allclose(np.asarray(auxe["objective"]), np.asarray(j), rtol=1e-6)
    j1, _ = tune.tracking_cost(jax.tree.map(lambda x: x[1], batch), weights=w)
    assert float(j1) == pytest.approx(float(j[1]), rel=1e-5)

    space = tune.GainSpace(names=("lam", "tau"))
    u = tune.start_point(space, jax.tree.map(lambda x: x[0], batch))
    train = space.explicit(batch)
    g = jax.vmap(space.to_gains, in_axes=(None, 0))(u, train.gains)  # u's gains (a float32 round trip)
    j, aux = tune.batch_tracking_cost(train, g, w)
    je0, _ = tune.batch_tracking_cost(train, g, w0, exact=True)
    assert float(tune.batch_cost(space)(u, train, w)[0]) == pytest.approx(float(np.mean(j)), rel=1e-6)
    assert float(tune.batch_cost(space, exact=True)(u, train, w)[0]) == pytest.approx(float(np.mean(je0)), rel=1e-6)
    u2 = jax.tree.map(lambda x: x + 0.3, u)  # a second candidate
    jp, auxp = tune.population_cost(space)(jax.tree.map(lambda a, b: jnp.stack([a, b]), u2, u), train, w)
    assert float(jp[0]) == pytest.approx(float(tune.batch_cost(space)(u2, train, w)[0]), rel=1e-6)
    assert float(jp[1]) == pytest.approx(float(np.mean(j)), rel=1e-6) and float(jp[0]) != float(jp[1])
    np.testing.assert_allclose(np.asarray(auxp["startup"])[1], np.asarray(aux["startup"]), rtol=1e-6)
    # a limit above every start-up peak: the term is zero and J is unchanged
    assert np.all(np.asarray(peaks(batch, w.replace(v_limit=1e5))) == 0.0)


def test_startup_gradient_matches_central_differences_float64():
    """d(J + start-up terms)/du by reverse mode through the restarts equals central differences of the
    batch cost along a random direction, with and without the restarts (float64; the plants at the
    nominal x0 and start-up states near it, M = 20 below their start-up peak of 45, so every peak term is
    active and smooth: at x0's corners the paper's gains reach |v| ~ 400 and the loop is near blowing
    up, where a 1e-7 step changes the peak by hundreds)."""
    with jax.enable_x64(True):
        sc, batch = _batch(2, 0.05)
        train = batch.replace(x0=jnp.zeros_like(batch.x0))
        space = tune.GainSpace(names=("lam", "tau", "gamma", "K"))
        train = space.explicit(train)
        u = tune.start_point(space, jax.tree.map(lambda x: x[0], train))
        d = jax.tree.map(lambda x, k: jax.random.normal(k, x.shape, x.dtype), u,
                         dict(zip(u, jax.random.split(jax.random.key(0), len(u)), strict=True)))
        cost = tune.batch_cost(space)
        h = 1e-3  # truncation ~h² (the terms are smooth here), rounding ~1e-16 J/h
        slopes = {}
        for name, states in (("with", ((0.0, 0.0), (0.001, -0.001))), ("without", ())):
            w = tune.CostWeights(startup=states, v_limit=20.0, peak=0.01)
            j, grad, aux = tune.batch_value_and_grad(space)(u, train, w)
            fd = (float(cost(jax.tree.map(lambda a, b: a + h * b, u, d), train, w)[0])
                  - float(cost(jax.tree.map(lambda a, b: a - h * b, u, d), train, w)[0])) / (2 * h)
            ad = sum(float(jnp.vdot(grad[k], d[k])) for k in u)
            assert ad == pytest.approx(fd, rel=1e-5), name
            assert float(j) == pytest.approx(float(cost(u, train, w)[0]), rel=1e-12)
            slopes[name] = ad
        assert np.all(np.asarray(aux["peak"]) > 1.0)
        assert abs(slopes["with"] - slopes["without"]) > 0.1 * abs(slopes["without"])  # the restarts' share


def test_startup_settings_are_validated():
    sc, batch = _batch(2)
    space = tune.GainSpace(names=("tau",))
    with pytest.raises(ValueError, match="tuple of tuples"):
        tune.check_startup(tune.CostWeights(startup=[(0.0, 0.0)]), batch)
    for bad, says in ((((0.0,),), "2 finite floats"), (((0.0, float("nan")),), "finite floats"),
                      (((0.0, 0.0), (0.0,)), "2 finite floats")):
        with pytest.raises(ValueError, match=says):
            tune.check_startup(tune.CostWeights(startup=bad), batch)
    with pytest.raises(ValueError, match=r"startup_s \(0.055 s\): t_final"):
        tune.check_startup(tune.CostWeights(startup=((0.0, 0.0),), startup_s=0.055), batch)
    with pytest.raises(ValueError, match="CostWeights.startup"):  # optimize checks before tracing
        tune.optimize(space, batch, tune.CostWeights(startup=((0.0,),)), iters=1, method="cmaes")
    u = tune.start_point(space, jax.tree.map(lambda x: x[0], batch))
    with pytest.raises(ValueError, match="Forward adjoint"):
        tune.batch_value_and_grad(space, adjoint=jaxdsc.Forward())(u, space.explicit(batch),
                                                                   tune.CostWeights(startup=((0.0, 0.0),)))
