"""landmark_nav with pre-aligned detections: each one labelled with its landmark (paper §VII-C).

On the robot, the paper pre-processes the data "by aligning each observation
with its corresponding landmark using the robot's localized states", so that
model learning sees detections of known correspondence. In simulation the
localized state is the true state: ``align(s, o)`` matches the present
detections of ``o`` to the landmarks by the same maximum-likelihood
assignment the particle filter's data association uses, solved at ``s``
(``envs.assignment``). With ``obs_noise = 0.04`` (0.2 m) it almost always
picks the landmark that produced the detection; a wrong match is kept, as
the robot's pipeline would keep it.

``AlignedLandmarkNav`` is the task whose sensor reports those labelled
detections: an observation is ``(8, 3)``, rows ``[forward, left,
landmark_id]`` (the id as a float) in the raw sensor's random order, NaN
rows for padding. Its ``observation_log_prob`` is the known-correspondence
density ``sum_k log N(o_k; h_{id_k}(s), obs_noise I_2)``; its
``encode_observation`` is the raw task's, of the first two columns (OR and
ROR regress the set of detections, which the labels do not change). Only
learning uses it: a policy runs on the true system's raw detections
(``embrl_jax.offline.make_offline``'s ``learn_env``). ``prealign(env,
dataset)`` labels a dataset collected on the raw task.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from embrl_jax.task import TaskTrajectory
from envs.assignment import linear_sum_assignment
from envs.landmark_nav import LandmarkNav


@dataclasses.dataclass(frozen=True)
class AlignedLandmarkNav(LandmarkNav):
    """landmark_nav whose detections carry the landmark they were matched to at the true state."""

    obs_dim = 24  # (8, 3) per observation

    @property
    def obs_shape(self) -> tuple[int, ...]:
        """``(8, 3)``: ``[forward, left, landmark_id]`` per detection, NaN rows absent."""
        return (self.max_detections, 3)

    @property
    def raw(self) -> LandmarkNav:
        """The same task with the raw, unlabelled sensor."""
        return LandmarkNav(**{f.name: getattr(self, f.name) for f in dataclasses.fields(self)})

    def _check_observation(self, observation, width: int) -> jax.Array:
        observation = jnp.asarray(observation)
        want = (self.max_detections, width)
        if observation.shape != want:
            raise ValueError(f"AlignedLandmarkNav: observation must have shape {want}, got {observation.shape}")
        return observation

    def _neg_log_density(self, state: jax.Array, detections: jax.Array) -> jax.Array:
        """``(8, 24)``: ``-log N(o_k; h_l(s), obs_noise I_2)`` of each detection under each landmark."""
        predicted = self.landmarks_in_body_frame(state)
        sq_dist = jnp.sum((detections[:, None, :] - predicted[None, :, :]) ** 2, axis=-1)
        return 0.5 * sq_dist / self.obs_noise + math.log(2.0 * math.pi * self.obs_noise)

    def align(self, state: jax.Array, observation: jax.Array) -> jax.Array:
        """Labels raw detections with their maximum-likelihood landmarks at ``state``; ``(3,), (8, 2) -> (8, 3)``."""
        state = self._check_state(state)
        observation = self._check_observation(observation, 2)
        present = jnp.all(jnp.isfinite(observation), axis=-1)
        detections = jnp.where(present[:, None], observation, 0.0)
        match = linear_sum_assignment(self._neg_log_density(state, detections), row_mask=present)
        ids = jnp.where(present, match.row_to_col, -1).astype(observation.dtype)
        return jnp.where(present[:, None], jnp.concatenate([observation, ids[:, None]], axis=-1), jnp.nan)

    def observe(self, key: jax.Array, state: jax.Array) -> jax.Array:
        """The raw sensor's detections, aligned at the true state; ``(3,) -> (8, 3)``."""
        return self.align(state, self.detect(key, state)[0])

    def encode_observation(self, observation: jax.Array) -> jax.Array:
        """The raw task's encoding of the detections (labels dropped); ``(8, 3) -> (24,)``."""
        observation = self._check_observation(observation, 3)
        return self.raw.encode_observation(observation[:, :2])

    def observation_log_prob(self, state: jax.Array, observation: jax.Array) -> jax.Array:
        """Known-correspondence log-density ``sum_k log N(o_k; h_{id_k}(s), obs_noise I_2)``; ``()`` (0: none)."""
        state = self._check_state(state)
        observation = self._check_observation(observation, 3)
        dtype = jnp.result_type(state, observation, float)
        present = jnp.all(jnp.isfinite(observation), axis=-1)
        rows = jnp.where(present[:, None], observation, 0.0).astype(dtype)
        ids = jnp.clip(rows[:, 2].astype(jnp.int32), 0, self.num_landmarks - 1)
        neg_log = self._neg_log_density(state.astype(dtype), rows[:, :2])
        return -jnp.sum(jnp.where(present, jnp.take_along_axis(neg_log, ids[:, None], axis=1)[:, 0], 0.0))


def aligned(env: LandmarkNav) -> AlignedLandmarkNav:
    """``env`` with pre-aligned detections (the same constants)."""
    return AlignedLandmarkNav(**{f.name: getattr(env, f.name) for f in dataclasses.fields(env)})


def prealign(env: AlignedLandmarkNav, dataset: TaskTrajectory) -> TaskTrajectory:
    """A raw landmark_nav dataset ``(n, T+1, 8, 2)`` with every detection labelled at its true state ``(n, T+1, 8, 3)``."""
    observations = jax.vmap(jax.vmap(env.align))(dataset.states, dataset.observations)
    return dataset._replace(observations=observations)
