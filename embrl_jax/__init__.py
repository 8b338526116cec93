"""embrl_jax: EMBRL, expectation-maximization model-based RL under partial observability."""

from importlib import metadata as _metadata

from embrl_jax import buffer, checks, em, learners, linalg, mdp, models, ppo, rollout, stats, task, train
from embrl_jax.elbo import (
    gaussian_entropy,
    gaussian_expected_log_joint,
    particle_entropy,
    particle_expected_log_joint,
    particle_observation_terms,
    weighted_particle_entropy,
)
from embrl_jax.em import Batch, EMConfig, EMInfo, EMState, em_init, model_learning_step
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
    backward_simulation_smoother,
    bootstrap_particle_filter,
    pf_init,
    pf_step,
    trace_ancestors,
)
from embrl_jax.ppo import PPOConfig
from embrl_jax.ssm import GaussianSSM, Trajectory, log_joint, sample_trajectory
from embrl_jax.task import POMDP, TaskTrajectory, check_task
from embrl_jax.filters.online import OnlineFilter
from embrl_jax.learners import LEARNERS, METHODS, ModelLearner
from embrl_jax.learners.regression import regression_step
from embrl_jax.train import Metrics, TrainConfig, Trainer, TrainState, make_train, make_trainer

try:
    __version__ = _metadata.version("embrl_jax")
except _metadata.PackageNotFoundError:  # a source tree on sys.path, not installed
    __version__ = "0+unknown"

__all__ = [
    "Batch",
    "EMConfig",
    "EMInfo",
    "EMState",
    "GaussianBelief",
    "GaussianFilterResult",
    "GaussianPosterior",
    "GaussianSSM",
    "LEARNERS",
    "METHODS",
    "Metrics",
    "ModelLearner",
    "OnlineFilter",
    "POMDP",
    "PPOConfig",
    "ParticleBelief",
    "ParticleFilterResult",
    "TaskTrajectory",
    "TrainConfig",
    "TrainState",
    "Trainer",
    "Trajectory",
    "backward_simulation_smoother",
    "bootstrap_particle_filter",
    "buffer",
    "check_task",
    "checks",
    "ekf_init",
    "ekf_step",
    "em",
    "em_init",
    "extended_kalman_filter",
    "extended_kalman_smoother",
    "gaussian_entropy",
    "gaussian_expected_log_joint",
    "learners",
    "linalg",
    "make_train",
    "make_trainer",
    "log_joint",
    "mdp",
    "model_learning_step",
    "models",
    "particle_entropy",
    "particle_expected_log_joint",
    "particle_observation_terms",
    "pf_init",
    "pf_step",
    "ppo",
    "regression_step",
    "rollout",
    "rts_smoother",
    "sample_gaussian_posterior",
    "sample_trajectory",
    "stats",
    "task",
    "trace_ancestors",
    "train",
    "weighted_particle_entropy",
]
