"""Fuzzy state observer, eq. (15)/(16), and its design condition, eq. (17)/(18).

    dxhat_i/dt = xhat_{i+1} + theta_i^T psi_i(xhat_1..i) + k_i (y - xhat_1),   i < n
    dxhat_n/dt = chat v     + theta_n^T psi_n(xhat)      + k_n (y - xhat_1)

Compact form (16): A = Abar - K D (S-5, A14), D = [1 0 ... 0].  The matrix inequality (17),
rebuilt in S-5:

    A^T P + P A + P P^T + rho I <= -Q,   rho = sum L_i^2 + (L_1^2 + 1)/(4 eps) + 5/(8 eps).

:func:`lmi_check` evaluates it in NumPy; :func:`design` solves the equivalent LMI (18)
(W = P K, Schur complement) with cvxpy (optional extra ``jaxdsc[design]``), outside jit.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


def derivatives(x_hat: Array, y: Array, theta_psi: Array, K: Array, c_hat: Array, v: Array) -> Array:
    """dxhat/dt of eq. (15): x_hat, theta_psi, K (n, *batch); y, c_hat, v (*batch) -> (n, *batch)."""
    chain = jnp.concatenate([x_hat[1:], (c_hat * v)[None]])
    return chain + theta_psi + K * (y - x_hat[0])


def abar(n: int) -> np.ndarray:
    """Shift matrix Abar = [[0, I_{n-1}], [0, 0]] of (16)."""
    return np.eye(n, k=1)


def a_matrix(K: Sequence[float]) -> np.ndarray:
    """A = Abar - K D of (16) (S-5, A14)."""
    K = np.asarray(K, dtype=float).reshape(-1)
    n = K.size
    D = np.zeros((1, n))
    D[0, 0] = 1.0
    return abar(n) - K[:, None] @ D


def lmi_rho(eps: float, L: Sequence[float]) -> float:
    """The scalar rho = sum L_i^2 + (L_1^2 + 1)/(4 eps) + 5/(8 eps) of (17)."""
    L = np.asarray(L, dtype=float)
    return float(np.sum(L**2) + (L[0] ** 2 + 1.0) / (4.0 * eps) + 5.0 / (8.0 * eps))


class LMIReport(NamedTuple):
    """Result of checking (17): ``ok`` if P > 0 and the largest eigenvalue of the LHS + Q is < 0."""

    ok: bool
    max_eig: float  # largest eigenvalue of A^T P + P A + P P^T + rho I + Q (must be < 0)
    min_eig_P: float
    eig_A: np.ndarray
    rho: float


def lmi_check(P: np.ndarray, K: Sequence[float], Q: np.ndarray, eps: float, L: Sequence[float]) -> LMIReport:
    """Evaluate the matrix inequality (17) for given P, K (NumPy, float64)."""
    P = np.asarray(P, dtype=float)
    A = a_matrix(K)
    n = A.shape[0]
    rho = lmi_rho(eps, L)
    M = A.T @ P + P @ A + P @ P.T + rho * np.eye(n) + np.asarray(Q, dtype=float)
    max_eig = float(np.max(np.linalg.eigvalsh(0.5 * (M + M.T))))
    min_p = float(np.min(np.linalg.eigvalsh(0.5 * (P + P.T))))
    return LMIReport(ok=bool(max_eig < 0 and min_p > 0), max_eig=max_eig, min_eig_P=min_p,
                     eig_A=np.linalg.eigvals(A), rho=rho)


def design(
    Q: np.ndarray,
    eps: float,
    L: Sequence[float],
    margin: float = 1e-6,
    k_max: float | None = None,
    solver: str | None = None,
    K: Sequence[float] | None = None,
) -> tuple[np.ndarray, np.ndarray, LMIReport]:
    """Solve the LMI (18) for P and K (cvxpy; runs outside jit); given ``K``, for P alone.

    With W = P K the condition (17) is, by a Schur complement on P P^T,
        [[Abar^T P + P Abar - D^T W^T - W D + rho I + Q, P], [P, -I]] < 0,  P > 0.
    ``margin`` is the strictness of both inequalities.  Minimises trace(P) so the ĉ-law
    coefficient 16 ς ε ||P||^2 stays small.

    ``k_max`` bounds the observer gain, ``||K||_2 <= k_max``.  K = P^{-1} W is not linear in
    the variables, so the convex sufficient condition ``P >= mu I`` and ``||W||_2 <= k_max mu``
    (mu a further variable) is imposed: then ||K||_2 <= ||P^{-1}|| ||W||_2 <= k_max.  Without
    ``k_max`` the minimum-trace solution drives P towards singularity and K to ~1e6 (the LMI is
    feasible for arbitrarily large gains), which makes the closed loop very stiff.  Bounding W
    alone does not bound K for the same reason.

    Given ``K`` (e.g. a tuned observer gain), W = P K is fixed by P and the problem is an LMI in P
    alone: whether some P makes (17) hold for that K, and the one of least trace.

    ``solver`` defaults to CLARABEL when installed (an interior-point solver: the returned
    point then satisfies ``margin``; SCS, cvxpy's fallback, may miss it by ~1e-6).  Returns
    (P, K, report); raises ``ValueError`` if the problem is infeasible or unsolved and
    ``ImportError`` without cvxpy.
    """
    try:
        import cvxpy as cp
    except ImportError as e:  # pragma: no cover - optional extra
        raise ImportError("observer.design needs cvxpy: pip install 'jaxdsc[design]'") from e
    Q = np.asarray(Q, dtype=float)
    n = Q.shape[0]
    rho = lmi_rho(eps, L)
    D = np.zeros((1, n))
    D[0, 0] = 1.0
    Ab = abar(n)
    P = cp.Variable((n, n), symmetric=True)
    if K is not None and k_max is not None:
        raise ValueError("observer.design: give K or k_max, not both")
    W = cp.Variable((n, 1)) if K is None else P @ np.asarray(K, dtype=float).reshape(n, 1)
    top = Ab.T @ P + P @ Ab - D.T @ W.T - W @ D + rho * np.eye(n) + Q
    block = cp.bmat([[top, P], [P, -np.eye(n)]])
    block = 0.5 * (block + block.T)
    cons = [P >> margin * np.eye(n), block << -margin * np.eye(2 * n)]
    if k_max is not None:
        if not k_max > 0:
            raise ValueError(f"observer.design: k_max must be > 0, got {k_max}")
        mu = cp.Variable()
        cons += [P >> mu * np.eye(n), cp.norm(W, 2) <= k_max * mu]
    prob = cp.Problem(cp.Minimize(cp.trace(P)), cons)
    if solver is None and "CLARABEL" in cp.installed_solvers():
        solver = "CLARABEL"
    kwargs = {"solver": solver} if solver else {}
    try:
        prob.solve(**kwargs)
    except cp.error.SolverError as e:
        raise ValueError(f"observer.design: LMI (18) unsolved ({e})") from e
    if prob.status not in ("optimal", "optimal_inaccurate") or P.value is None:
        raise ValueError(f"observer.design: LMI (18) infeasible or unsolved (status {prob.status})")
    Pv = 0.5 * (P.value + P.value.T)
    Kv = np.linalg.solve(Pv, W.value).reshape(-1) if K is None else np.asarray(K, dtype=float).reshape(-1)
    return Pv, Kv, lmi_check(Pv, Kv, Q, eps, L)
