"""The gradient benchmark's bookkeeping: micro-batched forward-mode rows are the sum of their parts,
only parts from one CPU model combine, and an interrupted run resumes at the missing parts."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture()
def bg(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    spec = importlib.util.spec_from_file_location("bench_grad_under_test", BENCH / "bench_grad.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    monkeypatch.setattr(mod, "RUNS", tmp_path / "runs.jsonl")
    return mod


def _row(what: str, b: int, wall: float, offset: int = 0, cpu: str = "CPU A", part_of: int | None = None,
         date: str = "2026-12-16") -> dict:
    r = {"what": what, "b": b, "horizon": 50.0, "mb": None, "levels": 3, "scheme": "tape", "chunk": 500,
         "compile_s": 10.0 + offset / 256, "temp_gb": 0.25 + offset / 1e4, "steps": 200000, "wall_s": wall,
         "peak_rss_mb": 1000.0 + offset, "date": date, "offset": offset, "cpu": cpu}
    if part_of:
        r["part_of"] = part_of
    return r


def test_parts_sum_to_one_row_only_when_complete(bg):
    parts = [_row("jvp", 256, 100.0), _row("jvp", 256, 110.0, 256, part_of=1024),
             _row("jvp", 256, 120.0, 512, part_of=1024)]
    rows, notes = bg._jvp_aggregates(parts)
    assert rows == [] and len(notes) == 1 and "3 of 4 parts" in notes[0]
    rows, notes = bg._jvp_aggregates(parts + [_row("jvp", 256, 130.0, 768, part_of=1024)])
    assert notes == [] and len(rows) == 1
    r = rows[0]
    assert (r["b"], r["mb"], r["parts"]) == (1024, 256, 4)
    assert r["wall_s"] == pytest.approx(460.0)
    assert r["temp_gb"] == pytest.approx(0.25 + 768 / 1e4) and r["peak_rss_mb"] == pytest.approx(1768.0)
    assert r["compile_s"] == pytest.approx(10.0 + 1.5)


def test_parts_from_another_cpu_do_not_combine(bg):
    parts = [_row("jvp", 256, 100.0), _row("jvp", 256, 110.0, 256, part_of=512, cpu="CPU B")]
    rows, notes = bg._jvp_aggregates(parts)
    assert rows == [] and "1 of 2 parts" in notes[0]


def test_ratio_uses_the_forward_pass_of_the_same_cpu(bg):
    fwd = [_row("forward", 256, 10.0, cpu="CPU A"), _row("forward", 256, 20.0, cpu="CPU B"),
           _row("forward", 1024, 40.0, cpu="CPU A")]
    assert bg._forward_for(_row("jvp", 256, 1.0, cpu="CPU B"), fwd)["wall_s"] == 20.0
    assert bg._forward_for(_row("jvp", 256, 1.0, cpu="CPU A"), fwd)["wall_s"] == 10.0
    assert bg._forward_for(_row("jvp", 256, 1.0, cpu="CPU C"), fwd) is None
    legacy = {k: v for k, v in _row("reverse", 1024, 1.0, date="2026-12-14").items() if k != "cpu"}
    assert bg._forward_for(legacy, fwd + [{**legacy, "what": "forward", "wall_s": 5.0}])["wall_s"] == 5.0


def test_resume_runs_only_the_missing_parts(bg, monkeypatch):
    sys.modules.pop("_results", None)
    import _results

    monkeypatch.setattr(_results, "cpu_model", lambda: "CPU A")
    done = [_row("jvp", 256, 100.0), _row("jvp", 256, 110.0, 512, part_of=1024),
            _row("jvp", 256, 1.0, 256, cpu="CPU B", part_of=1024)]
    bg.RUNS.write_text("\n".join(json.dumps(r) for r in done) + "\n")
    spawned = []
    monkeypatch.setattr(bg, "spawn", lambda *a, **k: spawned.append((a, k)))
    bg._jvp_parts(1024, 50.0, 256, 3)
    assert [k["offset"] for _, k in spawned] == [256, 768]
    assert all(k["part_of"] == 1024 and a[:3] == ("jvp", 256, 50.0) for a, k in spawned)
    with pytest.raises(SystemExit, match="must divide"):
        bg._jvp_parts(1000, 50.0, 256, 3)
