"""Backlash-like hysteresis (S-2): the exact monotone-segment update against the ODE (12).

The reference is a fine fixed-step RK4 integration (float64) of dphi/dt = ode_rhs(phi, v(t), v'(t))
with v(t) given analytically (so v' is exact) and the grid aligned with the turning points of v.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdsc import hysteresis

ALPHA, C, B1 = 6.0, 3.1635, 0.345  # eq. (75)
BOUND = (C - B1) / ALPHA  # 0.46975


def params():
    return hysteresis.Backlash(alpha=ALPHA, c=C, B1=B1)  # Python floats: weakly typed, follow x64


def _shape(tau, kind):
    """Monotone time profile g(tau) on [0, 1] with g(0) = 0, g(1) = 1, and g'(tau)."""
    if kind == "linear":
        return tau, jnp.ones_like(tau)
    # "cosine": zero speed at both ends, pi/2 peak: a genuinely rate-varying stroke
    return 0.5 * (1.0 - jnp.cos(jnp.pi * tau)), 0.5 * jnp.pi * jnp.sin(jnp.pi * tau)


@functools.partial(jax.jit, static_argnames=("kind", "n"))
def ode_path(phi0, turns, durations, kind="linear", n=800):
    """RK4 of eq. (12) along the piecewise-monotone path turns[0] -> turns[1] -> ...

    Piece j lasts durations[j]; inside it v = V_j + (V_{j+1} - V_j) g((t - t_j)/T_j).
    Returns (phi at every turning point (m+1,), phi at the mid-time of every piece (m,)).
    """
    p = params()

    def piece(phi, args):
        va, vb, T = args

        def v_and_vdot(t):  # t is local time in [0, T]
            g, dg = _shape(t / T, kind)
            return va + (vb - va) * g, (vb - va) * dg / T

        def f(t, ph):
            v, vd = v_and_vdot(t)
            return hysteresis.ode_rhs(ph, v, vd, p)

        h = T / n

        def rk4(i, ph):
            t = i * h
            k1 = f(t, ph)
            k2 = f(t + 0.5 * h, ph + 0.5 * h * k1)
            k3 = f(t + 0.5 * h, ph + 0.5 * h * k2)
            k4 = f(t + h, ph + h * k3)
            return ph + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)

        mid = jax.lax.fori_loop(0, n // 2, rk4, phi)
        end = jax.lax.fori_loop(n // 2, n, rk4, mid)
        return end, (end, mid)

    _, (ends, mids) = jax.lax.scan(piece, phi0, (turns[:-1], turns[1:], durations))
    return jnp.concatenate([jnp.reshape(phi0, (1,)), ends]), mids


M_PIECES = 12  # every ODE run is padded to this many pieces: one compile per profile kind


def run_ode(phi0, turns, durations, kind="linear"):
    """ode_path on a path padded with zero-length strokes (v' = 0, phi frozen) to M_PIECES."""
    turns = np.asarray(turns, dtype=np.float64)
    durations = np.asarray(durations, dtype=np.float64)
    m = turns.size - 1
    assert m <= M_PIECES
    turns_p = np.r_[turns, np.full(M_PIECES - m, turns[-1])]
    dur_p = np.r_[durations, np.ones(M_PIECES - m)]
    assert jax.config.jax_enable_x64
    ends, mids = ode_path(jnp.asarray(phi0, jnp.float64), jnp.asarray(turns_p), jnp.asarray(dur_p), kind=kind)
    assert ends.dtype == jnp.float64
    return ends[: m + 1], mids[:m]


def segment_path(phi0, turns, kind="linear"):
    """The same quantities from the exact update: u = phi - c v chained over the strokes."""
    p = params()
    turns = jnp.asarray(turns)
    u = phi0 - C * turns[0]
    ends, mids = [phi0], []
    g_mid = 0.5  # both profiles are at half the stroke at half the time
    for va, vb in zip(turns[:-1], turns[1:], strict=True):
        vm = va + (vb - va) * g_mid
        mids.append(hysteresis.output(hysteresis.segment(u, va, vm, p), vm, p))
        u = hysteresis.segment(u, va, vb, p)
        ends.append(hysteresis.output(u, vb, p))
    return jnp.stack(ends), jnp.stack(mids)


def _rel_close(a, b, rtol):
    a, b = np.asarray(a), np.asarray(b)
    scale = max(np.max(np.abs(b)), 1.0)
    np.testing.assert_allclose(a, b, rtol=0, atol=rtol * scale)


@pytest.mark.parametrize("kind", ["linear", "cosine"])
def test_segment_matches_ode_triangle_wave(kind):
    # triangle wave of amplitude 2 starting from v = 0, phi0 = 0: several strokes
    turns = np.array([0.0, 2.0, -2.0, 2.0, -2.0, 1.0, -0.5, 2.0])
    with jax.enable_x64(True):
        durations = np.abs(np.diff(turns)) / 1.5  # |v'| = 1.5 (linear profile)
        ode_end, ode_mid = run_ode(0.0, turns, durations, kind=kind)
        seg_end, seg_mid = segment_path(jnp.asarray(0.0), turns)
    _rel_close(seg_end, ode_end, 1e-9)
    _rel_close(seg_mid, ode_mid, 1e-9)
    # the loop is genuinely hysteretic: the same v = 2 is reached with different phi on the way up
    # only after the first stroke, afterwards the wave repeats (phi at v = +2 and v = -2 settle)
    assert abs(float(seg_end[1]) - float(seg_end[3])) < 1e-4
    assert abs(float(seg_end[2]) + float(seg_end[1])) < 1e-4  # odd symmetry of the settled loop


def test_segment_matches_ode_random_monotone_pieces():
    rng = np.random.default_rng(0)
    turns = np.cumsum(np.r_[0.3, rng.uniform(0.05, 1.5, 12) * np.where(np.arange(12) % 2, -1, 1)])
    phi0 = 0.4  # not on the envelope: the transient e^{-alpha |dv|} matters
    with jax.enable_x64(True):
        durations = rng.uniform(0.2, 2.0, 12)
        ode_end, ode_mid = run_ode(phi0, turns, durations, kind="cosine")
        seg_end, seg_mid = segment_path(jnp.asarray(phi0), turns)
    _rel_close(seg_end, ode_end, 1e-9)
    _rel_close(seg_mid, ode_mid, 1e-9)


def test_rate_independence():
    # the same path traversed at different speeds (and with a different speed profile) gives the
    # same phi at the same v: ODE vs ODE, no use of `segment`
    turns = [0.0, 1.7, -0.9, 1.2, -2.0, 0.5]
    with jax.enable_x64(True):
        slow = run_ode(0.1, turns, np.full(5, 3.0), kind="linear")
        fast = run_ode(0.1, turns, [0.2, 0.05, 0.4, 0.1, 0.3], kind="linear")
        other = run_ode(0.1, turns, np.full(5, 0.7), kind="cosine")
    for a, b in [(slow, fast), (slow, other)]:
        _rel_close(a[0], b[0], 1e-9)
        _rel_close(a[1], b[1], 1e-9)


def test_explicit_solution_13_by_quadrature():
    # eq. (13): d1(v) = (phi0 - c v0) e^{-alpha (v - v0) s} + e^{-alpha v s} int_{v0}^{v} (B1 - c) e^{alpha z s} dz
    p = params()
    with jax.enable_x64(True):
        for v0, v, phi0 in [(0.0, 2.0, 0.0), (1.0, -1.5, 3.5), (-0.5, 0.3, -2.0)]:
            s = np.sign(v - v0)
            z = np.linspace(v0, v, 20001)
            fz = (B1 - C) * np.exp(ALPHA * z * s)
            integral = np.sum(0.5 * (fz[1:] + fz[:-1]) * np.diff(z))  # trapezoid, error ~1e-9 relative
            d1 = (phi0 - C * v0) * np.exp(-ALPHA * (v - v0) * s) + np.exp(-ALPHA * v * s) * integral
            got = hysteresis.segment(jnp.asarray(phi0 - C * v0), jnp.asarray(v0), jnp.asarray(v), p)
            np.testing.assert_allclose(float(got), d1, rtol=1e-7)
            np.testing.assert_allclose(float(hysteresis.output(got, jnp.asarray(v), p)), C * v + d1, rtol=1e-7)


def test_long_stroke_limit_and_bound():
    p = params()
    assert float(hysteresis.bound(p)) == pytest.approx(0.46975, abs=1e-12)
    with jax.enable_x64(True):
        for u0 in (-3.0, 0.0, 0.3, 5.0):
            up = hysteresis.segment(jnp.asarray(u0), jnp.asarray(-1.0), jnp.asarray(9.0), p)
            down = hysteresis.segment(jnp.asarray(u0), jnp.asarray(4.0), jnp.asarray(-6.0), p)
            # u -> -sgn(dv) (c - B1)/alpha
            np.testing.assert_allclose(float(up), -BOUND, rtol=1e-12)
            np.testing.assert_allclose(float(down), BOUND, rtol=1e-12)
        # the ODE agrees on a long stroke (E = e^{-30})
        ode_end, _ = run_ode(0.0, [0.0, 5.0, 0.0], [2.0, 2.0])
        np.testing.assert_allclose(float(ode_end[1]) - C * 5.0, -BOUND, rtol=1e-8)
        np.testing.assert_allclose(float(ode_end[2]) - C * 0.0, BOUND * (1 - 2 * np.exp(-30.0)), rtol=1e-8)
    # |u| <= bound is invariant: random strokes from u = 0 never leave the band (float32)
    v = jnp.asarray(np.cumsum(np.random.default_rng(1).normal(scale=0.7, size=400)), jnp.float32)
    _, us = jax.lax.scan(lambda u, ab: (hysteresis.segment(u, ab[0], ab[1], p),) * 2,
                         jnp.asarray(0.0, jnp.float32), (v[:-1], v[1:]))
    assert us.dtype == jnp.float32
    assert float(jnp.max(jnp.abs(us))) <= BOUND * (1 + 1e-6)
    assert float(jnp.max(jnp.abs(us))) > 0.9 * BOUND  # and the band is actually approached


def test_semigroup_and_zero_stroke():
    p = params()
    with jax.enable_x64(True):
        rng = np.random.default_rng(2)
        u = jnp.asarray(rng.normal(size=20))
        abc = np.sort(rng.uniform(-3, 3, (20, 3)), axis=1) * rng.choice([-1, 1], (20, 1))  # monotone a->b->c
        a, b, c = (jnp.asarray(abc[:, i]) for i in range(3))
        one = hysteresis.segment(u, a, c, p)
        two = hysteresis.segment(hysteresis.segment(u, a, b, p), b, c, p)
        np.testing.assert_allclose(one, two, rtol=1e-13, atol=1e-15)
        assert float(hysteresis.segment(jnp.asarray(0.37), jnp.asarray(1.2), jnp.asarray(1.2), p)) == 0.37
        # tiny strokes: first order in |dv| (expm1 keeps this accurate), du/dv = -alpha s u + (B1 - c)
        for dv in (1e-9, -1e-9):
            du = float(hysteresis.segment(jnp.asarray(0.2), jnp.asarray(0.5), jnp.asarray(0.5 + dv), p)) - 0.2
            np.testing.assert_allclose(du / dv, -ALPHA * np.sign(dv) * 0.2 + (B1 - C), rtol=1e-6)
    # broadcasting and finite gradients (also at dv = 0)
    u = hysteresis.segment(jnp.zeros(3), jnp.zeros(3), jnp.asarray([-1.0, 0.0, 1.0]), p)
    assert u.shape == (3,)
    g = jax.grad(lambda vb: hysteresis.segment(jnp.asarray(0.1), jnp.asarray(0.0), vb, p))
    assert np.isfinite(float(g(jnp.asarray(0.0)))) and np.isfinite(float(g(jnp.asarray(0.5))))


def test_ode_rhs_by_hand():
    p = params()
    # alpha |v'| (c v - phi) + B1 v' at phi = 1, v = 0.5, v' = -2
    expect = ALPHA * 2.0 * (C * 0.5 - 1.0) + B1 * (-2.0)
    with jax.enable_x64(True):
        np.testing.assert_allclose(float(hysteresis.ode_rhs(jnp.asarray(1.0), jnp.asarray(0.5),
                                                            jnp.asarray(-2.0), p)), expect, rtol=1e-14)
