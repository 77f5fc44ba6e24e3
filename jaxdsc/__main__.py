"""Command line: ``python -m jaxdsc reproduce --out DIR`` re-creates the paper's Figures 1-7.

Run ``python -m jaxdsc --help`` or ``python -m jaxdsc reproduce --help`` for the options.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ._cli import nonneg_float as _nonneg_float
from ._cli import positive_float as _positive_float
from ._io import atomic_write_text, dumps

PROG = "python -m jaxdsc"


def _formats(text: str) -> list[str]:
    from matplotlib.figure import Figure

    supported = Figure().canvas.get_supported_filetypes()
    out = []
    for f in text.split(","):
        f = f.strip().lower().lstrip(".")
        if not f:
            continue
        if f not in supported:
            raise argparse.ArgumentTypeError(f"unsupported format {f!r}; choose from {', '.join(sorted(supported))}")
        if f not in out:
            out.append(f)
    if not out:
        raise argparse.ArgumentTypeError("give at least one format, e.g. png or png,pdf")
    return out


def build_parser() -> argparse.ArgumentParser:
    from .presets import DEFAULT_DT

    parser = argparse.ArgumentParser(
        prog=PROG,
        description="jaxdsc: simulator of the adaptive fuzzy dynamic-surface controller of Yue et al. (2017).",
        epilog=f"Example: {PROG} reproduce --out results/  (see '{PROG} reproduce --help')",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    sub.required = True
    rep = sub.add_parser(
        "reproduce",
        help="run the paper's example (preset yue2017) and write Figures 1-7 and statistics",
        description=(
            "Run the paper's simulation example (preset 'yue2017': eq. (74)-(75) with the c-hat "
            "projection of S-8) and write into OUT: the seven figures fig1_tracking ... fig7_phi "
            "(with the paper's axis limits; data outside them are noted in the figure), overview.<fmt> "
            "(all panels), stats.md (Markdown table: RMS z1 on [0, T] and [transient, T], max |z1| on "
            "[transient, T], extremes of v, phi(v) and c-hat) and stats.json (the same numbers plus the "
            "run settings).  Statistics are taken on the 10 ms record grid over valid (non-diverged) "
            "samples.  Every file is written atomically (temporary file + rename)."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    rep.add_argument("--out", required=True, type=Path, metavar="DIR",
                     help="output directory (created if missing; existing files of the same names are replaced)")
    rep.add_argument("--dt", type=_positive_float, default=DEFAULT_DT, metavar="DT",
                     help="RK4 integration step in seconds (must divide the 0.01 s record spacing)")
    rep.add_argument("--t-final", type=_positive_float, default=50.0, metavar="T",
                     help="simulated horizon in seconds (a multiple of 0.01 s); the paper uses 50")
    rep.add_argument("--transient", type=_nonneg_float, default=None, metavar="S",
                     help="start of the 'after the transient' statistics window in seconds (default: T/2, "
                          "i.e. 25 s for the paper's 50 s)")
    rep.add_argument("--literal", action="store_true",
                     help="the literal printed design without the c-hat projection (it diverges, S-8; the "
                          "figures then mark the divergence time)")
    rep.add_argument("--formats", type=_formats, default=["png"], metavar="FMT[,FMT...]",
                     help="comma-separated figure formats, e.g. png,pdf (any Matplotlib format: png, pdf, svg, ...)")
    rep.add_argument("--dpi", type=int, default=150, help="resolution of raster figures")
    rep.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    rep.set_defaults(func=cmd_reproduce)
    return parser




def cmd_reproduce(args: argparse.Namespace) -> int:
    import jax

    from . import __version__, metrics, plotting, presets
    from .sim import rollout

    def say(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    out: Path = args.out
    if out.exists() and not out.is_dir():
        print(f"{PROG} reproduce: error: --out {out} exists and is not a directory", file=sys.stderr)
        return 2
    transient = 0.5 * args.t_final if args.transient is None else args.transient
    if transient > args.t_final:
        print(f"{PROG} reproduce: error: --transient {transient:g} is beyond --t-final {args.t_final:g}",
              file=sys.stderr)
        return 2
    name = "yue2017-literal" if args.literal else "yue2017"
    try:
        sc = presets.yue2017(literal=args.literal, dt=args.dt, t_final=args.t_final)
        if args.transient is not None:  # (None already means T/2; leaving it keeps the jit cache warm)
            sc = sc.with_config(transient=transient)
    except ValueError as e:
        print(f"{PROG} reproduce: error: {e}", file=sys.stderr)
        return 2
    say(f"running preset {name}: dt = {args.dt:g} s, t_final = {args.t_final:g} s "
        f"({sc.config.steps} RK4 steps) ...")
    t_start = time.perf_counter()
    try:
        res = rollout(sc)
        res = jax.tree.map(np.asarray, res)  # blocks until done
    except ValueError as e:
        print(f"{PROG} reproduce: error: {e}", file=sys.stderr)
        return 2
    wall = time.perf_counter() - t_start
    say(f"  simulated in {wall:.1f} s (including compilation)")

    stats = metrics.summary(res, transient=transient)
    out.mkdir(parents=True, exist_ok=True)
    written = plotting.plot_figures(res, out, formats=args.formats, dpi=args.dpi)
    title = f"jaxdsc {name}: dt = {args.dt:g} s, T = {args.t_final:g} s"
    for fmt in args.formats:
        written.append(plotting.plot_overview(res, out / f"overview.{fmt}", stats=stats, title=title))

    settings = {
        "preset": name, "dt": args.dt, "t_final": args.t_final, "record_dt": sc.config.record_dt,
        "transient": transient, "projection": sc.config.projection, "jaxdsc": __version__, "jax": jax.__version__,
        "dtype": str(res.t.dtype), "wall_s": round(wall, 3),
    }
    md = [
        f"# jaxdsc reproduce: preset `{name}`",
        "",
        f"dt = {args.dt:g} s, t_final = {args.t_final:g} s, record grid {sc.config.record_dt:g} s, "
        f"transient = {transient:g} s.  Statistics on the record grid, over valid (non-diverged) samples.",
        "",
        metrics.format_table(stats),
    ]
    written.append(atomic_write_text(out / "stats.md", "\n".join(md)))
    doc = {"settings": settings, "stats": stats, "files": [p.name for p in written] + ["stats.json"]}
    written.append(atomic_write_text(out / "stats.json",
                                     dumps(doc, indent=2) + "\n"))
    say(metrics.format_table(stats))
    for p in written:
        say(f"  wrote {p}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status (argparse errors exit with status 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
