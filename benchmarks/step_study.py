"""Step-size study of S-9: run the default preset over 50 s at dt, dt/2, ... and report the
statistics whose change under halving must stay below 0.5 % (RMS z_1) and 1 % of the range
(extremes of v and φ).  Writes docs/step_study.md.  ~2 min on a 2-core CPU.

    python benchmarks/step_study.py
"""

from __future__ import annotations

import datetime
import platform
import sys
import time
from pathlib import Path

import jax

import jaxdsc
from jaxdsc import metrics
from jaxdsc._io import atomic_write_text

DTS = (1e-3, 5e-4, 2.5e-4, 1.25e-4)


def main() -> None:
    rows = []
    for dt in DTS:
        t0 = time.perf_counter()
        r = jaxdsc.rollout(jaxdsc.presets.yue2017(dt=dt))
        s = metrics.summary(r, transient=25.0)
        s["wall_s"] = time.perf_counter() - t0
        s["dt"] = dt
        rows.append(s)
        print(f"dt={dt:g}: rms={s['rms_z1']:.6f} rms_late={s['rms_z1_late']:.6f} v=[{s['v_min']:.3f},{s['v_max']:.3f}] "
              f"phi=[{s['phi_min']:.3f},{s['phi_max']:.3f}] ({s['wall_s']:.1f} s)", flush=True)
    lines = [
        "# Step-size study (S-9)",
        "",
        f"Default preset `yue2017`, 50 s, RK4, record grid 10 ms. {datetime.date.today()}, "
        f"{platform.processor() or platform.machine()}, Python {sys.version.split()[0]}, jax {jax.__version__}, "
        f"{jax.config.jax_enable_x64 and 'float64' or 'float32'}.",
        "",
        "| dt (s) | RMS z1 [0,50] | RMS z1 [25,50] | max abs z1 [25,50] | min v | max v | min phi | max phi |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in rows:
        lines.append(
            f"| {s['dt']:g} | {s['rms_z1']:.6f} | {s['rms_z1_late']:.6f} | {s['max_abs_z1_late']:.5f} | "
            f"{s['v_min']:.3f} | {s['v_max']:.3f} | {s['phi_min']:.3f} | {s['phi_max']:.3f} |"
        )
    lines += ["", "Change when dt is halved (criterion: RMS < 0.5 %, extremes < 1 % of the range):", "",
              "| dt -> dt/2 | RMS z1 [0,50] | RMS z1 [25,50] | min v | max v | min phi | max phi | passes |",
              "|---|---|---|---|---|---|---|---|"]
    for a, b in zip(rows, rows[1:], strict=False):
        rv = b["v_max"] - b["v_min"]
        rp = b["phi_max"] - b["phi_min"]
        ch = {
            "rms": abs(a["rms_z1"] - b["rms_z1"]) / b["rms_z1"],
            "rms_late": abs(a["rms_z1_late"] - b["rms_z1_late"]) / b["rms_z1_late"],
            "vmin": abs(a["v_min"] - b["v_min"]) / rv,
            "vmax": abs(a["v_max"] - b["v_max"]) / rv,
            "pmin": abs(a["phi_min"] - b["phi_min"]) / rp,
            "pmax": abs(a["phi_max"] - b["phi_max"]) / rp,
        }
        ok = ch["rms"] < 5e-3 and ch["rms_late"] < 5e-3 and max(ch["vmin"], ch["vmax"], ch["pmin"], ch["pmax"]) < 1e-2
        lines.append(
            f"| {a['dt']:g} -> {b['dt']:g} | {100 * ch['rms']:.2f} % | {100 * ch['rms_late']:.2f} % | "
            f"{100 * ch['vmin']:.2f} % | {100 * ch['vmax']:.2f} % | {100 * ch['pmin']:.2f} % | {100 * ch['pmax']:.2f} % | "
            f"{'yes' if ok else 'no'} |"
        )
    lines += ["", "Wall time per run (s, includes compile): " + ", ".join(f"{s['dt']:g}: {s['wall_s']:.1f}" for s in rows), ""]
    out = Path(__file__).resolve().parents[1] / "docs" / "step_study.md"
    out.parent.mkdir(exist_ok=True)
    atomic_write_text(out, "\n".join(lines))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
