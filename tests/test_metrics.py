"""jaxdsc.metrics against hand-computed values on synthetic Results (no simulation)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from jaxdsc import metrics
from jaxdsc.sim import Integrals, Result


def _integrals(shape=()):
    z = np.zeros(shape)
    return Integrals(z, z, z, z, z, z, z, z, z)


def make_result(z1, t=None, valid=None, diverged=False, t_diverged=math.inf, **fields):
    """A Result with the given record arrays; fields not given are derived or zero."""
    z1 = np.asarray(z1, np.float64)
    R = z1.shape[-1]
    if t is None:
        t = np.arange(R) * 0.5
    t = np.broadcast_to(np.asarray(t, np.float64), z1.shape)
    batch = z1.shape[:-1]
    if valid is None:
        valid = np.ones(z1.shape, bool)
    zeros = np.zeros(z1.shape)
    base = dict(
        t=t, y=z1.copy(), yr=zeros, z1=z1, x=np.stack([z1, -z1], axis=-1), x_hat=np.zeros(z1.shape + (2,)),
        v=zeros, phi=zeros, c_hat=np.full(z1.shape, 5.0), beta1_hat=zeros, eps1_hat=zeros,
        theta_hat_norm=np.zeros(z1.shape + (2,)), z=np.stack([z1, zeros], axis=-1), alpha=np.zeros(z1.shape + (1,)),
        omega_hat=np.zeros(z1.shape + (1,)), valid=np.asarray(valid, bool),
    )
    base.update({k: np.asarray(v, np.float64) for k, v in fields.items()})
    return Result(diverged=np.asarray(diverged), t_diverged=np.asarray(t_diverged, np.float64),
                  integrals=_integrals(batch), **base)


# t = 0, 0.5, 1, 1.5, 2, 2.5
Z1 = [3.0, -4.0, 1.0, -2.0, 2.0, 0.0]


def test_rms_whole_and_windows():
    res = make_result(Z1)
    assert metrics.rms(res) == pytest.approx(math.sqrt((9 + 16 + 1 + 4 + 4 + 0) / 6))
    # closed window [1, 2] -> samples at 1, 1.5, 2
    assert metrics.rms(res, "z1", 1.0, 2.0) == pytest.approx(math.sqrt((1 + 4 + 4) / 3))
    assert metrics.rms(res, "z1", t0=1.5) == pytest.approx(math.sqrt((4 + 4 + 0) / 3))
    assert metrics.rms(res, "z1", 0.6, 0.9) != metrics.rms(res, "z1", 0.6, 0.9)  # empty window -> NaN


def test_window_tolerates_float32_grid():
    t = (np.arange(6, dtype=np.float32) * np.float32(0.1)).astype(np.float32)  # 0.3 -> 0.30000001
    res = make_result(Z1, t=t)
    assert metrics.window_mask(res, 0.3, 0.3).sum() == 1
    assert metrics.rms(res, "z1", 0.3, 0.3) == pytest.approx(2.0)


def test_max_abs_and_extremes():
    res = make_result(Z1, v=[1.0, 7.0, -3.0, 2.0, -8.0, 4.0])
    assert metrics.max_abs(res, "z1") == 4.0
    assert metrics.max_abs(res, "z1", 1.0) == 2.0
    assert metrics.extremes(res, "v") == (-8.0, 7.0)
    assert metrics.extremes(res, "v", 0.0, 1.5) == (-3.0, 7.0)
    assert metrics.extremes(res, "z1", t0=2.5) == (0.0, 0.0)


def test_valid_mask_excludes_frozen_samples():
    valid = [True, True, True, False, False, False]
    res = make_result(Z1, valid=valid, v=[1.0, 2.0, 3.0, 100.0, 100.0, 100.0], diverged=True, t_diverged=1.25)
    assert metrics.rms(res) == pytest.approx(math.sqrt((9 + 16 + 1) / 3))
    assert metrics.extremes(res, "v") == (1.0, 3.0)
    assert math.isnan(metrics.max_abs(res, "z1", 1.5))  # nothing valid there
    s = metrics.summary(res, transient=1.5)
    assert s["diverged"] is True and s["t_diverged"] == 1.25
    assert s["n_valid"] == 3
    assert s["rms_z1_late"] is None and s["max_abs_z1_late"] is None


def test_vector_fields_and_aliases():
    res = make_result(Z1)
    assert metrics.max_abs(res, "x[1]") == 4.0
    assert metrics.extremes(res, "x2") == (-3.0, 4.0)  # x2 = -z1 here
    assert metrics.extremes(res, "x[-1]") == (-3.0, 4.0)
    lo, hi = metrics.extremes(res, "x")  # per component
    np.testing.assert_array_equal(lo, [-4.0, -3.0])
    np.testing.assert_array_equal(hi, [3.0, 4.0])
    with pytest.raises(ValueError, match="unknown record field"):
        metrics.rms(res, "nope")
    with pytest.raises(ValueError, match="out of range"):
        metrics.rms(res, "x[2]")
    with pytest.raises(ValueError, match="no component axis"):
        metrics.rms(res, "v[0]")


def test_missing_field_is_a_clear_error():
    res = make_result(Z1).replace(phi=None)
    with pytest.raises(ValueError, match="not recorded"):
        metrics.extremes(res, "phi")


def test_summary_values_and_json():
    res = make_result(Z1, v=[1.0, 7.0, -3.0, 2.0, -8.0, 4.0], phi=[0, 10, -20, 0, 0, 0],
                      c_hat=[5.0, 3.0, 0.5, 0.5, 0.7, 1.0])
    s = metrics.summary(res, transient=1.0)
    assert s["t_final"] == 2.5 and s["transient"] == 1.0
    assert s["rms_z1"] == pytest.approx(math.sqrt(34 / 6))
    assert s["rms_z1_late"] == pytest.approx(math.sqrt((1 + 4 + 4 + 0) / 4))
    assert s["max_abs_z1_late"] == 2.0
    assert (s["v_min"], s["v_max"]) == (-8.0, 7.0)
    assert (s["phi_min"], s["phi_max"]) == (-20.0, 10.0)
    assert (s["c_hat_min"], s["c_hat_max"]) == (0.5, 5.0)
    assert s["diverged"] is False and s["t_diverged"] is None
    json.dumps(s, allow_nan=False)
    table = metrics.format_table(s)
    lines = table.strip().splitlines()
    assert lines[0] == "| quantity | value |"
    assert "| RMS z1 on [0, 2.5] s | 2.38 |" in lines
    assert "| max \\|z1\\| on [1, 2.5] s | 2 |" in lines
    assert "| t_diverged (s) | — |" in lines
    assert all(line.count("|") == 3 + line.count("\\|") for line in lines)


def test_batched_result():
    z1 = np.array([Z1, [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]])
    valid = np.array([[True] * 6, [True, True, False, False, False, False]])
    res = make_result(z1, valid=valid, diverged=np.array([False, True]), t_diverged=np.array([np.inf, 0.75]))
    np.testing.assert_allclose(metrics.rms(res), [math.sqrt(34 / 6), 1.0])
    np.testing.assert_allclose(metrics.max_abs(res, "z1", 1.0), [2.0, np.nan])
    s = metrics.summary(res, transient=1.0)
    assert s["diverged"] == [False, True]
    assert s["t_diverged"] == [None, 0.75]
    assert s["max_abs_z1_late"] == [2.0, None]
    assert s["n_valid"] == [6, 2]
    table = metrics.format_table(s, labels=["a", "b"])
    assert table.splitlines()[0] == "| quantity | a | b |"
    one = metrics.select(res, 1)
    assert metrics.rms(one) == 1.0 and bool(one.diverged)
