"""Occluded cart-pole: balance a pole on a cart observing only ``x`` and ``theta``.

Paper Fig. 1f and the table of §VII-B: the velocities of the base and the
pendulum are hidden; ``Q = 1e-6 I``, ``R = 1e-4 I``; true constants base mass
1.0 kg, pendulum mass 1.0 kg, length 1.0 m, force coefficient 10.0 N; two
misspecified prior models ``f~1`` (length 5.0 m, force 3.0 N) and ``f~2``
(base mass 4.0 kg, pendulum mass 3.0 kg, length 2.0 m), available as
``prior_ssm(1)`` and ``prior_ssm(2)``. The equations, ``dt``, horizon,
initial distribution and reward are our choices.

State ``s = [x, theta, x_dot, theta_dot]`` (``theta = 0`` upright,
unwrapped). Action ``a in [-1, 1]``, force ``F = force_coef a``. A point mass
``m`` on a massless pole of length ``l`` atop a cart of mass ``M``
(frictionless)::

    x_ddot     = (F + m sin(theta) (l theta_dot^2 - g cos(theta))) / (M + m sin^2(theta))
    theta_ddot = (g sin(theta) - x_ddot cos(theta)) / l

integrated over ``dt`` with ``substeps`` RK4 steps; the energy ``(M + m)
x_dot^2 / 2 + m l x_dot theta_dot cos(theta) + m l^2 theta_dot^2 / 2 + m g l
cos(theta)`` is conserved without force (tested). Then ``s' = f(s, a) + N(0,
Q)``.

Observation ``o = [x, theta] + N(0, R)``. Reward, a known function of ``x``
and ``theta``: ``r = cos(theta') - position_cost x'^2``.

Constants (defaults): ``dt = 0.05`` s, ``horizon = 100``, ``substeps = 2``,
``g = 9.81``, ``position_cost = 0.1``, ``s_0 ~ N(0, diag(0.05^2, 0.1^2,
0.05^2, 0.1^2))``, ``Q = 1e-6 I``, ``R = 1e-4 I``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from embrl_jax.ssm import GaussianSSM
from envs._base import GaussianTask, rk4

PRIOR_MODELS: dict[int, dict[str, float]] = {
    1: {"pole_length": 5.0, "force_coef": 3.0},
    2: {"cart_mass": 4.0, "pole_mass": 3.0, "pole_length": 2.0},
}
"""The paper's misspecified prior models, as overrides of the true constants."""


@dataclasses.dataclass(frozen=True)
class OccludedCartpole(GaussianTask):
    """Cart-pole balancing with only cart position and pole angle observed."""

    dt: float = 0.05
    horizon: int = 100
    substeps: int = 2
    cart_mass: float = 1.0
    pole_mass: float = 1.0
    pole_length: float = 1.0
    force_coef: float = 10.0
    gravity: float = 9.81
    position_cost: float = 0.1
    init_std: tuple[float, float, float, float] = (0.05, 0.1, 0.05, 0.1)
    transition_noise: float = 1e-6
    obs_noise: float = 1e-4

    state_dim: ClassVar[int] = 4
    obs_dim: ClassVar[int] = 2
    action_dim: ClassVar[int] = 1
    angle_dims: ClassVar[tuple[int, ...]] = (1,)
    obs_angle_dims: ClassVar[tuple[int, ...]] = (1,)
    _positive: ClassVar[tuple[str, ...]] = (
        "dt",
        "cart_mass",
        "pole_mass",
        "pole_length",
        "force_coef",
        "gravity",
        "obs_noise",
    )
    _nonnegative: ClassVar[tuple[str, ...]] = ("position_cost", "transition_noise")
    _counts: ClassVar[tuple[str, ...]] = ("horizon", "substeps")
    _vectors: ClassVar[dict[str, int]] = {"init_std": 4}

    def __post_init__(self):
        super().__post_init__()
        if any(v < 0 for v in self.init_std):
            raise ValueError(f"OccludedCartpole: init_std must be >= 0, got {self.init_std!r}")

    def _init_mean(self) -> np.ndarray:
        return np.zeros(4)

    def _init_var(self) -> np.ndarray:
        return np.asarray(self.init_std, np.float64) ** 2

    def _deriv(self, state: jax.Array, action: jax.Array) -> jax.Array:
        theta, x_dot, theta_dot = state[1], state[2], state[3]
        cart, pole, length, g = self.cart_mass, self.pole_mass, self.pole_length, self.gravity
        sin, cos = jnp.sin(theta), jnp.cos(theta)
        force = self.force_coef * action[0]
        x_ddot = (force + pole * sin * (length * theta_dot**2 - g * cos)) / (cart + pole * sin**2)
        theta_ddot = (g * sin - x_ddot * cos) / length
        return jnp.stack([x_dot, theta_dot, x_ddot, theta_ddot])

    def _dynamics(self, state: jax.Array, action: jax.Array) -> jax.Array:
        return rk4(self._deriv, state, action, self.dt, int(self.substeps))

    def energy(self, state: jax.Array) -> jax.Array:
        """Mechanical energy of the cart-pole; ``(4,) -> ()``."""
        theta, x_dot, theta_dot = state[1], state[2], state[3]
        cart, pole, length = self.cart_mass, self.pole_mass, self.pole_length
        kinetic = (
            0.5 * (cart + pole) * x_dot**2
            + pole * length * x_dot * theta_dot * jnp.cos(theta)
            + 0.5 * pole * length**2 * theta_dot**2
        )
        return kinetic + pole * self.gravity * length * jnp.cos(theta)

    def observation_fn(self, state: jax.Array) -> jax.Array:
        """``[x, theta]``; ``(4,) -> (2,)``."""
        return state[:2]

    def reward(self, state: jax.Array, action: jax.Array, next_state: jax.Array) -> jax.Array:
        """``cos(theta') - position_cost x'^2``; ``()``."""
        return self.observation_reward(state[:2], action, next_state[:2])

    def observation_reward(self, observation: jax.Array, action: jax.Array, next_observation: jax.Array) -> jax.Array:
        """The reward from the observed ``o' = [x', theta']`` (it depends on nothing else); ``()``."""
        del observation, action
        return jnp.cos(next_observation[1]) - self.position_cost * next_observation[0] ** 2

    def prior_model(self, index: int) -> "OccludedCartpole":
        """The task with the paper's misspecified constants ``f~1`` or ``f~2``.

        Args:
          index: 1 (length 5.0 m, force 3.0 N) or 2 (base mass 4.0 kg,
            pendulum mass 3.0 kg, length 2.0 m).
        """
        if index not in PRIOR_MODELS:
            raise ValueError(f"prior model index must be one of {sorted(PRIOR_MODELS)}, got {index!r}")
        return dataclasses.replace(self, **PRIOR_MODELS[index])

    def prior_ssm(self, index: int) -> GaussianSSM:
        """``GaussianSSM`` of prior model ``f~index`` (same ``Q``, ``R``, ``mu0``, ``Sigma0``, ``g``).

        Used for the prior-assisted E-step (paper §V-F) and the PO baselines.
        """
        return self.prior_model(index).true_ssm()
