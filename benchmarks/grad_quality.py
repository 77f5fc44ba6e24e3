"""How useful is the exact gradient of the piecewise-smooth closed-loop cost?  (issue #13, item 3)

At the paper's gains (the tuner's start), on the training problem of ``bench_methods.py``
(8 perturbed yue2017 plants, 5 s at dt 5e-4, default cost), for a rung of the design ladder:

1. **Finite differences at the training horizon** (float64, one plant): d J/d u_0 by jax.grad vs
   central differences with relative steps 1e-2 … 1e-8.
2. **Variance across plants**: cosine between each plant's gradient of log J and the batch-mean
   gradient (the direction Adam follows with objective 'log').
3. **Slices along the gradient**: J(u − η ĝ), ĝ = g/|g| of mean log J, for the step lengths η an
   optimiser takes, against the first-order prediction and against 8 random unit directions (the
   best of them per η: what a derivative-free search with 8 samples finds at that radius).

With ``--smooth VDOT,CHAT`` the gradient is taken on the smoothed training surrogate
(``SimConfig.smooth_vdot`` / ``smooth_chat``, what ``tune.Gradient(smooth_vdot=..., smooth_chat=...)``
trains on): the FD table then compares the surrogate's AD with FD of the surrogate *and* of the
exact cost, and the slices evaluate the exact cost along the surrogate's gradient.

    python benchmarks/grad_quality.py --rungs d10,d125
    python benchmarks/grad_quality.py --rungs d10 --smooth 300,0.05
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OUT = HERE / "grad_quality.json"
ETAS = (1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0)


def _key(rung: str, smooth: tuple[float, float]) -> str:
    return rung if smooth == (0.0, 0.0) else f"{rung}, smooth {smooth[0]:g},{smooth[1]:g}"


def _smoothed(sc, smooth: tuple[float, float]):
    return sc.with_config(smooth_vdot=smooth[0], smooth_chat=smooth[1])


def fd_table(rung: str, smooth: tuple[float, float] = (0.0, 0.0)) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from jaxdsc import montecarlo, presets, scenario, tune

    with jax.enable_x64(True):
        space = tune.GainSpace.ladder(rung)
        sc = scenario.as_float(presets.yue2017(dt=5e-4, t_final=5.0))
        one = space.explicit(montecarlo.sample(sc, montecarlo.default_uncertainty(), jnp.arange(1), 0))
        w = scenario.as_float(tune.CostWeights())
        u0 = tune.start_point(space, jax.tree.map(lambda x: x[0], one))
        surr = _smoothed(one, smooth)
        _, g, _ = tune.batch_value_and_grad(space)(u0, surr, w)
        cost = tune.batch_cost(space)
        k = "lam"
        base = np.asarray(u0[k])
        ad = float(np.asarray(g[k])[0])
        rows = []
        for rel in (1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8):
            eps = rel * max(1.0, abs(float(base[0])))
            e = np.zeros_like(base)
            e[0] = eps
            def fd(batch, e=e, eps=eps):
                return (float(cost(dict(u0, **{k: jnp.asarray(base + e)}), batch, w)[0])
                        - float(cost(dict(u0, **{k: jnp.asarray(base - e)}), batch, w)[0])) / (2 * eps)

            row = {"rel_step": rel, "fd": fd(surr), "ad": ad}
            row["rel_err"] = abs(row["fd"] - ad) / max(abs(ad), 1e-300)
            if smooth != (0.0, 0.0):
                row["fd_exact"] = fd(one)
                row["rel_err_exact"] = abs(row["fd_exact"] - ad) / max(abs(ad), 1e-300)
            rows.append(row)
        return rows


def slices(rung: str, smooth: tuple[float, float] = (0.0, 0.0)) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxdsc import montecarlo, presets, scenario, tune

    space = tune.GainSpace.ladder(rung)
    sc = scenario.as_float(presets.yue2017(dt=5e-4, t_final=5.0))
    train = space.explicit(montecarlo.sample(sc, montecarlo.default_uncertainty(), jnp.arange(8), 0))
    w = tune.CostWeights()
    u0 = tune.start_point(space, jax.tree.map(lambda x: x[0], train))
    flat0, unravel = jax.flatten_util.ravel_pytree(u0)
    vg = tune.batch_value_and_grad(space, objective="log")
    surr = _smoothed(train, smooth)
    j0, g, aux = vg(u0, surr, w)
    j0, aux = tune.batch_cost(space)(u0, train, w)  # the exact start (== the above without smoothing)
    gf = np.asarray(jax.flatten_util.ravel_pytree(g)[0], np.float64)
    gnorm = float(np.linalg.norm(gf))
    # per-plant gradients of log J: one-plant batches
    cos = []
    for b in range(8):
        one = jax.tree.map(lambda x, b=b: x[b:b + 1], surr)
        _, gb, _ = vg(u0, one, w)
        v = np.asarray(jax.flatten_util.ravel_pytree(gb)[0], np.float64)
        cos.append(float(v @ gf / max(np.linalg.norm(v) * gnorm, 1e-300)))
    cost = tune.population_cost(space)
    rng = np.random.default_rng(0)
    rand = rng.standard_normal((8, gf.size))
    rand /= np.linalg.norm(rand, axis=1, keepdims=True)
    logj0 = float(np.mean(np.log(np.asarray(aux["cost"]))))
    rows = []
    for eta in ETAS:
        dirs = np.concatenate([-gf[None] / gnorm, rand])
        U = jax.vmap(unravel)(jnp.asarray(np.asarray(flat0) + eta * dirs, flat0.dtype))
        jm, a = cost(U, train, w)
        logj = np.mean(np.log(np.asarray(a["cost"], np.float64)), axis=1)
        rows.append({"eta": eta, "mean_J_grad": float(jm[0]), "mean_J_best_random": float(np.min(np.asarray(jm[1:]))),
                     "dlogJ_grad": float(logj[0] - logj0), "dlogJ_predicted": -eta * gnorm,
                     "dlogJ_best_random": float(np.min(logj[1:] - logj0))})
    return {"J0": float(j0), "logJ0": logj0, "grad_norm_logJ": gnorm, "cos_plant_vs_mean": cos, "slices": rows,
            "d": int(gf.size)}


def report(res: dict) -> str:
    lines = ["## Gradient quality at the tuner's start (`grad_quality.py`)", "",
             "Training problem of `bench_methods.py` (8 plants, 5 s, dt 5e-4, default cost), at the paper's gains.", ""]
    for rung, r in res.items():
        s = r["slices"]
        lines += [f"### {rung} (d = {s['d']})", ""]
        if "fd_exact" in r["fd"][0]:
            lines += ["The gradient is the smoothed surrogate's (`smooth_vdot`, `smooth_chat` = "
                      f"{rung.split('smooth ')[1]}); the slices below evaluate the *exact* cost.", "",
                      "Central differences of dJ/du(λ1) on one plant over the full 5 s, float64:", "",
                      "| relative step | FD (surrogate) | AD (surrogate) | relative error | FD (exact) | "
                      "surrogate AD vs exact FD |", "|---|---|---|---|---|---|"]
            lines += [f"| {x['rel_step']:.0e} | {x['fd']:.6g} | {x['ad']:.6g} | {x['rel_err']:.2e} | "
                      f"{x['fd_exact']:.6g} | {x['rel_err_exact']:.2e} |" for x in r["fd"]]
        else:
            lines += ["Central differences of dJ/du(λ1) on one plant over the full 5 s, float64:", "",
                      "| relative step | FD | AD | relative error |", "|---|---|---|---|"]
            lines += [f"| {x['rel_step']:.0e} | {x['fd']:.6g} | {x['ad']:.6g} | {x['rel_err']:.2e} |" for x in r["fd"]]
        c = np.asarray(s["cos_plant_vs_mean"])
        lines += ["", f"Per-plant gradient of log J vs the batch mean: cosine median {np.median(c):.2f}, "
                  f"min {c.min():.2f}, max {c.max():.2f}; |∇ mean log J| = {s['grad_norm_logJ']:.3g}.", "",
                  f"Slices (start: mean J = {s['J0']:.4g}, mean log J = {s['logJ0']:.3f}):", "",
                  "| η (step in u) | Δ mean log J along −ĝ | first-order prediction | best of 8 random directions | "
                  "mean J along −ĝ | best random mean J |", "|---|---|---|---|---|---|"]
        lines += [f"| {x['eta']:g} | {x['dlogJ_grad']:+.3f} | {x['dlogJ_predicted']:+.3g} | {x['dlogJ_best_random']:+.3f} | "
                  f"{x['mean_J_grad']:.4g} | {x['mean_J_best_random']:.4g} |" for x in s["slices"]]
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rungs", default="d10,d125")
    ap.add_argument("--smooth", default="0,0", help="VDOT,CHAT: smoothing widths of the surrogate (0,0: exact)")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()
    smooth = tuple(float(x) for x in args.smooth.split(","))
    res = json.loads(OUT.read_text()) if OUT.exists() else {}
    for rung in [] if args.report_only else args.rungs.split(","):
        res[_key(rung, smooth)] = {"fd": fd_table(rung, smooth), "slices": slices(rung, smooth)}
        OUT.write_text(json.dumps(res, indent=1) + "\n")
        print(f"{_key(rung, smooth)} done", flush=True)
    sys.path.insert(0, str(HERE))
    from _results import machine, write_section

    write_section("grad_quality", report(res).replace("\n\nTraining problem", f"\n\n{machine()}.\n\nTraining problem", 1))
    print(report(res))


if __name__ == "__main__":
    main()
