"""EM on a user's parametric transition (``em.em_init_parametric``): checks and wiring.

That the same EM recovers a physical model's constants is shown by the
guide ``docs/guides/parametric.md``: a pendulum's length and damping from
32 episodes of angle readings. Its EK-EMBRL example asserts both within 5%
and runs in the full suite (``tests/test_docs_examples.py``); its P-EMBRL
block (200 steps, about two minutes) is shown, not run.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from embrl_jax import em, models


def _linear(params, state, action):
    return params["a"] * state + params["b"] * action[0]


def test_parametric_dynamics_use_the_given_function_and_parameters():
    params = {"a": jnp.float32(0.9), "b": jnp.float32(0.5)}
    dyn = models.parametric_dynamics(params, _linear, 2, init_noise=0.04)
    f = models.transition_fn(dyn)
    np.testing.assert_allclose(f(jnp.ones(2), jnp.ones(1)), [1.4, 1.4], rtol=1e-6)
    np.testing.assert_allclose(models.noise_cov(dyn), 0.04 * np.eye(2), rtol=1e-6)
    assert jax.tree.leaves(dyn.net) == jax.tree.leaves(params)  # the parameters are the leaves EM moves


def test_bad_parametric_models_are_refused_by_name():
    env = envs.make("pendulum")
    config = em.EMConfig()
    with pytest.raises(ValueError, match="must return shape \\(2,\\)"):
        em.em_init_parametric(jax.random.key(0), {"a": jnp.ones(())}, lambda p, s, a: s[:1], env, config)
    with pytest.raises(ValueError, match="float arrays"):
        models.parametric_dynamics({"a": jnp.ones((), jnp.int32)}, _linear, 2)
    with pytest.raises(ValueError, match="mean_fn must be callable"):
        models.parametric_dynamics({"a": jnp.ones(())}, "not a function", 2)


def test_rewards_may_be_left_out_only_where_the_reward_is_known():
    env = envs.make("lidar_nav")  # a learned reward
    config = em.EMConfig(estimator="ekf")
    state = em.em_init(jax.random.key(0), env, config)
    batch = em.Batch(jnp.zeros((1, 3, env.obs_dim)), jnp.zeros((1, 2, env.action_dim)))
    with pytest.raises(ValueError, match="batch.rewards is None"):
        em.model_learning_step(jax.random.key(1), state, batch, env, config)
