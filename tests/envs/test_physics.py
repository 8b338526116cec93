"""Physics sanity of the simulators, against closed-form invariants (float64).

Energy conservation is checked as convergence: over a fixed time span the
drift must be small and shrink by at least 8x when the step is halved (RK4
is 4th order, 16x asymptotically). An error in the equations of motion would
leave an O(1) drift that does not vanish as the step shrinks.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs


def _noise_free(env, state0, steps, action=None, energy=None):
    """States ``(steps + 1, D)`` under ``true_ssm().transition_fn`` with a constant action.

    With ``energy`` (a function of one state), also returns its values
    ``(steps + 1,)``, computed in the same jitted call.
    """
    transition = env.true_ssm().transition_fn
    action = jnp.zeros(env.action_dim) if action is None else jnp.asarray(action)

    def _step(state, _):
        """Applies the mean transition once."""
        nxt = transition(state, action)
        return nxt, nxt

    @jax.jit
    def _run(state0):
        _, states = jax.lax.scan(_step, state0, None, length=steps)
        states = jnp.concatenate([state0[None], states])
        return states, (None if energy is None else jax.vmap(energy)(states))

    states, values = _run(jnp.asarray(state0, jnp.float64))
    return np.asarray(states) if energy is None else (np.asarray(states), np.asarray(values))


def _energy_drift(name, energy_name, state0, dt, span=1.0, **overrides):
    env = envs.make(name, dt=dt, **overrides)
    _, energy = _noise_free(env, state0, int(round(span / dt)), energy=getattr(env, energy_name))
    return np.max(np.abs(energy - energy[0])), abs(energy[0])


@pytest.mark.parametrize(
    "name, energy_name, state0, dt, rel_tol, overrides",
    [
        ("pendulum", "energy", [1.0, 0.0], 0.01, 1e-6, dict(damping=0.0, substeps=1)),
        ("occluded_cartpole", "energy", [0.0, 0.5, 0.3, -0.5], 0.025, 1e-4, dict(substeps=1)),
        (
            "two_link_arm",
            "kinetic_energy",
            [0.0, 0.5, 2.0, -3.0],
            0.025,
            1e-5,
            dict(damping=0.0, coulomb=0.0, substeps=1),
        ),
    ],
)
def test_frictionless_energy_is_conserved(x64, name, energy_name, state0, dt, rel_tol, overrides):
    coarse, scale = _energy_drift(name, energy_name, state0, 2 * dt, **overrides)
    fine, _ = _energy_drift(name, energy_name, state0, dt, **overrides)
    assert fine < rel_tol * scale, (fine, scale)
    assert coarse / fine > 8.0, (coarse, fine)


def test_arm_friction_dissipates_energy(x64):
    env = envs.make("two_link_arm")
    _, energy = _noise_free(env, [0.0, 0.5, 2.0, -3.0], env.horizon, energy=env.kinetic_energy)
    # Without torque, viscous and Coulomb friction remove energy at every step.
    assert np.all(np.diff(energy) < 0)
    assert energy[-1] < 0.05 * energy[0]


def test_diff_drive_follows_exact_arc(x64):
    env = envs.make("diff_drive")
    steps = 20
    states = _noise_free(env, [0.0, 0.0, 0.0], steps, action=[0.2, 0.6])
    # v = (0.2 + 0.6) / 2 * 1 m/s, omega = (0.6 - 0.2) / 0.5 m: a circle of radius v / omega.
    speed, turn = 0.4, 0.8
    t = env.dt * np.arange(steps + 1)
    radius = speed / turn
    expected = np.stack([radius * np.sin(turn * t), radius * (1 - np.cos(turn * t)), turn * t], axis=-1)
    np.testing.assert_allclose(states, expected, atol=1e-12)


def _march_ranges(env, state, step=1e-3):
    """Reference LiDAR ranges by marching each beam in ``step`` increments until it leaves free space."""
    t = np.arange(step, env.max_range + step, step)
    angles = state[2] + 2 * np.pi * np.arange(env.num_beams) / env.num_beams
    points = state[None, None, :2] + t[None, :, None] * np.stack([np.cos(angles), np.sin(angles)], -1)[:, None, :]
    outside = np.any(np.abs(points) > env.arena_half_width, axis=-1)
    inside = np.linalg.norm(points - np.asarray(env.obstacle_center), axis=-1) < env.obstacle_radius
    blocked = outside | inside
    first = np.where(blocked.any(axis=1), blocked.argmax(axis=1), len(t) - 1)
    return t[first]


def test_lidar_ranges_match_ray_marching(x64):
    env = envs.make("lidar_nav")
    rng = np.random.default_rng(0)
    # The first pose is checked by hand: from (-1.5, 0) facing +x the obstacle is
    # 0.9 m ahead and the walls 2.5 m up, 1.0 m behind and 2.5 m down.
    poses = [np.array([-1.5, 0.0, 0.0])]
    while len(poses) < 8:
        pose = rng.uniform([-2.4, -2.4, -np.pi], [2.4, 2.4, np.pi])
        if np.linalg.norm(pose[:2] - np.asarray(env.obstacle_center)) > env.obstacle_radius + 0.05:
            poses.append(pose)
    poses = np.asarray(poses)
    ranges = np.asarray(jax.jit(jax.vmap(env.observation_fn))(jnp.asarray(poses)))
    expected = np.stack([_march_ranges(env, pose) for pose in poses])
    # Marching overshoots a surface by less than one step.
    np.testing.assert_allclose(ranges, expected, atol=1.01e-3)
    np.testing.assert_allclose(ranges[0, [0, 4, 8, 12]], [0.9, 2.5, 1.0, 2.5], atol=1e-12)


def test_lidar_robot_cannot_enter_obstacle_or_leave_arena(x64):
    env = envs.make("lidar_nav")
    # Drive straight at the obstacle and then at the wall.
    states = _noise_free(env, [-1.5, 0.0, 0.0], 40, action=[1.0, 1.0])
    clearance = np.linalg.norm(states[:, :2] - np.asarray(env.obstacle_center), axis=-1)
    assert np.all(clearance >= env.obstacle_radius - 1e-12)
    states = _noise_free(env, [-1.5, 0.0, np.pi], 40, action=[1.0, 1.0])
    assert np.all(np.abs(states[:, :2]) <= env.arena_half_width + 1e-12)
    np.testing.assert_allclose(states[-1, 0], -env.arena_half_width)
