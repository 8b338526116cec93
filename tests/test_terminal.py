"""Episodes that end: the rollout stops at ``terminal``, and nothing after an episode's end is data.

The learners must give the same model whatever the arrays hold after each
episode's end (``_poisoned`` fills it with garbage), and every method must
train on a task whose episodes end with its metrics finite.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import envs
from embrl_jax import rollout, task
from embrl_jax.dreamer import tiny_config
from embrl_jax.filters import online
from embrl_jax.train import make_train
from tests.configs import TINY
from tests.terminating import FallingPendulum

HORIZON = 30


def test_only_tasks_whose_terminal_depends_on_the_state_end_early():
    assert task.ends_early(FallingPendulum())
    assert not any(task.ends_early(envs.make(name)) for name in envs.names())


def test_a_declared_terminates_overrides_and_must_be_a_bool():
    class Declared(FallingPendulum):
        terminates = False

    assert not task.ends_early(Declared())
    Declared.terminates = "yes"
    with pytest.raises(ValueError, match="terminates must be a bool"):
        task.ends_early(Declared())


@pytest.fixture(scope="module")
def episodes():
    env = FallingPendulum(horizon=HORIZON)
    low, high = env.action_low, env.action_high
    # Half the episodes under random torques (most topple), half under a PD controller on the EKF's mean.
    def policy(k, x, t, balance):
        random = jax.random.uniform(k, low.shape, minval=low, maxval=high)
        return jnp.where(balance, -2.0 * x[:1] - 0.5 * x[1:], random)

    run = lambda k, b: rollout.run_policy(k, env, lambda *a: policy(*a, b), online.ekf(env.true_ssm()))
    balance = jnp.arange(16) % 2 == 0
    return env, jax.jit(jax.vmap(run))(jax.random.split(jax.random.key(0), 16), balance)


def test_after_terminal_nothing_is_simulated_observed_or_earned(episodes):
    env, ex = episodes
    mask = np.asarray(ex.transition_mask)
    angles = np.abs(np.asarray(ex.states[:, :, 0]))
    ended = 0
    for i in range(mask.shape[0]):
        fallen = np.flatnonzero(angles[i, 1:] > env.limit)  # s_{t+1} terminal
        k = int(fallen[0]) + 1 if fallen.size else HORIZON  # the episode's last state is s_k
        np.testing.assert_array_equal(mask[i], np.arange(HORIZON) < k)
        ended += k < HORIZON
        np.testing.assert_array_equal(ex.states[i, k:], np.broadcast_to(ex.states[i, k], (HORIZON + 1 - k, 2)))
        np.testing.assert_array_equal(ex.beliefs[i, k:], np.broadcast_to(ex.beliefs[i, k], (HORIZON + 1 - k, 2)))
        assert np.all(np.isnan(ex.observations[i, k + 1 :])) and np.all(np.isfinite(ex.observations[i, : k + 1]))
        np.testing.assert_array_equal(ex.actions[i, k:], 0.0)
        np.testing.assert_array_equal(ex.rewards[i, k:], 0.0)
        # The return is that of the steps before the end: recompute them from the states.
        expected = jax.vmap(env.reward)(ex.states[i, :k], ex.actions[i, :k], ex.states[i, 1 : k + 1])
        np.testing.assert_allclose(np.sum(ex.rewards[i]), np.sum(expected), rtol=1e-5)
    assert 4 <= ended <= 14, ended  # both kinds of episode are checked (13 of 16 ended when written)


def test_a_task_that_never_ends_early_has_no_mask():
    env = envs.make("pendulum", horizon=5)
    ex = rollout.run_policy(jax.random.key(0), env, lambda k, x, t: jnp.zeros(1))
    assert ex.transition_mask is None and ex.trajectory().transition_mask is None


# ---------------------------------------------------------------------------
# The learners and the loop on episodes that end

LEARNED = ("tsr", "or", "ror", "p-embrl", "ek-embrl")
SHORT = 10  # the loop's horizon here
LIMIT = 0.25  # rad: with this horizon, most exploratory episodes end early, not all


def _poisoned(data, seed=0):
    """``data`` with every entry after each episode's end replaced by large garbage (finite, so it would show)."""
    rng = np.random.default_rng(seed)
    mask = np.asarray(data.transition_mask)
    seen = np.concatenate([np.ones(mask.shape[:1] + (1,), bool), mask], axis=1)
    garbage = lambda x: (1e3 * rng.normal(size=np.shape(x))).astype(np.asarray(x).dtype)
    after = lambda keep, x: np.where(keep.reshape(keep.shape + (1,) * (np.ndim(x) - keep.ndim)), x, garbage(x))
    return data._replace(states=after(seen, data.states), observations=after(seen, data.observations),
                         actions=after(mask, data.actions), rewards=after(mask, data.rewards))  # fmt: skip


@pytest.fixture(scope="module")
def ended_batch():
    """Four exploratory episodes of the falling pendulum, most of which end before the horizon."""
    env = FallingPendulum(horizon=SHORT, limit=LIMIT)
    low, high = env.action_low, env.action_high
    policy = lambda k, x, t: jax.random.uniform(k, low.shape, minval=low, maxval=high)
    data = jax.vmap(lambda k: rollout.rollout(k, env, policy))(jax.random.split(jax.random.key(3), 4))
    lengths = np.sum(np.asarray(data.transition_mask), axis=1)
    assert np.sum(lengths < SHORT) >= 2, lengths
    return env, data


@pytest.mark.parametrize("method", LEARNED)
def test_masked_steps_never_reach_the_models_loss(ended_batch, method):
    from embrl_jax.learners import make_learner

    env, data = ended_batch
    learner = make_learner(env, dataclasses.replace(TINY, method=method))
    state = learner.init(jax.random.key(0))
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), data, _poisoned(data))
    # One compile: the clean and the poisoned batch side by side.
    states, infos = jax.jit(jax.vmap(learner.step, in_axes=(None, None, 0)))(jax.random.key(1), state, both)
    for leaf in jax.tree.leaves((states, infos)):
        if jnp.issubdtype(leaf.dtype, jnp.inexact):
            np.testing.assert_allclose(leaf[0], leaf[1], rtol=1e-6, atol=1e-7)
    assert np.all(np.isfinite(jax.tree.leaves(states)[0]))


def test_the_reward_model_is_not_fit_on_masked_steps(ended_batch):
    from embrl_jax import em, models

    env, data = ended_batch
    config = TINY.em
    params = models.init_reward(jax.random.key(0), 2, 1, config.hidden)
    opt = optax.adam(config.reward_learning_rate).init(params)
    fit = jax.jit(lambda d: em.fit_reward(None, params, opt, d.states, d.actions, d.rewards, config, None,
                                          d.transition_mask))  # fmt: skip
    clean, poisoned = fit(data), fit(_poisoned(data))
    for a, b in zip(jax.tree.leaves(clean), jax.tree.leaves(poisoned)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


@pytest.mark.slow
def test_every_method_trains_on_a_task_whose_episodes_end():
    env = FallingPendulum(horizon=SHORT, limit=LIMIT)
    per_step = TINY.trajectories_per_step * SHORT
    for method in (*LEARNED, "true-model", "dreamerv3"):
        train = make_train(env, dataclasses.replace(TINY, method=method, dreamer=tiny_config()))
        state, metrics = jax.jit(jax.vmap(train))(jax.random.split(jax.random.key(0), 2))
        state_space = method not in ("or", "ror", "dreamerv3")
        must_be_finite = ["eval_return", "ppo_return", "action_std", "eval_abs_action", "eval_saturation"]
        if state_space or method == "or":  # the pendulum's observations are its state
            must_be_finite += ["model_error", "heldout_model_error"]
        if state_space:
            must_be_finite += ["estimation_error"]
        if method in ("p-embrl", "ek-embrl", "dreamerv3"):  # DreamerV3's: minus its world-model loss
            must_be_finite += ["elbo"]
        for name in must_be_finite:
            assert np.all(np.isfinite(getattr(metrics, name))), (method, name, getattr(metrics, name))
        steps = np.asarray(metrics.env_steps)  # (seeds, outer steps): the real steps, fewer than the budget
        assert np.all(np.diff(steps, axis=1) > 0) and np.all(steps[:, -1] < TINY.num_outer_steps * per_step), steps
        np.testing.assert_array_equal(state.env_steps, steps[:, -1])


def test_dreamer_replays_whole_episodes_only_where_they_run_the_full_horizon():
    config = dataclasses.replace(TINY, method="dreamerv3", dreamer=tiny_config(replay="episodes"))
    with pytest.raises(ValueError, match="replay='episodes' needs episodes of the full horizon"):
        make_train(FallingPendulum(horizon=SHORT, limit=LIMIT), config)
