"""The paper's Figures 1-7 (Yue et al. 2017, S-10) drawn from a :class:`~jaxdsc.sim.Result`.

Each figure keeps the **paper's axis limits and ticks** (S-10) so that it can be compared with the
printed figure by eye.  Nothing is hidden by that choice: where the plotted data leave the paper's
y-range, a small note in the panel gives the actual data range ("data range [a, b]") -- also where the
data span under 3 % of the paper's y-range and would be invisible -- and a
diverged trajectory is marked by a vertical line at ``t_diverged`` (samples after it, which are
the frozen last state, are not drawn).

* ``fig1(res, ax)`` ... ``fig7(res, ax)`` draw one figure into a given Matplotlib ``Axes``;
* :func:`plot_figures` writes them as separate files ``fig1_tracking.png`` ... ``fig7_phi.png``;
* :func:`plot_overview` writes all seven panels (and a statistics panel) into one image;
* the studies' figures: :func:`plot_compare` (paper vs tuned design, one loop each; the tuner),
  :func:`plot_envelopes`, :func:`plot_histograms` and :func:`plot_scatter` (Monte Carlo studies).

No pyplot state is touched: figures are :class:`matplotlib.figure.Figure` objects rendered
directly by the Agg / PDF / SVG canvases, so this works under any backend (and headless), and
no figure is left registered anywhere.  Files are written atomically.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import MultipleLocator

from . import metrics
from ._io import atomic_open
from .sim import Result

__all__ = [
    "FIGURES", "FigureSpec", "fig1", "fig2", "fig3", "fig4", "fig5", "fig6", "fig7", "plot_compare",
    "plot_envelopes", "plot_figures", "plot_histograms", "plot_overview", "plot_scatter",
]

PAPER_T_FINAL = 50.0
SMALL_SPAN = 0.03  # data spanning less than this fraction of the paper's y-range get a range note too


@dataclasses.dataclass(frozen=True)
class FigureSpec:
    """What S-10 records about one of the paper's figures."""

    number: int
    name: str  # file stem, e.g. "fig1_tracking"
    caption: str  # the paper's caption (mathtext)
    ylabel: str  # the paper's y-axis label
    ylim: tuple[float, float]
    ystep: float


SPECS: dict[int, FigureSpec] = {
    1: FigureSpec(1, "fig1_tracking", r"The trajectories of $x_1$, $y_r$ (solid line) and $z_1$ (dot line).",
                  r"the signals $x_1$, $y_r$ and $z_1$", (-1.5, 2.5), 0.5),
    2: FigureSpec(2, "fig2_observer", r"The signals $\hat{x}_1$ (dash–dot line) and $\hat{x}_2$ (solid line).",
                  r"the estimates of $x_1$ and $x_2$", (-4.0, 8.0), 2.0),
    3: FigureSpec(3, "fig3_control", r"The signal $\upsilon(t)$.", r"the trajectory of $\upsilon$", (-25.0, 25.0), 5.0),
    4: FigureSpec(4, "fig4_theta",
                  r"The signals $\|\hat{\theta}_1\|$ (dashed line) and $\|\hat{\theta}_2\|$ (solid line).",
                  r"L2 norms of the estimates of $\theta_1$ and $\theta_2$", (0.0, 0.7), 0.1),
    5: FigureSpec(5, "fig5_beta", r"The trajectory of $\hat{\beta}_1$.", r"$\hat{\beta}_1$", (0.4, 2.0), 0.2),
    6: FigureSpec(6, "fig6_c_hat", r"The trajectory of $\hat{c}$.", r"$\hat{c}$", (0.5, 5.0), 0.5),
    7: FigureSpec(7, "fig7_phi", r"The trajectory of $\varphi(\upsilon(t))$.", r"$\varphi(\upsilon(t))$",
                  (-150.0, 150.0), 50.0),
}

# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------


def _single(res: Result) -> None:
    if res.t is None:
        raise ValueError("the Result has no record grid 't' (record it in rollout(..., record=...))")
    if np.ndim(res.t) != 1:
        raise ValueError(
            f"plotting takes one trajectory (t of shape {np.shape(res.t)}); "
            "pick one from a batch with jaxdsc.metrics.select(res, i)"
        )


def _series(res: Result, field: str) -> np.ndarray:
    """Values of a field with samples after divergence (valid == False) set to NaN."""
    vals = metrics.field_values(res, field).astype(np.float64)
    if res.valid is not None:
        vals = np.where(np.asarray(res.valid, bool), vals, np.nan)
    return vals


def _fmt(x: float) -> str:
    return f"{x:.3g}"


def _decorate(ax: Axes, res: Result, spec: FigureSpec, data: Sequence[np.ndarray], caption: bool,
              xlim: tuple[float, float] | None, legend: bool) -> None:
    """Paper axes, out-of-range note, divergence marker, labels."""
    t = np.asarray(res.t, np.float64)
    T = float(t[-1]) if t.size else PAPER_T_FINAL
    x0, x1 = xlim if xlim is not None else (0.0, T if T > 0 else PAPER_T_FINAL)
    ax.set_xlim(x0, x1)
    if 10.0 <= x1 - x0 <= 100.0:
        ax.xaxis.set_major_locator(MultipleLocator(5.0))  # the paper's 0, 5, ..., 50
    lo, hi = spec.ylim
    ax.set_ylim(lo, hi)
    ax.set_yticks(np.arange(lo, hi + 0.5 * spec.ystep, spec.ystep))
    ax.set_xlabel("Time (s)", fontsize=8)
    ax.set_ylabel(spec.ylabel, fontsize=8)
    ax.tick_params(labelsize=8)
    ax.grid(True, lw=0.3, alpha=0.5)
    if caption:
        ax.set_title(f"Figure {spec.number}. {spec.caption}", fontsize=9)
    notes = []
    finite = np.concatenate([d[np.isfinite(d)] for d in data]) if data else np.zeros(0)
    if finite.size:
        dmin, dmax = float(finite.min()), float(finite.max())
        rng = f"data range [{_fmt(dmin)}, {_fmt(dmax)}]"
        if dmax < lo:
            notes.append(f"{rng}: all below the paper's axis")
        elif dmin > hi:
            notes.append(f"{rng}: all above the paper's axis")
        elif dmin < lo or dmax > hi:
            notes.append(f"{rng} exceeds the paper's axis")
        elif dmax - dmin < SMALL_SPAN * (hi - lo):
            notes.append(f"{rng} (too small to see on the paper's axis)")
    else:
        notes.append("no valid samples")
    if bool(np.asarray(res.diverged)):
        td = float(np.asarray(res.t_diverged))
        if math.isfinite(td):
            ax.axvline(td, color="red", ls="--", lw=1.0)
            notes.append(f"diverged at t = {td:.4g} s (red line)")
        else:
            notes.append("diverged")
    if notes:
        ax.text(0.01, 0.98, "\n".join(notes), transform=ax.transAxes, ha="left", va="top", fontsize=7,
                color="darkred", bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "0.7", "alpha": 0.85})
    if legend:
        ax.legend(loc="upper right", fontsize=7, framealpha=0.85)


def _draw(res: Result, ax: Axes, number: int, lines: Sequence[tuple[str, str, dict[str, Any]]],
          caption: bool, xlim: tuple[float, float] | None) -> Axes:
    _single(res)
    t = np.asarray(res.t, np.float64)
    data = []
    for field, label, style in lines:
        y = _series(res, field)
        ax.plot(t, y, label=label, **style)
        data.append(y)
    _decorate(ax, res, SPECS[number], data, caption, xlim, legend=len(lines) > 1)
    return ax


# ----------------------------------------------------------------------------------------------
# the seven figures
# ----------------------------------------------------------------------------------------------


def fig1(res: Result, ax: Axes, caption: bool = True, xlim: tuple[float, float] | None = None) -> Axes:
    """Figure 1: x_1 and y_r (solid) and z_1 (dotted); paper axis −1.5 … 2.5."""
    return _draw(res, ax, 1, [
        ("x[0]", r"$x_1$", {"color": "C0", "lw": 1.0}),
        ("yr", r"$y_r$", {"color": "C3", "lw": 0.8}),
        ("z1", r"$z_1$", {"color": "k", "ls": ":", "lw": 1.0}),
    ], caption, xlim)


def fig2(res: Result, ax: Axes, caption: bool = True, xlim: tuple[float, float] | None = None) -> Axes:
    """Figure 2: x̂_1 (dash-dot) and x̂_2 (solid); paper axis −4 … 8."""
    return _draw(res, ax, 2, [
        ("x_hat[0]", r"$\hat{x}_1$", {"color": "C0", "ls": "-.", "lw": 1.0}),
        ("x_hat[1]", r"$\hat{x}_2$", {"color": "C3", "lw": 0.8}),
    ], caption, xlim)


def fig3(res: Result, ax: Axes, caption: bool = True, xlim: tuple[float, float] | None = None) -> Axes:
    """Figure 3: the control input v = υ(t); paper axis −25 … 25."""
    return _draw(res, ax, 3, [("v", r"$\upsilon$", {"color": "C0", "lw": 0.4})], caption, xlim)


def fig4(res: Result, ax: Axes, caption: bool = True, xlim: tuple[float, float] | None = None) -> Axes:
    """Figure 4: ‖θ̂_1‖ (dashed) and ‖θ̂_2‖ (solid); paper axis 0 … 0.7."""
    return _draw(res, ax, 4, [
        ("theta_hat_norm[0]", r"$\|\hat{\theta}_1\|$", {"color": "C0", "ls": "--", "lw": 1.0}),
        ("theta_hat_norm[1]", r"$\|\hat{\theta}_2\|$", {"color": "C3", "lw": 1.0}),
    ], caption, xlim)


def fig5(res: Result, ax: Axes, caption: bool = True, xlim: tuple[float, float] | None = None) -> Axes:
    """Figure 5: β̂_1; paper axis 0.4 … 2."""
    return _draw(res, ax, 5, [("beta1_hat", r"$\hat{\beta}_1$", {"color": "C0", "lw": 1.0})], caption, xlim)


def fig6(res: Result, ax: Axes, caption: bool = True, xlim: tuple[float, float] | None = None) -> Axes:
    """Figure 6: ĉ; paper axis 0.5 … 5."""
    return _draw(res, ax, 6, [("c_hat", r"$\hat{c}$", {"color": "C0", "lw": 1.0})], caption, xlim)


def fig7(res: Result, ax: Axes, caption: bool = True, xlim: tuple[float, float] | None = None) -> Axes:
    """Figure 7: the hysteresis output φ(v(t)); paper axis −150 … 150."""
    return _draw(res, ax, 7, [("phi", r"$\varphi(\upsilon)$", {"color": "C0", "lw": 0.4})], caption, xlim)


FIGURES: dict[int, Callable[..., Axes]] = {1: fig1, 2: fig2, 3: fig3, 4: fig4, 5: fig5, 6: fig6, 7: fig7}


# ----------------------------------------------------------------------------------------------
# files
# ----------------------------------------------------------------------------------------------


def _save(fig: Figure, path: Path, fmt: str, dpi: int) -> Path:
    with atomic_open(path) as f:
        fig.savefig(f, format=fmt, dpi=dpi)
    return path


def _formats(formats: Sequence[str] | str) -> list[str]:
    if isinstance(formats, str):
        formats = [formats]
    out = []
    for f in formats:
        f = f.strip().lower().lstrip(".")
        if not f:
            continue
        if f not in Figure().canvas.get_supported_filetypes():
            supported = sorted(Figure().canvas.get_supported_filetypes())
            raise ValueError(f"unsupported figure format {f!r}; supported: {supported}")
        if f not in out:
            out.append(f)
    if not out:
        raise ValueError("no figure format given")
    return out


def plot_figures(res: Result, out_dir: str | os.PathLike[str], formats: Sequence[str] | str = ("png",),
                 dpi: int = 150, figsize: tuple[float, float] = (6.4, 3.8),
                 xlim: tuple[float, float] | None = None) -> list[Path]:
    """Write Figures 1-7 as ``out_dir/fig1_tracking.<fmt>`` ... ``fig7_phi.<fmt>`` (one file per
    figure and format; ``out_dir`` is created).  Returns the paths written, in figure order.

    ``xlim`` defaults to (0, last record time), i.e. the paper's 0-50 s on the paper's horizon.
    """
    _single(res)
    fmts = _formats(formats)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for number, draw in FIGURES.items():
        fig = Figure(figsize=figsize, layout="constrained")
        draw(res, fig.add_subplot(), xlim=xlim)
        for fmt in fmts:
            paths.append(_save(fig, out / f"{SPECS[number].name}.{fmt}", fmt, dpi))
    return paths


def _stats_text(stats: dict[str, Any]) -> str:
    def g(k: str) -> str:
        v = stats.get(k)
        return "—" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))

    T, tr = stats.get("t_final"), stats.get("transient")
    lines = [
        f"RMS $z_1$ on [0, {T:g}] s:  {g('rms_z1')}",
        f"RMS $z_1$ on [{tr:g}, {T:g}] s:  {g('rms_z1_late')}",
        f"max $|z_1|$ on [{tr:g}, {T:g}] s:  {g('max_abs_z1_late')}",
        rf"$\upsilon$ in [{g('v_min')}, {g('v_max')}]",
        rf"$\varphi(\upsilon)$ in [{g('phi_min')}, {g('phi_max')}]",
        rf"$\hat{{c}}$ in [{g('c_hat_min')}, {g('c_hat_max')}]",
        f"diverged: {'yes, at t = ' + g('t_diverged') + ' s' if stats.get('diverged') else 'no'}",
    ]
    return "\n".join(lines)


def plot_overview(res: Result, path: str | os.PathLike[str], stats: dict[str, Any] | None = None,
                  title: str | None = None, dpi: int = 120, xlim: tuple[float, float] | None = None) -> Path:
    """All seven figures in one image (4 x 2 panels; the eighth panel lists the statistics of
    :func:`jaxdsc.metrics.summary`, computed with transient = T/2 unless ``stats`` is given).

    The format follows the suffix of ``path`` (``.png``, ``.pdf``, ``.svg``, ...).  Returns the path.
    """
    _single(res)
    path = Path(path)
    fmt = _formats(path.suffix or "png")[0]
    if stats is None:
        T = float(np.asarray(res.t)[-1])
        stats = metrics.summary(res, transient=0.5 * T)
    fig = Figure(figsize=(13.0, 13.0), layout="constrained")
    axes = fig.subplots(4, 2).ravel()
    for (_, draw), ax in zip(FIGURES.items(), axes, strict=False):
        draw(res, ax, xlim=xlim)
    ax = axes[7]
    ax.axis("off")
    ax.text(0.02, 0.95, "Statistics (record grid, valid samples)\n\n" + _stats_text(stats), transform=ax.transAxes,
            ha="left", va="top", fontsize=10, family="monospace")
    if title:
        fig.suptitle(title, fontsize=12)
    path.parent.mkdir(parents=True, exist_ok=True)
    return _save(fig, path, fmt, dpi)


# ----------------------------------------------------------------------------------------------
# figures of studies: paper vs tuned (the tuner), envelopes / histograms / scatter (Monte Carlo)
# ----------------------------------------------------------------------------------------------

_DESIGN_STYLES = {"paper": {"color": "C0", "lw": 0.7}, "tuned": {"color": "C3", "lw": 0.7},
                  "baseline": {"color": "C2", "lw": 0.6, "ls": "--"}}


def plot_compare(runs: dict[str, Result], field: str, path: str | os.PathLike[str], title: str, ylabel: str,
                 v_limit: float | None = None) -> Path:
    """Two panels over time for one loop per design (``runs``: {label: Result}): the recorded
    ``field`` and its magnitude on a log axis (at most six decades), a dotted line where a loop
    diverged and, with ``v_limit``, the bound ±M.  Written atomically as PNG."""
    fig = Figure(figsize=(9.0, 6.0), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    mags = []
    for label, res in runs.items():
        t = np.asarray(res.t, float)
        y = np.where(np.asarray(res.valid, bool), np.asarray(getattr(res, field), float), np.nan)
        st = _DESIGN_STYLES.get(label, {"lw": 0.7})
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
    return _save(fig, Path(path), "png", 120)


def plot_envelopes(path: str | os.PathLike[str], fmt: str, t: np.ndarray, env: dict[str, dict[str, Any]],
                   source: str) -> Path:
    """One panel per design: the 5–95 % band and the median of z1 over time
    (``env``: {label: :func:`jaxdsc.stats.envelope` dict}; ``source`` says which samples)."""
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
    return _save(fig, Path(path), fmt, 120)


def plot_histograms(path: str | os.PathLike[str], fmt: str, metrics_by_design: dict[str, dict[str, np.ndarray]],
                    names: Sequence[str]) -> Path:
    """Histograms of the per-sample ``names`` metrics over the non-diverged samples of each
    design, and a panel with each design's divergence count and 95 % Wilson interval."""
    from .stats import wilson

    fig = Figure(figsize=(12.0, 6.5), layout="constrained")
    axes = fig.subplots(2, 3).ravel()
    for ax, m in zip(axes, names, strict=False):
        vals = {lab: np.asarray(d[m], np.float64)[~np.asarray(d["diverged"], bool)]
                for lab, d in metrics_by_design.items()}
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
    for lab, d in metrics_by_design.items():
        k, n = int(np.sum(d["diverged"])), int(np.size(d["diverged"]))
        lo, hi = wilson(k, n)
        lines.append(f"{lab}: {k}/{n}  [{lo:.3f}, {hi:.3f}]")
    ax.text(0.02, 0.95, "\n".join(lines), transform=ax.transAxes, va="top", family="monospace", fontsize=9)
    return _save(fig, Path(path), fmt, 120)


def plot_scatter(path: str | os.PathLike[str], fmt: str, cols: dict[str, np.ndarray],
                 metrics_by_design: dict[str, dict[str, np.ndarray]], sens: dict[str, dict[str, Any]]) -> Path:
    """Per design, rms_z1_late of each sample against its most influential parameter
    (``sens``: {label: :func:`jaxdsc.stats.sensitivity` dict}); diverged samples drawn at the top."""
    labels = list(metrics_by_design)
    fig = Figure(figsize=(5.0 * len(labels), 4.0), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(labels), squeeze=False).ravel())
    for i, (ax, lab) in enumerate(zip(axes, labels, strict=True)):
        most = sens[lab]["most_influential"]
        if most is None:
            ax.text(0.5, 0.5, "no parameter/metric variation", transform=ax.transAxes, ha="center")
            ax.set_title(lab)
            continue
        x = cols[most["param"]]
        d = metrics_by_design[lab]
        div = np.asarray(d["diverged"], bool)
        y = np.asarray(d[sens[lab]["metric"]], np.float64)
        ax.scatter(x[~div], y[~div], s=8, color=f"C{i}", alpha=0.7, label="non-diverged")
        if div.any():
            top = float(y[~div].max()) if (~div).any() else 1.0
            ax.scatter(x[div], np.full(int(div.sum()), top), marker="x", color="k", s=12,
                       label="diverged (drawn at top)")
        ax.set_xlabel(most["param"])
        ax.set_ylabel(sens[lab]["metric"])

        def f(v: float | None) -> str:
            return "n/a" if v is None else f"{v:+.2f}"

        ax.set_title(f"{lab}: Spearman {f(most['spearman'])}, Pearson {f(most['pearson'])}", fontsize=9)
        ax.legend(fontsize=8)
    return _save(fig, Path(path), fmt, 120)
