"""Fuzzy logic system, eq. (4)-(6): Gaussian memberships, product inference, centre average.

With singleton fuzzification, product inference and centre-average defuzzification the
fuzzy system is ``y(x) = theta^T psi(x)`` with the normalised basis

    psi_l(x) = prod_j mu_l(x_j) / sum_l' prod_j mu_l'(x_j),
    mu_l(x_j) = exp(-1/2 ((x_j - a_l) / s_l)^2).

Following S-4, rule ``l`` uses the ``l``-th fuzzy set on *every* input component (no grid),
so the rule count ``Q`` is the same for every input dimension.  The basis is computed as a
softmax of log-weights; the common ``x_j^2`` term is removed analytically, so the basis is
finite and exact even for inputs far outside the rule range (S-4: "compute it as a softmax
of the log-weights, so that it does not underflow").
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ._ops import softmax0, sum0
from ._pytree import pytree_dataclass

Array = jax.Array

_X_CLIP = 1e15  # |x| beyond this is treated as this (keeps x^2 finite in float32)


@dataclasses.dataclass(frozen=True)
class FuzzyRules:
    """Static rule base: centres ``a_l`` and widths ``s_l`` of the Q Gaussian sets (hashable)."""

    centres: tuple[float, ...]
    widths: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.centres) != len(self.widths) or len(self.centres) == 0:
            raise ValueError(
                f"FuzzyRules: centres ({len(self.centres)}) and widths ({len(self.widths)}) "
                "must be non-empty and of equal length"
            )
        if not all(np.isfinite(self.centres)):
            raise ValueError("FuzzyRules.centres must be finite")
        if not all(np.isfinite(w) and w > 0 for w in self.widths):
            raise ValueError("FuzzyRules.widths must be finite and > 0")

    @property
    def n_rules(self) -> int:
        return len(self.centres)

    @staticmethod
    def uniform(lo: float, hi: float, q: int, width: float) -> FuzzyRules:
        """``q`` equally spaced centres on [lo, hi], all of width ``width``."""
        c = np.linspace(lo, hi, q)
        return FuzzyRules(tuple(float(v) for v in c), tuple(float(width) for _ in range(q)))


def paper_rules() -> FuzzyRules:
    """The 7 rules of S-4: centres -1.5, -1, ..., 1.5 and width 1."""
    return FuzzyRules.uniform(-1.5, 1.5, 7, 1.0)


def log_weights(x: Array, rules: FuzzyRules) -> Array:
    """Log firing strengths up to an additive constant common to all rules.

    x: (..., d) input; returns (..., Q).
    log w_l = sum_j [ -x_j^2/2 (1/s_l^2 - 1/s_max^2) + x_j a_l/s_l^2 - a_l^2/(2 s_l^2) ]
    (the -x_j^2/(2 s_max^2) part is common to every rule and cancels in the normalisation).
    The reference is the *widest* rule, so the quadratic coefficient is <= 0 and exactly zero
    for every rule of the largest width: for large |x| those rules are then compared through
    their exact linear terms instead of through the rounding of a huge common x^2 term.
    """
    a = np.asarray(rules.centres, dtype=np.float64)
    s2 = np.asarray(rules.widths, dtype=np.float64) ** 2
    quad = -0.5 * (1.0 / s2 - 1.0 / np.max(s2))  # <= 0; exactly zero for the widest rules
    lin = a / s2
    const = -0.5 * a**2 / s2
    x = jnp.clip(x, -_X_CLIP, _X_CLIP)
    dtype = x.dtype
    d = x.shape[-1]
    out = jnp.asarray(d * const, dtype) + jnp.sum(x, axis=-1, keepdims=True) * jnp.asarray(lin, dtype)
    if np.any(quad != 0.0):
        out = out + jnp.sum(x * x, axis=-1, keepdims=True) * jnp.asarray(quad, dtype)
    return out


def basis(x: Array, rules: FuzzyRules) -> Array:
    """Normalised fuzzy basis psi(x), eq. (5): (..., d) -> (..., Q), rows sum to one."""
    return jax.nn.softmax(log_weights(x, rules), axis=-1)


def basis_lead(x: Array, rules: FuzzyRules) -> Array:
    """psi(x) with the component axis *first*: x (d, *batch) -> (Q, *batch).

    Same numbers as :func:`basis`; this layout lets the simulator keep batch axes last.
    """
    a = np.asarray(rules.centres, dtype=np.float64)
    s2 = np.asarray(rules.widths, dtype=np.float64) ** 2
    quad = -0.5 * (1.0 / s2 - 1.0 / np.max(s2))
    lin = a / s2
    const = -0.5 * a**2 / s2
    x = jnp.clip(x, -_X_CLIP, _X_CLIP)
    dtype = x.dtype
    d = x.shape[0]
    tail = (1,) * (x.ndim - 1)
    out = jnp.asarray(d * const, dtype).reshape((-1,) + tail) + sum0(x)[None] * jnp.asarray(
        lin, dtype
    ).reshape((-1,) + tail)
    shift = None
    if np.any(quad != 0.0):
        out = out + sum0(x * x)[None] * jnp.asarray(quad, dtype).reshape((-1,) + tail)
    elif _envelope_gap(d * const, lin) <= _SHIFT_GAP_MAX:
        # equal widths: log w_l is linear in sum(x), so the rules of the extreme slopes bound the
        # max from below within a static gap; shifting by them needs 2 rows instead of Q
        lo, hi = int(np.argmin(lin)), int(np.argmax(lin))
        shift = jnp.maximum(out[lo], out[hi])
    return softmax0(out, shift)


_SHIFT_GAP_MAX = 30.0  # exp(30) ~ 1e13: far from overflow in float32


def _envelope_gap(const: np.ndarray, lin: np.ndarray) -> float:
    """max over s of [max_l (const_l + lin_l s) - max(line of min slope, line of max slope)(s)]:
    how far the max of the lines rises above the two extreme-slope lines (attained where two
    lines cross).  Static (NumPy)."""
    lo, hi = int(np.argmin(lin)), int(np.argmax(lin))
    s = [0.0]
    for i in range(len(lin)):
        for j in range(len(lin)):
            if lin[i] != lin[j]:
                s.append((const[j] - const[i]) / (lin[i] - lin[j]))
    s = np.asarray(s)
    lines = const[:, None] + lin[:, None] * s[None]
    return float(np.max(lines.max(axis=0) - np.maximum(lines[lo], lines[hi])))


def input_dims(n: int) -> tuple[int, ...]:
    """Input dimension of each fuzzy approximator of the order-``n`` controller, in the order of
    :class:`RuleParams`: ψ_1(x̂_1), ..., ψ_n(x̂_1..x̂_n), then ψ_Z(z_1, y) of (A19)."""
    return tuple(range(1, n + 1)) + (2,)


@pytree_dataclass
class RuleParams:
    """A *traced* rule base (tunable, vmappable): every input of every approximator may have its
    own Q centres and widths.

    centres, widths: tuples of n + 1 arrays, entry a of shape (d_a, Q) (batch axes after them),
    d = :func:`input_dims` (ψ_1..ψ_n, ψ_Z).  Membership of rule l on input j of approximator a:
    exp(-(x_j - centres[a][j, l])² / (2 widths[a][j, l]²)), widths > 0.  Set as
    :attr:`jaxdsc.controller.Gains.rules`; None there means the scenario's static
    :class:`FuzzyRules`, shared by every input (S-4).
    """

    centres: tuple
    widths: tuple

    @staticmethod
    def from_rules(rules: FuzzyRules, n: int, dtype: object = None) -> RuleParams:
        """The static rule base as a traced one (the same sets on every input of every approximator)."""
        dtype = dtype or jnp.result_type(float)
        c = jnp.asarray(rules.centres, dtype)
        s = jnp.asarray(rules.widths, dtype)
        dims = input_dims(n)
        return RuleParams(centres=tuple(jnp.broadcast_to(c, (d, c.size)) for d in dims),
                          widths=tuple(jnp.broadcast_to(s, (d, s.size)) for d in dims))


def basis_lead_params(x: Array, centres: Array, widths: Array) -> Array:
    """ψ(x) for per-input traced rules, component axis first: x (d, *batch), centres and widths
    (d, Q, *batch) -> (Q, *batch).  Eq. (5) with mu_jl(x_j) = exp(-(x_j - a_jl)²/(2 s_jl²)).

    As in :func:`log_weights`, the x_j² term of input j is taken relative to its widest rule, so the
    quadratic coefficient is <= 0 and the basis stays finite and exact for huge |x| (the common
    term cancels in the normalisation, so dropping it changes neither ψ nor its derivatives).
    """
    x = jnp.clip(x, -_X_CLIP, _X_CLIP)[:, None]  # (d, 1, *batch)
    s2 = widths * widths
    inv = 1.0 / s2
    inv_min = jax.lax.stop_gradient(jnp.min(inv, axis=1, keepdims=True))  # 1 / widest width², per input
    logw = -0.5 * (inv - inv_min) * x * x + (centres * inv) * x - 0.5 * centres * centres * inv
    return softmax0(sum0(logw))


def basis_reference(x: Array, rules: FuzzyRules) -> Array:
    """Direct product/ratio form of eq. (5) (underflows for large |x|; for tests only)."""
    a = jnp.asarray(rules.centres)
    s = jnp.asarray(rules.widths)
    mu = jnp.exp(-0.5 * ((x[..., :, None] - a) / s) ** 2)  # (..., d, Q)
    w = jnp.prod(mu, axis=-2)
    return w / jnp.sum(w, axis=-1, keepdims=True)
