"""The smoothed training surrogate (issue #13, item 3): SimConfig.smooth_vdot / smooth_chat
round the kink of the backlash law (12) at reversals of v (the exact model is its limit of zero
width) and replace the ĉ projection's gate (S-8) by a sigmoid; a Gradient trained on the
surrogate still reports (and selects its best iterate by) the exact cost."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

import jaxdsc
from jaxdsc import controller, hysteresis, montecarlo, scenario, tune

P = hysteresis.Backlash(alpha=jnp.asarray(1.0), c=jnp.asarray(3.1635), B1=jnp.asarray(0.345))


def test_smoothed_backlash_tends_to_exact_and_is_c1_at_a_reversal():
    u, va = jnp.asarray(0.3), jnp.asarray(0.7)
    dvs = jnp.asarray([-0.2, -0.05, 0.05, 0.2])
    exact = hysteresis.segment(u, va, va + dvs, P)
    errs = [float(jnp.max(jnp.abs(hysteresis.segment(u, va, va + dvs, P, w) - exact))) for w in (1e-2, 5e-3, 2.5e-3)]
    # O(w) away from the kink (|dv| -> |dv| - w + O(w²/|dv|)): halving w halves the error
    assert all(0.45 < b / a < 0.55 for a, b in zip(errs[:-1], errs[1:], strict=True)) and errs[2] < 4 * 2.5e-3
    # at the reversal dv = 0 the exact update has a kink (one-sided slopes differ by 2 α u), the surrogate not
    with jax.enable_x64(True):
        u64, va64 = jnp.float64(0.3), jnp.float64(0.7)

        def slope(w: float, side: float) -> float:
            f = lambda x: hysteresis.segment(u64, va64, va64 + x, P, w)  # noqa: E731
            h = 1e-7 * side
            return float((f(h) - f(0.0)) / h)

        assert slope(0.0, 1.0) - slope(0.0, -1.0) == pytest.approx(-2 * 1.0 * 0.3, rel=1e-4)
        assert abs(slope(1e-3, 1.0) - slope(1e-3, -1.0)) < 1e-3


def test_sigmoid_gate_of_the_projection():
    gains = jaxdsc.presets.yue2017().gains
    a, c0, v = jnp.asarray(1.0), jnp.asarray(1.0), jnp.asarray(3.0)  # a large v: the unprojected RHS is < 0

    def rhs(c_hat, s):
        return float(controller.c_hat_rhs(gains, a, jnp.asarray(c_hat), c0, v, True, s))

    def free(c_hat):
        return float(controller.c_hat_rhs(gains, a, jnp.asarray(c_hat), c0, v, False))

    c_min, s = float(gains.c_min), 0.01
    assert free(c_min) < 0 and rhs(c_min, 0.0) == 0.0  # the exact gate holds a loop on the floor
    assert rhs(c_min, s) == pytest.approx(0.5 * free(c_min), rel=1e-6)  # the surrogate's: one half
    assert abs(rhs(c_min - 0.2, s)) < 1e-6 * abs(free(c_min - 0.2))  # well below: gated
    assert rhs(c_min + 0.2, s) == pytest.approx(free(c_min + 0.2), rel=1e-6) == rhs(c_min + 0.2, 0.0)
    grads = [float(jax.grad(lambda c: controller.c_hat_rhs(gains, a, c, c0, v, True, s))(jnp.asarray(c_min + d)))
             for d in (-1e-4, 1e-4)]
    assert grads[0] == pytest.approx(grads[1], rel=0.05)  # no jump of the slope across the floor


def test_validation_names_the_field():
    sc = jaxdsc.presets.yue2017(t_final=0.1)
    for name in ("smooth_vdot", "smooth_chat"):
        with pytest.raises(ValueError, match=name):
            scenario.validate(sc.with_config(**{name: -1.0}))


def test_gradient_on_the_surrogate_reports_the_exact_cost_and_the_backlash_surrogate_tends_to_exact():
    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=0.2, dt=5e-4, record_dt=0.01))
    train = montecarlo.sample(sc, montecarlo.default_uncertainty(), jnp.arange(2), 0)
    w = scenario.as_float(tune.CostWeights(peak=0.0))
    space = tune.GainSpace(names=("lam",))
    m = tune.Gradient(opt=tune.make_optimizer(lr=0.05, iters=2), adjoint=jaxdsc.Forward(), smooth_vdot=300.0)
    assert not m.exact and tune.Gradient().exact
    st = tune.optimize(space, train, w, 2, state=tune.init(space, sc, m), patience=10, method=m)
    row = st.history[0]
    cost = tune.batch_cost(space)
    u0 = tune.start_point(space, sc)
    j_exact = float(cost(u0, train, w)[0])
    assert row["cost"] == pytest.approx(j_exact, rel=1e-6)  # reported: the exact model's cost
    # the backlash surrogate's cost approaches the exact one linearly in the width
    j_fine = float(cost(u0, train.with_config(smooth_vdot=30.0), w)[0])
    coarse, fine = abs(row["surrogate_cost"] / j_exact - 1), abs(j_fine / j_exact - 1)
    assert 5 < coarse / fine < 20 and fine < 1e-3
