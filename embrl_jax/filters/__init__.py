"""Bayesian state estimators: extended Kalman (``kalman``)."""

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

__all__ = [
    "GaussianBelief",
    "GaussianFilterResult",
    "GaussianPosterior",
    "ekf_init",
    "ekf_step",
    "extended_kalman_filter",
    "extended_kalman_smoother",
    "rts_smoother",
    "sample_gaussian_posterior",
]
