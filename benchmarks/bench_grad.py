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
          chunk: int = 500) -> dict:
    import jax.numpy as jnp
    from _results import peak_rss_mb, timed  # noqa: I001

    import jaxdsc
    from jaxdsc import montecarlo, scenario, tune

    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=horizon))
    batch = scenario.as_float(montecarlo.sample(sc, montecarlo.default_uncertainty(), jnp.arange(b), 0))
    space = tune.GainSpace(names=GRAD_NAMES)
    u = space.to_unconstrained(sc.gains)
    w = scenario.as_float(tune.CostWeights())
    if what == "forward":
        fn = tune.batch_cost(space)
    elif what == "jacfwd":
        raise SystemExit("'jacfwd' rows are the superseded batch-first forward mode; time 'jvp'")
    else:  # 'reverse' or 'jvp'
        mode = "forward" if what == "jvp" else "reverse"
        fn = tune.batch_value_and_grad(space, mode, micro_batch=mb if mode == "reverse" else None, levels=levels,
                                       scheme=scheme, chunk=chunk)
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
    with open(RUNS, "a") as f:
        f.write(json.dumps(out) + "\n")
    return out


def spawn(what: str, b: int, horizon: float, mb: int | None, levels: int, run: bool, scheme: str = "tape",
          chunk: int = 500) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child",
           json.dumps([what, b, horizon, mb, levels, run, scheme, chunk])]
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
                spawn("jvp", b, h, None, args.levels, True)
        for cfg in filter(None, args.predict.split(",")):
            b, h, mb = _parse(cfg)
            spawn("reverse", b, h, mb, args.levels, False, args.scheme, args.chunk)
    render()


def _key(r: dict) -> tuple:
    scheme = r.get("scheme", "nested")  # rows before the tape scheme were nested checkpointing
    detail = (r["levels"], 0) if scheme == "nested" else (0, r.get("chunk", 0))
    return (r["b"], r["horizon"], {"forward": 0, "reverse": 1, "jacfwd": 2, "jvp": 3}[r["what"]], r["mb"] or 0,
            scheme, *detail, "wall_s" in r)  # a compile-only prediction does not replace a timed run


def _how(r: dict) -> str:
    """How a reverse-mode row checkpointed time."""
    how = (f"nested checkpoints, levels {r['levels']}" if r.get("scheme", "nested") == "nested"
           else f"tape, chunk {r['chunk']}")
    return how + (f", micro-batch {r['mb']}" if r["mb"] else "")


def render() -> None:
    from _results import machine, write_section  # noqa: I001

    latest: dict[tuple, dict] = {}
    fwd: dict[tuple, dict] = {}  # forward passes by (B, horizon, date): ratios only within one day's machine
    for line in RUNS.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            latest[_key(r)] = r
            if r["what"] == "forward" and "wall_s" in r:
                fwd[(r["b"], r["horizon"], r.get("date"))] = r
    runs = [r for r in latest.values() if "wall_s" in r]
    preds = [r for r in latest.values() if "wall_s" not in r and r["what"] == "reverse"]
    runs += [r for r in fwd.values() if r not in runs and any(
        q["b"] == r["b"] and q["horizon"] == r["horizon"] and q.get("date") == r.get("date") and q["what"] != "forward"
        for q in runs)]  # an older forward row stays while a gradient row of its day refers to it
    rows = []
    for r in sorted(runs, key=lambda r: (_key(r), r.get("date", ""))):
        f = fwd.get((r["b"], r["horizon"], r.get("date")))
        ratio = f"{r['wall_s'] / f['wall_s']:.1f}" if f else "–"
        how = {"forward": "–", "jacfwd": "vmap(jacfwd), batch-first (superseded)",
               "jvp": "sim.simulate_batch_jvp, 10 tangents",
               "reverse": _how(r)}[r["what"]]
        what = {"forward": "forward cost", "reverse": "reverse-mode gradient", "jacfwd": "forward-mode gradient",
                "jvp": "forward-mode gradient"}[r["what"]]
        rows.append(f"| {r['b']} | {r['horizon']:g} | {what} | {how} | {r['compile_s']:.1f} | {r['wall_s']:.2f} | {ratio} | "
                    f"{r['temp_gb']:.3f} | {r['peak_rss_mb']:.0f} | {r.get('date', '')} |")
    body = [
        "## Gradient cost (`benchmarks/bench_grad.py`)",
        "",
        machine(),
        "",
        f"Cost = `tune.tracking_cost` with default weights, mean over B perturbed plants "
        f"(`montecarlo.default_uncertainty()`), default step 2.5e-4 s; gradient w.r.t. {len(GRAD_NAMES)} "
        f"gain groups ({', '.join(GRAD_NAMES)}; 10 scalars). Each row is a fresh process: wall time of one "
        "call after compilation (best of 2 when short), XLA temp allocation, and the process's peak RSS (which "
        "includes the compiler's own memory). \"× forward\" divides by the forward pass timed on the same day "
        "(rows dated 2026-12-14 ran on an AMD EPYC, later ones on an Intel Xeon @ 2.00GHz, both 2 cores). "
        "Raw data: `benchmarks/grad_runs.jsonl`.",
        "",
        "| B | horizon (s) | what | how | compile (s) | wall (s) | × forward | XLA temp (GB) | peak RSS (MB) | date |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *rows,
    ]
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
