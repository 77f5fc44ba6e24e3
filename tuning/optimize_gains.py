#!/usr/bin/env python
"""Robust tuning of the controller's design over a batch of perturbed plants.

    python tuning/optimize_gains.py [options]          (see --help)

Pipeline
--------
1. Training batch: ``montecarlo.sample(preset, default_uncertainty(), arange(batch), seed)`` at
   the training step/horizon (``--dt``, ``--horizon``).
2. ``tune.optimize`` with ``--method``: CMA-ES by default (``DEFAULT_METHOD``, on the gains, K and the
   shared rule base, ``DEFAULT_TUNE``: the setting benchmarks/RESULTS.md "defaults" measured as
   stable and reproducible), or Adam on the batch gradient (clipping + warmup-cosine schedule),
   L-BFGS or a (1+1)-ES; early stopping by ``--patience``.  It starts from the
   preset's (paper) gains, or from an earlier run's tuned gains (``--init``); after every
   iteration the state is checkpointed and the log is rewritten (both atomically), so
   ``--resume`` continues exactly where the run stopped.
3. Evaluation of the paper gains and the tuned gains (the best iterate) on the training batch
   and on a held-out batch (``--eval-batch`` plants drawn with seed + 1000, at the evaluation
   step/horizon), optionally against ``tune.random_search`` with the same number of batch-cost
   evaluations (``--baseline``); two figures from a nominal rollout; ``gains.json``.

Files in ``--out DIR``: ``checkpoint.pkl``, ``log.jsonl``, ``gains.json``,
``tracking_error.png``, ``control.png``.  Every file is written atomically (temporary file +
``os.replace``).

Resume semantics
----------------
``--resume`` refuses when a setting that defines the iterates differs from the checkpoint's
(see ``TRAIN_KEYS``).  ``--iters`` may grow (it only says where to stop).  The learning-rate
schedule's length is ``--schedule-iters``, fixed when the run starts (default: that run's
``--iters``) and taken from the checkpoint on resume, so that a resumed run follows exactly the
iterates of an uninterrupted one.  Evaluation settings (``--eval-*``, ``--baseline``) may change
on resume: they only affect the final evaluation, which is redone.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib.metadata
import json
import math
import os
import pickle
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxdsc._cli import cpu_model
from jaxdsc._cli import nonneg_float as _nonneg_float
from jaxdsc._cli import positive_float as _positive_float
from jaxdsc._cli import positive_int as _positive_int
from jaxdsc.tune import DEFAULT_TUNED

PROG = "optimize_gains.py"
METHODS = ("adam", "lbfgs", "cmaes", "random")
# The defaults follow benchmarks/RESULTS.md "defaults" (docs/methods.md "The CLI's defaults"): CMA-ES on the
# gains, K and the shared rule base (d = 26 for yue2017) had no blow-up after its best generation, gave the
# same design bit for bit on two CPUs and finished first; Adam (on the smoothed surrogate) crossed the peak
# penalty's wall again and again.  Held-out costs still vary across seeds for every method (7x for CMA-ES).
DEFAULT_METHOD = "cmaes"
DEFAULT_TUNE = DEFAULT_TUNED + ("K", "rules")  # the library's default gains, the observer gain and the rule base
CONTROLLERS = ("dsc", "backstepping", "pid")


def default_tune(controller: str) -> tuple[str, ...]:
    """--tune's default for --controller (jaxdsc.tune.default_names)."""
    from jaxdsc import tune

    return tune.default_names(controller)


FORMAT = 1
CHECKPOINT = "checkpoint.pkl"
LOG = "log.jsonl"
GAINS_JSON = "gains.json"
FIG_TRACKING = "tracking_error.png"
FIG_CONTROL = "control.png"
HELDOUT_SEED_OFFSET = 1000
CLIP = 1.0  # global-norm gradient clipping of tune.make_optimizer
RECORD = ("t", "z1", "v", "valid")

# Settings that define the sequence of iterates: a resumed run must match them exactly.
TRAIN_KEYS = ("preset", "batch", "horizon", "dt", "seed", "weights", "tune", "lr", "mode", "objective", "patience",
              "schedule_iters", "clip", "heldout_seed_offset", "init", "method", "method_options", "budget_s",
              "per_rule", "controller")

# CLI option -> CostWeights field
WEIGHT_OPTIONS = {"w_track": "track", "w_late": "late", "w_effort": "effort", "w_chatter": "chatter",
                  "w_sat": "sat", "w_peak": "peak", "v_limit": "v_limit", "v_soft": "v_soft"}


class SettingsError(Exception):
    """A problem with the options or the checkpoint (exit status 2)."""


# ----------------------------------------------------------------------------------------------
# argument parsing
# ----------------------------------------------------------------------------------------------


def _smooth_widths(text: str) -> tuple[float, float]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 2 or not all(math.isfinite(v) and v >= 0 for v in vals):
        raise argparse.ArgumentTypeError(f"expected VDOT,CHAT, two finite numbers >= 0 (got {text!r})")
    return vals


def _gain_names(text: str) -> tuple[str, ...]:
    from jaxdsc.controllers import ALL_BOUNDS
    from jaxdsc.tune import DESIGN_EXTRAS

    allowed = tuple(ALL_BOUNDS) + DESIGN_EXTRAS
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise argparse.ArgumentTypeError("give at least one gain name")
    bad = [n for n in names if n not in allowed]
    if bad:
        raise argparse.ArgumentTypeError(f"cannot tune {', '.join(bad)}; tunable: {', '.join(allowed)}")
    if "rules" in names and "rules_input" in names:
        raise argparse.ArgumentTypeError("tune either 'rules' (one shared rule base) or 'rules_input', not both")
    # canonical order (gains as in ALL_BOUNDS, then the extras), duplicates dropped
    return tuple(n for n in allowed if n in names)


def build_parser() -> argparse.ArgumentParser:
    from jaxdsc.presets import DEFAULT_DT, PRESETS
    from jaxdsc.tune import DEFAULT_BOUNDS, CostWeights

    w = CostWeights()
    p = argparse.ArgumentParser(
        prog=PROG,
        description=(
            "Tune the design of a controller (default: the paper's adaptive fuzzy DSC, its gains, observer gain K "
            "and rule base; --controller backstepping or pid) by CMA-ES "
            "(default) or by gradient descent (optax Adam) on the closed-loop cost over a batch of perturbed plants "
            "(jaxdsc.montecarlo.default_uncertainty), then compare the paper's and the tuned gains on the "
            "training batch and on held-out perturbed plants."
        ),
        epilog=(
            f"Files written into DIR (all atomically): {CHECKPOINT} (resumable state, after every iteration), "
            f"{LOG} (one JSON row per iteration), {GAINS_JSON} (tuned and paper gains, costs before/after, "
            f"settings, versions, timestamps, simulation counts), {FIG_TRACKING} and {FIG_CONTROL} (nominal "
            "plant, eval horizon, paper vs tuned).  "
            "Resuming: --resume continues from the checkpoint's iteration and refuses if a setting that "
            "defines the iterates differs (preset, batch, horizon, dt, seed, weights, --tune, lr, mode, "
            "patience, schedule-iters); --iters may grow; --eval-* and --baseline may change.  "
            f"Examples: python tuning/{PROG} --out runs/tune (the defaults); python tuning/{PROG} --method adam "
            "--smooth 0,0.05 --lr 1 --out runs/adam (the gradient on the smoothed surrogate)"
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    g = p.add_argument_group("problem")
    presets = sorted(PRESETS) + ["yue2017-literal"]
    g.add_argument("--preset", default="yue2017", choices=presets, help="scenario preset (jaxdsc.presets)")
    g.add_argument("--batch", type=_positive_int, default=8, metavar="N",
                   help="training sample size: perturbed plants drawn with --seed")
    g.add_argument("--horizon", type=_positive_float, default=5.0, metavar="S",
                   help="training horizon in seconds (a multiple of the 0.01 s record spacing)")
    g.add_argument("--dt", type=_positive_float, default=5e-4, metavar="DT",
                   help="training RK4 step in seconds (must divide 0.01 s)")
    g.add_argument("--seed", type=int, default=0,
                   help=f"seed of the training plants (held-out plants use seed + {HELDOUT_SEED_OFFSET}; "
                        "the random-search baseline uses it too)")
    g.add_argument("--noise", type=_nonneg_float, default=0.0, metavar="STD",
                   help="measurement noise on y: standard deviation (units of y; 0 = none).  Training and "
                        "held-out plants get independent streams (jaxdsc.scenario.MeasurementNoise)")
    g.add_argument("--noise-dt", type=_positive_float, default=1e-3, metavar="S",
                   help="sample-and-hold period of the noise (s; a multiple of --dt and --eval-dt)")
    g.add_argument("--controller", choices=CONTROLLERS, default="dsc",
                   help="dsc: the paper's dynamic surface control; backstepping: the same design with exact "
                        "virtual-control derivatives (automatic differentiation); pid: a PID baseline "
                        "(jaxdsc.controllers)")
    g.add_argument("--tune", type=_gain_names, default=None, metavar="G[,G...]",
                   help="comma-separated gains and design parameters to tune (default: "
                        f"{','.join(DEFAULT_TUNE)} for dsc, the same without tau for backstepping, "
                        f"{','.join(default_tune('pid'))} for pid); tunable for dsc: {','.join(DEFAULT_BOUNDS)} and "
                        "rules (one shared rule base), rules_input (per approximator and input), theta0; "
                        "backstepping: the same without tau; pid: kp,ki,kd,tf,kaw,v_max")

    c = p.add_argument_group("cost weights (jaxdsc.tune.CostWeights; each term is O(1) for the paper's gains)")
    c.add_argument("--w-track", type=_nonneg_float, default=float(w.track), metavar="W",
                   help="weight of <z1^2>/z_ref^2 over the horizon")
    c.add_argument("--w-late", type=_nonneg_float, default=float(w.late), metavar="W",
                   help="weight of <z1^2>/z_ref^2 after the transient (second half of the horizon)")
    c.add_argument("--w-effort", type=_nonneg_float, default=float(w.effort), metavar="W",
                   help="weight of <v^2>/v_ref^2")
    c.add_argument("--w-chatter", type=_nonneg_float, default=float(w.chatter), metavar="W",
                   help="weight of <vdot^2>/vdot_ref^2 (chattering of the control)")
    c.add_argument("--w-sat", type=_nonneg_float, default=float(w.sat), metavar="W",
                   help="weight of <max(|v| - M, 0)^2> (saturation penalty)")
    c.add_argument("--w-peak", type=_nonneg_float, default=float(w.peak), metavar="W",
                   help="weight of max(peak|v| - M, 0)^2, peak|v| a smooth maximum of |v| over the run")
    c.add_argument("--v-limit", type=_positive_float, default=float(w.v_limit), metavar="M",
                   help="M of the saturation and peak penalties (Assumption 4)")
    c.add_argument("--v-soft", type=_positive_float, default=float(w.v_soft), metavar="S",
                   help="softness of the smooth maximum: s log sum exp(|v_k|/s), at most s log(steps) above max|v|")

    o = p.add_argument_group("optimiser")
    o.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD,
                   help="adam: Adam on the batch gradient; lbfgs: L-BFGS with a backtracking line search "
                        "(--objective mean|log); cmaes: CMA-ES (population evaluated as one batch); random: (1+1)-ES")
    o.add_argument("--budget-s", type=_positive_float, default=None, metavar="S",
                   help="wall-clock budget of the iterations in seconds (compilation excluded, reported apart); "
                        "the run also stops at --iters or by --patience")
    o.add_argument("--sigma0", type=_positive_float, default=0.5, help="CMA-ES initial step size / (1+1)-ES scale, in u")
    o.add_argument("--popsize", type=_positive_int, default=None, help="CMA-ES population (default 4 + 3 ln d)")
    o.add_argument("--per-rule", action="store_true", help="tune gamma and sigma_theta per rule, (n, Q)")
    o.add_argument("--iters", type=_positive_int, default=100, metavar="N",
                   help="stop after N iterations (CMA-ES: generations; may grow on --resume)")
    o.add_argument("--lr", type=_positive_float, default=0.1, help="peak learning rate (warmup-cosine schedule)")
    o.add_argument("--schedule-iters", type=_positive_int, default=None, metavar="N",
                   help="length of the learning-rate schedule (default: --iters of the run that starts; on "
                        "--resume: the checkpoint's).  Fix it to extend a run later with a larger --iters and "
                        "still follow the iterates of one uninterrupted run")
    o.add_argument("--mode", choices=("reverse", "forward"), default="reverse",
                   help="gradient mode: reverse (adjoint through a tape of the delayed signals) or forward "
                        "(one pass carrying a tangent per gain scalar; for a few gains)")
    o.add_argument("--objective", choices=("log", "mean", "unit"), default="log",
                   help="gradient of mean log J (robust when one plant's J dwarfs the others') or of mean J")
    o.add_argument("--smooth", type=_smooth_widths, default=None, metavar="VDOT,CHAT",
                   help="adam: take the gradient on a smoothed surrogate of the training cost (widths of the "
                        "backlash reversals in v/s and of the c-hat projection gate; tune.Gradient.smooth_vdot, "
                        "smooth_chat); the cost reported and the best iterate stay the exact model's")
    o.add_argument("--patience", type=_positive_int, default=20, metavar="N",
                   help="early stop after N iterations without a 0.1%% improvement of the best batch cost")
    o.add_argument("--init", type=Path, default=None, metavar="GAINS_JSON",
                   help="start from the tuned gains of an earlier run (its gains.json, or the folder holding it) "
                        "instead of the paper's: fine-tuning, e.g. of --tune c_min on a larger batch of short "
                        "start-up runs.  The random-search baseline starts there too; 'paper' stays the preset's "
                        "gains and 'start' is added to the tables")
    o.add_argument("--baseline", action="store_true",
                   help="also run tune.random_search with as many batch-cost evaluations as gradient iterations "
                        "were run (simulation counts of both are recorded)")

    e = p.add_argument_group("evaluation")
    e.add_argument("--eval-horizon", type=_positive_float, default=50.0, metavar="S",
                   help="horizon of the held-out evaluation and of the figures, seconds")
    e.add_argument("--eval-dt", type=_positive_float, default=DEFAULT_DT, metavar="DT",
                   help="RK4 step of the held-out evaluation and of the figures (the preset's default)")
    e.add_argument("--eval-batch", type=_positive_int, default=16, metavar="N",
                   help=f"held-out perturbed plants (drawn with seed + {HELDOUT_SEED_OFFSET})")

    r = p.add_argument_group("output")
    r.add_argument("--out", type=Path, default=Path("runs/tune"), metavar="DIR", help="output directory")
    r.add_argument("--resume", action="store_true", help=f"continue from DIR/{CHECKPOINT}")
    r.add_argument("--force", action="store_true",
                   help=f"start afresh even though DIR/{CHECKPOINT} exists (it is overwritten)")
    r.add_argument("-q", "--quiet", action="store_true",
                   help="no progress bar or status messages (errors and the final table are still printed)")
    return p


# ----------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _py(x: Any) -> Any:
    """JSON-friendly copy: numpy -> Python, non-finite floats -> None."""
    if isinstance(x, dict):
        return {str(k): _py(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_py(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, (str, bytes, bool, int)) or x is None:
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, np.ndarray) or hasattr(x, "__array__"):  # numpy / jax arrays and scalars
        a = np.asarray(x)
        return _py(a.tolist()) if a.ndim else _py(a.item())
    return x


def _dumps(doc: Any, indent: int | None = None) -> str:
    return json.dumps(_py(doc), indent=indent, allow_nan=False)


def _versions() -> dict[str, Any]:
    import jax

    out = {"python": platform.python_version(), "platform": platform.platform(), "cpu": cpu_model(),
           "cpu_count": os.cpu_count()}
    for pkg in ("jaxdsc", "jax", "jaxlib", "optax", "numpy", "matplotlib"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    out["jax_backend"] = jax.default_backend()
    out["float_dtype"] = str(np.dtype(jax.numpy.result_type(float)))
    return out


class Progress:
    """tqdm bar if available (and not quiet), else one plain line per iteration."""

    def __init__(self, total: int, initial: int, quiet: bool) -> None:
        self.quiet = quiet
        self.total = total
        self.bar = None
        self.t_last = time.perf_counter()
        if quiet:
            return
        try:
            from tqdm import tqdm
        except ImportError:
            return
        self.bar = tqdm(total=total, initial=initial, desc="tuning", unit="it", file=sys.stderr,
                        dynamic_ncols=True)

    def update(self, row: dict[str, Any], best: float) -> None:
        if self.quiet:
            return
        now = time.perf_counter()
        if self.bar is not None:
            self.bar.set_postfix_str(f"cost={row['cost']:.4g} best={best:.4g}", refresh=False)
            self.bar.update(1)
        else:
            print(f"iter {row['iter'] + 1}/{self.total}  cost {row['cost']:.6g}  best {best:.6g}  "
                  f"|grad| {row.get('grad_norm', float('nan')):.3g}  diverged {row['diverged_frac']:.0%}  "
                  f"({now - self.t_last:.1f} s)", file=sys.stderr, flush=True)
        self.t_last = now

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


# ----------------------------------------------------------------------------------------------
# checkpoint
# ----------------------------------------------------------------------------------------------


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            ck = pickle.load(f)
    except FileNotFoundError:
        raise SettingsError(f"--resume: no checkpoint at {path}") from None
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as e:
        raise SettingsError(f"cannot read the checkpoint {path}: {e}") from e
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise SettingsError(f"{path} is not a checkpoint of this script (format {FORMAT})")
    return ck


def save_checkpoint(path: Path, ck: dict[str, Any]) -> None:
    from jaxdsc._io import atomic_write_bytes

    atomic_write_bytes(path, pickle.dumps(ck, protocol=pickle.HIGHEST_PROTOCOL))


def write_log(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """Rewrite the whole log atomically (so a resumed run never duplicates a row)."""
    from jaxdsc._io import atomic_write_text

    atomic_write_text(path, "".join(_dumps(r) + "\n" for r in rows))


def settings_diff(saved: dict[str, Any], now: dict[str, Any]) -> list[str]:
    out = []
    for k in TRAIN_KEYS:
        if saved.get(k) != now.get(k):
            out.append(f"{k}: checkpoint {saved.get(k)!r}, now {now.get(k)!r}")
    return out


# ----------------------------------------------------------------------------------------------
# evaluation and figures
# ----------------------------------------------------------------------------------------------


def evaluate(space: Any, u: Any, batch: Any, weights: Any) -> dict[str, Any]:
    """Mean cost and its terms, RMS z1 (mean, max), max |v| (max), diverged count over a batch."""
    from jaxdsc import tune

    # tune.batch_cost is cached per gain space: the baseline and every main() call share one program
    j, aux = tune.batch_cost(space)(u, batch, weights)
    aux = {k: np.asarray(v) for k, v in aux.items()}
    out: dict[str, Any] = {"cost": float(j)}
    for k in ("track", "late", "effort", "chatter", "sat", "peak"):
        out[k] = float(np.mean(aux[k]))
    out["rms_z1"] = float(np.mean(aux["rms_z1"]))
    out["rms_z1_max"] = float(np.max(aux["rms_z1"]))
    out["max_v"] = float(np.max(aux["max_v"]))
    out["n_diverged"] = int(np.sum(aux["diverged"]))
    out["n"] = int(aux["cost"].shape[0])
    out["cost_per_sample"] = aux["cost"].tolist()
    return out


def _with_gains(batch: Any, gains: Any) -> Any:
    """``batch`` with every sample's gains replaced by ``gains``."""
    from jaxdsc.scenario import broadcast

    return batch.replace(gains=broadcast(gains, batch.x0.shape[0]))


def nominal_rollout(sc: Any, gains: Any, weights: Any) -> Any:
    import jax

    from jaxdsc import sim

    res = sim.rollout(sc.replace(gains=gains), record=RECORD, v_limit=float(weights.v_limit),
                      v_soft=float(weights.v_soft))
    return jax.tree.map(lambda x: None if x is None else np.asarray(x), res)


def nominal_stats(res: Any, sc: Any, weights: Any) -> dict[str, Any]:
    from jaxdsc import tune

    cfg = sc.config
    terms = {k: float(v) for k, v in tune.cost_terms(res, weights, cfg.t_final, cfg.transient_time).items()}
    cost = sum(terms.values())
    if bool(np.asarray(res.diverged)) or not math.isfinite(cost):
        cost = float(weights.diverged_cost)
    valid = np.asarray(res.valid, bool)
    z1 = np.asarray(res.z1, float)[valid]
    return {
        "cost": cost,
        **terms,
        "rms_z1": float(np.sqrt(np.mean(z1**2))) if z1.size else None,
        "rms_z1_exact": float(np.sqrt(np.asarray(res.integrals.iz1) / float(np.asarray(res.t)[-1]))),
        "max_abs_z1": float(np.max(np.abs(z1))) if z1.size else None,
        "max_v": float(np.asarray(res.integrals.max_v)),
        "diverged": bool(np.asarray(res.diverged)),
        "t_diverged": float(np.asarray(res.t_diverged)),
    }


def _masked(res: Any, field: str) -> np.ndarray:
    y = np.asarray(getattr(res, field), float)
    return np.where(np.asarray(res.valid, bool), y, np.nan)


def plot_compare(runs: dict[str, Any], field: str, path: Path, title: str, ylabel: str,
                 v_limit: float | None = None) -> Path:
    """Two panels: the signal of each design, and its magnitude on a log axis."""
    from matplotlib.figure import Figure

    from jaxdsc._io import atomic_open

    styles = {"paper": {"color": "C0", "lw": 0.7}, "tuned": {"color": "C3", "lw": 0.7},
              "baseline": {"color": "C2", "lw": 0.6, "ls": "--"}}
    fig = Figure(figsize=(9.0, 6.0), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    mags = []
    for label, res in runs.items():
        t = np.asarray(res.t, float)
        y = _masked(res, field)
        st = styles.get(label, {"lw": 0.7})
        ax1.plot(t, y, label=label, **st)
        mag = np.abs(y)
        mag[~(mag > 0)] = np.nan  # exact zeros (e.g. z1(0) = 0) have no place on a log axis
        mags.append(mag)
        ax2.semilogy(t, mag, label=label, **st)
        if bool(np.asarray(res.diverged)) and math.isfinite(float(np.asarray(res.t_diverged))):
            for ax in (ax1, ax2):
                ax.axvline(float(np.asarray(res.t_diverged)), color=st.get("color", "k"), ls=":", lw=1.0)
    if v_limit is not None:
        for s in (-1, 1):
            ax1.axhline(s * v_limit, color="0.4", ls="--", lw=0.6)
        ax2.axhline(v_limit, color="0.4", ls="--", lw=0.6, label=f"M = {v_limit:g}")
    finite = np.concatenate([m[np.isfinite(m)] for m in mags]) if mags else np.zeros(0)
    if finite.size:  # at most six decades below the largest value
        ax2.set_ylim(max(float(finite.min()), float(finite.max()) * 1e-6) * 0.8, float(finite.max()) * 1.5)
    ax1.set_ylabel(ylabel)
    ax2.set_ylabel(f"|{ylabel}|")
    ax2.set_xlabel("Time (s)")
    for ax in (ax1, ax2):
        ax.grid(True, lw=0.3, alpha=0.5)
        ax.legend(loc="upper right", fontsize=8)
    ax1.set_title(title, fontsize=10)
    with atomic_open(path) as f:
        fig.savefig(f, format="png", dpi=120)
    return path


def format_table(rows: list[tuple[str, str, dict[str, Any]]]) -> str:
    head = f"{'data':<10} {'gains':<9} {'cost':>11} {'RMS z1':>11} {'max|v|':>10} {'chatter':>10} {'diverged':>9}"
    lines = [head, "-" * len(head)]
    def f(m: dict[str, Any], k: str) -> str:
        v = m.get(k)
        return "n/a" if v is None else format(v, ".4g")

    for data, label, m in rows:
        div = f"{m['n_diverged']}/{m['n']}" if "n" in m else ("yes" if m.get("diverged") else "no")
        lines.append(f"{data:<10} {label:<9} {f(m, 'cost'):>11} {f(m, 'rms_z1'):>11} {f(m, 'max_v'):>10} "
                     f"{f(m, 'chatter'):>10} {div:>9}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# main
# ----------------------------------------------------------------------------------------------


def _train_settings(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "preset": args.preset,
        "batch": args.batch,
        "horizon": args.horizon,
        "dt": args.dt,
        "seed": args.seed,
        "weights": {WEIGHT_OPTIONS[k]: float(getattr(args, k)) for k in WEIGHT_OPTIONS},
        "tune": list(args.tune if args.tune is not None else default_tune(args.controller)),
        "lr": args.lr,
        "mode": args.mode,
        "objective": args.objective,
        "patience": args.patience,
        "schedule_iters": args.schedule_iters,
        "clip": CLIP,
        "heldout_seed_offset": HELDOUT_SEED_OFFSET,
        # only when used, so checkpoints written before the option existed stay resumable
        **({"noise": args.noise, "noise_dt": args.noise_dt} if args.noise > 0 else {}),
        **({"init": _init_gains_dict(args.init)} if args.init is not None else {}),
        **({"method": args.method, "method_options": _method_options(args)} if args.method != "adam" else {}),
        **({"budget_s": args.budget_s} if args.budget_s is not None else {}),
        **({"per_rule": True} if args.per_rule else {}),
        **({"smooth": list(args.smooth)} if args.smooth is not None else {}),
        **({"controller": args.controller} if args.controller != "dsc" else {}),
    }


def _method_options(args: argparse.Namespace) -> dict[str, Any]:
    """Keyword arguments of tune.make_method for a non-Adam method."""
    if args.smooth is not None:
        raise SettingsError("--smooth applies to --method adam only (a gradient on the smoothed surrogate)")
    if args.method == "cmaes":
        return {"sigma0": args.sigma0, "popsize": args.popsize, "seed": args.seed}
    if args.method == "random":
        return {"scale": args.sigma0, "seed": args.seed}
    if args.objective not in ("mean", "log"):
        raise SettingsError("--method lbfgs needs --objective mean or log (its line search needs a value)")
    return {"objective": args.objective, "mode": args.mode}


def _method(settings: dict[str, Any]) -> Any:
    from jaxdsc import tune

    if settings.get("method", "adam") == "adam":
        opt = tune.make_optimizer(lr=settings["lr"], iters=settings["schedule_iters"], clip=settings["clip"])
        sv, sc = settings.get("smooth", (0.0, 0.0))
        return tune.Gradient(opt=opt, mode=settings["mode"], objective=settings["objective"],
                             smooth_vdot=sv, smooth_chat=sc)
    return tune.make_method(settings["method"], **settings["method_options"])


def _init_gains_dict(path: Path) -> dict[str, Any]:
    """The 'tuned' gains of an earlier run's gains.json (``path`` or ``path``/gains.json)."""
    f = path / GAINS_JSON if path.is_dir() else path
    try:
        d = json.loads(f.read_text())
        return dict(d["tuned"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SettingsError(f"--init {path}: cannot read the tuned gains of a gains.json ({e})") from e


def _scenario(name: str, dt: float, t_final: float, what: str, noise: float = 0.0, noise_dt: float = 1e-3,
              seed: int = 0, controller: str = "dsc") -> Any:
    from jaxdsc import presets, scenario

    try:
        sc = presets.get(name, dt=dt, t_final=t_final, controller=controller)
        if noise > 0:
            sc = sc.with_noise(noise, seed, noise_dt=noise_dt)
        scenario.validate_config(sc.config)
    except ValueError as e:
        raise SettingsError(f"{what}: {e}") from e
    return scenario.as_float(sc)


def _sample(sc: Any, n: int, seed: int, what: str) -> Any:
    import jax.numpy as jnp

    from jaxdsc import montecarlo, scenario

    unc = montecarlo.default_uncertainty()
    try:
        unc.validate(sc)
        batch = montecarlo.sample(sc, unc, jnp.arange(n), seed)
        scenario.validate(batch, (n,))
    except ValueError as e:
        raise SettingsError(f"{what}: {e}") from e
    return batch


def run(args: argparse.Namespace) -> int:
    from jaxdsc import controllers, tune
    from jaxdsc._io import atomic_write_text

    def say(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    session_start = _now()
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise SettingsError(f"--out {out} exists and is not a directory")
    ck_path = out / CHECKPOINT
    settings = _train_settings(args)

    # ---- checkpoint / settings ------------------------------------------------------------
    ck: dict[str, Any] | None = None
    if args.resume:
        ck = load_checkpoint(ck_path)
        saved = ck["settings"]
        if settings["schedule_iters"] is None:
            settings["schedule_iters"] = saved.get("schedule_iters")
        diff = settings_diff(saved, settings)
        if diff:
            raise SettingsError("--resume: settings differ from the checkpoint's:\n  " + "\n  ".join(diff)
                                + "\n(start a new run with another --out, or --force to overwrite)")
        if ck["state"]["it"] > args.iters:
            raise SettingsError(f"--resume: the checkpoint is at iteration {ck['state']['it']}, "
                                f"beyond --iters {args.iters}")
    else:
        if ck_path.exists() and not args.force:
            raise SettingsError(f"{ck_path} exists: pass --resume to continue that run, or --force to start afresh")
        if settings["schedule_iters"] is None:
            settings["schedule_iters"] = args.iters
        if (out / GAINS_JSON).exists():  # a previous run's result must not pass for this one's
            (out / GAINS_JSON).unlink()

    space = tune.GainSpace(names=tuple(settings["tune"]), per_rule=bool(settings.get("per_rule", False)))
    weights = tune.CostWeights(**settings["weights"])
    train_sc = _scenario(args.preset, args.dt, args.horizon, "training scenario", args.noise, args.noise_dt, args.seed,
                         args.controller)
    paper_gains = train_sc.gains
    if "init" in settings:
        try:
            train_sc = train_sc.replace(gains=tune.gains_from_dict(settings["init"], paper_gains))
        except ValueError as e:
            raise SettingsError(f"--init: {e}") from e
    # where the optimisation (and the baseline) starts, with the tuned extras (rules, θ̂(0)) explicit
    try:
        space.check(train_sc)
    except ValueError as e:
        raise SettingsError(f"--tune: {e}") from e
    train_sc = space.explicit(train_sc)
    base_gains = train_sc.gains
    try:
        u0 = space.to_unconstrained(base_gains)
        method = _method(settings)
    except ValueError as e:
        raise SettingsError(str(e)) from e

    say(f"training batch: {args.batch} perturbed '{args.preset}' plants (seed {args.seed}), "
        f"horizon {args.horizon:g} s, dt {args.dt:g} s ({train_sc.config.steps} RK4 steps)")
    train = _sample(train_sc, args.batch, args.seed, "training batch")

    if ck is not None:
        try:
            state = tune.state_from_payload(ck["state"], method)
        except (ValueError, KeyError) as e:
            raise SettingsError(f"--resume: the checkpoint's optimiser state does not fit ({e})") from e
        log_rows = list(ck["log"])[: state.it]
        meta = dict(ck["meta"])
        meta["sessions"] = list(meta.get("sessions", [])) + [{"start": session_start, "from_iter": state.it}]
        say(f"resuming {ck_path} at iteration {state.it} (best cost {state.best_cost:.6g})")
    else:
        state = tune.init_state(space, base_gains, method)
        log_rows = []
        meta = {"started": session_start, "train_wall_s": 0.0, "sessions": [{"start": session_start, "from_iter": 0}]}
    out.mkdir(parents=True, exist_ok=True)

    # ---- optimisation -----------------------------------------------------------------------
    session_it0 = state.it
    t_session = time.perf_counter()
    wall0 = float(meta["train_wall_s"])
    iter_walls: list[float] = []
    saved_it = [state.it]  # iterations held by the checkpoint on disk

    def checkpoint(st: Any, row: dict[str, Any]) -> None:
        now = time.perf_counter()
        iter_walls.append(now - t_iter[0])
        t_iter[0] = now
        g = space.to_gains(st.last_eval, base_gains)  # the design whose cost the row reports
        meta["train_wall_s"] = wall0 + (now - t_session)
        log_rows.append(dict(row, best_cost=st.best_cost, stale=st.stale, wall_s=round(iter_walls[-1], 4),
                             time=_now(), gains=tune.design_dict(space, g)))
        save_checkpoint(ck_path, {"format": FORMAT, "settings": settings, "state": tune.state_to_payload(st, method),
                                  "log": log_rows, "meta": meta})
        saved_it[0] = st.it
        write_log(out / LOG, log_rows)
        progress.update(row, st.best_cost)

    if state.it == 0 and not log_rows:
        # a checkpoint before the first iteration, so that --resume works from the very start
        save_checkpoint(ck_path, {"format": FORMAT, "settings": settings, "state": tune.state_to_payload(state, method),
                                  "log": log_rows, "meta": meta})
    write_log(out / LOG, log_rows)
    if state.it < args.iters and state.stale < args.patience:
        how = f"{args.mode} mode" if settings.get("method", "adam") in ("adam", "lbfgs") else "derivative-free"
        say(f"optimising {', '.join(space.names)} (d = {space.size(u0)}) with {settings.get('method', 'adam')} "
            f"({how}), iterations {state.it + 1}..{args.iters}"
            + (f", budget {args.budget_s:g} s" if args.budget_s else "") + "; compiling first")
    progress = Progress(args.iters, state.it, args.quiet)
    t_iter = [time.perf_counter()]
    try:
        state = tune.optimize(space, train, weights, args.iters, state=state, patience=args.patience,
                              callback=checkpoint, method=method, budget_s=settings.get("budget_s"))
    except KeyboardInterrupt:
        progress.close()
        print(f"\ninterrupted; {ck_path} holds {saved_it[0]} iteration(s) — rerun with --resume to continue",
              file=sys.stderr)
        return 130
    progress.close()
    # the final state (again, with this session in its metadata; a no-op run also records itself)
    save_checkpoint(ck_path, {"format": FORMAT, "settings": settings, "state": tune.state_to_payload(state, method),
                              "log": log_rows, "meta": meta})
    stopped = ("patience" if state.stale >= args.patience else "iters" if state.it >= args.iters else "budget")
    n_iter = state.it
    session_iters = n_iter - session_it0
    if not state.history:
        raise SettingsError("no iteration was run")
    costs = [r["cost"] for r in state.history]
    best_iter = int(np.argmin(costs))
    tuned_u = state.best_u
    tuned_gains = space.to_gains(tuned_u, base_gains)
    start = "starting" if "init" in settings else "paper"
    say(f"optimisation done: {n_iter} iterations (stopped by {stopped}); best training cost "
        f"{state.best_cost:.6g} at iteration {best_iter} ({start} gains: {costs[0]:.6g})")
    if best_iter == 0:
        say(f"  no iterate beat the {start} gains on the training batch: the 'tuned' gains are the {start} gains")

    # ---- baseline ---------------------------------------------------------------------------
    baseline = None
    t0 = time.perf_counter()
    start_train = evaluate(space, u0, train, weights)  # also compiles the batch cost before timing the baseline
    eval_wall_paper = time.perf_counter() - t0
    t0 = time.perf_counter()
    if args.baseline:
        say(f"random-search baseline: {n_iter} batch-cost evaluations ...")
        rs_u, rs_trace = tune.random_search(space, train, weights, base_gains, n_evals=n_iter, seed=args.seed)
        baseline = {"u": rs_u, "trace": [float(x) for x in rs_trace], "gains": space.to_gains(rs_u, base_gains)}
    baseline_wall = time.perf_counter() - t0

    # ---- evaluation -------------------------------------------------------------------------
    t0 = time.perf_counter()
    say(f"evaluating on the training batch and on {args.eval_batch} held-out plants "
        f"(seed {args.seed + HELDOUT_SEED_OFFSET}, horizon {args.eval_horizon:g} s, dt {args.eval_dt:g} s) ...")
    eval_sc = _scenario(args.preset, args.eval_dt, args.eval_horizon, "evaluation scenario", args.noise, args.noise_dt,
                        args.seed + HELDOUT_SEED_OFFSET, args.controller)
    heldout = _sample(eval_sc.replace(gains=base_gains), args.eval_batch, args.seed + HELDOUT_SEED_OFFSET,
                      "held-out batch")
    # each design's u in the gain space; the batches carry the starting gains (the untuned fields).
    # With --init the paper's gains differ from them in untuned fields too: None = evaluate the
    # paper's gains as they are, on batches carrying them
    designs: dict[str, Any] = {"paper": u0}
    if "init" in settings:
        designs["start"] = u0
        designs["paper"] = None  # the paper's gains as they are: an empty gain space on paper-gain batches
    designs["tuned"] = tuned_u
    if baseline is not None:
        designs["baseline"] = baseline["u"]
    results: dict[str, dict[str, Any]] = {"train": {}, "heldout": {}}
    for label, u in designs.items():
        if u is None:
            none = tune.GainSpace(names=())
            results["train"][label] = evaluate(none, {}, _with_gains(train, paper_gains), weights)
            results["heldout"][label] = evaluate(none, {}, _with_gains(heldout, paper_gains), weights)
            continue
        results["train"][label] = start_train if u is u0 else evaluate(space, u, train, weights)
        results["heldout"][label] = evaluate(space, u, heldout, weights)
    gains_of = {"paper": paper_gains, **({"start": base_gains} if "init" in settings else {}), "tuned": tuned_gains}
    if baseline is not None:
        gains_of["baseline"] = baseline["gains"]
    nominal_runs = {label: nominal_rollout(eval_sc, g, weights) for label, g in gains_of.items()}
    nominal = {label: nominal_stats(r, eval_sc, weights) for label, r in nominal_runs.items()}
    eval_wall = time.perf_counter() - t0 + eval_wall_paper

    title = (f"{args.preset}, nominal plant, dt = {args.eval_dt:g} s, T = {args.eval_horizon:g} s: "
             f"paper vs tuned gains")
    figs = [
        plot_compare({k: nominal_runs[k] for k in ("paper", "tuned")}, "z1", out / FIG_TRACKING,
                     f"Tracking error $z_1$ — {title}", "$z_1$"),
        plot_compare({k: nominal_runs[k] for k in ("paper", "tuned")}, "v", out / FIG_CONTROL,
                     f"Control $v$ — {title}", "$v$", v_limit=float(weights.v_limit)),
    ]

    # ---- simulation counts ------------------------------------------------------------------
    grad_sims_per_sample = 1  # forward mode: value and tangents in one pass
    walls_warm = iter_walls[1:] if len(iter_walls) > 1 else iter_walls
    sims = {
        "unit": "one closed-loop simulation of one plant over the training horizon "
                f"({train_sc.config.steps} RK4 steps) unless stated",
        "gradient": {
            "iterations": n_iter,
            "iterations_this_session": session_iters,
            "simulations": n_iter * args.batch * grad_sims_per_sample,
            "kind": ("each a forward pass plus a reverse (adjoint) pass; the reverse pass also recomputes the "
                     "trajectory segment by segment from a tape, so one is several times a forward-only simulation"
                     if args.mode == "reverse" else
                     f"per plant and iteration: one forward-mode simulation carrying the value and "
                     f"{sum(int(np.size(v)) for v in u0.values())} tangents"),
            "wall_s_per_iteration_median": float(np.median(walls_warm)) if walls_warm else None,
        },
        "evaluation": {
            "train": len(designs) * args.batch,
            "heldout": len(designs) * args.eval_batch,
            "heldout_unit": f"{eval_sc.config.steps} RK4 steps",
            "nominal_rollouts": len(nominal_runs),
            "kind": "forward-only",
        },
        "wall_s": {"train_total": round(float(meta["train_wall_s"]), 3), "baseline": round(baseline_wall, 3),
                   "evaluation": round(eval_wall, 3)},
    }
    if baseline is not None:
        sims["baseline"] = {
            "batch_cost_evaluations": len(baseline["trace"]),
            "simulations": len(baseline["trace"]) * args.batch,
            "kind": "forward-only (one of them is the paper gains, the starting point)",
            "wall_s_per_evaluation": round(baseline_wall / max(1, len(baseline["trace"])), 4),
            "wall_note": "the batch cost was compiled before this was timed",
        }

    # ---- gains.json ---------------------------------------------------------------------------
    all_settings = dict(settings, iters=args.iters, eval_horizon=args.eval_horizon, eval_dt=args.eval_dt,
                        eval_batch=args.eval_batch, eval_seed=args.seed + HELDOUT_SEED_OFFSET,
                        baseline=args.baseline, uncertainty=_uncertainty_dict(), out=str(out),
                        bounds={n: list(space.bound(n)) if n in controllers.ALL_BOUNDS else
                                (list(tune.RULE_WIDTH_BOUNDS) if n.startswith("rules") else None)
                                for n in space.names})
    doc = {
        "format": FORMAT,
        "preset": args.preset,
        "controller": args.controller,
        "tuned_names": list(space.names),
        "tuned": tune.gains_to_dict(tuned_gains),
        "paper": tune.gains_to_dict(paper_gains),
        **({"start": tune.gains_to_dict(base_gains), "init": str(args.init)} if "init" in settings else {}),
        "baseline": tune.gains_to_dict(baseline["gains"]) if baseline is not None else None,
        "optimisation": {
            "iterations": n_iter, "stopped_by": stopped, "best_iter": best_iter,
            "best_train_cost": state.best_cost, "initial_train_cost": costs[0],
            "final_grad_norm": state.history[-1].get("grad_norm"),
            "method": settings.get("method", "adam"), "method_options": settings.get("method_options", {}),
            "d": space.size(u0), "budget_s": settings.get("budget_s"),
            "wall_s_iterations": round(state.wall_s, 3), "compile_s": round(state.compile_s, 3),
            "simulations": state.sims,
            "wall_note": "wall_s_iterations is the time spent in iterations (what --budget-s limits); "
                         "compile_s is the compilation before the first timed iteration of each session",
            "tuned_is": "the iterate with the lowest training batch cost seen (TuneState.best_u)",
        },
        "costs": results,
        "nominal": nominal,
        "baseline_trace": baseline["trace"] if baseline is not None else None,
        "simulations": sims,
        "settings": all_settings,
        "versions": _versions(),
        "timestamps": {"started": meta["started"], "sessions": meta["sessions"], "finished": _now()},
        "files": [CHECKPOINT, LOG, GAINS_JSON, FIG_TRACKING, FIG_CONTROL],
    }
    atomic_write_text(out / GAINS_JSON, _dumps(doc, indent=2) + "\n")

    # ---- table ------------------------------------------------------------------------------
    rows = []
    for data, key in (("train", "train"), ("held-out", "heldout")):
        for label in designs:
            rows.append((data, label, results[key][label]))
    for label, st in nominal.items():
        rows.append(("nominal", label, dict(st, rms_z1=st["rms_z1_exact"])))
    print(f"\nbefore (paper) / after (tuned) — train: {args.batch} plants, {args.horizon:g} s; held-out: "
          f"{args.eval_batch} plants, {args.eval_horizon:g} s; nominal: {args.eval_horizon:g} s")
    print(format_table(rows))
    for p in [ck_path, out / LOG, out / GAINS_JSON, *figs]:
        say(f"  wrote {p}")
    return 0


def _uncertainty_dict() -> dict[str, Any]:
    from jaxdsc import montecarlo

    return montecarlo.default_uncertainty().to_dict()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 2 bad options/checkpoint, 130 interrupted)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return run(args)
    except SettingsError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # outside the optimisation loop (which reports its own interruption)
        print(f"\n{PROG}: interrupted; --resume continues from the last checkpoint", file=sys.stderr)
        return 130


if __name__ == "__main__":
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    sys.exit(main())
