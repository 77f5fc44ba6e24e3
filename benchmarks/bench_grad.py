"""Gradient cost benchmark (issues: gain tuning, benchmarks item 3).

For each configuration B:horizon[:micro_batch], in a fresh child process each (so the peak RSS is
that measurement's own): wall time of the forward batch cost (``tune.batch_cost``), of its
reverse-mode gradient (``tune.batch_value_and_grad``: ring-buffer custom VJP, per-step
checkpoint of the RK stages, nested time checkpointing with ``--levels``, optional
micro-batching) and optionally of the forward-mode gradient (jacfwd); XLA's temporary
allocation (``compiled.memory_analysis()``) and the child's peak RSS.  ``--predict`` adds
compile-only memory predictions (no run) for the configurations given there.

    python benchmarks/bench_grad.py --configs 1:50,256:50,1024:50:128 --forward-mode-max-b 1 \\
        --predict 1024:50,1024:50:128,1024:50:64

Timings are one run after compilation (the long ones take minutes; short ones: best of 2).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _parse(cfg: str) -> tuple[int, float, int | None]:
    parts = cfg.split(":")
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"config {cfg!r}: expected B:horizon[:micro_batch]")
    return int(parts[0]), float(parts[1]), (int(parts[2]) if len(parts) == 3 else None)


def child(what: str, b: int, horizon: float, mb: int | None, levels: int, run: bool) -> dict:
    import jax.numpy as jnp
    from _results import peak_rss_mb, timed  # noqa: I001

    import jaxdsc
    from jaxdsc import montecarlo, scenario, tune

    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=horizon))
    batch = scenario.as_float(montecarlo.sample(sc, montecarlo.default_uncertainty(), jnp.arange(b), 0))
    space = tune.GainSpace()
    u = space.to_unconstrained(sc.gains)
    w = scenario.as_float(tune.CostWeights())
    if what == "forward":
        fn = tune.batch_cost(space)
    else:
        fn = tune.batch_value_and_grad(space, what, micro_batch=mb, levels=levels)
    t0 = time.perf_counter()
    comp = fn.lower(u, batch, w).compile()
    t_compile = time.perf_counter() - t0
    mem = comp.memory_analysis().temp_size_in_bytes / 1e9
    out = {"what": what, "b": b, "horizon": horizon, "mb": mb, "levels": levels, "compile_s": t_compile,
           "temp_gb": mem, "steps": sc.config.steps}
    if run:
        long = b * sc.config.steps > 2e7
        if long:
            t0 = time.perf_counter()
            res = comp(u, batch, w)
            float(res[0])
            out["wall_s"] = time.perf_counter() - t0
        else:
            out["wall_s"] = timed(comp, u, batch, w, reps=2)
        out["peak_rss_mb"] = peak_rss_mb()
    return out


def spawn(what: str, b: int, horizon: float, mb: int | None, levels: int, run: bool) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps([what, b, horizon, mb, levels, run])]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=HERE)
    if proc.returncode != 0:
        raise RuntimeError(f"child {what} B={b} failed:\n{proc.stderr[-3000:]}")
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    print(json.dumps(row), flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="1:1.0,64:1.0", help="comma-separated B:horizon[:micro_batch]")
    ap.add_argument("--levels", type=int, default=3, help="nesting depth of the time checkpointing")
    ap.add_argument("--forward-mode-max-b", type=int, default=1,
                    help="also time forward-mode (jacfwd) gradients for B up to this (0: never)")
    ap.add_argument("--predict", default="", help="compile-only memory predictions, B:horizon[:micro_batch]")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        what, b, h, mb, levels, run = json.loads(args.child)
        print(json.dumps(child(what, b, h, mb, levels, run)))
        return

    from _results import machine, write_section  # noqa: I001
    from jaxdsc import tune

    rows = []
    for cfg in args.configs.split(","):
        b, h, mb = _parse(cfg)
        fwd = spawn("forward", b, h, None, args.levels, True)
        rows.append(f"| {b} | {h:g} | forward cost | – | {fwd['compile_s']:.1f} | {fwd['wall_s']:.3f} | 1.0 | "
                    f"{fwd['temp_gb']:.3f} | {fwd['peak_rss_mb']:.0f} |")
        modes = ["reverse"] + (["forward"] if b <= args.forward_mode_max_b else [])
        for mode in modes:
            g = spawn(mode, b, h, mb if mode == "reverse" else None, args.levels, True)
            how = (f"levels {args.levels}" + (f", micro-batch {mb}" if mb and mode == "reverse" else "")
                   if mode == "reverse" else "jacfwd")
            rows.append(f"| {b} | {h:g} | {mode}-mode gradient | {how} | {g['compile_s']:.1f} | {g['wall_s']:.3f} | "
                        f"{g['wall_s'] / fwd['wall_s']:.1f} | {g['temp_gb']:.3f} | {g['peak_rss_mb']:.0f} |")
    preds = []
    for cfg in filter(None, args.predict.split(",")):
        b, h, mb = _parse(cfg)
        p = spawn("reverse", b, h, mb, args.levels, False)
        preds.append(f"| {b} | {h:g} | {p['steps']} | {mb or '–'} | {args.levels} | {p['temp_gb']:.2f} |")
    body = [
        "## Gradient cost (`benchmarks/bench_grad.py`)",
        "",
        machine(),
        "",
        f"Cost = `tune.tracking_cost` with default weights, mean over B perturbed plants "
        f"(`montecarlo.default_uncertainty()`), default step 2.5e-4 s; gradient w.r.t. {len(tune.DEFAULT_TUNED)} "
        f"gain groups ({', '.join(tune.DEFAULT_TUNED)}; 10 scalars). Each row is a fresh process: wall time of one "
        "call after compilation (best of 2 when short), XLA temp allocation, and the process's peak RSS.",
        "",
        "| B | horizon (s) | what | how | compile (s) | wall (s) | × forward | XLA temp (GB) | peak RSS (MB) |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows,
    ]
    if preds:
        body += ["", "Predicted reverse-mode temporary memory (compile only, `memory_analysis()`):", "",
                 "| B | horizon (s) | steps | micro-batch | levels | XLA temp (GB) |", "|---|---|---|---|---|---|", *preds]
    text = "\n".join(body)
    print(text)
    write_section("grad", text)


if __name__ == "__main__":
    main()
