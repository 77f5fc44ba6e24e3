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
* The accumulated state after each chunk is a flat dict of NumPy arrays (``on_chunk``) that
  can be saved (``np.savez``) and handed back as ``state=`` to resume; a resumed study ends
  with exactly the arrays of an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
import zlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import sim
from .controller import Gains
from .scenario import Scenario, as_float, delay_range, validate

Array = jax.Array

METRICS = ("rms_z1", "rms_z1_late", "max_z1_late", "max_v", "int_v2", "diverged", "t_diverged")
SUMMARY_METRICS = ("rms_z1", "rms_z1_late", "max_z1_late", "max_v", "int_v2")
STATE_VERSION = 1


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
        bad = _first_violation(batch)
        if bad is None:
            try:
                validate(batch, (len(bits),))  # anything else scenario.validate checks
            except ValueError as e:
                raise ValueError(f"uncertainty spec allows an invalid scenario at a corner of its ranges: {e}") from e
            return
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


def _wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval for k successes in n trials."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if k == 0 else max(0.0, c - h)
    hi = 1.0 if k == n else min(1.0, c + h)
    return lo, hi


def summarize(metrics: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """mean and percentiles 5/50/95/99 (NumPy's linear interpolation) and max of each metric
    over the non-diverged samples (None if there are none), the divergence rate with a 95 %
    Wilson interval, and min/median/max of the divergence time over the diverged samples."""
    div = np.asarray(metrics["diverged"], bool)
    n = int(div.size)
    k = int(div.sum())
    out: dict[str, Any] = {"n": n, "n_diverged": k, "divergence_rate": k / max(n, 1),
                           "divergence_rate_ci95": list(_wilson(k, n))}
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
    records: {label: {field: (n, R)}} records of every sample (``record_all``), else {}.
    t:       (R,) record times when anything was recorded, else None.
    state:   the final accumulated state (the dict handed to ``on_chunk``).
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
    state: dict[str, np.ndarray] | None = None


def _simulate_chunk(batch: Scenario, gains: Gains, record: tuple[str, ...]) -> tuple[dict[str, Array], dict]:
    n = jax.tree.leaves(batch)[0].shape[0]
    per_sample = jax.tree.map(lambda g: jnp.broadcast_to(g, (n,) + jnp.shape(g)), gains)
    res = sim.simulate_batch(batch.replace(gains=per_sample), record)  # batch-last scan (sim.py)
    return metrics_from(res, batch.config), {f: getattr(res, f) for f in record}


# One jitted program for every study: the cache is keyed by the static parts (plant, rules,
# config, record fields), the chunk shape and the input shardings, never by the values.
run_chunk = jax.jit(_simulate_chunk, static_argnames=("record",))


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
    """The first row of a stacked batch (one leading axis) that breaks a range constraint of
    scenario.validate, and why; None if every row is valid.  Vectorised (NumPy, plus one cached
    jitted delay scan per plant / horizon / batch width)."""
    plant, cfg = batch.plant, batch.config
    b = int(np.shape(batch.x0)[0])

    def first(ok: np.ndarray) -> int:
        return int(np.flatnonzero(~ok)[0])

    for root in ("params", "reference", "x0", "history", "init"):
        for leaf in jax.tree.leaves(getattr(batch, root)):
            fin = np.all(np.isfinite(np.asarray(leaf).reshape(b, -1)), axis=1)
            if not fin.all():
                return first(fin), f"a value under {root!r} is not finite"
    hp = batch.params.hysteresis
    alpha, c, b1 = (np.asarray(x).reshape(b) for x in (hp.alpha, hp.c, hp.B1))
    for what, ok in (("params.hysteresis.alpha must be > 0", alpha > 0), ("params.hysteresis.c must be > 0", c > 0),
                     ("params.hysteresis: c must be > B1 (eq. (12))", c > b1)):
        if not ok.all():
            j = first(ok)
            return j, f"{what} (alpha = {alpha[j]:.6g}, c = {c[j]:.6g}, B1 = {b1[j]:.6g})"
    c0 = np.asarray(batch.init.c0).reshape(b)
    if not (c0 > 0).all():
        return first(c0 > 0), "init.c0 (ĉ(0)) must be > 0"
    if cfg.projection and hasattr(batch.gains, "c_min"):  # the adaptive designs' ĉ projection (S-8)
        cmin = np.asarray(batch.gains.c_min).reshape(b, -1)[:, 0]
        if not (c0 >= cmin).all():
            return first(c0 >= cmin), "init.c0 (ĉ(0)) must be >= gains.c_min when the projection is on"
    if plant.n_disc + plant.n_dist == 0:
        return None
    lo, hi = (np.asarray(x) for x in delay_range(batch.params.coeffs, plant, cfg.steps, float(cfg.dt), 1))
    names = [f"discrete delay {j}" for j in range(plant.n_disc)] + [
        f"distributed delay {k}" for k in range(plant.n_dist)]
    for j, name in enumerate(names):
        for ok, what in ((np.isfinite(lo[:, j]) & np.isfinite(hi[:, j]), "is not finite on the time grid"),
                         (lo[:, j] >= 0, "goes negative on [0, t_final]"),
                         (hi[:, j] <= plant.max_delay * (1 + 1e-6),
                          f"is longer than the history buffer (plant.max_delay = {plant.max_delay} s)")):
            if not ok.all():
                r = first(ok)
                return r, (f"{name} of plant {plant.name!r} {what} (range [{lo[r, j]:.4g}, {hi[r, j]:.4g}] s); "
                           f"allowed range [0, {plant.max_delay}] s")
    return None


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
    state: Mapping[str, np.ndarray] | None = None,
    on_chunk: Callable[[int, dict[str, np.ndarray]], None] | None = None,
    return_params: bool = False,
    record_all: Sequence[str] = (),
    multiprocess: bool = False,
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
    return_params: also return the sampled value of every uncertainty path (``Study.params``).
    progress:     ``progress(chunks_done, n_chunks)`` after each compiled call (one chunk, or one
                  per device when sharded).
    on_chunk:     ``on_chunk(chunks_done, state)`` after each compiled call; ``state`` is a flat dict of
                  NumPy arrays (save it with ``np.savez``).  An exception raised there stops the
                  study (the state handed over is complete up to that chunk).
    state:        a state from ``on_chunk`` (or ``Study.state``) to resume from; it must come
                  from a study with the same settings (checked: ValueError otherwise).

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
    rec_keep = tuple(dict.fromkeys(record)) if need_rec else ()
    rec_all = tuple(dict.fromkeys(record_all))
    rec = tuple(dict.fromkeys(rec_keep + rec_all + (("t",) if (need_rec or rec_all) else ())))
    bad = set(rec) - set(sim.ALL_RECORD_FIELDS)
    if bad:
        raise ValueError(f"unknown record field(s) {sorted(bad)}; allowed: {list(sim.ALL_RECORD_FIELDS)}")

    n_proc, proc = (jax.process_count(), jax.process_index()) if multiprocess else (1, 0)
    sharding = None
    n_dev = 1
    if shard:
        sharding = batch_sharding()
        n_dev = int(sharding.mesh.size)
        gains_f = {lab: jax.device_put(g, _replicated(sharding)) for lab, g in gains_f.items()}

    settings = {"n": n, "seed": seed, "chunk": chunk, "keep_worst": keep_worst, "keep_random": keep_random,
                "record": list(rec_keep), "record_all": list(rec_all), "return_params": bool(return_params)}
    key = study_key(sc, designs, uncertainty, settings)
    n_chunks = -(-n // chunk)
    if state is not None:
        st = {k: np.array(v) for k, v in state.items()}
        if str(st.get("study_key", "")) != key:
            raise ValueError("state comes from a study with different settings (scenario, gains, uncertainty, "
                             "n, seed, chunk, keep/record options); cannot resume from it")
        if not 0 <= int(st["next_chunk"]) <= n_chunks:
            raise ValueError(f"state: next_chunk {int(st['next_chunk'])} is outside [0, {n_chunks}]")
    else:
        st = {"study_key": np.array(key), "next_chunk": np.array(0, np.int64)}
    random_ids = np.sort(np.random.default_rng(seed + 1).choice(n, size=keep_random, replace=False)) \
        if keep_random else np.zeros(0, np.int64)
    st["random_ids"] = random_ids.astype(np.int64)
    base = jax.random.PRNGKey(seed)

    def compute(ci: int) -> dict[str, np.ndarray]:
        """Outputs of the compiled call that runs chunks ci .. ci + n_dev - 1 (NumPy)."""
        idx = np.arange(ci * chunk, (ci + n_dev) * chunk)
        idx_c = np.minimum(idx, n - 1)
        parts = [_sample_jit(sc, base, jnp.asarray(idx_c[j * chunk:(j + 1) * chunk], jnp.int32), uncertainty)
                 for j in range(n_dev)]
        batch, vals = parts[0] if n_dev == 1 else jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
        _check_chunk(batch, idx_c)
        out = {f"params/{path}": np.asarray(v) for path, v in vals.items()} if return_params else {}
        if sharding is not None:
            batch = jax.device_put(batch, sharding)
        for lab in labels:
            m, recs = run_chunk(batch, gains_f[lab], rec)
            out.update({f"m/{lab}/{k}": np.asarray(v) for k, v in m.items()})
            out.update({f"r/{lab}/{f}": np.asarray(v) for f, v in recs.items()})
        return out

    def merge(ci: int, out: Mapping[str, np.ndarray]) -> None:
        """Fold one call's outputs into the study state (in chunk order)."""
        idx = np.arange(ci * chunk, (ci + n_dev) * chunk)
        real = idx < n
        ids = idx[real]
        if return_params:
            for path in uncertainty.paths:
                v = out[f"params/{path}"][real]
                k = f"params/{path}"
                if k not in st:
                    st[k] = np.zeros((n,) + v.shape[1:], v.dtype)
                st[k][ids] = v
        for lab in labels:
            m = {k: out[f"m/{lab}/{k}"][real] for k in METRICS}
            for k in METRICS:
                sk = f"metrics/{lab}/{k}"
                if sk not in st:
                    st[sk] = np.zeros(n, m[k].dtype)
                st[sk][ids] = m[k]
            if not rec:
                continue
            recs = {f: out[f"r/{lab}/{f}"][real] for f in rec}
            if "t" not in st:
                st["t"] = recs["t"][0].copy()
            for f in rec_all:
                sk = f"all/{lab}/{f}"
                if sk not in st:
                    st[sk] = np.zeros((n,) + recs[f].shape[1:], recs[f].dtype)
                st[sk][ids] = recs[f]
            if keep_worst:
                _merge_worst(st, lab, keep_worst, ids, m, recs, rec_keep)
            if keep_random:
                pos = np.searchsorted(random_ids, ids)
                hit = (pos < keep_random) & (random_ids[np.minimum(pos, keep_random - 1)] == ids)
                for f in rec_keep:
                    sk = f"random/{lab}/{f}"
                    if sk not in st:
                        st[sk] = np.zeros((keep_random,) + recs[f].shape[1:], recs[f].dtype)
                    st[sk][pos[hit]] = recs[f][hit]

    def finish(done: int) -> None:
        st["next_chunk"] = np.array(done, np.int64)
        if on_chunk is not None:
            on_chunk(done, st)
        if progress is not None:
            progress(done, n_chunks)

    # one compiled call runs n_dev chunks (one per device when sharded); each chunk is sampled
    # on its own and every device computes exactly what an unsharded call on that chunk would.
    # With several processes, consecutive calls go to processes round-robin and every process
    # merges all of them in chunk order, so each ends with the single-process state.
    first = int(st["next_chunk"])
    calls = list(range(first, n_chunks, n_dev))
    if n_proc == 1:
        for ci in calls:
            merge(ci, compute(ci))
            finish(min(ci + n_dev, n_chunks))
    else:
        from jax.experimental import multihost_utils

        multihost_utils.assert_equal(np.array([first, n_chunks]), "montecarlo.run: processes resume different states")
        for g in range(0, len(calls), n_proc):
            group = calls[g:g + n_proc]
            mine = group[min(proc, len(group) - 1)]  # the short last group: repeat a call, drop it below
            every = multihost_utils.process_allgather(compute(mine))
            for p, ci in enumerate(group):
                merge(ci, {k: v[p] for k, v in every.items()})
            finish(min(group[-1] + n_dev, n_chunks))
    return _study_from_state(st, labels, n, seed, chunk, rec_keep, rec_all, keep_worst, keep_random, return_params,
                             uncertainty)


def _merge_worst(st: dict, lab: str, k: int, ids: np.ndarray, m: dict, recs: dict, fields: tuple[str, ...]) -> None:
    score = np.where(m["diverged"], np.inf, np.nan_to_num(np.asarray(m["rms_z1_late"], np.float64), nan=np.inf))
    top = np.lexsort((ids, -score))[:k]
    p = f"worst/{lab}/"
    if p + "ids" in st:
        score = np.concatenate([st[p + "score"], score[top]])
        cid = np.concatenate([st[p + "ids"], ids[top]])
        crec = {f: np.concatenate([st[p + f], recs[f][top]]) for f in fields}
    else:
        score, cid, crec = score[top], ids[top], {f: recs[f][top] for f in fields}
    order = np.lexsort((cid, -score))[:k]
    st[p + "score"] = score[order]
    st[p + "ids"] = cid[order].astype(np.int64)
    for f in fields:
        st[p + f] = crec[f][order]


def _study_from_state(st: dict, labels: list[str], n: int, seed: int, chunk: int, rec_keep: tuple[str, ...],
                      rec_all: tuple[str, ...], keep_worst: int, keep_random: int, return_params: bool,
                      unc: Uncertainty) -> Study:
    metrics = {lab: {k: st[f"metrics/{lab}/{k}"].copy() for k in METRICS} for lab in labels}
    summary = {lab: summarize(metrics[lab]) for lab in labels}
    kept: dict[str, dict[str, Any]] = {}
    for lab in labels:
        worst = []
        if keep_worst:
            p = f"worst/{lab}/"
            worst = [(float(s), int(i), {f: st[p + f][j] for f in rec_keep})
                     for j, (s, i) in enumerate(zip(st[p + "score"], st[p + "ids"], strict=True))]
        rnd = []
        if keep_random:
            rnd = [(int(i), {f: st[f"random/{lab}/{f}"][j] for f in rec_keep}) for j, i in enumerate(st["random_ids"])]
        kept[lab] = {"worst": worst, "random": rnd}
    params = {p: st[f"params/{p}"].copy() for p in unc.paths} if return_params else None
    records = {lab: {f: st[f"all/{lab}/{f}"] for f in rec_all} for lab in labels} if rec_all else {}
    return Study(labels=labels, metrics=metrics, summary=summary, kept=kept, n=n, seed=seed, chunk=chunk,
                 params=params, records=records, t=st.get("t"), state=st)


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
    "yue2017": default_uncertainty, "third_order": third_order_uncertainty}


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
    for label, g in designs.items():
        r: dict[str, float] = {}
        nom = sim.rollout(sc.replace(gains=g), record=())
        for k, v in loop_metrics(nom, sc.config).items():
            r[f"nominal_{k}"] = float(v)
        parts: dict[str, list] = {}
        for c0 in range(0, n, chunk):
            batch = sample(sc.replace(gains=g), uncertainty, jnp.arange(c0, min(c0 + chunk, n)), seed)
            for k, v in loop_metrics(sim.rollout_batch(batch, record=()), sc.config).items():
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
