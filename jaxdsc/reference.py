"""Reference trajectories y_r(t) with the derivatives the controller needs (Assumption 3)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._ops import sum0
from ._pytree import pytree_dataclass

Array = jax.Array


@pytree_dataclass
class SumOfSines:
    """y_r(t) = offset + sum_j amplitude_j sin(frequency_j t + phase_j).

    amplitude, frequency (rad/s), phase (rad): (m,) arrays (or (m, *batch)); offset: scalar.  All traced, so a
    Monte Carlo study can vary them.  The paper's reference (S-7.3) is
    0.5 sin(0.5 t) + 0.5 sin(t).
    """

    amplitude: Array
    frequency: Array
    phase: Array
    offset: Array

    def value(self, t: Array) -> Array:
        """y_r(t), scalar t -> scalar."""
        return self.offset + sum0(self.amplitude * jnp.sin(self.frequency * t + self.phase))

    def derivative(self, t: Array) -> Array:
        """dy_r/dt at t."""
        return sum0(self.amplitude * self.frequency * jnp.cos(self.frequency * t + self.phase))

    @staticmethod
    def paper() -> SumOfSines:
        """y_r = 0.5 sin(0.5 t) + 0.5 sin t (S-7.3)."""
        return SumOfSines(
            amplitude=jnp.array([0.5, 0.5]),
            frequency=jnp.array([0.5, 1.0]),
            phase=jnp.zeros(2),
            offset=jnp.array(0.0),
        )
