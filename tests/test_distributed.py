"""Multi-process Monte Carlo (jax.distributed): two processes on this machine, talking over a
local coordinator, give exactly the single-process study (the worked example of docs/scaling.md)."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxdsc import montecarlo, presets

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--n", "10", "--chunk", "4", "--t-final", "0.1", "--seed", "7", "--keep-worst", "2", "--keep-random", "2"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_equal_one(tmp_path):
    out = tmp_path / "dist"
    port = _free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("XLA_FLAGS", None)
    cmd = [sys.executable, str(ROOT / "tuning" / "monte_carlo.py"), *ARGS, "--out", str(out), "-q", "--distributed",
           "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id"]
    procs = [subprocess.Popen(cmd + [str(i)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in (1, 0)]
    logs = [p.communicate(timeout=300)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), logs
    assert sorted(os.listdir(out)) and (out / "summary.json").exists()

    sc = presets.yue2017().with_config(t_final=0.1)
    ref = montecarlo.run(sc, {"paper": sc.gains}, montecarlo.default_uncertainty(), n=10, seed=7, chunk=4)
    got = np.load(out / "metrics_paper.npz")
    for k, v in ref.metrics["paper"].items():
        np.testing.assert_array_equal(got[k], np.asarray(v), err_msg=k)
    assert float(jnp.sum(got["rms_z1"])) > 0
