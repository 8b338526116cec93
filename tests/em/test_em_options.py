"""EMConfig options: known transition noise, the gate_smoothing_steps switch-over, the learned reward."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from embrl_jax import em, models
from embrl_jax.filters.kalman import extended_kalman_smoother
from embrl_jax.learners import regression
from tests.linear_task import LINEAR, linear_data, linear_env

_, BATCH = linear_data(12, 6, 15)

pytestmark = pytest.mark.slow  # the full suite runs it; the fast tier (-m 'not slow') does not


def _known_env():
    env = linear_env(LINEAR)
    env.transition_cov = jnp.asarray([[0.01, 0.004], [0.004, 0.02]], jnp.float32)  # not the initial 0.01 I
    return env


_KNOWN = em.EMConfig(estimator="ekf", em_iterations=2, m_steps=3, known_noise=True, noise_offset=0.05, hidden=(8, 8))


def test_known_noise_stays_fixed_while_the_network_learns():
    env = _known_env()
    state = em.em_init(jax.random.key(0), env, _KNOWN)

    @jax.jit
    def learn(state):
        def _step(state, key):
            """One model-learning step."""
            return em.model_learning_step(key, state, BATCH, env, _KNOWN)

        return jax.lax.scan(_step, state, jax.random.split(jax.random.key(1), 3))

    new_state, infos = learn(state)
    true_cov = np.asarray(env.transition_cov)
    np.testing.assert_allclose(models.noise_cov(state.dynamics), true_cov, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(new_state.dynamics.chol_raw, state.dynamics.chol_raw)
    np.testing.assert_allclose(np.asarray(infos.q_diag), np.broadcast_to(np.diag(true_cov), (3, 2)), rtol=1e-6)
    moved = jax.tree.map(lambda a, b: float(np.max(np.abs(a - b))), new_state.dynamics.net, state.dynamics.net)
    moved = jax.tree.leaves(moved)
    assert min(moved) > 1e-4, "every layer of the network is still learned"
    assert np.all(np.asarray(infos.accept_rate) > 0.0)
    # The E-step's inflated noise is built from the known one, with the offset's decay.
    q_hat = em.filter_noise(new_state.dynamics, _KNOWN, new_state.step)
    np.testing.assert_allclose(q_hat, true_cov + 0.05 * 0.9**3 * np.eye(2), rtol=1e-6)


def test_known_noise_is_fixed_in_regression_too_and_needs_the_task_noise():
    env = _known_env()
    state = em.em_init(jax.random.key(0), env, _KNOWN)
    states, _ = linear_data(12, 6, 15)
    inputs = jnp.asarray(states, jnp.float32)
    step = jax.jit(lambda s: regression.regression_step(jax.random.key(1), s, inputs, BATCH.actions, BATCH.rewards, _KNOWN, False))
    new_state, _ = step(state)
    np.testing.assert_array_equal(new_state.dynamics.chol_raw, state.dynamics.chol_raw)
    assert not np.allclose(jax.tree.leaves(new_state.dynamics.net)[0], jax.tree.leaves(state.dynamics.net)[0])
    with pytest.raises(ValueError, match="EMConfig.known_noise needs a task with transition_cov"):
        em.em_init(jax.random.key(0), linear_env(LINEAR), _KNOWN)
    with pytest.raises(ValueError, match="EMConfig.known_noise"):
        em.em_init(jax.random.key(0), env, _KNOWN, state_dim=3)
    with pytest.raises(ValueError, match="EMConfig.known_noise must be a bool"):
        em.EMConfig(known_noise=1)
    with pytest.raises(ValueError, match="EMConfig.entropy_estimator must be one of"):
        em.EMConfig(entropy_estimator="joint")


# The paper's plug-in entropy favours the filter (its marginals are wider than the
# smoother's), so while selecting the gate picks the filter on most trajectories.
_SWITCH = em.EMConfig(
    num_particles=64, num_smoothed=8, entropy_estimator="marginal", em_iterations=1, m_steps=1, gate_smoothing_steps=2,
    hidden=(8, 8),
)  # fmt: skip


def test_gate_smoothing_steps_switches_to_the_smoother():
    env = linear_env(LINEAR)
    state = em.em_init(jax.random.key(2), env, _SWITCH)

    @jax.jit
    def fraction(step):
        _, info = em.model_learning_step(jax.random.key(3), state._replace(step=step), BATCH, env, _SWITCH)
        return info.smoothed_fraction

    assert float(fraction(jnp.int32(1))) < 1.0
    assert float(fraction(jnp.int32(2))) == 1.0
    assert float(fraction(jnp.int32(50))) == 1.0


def test_fit_reward_learns_a_reward_of_states():
    rng = np.random.default_rng(0)
    states = jnp.asarray(rng.normal(size=(16, 11, 2)), jnp.float32)
    actions = jnp.asarray(rng.uniform(-1, 1, size=(16, 10, 1)), jnp.float32)
    rewards = jnp.cos(states[:, 1:, 0]) - 0.1 * actions[..., 0] ** 2
    config = em.EMConfig(reward_steps=300, hidden=(32, 32))
    params = models.init_reward(jax.random.key(0), 2, 1, config.hidden)
    opt_state = optax.adam(config.reward_learning_rate).init(params)
    _, _, mse = jax.jit(lambda p, o: em.fit_reward(None, p, o, states, actions, rewards, config))(params, opt_state)
    assert float(mse) < 0.05 * float(jnp.var(rewards)), (mse, jnp.var(rewards))


def test_learned_reward_is_fit_on_the_posterior_means():
    env = types.SimpleNamespace(**{**vars(linear_env(LINEAR)), "reward_known": False})
    config = em.EMConfig(
        estimator="ekf", em_iterations=1, m_steps=2, gate_smoothing=False, reward_steps=5, hidden=(8, 8)
    )
    rewards = jnp.sum(BATCH.observations[:, 1:] ** 2, axis=-1)
    batch = BATCH._replace(rewards=rewards)
    state = em.em_init(jax.random.key(4), env, config)

    @jax.jit
    def both(state):
        new_state, info = em.model_learning_step(jax.random.key(5), state, batch, env, config)
        # The only E-step ran before any update: the EKS under Q_hat of the initial model.
        noise = em.filter_noise(state.dynamics, config, state.step)
        ssm = models.dynamics_ssm(state.dynamics, env, noise=noise)
        means = jax.vmap(lambda o, a: extended_kalman_smoother(ssm, o, a).means)(batch.observations, batch.actions)
        want = em.fit_reward(None, state.reward, state.reward_opt_state, means, batch.actions, rewards, config)
        return new_state, info, want

    new_state, info, (want_params, _, want_loss) = both(state)
    for got, want in zip(jax.tree.leaves(new_state.reward), jax.tree.leaves(want_params)):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(float(info.reward_loss), float(want_loss), rtol=1e-5)
    assert float(info.reward_loss) > 0.0
    assert not np.allclose(jax.tree.leaves(new_state.reward)[0], jax.tree.leaves(state.reward)[0])


def test_entropy_estimator_is_a_config_choice():
    assert em.EMConfig().entropy_estimator == "markov"
    assert dataclasses.replace(em.EMConfig(), entropy_estimator="marginal").entropy_estimator == "marginal"
