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


def test_encoding_is_order_free_and_keeps_the_detections():
    env = envs.make("landmark_nav")
    encode = jax.jit(env.encode_observation)
    observation = env.observe(jax.random.PRNGKey(3), env.init(jax.random.PRNGKey(2)))
    present = np.all(np.isfinite(np.asarray(observation)), axis=-1)
    assert 0 < present.sum() < env.max_detections  # detections and padding both exercised
    code = np.asarray(encode(observation))
    assert code.shape == (env.encoded_obs_dim,) and np.all(np.isfinite(code))
    for seed in range(3):
        shuffled = jax.random.permutation(jax.random.PRNGKey(seed), observation, axis=0)
        np.testing.assert_array_equal(np.asarray(encode(shuffled)), code)
    slots = code.reshape(env.max_detections, 3)
    k = int(present.sum())
    np.testing.assert_array_equal(slots[:, 2], [1.0] * k + [0.0] * (env.max_detections - k))
    np.testing.assert_array_equal(slots[k:], 0.0)
    bearings = np.arctan2(slots[:k, 1], slots[:k, 0])
    assert np.all(np.diff(bearings) >= 0)
    # The set of detections is recovered exactly.
    found = {tuple(row) for row in slots[:k, :2]}
    assert found == {tuple(row) for row in np.asarray(observation)[present]}
