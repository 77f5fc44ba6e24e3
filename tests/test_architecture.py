"""Imports go only downwards through the layers of docs/architecture.md (pure Python: reads the source)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = {
    0: ("_pytree", "_ops", "_checks", "_io", "_cli"),
    1: ("fuzzy", "hysteresis", "delay", "plants", "reference", "observer", "controller", "backstepping", "pid",
        "controllers"),
    2: ("scenario", "presets"),
    3: ("adjoint", "sim", "openloop"),
    4: ("tune", "montecarlo", "metrics", "stats", "plotting", "runs"),
    5: ("__main__",),
}
LAYER = {m: k for k, ms in LAYERS.items() for m in ms}
MODULES = sorted(p.stem for p in (ROOT / "jaxdsc").glob("*.py") if p.stem != "__init__")


def _imports(path: Path) -> set[str]:
    """The jaxdsc modules ``path`` imports anywhere (function-local too), except under TYPE_CHECKING."""
    tree = ast.parse(path.read_text())
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip |= {id(n) for b in node.body for n in ast.walk(b)}
    out: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip or not isinstance(node, ast.ImportFrom):
            continue
        mod = node.module or ""
        if node.level == 1:
            out |= {a.name for a in node.names} if not mod else {mod.split(".")[0]}
        elif mod == "jaxdsc" or mod.startswith("jaxdsc."):
            out |= {a.name for a in node.names} if mod == "jaxdsc" else {mod.split(".")[1]}
    return out & set(LAYER)


def test_every_module_has_a_layer() -> None:
    assert set(MODULES) == set(LAYER), sorted(set(MODULES) ^ set(LAYER))


@pytest.mark.parametrize("name", MODULES)
def test_imports_go_down(name: str) -> None:
    up = sorted(m for m in _imports(ROOT / "jaxdsc" / f"{name}.py") if LAYER[m] > LAYER[name])
    assert not up, f"jaxdsc/{name}.py (layer {LAYER[name]}) imports from higher layers: {up}"


def test_commands_use_only_the_library() -> None:
    """The commands in tuning/ import jaxdsc, never each other or the benchmarks."""
    for path in (ROOT / "tuning").glob("*.py"):
        tree = ast.parse(path.read_text())
        names = {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        names |= {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        assert not names & {"optimize_gains", "monte_carlo", "benchmarks", "_results"}, path.name
