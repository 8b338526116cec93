"""EMBRL learners (paper §V): gated EM on the observations, the policy through a filter on the learned model.

P-EMBRL's E-step is a bootstrap particle filter and smoother and its policy
runs through an online particle filter; EK-EMBRL's are an EKF/RTS smoother and
an online EKF. Both filter with the decoupled, inflated noise ``Q_hat``
(§V-A) on the true system and train the policy in ``f_phi, Q_phi``.
"""

from __future__ import annotations

from typing import Callable

import jax

from embrl_jax import em
from embrl_jax.filters import online
from embrl_jax.learners import base
from embrl_jax.ssm import GaussianSSM
from embrl_jax.task import TaskTrajectory


HELDOUT_SEED = 0  # the held-out score's particle filters draw with key(HELDOUT_SEED) at every step


def learner(
    env,
    em_config: em.EMConfig,
    execution: Callable[[GaussianSSM], online.OnlineFilter],
    prior_ssm: GaussianSSM | None = None,
) -> base.ModelLearner:
    """An EMBRL ``ModelLearner``.

    Args:
      env: the task (its known parts: ``observation_fn``, ``observation_cov``,
        ``init_mean``, ``init_cov``, ``reward_known``, optionally
        ``observation_log_prob``).
      em_config: model-learning settings; its ``estimator`` picks the E-step.
      execution: ``ssm -> OnlineFilter``, the filter the policy runs through.
      prior_ssm: a prior model (§V-F): its transition function replaces the
        learned one in the first E-step of each batch during the first
        ``em_config.prior_steps`` model-learning steps (EK-EMBRL-1/2).

    Returns:
      ``ModelLearner`` over ``em.EMState``.
    """

    def step(key: jax.Array, state: em.EMState, batch: TaskTrajectory):
        data = em.Batch(batch.observations, batch.actions, batch.rewards, batch.transition_mask)
        state, info = em.model_learning_step(key, state, data, env, em_config, prior_ssm=prior_ssm)
        return state, base.info_from_em(info)

    def heldout_score(state: em.EMState, data: TaskTrajectory) -> jax.Array:
        """Mean filter log-likelihood of the held-out observations (common random numbers: a fixed key)."""
        batch = em.Batch(data.observations, data.actions, data.rewards, data.transition_mask)
        values = em.batch_log_likelihood(jax.random.key(HELDOUT_SEED), state.dynamics, batch, env, em_config)
        return base.finite_mean(values)

    return base.state_space_learner(env, em_config, execution, step, heldout_score)
