"""ROR, the recurrent observation-regression baseline: its loss, masking, episode resets, MDP, filter and runs."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from embrl_jax import checkpoint, em, models, ppo
from embrl_jax.learners import make_learner, regression, ror
from embrl_jax.rollout import random_rollouts, run_policy
from embrl_jax.train import TrainConfig, make_train, make_trainer
from tests.compiling import optimized_jit
from tests.configs import TINY

RTINY = dataclasses.replace(TINY, method="ror")
CELL = TINY.em.hidden[0]  # the LSTM's width H


def _linear_episodes(key, num, horizon):
    """A deterministic, fully observed linear system ``o' = F o + G a`` under random actions; ``(B, T+1, 2)``."""
    f = jnp.array([[0.95, 0.2], [-0.2, 0.95]])
    g = jnp.array([0.0, 0.5])
    key_init, key_act = jax.random.split(key)
    o0 = jax.random.normal(key_init, (num, 2))
    actions = jax.random.uniform(key_act, (num, horizon, 1), minval=-1.0, maxval=1.0)

    def _step(o, a):
        nxt = o @ f.T + a * g[None]
        return nxt, nxt

    _, rest = jax.lax.scan(_step, o0, jnp.swapaxes(actions, 0, 1))
    return jnp.concatenate([o0[:, None], jnp.swapaxes(rest, 0, 1)], axis=1), actions


@pytest.fixture(scope="module")
def linear():
    observations, actions = _linear_episodes(jax.random.key(0), 8, 20)
    params = models.init_recurrent_observation(jax.random.key(1), 2, 1, cell_size=8, hidden=(16,), init_noise=0.01)
    return observations, actions, params


_loss = jax.jit(jax.value_and_grad(ror.recurrent_regression_loss))
_passes = jax.jit(jax.vmap(models.recurrent_pass, in_axes=(None, 0, 0, None)))


def _reference_loss(observations, means, log_std):
    """The loss in float64 NumPy from the model's one-step means, over the present targets."""
    resid = np.asarray(observations[:, 1:], np.float64) - np.asarray(means, np.float64)
    valid = np.all(np.isfinite(resid), axis=-1)
    e = resid[valid]
    n, dim = e.shape
    mse = np.sum(e**2) / n / dim
    nll = 0.5 * (np.sum((e / np.exp(log_std)) ** 2) / n + 2.0 * np.sum(log_std) * valid.mean())
    return mse + nll / dim


def test_loss_is_the_one_step_error_of_the_recurrent_means(linear):
    observations, actions, params = linear
    fill = jnp.zeros(2)
    params = params._replace(net=jax.tree_util.tree_map(lambda x: x + 0.1, params.net))  # a non-identity head
    loss, _ = _loss(params, observations, actions, fill)
    means = _passes(params, observations, actions, fill).means
    assert not np.allclose(means, observations[:, :-1])
    np.testing.assert_allclose(loss, _reference_loss(observations, means, np.diagonal(params.chol_raw)), rtol=1e-5)


def test_nan_rows_are_masked_and_replaced_by_the_prediction(linear):
    observations, actions, params = linear
    fill = jnp.array([0.3, -0.2])
    params = params._replace(net=jax.tree_util.tree_map(lambda x: x + 0.1, params.net))
    gappy = observations.at[0, 5].set(jnp.nan).at[1, 0].set(jnp.nan).at[1, 7, 1].set(jnp.nan)
    loss, grads = _loss(params, gappy, actions, fill)
    chex.assert_tree_all_finite((loss, grads))
    run = _passes(params, gappy, actions, fill)
    np.testing.assert_allclose(loss, _reference_loss(gappy, run.means, np.diagonal(params.chol_raw)), rtol=1e-5)
    # What the LSTM consumed: the prediction at a missing row, fill for a missing o_0, the data elsewhere.
    np.testing.assert_array_equal(run.observations[0, 5], run.means[0, 4])
    np.testing.assert_array_equal(run.observations[1, 7], run.means[1, 6])
    np.testing.assert_array_equal(run.observations[1, 0], fill)
    np.testing.assert_array_equal(run.observations[0, :5], observations[0, :5])
    # The missing rows change what follows them: the LSTM did not see the data there.
    clean = _passes(params, observations, actions, fill)
    assert not np.allclose(run.means[0, 5:], clean.means[0, 5:])
    np.testing.assert_array_equal(run.means[0, :5], clean.means[0, :5])


def test_carry_resets_at_each_episode(linear):
    observations, actions, params = linear
    fill = jnp.zeros(2)
    pair = observations[:2], actions[:2]
    swapped = observations[1::-1], actions[1::-1]
    forward = _passes(params, *pair, fill)
    backward = _passes(params, *swapped, fill)
    np.testing.assert_allclose(forward.means, backward.means[::-1], rtol=1e-6, atol=1e-7)
    alone = _passes(params, observations[1:2], actions[1:2], fill)
    np.testing.assert_allclose(forward.means[1], alone.means[0], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(_loss(params, *pair, fill)[0], _loss(params, *swapped, fill)[0], rtol=1e-6)
    # Each episode starts from the zero carry: the first carry depends on o_0 only.
    zero = models.recurrent_observation_fns(params)
    first = zero.update(zero.zero_carry, zero.no_action, observations[0, 0])
    np.testing.assert_allclose(forward.carries.hidden[0, 0], first.hidden, rtol=1e-6)


@pytest.mark.slow
def test_learns_a_linear_system_far_better_than_a_constant(linear):
    observations, actions, params = linear
    config = em.EMConfig(em_iterations=1, m_steps=300, hidden=(16,), learning_rate=1e-2)
    fill = jnp.zeros(2)
    opt = em.dynamics_optimizer(config)
    state = ror.RORState(params, opt.init(params), None, None, jnp.zeros((), jnp.int32))
    step = jax.jit(lambda s: ror.recurrent_regression_step(
        jax.random.key(0), s, observations, actions, jnp.zeros(actions.shape[:2]), config, fill, False
    ))
    state, info = step(state)
    assert np.isnan(float(info.elbo)) and float(info.accept_rate) == 1.0
    held_obs, held_actions = _linear_episodes(jax.random.key(5), 8, 20)
    means = _passes(state.model, held_obs, held_actions, fill).means
    mse = float(jnp.mean((means - held_obs[:, 1:]) ** 2))
    constant = float(jnp.mean(jnp.var(held_obs[:, 1:], axis=(0, 1))))
    # Seen: mse 1.7e-4 against 1.24 for the best constant (the LSTM learned the map).
    assert mse < 1e-3 * constant, (mse, constant)
    # The noise fit follows the residuals: the learned variance fell from 1e-2 toward the error.
    assert np.all(np.asarray(models.recurrent_observation_fns(state.model).noise_std) ** 2 < 1e-2)


@pytest.fixture(scope="module")
def pendulum():
    env = envs.make("pendulum", horizon=10)
    learner = make_learner(env, RTINY)
    data = random_rollouts(env, jax.random.key(0), 2)
    state, _ = jax.jit(learner.step)(jax.random.key(1), learner.init(jax.random.key(2)), data)
    return env, learner, state


def test_mdp_state_layout_and_ppo_runs_in_it(pendulum):
    env, learner, state = pendulum
    assert learner.policy_dim == 2 * CELL + env.obs_dim and not learner.estimates_state
    mdp = learner.mdp(state)
    x0 = mdp.init_fn(jax.random.key(0))
    x1 = mdp.step_fn(jax.random.key(1), x0, jnp.ones(env.action_dim))
    assert x0.shape == x1.shape == (learner.policy_dim,)
    assert mdp.reward_fn(x0, jnp.ones(env.action_dim), x1).shape == ()
    # The observation slot is the known reward's input (pendulum observes its state).
    np.testing.assert_allclose(
        mdp.reward_fn(x0, jnp.ones(1), x1), env.reward(x0[2 * CELL :], jnp.ones(1), x1[2 * CELL :]), rtol=1e-6
    )
    config = dataclasses.replace(RTINY.ppo, num_updates=1)
    policy = ppo.ppo_init(jax.random.key(3), config, learner.policy_dim, env.action_dim)
    policy, info = jax.jit(lambda k, p: ppo.ppo_train(k, p, learner.mdp(state), config))(jax.random.key(4), policy)
    chex.assert_tree_all_finite((policy, info.total_loss))


def test_online_filter_summary_is_the_mdp_state_along_the_real_history(pendulum):
    env, learner, state = pendulum
    fill = regression.observation_parts(env).init_mean
    ex = jax.jit(lambda k: run_policy(k, env, lambda k, x, t: -0.1 * x[-1:], learner.online_filter(state)))(
        jax.random.key(7)
    )
    assert ex.beliefs.shape == (env.horizon + 1, learner.policy_dim)
    np.testing.assert_allclose(ex.beliefs, ror.mdp_states(state.model, ex.observations, ex.actions, fill), atol=1e-5)
    np.testing.assert_array_equal(ex.beliefs[:, 2 * CELL :], ex.observations)
    carry, observation = ror.split_state(ex.beliefs[3], CELL)
    np.testing.assert_array_equal(ror.state_vector(carry, observation), ex.beliefs[3])
    # A missing observation: the belief consumes the model's prediction instead.
    f = learner.online_filter(state)
    belief = f.init(None, ex.observations[0])
    gap = f.step(None, belief, ex.actions[0], jnp.full(env.obs_dim, jnp.nan))
    predicted = models.recurrent_observation_fns(state.model).predict(belief.carry, belief.observation, ex.actions[0])
    np.testing.assert_allclose(gap.observation, predicted, rtol=1e-6)
    assert np.all(np.isfinite(f.summary(gap)))


@pytest.mark.slow
def test_vmapped_seeds_train_with_finite_returns(pendulum):
    env, _, _ = pendulum
    _, metrics = jax.jit(jax.vmap(make_train(env, RTINY)))(jax.random.split(jax.random.key(3), 2))
    assert metrics.eval_return.shape == (2, RTINY.num_outer_steps)
    assert np.all(np.isfinite(metrics.eval_return)) and np.all(np.isfinite(metrics.ppo_return))
    assert not np.allclose(metrics.eval_return[0], metrics.eval_return[1])
    assert np.all(np.isnan(metrics.model_error)) and np.all(np.isnan(metrics.estimation_error))
    assert np.all(np.isnan(metrics.elbo))  # no posterior, no ELBO


@pytest.mark.slow
def test_train_state_checkpoints(tmp_path, pendulum):
    env, _, _ = pendulum
    trainer = make_trainer(env, RTINY)
    state = trainer.init(jax.random.key(0))
    assert isinstance(state.model, ror.RORState)
    checkpoint.save(tmp_path, 0, state)
    restored = checkpoint.restore(tmp_path, trainer.init(jax.random.key(1)))
    chex.assert_trees_all_equal(state, restored)  # PRNG keys compared by their raw data


@pytest.mark.slow
@pytest.mark.parametrize("method", ["or", "ror"])
def test_landmark_observations_are_encoded_for_both_baselines(method):
    env = envs.make("landmark_nav", horizon=5)
    learner = make_learner(env, dataclasses.replace(TINY, method=method))
    features = env.encoded_obs_dim
    assert learner.policy_dim == (features if method == "or" else 2 * CELL + features)
    ppo_config = dataclasses.replace(TINY.ppo, num_updates=1)

    @jax.jit
    def run(key):
        key_data, key_init, key_step, key_mdp, key_run = jax.random.split(key, 5)
        data = random_rollouts(env, key_data, 2)
        state, _ = learner.step(key_step, learner.init(key_init), data)
        mdp = learner.mdp(state)
        x0 = mdp.init_fn(key_mdp)
        x1 = mdp.step_fn(key_mdp, x0, jnp.zeros(env.action_dim))
        ex = run_policy(key_run, env, lambda k, x, t: jnp.zeros(3), learner.online_filter(state))
        # PPO in the learned model on the encoded inputs (what the training loop does next).
        policy = ppo.ppo_init(key_init, ppo_config, learner.policy_dim, env.action_dim)
        _, info = ppo.ppo_train(key_mdp, policy, mdp, ppo_config)
        return state, x1, mdp.reward_fn(x0, jnp.zeros(3), x1), ex, info

    state, x1, reward, ex, info = run(jax.random.key(0))
    chex.assert_tree_all_finite(info.total_loss)
    assert not np.all(np.isfinite(ex.observations))  # the raw observations have NaN padding
    assert x1.shape == (learner.policy_dim,) and np.isfinite(reward)
    assert ex.beliefs.shape == (env.horizon + 1, learner.policy_dim) and np.all(np.isfinite(ex.beliefs))
    encoded = jax.vmap(env.encode_observation)(ex.observations)
    np.testing.assert_allclose(ex.beliefs[:, -features:], encoded, rtol=1e-6)
    chex.assert_tree_all_finite(state)


# ---------------------------------------------------------------------------
# Where history matters: occluded cart-pole observes positions only.

_WARMUP, _AHEAD = 10, 10


def _ror_open_loop(params, observations, actions, fill):
    """ROR's predicted means of ``o_{k+1..k+10}`` after consuming ``o_0..o_k`` (its own means fed back)."""
    fns = models.recurrent_observation_fns(params)
    run = models.recurrent_pass(params, observations[: _WARMUP + 1], actions[:_WARMUP], fill)
    carry = jax.tree_util.tree_map(lambda x: x[-1], run.carries)

    def _step(c, action):
        """One open-loop prediction."""
        carry, observation = c
        mean = fns.predict(carry, observation, action)
        return (fns.update(carry, action, mean), mean), mean

    _, means = jax.lax.scan(_step, (carry, observations[_WARMUP]), actions[_WARMUP : _WARMUP + _AHEAD])
    return means


def _or_open_loop(dynamics, observations, actions):
    """OR's predicted ``o_{k+1..k+10}`` from ``o_k`` alone (its mean map iterated)."""
    f = models.transition_fn(dynamics)

    def _step(observation, action):
        """One open-loop prediction."""
        nxt = f(observation, action)
        return nxt, nxt

    _, means = jax.lax.scan(_step, observations[_WARMUP], actions[_WARMUP : _WARMUP + _AHEAD])
    return means


@pytest.mark.slow
def test_ror_predicts_occluded_cartpole_further_ahead_than_or():
    env = envs.make("occluded_cartpole", horizon=30)
    data = random_rollouts(env, jax.random.key(0), 64)
    held_out = random_rollouts(env, jax.random.key(1), 64)
    target = held_out.observations[:, _WARMUP + 1 : _WARMUP + _AHEAD + 1]
    fill = regression.observation_parts(env).init_mean
    errors = {}
    for method in ("or", "ror"):
        learner = make_learner(env, TrainConfig(method=method))  # the default settings of both

        def fit(key, learner=learner):
            def _model_step(state, k):
                """One model-learning step on 16 of the 64 trajectories."""
                index = jax.random.choice(k, 64, (16,), replace=False)
                batch = jax.tree_util.tree_map(lambda x: x[index], data)
                return learner.step(jax.random.fold_in(k, 1), state, batch)[0], None

            return jax.lax.scan(_model_step, learner.init(key), jax.random.split(key, 30))[0]

        state = optimized_jit(fit)(jax.random.key(2))  # execution-bound: 30 s at XLA's quick level, 16 s here
        if method == "ror":
            means = jax.vmap(lambda o, a: _ror_open_loop(state.model, o, a, fill))(
                held_out.observations, held_out.actions
            )
        else:
            means = jax.vmap(lambda o, a: _or_open_loop(state.dynamics, o, a))(held_out.observations, held_out.actions)
        errors[method] = np.asarray(jnp.mean((means - target) ** 2, axis=(0, 2)))
    # Seen (mean squared error over steps 1..10 ahead): OR 0.027 (8.5e-4 one step ahead, 0.062 ten
    # ahead), ROR 0.0022 (3.0e-4, 0.0067): OR has no velocities, ROR infers them from the history.
    assert errors["ror"].mean() < 0.3 * errors["or"].mean(), errors
    assert errors["ror"][-1] < errors["or"][-1], errors
