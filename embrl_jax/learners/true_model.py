"""The true-model learner: no learning, the policy trains in and filters with ``env.true_ssm()``.

An upper reference for experiments (what the policy optimizer and the
execution filter reach when the model is exact), and the smallest example of
a ``ModelLearner``: its model state is empty.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from embrl_jax import ppo
from embrl_jax.filters import online
from embrl_jax.learners import base
from embrl_jax.ssm import GaussianSSM
from embrl_jax.task import TaskTrajectory


def _one_step_error(ssm: GaussianSSM, data: TaskTrajectory) -> jax.Array:
    """The true mean map's one-step squared error on ``data``'s states (its transition noise)."""
    pred = jax.vmap(jax.vmap(ssm.transition_fn))(data.states[:, :-1], data.actions)
    return jnp.mean((pred - data.states[:, 1:]) ** 2)


def learner(env, execution: Callable[[GaussianSSM], online.OnlineFilter]) -> base.ModelLearner:
    """The true model as a ``ModelLearner`` (requires ``env.reward_known``: there is nothing to learn a reward with)."""
    if not env.reward_known:
        raise ValueError("method 'true-model' needs a task whose reward is known (reward_known=True)")
    ssm = env.true_ssm()

    def step(key: jax.Array, state, batch: TaskTrajectory):
        del key, batch
        one = jnp.ones((), jnp.result_type(float))
        return state, base.LearnInfo(elbo=jnp.zeros_like(one), accept_rate=one)

    return base.ModelLearner(
        init=lambda key: (),
        step=step,
        reward=lambda state: env.reward,
        mdp=lambda state: ppo.mdp_from_ssm(ssm, env.reward, int(env.horizon), env.action_low, env.action_high),
        online_filter=lambda state: execution(ssm),
        model_error=lambda state, data: _one_step_error(ssm, data),
        policy_dim=int(env.state_dim),
        estimates_state=True,
    )
