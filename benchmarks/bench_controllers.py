"""DSC, exact backstepping (AD-computed α̇) and PID on the same delayed, hysteretic plants.

    python benchmarks/bench_controllers.py --pid-defaults      # tune the shipped PID gains (nominal plants)
    python benchmarks/bench_controllers.py --run               # the comparison -> RESULTS.md "controllers"
    python benchmarks/bench_controllers.py --run --quick       # a smoke run (tests)

``--run``, for n = 2 (yue2017) and n = 3 (third_order), each controller:

* designs: "preset" (the preset's gains: the paper's for DSC and backstepping, the shipped PID gains)
  and "tuned" (CMA-ES from there, the same wall-clock budget for every controller, ``--budget-s``,
  on ``--train`` perturbed plants over 5 s at dt = 5e-4 s with the default cost; what the tuning
  CLI does by default);
* metrics on the nominal plant and on ``--n`` perturbed plants (the same plants for every controller
  and design: common random numbers), horizon ``--horizon`` s at the default step: RMS z1, late
  max|z1| (after T/2), peak and RMS of v, chatter (RMS of v̇ on the step grid), divergence rate;
* the price of exactness: counted flops (XLA's cost analysis of one compiled RK4 step) and wall
  time per step of DSC and backstepping on ``plants.strict_feedback`` chains of order n = 2, 3, 4.

Tuned designs and finished evaluations are cached in ``--cache`` (JSON), so an interrupted run resumes;
delete the file to tune afresh.  ``--no-steps`` stops before the per-step timing (run it again without
the flag on a quiet machine: the cached rows are reused).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
from _results import machine, write_section  # noqa: I001

import jaxdsc
from jaxdsc import montecarlo, presets, scenario, sim, tune
from jaxdsc._io import atomic_write_text

CONTROLLERS = ("dsc", "backstepping", "pid")
PRESETS = {"yue2017": 2, "third_order": 3}
CACHE = Path(__file__).resolve().parent / "controllers_tuned.json"


def design_space(sc: jaxdsc.Scenario) -> tune.GainSpace:
    """The controller's default names; K's upper bound raised to 1000 for third_order (its K = 125)."""
    wide = sc.plant.n == 3 and sc.controller.name != "pid"
    return tune.GainSpace(names=tune.default_names(sc.controller), bounds=(("K", 0.1, 1000.0),) if wide else ())


# PID: the hand-picked start of --pid-defaults (the shipped presets.YUE2017_PID / THIRD_ORDER_PID came from it)
PID_START = dict(kp=50.0, ki=50.0, kd=10.0, tf=0.01, kaw=10.0)


def _step_program(n: int, controller: str, batch: int, reps: int) -> tuple[Any, Any, dict[str, float]]:
    """A compiled ``reps``-step loop of one order-n chain batch, its start state, flops and compile time."""
    b = sim.to_batch_last(scenario.stack([presets.chain(n, controller)] * batch))
    prep, s0 = sim.prepare(b)
    ca = jax.jit(lambda s: sim.step(prep, s)).lower(s0).compile().cost_analysis()
    flops = float((ca[0] if isinstance(ca, list) else ca).get("flops", float("nan")))
    t0 = time.perf_counter()
    fk = jax.jit(lambda s: jax.lax.fori_loop(0, reps, lambda _, c: sim.step(prep, c), s))
    jax.block_until_ready(fk(s0))
    return fk, s0, {"flops_per_loop_step": flops / batch, "compile_s": time.perf_counter() - t0}


def step_cost(n: int, batch: int, reps: int, rounds: int = 5) -> dict[str, dict[str, float]]:
    """Counted flops of one compiled RK4 step and the wall time per step of DSC and backstepping on an
    order-n chain: both compiled first, then timed alternately for ``rounds`` rounds (the machine is shared:
    the medians and the median of the per-round ratios are reported)."""
    progs = {c: _step_program(n, c, batch, reps) for c in ("dsc", "backstepping")}
    times: dict[str, list[float]] = {c: [] for c in progs}
    for _ in range(rounds):
        for c, (fk, s0, _) in progs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fk(s0))
            times[c].append(1e6 * (time.perf_counter() - t0) / reps)
    out = {c: dict(info, us_per_step=float(np.median(times[c]))) for c, (_, _, info) in progs.items()}
    out["ratio"] = {"us_per_step": float(np.median(np.divide(times["backstepping"], times["dsc"])))}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", action="store_true", help="the comparison (writes RESULTS.md 'controllers')")
    p.add_argument("--pid-defaults", action="store_true", help="tune the PID gains on each nominal plant")
    p.add_argument("--quick", action="store_true", help="smoke sizes; writes nothing")
    p.add_argument("--n", type=int, default=1000, help="perturbed plants per design")
    p.add_argument("--horizon", type=float, default=20.0, help="evaluation horizon (s)")
    p.add_argument("--budget-s", type=float, default=60.0, help="tuning budget per controller (s)")
    p.add_argument("--train", type=int, default=8, help="training plants")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk", type=int, default=250)
    p.add_argument("--cache", type=Path, default=CACHE)
    p.add_argument("--no-steps", action="store_true",
                   help="stop after the comparison (cached), before the per-step timing, which wants a quiet machine")
    p.add_argument("--out-json", type=Path, default=Path(__file__).resolve().parent / "controllers.json")
    args = p.parse_args()
    if args.quick:
        args.n, args.horizon, args.budget_s, args.train, args.chunk = 4, 0.5, 2.0, 2, 4

    if args.pid_defaults:
        for name in PRESETS:
            sc = presets.get(name, controller="pid").replace(gains=presets.pid_gains(**PID_START))
            g, info = tune.tune_design(sc, None, args.budget_s, seed=args.seed, bounds=design_space(sc).bounds)
            print(name, {k: round(float(v), 4) for k, v in tune.gains_to_dict(g).items()}, info, flush=True)
        return
    if not args.run:
        p.error("give --run or --pid-defaults")

    cache = {} if args.quick or not args.cache.exists() else json.loads(args.cache.read_text())
    settings = {k: str(v) for k, v in vars(args).items() if k not in ("cache", "out_json")}
    rows: dict[str, Any] = {"machine": machine(), "settings": settings}
    for name in PRESETS:
        for c in CONTROLLERS:
            sc = scenario.as_float(presets.get(name, controller=c, t_final=args.horizon))
            key = f"{name}/{c}"
            if key not in cache:  # tuned designs are kept: delete the file to tune afresh
                g, info = tune.tune_design(sc, montecarlo.PRESET_UNCERTAINTY[name](), args.budget_s, args.train,
                                           seed=args.seed, bounds=design_space(sc).bounds)
                cache[key] = {"gains": tune.gains_to_dict(g), "info": info}
                if not args.quick:
                    atomic_write_text(args.cache, json.dumps(cache, indent=1))
            tuned = scenario.as_float(tune.gains_from_dict(cache[key]["gains"], design_space(sc).explicit(sc).gains))
            for label, g in (("preset", sc.gains), ("tuned", tuned)):
                # an evaluation is reused only for the same design and settings
                sig = json.dumps([tune.gains_to_dict(g), args.n, args.horizon, args.seed], sort_keys=True)
                done = cache.get("rows", {}).get(f"{key}/{label}")
                if done is None or done["sig"] != sig:
                    t0 = time.perf_counter()
                    r = montecarlo.compare(sc, {label: g}, montecarlo.PRESET_UNCERTAINTY[name](), args.n,
                                           args.seed + 1000, args.chunk)[label]
                    r["wall_s"] = round(time.perf_counter() - t0, 1)
                    done = cache.setdefault("rows", {})[f"{key}/{label}"] = {"sig": sig, "row": r}
                    if not args.quick:
                        atomic_write_text(args.cache, json.dumps(cache, indent=1))
                rows[f"{key}/{label}"] = done["row"]
                print(key, label, {k: round(v, 5) for k, v in done["row"].items()}, flush=True)
            rows[f"{key}/tuning"] = cache[key]["info"]
    if args.no_steps:
        return
    steps = 50 if args.quick else 2000
    for n in (2, 3, 4):
        r = step_cost(n, batch=4 if args.quick else 256, reps=steps)
        for c in ("dsc", "backstepping", "ratio"):
            rows[f"chain{n}/{c}"] = r[c]
        print(f"chain n={n}", r, flush=True)
    if args.quick:
        return
    atomic_write_text(args.out_json, json.dumps(rows, indent=1))
    write_section("controllers", report(rows, args))


def report(rows: dict[str, Any], args: argparse.Namespace) -> str:
    def f(x: float) -> str:
        return "–" if x is None or not np.isfinite(x) else f"{x:.3g}"

    lines = [
        "## Controllers: DSC, exact backstepping (α̇ by AD), PID",
        "",
        f"`python benchmarks/bench_controllers.py --run` · {rows['machine']}",
        "",
        f"Nominal plant and {args.n} perturbed plants (the same plants for every row: common random numbers), "
        f"{args.horizon:g} s at the default step.  'preset': the preset's gains (the paper's for DSC and "
        "backstepping, the shipped PID gains); 'tuned': CMA-ES from there on the default names of each "
        f"controller, {args.budget_s:g} s of iterations on {args.train} perturbed plants over 5 s (dt 5e-4 s, "
        "default cost).  Perturbed columns: mean over the loops that did not diverge (p95 in brackets); "
        "late = after T/2; chatter = RMS of dv/dt on the step grid (v/s).",
        "",
        "| n | controller | gains | nominal RMS z1 | nominal late max\\|z1\\| | nominal peak\\|v\\| | "
        "RMS z1 | late max\\|z1\\| | peak\\|v\\| | RMS v | chatter | share max\\|v\\| ≤ 25 | diverged |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, n in PRESETS.items():
        for c in CONTROLLERS:
            for label in ("preset", "tuned"):
                r = rows[f"{name}/{c}/{label}"]
                lines.append(
                    f"| {n} | {c} | {label} | {f(r['nominal_rms_z1'])} | {f(r['nominal_max_z1_late'])} | "
                    f"{f(r['nominal_max_v'])} | {f(r['mc_rms_z1'])} ({f(r['mc_rms_z1_p95'])}) | "
                    f"{f(r['mc_max_z1_late'])} | {f(r['mc_max_v'])} ({f(r['mc_max_v_p95'])}) | {f(r['mc_rms_v'])} | "
                    f"{f(r['mc_chatter'])} | {r['mc_share_v_limit']:.1%} | {r['mc_diverged']:.1%} |")
    lines += ["", "Tuning runs (CMA-ES, equal budget): d tuned scalars, generations, training cost start → best.", "",
              "| n | controller | d | generations | wall (s) + compile (s) | training cost |", "|---|---|---|---|---|---|"]
    for name, n in PRESETS.items():
        for c in CONTROLLERS:
            t = rows[f"{name}/{c}/tuning"]
            lines.append(f"| {n} | {c} | {t['d']} | {t['iterations']} | {t['wall_s']} + {t['compile_s']} | "
                         f"{f(t['train_cost_start'])} → {f(t['train_cost_best'])} |")
    lines += ["", "The price of exactness: one RK4 step of an order-n chain (`plants.strict_feedback`, B = 256 "
              "loops, batch-last), XLA's counted flops per loop-step and the wall time per step (2000 steps, the two "
              "controllers timed alternately, median of 5 rounds; ratio: median of the per-round ratios).", "",
              "| n | DSC flops | backstepping flops | ratio | DSC µs/step | backstepping µs/step | ratio | "
              "compile DSC / backstepping (s) |", "|---|---|---|---|---|---|---|---|"]
    for n in (2, 3, 4):
        d, b = rows[f"chain{n}/dsc"], rows[f"chain{n}/backstepping"]
        lines.append(f"| {n} | {d['flops_per_loop_step']:.0f} | {b['flops_per_loop_step']:.0f} | "
                     f"{b['flops_per_loop_step'] / d['flops_per_loop_step']:.2f} | {d['us_per_step']:.1f} | "
                     f"{b['us_per_step']:.1f} | {rows[f'chain{n}/ratio']['us_per_step']:.2f} | "
                     f"{d['compile_s']:.1f} / {b['compile_s']:.1f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
