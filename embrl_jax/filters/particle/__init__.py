"""Bootstrap particle filter, backward-simulation smoother and ancestor tracing.

The filter, its model, weights, outlier gate, gradients and keys:
``embrl_jax.filters.particle.filter``; the smoothers that run on its output:
``embrl_jax.filters.particle.smoothers``. This package re-exports the public
names of both.
"""

from embrl_jax.filters.particle.filter import (
    ObservationLogProb,
    ParticleBelief,
    ParticleFilterResult,
    bootstrap_particle_filter,
    particle_moments,
    pf_init,
    pf_step,
)
from embrl_jax.filters.particle.smoothers import (
    BACKWARD_METHODS,
    ancestral_paths,
    backward_simulation_smoother,
    trace_ancestors,
)

__all__ = [
    "BACKWARD_METHODS",
    "ObservationLogProb",
    "ParticleBelief",
    "ParticleFilterResult",
    "ancestral_paths",
    "backward_simulation_smoother",
    "bootstrap_particle_filter",
    "particle_moments",
    "pf_init",
    "pf_step",
    "trace_ancestors",
]
