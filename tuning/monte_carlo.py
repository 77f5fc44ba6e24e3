"""Monte Carlo robustness study of the paper's gains (and optionally tuned gains) on one preset.

    python tuning/monte_carlo.py --out results/mc --n 1024 --t-final 10
    python tuning/monte_carlo.py --out results/mc --gains results/tune/gains.json --n 4096 --resume

Every design is run on the *same* samples (common random numbers: sample i's perturbation
depends only on (seed, parameter path, i)), so paired differences are meaningful.

Files written into ``--out`` (all atomically), by :func:`jaxdsc.montecarlo.write_study`: ``summary.json``
(settings, per-design summary with a Wilson interval for the divergence rate, paired tuned-vs-paper
comparison, parameter sensitivities, worst samples, how the envelopes were obtained; a resumed study
writes the same file as an uninterrupted one), ``metrics_<design>.npz``, ``params.npz``,
``kept_<design>.npz``, ``envelopes.npz``, the figures ``envelope``, ``histograms``, ``scatter``, and
``checkpoint.npz`` (the state after the last finished chunk, by :func:`jaxdsc.montecarlo.save`, for
``--resume``; a checkpoint of an older jaxdsc is refused).  One writer per ``--out`` (a second one is
refused).  Envelopes rest on all samples when n × (record points) ≤ ``--envelope-max-values``, else on
the ``--keep-random`` uniformly drawn samples.

Exit status: 0 done, 2 bad arguments or an invalid scenario / uncertainty spec, 3 stopped early
(``--stop-after-chunks``, a testing hook that simulates an interruption after a checkpoint).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxdsc._cli import int_at_least as _int_at_least
from jaxdsc._cli import nonneg_float as _nonneg_float
from jaxdsc._cli import positive_float as _positive_float

PROG = "tuning/monte_carlo.py"
CHECKPOINT = "checkpoint.npz"
FORMATS = ("png", "pdf", "svg")


class _Stopped(Exception):
    """Raised from the chunk callback by --stop-after-chunks."""


# ----------------------------------------------------------------------------------------------
# argument parsing
# ----------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description=(
            "Monte Carlo robustness study: simulate n perturbed closed loops (uncertainty spec: "
            "--uncertainty, default the preset's: jaxdsc.montecarlo.preset_uncertainty) for the preset's paper gains "
            "and, with --gains, the tuned gains on the same samples; write per-sample metrics (NPZ), "
            "summary.json and figures (tracking-error envelopes, metric histograms, metric vs the most "
            "influential parameter).  Resumable (--resume) from the checkpoint written after every chunk."
        ),
        epilog="See the module docstring (files written, how envelopes are computed).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--preset", default="yue2017", help="jaxdsc.presets name (yue2017, yue2017-literal, third_order)")
    p.add_argument("--controller", choices=("dsc", "backstepping", "pid"), default="dsc",
                   help="dsc: the paper's design; backstepping: exact virtual-control derivatives by AD; pid: the "
                        "PID baseline (jaxdsc.controllers); 'paper' is then the preset's gains for it")
    p.add_argument("--gains", type=Path, default=None, metavar="FILE",
                   help="gains.json from the tuner: its 'tuned' entry (a dict of Gains fields; missing fields "
                        "keep the paper's values) is compared with the preset's gains")
    p.add_argument("--n", type=_int_at_least(1), default=256, help="number of samples")
    p.add_argument("--chunk", type=_int_at_least(1), default=256,
                   help="samples per compiled call (capped at n; the last chunk is padded)")
    p.add_argument("--seed", type=_int_at_least(0), default=0, help="random seed of the samples")
    p.add_argument("--uncertainty", type=Path, default=None, metavar="FILE",
                   help="JSON or TOML file {path: {kind, a, b, mode, clip}} (see jaxdsc.montecarlo.Uncertainty)")
    p.add_argument("--t-final", type=_positive_float, default=None, metavar="T",
                   help="horizon in seconds (default: the preset's)")
    p.add_argument("--dt", type=_positive_float, default=None, help="RK4 step in seconds (default: the preset's)")
    p.add_argument("--noise", type=_nonneg_float, default=0.0, metavar="STD",
                   help="measurement noise on y: standard deviation (units of y; 0 = none); each sample gets its "
                        "own stream from --seed (vary it with an uncertainty entry 'noise.std')")
    p.add_argument("--noise-dt", type=_positive_float, default=None, metavar="S",
                   help="sample-and-hold period of the noise in seconds (default 1 ms; a multiple of dt)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory (created)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/checkpoint.npz (same settings required); starts afresh if none")
    p.add_argument("--force", action="store_true", help="discard an existing checkpoint in OUT and start over")
    p.add_argument("--shard", action="store_true",
                   help="run one chunk per local device in each compiled call (jax.sharding; same numbers as "
                        "unsharded, so a study may be resumed with or without it)")
    p.add_argument("--cpu-devices", type=_int_at_least(0), default=0, metavar="N",
                   help="on the CPU, split the host into N XLA devices and shard over them (each device runs on "
                        "its own core: 1.9x the throughput on 2 cores); 0 (default): one per core, except with "
                        "--distributed or when XLA_FLAGS already sets a device count; 1: off")
    p.add_argument("--keep-worst", type=_int_at_least(0), default=5, metavar="K",
                   help="keep the records of the K worst samples per design (by rms_z1_late)")
    p.add_argument("--keep-random", type=_int_at_least(0), default=100, metavar="K",
                   help="keep the records of K uniformly drawn samples (envelopes of large studies)")
    p.add_argument("--envelope-dt", type=_positive_float, default=None, metavar="S",
                   help="spacing of the z1 record grid, a multiple of dt dividing t_final (default: the "
                        "finest multiple of dt giving <= 501 points)")
    p.add_argument("--envelope-max-values", type=_int_at_least(0), default=4_000_000, metavar="V",
                   help="keep z1 of all samples when n x (record points) <= V; else only the kept samples'")
    p.add_argument("--format", choices=FORMATS, default="png", help="figure format")
    d = p.add_argument_group("multi-process / multi-host (jax.distributed; see docs/scaling.md)")
    d.add_argument("--distributed", action="store_true",
                   help="join a jax.distributed job: calls jax.distributed.initialize() (with the options below, "
                        "or auto-detected on SLURM / Open MPI / Kubernetes) and spreads the chunks over all "
                        "processes; every process runs the same command, process 0 writes OUT (for --resume, OUT "
                        "must be visible to every process)")
    d.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="address of process 0's coordinator")
    d.add_argument("--num-processes", type=_int_at_least(1), default=None, metavar="P")
    d.add_argument("--process-id", type=_int_at_least(0), default=None, metavar="I")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    p.add_argument("--stop-after-chunks", type=_int_at_least(1), default=None, help=argparse.SUPPRESS)
    return p


# ----------------------------------------------------------------------------------------------
# the command
# ----------------------------------------------------------------------------------------------


def _jax_started() -> bool:
    """Whether this process has started a JAX backend (XLA reads XLA_FLAGS only then)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # private API: assume started, i.e. leave the flags alone
        return True


def fail(msg: str) -> int:
    print(f"{PROG}: error: {msg}", file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def say(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    n_cpu = args.cpu_devices or (0 if args.distributed else (os.cpu_count() or 1))
    if n_cpu > 1 and not _jax_started() and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = " ".join(filter(None, [os.environ.get("XLA_FLAGS"),
                                                         f"--xla_force_host_platform_device_count={n_cpu}"]))
    import jax

    if args.distributed:  # before anything touches a JAX backend
        jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU collectives between processes
        kw = {k: v for k, v in (("coordinator_address", args.coordinator), ("num_processes", args.num_processes),
                                ("process_id", args.process_id)) if v is not None}
        try:
            jax.distributed.initialize(**kw)
        except (RuntimeError, ValueError) as e:
            return fail(f"--distributed: jax.distributed.initialize failed: {e}")
    writer = jax.process_index() == 0  # only process 0 writes OUT
    if not writer:
        args.quiet = True

    import jaxdsc
    from jaxdsc import montecarlo as mc
    from jaxdsc import presets, runs
    from jaxdsc._io import DirectoryInUse, lock_dir

    out: Path = args.out
    if out.exists() and not out.is_dir():
        return fail(f"--out {out} exists and is not a directory")
    ckpt = out / CHECKPOINT

    # scenario, designs, uncertainty --------------------------------------------------------
    filled: tuple[str, ...] = ()
    try:
        sc = presets.get(args.preset, controller=args.controller)
        if args.noise > 0:
            sc = sc.with_noise(args.noise, args.seed)
        changes: dict[str, Any] = {}
        if args.noise_dt is not None:
            changes["noise_dt"] = args.noise_dt
        if args.dt is not None:
            changes["dt"] = args.dt
        if args.t_final is not None:
            changes["t_final"] = args.t_final
        cfg = sc.with_config(**changes).config if changes else sc.config
        steps = cfg.t_final / cfg.dt
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise ValueError(f"t_final ({cfg.t_final:g} s) must be an integer multiple of dt ({cfg.dt:g} s)")
        env_dt = args.envelope_dt if args.envelope_dt is not None else mc.auto_envelope_dt(cfg.t_final, cfg.dt)
        sc = sc.with_config(record_dt=env_dt, **changes)
        try:
            jaxdsc.scenario.validate_config(sc.config)
        except ValueError as e:
            raise ValueError(f"{e} (record_dt is the envelope grid: --envelope-dt)") from e
        designs = {"paper": sc.gains}
        if args.gains is not None:
            design, _ = runs.load_gains(args.gains, sc, args.preset, args.controller)
            for w in design.warnings:
                print(f"{PROG}: warning: {w}", file=sys.stderr)
            if design.filled:
                print(f"{PROG}: warning: --gains {args.gains} lacks {', '.join(design.filled)}: "
                      f"taken from the preset {args.preset!r} (recorded in summary.json)", file=sys.stderr)
            designs["tuned"], filled = design.gains, design.filled
        unc = mc.Uncertainty.load(str(args.uncertainty)) if args.uncertainty else mc.preset_uncertainty(args.preset)
    except (ValueError, OSError) as e:
        return fail(str(e))

    shard = args.shard or (n_cpu > 1 and jax.default_backend() == "cpu" and len(jax.local_devices()) > 1)
    lock = lock_dir(out) if writer else contextlib.nullcontext(out)
    try:
        with lock:
            return _study(args, sc, designs, unc, filled, shard, say)
    except DirectoryInUse as e:
        return fail(str(e))
    except KeyboardInterrupt:
        held = f"{ckpt} holds the chunks finished so far" if ckpt.exists() else "no chunk had finished"
        print(f"\n{PROG}: interrupted; {held}: rerun with --resume to continue", file=sys.stderr)
        return 130


def _study(args: argparse.Namespace, sc: Any, designs: dict[str, Any], unc: Any, filled: tuple[str, ...], shard: bool,
           say: Any) -> int:
    """The study itself, in a folder this process holds (or, in a distributed job, only reads)."""
    import jax

    import jaxdsc
    from jaxdsc import montecarlo as mc

    out, writer = args.out, jax.process_index() == 0
    n = args.n
    chunk = min(args.chunk, n)
    n_dev = len(jax.local_devices()) if shard else 1
    record_all = ("z1",) if n * sc.config.n_records <= args.envelope_max_values else ()
    keep_random = min(args.keep_random, n)
    ckpt = out / CHECKPOINT
    state = None
    if ckpt.exists():
        if args.force:
            say(f"discarding the checkpoint {ckpt} (--force)")
        elif not args.resume:
            return fail(f"{out} already holds a study checkpoint ({CHECKPOINT}); pass --resume to continue it or "
                        "--force to start over")
        else:
            try:
                state = mc.load(ckpt)
            except (OSError, ValueError) as e:  # unreadable, or written by an older jaxdsc
                return fail(f"{e}; use --force to start over")
            say(f"resuming from {ckpt} ({state.next_chunk} chunk(s) done)")
    elif args.resume:
        say(f"no checkpoint in {out}; starting a new study")

    n_chunks = -(-n // chunk)
    done0 = state.next_chunk if state is not None else 0
    say(f"preset {args.preset}: dt = {sc.config.dt:g} s, t_final = {sc.config.t_final:g} s, "
        f"envelope grid {sc.config.record_dt:g} s ({sc.config.n_records} points); n = {n} in {n_chunks} chunk(s) "
        f"of {chunk}; designs: {', '.join(designs)}; {len(unc.dists)} uncertain parameter(s)"
        + (f"; {n_dev} chunk(s) per call, one per local device" if shard else ""))
    try:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_chunks, initial=done0, unit="chunk", disable=args.quiet, file=sys.stderr)
    except ImportError:  # pragma: no cover - tqdm is optional
        bar = None
    counter = {"n": 0}

    def on_chunk(done: int, st: mc.StudyState) -> None:
        if writer:
            mc.save(st, ckpt)
        counter["n"] += 1
        if bar is not None:
            bar.update(done - bar.n)
        else:
            say(f"  chunk {done}/{n_chunks}")
        if args.stop_after_chunks is not None and counter["n"] >= args.stop_after_chunks:
            raise _Stopped

    t0 = time.perf_counter()
    try:
        study = mc.run(sc, designs, unc, n=n, seed=args.seed, chunk=chunk, keep_worst=args.keep_worst,
                       keep_random=keep_random, record=("t", "z1", "v"), record_all=record_all, shard=shard,
                       state=state, on_chunk=on_chunk, return_params=True, multiprocess=args.distributed)
    except _Stopped:
        say(f"stopped after {counter['n']} chunk(s) (--stop-after-chunks); continue with --resume")
        return 3
    except ValueError as e:
        if state is not None and str(e).startswith("state"):  # montecarlo.run refused the checkpoint
            return fail(f"{ckpt}: {e}; use --force to start over")
        return fail(str(e))
    finally:
        if bar is not None:
            bar.close()
    say(f"simulated in {time.perf_counter() - t0:.1f} s (including compilation)"
        + (f" on {jax.process_count()} processes" if args.distributed else ""))
    if not writer:
        return 0

    info = {
        "preset": args.preset, "controller": args.controller, "n": n, "chunk": chunk, "seed": args.seed,
        "dt": sc.config.dt, "t_final": sc.config.t_final, "transient": sc.config.transient_time,
        "envelope_dt": sc.config.record_dt, "n_records": sc.config.n_records, "processes": jax.process_count(),
        "noise_std": args.noise, "noise_dt": sc.config.noise_dt if args.noise > 0 else None,
        "designs": study.labels, "gains_file": str(args.gains) if args.gains else None,
        **({"gains_filled_from_preset": list(filled)} if filled else {}),
        "uncertainty": unc.to_dict(), "uncertainty_file": str(args.uncertainty) if args.uncertainty else None,
        "keep_worst": args.keep_worst, "keep_random": keep_random, "jaxdsc": jaxdsc.__version__,
        "jax": jax.__version__, "dtype": str(np.asarray(study.metrics[study.labels[0]]["rms_z1"]).dtype),
    }
    written, summary = mc.write_study(out, study, info, args.format, extra_files=(CHECKPOINT,))
    for lab in study.labels:
        s = study.summary[lab]
        ci = s["divergence_rate_ci95"]
        late = s["rms_z1_late"]
        late_txt = "all diverged" if late is None else (
            f"rms_z1_late mean {late['mean']:.4g}, p50 {late['p50']:.4g}, p95 {late['p95']:.4g}")
        say(f"  {lab:>8}: diverged {s['n_diverged']}/{s['n']} (95 % CI [{ci[0]:.3f}, {ci[1]:.3f}]); {late_txt}")
        most = summary["sensitivity"][lab]["most_influential"]
        if most is not None:
            def f(v: float | None) -> str:
                return "n/a" if v is None else f"{v:+.3f}"

            say(f"  {'':>8}  most influential parameter: {most['param']} (Spearman {f(most['spearman'])}, "
                f"Pearson {f(most['pearson'])})")
    for p in written:
        say(f"  wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
