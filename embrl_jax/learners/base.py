"""What every method provides to the training loop: a ``ModelLearner``.

A method of the paper (P-EMBRL, EK-EMBRL, TSR, OR, ...) differs from another
only in how it learns a model from the replay buffer, which MDP its policy is
optimized in, and which online filter that policy runs through on the true
system. A ``ModelLearner`` holds those as pure functions (the optax /
blackjax pattern: a NamedTuple of functions, built once), and
``embrl_jax.train`` runs the same Algorithm 1 for every learner. A learner's
model state is any pytree of arrays (it is checkpointed with the rest of the
``TrainState``).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from embrl_jax import em, metrics, models
from embrl_jax.filters import online
from embrl_jax.mdp import ModelMDP, mdp_from_ssm
from embrl_jax.ssm import GaussianSSM
from embrl_jax.task import TaskTrajectory, state_terminal

ModelState = Any  # a pytree of arrays
RewardFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]  # x (X,), a (A,), x' (X,) -> ()


class LearnInfo(NamedTuple):
    """Diagnostics of one model-learning step (scalars)."""

    elbo: jax.Array  # batch-mean ELBO after the step (0 for methods without one)
    accept_rate: jax.Array  # accepted / attempted (gated or finite-guarded) updates (1 for methods without updates)
    num_dropped: jax.Array  # () int32 trajectories of the batch left out as non-finite (em.EMInfo.num_dropped)
    num_gated: jax.Array  # () int32 observations the E-step's outlier gate treated as missing (0 without a filter)
    # () fraction of batch trajectories whose M-steps used the smoothed posterior, not the filtered one
    # (em.EMInfo.smoothed_fraction; 0 for the regression learners, NaN for learners without an E-step)
    smoothed_fraction: jax.Array = np.float32(np.nan)
    noise_variance: jax.Array = np.float32(np.nan)  # () mean diagonal of the learned Q_phi after the step (NaN: none)


def finite_mean(values: jax.Array) -> jax.Array:
    """Mean of the finite entries of ``values`` (a held-out score); ``-inf`` when none is, so it never wins."""
    finite = jnp.isfinite(values)
    total = jnp.sum(jnp.where(finite, values, jnp.zeros_like(values)))
    return jnp.where(jnp.any(finite), total / jnp.maximum(jnp.sum(finite), 1).astype(values.dtype), -jnp.inf)


def no_faults(elbo: jax.Array, accept_rate: jax.Array) -> LearnInfo:
    """A ``LearnInfo`` of a step that drops no trajectory and gates no observation."""
    zero = jnp.zeros((), jnp.int32)
    return LearnInfo(elbo=elbo, accept_rate=accept_rate, num_dropped=zero, num_gated=zero)


class ModelLearner(NamedTuple):
    """A method's model learning and policy interface, as pure functions (holds callables).

    ``X`` is the size of the policy's input ``policy_dim`` (the state
    dimension for state-space learners, the observation size for OR).
    """

    init: Callable[[jax.Array], ModelState]  # key -> model state
    step: Callable[[jax.Array, ModelState, TaskTrajectory], tuple[ModelState, LearnInfo]]  # one step on (B, ...) data
    reward: Callable[[ModelState], RewardFn]  # the reward the policy optimizes, in the model's space
    mdp: Callable[[ModelState], ModelMDP]  # the MDP PPO trains the policy in
    online_filter: Callable[[ModelState], online.OnlineFilter]  # what the policy runs through on the true system
    model_error: Callable[[ModelState, TaskTrajectory], jax.Array]  # one-step error on true states (NaN: n/a)
    policy_dim: int  # X
    estimates_state: bool  # whether the filter's summary estimates the true state (estimation error is defined)
    # the coordinates of the policy's input that are angles (the networks embed them under PPOConfig.angle_features)
    policy_angle_dims: tuple[int, ...] = ()
    # () the model's mean log-likelihood per trajectory of held-out data (higher is better), what early
    # stopping compares (embrl_jax.offline's holdout); None where a learner does not define one
    heldout_score: Callable[[ModelState, TaskTrajectory], jax.Array] | None = None


def info_from_em(info: em.EMInfo) -> LearnInfo:
    """The loop's diagnostics from an ``EMInfo``."""
    return LearnInfo(
        elbo=info.elbo_after,
        accept_rate=info.accept_rate,
        num_dropped=info.num_dropped,
        num_gated=info.num_gated,
        smoothed_fraction=info.smoothed_fraction,
        noise_variance=jnp.mean(info.q_diag),
    )


def gaussian_mdp(
    env, known, reward: Callable[[ModelState], RewardFn], terminal: Callable[[jax.Array], jax.Array] | None = None
) -> Callable[[em.EMState], ModelMDP]:
    """The MDP of a learned ``f_phi, Q_phi`` with the known parts ``known`` (Algorithm 1, line 16).

    ``terminal`` ends its episodes early (``None``: at the horizon only).
    """
    horizon = int(env.horizon)

    def mdp(state: em.EMState) -> ModelMDP:
        ssm = models.dynamics_ssm(state.dynamics, known)
        return mdp_from_ssm(ssm, reward(state), horizon, env.action_low, env.action_high, terminal)

    return mdp


def state_reward(known: RewardFn | None) -> Callable[[em.EMState], RewardFn]:
    """The known reward ``known``, or (``None``) the reward model the learner fits."""

    def reward(state: em.EMState) -> RewardFn:
        return models.reward_fn(state.reward) if known is None else known

    return reward


def task_reward(env) -> RewardFn | None:
    """The task's reward on states where the learner may use it, else ``None`` (learned)."""
    return env.reward if env.reward_known else None


def filtered(
    env, em_config: em.EMConfig, execution: Callable[[GaussianSSM], online.OnlineFilter]
) -> Callable[[em.EMState], online.OnlineFilter]:
    """The online filter ``execution`` on the learned model with the E-step's inflated noise ``Q_hat`` (§V-A)."""

    def online_filter(state: em.EMState) -> online.OnlineFilter:
        noise = em.filter_noise(state.dynamics, em_config, state.step)
        return execution(models.dynamics_ssm(state.dynamics, env, noise=noise))

    return online_filter


def state_space_learner(
    env,
    em_config: em.EMConfig,
    execution: Callable[[GaussianSSM], online.OnlineFilter],
    step: Callable[[jax.Array, em.EMState, TaskTrajectory], tuple[em.EMState, LearnInfo]],
    heldout_score: Callable[[em.EMState, TaskTrajectory], jax.Array] | None = None,
) -> ModelLearner:
    """A learner of ``f_phi, Q_phi`` in the task's state space (EMBRL, TSR): everything but its ``step``.

    The policy trains in the learned MDP with the task's reward (or a learned
    one where the task's is not known) and runs through ``execution`` on the
    learned model with ``Q_hat``; ``heldout_score`` is the learner's
    ``ModelLearner.heldout_score``.
    """
    reward = state_reward(task_reward(env))
    return ModelLearner(
        init=lambda key: em.em_init(key, env, em_config),
        step=step,
        reward=reward,
        mdp=gaussian_mdp(env, env, reward, state_terminal(env)),
        online_filter=filtered(env, em_config, execution),
        model_error=state_model_error,
        policy_dim=int(env.state_dim),
        estimates_state=True,
        policy_angle_dims=tuple(getattr(env, "angle_dims", ())),
        heldout_score=heldout_score,
    )


def state_model_error(state: em.EMState, data: TaskTrajectory) -> jax.Array:
    """One-step squared error of the learned mean map on the true states of ``data`` ``(B, ...)``."""
    return metrics.one_step_error(state.dynamics, data.states, data.actions, transition_mask=data.transition_mask)


def no_model_error(state: ModelState, data: TaskTrajectory) -> jax.Array:
    """NaN: the model does not live in the state space."""
    del state
    return jnp.asarray(jnp.nan, data.rewards.dtype)
