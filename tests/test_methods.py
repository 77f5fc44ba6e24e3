"""The tuning methods behind one entry point, tune.optimize(..., method=...) (issue #13): Adam,
L-BFGS, CMA-ES and the (1+1)-ES on a tiny problem; the wall-clock budget with compilation
excluded; resume == uninterrupted for every method (through the pickled payload, as the CLI does)."""

from __future__ import annotations

import math
import pickle

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdsc
from jaxdsc import montecarlo, scenario, tune

SPACE = tune.GainSpace(names=("lam", "tau", "rules"))


def _problem():
    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=0.1, dt=1e-3, record_dt=0.01))
    train = montecarlo.sample(sc, montecarlo.default_uncertainty(), jnp.arange(2), 0)
    # the peak term off: the cost is then O(1) and smooth enough for a short run to improve it
    return sc, train, scenario.as_float(tune.CostWeights(peak=0.0))


METHODS = {
    "adam": lambda: tune.make_method("adam", lr=0.05, iters=6),
    "lbfgs": lambda: tune.make_method("lbfgs", objective="mean", linesearch_steps=4, adjoint=jaxdsc.Forward()),
    "cmaes": lambda: tune.make_method("cmaes", sigma0=0.3, popsize=4, seed=3),
    "random": lambda: tune.make_method("random", scale=0.3, seed=3),
}
# L-BFGS in forward mode on two gains, the cheapest gradient program to compile (still ~70 s with
# its line search, so in the slow set; Adam's resume == uninterrupted through the CLI is
# tests/test_tuning_cli.py's)
SPACES = {"lbfgs": tune.GainSpace(names=("lam", "tau"))}


SLOW = pytest.mark.slow  # gradient methods compile a reverse-mode step (and L-BFGS a line search): minutes


@pytest.mark.parametrize("name", [pytest.param("adam", marks=SLOW), pytest.param("lbfgs", marks=SLOW), "cmaes", "random"])
def test_method_improves_and_resume_equals_uninterrupted(name):
    sc, train, w = _problem()
    space = SPACES.get(name, SPACE)
    m = METHODS[name]()
    full = tune.optimize(space, train, w, 6, state=tune.init(space, sc, m), patience=100, method=m)
    costs = [r["cost"] for r in full.history]
    assert len(costs) == 6 and all(np.isfinite(costs))
    assert full.best_cost < costs[0]  # something better than the start was found
    assert full.best_cost == min(costs) and full.history[-1]["best_cost"] == full.best_cost
    assert full.compile_s > 0 and full.wall_s > 0
    sims = [r["sims"] for r in full.history]
    assert sims == sorted(sims) and full.sims == sims[-1] >= 6 * 2
    # the best design reproduces its cost
    assert float(tune.batch_cost(space)(full.best_u, space.explicit(train), w)[0]) == pytest.approx(full.best_cost,
                                                                                                   rel=1e-5)
    # interrupted after 3 iterations, saved, restored in a "new process" (pickle), continued
    half = tune.optimize(space, train, w, 3, state=tune.init(space, sc, m), patience=100, method=m)
    blob = pickle.dumps(tune.state_to_payload(half, m))
    m2 = METHODS[name]()
    resumed = tune.optimize(space, train, w, 6, state=tune.state_from_payload(pickle.loads(blob), m2),
                            patience=100, method=m2)
    assert [r["cost"] for r in resumed.history] == costs
    for k in full.best_u:
        np.testing.assert_array_equal(np.asarray(resumed.best_u[k]), np.asarray(full.best_u[k]))
    assert resumed.sims == full.sims


def test_budget_stops_and_excludes_compilation():
    sc, train, w = _problem()
    m = tune.make_method("random", seed=0)
    st = tune.optimize(SPACE, train, w, 1000, state=tune.init(SPACE, sc, m), method=m, budget_s=1e-9)
    assert st.it == 1  # the budget is checked before each iteration
    st2 = tune.optimize(SPACE, train, w, 10**6, state=st, method=m, budget_s=st.wall_s + 0.5, patience=10**6)
    assert st2.it > 1 and 0.5 <= st2.wall_s - st.wall_s < 0.5 + 5 * max(r["wall_s"] for r in st2.history[:2])
    with pytest.raises(ValueError, match="unknown method"):
        tune.make_method("newton")


def test_population_cost_equals_batch_cost_per_candidate():
    sc, train, w = _problem()
    train = SPACE.explicit(train)
    u0 = tune.start_point(SPACE, sc)
    cands = [jax.tree.map(lambda v, s=s: v + s, u0) for s in (0.0, 0.2, -0.3)]
    U = jax.tree.map(lambda *v: jnp.stack(v), *cands)
    jp, aux = tune.population_cost(SPACE)(U, train, w)
    assert aux["cost"].shape == (3, 2)
    for i, u in enumerate(cands):
        assert float(jp[i]) == pytest.approx(float(tune.batch_cost(SPACE)(u, train, w)[0]), rel=1e-5)
    # split over threads by candidate (2 + 1, padded to 2 + 2): the same numbers, bit for bit
    for workers in (1, 2, 5):
        jt, auxt = tune.evaluate_population(SPACE, U, train, w, workers)
        np.testing.assert_array_equal(np.asarray(jt), np.asarray(jp))
        for k in aux:
            np.testing.assert_array_equal(np.asarray(auxt[k]), np.asarray(aux[k]), err_msg=k)


@SLOW
def test_unit_objective_averages_unit_directions():
    sc, train, w = _problem()
    u0 = tune.start_point(SPACE, sc)
    _, g, _ = tune.batch_value_and_grad(SPACE, objective="unit")(u0, SPACE.explicit(train), w)
    _, gm, _ = tune.batch_value_and_grad(SPACE)(u0, SPACE.explicit(train), w)
    norm = float(optax_norm(g))
    assert 0 < norm <= 1.0 + 1e-6
    # the same direction as the mean gradient's when the samples agree closely (positive projection)
    assert sum(float(jnp.vdot(g[k], gm[k])) for k in g) > 0


def optax_norm(tree):
    return jnp.sqrt(sum(jnp.sum(x * x) for x in jax.tree.leaves(tree)))


def test_gradient_workers_give_the_same_iterates():
    """A Gradient iteration's per-sample gradients computed in parts from two threads (3 plants: 2 + 1,
    the last part padded) give the iterates of one part, bit for bit (forward mode on one gain: a
    cheap compile); a bad ``workers`` is refused."""
    sc, _, w = _problem()
    train = montecarlo.sample(sc, montecarlo.default_uncertainty(), jnp.arange(3), 0)
    space = tune.GainSpace(names=("lam",))
    runs = {}
    for workers in (1, 2):
        m = tune.Gradient(opt=tune.make_optimizer(lr=0.05, iters=3), adjoint=jaxdsc.Forward(), workers=workers)
        runs[workers] = tune.optimize(space, train, w, 3, m, tune.init(space, sc, m), patience=10)
    for key in ("cost", "grad_norm", "rms_z1"):
        assert [r[key] for r in runs[1].history] == [r[key] for r in runs[2].history], key
    np.testing.assert_array_equal(np.asarray(runs[1].u["lam"]), np.asarray(runs[2].u["lam"]))
    assert len(runs[1].history) == 3
    m = tune.Gradient(workers=0)
    with pytest.raises(ValueError, match="workers"):
        tune.optimize(space, train, w, 1, m, tune.init(space, sc, m))


def _counting_step(delta):
    """A test double for a step that overshoots: an optax transformation whose n-th update (n = 1, 2, …
    since its state was made) is n × ``delta``, so every iterate is known, including after a fresh state."""
    import optax

    def update(g, n, p=None):
        return jax.tree.map(lambda x: jnp.full_like(x, delta) * (n + 1).astype(x.dtype), g), n + 1

    return optax.GradientTransformation(lambda p: jnp.zeros((), jnp.int32), update)


def test_gradient_reject_goes_back_to_the_best_iterate_and_halves_the_step():
    """Gradient(reject=F): an iterate whose cost exceeds F × the best so far is rejected; the next
    iterate is the best one again with a fresh optimiser state, and later steps are halved (a
    counting-step optimiser, so every iterate is known); resume == uninterrupted across a rejection
    (forward mode on one gain)."""
    sc, train, w = _problem()
    space = tune.GainSpace(names=("lam",))
    u0 = tune.start_point(space, sc)
    cost = tune.batch_cost(space)
    j0 = float(cost(u0, space.explicit(train), w)[0])
    # the direction in which a step of 2 raises the cost: the first step is then rejected (F = 1)
    delta = max((2.0, -2.0), key=lambda d: float(cost({"lam": u0["lam"] + d}, space.explicit(train), w)[0]))
    assert float(cost({"lam": u0["lam"] + delta}, space.explicit(train), w)[0]) > j0

    def method():
        return tune.Gradient(opt=_counting_step(delta), adjoint=jaxdsc.Forward(), reject=1.0)

    m = method()
    full = tune.optimize(space, train, w, 4, m, tune.init(space, sc, m), patience=100)
    h = full.history
    assert [r["rejected"] for r in h[:3]] == [0.0, 1.0, 0.0]
    assert [r["step_scale"] for r in h[:3]] == [1.0, 0.5, 0.5]
    assert h[0]["cost"] == pytest.approx(j0, rel=1e-6) and h[2]["cost"] == h[0]["cost"]  # back at the start
    assert "grad_norm" in h[0] and "grad_norm" in h[2]
    half_step = float(cost({"lam": u0["lam"] + 0.5 * delta}, space.explicit(train), w)[0])
    assert h[3]["cost"] == pytest.approx(half_step, rel=1e-5)  # then half of a fresh state's first step
    assert full.best_cost == min(r["cost"] for r in h)
    # interrupted after the rejection, saved, restored in a "new process" (pickle), continued
    half = tune.optimize(space, train, w, 2, m, tune.init(space, sc, m), patience=100)
    m2 = method()
    resumed = tune.optimize(space, train, w, 4, m2,
                            tune.state_from_payload(pickle.loads(pickle.dumps(tune.state_to_payload(half, m))), m2),
                            patience=100)
    assert [r["cost"] for r in resumed.history] == [r["cost"] for r in h]
    # with a surrogate (a truncated window) the exact cost is judged first: a rejected iterate costs one
    # forward pass of the batch and no gradient
    m = tune.Gradient(opt=_counting_step(delta), adjoint=jaxdsc.Forward(), reject=1.0, horizon=0.05)
    hs = tune.optimize(space, train, w, 3, m, tune.init(space, sc, m), patience=100).history
    assert [r["cost"] for r in hs] == pytest.approx([r["cost"] for r in h[:3]], rel=1e-6)
    assert "grad_norm" not in hs[1] and "grad_norm" in hs[2]
    # 2 plants: the rejected iterate 2 simulations, the next 2 + 2 × 0.5 (the window is half the horizon)
    assert [hs[1]["sims"] - hs[0]["sims"], hs[2]["sims"] - hs[1]["sims"]] == [2, 3]
    with pytest.raises(ValueError, match="reject"):
        tune.Gradient(reject=0.5)


@pytest.mark.parametrize(("bad", "reject"), [(np.nan, None), (1e30, 10.0)])
def test_a_failed_surrogate_gradient_falls_back_to_the_exact_one(monkeypatch, bad, reject):
    """Gradient with a smoothed surrogate: where the surrogate's gradient is not finite for a loop the
    exact model ran, or so large that the batch gradient's float32 norm overflows (a test double sets
    the first loop's to NaN or 1e30), the iteration takes the exact gradient, so the iterates are the
    exact method's (with or without the excursion safeguard); the row says so, and a surrogate that
    does not fail keeps its own gradient.  One worker, so that the first loop is the only one broken."""
    sc, train, w = _problem()
    space = tune.GainSpace(names=("lam", "gamma"))
    orig = tune.per_sample_gradients

    def broken(space, adjoint, u, batch, w):
        j, aux, g = orig(space, adjoint, u, batch, w)
        if batch.config.smooth_chat > 0:
            g = jax.tree.map(lambda x: x.at[0].set(bad), g)
        return j, aux, g

    def run(method):
        return tune.optimize(space, train, w, 4, method, tune.init(space, sc, method), patience=100).history

    smooth = tune.make_method("adam", lr=0.3, iters=6, smooth_chat=0.05, workers=1, reject=reject)
    exact = tune.make_method("adam", lr=0.3, iters=6, workers=1, reject=reject)
    fine = run(smooth)
    assert [r["exact_fallback"] for r in fine] == [0.0] * 4
    tune._gradient_programs.cache_clear()
    monkeypatch.setattr(tune, "per_sample_gradients", broken)
    try:
        h = run(smooth)
    finally:
        monkeypatch.undo()
        tune._gradient_programs.cache_clear()
    ref = run(exact)
    assert [r["exact_fallback"] for r in h] == [1.0] * 4
    assert [r["cost"] for r in h] == pytest.approx([r["cost"] for r in ref], rel=1e-6)
    assert [r["cost"] for r in fine[1:]] != pytest.approx([r["cost"] for r in ref[1:]], rel=1e-6)
    assert h[1]["sims"] - h[0]["sims"] == 3 * train.x0.shape[0]  # exact cost, surrogate and exact gradients


def _switch_parts():
    """CMA-ES and forward-mode Adam on one gain, the two halves of the Switch tests."""
    return tune.CMAES(sigma0=0.5, popsize=4, seed=1), tune.make_method("adam", lr=0.3, iters=6, adjoint=jaxdsc.Forward())


def test_switch_runs_the_first_method_then_the_second_from_its_best():
    """tune.Switch(first, then, after): ``after`` iterations of CMA-ES, then Adam from the best
    design CMA-ES evaluated, each phase the same iterates as the method run alone; resume ==
    uninterrupted in either phase (forward mode on one gain)."""
    sc, train, w = _problem()
    space = tune.GainSpace(names=("lam",))
    parts = _switch_parts

    def method():
        return tune.Switch(*parts(), after=3)

    m = method()
    assert m.name == "cmaes+adam"
    h = tune.optimize(space, train, w, 6, m, tune.init(space, sc, m), patience=100).history
    assert [r["phase"] for r in h] == [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]
    first, then = parts()
    alone = tune.optimize(space, train, w, 3, first, tune.init(space, sc, first), patience=100)
    assert [r["cost"] for r in h[:3]] == [r["cost"] for r in alone.history]
    assert h[3]["cost"] == pytest.approx(alone.best_cost, rel=1e-6)  # Adam's first step evaluates CMA-ES's best
    st = tune.init(space, sc, then)
    st = st._replace(u=alone.best_u, opt_state=then.init(alone.best_u))
    rest = tune.optimize(space, train, w, 3, then, st, patience=100).history
    assert [r["cost"] for r in h[3:]] == pytest.approx([r["cost"] for r in rest], rel=1e-6)
    assert all("grad_norm" in r for r in h[3:]) and "sigma" in h[1]
    for stop in (2, 4):  # saved in either phase, restored in a "new process" (pickle), continued
        half = tune.optimize(space, train, w, stop, m, tune.init(space, sc, m), patience=100)
        m2 = method()
        blob = pickle.dumps(tune.state_to_payload(half, m))
        resumed = tune.optimize(space, train, w, 6, m2, tune.state_from_payload(pickle.loads(blob), m2), patience=100)
        assert [r["cost"] for r in resumed.history] == [r["cost"] for r in h]
    with pytest.raises(ValueError, match="after"):
        tune.Switch(after=0)


def test_switch_below_waits_for_the_first_method_to_reach_a_cost():
    """Switch(below=C, latest=L): the switch comes at the first iteration k >= after whose best
    first-phase cost is <= C, or at L; C above every cost is the fixed switch, iterate for iterate;
    without ``latest`` a C never reached keeps the first method to the end; resume while waiting
    == uninterrupted."""
    sc, train, w = _problem()
    space = tune.GainSpace(names=("lam",))
    first = _switch_parts()[0]
    alone = tune.optimize(space, train, w, 8, first, tune.init(space, sc, first), patience=100).history
    best = np.minimum.accumulate([r["cost"] for r in alone])  # best after k + 1 iterations
    assert best[1] > best[-1]  # CMA-ES improves after its second iteration, so the rule waits below
    c = float(best[-1])
    k = int(np.argmax(best <= c)) + 1  # iterations done when the best first reaches c

    def run(iters, **kw):
        m = tune.Switch(*_switch_parts(), after=2, **kw)
        return m, tune.optimize(space, train, w, iters, m, tune.init(space, sc, m), patience=100)

    _, h = run(k + 2, below=c)
    assert [r["phase"] for r in h.history] == [0.0] * k + [1.0, 1.0]
    assert [r["cost"] for r in h.history[:k]] == [r["cost"] for r in alone[:k]]
    assert h.history[k]["cost"] == pytest.approx(c, rel=1e-6)  # Adam starts from CMA-ES's best
    _, forced = run(5, below=c / 100, latest=3)
    assert [r["phase"] for r in forced.history] == [0.0, 0.0, 0.0, 1.0, 1.0]
    _, never = run(5, below=c / 100)
    assert [r["phase"] for r in never.history] == [0.0] * 5
    _, fixed = run(5)
    _, loose = run(5, below=1e30)
    assert [r["cost"] for r in loose.history] == [r["cost"] for r in fixed.history]
    m = tune.Switch(*_switch_parts(), after=2, below=c)
    half = tune.optimize(space, train, w, k - 1, m, tune.init(space, sc, m), patience=100)  # past after, waiting
    m2 = tune.Switch(*_switch_parts(), after=2, below=c)
    resumed = tune.optimize(space, train, w, k + 2, m2, tune.state_from_payload(tune.state_to_payload(half, m), m2),
                            patience=100)
    assert [r["cost"] for r in resumed.history] == [r["cost"] for r in h.history]
    # the best cost so far is part of the saved state: C reached at iteration j, then two costlier iterations;
    # with after = j + 2, resumed at j, the switch still comes at j + 2
    costs = [r["cost"] for r in alone]
    j = next(j for j in range(1, 6) if min(costs[j:j + 2]) > best[j - 1])
    m = tune.Switch(*_switch_parts(), after=j + 2, below=float(best[j - 1]))
    half = tune.optimize(space, train, w, j, m, tune.init(space, sc, m), patience=100)
    resumed = tune.optimize(space, train, w, j + 3, m, tune.state_from_payload(tune.state_to_payload(half, m), m),
                            patience=100)
    assert [r["phase"] for r in resumed.history] == [0.0] * (j + 2) + [1.0]
    for bad in (0.0, -1.0, math.inf, math.nan, True, "1"):
        with pytest.raises(ValueError, match="below"):
            tune.Switch(below=bad)
    for bad in (1, True, 2.0):
        with pytest.raises(ValueError, match="latest"):
            tune.Switch(after=2, below=1.0, latest=bad)
    with pytest.raises(ValueError, match="latest .* needs below"):
        tune.Switch(after=2, latest=3)
    sw = tune.make_method("cmaes+adam", seed=1, after=2, below=0.5, latest=4)
    assert (sw.after, sw.below, sw.latest) == (2, 0.5, 4)


def test_switch_first_batch_explores_on_the_first_loops_and_keeps_the_best_on_the_whole_batch():
    """Switch(first_batch=n): the first phase is the first method alone on the batch's first n
    loops (a sample's first n plants are the n-plant sample of the same seed); at the switch the
    best starts over, so the result is the best design on the whole batch, with its cost there;
    resume before the switch == uninterrupted."""
    sc, train, w = _problem()
    # the second plant starts farther from the reference, so the batch costs more than its first plant alone and
    # the first phase's best (on that plant) would stay the best without the restart (asserted below)
    train = train.replace(x0=train.x0.at[1].add(0.02))
    space = tune.GainSpace(names=("lam",))
    parts = _switch_parts

    def method():
        return tune.Switch(*parts(), after=3, first_batch=1)

    m = method()
    h = tune.optimize(space, train, w, 5, m, tune.init(space, sc, m), patience=100)
    one = jax.tree.map(lambda x: x[:1], train)
    head = montecarlo.sample(sc, montecarlo.default_uncertainty(), jnp.arange(1), 0)  # a sample's first plants
    for a, b in zip(jax.tree.leaves(head), jax.tree.leaves(train), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[:1])
    first = parts()[0]
    alone = tune.optimize(space, one, w, 3, first, tune.init(space, sc, first), patience=100)
    assert [r["cost"] for r in h.history[:3]] == [r["cost"] for r in alone.history]
    # the first phase's best, on one plant, is below every cost on the whole batch: without the restart it would stay
    assert alone.best_cost < min(r["cost"] for r in h.history[3:])
    assert [r["best_cost"] for r in h.history[3:]] == [h.history[3]["cost"], min(r["cost"] for r in h.history[3:])]
    assert h.best_cost == min(r["cost"] for r in h.history[3:])
    whole = float(tune.batch_cost(space)(h.best_u, space.explicit(train), w)[0])
    assert whole == pytest.approx(h.best_cost, rel=1e-6)
    half = tune.optimize(space, train, w, 2, m, tune.init(space, sc, m), patience=100)  # saved before the switch
    m2 = method()
    resumed = tune.optimize(space, train, w, 5, m2, tune.state_from_payload(tune.state_to_payload(half, m), m2),
                            patience=100)
    assert [r["best_cost"] for r in resumed.history] == [r["best_cost"] for r in h.history]
    for bad in (0, True, 1.0):
        with pytest.raises(ValueError, match="first_batch"):
            tune.Switch(first_batch=bad)
    with pytest.raises(ValueError, match="first_batch must be <= the training batch's 2 loops"):
        tune.optimize(space, train, w, 1, tune.Switch(*parts(), after=3, first_batch=3), patience=100)
