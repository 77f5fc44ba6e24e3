"""Batched Monte Carlo robustness studies over one compiled closed-loop scan.

An :class:`Uncertainty` says which scenario leaves vary and how; :func:`sample` draws a batch
from one seed (sample ``i`` depends only on (seed, i), so chunked == unchunked); :func:`run`
streams ``n`` samples through one jitted, vmapped (optionally sharded) simulation in chunks
and returns per-sample metrics and summary statistics, for one or several gain sets on the
same samples (common random numbers).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import sim
from .controller import Gains
from .scenario import Scenario, as_float, check_delays, validate

Array = jax.Array

METRICS = ("rms_z1", "rms_z1_late", "max_z1_late", "max_v", "int_v2", "diverged", "t_diverged")


@dataclasses.dataclass(frozen=True)
class Dist:
    """One varied quantity.

    kind:  'uniform' (a = low, b = high), 'normal' (a = mean, b = std, truncated at ±``clip``
           std) or 'lognormal' (a = mu, b = sigma of the log; the factor exp(N(mu, sigma^2))).
    mode:  how the draw combines with the nominal value: 'scale' (nominal × draw),
           'offset' (nominal + draw) or 'absolute' (the draw replaces it).
    """

    kind: str
    a: float
    b: float
    mode: str = "scale"
    clip: float = 4.0

    def __post_init__(self) -> None:
        if self.kind not in ("uniform", "normal", "lognormal"):
            raise ValueError(f"Dist.kind must be 'uniform', 'normal' or 'lognormal' (got {self.kind!r})")
        if self.mode not in ("scale", "offset", "absolute"):
            raise ValueError(f"Dist.mode must be 'scale', 'offset' or 'absolute' (got {self.mode!r})")
        if not (math.isfinite(self.a) and math.isfinite(self.b)):
            raise ValueError("Dist parameters must be finite")
        if self.kind == "uniform" and self.b < self.a:
            raise ValueError(f"uniform range has negative width: high {self.b} < low {self.a}")
        if self.kind in ("normal", "lognormal") and self.b < 0:
            raise ValueError(f"{self.kind} width (std/sigma) must be >= 0 (got {self.b})")
        if not self.clip > 0:
            raise ValueError("Dist.clip must be > 0")

    def support(self) -> tuple[float, float]:
        """[lo, hi] of the draw."""
        if self.kind == "uniform":
            return self.a, self.b
        if self.kind == "normal":
            return self.a - self.clip * self.b, self.a + self.clip * self.b
        return math.exp(self.a - self.clip * self.b), math.exp(self.a + self.clip * self.b)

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


def _get(tree: Any, path: str) -> Any:
    obj = tree
    for part in path.split("."):
        if isinstance(obj, Mapping):
            if part not in obj:
                raise ValueError(f"uncertainty path {path!r}: no key {part!r} (keys: {sorted(obj)})")
            obj = obj[part]
        elif dataclasses.is_dataclass(obj) and part in {f.name for f in dataclasses.fields(obj)}:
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


_ALLOWED_ROOTS = ("params", "reference", "x0", "history", "init")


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
        """Build from ``{path: Dist | {'kind':..., 'a':..., 'b':..., 'mode':...}}`` (JSON-friendly)."""
        items = []
        for path, spec in d.items():
            if isinstance(spec, Dist):
                items.append((path, spec))
            elif isinstance(spec, Mapping):
                try:
                    items.append((path, Dist(**spec)))
                except TypeError as e:
                    raise ValueError(f"uncertainty entry {path!r}: {e}") from e
            else:
                raise ValueError(f"uncertainty entry {path!r} must be a Dist or a dict")
        return Uncertainty(tuple(sorted(items)))

    @staticmethod
    def load(path: str) -> Uncertainty:
        """Read a JSON or TOML file holding the ``from_dict`` mapping."""
        if str(path).endswith(".toml"):
            import tomllib

            with open(path, "rb") as f:
                return Uncertainty.from_dict(tomllib.load(f))
        with open(path) as f:
            return Uncertainty.from_dict(json.load(f))

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {p: dataclasses.asdict(d) for p, d in self.dists}

    def validate(self, sc: Scenario) -> None:
        """Reject impossible specs: unknown paths, gains, and ranges whose extreme corners
        violate the scenario's constraints (negative or too-long delays, c <= B1, ...)."""
        for path, _ in self.dists:
            if path.split(".")[0] not in _ALLOWED_ROOTS:
                raise ValueError(f"uncertainty path {path!r} must start with one of {_ALLOWED_ROOTS}")
            _get(sc, path)
        if not self.dists:
            return
        # corners of the support box (per path, the same corner for every element)
        paths = [p for p, _ in self.dists]
        if len(paths) > 12:
            return  # too many corners; samples are still validated chunk by chunk
        corners = []
        for combo in itertools.product((0, 1), repeat=len(paths)):
            s = sc
            for (path, dist), c in zip(self.dists, combo, strict=True):
                nominal = jnp.asarray(_get(sc, path))
                lo, hi = dist.support()
                s = _set(s, path, dist.apply(nominal, jnp.full(nominal.shape, hi if c else lo, nominal.dtype)))
            corners.append(s)
        from .scenario import stack

        batch = as_float(stack(corners))
        try:
            validate(batch, (len(corners),))
        except ValueError as e:
            raise ValueError(f"uncertainty spec allows an invalid scenario at a corner of its ranges: {e}") from e


def sample(sc: Scenario, unc: Uncertainty, indices: Array, seed: int) -> Scenario:
    """Scenarios for the given global sample indices (batch axis first).  Sample i depends only
    on (seed, i, path), so any chunking draws the same values."""
    base = jax.random.PRNGKey(seed)
    dtype = jnp.result_type(float)

    def one(i: Array) -> Scenario:
        s = sc
        for j, (path, dist) in enumerate(unc.dists):
            nominal = jnp.asarray(_get(sc, path), dtype)
            key = jax.random.fold_in(jax.random.fold_in(base, j), i)
            s = _set(s, path, dist.apply(nominal, dist.draw(key, nominal.shape, dtype)))
        return s

    return jax.vmap(one)(indices)


# ----------------------------------------------------------------------------------------------
# per-sample metrics
# ----------------------------------------------------------------------------------------------


def metrics_from(res: sim.Result, cfg: Any) -> dict[str, Array]:
    """Per-trajectory metrics from the step-grid integrals of a (batched) Result."""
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
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, c - h), min(1.0, c + h)


def summarize(metrics: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """mean and percentiles 5/50/95/99 of each metric over non-diverged samples, and the
    divergence rate with a 95 % Wilson interval."""
    div = np.asarray(metrics["diverged"], bool)
    n = int(div.size)
    k = int(div.sum())
    out: dict[str, Any] = {"n": n, "n_diverged": k, "divergence_rate": k / max(n, 1),
                           "divergence_rate_ci95": list(_wilson(k, n))}
    ok = ~div
    for name in ("rms_z1", "rms_z1_late", "max_z1_late", "max_v", "int_v2"):
        x = np.asarray(metrics[name], float)[ok]
        if x.size == 0:
            out[name] = None
            continue
        p = np.percentile(x, [5, 50, 95, 99])
        out[name] = {"mean": float(x.mean()), "p5": float(p[0]), "p50": float(p[1]), "p95": float(p[2]),
                     "p99": float(p[3]), "max": float(x.max())}
    return out


# ----------------------------------------------------------------------------------------------
# the study runner
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Study:
    """Result of :func:`run`: per-design metrics (arrays of length n), summaries, kept traces."""

    labels: list[str]
    metrics: dict[str, dict[str, np.ndarray]]
    summary: dict[str, dict[str, Any]]
    kept: dict[str, dict[str, Any]]
    n: int
    seed: int
    chunk: int




def _make_runner(record: tuple[str, ...], sharding: Any) -> Callable[..., Any]:
    def run_chunk(sc: Scenario, gains: Gains) -> tuple[dict[str, Array], sim.Result]:
        sc = sc.replace(gains=gains)
        res = jax.vmap(lambda s: sim.simulate(s, record))(sc)
        return metrics_from(res, sc.config), res

    if sharding is None:
        return jax.jit(run_chunk)
    return jax.jit(run_chunk, in_shardings=(sharding, None))


def batch_sharding(n_devices: int | None = None) -> Any:
    """NamedSharding that splits the leading (sample) axis over the local devices."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devs = jax.devices()[: n_devices or len(jax.devices())]
    mesh = Mesh(np.array(devs), ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch"))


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
    start_chunk: int = 0,
    state: dict[str, Any] | None = None,
    on_chunk: Callable[[int, dict[str, Any]], None] | None = None,
) -> Study:
    """Evaluate ``n`` perturbed closed loops for each gain set, streamed in chunks.

    gains: one :class:`Gains`, a list, or ``{label: Gains}``; None uses the scenario's.
    chunk: samples per compiled call (the last chunk is padded, so shapes never change).
    keep_worst / keep_random: keep the records (``record`` fields) of the k worst samples by
    RMS z_1 after the transient, and of k samples drawn uniformly, per design.
    shard: split each chunk over all local devices (``jax.sharding``); chunk must divide evenly.
    start_chunk / state / on_chunk: resume support (see tuning/monte_carlo.py).
    """
    if n <= 0 or chunk <= 0:
        raise ValueError(f"n and chunk must be > 0 (got n={n}, chunk={chunk})")
    if gains is None:
        designs = {"scenario": sc.gains}
    elif isinstance(gains, Gains):
        designs = {"design": gains}
    elif isinstance(gains, Mapping):
        designs = dict(gains)
    else:
        designs = {f"design{i}": g for i, g in enumerate(gains)}
    labels = list(designs)
    sc = as_float(sc)
    validate(sc)
    uncertainty.validate(sc)
    sharding = batch_sharding() if shard else None
    if shard and chunk % len(jax.devices()) != 0:
        raise ValueError(f"chunk ({chunk}) must be a multiple of the device count ({len(jax.devices())})")
    need_rec = (keep_worst > 0 or keep_random > 0)
    rec = tuple(record) if need_rec else ()
    runner = _make_runner(rec, sharding)
    n_chunks = -(-n // chunk)
    rng = np.random.default_rng(seed + 1)
    random_ids = set(rng.choice(n, size=min(keep_random, n), replace=False).tolist()) if keep_random else set()
    st = state or {"metrics": {lab: {m: [] for m in METRICS} for lab in labels},
                   "worst": {lab: [] for lab in labels}, "random": {lab: [] for lab in labels}}
    gains_f = {lab: as_float(g) for lab, g in designs.items()}
    for ci in range(start_chunk, n_chunks):
        idx = np.arange(ci * chunk, (ci + 1) * chunk)
        real = idx < n
        batch = sample(sc, uncertainty, jnp.asarray(np.minimum(idx, n - 1)), seed)
        check_delays(batch, (chunk,))
        for lab in labels:
            g = jax.tree.map(lambda x: jnp.broadcast_to(x, (chunk,) + jnp.shape(x)), gains_f[lab])
            m, res = runner(batch, g)
            m = {k: np.asarray(v)[real] for k, v in m.items()}
            for k in METRICS:
                st["metrics"][lab][k].append(m[k])
            if need_rec:
                recs = {f: np.asarray(getattr(res, f))[real] for f in rec}
                ids = idx[real]
                score = np.where(m["diverged"], np.inf, m["rms_z1_late"])
                for j in np.argsort(-score)[:keep_worst]:
                    st["worst"][lab].append((float(score[j]), int(ids[j]), {f: recs[f][j] for f in rec}))
                st["worst"][lab] = sorted(st["worst"][lab], key=lambda e: -e[0])[:keep_worst]
                for j, gid in enumerate(ids):
                    if int(gid) in random_ids:
                        st["random"][lab].append((int(gid), {f: recs[f][j] for f in rec}))
        if on_chunk is not None:
            on_chunk(ci, st)
        if progress is not None:
            progress(ci + 1, n_chunks)
    metrics = {lab: {k: np.concatenate(st["metrics"][lab][k]) if st["metrics"][lab][k] else np.zeros(0)
                     for k in METRICS} for lab in labels}
    summary = {lab: summarize(metrics[lab]) for lab in labels}
    kept = {lab: {"worst": st["worst"][lab], "random": sorted(st["random"][lab], key=lambda e: e[0])}
            for lab in labels}
    return Study(labels=labels, metrics=metrics, summary=summary, kept=kept, n=n, seed=seed, chunk=chunk)


def default_uncertainty() -> Uncertainty:
    """A moderate study around the yue2017 preset: hysteresis ±20 %, delays ±20 % (offsets)
    and ±25 % (amplitudes), plant coefficients ±20 %, initial state ±0.002."""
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
