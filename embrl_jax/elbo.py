"""Evidence lower bound terms (paper §IV, §VI).

``ELBO(q, phi) = Q(phi; q) + H(q) <= log p_phi(o_{0:T} | a)`` with
``Q = E_q[log p_phi(s_{0:T}, o_{0:T} | a)]`` the expected complete-data
log-likelihood and ``H`` the entropy of ``q``. For a linear-Gaussian model and
the exact smoother posterior the bound is tight.

Gaussian posteriors (EKF/EKS) are Gaussian Markov chains given by their
marginals ``N(m_t, P_t)`` and lag-one covariances ``C_t = Cov(s_{t+1}, s_t)``.
Every term is computed in closed form after linearizing ``f`` and ``g`` at the
posterior means (exact for linear models)::

    Q_init = -1/2 [ (m_0 - mu0)^T S0^{-1} (m_0 - mu0) + tr(S0^{-1} P_0) + log|2 pi S0| ]
    Q_trans = -1/2 sum_t [ r_t^T Q^{-1} r_t + tr(Q^{-1} Xi_t) + log|2 pi Q| ]
        r_t  = m_{t+1} - f(m_t, a_t),  F_t = df/ds (m_t, a_t)
        Xi_t = P_{t+1} + F_t P_t F_t^T - F_t C_t^T - C_t F_t^T
    Q_obs = -1/2 sum_t [ y_t^T R^{-1} y_t + tr(R^{-1} G_t P_t G_t^T) + log|2 pi R| ]
        y_t  = o_t - g(m_t),  G_t = dg/ds (m_t)
    H = 1/2 log|2 pi e P_0| + 1/2 sum_t log|2 pi e (P_{t+1} - C_t P_t^{-1} C_t^T)|

The initial-state and observation terms are kept (not only the transition
term): they differ between a filtered and a smoothed posterior, which the
evidence-gated smoothing of §V-C compares.

Particle posteriors (§VI-B): ``particle_expected_log_joint`` (Monte Carlo
``Q`` over trajectories), ``particle_entropy`` (a Gaussian Markov-chain fit to
sampled trajectories, or the paper's plug-in sum of marginal entropies) and
``weighted_particle_entropy`` (plug-in, weighted filter particles); see the
section comment above them.

Episodes that ended early: every function here takes an optional
``transition_mask (T,)`` bool (``embrl_jax.ssm``); a step that did not
happen adds no transition, observation or conditional-entropy term, so the
ELBO of an episode that ended at ``s_k`` is the ELBO of its first ``k``
steps.

What an ELBO can be compared with. The Gaussian ELBO is exact arithmetic on
its posterior: ELBOs of any two Gaussian posteriors of the same data compare,
and at the exact smoother posterior of a linear-Gaussian model the ELBO is
the log-likelihood. A particle ELBO is a Monte Carlo estimate: ``Q`` is
unbiased for its trajectories, and the default ``"markov"`` entropy is
corrected for the finite-``M`` bias of its sample covariances, so particle
ELBOs of the same data compare across ``M`` and with the Gaussian ELBO up to
their Monte Carlo error and the smoother's own error (particle-smoother
draws repeat particles, which lowers the entropy estimate). The
``"markov-plugin"`` and ``"marginal"`` entropies are biased by amounts that
depend on ``M``, ``T`` and ``D`` (``particle_entropy``): compare ELBOs made
with them only at equal ``M``, ``T`` and ``D`` and the same estimator.
``Metrics.elbo`` is the batch mean over trajectories, so it also depends on
the batch's trajectories.

Length: about 510 lines: the Gaussian and the particle terms of one bound,
which share the step masking and the Markov-chain entropy, and whose
docstrings say what each estimate may be compared with.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from embrl_jax import linalg
from embrl_jax.config import ENTROPY_ESTIMATORS
from embrl_jax.filters.kalman import linearize
from embrl_jax.filters.particle import particle_moments
from embrl_jax.ssm import (
    GaussianSSM,
    check_transition_mask,
    log_joint,
    log_observation_path,
    masked_observation_cov,
    masked_observations,
    missing_log_norm,
    observation_mask,
)

_LOG_2PI = math.log(2.0 * math.pi)


def _gaussian_expectation(residual, spread, chol):
    """``E[log N(e; 0, L L^T)]`` for ``e`` with mean ``residual`` and covariance ``spread``."""
    dim = chol.shape[-1]
    quad = jnp.sum(linalg.solve_lower_vec(chol, residual) ** 2)
    return -0.5 * (quad + linalg.chol_trace_solve(chol, spread) + linalg.chol_log_det(chol) + dim * _LOG_2PI)


def _masked_sum(values: jax.Array, transition_mask: jax.Array | None) -> jax.Array:
    """``sum_t values[t]`` over the steps that happened (all without a mask)."""
    if transition_mask is None:
        return jnp.sum(values)
    return jnp.sum(jnp.where(transition_mask, values, jnp.zeros_like(values)))


def gaussian_expected_log_joint(
    ssm: GaussianSSM,
    posterior,
    observations: ArrayLike,
    actions: ArrayLike,
    transition_mask: ArrayLike | None = None,
) -> jax.Array:
    """Expected complete-data log-likelihood ``Q`` under a Gaussian posterior.

    The full ``Q``: initial-state, transition and observation terms (module
    docstring), with Jacobians at the posterior means. Differentiable with
    respect to anything ``ssm``'s functions and covariances close over.

    Args:
      ssm: the model whose log joint is averaged (the learned ``Q_phi``).
      posterior: ``GaussianPosterior`` (smoothed) or ``GaussianFilterResult``
        (filtered); fields ``means (T+1, D)``, ``covs (T+1, D, D)``,
        ``cross_covs (T, D, D)``.
      observations: ``(T+1, O)``; NaN entries are unobserved (marginalized).
      actions: ``(T, A)``.
      transition_mask: optional ``(T,)`` bool, the steps that happened
        (module docstring).

    Returns:
      ``()``.
    """
    means, covs, cross = posterior.means, posterior.covs, posterior.cross_covs
    actions = jnp.asarray(actions)
    transition_mask = check_transition_mask(transition_mask, actions.shape[0])
    observations = masked_observations(jnp.asarray(observations, means.dtype), transition_mask)

    chol_0 = linalg.cholesky(ssm.init_cov)
    init = _gaussian_expectation(means[0] - ssm.init_mean, covs[0], chol_0)

    chol_q = linalg.cholesky(ssm.transition_cov)

    def _trans(mean, cov, next_mean, next_cov, c, action):
        pred, jac = linearize(ssm.transition_fn, mean, action)
        jac_c = linalg.mm(jac, c.T)
        spread = next_cov + linalg.mm(linalg.mm(jac, cov), jac.T) - jac_c - jac_c.T
        return _gaussian_expectation(next_mean - pred, spread, chol_q)

    trans = jax.vmap(_trans)(means[:-1], covs[:-1], means[1:], covs[1:], cross, actions)

    def _obs(mean, cov, observation):
        filled, mask = observation_mask(observation)
        pred, jac = linearize(ssm.observation_fn, mean)
        jac = jac * mask[:, None]
        chol_r = linalg.cholesky(masked_observation_cov(ssm.observation_cov, mask))
        spread = linalg.mm(linalg.mm(jac, cov), jac.T)
        return _gaussian_expectation((filled - pred) * mask, spread, chol_r) - missing_log_norm(mask)

    obs = jax.vmap(_obs)(means, covs, observations)
    return init + _masked_sum(trans, transition_mask) + jnp.sum(obs)


def gaussian_entropy(posterior, transition_mask: ArrayLike | None = None) -> jax.Array:
    """Entropy of a Gaussian Markov-chain posterior (module docstring).

    Args:
      posterior: fields ``covs (T+1, D, D)`` and ``cross_covs (T, D, D)``
        with ``cross_covs[t] = Cov(s_{t+1}, s_t)``.
      transition_mask: optional ``(T,)`` bool; a step that did not happen
        adds no conditional entropy (its ``s_{t+1} = s_t``).

    Returns:
      ``()``.
    """
    covs, cross = posterior.covs, posterior.cross_covs
    transition_mask = check_transition_mask(transition_mask, cross.shape[0])
    dim = covs.shape[-1]
    const = 0.5 * dim * (1.0 + _LOG_2PI)
    chol = linalg.cholesky(covs[:-1])
    whitened = linalg.solve_lower(chol, jnp.swapaxes(cross, -1, -2))  # L_t^{-1} C_t^T
    cond = covs[1:] - linalg.mm(jnp.swapaxes(whitened, -1, -2), whitened)
    if transition_mask is None:
        return const * covs.shape[0] + 0.5 * linalg.log_det(covs[0]) + 0.5 * jnp.sum(linalg.log_det(cond))
    # A step that did not happen has a singular conditional covariance: select it out before the log-det.
    eye = jnp.eye(dim, dtype=cond.dtype)
    cond = jnp.where(transition_mask[:, None, None], cond, eye)
    return (
        const * (1 + jnp.sum(transition_mask))
        + 0.5 * linalg.log_det(covs[0])
        + 0.5 * _masked_sum(linalg.log_det(cond), transition_mask)
    )


# ---------------------------------------------------------------------------
# Particle posteriors (paper §VI-B)
#
# A particle posterior is a set of trajectories s^m_{0:T} (backward-simulated,
# or ancestor-traced and optionally weighted). Q is a Monte Carlo average of
# the complete-data log-likelihood over them. H is a Gaussian entropy
# estimate. The paper's plug-in sums the marginal entropies,
#
#     H ~= 1/2 sum_t log((2 pi e)^D |Sigma_t|),
#
# with Sigma_t the (weighted) sample covariance of the particles at time t.
# It ignores the dependence between time steps, so it exceeds the entropy of
# the joint posterior, by more the smoother the paths are; comparing it across
# posteriors whose Q is computed on paths (§V-C) then favours the one whose
# marginals are wider. The default of ``particle_entropy`` fits a Gaussian
# Markov chain to the sample instead (marginal and lag-one moments, the
# Gaussian posterior's formula), which is consistent with the Q computed on
# the same paths. A collapsed sample (M = 1, or all paths equal at some t, as
# ancestor tracing gives at early t) has a singular Sigma_t: the robust
# Cholesky floors its pivots, giving a very negative but finite entropy.


def _check_trajectories(trajectories) -> jax.Array:
    trajectories = jnp.asarray(trajectories)
    if trajectories.ndim != 3:
        raise ValueError(f"trajectories must have shape (M, T+1, D), got {trajectories.shape}")
    return trajectories


def _check_sample_log_weights(log_weights, num: int, name: str = "log_weights") -> jax.Array:
    log_weights = jnp.asarray(log_weights)
    if log_weights.shape != (num,):
        raise ValueError(f"{name} must have shape ({num},) to match the samples, got {log_weights.shape}")
    return log_weights


def _log_prior_path(ssm: GaussianSSM, states, actions, transition_mask=None) -> jax.Array:
    """``log p(s_0) + sum_t log p(s_{t+1} | s_t, a_t)`` for one trajectory ``(T+1, D)``, over the steps that happened."""
    chol_0 = linalg.cholesky(ssm.init_cov)
    chol_q = linalg.cholesky(ssm.transition_cov)
    init = linalg.mvn_log_prob(states[0], ssm.init_mean, chol_0)
    predicted = jax.vmap(ssm.transition_fn)(states[:-1], actions)
    return init + _masked_sum(linalg.mvn_log_prob(states[1:], predicted, chol_q), transition_mask)


def particle_observation_terms(
    ssm: GaussianSSM,
    trajectories: ArrayLike,
    observations: ArrayLike,
    observation_log_prob=None,
    transition_mask: ArrayLike | None = None,
) -> jax.Array:
    """Each path's observation term ``sum_t log p(o_t | s^m_t)``; ``(M,)``.

    The part of ``particle_expected_log_joint``'s per-path log joint that
    does not depend on the dynamics: an M-step can compute it once per
    posterior and pass it as ``observation_terms`` to every evaluation of
    ``Q`` (what ``embrl_jax.em`` does; with a data-association density each
    evaluation is one assignment per path and time step).

    Args:
      ssm: the model (only its observation model is used).
      trajectories: ``(M, T+1, D)``.
      observations: ``(T+1, O)``, NaN entries unobserved (marginalized); with
        ``observation_log_prob`` any ``(T+1, ...)``.
      observation_log_prob: optional ``(state (D,), observation) -> ()``
        replacing the Gaussian observation density (a time step whose
        observation is all NaN contributes 0).
      transition_mask: optional ``(T,)`` bool; ``o_{t+1}`` of a step that
        did not happen contributes 0.

    Returns:
      ``(M,)``.
    """
    trajectories = _check_trajectories(trajectories)
    observations = jnp.asarray(observations)
    transition_mask = check_transition_mask(transition_mask, trajectories.shape[1] - 1)
    if observation_log_prob is None:
        observations = masked_observations(observations.astype(trajectories.dtype), transition_mask)
        return jax.vmap(lambda states: log_observation_path(ssm, states, observations))(trajectories)

    def _obs(state, observation):
        value = jnp.asarray(observation_log_prob(state, observation), trajectories.dtype)
        if jnp.issubdtype(observation.dtype, jnp.floating):
            value = jnp.where(jnp.all(jnp.isnan(observation)), jnp.zeros_like(value), value)
        return value

    def _path(states):
        values = jax.vmap(_obs)(states, observations)
        if transition_mask is None:
            return jnp.sum(values)
        return values[0] + _masked_sum(values[1:], transition_mask)

    # The density travels by closure: it is not a vmap argument.
    return jax.vmap(_path)(trajectories)


def particle_expected_log_joint(
    ssm: GaussianSSM,
    trajectories: ArrayLike,
    observations: ArrayLike,
    actions: ArrayLike,
    log_weights: ArrayLike | None = None,
    observation_log_prob=None,
    observation_terms: ArrayLike | None = None,
    transition_mask: ArrayLike | None = None,
) -> jax.Array:
    """Monte Carlo ``Q``: ``sum_m w_m log p(s^m_{0:T}, o_{0:T} | a)`` (paper §VI-B).

    With ``log_weights=None`` the weights are ``1/M`` (backward-simulated or
    ancestor-traced trajectories, i.e. the mean of ``embrl_jax.ssm.log_joint``
    over them); with ``log_weights`` the weighted average (e.g. all the
    filter's ancestral paths with its terminal weights: ``ancestral_paths``).
    Differentiable with respect to anything ``ssm`` closes over.

    Args:
      ssm: the model whose log joint is averaged.
      trajectories: ``(M, T+1, D)``.
      observations: ``(T+1, O)``, NaN entries unobserved (marginalized); with
        ``observation_log_prob`` any ``(T+1, ...)``.
      actions: ``(T, A)``.
      log_weights: optional ``(M,)`` log-weights, normalized or not.
      observation_log_prob: optional ``(state (D,), observation) -> ()``
        replacing the Gaussian observation density (as in the particle
        filter; a time step whose observation is all NaN contributes 0).
      observation_terms: optional ``(M,)`` precomputed
        ``particle_observation_terms`` of these trajectories and observations,
        used instead of evaluating the observation density again (then
        ``observation_log_prob`` must be None; compute them with the same
        ``transition_mask``).
      transition_mask: optional ``(T,)`` bool, the steps that happened
        (module docstring).

    Returns:
      ``()``.

    Raises:
      ValueError: when ``observation_terms`` does not have shape ``(M,)`` or
        comes with an ``observation_log_prob``.
    """
    trajectories = _check_trajectories(trajectories)
    actions = jnp.asarray(actions)
    transition_mask = check_transition_mask(transition_mask, actions.shape[0])
    if observation_terms is not None:
        if observation_log_prob is not None:
            raise ValueError("pass observation_terms or observation_log_prob, not both")
        observation_terms = jnp.asarray(observation_terms)
        if observation_terms.shape != trajectories.shape[:1]:
            raise ValueError(
                f"observation_terms must have shape (M,) = ({trajectories.shape[0]},), got {observation_terms.shape}"
            )
    elif observation_log_prob is not None:
        observation_terms = particle_observation_terms(
            ssm, trajectories, observations, observation_log_prob, transition_mask
        )
    if observation_terms is None:  # the Gaussian observation model, evaluated with the rest
        observations = jnp.asarray(observations, trajectories.dtype)
        # The model travels by closure: its callables are not vmap arguments.
        values = jax.vmap(lambda states: log_joint(ssm, states, observations, actions, transition_mask))(trajectories)
    else:
        prior = jax.vmap(lambda states: _log_prior_path(ssm, states, actions, transition_mask))(trajectories)
        values = prior + observation_terms
    if log_weights is None:
        return jnp.mean(values)
    log_weights = _check_sample_log_weights(log_weights, trajectories.shape[0])
    weights = jax.nn.softmax(jnp.where(jnp.isnan(log_weights), -jnp.inf, log_weights))
    # Zero-weight samples are excluded even if their log joint is not finite.
    return jnp.sum(jnp.where(weights > 0, weights * values, 0.0))


def _jittered(covs) -> jax.Array:
    """``Sigma + j I`` with ``j = 10 eps max(mean|diag Sigma|, sqrt(tiny))`` per matrix.

    Relative ``1e-6`` in float32: invisible next to Monte Carlo error. The
    absolute floor keeps a collapsed sample's (zero) covariance out of the
    denormal range, where the Cholesky's pivot floor would flush to 0.
    """
    info = jnp.finfo(covs.dtype)
    scale = jnp.mean(jnp.abs(jnp.diagonal(covs, axis1=-2, axis2=-1)), axis=-1)
    jitter = 10.0 * info.eps * jnp.maximum(scale, jnp.sqrt(info.tiny))
    eye = jnp.broadcast_to(jnp.eye(covs.shape[-1], dtype=covs.dtype), covs.shape)
    return covs + jitter[..., None, None] * eye


def _plug_in_entropy(covs, transition_mask=None) -> jax.Array:
    """``1/2 sum_t log((2 pi e)^D |Sigma_t|)`` for ``covs (T+1, D, D)``, over the states steps reached."""
    dim = covs.shape[-1]
    terms = dim * (1.0 + _LOG_2PI) + linalg.log_det(_jittered(covs))
    if transition_mask is None:
        return 0.5 * jnp.sum(terms)
    return 0.5 * (terms[0] + _masked_sum(terms[1:], transition_mask))


_ENTROPY_ESTIMATORS = ENTROPY_ESTIMATORS


def _sample_moments(trajectories: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``1/M`` sample covariances ``(T+1, D, D)`` and lag-one ``Cov(s_{t+1}, s_t)`` ``(T, D, D)``."""
    centered = trajectories - jnp.mean(trajectories, axis=0, keepdims=True)
    covs = jnp.einsum("mtd,mte->tde", centered, centered) / trajectories.shape[0]
    cross = jnp.einsum("mtd,mte->tde", centered[:, 1:], centered[:, :-1]) / trajectories.shape[0]
    return linalg.symmetrize(covs), cross


def wishart_log_det_bias(dim: int, num_samples: int) -> float:
    """``E[log|S|] - log|Sigma|`` for the ``1/M`` sample covariance ``S`` of ``M`` Gaussian draws in ``dim`` dimensions.

    ``M S`` is Wishart with ``M - 1`` degrees of freedom, so the bias is
    ``sum_{i=0}^{dim-1} psi((M - 1 - i) / 2) + dim log(2 / M)`` (``psi`` the
    digamma function); negative, and of order ``-dim (dim + 2) / (2 M)`` for
    large ``M``. Needs ``M > dim`` (else the sample covariance is singular):
    returns ``nan`` there.
    """
    from scipy.special import digamma

    if num_samples <= dim:
        return math.nan
    return float(sum(digamma((num_samples - 1 - i) / 2.0) for i in range(dim)) + dim * math.log(2.0 / num_samples))


def _markov_entropy(covs, cross, num_samples: int | None = None, transition_mask=None) -> jax.Array:
    """``H(s_0) + sum_t H(s_{t+1} | s_t)`` of the Gaussian Markov chain with these moments.

    The conditional covariance is the Schur complement ``Sigma_{t+1} -
    C_t (Sigma_t + j I)^{-1} C_t^T`` (``_jittered``): the jitter keeps the
    Cholesky solve finite when ``Sigma_t`` is near-singular, and it only
    enlarges the complement, which therefore stays PSD up to round-off
    (jittered again, and the robust log-det floors what round-off leaves).
    """
    dim = covs.shape[-1]
    chol = linalg.cholesky(_jittered(covs[:-1]))
    whitened = linalg.solve_lower(chol, jnp.swapaxes(cross, -1, -2))  # L_t^{-1} C_t^T
    cond = linalg.symmetrize(covs[1:] - linalg.mm(jnp.swapaxes(whitened, -1, -2), whitened))
    const = 0.5 * dim * (1.0 + _LOG_2PI)
    steps = cross.shape[0] if transition_mask is None else jnp.sum(transition_mask)  # the steps that happened
    log_dets = linalg.log_det(_jittered(covs[:1]))[0] + _masked_sum(linalg.log_det(_jittered(cond)), transition_mask)
    entropy = const * (1 + steps) + 0.5 * log_dets
    if num_samples is None or num_samples <= 2 * dim:
        return entropy
    # log|cond_t| = log|joint (s_{t+1}, s_t) sample covariance| - log|Sigma_t|, each Wishart.
    single, joint = wishart_log_det_bias(dim, num_samples), wishart_log_det_bias(2 * dim, num_samples)
    return entropy - 0.5 * (single + steps * (joint - single))


def particle_entropy(
    trajectories: ArrayLike, estimator: str = "markov", transition_mask: ArrayLike | None = None
) -> jax.Array:
    """Gaussian entropy estimate of sampled trajectories (paper §VI-B, and a Markov-chain fit).

    ``"markov"`` (default): the entropy of the Gaussian Markov chain fitted to
    the samples, ``H = 1/2 log|2 pi e Sigma_0| + 1/2 sum_t log|2 pi e (Sigma_{t+1}
    - C_t Sigma_t^{-1} C_t^T)|`` with ``Sigma_t = 1/M sum_m (s^m_t - mu_t)(s^m_t -
    mu_t)^T``, ``C_t = 1/M sum_m (s^m_{t+1} - mu_{t+1})(s^m_t - mu_t)^T`` and
    ``mu_t = 1/M sum_m s^m_t``: the formula of ``gaussian_entropy`` on sample
    moments, so it accounts for the dependence between time steps that the
    Monte Carlo ``Q`` on the same trajectories sees, minus the bias of its
    log-determinants. Each ``log|Sigma_{t+1} - C_t Sigma_t^{-1} C_t^T|`` is
    the log-determinant of the ``2D``-dimensional sample covariance of ``(s_{t+1},
    s_t)`` less that of ``Sigma_t``, and the sample covariances of ``M``
    Gaussian draws are Wishart, whose expected log-determinant is known
    (``wishart_log_det_bias``), so the estimate subtracts ``1/2 (b_D + T
    (b_{2D} - b_D))``; with ``M <= 2D`` (the joint sample covariance singular)
    no correction is made. The correction depends only on ``M``, ``T`` and
    ``D``, so it moves two candidates' ELBOs alike (the E-step's gates are
    unchanged) and makes ELBOs comparable across ``M``. With ``M`` exact
    posterior draws of a 2-D linear-Gaussian model (T = 60, float64, mean of
    20 sets of draws, ``tests/test_elbo_entropy.py``), the uncorrected
    estimate was 49.9, 8.7 and 2.4 nats below the exact entropy at ``M`` =
    8, 32 and 128, the corrected one within 0.5 nats at each (its standard
    deviation 3.6, 0.87 and 0.44 nats per set). Draws that are not independent
    (a particle smoother's, which repeat particles) have a spread below the
    posterior's and the estimate stays low for them.

    ``"markov-plugin"``: the same without the correction (the default before
    it; biased low by the amounts above).

    ``"marginal"``: the paper's plug-in ``H = 1/2 sum_t log((2 pi e)^D
    |Sigma_t|)``, a sum of marginal entropies, which ignores the temporal
    dependence and so exceeds the joint entropy.

    Args:
      trajectories: ``(M, T+1, D)``.
      estimator: ``"markov"``, ``"markov-plugin"`` or ``"marginal"`` (static).
      transition_mask: optional ``(T,)`` bool; the states and conditionals
        of steps that did not happen are left out (module docstring).

    Returns:
      ``()``; very negative but finite for a collapsed sample (module comment).
    """
    if estimator not in _ENTROPY_ESTIMATORS:
        raise ValueError(f"estimator must be one of {_ENTROPY_ESTIMATORS}, got {estimator!r}")
    trajectories = _check_trajectories(trajectories)
    transition_mask = check_transition_mask(transition_mask, trajectories.shape[1] - 1)
    covs, cross = _sample_moments(trajectories)
    if estimator == "marginal":
        return _plug_in_entropy(covs, transition_mask)
    return _markov_entropy(covs, cross, trajectories.shape[0] if estimator == "markov" else None, transition_mask)


def weighted_particle_entropy(
    particles: ArrayLike, log_weights: ArrayLike, transition_mask: ArrayLike | None = None
) -> jax.Array:
    """Plug-in Gaussian entropy of weighted (filtered) particles (paper §VI-B).

    ``H = 1/2 sum_t log((2 pi e)^D |Sigma_t|)`` with ``mu_t = sum_i w^i_t
    s^i_t`` and ``Sigma_t = sum_i w^i_t (s^i_t - mu_t)(s^i_t - mu_t)^T``.

    Args:
      particles: ``(T+1, N, D)``.
      log_weights: ``(T+1, N)``, normalized or not (per time step).
      transition_mask: optional ``(T,)`` bool; the states of steps that did
        not happen are left out.

    Returns:
      ``()``.
    """
    particles = jnp.asarray(particles)
    if particles.ndim != 3:
        raise ValueError(f"particles must have shape (T+1, N, D), got {particles.shape}")
    log_weights = jnp.asarray(log_weights)
    if log_weights.shape != particles.shape[:2]:
        raise ValueError(
            f"log_weights must have shape {particles.shape[:2]} to match particles, got {log_weights.shape}"
        )
    transition_mask = check_transition_mask(transition_mask, particles.shape[0] - 1)
    _, covs = particle_moments(particles, log_weights)
    return _plug_in_entropy(covs, transition_mask)
