"""Acceptance check of the gain tuner (issue: gain tuning), from a finished tuning run.

Evaluates the paper's gains, the gradient-tuned gains and the random-search baseline of
``DIR/gains.json`` on ``--n`` held-out perturbed plants (seed ``--seed``, not the training
seed) over the full horizon at the default step, and reports the default cost, RMS z1, the
share of trajectories with max|v| <= M, and how many closed-loop simulations the gradient
method needed to reach the baseline's final training cost.

    python tuning/optimize_gains.py --baseline --out runs/tune
    python benchmarks/bench_tuning.py --run runs/tune --n 256
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _results import machine, write_section  # noqa: I001

import jaxdsc
from jaxdsc import montecarlo, presets, scenario, tune


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="output folder of tuning/optimize_gains.py (with gains.json)")
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--chunk", type=int, default=256)
    args = ap.parse_args()
    d = json.loads((Path(args.run) / "gains.json").read_text())
    sc = scenario.as_float(presets.get(d["preset"]))
    designs = {"paper": sc.gains}
    if d.get("start"):  # a run started from an earlier run's gains (optimize_gains.py --init)
        designs["start (--init)"] = tune.gains_from_dict(d["start"], sc.gains)
    designs["gradient"] = tune.gains_from_dict(d["tuned"], sc.gains)
    if d.get("baseline"):
        designs["random search"] = tune.gains_from_dict(d["baseline"], sc.gains)
    # the acceptance is judged on the *default* cost (M = 25), whatever weights the run trained with
    w = scenario.as_float(tune.CostWeights())
    M = float(w.v_limit)
    unc = montecarlo.default_uncertainty()

    @jax.jit
    def evaluate(batch: jaxdsc.Scenario, g: jaxdsc.Gains) -> tuple:
        # one batch-last scan (same numbers as vmapping tune.tracking_cost)
        gb = scenario.broadcast(g, batch.x0.shape[0])
        return tune.batch_tracking_cost(batch, gb, w, checkpoint=False)

    rows, res = [], {}
    t0 = time.perf_counter()
    for name, g in designs.items():
        js, rms, vmax, div = [], [], [], []
        for c0 in range(0, args.n, args.chunk):
            idx = jnp.arange(c0, min(c0 + args.chunk, args.n))
            batch = scenario.as_float(montecarlo.sample(sc, unc, idx, args.seed))
            j, aux = evaluate(batch, scenario.as_float(g))
            js.append(np.asarray(j))
            rms.append(np.asarray(aux["rms_z1"]))
            vmax.append(np.asarray(aux["max_v"]))
            div.append(np.asarray(aux["diverged"]))
        js, rms, vmax, div = map(np.concatenate, (js, rms, vmax, div))
        res[name] = dict(cost=float(js.mean()), rms=float(np.mean(rms[~div])) if (~div).any() else float("nan"),
                         frac_v=float(np.mean(vmax <= M)), div=int(div.sum()),
                         v99=float(np.percentile(vmax, 99)), vmax=float(vmax.max()))
    wall = time.perf_counter() - t0
    base = res["paper"]["cost"]
    for name, r in res.items():
        rows.append(f"| {name} | {r['cost']:.4g} | {100 * (1 - r['cost'] / base):+.1f} % | {r['rms']:.5f} | "
                    f"{r['rms'] / res['paper']['rms']:.3f} | {100 * r['frac_v']:.1f} % | {r['v99']:.4g} | "
                    f"{r['vmax']:.4g} | {r['div']} |")
    # simulations to reach the baseline's final training cost
    log = [json.loads(line) for line in (Path(args.run) / "log.jsonl").read_text().splitlines() if line.strip()]
    trace = d.get("baseline_trace") or []
    batch_n = int(d["settings"]["batch"])
    reach = ""
    if trace:
        target = float(trace[-1])
        hit = next((r["iter"] + 1 for r in log if r["cost"] <= target), None)
        reach = (f"Random search's final training cost {target:.4g} after {len(trace)} batch evaluations "
                 f"({len(trace) * batch_n} forward simulations); the gradient method "
                 + (f"reached it after {hit} iterations ({hit * batch_n} forward+reverse simulations)."
                    if hit else f"never reached it in {len(log)} iterations (best {min(r['cost'] for r in log):.4g})."))
    body = "\n".join([
        "## Gain tuning acceptance (`benchmarks/bench_tuning.py`)",
        "",
        machine(),
        "",
        "Tuning run: " + ", ".join(f"{k} {d['settings'][k]}" for k in ("batch", "horizon", "dt", "iters", "lr", "mode",
                                                                        "objective", "seed", "tune") if k in d["settings"])
        + (f"; started from the tuned gains of {d['init']} (--init)" if d.get("init") else "")
        + f"; training weights {d['settings'].get('weights')} (full settings in the run's gains.json).",
        "",
        f"Held-out: {args.n} perturbed plants (montecarlo.default_uncertainty, seed {args.seed}), "
        f"{sc.config.t_final:g} s at dt {sc.config.dt:g}; default cost weights; M = {M:g}. Evaluation wall time {wall:.0f} s.",
        "",
        "| gains | mean cost | reduction vs paper | mean RMS z1 | RMS z1 / paper's | share with max abs v <= M | "
        "p99 of max abs v | largest max abs v | diverged |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        reach,
    ])
    print(body)
    write_section("tuning", body)


if __name__ == "__main__":
    main()
