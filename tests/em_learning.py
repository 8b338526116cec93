"""Shared pieces of the EM-on-task tests: random-action datasets and a jitted scan of model-learning steps."""

import functools

import jax

from embrl_jax import em
from embrl_jax.learners import regression
from embrl_jax.rollout import rollout
from tests.compiling import optimized_jit


def random_policy(key, obs, t):
    del obs, t
    return jax.random.uniform(key, (1,), minval=-1.0, maxval=1.0)


def dataset(env, num, seed):
    return jax.jit(jax.vmap(lambda k: rollout(k, env, random_policy)))(jax.random.split(jax.random.key(seed), num))


def learn(method, env, data, config, steps, batch_size=16):
    """``steps`` model-learning steps on random batches of ``data``, one jitted scan.

    ``method``: ``"tsr"`` (regression on the states), ``"or"`` (regression on
    the observations) or anything else (EM with ``config``'s estimator). The
    data are arguments of the jitted scan, not constants in it, so that TSR and
    OR on a task whose observations have the states' shape (pendulum,
    diff_drive) run one compiled program.
    """
    state_dim = env.obs_dim if method == "or" else env.state_dim
    inputs = data.states if method == "tsr" else data.observations
    return _run(jax.random.key(1), inputs, data.actions, data.rewards,
                method in ("tsr", "or"), env, config, steps, batch_size, state_dim)


@functools.partial(optimized_jit, static_argnums=(4, 5, 6, 7, 8, 9))
def _run(key, inputs, actions, rewards, regress, env, config, steps, batch_size, state_dim):
    num = actions.shape[0]

    def _step(state, key):
        """One model-learning step on a random batch."""
        key_batch, key_step = jax.random.split(key)
        idx = jax.random.choice(key_batch, num, (batch_size,), replace=False)
        if regress:
            return regression.regression_step(key_step, state, inputs[idx], actions[idx], rewards[idx], config, False)
        return em.model_learning_step(key_step, state, em.Batch(inputs[idx], actions[idx], rewards[idx]), env, config)

    key_init, key_steps = jax.random.split(key)
    state = em.em_init(key_init, env, config, state_dim=state_dim)
    return jax.lax.scan(_step, state, jax.random.split(key_steps, steps))
