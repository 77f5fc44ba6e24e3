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
import importlib.util
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _results import machine, write_section  # noqa: I001

import jaxdsc
from jaxdsc import montecarlo, presets, runs, scenario, tune


def evaluate_designs(sc: jaxdsc.Scenario, designs: dict[str, jaxdsc.Gains], n: int, seed: int,
                     chunk: int) -> dict[str, dict[str, float]]:
    """Default cost (the evaluation cost: exact peak), RMS z1, share with max|v| <= M, p99 / largest
    max|v| and divergences of every design on the same ``n`` perturbed plants
    (``montecarlo.default_uncertainty``, ``seed``), full horizon."""
    # the acceptance is judged on the *default* cost (M = 25), whatever weights the run trained with
    w = scenario.as_float(tune.CostWeights())
    M = float(w.v_limit)
    unc = montecarlo.default_uncertainty()

    @jax.jit
    def evaluate(batch: jaxdsc.Scenario, g: jaxdsc.Gains) -> tuple:
        # one batch-last scan (same numbers as vmapping tune.tracking_cost)
        gb = scenario.broadcast(g, batch.x0.shape[0])
        return tune.batch_tracking_cost(batch, gb, w, jaxdsc.Direct(), exact=True)  # the evaluation cost

    res = {}
    for name, g in designs.items():
        js, rms, vmax, div = [], [], [], []
        for c0 in range(0, n, chunk):
            idx = jnp.arange(c0, min(c0 + chunk, n))
            batch = scenario.as_float(montecarlo.sample(sc, unc, idx, seed))
            j, aux = evaluate(batch, scenario.as_float(g))
            js.append(np.asarray(j))
            rms.append(np.asarray(aux["rms_z1"]))
            vmax.append(np.asarray(aux["max_v"]))
            div.append(np.asarray(aux["diverged"]))
        js, rms, vmax, div = map(np.concatenate, (js, rms, vmax, div))
        res[name] = dict(cost=float(js.mean()), rms=float(np.mean(rms[~div])) if (~div).any() else float("nan"),
                         frac_v=float(np.mean(vmax <= M)), div=int(div.sum()),
                         v99=float(np.percentile(vmax, 99)), vmax=float(vmax.max()))
    return res


def _design(doc: dict, fields: dict, sc: jaxdsc.Scenario, where: str) -> jaxdsc.Gains:
    """One design of a run's gains.json, read and checked by the library's one reader."""
    return runs.design_from_fields(runs.tuned_fields({**doc, "tuned": fields}, where, doc.get("controller", "dsc")),
                                   sc, where).gains


def _cli_defaults() -> dict[str, float]:
    """The tuning CLI's defaults of the flags the method column shows (read from its parser, so they
    cannot drift from it); a flag at its default is left out of the column."""
    spec = importlib.util.spec_from_file_location("optimize_gains", Path(__file__).parents[1] / "tuning" / "optimize_gains.py")
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    a = cli.build_parser().parse_args([])
    return {"--batch": a.batch, "--horizon": a.horizon, "--iters": a.iters, "--patience": a.patience,
            "--v-limit": a.v_limit, "--v-margin": a.v_margin}


def compare_runs(run_dirs: list[str], n: int, seeds: list[int], chunk: int, section: str) -> None:
    """One row per run folder (its tuned design; the paper's gains once), each on the same held-out
    samples: the evidence table behind the CLI's defaults."""
    docs = {r: runs.load_run(r, "--compare") for r in run_dirs}
    defaults = _cli_defaults()
    presets_used = {d["preset"] for d in docs.values()}
    if len(presets_used) != 1:
        raise SystemExit(f"--compare: runs of different presets {sorted(presets_used)}")
    sc = scenario.as_float(presets.get(presets_used.pop()))
    designs = {"paper": sc.gains, **{r: _design(d, d["tuned"], sc, r) for r, d in docs.items()}}
    t0 = time.perf_counter()
    res = {s: evaluate_designs(sc, designs, n, s, chunk) for s in seeds}
    wall = time.perf_counter() - t0
    rows = []
    for name in designs:
        d = docs.get(name)
        if d is None:
            how, train, its = "the preset's gains", "", ""
        else:
            st, opt = d["settings"], d["optimisation"]
            method = runs.method_of(st)
            # runs written before the method bookkeeping record no d: count the tuned scalars (gains only)
            dim = opt.get("d") or sum(int(np.size(d["tuned"][k])) for k in d["tuned_names"])
            mseed = st.get("method_options", {}).get("seed", st["seed"])
            how = (f"{method}, d = {dim}, seed {st['seed']}" + (f", --method-seed {mseed}" if mseed != st["seed"] else "")
                   + (f", lr {st['lr']}" if method == "adam" else "")
                   + (f", smooth {st['smooth']}" if st.get("smooth") else "")
                   + (f", --reject {st['reject']:g}" if st.get("reject") else "")
                   + (", from --init" if st.get("init") else "")
                   + "".join(f", {flag} {v}" for flag, v in (("--batch", st.get("batch")), ("--horizon", st.get("horizon")),
                                                              ("--iters", st.get("iters")),
                                                              ("--patience", st.get("patience")),
                                                              ("--v-margin", st.get("v_margin", 0.0)),
                                                              ("--popsize", st.get("method_options", {}).get("popsize")),
                                                              ("--v-limit", st.get("weights", {}).get("v_limit")))
                             if v is not None and v != defaults.get(flag)))
            tt = d["costs"]["train"]["tuned"]  # the training objective (runs before 2026-12-21 record it as cost)
            train = f"{tt.get('objective', tt['cost']):.4g}"
            its = f"{opt['iterations']} ({opt['stopped_by']})"
            if "wall_s_iterations" in opt:  # runs written before the wall-clock bookkeeping have no times
                its += f", {opt['wall_s_iterations']:.0f} s + {opt['compile_s']:.0f} s"
        per = [res[s][name] for s in seeds]
        rows.append(f"| `{name}` | {how} | {train} | {its} | " + " / ".join(f"{r['cost']:.4g}" for r in per) + " | "
                    + " / ".join(f"{r['rms'] / res[s]['paper']['rms']:.3f}" for s, r in zip(seeds, per, strict=True))
                    + " | " + " / ".join(f"{100 * r['frac_v']:.1f} %" for r in per) + " | "
                    + " / ".join(f"{r['v99']:.4g}" for r in per) + " | " + " / ".join(str(r["div"]) for r in per) + " |")
    body = "\n".join([
        f"## Defaults of the tuning CLI (`benchmarks/bench_tuning.py --compare`, section {section!r})",
        "",
        machine(),
        "",
        f"Held-out: {len(seeds)} samples of {n} perturbed plants (montecarlo.default_uncertainty, seeds "
        f"{', '.join(map(str, seeds))}), {sc.config.t_final:g} s at dt {sc.config.dt:g}; the evaluation cost "
        "(default weights, the peak term on the exact max|v|; docs/methods.md); every "
        f"design on the same plants. Evaluation wall time {wall:.0f} s. Training: each run's own plants "
        "(its seed; 8 over 5 s at dt 5e-4 unless the method column says otherwise); wall = iterations + compilation.",
        "",
        "| run | method | training cost | iterations (stop), wall | held-out mean cost | RMS z1 ÷ paper's | "
        "share max abs v <= 25 | p99 max abs v | diverged |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows,
    ])
    print(body)
    write_section(section, body)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", help="output folder of tuning/optimize_gains.py (with gains.json)")
    ap.add_argument("--compare", nargs="+", metavar="DIR",
                    help="instead of --run: evaluate the tuned design of each run folder on the same held-out samples "
                         "(--seeds) and write RESULTS.md section --section")
    ap.add_argument("--seeds", type=int, nargs="+", default=[12345, 23456], help="held-out samples of --compare")
    ap.add_argument("--section", default="defaults", help="RESULTS.md section written by --compare")
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--chunk", type=int, default=256)
    args = ap.parse_args()
    if args.compare:
        compare_runs(args.compare, args.n, args.seeds, args.chunk, args.section)
        return
    if not args.run:
        ap.error("give --run DIR or --compare DIR [DIR ...]")
    d = runs.load_run(args.run, "--run")
    sc = scenario.as_float(presets.get(d["preset"], controller=d.get("controller", "dsc")))
    designs = {"paper": sc.gains}
    if d.get("start"):  # a run started from an earlier run's gains (optimize_gains.py --init)
        designs["start (--init)"] = _design(d, d["start"], sc, args.run)
    designs[runs.method_of(d["settings"])] = _design(d, d["tuned"], sc, args.run)
    if d.get("baseline"):
        designs["random search"] = _design(d, d["baseline"], sc, args.run)
    M = float(tune.CostWeights().v_limit)
    rows = []
    t0 = time.perf_counter()
    res = evaluate_designs(sc, designs, args.n, args.seed, args.chunk)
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
        f"{sc.config.t_final:g} s at dt {sc.config.dt:g}; the evaluation cost (default weights, exact peak); "
        f"M = {M:g}. Evaluation wall time {wall:.0f} s.",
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
