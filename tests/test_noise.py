"""Measurement noise on y (scenario.MeasurementNoise): off by default, reproducible, held."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdsc
from jaxdsc import montecarlo, presets, scenario, sim


@pytest.fixture(scope="module")
def sc():
    return presets.yue2017(t_final=0.2)


def test_zero_noise_equals_no_noise(sc):
    r0 = jaxdsc.rollout(sc)
    r1 = jaxdsc.rollout(sc.with_noise(0.0, seed=1))
    for f in ("v", "x", "x_hat", "c_hat", "z1"):
        np.testing.assert_array_equal(np.asarray(getattr(r0, f)), np.asarray(getattr(r1, f)))


def test_noise_is_reproducible_and_seeded(sc):
    a = jaxdsc.rollout(sc.with_noise(0.002, seed=1))
    b = jaxdsc.rollout(sc.with_noise(0.002, seed=1))
    c = jaxdsc.rollout(sc.with_noise(0.002, seed=2))
    np.testing.assert_array_equal(np.asarray(a.v), np.asarray(b.v))
    assert np.abs(np.asarray(a.v) - np.asarray(c.v)).max() > 1e-3
    clean = jaxdsc.rollout(sc)
    assert np.abs(np.asarray(a.v) - np.asarray(clean.v)).max() > 1e-3


def test_noise_samples_are_held_and_have_the_given_std():
    s = scenario.as_float(presets.yue2017(t_final=0.2).with_noise(0.5, seed=3, noise_dt=1e-3))
    m = s.config.noise_stride
    assert m == 4  # 1 ms at the default 0.25 ms step
    n = np.array([float(sim.measurement_noise(s, jnp.asarray(k, jnp.int32))) for k in range(4000)])
    held = n.reshape(-1, m)
    assert np.all(held == held[:, :1])  # constant within a hold period
    assert abs(held[:, 0].std() - 0.5) < 0.05 and abs(held[:, 0].mean()) < 0.05  # 1000 draws


def test_batch_streams_are_independent_and_match_single_runs(sc):
    scn = sc.with_noise(0.002, seed=5)
    unc = montecarlo.Uncertainty.from_dict(
        {"noise.std": {"kind": "uniform", "low": 0.0, "high": 0.004, "mode": "absolute"}})
    batch = montecarlo.sample(scn, unc, jnp.arange(3), seed=0)
    keys = np.asarray(batch.noise.key)
    assert len({tuple(k) for k in keys}) == 3
    rb = jaxdsc.rollout_batch(batch)
    for i in range(3):
        ri = jaxdsc.rollout(jax.tree.map(lambda x, i=i: x[i], batch))
        np.testing.assert_allclose(np.asarray(rb.v[i]), np.asarray(ri.v), rtol=1e-5, atol=1e-5)


def test_noise_validation(sc):
    with pytest.raises(ValueError, match="noise.std must be >= 0"):
        jaxdsc.rollout(sc.with_noise(-0.1, seed=0))
    with pytest.raises(ValueError, match="noise_dt .* integer multiple of dt"):
        jaxdsc.rollout(sc.with_noise(0.1, seed=0, noise_dt=3.3e-4))
    with pytest.raises(ValueError, match="only 'noise.std' can vary"):
        montecarlo.Uncertainty.from_dict({"noise.std": {"kind": "uniform", "low": 0, "high": 1}}).check_paths(sc)
