"""A tiny task whose episodes end early, for the tests of ``transition_mask`` handling."""

import dataclasses

import jax.numpy as jnp

from envs.pendulum import Pendulum


@dataclasses.dataclass(frozen=True)
class FallingPendulum(Pendulum):
    """The pendulum whose episode ends once it leans more than ``limit`` rad from upright."""

    limit: float = 0.4

    def terminal(self, state):
        return jnp.abs(state[0]) > self.limit
