"""What a researcher writes instead of jaxdsc: the ``yue2017`` closed loop in plain NumPy.

A straight port of the closed loop that ``jaxdsc.sim.step`` integrates (S-7, S-9), written the
way one would port it from MATLAB, in two flavours:

* :func:`simulate_scalar` — one trajectory, Python floats and ``math`` only (state as a list of 25
  floats, the delay history as Python lists).  Loop over trajectories to get a batch.
* :func:`simulate_vectorized` — NumPy arrays of shape (B,) for every state component (the state is a
  (25, B) array, the ring buffer (4, L, B)); the time loop runs in Python.

Both integrate the *same* equations with the *same* numerics as jaxdsc, so that the benchmark
compares implementations, not methods:

* plant (74) with the delays of S-7.2 (d_12 = max(0, 0.2 - 0.5 sin t), A5), the fuzzy observer (15),
  the DSC controller (54)-(56) with the filter (50), the adaptive laws (60)-(61) and the ĉ projection
  of S-8 (freeze in the right-hand side, clamp after every step);
* the exact backlash segment update of S-2 (u = φ - c v kept at the nodes, φ_stage = c v_stage +
  H(u_k, v_k -> v_stage));
* fixed-step classical RK4 at step ``dt``; the delayed signals (x_1, x_2, F_1, F_2) in a ring buffer of
  ``ceil(max_delay/dt) + 3`` nodes, written at the start of each step and read by linear interpolation
  at every stage time, a read inside the current step interpolated between node t_k and the stage value
  (S-9); distributed delays as F(t) - F(t - d) of the cumulative integrals F_1 = ∫ m_1, F_2 = ∫ m_2.

Not ported (simulator infrastructure, not the closed loop): divergence detection and freezing, and the
cost integrals other than ∫ z_1² dt.  Everything is float64.  The numbers (gains, plant coefficients,
initial values, rules) are read from a jaxdsc ``Scenario`` by :func:`params_from_scenario`; the
*structure* (the right-hand sides of (74)) is hard-coded, as in a hand port.

This module lives in ``benchmarks/`` on purpose: it is a baseline, not part of the package.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

N_STATE = 25  # x1 x2 F1 F2 xh1 xh2 alpha1 beta eps omega c_hat theta1(7) theta2(7)  (S-9)
_COEFFS = (
    "a_f1", "a_f2", "a_h1", "a_h2", "a_m1", "a_m2", "d11_off", "d11_amp", "d12_off", "d12_amp",
    "d21_off", "d21_amp", "d22_off", "d22_amp",
)


# ----------------------------------------------------------------------------------------------
# numbers from a jaxdsc Scenario
# ----------------------------------------------------------------------------------------------


def params_from_scenario(sc: Any) -> dict[str, Any]:
    """All numbers of a ``yue2017``-structured scenario (one, or stacked with a leading batch axis)
    as float64 NumPy arrays with a leading batch axis B, plus the static settings.

    Keys: plant coefficients of :data:`_COEFFS`; alpha_h, c_h, B1 (hysteresis (75)); gains lam (B, 2),
    tau (B,), gamma (B, 2), sigma_theta (B, 2), sigma_omega, sigma_beta, sigma_c, sigma_eps, kappa, ell,
    K (B, 2), c_min, a = 16 ς ε ||P||_2² (B,); initial values x0, history, x_hat0 (B, 2), theta0 (B, 2, Q),
    beta0, eps0, omega0, c0, phi0; reference amp/freq/phase (B, m), offset; static: centres, widths (Q,),
    dt, t_final, stride, projection, max_delay, B.
    """
    from jaxdsc.plants import YUE2017_PLANT

    same = ("n", "f", "h", "delayed_states", "discrete_delays", "m", "dist_rows", "distributed_delays")
    if any(getattr(sc.plant, a) != getattr(YUE2017_PLANT, a) for a in same) or sc.rules.n_rules < 1:
        raise ValueError("numpy_baseline ports only the structure of the yue2017 plant (74) (max_delay may differ)")
    x0 = np.asarray(sc.x0, np.float64)
    B = 1 if x0.ndim == 1 else x0.shape[0]

    def arr(a: Any, shape: tuple[int, ...] = ()) -> np.ndarray:
        return np.broadcast_to(np.asarray(a, np.float64), (B,) + shape).copy()

    g, ini, ref = sc.gains, sc.init, sc.reference
    q = sc.rules.n_rules
    P = arr(g.P, (2, 2))
    p_norm_sq = np.linalg.eigvalsh(0.5 * (P + np.swapaxes(P, -1, -2))).max(axis=-1) ** 2  # ||P||_2² (A20)
    m = np.shape(ref.amplitude)[-1]
    out: dict[str, Any] = {k: arr(sc.params.coeffs[k]) for k in _COEFFS}
    hp = sc.params.hysteresis
    out.update(
        alpha_h=arr(hp.alpha), c_h=arr(hp.c), B1=arr(hp.B1),
        lam=arr(g.lam, (2,)), tau=arr(g.tau, (1,))[:, 0], gamma=arr(g.gamma, (2,)),
        sigma_theta=arr(g.sigma_theta, (2,)), sigma_omega=arr(g.sigma_omega, (1,))[:, 0],
        sigma_beta=arr(g.sigma_beta), sigma_c=arr(g.sigma_c), sigma_eps=arr(g.sigma_eps),
        kappa=arr(g.kappa), ell=arr(g.ell), K=arr(g.K, (2,)), c_min=arr(g.c_min),
        a=16.0 * arr(g.varsigma) * arr(g.eps) * p_norm_sq,  # coefficient of ĉ v² in (60)
        x0=arr(sc.x0, (2,)), history=arr(sc.history, (2,)), x_hat0=arr(ini.x_hat0, (2,)),
        theta0=arr(ini.theta0, (2, q)), beta0=arr(ini.beta0), eps0=arr(ini.eps0),
        omega0=arr(ini.omega0, (1,))[:, 0], c0=arr(ini.c0), phi0=arr(ini.phi0),
        amp=arr(ref.amplitude, (m,)), freq=arr(ref.frequency, (m,)), phase=arr(ref.phase, (m,)),
        offset=arr(ref.offset),
        centres=np.asarray(sc.rules.centres, np.float64), widths=np.asarray(sc.rules.widths, np.float64),
        dt=float(sc.config.dt), t_final=float(sc.config.t_final), stride=int(sc.config.stride),
        projection=bool(sc.config.projection), max_delay=float(sc.plant.max_delay), B=B,
    )
    return out


def buffer_length(max_delay: float, dt: float) -> int:
    """Ring-buffer nodes covering ``max_delay`` (same rule as jaxdsc.delay.buffer_length)."""
    return int(math.ceil(max_delay / dt - 1e-9)) + 3


def select(p: dict[str, Any], i: int) -> dict[str, Any]:
    """Trajectory ``i`` of a batch of parameters, as Python floats / lists (for the scalar flavour)."""
    out: dict[str, Any] = {}
    for k, v in p.items():
        if isinstance(v, np.ndarray) and k not in ("centres", "widths"):
            out[k] = v[i].tolist()
        elif isinstance(v, np.ndarray):
            out[k] = v.tolist()
        else:
            out[k] = v
    return out


# ----------------------------------------------------------------------------------------------
# flavour (b): vectorised over the batch, time loop in Python
# ----------------------------------------------------------------------------------------------


def _basis_vec(xs: list[np.ndarray], a: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Normalised fuzzy basis (5), rule l on every input (S-4): inputs (B,) each -> (Q, B).

    Log-weights -1/2 Σ_j ((x_j - a_l)/s_l)², max-shifted (softmax form of S-4)."""
    lw = 0.0
    for x in xs:
        lw = lw - 0.5 * ((x[None, :] - a[:, None]) / s[:, None]) ** 2
    e = np.exp(lw - lw.max(axis=0, keepdims=True))
    return e / e.sum(axis=0, keepdims=True)


def _control_vec(p: dict[str, Any], s: np.ndarray, t: float, init: bool = False) -> tuple[np.ndarray, dict[str, Any]]:
    """v of (56) and the intermediate signals for state array s (25, B) at time t."""
    x1, xh1, xh2, al, beta, eps, om, c = s[0], s[4], s[5], s[6], s[7], s[8], s[9], s[10]
    th1, th2 = s[11:18], s[18:25]
    arg = p["freq"] * t + p["phase"]  # (B, m)
    yr = p["offset"] + (p["amp"] * np.sin(arg)).sum(axis=1)
    yrd = (p["amp"] * p["freq"] * np.cos(arg)).sum(axis=1)
    a, w = p["centres"], p["widths"]
    e1 = x1 - xh1  # y - x̂_1
    psi1 = _basis_vec([xh1], a, w)  # ψ_1(x̂_1)
    psi2 = _basis_vec([xh1, xh2], a, w)  # ψ_2(x̂_1, x̂_2)
    tp1 = (th1 * psi1).sum(axis=0)
    tp2 = (th2 * psi2).sum(axis=0)
    z1 = x1 - yr
    psiz = _basis_vec([z1, x1], a, w)  # ψ_Z(z_1, y) (A19)
    pzs = (psiz * psiz).sum(axis=0)
    kap = p["kappa"]
    lam, K = p["lam"], p["K"]
    ad = -lam[:, 0] * z1 - tp1 - beta / (2.0 * p["ell"] ** 2) * pzs * z1 - 0.5 * z1 - eps * np.tanh(z1 / kap) + yrd  # (54)
    alpha = ad if init else al
    adot = (ad - alpha) / p["tau"]  # (50)
    z2 = xh2 - alpha
    N = -lam[:, 1] * z2 - z1 + adot - K[:, 1] * e1 - om * np.tanh(z2 / kap) - tp2  # bracket of (56)
    v = N / c
    return v, dict(e1=e1, psi1=psi1, psi2=psi2, tp1=tp1, tp2=tp2, z1=z1, z2=z2, pzs=pzs, ad=ad, adot=adot)


def _read_vec(buf: np.ndarray, k: int, lag: np.ndarray, frac: float, node: np.ndarray, stage: np.ndarray,
              rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Delayed values at t_k + frac h - lag h (S-9): buf (S, L, B), lag/node/stage (S, B) -> (S, B)."""
    L = buf.shape[1]
    q = frac - lag  # position relative to node k, in steps
    w_in = np.clip(q, 0.0, None) / frac if frac > 0 else np.zeros_like(q)
    val_in = node * (1.0 - w_in) + stage * w_in  # inside the current step: node k -> stage value
    qn = np.clip(q, -(L - 2), 0.0)
    jf = np.floor(qn)
    w = qn - jf
    j = jf.astype(np.int64)
    i0 = (k + j) % L
    i1 = (k + j + 1) % L
    val_out = buf[rows, i0, cols] * (1.0 - w) + buf[rows, i1, cols] * w
    return np.where(q >= 0.0, val_in, val_out)


def _hyst_vec(u: np.ndarray, va: np.ndarray, vb: np.ndarray, p: dict[str, Any]) -> np.ndarray:
    """Exact backlash update u = φ - c v over the monotone stroke va -> vb (S-2)."""
    dv = vb - va
    ome = -np.expm1(-p["alpha_h"] * np.abs(dv))
    return u * (1.0 - ome) + np.sign(dv) * (p["B1"] - p["c_h"]) / p["alpha_h"] * ome


def _deriv_vec(p: dict[str, Any], s: np.ndarray, t: float, frac: float, k: int, buf: np.ndarray, node: np.ndarray,
               u_ref: np.ndarray, v_ref: np.ndarray, rows: np.ndarray, cols: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """ds/dt (25, B) at one RK stage; also v, u at the stage and z_1."""
    dt = p["dt"]
    x1, x2, F1, F2 = s[0], s[1], s[2], s[3]
    st = math.sin(t)
    lag = np.stack([
        p["d11_off"] + p["d11_amp"] * st,  # d_11
        np.maximum(0.0, p["d12_off"] - p["d12_amp"] * st),  # d_12, clipped at 0 (A5)
        p["d21_off"] - p["d21_amp"] * st,  # d_21
        p["d22_off"] + p["d22_amp"] * st,  # d_22
    ]) / dt
    sig = _read_vec(buf, k, lag, frac, node, s[0:4], rows, cols)
    v, ax = _control_vec(p, s, t)
    u = _hyst_vec(u_ref, v_ref, v, p)
    phi = p["c_h"] * v + u  # (13)
    d = np.empty_like(s)
    # plant (74): distributed delays as F(t) - F(t - d), F' = m
    d[0] = x2 - p["a_f1"] * np.exp(-x1 * x1) - p["a_h1"] * np.sin(sig[0]) + (F1 - sig[2])
    d[1] = phi - p["a_f2"] * np.cos(x1 * x2) - p["a_h2"] * sig[1] + (F2 - sig[3])
    d[2] = -p["a_m1"] * x1
    d[3] = -p["a_m2"] * np.sin(x1)
    # observer (15)
    K = p["K"]
    d[4] = s[5] + ax["tp1"] + K[:, 0] * ax["e1"]
    d[5] = s[10] * v + ax["tp2"] + K[:, 1] * ax["e1"]
    d[6] = ax["adot"]  # DSC filter (50)
    z1, z2 = ax["z1"], ax["z2"]
    kap = p["kappa"]
    d[7] = ax["pzs"] * z1 * z1 - p["sigma_beta"] * s[7]  # β̂ (60)
    d[8] = z1 * np.tanh(z1 / kap) - p["sigma_eps"] * s[8]  # ε̂ (60)
    d[9] = z2 * np.tanh(z2 / kap) - p["sigma_omega"] * s[9]  # ω̂ (61)
    c = s[10]
    rc = -p["a"] * c * v * v - p["sigma_c"] * (c - p["c0"])  # ĉ (60)
    if p["projection"]:
        rc = np.where((c <= p["c_min"]) & (rc < 0), 0.0, rc)  # S-8
    d[10] = rc
    g, sg = p["gamma"], p["sigma_theta"]
    d[11:18] = g[:, 0] * z1 * ax["psi1"] - sg[:, 0] * s[11:18]  # θ̂_1 (61)
    d[18:25] = g[:, 1] * z2 * ax["psi2"] - sg[:, 1] * s[18:25]  # θ̂_2 (61)
    return d, v, u, z1


def init_vectorized(p: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Initial state (25, B), u, v_prev (B,) and ring buffer (4, L, B) (S-7.4, A11, S-9)."""
    B = p["B"]
    s = np.zeros((N_STATE, B))
    s[0:2] = p["x0"].T
    s[4:6] = p["x_hat0"].T
    s[7], s[8], s[9], s[10] = p["beta0"], p["eps0"], p["omega0"], p["c0"]
    s[11:18] = p["theta0"][:, 0].T
    s[18:25] = p["theta0"][:, 1].T
    _, ax = _control_vec(p, s, 0.0, init=True)
    s[6] = ax["ad"]  # α_1(0) = α_{1,d}(0) (51)
    v0, _ = _control_vec(p, s, 0.0)
    u0 = p["phi0"] - p["c_h"] * v0  # φ(v(0)) = φ_0 (A11)
    L = buffer_length(p["max_delay"], p["dt"])
    node = np.arange(L)
    t_node = np.where(node == 0, 0, node - L) * p["dt"]  # column i holds node i - L, column 0 node 0
    h = p["history"]
    hist = np.stack([h[:, 0], h[:, 1], np.zeros(B), np.zeros(B)])  # x_1, x_2, F_1, F_2 before t = 0
    slope = np.stack([np.zeros(B), np.zeros(B), -p["a_m1"] * h[:, 0], -p["a_m2"] * np.sin(h[:, 0])])  # F(s) = s m
    buf = hist[:, None, :] + slope[:, None, :] * t_node[None, :, None]
    return s, u0, v0.copy(), buf


def simulate_vectorized(p: dict[str, Any], steps: int | None = None, record: bool = True) -> dict[str, np.ndarray]:
    """Run the batch p (see :func:`params_from_scenario`) for ``steps`` RK4 steps (default t_final/dt).

    Returns iz1 (B,) = ∫ z_1² dt (left-point rule, as jaxdsc), state (25, B) at the end, and with
    ``record`` also t (R,), y (B, R), v (B, R) every ``stride`` steps (R = steps // stride + 1).
    """
    h = p["dt"]
    steps = int(round(p["t_final"] / h)) if steps is None else int(steps)
    stride = p["stride"]
    s, u, v_prev, buf = init_vectorized(p)
    B = p["B"]
    rows = np.arange(4)[:, None]
    cols = np.arange(B)[None, :]
    iz1 = np.zeros(B)
    c_min = p["c_min"]
    ys, vs, ts = [], [], []

    def rec(k: int) -> None:
        t = k * h
        vv, _ = _control_vec(p, s, t)
        ts.append(t)
        ys.append(s[0].copy())
        vs.append(vv)

    if record:
        rec(0)
    for k in range(steps):
        t = k * h
        node = s[0:4].copy()
        buf[:, k % buf.shape[1], :] = node  # write first, then read
        k1, v_k, u_k, z1 = _deriv_vec(p, s, t, 0.0, k, buf, node, u, v_prev, rows, cols)
        k2, _, _, _ = _deriv_vec(p, s + (0.5 * h) * k1, t + 0.5 * h, 0.5, k, buf, node, u_k, v_k, rows, cols)
        k3, _, _, _ = _deriv_vec(p, s + (0.5 * h) * k2, t + 0.5 * h, 0.5, k, buf, node, u_k, v_k, rows, cols)
        k4, _, _, _ = _deriv_vec(p, s + h * k3, t + h, 1.0, k, buf, node, u_k, v_k, rows, cols)
        s = s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if p["projection"]:
            s[10] = np.maximum(s[10], c_min)  # clamp ĉ after the step (S-8)
        iz1 += h * z1 * z1
        u, v_prev = u_k, v_k
        if record and (k + 1) % stride == 0:
            rec(k + 1)
    out = {"iz1": iz1, "state": s}
    if record:
        out.update(t=np.asarray(ts), y=np.stack(ys, axis=1), v=np.stack(vs, axis=1))
    return out


# ----------------------------------------------------------------------------------------------
# flavour (a): one trajectory, Python floats
# ----------------------------------------------------------------------------------------------


def _basis(xs: tuple[float, ...], a: list[float], w: list[float]) -> list[float]:
    """Normalised fuzzy basis (5) of one input vector (S-4), max-shifted softmax of the log-weights."""
    lw = []
    for al, sl in zip(a, w, strict=True):
        acc = 0.0
        for x in xs:
            r = (x - al) / sl
            acc -= 0.5 * r * r
        lw.append(acc)
    m = max(lw)
    e = [math.exp(li - m) for li in lw]
    tot = sum(e)
    return [ei / tot for ei in e]


def _control(p: dict[str, Any], s: list[float], t: float, init: bool = False) -> tuple[float, tuple]:
    """v of (56) and the intermediate signals, one trajectory."""
    x1, xh1, xh2, al, beta, eps, om, c = s[0], s[4], s[5], s[6], s[7], s[8], s[9], s[10]
    yr = p["offset"]
    yrd = 0.0
    for am, fr, ph in zip(p["amp"], p["freq"], p["phase"], strict=True):
        yr += am * math.sin(fr * t + ph)
        yrd += am * fr * math.cos(fr * t + ph)
    a, w = p["centres"], p["widths"]
    e1 = x1 - xh1
    psi1 = _basis((xh1,), a, w)
    psi2 = _basis((xh1, xh2), a, w)
    tp1 = sum(th * ps for th, ps in zip(s[11:18], psi1, strict=True))
    tp2 = sum(th * ps for th, ps in zip(s[18:25], psi2, strict=True))
    z1 = x1 - yr
    psiz = _basis((z1, x1), a, w)
    pzs = sum(ps * ps for ps in psiz)
    kap = p["kappa"]
    lam, K = p["lam"], p["K"]
    ad = -lam[0] * z1 - tp1 - beta / (2.0 * p["ell"] ** 2) * pzs * z1 - 0.5 * z1 - eps * math.tanh(z1 / kap) + yrd  # (54)
    alpha = ad if init else al
    adot = (ad - alpha) / p["tau"]  # (50)
    z2 = xh2 - alpha
    N = -lam[1] * z2 - z1 + adot - K[1] * e1 - om * math.tanh(z2 / kap) - tp2  # (56)
    return N / c, (e1, psi1, psi2, tp1, tp2, z1, z2, pzs, ad, adot)


def _read(buf: list[list[float]], k: int, lag: float, frac: float, node: float, stage: float) -> float:
    """One delayed value at t_k + frac h - lag h from one ring buffer row (S-9)."""
    L = len(buf)
    q = frac - lag
    if q >= 0.0:  # inside the current step: between node k and the stage value
        w_in = q / frac if frac > 0 else 0.0
        return node * (1.0 - w_in) + stage * w_in
    qn = max(q, -(L - 2))
    j = math.floor(qn)
    w = qn - j
    return buf[(k + j) % L] * (1.0 - w) + buf[(k + j + 1) % L] * w


def _deriv(p: dict[str, Any], s: list[float], t: float, frac: float, k: int, buf: list[list[float]],
           node: list[float], u_ref: float, v_ref: float) -> tuple[list[float], float, float, float]:
    """ds/dt (25 floats) at one RK stage; also v, u at the stage and z_1."""
    dt = p["dt"]
    x1, x2, F1, F2 = s[0], s[1], s[2], s[3]
    st = math.sin(t)
    d11 = p["d11_off"] + p["d11_amp"] * st
    d12 = max(0.0, p["d12_off"] - p["d12_amp"] * st)  # A5
    d21 = p["d21_off"] - p["d21_amp"] * st
    d22 = p["d22_off"] + p["d22_amp"] * st
    xd1 = _read(buf[0], k, d11 / dt, frac, node[0], x1)
    xd2 = _read(buf[1], k, d12 / dt, frac, node[1], x2)
    Fd1 = _read(buf[2], k, d21 / dt, frac, node[2], F1)
    Fd2 = _read(buf[3], k, d22 / dt, frac, node[3], F2)
    v, (e1, psi1, psi2, tp1, tp2, z1, z2, pzs, _, adot) = _control(p, s, t)
    dv = v - v_ref  # exact backlash segment (S-2)
    ome = -math.expm1(-p["alpha_h"] * abs(dv))
    sgn = (dv > 0) - (dv < 0)
    u = u_ref * (1.0 - ome) + sgn * (p["B1"] - p["c_h"]) / p["alpha_h"] * ome
    phi = p["c_h"] * v + u
    c = s[10]
    kap = p["kappa"]
    K = p["K"]
    rc = -p["a"] * c * v * v - p["sigma_c"] * (c - p["c0"])  # (60)
    if p["projection"] and c <= p["c_min"] and rc < 0:
        rc = 0.0  # S-8
    g1, g2 = p["gamma"]
    s1, s2 = p["sigma_theta"]
    d = [
        x2 - p["a_f1"] * math.exp(-x1 * x1) - p["a_h1"] * math.sin(xd1) + (F1 - Fd1),  # (74)
        phi - p["a_f2"] * math.cos(x1 * x2) - p["a_h2"] * xd2 + (F2 - Fd2),
        -p["a_m1"] * x1,
        -p["a_m2"] * math.sin(x1),
        s[5] + tp1 + K[0] * e1,  # observer (15)
        c * v + tp2 + K[1] * e1,
        adot,  # (50)
        pzs * z1 * z1 - p["sigma_beta"] * s[7],  # (60)
        z1 * math.tanh(z1 / kap) - p["sigma_eps"] * s[8],
        z2 * math.tanh(z2 / kap) - p["sigma_omega"] * s[9],  # (61)
        rc,
    ]
    d += [g1 * z1 * ps - s1 * th for ps, th in zip(psi1, s[11:18], strict=True)]  # θ̂_1 (61)
    d += [g2 * z2 * ps - s2 * th for ps, th in zip(psi2, s[18:25], strict=True)]  # θ̂_2 (61)
    return d, v, u, z1


def simulate_scalar(p: dict[str, Any], steps: int | None = None, record: bool = True) -> dict[str, Any]:
    """One trajectory (``p`` from :func:`select`) for ``steps`` RK4 steps; same outputs as
    :func:`simulate_vectorized` without the batch axis (lists)."""
    h = p["dt"]
    steps = int(round(p["t_final"] / h)) if steps is None else int(steps)
    stride = p["stride"]
    s = [0.0] * N_STATE
    s[0], s[1] = p["x0"]
    s[4], s[5] = p["x_hat0"]
    s[7], s[8], s[9], s[10] = p["beta0"], p["eps0"], p["omega0"], p["c0"]
    s[11:18] = p["theta0"][0]
    s[18:25] = p["theta0"][1]
    s[6] = _control(p, s, 0.0, init=True)[1][8]  # α_1(0) = α_{1,d}(0) (51)
    v_prev, _ = _control(p, s, 0.0)
    u = p["phi0"] - p["c_h"] * v_prev  # (A11)
    L = buffer_length(p["max_delay"], h)
    h1, h2 = p["history"]
    sl1, sl2 = -p["a_m1"] * h1, -p["a_m2"] * math.sin(h1)
    t_node = [0.0] + [(i - L) * h for i in range(1, L)]
    buf = [[h1] * L, [h2] * L, [sl1 * tn for tn in t_node], [sl2 * tn for tn in t_node]]
    iz1 = 0.0
    ts, ys, vs = [], [], []
    if record:
        ts.append(0.0)
        ys.append(s[0])
        vs.append(v_prev)
    c_min = p["c_min"]
    for k in range(steps):
        t = k * h
        node = s[0:4]
        col = k % L
        for r in range(4):
            buf[r][col] = node[r]  # write first, then read
        k1, v_k, u_k, z1 = _deriv(p, s, t, 0.0, k, buf, node, u, v_prev)
        k2 = _deriv(p, [a + 0.5 * h * b for a, b in zip(s, k1, strict=True)], t + 0.5 * h, 0.5, k, buf, node, u_k, v_k)[0]
        k3 = _deriv(p, [a + 0.5 * h * b for a, b in zip(s, k2, strict=True)], t + 0.5 * h, 0.5, k, buf, node, u_k, v_k)[0]
        k4 = _deriv(p, [a + h * b for a, b in zip(s, k3, strict=True)], t + h, 1.0, k, buf, node, u_k, v_k)[0]
        h6 = h / 6.0
        s = [a + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4, strict=True)]
        if p["projection"] and s[10] < c_min:
            s[10] = c_min  # S-8
        iz1 += h * z1 * z1
        u, v_prev = u_k, v_k
        if record and (k + 1) % stride == 0:
            ts.append((k + 1) * h)
            ys.append(s[0])
            vs.append(_control(p, s, (k + 1) * h)[0])
    out: dict[str, Any] = {"iz1": iz1, "state": s}
    if record:
        out.update(t=ts, y=ys, v=vs)
    return out


def simulate_scalar_batch(p: dict[str, Any], steps: int | None = None, record: bool = True) -> dict[str, np.ndarray]:
    """Flavour (a) over a batch: a Python loop over trajectories (outputs stacked like the vectorised one)."""
    runs = [simulate_scalar(select(p, i), steps, record) for i in range(p["B"])]
    out = {"iz1": np.array([r["iz1"] for r in runs]), "state": np.array([r["state"] for r in runs]).T}
    if record:
        out.update(t=np.asarray(runs[0]["t"]), y=np.array([r["y"] for r in runs]), v=np.array([r["v"] for r in runs]))
    return out
