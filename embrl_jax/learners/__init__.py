"""The method table: every method name maps to a ``ModelLearner`` constructor.

``LEARNERS[name](env, config)`` builds the learner of a ``TrainConfig``'s
method for a task; ``embrl_jax.train`` looks its method up here once, and no
other module branches on a method name. The table is built from
``embrl_jax.config.METHOD_FACTS``, where each method's facts are stated once:
a method is one entry there, and a new kind of method one module with a
constructor plus one entry in ``_LEARNER_KINDS`` (see ``docs/design.md``).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

from embrl_jax.config import METHOD_FACTS, METHODS, MethodFacts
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


def _embrl(facts: MethodFacts) -> Callable:
    def build(env, config) -> ModelLearner:
        prior_ssm = None if facts.prior is None else _prior(env, config, facts.prior)
        return embrl.learner(env, config.em_config, _execution(env, config, facts.execution), prior_ssm=prior_ssm)

    return build


def _po(facts: MethodFacts) -> Callable:
    def build(env, config) -> ModelLearner:
        return fixed_model.learner(env, _prior(env, config, facts.prior), _execution(env, config, facts.execution))

    return build


def _observation_method(build: Callable) -> Callable:
    def checked(env, config) -> ModelLearner:
        _on_observations(config)
        return build(env, config.em_config)

    return checked


_LEARNER_KINDS: dict[str, Callable[[MethodFacts], Callable]] = {
    "embrl": _embrl,
    "po": _po,
    "tsr": lambda facts: lambda env, config: regression.tsr(env, config.em_config, _execution(env, config, facts.execution)),
    "or": lambda facts: _observation_method(regression.observation_regression),
    "ror": lambda facts: _observation_method(ror.learner),
    "true-model": lambda facts: lambda env, config: fixed_model.learner(
        env, env.true_ssm(), _execution(env, config, facts.execution)
    ),
}
"""``MethodFacts.kind`` -> ``facts -> (env, config) -> ModelLearner``."""

LEARNERS: dict[str, Callable] = {
    name: _LEARNER_KINDS[facts.kind](facts) for name, facts in METHOD_FACTS.items() if facts.kind in _LEARNER_KINDS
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


TRAINERS: dict[str, Callable] = {name: _dreamer for name, facts in METHOD_FACTS.items() if facts.kind == "dreamerv3"}
"""Methods that bring their own loop: name -> ``(env, config) -> a Trainer-like (init, chunk, train, evaluate)``.

DreamerV3 trains its policy by imagination in its own world model, not by
PPO in a ``ModelLearner``'s MDP, so it replaces the whole loop; it shares
the real-data budget (outer steps, episodes per outer step, evaluation
episodes) and the metrics with the table's methods.
"""

if set(LEARNERS) | set(TRAINERS) != set(METHODS):  # a kind in METHOD_FACTS that no table here builds
    raise ImportError(f"no implementation of the methods {sorted(set(METHODS) - set(LEARNERS) - set(TRAINERS))}")


def make_learner(env, config) -> ModelLearner:
    """The ``ModelLearner`` of ``config.method`` for ``env``."""
    if config.method not in LEARNERS:
        raise ValueError(f"method {config.method!r} has no ModelLearner; learner methods: {tuple(LEARNERS)}")
    return LEARNERS[config.method](env, config)


__all__ = ["LEARNERS", "METHODS", "TRAINERS", "LearnInfo", "ModelLearner", "make_learner"]
