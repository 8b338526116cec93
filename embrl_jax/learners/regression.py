"""The regression baselines (paper §VII): TSR on true states and OR on observations.

Both fit the same residual network and ``Q_phi`` with the same optimizer and
number of gradient steps as EMBRL (``regression_step``, below), so a comparison
isolates how the states the model learns from are obtained. TSR's policy runs
through an online filter on its learned model; OR treats the observation as
the state and its policy acts on the raw observation.

Observations that are not flat vectors (landmark_nav's padded list of
unlabelled detections) are regressed on through the task's fixed-size
encoding ``env.encode_observation(o) -> (env.encoded_obs_dim,)``
(``observation_encoding``); OR and ROR use the same one.
"""

from __future__ import annotations

import functools
from types import SimpleNamespace
from typing import Callable

import jax
import jax.numpy as jnp
import optax

from embrl_jax import em, linalg, models
from embrl_jax.filters import online
from embrl_jax.learners import base
from embrl_jax.ssm import GaussianSSM, masked_observations
from embrl_jax.task import TaskTrajectory, ends_early, obs_shape


def regression_loss(
    dynamics: models.DynamicsParams, inputs: jax.Array, actions: jax.Array, keep: jax.Array | None = None
) -> jax.Array:
    """One-step MSE of the mean map plus the Gaussian NLL of ``Q_phi`` on the (stopped) residuals.

    The MSE trains ``net`` exactly as the paper's TSR/OR baselines; the NLL
    term fits ``Q_phi`` (needed for PPO in the learned MDP) without changing
    the mean's gradient. Transitions with a non-finite entry (a missing
    observation, or a residual that overflowed) are left out.

    Args:
      dynamics: parameters.
      inputs: ``(B, T+1, X)`` true states (TSR) or observations (OR).
      actions: ``(B, T, A)``.
      keep: optional ``(B,)`` bool, the trajectories to fit (default all).

    Returns:
      ``()``.
    """
    f = models.transition_fn(dynamics)
    rows = em.transition_rows(inputs, actions, keep)
    pred = jax.vmap(jax.vmap(f))(rows.inputs, rows.actions)
    resid = rows.targets - pred
    valid = rows.valid & jnp.all(jnp.isfinite(resid), axis=-1)
    resid = jnp.where(valid[..., None], resid, 0.0)
    count = jnp.maximum(jnp.sum(valid), 1)
    mse = jnp.sum(resid**2) / count / resid.shape[-1]
    chol = models.noise_chol(dynamics)
    z = linalg.solve_lower(chol, jax.lax.stop_gradient(resid).reshape(-1, resid.shape[-1]).T)
    log_det = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol)))
    # The log-det's weight is the fraction of present transitions, of the trajectories kept.
    present = jnp.mean(valid) if keep is None else jnp.sum(valid) / jnp.maximum(jnp.sum(keep) * valid.shape[1], 1)
    nll = 0.5 * (jnp.sum(z**2) / count + log_det * present)
    return mse + nll / resid.shape[-1]


def guarded_adam_steps(loss_fn: Callable, optimizer, init, num_steps: int, project: Callable = lambda p: p):
    """``num_steps`` optimizer steps on ``loss_fn``, each taken only if its gradient and result are finite.

    Args:
      loss_fn: ``params -> ()``.
      optimizer: an optax transformation.
      init: ``(params, opt_state)``.
      num_steps: static.
      project: applied to each candidate (e.g. the noise floor).

    Returns:
      ``((params, opt_state), accepted (num_steps,) bool)``; a rejected step
      leaves both as they were.
    """

    def _step(carry, _):
        """One optimizer step, kept iff finite."""
        params, opt_state = carry
        grads = jax.grad(loss_fn)(params)
        updates, new_opt_state = optimizer.update(grads, opt_state, params)
        candidate = project(optax.apply_updates(params, updates))
        ok = em.all_finite(grads) & em.all_finite(candidate)
        return em.keep_finite(ok, (candidate, new_opt_state), carry), ok

    return jax.lax.scan(_step, init, None, length=num_steps)


def regression_step(
    key: jax.Array,
    state: em.EMState,
    inputs: jax.Array,
    actions: jax.Array,
    rewards: jax.Array,
    config: em.EMConfig,
    learn_reward: bool,
) -> tuple[em.EMState, em.EMInfo]:
    """A TSR/OR model-learning step: ``em_iterations * m_steps`` Adam steps on ``regression_loss``.

    The same number of gradient steps, optimizer and model class as an EMBRL
    step, so the comparison isolates how states are obtained.

    Args:
      key: PRNG key.
      state: model-learning state.
      inputs: ``(B, T+1, X)``: true states (TSR) or observations (OR).
      actions: ``(B, T, A)``.
      rewards: ``(B, T)``.
      config: settings.
      learn_reward: fit the reward model on ``inputs`` too.

    Returns:
      ``(EMState, EMInfo)`` (ELBO fields are 0). Trajectories with an
      infinite input or a non-finite action are left out (``num_dropped``),
      rows with a NaN (missing) entry too; an update that would make a
      parameter non-finite is not taken (``accept_rate`` < 1,
      ``num_non_finite``).
    """
    keep = ~em.faulty_trajectories(inputs, actions)
    loss_fn = lambda d: regression_loss(em.noise_floor(d, config), inputs, actions, keep)
    num_steps = config.em_iterations * config.m_steps
    (dynamics, opt_state), accepted = guarded_adam_steps(
        loss_fn, em.dynamics_optimizer(config), (state.dynamics, state.opt_state), num_steps,
        functools.partial(em.noise_floor, config=config),
    )
    dtype = jnp.result_type(dynamics.chol_raw)
    reward, reward_opt_state, reward_loss = state.reward, state.reward_opt_state, jnp.zeros((), dtype)
    if learn_reward:
        reward, reward_opt_state, reward_loss = em.fit_reward(
            key, state.reward, state.reward_opt_state, inputs, actions, rewards, config, keep
        )
    zero = jnp.zeros((), dtype)
    undefined = jnp.full((), jnp.nan, dtype)  # regression has no posterior, so no ELBO
    info = em.EMInfo(
        elbo_before=undefined,
        elbo_after=undefined,
        accept_rate=jnp.mean(accepted.astype(dtype)),
        smoothed_fraction=zero,
        em_iterations_run=jnp.asarray(config.em_iterations, jnp.int32),
        q_diag=jnp.diagonal(models.noise_cov(dynamics)),
        m_loss=loss_fn(dynamics),
        reward_loss=reward_loss,
        num_gated=jnp.zeros((), jnp.int32),
        num_dropped=jnp.sum(~keep, dtype=jnp.int32),
        num_non_finite=jnp.sum(~accepted, dtype=jnp.int32),
    )
    return em.EMState(dynamics, opt_state, reward, reward_opt_state, state.step + 1, state.step_scale), info


def transition_log_likelihood(dynamics: models.DynamicsParams, inputs: jax.Array, actions: jax.Array) -> jax.Array:
    """``(B,)`` ``sum_t log N(x_{t+1}; f_phi(x_t, a_t), Q_phi)`` of each trajectory of ``inputs (B, T+1, X)``.

    The regression learners' likelihood of data they did not fit (TSR's true
    states, OR's observations); transitions with a non-finite entry count 0.
    """
    f = models.transition_fn(dynamics)
    resid = inputs[:, 1:] - jax.vmap(jax.vmap(f))(inputs[:, :-1], actions)
    valid = jnp.all(jnp.isfinite(resid), axis=-1)
    resid = jnp.where(valid[..., None], resid, 0.0)
    chol = models.noise_chol(dynamics)
    z = linalg.solve_lower(chol, resid.reshape(-1, resid.shape[-1]).T).T.reshape(resid.shape)
    dim = resid.shape[-1]
    log_norm = -0.5 * dim * jnp.log(2.0 * jnp.pi) - jnp.sum(jnp.log(jnp.diagonal(chol)))
    terms = log_norm - 0.5 * jnp.sum(z**2, axis=-1)
    return jnp.sum(jnp.where(valid, terms, 0.0), axis=-1)


def regressed(inputs_of: Callable[[TaskTrajectory], jax.Array]) -> Callable[[TaskTrajectory], jax.Array]:
    """``inputs_of`` with the inputs after a step that did not happen missing (NaN): those rows are not data.

    What the regression learners (TSR, OR, ROR) fit and score, for episodes that ended early.
    """

    def inputs(batch: TaskTrajectory) -> jax.Array:
        if batch.transition_mask is None:
            return inputs_of(batch)
        return jax.vmap(masked_observations)(inputs_of(batch), batch.transition_mask)

    return inputs


def _heldout_score(inputs_of: Callable[[TaskTrajectory], jax.Array]):
    inputs_of = regressed(inputs_of)

    def heldout_score(state: em.EMState, data: TaskTrajectory) -> jax.Array:
        return base.finite_mean(transition_log_likelihood(state.dynamics, inputs_of(data), data.actions))

    return heldout_score


def _step(em_config: em.EMConfig, learn_reward: bool, inputs_of: Callable[[TaskTrajectory], jax.Array]):
    inputs_of = regressed(inputs_of)

    def step(key: jax.Array, state: em.EMState, batch: TaskTrajectory):
        state, info = regression_step(
            key, state, inputs_of(batch), batch.actions, batch.rewards, em_config, learn_reward
        )
        return state, base.info_from_em(info)

    return step


def tsr(env, em_config: em.EMConfig, execution: Callable[[GaussianSSM], online.OnlineFilter]) -> base.ModelLearner:
    """True-state regression: the model learns from the simulator's states (an upper reference).

    Args:
      env: the task.
      em_config: optimizer, network and step-count settings.
      execution: ``ssm -> OnlineFilter``, the filter the policy runs through on
        the learned model (with the inflated ``Q_hat``, as EMBRL's).
    """
    states = lambda batch: batch.states
    step = _step(em_config, not env.reward_known, states)
    return base.state_space_learner(env, em_config, execution, step, _heldout_score(states))


_ENCODED_MOMENT_SAMPLES = 4096  # Monte Carlo first observations: moments to about 1.5% of a standard deviation


def observation_encoding(env) -> tuple[Callable[[jax.Array], jax.Array], int]:
    """What OR and ROR regress on: ``(encode: one observation -> (F,), F)``.

    Flat ``(obs_dim,)`` observations are used as they are (the identity);
    other observations through the task's ``encode_observation`` (size
    ``encoded_obs_dim``).

    Raises:
      ValueError: when the observations are not flat and the task has no encoding.
    """
    if obs_shape(env) == (env.obs_dim,):
        return (lambda observation: observation), int(env.obs_dim)
    if getattr(env, "encode_observation", None) is None:
        raise ValueError(
            f"observation regression needs a flat observation of shape ({env.obs_dim},) or a task with "
            f"encode_observation; this task's observations have shape {obs_shape(env)}"
        )
    return env.encode_observation, int(env.encoded_obs_dim)


def observation_angle_dims(env) -> tuple[int, ...]:
    """The observation coordinates that are angles: the task's ``obs_angle_dims`` for flat observations, none
    for an encoded detection set."""
    return tuple(getattr(env, "obs_angle_dims", ())) if obs_shape(env) == (env.obs_dim,) else ()


def encode_batch(encode: Callable[[jax.Array], jax.Array], observations: jax.Array) -> jax.Array:
    """``encode`` on every observation of a ``(B, T+1, *obs_shape)`` batch; ``(B, T+1, F)``."""
    return jax.vmap(jax.vmap(encode))(observations)


def observation_parts(env) -> SimpleNamespace:
    """The OR model's known parts: its 'state' is the observation, observed through the identity.

    ``init_mean``/``init_cov`` are the first observation's moments under the
    task's initial distribution (linearized at ``init_mean``). For a task
    with ``encode_observation`` they are the moments of the encoded first
    observation, estimated from ``_ENCODED_MOMENT_SAMPLES`` draws of the
    task's initial state and sensor with a fixed key (an encoding of
    unlabelled detections has no closed-form moments).
    """
    if obs_shape(env) != (env.obs_dim,):
        return _encoded_parts(env)
    ssm = env.true_ssm()
    mean0 = ssm.observation_fn(jnp.asarray(env.init_mean))
    jac = jax.jacfwd(ssm.observation_fn)(jnp.asarray(env.init_mean))
    cov0 = jac @ jnp.asarray(env.init_cov) @ jac.T + jnp.asarray(env.observation_cov)
    return SimpleNamespace(
        observation_fn=lambda s: s,
        observation_cov=jnp.eye(mean0.shape[-1]),
        init_mean=mean0,
        init_cov=cov0,
    )


def _encoded_parts(env) -> SimpleNamespace:
    """``observation_parts`` of an encoded observation (Monte Carlo moments)."""
    encode, dim = observation_encoding(env)

    def first(key):
        key_init, key_observe = jax.random.split(key)
        return encode(env.observe(key_observe, env.init(key_init)))

    features = jax.vmap(first)(jax.random.split(jax.random.PRNGKey(0), _ENCODED_MOMENT_SAMPLES))
    mean0 = jnp.mean(features, axis=0)
    centered = features - mean0[None]
    cov0 = centered.T @ centered / (features.shape[0] - 1)
    return SimpleNamespace(
        observation_fn=lambda s: s,
        observation_cov=jnp.eye(dim),
        init_mean=mean0,
        init_cov=cov0,
    )


def observation_reward(env) -> base.RewardFn | None:
    """The reward as a function of observations ``r(o, a, o')``, where the learner may compute it, else ``None``.

    The task's reward where observations are the state (``obs_dim ==
    state_dim``; the paper's OR applies the known reward to what it
    predicts), the task's ``observation_reward`` where it declares one (a
    reward of observed coordinates only, e.g. the two-link arm's joint angles
    or the cart-pole's ``x, theta``), and ``None`` (a reward model is learned
    on observations) otherwise or when the reward is not known at all.
    """
    if not env.reward_known:
        return None
    if env.obs_dim == env.state_dim and obs_shape(env) == (env.obs_dim,):
        return env.reward
    return getattr(env, "observation_reward", None)


def observation_inputs(env) -> Callable[[TaskTrajectory], jax.Array]:
    """``batch -> (B, T+1, F)``: what OR and ROR regress on, the observations or their encoding."""
    if obs_shape(env) == (env.obs_dim,):
        return lambda batch: batch.observations
    encode, _ = observation_encoding(env)
    return lambda batch: encode_batch(encode, batch.observations)


def observation_terminal(env) -> Callable[[jax.Array], jax.Array] | None:
    """Where episodes end early (``task.ends_early``), their end as a function of one (encoded) observation.

    The task's ``terminal`` where observations are the state (as
    ``observation_reward``), the task's ``observation_terminal(o) -> ()``
    where it declares one, else ``None``: an observation-space model then
    ends its episodes at the horizon only (the end depends on coordinates it
    does not see), though its data still stop where the real episodes did.
    """
    if not ends_early(env):
        return None
    if env.obs_dim == env.state_dim and obs_shape(env) == (env.obs_dim,):
        return env.terminal
    return getattr(env, "observation_terminal", None)


def observation_regression(env, em_config: em.EMConfig) -> base.ModelLearner:
    """Observation regression (OR): the observation is treated as the state.

    The policy acts on the raw observation (on its encoding, see
    ``observation_encoding``). Where observations are not the state
    (``obs_dim != state_dim``) the reward is learned on observations, and no
    state-space model or estimation error exists.

    Raises:
      ValueError: when the task's observations are neither flat ``(obs_dim,)``
        vectors nor encodable.
    """
    flat = obs_shape(env) == (env.obs_dim,)
    encode, dim = observation_encoding(env)
    inputs_of = observation_inputs(env)
    is_state = env.obs_dim == env.state_dim
    known = observation_reward(env)
    learn_reward = known is None
    reward = base.state_reward(known)
    return base.ModelLearner(
        init=lambda key: em.em_init(key, env, em_config, state_dim=dim, angle_dims=observation_angle_dims(env)),
        step=_step(em_config, learn_reward, inputs_of),
        reward=reward,
        mdp=base.gaussian_mdp(env, observation_parts(env), reward, observation_terminal(env)),
        online_filter=lambda state: online.observations(None if flat else encode),
        model_error=base.state_model_error if is_state else base.no_model_error,
        policy_dim=dim,
        estimates_state=is_state,
        policy_angle_dims=observation_angle_dims(env),
        heldout_score=_heldout_score(inputs_of),
    )
