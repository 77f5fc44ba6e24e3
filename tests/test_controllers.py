"""Controllers as a choice (jaxdsc.controllers): the paper's DSC through the protocol, exact
backstepping with AD-computed α̇, and the PID baseline."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdsc
from jaxdsc import backstepping, controllers, pid, presets, scenario, sim, tune

GOLDEN = Path(__file__).parent / "data" / "dsc_pre_protocol.npz"


def test_dsc_through_the_protocol_equals_the_pre_protocol_loop():
    """tests/data/dsc_pre_protocol.npz was written (float64) by the loop as it was before the controller
    protocol (revision f53e655); the protocol's DSC reproduces it (bit for bit on the machine that made it,
    to 1e-12 here so that another CPU's rounding cannot fail it)."""
    ref = np.load(GOLDEN)
    with jax.enable_x64(True):
        for name, T in (("yue2017", 0.5), ("third_order", 0.3)):
            sc = presets.get(name, t_final=T)
            assert sc.controller is controllers.DSC
            r = jaxdsc.rollout(sc)
            for key in ref.files:
                pre, field = key.split("/")
                if pre != name:
                    continue
                got = getattr(r.integrals, field.split(".")[1]) if field.startswith("integrals.") else getattr(r, field)
                np.testing.assert_allclose(np.asarray(got), ref[key], rtol=1e-12, atol=1e-14, err_msg=key)


@pytest.mark.parametrize("c", ["dsc", "backstepping", "pid"])
def test_every_controller_tracks_the_paper_example(c):
    """The issue's acceptance: yue2017 with each controller over 20 s tracks without diverging;
    backstepping's RMS z1 within 2x of DSC's or better."""
    r = jaxdsc.rollout(presets.yue2017(controller=c), t_final=20.0, record=("t", "z1", "v", "valid"))
    assert not bool(r.diverged)
    rms = float(np.sqrt(r.integrals.iz1 / 20.0))
    dsc_rms = 0.0078  # DSC's RMS z1 over 20 s (this test with c = "dsc" pins it)
    assert rms < 2 * dsc_rms, rms
    if c == "dsc":
        assert abs(rms - dsc_rms) < 1e-4
    assert float(np.abs(r.z1[-500:]).max()) < 0.05


@pytest.mark.slow  # 45 s; backstepping at n = 3 and 4 is also checked through alpha-dot below
def test_third_order_backstepping_tracks():
    r = jaxdsc.rollout(presets.third_order(controller="backstepping", t_final=5.0), record=("z1",))
    d = jaxdsc.rollout(presets.third_order(t_final=5.0), record=("z1",))
    assert not bool(r.diverged)
    assert float(r.integrals.iz1) < 4 * float(d.integrals.iz1)  # RMS z1 within 2x of DSC's


def _known_state(n: int, q: int, key: int = 0) -> backstepping._Known:
    k = jax.random.split(jax.random.PRNGKey(key), 6)
    f = jnp.float64
    cs = backstepping.BacksteppingState(
        x_hat=0.3 * jax.random.normal(k[0], (n,), f),
        theta=0.2 * jax.random.normal(k[1], (n, q), f),
        beta=jnp.asarray(0.05, f), eps=jnp.asarray(0.02, f),
        omega=0.01 * jnp.abs(jax.random.normal(k[2], (n - 1,), f)),
        c_hat=jnp.asarray(2.0, f))
    return backstepping._Known(cs=cs, y=jnp.asarray(0.17, f), t=jnp.asarray(1.3, f))


@pytest.mark.parametrize("n", [2, 3, pytest.param(4, marks=pytest.mark.slow)])
def test_backstepping_alpha_dot_equals_central_differences_along_the_known_field(n):
    """α̇_i by (nested) jvp equals a central difference of α_i along the controller's vector field,
    X(t ± h) = X ± h F(X), in float64; for n >= 3 the α_i differentiated contain α̇_{i-1} (AD of AD)."""
    with jax.enable_x64(True):
        sc = scenario.as_float(presets.third_order(controller="backstepping"))
        g = sc.gains.replace(lam=jnp.full(n, 5.0), tau=jnp.full(n - 1, 0.05), gamma=jnp.ones(n),
                             sigma_theta=jnp.full(n, 0.1), sigma_omega=jnp.full(n - 1, 0.1),
                             P=0.2 * jnp.eye(n), K=jnp.arange(1.0, n + 1) * 10)
        g = scenario.as_float(g)
        ref = sc.reference
        X = _known_state(n, sc.rules.n_rules)

        def alphas(X_):
            return jnp.stack(backstepping._virtual(g, sc.rules, ref, n - 1, X_))

        F = backstepping._field(g, sc.rules, ref, list(alphas(X)), X)
        _, adot = jax.jvp(alphas, (X,), (F,))
        h = 1e-6
        shift = lambda s: jax.tree.map(lambda x, dx: x + s * h * dx, X, F)  # noqa: E731
        fd = (alphas(shift(1.0)) - alphas(shift(-1.0))) / (2 * h)
        np.testing.assert_allclose(np.asarray(adot), np.asarray(fd), rtol=1e-6, atol=1e-8)
        # the loop's controller output uses exactly these derivatives
        v, aux = backstepping.control(g, sc.rules, ref, X.cs, X.y, X.t)
        np.testing.assert_allclose(np.asarray(aux.alpha_dot), np.asarray(adot), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(aux.alpha), np.asarray(alphas(X)), rtol=1e-12)


def test_backstepping_alpha_dot_is_the_time_derivative_when_the_observer_is_exact():
    """Along a closed-loop trajectory α_i(t) moves with the *true* ẏ; the controller uses ẏ ≈ x̂̇_1.
    So d/dt α_1 (central difference of the recorded α_1) = α̇_1 + ∂α_1/∂y (ẏ - x̂̇_1): checked in
    float64 on the yue2017 run, with ∂α_1/∂y by jax.grad and ẏ from the recorded x."""
    with jax.enable_x64(True):
        dt = 1e-4
        sc = presets.yue2017(controller="backstepping", dt=dt, t_final=0.2, record_dt=dt)
        sc = scenario.as_float(sc)
        prep, st = sim.prepare(sc)
        step = jax.jit(lambda s: sim.step(prep, s))
        states = [st]
        for _ in range(1200):
            states.append(step(states[-1]))
        k = 1000  # t = 0.1 s, well after the start
        t = lambda j: jnp.asarray(j * dt)  # noqa: E731

        def alpha1(s, j):
            return backstepping.control(sc.gains, sc.rules, sc.reference, s.dyn.ctrl, s.dyn.x[0], t(j))[1].alpha[0]

        fd = (alpha1(states[k + 1], k + 1) - alpha1(states[k - 1], k - 1)) / (2 * dt)
        s = states[k]
        _, aux = backstepping.control(sc.gains, sc.rules, sc.reference, s.dyn.ctrl, s.dyn.x[0], t(k))
        X = backstepping._Known(cs=s.dyn.ctrl, y=s.dyn.x[0], t=t(k))
        d_dy = jax.grad(lambda y: backstepping._virtual(sc.gains, sc.rules, sc.reference, 1, X._replace(y=y))[0])(X.y)
        y_dot = (states[k + 1].dyn.x[0] - states[k - 1].dyn.x[0]) / (2 * dt)
        xh1_dot = backstepping._field(sc.gains, sc.rules, sc.reference, [aux.alpha[0]], X).y
        expected = aux.alpha_dot[0] + d_dy * (y_dot - xh1_dot)
        assert abs(float(fd - expected)) <= 2e-3 * max(1.0, abs(float(fd))), (float(fd), float(expected))


def test_pid_anti_windup_bounds_the_integrator():
    """Constant error e, saturated command: with back-calculation q settles at the analytic fixed point
    k_i e = k_aw (v - v_u) (bounded); without it (k_aw -> 0) q grows as k_i e t."""
    g = presets.pid_gains(kp=2.0, ki=5.0, kd=0.0 + 1e-9, tf=0.01, kaw=4.0, v_max=1.0)
    e = jnp.asarray(1.0)  # y - y_r, held
    cs = pid.PIDState(q=jnp.asarray(0.0), w=e)  # D = 0

    def run(gg, T=20.0, h=1e-3):
        def body(c, _):
            v, aux = pid.control(gg, c, e, jnp.asarray(0.0))
            d = pid.derivatives(gg, aux, v)
            return pid.PIDState(q=c.q + h * d.q, w=c.w + h * d.w), c.q

        return jax.lax.scan(body, cs, None, length=int(T / h))[1]

    q = np.asarray(run(g))
    # fixed point: v = -v_max, v_u = -(kp e + q) = -v_max - ki e / kaw  =>  q = v_max + ki e / kaw - kp e
    q_star = 1.0 + 5.0 / 4.0 - 2.0
    assert abs(q[-1] - q_star) < 1e-3 and np.abs(q).max() <= q_star + 1e-6
    q_free = np.asarray(run(g.replace(kaw=jnp.asarray(1e-9))))
    assert q_free[-1] > 0.9 * 5.0 * 20.0  # ≈ k_i e T = 100


def test_pid_in_the_loop_records_and_limits():
    r = jaxdsc.rollout(presets.yue2017(controller="pid", t_final=2.0), record=sim.ALL_RECORD_FIELDS)
    assert r.x_hat is None and r.c_hat is None and r.alpha is None  # a PID has no observer or ĉ
    assert r.pid_integral.shape == r.t.shape
    assert float(r.integrals.max_v) <= 25.0 + 1e-5  # the actuator limit v_max
    m = jaxdsc.metrics.summary(r)
    assert m["c_hat_min"] is None and m["rms_z1"] < 0.01


# the protocol's batch paths are one code for every controller: the default suite checks them on PID (and
# DSC in tests/test_sim.py); DSC and backstepping (~50 s of compilation) run with -m slow
@pytest.mark.parametrize("c", [pytest.param("dsc", marks=pytest.mark.slow), pytest.param("backstepping", marks=pytest.mark.slow),
                               "pid"])
def test_vmap_equals_loop_and_batch_last(c):
    sc = presets.yue2017(controller=c, t_final=0.2, dt=5e-4)
    scs = [sc.replace(x0=jnp.asarray([0.01 * i, 0.0])) for i in range(3)]
    batch = scenario.as_float(jaxdsc.stack(scs))
    rec = ("y", "v")
    loop = [jaxdsc.rollout(s, record=rec) for s in scs]
    vm = jax.jit(jax.vmap(lambda s: sim.simulate(s, rec)))(batch)
    bl = jaxdsc.rollout_batch(batch, record=rec)
    for i, r in enumerate(loop):
        for res in (vm, bl):
            np.testing.assert_allclose(np.asarray(res.y[i]), np.asarray(r.y), rtol=2e-5, atol=1e-6)
            np.testing.assert_allclose(np.asarray(res.v[i]), np.asarray(r.v), rtol=2e-4, atol=1e-4)


BACKSTEPPING_NAMES = ("lam", "gamma", "sigma_eps", "K")


def _cost_of_unconstrained(c, names, adjoint):
    """(f(u) = the tracking cost of controller ``c`` over 0.1 s at dt = 1 ms, u0): float64 inside
    ``jax.enable_x64``."""
    sc = presets.yue2017(controller=c, t_final=0.1, dt=1e-3)
    if c == "backstepping":  # the paper's λ = 300 exactly differentiated is too stiff for dt = 1 ms
        sc = sc.replace(gains=sc.gains.replace(lam=jnp.asarray([20.0, 20.0])))
    sc = scenario.as_float(sc)
    space = tune.GainSpace(names=names)
    space.check(scenario.stack([sc]))
    w = scenario.as_float(tune.CostWeights())

    def f(u):
        return tune.tracking_cost(sc, space.to_gains(u, sc.gains), w, adjoint)[0]

    return f, space.to_unconstrained(sc.gains)


def test_backstepping_directional_derivative_matches_central_differences_float64():
    """Forward mode through backstepping (whose α̇ is itself a derivative by AD) along one random
    direction of all its gains at once vs a central difference, float64, 0.1 s.  The cheap check of
    the default suite (one jvp compile instead of a tape gradient's ~80 s).  It does not cover the
    tape's custom VJP through backstepping, nor each gain on its own: the per-gain reverse-mode check
    below does, with -m slow."""
    with jax.enable_x64(True):
        f, u0 = _cost_of_unconstrained("backstepping", BACKSTEPPING_NAMES, jaxdsc.Direct())
        keys = jax.random.split(jax.random.PRNGKey(0), len(u0))
        d = {k: jax.random.normal(key, jnp.shape(v), jnp.float64) for key, (k, v) in zip(keys, sorted(u0.items()), strict=True)}
        _, dj = jax.jit(lambda u, d: jax.jvp(f, (u,), (d,)))(u0, d)
        fj = jax.jit(f)
        eps = 1e-6
        fd = (fj({k: u0[k] + eps * d[k] for k in u0}) - fj({k: u0[k] - eps * d[k] for k in u0})) / (2 * eps)
        assert abs(float(fd)) > 1e-3  # the direction moves the cost: the comparison is not 0 == 0
        assert abs(float(dj) - float(fd)) <= 1e-4 * max(1.0, abs(float(fd))), (float(dj), float(fd))


@pytest.mark.parametrize("c,names", [pytest.param("backstepping", BACKSTEPPING_NAMES, marks=pytest.mark.slow),
                                     ("pid", ("kp", "ki", "kd", "tf", "kaw"))])
def test_grad_matches_central_differences_float64(c, names):
    """Reverse mode (the tape) through each controller vs central differences, float64, 0.1 s."""
    with jax.enable_x64(True):
        f, u0 = _cost_of_unconstrained(c, names, jaxdsc.Tape())
        g = jax.jit(jax.grad(f))(u0)
        fj = jax.jit(f)
        eps = 1e-6
        for name in names:
            for idx in np.ndindex(np.shape(u0[name])):
                e = jnp.zeros_like(u0[name]).at[idx].set(eps)
                fd = (fj({**u0, name: u0[name] + e}) - fj({**u0, name: u0[name] - e})) / (2 * eps)
                got = np.asarray(g[name])[idx]
                assert abs(got - float(fd)) <= 1e-4 * max(1.0, abs(float(fd))), (name, idx, got, float(fd))


def test_validation_names_the_field():
    sc = presets.yue2017(controller="pid")
    with pytest.raises(ValueError, match="gains.kp must be > 0"):
        jaxdsc.rollout(sc.replace(gains=sc.gains.replace(kp=jnp.asarray(-1.0))), t_final=0.1)
    with pytest.raises(ValueError, match="needs gains of type jaxdsc.Gains"):
        jaxdsc.rollout(presets.yue2017().replace(gains=sc.gains), t_final=0.1)
    with pytest.raises(ValueError, match="PIDGains"):
        jaxdsc.rollout(sc.replace(gains=presets.paper_gains()), t_final=0.1)
    with pytest.raises(ValueError, match="unknown controller"):
        presets.yue2017(controller="lqr")
    with pytest.raises(ValueError, match="has no tunable"):
        tune.GainSpace(names=("lam",)).check(scenario.stack([sc]))
    with pytest.raises(ValueError, match="has no tunable"):
        tune.GainSpace(names=("tau",)).check(scenario.stack([presets.yue2017(controller="backstepping")]))
    assert tune.default_names("pid") == ("kp", "ki", "kd", "tf", "kaw")
    assert "tau" not in tune.default_names("backstepping") and "rules" in tune.default_names("backstepping")
