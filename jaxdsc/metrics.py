"""Time-domain metrics of a :class:`~jaxdsc.sim.Result` (python-control style: every threshold and
window is an argument).

All statistics are taken on the **record grid** (``res.t``, 10 ms by default, S-9), over the
samples with ``t0 <= t <= t1`` (closed window, with a tolerance of 1e-3 record spacings so that
float32 grid times such as 24.999998 still count as 25) and **only over valid samples**
(``res.valid``; after a divergence the recorded values are the frozen last state and are
ignored).  A window that holds no valid sample gives NaN.

Batched Results (from :func:`jaxdsc.rollout_batch`, with leading batch axes on every field) are
supported: each statistic is returned per trajectory, with the batch shape.  Vector fields
(``x``, ``x_hat``, ``z``, ``theta_hat_norm``, ``alpha``, ``omega_hat``) keep their component axis
unless one component is selected with ``"x[0]"`` style names; ``"x1"``, ``"x2"``, ``"x_hat1"``
... are accepted as 1-based aliases.

Everything here is plain NumPy (inputs may be JAX arrays; they are converted).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from ._io import jsonable
from .sim import Result

__all__ = ["extremes", "field_values", "format_table", "max_abs", "rms", "select", "summary", "window_mask"]

_VECTOR_FIELDS = ("x", "x_hat", "z", "theta_hat_norm", "alpha", "omega_hat")
_INDEXED = re.compile(r"^(?P<name>[a-z_0-9]+?)\[(?P<i>-?\d+)\]$")
_ALIAS = re.compile(r"^(?P<name>x_hat|x|z|theta_hat_norm)(?P<i>[1-9])$")


def _arr(res: Result, name: str) -> np.ndarray:
    val = getattr(res, name, None)
    if val is None:
        raise ValueError(f"field {name!r} was not recorded in this Result (pass it in rollout(..., record=...))")
    return np.asarray(val)


def field_values(res: Result, field: str) -> np.ndarray:
    """The recorded values of ``field`` as a NumPy array, shape ``batch + (R,) [+ (n,)]``.

    ``field`` is a Result field name (``"z1"``, ``"v"``, ...), optionally with a 0-based component
    index (``"x[0]"``, ``"theta_hat_norm[1]"``), or a 1-based alias (``"x1"``, ``"x_hat2"``).
    """
    m = _INDEXED.match(field)
    if m:
        name, idx = m["name"], int(m["i"])
    else:
        a = _ALIAS.match(field)
        if a and field not in Result.__dataclass_fields__:
            name, idx = a["name"], int(a["i"]) - 1
        else:
            name, idx = field, None
    if name in ("diverged", "t_diverged", "integrals") or name not in Result.__dataclass_fields__:
        allowed = [f for f in Result.__dataclass_fields__ if f not in ("diverged", "t_diverged", "integrals")]
        raise ValueError(f"unknown record field {field!r}; allowed: {allowed} (vector fields also as 'x[0]', 'x1')")
    a = _arr(res, name)
    if idx is not None:
        t = _arr(res, "t")
        if name not in _VECTOR_FIELDS or a.ndim != t.ndim + 1:
            raise ValueError(f"field {name!r} has no component axis; use {name!r} without an index")
        n = a.shape[-1]
        if not -n <= idx < n:
            raise ValueError(f"component index {idx} out of range for {name!r} with {n} components")
        a = a[..., idx]
    return a


def window_mask(res: Result, t0: float = 0.0, t1: float | None = None) -> np.ndarray:
    """Boolean mask, shape ``batch + (R,)``: valid samples with ``t0 <= t <= t1`` (t1=None: end)."""
    t = _arr(res, "t").astype(np.float64)
    if t.shape[-1] > 1:
        tol = 1e-3 * float(np.min(np.abs(np.diff(t, axis=-1))))
    else:
        tol = 1e-9
    mask = t >= t0 - tol
    if t1 is not None:
        if t1 < t0:
            raise ValueError(f"empty window: t1 = {t1} < t0 = {t0}")
        mask &= t <= t1 + tol
    valid = getattr(res, "valid", None)
    if valid is not None:
        mask = mask & np.asarray(valid, bool)
    return mask


def _masked(res: Result, field: str, t0: float, t1: float | None) -> tuple[np.ndarray, np.ndarray]:
    """(values as float64, mask broadcast to the values' shape)."""
    vals = field_values(res, field).astype(np.float64)
    mask = window_mask(res, t0, t1)
    if vals.ndim == mask.ndim + 1:  # component axis
        mask = mask[..., None]
    elif vals.ndim != mask.ndim:
        raise ValueError(f"field {field!r} of shape {vals.shape} does not match t of shape {mask.shape}")
    return vals, np.broadcast_to(mask, vals.shape)


def _scalar(x: np.ndarray) -> Any:
    return float(x) if np.ndim(x) == 0 else x


def _rec_axis(res: Result) -> int:
    return _arr(res, "t").ndim - 1


def rms(res: Result, field: str = "z1", t0: float = 0.0, t1: float | None = None) -> Any:
    """Root mean square of ``field`` over the valid record samples in [t0, t1] (NaN if none).

    A float for a single Result, an array of the batch shape (plus components) otherwise.
    """
    vals, mask = _masked(res, field, t0, t1)
    ax = _rec_axis(res)
    n = mask.sum(axis=ax)
    s = np.where(mask, vals * vals, 0.0).sum(axis=ax)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(n > 0, np.sqrt(s / np.maximum(n, 1)), np.nan)
    return _scalar(out)


def max_abs(res: Result, field: str = "z1", t0: float = 0.0, t1: float | None = None) -> Any:
    """max |field| over the valid record samples in [t0, t1] (NaN if none)."""
    vals, mask = _masked(res, field, t0, t1)
    ax = _rec_axis(res)
    out = np.where(mask, np.abs(vals), -np.inf).max(axis=ax)
    return _scalar(np.where(mask.any(axis=ax), out, np.nan))


def extremes(res: Result, field: str, t0: float = 0.0, t1: float | None = None) -> tuple[Any, Any]:
    """(min, max) of ``field`` over the valid record samples in [t0, t1] (NaN, NaN if none)."""
    vals, mask = _masked(res, field, t0, t1)
    ax = _rec_axis(res)
    anyv = mask.any(axis=ax)
    lo = np.where(anyv, np.where(mask, vals, np.inf).min(axis=ax), np.nan)
    hi = np.where(anyv, np.where(mask, vals, -np.inf).max(axis=ax), np.nan)
    return _scalar(lo), _scalar(hi)


def select(res: Result, index: int | tuple[int, ...]) -> Result:
    """Trajectory ``index`` of a batched Result (every array field indexed on its batch axes)."""
    import jax

    return jax.tree.map(lambda a: np.asarray(a)[index], res)


def summary(res: Result, transient: float | None = None, t_final: float | None = None) -> dict[str, Any]:
    """The statistics reported for a run (S-9, S-12), as a JSON-friendly dict.

    Keys: ``t_final`` (T, last record time unless given), ``transient``, ``rms_z1`` (RMS z_1 on
    [0, T]), ``rms_z1_late`` (on [transient, T]), ``max_abs_z1_late`` (max |z_1| on [transient, T]),
    ``v_min``/``v_max``, ``phi_min``/``phi_max``, ``c_hat_min``/``c_hat_max`` (over [0, T]; None
    for a controller without ĉ),
    ``n_valid`` (valid record samples), ``diverged`` (bool) and ``t_diverged`` (s, None if not
    diverged).  ``transient`` (s) defaults to T / 2, like ``SimConfig.transient`` (25 s on 50 s).
    Values are floats for a single Result and (nested) lists for a batch; a statistic with no
    valid sample in its window, and any non-finite value, is None.
    """
    t = _arr(res, "t")
    T = float(np.max(t)) if t_final is None else float(t_final)
    transient = 0.5 * T if transient is None else float(transient)
    out: dict[str, Any] = {
        "t_final": T,
        "transient": float(transient),
        "rms_z1": rms(res, "z1", 0.0, T),
        "rms_z1_late": rms(res, "z1", transient, T) if transient <= T else float("nan"),
        "max_abs_z1_late": max_abs(res, "z1", transient, T) if transient <= T else float("nan"),
    }
    for f in ("v", "phi", "c_hat"):
        if f == "c_hat" and res.c_hat is None:  # a controller without ĉ (e.g. PID)
            out["c_hat_min"] = out["c_hat_max"] = float("nan")
            continue
        out[f"{f}_min"], out[f"{f}_max"] = extremes(res, f, 0.0, T)
    out["n_valid"] = window_mask(res, 0.0, T).sum(axis=_rec_axis(res))
    out["diverged"] = np.asarray(res.diverged, bool)
    out["t_diverged"] = np.asarray(res.t_diverged, np.float64)
    return jsonable(out)


_ROWS = (
    ("rms_z1", "RMS z1 on [0, {T}] s", "{:.4g}"),
    ("rms_z1_late", "RMS z1 on [{tr}, {T}] s", "{:.4g}"),
    ("max_abs_z1_late", "max \\|z1\\| on [{tr}, {T}] s", "{:.4g}"),
    ("v_min", "min v", "{:.4g}"),
    ("v_max", "max v", "{:.4g}"),
    ("phi_min", "min φ(v)", "{:.4g}"),
    ("phi_max", "max φ(v)", "{:.4g}"),
    ("c_hat_min", "min ĉ", "{:.4g}"),
    ("c_hat_max", "max ĉ", "{:.4g}"),
    ("n_valid", "valid record samples", "{}"),
    ("diverged", "diverged", "{}"),
    ("t_diverged", "t_diverged (s)", "{:.4g}"),
)


def _fmt_num(x: float) -> str:
    return f"{x:g}"


def _cell(value: Any, fmt: str) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float) and not math.isfinite(value):
        return "—"
    return fmt.format(value)


def _flat(v: Any) -> list[Any]:
    if isinstance(v, (list, tuple)):
        return [u for w in v for u in _flat(w)]
    return [v]


def format_table(stats: Mapping[str, Any], labels: list[str] | None = None) -> str:
    """A Markdown table of a :func:`summary` dict.

    One value column for a single run; for a batched summary one column per trajectory (headed
    by ``labels`` or ``#0``, ``#1``, ...).  Missing values (None / NaN) print as an em dash.
    """
    T, tr = stats.get("t_final"), stats.get("transient")
    fill = {"T": _fmt_num(T) if T is not None else "T", "tr": _fmt_num(tr) if tr is not None else "transient"}
    rows = [(key, label.format(**fill), fmt) for key, label, fmt in _ROWS if key in stats]
    known = {k for k, _, _ in _ROWS} | {"t_final", "transient"}
    rows += [(k, k, "{}") for k in stats if k not in known]
    cols = max((len(_flat(stats[k])) if isinstance(stats[k], (list, tuple)) else 1) for k, _, _ in rows)
    batched = any(isinstance(stats[k], (list, tuple)) for k, _, _ in rows)
    if batched:
        heads = list(labels) if labels is not None else [f"#{i}" for i in range(cols)]
        if len(heads) != cols:
            raise ValueError(f"{len(heads)} labels for {cols} trajectories")
    else:
        heads = ["value"]
    lines = ["| quantity | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(heads)]
    for key, label, fmt in rows:
        vals = _flat(stats[key]) if isinstance(stats[key], (list, tuple)) else [stats[key]] * (cols if batched else 1)
        lines.append(f"| {label} | " + " | ".join(_cell(v, fmt) for v in vals) + " |")
    return "\n".join(lines) + "\n"
