"""Adaptive fuzzy DSC controller, S-6: error surfaces, DSC filters (50)-(52), virtual and
actual control laws (54)-(56), adaptive laws (60)-(61) and the projection of ĉ (S-8).

Everything here is a pure function of (gains, controller state, measured y, reference);
the controller never sees the plant state, only y = x_1 (output feedback).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import fuzzy, observer
from ._ops import sum0
from ._pytree import pytree_dataclass

Array = jax.Array


@pytree_dataclass
class Gains:
    """Design parameters of S-6 / S-7.4 (all traced: tunable and vmappable).

    lam:         (n,)   λ_i, surface gains in (54)-(56) (> 0).
    tau:         (n-1,) τ_i, DSC filter time constants of (50), seconds (> 0).
    gamma:       (n,)   γ_i, θ̂_i adaptation gains of (61) (> 0).
    sigma_theta: (n,)   σ̄_i, θ̂_i leakage of (61) (> 0).
    sigma_omega: (n-1,) σ̃_i, ω̂_i leakage of (61), i = 2..n (> 0).
    sigma_beta:  ()     σ_1, β̂_1 leakage of (60) (> 0).
    sigma_c:     ()     σ_2, ĉ leakage of (60) (> 0).
    sigma_eps:   ()     σ_3, ε̂_1 leakage of (60) (> 0).
    kappa:       ()     κ, tanh smoothing width in (54)-(56), (60) (> 0).
    ell:         ()     ℓ_1, Young constant of the β̂ term in (54) (> 0).
    varsigma:    ()     ς, ĉ adaptation gain in (60) (> 0).
    eps:         ()     ε, LMI constant of (17) that enters the ĉ law (> 0).
    P:           (n,n)  observer LMI solution of (17); the ĉ law uses its spectral norm.
    K:           (n,)   observer gains k_i of (15).
    c_min:       ()     lower bound of the ĉ projection (S-8) (> 0).

    Optional design parameters (None: not part of the design, the scenario's values are used):

    rules:       :class:`~jaxdsc.fuzzy.RuleParams`, a traced rule base per approximator and input
                 (None: the scenario's static rule base, S-4).
    theta0:      (n, Q) θ̂_i(0) as a design choice (None: the scenario's ``init.theta0``).

    ``gamma`` and ``sigma_theta`` may also be (n, Q): one adaptation gain / leakage per rule in (61).
    """

    lam: Array
    tau: Array
    gamma: Array
    sigma_theta: Array
    sigma_omega: Array
    sigma_beta: Array
    sigma_c: Array
    sigma_eps: Array
    kappa: Array
    ell: Array
    varsigma: Array
    eps: Array
    P: Array
    K: Array
    c_min: Array
    rules: fuzzy.RuleParams | None = None
    theta0: Array | None = None


@pytree_dataclass
class ControllerState:
    """Dynamic controller states (n = plant order, Q = rule count).

    x_hat (n,): observer states (15).  alpha (n-1,): DSC filter outputs α_i (50).
    theta (n, Q): θ̂_i (61).  beta, eps: β̂_1, ε̂_1 (60).  omega (n-1,): ω̂_i, i = 2..n (61).
    c_hat: ĉ (60).
    """

    x_hat: Array
    alpha: Array
    theta: Array
    beta: Array
    eps: Array
    omega: Array
    c_hat: Array


class Aux(NamedTuple):
    """Intermediate controller signals at one evaluation (shared by observer and adaptive laws)."""

    z: Array  # (n,) z_1 = y - y_r, z_i = x̂_i - α_{i-1}
    alpha_d: Array  # (n-1,) α_{i,d}
    alpha_dot: Array  # (n-1,) α̇_i = (α_{i,d} - α_i)/τ_i
    alpha: Array  # (n-1,) α_i actually used (= α_{i,d} in init mode)
    psi: Array  # (n, Q) ψ_i(x̂̄_i)
    theta_psi: Array  # (n,) θ̂_i^T ψ_i
    psiz_sq: Array  # ψ_Z(Z_1)^T ψ_Z(Z_1)
    bracket: Array  # N, the bracket of (56): v = N / ĉ


def p_norm_sq(P: Array) -> Array:
    """||P||_2^2 (spectral norm, A20) of a symmetric positive definite P."""
    return jnp.max(jnp.linalg.eigvalsh(0.5 * (P + P.T))) ** 2


def c_law_gain(gains: Gains) -> Array:
    """a = 16 ς ε ||P||^2, the coefficient of ĉ v^2 in (60) (0.084711 in the example)."""
    return 16.0 * gains.varsigma * gains.eps * p_norm_sq(gains.P)


def basis_of(gains: Gains, rules: fuzzy.FuzzyRules) -> Callable[[Array, int], Array]:
    """ψ_a(x) of approximator a (0..n-1: ψ_1..ψ_n, n: ψ_Z), eq. (5): the static rule base, or the
    traced one of ``gains.rules``.  x (d_a, *batch) -> (Q, *batch)."""
    tr = gains.rules

    def basis(x: Array, a: int) -> Array:
        if tr is None:
            return fuzzy.basis_lead(x, rules)
        return fuzzy.basis_lead_params(x, tr.centres[a], tr.widths[a])

    return basis


def alpha_first(
    gains: Gains, z1: Array, theta_psi1: Array, psiz_sq: Array, beta: Array, eps: Array, yr_dot: Array
) -> Array:
    """Eq. (54): α_{1,d} = -λ_1 z_1 - θ̂_1^T ψ_1 - β̂_1/(2ℓ_1²) ψ_Z^T ψ_Z z_1 - z_1/2 - ε̂_1 tanh(z_1/κ) + ẏ_r."""
    return (
        -gains.lam[0] * z1
        - theta_psi1
        - beta / (2.0 * gains.ell**2) * psiz_sq * z1
        - 0.5 * z1  # A18: cancels z_1^2/2 of the Young bound (48)
        - eps * jnp.tanh(z1 / gains.kappa)
        + yr_dot
    )


def alpha_next(
    gains: Gains, i: int, zi: Array, z_prev: Array, adot_prev: Array, e1: Array, omega_i: Array,
    theta_psi_i: Array,
) -> Array:
    """Eq. (55) for step i+1 (0-based i = 1..n-1): α_{i+1,d} = -λ z - z_prev + α̇_prev - k e_1 - ω̂ tanh(z/κ)
    - θ̂^T ψ; for i = n-1 it is the bracket N of (56), v = N/ĉ."""
    return (
        -gains.lam[i] * zi
        - z_prev
        + adot_prev
        - gains.K[i] * e1
        - omega_i * jnp.tanh(zi / gains.kappa)
        - theta_psi_i
    )


def control(
    gains: Gains,
    rules: fuzzy.FuzzyRules,
    cs: ControllerState,
    y: Array,
    yr: Array,
    yr_dot: Array,
    init: bool = False,
) -> tuple[Array, Aux]:
    """Control input v of (56) and the intermediate signals.

    With ``init=True`` the DSC filters are taken at their initial value α_i(0) = α_{i,d}(0)
    (51), i.e. α_i := α_{i,d} and α̇_i = 0 (used once to initialise the state).
    """
    n = cs.x_hat.shape[0]
    xh = cs.x_hat
    e1 = y - xh[0]  # output estimation error y - x̂_1
    basis = basis_of(gains, rules)
    psi = [basis(xh[: i + 1], i) for i in range(n)]  # ψ_i(x̂̄_i)
    theta_psi = jnp.stack([sum0(cs.theta[i] * psi[i]) for i in range(n)])
    z1 = y - yr
    psiz = basis(jnp.stack([z1, y]), n)  # ψ_Z(Z_1), Z_1 = [z_1, y] (A19)
    psiz_sq = sum0(psiz * psiz)
    a_d = alpha_first(gains, z1, theta_psi[0], psiz_sq, cs.beta, cs.eps, yr_dot)  # eq. (54)
    zs, ads, adots, alphas = [z1], [], [], []
    for i in range(1, n):
        alpha_prev = a_d if init else cs.alpha[i - 1]
        adot_prev = (a_d - alpha_prev) / gains.tau[i - 1]  # (50): α̇ = (α_d - α)/τ
        ads.append(a_d)
        adots.append(adot_prev)
        alphas.append(alpha_prev)
        zi = xh[i] - alpha_prev
        zs.append(zi)
        # eq. (55) for 2 <= i <= n-1; for i = n this is the bracket N of (56)
        a_d = alpha_next(gains, i, zi, zs[i - 1], adot_prev, e1, cs.omega[i - 1], theta_psi[i])
    bracket = a_d
    v = bracket / cs.c_hat  # eq. (56)
    aux = Aux(
        z=jnp.stack(zs),
        alpha_d=jnp.stack(ads),
        alpha_dot=jnp.stack(adots),
        alpha=jnp.stack(alphas),
        psi=jnp.stack(psi),
        theta_psi=theta_psi,
        psiz_sq=psiz_sq,
        bracket=bracket,
    )
    return v, aux


def c_hat_rhs(
    gains: Gains, a: Array, c_hat: Array, c0: Array, v: Array, projection: bool, smooth: float = 0.0
) -> Array:
    """dĉ/dt of (60), with the projection of S-8 when ``projection`` is set.

    ĉ̇ = -a ĉ v^2 - σ_2 (ĉ - ĉ_0), a = 16 ς ε ||P||^2 (:func:`c_law_gain`, computed once per
    run); projected: 0 if ĉ <= ĉ_min and the RHS < 0.

    ``smooth`` = s > 0 (ĉ units, a training surrogate only): the gate 1[ĉ <= ĉ_min] becomes
    sigmoid((ĉ_min - ĉ)/s), one half on the floor.  A loop resting on ĉ_min then dips below it
    inside each RK4 step (by O(h |RHS|)) before the clamp lifts it back, where the exact gate
    holds it there: a different discretisation of the same projected ODE (both tend to it as
    h -> 0), not the exact model's limit as s -> 0.  Its point: the exact gate's gradient is
    dominated by the resting loops (docs/methods.md, "Smoothing").
    """
    rhs = -a * c_hat * v * v - gains.sigma_c * (c_hat - c0)
    if projection and smooth > 0:
        rhs = rhs - jax.nn.sigmoid((gains.c_min - c_hat) / smooth) * jnp.minimum(rhs, 0.0)
    elif projection:
        rhs = jnp.where((c_hat <= gains.c_min) & (rhs < 0), jnp.zeros_like(rhs), rhs)
    return rhs


def adaptive_derivatives(
    gains: Gains, cs: Any, z: Array, psi: Array, theta_psi: Array, psiz_sq: Array, y: Array, v: Array,
    c0: Array, a: Array, projection: bool, smooth: float = 0.0,
) -> dict[str, Array]:
    """Time derivatives of the observer (15) and the adaptive laws (60)-(61), shared by every
    controller built on this observer (DSC and exact backstepping).

    ``cs``: any state with fields x_hat, theta, beta, eps, omega, c_hat (:class:`ControllerState`);
    z (n,) the error surfaces, psi (n, Q), theta_psi (n,), psiz_sq () as in :class:`Aux`.
    Returns {field: derivative} for those six fields.
    """
    z1 = z[0]
    th = jnp.tanh(z / gains.kappa)

    def per_rule(g: Array) -> Array:  # (n, *batch) -> (n, 1, *batch); per-rule (n, Q, *batch) as is
        return g if g.ndim == cs.theta.ndim else g[:, None]

    return {
        "x_hat": observer.derivatives(cs.x_hat, y, theta_psi, gains.K, cs.c_hat, v),  # (15)
        "theta": per_rule(gains.gamma) * z[:, None] * psi - per_rule(gains.sigma_theta) * cs.theta,  # (61)
        "beta": psiz_sq * z1 * z1 - gains.sigma_beta * cs.beta,  # (60), A16
        "eps": z1 * th[0] - gains.sigma_eps * cs.eps,  # (60)
        "omega": z[1:] * th[1:] - gains.sigma_omega * cs.omega,  # (61), A17
        "c_hat": c_hat_rhs(gains, a, cs.c_hat, c0, v, projection, smooth),  # (60), S-8
    }


def derivatives(
    gains: Gains,
    cs: ControllerState,
    aux: Aux,
    y: Array,
    v: Array,
    c0: Array,
    a: Array,
    projection: bool,
    smooth: float = 0.0,
) -> ControllerState:
    """Time derivatives of every controller state: observer (15), filters (50), laws (60)-(61)."""
    d = adaptive_derivatives(gains, cs, aux.z, aux.psi, aux.theta_psi, aux.psiz_sq, y, v, c0, a, projection, smooth)
    return ControllerState(alpha=aux.alpha_dot, **d)  # (50): α̇ = (α_d - α)/τ
