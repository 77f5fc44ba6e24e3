#!/usr/bin/env python
"""Robust tuning of the controller's design over a batch of perturbed plants.

    python tuning/optimize_gains.py [options]          (see --help)

A thin command over :func:`jaxdsc.runs.train`: the options become the run's ``settings`` and the
evaluation settings; the library samples the training plants, runs ``tune.optimize`` (CMA-ES by
default on the gains, K and the shared rule base, ``DEFAULT_METHOD`` / ``DEFAULT_TUNE``, with a training
margin: benchmarks/RESULTS.md "defaults-m23p50"), checkpoints after every
iteration, evaluates the paper's and the tuned design on the training, held-out and nominal plants
and writes gains.json and two figures, every file atomically, one writer per ``--out``.

Resume semantics: ``--resume`` refuses when a setting that defines the iterates differs from the
checkpoint's (``jaxdsc.runs.TRAIN_KEYS``; the message names it).  ``--iters`` may grow.  The
learning-rate schedule's length is ``--schedule-iters``, fixed when the run starts (default: that
run's ``--iters``), so a resumed run follows exactly the iterates of an uninterrupted one.
Evaluation settings (``--eval-*``, ``--baseline``) may change on resume.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from jaxdsc import runs
from jaxdsc._cli import nonneg_float as _nonneg_float
from jaxdsc._cli import positive_float as _positive_float
from jaxdsc._cli import positive_int as _positive_int
from jaxdsc.tune import DEFAULT_TUNED, METHODS
from jaxdsc.tune import default_names as default_tune  # --tune's default for --controller

PROG = "optimize_gains.py"
# The defaults follow benchmarks/RESULTS.md "defaults-m23p50" (docs/methods.md "The CLI's defaults"): CMA-ES on
# the gains, K and the rule base with a 2-unit training margin, <= 250 generations, patience 50.
DEFAULT_METHOD = "cmaes"
DEFAULT_TUNE = DEFAULT_TUNED + ("K", "rules")  # the library's default gains, the observer gain and the rule base
CONTROLLERS = ("dsc", "backstepping", "pid")

CHECKPOINT, LOG, GAINS_JSON, HELDOUT_SEED_OFFSET = runs.CHECKPOINT, runs.LOG, runs.GAINS_JSON, runs.HELDOUT_SEED_OFFSET
FIG_TRACKING, FIG_CONTROL = runs.FIG_TRACKING, runs.FIG_CONTROL

# CLI option -> CostWeights field
WEIGHT_OPTIONS = {"w_track": "track", "w_late": "late", "w_effort": "effort", "w_chatter": "chatter",
                  "w_sat": "sat", "w_peak": "peak", "v_limit": "v_limit", "v_soft": "v_soft"}


SettingsError = runs.RunError  # a problem with the options, the checkpoint or a gains file (exit status 2)


# ---- argument parsing ------------------------------------------------------------------------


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
            "(the preset's default study, jaxdsc.montecarlo.preset_uncertainty), then compare the paper's and the "
            "tuned gains on the training batch and on held-out perturbed plants."
        ),
        epilog=(
            f"Files written into DIR (all atomically): {CHECKPOINT} (resumable state, after every iteration), "
            f"{LOG} (one JSON row per iteration), {GAINS_JSON} (tuned and paper gains, costs before/after, "
            f"settings, versions, timestamps, simulation counts), {FIG_TRACKING} and {FIG_CONTROL} (nominal "
            "plant, eval horizon, paper vs tuned).  "
            "Resuming: --resume continues from the checkpoint's iteration and refuses if a setting that "
            "defines the iterates differs (preset, batch, horizon, dt, seed, weights, v-margin, --tune, lr, mode, "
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
    g.add_argument("--corners", action="store_true", help="the first 2**k training plants start at x0's corners (4: yue2017)")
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
    c.add_argument("--v-margin", type=_nonneg_float, default=2.0, metavar="D",
                   help="training margin: the optimiser's cost uses M - D; held-out and nominal scores keep M")
    c.add_argument("--v-soft", type=_positive_float, default=float(w.v_soft), metavar="S",
                   help="softness of the smooth maximum: s log sum exp(|v_k|/s), at most s log(steps) above max|v|")

    o = p.add_argument_group("optimiser")
    o.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD,
                   help="adam: Adam on the batch gradient; lbfgs: L-BFGS with a backtracking line search "
                        "(--objective mean|log); cmaes: CMA-ES (population evaluated as one batch); random: (1+1)-ES; "
                        "cmaes+adam: CMA-ES for --switch-after generations, then Adam from its best design")
    o.add_argument("--switch-after", type=_positive_int, default=20, metavar="N", help="see cmaes+adam")
    o.add_argument("--switch-below", type=_positive_float, default=None, metavar="C", help="cmaes+adam: switch at the "
                   "first generation >= N once the best training cost so far is <= C, at the latest at --switch-latest")
    o.add_argument("--switch-latest", type=_positive_int, default=None, metavar="L", help="see --switch-below")
    o.add_argument("--budget-s", type=_positive_float, default=None, metavar="S",
                   help="wall-clock budget of the iterations in seconds (compilation excluded, reported apart); "
                        "the run also stops at --iters or by --patience")
    o.add_argument("--sigma0", type=_positive_float, default=0.5, help="CMA-ES initial step size / (1+1)-ES scale, in u")
    o.add_argument("--popsize", type=_positive_int, default=None, help="CMA-ES population (default 4 + 3 ln d)")
    o.add_argument("--method-seed", type=int, default=None, metavar="N",
                   help="seed of the CMA-ES / (1+1)-ES random stream (default --seed): a restart on the same plants")
    o.add_argument("--per-rule", action="store_true", help="tune gamma and sigma_theta per rule, (n, Q)")
    o.add_argument("--iters", type=_positive_int, default=250, metavar="N",
                   help="stop after N iterations (CMA-ES: generations; may grow on --resume)")
    o.add_argument("--lr", type=_positive_float, default=0.1, help="peak learning rate (warmup-cosine schedule)")
    o.add_argument("--schedule-iters", type=_positive_int, default=None, metavar="N",
                   help="length of the learning-rate schedule (default: --iters of the run that starts; on "
                        "--resume: the checkpoint's).  Fix it to extend a run later with a larger --iters and "
                        "still follow the iterates of one uninterrupted run")
    o.add_argument("--mode", choices=("reverse", "forward"), default="reverse",
                   help="gradient mode: reverse (adjoint: one pass, or a tape for long or large batches) or forward "
                        "(one pass carrying a tangent per gain scalar; for a few gains)")
    o.add_argument("--objective", choices=("log", "mean", "unit"), default="log",
                   help="gradient of mean log J (robust when one plant's J dwarfs the others') or of mean J")
    o.add_argument("--smooth", type=_smooth_widths, default=None, metavar="VDOT,CHAT",
                   help="adam: take the gradient on a smoothed surrogate of the training cost (widths of the "
                        "backlash reversals in v/s and of the c-hat projection gate; tune.Gradient.smooth_vdot, "
                        "smooth_chat); the cost reported and the best iterate stay the exact model's")
    o.add_argument("--reject", type=_positive_float, default=None, metavar="F",
                   help="adam: an iterate costing over F (>= 1) x the best so far is rejected: back to the best, fresh Adam "
                        "state, half the step")
    o.add_argument("--patience", type=_positive_int, default=50, metavar="N",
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


# ---- progress, settings, main ----------------------------------------------------------------


class Progress:
    """tqdm bar if available (and not quiet), else one plain line per iteration."""

    def __init__(self, total: int, initial: int, quiet: bool) -> None:
        self.quiet, self.total, self.bar = quiet, total, None
        self.t_last = time.perf_counter()
        if quiet:
            return
        try:
            from tqdm import tqdm
        except ImportError:
            return
        self.bar = tqdm(total=total, initial=initial, desc="tuning", unit="it", file=sys.stderr, dynamic_ncols=True)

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


def _train_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The run's definition (jaxdsc.runs.train) from the options."""
    if args.method != "cmaes+adam" and (args.switch_below, args.switch_latest) != (None, None):
        raise SettingsError("--switch-below and --switch-latest apply to --method cmaes+adam only")
    return {
        "preset": args.preset, "batch": args.batch, "horizon": args.horizon, "dt": args.dt, "seed": args.seed,
        "weights": {WEIGHT_OPTIONS[k]: float(getattr(args, k)) for k in WEIGHT_OPTIONS},
        "tune": list(args.tune if args.tune is not None else default_tune(args.controller)),
        "lr": args.lr, "mode": args.mode, "objective": args.objective, "patience": args.patience,
        "schedule_iters": args.schedule_iters,
        "clip": runs.CLIP,
        "heldout_seed_offset": HELDOUT_SEED_OFFSET,
        # only when used, so checkpoints written before the option existed stay resumable
        **({"noise": args.noise, "noise_dt": args.noise_dt} if args.noise > 0 else {}),
        **({"init": runs.tuned_fields(runs.load_run(args.init, "--init"), args.init, args.controller, "--init")}
           if args.init is not None else {}),
        **({"method": args.method, "method_options": _method_options(args)} if args.method != "adam" else {}),
        **({"budget_s": args.budget_s} if args.budget_s is not None else {}),
        **({"per_rule": True} if args.per_rule else {}),
        **({"v_margin": args.v_margin} if args.v_margin else {}),
        **({"corners": True} if args.corners else {}),
        **({"smooth": list(args.smooth)} if args.smooth is not None else {}),
        **({"reject": args.reject} if args.reject is not None else {}),
        **({"controller": args.controller} if args.controller != "dsc" else {}),
    }


def _method_options(args: argparse.Namespace) -> dict[str, Any]:
    """Keyword arguments of tune.make_method for a non-Adam method (cmaes+adam: CMA-ES's and the switch's)."""
    if "adam" not in args.method and (args.smooth is not None or args.reject is not None):
        raise SettingsError("--smooth and --reject apply to --method adam and cmaes+adam only (gradient steps)")
    seed = args.seed if args.method_seed is None else args.method_seed
    if "cmaes" in args.method:
        sw = {"after": args.switch_after, "below": args.switch_below, "latest": args.switch_latest}
        return {"sigma0": args.sigma0, "popsize": args.popsize, "seed": seed,
                **({k: v for k, v in sw.items() if v is not None} if args.method == "cmaes+adam" else {})}
    if args.method == "random":
        return {"scale": args.sigma0, "seed": seed}
    if args.objective not in ("mean", "log"):
        raise SettingsError("--method lbfgs needs --objective mean or log (its line search needs a value)")
    return {"objective": args.objective, "mode": args.mode}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 2 bad options/checkpoint, 130 interrupted)."""
    args = build_parser().parse_args(argv)

    def say(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    def warn(msg: str) -> None:
        print(f"{PROG}: warning: {msg}", file=sys.stderr, flush=True)

    try:
        settings = _train_settings(args)  # (options refused before the progress bar appears)
        progress = Progress(args.iters, 0, args.quiet)
        try:
            res = runs.train(args.out, settings, args.iters, resume=args.resume, force=args.force,
                             evaluation=runs.Evaluation(args.eval_horizon, args.eval_dt, args.eval_batch, args.baseline),
                             say=say, warn=warn, on_iter=progress.update,
                             init_path=str(args.init) if args.init is not None else None)
        finally:
            progress.close()
        print(f"\nbefore (paper) / after (tuned) — train: {args.batch} plants, {args.horizon:g} s; held-out: "
              f"{args.eval_batch} plants, {args.eval_horizon:g} s; nominal: {args.eval_horizon:g} s")
        print(runs.format_table(res.table))
        for p in res.files:
            say(f"  wrote {p}")
    except runs.Interrupted as e:
        print(f"\ninterrupted; {e.path} holds {e.saved} iteration(s) — rerun with --resume to continue", file=sys.stderr)
        return 130
    except SettingsError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # outside the optimisation loop (which reports its own interruption)
        print(f"\n{PROG}: interrupted; --resume continues from the last checkpoint", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    sys.exit(main())
