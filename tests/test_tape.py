"""Reverse mode with a tape of node samples (``adjoint.Tape``, the default of a long or large gradient).

1. ``delay.buffer_at`` rebuilds the ring buffer at any step from the initial buffer and the tape,
   exactly as the step's writes left it — across several wraps of the ring.
2. The gradient of a cost through the tape scheme over several segments, and through one pass
   storing every step (the default of a small gradient), and with ``-m slow`` with a tail segment
   and through nested checkpointing, equals plain autodiff through the scan in float64 for a
   batch of different plants (values equal to rounding).
3. The default adjoint of a gradient (``tune.gradient_adjoint``) is that one pass while loops ×
   steps stays under ``tune.ONE_PASS_LOOP_STEPS``, else the tape.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdsc
from jaxdsc import adjoint, delay, montecarlo, scenario, sim, tune


def test_buffer_at_matches_the_writes_across_wraps():
    rng = np.random.default_rng(1)
    s, length, b, steps = 3, 7, 2, 30  # four wraps
    buf0 = jnp.asarray(rng.normal(size=(s, length, b)))
    tape = jnp.asarray(rng.normal(size=(steps, s, b)))
    buf = buf0
    for k in range(steps + 1):
        np.testing.assert_array_equal(np.asarray(delay.buffer_at(buf0, tape, jnp.asarray(k))), np.asarray(buf))
        if k < steps:
            buf = delay.write(buf, jnp.asarray(k), tape[k])


@pytest.fixture(scope="module")
def batch64():
    with jax.enable_x64(True):
        sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=0.07, dt=1e-3))
        return scenario.as_float(montecarlo.sample(sc, montecarlo.default_uncertainty(), jnp.arange(2), seed=5))


def _cost(batch, gains, adj):
    res = sim.simulate_batch(batch.replace(gains=gains), record=(), adjoint=adj)
    it = res.integrals
    return jnp.sum(it.iz1 + 0.1 * it.iv2 + 1e-3 * it.idv2 + it.ipen + 0.5 * it.lse_v)


@pytest.fixture(scope="module")
def plain_grad(batch64):
    with jax.enable_x64(True):
        return jax.jit(jax.value_and_grad(lambda g: _cost(batch64, g, adjoint.Direct())))(batch64.gains)


@pytest.mark.parametrize("adj", [
    adjoint.Tape(chunk=35),  # 2 segments
    adjoint.Nested(levels=1),  # one pass storing every step: the default of a small gradient
    # each further float64 gradient compile costs about a minute: a tail segment (2 segments of 30 + 10
    # steps) and nested checkpointing (the earlier default) run with -m slow
    pytest.param(adjoint.Tape(chunk=30), marks=pytest.mark.slow),
    pytest.param(adjoint.Nested(levels=2), marks=pytest.mark.slow),
])
def test_gradient_equals_plain_autodiff(batch64, plain_grad, adj):
    # one segment, the default at short horizons, is what test_tune's finite-difference test runs
    with jax.enable_x64(True):
        assert batch64.config.steps == 70
        v_ref, g_ref = plain_grad
        v, g = jax.jit(jax.value_and_grad(lambda g: _cost(batch64, g, adj)))(batch64.gains)
        assert float(v) == pytest.approx(float(v_ref), rel=1e-12)
        nonzero = 0
        flat_ref = jax.tree_util.tree_flatten_with_path(g_ref)[0]
        for (path, r), a in zip(flat_ref, jax.tree.leaves(g), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(r), rtol=1e-9, atol=1e-12 * float(abs(v_ref)),
                                       err_msg=f"{adj} {jax.tree_util.keystr(path)}")
            nonzero += int(np.any(np.asarray(r) != 0))
        assert nonzero >= 5


def test_gradient_default_is_one_pass_when_it_fits(batch64, monkeypatch):
    assert tune.gradient_adjoint(None, batch64) == adjoint.Nested(levels=1)  # 2 loops x 70 steps
    assert tune.gradient_adjoint(None, jax.tree.map(lambda x: x[0], batch64)) == adjoint.Nested(levels=1)
    monkeypatch.setattr(tune, "ONE_PASS_LOOP_STEPS", 140)
    assert tune.gradient_adjoint(None, batch64) == adjoint.Nested(levels=1)  # the bound itself still fits
    monkeypatch.setattr(tune, "ONE_PASS_LOOP_STEPS", 139)
    assert tune.gradient_adjoint(None, batch64) == adjoint.Tape()  # memory independent of the buffer length
    assert tune.gradient_adjoint(adjoint.Tape(chunk=7), batch64) == adjoint.Tape(chunk=7)  # as given
    with pytest.raises(ValueError, match="adjoint must be"):
        tune.gradient_adjoint("tape", batch64)


def test_segment_length_prefers_divisors():
    assert adjoint._segment_length(200_000, 500) == 500
    assert adjoint._segment_length(1_000, 300) == 250
    assert adjoint._segment_length(70, 30) == 30  # no divisor of 70 in [15, 30]: a tail segment
    assert adjoint._segment_length(40, 500) == 40


def test_bad_adjoint_is_refused(batch64):
    with jax.enable_x64(True), pytest.raises(ValueError, match="adjoint must be"):
        sim.simulate_batch(batch64, record=(), adjoint="sqrt")
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="Tape.chunk must be"):
            adjoint.Tape(chunk=bad)
        with pytest.raises(ValueError, match="Nested.levels must be"):
            adjoint.Nested(levels=bad)
