"""benchmarks/_hlo.py counts the kernels of a scan's step and reads XLA:GPU's thunk sequences; bench_kernels.py
and bench_gpu.py run end to end on the CPU with tiny sizes (slow: they compile the closed loop and its gradient);
bench_gpu_compile.py refuses clearly without jax's CUDA plugin."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

from _hlo import kernels_run, step_kernels, step_thunks, thunk_loops  # noqa: E402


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


# The shape of XLA:GPU's thunk sequence dump (jaxlib 0.10.2, trimmed): the labels of a loop are not indented
# under it, their thunks are.
THUNKS = """000: kCommandBuffer [source       | next=002 (1)]
    001: kCustomKernel [source | sink] loop_broadcast_fusion grid: [2, 1, 1]
002: kWhile         [prev=000 (1) | next=008 (1)]
condition:
    003: kCustomKernel [source | sink] loop_compare_fusion grid: [1, 1, 1]
  body:
    000: kCommandBuffer [source | sink]
        004: kCopy         [source       | next=005 (2)] kCopy
        005: kCustomKernel [prev=004 (2) | next=006 (1)] loop_add_exponential_fusion grid: [14, 1, 1]
        006: kCustomKernel [prev=005 (1) | sink        ] loop_add_fusion grid: [1, 1, 1]
        007: kCopy         [prev=006 (2) | sink        ] kCopy
008: kCopy          [prev=002 (1) | sink        ] kCopy
"""


def test_thunk_loops_reads_the_step_of_a_thunk_sequence():
    """The body's work thunks are counted (not the condition's, not what follows the loop); a body that is one
    command buffer and a loop that is not inside one are told apart; nesting is seen."""
    step = {"kernels": 4, "launches": 1, "body_graph": True, "loop_graph": False, "inner": False}
    assert thunk_loops(THUNKS) == [step] and step_thunks(THUNKS) == step
    # the body launched thunk by thunk, the loop inside a command buffer, a loop nested in it
    nested = """000: kCommandBuffer [source | sink]
    001: kWhile [source | sink]
    condition:
        002: kCustomKernel [source | sink] c
      body:
        003: kCustomKernel [source | next=004 (1)] a
        004: kWhile [prev=003 (1) | sink]
        condition:
            005: kCustomKernel [source | sink] c
          body:
            006: kCustomKernel [source | sink] b
            007: kCopy [source | sink] kCopy
"""
    outer, inner = thunk_loops(nested)
    assert outer == {"kernels": 4, "launches": 2, "body_graph": False, "loop_graph": True, "inner": True}  # a, c, b, copy
    assert inner == {"kernels": 2, "launches": 2, "body_graph": False, "loop_graph": True, "inner": False}
    assert step_thunks(nested) == inner
    assert thunk_loops("000: kKernel [source | sink] f") == []
    with pytest.raises(ValueError, match="one innermost while loop"):
        step_thunks("000: kKernel [source | sink] f")
    with pytest.raises(ValueError, match="without a body"):  # a format the parser does not know
        thunk_loops("000: kWhile [source | sink]\ncondition:\n    001: kKernel [source | sink] c\n")


CUDA_PLUGIN = (importlib.util.find_spec("jax_plugins") is not None
               and importlib.util.find_spec("jax_plugins.xla_cuda12") is not None)


@pytest.mark.skipif(CUDA_PLUGIN, reason="jax's CUDA plugin is installed")
def test_bench_gpu_compile_refuses_without_the_cuda_plugin():
    """Without jax's CUDA plugin there is no H100 target: a clear SystemExit with the install command."""
    import bench_gpu_compile

    with pytest.raises(SystemExit, match=r"CUDA plugin \(pip install -e \"\.\[cuda\]\""):
        bench_gpu_compile.h100()


def test_bench_gpu_compile_report_renders_its_document():
    """The table of the document the script writes: before → now, launches, both command-buffer readings, the
    thunk count where it differs from the HLO's, the gradients."""
    import bench_gpu_compile

    fwd = {"b": 256, "kernels": 122, "ops": {"fusion": 120}, "compile_s": 4.0}
    gpu = fwd | {"kernels": 16, "thunk_kernels": 16, "launches": 1, "body_graph": True, "loop_graph": False,
                 "loop_graph_with_while": True, "compile_s": 11.0}
    grad = [{"what": "tuning gradient", "b": 8, "kernels_per_step": 527.0}]
    doc = {"rev": "abc1234", "horizon": 0.5, "now": {"cpu": [fwd], "h100": [gpu]},
           "before": {"cpu": [fwd | {"kernels": 133}], "h100": [gpu | {"kernels": 38}]},
           "grad": {"cpu": grad, "h100": [grad[0] | {"kernels_per_step": 108.0}]}}
    text = bench_gpu_compile.report(doc)
    assert "| 256 | 133 → 122 | 38 → 16 | 1 | yes | no (yes) | 4.0 / 11.0 |" in text
    doc["now"]["h100"][0]["thunk_kernels"] = 17
    assert "| 38 → 16 (thunks 17) | 1 |" in bench_gpu_compile.report(doc)
    assert "| tuning gradient | 8 | 527 | 108 |" in text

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


@pytest.mark.parametrize("script,flag", [("bench_gpu_compile", "--b"), ("bench_kernels", "--b"),
                                         ("bench_grad_step", "--b"), ("bench_workers", "--b"), ("bench_gpu", "--n")])
@pytest.mark.parametrize("bad", ["x", "256,,y", "0", ""])
def test_batch_sizes_are_refused_with_a_message(script, flag, bad, capsys):
    """A batch-size list that is not integers >= 1 is an argparse error naming the flag, before jax starts."""
    mod = importlib.import_module(script)
    with pytest.raises(SystemExit) as e:
        mod.main([flag, bad])
    assert e.value.code == 2 and f"{flag}: takes integers >= 1" in capsys.readouterr().err
