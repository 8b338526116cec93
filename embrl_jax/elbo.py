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
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from embrl_jax import linalg
from embrl_jax.filters.kalman import linearize
from embrl_jax.ssm import GaussianSSM, masked_observation_cov, missing_log_norm, observation_mask

_LOG_2PI = math.log(2.0 * math.pi)


def _gaussian_expectation(residual, spread, chol):
    """``E[log N(e; 0, L L^T)]`` for ``e`` with mean ``residual`` and covariance ``spread``."""
    dim = chol.shape[-1]
    quad = jnp.sum(linalg.solve_lower_vec(chol, residual) ** 2)
    return -0.5 * (quad + linalg.chol_trace_solve(chol, spread) + linalg.chol_log_det(chol) + dim * _LOG_2PI)


def gaussian_expected_log_joint(
    ssm: GaussianSSM, posterior, observations: ArrayLike, actions: ArrayLike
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

    Returns:
      ``()``.
    """
    means, covs, cross = posterior.means, posterior.covs, posterior.cross_covs
    observations = jnp.asarray(observations, means.dtype)
    actions = jnp.asarray(actions)

    chol_0 = linalg.cholesky(ssm.init_cov)
    init = _gaussian_expectation(means[0] - ssm.init_mean, covs[0], chol_0)

    chol_q = linalg.cholesky(ssm.transition_cov)

    def _trans(mean, cov, next_mean, next_cov, c, action):
        pred, jac = linearize(ssm.transition_fn, mean, action)
        spread = next_cov + jac @ cov @ jac.T - jac @ c.T - c @ jac.T
        return _gaussian_expectation(next_mean - pred, spread, chol_q)

    trans = jax.vmap(_trans)(means[:-1], covs[:-1], means[1:], covs[1:], cross, actions)

    def _obs(mean, cov, observation):
        filled, mask = observation_mask(observation)
        pred, jac = linearize(ssm.observation_fn, mean)
        jac = jac * mask[:, None]
        chol_r = linalg.cholesky(masked_observation_cov(ssm.observation_cov, mask))
        return _gaussian_expectation((filled - pred) * mask, jac @ cov @ jac.T, chol_r) - missing_log_norm(mask)

    obs = jax.vmap(_obs)(means, covs, observations)
    return init + jnp.sum(trans) + jnp.sum(obs)


def gaussian_entropy(posterior) -> jax.Array:
    """Entropy of a Gaussian Markov-chain posterior (module docstring).

    Args:
      posterior: fields ``covs (T+1, D, D)`` and ``cross_covs (T, D, D)``
        with ``cross_covs[t] = Cov(s_{t+1}, s_t)``.

    Returns:
      ``()``.
    """
    covs, cross = posterior.covs, posterior.cross_covs
    dim = covs.shape[-1]
    const = 0.5 * dim * (1.0 + _LOG_2PI)
    chol = linalg.cholesky(covs[:-1])
    whitened = linalg.solve_lower(chol, jnp.swapaxes(cross, -1, -2))  # L_t^{-1} C_t^T
    cond = covs[1:] - jnp.swapaxes(whitened, -1, -2) @ whitened
    return (
        const * covs.shape[0]
        + 0.5 * linalg.log_det(covs[0])
        + 0.5 * jnp.sum(linalg.log_det(cond))
    )
