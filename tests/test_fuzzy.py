"""Fuzzy basis (S-3, S-4): normalisation, agreement with the product/ratio form, limits, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdsc import fuzzy

PAPER = fuzzy.paper_rules()
# unequal widths; the widest width (2.0) is shared by two rules with different centres
UNEQUAL = fuzzy.FuzzyRules((-1.0, -0.3, 0.4, 1.2, 2.0), (0.7, 2.0, 1.3, 2.0, 0.5))
RULE_BASES = {"paper": PAPER, "unequal": UNEQUAL}

_basis = jax.jit(fuzzy.basis, static_argnums=1)  # one compile per (rules, shape, dtype)
_basis_reference = jax.jit(fuzzy.basis_reference, static_argnums=1)


def ref_numpy(x, rules):
    """eq. (5) in float64 NumPy, straight from the definition (log-sum-exp for safety only)."""
    x = np.asarray(x, dtype=np.float64)
    a = np.asarray(rules.centres)
    s = np.asarray(rules.widths)
    logmu = -0.5 * ((x[..., :, None] - a) / s) ** 2  # (..., d, Q)
    lw = logmu.sum(axis=-2)
    lw = lw - lw.max(axis=-1, keepdims=True)
    w = np.exp(lw)
    return w / w.sum(axis=-1, keepdims=True)


def test_paper_rules_are_s4():
    np.testing.assert_allclose(PAPER.centres, [-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5], atol=1e-15)
    assert PAPER.widths == (1.0,) * 7
    assert PAPER.n_rules == 7


def test_membership_at_a_point_by_hand():
    # 1-D, x = 0: w_l = exp(-a_l^2/2), so psi = w / sum(w) with the 7 paper centres
    a = np.array([-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5])
    w = np.exp(-0.5 * a**2)
    with jax.enable_x64(True):
        np.testing.assert_allclose(_basis(jnp.array([0.0]), PAPER), w / w.sum(), rtol=1e-14)
        # 2-D, x = (0.5, -1): w_l = exp(-((0.5-a)^2 + (-1-a)^2)/2)
        w2 = np.exp(-0.5 * ((0.5 - a) ** 2 + (-1.0 - a) ** 2))
        np.testing.assert_allclose(_basis(jnp.array([0.5, -1.0]), PAPER), w2 / w2.sum(), rtol=1e-14)


@pytest.mark.parametrize("name", list(RULE_BASES))
def test_rows_sum_to_one_and_match_product_ratio_form(name):
    rules = RULE_BASES[name]
    rng = np.random.default_rng(7)
    for d in (1, 2, 3):
        # rows sum to one, entries in [0, 1], over a wide spread of inputs
        xw = rng.normal(scale=4.0, size=(64, d))
        psi = np.asarray(_basis(jnp.asarray(xw, jnp.float32), rules))
        assert psi.shape == (64, rules.n_rules) and psi.dtype == np.float32
        assert np.all(psi >= 0) and np.all(psi <= 1)
        np.testing.assert_allclose(psi.sum(axis=-1), 1.0, atol=1e-6)
        # moderate inputs: agreement with the direct product/ratio form of eq. (5)
        x = rng.uniform(-3.0, 3.0, size=(64, d))
        expect = ref_numpy(x, rules)
        with jax.enable_x64(True):
            xj = jnp.asarray(x, jnp.float64)
            got = np.asarray(_basis(xj, rules))
            direct = np.asarray(_basis_reference(xj, rules))
            np.testing.assert_allclose(np.asarray(_basis(jnp.asarray(xw), rules)).sum(-1), 1.0, atol=1e-14)
        np.testing.assert_allclose(direct, expect, rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(got, expect, rtol=1e-12, atol=1e-300)
        # float32: accurate to a few float32 ulps
        got32 = np.asarray(_basis(jnp.asarray(x, jnp.float32), rules))
        np.testing.assert_allclose(got32, expect, rtol=2e-5, atol=1e-7)


def _check_limits(rules, cases, dtype):
    """cases: list of (x, index of the rule that must take weight 1)."""
    by_dim = {}
    for x, winner in cases:
        by_dim.setdefault(len(x), []).append((x, winner))
    with jax.enable_x64(dtype == jnp.float64):
        for group in by_dim.values():
            xs = jnp.asarray([x for x, _ in group], dtype)
            psi = np.asarray(_basis(xs, rules))
            assert np.all(np.isfinite(psi)), psi
            expect = np.zeros_like(psi)
            expect[np.arange(len(group)), [w for _, w in group]] = 1.0
            np.testing.assert_allclose(psi, expect, atol=1e-12, err_msg=str(group))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_huge_inputs_equal_widths(dtype):
    # equal widths: log w_l = a_l sum_j x_j + const, so the largest (smallest) centre wins
    cases = []
    for big in (1e6, 1e20, 1e30, np.inf):
        cases += [([big], 6), ([-big], 0), ([big, 0.3], 6), ([-big, 2.0], 0), ([big, big], 6)]
    _check_limits(PAPER, cases, dtype)


def test_huge_inputs_cancelling_sum():
    # equal widths: log w_l = -|x|^2/2 + a_l (x_1 + x_2) - a_l^2 ; with x_1 + x_2 = 0 exactly the
    # limit is finite and non-trivial: psi = softmax(-a^2)
    a = np.asarray(PAPER.centres)
    expect = np.exp(-(a**2)) / np.exp(-(a**2)).sum()
    with jax.enable_x64(True):
        psi = _basis(jnp.array([[1e6, -1e6], [1e20, -1e20]]), PAPER)
        np.testing.assert_allclose(psi, np.stack([expect, expect]), rtol=1e-12)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_huge_inputs_unequal_widths(dtype):
    # as |x| -> inf the widest rules dominate; among equally wide rules the one whose centre is
    # furthest in the direction of x wins (rules 1 and 3 have width 2; centres -0.3 and 1.2).
    # Regression: with the x^2 term taken relative to the first rule, float32 rounding of the
    # huge common x^2 term hid the linear term and gave 0.5/0.5 between rules 1 and 3 (x >~ 1e8).
    cases = []
    for big in (1e4, 1e8, 1e20, 1e30):
        cases += [([big], 3), ([-big], 1), ([big, big], 3), ([-big, 1.0], 1)]
    _check_limits(UNEQUAL, cases, dtype)
    _check_limits(fuzzy.FuzzyRules((0.0, 5.0, -5.0), (3.0, 1.0, 1.0)),
                  [([1e6], 0), ([-1e20], 0), ([1e30, -1e30], 0), ([-3e3, 4e3], 0)], dtype)


@pytest.mark.parametrize("name", list(RULE_BASES))
def test_gradient_finite_and_correct(name):
    rules = RULE_BASES[name]
    theta = np.linspace(-1.0, 2.0, rules.n_rules)
    with jax.enable_x64(True):
        f = jax.jit(lambda x: jnp.dot(jnp.asarray(theta), fuzzy.basis(x, rules)))
        g = jax.jit(jax.grad(f))

        def f_ref(x):
            return float(theta @ ref_numpy(x, rules))

        for x0 in ([0.4, -1.1], [2.5, 0.0], [-3.0, 3.0]):
            x0 = np.asarray(x0)
            gx = np.asarray(g(jnp.asarray(x0)))
            h = 1e-6
            fd = np.array([(f_ref(x0 + h * e) - f_ref(x0 - h * e)) / (2 * h) for e in np.eye(2)])
            np.testing.assert_allclose(gx, fd, rtol=1e-6, atol=1e-9)
        for x0 in ([1e6, 0.0], [1e20, -1e30], [np.inf, 0.0], [1e8, -1e8]):
            gx = np.asarray(g(jnp.asarray(x0)))
            assert np.all(np.isfinite(gx)), (x0, gx)
    # float32 too (the simulator's default precision)
    g32 = jax.jit(jax.grad(lambda x: jnp.dot(jnp.asarray(theta, jnp.float32), fuzzy.basis(x, rules))))
    for x0 in ([0.4, -1.1], [1e20, -1e30], [1e6, 1e6]):
        assert np.all(np.isfinite(np.asarray(g32(jnp.asarray(x0, jnp.float32)))))


def test_jit_vmap_batch_consistency():
    x = jnp.asarray(np.random.default_rng(3).normal(size=(5, 4, 2)), jnp.float32)
    full = fuzzy.basis(x, PAPER)
    assert full.shape == (5, 4, 7)
    vm = jax.vmap(jax.jit(lambda z: fuzzy.basis(z, PAPER)))(x.reshape(20, 2)).reshape(5, 4, 7)
    np.testing.assert_allclose(full, vm, rtol=1e-6, atol=1e-7)


def test_rules_validation_and_uniform():
    with pytest.raises(ValueError):
        fuzzy.FuzzyRules((0.0, 1.0), (1.0,))
    with pytest.raises(ValueError):
        fuzzy.FuzzyRules((), ())
    with pytest.raises(ValueError):
        fuzzy.FuzzyRules((0.0,), (0.0,))
    with pytest.raises(ValueError):
        fuzzy.FuzzyRules((np.nan,), (1.0,))
    r = fuzzy.FuzzyRules.uniform(-2.0, 2.0, 5, 0.5)
    assert r.centres == (-2.0, -1.0, 0.0, 1.0, 2.0) and r.widths == (0.5,) * 5
    assert hash(r) == hash(fuzzy.FuzzyRules.uniform(-2.0, 2.0, 5, 0.5))  # usable as a static arg
