"""landmark_nav's pre-aligned view: labels at the true state, the known-correspondence density, the encoding."""

import math

import jax
import jax.numpy as jnp
import numpy as np

import envs
from embrl_jax.task import TaskTrajectory
from envs.landmark_aligned import aligned, prealign


def _reference_log_prob(env, state, observation):
    """float64 NumPy: sum over present rows of log N(o_k; h_{id_k}(s), obs_noise I_2)."""
    predicted = np.asarray(env.landmarks_in_body_frame(jnp.asarray(state)), np.float64)
    total = 0.0
    for row in np.asarray(observation, np.float64):
        if np.all(np.isfinite(row)):
            diff = row[:2] - predicted[int(row[2])]
            total += -0.5 * diff @ diff / env.obs_noise - math.log(2 * math.pi * env.obs_noise)
    return total


def test_alignment_recovers_the_landmarks_and_its_density_is_the_association_maximum():
    raw = envs.make("landmark_nav", horizon=3)
    env = aligned(raw)
    assert env.raw == raw and env.obs_shape == (8, 3)
    keys = jax.random.split(jax.random.key(0), 32)
    offsets = 0.4 * jax.random.normal(jax.random.key(1), (32, 3)) * jnp.asarray([[1.0, 1.0, 0.2]])
    states = jnp.asarray(raw.start)[None] + offsets
    shift = jnp.asarray([0.3, -0.2, 0.1])

    @jax.jit
    def run(keys, states):
        observation, ids = jax.vmap(raw.detect)(keys, states)
        labelled = jax.vmap(env.align)(states, observation)
        densities = [jax.vmap(f)(s, o) for f, s, o in (
            (env.observation_log_prob, states, labelled), (raw.observation_log_prob, states, observation),
            (env.observation_log_prob, states + shift[None], labelled),
            (raw.observation_log_prob, states + shift[None], observation))]  # fmt: skip
        data = TaskTrajectory(states[None], observation[None], jnp.zeros((1, 31, 3)), jnp.zeros((1, 31)))
        return observation, ids, labelled, densities, jax.vmap(env.observe)(keys, states), prealign(env, data)

    observation, ids, labelled, densities, observed, data = run(keys, states)
    at_state, ml_at_state, moved, ml_moved = (np.asarray(d) for d in densities)
    present = np.asarray(ids) >= 0
    assert present.sum() > 50
    # Rows keep their order and values; at 0.2 m noise the match is almost always the true landmark.
    np.testing.assert_array_equal(np.asarray(labelled[..., :2]), np.asarray(observation))
    assert np.all(np.isnan(np.asarray(labelled)[~present]))
    assert np.mean(np.asarray(labelled[..., 2])[present] == np.asarray(ids)[present]) > 0.95
    # At the aligning state the labels are the maximum-likelihood association; elsewhere they can only do worse.
    np.testing.assert_allclose(at_state, ml_at_state, rtol=1e-5, atol=1e-4)
    assert np.all(moved <= ml_moved + 1e-3)
    for i in range(4):
        np.testing.assert_allclose(at_state[i], _reference_log_prob(raw, states[i], labelled[i]), rtol=1e-5)
        np.testing.assert_allclose(moved[i], _reference_log_prob(raw, states[i] + shift, labelled[i]), rtol=1e-5)
    np.testing.assert_array_equal(jax.vmap(env.encode_observation)(labelled), jax.vmap(raw.encode_observation)(observation))
    # The aligned task's sensor is the raw one's, labelled at the state it observes; prealign labels a dataset.
    np.testing.assert_array_equal(observed, labelled)
    np.testing.assert_array_equal(data.observations[0], labelled)
