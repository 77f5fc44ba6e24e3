"""benchmarks/_hlo.py counts the kernels of a scan's step; bench_kernels.py and bench_gpu.py run end to end
on the CPU with tiny sizes (slow: they compile the closed loop and its gradient)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

from _hlo import kernels_run, step_kernels  # noqa: E402


def test_step_kernels_counts_the_innermost_body():
    """A scan of scans: the inner body's work is counted, bookkeeping is not."""
    def inner(c, _):
        return jnp.sin(c) * 2.0 + jnp.cumsum(c), None

    def outer(c, _):
        return jax.lax.scan(inner, c, None, length=7)[0] ** 2, None

    f = jax.jit(lambda x: jax.lax.scan(outer, x, None, length=3)[0])
    k = step_kernels(f.lower(jnp.ones(64)).compile().as_text())
    assert k["while_loops"] == 2 and k["kernels"] >= 1
    assert not {"parameter", "get-tuple-element", "tuple", "constant"} & set(k["ops"])
    with pytest.raises(ValueError, match="no while loop"):
        step_kernels(jax.jit(jnp.sin).lower(jnp.ones(3)).compile().as_text())


def test_kernels_run_counts_each_body_by_its_trips():
    """Ten more steps of the inner loop execute ten more of its bodies; three more outer steps, three
    more outer bodies with their inner loops."""
    def prog(n_in, n_out):
        def inner(c, _):
            return jnp.sin(c) * 2.0 + jnp.cumsum(c), None

        def outer(c, _):
            return jax.lax.scan(inner, c, None, length=n_in)[0] ** 2, None

        f = jax.jit(lambda x: jax.lax.scan(outer, x, None, length=n_out)[0])
        return f.lower(jnp.ones(64)).compile().as_text()

    k_in = step_kernels(prog(7, 3))["kernels"]
    assert kernels_run(prog(17, 3)) - kernels_run(prog(7, 3)) == 3 * 10 * k_in
    assert kernels_run(prog(7, 9)) - kernels_run(prog(7, 6)) == kernels_run(prog(7, 6)) - kernels_run(prog(7, 3)) > 0


@pytest.mark.slow
def test_bench_scripts_run_tiny_on_cpu(tmp_path):
    import bench_gpu
    import bench_kernels

    import jaxdsc

    (rows,) = bench_kernels.measure([jaxdsc], [4], 0.02, 1, 1)
    assert rows[0]["kernels"] > 10 and rows[0]["flops"] > 0 and rows[0]["ns_per_loop_step"] > 0
    # beside a git revision, in one process (the revision imported under another name)
    assert bench_kernels.main(["--b", "4", "--horizon", "0.02", "--reps", "1", "--rounds", "1", "--rev", "HEAD"]) == 0
    import bench_grad_step

    (now,) = bench_grad_step.measure([jaxdsc], "d10", [2], 0.02, 1e-3, 1, 1)
    assert now[0]["grad_kernels"] > now[0]["fwd_kernels"] > 10 and now[0]["grad_s"] > 0 and now[0]["grad_temp_mb"] > 0
    assert bench_grad_step.main(["--rev", "HEAD", "--b", "2", "--rung", "d10", "--horizon", "0.02", "--dt", "1e-3",
                                 "--reps", "1", "--rounds", "1"]) == 0
    assert bench_gpu.main(["--n", "4,8", "--t-final", "0.05", "--chunk", "4", "--grad-b", "2", "--grad-t", "0.02",
                           "--probe", "0.02", "--kernels-b", "4", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "bench_gpu.json").read_text())
    assert [r["n"] for r in doc["forward"]] == [4, 8] and all(r["diverged"] == 0 for r in doc["forward"])
    assert doc["gradient"]["b"] == 2 and doc["kernels"]["kernels"] == rows[0]["kernels"]
