"""landmark_nav's maximum-likelihood data association density, against a scipy reference."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import linear_sum_assignment as scipy_lsa

import envs
from envs.landmark_nav import FIELD_LANDMARKS


def _reference_log_prob(env, state, observation):
    """float64 NumPy: rotate landmarks into the body frame, Gaussian costs, scipy assignment."""
    x, y, theta = state
    offset = FIELD_LANDMARKS - np.array([x, y])
    rot = np.array([[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]])
    predicted = offset @ rot.T
    present = np.all(np.isfinite(observation), axis=-1)
    detections = observation[present]
    if detections.shape[0] == 0:
        return 0.0
    sq = np.sum((detections[:, None, :] - predicted[None, :, :]) ** 2, axis=-1)
    cost = 0.5 * sq / env.obs_noise + math.log(2 * math.pi * env.obs_noise)
    r, c = scipy_lsa(cost)
    return -float(cost[r, c].sum())


def test_field_has_24_distinct_intersections():
    assert FIELD_LANDMARKS.shape == (24, 2)
    assert len({tuple(p) for p in FIELD_LANDMARKS.round(6)}) == 24
    assert np.all(np.abs(FIELD_LANDMARKS) <= [4.5, 3.0])


def test_observation_log_prob_matches_reference_and_vmaps_over_particles():
    env = envs.make("landmark_nav")
    num_obs, num_particles = 6, 32

    @jax.jit
    def log_probs(key):
        """``(num_obs, num_particles)`` log p(o_i | s_i + offset_ij), with the particles and observations."""
        key_state, key_obs, key_particles = jax.random.split(key, 3)
        states = jax.vmap(env.init)(jax.random.split(key_state, num_obs))
        observations = jax.vmap(env.observe)(jax.random.split(key_obs, num_obs), states)
        # The last observation has no detections at all.
        observations = observations.at[-1].set(jnp.nan)
        offsets = 0.3 * jax.random.normal(key_particles, (num_obs, num_particles, 3))
        particles = states[:, None, :] + offsets.at[:, 0].set(0.0)
        per_particle = jax.vmap(env.observation_log_prob, in_axes=(0, None))
        return jax.vmap(per_particle)(particles, observations), particles, observations

    values, particles, observations = jax.tree.map(np.asarray, log_probs(jax.random.PRNGKey(0)))
    for i in range(num_obs):
        for j in range(0, num_particles, 4):
            expected = _reference_log_prob(env, particles[i, j].astype(np.float64), observations[i].astype(np.float64))
            np.testing.assert_allclose(values[i, j], expected, rtol=1e-4, atol=1e-3)
    np.testing.assert_array_equal(values[-1], 0.0)
    # The true state explains its own detections better than the average perturbed particle.
    assert np.all(values[:-1, 0] > values[:-1, 1:].mean(axis=1))
