"""The DreamerV3 loop through the method table: vmapped over seeds under jit, its metrics, its state, its config checks."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from embrl_jax import buffer as replay
from embrl_jax.dreamer import DreamerConfig, Episode, make_dreamer_trainer, sample_steps, tiny_config
from embrl_jax.train import Metrics, TrainConfig, make_trainer

_HORIZON = 10

pytestmark = pytest.mark.slow  # the full suite runs it; the fast tier (-m 'not slow') does not


# Through the method table, as `embrl train --method dreamerv3` runs it: the
# real-data budget is TrainConfig's (every method shares it), not the nested
# config's 7 outer steps of 5 episodes, so the loop is tiny_config()'s.
SHARED = TrainConfig(method="dreamerv3", num_outer_steps=2, trajectories_per_step=1, eval_episodes=2,
                     dreamer=tiny_config(num_outer_steps=7, trajectories_per_step=5))  # fmt: skip


@pytest.fixture(scope="module")
def trained():
    env = envs.make("pendulum", horizon=_HORIZON)
    trainer = make_trainer(env, SHARED)
    state, metrics = jax.jit(jax.vmap(trainer.train))(jax.random.split(jax.random.PRNGKey(0), 2))
    return SHARED, trainer, state, metrics


def test_vmapped_train_runs_on_two_seeds(trained):
    config, _, state, metrics = trained
    assert isinstance(metrics, Metrics)
    steps = config.num_outer_steps
    for name, value in metrics._asdict().items():
        assert value.shape == (2, steps), name
    assert np.all(np.isfinite(metrics.eval_return))
    # Rewards are at most 1 per step.
    assert np.all(np.abs(metrics.eval_return) <= _HORIZON + 1e-3)
    np.testing.assert_array_equal(metrics.env_steps, [[10, 20], [10, 20]])
    assert np.all(np.isnan(metrics.model_error)) and np.all(np.isnan(metrics.estimation_error))
    assert np.all(np.isfinite(metrics.elbo)) and np.all(np.isfinite(metrics.ppo_return))
    np.testing.assert_array_equal(metrics.accept_rate, 1.0)
    # Seeds differ.
    assert not np.allclose(metrics.eval_return[0], metrics.eval_return[1])
    # The train ratio: floor(20 env steps * 8 / (4 * 8)) = 5 updates.
    np.testing.assert_array_equal(state.updates, [5, 5])
    np.testing.assert_array_equal(state.buffer.size, [2, 2])


def test_state_is_a_pytree_of_arrays(trained):
    _, _, state, _ = trained
    leaves = jax.tree.leaves(state)
    assert leaves and all(isinstance(leaf, jax.Array) for leaf in leaves)
    assert all(np.all(np.isfinite(leaf)) for leaf in leaves if np.issubdtype(leaf.dtype, np.floating))


def test_evaluate_returns_one_return_per_episode(trained):
    _, trainer, state, _ = trained
    one = jax.tree.map(lambda x: x[0], state)
    returns, estimation_error = jax.jit(trainer.evaluate, static_argnums=2)(jax.random.PRNGKey(1), one, 3)
    assert returns.shape == (3,) and np.all(np.isfinite(returns))
    assert estimation_error.shape == () and np.isnan(estimation_error)


def test_the_table_entry_acts_on_observations_only():
    with pytest.raises(ValueError, match="method 'dreamerv3' acts on observations"):
        make_trainer(envs.make("pendulum", horizon=_HORIZON), dataclasses.replace(SHARED, execution_filter="ekf"))


@pytest.mark.parametrize(
    "field, value",
    [
        ("num_outer_steps", 0),
        ("trajectories_per_step", 1.5),
        ("batch_length", 1),
        ("train_ratio", 0.0),
        ("bins", 1),
        ("unimix", 1.0),
        ("lam", 0.0),
        ("learning_rate", -1.0),
        ("horizon", 1.0),
        ("free_nats", -0.5),
        ("warmup", -1),
        ("min_std", 2.0),
        ("eval_episodes", True),
    ],
)
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        DreamerConfig(**{field: value})


def test_config_checks_blocks_divide_deter_and_percentiles():
    with pytest.raises(ValueError, match="blocks"):
        DreamerConfig(deter=10, blocks=4)
    with pytest.raises(ValueError, match="perc_low"):
        DreamerConfig(perc_low=90.0, perc_high=10.0)
    config = DreamerConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.deter = 3  # type: ignore[misc]
    assert config.discount == pytest.approx(1 - 1 / 333)


def test_make_dreamer_trainer_rejects_non_vector_observations_and_bad_configs():
    with pytest.raises(ValueError, match="vector observations"):
        make_dreamer_trainer(envs.make("landmark_nav"), tiny_config())
    with pytest.raises(ValueError, match="DreamerConfig"):
        make_dreamer_trainer(envs.make("pendulum"), {"deter": 8})


def test_sample_steps_runs_on_into_the_next_episode_with_the_replay_layout():
    horizon, num_episodes, length = 3, 3, 7
    # Observation (episode, position) identifies each stored step.
    grid = np.stack(np.meshgrid(np.arange(num_episodes), np.arange(horizon + 1), indexing="ij"), -1)
    actions = 10.0 * grid[:, 1:, :1] + grid[:, 1:, 1:2] - 1.0  # a_t = 10 e + t
    rewards = 100.0 * grid[:, 1:, 0] + grid[:, 1:, 1] - 1.0  # r_t = 100 e + t
    buffer = replay.buffer_init(
        Episode(jnp.zeros((horizon + 1, 2)), jnp.zeros((horizon, 1)), jnp.zeros(horizon)), capacity=4
    )
    buffer = replay.buffer_add(buffer, Episode(jnp.asarray(grid, float), jnp.asarray(actions), jnp.asarray(rewards)))
    steps = jax.jit(sample_steps, static_argnums=(2, 3))(jax.random.PRNGKey(0), buffer, 16, length)
    episode = np.asarray(steps.observation[..., 0]).astype(int)
    position = np.asarray(steps.observation[..., 1]).astype(int)
    assert set(episode.ravel()) <= set(range(num_episodes))
    # Consecutive steps follow the stream of stored episodes (slot e+1 after slot e, wrapping).
    flat = episode * (horizon + 1) + position
    np.testing.assert_array_equal(np.diff(flat, axis=1) % (num_episodes * (horizon + 1)), 1)
    started = position > 0
    np.testing.assert_array_equal(steps.prev_action[..., 0], np.where(started, 10 * episode + position - 1, 0))
    np.testing.assert_array_equal(steps.reward, np.where(started, 100 * episode + position - 1, 0))
    first = (position == 0) | (np.arange(length) == 0)[None, :]
    np.testing.assert_array_equal(steps.is_first, first)
    np.testing.assert_array_equal(steps.is_last, position == horizon)
    assert np.any(first[:, 1:]), "some sequence should cross an episode boundary"
