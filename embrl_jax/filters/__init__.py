"""Bayesian state estimators: extended Kalman (``kalman``) and particle (``particle``, ``resampling``)."""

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
from embrl_jax.filters.particle import (
    ParticleBelief,
    ParticleFilterResult,
    ancestral_paths,
    backward_simulation_smoother,
    bootstrap_particle_filter,
    particle_moments,
    pf_init,
    pf_step,
    trace_ancestors,
)

__all__ = [
    "GaussianBelief",
    "GaussianFilterResult",
    "GaussianPosterior",
    "ParticleBelief",
    "ParticleFilterResult",
    "ancestral_paths",
    "backward_simulation_smoother",
    "bootstrap_particle_filter",
    "ekf_init",
    "ekf_step",
    "extended_kalman_filter",
    "extended_kalman_smoother",
    "particle_moments",
    "pf_init",
    "pf_step",
    "rts_smoother",
    "sample_gaussian_posterior",
    "trace_ancestors",
]
