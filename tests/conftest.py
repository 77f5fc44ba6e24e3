"""Session-wide test settings.

One persistent XLA compilation cache per test run: a fresh temporary directory made by the
controlling pytest process, named in ``JAX_COMPILATION_CACHE_DIR`` before the xdist workers, the
notebook kernels and the CLI subprocesses start, so each of them finds the programs another one
already compiled (most of the suite's time is compiling the closed loop and its gradients, and
many tests build the same program).  It starts empty on every run and is removed at the end;
``JAXDSC_TEST_XLA_CACHE=off`` runs without it.
"""

from __future__ import annotations

import os
import shutil
import tempfile

_OWNED: list[str] = []


def pytest_configure(config) -> None:  # noqa: ANN001
    if hasattr(config, "workerinput") or os.environ.get("JAXDSC_TEST_XLA_CACHE") == "off":
        return  # an xdist worker inherits the controller's directory through the environment
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        path = tempfile.mkdtemp(prefix="jaxdsc-xla-cache-")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = path
        _OWNED.append(path)


def pytest_unconfigure(config) -> None:  # noqa: ANN001
    for path in _OWNED:
        shutil.rmtree(path, ignore_errors=True)
