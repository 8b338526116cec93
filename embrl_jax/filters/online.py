"""Online filters: what a policy runs through on the true system (paper §V-E).

An ``OnlineFilter`` is a NamedTuple of three pure functions, chosen once and
passed into the rollout loop (``embrl_jax.rollout.run_policy``) in place of a
filter name:

* ``init(key, o_0) -> belief``: the belief after the first observation;
* ``step(key, belief, a_t, o_{t+1}) -> belief``: one predict-update step;
* ``summary(belief) -> x (X,)``: what the policy sees (a belief mean for the
  state-space filters, the observation itself for the pass-through).

``ekf(ssm)`` and ``particle(ssm, num_particles, observation_log_prob)`` run on
a ``GaussianSSM`` (the learned model, or the true one for references);
``observations()`` passes the raw observation through (the OR baseline acts
on what it sees). ``ekf`` and ``particle`` take the filters'
``outlier_threshold`` (off by default): a gated observation is treated as
missing, as by the offline filters. A belief is any pytree; the filters here use
``GaussianBelief``, ``ParticleBelief`` and the observation array.

>>> import jax, jax.numpy as jnp
>>> from embrl_jax import GaussianSSM
>>> ssm = GaussianSSM(lambda s, a: s + a, lambda s: s, 0.1 * jnp.eye(1), jnp.eye(1), jnp.zeros(1), jnp.eye(1))
>>> f = ekf(ssm)
>>> belief = f.step(None, f.init(None, jnp.ones(1)), jnp.zeros(1), jnp.ones(1))
>>> f.summary(belief).shape
(1,)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax

from embrl_jax import checks
from embrl_jax.filters.kalman import ekf_init, ekf_step
from embrl_jax.filters.particle import particle_moments, pf_init, pf_step
from embrl_jax.ssm import GaussianSSM

Belief = Any  # a pytree of arrays


class OnlineFilter(NamedTuple):
    """A recursive state estimator as pure functions (holds callables: pass it by closure)."""

    init: Callable[[jax.Array, jax.Array], Belief]  # key, o_0 -> belief
    step: Callable[[jax.Array, Belief, jax.Array, jax.Array], Belief]  # key, belief, a_t (A,), o_{t+1} -> belief
    summary: Callable[[Belief], jax.Array]  # belief -> (X,), the policy's input


def ekf(ssm: GaussianSSM, outlier_threshold: float | None = None) -> OnlineFilter:
    """The extended Kalman filter on ``ssm``; the policy sees the belief mean ``(D,)``.

    Args:
      ssm: the model the filter runs on.
      outlier_threshold: ``None`` or the EKF's outlier gate (see
        ``extended_kalman_filter``): an observation whose innovation has
        squared Mahalanobis distance above it is treated as missing.
    """
    outlier_threshold = checks.optional_positive_number("outlier_threshold", outlier_threshold)

    def init(key, observation):
        del key  # deterministic
        return ekf_init(ssm, observation, outlier_threshold=outlier_threshold)

    def step(key, belief, action, observation):
        del key
        return ekf_step(ssm, belief, action, observation, outlier_threshold=outlier_threshold)

    return OnlineFilter(init=init, step=step, summary=lambda belief: belief.mean)


def particle(
    ssm: GaussianSSM,
    num_particles: int,
    observation_log_prob: Callable | None = None,
    outlier_threshold: float | None = None,
) -> OnlineFilter:
    """A bootstrap particle filter on ``ssm`` (resampling every step); the policy sees the weighted mean ``(D,)``.

    Args:
      ssm: the model the filter runs on.
      num_particles: ``N``.
      observation_log_prob: optional custom observation density
        ``(o, s (D,)) -> ()`` (e.g. a task's ``observation_log_prob``).
      outlier_threshold: ``None`` or the particle filter's outlier gate (see
        ``bootstrap_particle_filter``); not supported with
        ``observation_log_prob`` (``ValueError``).
    """
    outlier_threshold = checks.optional_positive_number("outlier_threshold", outlier_threshold)
    if outlier_threshold is not None and observation_log_prob is not None:
        raise ValueError("outlier_threshold is not supported with a custom observation_log_prob")
    options = {"observation_log_prob": observation_log_prob, "outlier_threshold": outlier_threshold}

    def init(key, observation):
        return pf_init(key, ssm, observation, num_particles, **options)

    def step(key, belief, action, observation):
        return pf_step(key, ssm, belief, action, observation, **options)

    def summary(belief):
        return particle_moments(belief.particles[None], belief.log_weights[None])[0][0]

    return OnlineFilter(init=init, step=step, summary=summary)


def observations(encode: Callable[[jax.Array], jax.Array] | None = None) -> OnlineFilter:
    """No filter: the belief is the latest observation (or its ``encode``-ing), and the policy sees it.

    Args:
      encode: optional map of one observation to a fixed-size vector ``(F,)``
        (e.g. a task's ``encode_observation`` of padded detections).
    """
    encode = (lambda observation: observation) if encode is None else encode

    def init(key, observation):
        del key
        return encode(observation)

    def step(key, belief, action, observation):
        del key, belief, action
        return encode(observation)

    return OnlineFilter(init=init, step=step, summary=lambda belief: belief)
