"""Baselines a user would write instead of jaxdsc (issue #5, benchmark items 1 and 2).

1. "What a researcher writes instead": the yue2017 closed loop ported to NumPy (benchmarks/numpy_baseline.py,
   same equations, same RK4 / ring buffer / interpolation / backlash / projection), (a) a per-trajectory loop
   in Python floats and (b) NumPy vectorised over the batch.  First the port is checked against
   ``jaxdsc.rollout_batch`` in float64 (nominal + 2 perturbed plants), then jaxdsc (``sim.simulate`` /
   ``sim.simulate_batch``, nothing recorded, float32 and float64) and both NumPy flavours (float64, nothing
   recorded) are timed side by side for each batch size B.  Rates are trajectory-steps per second (B × RK4
   steps / wall); jaxdsc's compile time is excluded and reported.
2. "An established DDE solver": JiTCDDE (C code, adaptive Bogacki–Shampine, Hermite history) on the OPEN-LOOP
   plant (74) driven by φ(t) = 1 + sin t + 0.5 sin(3.1 t) (benchmarks/dde_baseline.py) against
   ``jaxdsc.openloop.simulate_open_loop`` on the same problem: accuracy over 20 s against JiTCDDE at a tight
   tolerance, speed for one trajectory and for N perturbed trajectories (JiTCDDE: a loop reusing one compiled
   module with control parameters; jaxdsc: ``jax.vmap``).

Each precision runs in its own subprocess (float64 needs ``jax_enable_x64`` from the start).

    python benchmarks/bench_baselines.py            # full default sizes (~10 min on the 2-core machine)
    python benchmarks/bench_baselines.py --quick    # ~1 min smoke run; prints only (add --write to write)

Needs the ``bench`` extra (``pip install -e ".[bench]"``: jitcdde, a C compiler) for item 2; without jitcdde
item 2 is reported as skipped.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _results import machine, timed, write_section  # noqa: E402, I001


def _floats(s: str) -> list[float]:
    return [float(x) for x in s.split(",") if x.strip()]


def _ints(s: str) -> list[int]:
    return [int(float(x)) for x in s.split(",") if x.strip()]


def _log(*a: Any) -> None:
    print(*a, file=sys.stderr, flush=True)


def _cpu() -> float:
    """CPU seconds used by this process so far (all threads, user + system)."""
    t = os.times()
    return t.user + t.system


class _Clock:
    """Wall and CPU time of a block: ``util`` = CPU s / wall s (≈ number of cores kept busy)."""

    def __enter__(self) -> _Clock:
        self.w0, self.c0 = time.perf_counter(), _cpu()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.wall = time.perf_counter() - self.w0
        self.util = (_cpu() - self.c0) / max(self.wall, 1e-9)


# ----------------------------------------------------------------------------------------------
# item 1: closed loop, NumPy port vs jaxdsc
# ----------------------------------------------------------------------------------------------


def _closed_batch(B: int, t_final: float, seed: int = 0) -> Any:
    """Nominal preset (B = 1) or B perturbed plants (Monte Carlo default uncertainty), validated."""
    import jax
    import numpy as np

    import jaxdsc
    from jaxdsc import montecarlo, scenario

    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=t_final))
    if B == 1:
        scenario.validate(sc)
        return sc
    batch = montecarlo.sample(sc, montecarlo.default_uncertainty(), np.arange(B), seed=seed)
    jax.block_until_ready(batch)
    scenario.validate(batch, (B,))
    return batch


def _verify_batch(t_final: float, n_perturbed: int) -> Any:
    import jax
    import numpy as np

    import jaxdsc
    from jaxdsc import montecarlo, scenario

    sc = scenario.as_float(jaxdsc.presets.yue2017(t_final=t_final))
    pert = montecarlo.sample(sc, montecarlo.default_uncertainty(), np.arange(n_perturbed), seed=7)
    return jaxdsc.stack([sc] + [jax.tree.map(lambda x, i=i: x[i], pert) for i in range(n_perturbed)])


def _time_jax_closed(batch: Any, B: int, horizon: float, reps: int) -> dict[str, Any]:
    import jax

    from jaxdsc import sim

    if B == 1:
        fn = jax.jit(lambda s: sim.simulate(s, ()).integrals.iz1)
    else:
        fn = jax.jit(lambda s: sim.simulate_batch(s, ()).integrals.iz1)
    t0 = time.perf_counter()
    comp = fn.lower(batch).compile()
    tc = time.perf_counter() - t0
    with _Clock() as ck:
        wall = timed(comp, batch, reps=reps)
    steps = batch.config.steps
    return {"B": B, "horizon": horizon, "steps": steps, "traj": B, "compile": tc, "wall": wall, "rate": B * steps / wall,
            "util": ck.util}


def child_closed(a: dict[str, Any], x64: bool) -> dict[str, Any]:
    import jax

    if x64:
        jax.config.update("jax_enable_x64", True)
    import numpy as np
    import numpy_baseline as nb

    import jaxdsc

    out: dict[str, Any] = {"x64": x64, "jax": [], "vec": [], "scalar": []}
    # --- faithfulness of the port (float64 child: full comparison; float32 child: nominal records only) ----
    vb = _verify_batch(a["verify_horizon"], a["verify_perturbed"])
    res = jaxdsc.rollout_batch(vb, record=("t", "y", "v"))
    y_j, v_j = np.asarray(res.y), np.asarray(res.v)
    if x64:
        p = nb.params_from_scenario(vb)
        t0 = time.perf_counter()
        vec = nb.simulate_vectorized(p)
        t_vec = time.perf_counter() - t0
        sca = nb.simulate_scalar_batch(p)
        iz_j = np.asarray(res.integrals.iz1)
        out["verify"] = {
            "B": int(p["B"]), "horizon": a["verify_horizon"], "steps": int(vb.config.steps), "wall_vec": t_vec,
            "vec_jax_y": float(np.abs(vec["y"] - y_j).max()), "vec_jax_v": float(np.abs(vec["v"] - v_j).max()),
            "sca_vec_y": float(np.abs(sca["y"] - vec["y"]).max()), "sca_vec_v": float(np.abs(sca["v"] - vec["v"]).max()),
            "sca_jax_y": float(np.abs(sca["y"] - y_j).max()), "sca_jax_v": float(np.abs(sca["v"] - v_j).max()),
            "iz1_rel": float(np.max(np.abs(vec["iz1"] - iz_j) / np.abs(iz_j))),
            "max_abs_v": float(np.abs(v_j).max()), "max_abs_y": float(np.abs(y_j).max()),
            "np_y0": vec["y"][0].tolist(), "np_v0": vec["v"][0].tolist(),
        }
    else:
        out["f32_y0"], out["f32_v0"] = y_j[0].tolist(), v_j[0].tolist()
    _log(f"[closed {'f64' if x64 else 'f32'}] verification done")
    # --- timings, side by side per B ---------------------------------------------------------------------
    for i, B in enumerate(a["batches"]):
        batch = _closed_batch(B, a["h_jax"][i])  # the same plants for jaxdsc and both NumPy flavours
        r = _time_jax_closed(batch, B, a["h_jax"][i], a["reps_jax"])
        out["jax"].append(r)
        _log(f"[closed {'f64' if x64 else 'f32'}] jaxdsc B={B}: {r}")
        if x64:
            continue
        dt = jaxdsc.presets.DEFAULT_DT
        # (b) vectorised NumPy: B trajectories
        steps = int(round(a["h_vec"][i] / dt))
        p = nb.params_from_scenario(batch)  # the horizon is set by ``steps``
        best = float("inf")
        with _Clock() as ck:
            for _ in range(a["reps_numpy"]):
                t0 = time.perf_counter()
                nb.simulate_vectorized(p, steps=steps, record=False)
                best = min(best, time.perf_counter() - t0)
        out["vec"].append({"B": B, "horizon": a["h_vec"][i], "steps": steps, "traj": B, "wall": best, "rate": B * steps / best,
                           "util": ck.util})
        _log(f"[closed f32] numpy vectorised B={B}: {out['vec'][-1]}")
        # (a) scalar loop: the first min(B, scalar_traj) of the B trajectories
        steps = int(round(a["h_scalar"][i] / dt))
        m = min(B, a["scalar_traj"])
        ps = [nb.select(p, j) for j in range(m)]
        with _Clock() as ck:
            for pj in ps:
                nb.simulate_scalar(pj, steps=steps, record=False)
        out["scalar"].append({"B": B, "horizon": a["h_scalar"][i], "steps": steps, "traj": m, "wall": ck.wall,
                              "rate": m * steps / ck.wall, "util": ck.util})
        _log(f"[closed f32] python scalar B={B}: {out['scalar'][-1]}")
    return out


# ----------------------------------------------------------------------------------------------
# item 2: open loop, JiTCDDE vs jaxdsc.openloop
# ----------------------------------------------------------------------------------------------


def _open_jax_fn(dt: float, t_final: float, batched: bool) -> Any:
    import dde_baseline as db
    import jax

    from jaxdsc import openloop, plants

    stride = int(round(0.01 / dt))

    def one(p: Any, h: Any) -> Any:
        return openloop.simulate_open_loop(plants.YUE2017_PLANT, p, h, db.phi_jax, dt, t_final, stride=stride).x

    return jax.jit(jax.vmap(one) if batched else one)


def _perturbed_plants(n: int, seed: int = 1) -> tuple[dict[str, Any], Any]:
    """n perturbed plants of the Monte Carlo default uncertainty (coefficients (n,), history = x0 (n, 2))."""
    import dde_baseline as db
    import numpy as np

    import jaxdsc
    from jaxdsc import montecarlo, scenario

    sc = scenario.as_float(jaxdsc.presets.yue2017())
    batch = montecarlo.sample(sc, montecarlo.default_uncertainty(), np.arange(n), seed=seed)
    coeffs = {k: np.asarray(batch.params.coeffs[k], np.float64) for k in db.COEFFS}
    return coeffs, np.asarray(batch.x0, np.float64)


def child_open(a: dict[str, Any], x64: bool) -> dict[str, Any]:
    import jax

    if x64:
        jax.config.update("jax_enable_x64", True)
    import dde_baseline as db
    import jax.numpy as jnp
    import numpy as np

    from jaxdsc import openloop, plants

    T, N = a["ol_horizon"], a["ol_n"]
    times = np.round(np.arange(int(round(T / 0.01)) + 1) * 0.01, 12)
    tmp = Path(a["tmp"])
    out: dict[str, Any] = {"x64": x64, "jit": None, "jax": []}
    pp = plants.yue2017_params()
    nominal = {k: float(pp.coeffs[k]) for k in db.COEFFS}
    pert = tmp / "perturbed.npz"
    if pert.exists():  # the float32 child reuses the float64 child's draws (jax.random depends on the dtype)
        z = np.load(pert)
        coeffs, hist = {k: z[k] for k in db.COEFFS}, z["history"]
    else:
        coeffs, hist = _perturbed_plants(N)
        np.savez(pert, history=hist, **coeffs)
    openloop.check_delays(plants.YUE2017_PLANT, plants.PlantParams(pp.hysteresis, {k: jnp.asarray(v) for k, v in
                                                                                   coeffs.items()}),
                          min(a["ol_dts"]), T, n_batch=1)
    dde = None
    if x64:  # JiTCDDE runs in the float64 child; its reference is shared through tmp
        try:
            import jitcdde  # noqa: F401

            dde, t_comp = db.build()
        except ImportError as e:
            out["jit_error"] = f"jitcdde not importable ({e}); install the bench extra (pip install -e '.[bench]')"
        except Exception as e:  # noqa: BLE001 - report any build failure verbatim
            out["jit_error"] = f"JiTCDDE build failed: {type(e).__name__}: {e}"
    if dde is not None:
        import jitcdde as jm

        counter = db.StepCounter(dde)
        ref = db.run(dde, nominal, (0.0, 0.0), a["tol_ref"], times)
        np.save(tmp / "ref.npy", ref)
        jit: dict[str, Any] = {"compile": t_comp, "version": jm.__version__, "nominal": [], "batch": []}
        for tol in a["tols"]:
            counter.n = 0
            best = float("inf")
            for _ in range(a["reps_jit"]):
                counter.n = 0
                t0 = time.perf_counter()
                x = db.run(dde, nominal, (0.0, 0.0), tol, times)
                best = min(best, time.perf_counter() - t0)
            e = np.abs(x[:, :2] - ref[:, :2]).max(axis=0)
            jit["nominal"].append({"tol": tol, "steps": counter.n, "wall": best, "err_x1": float(e[0]), "err_x2": float(e[1])})
            _log(f"[open] JiTCDDE tol {tol:g}: {jit['nominal'][-1]}")
        del dde.try_single_step  # drop the step counter (instance attribute) for the timed loops
        keep = None
        for tol in a["tols_batch"]:
            xs = np.empty((N, len(times), 2))
            with _Clock() as ck:
                for j in range(N):
                    xs[j] = db.run(dde, {k: coeffs[k][j] for k in db.COEFFS}, tuple(hist[j]), tol, times)[:, :2]
            wall = ck.wall
            jit["batch"].append({"tol": tol, "n": N, "wall": wall, "util": ck.util})
            _log(f"[open] JiTCDDE x{N} tol {tol:g}: {wall:.2f} s")
            if tol == min(a["tols_batch"]):
                keep = (tol, xs)
        if keep is not None:
            np.save(tmp / "jit_batch.npy", keep[1])
            jit["batch_ref_tol"] = keep[0]
        out["jit"] = jit
    ref_path = tmp / "ref.npy"
    ref = np.load(ref_path) if ref_path.exists() else None
    jb_path = tmp / "jit_batch.npy"
    jit_batch = np.load(jb_path) if jb_path.exists() else None
    params_b = plants.PlantParams(
        jax.tree.map(lambda v: jnp.broadcast_to(jnp.asarray(v), (N,)), pp.hysteresis),
        {k: jnp.asarray(v) for k, v in coeffs.items()},
    )
    hist_b = jnp.asarray(hist)
    worst_j, ref_w = None, None
    for dt in a["ol_dts"]:
        # one trajectory (nominal, zero history)
        f1 = _open_jax_fn(dt, T, batched=False)
        t0 = time.perf_counter()
        c1 = f1.lower(pp, jnp.zeros(2)).compile()
        tc1 = time.perf_counter() - t0
        wall1 = timed(c1, pp, jnp.zeros(2), reps=a["reps_jax"])
        x = np.asarray(c1(pp, jnp.zeros(2)))
        row: dict[str, Any] = {"dt": dt, "steps": int(round(T / dt)), "compile1": tc1, "wall1": wall1}
        if ref is not None:
            e = np.abs(x - ref[:, :2]).max(axis=0)
            row.update(err_x1=float(e[0]), err_x2=float(e[1]))
        # N trajectories, one vmapped call
        fb = _open_jax_fn(dt, T, batched=True)
        t0 = time.perf_counter()
        cb = fb.lower(params_b, hist_b).compile()
        row["compileN"] = time.perf_counter() - t0
        if a["warm_batch"]:
            jax.block_until_ready(cb(params_b, hist_b))
        with _Clock() as ck:
            xb = np.asarray(jax.block_until_ready(cb(params_b, hist_b)))
        row.update(wallN=ck.wall, utilN=ck.util, n=N)
        if jit_batch is not None:
            d = np.abs(xb - jit_batch).max(axis=(1, 2))  # per trajectory, over time and both states
            row["diff_q"] = [float(v) for v in np.quantile(d, [0.5, 0.99, 1.0])]
            if worst_j is None:  # the trajectory with the largest difference at the first (coarsest) step
                worst_j = int(np.argmax(d))
            w = worst_j
            row["worst"] = {"j": w, "t": float(times[np.abs(xb[w] - jit_batch[w]).max(axis=1).argmax()]),
                            "max_abs_x": float(np.abs(jit_batch[w]).max()),
                            "median_max_abs_x": float(np.median(np.abs(jit_batch).max(axis=(1, 2))))}
            if dde is not None:  # both against JiTCDDE at the reference tolerance on that trajectory
                if ref_w is None:
                    ref_w = db.run(dde, {k: coeffs[k][w] for k in db.COEFFS}, tuple(hist[w]), a["tol_ref"], times)[:, :2]
                row["worst"].update(err_jax=float(np.abs(xb[w] - ref_w).max()),
                                    err_jit=float(np.abs(jit_batch[w] - ref_w).max()))
        out["jax"].append(row)
        _log(f"[open {'f64' if x64 else 'f32'}] jaxdsc dt {dt:g}: {row}")
    return out


# ----------------------------------------------------------------------------------------------
# parent: run the children, format, write
# ----------------------------------------------------------------------------------------------


def _run_child(kind: str, args: dict[str, Any]) -> dict[str, Any]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", kind, "--child-args", json.dumps(args)]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parent), str(HERE), env.get("PYTHONPATH", "")])
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=env, check=False)
    _log(f"[{kind}] {time.perf_counter() - t0:.1f} s, exit {proc.returncode}")
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        return {"error": f"child {kind} failed with exit code {proc.returncode}"}
    return json.loads(lines[-1][len("RESULT "):])


def _g(x: float, nd: int = 3) -> str:
    return f"{x:.{nd}g}"


def _versions() -> str:
    import numpy

    parts = [f"numpy {numpy.__version__}"]
    for mod in ("scipy", "jitcdde", "symengine"):
        try:
            parts.append(f"{mod} {__import__(mod).__version__}")
        except Exception:  # noqa: BLE001
            parts.append(f"{mod} not installed")
    try:
        cc = subprocess.run(["gcc", "--version"], capture_output=True, text=True, check=False).stdout.splitlines()[0]
        parts.append(cc)
    except (OSError, IndexError):
        pass
    return " · ".join(parts) + f" · {platform.platform()}"


def _section(a: dict[str, Any], c32: dict, c64: dict, o64: dict, o32: dict, wall_total: float) -> str:
    import numpy as np

    L: list[str] = ["## Baselines a user would write (`benchmarks/bench_baselines.py`)", ""]
    L += [machine() + " (the jaxdsc float64 rows run in a separate process with jax_enable_x64)", "", _versions(), ""]
    if a["quick"]:
        L += ["**--quick smoke run: small sizes, not the reference numbers.**", ""]
    L += [f"Whole script: {wall_total:.0f} s wall. The 2 cores were shared with other work during the run; "
          "the rows of one B were measured back to back.", ""]
    # ---- item 1 --------------------------------------------------------------------------------------
    L += ["### 1. What a researcher writes instead: the yue2017 closed loop in NumPy", ""]
    L += ["`benchmarks/numpy_baseline.py`: the same closed loop as the `yue2017` preset (plant (74), fuzzy observer, "
          "DSC controller, adaptive laws, ĉ projection, exact backlash segment update, ring-buffer history with the "
          "same linear interpolation incl. inside-the-step reads, classical RK4 at dt 2.5e-4), float64, in two flavours: "
          "(a) per-trajectory loop in Python floats (`math`, lists), (b) NumPy arrays of shape (B,), time loop in Python. "
          "Not ported: divergence freezing and the cost integrals other than ∫z1² (jaxdsc computes all of them, "
          "so the comparison is conservative for jaxdsc).", ""]
    v = c64.get("verify")
    if v:
        L += [f"**Faithfulness** (float64 jaxdsc `rollout_batch` vs the port; nominal + {v['B'] - 1} perturbed plants, "
              f"{v['horizon']:g} s = {v['steps']} steps, y and v on the 10 ms record grid"
              + ("; the horizon covers the ring-buffer wrap at 1.4 s and the d12 = 0 phases from t = 0.41 s):"
                 if v["horizon"] > 1.4 else "):"), "",
              "| comparison | max abs diff y | max abs diff v |", "|---|---|---|",
              f"| NumPy vectorised vs jaxdsc | {v['vec_jax_y']:.2e} | {v['vec_jax_v']:.2e} |",
              f"| Python scalar vs NumPy vectorised | {v['sca_vec_y']:.2e} | {v['sca_vec_v']:.2e} |",
              f"| Python scalar vs jaxdsc | {v['sca_jax_y']:.2e} | {v['sca_jax_v']:.2e} |"]
        if "f32_y0" in c32:
            y32, v32 = np.asarray(c32["f32_y0"]), np.asarray(c32["f32_v0"])
            L.append(f"| jaxdsc float32 (default) vs NumPy float64, nominal plant | {np.abs(y32 - v['np_y0']).max():.2e} | "
                     f"{np.abs(v32 - v['np_v0']).max():.2e} |")
        L += ["", f"(max abs y {v['max_abs_y']:.3g}, max abs v {v['max_abs_v']:.3g}; ∫z1² agrees to "
              f"{v['iz1_rel']:.1e} relative.) `tests/test_numpy_baseline.py` repeats the first two comparisons "
              "on 0.1–0.5 s horizons.", ""]
    elif "error" in c64:
        L += [f"Verification failed: {c64['error']}", ""]
    if not (c32 and c64):
        L += ["(item 1 skipped)", ""]
    elif "error" not in c32 and "error" not in c64:
        j32 = {r["B"]: r for r in c32["jax"]}
        j64 = {r["B"]: r for r in c64["jax"]}
        vec = {r["B"]: r for r in c32["vec"]}
        sca = {r["B"]: r for r in c32["scalar"]}
        L += ["**Throughput** in trajectory-steps per second (B × RK4 steps / wall; higher is better), nothing recorded "
              f"(jaxdsc: `sim.simulate` for B = 1, `sim.simulate_batch` for B > 1, record=(); compile excluded; best of "
              f"{a['reps_jax']} after a warm-up run. NumPy: best of {a['reps_numpy']}; the scalar loop runs the first "
              f"min(B, {a['scalar_traj']}) of the B trajectories — its cost is linear in the number of trajectories). "
              "B > 1: perturbed plants (Monte Carlo default uncertainty); B = 1: the nominal preset.", "",
              "| B | jaxdsc float32 | jaxdsc float64 | NumPy vectorised | Python scalar loop | jaxdsc f32 ÷ vectorised | "
              "jaxdsc f32 ÷ scalar | jaxdsc f64 ÷ vectorised | jaxdsc f64 ÷ scalar |",
              "|---|---|---|---|---|---|---|---|---|"]
        for B in a["batches"]:
            r32, r64, rv, rs = j32[B]["rate"], j64[B]["rate"], vec[B]["rate"], sca[B]["rate"]
            L.append(f"| {B} | {_g(r32)} | {_g(r64)} | {_g(rv)} | {_g(rs)} | **{r32 / rv:.1f}×** | **{r32 / rs:.0f}×** | "
                     f"{r64 / rv:.1f}× | {r64 / rs:.0f}× |")
        L += ["", "Horizons and wall times (dt 2.5e-4 everywhere; CPU/wall = process CPU seconds per wall second over "
              "the timed runs, i.e. cores kept busy):", "",
              "| B | implementation | trajectories run | horizon (s) | steps | wall (s) | CPU/wall | compile (s) |",
              "|---|---|---|---|---|---|---|---|"]
        for B in a["batches"]:
            for name, r, comp in (("jaxdsc float32", j32[B], j32[B]["compile"]), ("jaxdsc float64", j64[B], j64[B]["compile"]),
                                  ("NumPy vectorised (float64)", vec[B], None), ("Python scalar loop (float64)", sca[B], None)):
                L.append(f"| {B} | {name} | {r['traj']} | {r['horizon']:g} | {r['steps']} | {r['wall']:.3f} | "
                         f"{r.get('util', float('nan')):.2f} | {'—' if comp is None else f'{comp:.2f}'} |")
        L += ["", "The scalar-loop rows of different B run the same per-trajectory computation (min(B, "
              f"{a['scalar_traj']}) trajectories): their spread is a direct measure of the run-to-run noise on the shared "
              "machine.", ""]
    else:
        L += [f"Timing failed: {c32.get('error') or c64.get('error')}", ""]
    # ---- item 2 --------------------------------------------------------------------------------------
    L += ["### 2. An established DDE solver: JiTCDDE on the open-loop plant (74)", ""]
    if not o64:
        L += ["(item 2 skipped)", ""]
        return "\n".join(L)
    L += ["Problem (`benchmarks/dde_baseline.py`): plant (74) with d11, d12 = max(0, 0.2 − 0.5 sin t), d21, d22, no "
          "controller and no hysteresis, driven by φ(t) = 1 + sin t + 0.5 sin(3.1 t) in place of φ(v(t)); x(t) = history "
          f"(constant) for t ≤ 0; {a['ol_horizon']:g} s, state compared every 10 ms. jaxdsc: "
          "`jaxdsc.openloop.simulate_open_loop` "
          "(fixed-step RK4, ring buffer + linear interpolation, cumulative-integral states; the closed loop's numerics). "
          "JiTCDDE: the same cumulative-integral states for the distributed delays (exact, F(t) − F(t − d)); d12 written "
          "with `symengine.Max(0, …)` as in the paper's clipped reading — while d12 = 0 the lookup falls inside the "
          "current step and JiTCDDE's past-within-step iteration handles it, no positive floor was needed; the initial "
          "derivative jump at t = 0 via `adjust_diff` over 1.5e-9 s (`step_on_discontinuities` refuses time-dependent "
          "delays); atol = rtol = tol, all other integration parameters at JiTCDDE's defaults (min_step 1e-14); "
          "the plant coefficients are control parameters, so one compiled module serves all trajectories; "
          "`integrate` is called at every 10 ms record time (dense output between steps).", ""]
    jit = o64.get("jit")
    if o64.get("jit_error"):
        L += [f"**JiTCDDE could not be run:** {o64['jit_error']}", ""]
    if jit:
        L += [f"JiTCDDE {jit['version']}: symbolic → C compile {jit['compile']:.2f} s. Reference: JiTCDDE at "
              f"atol = rtol = {a['tol_ref']:g}.", ""]
    if jit or o64.get("jax"):
        L += ["**Accuracy and cost, one trajectory** (nominal plant, zero history; max abs error against the reference "
              f"over the 10 ms grid on [0, {a['ol_horizon']:g}] s; wall after compile, best of {a['reps_jit']} for JiTCDDE, "
              f"best of {a['reps_jax']} after warm-up for jaxdsc):", "",
              "| solver | setting | precision | steps | max error x1 | max error x2 | wall per trajectory (s) | compile (s) |",
              "|---|---|---|---|---|---|---|---|"]
        if jit:
            for r in jit["nominal"]:
                L.append(f"| JiTCDDE | tol {r['tol']:g} | float64 | {r['steps']} (adaptive) | {r['err_x1']:.2e} | "
                         f"{r['err_x2']:.2e} | {r['wall']:.4f} | {jit['compile']:.2f} |")
        for label, o in (("float64", o64), ("float32", o32)):
            for r in o.get("jax", []):
                e1 = f"{r['err_x1']:.2e}" if "err_x1" in r else "—"
                e2 = f"{r['err_x2']:.2e}" if "err_x2" in r else "—"
                L.append(f"| jaxdsc.openloop | dt {r['dt']:g} | {label} | {r['steps']} (fixed) | {e1} | {e2} | "
                         f"{r['wall1']:.4f} | {r['compile1']:.2f} |")
        T, N = a["ol_horizon"], a["ol_n"]
        ref_tol = jit.get("batch_ref_tol") if jit else None
        L += ["", f"**{N} trajectories** (perturbed plants of the Monte Carlo default uncertainty: delays d11, d21, "
              "d22, delayed-term gains a_h1, a_h2, constant history ±0.002; JiTCDDE: a Python loop over trajectories with "
              "`set_parameters` + a new past each time; jaxdsc: one `jax.vmap`-ed, jitted call, compile excluded, one run). "
              "Last column: per-trajectory max abs difference (over time and x1, x2) to JiTCDDE at "
              f"tol {ref_tol if ref_tol is not None else '—'}, median / 99th percentile / max over the {N} trajectories:", "",
              "| solver | setting | precision | wall (s) | per trajectory (ms) | simulated s per wall s | CPU/wall | "
              "diff to JiTCDDE: median / p99 / max |", "|---|---|---|---|---|---|---|---|"]
        if jit:
            for r in jit["batch"]:
                L.append(f"| JiTCDDE | tol {r['tol']:g} | float64 | {r['wall']:.2f} | {1e3 * r['wall'] / N:.2f} | "
                         f"{N * T / r['wall']:.3g} | {r['util']:.2f} | {'(reference)' if r['tol'] == ref_tol else '—'} |")
        for label, o in (("float64", o64), ("float32", o32)):
            for r in o.get("jax", []):
                d = " / ".join(f"{v:.1e}" for v in r["diff_q"]) if "diff_q" in r else "—"
                L.append(f"| jaxdsc.openloop (vmap) | dt {r['dt']:g} | {label} | {r['wallN']:.2f} | "
                         f"{1e3 * r['wallN'] / N:.2f} | {N * T / r['wallN']:.3g} | {r['utilN']:.2f} | {d} |")
        L.append("")
        comp = [f"dt {r['dt']:g} {lab} {r['compileN']:.2f} s" for lab, o in (("f64", o64), ("f32", o32))
                for r in o.get("jax", [])]
        if comp:
            L += ["Compile of the vmapped jaxdsc programs: " + ", ".join(comp) + ".", ""]
        worst = [r for r in o64.get("jax", []) if "err_jax" in r.get("worst", {})]
        if worst:
            w0, q0 = worst[0]["worst"], worst[0]["diff_q"]
            txt = (f"Largest difference (float64, dt {worst[0]['dt']:g}): trajectory #{w0['j']} (max abs x "
                   f"{w0['max_abs_x']:.2f} vs a median {w0['median_max_abs_x']:.2f}; at t = {w0['t']:.2f} s)")
            if q0[2] > 10 * q0[1]:
                txt += f", {q0[2] / q0[1]:.0f}× the 99th percentile: a trajectory far more sensitive than the rest"
            txt += (f". Errors on it against JiTCDDE at tol {a['tol_ref']:g}: " + "; ".join(
                f"jaxdsc float64 dt {r['dt']:g}: {r['worst']['err_jax']:.1e}" for r in worst)
                + f"; JiTCDDE at tol {ref_tol:g}: {w0['err_jit']:.1e}")
            if len(worst) >= 2 and worst[1]["worst"]["err_jax"] > 0 and w0["err_jit"] < 0.2 * w0["err_jax"]:
                order = np.log(worst[0]["worst"]["err_jax"] / worst[1]["worst"]["err_jax"]) / np.log(
                    worst[0]["dt"] / worst[1]["dt"])
                txt += (f" — so the difference is jaxdsc's discretisation error; on this trajectory it converges with "
                        f"order {order:.1f} in dt")
            L += [txt + ".", ""]
        # equal accuracy: the loosest JiTCDDE tolerance at least as accurate as each float64 jaxdsc step
        if jit and o64.get("jax"):
            bt = {r["tol"]: r for r in jit["batch"]}
            lines = []
            for r in o64["jax"]:
                if "err_x1" not in r:
                    continue
                e = max(r["err_x1"], r["err_x2"])
                ok = [n for n in jit["nominal"] if max(n["err_x1"], n["err_x2"]) <= e]
                if not ok:
                    continue
                n = max(ok, key=lambda z: z["tol"])
                txt = (f"jaxdsc float64 at dt {r['dt']:g} (max error {e:.1e}) vs JiTCDDE at tol {n['tol']:g} "
                       f"({max(n['err_x1'], n['err_x2']):.1e}): one trajectory {r['wall1'] / n['wall']:.1f}× the JiTCDDE time")
                if n["tol"] in bt:
                    txt += f", {N} trajectories {r['wallN'] / bt[n['tol']]['wall']:.1f}×"
                lines.append("* " + txt + ".")
            if lines:
                L += ["**At equal accuracy** (nominal trajectory; wall-time ratio jaxdsc ÷ JiTCDDE, > 1 means JiTCDDE is "
                      "faster):", "", *lines, ""]
        rows = sorted((r for r in o64.get("jax", []) if "err_x1" in r), key=lambda r: -r["dt"])
        notes = ["jaxdsc's default step 2.5e-4 s is set by the closed loop (gains ≈ 300 1/s, the lightly damped 10 Hz "
                 "mode; S-9); the plant alone is slow and smooth, which is where an adaptive solver gains most."]
        if len(rows) >= 2:
            e0, e1 = (max(r["err_x1"], r["err_x2"]) for r in (rows[0], rows[-1]))
            order = np.log(e0 / e1) / np.log(rows[0]["dt"] / rows[-1]["dt"])
            notes.append(f"jaxdsc's open-loop error falls with order {order:.1f} in dt (dt {rows[0]['dt']:g} → "
                         f"{rows[-1]['dt']:g}): the linear interpolation of the history, not RK4, sets the order.")
        f32 = [r for r in o32.get("jax", []) if "err_x1" in r]
        if f32:
            notes.append("float32: " + ", ".join(f"dt {r['dt']:g} error {max(r['err_x1'], r['err_x2']):.1e}" for r in f32)
                         + " — rounding (e.g. in F(t) − F(t − d) of the cumulative integrals) dominates, not the step.")
        L += ["Notes:", "", *[f"* {n}" for n in notes], ""]
    return "\n".join(L)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="~1 min smoke run with small sizes (prints; --write to write)")
    ap.add_argument("--write", action="store_true", help="with --quick: write the section into RESULTS.md anyway")
    ap.add_argument("--no-write", action="store_true", help="do not write RESULTS.md")
    ap.add_argument("--batches", help="closed loop: batch sizes B (default 1,1024,10000)")
    ap.add_argument("--h-jax", help="closed loop: jaxdsc horizon (s) per B (default 1,0.25,0.1)")
    ap.add_argument("--h-vec", help="closed loop: NumPy vectorised horizon (s) per B (default 0.25,0.05,0.025)")
    ap.add_argument("--h-scalar", help="closed loop: Python scalar horizon (s) per B (default 0.25,0.05,0.05)")
    ap.add_argument("--scalar-traj", type=int, help="closed loop: scalar loop runs min(B, this) trajectories (default 256)")
    ap.add_argument("--verify-horizon", type=float, help="closed loop: horizon of the port check (s, default 2)")
    ap.add_argument("--ol-n", type=int, help="open loop: number of perturbed trajectories (default 1000)")
    ap.add_argument("--ol-horizon", type=float, help="open loop: horizon (s, default 20)")
    ap.add_argument("--ol-dts", help="open loop: jaxdsc steps (default 1e-3,2.5e-4)")
    ap.add_argument("--tols", help="open loop: JiTCDDE tolerances, one trajectory (default 1e-6,1e-7,1e-8,1e-10,1e-11)")
    ap.add_argument("--tols-batch", help="open loop: JiTCDDE tolerances for the N trajectories (default 1e-7,1e-8)")
    ap.add_argument("--tol-ref", type=float, help="open loop: JiTCDDE reference tolerance (default 1e-12)")
    ap.add_argument("--skip-open", action="store_true", help="skip item 2")
    ap.add_argument("--skip-closed", action="store_true", help="skip item 1")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--child-args", help=argparse.SUPPRESS)
    args = ap.parse_args()

    if args.child:
        ca = json.loads(args.child_args)
        fn = {"closed32": lambda: child_closed(ca, False), "closed64": lambda: child_closed(ca, True),
              "open64": lambda: child_open(ca, True), "open32": lambda: child_open(ca, False)}[args.child]
        print("RESULT " + json.dumps(fn()), flush=True)
        return

    q = args.quick
    a: dict[str, Any] = {
        "quick": q,
        "batches": _ints(args.batches or ("1,64" if q else "1,1024,10000")),
        "h_jax": _floats(args.h_jax or ("0.1,0.05" if q else "1,0.25,0.1")),
        "h_vec": _floats(args.h_vec or ("0.02,0.01" if q else "0.25,0.05,0.025")),
        "h_scalar": _floats(args.h_scalar or ("0.02,0.02" if q else "0.25,0.05,0.05")),
        "scalar_traj": args.scalar_traj or (8 if q else 256),
        "verify_horizon": args.verify_horizon or (0.1 if q else 2.0),
        "verify_perturbed": 1 if q else 2,
        "reps_jax": 1 if q else 2,
        "reps_numpy": 1,
        "reps_jit": 1 if q else 3,
        "ol_n": args.ol_n or (10 if q else 1000),
        "ol_horizon": args.ol_horizon or (2.0 if q else 20.0),
        "ol_dts": _floats(args.ol_dts or ("1e-3" if q else "1e-3,2.5e-4")),
        "tols": _floats(args.tols or ("1e-8" if q else "1e-6,1e-7,1e-8,1e-10,1e-11")),
        "tols_batch": _floats(args.tols_batch or ("1e-8" if q else "1e-7,1e-8")),
        "tol_ref": args.tol_ref or (1e-10 if q else 1e-12),
        "warm_batch": False,
    }
    for k in ("h_jax", "h_vec", "h_scalar"):
        if len(a[k]) != len(a["batches"]):
            ap.error(f"--{k.replace('_', '-')} needs one horizon per batch size ({len(a['batches'])})")
    t_start = time.perf_counter()
    c32 = c64 = o64 = o32 = {}
    with tempfile.TemporaryDirectory() as tmp:
        a["tmp"] = tmp
        if not args.skip_closed:
            c32 = _run_child("closed32", a)
            c64 = _run_child("closed64", a)
        if not args.skip_open:
            o64 = _run_child("open64", a)
            o32 = _run_child("open32", a)
    body = _section(a, c32, c64, o64, o32, time.perf_counter() - t_start)
    print(body)
    if not args.no_write and (not q or args.write):
        write_section("baselines", body)


if __name__ == "__main__":
    main()
