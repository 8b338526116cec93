"""The DreamerV3 loop through the method table: vmapped over seeds under jit, its metrics, its state, its config checks."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from embrl_jax import buffer as replay
from embrl_jax.dreamer import DreamerConfig, Episode, make_dreamer_trainer, sample_steps, sampler, tiny_config
from embrl_jax.metrics import DREAMER_FIELDS
from embrl_jax.train import Metrics, TrainConfig, make_trainer

_HORIZON = 10

# The trained loop's tests compile DreamerV3's loop (about 30 s): the full suite runs them, the fast tier
# (-m 'not slow') does not; the config, sampling and error tests below run in both.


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


@pytest.mark.slow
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


@pytest.mark.slow
def test_losses_and_the_policy_are_in_the_metrics(trained):
    config, _, state, metrics = trained
    # Outer step 1 (10 env steps) makes floor(10 * 8 / 32) = 2 updates, step 2 three more: every outer
    # step has updates, so every loss term is a finite mean.
    for name in DREAMER_FIELDS:
        assert np.all(np.isfinite(getattr(metrics, name))), name
    # The KL terms are clipped from below at the free nats; squared errors and cross-entropies are >= 0.
    assert np.all(metrics.wm_dyn >= config.dreamer.free_nats - 1e-6)
    assert np.all(metrics.wm_rep >= config.dreamer.free_nats - 1e-6)
    assert np.all(metrics.wm_rec >= 0) and np.all(metrics.wm_reward >= 0)
    # The policy's std is 0.9 sigmoid(.) + 0.1 (min_std 0.1, max_std 1); pendulum's box is [-1, 1].
    assert np.all((metrics.action_std > config.dreamer.min_std) & (metrics.action_std < config.dreamer.max_std))
    assert np.all((0 <= metrics.eval_abs_action) & (metrics.eval_abs_action <= 1))
    assert np.all((0 <= metrics.eval_saturation) & (metrics.eval_saturation <= 1))
    # The world-model loss is the scaled sum of its terms (free-nats clipping is inside dyn and rep).
    c = config.dreamer
    total = (c.scale_rec * metrics.wm_rec + c.scale_rew * metrics.wm_reward + c.scale_con * metrics.wm_continue
             + c.scale_dyn * metrics.wm_dyn + c.scale_rep * metrics.wm_rep)
    np.testing.assert_allclose(-metrics.elbo, total, rtol=1e-4)


@pytest.mark.slow
def test_state_is_a_pytree_of_arrays(trained):
    _, _, state, _ = trained
    leaves = jax.tree.leaves(state)
    assert leaves and all(isinstance(leaf, jax.Array) for leaf in leaves)
    assert all(np.all(np.isfinite(leaf)) for leaf in leaves if np.issubdtype(leaf.dtype, np.floating))


@pytest.mark.slow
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


def _numbered_episodes(horizon: int, num_episodes: int, capacity: int) -> replay.ReplayBuffer:
    """A replay buffer of episodes whose observation (e, t) names each stored step; a_t = 10 e + t, r_t = 100 e + t."""
    grid = np.stack(np.meshgrid(np.arange(num_episodes), np.arange(horizon + 1), indexing="ij"), -1)
    actions = 10.0 * grid[:, 1:, :1] + grid[:, 1:, 1:2] - 1.0
    rewards = 100.0 * grid[:, 1:, 0] + grid[:, 1:, 1] - 1.0
    buffer = replay.buffer_init(
        Episode(jnp.zeros((horizon + 1, 2)), jnp.zeros((horizon, 1)), jnp.zeros(horizon)), capacity=capacity
    )
    return replay.buffer_add(buffer, Episode(jnp.asarray(grid, float), jnp.asarray(actions), jnp.asarray(rewards)))


def test_sample_steps_runs_on_into_the_next_episode_with_the_replay_layout():
    horizon, num_episodes, length = 3, 3, 7
    buffer = _numbered_episodes(horizon, num_episodes, capacity=4)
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


def test_sample_steps_skips_what_follows_an_episodes_end_and_marks_it_terminal():
    horizon, length = 4, 9
    lengths = np.array([2, 4, 1])  # steps each episode ran: the first and the third ended early
    buffer = _numbered_episodes(horizon, 3, capacity=4)
    mask = np.arange(horizon)[None, :] < lengths[:, None]
    data = jax.tree.map(lambda x: x[:3], buffer.data)
    data = data._replace(
        observations=jnp.where(np.concatenate([np.ones((3, 1), bool), mask], 1)[..., None], data.observations,
                               jnp.nan),  # what a rollout stores after the end
        transition_mask=jnp.asarray(mask),
    )
    ended = replay.buffer_add(
        replay.buffer_init(jax.tree.map(lambda x: x[0], data), capacity=4), data
    )  # one slot stays empty
    steps = jax.jit(sample_steps, static_argnums=(2, 3))(jax.random.PRNGKey(1), ended, 32, length)
    assert np.all(np.isfinite(steps.observation)), "a step after an episode's end was replayed"
    episode = np.asarray(steps.observation[..., 0]).astype(int)
    position = np.asarray(steps.observation[..., 1]).astype(int)
    assert np.all(position <= lengths[episode])
    # The stored steps laid end to end: s_0..s_k of slot 0, then slot 1's, then slot 2's, wrapping.
    offsets = np.concatenate([[0], np.cumsum(lengths + 1)])
    flat = offsets[episode] + position
    np.testing.assert_array_equal(np.diff(flat, axis=1) % offsets[-1], 1)
    last = position == lengths[episode]
    np.testing.assert_array_equal(steps.is_last, last)
    np.testing.assert_array_equal(steps.is_terminal, last & (lengths[episode] < horizon))
    np.testing.assert_array_equal(steps.is_first, (position == 0) | (np.arange(length) == 0)[None, :])
    started = position > 0
    np.testing.assert_array_equal(steps.reward, np.where(started, 100 * episode + position - 1, 0))
    assert np.any(steps.is_terminal) and np.any(last & ~steps.is_terminal)


def test_episode_replay_starts_every_sequence_at_a_true_episode_start():
    horizon, num_episodes = 3, 3
    buffer = _numbered_episodes(horizon, num_episodes, capacity=5)
    # batch_size * batch_length / (T + 1) = 6 * 6 / 4 = 9 whole episodes per update.
    sample = sampler(tiny_config(replay="episodes", batch_size=6, batch_length=6), horizon)
    steps = jax.jit(sample)(jax.random.PRNGKey(0), buffer)
    assert steps.observation.shape == (9, horizon + 1, 2)
    episode = np.asarray(steps.observation[..., 0]).astype(int)
    position = np.asarray(steps.observation[..., 1]).astype(int)
    # Each sequence is one stored episode (only filled slots), in order from its start.
    assert np.all(episode == episode[:, :1]) and set(episode[:, 0]) <= set(range(num_episodes))
    assert len(set(episode[:, 0])) > 1
    np.testing.assert_array_equal(position, np.broadcast_to(np.arange(horizon + 1), position.shape))
    np.testing.assert_array_equal(steps.is_first, position == 0)
    np.testing.assert_array_equal(steps.is_last, position == horizon)
    started = position > 0
    np.testing.assert_array_equal(steps.prev_action[..., 0], np.where(started, 10 * episode + position - 1, 0))
    np.testing.assert_array_equal(steps.reward, np.where(started, 100 * episode + position - 1, 0))
    # The default cuts chunks of batch_length steps, forced is_first at each chunk's start.
    chunks = jax.jit(sampler(tiny_config(batch_size=6, batch_length=6), horizon))(jax.random.PRNGKey(0), buffer)
    assert chunks.observation.shape == (6, 6, 2) and np.all(chunks.is_first[:, 0])


def test_config_names_the_replay_choices():
    with pytest.raises(ValueError, match="replay must be one of"):
        DreamerConfig(replay="stored-latents")
