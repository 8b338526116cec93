"""The outer loop: configuration, one compilation, determinism, vmapped seeds, chunking."""

import dataclasses

import jax
import numpy as np
import pytest

import envs
from embrl_jax.learners import make_learner
from embrl_jax.metrics import DREAMER_FIELDS
from embrl_jax.train import Metrics, make_train, make_trainer
from envs.landmark_nav import LandmarkNav
from tests.configs import TINY


@pytest.fixture(scope="module")
def env():
    return envs.make("pendulum", horizon=10)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("method", "dreamer", "TrainConfig.method must be one of"),
        ("num_outer_steps", 0, "TrainConfig.num_outer_steps must be a positive int"),
        ("batch_size", 8, r"TrainConfig.batch_size \(8\) must not exceed buffer_capacity \(4\)"),
        ("exploration_cov", -0.1, "TrainConfig.exploration_cov must be >= 0"),
        ("em", {"lr": 1}, "TrainConfig.em must be an EMConfig"),
    ],
)
def test_config_errors_name_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(TINY, **{field: value})


@pytest.fixture(scope="module")
def p_embrl(env):
    train = jax.jit(make_train(env, TINY))
    return train, train(jax.random.key(0))


def test_one_compilation_and_determinism(p_embrl):
    train, (state, metrics) = p_embrl
    again_state, again = train(jax.random.key(0))
    assert train._cache_size() == 1
    for a, b in zip(metrics, again):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert metrics.eval_return.shape == (TINY.num_outer_steps,)
    np.testing.assert_array_equal(np.asarray(metrics.env_steps), [20, 40])
    for name in Metrics._fields:
        value = np.asarray(getattr(metrics, name))
        # pendulum's reward is known: no learned reward, so no reward error; the losses only DreamerV3 has
        undefined = name == "heldout_reward_error" or name in DREAMER_FIELDS
        assert np.all(np.isnan(value) if undefined else np.isfinite(value)), name
    log_std = np.asarray(state.policy.params.policy["params"]["log_std"])
    np.testing.assert_allclose(metrics.action_std[-1], np.mean(np.exp(log_std)), rtol=1e-6)
    assert np.all((0 <= metrics.eval_saturation) & (metrics.eval_saturation <= 1))
    assert np.all((0 <= metrics.eval_abs_action) & (metrics.eval_abs_action <= 1))  # pendulum's box is [-1, 1]


def test_heldout_diagnostics_match_numpy():
    # A learned reward (lidar_nav) and a policy pushed against the box: the reward error is the
    # mean squared error of the reward model on the episodes' true transitions, the saturation the
    # fraction of action entries at a bound.
    from embrl_jax import models
    from embrl_jax.rollout import Execution
    from embrl_jax.metrics import action_diagnostics
    from embrl_jax.train import heldout_reward_error

    env = envs.make("lidar_nav", horizon=5)
    learner = make_learner(env, dataclasses.replace(TINY, method="tsr"))
    model = learner.init(jax.random.key(0))
    rng = np.random.default_rng(0)
    states = rng.normal(size=(2, 6, 3)).astype(np.float32)
    actions = np.clip(rng.normal(0, 2, size=(2, 5, 2)), -1, 1).astype(np.float32)
    rewards = rng.normal(size=(2, 5)).astype(np.float32)
    evals = Execution(states, np.zeros((2, 6, 16), np.float32), actions, rewards, states)
    reward = models.reward_fn(model.reward)
    predicted = np.array([[reward(states[b, t], actions[b, t], states[b, t + 1]) for t in range(5)] for b in range(2)])
    np.testing.assert_allclose(heldout_reward_error(env, learner, model, evals), np.mean((predicted - rewards) ** 2),
                               rtol=1e-5)
    abs_action, saturation = action_diagnostics(env, evals.actions)
    np.testing.assert_allclose(abs_action, np.mean(np.abs(actions)), rtol=1e-6)
    np.testing.assert_allclose(saturation, np.mean(np.abs(actions) == 1.0), rtol=1e-6)
    assert 0.2 < float(saturation) < 0.8  # the case has both saturated and free entries


@pytest.mark.slow
def test_vmapped_seeds_differ_and_reproduce(env, p_embrl):
    train, (_, single) = p_embrl
    keys = jax.random.split(jax.random.key(3), 2)
    _, batched = jax.jit(jax.vmap(make_train(env, TINY)))(keys)
    assert not np.allclose(batched.eval_return[0], batched.eval_return[1])
    _, first = train(keys[0])
    np.testing.assert_allclose(batched.eval_return[0], first.eval_return, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(batched.model_error[0], first.model_error, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_chunks_continue_the_same_run(env, p_embrl):
    _, (_, whole) = p_embrl
    train = make_trainer(env, TINY)
    chunk = jax.jit(train.chunk, static_argnums=1)
    state = train.init(jax.random.key(0))
    state, first = chunk(state, 1)
    state, second = chunk(state, 1)
    np.testing.assert_allclose(
        np.concatenate([first.eval_return, second.eval_return]), whole.eval_return, rtol=1e-5, atol=1e-5
    )


class _UnencodedLandmarks(LandmarkNav):
    """landmark_nav without its fixed-size encoding."""

    encode_observation = None


@pytest.mark.slow
def test_or_regresses_encoded_landmarks_and_needs_an_encoding():
    env = envs.make("landmark_nav")
    learner = make_learner(env, dataclasses.replace(TINY, method="or"))
    assert learner.policy_dim == env.encoded_obs_dim
    with pytest.raises(ValueError, match="observation regression needs a flat observation .* or a task with encode"):
        make_train(_UnencodedLandmarks(), dataclasses.replace(TINY, method="or"))
