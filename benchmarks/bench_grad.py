"""Gradient cost benchmark (issues: gain tuning, benchmarks item 3).

For each configuration B:horizon[:micro_batch], in a fresh child process each (so the peak RSS is
that measurement's own): wall time of the forward batch cost (``tune.batch_cost``), of its
reverse-mode gradient (``tune.batch_value_and_grad``: ring-buffer custom VJP; time stored as a
tape of node samples with ``--scheme tape`` (default, ``--chunk`` steps per recomputed segment)
or as nested checkpoints with ``--scheme nested --levels``; optional micro-batching) and
optionally of the forward-mode gradient (one batch-last pass with a tangent per tuned scalar; rows
labelled "vmap(jacfwd)" are the earlier, batch-first implementation); XLA's temporary allocation
(``compiled.memory_analysis()``) and the child's peak RSS.  ``--predict`` adds compile-only memory
predictions (no run) for the configurations given there.

    python benchmarks/bench_grad.py --configs 1:50,256:50,1024:50:128 --forward-mode-max-b 1 \\
        --predict 1024:50,1024:50:128,1024:50:64
    python benchmarks/bench_grad.py --configs 256:50 --what jvp --forward-mode-max-b 256
    python benchmarks/bench_grad.py --configs 1024:50:256 --what forward,jvp --forward-mode-max-b 1024

The last one times forward mode at B = 1024 as four parts of 256 samples, each in its own process (about 30 min
each on 2 cores): forward mode couples no samples, so the parts are the batch (the same work as
``tune.batch_value_and_grad(space, jaxdsc.Forward(), micro_batch=256)``), the row's wall time is their sum, and rerunning
the command after an interruption runs only the parts not yet in ``grad_runs.jsonl`` for this CPU model.

Timings are one run after compilation (the long ones take minutes; short ones: best of 2).
Every measurement is appended to ``benchmarks/grad_runs.jsonl``; the RESULTS.md section is rendered
from the latest entry of each (what, B, horizon, micro-batch, scheme), so a long configuration never
has to be rerun to fix another row (``--render`` rebuilds the section from the file alone).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RUNS = HERE / "grad_runs.jsonl"
# the gains differentiated in every row (fixed, so rows of different dates stay comparable: the
# tuner's default set, tune.DEFAULT_TUNED, may grow)
GRAD_NAMES = ("lam", "tau", "gamma", "sigma_theta", "sigma_beta", "sigma_c", "sigma_eps")


def _parse(cfg: str) -> tuple[int, float, int | None]:
    parts = cfg.split(":")
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"config {cfg!r}: expected B:horizon[:micro_batch]")
    return int(parts[0]), float(parts[1]), (int(parts[2]) if len(parts) == 3 else None)


def child(what: str, b: int, horizon: float, mb: int | None, levels: int, run: bool, scheme: str = "tape",
          chunk: int = 500, offset: int = 0, part_of: int | None = None) -> dict:
    """One measurement on the samples offset, ..., offset + b - 1 (a part of a larger batch when offset > 0)."""
    import jax.numpy as jnp
    from _results import cpu_model, peak_rss_mb, timed  # noqa: I001

    import jaxdsc
    from jaxdsc import montecarlo, scenario, tune

    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=horizon))
    batch = scenario.as_float(montecarlo.sample(sc, montecarlo.default_uncertainty(),
                                                     jnp.arange(offset, offset + b), 0))
    space = tune.GainSpace(names=GRAD_NAMES)
    u = space.to_unconstrained(sc.gains)
    w = scenario.as_float(tune.CostWeights())
    if what == "forward":
        fn = tune.batch_cost(space)
    elif what == "jacfwd":
        raise SystemExit("'jacfwd' rows are the superseded batch-first forward mode; time 'jvp'")
    else:  # 'reverse' or 'jvp'
        if what == "jvp":
            fn = tune.batch_value_and_grad(space, jaxdsc.Forward())
        else:
            adj = jaxdsc.Tape(chunk=chunk) if scheme == "tape" else jaxdsc.Nested(levels=levels)
            fn = tune.batch_value_and_grad(space, adj, micro_batch=mb)
    t0 = time.perf_counter()
    comp = fn.lower(u, batch, w).compile()
    t_compile = time.perf_counter() - t0
    mem = comp.memory_analysis().temp_size_in_bytes / 1e9
    out = {"what": what, "b": b, "horizon": horizon, "mb": mb, "levels": levels, "scheme": scheme, "chunk": chunk,
           "compile_s": t_compile,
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
    out["date"] = time.strftime("%Y-%m-%d")
    out["offset"] = offset
    out["cpu"] = cpu_model()
    if part_of is not None:
        out["part_of"] = part_of
    with open(RUNS, "a") as f:
        f.write(json.dumps(out) + "\n")
    return out


def spawn(what: str, b: int, horizon: float, mb: int | None, levels: int, run: bool, scheme: str = "tape",
          chunk: int = 500, offset: int = 0, part_of: int | None = None) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child",
           json.dumps([what, b, horizon, mb, levels, run, scheme, chunk, offset, part_of])]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=HERE)
    if proc.returncode != 0:
        raise RuntimeError(f"child {what} B={b} failed:\n{proc.stderr[-3000:]}")
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    print(json.dumps(row), flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="1:1.0,64:1.0", help="comma-separated B:horizon[:micro_batch]")
    ap.add_argument("--scheme", default="tape", choices=("tape", "nested"),
                    help="reverse-mode time checkpointing: tape of node samples, or nested checkpoints")
    ap.add_argument("--chunk", type=int, default=500, help="steps per recomputed segment of --scheme tape")
    ap.add_argument("--levels", type=int, default=3, help="nesting depth of --scheme nested")
    ap.add_argument("--forward-mode-max-b", type=int, default=1,
                    help="also time forward-mode gradients for B up to this (0: never)")
    ap.add_argument("--what", default="forward,reverse,jvp",
                    help="which of forward (cost), reverse, jvp (forward-mode gradient) to time")
    ap.add_argument("--predict", default="", help="compile-only memory predictions, B:horizon[:micro_batch]")
    ap.add_argument("--render", action="store_true", help="only rebuild the RESULTS.md section from grad_runs.jsonl")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        print(json.dumps(child(*json.loads(args.child))))
        return

    if not args.render:
        for cfg in args.configs.split(","):
            b, h, mb = _parse(cfg)
            whats = args.what.split(",")
            if "forward" in whats:
                spawn("forward", b, h, None, args.levels, True)
            if "reverse" in whats:
                spawn("reverse", b, h, mb, args.levels, True, args.scheme, args.chunk)
            if "jvp" in whats and b <= args.forward_mode_max_b:
                if mb is None or mb >= b:
                    spawn("jvp", b, h, None, args.levels, True)
                else:
                    _jvp_parts(b, h, mb, args.levels)
        for cfg in filter(None, args.predict.split(",")):
            b, h, mb = _parse(cfg)
            spawn("reverse", b, h, mb, args.levels, False, args.scheme, args.chunk)
    render()


def _rows() -> list[dict]:
    return [json.loads(line) for line in RUNS.read_text().splitlines() if line.strip()] if RUNS.exists() else []


def _jvp_parts(b: int, horizon: float, mb: int, levels: int) -> None:
    """Forward-mode gradient of B = b samples as b / mb parts of mb samples, each in its own process.

    Forward mode has no cross-sample coupling, so a micro-batched run is the sum of its parts; a part
    already in grad_runs.jsonl from this CPU model is not rerun, so an interrupted run resumes (the
    B = mb row of the same horizon is part 0)."""
    from _results import cpu_model  # noqa: I001

    if b % mb:
        raise SystemExit(f"forward-mode micro-batch {mb} must divide B = {b}")
    done = _jvp_parts_by_offset(_rows()).get((mb, horizon, cpu_model()), {})
    for off in range(0, b, mb):
        if off in done:
            print(f"part at offset {off} already measured on this CPU", flush=True)
        else:
            spawn("jvp", mb, horizon, None, levels, True, offset=off, part_of=b)


def _jvp_parts_by_offset(runs: list[dict]) -> dict[tuple, dict[int, dict]]:
    """Timed forward-mode rows that record their CPU, as {(B, horizon, cpu): {offset: row}} (later lines win)."""
    by: dict[tuple, dict[int, dict]] = {}
    for r in runs:
        if r["what"] == "jvp" and "wall_s" in r and r.get("cpu"):
            by.setdefault((r["b"], r["horizon"], r["cpu"]), {})[r.get("offset", 0)] = r
    return by


def _jvp_aggregates(runs: list[dict]) -> tuple[list[dict], list[str]]:
    """Rows for the micro-batched forward-mode runs whose parts are all measured on one CPU model
    (wall time: the sum of the parts; compile: their mean; memory: their maximum), and a note for
    each one still incomplete."""
    by = _jvp_parts_by_offset(runs)
    targets = sorted({(r["part_of"], r["b"], r["horizon"], r["cpu"]) for r in runs if r.get("part_of")})
    rows, notes = [], []
    for b, mb, horizon, cpu in targets:
        got = by.get((mb, horizon, cpu), {})
        ps = [got[o] for o in range(0, b, mb) if o in got]
        if len(ps) == b // mb:
            rows.append({"what": "jvp", "b": b, "horizon": horizon, "mb": mb, "parts": len(ps), "cpu": cpu,
                         "levels": ps[0]["levels"], "compile_s": sum(p["compile_s"] for p in ps) / len(ps),
                         "wall_s": sum(p["wall_s"] for p in ps), "temp_gb": max(p["temp_gb"] for p in ps),
                         "peak_rss_mb": max(p["peak_rss_mb"] for p in ps), "date": max(p["date"] for p in ps),
                         "steps": ps[0]["steps"]})
        else:
            notes.append(f"Forward-mode gradient, B = {b} over {horizon:g} s in parts of {mb} ({cpu}): "
                         f"{len(ps)} of {b // mb} parts measured ({sum(p['wall_s'] for p in ps):.0f} s so far); "
                         f"`--configs {b}:{horizon:g}:{mb} --what jvp --forward-mode-max-b {b}` resumes it.")
    return rows, notes


def _key(r: dict) -> tuple:
    scheme = r.get("scheme", "nested")  # rows before the tape scheme were nested checkpointing
    detail = (r["levels"], 0) if scheme == "nested" else (0, r.get("chunk", 0))
    return (r["b"], r["horizon"], {"forward": 0, "reverse": 1, "jacfwd": 2, "jvp": 3}[r["what"]], r["mb"] or 0,
            scheme, *detail, r.get("offset", 0), "wall_s" in r)  # a compile-only prediction does not replace a timed run


def _how(r: dict) -> str:
    """How a gradient row was computed."""
    if r["what"] == "jacfwd":
        return "vmap(jacfwd), batch-first (superseded)"
    if r["what"] == "jvp":
        return "sim.simulate_batch_jvp, 10 tangents" + (
            f", micro-batch {r['mb']} ({r['parts']} processes, wall = sum)" if r.get("parts") else "")
    how = (f"nested checkpoints, levels {r['levels']}" if r.get("scheme", "nested") == "nested"
           else f"tape, chunk {r['chunk']}")
    return how + (f", micro-batch {r['mb']}" if r["mb"] else "")


# CPU models of the rows written before the child recorded its own (from the sections' headers)
LEGACY_CPU = {"2026-12-14": "AMD EPYC", "2026-12-16": "Intel(R) Xeon(R) Processor @ 2.00GHz"}


def _cpu(r: dict) -> str:
    return r.get("cpu") or LEGACY_CPU.get(r.get("date", ""), "?")


def _short_cpu(cpu: str) -> str:
    return cpu.replace("(R)", "").replace(" Processor", "").replace("  ", " ")


def _forward_for(r: dict, fwd: list[dict]) -> dict | None:
    """The forward pass a gradient row is divided by: same B, horizon and CPU model, the latest."""
    same = [f for f in fwd if f["b"] == r["b"] and f["horizon"] == r["horizon"] and _cpu(f) == _cpu(r)]
    return same[-1] if same else None


def render() -> None:
    from _results import machine, write_section  # noqa: I001

    every = _rows()
    latest: dict[tuple, dict] = {}
    for r in every:
        latest[_key(r)] = r
    fwd = [r for r in every if r["what"] == "forward" and "wall_s" in r]
    agg, notes = _jvp_aggregates(every)
    runs = [r for r in latest.values() if "wall_s" in r and r["what"] != "forward" and not r.get("offset")] + agg
    preds = [r for r in latest.values() if "wall_s" not in r and r["what"] == "reverse"]
    used = {id(f) for f in (_forward_for(r, fwd) for r in runs) if f is not None}
    runs += [f for f in fwd if id(f) in used]  # the forward passes the ratios refer to
    rows = []
    for r in sorted(runs, key=lambda r: (_key(r), r.get("date", ""), _cpu(r))):
        f = _forward_for(r, fwd) if r["what"] != "forward" else None
        ratio = "1.0" if r["what"] == "forward" else (f"{r['wall_s'] / f['wall_s']:.1f}" if f else "–")
        how = "–" if r["what"] == "forward" else _how(r)
        what = {"forward": "forward cost", "reverse": "reverse-mode gradient", "jacfwd": "forward-mode gradient",
                "jvp": "forward-mode gradient"}[r["what"]]
        rows.append(f"| {r['b']} | {r['horizon']:g} | {what} | {how} | {r['compile_s']:.1f} | {r['wall_s']:.2f} | {ratio} | "
                    f"{r['temp_gb']:.3f} | {r['peak_rss_mb']:.0f} | {r.get('date', '')} | {_short_cpu(_cpu(r))} |")
    body = [
        "## Gradient cost (`benchmarks/bench_grad.py`)",
        "",
        machine(),
        "",
        f"Cost = `tune.tracking_cost` with default weights, mean over B perturbed plants "
        f"(`montecarlo.default_uncertainty()`), default step 2.5e-4 s; gradient w.r.t. {len(GRAD_NAMES)} "
        f"gain groups ({', '.join(GRAD_NAMES)}; 10 scalars). Each row is a fresh process: wall time of one "
        "call after compilation (best of 2 when short), XLA temp allocation, and the process's peak RSS (which "
        "includes the compiler's own memory). \"× forward\" divides by the latest forward pass of the same B "
        "and horizon on the same CPU model (all 2-core machines; \"Intel Xeon\" without a clock in its model name "
        "ran at 2.6 GHz). A micro-batched forward-mode row is the sum of its parts, each run in its own process "
        "(forward mode couples no samples, so the parts are the batch; an interrupted run resumes at the first "
        "missing part). Raw data: `benchmarks/grad_runs.jsonl`.",
        "",
        "| B | horizon (s) | what | how | compile (s) | wall (s) | × forward | XLA temp (GB) | peak RSS (MB) | date "
        "| CPU |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        *rows,
    ]
    if notes:
        body += [""] + notes
    if preds:
        body += ["", "Predicted reverse-mode temporary memory (compile only, `memory_analysis()`):", "",
                 "| B | horizon (s) | steps | how | XLA temp (GB) |", "|---|---|---|---|---|"]
        body += [f"| {p['b']} | {p['horizon']:g} | {p['steps']} | {_how(p)} | {p['temp_gb']:.2f} |"
                 for p in sorted(preds, key=_key)]
    text = "\n".join(body)
    print(text)
    write_section("grad", text)


if __name__ == "__main__":
    main()
