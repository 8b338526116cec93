"""embrl_jax: EMBRL, expectation-maximization model-based RL under partial observability."""

from embrl_jax import linalg
from embrl_jax.elbo import gaussian_entropy, gaussian_expected_log_joint
from embrl_jax.filters.kalman import (
    GaussianBelief,
    GaussianFilterResult,
    GaussianPosterior,
    ekf_init,
    ekf_step,
    extended_kalman_filter,
    extended_kalman_smoother,
    rts_smoother,
    sample_gaussian_posterior,
)
from embrl_jax.ssm import GaussianSSM, Trajectory, log_joint, sample_trajectory

__version__ = "0.1.0"

__all__ = [
    "GaussianBelief",
    "GaussianFilterResult",
    "GaussianPosterior",
    "GaussianSSM",
    "Trajectory",
    "ekf_init",
    "ekf_step",
    "extended_kalman_filter",
    "extended_kalman_smoother",
    "gaussian_entropy",
    "gaussian_expected_log_joint",
    "linalg",
    "log_joint",
    "rts_smoother",
    "sample_gaussian_posterior",
    "sample_trajectory",
]
