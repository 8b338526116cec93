"""The networks: initial outputs, resets inside sequences, the replay layout."""

import jax
import jax.numpy as jnp
import numpy as np

from embrl_jax.dreamer import agent, networks, ops, tiny_config


def _config():
    return tiny_config(deter=8, blocks=2, bins=7)


# One compilation instead of one per primitive of op-by-op execution.
_init_params = jax.jit(networks.init_params, static_argnums=(1, 2, 3))


def test_zero_initialized_heads_predict_zero_and_the_policy_starts_wide():
    config = _config()
    params = _init_params(jax.random.PRNGKey(0), config, 3, 2)
    feat = jax.random.normal(jax.random.PRNGKey(1), (5, networks.feature_size(config)))

    @jax.jit
    def _outputs(params, feat):
        bins = ops.symexp_bins(config.bins)
        reward = ops.twohot_mean(networks.reward_logits(params, feat), bins)
        value = ops.twohot_mean(networks.value_logits(params["val"], feat), bins)
        return reward, value, networks.policy_dist(params, feat, config)

    reward, value, (mean, std) = _outputs(params, feat)
    np.testing.assert_array_equal(reward, 0.0)
    np.testing.assert_array_equal(value, 0.0)
    assert mean.shape == std.shape == (5, 2)
    # Output scale 0.01: the mean is near 0, the std near 0.9 sigmoid(2) + 0.1.
    assert np.abs(mean).max() < 0.1
    np.testing.assert_allclose(std, 0.9 * jax.nn.sigmoid(2.0) + 0.1, atol=0.02)


def test_is_first_resets_the_state_inside_a_sequence():
    config = _config()
    params = _init_params(jax.random.PRNGKey(0), config, 2, 1)
    rng = np.random.default_rng(0)
    length, reset_at = 6, 3
    steps = agent.Steps(
        observation=jnp.asarray(rng.normal(size=(1, length, 2)), jnp.float32),
        prev_action=jnp.asarray(rng.uniform(-1, 1, size=(1, length, 1)), jnp.float32),
        reward=jnp.zeros((1, length)),
        is_first=jnp.asarray(np.isin(np.arange(length), [0, reset_at]))[None],
        is_last=jnp.zeros((1, length), bool),
        is_terminal=jnp.zeros((1, length), bool),
    )
    tail = jax.tree.map(lambda x: x[:, reset_at:], steps)
    observe = jax.jit(lambda key, steps: agent.observe(key, params, steps, config)[0])
    latents = observe(jax.random.PRNGKey(2), steps)
    fresh = observe(jax.random.PRNGKey(3), tail)
    # After the reset the deterministic state forgets the history: GRU(0, 0, 0).
    np.testing.assert_allclose(latents.deter[:, reset_at], fresh.deter[:, 0], rtol=1e-6)
    assert not np.allclose(latents.deter[:, reset_at - 1], latents.deter[:, reset_at])
    # Posterior samples are one-hot per latent.
    np.testing.assert_allclose(latents.stoch.sum(-1), 1.0, rtol=1e-6)


def test_steps_from_episodes_shifts_actions_and_rewards():
    obs = jnp.arange(8.0).reshape(4, 2)
    actions = jnp.array([[0.1], [0.2], [0.3]])
    rewards = jnp.array([1.0, 2.0, 3.0])
    steps = agent.steps_from_episodes(obs, actions, rewards)
    np.testing.assert_allclose(steps.prev_action[:, 0], [0.0, 0.1, 0.2, 0.3], rtol=1e-6)
    np.testing.assert_array_equal(steps.reward, [0.0, 1.0, 2.0, 3.0])
    np.testing.assert_array_equal(steps.is_first, [True, False, False, False])
    np.testing.assert_array_equal(steps.is_last, [False, False, False, True])
    np.testing.assert_array_equal(steps.is_terminal, False)
