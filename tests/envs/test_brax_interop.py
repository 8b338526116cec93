"""brax interop: a task under brax's Env API (with brax wrappers), and brax environments as POMDPs.

brax environments compile slowly on CPU, so each gets one small jitted
function that checks everything at once.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

import envs
from embrl_jax.rollout import rollout
from embrl_jax.task import POMDP, check_task, ends_early
from envs.brax_interop import BraxEnv, from_brax



def test_task_under_brax_env_api_with_wrappers():
    task = envs.make("pendulum")
    batch, length = 3, 2
    env = VmapWrapper(EpisodeWrapper(BraxEnv(task), length, 1))
    assert env.observation_size == 2 and env.action_size == 1 and env.backend == "embrl_jax"
    assert BraxEnv(envs.make("landmark_nav")).observation_size == 16

    @jax.jit
    def run(key):
        """Reset, then ``length`` steps with a constant action."""
        state = env.reset(jax.random.split(key, batch))

        def _step(state, _):
            """One wrapped step."""
            nxt = env.step(state, jnp.full((batch, 1), 0.5))
            reward = jax.vmap(task.reward)(state.pipeline_state, jnp.full((batch, 1), 0.5), nxt.pipeline_state)
            return nxt, (nxt.obs, nxt.reward, reward, nxt.done, nxt.pipeline_state)

        return state, jax.lax.scan(_step, state, None, length=length)[1]

    first, (obs, rewards, expected_rewards, dones, latents) = jax.tree.map(np.asarray, run(jax.random.PRNGKey(0)))
    again = jax.tree.map(np.asarray, run(jax.random.PRNGKey(0)))
    assert first.obs.shape == (batch, 2) and first.pipeline_state.shape == (batch, 2)
    assert obs.shape == (length, batch, 2) and rewards.shape == (length, batch)
    np.testing.assert_allclose(rewards, expected_rewards, rtol=1e-6)
    # The episode wrapper ends the episode at its length; the task itself never terminates.
    np.testing.assert_array_equal(dones, [[0.0] * batch, [1.0] * batch])
    np.testing.assert_array_equal(latents, again[1][4])
    # Different keys per copy give different trajectories.
    assert not np.allclose(latents[:, 0], latents[:, 1])


@pytest.mark.slow
def test_inverted_pendulum_as_pomdp_rolls_out():
    task = from_brax("inverted_pendulum", observed=(0, 1), horizon=3)
    assert isinstance(task, POMDP)
    check_task(task)
    assert (task.state_dim, task.obs_dim, task.action_dim) == (4, 2, 1)
    np.testing.assert_allclose(task.init_cov, 1e-4 * np.eye(4), rtol=1e-6)
    # Occluded velocities; brax's termination criterion.
    np.testing.assert_array_equal(task.observation_fn(jnp.arange(4.0)), [0.0, 1.0])
    assert task.terminal(jnp.array([0.0, 0.3, 0.0, 0.0])) and not task.terminal(jnp.zeros(4))

    @jax.jit
    def run(key):
        """A 3-step rollout of a proportional controller on the noisy, occluded observation."""
        return rollout(key, task, lambda k, o, t: -jnp.clip(o[1:2] * 5.0, -1.0, 1.0))

    traj = jax.tree.map(np.asarray, run(jax.random.PRNGKey(0)))
    assert traj.states.shape == (4, 4) and traj.observations.shape == (4, 2) and traj.rewards.shape == (3,)
    seen = np.concatenate([[True], traj.transition_mask])  # the episode ends once the pole leans past 0.2 rad
    assert np.all(np.isfinite(traj.states)) and np.all(np.isfinite(traj.observations[seen]))
    np.testing.assert_array_equal(traj.rewards[traj.transition_mask],
                                  (np.abs(traj.states[1:, 1])[traj.transition_mask] <= 0.2).astype(np.float32))
    np.testing.assert_array_equal(traj.rewards[~traj.transition_mask], 0.0)
    assert np.all(np.isnan(traj.observations[~seen]))


def test_the_suites_brax_task_is_registered_and_ends_when_the_pole_falls():
    assert envs.brax_names() == ("brax_inverted_pendulum",) and "brax_inverted_pendulum" not in envs.names()
    task = envs.make("brax_inverted_pendulum", horizon=20)
    assert (task.env_name, task.observed, task.horizon) == ("inverted_pendulum", (0, 1), 20)
    assert ends_early(task) and task == envs.make("brax_inverted_pendulum", horizon=20)
    # The same end on the observed angle, for the observation-space baselines.
    assert task.observation_terminal(jnp.array([0.0, 0.21])) and not task.observation_terminal(jnp.array([5.0, 0.1]))
    with pytest.raises(ValueError, match="hinge angle"):
        envs.make("brax_inverted_pendulum", observed=(0, 2))
    with pytest.raises(ValueError, match="unknown task 'brax_cartpole'.*brax_inverted_pendulum"):
        envs.make("brax_cartpole")


@pytest.mark.slow
def test_inverted_pendulum_stepped_past_its_fall_stays_finite():
    # Termination off and random actions for 100 steps: brax's physics leaves its valid regime.
    task = from_brax("inverted_pendulum", observed=(0, 1), terminal_fn=lambda s: jnp.zeros((), bool))
    low, high = task.action_low, task.action_high

    @jax.jit
    def run(key):
        """Four random-action episodes, and whether each step of theirs stayed in brax's valid regime."""
        policy = lambda k, o, t: jax.random.uniform(k, low.shape, minval=low, maxval=high)
        traj = jax.vmap(lambda k: rollout(k, task, policy))(jax.random.split(key, 4))
        valid = jax.vmap(jax.vmap(task.physics_valid))(traj.states[:, :-1], traj.actions)
        return traj.states, valid

    states, valid = jax.tree.map(np.asarray, run(jax.random.PRNGKey(1)))
    assert np.all(np.isfinite(states))
    assert not np.all(valid), "no step left the valid regime: the guard went untested"


@pytest.mark.slow
def test_reacher_as_pomdp_matches_brax_step_and_reward():
    task = from_brax("reacher", obs_noise=0.05)
    env = task.brax_env
    nq = env.sys.q_size()
    assert (task.state_dim, task.obs_dim, task.action_dim) == (8, 8, 2)
    # The target does not move: no noise on its coordinates.
    np.testing.assert_array_equal(np.diag(task.transition_cov)[[2, 3, 6, 7]], 0.0)
    np.testing.assert_allclose(task.observation_cov, 0.05 * np.eye(8), rtol=1e-6)

    @jax.jit
    def run(key):
        """Adapter transition and reward vs brax's reacher step from the same (q, qd)."""
        state = task.init(key)
        action = jnp.array([0.3, -0.7])
        pipeline_state = env.pipeline_init(state[:nq], state[nq:])
        metrics = {"reward_dist": 0.0, "reward_ctrl": 0.0}
        native = env.step(State(pipeline_state, jnp.zeros(11), 0.0, 0.0, metrics, {}), action)
        mean = task.transition_mean(state, action)
        return dict(
            mean=mean,
            native=jnp.concatenate([native.pipeline_state.q, native.pipeline_state.qd]),
            reward=task.reward(state, action, mean),
            native_reward=native.reward,
        )

    out = jax.tree.map(np.asarray, run(jax.random.PRNGKey(0)))
    np.testing.assert_allclose(out["mean"], out["native"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out["reward"], out["native_reward"], rtol=1e-5, atol=1e-6)


def test_from_brax_bad_arguments_name_the_problem():
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['obs_nosie'\]"):
        from_brax("inverted_pendulum", obs_nosie=0.1)
    with pytest.raises(ValueError, match="no built-in reward for brax environment 'ant'.*pass reward_fn"):
        from_brax("ant")
    with pytest.raises(ValueError, match="unknown brax environment 'nonexistent'"):
        from_brax("nonexistent", reward_fn=lambda s, a, n: 0.0)
    with pytest.raises(ValueError, match=r"observed must be a non-empty tuple of indices in \[0, 4\)"):
        from_brax("inverted_pendulum", observed=(4,))
    with pytest.raises(ValueError, match=r"transition_noise must be a scalar or have shape \(4,\)"):
        from_brax("inverted_pendulum", transition_noise=(1e-4, 1e-4))
    task = from_brax("inverted_pendulum")
    with pytest.raises(ValueError, match=r"action must have shape \(1,\), got \(2,\)"):
        task.transition(jax.random.PRNGKey(0), jnp.zeros(4), jnp.zeros(2))
