"""Gradient cost benchmark (issue: gain tuning).

For each (B, horizon): wall time of the forward cost and of its reverse-mode gradient
(nested checkpointing, levels = 3) and forward-mode gradient (jacfwd) w.r.t. the default
tuned gains, and XLA's predicted temporary memory (``compiled.memory_analysis()``, which
PERF_NOTES found accurate to ~0.5 GB).  ``--predict`` adds compile-only memory predictions
for B = 1024 over the full 50 s horizon at the default step.

    python benchmarks/bench_grad.py [--configs 1:1.0,64:1.0] [--predict]
"""

from __future__ import annotations

import argparse
import time

import jax.numpy as jnp
from _results import machine, timed, write_section  # noqa: I001

import jaxdsc
from jaxdsc import montecarlo, scenario, tune


def build(b: int, horizon: float, dt: float | None = None) -> tuple:
    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=horizon, **({"dt": dt} if dt else {})))
    batch = scenario.as_float(montecarlo.sample(sc, montecarlo.default_uncertainty(), jnp.arange(b), 0))
    space = tune.GainSpace()
    u = space.to_unconstrained(sc.gains)
    return sc, batch, space, u, scenario.as_float(tune.CostWeights())


def measure(b: int, horizon: float, modes: tuple[str, ...]) -> list[str]:
    sc, batch, space, u, w = build(b, horizon)
    rows = []
    fwd = tune.batch_cost(space)
    c = fwd.lower(u, batch, w).compile()
    t_f = timed(c, u, batch, w, reps=1)
    mem_f = c.memory_analysis().temp_size_in_bytes / 1e9
    rows.append(f"| {b} | {horizon:g} | forward cost | {t_f:.3f} | 1.0 | {mem_f:.3f} |")
    for mode in modes:
        vg = tune.batch_value_and_grad(space, mode)
        t0 = time.perf_counter()
        cg = vg.lower(u, batch, w).compile()
        tc = time.perf_counter() - t0
        t_g = timed(cg, u, batch, w, reps=1)
        mem = cg.memory_analysis().temp_size_in_bytes / 1e9
        rows.append(f"| {b} | {horizon:g} | {mode} gradient (compile {tc:.1f} s) | {t_g:.3f} | {t_g / t_f:.1f} | {mem:.3f} |")
        print(rows[-1], flush=True)
    return rows


def predict(b: int, horizon: float) -> str:
    sc, batch, space, u, w = build(b, horizon)
    cg = tune.batch_value_and_grad(space, "reverse").lower(u, batch, w).compile()
    mem = cg.memory_analysis().temp_size_in_bytes / 1e9
    return f"| {b} | {horizon:g} | {sc.config.steps} | {mem:.2f} |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="1:1.0,64:1.0", help="B:horizon pairs")
    ap.add_argument("--modes", default="reverse,forward")
    ap.add_argument("--predict", action="store_true")
    args = ap.parse_args()
    rows = []
    for cfg in args.configs.split(","):
        b, h = cfg.split(":")
        rows += measure(int(b), float(h), tuple(args.modes.split(",")))
    body = [
        "## Gradient cost (`benchmarks/bench_grad.py`)",
        "",
        machine(),
        "",
        f"Cost = tune.tracking_cost with default weights; gradient w.r.t. {len(tune.DEFAULT_TUNED)} gain groups "
        f"({', '.join(tune.DEFAULT_TUNED)}; 10 scalars); perturbed plants from montecarlo.default_uncertainty(); "
        "default step 2.5e-4; wall time after compile; memory = XLA temp allocation.",
        "",
        "| B | horizon (s) | what | wall (s) | × forward | temp memory (GB) |",
        "|---|---|---|---|---|---|",
        *rows,
    ]
    if args.predict:
        body += ["", "Predicted reverse-mode memory at scale (compile only):", "",
                 "| B | horizon (s) | steps | temp memory (GB) |", "|---|---|---|---|",
                 predict(1024, 50.0)]
    text = "\n".join(body)
    print(text)
    write_section("grad", text)


if __name__ == "__main__":
    main()
