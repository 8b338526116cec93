"""Inverted pendulum: balance a torque-driven pendulum upright from noisy observations.

Paper Fig. 1a (balancing upright, observation = state + N(0, I)). All
constants below are our choices; the paper publishes none of them.

State ``s = [theta, theta_dot]`` with ``theta = 0`` upright, kept unwrapped
(rewards use ``cos theta``). Action ``a in [-1, 1]`` is the normalized torque
``tau = max_torque * a``. Continuous dynamics (point mass ``m`` on a massless
rod of length ``l``, viscous joint damping ``b``)::

    theta_ddot = (g / l) sin(theta) - b theta_dot / (m l^2) + tau / (m l^2)

integrated over ``dt`` with ``substeps`` classical RK4 steps (with ``b = 0``
the energy ``m l^2 theta_dot^2 / 2 + m g l cos(theta)`` is conserved up to the
integrator's O(dt^4) error; tested). Then ``s' = f(s, a) + N(0, Q)``.

Observation ``o = s + N(0, R)``, ``R = obs_noise * I = I``: one radian of
noise, so the learner must filter. Reward ``r = cos(theta') - ctrl_cost a^2``
(1 upright, -1 hanging). The pendulum starts near upright, ``s_0 ~ N(0,
diag(0.2^2, 0.2^2))``; ``max_torque = 10`` N m just exceeds ``m g l = 9.81``
N m, so a controller can hold the pendulum at any angle and recover from
every start while random torques let it fall. The torque is sized so that
state estimation decides the return: a PD controller on the belief mean of an
EKF or PF with the true model earns about 91 (of 100), the same controller on
the raw observation about 19 (32 episodes, best of four gain pairs). With 5 N m
the pendulum falls before a filter can locate it under R = I, and every
method, the true model's filter included, scores near random.

Constants (defaults): ``dt = 0.05`` s, ``horizon = 100`` (5 s), ``g = 9.81``,
``m = 1`` kg, ``l = 1`` m, ``b = 0.1`` N m s/rad, ``max_torque = 10`` N m,
``ctrl_cost = 0.01``, ``Q = 1e-3 I``, ``R = I``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from envs._base import GaussianTask, rk4


@dataclasses.dataclass(frozen=True)
class Pendulum(GaussianTask):
    """Inverted pendulum (see the module docstring for equations and constants)."""

    dt: float = 0.05
    horizon: int = 100
    gravity: float = 9.81
    mass: float = 1.0
    length: float = 1.0
    damping: float = 0.1
    max_torque: float = 10.0
    ctrl_cost: float = 0.01
    init_std: float = 0.2
    substeps: int = 1
    transition_noise: float = 1e-3
    obs_noise: float = 1.0

    state_dim: ClassVar[int] = 2
    obs_dim: ClassVar[int] = 2
    action_dim: ClassVar[int] = 1
    angle_dims: ClassVar[tuple[int, ...]] = (0,)
    obs_angle_dims: ClassVar[tuple[int, ...]] = (0,)
    _positive: ClassVar[tuple[str, ...]] = ("dt", "gravity", "mass", "length", "max_torque", "obs_noise")
    _nonnegative: ClassVar[tuple[str, ...]] = ("damping", "ctrl_cost", "init_std", "transition_noise")
    _counts: ClassVar[tuple[str, ...]] = ("horizon", "substeps")

    def _init_mean(self) -> np.ndarray:
        return np.zeros(2)

    def _init_var(self) -> np.ndarray:
        return np.full(2, self.init_std**2)

    def _deriv(self, state: jax.Array, action: jax.Array) -> jax.Array:
        theta, theta_dot = state[0], state[1]
        inertia = self.mass * self.length**2
        torque = self.max_torque * action[0]
        theta_ddot = (
            self.gravity / self.length * jnp.sin(theta) + (torque - self.damping * theta_dot) / inertia
        )
        return jnp.stack([theta_dot, theta_ddot])

    def _dynamics(self, state: jax.Array, action: jax.Array) -> jax.Array:
        return rk4(self._deriv, state, action, self.dt, int(self.substeps))

    def energy(self, state: jax.Array) -> jax.Array:
        """Mechanical energy ``m l^2 theta_dot^2 / 2 + m g l cos(theta)``; ``()``."""
        theta, theta_dot = state[..., 0], state[..., 1]
        return 0.5 * self.mass * self.length**2 * theta_dot**2 + self.mass * self.gravity * self.length * jnp.cos(
            theta
        )

    def observation_fn(self, state: jax.Array) -> jax.Array:
        """``g(s) = s``; ``(2,) -> (2,)``."""
        return state

    def reward(self, state: jax.Array, action: jax.Array, next_state: jax.Array) -> jax.Array:
        """``cos(theta') - ctrl_cost a^2``; ``()``."""
        del state
        return jnp.cos(next_state[0]) - self.ctrl_cost * jnp.sum(action**2)
