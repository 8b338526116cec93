"""The method table: every method name maps to a ``ModelLearner`` constructor.

``LEARNERS[name](env, config)`` builds the learner of a ``TrainConfig``'s
method for a task; ``embrl_jax.train`` looks its method up here once, and no
other module branches on a method or estimator name. Adding a method is one
module with a constructor plus one entry here (see ``docs/design.md``).
"""

from __future__ import annotations

from typing import Callable

from embrl_jax.filters import online
from embrl_jax.learners import embrl, regression, ror, true_model
from embrl_jax.learners.base import LearnInfo, ModelLearner


def _particle(env, config) -> Callable:
    """The execution particle filter (``config.execution_particles``, the task's observation density)."""
    log_prob = getattr(env, "observation_log_prob", None)
    return lambda ssm: online.particle(ssm, config.execution_particles, observation_log_prob=log_prob)


LEARNERS: dict[str, Callable] = {
    "p-embrl": lambda env, config: embrl.learner(env, config.em_config, _particle(env, config)),
    "ek-embrl": lambda env, config: embrl.learner(env, config.em_config, online.ekf),
    "tsr": lambda env, config: regression.tsr(env, config.em_config, _particle(env, config)),
    "or": lambda env, config: regression.observation_regression(env, config.em_config),
    "ror": lambda env, config: ror.learner(env, config.em_config),
    "true-model": lambda env, config: true_model.learner(env, _particle(env, config)),
}
"""Method name -> ``(env, config: TrainConfig) -> ModelLearner``."""

METHODS = tuple(LEARNERS)


def make_learner(env, config) -> ModelLearner:
    """The ``ModelLearner`` of ``config.method`` for ``env``."""
    if config.method not in LEARNERS:
        raise ValueError(f"unknown method {config.method!r}; known: {METHODS}")
    return LEARNERS[config.method](env, config)


__all__ = ["LEARNERS", "METHODS", "LearnInfo", "ModelLearner", "make_learner"]
