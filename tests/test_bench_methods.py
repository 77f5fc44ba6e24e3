"""benchmarks/bench_methods.py's headline arithmetic on hand-made cost-vs-time curves: S(d) from the
median curves, and a run read as if it had stopped at an earlier budget."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_methods as bm  # noqa: E402


def _run(curve: list[tuple[float, float]], budget: float = 100.0) -> dict:
    return {"budget": budget, "curve": [list(c) for c in curve]}


def test_speedup_and_cut():
    # CMA-ES ends at 1.0 after 80 s (median of 1.0, 1.0, 2.0 is 1.0); the gradient gets there at 20 s (median of 10, 20, 40)
    cma = [_run([(10, 5.0), (80, 1.0)]), _run([(10, 3.0), (60, 1.0)]), _run([(10, 4.0), (90, 2.0)])]
    grad = [_run([(10, 1.0)]), _run([(20, 0.9)]), _run([(5, 3.0), (40, 0.5)])]
    s, target = bm.speedup(grad, cma)
    assert target == 1.0 and s == pytest.approx(80 / 20)  # CMA-ES's times to 1.0: 80, 60, inf -> median 80
    # cut at 50 s: CMA-ES's finals 5, 3, 4 -> target 4; its times to 4: inf, 10, 10 -> 10; the gradient's: 10, 20, 5
    assert bm.speedup(bm.cut(grad, 50), bm.cut(cma, 50)) == (pytest.approx(10 / 10), 4.0)
    assert bm.final(bm.cut(grad, 30)[2]) == 3.0 and bm.final(grad[2]) == 0.5
    assert bm.speedup([_run([(10, 9.0)])], cma)[0] == 0.0  # never reached: S = 0
