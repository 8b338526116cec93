"""The method table: every method name maps to a ``ModelLearner`` constructor.

``LEARNERS[name](env, config)`` builds the learner of a ``TrainConfig``'s
method for a task; ``embrl_jax.train`` looks its method up here once, and no
other module branches on a method or estimator name. Adding a method is one
module with a constructor plus one entry here (see ``docs/design.md``).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

from embrl_jax.config import METHODS
from embrl_jax.filters import online
from embrl_jax.learners import embrl, fixed_model, regression, ror
from embrl_jax.learners.base import LearnInfo, ModelLearner


def _execution(env, config, default: str) -> Callable:
    """``ssm -> OnlineFilter``: ``config.execution_filter``, or the method's ``default`` (``"pf"``/``"ekf"``).

    The filter gates outliers with the E-step's ``EMConfig.outlier_threshold`` (off by default): a glitched
    reading the model learning treats as missing does not jolt the belief the policy acts on either.
    """
    kind = default if config.execution_filter == "default" else config.execution_filter
    threshold = config.em_config.outlier_threshold
    if kind == "ekf":
        return lambda ssm: online.ekf(ssm, outlier_threshold=threshold)
    log_prob = getattr(env, "observation_log_prob", None)
    return lambda ssm: online.particle(
        ssm, config.execution_particles, observation_log_prob=log_prob, outlier_threshold=threshold
    )


def _on_observations(config) -> None:
    """Methods whose policy acts on observations have no state filter to choose, and no state noise to know."""
    if config.execution_filter != "default":
        raise ValueError(
            f"TrainConfig.execution_filter={config.execution_filter!r}: method {config.method!r} acts on "
            "observations and runs through no state filter; leave it 'default'"
        )
    if config.em.known_noise:
        raise ValueError(
            f"EMConfig.known_noise fixes the model's noise to the task's state transition_cov: method "
            f"{config.method!r} models observations, whose noise it learns; leave known_noise False"
        )


def _prior(env, config, index: int):
    """The task's misspecified prior model ``prior_ssm(index)`` (paper §V-F, Fig. 1f)."""
    if not hasattr(env, "prior_ssm"):
        raise ValueError(f"method {config.method!r} needs a task with prior models (prior_ssm), e.g. occluded_cartpole")
    return env.prior_ssm(index)


def _embrl(default: str, prior: int | None = None) -> Callable:
    def build(env, config) -> ModelLearner:
        prior_ssm = None if prior is None else _prior(env, config, prior)
        return embrl.learner(env, config.em_config, _execution(env, config, default), prior_ssm=prior_ssm)

    return build


def _po(index: int) -> Callable:
    def build(env, config) -> ModelLearner:
        return fixed_model.learner(env, _prior(env, config, index), _execution(env, config, "ekf"))

    return build


def _observation_method(build: Callable) -> Callable:
    def checked(env, config) -> ModelLearner:
        _on_observations(config)
        return build(env, config.em_config)

    return checked


LEARNERS: dict[str, Callable] = {
    "p-embrl": _embrl("pf"),
    "ek-embrl": _embrl("ekf"),
    "ek-embrl-1": _embrl("ekf", prior=1),
    "ek-embrl-2": _embrl("ekf", prior=2),
    "po-1": _po(1),
    "po-2": _po(2),
    "tsr": lambda env, config: regression.tsr(env, config.em_config, _execution(env, config, "pf")),
    "or": _observation_method(regression.observation_regression),
    "ror": _observation_method(ror.learner),
    "true-model": lambda env, config: fixed_model.learner(env, env.true_ssm(), _execution(env, config, "pf")),
}
"""Method name -> ``(env, config: TrainConfig) -> ModelLearner``."""


def _dreamer(env, config):
    """DreamerV3 with ``config.dreamer``; the settings every method shares come from ``config``."""
    from embrl_jax.dreamer import make_dreamer_trainer

    _on_observations(config)
    shared = dict(
        num_outer_steps=config.num_outer_steps,
        trajectories_per_step=config.trajectories_per_step,
        eval_episodes=config.eval_episodes,
    )
    return make_dreamer_trainer(env, dataclasses.replace(config.dreamer, **shared))


TRAINERS: dict[str, Callable] = {"dreamerv3": _dreamer}
"""Methods that bring their own loop: name -> ``(env, config) -> a Trainer-like (init, chunk, train, evaluate)``.

DreamerV3 trains its policy by imagination in its own world model, not by
PPO in a ``ModelLearner``'s MDP, so it replaces the whole loop; it shares
the real-data budget (outer steps, episodes per outer step, evaluation
episodes) and the metrics with the table's methods.
"""

if set(LEARNERS) | set(TRAINERS) != set(METHODS) or set(LEARNERS) & set(TRAINERS):
    raise ImportError(f"the method table {tuple(LEARNERS) + tuple(TRAINERS)} does not match config.METHODS {METHODS}")


def make_learner(env, config) -> ModelLearner:
    """The ``ModelLearner`` of ``config.method`` for ``env``."""
    if config.method not in LEARNERS:
        raise ValueError(f"method {config.method!r} has no ModelLearner; learner methods: {tuple(LEARNERS)}")
    return LEARNERS[config.method](env, config)


__all__ = ["LEARNERS", "METHODS", "TRAINERS", "LearnInfo", "ModelLearner", "make_learner"]
