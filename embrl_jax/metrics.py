"""What every method reports per outer step: ``Metrics`` (also ``embrl_jax.train.Metrics``).

Its own module so that loops other than ``train``'s (DreamerV3's) report the
same fields without importing the training loop.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from embrl_jax import models


class Metrics(NamedTuple):
    """Per-outer-step scalars (stacked to ``(num_outer_steps,)`` by ``train``)."""

    env_steps: jax.Array  # real environment steps so far
    eval_return: jax.Array  # mean deterministic return on the true system
    model_error: jax.Array  # one-step squared error of the learned mean map on the new trajectories' true states
    estimation_error: jax.Array  # squared error of the executing filter's belief mean vs the true state
    elbo: jax.Array  # batch-mean ELBO after the last model-learning step (NaN for methods without one)
    accept_rate: jax.Array  # mean accepted-update fraction over the outer step's model steps
    # mean return of the episodes inside the learned model that ended in the last 5 PPO updates' rollouts;
    # NaN when none ended there (rollouts shorter than the task's horizon, e.g. few PPO updates in all)
    ppo_return: jax.Array
    # Faults, summed over the outer step's model-learning steps (0 for loops that do not report them):
    num_dropped: jax.Array = np.int32(0)  # () int32 batch trajectories left out as non-finite (LearnInfo.num_dropped)
    num_gated: jax.Array = np.int32(0)  # () int32 observations the E-step's outlier gate treated as missing
    # Diagnostics of the failure modes (NaN where a loop or a method does not define them):
    # one-step squared error of the learned mean map on the evaluation episodes' true states: trajectories
    # collected after the model learned and never in its replay buffer (held out; model_error is not)
    heldout_model_error: jax.Array = np.float32(np.nan)
    # squared error of the learned reward model on the evaluation episodes' true transitions (held out);
    # NaN where the task's reward is known or the model's space is not the state space
    heldout_reward_error: jax.Array = np.float32(np.nan)
    action_std: jax.Array = np.float32(np.nan)  # the policy's mean standard deviation after the outer step's PPO
    eval_abs_action: jax.Array = np.float32(np.nan)  # mean |action| of the evaluation episodes (clipped actions)
    # fraction of the evaluation episodes' action entries at a bound of the action box (saturated policy)
    eval_saturation: jax.Array = np.float32(np.nan)
    # mean diagonal of the learned transition noise Q_phi after the outer step (NaN where there is none)
    noise_variance: jax.Array = np.float32(np.nan)
    # DreamerV3's loss terms, means over the outer step's updates (NaN for the other methods and for an
    # outer step without updates; embrl_jax.dreamer.agent.LossInfo): the world model's reconstruction,
    # reward, continuation, dynamics and representation terms (unscaled) and the actor's entropy on
    # imagined states. (Not the critic's loss: reporting it changes how XLA fuses the critic's gradient,
    # and with it the last bits of every DreamerV3 run; it comes with DreamerV3's next rerun.)
    wm_rec: jax.Array = np.float32(np.nan)
    wm_reward: jax.Array = np.float32(np.nan)
    wm_continue: jax.Array = np.float32(np.nan)
    wm_dyn: jax.Array = np.float32(np.nan)
    wm_rep: jax.Array = np.float32(np.nan)
    policy_entropy: jax.Array = np.float32(np.nan)


# The fields only DreamerV3's loop fills (NaN for every other method).
DREAMER_FIELDS = ("wm_rec", "wm_reward", "wm_continue", "wm_dyn", "wm_rep", "policy_entropy")


def step_mean(values: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Mean of ``values`` over the steps ``mask`` keeps (all without a mask).

    ``mask`` has the leading axes of ``values`` (e.g. ``(B, T)`` for ``(B, T,
    D)``): a step's every entry counts, or none does (NaN when none does).
    """
    if mask is None:
        return jnp.mean(values)
    mask = jnp.broadcast_to(mask.reshape(mask.shape + (1,) * (values.ndim - mask.ndim)), values.shape)
    total = jnp.sum(jnp.where(mask, values, jnp.zeros_like(values)))
    return total / jnp.sum(mask).astype(values.dtype)


def action_diagnostics(env, actions: jax.Array, transition_mask: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """``(mean |a|, fraction of action entries at a bound)`` of applied (clipped) actions ``(..., A)`` on ``env``.

    With ``transition_mask`` (``actions``' leading axes) only the steps that happened count.
    """
    shape = actions.shape
    low = jnp.broadcast_to(jnp.asarray(env.action_low, actions.dtype), shape)
    high = jnp.broadcast_to(jnp.asarray(env.action_high, actions.dtype), shape)
    tol = 1e-6 * jnp.maximum(high - low, 1.0)
    at_bound = (actions <= low + tol) | (actions >= high - tol)
    return step_mean(jnp.abs(actions), transition_mask), step_mean(at_bound.astype(actions.dtype), transition_mask)


def transition_error(pred: jax.Array, target: jax.Array, transition_mask: jax.Array | None = None) -> jax.Array:
    """Mean squared error of ``pred`` against ``target`` ``(B, T, D)`` over the steps that happened ``(B, T)``."""
    return step_mean((pred - target) ** 2, transition_mask)


def one_step_error(
    dynamics: models.DynamicsParams,
    states: jax.Array,
    actions: jax.Array,
    true_next: jax.Array | None = None,
    transition_mask: jax.Array | None = None,
) -> jax.Array:
    """Mean squared one-step prediction error of the learned mean map on true states.

    Args:
      dynamics: parameters.
      states: ``(B, T+1, D)`` true states.
      actions: ``(B, T, A)``.
      true_next: optional ``(B, T, D)`` noise-free targets ``f(s_t, a_t)``
        (default: the observed ``s_{t+1}``, which includes transition noise).
      transition_mask: optional ``(B, T)`` bool; steps that did not happen
        (episodes that ended early) are left out.

    Returns:
      ``()``: mean over trajectories, steps and state dimensions.
    """
    f = models.transition_fn(dynamics)
    pred = jax.vmap(jax.vmap(f))(states[:, :-1], actions)
    target = states[:, 1:] if true_next is None else true_next
    return transition_error(pred, target, transition_mask)
