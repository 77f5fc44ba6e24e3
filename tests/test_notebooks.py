"""Execute every notebook in notebooks/ in quick mode (issue #5).

Each notebook reads ``JAXDSC_QUICK=1`` in its parameter cell and shrinks its horizons, batch sizes and
iteration counts.  What is left is mostly XLA compilation (a gradient of the closed loop takes 20-50 s to
compile, whatever the horizon), so the kernels get XLA flags for cheaper code generation (``FAST_COMPILE``)
and the notebooks run two at a time, each in its own kernel (``JAXDSC_NB_WORKERS`` overrides the number).
The kernel is ``python3`` from the interpreter running pytest, the working directory is ``notebooks/``, and
files the notebooks write go to ``JAXDSC_OUT`` (a pytest temporary directory), never into the repository.
"""

from __future__ import annotations

import asyncio
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

ROOT = Path(__file__).resolve().parents[1]
NB_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))
EXPECTED = ("00_reproduce_yue2017.ipynb", "01_tune_gains.ipynb", "02_monte_carlo.ipynb", "03_custom_plant.ipynb",
            "04_controllers.ipynb")
CELL_TIMEOUT = 600  # seconds per cell: generous, a cold gradient compile on a busy 2-core machine takes ~1 min
WORKERS = int(os.environ.get("JAXDSC_NB_WORKERS") or max(1, min(2, os.cpu_count() or 1)))
# Quick mode runs tiny horizons, so compile time is nearly all the cost: ask XLA for cheaper code generation
# (about halves the compile time of a gradient; the numbers are the same up to rounding).  Set
# JAXDSC_NB_XLA_FLAGS="" to run the notebooks with XLA's defaults.
FAST_COMPILE = os.environ.get("JAXDSC_NB_XLA_FLAGS",
                              "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true")
SKIP_DIRS = {"__pycache__", ".ipynb_checkpoints"}


def _repo_files() -> dict[str, float]:
    """path -> mtime of the files a notebook could write by mistake: under notebooks/ (its working
    directory) and docs/ (which it reads), and at the top level of the repository.  Source folders are
    left out because people may be editing them while the tests run."""
    out = {}
    for p in ROOT.iterdir():
        if p.is_file():
            out[p.name] = p.stat().st_mtime
    for top in (NB_DIR, ROOT / "docs"):
        for dirpath, dirnames, filenames in os.walk(top):
            dirnames[:] = [d for d in dirnames if d not in SKIP_DIRS]
            for f in filenames:
                q = os.path.join(dirpath, f)
                out[os.path.relpath(q, ROOT)] = os.stat(q).st_mtime
    return out


def _kernel_manager(kernels: Path) -> Any:
    """A manager for kernel 'python3' running ipykernel in *this* interpreter, whatever kernelspecs are
    installed on the machine."""
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import AsyncKernelManager

    ksm = KernelSpecManager(kernel_dirs=[str(kernels)], ensure_native_kernel=False)
    return AsyncKernelManager(kernel_name="python3", kernel_spec_manager=ksm)


def _execute_all(tmp: Path) -> dict[str, dict[str, Any]]:
    kernels = tmp / "kernels"
    (kernels / "python3").mkdir(parents=True)
    spec = {"argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
            "display_name": "Python 3 (pytest)", "language": "python"}
    (kernels / "python3" / "kernel.json").write_text(json.dumps(spec))
    env = dict(os.environ)
    env.update({
        "JAXDSC_QUICK": "1",
        "MPLBACKEND": "module://matplotlib_inline.backend_inline",
        "XLA_FLAGS": " ".join(filter(None, [os.environ.get("XLA_FLAGS"), FAST_COMPILE])),
        # the kernel runs in notebooks/: keep the package importable from a plain source checkout too
        "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]),
    })
    results: dict[str, dict[str, Any]] = {}

    async def run(path: Path, sem: asyncio.Semaphore) -> None:
        async with sem:
            out = tmp / path.stem
            out.mkdir()
            nb = nbformat.read(path, as_version=4)
            km = _kernel_manager(kernels)
            client = nbclient.NotebookClient(nb, km=km, kernel_name="python3", timeout=CELL_TIMEOUT,
                                             resources={"metadata": {"path": str(NB_DIR)}})
            t0 = time.perf_counter()
            error = None
            try:
                await client.async_execute(env={**env, "JAXDSC_OUT": str(out)})
            except Exception as e:  # noqa: BLE001 - reported by the per-notebook test
                error = e
            finally:  # the client leaves a kernel it did not create running: stop it
                if client.kc is not None:
                    client.kc.stop_channels()
                if km.has_kernel:
                    await km.shutdown_kernel(now=True)
            results[path.name] = {"nb": nb, "wall_s": time.perf_counter() - t0, "error": error, "out": out}

    async def main() -> None:
        sem = asyncio.Semaphore(WORKERS)
        # longest first, so that the pool finishes together (alone on 2 cores, 2026-12-24: 04 59 s, 03 51 s,
        # 01 38 s, 00 16 s, 02 14 s; in this order 89 s in all, against 114 s with 04 last)
        longest = ("04_controllers.ipynb", "03_custom_plant.ipynb", "01_tune_gains.ipynb")
        order = sorted(NOTEBOOKS, key=lambda p: (longest.index(p.name) if p.name in longest else len(longest), p.name))
        await asyncio.gather(*(run(p, sem) for p in order))

    asyncio.run(main())
    return results


@pytest.fixture(scope="module")
def executed(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    before = _repo_files()
    t0 = time.perf_counter()
    results = _execute_all(tmp_path_factory.mktemp("notebooks"))
    wall = time.perf_counter() - t0
    after = _repo_files()
    times = ", ".join(f"{k}: {v['wall_s']:.0f} s" for k, v in sorted(results.items()))
    print(f"\nnotebooks in quick mode, {WORKERS} at a time: {wall:.0f} s in all ({times})")
    return {"results": results, "changed": sorted(k for k in after if before.get(k) != after[k])}


def test_there_are_the_four_notebooks() -> None:
    names = {p.name for p in NOTEBOOKS}
    assert set(EXPECTED) <= names, sorted(set(EXPECTED) - names)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_committed_clean(path: Path) -> None:
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert nb.cells and nb.cells[0].cell_type == "markdown", "a notebook must open with a Markdown cell"
    code = [c for c in nb.cells if c.cell_type == "code"]
    for c in code:
        assert not c.get("outputs") and c.get("execution_count") is None, "commit notebooks without outputs"
    assert "JAXDSC_QUICK" in code[0].source, "the first code cell is the parameter cell and reads JAXDSC_QUICK"


@pytest.mark.parametrize("name", [p.name for p in NOTEBOOKS], ids=lambda n: n.removesuffix(".ipynb"))
def test_notebook_runs_in_quick_mode(name: str, executed: dict[str, Any],
                                     record_property: pytest.RecordProperty) -> None:
    r = executed["results"][name]
    record_property("wall_s", round(r["wall_s"], 1))
    if r["error"] is not None:
        raise r["error"]
    errors = [o for c in r["nb"].cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    assert any(c.outputs for c in r["nb"].cells if c.cell_type == "code")


def test_notebooks_write_nothing_into_the_repository(executed: dict[str, Any]) -> None:
    assert not executed["changed"], f"the notebooks wrote into the repository: {executed['changed']}"
