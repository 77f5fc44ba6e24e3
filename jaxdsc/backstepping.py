"""Exact adaptive fuzzy backstepping: the paper's design without the DSC filters (50)-(52).

Dynamic surface control passes each virtual control α_{i,d} through a first-order filter so that
its derivative is available algebraically, α̇_i = (α_{i,d} - α_i)/τ_i; the price is the
boundary-layer error α_i - α_{i,d}.  Backstepping proper uses the virtual controls themselves,

    z_1 = y - y_r,   z_{i+1} = x̂_{i+1} - α_i,   α_1 by (54),  α_i by (55) with α̇_{i-1} exact,
    v = α_n / ĉ  (the bracket of (56)),

and needs the time derivative of every α_i: the "explosion of complexity" that DSC avoids.  Here
α̇_i is computed by ``jax.jvp`` of α_i along the controller's own vector field — α_i is a function
of what the controller knows, X = (x̂_1..x̂_i, θ̂_1..θ̂_i, β̂_1, ε̂_1, ω̂_2..ω̂_i, y, t) — so
α̇_{n-1} is an (n-1)-deep nest of forward-mode derivatives.  The tangent of each argument is its
known rate: the observer (15) for x̂_j (j < n), the adaptive laws (60)-(61) for the estimates, 1 for
t (the reference enters through y_r(t), ẏ_r(t)) and, for the measured output y, the observer's
estimate of ẏ, x̂̇_1 = x̂_2 + θ̂_1^T ψ_1 + k_1 (y - x̂_1).  The true ẏ = x_2 + f_1 + ... is not known
in output feedback; the difference is the observer error, the same quantity the DSC analysis
bounds (docs/controllers.md).

The observer, the fuzzy approximators and the adaptive laws are those of
:mod:`jaxdsc.controller` (the same functions); the state has no filter outputs α_i.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import controller, fuzzy
from ._ops import sum0
from ._pytree import pytree_dataclass
from .controller import Gains
from .reference import SumOfSines

Array = jax.Array


@pytree_dataclass
class BacksteppingState:
    """Controller states of exact backstepping (no DSC filters): x_hat (n,) observer (15),
    theta (n, Q) θ̂_i (61), beta, eps β̂_1, ε̂_1 (60), omega (n-1,) ω̂_i (61), c_hat ĉ (60)."""

    x_hat: Array
    theta: Array
    beta: Array
    eps: Array
    omega: Array
    c_hat: Array


class BacksteppingAux(NamedTuple):
    """Signals of one evaluation: z (n,) error surfaces, alpha (n-1,) virtual controls α_i,
    alpha_dot (n-1,) their exact derivatives, psi (n, Q), theta_psi (n,), psiz_sq (), bracket N."""

    z: Array
    alpha: Array
    alpha_dot: Array
    psi: Array
    theta_psi: Array
    psiz_sq: Array
    bracket: Array


class _Known(NamedTuple):
    """The arguments of the virtual controls: everything the controller knows at time t."""

    cs: BacksteppingState
    y: Array
    t: Array


def _virtual(gains: Gains, rules: fuzzy.FuzzyRules, ref: SumOfSines, k: int, X: _Known) -> list[Array]:
    """[α_1, ..., α_k] at X (k <= n; α_n is the bracket N of (56)), each α_i with the exact α̇_{i-1}."""
    cs, y, t = X
    xh = cs.x_hat
    basis = controller.basis_of(gains, rules)
    z1 = y - ref.value(t)
    if k == 1:
        psiz = basis(jnp.stack([z1, y]), xh.shape[0])  # ψ_Z(Z_1) (A19)
        theta_psi1 = sum0(cs.theta[0] * basis(xh[:1], 0))
        return [controller.alpha_first(gains, z1, theta_psi1, sum0(psiz * psiz), cs.beta, cs.eps,
                                       ref.derivative(t))]  # eq. (54)
    prev = _virtual(gains, rules, ref, k - 1, X)
    _, adot = jax.jvp(lambda X_: _virtual(gains, rules, ref, k - 1, X_)[-1], (X,),
                      (_field(gains, rules, ref, prev, X),))  # α̇_{k-1}, exact
    i = k - 1  # 0-based index of this step
    zi = xh[i] - prev[-1]
    z_prev = z1 if k == 2 else xh[i - 1] - prev[-2]
    theta_psi = sum0(cs.theta[i] * basis(xh[: i + 1], i))
    return prev + [controller.alpha_next(gains, i, zi, z_prev, adot, y - xh[0], cs.omega[i - 1], theta_psi)]


def _field(gains: Gains, rules: fuzzy.FuzzyRules, ref: SumOfSines, alphas: list[Array], X: _Known) -> _Known:
    """Tangent of X along the closed loop as the controller knows it, for differentiating α_k
    (k = len(alphas)): the observer (15) for x̂, the adaptive laws (60)-(61) for the estimates,
    x̂̇_1 for y and 1 for t.  Only the surfaces z_1..z_k are known here (z_{k+1}.. need α_k itself),
    so the rates of θ̂_j, ω̂_j for j > k, of x̂_n and of ĉ (which need them or v) are wrong, but
    α_k does not depend on those arguments: their tangents do not enter α̇_k."""
    cs, y, t = X
    xh = cs.x_hat
    n = xh.shape[0]
    basis = controller.basis_of(gains, rules)
    psi = jnp.stack([basis(xh[: j + 1], j) for j in range(n)])
    theta_psi = jnp.stack([sum0(cs.theta[j] * psi[j]) for j in range(n)])
    z1 = y - ref.value(t)
    zero = jnp.zeros_like(y)
    z = jnp.stack([z1] + [xh[j] - alphas[j - 1] for j in range(1, len(alphas))] + [zero] * (n - len(alphas)))
    psiz = basis(jnp.stack([z1, y]), n)
    d = controller.adaptive_derivatives(gains, cs, z, psi, theta_psi, sum0(psiz * psiz), y, zero, cs.c_hat,
                                        zero, False)
    return _Known(cs=BacksteppingState(**d), y=d["x_hat"][0], t=jnp.ones_like(t))  # ẏ ≈ x̂̇_1 (15)


def control(
    gains: Gains, rules: fuzzy.FuzzyRules, ref: SumOfSines, cs: BacksteppingState, y: Array, t: Array
) -> tuple[Array, BacksteppingAux]:
    """Control input v = N/ĉ of (56) with the exact virtual controls, and the intermediate signals.

    gains: the DSC :class:`~jaxdsc.controller.Gains` (τ_i unused); y: measured output; t: time (s).
    """
    n = cs.x_hat.shape[0]
    X = _Known(cs=cs, y=y, t=t)
    if n == 1:
        alphas, adots = _virtual(gains, rules, ref, 1, X), []
    else:
        # α_1..α_{n-1} and their exact derivatives in one jvp, then the bracket N (= α_n)
        prim = _virtual(gains, rules, ref, n - 1, X)
        alphas, adots = jax.jvp(lambda X_: _virtual(gains, rules, ref, n - 1, X_), (X,),
                                (_field(gains, rules, ref, prim, X),))
    basis = controller.basis_of(gains, rules)
    xh = cs.x_hat
    psi = [basis(xh[: j + 1], j) for j in range(n)]
    theta_psi = jnp.stack([sum0(cs.theta[j] * psi[j]) for j in range(n)])
    z1 = y - ref.value(t)
    zs = [z1] + [xh[j] - alphas[j - 1] for j in range(1, n)]
    psiz = basis(jnp.stack([z1, y]), n)
    psiz_sq = sum0(psiz * psiz)
    if n == 1:
        bracket = alphas[0]
    else:
        i = n - 1
        bracket = controller.alpha_next(gains, i, zs[i], zs[i - 1], adots[-1], y - xh[0], cs.omega[i - 1],
                                        theta_psi[i])  # eq. (56) with the exact α̇_{n-1}
    v = bracket / cs.c_hat
    z = jnp.stack(zs)
    empty = jnp.zeros((0,) + jnp.shape(y), y.dtype)
    aux = BacksteppingAux(
        z=z,
        alpha=jnp.stack(alphas[: n - 1]) if n > 1 else empty,
        alpha_dot=jnp.stack(adots) if n > 1 else empty,
        psi=jnp.stack(psi),
        theta_psi=theta_psi,
        psiz_sq=psiz_sq,
        bracket=bracket,
    )
    return v, aux
