"""Gradients of the tracking cost against central finite differences, and grad-of-vmap ==
vmap-of-grad == forward mode (issue: gain tuning).  Apart from test_tune.py because these float64
gradient compiles are the suite's longest tests: as their own file, pytest-xdist (``--dist loadfile``)
runs them beside the rest."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdsc
from jaxdsc import montecarlo, scenario, tune


def _short(t_final: float = 0.1, dt: float = 1e-3) -> jaxdsc.Scenario:
    return jaxdsc.presets.yue2017(t_final=t_final, dt=dt, record_dt=0.01)


def test_grad_matches_central_differences_float64():
    with jax.enable_x64(True):
        # ĉ_min = 1.9: ĉ (5 at t = 0) reaches the projection's floor at t ≈ 0.08 s, so the
        # projection (S-8) is active and dJ/dĉ_min is not zero
        sc = _short(0.1, 1e-3)
        sc = scenario.as_float(sc.replace(gains=sc.gains.replace(c_min=jnp.asarray(1.9))))
        names = ("lam", "tau", "gamma", "sigma_theta", "sigma_beta", "sigma_c", "sigma_eps", "kappa", "c_min")
        space = tune.GainSpace(names=names)
        # every term active (the peak too: max|v| = 45 > M); the peak weight is kept small so that
        # J stays O(10) and the differences' rounding (~1e-16 J/eps) stays far below small gradients
        w = scenario.as_float(tune.CostWeights(v_limit=20.0, peak=0.01))
        assert float(tune.tracking_cost(sc, weights=w, adjoint=jaxdsc.Direct())[1]["peak"]) > 1.0

        def f(u):
            return tune.tracking_cost(sc, space.to_gains(u, sc.gains), w, jaxdsc.Tape())[0]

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
        assert checked >= 9 and abs(float(g["c_min"])) > 1e-6


@pytest.mark.slow  # three gradient programs (~115 s on 2 cores); the tape and FD tests cover the default path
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
        jf, g3, af = tune.batch_value_and_grad(space, jaxdsc.Forward())(u, batch, w)
        np.testing.assert_allclose(np.asarray(ar["cost"]), np.asarray(af["cost"]), rtol=1e-12)
        assert float(jr) == pytest.approx(float(jf), rel=1e-12)
        for k in u:
            assert np.any(np.asarray(g1[k]) != 0)
            np.testing.assert_allclose(np.asarray(g1[k]), np.asarray(g2[k]), rtol=1e-8)
            np.testing.assert_allclose(np.asarray(g3[k]), np.asarray(g2[k]), rtol=1e-8, atol=1e-12)
