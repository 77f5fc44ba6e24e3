"""Every core by default: compiled calls from several threads (``workers``) against one call at a time.

XLA:CPU runs one compiled call on one core.  ``rollout_batch``, ``montecarlo.run``, CMA-ES's
population (``tune.evaluate_population``) and Adam's per-sample gradients (``tune.Gradient``)
therefore split their work into ``workers`` independent calls made from as many threads
(``sim.map_threads``; default ``sim.default_workers()``: one per core this process may use).
This script times each of them with ``workers=1`` and with the default, in one process, alternating
(``--rounds`` rounds; each entry the median of the rounds' times), and checks that the numbers are
identical.  ``--write`` puts the table into benchmarks/RESULTS.md, section "cores".

    python benchmarks/bench_workers.py [--b 256,1024,4096] [--horizon 1] [--mc-n 4096] [--rounds 5] [--write]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

from _args import positive_ints

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def _same(a: object, b: object) -> bool:
    import jax
    import numpy as np

    return all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def _cases(bs: list[int], horizon: float, mc_n: int, mc_horizon: float, workers: int) -> list[dict]:
    """(label, loop-steps per call, fn(workers) -> result) for each measured call."""
    import jax
    import jax.numpy as jnp

    import jaxdsc
    from jaxdsc import montecarlo, scenario, tune

    unc = montecarlo.default_uncertainty()
    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=horizon))
    cases = []
    for b in bs:
        batch = montecarlo.sample(sc, unc, jnp.arange(b), 0)
        cases.append({"what": f"`rollout_batch`, B = {b}, {horizon:g} s", "loop_steps": b * sc.config.steps,
                      "fn": lambda w, batch=batch: jax.block_until_ready(
                          jaxdsc.rollout_batch(batch, record=(), workers=w).integrals)})
    mc_sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=mc_horizon))
    chunk = min(1024, mc_n)
    cases.append({"what": f"`montecarlo.run`, n = {mc_n}, chunk {chunk}, {mc_horizon:g} s",
                  "loop_steps": mc_n * mc_sc.config.steps,
                  "fn": lambda w: montecarlo.run(mc_sc, None, unc, n=mc_n, chunk=chunk, workers=w).metrics})
    tr = scenario.as_float(jaxdsc.presets.yue2017(t_final=5.0, dt=5e-4))
    space = tune.GainSpace()
    train = space.explicit(montecarlo.sample(tr, unc, jnp.arange(8), 0))
    w8 = scenario.as_float(tune.CostWeights())
    u0 = tune.start_point(space, tr)
    pop = 4 + int(3 * math.log(sum(int(v.size) for v in jax.tree.leaves(u0))))  # cma's default popsize
    key = jax.random.PRNGKey(0)
    U = jax.tree.map(lambda v: v + 0.3 * jax.random.normal(key, (pop,) + v.shape, v.dtype), u0)
    cases.append({"what": f"CMA-ES generation: {pop} candidates × 8 plants, 5 s at dt 5e-4 (the tuner's default)",
                  "loop_steps": pop * 8 * tr.config.steps, "kind": "cmaes",
                  "fn": lambda w: jax.block_until_ready(tune.evaluate_population(space, U, train, w8, w))})
    adam = {k: tune.Gradient(workers=k) for k in (1, workers)}  # built once: the compiled step is cached per method
    opt0 = adam[1].init(u0)
    cases.append({"what": "Adam iteration (tape reverse mode): 8 plants, 5 s at dt 5e-4", "kind": "adam",
                  "loop_steps": 8 * tr.config.steps,
                  "fn": lambda w: adam[w].step(space, u0, opt0, train, w8)[:2]})
    for c in cases:
        c.setdefault("kind", "rollout" if "rollout" in c["what"] else "mc")
    return cases


def measure(cases: list[dict], workers: int, rounds: int) -> list[dict]:
    rows = []
    for c in cases:
        ref = c["fn"](1)  # compiles both programs and checks the numbers
        same = _same(ref, c["fn"](workers))
        times: dict[int, list[float]] = {1: [], workers: []}
        for _ in range(rounds):
            for w in (1, workers):
                t0 = time.perf_counter()
                c["fn"](w)
                times[w].append(time.perf_counter() - t0)
        t1, tw = statistics.median(times[1]), statistics.median(times[workers])
        rows.append({"what": c["what"], "t1": t1, "tw": tw, "same": same,
                     "ns1": t1 / c["loop_steps"] * 1e9, "nsw": tw / c["loop_steps"] * 1e9})
    return rows


def table(rows: list[dict], workers: int) -> str:
    lines = [f"| call | workers = 1: s (ns/loop-step) | workers = {workers}: s (ns/loop-step) | speed-up | same numbers |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['what']} | {r['t1']:.3g} ({r['ns1']:.0f}) | {r['tw']:.3g} ({r['nsw']:.0f}) | "
                     f"{r['t1'] / r['tw']:.2f}× | {'yes' if r['same'] else '**no**'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--b", type=positive_ints, default="256,1024,4096", help="rollout_batch sizes, comma-separated")
    ap.add_argument("--horizon", type=float, default=1.0, help="rollout_batch horizon (s, default step)")
    ap.add_argument("--mc-n", type=int, default=4096, help="montecarlo.run samples")
    ap.add_argument("--mc-horizon", type=float, default=2.0, help="montecarlo.run horizon (s, default step)")
    ap.add_argument("--rounds", type=int, default=5, help="alternating timing rounds (median kept)")
    ap.add_argument("--cases", default="rollout,mc,cmaes,adam", help="which calls to time (comma-separated)")
    ap.add_argument("--write", action="store_true", help="write RESULTS.md section 'cores'")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from jaxdsc import sim

    workers = sim.default_workers()
    if workers < 2:
        print("this process may use one core only: nothing to compare")
        return 0
    cases = _cases(args.b, args.horizon, args.mc_n, args.mc_horizon, workers)
    cases = [c for c in cases if c["kind"] in args.cases.split(",")]
    body = table(measure(cases, workers, args.rounds), workers)
    print(body)
    if args.write:
        from _results import machine, write_section

        write_section("cores", "\n".join([
            "## Every core by default (`benchmarks/bench_workers.py`)", "", machine(), "",
            "XLA:CPU runs one compiled call on one core; `rollout_batch`, `montecarlo.run`, CMA-ES's population and "
            "Adam's per-sample gradients split "
            f"their work into `workers` independent calls from as many threads (default: one per core, here {workers}), "
            "without `XLA_FLAGS`. One process, the two settings timed alternately, "
            f"median of {args.rounds} rounds (compilation excluded); 'same numbers': every output bit-identical.", "",
            body]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
