"""Monte Carlo throughput and memory (issue: Monte Carlo studies).

Runs ``jaxdsc.montecarlo.run`` on the yue2017 preset with the default uncertainty and reports
wall time, samples/s, closed-loop seconds simulated per wall second and peak RSS; each
configuration runs in its own subprocess so peak memory is per configuration.  A fourth field
``devices`` > 1 splits the host into that many XLA CPU devices
(``--xla_force_host_platform_device_count``) and runs ``montecarlo.run(..., shard=True)``: one
chunk per device per call, each device on its own thread.  A fifth field sets ``workers`` (chunks in
flight from as many threads; default: the library's default, one per core ÷ devices); rows of runs
from before ``workers`` existed show 1.

    python benchmarks/bench_montecarlo.py --configs 256:50:256,10000:0.1:1024,100000:0.1:1024
    python benchmarks/bench_montecarlo.py --configs 512:5:256:1,512:5:256:2,512:5:256:1:1

Every run is appended to ``benchmarks/mc_runs.jsonl``; the RESULTS.md section shows the latest run
of each (N, horizon, chunk, devices), so adding a row never needs the others rerun.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from _results import machine, write_section  # noqa: I001

CHILD = r"""
import json, resource, sys, time
import jaxdsc
from jaxdsc import montecarlo
n, horizon, chunk, devices = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
workers = jaxdsc.sim.check_workers(int(sys.argv[5]) if sys.argv[5] else None, devices)
sc = jaxdsc.presets.yue2017(t_final=horizon)
unc = montecarlo.default_uncertainty()
shard = devices > 1
t0 = time.perf_counter()
montecarlo.run(sc, None, unc, n=chunk * devices, seed=1, chunk=chunk, shard=shard)  # compile + warm-up
t1 = time.perf_counter()
st = montecarlo.run(sc, None, unc, n=n, seed=0, chunk=chunk, shard=shard, workers=workers)
t2 = time.perf_counter()
print(json.dumps({"n": n, "horizon": horizon, "chunk": chunk, "devices": devices, "workers": workers, "dt": sc.config.dt,
                  "warmup_s": t1 - t0, "date": time.strftime("%Y-%m-%d"),
                  "wall_s": t2 - t1, "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "div_rate": st.summary["scenario"]["divergence_rate"]}))
"""


RUNS = Path(__file__).resolve().parent / "mc_runs.jsonl"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="256:50:256,10000:0.1:1024,100000:0.1:1024",
                    help="n:horizon:chunk[:devices[:workers]] tuples")
    ap.add_argument("--render", action="store_true", help="only rebuild the RESULTS.md section from mc_runs.jsonl")
    args = ap.parse_args()
    if not args.render:
        for cfg in args.configs.split(","):
            n, h, c, *d = cfg.split(":")
            dev = d[0] if d else "1"
            workers = d[1] if len(d) > 1 else ""
            env = dict(os.environ)
            if int(dev) > 1:
                env["XLA_FLAGS"] = " ".join(filter(None, [env.get("XLA_FLAGS"),
                                                          f"--xla_force_host_platform_device_count={dev}"]))
            out = subprocess.run([sys.executable, "-c", CHILD, n, h, c, dev, workers], capture_output=True, text=True,
                                 env=env, check=True)
            r = json.loads(out.stdout.strip().splitlines()[-1])
            with open(RUNS, "a") as f:
                f.write(json.dumps(r) + "\n")
            print(json.dumps(r), flush=True)
    render()


def render() -> None:
    latest: dict[tuple, dict] = {}
    for line in RUNS.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            latest[(r["n"], r["horizon"], r["chunk"], r.get("devices", 1), r.get("workers", 1))] = r
    rows = []
    for key in sorted(latest, key=lambda k: (k[1] < 1, k[0], k[3], k[2], k[4])):
        r = latest[key]
        steps = r["n"] * round(r["horizon"] / r["dt"])
        rows.append(f"| {r['n']} | {r['horizon']:g} | {r['chunk']} | {r.get('devices', 1)} | {r.get('workers', 1)} | "
                    f"{r['wall_s']:.1f} | "
                    f"{r['n'] / r['wall_s']:.3g} | {r['n'] * r['horizon'] / r['wall_s']:.3g} | "
                    f"{steps / r['wall_s']:.3g} | {r['rss_mb']:.0f} | {r['div_rate']:.3f} | {r.get('date', '')} |")
    body = "\n".join([
        "## Monte Carlo studies (`benchmarks/bench_montecarlo.py`)",
        "",
        machine(),
        "",
        "`montecarlo.run`, yue2017 preset, default uncertainty, dt 2.5e-4 (default), metrics only; after a warm-up "
        "run (compile); peak RSS of the whole process. devices > 1: the host split into that many XLA CPU devices, "
        "`shard=True`. workers: chunks in flight from as many threads (`montecarlo.run(workers=)`, default one per "
        "core ÷ devices; the runs before it existed ran one chunk at a time). Raw data: `benchmarks/mc_runs.jsonl`.",
        "",
        "| N | horizon (s) | chunk | devices | workers | wall (s) | samples/s | closed-loop s per wall s | steps/s | "
        "peak RSS (MB) | divergence rate | date |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        "Target of the issue: >= 5,000 closed-loop seconds per wall second on 2 cores (10^4 x 50 s in ~100 s); "
        "see the roofline section for why this step cannot reach it on this machine.",
    ])
    print(body)
    write_section("montecarlo", body)


if __name__ == "__main__":
    main()
