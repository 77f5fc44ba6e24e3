"""Monte Carlo throughput and memory (issue: Monte Carlo studies).

Runs ``jaxdsc.montecarlo.run`` on the yue2017 preset with the default uncertainty and reports
wall time, samples/s, closed-loop seconds simulated per wall second and peak RSS; each
configuration runs in its own subprocess so peak memory is per configuration.

    python benchmarks/bench_montecarlo.py --configs 512:50:512,2048:1:1024,8192:1:1024
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from _results import machine, write_section  # noqa: I001

CHILD = r"""
import json, resource, sys, time
import jaxdsc
from jaxdsc import montecarlo
n, horizon, chunk = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
sc = jaxdsc.presets.yue2017(t_final=horizon)
unc = montecarlo.default_uncertainty()
t0 = time.perf_counter()
montecarlo.run(sc, None, unc, n=chunk, seed=1, chunk=chunk)  # compile + warm-up
t1 = time.perf_counter()
st = montecarlo.run(sc, None, unc, n=n, seed=0, chunk=chunk)
t2 = time.perf_counter()
print(json.dumps({"n": n, "horizon": horizon, "chunk": chunk, "dt": sc.config.dt, "warmup_s": t1 - t0,
                  "wall_s": t2 - t1, "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "div_rate": st.summary["scenario"]["divergence_rate"]}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="512:50:512,2048:1:1024,8192:1:1024", help="n:horizon:chunk triples")
    args = ap.parse_args()
    rows = []
    for cfg in args.configs.split(","):
        n, h, c = cfg.split(":")
        out = subprocess.run([sys.executable, "-c", CHILD, n, h, c], capture_output=True, text=True,
                             env=dict(os.environ), check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        steps = r["n"] * round(r["horizon"] / r["dt"])
        rows.append(f"| {r['n']} | {r['horizon']:g} | {r['chunk']} | {r['wall_s']:.1f} | {r['n'] / r['wall_s']:.3g} | "
                    f"{r['n'] * r['horizon'] / r['wall_s']:.3g} | {steps / r['wall_s']:.3g} | {r['rss_mb']:.0f} | "
                    f"{r['div_rate']:.3f} |")
        print(rows[-1], flush=True)
    body = "\n".join([
        "## Monte Carlo studies (`benchmarks/bench_montecarlo.py`)",
        "",
        machine(),
        "",
        f"`montecarlo.run`, yue2017 preset, default uncertainty, dt 2.5e-4 (default), metrics only; measured "
        f"{time.strftime('%Y-%m-%d')}; after a warm-up run of one chunk (compile); peak RSS of the whole process.",
        "",
        "| N | horizon (s) | chunk | wall (s) | samples/s | closed-loop s per wall s | steps/s | peak RSS (MB) "
        "| divergence rate |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        "Target of the issue: >= 5,000 closed-loop seconds per wall second on 2 cores (10^4 x 50 s in ~100 s).",
    ])
    print(body)
    write_section("montecarlo", body)


if __name__ == "__main__":
    main()
