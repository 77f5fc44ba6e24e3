"""Batched Monte Carlo robustness studies over one compiled closed-loop scan.

An :class:`Uncertainty` says which scenario leaves vary and how; :func:`sample` draws a batch
from one seed; :func:`run` streams ``n`` samples through one jitted, vmapped (optionally
sharded) simulation in fixed-size chunks and returns per-sample metrics and summary
statistics, for one or several gain sets on the same samples (common random numbers).

Reproducibility contract
------------------------
* The draw of path ``p`` for sample ``i`` depends only on ``(seed, p, i)`` (its key is
  ``fold_in(fold_in(PRNGKey(seed), crc32(p)), i)``), so any chunking draws the same values and
  adding or removing one uncertainty entry does not change the draws of the others.
* Every chunk has the same shape (the last one is padded with copies of the last sample and
  the padding is discarded), so one study compiles the simulation once per design-independent
  shape, whatever ``n``.  Re-running with the same settings and the same chunk size gives
  bit-identical metrics; a different chunk size changes only the batch width XLA vectorises
  over (results agree to float rounding, ~1e-6 relative in float32).
* ``shard=True`` runs one chunk per local device per compiled call (``jax.sharding``: a 1-D
  ``Mesh`` named ``'batch'``, ``NamedSharding(mesh, P('batch'))`` on the sample axis, gains
  replicated; no collectives).  Each device's share has the width of an unsharded chunk, so the
  numbers are bit-identical to the unsharded run with the same ``chunk`` (splitting one chunk
  over the devices would not be: XLA's CPU code for a vmapped batch depends on its width).
* :func:`run` is an accumulator over chunks: :func:`init`, then :func:`merge` of each
  compiled call's :class:`Outputs` into a new :class:`StudyState` (NumPy arrays), and
  :func:`to_study` at the end.  The state after each call goes to ``on_chunk``; :func:`save`
  writes it (.npz, atomically), :func:`load` reads it back, and ``run(..., state=...)`` resumes
  from it.  A resumed study ends with exactly the arrays of an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
import os
import zlib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import sim, stats
from ._io import atomic_savez
from .controller import Gains
from .scenario import Scenario, as_float, validate, violations

Array = jax.Array
_wilson = stats.wilson  # the earlier name

METRICS = ("rms_z1", "rms_z1_late", "max_z1_late", "max_v", "int_v2", "diverged", "t_diverged")
SUMMARY_METRICS = ("rms_z1", "rms_z1_late", "max_z1_late", "max_v", "int_v2")
STATE_VERSION = 2  # layout of StudyState and of its .npz (the 'format' entry); hashed into study_key


@dataclasses.dataclass(frozen=True)
class Dist:
    """One varied quantity.

    kind:  'uniform' (a = low, b = high), 'normal' (a = mean, b = std; the standard normal is
           clipped at ±``clip``) or 'lognormal' (a = mu, b = sigma of the log; the factor
           exp(mu + sigma z), z clipped at ±``clip``).
    mode:  how the draw combines with the nominal value: 'scale' (nominal × draw),
           'offset' (nominal + draw) or 'absolute' (the draw replaces it).  Default (None):
           'offset' for 'normal', 'scale' for 'uniform' and 'lognormal' (as the helpers
           :func:`uniform`, :func:`normal`, :func:`lognormal`).
    """

    kind: str
    a: float
    b: float
    mode: str | None = None
    clip: float = 4.0

    def __post_init__(self) -> None:
        if self.mode is None:
            object.__setattr__(self, "mode", "offset" if self.kind == "normal" else "scale")
        if self.kind not in ("uniform", "normal", "lognormal"):
            raise ValueError(f"Dist.kind must be 'uniform', 'normal' or 'lognormal' (got {self.kind!r})")
        if self.mode not in ("scale", "offset", "absolute"):
            raise ValueError(f"Dist.mode must be 'scale', 'offset' or 'absolute' (got {self.mode!r})")
        for name in ("a", "b", "clip"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"Dist.{name} must be a finite number (got {v!r})")
        if self.kind == "uniform" and self.b < self.a:
            raise ValueError(f"uniform range has negative width: high {self.b} < low {self.a}")
        if self.kind == "normal" and self.b < 0:
            raise ValueError(f"normal std must be >= 0 (got {self.b})")
        if self.kind == "lognormal" and self.b < 0:
            raise ValueError(f"lognormal sigma must be >= 0 (got {self.b})")
        if not self.clip > 0:
            raise ValueError(f"Dist.clip must be > 0 (got {self.clip})")
        lo, hi = self.support()
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"{self.kind} support [{lo}, {hi}] is not finite")

    def support(self) -> tuple[float, float]:
        """[lo, hi] of the draw."""
        if self.kind == "uniform":
            return float(self.a), float(self.b)
        if self.kind == "normal":
            return self.a - self.clip * self.b, self.a + self.clip * self.b
        try:
            return math.exp(self.a - self.clip * self.b), math.exp(self.a + self.clip * self.b)
        except OverflowError:
            return math.inf, math.inf

    def draw(self, key: Array, shape: tuple[int, ...], dtype: Any) -> Array:
        if self.kind == "uniform":
            return jax.random.uniform(key, shape, dtype, self.a, self.b)
        zn = jnp.clip(jax.random.normal(key, shape, dtype), -self.clip, self.clip)
        if self.kind == "normal":
            return self.a + self.b * zn
        return jnp.exp(self.a + self.b * zn)

    def apply(self, nominal: Array, draw: Array) -> Array:
        if self.mode == "scale":
            return nominal * draw
        if self.mode == "offset":
            return nominal + draw
        return jnp.broadcast_to(draw, jnp.shape(nominal)).astype(jnp.asarray(nominal).dtype)


def uniform(low: float, high: float, mode: str = "scale") -> Dist:
    return Dist("uniform", float(low), float(high), mode)


def normal(mean: float, std: float, mode: str = "offset", clip: float = 4.0) -> Dist:
    return Dist("normal", float(mean), float(std), mode, clip)


def lognormal(sigma: float, mu: float = 0.0, clip: float = 4.0) -> Dist:
    return Dist("lognormal", float(mu), float(sigma), "scale", clip)


# friendly aliases accepted by Uncertainty.from_dict (JSON / TOML files)
_ALIASES = {"uniform": {"low": "a", "high": "b"}, "normal": {"mean": "a", "std": "b"},
            "lognormal": {"mu": "a", "sigma": "b"}}


def _dist_from_mapping(path: str, spec: Mapping[str, Any]) -> Dist:
    spec = dict(spec)
    kind = spec.get("kind")
    if kind not in _ALIASES:
        raise ValueError(f"uncertainty entry {path!r}: 'kind' must be 'uniform', 'normal' or 'lognormal' "
                         f"(got {kind!r})")
    for alias, field in _ALIASES[kind].items():
        if alias in spec:
            if field in spec:
                raise ValueError(f"uncertainty entry {path!r}: give either {alias!r} or {field!r}, not both")
            spec[field] = spec.pop(alias)
    if kind == "lognormal" and "a" not in spec:
        spec["a"] = 0.0
    allowed = {"kind", "a", "b", "mode", "clip"}
    bad = set(spec) - allowed
    if bad:
        raise ValueError(f"uncertainty entry {path!r}: unknown key(s) {sorted(bad)}; allowed: "
                         f"{sorted(allowed | set(_ALIASES[kind]))}")
    missing = {"a", "b"} - set(spec)
    if missing:
        names = [k for k, v in _ALIASES[kind].items() if v in missing]
        raise ValueError(f"uncertainty entry {path!r}: missing {names}")
    try:
        return Dist(**spec)
    except ValueError as e:
        raise ValueError(f"uncertainty entry {path!r}: {e}") from e


def _get(tree: Any, path: str) -> Any:
    obj = tree
    for part in path.split("."):
        if isinstance(obj, Mapping):
            if part not in obj:
                raise ValueError(f"uncertainty path {path!r}: no key {part!r} (keys: {sorted(obj)})")
            obj = obj[part]
        elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            names = [f.name for f in dataclasses.fields(obj)]
            if part not in names:
                raise ValueError(f"uncertainty path {path!r}: {type(obj).__name__} has no field {part!r} "
                                 f"(fields: {names})")
            obj = getattr(obj, part)
        else:
            raise ValueError(f"uncertainty path {path!r}: {type(obj).__name__} has no field {part!r}")
    return obj


def _set(tree: Any, path: str, value: Any) -> Any:
    head, _, rest = path.partition(".")
    if isinstance(tree, Mapping):
        new = dict(tree)
        new[head] = value if not rest else _set(tree[head], rest, value)
        return new
    return tree.replace(**{head: value if not rest else _set(getattr(tree, head), rest, value)})


def _path_id(path: str) -> int:
    return zlib.crc32(path.encode()) & 0x7FFFFFFF


_ALLOWED_ROOTS = ("params", "reference", "x0", "history", "init", "noise")
_CONSTRAINED_ROOTS = ("params", "init", "noise")  # leaves with range constraints in scenario.validate
MAX_CORNER_PATHS = 12


@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """Mapping from scenario paths (e.g. ``'params.hysteresis.alpha'``,
    ``'params.coeffs.d11_amp'``, ``'x0'``, ``'reference.frequency'``) to :class:`Dist`.

    Gains are not varied here (they are the design under test).  Array leaves get an
    independent draw per element.
    """

    dists: tuple[tuple[str, Dist], ...]

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> Uncertainty:
        """Build from ``{path: Dist | {'kind': ..., 'a': ..., 'b': ..., 'mode': ..., 'clip': ...}}``.

        In the dict form the aliases ``low``/``high`` (uniform), ``mean``/``std`` (normal) and
        ``mu``/``sigma`` (lognormal) may replace ``a``/``b``.
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"uncertainty spec must be a mapping of path -> distribution (got {type(d).__name__})")
        items = []
        for path, spec in d.items():
            if not isinstance(path, str) or not path:
                raise ValueError(f"uncertainty path must be a non-empty string (got {path!r})")
            if isinstance(spec, Dist):
                items.append((path, spec))
            elif isinstance(spec, Mapping):
                items.append((path, _dist_from_mapping(path, spec)))
            else:
                raise ValueError(f"uncertainty entry {path!r} must be a Dist or a dict")
        return Uncertainty(tuple(sorted(items)))

    @staticmethod
    def load(path: str) -> Uncertainty:
        """Read a JSON or TOML file holding the ``from_dict`` mapping (TOML: quote the dotted
        paths, e.g. ``["params.hysteresis.c"]`` tables or ``"x0" = {kind = "uniform", ...}``)."""
        if str(path).endswith(".toml"):
            import tomllib

            with open(path, "rb") as f:
                try:
                    data = tomllib.load(f)
                except tomllib.TOMLDecodeError as e:
                    raise ValueError(f"{path}: invalid TOML: {e}") from e
        else:
            with open(path) as f:
                try:
                    data = json.load(f)
                except json.JSONDecodeError as e:
                    raise ValueError(f"{path}: invalid JSON: {e}") from e
        return Uncertainty.from_dict(data)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {p: dataclasses.asdict(d) for p, d in self.dists}

    @property
    def paths(self) -> tuple[str, ...]:
        return tuple(p for p, _ in self.dists)

    def check_paths(self, sc: Scenario) -> None:
        """Every path names an existing float array leaf of the scenario's data (not gains)."""
        seen = set()
        for path, dist in self.dists:
            if not isinstance(dist, Dist):
                raise ValueError(f"uncertainty entry {path!r} must be a Dist (got {type(dist).__name__})")
            if path in seen:
                raise ValueError(f"uncertainty path {path!r} is given more than once")
            seen.add(path)
            if path.split(".")[0] not in _ALLOWED_ROOTS:
                raise ValueError(f"uncertainty path {path!r} must start with one of {_ALLOWED_ROOTS} "
                                 "(gains are the design under test and are not varied)")
            if path.split(".")[0] == "noise" and (sc.noise is None or path != "noise.std"):
                raise ValueError(f"uncertainty path {path!r}: only 'noise.std' can vary, and only on a scenario "
                                 "with measurement noise (Scenario.with_noise(std, seed))")
            leaf = _get(sc, path)
            if isinstance(leaf, Mapping) or dataclasses.is_dataclass(leaf):
                raise ValueError(f"uncertainty path {path!r} names a group ({type(leaf).__name__}), not an array "
                                 "leaf; name one of its fields")
            try:
                arr = np.asarray(leaf)
            except Exception as e:  # noqa: BLE001
                raise ValueError(f"uncertainty path {path!r} does not name an array leaf ({e})") from e
            if not np.issubdtype(arr.dtype, np.number):
                raise ValueError(f"uncertainty path {path!r} names a non-numeric leaf ({arr.dtype})")

    def validate(self, sc: Scenario) -> None:
        """Reject impossible specs: unknown paths, gains, and ranges whose extreme corners
        violate the scenario's constraints (negative or too-long delays, c <= B1, ĉ_0 <= 0, ...).

        The corners are the 2^P combinations of support ends of the P varied leaves under
        ``params`` and ``init`` (the only ones with range constraints; every other leaf only has
        to be finite, which a finite support guarantees).  Constraints that are affine in each
        parameter (c - B1, a delay ``off + amp sin t``) reach their extremes at corners.  With
        more than 12 such paths the corner check is skipped; every chunk of samples is still
        checked before it is simulated (see :func:`run`).
        """
        self.check_paths(sc)
        sc = as_float(sc)
        cons = [(p, d) for p, d in self.dists if p.split(".")[0] in _CONSTRAINED_ROOTS]
        if not cons or len(cons) > MAX_CORNER_PATHS:
            return
        bits = np.array(list(itertools.product((0, 1), repeat=len(cons))), np.int32)
        dtype = jnp.result_type(float)

        def corner(b: Array) -> Scenario:
            s = sc
            for j, (path, dist) in enumerate(cons):
                nominal = jnp.asarray(_get(sc, path), dtype)
                lo, hi = dist.support()
                val = jnp.where(b[j] == 1, jnp.asarray(hi, dtype), jnp.asarray(lo, dtype))
                s = _set(s, path, dist.apply(nominal, jnp.broadcast_to(val, nominal.shape)))
            return s

        batch = jax.vmap(corner)(jnp.asarray(bits))
        try:
            validate(batch, (len(bits),))  # shapes, then the range rules (scenario.violations)
            return
        except ValueError as e:
            bad = _first_violation(batch)  # a failure only: name the corner's values
            if bad is None:
                raise ValueError(f"uncertainty spec allows an invalid scenario at a corner of its ranges: {e}") from e
        row, reason = bad
        vals = ", ".join(f"{p} = {_fmt(np.asarray(_get(batch, p))[row])}" for p, _ in cons)
        raise ValueError(f"uncertainty spec allows an invalid scenario at a corner of its ranges: {reason} "
                         f"(e.g. at {vals})")


def _fmt(x: np.ndarray) -> str:
    x = np.asarray(x)
    return f"{float(x):.6g}" if x.ndim == 0 else "[" + ", ".join(f"{float(v):.6g}" for v in x.ravel()) + "]"


@functools.partial(jax.jit, static_argnames=("unc",))
def _sample_jit(sc: Scenario, base: Array, indices: Array, unc: Uncertainty) -> tuple[Scenario, dict[str, Array]]:
    dtype = jnp.result_type(float)

    def one(i: Array) -> tuple[Scenario, dict[str, Array]]:
        s = sc
        vals = {}
        for path, dist in unc.dists:
            nominal = jnp.asarray(_get(sc, path), dtype)
            key = jax.random.fold_in(jax.random.fold_in(base, _path_id(path)), i)
            v = dist.apply(nominal, dist.draw(key, nominal.shape, dtype))
            vals[path] = v
            s = _set(s, path, v)
        if s.noise is not None:  # an independent noise stream per sample, fixed by (noise seed, i)
            s = s.replace(noise=s.noise.replace(key=jax.random.fold_in(sc.noise.key, i)))
        return s, vals

    return jax.vmap(one)(indices)


def sample(
    sc: Scenario, unc: Uncertainty, indices: Array, seed: int, return_params: bool = False
) -> Scenario | tuple[Scenario, dict[str, Array]]:
    """Scenarios for the given global sample indices (batch axis first).  Sample ``i`` depends
    only on (seed, path, i), so any chunking draws the same values.

    return_params: also return ``{path: values}`` with the sampled leaf values (after the
    mode is applied), each of shape ``(len(indices),) + leaf shape``.
    """
    unc.check_paths(sc)
    sc = as_float(sc)
    base = jax.random.PRNGKey(int(seed))
    batch, vals = _sample_jit(sc, base, jnp.asarray(indices, jnp.int32), unc)
    return (batch, vals) if return_params else batch


def corners(sc: Scenario, unc: Uncertainty, path: str = "x0") -> np.ndarray:
    """The 2**k corners of ``path``'s uncertainty box around ``sc`` (``path`` an array leaf of k
    elements, k <= 10): every element at either end of its draw's support
    (:meth:`Dist.support`), combined with ``sc``'s nominal value by the Dist's mode.  Shape
    (2**k,) + the leaf's shape; the first element varies slowest.

    Why: a tuned design's peak effort can be its start-up control v(0), which depends on the
    design and the initial state alone (the plant's other parameters do not reach the controller
    at t = 0) and, on yue2017's ±0.002 box, is largest on the edge x₁(0) = -0.002, where two of
    the corners lie.  A random training sample seldom reaches the edge, so a design can keep every
    training plant under M while held-out plants exceed it (benchmarks/RESULTS.md "methods-h10c");
    :func:`with_corners` puts the corners into the training batch."""
    unc.check_paths(sc)
    dist = dict(unc.dists).get(path)
    if dist is None:
        raise ValueError(f"corners: {path!r} is not varied by the uncertainty (paths: {[p for p, _ in unc.dists]})")
    nominal = np.asarray(_get(sc, path), np.float64)
    if nominal.size > 10:
        raise ValueError(f"corners: {path!r} has {nominal.size} elements; at most 10 (2**k corners)")
    lo, hi = dist.support()
    ends = np.asarray(list(itertools.product((lo, hi), repeat=nominal.size))).reshape((-1,) + nominal.shape)
    return np.stack([np.asarray(dist.apply(nominal, e)) for e in ends])


def with_corners(batch: Scenario, sc: Scenario, unc: Uncertainty, path: str = "x0") -> Scenario:
    """``batch`` (a sample around ``sc``, batch axis first) with ``path`` of its first 2**k loops set
    to the :func:`corners` of its box; every other field keeps its draw, so the batch still spans the
    other parameters.  ValueError if the batch has fewer than 2**k loops."""
    c = corners(sc, unc, path)
    leaf = jnp.asarray(_get(batch, path))
    if leaf.ndim != c.ndim or leaf.shape[0] < c.shape[0]:
        raise ValueError(f"with_corners: the batch needs at least {c.shape[0]} loops of {path!r} with shape "
                         f"{c.shape[1:]} (got {leaf.shape})")
    return _set(batch, path, leaf.at[: c.shape[0]].set(jnp.asarray(c, leaf.dtype)))


# ----------------------------------------------------------------------------------------------
# per-sample metrics and summaries
# ----------------------------------------------------------------------------------------------


def metrics_from(res: sim.Result, cfg: Any) -> dict[str, Array]:
    """Per-trajectory metrics from the step-grid integrals of a (batched) Result.

    A diverged trajectory keeps the integrals accumulated up to its divergence (finite)."""
    it = res.integrals
    T = cfg.t_final
    tr = cfg.transient_time
    return {
        "rms_z1": jnp.sqrt(it.iz1 / T),
        "rms_z1_late": jnp.sqrt(it.iz1_late / (T - tr)),
        "max_z1_late": it.max_z1_late,
        "max_v": it.max_v,
        "int_v2": it.iv2,
        "diverged": res.diverged,
        "t_diverged": res.t_diverged,
    }


def summarize(metrics: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """mean and percentiles 5/50/95/99 (NumPy's linear interpolation) and max of each metric
    over the non-diverged samples (None if there are none), the divergence rate with a 95 %
    Wilson interval, and min/median/max of the divergence time over the diverged samples."""
    div = np.asarray(metrics["diverged"], bool)
    n = int(div.size)
    k = int(div.sum())
    out: dict[str, Any] = {"n": n, "n_diverged": k, "divergence_rate": k / max(n, 1),
                           "divergence_rate_ci95": list(stats.wilson(k, n))}
    ok = ~div
    for name in SUMMARY_METRICS:
        x = np.asarray(metrics[name], np.float64)[ok]
        if x.size == 0:
            out[name] = None
            continue
        p = np.percentile(x, [5, 50, 95, 99])
        out[name] = {"mean": float(x.mean()), "p5": float(p[0]), "p50": float(p[1]), "p95": float(p[2]),
                     "p99": float(p[3]), "max": float(x.max())}
    if "t_diverged" in metrics and k:
        td = np.asarray(metrics["t_diverged"], np.float64)[div]
        out["t_diverged"] = {"min": float(td.min()), "p50": float(np.median(td)), "max": float(td.max())}
    else:
        out["t_diverged"] = None
    return out


# ----------------------------------------------------------------------------------------------
# the study runner
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Study:
    """Result of :func:`run`.

    labels:  design names, in order.
    metrics: {label: {metric: (n,) array}} (see ``METRICS``).
    summary: {label: :func:`summarize` dict}.
    kept:    {label: {'worst': [(score, sample id, {field: (R,) record})...] (worst first; score
             = rms_z1_late, inf if diverged), 'random': [(sample id, {field: record})...]}}.
    params:  {path: (n,) + leaf shape} sampled values (``return_params=True``), else None.
    records: {label: {field: (n, R)}} records of every sample (``record_all``; read-only, shared with
             ``state``), else {}.
    t:       (R,) record times when anything was recorded, else None.
    state:   the final :class:`StudyState` (what ``on_chunk`` was handed last).
    """

    labels: list[str]
    metrics: dict[str, dict[str, np.ndarray]]
    summary: dict[str, dict[str, Any]]
    kept: dict[str, dict[str, Any]]
    n: int
    seed: int
    chunk: int
    params: dict[str, np.ndarray] | None = None
    records: dict[str, dict[str, np.ndarray]] = dataclasses.field(default_factory=dict)
    t: np.ndarray | None = None
    state: StudyState | None = None


def _simulate_chunk(batch: Scenario, gains: Gains, record: tuple[str, ...],
                    shared: tuple[str, ...] = ()) -> tuple[dict[str, Array], dict]:
    n = jax.tree.leaves(batch)[0].shape[0]
    per_sample = jax.tree.map(lambda g: jnp.broadcast_to(g, (n,) + jnp.shape(g)), gains)
    res = sim.simulate_batch(batch.replace(gains=per_sample), record, shared=shared)  # batch-last scan (sim.py)
    return metrics_from(res, batch.config), {f: getattr(res, f) for f in record}


# One jitted program for every study: the cache is keyed by the static parts (plant, rules,
# config, record fields, the fields the samples share), the chunk shape and the input shardings,
# never by the values.
run_chunk = jax.jit(_simulate_chunk, static_argnames=("record", "shared"))


def unperturbed(uncertainty: Uncertainty) -> tuple[str, ...]:
    """The scenario fields of :data:`jaxdsc.sim.SHAREABLE` that no path of ``uncertainty`` enters:
    every sample of a study has the nominal scenario's, so its chunks run with them shared
    (``sim.simulate_batch(shared=...)``, computed once per step; the default uncertainty leaves the
    reference alone)."""
    entered = {p.split(".")[0] for p in uncertainty.paths}
    return tuple(f for f in sim.SHAREABLE if f not in entered)


def batch_sharding(n_devices: int | None = None) -> Any:
    """NamedSharding that splits the leading (sample) axis over the first ``n_devices`` local
    devices (default: all) of a 1-D mesh with axis name ``'batch'``."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devs = jax.local_devices()
    k = len(devs) if n_devices is None else int(n_devices)
    if not 1 <= k <= len(devs):
        raise ValueError(f"n_devices must be in [1, {len(devs)}] (got {n_devices})")
    mesh = Mesh(np.array(devs[:k]), ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch"))


def _replicated(sharding: Any) -> Any:
    from jax.sharding import NamedSharding, PartitionSpec

    return NamedSharding(sharding.mesh, PartitionSpec())


def _first_violation(batch: Scenario) -> tuple[int, str] | None:
    """The first row of a stacked batch (one leading axis) that breaks a range constraint, and why
    (:func:`jaxdsc.scenario.violations`)."""
    return violations(batch, (int(np.shape(batch.x0)[0]),))


def _check_chunk(batch: Scenario, ids: np.ndarray) -> None:
    """Raise ValueError naming the global sample index (``ids[row]``) of the first invalid row."""
    bad = _first_violation(batch)
    if bad is not None:
        raise ValueError(f"sample {int(ids[bad[0]])}: {bad[1]}")


def _designs(sc: Scenario, gains: Any) -> dict[str, Gains]:
    if gains is None:
        return {"scenario": sc.gains}
    kind = type(sc.gains)  # the scenario's controller's gains type (jaxdsc.Gains for DSC)
    if isinstance(gains, kind):
        return {"design": gains}
    if isinstance(gains, Mapping):
        d = dict(gains)
    else:
        d = {f"design{i}": g for i, g in enumerate(gains)}
    if not d:
        raise ValueError("gains: give at least one design")
    for lab, g in d.items():
        if not isinstance(lab, str) or not lab or "/" in lab:
            raise ValueError(f"design label must be a non-empty string without '/' (got {lab!r})")
        if not isinstance(g, kind):
            raise ValueError(f"design {lab!r}: expected {kind.__name__} (got {type(g).__name__})")
    return d


def _digest(tree: Any, h: Any) -> None:
    for leaf in jax.tree.leaves(tree):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())


def study_key(sc: Scenario, designs: Mapping[str, Gains], uncertainty: Uncertainty, settings: Mapping) -> str:
    """Fingerprint of everything that determines a study's numbers (for safe resuming)."""
    h = hashlib.sha256()
    h.update(json.dumps({"version": STATE_VERSION, "unc": uncertainty.to_dict(), "config": repr(sc.config),
                         "plant": sc.plant.name, "rules": repr(sc.rules), "labels": list(designs),
                         **({"controller": sc.controller.name} if sc.controller.name != "dsc" else {}),
                         "x64": bool(jax.config.jax_enable_x64), **settings}, sort_keys=True).encode())
    _digest(sc, h)
    for g in designs.values():
        _digest(g, h)
    return h.hexdigest()


def _fingerprint(sc: Scenario, designs: Mapping[str, Gains], uncertainty: Uncertainty, settings: Mapping) -> str:
    """What :func:`study_key` hashes, part by part (digests of the arrays, the settings as they
    are), as JSON: a refused resume can then name the part that differs."""
    def digest(tree: Any) -> str:
        h = hashlib.sha256()
        _digest(tree, h)
        return h.hexdigest()[:16]

    parts = {"uncertainty": uncertainty.to_dict(), "config": repr(sc.config), "plant": sc.plant.name,
             "rules": repr(sc.rules), "controller": sc.controller.name, "designs": list(designs),
             "x64": bool(jax.config.jax_enable_x64), "scenario values": digest(sc),
             **{f"gains of {lab!r}": digest(g) for lab, g in designs.items()}, **settings}
    return json.dumps(parts, sort_keys=True)


def _differences(saved: str, now: str, settings: Mapping) -> list[str]:
    old, new = json.loads(saved), json.loads(now)
    return [f"{k}: checkpoint {old.get(k)!r}, now {new.get(k)!r}" if k in settings else k
            for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]


# ----------------------------------------------------------------------------------------------
# the study state: an accumulator over chunks (init, merge, to_study, save, load)
# ----------------------------------------------------------------------------------------------


class StudyPlan(NamedTuple):
    """The static description of a study that :func:`merge` and :func:`to_study` need (built by :func:`run`).

    labels:      design names, in order.
    n, seed:     number of samples and their seed.
    chunk:       samples per chunk.
    record:      record fields kept for the worst and random samples (() when none are kept).
    record_all:  record fields kept for every sample.
    keep_worst / keep_random: samples whose records are kept per design (at most n).
    return_params: whether the state keeps the sampled value of every uncertainty path.
    paths:       the uncertainty paths, in order.
    key, parts:  the study's fingerprint (:func:`study_key`; :func:`_fingerprint`'s JSON), which a
                 resumed state must match.
    """

    labels: tuple[str, ...]
    n: int
    seed: int
    chunk: int
    record: tuple[str, ...] = ()
    record_all: tuple[str, ...] = ()
    keep_worst: int = 0
    keep_random: int = 0
    return_params: bool = False
    paths: tuple[str, ...] = ()
    key: str = ""
    parts: str = "{}"

    @property
    def n_chunks(self) -> int:
        return -(-self.n // self.chunk)

    @property
    def simulated(self) -> tuple[str, ...]:
        """The record fields every compiled call returns: ``record``, ``record_all`` and ``t`` when anything is kept."""
        t = ("t",) if self.keep_worst or self.keep_random or self.record_all else ()
        return tuple(dict.fromkeys(self.record + self.record_all + t))

    def settings(self) -> dict[str, Any]:
        """The settings that :func:`study_key` hashes besides scenario, designs and uncertainty."""
        return {"n": self.n, "seed": self.seed, "chunk": self.chunk, "keep_worst": self.keep_worst,
                "keep_random": self.keep_random, "record": list(self.record), "record_all": list(self.record_all),
                "return_params": self.return_params}


class Outputs(NamedTuple):
    """One compiled call's outputs (NumPy), c × chunk samples first (c chunks, padding included).

    metrics: {label: {metric: (c·chunk,)}} (see ``METRICS``).
    records: {label: {field: (c·chunk, R)}} for :attr:`StudyPlan.simulated`.
    params:  {path: (c·chunk,) + leaf shape} sampled values (``return_params``), else {}.
    """

    metrics: dict[str, dict[str, np.ndarray]]
    records: dict[str, dict[str, np.ndarray]]
    params: dict[str, np.ndarray]


class Worst(NamedTuple):
    """The k worst samples of one design so far, worst first (diverged first, ties by sample id).

    score:   (k,) float64 rms_z1_late, inf if diverged.
    ids:     (k,) int64 sample ids.
    records: {field: (k, R)} their records.
    """

    score: np.ndarray
    ids: np.ndarray
    records: dict[str, np.ndarray]


def _append(old: np.ndarray | None, new: np.ndarray) -> np.ndarray:
    """``old`` (m, ...) (None: m = 0) followed by ``new``, as a new read-only array.  A copy per chunk:
    O(n × chunks) bytes moved in all, small beside the simulations (10⁶ samples in chunks of 4096:
    seconds for the metrics)."""
    out = new.copy() if old is None else np.concatenate([old, new])
    out.flags.writeable = False
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class StudyState:
    """What a study has accumulated after ``next_chunk`` chunks: NumPy arrays, m = min(next_chunk · chunk, n)
    samples merged so far.

    key, parts:  the study's fingerprint (:attr:`StudyPlan.key`, :attr:`StudyPlan.parts`).
    next_chunk:  chunks merged, i.e. the next chunk to run.
    random_ids:  (keep_random,) int64 sorted ids of the uniformly drawn samples whose records are kept.
    metrics:     {label: {metric: (m,)}} (see ``METRICS``).
    worst:       {label: :class:`Worst`} (keep_worst > 0).
    random:      {label: {field: (r, R)}} records of the first r random_ids, those merged so far.
    records_all: {label: {field: (m, R)}} (record_all).
    params:      {path: (m,) + leaf shape} sampled values (return_params).
    t:           (R,) record times once anything was recorded, else None.

    A state is a value: :func:`merge` returns a new one and never changes the arrays of the one it is
    given (its arrays are read-only).  :func:`save` / :func:`load` write and read it as .npz (:meth:`to_arrays`).
    """

    key: str
    parts: str
    next_chunk: int = 0
    random_ids: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    metrics: dict[str, dict[str, np.ndarray]] = dataclasses.field(default_factory=dict)
    worst: dict[str, Worst] = dataclasses.field(default_factory=dict)
    random: dict[str, dict[str, np.ndarray]] = dataclasses.field(default_factory=dict)
    records_all: dict[str, dict[str, np.ndarray]] = dataclasses.field(default_factory=dict)
    params: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    t: np.ndarray | None = None

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The flat {name: array} form :func:`save` writes: ``format`` (:data:`STATE_VERSION`), ``key``,
        ``parts``, ``next_chunk``, ``random_ids``, ``t`` (once set), ``metrics/<label>/<metric>``,
        ``worst/<label>/score``, ``worst/<label>/ids``, ``worst/<label>/records/<field>``,
        ``random/<label>/<field>``, ``records_all/<label>/<field>`` and ``params/<path>``."""
        a = {"format": np.array(STATE_VERSION, np.int64), "key": np.array(self.key), "parts": np.array(self.parts),
             "next_chunk": np.array(self.next_chunk, np.int64), "random_ids": self.random_ids}
        if self.t is not None:
            a["t"] = self.t
        for group in ("metrics", "random", "records_all"):
            a.update({f"{group}/{lab}/{f}": v for lab, d in getattr(self, group).items() for f, v in d.items()})
        for lab, w in self.worst.items():
            a.update({f"worst/{lab}/score": w.score, f"worst/{lab}/ids": w.ids})
            a.update({f"worst/{lab}/records/{f}": v for f, v in w.records.items()})
        a.update({f"params/{p}": v for p, v in self.params.items()})
        return a

    @staticmethod
    def from_arrays(arrays: Mapping[str, Any], where: str = "state") -> StudyState:
        """The state whose :meth:`to_arrays` is ``arrays``.  ValueError for anything else, e.g. the flat
        dict of an older jaxdsc (``study_key``, ``metrics/...`` and no ``format``)."""
        a = dict(arrays)
        if "format" not in a:
            if "study_key" in a:
                raise ValueError(f"{where} was written by an older jaxdsc (flat format) and cannot be resumed; "
                                 "start the study afresh")
            raise ValueError(f"{where} is not a saved StudyState (no 'format' entry)")
        if int(a["format"]) != STATE_VERSION:
            raise ValueError(f"{where} has state format {int(a['format'])}, this jaxdsc reads format {STATE_VERSION}; "
                             "start the study afresh")
        groups: dict[str, dict[str, dict[str, np.ndarray]]] = {"metrics": {}, "random": {}, "records_all": {},
                                                               "worst": {}}
        params = {}
        for name, v in a.items():
            group, _, rest = name.partition("/")
            if group == "params":
                params[rest] = v
            elif group in groups:
                lab, _, f = rest.partition("/")
                groups[group].setdefault(lab, {})[f] = v
        try:
            worst = {lab: Worst(d["score"], d["ids"], {f[8:]: v for f, v in d.items() if f.startswith("records/")})
                     for lab, d in groups["worst"].items()}
            return StudyState(str(a["key"]), str(a["parts"]), int(a["next_chunk"]), np.asarray(a["random_ids"], np.int64),
                              groups["metrics"], worst, groups["random"], groups["records_all"], params, a.get("t"))
        except KeyError as e:
            raise ValueError(f"{where} lacks the entry {e}") from None


def save(state: StudyState, path: str | os.PathLike[str]) -> Path:
    """Write ``state`` to ``path`` as .npz (:meth:`StudyState.to_arrays`), atomically; returns the path."""
    return atomic_savez(path, state.to_arrays())


def load(path: str | os.PathLike[str]) -> StudyState:
    """The state :func:`save` wrote to ``path``.  ValueError if the file cannot be read or holds another
    format (e.g. the flat checkpoint of an older jaxdsc); FileNotFoundError if there is none."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except Exception as e:  # noqa: BLE001 - a damaged file: zip, zlib, pickle and format errors
        raise ValueError(f"cannot read {path} ({e})") from e
    return StudyState.from_arrays(arrays, str(path))


def init(plan: StudyPlan) -> StudyState:
    """The state before the first chunk: nothing merged; ``random_ids`` drawn without replacement from
    ``default_rng(seed + 1)``."""
    rng = np.random.default_rng(plan.seed + 1)
    ids = np.sort(rng.choice(plan.n, size=plan.keep_random, replace=False)) if plan.keep_random else np.zeros(0)
    return StudyState(plan.key, plan.parts, 0, ids.astype(np.int64))


def merge(state: StudyState, ci: int, out: Outputs, plan: StudyPlan) -> StudyState:
    """The state after folding in one call's outputs: chunks ci, ci + 1, ... (as many as ``out`` holds),
    where ci must be ``state.next_chunk`` (chunks merge in order; padding rows past n are dropped).

    Pure: ``state`` and its arrays stay as they are."""
    width = len(out.metrics[plan.labels[0]]["diverged"])
    if ci != state.next_chunk or not 0 <= ci < plan.n_chunks or width == 0 or width % plan.chunk:
        raise ValueError(f"merge: chunk {ci} ({width} rows) does not follow a state with next_chunk "
                         f"{state.next_chunk} in a study of {plan.n_chunks} chunk(s) of {plan.chunk}")
    idx = np.arange(ci * plan.chunk, ci * plan.chunk + width)
    real = idx < plan.n
    ids = idx[real]
    pos = np.searchsorted(state.random_ids, ids)  # the random ids among this call's samples
    hit = (pos < plan.keep_random) & (state.random_ids[np.minimum(pos, plan.keep_random - 1)] == ids) \
        if plan.keep_random else np.zeros(len(ids), bool)

    def rows(group: str, lab: str, new: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        old = getattr(state, group).get(lab, {})
        return {f: _append(old.get(f), v) for f, v in new.items()}

    params = {p: _append(state.params.get(p), out.params[p][real]) for p in plan.paths} if plan.return_params else {}
    metrics, worst, random, records_all, t = {}, {}, {}, {}, state.t
    for lab in plan.labels:
        m = {k: out.metrics[lab][k][real] for k in METRICS}
        metrics[lab] = rows("metrics", lab, m)
        recs = {f: v[real] for f, v in out.records[lab].items()}
        if not recs:
            continue
        if t is None:
            t = np.array(recs["t"][0])
        if plan.record_all:
            records_all[lab] = rows("records_all", lab, {f: recs[f] for f in plan.record_all})
        if plan.keep_worst:
            worst[lab] = _merge_worst(state.worst.get(lab), plan.keep_worst, ids, m, recs, plan.record)
        if plan.keep_random and plan.record:
            random[lab] = rows("random", lab, {f: recs[f][hit] for f in plan.record})
    return StudyState(state.key, state.parts, min(ci + width // plan.chunk, plan.n_chunks), state.random_ids, metrics,
                      worst, random, records_all, params, t)


def _merge_worst(w: Worst | None, k: int, ids: np.ndarray, m: Mapping[str, np.ndarray],
                 recs: Mapping[str, np.ndarray], fields: tuple[str, ...]) -> Worst:
    """The k worst of ``w`` and of this call's samples (``ids``, metrics ``m``, records ``recs``)."""
    score = np.where(m["diverged"], np.inf, np.nan_to_num(np.asarray(m["rms_z1_late"], np.float64), nan=np.inf))
    top = np.lexsort((ids, -score))[:k]
    score, cid, crec = score[top], ids[top], {f: recs[f][top] for f in fields}
    if w is not None:
        score, cid = np.concatenate([w.score, score]), np.concatenate([w.ids, cid])
        crec = {f: np.concatenate([w.records[f], crec[f]]) for f in fields}
    order = np.lexsort((cid, -score))[:k]
    return Worst(score[order], cid[order].astype(np.int64), {f: crec[f][order] for f in fields})


def to_study(state: StudyState, plan: StudyPlan) -> Study:
    """The :class:`Study` of a finished state (``next_chunk`` = the plan's number of chunks).  Its arrays
    are copies, except ``records`` (the state's read-only arrays: n × R per field); ``Study.state`` is ``state``."""
    if state.next_chunk != plan.n_chunks:
        raise ValueError(f"to_study: the state holds {state.next_chunk} of the study's {plan.n_chunks} chunk(s)")
    labels = list(plan.labels)
    metrics = {lab: {k: np.array(state.metrics[lab][k]) for k in METRICS} for lab in labels}
    kept: dict[str, dict[str, Any]] = {}
    for lab in labels:
        w = state.worst.get(lab)
        worst = [] if w is None else [(float(s), int(i), {f: np.array(w.records[f][j]) for f in plan.record})
                                      for j, (s, i) in enumerate(zip(w.score, w.ids, strict=True))]
        rnd = state.random.get(lab, {})
        kept[lab] = {"worst": worst, "random": [(int(i), {f: np.array(rnd[f][j]) for f in plan.record})
                                                for j, i in enumerate(state.random_ids)]}
    params = {p: np.array(state.params[p]) for p in plan.paths} if plan.return_params else None
    records = {lab: dict(state.records_all[lab]) for lab in labels} if plan.record_all else {}  # no copy: the largest
    return Study(labels=labels, metrics=metrics, summary={lab: summarize(metrics[lab]) for lab in labels}, kept=kept,
                 n=plan.n, seed=plan.seed, chunk=plan.chunk, params=params, records=records,
                 t=None if state.t is None else np.array(state.t), state=state)


def _resumable(state: StudyState | Mapping[str, Any], plan: StudyPlan) -> StudyState:
    """``state`` (a StudyState or its :meth:`~StudyState.to_arrays` form) if it belongs to ``plan``'s study;
    ValueError naming what differs otherwise."""
    if isinstance(state, Mapping):
        state = StudyState.from_arrays(state)
    if not isinstance(state, StudyState):
        raise ValueError(f"state must be a StudyState (from on_chunk, Study.state or load) (got {type(state).__name__})")
    if state.key != plan.key:
        what = _differences(state.parts, plan.parts, plan.settings())
        raise ValueError("state comes from a study with different settings ("
                         + ("; ".join(what) or "scenario, gains, uncertainty, n, seed, chunk, keep/record options")
                         + "); cannot resume from it")
    if not 0 <= state.next_chunk <= plan.n_chunks:
        raise ValueError(f"state: next_chunk {state.next_chunk} is outside [0, {plan.n_chunks}]")
    m = min(state.next_chunk * plan.chunk, plan.n)
    for name, v in state.to_arrays().items():
        if name.split("/")[0] in ("metrics", "records_all", "params") and len(v) != m:
            raise ValueError(f"state: {name} holds {len(v)} rows, expected {m} after {state.next_chunk} chunk(s)")
    return state


def run(
    sc: Scenario,
    gains: Gains | Sequence[Gains] | Mapping[str, Gains] | None,
    uncertainty: Uncertainty,
    n: int,
    seed: int = 0,
    chunk: int = 1024,
    keep_worst: int = 0,
    keep_random: int = 0,
    record: Sequence[str] = ("t", "z1", "v"),
    shard: bool = False,
    progress: Callable[[int, int], None] | None = None,
    state: StudyState | Mapping[str, np.ndarray] | None = None,
    on_chunk: Callable[[int, StudyState], None] | None = None,
    return_params: bool = False,
    record_all: Sequence[str] = (),
    multiprocess: bool = False,
    workers: int | None = None,
) -> Study:
    """Evaluate ``n`` perturbed closed loops for each gain set, streamed in chunks.

    gains:        one :class:`Gains`, a list, or ``{label: Gains}``; None uses the scenario's.
    chunk:        samples per compiled call (the last chunk is padded, so shapes never change and
                  the simulation compiles once per study).
    keep_worst / keep_random: keep the records (``record`` fields, on the scenario's record grid
                  ``config.record_dt``) of the k worst samples by RMS z_1 after the transient
                  (diverged ones first, ties by sample id) and of k samples drawn uniformly
                  without replacement (from ``default_rng(seed + 1)``), per design.
    record_all:   record these fields for *every* sample (``Study.records``, (n, R) per field;
                  mind the memory: n × config.n_records values per field and design).
    shard:        run one chunk per local device in each compiled call (``jax.sharding``:
                  ``NamedSharding(Mesh(devices, ('batch',)), P('batch'))`` on the sample axis, gains
                  replicated).  Each device computes exactly what an unsharded call on its chunk
                  computes, so the results are bit-identical to ``shard=False`` with the same
                  ``chunk`` (and a study may be resumed with or without sharding).
    multiprocess: spread the compiled calls over the processes of a ``jax.distributed`` job
                  (call ``jax.distributed.initialize()`` first; every process runs ``run`` with the
                  same arguments).  Call i runs on process i mod P (on its local devices when
                  ``shard``); after each round the outputs are exchanged
                  (``multihost_utils.process_allgather``) and every process returns the same Study,
                  identical to a single-process run.  A resumed ``state`` must be the same on every
                  process (e.g. read from a shared directory).  See docs/scaling.md.
    workers:      compiled calls run at once, from as many threads (:func:`jaxdsc.sim.map_threads`;
                  None: :func:`jaxdsc.sim.default_workers`, one per core on a CPU ÷ the devices a
                  sharded call spans).  The chunks are merged in order, so the Study is the same
                  for any ``workers``; only the wall time changes.
    return_params: also return the sampled value of every uncertainty path (``Study.params``).
    progress:     ``progress(chunks_done, n_chunks)`` after each compiled call (one chunk, or one
                  per device when sharded).
    on_chunk:     ``on_chunk(chunks_done, state)`` after each compiled call (after each round with
                  ``multiprocess``), with the :class:`StudyState` so far (write it with :func:`save`).
                  An exception raised there stops the study (the state handed over is complete up to
                  that chunk).
    state:        a :class:`StudyState` to resume from (from ``on_chunk``, ``Study.state`` or
                  :func:`load`; or its :meth:`~StudyState.to_arrays` dict); it must come from a study
                  with the same settings (checked: ValueError naming what differs otherwise).

    Raises ValueError for invalid scenarios, specs that allow invalid samples (see
    :meth:`Uncertainty.validate`) and bad arguments.
    """
    for name, v in (("n", n), ("chunk", chunk)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
            raise ValueError(f"{name} must be an integer > 0 (got {v!r})")
    for name, v in (("keep_worst", keep_worst), ("keep_random", keep_random)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{name} must be an integer >= 0 (got {v!r})")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
        raise ValueError(f"seed must be an integer in [0, 2**32) (got {seed!r})")
    n, chunk, seed = int(n), int(chunk), int(seed)
    keep_worst, keep_random = min(int(keep_worst), n), min(int(keep_random), n)
    designs = _designs(sc, gains)
    labels = list(designs)
    sc = as_float(sc)
    validate(sc)
    gains_f = {}
    for lab, g in designs.items():
        g = as_float(g)
        try:
            validate(sc.replace(gains=g))
        except ValueError as e:
            raise ValueError(f"design {lab!r}: {e}") from e
        gains_f[lab] = g
    uncertainty.validate(sc)

    need_rec = keep_worst > 0 or keep_random > 0
    plan = StudyPlan(tuple(labels), n, seed, chunk, tuple(dict.fromkeys(record)) if need_rec else (),
                     tuple(dict.fromkeys(record_all)), keep_worst, keep_random, bool(return_params), uncertainty.paths)
    bad = set(plan.simulated) - set(sim.ALL_RECORD_FIELDS)
    if bad:
        raise ValueError(f"unknown record field(s) {sorted(bad)}; allowed: {list(sim.ALL_RECORD_FIELDS)}")
    plan = plan._replace(key=study_key(sc, designs, uncertainty, plan.settings()),
                         parts=_fingerprint(sc, designs, uncertainty, plan.settings()))
    state = init(plan) if state is None else _resumable(state, plan)

    n_proc, proc = (jax.process_count(), jax.process_index()) if multiprocess else (1, 0)
    sharding = batch_sharding() if shard else None
    n_dev = 1 if sharding is None else int(sharding.mesh.size)
    workers = sim.check_workers(workers, n_dev)
    if sharding is not None:
        gains_f = {lab: jax.device_put(g, _replicated(sharding)) for lab, g in gains_f.items()}
    base = jax.random.PRNGKey(seed)
    shared = unperturbed(uncertainty)

    def compute(ci: int) -> Outputs:
        """Outputs of the compiled call that runs chunks ci .. ci + n_dev - 1 (rows past n repeat sample n - 1)."""
        idx = np.minimum(np.arange(ci * chunk, (ci + n_dev) * chunk), n - 1)
        parts = [_sample_jit(sc, base, jnp.asarray(idx[j * chunk:(j + 1) * chunk], jnp.int32), uncertainty)
                 for j in range(n_dev)]
        batch, vals = parts[0] if n_dev == 1 else jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
        _check_chunk(batch, idx)
        if sharding is not None:
            batch = jax.device_put(batch, sharding)
        sims = {lab: run_chunk(batch, gains_f[lab], plan.simulated, shared) for lab in labels}
        return jax.tree.map(np.asarray, Outputs({lab: m for lab, (m, _) in sims.items()},
                                                {lab: r for lab, (_, r) in sims.items()}, vals if return_params else {}))

    def hand_over(state: StudyState) -> None:
        if on_chunk is not None:
            on_chunk(state.next_chunk, state)
        if progress is not None:
            progress(state.next_chunk, plan.n_chunks)

    # one compiled call runs n_dev chunks (one per device when sharded); each chunk is sampled
    # on its own and every device computes exactly what an unsharded call on that chunk would.
    # With several processes, consecutive calls go to processes round-robin and every process
    # merges all of them in chunk order, so each ends with the single-process state.
    calls = list(range(state.next_chunk, plan.n_chunks, n_dev))
    if n_proc == 1:
        for ci, out in zip(calls, sim.map_threads(compute, calls, workers), strict=True):
            state = merge(state, ci, out, plan)
            hand_over(state)
    else:
        from jax.experimental import multihost_utils

        multihost_utils.assert_equal(np.array([state.next_chunk, plan.n_chunks]),
                                     "montecarlo.run: processes resume different states")
        for g in range(0, len(calls), n_proc):
            group = calls[g:g + n_proc]
            mine = group[min(proc, len(group) - 1)]  # the short last group: repeat a call, drop it below
            every = multihost_utils.process_allgather(compute(mine))
            for p, ci in enumerate(group):
                state = merge(state, ci, jax.tree.map(lambda v, p=p: v[p], every), plan)
            hand_over(state)
    return to_study(state, plan)


# ----------------------------------------------------------------------------------------------
# a study's files
# ----------------------------------------------------------------------------------------------


def auto_envelope_dt(t_final: float, dt: float, max_points: int = 500) -> float:
    """The finest multiple k dt of the step with steps % k == 0 and at most ``max_points``
    intervals over ``t_final``: a record grid for envelopes that stays small for long runs."""
    steps = int(round(t_final / dt))
    k = max(1, math.ceil(steps / max_points))
    while steps % k:
        k += 1
    return k * dt


def envelopes(study: Study) -> tuple[dict[str, dict[str, Any]], str]:
    """Percentile bands of z1 per design (:func:`jaxdsc.stats.envelope` over the non-diverged
    samples) and which samples they rest on: all samples when z1 was recorded for every sample
    (``record_all``), else the uniformly drawn kept samples (an unbiased subsample); ({}, reason)
    when neither was kept."""
    if study.t is None:
        return {}, "none (nothing recorded)"
    every = all("z1" in study.records.get(lab, {}) for lab in study.labels)
    n_random = len(study.kept[study.labels[0]]["random"]) if study.labels else 0
    if not every and not n_random:
        return {}, "none (no record kept: raise --envelope-max-values or --keep-random)"
    out = {}
    for lab in study.labels:
        div = np.asarray(study.metrics[lab]["diverged"], bool)
        if every:
            z = study.records[lab]["z1"][~div]
        else:
            ids = np.array([i for i, _ in study.kept[lab]["random"]], np.int64)
            z = np.array([r["z1"] for _, r in study.kept[lab]["random"]]).reshape(-1, np.size(study.t))[~div[ids]]
        out[lab] = stats.envelope(z)
    return out, ("all samples" if every else f"{n_random} uniformly drawn samples")


def write_study(out: Any, study: Study, info: Mapping[str, Any], fmt: str = "png",
                extra_files: Sequence[str] = ()) -> tuple[list[Any], dict[str, Any]]:
    """Write a finished :class:`Study` (``return_params=True``) into the folder ``out``, every file
    atomically: ``metrics_<design>.npz`` (per-sample metrics with ``index``), ``params.npz`` (the
    sampled value of every uncertainty path), ``kept_<design>.npz`` (records of the kept worst and
    random samples), ``envelopes.npz`` (z1 bands, :func:`envelopes`), the figures
    ``envelope.<fmt>``, ``histograms.<fmt>``, ``scatter.<fmt>`` (:mod:`jaxdsc.plotting`), and
    ``summary.json``: ``info`` (the study's settings, as given) under "study", each design's
    :func:`summarize`, the paired comparison of a second design against the first, parameter
    sensitivities (:func:`jaxdsc.stats.sensitivity` of rms_z1_late), the worst samples, and the file
    list (plus ``extra_files``, files the caller keeps there).  Returns (paths written, summary)."""
    from . import plotting
    from ._io import atomic_write_text, dumps

    out = Path(out)
    if study.params is None:
        raise ValueError("write_study needs the sampled parameters: run the study with return_params=True")
    written: list[Path] = []
    labels = study.labels
    index = np.arange(study.n)
    for lab in labels:
        written.append(atomic_savez(out / f"metrics_{lab}.npz", {"index": index, **study.metrics[lab]}))
    written.append(atomic_savez(out / "params.npz", {"index": index, **study.params}))
    t = None if study.t is None else np.asarray(study.t)
    for lab in labels if t is not None else ():
        kw = study.kept[lab]
        arrays: dict[str, np.ndarray] = {"t": t}
        arrays["worst_ids"] = np.array([i for _, i, _ in kw["worst"]], np.int64)
        arrays["worst_score"] = np.array([s for s, _, _ in kw["worst"]], np.float64)
        arrays["random_ids"] = np.array([i for i, _ in kw["random"]], np.int64)
        for f in ("z1", "v"):
            arrays[f"worst_{f}"] = np.array([r[f] for _, _, r in kw["worst"]]).reshape(-1, t.size)
            arrays[f"random_{f}"] = np.array([r[f] for _, r in kw["random"]]).reshape(-1, t.size)
        written.append(atomic_savez(out / f"kept_{lab}.npz", arrays))

    env, source = envelopes(study)
    if env:
        env_arrays: dict[str, np.ndarray] = {"t": t}
        for lab, e in env.items():
            for q in ("p5", "p50", "p95"):
                env_arrays[f"{lab}_{q}"] = e[q]
            env_arrays[f"{lab}_n_used"] = np.array(e["n_used"])
        written.append(atomic_savez(out / "envelopes.npz", env_arrays))

    cols = stats.param_columns(study.params)
    sens = {lab: stats.sensitivity(cols, study.metrics[lab][stats.SENSITIVITY_METRIC],
                                   ~np.asarray(study.metrics[lab]["diverged"], bool)) for lab in labels}
    if env:
        written.append(plotting.plot_envelopes(out / f"envelope.{fmt}", fmt, t, env, source))
    written.append(plotting.plot_histograms(out / f"histograms.{fmt}", fmt, study.metrics, SUMMARY_METRICS))
    written.append(plotting.plot_scatter(out / f"scatter.{fmt}", fmt, cols, study.metrics, sens))

    summary = {
        "study": dict(info),
        "designs": study.summary,
        "paired": ({f"{labels[1]}_vs_{labels[0]}": stats.paired(study.metrics[labels[0]], study.metrics[labels[1]],
                                                                 SUMMARY_METRICS)}
                   if len(labels) == 2 else {}),
        "sensitivity": sens,
        "envelope": {"source": source, "n_used": {lab: env[lab]["n_used"] for lab in env}},
        "worst": {lab: [{"id": i, "rms_z1_late": s, "diverged": bool(study.metrics[lab]["diverged"][i])}
                        for s, i, _ in study.kept[lab]["worst"]] for lab in labels},
        "files": sorted([p.name for p in written] + ["summary.json", *extra_files]),
    }
    written.append(atomic_write_text(out / "summary.json", dumps(summary, indent=2) + "\n"))
    return written, summary


def default_uncertainty() -> Uncertainty:
    """A moderate study around the yue2017 preset: hysteresis ±20 %, delay offsets -20 %..0 and
    amplitudes -25 %..0 (d11, d21; kept inside the 1.4 s history buffer) and ±25 % (d22 amplitude),
    delayed-term coefficients ±20 %, initial state ±0.002 (offset)."""
    d: dict[str, Dist] = {
        "params.hysteresis.alpha": uniform(0.8, 1.2),
        "params.hysteresis.c": uniform(0.8, 1.2),
        "params.hysteresis.B1": uniform(0.8, 1.2),
        "params.coeffs.d11_off": uniform(0.8, 1.0),
        "params.coeffs.d11_amp": uniform(0.75, 1.0),
        "params.coeffs.d21_off": uniform(0.8, 1.0),
        "params.coeffs.d22_amp": uniform(0.75, 1.25),
        "params.coeffs.a_h1": uniform(0.8, 1.2),
        "params.coeffs.a_h2": uniform(0.8, 1.2),
        "x0": uniform(-0.002, 0.002, mode="offset"),
    }
    return Uncertainty.from_dict(d)


def third_order_uncertainty() -> Uncertainty:
    """A moderate study around the third_order preset: hysteresis and plant coefficients ±20 %, delay
    offsets -20 %..0 (kept inside the 0.8 s history buffer), initial state ±0.002 (offset)."""
    d: dict[str, Dist] = {f"params.hysteresis.{k}": uniform(0.8, 1.2) for k in ("alpha", "c", "B1")}
    d.update({f"params.coeffs.{k}": uniform(0.8, 1.2) for k in ("a1", "a2", "a3", "b1", "b3", "e2")})
    d.update({f"params.coeffs.{k}": uniform(0.8, 1.0) for k in ("d1_off", "d3_off", "D2_off")})
    d["x0"] = uniform(-0.002, 0.002, mode="offset")
    return Uncertainty.from_dict(d)


PRESET_UNCERTAINTY: dict[str, Callable[[], Uncertainty]] = {
    "yue2017": default_uncertainty, "yue2017-literal": default_uncertainty, "third_order": third_order_uncertainty}


def preset_uncertainty(name: str) -> Uncertainty:
    """The default study around preset ``name`` (:data:`PRESET_UNCERTAINTY`; ``yue2017-literal`` has
    yue2017's plant, so its study); ValueError for a preset without one."""
    if name not in PRESET_UNCERTAINTY:
        raise ValueError(f"no default uncertainty for preset {name!r} (presets with one: "
                         f"{', '.join(sorted(PRESET_UNCERTAINTY))}); give one explicitly")
    return PRESET_UNCERTAINTY[name]()


def loop_metrics(res: sim.Result, cfg: Any) -> dict[str, Array]:
    """:func:`metrics_from` plus ``rms_v`` (RMS of v) and ``chatter`` (RMS of v̇ on the step grid, v/s)."""
    it = res.integrals
    return dict(metrics_from(res, cfg), rms_v=jnp.sqrt(it.iv2 / cfg.t_final), chatter=jnp.sqrt(it.idv2 / cfg.t_final))


COMPARE_METRICS = ("rms_z1", "max_z1_late", "max_v", "rms_v", "chatter")


def compare(sc: Scenario, designs: Mapping[str, Any], uncertainty: Uncertainty, n: int, seed: int = 0,
            chunk: int = 256, v_limit: float = 25.0) -> dict[str, dict[str, float]]:
    """Each design on the nominal plant and on the same ``n`` perturbed plants (common random numbers:
    the samples depend on ``seed`` and the index only), over ``sc``'s horizon and step.

    designs: {label: gains of ``sc``'s controller}.  Returns {label: {...}} with ``nominal_<m>`` and, over
    the loops that did not diverge, ``mc_<m>`` (mean) and ``mc_<m>_p95`` for m in :data:`COMPARE_METRICS`
    (see :func:`loop_metrics`), ``mc_diverged`` (share) and ``mc_share_v_limit`` (share with max|v| <=
    ``v_limit``).  One batch-last scan per chunk (:func:`jaxdsc.sim.rollout_batch`)."""
    out: dict[str, dict[str, float]] = {}
    shared = unperturbed(uncertainty)
    for label, g in designs.items():
        r: dict[str, float] = {}
        nom = sim.rollout(sc.replace(gains=g), record=())
        for k, v in loop_metrics(nom, sc.config).items():
            r[f"nominal_{k}"] = float(v)
        parts: dict[str, list] = {}
        for c0 in range(0, n, chunk):
            batch = sample(sc.replace(gains=g), uncertainty, jnp.arange(c0, min(c0 + chunk, n)), seed)
            res = sim.rollout_batch(batch, record=(), shared=shared)
            for k, v in loop_metrics(res, sc.config).items():
                parts.setdefault(k, []).append(np.asarray(v))
        m = {k: np.concatenate(v) for k, v in parts.items()}
        ok = ~m["diverged"]
        for k in COMPARE_METRICS:
            r[f"mc_{k}"] = float(np.mean(m[k][ok])) if ok.any() else math.nan
            r[f"mc_{k}_p95"] = float(np.percentile(m[k][ok], 95)) if ok.any() else math.nan
        r["mc_diverged"] = float(np.mean(m["diverged"]))
        r["mc_share_v_limit"] = float(np.mean(m["max_v"] <= v_limit))
        out[label] = r
    return out
