"""Monte Carlo runner (jaxdsc.montecarlo) and the tuning/monte_carlo.py command.

Short horizons (0.2 s at dt = 1 ms) and n <= 20; the run() calls below share one compiled
program with the CLI test (same config, record fields and chunk), so the file compiles the
closed loop only a few times.
"""

from __future__ import annotations

import importlib.util
import io
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdsc
from jaxdsc import montecarlo as mc
from jaxdsc import stats

ROOT = Path(__file__).resolve().parents[1]
T_FINAL, DT = 0.2, 1e-3
KW = dict(keep_worst=2, keep_random=4, record=("t", "z1", "v"), record_all=("z1",), return_params=True)
UNC = mc.default_uncertainty()


def _cli():
    spec = importlib.util.spec_from_file_location("tuning_monte_carlo", ROOT / "tuning" / "monte_carlo.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def sc():
    return jaxdsc.presets.yue2017(dt=DT, t_final=T_FINAL)


@pytest.fixture(scope="module")
def shard_proc():
    """The sharding check runs in a subprocess (XLA_FLAGS must be set before jax is imported);
    it is started early, by the first fixture most tests use, so that its two compilations
    overlap the ones of this process, and collected by test_sharded_equals_unsharded."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    p = subprocess.Popen([sys.executable, "-c", SHARD_SCRIPT], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    yield p
    if p.poll() is None:  # not collected (test deselected or failed early)
        p.kill()
        p.communicate()


@pytest.fixture(scope="module")
def base(sc, shard_proc):
    return mc.run(sc, None, UNC, n=12, chunk=8, seed=3, workers=2, **KW)  # both chunks at once, from two threads


def _assert_same_study(a: mc.Study, b: mc.Study) -> None:
    for lab in a.labels:
        for k in mc.METRICS:
            np.testing.assert_array_equal(a.metrics[lab][k], b.metrics[lab][k], err_msg=k)
        np.testing.assert_array_equal(a.records[lab]["z1"], b.records[lab]["z1"])
        for (s1, i1, r1), (s2, i2, r2) in zip(a.kept[lab]["worst"], b.kept[lab]["worst"], strict=True):
            assert (s1, i1) == (s2, i2)
            np.testing.assert_array_equal(r1["z1"], r2["z1"])
    for p in a.params:
        np.testing.assert_array_equal(a.params[p], b.params[p])
    assert a.summary == b.summary


# ----------------------------------------------------------------------------------------------
# determinism, chunking, compilation
# ----------------------------------------------------------------------------------------------


def test_same_seed_identical_and_no_recompilation(sc, base):
    size = mc.run_chunk._cache_size()
    again = mc.run(sc, None, UNC, n=12, chunk=8, seed=3, workers=1, **KW)  # one chunk after the other
    _assert_same_study(base, again)
    # 3 chunks, the last padded: still the one compiled program, and the first 12 samples agree
    longer = mc.run(sc, None, UNC, n=20, chunk=8, seed=3, **KW)
    assert mc.run_chunk._cache_size() == size
    for k in mc.METRICS:
        np.testing.assert_array_equal(longer.metrics["scenario"][k][:12], base.metrics["scenario"][k])
    other = mc.run(sc, None, UNC, n=12, chunk=8, seed=4, **KW)
    assert not np.array_equal(other.metrics["scenario"]["rms_z1"], base.metrics["scenario"]["rms_z1"])
    assert mc.run_chunk._cache_size() == size
    s = base.summary["scenario"]
    assert s["n"] == 12 and s["n_diverged"] == 0
    assert base.records["scenario"]["z1"].shape == (12, sc.config.n_records)
    assert base.t.shape == (sc.config.n_records,) and base.t[-1] == pytest.approx(T_FINAL)
    worst = base.kept["scenario"]["worst"]
    late = base.metrics["scenario"]["rms_z1_late"]
    assert [i for _, i, _ in worst] == list(np.argsort(-late)[:2])
    assert [i for i, _ in base.kept["scenario"]["random"]] == sorted(i for i, _ in base.kept["scenario"]["random"])


def test_chunked_equals_unchunked(sc, base):
    one = mc.run(sc, None, UNC, n=12, chunk=16, seed=3, **KW)  # a single (padded) chunk
    for k in ("rms_z1", "rms_z1_late", "max_z1_late", "max_v", "int_v2"):
        np.testing.assert_allclose(one.metrics["scenario"][k], base.metrics["scenario"][k], rtol=1e-5, err_msg=k)
    np.testing.assert_array_equal(one.metrics["scenario"]["diverged"], base.metrics["scenario"]["diverged"])
    for p in base.params:  # the draws do not depend on the chunking at all
        np.testing.assert_array_equal(one.params[p], base.params[p])


def test_resume_from_saved_state_equals_uninterrupted(sc, base):
    saved = {}

    class Stop(Exception):
        pass

    def on_chunk(done, st):
        buf = io.BytesIO()
        np.savez(buf, **st.to_arrays())
        saved["bytes"] = buf.getvalue()
        raise Stop

    with pytest.raises(Stop):
        mc.run(sc, None, UNC, n=12, chunk=8, seed=3, on_chunk=on_chunk, **KW)
    with np.load(io.BytesIO(saved["bytes"])) as z:
        state = {k: z[k] for k in z.files}
    assert int(state["next_chunk"]) == 1
    resumed = mc.run(sc, None, UNC, n=12, chunk=8, seed=3, state=state, **KW)
    _assert_same_study(base, resumed)
    with pytest.raises(ValueError, match="different settings"):
        mc.run(sc, None, UNC, n=12, chunk=8, seed=5, state=state, **KW)


def test_resume_from_a_held_state_and_from_a_file(sc, base, tmp_path):
    """A StudyState handed to on_chunk stays what it was while the study goes on (merge is pure), so
    resuming from it, or from its file (save / load), ends exactly like the uninterrupted study."""
    held = []
    full = mc.run(sc, None, UNC, n=12, chunk=8, seed=3, on_chunk=lambda done, st: held.append(st), **KW)
    _assert_same_study(base, full)
    assert [st.next_chunk for st in held] == [1, 2] and full.state is held[-1]
    first = {k: np.array(v) for k, v in held[0].to_arrays().items()}
    mc.save(held[0], tmp_path / "state.npz")
    again = mc.run(sc, None, UNC, n=12, chunk=8, seed=3, state=held[0], **KW)  # a branch off held[0]
    _assert_same_study(base, again)
    _assert_same_arrays(first, held[0].to_arrays())  # neither run changed it
    _assert_same_study(base, mc.run(sc, None, UNC, n=12, chunk=8, seed=3, state=mc.load(tmp_path / "state.npz"), **KW))
    # save -> load of a finished state: the same arrays, and nothing left to run
    mc.save(full.state, tmp_path / "full.npz")
    loaded = mc.load(tmp_path / "full.npz")
    _assert_same_arrays(full.state.to_arrays(), loaded.to_arrays())
    _assert_same_study(base, mc.run(sc, None, UNC, n=12, chunk=8, seed=3, state=loaded, **KW))


def _assert_same_arrays(a, b):
    assert list(a) == list(b)
    for k in a:
        assert np.asarray(a[k]).dtype == np.asarray(b[k]).dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def _synthetic_outputs(plan, rows, seed=0):
    """Outputs of ``rows`` samples for every design of ``plan`` (random numbers; sample 3 diverged with a NaN)."""
    rng = np.random.default_rng(seed)
    metrics, records = {}, {}
    for lab in plan.labels:
        m = {k: rng.random(rows).astype(np.float32) for k in mc.METRICS}
        m["diverged"] = rng.random(rows) < 0.2
        m["diverged"][3], m["rms_z1_late"][3] = True, np.nan
        metrics[lab] = m
        records[lab] = {"t": np.tile(np.linspace(0, 1, 5, dtype=np.float32), (rows, 1)),
                        "z1": rng.random((rows, 5)).astype(np.float32), "v": rng.random((rows, 5)).astype(np.float32)}
    return mc.Outputs(metrics, records, {p: rng.random((rows, 2)) for p in plan.paths})


def _rows(out, lo, hi):
    """Samples lo .. hi - 1 of ``out`` (a call of fewer chunks)."""
    return jax.tree.map(lambda x: x[lo:hi], out)


def test_merge_in_one_go_equals_chunk_by_chunk():
    """Merging a call of several chunks at once gives the same state and Study as merging them one by
    one or in other groups, and no merge changes a state it was given."""
    plan = mc.StudyPlan(("a", "b"), n=10, seed=0, chunk=4, record=("t", "z1"), record_all=("z1",), keep_worst=3,
                        keep_random=4, return_params=True, paths=("x0", "params.hysteresis.c"), key="k", parts="{}")
    out = _synthetic_outputs(plan, plan.n_chunks * plan.chunk)
    one = mc.merge(mc.init(plan), 0, out, plan)
    states, snaps = [mc.init(plan)], []
    for ci in range(plan.n_chunks):
        states.append(mc.merge(states[-1], ci, _rows(out, ci * 4, (ci + 1) * 4), plan))
        snaps.append({k: np.array(v) for k, v in states[-1].to_arrays().items()})
    grouped = mc.merge(mc.merge(mc.init(plan), 0, _rows(out, 0, 8), plan), 2, _rows(out, 8, 12), plan)
    for other in (states[-1], grouped):
        _assert_same_arrays(one.to_arrays(), other.to_arrays())
        _assert_same_study(mc.to_study(one, plan), mc.to_study(other, plan))
    for st, snap in zip(states[1:], snaps, strict=True):  # every earlier state as it was
        _assert_same_arrays(snap, st.to_arrays())
    assert not one.metrics["a"]["rms_z1"].flags.writeable
    study = mc.to_study(one, plan)
    np.testing.assert_array_equal(study.metrics["b"]["max_v"], out.metrics["b"]["max_v"][:10])
    np.testing.assert_array_equal(study.params["x0"], out.params["x0"][:10])
    assert [i for i, _ in study.kept["a"]["random"]] == list(one.random_ids) and len(one.random_ids) == 4
    score = np.where(out.metrics["a"]["diverged"][:10], np.inf,
                     np.nan_to_num(out.metrics["a"]["rms_z1_late"][:10].astype(np.float64), nan=np.inf))
    assert [i for _, i, _ in study.kept["a"]["worst"]] == list(np.lexsort((np.arange(10), -score))[:3])
    with pytest.raises(ValueError, match="does not follow a state with next_chunk 1"):
        mc.merge(states[1], 2, _rows(out, 8, 12), plan)
    with pytest.raises(ValueError, match="holds 1 of the study's 3 chunk"):
        mc.to_study(states[1], plan)


def _old_flat_checkpoint(path):
    """A checkpoint as jaxdsc wrote it before StudyState (one flat dict of arrays)."""
    np.savez(path, study_key=np.array("0" * 64), study_parts=np.array("{}"), next_chunk=np.array(1, np.int64),
             random_ids=np.arange(2, dtype=np.int64), **{"metrics/paper/rms_z1": np.zeros(4, np.float32)})


def test_old_flat_checkpoint_refused(sc, tmp_path):
    _old_flat_checkpoint(tmp_path / "checkpoint.npz")
    with pytest.raises(ValueError, match=r"checkpoint.npz was written by an older jaxdsc \(flat format\)"):
        mc.load(tmp_path / "checkpoint.npz")
    with np.load(tmp_path / "checkpoint.npz") as z:
        flat = {k: z[k] for k in z.files}
    with pytest.raises(ValueError, match=r"state was written by an older jaxdsc \(flat format\).*afresh"):
        mc.run(sc, None, UNC, n=12, chunk=8, seed=3, state=flat, **KW)
    (tmp_path / "bad.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="cannot read"):
        mc.load(tmp_path / "bad.npz")


def test_sampled_params(sc, base):
    for path, d in UNC.dists:
        lo, hi = d.support()
        nominal = np.asarray(mc._get(sc, path))
        v = base.params[path]
        assert v.shape == (12,) + nominal.shape
        if d.mode == "scale":
            v = v / nominal
        elif d.mode == "offset":
            v = v - nominal
        assert np.all(v >= lo - 1e-6) and np.all(v <= hi + 1e-6), path
    _, vals = mc.sample(sc, UNC, jnp.array([7, 2]), seed=3, return_params=True)
    for p in UNC.paths:
        np.testing.assert_array_equal(np.asarray(vals[p]), base.params[p][[7, 2]])
    # adding an entry leaves the other entries' draws unchanged
    more = mc.Uncertainty.from_dict({**UNC.to_dict(), "history": mc.uniform(-1e-3, 1e-3, "offset")})
    _, vals2 = mc.sample(sc, more, jnp.array([7, 2]), seed=3, return_params=True)
    for p in UNC.paths:
        np.testing.assert_array_equal(np.asarray(vals2[p]), np.asarray(vals[p]))


def test_studies_share_what_the_uncertainty_leaves_alone():
    """The fields a study shares, and a chunk's metrics with them shared equal the unshared chunk's."""
    x0_only = mc.Uncertainty.from_dict({"x0": {"kind": "uniform", "low": -0.01, "high": 0.01, "mode": "offset"}})
    assert mc.unperturbed(x0_only) == ("reference", "params")
    sc = jaxdsc.presets.yue2017(t_final=0.05)
    batch = mc.sample(sc, x0_only, jnp.arange(3), 0)
    plain, _ = mc.run_chunk(batch, sc.gains, ())
    got, _ = mc.run_chunk(batch, sc.gains, (), ("reference", "params"))
    for k in plain:
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(plain[k]), rtol=1e-6, atol=1e-9, err_msg=k)
    assert mc.unperturbed(mc.default_uncertainty()) == ("reference",)
    only_ref = mc.Uncertainty.from_dict({"reference.amplitude": {"kind": "uniform", "low": 0.9, "high": 1.1}})
    assert mc.unperturbed(only_ref) == ("params",)
    both = mc.Uncertainty.from_dict({"reference.offset": {"kind": "normal", "mean": 0.0, "std": 0.1, "mode": "offset"},
                                     "params.hysteresis.c": {"kind": "uniform", "low": 0.9, "high": 1.1}})
    assert mc.unperturbed(both) == ()


def test_literal_preset_diverges_counted_not_crashing():
    lit = jaxdsc.presets.yue2017(literal=True, dt=DT, t_final=0.4)
    st = mc.run(lit, None, UNC, n=8, chunk=8, seed=0)
    m = st.metrics["scenario"]
    assert m["diverged"].all()
    for k in ("rms_z1", "rms_z1_late", "max_z1_late", "max_v", "int_v2", "t_diverged"):
        assert np.all(np.isfinite(m[k])), k
    assert np.all(m["t_diverged"] <= 0.4 + 1e-6)
    s = st.summary["scenario"]
    assert s["n_diverged"] == 8 and s["divergence_rate"] == 1.0
    assert s["rms_z1_late"] is None and s["divergence_rate_ci95"][1] == 1.0
    assert s["t_diverged"]["max"] <= 0.4 + 1e-6


# ----------------------------------------------------------------------------------------------
# invalid specifications
# ----------------------------------------------------------------------------------------------


def test_bad_distributions():
    with pytest.raises(ValueError, match="negative width"):
        mc.uniform(1.0, 0.5)
    with pytest.raises(ValueError, match="std must be >= 0"):
        mc.normal(0.0, -0.1)
    with pytest.raises(ValueError, match="sigma must be >= 0"):
        mc.lognormal(-0.1)
    with pytest.raises(ValueError, match="finite"):
        mc.uniform(0.0, math.inf)
    with pytest.raises(ValueError, match="'kind' must be"):
        mc.Uncertainty.from_dict({"x0": {"kind": "beta", "a": 1, "b": 2}})
    with pytest.raises(ValueError, match="missing"):
        mc.Uncertainty.from_dict({"x0": {"kind": "uniform", "low": 1.0}})
    u = mc.Uncertainty.from_dict({"x0": {"kind": "normal", "mean": 0.0, "std": 1e-3}})
    assert u.dists[0][1] == mc.normal(0.0, 1e-3)


@pytest.mark.parametrize(
    "spec, match",
    [
        ({"params.coeffs.nope": mc.uniform(0.9, 1.1)}, "no key 'nope'"),
        ({"params.hysteresis.gamma": mc.uniform(0.9, 1.1)}, "has no field 'gamma'"),
        ({"gains.lam": mc.uniform(0.9, 1.1)}, "must start with one of"),
        ({"params.hysteresis": mc.uniform(0.9, 1.1)}, "names a group"),
        ({"params.coeffs.d11_off": mc.uniform(-1.05, 0.0, "offset")}, "goes negative"),
        ({"params.coeffs.d11_off": mc.uniform(2.0, 2.0)}, "longer than the history buffer"),
        ({"params.hysteresis.B1": mc.uniform(3.0, 3.5, "absolute")}, "c must be > B1"),
    ],
)
def test_bad_specs_raise(sc, spec, match):
    with pytest.raises(ValueError, match=match):
        mc.Uncertainty.from_dict(spec).validate(sc)


def test_run_refuses_bad_spec_before_simulating(sc):
    unc = mc.Uncertainty.from_dict({**UNC.to_dict(), "params.coeffs.d11_off": mc.uniform(2.0, 2.0)})
    size = mc.run_chunk._cache_size()
    with pytest.raises(ValueError, match="longer than the history buffer"):
        mc.run(sc, None, unc, n=4, chunk=4)
    assert mc.run_chunk._cache_size() == size


def test_negative_delay_on_a_longer_horizon(sc):
    # d11 = d11_amp sin t (offset removed) goes negative once t > pi
    unc = mc.Uncertainty.from_dict({"params.coeffs.d11_off": mc.uniform(-1.0, 0.0, "offset")})
    unc.validate(sc)  # on [0, 0.2] s the delay stays >= 0
    with pytest.raises(ValueError, match="discrete delay 0 .* goes negative"):
        unc.validate(sc.with_config(t_final=4.0))


def test_corner_error_names_a_corner(sc):
    unc = mc.Uncertainty.from_dict({"params.hysteresis.B1": mc.uniform(3.0, 3.5, "absolute")})
    with pytest.raises(ValueError, match=r"params.hysteresis.B1 = 3.5"):
        unc.validate(sc)


def test_chunk_check_catches_bad_samples(sc):
    s = jaxdsc.scenario.as_float(sc)
    bad = s.replace(params=s.params.replace(hysteresis=s.params.hysteresis.replace(B1=jnp.asarray(4.0))))
    with pytest.raises(ValueError, match="sample 6: params.hysteresis: c must be > B1"):
        mc._check_chunk(jaxdsc.stack([s, bad]), np.array([5, 6]))


def test_bad_run_arguments(sc):
    for kw, match in [({"n": 0}, "n must be"), ({"chunk": 0}, "chunk must be"), ({"seed": -1}, "seed must be"),
                      ({"workers": 0}, "workers must be"),
                      ({"keep_worst": -1}, "keep_worst"), ({"record": ("nope",), "keep_worst": 1}, "record field")]:
        args = {"n": 4, "chunk": 4, **kw}
        with pytest.raises(ValueError, match=match):
            mc.run(sc, None, UNC, **args)
    g = sc.gains.replace(lam=jnp.asarray([-1.0, 300.0]))
    with pytest.raises(ValueError, match="design 'bad': gains.lam must be > 0"):
        mc.run(sc, {"bad": g}, UNC, n=4, chunk=4)


# ----------------------------------------------------------------------------------------------
# statistics
# ----------------------------------------------------------------------------------------------


def test_summarize_against_numpy():
    rng = np.random.default_rng(0)
    n = 50
    m = {k: rng.lognormal(size=n) for k in mc.SUMMARY_METRICS}
    div = np.zeros(n, bool)
    div[[3, 17, 40]] = True
    m["diverged"] = div
    m["t_diverged"] = np.where(div, [0.1 * i for i in range(n)], np.inf)
    s = mc.summarize(m)
    assert s["n"] == 50 and s["n_diverged"] == 3 and s["divergence_rate"] == pytest.approx(0.06)
    for k in mc.SUMMARY_METRICS:
        x = m[k][~div]
        assert s[k]["mean"] == pytest.approx(x.mean(), rel=1e-12)
        for q in (5, 50, 95, 99):
            assert s[k][f"p{q}"] == pytest.approx(np.percentile(x, q), rel=1e-12)
        assert s[k]["max"] == x.max()
    assert s["t_diverged"] == {"min": pytest.approx(0.3), "p50": pytest.approx(1.7), "max": pytest.approx(4.0)}
    none = mc.summarize({**m, "diverged": np.zeros(n, bool)})
    assert none["n_diverged"] == 0 and none["t_diverged"] is None and none["divergence_rate_ci95"][0] == 0.0


def test_wilson_interval():
    z = 1.959964
    lo, hi = mc._wilson(0, 20)
    assert lo == 0.0 and hi == pytest.approx(z * z / (20 + z * z))
    assert mc._wilson(20, 20) == pytest.approx((20 / (20 + z * z), 1.0))
    assert mc._wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    for k, n in [(1, 7), (3, 10), (50, 1000), (999, 1000)]:
        lo, hi = mc._wilson(k, n)
        assert 0.0 <= lo < k / n < hi <= 1.0
        lo2, hi2 = mc._wilson(n - k, n)
        assert (lo, hi) == pytest.approx((1 - hi2, 1 - lo2))
    assert np.diff([mc._wilson(10 * m, 100 * m)[1] - mc._wilson(10 * m, 100 * m)[0] for m in (1, 4, 16)]).max() < 0
    assert all(math.isnan(v) for v in mc._wilson(0, 0))


# ----------------------------------------------------------------------------------------------
# sharding (4 host devices, in a subprocess: XLA_FLAGS must be set before jax is imported)
# ----------------------------------------------------------------------------------------------

SHARD_SCRIPT = textwrap.dedent(
    """
    import jax, numpy as np
    import jaxdsc
    from jaxdsc import montecarlo as mc
    assert jax.local_device_count() == 4, jax.devices()
    sc = jaxdsc.presets.yue2017(dt=1e-3, t_final=0.2)
    unc = mc.default_uncertainty()
    # 6 chunks of 4: two sharded calls (4 + 2 chunks, the second padded), one compile
    kw = dict(n=22, chunk=4, seed=1, keep_worst=2, keep_random=3, record=("t", "z1"))
    a = mc.run(sc, None, unc, **kw)
    size = mc.run_chunk._cache_size()
    calls = []
    b = mc.run(sc, None, unc, shard=True, progress=lambda d, t: calls.append((d, t)), **kw)
    assert calls == [(4, 6), (6, 6)], calls
    assert mc.run_chunk._cache_size() == size + 1  # one more program (the sharded one), not one per call
    for k in mc.METRICS:
        np.testing.assert_array_equal(a.metrics["scenario"][k], b.metrics["scenario"][k], err_msg=k)
    for (s1, i1, r1), (s2, i2, r2) in zip(a.kept["scenario"]["worst"], b.kept["scenario"]["worst"], strict=True):
        assert (s1, i1) == (s2, i2)
        np.testing.assert_array_equal(r1["z1"], r2["z1"])
    for (i1, r1), (i2, r2) in zip(a.kept["scenario"]["random"], b.kept["scenario"]["random"], strict=True):
        assert i1 == i2
        np.testing.assert_array_equal(r1["z1"], r2["z1"])
    assert a.summary == b.summary
    # a sharded study stopped after its first call resumes unsharded to the same end
    class Stop(Exception):
        pass
    saved = {}
    def stop(done, st):
        saved.update({k: np.array(v) for k, v in st.to_arrays().items()})
        raise Stop
    try:
        mc.run(sc, None, unc, shard=True, on_chunk=stop, **kw)
    except Stop:
        pass
    c = mc.run(sc, None, unc, state=saved, **kw)
    for k in mc.METRICS:
        np.testing.assert_array_equal(a.metrics["scenario"][k], c.metrics["scenario"][k], err_msg=k)
    print("SHARD-OK")
    """
)


def test_sharded_equals_unsharded(shard_proc):
    out, err = shard_proc.communicate(timeout=600)
    assert shard_proc.returncode == 0 and "SHARD-OK" in out, out + err


# ----------------------------------------------------------------------------------------------
# the command line
# ----------------------------------------------------------------------------------------------


def _png_ok(path: Path) -> bool:
    data = path.read_bytes()
    return data[:8] == b"\x89PNG\r\n\x1a\n" and data[-8:-4] == b"IEND"


def test_cli_end_to_end_and_resume(tmp_path, base):
    cli = _cli()
    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps({"tuned": {"lam": [250.0, 280.0], "tau": [0.3]}, "history": []}))
    common = ["--n", "12", "--chunk", "8", "--seed", "3", "--t-final", str(T_FINAL), "--dt", str(DT),
              "--envelope-dt", "0.01", "--keep-worst", "2", "--keep-random", "4", "--gains", str(gains), "-q"]
    full, part = tmp_path / "full", tmp_path / "part"
    assert cli.main(common + ["--out", str(full)]) == 0
    # an interrupted study (stopped after its first checkpoint) ...
    assert cli.main(common + ["--out", str(part), "--stop-after-chunks", "1"]) == 3
    assert (part / "checkpoint.npz").exists() and not (part / "summary.json").exists()
    assert cli.main(common + ["--out", str(part)]) == 2  # refuses to overwrite without --resume/--force
    # ... continued with --resume ends exactly like the uninterrupted one
    assert cli.main(common + ["--out", str(part), "--resume"]) == 0
    s_full = json.loads((full / "summary.json").read_text())
    s_part = json.loads((part / "summary.json").read_text())
    assert s_full == s_part
    for lab in ("paper", "tuned"):
        with np.load(full / f"metrics_{lab}.npz") as a, np.load(part / f"metrics_{lab}.npz") as b:
            assert set(a.files) == {"index", *mc.METRICS}
            for k in a.files:
                np.testing.assert_array_equal(a[k], b[k])
    # the CLI's paper design is the library run on the same samples (common random numbers)
    with np.load(full / "metrics_paper.npz") as a:
        for k in mc.METRICS:
            np.testing.assert_array_equal(a[k], base.metrics["scenario"][k])
    for name in ("summary.json", "params.npz", "kept_paper.npz", "kept_tuned.npz", "envelopes.npz",
                 "checkpoint.npz", "envelope.png", "histograms.png", "scatter.png"):
        assert (full / name).exists(), name
    for name in ("envelope.png", "histograms.png", "scatter.png"):
        assert _png_ok(full / name), name
    assert s_full["study"]["designs"] == ["paper", "tuned"]
    assert set(s_full["designs"]) == {"paper", "tuned"} and s_full["designs"]["paper"]["n"] == 12
    assert "tuned_vs_paper" in s_full["paired"]
    assert s_full["envelope"] == {"source": "all samples", "n_used": {"paper": 12, "tuned": 12}}
    most = s_full["sensitivity"]["paper"]["most_influential"]
    assert most["param"].split("[")[0] in UNC.paths
    corr = s_full["sensitivity"]["paper"]["correlations"]
    assert most["abs_max"] == max(max(abs(v["pearson"]), abs(v["spearman"])) for v in corr.values())
    with np.load(full / "envelopes.npz") as e, np.load(full / "params.npz") as p:
        assert e["t"].shape == (21,) and np.all(e["paper_p5"] <= e["paper_p50"])
        assert np.all(e["paper_p50"] <= e["paper_p95"])
        np.testing.assert_array_equal(p["params.hysteresis.B1"], base.params["params.hysteresis.B1"])
    with np.load(full / "kept_tuned.npz") as k:
        assert k["worst_z1"].shape == (2, 21) and k["random_ids"].shape == (4,)


def test_cli_spearman_and_bad_inputs(tmp_path, sc):
    cli = _cli()
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert stats.spearman(x, x**3) == pytest.approx(1.0)
    assert stats.spearman(x, -x) == pytest.approx(-1.0)
    np.testing.assert_allclose(stats.rankdata(np.array([3.0, 1.0, 3.0, 2.0])), [2.5, 0.0, 2.5, 1.0])
    assert mc.auto_envelope_dt(50.0, 2.5e-4) == pytest.approx(0.1)
    assert mc.auto_envelope_dt(0.2, 1e-3) == pytest.approx(1e-3)
    toml = tmp_path / "bad.toml"
    toml.write_text('["params.hysteresis.B1"]\nkind = "uniform"\nlow = 3.0\nhigh = 3.5\nmode = "absolute"\n')
    args = ["--n", "4", "--t-final", str(T_FINAL), "--dt", str(DT), "-q", "--out", str(tmp_path / "o")]
    assert cli.main(args + ["--uncertainty", str(toml)]) == 2
    assert cli.main(args + ["--envelope-dt", "0.0015"]) == 2
    g = tmp_path / "g.json"
    g.write_text(json.dumps({"tuned": {"lam": [1.0, 2.0], "nope": 1}}))
    assert cli.main(args + ["--gains", str(g)]) == 2
    r = subprocess.run([sys.executable, str(ROOT / "tuning" / "monte_carlo.py"), "--help"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and "--resume" in r.stdout and "--stop-after-chunks" not in r.stdout


def test_cli_controller_option(tmp_path):
    """--controller runs the study for that controller ('paper' = its preset gains); a gains.json made for
    another controller is refused by name."""
    cli = _cli()
    args = ["--n", "4", "--chunk", "4", "--t-final", str(T_FINAL), "--dt", str(DT), "--envelope-dt", "0.01",
            "--keep-worst", "1", "--keep-random", "2", "-q", "--controller", "pid"]
    g = tmp_path / "g.json"
    g.write_text(json.dumps({"controller": "pid", "tuned": {"kp": 300.0}}))
    assert cli.main(args + ["--gains", str(g), "--out", str(tmp_path / "pid")]) == 0
    doc = json.loads((tmp_path / "pid" / "summary.json").read_text())
    assert doc["study"]["controller"] == "pid" and set(doc["designs"]) == {"paper", "tuned"}
    assert doc["study"]["gains_filled_from_preset"] == ["ki", "kd", "tf", "kaw", "v_max"]  # said and recorded
    g.write_text(json.dumps({"tuned": {"lam": [250.0, 280.0]}}))  # written by the tuner for DSC (no 'controller')
    assert cli.main(args + ["--gains", str(g), "--out", str(tmp_path / "bad")]) == 2


# ----------------------------------------------------------------------------------------------
# the command as a user meets it: one writer per --out, Ctrl-C, clear messages
# ----------------------------------------------------------------------------------------------

TINY_STUDY = ["--n", "4", "--chunk", "4", "--t-final", str(T_FINAL), "--dt", str(DT), "--envelope-dt", "0.01",
              "--keep-worst", "1", "--keep-random", "2", "-q"]


def test_each_preset_has_a_default_study_and_the_cli_uses_it(tmp_path):
    """montecarlo.preset_uncertainty gives every preset a study whose paths it has (yue2017-literal: yue2017's;
    the CLI run validates third_order's fully); an unknown name is refused by name; the CLI's default is the
    preset's own."""
    from jaxdsc import presets

    for name in (*presets.PRESETS, "yue2017-literal"):
        mc.preset_uncertainty(name).check_paths(presets.get(name))
    assert mc.preset_uncertainty("yue2017").to_dict() == UNC.to_dict()
    with pytest.raises(ValueError, match="'nope'"):
        mc.preset_uncertainty("nope")
    cli = _cli()
    assert cli.main(["--preset", "third_order", *TINY_STUDY, "--out", str(tmp_path / "t3")]) == 0
    doc = json.loads((tmp_path / "t3" / "summary.json").read_text())
    assert doc["study"]["uncertainty"] == mc.third_order_uncertainty().to_dict()


def test_cli_refuses_a_second_writer(tmp_path, capsys):
    """While another process writes --out, a second study is refused by name (before it touches a file);
    the lock dies with its holder, even by kill -9."""
    cli = _cli()
    out = tmp_path / "o"
    code = "import sys, time\nfrom jaxdsc._io import lock_dir\nwith lock_dir(sys.argv[1]):\n" \
           "    print('locked', flush=True)\n    time.sleep(300)\n"
    holder = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert cli.main([*TINY_STUDY, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "in use by another run" in err and f"pid {holder.pid}" in err
        assert sorted(p.name for p in out.iterdir()) == [".lock"]
    finally:
        holder.kill()
        holder.wait()
    assert cli.main([*TINY_STUDY, "--out", str(out)]) == 0
    assert (out / "summary.json").exists()


def test_cli_sigint_exits_130_with_the_resume_hint(tmp_path):
    """Ctrl-C (a real SIGINT) during a study: exit status 130, the resume hint, no traceback, and a
    checkpoint that --resume continues."""
    import signal
    import time

    out = tmp_path / "o"
    # a user's terminal delivers SIGINT; a shell's background job (e.g. `bash .ci/run &`) ignores it, and
    # a Python started with SIGINT ignored keeps ignoring it: the child restores Python's handler, then runs
    # the command (a wrapper, not preexec_fn, which would fork this multithreaded JAX process)
    wrap = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')")
    cmd = [sys.executable, "-c", wrap, str(ROOT / "tuning" / "monte_carlo.py"), "--n", "3000", "--chunk", "1", "--t-final",
           str(T_FINAL), "--dt", str(DT), "--envelope-dt", "0.01", "--keep-worst", "0", "--keep-random", "0",
           "--cpu-devices", "1", "-q", "--out", str(out)]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while not (out / "checkpoint.npz").exists():
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "no checkpoint within 300 s"
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "--resume" in err and "Traceback" not in err
    with np.load(out / "checkpoint.npz") as z:
        assert 0 < int(z["next_chunk"]) < 3000


def test_cli_refused_resume_names_the_setting(tmp_path, capsys):
    cli = _cli()
    common = ["--n", "12", "--chunk", "8", "--t-final", str(T_FINAL), "--dt", str(DT), "--envelope-dt", "0.01",
              "--keep-worst", "2", "--keep-random", "4", "-q", "--out", str(tmp_path / "o")]
    assert cli.main([*common, "--seed", "3", "--stop-after-chunks", "1"]) == 3
    capsys.readouterr()
    assert cli.main([*common, "--seed", "4", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "seed: checkpoint 3, now 4" in err and "--force" in err


def test_cli_refuses_an_old_flat_checkpoint(tmp_path, capsys):
    """--resume on a checkpoint of an older jaxdsc (flat format) stops with a clear message and leaves it;
    --force starts afresh."""
    cli = _cli()
    out = tmp_path / "o"
    out.mkdir()
    _old_flat_checkpoint(out / "checkpoint.npz")
    before = (out / "checkpoint.npz").read_bytes()
    assert cli.main([*TINY_STUDY, "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "checkpoint.npz was written by an older jaxdsc (flat format)" in err and "--force" in err
    assert (out / "checkpoint.npz").read_bytes() == before and not (out / "summary.json").exists()
    assert cli.main([*TINY_STUDY, "--out", str(out), "--force"]) == 0
    assert mc.load(out / "checkpoint.npz").next_chunk == 1 and (out / "summary.json").exists()


def test_cli_gains_file_messages(tmp_path, capsys):
    """The one gains-file reader: an empty design and a non-finite gain are refused by name; a design
    lacking fields and an observer gain that makes the observer unstable are warned about."""
    cli = _cli()
    args = [*TINY_STUDY, "--out", str(tmp_path / "o")]
    g = tmp_path / "g.json"
    for tuned, says in (({}, "holds no gain field"), ({"K": [float("nan"), 1.0]}, "'K' holds a non-finite value"),
                        ({"lam": [1.0, 2.0, 3.0]}, "gains.lam has shape (3,), expected (2,)")):
        g.write_text(json.dumps({"tuned": tuned}))
        assert cli.main(args + ["--gains", str(g)]) == 2
        assert says in capsys.readouterr().err
    g.write_text(json.dumps({"tuned": {"K": [-3.0, -2.0]}}))
    bad = tmp_path / "bad.toml"  # fails after the gains were read: the warnings without a study
    bad.write_text('["params.hysteresis.B1"]\nkind = "uniform"\nlow = 3.0\nhigh = 3.5\nmode = "absolute"\n')
    assert cli.main(args + ["--gains", str(g), "--uncertainty", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "warning" in err and "unstable" in err and "lacks lam, tau" in err


def test_corners_are_the_box_vertices_and_bound_the_start_up_control():
    """corners(): the 2**k vertices of a leaf's box by each Dist's mode; with_corners() moves only the
    first 2**k loops' leaf there.  On yue2017 the start-up control v(0) depends on the initial state
    alone and the corners bound it over a random sample (what makes them worth training on)."""
    sc = jaxdsc.presets.yue2017(t_final=0.002, dt=1e-3, record_dt=1e-3)
    c = mc.corners(sc, UNC)
    nominal = np.asarray(sc.x0)
    np.testing.assert_allclose(c, nominal + np.array([[-2e-3, -2e-3], [-2e-3, 2e-3], [2e-3, -2e-3], [2e-3, 2e-3]]),
                               rtol=1e-6)
    scale = mc.Uncertainty.from_dict({"params.hysteresis.alpha": mc.uniform(0.8, 1.2)})
    alpha = float(np.asarray(sc.params.hysteresis.alpha))
    np.testing.assert_allclose(mc.corners(sc, scale, "params.hysteresis.alpha"), [0.8 * alpha, 1.2 * alpha], rtol=1e-6)
    absolute = mc.Uncertainty.from_dict({"x0": mc.uniform(0.1, 0.3, "absolute")})
    np.testing.assert_allclose(mc.corners(sc, absolute), [[0.1, 0.1], [0.1, 0.3], [0.3, 0.1], [0.3, 0.3]], rtol=1e-6)
    batch = mc.sample(sc, UNC, jnp.arange(40), 0)
    moved = mc.with_corners(batch, sc, UNC)
    np.testing.assert_allclose(np.asarray(moved.x0)[:4], c, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(moved.x0)[4:], np.asarray(batch.x0)[4:])
    for a, b in zip(jax.tree.leaves(moved.replace(x0=batch.x0)), jax.tree.leaves(batch), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    v0 = np.abs(np.asarray(jaxdsc.rollout_batch(moved, record=("v",)).v)[:, 0])
    assert v0[:4].max() >= v0.max()
    with pytest.raises(ValueError, match="not varied"):
        mc.corners(sc, scale, "x0")
    with pytest.raises(ValueError, match="at least 4 loops"):
        mc.with_corners(mc.sample(sc, UNC, jnp.arange(3), 0), sc, UNC)
