"""Bad input is rejected in Python, before tracing, with a ValueError naming the field."""

from __future__ import annotations

import jax.numpy as jnp
import pytest

import jaxdsc
from jaxdsc import presets


@pytest.fixture
def sc() -> jaxdsc.Scenario:
    return presets.yue2017(t_final=0.1)


@pytest.mark.parametrize("dt", [0.0, -1e-4, float("nan"), float("inf")])
def test_bad_dt(sc, dt):
    with pytest.raises(ValueError, match="dt"):
        jaxdsc.rollout(sc, dt=dt)


@pytest.mark.parametrize("tf", [0.0, -5.0, float("nan")])
def test_bad_t_final(sc, tf):
    with pytest.raises(ValueError, match="t_final"):
        jaxdsc.rollout(sc, t_final=tf)


def test_t_final_not_on_record_grid(sc):
    with pytest.raises(ValueError, match="multiple of record_dt"):
        jaxdsc.rollout(sc, t_final=0.105)


def test_record_dt_not_multiple_of_dt(sc):
    with pytest.raises(ValueError, match="record_dt"):
        jaxdsc.rollout(sc, dt=3e-3)


@pytest.mark.parametrize(
    "name,value",
    [
        ("lam", [299.0, -1.0]), ("tau", [0.0]), ("gamma", [1.0, 0.0]), ("kappa", -0.1), ("sigma_beta", 0.0),
        ("sigma_c", -1.0), ("sigma_eps", 0.0), ("sigma_theta", [0.1, 0.0]), ("sigma_omega", [0.0]),
        ("ell", 0.0), ("varsigma", 0.0), ("eps", 0.0), ("c_min", 0.0),
    ],
)
def test_non_positive_gain(sc, name, value):
    bad = sc.replace(gains=sc.gains.replace(**{name: jnp.asarray(value)}))
    with pytest.raises(ValueError, match=f"gains.{name} must be > 0"):
        jaxdsc.rollout(bad)


def test_nan_in_gains_and_initial_state(sc):
    with pytest.raises(ValueError, match="gains.lam must be finite"):
        jaxdsc.rollout(sc.replace(gains=sc.gains.replace(lam=jnp.array([jnp.nan, 300.0]))))
    with pytest.raises(ValueError, match="x0 must be finite"):
        jaxdsc.rollout(sc.replace(x0=jnp.array([0.0, jnp.inf])))
    with pytest.raises(ValueError, match="init.beta0 must be finite"):
        jaxdsc.rollout(sc.replace(init=sc.init.replace(beta0=jnp.asarray(jnp.nan))))


def test_c_hat0_positive(sc):
    with pytest.raises(ValueError, match=r"init.c0"):
        jaxdsc.rollout(sc.replace(init=sc.init.replace(c0=jnp.asarray(0.0))))
    with pytest.raises(ValueError, match=r"c_min"):
        jaxdsc.rollout(sc.replace(init=sc.init.replace(c0=jnp.asarray(0.3))))


def test_shape_mismatches(sc):
    with pytest.raises(ValueError, match="rule count"):
        jaxdsc.rollout(sc.replace(init=sc.init.replace(theta0=jnp.zeros((2, 5)))))
    with pytest.raises(ValueError, match=r"x0 has shape \(3,\), expected \(2,\)"):
        jaxdsc.rollout(sc.replace(x0=jnp.zeros(3)))
    with pytest.raises(ValueError, match="gains.K has shape"):
        jaxdsc.rollout(sc.replace(gains=sc.gains.replace(K=jnp.zeros(3))))


def test_delay_negative_or_too_long(sc):
    c = dict(sc.params.coeffs)
    neg = sc.replace(params=sc.params.replace(coeffs={**c, "d11_off": jnp.asarray(0.2)}))
    with pytest.raises(ValueError, match="goes negative"):
        jaxdsc.rollout(neg, t_final=5.0)
    long = sc.replace(params=sc.params.replace(coeffs={**c, "d21_off": jnp.asarray(1.2)}))
    with pytest.raises(ValueError, match="longer than the history buffer"):
        jaxdsc.rollout(long, t_final=5.0)
    # on the short horizon sin t stays small, so the same delay is valid: the check is on the grid
    jaxdsc.rollout(long, t_final=0.1)


def test_hysteresis_params(sc):
    hp = sc.params.hysteresis
    with pytest.raises(ValueError, match="c must be > B1"):
        jaxdsc.rollout(sc.replace(params=sc.params.replace(hysteresis=hp.replace(B1=jnp.asarray(4.0)))))
    with pytest.raises(ValueError, match="alpha must be > 0"):
        jaxdsc.rollout(sc.replace(params=sc.params.replace(hysteresis=hp.replace(alpha=jnp.asarray(0.0)))))


def test_unknown_preset_and_keywords():
    with pytest.raises(ValueError, match="unknown preset"):
        presets.get("yue2018")
    with pytest.raises(ValueError, match="unknown keyword"):
        presets.get("yue2017", literall=True)
    with pytest.raises(ValueError, match="unknown field"):
        presets.yue2017().replace(gainz=None)
    with pytest.raises(ValueError, match="unknown simulation setting"):
        presets.yue2017().with_config(stepsize=1e-3)


def test_batch_validation():
    a = presets.yue2017(t_final=0.1)
    with pytest.raises(ValueError, match="rollout_batch"):
        jaxdsc.rollout(jaxdsc.stack([a, a]))
    with pytest.raises(ValueError, match="one leading axis"):
        jaxdsc.rollout_batch(a)
    with pytest.raises(ValueError, match="array shapes"):
        jaxdsc.stack([a, a.replace(x0=jnp.zeros(3))])
    bad = a.replace(gains=a.gains.replace(tau=jnp.array([-0.1])))
    with pytest.raises(ValueError, match="gains.tau must be > 0"):
        jaxdsc.rollout_batch(jaxdsc.stack([a, bad]))
