"""The gain-tuning command line (tuning/optimize_gains.py): outputs, checkpoint and resume.

Tiny settings (0.2 s horizons, dt 1e-3, 2 plants, 3 iterations).  All runs share one process,
so the compiled programs (tune.batch_value_and_grad / batch_cost are cached per gain space,
sim.rollout per static configuration) are built once for the whole module.
"""

from __future__ import annotations

import concurrent.futures
import importlib.util
import json
import math
import pickle
import traceback
from pathlib import Path

import numpy as np
import pytest

import jaxdsc
from jaxdsc import montecarlo, runs, sim, tune

ROOT = Path(__file__).resolve().parents[1]
# forward mode on two gains compiles in about half the time of the default reverse mode on seven
# (forward == reverse is tests/test_tune.py's business; here only the command line is tested)
TUNED = ["lam", "tau"]
TINY = ["--method", "adam", "--horizon", "0.2", "--dt", "1e-3", "--batch", "2", "--eval-horizon", "0.2", "--eval-dt",
        "1e-3", "--eval-batch", "2", "--seed", "3", "--mode", "forward", "--tune", ",".join(TUNED), "--quiet"]


def _load_cli():
    spec = importlib.util.spec_from_file_location("optimize_gains", ROOT / "tuning" / "optimize_gains.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


cli = _load_cli()


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


def _log(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory) -> Path:
    """An uninterrupted 3-iteration run with the random-search baseline."""
    out = tmp_path_factory.mktemp("full")
    assert cli.main([*TINY, "--iters", "3", "--baseline", "--out", str(out)]) == 0
    return out


def test_outputs_and_gains_json(full_run: Path) -> None:
    for name in ("checkpoint.pkl", "log.jsonl", "gains.json", "tracking_error.png", "control.png"):
        assert (full_run / name).is_file() and (full_run / name).stat().st_size > 0, name
    assert not list(full_run.glob(".*.tmp")), "temporary files left behind"
    assert (full_run / "tracking_error.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    d = _json(full_run / "gains.json")
    names = TUNED
    assert d["tuned_names"] == names
    assert set(d["tuned"]) == set(d["paper"])  # every Gains field
    for n in names:  # tuned gains are inside their bounds
        lo, hi = d["settings"]["bounds"][n]
        vals = d["tuned"][n] if isinstance(d["tuned"][n], list) else [d["tuned"][n]]
        assert all(lo < v < hi for v in vals)
    for n in set(d["paper"]) - set(names):  # untouched gains keep the paper's values
        assert d["tuned"][n] == d["paper"][n]
    assert d["paper"]["lam"] == pytest.approx([299.0, 300.0])

    opt = d["optimisation"]
    assert opt["iterations"] == 3 and opt["stopped_by"] == "iters"
    log = _log(full_run / "log.jsonl")
    assert [r["iter"] for r in log] == [0, 1, 2]
    assert opt["best_train_cost"] == min(r["cost"] for r in log)
    assert opt["initial_train_cost"] == log[0]["cost"]
    for split in ("train", "heldout"):
        for label in ("paper", "tuned", "baseline"):
            m = d["costs"][split][label]
            assert math.isfinite(m["cost"]) and m["cost"] > 0
            assert m["rms_z1"] > 0 and m["max_v"] > 0 and m["n"] == 2
            assert set(m) >= {"track", "late", "effort", "chatter", "sat", "peak", "n_diverged"}
    # the evaluation of the tuned gains on the training batch reproduces the best training objective
    assert d["costs"]["train"]["tuned"]["objective"] == pytest.approx(opt["best_train_cost"], rel=1e-3)
    assert d["costs"]["train"]["tuned"]["objective"] <= d["costs"]["train"]["paper"]["objective"] * (1 + 1e-6)
    for split in ("train", "heldout"):  # the evaluation cost prices the exact peak: never above the objective
        for m in d["costs"][split].values():
            assert m["cost"] <= m["objective"] * (1 + 1e-6)
    for label in ("paper", "tuned"):
        assert set(d["nominal"][label]) >= {"cost", "chatter", "rms_z1", "max_v", "diverged"}

    sims = d["simulations"]
    # forward mode: per plant and iteration one simulation carrying the value and the tangents
    assert sims["gradient"]["iterations"] == 3 and sims["gradient"]["simulations"] == 3 * 2
    assert sims["baseline"]["batch_cost_evaluations"] == 3 and sims["baseline"]["simulations"] == 3 * 2
    assert len(d["baseline_trace"]) == 3 and d["baseline_trace"] == sorted(d["baseline_trace"], reverse=True)

    s = d["settings"]
    assert (s["preset"], s["batch"], s["horizon"], s["dt"], s["seed"], s["iters"]) == ("yue2017", 2, 0.2, 1e-3, 3, 3)
    assert s["eval_seed"] == 3 + 1000 and s["schedule_iters"] == 3
    assert s["weights"] == {"track": 1.0, "late": 0.0, "effort": 0.1, "chatter": 1.0, "sat": 1.0, "peak": 10.0,
                              "v_limit": 25.0, "v_soft": 0.5}
    for k in ("jaxdsc", "jax", "optax", "python"):
        assert d["versions"][k]
    assert d["timestamps"]["started"] <= d["timestamps"]["finished"]

    ck = pickle.loads((full_run / "checkpoint.pkl").read_bytes())
    assert ck["state"]["it"] == 3 and len(ck["log"]) == 3


def test_training_margin_trains_on_m_minus_d_and_scores_on_m(full_run: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """--v-margin D (default 2): the optimiser's cost is the one of M - D, the held-out and nominal
    scores keep M.  So the default run follows exactly the iterates of --v-margin 0 --v-limit 23,
    whose scores are on M = 23 instead."""
    out = tmp_path / "m23"
    assert cli.main([*TINY, "--iters", "3", "--v-margin", "0", "--v-limit", "23", "--out", str(out)]) == 0
    full, m23 = _json(full_run / "gains.json"), _json(out / "gains.json")
    assert full["settings"]["v_margin"] == 2.0 and "v_margin" not in m23["settings"]
    assert [r["cost"] for r in _log(full_run / "log.jsonl")] == [r["cost"] for r in _log(out / "log.jsonl")]
    for split in ("train", "heldout"):
        for label in ("paper", "tuned"):
            a, b = full["costs"][split][label], m23["costs"][split][label]
            assert a["objective"] == pytest.approx(b["objective"], rel=1e-6)  # both on M - D = 23
            assert a["cost"] < b["cost"]  # scored on M = 25 against M = 23 (the paper's max|v| is far above both)
    assert full["nominal"]["paper"]["cost"] < m23["nominal"]["paper"]["cost"]
    # a margin that leaves no limit is refused; so is a resume with another margin, naming it
    assert cli.main([*TINY, "--iters", "3", "--v-margin", "25", "--out", str(tmp_path / "bad")]) == 2
    assert "--v-margin must be in [0, --v-limit 25)" in capsys.readouterr().err
    assert cli.main([*TINY, "--iters", "3", "--v-margin", "1", "--resume", "--out", str(full_run)]) == 2
    assert "v_margin: checkpoint 2.0, now 1.0" in capsys.readouterr().err


def test_resume_after_growing_iters_matches_uninterrupted(full_run: Path, tmp_path: Path) -> None:
    # "interrupted" after 2 iterations; the schedule length is fixed at the final 3 up front
    assert cli.main([*TINY, "--iters", "2", "--schedule-iters", "3", "--out", str(tmp_path)]) == 0
    assert [r["iter"] for r in _log(tmp_path / "log.jsonl")] == [0, 1]
    assert pickle.loads((tmp_path / "checkpoint.pkl").read_bytes())["state"]["it"] == 2
    # --iters grows on resume; the schedule length comes from the checkpoint
    assert cli.main([*TINY, "--iters", "3", "--resume", "--out", str(tmp_path)]) == 0
    full, res = _json(full_run / "gains.json"), _json(tmp_path / "gains.json")
    assert res["tuned"] == full["tuned"]
    assert res["optimisation"]["best_train_cost"] == full["optimisation"]["best_train_cost"]
    log_full, log_res = _log(full_run / "log.jsonl"), _log(tmp_path / "log.jsonl")
    assert [r["iter"] for r in log_res] == [0, 1, 2]  # no duplicated rows
    assert [(r["cost"], r["grad_norm"], r["gains"]) for r in log_res] == [
        (r["cost"], r["grad_norm"], r["gains"]) for r in log_full]
    assert len(res["timestamps"]["sessions"]) == 2
    assert res["simulations"]["gradient"]["iterations_this_session"] == 1


def test_resume_after_keyboard_interrupt_matches_uninterrupted(full_run: Path, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    real = runs.write_log

    def interrupt_after_two(path, rows):  # Ctrl-C right after iteration 2 was checkpointed
        real(path, rows)
        if len(rows) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(runs, "write_log", interrupt_after_two)
    assert cli.main([*TINY, "--iters", "3", "--out", str(tmp_path)]) == 130
    assert not (tmp_path / "gains.json").exists()
    monkeypatch.setattr(runs, "write_log", real)
    assert cli.main([*TINY, "--iters", "3", "--resume", "--out", str(tmp_path)]) == 0
    assert _json(tmp_path / "gains.json")["tuned"] == _json(full_run / "gains.json")["tuned"]
    assert [r["iter"] for r in _log(tmp_path / "log.jsonl")] == [0, 1, 2]


def test_resume_refuses_changed_settings(full_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = (full_run / "checkpoint.pkl").read_bytes()
    assert cli.main([*TINY, "--iters", "3", "--lr", "0.2", "--resume", "--out", str(full_run)]) == 2
    assert "lr: checkpoint 0.1, now 0.2" in capsys.readouterr().err
    assert cli.main([*TINY, "--iters", "3", "--tune", "lam", "--resume", "--out", str(full_run)]) == 2
    assert cli.main([*TINY, "--iters", "3", "--mode", "reverse", "--resume", "--out", str(full_run)]) == 2
    assert cli.main([*TINY, "--iters", "3", "--schedule-iters", "5", "--resume", "--out", str(full_run)]) == 2
    assert cli.main([*TINY, "--iters", "2", "--resume", "--out", str(full_run)]) == 2  # behind the checkpoint
    capsys.readouterr()
    # an Adam run (its settings name no method) resumed under the default method (CMA-ES) is refused
    assert cli.main([*TINY[2:], "--iters", "3", "--resume", "--out", str(full_run)]) == 2
    assert "method" in capsys.readouterr().err
    # a fresh start into a directory holding a checkpoint needs --force
    assert cli.main([*TINY, "--iters", "3", "--out", str(full_run)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (full_run / "checkpoint.pkl").read_bytes() == before


def test_resume_without_checkpoint_and_bad_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([*TINY, "--resume", "--out", str(tmp_path / "none")]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli.main(["--tune", "lam,bogus"])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        cli.main(["--batch", "0"])
    assert cli.main([*TINY, "--horizon", "0.205", "--out", str(tmp_path / "x")]) == 2  # not on the record grid
    for bad in ("1", "0,-1", "a,b"):  # --smooth VDOT,CHAT: two finite widths >= 0
        with pytest.raises(SystemExit):
            cli.main([*TINY, "--smooth", bad])
    capsys.readouterr()
    assert cli.main([*TINY, "--method", "cmaes", "--smooth", "0,0.05", "--out", str(tmp_path / "s")]) == 2
    assert "adam only" in capsys.readouterr().err
    assert cli.main([*TINY, "--method", "cmaes", "--reject", "10", "--out", str(tmp_path / "r")]) == 2
    assert "adam only" in capsys.readouterr().err
    assert cli.main([*TINY, "--method", "adam", "--reject", "0.5", "--out", str(tmp_path / "r")]) == 2
    assert "--reject" in capsys.readouterr().err


def test_help_lists_every_option(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for opt in ("--preset", "--iters", "--batch", "--horizon", "--dt", "--eval-horizon", "--eval-dt", "--eval-batch",
                "--seed", "--w-track", "--w-late", "--w-effort", "--w-chatter", "--w-sat", "--w-peak", "--v-limit",
                "--v-soft", "--tune", "--lr", "--mode", "--patience", "--baseline", "--out", "--resume", "--quiet",
                "--schedule-iters", "--init", "--method-seed", "--v-margin", "--reject", "--switch-after", "--corners",
                "--switch-below", "--switch-latest"):
        assert opt in text, opt
    # the defaults a new user gets: the setting of benchmarks/RESULTS.md "defaults-m23p50"
    args = cli.build_parser().parse_args([])
    assert args.method == "cmaes" and args.controller == "dsc" and args.tune is None
    assert (args.v_margin, args.iters, args.patience) == (2.0, 250, 50)
    assert cli.default_tune(args.controller) == cli.DEFAULT_TUNE and "rules" in cli.DEFAULT_TUNE and "K" in cli.DEFAULT_TUNE
    # --method-seed restarts the search on the same plants; by default it follows --seed
    assert cli._train_settings(cli.build_parser().parse_args(["--seed", "3"]))["method_options"]["seed"] == 3
    s = cli._train_settings(cli.build_parser().parse_args(["--seed", "3", "--method-seed", "7"]))
    assert s["seed"] == 3 and s["method_options"]["seed"] == 7
    # cmaes+adam: CMA-ES's options and the switch point, then Adam from the usual Adam options
    s = cli._train_settings(cli.build_parser().parse_args(
        ["--method", "cmaes+adam", "--switch-after", "7", "--sigma0", "0.3", "--lr", "1", "--schedule-iters", "9",
         "--smooth", "0,0.05", "--reject", "10"]))
    m = runs.make_method(s)
    assert isinstance(m, tune.Switch) and m.after == 7 and m.name == "cmaes+adam"
    assert (m.first.sigma0, m.first.seed) == (0.3, 0) and (m.then.reject, m.then.smooth_chat) == (10.0, 0.05)
    assert (m.below, m.latest) == (None, None) and set(s["method_options"]) == {"sigma0", "popsize", "seed", "after"}
    # a switch on CMA-ES's progress: recorded with the run's settings (so a resume with other values is refused)
    s = cli._train_settings(cli.build_parser().parse_args(
        ["--method", "cmaes+adam", "--switch-after", "10", "--switch-below", "1", "--switch-latest", "40",
         "--schedule-iters", "9"]))
    m = runs.make_method(s)
    assert (m.after, m.below, m.latest) == (10, 1.0, 40) and s["method_options"]["below"] == 1.0
    for bad in (["--switch-latest", "5"], ["--switch-below", "1", "--switch-latest", "5"]):  # without C; L < N
        with pytest.raises(runs.RunError, match="latest"):
            runs.make_method(cli._train_settings(cli.build_parser().parse_args(
                ["--method", "cmaes+adam", "--schedule-iters", "9", *bad])))
    for method in ("adam", "cmaes"):
        with pytest.raises(runs.RunError, match="cmaes\\+adam only"):
            cli._train_settings(cli.build_parser().parse_args(["--method", method, "--switch-below", "1"]))


def test_init_fine_tunes_from_an_earlier_run(full_run: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    """--init starts from an earlier run's tuned gains; 'paper' stays the preset's, 'start' is added."""
    out = tmp_path / "fine"
    assert cli.main([*TINY, "--iters", "2", "--init", str(full_run), "--out", str(out)]) == 0
    full, d = _json(full_run / "gains.json"), _json(out / "gains.json")
    assert d["start"] == full["tuned"] and d["paper"] == full["paper"]
    assert d["settings"]["init"] == full["tuned"]
    first = _log(out / "log.jsonl")[0]
    for k in TUNED:  # the first iterate is the earlier run's result (through the logit map, in float32)
        assert first["gains"][k] == pytest.approx(full["tuned"][k], rel=1e-5)
    for data in ("train", "heldout"):  # same plants (same seeds): the earlier run's numbers, up to float32 rounding of
        # other programs (large for the paper's chaotic start-up: its J is ~1e5)
        assert d["costs"][data]["paper"]["cost"] == pytest.approx(full["costs"][data]["paper"]["cost"], rel=1e-3)
        assert d["costs"][data]["start"]["cost"] == pytest.approx(full["costs"][data]["tuned"]["cost"], rel=1e-4)
    assert first["cost"] == pytest.approx(full["costs"]["train"]["tuned"]["objective"], rel=1e-4)
    # the starting gains define the iterates: resuming without (or with other) --init is refused
    assert cli.main([*TINY, "--iters", "2", "--resume", "--out", str(out)]) == 2
    assert "init" in capsys.readouterr().err
    assert cli.main([*TINY, "--init", str(tmp_path / "missing"), "--out", str(tmp_path / "y")]) == 2
    assert "--init" in capsys.readouterr().err


def test_cmaes_with_rules_budget_and_resume_refusal(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--method cmaes on gains + the rule base + θ̂(0) under a wall-clock budget, end to end; the run
    records method, d, budget, wall and compile time; a resume with another method is refused."""
    out = tmp_path / "cma"
    args = [*TINY[:-3], "--tune", "lam,rules,theta0", "--quiet", "--method", "cmaes", "--popsize", "4",
            "--budget-s", "0.5", "--iters", "50", "--out", str(out)]
    assert cli.main(args) == 0
    d = _json(out / "gains.json")
    opt = d["optimisation"]
    assert opt["method"] == "cmaes" and opt["d"] == 2 + 14 + 14 and opt["budget_s"] == 0.5
    assert opt["stopped_by"] in ("budget", "patience") and 1 <= opt["iterations"] < 50
    assert opt["wall_s_iterations"] >= 0.5 or opt["stopped_by"] == "patience"
    assert opt["compile_s"] > 0
    assert math.isfinite(d["costs"]["heldout"]["tuned"]["cost"])
    assert set(d["tuned"]["rules"]) == {"centres", "widths"} and len(d["tuned"]["theta0"]) == 2
    c = d["tuned"]["rules"]["centres"][0][0]
    assert all(b > a for a, b in zip(c, c[1:], strict=False))  # ordered centres
    assert d["settings"]["method"] == "cmaes" and d["settings"]["bounds"]["theta0"] is None
    # resuming with another method is refused, naming the setting
    capsys.readouterr()
    assert cli.main([*args[:-6], "--method", "random", "--budget-s", "0.5", "--iters", "50", "--out", str(out),
                     "--resume"]) == 2
    assert "\n  method: checkpoint 'cmaes', now 'random'" in capsys.readouterr().err


@pytest.mark.parametrize("controller", [pytest.param("backstepping", marks=pytest.mark.slow), "pid"])  # 90 s vs 27 s
def test_controller_option_tunes_that_controller(tmp_path: Path, controller: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """--controller selects the controller; --tune defaults to its own names (tune.default_names), the run
    writes them and the held-out cost into gains.json, a name it lacks is refused, and resuming under another
    controller is refused by name."""
    out = tmp_path / controller
    args = ["--method", "cmaes", "--popsize", "4", "--horizon", "0.2", "--dt", "5e-4", "--batch", "2",
            "--eval-horizon", "0.2", "--eval-batch", "2", "--iters", "2", "-q", "--controller", controller]
    assert cli.main([*args, "--out", str(out)]) == 0
    doc = _json(out / "gains.json")
    from jaxdsc import tune

    assert doc["controller"] == controller and doc["tuned_names"] == list(tune.default_names(controller))
    assert np.isfinite(doc["costs"]["heldout"]["tuned"]["cost"])
    capsys.readouterr()
    assert cli.main([*args, "--tune", "tau", "--out", str(tmp_path / "bad")]) == 2
    assert "has no tunable ['tau']" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()  # a refused run leaves no folder behind
    assert cli.main([*args[:-2], "--iters", "3", "--resume", "--out", str(out)]) == 2
    assert "controller" in capsys.readouterr().err


def test_third_order_preset_trains_on_its_own_uncertainty(tmp_path: Path) -> None:
    """--preset third_order samples its training and held-out plants from that preset's default study
    (montecarlo.preset_uncertainty; yue2017's study names leaves that third_order lacks) and records it in gains.json.
    (Not the default --tune: third_order's K3 = 125 lies outside K's tuning bounds, and that is refused.)"""
    out = tmp_path / "t3"
    args = ["--preset", "third_order", "--method", "cmaes", "--popsize", "4", "--horizon", "0.2", "--dt", "5e-4",
            "--batch", "2", "--eval-horizon", "0.2", "--eval-batch", "2", "--iters", "2", "-q", "--tune", "lam,tau,rules"]
    assert cli.main([*args, "--out", str(out)]) == 0
    doc = _json(out / "gains.json")
    from jaxdsc import montecarlo

    assert doc["preset"] == "third_order"
    assert doc["settings"]["uncertainty"] == montecarlo.third_order_uncertainty().to_dict()
    assert np.isfinite(doc["costs"]["heldout"]["tuned"]["cost"])


def test_a_second_writer_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One writer per --out: while the folder's lock is held, a run is refused before it writes."""
    from jaxdsc._io import lock_dir

    out = tmp_path / "busy"
    with lock_dir(out):
        assert cli.main([*TINY, "--iters", "2", "--out", str(out)]) == 2
    assert "in use by another run" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == [".lock"]


def test_init_messages_name_the_field(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--init reads its file with the one gains-file reader: a wrong shape, a non-finite value and an
    empty design are refused, naming the field, before anything is simulated."""
    g = tmp_path / "gains.json"
    for tuned, says in (({"lam": [1.0, 2.0, 3.0]}, "gains.lam has shape (3,), expected (2,)"),
                        ({"lam": [float("nan"), 2.0]}, "'lam' holds a non-finite value"),
                        ({}, "holds no gain field")):
        g.write_text(json.dumps({"tuned": tuned}))
        assert cli.main([*TINY, "--init", str(g), "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err
        assert says in err and "--init" in err, err
    assert not (tmp_path / "x" / "checkpoint.pkl").exists()


def test_corners_option_puts_the_first_training_plants_at_the_initial_states_corners(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--corners: recorded in the settings (a resume with another value is refused, TRAIN_KEYS), the
    training batch's first 4 plants start at the corners of x0's box; fewer than 4 plants are refused."""
    assert cli._train_settings(cli.build_parser().parse_args(["--corners"]))["corners"] is True
    assert "corners" not in cli._train_settings(cli.build_parser().parse_args([])) and "corners" in runs.TRAIN_KEYS
    sc = jaxdsc.presets.yue2017(t_final=0.2, dt=1e-3)
    batch = runs.sample_plants(sc, 6, 3, "training batch", corners=True, preset="yue2017")
    np.testing.assert_allclose(np.asarray(batch.x0)[:4], montecarlo.corners(sc, montecarlo.default_uncertainty()))
    plain = runs.sample_plants(sc, 6, 3, "t", preset="yue2017")
    np.testing.assert_array_equal(np.asarray(batch.x0)[4:], np.asarray(plain.x0)[4:])
    assert cli.main([*TINY, "--iters", "1", "--corners", "--out", str(tmp_path / "c")]) == 2
    assert "training batch: with_corners: the batch needs at least 4 loops" in capsys.readouterr().err


class _Traced(BaseException):
    """Raised by the stand-in for sim._advance the first time it is traced, carrying the stack."""


def _path_to_advance(monkeypatch: pytest.MonkeyPatch, argv: list[str]) -> list[str]:
    """The functions of jaxdsc/ and tuning/ from the command's ``main`` to ``sim._advance``, in call
    order, when the command first traces the step (the run stops there, before anything compiles).
    Where the step is traced in a worker thread, the calling thread's frames at the hand-over to the pool
    (``ThreadPoolExecutor.submit`` from ``sim.map_threads``) come first, then the worker's.  JAX's, the
    standard library's and this test's frames are left out, and so are comprehensions' (Python 3.12 inlines them)."""
    handed: list[traceback.FrameSummary] = []
    submit = concurrent.futures.ThreadPoolExecutor.submit

    def recording_submit(pool, *a, **k):  # noqa: ANN001, ANN002, ANN003, ANN202
        stack = traceback.extract_stack()
        if not handed and any(f.name == "map_threads" for f in stack):
            handed[:] = stack
        return submit(pool, *a, **k)

    def advance(*a, **k):  # noqa: ANN002, ANN003, ANN202
        raise _Traced(traceback.extract_stack())

    def ours(frames: list[traceback.FrameSummary]) -> list[str]:
        return [f"{Path(f.filename).stem}.{f.name}" for f in frames
                if f.name not in ("<listcomp>", "<dictcomp>", "<setcomp>", "<genexpr>")
                and any(Path(f.filename).resolve().is_relative_to(ROOT / d) for d in ("jaxdsc", "tuning"))]

    monkeypatch.setattr(concurrent.futures.ThreadPoolExecutor, "submit", recording_submit)
    monkeypatch.setattr(sim, "_advance", advance)
    with pytest.raises(_Traced) as e:
        cli.main(argv)
    path = ours(e.value.args[0])
    if "optimize_gains.main" not in path:  # traced in a worker thread
        path = ours(handed) + path
    assert "optimize_gains.main" in path, path
    return path[path.index("optimize_gains.main"):] + ["sim._advance"]


@pytest.mark.parametrize("method, most", [("adam", 18), ("cmaes", 17)])
def test_call_depth_from_the_command_to_the_step(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                 method: str, most: int) -> None:
    """The Python function boundaries from ``main`` to the RK4 step when tuning, measured (docs/architecture.md,
    "From a flag to the RK4 step"): not more than today's (issue #14 asks for 6)."""
    # a horizon of its own: the first trace of the step must happen in this test, not hit another test's cache
    argv = ["--method", method, "--horizon", "0.17", "--dt", "1e-3", "--batch", "4", "--tune", "lam,tau",
            "--iters", "1", "--quiet", "--out", str(tmp_path / method)]
    path = _path_to_advance(monkeypatch, argv)
    assert path[0] == "optimize_gains.main" and "tune.optimize" in path and "adjoint.run" in path, path
    assert len(path) - 1 <= most, " -> ".join(path)
