"""LiDAR navigation: a differential-drive robot in a walled arena sees only range scans.

Paper Fig. 1d (differential-drive dynamics; 16 simulated LiDAR ranges with
noise ``R = I``; the observation model is discontinuous, so EK-EMBRL is not
evaluated; the reward is not known to the learner, ``reward_known = False``).
The arena, obstacle and all constants are our choices.

State ``s = [x, y, theta]`` (heading unwrapped). Action ``a = [a_l, a_r] in
[-1, 1]^2``, normalized wheel speeds, with the kinematics of ``diff_drive``
(exact arc integration). The arena ``[-W, W]^2`` has walls and one circular
obstacle of radius ``rho`` (the robot's radius included) at ``c``; the robot
cannot pass through them: after the kinematic step the position is clipped
into the arena and pushed radially out of the obstacle::

    p~ = clip(p_kin, -W, W)
    p' = c + max(|p~ - c|, rho) (p~ - c) / |p~ - c|

(a deterministic, piecewise-smooth ``f``), then ``s' = f(s, a) + N(0, Q)``.

Observation: ``num_beams = 16`` ranges along the directions ``theta + 2 pi k /
16`` from the robot to the first wall or obstacle surface, capped at
``max_range``, plus ``N(0, R)``, ``R = I``. Which surface a beam hits changes
abruptly with the pose, so ``g`` is discontinuous. Reward ``r = -||p' -
goal||`` (to be learned from data). The goal lies behind the obstacle as seen
from the start, so the direct path is blocked.

Constants (defaults): ``dt = 0.1`` s, ``horizon = 60``, ``max_wheel_speed =
1`` m/s, wheel base ``0.5`` m, ``W = 2.5`` m, obstacle at ``(0, 0)`` with
``rho = 0.6`` m, ``max_range = 8`` m, start ``N((-1.5, -1.5, pi/4), 0.05^2
I)``, goal ``(1.5, 1.5)``, ``Q = 1e-3 I``, ``R = I``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from envs._base import GaussianTask, body_velocity_step
from envs.diff_drive import wheel_kinematics


@dataclasses.dataclass(frozen=True)
class LidarNav(GaussianTask):
    """Differential drive with 16 LiDAR ranges as its only observation."""

    dt: float = 0.1
    horizon: int = 60
    max_wheel_speed: float = 1.0
    wheel_base: float = 0.5
    arena_half_width: float = 2.5
    obstacle_center: tuple[float, float] = (0.0, 0.0)
    obstacle_radius: float = 0.6
    max_range: float = 8.0
    start: tuple[float, float, float] = (-1.5, -1.5, math.pi / 4)
    goal: tuple[float, float] = (1.5, 1.5)
    init_std: float = 0.05
    transition_noise: float = 1e-3
    obs_noise: float = 1.0

    num_beams: ClassVar[int] = 16
    state_dim: ClassVar[int] = 3
    obs_dim: ClassVar[int] = 16
    action_dim: ClassVar[int] = 2
    angle_dims: ClassVar[tuple[int, ...]] = (2,)
    reward_known: ClassVar[bool] = False
    _positive: ClassVar[tuple[str, ...]] = (
        "dt",
        "max_wheel_speed",
        "wheel_base",
        "arena_half_width",
        "obstacle_radius",
        "max_range",
        "obs_noise",
    )
    _nonnegative: ClassVar[tuple[str, ...]] = ("init_std", "transition_noise")
    _vectors: ClassVar[dict[str, int]] = {"obstacle_center": 2, "start": 3, "goal": 2}

    def _init_mean(self) -> np.ndarray:
        return np.asarray(self.start, np.float64)

    def _init_var(self) -> np.ndarray:
        return np.full(3, self.init_std**2)

    def _project(self, position: jax.Array) -> jax.Array:
        """Keeps a position inside the walls and outside the obstacle; ``(2,) -> (2,)``."""
        width = self.arena_half_width
        position = jnp.clip(position, -width, width)
        center = jnp.asarray(self.obstacle_center, position.dtype)
        offset = position - center
        dist = jnp.sqrt(jnp.sum(offset**2))
        # At the exact center any direction is as good as another; pick +x.
        safe = jnp.where(dist > 0, dist, 1.0)
        direction = jnp.where(dist > 0, offset / safe, jnp.array([1.0, 0.0], position.dtype))
        return center + jnp.maximum(dist, self.obstacle_radius) * direction

    def _dynamics(self, state: jax.Array, action: jax.Array) -> jax.Array:
        speed, turn_rate = wheel_kinematics(action, self.max_wheel_speed, self.wheel_base)
        moved = body_velocity_step(state, speed, jnp.zeros_like(speed), turn_rate, self.dt)
        return jnp.concatenate([self._project(moved[:2]), moved[2:]])

    def beam_angles(self, state: jax.Array) -> jax.Array:
        """``(16,)`` world-frame beam directions ``theta + 2 pi k / 16``."""
        offsets = jnp.arange(self.num_beams, dtype=state.dtype) * (2.0 * jnp.pi / self.num_beams)
        return state[2] + offsets

    def observation_fn(self, state: jax.Array) -> jax.Array:
        """Noise-free ranges to the first wall or obstacle hit; ``(3,) -> (16,)``.

        Walls: along direction ``d`` from ``p`` the vertical walls are hit at
        ``t = (sign(d_x) W - p_x) / d_x`` and the horizontal ones likewise.
        Obstacle: the smallest positive root of ``|p + t d - c|^2 = rho^2``,
        if any. The range is the minimum of the hits and ``max_range``.
        """
        angles = self.beam_angles(state)
        dx, dy = jnp.cos(angles), jnp.sin(angles)
        px, py = state[0], state[1]
        width = self.arena_half_width
        big = jnp.asarray(self.max_range, state.dtype)
        tiny = jnp.finfo(state.dtype).tiny

        def _wall(p, d):
            # A beam parallel to a wall pair never hits it.
            safe = jnp.where(jnp.abs(d) > tiny, d, 1.0)
            t = (jnp.where(d > 0, width, -width) - p) / safe
            return jnp.where(jnp.abs(d) > tiny, jnp.maximum(t, 0.0), big)

        walls = jnp.minimum(_wall(px, dx), _wall(py, dy))
        cx, cy = self.obstacle_center
        ox, oy = px - cx, py - cy
        b = dx * ox + dy * oy
        c = ox**2 + oy**2 - self.obstacle_radius**2
        disc = b**2 - c
        root = jnp.sqrt(jnp.where(disc > 0, disc, 0.0))
        near, far = -b - root, -b + root
        hit = jnp.where(near > 0, near, jnp.where(far > 0, far, big))
        obstacle = jnp.where(disc > 0, hit, big)
        return jnp.minimum(jnp.minimum(walls, obstacle), big)

    def reward(self, state: jax.Array, action: jax.Array, next_state: jax.Array) -> jax.Array:
        """``-||p' - goal||``; ``()`` (not known to the learner)."""
        del state, action
        goal = jnp.asarray(self.goal, next_state.dtype)
        return -jnp.linalg.norm(next_state[:2] - goal)
