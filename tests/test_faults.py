"""Fault injection in model learning (issue 18): glitched observations, non-finite posteriors, a glitched run.

The E-step's outlier gate (``EMConfig.outlier_threshold``) must make a glitch
count as a missing observation; a trajectory whose posterior or ``Q`` is not
finite must be left out of the batch means (and counted) instead of poisoning
them; no model step may write a non-finite parameter.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from embrl_jax import em, sample_trajectory

GATE = 25.0  # d^2 ~ chi^2_2 on a clean reading: P(d^2 > 25) = exp(-12.5) = 3.7e-6
CARTPOLE = envs.make("occluded_cartpole")  # R = 1e-4 I, Q = 1e-6 I
B, T = 4, 20
SMALL = em.EMConfig(estimator="ekf", em_iterations=2, m_steps=3, hidden=(8, 8))


def _random_action_batch(key, num, horizon):
    """``num`` random-action trajectories of the true cart-pole: ``(states (B, T+1, 4), em.Batch)``."""
    ssm = CARTPOLE.true_ssm()

    def one(k):
        key_a, key_t = jax.random.split(k)
        actions = jax.random.uniform(key_a, (horizon, CARTPOLE.action_dim), minval=-1.0, maxval=1.0)
        sim = sample_trajectory(key_t, ssm, actions)
        return sim.states, sim.observations, actions

    states, observations, actions = jax.vmap(one)(jax.random.split(key, num))
    return states, em.Batch(observations, actions, jnp.zeros((num, horizon)))


STATES, CLEAN = _random_action_batch(jax.random.key(0), B, T)
GLITCHED = CLEAN._replace(observations=CLEAN.observations.at[0, 5].set(100.0).at[2, 12, 1].set(-50.0))
MISSING = CLEAN._replace(observations=CLEAN.observations.at[0, 5].set(jnp.nan).at[2, 12].set(jnp.nan))


def _learning_step(config):
    return jax.jit(lambda key, state, batch: em.model_learning_step(key, state, batch, CARTPOLE, config))


def _all_finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree))


def test_outlier_threshold_is_validated():
    for bad in (0.0, -1.0, float("inf"), "25"):
        with pytest.raises(ValueError, match="EMConfig.outlier_threshold must be None or a finite number > 0"):
            em.EMConfig(outlier_threshold=bad)
    assert em.EMConfig().outlier_threshold is None


@pytest.mark.parametrize("estimator", ["ekf", "pf"])
def test_gated_e_step_treats_a_glitch_as_missing(estimator):
    # With the gate, a glitched reading is a missing row: the step on the glitched
    # batch is the step on the batch with those rows NaN (same gate), and the info
    # counts the two glitches.
    config = dataclasses.replace(SMALL, estimator=estimator, outlier_threshold=GATE, num_particles=64, num_smoothed=8)
    step = _learning_step(config)
    state = em.em_init(jax.random.key(1), CARTPOLE, config)
    got, info = step(jax.random.key(2), state, GLITCHED)
    want, info_missing = step(jax.random.key(2), state, MISSING)
    assert _all_finite(got)
    assert int(info.num_gated) == int(info_missing.num_gated) + 2
    for a, b in zip(jax.tree.leaves(got.dynamics), jax.tree.leaves(want.dynamics)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
