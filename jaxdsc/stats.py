"""Statistics of batched studies, in NumPy outside jit: rank correlations, parameter
sensitivities, paired comparisons of two designs, divergence-rate intervals and percentile
envelopes.

Every function takes per-sample arrays, (n,) or (n, R), and returns plain Python numbers (None
where a statistic is undefined, e.g. a correlation with a constant column), so the results go
straight into JSON.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

SENSITIVITY_METRIC = "rms_z1_late"


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval for k successes in n trials ((nan, nan) when n = 0)."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if k == 0 else max(0.0, c - h)
    hi = 1.0 if k == n else min(1.0, c + h)
    return lo, hi


def rankdata(x: np.ndarray) -> np.ndarray:
    """Ranks 0 … n−1 of ``x`` (n,), ties averaged."""
    _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    return ((ends - counts + ends - 1) / 2.0)[inv]


def pearson(x: np.ndarray, y: np.ndarray) -> float | None:
    """Pearson correlation of two (n,) arrays; None when either is constant."""
    x = np.asarray(x, np.float64) - np.mean(x)
    y = np.asarray(y, np.float64) - np.mean(y)
    den = math.sqrt(float(np.sum(x * x)) * float(np.sum(y * y)))
    if not den > 0:
        return None
    return float(np.sum(x * y) / den)


def spearman(x: np.ndarray, y: np.ndarray) -> float | None:
    """Spearman rank correlation (the Pearson correlation of the tie-averaged ranks)."""
    return pearson(rankdata(np.asarray(x)), rankdata(np.asarray(y)))


def param_columns(params: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """One (n,) column per scalar element of each sampled leaf {path: (n,) + shape}, named
    'path' or 'path[i,j]'."""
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


def sensitivity(cols: Mapping[str, np.ndarray], metric: np.ndarray, ok: np.ndarray) -> dict[str, Any]:
    """Pearson and Spearman correlations of each parameter column with ``metric`` (n,) over the
    samples where ``ok`` (n,) holds, and the most influential column (largest |Spearman| or
    |Pearson|; None when no column varies with the metric)."""
    y = np.asarray(metric, np.float64)[ok]
    corr: dict[str, Any] = {}
    best, best_score = None, -1.0
    for name, x in cols.items():
        xs = x[ok]
        if xs.size < 3:
            corr[name] = {"pearson": None, "spearman": None}
            continue
        r, rs = pearson(xs, y), spearman(xs, y)
        corr[name] = {"pearson": r, "spearman": rs}
        score = max(abs(r) if r is not None else -1.0, abs(rs) if rs is not None else -1.0)
        if score > best_score:
            best, best_score = name, score
    most = None if best is None or best_score < 0 else {"param": best, **corr[best], "abs_max": best_score}
    return {"metric": SENSITIVITY_METRIC, "n_used": int(np.sum(ok)), "correlations": corr, "most_influential": most}


def paired(a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray], metrics: Sequence[str]) -> dict[str, Any]:
    """Paired comparison of design b against design a (dicts of per-sample metrics with a
    'diverged' entry) on the samples where neither diverged: per metric the mean and median of
    b − a and the fraction of samples where b is lower."""
    da, db = np.asarray(a["diverged"], bool), np.asarray(b["diverged"], bool)
    ok = ~da & ~db
    out: dict[str, Any] = {"n_both_ok": int(ok.sum()), "n_only_first_diverged": int((da & ~db).sum()),
                           "n_only_second_diverged": int((~da & db).sum())}
    for m in metrics:
        if not ok.any():
            out[m] = None
            continue
        d = np.asarray(b[m], np.float64)[ok] - np.asarray(a[m], np.float64)[ok]
        out[m] = {"mean_diff": float(d.mean()), "median_diff": float(np.median(d)),
                  "frac_second_lower": float(np.mean(d < 0))}
    return out


def envelope(z: np.ndarray, q: Sequence[float] = (5, 50, 95)) -> dict[str, Any]:
    """Percentile bands over the samples of ``z`` (k, R): {'n_used': k, 'p5': (R,), ...} (NaN
    bands when k = 0)."""
    z = np.asarray(z, np.float64)
    p = np.percentile(z, list(q), axis=0) if z.shape[0] else np.full((len(q), z.shape[1]), np.nan)
    return {"n_used": int(z.shape[0]), **{f"p{q_:g}": row for q_, row in zip(q, p, strict=True)}}
