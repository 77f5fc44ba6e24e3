"""Kernels, flops and time per step of the compiled closed-loop scan, for the lean-step work (issue: GPU-shaped step).

For the yue2017 preset, batch-last (``sim.simulate_batch``, nothing recorded), at each batch size B:

* kernels per RK4 step: instructions that do work in the innermost while body of the compiled scan
  (``benchmarks/_hlo.py``; fusions, copies, concatenates, gathers, ...; on a GPU each is a launch);
* flops per loop-step: XLA's cost analysis of one compiled ``sim.step`` at B, divided by B (issue #15's
  hand count of the arithmetic the code asks for is about 2,440, of the essential arithmetic about 1,750);
* time per loop-step: best wall time of the compiled scan over ``--horizon`` s, divided by B × steps;
* compile time of the scan.

``--rev REV`` measures the package as it is at git revision REV beside the working tree, alternating
the two in separate processes round by round (``--rounds``), so that "before" and "after" share the
machine's state; the table gives the median of the rounds and the ratio.  Without it only the working
tree is measured.  ``--write`` puts the table into benchmarks/RESULTS.md, section "kernels".

    python benchmarks/bench_kernels.py [--b 64,256,1024,4096] [--horizon 1] [--rev f53e655 --rounds 3] [--write]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def measure(bs: list[int], horizon: float, reps: int) -> list[dict]:
    """One row per B, measured in this process (whatever ``jaxdsc`` it imports)."""
    import jax
    import jax.numpy as jnp

    sys.path.insert(0, str(HERE))
    from _hlo import step_kernels

    from jaxdsc import presets, scenario, sim

    rows = []
    for b in bs:
        sc = scenario.as_float(presets.yue2017(t_final=horizon))
        batch = scenario.broadcast(sc, b)
        t0 = time.perf_counter()
        fn = jax.jit(lambda s: sim.simulate_batch(s, ()).integrals.iz1).lower(batch).compile()
        compile_s = time.perf_counter() - t0
        k = step_kernels(fn.as_text())
        jax.block_until_ready(fn(batch))
        best = float("inf")
        for _ in range(reps):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(batch))
            best = min(best, time.perf_counter() - t0)
        bl = sim.to_batch_last(batch)
        if hasattr(sim, "prepare"):  # step(prepared, state)
            prep, s0 = sim.prepare(bl)
            one = functools.partial(sim.step, prep)
        else:  # revisions before it: step(sc, a, safe, v_limit, state)
            if hasattr(bl, "controller"):  # the controller protocol
                a = jax.vmap(bl.controller.prepare, in_axes=-1)(bl.gains)
            else:
                from jaxdsc import controller

                a = jax.vmap(controller.c_law_gain)(batch.gains)
            s0 = sim.init_state(bl)
            one = functools.partial(sim.step, bl, a, s0.dyn, jnp.asarray(25.0, jnp.float32))
        ca = jax.jit(one).lower(s0).compile().cost_analysis()
        ca = ca[0] if isinstance(ca, list) else ca
        rows.append({"b": b, "kernels": k["kernels"], "ops": k["ops"], "flops": float(ca["flops"]) / b,
                     "ns_per_loop_step": best / (b * sc.config.steps) * 1e9, "compile_s": compile_s,
                     "command_buffer": k["command_buffer"]})
    return rows


def _worker(pythonpath: str, bs: list[int], horizon: float, reps: int) -> list[dict]:
    env = dict(os.environ, PYTHONPATH=pythonpath)
    out = subprocess.run([sys.executable, str(Path(__file__)), "--worker", "--b", ",".join(map(str, bs)),
                          "--horizon", str(horizon), "--reps", str(reps)], env=env, capture_output=True, text=True,
                         check=True, cwd=pythonpath)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _export(rev: str, into: str) -> str:
    """The jaxdsc package at git revision ``rev``, unpacked into ``into``."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "jaxdsc"], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", into], input=archive, check=True)
    return into


def _median_rows(rounds: list[list[dict]]) -> list[dict]:
    out = []
    for rows in zip(*rounds, strict=True):
        r = dict(rows[0])
        for k in ("ns_per_loop_step", "compile_s"):
            r[k] = statistics.median(x[k] for x in rows)
        out.append(r)
    return out


def table(now: list[dict], before: list[dict] | None, rev: str | None) -> str:
    lines = []
    if before is None:
        lines += ["| B | kernels / step | flops / loop-step | ns / loop-step | compile (s) |", "|---|---|---|---|---|"]
        lines += [f"| {r['b']} | {r['kernels']} | {r['flops']:.0f} | {r['ns_per_loop_step']:.1f} | {r['compile_s']:.1f} |"
                  for r in now]
    else:
        lines += [f"| B | kernels / step ({rev} → now) | flops / loop-step | ns / loop-step | speed-up | compile (s) |",
                  "|---|---|---|---|---|---|"]
        for o, r in zip(before, now, strict=True):
            lines.append(f"| {r['b']} | {o['kernels']} → {r['kernels']} | {o['flops']:.0f} → {r['flops']:.0f} | "
                         f"{o['ns_per_loop_step']:.1f} → {r['ns_per_loop_step']:.1f} | "
                         f"{o['ns_per_loop_step'] / r['ns_per_loop_step']:.2f}× | {o['compile_s']:.1f} → {r['compile_s']:.1f} |")
    ops = ", ".join(f"{k} {v}" for k, v in now[min(1, len(now) - 1)]["ops"].items())
    lines += ["", f"Kernels of one step at B = {now[min(1, len(now) - 1)]['b']} (now): {ops}. "
              f"Command buffer in the compiled program: {'yes' if now[0]['command_buffer'] else 'no'}."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--b", default="64,256,1024,4096", help="batch sizes, comma-separated")
    ap.add_argument("--horizon", type=float, default=1.0, help="simulated seconds per timing (default step)")
    ap.add_argument("--reps", type=int, default=3, help="timed runs per measurement (best is kept)")
    ap.add_argument("--rev", default=None, help="also measure jaxdsc at this git revision, side by side")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds with --rev (median kept)")
    ap.add_argument("--write", action="store_true", help="write RESULTS.md section 'kernels'")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    bs = [int(x) for x in args.b.split(",") if x.strip()]
    if args.worker:
        print(json.dumps(measure(bs, args.horizon, args.reps)))
        return 0
    before = None
    if args.rev:
        with tempfile.TemporaryDirectory() as tmp:
            old = _export(args.rev, tmp)
            runs_old, runs_new = [], []
            for _ in range(args.rounds):
                runs_old.append(_worker(old, bs, args.horizon, args.reps))
                runs_new.append(_worker(str(ROOT), bs, args.horizon, args.reps))
        before, now = _median_rows(runs_old), _median_rows(runs_new)
    else:
        now = measure(bs, args.horizon, args.reps)
    body = table(now, before, args.rev)
    print(body)
    if args.write:
        from _results import machine, write_section

        how = (f"median of {args.rounds} alternating rounds in separate processes, revision {args.rev} vs the working "
               "tree" if args.rev else "the working tree, one process")
        write_section("kernels", "\n".join([
            "## Kernels and time per step (`benchmarks/bench_kernels.py`)", "", machine(), "",
            f"yue2017, batch-last scan, nothing recorded, {args.horizon:g} s at the default step; best of {args.reps} "
            f"timed runs; {how}. Flops: XLA's cost analysis of one compiled step, per loop (issue #15's hand count: "
            "about 2,440 as the code is written, about 1,750 essential).", "", body]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
