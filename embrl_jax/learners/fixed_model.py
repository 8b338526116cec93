"""Fixed-model learners: no learning; the policy trains in and filters with a given ``GaussianSSM``.

With ``env.true_ssm()`` (method ``true-model``) this is an upper reference for
experiments: what the policy optimizer and the execution filter reach when the
model is exact. With a task's misspecified ``prior_ssm(k)`` it is the paper's
PO-k baseline (Fig. 1f: "learn a policy directly in the MDP defined by
f~_k", executed with an EKF on the same model). It is also the smallest
example of a ``ModelLearner``: its model state is empty.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from embrl_jax import metrics
from embrl_jax.filters import online
from embrl_jax.learners import base
from embrl_jax.mdp import mdp_from_ssm
from embrl_jax.ssm import GaussianSSM
from embrl_jax.task import TaskTrajectory, state_terminal


def _one_step_error(ssm: GaussianSSM, data: TaskTrajectory) -> jax.Array:
    """The fixed mean map's one-step squared error on ``data``'s states (for the true model: its transition noise)."""
    pred = jax.vmap(jax.vmap(ssm.transition_fn))(data.states[:, :-1], data.actions)
    return metrics.transition_error(pred, data.states[:, 1:], data.transition_mask)


def learner(env, ssm: GaussianSSM, execution: Callable[[GaussianSSM], online.OnlineFilter]) -> base.ModelLearner:
    """``ssm`` as a ``ModelLearner`` that never learns.

    Args:
      env: the task; its reward must be known (there is nothing to learn a
        reward model with).
      ssm: the model the policy trains in and its filter runs on.
      execution: ``ssm -> OnlineFilter``.

    Raises:
      ValueError: when the task's reward is not known.
    """
    if not env.reward_known:
        raise ValueError("a fixed-model method (true-model, po-1, po-2) needs a task whose reward is known")

    def step(key: jax.Array, state, batch: TaskTrajectory):
        del key, batch
        one = jnp.ones((), jnp.result_type(float))
        return state, base.no_faults(jnp.zeros_like(one), one)

    return base.ModelLearner(
        init=lambda key: (),
        step=step,
        reward=lambda state: env.reward,
        mdp=lambda state: mdp_from_ssm(ssm, env.reward, int(env.horizon), env.action_low, env.action_high,
                                       state_terminal(env)),
        online_filter=lambda state: execution(ssm),
        model_error=lambda state, data: _one_step_error(ssm, data),
        policy_dim=int(env.state_dim),
        estimates_state=True,
        policy_angle_dims=tuple(getattr(env, "angle_dims", ())),
    )
