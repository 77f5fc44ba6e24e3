"""A tuning run's folder: the one reader and writer of ``gains.json``, the resumable checkpoint,
and :func:`train`, the whole job of ``tuning/optimize_gains.py`` as a library call (brax keeps
its checkpointing in the library too; the command maps flags onto ``settings`` and prints).

A run is defined by its ``settings`` dict (JSON values: preset, batch, horizon, dt, seed, cost
weights, tuned names, method and its options, ...; the keys that define the iterates are
``TRAIN_KEYS``).  ``train`` samples the training plants, runs :func:`jaxdsc.tune.optimize`,
checkpoints after every iteration (atomically: a killed run loses at most the iteration in
flight, and ``resume=True`` continues bit for bit), then evaluates the paper's and the tuned
design on the training plants, on held-out plants and on the nominal plant, draws two figures
and writes ``gains.json`` (:func:`save_run`).

Files in the run folder: ``checkpoint.pkl``, ``log.jsonl``, ``gains.json``, ``tracking_error.png``,
``control.png``, and the lock ``.lock`` (one writer per folder, :func:`jaxdsc._io.lock_dir`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import importlib.metadata
import json
import os
import pickle
import platform
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import adjoint, controllers, montecarlo, observer, plotting, presets, scenario, sim, tune
from ._cli import cpu_model
from ._io import DirectoryInUse, atomic_write_bytes, atomic_write_text, dumps, lock_dir

FORMAT = 1  # of gains.json and of the checkpoint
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
              "per_rule", "controller", "smooth", "v_margin", "reject", "corners")


class RunError(ValueError):
    """A problem with a run's settings, its checkpoint or a gains file (the message says which)."""


class Interrupted(KeyboardInterrupt):
    """:func:`train` was interrupted (Ctrl-C); ``saved`` iterations are in the checkpoint ``path``."""

    def __init__(self, path: Path, saved: int) -> None:
        super().__init__(f"{path} holds {saved} iteration(s)")
        self.path, self.saved = path, saved


def now() -> str:
    """UTC time, ISO 8601, to the second."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def versions() -> dict[str, Any]:
    """The software and machine a result came from (wall times mean little without them)."""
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


def method_of(settings: Mapping[str, Any]) -> str:
    """The method of a run's settings (runs of Adam record none: their checkpoints predate the choice)."""
    return str(settings.get("method", "adam"))


# ----------------------------------------------------------------------------------------------
# gains.json: one writer, one reader
# ----------------------------------------------------------------------------------------------


def save_run(out: str | os.PathLike[str], doc: Mapping[str, Any]) -> Path:
    """Write ``doc`` as ``out/gains.json`` (strict JSON, atomically), stamped with ``FORMAT``."""
    return atomic_write_text(Path(out) / GAINS_JSON, dumps({"format": FORMAT, **doc}, indent=2) + "\n")


def load_run(path: str | os.PathLike[str], what: str = "--gains") -> dict[str, Any]:
    """Read a gains.json (``path`` or ``path/gains.json``); RunError names ``what`` and the file
    when it cannot be read, is not a JSON object or comes from a newer format."""
    path = Path(path)
    f = path / GAINS_JSON if path.is_dir() else path
    try:
        doc = json.loads(f.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RunError(f"{what} {path}: cannot read a JSON gains file ({e})") from e
    if not isinstance(doc, dict):
        raise RunError(f"{what} {path}: expected a JSON object (a gains.json or a dict of gain fields)")
    if isinstance(doc.get("format"), int) and doc["format"] > FORMAT:
        raise RunError(f"{what} {path}: written in format {doc['format']}, newer than this jaxdsc reads ({FORMAT})")
    return doc


def tuned_fields(doc: Mapping[str, Any], path: Any, controller: str = "dsc", what: str = "--gains") -> dict[str, Any]:
    """The design a gains file holds: its 'tuned' entry (or, for a bare dict of Gains fields, the
    dict), refused when it is empty, not a dict, or made for another controller."""
    tuned = doc.get("tuned", doc)
    made_for = doc.get("controller", "dsc") if "tuned" in doc else controller
    if made_for != controller:
        raise RunError(f"{what} {path} holds gains of controller {made_for!r}; pass --controller {made_for}")
    if not isinstance(tuned, dict):
        raise RunError(f"{what} {path}: expected an object with a 'tuned' entry holding a dict of gain fields")
    if not tuned:
        raise RunError(f"{what} {path}: its 'tuned' entry holds no gain field")
    return dict(tuned)


class Design(NamedTuple):
    """A design read from a gains file: the gains, the fields taken from the scenario because the
    file lacks them, and warnings (e.g. an observer that fails the paper's conditions)."""

    gains: Any
    filled: tuple[str, ...]
    warnings: tuple[str, ...]


def design_from_fields(fields: Mapping[str, Any], sc: Any, what: str, lmi: Mapping[str, Any] | None = None) -> Design:
    """The gains of ``sc`` with ``fields`` (a dict of Gains fields, as gains.json holds them) put in,
    checked before anything is traced: known field names, finite values, and the scenario's own
    validation (shapes and ranges, :func:`jaxdsc.scenario.validate`). RunError names ``what`` and
    the field."""
    like = sc.gains
    try:
        g = tune.gains_from_dict(fields, like)
    except (ValueError, TypeError) as e:
        raise RunError(f"{what}: {e}") from e
    for name in fields:  # NaN would pass some range checks unnoticed, and blame the sampled plants later
        if not all(np.all(np.isfinite(np.asarray(a, np.float64))) for a in jax.tree.leaves(getattr(g, name))):
            raise RunError(f"{what}: gain field {name!r} holds a non-finite value")
    try:
        scenario.validate(sc.replace(gains=g))
    except ValueError as e:
        raise RunError(f"{what}: {e}") from e
    filled = tuple(f.name for f in dataclasses.fields(like) if getattr(like, f.name) is not None and f.name not in fields)
    return Design(g, filled, tuple(observer_warnings(g, lmi)))


def observer_warnings(gains: Any, lmi: Mapping[str, Any] | None = None) -> list[str]:
    """What is wrong with a design's observer: A = Ā − K D not Hurwitz (the observer error of
    (15)/(16) is then unstable), or, given the LMI data ``lmi`` = {'Q', 'L'} of the preset, P and K
    failing the matrix inequality (17) (the paper's stability argument then does not cover the
    design).  Empty for controllers without an observer gain."""
    K = getattr(gains, "K", None)
    if K is None:
        return []
    K = np.asarray(K, np.float64)
    eig = np.linalg.eigvals(observer.a_matrix(K))
    if np.max(eig.real) >= 0:
        return [f"the observer gain K = {K.tolist()} makes A = Abar - K D unstable (eigenvalues {np.round(eig, 4)}): "
                "the observer (15) diverges from the plant"]
    if lmi is None or getattr(gains, "P", None) is None:
        return []
    Q, eps, P = np.asarray(lmi["Q"], np.float64), float(np.asarray(gains.eps)), np.asarray(gains.P, np.float64)
    rep = observer.lmi_check(P, K, Q, eps, lmi["L"])
    if rep.ok:
        return []
    msg = (f"K and P fail the matrix inequality (17) (largest eigenvalue {rep.max_eig:+.4g}, must be < 0; smallest "
           f"eigenvalue of P {rep.min_eig_P:.4g}): the paper's stability argument does not cover this design")
    try:  # is it P (not retuned with K) or K itself?
        P2, _, rep2 = observer.design(Q, eps, lmi["L"], K=K)
    except ImportError:  # no cvxpy: say what is known
        return [msg]
    except ValueError:
        return [msg + "; no P satisfies (17) for this K"]
    if not rep2.ok:
        return [msg]
    return [msg + f"; for this K a P that satisfies (17) exists (least trace: ||P||^2 = "
            f"{np.linalg.norm(P2, 2) ** 2:.4g}, the design's {np.linalg.norm(P, 2) ** 2:.4g}; observer.design(..., K=K)), "
            "and the c-hat law (60) would use it"]


def load_gains(path: str | os.PathLike[str], sc: Any, preset: str | None = None, controller: str = "dsc",
               what: str = "--gains") -> tuple[Design, dict[str, Any]]:
    """The design of a gains file for scenario ``sc`` (:func:`load_run`, :func:`tuned_fields`,
    :func:`design_from_fields` with the preset's LMI data) and the file's document; a design tuned
    on another preset adds a warning."""
    doc = load_run(path, what)
    fields = tuned_fields(doc, path, controller, what)
    d = design_from_fields(fields, sc, f"{what} {path}", presets.LMI_DATA.get(preset or ""))
    if isinstance(doc.get("preset"), str) and preset is not None and doc["preset"] != preset:
        d = d._replace(warnings=(f"{what} {path} was tuned on preset {doc['preset']!r}, not {preset!r}", *d.warnings))
    return d, doc


# ----------------------------------------------------------------------------------------------
# checkpoint and log
# ----------------------------------------------------------------------------------------------


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            ck = pickle.load(f)
    except FileNotFoundError:
        raise RunError(f"--resume: no checkpoint at {path}") from None
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as e:
        raise RunError(f"cannot read the checkpoint {path}: {e}") from e
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise RunError(f"{path} is not a checkpoint of a tuning run (format {FORMAT})")
    return ck


def save_checkpoint(path: Path, ck: dict[str, Any]) -> None:
    atomic_write_bytes(path, pickle.dumps(ck, protocol=pickle.HIGHEST_PROTOCOL))


def write_log(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """Rewrite the whole log atomically (so a resumed run never duplicates a row)."""
    atomic_write_text(path, "".join(dumps(r) + "\n" for r in rows))


def settings_diff(saved: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """'key: checkpoint X, now Y' for each of ``TRAIN_KEYS`` that differs."""
    return [f"{k}: checkpoint {saved.get(k)!r}, now {new.get(k)!r}" for k in TRAIN_KEYS if saved.get(k) != new.get(k)]


# ----------------------------------------------------------------------------------------------
# evaluation
# ----------------------------------------------------------------------------------------------


def evaluate(space: Any, u: Any, batch: Any, weights: Any, train_weights: Any = None) -> dict[str, Any]:
    """Mean cost (exact peak: the evaluation cost, ``tune.CostWeights``) and its terms, the mean
    training objective (smooth peak, what the optimiser's log shows; with ``train_weights`` when
    they differ, e.g. a training margin), RMS z1 (mean, max), max |v| (max), diverged count over a batch."""
    j, aux = tune.batch_cost(space, exact=True)(u, batch, weights)  # the optimiser's compiled program
    aux = {k: np.asarray(v) for k, v in aux.items()}
    objective = (np.mean(aux["objective"]) if train_weights is None or train_weights is weights
                 else tune.batch_cost(space)(u, batch, train_weights)[0])  # same program, other M
    out: dict[str, Any] = {"cost": float(j), "objective": float(objective)}
    for k in tune.COST_TERMS:
        out[k] = float(np.mean(aux[k]))
    out["rms_z1"] = float(np.mean(aux["rms_z1"]))
    out["rms_z1_max"] = float(np.max(aux["rms_z1"]))
    out["max_v"] = float(np.max(aux["max_v"]))
    out["n_diverged"] = int(np.sum(aux["diverged"]))
    out["n"] = int(aux["cost"].shape[0])
    out["cost_per_sample"] = aux["cost"].tolist()
    return out


def nominal_rollout(sc: Any, gains: Any, weights: Any) -> Any:
    """One loop of ``sc`` with ``gains`` recording ``RECORD`` (NumPy leaves)."""
    res = sim.rollout(sc.replace(gains=gains), record=RECORD, limits=weights.limits)
    return jax.tree.map(lambda x: None if x is None else np.asarray(x), res)


def nominal_stats(res: Any, sc: Any, weights: Any) -> dict[str, Any]:
    """The cost of one loop (the tuner's rule: a diverged or non-finite loop costs
    ``weights.diverged_cost``) and its terms, RMS and max |z1| on the record grid, RMS z1 from the
    exact integral, max |v| and the divergence flag and time."""
    j, aux = tune.loop_cost(res, weights, sc.config, exact=True)
    valid = np.asarray(res.valid, bool)
    z1 = np.asarray(res.z1, float)[valid]
    return {
        "cost": float(j),
        **{k: float(aux[k]) for k in tune.COST_TERMS},
        "rms_z1": float(np.sqrt(np.mean(z1**2))) if z1.size else None,
        "rms_z1_exact": float(np.sqrt(np.asarray(res.integrals.iz1) / float(np.asarray(res.t)[-1]))),
        "max_abs_z1": float(np.max(np.abs(z1))) if z1.size else None,
        "max_v": float(np.asarray(res.integrals.max_v)),
        "diverged": bool(np.asarray(res.diverged)),
        "t_diverged": float(np.asarray(res.t_diverged)),
    }


def format_table(rows: Sequence[tuple[str, str, Mapping[str, Any]]]) -> str:
    """Plain-text table of (data, design, evaluate() or nominal_stats() dict) rows."""
    head = f"{'data':<10} {'gains':<9} {'cost':>11} {'RMS z1':>11} {'max|v|':>10} {'chatter':>10} {'diverged':>9}"
    lines = [head, "-" * len(head)]

    def f(m: Mapping[str, Any], k: str) -> str:
        v = m.get(k)
        return "n/a" if v is None else format(v, ".4g")

    for data, label, m in rows:
        div = f"{m['n_diverged']}/{m['n']}" if "n" in m else ("yes" if m.get("diverged") else "no")
        lines.append(f"{data:<10} {label:<9} {f(m, 'cost'):>11} {f(m, 'rms_z1'):>11} {f(m, 'max_v'):>10} "
                     f"{f(m, 'chatter'):>10} {div:>9}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# the job
# ----------------------------------------------------------------------------------------------


class Evaluation(NamedTuple):
    """The final evaluation: held-out plants (drawn with seed + HELDOUT_SEED_OFFSET) over
    ``horizon`` seconds at step ``dt`` (None: the preset's), ``batch`` of them; ``baseline`` also
    runs a (1+1)-ES with as many batch-cost evaluations as iterations were run."""

    horizon: float = 50.0
    dt: float | None = None
    batch: int = 16
    baseline: bool = False


class TrainResult(NamedTuple):
    doc: dict[str, Any]  # what gains.json holds
    table: list[tuple[str, str, dict[str, Any]]]  # rows for format_table
    files: list[Path]


def scenario_for(settings: Mapping[str, Any], dt: float, t_final: float, seed: int, what: str) -> Any:
    """The preset of a run's settings at step ``dt`` over ``t_final`` (with its measurement noise,
    stream ``seed``), validated; RunError names ``what``."""
    try:
        sc = presets.get(settings["preset"], dt=dt, t_final=t_final, controller=settings.get("controller", "dsc"))
        if settings.get("noise", 0) > 0:
            sc = sc.with_noise(settings["noise"], seed, noise_dt=settings["noise_dt"])
        scenario.validate_config(sc.config)
    except ValueError as e:
        raise RunError(f"{what}: {e}") from e
    return scenario.as_float(sc)


def sample_plants(sc: Any, n: int, seed: int, what: str, corners: bool = False, *, preset: str) -> Any:
    """n perturbed plants of ``sc`` (preset ``preset``'s default study, montecarlo.preset_uncertainty), validated;
    ``corners``: the first 2**k start at the corners of the initial state's box (montecarlo.with_corners)."""
    try:
        unc = montecarlo.preset_uncertainty(preset)
        unc.validate(sc)
        batch = montecarlo.sample(sc, unc, jnp.arange(n), seed)
        if corners:
            batch = montecarlo.with_corners(batch, sc, unc)
        scenario.validate(batch, (n,))
    except ValueError as e:
        raise RunError(f"{what}: {e}") from e
    return batch


ADJOINTS = {"reverse": None, "forward": adjoint.Forward()}  # the settings' (and CLI's) "mode" (None: tune.gradient_adjoint)


def make_method(settings: Mapping[str, Any]) -> Any:
    """The tune method object of a run's settings."""
    try:
        name = method_of(settings)
        if name in ("adam", "cmaes+adam"):  # Adam from the run's own settings (cmaes+adam: CMA-ES's in method_options)
            sv, sc = settings.get("smooth", (0.0, 0.0))
            return tune.make_method(name, lr=settings["lr"], iters=settings["schedule_iters"], clip=settings["clip"],
                                    adjoint=ADJOINTS[settings["mode"]], objective=settings["objective"],
                                    smooth_vdot=sv, smooth_chat=sc, reject=settings.get("reject"),
                                    **settings.get("method_options", {}))
        options = dict(settings["method_options"])
        if "mode" in options:
            options["adjoint"] = ADJOINTS[options.pop("mode")]
        return tune.make_method(settings["method"], **options)
    except ValueError as e:
        raise RunError(str(e)) from e


def _with_gains(batch: Any, gains: Any) -> Any:
    return batch.replace(gains=scenario.broadcast(gains, batch.x0.shape[0]))


def train(out: str | os.PathLike[str], settings: dict[str, Any], iters: int, *, resume: bool = False,
          force: bool = False, evaluation: Evaluation | None = None, say: Callable[[str], None] | None = None,
          warn: Callable[[str], None] | None = None, on_iter: Callable[[dict[str, Any], float], None] | None = None,
          init_path: str | None = None) -> TrainResult:
    """Run (or, ``resume``, continue) the tuning job ``settings`` in the folder ``out`` up to
    ``iters`` iterations, then evaluate and write gains.json (see the module docstring).

    ``settings["init"]``, if present, is a dict of gain fields to start from (an earlier run's
    tuned design, :func:`tuned_fields`; ``init_path`` says where it came from, for gains.json).
    ``say`` receives status lines, ``warn`` warnings (default: ``warnings.warn``),
    ``on_iter(row, best_cost)`` each iteration's log row.  Raises RunError for bad settings, a
    refused resume (naming the settings that differ) or a folder in use; :class:`Interrupted`
    when interrupted (the checkpoint is then complete up to the last finished iteration).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunError(f"--out {out} exists and is not a directory")
    with _locked(out):
        job = _setup(out, dict(settings), iters, resume, force, say or (lambda _: None), warn or _warn)
        log = _Log(job, on_iter or (lambda row, best: None))
        settings, state = job.settings, job.state
        patience, budget_s = settings["patience"], settings.get("budget_s")
        if state.it < iters and state.stale < patience:
            how = f"{settings['mode']} mode" if method_of(settings) in ("adam", "lbfgs", "cmaes+adam") else "derivative-free"
            job.say(f"optimising {', '.join(job.space.names)} (d = {job.space.size(job.u0)}) with {method_of(settings)} "
                    f"({how}), iterations {state.it + 1}..{iters}" + (f", budget {budget_s:g} s" if budget_s else "")
                    + "; compiling first")
        try:
            state = tune.optimize(job.space, job.train_b, job.train_w, iters, state=state, patience=patience,
                                  callback=log, method=job.method, budget_s=budget_s)
        except KeyboardInterrupt:
            raise Interrupted(log.path, log.saved_it) from None
        log.save(state)  # the final state (again, with this session in its metadata; a no-op run also records itself)
        return _report(job, log, state, iters, evaluation or Evaluation(), init_path)


@contextlib.contextmanager
def _locked(out: Path) -> Iterator[None]:
    """Hold the run folder's lock (one writer per folder); a second writer gets a RunError."""
    try:
        with lock_dir(out):
            yield
    except DirectoryInUse as e:
        raise RunError(str(e)) from None


def _warn(msg: str) -> None:
    warnings.warn(msg, stacklevel=3)


class _Job(NamedTuple):
    """What :func:`train` sets up before the optimisation (:func:`_setup`) and reads after it."""

    out: Path
    settings: dict[str, Any]
    space: tune.GainSpace
    weights: tune.CostWeights  # the evaluation's
    train_w: tune.CostWeights  # the optimiser's (with the training margin)
    train_sc: Any
    paper_gains: Any
    base_gains: Any  # where the optimisation starts, the tuned extras explicit
    init_filled: tuple[str, ...]
    u0: dict[str, Any]
    method: Any
    train_b: Any
    state: tune.TuneState  # where this session starts
    log_rows: list[dict[str, Any]]
    meta: dict[str, Any]
    say: Callable[[str], None]
    warn: Callable[[str], None]


def _setup(out: Path, settings: dict[str, Any], iters: int, resume: bool, force: bool,
           say: Callable[[str], None], warn: Callable[[str], None]) -> _Job:
    """Check the settings against the checkpoint (``resume``) or the folder, build the gain space,
    the method and the training plants, and the optimiser state to start from."""
    session_start = now()
    ck_path = out / CHECKPOINT
    ck: dict[str, Any] | None = None
    if resume:
        ck = load_checkpoint(ck_path)
        saved = ck["settings"]
        if settings["schedule_iters"] is None:
            settings["schedule_iters"] = saved.get("schedule_iters")
        diff = settings_diff(saved, settings)
        if diff:
            raise RunError("--resume: settings differ from the checkpoint's:\n  " + "\n  ".join(diff)
                           + "\n(start a new run with another --out, or --force to overwrite)")
        if ck["state"]["it"] > iters:
            raise RunError(f"--resume: the checkpoint is at iteration {ck['state']['it']}, beyond --iters {iters}")
    else:
        if ck_path.exists() and not force:
            raise RunError(f"{ck_path} exists: pass --resume to continue that run, or --force to start afresh")
        if settings["schedule_iters"] is None:
            settings["schedule_iters"] = iters
        if (out / GAINS_JSON).exists():  # a previous run's result must not pass for this one's
            (out / GAINS_JSON).unlink()

    preset, seed, batch_n = settings["preset"], settings["seed"], settings["batch"]
    space = tune.GainSpace(names=tuple(settings["tune"]), per_rule=bool(settings.get("per_rule", False)))
    weights = tune.CostWeights(**settings["weights"])  # the evaluation's
    margin = float(settings.get("v_margin", 0.0))
    if not 0.0 <= margin < float(weights.v_limit):
        raise RunError(f"--v-margin must be in [0, --v-limit {float(weights.v_limit):g}) (got {margin:g})")
    # the optimiser's: a training margin keeps the tuned peak below M - margin on the training plants
    train_w = weights if margin == 0 else weights.replace(v_limit=float(weights.v_limit) - margin)
    train_sc = scenario_for(settings, settings["dt"], settings["horizon"], seed, "training scenario")
    paper_gains = train_sc.gains
    init_filled: tuple[str, ...] = ()
    if "init" in settings:
        d = design_from_fields(settings["init"], train_sc, "--init", presets.LMI_DATA.get(preset))
        for w in d.warnings:
            warn(f"--init: {w}")
        if d.filled:
            warn(f"--init: the gains file lacks {', '.join(d.filled)}: taken from the preset {preset!r}")
        init_filled = d.filled
        train_sc = train_sc.replace(gains=d.gains)
    try:  # where the optimisation (and the baseline) starts, with the tuned extras (rules, θ̂(0)) explicit
        space.check(train_sc)
    except ValueError as e:
        raise RunError(f"--tune: {e}") from e
    train_sc = space.explicit(train_sc)
    base_gains = train_sc.gains
    try:
        u0 = space.to_unconstrained(base_gains)
    except ValueError as e:
        raise RunError(str(e)) from e
    method = make_method(settings)

    say(f"training batch: {batch_n} perturbed '{preset}' plants (seed {seed}), horizon {settings['horizon']:g} s, "
        f"dt {settings['dt']:g} s ({train_sc.config.steps} RK4 steps)")
    train_b = sample_plants(train_sc, batch_n, seed, "training batch", bool(settings.get("corners")), preset=preset)

    if ck is not None:
        try:
            state = tune.state_from_payload(ck["state"], method)
        except (ValueError, KeyError) as e:
            raise RunError(f"--resume: the checkpoint's optimiser state does not fit ({e})") from e
        log_rows = list(ck["log"])[: state.it]
        meta = dict(ck["meta"])
        meta["sessions"] = list(meta.get("sessions", [])) + [{"start": session_start, "from_iter": state.it}]
        say(f"resuming {ck_path} at iteration {state.it} (best cost {state.best_cost:.6g})")
    else:
        state = tune.init(space, base_gains, method)
        log_rows = []
        meta = {"started": session_start, "train_wall_s": 0.0, "sessions": [{"start": session_start, "from_iter": 0}]}

    return _Job(out, settings, space, weights, train_w, train_sc, paper_gains, base_gains, init_filled, u0, method,
                train_b, state, log_rows, meta, say, warn)


class _Log:
    """``tune.optimize``'s callback: after every iteration the log row (with the design it
    reports), ``log.jsonl`` and the checkpoint, each written atomically (a killed run loses at
    most the iteration in flight).  ``walls``: each iteration's wall time in this session (the
    first includes the compilation)."""

    def __init__(self, job: _Job, on_iter: Callable[[dict[str, Any], float], None]) -> None:
        self.job, self.on_iter, self.path = job, on_iter, job.out / CHECKPOINT
        self.session_it0 = self.saved_it = job.state.it  # saved_it: iterations held by the checkpoint on disk
        self.walls: list[float] = []
        self.t_session = self.t_iter = time.perf_counter()
        self.wall0 = float(job.meta["train_wall_s"])
        if job.state.it == 0 and not job.log_rows:
            self.save(job.state)  # a checkpoint before the first iteration, so that --resume works from the very start
        write_log(job.out / LOG, job.log_rows)

    def save(self, st: tune.TuneState) -> None:
        job = self.job
        save_checkpoint(self.path, {"format": FORMAT, "settings": job.settings,
                                    "state": tune.state_to_payload(st, job.method), "log": job.log_rows,
                                    "meta": job.meta})

    def __call__(self, st: tune.TuneState, row: dict[str, Any]) -> None:
        job = self.job
        t = time.perf_counter()
        self.walls.append(t - self.t_iter)
        self.t_iter = t
        g = job.space.to_gains(st.last_eval, job.base_gains)  # the design whose cost the row reports
        job.meta["train_wall_s"] = self.wall0 + (t - self.t_session)
        job.log_rows.append(dict(row, best_cost=st.best_cost, stale=st.stale, wall_s=round(self.walls[-1], 4),
                                 time=now(), gains=tune.design_dict(job.space, g)))
        self.save(st)
        self.saved_it = st.it
        write_log(job.out / LOG, job.log_rows)
        self.on_iter(row, st.best_cost)


def _report(job: _Job, log: _Log, state: tune.TuneState, iters: int, ev: Evaluation, init_path: str | None) -> TrainResult:
    """Evaluate the paper's and the tuned design (training, held-out and nominal plants), draw the
    figures and write gains.json."""
    out, settings, space, u0, base_gains, paper_gains = job.out, job.settings, job.space, job.u0, job.base_gains, job.paper_gains
    weights, train_w, train_sc, train_b, meta, say = job.weights, job.train_w, job.train_sc, job.train_b, job.meta, job.say
    preset, seed, batch_n = settings["preset"], settings["seed"], settings["batch"]
    patience, budget_s = settings["patience"], settings.get("budget_s")
    stopped = "patience" if state.stale >= patience else "iters" if state.it >= iters else "budget"
    if not state.history:
        raise RunError("no iteration was run")
    costs = [r["cost"] for r in state.history]
    best_iter = int(np.argmin(costs))
    tuned_u = state.best_u
    tuned_gains = space.to_gains(tuned_u, base_gains)
    start = "starting" if "init" in settings else "paper"
    say(f"optimisation done: {state.it} iterations (stopped by {stopped}); best training cost "
        f"{state.best_cost:.6g} at iteration {best_iter} ({start} gains: {costs[0]:.6g})")
    if best_iter == 0:
        say(f"  no iterate beat the {start} gains on the training batch: the 'tuned' gains are the {start} gains")

    # ---- baseline ---------------------------------------------------------------------------
    baseline = None
    t0 = time.perf_counter()
    start_train = evaluate(space, u0, train_b, weights, train_w)  # also compiles the batch cost before timing the baseline
    eval_wall_paper = time.perf_counter() - t0
    t0 = time.perf_counter()
    if ev.baseline:
        say(f"random-search baseline: {state.it} batch-cost evaluations ...")
        rs_u, rs_trace = tune.random_search(space, train_b, train_w, base_gains, n_evals=state.it, seed=seed)
        baseline = {"u": rs_u, "trace": [float(x) for x in rs_trace], "gains": space.to_gains(rs_u, base_gains)}
    baseline_wall = time.perf_counter() - t0

    # ---- evaluation -------------------------------------------------------------------------
    t0 = time.perf_counter()
    eval_seed = seed + HELDOUT_SEED_OFFSET
    eval_dt = ev.dt if ev.dt is not None else presets.DEFAULT_DT
    say(f"evaluating on the training batch and on {ev.batch} held-out plants "
        f"(seed {eval_seed}, horizon {ev.horizon:g} s, dt {eval_dt:g} s) ...")
    eval_sc = scenario_for(settings, eval_dt, ev.horizon, eval_seed, "evaluation scenario")
    heldout = sample_plants(eval_sc.replace(gains=base_gains), ev.batch, eval_seed, "held-out batch", preset=preset)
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
            results["train"][label] = evaluate(none, {}, _with_gains(train_b, paper_gains), weights, train_w)
            results["heldout"][label] = evaluate(none, {}, _with_gains(heldout, paper_gains), weights, train_w)
            continue
        results["train"][label] = start_train if u is u0 else evaluate(space, u, train_b, weights, train_w)
        results["heldout"][label] = evaluate(space, u, heldout, weights, train_w)
    gains_of = {"paper": paper_gains, **({"start": base_gains} if "init" in settings else {}), "tuned": tuned_gains}
    if baseline is not None:
        gains_of["baseline"] = baseline["gains"]
    nominal_runs = {label: nominal_rollout(eval_sc, g, weights) for label, g in gains_of.items()}
    nominal = {label: nominal_stats(r, eval_sc, weights) for label, r in nominal_runs.items()}
    eval_wall = time.perf_counter() - t0 + eval_wall_paper
    tuned_warnings = observer_warnings(tuned_gains, presets.LMI_DATA.get(preset))
    for w in tuned_warnings:
        job.warn(f"tuned design: {w}")

    title = f"{preset}, nominal plant, dt = {eval_dt:g} s, T = {ev.horizon:g} s: paper vs tuned gains"
    two = {k: nominal_runs[k] for k in ("paper", "tuned")}
    figs = [plotting.plot_compare(two, "z1", out / FIG_TRACKING, f"Tracking error $z_1$ — {title}", "$z_1$"),
            plotting.plot_compare(two, "v", out / FIG_CONTROL, f"Control $v$ — {title}", "$v$",
                                  v_limit=float(weights.v_limit))]

    # ---- simulation counts ------------------------------------------------------------------
    walls_warm = log.walls[1:] if len(log.walls) > 1 else log.walls
    sims: dict[str, Any] = {
        "unit": "one closed-loop simulation of one plant over the training horizon "
                f"({train_sc.config.steps} RK4 steps) unless stated",
        "gradient": {
            "iterations": state.it,
            "iterations_this_session": state.it - log.session_it0,
            "simulations": state.it * batch_n,  # forward mode: value and tangents in one pass
            "kind": ("each a forward pass plus a reverse (adjoint) pass, which recomputes the RK stages of every "
                     "step (and for long or large batches the trajectory segment by segment from a tape), so one is "
                     "several times a forward-only simulation"
                     if settings["mode"] == "reverse" else
                     f"per plant and iteration: one forward-mode simulation carrying the value and "
                     f"{sum(int(np.size(v)) for v in u0.values())} tangents"),
            "wall_s_per_iteration_median": float(np.median(walls_warm)) if walls_warm else None,
        },
        "evaluation": {"train": len(designs) * batch_n, "heldout": len(designs) * ev.batch,
                       "heldout_unit": f"{eval_sc.config.steps} RK4 steps", "nominal_rollouts": len(nominal_runs),
                       "kind": "forward-only"},
        "wall_s": {"train_total": round(float(meta["train_wall_s"]), 3), "baseline": round(baseline_wall, 3),
                   "evaluation": round(eval_wall, 3)},
    }
    if baseline is not None:
        sims["baseline"] = {
            "batch_cost_evaluations": len(baseline["trace"]),
            "simulations": len(baseline["trace"]) * batch_n,
            "kind": "forward-only (one of them is the paper gains, the starting point)",
            "wall_s_per_evaluation": round(baseline_wall / max(1, len(baseline["trace"])), 4),
            "wall_note": "the batch cost was compiled before this was timed",
        }

    # ---- gains.json ---------------------------------------------------------------------------
    all_settings = dict(settings, iters=iters, eval_horizon=ev.horizon, eval_dt=eval_dt, eval_batch=ev.batch,
                        eval_seed=eval_seed, baseline=ev.baseline,
                        uncertainty=montecarlo.preset_uncertainty(preset).to_dict(), out=str(out),
                        bounds={n: list(space.bound(n)) if n in controllers.ALL_BOUNDS else
                                (list(tune.RULE_WIDTH_BOUNDS) if n.startswith("rules") else None)
                                for n in space.names})
    doc = {
        "preset": preset,
        "controller": settings.get("controller", "dsc"),
        "tuned_names": list(space.names),
        "tuned": tune.gains_to_dict(tuned_gains),
        "paper": tune.gains_to_dict(paper_gains),
        **({"start": tune.gains_to_dict(base_gains), "init": init_path,
            "init_filled": list(job.init_filled)} if "init" in settings else {}),
        "baseline": tune.gains_to_dict(baseline["gains"]) if baseline is not None else None,
        "optimisation": {
            "iterations": state.it, "stopped_by": stopped, "best_iter": best_iter,
            "best_train_cost": state.best_cost, "initial_train_cost": costs[0],
            "final_grad_norm": next((r["grad_norm"] for r in reversed(state.history) if "grad_norm" in r), None),
            "method": method_of(settings), "method_options": settings.get("method_options", {}),
            "d": space.size(u0), "budget_s": budget_s,
            "wall_s_iterations": round(state.wall_s, 3), "compile_s": round(state.compile_s, 3),
            "simulations": state.sims,
            "wall_note": "wall_s_iterations is the time spent in iterations (what --budget-s limits); "
                         "compile_s is the compilation before the first timed iteration of each session",
            "tuned_is": "the iterate with the lowest training batch cost seen (TuneState.best_u)",
        },
        "costs": results,
        "costs_note": "cost: the evaluation cost, its peak term on the exact max |v| (tune.CostWeights); objective: "
                      "the training objective (the smooth peak, above M - v_margin) that the optimiser and log.jsonl show",
        "nominal": nominal,
        "observer_warnings": tuned_warnings,
        "baseline_trace": baseline["trace"] if baseline is not None else None,
        "simulations": sims,
        "settings": all_settings,
        "versions": versions(),
        "timestamps": {"started": meta["started"], "sessions": meta["sessions"], "finished": now()},
        "files": [CHECKPOINT, LOG, GAINS_JSON, FIG_TRACKING, FIG_CONTROL],
    }
    path = save_run(out, doc)

    table = [(data, label, results[key][label]) for data, key in (("train", "train"), ("held-out", "heldout"))
             for label in designs]
    table += [("nominal", label, dict(st, rms_z1=st["rms_z1_exact"])) for label, st in nominal.items()]
    return TrainResult({"format": FORMAT, **doc}, table, [log.path, out / LOG, path, *figs])
