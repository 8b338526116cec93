"""Recurrent observation regression (ROR, paper §VII): OR with an LSTM in place of the feed-forward model.

The model (``models.RecurrentObservationModel``) runs an LSTM over the
observation-action history from the zero carry at each episode's start and
predicts the next observation, ``o_{t+1} ~ N(o_t + head([h_t, o_t], a_t),
diag(sigma^2))``. Model learning is OR's with the model swapped: the
one-step MSE of the mean plus the Gaussian NLL of the learned diagonal noise
``sigma`` on the stopped residuals (``recurrent_regression_loss``, the
counterpart of ``regression.regression_loss``), with the dynamics optimizer, weight
decay, noise floor and number of gradient steps (``em_iterations *
m_steps`` per model step) of every other method, on the same batches, with
backpropagation through whole episodes. Where the reward is not a known
function of the observation (``regression.observation_reward``, OR's rule) a
reward model is fitted by ``em.fit_reward`` on the
model's states (below), as OR fits one on observations.

What the policy sees (our reading of a detail the paper leaves open; it says
only that the ROR policy is "executed directly in the true POMDP"). The model
MDP's state is the flat vector ``x_t = [c_t, h_t, o_t]`` of size ``2 H + O``:
the LSTM carry after ``o_0..o_t`` (the recurrent summary of the history) and
the current observation. ``x_0``: ``o_0 ~ N(mu_o, Sigma_o)``, the first
observation's moments (``regression.observation_parts``, as OR's MDP),
consumed by the zero carry. A step predicts the mean and noise of
``o_{t+1}`` from ``(carry_t, o_t, a_t)``, samples it and advances the carry
with it. The policy sees all of ``x_t``: the carry alone is what the model
needs to predict, but the observation is kept beside it so that the policy
input holds OR's whole input plus the summary of the history. On the
true system the same LSTM runs as the ``OnlineFilter`` (``recurrent_filter``)
on the real observations and actions; its belief is ``(carry, observation)``
and its summary the same flat vector, so the policy trained in the model acts
on the learned belief of the real history, with no state estimator.

Missing observations (NaN rows) are masked out of the loss, and the LSTM
consumes its own prediction in their place (``models.recurrent_pass``): that
keeps its input the same kind of vector in training, in the model MDP (where
it consumes its own samples) and on the true system, and keeps the MDP state
``[c, h, o]`` without a presence flag. Tasks whose observations are not flat
vectors are regressed on through their encoding
(``regression.observation_encoding``, shared with OR).

The LSTM has ``em_config.hidden[0]`` units and the head is OR's network
(``em_config.hidden``), so ROR differs from OR only by the recurrence. It has
no state-space model: ``model_error`` is NaN (``base.no_model_error``), the
summary estimates no state (``estimates_state=False``) and the ``elbo`` of
its ``LearnInfo`` is 0 (there is no latent-state posterior; ``accept_rate``
is the fraction of updates that stayed finite, none is gated on evidence).
Trajectories with an infinite observation or a non-finite action are left
out of a step (``num_dropped``), as ``regression.regression_step`` does.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.custom_batching
import jax.numpy as jnp
import optax

from embrl_jax import em, linalg, models
from embrl_jax.filters import online
from embrl_jax.learners import base, regression
from embrl_jax.mdp import ModelMDP
from embrl_jax.task import TaskTrajectory, obs_shape


class RORState(NamedTuple):
    """Carried ROR model-learning state (a pytree of arrays)."""

    model: models.DynamicsParams  # net: RecurrentObservationModel variables; chol_raw (O, O): log sigma on its diagonal
    opt_state: Any  # optax state of the (shared) dynamics optimizer
    reward: Any  # flax variables of the reward model on MDP states (unused when the reward is known)
    reward_opt_state: Any
    step: jax.Array  # () int32, model-learning steps taken


class RecurrentBelief(NamedTuple):
    """The ROR online filter's belief after ``o_t``."""

    carry: models.LSTMCarry  # (H,) each
    observation: jax.Array  # (O,) o_t as consumed (the prediction where o_t was missing)


def state_vector(carry: models.LSTMCarry, observation: jax.Array) -> jax.Array:
    """The MDP state and policy input ``[c, h, o]``; ``(2 H + O,)`` (or ``(..., 2 H + O)``)."""
    return jnp.concatenate([carry.cell, carry.hidden, observation], axis=-1)


def split_state(x: jax.Array, cell_size: int) -> tuple[models.LSTMCarry, jax.Array]:
    """Inverse of ``state_vector``: ``(2 H + O,) -> (LSTMCarry, o (O,))``."""
    return models.LSTMCarry(x[:cell_size], x[cell_size : 2 * cell_size]), x[2 * cell_size :]


def _cell_size(params: models.DynamicsParams) -> int:
    return int(params.net["params"]["cell"]["hi"]["kernel"].shape[-1])


def recurrent_regression_loss(
    params: models.DynamicsParams, observations: jax.Array, actions: jax.Array, fill: jax.Array
) -> jax.Array:
    """One-step MSE of the LSTM's predicted mean plus the Gaussian NLL of its diagonal noise on the stopped residuals.

    With ``e_t = o_{t+1} - mean_t`` over the present next observations (count
    ``n``), ``O`` the observation size, ``sigma`` the noise standard deviations:
    ``sum ||e||^2 / (n O) + (sum ||sg(e) / sigma||^2 / n + 2 sum log sigma
    * n / (B T)) / (2 O)``, the terms of ``regression.regression_loss`` with a
    diagonal noise; the MSE alone moves the network, the NLL alone the noise.

    Args:
      params: ROR parameters.
      observations: ``(B, T+1, O)``, NaN rows missing (masked).
      actions: ``(B, T, A)``.
      fill: ``(O,)`` stand-in for a missing first observation.

    Returns:
      ``()``.
    """
    means = jax.vmap(lambda o, a: models.recurrent_pass(params, o, a, fill).means)(observations, actions)
    resid = observations[:, 1:] - means
    valid = jnp.all(jnp.isfinite(resid), axis=-1)
    resid = jnp.where(valid[..., None], resid, 0.0)
    count = jnp.maximum(jnp.sum(valid), 1)
    obs_dim = resid.shape[-1]
    mse = jnp.sum(resid**2) / count / obs_dim
    log_std = jnp.diagonal(params.chol_raw)
    z = jax.lax.stop_gradient(resid) * jnp.exp(-log_std)[None, None]
    nll = 0.5 * (jnp.sum(z**2) / count + 2.0 * jnp.sum(log_std) * jnp.mean(valid))
    return mse + nll / obs_dim


def _optimizer_config(em_config: em.EMConfig) -> em.EMConfig:
    """The shared settings, with the noise always learned (a task's transition noise is no observation noise)."""
    return dataclasses.replace(em_config, known_noise=False)


def recurrent_regression_step(
    key: jax.Array,
    state: RORState,
    observations: jax.Array,
    actions: jax.Array,
    rewards: jax.Array,
    em_config: em.EMConfig,
    fill: jax.Array,
    learn_reward: bool,
    transition_mask: jax.Array | None = None,
) -> tuple[RORState, base.LearnInfo]:
    """A ROR model-learning step: ``em_iterations * m_steps`` optimizer steps on ``recurrent_regression_loss``.

    The counterpart of ``regression.regression_step``: the same optimizer
    (``em.dynamics_optimizer``), noise floor and step count; then, with
    ``learn_reward``, ``em.fit_reward`` on the updated model's MDP states.

    Args:
      key: PRNG key.
      state: model-learning state.
      observations: ``(B, T+1, O)`` (encoded) observations.
      actions: ``(B, T, A)``.
      rewards: ``(B, T)``.
      em_config: settings.
      fill: ``(O,)`` stand-in for a missing first observation.
      learn_reward: fit the reward model too.
      transition_mask: optional ``(B, T)`` bool, the steps that happened;
        the reward model is not fit on the others (the observations after
        them must be missing, as the learner passes them).

    Returns:
      ``(RORState, LearnInfo)``.
    """
    config = _optimizer_config(em_config)
    keep = ~em.faulty_trajectories(observations, actions)
    # A faulty trajectory becomes all missing (zero actions): no residual of it enters the loss.
    mask = keep.reshape(keep.shape + (1,) * (observations.ndim - 1))
    observations = jnp.where(mask, observations, jnp.nan)
    actions = jnp.where(keep[:, None, None], actions, jnp.zeros_like(actions))
    loss_fn = lambda p: recurrent_regression_loss(em.noise_floor(p, config), observations, actions, fill)
    (params, opt_state), accepted = regression.guarded_adam_steps(
        loss_fn, em.dynamics_optimizer(config), (state.model, state.opt_state), config.em_iterations * config.m_steps,
        lambda p: em.noise_floor(p, config),
    )
    reward, reward_opt_state = state.reward, state.reward_opt_state
    if learn_reward:
        states = jax.vmap(lambda o, a: mdp_states(params, o, a, fill))(observations, actions)
        reward, reward_opt_state, _ = em.fit_reward(
            key, state.reward, state.reward_opt_state, states, actions, rewards, config, keep, transition_mask
        )
    dtype = jnp.result_type(params.chol_raw)
    info = base.LearnInfo(
        elbo=jnp.full((), jnp.nan, dtype),  # no posterior, no ELBO
        accept_rate=jnp.mean(accepted.astype(dtype)),
        num_dropped=jnp.sum(~keep, dtype=jnp.int32),
        num_gated=jnp.zeros((), jnp.int32),
    )
    return RORState(params, opt_state, reward, reward_opt_state, state.step + 1), info


def mdp_states(
    params: models.DynamicsParams, observations: jax.Array, actions: jax.Array, fill: jax.Array
) -> jax.Array:
    """The MDP states ``x_t = [c_t, h_t, o_t]`` along one recorded episode; ``(T+1, 2 H + O)``.

    What the online filter's summary gives after each observation (the policy's inputs on the true system).
    """
    run = models.recurrent_pass(params, observations, actions, fill)
    return state_vector(run.carries, run.observations)


def recurrent_mdp(
    params: models.DynamicsParams,
    reward_fn: base.RewardFn,
    init_mean: jax.Array,
    init_cov: jax.Array,
    horizon: int,
    action_low: jax.Array,
    action_high: jax.Array,
    observation_terminal: Callable[[jax.Array], jax.Array] | None = None,
) -> ModelMDP:
    """The MDP of a learned ROR model (see the module docstring); states ``(2 H + O,)``.

    Args:
      params: ROR parameters.
      reward_fn: ``r(x, a, x') -> ()`` on MDP states.
      init_mean, init_cov: ``(O,)``, ``(O, O)`` moments of the first observation.
      horizon: episode length.
      action_low, action_high: ``(A,)`` bounds.
      observation_terminal: ``(O,) -> ()`` bool on the state's observation
        part (``regression.observation_terminal``); None: episodes end at the
        horizon only.

    Returns:
      ``ModelMDP``.
    """
    fns = models.recurrent_observation_fns(params)
    cell_size = _cell_size(params)
    init_mean = jnp.asarray(init_mean, fns.noise_std.dtype)
    init_chol = linalg.cholesky(jnp.asarray(init_cov, fns.noise_std.dtype))

    def init_fn(key: jax.Array) -> jax.Array:
        observation = init_mean + linalg.mv(init_chol, jax.random.normal(key, init_mean.shape, init_mean.dtype))
        return state_vector(fns.update(fns.zero_carry, fns.no_action, observation), observation)

    def step_fn(key: jax.Array, x: jax.Array, action: jax.Array) -> jax.Array:
        carry, observation = split_state(x, cell_size)
        mean = fns.predict(carry, observation, action)
        sample = mean + fns.noise_std * jax.random.normal(key, mean.shape, mean.dtype)
        return state_vector(fns.update(carry, action, sample), sample)

    def terminal_fn(x: jax.Array) -> jax.Array:
        if observation_terminal is None:  # as OR's MDP: episodes end at the horizon
            return jnp.asarray(False)
        return jnp.asarray(observation_terminal(split_state(x, cell_size)[1]), bool)

    return ModelMDP(
        init_fn=init_fn,
        step_fn=step_fn,
        reward_fn=reward_fn,
        terminal_fn=terminal_fn,
        horizon=int(horizon),
        action_low=jnp.asarray(action_low),
        action_high=jnp.asarray(action_high),
    )


def recurrent_filter(
    params: models.DynamicsParams, fill: jax.Array, encode: Callable[[jax.Array], jax.Array] | None = None
) -> online.OnlineFilter:
    """The ROR model as the policy's online filter on the true system.

    ``init`` consumes ``o_0`` with the zero carry, ``step`` consumes ``a_t``
    and ``o_{t+1}`` (its own prediction where ``o_{t+1}`` is missing, as in
    training); ``summary`` is the MDP state ``[c, h, o]`` (``state_vector``).

    Args:
      params: ROR parameters.
      fill: ``(O,)`` stand-in for a missing first observation.
      encode: the task's observation encoding (default: observations are used as they are).
    """
    fns = models.recurrent_observation_fns(params)
    encode = (lambda o: o) if encode is None else encode

    def _present(observation, stand_in):
        return jnp.where(jnp.all(jnp.isfinite(observation)), observation, stand_in)

    def init(key, observation):
        del key  # deterministic
        observation = _present(encode(observation), fill)
        return RecurrentBelief(fns.update(fns.zero_carry, fns.no_action, observation), observation)

    def step(key, belief, action, observation):
        del key
        mean = fns.predict(belief.carry, belief.observation, action)
        observation = _present(encode(observation), mean)
        return RecurrentBelief(fns.update(belief.carry, action, observation), observation)

    return online.OnlineFilter(init=init, step=step, summary=lambda b: state_vector(b.carry, b.observation))


def learner(env, em_config: em.EMConfig) -> base.ModelLearner:
    """The ROR ``ModelLearner`` for a task.

    Args:
      env: the task (flat observations, or an ``encode_observation``).
      em_config: optimizer, network and step-count settings (OR's).

    Returns:
      ``ModelLearner`` over ``RORState``.

    Raises:
      ValueError: when the task's observations are neither flat nor encodable.
    """
    encode, obs_dim = regression.observation_encoding(env)
    flat = obs_shape(env) == (env.obs_dim,)
    parts = regression.observation_parts(env)
    fill = parts.init_mean
    known = regression.observation_reward(env)
    learn_reward = known is None
    cell_size = int(em_config.hidden[0])
    policy_dim = 2 * cell_size + obs_dim
    terminal = regression.observation_terminal(env)

    # Under vmap (seeds) the initializations run one after another: flax's orthogonal
    # initializer of the LSTM runs LAPACK's QR, whose batched CPU kernel deadlocked
    # XLA's thread pool on 2 cores with 5 seeds vmapped (`embrl train --method ror
    # --seeds 5` hung in its first step).
    @jax.custom_batching.sequential_vmap
    def init(key: jax.Array) -> RORState:
        key_model, key_reward = jax.random.split(key)
        params = models.init_recurrent_observation(
            key_model, obs_dim, env.action_dim, cell_size, em_config.hidden, em_config.init_noise,
            em.model_angle_dims(env, em_config, regression.observation_angle_dims(env)),
        )
        reward = models.init_reward(key_reward, policy_dim, env.action_dim, em_config.hidden)
        opt = em.dynamics_optimizer(_optimizer_config(em_config))
        rew_opt = optax.adam(em_config.reward_learning_rate)
        return RORState(params, opt.init(params), reward, rew_opt.init(reward), jnp.zeros((), jnp.int32))

    regressed = regression.regressed(regression.observation_inputs(env))  # missing after an episode's end

    def step(key: jax.Array, state: RORState, batch: TaskTrajectory):
        return recurrent_regression_step(
            key, state, regressed(batch), batch.actions, batch.rewards, em_config, fill, learn_reward,
            batch.transition_mask,
        )

    def heldout_score(state: RORState, data: TaskTrajectory) -> jax.Array:
        """Minus the regression loss on held-out trajectories (ROR's model has no per-trajectory likelihood here)."""
        return -recurrent_regression_loss(state.model, regressed(data), data.actions, fill)

    def reward(state: RORState) -> base.RewardFn:
        if learn_reward:
            return models.reward_fn(state.reward)
        return lambda x, a, x_next: known(x[2 * cell_size :], a, x_next[2 * cell_size :])

    def mdp(state: RORState) -> ModelMDP:
        return recurrent_mdp(
            state.model, reward(state), parts.init_mean, parts.init_cov, env.horizon, env.action_low, env.action_high,
            terminal,
        )

    return base.ModelLearner(
        init=init,
        step=step,
        reward=reward,
        mdp=mdp,
        online_filter=lambda state: recurrent_filter(state.model, fill, None if flat else encode),
        model_error=base.no_model_error,
        policy_dim=policy_dim,
        estimates_state=False,
        # the policy reads [h, c, o]: the observation's angles sit after the LSTM state
        policy_angle_dims=tuple(2 * cell_size + i for i in regression.observation_angle_dims(env)),
        heldout_score=heldout_score,
    )
