"""EMBRL model learning: E-step, evidence gating, M-step (paper §IV-VI, Algorithm 1 lines 7-15).

One *model-learning step* takes a batch of B trajectories and runs up to
``em_iterations`` EM iterations on it::

    for i in EM iterations:                       # while the batch is active
        E-step: filter (and smoother) with the inflated noise Q_hat (§V-A);
                per trajectory, keep the posterior (filtered or smoothed)
                with the higher ELBO under the learned Q_phi (§V-C)
        for j in M-steps:                         # while this iteration is active
            phi' = optax step on -Q(q', phi)       # q' this iteration's posterior
            j == 0: accept iff F(q', phi') - F(q, phi) >= -eps (§V-B), (q, phi)
                    the previous iteration's posterior and final parameters
            j > 0:  accept iff Q(q', phi') - Q(q', phi) >= -eps (H(q') is fixed)
            on rejection: j == 0 (right after an E-step) ends the batch;
                          j > 0 (after accepted updates) goes to the next E-step

``gated_update`` (one step, ``MStepState`` -> ``MStepState, MStepInfo``) and
``gated_m_steps`` (the loop on one posterior) are the M-step; the EM
iterations are a scan over them. All of it is masked ``lax.scan``/``lax.cond``
(no Python control flow on traced values), so a step jit-compiles once and
vmaps over seeds (``jax.vmap``).

Our reading of two points the paper leaves open, both documented in
``EMConfig``: gating compares batch means of the per-trajectory ``F`` and
``Q`` (nats per trajectory), and "the first EM iteration on each batch is
always performed" means the first E-step and the first gated M-step always
run; with no previous F on the batch that M-step is gated on Q (a rejection
then leaves the model unchanged and ends the batch).

Faults (not in the paper): with ``EMConfig.outlier_threshold`` the E-step's
filters gate outlying observations, and ``Q`` treats a gated observation as
missing (``EMInfo.num_gated``). A trajectory whose posterior or ELBO is not
finite is left out of every batch mean of the iteration (``EMInfo.num_dropped``)
instead of making them NaN; since the valid set can change between E-steps,
the F gate then compares means over different trajectories. No step writes a
non-finite parameter: such a candidate is rejected, gated or not
(``EMInfo.num_non_finite``); the regression steps drop trajectories with an
``inf`` and take an optimizer step only where it stays finite.

Also here: prior-assisted E-steps (§V-F), reward-model learning on posterior
means, and the baselines' model learners (TSR on true states, OR on
observations) on the same model class and optimizer.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

from embrl_jax import linalg, models
from embrl_jax.config import EMConfig
from embrl_jax.elbo import (
    gaussian_entropy,
    gaussian_expected_log_joint,
    particle_entropy,
    particle_expected_log_joint,
    particle_observation_terms,
    weighted_particle_entropy,
)
from embrl_jax.filters.kalman import GaussianPosterior, extended_kalman_filter, rts_smoother
from embrl_jax.filters.particle import backward_simulation_smoother, bootstrap_particle_filter, trace_ancestors
from embrl_jax.ssm import GaussianSSM

class EMState(NamedTuple):
    """Carried model-learning state."""

    dynamics: models.DynamicsParams
    opt_state: Any  # optax state of the dynamics optimizer
    reward: Any  # flax variables of the reward model (unused when the reward is known)
    reward_opt_state: Any
    step: jax.Array  # () int32, model-learning steps taken
    step_scale: jax.Array  # () multiplier of the M-step update, halved on each rejection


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


class Batch(NamedTuple):
    """A batch of B trajectories."""

    observations: jax.Array  # (B, T+1, O) (or (B, T+1, ...) with a custom observation density)
    actions: jax.Array  # (B, T, A)
    rewards: jax.Array | None = None  # (B, T); needed only where the reward is learned (env.reward_known False)


def _dynamics_optimizer(config: EMConfig) -> optax.GradientTransformation:
    """Clipped Adam, with its own step size for the noise factor ``chol_raw``."""

    def labels(params: models.DynamicsParams) -> models.DynamicsParams:
        return params.replace(net=jax.tree.map(lambda _: "net", params.net), chol_raw="noise")

    # A known noise gets zero updates: its Cholesky factor stays what em_init set.
    noise = optax.set_to_zero() if config.known_noise else optax.adam(config.noise_learning_rate)
    adam = optax.multi_transform(
        {"net": optax.adamw(config.learning_rate, weight_decay=config.weight_decay), "noise": noise}, labels
    )
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), adam)


def em_init(
    key: jax.Array, env, config: EMConfig, state_dim: int | None = None, angle_dims: tuple[int, ...] | None = None
) -> EMState:
    """Initial model-learning state for a task.

    Args:
      key: PRNG key.
      env: the task (``state_dim``, ``action_dim``).
      config: settings.
      state_dim: model state size; default ``env.state_dim`` (OR passes the
        observation size).
      angle_dims: the model state's angle coordinates, which the network sees
        as ``(sin, cos)`` under ``config.angle_features``; default the task's
        ``angle_dims`` (OR passes its observations'). Ignored without
        ``config.angle_features``.

    With ``config.known_noise`` the noise factor is the Cholesky factor of
    the task's ``transition_cov`` (``(state_dim, state_dim)``).

    Returns:
      ``EMState``.
    """
    key_dyn, key_rew = jax.random.split(key)
    dim = env.state_dim if state_dim is None else state_dim
    angles = model_angle_dims(env, config, angle_dims)
    dynamics = models.init_dynamics(key_dyn, dim, env.action_dim, config.hidden, config.init_noise, angles)
    return _em_state(key_rew, dynamics, dim, env, config)


def _em_state(key, dynamics: models.DynamicsParams, dim: int, env, config: EMConfig) -> EMState:
    """The state of fresh dynamics: known noise if asked, a reward model from ``key``, fresh optimizers."""
    if config.known_noise:
        dynamics = dynamics.replace(chol_raw=_known_chol_raw(env, dim, dynamics.chol_raw.dtype))
    reward = models.init_reward(key, dim, env.action_dim, config.hidden)
    opt = _dynamics_optimizer(config)
    rew_opt = optax.adam(config.reward_learning_rate)
    return EMState(
        dynamics, opt.init(dynamics), reward, rew_opt.init(reward), jnp.zeros((), jnp.int32), jnp.ones((), dynamics.chol_raw.dtype)
    )


def em_init_parametric(
    key: jax.Array, params, mean_fn, env, config: EMConfig, state_dim: int | None = None
) -> EMState:
    """Initial model-learning state of a parametric transition ``f(s, a) = mean_fn(params, s, a)``.

    The same EM as the network's (``model_learning_step``: the E-step of
    ``config.estimator``, gated M-steps on ``params`` and on ``Q_phi``, the
    noise floor and inflation), on any pytree of float parameters and a pure
    ``mean_fn(params, state (D,), action (A,)) -> (D,)``: a physical model's
    constants, for instance. ``config.learning_rate`` is the parameters' Adam
    step size and ``config.weight_decay`` pulls them to zero (keep it 0 for
    physical constants); ``config.hidden`` and ``angle_features`` do not apply.
    With ``config.known_noise`` the noise is the task's ``transition_cov``.

    Args:
      key: PRNG key (for the reward model, learned where ``env.reward_known``
        is False).
      params: initial parameters.
      mean_fn: the mean map.
      env: the task's known parts (``action_dim``, ``state_dim`` unless given).
      config: settings.
      state_dim: the model's state size; default ``env.state_dim``.

    Returns:
      ``EMState``, for ``model_learning_step``.
    """
    dim = env.state_dim if state_dim is None else state_dim
    dynamics = models.parametric_dynamics(params, mean_fn, dim, config.init_noise)
    out = jax.eval_shape(models.transition_fn(dynamics), jnp.zeros(dim), jnp.zeros(env.action_dim))
    if tuple(out.shape) != (dim,):
        raise ValueError(f"mean_fn(params, state, action) must return shape ({dim},), got {tuple(out.shape)}")
    return _em_state(key, dynamics, dim, env, config)


def model_angle_dims(env, config: EMConfig, angle_dims: tuple[int, ...] | None = None) -> tuple[int, ...]:
    """The coordinates a learned network embeds as ``(sin, cos)``: none unless ``config.angle_features``.

    ``angle_dims`` overrides the task's state ``angle_dims`` (a model of the
    observations passes the task's ``obs_angle_dims``).
    """
    if not config.angle_features:
        return ()
    return tuple(getattr(env, "angle_dims", ())) if angle_dims is None else tuple(angle_dims)


def _known_chol_raw(env, dim: int, dtype) -> jax.Array:
    """``chol_raw`` (strict lower part of L, log of its diagonal) of the task's transition noise."""
    cov = getattr(env, "transition_cov", None)
    if cov is None and hasattr(env, "true_ssm"):
        cov = env.true_ssm().transition_cov
    if cov is None:
        raise ValueError("EMConfig.known_noise needs a task with transition_cov (or true_ssm())")
    cov = jnp.asarray(cov, dtype)
    if cov.shape != (dim, dim):
        raise ValueError(f"EMConfig.known_noise: the task's transition_cov must be ({dim}, {dim}), got {cov.shape}")
    chol = linalg.cholesky(cov)
    return jnp.tril(chol, -1) + jnp.diag(jnp.log(jnp.diagonal(chol)))


def _project(params: models.DynamicsParams, config: EMConfig) -> models.DynamicsParams:
    """The noise floor of a learned ``Q_phi`` (a known one is left as it is)."""
    return params if config.known_noise else _floored(params, config.min_noise)


def _floored(params: models.DynamicsParams, min_noise: float) -> models.DynamicsParams:
    raw = params.chol_raw
    diag = jnp.maximum(jnp.diagonal(raw), 0.5 * jnp.log(min_noise))
    return params.replace(chol_raw=jnp.tril(raw, -1) + jnp.diag(diag))


def filter_noise(params: models.DynamicsParams, config: EMConfig, step: jax.Array) -> jax.Array:
    """The decoupled, inflated transition noise ``Q_hat`` used only by the E-step (§V-A)."""
    q = models.noise_cov(params)
    if config.inflation == "offset":
        offset = config.noise_offset * config.noise_offset_decay ** step.astype(q.dtype)
        return q + offset * jnp.eye(q.shape[-1], dtype=q.dtype)
    scale = 1.0 + (config.noise_scale - 1.0) * config.noise_scale_decay ** step.astype(q.dtype)
    return scale * q


def all_finite(tree) -> jax.Array:
    """``()`` bool: every floating-point entry of ``tree`` is finite."""
    flags = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    return functools.reduce(jnp.logical_and, flags, jnp.asarray(True))


def finite_trajectories(tree) -> jax.Array:
    """``(B,)`` bool: trajectory ``b``'s floating-point entries of ``tree`` (leaves batched on axis 0) are finite."""
    leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    flags = [jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=-1) for x in leaves]
    return functools.reduce(jnp.logical_and, flags[1:], flags[0])


def _keep_finite(ok: jax.Array, new, old):
    """``new`` where ``ok`` (``()`` bool), else ``old``, leaf by leaf."""
    return jax.tree.map(lambda x, y: jnp.where(ok, x, y), new, old)


# ---------------------------------------------------------------------------
# E-step: posteriors and their ELBOs, one trajectory (vmapped by the caller).


class ParticlePosterior(NamedTuple):
    """Trajectories representing ``q(s_{0:T})`` for the Monte Carlo ``Q``."""

    trajectories: jax.Array  # (M, T+1, D)


def expected_log_joint(
    ssm: GaussianSSM, posterior, observations, actions, observation_log_prob=None, observation_terms=None
) -> jax.Array:
    """``Q(phi; q)`` of one trajectory for either posterior type; ``()``.

    ``observation_terms``: a particle posterior's precomputed
    ``particle_observation_terms`` ``(M,)``, instead of an
    ``observation_log_prob``; None for a Gaussian posterior.
    """
    if isinstance(posterior, ParticlePosterior):
        return particle_expected_log_joint(
            ssm,
            posterior.trajectories,
            observations,
            actions,
            observation_log_prob=observation_log_prob,
            observation_terms=observation_terms,
        )
    return gaussian_expected_log_joint(ssm, posterior, observations, actions)


class EStepOut(NamedTuple):
    """The E-step's selected posterior of one trajectory."""

    posterior: Any  # GaussianPosterior or ParticlePosterior, the selected one
    entropy: jax.Array  # () H(q) of the selected posterior
    used_smoothed: jax.Array  # () bool
    elbo: jax.Array  # () ELBO of the selected posterior under the learned model
    elbo_filtered: jax.Array  # () ELBO of the filtered candidate
    elbo_smoothed: jax.Array  # () ELBO of the smoothed candidate (the filtered one's without a smoother)
    gated: jax.Array  # (T+1,) bool, observations the filter's outlier gate treated as missing (Q leaves them out)
    # (M,) the selected particle paths' observation terms (``particle_observation_terms``), which the
    # M-steps reuse: the observation model is known, so they do not change with the dynamics. None for
    # Gaussian posteriors.
    observation_terms: jax.Array | None = None


def _select(use_smoothed, smoothed, filtered):
    return jax.tree.map(lambda s, f: jnp.where(use_smoothed, s, f), smoothed, filtered)


def _gated_choice(select, smoothed, h_s, elbo_s, filtered, h_f, elbo_f, gated, terms_s=None, terms_f=None) -> EStepOut:
    """The candidate with the higher ELBO (the smoothed one on ties, or outright when not ``select``).

    Where only one candidate's ELBO is finite (a smoother that carried an
    overflow backwards), that one is used, whatever ``select`` says.
    ``terms_s``, ``terms_f``: particle candidates' observation terms.
    """
    finite_s, finite_f = jnp.isfinite(elbo_s), jnp.isfinite(elbo_f)
    use_s = jnp.where(finite_s == finite_f, jnp.logical_or(~select, elbo_s >= elbo_f), finite_s)
    return EStepOut(
        posterior=_select(use_s, smoothed, filtered),
        entropy=jnp.where(use_s, h_s, h_f),
        used_smoothed=use_s,
        elbo=jnp.where(use_s, elbo_s, elbo_f),
        elbo_filtered=elbo_f,
        elbo_smoothed=elbo_s,
        gated=gated,
        observation_terms=None if terms_s is None else jnp.where(use_s, terms_s, terms_f),
    )


def scored_observations(observations: jax.Array, gated: jax.Array) -> jax.Array:
    """``observations`` with the rows the outlier gate rejected set to NaN (missing): what ``Q`` scores.

    Args:
      observations: ``(..., T+1, O)`` (or ``(..., T+1, *obs_shape)``).
      gated: ``(..., T+1)`` bool.
    """
    mask = gated.reshape(gated.shape + (1,) * (observations.ndim - gated.ndim))
    return jnp.where(mask, jnp.nan, observations)


def e_step(
    key: jax.Array,
    filter_ssm: GaussianSSM,
    model_ssm: GaussianSSM,
    observations: jax.Array,
    actions: jax.Array,
    config: EMConfig,
    select: jax.Array,
    observation_log_prob: Callable | None = None,
) -> EStepOut:
    """Posterior of one trajectory with evidence-gated smoothing (§V-C).

    Each candidate's ELBO is ``Q + H`` under the learned model. With particles
    both are estimated from M paths (the smoother's, or ancestor-traced ones
    for the filter) with ``config.entropy_estimator``; with ``"marginal"`` the
    filtered candidate's entropy is the paper's plug-in on the filter's
    weighted particles.

    Args:
      key: PRNG key (particle estimator only).
      filter_ssm: the model the filter/smoother runs on (``Q_hat``, or the prior).
      model_ssm: the learned model (``Q_phi``) whose ELBO ranks the posteriors.
      observations: ``(T+1, O)``.
      actions: ``(T, A)``.
      config: settings.
      select: ``()`` bool; when False the smoothed posterior is used outright.
      observation_log_prob: the task's custom observation density, if any.

    Returns:
      ``EStepOut``.
    """
    return _E_STEPS[config.estimator](
        key, filter_ssm, model_ssm, observations, actions, config, select, observation_log_prob
    )


def _gaussian_e_step(key, filter_ssm, model_ssm, observations, actions, config, select, observation_log_prob):
    """EK-EMBRL's E-step: EKF and RTS smoother, closed-form Q and H (§VI-A)."""
    del key, observation_log_prob  # deterministic; Gaussian observation model
    filt = extended_kalman_filter(filter_ssm, observations, actions, outlier_threshold=config.outlier_threshold)
    smooth = rts_smoother(filt)
    gated = filt.gated
    if config.outlier_threshold is not None:
        observations = scored_observations(observations, gated)
    filt = GaussianPosterior(filt.means, filt.covs, filt.cross_covs, filt.log_likelihood, filt.num_gated)
    h_f, h_s = gaussian_entropy(filt), gaussian_entropy(smooth)
    elbo_f = gaussian_expected_log_joint(model_ssm, filt, observations, actions) + h_f
    elbo_s = gaussian_expected_log_joint(model_ssm, smooth, observations, actions) + h_s
    return _gated_choice(select, smooth, h_s, elbo_s, filt, h_f, elbo_f, gated)


def _particle_e_step(key, filter_ssm, model_ssm, observations, actions, config, select, observation_log_prob):
    """P-EMBRL's E-step: bootstrap PF and backward-simulation (or ancestor) paths, Monte Carlo Q and H (§VI-B)."""
    key_pf, key_trace, key_smooth = jax.random.split(key, 3)
    pf = bootstrap_particle_filter(
        key_pf,
        filter_ssm,
        observations,
        actions,
        config.num_particles,
        resampling=config.resampling,
        ess_threshold=config.ess_threshold,
        observation_log_prob=observation_log_prob,
        outlier_threshold=config.outlier_threshold,
        keep_transition_means=config.particle_smoother == "backward",  # the smoother reuses f(s_t^j, a_t)
    )
    if config.outlier_threshold is not None:
        observations = scored_observations(observations, pf.gated)
    traced = ParticlePosterior(trace_ancestors(key_trace, pf, config.num_smoothed))
    if config.entropy_estimator == "marginal":
        h_f = weighted_particle_entropy(pf.particles, pf.log_weights)
    else:
        h_f = particle_entropy(traced.trajectories, config.entropy_estimator)
    terms_f = particle_observation_terms(model_ssm, traced.trajectories, observations, observation_log_prob)
    elbo_f = expected_log_joint(model_ssm, traced, observations, actions, observation_terms=terms_f) + h_f
    if config.particle_smoother == "ancestors":
        return EStepOut(traced, h_f, jnp.asarray(False), elbo_f, elbo_f, elbo_f, pf.gated, terms_f)
    smooth = ParticlePosterior(backward_simulation_smoother(key_smooth, filter_ssm, pf, actions, config.num_smoothed))
    h_s = particle_entropy(smooth.trajectories, config.entropy_estimator)
    terms_s = particle_observation_terms(model_ssm, smooth.trajectories, observations, observation_log_prob)
    elbo_s = expected_log_joint(model_ssm, smooth, observations, actions, observation_terms=terms_s) + h_s
    return _gated_choice(select, smooth, h_s, elbo_s, traced, h_f, elbo_f, pf.gated, terms_s, terms_f)


_E_STEPS = {"ekf": _gaussian_e_step, "pf": _particle_e_step}  # EMConfig.estimator -> E-step


# ---------------------------------------------------------------------------
# The gated M-step (§V-B): one update, and the loop of them on one posterior.


class MStepState(NamedTuple):
    """Carried state of the gated M-steps on one posterior."""

    dynamics: models.DynamicsParams
    opt_state: Any  # optax state of the dynamics optimizer
    step_scale: jax.Array  # () multiplier of the update, halved on each rejection
    running: jax.Array  # () bool, this EM iteration's M-steps continue
    loss: jax.Array  # () -Q(q, phi) per trajectory per time step at the current phi
    grads: Any = None  # its gradient at phi (None: not computed yet; gated_update computes both)


class MStepInfo(NamedTuple):
    """Diagnostics of one gated update (stacked to ``(m_steps,)`` by ``gated_m_steps``)."""

    attempted: jax.Array  # () bool, the update was tried (its iteration had not stopped)
    accepted: jax.Array  # () bool
    improvement: jax.Array  # () the gated gain F or Q, nats per trajectory (0 when not attempted)
    non_finite: jax.Array  # () bool, rejected because the candidate or its loss was not finite


def gated_update(
    state: MStepState,
    loss_fn: Callable,
    optimizer: optax.GradientTransformation,
    config: EMConfig,
    gate_on: jax.Array,
    horizon: int,
    reference: jax.Array | None = None,
    use_reference: jax.Array | bool = True,
    carry_grads: bool = True,
) -> tuple[MStepState, MStepInfo]:
    """One optax step on ``loss_fn``, kept iff the evidence did not fall by more than eps.

    With ``loss_fn(phi) = -Q(q, phi) / (T+1)`` the gain is ``Q(q, phi') - Q(q,
    phi)`` (nats per trajectory); with ``reference = F(q_old, phi) - H(q)``
    it is ``Q(q, phi') + H(q) - F(q_old, phi) = F(q, phi') - F(q_old, phi)``,
    the gate of the first M-step after an E-step. Accepted iff ``gain >= -eps``
    (or the gate is off) and the candidate and its loss are finite.

    Args:
      state: ``MStepState``.
      loss_fn: ``DynamicsParams -> ()``, ``-Q`` per trajectory per time step.
      optimizer: the dynamics optimizer.
      config: ``gate_tolerance``, ``min_noise``, ``known_noise``.
      gate_on: ``()`` bool.
      horizon: T (the loss is per time step: ``T+1`` of them).
      reference: optional ``()``, see above (None: the Q gate).
      use_reference: ``()`` bool, gate on ``reference`` (else on Q).
      carry_grads: with True the loss and gradient at the candidate come from
        one ``value_and_grad`` pass and are carried in the state, so the next
        update starts from them: an accepted update costs one forward-backward
        pass, not a forward-backward at ``phi`` plus a forward at ``phi'``.
        With False (a stochastic ``loss_fn`` drawn anew for each update) the
        gradient is taken at ``phi`` and the candidate gets a forward pass
        only, both on this update's draw; nothing is carried.

    Returns:
      ``(MStepState, MStepInfo)``; a rejected update leaves the parameters and
      optimizer state as they were and stops the loop (``running`` False).
    """
    if state.grads is None or not carry_grads:
        loss, grads = jax.value_and_grad(loss_fn)(state.dynamics)
    else:
        loss, grads = state.loss, state.grads
    updates, opt_state = optimizer.update(grads, state.opt_state, state.dynamics)
    updates = jax.tree.map(lambda u: state.step_scale * u, updates)
    candidate = _project(optax.apply_updates(state.dynamics, updates), config)
    if carry_grads:
        new_loss, new_grads = jax.value_and_grad(loss_fn)(candidate)
    else:
        new_loss, new_grads = loss_fn(candidate), None
    improvement = (loss - new_loss) * (horizon + 1)  # Q(q, phi') - Q(q, phi)
    if reference is not None:
        improvement = jnp.where(use_reference, -new_loss * (horizon + 1) - reference, improvement)
    # A non-finite candidate (or loss there) is rejected even when the gate is off.
    finite = jnp.isfinite(new_loss) & all_finite(candidate)
    accept = finite & (~gate_on | (improvement >= -config.gate_tolerance))
    pick = functools.partial(_keep_finite, accept)
    # Not in the paper: a rejected update halves the step for the next attempt
    # (accepted ones grow it back), so a batch retried later does not repeat
    # the rejected step forever.
    scale = jnp.where(accept, jnp.minimum(1.0, 1.25 * state.step_scale), jnp.maximum(0.5 * state.step_scale, 1e-3))
    new_state = MStepState(
        dynamics=pick(candidate, state.dynamics),
        opt_state=pick(opt_state, state.opt_state),
        step_scale=scale,
        running=accept,
        loss=jnp.where(accept, new_loss, loss),
        grads=pick(new_grads, grads) if carry_grads else None,
    )
    return new_state, MStepInfo(jnp.asarray(True), accept, improvement, ~finite)


def gated_m_steps(
    state: MStepState,
    loss_fn: Callable,
    optimizer: optax.GradientTransformation,
    config: EMConfig,
    gate_on: jax.Array,
    horizon: int,
    reference: jax.Array,
    use_reference: jax.Array,
    key: jax.Array | None = None,
) -> tuple[MStepState, MStepInfo]:
    """Up to ``config.m_steps`` gated updates on one posterior, stopping at the first rejection.

    The first update is gated on ``F`` against ``reference`` where
    ``use_reference`` (``gated_update``), on ``Q`` otherwise; the later ones
    on ``Q``.

    Args:
      state: ``MStepState`` with ``running`` True.
      loss_fn: ``DynamicsParams -> ()``, or with ``key`` a stochastic loss
        ``(DynamicsParams, key) -> ()``: each update draws its own key and
        gates on the same draw (common random numbers).
      optimizer, config, gate_on, horizon: as for ``gated_update``.
      reference: ``()`` ``F(q_old, phi) - H(q)``.
      use_reference: ``()`` bool.
      key: PRNG key of the stochastic loss (None: ``loss_fn`` is deterministic).

    Returns:
      ``(MStepState, MStepInfo)`` with ``(m_steps,)`` info fields.
    """
    if key is None and state.grads is None:  # the scan carries the loss and gradient at the current phi
        loss, grads = jax.value_and_grad(loss_fn)(state.dynamics)
        state = state._replace(loss=loss, grads=grads)
    skipped = MStepInfo(jnp.asarray(False), jnp.asarray(False), jnp.zeros((), state.loss.dtype), jnp.asarray(False))
    update = functools.partial(gated_update, optimizer=optimizer, config=config, gate_on=gate_on, horizon=horizon)
    keys = None if key is None else jax.random.split(key, config.m_steps)  # None: no draws to scan over

    def _m_step(carry: MStepState, inputs):
        """One gated update (skipped once the iteration has stopped)."""
        index, key_draw = inputs
        first = jnp.logical_and(use_reference, index == 0)
        draw = loss_fn if key is None else functools.partial(loss_fn, key=key_draw)
        run = functools.partial(update, loss_fn=draw, reference=reference, use_reference=first,
                                carry_grads=key is None)
        return jax.lax.cond(carry.running, run, lambda c: (c, skipped), carry)

    return jax.lax.scan(_m_step, state, (jnp.arange(config.m_steps), keys))


# ---------------------------------------------------------------------------
# The model-learning step: EM iterations on one batch.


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


def _posterior_means(posterior) -> jax.Array:
    if isinstance(posterior, ParticlePosterior):
        return jnp.mean(posterior.trajectories, axis=-3)
    return posterior.means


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
    one = lambda posterior, o, a, terms: expected_log_joint(ssm, posterior, o, a, observation_terms=terms)
    values = jax.vmap(one)(scored.posterior, scored.observations, scored.actions, scored.observation_terms)
    return _masked_mean(values, scored.valid)


def _m_loss(dynamics: models.DynamicsParams, scored: _Scored, ctx: _Context) -> jax.Array:
    """The M-step's loss: ``-Q`` per trajectory per time step at the projected parameters."""
    return -_batch_q(_project(dynamics, ctx.config), scored, ctx) / (ctx.batch.actions.shape[1] + 1)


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
    return ParticlePosterior(jax.vmap(lambda paths, pick: paths[pick])(trajectories, picks))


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
        posterior=ParticlePosterior(take(trajectories, picks)),
        observation_terms=take(scored.observation_terms, picks),
    )
    return _m_loss(dynamics, subset, ctx)


def _e_step_all(keys: jax.Array, filter_ssm: GaussianSSM, model_ssm: GaussianSSM, ctx: _Context) -> EStepOut:
    """``e_step`` on every trajectory of the batch (keys ``(B,)``)."""
    obs_log_prob = getattr(ctx.env, "observation_log_prob", None)
    one = lambda k, o, a: e_step(k, filter_ssm, model_ssm, o, a, ctx.config, ctx.select, obs_log_prob)
    return jax.vmap(one)(keys, ctx.batch.observations, ctx.batch.actions)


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
        means=_posterior_means(scored.posterior),
        valid=scored.valid,
        num_gated=jnp.sum(out.gated, dtype=jnp.int32),
    )


def _em_iteration(ctx: _Context, carry: _EMCarry, inputs) -> tuple[_EMCarry, None]:
    """One EM iteration (skipped once the batch has ended)."""
    index, key = inputs
    run = functools.partial(_run_em_iteration, ctx, index=index, key=key)
    return jax.lax.cond(carry.active, run, lambda c: c, carry), None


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
        optimizer=_dynamics_optimizer(config),
    )
    key_em, key_reward = jax.random.split(key)
    keys = jax.random.split(key_em, config.em_iterations)
    c, _ = jax.lax.scan(
        functools.partial(_em_iteration, ctx), _initial_carry(state, batch), (jnp.arange(config.em_iterations), keys)
    )
    dtype = jnp.result_type(state.dynamics.chol_raw)
    reward, reward_opt_state, reward_loss = state.reward, state.reward_opt_state, jnp.zeros((), dtype)
    if not env.reward_known:
        reward, reward_opt_state, reward_loss = fit_reward(
            key_reward, state.reward, state.reward_opt_state, c.means, batch.actions, batch.rewards, config, c.valid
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
    )
    return new_state, info


class _Rows(NamedTuple):
    """Transitions ``(x_t, a_t, x_{t+1})`` of a batch, the non-finite ones zeroed and masked out."""

    inputs: jax.Array  # (B, T, X) x_t
    actions: jax.Array  # (B, T, A)
    targets: jax.Array  # (B, T, X) x_{t+1}
    valid: jax.Array  # (B, T) bool, all three finite (and the trajectory not left out)


def transition_rows(inputs: jax.Array, actions: jax.Array, keep: jax.Array | None = None) -> _Rows:
    """The transitions of ``inputs (B, T+1, X)`` and ``actions (B, T, A)``, rows with a non-finite entry masked.

    ``keep`` ``(B,)`` bool leaves whole trajectories out. Masked rows are set
    to zeros, so that a model evaluated on them stays finite (and so does its
    gradient, which the mask multiplies by zero).
    """
    x, nxt = inputs[:, :-1], inputs[:, 1:]
    finite = lambda v: jnp.all(jnp.isfinite(v), axis=-1)
    valid = finite(x) & finite(nxt) & finite(actions)
    if keep is not None:
        valid = valid & keep[:, None]
    zero = lambda v: jnp.where(valid[..., None], v, jnp.zeros_like(v))
    return _Rows(zero(x), zero(actions), zero(nxt), valid)


def faulty_trajectories(inputs: jax.Array, actions: jax.Array) -> jax.Array:
    """``(B,)`` bool: trajectories with an infinite input or a non-finite action (a NaN input is a missing entry)."""
    flat = lambda v: v.reshape(v.shape[0], -1)
    return jnp.any(jnp.isinf(flat(inputs)), axis=-1) | ~jnp.all(jnp.isfinite(flat(actions)), axis=-1)


def fit_reward(key, params, opt_state, states, actions, rewards, config: EMConfig, valid=None):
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

    Returns:
      ``(params, opt_state, final MSE)``; an update to non-finite parameters is not taken.
    """
    del key
    optimizer = optax.adam(config.reward_learning_rate)
    rows = transition_rows(jax.lax.stop_gradient(states), actions, valid)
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
        return _keep_finite(all_finite(new_p), (new_p, new_o), (p, o)), loss

    (params, opt_state), _ = jax.lax.scan(_step, (params, opt_state), None, length=config.reward_steps)
    return params, opt_state, loss_fn(params)


# ---------------------------------------------------------------------------
# Baselines: regression on true states (TSR) or observations (OR).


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
    rows = transition_rows(inputs, actions, keep)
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
        ok = all_finite(grads) & all_finite(candidate)
        return _keep_finite(ok, (candidate, new_opt_state), carry), ok

    return jax.lax.scan(_step, init, None, length=num_steps)


def regression_step(
    key: jax.Array,
    state: EMState,
    inputs: jax.Array,
    actions: jax.Array,
    rewards: jax.Array,
    config: EMConfig,
    learn_reward: bool,
) -> tuple[EMState, EMInfo]:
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
    keep = ~faulty_trajectories(inputs, actions)
    loss_fn = lambda d: regression_loss(_project(d, config), inputs, actions, keep)
    num_steps = config.em_iterations * config.m_steps
    (dynamics, opt_state), accepted = guarded_adam_steps(
        loss_fn, _dynamics_optimizer(config), (state.dynamics, state.opt_state), num_steps,
        functools.partial(_project, config=config),
    )
    dtype = jnp.result_type(dynamics.chol_raw)
    reward, reward_opt_state, reward_loss = state.reward, state.reward_opt_state, jnp.zeros((), dtype)
    if learn_reward:
        reward, reward_opt_state, reward_loss = fit_reward(
            key, state.reward, state.reward_opt_state, inputs, actions, rewards, config, keep
        )
    zero = jnp.zeros((), dtype)
    undefined = jnp.full((), jnp.nan, dtype)  # regression has no posterior, so no ELBO
    info = EMInfo(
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
    return EMState(dynamics, opt_state, reward, reward_opt_state, state.step + 1, state.step_scale), info


def one_step_error(
    dynamics: models.DynamicsParams, states: jax.Array, actions: jax.Array, true_next: jax.Array | None = None
) -> jax.Array:
    """Mean squared one-step prediction error of the learned mean map on true states.

    Args:
      dynamics: parameters.
      states: ``(B, T+1, D)`` true states.
      actions: ``(B, T, A)``.
      true_next: optional ``(B, T, D)`` noise-free targets ``f(s_t, a_t)``
        (default: the observed ``s_{t+1}``, which includes transition noise).

    Returns:
      ``()``: mean over trajectories, steps and state dimensions.
    """
    f = models.transition_fn(dynamics)
    pred = jax.vmap(jax.vmap(f))(states[:, :-1], actions)
    target = states[:, 1:] if true_next is None else true_next
    return jnp.mean((pred - target) ** 2)
