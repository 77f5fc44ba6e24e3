"""Closed-loop properties of the simulator (S-7, S-8, S-9)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdsc
from jaxdsc import scenario, sim


@pytest.fixture(scope="module")
def paper_run() -> jaxdsc.Result:
    # the full 50 s example at the default step: the first acceptance test
    return jaxdsc.rollout(jaxdsc.presets.yue2017())


def _np(x):
    return np.asarray(x)


def test_initial_values_match_spec(paper_run):
    r = paper_run
    # S-7.4: z_1(0) = 0, z_2(0) = -0.75, v(0) = 300 * 0.75 / 5 = 45, φ(0) = 0, α_1(0) = 0.75
    assert float(r.z1[0]) == pytest.approx(0.0, abs=1e-7)
    assert float(r.z[0, 1]) == pytest.approx(-0.75, rel=1e-6)
    assert float(r.v[0]) == pytest.approx(45.0, rel=1e-6)
    assert float(r.phi[0]) == pytest.approx(0.0, abs=1e-6)
    assert float(r.alpha[0, 0]) == pytest.approx(0.75, rel=1e-6)
    assert float(r.c_hat[0]) == pytest.approx(5.0)


def test_paper_example_tracks(paper_run):
    r = paper_run
    t, z1 = _np(r.t), _np(r.z1)
    assert t.shape == (5001,) and t[-1] == pytest.approx(50.0)
    assert not bool(r.diverged) and np.isinf(float(r.t_diverged))
    assert bool(np.all(_np(r.valid)))
    for name in sim.RECORD_FIELDS:
        assert np.all(np.isfinite(_np(getattr(r, name)))), name
    late = t >= 5.0
    # S-12: good tracking, |z_1| a few hundredths at most after the first seconds
    assert np.max(np.abs(z1[late])) < 0.03
    assert np.sqrt(np.mean(z1[t >= 25] ** 2)) < 0.01
    # ĉ within [ĉ_min, ĉ(0)] (projection, S-8); φ(v) within the ±150 axis of Fig. 7
    c = _np(r.c_hat)
    assert c.min() >= 0.5 - 1e-6 and c.max() <= 5.0 + 1e-6
    assert np.max(np.abs(_np(r.phi))) < 150.0
    # dense ~10 Hz band in v, mostly inside ±25 after the first half second
    v = _np(r.v)
    assert np.mean(np.abs(v[t > 0.5]) <= 25.0) > 0.95
    zc = np.sum(np.diff(np.sign(v[(t > 25)] - np.mean(v[t > 25]))) != 0) / 25.0 / 2.0
    assert 3.0 < zc < 20.0, f"dominant oscillation of v at about {zc:.1f} Hz"
    # step integrals agree with the record-grid statistics
    iz = float(r.integrals.iz1)
    assert iz == pytest.approx(np.mean(z1**2) * 50.0, rel=0.05)


def test_literal_preset_diverges_as_a_flag():
    r = jaxdsc.rollout(jaxdsc.presets.yue2017(literal=True), t_final=2.0)
    assert bool(r.diverged)
    td = float(r.t_diverged)
    assert 0.0 < td < 1.0  # S-8: ĉ collapses within the first fraction of a second
    assert np.all(np.isfinite(_np(r.v))) and np.all(np.isfinite(_np(r.x)))
    valid = _np(r.valid)
    t = _np(r.t)
    assert valid[0] and not valid[-1]
    assert np.all(valid == (t < td + 1e-9))
    assert np.all(np.isfinite([float(x) for x in jax.tree.leaves(r.integrals)]))


def test_jit_equals_eager():
    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=0.01, dt=1e-3, record_dt=0.005))  # eager runs op by op: keep it short
    with jax.disable_jit():
        eager = sim.simulate(sc)
    jitted = jax.jit(sim.simulate)(sc)
    for name in ("x", "x_hat", "v", "phi", "c_hat", "z"):
        np.testing.assert_allclose(_np(getattr(jitted, name)), _np(getattr(eager, name)), rtol=2e-5, atol=2e-5)


def test_vmap_equals_python_loop():
    base = jaxdsc.presets.yue2017(t_final=0.5)
    members = [
        base,
        base.replace(gains=base.gains.replace(tau=jnp.array([0.05]))),
        base.replace(x0=jnp.array([1e-3, 1e-3]), gains=base.gains.replace(lam=jnp.array([150.0, 200.0]))),
    ]
    batch = jaxdsc.rollout_batch(jaxdsc.stack(members))
    assert batch.v.shape == (3, 51)
    for i, m in enumerate(members):
        single = jaxdsc.rollout(m)
        for name in ("x", "v", "phi", "c_hat", "theta_hat_norm"):
            np.testing.assert_allclose(_np(getattr(batch, name))[i], _np(getattr(single, name)), rtol=1e-4, atol=1e-4)
    assert not np.allclose(_np(batch.v)[0], _np(batch.v)[1])


def test_batch_reuses_compiled_program():
    base = jaxdsc.presets.yue2017(t_final=0.1)
    b1 = jaxdsc.stack([base, base])
    jaxdsc.rollout_batch(b1)
    n0 = sim._simulate_batch_jit._cache_size()
    b2 = jaxdsc.stack([base.replace(x0=jnp.array([0.01, 0.0])), base.replace(x0=jnp.array([0.0, 0.02]))])
    jaxdsc.rollout_batch(b2)
    assert sim._simulate_batch_jit._cache_size() == n0
    # new gains and new plant values (delays included) are new inputs, not a new program
    g = base.gains.replace(lam=2 * base.gains.lam, gamma=0.5 * base.gains.gamma)
    coeffs = dict(base.params.coeffs, a_h1=jnp.asarray(1.5), d11_off=jnp.asarray(0.9))
    b3 = jaxdsc.stack([base.replace(gains=g), base.replace(params=base.params.replace(coeffs=coeffs))])
    jaxdsc.rollout_batch(b3)
    assert sim._simulate_batch_jit._cache_size() == n0


def test_shared_fields_give_the_same_numbers_and_are_checked():
    """A sweep of designs on one plant with the reference and the plant shared (computed once per
    step: the delays and the delay lines' read positions too) equals the unshared batch, records and
    integrals, also in tiles; a field that differs between loops, an unknown name or a bare string is refused
    before tracing."""
    base = jaxdsc.presets.yue2017(t_final=0.1)
    batch = jaxdsc.stack([base.replace(gains=base.gains.replace(lam=base.gains.lam * f)) for f in (1.0, 1.2, 0.8)])
    rec = ("yr", "z1", "v", "phi", "c_hat", "x")
    plain = jaxdsc.rollout_batch(batch, record=rec, workers=1)
    # in tiles of 2 (the last padded) too: map_tiles slices the stacked batch before the fields are cut
    got = jaxdsc.rollout_batch(batch, record=rec, workers=1, tile=2, shared=("params", "reference"))
    flat = jax.tree_util.tree_flatten_with_path(plain)[0]
    for (path, a), b in zip(flat, jax.tree.leaves(got), strict=True):
        assert np.shape(a) == np.shape(b), jax.tree_util.keystr(path)
        np.testing.assert_allclose(_np(b), _np(a), rtol=1e-6, atol=1e-7, err_msg=jax.tree_util.keystr(path))
    assert not np.allclose(_np(plain.v)[0], _np(plain.v)[1])  # the designs do differ
    other = base.replace(params=base.params.replace(coeffs=dict(base.params.coeffs, a_h1=jnp.asarray(1.5))))
    mixed = jaxdsc.stack([base, base, other])
    with pytest.raises(ValueError, match=r"shared: params.*a_h1.*differs between loops \(loop 2 vs loop 0\)"):
        jaxdsc.rollout_batch(mixed, shared=("reference", "params"))
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['gains'\]"):
        jaxdsc.rollout_batch(batch, shared=("gains",))
    with pytest.raises(ValueError, match="sequence of field names"):
        jaxdsc.rollout_batch(batch, shared="params")


def test_shared_plant_whose_rows_depend_on_the_coefficients_alone():
    """A plant of class (1) built by plants.strict_feedback with a row that depends on a coefficient
    alone (a batch axis of 1 when the plant is shared, B otherwise): shared and unshared agree."""
    base = jaxdsc.presets.chain(2, t_final=0.05)
    fs = [jaxdsc.presets._chain_f, lambda c, x: -0.2 * c["a"]]
    plant = jaxdsc.plants.strict_feedback(fs, [jaxdsc.presets._chain_h, None], [None, None],
                                          [jaxdsc.presets._chain_d, None], [None, None], max_delay=0.5, name="c-row")
    sc = base.replace(plant=plant)
    batch = jaxdsc.stack([sc.replace(x0=jnp.array([0.01 * i, 0.0])) for i in range(3)])
    plain = jaxdsc.rollout_batch(batch, record=("y",), workers=1)
    got = jaxdsc.rollout_batch(batch, record=("y",), workers=1, shared=("params",))
    np.testing.assert_allclose(_np(got.y), _np(plain.y), rtol=1e-6, atol=1e-7)
    assert not np.allclose(_np(plain.y)[0], _np(plain.y)[2])


def test_tiles_give_the_same_numbers():
    """rollout_batch in tiles (lax.map over slices of the batch, the last one padded) equals one
    scan over the whole batch, bit for bit; a bad tile is refused before tracing."""
    base = jaxdsc.presets.yue2017(t_final=0.05)
    batch = jaxdsc.stack([base.replace(x0=jnp.array([0.002 * i, 0.0])) for i in range(5)])
    whole = jaxdsc.rollout_batch(batch, record=("y", "v"), workers=1)
    tiled = jaxdsc.rollout_batch(batch, record=("y", "v"), tile=2, workers=1)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(tiled), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for bad in (0, -3, 1.5, True):
        with pytest.raises(ValueError, match="tile"):
            jaxdsc.rollout_batch(batch, tile=bad)


def test_workers_give_the_same_numbers():
    """rollout_batch split over threads (equal parts, the last padded) equals one scan, bit for bit,
    for a batch that does not divide evenly; the parts run at once; a bad ``workers`` is refused."""
    base = jaxdsc.presets.yue2017(t_final=0.05)
    batch = jaxdsc.stack([base.replace(x0=jnp.array([0.002 * i, 0.0])) for i in range(5)])
    one = jaxdsc.rollout_batch(batch, record=("z1", "c_hat"), workers=1)
    for w in (2, 3, 8):  # 3 + 2 (one padded), 2 + 2 + 1 ..., more workers than loops
        split = jaxdsc.rollout_batch(batch, record=("z1", "c_hat"), workers=w)
        assert split.z1.shape == one.z1.shape
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(split), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="workers"):
            jaxdsc.rollout_batch(batch, workers=bad)
    assert sim.default_workers() >= 1


def test_map_threads_keeps_order_and_overlaps():
    import threading
    import time

    running, peak, lock = [0], [0], threading.Lock()

    def f(x):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        time.sleep(0.05 * (3 - x % 3))  # later items finish first
        with lock:
            running[0] -= 1
        return x * x

    assert list(sim.map_threads(f, range(7), 3)) == [x * x for x in range(7)]
    assert peak[0] == 3
    assert list(sim.map_threads(f, range(4), 1)) == [0, 1, 4, 9]
    # a consumer that stops early leaves no call running
    it = sim.map_threads(f, range(100), 2)
    assert next(it) == 0
    it.close()
    assert running[0] == 0


def test_third_order_plant_tracks():
    r = jaxdsc.rollout(jaxdsc.presets.third_order(dt=5e-4))
    t, z1 = _np(r.t), _np(r.z1)
    assert not bool(r.diverged)
    assert np.all(np.isfinite(_np(r.x)))
    amp = np.max(np.abs(_np(r.yr)))
    assert np.sqrt(np.mean(z1[t >= 10] ** 2)) < 0.05 * amp
    assert r.x.shape[-1] == 3 and r.alpha.shape[-1] == 2


def test_dt_convergence_short_horizon():
    # RK4 with exact hysteresis: the error against a fine reference shrinks as dt halves
    sc = jaxdsc.presets.yue2017(t_final=1.0, record_dt=0.01)
    fine = jaxdsc.rollout(sc, dt=6.25e-5, record=("x", "v"))
    errs = []
    for dt in (1e-3, 5e-4, 2.5e-4):
        r = jaxdsc.rollout(sc, dt=dt, record=("x", "v"))
        errs.append(np.max(np.abs(_np(r.x) - _np(fine.x))))
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.25 * errs[0]


def test_float32_float64_agree():
    sc = jaxdsc.presets.yue2017(t_final=5.0)
    r32 = jaxdsc.rollout(sc, record=("t", "z1", "v", "phi"))
    jax.config.update("jax_enable_x64", True)
    try:
        r64 = jaxdsc.rollout(sc, record=("t", "z1", "v", "phi"))
        assert r64.v.dtype == jnp.float64
    finally:
        jax.config.update("jax_enable_x64", False)
    for a, b in ((r32, r64),):
        rms32, rms64 = np.sqrt(np.mean(_np(a.z1) ** 2)), np.sqrt(np.mean(_np(b.z1) ** 2))
        assert rms32 == pytest.approx(rms64, rel=5e-3)  # documented tolerance: 0.5 %
        for f in ("v", "phi"):
            x32, x64 = _np(getattr(a, f)), _np(getattr(b, f))
            rng = x64.max() - x64.min()
            assert abs(x32.max() - x64.max()) < 0.01 * rng and abs(x32.min() - x64.min()) < 0.01 * rng


def test_record_subset_and_integrals_only():
    sc = jaxdsc.presets.yue2017(t_final=0.2)
    r = jaxdsc.rollout(sc, record=("z1",))
    assert r.z1.shape == (21,) and r.v is None
    r0 = jaxdsc.rollout(sc, record=())
    assert r0.z1 is None and float(r0.integrals.iv2) > 0
    with pytest.raises(ValueError, match="unknown record field"):
        jaxdsc.rollout(sc, record=("nope",))


def test_no_buffer_copies_in_the_loop():
    # the ring buffer must be updated in place (write first, then read); a
    # buffer-sized copy in the compiled loop is the regression that makes long delays O(L) per step
    base = jaxdsc.presets.yue2017(t_final=0.1, dt=1e-3)
    L = scenario.history_length(base)
    for batch_size in (1, 4):
        if batch_size == 1:
            txt = jax.jit(lambda s: sim.simulate(s, ())).lower(scenario.as_float(base)).compile().as_text()
            shape = f"f32[4,{L}]"
        else:
            b = scenario.as_float(jaxdsc.stack([base] * batch_size))
            txt = jax.jit(lambda s: sim.simulate_batch(s, ())).lower(b).compile().as_text()
            shape = f"f32[4,{L},{batch_size}]"
        copies = [ln for ln in txt.splitlines() if " copy(" in ln and shape in ln.split("=")[1].split(" copy(")[0]]
        assert not copies, copies[:3]
        assert shape in txt  # the buffer is really there


def test_bad_effort_limits_are_refused_before_tracing():
    sc = jaxdsc.presets.yue2017(t_final=0.05)
    for lim, field in ((jaxdsc.EffortLimits(v_soft=0.0), "limits.v_soft"),
                       (jaxdsc.EffortLimits(v_limit=float("nan")), "limits.v_limit"),
                       (jaxdsc.EffortLimits(v_limit=-1.0), "limits.v_limit")):
        with pytest.raises(ValueError, match=field):
            jaxdsc.rollout(sc, limits=lim)
        with pytest.raises(ValueError, match=field):
            jaxdsc.rollout_batch(jaxdsc.stack([sc, sc]), limits=lim)


def test_threads_keep_the_callers_jax_settings():
    """map_threads runs its calls under the caller's thread-local settings: float64 under
    ``jax.enable_x64`` stays float64 in the worker threads (rollout_batch splits into threads)."""
    with jax.enable_x64(True):
        dtypes = list(sim.map_threads(lambda _: jnp.zeros(1).dtype, range(4), 2))
        assert dtypes == [jnp.float64] * 4
        base = scenario.as_float(jaxdsc.presets.yue2017(t_final=0.02))
        batch = jaxdsc.stack([base, base.replace(x0=base.x0 + 0.001)])
        one = jaxdsc.rollout_batch(batch, record=("y",), workers=1)
        two = jaxdsc.rollout_batch(batch, record=("y",), workers=2)
        assert two.y.dtype == jnp.float64
        np.testing.assert_array_equal(np.asarray(one.y), np.asarray(two.y))
    assert list(sim.map_threads(lambda _: jnp.zeros(1).dtype, range(2), 2)) == [jnp.float32] * 2
