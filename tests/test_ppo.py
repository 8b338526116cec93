"""PPO: GAE and losses against references, normalizer, config, rollout bookkeeping, jit/vmap, learning."""

import dataclasses
import math
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from embrl_jax import GaussianSSM, models, ppo
from embrl_jax.mdp import ModelMDP, env_reset, mdp_from_ssm
from embrl_jax.ppo import (
    PPOConfig,
    action_bound_loss,
    RunningStats,
    collect_rollout,
    episode_returns,
    evaluate,
    gae,
    normalize_observation,
    policy_action,
    policy_loss,
    ppo_init,
    ppo_train,
    running_stats_init,
    running_stats_update,
    value_loss,
)
from tests.compiling import optimized_jit

# ---------------------------------------------------------------------------
# GAE and losses
# ---------------------------------------------------------------------------


def _gae_reference(rewards, values, dones, gamma, lam):
    """The textbook backward loop, float64."""
    steps, batch = rewards.shape
    advantages = np.zeros((steps, batch))
    for b in range(batch):
        next_advantage = 0.0
        for t in reversed(range(steps)):
            not_done = 1.0 - float(dones[t, b])
            delta = rewards[t, b] + gamma * not_done * values[t + 1, b] - values[t, b]
            next_advantage = delta + gamma * lam * not_done * next_advantage
            advantages[t, b] = next_advantage
    return advantages, advantages + values[:-1]


def test_gae_matches_numpy_reference(x64):
    rng = np.random.default_rng(0)
    steps, batch = 20, 3
    rewards = rng.normal(size=(steps, batch))
    values = rng.normal(size=(steps + 1, batch))
    dones = rng.random((steps, batch)) < 0.2
    dones[-1, 0] = True  # an episode ending exactly at the rollout's end: values[T] must be ignored there
    ref_adv, ref_ret = _gae_reference(rewards, values, dones, 0.97, 0.9)
    adv, ret = jax.jit(lambda r, v, d: gae(r, v, d, 0.97, 0.9))(rewards, values, dones)
    # float64 recursions of 20 O(1) terms: round-off ~1e-15.
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-10, atol=1e-12)


def test_gae_limits():
    rewards = jnp.array([[1.0], [2.0], [3.0]])
    values = jnp.array([[0.5], [0.25], [1.0], [4.0]])
    dones = jnp.zeros((3, 1), bool)
    # lambda = 0: one-step TD errors; lambda = 1: discounted return minus baseline.
    adv0, _ = gae(rewards, values, dones, 0.5, 0.0)
    np.testing.assert_allclose(adv0[:, 0], [1 + 0.5 * 0.25 - 0.5, 2 + 0.5 * 1.0 - 0.25, 3 + 0.5 * 4.0 - 1.0])
    _, ret1 = gae(rewards, values, dones, 0.5, 1.0)
    np.testing.assert_allclose(ret1[:, 0], [1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 4, 2 + 0.5 * 3 + 0.25 * 4, 3 + 0.5 * 4])


def test_gae_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"values \[T\+1, B\]"):
        gae(jnp.zeros((3, 2)), jnp.zeros((3, 2)), jnp.zeros((3, 2)), 0.9, 0.9)
    with pytest.raises(ValueError, match="dones"):
        gae(jnp.zeros((3, 2)), jnp.zeros((4, 2)), jnp.zeros((3,)), 0.9, 0.9)


def test_policy_loss_hand_computed():
    eps = 0.2
    ratios = np.array([1.1, 1.5, 0.5, 1.5, 0.5])
    advantages = np.array([2.0, 1.0, -1.0, -1.0, 1.0])
    # 1.1 * 2: inside the trust region, unclipped. 1.5 with A > 0 and 0.5 with A < 0: the
    # clip is active (1.2 * 1, 0.8 * -1). 1.5 with A < 0 and 0.5 with A > 0: the pessimistic
    # min keeps the unclipped, worse term (-1.5, 0.5).
    per_sample = np.array([2.2, 1.2, -0.8, -1.5, 0.5])
    loss = policy_loss(jnp.log(ratios), jnp.zeros(5), advantages, eps)
    np.testing.assert_allclose(loss, -per_sample.mean(), rtol=1e-6)
    # No gradient flows through the clipped samples (1 and 2), the others get -rho A / M.
    grad = jax.grad(policy_loss)(jnp.log(ratios), jnp.zeros(5), advantages, eps)
    np.testing.assert_allclose(grad, -np.array([2.2, 0.0, 0.0, -1.5, 0.5]) / 5, rtol=1e-6, atol=1e-7)


def test_value_loss_hand_computed():
    eps = 0.5
    old = np.array([0.0, 0.0, 0.0, 0.0])
    new = np.array([0.2, 2.0, 2.0, -1.0])
    target = np.array([1.0, 3.0, 0.0, 1.0])
    # 0.2: inside the clip, (0.2 - 1)^2. 2.0 toward 3: clipped to 0.5, the clipped error
    # (0.5 - 3)^2 is larger and is used. 2.0 away from 0: the unclipped (2 - 0)^2 is larger.
    # -1 away from 1: unclipped (-2)^2 = 4 vs clipped (-0.5 - 1)^2 = 2.25, unclipped wins.
    per_sample = np.array([0.64, 6.25, 4.0, 4.0])
    np.testing.assert_allclose(value_loss(new, old, target, eps), 0.5 * per_sample.mean(), rtol=1e-6)
    # An infinite clip is the plain squared error.
    np.testing.assert_allclose(value_loss(new, old, target, math.inf), 0.5 * np.mean((new - target) ** 2), rtol=1e-6)


def test_ppo_loss_composes_normalized_advantages_clipping_and_coefficients_as_numpy_does(x64):
    # A fixed minibatch on which some ratios and some value changes are clipped: the total and every
    # diagnostic against a float64 NumPy computation from the networks' outputs.
    config = PPOConfig(hidden_sizes=(8,), clip_eps=0.2, value_clip_eps=0.3, vf_coef=0.7, ent_coef=0.05,
                       action_bound_coef=0.4, init_log_std=-0.3)  # fmt: skip
    params = ppo_init(jax.random.key(0), config, 3, 2).params
    rng = np.random.default_rng(0)
    m = 64
    observations = rng.normal(size=(m, 3))
    batch_mean, log_std = (np.asarray(x) for x in models.policy_net(params.policy).apply(params.policy,
                                                                                          jnp.asarray(observations)))
    actions = rng.normal(size=(m, 2))
    std = np.exp(log_std)
    log_probs = np.sum(-0.5 * ((actions - batch_mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi), -1)
    old_log_probs = log_probs + rng.normal(0, 0.4, size=m)  # ratios e^{+-0.4}: many outside [0.8, 1.2]
    values = np.asarray(models.value_net(params.value).apply(params.value, jnp.asarray(observations)))
    old_values = values + rng.normal(0, 0.5, size=m)
    advantages = 3.0 + 2.0 * rng.normal(size=m)  # far from standardized
    returns = old_values + rng.normal(0, 1, size=m)
    batch = ppo.UpdateBatch(*(jnp.asarray(x) for x in (observations, actions, old_log_probs, old_values,
                                                        advantages, returns)))  # fmt: skip
    # A box narrower than the spread of the fresh policy's means, so that the bound term is not zero.
    low, high = np.quantile(batch_mean, 0.3, axis=0), np.quantile(batch_mean, 0.7, axis=0)
    total, info = ppo.ppo_loss(params, batch, config, (jnp.asarray(low), jnp.asarray(high)))

    ratio = np.exp(log_probs - old_log_probs)
    norm = (advantages - advantages.mean()) / advantages.std()
    pg = -np.mean(np.minimum(ratio * norm, np.clip(ratio, 0.8, 1.2) * norm))
    clipped_values = old_values + np.clip(values - old_values, -0.3, 0.3)
    vl = 0.5 * np.mean(np.maximum((values - returns) ** 2, (clipped_values - returns) ** 2))
    entropy = np.sum(np.log(std) + 0.5 * np.log(2 * np.pi * np.e))
    excess = (np.maximum(batch_mean - high, 0) + np.maximum(low - batch_mean, 0)) / ((high - low) / 2)
    bound = np.mean(np.sum(excess**2, -1))
    assert bound > 0
    np.testing.assert_allclose(info.policy_loss, pg, rtol=1e-6)
    np.testing.assert_allclose(info.value_loss, vl, rtol=1e-9)
    np.testing.assert_allclose(info.entropy, entropy, rtol=1e-9)
    np.testing.assert_allclose(info.bound_loss, bound, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(total, pg + 0.7 * vl - 0.05 * entropy + 0.4 * bound, rtol=1e-6)
    np.testing.assert_allclose(info.approx_kl, np.mean(ratio - 1 - np.log(ratio)), rtol=1e-9)
    np.testing.assert_allclose(info.clip_fraction, np.mean(np.abs(ratio - 1) > 0.2), rtol=1e-9)
    assert 0.2 < float(info.clip_fraction) < 0.8  # the batch has clipped and unclipped ratios
    assert np.any(np.abs(values - old_values) > 0.3) and np.any(np.abs(values - old_values) < 0.3)
    # Without normalization the raw advantages enter the surrogate.
    raw = dataclasses.replace(config, normalize_advantages=False)
    _, info_raw = ppo.ppo_loss(params, batch, raw, (jnp.asarray(low), jnp.asarray(high)))
    pg_raw = -np.mean(np.minimum(ratio * advantages, np.clip(ratio, 0.8, 1.2) * advantages))
    np.testing.assert_allclose(info_raw.policy_loss, pg_raw, rtol=1e-6)


def test_action_bound_loss_matches_numpy():
    rng = np.random.default_rng(0)
    mean = rng.normal(0.0, 3.0, (7, 2))
    low, high = np.array([-1.0, 0.0]), np.array([1.0, 4.0])
    half = (high - low) / 2
    excess = (np.maximum(mean - high, 0) + np.maximum(low - mean, 0)) / half
    np.testing.assert_allclose(action_bound_loss(mean, low, high), np.mean(np.sum(excess**2, -1)), rtol=1e-6)
    # Inside the box the term and its gradient are exactly zero.
    inside = np.clip(mean, low, high)
    assert float(action_bound_loss(inside, low, high)) == 0.0
    np.testing.assert_array_equal(jax.grad(lambda m: action_bound_loss(m, low, high))(jnp.asarray(inside)), 0.0)


def _flat_reward_mdp() -> ModelMDP:
    """A 1-state MDP whose reward ignores the action: the clipped objective gives the policy no gradient."""
    return ModelMDP(
        init_fn=lambda key: jnp.zeros(1),
        step_fn=lambda key, s, a: s,
        reward_fn=lambda s, a, s_next: jnp.zeros(()),
        terminal_fn=lambda s: jnp.asarray(False),
        horizon=8,
        action_low=-jnp.ones(1),
        action_high=jnp.ones(1),
    )


def test_action_bound_penalty_brings_a_saturated_mean_back_into_the_box():
    # The policy's mean starts at 5, far outside [-1, 1]: every sample is clipped to 1 and the flat
    # reward gives zero advantages. Without the penalty nothing moves the mean; with it, PPO pulls
    # the mean back to the box.
    mdp = _flat_reward_mdp()

    def train(coef):
        config = _small_config(num_updates=50, action_bound_coef=coef, init_log_std=-1.0, learning_rate=3e-2)
        state = ppo_init(jax.random.PRNGKey(0), config, obs_dim=1, action_dim=1)
        bias = state.params.policy["params"]["mean"]["bias"]
        policy = jax.tree.map(lambda x: x, state.params.policy)
        policy["params"]["mean"]["bias"] = bias + 5.0
        state = state._replace(params=state.params._replace(policy=policy))
        state, info = jax.jit(lambda k, s: ppo_train(k, s, mdp, config))(jax.random.PRNGKey(1), state)
        return float(policy_action(state, jnp.zeros(1))[0]), np.asarray(info.bound_loss)

    mean_off, bound_off = train(0.0)
    mean_on, bound_on = train(1.0)
    assert abs(mean_off - 5.0) < 1e-3
    assert bound_off[0] > 15.0  # the diagnostic reports the excess even when it is not optimized
    assert mean_on < 1.1, mean_on
    assert bound_on[-1] < 1e-2 * bound_on[0]


# ---------------------------------------------------------------------------
# Observation normalization
# ---------------------------------------------------------------------------


def test_running_stats_match_numpy(x64):
    rng = np.random.default_rng(1)
    batches = [rng.normal(3.0, 2.0, size=(5, 2)), rng.normal(-1.0, 0.5, size=(4, 3, 2)), rng.normal(size=(1, 2))]
    stats = running_stats_init(2)
    update = jax.jit(running_stats_update)
    seen = []
    for batch in batches:
        stats = update(stats, batch)
        seen.append(batch.reshape(-1, 2))
        pooled = np.concatenate(seen)
        # Chan's merge is exact algebra; float64 rounding on O(10) sums is ~1e-14.
        np.testing.assert_allclose(stats.mean, pooled.mean(axis=0), rtol=1e-12)
        np.testing.assert_allclose(stats.var, pooled.var(axis=0), rtol=1e-12)
        assert float(stats.count) == len(pooled)
    x = rng.normal(size=(7, 2))
    expected = np.clip((x - pooled.mean(0)) / np.sqrt(pooled.var(0) + 1e-8), -10, 10)
    np.testing.assert_allclose(normalize_observation(stats, x), expected, rtol=1e-12)


def test_normalizer_identity_before_data_and_clips_outliers():
    x = jnp.array([[100.0, -3.0]])
    np.testing.assert_array_equal(normalize_observation(running_stats_init(2), x), x)
    stats = RunningStats(jnp.zeros(2), jnp.ones(2), jnp.ones(()))
    np.testing.assert_allclose(normalize_observation(stats, x), [[10.0, -3.0]], rtol=1e-6)
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        running_stats_update(stats, jnp.zeros((4, 3)))


# ---------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [
        ("num_envs", 0),
        ("rollout_length", 2.5),
        ("num_updates", True),
        ("num_epochs", -1),
        ("learning_rate", 0.0),
        ("gamma", 1.5),
        ("gae_lambda", -0.1),
        ("clip_eps", 0.0),
        ("value_clip_eps", -1.0),
        ("vf_coef", math.nan),
        ("ent_coef", -0.01),
        ("action_bound_coef", -1.0),
        ("max_grad_norm", 0.0),
        ("hidden_sizes", ()),
        ("hidden_sizes", [64, 64]),
        ("hidden_sizes", (64, 0)),
        ("normalize_observations", 1),
        ("init_log_std", math.inf),
    ],
)
def test_config_rejects_invalid_values(field, value):
    with pytest.raises(ValueError, match=f"PPOConfig.{field}"):
        PPOConfig(**{field: value})


def test_config_minibatches_must_divide_batch_and_derived_sizes():
    with pytest.raises(ValueError, match=r"num_minibatches \(3\) must divide num_envs \* rollout_length = 32"):
        PPOConfig(num_envs=4, rollout_length=8, num_minibatches=3)
    config = PPOConfig(num_envs=4, rollout_length=8, num_minibatches=4, num_updates=10)
    assert (config.batch_size, config.minibatch_size, config.total_steps) == (32, 8, 320)
    assert hash(config) == hash(dataclasses.replace(config))  # frozen, hashable: static under jit
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.gamma = 0.5


# ---------------------------------------------------------------------------
# A counting MDP for exact bookkeeping checks
# ---------------------------------------------------------------------------
#
# s_0 is 0 or 10 (at random); s' = s + 1. An episode from 0 reaches the terminal
# state 3 after three steps; one from 10 never terminates and is cut by the
# horizon of 5. The reward is the applied (clipped) action.

_HORIZON = 5
_BOUND = 0.1


def _counting_mdp() -> ModelMDP:
    def init_fn(key):
        return jnp.where(jax.random.bernoulli(key), 10.0, 0.0)[None]

    def step_fn(key, state, action):
        del key, action
        return state + 1.0

    return ModelMDP(
        init_fn=init_fn,
        step_fn=step_fn,
        reward_fn=lambda s, a, s2: a[0],
        terminal_fn=lambda s: s[0] == 3.0,
        horizon=_HORIZON,
        action_low=-_BOUND * jnp.ones(1),
        action_high=_BOUND * jnp.ones(1),
    )


def _small_config(**kwargs) -> PPOConfig:
    base = dict(
        num_envs=4,
        rollout_length=8,
        num_updates=3,
        num_epochs=2,
        num_minibatches=2,
        hidden_sizes=(8,),
        init_log_std=0.0,
    )
    return PPOConfig(**{**base, **kwargs})


def test_rollout_auto_resets_bootstraps_and_clips():
    mdp = _counting_mdp()
    state = ppo_init(jax.random.PRNGKey(0), _small_config(), obs_dim=1, action_dim=1)
    num_envs, steps = 6, 17
    env = env_reset(jax.random.PRNGKey(1), mdp, num_envs)
    env, traj = jax.jit(lambda k, e: collect_rollout(k, state.params, state.normalizer, e, mdp, steps))(
        jax.random.PRNGKey(2), env
    )
    traj = jax.tree.map(np.asarray, traj)
    s, raw, rewards = traj.states[..., 0], traj.actions[..., 0], traj.rewards
    final_states = np.asarray(env.states[:, 0])
    chex.assert_shape([traj.states, traj.actions], (steps, num_envs, 1))
    # The MDP saw clipped actions; PPO keeps the unclipped sample (std 1 >> the 0.1 bound).
    np.testing.assert_allclose(rewards, np.clip(raw, -_BOUND, _BOUND), rtol=1e-6)
    assert np.mean(np.abs(raw) > _BOUND) > 0.5
    # log_probs are those of the unclipped actions under the behaviour Gaussian.
    mean = policy_action(state, traj.states)[..., 0]
    log_std = float(state.params.policy["params"]["log_std"][0])
    ref_log_prob = -0.5 * ((raw - mean) / math.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    np.testing.assert_allclose(traj.log_probs, ref_log_prob, rtol=1e-5, atol=1e-5)

    next_values = np.asarray(models.value_net(state.params.value).apply(state.params.value, traj.states + 1.0))
    for b in range(num_envs):
        assert s[0, b] in (0.0, 10.0)
        episode_return, episode_steps = 0.0, 0
        for t in range(steps):
            episode_return += rewards[t, b]
            episode_steps += 1
            terminated = s[t, b] + 1 == 3.0
            truncated = episode_steps == _HORIZON and not terminated
            assert bool(traj.dones[t, b]) == (terminated or truncated), (t, b)
            if truncated:  # a time limit: bootstrap with V of the state reached
                np.testing.assert_allclose(traj.bootstrap_values[t, b], next_values[t, b], rtol=1e-5)
            else:  # a terminal state or a running episode: nothing to bootstrap
                assert float(traj.bootstrap_values[t, b]) == 0.0
            if terminated or truncated:
                np.testing.assert_allclose(traj.episode_returns[t, b], episode_return, rtol=1e-5, atol=1e-6)
                episode_return, episode_steps = 0.0, 0
                next_state = final_states[b] if t + 1 == steps else s[t + 1, b]
                assert next_state in (0.0, 10.0)  # restarted from init_fn
            else:
                assert float(traj.episode_returns[t, b]) == 0.0
                next_state = final_states[b] if t + 1 == steps else s[t + 1, b]
                assert next_state == s[t, b] + 1
        assert int(env.steps[b]) == episode_steps
        np.testing.assert_allclose(env.returns[b], episode_return, rtol=1e-5, atol=1e-6)
    assert np.any(traj.dones & (traj.bootstrap_values != 0)) and np.any(traj.dones & (traj.bootstrap_values == 0))


def test_evaluate_stops_counting_at_terminal_states():
    # Reward 1 per step: episodes from 0 end at the terminal state after 3 steps, from 10 at the horizon (5).
    mdp = _counting_mdp()._replace(reward_fn=lambda s, a, s2: jnp.ones(()))
    state = ppo_init(jax.random.PRNGKey(0), _small_config(), obs_dim=1, action_dim=1)
    key = jax.random.PRNGKey(3)
    returns = episode_returns(key, state, mdp, 16)
    starts = jax.vmap(mdp.init_fn)(jax.random.split(jax.random.split(key)[0], 16))[:, 0]
    np.testing.assert_array_equal(returns, np.where(starts == 0.0, 3.0, 5.0))
    np.testing.assert_allclose(evaluate(key, state, mdp, 16), np.mean(returns), rtol=1e-6)


def test_policy_action_shapes_sampling_and_bounds():
    state = ppo_init(jax.random.PRNGKey(0), _small_config(), obs_dim=3, action_dim=2)
    obs = jnp.ones((5, 3))
    mean = policy_action(state, obs)
    assert mean.shape == (5, 2)
    sample = policy_action(state, obs, jax.random.PRNGKey(1), deterministic=False)
    assert sample.shape == (5, 2) and not np.allclose(sample, mean)
    clipped = policy_action(
        state, obs, jax.random.PRNGKey(1), deterministic=False, action_low=-0.1 * jnp.ones(2), action_high=jnp.zeros(2)
    )
    np.testing.assert_allclose(clipped, np.clip(sample, -0.1, 0.0))
    # A fresh normalizer is the identity, so the bare parameters act the same.
    np.testing.assert_allclose(policy_action(state.params, obs), mean)
    with pytest.raises(ValueError, match="needs a key"):
        policy_action(state, obs, deterministic=False)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        policy_action(state, jnp.ones(2))
    with pytest.raises(ValueError, match="PPOState or PPOParams"):
        policy_action(state.params.policy, obs)


# ---------------------------------------------------------------------------
# ppo_train: jit, determinism, vmap, errors
# ---------------------------------------------------------------------------


def _linear_mdp() -> ModelMDP:
    """1-D regulation in a Gaussian model, built the way EMBRL builds its learned MDP."""
    ssm = GaussianSSM(
        transition_fn=lambda s, a: s + 0.1 * a,
        observation_fn=lambda s: s,
        transition_cov=0.01 * jnp.eye(1),
        observation_cov=jnp.eye(1),
        init_mean=jnp.zeros(1),
        init_cov=jnp.eye(1),
    )
    return mdp_from_ssm(ssm, lambda s, a, s2: -(s2[0] ** 2), 10, -jnp.ones(1), jnp.ones(1))


def test_ppo_train_compiles_once_and_is_deterministic():
    mdp = _linear_mdp()
    config = _small_config(normalize_observations=True)
    traces = []

    def train(key, state):
        traces.append(None)
        return ppo_train(key, state, mdp, config)

    train = jax.jit(train)
    state = ppo_init(jax.random.PRNGKey(0), config, obs_dim=1, action_dim=1)
    out_a = train(jax.random.PRNGKey(1), state)
    out_b = train(jax.random.PRNGKey(1), state)
    out_c = train(jax.random.PRNGKey(2), out_a[0])  # a warm start reuses the compiled function
    assert len(traces) == 1
    chex.assert_trees_all_equal(out_a, out_b)
    new_state, info = out_a
    chex.assert_shape(list(info), (config.num_updates,))
    chex.assert_tree_all_finite((info.total_loss, info.approx_kl))
    # The normalizer absorbed every state of every rollout.
    assert float(new_state.normalizer.count) == config.total_steps
    assert float(out_c[0].normalizer.count) == 2 * config.total_steps
    kernel = lambda s: s.params.policy["params"]["mean"]["kernel"]  # noqa: E731
    assert not np.allclose(kernel(new_state), kernel(state))


def test_ppo_train_vmaps_over_seeds():
    mdp = _linear_mdp()
    config = _small_config()

    def run(key):
        key_init, key_train = jax.random.split(key)
        return ppo_train(key_train, ppo_init(key_init, config, obs_dim=1, action_dim=1), mdp, config)

    states, infos = jax.jit(jax.vmap(run))(jax.random.split(jax.random.PRNGKey(0), 2))
    chex.assert_shape(infos.policy_loss, (2, config.num_updates))
    kernels = states.params.policy["params"]["mean"]["kernel"]
    assert kernels.shape[0] == 2 and not np.allclose(kernels[0], kernels[1])
    assert not np.allclose(infos.value_loss[0], infos.value_loss[1])


def test_ppo_train_discounts_with_the_configs_gamma_and_lambda(monkeypatch):
    # Every GAE ppo_train computes uses the configuration's gamma and lambda: a loop that passed the
    # defaults (0.99, 0.95) or swapped them would train on other advantages, and no other test sees it.
    seen = []

    def spy(rewards, values, dones, gamma, lam):
        seen.append((gamma, lam))
        return gae(rewards, values, dones, gamma, lam)

    monkeypatch.setattr(ppo, "gae", spy)
    mdp = _linear_mdp()
    config = _small_config(num_updates=1, gamma=0.7, gae_lambda=0.4)
    state = ppo_init(jax.random.PRNGKey(0), config, obs_dim=1, action_dim=1)
    jax.jit(lambda k, s: ppo_train(k, s, mdp, config))(jax.random.PRNGKey(1), state)
    assert seen and all(args == (0.7, 0.4) for args in seen), seen


def test_ppo_train_runs_in_float64(x64):
    mdp = _linear_mdp()
    config = _small_config(num_updates=1, normalize_observations=True)
    state = ppo_init(jax.random.PRNGKey(0), config, obs_dim=1, action_dim=1)
    state, info = jax.jit(lambda k, s: ppo_train(k, s, mdp, config))(jax.random.PRNGKey(1), state)
    assert state.normalizer.mean.dtype == jnp.float64
    chex.assert_tree_all_finite(info.total_loss)


def test_ppo_train_rejects_mdp_that_does_not_fit_the_policy():
    mdp = _linear_mdp()
    config = _small_config()
    state = ppo_init(jax.random.PRNGKey(0), config, obs_dim=2, action_dim=1)
    with pytest.raises(ValueError, match=r"init_fn must return a state of shape \(D,\) = \(2,\)"):
        ppo_train(jax.random.PRNGKey(0), state, mdp, config)
    state = ppo_init(jax.random.PRNGKey(0), config, obs_dim=1, action_dim=2)
    with pytest.raises(ValueError, match=r"action_low must have shape \(A,\) = \(2,\)"):
        ppo_train(jax.random.PRNGKey(0), state, mdp, config)
    state = ppo_init(jax.random.PRNGKey(0), config, obs_dim=1, action_dim=1)
    with pytest.raises(ValueError, match="horizon"):
        ppo_train(jax.random.PRNGKey(0), state, mdp._replace(horizon=0), config)
    with pytest.raises(ValueError, match="obs_dim"):
        ppo_init(jax.random.PRNGKey(0), config, obs_dim=0, action_dim=1)


# ---------------------------------------------------------------------------
# Learning: pendulum balancing in the true-state MDP
# ---------------------------------------------------------------------------
#
# theta = 0 upright, unwrapped. theta_ddot = g sin(theta) - b theta_dot + 5 a (m = l = 1),
# semi-implicit Euler with dt = 0.05, horizon 100 (5 s), s_0 ~ N(0, 0.2^2 I), transition
# noise N(0, 0.03^2 I). Reward cos(theta') - 0.01 a^2, a in [-1, 1]. The torque limit (5 N m)
# holds the pendulum only within ~0.5 rad of upright, so the policy must react at once: a
# random or zero policy lets it fall, a PD controller scores ~99.

_DT, _GRAVITY, _DAMPING, _MAX_TORQUE = 0.05, 9.81, 0.1, 5.0


def _pendulum_mdp() -> ModelMDP:
    def init_fn(key):
        return 0.2 * jax.random.normal(key, (2,))

    def step_fn(key, state, action):
        theta, theta_dot = state[0], state[1]
        theta_ddot = _GRAVITY * jnp.sin(theta) - _DAMPING * theta_dot + _MAX_TORQUE * action[0]
        theta_dot = theta_dot + _DT * theta_ddot
        next_state = jnp.stack([theta + _DT * theta_dot, theta_dot])
        return next_state + 0.03 * jax.random.normal(key, (2,))

    def reward_fn(state, action, next_state):
        del state
        return jnp.cos(next_state[0]) - 0.01 * jnp.sum(action**2)

    return ModelMDP(
        init_fn=init_fn,
        step_fn=step_fn,
        reward_fn=reward_fn,
        terminal_fn=lambda s: jnp.asarray(False),
        horizon=100,
        action_low=-jnp.ones(1),
        action_high=jnp.ones(1),
    )


def _random_policy_return(key, mdp: ModelMDP, num_episodes: int) -> jax.Array:
    """Mean return of uniformly random actions in the bounds."""

    def _episode(key):
        key_init, key_steps = jax.random.split(key)

        def _step(carry, key_t):
            state, total = carry
            key_action, key_step = jax.random.split(key_t)
            action = jax.random.uniform(key_action, (1,), minval=mdp.action_low, maxval=mdp.action_high)
            next_state = mdp.step_fn(key_step, state, action)
            return (next_state, total + mdp.reward_fn(state, action, next_state)), None

        (_, total), _ = jax.lax.scan(_step, (mdp.init_fn(key_init), 0.0), jax.random.split(key_steps, mdp.horizon))
        return total

    return jnp.mean(jax.vmap(_episode)(jax.random.split(key, num_episodes)))


@pytest.mark.slow
def test_ppo_learns_pendulum_balancing_with_warm_start():
    mdp = _pendulum_mdp()
    # The defaults, in two warm-started calls of 30 updates (2 x 123k steps), as EMBRL retrains.
    config = PPOConfig(num_updates=30)
    train = optimized_jit(lambda k, s: ppo_train(k, s, mdp, config))
    score = optimized_jit(lambda k, s: evaluate(k, s, mdp, 64))
    key_init, key_train1, key_train2, key_eval, key_random = jax.random.split(jax.random.PRNGKey(0), 5)
    state = ppo_init(key_init, config, obs_dim=2, action_dim=1)
    random_return = float(_random_policy_return(key_random, mdp, 64))
    initial_return = float(score(key_eval, state))
    state, info1 = train(key_train1, state)
    state, info2 = train(key_train2, state)
    final_return = float(score(key_eval, state))
    # A balanced pendulum earns ~cos(noise) ~ 1 per step, ~99 per episode; one that falls spends the
    # rest of the episode swinging (cos < 0 half the time), which is what random torques give (~13).
    # 80 requires keeping |theta| below ~0.6 rad for the whole episode in nearly every episode.
    threshold = 80.0
    assert random_return < 30.0, random_return
    assert initial_return < 30.0, initial_return
    assert final_return > threshold, (random_return, initial_return, final_return)
    # The second call started from the first's policy, not from scratch: its first
    # updates' episodes already return more (measured 23 -> 39; from scratch they
    # would start near 23).
    first_returns = np.asarray(info1.episode_return)
    second_returns = np.asarray(info2.episode_return)
    assert np.nanmean(second_returns[:5]) > np.nanmean(first_returns[:5]) + 10.0, (first_returns, second_returns)


@pytest.mark.parametrize("shape", [(2, 64), (64, 64), (64, 1), (5, 3)])
def test_orthogonal_init_matches_flax_without_lapack(shape):
    # Same draw and sign convention as flax's initializer, computed without the
    # LAPACK QR whose batched kernel starved XLA's 2-thread pool under vmap.
    from flax import linen as nn

    key = jax.random.key(3)
    ours = models.orthogonal_init(1.4)(key, shape)
    np.testing.assert_allclose(ours, nn.initializers.orthogonal(1.4)(key, shape), atol=1e-5)
    init = jax.vmap(lambda k: ppo.ppo_init(k, ppo.PPOConfig(), 3, 1))
    jaxpr = str(jax.make_jaxpr(init)(jax.random.split(key, 2)))
    primitives = set(re.findall(r"= (\w+)\[", jaxpr)) | set(re.findall(r"= (\w+) ", jaxpr))
    assert not primitives & {"qr", "geqrf", "householder_product"}, primitives


def test_angle_features_make_policy_and_critic_periodic_and_survive_training():
    config = _small_config(angle_features=True)
    state = ppo_init(jax.random.PRNGKey(0), config, obs_dim=3, action_dim=1, angle_dims=(2,))
    assert models.input_dim(state.params.policy) == 3
    assert models.angle_dims_of(state.params.policy) == (2,) == models.angle_dims_of(state.params.value)
    x = jnp.array([[0.3, -0.2, 0.7], [1.0, 0.5, -2.0]])
    shifted = x.at[:, 2].add(2 * np.pi * np.array([3.0, -5.0]))
    np.testing.assert_allclose(policy_action(state, shifted), policy_action(state, x), atol=1e-5)
    value = lambda s, o: models.value_net(s.params.value).apply(s.params.value, o)
    np.testing.assert_allclose(value(state, shifted), value(state, x), atol=1e-5)
    # Without the switch the same dims are ignored: a plain MLP, not periodic.
    plain = ppo_init(jax.random.PRNGKey(0), _small_config(), obs_dim=3, action_dim=1, angle_dims=(2,))
    assert models.angle_dims_of(plain.params.policy) == ()
    assert not np.allclose(policy_action(plain, shifted), policy_action(plain, x), atol=1e-5)
    # PPO trains through the embedding (the networks move, the markers stay 0).
    mdp = _flat_reward_mdp()
    mdp = mdp._replace(init_fn=lambda key: jax.random.normal(key, (3,)), reward_fn=lambda s, a, s2: -jnp.sum(a**2))
    trained, _ = jax.jit(lambda k, s: ppo_train(k, s, mdp, config))(jax.random.PRNGKey(1), state)
    before, after = state.params.policy["params"], trained.params.policy["params"]
    assert float(after["angle_2"]) == 0.0
    assert not np.allclose(after["hidden_0"]["kernel"], before["hidden_0"]["kernel"])
    np.testing.assert_allclose(policy_action(trained, shifted), policy_action(trained, x), atol=1e-5)


def test_angle_features_reject_bad_dims_and_observation_normalization():
    with pytest.raises(ValueError, match="angle_dims"):
        ppo_init(jax.random.PRNGKey(0), _small_config(angle_features=True), obs_dim=2, action_dim=1, angle_dims=(2,))
    with pytest.raises(ValueError, match="normalize_observations"):
        config = _small_config(angle_features=True, normalize_observations=True)
        ppo_init(jax.random.PRNGKey(0), config, obs_dim=2, action_dim=1, angle_dims=(0,))


@pytest.mark.parametrize("floor", [None, -1.0])
def test_log_std_floor_holds_under_a_gradient_that_shrinks_the_std(floor):
    # Every sampled action equals the policy's mean and has a positive advantage: the clipped objective then
    # gains by narrowing the Gaussian around it, so each step pushes the log-std down. With the floor the
    # projection keeps it at the floor; without, it falls below.
    config = PPOConfig(num_envs=4, rollout_length=8, num_epochs=20, num_minibatches=2, learning_rate=0.05,
                       clip_eps=10.0, init_log_std=-0.5, min_log_std=floor, hidden_sizes=(8,),
                       normalize_advantages=False)  # fmt: skip
    state = ppo.ppo_init(jax.random.key(0), config, 3, 2)
    observations = jax.random.normal(jax.random.key(1), (32, 3))
    mean, log_std = models.policy_net(state.params.policy).apply(state.params.policy, observations)
    log_probs = models.action_distribution(mean, log_std).log_prob(mean)
    zeros = jnp.zeros(32)
    batch = ppo.UpdateBatch(observations, mean, log_probs, zeros, jnp.linspace(0.5, 1.5, 32), zeros)
    params, _, _ = jax.jit(lambda k: ppo.ppo_update(k, state.params, state.opt_state, batch, config))(jax.random.key(2))
    log_std = np.asarray(params.policy["params"]["log_std"])
    if floor is None:
        assert np.all(log_std < -1.2), log_std  # the gradient really shrinks it well past where the floor would be
    else:
        np.testing.assert_array_equal(log_std, np.full(2, -1.0, np.float32))


def test_log_std_floor_must_not_exceed_the_initial_log_std():
    with pytest.raises(ValueError, match=r"PPOConfig.min_log_std \(0.0\) must be <= init_log_std \(-0.5\)"):
        PPOConfig(min_log_std=0.0)
