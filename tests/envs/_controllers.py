"""Hand-written state-feedback controllers, one per task, for the "beats random" tests.

Each is ``controller(env) -> policy_fn(key, state, t) -> action`` for
``embrl_jax.rollout.rollout(..., state_feedback=True)``; they use the task's
constants (the optimum need not be known: beating random actions by a clear
margin shows the reward is learnable). Actions may exceed the bounds; the
rollout clips them.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def _wrap(angle):
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def pendulum(env):
    # PD on the angle with proportional gain above m g l, so upright is stable.
    def policy(key, state, t):
        del key, t
        torque = -(25.0 * state[0] + 6.0 * state[1])
        return jnp.atleast_1d(torque / env.max_torque)

    return policy


def _go_to(target, state, turn_gain, heading_offset=0.0):
    """Heading error toward ``target`` and a forward command that slows when misaligned."""
    delta = jnp.asarray(target, state.dtype) - state[:2]
    error = _wrap(jnp.arctan2(delta[1], delta[0]) - state[2] - heading_offset)
    forward = jnp.clip(jnp.linalg.norm(delta), 0.0, 1.0) * jnp.maximum(jnp.cos(error), 0.0)
    return forward, turn_gain * error


def nonlinear_nav(env):
    # Steer toward the goal and cancel the vortex's turn rate.
    def policy(key, state, t):
        del key, t
        forward, turn = _go_to(env.goal, state, 3.0)
        turn = turn - env.vortex * jnp.sin(state[0] + state[1])
        return jnp.stack([forward, turn / env.max_turn])

    return policy


def _wheels(env, forward, turn_rate):
    speed = forward * env.max_wheel_speed
    left = speed - 0.5 * env.wheel_base * turn_rate
    right = speed + 0.5 * env.wheel_base * turn_rate
    return jnp.stack([left, right]) / env.max_wheel_speed


def diff_drive(env):
    def policy(key, state, t):
        del key, t
        forward, turn = _go_to(env.goal, state, 3.0)
        return _wheels(env, forward, turn)

    return policy


def lidar_nav(env):
    # Go around the obstacle through a waypoint beside it, then to the goal.
    center = np.asarray(env.obstacle_center)
    goal = np.asarray(env.goal)
    side = np.array([1.0, -1.0]) / np.sqrt(2.0)
    waypoint = center + (env.obstacle_radius + 0.5) * side

    def policy(key, state, t):
        del key, t
        passed = jnp.dot(state[:2] - center, goal - center) > 0
        target = jnp.where(passed | (jnp.linalg.norm(state[:2] - waypoint) < 0.3), goal, waypoint)
        forward, turn = _go_to(target, state, 3.0)
        return _wheels(env, forward, turn)

    return policy


def two_link_arm(env):
    # Joint-space PD toward the elbow-down inverse-kinematics solution of the target.
    x, y = env.target
    l1, l2 = env.length1, env.length2
    cos_q2 = (x**2 + y**2 - l1**2 - l2**2) / (2 * l1 * l2)
    q2 = np.arccos(np.clip(cos_q2, -1.0, 1.0))
    q1 = np.arctan2(y, x) - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
    goal = jnp.asarray([q1, q2])

    def policy(key, state, t):
        del key, t
        torque = 6.0 * (goal.astype(state.dtype) - state[:2]) - 1.5 * state[2:]
        return torque / env.max_torque

    return policy


def occluded_cartpole(env, gain):
    # Linear state feedback F = -K s (K from LQR on the true model's linearization).
    gain = jnp.asarray(gain)

    def policy(key, state, t):
        del key, t
        return -(gain.astype(state.dtype) @ state)[None] * jnp.ones(1, state.dtype)

    return policy


def landmark_nav(env):
    # Walk around the obstacle's left side through a waypoint, then to the goal.
    center = np.asarray(env.obstacle_center)
    goal = np.asarray(env.goal)
    waypoint = center + np.array([0.0, env.obstacle_radius + 0.35])

    def policy(key, state, t):
        del key, t
        passed = (state[0] > center[0]) | (jnp.linalg.norm(state[:2] - waypoint) < 0.3)
        target = jnp.where(passed, jnp.asarray(goal, state.dtype), jnp.asarray(waypoint, state.dtype))
        forward, turn = _go_to(target, state, 2.0)
        return jnp.stack([forward, jnp.zeros_like(forward), turn / env.max_turn])

    return policy
