"""Core simulator benchmark (issue: jaxdsc core).

Reports, on this machine: compile time and wall time (after compile) of the default 50 s run;
batched throughput in closed-loop steps per second for B = 1, 64, 1024, 4096 (short horizon,
after compile; one jitted batch-last scan, ``sim.simulate_batch`` as used by ``rollout_batch``, nothing recorded).

    python benchmarks/bench_core.py [--quick]
"""

from __future__ import annotations

import argparse
import time

import jax
from _results import machine, timed, write_section  # noqa: I001

import jaxdsc
from jaxdsc import scenario, sim


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smaller horizon for the batched runs")
    ap.add_argument("--batches", default="1,64,1024,4096")
    args = ap.parse_args()
    sc = scenario.as_float(jaxdsc.presets.yue2017())
    scenario.validate(sc)
    f = jax.jit(lambda s: sim.simulate(s))
    t0 = time.perf_counter()
    comp = f.lower(sc).compile()
    t_compile = time.perf_counter() - t0
    t_run = timed(comp, sc, reps=1)
    steps = sc.config.steps
    rows = [f"| default run (50 s, dt {sc.config.dt:g}, {steps} steps, all fields recorded) | "
            f"compile {t_compile:.2f} s | run {t_run:.2f} s | {steps / t_run:.3g} steps/s |"]
    horizon = 0.25 if args.quick else 1.0
    short = scenario.as_float(jaxdsc.presets.yue2017(t_final=horizon))
    thr = []
    for b in [int(x) for x in args.batches.split(",")]:
        batch = scenario.as_float(jaxdsc.stack([short] * b)) if b > 1 else short
        fn = jax.jit(lambda s: sim.simulate_batch(s, ()).integrals.iz1) if b > 1 else jax.jit(
            lambda s: sim.simulate(s, ()).integrals.iz1)
        t0 = time.perf_counter()
        c = fn.lower(batch).compile()
        tc = time.perf_counter() - t0
        t = timed(c, batch)
        rate = b * short.config.steps / t
        thr.append(f"| {b} | {short.config.steps} | {tc:.2f} | {t:.3f} | {rate:.3g} | {rate * short.config.dt:.3g} |")
        print(thr[-1], flush=True)
    body = "\n".join([
        "## Core simulator (`benchmarks/bench_core.py`)",
        "",
        machine(),
        "",
        "| run | compile | wall (after compile) | rate |",
        "|---|---|---|---|",
        *rows,
        "",
        f"Batched throughput (horizon {horizon} s at dt {short.config.dt:g}, nothing recorded, best of 2):",
        "",
        "| B | steps | compile (s) | wall (s) | closed-loop steps/s | closed-loop seconds simulated per wall second |",
        "|---|---|---|---|---|---|",
        *thr,
    ])
    print(body)
    write_section("core", body)


if __name__ == "__main__":
    main()
