"""What XLA:GPU makes of jaxdsc's programs, without a GPU (issue #15: kernels per step, command buffers).

jax compiles for an NVIDIA H100 described by a target configuration (deviceless ahead-of-time
compilation): all of XLA:GPU's pipeline but autotuning runs (fusion, scheduling, code generation, the thunk
sequence the runtime would execute), nothing is executed.  It needs jax's CUDA plugin, not a GPU or a driver:

    pip install -e ".[cuda]"
    python benchmarks/bench_gpu_compile.py [--rev ff6dac5] [--b 256,1024,16384] [--write]

For jaxdsc at ``--rev`` and the working tree, compiled for the H100 and for this CPU:

* the forward scan (``sim.simulate_batch``, yue2017, 0.5 s at the default step, nothing recorded) at each
  B: kernels per RK4 step in the scan body, counted on the compiled HLO as ``bench_kernels.py`` counts
  them on the CPU (``_hlo.step_kernels``); and, on the GPU, in XLA's thunk sequence: the work thunks of
  the loop's body, whether the body is one command buffer (one CUDA-graph launch per step) and whether
  the loop itself is inside one (otherwise the host drives the iterations);
* the working tree's tuning gradient, ``bench_grad_step.py``'s problem (``tune.batch_value_and_grad``
  with the default adjoint on the d45 rung, 8 plants, 5 s at dt 5e-4) and the tape at ``--grad-b`` loops
  (``bench_gpu.py``'s): every kernel one run executes, each loop body times its trip count
  (``_hlo.kernels_run``), divided by the simulated steps.

Counts only: no time is measured (``bench_gpu.py`` measures on a GPU).  Results go to ``--out``/
bench_gpu_compile.json, and with ``--write`` to benchmarks/RESULTS.md, section "gpu-compile".
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _args import positive_ints  # noqa: E402

# An H100 SXM as XLA describes one (stream_executor's DeviceDescription), with the CUDA 12.9 runtime and driver
# and the cuDNN 9 that jax 0.10.2's CUDA wheels install.  XLA's fusion and command-buffer decisions read it (the
# driver version too: below 12.3 XLA leaves loops and conditionals out of command buffers); nothing needs the card.
H100 = """
gpu_device_info {
  threads_per_block_limit: 1024 threads_per_warp: 32 shared_memory_per_block: 49152
  shared_memory_per_core: 233472 threads_per_core_limit: 2048 core_count: 132 fpus_per_core: 128
  block_dim_limit_x: 2147483647 block_dim_limit_y: 65535 block_dim_limit_z: 65535
  memory_bandwidth: 3352320000000 l2_cache_size: 52428800 clock_rate_ghz: 1.98
  device_memory_size: 84929347584 shared_memory_per_block_optin: 232448
  cuda_compute_capability { major: 9 } registers_per_core_limit: 65536 registers_per_block_limit: 65536
  runtime_version: "12.9.0" driver_version: "12.9.0" compile_time_toolkit_version: "12.9.0" dnn_version: "9.29.0"
}
platform_name: "CUDA"
dnn_version_info { major: 9 minor: 29 }
runtime_version { major: 12 minor: 9 patch: 0 }
device_description_str: "NVIDIA H100 80GB HBM3"
"""


# XLA's default command-buffer types in jaxlib 0.10.2, and WHILE: loops may then run inside a CUDA graph (as a
# compile option the flag's "+WHILE" form is refused: the whole list is needed)
WITH_WHILE = "CONDITIONAL,CUBLAS,CUBLASLT,CUDNN,CUSTOM_CALL,DYNAMIC_SLICE_FUSION,FUSION,WHILE"


def h100() -> Any:
    """A sharding on one deviceless H100; SystemExit with the install hint when jax has no CUDA plugin."""
    import jax
    from jax.experimental import topologies

    try:
        topo = topologies.get_topology_desc(platform="cuda", target_config=H100, topology="1x1x1")
    except (NotImplementedError, RuntimeError) as e:
        raise SystemExit("bench_gpu_compile.py needs jax's CUDA plugin (pip install -e \".[cuda]\"; no GPU or "
                         f"driver needed), and must be started with it installed: {e}") from e
    mesh = topologies.make_mesh(topo, (1,), ("d",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def compile_for(fn: Any, args: tuple, sharding: Any | None = None, dump_thunks: bool = False,
                options: dict | None = None) -> tuple[Any, str | None, float]:
    """(compiled, its thunk sequence or None, compile s) of ``jit(fn)(*args)``: for the default device when
    ``sharding`` is None, else for the device of ``sharding`` with the arguments as abstract values.  With
    ``dump_thunks``, XLA dumps the compilation into a temporary folder (its time is in the compile s) and
    the thunk sequence after XLA's thunk passes is read from it (XLA:GPU writes one; XLA:CPU does not, and
    then it is None).  ``options``: more XLA compile options (debug options by name)."""
    import jax
    import jax.numpy as jnp

    if sharding is not None:
        args = jax.tree.map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x), sharding=sharding),
                            args)
    with tempfile.TemporaryDirectory() as dump:
        t0 = time.perf_counter()
        opts = ({"xla_dump_to": dump, "xla_dump_hlo_pass_re": "^$"} if dump_thunks else {}) | (options or {})
        c = jax.jit(fn).lower(*args).compile(opts or None)
        secs = time.perf_counter() - t0
        files = sorted(Path(dump).glob("*thunk_sequence_after_thunk_passes.txt"))
        thunks = files[-1].read_text() if files else None
    return c, thunks, secs


def forward(pkg: Any, b: int, horizon: float, sharding: Any | None = None, dump_thunks: bool = False) -> dict:
    """Kernels per step of ``pkg``'s compiled forward scan at B = ``b`` (for ``sharding``'s device, or the
    default one); with a thunk sequence (a GPU), also what it runs per step (``_hlo.step_thunks``)."""
    from _hlo import step_kernels, step_thunks

    sc = pkg.scenario.as_float(pkg.presets.yue2017(t_final=horizon))
    fn, args = (lambda s: pkg.sim.simulate_batch(s, ()).integrals.iz1), (pkg.scenario.broadcast(sc, b),)
    c, thunks, secs = compile_for(fn, args, sharding, dump_thunks)
    row = {"b": b, "compile_s": secs, **step_kernels(c.as_text())}
    if thunks is not None:
        loop = step_thunks(thunks)
        row |= {"thunk_kernels": loop["kernels"], "launches": loop["launches"], "body_graph": loop["body_graph"],
                "loop_graph": loop["loop_graph"]}
    elif dump_thunks and sharding is not None:
        raise RuntimeError("XLA wrote no thunk sequence for the GPU compilation")
    if sharding is not None:  # the same with loops allowed into command buffers
        thunks = compile_for(fn, args, sharding, True, {"xla_gpu_enable_command_buffer": WITH_WHILE})[1]
        row["loop_graph_with_while"] = step_thunks(thunks)["loop_graph"]
    return row


def tape_problem(b: int, t_final: float) -> tuple[Any, tuple]:
    """The tape reverse-mode gradient of the batch cost over the 10 default gains (the tape at every size,
    not the one-pass default) and its arguments (u, b perturbed yue2017 plants over t_final s, weights);
    ``bench_gpu.py`` times it."""
    import jax.numpy as jnp

    from jaxdsc import montecarlo, presets, scenario, tune

    space = tune.GainSpace(names=tune.DEFAULT_TUNED)
    sc = scenario.as_float(presets.yue2017(t_final=t_final))
    batch = montecarlo.sample(sc, montecarlo.default_uncertainty(), jnp.arange(b), 0)
    return (tune.batch_value_and_grad(space, tune.TAPE),
            (space.to_unconstrained(sc.gains), batch, scenario.as_float(tune.CostWeights())))


def gradients(grad_b: int, sharding: Any | None) -> list[dict]:
    """Kernels per simulated step of the working tree's tuning gradient (``bench_grad_step.problem``: d45, 8
    plants, 5 s at dt 5e-4, the default adjoint) and of the tape at ``grad_b`` loops (:func:`tape_problem`,
    0.5 s; skipped when 0)."""
    import bench_grad_step
    from _hlo import kernels_run

    import jaxdsc

    space, steps, args = bench_grad_step.problem(jaxdsc, "d45", 8, 5.0, 5e-4)
    programs = [("tuning gradient", 8, steps, jaxdsc.tune.batch_value_and_grad(space, objective="log"), args)]
    if grad_b:
        vg, args = tape_problem(grad_b, 0.5)
        programs.append(("tape gradient", grad_b, args[1].config.steps, vg, args))
    rows = []
    for what, b, steps, fn, args in programs:
        c, _, secs = compile_for(fn, args, sharding)
        rows.append({"what": what, "b": b, "steps": steps, "kernels_per_step": kernels_run(c.as_text()) / steps,
                     "compile_s": secs})
    return rows


def report(doc: dict) -> str:
    rev = doc["rev"]
    arrow = f" ({rev} → now)" if rev else ""
    lines = [f"yue2017, batch-last scan, nothing recorded, {doc['horizon']:g} s at the default step. Compiled, not run: "
             "the H100 is a target description (deviceless ahead-of-time compilation through jax's CUDA plugin: "
             "XLA:GPU's fusion, scheduling, code generation and thunk passes run, without autotuning); the CPU is "
             "this machine's. Kernels per step: the work instructions of the scan body's compiled HLO (as "
             "`bench_kernels.py` counts them; on the H100 the same as the work thunks of the loop's body in XLA's "
             "thunk sequence unless the cell says otherwise). Launches per step: what the host submits per step "
             "in the thunk sequence, a command buffer (one CUDA graph) counting one. \"With WHILE\": compiled again with "
             "WHILE added to XLA's command-buffer types (`xla_gpu_enable_command_buffer`; not a default). H100 "
             "compile time includes writing XLA's dump.", "",
             f"| B | kernels / step, CPU{arrow} | kernels / step, H100{arrow} | H100 launches per step | "
             "step body one command buffer | loop inside a command buffer (with WHILE) | compile CPU / H100 (s) |",
             "|---|---|---|---|---|---|---|"]

    def pair(key: str, i: int, target: str) -> str:
        now = doc["now"][target][i][key]
        return f"{doc['before'][target][i][key]} → {now}" if rev else f"{now}"

    for i, (c, g) in enumerate(zip(doc["now"]["cpu"], doc["now"]["h100"], strict=True)):
        thunks = "" if g["thunk_kernels"] == g["kernels"] else f" (thunks {g['thunk_kernels']})"
        lines.append(f"| {g['b']} | {pair('kernels', i, 'cpu')} | {pair('kernels', i, 'h100')}{thunks} | {g['launches']} | "
                     f"{'yes' if g['body_graph'] else 'no'} | {'yes' if g['loop_graph'] else 'no'} "
                     f"({'yes' if g['loop_graph_with_while'] else 'no'}) | "
                     f"{c['compile_s']:.1f} / {g['compile_s']:.1f} |")
    lines += ["", "Gradients of the working tree, kernels one run executes (each loop body times its trip count) per "
              "simulated step: the tuning gradient is `bench_grad_step.py`'s problem (the d45 rung, 8 plants, 5 s at "
              "dt 5e-4, the default adjoint), the tape `bench_gpu.py`'s (10 gains, 0.5 s at the default step):", "",
              "| program | B | kernels / step, CPU | kernels / step, H100 |", "|---|---|---|---|"]
    for c, g in zip(doc["grad"]["cpu"], doc["grad"]["h100"], strict=True):
        lines.append(f"| {c['what']} | {c['b']} | {c['kernels_per_step']:.0f} | {g['kernels_per_step']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rev", default="ff6dac5", help="git revision beside the working tree ('' for none)")
    ap.add_argument("--b", type=positive_ints, default="256,1024,16384", help="batch sizes of the forward scan, comma-separated")
    ap.add_argument("--horizon", type=float, default=0.5, help="simulated seconds of the forward scan")
    ap.add_argument("--grad-b", type=int, default=1024, help="loops of the tape gradient (0: skip it)")
    ap.add_argument("--out", type=Path, default=Path(os.environ.get("OUT", ".")), help="folder of the json")
    ap.add_argument("--write", action="store_true", help="write RESULTS.md section 'gpu-compile'")
    args = ap.parse_args(argv)
    # Before jax starts: the CPU is the default backend (there is no GPU to run on) and the CUDA plugin
    # loads although no driver answers its version check.
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")
    import jax

    import jaxdsc

    bs = args.b
    sharding = h100()
    t0 = time.perf_counter()
    doc: dict[str, Any] = {"rev": args.rev or None, "horizon": args.horizon, "jax": jax.__version__}
    with tempfile.TemporaryDirectory() as tmp:
        pkgs = {"now": jaxdsc}
        if args.rev:
            from bench_kernels import _import_rev

            pkgs["before"] = _import_rev(args.rev, tmp)
        for name, pkg in pkgs.items():
            doc[name] = {t: [forward(pkg, b, args.horizon, s, dump_thunks=s is not None) for b in bs]
                         for t, s in (("cpu", None), ("h100", sharding))}
    doc["grad"] = {t: gradients(args.grad_b, s) for t, s in (("cpu", None), ("h100", sharding))}
    doc["wall_s"] = time.perf_counter() - t0
    from _results import finish

    finish(doc, args.out, "bench_gpu_compile", report(doc), "gpu-compile" if args.write else None,
           "## Compiled for a GPU, without one (`benchmarks/bench_gpu_compile.py`)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
