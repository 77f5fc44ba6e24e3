"""What one closed-loop step costs, and the fastest this machine could run it (issue: Monte Carlo).

Measures, side by side in one process:

* the work in one RK4 step of the yue2017 closed loop per trajectory: XLA's cost analysis of the
  compiled batch-last step (``sim.step``; flops and transcendentals — its byte count is left out,
  as it charges in-place ring-buffer updates at the whole buffer's size) at batch B, divided by B;
* the measured throughput of the full scan at the same B (closed-loop steps per second);
* the theoretical float32 peak of this CPU: cores x clock (``/proc/cpuinfo``) x 32 flops per cycle
  (AVX2: two 8-lane FMA units), and, as context, what one XLA-fused loop reaches on a chain of
  FMAs and of ``exp`` over a (B,)-vector in cache (one thread, one dependent chain per element);
* from these, a lower bound on the wall time of the issue's study (10^4 loops x 50 s at the default
  step): its flops at the theoretical peak of all cores, transcendentals not even counted — the
  time no implementation that does this step's arithmetic can beat on this machine.

    python benchmarks/bench_roofline.py [--b 256]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
from _results import machine, timed, write_section  # noqa: I001

import jaxdsc
from jaxdsc import scenario, sim

N_STUDY, T_STUDY = 10_000, 50.0  # the study
TARGET_S = 100.0  # ... in about 100 s


def step_cost(b: int) -> dict[str, float]:
    """XLA cost analysis of one batch-last step at batch b, per trajectory."""
    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=1.0))
    batch = scenario.broadcast(sc, b)
    prep, s0 = sim.prepare(sim.to_batch_last(batch))
    fn = jax.jit(lambda s: sim.step(prep, s))
    ca = fn.lower(s0).compile().cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    return {k: float(ca.get(k, 0.0)) / b for k in ("flops", "transcendentals")}


def scan_rate(b: int, horizon: float = 1.0) -> float:
    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=horizon))
    batch = scenario.broadcast(sc, b)
    fn = jax.jit(lambda s: sim.simulate_batch(s, ()).integrals.iz1).lower(batch).compile()
    return b * sc.config.steps / timed(fn, batch, reps=2)


def ceilings(b: int, reps: int = 4000) -> tuple[float, float]:
    """(flops/s, transcendentals/s) of XLA-fused elementwise loops over a (b,) f32 vector."""
    x0 = jnp.linspace(0.1, 0.9, b, dtype=jnp.float32)
    chain = 64  # FMAs per element per iteration, fused into one loop

    def fma(x: jax.Array) -> jax.Array:
        def body(_: int, y: jax.Array) -> jax.Array:
            for _ in range(chain):
                y = y * 0.999 + 0.0005
            return y

        return jax.lax.fori_loop(0, reps, body, x)

    def ex(x: jax.Array) -> jax.Array:
        def body(_: int, y: jax.Array) -> jax.Array:
            for _ in range(chain):
                y = jnp.exp(-y)
            return y

        return jax.lax.fori_loop(0, reps, body, x)

    f1 = jax.jit(fma).lower(x0).compile()
    f2 = jax.jit(ex).lower(x0).compile()
    t1 = timed(f1, x0, reps=3)
    t2 = timed(f2, x0, reps=3)
    return 2 * chain * reps * b / t1, chain * reps * b / t2


def peak_flops() -> tuple[float, float]:
    """(theoretical float32 flops/s of all cores, clock in Hz) from /proc/cpuinfo, AVX2 FMA."""
    mhz = 0.0
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("cpu MHz"):
                mhz = max(mhz, float(line.split(":")[1]))
    return (os.cpu_count() or 1) * mhz * 1e6 * 32, mhz * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--b", type=int, default=256, help="batch size (256: the fastest on this machine)")
    args = ap.parse_args()
    b = args.b
    t0 = time.perf_counter()
    cost = step_cost(b)
    rate = scan_rate(b)
    xla_f, xla_t = ceilings(b)
    peak, clock = peak_flops()
    dt = jaxdsc.presets.DEFAULT_DT
    steps = N_STUDY * T_STUDY / dt
    bound = steps * cost["flops"] / peak
    measured = steps / rate
    need = steps / TARGET_S
    body = "\n".join([
        "## One step's cost and the machine's ceiling (`benchmarks/bench_roofline.py`)",
        "",
        machine(),
        "",
        f"Per trajectory and RK4 step of the yue2017 closed loop (XLA cost analysis of the compiled batch-last "
        f"`sim.step` at B = {b}): **{cost['flops']:.0f} flops and {cost['transcendentals']:.0f} transcendentals** "
        "(XLA counts every elementwise op, selects and compares included).",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| measured scan throughput at B = {b} | {rate:.3g} closed-loop steps/s |",
        f"| achieved rate (flops per step x steps/s) | {cost['flops'] * rate / 1e9:.2f} GFLOP/s |",
        f"| theoretical float32 peak: {os.cpu_count()} cores x {clock / 1e9:.2f} GHz x 32 flops/cycle (AVX2 FMA) | "
        f"{peak / 1e9:.0f} GFLOP/s |",
        f"| context: one XLA-fused loop, dependent FMA chain, one thread | {xla_f / 1e9:.2f} GFLOP/s |",
        f"| context: the same with exp | {xla_t / 1e9:.3f} G exp/s |",
        f"| the study: {N_STUDY:,} loops x {T_STUDY:g} s at dt {dt:g} | {steps:.3g} closed-loop steps |",
        f"| ... needed for it in {TARGET_S:g} s | {need:.3g} steps/s |",
        f"| ... measured time at the scan throughput | {measured:,.0f} s |",
        f"| ... lower bound: its flops at the theoretical peak (no transcendentals, memory or overhead) | "
        f"{bound:,.0f} s |",
        "",
        f"Even at the theoretical peak of every core the study needs at least {bound:,.0f} s on this machine "
        f"({bound / TARGET_S:.2f}x the {TARGET_S:g} s target) with this step's arithmetic at the default step, "
        f"before its {cost['transcendentals']:.0f} transcendentals per step are counted; the scan runs at "
        f"{cost['flops'] * rate / peak:.1%} of that peak (XLA's loop over a batch of {b} is one thread). "
        f"(wall time of this benchmark: {time.perf_counter() - t0:.0f} s)",
    ])
    print(body)
    write_section("roofline", body)


if __name__ == "__main__":
    main()
