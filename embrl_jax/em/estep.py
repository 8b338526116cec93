"""The E-step (§V-C, §VI): the posterior of one trajectory and its ELBO, filtered or smoothed.

EK-EMBRL runs an EKF and an RTS smoother and scores them in closed form;
P-EMBRL runs a bootstrap particle filter and backward simulation (or traces
ancestors) and scores them by Monte Carlo. Evidence-gated smoothing keeps the
candidate with the higher ELBO under the learned model.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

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


class ParticlePosterior(NamedTuple):
    """Trajectories representing ``q(s_{0:T})`` for the Monte Carlo ``Q``."""

    trajectories: jax.Array  # (M, T+1, D)
    transition_mask: jax.Array | None = None  # (T,) bool, the steps that happened (None: all)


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
            transition_mask=posterior.transition_mask,
        )
    return gaussian_expected_log_joint(ssm, posterior, observations, actions, posterior.transition_mask)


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


class EStep(NamedTuple):
    """The E-step of one ``EMConfig``, resolved once by ``make_e_step``: what the model-learning step calls.

    The step calls these functions and never asks which estimator, smoother
    or entropy estimator the configuration names.
    """

    # (key, filter_ssm, model_ssm, observations (T+1, O), actions (T, A), select () bool, observation_log_prob,
    # transition_mask (T,) or None) -> EStepOut: the posterior of one trajectory with evidence-gated smoothing
    # (``e_step``); the posterior carries the mask, so its Q and entropy count only the steps that happened
    posterior: Callable[..., EStepOut]
    # (ssm, posterior, observations, actions, observation_terms) -> () Q(phi; q) of one trajectory; the
    # particle posterior's observation terms are its E-step's (the Gaussian one's are None)
    expected_log_joint: Callable[..., jax.Array]
    means: Callable[[Any], jax.Array]  # posterior (..., ) -> its means (..., T+1, D)
    # (key, ssm, observations (T+1, O), actions (T, A), observation_log_prob, transition_mask) -> () the
    # filter's log p(o | a) under ``ssm``: exact for the EKF's linearization, the PF's unbiased-likelihood
    # estimate's log with particles
    log_likelihood: Callable[..., jax.Array]


def make_e_step(config: EMConfig) -> EStep:
    """``config.estimator``'s E-step: EKF and RTS (``"ekf"``) or particles (``"pf"``, with its smoother and entropy)."""
    if config.estimator == "ekf":
        return EStep(functools.partial(_gaussian_e_step, config=config), _gaussian_q, lambda posterior: posterior.means,
                     functools.partial(_gaussian_log_likelihood, config=config))
    if config.entropy_estimator == "marginal":  # the paper's plug-in on the filter's weighted particles
        filtered_entropy = lambda pf, paths: weighted_particle_entropy(pf.particles, pf.log_weights,
                                                                       pf.transition_mask)
    else:
        filtered_entropy = lambda pf, paths: particle_entropy(paths, config.entropy_estimator, pf.transition_mask)
    posterior = {"backward": _particle_e_step, "ancestors": _ancestor_e_step}[config.particle_smoother]
    return EStep(
        functools.partial(posterior, config=config, filtered_entropy=filtered_entropy),
        _particle_q,
        lambda posterior: jnp.mean(posterior.trajectories, axis=-3),
        functools.partial(_particle_log_likelihood, config=config),
    )


def e_step(
    key: jax.Array,
    filter_ssm: GaussianSSM,
    model_ssm: GaussianSSM,
    observations: jax.Array,
    actions: jax.Array,
    config: EMConfig,
    select: jax.Array,
    observation_log_prob: Callable | None = None,
    transition_mask: jax.Array | None = None,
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
      transition_mask: optional ``(T,)`` bool, the steps that happened
        (an episode that ended early; ``embrl_jax.ssm``).

    Returns:
      ``EStepOut``.
    """
    return make_e_step(config).posterior(key, filter_ssm, model_ssm, observations, actions, select,
                                         observation_log_prob, transition_mask)


def _gaussian_q(ssm, posterior, observations, actions, observation_terms=None):
    del observation_terms  # the Gaussian observation model is evaluated in closed form
    return gaussian_expected_log_joint(ssm, posterior, observations, actions, posterior.transition_mask)


def _particle_q(ssm, posterior, observations, actions, observation_terms=None):
    return particle_expected_log_joint(ssm, posterior.trajectories, observations, actions,
                                       observation_terms=observation_terms, transition_mask=posterior.transition_mask)


def _gaussian_log_likelihood(key, ssm, observations, actions, observation_log_prob, transition_mask=None, *, config):
    del key, observation_log_prob  # deterministic; Gaussian observation model
    return extended_kalman_filter(ssm, observations, actions, outlier_threshold=config.outlier_threshold,
                                  transition_mask=transition_mask).log_likelihood


def _configured_pf(key, ssm, observations, actions, observation_log_prob, config, keep_transition_means=False,
                   transition_mask=None):
    """``bootstrap_particle_filter`` with ``config``'s particles, resampling and outlier gate."""
    return bootstrap_particle_filter(
        key,
        ssm,
        observations,
        actions,
        config.num_particles,
        resampling=config.resampling,
        ess_threshold=config.ess_threshold,
        observation_log_prob=observation_log_prob,
        outlier_threshold=config.outlier_threshold,
        keep_transition_means=keep_transition_means,
        transition_mask=transition_mask,
    )


def _particle_log_likelihood(key, ssm, observations, actions, observation_log_prob, transition_mask=None, *, config):
    return _configured_pf(key, ssm, observations, actions, observation_log_prob, config,
                          transition_mask=transition_mask).log_likelihood


def _gaussian_e_step(key, filter_ssm, model_ssm, observations, actions, select, observation_log_prob,
                     transition_mask=None, *, config):
    """EK-EMBRL's E-step: EKF and RTS smoother, closed-form Q and H (§VI-A)."""
    del key, observation_log_prob  # deterministic; Gaussian observation model
    filt = extended_kalman_filter(filter_ssm, observations, actions, outlier_threshold=config.outlier_threshold,
                                  transition_mask=transition_mask)
    smooth = rts_smoother(filt)
    gated = filt.gated
    if config.outlier_threshold is not None:
        observations = scored_observations(observations, gated)
    filt = GaussianPosterior(filt.means, filt.covs, filt.cross_covs, filt.log_likelihood, filt.num_gated,
                             transition_mask)
    h_f, h_s = gaussian_entropy(filt, transition_mask), gaussian_entropy(smooth, transition_mask)
    elbo_f = _gaussian_q(model_ssm, filt, observations, actions) + h_f
    elbo_s = _gaussian_q(model_ssm, smooth, observations, actions) + h_s
    return _gated_choice(select, smooth, h_s, elbo_s, filt, h_f, elbo_f, gated)


class _Filtered(NamedTuple):
    """The particle E-step's filtered candidate: the filter, its traced paths and their scores."""

    pf: Any  # the bootstrap particle filter's output
    observations: jax.Array  # (T+1, O) with the gated rows missing
    traced: ParticlePosterior
    entropy: jax.Array  # ()
    terms: jax.Array  # (M,) the paths' observation terms
    elbo: jax.Array  # ()


def _particle_filtered(key_pf, key_trace, filter_ssm, model_ssm, observations, actions, observation_log_prob, config,
                       filtered_entropy, keep_transition_means, transition_mask) -> _Filtered:
    """The bootstrap PF and ``config.num_smoothed`` ancestor-traced paths, scored by Monte Carlo."""
    # keep_transition_means: the backward smoother reuses f(s_t^j, a_t)
    pf = _configured_pf(key_pf, filter_ssm, observations, actions, observation_log_prob, config, keep_transition_means,
                        transition_mask)
    if config.outlier_threshold is not None:
        observations = scored_observations(observations, pf.gated)
    traced = ParticlePosterior(trace_ancestors(key_trace, pf, config.num_smoothed), transition_mask)
    h_f = filtered_entropy(pf, traced.trajectories)
    terms_f = particle_observation_terms(model_ssm, traced.trajectories, observations, observation_log_prob,
                                         transition_mask)
    elbo_f = _particle_q(model_ssm, traced, observations, actions, observation_terms=terms_f) + h_f
    return _Filtered(pf, observations, traced, h_f, terms_f, elbo_f)


def _ancestor_e_step(key, filter_ssm, model_ssm, observations, actions, select, observation_log_prob,
                     transition_mask=None, *, config, filtered_entropy):
    """P-EMBRL's E-step without a smoother: the filter's ancestor-traced paths (§VI-B)."""
    del select  # one candidate
    key_pf, key_trace, _ = jax.random.split(key, 3)  # the backward E-step's keys, so both filter alike
    f = _particle_filtered(key_pf, key_trace, filter_ssm, model_ssm, observations, actions, observation_log_prob,
                           config, filtered_entropy, keep_transition_means=False, transition_mask=transition_mask)
    return EStepOut(f.traced, f.entropy, jnp.asarray(False), f.elbo, f.elbo, f.elbo, f.pf.gated, f.terms)


def _particle_e_step(key, filter_ssm, model_ssm, observations, actions, select, observation_log_prob,
                     transition_mask=None, *, config, filtered_entropy):
    """P-EMBRL's E-step: bootstrap PF and backward-simulation paths, Monte Carlo Q and H (§VI-B)."""
    key_pf, key_trace, key_smooth = jax.random.split(key, 3)
    f = _particle_filtered(key_pf, key_trace, filter_ssm, model_ssm, observations, actions, observation_log_prob,
                           config, filtered_entropy, keep_transition_means=True, transition_mask=transition_mask)
    smooth = ParticlePosterior(backward_simulation_smoother(key_smooth, filter_ssm, f.pf, actions, config.num_smoothed),
                               transition_mask)
    h_s = particle_entropy(smooth.trajectories, config.entropy_estimator, transition_mask)
    terms_s = particle_observation_terms(model_ssm, smooth.trajectories, f.observations, observation_log_prob,
                                         transition_mask)
    elbo_s = _particle_q(model_ssm, smooth, f.observations, actions, observation_terms=terms_s) + h_s
    return _gated_choice(select, smooth, h_s, elbo_s, f.traced, f.entropy, f.elbo, f.pf.gated, terms_s, f.terms)
