"""The registry, constant overrides, argument errors, and the rollout helper's conventions."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from embrl_jax.rollout import rollout
from embrl_jax.task import check_task

EXPECTED = ("pendulum", "nonlinear_nav", "diff_drive", "lidar_nav", "two_link_arm", "occluded_cartpole", "landmark_nav")


def test_names_lists_every_task():
    assert envs.names() == EXPECTED


def test_unknown_task_lists_known_ones():
    with pytest.raises(ValueError, match="unknown task 'cartpole'") as info:
        envs.make("cartpole")
    for name in EXPECTED:
        assert name in str(info.value)


def test_unknown_override_is_named_with_valid_constants():
    with pytest.raises(ValueError, match=r"unknown override\(s\) \['obs_nosie'\] for task 'pendulum'") as info:
        envs.make("pendulum", obs_nosie=0.5)
    assert "obs_noise" in str(info.value) and "horizon" in str(info.value)


def test_overrides_change_the_constants():
    env = envs.make("pendulum", obs_noise=0.5, horizon=20)
    assert env.horizon == 20
    np.testing.assert_array_equal(env.observation_cov, 0.5 * np.eye(2))
    np.testing.assert_array_equal(env.true_ssm().observation_cov, 0.5 * np.eye(2))
    with pytest.raises(dataclasses.FrozenInstanceError):
        env.obs_noise = 1.0


@pytest.mark.parametrize(
    "name, overrides, field",
    [
        ("pendulum", dict(obs_noise=-1.0), "obs_noise"),
        ("pendulum", dict(horizon=0), "horizon"),
        ("pendulum", dict(dt=float("nan")), "dt"),
        ("diff_drive", dict(goal=(1.0,)), "goal"),
        ("two_link_arm", dict(substeps=1.5), "substeps"),
        ("landmark_nav", dict(detection_prob=1.5), "detection_prob"),
        ("occluded_cartpole", dict(init_std=(0.1, 0.1, -0.1, 0.1)), "init_std"),
    ],
)
def test_invalid_constants_are_named(name, overrides, field):
    with pytest.raises(ValueError, match=field):
        envs.make(name, **overrides)


def test_wrong_shapes_name_the_argument():
    env = envs.make("pendulum")
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match=r"action must have shape \(action_dim,\) = \(1,\), got \(2,\)"):
        env.transition(key, jnp.zeros(2), jnp.zeros(2))
    with pytest.raises(ValueError, match=r"state must have shape \(state_dim,\) = \(2,\), got \(3,\)"):
        env.transition(key, jnp.zeros(3), jnp.zeros(1))
    with pytest.raises(ValueError, match=r"state must have shape"):
        env.observe(key, jnp.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"policy_fn must return an action of shape \(action_dim,\) = \(1,\)"):
        rollout(key, env, lambda k, o, t: jnp.zeros(3))
    landmark = envs.make("landmark_nav")
    with pytest.raises(ValueError, match=r"observation must have shape \(8, 2\)"):
        landmark.observation_log_prob(jnp.zeros(3), jnp.zeros((8, 3)))


def test_check_task_names_missing_parts():
    class NotATask:
        state_dim = 2

    with pytest.raises(ValueError, match="missing .*'transition'"):
        check_task(NotATask())


def test_check_task_requires_every_part_the_protocol_declares():
    """A task without the known initial distribution, R or the density slot is refused, each part named."""
    from embrl_jax.task import POMDP

    pendulum = envs.make("pendulum")
    declared = set(POMDP.__annotations__) | {"init", "transition", "observe", "reward", "terminal", "observation_fn"}
    dropped = ("init_mean", "init_cov", "observation_cov", "observation_log_prob")

    class Partial:
        def __getattr__(self, name):
            if name in dropped or name not in declared | {"true_ssm"}:
                raise AttributeError(name)
            return getattr(pendulum, name)

    with pytest.raises(ValueError, match="missing") as err:
        check_task(Partial())
    for name in dropped:
        assert repr(name) in str(err.value)

    class WrongCov(Partial):
        def __getattr__(self, name):
            if name == "init_cov":
                return jnp.eye(3)
            return getattr(pendulum, name)

    with pytest.raises(ValueError, match=r"init_cov must have shape \(2, 2\), got \(3, 3\)"):
        check_task(WrongCov())


def test_cartpole_prior_models_follow_the_paper_table():
    env = envs.make("occluded_cartpole")
    assert (env.cart_mass, env.pole_mass, env.pole_length, env.force_coef) == (1.0, 1.0, 1.0, 10.0)
    prior1, prior2 = env.prior_model(1), env.prior_model(2)
    assert (prior1.cart_mass, prior1.pole_mass, prior1.pole_length, prior1.force_coef) == (1.0, 1.0, 5.0, 3.0)
    assert (prior2.cart_mass, prior2.pole_mass, prior2.pole_length, prior2.force_coef) == (4.0, 3.0, 2.0, 10.0)
    np.testing.assert_allclose(env.transition_cov, 1e-6 * np.eye(4), rtol=1e-6)
    np.testing.assert_allclose(env.observation_cov, 1e-4 * np.eye(2), rtol=1e-6)
    true, ssm1 = env.true_ssm(), env.prior_ssm(1)
    for field in ("transition_cov", "observation_cov", "init_mean", "init_cov"):
        np.testing.assert_array_equal(getattr(ssm1, field), getattr(true, field))
    state, action = jnp.array([0.0, 0.3, 0.0, 0.0]), jnp.ones(1)
    assert not np.allclose(ssm1.transition_fn(state, action), true.transition_fn(state, action))
    with pytest.raises(ValueError, match=r"prior model index must be one of \[1, 2\], got 3"):
        env.prior_ssm(3)


def test_rollout_feeds_observations_and_records_clipped_actions():
    env = envs.make("pendulum", horizon=6)
    # Acting with 3x the observed angle: often beyond the bounds, so clipping shows.
    traj = jax.jit(lambda k: rollout(k, env, lambda key, obs, t: 3.0 * obs[:1]))(jax.random.PRNGKey(0))
    np.testing.assert_allclose(traj.actions, np.clip(3.0 * np.asarray(traj.observations[:-1, :1]), -1.0, 1.0))
    assert np.any(np.abs(3.0 * np.asarray(traj.observations[:-1, :1])) > 1.0)
    # r_t = r(s_t, a_t, s_{t+1}).
    expected = [env.reward(traj.states[t], traj.actions[t], traj.states[t + 1]) for t in range(env.horizon)]
    np.testing.assert_allclose(traj.rewards, expected, rtol=1e-6)
