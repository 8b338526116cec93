"""Humanoid soccer navigation with field-line landmarks of unknown correspondence.

The simulation of paper §VII-C/D: a humanoid walks to a target on a soccer
field while avoiding a fixed obstacle, at 5 Hz for ``T = 60`` steps, and
observes the relative positions of the field-line intersections inside its
54.7 degree field of view without knowing which intersection each detection
is. The field, walking model, sensor model and all constants other than the
rate, horizon and field of view are our choices.

State ``s = [x, y, theta]`` on the field (metres, heading unwrapped). Action
``a in [-1, 1]^3``: normalized walk command (forward, lateral, turn), body
velocities ``max_forward a_0``, ``max_lateral a_1``, ``max_turn a_2`` held for
``dt`` and integrated exactly along the arc (see
``envs._base.body_velocity_step``), then ``s' = f(s, a) + N(0, Q)``.

Field: 24 line intersections of a 9 m x 6 m field with a 1.65 m x 4 m
penalty area, a 0.6 m x 2.2 m goal area and a 0.75 m centre circle (the
RoboCup SPL layout): field corners, the centre line's ends and its crossings
with the circle, and the corners and goal-line junctions of both boxes.

Sensor: landmark ``l`` has body-frame position ``h_l(s) = R(-theta) (l -
p)``. It is visible when its bearing is within ``fov / 2`` and its distance
at most ``max_range``; each visible landmark is detected with probability
``detection_prob``; a detection reports ``h_l(s) + N(0, obs_noise I_2)``. The
observation is a ``(max_detections, 2) = (8, 2)`` array of the detections in
random order, padded with NaN rows; the order carries no information, so the
correspondence to landmarks is unknown.

What a learner may know:

* ``observation_log_prob(s, o)``, the maximum-likelihood data association
  density the particle filter uses (paper §VII-C): ``log p(o | s) = max_sigma
  sum_k log N(o_k; h_sigma(k)(s), obs_noise I)`` over injective assignments of
  the present detections to landmarks, solved exactly by the Hungarian
  method (``envs.assignment``). It ignores visibility and detection
  probabilities (they make the exact density combinatorial), as the paper's
  association step does.
* ``true_ssm()``: the exact transition model, with ``observation_fn`` /
  ``observation_cov`` the per-landmark measurement model ``h(s) = [h_1(s), ...,
  h_24(s)]`` (48,), ``R = obs_noise I_48``: the sensor with known
  correspondences and every landmark in view. Filters use
  ``observation_log_prob`` instead; ``obs_dim`` (16) is the size of one padded
  observation, not of ``h``.

For the observation-regression baselines (OR, ROR), which regress a
fixed-size vector, ``encode_observation`` maps a detection list to ``(24,)``:
the present detections sorted by bearing (right to left), then the padded
slots, each slot ``[forward, left, present]`` with zeros for a padded one.
This is fair to them: the row order is random and carries no information,
so regressing on it would ask a model to predict noise; sorting by a fixed
rule makes the encoding a function of the *set* of detections, which loses
nothing the observation holds (the set is recovered from it exactly), and
the presence flags keep "no detection" apart from a detection at the origin.
Sorting by bearing keeps a landmark in the same slot while the robot moves
until another one enters, leaves or passes it in bearing, so successive
encodings change smoothly most of the time. The encoding is ours.

Reward: progress toward the target minus a soft collision penalty,
``r = ||p - goal|| - ||p' - goal|| - obstacle_cost sigmoid((rho -
||p' - c||) / softness)``; walking straight ahead crosses the obstacle.

Constants (defaults): ``dt = 0.2`` s (5 Hz), ``horizon = 60``, ``max_forward
= 0.35`` m/s, ``max_lateral = 0.15`` m/s, ``max_turn = 0.8`` rad/s, ``fov =
54.7`` deg, ``max_range = 5`` m, ``detection_prob = 0.9``, ``obs_noise =
0.04`` m^2, start ``N((0.5, -0.5, 0), diag(0.1^2, 0.1^2, 0.05^2))``, goal
``(3.2, -0.5)``, obstacle at ``(1.85, -0.5)`` with ``rho = 0.4`` m (robot
radius included), ``obstacle_cost = 0.2`` per step, ``softness = 0.05`` m,
``Q = 1e-3 I``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from envs._base import GaussianTask, body_velocity_step
from envs.assignment import linear_sum_assignment


def _field_landmarks() -> np.ndarray:
    half_length, half_width = 4.5, 3.0
    penalty_x, penalty_y = half_length - 1.65, 2.0
    goal_x, goal_y = half_length - 0.6, 1.1
    circle = 0.75
    points = [(0.0, half_width), (0.0, -half_width), (0.0, circle), (0.0, -circle)]
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            points += [
                (sx * half_length, sy * half_width),  # field corner
                (sx * half_length, sy * penalty_y),  # penalty area meets the goal line
                (sx * penalty_x, sy * penalty_y),  # penalty area corner
                (sx * half_length, sy * goal_y),  # goal area meets the goal line
                (sx * goal_x, sy * goal_y),  # goal area corner
            ]
    return np.asarray(points, np.float64)


FIELD_LANDMARKS: np.ndarray = _field_landmarks()
"""``(24, 2)`` field-line intersections in field coordinates (metres)."""


@dataclasses.dataclass(frozen=True)
class LandmarkNav(GaussianTask):
    """Soccer-field navigation from unlabelled landmark detections (see module docstring)."""

    dt: float = 0.2
    horizon: int = 60
    max_forward: float = 0.35
    max_lateral: float = 0.15
    max_turn: float = 0.8
    fov_deg: float = 54.7
    max_range: float = 5.0
    detection_prob: float = 0.9
    start: tuple[float, float, float] = (0.5, -0.5, 0.0)
    init_std: tuple[float, float, float] = (0.1, 0.1, 0.05)
    goal: tuple[float, float] = (3.2, -0.5)
    obstacle_center: tuple[float, float] = (1.85, -0.5)
    obstacle_radius: float = 0.4
    obstacle_cost: float = 0.2
    obstacle_softness: float = 0.05
    transition_noise: float = 1e-3
    obs_noise: float = 0.04

    max_detections: ClassVar[int] = 8
    encoded_obs_dim: ClassVar[int] = 3 * 8  # encode_observation: [forward, left, present] per detection slot
    num_landmarks: ClassVar[int] = len(FIELD_LANDMARKS)
    state_dim: ClassVar[int] = 3
    obs_dim: ClassVar[int] = 16
    action_dim: ClassVar[int] = 3
    angle_dims: ClassVar[tuple[int, ...]] = (2,)
    _positive: ClassVar[tuple[str, ...]] = (
        "dt",
        "max_forward",
        "max_lateral",
        "max_turn",
        "fov_deg",
        "max_range",
        "detection_prob",
        "obstacle_radius",
        "obstacle_softness",
        "obs_noise",
    )
    _nonnegative: ClassVar[tuple[str, ...]] = ("obstacle_cost", "transition_noise")
    _vectors: ClassVar[dict[str, int]] = {"start": 3, "init_std": 3, "goal": 2, "obstacle_center": 2}

    def __post_init__(self):
        super().__post_init__()
        if self.detection_prob > 1:
            raise ValueError(f"LandmarkNav: detection_prob must be in (0, 1], got {self.detection_prob!r}")
        if not self.fov_deg < 360:
            raise ValueError(f"LandmarkNav: fov_deg must be in (0, 360), got {self.fov_deg!r}")
        if any(v < 0 for v in self.init_std):
            raise ValueError(f"LandmarkNav: init_std must be >= 0, got {self.init_std!r}")

    @property
    def obs_shape(self) -> tuple[int, ...]:
        """One observation is a padded list of detections, ``(8, 2)``."""
        return (self.max_detections, 2)

    def _init_mean(self) -> np.ndarray:
        return np.asarray(self.start, np.float64)

    def _init_var(self) -> np.ndarray:
        return np.asarray(self.init_std, np.float64) ** 2

    def _observation_var(self) -> np.ndarray:
        return np.full(2 * self.num_landmarks, self.obs_noise, np.float64)

    def _dynamics(self, state: jax.Array, action: jax.Array) -> jax.Array:
        return body_velocity_step(
            state,
            self.max_forward * action[0],
            self.max_lateral * action[1],
            self.max_turn * action[2],
            self.dt,
        )

    def landmarks_in_body_frame(self, state: jax.Array) -> jax.Array:
        """``h_l(s) = R(-theta) (l - p)`` for all landmarks; ``(3,) -> (24, 2)``."""
        offset = jnp.asarray(FIELD_LANDMARKS, state.dtype) - state[None, :2]
        cos, sin = jnp.cos(state[2]), jnp.sin(state[2])
        forward = cos * offset[:, 0] + sin * offset[:, 1]
        left = -sin * offset[:, 0] + cos * offset[:, 1]
        return jnp.stack([forward, left], axis=-1)

    def visible(self, state: jax.Array) -> jax.Array:
        """``(24,)`` bool: landmarks inside the field of view and range."""
        rel = self.landmarks_in_body_frame(state)
        bearing = jnp.arctan2(rel[:, 1], rel[:, 0])
        distance = jnp.sqrt(jnp.sum(rel**2, axis=-1))
        return (jnp.abs(bearing) <= 0.5 * math.radians(self.fov_deg)) & (distance <= self.max_range)

    def observation_fn(self, state: jax.Array) -> jax.Array:
        """Per-landmark model with known correspondences, ``[h_1(s), ..., h_24(s)]``; ``(3,) -> (48,)``."""
        return self.landmarks_in_body_frame(state).reshape(-1)

    def detect(self, key: jax.Array, state: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Samples an observation together with the hidden correspondences.

        Args:
          key: PRNG key.
          state: ``(3,)``.

        Returns:
          ``(observation (8, 2), landmark_ids (8,))``: detections in random
          order padded with NaN rows, and the index of the landmark behind
          each row (-1 for padding). When more than 8 landmarks are
          detected, a uniformly random 8 of them are reported.
        """
        state = self._check_state(state)
        key_detect, key_order, key_noise = jax.random.split(key, 3)
        rel = self.landmarks_in_body_frame(state)
        num = self.num_landmarks
        detected = self.visible(state) & (jax.random.uniform(key_detect, (num,), state.dtype) < self.detection_prob)
        noisy = rel + math.sqrt(self.obs_noise) * jax.random.normal(key_noise, rel.shape, state.dtype)
        # Detected landmarks get random sort keys in [0, 1), the rest sort last.
        sort_key = jnp.where(detected, jax.random.uniform(key_order, (num,), state.dtype), 2.0)
        order = jnp.argsort(sort_key)[: self.max_detections]
        present = detected[order]
        observation = jnp.where(present[:, None], noisy[order], jnp.nan)
        return observation, jnp.where(present, order, -1).astype(jnp.int32)

    def observe(self, key: jax.Array, state: jax.Array) -> jax.Array:
        """Samples the padded, unlabelled detection list; ``(3,) -> (8, 2)``."""
        return self.detect(key, state)[0]

    def encode_observation(self, observation: jax.Array) -> jax.Array:
        """The fixed-size encoding of a detection list for regression baselines; ``(8, 2) -> (24,)``.

        Present detections sorted by bearing ``atan2(left, forward)``
        (ascending: right to left), then the padded rows; each slot is
        ``[forward, left, 1]`` for a detection and ``[0, 0, 0]`` for padding.
        Invariant to the order of the rows (see the module docstring for why
        this encoding is fair to the baselines). Never NaN.

        Args:
          observation: ``(8, 2)``, NaN rows absent.
        """
        observation = jnp.asarray(observation)
        if observation.shape != self.obs_shape:
            raise ValueError(f"LandmarkNav: observation must have shape {self.obs_shape}, got {observation.shape}")
        present = jnp.all(jnp.isfinite(observation), axis=-1)
        detections = jnp.where(present[:, None], observation, 0.0)
        bearing = jnp.arctan2(detections[:, 1], detections[:, 0])
        order = jnp.argsort(jnp.where(present, bearing, jnp.inf), stable=True)
        slots = jnp.concatenate([detections[order], present[order][:, None].astype(detections.dtype)], axis=-1)
        return slots.reshape(-1)

    def observation_log_prob(self, state: jax.Array, observation: jax.Array) -> jax.Array:
        """Maximum-likelihood data association log-density ``log p(o | s)``; ``()``.

        ``max_sigma sum_k log N(o_k; h_sigma(k)(s), obs_noise I_2)`` over
        injective assignments of the present rows of ``o`` to landmarks (an
        exact Hungarian solve); 0 when nothing is detected. Jittable; vmap it
        over particles for the particle filter's ``observation_log_prob``.

        Args:
          state: ``(3,)``.
          observation: ``(8, 2)``, NaN rows absent.
        """
        state = self._check_state(state)
        observation = jnp.asarray(observation)
        if observation.shape != self.obs_shape:
            raise ValueError(f"LandmarkNav: observation must have shape {self.obs_shape}, got {observation.shape}")
        dtype = jnp.result_type(state, observation, float)
        present = jnp.all(jnp.isfinite(observation), axis=-1)
        detections = jnp.where(present[:, None], observation, 0.0).astype(dtype)
        predicted = self.landmarks_in_body_frame(state.astype(dtype))
        sq_dist = jnp.sum((detections[:, None, :] - predicted[None, :, :]) ** 2, axis=-1)
        neg_log = 0.5 * sq_dist / self.obs_noise + math.log(2.0 * math.pi * self.obs_noise)
        return -linear_sum_assignment(neg_log, row_mask=present).cost

    def reward(self, state: jax.Array, action: jax.Array, next_state: jax.Array) -> jax.Array:
        """Progress toward the goal minus a soft obstacle penalty; ``()``."""
        del action
        goal = jnp.asarray(self.goal, next_state.dtype)
        center = jnp.asarray(self.obstacle_center, next_state.dtype)
        progress = jnp.linalg.norm(state[:2] - goal) - jnp.linalg.norm(next_state[:2] - goal)
        clearance = jnp.linalg.norm(next_state[:2] - center)
        collision = jax.nn.sigmoid((self.obstacle_radius - clearance) / self.obstacle_softness)
        return progress - self.obstacle_cost * collision
