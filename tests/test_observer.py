"""Fuzzy state observer (15)/(16) and the matrix inequality (17)/(18), S-5."""

import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdsc import observer

P_PAPER = np.array([[0.1046, -0.0692], [-0.0692, 0.0704]])
K_PAPER = np.array([8.2356, 8.4658])
Q_PAPER = 0.02 * np.eye(2)
EPS, L_PAPER = 75.0, [0.02, 0.02]


def test_derivatives_by_hand():
    with jax.enable_x64(True):
        # n = 2: [x2 + tp1 + k1 (y - x1), c v + tp2 + k2 (y - x1)] with y - x1 = 0.5
        got = observer.derivatives(jnp.array([1.0, 2.0]), jnp.asarray(1.5), jnp.array([0.1, -0.2]),
                                   jnp.array([3.0, 4.0]), jnp.asarray(2.0), jnp.asarray(0.5))
        np.testing.assert_allclose(got, [2.0 + 0.1 + 1.5, 1.0 - 0.2 + 2.0], rtol=1e-14)
        # n = 3, y - x1 = -1
        got = observer.derivatives(jnp.array([0.5, -1.0, 3.0]), jnp.asarray(-0.5), jnp.array([0.2, 0.3, -0.4]),
                                   jnp.array([1.0, 2.0, 5.0]), jnp.asarray(4.0), jnp.asarray(-0.25))
        np.testing.assert_allclose(got, [-1.0 + 0.2 - 1.0, 3.0 + 0.3 - 2.0, -1.0 - 0.4 - 5.0], rtol=1e-14)
        # the compact form (16): A x + K y + F + E_n c v
        x, y, tp, K, c, v = np.array([0.3, -0.7]), 0.9, np.array([0.05, 0.11]), K_PAPER, 5.0, 45.0
        compact = observer.a_matrix(K) @ x + K * y + tp + np.array([0.0, c * v])
        np.testing.assert_allclose(observer.derivatives(*(jnp.asarray(a) for a in (x, y, tp, K, c, v))),
                                   compact, rtol=1e-13)


def test_matrices():
    np.testing.assert_array_equal(observer.abar(3), [[0, 1, 0], [0, 0, 1], [0, 0, 0]])
    np.testing.assert_array_equal(observer.a_matrix([2.0, 3.0, 4.0]), [[-2, 1, 0], [-3, 0, 1], [-4, 0, 0]])
    A = observer.a_matrix(K_PAPER)
    # characteristic polynomial s^2 + k1 s + k2
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(A).real), [-7.0316, -1.2040], atol=5e-4)
    np.testing.assert_allclose(np.poly(A), [1.0, K_PAPER[0], K_PAPER[1]], rtol=1e-12)


def test_rho():
    # 0.0008 + (0.0004 + 1)/300 + 5/600
    assert observer.lmi_rho(EPS, L_PAPER) == pytest.approx(0.0008 + 1.0004 / 300 + 5 / 600, rel=1e-14)
    assert observer.lmi_rho(EPS, L_PAPER) == pytest.approx(0.01247, abs=5e-6)
    assert observer.lmi_rho(2.0, [1.0, 2.0, 3.0]) == pytest.approx(14 + 2 / 8 + 5 / 16, rel=1e-14)


def test_paper_solution_satisfies_17():
    rep = observer.lmi_check(P_PAPER, K_PAPER, Q_PAPER, EPS, L_PAPER)
    assert rep.ok
    assert rep.max_eig == pytest.approx(-0.0856, abs=5e-4)  # S-5: -0.086
    assert rep.rho == pytest.approx(0.01247, abs=5e-6)
    assert rep.min_eig_P == pytest.approx(0.01622, abs=5e-5)
    np.testing.assert_allclose(np.sort(rep.eig_A.real), [-7.032, -1.204], atol=1e-3)
    np.testing.assert_allclose(np.abs(rep.eig_A.imag), 0.0, atol=1e-12)
    # the pieces quoted in S-5
    A = observer.a_matrix(K_PAPER)
    np.testing.assert_allclose(np.linalg.eigvalsh(A.T @ P_PAPER + P_PAPER @ A + P_PAPER @ P_PAPER.T),
                               [-0.546, -0.118], atol=1e-3)
    np.testing.assert_allclose(np.linalg.eigvalsh(P_PAPER), [0.01622, 0.15878], atol=1e-5)
    # the report's max_eig is the largest eigenvalue of the full left-hand side + Q
    M = A.T @ P_PAPER + P_PAPER @ A + P_PAPER @ P_PAPER + rep.rho * np.eye(2) + Q_PAPER
    assert rep.max_eig == pytest.approx(np.linalg.eigvalsh(M).max(), rel=1e-12)


def test_positive_off_diagonal_fails_17():
    P = P_PAPER.copy()
    P[0, 1] = P[1, 0] = 0.0692
    rep = observer.lmi_check(P, K_PAPER, Q_PAPER, EPS, L_PAPER)
    assert not rep.ok and rep.max_eig > 0.4
    A = observer.a_matrix(K_PAPER)
    assert np.linalg.eigvalsh(A.T @ P + P @ A).max() == pytest.approx(0.47, abs=0.01)  # S-5: +0.47
    # and a non-positive-definite P is rejected even if the inequality holds
    P_indef = np.array([[-0.0109, -0.0426], [-0.0426, -0.0024]])
    rep = observer.lmi_check(P_indef, [-2.86, -3.05], np.zeros((2, 2)), 1e6, [0.0, 0.0])
    assert rep.max_eig < 0 and rep.min_eig_P < 0 and not rep.ok


def _check_design(P, K, rep, Q, eps, L, k_max=None):
    n = Q.shape[0]
    assert P.shape == (n, n) and K.shape == (n,)
    np.testing.assert_allclose(P, P.T, atol=1e-14)
    assert rep.ok and rep.max_eig < 0 and rep.min_eig_P > 0
    again = observer.lmi_check(P, K, Q, eps, L)  # independent re-check of the returned pair
    assert again.ok and again.max_eig == pytest.approx(rep.max_eig)
    assert np.all(np.linalg.eigvals(observer.a_matrix(K)).real < 0)  # observer error dynamics Hurwitz
    if k_max is not None:
        assert np.linalg.norm(K) <= k_max * (1 + 1e-6)


def test_design_paper_data():
    pytest.importorskip("cvxpy")
    P, K, rep = observer.design(Q_PAPER, EPS, L_PAPER)
    _check_design(P, K, rep, Q_PAPER, EPS, L_PAPER)
    # with a gain bound comparable to the paper's K (||K|| = 11.8) the design lands close to it
    P, K, rep = observer.design(Q_PAPER, EPS, L_PAPER, k_max=12.0)
    _check_design(P, K, rep, Q_PAPER, EPS, L_PAPER, k_max=12.0)
    assert P[0, 1] < 0  # the sign the paper's P has
    np.testing.assert_allclose(K, K_PAPER, rtol=0.1)


def test_design_k_max_bounds_the_gain():
    pytest.importorskip("cvxpy")
    # regression: k_max used to bound W = P K only; P then went nearly singular and K was ~6e5
    for k_max in (20.0, 50.0):
        P, K, rep = observer.design(Q_PAPER, EPS, L_PAPER, k_max=k_max)
        _check_design(P, K, rep, Q_PAPER, EPS, L_PAPER, k_max=k_max)
    with pytest.raises(ValueError):  # A is not Hurwitz for tiny gains: infeasible
        observer.design(Q_PAPER, EPS, L_PAPER, k_max=1e-3)


def test_design_n3():
    pytest.importorskip("cvxpy")
    Q, eps, L = 0.05 * np.eye(3), 50.0, [0.1, 0.05, 0.02]
    P, K, rep = observer.design(Q, eps, L)
    _check_design(P, K, rep, Q, eps, L)
    P, K, rep = observer.design(Q, eps, L, k_max=100.0)
    _check_design(P, K, rep, Q, eps, L, k_max=100.0)


def test_design_for_a_given_gain():
    """Given K, design solves for P alone: the paper's K admits a P (17); a K that makes A unstable admits none."""
    pytest.importorskip("cvxpy")
    P, K, rep = observer.design(Q_PAPER, EPS, L_PAPER, K=K_PAPER)
    np.testing.assert_array_equal(K, K_PAPER)
    _check_design(P, K, rep, Q_PAPER, EPS, L_PAPER)
    assert np.trace(P) <= np.trace(P_PAPER)  # the least-trace P for the paper's K
    with pytest.raises(ValueError, match="infeasible"):
        observer.design(Q_PAPER, EPS, L_PAPER, K=[-3.0, -2.0])
    with pytest.raises(ValueError, match="not both"):
        observer.design(Q_PAPER, EPS, L_PAPER, K=K_PAPER, k_max=10.0)


def test_observer_warnings_of_a_design():
    """jaxdsc.runs.observer_warnings: nothing for the paper's design; for a tuned K kept with the paper's P,
    the failure of (17) and the P that would satisfy it; for an unstable A, that."""
    from jaxdsc import presets, runs

    g = presets.paper_gains()
    assert runs.observer_warnings(g, presets.PAPER_LMI) == []
    tuned = g.replace(K=np.asarray([4.51, 86.62]))
    (w,) = runs.observer_warnings(tuned, presets.PAPER_LMI)
    assert "fail the matrix inequality (17)" in w
    if importlib.util.find_spec("cvxpy"):
        assert "a P that satisfies (17) exists" in w
    (w,) = runs.observer_warnings(g.replace(K=np.asarray([-3.0, -2.0])))
    assert "unstable" in w
