"""benchmarks/bench_methods.py without running it: the headline arithmetic on hand-made cost-vs-time curves
(S(d) from the median curves, a run read as if it had stopped at an earlier budget), and the runs' keys and
the refusals of the run options."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_methods as bm  # noqa: E402


def _run(curve: list[tuple[float, float]], budget: float = 100.0) -> dict:
    return {"budget": budget, "curve": [list(c) for c in curve]}


def test_speedup_and_cut():
    # CMA-ES ends at 1.0 after 80 s (median of 1.0, 1.0, 2.0 is 1.0); the gradient gets there at 20 s (median of 10, 20, 40)
    cma = [_run([(10, 5.0), (80, 1.0)]), _run([(10, 3.0), (60, 1.0)]), _run([(10, 4.0), (90, 2.0)])]
    grad = [_run([(10, 1.0)]), _run([(20, 0.9)]), _run([(5, 3.0), (40, 0.5)])]
    s, target = bm.speedup(grad, cma)
    assert target == 1.0 and s == pytest.approx(80 / 20)  # CMA-ES's times to 1.0: 80, 60, inf -> median 80
    # cut at 50 s: CMA-ES's finals 5, 3, 4 -> target 4; its times to 4: inf, 10, 10 -> 10; the gradient's: 10, 20, 5
    assert bm.speedup(bm.cut(grad, 50), bm.cut(cma, 50)) == (pytest.approx(10 / 10), 4.0)
    assert bm.final(bm.cut(grad, 30)[2]) == 3.0 and bm.final(grad[2]) == 0.5
    assert bm.speedup([_run([(10, 9.0)])], cma)[0] == 0.0  # never reached: S = 0


def _specs(*argv: str) -> list[dict]:
    return bm.specs(bm.build_parser().parse_args(["run", "--rungs", "d125", "--draws", "0", *argv]))


def test_run_options_name_their_runs_and_bad_combinations_are_refused(tmp_path):
    """A run's key (which a rerun skips) is unchanged by the options' defaults and changed by each option; a
    curriculum or held-out seeds that cannot apply are refused before any run starts; a runs file scored on
    two pairs of held-out samples is refused."""
    base = _specs("--methods", "cmaes+adam", "--horizon", "10")[0]
    assert bm.key(base) == "d125|cmaes+adam|1.0|0|60.0|8|10.0|0.0005|64|log|x20"
    for opt, suffix in ((["--schedule-iters", "40"], "|n40"), (["--heldout-seeds", "3000,4000"], "|h3000,4000"),
                        (["--curriculum", "5,20"], "|k5,20"), (["--switch-below", "1"], "|b1,None"),
                        (["--switch-below", "0.5", "--switch-latest", "40"], "|b0.5,40")):
        s = _specs("--methods", "cmaes+adam", "--horizon", "10", *opt)[0]
        assert suffix in bm.key(s) and bm.key(s).replace(suffix, "") == bm.key(base)
    assert bm.label(_specs("--methods", "cmaes+adam", "--horizon", "10", "--curriculum", "5,20")[0]).endswith(
        "/first 20 over 5 s")
    sw = _specs("--methods", "cmaes,cmaes+adam", "--switch", "10", "--switch-below", "1", "--switch-latest", "40")
    assert "switch_below" not in sw[0] and bm.label(sw[1]).endswith("/after 10/until ≤ 1 (at most 40)")
    assert _specs("--methods", "cmaes+lbfgs", "--switch-below", "1")[0]["switch_below"] == 1.0
    with pytest.raises(SystemExit, match="switch-below applies"):
        _specs("--methods", "cmaes,adam", "--switch-below", "1")
    for bad in (["--curriculum", "5"], ["--curriculum", "10,20"], ["--curriculum", "5,0"],
                ["--curriculum", "5,20", "--window", "2"], ["--heldout-seeds", "3000"],
                ["--heldout-seeds", "3000,x"], ["--schedule-iters", "0"], ["--switch-below", "0"],
                ["--switch-below", "inf"], ["--switch-latest", "40"], ["--switch-below", "1", "--switch-latest", "5"],
                ["--switch-below", "1", "--curriculum", "5,20"], ["--switch-below", "1", "--first-batch", "4"]):
        with pytest.raises(SystemExit):
            _specs("--methods", "cmaes+adam", "--horizon", "10", *bad)
    with pytest.raises(SystemExit):
        _specs("--methods", "cmaes", "--curriculum", "1,5")
    # optimiser seeds: seed 0 is the run as before (its key and its seed, the draw); the others get their own key
    # and seed; the deterministic methods run once per draw
    many = _specs("--methods", "cmaes,cmaes+adam,adam", "--draws", "0,7", "--opt-seeds", "0,2")
    assert [(s["method"], s["draw"], bm.optimiser_seed(s)) for s in many] == [
        ("cmaes", 0, 0), ("cmaes", 0, 2000), ("cmaes", 7, 7), ("cmaes", 7, 2007), ("cmaes+adam", 0, 0),
        ("cmaes+adam", 0, 2000), ("cmaes+adam", 7, 7), ("cmaes+adam", 7, 2007), ("adam", 0, 0), ("adam", 7, 7)]
    assert bm.key(many[0]) == bm.key(_specs("--methods", "cmaes", "--draws", "0")[0]) == bm.key(many[1])[: -len("|o2")]
    assert [(s["method"], bm.optimiser_seed(s)) for s in _specs("--methods", "adam,cmaes", "--opt-seeds", "1,2")] == [
        ("adam", 0), ("cmaes", 1000), ("cmaes", 2000)]  # Adam still runs once, as seed 0
    assert len(_specs("--methods", "cmaes", "--draws", "1000")) == 1  # any draw without optimiser seeds
    for bad in (["--opt-seeds", "0,0"], ["--opt-seeds", "-1"], ["--opt-seeds", "x"], ["--draws", "1000", "--opt-seeds", "0,1"],
                ["--draws", "-5", "--opt-seeds", "0,1"]):
        with pytest.raises(SystemExit, match="opt-seeds"):
            _specs("--methods", "cmaes", *bad)
    for bad in ("x", "0,,1", ""):
        with pytest.raises(SystemExit, match="--draws takes integers"):
            _specs("--methods", "cmaes", "--draws", bad)
    # the report names the seeds only when a draw has several runs of one variant
    one = [{"method": "cmaes", "hyper": 0.5, "draw": d} for d in (0, 1)]
    assert bm.seeds_sentence(one) == ""
    assert "ran 2 to 3 optimiser seeds per draw" in bm.seeds_sentence(
        one + [dict(one[0], opt_seed=2), dict(one[1], opt_seed=2), dict(one[1], opt_seed=4)])
    runs = tmp_path / "runs.jsonl"
    runs.write_text('{"key": "a", "heldout": {"1000": {}, "2000": {}}}\n{"key": "b", "heldout": {"3000": {}, "4000": {}}}\n')
    with pytest.raises(SystemExit, match="held-out samples"):
        bm.load(runs)


def test_large_refuses_what_it_cannot_compare(tmp_path, monkeypatch):
    """``large`` (the stored designs on bigger held-out samples) refuses, before it simulates anything: bad
    --seeds / --part, seeds the runs were already scored on, runs without one CMA-ES setting to compare
    with, two rungs, and two runs of one variant on one draw; a run with corners "startup" (removed option)
    is refused by ``run``."""
    runs = tmp_path / "methods_runs_t.jsonl"
    monkeypatch.setattr(bm, "RUNS", runs)

    def row(method: str, draw: int, hyper: float = 0.5, rung: str = "d125", **kw) -> str:
        import json

        return json.dumps({"key": f"{method}{draw}{hyper}{rung}", "method": method, "draw": draw, "hyper": hyper,
                           "rung": rung, "budget": 120.0, "objective": "log", "heldout": {"3000": {}, "4000": {}}, **kw})

    def large(*argv: str) -> None:
        bm.cmd_large(bm.build_parser().parse_args(["large", *argv]))

    runs.write_text("\n".join([row("cmaes", 0), row("cmaes+adam", 0, 1.0)]) + "\n")
    for argv, says in ((["--part", "1/1"], "--part"), (["--seeds", "5000"], "two different"),
                       (["--seeds", "5000,x"], "integers"), (["--seeds", "3000,6000"], "scored on these"),
                       (["--methods", "cmaes+adam"], "one CMA-ES setting")):
        with pytest.raises(SystemExit, match=says):
            large(*argv)
    runs.write_text("\n".join([row("cmaes", 0), row("cmaes", 1, rung="d45")]) + "\n")
    with pytest.raises(SystemExit, match="one rung"):
        large()
    runs.write_text("\n".join([row("cmaes", 0), row("cmaes+adam", 0, 1.0), row("cmaes+adam", 0, 1.0, draw_note=1)]) + "\n")
    with pytest.raises(SystemExit, match="several runs of one variant"):
        large()
    runs.write_text(row("cmaes", 0, corners="startup") + "\n")
    with pytest.raises(SystemExit, match="b4c6910"):
        bm.cmd_run(bm.build_parser().parse_args(["run", "--rungs", "d125", "--methods", "cmaes", "--draws", "1"]))


def _seeded(method: str, draw: int, k: int, t: float, cost: float) -> dict:
    """A run that reaches its final cost 1.0 at wall time t (budget 100 s), held-out ``cost`` on both samples."""
    return {**_run([(1.0, 5.0), (t, 1.0)]), "method": method, "draw": draw, "opt_seed": k,
            "heldout": {"1000": {"cost": cost}, "2000": {"cost": cost}}}


def test_seed_table_per_draw_and_bootstrap():
    """Per draw, S and the held-out ratio are those of that draw's runs alone; the two-level bootstrap brackets the
    point estimate, and collapses onto it when every draw and seed is alike."""
    g = [_seeded("cmaes+adam", d, k, t, h) for d, k, t, h in [(0, 0, 10, 1.0), (0, 1, 20, 1.0), (1, 0, 40, 3.0), (1, 1, 50, 3.0)]]
    c = [_seeded("cmaes", d, k, 80.0, 2.0) for d in (0, 1) for k in (0, 1)]
    table = bm.seed_table(g, c)
    assert table[2] == "| 0 | 2 / 2 | 8.00 | 0.50 |"  # draw 0: T_C 80 s ÷ T_G 10 s (the lower median)
    assert table[3] == "| 1 | 2 / 2 | 2.00 | 1.50 |"
    s, h = bm.seed_bootstrap(g, c, n=400)
    s_all, _ = bm.speedup(g, c)
    assert s.min() <= s_all <= s.max() and s.min() < s.max() and h.min() == 0.5 and h.max() == 1.5
    s, h = bm.seed_bootstrap([dict(g[0], draw=d) for d in (0, 0, 1, 1)], c, n=50)
    assert (s == 8.0).all() and (h == 0.5).all()
    assert table[-3].startswith("| all, two-level bootstrap 90 %") and f"| {s_all:.2f} (" in table[-3]
    s, h = bm.seed_bootstrap(g, c)  # the table's resamples
    assert table[-1] == (f"Issue #13's thresholds in the bootstrap's resamples: S ≥ 1 in 100%, S ≥ 3 in {np.mean(s >= 3):.0%}, "
                         f"S ≥ 10 in 0%; a held-out ratio ≤ 0.8 in {np.mean(h <= 0.8):.0%}.")
    assert 0 < np.mean(s >= 3) < 1 and 0 < np.mean(h <= 0.8) < 1  # S is 2 or 8 per draw, the held-out ratio 0.5 or 1.5


def test_large_with_optimiser_seeds_tables_the_larger_samples(tmp_path, monkeypatch, capsys):
    """Runs with several optimiser seeds per draw: ``large`` prints the seed table of the chosen learning rate with
    every run's held-out cost read from the larger samples (here all scored already, so nothing is simulated), not
    from the runs' own."""
    import json

    runs = tmp_path / "methods_runs_t.jsonl"
    monkeypatch.setattr(bm, "RUNS", runs)
    rows, scores = [], []
    for method, hyper, cost in (("cmaes", 0.5, 2.0), ("cmaes+adam", 1.0, 1.0)):
        for d in (0, 1):
            for k in (0, 1):
                r = _seeded(method, d, k, 10.0 if method == "cmaes+adam" else 80.0, 9.0)  # own samples: ratio 1
                rows.append(dict(r, key=f"{method}{d}{k}", hyper=hyper, rung="d125", objective="log",
                                 heldout={"3000": {"cost": 9.0}, "4000": {"cost": 9.0}}))
                scores.append({"key": f"{method}{d}{k}", "n": 256, "seeds": [5000, 6000],
                               "heldout": {"5000": {"cost": cost * (1 + d)}, "6000": {"cost": cost * (1 + d)}}})
    # another learning rate on draw 0, worse in training (so the report does not choose it), with a far higher score
    worse = dict(_seeded("cmaes+adam", 0, 0, 10.0, 9.0), key="lr0.1", hyper=0.1, rung="d125", objective="log",
                 curve=[[1.0, 5.0], [10.0, 2.0]], heldout={"3000": {"cost": 9.0}, "4000": {"cost": 9.0}})
    rows.append(worse)
    scores.append({"key": "lr0.1", "n": 256, "seeds": [5000, 6000], "heldout": {"5000": {"cost": 99.0}, "6000": {"cost": 99.0}}})
    runs.write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / "methods_large_t.jsonl").write_text("".join(json.dumps(s) + "\n" for s in scores))
    monkeypatch.setattr(bm, "heldout_metrics", lambda *a: pytest.fail("every design was scored already"))
    bm.cmd_large(bm.build_parser().parse_args(["large"]))
    out = capsys.readouterr().out
    assert "9 of 9 runs scored on the 256-plant samples" in out and "(lr=1) against CMA-ES" in out
    assert "| 0 | 2 / 2 | 8.00 | 0.50 |" in out and "| 1 | 2 / 2 | 8.00 | 0.50 |" in out  # 1/2 and 2/4, not 9/9
    assert "| 4 / 4 | 8.00 (8.00–8.00) | 0.50 (0.50–0.50) |" in out  # the bootstrap row, without the other lr


def test_versus_compares_two_switch_rules_run_by_run_at_equal_iterations():
    """`versus`: each switched run with the other tag's run of the same problem, draw and seed; the best
    training costs over the fewer iterations of the two; runs without a match, and CMA-ES's, are left out."""
    base = {"rung": "d125", "budget": 120.0, "batch": 8, "horizon": 10.0, "dt": 5e-4, "hyper": 0.3, "draw": 20,
            "objective": "log"}

    def run(trace, held, **kw):
        return dict(base, method="cmaes+adam", cost_trace=trace, heldout={"1": {"cost": held}, "2": {"cost": held + 0.2}},
                    **kw)

    rule = [run([5.0, 2.0, 0.5, 0.4], 1.0, switched_at=2, opt_seed=1),  # 4 iterations against the other's 3
            run([3.0, 1.0], 0.3, switched_at=1),  # seed 0: its match is faster
            run([1.0], 0.1, opt_seed=3), dict(run([1.0], 0.1), method="cmaes")]  # no match / not switched
    fixed = [run([5.0, 0.9, 0.8], 0.5, switch=1, opt_seed=1), run([3.0, 1.0, 0.2, 0.1], 0.2, switched_at=1),
             dict(run([3.0], 0.2, opt_seed=1), draw=21)]
    v = bm.versus_rows(rule, fixed)
    assert [(r["opt_seed"], r["iters"], r["switched_at"], r["best"]) for r in v] == [
        (0, 2, (1, 1), (1.0, 1.0)), (1, 3, (2, 1), (0.5, 0.8))]
    assert [r["heldout"] for r in v] == [pytest.approx((0.4, 0.3)), pytest.approx((1.1, 0.6))]
    assert bm.versus_rows(rule, []) == []
    assert bm.versus_rows(rule, [dict(f, objective="mean") for f in fixed]) == []  # another objective: no match
    with pytest.raises(SystemExit, match="two runs"):
        bm.versus_rows(rule, fixed + fixed[:1])
    with pytest.raises(SystemExit, match="first-batch"):
        bm.versus_rows(rule, [dict(fixed[0], first_batch=4)])
