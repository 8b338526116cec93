"""The model-learning step: EM iterations on one batch (Algorithm 1 lines 8-15), and its diagnostics."""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from embrl_jax import models
from embrl_jax.config import EMConfig
from embrl_jax.em.estep import EStep, EStepOut, ParticlePosterior, make_e_step, scored_observations
from embrl_jax.em.fit import Batch, EMState, dynamics_optimizer, filter_noise, finite_trajectories, noise_floor
from embrl_jax.em.mstep import MStepState, gated_m_steps
from embrl_jax.em.reward import fit_reward
from embrl_jax.ssm import GaussianSSM


class EMInfo(NamedTuple):
    """Diagnostics of one model-learning step (scalars unless noted)."""

    elbo_before: jax.Array  # batch-mean ELBO at the first E-step, before any update
    elbo_after: jax.Array  # batch-mean ELBO after the step: the last E-step's posterior under the final phi, or
    # the previous one's where that E-step's first M-step was rejected (its posterior lowered F; the batch ended)
    accept_rate: jax.Array  # accepted / attempted M-steps
    smoothed_fraction: jax.Array  # fraction of trajectories that used the smoothed posterior
    em_iterations_run: jax.Array  # EM iterations performed (< em_iterations when a batch ended early)
    q_diag: jax.Array  # (D,) diagonal of the learned Q_phi
    m_loss: jax.Array  # -Q per trajectory per time step at the end
    reward_loss: jax.Array  # reward-model MSE at the end (0 when the reward is known)
    num_gated: jax.Array  # () int32 observations of the batch the last E-step run gated as outliers
    # (EMConfig.outlier_threshold; always 0 without it and for the regression steps)
    num_dropped: jax.Array  # () int32 trajectories left out of the batch means: at the last E-step run, those
    # whose posterior or ELBO was not finite; in a regression step, those with an inf or a non-finite action
    num_non_finite: jax.Array  # () int32 updates rejected because the candidate (or its loss) was not finite
    noise_factor: jax.Array = np.float32(1.0)  # () the factor EMConfig.noise_search applied to Q_phi (1: none)


class _Context(NamedTuple):
    """What the EM iterations of one model-learning step share (closed over, not carried)."""

    batch: Batch
    env: Any
    config: EMConfig
    prior_ssm: GaussianSSM | None
    step: jax.Array  # () int32, model-learning steps taken before this one
    gate_on: jax.Array  # () bool, evidence-gated optimization
    select: jax.Array  # () bool, evidence-gated smoothing
    optimizer: optax.GradientTransformation
    e_step: EStep  # the configuration's E-step, resolved once


class _EMCarry(NamedTuple):
    dynamics: models.DynamicsParams
    opt_state: Any
    step_scale: jax.Array  # ()
    active: jax.Array  # () bool, the batch is still being optimized
    accepted: jax.Array  # () int32 accepted M-steps
    attempted: jax.Array  # () int32 attempted M-steps
    iterations: jax.Array  # () int32 EM iterations run
    elbo_before: jax.Array  # ()
    elbo_after: jax.Array  # () F(q, phi) at the last accepted (posterior, parameters) pair
    smoothed: jax.Array  # () sum over iterations of the smoothed fraction
    m_loss: jax.Array  # ()
    means: jax.Array  # (B, T+1, D) posterior means of the last E-step (for the reward model)
    valid: jax.Array  # (B,) bool, the last E-step's trajectories that entered the batch means
    non_finite: jax.Array  # () int32 M-step candidates rejected as non-finite
    num_gated: jax.Array  # () int32 observations the last E-step's outlier gate treated as missing


def _active_until(limit: int | None, step: jax.Array) -> jax.Array:
    return jnp.asarray(True) if limit is None else step < limit


class _Scored(NamedTuple):
    """What the M-steps of one EM iteration score: the E-step's posteriors and the data they explain.

    A trajectory whose posterior or ELBO is not finite is left out
    (``valid`` False): its posterior is replaced by zeros, its observations
    by NaN (missing) and its actions by zeros, so that its ``Q`` and the
    gradient through it stay finite while the batch means ignore it.
    """

    posterior: Any  # GaussianPosterior or ParticlePosterior, batched (B, ...)
    observations: jax.Array  # (B, T+1, ...) the batch's, with the rows the outlier gate rejected NaN (missing)
    actions: jax.Array  # (B, T, A)
    valid: jax.Array  # (B,) bool, the trajectory enters the batch means
    # (B, M) the E-step's observation terms of the selected particle paths (zeros where left out): the
    # M-steps add them to every Q instead of evaluating the observation density again (with a
    # data-association density, one assignment per path and time step). None for Gaussian posteriors.
    observation_terms: jax.Array | None = None


def _masked_mean(values: jax.Array, valid: jax.Array) -> jax.Array:
    """Mean of ``values (B,)`` over ``valid (B,)`` (0 when none is)."""
    count = jnp.maximum(jnp.sum(valid), 1).astype(values.dtype)
    return jnp.sum(jnp.where(valid, values, jnp.zeros_like(values))) / count


def _scored(out: EStepOut, ctx: _Context) -> _Scored:
    """The E-step's output as the M-steps score it: gated rows missing, non-finite trajectories left out."""
    observations = ctx.batch.observations
    if ctx.config.outlier_threshold is not None:
        observations = scored_observations(observations, out.gated)
    valid = finite_trajectories(out.posterior) & jnp.isfinite(out.elbo)

    def keep(x, fill):
        mask = valid.reshape(valid.shape + (1,) * (x.ndim - 1))
        return jnp.where(mask, x, jnp.asarray(fill, x.dtype)) if jnp.issubdtype(x.dtype, jnp.inexact) else x

    posterior = jax.tree.map(lambda x: keep(x, 0.0), out.posterior)
    terms = None if out.observation_terms is None else keep(out.observation_terms, 0.0)
    return _Scored(posterior, keep(observations, jnp.nan), keep(ctx.batch.actions, 0.0), valid, terms)


def _batch_q(dynamics: models.DynamicsParams, scored: _Scored, ctx: _Context) -> jax.Array:
    """Mean of ``Q(q, phi)`` (nats per trajectory) over the batch's valid trajectories, under the learned model."""
    ssm = models.dynamics_ssm(dynamics, ctx.env)
    # A particle posterior always carries its E-step's observation terms; a Gaussian one uses the Gaussian model.
    one = lambda posterior, o, a, terms: ctx.e_step.expected_log_joint(ssm, posterior, o, a, terms)
    values = jax.vmap(one)(scored.posterior, scored.observations, scored.actions, scored.observation_terms)
    return _masked_mean(values, scored.valid)


def _m_loss(dynamics: models.DynamicsParams, scored: _Scored, ctx: _Context) -> jax.Array:
    """The M-step's loss: ``-Q`` per trajectory per time step at the projected parameters."""
    return -_batch_q(noise_floor(dynamics, ctx.config), scored, ctx) / (ctx.batch.actions.shape[1] + 1)


def subsample_posterior(key: jax.Array, posterior: ParticlePosterior, num: int) -> ParticlePosterior:
    """``num`` of the M smoothed trajectories of each batch trajectory, drawn without replacement.

    Args:
      key: PRNG key.
      posterior: ``ParticlePosterior`` with trajectories ``(B, M, T+1, D)``.
      num: K <= M.

    Returns:
      ``ParticlePosterior`` with trajectories ``(B, K, T+1, D)``; its Monte Carlo
      ``Q`` is an unbiased estimate of the full posterior's.
    """
    trajectories = posterior.trajectories
    picks = _subsample_indices(key, trajectories.shape[0], trajectories.shape[1], num)
    return posterior._replace(trajectories=jax.vmap(lambda paths, pick: paths[pick])(trajectories, picks))


def _subsample_indices(key: jax.Array, num_trajectories: int, num_paths: int, num: int) -> jax.Array:
    """``(B, K)`` indices of ``subsample_posterior``'s draw: K of M paths per trajectory, without replacement."""
    keys = jax.random.split(key, num_trajectories)
    return jax.vmap(lambda k: jax.random.permutation(k, num_paths)[:num])(keys)


def _stochastic_m_loss(dynamics: models.DynamicsParams, scored: _Scored, ctx: _Context, key: jax.Array) -> jax.Array:
    """``_m_loss`` on ``EMConfig.m_step_samples`` smoothed trajectories per batch trajectory, drawn with ``key``."""
    trajectories = scored.posterior.trajectories
    picks = _subsample_indices(key, trajectories.shape[0], trajectories.shape[1], ctx.config.m_step_samples)
    take = jax.vmap(lambda x, pick: x[pick])
    subset = scored._replace(
        posterior=scored.posterior._replace(trajectories=take(trajectories, picks)),
        observation_terms=take(scored.observation_terms, picks),
    )
    return _m_loss(dynamics, subset, ctx)


def _e_step_all(keys: jax.Array, filter_ssm: GaussianSSM, model_ssm: GaussianSSM, ctx: _Context) -> EStepOut:
    """``e_step`` on every trajectory of the batch (keys ``(B,)``)."""
    obs_log_prob = getattr(ctx.env, "observation_log_prob", None)
    one = lambda k, o, a, m: ctx.e_step.posterior(k, filter_ssm, model_ssm, o, a, ctx.select, obs_log_prob, m)
    return jax.vmap(one)(keys, ctx.batch.observations, ctx.batch.actions, ctx.batch.transition_mask)


def _batch_e_step(key: jax.Array, dynamics: models.DynamicsParams, use_prior: jax.Array, ctx: _Context) -> EStepOut:
    """The batch's E-step: with the learned model and ``Q_hat``, or (``use_prior``) the prior model (§V-F)."""
    config = ctx.config
    keys = jax.random.split(key, ctx.batch.actions.shape[0])
    model_ssm = models.dynamics_ssm(dynamics, ctx.env)
    learned = models.dynamics_ssm(dynamics, ctx.env, noise=filter_noise(dynamics, config, ctx.step))
    if ctx.prior_ssm is None or config.prior_steps == 0:
        return _e_step_all(keys, learned, model_ssm, ctx)
    prior_cov = ctx.prior_ssm.transition_cov
    noise = prior_cov + config.noise_offset * jnp.eye(prior_cov.shape[-1], dtype=prior_cov.dtype)
    prior = model_ssm._replace(transition_fn=ctx.prior_ssm.transition_fn, transition_cov=noise)
    return jax.lax.cond(
        use_prior,
        lambda _: _e_step_all(keys, prior, model_ssm, ctx),
        lambda _: _e_step_all(keys, learned, model_ssm, ctx),
        None,
    )


def _run_em_iteration(ctx: _Context, carry: _EMCarry, index: jax.Array, key: jax.Array) -> _EMCarry:
    """E-step with gated smoothing, then gated M-steps; a rejected first M-step ends the batch."""
    use_prior = jnp.logical_and(index == 0, ctx.step < ctx.config.prior_steps)
    stochastic = ctx.config.subsamples
    key_e, key_m = jax.random.split(key) if stochastic else (key, None)
    out = _batch_e_step(key_e, carry.dynamics, use_prior, ctx)
    scored = _scored(out, ctx)
    entropy = _masked_mean(out.entropy, scored.valid)
    # With no finite trajectory there is nothing to fit: the M-steps are skipped and the batch ends.
    m0 = MStepState(carry.dynamics, carry.opt_state, carry.step_scale, jnp.any(scored.valid), carry.m_loss)
    loss_fn = functools.partial(_stochastic_m_loss if stochastic else _m_loss, scored=scored, ctx=ctx)
    # The first M-step is gated on F against the previous iteration's F(q, phi)
    # (elbo_after); iteration 0 has none on this batch and is gated on Q.
    horizon = ctx.batch.actions.shape[1]
    m, info = gated_m_steps(
        m0, loss_fn, ctx.optimizer, ctx.config, ctx.gate_on, horizon, carry.elbo_after - entropy, index > 0,
        key=key_m,
    )
    if stochastic:  # F(q, phi) on all M trajectories: the next iteration's reference and the step's ELBO
        m = m._replace(loss=_m_loss(m.dynamics, scored, ctx))
    return _EMCarry(
        dynamics=m.dynamics,
        opt_state=m.opt_state,
        step_scale=m.step_scale,
        active=info.accepted[0],
        accepted=carry.accepted + jnp.sum(info.accepted.astype(jnp.int32)),
        attempted=carry.attempted + jnp.sum(info.attempted.astype(jnp.int32)),
        non_finite=carry.non_finite + jnp.sum(info.non_finite.astype(jnp.int32)),
        iterations=carry.iterations + 1,
        elbo_before=jnp.where(index == 0, _masked_mean(out.elbo, scored.valid), carry.elbo_before),
        # F(q, phi) at the last accepted pair: this iteration's posterior and final phi (m.loss is -Q there),
        # unless its first M-step was rejected (its q' lowered F), which ends the batch at the previous pair.
        elbo_after=jnp.where(info.accepted[0] | (index == 0), -m.loss * (horizon + 1) + entropy, carry.elbo_after),
        smoothed=carry.smoothed + jnp.mean(out.used_smoothed.astype(carry.smoothed.dtype)),
        m_loss=m.loss,
        means=ctx.e_step.means(scored.posterior),
        valid=scored.valid,
        num_gated=jnp.sum(out.gated, dtype=jnp.int32),
    )


def _em_iteration(ctx: _Context, carry: _EMCarry, inputs) -> tuple[_EMCarry, None]:
    """One EM iteration (skipped once the batch has ended)."""
    index, key = inputs
    run = functools.partial(_run_em_iteration, ctx, index=index, key=key)
    return jax.lax.cond(carry.active, run, lambda c: c, carry), None


def batch_log_likelihood(key: jax.Array, dynamics: models.DynamicsParams, batch: Batch, env, config: EMConfig) -> jax.Array:
    """``(B,)`` the E-step's filter log-likelihood ``log p(o | a)`` of each trajectory under the learned model.

    The filter runs on ``f_phi`` with the model's own noise ``Q_phi`` (not the
    E-step's inflated ``Q_hat``); ``EStep.log_likelihood`` of
    ``config.estimator``: exact for the EKF's linearization, the log of the
    particle filter's unbiased estimate with ``config.num_particles``.
    Trajectory ``b``'s filter uses ``jax.random.split(key, B)[b]``, so
    equal keys compare models on common random numbers.
    """
    e_step = make_e_step(config)
    ssm = models.dynamics_ssm(dynamics, env)
    obs_log_prob = getattr(env, "observation_log_prob", None)
    keys = jax.random.split(key, batch.actions.shape[0])
    one = lambda k, o, a, m: e_step.log_likelihood(k, ssm, o, a, obs_log_prob, m)
    return jax.vmap(one)(keys, batch.observations, batch.actions, batch.transition_mask)


def searched_noise(
    key: jax.Array, dynamics: models.DynamicsParams, batch: Batch, env, config: EMConfig
) -> tuple[models.DynamicsParams, jax.Array]:
    """``Q_phi`` times the factor of ``config.noise_search`` under which the batch is most likely (an ECME step).

    EM moves a transition noise slowly when the observations are much noisier
    than the dynamics: the M-step's ``Q_phi`` is nearly the noise the E-step
    smoothed with. ECME (Liu & Rubin, Biometrika 1994) maximizes such a
    parameter over the observed data's likelihood instead of EM's ``Q``: here
    over a scalar factor ``c`` of ``Q_phi``, by ``batch_log_likelihood`` of
    the learned model with noise ``c Q_phi``, every factor with the same keys
    (common random numbers). The batch mean counts the trajectories whose
    log-likelihood is finite under every factor; the factor 1.0 (kept on
    ties and when no trajectory counts) leaves ``phi`` as it is, so the
    estimated likelihood never falls.

    Args:
      key: PRNG key of the particle filters.
      dynamics: the learned parameters.
      batch: ``Batch`` of B trajectories.
      env: the task's known parts (as for ``model_learning_step``).
      config: ``noise_search`` (not None), ``min_noise`` and the estimator's settings.

    Returns:
      ``(dynamics with Q_phi scaled and floored, () the factor)``.
    """
    factors = jnp.asarray(config.noise_search, jnp.result_type(dynamics.chol_raw))
    scaled = lambda factor: noise_floor(models.scale_noise(dynamics, factor), config)
    values = jax.vmap(lambda factor: batch_log_likelihood(key, scaled(factor), batch, env, config))(factors)  # (K, B)
    valid = jnp.all(jnp.isfinite(values), axis=0)
    means = jax.vmap(lambda v: _masked_mean(v, valid))(values)
    keep = config.noise_search.index(1.0)
    best = jnp.argmax(means)
    best = jnp.where(jnp.any(valid) & (means[best] > means[keep]), best, keep)
    return scaled(factors[best]), factors[best]


def _check_batch(batch: Batch, config: EMConfig, prior_ssm: GaussianSSM | None, env) -> None:
    observations, actions = batch.observations, batch.actions
    if actions.ndim != 3:
        raise ValueError(f"batch.actions must have shape (B, T, A), got {actions.shape}")
    if observations.shape[:2] != (actions.shape[0], actions.shape[1] + 1):
        raise ValueError(
            f"batch.observations must have shape (B, T+1, ...) = ({actions.shape[0]}, {actions.shape[1] + 1}, ...),"
            f" got {observations.shape}"
        )
    if config.prior_steps > 0 and prior_ssm is None:
        raise ValueError("EMConfig.prior_steps > 0 needs a prior_ssm")
    if batch.rewards is None and not env.reward_known:
        raise ValueError("batch.rewards is None, but the task's reward is learned (env.reward_known is False)")
    mask = batch.transition_mask
    if mask is not None and (tuple(mask.shape) != actions.shape[:2] or mask.dtype != jnp.bool_):
        raise ValueError(
            f"batch.transition_mask must be a bool array of shape (B, T) = {actions.shape[:2]}, got "
            f"{mask.dtype}{tuple(mask.shape)}"
        )


def _initial_carry(state: EMState, batch: Batch) -> _EMCarry:
    dtype = jnp.result_type(state.dynamics.chol_raw)
    zero = jnp.zeros((), dtype)
    num_traj, horizon = batch.actions.shape[:2]
    return _EMCarry(
        dynamics=state.dynamics,
        opt_state=state.opt_state,
        step_scale=state.step_scale,
        active=jnp.asarray(True),
        accepted=jnp.zeros((), jnp.int32),
        attempted=jnp.zeros((), jnp.int32),
        iterations=jnp.zeros((), jnp.int32),
        elbo_before=zero,
        elbo_after=zero,
        smoothed=zero,
        m_loss=zero,
        means=jnp.zeros((num_traj, horizon + 1, state.dynamics.chol_raw.shape[-1]), dtype),
        valid=jnp.ones((num_traj,), bool),
        non_finite=jnp.zeros((), jnp.int32),
        num_gated=jnp.zeros((), jnp.int32),
    )


def model_learning_step(
    key: jax.Array,
    state: EMState,
    batch: Batch,
    env,
    config: EMConfig,
    prior_ssm: GaussianSSM | None = None,
) -> tuple[EMState, EMInfo]:
    """One EMBRL model-learning step on a batch (Algorithm 1 lines 8-15).

    Args:
      key: PRNG key.
      state: model-learning state.
      batch: ``Batch`` of B trajectories.
      env: the task's known parts: ``observation_fn``, ``observation_cov``,
        ``init_mean``, ``init_cov``, ``reward_known`` and optionally
        ``observation_log_prob``.
      config: settings.
      prior_ssm: a prior model (e.g. a task's ``prior_ssm(1)``); its transition
        function replaces the learned one in the first E-step of each batch
        during the first ``config.prior_steps`` model-learning steps, with
        noise ``prior_ssm.transition_cov + noise_offset I``.

    Returns:
      ``(EMState, EMInfo)``.
    """
    _check_batch(batch, config, prior_ssm, env)
    ctx = _Context(
        batch=batch,
        env=env,
        config=config,
        prior_ssm=prior_ssm,
        step=state.step,
        gate_on=jnp.logical_and(config.gate_updates, _active_until(config.gate_steps, state.step)),
        select=jnp.logical_and(config.gate_smoothing, _active_until(config.gate_smoothing_steps, state.step)),
        optimizer=dynamics_optimizer(config),
        e_step=make_e_step(config),
    )
    key_em, key_reward = jax.random.split(key)
    keys = jax.random.split(key_em, config.em_iterations)
    dtype = jnp.result_type(state.dynamics.chol_raw)
    factor = jnp.ones((), dtype)
    if config.noise_search is not None and not config.known_noise:  # its own key: the other draws stay as they were
        dynamics, factor = searched_noise(jax.random.fold_in(key, 1), state.dynamics, batch, env, config)
        state = state._replace(dynamics=dynamics)
    c, _ = jax.lax.scan(
        functools.partial(_em_iteration, ctx), _initial_carry(state, batch), (jnp.arange(config.em_iterations), keys)
    )
    reward, reward_opt_state, reward_loss = state.reward, state.reward_opt_state, jnp.zeros((), dtype)
    if not env.reward_known:
        reward, reward_opt_state, reward_loss = fit_reward(
            key_reward, state.reward, state.reward_opt_state, c.means, batch.actions, batch.rewards, config, c.valid,
            batch.transition_mask,
        )
    new_state = EMState(c.dynamics, c.opt_state, reward, reward_opt_state, state.step + 1, c.step_scale)
    info = EMInfo(
        elbo_before=c.elbo_before,
        elbo_after=c.elbo_after,
        accept_rate=c.accepted.astype(dtype) / jnp.maximum(c.attempted, 1).astype(dtype),
        smoothed_fraction=c.smoothed / jnp.maximum(c.iterations, 1).astype(dtype),
        em_iterations_run=c.iterations,
        q_diag=jnp.diagonal(models.noise_cov(c.dynamics)),
        m_loss=c.m_loss,
        reward_loss=reward_loss,
        num_gated=c.num_gated,
        num_dropped=jnp.sum(~c.valid, dtype=jnp.int32),
        num_non_finite=c.non_finite,
        noise_factor=factor,
    )
    return new_state, info
