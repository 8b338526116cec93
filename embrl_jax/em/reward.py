"""The reward model, learned where the task's reward is not known, and the transitions it is fit on."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from embrl_jax import models
from embrl_jax.config import EMConfig
from embrl_jax.em.fit import all_finite, keep_finite


class _Rows(NamedTuple):
    """Transitions ``(x_t, a_t, x_{t+1})`` of a batch, the non-finite ones zeroed and masked out."""

    inputs: jax.Array  # (B, T, X) x_t
    actions: jax.Array  # (B, T, A)
    targets: jax.Array  # (B, T, X) x_{t+1}
    valid: jax.Array  # (B, T) bool, all three finite (and the trajectory not left out)


def transition_rows(
    inputs: jax.Array, actions: jax.Array, keep: jax.Array | None = None, transition_mask: jax.Array | None = None
) -> _Rows:
    """The transitions of ``inputs (B, T+1, X)`` and ``actions (B, T, A)``, rows with a non-finite entry masked.

    ``keep`` ``(B,)`` bool leaves whole trajectories out, ``transition_mask``
    ``(B, T)`` bool the steps that did not happen (episodes that ended
    early). Masked rows are set to zeros, so that a model evaluated on them
    stays finite (and so does its gradient, which the mask multiplies by zero).
    """
    x, nxt = inputs[:, :-1], inputs[:, 1:]
    finite = lambda v: jnp.all(jnp.isfinite(v), axis=-1)
    valid = finite(x) & finite(nxt) & finite(actions)
    if keep is not None:
        valid = valid & keep[:, None]
    if transition_mask is not None:
        valid = valid & transition_mask
    zero = lambda v: jnp.where(valid[..., None], v, jnp.zeros_like(v))
    return _Rows(zero(x), zero(actions), zero(nxt), valid)


def faulty_trajectories(inputs: jax.Array, actions: jax.Array) -> jax.Array:
    """``(B,)`` bool: trajectories with an infinite input or a non-finite action (a NaN input is a missing entry)."""
    flat = lambda v: v.reshape(v.shape[0], -1)
    return jnp.any(jnp.isinf(flat(inputs)), axis=-1) | ~jnp.all(jnp.isfinite(flat(actions)), axis=-1)


def fit_reward(key, params, opt_state, states, actions, rewards, config: EMConfig, valid=None, transition_mask=None):
    """Adam steps on the reward model's MSE ``(r_t - r(s_t, a_t, s_{t+1}))^2`` over the finite transitions.

    Args:
      key: PRNG key (unused: full-batch steps; kept for a minibatch variant).
      params, opt_state: reward model variables and optimizer state.
      states: ``(B, T+1, D)`` state estimates (posterior means) or true states.
      actions: ``(B, T, A)``.
      rewards: ``(B, T)``.
      config: ``reward_steps``, ``reward_learning_rate``, ``hidden``.
      valid: optional ``(B,)`` bool, the trajectories to fit (default all);
        transitions with a non-finite state, action or reward are left out too.
      transition_mask: optional ``(B, T)`` bool; the steps that did not
        happen are left out.

    Returns:
      ``(params, opt_state, final MSE)``; an update to non-finite parameters is not taken.
    """
    del key
    optimizer = optax.adam(config.reward_learning_rate)
    rows = transition_rows(jax.lax.stop_gradient(states), actions, valid, transition_mask)
    rows = rows._replace(valid=rows.valid & jnp.isfinite(rewards))
    targets = jnp.where(rows.valid, rewards, jnp.zeros_like(rewards))

    def loss_fn(p):
        pred = jax.vmap(jax.vmap(models.reward_fn(p)))(rows.inputs, rows.actions, rows.targets)
        count = jnp.maximum(jnp.sum(rows.valid), 1).astype(pred.dtype)
        return jnp.sum(jnp.where(rows.valid, (pred - targets) ** 2, jnp.zeros_like(pred))) / count

    def _step(carry, _):
        """One reward-model Adam step (kept only if it leaves the parameters finite)."""
        p, o = carry
        loss, grads = jax.value_and_grad(loss_fn)(p)
        updates, new_o = optimizer.update(grads, o, p)
        new_p = optax.apply_updates(p, updates)
        return keep_finite(all_finite(new_p), (new_p, new_o), (p, o)), loss

    (params, opt_state), _ = jax.lax.scan(_step, (params, opt_state), None, length=config.reward_steps)
    return params, opt_state, loss_fn(params)
