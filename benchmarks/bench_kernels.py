"""Kernels, flops and time per step of the compiled closed-loop scan, for the lean-step work (issue: GPU-shaped step).

For the yue2017 preset, batch-last (``sim.simulate_batch``, nothing recorded), at each batch size B:

* kernels per RK4 step: instructions that do work in the innermost while body of the compiled scan
  (``benchmarks/_hlo.py``; fusions, copies, concatenates, gathers, ...; on a GPU each is a launch);
* flops per loop-step: XLA's cost analysis of one compiled ``sim.step`` at B, divided by B (issue #15's
  hand count of the arithmetic the code asks for is about 2,440, of the essential arithmetic about 1,750);
* time per loop-step: best wall time of the compiled scan over ``--horizon`` s, divided by B × steps;
* compile time of the scan;
* the same for the scan with the reference and the plant shared by the batch (``sim.simulate_batch(shared=
  ("reference", "params"))``: a sweep of designs on one plant, what the broadcast batch measured here is),
  unless ``--no-sweep``.

``--rev REV`` measures the package as it is at git revision REV beside the working tree *in the same
process*: the old package is imported under another name, both programs are compiled, and their timed runs
alternate (``--rounds`` rounds of ``--reps`` runs each), so "before" and "after" share the machine's
state; the table gives the median over the rounds of each round's best and the ratio of the medians.
Without it only the working tree is measured.  ``--write`` puts the table into benchmarks/RESULTS.md,
section "kernels".

    python benchmarks/bench_kernels.py [--b 64,256,1024,4096] [--horizon 1] [--rev f53e655 --rounds 3] [--write]
"""

from __future__ import annotations

import argparse
import functools
import importlib
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _args import positive_ints

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


SWEEP = ("reference", "params")  # what a sweep of designs on one plant shares (sim.simulate_batch(shared=...))


def _programs(pkg: Any, bs: list[int], horizon: float, shared: tuple[str, ...] = ()) -> list[dict]:
    """Per B: the compiled scan of package ``pkg`` (a jaxdsc), its input, kernels, flops, compile time;
    with ``shared``, the scan with those scenario fields shared by the batch (the batch is one plant)."""
    import jax
    import jax.numpy as jnp

    sys.path.insert(0, str(HERE))
    from _hlo import step_kernels

    presets, scenario, sim = pkg.presets, pkg.scenario, pkg.sim
    rows = []
    for b in bs:
        sc = scenario.as_float(presets.yue2017(t_final=horizon))
        batch = scenario.broadcast(sc, b)
        t0 = time.perf_counter()
        kw = {"shared": shared} if shared else {}
        fn = jax.jit(lambda s, sim=sim, kw=kw: sim.simulate_batch(s, (), **kw).integrals.iz1).lower(batch).compile()
        compile_s = time.perf_counter() - t0
        k = step_kernels(fn.as_text())
        bl = sim.to_batch_last(batch)
        if shared:
            bl = sim.share(bl, shared)
        if hasattr(sim, "prepare"):  # step(prepared, state)
            prep, s0 = sim.prepare(bl)
            one = functools.partial(sim.step, prep)
        else:  # revisions before it: step(sc, a, safe, v_limit, state)
            a = jax.vmap(bl.controller.prepare, in_axes=-1)(bl.gains)
            s0 = sim.init_state(bl)
            one = functools.partial(sim.step, bl, a, s0.dyn, jnp.asarray(25.0, jnp.float32))
        ca = jax.jit(one).lower(s0).compile().cost_analysis()
        ca = ca[0] if isinstance(ca, list) else ca
        jax.block_until_ready(fn(batch))
        rows.append({"b": b, "fn": fn, "batch": batch, "steps": sc.config.steps, "kernels": k["kernels"],
                     "ops": k["ops"], "flops": float(ca["flops"]) / b, "compile_s": compile_s,
                     "command_buffer": k["command_buffer"], "best": []})
    return rows


def _time(row: dict, reps: int) -> None:
    import jax

    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(row["fn"](row["batch"]))
        best = min(best, time.perf_counter() - t0)
    row["best"].append(best / (row["b"] * row["steps"]) * 1e9)


def measure(pkgs: list[Any], bs: list[int], horizon: float, reps: int, rounds: int,
            shared: tuple[str, ...] = ()) -> list[list[dict]]:
    """Rows per package (and, with ``shared``, one more list: the last package's scan with those fields
    shared): every program compiled first, then ``rounds`` rounds in which each program (package by
    package, B by B) runs ``reps`` times; ns per loop-step is the median of the rounds' bests."""
    progs = [_programs(p, bs, horizon) for p in pkgs] + ([_programs(pkgs[-1], bs, horizon, shared)] if shared else [])
    for _ in range(rounds):
        for rows in progs:
            for r in rows:
                _time(r, reps)
    out = []
    for rows in progs:
        out.append([{k: v for k, v in r.items() if k not in ("fn", "batch", "best")}
                    | {"ns_per_loop_step": statistics.median(r["best"])} for r in rows])
    return out


def _import_rev(rev: str, into: str) -> Any:
    """The jaxdsc package at git revision ``rev``, imported as ``jaxdsc_<rev>`` (its imports are relative)."""
    name = "jaxdsc_" + "".join(c for c in rev if c.isalnum())
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", f"--prefix={name}/", f"{rev}:jaxdsc"],
                             capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", into], input=archive, check=True)
    sys.path.insert(0, into)
    return importlib.import_module(name)


def table(now: list[dict], before: list[dict] | None, rev: str | None, sweep: list[dict] | None = None) -> str:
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
    if sweep is not None:
        base = before if before is not None else now
        vs = rev if before is not None else "now, unshared"
        lines += ["", f"The same batch (one plant, B copies) with the reference and the plant shared (`shared={SWEEP}`, "
                  "what a sweep of designs on one plant shares), in the same rounds:", "",
                  f"| B | kernels / step | flops / loop-step | ns / loop-step | speed-up vs {vs} | vs now, unshared "
                  "| compile (s) |",
                  "|---|---|---|---|---|---|---|"]
        for o, r, s in zip(base, now, sweep, strict=True):
            lines.append(f"| {s['b']} | {s['kernels']} | {s['flops']:.0f} | {s['ns_per_loop_step']:.1f} | "
                         f"{o['ns_per_loop_step'] / s['ns_per_loop_step']:.2f}× | "
                         f"{r['ns_per_loop_step'] / s['ns_per_loop_step']:.2f}× | {s['compile_s']:.1f} |")
    ops = ", ".join(f"{k} {v}" for k, v in now[min(1, len(now) - 1)]["ops"].items())
    lines += ["", f"Kernels of one step at B = {now[min(1, len(now) - 1)]['b']} (now): {ops}. "
              f"Command buffer in the compiled program: {'yes' if now[0]['command_buffer'] else 'no'}."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--b", type=positive_ints, default="64,256,1024,4096", help="batch sizes, comma-separated")
    ap.add_argument("--horizon", type=float, default=1.0, help="simulated seconds per timing (default step)")
    ap.add_argument("--reps", type=int, default=3, help="timed runs per measurement (best is kept)")
    ap.add_argument("--rev", default=None, help="also measure jaxdsc at this git revision, side by side")
    ap.add_argument("--rounds", type=int, default=5, help="alternating timing rounds (median of their bests kept)")
    ap.add_argument("--no-sweep", action="store_true", help="skip the scan with the reference and the plant shared")
    ap.add_argument("--write", action="store_true", help="write RESULTS.md section 'kernels'")
    args = ap.parse_args(argv)
    bs = args.b
    sys.path.insert(0, str(ROOT))
    import jaxdsc

    shared = () if args.no_sweep else SWEEP
    with tempfile.TemporaryDirectory() as tmp:
        pkgs = ([_import_rev(args.rev, tmp)] if args.rev else []) + [jaxdsc]
        rows = measure(pkgs, bs, args.horizon, args.reps, args.rounds, shared)
    sweep = rows.pop() if shared else None
    before, now = (rows[0], rows[1]) if args.rev else (None, rows[0])
    body = table(now, before, args.rev, sweep)
    print(body)
    if args.write:
        from _results import machine, write_section

        how = (f"revision {args.rev} and the working tree compiled in one process, timed in {args.rounds} alternating "
               "rounds, median of the rounds" if args.rev else f"the working tree, median of {args.rounds} rounds")
        write_section("kernels", "\n".join([
            "## Kernels and time per step (`benchmarks/bench_kernels.py`)", "", machine(), "",
            f"yue2017, batch-last scan, nothing recorded, {args.horizon:g} s at the default step; best of {args.reps} "
            f"timed runs per round; {how}. Flops: XLA's cost analysis of one compiled step, per loop (issue #15's hand count: "
            "about 2,440 as the code is written, about 1,750 essential).", "", body]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
