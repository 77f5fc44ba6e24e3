"""Core simulator benchmark (issue: jaxdsc core).

Reports, on this machine: compile time and wall time (after compile) of the default 50 s run;
batched throughput in closed-loop steps per second for B = 1 ... 16,384 (short horizon, after
compile; one jitted batch-last scan, ``sim.simulate_batch`` as used by ``rollout_batch``, nothing
recorded); wall time vs horizon at fixed B (compile time should not grow with the horizon).

    python benchmarks/bench_core.py [--quick] [--batches 1,16,...] [--horizons 0.5,1,2,4]
"""

from __future__ import annotations

import argparse
import time

import jax
from _args import positive_ints
from _results import machine, timed, write_section  # noqa: I001

import jaxdsc
from jaxdsc import scenario, sim


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smaller horizon for the batched runs")
    ap.add_argument("--batches", type=positive_ints, default="1,16,64,256,1024,4096,16384")
    ap.add_argument("--horizons", default="0.5,1,2,4", help="horizons (s) of the scaling-in-time rows")
    ap.add_argument("--horizon-batch", type=int, default=256, help="B of the scaling-in-time rows")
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
    def measure(b: int, sc_h: scenario.Scenario) -> tuple[float, float]:
        # B copies of the nominal loop (broadcast: jaxdsc.stack of 16,384 scenarios is slow Python)
        batch = scenario.broadcast(sc_h, b) if b > 1 else sc_h
        fn = jax.jit(lambda s: sim.simulate_batch(s, ()).integrals.iz1) if b > 1 else jax.jit(
            lambda s: sim.simulate(s, ()).integrals.iz1)
        t0 = time.perf_counter()
        c = fn.lower(batch).compile()
        tc = time.perf_counter() - t0
        return tc, timed(c, batch, reps=2 if b * sc_h.config.steps < 2e7 else 1)

    for b in args.batches:
        tc, t = measure(b, short)
        rate = b * short.config.steps / t
        thr.append(f"| {b} | {short.config.steps} | {tc:.2f} | {t:.3f} | {rate:.3g} | {rate * short.config.dt:.3g} |")
        print(thr[-1], flush=True)
    hb = args.horizon_batch
    hrows = []
    for h in [float(x) for x in args.horizons.split(",")]:
        sc_h = scenario.as_float(jaxdsc.presets.yue2017(t_final=h))
        tc, t = measure(hb, sc_h)
        hrows.append(f"| {h:g} | {sc_h.config.steps} | {tc:.2f} | {t:.3f} | {t / h:.3f} | {hb * sc_h.config.steps / t:.3g} |")
        print(hrows[-1], flush=True)
    body = "\n".join([
        "## Core simulator (`benchmarks/bench_core.py`)",
        "",
        machine(),
        "",
        "| run | compile | wall (after compile) | rate |",
        "|---|---|---|---|",
        *rows,
        "",
        f"Batched throughput (horizon {horizon} s at dt {short.config.dt:g}, nothing recorded, best of 2; one run "
        "when B x steps > 2e7):",
        "",
        "| B | steps | compile (s) | wall (s) | closed-loop steps/s | closed-loop seconds simulated per wall second |",
        "|---|---|---|---|---|---|",
        *thr,
        "",
        f"Scaling in the horizon at B = {hb} (same step; best of 2, one run when long):",
        "",
        "| horizon (s) | steps | compile (s) | wall (s) | wall per simulated second (s) | closed-loop steps/s |",
        "|---|---|---|---|---|---|",
        *hrows,
    ])
    print(body)
    write_section("core", body)


if __name__ == "__main__":
    main()
