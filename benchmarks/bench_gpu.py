"""One script for a GPU machine (issue: GPU-shaped step): what jaxdsc does on an accelerator, in ≤ 5 min.

    pip install -e ".[cuda]"          # jax's CUDA 12 wheels
    python benchmarks/bench_gpu.py [--write] [--out DIR]

Measures, on the default JAX device (it runs on a CPU too, e.g. with tiny sizes for a check):

* the device, its memory, and the XLA flags in effect;
* forward Monte Carlo through ``montecarlo.run`` with defaults (yue2017, default uncertainty, default
  step): ``--n`` loops (default 10⁴ and 10⁵) over ``--t-final`` seconds (default 50); wall time end to end
  (compilation included, as a user meets it), loop-steps per second, peak device memory.  A chunk
  that does not fit is halved until one does (the largest that fits is reported);
* the reverse-mode gradient through the tape (``tune.batch_value_and_grad``, 10 gains) at ``--grad-b``
  loops (default 1024) over ``--grad-t`` seconds (default 50): wall, compile time, peak memory;
* kernels per RK4 step in the compiled scan (``benchmarks/_hlo.py``), and on a GPU what XLA's thunk
  sequence runs per step: its work thunks, whether the step's body is one command buffer (one CUDA-graph
  launch instead of one launch per kernel) and whether the loop itself is (``bench_gpu_compile.py``
  counts the same without a GPU).

Every measurement is first timed over ``--probe`` seconds of simulated time; when the full horizon would
not fit the ``--budget-s`` share of the run it is measured over the longest horizon that does, and the
row says so (the projected full-horizon time is then a linear extrapolation, marked as such).
Results go to ``--out``/bench_gpu.json, and with ``--write`` to benchmarks/RESULTS.md, section "gpu".
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _args import positive_ints  # noqa: E402
from bench_gpu_compile import forward, tape_problem  # noqa: E402

import jaxdsc  # noqa: E402
from jaxdsc import montecarlo, presets  # noqa: E402


def _peak_bytes() -> int | None:
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def _horizon(t_full: float, probe_s: float, wall_probe: float, budget: float, dt: float) -> float:
    """The longest horizon (a multiple of 0.01 s, at most t_full) whose run should fit ``budget``."""
    if wall_probe * t_full / probe_s <= budget:
        return t_full
    t = max(0.01, np.floor(budget / wall_probe * probe_s / 0.01) * 0.01)
    return float(min(t_full, round(t / dt) * dt))


def forward_mc(n: int, t_final: float, probe_s: float, budget: float, chunk: int) -> dict:
    """montecarlo.run with defaults over n loops; the chunk halves until it fits."""
    unc = montecarlo.default_uncertainty()
    base = presets.yue2017()
    dt = base.config.dt
    while True:
        try:
            sc = base.with_config(t_final=probe_s)
            t0 = time.perf_counter()
            montecarlo.run(sc, None, unc, n=min(chunk, n), chunk=min(chunk, n))  # compiles
            compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            montecarlo.run(sc, None, unc, n=min(chunk, n), chunk=min(chunk, n))  # one chunk, warm
            wall_probe = (time.perf_counter() - t0) * n / min(chunk, n)
            break
        except Exception as e:  # noqa: BLE001 - XLA reports running out of memory as a runtime error
            if "RESOURCE_EXHAUSTED" not in str(e) and "out of memory" not in str(e).lower() or chunk <= 1:
                raise
            chunk //= 2
    t = _horizon(t_final, probe_s, wall_probe, budget, dt)
    sc = base.with_config(t_final=t)
    t0 = time.perf_counter()
    study = montecarlo.run(sc, None, unc, n=n, chunk=min(chunk, n))
    wall = time.perf_counter() - t0
    steps = sc.config.steps
    return {"n": n, "chunk": min(chunk, n), "t_final": t, "full_horizon": t == t_final, "wall_s": wall,
            "probe_compile_s": compile_s,
            "loop_steps_per_s": n * steps / wall, "projected_full_s": wall * t_final / t,
            "diverged": int(np.sum(study.metrics["scenario"]["diverged"])), "peak_bytes": _peak_bytes()}


def gradient(b: int, t_final: float, probe_s: float, budget: float) -> dict:
    """Tape reverse-mode gradient of the batch cost at b loops over the 10 default gains."""

    def run(t: float) -> tuple[float, float]:
        vg, args = tape_problem(b, t)
        t0 = time.perf_counter()
        compiled = jax.jit(vg).lower(*args).compile()
        comp = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        return time.perf_counter() - t0, comp

    wall_probe, _ = run(probe_s)
    t = _horizon(t_final, probe_s, wall_probe, budget, presets.DEFAULT_DT)
    wall, comp = run(t)
    return {"b": b, "t_final": t, "full_horizon": t == t_final, "wall_s": wall, "compile_s": comp,
            "projected_full_s": wall * t_final / t, "peak_bytes": _peak_bytes()}


def kernels(b: int) -> dict:
    """Kernels per step of the compiled scan; on a GPU also what its thunk sequence runs (bench_gpu_compile)."""
    return forward(jaxdsc, b, 0.1, dump_thunks=jax.default_backend() == "gpu")


def report(doc: dict) -> str:
    gib = 2.0**30

    def mem(x: int | None) -> str:
        return "n/a" if x is None else f"{x / gib:.2f} GiB"

    lines = [f"Device: {doc['device']} ({doc['backend']}); memory {mem(doc['memory_bytes'])}; "
             f"XLA_FLAGS: `{doc['xla_flags'] or '(none)'}`.", "",
             "| forward Monte Carlo (`montecarlo.run`, defaults) | horizon | wall, end to end | loop-steps / s | "
             "full horizon, projected | peak memory | diverged |", "|---|---|---|---|---|---|---|"]
    for r in doc["forward"]:
        lines.append(f"| {r['n']} loops (chunk {r['chunk']}) | {r['t_final']:g} s"
                     + ("" if r["full_horizon"] else " (shortened)") + f" | {r['wall_s']:.1f} s | "
                     f"{r['loop_steps_per_s']:.3g} | {r['projected_full_s']:.0f} s | {mem(r['peak_bytes'])} | "
                     f"{r['diverged']} |")
    g = doc["gradient"]
    if g is not None:
        lines += ["", f"Tape reverse-mode gradient (`tune.batch_value_and_grad`, 10 gains), {g['b']} loops over "
                  f"{g['t_final']:g} s" + ("" if g["full_horizon"] else " (shortened)") + f": {g['wall_s']:.1f} s "
                  f"(+ {g['compile_s']:.1f} s compile; {g['projected_full_s']:.0f} s projected for the full horizon), "
                  f"peak memory {mem(g['peak_bytes'])}."]
    k = doc["kernels"]
    lines += ["", f"Kernels per RK4 step in the compiled scan at B = {k['b']}: {k['kernels']} "
              f"({', '.join(f'{a} {c}' for a, c in k['ops'].items())}); compile {k['compile_s']:.1f} s; "
              + (f"in XLA's thunk sequence {k['thunk_kernels']} work thunks per step; "
                 + ("the whole loop inside a command buffer (one CUDA graph)." if k["loop_graph"] else
                    f"the host submits {k['launches']} launch(es) per step"
                    + (" (the step's body one command buffer, a CUDA graph)." if k["body_graph"] else "."))
                 if "thunk_kernels" in k else
                 f"command buffer in the compiled program: {'yes' if k['command_buffer'] else 'no'}.")]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=positive_ints, default="10000,100000", help="Monte Carlo sizes, comma-separated")
    ap.add_argument("--t-final", type=float, default=50.0, help="simulated seconds of the Monte Carlo runs")
    ap.add_argument("--chunk", type=int, default=100_000, help="largest chunk tried (halved until it fits)")
    ap.add_argument("--grad-b", type=int, default=1024, help="loops of the gradient (0: skip it)")
    ap.add_argument("--grad-t", type=float, default=50.0, help="simulated seconds of the gradient")
    ap.add_argument("--probe", type=float, default=1.0, help="simulated seconds of each probe run")
    ap.add_argument("--budget-s", type=float, default=240.0, help="wall-clock budget of the measured runs")
    ap.add_argument("--kernels-b", type=int, default=256, help="batch of the kernel count")
    ap.add_argument("--out", type=Path, default=Path(os.environ.get("OUT", ".")), help="folder of bench_gpu.json")
    ap.add_argument("--write", action="store_true", help="write RESULTS.md section 'gpu'")
    args = ap.parse_args(argv)
    ns = args.n
    parts = len(ns) + (1 if args.grad_b else 0)
    share = args.budget_s / max(1, parts)
    dev = jax.devices()[0]
    stats = dev.memory_stats() or {}
    t0 = time.perf_counter()
    doc = {"device": dev.device_kind, "backend": jax.default_backend(), "memory_bytes": stats.get("bytes_limit"),
           "xla_flags": os.environ.get("XLA_FLAGS", ""), "jax": jax.__version__,
           "kernels": kernels(args.kernels_b),
           "forward": [forward_mc(n, args.t_final, args.probe, share, args.chunk) for n in ns],
           "gradient": gradient(args.grad_b, args.grad_t, args.probe, share) if args.grad_b else None}
    doc["wall_s"] = time.perf_counter() - t0
    from _results import finish

    finish(doc, args.out, "bench_gpu", report(doc), "gpu" if args.write else None, "## On a GPU (`benchmarks/bench_gpu.py`)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
