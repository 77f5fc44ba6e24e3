"""The tunable design space beyond the gains (issue #13): a traced rule base (shared or per input),
θ̂(0) and per-rule γ/σ̄ — equal to the static path where they coincide, ordered and positive for
every u, differentiable (float64 central differences), and the ladder's sizes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdsc
from jaxdsc import fuzzy, montecarlo, scenario, tune


def _short(t_final: float = 0.1, dt: float = 1e-3) -> jaxdsc.Scenario:
    return jaxdsc.presets.yue2017(t_final=t_final, dt=dt, record_dt=0.01)


def test_traced_basis_equals_static_basis_and_reference():
    with jax.enable_x64(True):
        rules = fuzzy.FuzzyRules((-1.0, -0.3, 0.4, 1.2), (0.5, 2.0, 0.8, 2.0))
        rng = np.random.default_rng(0)
        x = jnp.asarray(rng.normal(0, 2, (2, 50)))
        c = jnp.broadcast_to(jnp.asarray(rules.centres)[None, :, None], (2, 4, 50))
        s = jnp.broadcast_to(jnp.asarray(rules.widths)[None, :, None], (2, 4, 50))
        np.testing.assert_allclose(fuzzy.basis_lead_params(x, c, s), fuzzy.basis_lead(x, rules), rtol=1e-12)
        # per-input rules against the direct product/ratio form of eq. (5)
        c2 = c + jnp.asarray([0.0, 0.3])[:, None, None]
        s2 = s * jnp.asarray([1.0, 1.7])[:, None, None]
        mu = jnp.exp(-0.5 * ((x[:, None] - c2) / s2) ** 2)
        ref = jnp.prod(mu, axis=0) / jnp.sum(jnp.prod(mu, axis=0), axis=0)
        np.testing.assert_allclose(fuzzy.basis_lead_params(x, c2, s2), ref, rtol=1e-10)
        # finite far outside the rule range, rows sum to one
        far = fuzzy.basis_lead_params(jnp.full((2, 1), 1e9), c2[..., :1], s2[..., :1])
        assert np.all(np.isfinite(far)) and float(jnp.sum(far)) == pytest.approx(1.0)


def test_explicit_design_gives_the_same_closed_loop():
    """The static rule base and init.theta0, written into the gains as traced values, give the same
    trajectory (float64); per-rule γ/σ̄ broadcast from per-approximator values too."""
    with jax.enable_x64(True):
        sc = scenario.as_float(_short(0.2))
        sc = sc.replace(init=sc.init.replace(theta0=jnp.full((2, 7), 0.01)))
        ex = tune.GainSpace.ladder("d125").explicit(sc)
        assert ex.gains.rules is not None and ex.gains.gamma.shape == (2, 7) and ex.gains.theta0.shape == (2, 7)
        a = jaxdsc.rollout(sc, record=("z1", "v"))
        b = jaxdsc.rollout(ex, record=("z1", "v"))
        np.testing.assert_allclose(np.asarray(b.z1), np.asarray(a.z1), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(b.v), np.asarray(a.v), rtol=1e-9, atol=1e-9)
        # θ̂(0) in the gains overrides init.theta0
        c = jaxdsc.rollout(ex.replace(gains=ex.gains.replace(theta0=jnp.zeros((2, 7)))), record=("z1",))
        assert not np.allclose(np.asarray(c.z1), np.asarray(a.z1))


def test_ladder_sizes_and_ordered_positive_rules():
    sc = scenario.as_float(_short())
    sizes = {r: tune.GainSpace.ladder(r).size(tune.start_point(tune.GainSpace.ladder(r), sc)) for r in tune.LADDER}
    assert sizes == {"d10": 10, "d17": 17, "d45": 45, "d125": 125}
    rng = np.random.default_rng(1)
    for rung in ("d45", "d125"):
        space = tune.GainSpace.ladder(rung)
        base = space.explicit(sc).gains
        u0 = space.to_unconstrained(base)
        # the start maps back to itself
        g0 = space.to_gains(u0, base)
        for a in range(3):
            np.testing.assert_allclose(g0.rules.centres[a], base.rules.centres[a], atol=1e-5)
            np.testing.assert_allclose(g0.rules.widths[a], base.rules.widths[a], rtol=1e-5)
        for _ in range(20):  # any u: strictly ordered centres, widths inside their bounds
            u = {k: v + jnp.asarray(rng.normal(0, 5, np.shape(v)), v.dtype) for k, v in u0.items()}
            g = space.to_gains(u, base)
            lo, hi = tune.RULE_WIDTH_BOUNDS
            for c, w in zip(g.rules.centres, g.rules.widths, strict=True):
                assert np.all(np.diff(np.asarray(c), axis=-1) > 0)
                assert np.all((np.asarray(w) >= lo * (1 - 1e-6)) & (np.asarray(w) <= hi * (1 + 1e-6)))  # float32
    with pytest.raises(ValueError, match="strictly increasing"):
        space = tune.GainSpace(names=("rules",))
        bad = space.explicit(sc).gains
        bad = bad.replace(rules=bad.rules.replace(centres=tuple(c[:, ::-1] for c in bad.rules.centres)))
        space.to_unconstrained(bad)
    with pytest.raises(ValueError, match="not both"):
        tune.GainSpace(names=("rules", "rules_input"))
    with pytest.raises(ValueError, match="widths"):
        bad = tune.GainSpace(names=("rules",)).explicit(sc)
        bad = bad.replace(gains=bad.gains.replace(rules=bad.gains.rules.replace(
            widths=tuple(-w for w in bad.gains.rules.widths))))
        scenario.validate(bad)


def test_gains_dict_round_trip_with_rules():
    sc = scenario.as_float(_short())
    g = tune.GainSpace.ladder("d125").explicit(sc).gains
    d = tune.gains_to_dict(g)
    back = tune.gains_from_dict(d, sc.gains)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(back), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert "rules" not in tune.gains_to_dict(sc.gains)  # None fields are left out


def _fd_problem():
    sc = scenario.as_float(_short(0.1))
    sc = sc.replace(init=sc.init.replace(theta0=jnp.full((2, 7), 0.05)))
    batch = scenario.as_float(montecarlo.sample(sc, montecarlo.default_uncertainty(), jnp.arange(2), seed=5))
    return batch, scenario.as_float(tune.CostWeights(v_limit=20.0, peak=0.01))


@pytest.mark.slow  # two more gradient compiles (~100 s); the reverse mode on the new leaves is checked below
def test_forward_equals_reverse_on_the_rule_base_float64():
    """Forward mode carries the new leaves too (on the shared rule base: 14 tangents)."""
    with jax.enable_x64(True):
        batch, w = _fd_problem()
        shared = tune.GainSpace(names=("rules",))
        us = tune.start_point(shared, jax.tree.map(lambda x: x[0], batch))
        sb = shared.explicit(batch)
        _, gr, _ = tune.batch_value_and_grad(shared)(us, sb, w)
        _, gf, _ = tune.batch_value_and_grad(shared, jaxdsc.Forward())(us, sb, w)
        for k in us:
            assert np.any(np.asarray(gr[k]) != 0)
            np.testing.assert_allclose(np.asarray(gf[k]), np.asarray(gr[k]), rtol=1e-7, atol=1e-10)


def test_grad_of_rule_centres_widths_theta0_matches_central_differences_float64():
    """d J / d u for the per-input rule base, θ̂(0) and per-rule γ, through the default reverse mode
    (batch_value_and_grad: one pass at this size), against central differences.  Short horizon, so the cost has few
    kinks; the step is small (1e-6) for the same reason."""
    with jax.enable_x64(True):
        batch, w = _fd_problem()
        space = tune.GainSpace(names=("gamma", "rules_input", "theta0"), per_rule=True)
        batch = space.explicit(batch)
        u0 = tune.start_point(space, jax.tree.map(lambda x: x[0], batch))
        j, g, _ = tune.batch_value_and_grad(space)(u0, batch, w)
        cost = tune.batch_cost(space)
        gmax = max(float(jnp.max(jnp.abs(v))) for v in g.values())
        eps = 1e-6
        checked = 0
        rng = np.random.default_rng(2)
        for k in ("rules_centres", "rules_widths", "theta0", "gamma"):
            base = np.asarray(u0[k])
            flat = [np.unravel_index(i, base.shape) for i in rng.choice(base.size, 6, replace=False)]
            for idx in flat:
                e = np.zeros_like(base)
                e[idx] = eps
                fd = (float(cost(dict(u0, **{k: jnp.asarray(base + e)}), batch, w)[0])
                      - float(cost(dict(u0, **{k: jnp.asarray(base - e)}), batch, w)[0])) / (2 * eps)
                ad = float(np.asarray(g[k])[idx])
                scale = max(abs(fd), abs(ad))
                if scale < 1e-3 * gmax:  # tiny components: their FD is dominated by the kinks' error
                    continue
                assert abs(ad - fd) / scale < 1e-4, (k, idx, ad, fd)
                checked += 1
        assert checked >= 4
