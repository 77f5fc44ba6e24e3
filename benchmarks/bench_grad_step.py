"""Kernels and time of one tuning gradient, beside a git revision in one process (issue #13: what a gradient
iteration costs against a CMA-ES generation; issue #15: kernels per step).

The problem is the methods comparison's (``bench_methods.py``): one rung of ``tune.LADDER`` (default d45) on
B perturbed yue2017 plants, ``--horizon`` s at ``--dt``.  For each package (jaxdsc at ``--rev`` and the working
tree) and each B:

* the gradient ``tune.batch_value_and_grad(space, objective="log")`` with the package's *default* adjoint, and
  the exact forward batch cost ``tune.batch_cost(space, exact=True)``;
* kernels per simulated step: every kernel the compiled program executes in one run (each loop body times its
  trip count: ``_hlo.kernels_run``), divided by the steps, so a gradient's forward, recomputation and
  backward loops are counted together;
* XLA's temporary allocation (``compiled.memory_analysis()``);
* time: ``--rounds`` rounds, alternating package by package, of ``--reps`` runs each; the median of the
  rounds' bests.

    python benchmarks/bench_grad_step.py --rev e3495f5 [--b 8,64,256] [--rung d45] [--write]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from _args import positive_ints  # noqa: E402


def problem(pkg: Any, rung: str, b: int, horizon: float, dt: float) -> tuple[Any, int, tuple]:
    """The methods comparison's training problem in package ``pkg``: (the rung's GainSpace, steps, the
    arguments (u, train, weights) of its batch cost and gradient), b perturbed yue2017 plants of draw 0."""
    import jax
    import jax.numpy as jnp

    presets, scenario, tune, montecarlo = pkg.presets, pkg.scenario, pkg.tune, pkg.montecarlo
    space = tune.GainSpace.ladder(rung)
    sc = scenario.as_float(presets.yue2017(dt=dt, t_final=horizon))
    train = space.explicit(montecarlo.sample(sc, montecarlo.default_uncertainty(), jnp.arange(b), 0))
    u = tune.start_point(space, jax.tree.map(lambda x: x[0], train))
    return space, sc.config.steps, (u, train, tune.CostWeights())


def _programs(pkg: Any, rung: str, bs: list[int], horizon: float, dt: float) -> list[dict]:
    import jax
    from _hlo import kernels_run

    tune = pkg.tune
    rows = []
    for b in bs:
        space, steps, (u, train, w) = problem(pkg, rung, b, horizon, dt)
        row = {"b": b, "steps": steps, "args": (u, train, w), "best": {"grad": [], "fwd": []}}
        for what, f in (("grad", tune.batch_value_and_grad(space, objective="log")),
                        ("fwd", tune.batch_cost(space, exact=True))):
            t0 = time.perf_counter()
            c = jax.jit(f).lower(u, train, w).compile()
            row[f"{what}_compile_s"] = time.perf_counter() - t0
            row[f"{what}_kernels"] = kernels_run(c.as_text()) / steps
            row[f"{what}_temp_mb"] = c.memory_analysis().temp_size_in_bytes / 1e6
            row[what] = c
            jax.block_until_ready(c(u, train, w))
        rows.append(row)
    return rows


def measure(pkgs: list[Any], rung: str, bs: list[int], horizon: float, dt: float, reps: int,
            rounds: int) -> list[list[dict]]:
    import jax

    progs = [_programs(p, rung, bs, horizon, dt) for p in pkgs]
    for _ in range(rounds):
        for rows in progs:
            for r in rows:
                for what in ("grad", "fwd"):
                    best = float("inf")
                    for _ in range(reps):
                        t0 = time.perf_counter()
                        jax.block_until_ready(r[what](*r["args"]))
                        best = min(best, time.perf_counter() - t0)
                    r["best"][what].append(best)
    return [[{k: v for k, v in r.items() if k not in ("grad", "fwd", "args", "best")}
             | {f"{w}_s": statistics.median(r["best"][w]) for w in ("grad", "fwd")} for r in rows] for rows in progs]


def table(before: list[dict], now: list[dict], rev: str) -> str:
    lines = [f"| B | gradient kernels / step ({rev} → now) | gradient s ({rev} → now) | speed-up | gradient ÷ forward "
             "| forward kernels / step | XLA temp MB |", "|---|---|---|---|---|---|---|"]
    for o, r in zip(before, now, strict=True):
        lines.append(f"| {r['b']} | {o['grad_kernels']:.0f} → {r['grad_kernels']:.0f} | {o['grad_s']:.3f} → "
                     f"{r['grad_s']:.3f} | {o['grad_s'] / r['grad_s']:.2f}× | {o['grad_s'] / o['fwd_s']:.1f} → "
                     f"{r['grad_s'] / r['fwd_s']:.1f} | {o['fwd_kernels']:.0f} → {r['fwd_kernels']:.0f} | "
                     f"{o['grad_temp_mb']:.0f} → {r['grad_temp_mb']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rev", required=True, help="the git revision measured beside the working tree")
    ap.add_argument("--b", type=positive_ints, default="8,64,256", help="batch sizes, comma-separated")
    ap.add_argument("--rung", default="d45", help="the design space (tune.LADDER)")
    ap.add_argument("--horizon", type=float, default=5.0)
    ap.add_argument("--dt", type=float, default=5e-4)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--write", action="store_true", help="write RESULTS.md section 'grad-step'")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from bench_kernels import _import_rev

    import jaxdsc

    bs = args.b
    with tempfile.TemporaryDirectory() as tmp:
        before, now = measure([_import_rev(args.rev, tmp), jaxdsc], args.rung, bs, args.horizon, args.dt, args.reps,
                              args.rounds)
    body = table(before, now, args.rev)
    print(body)
    if args.write:
        from _results import machine, write_section

        write_section("grad-step", "\n".join([
            "## One tuning gradient, before and after (`benchmarks/bench_grad_step.py`)", "", machine(), "",
            f"Rung {args.rung} of the ladder, B perturbed yue2017 plants, {args.horizon:g} s at dt {args.dt:g} s (the "
            "methods comparison's training problem); `tune.batch_value_and_grad(space, objective='log')` with each "
            f"package's default adjoint, and the exact forward batch cost. Revision {args.rev} and the working tree "
            f"compiled in one process, timed in {args.rounds} alternating rounds of {args.reps} runs, median of the "
            "rounds' bests. Kernels per step: every kernel one run executes (loop bodies times their trip counts) ÷ "
            "the steps.", "", body]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
