"""Planar two-link arm with joint friction: move the end-effector to a target.

Paper Fig. 1e (frictional joint dynamics; observation = joint angles plus
``N(0, 0.1 I)``). All constants are our choices.

State ``s = [q1, q2, q1_dot, q2_dot]`` (joint angles unwrapped; ``q2``
relative to link 1). Action ``a in [-1, 1]^2``: normalized joint torques,
``tau = max_torque a``. The arm moves in a horizontal plane (no gravity);
links are uniform rods of mass ``m_i`` and length ``l_i`` (centre of mass at
``l_i / 2``, inertia ``I_i = m_i l_i^2 / 12``). Manipulator equation::

    M(q) q_ddot + C(q, q_dot) + F(q_dot) = tau
    M11 = I1 + I2 + m1 c1^2 + m2 (l1^2 + c2^2 + 2 l1 c2 cos q2)
    M12 = M21 = I2 + m2 (c2^2 + l1 c2 cos q2),   M22 = I2 + m2 c2^2
    C   = h [-(2 q1_dot q2_dot + q2_dot^2), q1_dot^2],   h = m2 l1 c2 sin q2
    F   = b q_dot + mu tanh(q_dot / eps)     (viscous + smoothed Coulomb)

with ``c_i = l_i / 2``; ``q_ddot`` by the closed-form 2x2 inverse, integrated
over ``dt`` with ``substeps`` RK4 steps. Without friction the kinetic energy
``q_dot^T M(q) q_dot / 2`` is conserved (tested); with it, it only decreases.
Then ``s' = f(s, a) + N(0, Q)``.

Observation ``o = [q1, q2] + N(0, R)``, ``R = 0.1 I``: velocities are hidden.
Reward ``r = -||ee(q') - target|| - ctrl_cost ||a||^2`` with the forward
kinematics ``ee(q) = l1 [cos q1, sin q1] + l2 [cos(q1 + q2), sin(q1 + q2)]``.

Constants (defaults): ``dt = 0.05`` s, ``horizon = 60``, ``substeps = 2``,
``m1 = m2 = 1`` kg, ``l1 = l2 = 0.5`` m, ``b = 0.2`` N m s/rad, ``mu = 0.1``
N m, ``eps = 0.1`` rad/s (the stiffness ``(b + mu / eps) / M22 ~ 14 /s`` is
well inside RK4's stability region at ``dt / substeps = 0.025`` s),
``max_torque = 2`` N m, target ``(0.3, 0.6)`` m (reach 1 m), ``s_0 ~ N(0,
0.1^2 I)`` (arm stretched along x), ``ctrl_cost = 0.01``, ``Q = 1e-3 I``,
``R = 0.1 I``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from envs._base import GaussianTask, rk4


@dataclasses.dataclass(frozen=True)
class TwoLinkArm(GaussianTask):
    """Planar two-link arm with viscous and smoothed Coulomb joint friction."""

    dt: float = 0.05
    horizon: int = 60
    substeps: int = 2
    mass1: float = 1.0
    mass2: float = 1.0
    length1: float = 0.5
    length2: float = 0.5
    damping: float = 0.2
    coulomb: float = 0.1
    coulomb_smoothing: float = 0.1
    max_torque: float = 2.0
    target: tuple[float, float] = (0.3, 0.6)
    init_std: float = 0.1
    ctrl_cost: float = 0.01
    transition_noise: float = 1e-3
    obs_noise: float = 0.1

    state_dim: ClassVar[int] = 4
    obs_dim: ClassVar[int] = 2
    action_dim: ClassVar[int] = 2
    angle_dims: ClassVar[tuple[int, ...]] = (0, 1)
    obs_angle_dims: ClassVar[tuple[int, ...]] = (0, 1)
    _positive: ClassVar[tuple[str, ...]] = (
        "dt",
        "mass1",
        "mass2",
        "length1",
        "length2",
        "coulomb_smoothing",
        "max_torque",
        "obs_noise",
    )
    _nonnegative: ClassVar[tuple[str, ...]] = ("damping", "coulomb", "init_std", "ctrl_cost", "transition_noise")
    _counts: ClassVar[tuple[str, ...]] = ("horizon", "substeps")
    _vectors: ClassVar[dict[str, int]] = {"target": 2}

    def _init_mean(self) -> np.ndarray:
        return np.zeros(4)

    def _init_var(self) -> np.ndarray:
        return np.full(4, self.init_std**2)

    def mass_matrix(self, q: jax.Array) -> jax.Array:
        """``M(q)``; ``(2,) -> (2, 2)``."""
        m1, m2, l1, l2 = self.mass1, self.mass2, self.length1, self.length2
        c1, c2 = 0.5 * l1, 0.5 * l2
        i1, i2 = m1 * l1**2 / 12.0, m2 * l2**2 / 12.0
        cos2 = jnp.cos(q[1])
        m11 = i1 + i2 + m1 * c1**2 + m2 * (l1**2 + c2**2 + 2.0 * l1 * c2 * cos2)
        m12 = i2 + m2 * (c2**2 + l1 * c2 * cos2)
        m22 = (i2 + m2 * c2**2) * jnp.ones_like(cos2)
        return jnp.stack([jnp.stack([m11, m12]), jnp.stack([m12, m22])])

    def _deriv(self, state: jax.Array, action: jax.Array) -> jax.Array:
        q, qd = state[:2], state[2:]
        mass = self.mass_matrix(q)
        h = self.mass2 * self.length1 * 0.5 * self.length2 * jnp.sin(q[1])
        coriolis = h * jnp.stack([-(2.0 * qd[0] * qd[1] + qd[1] ** 2), qd[0] ** 2])
        friction = self.damping * qd + self.coulomb * jnp.tanh(qd / self.coulomb_smoothing)
        rhs = self.max_torque * action - coriolis - friction
        # Closed-form inverse of the symmetric positive-definite 2x2 M(q).
        det = mass[0, 0] * mass[1, 1] - mass[0, 1] ** 2
        qdd0 = (mass[1, 1] * rhs[0] - mass[0, 1] * rhs[1]) / det
        qdd1 = (mass[0, 0] * rhs[1] - mass[0, 1] * rhs[0]) / det
        return jnp.concatenate([qd, jnp.stack([qdd0, qdd1])])

    def _dynamics(self, state: jax.Array, action: jax.Array) -> jax.Array:
        return rk4(self._deriv, state, action, self.dt, int(self.substeps))

    def kinetic_energy(self, state: jax.Array) -> jax.Array:
        """``q_dot^T M(q) q_dot / 2``; ``(4,) -> ()``."""
        qd = state[2:]
        return 0.5 * qd @ self.mass_matrix(state[:2]) @ qd

    def end_effector(self, q: jax.Array) -> jax.Array:
        """Forward kinematics ``ee(q)``; ``(2,) -> (2,)``."""
        elbow = self.length1 * jnp.stack([jnp.cos(q[0]), jnp.sin(q[0])])
        return elbow + self.length2 * jnp.stack([jnp.cos(q[0] + q[1]), jnp.sin(q[0] + q[1])])

    def observation_fn(self, state: jax.Array) -> jax.Array:
        """Joint angles ``[q1, q2]``; ``(4,) -> (2,)``."""
        return state[:2]

    def reward(self, state: jax.Array, action: jax.Array, next_state: jax.Array) -> jax.Array:
        """``-||ee(q') - target|| - ctrl_cost ||a||^2``; ``()``."""
        return self.observation_reward(state[:2], action, next_state[:2])

    def observation_reward(self, observation: jax.Array, action: jax.Array, next_observation: jax.Array) -> jax.Array:
        """The reward from the observed joint angles ``o' = q'`` (it depends on nothing else); ``()``."""
        del observation
        target = jnp.asarray(self.target, next_observation.dtype)
        distance = jnp.linalg.norm(self.end_effector(next_observation) - target)
        return -distance - self.ctrl_cost * jnp.sum(action**2)
