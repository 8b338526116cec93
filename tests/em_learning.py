"""Shared pieces of the EM-on-task tests: random-action datasets and a jitted scan of model-learning steps."""

import jax

from embrl_jax import em
from embrl_jax.rollout import rollout
from tests.compiling import optimized_jit


def random_policy(key, obs, t):
    del obs, t
    return jax.random.uniform(key, (1,), minval=-1.0, maxval=1.0)


def dataset(env, num, seed):
    return jax.jit(jax.vmap(lambda k: rollout(k, env, random_policy)))(jax.random.split(jax.random.key(seed), num))


def learn(method, env, data, config, steps, batch_size=16):
    """``steps`` model-learning steps on random batches of ``data``, one jitted scan."""
    num = data.actions.shape[0]
    state_dim = env.obs_dim if method == "or" else env.state_dim

    def _step(state, key):
        """One model-learning step on a random batch."""
        key_batch, key_step = jax.random.split(key)
        idx = jax.random.choice(key_batch, num, (batch_size,), replace=False)
        if method == "tsr":
            return em.regression_step(key_step, state, data.states[idx], data.actions[idx], data.rewards[idx], config, False)
        if method == "or":
            return em.regression_step(
                key_step, state, data.observations[idx], data.actions[idx], data.rewards[idx], config, False
            )
        batch = em.Batch(data.observations[idx], data.actions[idx], data.rewards[idx])
        return em.model_learning_step(key_step, state, batch, env, config)

    @optimized_jit
    def run(key):
        key_init, key_steps = jax.random.split(key)
        state = em.em_init(key_init, env, config, state_dim=state_dim)
        return jax.lax.scan(_step, state, jax.random.split(key_steps, steps))

    return run(jax.random.key(1))
