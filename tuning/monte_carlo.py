"""Monte Carlo robustness study of the paper's gains (and optionally tuned gains) on one preset.

    python tuning/monte_carlo.py --out results/mc --n 1024 --t-final 10
    python tuning/monte_carlo.py --out results/mc --gains results/tune/gains.json --n 4096 --resume

Every design is run on the *same* samples (common random numbers: sample i's perturbation
depends only on (seed, parameter path, i)), so paired differences are meaningful.

Files written into ``--out`` (all atomically: temporary file + rename):

* ``summary.json``       settings, per-design summary (mean, p5/p50/p95/p99, max of each metric
                         over non-diverged samples; divergence rate with a 95 % Wilson interval),
                         paired tuned-vs-paper comparison, parameter sensitivities (Pearson and
                         Spearman correlation of each sampled parameter with rms_z1_late), the
                         worst samples, and how the envelopes were obtained.  Deterministic: a
                         resumed study writes the same file as an uninterrupted one.
* ``metrics_<design>.npz`` per-sample metrics (``index``, rms_z1, rms_z1_late, max_z1_late,
                         max_v, int_v2, diverged, t_diverged).
* ``params.npz``         the sampled value of every uncertainty path (key = path), per sample.
* ``kept_<design>.npz``  records (t, z1, v on the envelope grid) of the ``--keep-worst`` worst
                         samples (by rms_z1_late; diverged first) and of ``--keep-random``
                         uniformly drawn samples.
* ``envelopes.npz``      t and the 5/50/95 % percentile bands of z1 per design.
* ``envelope.<fmt>``, ``histograms.<fmt>``, ``scatter.<fmt>`` figures.
* ``checkpoint.npz``     the accumulated state after the last finished chunk (``--resume``).

Envelopes: z1 is recorded every ``--envelope-dt`` seconds.  When n × (number of record points)
is at most ``--envelope-max-values`` the z1 records of *all* samples are kept (in the checkpoint)
and the bands are percentiles over all non-diverged samples; otherwise only the kept samples'
records are stored and the bands are estimated from the ``--keep-random`` uniformly drawn
samples (an unbiased subsample); summary.json says which ("envelope.source").

Exit status: 0 done, 2 bad arguments or an invalid scenario / uncertainty spec, 3 stopped early
(``--stop-after-chunks``, a testing hook that simulates an interruption after a checkpoint).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxdsc._cli import nonneg_float as _nonneg_float
from jaxdsc._cli import positive_float as _positive_float
from jaxdsc._io import json_default as _json_default

PROG = "tuning/monte_carlo.py"
CHECKPOINT = "checkpoint.npz"
FORMATS = ("png", "pdf", "svg")


class _Stopped(Exception):
    """Raised from the chunk callback by --stop-after-chunks."""


# ----------------------------------------------------------------------------------------------
# argument parsing
# ----------------------------------------------------------------------------------------------


def _int_at_least(lo: int):  # noqa: ANN202
    def parse(text: str) -> int:
        try:
            x = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if x < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo} (got {x})")
        return x

    return parse


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description=(
            "Monte Carlo robustness study: simulate n perturbed closed loops (uncertainty spec: "
            "--uncertainty, default jaxdsc.montecarlo.default_uncertainty()) for the preset's paper gains "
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
# helpers
# ----------------------------------------------------------------------------------------------




def _clean(x: Any) -> Any:
    """Replace non-finite floats by None (strict JSON)."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    from jaxdsc._io import atomic_open

    with atomic_open(path) as f:
        np.savez(f, **arrays)
    return path


def auto_envelope_dt(t_final: float, dt: float, max_points: int = 500) -> float:
    """The finest multiple k dt of the step with steps % k == 0 and at most ``max_points`` intervals."""
    steps = int(round(t_final / dt))
    k = max(1, math.ceil(steps / max_points))
    while steps % k:
        k += 1
    return k * dt


def _rankdata(x: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1 with ties averaged."""
    _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    return ((ends - counts + ends - 1) / 2.0)[inv]


def _pearson(x: np.ndarray, y: np.ndarray) -> float | None:
    x = x - x.mean()
    y = y - y.mean()
    den = math.sqrt(float(np.sum(x * x)) * float(np.sum(y * y)))
    if not den > 0:
        return None
    return float(np.sum(x * y) / den)


def spearman(x: np.ndarray, y: np.ndarray) -> float | None:
    return _pearson(_rankdata(x), _rankdata(y))


def param_columns(params: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """One column per scalar element of each sampled leaf: 'path' or 'path[i]'."""
    cols = {}
    for path, v in params.items():
        v = np.asarray(v, np.float64)
        if v.ndim == 1:
            cols[path] = v
        else:
            flat = v.reshape(v.shape[0], -1)
            for j, ix in enumerate(np.ndindex(*v.shape[1:])):
                cols[f"{path}[{','.join(map(str, ix))}]"] = flat[:, j]
    return cols


def sensitivity(cols: dict[str, np.ndarray], metric: np.ndarray, ok: np.ndarray) -> dict[str, Any]:
    """Pearson and Spearman correlations of each parameter column with ``metric`` over ``ok``
    samples, and the most influential column (largest |Spearman| or |Pearson|)."""
    y = np.asarray(metric, np.float64)[ok]
    corr: dict[str, Any] = {}
    best, best_score = None, -1.0
    for name, x in cols.items():
        xs = x[ok]
        if xs.size < 3:
            corr[name] = {"pearson": None, "spearman": None}
            continue
        r, rs = _pearson(xs, y), spearman(xs, y)
        corr[name] = {"pearson": r, "spearman": rs}
        score = max(abs(r) if r is not None else -1.0, abs(rs) if rs is not None else -1.0)
        if score > best_score:
            best, best_score = name, score
    most = None if best is None or best_score < 0 else {"param": best, **corr[best], "abs_max": best_score}
    return {"metric": "rms_z1_late", "n_used": int(ok.sum()), "correlations": corr, "most_influential": most}


def paired(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, Any]:
    """Paired comparison of design b against design a on the samples where neither diverged."""
    from jaxdsc.montecarlo import SUMMARY_METRICS

    ok = ~np.asarray(a["diverged"], bool) & ~np.asarray(b["diverged"], bool)
    out: dict[str, Any] = {"n_both_ok": int(ok.sum()),
                           "n_only_first_diverged": int((a["diverged"] & ~b["diverged"]).sum()),
                           "n_only_second_diverged": int((~a["diverged"] & b["diverged"]).sum())}
    for m in SUMMARY_METRICS:
        if not ok.any():
            out[m] = None
            continue
        d = np.asarray(b[m], np.float64)[ok] - np.asarray(a[m], np.float64)[ok]
        out[m] = {"mean_diff": float(d.mean()), "median_diff": float(np.median(d)),
                  "frac_second_lower": float(np.mean(d < 0))}
    return out


# ----------------------------------------------------------------------------------------------
# figures (Matplotlib Figure objects, no pyplot state)
# ----------------------------------------------------------------------------------------------


def _save_fig(fig: Any, path: Path, fmt: str) -> Path:
    from jaxdsc._io import atomic_open

    with atomic_open(path) as f:
        fig.savefig(f, format=fmt, dpi=120)
    return path


def plot_envelopes(path: Path, fmt: str, t: np.ndarray, env: dict[str, dict[str, Any]], source: str) -> Path:
    from matplotlib.figure import Figure

    labels = list(env)
    fig = Figure(figsize=(8.0, 2.6 * len(labels) + 0.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(len(labels), 1, sharex=True, sharey=True, squeeze=False).ravel())
    for i, (ax, lab) in enumerate(zip(axes, labels, strict=True)):
        e = env[lab]
        if e["n_used"] == 0:
            ax.text(0.5, 0.5, "no non-diverged sample with a record", transform=ax.transAxes, ha="center")
        else:
            ax.fill_between(t, e["p5"], e["p95"], color=f"C{i}", alpha=0.3, lw=0, label="5-95 %")
            ax.plot(t, e["p50"], color=f"C{i}", lw=1.0, label="median")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(r"$z_1$")
        ax.set_title(f"{lab}: tracking error envelope ({e['n_used']} samples, {source})", fontsize=9)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    return _save_fig(fig, path, fmt)


def plot_histograms(path: Path, fmt: str, metrics: dict[str, dict[str, np.ndarray]]) -> Path:
    from matplotlib.figure import Figure

    from jaxdsc.montecarlo import SUMMARY_METRICS

    fig = Figure(figsize=(12.0, 6.5), layout="constrained")
    axes = fig.subplots(2, 3).ravel()
    for ax, m in zip(axes, SUMMARY_METRICS, strict=False):
        vals = {lab: np.asarray(d[m], np.float64)[~np.asarray(d["diverged"], bool)] for lab, d in metrics.items()}
        allv = np.concatenate([v for v in vals.values() if v.size] or [np.zeros(0)])
        if allv.size == 0:
            ax.text(0.5, 0.5, "all samples diverged", transform=ax.transAxes, ha="center")
        else:
            lo, hi = float(allv.min()), float(allv.max())
            bins = np.linspace(lo, hi if hi > lo else lo + 1e-12, 31)
            for i, (lab, v) in enumerate(vals.items()):
                if v.size:
                    ax.hist(v, bins=bins, histtype="step", color=f"C{i}", lw=1.2, label=f"{lab} ({v.size})")
            ax.legend(fontsize=8)
        ax.set_title(m, fontsize=10)
        ax.set_ylabel("samples")
    ax = axes[-1]
    ax.axis("off")
    lines = ["divergence (95 % Wilson CI)"]
    for lab, d in metrics.items():
        k, n = int(np.sum(d["diverged"])), int(np.size(d["diverged"]))
        from jaxdsc.montecarlo import _wilson

        lo, hi = _wilson(k, n)
        lines.append(f"{lab}: {k}/{n}  [{lo:.3f}, {hi:.3f}]")
    ax.text(0.02, 0.95, "\n".join(lines), transform=ax.transAxes, va="top", family="monospace", fontsize=9)
    return _save_fig(fig, path, fmt)


def plot_scatter(path: Path, fmt: str, cols: dict[str, np.ndarray], metrics: dict[str, dict[str, np.ndarray]],
                 sens: dict[str, dict[str, Any]]) -> Path:
    from matplotlib.figure import Figure

    labels = list(metrics)
    fig = Figure(figsize=(5.0 * len(labels), 4.0), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(labels), squeeze=False).ravel())
    for i, (ax, lab) in enumerate(zip(axes, labels, strict=True)):
        most = sens[lab]["most_influential"]
        if most is None:
            ax.text(0.5, 0.5, "no parameter/metric variation", transform=ax.transAxes, ha="center")
            ax.set_title(lab)
            continue
        x = cols[most["param"]]
        d = metrics[lab]
        div = np.asarray(d["diverged"], bool)
        y = np.asarray(d["rms_z1_late"], np.float64)
        ax.scatter(x[~div], y[~div], s=8, color=f"C{i}", alpha=0.7, label="non-diverged")
        if div.any():
            top = float(y[~div].max()) if (~div).any() else 1.0
            ax.scatter(x[div], np.full(int(div.sum()), top), marker="x", color="k", s=12,
                       label="diverged (drawn at top)")
        ax.set_xlabel(most["param"])
        ax.set_ylabel("rms_z1_late")
        f = lambda v: "n/a" if v is None else f"{v:+.2f}"  # noqa: E731
        ax.set_title(f"{lab}: Spearman {f(most['spearman'])}, Pearson {f(most['pearson'])}", fontsize=9)
        ax.legend(fontsize=8)
    return _save_fig(fig, path, fmt)


# ----------------------------------------------------------------------------------------------
# the command
# ----------------------------------------------------------------------------------------------


def _load_gains(path: Path, like: Any, preset: str, controller: str = "dsc") -> Any:
    from jaxdsc.tune import gains_from_dict

    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"--gains {path}: cannot read JSON: {e}") from e
    tuned = doc.get("tuned", doc) if isinstance(doc, dict) else None
    if isinstance(doc, dict) and isinstance(doc.get("preset"), str) and doc["preset"] != preset:
        print(f"{PROG}: warning: --gains {path} was tuned on preset {doc['preset']!r}, not {preset!r}",
              file=sys.stderr)
    made_for = doc.get("controller", "dsc") if isinstance(doc, dict) and "tuned" in doc else controller
    if made_for != controller:
        raise ValueError(f"--gains {path} holds gains of controller {made_for!r}; pass --controller {made_for}")
    if not isinstance(tuned, dict):
        raise ValueError(f"--gains {path}: expected an object with a 'tuned' entry holding a dict of gain fields")
    try:
        return gains_from_dict(tuned, like)
    except (ValueError, TypeError) as e:
        raise ValueError(f"--gains {path}: {e}") from e


def _jax_started() -> bool:
    """Whether this process has started a JAX backend (XLA reads XLA_FLAGS only then)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # private API: assume started, i.e. leave the flags alone
        return True


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def say(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    def fail(msg: str) -> int:
        print(f"{PROG}: error: {msg}", file=sys.stderr)
        return 2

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
    from jaxdsc import presets
    from jaxdsc._io import atomic_write_text

    out: Path = args.out
    if out.exists() and not out.is_dir():
        return fail(f"--out {out} exists and is not a directory")
    ckpt = out / CHECKPOINT

    # scenario, designs, uncertainty --------------------------------------------------------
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
        env_dt = args.envelope_dt if args.envelope_dt is not None else auto_envelope_dt(cfg.t_final, cfg.dt)
        sc = sc.with_config(record_dt=env_dt, **changes)
        try:
            jaxdsc.scenario.validate_config(sc.config)
        except ValueError as e:
            raise ValueError(f"{e} (record_dt is the envelope grid: --envelope-dt)") from e
        designs = {"paper": sc.gains}
        if args.gains is not None:
            designs["tuned"] = _load_gains(args.gains, sc.gains, args.preset, args.controller)
        unc = mc.Uncertainty.load(str(args.uncertainty)) if args.uncertainty else mc.default_uncertainty()
    except (ValueError, OSError) as e:
        return fail(str(e))

    n = args.n
    chunk = min(args.chunk, n)
    shard = args.shard or (n_cpu > 1 and jax.default_backend() == "cpu" and len(jax.local_devices()) > 1)
    n_dev = len(jax.local_devices()) if shard else 1
    n_rec = sc.config.n_records
    record_all = ("z1",) if n * n_rec <= args.envelope_max_values else ()
    keep_random = min(args.keep_random, n)

    # resume ---------------------------------------------------------------------------------
    state = None
    if ckpt.exists():
        if args.force:
            say(f"discarding the checkpoint {ckpt} (--force)")
        elif not args.resume:
            return fail(f"{out} already holds a study checkpoint ({CHECKPOINT}); pass --resume to continue it or "
                        "--force to start over")
        else:
            try:
                with np.load(ckpt, allow_pickle=False) as z:
                    state = {k: z[k] for k in z.files}
            except Exception as e:  # noqa: BLE001
                return fail(f"cannot read {ckpt} ({e}); use --force to start over")
            say(f"resuming from {ckpt} ({int(state['next_chunk'])} chunk(s) done)")
    elif args.resume:
        say(f"no checkpoint in {out}; starting a new study")
    if writer:
        out.mkdir(parents=True, exist_ok=True)

    n_chunks = -(-n // chunk)
    done0 = int(state["next_chunk"]) if state is not None else 0
    say(f"preset {args.preset}: dt = {sc.config.dt:g} s, t_final = {sc.config.t_final:g} s, "
        f"envelope grid {sc.config.record_dt:g} s ({n_rec} points); n = {n} in {n_chunks} chunk(s) of {chunk}; "
        f"designs: {', '.join(designs)}; {len(unc.dists)} uncertain parameter(s)"
        + (f"; {n_dev} chunk(s) per call, one per local device" if shard else ""))

    try:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_chunks, initial=done0, unit="chunk", disable=args.quiet, file=sys.stderr)
    except ImportError:  # pragma: no cover - tqdm is optional
        bar = None
    counter = {"n": 0}

    def on_chunk(done: int, st: dict[str, np.ndarray]) -> None:
        if writer:
            _save_npz(ckpt, st)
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
        if bar is not None:
            bar.close()
        say(f"stopped after {counter['n']} chunk(s) (--stop-after-chunks); continue with --resume")
        return 3
    except ValueError as e:
        if bar is not None:
            bar.close()
        if state is not None and "different settings" in str(e):
            return fail(f"{ckpt}: {e}; use --force to start over")
        hint = ""
        if args.uncertainty is None and "uncertainty path" in str(e):
            hint = " (the default uncertainty is written for the yue2017 preset; give one with --uncertainty FILE)"
        return fail(f"{e}{hint}")
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    say(f"simulated in {wall:.1f} s (including compilation)"
        + (f" on {jax.process_count()} processes" if args.distributed else ""))
    if not writer:
        return 0

    # outputs ----------------------------------------------------------------------------------
    written: list[Path] = []
    labels = study.labels
    index = np.arange(n)
    for lab in labels:
        written.append(_save_npz(out / f"metrics_{lab}.npz", {"index": index, **study.metrics[lab]}))
    written.append(_save_npz(out / "params.npz", {"index": index, **study.params}))
    t = None if study.t is None else np.asarray(study.t)
    for lab in labels:
        if t is None:
            break
        kw = study.kept[lab]
        arrays: dict[str, np.ndarray] = {"t": t}
        arrays["worst_ids"] = np.array([i for _, i, _ in kw["worst"]], np.int64)
        arrays["worst_score"] = np.array([s for s, _, _ in kw["worst"]], np.float64)
        arrays["random_ids"] = np.array([i for i, _ in kw["random"]], np.int64)
        for f in ("z1", "v"):
            arrays[f"worst_{f}"] = np.array([r[f] for _, _, r in kw["worst"]]).reshape(-1, t.size)
            arrays[f"random_{f}"] = np.array([r[f] for _, r in kw["random"]]).reshape(-1, t.size)
        written.append(_save_npz(out / f"kept_{lab}.npz", arrays))

    # envelopes: percentiles over the non-diverged samples with a z1 record
    env: dict[str, dict[str, Any]] = {}
    if record_all:
        source = "all samples"
    elif keep_random:
        source = f"{keep_random} uniformly drawn samples"
    else:
        source = "none (no record kept: raise --envelope-max-values or --keep-random)"
    if t is not None and (record_all or keep_random):
        env_arrays: dict[str, np.ndarray] = {"t": t}
        for lab in labels:
            div = np.asarray(study.metrics[lab]["diverged"], bool)
            if record_all:
                z = study.records[lab]["z1"][~div]
            else:
                ids = np.array([i for i, _ in study.kept[lab]["random"]], np.int64)
                z = np.array([r["z1"] for _, r in study.kept[lab]["random"]]).reshape(-1, t.size)[~div[ids]]
            if z.shape[0]:
                p = np.percentile(np.asarray(z, np.float64), [5, 50, 95], axis=0)
            else:
                p = np.full((3, t.size), np.nan)
            env[lab] = {"n_used": int(z.shape[0]), "p5": p[0], "p50": p[1], "p95": p[2]}
            for q, row in zip(("p5", "p50", "p95"), p, strict=True):
                env_arrays[f"{lab}_{q}"] = row
            env_arrays[f"{lab}_n_used"] = np.array(z.shape[0])
        written.append(_save_npz(out / "envelopes.npz", env_arrays))

    # sensitivities
    cols = param_columns(study.params)
    sens = {lab: sensitivity(cols, study.metrics[lab]["rms_z1_late"], ~np.asarray(study.metrics[lab]["diverged"], bool))
            for lab in labels}

    fmt = args.format
    if env:
        written.append(plot_envelopes(out / f"envelope.{fmt}", fmt, t, env, source))
    written.append(plot_histograms(out / f"histograms.{fmt}", fmt, study.metrics))
    written.append(plot_scatter(out / f"scatter.{fmt}", fmt, cols, study.metrics, sens))

    summary = {
        "study": {
            "preset": args.preset, "controller": args.controller, "n": n, "chunk": chunk, "seed": args.seed, "dt": sc.config.dt,
            "t_final": sc.config.t_final, "transient": sc.config.transient_time, "envelope_dt": sc.config.record_dt,
            "n_records": n_rec, "processes": jax.process_count(), "noise_std": args.noise,
            "noise_dt": sc.config.noise_dt if args.noise > 0 else None,
            "designs": labels, "gains_file": str(args.gains) if args.gains else None,
            "uncertainty": unc.to_dict(), "uncertainty_file": str(args.uncertainty) if args.uncertainty else None,
            "keep_worst": args.keep_worst, "keep_random": keep_random, "jaxdsc": jaxdsc.__version__,
            "jax": jax.__version__, "dtype": str(np.asarray(study.metrics[labels[0]]["rms_z1"]).dtype),
        },
        "designs": study.summary,
        "paired": ({f"{labels[1]}_vs_{labels[0]}": paired(study.metrics[labels[0]], study.metrics[labels[1]])}
                   if len(labels) == 2 else {}),
        "sensitivity": sens,
        "envelope": {"source": source, "n_used": {lab: env[lab]["n_used"] for lab in env}},
        "worst": {lab: [{"id": i, "rms_z1_late": s, "diverged": bool(study.metrics[lab]["diverged"][i])}
                        for s, i, _ in study.kept[lab]["worst"]] for lab in labels},
        "files": sorted([p.name for p in written] + ["summary.json", CHECKPOINT]),
    }
    text = json.dumps(_clean(summary), indent=2, default=_json_default, allow_nan=False) + "\n"
    written.append(atomic_write_text(out / "summary.json", text))

    for lab in labels:
        s = study.summary[lab]
        ci = s["divergence_rate_ci95"]
        late = s["rms_z1_late"]
        late_txt = "all diverged" if late is None else (
            f"rms_z1_late mean {late['mean']:.4g}, p50 {late['p50']:.4g}, p95 {late['p95']:.4g}")
        say(f"  {lab:>8}: diverged {s['n_diverged']}/{s['n']} (95 % CI [{ci[0]:.3f}, {ci[1]:.3f}]); {late_txt}")
        most = sens[lab]["most_influential"]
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
