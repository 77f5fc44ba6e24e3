"""The ring buffer's custom VJP (``delay.write_gather``: reverse mode with no history copy per step) against plain autodiff.

A toy delay loop driven like ``sim.step``: each step writes a sample that depends on the state,
reads P delayed values at lags that depend on a parameter, and feeds them back.  The gradient of
a loss through the whole ``lax.scan`` — w.r.t. the initial state, the initial buffer (after
``detach_first``) and the lag parameter — must equal the gradient of the same loop with the plain
op, in float64; and the backward loop must update the cotangent buffer in place (no buffer-sized
copies in any while body).
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdsc import delay

S, B, P = 3, 4, 3


def _loop(op, length, steps):
    def run(x0, buf0, theta):
        buf0 = delay.detach_first(buf0)

        def body(carry, _):
            k, x, buf = carry
            sample = jnp.stack([jnp.sin(x), x * x, jnp.cos(x) + x])  # (S, B)
            lag = jnp.stack([theta * (1.0 + 0.5 * jnp.sin(0.3 * k + c + jnp.arange(S)[:, None]))
                             + c for c in range(P)])  # (P, S, B) in steps, some < 1 step
            locs = [delay.locate(k, lag[p], 0.5 * p, length) for p in range(P)]
            j = jnp.stack([lc[2] for lc in locs])
            w = jnp.stack([lc[3] for lc in locs])
            buf, past = op(buf, k, sample, j, w)
            vals = [delay.combine(lc[0], lc[1], past[p], sample, 1.1 * sample) for p, lc in enumerate(locs)]
            x = x + 0.05 * (jnp.tanh(sum(v.sum(0) for v in vals)) - 0.3 * x)
            return (k + 1, x, buf), x

        (_, x, buf), xs = jax.lax.scan(body, (jnp.zeros((), jnp.int32), x0, buf0), None, length=steps)
        return jnp.sum(xs**2) + jnp.sum(x)

    return run


@pytest.mark.parametrize("theta", [0.7, 2.6])
@pytest.mark.parametrize("shared", [False, True])
def test_custom_vjp_equals_plain_autodiff(theta, shared):
    """shared: one delay for every lane (a batch axis of 1, as with sim.simulate_batch(shared=("params",))),
    whose cotangent the custom VJP sums over the lanes."""
    with jax.enable_x64(True):
        length, steps = 9, 40  # several wraps of the ring
        rng = np.random.default_rng(0)
        x0 = jnp.asarray(rng.normal(size=B))
        buf0 = jnp.asarray(rng.normal(size=(S, length, B)))
        th = jnp.asarray(theta * (1.0 + 0.1 * rng.random(1 if shared else B)))
        args = (x0, buf0, th)
        ref = jax.grad(_loop(delay.write_gather_ad, length, steps), argnums=(0, 1, 2))(*args)
        got = jax.grad(_loop(delay.write_gather, length, steps), argnums=(0, 1, 2))(*args)
        v_ref = _loop(delay.write_gather_ad, length, steps)(*args)
        v_got = _loop(delay.write_gather, length, steps)(*args)
        assert float(v_ref) == float(v_got)
        for r, g in zip(ref, got, strict=True):
            np.testing.assert_allclose(np.asarray(g), np.asarray(r), rtol=1e-12, atol=1e-12)
        assert float(jnp.abs(ref[1]).max()) > 0  # the history does receive gradient


def _while_bodies(txt):
    comps, cur = {}, None
    for line in txt.splitlines():
        m = re.match(r"^(ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            cur = m.group(2)
            comps[cur] = []
        elif cur:
            comps[cur].append(line)
    names = set(re.findall(r"body=%?([\w.\-]+)", txt))
    return {n: comps[n] for n in names if n in comps}


def test_backward_loop_has_no_buffer_copies():
    length = 1237  # a size nothing else has
    f = jax.grad(_loop(delay.write_gather, length, 64), argnums=(0, 1, 2))
    x0 = jnp.zeros(B)
    buf0 = jnp.zeros((S, length, B))
    txt = jax.jit(f).lower(x0, buf0, jnp.full(B, 3.0)).compile().as_text()
    bodies = _while_bodies(txt)
    assert len(bodies) >= 2  # forward and backward loops
    for name, lines in bodies.items():
        copies = [ln for ln in lines if f",{length}," in ln and " copy(" in ln]
        assert not copies, (name, copies[:2])
