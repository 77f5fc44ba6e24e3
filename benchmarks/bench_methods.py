"""Gradient vs derivative-free tuning at equal wall time, along the design-space ladder (issue #13).

Every run tunes one rung of ``tune.LADDER`` (d = 10, 17, 45, 125 tuned scalars on yue2017) with
one method (``tune.make_method``: adam, lbfgs, cmaes, random, cmaes+adam; also cmaes+lbfgs, built here)
and one hyper-parameter (Adam's lr, also cmaes+adam's, CMA-ES's sigma0, the (1+1)-ES scale, L-BFGS's
max_step), on one training draw (``--batch`` perturbed plants of seed ``draw``, ``--horizon`` s at ``--dt``;
CMA-ES and the ES are also seeded with the draw, or with draw + 1000 k for optimiser seed k of ``--opt-seeds``;
cmaes+adam and cmaes+lbfgs switch after ``--switch`` generations), for
``--budget`` seconds of wall time in iterations (compilation excluded and recorded apart:
``tune.optimize(..., budget_s=)``).  The best design is then evaluated on two independent held-out
samples (``--heldout-n`` plants each, seeds 1000 and 2000 unless ``--heldout-seeds``, 50 s at the default step, default
cost): mean cost, RMS z1 ÷ the paper gains' RMS z1 on the same plants, share with max|v| <= 25,
p99 of max|v|.

Each run is its own process pinned to one core (``taskset -c``), ``--jobs`` of them at a time;
rows go to ``benchmarks/methods_runs.jsonl`` as they finish, and a rerun skips the runs already
there (resumable).  ``report`` renders RESULTS.md's "methods" section and the figure
``docs/figures/methods.png`` (best training cost vs wall time, median and IQR over draws).
``rescore --dt DT`` scores the stored designs on their training plants at another step; ``gap`` scores
them on a fresh sample at the training horizon beside the 50-s held-out cost; ``large --n N`` scores them on two
more held-out samples of N plants (default 256) and tabulates each variant against CMA-ES per draw; ``pair``
replays two stored runs as two Adam chains sharing one batch (an emulation, with the batch's cost
measured).

    python benchmarks/bench_methods.py run --rungs d10,d125 --methods adam,cmaes --grid \\
        "adam:0.03,0.1,0.3;cmaes:0.2,0.5,1.0" --draws 0 --budget 60
    python benchmarks/bench_methods.py report
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _args import int_list

HERE = Path(__file__).resolve().parent
RUNS = HERE / "methods_runs.jsonl"
PAPER_CACHE = HERE / "methods_paper.json"  # the paper gains' held-out metrics, per (n, seed)
FIG = HERE.parent / "docs" / "figures" / "methods.png"
SECTION = "methods"  # RESULTS.md's section; ``--tag T``: runs, section and figure of a separate comparison
HELDOUT_SEEDS = (1000, 2000)
HYPER = {"adam": "lr", "lbfgs": "max_step", "cmaes": "sigma0", "random": "scale", "cmaes+adam": "lr",
         "cmaes+lbfgs": "max_step"}
LADDER_D = {"d10": 10, "d17": 17, "d45": 45, "d125": 125}  # d of each rung on yue2017
CUTS = (60.0, 120.0, 300.0)  # earlier budgets the S table also reads off a longer run
S_TARGETS = (1, 3, 10)  # issue #13: S(10) >= 1, S(50) >= 3, S(150) >= 10
HELDOUT_TARGET = 0.8  # issue #13: the gradient's held-out mean cost <= 0.8x CMA-ES's at d ~ 150
STOCHASTIC = ("cmaes", "random", "cmaes+adam", "cmaes+lbfgs")  # seeded methods (--opt-seeds; Adam and L-BFGS are not)
GRADIENT = ("adam", "lbfgs", "cmaes+adam", "cmaes+lbfgs")  # the methods that take gradient steps (objective, S's numerator)
ADAM = ("adam", "cmaes+adam")  # the methods that take --window, --smooth and --reject (tune.Gradient's options)
SWITCHED = ("cmaes+adam", "cmaes+lbfgs")  # CMA-ES for --switch generations, then the gradient method (tune.Switch)
DEFAULT_HYPER = {"adam": 0.1, "lbfgs": 1.0, "cmaes": 0.5, "random": 0.5, "cmaes+adam": 1.0, "cmaes+lbfgs": 1.0}


def key(spec: dict) -> str:
    k = "|".join(str(spec[k]) for k in ("rung", "method", "hyper", "draw", "budget", "batch", "horizon", "dt",
                                         "heldout_n", "objective"))
    return (k + (f"|w{spec['window']}" if spec.get("window") else "")
            + (f"|s{spec['smooth'][0]:g},{spec['smooth'][1]:g}" if spec.get("smooth") else "")
            + (f"|r{spec['reject']:g}" if spec.get("reject") else "")
            + (f"|n{spec['schedule']}" if spec.get("schedule") else "")
            + (f"|k{spec['curriculum'][0]:g},{spec['curriculum'][1]}" if spec.get("curriculum") else "")
            + (f"|h{','.join(map(str, spec['heldout_seeds']))}" if spec.get("heldout_seeds") else "")
            + (f"|g{spec['grad_dt']:g}" if spec.get("grad_dt") else "")
            + (f"|x{spec['switch']}" if spec.get("switch") else "")
            + (f"|b{spec['switch_below']:g},{spec.get('switch_latest')}" if spec.get("switch_below") else "")
            + (f"|m{spec['v_limit']:g}" if spec.get("v_limit") else "")
            + (f"|f{spec['first_batch']}" if spec.get("first_batch") else "")
            + ("|c" if spec.get("corners") else "")  # (stored keys of the removed corners "startup": "|cs[W]")
            + (f"|o{spec['opt_seed']}" if spec.get("opt_seed") else ""))


def use_tag(tag: str | None) -> None:
    """Point the runs file, the RESULTS.md section and the figure at comparison ``tag`` (None: the
    first one): ``methods_runs_TAG.jsonl``, section ``methods-TAG``, ``docs/figures/methods-TAG.png``."""
    global RUNS, FIG, SECTION
    if tag:
        RUNS, FIG, SECTION = (HERE / f"methods_runs_{tag}.jsonl", FIG.with_name(f"methods-{tag}.png"),
                              f"methods-{tag}")


def switch_point(r: dict) -> int | None:
    """The generation at which a stored switched run handed over (None: it never did): recorded since
    ``--switch-below``; the fixed ``switch`` for older runs."""
    return r["switched_at"] if "switched_at" in r else r.get("switch")


def read_jsonl(path: Path) -> list[dict]:
    """The rows of a JSON-lines file (none if it does not exist)."""
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.exists() else []


def seed_pair(text: str, flag: str) -> list[int]:
    """Two different integer seeds from ``A,B`` (SystemExit naming ``flag`` otherwise)."""
    seeds = int_list(text)
    if len(seeds) != 2 or seeds[0] == seeds[1]:
        raise SystemExit(f"{flag} takes two different seeds A,B, integers (got {text!r})")
    return seeds


def done_keys(path: Path | None = None) -> set[str]:
    return {r["key"] for r in read_jsonl(path or RUNS)}


# ----------------------------------------------------------------------------------------------
# one run (in its own process)
# ----------------------------------------------------------------------------------------------


def plants(sc, n: int, seed: int, corners: bool | str | None = None):  # noqa: ANN001, ANN201
    """``n`` perturbed copies of ``sc`` (the default uncertainty) drawn with ``seed``: a training draw or a held-out
    sample; ``corners`` True: the first four at the corners of the initial state's box (runs.sample_plants)."""
    from jaxdsc import runs

    return runs.sample_plants(sc, n, seed, "plants", corners is True, preset="yue2017")


def training_weights(spec: dict):  # noqa: ANN201
    """The training cost's weights of a run: the defaults, with M = ``v_limit`` when the run has a margin.  Runs
    with corners "startup" ("methods-h10cs", "-h10cs8") priced a start-up term that was removed from the library
    after them; revision b4c6910 has it."""
    from jaxdsc import tune

    if spec.get("corners") == "startup":
        raise SystemExit("runs with --corners startup need revision b4c6910 (tune.CostWeights.startup, since removed)")
    return tune.CostWeights(**({"v_limit": spec["v_limit"]} if spec.get("v_limit") else {}))


def best_design(r: dict) -> dict:
    """A stored run's best design as the tuner's arrays."""
    import jax.numpy as jnp

    return {k: jnp.asarray(v, jnp.float32) for k, v in r["best_u"].items()}


def one_thread_flags() -> str:
    """XLA_FLAGS for a timed process pinned to one core (the caller's flags kept)."""
    return os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false"


def heldout_metrics(space, u, sc, n: int, seed: int, paper_rms: np.ndarray | None) -> dict:  # noqa: ANN001
    from jaxdsc import tune

    w = tune.CostWeights()
    batch = space.explicit(plants(sc, n, seed))
    _, aux = tune.batch_cost(space, exact=True)(u, batch, w)  # the evaluation cost (exact peak)
    j, rms, vmax = (np.asarray(aux[k], np.float64) for k in ("cost", "rms_z1", "max_v"))
    div = np.asarray(aux["diverged"])
    out = {"cost": float(np.mean(j)), "rms_z1": float(np.mean(rms)), "share_v25": float(np.mean((vmax <= 25) & ~div)),
           "p99_max_v": float(np.percentile(np.where(div, np.inf, vmax), 99)), "diverged": int(div.sum())}
    if paper_rms is not None:
        out["rms_vs_paper"] = float(np.mean(rms) / np.mean(paper_rms))
    return out, rms


def paper_rms(ev, n: int, seed: int) -> np.ndarray:  # noqa: ANN001
    """Per-plant RMS z1 of the paper's gains on a held-out sample (cached in PAPER_CACHE)."""
    from jaxdsc import tune
    from jaxdsc._io import atomic_write_text

    cache = json.loads(PAPER_CACHE.read_text()) if PAPER_CACHE.exists() else {}
    k = f"{n}|{seed}"
    if k not in cache:
        m, rms = heldout_metrics(tune.GainSpace(names=()), {}, ev, n, seed, None)
        cache = json.loads(PAPER_CACHE.read_text()) if PAPER_CACHE.exists() else {}
        cache[k] = dict(m, rms_each=rms.tolist())
        atomic_write_text(PAPER_CACHE, json.dumps(cache) + "\n")
    return np.asarray(cache[k]["rms_each"])


def optimiser_seed(spec: dict) -> int:
    """The seed of a stochastic method's run: its draw for optimiser seed 0 (every run before
    ``--opt-seeds``), draw + 1000 k for optimiser seed k (draws are < 1000)."""
    return spec["draw"] + 1000 * spec.get("opt_seed", 0)


def spec_problem(spec: dict):  # noqa: ANN201
    """(gain space, training batch) of a run."""
    from jaxdsc import presets, scenario, tune

    sc = scenario.as_float(presets.yue2017(dt=spec["dt"], t_final=spec["horizon"]))
    return tune.GainSpace.ladder(spec["rung"]), plants(sc, spec["batch"], spec["draw"], spec.get("corners"))


def spec_method(spec: dict):  # noqa: ANN201
    """The tune method object of a run."""
    from jaxdsc import tune

    kw = {HYPER[spec["method"]]: spec["hyper"]}
    if spec["method"] in STOCHASTIC:
        kw["seed"] = optimiser_seed(spec)
    if spec.get("switch"):
        kw["after"] = spec["switch"]
    if spec.get("switch_below"):
        kw["below"], kw["latest"] = spec["switch_below"], spec.get("switch_latest")
    if spec.get("first_batch"):
        kw["first_batch"] = spec["first_batch"]
    if spec["method"] in GRADIENT:
        kw["objective"] = spec["objective"]
    if spec.get("window"):
        kw["horizon"] = spec["window"]
    if spec.get("smooth"):
        kw["smooth_vdot"], kw["smooth_chat"] = spec["smooth"]
    if spec.get("reject"):
        kw["reject"] = spec["reject"]
    if spec.get("schedule"):
        kw["iters"] = spec["schedule"]  # the learning-rate schedule's length (tune.make_optimizer; default 100)
    if spec["method"] == "cmaes+lbfgs":  # a benchmark-only variant (measured, not kept in the library)
        sw = {k: kw.pop(k) for k in ("after", "first_batch", "below", "latest") if k in kw}
        return tune.Switch(tune.CMAES(seed=kw.pop("seed")), tune.LBFGS(**kw), **sw)
    if spec.get("curriculum"):  # a horizon curriculum (benchmark only): Adam over the first W s for K iterations,
        w_s, k = spec["curriculum"]  # then over the whole horizon, from the best design so far, with a fresh state
        first = tune.make_method("cmaes+adam", **kw, horizon=w_s)
        adam = {n: v for n, v in kw.items() if n not in ("seed", "after")}
        return tune.Switch(first, tune.make_method("adam", **adam), first.after + k)
    return tune.make_method(spec["method"], **kw)


def run_one(spec: dict) -> dict:
    from jaxdsc import presets, scenario, tune

    space, train = spec_problem(spec)
    method = spec_method(spec)
    st = tune.optimize(space, train, training_weights(spec), iters=10**9, patience=10**9, method=method,
                       budget_s=spec["budget"])
    switched = next((i for i, r in enumerate(st.history) if r.get("phase") == 1.0), None)
    start = (st.it if switched is None else switched) if spec.get("first_batch") else 0  # before: the first plants'
    row = {"key": key(spec), **spec, "d": space.size(st.u), "iters": st.it, "compile_s": st.compile_s,
           **({"switched_at": switched} if spec["method"] in SWITCHED else {}),
           **({"exact_fallbacks": int(sum(r.get("exact_fallback", 0) for r in st.history))}
              if any("exact_fallback" in r for r in st.history) else {}),
           "wall_s": st.wall_s, "sims": st.sims, "best_cost": st.best_cost,
           "curve": [[round(r["wall_s"], 3), r["best_cost"]] for r in st.history[start:]],
           "cost_trace": [r["cost"] for r in st.history]}
    # held-out: two independent samples at the default step over the full horizon
    ev = scenario.as_float(presets.yue2017())
    t0 = time.perf_counter()
    row["heldout"] = {}
    for seed in spec.get("heldout_seeds", HELDOUT_SEEDS):
        m, _ = heldout_metrics(space, st.best_u, ev, spec["heldout_n"], seed, paper_rms(ev, spec["heldout_n"], seed))
        row["heldout"][str(seed)] = m
    row["heldout_wall_s"] = time.perf_counter() - t0
    row["heldout_cost"] = "exact"  # the evaluation cost prices the exact peak (rows without this key: smooth)
    row["best_u"] = {k: np.asarray(v).tolist() for k, v in st.best_u.items()}
    return row


# ----------------------------------------------------------------------------------------------
# the driver
# ----------------------------------------------------------------------------------------------


def parse_grid(text: str) -> dict[str, list[float]]:
    out = {}
    for part in filter(None, text.split(";")):
        m, vals = part.split(":")
        out[m.strip()] = [float(v) for v in vals.split(",")]
    return out


def specs(args: argparse.Namespace) -> list[dict]:
    grid = parse_grid(args.grid)
    smooth = [float(x) for x in args.smooth.split(",")] if args.smooth else None
    seeds = seed_pair(args.heldout_seeds, "--heldout-seeds")
    curriculum = None
    if args.curriculum:
        w_s, _, k = args.curriculum.partition(",")
        try:
            curriculum = [float(w_s), int(k)]
        except ValueError:
            curriculum = None
        if curriculum is None or not (0 < curriculum[0] < args.horizon and curriculum[1] >= 1):
            raise SystemExit(f"--curriculum takes W,K with 0 < W < --horizon {args.horizon:g} s and K >= 1 "
                             f"(got {args.curriculum!r})")
        if args.window or args.first_batch or "cmaes+adam" not in args.methods.split(","):
            raise SystemExit("--curriculum applies to cmaes+adam alone, without --window or --first-batch")
    if args.switch_below is not None and not 0 < args.switch_below < math.inf:
        raise SystemExit(f"--switch-below must be a finite cost > 0 (got {args.switch_below})")
    if args.switch_latest is not None and (args.switch_below is None or args.switch_latest < args.switch):
        raise SystemExit(f"--switch-latest needs --switch-below and must be >= --switch {args.switch} "
                         f"(got {args.switch_latest})")
    if args.switch_below is not None and (args.curriculum or not set(SWITCHED) & set(args.methods.split(","))
                                          or (args.first_batch and args.switch_latest is None)):
        raise SystemExit("--switch-below applies to cmaes+adam and cmaes+lbfgs, without --curriculum, and with "
                         "--first-batch only beside --switch-latest (a run that never switches has no whole-batch cost)")
    if args.schedule_iters is not None and args.schedule_iters < 1:
        raise SystemExit(f"--schedule-iters must be >= 1 (got {args.schedule_iters})")
    draws = int_list(args.draws)
    if not draws:
        raise SystemExit(f"--draws takes integers A,B,... (got {args.draws!r})")
    opt_seeds = int_list(args.opt_seeds)
    if not opt_seeds or min(opt_seeds) < 0 or len(set(opt_seeds)) < len(opt_seeds):
        raise SystemExit(f"--opt-seeds takes different integers >= 0 (got {args.opt_seeds!r})")
    if max(opt_seeds) > 0 and not 0 <= min(draws) <= max(draws) < 1000:
        raise SystemExit(f"with --opt-seeds the draws must lie in 0..999, so that seeds draw + 1000 k do not collide "
                         f"(got --draws {args.draws})")
    out = []
    for rung, method, draw in itertools.product(args.rungs.split(","), args.methods.split(","), draws):
        # Adam and L-BFGS from one start on one batch are deterministic: one run per draw, as seed 0
        for k in opt_seeds if method in STOCHASTIC else [0]:
            for h in grid.get(method, [DEFAULT_HYPER[method]]):
                out.append({"rung": rung, "method": method, "hyper": h, "draw": draw, "budget": args.budget,
                            "batch": args.batch, "horizon": args.horizon, "dt": args.dt, "heldout_n": args.heldout_n,
                            "objective": args.objective,
                            **({"window": args.window} if args.window and method in ADAM else {}),
                            **({"smooth": smooth} if smooth and method in ADAM else {}),
                            **({"reject": args.reject} if args.reject and method in ADAM else {}),
                            **({"schedule": args.schedule_iters} if args.schedule_iters and method in ADAM else {}),
                            **({"heldout_seeds": seeds} if seeds != list(HELDOUT_SEEDS) else {}),
                            **({"curriculum": curriculum} if curriculum and method == "cmaes+adam" else {}),
                            **({"switch": args.switch} if method in SWITCHED else {}),
                            **({"switch_below": args.switch_below, "switch_latest": args.switch_latest}
                               if args.switch_below and method in SWITCHED else {}),
                            **({"v_limit": args.v_limit} if args.v_limit else {}),
                            **({"first_batch": args.first_batch} if args.first_batch and method in SWITCHED else {}),
                            **({"corners": True} if args.corners else {}),
                            **({"opt_seed": k} if k else {})})
    return out


def cmd_run(args: argparse.Namespace) -> None:
    todo = [s for s in specs(args) if key(s) not in done_keys()]
    rows = load()
    stored = {tuple(int(k) for k in r["heldout"]) for r in rows}
    if todo and any(r.get("corners") == "startup" for r in rows):
        raise SystemExit(f"{RUNS} holds runs with --corners startup, an option removed since revision b4c6910: "
                         "rerun them there, or give new runs their own --tag")
    if todo and stored - {tuple(todo[0].get("heldout_seeds", HELDOUT_SEEDS))}:
        raise SystemExit(f"{RUNS} holds runs scored on held-out seeds {sorted(stored)}: give this comparison its own --tag")
    print(f"{len(todo)} run(s) to do", flush=True)
    cores = [int(c) for c in args.cores.split(",")][: args.jobs]
    running: dict[int, tuple[subprocess.Popen, dict]] = {}
    env = dict(os.environ, XLA_FLAGS=one_thread_flags())
    while todo or running:
        for core in cores:
            if core not in running and todo:
                spec = todo.pop(0)
                p = subprocess.Popen(["taskset", "-c", str(core), sys.executable, __file__, "job", json.dumps(spec)],
                                     stdout=subprocess.PIPE, env=env, text=True)
                running[core] = (p, spec)
        time.sleep(1.0)
        for core, (p, spec) in list(running.items()):
            if p.poll() is None:
                continue
            del running[core]
            out = p.stdout.read()
            if p.returncode != 0:
                print(f"FAILED ({p.returncode}): {spec}", flush=True)
                continue
            row = json.loads(out.strip().splitlines()[-1])
            with open(RUNS, "a") as f:  # one line per finished run; a rerun skips it
                f.write(json.dumps(row) + "\n")
            h = row["heldout"]
            print(f"{spec['rung']} {spec['method']}({spec['hyper']}) draw {spec['draw']}: d={row['d']} "
                  f"{row['iters']} it, best {row['best_cost']:.4g}, compile {row['compile_s']:.0f} s, "
                  f"held-out {[round(v['cost'], 3) for v in h.values()]}", flush=True)


def cmd_job(spec_json: str) -> None:
    print(json.dumps(run_one(json.loads(spec_json))))


def cmd_reeval(args: argparse.Namespace) -> None:
    """Score every stored run's best design again on the same held-out samples with today's evaluation
    cost (the exact peak; rows written before it priced the smooth one), keeping the earlier figures under
    "heldout_smooth".  The file is rewritten atomically after each row, so an interrupted pass resumes."""

    from jaxdsc import presets, scenario, tune
    from jaxdsc._io import atomic_write_text

    sys.path.insert(0, str(HERE))
    from _results import machine

    rows = load()
    ev = scenario.as_float(presets.yue2017())
    on = machine().split(" · devices")[0]  # date, CPU, cores
    for i, r in enumerate(rows):
        if r.get("heldout_cost") == "exact":
            continue
        space = tune.GainSpace.ladder(r["rung"])
        u = best_design(r)
        t0 = time.perf_counter()
        new = {str(seed): heldout_metrics(space, u, ev, r["heldout_n"], seed, paper_rms(ev, r["heldout_n"], seed))[0]
               for seed in r.get("heldout_seeds", HELDOUT_SEEDS)}
        rows[i] = dict(r, heldout=new, heldout_smooth=r["heldout"], heldout_cost="exact", rescored_on=on)
        atomic_write_text(RUNS, "".join(json.dumps(x) + "\n" for x in rows))
        print(f"{i + 1}/{len(rows)} {r['key']}: held-out {[round(v['cost'], 4) for v in r['heldout'].values()]} -> "
              f"{[round(v['cost'], 4) for v in new.values()]} ({time.perf_counter() - t0:.0f} s)", flush=True)


def cmd_large(args: argparse.Namespace) -> None:
    """Score each stored run's best design on two more held-out samples of ``args.n`` plants (the issue's
    protocol asks 256; the runs were scored on 64), seeds ``args.seeds``, and print per draw each method's
    mean held-out cost and the ratio of every gradient method to CMA-ES (with several optimiser seeds per draw,
    the report's seed table on these samples: :func:`large_seed_tables`).  Scores are appended to
    ``methods_large_TAG.jsonl`` one design at a time, so a rerun resumes; ``--part i/k`` scores every k-th
    design from the i-th, so that k processes (each pinned to a core with ``taskset``) split the work; the
    table is printed by a call without ``--part``."""

    from jaxdsc import presets, scenario, tune

    out = RUNS.with_name(RUNS.name.replace("methods_runs", "methods_large"))
    seeds = seed_pair(args.seeds, "--seeds")
    try:
        i_part, k_part = (int(x) for x in args.part.split("/"))
    except ValueError:
        i_part, k_part = 0, 0
    if args.n < 1 or not 0 <= i_part < k_part:
        raise SystemExit(f"--n >= 1 and --part I/K with integers 0 <= I < K (got {args.n}, {args.part!r})")
    rows = [r for r in load() if not args.methods or r["method"] in args.methods.split(",")]
    if {str(x) for x in seeds} & {k for r in rows for k in r["heldout"]}:
        raise SystemExit(f"--seeds {args.seeds}: the runs were scored on these held-out samples already")
    if len({(r["rung"], r["budget"]) for r in rows}) != 1 or len({r["hyper"] for r in rows if r["method"] == "cmaes"}) != 1:
        raise SystemExit("large compares the variants of one rung and budget with one CMA-ES setting (use --methods or a --tag)")
    variants = [(r["draw"], label(r), r["hyper"], r.get("opt_seed", 0)) for r in rows]
    if len(set(variants)) < len(variants):
        raise SystemExit(f"{RUNS} holds several runs of one variant on one draw with one optimiser seed: large "
                         "compares one run per draw and seed")
    done = {(r["key"], r["n"], tuple(r["seeds"])) for r in read_jsonl(out)}
    ev = scenario.as_float(presets.yue2017())
    for r in rows[i_part::k_part]:
        if (r["key"], args.n, tuple(seeds)) in done:
            continue
        t0 = time.perf_counter()
        space = tune.GainSpace.ladder(r["rung"])
        h = {str(s): heldout_metrics(space, best_design(r), ev, args.n, s, None)[0] for s in seeds}
        with open(out, "a") as f:  # one line per design, written whole; a rerun skips it
            f.write(json.dumps({"key": r["key"], "n": args.n, "seeds": seeds, "heldout": h}) + "\n")
        print(f"{r['key']}: {[round(v['cost'], 4) for v in h.values()]} ({time.perf_counter() - t0:.0f} s)", flush=True)
    if k_part > 1:
        return
    scored = {r["key"]: r for r in read_jsonl(out) if r["n"] == args.n and r["seeds"] == seeds}
    if len({r.get("opt_seed", 0) for r in rows}) > 1:  # several optimiser seeds per draw: the report's seed table
        large_seed_tables(rows, scored, args.n)
        return
    many = len({(label(r), r["hyper"]) for r in rows}) > len({label(r) for r in rows})  # several values of one variant
    by = {}  # (draw, variant) -> mean held-out cost over the two samples; CMA-ES's row is "cmaes"
    for r in rows:
        if r["key"] in scored:
            lab = label(r) + (f" ({HYPER[r['method']]}={r['hyper']:g})" if many and r["method"] != "cmaes" else "")
            by[(r["draw"], lab)] = float(np.mean([v["cost"] for v in scored[r["key"]]["heldout"].values()]))
    labs = sorted({lab for _, lab in by}, key=lambda x: (x != "cmaes", x))
    draws = sorted({d for d, _ in by})
    print(f"\n| draw | {' | '.join(labs)} | " + " | ".join(f"{lab} ÷ cmaes" for lab in labs[1:]) + " |")
    print("|---" * (1 + 2 * len(labs) - 1) + "|")
    for d in draws:
        c = by.get((d, "cmaes"))
        vals = [by.get((d, lab)) for lab in labs]
        print(f"| {d} | " + " | ".join("—" if v is None else f"{v:.4f}" for v in vals) + " | "
              + " | ".join("—" if v is None or c is None else f"{v / c:.2f}" for v in vals[1:]) + " |")
    med = {lab: np.median([by[(d, lab)] for d in draws if (d, lab) in by]) for lab in labs}
    ratio = {lab: np.median([by[(d, lab)] / by[(d, "cmaes")] for d in draws if (d, lab) in by and (d, "cmaes") in by])
             for lab in labs[1:]}
    print("| median | " + " | ".join(f"{med[lab]:.4f}" for lab in labs) + " | "
          + " | ".join(f"{med[lab] / med['cmaes']:.2f} of the medians, {ratio[lab]:.2f} per draw" for lab in labs[1:])
          + " |")


def large_seed_tables(rows: list[dict], scored: dict[str, dict], n: int) -> None:
    """Print, for each gradient variant run with several optimiser seeds, the report's per-draw table and
    two-level bootstrap (:func:`seed_table`) for the hyper-parameter the report chose (:func:`chosen`), with
    every run's held-out cost taken from the ``n``-plant samples in ``scored``.  Runs not scored yet are left
    out (S too is then over the scored runs only) and counted."""
    def on_large(rs: list[dict]) -> list[dict]:
        return [dict(r, heldout=scored[r["key"]]["heldout"]) for r in rs if r["key"] in scored]

    print(f"{sum(r['key'] in scored for r in rows)} of {len(rows)} runs scored on the {n}-plant samples")
    ch = chosen(rows)
    c = on_large(next(rs for k, rs in ch.items() if k[2] == "cmaes"))
    for (_, _, lab), rs in sorted(ch.items()):
        if rs[0]["method"] in GRADIENT:
            print(f"\n{lab} ({HYPER[rs[0]['method']]}={rs[0]['hyper']:g}) against CMA-ES, held-out on the {n}-plant samples:\n")
            print("\n".join(seed_table(on_large(rs), c)))


def cmd_rescore(args: argparse.Namespace) -> None:
    """Print each stored run's best design scored on its own training plants at another RK4 step
    ``args.dt`` (the training objective, as the curves show it): whether a design tuned at a coarse step
    keeps its cost at the fine one."""

    from jaxdsc import presets, scenario, tune

    print(f"| d | method | draw | dt trained | best cost at it | at dt {args.dt:g} | iterations |\n|---|---|---|---|---|---|---|")
    for r in load():
        space = tune.GainSpace.ladder(r["rung"])
        sc = scenario.as_float(presets.yue2017(dt=args.dt, t_final=r["horizon"]))
        train = plants(sc, r["batch"], r["draw"], r.get("corners"))
        j = float(tune.batch_cost(space)(best_design(r), space.explicit(train), training_weights(r))[0])
        print(f"| {r['d']} | {label(r)} | {r['draw']} | {r['dt']:g} | {r['best_cost']:.4g} | {j:.4g} | {r['iters']} |",
              flush=True)


def pair_cost_ratio(rung: str, batch: int, horizon: float, dt: float, smooth: list[float], objective: str,
                    rounds: int = 5) -> float:
    """Measured: (the smoothed gradient + the exact forward cost of 2 × ``batch`` loops) ÷ (of ``batch``
    loops), one Adam iteration of two chains in one batch against one chain; median of ``rounds``."""
    import jax

    from jaxdsc import presets, scenario, tune

    space = tune.GainSpace.ladder(rung)
    sc = scenario.as_float(presets.yue2017(dt=dt, t_final=horizon))
    w = tune.CostWeights()
    calls = []
    for b in (batch, 2 * batch):
        train = space.explicit(plants(sc, b, 0))
        surrogate = train.with_config(smooth_vdot=smooth[0], smooth_chat=smooth[1])
        u = tune.start_point(space, jax.tree.map(lambda x: x[0], train))
        g = jax.jit(tune.batch_value_and_grad(space, objective=objective)).lower(u, surrogate, w).compile()
        f = jax.jit(tune.batch_cost(space)).lower(u, train, w).compile()
        calls.append(lambda g=g, f=f, u=u, s=surrogate, t=train: (g(u, s, w), f(u, t, w)))
        jax.block_until_ready(calls[-1]())
    times: list[list[float]] = [[], []]
    for _ in range(rounds):
        for i, c in enumerate(calls):
            t0 = time.perf_counter()
            jax.block_until_ready(c())
            times[i].append(time.perf_counter() - t0)
    return float(np.median(times[1]) / np.median(times[0]))


def cmd_pair(args: argparse.Namespace) -> None:
    """Two Adam chains in one batch, emulated from two stored runs that share their CMA-ES phase (the
    same draw and switch; e.g. two learning rates): at each Adam iteration the pair's best is the better
    of the two chains', and the iteration costs ``ratio`` × the longer of the two runs' iterations (a
    batch computes both gradients even when one chain rejects).  Prints S for each chain alone and for
    the pair, against the CMA-ES rows of the same rung and budget (the ratio is measured on ``--core``,
    as ``run`` measures)."""
    keys = args.chain
    if len(keys) != 2 or any("@" not in k for k in keys):
        raise SystemExit("give --chain LABEL@H twice")
    rows = [r for r in load() if r["rung"] == args.rung and r["budget"] == args.budget]
    chains = [{r["draw"]: r for r in rows if label(r) == k and r["hyper"] == float(h) and not r.get("opt_seed")}
              for k, h in (c.rsplit("@", 1) for c in keys)]
    if not chains[0] or not chains[1]:
        raise SystemExit(f"no stored {args.rung} runs of {args.budget:g} s with one of those labels and hyper-parameters")
    r0 = next(iter(chains[0].values()))
    cma = next((rs for k, rs in chosen(rows).items() if k[2] == "cmaes"), [])  # as the report picks it
    ratio = args.ratio
    if ratio is None:
        os.environ["XLA_FLAGS"] = one_thread_flags()
        os.sched_setaffinity(0, {args.core})
        ratio = pair_cost_ratio(r0["rung"], r0["batch"], r0["horizon"], r0["dt"], r0.get("smooth") or [0.0, 0.0],
                                r0["objective"])
    pairs = []
    for d in sorted(set(chains[0]) & set(chains[1])):
        a, b = chains[0][d], chains[1][d]
        sw = switch_point(a)
        if not sw or switch_point(b) != sw or a["cost_trace"][:sw] != b["cost_trace"][:sw]:
            raise SystemExit(f"draw {d}: the two runs do not share their CMA-ES phase")
        ta, tb = [p[0] for p in a["curve"]], [p[0] for p in b["curve"]]
        t, best = ta[sw - 1], min(a["cost_trace"][:sw])
        curve = [[ta[i], min(a["cost_trace"][: i + 1])] for i in range(sw)]
        for i in range(sw, min(len(ta), len(tb))):
            t += ratio * max(ta[i] - ta[i - 1], tb[i] - tb[i - 1])
            best = min(best, a["cost_trace"][i], b["cost_trace"][i])
            curve.append([t, best])
        pairs.append(dict(a, curve=[c for c in curve if c[0] <= a["budget"]]))
    print(f"pair iteration ÷ one chain's: {ratio:.3f}")
    for name, rs in ((keys[0], list(chains[0].values())), (keys[1], list(chains[1].values())), ("pair", pairs)):
        s, target = speedup(rs, cma)
        print(f"{name}: S = {s:.2f} (target {target:.3g}), final median {np.median([final(r) for r in rs]):.4g}, "
              f"per draw {[round(final(r), 4) for r in sorted(rs, key=lambda r: r['draw'])]}")


def cmd_gap(args: argparse.Namespace) -> None:
    """Where the held-out cost differs: the report's chosen runs, each best design scored with the evaluation
    cost (exact peak) on its own training plants and on a fresh sample (``args.n`` plants of seed
    ``args.seed``), both at the run's training horizon and step, beside the stored 50-s held-out cost (mean of
    the two samples).  A design that fits its training plants and not others shows as fresh > train; one that
    fits the training horizon and not the evaluation's shows as a ranking that changes from "fresh" to "50 s".
    Medians over draws per method, and their ratio to CMA-ES's (same rung, budget, batch and horizon)."""

    from jaxdsc import presets, scenario, tune

    w = tune.CostWeights()
    print(f"| d | method | plants × s | draw | train | fresh ({args.n} plants) | p99 max\\|v\\| fresh | held-out 50 s |\n"
          "|---|---|---|---|---|---|---|---|")
    med, fresh = {}, {}  # fresh: the fresh sample per (step, horizon), drawn once
    for (rung, budget, lab), rs in sorted(chosen(load()).items(), key=_order):
        if args.rung and rung != args.rung:
            continue
        space = tune.GainSpace.ladder(rung)
        cost = tune.batch_cost(space, exact=True)
        for r in sorted(rs, key=lambda r: r["draw"]):
            sc = scenario.as_float(presets.yue2017(dt=r["dt"], t_final=r["horizon"]))
            u = best_design(r)
            tr = cost(u, space.explicit(plants(sc, r["batch"], r["draw"], r.get("corners"))), w)[1]
            if (r["dt"], r["horizon"]) not in fresh:
                fresh[r["dt"], r["horizon"]] = plants(sc, args.n, args.seed)
            fr = cost(u, space.explicit(fresh[r["dt"], r["horizon"]]), w)[1]
            row = (float(np.mean(tr["cost"])), float(np.mean(fr["cost"])),
                   float(np.mean([h["cost"] for h in r["heldout"].values()])))
            med.setdefault((rung, budget, r["batch"], r["horizon"], lab), []).append(row)
            print(f"| {r['d']} | {lab} | {r['batch']} × {r['horizon']:g} | {r['draw']} | {row[0]:.4g} | {row[1]:.4g} "
                  f"| {np.percentile(np.where(fr['diverged'], np.inf, fr['max_v']), 99):.1f} | {row[2]:.4g} |", flush=True)
    print("\n| d | budget s | plants × s | method | draws | train | fresh | held-out 50 s | fresh ÷ CMA-ES's "
          "| 50 s ÷ CMA-ES's |\n|---|---|---|---|---|---|---|---|---|---|")
    for (rung, budget, b, h, lab), rows in med.items():
        m = np.median(np.asarray(rows), axis=0)
        ref = med.get((rung, budget, b, h, "cmaes"))
        c = np.median(np.asarray(ref), axis=0) if ref else np.full(3, np.nan)
        print(f"| {LADDER_D.get(rung, rung)} | {budget:g} | {b} × {h:g} | {lab} | {len(rows)} | {fmt(m[0])} | {fmt(m[1])} "
              f"| {fmt(m[2])} | {fmt(m[1] / c[1])} | {fmt(m[2] / c[2])} |")


def cmd_surrogate(args: argparse.Namespace) -> None:
    """At the design a stored `cmaes+adam` run handed to Adam: its first phase rerun to the switch (checked
    against the stored costs), then per training plant the exact and the surrogate cost and whether each
    one's gradient is finite, with its norm (where Adam stood still, the surrogate had failed)."""
    import jax

    from jaxdsc import tune

    r = next((r for r in load() if r["method"] == "cmaes+adam" and r["draw"] == args.draw
              and r.get("opt_seed", 0) == args.opt_seed), None)
    if r is None or switch_point(r) is None or not (r.get("smooth") or r.get("window")) or r.get("first_batch"):
        raise SystemExit(f"{RUNS.name} has no cmaes+adam run that switched, with a surrogate and without "
                         f"--first-batch, on draw {args.draw}, optimiser seed {args.opt_seed}")
    space, train = spec_problem(r)
    w, method = training_weights(r), spec_method(r)
    k = switch_point(r)
    st = tune.optimize(space, train, w, iters=k, patience=10**9, method=method.first)
    same = np.allclose([h["cost"] for h in st.history], r["cost_trace"][:k], rtol=1e-5)
    print(f"draw {args.draw}, seed {args.opt_seed}: best of {k} CMA-ES generations {st.best_cost:.4g} "
          f"({'the stored run' if same else 'NOT the stored run: rounding differs'})")
    print("| batch | plant | cost | gradient finite | gradient norm |\n|---|---|---|---|---|")
    per_sample = jax.jit(tune.per_sample_gradients, static_argnums=(0, 1))
    for name, batch in (("exact", train), ("surrogate", method.then.surrogate(train))):
        j, _, g = per_sample(space, None, st.best_u, space.explicit(batch), w)
        leaves = [np.asarray(x, np.float64) for x in jax.tree.leaves(g)]
        for b in range(len(j)):
            ok = all(np.all(np.isfinite(x[b])) for x in leaves)
            norm = np.sqrt(sum(np.sum(x[b] ** 2) for x in leaves)) if ok else np.nan
            print(f"| {name} | {b} | {float(j[b]):.4g} | {'yes' if ok else 'no'} | {norm:.3g} |")


MATCH = ("rung", "method", "objective", "budget", "batch", "horizon", "dt", "hyper", "draw")  # what `versus` pairs share


def versus_rows(a: list[dict], b: list[dict]) -> list[dict]:
    """Run-by-run comparison of two variants of a switched method (e.g. two switch rules): each run of
    ``a`` with the run of ``b`` on the same problem, draw and optimiser seed (:data:`MATCH`), their switch
    points, their best training costs at the same iteration count (the fewer of the two runs'; their
    paces may differ) and their held-out costs (the mean over the samples)."""
    def k(r: dict) -> tuple:
        return (*(r[f] for f in MATCH), r.get("opt_seed", 0), tuple(sorted(r["heldout"])))

    if any(r.get("first_batch") for r in a + b):
        raise SystemExit("versus compares costs on one batch: runs with --first-batch change it at the switch")
    other = {k(r): r for r in b if r["method"] in SWITCHED}
    if len(other) < sum(r["method"] in SWITCHED for r in b):
        raise SystemExit("the other tag holds two runs of one problem, draw and seed")
    out = []
    for r in sorted((r for r in a if r["method"] in SWITCHED and k(r) in other), key=k):
        o = other[k(r)]
        n = min(len(r["cost_trace"]), len(o["cost_trace"]))
        out.append({"draw": r["draw"], "opt_seed": r.get("opt_seed", 0), "iters": n,
                    "switched_at": (switch_point(r), switch_point(o)),
                    "best": (min(r["cost_trace"][:n]), min(o["cost_trace"][:n])),
                    "heldout": tuple(float(np.mean([h["cost"] for h in x["heldout"].values()])) for x in (r, o))})
    return out


def cmd_versus(args: argparse.Namespace) -> None:
    rows = versus_rows(load(), load(HERE / f"methods_runs_{args.other}.jsonl"))
    if not rows:
        raise SystemExit(f"no switched run of {RUNS.name} has a match (same {', '.join(MATCH)}, optimiser seed) "
                         f"in methods_runs_{args.other}.jsonl")
    print(f"| draw | seed | switch at: this · {args.other} | iterations | best training cost there: this · {args.other} "
          f"| held-out: this · {args.other} |\n|---|---|---|---|---|---|")
    for v in rows:
        print(f"| {v['draw']} | {v['opt_seed']} | {v['switched_at'][0]} · {v['switched_at'][1]} | {v['iters']} "
              f"| {v['best'][0]:.4g} · {v['best'][1]:.4g} | {v['heldout'][0]:.4g} · {v['heldout'][1]:.4g} |")
    lower = [sum(v[f][0] < v[f][1] for v in rows) for f in ("best", "heldout")]
    print(f"\nthis tag lower on {lower[0]} of {len(rows)} at equal iterations, {lower[1]} of {len(rows)} held-out")


# ----------------------------------------------------------------------------------------------
# report
# ----------------------------------------------------------------------------------------------


def load(path: Path | None = None) -> list[dict]:
    """The stored runs (SystemExit if they were scored on different held-out samples: one pair per runs file)."""
    path = path or RUNS
    rows = read_jsonl(path)
    seeds = {tuple(int(k) for k in r["heldout"]) for r in rows}
    if len(seeds) > 1:
        raise SystemExit(f"{path} mixes held-out samples {sorted(seeds)}: use one --tag per set of --heldout-seeds")
    return rows


def best_at(curve: list, t: float) -> float:
    """Best training cost reached by wall time t (inf before the first iteration ends)."""
    vals = [c for w, c in curve if w <= t]
    return min(vals) if vals else float("inf")


def final(r: dict) -> float:
    """Best training cost reached within the run's budget (an iteration that ends after it does not count)."""
    return best_at(r["curve"], r["budget"])


def cut(rs: list[dict], t: float) -> list[dict]:
    """The runs as if their budget had been ``t`` s (the curve up to it; deterministic iterates)."""
    return [dict(r, budget=t, curve=[c for c in r["curve"] if c[0] <= t]) for r in rs]


def time_to(curve: list, target: float) -> float:
    for w, c in curve:
        if c <= target:
            return w
    return float("inf")


def label(r: dict) -> str:
    """The method as a row label: gradient methods with their objective (tune.OBJECTIVES)."""
    if r["method"] not in GRADIENT:
        return r["method"]
    return (f"{r['method']}/{r['objective']}" + (f"/after {r['switch']}" if r.get("switch") else "")
            + (f"/until ≤ {r['switch_below']:g}" if r.get("switch_below") else "")
            + (f" (at most {r['switch_latest']})" if r.get("switch_latest") else "")
            + (f"/window {r['window']:g} s" if r.get("window") else "")
            + (f"/gradient dt {r['grad_dt']:g} s" if r.get("grad_dt") else "")
            + (f"/smooth {r['smooth'][0]:g},{r['smooth'][1]:g}" if r.get("smooth") else "")
            + (f"/reject {r['reject']:g}" if r.get("reject") else "")
            + (f"/schedule {r['schedule']}" if r.get("schedule") else "")
            + (f"/first {r['curriculum'][1]} over {r['curriculum'][0]:g} s" if r.get("curriculum") else "")
            + (f"/CMA-ES on {r['first_batch']} plants" if r.get("first_batch") else "")
            + ("/keep state" if r.get("keep_state") else "")
            + (f"/line search {','.join(f'{c:g}' for c in r['line_search'])}" if r.get("line_search") else ""))


def groups(rows: list[dict]) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = {}
    for r in rows:
        out.setdefault((r["rung"], r["budget"], label(r), r["hyper"]), []).append(r)
    return out


def chosen(rows: list[dict]) -> dict[tuple, list[dict]]:
    """Per (rung, budget, method): the hyper-parameter with the lowest training cost on the grid's draw
    (the smallest draw index every value was run on), with all its draws: the same selection rule
    for every method, and not biased by how many draws a value has."""
    by: dict[tuple, dict[float, list[dict]]] = {}
    for (rung, budget, method, h), rs in groups(rows).items():
        by.setdefault((rung, budget, method), {})[h] = rs
    out = {}
    for k, hs in by.items():
        draw = min(min(r["draw"] for r in rs) for rs in hs.values())
        on_grid = {h: [r for r in rs if r["draw"] == draw] for h, rs in hs.items()}
        best = min((h for h in on_grid if on_grid[h]),  # on the draw's lowest optimiser seed (0 where there is one)
                   key=lambda h: final(min(on_grid[h], key=lambda r: r.get("opt_seed", 0))))
        out[k] = hs[best]
    return out


def speedup(grad: list[dict], cma: list[dict]) -> tuple[float, float]:
    """S = (time CMA-ES needs to reach its own final median cost) ÷ (the gradient's time to reach it),
    on the median curves over draws; and the target.  The median time is the time by which half the runs
    have reached the target (the lower median: with an even number of runs the plain median of times would
    average the last run to reach it with the first that never does)."""
    target = float(np.median([final(r) for r in cma]))
    t_c = float(np.percentile([time_to(r["curve"], target) for r in cma], 50, method="lower"))
    t_g = float(np.percentile([time_to(r["curve"], target) for r in grad], 50, method="lower"))
    return (t_c / t_g if np.isfinite(t_g) and t_g > 0 else 0.0), target


def _order(item: tuple) -> tuple:
    k = item[0]
    return (LADDER_D.get(k[0], 0),) + tuple(k[1:])


def fmt(x: float) -> str:
    return "—" if x is None or not np.isfinite(x) else (f"{x:.3g}" if abs(x) < 1e4 else f"{x:.2e}")


def pooled_heldout(rs: list[dict]) -> float:
    """The median held-out cost over every sample of every run (both samples pooled)."""
    return float(np.median([h["cost"] for r in rs for h in r["heldout"].values()]))


def seed_bootstrap(g: list[dict], c: list[dict], n: int = 2000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Two-level bootstrap of S and of the pooled held-out ratio, gradient runs ``g`` against CMA-ES runs ``c``:
    resample the draws with replacement, then within each drawn draw each method's runs (its optimiser seeds)
    with replacement.  Returns the ``n`` resampled S and held-out ratios."""
    rng = np.random.default_rng(seed)
    by: dict[int, tuple[list, list]] = {}
    for i, rs in enumerate((c, g)):
        for r in rs:
            by.setdefault(r["draw"], ([], []))[i].append(r)
    draws = sorted(by)
    s_out, h_out = np.empty(n), np.empty(n)
    for k in range(n):
        cc, gg = [], []
        for d in rng.choice(draws, len(draws)):
            for rs, out in zip(by[d], (cc, gg), strict=True):
                out += [rs[i] for i in rng.integers(0, len(rs), len(rs))]
        s_out[k] = speedup(gg, cc)[0] if gg and cc else np.nan
        h_out[k] = pooled_heldout(gg) / pooled_heldout(cc) if gg and cc else np.nan
    return s_out, h_out


def seed_table(g: list[dict], c: list[dict]) -> list[str]:
    """The report's rows per draw for a variant run with several optimiser seeds, the bootstrap's 90 %
    intervals over all of them (lines of a markdown table, with its header), and a sentence with the share
    of the bootstrap's resamples that meet each of #13's thresholds (:data:`S_TARGETS`, a held-out ratio
    <= :data:`HELDOUT_TARGET`)."""
    lines = ["| draw | runs (gradient / CMA-ES) | S | held-out ratio grad/CMA-ES (pooled) |", "|---|---|---|---|"]
    for d in sorted({r["draw"] for r in g} & {r["draw"] for r in c}):
        gd, cd = [r for r in g if r["draw"] == d], [r for r in c if r["draw"] == d]
        lines.append(f"| {d} | {len(gd)} / {len(cd)} | {speedup(gd, cd)[0]:.2f} | "
                     f"{pooled_heldout(gd) / pooled_heldout(cd):.2f} |")
    bs, bh = seed_bootstrap(g, c)
    (s5, s95), (h5, h95) = np.nanpercentile(bs, [5, 95]), np.nanpercentile(bh, [5, 95])
    lines.append(f"| all, two-level bootstrap 90 % (draws, then runs within each; {len(bs)} resamples) | {len(g)} / {len(c)} | "
                 f"{speedup(g, c)[0]:.2f} ({s5:.2f}–{s95:.2f}) | {pooled_heldout(g) / pooled_heldout(c):.2f} "
                 f"({h5:.2f}–{h95:.2f}) |")
    shares = ", ".join(f"S ≥ {t:g} in {np.mean(bs >= t):.0%}" for t in S_TARGETS)
    lines += ["", f"Issue #13's thresholds in the bootstrap's resamples: {shares}; a held-out ratio ≤ {HELDOUT_TARGET:g} "
              f"in {np.mean(bh <= HELDOUT_TARGET):.0%}."]
    return lines


def seeds_sentence(rows: list[dict]) -> str:
    """The report's sentence on optimiser seeds ("" when every draw has one run per variant)."""
    per = {}  # (method, hyper, draw) -> its optimiser seeds
    for r in rows:
        per.setdefault((r["method"], r["hyper"], r["draw"]), set()).add(r.get("opt_seed", 0))
    counts = sorted({len(ks) for ks in per.values() if len(ks) > 1})
    if not counts:
        return ""
    ks = sorted(set().union(*per.values()))
    n = str(counts[0]) if len(counts) == 1 else f"{counts[0]} to {counts[-1]}"
    return (f" The seeded methods ran {n} optimiser seeds per draw (seed draw + 1000 k, k in {', '.join(map(str, ks))}; "
            "`run --opt-seeds`); their medians and IQRs are over all runs, draws × seeds.")


def cmd_report(args: argparse.Namespace) -> None:
    sys.path.insert(0, str(HERE))
    from _results import machine, write_section

    rows = load()
    if not rows:
        raise SystemExit(f"no runs in {RUNS}")
    if len({(r.get("corners"), r.get("startup_weight")) for r in rows}) > 1:
        raise SystemExit(f"{RUNS} mixes runs with different corners settings: give them separate tags")
    seeds = list(rows[0]["heldout"])  # the held-out samples' seeds (one pair per runs file: load)
    ch = chosen(rows)
    lines = [
        "## Methods: gradient vs CMA-ES at equal wall time (`bench_methods.py"
        + (f" --tag {SECTION.split('-', 1)[1]}" if SECTION != "methods" else "") + "`)",
        "",
        f"{args.machine or machine()}; each run one process pinned to one core (two at a time), float32."
        + "".join(sorted({f" Held-out re-scored {r['rescored_on']}." for r in rows if r.get("rescored_on")})),
        f"Training: {rows[0]['batch']} perturbed yue2017 plants per draw, {rows[0]['horizon']:g} s at dt "
        f"{rows[0]['dt']:g} s, default cost (the training objective); held-out: 2 samples × {rows[0]['heldout_n']} "
        "plants, 50 s at the default step, scored with the evaluation cost (default weights, the peak term on the exact "
        "max|v|; docs/methods.md"
        + ("" if all(r.get("heldout_cost") == "exact" for r in rows) else
           "; rows not yet re-scored by `bench_methods.py reeval` price the smooth peak")
        + ")."
        + "".join(sorted({f" Training cost with M = {r['v_limit']:g} (a margin; held-out at M = 25)."
                          for r in rows if r.get("v_limit")}))
        + (" The first 4 training plants start at the corners of the initial state's box (`montecarlo.with_corners`)."
           if rows[0].get("corners") is True else "")
        + (f" The training cost adds, for every plant, {rows[0].get('startup_weight', 1):g} × the smooth peak term of "
           "its first 0.05 s restarted from each of the 4 corners of the initial state's box (`tune.CostWeights.startup`, "
           "revision b4c6910; removed from the library since)."
           if rows[0].get("corners") == "startup" else "")
        + (" Rows `.../CMA-ES on N plants` run their CMA-ES generations on the draw's first N plants "
           "(`tune.Switch(first_batch=N)`); their curves start at the switch, on the whole batch."
           if any(r.get("first_batch") for r in rows) else "")
        + seeds_sentence(rows)
        + " Wall time counts iterations only; compile time is listed apart.",
        "Rows `adam/.../smooth VDOT,CHAT` take the gradient on the smoothed training surrogate "
        "(`tune.Gradient(smooth_vdot=VDOT, smooth_chat=CHAT)`, docs/methods.md); their costs are the exact model's, "
        "from one extra forward pass per iteration inside the budget."
        + (" Rows `adam/.../reject F` run with the excursion safeguard `tune.Gradient(reject=F)` (docs/methods.md)."
           if any(r.get("reject") for r in rows) else "")
        + (" Rows `.../first K over W s` run a horizon curriculum: Adam's first K iterations take the gradient over "
           "the first W s of the training horizon (`tune.Gradient(horizon=W)`, the cost reported still the whole "
           "horizon's), then a fresh Adam over the whole horizon from the best design so far (a second `tune.Switch`)."
           if any(r.get("curriculum") for r in rows) else "")
        + (" Rows `.../schedule N` decay Adam's learning rate over N iterations instead of the default 100 "
           "(`tune.make_optimizer(lr, iters=N)`: warmup over the first 10 %, then cosine to lr/20)."
           if any(r.get("schedule") for r in rows) else "")
        + (" Rows `.../line search C1,…,CK` move along the optimiser's step by the cheapest of its K multiples that "
           "lowers the exact training cost, all K evaluated as one batch (`tune.Gradient(line_search=...)` of commit "
           "78f7a42, not kept: docs/methods.md)." if any(r.get("line_search") for r in rows) else "")
        + (" Rows `.../gradient dt DT s` take the gradient at the coarser RK4 step DT, the cost judged at the training "
           "step (`tune.Gradient(dt=...)` of commit 4f407fd, not kept: docs/methods.md)."
           if any(r.get("grad_dt") for r in rows) else "")
        + (" Rows `.../keep state` keep Adam's state through a rejection instead of starting it afresh "
           "(`tune.Gradient(restart=False)` of commit fbd362c, not kept: docs/methods.md)."
           if any(r.get("keep_state") for r in rows) else "")
        + (" Rows `cmaes+adam/.../after N` run CMA-ES (sigma0 0.5) for N generations, then Adam from its best design "
           "(`tune.Switch`, docs/methods.md); the gradient options apply to the Adam phase."
           if any(r["method"] == "cmaes+adam" for r in rows) else "")
        + (" Rows `cmaes+lbfgs/.../after N` run CMA-ES (sigma0 0.5) for N generations, then L-BFGS (`tune.LBFGS`, "
           "max_step the hyper-parameter, its backtracking line search on batch costs) from its best design: a "
           "benchmark-only variant, not kept (docs/methods.md)." if any(r["method"] == "cmaes+lbfgs" for r in rows)
           else ""),
        "",
        "### Hyper-parameter grid (median best training cost over draws at the end of the budget)",
        "",
        "| d | budget s | method | hyper | runs | median best train cost within the budget | median iters | "
        "median compile s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (_, budget, method, h), rs in sorted(groups(rows).items(), key=_order):
        lines.append(f"| {rs[0]['d']} | {budget:g} | {method} | {HYPER[rs[0]['method']]}={h:g} | {len(rs)} | "
                     f"{fmt(np.median([final(r) for r in rs]))} | {np.median([r['iters'] for r in rs]):.0f} | "
                     f"{np.median([r['compile_s'] for r in rs]):.0f} |")
    lines += ["", "### Chosen setting per method: training and held-out (medians over draws; IQR in brackets)", "",
              "The setting is the grid value with the lowest training cost on the first draw (the same rule for every "
              "method).",
              "",
              "| d | budget s | method | runs | best train cost [IQR] | "
              f"held-out cost (seed {' / '.join(seeds)}) | "
              "RMS z1 ÷ paper | share max\\|v\\| ≤ 25 | p99 max\\|v\\| |",
              "|---|---|---|---|---|---|---|---|---|"]
    for (_, budget, method), rs in sorted(ch.items(), key=_order):
        bc = [final(r) for r in rs]
        q1, q3 = np.percentile(bc, [25, 75])

        def med(field: str, rs: list = rs) -> str:
            return " / ".join(fmt(np.median([r["heldout"][s][field] for r in rs])) for s in seeds)

        lines.append(f"| {rs[0]['d']} | {budget:g} | {method} ({HYPER[rs[0]['method']]}={rs[0]['hyper']:g}) | {len(rs)} | "
                     f"{fmt(np.median(bc))} [{fmt(q1)}, {fmt(q3)}] | {med('cost')} | {med('rms_vs_paper')} | "
                     f"{med('share_v25')} | {med('p99_max_v')} |")
    lines += ["", "### Headline S(d)", "",
              "S(d) = wall time CMA-ES needs to reach its own final median training cost ÷ the gradient variant's "
              "time to reach it (median curves over draws; 0 = it never reached it within the budget; one row per "
              "variant, the lowest final median first). "
              "The next two columns turn it round: the time CMA-ES needs to reach the gradient's final median cost, "
              "as a fraction of the gradient's own time to it (< 1: CMA-ES gets there sooner). "
              "Held-out ratio = gradient variant's median held-out mean cost ÷ CMA-ES's (both samples pooled).", "",
              "| d | budget s | gradient variant | target (CMA-ES final median) | S(d) | gradient's final median | "
              "CMA-ES time to it ÷ gradient's | held-out cost ratio grad/CMA-ES |",
              "|---|---|---|---|---|---|---|---|"]
    seeded: list[str] = []  # the per-draw tables, after the S table
    for rung, budget in sorted({(k[0], k[1]) for k in ch}, key=lambda k: (LADDER_D.get(k[0], 0), k[1])):
        c = ch.get((rung, budget, "cmaes"))
        grads = [rs for k, rs in ch.items() if k[:2] == (rung, budget) and rs[0]["method"] in GRADIENT]
        if not grads or not c:
            continue

        def row(g: list, c: list, when: str, held: str) -> str:
            s, target = speedup(g, c)
            back, g_target = speedup(c, g)  # the other way round: CMA-ES's time to the gradient's final median
            return (f"| {g[0]['d']} | {when} | {label(g[0])} | {fmt(target)} | {s:.2f} | {fmt(g_target)} | "
                    f"{1 / back if back > 0 else float('inf'):.3g} | {held} |")

        # every gradient variant, the lowest final median first; then the same runs cut at earlier budgets
        for g in sorted(grads, key=lambda rs: float(np.median([final(r) for r in rs]))):
            lines.append(row(g, c, f"{budget:g}", f"{pooled_heldout(g) / pooled_heldout(c):.2f}"))
            lines += [row(cut(g, t), cut(c, t), f"{t:g} (cut)", "—") for t in CUTS if t < budget]
            if len({r.get("opt_seed", 0) for r in g + c}) > 1:  # several optimiser seeds: per draw, and a bootstrap
                seeded += ["", f"### Per draw, with several optimiser seeds: {label(g[0])} against CMA-ES "
                           f"(d = {g[0]['d']}, {budget:g} s)", "", *seed_table(g, c)]
    lines += [*seeded, "", f"Figure: `docs/figures/{FIG.name}` (best training cost vs wall time, median and IQR over draws)."]
    write_section(SECTION, "\n".join(lines))
    plot(ch)
    print("\n".join(lines))


def plot(ch: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted({(k[0], k[1]) for k in ch}, key=lambda k: (int(k[0][1:]), k[1]))
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.4), squeeze=False)
    for ax, (rung, budget) in zip(axes[0], keys, strict=True):
        ends, early = [], []
        for (rung_, budget_, method), rs in sorted(ch.items()):
            if (rung_, budget_) != (rung, budget):
                continue
            t = np.linspace(0, budget, 200)
            c = np.array([[best_at(r["curve"], tt) for tt in t] for r in rs])
            med = np.median(c, axis=0)
            (line,) = ax.plot(t, med, label=f"{method} ({HYPER[rs[0]['method']]}={rs[0]['hyper']:g})")
            if len(rs) > 1:
                ax.fill_between(t, np.percentile(c, 25, axis=0), np.percentile(c, 75, axis=0), alpha=0.2,
                                color=line.get_color())
            ends.append(med[-1])
            early.append(med[len(t) // 7])  # the median at about 15 % of the budget
        ax.set_yscale("log")
        lo, hi = 0.8 * min(ends), max(early)
        if np.isfinite(hi) and hi > lo:  # the part of the curves that tells the methods apart
            ax.set_ylim(lo, hi)
        ax.set_title(f"d = {LADDER_D.get(rung, rung)}, budget {budget:g} s")
        ax.set_xlabel("wall time in iterations (s)")
        ax.set_ylabel("best training cost")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), frameon=False)
    fig.tight_layout()
    FIG.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIG, dpi=110, bbox_inches="tight")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tag", default=None, help="a separate comparison: its own runs file, RESULTS.md section, figure")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--rungs", default="d10,d17,d45,d125")
    r.add_argument("--methods", default="adam,cmaes")
    r.add_argument("--grid", default="", help='hyper-parameter values, e.g. "adam:0.03,0.1;cmaes:0.5,1"')
    r.add_argument("--draws", default="0,1,2")
    r.add_argument("--opt-seeds", default="0", metavar="K,...",
                   help="optimiser seeds per draw of the seeded methods (cmaes, random, cmaes+adam, cmaes+lbfgs: "
                        "seed draw + 1000 K; default 0, the draw itself); Adam and L-BFGS run once per draw")
    r.add_argument("--budget", type=float, default=60.0)
    r.add_argument("--batch", type=int, default=8)
    r.add_argument("--horizon", type=float, default=5.0)
    r.add_argument("--dt", type=float, default=5e-4)
    r.add_argument("--heldout-n", type=int, default=64)
    r.add_argument("--heldout-seeds", default=",".join(map(str, HELDOUT_SEEDS)), metavar="A,B",
                   help="seeds of the two held-out samples (default: 1000,2000; one pair per --tag)")
    r.add_argument("--objective", default="log",
                   help="gradient objective of adam/lbfgs/cmaes+adam/cmaes+lbfgs (tune.OBJECTIVES)")
    r.add_argument("--window", type=float, default=None,
                   help="adam, cmaes+adam only: gradient over the first WINDOW s of the training horizon (tune.Gradient.horizon)")
    r.add_argument("--smooth", default=None, metavar="VDOT,CHAT",
                   help="adam, cmaes+adam only: gradient of the smoothed surrogate (tune.Gradient.smooth_vdot, smooth_chat)")
    r.add_argument("--reject", type=float, default=None,
                   help="adam, cmaes+adam only: the excursion safeguard's factor (tune.Gradient.reject)")
    r.add_argument("--schedule-iters", type=int, default=None,
                   help="adam, cmaes+adam only: the learning-rate schedule's length in Adam iterations "
                        "(tune.make_optimizer; default 100)")
    r.add_argument("--curriculum", default=None, metavar="W,K",
                   help="cmaes+adam only: a horizon curriculum, Adam's first K iterations over the first W s of the "
                        "horizon (tune.Gradient.horizon), then over the whole of it from the best design (tune.Switch)")
    r.add_argument("--switch", type=int, default=20,
                   help="cmaes+adam, cmaes+lbfgs: CMA-ES generations before the gradient method starts from its best "
                        "design (tune.Switch)")
    r.add_argument("--switch-below", type=float, default=None, metavar="C",
                   help="cmaes+adam: switch at the first generation >= --switch once the best cost so far is <= C "
                        "(tune.Switch.below), at the latest at --switch-latest")
    r.add_argument("--switch-latest", type=int, default=None, metavar="N", help="see --switch-below")
    r.add_argument("--v-limit", type=float, default=None,
                   help="M in the training cost (a margin below the held-out's 25; default: 25)")
    r.add_argument("--first-batch", type=int, default=None,
                   help="cmaes+adam, cmaes+lbfgs: CMA-ES on the first N training plants only (tune.Switch.first_batch)")
    r.add_argument("--corners", action="store_true",
                   help="the first 2**k training plants (4 for yue2017) at the corners of the initial state's box "
                        "(montecarlo.with_corners)")
    r.add_argument("--jobs", type=int, default=2)
    r.add_argument("--cores", default="0,1")
    j = sub.add_parser("job")
    j.add_argument("spec")
    rp = sub.add_parser("report")
    rp.add_argument("--machine", default=None, help="the header's machine line, when the runs were made elsewhere")
    sub.add_parser("reeval", help="score the stored designs again with today's evaluation cost")
    pp = sub.add_parser("pair", help="two Adam chains in one batch, emulated from two stored runs")
    pp.add_argument("--chain", action="append", required=True, metavar="LABEL@H",
                    help="a run's row label and hyper-parameter (twice)")
    pp.add_argument("--rung", default="d45")
    pp.add_argument("--budget", type=float, default=120.0)
    pp.add_argument("--ratio", type=float, default=None, help="pair iteration ÷ one chain's (default: measured)")
    pp.add_argument("--core", type=int, default=0, help="the core the ratio is measured on")
    lg = sub.add_parser("large", help="the stored designs on two more held-out samples of --n plants")
    lg.add_argument("--n", type=int, default=256)
    lg.add_argument("--seeds", default="5000,6000", metavar="A,B")
    lg.add_argument("--methods", default="", help="only these methods (default: all)")
    lg.add_argument("--part", default="0/1", metavar="I/K", help="score every K-th design from the I-th")
    rs = sub.add_parser("rescore", help="score the stored designs on their training plants at another step")
    rs.add_argument("--dt", type=float, default=5e-4)
    gp = sub.add_parser("gap", help="the chosen designs on a fresh sample at the training horizon, beside the 50-s held-out")
    gp.add_argument("--rung", default=None, help="only this rung (default: all)")
    gp.add_argument("--n", type=int, default=64, help="plants in the fresh sample")
    gp.add_argument("--seed", type=int, default=1000, help="its seed (default: the first held-out sample's plants)")
    sg = sub.add_parser("surrogate", help="a cmaes+adam run's design at the switch: exact vs surrogate per plant")
    sg.add_argument("--draw", type=int, required=True)
    sg.add_argument("--opt-seed", type=int, default=0)
    vs = sub.add_parser("versus", help="this tag's switched runs against another tag's, run by run at equal iterations")
    vs.add_argument("--other", required=True, metavar="TAG", help="the other comparison's --tag")
    return ap


def main() -> None:
    args = build_parser().parse_args()
    use_tag(args.tag)
    if args.cmd == "run":
        cmd_run(args)
    elif args.cmd == "job":
        cmd_job(args.spec)
    elif args.cmd == "reeval":
        cmd_reeval(args)
    elif args.cmd == "large":
        cmd_large(args)
    elif args.cmd == "rescore":
        cmd_rescore(args)
    elif args.cmd == "pair":
        cmd_pair(args)
    elif args.cmd == "gap":
        cmd_gap(args)
    elif args.cmd == "surrogate":
        cmd_surrogate(args)
    elif args.cmd == "versus":
        cmd_versus(args)
    else:
        cmd_report(args)


if __name__ == "__main__":
    main()
