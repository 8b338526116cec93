"""The world model learns fully observed pendulum dynamics and rewards."""

import jax
import pytest
import jax.numpy as jnp
import numpy as np
import optax

import envs
from embrl_jax.dreamer import DreamerConfig, agent, dreamer_optimizer, networks

# A small world model (our choice, sized for a 2-dim state) with a rate for few steps.
_CONFIG = DreamerConfig(
    deter=64,
    hidden=32,
    stoch=8,
    classes=8,
    blocks=2,
    units=64,
    encoder_layers=1,
    decoder_layers=1,
    batch_size=16,
    learning_rate=1e-3,
    warmup=0,
)
_STEPS = 300
_CONTEXT, _OPEN_LOOP = 6, 10

pytestmark = pytest.mark.slow  # the full suite runs it; the fast tier (-m 'not slow') does not


def _random_episodes(key, env, num_episodes):
    """Episodes under i.i.d. uniform actions, as ``Steps`` ``(E, T+1)``."""

    def _episode(key):
        key_init, key_obs, key_act, key_steps = jax.random.split(key, 4)
        state0 = env.init(key_init)
        obs0 = env.observe(key_obs, state0)
        actions = jax.random.uniform(key_act, (env.horizon, 1), minval=-1.0, maxval=1.0)

        def _step(state, inputs):
            action, key_t = inputs
            key_trans, key_observe = jax.random.split(key_t)
            nxt = env.transition(key_trans, state, action)
            return nxt, (env.observe(key_observe, nxt), env.reward(state, action, nxt))

        _, (obs, rewards) = jax.lax.scan(_step, state0, (actions, jax.random.split(key_steps, env.horizon)))
        return jnp.concatenate([obs0[None], obs]), actions, rewards

    obs, actions, rewards = jax.vmap(_episode)(jax.random.split(key, num_episodes))
    return agent.steps_from_episodes(obs, actions, rewards)


def test_world_model_loss_falls_and_open_loop_rewards_beat_a_constant():
    # Fully observed: the observation is the state up to 1e-3 rad of noise.
    env = envs.make("pendulum", horizon=20, obs_noise=1e-6)
    train = _random_episodes(jax.random.PRNGKey(1), env, 64)
    test = _random_episodes(jax.random.PRNGKey(2), env, 32)
    optimizer = dreamer_optimizer(_CONFIG.learning_rate, warmup=0)

    def _fit(key):
        key_init, key_steps = jax.random.split(key)
        params = networks.init_params(key_init, _CONFIG, env.obs_dim, env.action_dim)

        def _step(carry, key_t):
            params, opt_state = carry
            key_batch, key_loss = jax.random.split(key_t)
            index = jax.random.choice(key_batch, 64, (_CONFIG.batch_size,), replace=False)
            batch = jax.tree.map(lambda x: x[index], train)
            grads, (_, info) = jax.grad(agent.world_model_loss, has_aux=True)(params, key_loss, batch, _CONFIG)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), info.world_model_loss

        (params, _), losses = jax.lax.scan(_step, (params, optimizer.init(params)), jax.random.split(key_steps, _STEPS))
        sequences = jax.tree.map(lambda x: x[:, : _CONTEXT + _OPEN_LOOP], test)
        predicted = agent.open_loop_rewards(jax.random.PRNGKey(3), params, sequences, _CONTEXT, _CONFIG)
        return losses, predicted, sequences.reward[:, _CONTEXT:]

    losses, predicted, truth = jax.jit(_fit)(jax.random.PRNGKey(0))
    losses = np.asarray(losses)
    assert np.all(np.isfinite(losses))
    # The loss falls from about 9.4 to about 2.2 (its floor is the 1.1 nats of the clipped KL terms).
    assert losses[-20:].mean() < 0.3 * losses[:5].mean(), losses[[0, -1]]
    # Open-loop rewards 10 steps past the context beat the best constant (the
    # test rewards' own mean) by far: measured 0.02 against 0.15.
    model_mse = float(np.mean((np.asarray(predicted) - np.asarray(truth)) ** 2))
    constant_mse = float(np.var(np.asarray(truth)))
    assert model_mse < 0.5 * constant_mse, (model_mse, constant_mse)
