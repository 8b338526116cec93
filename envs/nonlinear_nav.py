"""Nonlinear navigation: reach a goal through a spatially varying flow and terrain.

Paper Fig. 1b (2D navigation with highly nonlinear dynamics; near-identity
observations of position and heading with sinusoidal distortions and noise
``R = I``). The paper publishes no equations; the model below and all its
constants are our choices.

State ``s = [x, y, theta]`` (heading unwrapped). Action ``a = [v, w] in [-1,
1]^2``: normalized forward speed and turn rate. The discrete-time map (it *is*
the model; there is no underlying ODE) couples the robot to a position-
dependent traction field, a current and a vortex::

    speed  = max_speed v (1 + traction sin(x) cos(y))
    x'     = x + dt (speed cos(theta) + current sin(y))
    y'     = y + dt (speed sin(theta) + current cos(x))
    theta' = theta + dt (max_turn w + vortex sin(x + y))

so the effect of an action depends on where the robot is, and a learner has
to model the sinusoidal fields. ``s' = f(s, a) + N(0, Q)``.

Observation ``g(s) = [x + d sin(y), y + d sin(x), theta + d sin(x + y)]``
with distortion ``d`` (near-identity, smooth), plus ``N(0, R)``, ``R = I``.
Reward ``r = -||p' - goal|| - ctrl_cost ||a||^2`` (``p'`` the next position).

Constants (defaults): ``dt = 0.1`` s, ``horizon = 50``, ``max_speed = 1``
m/s, ``max_turn = 2`` rad/s, ``traction = 0.5``, ``current = 0.3`` m/s,
``vortex = 0.5`` rad/s, ``d = 0.3``, goal ``(2, 2)``, ``s_0 ~ N(0, 0.1^2
I)``, ``ctrl_cost = 0.01``, ``Q = 1e-3 I``, ``R = I``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from envs._base import GaussianTask


@dataclasses.dataclass(frozen=True)
class NonlinearNav(GaussianTask):
    """Navigation through sinusoidal traction, current and vortex fields."""

    dt: float = 0.1
    horizon: int = 50
    max_speed: float = 1.0
    max_turn: float = 2.0
    traction: float = 0.5
    current: float = 0.3
    vortex: float = 0.5
    distortion: float = 0.3
    goal: tuple[float, float] = (2.0, 2.0)
    init_std: float = 0.1
    ctrl_cost: float = 0.01
    transition_noise: float = 1e-3
    obs_noise: float = 1.0

    state_dim: ClassVar[int] = 3
    obs_dim: ClassVar[int] = 3
    action_dim: ClassVar[int] = 2
    angle_dims: ClassVar[tuple[int, ...]] = (2,)
    _positive: ClassVar[tuple[str, ...]] = ("dt", "max_speed", "max_turn", "obs_noise")
    _nonnegative: ClassVar[tuple[str, ...]] = (
        "traction",
        "current",
        "vortex",
        "distortion",
        "init_std",
        "ctrl_cost",
        "transition_noise",
    )
    _vectors: ClassVar[dict[str, int]] = {"goal": 2}

    def _init_mean(self) -> np.ndarray:
        return np.zeros(3)

    def _init_var(self) -> np.ndarray:
        return np.full(3, self.init_std**2)

    def _dynamics(self, state: jax.Array, action: jax.Array) -> jax.Array:
        x, y, theta = state[0], state[1], state[2]
        speed = self.max_speed * action[0] * (1.0 + self.traction * jnp.sin(x) * jnp.cos(y))
        dx = speed * jnp.cos(theta) + self.current * jnp.sin(y)
        dy = speed * jnp.sin(theta) + self.current * jnp.cos(x)
        dtheta = self.max_turn * action[1] + self.vortex * jnp.sin(x + y)
        return state + self.dt * jnp.stack([dx, dy, dtheta])

    def observation_fn(self, state: jax.Array) -> jax.Array:
        """Near-identity with sinusoidal distortions; ``(3,) -> (3,)``."""
        x, y, theta = state[0], state[1], state[2]
        d = self.distortion
        return jnp.stack([x + d * jnp.sin(y), y + d * jnp.sin(x), theta + d * jnp.sin(x + y)])

    def reward(self, state: jax.Array, action: jax.Array, next_state: jax.Array) -> jax.Array:
        """``-||p' - goal|| - ctrl_cost ||a||^2``; ``()``."""
        del state
        goal = jnp.asarray(self.goal, next_state.dtype)
        return -jnp.linalg.norm(next_state[:2] - goal) - self.ctrl_cost * jnp.sum(action**2)
