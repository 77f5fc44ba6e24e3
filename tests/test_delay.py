"""Delay line (S-9): ring buffer driven the way the simulator drives it, against closed forms.

At every step k the node sample at t_k is written first, then the buffer is read at the RK stage
fractions c in {0, 0.5, 1} (stage time t_s = t_k + c h, delay evaluated at t_s), exactly as
``sim.step`` does.  Signals (exact values are fed at nodes and stages):

  0: y(t) = sin t for t >= 0, 0 before        (constant pre-history 0)
  1: F(t) = 1 - cos t = int_0^t sin for t >= 0, 0 before   (cumulative integral of signal 0)
  2: g(t) = 2 + 3 t for all t                  (pre-history with a slope: init_buffer(slopes=...))

Linear interpolation of a C^2 function has error <= h^2/8 max|f''| (|f''| <= 1 for sin, cos),
and is exact for the linear g.  Node 0 coincides with the kink of y and F at t = 0.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdsc import delay

HIST = np.array([0.0, 0.0, 2.0])
SLOPES = np.array([0.0, 0.0, 3.0])
FRACS = (0.0, 0.5, 1.0)


N_STEPS = 480  # every run has this many steps (one compile per ring-buffer length)
L_DEFAULT = 64  # >= buffer_length(1.4, 0.025) = 59; the buffer-length test uses the exact lengths


def signals(t):
    t = np.asarray(t, dtype=np.float64)
    pos = t >= 0
    return np.stack([np.where(pos, np.sin(t), 0.0), np.where(pos, 1.0 - np.cos(t), 0.0), 2.0 + 3.0 * t], axis=-1)


def delays_paper(t):
    """d_11 = 1 + 0.4 sin t for y, d_21 = 1 - 0.4 sin t for F, 1 + 0.4 sin t for g (S-7.2)."""
    return np.stack([1.0 + 0.4 * np.sin(t), 1.0 - 0.4 * np.sin(t), 1.0 + 0.4 * np.sin(t)], axis=-1)


def constant_delay(d):
    return lambda t: np.full(np.shape(t) + (3,), float(d))


@functools.partial(jax.jit, static_argnames=("length",))
def drive(h, node_vals, stage_vals, lags, length):
    """The simulator's use of the delay line: per step k write node k, then read at c = 0, 0.5, 1.

    node_vals (N, S) exact values at t_k; stage_vals (N, 3, S) at t_k + c h; lags (N, 3, S) = d(t_s)/h.
    Returns the reads (N, 3, S).
    """
    buf = delay.init_buffer(jnp.asarray(HIST), length, h, jnp.asarray(SLOPES))

    def body(buf, xs):
        k, node, stage, lag = xs
        buf = delay.write(buf, k, node)  # write first, then read
        outs = [delay.read(buf, k, lag[i], c, node, stage[i]) for i, c in enumerate(FRACS)]
        return buf, jnp.stack(outs)

    _, out = jax.lax.scan(body, buf, (jnp.arange(node_vals.shape[0]), node_vals, stage_vals, lags))
    return out


def run(h, delay_fn, length=L_DEFAULT, n_steps=N_STEPS):
    """Returns stage times (N, 3), reads (N, 3, S) and delays (N, 3, S)."""
    ts = np.arange(n_steps)[:, None] * h + np.asarray(FRACS) * h
    d = delay_fn(ts)
    assert np.all(d <= (length - 3) * h + 1e-12), "test set-up: buffer too short for the delay"
    with jax.enable_x64(True):
        out = drive(jnp.asarray(h), jnp.asarray(signals(ts[:, 0])), jnp.asarray(signals(ts)),
                    jnp.asarray(d / h), length=length)
        assert out.dtype == jnp.float64
    return ts, np.asarray(out), d


def exact_delayed(ts, d):
    """(exact y(t-d), exact int_{t-d}^t y = F(t) - F(t-d), exact g(t-d)) with the pre-history."""
    ex = signals(ts[..., None] - d)
    return ex[..., 0, 0], signals(ts)[..., 1] - ex[..., 1, 1], ex[..., 2, 2]


def test_buffer_length_by_hand():
    assert delay.buffer_length(0.7, 0.1) == 10  # ceil(7) + 3, despite 0.7/0.1 = 6.999...
    assert delay.buffer_length(1.4, 0.01) == 143
    assert delay.buffer_length(1.0, 0.3) == 7  # ceil(3.33) + 3
    assert delay.buffer_length(0.0, 0.01) == 3


def test_init_buffer_layout():
    with jax.enable_x64(True):
        L, h = 6, 0.25
        buf = np.asarray(delay.init_buffer(jnp.asarray(HIST), L, h, jnp.asarray(SLOPES)))
        assert buf.shape == (3, L)
        node = np.array([0, -5, -4, -3, -2, -1])  # column i holds node i - L, column 0 node 0
        np.testing.assert_allclose(buf, HIST[:, None] + SLOPES[:, None] * node * h, rtol=1e-15)
        # without slopes: constant history; write puts node k in column k mod L
        buf = delay.init_buffer(jnp.asarray([1.5]), L, h)
        np.testing.assert_array_equal(np.asarray(buf), np.full((1, L), 1.5))
        buf = delay.write(buf, jnp.asarray(13), jnp.asarray([7.0]))
        np.testing.assert_array_equal(np.asarray(buf)[0], [1.5, 7.0, 1.5, 1.5, 1.5, 1.5])


def test_discrete_and_distributed_paper_delays():
    h = 0.05  # 480 steps: t in [0, 24]
    ts, out, d = run(h, delays_paper)
    y_ex, int_ex, g_ex = exact_delayed(ts, d)
    bound = h**2 / 8 * (1 + 1e-9) + 1e-14
    # discrete delay: y(t - d(t)), d = 1 + 0.4 sin t
    err_y = np.abs(out[..., 0] - y_ex)
    assert err_y.max() <= bound
    assert err_y.max() > 0.1 * bound  # the bound is attained in order of magnitude (not trivially exact)
    # pre-history reads return exactly the constant history
    pre = (ts - d[..., 0]) < 0
    assert pre.sum() > 30 and np.all(out[..., 0][pre] == 0.0)
    # distributed delay: int_{t-d}^{t} sin = F(t) - F(t-d) = cos(t-d) - cos t once t - d >= 0
    integral = signals(ts)[..., 1] - out[..., 1]
    assert np.abs(integral - int_ex).max() <= bound
    late = (ts - d[..., 1]) >= 0
    np.testing.assert_allclose(integral[late], (np.cos(ts - d[..., 1]) - np.cos(ts))[late], rtol=0, atol=bound)
    np.testing.assert_allclose(integral[~late], (1.0 - np.cos(ts))[~late], rtol=0, atol=1e-14)  # window hits t < 0
    # linear signal with sloped pre-history: exact, before and after t = 0
    np.testing.assert_allclose(out[..., 2], g_ex, rtol=0, atol=1e-12)
    assert np.any((ts - d[..., 2]) < 0)


def test_interpolation_error_is_second_order():
    errs = []
    for h in (0.1, 0.05, 0.025):
        ts, out, d = run(h, delays_paper)
        y_ex, int_ex, _ = exact_delayed(ts, d)
        errs.append(max(np.abs(out[..., 0] - y_ex).max(), np.abs(signals(ts)[..., 1] - out[..., 1] - int_ex).max()))
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all((ratios > 3.2) & (ratios < 4.8)), (errs, ratios)


def test_delay_shorter_than_one_step():
    # d = 0.3 h: at c = 0 the read falls between nodes k-1 and k; at c = 0.5, 1 inside the current
    # step, between node k and the stage value (an interval of length c h)
    h = 0.04
    ts, out, d = run(h, constant_delay(0.3 * h))
    y_ex, _, g_ex = exact_delayed(ts, d)
    np.testing.assert_allclose(out[..., 2], g_ex, rtol=0, atol=1e-12)
    err = np.abs(out[..., 0] - y_ex)
    for i, c in enumerate(FRACS):
        width = h if c == 0 else c * h
        assert err[:, i].max() <= width**2 / 8 * (1 + 1e-6) + 1e-15, c
    assert err[:, 1].max() > 0.5 * (0.5 * h) ** 2 / 8  # really interpolated: error ~ (0.2 h)(0.3 h)/2 |y"|
    # stage c = 0.5 reads at t_k + 0.2 h: exactly 0.4 of the way from node k to the stage value
    node, stage = signals(ts[:, 0])[:, 0], signals(ts[:, 1])[:, 0]
    np.testing.assert_allclose(out[:, 1, 0], 0.6 * node + 0.4 * stage, rtol=0, atol=1e-15)
    # c = 0 reads at t_k - 0.3 h: 0.3 of the way back from node k to node k-1 (node -1 is history)
    prev = np.r_[0.0, node[:-1]]
    np.testing.assert_allclose(out[:, 0, 0], 0.7 * node + 0.3 * prev, rtol=0, atol=1e-15)
    # d = 0 exactly: the node value at c = 0 and the stage value at c > 0, bit for bit
    ts, out, _ = run(h, constant_delay(0.0))
    np.testing.assert_array_equal(out, signals(ts))


def test_read_continuity_across_the_current_node():
    # lag slightly below / above the stage fraction: inside-step branch vs past branch agree at q = 0
    read = jax.jit(delay.read)
    with jax.enable_x64(True):
        L, h = 8, 0.1
        buf = delay.init_buffer(jnp.asarray(HIST), L, h, jnp.asarray(SLOPES))
        k = jnp.asarray(3)
        for j in range(4):
            buf = delay.write(buf, jnp.asarray(j), jnp.asarray(signals(j * h)))
        node, stage = jnp.asarray(signals(3 * h)), jnp.asarray(signals(3.5 * h))
        frac = jnp.asarray(0.5)
        np.testing.assert_array_equal(np.asarray(read(buf, k, jnp.full(3, 0.5), frac, node, stage)), np.asarray(node))
        for eps in (1e-9, -1e-9):
            near = read(buf, k, jnp.full(3, 0.5 + eps), frac, node, stage)
            np.testing.assert_allclose(near, node, atol=1e-7)
        # d/d(lag) of a read of the linear g = -h g' = -0.3, on both branches
        grad = jax.jit(jax.grad(lambda lg: read(buf, k, lg, frac, node, stage)[2]))
        for lag in (0.2, 1.7):
            np.testing.assert_allclose(grad(jnp.full(3, lag))[2], -h * 3.0, rtol=1e-12)


@pytest.mark.parametrize(("max_delay", "h"), [(0.7, 0.1), (1.4, 0.01), (1.0, 0.3)])
def test_buffer_holds_the_max_delay(max_delay, h):
    # a delay of exactly max_delay at every stage (so at c = 0 the longest lag), with the length
    # buffer_length gives, over several wraps of the ring buffer
    L = delay.buffer_length(max_delay, h)
    n = 4 * L + 5
    ts, out, d = run(h, constant_delay(max_delay), length=L, n_steps=n)
    y_ex, _, g_ex = exact_delayed(ts, d)
    np.testing.assert_allclose(out[..., 2], g_ex, rtol=0, atol=1e-11)  # any aliasing would show here
    assert np.abs(out[..., 0] - y_ex).max() <= h**2 / 8 + 1e-14


def test_too_short_buffer_is_detected():
    # sensitivity of the test above: a ring buffer with only ceil(max_delay/h) columns cannot hold the lag
    max_delay, h = 0.7, 0.1
    L = delay.buffer_length(max_delay, h)
    short = int(math.ceil(max_delay / h - 1e-9))
    ts = np.arange(4 * L + 5)[:, None] * h + np.asarray(FRACS) * h
    d = constant_delay(max_delay)(ts)
    with jax.enable_x64(True):
        out = drive(jnp.asarray(h), jnp.asarray(signals(ts[:, 0])), jnp.asarray(signals(ts)),
                    jnp.asarray(d / h), length=short)
    assert np.abs(np.asarray(out)[..., 2] - exact_delayed(ts, d)[2]).max() > 0.1 * h
