"""Differential-drive navigation: drive a two-wheeled robot to a goal.

Paper Fig. 1c (standard differential-drive kinematics; observation = state
plus a small noise, ``R = 0.1 I``). All constants are our choices.

State ``s = [x, y, theta]`` (heading unwrapped). Action ``a = [a_l, a_r] in
[-1, 1]^2``: normalized left and right wheel ground speeds, ``v_l =
max_wheel_speed a_l``, ``v_r = max_wheel_speed a_r``. Differential-drive
kinematics with wheel base ``b``::

    v     = (v_l + v_r) / 2          omega = (v_r - v_l) / b

held constant over ``dt`` and integrated exactly along the arc::

    [x', y'] = [x, y] + v dt sinc(omega dt / 2) [cos, sin](theta + omega dt / 2)
    theta'   = theta + omega dt

then ``s' = f(s, a) + N(0, Q)``. Observation ``o = s + N(0, R)``, ``R = 0.1
I``. Reward ``r = -||p' - goal|| - ctrl_cost ||a||^2``.

Constants (defaults): ``dt = 0.1`` s, ``horizon = 50``, ``max_wheel_speed =
1`` m/s, ``b = 0.5`` m (so ``|omega| <= 4`` rad/s), goal ``(2, 1)``, ``s_0 ~
N(0, 0.05^2 I)``, ``ctrl_cost = 0.01``, ``Q = 1e-3 I``, ``R = 0.1 I``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from envs._base import GaussianTask, body_velocity_step


def wheel_kinematics(action: jax.Array, max_wheel_speed: float, wheel_base: float) -> tuple[jax.Array, jax.Array]:
    """``(v, omega)`` of a differential drive from normalized wheel speeds ``(2,)``."""
    left, right = max_wheel_speed * action[0], max_wheel_speed * action[1]
    return 0.5 * (left + right), (right - left) / wheel_base


@dataclasses.dataclass(frozen=True)
class DiffDrive(GaussianTask):
    """Differential-drive robot driving to a goal in free space."""

    dt: float = 0.1
    horizon: int = 50
    max_wheel_speed: float = 1.0
    wheel_base: float = 0.5
    goal: tuple[float, float] = (2.0, 1.0)
    init_std: float = 0.05
    ctrl_cost: float = 0.01
    transition_noise: float = 1e-3
    obs_noise: float = 0.1

    state_dim: ClassVar[int] = 3
    obs_dim: ClassVar[int] = 3
    action_dim: ClassVar[int] = 2
    angle_dims: ClassVar[tuple[int, ...]] = (2,)
    obs_angle_dims: ClassVar[tuple[int, ...]] = (2,)
    _positive: ClassVar[tuple[str, ...]] = ("dt", "max_wheel_speed", "wheel_base", "obs_noise")
    _nonnegative: ClassVar[tuple[str, ...]] = ("init_std", "ctrl_cost", "transition_noise")
    _vectors: ClassVar[dict[str, int]] = {"goal": 2}

    def _init_mean(self) -> np.ndarray:
        return np.zeros(3)

    def _init_var(self) -> np.ndarray:
        return np.full(3, self.init_std**2)

    def _dynamics(self, state: jax.Array, action: jax.Array) -> jax.Array:
        speed, turn_rate = wheel_kinematics(action, self.max_wheel_speed, self.wheel_base)
        return body_velocity_step(state, speed, jnp.zeros_like(speed), turn_rate, self.dt)

    def observation_fn(self, state: jax.Array) -> jax.Array:
        """``g(s) = s``; ``(3,) -> (3,)``."""
        return state

    def reward(self, state: jax.Array, action: jax.Array, next_state: jax.Array) -> jax.Array:
        """``-||p' - goal|| - ctrl_cost ||a||^2``; ``()``."""
        del state
        goal = jnp.asarray(self.goal, next_state.dtype)
        return -jnp.linalg.norm(next_state[:2] - goal) - self.ctrl_cost * jnp.sum(action**2)
